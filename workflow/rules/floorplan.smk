rule floorplan:
    """Gravity-aligned 2D semantic floorplan: floor, walls, rooms, object footprints."""
    input:
        scene_input,
        geometry=f"{RESULTS}/{{scene}}/geometry/metrics.json",
        objects=f"{RESULTS}/{{scene}}/semantics/objects.json",
    output:
        png=report(
            f"{RESULTS}/{{scene}}/floorplan/floorplan.png",
            caption="../report/floorplan.rst",
            category="Floorplan",
            subcategory="{scene}",
        ),
        json=f"{RESULTS}/{{scene}}/floorplan/floorplan.json",
        metrics=f"{RESULTS}/{{scene}}/floorplan/metrics.json",
    log:
        f"{RESULTS}/{{scene}}/logs/floorplan.log",
    params:
        scene=scene_json,
        conf=section_json("floorplan"),
        geometry=lambda wildcards, input: os.path.dirname(input.geometry),
        semantics=lambda wildcards, input: os.path.dirname(input.objects),
        out=lambda wildcards, output: os.path.dirname(output.metrics),
    resources:
        mem_mb=4000,
        runtime=30,
    conda:
        "../../envs/gasmap.yaml"
    shell:
        "python -m gasmap.floorplan --scene {params.scene:q} --geometry {params.geometry:q} "
        "--semantics {params.semantics:q} --conf {params.conf:q} -o {params.out:q} > {log:q} 2>&1"
