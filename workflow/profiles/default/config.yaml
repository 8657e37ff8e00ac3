# Local runs:  snakemake --profile workflow/profiles/default [--configfile workflow/configs/smoke.yaml]
# Cores and threads live here, experiment facts in workflow/configs/.
cores: all
printshellcmds: true
rerun-incomplete: true
show-failed-logs: true
# torch threads per job; snakemake lowers them to --cores when the machine is smaller
set-threads:
  generate_dataset: 4
  train_policy: 1
  evaluate_policy: 1
  evaluate_expert: 1
# With `device: cuda` every training job carries resources.gpu=1; uncomment to run one at a time per GPU.
# resources:
#   - gpu=1
