"""viz: HSV coding, BEV orientation, the .rrd recording read back, /motion/* decoding, view."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

import rerun as rr
from readers.sweep import Sweep
from readers.transforms import from_xyz_yaw
from viz import Recorder, VizConfig
from viz.bev import bev_image, bev_pixels, bev_vectors, ground_texture
from viz.colors import (EMPTY_CELL_RGB, STATIC_CELL_RGB, STATIC_POINT_RGB, bev_rgb, hsv_wheel,
                        point_rgb, velocity_rgb, velocity_rgba)
from workbench.errors import DecodeError, InputError, MissingDependencyError, OutputExistsError
from workbench.frame import MotionFrame, MotionObject
from workbench.grid import GridConfig, cell_centers, metric_to_cell

GRID = GridConfig.square(4.0, 0.5)  # 16 x 16 cells
T0 = 1_700_000_000_000_000_000


# -- synthetic inputs ------------------------------------------------------------------------
def make_pair(index: int, *, n_points: int = 50) -> tuple[Sweep, MotionFrame]:
    """A sweep with a +x mover (points 0..9) and a +y mover object; the rest static."""
    H, W = GRID.shape
    rng = np.random.default_rng(index)
    xyz = rng.uniform(-3.5, 3.5, (n_points, 3)).astype(np.float32)
    velocity = np.zeros((2, H, W), np.float32)
    ij = metric_to_cell(GRID, np.array([[2.25, 1.25]]))[0]  # the +x mover's cell (centre)
    velocity[0, ij[0], ij[1]] = 5.0
    dyn = (np.hypot(velocity[0], velocity[1]) > 0).astype(np.float32)
    pv = np.zeros((n_points, 2), np.float32)
    pd = np.zeros(n_points, bool)
    pv[:10], pd[:10] = (5.0, 0.0), True
    objects = [
        MotionObject(np.array([2.25, 1.25, 0.5]), np.array([4.0, 2.0, 1.5]), 0.3,
                     np.array([5.0, 0.0]), track_id=3),
        MotionObject(np.array([-2.0, -1.0, 0.5]), np.array([1.0, 1.0, 1.8]), -1.0,
                     np.array([0.0, 1.5]), track_id=-1),
    ]
    pose = from_xyz_yaw(1.5 * index, 0.2 * index, 0.0, 0.05 * index)
    t = T0 + index * 100_000_000
    sweep = Sweep(t_ns=t, points=xyz, fields=("x", "y", "z"), frame_id="lidar",
                  world_from_sensor=pose, log_time_ns=t + 5, index=index)
    frame = MotionFrame(t_ns=t, index=index, grid=GRID, velocity=velocity, dynamic_prob=dyn,
                        point_velocity=pv, point_dynamic=pd, objects=objects,
                        world_from_sensor=pose, frame_id="lidar")
    return sweep, frame


def record(path: Path, n_frames: int = 3, config: VizConfig = VizConfig(), **kw) -> list:
    pairs = [make_pair(i, **kw) for i in range(n_frames)]
    with Recorder(path, config=config) as rec:
        for s, f in pairs:
            rec.log_frame(s, f)
    return pairs


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """{entity path: {column: values per row, sorted by frame}} of the first recording."""
    out: dict[str, dict[str, list]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        rb = chunk.to_record_batch()
        cols = {}
        for name in rb.schema.names:
            col = rb.column(name)
            if pa.types.is_timestamp(col.type):
                col = col.cast(pa.int64())
            cols[name] = col.to_pylist()
        ent = out.setdefault(chunk.entity_path, {})
        for name, values in cols.items():
            ent.setdefault(name, []).extend(values)
    for ent in out.values():
        if "frame" in ent:
            order = np.argsort(ent["frame"], kind="stable")
            for name in ent:
                ent[name] = [ent[name][k] for k in order]
    return out


def component_types(path: Path) -> dict[str, set[str]]:
    types: dict[str, set[str]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        for f in chunk.to_record_batch().schema:
            t = (f.metadata or {}).get(b"rerun:component_type")
            if t:
                types.setdefault(chunk.entity_path, set()).add(t.decode())
    return types


def rgba_of(packed: int) -> tuple[int, int, int, int]:
    return tuple(int(packed) >> s & 0xFF for s in (24, 16, 8, 0))


# -- HSV coding ------------------------------------------------------------------------------
@pytest.mark.parametrize("v, rgb", [
    ((10.0, 0.0), (255, 0, 0)),      # +x: hue 0, red
    ((0.0, 10.0), (128, 255, 0)),    # +y: hue 90, chartreuse
    ((-10.0, 0.0), (0, 255, 255)),   # -x: hue 180, cyan
    ((0.0, -10.0), (128, 0, 255)),   # -y: hue 270, violet
    ((5.0, 0.0), (255, 128, 128)),   # half of max speed: half saturation
    ((30.0, 0.0), (255, 0, 0)),      # above max speed: clipped to full saturation
    ((0.0, 0.0), (255, 255, 255)),   # zero: white
])
def test_hsv_direction_and_speed(v, rgb):
    """Hue is the direction of (vx, vy) counter-clockwise from +x; saturation is speed / max."""
    assert tuple(velocity_rgb(np.float32(v[0]), np.float32(v[1]), max_speed_mps=10.0)) == rgb


def test_hsv_is_vectorised_over_grids():
    """A (2, H, W) grid maps to (H, W, 3) uint8, cell by cell."""
    vel = np.zeros((2, 3, 4), np.float32)
    vel[1, 2, 3] = 10.0
    rgb = velocity_rgb(vel[0], vel[1], max_speed_mps=10.0)
    assert rgb.shape == (3, 4, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[2, 3]) == (128, 255, 0) and tuple(rgb[0, 0]) == (255, 255, 255)


def test_ground_texture_colours_are_transparent_where_static():
    """velocity_rgba: zero and non-finite velocities get alpha 0, moving cells alpha 255."""
    rgba = velocity_rgba(np.array([0.0, 1.0, np.nan]), np.array([0.0, 0.0, 0.0]),
                         max_speed_mps=10.0)
    assert list(rgba[:, 3]) == [0, 255, 0]


def test_points_static_grey_moving_coloured():
    """Static points are STATIC_POINT_RGB whatever their velocity; dynamic ones use HSV."""
    rgb = point_rgb(np.array([[10.0, 0.0], [10.0, 0.0]]), np.array([True, False]),
                    max_speed_mps=10.0)
    assert tuple(rgb[0]) == (255, 0, 0) and tuple(rgb[1]) == STATIC_POINT_RGB


def test_wheel_legend_matches_bev_orientation():
    """The legend's top is +x (red), its left +y (chartreuse), centre white, corners clear."""
    w = hsv_wheel(64, max_speed_mps=10.0)
    assert w.shape == (64, 64, 4)
    top, left = w[1, 31:33, :3].astype(int), w[31:33, 1, :3].astype(int)
    assert np.all(np.abs(top - [255, 0, 0]) <= [0, 20, 20])  # rim pixel: ~95% saturated
    assert np.all(np.abs(left - [128, 255, 0]) <= [20, 0, 20])
    assert np.all(w[31:33, 31:33, :3] >= 245)
    assert w[0, 0, 3] == 0 and w[32, 32, 3] == 255


