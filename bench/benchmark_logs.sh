# Sourced by the eval scripts: simulate the held-out `benchmark` logs (seeds 0-2, 10 s each)
# into $1 unless they are there already.
ensure_benchmark_logs() {
  mkdir -p "$1"
  .venv/bin/python - "$1" <<'PY'
import sys
from pathlib import Path
from workbench.sim import preset_config, simulate_log
for seed in range(3):
    p = Path(sys.argv[1]) / f"benchmark_{seed:03d}.mcap"
    if not p.exists():
        simulate_log(preset_config("benchmark", seed=seed, duration_s=10), p)
PY
}
