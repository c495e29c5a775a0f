# SLURM cluster via snakemake-executor-plugin-slurm:  snakemake --profile profiles/slurm
# Set your account/partition below (or with --default-resources on the command line).
executor: slurm
jobs: 100
latency-wait: 60
keep-going: true
rerun-incomplete: true
printshellcmds: true
use-conda: false   # true: build envs/gasmap.yaml (+ its post-deploy script) per node; false: the active environment
default-resources:
  slurm_partition: "cpu"
  slurm_account: ""
  mem_mb: 4000
  runtime: 60
  cpus_per_task: 2
set-resources:
  geometry:
    mem_mb: 16000
    runtime: 240
    cpus_per_task: 8
    # GPU rule when geometry.predictor is vggt (the rule then asks for gpu=1): uncomment for a GPU partition
    # slurm_partition: "gpu"
    # gres: "gpu:1"
  colmap:
    mem_mb: 16000
    runtime: 240
    cpus_per_task: 8
  semantics:
    mem_mb: 8000
    cpus_per_task: 4
