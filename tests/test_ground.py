"""What annotate publishes of a model step: the local ground and the ground gate
(`workbench.objects.ground`, `objects.published_grids`), a sweep without history published static,
and
both in annotate's per-sweep step (`workbench.annotate._pass.AfterModel.frame`)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from workbench.annotate._pass import AfterModel
from workbench.errors import ConfigError
from workbench.grid import GridConfig, metric_to_cell
from workbench.objects.ground import gate_grids, road_only_cells
from workbench.model.stream import StepResult
from workbench.objects import ObjectConfig, point_cell_index, published_grids, published_objects
from workbench.objects.tracking import Tracker, TrackerConfig

GRID = GridConfig.square(10.0)  # 100 x 100 cells of 0.2 m
ROAD_Z = -1.8


def _scene(rng: np.random.Generator):
    """A flat road at -1.8 m with 2 cm noise over the grid, and a car body (0.3-1.5 m above it)
    over x in [2, 6], y in [-1, 1]. Returns (xyz, is_body)."""
    road = np.column_stack([rng.uniform(-9.9, 9.9, 30000), rng.uniform(-9.9, 9.9, 30000),
                            ROAD_Z + rng.uniform(0.0, 0.02, 30000)])
    body = np.column_stack([rng.uniform(2, 6, 3000), rng.uniform(-1, 1, 3000),
                            ROAD_Z + rng.uniform(0.3, 1.5, 3000)])
    return np.vstack([road, body]).astype(np.float32), np.r_[np.zeros(30000, bool),
                                                               np.ones(3000, bool)]


def _step(velocity_mps: float = 5.0, history: int = 4) -> StepResult:
    """Every cell moving at `velocity_mps` along x, probability 1 (as a halo would be)."""
    velocity = np.zeros((2, GRID.H, GRID.W), np.float32)
    velocity[0] = velocity_mps
    return StepResult(velocity, np.ones((GRID.H, GRID.W), np.float32), False, None, 0, history)


def test_road_only_cells_are_cells_with_points_and_none_above_the_clearance():
    xyz = np.array([[0.1, 0.1, 0.08],    # cell A: road only, 0.03 above B's road
                    [1.1, 1.1, 0.05],    # cell B (the next 1 m block): road and a body point
                    [1.15, 1.15, 0.5],
                    [3.1, 3.1, 0.0]], np.float32)  # cell C: alone in its neighbourhood
    cells = point_cell_index(GRID, xyz)
    road = road_only_cells(GRID, cells, xyz[:, 2], 0.2)
    a, b, c = metric_to_cell(GRID, xyz[[0, 1, 3], :2])
    assert road[tuple(a)] and road[tuple(c)] and not road[tuple(b)]
    assert road.sum() == 2  # cells without points are never road-only
    # At clearance 0.02, A (0.03 above its ground) is not road any more; C (0.0) still is.
    road = road_only_cells(GRID, cells, xyz[:, 2], 0.02)
    assert road[tuple(c)] and road.sum() == 1
    # Points outside the grid (cell -1) are ignored.
    assert not road_only_cells(GRID, np.array([-1]), np.array([0.0]), 0.2).any()


def test_the_ground_is_the_lowest_point_of_the_3_by_3_metre_neighbourhood():
    # One road point at z = 0 at (0.5, 0.5); a point 2 m away (two 1 m blocks over) at 0.15 m
    # is 0.15 above the ground of its own neighbourhood only if that holds the road point.
    near = np.array([[0.5, 0.5, 0.0], [1.5, 0.5, 0.15]], np.float32)  # next block
    far = np.array([[0.5, 0.5, 0.0], [2.5, 0.5, 0.15]], np.float32)  # two blocks over
    for xyz, expect_road in ((near, False), (far, True)):
        cells = point_cell_index(GRID, xyz)
        road = road_only_cells(GRID, cells, xyz[:, 2], 0.1)
        assert road.ravel()[cells[1]] == expect_road  # far: its own lowest point is its ground
    # A grid whose cells do not tile 1 m blocks evenly still works (blocks padded at the edge).
    odd = GridConfig.square(10.2, cell_m=0.3)  # 68 x 68 cells, not a multiple of 3
    xyz = np.array([[10.0, 10.0, 0.0], [-10.0, -10.0, 1.0]], np.float32)
    cells = point_cell_index(odd, xyz)
    assert road_only_cells(odd, cells, xyz[:, 2], 0.1).shape == (odd.H, odd.W)


def test_the_scene_road_is_gated_and_the_body_is_not():
    xyz, body = _scene(np.random.default_rng(1))
    cells = point_cell_index(GRID, xyz)
    road = road_only_cells(GRID, cells, xyz[:, 2], 0.1).ravel()
    assert road[cells[~body]].mean() > 0.95  # road cells (a few share a cell with the body)
    assert not road[cells[body]].any()


def test_gate_grids_zeroes_the_road_cells_and_leaves_its_inputs():
    step = _step()
    road = np.zeros((GRID.H, GRID.W), bool)
    road[10:20, 30:40] = True
    v, p = gate_grids(step.velocity, step.dynamic_prob, road)
    assert (v[:, road] == 0).all() and (p[road] == 0).all()
    assert (v[0, ~road] == 5.0).all() and (p[~road] == 1.0).all()
    assert (step.velocity[0] == 5.0).all() and (step.dynamic_prob == 1.0).all()
    assert v.dtype == np.float32 and p.dtype == np.float32


def test_published_grids_keeps_the_body_cells_and_their_lowest_points_moving():
    xyz, body = _scene(np.random.default_rng(2))
    step = _step()
    gated = published_grids(step, xyz, GRID, ObjectConfig())
    cells = point_cell_index(GRID, xyz)
    body_cells = np.zeros(GRID.H * GRID.W, bool)
    body_cells[cells[body]] = True
    speed = np.hypot(*gated.velocity.reshape(2, -1))
    # Every cell with a body point keeps the model's velocity; every road-only cell with points
    # is static; cells without points keep it too.
    assert (speed[body_cells] == 5.0).all()
    road_cells = np.zeros_like(body_cells)
    road_cells[cells[~body]] = True
    road_cells &= ~body_cells
    assert (speed[road_cells] == 0).all() and (gated.dynamic_prob.ravel()[road_cells] == 0).all()
    empty = np.ones_like(body_cells)
    empty[cells[cells >= 0]] = False
    assert empty.any() and (speed[empty] == 5.0).all()
    assert gated.reset == step.reset and gated.num_dropped == step.num_dropped


def test_ground_gate_zero_is_off_and_negative_is_a_config_error():
    xyz, _ = _scene(np.random.default_rng(3))
    step = _step()
    assert published_grids(step, xyz, GRID, ObjectConfig(ground_gate_m=0.0)) is step
    with pytest.raises(ConfigError, match="ground_gate_m"):
        ObjectConfig(ground_gate_m=-0.1)


def test_a_sweep_without_history_is_published_static_and_detects_nothing():
    xyz, _ = _scene(np.random.default_rng(5))
    sweep = SimpleNamespace(xyz=xyz, t_ns=1_000_000_000, world_from_sensor=np.eye(4))
    fresh = _step(history=0)
    out = published_grids(fresh, xyz, GRID, ObjectConfig())
    assert not out.velocity.any() and not out.dynamic_prob.any()
    assert (fresh.velocity[0] == 5.0).all()  # the model's own result is not written
    tracker = Tracker(TrackerConfig(min_hits=1))
    assert published_objects(fresh, sweep, GRID, ObjectConfig(), tracker) == []
    assert tracker._tracks == []
    # min_history 0 publishes it as the model made it (the ground gate still applies).
    raw = published_grids(fresh, xyz, GRID, ObjectConfig(min_history=0, ground_gate_m=0.0))
    assert raw is fresh
    # The default waits for two earlier sweeps (a second sweep is also published static).
    assert not published_grids(_step(history=1), xyz, GRID, ObjectConfig()).velocity.any()
    assert published_grids(_step(history=2), xyz, GRID, ObjectConfig()).velocity.any()
    with pytest.raises(ConfigError, match="min_history"):
        ObjectConfig(min_history=-1)


def _after_model(objects: ObjectConfig) -> AfterModel:
    return AfterModel(motion=None, tracker=Tracker(TrackerConfig()), grid=GRID, objects=objects,
                      summary=None, recorder=None, on_frame=None)


def test_annotate_publishes_the_road_static_and_clusters_the_ungated_grid():
    xyz, body = _scene(np.random.default_rng(4))
    sweep = SimpleNamespace(xyz=xyz, t_ns=1_000_000_000, index=0,
                            world_from_sensor=np.eye(4), frame_id="lidar")
    step = _step()
    # Only the car's cells and a ring of halo cells around them are dynamic in the model's grid.
    prob = np.zeros((GRID.H, GRID.W), np.float32)
    (i0, j0), (i1, j1) = metric_to_cell(GRID, np.array([[1.6, -1.4], [6.4, 1.4]]))
    prob[min(i0, i1):max(i0, i1) + 1, min(j0, j1):max(j0, j1) + 1] = 1.0
    step = step._replace(velocity=step.velocity * prob, dynamic_prob=prob)

    gated_pass = _after_model(ObjectConfig())
    ungated_pass = _after_model(dataclasses.replace(ObjectConfig(), ground_gate_m=0.0))
    for k in range(3):  # a track is published from its third detection
        sweep.t_ns, sweep.index = 1_000_000_000 + k * 100_000_000, k
        frame, ungated = gated_pass.frame(sweep, step), ungated_pass.frame(sweep, step)
    cells = point_cell_index(GRID, xyz)
    in_halo = prob.ravel()[cells] > 0
    body_cells = np.zeros(GRID.H * GRID.W, bool)
    body_cells[cells[body]] = True
    on_body_cell = body_cells[cells]
    assert (frame.point_velocity[on_body_cell, 0] == 5.0).all()
    assert frame.point_dynamic[on_body_cell].all()
    halo_road = in_halo & ~on_body_cell
    assert halo_road.sum() > 100
    assert (frame.point_velocity[halo_road] == 0).all() and not frame.point_dynamic[halo_road].any()
    # The published grids are the gated ones: the halo's road cells are static there.
    halo_road_cells = np.unique(cells[halo_road])
    assert (frame.velocity.reshape(2, -1)[:, halo_road_cells] == 0).all()
    assert (frame.dynamic_prob.ravel()[halo_road_cells] == 0).all()
    assert (ungated.velocity.reshape(2, -1)[0, halo_road_cells] == 5.0).all()
    assert (ungated.dynamic_prob.ravel()[halo_road_cells] == 1.0).all()

    assert (ungated.point_velocity[in_halo, 0] == 5.0).all()
    # The objects come from the model's own grid either way: the same boxes, halo included.
    assert len(frame.objects) == len(ungated.objects) == 1
    np.testing.assert_allclose(frame.objects[0].size_m, ungated.objects[0].size_m)
    assert frame.objects[0].size_m[0] > 4.5  # the 4 m body plus the halo
