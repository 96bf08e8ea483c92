#!/usr/bin/env bash
# Trains the shipped fast network (`--weights fast`): a student with the state on 0.4 m cells
# (`state_stride` 2) and a backbone half as wide, distilled from the shipped default network on
# simulated logs, then the mean of its last three checkpoints. Resumable: run it again after an
# interruption and each stage picks up where it stopped (logs, training, mean).
#
#     nohup bash examples/train_fast.sh > runs/lean.out 2>&1 &
#
# 4500 steps took 50 min on 2 cores (0.67 s a step, AVX-512 CPU, 2026-12-24). The result is
# written to runs/lean/mean.safetensors; docs/RESULTS.md ("The fast network") says how it was
# checked before it was copied to workbench/weights/amdnet_rnn_fast.safetensors.
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${RUN:-runs/lean}  # the folder names of the shipped run (its metadata records them)
STEPS=${STEPS:-4500}
WB=.venv/bin/workbench
mkdir -p "$RUN/logs"
# Training logs: the `train` preset on its HDL-64E, and the `hard` preset on a VLP-32C (the
# sensor the default network was fine-tuned for), 8 s each; none of the evaluation seeds.
for s in 0 1 2 3 4 5 6 7; do
  f="$RUN/logs/train-00$s.mcap"
  [ -f "$f" ] || $WB simulate --preset train --seed "$s" --duration-s 8 -o "$f"
done
for s in 100 101 102 103 104 105; do
  f="$RUN/logs/hard-vlp32c-$s.mcap"
  [ -f "$f" ] || $WB simulate --preset hard --sensor vlp32c --seed "$s" --duration-s 8 -o "$f"
done
resume=()
[ -f "$RUN/run/latest.json" ] && resume=(--resume)
$WB train "$RUN"/logs/*.mcap -o "$RUN/run" --steps "$STEPS" --lr 3e-4 --lr-step 2500 \
  --loss-sweeps 4 --set state_stride=2 --set backbone_width=16 --set fpn_channels=16 \
  --teacher default --cache-dir "$RUN/cache" --checkpoint-every 250 --quiet ${resume[@]+"${resume[@]}"}
# The last three checkpoints (steps STEPS - 500 .. STEPS) averaged.
$WB average-weights $(ls "$RUN"/run/checkpoints/step_*.safetensors | grep -v optim) \
  -o "$RUN/mean.safetensors" --force
echo "wrote $RUN/mean.safetensors"
