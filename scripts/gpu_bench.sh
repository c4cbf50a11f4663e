#!/usr/bin/env bash
# One short, prepared GPU run of `lvlgpu bench` (issue 7, item 4): the GPU figures and, in the same
# session on the same machine, the CPU figures beside them. Writes $OUT/bench-gpu.json,
# $OUT/bench-cpu.json, $OUT/nvidia-smi.txt and the printed tables.
#
#   OUT=/some/dir scripts/gpu_bench.sh            # on a GPU machine
#   DEVICE=cpu OUT=/tmp/x scripts/gpu_bench.sh    # dry run without a GPU (checks the script only)
#
# Environment: OUT (default ./bench-out), DEVICE (default cuda), SIZE (default both),
# LIMIT_S (seconds per bench run, default 420), CPU_LIMIT_S (default 240), EXTRA (more bench flags).
set -u
OUT=${OUT:-bench-out}
DEVICE=${DEVICE:-cuda}
SIZE=${SIZE:-both}
LIMIT_S=${LIMIT_S:-420}
CPU_LIMIT_S=${CPU_LIMIT_S:-240}
EXTRA=${EXTRA:-}
HERE=$(cd "$(dirname "$0")/.." && pwd)
LVLGPU=${LVLGPU:-$HERE/.venv/bin/lvlgpu}
[ -x "$LVLGPU" ] || LVLGPU=lvlgpu
mkdir -p "$OUT"
export XLA_PYTHON_CLIENT_PREALLOCATE=false   # jax must not grab all GPU memory

{ nvidia-smi || echo "nvidia-smi: not available"; } 2>&1 | tee "$OUT/nvidia-smi.txt"

status=0
echo "== lvlgpu bench --device $DEVICE --size $SIZE (limit ${LIMIT_S}s)"
timeout "$LIMIT_S" "$LVLGPU" bench --device "$DEVICE" --size "$SIZE" --backends numpy,torch,jax \
    --json "$OUT/bench-gpu.json" $EXTRA 2>&1 | tee "$OUT/bench-gpu.txt"
rc=${PIPESTATUS[0]}; [ "$rc" -eq 0 ] || { echo "bench on $DEVICE exited $rc"; status=1; }

echo "== lvlgpu bench --device cpu --size $SIZE (limit ${CPU_LIMIT_S}s)"
timeout "$CPU_LIMIT_S" "$LVLGPU" bench --device cpu --size "$SIZE" --backends numpy,torch,jax \
    --json "$OUT/bench-cpu.json" $EXTRA 2>&1 | tee "$OUT/bench-cpu.txt"
rc=${PIPESTATUS[0]}; [ "$rc" -eq 0 ] || { echo "bench on cpu exited $rc"; status=1; }

{ nvidia-smi --query-gpu=name,memory.used,memory.total,utilization.gpu --format=csv || true; } 2>&1 \
    | tee -a "$OUT/nvidia-smi.txt"
exit $status
