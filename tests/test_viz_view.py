"""`workbench view`: bad recordings fail before a viewer starts, the viewer's children end with
it, and screenshots show the loaded recording at the chosen frame (checked on the decoded PNG)."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import psutil
import pytest

from tests.test_viz import GRID, make_pair
from viz import Recorder, VizConfig
from viz.colors import velocity_rgb
from workbench.errors import InputError, MissingDependencyError
from workbench.frame import MotionObject

WORKBENCH = [sys.executable, "-m", "workbench.cli"]
# Frame k's whole velocity grid points one way, so its BEV image is one hue; frame 1 has the
# most moving objects.
DIRECTIONS = {0: (8.0, 0.0), 1: (0.0, 8.0), 2: (-8.0, 0.0)}
MOVERS = {0: 1, 1: 3, 2: 2}


def _headless_or_skip() -> None:
    from viz.screenshot import check_headless
    try:
        check_headless()
    except MissingDependencyError as e:
        pytest.skip(f"screenshots need a Vulkan driver: {e}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


def write_hue_recording(path: Path) -> None:
    """Three frames; frame k's BEV image is the hue of DIRECTIONS[k], with MOVERS[k] movers."""
    H, W = GRID.shape
    with Recorder(path, config=VizConfig(max_speed_mps=8.0)) as rec:
        for k, (vx, vy) in DIRECTIONS.items():
            sweep, frame = make_pair(k)
            velocity = np.stack([np.full((H, W), vx), np.full((H, W), vy)]).astype(np.float32)
            objects = [MotionObject(np.array([1.0 * m, 0.0, 0.5]), np.array([1.0, 1.0, 1.0]),
                                    0.0, np.array([vx, vy]), track_id=m)
                       for m in range(MOVERS[k])]
            rec.log_frame(sweep, replace(frame, velocity=velocity, objects=objects))


def hue_pixels(png: Path, k: int) -> int:
    """How many pixels of the PNG have frame k's colour (within a few levels)."""
    import matplotlib.image as mpimg
    rgb = (mpimg.imread(png)[..., :3] * 255).round().astype(int)  # (h, w, 3)
    want = velocity_rgb(np.float32(DIRECTIONS[k][0]), np.float32(DIRECTIONS[k][1]),
                        max_speed_mps=8.0).astype(int)
    return int((np.abs(rgb - want).max(axis=-1) <= 6).sum())


# -- recordings that rerun cannot read --------------------------------------------------------
def test_an_empty_rrd_is_a_one_line_error_and_no_picture(tmp_path):
    """`view empty.rrd --screenshot` exits 2 with one `error:` line naming the file."""
    (tmp_path / "empty.rrd").write_bytes(b"")
    run = subprocess.run([*WORKBENCH, "view", str(tmp_path / "empty.rrd"), "--screenshot",
                          str(tmp_path / "out.png")], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "empty.rrd" in lines[0]
    assert "not a readable rerun recording" in lines[0]
    assert not (tmp_path / "out.png").exists()


def test_a_random_rrd_is_an_input_error_before_any_viewer(tmp_path):
    """Random bytes are refused by rerun's reader, whether shown or screenshotted."""
    from viz.view import view
    (tmp_path / "noise.rrd").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(InputError, match="not a readable rerun recording.*RRF2"):
        view(tmp_path / "noise.rrd")
    with pytest.raises(InputError, match="not a readable rerun recording"):
        view(tmp_path / "noise.rrd", screenshot_to=tmp_path / "out.png")


def test_frame_must_be_in_the_recording(tmp_path):
    """--frame names a frame the recording logged, else an error says which it holds."""
    from viz.recording import read_recording
    write_hue_recording(tmp_path / "a.rrd")
    summary = read_recording(tmp_path / "a.rrd")
    assert summary.frames == (0, 1, 2) and summary.moving_objects == (1, 3, 2)
    assert summary.pick_frame(None) == 1 and summary.pick_frame(2) == 2
    with pytest.raises(InputError, match="no frame 7; it holds frames 0..2"):
        summary.pick_frame(7)


# -- the viewer's children ---------------------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_view_web_children_end_with_it(tmp_path, sig):
    """A signal to `view --web` stops its rerun servers: no child left, both ports free."""
    write_hue_recording(tmp_path / "a.rrd")
    grpc, http = _free_port(), _free_port()
    proc = subprocess.Popen([*WORKBENCH, "view", str(tmp_path / "a.rrd"), "--web", "--port",
                             str(grpc), "--web-port", str(http)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        while not (_listening(grpc) and _listening(http)):
            assert proc.poll() is None, proc.stderr.read().decode(errors="replace")
            time.sleep(0.2)
        children = psutil.Process(proc.pid).children(recursive=True)
        assert children, "the viewer runs as a child process"
        proc.send_signal(sig)
        assert proc.wait(timeout=60) == 128 + sig
    finally:
        if proc.poll() is None:
            proc.kill()
    _, alive = psutil.wait_procs(children, timeout=10)
    assert [p.pid for p in alive if p.status() != psutil.STATUS_ZOMBIE] == []
    for port in (grpc, http):
        assert not _listening(port)
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))  # the next `view --web` can take it


# -- screenshots ------------------------------------------------------------------------------
def test_screenshot_shows_the_frame_with_the_most_movers(tmp_path):
    """By default the picture is frame 1's (3 movers): its hue fills the BEV, the others absent."""
    _headless_or_skip()
    import matplotlib.image as mpimg

    from viz.view import view
    write_hue_recording(tmp_path / "a.rrd")
    out = view(tmp_path / "a.rrd", screenshot_to=tmp_path / "a.png", window_size="640x360")
    assert mpimg.imread(out).shape[:2] == (360, 640)
    shown, others = hue_pixels(out, 1), [hue_pixels(out, k) for k in (0, 2)]
    assert shown > 5_000 and max(others) < shown / 10, (shown, others)


def test_screenshot_shows_the_frame_asked_for(tmp_path):
    """`frame=2` shows frame 2's hue, not the default frame's."""
    _headless_or_skip()
    from viz.screenshot import screenshot
    write_hue_recording(tmp_path / "a.rrd")
    out = screenshot(tmp_path / "a.rrd", tmp_path / "a.png", frame=2, window_size="640x360")
    shown, others = hue_pixels(out, 2), [hue_pixels(out, k) for k in (0, 1)]
    assert shown > 5_000 and max(others) < shown / 10, (shown, others)


@pytest.mark.parametrize("name", ["drive.bag", "drive.db3", "rosbag2_folder"])
def test_viewing_a_bag_says_to_annotate_it_first(tmp_path, name):
    """A bag or a rosbag2 log has no motion channels yet: the error says how to get them."""
    from viz.view import view

    path = tmp_path / name
    path.mkdir() if "." not in name else path.write_bytes(b"#ROSBAG V2.0\n")
    with pytest.raises(InputError, match="workbench annotate"):
        view(path)