# -- BEV orientation -------------------------------------------------------------------------
def test_bev_image_puts_forward_up_and_left_left():
    """A cell ahead (+x) is above the image centre, a cell to the left (+y) left of it."""
    H, W = GRID.shape
    t = np.zeros((H, W), np.uint8)
    ahead = metric_to_cell(GRID, np.array([[3.0, 0.0]]))[0]
    left = metric_to_cell(GRID, np.array([[0.0, 3.0]]))[0]
    t[tuple(ahead)], t[tuple(left)] = 1, 2
    img = bev_image(t)
    assert img.shape == (W, H)
    (r1, c1), (r2, c2) = np.argwhere(img == 1)[0], np.argwhere(img == 2)[0]
    assert r1 < W / 2 and abs(c1 - H / 2) <= 1  # up
    assert c2 < H / 2 and abs(r2 - W / 2) <= 1  # left


def test_bev_pixels_land_on_the_cells_pixel_centre():
    """bev_pixels of every cell centre (workbench.grid) is the centre of that cell's pixel."""
    H, W = GRID.shape
    ids = np.arange(H * W).reshape(H, W)
    img = bev_image(ids)
    uv = bev_pixels(GRID, cell_centers(GRID))  # (H, W, 2)
    c, r = np.floor(uv[..., 0]).astype(int), np.floor(uv[..., 1]).astype(int)
    assert np.array_equal(img[r, c], ids)
    assert np.allclose(uv - np.floor(uv), 0.5)


