"""Headless screenshots of a recording, taken once it has loaded, at a chosen frame.

The `rerun` viewer runs headless (`--headless`: an off-screen window, no display server) on
Mesa's software Vulkan driver (lavapipe, Debian/Ubuntu package `mesa-vulkan-drivers`), and is
driven through its viewer-control API (`rerun.Viewer`):
1. the `.rrd` is validated and summarised first (`viz.recording`), which picks the frame;
2. the viewer loads the file into memory, not through its catalog: a catalogued file is
   fetched chunk by chunk on demand, and its pictures show whatever had arrived
   ("Downloaded 77.7 MiB / 83.1 MiB");
3. "loaded" is: nothing left in the viewer's `loading` list and its `frame` timeline spans the
   recording's first to last frame;
4. the time cursor is set to the frame, paused;
5. pictures are taken until two in a row are identical: the 3D view's camera settles over the
   first few painted frames after a load. On the simulated demo (60 MB, 80 frames, 1600 x 900)
   the second picture already matched the third; the first differed in 5% of its pixels.
The viewer gets its own empty config, data and cache folders, so a user's saved settings
neither change the picture nor are changed by it.
"""

from __future__ import annotations

import glob
import os
import socket
import tempfile
import time
from pathlib import Path

from viz._child import ViewerProcess, rerun_binary
from viz.recording import read_recording
from workbench.errors import MissingDependencyError, ViewerError

__all__ = ["HEADLESS_PACKAGES", "check_headless", "screenshot"]

HEADLESS_PACKAGES = ("mesa-vulkan-drivers",)
_VULKAN_ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")
_MAX_PICTURES = 12


def check_headless(icd_dirs: tuple[str, ...] = _VULKAN_ICD_DIRS) -> None:
    """MissingDependencyError unless a Vulkan driver is installed (lavapipe will do)."""
    if not any(glob.glob(os.path.join(d, "*.json")) for d in icd_dirs):
        raise MissingDependencyError(
            "--screenshot renders headless with a Vulkan driver (Mesa's software one will do); "
            f"none found in {', '.join(icd_dirs)}: missing system package "
            f"{' '.join(HEADLESS_PACKAGES)} (Debian/Ubuntu: apt-get install -y "
            f"{' '.join(HEADLESS_PACKAGES)})")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stderr_tail(path: Path, n_chars: int = 600) -> str:
    """The viewer's error lines (its first-run analytics notice left out), or its last words."""
    lines = path.read_text(errors="replace").splitlines() if path.exists() else []
    errors = [ln for ln in lines if "ERROR" in ln or "panicked" in ln]
    return " ".join(" ".join(errors or lines[-3:]).split())[-n_chars:]


def screenshot(rrd: str | os.PathLike, out_png: str | os.PathLike, *, frame: int | None = None,
               window_size: str = "1600x900", timeout_s: float = 300.0) -> Path:
    """Render `rrd` at `frame` (default: the most moving objects) and save a PNG at `out_png`.

    Raises InputError for a file rerun cannot read or a frame it does not hold, and ViewerError
    when the viewer fails to start, load or paint within `timeout_s`.
    """
    import rerun as rr

    from readers.writer import atomic_path

    summary = read_recording(rrd)
    frame = summary.pick_frame(frame)
    check_headless()
    deadline = time.monotonic() + timeout_s
    out_png = Path(out_png)
    with tempfile.TemporaryDirectory(prefix="workbench-shot-") as d:
        port = _free_port()
        env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "error"),
               "RUST_LOG_STYLE": "never",
               **{k: d for k in ("XDG_RUNTIME_DIR", "XDG_CONFIG_HOME", "XDG_DATA_HOME",
                                 "XDG_CACHE_HOME")}}
        err_path = Path(d) / "viewer.stderr"
        cmd = [*rerun_binary(), "--headless", "--bind", "127.0.0.1", "--port", str(port),
               "--window-size", window_size, "--hide-welcome-screen"]
        with open(err_path, "wb") as err, \
                ViewerProcess(cmd, env=env, stdout=err, stderr=err) as child:
            def fail(what: str) -> ViewerError:
                code = child.poll()
                status = "still running" if code is None else f"exit {code}"
                return ViewerError(f"the headless viewer {what} ({status}): "
                                   f"{_stderr_tail(err_path)}")

            viewer = None
            while viewer is None:
                if child.poll() is not None:
                    raise fail("did not start")
                if time.monotonic() > deadline:
                    raise fail(f"did not answer within {timeout_s:g} s")
                try:
                    viewer = rr.Viewer(f"rerun+http://127.0.0.1:{port}/relay")
                    viewer.get_state()
                except Exception:  # not listening yet: rerun raises plain RuntimeErrors
                    viewer = None
                    time.sleep(0.1)
            try:
                viewer.set_settings({"use_viewer_catalog": False, "show_notification_toasts": False})
                viewer.open(str(Path(rrd).resolve()))
                _wait_loaded(viewer, summary.frames, deadline)
                if frame is not None:
                    viewer.set_time("frame", sequence=frame, play_state="paused")
                png = _settled_picture(viewer, deadline)
                state = viewer.get_state()
            except TimeoutError as e:
                raise fail(str(e)) from None
            except (RuntimeError, ConnectionError) as e:  # what rerun's client raises
                raise fail(f"failed: {' '.join(str(e).split())[:300]}") from None
            if frame is not None:
                shown = [(r.current_timeline, r.current_time) for r in state.recordings
                         if r.store_id == state.active_recording]
                if shown != [("frame", frame)]:
                    raise fail(f"shows {shown} instead of frame {frame}")
        with atomic_path(out_png, overwrite=True) as tmp:
            tmp.write_bytes(png)
    return out_png


def _wait_loaded(viewer, frames: tuple[int, ...], deadline: float) -> None:
    """Until nothing is loading and the active recording's `frame` timeline spans `frames`."""
    while True:
        state = viewer.get_state()
        recordings = [r for r in state.recordings if r.store_id == state.active_recording]
        spans = {t.name: (t.start, t.end) for r in recordings for t in r.timelines}
        arrived = not frames or spans.get("frame") == (frames[0], frames[-1])
        if not state.loading and recordings and spans and arrived:
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"did not finish loading (still loading {state.loading}, "
                               f"frame span {spans.get('frame')}, expected "
                               f"{(frames[0], frames[-1]) if frames else 'any'})")
        time.sleep(0.1)


def _settled_picture(viewer, deadline: float) -> bytes:
    """The viewer's PNG once two pictures in a row are the same.

    A picture that the software renderer does not finish within the viewer's own wait (a busy
    machine) is asked for again; it is not a failure until `_MAX_PICTURES` tries have gone.
    """
    previous, failure = None, None
    for _ in range(_MAX_PICTURES):
        if time.monotonic() > deadline:
            break
        try:
            png = viewer.take_screenshot()
        except (RuntimeError, ConnectionError) as e:
            previous, failure = None, " ".join(str(e).split())[:200]
            continue
        if png == previous:  # one encoder, one setting: the same pixels give the same bytes
            return png
        previous = png
    raise TimeoutError(f"never painted the same picture twice in {_MAX_PICTURES} tries"
                       + (f" (last failure: {failure})" if failure else ""))
