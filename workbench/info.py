"""`workbench info`: what is in an MCAP log and whether it is healthy.

`log_info(path)` returns a `LogInfo`: channels (topic, schema, encoding, message count), schemas,
the time span, the detected LiDAR topics and pose sources (the same detection `open_log` uses),
the sweep rate and points per sweep from the first few sweeps of each LiDAR topic (never the
whole log), and the `LogHealth` of one full read (CRCs, truncation, time going backwards in file
order). `render(info)` prints it as rich tables; `info_to_json(info)` gives plain JSON.

A damaged log is reported, not refused: only a file that is not MCAP at all raises
(`NotMcapError`), and one with nothing salvageable (`CorruptLogError`).

ROS bags (a rosbag2 folder or `.db3`, a ROS 1 `.bag`) are described through the MCAP they convert
to (`readers.bags`): channels, schemas and sources are the bag's, `input_format` says what it
was, `size_bytes` is the bag's size, and chunks and health are those of the conversion (a bag that
cannot be read raises `CorruptLogError` instead).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from readers.bags import open_source
from readers.decoders import DECODERS, find_decoder
from readers.discovery import ChannelInfo, find_candidates
from readers.mcap_io import LogHealth, McapSource
from readers.sweep import TIME_FIELD
from workbench.errors import DecodeError

__all__ = ["LidarStats", "LogInfo", "SchemaInfo", "info_to_json", "log_info", "render"]


@dataclass(frozen=True)
class SchemaInfo:
    id: int
    name: str
    encoding: str
    size_bytes: int


@dataclass(frozen=True)
class LidarStats:
    """Sampled from the first `sampled` sweeps of one LiDAR topic."""

    topic: str
    schema_name: str
    sampled: int
    rate_hz: float | None  # 1 / median log-time step; None with fewer than 2 sweeps
    points_min: int
    points_mean: float
    points_max: int
    fields: tuple[str, ...]
    frame_id: str
    error: str = ""  # why decoding stopped, if it did


@dataclass(frozen=True)
class LogInfo:
    path: Path
    size_bytes: int
    read_mode: str  # "indexed" (summary usable) or "scan" (recovery path)
    profile: str
    library: str
    channels: tuple[ChannelInfo, ...]
    schemas: tuple[SchemaInfo, ...]
    message_count: int
    start_ns: int | None
    end_ns: int | None
    chunks: int
    compression: tuple[str, ...]
    lidar: tuple[LidarStats, ...]
    undecodable_lidar: tuple[str, ...]
    pose_sources: tuple[str, ...]  # `PoseSource.describe()` of each candidate
    health: LogHealth
    input_format: str = "mcap"  # or "rosbag2", "ros1 bag": converted to MCAP for reading
    # The logged ego motion against the scans' own over the sampled sweeps
    # (`workbench.odometry.PoseHealth.to_dict()` plus its `text`), or None with a `text` only.
    pose_health: dict | None = None

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


def _sample_lidar(source: McapSource, channel: ChannelInfo, n: int) -> LidarStats:
    decoder = find_decoder(channel.schema_encoding, channel.schema_name, DECODERS)
    assert decoder is not None
    times, counts, fields, frame, error = [], [], (), "", ""
    try:
        for _, _, message in itertools.islice(source.iter_messages([channel.topic]), n):
            cloud = decoder.decode(message.data)
            times.append(message.log_time)
            counts.append(len(cloud.points))
            fields, frame = cloud.fields, cloud.frame_id
    except DecodeError as e:
        error = str(e)
    steps = np.diff(np.asarray(times, dtype=np.int64))
    median_step = float(np.median(steps)) if len(steps) else 0.0
    counts_arr = np.asarray(counts or [0])
    return LidarStats(
        topic=channel.topic, schema_name=channel.schema_name, sampled=len(counts),
        rate_hz=1e9 / median_step if median_step > 0 else None,
        points_min=int(counts_arr.min()), points_mean=float(counts_arr.mean()),
        points_max=int(counts_arr.max()), fields=tuple(fields), frame_id=frame, error=error,
    )


def log_info(path: str | os.PathLike, *, sample_sweeps: int = 10,
             full_check: bool = True) -> LogInfo:
    """Describe the log at `path`. `full_check` reads every byte once (CRCs, time order);
    without it only the footer, summary and chunk headers are looked at."""
    with open_source(path) as source:
        return _describe(Path(path), source, sample_sweeps, full_check)


def _describe(path: Path, source: McapSource, sample_sweeps: int, full_check: bool) -> LogInfo:
    if full_check:
        source.check()
    counts = source.channel_message_counts
    channels = []
    for cid, ch in source.channels.items():
        schema = source.schemas.get(ch.schema_id)  # None: schemaless channel
        channels.append(ChannelInfo(ch.topic, schema.encoding if schema else "",
                                    schema.name if schema else "", ch.message_encoding,
                                    counts.get(cid, 0)))
    channels = tuple(sorted(channels, key=lambda c: c.topic))
    cands = find_candidates(channels, DECODERS)
    by_topic = {c.topic: c for c in channels}
    chunks = source.chunks
    header = source.header
    return LogInfo(
        path=path, size_bytes=_size_on_disk(source.input_path), read_mode=source.mode,
        profile=getattr(header, "profile", "") or "", library=getattr(header, "library", "") or "",
        channels=channels,
        schemas=tuple(SchemaInfo(s.id, s.name, s.encoding, len(s.data))
                      for s in sorted(source.schemas.values(), key=lambda s: s.id)),
        message_count=sum(counts.values()), start_ns=source.start_ns, end_ns=source.end_ns,
        chunks=len(chunks), compression=tuple(sorted({c.compression or "none" for c in chunks})),
        lidar=tuple(_sample_lidar(source, by_topic[c.topic], sample_sweeps)
                    for c in cands.lidar),
        undecodable_lidar=tuple(f"{c.topic} ({c.schema_name})" for c in cands.undecodable),
        pose_sources=tuple(p.describe() for p in cands.poses),
        health=source.health, input_format=source.input_format,
        pose_health=_pose_health(source, sample_sweeps) if cands.lidar and cands.poses else None,
    )


def _pose_health(source: McapSource, n: int) -> dict:
    """Register the first `n` sweeps to each other from their logged motion (annotate's
    default `--ego-motion refine`) and say how far the log's poses are from the scans'."""
    import warnings

    from readers import MissingPose, open_log
    from workbench.errors import WorkbenchError
    from workbench.odometry import EgoMotion

    try:
        log = open_log(source, untwist=True, on_missing_pose=MissingPose.SKIP)
        ego = EgoMotion()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the fallbacks are counted in the health
            for sweep in itertools.islice(log.sweeps(), n):
                ego.step(sweep)
    except WorkbenchError as e:
        return {"text": f"not checked: {e}"}
    return {**ego.health.to_dict(), "text": ego.health.describe()}


def _size_on_disk(path: Path) -> int:
    if path.is_dir():  # a rosbag2 folder
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def info_to_json(info: LogInfo) -> dict:
    """Plain JSON-able dict of everything in `info` (health included)."""
    out = dataclasses.asdict(info)
    out["path"] = str(info.path)
    out["duration_s"] = info.duration_s
    out["healthy"] = info.health.ok
    out["health_summary"] = info.health.describe()
    return out


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError


def _per_point_time(fields: tuple[str, ...]) -> str:
    """The time field the readers untwist with (decoded under `TIME_FIELD` whatever its name in
    the log), or none: then any other column, an `offset_ns` say, is plain data."""
    if TIME_FIELD in fields:
        return f"{TIME_FIELD}: sweeps are untwisted (de-skewed) with it"
    plain = [f for f in fields if f not in ("x", "y", "z", "intensity")]
    return ("none: sweeps are used as measured"
            + (f" ({', '.join(plain)}: plain columns)" if plain else ""))


def render(info: LogInfo, console=None) -> None:
    """Print `info` as rich tables on `console` (stdout by default)."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = console or Console()
    console.print(f"[bold]{info.path}[/bold]  {_size(info.size_bytes)}, {info.message_count} "
                  f"messages, {info.duration_s:.3f} s, {info.chunks} chunks "
                  f"({', '.join(info.compression) or 'no chunks'}), read: {info.read_mode}"
                  + (f", profile {info.profile!r}" if info.profile else "")
                  + (f", a {info.input_format} read as MCAP"
                     if info.input_format != "mcap" else ""))
    table = Table(title="Channels", title_justify="left")
    for col in ("topic", "schema", "encoding", "messages"):
        table.add_column(col, justify="right" if col == "messages" else "left")
    for c in info.channels:
        table.add_row(c.topic, c.schema_name or "(none)", c.message_encoding,
                      str(c.message_count))
    console.print(table)
    table = Table(title="Schemas", title_justify="left")
    for col in ("id", "name", "encoding", "bytes"):
        table.add_column(col)
    for s in info.schemas:
        table.add_row(str(s.id), s.name, s.encoding, str(s.size_bytes))
    console.print(table)
    for s in info.lidar:
        table = Table(title=f"LiDAR {s.topic}", title_justify="left", show_header=False)
        table.add_column("what")
        table.add_column("value")
        table.add_row("schema", s.schema_name)
        table.add_row("frame", s.frame_id or "-")
        table.add_row("sweep rate", f"{s.rate_hz:.2f} Hz" if s.rate_hz else "- (one sweep)")
        table.add_row("points/sweep", f"min {s.points_min}, mean {s.points_mean:.0f}, "
                                      f"max {s.points_max}")
        table.add_row("fields", ", ".join(s.fields))
        table.add_row("per-point time", _per_point_time(s.fields))
        table.add_row("sampled", f"first {s.sampled} sweeps"
                      + (f" (stopped: {s.error})" if s.error else ""))
        console.print(table)
    if not info.lidar:
        console.print("[yellow]LiDAR: no decodable point-cloud topic[/]")
    for u in info.undecodable_lidar:
        console.print(f"[yellow]point-cloud topic without a decoder: {u}[/]")
    console.print("Pose sources: " + ("; ".join(info.pose_sources) or "[yellow]none[/]"))
    if info.pose_health is not None:
        colour = "yellow" if info.pose_health.get("suspect") else "green"
        console.print(f"Pose health: [{colour}]{escape(info.pose_health['text'])}[/]")
    colour = "green" if info.health.ok and not info.health.time_backwards else "red"
    console.print("[bold]Health:[/bold]")
    for line in info.health.describe():
        console.print(f"  [{colour}]{line}[/]")
