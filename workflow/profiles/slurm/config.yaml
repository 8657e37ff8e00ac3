# Cluster runs through snakemake-executor-plugin-slurm (pinned in requirements.txt beside this file):
#   pip install -r workflow/profiles/slurm/requirements.txt -c environment.txt
#   snakemake --profile workflow/profiles/slurm [--configfile workflow/configs/quick.yaml]
# Tried on a live one-node cluster (local-cluster.sh here, try-smoke.sh; README "Cluster and GPU").
# Every job with a shell command goes through sbatch, one sbatch per job: -t from resources.runtime
# (the config's runtime_min), --mem from mem_mb (the config's mem_mb; Snakemake's default, at least
# 1000 MB, for the rules that set none), --cpus-per-task from threads. Training jobs request a GPU when
# the config says `device: cuda`: the rule then carries resources.gpu=1, which the plugin turns into
# sbatch --gpus=1 (and --cpus-per-gpu instead of --cpus-per-task).
executor: slurm
jobs: 100
latency-wait: 60
# No automatic retries: a job SLURM killed (scancel, TIMEOUT at its runtime, a lost node) is reported with
# its log and the run stops after the running jobs; rerunning the command continues (a training job from its
# last completed epoch). Add --retries N for flaky nodes; a retry gets the same runtime, so a TIMEOUT recurs.
retries: 0
# Job states from squeue, not sacct: plugin 2.8.0 compares sacct's State exactly, and sacct says
# "CANCELLED by <uid>" for a scancel'led job, so with sacct a scancel is never noticed and the run waits
# for that job forever (seen on SLURM 22.05; docs/slurm_session_evidence.md). squeue says CANCELLED. The
# plugin itself falls back to sacct where MinJobAge (how long slurmctld keeps finished jobs) is < 120 s.
slurm-status-command: squeue
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true
default-resources:
  slurm_partition: "cpu"          # your site's default partition
  # slurm_account: "my_account"   # if your site requires one
# Threads = CPUs per job. Training and evaluation keep the rules' one thread: a run is bitwise
# reproducible only for a fixed thread count, one thread per run with runs in parallel is faster than
# more threads per run (measured, docs/training.md), and it makes a cluster run give the same bytes as
# a local one. Dataset generation gives the same file for any worker count: 2 fits the smallest node
# (the 2-CPU test cluster); raise it where nodes are bigger (an sbatch asking for more CPUs than a node
# has is rejected: "Requested node configuration is not available").
set-threads:
  generate_dataset: 2
  train_policy: 1
  evaluate_policy: 1
  evaluate_expert: 1
set-resources:
  train_policy:
    slurm_partition: "cpu"        # a GPU partition (e.g. "gpu") when the config sets device: cuda
