rule baseline:
    """ORB-style sparse baseline on the same keyframes (with the geometry stage's camera where the
    sequence has no intrinsics)."""
    input:
        scene_input,
        unpack(baseline_intrinsics_input),
        frames=f"{RESULTS}/{{scene}}/frames.csv",
    output:
        trajectory=f"{RESULTS}/{{scene}}/baseline/trajectory.tum",
        metrics=f"{RESULTS}/{{scene}}/baseline/metrics.json",
    log:
        f"{RESULTS}/{{scene}}/logs/baseline.log",
    params:
        scene=scene_json,
        conf=section_json("baseline"),
        out=lambda wildcards, output: os.path.dirname(output.metrics),
        geometry=lambda wildcards, input: (
            f"--geometry {shlex.quote(input.geometry)}" if "geometry" in input.keys() else ""
        ),
    threads: 1
    resources:
        mem_mb=4000,
        runtime=60,
    conda:
        "../../envs/gasmap.yaml"
    shell:
        "python -m gasmap.baselines --scene {params.scene:q} --frames {input.frames:q} "
        "--conf {params.conf:q} {params.geometry} -o {params.out:q} > {log:q} 2>&1"


rule report:
    """Per-scene benchmark report: gasmap vs the ORB-style baseline and pycolmap."""
    input:
        unpack(report_inputs),
    output:
        html=report(
            f"{RESULTS}/{{scene}}/report/report.html",
            caption="../report/report.rst",
            category="Scene reports",
            subcategory="{scene}",
        ),
        metrics=f"{RESULTS}/{{scene}}/report/metrics.json",
        csv=f"{RESULTS}/{{scene}}/report/summary.csv",
    log:
        f"{RESULTS}/{{scene}}/logs/report.log",
    params:
        scene=scene_json,
        conf=section_json("report"),
        results=lambda wildcards, output: os.path.dirname(os.path.dirname(output.metrics)),
        out=lambda wildcards, output: os.path.dirname(output.metrics),
    resources:
        mem_mb=2000,
        runtime=20,
    conda:
        "../../envs/gasmap.yaml"
    shell:
        "python -m gasmap.report --scene {params.scene:q} --results {params.results:q} "
        "--conf {params.conf:q} -o {params.out:q} > {log:q} 2>&1"


rule summary:
    """Dataset-level summary across all scenes of the scene sheet."""
    input:
        expand(f"{RESULTS}/{{scene}}/report/metrics.json", scene=SCENES),
    output:
        html=report(
            f"{RESULTS}/summary/summary.html",
            caption="../report/summary.rst",
            category="Summary",
        ),
        csv=f"{RESULTS}/summary/summary.csv",
    log:
        f"{RESULTS}/summary/summary.log",
    params:
        out=lambda wildcards, output: os.path.dirname(output.csv),
    resources:
        mem_mb=1000,
        runtime=10,
    conda:
        "../../envs/gasmap.yaml"
    shell:
        "python -m gasmap.report.summary {input:q} -o {params.out:q} > {log:q} 2>&1"
