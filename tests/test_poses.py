"""Pose sources, the TF tree and pose interpolation."""

from __future__ import annotations

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from scipy.spatial.transform import Rotation, Slerp

from readers import PoseTrack, open_log
from readers.framegraph import FrameGraph
from readers.ros2_encode import header, pointcloud2, transform_stamped
from readers.transforms import from_xyz_yaw, to_quat_xyzw, yaw_of
from readers.writer import LogWriter
from tests._readers import PC2, TF, ring_cloud, write_drive
from tests.test_foxglove_cloud import _stamp, _tf
from workbench.errors import ExtrapolationError, PoseError

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


def _pose_msg(pose: np.ndarray) -> dict:
    q, t = to_quat_xyzw(pose)
    return {"position": dict(zip("xyz", t)), "orientation": dict(zip("xyzw", q))}


def _odom(t_ns: int, parent: str, child: str, pose: np.ndarray) -> dict:
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    return {"header": header(t_ns, parent), "child_frame_id": child,
            "pose": {"pose": _pose_msg(pose), "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": zero, "angular": zero}, "covariance": [0.0] * 36}}


def _drive(t_ns: int) -> np.ndarray:
    s = (t_ns - T0) / 1e9
    return from_xyz_yaw(8.0 * s, 1.0 * s, 0.0, 0.2 * s)


MOUNT = from_xyz_yaw(1.2, 0.0, 1.9, 0.05)


def _single_pose_log(path, write_pose, *, mount: bool = True) -> list[int]:
    """Poses every 50 ms via `write_pose(w, t)`, clouds in frame lidar at 3 times."""
    times = [T0 + 70 * MS, T0 + 120 * MS, T0 + 170 * MS]
    with LogWriter(path) as w:
        if mount:
            w.write_ros2("/tf_static", TF, {"transforms": [
                transform_stamped(T0, "base_link", "lidar", MOUNT)]}, T0)
        events = [(T0 + k * 50 * MS, None) for k in range(6)] + [(t, "c") for t in times]
        for t, kind in sorted(events, key=lambda e: e[0]):
            if kind is None:
                write_pose(w, t)
            else:
                w.write_ros2("/lidar", PC2, pointcloud2(t, "lidar", ring_cloud()), t)
    return times


def test_tf_chain_with_static_mount(tmp_path):
    """map -> odom -> base_link -> lidar (static) resolves to world_from_lidar in map."""
    truth = write_drive(tmp_path / "a.mcap", yaw_rate=0.0, tf_per_sweep=2)
    log = open_log(tmp_path / "a.mcap")
    sweeps = list(log.sweeps())
    assert log.world_frame == "map" and len(sweeps) == len(truth)
    for s, want in zip(sweeps, truth):
        np.testing.assert_allclose(s.world_from_sensor, want, atol=1e-9)


def test_named_world_frame_below_the_root(tmp_path):
    """world_frame="odom" expresses poses in odom although map is the tree's root."""
    map_from_odom = from_xyz_yaw(100.0, -20.0, 0.0, 0.7)
    truth = write_drive(tmp_path / "a.mcap", map_from_odom=map_from_odom)
    log = open_log(tmp_path / "a.mcap", world_frame="odom")
    for s, want in zip(log.sweeps(), truth):
        np.testing.assert_allclose(map_from_odom @ s.world_from_sensor, want, atol=1e-9)
    assert log.world_frame == "odom"


def test_odometry_source_uses_static_mount(tmp_path):
    """nav_msgs/Odometry gives odom_from_base_link; the /tf_static mount reaches the lidar."""
    path = tmp_path / "odom.mcap"
    times = _single_pose_log(path, lambda w, t: w.write_ros2(
        "/odom", "nav_msgs/msg/Odometry", _odom(t, "odom", "base_link", _drive(t)), t))
    log = open_log(path)
    assert log.pose_source.name == "/odom" and "/tf_static" in log.pose_source.describe()
    for s, t in zip(log.sweeps(), times):
        np.testing.assert_allclose(s.world_from_sensor[:3, 3], (_drive(t) @ MOUNT)[:3, 3],
                                   atol=2e-3)  # linear interpolation of an arc, 50 ms steps
        assert abs(yaw_of(s.world_from_sensor) - yaw_of(_drive(t) @ MOUNT)) < 1e-9


