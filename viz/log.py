"""One function per rerun stream. Each logs at the stream's current time; `Recorder` sets it.

Entity paths mirror frames:
- `world/ego`: `Transform3D` world_from_sensor; everything under `world/ego/lidar` is in the
  sensor frame of the sweep (REP-103: x forward, y left, z up, metres).
- `world/ego/lidar/points`, `.../objects` (+ `.../objects/velocity` arrows, `.../object_labels`),
  `.../velocity_grid` (ground-plane texture), `world/ego_path` (world frame).
- `bev/velocity` (+ `bev/velocity/objects`, `bev/velocity/labels`), `bev/dynamic`: BEV images
  (orientation: `viz.bev`).
- Every object's box carries its label (shown on hover), but only the readable few
  (`readable_objects`) are drawn, as separate label entities.
- `plots/moving_objects`, `plots/mean_speed`: time series. `legend/hsv_wheel`: static legend.
Colours: `viz.colors`.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import rerun as rr

from viz.bev import bev_image, bev_pixels, bev_vectors, box_corners_xy, ground_texture
from viz.colors import bev_rgb, hsv_wheel, point_rgb, velocity_rgb, velocity_rgba
from workbench.frame import MotionObject
from workbench.grid import GridConfig

__all__ = [
    "BEV_DYNAMIC",
    "BEV_LABELS",
    "BEV_OBJECTS",
    "BEV_VELOCITY",
    "EGO",
    "EGO_PATH",
    "GROUND_GRID",
    "LEGEND",
    "OBJECTS",
    "OBJECT_LABELS",
    "OBJECT_VELOCITY",
    "PLOT_MEAN_SPEED",
    "PLOT_MOVING",
    "POINTS",
    "log_dynamic_grid",
    "log_ego_path",
    "log_legend",
    "log_object_stats",
    "log_objects",
    "log_points",
    "log_pose",
    "log_velocity_grid",
    "object_labels",
    "readable_objects",
]

EGO = "world/ego"
POINTS = "world/ego/lidar/points"
OBJECTS = "world/ego/lidar/objects"
OBJECT_VELOCITY = "world/ego/lidar/objects/velocity"
OBJECT_LABELS = "world/ego/lidar/object_labels"
GROUND_GRID = "world/ego/lidar/velocity_grid"
EGO_PATH = "world/ego_path"
BEV_VELOCITY = "bev/velocity"
BEV_OBJECTS = "bev/velocity/objects"
BEV_LABELS = "bev/velocity/labels"
BEV_DYNAMIC = "bev/dynamic"
PLOT_MOVING = "plots/moving_objects"
PLOT_MEAN_SPEED = "plots/mean_speed"
LEGEND = "legend/hsv_wheel"
LABEL_RGB = (235, 235, 235)  # label text takes its entity's colour: light on the dark views


def log_pose(rec: rr.RecordingStream, world_from_sensor: np.ndarray) -> None:
    """The sensor frame of this sweep: (4, 4) world_from_sensor as `world/ego`."""
    from readers.transforms import to_quat_xyzw

    q_xyzw, t = to_quat_xyzw(np.asarray(world_from_sensor, dtype=np.float64))
    rec.log(EGO, rr.Transform3D(translation=t, quaternion=rr.Quaternion(xyzw=q_xyzw)))


def log_points(rec: rr.RecordingStream, xyz: np.ndarray, velocity: np.ndarray,
               dynamic: np.ndarray, *, max_speed_mps: float) -> None:
    """(N, 3) sensor-frame points coloured by (N, 2) velocity; (N,) static points grey."""
    colors = point_rgb(velocity, dynamic, max_speed_mps=max_speed_mps)
    rec.log(POINTS, rr.Points3D(np.ascontiguousarray(xyz, dtype=np.float32), colors=colors))


def log_velocity_grid(rec: rr.RecordingStream, grid: GridConfig, velocity: np.ndarray, *,
                      max_speed_mps: float, ground_z_m: float, ground_plane: bool = True,
                      occupied: np.ndarray | None = None) -> None:
    """(2, H, W) velocity grid as the `bev/velocity` image and the 3D ground-plane texture.

    `occupied`: (H, W) bool, the static cells shown grey in the BEV image (`viz.colors.bev_rgb`);
    None: none.
    """
    if occupied is None:
        occupied = np.zeros(grid.shape, dtype=bool)
    rgb = bev_rgb(velocity[0], velocity[1], occupied, max_speed_mps=max_speed_mps)  # (H, W, 3)
    rec.log(BEV_VELOCITY, rr.Image(bev_image(rgb)))
    if ground_plane:
        rgba = velocity_rgba(velocity[0], velocity[1], max_speed_mps=max_speed_mps)  # (H, W, 4)
        rec.log(GROUND_GRID, rr.GridMap(
            data=ground_texture(rgba).tobytes(),
            format=rr.components.ImageFormat(width=grid.W, height=grid.H, color_model="RGBA",
                                             channel_datatype="U8"),
            cell_size=grid.cell_m,
            translation=[grid.x_min_m, grid.y_min_m, ground_z_m],
            opacity=0.99,  # below 1 turns on blending, so alpha-0 (static) cells are see-through
        ))


def log_dynamic_grid(rec: rr.RecordingStream, dynamic_prob: np.ndarray) -> None:
    """(H, W) p(dynamic) in [0, 1] as an 8-bit grey BEV image (white = dynamic)."""
    p = np.nan_to_num(np.asarray(dynamic_prob, dtype=np.float32), nan=0.0)
    grey = np.rint(np.clip(p, 0.0, 1.0) * 255.0).astype(np.uint8)
    rec.log(BEV_DYNAMIC, rr.Image(bev_image(grey), color_model="L"))


def _object_arrays(objects: Sequence[MotionObject]) -> dict[str, np.ndarray]:
    M = len(objects)
    return {
        "center": np.array([o.center_m for o in objects], dtype=np.float64).reshape(M, 3),
        "size": np.array([o.size_m for o in objects], dtype=np.float64).reshape(M, 3),
        "yaw": np.array([o.yaw_rad for o in objects], dtype=np.float64).reshape(M),
        "velocity": np.array([o.velocity_mps[:2] for o in objects],
                             dtype=np.float64).reshape(M, 2),
        "track": np.array([o.track_id for o in objects], dtype=np.int64).reshape(M),
    }


def object_labels(objects: Sequence[MotionObject]) -> list[str]:
    """`#<track id> <speed> m/s`; objects not yet tracked (track id -1) show `#?`."""
    return [f"#{o.track_id if o.track_id >= 0 else '?'} {o.speed_mps:.1f} m/s" for o in objects]


def readable_objects(objects: Sequence[MotionObject], *, moving_speed_mps: float,
                     max_labels: int, label_footprint_m: tuple[float, float]) -> list[int]:
    """Indices of the objects worth a drawn label: moving (at least `moving_speed_mps`), nearest
    to the sensor first, at most `max_labels`, and none whose label would cover one kept before
    it. A label covers about `label_footprint_m` = (along x, along y) metres of the ground in the
    BEV panel (text is wide: up the image is x, across it is y); two labels clash when their
    objects' centres are closer than that on both axes. A busy street has dozens of movers, and
    their labels, drawn all at once, cover each other."""
    a = _object_arrays(objects)
    speed = np.hypot(a["velocity"][:, 0], a["velocity"][:, 1])
    xy = a["center"][:, :2]
    reach = np.asarray(label_footprint_m, dtype=np.float64)
    kept: list[int] = []
    for k in np.argsort(np.hypot(xy[:, 0], xy[:, 1]), kind="stable"):
        if len(kept) == max_labels:
            break
        if speed[k] < moving_speed_mps:
            continue
        if kept and (np.abs(xy[kept] - xy[k]) < reach).all(axis=1).any():
            continue
        kept.append(int(k))
    return kept


def log_objects(rec: rr.RecordingStream, grid: GridConfig, objects: Sequence[MotionObject], *,
                max_speed_mps: float, arrow_s: float, labelled: Sequence[int] | None = None
                ) -> None:
    """Objects as rotated `Boxes3D` + velocity `Arrows3D` (3D) and outlines + arrows (BEV).

    Arrows start at the box centre and are `velocity * arrow_s` long (the distance covered in
    `arrow_s` seconds). Labels are drawn for the objects `labelled` (indices; None: all), above
    the box in 3D and at its centre in the BEV. An empty list clears the previous frame's boxes.
    """
    a = _object_arrays(objects)
    labels = object_labels(objects)
    labelled = list(range(len(objects))) if labelled is None else list(labelled)
    colors = velocity_rgb(a["velocity"][:, 0], a["velocity"][:, 1], max_speed_mps=max_speed_mps)
    half_yaw = a["yaw"] / 2.0
    # rotation about z by yaw, xyzw
    quats = np.stack([np.zeros_like(half_yaw), np.zeros_like(half_yaw), np.sin(half_yaw),
                      np.cos(half_yaw)], axis=1)
    arrows = np.concatenate([a["velocity"], np.zeros((len(objects), 1))], axis=1) * arrow_s
    rec.log(OBJECTS, rr.Boxes3D(
        centers=a["center"].astype(np.float32), half_sizes=(a["size"] / 2.0).astype(np.float32),
        quaternions=quats.astype(np.float32), colors=colors, labels=labels, show_labels=False,
    ))
    rec.log(OBJECT_VELOCITY, rr.Arrows3D(
        origins=a["center"].astype(np.float32), vectors=arrows.astype(np.float32), colors=colors,
    ))
    top = a["center"][labelled] + np.stack([np.zeros(len(labelled)), np.zeros(len(labelled)),
                                            a["size"][labelled, 2] / 2.0], axis=1)
    picked = [labels[k] for k in labelled]
    rec.log(OBJECT_LABELS, rr.Points3D(top.astype(np.float32).reshape(-1, 3), radii=0.0,
                                       colors=LABEL_RGB, labels=picked, show_labels=True))
    outline = box_corners_xy(a["center"][:, :2], a["size"][:, :2], a["yaw"])  # (M, 5, 2)
    rec.log(BEV_OBJECTS, rr.LineStrips2D(list(bev_pixels(grid, outline)), colors=colors,
                                         labels=labels, show_labels=False, draw_order=20.0))
    rec.log(f"{BEV_OBJECTS}/velocity", rr.Arrows2D(
        origins=bev_pixels(grid, a["center"][:, :2]),
        vectors=bev_vectors(grid, a["velocity"] * arrow_s), colors=colors, draw_order=21.0,
    ))
    rec.log(BEV_LABELS, rr.Points2D(bev_pixels(grid, a["center"][labelled, :2]).reshape(-1, 2),
                                    radii=0.0, colors=LABEL_RGB, labels=picked,
                                    show_labels=True, draw_order=22.0))


def log_object_stats(rec: rr.RecordingStream, objects: Sequence[MotionObject], *,
                     moving_speed_mps: float) -> None:
    """The number of objects at or above `moving_speed_mps`, and their mean speed (m/s).

    The mean is not logged when no object moves (a gap in the plot, not a false zero).
    """
    speeds = np.array([o.speed_mps for o in objects], dtype=np.float64)
    moving = speeds[speeds >= moving_speed_mps]
    rec.log(PLOT_MOVING, rr.Scalars(float(moving.size)))
    if moving.size:
        rec.log(PLOT_MEAN_SPEED, rr.Scalars(float(moving.mean())))


def log_ego_path(rec: rr.RecordingStream, world_xyz: np.ndarray) -> None:
    """(P, 3) world positions of the sensor so far, as one line strip in the world frame."""
    rec.log(EGO_PATH, rr.LineStrips3D([np.asarray(world_xyz, dtype=np.float32)]))


def log_legend(rec: rr.RecordingStream, *, max_speed_mps: float, size_px: int = 256) -> None:
    """The HSV colour wheel (static): up +x, left +y, rim = `max_speed_mps`."""
    rec.log(LEGEND, rr.Image(hsv_wheel(size_px, max_speed_mps=max_speed_mps)), static=True)
