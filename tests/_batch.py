"""Builders shared by the batch tests: small logs, a small checkpoint, and report lookups."""

from __future__ import annotations

import warnings
from pathlib import Path

from tests._readers import write_drive
from tests.model_helpers import small_model
from workbench.model import save_checkpoint

__all__ = ["by_name", "make_logs", "quiet", "write_checkpoint"]


def write_checkpoint(folder: Path) -> str:
    path = folder / "small.safetensors"
    save_checkpoint(path, small_model())
    return str(path)


def make_logs(folder: Path, n: int, *, corrupt: bool = False, sweeps: int = 3) -> list[Path]:
    """`n` small drives (the last one in a subfolder) and optionally a corrupt `bad.mcap`."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        p = folder / ("sub" if i == n - 1 else "") / f"drive{i}.mcap"
        p.parent.mkdir(exist_ok=True)
        write_drive(p, n_sweeps=sweeps, speed=4.0 + i)
        paths.append(p)
    if corrupt:
        (folder / "bad.mcap").write_bytes(b"this is not an MCAP log" * 10)
    return paths


def by_name(report) -> dict[str, dict]:
    return {Path(j["input"]).name: j for j in report.jobs}


def quiet(fn, *a, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the drives have no per-point time: untwist warns
        return fn(*a, **kw)