def test_pose_stamped_describes_the_mount_top(tmp_path):
    """geometry_msgs/PoseStamped is the pose of the top of the lidar's static mount chain."""
    path = tmp_path / "ps.mcap"
    times = _single_pose_log(path, lambda w, t: w.write_ros2(
        "/pose", "geometry_msgs/msg/PoseStamped",
        {"header": header(t, "map"), "pose": _pose_msg(_drive(t))}, t))
    sweeps = list(open_log(path).sweeps())
    for s, t in zip(sweeps, times):
        assert abs(yaw_of(s.world_from_sensor) - yaw_of(_drive(t) @ MOUNT)) < 1e-9


def test_pose_in_frame_without_mount_is_the_lidar_pose(tmp_path):
    """foxglove.PoseInFrame with no mount is the pose of the cloud's own frame."""
    def write(w, t):
        msg = PoseInFrame(timestamp=_stamp(t), frame_id="world")
        q, tr = to_quat_xyzw(_drive(t))
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = tr
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = q
        w.write_protobuf("/ego", msg, t)

    times = _single_pose_log(tmp_path / "pif.mcap", write, mount=False)
    log = open_log(tmp_path / "pif.mcap")
    assert log.pose_source.name == "/ego"
    for s, t in zip(log.sweeps(), times):
        assert abs(yaw_of(s.world_from_sensor) - yaw_of(_drive(t))) < 1e-9
    assert log.world_frame == "world"


def test_frame_transforms_source(tmp_path):
    """foxglove.FrameTransforms carrying the chain and the mount together works as /tf."""
    def write(w, t):
        w.write_protobuf("/tf", FrameTransforms(transforms=[
            _tf(t, "world", "base_link", _drive(t)), _tf(t, "base_link", "lidar", MOUNT)]), t)

    times = _single_pose_log(tmp_path / "fts.mcap", write, mount=False)
    for s, t in zip(open_log(tmp_path / "fts.mcap").sweeps(), times):
        assert abs(yaw_of(s.world_from_sensor) - yaw_of(_drive(t) @ MOUNT)) < 1e-9


def test_slerp_midpoint_is_known():
    """Halfway between yaw 0 and yaw 90 degrees is yaw 45; translation is the mean."""
    track = PoseTrack([0, 100], np.stack([from_xyz_yaw(0, 0, 0, 0),
                                          from_xyz_yaw(2, 4, 6, np.pi / 2)]))
    mid = track.at(50)
    assert abs(yaw_of(mid) - np.pi / 4) < 1e-12
    np.testing.assert_allclose(mid[:3, 3], [1, 2, 3])


