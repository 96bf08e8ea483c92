"""McapSource's indexed path against plain stock mcap iteration, side by side on the same files.

Prints, per compression and message size, the throughput ratio ours / stock (1.0 = no
overhead). Usage: .venv/bin/python bench/bench_mcap_source.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from readers.mcap_io import McapSource
from readers.writer import Compression, LogWriter

CASES = {"sweeps (100 x 1.9 MB)": (100, 120_000 * 16), "small (50k x 100 B)": (50_000, 100)}


def _write(path: Path, compression: Compression, n: int, size: int) -> None:
    rng = np.random.default_rng(0)
    payload = [rng.integers(0, 8, size, dtype=np.uint8).tobytes() for _ in range(4)]
    with LogWriter(path, compression=compression) as w:
        cid = w.json_channel("/lidar", "T", {})
        for i in range(n):
            w.write_raw(cid, payload[i % 4], 1_000 + i)


def _stock(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(len(m.data) for _, _, m in
                   make_reader(f, validate_crcs=True).iter_messages(log_time_order=True))


def _ours(path: Path) -> int:
    return sum(len(m.data) for _, _, m in McapSource(path).iter_messages())


def _best_pair(path: Path, repeat: int) -> tuple[float, float]:
    """Best of `repeat` for each, interleaved so both see the same machine load."""
    stock, ours = [], []
    for _ in range(repeat):
        for fn, out in ((_stock, stock), (_ours, ours)):
            t0 = time.perf_counter()
            fn(path)
            out.append(time.perf_counter() - t0)
    return min(stock), min(ours)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for label, (n, size) in CASES.items():
            for comp in Compression:
                path = Path(tmp) / f"{comp.name}.mcap"
                _write(path, comp, n, size)
                assert _stock(path) == _ours(path)
                stock, ours = _best_pair(path, args.repeat)
                print(f"{label:24s} {comp.name:5s} stock {stock * 1e3:8.1f} ms  "
                      f"McapSource {ours * 1e3:8.1f} ms  ratio {stock / ours:.3f}")
                path.unlink()


if __name__ == "__main__":
    main()
