# gasmap: indoor sequence -> poses, dense map, 3D objects, semantic floorplan, benchmark report.
#
#   snakemake --profile profiles/local                # every scene of config/scenes.tsv
#   snakemake --profile profiles/slurm                # the same on a SLURM cluster
#
# The workflow is a thin graph over package functions: every rule runs `python -m gasmap.<stage>`
# with explicit paths and only its own config section.  Config and scene sheet are validated
# (JSON schema, then gasmap's strict typed parser) before any job runs.

from snakemake.utils import min_version

min_version("9.0")


configfile: "config/config.yaml"


include: "workflow/rules/common.smk"
include: "workflow/rules/synth.smk"
include: "workflow/rules/subsample.smk"
include: "workflow/rules/geometry.smk"
include: "workflow/rules/semantics.smk"
include: "workflow/rules/floorplan.smk"
include: "workflow/rules/report.smk"


rule all:
    input:
        expand(f"{RESULTS}/{{scene}}/report/report.html", scene=SCENES),
        f"{RESULTS}/summary/summary.html",
    default_target: True
