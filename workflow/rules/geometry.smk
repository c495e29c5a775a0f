rule geometry:
    """Triplet SLAM over the keyframes, loop closure and global optimisation, dense map."""
    input:
        scene_input,
        frames=f"{RESULTS}/{{scene}}/frames.csv",
    output:
        metrics=f"{RESULTS}/{{scene}}/geometry/metrics.json",
        trajectory=f"{RESULTS}/{{scene}}/geometry/trajectory.tum",
        poses=f"{RESULTS}/{{scene}}/geometry/cam_from_world.npz",
        map=f"{RESULTS}/{{scene}}/geometry/map.ply",
        mesh=f"{RESULTS}/{{scene}}/geometry/mesh.ply",
    log:
        f"{RESULTS}/{{scene}}/logs/geometry.log",
    params:
        scene=scene_json,
        conf=section_json("geometry"),
        out=lambda wildcards, output: os.path.dirname(output.metrics),
    threads: 2
    resources:
        mem_mb=8000,
        runtime=120,
        gpu=geometry_gpu(),
    conda:
        "../../envs/gasmap.yaml"
    shell:
        "python -m gasmap.geometry --scene {params.scene:q} --frames {input.frames:q} "
        "--conf {params.conf:q} -o {params.out:q} > {log:q} 2>&1"


rule colmap:
    """Check the geometry against pycolmap's own SfM on the same keyframes."""
    input:
        scene_input,
        frames=f"{RESULTS}/{{scene}}/frames.csv",
        geometry=f"{RESULTS}/{{scene}}/geometry/metrics.json",
    output:
        metrics=f"{RESULTS}/{{scene}}/colmap/metrics.json",
    log:
        f"{RESULTS}/{{scene}}/logs/colmap.log",
    params:
        scene=scene_json,
        conf=section_json("geometry"),
        geometry=lambda wildcards, input: os.path.dirname(input.geometry),
        out=lambda wildcards, output: os.path.dirname(output.metrics),
    threads: 2
    resources:
        mem_mb=8000,
        runtime=120,
    conda:
        "../../envs/gasmap.yaml"
    shell:
        "python -m gasmap.geometry.colmap --scene {params.scene:q} --frames {input.frames:q} "
        "--geometry {params.geometry:q} --conf {params.conf:q} -o {params.out:q} > {log:q} 2>&1"
