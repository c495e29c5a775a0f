rule semantics:
    """Detect objects per keyframe, segment each box, lift to 3D, fuse instances by voxel IoU."""
    input:
        scene_input,
        geometry=f"{RESULTS}/{{scene}}/geometry/metrics.json",
    output:
        objects=f"{RESULTS}/{{scene}}/semantics/objects.json",
        metrics=f"{RESULTS}/{{scene}}/semantics/metrics.json",
    log:
        f"{RESULTS}/{{scene}}/logs/semantics.log",
    params:
        scene=scene_json,
        conf=section_json("semantics"),
        geometry=lambda wildcards, input: os.path.dirname(input.geometry),
        out=lambda wildcards, output: os.path.dirname(output.metrics),
    threads: 2
    resources:
        mem_mb=6000,
        runtime=60,
    conda:
        "../../envs/gasmap.yaml"
    shell:
        "python -m gasmap.semantics --scene {params.scene:q} --geometry {params.geometry:q} "
        "--conf {params.conf:q} -o {params.out:q} > {log:q} 2>&1"
