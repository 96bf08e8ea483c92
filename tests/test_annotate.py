"""`workbench annotate`: byte-identical copy, the motion channels (read back with the stock
decoders), damaged and bad input, chunk layout, rerun's MCAP import and the CLI."""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import warnings
from collections import Counter
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from mcap.opcode import Opcode
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from readers.ros2_encode import pointcloud2, transform_stamped
from readers.transforms import from_xyz_yaw
from readers.writer import Compression, LogWriter
from tests._readers import PC2, TF, ring_cloud
from tests._ros2_readback import cloud_array
from tests.model_helpers import small_model
from workbench import cli
from workbench.annotate import AnnotateConfig, annotate_log
from workbench.errors import NotMcapError, OutputExistsError, SourceNotFoundError
from workbench.model import (AMDNet, MotionStream, checkpoint_sha256, default_weights_path,
                             save_checkpoint)
from workbench.methods import Method
from workbench.odometry import EgoMotionConfig, PoseMode
from workbench.annotate.outputs import Encoding

T0 = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000
SPEED_MPS = 2.0  # the ego's speed; the "moving" model below predicts the same vx
MOTION = ("/motion/velocity_grid", "/motion/dynamic_grid", "/motion/points", "/motion/objects")
DEMO = Path(__file__).resolve().parents[1] / "examples" / "demo.mcap"

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


# -- inputs -----------------------------------------------------------------------------------
def _drive_log(path, *, n_sweeps=8, n_points=5000, compression=Compression.LZ4,
               chunk_size=4 * 1024 * 1024, poses=True, extras=False) -> Path:
    """/tf_static + /tf (ego at SPEED_MPS along x) + /lidar ring clouds (z 0.5 and 1.5 m in
    turn) with per-point time, at
    T0 + 25 ms + k * 100 ms. `extras`: attachments, metadata, a schemaless channel, a channel
    without messages, a JSON channel (with a duplicated message) and a cloud without a pose."""
    cloud = ring_cloud(n_points, 2.0, with_time_ns=50_000_000)  # 16-20 B a point: >= 64 KiB
    cloud["z"][1::2] = 1.5  # a wall 1 m tall, not a line: objects need points above their bottom
    with LogWriter(path, compression=compression, chunk_size=chunk_size) as w:
        if poses:
            w.write_ros2("/tf_static", TF, {"transforms": [transform_stamped(
                T0, "base_link", "lidar", from_xyz_yaw(1.0, 0.0, 1.8, 0.0))]}, T0)
        for i in range(n_sweeps + 1):
            t = T0 + i * PERIOD_NS
            if poses:
                w.write_ros2("/tf", TF, {"transforms": [transform_stamped(
                    t, "odom", "base_link", from_xyz_yaw(SPEED_MPS * i * 0.1, 0.0, 0.0, 0.0))]}, t)
            if i < n_sweeps:
                w.write_ros2("/lidar", PC2, pointcloud2(t + 25_000_000, "lidar", cloud),
                             t + 25_000_000, publish_time_ns=t + 26_000_000)
        if extras:
            w.add_attachment("calib.yaml", "application/yaml", b"mount: [1, 0, 1.8]", T0, T0 - 5)
            w.add_attachment("notes.txt", "text/plain", b"\x00binary\xff", T0 + 7, 123)
            w.add_metadata("vehicle", {"name": "test-car", "lidar": "ring"})
            raw = w.mcap.register_channel("/raw/bytes", "application/octet-stream", 0, {"k": "v"})
            w.write_raw(raw, b"\x00\x01\x02", T0 + 3, T0 + 4, sequence=41)
            w.json_channel("/never", "Never", {"type": "object"})
            status = w.json_channel("/status", "Status", {"type": "object"})
            for k in range(3):
                w.write_raw(status, b'{"ok": true}', T0 + k * PERIOD_NS, T0, sequence=7)
            t = T0 + 4 * PERIOD_NS + 50_000_000  # inside the range of `_RANGE`, no /tf ghost
            w.write_ros2("/lidar", PC2, pointcloud2(t, "ghost", cloud), t)
    return Path(path)


