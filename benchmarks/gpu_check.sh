#!/usr/bin/env bash
# GPU check (issue 14): the model and kernel tests on CUDA, one training epoch of each network on CUDA, and
# the step benchmark, each under its own timeout (about 8 minutes in all at most).
#
#     bash benchmarks/gpu_check.sh [SCRATCH_DIR]
#
# Run from anywhere on a machine with a CUDA build of torch (environment.txt pins the CPU wheel: install the
# matching CUDA build there). Exits 2 with a one-line message when no CUDA device is visible.
set -euo pipefail
cd "$(dirname "$0")/.."
SCRATCH=${1:-$(mktemp -d /tmp/gpu_check.XXXXXX)}
mkdir -p "$SCRATCH"
PY=${PYTHON:-python}

if ! "$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    echo "gpu_check: no CUDA device visible to torch ($("$PY" -c 'import torch; print("torch", torch.__version__, "cuda build", torch.version.cuda)' 2>&1 | tail -1)); nothing run" >&2
    exit 2
fi
"$PY" -c 'import torch; print("device:", torch.cuda.get_device_name(0), "| torch", torch.__version__, "| CUDA", torch.version.cuda)'

echo "== 1/4 model and kernel tests on CUDA (timeout 180 s)"
TRANSNET_SKIP_SMOKE=1 timeout 180 "$PY" -m pytest -q tests/test_models.py tests/test_kernels.py --device cuda

echo "== 2/4 a small Grid 10x10 D training set (timeout 60 s)"
timeout 60 "$PY" -m transnet generate --domain grid10_d --split train --envs 200 --per-env 5 --seed 0 \
    --out "$SCRATCH/grid10_d_small.npz" --workers 1 --no-progress

echo "== 3/4 one training epoch of each network on CUDA (timeout 90 s each)"
for model in qmdpnet transnet; do
    rm -rf "$SCRATCH/run_$model"
    timeout 90 "$PY" -m transnet train --data "$SCRATCH/grid10_d_small.npz" --model "$model" --seed 0 \
        --out-dir "$SCRATCH/run_$model" --device cuda --max-epochs 1 --no-progress
    "$PY" -c 'import json, sys; r = json.load(open(sys.argv[1])); print("  recorded device:", r["runtime"])' \
        "$SCRATCH/run_$model/config.json"
    tail -1 "$SCRATCH/run_$model/log.csv"
done

echo "== 4/4 step benchmark on CUDA (timeout 120 s)"
timeout 120 "$PY" benchmarks/bench_models.py --device cuda --threads 1 --steps 20 --kernels tensor

echo "gpu_check: all passed (scratch: $SCRATCH)"
