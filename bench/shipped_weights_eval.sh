#!/usr/bin/env bash
# Regenerates docs/RESULTS.md's tables for the shipped weights (run from the project root).
# Benchmark logs: `benchmark` preset, held-out seeds 0-2, 10 s each (simulated if absent).
# FlowNet3D: the shipped workbench/weights/flownet3d.safetensors (bench/train_flownet3d.py).
set -euo pipefail
W=${WEIGHTS:-workbench/weights/amdnet_rnn.safetensors}
OUT=${OUT:-results}
BENCH_LOGS=${BENCH_LOGS:-runs/bench}
mkdir -p "$OUT"
. "$(dirname "$0")/benchmark_logs.sh"
ensure_benchmark_logs "$BENCH_LOGS"
.venv/bin/workbench eval "$BENCH_LOGS"/benchmark_00{0,1,2}.mcap --out "$OUT/benchmark" \
  --weights AMDNet-RNN="$W" --baselines zero,icp-pointwise,oracle,rigid,flownet3d --max-sweeps 60 --warmup 4 --force --quiet
if [ -d ../shared/data/av2-sample/7fab2350 ]; then
  .venv/bin/workbench import av2 ../shared/data/av2-sample/7fab2350 -o "$OUT/av2.mcap" --force
  .venv/bin/workbench eval "$OUT/av2.mcap" --out "$OUT/av2" --weights AMDNet-RNN="$W" \
    --baselines zero,icp-global,icp-pointwise,oracle,rigid,flownet3d --force --quiet
fi