def _checkpoint(tmp_path, *, moving: bool = False) -> Path:
    """A tiny AMDNet-RNN checkpoint. `moving`: every cell dynamic, velocity ~ (SPEED_MPS, 0) m/s
    plus a per-cell part (the random 1x1 skip), so objects appear and grids still vary by cell."""
    model = small_model()
    if moving:
        with torch.no_grad():
            for head, bias in ((model.heads.velocity, [SPEED_MPS] * 4 + [0.0] * 4),
                               (model.heads.segmentation, [6.0] * 4)):
                head.up.weight.zero_()
                head.up.bias.copy_(torch.tensor(bias))  # pixel shuffle: 4 sub-cells a channel
                head.skip.weight.mul_(0.05)
    path = tmp_path / ("moving.safetensors" if moving else "tiny.safetensors")
    save_checkpoint(path, model)
    return path


def _annotate(src, weights, out=None, **kw):
    frames = []
    summary = annotate_log(src, out, weights=weights, on_frame=lambda s, f: frames.append((s, f)),
                           **kw)
    return summary, frames


# -- reading back with the stock mcap reader --------------------------------------------------
def _records(path, *, drop_motion: bool = False):
    """(message digests, attachments, metadata, schemas, channels) as Counters / sets."""
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = Counter((c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                       for _, c, m in r.iter_messages()
                       if not (drop_motion and c.topic in MOTION))
        atts = Counter((a.name, a.media_type, a.log_time, a.create_time, a.data)
                       for a in r.iter_attachments())
        meta = Counter((m.name, tuple(sorted(m.metadata.items()))) for m in r.iter_metadata()
                       if not (drop_motion and m.name == "motion_workbench"))
    channels = {(c.topic, c.message_encoding, tuple(sorted(c.metadata.items())),
                 (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding,
                  summary.schemas[c.schema_id].data) if c.schema_id else None)
                for c in summary.channels.values() if not (drop_motion and c.topic in MOTION)}
    return msgs, atts, meta, channels


def _decoded(path, factory) -> dict[str, dict[int, object]]:
    """topic -> {log_time: decoded message} for the /motion topics."""
    out: dict[str, dict[int, object]] = {t: {} for t in MOTION}
    with open(path, "rb") as f:
        for _, c, m, msg in make_reader(f, decoder_factories=[factory]).iter_decoded_messages(
                topics=list(MOTION)):
            out[c.topic][m.log_time] = msg
    return out


def _chunks(path):
    """(compression, [message sizes]) of every chunk, read with mcap's own stream reader."""
    out = []
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                data = lz4.frame.decompress(rec.data) if rec.compression == "lz4" else rec.data
                assert rec.compression in ("lz4", ""), rec.compression
                sizes, at = [], 0
                while at < len(data):  # records: opcode u8, length u64, body
                    opcode, length = struct.unpack_from("<BQ", data, at)
                    if opcode == Opcode.MESSAGE:  # channel u16, sequence u32, 2 times u64, data
                        sizes.append(length - 22)
                    at += 9 + length
                out.append((rec.compression, sizes))
    return out


def _cli(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    """Runs `workbench ARGS` through `cli.main` (as the console script does)."""
    monkeypatch.setattr(sys, "argv", ["workbench", *map(str, args)])
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    out = capsys.readouterr()
    return exit_info.value.code or 0, out.out, out.err


_RANGE = AnnotateConfig(start_s=0.15, end_s=0.65)  # clouds k = 2..6 of 8 (+ the ghost)


# -- tests ------------------------------------------------------------------------------------
def test_every_input_record_survives_byte_identical(tmp_path):
    """Messages, attachments, metadata, schemas and channels of the input are all in the output."""
    src = _drive_log(tmp_path / "in.mcap", extras=True)
    summary, _ = _annotate(src, _checkpoint(tmp_path), config=_RANGE)
    assert (summary.sweeps, summary.skipped) == (5, {"missing_pose": 1})
    before, after = _records(src), _records(tmp_path / "in.motion.mcap", drop_motion=True)
    for what, b, a in zip(("messages", "attachments", "metadata", "channels"), before, after):
        assert a == b, what
    assert sum(before[0].values()) == summary.copied_messages == 8 + 9 + 1 + 1 + 3 + 1


def test_motion_channels_decode_to_the_frame_results(tmp_path):
    """Grids, point velocities and objects, read with mcap_protobuf, equal the frame results."""
    from mcap_protobuf.decoder import DecoderFactory

    src = _drive_log(tmp_path / "in.mcap")
    weights = _checkpoint(tmp_path, moving=True)
    # The network alone: the rigid check of the default method would (rightly) find the
    # synthetic wall still, and there would be no objects to compare.
    summary, frames = _annotate(src, weights, config=AnnotateConfig(method=Method.AMDNET))
    out = _decoded(tmp_path / "in.motion.mcap", DecoderFactory())
    assert all(len(out[t]) == len(frames) == 8 for t in MOTION)
    assert sum(len(f.objects) for _, f in frames) > 0 and summary.tracks >= 1
    for sweep, frame in frames:
        H, W = frame.grid.shape
        vel = out["/motion/velocity_grid"][sweep.log_time_ns]
        assert [f.name for f in vel.fields] == ["vx", "vy", "speed"] and vel.column_count == W
        cells = np.frombuffer(vel.data, "<f4").reshape(H, W, 3)
        np.testing.assert_array_equal(cells[..., :2].transpose(2, 0, 1), frame.velocity)
        np.testing.assert_allclose(cells[..., 2], np.hypot(*frame.velocity), rtol=1e-6)
        assert (vel.pose.position.x, vel.pose.position.y) == pytest.approx(
            (frame.grid.x_min_m, frame.grid.y_min_m))
        dyn = out["/motion/dynamic_grid"][sweep.log_time_ns]
        np.testing.assert_array_equal(np.frombuffer(dyn.data, "<f4").reshape(H, W),
                                      frame.dynamic_prob)
        cloud = out["/motion/points"][sweep.log_time_ns]
        names = [f.name for f in cloud.fields]
        dt = np.dtype({"names": names, "offsets": [f.offset for f in cloud.fields],
                       "formats": ["u1" if n == "dynamic" else "<f4" for n in names],
                       "itemsize": cloud.point_stride})
        pts = np.frombuffer(cloud.data, dt)
        np.testing.assert_array_equal(np.c_[pts["x"], pts["y"], pts["z"]], sweep.xyz)
        np.testing.assert_array_equal(np.c_[pts["vx"], pts["vy"]], frame.point_velocity)
        np.testing.assert_array_equal(pts["dynamic"].astype(bool), frame.point_dynamic)
        scene = out["/motion/objects"][sweep.log_time_ns]
        assert len(scene.entities) == len(frame.objects)
        for e, obj in zip(scene.entities, frame.objects):
            meta = {kv.key: kv.value for kv in e.metadata}
            assert int(meta["track_id"]) == obj.track_id and e.id == f"track/{obj.track_id}"
            assert float(meta["speed_mps"]) == pytest.approx(obj.speed_mps, abs=1e-3)
            p, s = e.cubes[0].pose.position, e.cubes[0].size
            np.testing.assert_allclose([p.x, p.y, p.z], obj.center_m, atol=1e-9)
            np.testing.assert_allclose([s.x, s.y, s.z], obj.size_m, atol=1e-9)


def test_metadata_record_names_the_checkpoint_and_config(tmp_path):
    """The motion_workbench metadata holds the checkpoint sha256, model and annotate config."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=3)
    weights = _checkpoint(tmp_path)
    annotate_log(src, weights=weights)
    with open(tmp_path / "in.motion.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["motion_workbench"]
    assert meta["checkpoint_sha256"] == checkpoint_sha256(weights)
    assert meta["lidar_topic"] == "/lidar" and meta["model"] == "rnn"
    assert json.loads(meta["model_config"])["hidden_channels"] == 8
    assert json.loads(meta["annotate_config"])["encoding"] == "foxglove"


def test_ros2_encoding_decodes_with_mcap_ros2(tmp_path):
    """--encoding ros2: PointCloud2 grid, OccupancyGrid, PointCloud2 points and a MarkerArray."""
    from mcap_ros2.decoder import DecoderFactory

    src = _drive_log(tmp_path / "in.mcap", n_sweeps=5)
    summary, frames = _annotate(src, _checkpoint(tmp_path, moving=True),
                                config=AnnotateConfig(encoding=Encoding.ROS2,
                                                      method=Method.AMDNET))
    out = _decoded(tmp_path / "in.motion.mcap", DecoderFactory())
    assert sum(len(f.objects) for _, f in frames) > 0
    for sweep, frame in frames:
        H, W = frame.grid.shape
        t = sweep.log_time_ns
        grid = cloud_array(out["/motion/velocity_grid"][t]).reshape(H, W)
        np.testing.assert_array_equal(np.stack([grid["vx"], grid["vy"]]), frame.velocity)
        occ = out["/motion/dynamic_grid"][t]
        assert (occ.info.width, occ.info.height) == (W, H)
        np.testing.assert_array_equal(np.frombuffer(bytes(occ.data), np.int8).reshape(H, W),
                                      np.rint(frame.dynamic_prob * 100).astype(np.int8))
        pts = cloud_array(out["/motion/points"][t])
        np.testing.assert_array_equal(np.c_[pts["x"], pts["y"], pts["z"]], sweep.xyz)
        np.testing.assert_array_equal(np.c_[pts["vx"], pts["vy"]], frame.point_velocity)
        np.testing.assert_array_equal(pts["dynamic"].astype(bool), frame.point_dynamic)
        markers = out["/motion/objects"][t].markers
        assert markers[0].action == 3  # DELETEALL
        cubes = [m for m in markers if m.type == 1 and m.action == 0]
        assert len(cubes) == len(frame.objects)
        for m, obj in zip(cubes, frame.objects):
            assert m.id == 3 * obj.track_id + 1
            np.testing.assert_allclose([m.scale.x, m.scale.y, m.scale.z], obj.size_m)


def _raw_chunks(path) -> list[bytes]:
    """Every chunk record of a file, bytes as stored (compressed data included)."""
    data = path.read_bytes()
    with open(path, "rb") as f:
        return [data[ci.chunk_start_offset:ci.chunk_start_offset + ci.chunk_length]
                for ci in make_reader(f).get_summary().chunk_indexes]


def test_chunks_annotate_builds_never_mix_large_and_small_and_follow_input_compression(tmp_path):
    """Every chunk annotate builds itself holds only >= 64 KiB messages or only smaller ones;
    lz4 in, lz4 out. (The input's own chunks, copied whole, keep the input's layout.)"""
    src = _drive_log(tmp_path / "in.mcap", chunk_size=300_000)
    annotate_log(src, weights=_checkpoint(tmp_path),
                 config=AnnotateConfig(chunk_size_bytes=300_000))
    out = tmp_path / "in.motion.mcap"
    copied = set(_raw_chunks(src))
    built = [c for c, raw in zip(_chunks(out), _raw_chunks(out)) if raw not in copied]
    assert len(built) >= 4 and {c for c, _ in _chunks(out)} == {"lz4"}
    mixed = [sizes for _, sizes in built if min(sizes) < 64 * 1024 <= max(sizes)]
    assert not mixed
    assert any(min(s) >= 64 * 1024 for _, s in built) and any(max(s) < 64 * 1024 for _, s in built)


def test_input_chunks_are_copied_whole_with_their_ids(tmp_path):
    """Each input chunk is in the output byte for byte, its channels keep their ids (the motion
    channels come above them), and the stock reader finds every message once."""
    src = _drive_log(tmp_path / "in.mcap", chunk_size=300_000, extras=True)
    annotate_log(src, weights=_checkpoint(tmp_path))
    out = tmp_path / "in.motion.mcap"
    assert set(_raw_chunks(src)) <= set(_raw_chunks(out))
    with open(src, "rb") as f:
        before = {c.id: c.topic for c in make_reader(f).get_summary().channels.values()}
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    after = {c.id: c.topic for c in summary.channels.values()}
    assert {i: t for i, t in after.items() if t not in MOTION} == before
    assert min(i for i, t in after.items() if t in MOTION) > max(before)
    assert _records(src)[0] == _records(out, drop_motion=True)[0]
    assert summary.statistics.message_count == sum(_records(out)[0].values())


def test_input_without_message_indexes_is_copied_message_by_message(tmp_path):
    """An input whose chunks have no message indexes (so nothing tells which chunk a message
    came from): no chunk is copied whole, and every message still arrives exactly once."""
    from mcap.writer import CompressionType, IndexType, Writer

    indexed = _drive_log(tmp_path / "indexed.mcap", chunk_size=300_000)
    src = tmp_path / "in.mcap"
    with open(indexed, "rb") as f, open(src, "wb") as out:
        reader = make_reader(f)
        w = Writer(out, chunk_size=300_000, compression=CompressionType.LZ4,
                   index_types=IndexType.ALL & ~IndexType.MESSAGE)  # chunk indexes only
        w.start(profile="ros2", library="test")
        ids = {}
        for s in reader.get_summary().schemas.values():
            ids[s.id] = w.register_schema(s.name, s.encoding, s.data)
        chans = {c.id: w.register_channel(c.topic, c.message_encoding, ids.get(c.schema_id, 0),
                                          dict(c.metadata))
                 for c in reader.get_summary().channels.values()}
        for _, c, m in reader.iter_messages(log_time_order=False):
            w.add_message(chans[c.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    from readers.mcap_io import McapSource

    assert McapSource(src).mode == "indexed"  # read through its chunk indexes all the same
    annotate_log(src, weights=_checkpoint(tmp_path))
    out = tmp_path / "in.motion.mcap"
    assert not set(_raw_chunks(src)) & set(_raw_chunks(out))
    assert _records(src)[0] == _records(out, drop_motion=True)[0]


def test_another_output_compression_recompresses_the_input(tmp_path):
    """compression=zstd for an lz4 input: no input chunk is copied, every chunk is zstd."""
    src = _drive_log(tmp_path / "in.mcap", chunk_size=300_000)
    annotate_log(src, weights=_checkpoint(tmp_path),
                 config=AnnotateConfig(compression=Compression.ZSTD))
    out = tmp_path / "in.motion.mcap"
    assert not set(_raw_chunks(src)) & set(_raw_chunks(out))
    with open(out, "rb") as f:
        assert {ci.compression for ci in make_reader(f).get_summary().chunk_indexes} == {"zstd"}
    assert _records(src)[0] == _records(out, drop_motion=True)[0]


def test_cli_compression_option(tmp_path):
    """`annotate --compression none` on an lz4 input writes uncompressed chunks holding every
    input message; an unknown value is a usage error naming the choices."""
    from typer.testing import CliRunner

    from workbench.cli import app

    src = _drive_log(tmp_path / "in.mcap", n_sweeps=3)
    out = tmp_path / "out.mcap"
    weights = str(_checkpoint(tmp_path))
    r = CliRunner().invoke(app, ["annotate", str(src), "-o", str(out), "--weights", weights,
                                 "--compression", "none", "--quiet"])
    assert r.exit_code == 0, r.output
    with open(out, "rb") as f:
        assert {ci.compression for ci in make_reader(f).get_summary().chunk_indexes} == {""}
    assert _records(src)[0] == _records(out, drop_motion=True)[0]
    bad = CliRunner().invoke(app, ["annotate", str(src), "-o", str(tmp_path / "x.mcap"),
                                   "--weights", weights, "--compression", "brotli"])
    assert bad.exit_code == 2 and "input, none, lz4, zstd" in bad.output
    assert not (tmp_path / "x.mcap").exists()


def test_truncated_log_is_annotated_as_far_as_it_can_be_read(tmp_path):
    """A log cut mid-way: the readable sweeps are annotated and the summary says it was damaged."""
    full = _drive_log(tmp_path / "full.mcap", n_sweeps=12, chunk_size=200_000)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    summary, frames = _annotate(cut, _checkpoint(tmp_path))
    assert 0 < summary.sweeps < 12 and not summary.health_ok and summary.health
    msgs, *_ = _records(tmp_path / "cut.motion.mcap")
    assert sum(n for (topic, *_), n in msgs.items() if topic == "/lidar") >= summary.sweeps
    assert sum(n for (topic, *_), n in msgs.items() if topic == "/motion/points") == summary.sweeps


def _log_with_a_flipped_byte(tmp_path):
    """A 12-sweep log with one byte flipped in the middle of its 4th chunk: (path, that chunk,
    the damaged bytes)."""
    from readers.mcap_io import McapSource

    full = _drive_log(tmp_path / "full.mcap", n_sweeps=12, chunk_size=200_000)
    chunk = McapSource(full).chunks[3]
    data = bytearray(full.read_bytes())
    data[chunk.offset + chunk.length // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    return bad, chunk, data


def test_corrupt_chunk_is_skipped_and_the_rest_annotated(tmp_path):
    """One flipped byte inside a chunk: that chunk is lost, every other sweep is annotated. The
    damage is named either way the reader finds it: a CRC mismatch, or LZ4 data that no longer
    decompresses (which one depends on where the byte lands in the compressed stream)."""
    bad, _, _ = _log_with_a_flipped_byte(tmp_path)
    summary, frames = _annotate(bad, _checkpoint(tmp_path))
    assert not summary.health_ok
    assert "CRC" in summary.health or "does not decompress" in summary.health, summary.health
    assert 6 < summary.sweeps < 12


def test_corrupt_chunk_output_holds_every_readable_message_once(tmp_path):
    """A flipped byte in one chunk: the reader switches to the recovery scan mid-way (chunks
    handed over before may have been copied whole), the damaged chunk is never copied, and the
    output's input messages are exactly what the recovery scan reads, each once."""
    from readers.mcap_io import McapSource

    bad, chunk, data = _log_with_a_flipped_byte(tmp_path)
    summary, _ = _annotate(bad, _checkpoint(tmp_path))
    readable = Counter((c.topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))
                       for _, c, m in McapSource(bad, recover=True).iter_messages())
    out = tmp_path / "bad.motion.mcap"
    assert _records(out, drop_motion=True)[0] == readable
    assert summary.copied_messages == sum(readable.values())
    assert bytes(data[chunk.offset:chunk.offset + chunk.length]) not in set(_raw_chunks(out))
    # In one thread each message is written as it is read: the chunks before the damage were
    # handed over on the indexed path, so they are copied whole.
    _annotate(bad, _checkpoint(tmp_path), out=tmp_path / "inline.mcap", overwrite=True,
              config=AnnotateConfig(pipelined=False))
    assert _records(tmp_path / "inline.mcap", drop_motion=True)[0] == readable
    assert set(_raw_chunks(tmp_path / "full.mcap")[:2]) <= set(_raw_chunks(tmp_path / "inline.mcap"))


def test_cli_exits_3_and_says_what_was_lost(tmp_path, monkeypatch, capsys):
    """The CLI annotates a damaged log, exits 3 and names the damage."""
    full = _drive_log(tmp_path / "full.mcap", n_sweeps=8, chunk_size=200_000)
    data = full.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    code, out, err = _cli(monkeypatch, capsys, "annotate", tmp_path / "cut.mcap", "--weights",
                          _checkpoint(tmp_path), "--quiet")
    assert code == 3, err
    text = " ".join(out.replace("│", " ").split())  # the summary table, unwrapped
    assert "input damaged" in text and "cut off" in text and "without its footer" in text
    assert (tmp_path / "cut.motion.mcap").is_file()


def test_cli_annotates_with_a_given_checkpoint(tmp_path, monkeypatch, capsys):
    """`workbench annotate LOG --weights CKPT --json` writes LOG.motion.mcap and exits 0."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=4)
    code, out, err = _cli(monkeypatch, capsys, "annotate", src, "--weights",
                          _checkpoint(tmp_path), "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["sweeps"] == 4 and summary["health_ok"]
    assert summary["output"] == str(tmp_path / "in.motion.mcap")


def test_not_mcap_exits_2_with_one_line_error(tmp_path, monkeypatch, capsys):
    """A file that is not MCAP: exit 2, one `error:` line, no traceback, no output file."""
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    code, out, err = _cli(monkeypatch, capsys, "annotate", junk, "--weights",
                          _checkpoint(tmp_path), "--quiet")
    assert code == 2
    assert err.strip().count("\n") == 0 and err.startswith("error:") and "MCAP" in err
    assert "Traceback" not in err + out and not (tmp_path / "junk.motion.mcap").exists()


def test_output_equal_to_input_is_refused(tmp_path):
    """-o naming the input raises OutputExistsError and leaves the input as it was."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=2)
    before = src.read_bytes()
    with pytest.raises(OutputExistsError, match="input"):
        annotate_log(src, src, weights=_checkpoint(tmp_path), overwrite=True)
    assert src.read_bytes() == before


def test_existing_output_needs_force(tmp_path):
    """An existing output is refused and untouched without overwrite, replaced with it."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=2)
    out = tmp_path / "in.motion.mcap"
    out.write_bytes(b"keep me")
    weights = _checkpoint(tmp_path)
    with pytest.raises(OutputExistsError, match="--force"):
        annotate_log(src, weights=weights)
    assert out.read_bytes() == b"keep me"
    assert annotate_log(src, weights=weights, overwrite=True).sweeps == 2
    assert out.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_log_without_poses_fails_only_when_the_logged_poses_are_asked_for(tmp_path):
    """No pose source: LiDAR odometry with a warning by default; with --ego-motion logged a
    clear error naming what was expected; --no-ego-motion annotates it with identity poses."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=3, poses=False)
    weights = _checkpoint(tmp_path)
    with pytest.raises(SourceNotFoundError, match="no pose source"):
        annotate_log(src, weights=weights,
                     config=AnnotateConfig(ego_motion=EgoMotionConfig(mode=PoseMode.LOGGED)))
    assert not (tmp_path / "in.motion.mcap").exists()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = annotate_log(src, weights=weights, overwrite=True)
    assert summary.sweeps == 3 and summary.pose_health["mode"] == "lidar"
    assert any("LiDAR odometry" in str(w.message) for w in caught)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = annotate_log(src, weights=weights, config=AnnotateConfig(no_ego_motion=True),
                               overwrite=True)
    assert summary.sweeps == 3
    assert any("identity pose" in str(w.message) for w in caught)


def test_failure_mid_way_leaves_no_file(tmp_path, monkeypatch):
    """A model error at the third sweep: no file at the output path and no temp file left."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=5)
    weights = _checkpoint(tmp_path)
    calls = []
    run = MotionStream._run

    def failing(self, *a, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("model exploded")
        return run(self, *a, **kw)

    monkeypatch.setattr(MotionStream, "_run", failing)
    with pytest.raises(RuntimeError, match="exploded"):
        annotate_log(src, weights=weights)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap", "tiny.safetensors"]


def test_write_error_in_the_writer_thread_surfaces_and_leaves_no_file(tmp_path, monkeypatch):
    """An encoder error (raised in the write-behind thread) reaches the caller; no file is left."""
    from workbench.annotate.outputs import MotionChannelWriter

    src = _drive_log(tmp_path / "in.mcap", n_sweeps=5)
    weights = _checkpoint(tmp_path)

    def failing(self, sweep, frame):
        if frame.index == 1:
            raise ValueError("cannot encode")

    monkeypatch.setattr(MotionChannelWriter, "write", failing)
    with pytest.raises(ValueError, match="cannot encode"):
        annotate_log(src, weights=weights)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap", "tiny.safetensors"]


def test_rrd_lost_after_the_log_is_written_keeps_the_log_and_says_so(tmp_path):
    """The .rrd's folder disappears mid-run (a real removal, not a mock): the recording cannot
    be published, the error names it and says the annotated log is complete, and that log is."""
    import shutil

    from workbench.errors import OutputWriteError

    src = _drive_log(tmp_path / "in.mcap", n_sweeps=5)
    weights = _checkpoint(tmp_path)
    rrd_dir = tmp_path / "recordings"
    rrd_dir.mkdir()
    out = tmp_path / "in.motion.mcap"

    def remove_folder(sweep, frame):
        if frame.index == 1:
            shutil.rmtree(rrd_dir)

    with pytest.raises(OutputWriteError, match=r"out\.rrd.*written in full and kept"):
        annotate_log(src, out, weights=weights, rrd_path=rrd_dir / "out.rrd",
                     on_frame=remove_folder)
    assert not rrd_dir.exists()
    assert _records(out, drop_motion=True) == _records(src)
    with open(out, "rb") as f:  # the motion channels of every sweep are there
        motion = Counter(c.topic for _, c, _ in make_reader(f).iter_messages(topics=list(MOTION)))
    assert motion == {t: 5 for t in MOTION}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap", "in.motion.mcap",
                                                          "tiny.safetensors"]


def test_not_mcap_is_refused_by_the_library(tmp_path):
    """annotate_log on a non-MCAP file raises NotMcapError before loading any model."""
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(NotMcapError, match="expected magic"):
        annotate_log(junk, weights=tmp_path / "missing.safetensors")


def _rerun() -> str:
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun CLI is not installed")
    help_text = subprocess.run([exe, "mcap", "--help"], capture_output=True, text=True)
    if help_text.returncode != 0 or "check" not in help_text.stdout:
        pytest.skip("this rerun CLI has no `mcap check` subcommand")
    return exe


@pytest.mark.parametrize("compression", [Compression.LZ4, Compression.ZSTD], ids=["lz4", "zstd"])
def test_rerun_mcap_check_and_convert_accept_the_output(tmp_path, compression):
    """`rerun mcap check` finds no problem and `rerun mcap convert` writes an .rrd (zstd: the
    default level-1 chunks written by our own MCAP writer)."""
    exe = _rerun()
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=4, compression=compression)
    annotate_log(src, weights=_checkpoint(tmp_path, moving=True))
    out = tmp_path / "in.motion.mcap"
    check = subprocess.run([exe, "mcap", "check", str(out)], capture_output=True, text=True,
                           timeout=120)
    assert check.returncode == 0 and "PROBLEM" not in check.stdout, check.stdout + check.stderr
    assert all(topic in check.stdout for topic in MOTION)
    conv = subprocess.run([exe, "mcap", "convert", str(out), "-o", str(tmp_path / "o.rrd")],
                          capture_output=True, text=True, timeout=120)
    assert conv.returncode == 0, conv.stderr
    assert (tmp_path / "o.rrd").stat().st_size > 0


@pytest.mark.parametrize("shipped", [True, False], ids=["shipped-weights", "tiny-checkpoint"])
def test_cli_on_the_bundled_demo_log(tmp_path, monkeypatch, capsys, shipped):
    """`workbench annotate examples/demo.mcap` (its first 2 s) exits 0 with motion channels."""
    if not DEMO.is_file():
        pytest.skip(f"the bundled demo log {DEMO} is absent (examples/make_demo.py makes it)")
    if shipped and not default_weights_path().is_file():
        pytest.skip(f"the shipped weights {default_weights_path()} are absent; the tiny-checkpoint "
                    "case runs the same command with --weights")
    out = tmp_path / "demo.motion.mcap"
    weights = [] if shipped else ["--weights", _checkpoint(tmp_path)]
    code, stdout, err = _cli(monkeypatch, capsys, "annotate", DEMO, "-o", out, "--end", "2.0",
                             "--json", *weights)
    assert code == 0, err
    assert json.loads(stdout)["sweeps"] >= 5
    with open(out, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert set(MOTION) <= topics
