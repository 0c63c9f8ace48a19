#!/usr/bin/env bash
# The benchmarks of docs/benchmarks.md on one CUDA GPU, at the paper's Table 3 / Table 4 settings (batch 128
# single steps; one CEM plan of 300 samples x 30 iterations, horizon 5), fp32 and the bf16 fast path.
#   bash ddpwm/bench/gpu.sh [OUT_DIR] [DDP_WM_CHECKOUT] [DINO_WM_CHECKOUT]
# Writes OUT_DIR/*.json (default outputs/bench_gpu); the official comparison runs only when the checkouts of
# github.com/HCPLab-SYSU/DDP-WM and github.com/gaoyuezhou/dino_wm are given (einops on PYTHONPATH).
# Render them with:  python -m ddpwm.bench.report --records OUT_DIR --out OUT_DIR/benchmarks.md
set -euo pipefail
OUT=${1:-outputs/bench_gpu}
DDP=${2:-}
DINO=${3:-}
PY=${PYTHON:-python}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
$PY -m ddpwm.bench.throughput --device cuda --tasks pusht wall --batches 128 300 --dtypes fp32 bf16 --reps 7 \
    --json "$OUT/throughput.json"
$PY -m ddpwm.bench.planning --device cuda --settings pusht --dtypes bf16 fp32 --reps 3 --json "$OUT/planning.json"
$PY -m ddpwm.bench.accuracy --json "$OUT/accuracy.json"   # on the CPU: the guard is about the arithmetic
$PY -m ddpwm.bench.flops --json "$OUT/flops.json"
if [[ -n "$DDP" && -n "$DINO" ]]; then
    $PY -m ddpwm.bench.official --device cuda --ddp-wm "$DDP" --batches 32 128 300 --reps 7 --json "$OUT/official_ddpwm.json"
    $PY -m ddpwm.bench.official --device cuda --dino-wm "$DINO" --batches 32 128 300 --reps 7 --json "$OUT/official_dense.json"
fi
$PY -m ddpwm.bench.report --records "$OUT" --out "$OUT/benchmarks.md"