def test_bev_vectors_follow_image_axes():
    """+x points up the image (-v), +y points left (-u), scaled to pixels."""
    assert np.allclose(bev_vectors(GRID, np.array([[1.0, 0.0], [0.0, 1.0]])),
                       [[0.0, -2.0], [-2.0, 0.0]])


def test_ground_texture_reverses_rows_for_gridmap():
    """GridMap data row 0 is the grid's last (y_max) row."""
    t = np.arange(6).reshape(3, 2)
    assert np.array_equal(ground_texture(t), [[4, 5], [2, 3], [0, 1]])


# -- the recording ---------------------------------------------------------------------------
def test_recording_has_the_documented_entities_and_types(tmp_path):
    """Each stream is at its entity path with the archetype's component types."""
    record(tmp_path / "a.rrd")
    types = component_types(tmp_path / "a.rrd")
    expect = {
        "/world/ego": "rerun.components.Translation3D",
        "/world/ego/lidar/points": "rerun.components.Position3D",
        "/world/ego/lidar/objects": "rerun.components.HalfSize3D",
        "/world/ego/lidar/objects/velocity": "rerun.components.Vector3D",
        "/world/ego/lidar/velocity_grid": "rerun.components.CellSize",
        "/world/ego_path": "rerun.components.LineStrip3D",
        "/bev/velocity": "rerun.components.ImageBuffer",
        "/bev/velocity/objects": "rerun.components.LineStrip2D",
        "/bev/velocity/labels": "rerun.components.Position2D",
        "/world/ego/lidar/object_labels": "rerun.components.Position3D",
        "/bev/dynamic": "rerun.components.ImageBuffer",
        "/plots/moving_objects": "rerun.components.Scalar",
        "/plots/mean_speed": "rerun.components.Scalar",
        "/legend/hsv_wheel": "rerun.components.ImageBuffer",
    }
    for entity, t in expect.items():
        assert t in types.get(entity, set()), (entity, types.get(entity))


def test_time_is_set_on_frame_and_log_time(tmp_path):
    """Rows carry the frame index and the sweep's log time (not the wall clock)."""
    pairs = record(tmp_path / "a.rrd")
    ego = read_rrd(tmp_path / "a.rrd")["/world/ego"]
    assert ego["frame"] == [f.index for _, f in pairs]
    assert ego["log_time"] == [s.log_time_ns for s, _ in pairs]


def test_pose_is_the_sensor_transform(tmp_path):
    """world/ego's translation and quaternion are world_from_sensor's."""
    pairs = record(tmp_path / "a.rrd")
    ego = read_rrd(tmp_path / "a.rrd")["/world/ego"]
    for (_, f), t, q in zip(pairs, ego["Transform3D:translation"], ego["Transform3D:quaternion"]):
        assert np.allclose(t[0], f.world_from_sensor[:3, 3], atol=1e-5)
        yaw = 2 * np.arctan2(q[0][2], q[0][3])
        assert np.isclose(yaw, np.arctan2(f.world_from_sensor[1, 0], f.world_from_sensor[0, 0]))


def test_boxes_and_arrows_match_objects(tmp_path):
    """Box centres, half sizes, yaw, labels and arrow vectors come from the MotionObjects."""
    pairs = record(tmp_path / "a.rrd", config=VizConfig(arrow_s=2.0))
    rrd = read_rrd(tmp_path / "a.rrd")
    boxes, arrows = rrd["/world/ego/lidar/objects"], rrd["/world/ego/lidar/objects/velocity"]
    objs = pairs[0][1].objects
    assert np.allclose(boxes["Boxes3D:centers"][0], [o.center_m for o in objs])
    assert np.allclose(boxes["Boxes3D:half_sizes"][0], [o.size_m / 2 for o in objs])
    yaws = [2 * np.arctan2(q[2], q[3]) for q in boxes["Boxes3D:quaternions"][0]]
    assert np.allclose(yaws, [o.yaw_rad for o in objs], atol=1e-6)
    assert boxes["Boxes3D:labels"][0] == ["#3 5.0 m/s", "#? 1.5 m/s"]
    assert np.allclose(arrows["Arrows3D:vectors"][0], [[10.0, 0, 0], [0, 3.0, 0]])
    assert np.allclose(arrows["Arrows3D:origins"][0], [o.center_m for o in objs])


