#!/usr/bin/env bash
# The variant study of docs/RESULTS.md: every AMDNet variant trained by examples/train_variants.py
# (same data, same seed, same step budget) on the same held-out benchmark logs, plus zero motion
# and the Oracle for scale. Run from the project root after the training finished.
set -euo pipefail
RUNS=${RUNS:-runs/variants}
OUT=${OUT:-results}
BENCH_LOGS=${BENCH_LOGS:-runs/bench}
mkdir -p "$OUT"
. "$(dirname "$0")/benchmark_logs.sh"
ensure_benchmark_logs "$BENCH_LOGS"
args=()
for pair in AMDNet-RNN:rnn AMDNet-3Dconv:3dconv AMDNet-3Dconv-PCT:pct AMDNet-RNN-no-odo:no-odo; do
  name=${pair%%:*}; dir=$RUNS/${pair##*:}
  if [ -f "$dir/final.safetensors" ]; then args+=(--weights "$name=$dir/final.safetensors");
  else echo "skipping $name: $dir/final.safetensors missing" >&2; fi
done
.venv/bin/workbench eval "$BENCH_LOGS"/benchmark_00{0,1,2}.mcap --out "$OUT/variants" "${args[@]}" \
  --baselines zero,oracle --max-sweeps 60 --warmup 4 --force --quiet
if [ -d ../shared/data/av2-sample/7fab2350 ]; then
  [ -f "$OUT/av2.mcap" ] || .venv/bin/workbench import av2 ../shared/data/av2-sample/7fab2350 -o "$OUT/av2.mcap"
  .venv/bin/workbench eval "$OUT/av2.mcap" --out "$OUT/variants-av2" "${args[@]}" \
    --baselines zero,oracle --force --quiet
fi