def test_slerp_matches_scipy_for_arrays():
    """Vectorised interpolation at an array of times matches scipy's Slerp."""
    rots = Rotation.from_rotvec([[0, 0, 0], [0.3, -0.2, 1.0], [1.0, 0.5, -0.4]])
    t = np.array([0, 1000, 3000])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, :3] = rots.as_matrix()
    q = np.linspace(0, 3000, 17).astype(np.int64)
    got = PoseTrack(t, poses).at(q)
    np.testing.assert_allclose(got[:, :3, :3], Slerp(t, rots)(q).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(got[5], PoseTrack(t, poses).at(int(q[5])), atol=1e-15)


def test_scalar_lookup_matches_the_vectorised_one():
    """One-time lookups (scalar arithmetic) agree with array lookups: near-equal and antipodal
    neighbours, sample times, extrapolation within the tolerance, and the same errors."""
    rng = np.random.default_rng(0)
    t = np.sort(rng.choice(10**9, 40, replace=False)).astype(np.int64)
    quat = Rotation.random(40, random_state=1).as_quat()
    quat[5], quat[7] = -quat[4], quat[6]
    g = FrameGraph(tolerance_ns=50 * MS)
    for k in range(40):
        g.add("odom", "base", int(t[k]), quat[k], rng.normal(size=3))
    times = np.concatenate([t, rng.integers(t[0] - 49 * MS, t[-1] + 49 * MS, 300)])
    np.testing.assert_allclose(np.stack([g.lookup("odom", "base", int(q)) for q in times]),
                               g.lookup("odom", "base", times), atol=1e-12)
    for bad in (int(t[0]) - 51 * MS, int(t[-1]) + 51 * MS):
        with pytest.raises(ExtrapolationError) as scalar:
            g.lookup("odom", "base", bad)
        with pytest.raises(ExtrapolationError) as array:
            g.lookup("odom", "base", np.array([bad]))
        assert str(scalar.value) == str(array.value)


def test_extrapolation_error_names_time_span_and_gap():
    """A query past the tolerance names the requested time, the covered span and the gap."""
    track = PoseTrack([1_000 * MS, 2_000 * MS], np.stack([np.eye(4)] * 2), tolerance_ns=50 * MS)
    with pytest.raises(ExtrapolationError) as e:
        track.at(2_200 * MS)
    msg = str(e.value)
    assert "2200000000" in msg and "[1000000000, 2000000000]" in msg and "200.000 ms" in msg


def test_extrapolation_within_tolerance_is_linear():
    """Within the tolerance the end segment is extended: constant velocity continues."""
    track = PoseTrack([0, 100 * MS], np.stack([from_xyz_yaw(0, 0, 0, 0), from_xyz_yaw(1, 0, 0, 0)]))
    np.testing.assert_allclose(track.at(140 * MS)[:3, 3], [1.4, 0, 0])


def test_non_orthonormal_rotation_raises():
    """A pose whose rotation is not orthonormal is a PoseError."""
    bad = np.eye(4)
    bad[0, 0] = 1.5
    with pytest.raises(PoseError, match="not a rotation"):
        PoseTrack([0, 1], np.stack([np.eye(4), bad]))


def test_non_unit_quaternion_in_tf_raises():
    """A transform with a non-unit quaternion is a PoseError naming the edge."""
    with pytest.raises(PoseError, match="odom -> base_link"):
        FrameGraph().add("odom", "base_link", 0, (0, 0, 0, 2.0), (0, 0, 0))


def test_unsorted_duplicate_times_are_sorted_and_deduped():
    """Backwards and duplicate timestamps: sorted, the last duplicate kept, with a warning."""
    poses = np.stack([from_xyz_yaw(x, 0, 0, 0) for x in (2, 0, 1, 5)])
    with pytest.warns(UserWarning, match="not strictly increasing"):
        track = PoseTrack([20, 0, 10, 10], poses)
    np.testing.assert_array_equal(track.t_ns, [0, 10, 20])
    np.testing.assert_allclose(track.poses[:, 0, 3], [0, 5, 2])


def test_frame_graph_backwards_samples_are_inserted_in_order():
    """TF samples arriving out of order are inserted in time order and counted."""
    g = FrameGraph()
    with pytest.warns(UserWarning, match="backwards"):
        for t, x in ((0, 0.0), (200, 2.0), (100, 1.0)):
            g.add("odom", "base", t, (0, 0, 0, 1), (x, 0, 0))
    np.testing.assert_allclose(g.lookup("odom", "base", 150)[0, 3], 1.5)
    assert g.counters()["backwards"] == 1


def test_two_parents_raise():
    """A frame given two different parents is a PoseError."""
    g = FrameGraph()
    g.add("map", "base", 0, (0, 0, 0, 1), (0, 0, 0))
    with pytest.raises(PoseError, match="two parents"):
        g.add("odom", "base", 0, (0, 0, 0, 1), (0, 0, 0))
