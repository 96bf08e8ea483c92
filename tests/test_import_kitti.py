"""`workbench import kitti` on the shared KITTI odometry sample (sequence 00, frames 0-5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from readers.transforms import invert, transform_points
from tests._ros2_readback import cloud_array, read_ros2, tf_pose
from workbench.errors import DatasetLayoutError, OutputExistsError
from workbench.importers import import_kitti
from workbench.importers.kitti import read_calib_tr, read_poses

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-odometry-00"
needs_kitti = pytest.mark.skipif(not KITTI.is_dir(), reason=f"KITTI sample absent ({KITTI})")


@pytest.fixture(scope="module")
def kitti_log(tmp_path_factory):
    if not KITTI.is_dir():
        pytest.skip(f"KITTI sample absent ({KITTI})")
    out = tmp_path_factory.mktemp("kitti") / "kitti00.mcap"
    summary = import_kitti(KITTI, out)
    return summary, read_ros2(out)


def _clouds_and_poses(log):
    clouds = [cloud_array(m) for _, m in log["/lidar/points"]]
    poses = [tf_pose(m.transforms[0]) for _, m in log["/tf"]]
    return clouds, poses


def _median_nn(prev_xyz, curr_xyz, prev_from_curr):
    """Median distance from static-looking points of `curr` (5-30 m, off the ground) to `prev`."""
    r = np.linalg.norm(curr_xyz[:, :2], axis=1)
    # z > -1.2 m drops the ground (sensor ~1.73 m up): its ring pattern is the same in every
    # sweep, so it would look aligned even without a pose.
    keep = (r > 5) & (r < 30) & (curr_xyz[:, 2] > -1.2)
    moved = transform_points(prev_from_curr, curr_xyz[keep].astype(np.float64))
    return float(np.median(cKDTree(prev_xyz).query(moved)[0]))


def _xyz(cloud):
    return np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float64)


@needs_kitti
def test_writes_six_sweeps_of_kitti_points(kitti_log):
    """Six PointCloud2 sweeps of ~124k x, y, z, intensity points in frame velodyne."""
    summary, log = kitti_log
    assert summary.sweeps == 6 and len(log["/lidar/points"]) == 6
    for _, msg in log["/lidar/points"]:
        assert msg.header.frame_id == "velodyne"
        assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity"]
        assert 115_000 < msg.width * msg.height < 130_000


@needs_kitti
def test_points_are_the_bin_files_bit_for_bit(kitti_log):
    """The first sweep's payload equals 000000.bin (no returns in it are zero or non-finite)."""
    _, log = kitti_log
    raw = (KITTI / "sequences/00/velodyne/000000.bin").read_bytes()
    assert bytes(log["/lidar/points"][0][1].data) == raw


@needs_kitti
def test_times_follow_times_txt(kitti_log):
    """Sweep stamps are times.txt seconds in ns from the documented epoch, one /tf per sweep."""
    summary, log = kitti_log
    times_s = np.loadtxt(KITTI / "sequences/00/times.txt")
    stamps = np.array([t for t, _ in log["/lidar/points"]])
    np.testing.assert_array_equal(stamps - summary.start_ns, np.round(times_s * 1e9).astype(int))
    assert [t for t, _ in log["/tf"]] == stamps.tolist()


@needs_kitti
def test_world_is_z_up_and_starts_at_the_sensor(kitti_log):
    """Frame 0's pose is ~identity and the car drives along +x of the world (REP-103)."""
    _, log = kitti_log
    _, poses = _clouds_and_poses(log)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
    assert poses[-1][0, 3] > 3.0 and abs(poses[-1][2, 3]) < 0.5


@needs_kitti
def test_static_structure_aligns_with_the_logged_poses(kitti_log):
    """With the logged poses consecutive sweeps align to < 0.1 m, far better than without."""
    _, log = kitti_log
    clouds, poses = _clouds_and_poses(log)
    for i in range(len(clouds) - 1):
        prev, curr = _xyz(clouds[i]), _xyz(clouds[i + 1])
        aligned = _median_nn(prev, curr, invert(poses[i]) @ poses[i + 1])
        unaligned = _median_nn(prev, curr, np.eye(4))
        assert aligned < 0.1, (i, aligned)
        assert aligned < 0.6 * unaligned, (i, aligned, unaligned)


@needs_kitti
def test_wrong_calibration_does_not_align():
    """Control: cam0 poses used without the Tr conjugation misalign sweeps by > 0.3 m."""
    cam = read_poses(KITTI / "poses/00.txt")
    prev, curr = (np.fromfile(KITTI / f"sequences/00/velodyne/{i:06d}.bin", np.float32)
                  .reshape(-1, 4)[:, :3].astype(np.float64) for i in (0, 1))
    assert read_calib_tr(KITTI / "sequences/00/calib.txt").shape == (4, 4)
    assert _median_nn(prev, curr, invert(cam[0]) @ cam[1]) > 0.3


def test_missing_layout_is_a_clear_error(tmp_path):
    """A folder without sequences/<seq>/velodyne gets a DatasetLayoutError naming the path."""
    with pytest.raises(DatasetLayoutError, match="velodyne"):
        import_kitti(tmp_path, tmp_path / "out.mcap")


@needs_kitti
def test_refuses_to_overwrite(tmp_path):
    """An existing output is kept unless overwrite is asked for."""
    out = tmp_path / "log.mcap"
    out.write_bytes(b"keep")
    with pytest.raises(OutputExistsError):
        import_kitti(KITTI, out)
    assert out.read_bytes() == b"keep"


@needs_kitti
def test_open_log_reads_the_import(tmp_path):
    """readers.open_log finds the cloud and /tf and gives inv(Tr) @ P_i @ Tr per sweep."""
    from readers import open_log

    out = tmp_path / "k.mcap"
    import_kitti(KITTI, out)
    sweeps = list(open_log(out).sweeps())
    tr = read_calib_tr(KITTI / "sequences/00/calib.txt")
    expected = invert(tr) @ read_poses(KITTI / "poses/00.txt")[:6] @ tr
    assert len(sweeps) == 6 and sweeps[0].fields == ("x", "y", "z", "intensity")
    np.testing.assert_allclose(np.stack([s.world_from_sensor for s in sweeps]), expected,
                               atol=1e-6)
