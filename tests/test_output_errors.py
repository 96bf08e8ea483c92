"""A full disk while writing an output: a typed error naming the output, no file at its path, no
temp file left beside it, and (on the command line) `error: ...` with exit code 2, not a
traceback. The disk is made "full" for real: a child process runs under a file-size limit
(RLIMIT_FSIZE; Python ignores SIGXFSZ, so writes past the limit fail with EFBIG)."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def write_log(path: str) -> None:
    """A deterministic 3 MB log (uncompressed clouds): the same bytes every time."""
    from readers.ros2_encode import pointcloud2
    from readers.writer import Compression, LogWriter

    cloud = np.zeros(60_000, [("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])
    cloud["x"] = np.arange(60_000, dtype=np.float32)
    with LogWriter(path, compression=Compression.NONE) as w:
        for k in range(3):
            w.write_ros2("/lidar", "sensor_msgs/msg/PointCloud2", pointcloud2(k, "lidar", cloud), k)


def _run_limited(args: list[str], limit: int) -> subprocess.CompletedProcess:
    def limit_file_size() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    return subprocess.run(args, capture_output=True, text=True, cwd=ROOT, env=env, timeout=300,
                          preexec_fn=limit_file_size)


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("where", ["body", "footer"])
def test_log_writer_on_a_full_disk_leaves_nothing(tmp_path, where) -> None:
    """Failing in the middle, or only at the summary and footer (the last bytes), raises
    OutputWriteError naming the output; the half-written file is never renamed into place."""
    ref = tmp_path / "ref" / "log.mcap"
    ref.parent.mkdir()
    write_log(str(ref))
    size = ref.stat().st_size
    limit = size // 2 if where == "body" else size - 16
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); from tests.test_output_errors "
            f"import write_log\nfrom workbench.errors import OutputWriteError\ntry:\n"
            f"    write_log({str(out_dir / 'log.mcap')!r})\nexcept OutputWriteError as e:\n"
            f"    print('OutputWriteError:', e); sys.exit(7)\n")
    run = _run_limited([sys.executable, "-c", code], limit)
    assert run.returncode == 7, run.stdout + run.stderr
    assert f"writing {out_dir / 'log.mcap'} failed: File too large" in run.stdout
    assert _leftovers(out_dir) == []


def test_annotate_on_a_full_disk_says_so_and_leaves_nothing(tmp_path) -> None:
    """`workbench annotate` with too little room: `error: writing OUT failed`, exit 2, no
    traceback, the output folder as it was, the input untouched."""
    src = tmp_path / "in.mcap"
    write_log(str(src))
    before = src.read_bytes()
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "in.motion.mcap"
    workbench = Path(sys.executable).with_name("workbench")
    run = _run_limited([str(workbench), "annotate", str(src), "-o", str(out), "--quiet",
                        "--no-ego-motion"], limit=len(before) // 2)
    assert run.returncode == 2, run.stdout + run.stderr
    assert f"error: writing {out} failed: File too large" in run.stderr
    assert "Traceback" not in run.stderr and "│" not in run.stderr  # no (rich) traceback
    assert _leftovers(out_dir) == []
    assert src.read_bytes() == before
