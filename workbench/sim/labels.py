"""Ground-truth boxes and a noisy "detector" for one sweep (the `/gt/*` JSON channels).

Boxes are in the sensor frame at the sweep's header stamp (= the scan start), with velocities
over the ground in those axes. The detector sees only cars (moving or parked) and pedestrians
with enough LiDAR points, misses some, adds position/yaw/size noise and a few false positives,
and reports no velocity; detection ids are indices within the message, not track ids.
"""

from __future__ import annotations

import numpy as np

from readers.groundtruth import Box
from readers.transforms import invert
from workbench.sim.config import DetectorConfig
from workbench.sim.scene import Scene

__all__ = ["gt_boxes", "detections", "object_classes"]

_DETECTED_AS = {"car": "car", "parked_car": "car", "pedestrian": "pedestrian"}


def object_classes(scene: Scene) -> list[str]:
    """Class of every object index: parked cars first, then movers."""
    return [o.shape.cls for o in scene.world.objects] + list(scene.movers.classes)


def gt_boxes(scene: Scene, t_s: float, world_from_sensor: np.ndarray,
             max_range_m: float) -> list[Box]:
    """Every object within `max_range_m` at time `t_s`, in the sensor frame `world_from_sensor`.

    Box ids are the instance ids of `/gt/points` (object index + 1).
    """
    objs = scene.world.objects
    mv = scene.movers
    st = mv.states(scene.world.ground, np.array([t_s]))
    center = np.concatenate([
        np.array([[o.x_m, o.y_m, o.z_m + o.shape.size_m[2] / 2] for o in objs]).reshape(-1, 3),
        np.stack([st["x"][:, 0], st["y"][:, 0], st["z"][:, 0]], axis=1)])
    yaw = np.concatenate([[o.yaw_rad for o in objs], st["yaw"][:, 0]])
    vel = np.concatenate([np.zeros((len(objs), 3)),
                          np.stack([st["vx"][:, 0], st["vy"][:, 0], st["vz"][:, 0]], axis=1)])
    size = np.concatenate([np.array([o.shape.size_m for o in objs]).reshape(-1, 3), mv.sizes_m])
    classes = object_classes(scene)
    sfw = invert(world_from_sensor)
    c_s = center @ sfw[:3, :3].T + sfw[:3, 3]
    v_s = vel @ sfw[:3, :3].T
    sensor_yaw = np.arctan2(world_from_sensor[1, 0], world_from_sensor[0, 0])
    yaw_s = np.angle(np.exp(1j * (yaw - sensor_yaw)))
    near = np.flatnonzero(np.hypot(c_s[:, 0], c_s[:, 1]) < max_range_m)
    return [Box(id=int(i + 1), cls=classes[i], center=c_s[i], size=size[i], yaw=float(yaw_s[i]),
                velocity=v_s[i]) for i in near]


def detections(boxes: list[Box], points_per_id: np.ndarray, cfg: DetectorConfig,
               rng: np.random.Generator, ground_z_m: float = -1.8) -> list[Box]:
    """Noisy detections of the labelled classes among `boxes` (`points_per_id[id]` points).

    False positives stand on the plane z = `ground_z_m` of the sensor frame.
    """
    out: list[Box] = []
    for b in boxes:
        cls = _DETECTED_AS.get(b.cls)
        n_pts = points_per_id[b.id] if b.id < len(points_per_id) else 0
        rng_m = float(np.hypot(b.center[0], b.center[1]))
        if cls is None or n_pts < cfg.min_points or rng_m > cfg.max_range_m:
            continue
        if rng.random() < cfg.miss_prob:
            continue
        sigma = cfg.position_sigma_m + cfg.position_sigma_per_m * rng_m
        center = b.center + rng.normal(0, [sigma, sigma, sigma / 2])
        size = b.size * np.exp(rng.normal(0, cfg.size_sigma_frac, 3))
        yaw = b.yaw + rng.normal(0, cfg.yaw_sigma_rad)
        if cls == "car" and rng.random() < 0.03:
            yaw += np.pi  # heading flips: a classic detector failure
        out.append(Box(id=len(out), cls=cls, center=center, size=size,
                       yaw=float(np.angle(np.exp(1j * yaw))), velocity=None,
                       score=float(np.clip(rng.normal(0.8, 0.1), 0.3, 1.0))))
    for _ in range(rng.poisson(cfg.false_positives_per_sweep)):
        cls = "car" if rng.random() < 0.5 else "pedestrian"
        r, a = rng.uniform(5, cfg.max_range_m * 0.8), rng.uniform(-np.pi, np.pi)
        size = np.array([4.4, 1.8, 1.5]) if cls == "car" else np.array([0.6, 0.6, 1.7])
        out.append(Box(id=len(out), cls=cls,
                       center=np.array([r * np.cos(a), r * np.sin(a), ground_z_m + size[2] / 2]),
                       size=size * np.exp(rng.normal(0, 0.1, 3)), yaw=float(rng.uniform(-3, 3)),
                       velocity=None, score=float(rng.uniform(0.3, 0.6))))
    return out
