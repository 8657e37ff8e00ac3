#!/usr/bin/env bash
# One time-boxed chunk of a long run, resumable on a fresh clone (docs/workflow.md, "Chunked runs"):
#
#   workflow/chunk.sh CONFIGFILE DEADLINE [KEY=VALUE ...]
#
# DEADLINE: a Unix time, a duration from now (90m, 5h) or "none". KEY=VALUE pairs go to every snakemake
# call's --config (e.g. radish_dir=../shared/radish, stop_after_epochs=1). SNAKEMAKE_ARGS (default
# "--cores all") adds options to every call. CHUNK_PRIORITY (space-separated outputs, e.g. the Table 1
# models first) is passed as --prioritize to step 4 only: in step 1 it would pull those jobs into the
# input step, which runs without the deadline. Run it in the repository root; then commit paper_tables/RUN/.
#
#   1. snakemake inputs             regenerate the datasets and scenario sets (not committed; same bytes)
#   2. store restore                the committed state of finished and unfinished jobs, newer than 1.
#   3. snakemake ready_evaluations  the evaluations of finished runs not evaluated yet (before the deadline)
#   4. snakemake all                up to the deadline: training stops between epochs, nothing starts after it
#   5. snakemake ready_evaluations  those of the runs that finished in 4 (no deadline: seconds each)
#   6. snakemake pending_tables     the tables from the finished jobs, every other cell "pending"
#   7. store save                   finished jobs, resume states and the tables into paper_tables/RUN/
#
# Steps 3-5 run with --rerun-triggers mtime: a finished job of the run stays as it is when code or a
# parameter changes (its sessions.csv records the commit that made it); only a missing or older output reruns.
#
# Exit status: 0 when the run is complete, else the status of a failed snakemake call (more chunks needed, or a
# job failed: see the snakemake output).
set -euo pipefail

if [[ $# -lt 2 ]]; then
    echo "usage: workflow/chunk.sh CONFIGFILE DEADLINE [KEY=VALUE ...]" >&2
    exit 2
fi
configfile=$1
deadline=$2
shift 2
if [[ ! -f $configfile ]]; then
    echo "error: $configfile: config not found" >&2
    exit 2
fi
run=$(python -c 'import sys, yaml; print(yaml.safe_load(open(sys.argv[1]))["run"])' "$configfile")
read -r -a smk <<< "${SNAKEMAKE_ARGS:---cores all}"
deadline_item=()
if [[ $deadline != none ]]; then
    deadline=$(python -m transnet.deadline "$deadline")  # resolved once, for steps 3 and 4
    deadline_item=("deadline=$deadline")
fi
common=(--configfile "$configfile" --rerun-incomplete)
kept=(--rerun-triggers mtime)  # steps 3-5: code and parameter changes rerun no finished job
with_config() { if [[ $# -gt 0 ]]; then printf '%s\0' --config "$@"; fi; }

echo "chunk: run $run, deadline ${deadline}" >&2
mapfile -d '' items < <(with_config "$@")
snakemake "${smk[@]}" inputs "${common[@]}" "${items[@]}"
python -m transnet store restore --run "$run"
mapfile -d '' items3 < <(with_config "$@" "${deadline_item[@]}")
status=0
prio=()
if [[ -n ${CHUNK_PRIORITY:-} ]]; then
    read -r -a prio_targets <<< "$CHUNK_PRIORITY"
    prio=(--prioritize "${prio_targets[@]}")
fi
snakemake "${smk[@]}" ready_evaluations "${common[@]}" "${kept[@]}" --keep-going "${items3[@]}" || status=$?
snakemake "${smk[@]}" all "${prio[@]}" "${common[@]}" "${kept[@]}" --keep-going "${items3[@]}" || status=$?
snakemake "${smk[@]}" ready_evaluations "${common[@]}" "${kept[@]}" --keep-going "${items[@]}" || status=$?
snakemake "${smk[@]}" pending_tables --forcerun pending_tables "${common[@]}" "${items[@]}"
python -m transnet store save --run "$run" --configfile "$configfile"
if [[ $status -eq 0 ]]; then
    echo "chunk: run $run complete; commit paper_tables/$run/" >&2
else
    echo "chunk: run $run not complete (snakemake status $status); commit paper_tables/$run/ and run another chunk" >&2
fi
exit "$status"
