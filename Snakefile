# Regenerates the paper's Tables 1-3:  snakemake --profile workflow/profiles/default all
# Another experiment size:             snakemake --profile workflow/profiles/default --configfile workflow/configs/smoke.yaml
from snakemake.utils import min_version

min_version("9.0")


# A --configfile replaces the paper config instead of being merged into it (no stale keys).
if not workflow.overwrite_configfiles:

    configfile: "workflow/configs/paper.yaml"


include: "workflow/rules/common.smk"
include: "workflow/rules/maps.smk"
include: "workflow/rules/data.smk"
include: "workflow/rules/train.smk"
include: "workflow/rules/evaluate.smk"
include: "workflow/rules/tables.smk"
include: "workflow/rules/figures.smk"
include: "workflow/rules/extension.smk"


rule all:
    input:
        all_targets(),
    default_target: True


# Every dataset and scenario set (not committed; regenerated before `store restore`: docs/workflow.md).
rule inputs:
    input:
        input_targets(),
