"""`workbench view`: open a recording in rerun's viewer, serve it on the web, or screenshot it.

An `.rrd` is shown as recorded. An annotated `.motion.mcap` is first rendered through `viz`
(`render_motion_mcap`) into a temporary `.rrd`, with the same blueprint as `annotate --rrd`
writes. The viewer is the `rerun` binary that ships with rerun-sdk; it runs as a child that
ends with this process (`viz._child`). Its servers bind 127.0.0.1 unless `bind` says otherwise.
Screenshots: `viz.screenshot`.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from viz._child import ViewerProcess, rerun_binary
from viz.motion_mcap import read_motion_frames
from viz.recorder import Recorder, VizConfig
from viz.recording import read_recording
from viz.screenshot import HEADLESS_PACKAGES, screenshot
from workbench.errors import AmbiguousSourceError, InputError, ViewerError, WorkbenchError

__all__ = ["HEADLESS_PACKAGES", "render_motion_mcap", "screenshot", "view", "viewer_command"]


def viewer_command(rrd: str | os.PathLike, *, web: bool = False, bind: str = "127.0.0.1",
                   port: int | None = None, web_port: int | None = None) -> list[str]:
    """The `rerun` command line that shows `rrd` (pure: nothing is started)."""
    # The native viewer takes a free gRPC port ("auto"); the web viewer needs a known one.
    grpc_port = str(port) if port else ("9876" if web else "auto")
    cmd = [*rerun_binary(), str(rrd), "--bind", bind, "--port", grpc_port]
    if web:
        cmd += ["--web-viewer", "--web-viewer-port", str(9090 if web_port is None else web_port)]
    return cmd


def _poses_from_log(path: Path) -> Callable[[int], np.ndarray] | None:
    """world_from_sensor(t_ns) from the input records kept in an annotated log, or None.

    Streams the log's own sweeps alongside the motion frames (both in time order).
    """
    from readers import open_log
    from readers.decoders import DECODERS
    from readers.discovery import find_candidates, list_channels
    from readers.mcap_io import McapSource

    try:
        try:
            log = open_log(path)
        except AmbiguousSourceError:
            # The annotated log's own /motion/points is a cloud too: use the input's.
            cands = find_candidates(list_channels(McapSource(path)), DECODERS)
            inputs = [c.topic for c in cands.lidar if not c.topic.startswith("/motion/")]
            if len(inputs) != 1:
                raise
            log = open_log(path, lidar_topic=inputs[0])
        if log.lidar_topic.startswith("/motion/"):
            return None
    except WorkbenchError as e:
        warnings.warn(f"{path}: no ego poses ({e}); drawing every sweep at the world origin")
        return None
    sweeps: Iterator = iter(log.sweeps())
    last = {"t": None, "pose": np.eye(4)}

    def world_from_sensor(t_ns: int) -> np.ndarray:
        while last["t"] is None or last["t"] < t_ns:
            s = next(sweeps, None)
            if s is None:
                break
            last["t"], last["pose"] = s.t_ns, s.world_from_sensor
        return last["pose"]

    return world_from_sensor


def render_motion_mcap(src: str | os.PathLike, dst: str | os.PathLike, *,
                       config: VizConfig = VizConfig(), overwrite: bool = False,
                       world_from_sensor: Callable[[int], np.ndarray] | None = None,
                       poses_from_log: bool = True) -> int:
    """Render an annotated log's `/motion/*` channels into `dst` (.rrd); returns frames logged.

    Poses come from `world_from_sensor`, else from the log's own LiDAR and pose records
    (`poses_from_log`), else every sweep sits at the world origin.
    """
    from readers.mcap_io import McapSource

    src = Path(src)
    McapSource(src)  # no MCAP log at all: that error, before any warning about its poses
    if world_from_sensor is None and poses_from_log:
        world_from_sensor = _poses_from_log(src)
    with Recorder(dst, config=config, overwrite=overwrite, protect=(src,)) as rec:
        for sweep, frame in read_motion_frames(src, world_from_sensor=world_from_sensor):
            if config.frame_end is not None and frame.index > config.frame_end:
                break
            rec.log_frame(sweep, frame)
        return rec.frames_logged


def view(path: str | os.PathLike, *, web: bool = False, bind: str = "127.0.0.1",
         port: int | None = None, web_port: int | None = None,
         screenshot_to: str | os.PathLike | None = None, frame: int | None = None,
         config: VizConfig = VizConfig(), window_size: str = "1600x900") -> Path | None:
    """Show `path` (.rrd or annotated .mcap); with `screenshot_to`, save a PNG and return it.

    Frame range and decimation in `config` apply to an `.mcap` (rendered here); an `.rrd` is
    shown as it was recorded, and is read once before the viewer starts, so that a file rerun
    cannot load is an InputError rather than the viewer's error page. `frame` is the frame a
    screenshot shows (default: the one with the most moving objects).
    """
    path = Path(path)
    if path.is_dir() or path.suffix.lower() in (".bag", ".db3"):
        kind = "a ROS 1 bag" if path.suffix.lower() == ".bag" else "a rosbag2 log"
        raise InputError(f"{path} is {kind}, not annotated yet: `workbench annotate {path}` "
                         f"writes an annotated .motion.mcap (every message of the bag plus the "
                         f"motion channels), which `workbench view` shows")
    if not path.is_file():
        raise InputError(f"expected an .rrd or an annotated .mcap file, {path} does not exist")
    suffix = path.suffix.lower()
    if suffix not in (".rrd", ".mcap"):
        raise InputError(f"expected an .rrd or an annotated .mcap file, got {path}")
    if frame is not None and screenshot_to is None:
        raise InputError("--frame picks the frame of a --screenshot; the viewer opens at the "
                         "recording's last frame")
    default = VizConfig()
    picked = [f for f in ("frame_start", "frame_end", "frame_every", "point_every", "max_points")
              if getattr(config, f) != getattr(default, f)]
    if suffix == ".rrd" and picked:
        raise InputError(f"frame range and decimation ({', '.join(picked)}) only apply when "
                         f"rendering an .mcap; {path} is an .rrd and is shown as recorded")
    with tempfile.TemporaryDirectory(prefix="workbench-view-") as d:
        rrd = path
        if suffix == ".mcap":
            rrd = Path(d) / (path.stem + ".rrd")
            n = render_motion_mcap(path, rrd, config=config)
            if n == 0:
                raise InputError(f"{path}: no /motion/* frames in the chosen range (a log "
                                 f"that is not annotated has none: `workbench annotate {path}` "
                                 f"first)")
        if screenshot_to is not None:
            return screenshot(rrd, screenshot_to, frame=frame, window_size=window_size)
        read_recording(rrd)
        # Blocks until the viewer (or the web server) is closed; the temp .rrd lives until then.
        with ViewerProcess(viewer_command(rrd, web=web, bind=bind, port=port,
                                          web_port=web_port)) as viewer:
            code = viewer.wait()
        if code != 0:
            raise ViewerError(f"the rerun viewer exited with status {code}")
    return None
