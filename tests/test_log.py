"""`open_log`: source detection, time ranges, bad input, and the sweep stream's bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest

from readers import MissingPose, open_log
from readers.ros2_encode import pointcloud2
from readers.writer import LogWriter
from tests._readers import PC2, ring_cloud, write_drive
from tests.test_poses import _odom
from workbench.errors import (AmbiguousSourceError, DecodeError, ExtrapolationError, NotMcapError,
                              PoseError, SourceNotFoundError, UnknownSchemaError)

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


def test_auto_detects_the_single_lidar_and_pose_source(tmp_path):
    """One cloud topic and one TF tree are picked without being named."""
    write_drive(tmp_path / "a.mcap")
    log = open_log(tmp_path / "a.mcap")
    assert log.lidar_topic == "/lidar"
    assert log.pose_source.name == "tf" and log.pose_source.topics == ("/tf", "/tf_static")
    cands = log.candidates()
    assert [c.topic for c in cands.lidar] == ["/lidar"] and cands.lidar[0].message_count == 5


def test_ground_truth_points_are_not_lidar_candidates(tmp_path):
    """A simulated log's /gt/points cloud does not make the LiDAR topic ambiguous."""
    write_drive(tmp_path / "a.mcap", extra=lambda w: w.write_ros2(
        "/gt/points", PC2, pointcloud2(T0, "lidar", ring_cloud()), T0))
    assert open_log(tmp_path / "a.mcap").lidar_topic == "/lidar"


def test_two_lidar_topics_are_ambiguous(tmp_path):
    """Two cloud topics raise AmbiguousSourceError naming both; naming one resolves it."""
    write_drive(tmp_path / "a.mcap", extra=lambda w: w.write_ros2(
        "/lidar_rear", PC2, pointcloud2(T0 + 50 * MS, "lidar", ring_cloud()), T0 + 50 * MS))
    with pytest.raises(AmbiguousSourceError, match="/lidar.*/lidar_rear"):
        open_log(tmp_path / "a.mcap")
    assert open_log(tmp_path / "a.mcap", lidar_topic="/lidar_rear").lidar_topic == "/lidar_rear"


def test_two_pose_sources_are_ambiguous(tmp_path):
    """/tf and an Odometry topic together need pose_source=; each then works."""
    write_drive(tmp_path / "a.mcap", extra=lambda w: [w.write_ros2(
        "/odom", "nav_msgs/msg/Odometry", _odom(t, "odom", "base_link", np.eye(4)), t)
        for t in (T0, T0 + 600 * MS)])
    with pytest.raises(AmbiguousSourceError, match="tf.*/odom"):
        open_log(tmp_path / "a.mcap")
    log = open_log(tmp_path / "a.mcap", pose_source="/odom")
    assert log.pose_source.name == "/odom"
    assert len(list(log.sweeps())) == 5


def test_missing_pose_source(tmp_path):
    """A log with clouds and only /tf_static has no pose source: SourceNotFoundError."""
    with LogWriter(tmp_path / "a.mcap") as w:
        w.write_ros2("/lidar", PC2, pointcloud2(T0, "lidar", ring_cloud()), T0)
    with pytest.raises(SourceNotFoundError, match="no pose source"):
        open_log(tmp_path / "a.mcap")


def test_named_sources_that_are_absent(tmp_path):
    """Naming a LiDAR topic or a pose source the log lacks is a SourceNotFoundError."""
    write_drive(tmp_path / "a.mcap")
    with pytest.raises(SourceNotFoundError, match="/velodyne"):
        open_log(tmp_path / "a.mcap", lidar_topic="/velodyne")
    with pytest.raises(SourceNotFoundError, match="/odom"):
        open_log(tmp_path / "a.mcap", pose_source="/odom")


def test_time_range(tmp_path):
    """start_ns/end_ns keep the clouds logged in [start, end), with their poses."""
    truth = write_drive(tmp_path / "a.mcap", n_sweeps=6)
    log = open_log(tmp_path / "a.mcap", start_ns=T0 + 150 * MS, end_ns=T0 + 350 * MS)
    sweeps = list(log.sweeps())
    assert [s.index for s in sweeps] == [0, 1]
    assert all(T0 + 150 * MS <= s.log_time_ns < T0 + 350 * MS for s in sweeps)
    np.testing.assert_allclose(sweeps[0].world_from_sensor, truth[2], atol=1e-9)


def test_time_range_keeps_static_mounts_before_it(tmp_path):
    """A range starting long after /tf_static still finds the mount."""
    truth = write_drive(tmp_path / "a.mcap", n_sweeps=40)
    log = open_log(tmp_path / "a.mcap", start_ns=T0 + 3_500 * MS)
    sweeps = list(log.sweeps())
    assert len(sweeps) == 5
    np.testing.assert_allclose(sweeps[-1].world_from_sensor, truth[-1], atol=1e-9)


def _custom_schema_log(path, schema_name: str, topic: str = "/scan") -> None:
    write_drive(path, extra=lambda w: w.write_raw(
        w.channel(topic, "cdr", w.schema(schema_name, "ros2msg", b"uint8 x\n")), b"\0" * 8, T0))


def test_unknown_cloud_schema(tmp_path):
    """A point-cloud topic we cannot decode is an UnknownSchemaError naming its schema."""
    with LogWriter(tmp_path / "a.mcap") as w:
        w.write_raw(w.channel("/points", "cdr", w.schema("sensor_msgs/msg/PointCloud", "ros2msg",
                                                        b"uint8 x\n")), b"\0" * 8, T0)
    with pytest.raises(UnknownSchemaError, match="sensor_msgs/msg/PointCloud"):
        open_log(tmp_path / "a.mcap")


