"""`workbench view`: open a recording in rerun's viewer, serve it on the web, or screenshot it.

An `.rrd` is shown as recorded. An annotated `.motion.mcap` is first rendered through `viz`
(`render_motion_mcap`) into a temporary `.rrd`. The viewer is the `rerun` binary that ships
with rerun-sdk (`python -m rerun_cli`). Its servers bind 127.0.0.1 unless `bind` says otherwise.

Headless screenshots run the native viewer on a virtual X display with Mesa's software Vulkan
driver (lavapipe). System packages (Debian/Ubuntu): `xvfb` (provides `xvfb-run`) and
`mesa-vulkan-drivers`.
"""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
import tempfile
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from viz.motion_mcap import read_motion_frames
from viz.recorder import Recorder, VizConfig
from workbench.errors import (AmbiguousSourceError, InputError, MissingDependencyError,
                              ViewerError, WorkbenchError)

__all__ = ["HEADLESS_PACKAGES", "render_motion_mcap", "screenshot", "view", "viewer_command"]

HEADLESS_PACKAGES = ("xvfb", "mesa-vulkan-drivers")
_VULKAN_ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")


def _rerun() -> list[str]:
    return [sys.executable, "-m", "rerun_cli"]


def viewer_command(rrd: str | os.PathLike, *, web: bool = False, bind: str = "127.0.0.1",
                   port: int | None = None, web_port: int | None = None,
                   screenshot_to: str | os.PathLike | None = None,
                   window_size: str = "1600x900") -> list[str]:
    """The `rerun` command line that shows `rrd` (pure: nothing is started)."""
    # The native viewer takes a free gRPC port ("auto"); the web viewer needs a known one.
    grpc_port = str(port) if port else ("9876" if web else "auto")
    cmd = [*_rerun(), str(rrd), "--bind", bind, "--port", grpc_port]
    if web:
        cmd += ["--web-viewer", "--web-viewer-port", str(9090 if web_port is None else web_port)]
    if screenshot_to is not None:
        cmd += ["--screenshot-to", str(screenshot_to), "--window-size", window_size,
                "--hide-welcome-screen"]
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
    src = Path(src)
    if world_from_sensor is None and poses_from_log:
        world_from_sensor = _poses_from_log(src)
    with Recorder(dst, config=config, overwrite=overwrite, protect=(src,)) as rec:
        for sweep, frame in read_motion_frames(src, world_from_sensor=world_from_sensor):
            if config.frame_end is not None and frame.index > config.frame_end:
                break
            rec.log_frame(sweep, frame)
        return rec.frames_logged


def _check_headless() -> list[str]:
    """The command prefix that gives the viewer a display, or MissingDependencyError."""
    missing = []
    if not any(glob.glob(os.path.join(d, "*.json")) for d in _VULKAN_ICD_DIRS):
        missing.append("mesa-vulkan-drivers")
    prefix: list[str] = []
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        if shutil.which("xvfb-run") is None:
            missing.append("xvfb")
        # A screen much larger than the window: the pointer starts at the screen's centre,
        # outside the window, so no hover tooltip lands in the picture.
        prefix = ["xvfb-run", "-a", "-s", "-screen 0 8000x6000x24"]
    if missing:
        raise MissingDependencyError(
            f"--screenshot renders headless with Mesa's Vulkan driver on a virtual display; "
            f"missing system packages: {' '.join(missing)} "
            f"(Debian/Ubuntu: apt-get install -y {' '.join(HEADLESS_PACKAGES)})")
    return prefix


def screenshot(rrd: str | os.PathLike, out_png: str | os.PathLike, *,
               window_size: str = "1600x900", timeout_s: float = 300.0) -> Path:
    """Render `rrd` in the native viewer off-screen and save a PNG at `out_png` (atomically)."""
    from readers.writer import atomic_path

    prefix = _check_headless()
    out_png = Path(out_png)
    with atomic_path(out_png, overwrite=True) as tmp, tempfile.TemporaryDirectory() as d:
        shot = Path(d) / "screenshot.png"  # the viewer picks the format from the extension
        cmd = prefix + viewer_command(rrd, screenshot_to=shot, window_size=window_size)
        env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "error")}  # no warning toasts
        env.setdefault("XDG_RUNTIME_DIR", d)
        try:
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
        except subprocess.TimeoutExpired:
            raise ViewerError(f"the viewer did not save a screenshot within {timeout_s:g} s") \
                from None
        if run.returncode != 0 or not shot.exists():
            raise ViewerError(f"the viewer failed to save a screenshot (exit {run.returncode}): "
                              f"{run.stderr.strip()[-800:]}")
        shutil.copyfile(shot, tmp)
    return out_png


def view(path: str | os.PathLike, *, web: bool = False, bind: str = "127.0.0.1",
         port: int | None = None, web_port: int | None = None,
         screenshot_to: str | os.PathLike | None = None, config: VizConfig = VizConfig(),
         window_size: str = "1600x900") -> Path | None:
    """Show `path` (.rrd or annotated .mcap); with `screenshot_to`, save a PNG and return it.

    Frame range and decimation in `config` apply to an `.mcap` (rendered here); an `.rrd` is
    shown as it was recorded.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"expected an .rrd or an annotated .mcap file, {path} does not exist")
    suffix = path.suffix.lower()
    if suffix not in (".rrd", ".mcap"):
        raise InputError(f"expected an .rrd or an annotated .mcap file, got {path}")
    default = VizConfig()
    picked = [f for f in ("frame_start", "frame_end", "frame_every", "point_every", "max_points")
              if getattr(config, f) != getattr(default, f)]
    if suffix == ".rrd" and picked:
        raise InputError(f"frame range and decimation ({', '.join(picked)}) only apply when "
                         f"rendering an .mcap; {path} is an .rrd and is shown as recorded")
    if screenshot_to is not None:
        config = replace(config, collapse_panels=True)  # the picture shows only the views
    with tempfile.TemporaryDirectory(prefix="workbench-view-") as d:
        rrd = path
        if suffix == ".mcap":
            rrd = Path(d) / (path.stem + ".rrd")
            n = render_motion_mcap(path, rrd, config=config)
            if n == 0:
                raise InputError(f"{path}: no /motion/* frames in the chosen range")
        if screenshot_to is not None:
            return screenshot(rrd, screenshot_to, window_size=window_size)
        # Blocks until the viewer (or the web server) is closed; the temp .rrd lives until then.
        code = subprocess.call(viewer_command(rrd, web=web, bind=bind, port=port,
                                              web_port=web_port))
        if code not in (0, 130, -2):  # 130 / -SIGINT: Ctrl-C
            raise ViewerError(f"the rerun viewer exited with status {code}")
    return None
