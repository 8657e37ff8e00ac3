# Cluster runs (needs `pip install snakemake-executor-plugin-slurm`):
#   snakemake --profile workflow/profiles/slurm [--configfile workflow/configs/quick.yaml]
# Training jobs request a GPU when the config says `device: cuda`: the rule then carries
# resources.gpu=1, which the plugin turns into an sbatch GPU request (--gpus).
executor: slurm
jobs: 100
latency-wait: 60
retries: 1
rerun-incomplete: true
printshellcmds: true
show-failed-logs: true
default-resources:
  slurm_partition: "cpu"          # your site's default partition
  # slurm_account: "my_account"   # if your site requires one
set-threads:
  generate_dataset: 8
  train_policy: 4
  evaluate_policy: 2
  evaluate_expert: 2
set-resources:
  train_policy:
    slurm_partition: "cpu"        # a GPU partition (e.g. "gpu") when the config sets device: cuda