def test_named_lidar_topic_with_wrong_schema(tmp_path):
    """Naming a non-cloud topic as the LiDAR is an UnknownSchemaError."""
    _custom_schema_log(tmp_path / "a.mcap", "sensor_msgs/msg/LaserScan")
    with pytest.raises(UnknownSchemaError, match="LaserScan"):
        open_log(tmp_path / "a.mcap", lidar_topic="/scan")


def test_not_mcap(tmp_path):
    """A file that is not MCAP is a NotMcapError."""
    (tmp_path / "a.mcap").write_bytes(b"PK\x03\x04" + b"\0" * 100)  # (a ROS bag is read)
    with pytest.raises(NotMcapError):
        open_log(tmp_path / "a.mcap")


def _nan_cloud() -> np.ndarray:
    a = ring_cloud(8)
    a["x"] = np.nan
    return a


def test_empty_sweep_is_skipped_with_warning(tmp_path):
    """A cloud without valid points is skipped, warned about and counted."""
    write_drive(tmp_path / "b.mcap", cloud=_nan_cloud())
    log = open_log(tmp_path / "b.mcap")
    with pytest.warns(UserWarning, match="empty sweep"):
        assert list(log.sweeps()) == []
    assert log.skipped.empty == 5 and log.skipped.total == 5


def test_backwards_cloud_stamps_are_counted(tmp_path):
    """Cloud stamps that repeat or go back are warned about and counted in health."""
    with LogWriter(tmp_path / "a.mcap") as w:
        for k in range(8):
            t = T0 + k * 50 * MS
            w.write_ros2("/odom", "nav_msgs/msg/Odometry", _odom(t, "odom", "lidar", np.eye(4)), t)
        for log_t, stamp in ((100, 100), (150, 150), (200, 120), (250, 120)):
            w.write_ros2("/lidar", PC2, pointcloud2(T0 + stamp * MS, "lidar", ring_cloud()),
                         T0 + log_t * MS + 1)
    log = open_log(tmp_path / "a.mcap")
    with pytest.warns(UserWarning, match="goes back"):
        sweeps = list(log.sweeps())
    assert len(sweeps) == 4
    assert log.health.time_backwards == {"/lidar": 2}


def test_sweep_without_pose_raises_or_is_skipped(tmp_path):
    """A sweep far outside the pose span is an ExtrapolationError, or skipped on request."""
    write_drive(tmp_path / "a.mcap", extra=lambda w: w.write_ros2(
        "/lidar", PC2, pointcloud2(T0 + 5_000 * MS, "lidar", ring_cloud()), T0 + 5_000 * MS))
    with pytest.raises(ExtrapolationError, match="/lidar sweep at t=1700000005000000000"):
        list(open_log(tmp_path / "a.mcap").sweeps())
    log = open_log(tmp_path / "a.mcap", on_missing_pose=MissingPose.SKIP)
    with pytest.warns(UserWarning, match="without pose"):
        assert len(list(log.sweeps())) == 5
    assert log.skipped.missing_pose == 1


def test_meta_record_is_the_original_message(tmp_path):
    """Sweep.meta["record"] is the cloud's (schema, channel, message), bytes untouched."""
    write_drive(tmp_path / "a.mcap")
    s = next(open_log(tmp_path / "a.mcap").sweeps())
    schema, channel, message = s.meta["record"]
    assert schema.name == PC2 and channel.topic == "/lidar"
    assert message.log_time == s.log_time_ns and len(message.data) > 64 * 16


def test_malformed_cloud_is_a_decode_error(tmp_path):
    """A cloud whose data disagrees with its sizes surfaces as a DecodeError naming the topic."""
    msg = pointcloud2(T0 + 40 * MS, "lidar", ring_cloud())
    msg["width"] = 1000
    write_drive(tmp_path / "a.mcap", extra=lambda w: w.write_ros2("/lidar", PC2, msg, T0 + 40 * MS))
    with pytest.raises(DecodeError, match="/lidar message at log time"):
        list(open_log(tmp_path / "a.mcap").sweeps())


def test_cloud_frame_outside_the_tf_tree(tmp_path):
    """A cloud whose frame no transform mentions is a PoseError naming the known frames."""
    with LogWriter(tmp_path / "b.mcap") as w:
        for k in range(4):
            t = T0 + k * 50 * MS
            w.write_ros2("/odom", "nav_msgs/msg/Odometry", _odom(t, "odom", "base_link",
                                                             np.eye(4)), t)
        w.write_ros2("/lidar", PC2, pointcloud2(T0 + 60 * MS, "velodyne", ring_cloud()),
                     T0 + 60 * MS)
    with pytest.raises(PoseError, match="velodyne.*base_link"):
        list(open_log(tmp_path / "b.mcap").sweeps())


def test_sweeps_stream(tmp_path, monkeypatch):
    """The first sweep comes out after a few messages, not after the whole log was read."""
    from readers.mcap_io import McapSource

    write_drive(tmp_path / "a.mcap", n_sweeps=40)
    consumed = []
    original = McapSource.iter_messages

    def counting(self, *args, **kw):
        for item in original(self, *args, **kw):
            consumed.append(item[1].topic)
            yield item

    monkeypatch.setattr(McapSource, "iter_messages", counting)
    it = open_log(tmp_path / "a.mcap").sweeps()
    next(it)
    # 124 messages (40 clouds over 4 s); the one-shot map -> odom on /tf holds a sweep back for
    # at most lookahead_ns (1 s: ~10 sweeps + their /tf)
    assert len(consumed) < 45
    it.close()
