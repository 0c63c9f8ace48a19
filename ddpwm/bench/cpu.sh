#!/usr/bin/env bash
# Every record of docs/benchmarks.md on this CPU, one thread, in one go; run it with nothing else on the cores,
# then render the page.
#   bash ddpwm/bench/cpu.sh [OUT_DIR] [DDP_WM_CHECKOUT] [DINO_WM_CHECKOUT]
# The dtypes are fp32 and bf16 where the CPU has bf16 matmul units (ddpwm.models.precision.cpu_has_fast_bf16),
# fp32 alone elsewhere (bf16 is emulated there, tens of times slower, and not what the planner runs); DTYPES
# overrides. The bf16 accuracy guard runs only with bf16 in DTYPES.
# Writes OUT_DIR/*.json (default docs/results/bench); the official comparison runs only when the checkouts of
# github.com/HCPLab-SYSU/DDP-WM and github.com/gaoyuezhou/dino_wm are given (each with a REF_COMMIT file holding
# its commit, einops installed). Render with:  python -m ddpwm.bench.report --records OUT_DIR
set -euo pipefail
OUT=${1:-docs/results/bench}
DDP=${2:-}
DINO=${3:-}
PY=${PYTHON:-python}
export OMP_NUM_THREADS=1
DTYPES=${DTYPES:-$($PY -c "from ddpwm.models.precision import cpu_has_fast_bf16 as f; print('fp32 bf16' if f() else 'fp32')")}
mkdir -p "$OUT"
if [[ -n "$DDP" && -n "$DINO" ]]; then
    $PY -m ddpwm.bench.official --ddp-wm "$DDP" --batches 32 300 --dtypes $DTYPES --reps 7 --json "$OUT/official_ddpwm.json"
    $PY -m ddpwm.bench.official --dino-wm "$DINO" --batches 32 --dtypes $DTYPES --reps 7 --json "$OUT/official_dense.json"
fi
$PY -m ddpwm.bench.throughput --tasks pusht wall --batches 32 --dtypes $DTYPES --reps 7 --threads 1 \
    --json "$OUT/throughput.json"
$PY -m ddpwm.bench.planning --settings pusht --samples 30 --iterations 1 --dtypes $DTYPES --reps 3 --threads 1 \
    --json "$OUT/planning.json"
if [[ " $DTYPES " == *" bf16 "* ]]; then
    $PY -m ddpwm.bench.accuracy --tasks pusht wall --batch 16 --threads 1 --json "$OUT/accuracy.json"
fi
$PY -m ddpwm.bench.flops --json "$OUT/flops.json"
