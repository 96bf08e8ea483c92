"""Small logs for the pseudo-label tests: simulated drives of the hard preset on a thin sensor."""

from __future__ import annotations

from pathlib import Path

from workbench import sim

SENSOR = sim.sensor_preset("vlp32c", columns=360)


def simulate(folder: Path, seeds=(0, 1, 2), duration_s: float = 0.8) -> list[Path]:
    """One log per seed in `folder` (hard preset, 8 sweeps of 0.8 s by default)."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in seeds:
        path = folder / f"drive-{seed}.mcap"
        sim.simulate_log(sim.preset_config("hard", seed=seed, duration_s=duration_s,
                                           sensor=SENSOR), path)
        paths.append(path)
    return paths
