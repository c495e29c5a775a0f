rule synth:
    """Render a synthetic indoor scene with full ground truth (Replica layout + gt/)."""
    output:
        traj="resources/synth/seed{seed}/traj.txt",
        objects="resources/synth/seed{seed}/gt/objects.json",
    log:
        "resources/synth/logs/seed{seed}.log",
    params:
        conf=lambda wildcards: json.dumps(
            {**gasmap_config.to_dict(SECTION_CONF["synth"]), "seed": int(wildcards.seed)}, sort_keys=True
        ),
        out=lambda wildcards, output: os.path.dirname(output.traj),
    resources:
        mem_mb=4000,
        runtime=60,
    conda:
        "../../envs/gasmap.yaml"
    shell:
        "python -m gasmap.synth {params.out:q} --conf {params.conf:q} > {log:q} 2>&1"
