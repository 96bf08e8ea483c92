"""Moving-object extraction: DBSCAN over (x, y, s*v) and rotated boxes per cluster."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.errors import ConfigError
from workbench.grid import GridConfig, cell_centers
from workbench.objects import (ObjectConfig, extract_objects, min_area_rect, point_cell_index,
                               points_in_box)

GRID = GridConfig.square(10.0)  # 100 x 100 cells of 0.2 m


def _frame(blobs):
    """(velocity (2,H,W), dynamic_prob (H,W)) with each blob (mask (H,W), (vx, vy)) painted in."""
    velocity = np.zeros((2, *GRID.shape), np.float32)
    prob = np.zeros(GRID.shape, np.float32)
    for mask, v in blobs:
        velocity[:, mask] = np.asarray(v, np.float32)[:, None]
        prob[mask] = 0.9
    return velocity, prob


def _rect_mask(cx, cy, length, width, yaw=0.0):
    """Cells whose centres lie inside a rotated rectangle."""
    xy = cell_centers(GRID).reshape(-1, 2)
    inside = points_in_box(xy, np.array([cx, cy]), np.array([length, width]), yaw)
    return inside.reshape(GRID.shape)


def test_touching_blobs_with_different_velocities_are_split():
    """Two touching blobs moving 3 m/s apart become two objects with their own velocities."""
    left = _rect_mask(-1.0, 0.0, 2.0, 1.6)  # x in (-2, 0)
    right = _rect_mask(1.0, 0.0, 2.0, 1.6)  # x in (0, 2): shares an edge with `left`
    assert not (left & right).any()
    velocity, prob = _frame([(left, (2.0, 0.0)), (right, (-1.0, 0.0))])
    objects = extract_objects(velocity, prob, GRID, None, ObjectConfig())
    assert len(objects) == 2
    by_x = sorted(objects, key=lambda o: o.center_m[0])
    np.testing.assert_allclose(by_x[0].velocity_mps, [2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(by_x[1].velocity_mps, [-1.0, 0.0], atol=1e-6)
    assert by_x[0].num_cells == left.sum() and by_x[1].num_cells == right.sum()


def test_touching_blobs_with_equal_velocities_stay_one_object():
    """The same two touching blobs moving together form one object (the split is the velocity's)."""
    both = _rect_mask(-1.0, 0.0, 2.0, 1.6) | _rect_mask(1.0, 0.0, 2.0, 1.6)
    velocity, prob = _frame([(both, (2.0, 0.0))])
    objects = extract_objects(velocity, prob, GRID, None)
    assert len(objects) == 1
    np.testing.assert_allclose(objects[0].size_m[:2], [4.0, 1.6], atol=1e-6)


def test_the_pieces_of_one_rigid_body_are_one_object():
    """A truck's side seen as three slivers with 0.8 m gaps: three objects from the cells alone,
    one truck-long object when the rigid check says they are one body; a second body beside it
    stays its own object, and a lone cell of the body (DBSCAN noise) stays out."""
    pieces = [_rect_mask(x, 2.0, 2.0, 0.4) for x in (-3.4, -0.6, 2.2)]  # x from -4.4 to 3.2
    side = pieces[0] | pieces[1] | pieces[2]
    lone = _rect_mask(-5.1, 2.1, 0.2, 0.2)  # one cell, 0.8 m beyond the first piece
    other = _rect_mask(0.0, -3.0, 4.0, 1.6)
    velocity, prob = _frame([(side | lone, (7.0, 0.0)), (other, (7.0, 0.0))])
    assert len(extract_objects(velocity, prob, GRID, None)) == 4  # the lone cell is noise
    bodies = np.zeros(GRID.shape, np.int32)
    bodies[side | lone] = 3
    bodies[other] = 1
    objects = extract_objects(velocity, prob, GRID, None, bodies=bodies)
    assert len(objects) == 2
    truck = max(objects, key=lambda o: o.center_m[1])
    assert truck.num_cells == side.sum()
    np.testing.assert_allclose(truck.size_m[:2], [7.6, 0.4], atol=0.21)
    np.testing.assert_allclose(truck.velocity_mps, [7.0, 0.0], atol=1e-6)


def test_rotated_rectangle_box_recovers_yaw_and_size():
    """A 4.4 m x 1.8 m car rotated by 30 degrees gets its yaw and size back within a cell."""
    yaw = np.deg2rad(30.0)
    mask = _rect_mask(2.0, -1.0, 4.4, 1.8, yaw)
    v = 5.0 * np.array([np.cos(yaw), np.sin(yaw)])
    velocity, prob = _frame([(mask, v)])
    (obj,) = extract_objects(velocity, prob, GRID, None)
    assert abs(obj.yaw_rad - yaw) < np.deg2rad(4.0)
    np.testing.assert_allclose(obj.size_m[:2], [4.4, 1.8], atol=GRID.cell_m)
    np.testing.assert_allclose(obj.center_m[:2], [2.0, -1.0], atol=GRID.cell_m / 2)


def test_yaw_follows_the_velocity_direction():
    """An object driving towards -x gets yaw ~pi, not the long side's other direction."""
    velocity, prob = _frame([(_rect_mask(0.0, 3.0, 4.0, 1.8), (-6.0, 0.0))])
    (obj,) = extract_objects(velocity, prob, GRID, None)
    assert np.cos(obj.yaw_rad) == pytest.approx(-1.0, abs=1e-6)


def test_box_height_comes_from_the_highest_point_inside():
    """Top = the highest point inside the box, bottom = the lowest; a taller point outside is ignored."""
    velocity, prob = _frame([(_rect_mask(0.0, 0.0, 4.0, 2.0), (3.0, 0.0))])
    xyz = np.array([
        [0.5, 0.2, -1.7],  # ground under the car
        [1.0, -0.5, -0.3],
        [-1.2, 0.4, 0.1],  # roof: the highest point inside
        [-0.5, -0.3, -0.8],
        [2.6, 0.0, 1.5],  # a pole 0.6 m in front of the box: outside
        [0.0, 0.0, 5.0],  # above the grid's z range (a bridge): not something the model saw
    ])
    (obj,) = extract_objects(velocity, prob, GRID, xyz)
    assert obj.center_m[2] + obj.size_m[2] / 2 == pytest.approx(0.1)
    assert obj.center_m[2] - obj.size_m[2] / 2 == pytest.approx(-1.7)


def test_a_cluster_without_a_body_above_the_road_is_dropped():
    """Dynamic cells over road points only, or over no points at all, are no object; three
    points 0.2 m or more above the lowest one inside make one (the body test)."""
    velocity, prob = _frame([(_rect_mask(0.0, 0.0, 4.0, 2.0), (3.0, 0.0))])
    road = np.array([[x, y, -1.8 + 0.03 * k] for k, (x, y) in
                     enumerate([(-1.5, -0.5), (0.0, 0.5), (1.5, 0.0), (0.5, -0.8)])])
    body = np.array([[-1.0, 0.2, -1.0], [0.3, -0.4, -0.5], [1.2, 0.6, -1.55]])
    assert extract_objects(velocity, prob, GRID, road) == []
    assert extract_objects(velocity, prob, GRID, np.empty((0, 3))) == []
    assert extract_objects(velocity, prob, GRID, np.r_[road, body[:2]]) == []
    (obj,) = extract_objects(velocity, prob, GRID, np.r_[road, body])  # -1.55 >= -1.8 + 0.2
    assert obj.center_m[2] - obj.size_m[2] / 2 == pytest.approx(-1.8)
    assert len(extract_objects(velocity, prob, GRID, road, ObjectConfig(min_body_points=0))) == 1
    assert len(extract_objects(velocity, prob, GRID, None)) == 1  # no points: not tested
    with pytest.raises(ConfigError):
        ObjectConfig(min_body_points=-1)


def test_default_height_without_points():
    """Without LiDAR points the box gets the configured default height and bottom."""
    cfg = ObjectConfig(default_height_m=1.6, default_bottom_z_m=-1.9)
    velocity, prob = _frame([(_rect_mask(0.0, 0.0, 4.0, 2.0), (3.0, 0.0))])
    (obj,) = extract_objects(velocity, prob, GRID, None, cfg)
    assert obj.size_m[2] == pytest.approx(1.6)
    assert obj.center_m[2] == pytest.approx(-1.9 + 0.8)


def test_empty_input_gives_no_objects():
    """No dynamic cell (or only sub-threshold probabilities) -> []."""
    velocity = np.zeros((2, *GRID.shape), np.float32)
    assert extract_objects(velocity, np.zeros(GRID.shape), GRID, None) == []
    assert extract_objects(velocity + 3.0, np.full(GRID.shape, 0.3), GRID, np.zeros((0, 3))) == []


def test_slow_and_small_clusters_are_dropped():
    """A cluster slower than min_speed_mps, or smaller than min_cells, is not an object."""
    slow = _rect_mask(-4.0, 0.0, 2.0, 2.0)
    tiny = np.zeros(GRID.shape, bool)
    tiny[80, 80:82] = True  # two cells
    velocity, prob = _frame([(slow, (0.2, 0.1)), (tiny, (5.0, 0.0))])
    assert extract_objects(velocity, prob, GRID, None) == []


def test_single_cell_cluster_gets_a_cell_sized_box():
    """A lone dynamic cell (when min_cells allows it) is a box of one cell."""
    mask = np.zeros(GRID.shape, bool)
    mask[50, 60] = True
    velocity, prob = _frame([(mask, (2.0, 0.0))])
    cfg = ObjectConfig(min_cells=1, dbscan_min_samples=1)
    (obj,) = extract_objects(velocity, prob, GRID, None, cfg)
    np.testing.assert_allclose(obj.size_m[:2], [GRID.cell_m, GRID.cell_m])
    np.testing.assert_allclose(obj.center_m[:2], cell_centers(GRID)[50, 60])


def test_collinear_cells_get_a_one_cell_wide_box():
    """A straight line of cells (Qhull cannot hull it) is a box one cell wide along the line."""
    mask = np.zeros(GRID.shape, bool)
    idx = np.arange(10)
    mask[30 + idx, 30 + idx] = True  # a diagonal line of 10 cells
    velocity, prob = _frame([(mask, (1.0, 1.0))])
    cfg = ObjectConfig(min_cells=2, dbscan_min_samples=2)
    (obj,) = extract_objects(velocity, prob, GRID, None, cfg)
    assert obj.yaw_rad == pytest.approx(np.pi / 4)
    np.testing.assert_allclose(obj.size_m[:2], [9 * np.sqrt(2) * GRID.cell_m + GRID.cell_m, GRID.cell_m])


def test_min_area_rect_of_exact_rectangle_corners():
    """The minimum-area rectangle of a rotated rectangle's corners and inner points is that rectangle."""
    rng = np.random.default_rng(0)
    yaw = 1.1
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.concatenate([[[2, 0.5], [2, -0.5], [-2, 0.5], [-2, -0.5]],
                            rng.uniform([-2, -0.5], [2, 0.5], (50, 2))])
    xy = local @ np.array([[c, s], [-s, c]]) + [3.0, -1.0]
    centre, size, got_yaw = min_area_rect(xy)
    np.testing.assert_allclose(centre, [3.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(size, [4.0, 1.0], atol=1e-9)
    assert got_yaw == pytest.approx(yaw)


def test_mismatched_shapes_are_rejected():
    """A velocity grid that does not match the GridConfig raises a ConfigError naming both shapes."""
    with pytest.raises(ConfigError, match=r"\(2, 100, 100\).*\(2, 50, 50\)"):
        extract_objects(np.zeros((2, 50, 50)), np.zeros((50, 50)), GRID, None)


def test_boxes_fitted_together_match_each_box_alone():
    """Boxes fitted together (vectorised rectangles and heights) equal each blob's on its own."""
    rng = np.random.default_rng(3)
    blobs = [(_rect_mask(-6.0, -6.0, 3.0, 1.6, 0.5), (3.0, 1.0)),
             (_rect_mask(0.0, 0.0, 4.0, 2.0, -0.3), (-2.0, 4.0)),
             (_rect_mask(5.0, 4.0, 1.0, 1.0), (0.0, -2.5))]
    xyz = np.c_[rng.uniform(-10, 10, (20_000, 2)), rng.uniform(-2.5, 1.5, 20_000)]
    together = extract_objects(*_frame(blobs), GRID, xyz)
    alone = [extract_objects(*_frame([b]), GRID, xyz)[0] for b in blobs]
    assert len(together) == 3
    for obj in alone:
        (match,) = [o for o in together if np.allclose(o.center_m[:2], obj.center_m[:2])]
        np.testing.assert_array_equal(match.center_m, obj.center_m)
        np.testing.assert_array_equal(match.size_m, obj.size_m)
        assert match.yaw_rad == obj.yaw_rad


def test_point_cells_given_by_the_caller_give_the_same_objects():
    """Passing point_cell_index(grid, xyz) changes nothing; a wrong length is a ConfigError."""
    velocity, prob = _frame([(_rect_mask(1.0, -2.0, 4.0, 2.0, 0.4), (3.0, 0.0))])
    xyz = np.random.default_rng(0).uniform([-12, -12, -2], [12, 12, 1], (5000, 3))
    (a,) = extract_objects(velocity, prob, GRID, xyz)
    (b,) = extract_objects(velocity, prob, GRID, xyz, point_cells=point_cell_index(GRID, xyz))
    np.testing.assert_array_equal(a.center_m, b.center_m)
    np.testing.assert_array_equal(a.size_m, b.size_m)
    with pytest.raises(ConfigError, match="point_cells"):
        extract_objects(velocity, prob, GRID, xyz, point_cells=np.zeros(3, np.int64))
