"""Sweep reading throughput vs plain mcap iteration, side by side, per chunk compression.

    .venv/bin/python bench/bench_readers.py [--sweeps 50] [--points 120000] [--repeat 15]
        [--breakdown] [--numpy-decode]

For each of none / lz4 / zstd, writes a log of `--sweeps` PointCloud2 sweeps (32-byte points:
x, y, z, intensity float32, t uint32 ns, ring uint16) with /tf at 20 Hz and a /tf_static mount,
then times, interleaved `--repeat` times:
  baseline: `mcap.reader.make_reader(f).iter_messages()` over the whole file (stock: no CRCs);
  readers:  `open_log(path).sweeps()` (read + CRC checks + decode + pose lookup, untwist off);
  crc:      the stock reader with `validate_crcs=True`, for information only.
Prints sweeps/s (median wall clock) for both and the median of the per-repeat ratios
readers/baseline (target >= 0.8) with their quartiles, the same in CPU time (all threads), and
readers against the stock reader with CRCs. Per-repeat wall ratios of the uncompressed log
spread widely on the 2-core VM (0.58-1.06 in one 30-repeat run), hence 15 repeats by default
and the quartiles, so that one run's median says something. The readers read ahead in a
thread: on an idle machine that thread runs on the second core and the wall ratio is the
figure; on a loaded one (the load average is printed) both threads share what the scheduler
gives this process, and the wall ratio falls towards the CPU ratio.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.reader import make_reader  # noqa: E402

from readers import open_log  # noqa: E402
from readers.framegraph import FrameGraph  # noqa: E402
from readers.mcap_io import McapSource  # noqa: E402
from readers.pointcloud2 import decode_pointcloud2  # noqa: E402
from readers.poses import PoseMessageReader  # noqa: E402
from readers.ros2_encode import pointcloud2, transform_stamped  # noqa: E402
from readers.transforms import from_xyz_yaw  # noqa: E402
from readers.writer import Compression, LogWriter  # noqa: E402

PC2, TF = "sensor_msgs/msg/PointCloud2", "tf2_msgs/msg/TFMessage"
DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "t", "ring"],
                  "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
                  "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})


def write_log(path: Path, n_sweeps: int, n_points: int, compression: Compression) -> None:
    rng = np.random.default_rng(0)
    t0, period = 1_700_000_000_000_000_000, 100_000_000
    cloud = np.zeros(n_points, DTYPE)
    ang = rng.uniform(-np.pi, np.pi, n_points)
    rad = rng.uniform(2, 80, n_points)
    cloud["x"], cloud["y"] = rad * np.cos(ang), rad * np.sin(ang)
    cloud["z"] = rng.normal(0, 1, n_points)
    cloud["intensity"] = rng.integers(0, 255, n_points)
    cloud["t"] = np.sort(rng.integers(0, period, n_points))
    cloud["ring"] = rng.integers(0, 128, n_points)
    with LogWriter(path, compression=compression) as w:
        w.write_ros2("/tf_static", TF, {"transforms": [transform_stamped(
            t0, "base_link", "lidar", from_xyz_yaw(1.0, 0, 1.8, 0))]}, t0)
        events = [(t0 + k * period // 2, "/tf") for k in range(2 * n_sweeps + 3)]
        events += [(t0 + i * period + 1, "/lidar") for i in range(n_sweeps)]
        for t, topic in sorted(events):
            if topic == "/tf":
                pose = from_xyz_yaw(10.0 * (t - t0) / 1e9, 0, 0, 0.1 * (t - t0) / 1e9)
                w.write_ros2("/tf", TF, {"transforms": [
                    transform_stamped(t, "odom", "base_link", pose)]}, t)
            else:
                cloud["x"] += 0.01  # not byte-identical sweeps, as in a real log
                w.write_ros2("/lidar", PC2, pointcloud2(t, "lidar", cloud), t)


def time_baseline(path: Path, validate_crcs: bool = False) -> tuple[float, float]:
    """(wall s, CPU s of this process)."""
    t, c = time.perf_counter(), time.process_time()
    with open(path, "rb") as f:
        for _ in make_reader(f, validate_crcs=validate_crcs).iter_messages():
            pass
    return time.perf_counter() - t, time.process_time() - c


def time_readers(path: Path) -> tuple[float, float, int]:
    t, c = time.perf_counter(), time.process_time()
    n = sum(1 for _ in open_log(path).sweeps())
    return time.perf_counter() - t, time.process_time() - c, n


def breakdown(path: Path, n_sweeps: int, repeat: int) -> str:
    """Median CPU ms per sweep of each stage (all threads), to see where the time goes.

    mcap / mcap+crc: the stock reader without / with CRC checks. McapSource: every message as
    bytes, one thread. views: the cloud payloads as views (what the sweep reader asks for), one
    thread. +decode: that and each cloud decoded into its points array. +tf: that and the
    /tf messages decoded and added to a FrameGraph. sweeps(no pose) / sweeps: `open_log` with
    its read-ahead thread, without poses / as timed above; and of the latter, the CPU of the
    consuming thread alone (decode + poses; the read-ahead thread reads and CRC-checks).
    """
    def cpu_ms(fn, clock=time.process_time) -> float:
        times = []
        for _ in range(repeat):
            c = clock()
            fn()
            times.append(clock() - c)
        return statistics.median(times) / n_sweeps * 1e3

    def views(decode: bool = False, tf: bool = False):
        reader, graph = PoseMessageReader(), FrameGraph()
        for schema, channel, message in McapSource(path).iter_messages(view_topics=["/lidar"]):
            if channel.topic == "/lidar":
                if decode:  # dropped at once, as a consumer of sweeps does
                    decode_pointcloud2(message.data)
            elif tf:
                reader.add(graph, schema, channel, message)

    parts = {
        "mcap": lambda: time_baseline(path), "mcap+crc": lambda: time_baseline(path, True),
        "McapSource": lambda: sum(1 for _ in McapSource(path).iter_messages()),
        "views": views, "+decode": lambda: views(True), "+tf": lambda: views(True, True),
        "sweeps(no pose)": lambda: sum(1 for _ in open_log(path, pose_source="none").sweeps()),
        "sweeps": lambda: sum(1 for _ in open_log(path).sweeps()),
    }
    out = "  ".join(f"{k} {cpu_ms(fn):.2f}" for k, fn in parts.items())
    main = cpu_ms(parts["sweeps"], time.thread_time)  # the decoding thread: the critical path
    return f"{out}  (sweeps: this thread {main:.2f}, read-ahead thread the rest)"


def _cpu_pressure() -> str:
    """Linux PSI: the share of time runnable tasks waited for a CPU (other jobs on the box)."""
    try:
        some = Path("/proc/pressure/cpu").read_text().split("\n")[0].split()
        return f", CPU pressure {some[1].split('=')[1]}% (avg10: tasks waiting for a core)"
    except (OSError, IndexError):
        return ""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sweeps", type=int, default=50)
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--breakdown", action="store_true",
                    help="also print CPU ms/sweep of each stage (see `breakdown`)")
    ap.add_argument("--numpy-decode", action="store_true",
                    help="decode with the numpy path (what a machine without the C kernel runs)")
    args = ap.parse_args()
    import readers.cloud as cloud

    cloud.use_compiled = not args.numpy_decode
    decode = "C kernel (readers._cdecode)" if cloud._cdecode is not None and cloud.use_compiled \
        else "numpy (the C kernel is " + ("off)" if cloud._cdecode is not None else "not built)")
    print(f"cloud decode: {decode}")
    print(f"{args.sweeps} sweeps x {args.points} points (32 B/point), median of {args.repeat}; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs{_cpu_pressure()}")
    print(f"{'compression':>11} {'MB':>7} {'mcap sweeps/s':>14} {'readers sweeps/s':>17} "
          f"{'ratio':>6} {'(quartiles)':>12} {'cpu ratio':>10} {'vs mcap+crc':>12}")
    with tempfile.TemporaryDirectory() as d:
        for comp in (Compression.NONE, Compression.LZ4, Compression.ZSTD):
            path = Path(d) / f"bench_{comp.name.lower()}.mcap"
            write_log(path, args.sweeps, args.points, comp)
            # So that no writeback of the log just written runs during the repeats (it took
            # 0.0-0.2 s and changed no median measurably, but it would share the cores).
            t_sync = time.perf_counter()
            os.sync()
            synced = time.perf_counter() - t_sync
            base, ours, crc, n = [], [], [], 0
            for _ in range(args.repeat):
                base.append(time_baseline(path))
                *dt, n = time_readers(path)
                ours.append(dt)
                crc.append(time_baseline(path, validate_crcs=True))
            assert n == args.sweeps, (n, args.sweeps)
            med = statistics.median
            walls = [b[0] / o[0] for b, o in zip(base, ours)]
            wall = med(walls)
            q1, _, q3 = statistics.quantiles(walls, n=4) if len(walls) > 1 else (wall,) * 3
            cpu = med(b[1] / o[1] for b, o in zip(base, ours))
            vs_crc = med(c[0] / o[0] for c, o in zip(crc, ours))
            b = args.sweeps / med(w for w, _ in base)
            o = args.sweeps / med(w for w, _ in ours)
            print(f"{comp.name.lower():>11} {path.stat().st_size / 1e6:7.1f} {b:14.1f} {o:17.1f} "
                  f"{wall:6.2f} {f'({q1:.2f}-{q3:.2f})':>12} {cpu:10.2f} {vs_crc:12.2f}"
                  f"   (os.sync after writing: {synced:.1f} s)")
            if args.breakdown:
                print(f"{'':>11} CPU ms/sweep: {breakdown(path, args.sweeps, args.repeat)}")
    print(f"load average at the end {os.getloadavg()[0]:.2f}{_cpu_pressure()}")



if __name__ == "__main__":
    main()