def test_point_colours_moving_vs_static(tmp_path):
    """A dynamic point moving +x is red at full speed; a static point is grey."""
    record(tmp_path / "a.rrd", config=VizConfig(max_speed_mps=5.0))
    pts = read_rrd(tmp_path / "a.rrd")["/world/ego/lidar/points"]
    colors = pts["Points3D:colors"][0]
    assert len(pts["Points3D:positions"][0]) == 50
    assert rgba_of(colors[0])[:3] == (255, 0, 0)
    assert rgba_of(colors[20])[:3] == STATIC_POINT_RGB


def _pair_with_a_pole_and_road(index: int = 0) -> tuple[Sweep, MotionFrame]:
    """make_pair's frame over a sweep of road returns (z = -1.7 m) everywhere in x, y < 0 but a
    pole at (-2.25, -2.25) rising to z = 0.5 m; the +x mover's cell holds points too."""
    from dataclasses import replace
    sweep, frame = make_pair(index)
    xy = np.stack(np.meshgrid(np.arange(-3.75, 0.0, 0.5), np.arange(-3.75, 0.0, 0.5)), -1)
    road = np.concatenate([xy.reshape(-1, 2), np.full((xy.size // 2, 1), -1.7)], axis=1)
    pole = np.array([[-2.25, -2.25, z] for z in np.linspace(-1.7, 0.5, 8)])
    mover = np.array([[2.25, 1.25, z] for z in np.linspace(-1.7, -0.2, 5)])
    xyz = np.concatenate([road, pole, mover]).astype(np.float32)
    n = len(xyz)
    sweep = replace(sweep, points=xyz)
    frame = replace(frame, point_velocity=np.zeros((n, 2), np.float32),
                    point_dynamic=np.zeros(n, bool))
    return sweep, frame


def bev_pixel(pix: np.ndarray, xy) -> tuple[int, int, int]:
    u, v = bev_pixels(GRID, np.asarray(xy, dtype=np.float64))
    return tuple(int(c) for c in pix[int(v), int(u)])


def test_bev_image_tells_empty_static_and_moving_cells_apart(tmp_path):
    """bev/velocity is (W, H) RGB: road-only and empty cells dark, the pole grey, the mover red."""
    with Recorder(tmp_path / "a.rrd", config=VizConfig(max_speed_mps=5.0)) as rec:
        rec.log_frame(*_pair_with_a_pole_and_road())
    img = read_rrd(tmp_path / "a.rrd")["/bev/velocity"]
    fmt = img["Image:format"][0][0]
    H, W = GRID.shape
    assert (fmt["height"], fmt["width"]) == (W, H)
    pix = np.array(img["Image:buffer"][0][0], np.uint8).reshape(W, H, 3)
    assert bev_pixel(pix, [2.25, 1.25]) == (255, 0, 0)              # moving +x, full speed
    assert bev_pixel(pix, [-2.25, -2.25]) == STATIC_CELL_RGB         # the pole: occupied, static
    assert bev_pixel(pix, [-1.25, -3.25]) == EMPTY_CELL_RGB          # road returns only
    assert bev_pixel(pix, [2.25, -2.25]) == EMPTY_CELL_RGB           # no returns at all
    kinds = {tuple(c) for c in pix.reshape(-1, 3)}
    assert kinds == {(255, 0, 0), STATIC_CELL_RGB, EMPTY_CELL_RGB}


def test_bev_colours_of_the_three_kinds_are_far_apart():
    """Empty, static and the slowest moving cell differ by at least 100 RGB levels pairwise."""
    vx = np.array([0.0, 0.0, 0.05], np.float32)  # empty, static, moving at 0.05 m/s of 10
    rgb = bev_rgb(vx, np.zeros(3, np.float32), np.array([False, True, True]),
                  max_speed_mps=10.0).astype(float)
    gaps = [np.linalg.norm(rgb[i] - rgb[j]) for i, j in ((0, 1), (0, 2), (1, 2))]
    assert min(gaps) > 100, rgb


def test_bev_rgb_rejects_mismatched_shapes():
    """vx, vy and the occupancy mask must share one shape."""
    with pytest.raises(InputError, match="one shape"):
        bev_rgb(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((3, 2), bool), max_speed_mps=1.0)


def _mover(x: float, y: float, speed: float, track: int) -> MotionObject:
    return MotionObject(np.array([x, y, 0.0]), np.array([4.0, 2.0, 1.5]), 0.0,
                        np.array([speed, 0.0]), track_id=track)


def test_labels_go_to_the_nearest_movers_that_do_not_cover_each_other():
    """Static objects get no label; a mover beside a nearer labelled one is skipped; at most N."""
    from viz.log import readable_objects
    objects = [_mover(30.0, 0.0, 5.0, 0), _mover(5.0, 0.0, 0.1, 1),   # far mover, near static
               _mover(8.0, 0.0, 3.0, 2), _mover(9.0, 4.0, 3.0, 3),    # near mover, its neighbour
               _mover(-12.0, 20.0, 2.0, 4), _mover(0.0, -40.0, 2.0, 5)]
    kw = dict(moving_speed_mps=0.8, label_footprint_m=(5.0, 18.0))
    assert readable_objects(objects, max_labels=10, **kw) == [2, 4, 0, 5]
    assert readable_objects(objects, max_labels=2, **kw) == [2, 4]


def test_only_readable_labels_are_drawn(tmp_path):
    """Boxes keep every label but hide them; the label entities draw the chosen ones only."""
    from dataclasses import replace
    sweep, frame = make_pair(0)
    frame = replace(frame, objects=[_mover(8.0, 0.0, 3.0, 2), _mover(9.0, 4.0, 3.0, 3),
                                    _mover(3.0, 3.0, 0.0, 7)])
    with Recorder(tmp_path / "a.rrd") as rec:
        rec.log_frame(sweep, frame)
    rrd = read_rrd(tmp_path / "a.rrd")
    boxes = rrd["/world/ego/lidar/objects"]
    assert boxes["Boxes3D:labels"][0] == ["#2 3.0 m/s", "#3 3.0 m/s", "#7 0.0 m/s"]
    assert boxes["Boxes3D:show_labels"][0] == [False]
    assert rrd["/world/ego/lidar/object_labels"]["Points3D:labels"][0] == ["#2 3.0 m/s"]
    assert np.allclose(rrd["/world/ego/lidar/object_labels"]["Points3D:positions"][0],
                       [[8.0, 0.0, 0.75]])
    assert rrd["/bev/velocity/labels"]["Points2D:labels"][0] == ["#2 3.0 m/s"]


def test_blueprint_hides_the_side_panels_and_follows_the_sensor(tmp_path):
    """The recording's default blueprint: side panels collapsed, the 3D view at world/ego."""
    import rerun.blueprint as rrb
    record(tmp_path / "a.rrd", n_frames=1)
    reader = rr.chunk.RrdReader(tmp_path / "a.rrd")
    (bp,) = reader.blueprints()
    found = {}
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        for name in rb.schema.names:
            if not pa.types.is_timestamp(rb.column(name).type):
                found.setdefault((chunk.entity_path, name), rb.column(name).to_pylist())
    states = {e: v for (e, n), v in found.items() if n.endswith(":state")}
    collapsed = [[rrb.components.PanelState.Collapsed.value]]
    assert states == {"/blueprint_panel": collapsed, "/selection_panel": collapsed,
                      "/time_panel": collapsed}
    origins = [v[0] for (e, n), v in found.items() if n.endswith(":space_origin")]
    assert ["world/ego"] in origins


def test_ground_plane_is_placed_at_the_grid_corner(tmp_path):
    """The GridMap sits at (x_min, y_min, ground_z) with the grid's cell size and RGBA data."""
    record(tmp_path / "a.rrd", config=VizConfig(ground_z_m=-1.5))
    g = read_rrd(tmp_path / "a.rrd")["/world/ego/lidar/velocity_grid"]
    assert np.allclose(g["GridMap:translation"][0][0], [GRID.x_min_m, GRID.y_min_m, -1.5])
    assert np.isclose(g["GridMap:cell_size"][0][0], GRID.cell_m)
    assert len(g["GridMap:data"][0][0]) == GRID.H * GRID.W * 4


def test_plots_count_moving_objects_and_mean_speed(tmp_path):
    """Objects at or above moving_speed_mps are counted; the mean is over those."""
    record(tmp_path / "a.rrd", config=VizConfig(moving_speed_mps=2.0))
    rrd = read_rrd(tmp_path / "a.rrd")
    assert rrd["/plots/moving_objects"]["Scalars:scalars"][0] == [1.0]
    assert rrd["/plots/mean_speed"]["Scalars:scalars"][0] == [5.0]


def test_ego_path_grows_in_world_frame(tmp_path):
    """world/ego_path holds every pose's translation so far."""
    pairs = record(tmp_path / "a.rrd")
    path = read_rrd(tmp_path / "a.rrd")["/world/ego_path"]["LineStrips3D:strips"]
    assert np.allclose(path[-1][0], [f.world_from_sensor[:3, 3] for _, f in pairs])


def test_decimation_and_frame_range(tmp_path):
    """max_points caps points per frame; frame_start/end/every pick the logged frames."""
    cfg = VizConfig(max_points=12, frame_start=1, frame_end=5, frame_every=2)
    record(tmp_path / "a.rrd", n_frames=8, config=cfg)
    pts = read_rrd(tmp_path / "a.rrd")["/world/ego/lidar/points"]
    assert pts["frame"] == [1, 3, 5]
    assert all(len(p) <= 12 for p in pts["Points3D:positions"])


def test_rrd_verify_passes(tmp_path):
    """The bundled `rerun rrd verify` accepts the recording."""
    record(tmp_path / "a.rrd")
    run = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "verify",
                          str(tmp_path / "a.rrd")], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr


def test_recorder_is_atomic(tmp_path):
    """An error while recording leaves no file; an existing file is not replaced."""
    out = tmp_path / "a.rrd"
    with pytest.raises(RuntimeError):
        with Recorder(out) as rec:
            rec.log_frame(*make_pair(0))
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    record(out, n_frames=1)
    with pytest.raises(OutputExistsError):
        Recorder(out)


def test_mismatched_frame_is_rejected(tmp_path):
    """A MotionFrame whose point results do not match the sweep raises InputError."""
    sweep, frame = make_pair(0)
    frame.point_velocity = frame.point_velocity[:5]
    with Recorder(tmp_path / "a.rrd") as rec:
        with pytest.raises(InputError, match="point_velocity"):
            rec.log_frame(sweep, frame)


# -- /motion/* channels ----------------------------------------------------------------------
def _pb_time(t_ns: int):
    from google.protobuf.timestamp_pb2 import Timestamp
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _grid_msg(grid: GridConfig, t_ns: int, planes: dict[str, np.ndarray], pad: int = 0):
    from foxglove_schemas_protobuf.Grid_pb2 import Grid
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField as F
    H, W = grid.shape
    names = list(planes)
    cell = np.stack([planes[n].astype("<f4") for n in names], axis=-1)  # (H, W, C)
    rows = np.zeros((H, W * 4 * len(names) + pad), np.uint8)
    rows[:, : W * 4 * len(names)] = cell.view(np.uint8).reshape(H, -1)
    m = Grid(timestamp=_pb_time(t_ns), frame_id="lidar", column_count=W,
             cell_stride=4 * len(names), row_stride=rows.shape[1], data=rows.tobytes())
    m.pose.position.x, m.pose.position.y = grid.x_min_m, grid.y_min_m
    m.pose.orientation.w = 1.0
    m.cell_size.x = m.cell_size.y = grid.cell_m
    m.fields.extend(F(name=n, offset=4 * k, type=F.FLOAT32) for k, n in enumerate(names))
    return m


def _cloud_msg(sweep: Sweep, frame: MotionFrame):
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField as F
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                   ("vx", "<f4"), ("vy", "<f4"), ("dynamic", "u1")])
    a = np.zeros(len(sweep), dt)
    a["x"], a["y"], a["z"] = sweep.xyz.T
    a["intensity"] = np.arange(len(sweep))
    a["vx"], a["vy"] = frame.point_velocity.T
    a["dynamic"] = frame.point_dynamic
    m = PointCloud(timestamp=_pb_time(sweep.t_ns), frame_id="lidar", point_stride=dt.itemsize,
                   data=a.tobytes())
    m.pose.orientation.w = 1.0
    types = {"<f4": F.FLOAT32, "|u1": F.UINT8}
    m.fields.extend(F(name=n, offset=dt.fields[n][1], type=types[dt.fields[n][0].str])
                    for n in dt.names)
    return m


def _objects_msg(frame: MotionFrame):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    m = SceneUpdate()
    for k, o in enumerate(frame.objects):
        e = m.entities.add(timestamp=_pb_time(frame.t_ns), frame_id="lidar", id=f"obj{k}")
        cube = e.cubes.add()
        cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = o.center_m
        cube.pose.orientation.z = np.sin(o.yaw_rad / 2)
        cube.pose.orientation.w = np.cos(o.yaw_rad / 2)
        cube.size.x, cube.size.y, cube.size.z = o.size_m
        arrow = e.arrows.add(shaft_length=o.speed_mps)
        heading = np.arctan2(o.velocity_mps[1], o.velocity_mps[0])
        arrow.pose.position.x, arrow.pose.position.y, arrow.pose.position.z = o.center_m
        arrow.pose.orientation.z = np.sin(heading / 2)
        arrow.pose.orientation.w = np.cos(heading / 2)
        e.metadata.add(key="track_id", value=str(o.track_id))
        e.metadata.add(key="speed_mps", value=f"{o.speed_mps:.6f}")
    return m


def write_motion_mcap(path: Path, pairs, *, skip: tuple[str, ...] = (), pad: int = 0) -> None:
    """An annotated log in the /motion/* contract of viz.motion_mcap, written with LogWriter."""
    from readers.writer import LogWriter
    with LogWriter(path) as w:
        _write_motion(w, pairs, skip=skip, pad=pad)


def _write_motion(w, pairs, *, skip: tuple[str, ...] = (), pad: int = 0) -> None:
    """Write the /motion/* messages of `pairs` into an open LogWriter."""
    for s, f in pairs:
        msgs = {
            "/motion/velocity_grid": _grid_msg(GRID, f.t_ns, {
                "vx": f.velocity[0], "vy": f.velocity[1],
                "speed": np.hypot(f.velocity[0], f.velocity[1])}, pad),
            "/motion/dynamic_grid": _grid_msg(GRID, f.t_ns, {"p_dynamic": f.dynamic_prob}),
            "/motion/points": _cloud_msg(s, f),
            "/motion/objects": _objects_msg(f),
        }
        for topic, m in msgs.items():
            if topic not in skip:
                w.write_protobuf(topic, m, s.log_time_ns)


def test_motion_mcap_round_trip(tmp_path):
    """Grids, points (+ extra fields), per-point motion and objects decode to what was written."""
    from viz.motion_mcap import read_motion_frames
    pairs = [make_pair(i) for i in range(3)]
    write_motion_mcap(tmp_path / "a.motion.mcap", pairs, pad=8)
    got = list(read_motion_frames(tmp_path / "a.motion.mcap"))
    assert len(got) == 3
    for (s0, f0), (s1, f1) in zip(pairs, got):
        assert f1.grid == GRID and f1.t_ns == f0.t_ns and s1.log_time_ns == s0.log_time_ns
        assert np.array_equal(f1.velocity, f0.velocity)
        assert np.array_equal(f1.dynamic_prob, f0.dynamic_prob)
        assert s1.fields == ("x", "y", "z", "intensity")
        assert np.array_equal(s1.xyz, s0.xyz)
        assert np.array_equal(f1.point_velocity, f0.point_velocity)
        assert np.array_equal(f1.point_dynamic, f0.point_dynamic)
        for a, b in zip(f0.objects, f1.objects):
            assert np.allclose(a.center_m, b.center_m) and np.allclose(a.size_m, b.size_m)
            assert np.isclose(a.yaw_rad, b.yaw_rad) and a.track_id == b.track_id
            assert np.allclose(a.velocity_mps, b.velocity_mps, atol=1e-5)


def test_motion_mcap_without_a_grid_is_a_decode_error(tmp_path):
    """A sweep lacking /motion/dynamic_grid raises DecodeError naming what was found."""
    from viz.motion_mcap import read_motion_frames
    write_motion_mcap(tmp_path / "a.motion.mcap", [make_pair(0)], skip=("/motion/dynamic_grid",))
    with pytest.raises(DecodeError, match="dynamic_grid"):
        list(read_motion_frames(tmp_path / "a.motion.mcap"))


def test_render_motion_mcap_to_rrd(tmp_path):
    """An annotated log renders through viz into a recording with one row per frame."""
    from viz.view import render_motion_mcap
    write_motion_mcap(tmp_path / "a.motion.mcap", [make_pair(i) for i in range(4)])
    n = render_motion_mcap(tmp_path / "a.motion.mcap", tmp_path / "a.rrd",
                           config=VizConfig(frame_end=2), poses_from_log=False)
    assert n == 3
    boxes = read_rrd(tmp_path / "a.rrd")["/world/ego/lidar/objects"]
    assert boxes["frame"] == [0, 1, 2]
    assert boxes["Boxes3D:labels"][0] == ["#3 5.0 m/s", "#? 1.5 m/s"]


# -- view ------------------------------------------------------------------------------------
def test_viewer_binds_localhost_by_default():
    """The viewer command binds 127.0.0.1 unless another interface is asked for."""
    from viz.view import viewer_command
    cmd = viewer_command("a.rrd", web=True)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and "--web-viewer" in cmd
    cmd = viewer_command("a.rrd", bind="0.0.0.0")
    assert cmd[cmd.index("--bind") + 1] == "0.0.0.0"


def test_view_rejects_range_options_for_an_rrd(tmp_path):
    """Frame range / decimation only apply when rendering an .mcap."""
    from viz.view import view
    record(tmp_path / "a.rrd", n_frames=1)
    with pytest.raises(InputError, match="frame_every"):
        view(tmp_path / "a.rrd", config=VizConfig(frame_every=2))


def test_screenshot_names_missing_system_packages(tmp_path):
    """Without a Vulkan driver, --screenshot names the system package to install."""
    from viz.screenshot import check_headless
    with pytest.raises(MissingDependencyError, match="apt-get install -y mesa-vulkan-drivers"):
        check_headless(icd_dirs=(str(tmp_path / "none"),))


def test_rendered_annotated_log_takes_poses_from_its_input_records(tmp_path):
    """world/ego follows the input log's own LiDAR + /tf poses at each sweep's time."""
    from dataclasses import replace

    from tests._readers import write_drive
    from viz.view import render_motion_mcap
    period, t0 = 100_000_000, 1_700_000_000_000_000_000
    pairs = []
    for i in range(3):
        s, f = make_pair(i)
        t = t0 + i * period + period // 3  # write_drive's sweep stamps and log times
        pairs.append((replace(s, t_ns=t, log_time_ns=t + 1000), replace(f, t_ns=t)))
    truth = write_drive(tmp_path / "a.motion.mcap", n_sweeps=3, period_ns=period, t0_ns=t0,
                        extra=lambda w: _write_motion(w, pairs))
    render_motion_mcap(tmp_path / "a.motion.mcap", tmp_path / "a.rrd")
    ego = read_rrd(tmp_path / "a.rrd")["/world/ego"]
    assert np.allclose([t[0] for t in ego["Transform3D:translation"]],
                       [p[:3, 3] for p in truth], atol=1e-4)


def test_recorder_logs_into_a_callers_stream(tmp_path):
    """Given a RecordingStream, Recorder logs into it and leaves its sinks to the caller."""
    import uuid
    stream = rr.RecordingStream("caller", recording_id=uuid.uuid4())
    stream.save(tmp_path / "c.rrd")
    rec = Recorder(stream)
    rec.log_frame(*make_pair(0))
    rec.close()
    stream.log("extra", rr.Points3D([[0.0, 0.0, 0.0]]))  # still open after close()
    stream.disconnect()
    rrd = read_rrd(tmp_path / "c.rrd")
    assert rrd["/world/ego"]["frame"] == [0] and "/extra" in rrd


def test_decodes_what_the_annotate_encoder_writes(tmp_path):
    """read_motion_frames inverts workbench.annotate.outputs.MotionChannelWriter (foxglove
    encoding)."""
    from readers.writer import LogWriter
    from viz.motion_mcap import read_motion_frames
    from workbench.annotate.outputs import MotionChannelWriter
    pairs = [make_pair(i) for i in range(2)]
    with LogWriter(tmp_path / "a.motion.mcap") as w:
        enc = MotionChannelWriter(w)
        for s, f in pairs:
            enc.write(s, f)
    got = list(read_motion_frames(tmp_path / "a.motion.mcap"))
    assert [f.index for _, f in got] == [0, 1]
    for (s0, f0), (s1, f1) in zip(pairs, got):
        assert f1.grid == GRID and np.array_equal(f1.velocity, f0.velocity)
        assert np.array_equal(f1.dynamic_prob, f0.dynamic_prob)
        assert np.array_equal(s1.points, s0.points) and s1.fields == s0.fields
        assert np.array_equal(f1.point_dynamic, f0.point_dynamic)
        assert [o.track_id for o in f1.objects] == [o.track_id for o in f0.objects]
        assert np.allclose([o.velocity_mps for o in f1.objects],
                           [o.velocity_mps for o in f0.objects], atol=1e-3)
        assert np.allclose([o.yaw_rad for o in f1.objects], [o.yaw_rad for o in f0.objects])
