"""Label rasterisation: boxes with velocities -> known / velocity / dynamic / ignore cells."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workbench.grid import GridConfig, cell_centers
from workbench.labels import LabelBoxes, Labels, rasterize_labels

GRID = GridConfig.square(4.0)  # 40 x 40 cells of 0.2 m, z -3..2 m


def _boxes(centers, sizes, yaws, velocities, yaw_rates=None) -> LabelBoxes:
    k = len(centers)
    return LabelBoxes(
        center=np.asarray(centers, np.float64).reshape(k, 3),
        size=np.asarray(sizes, np.float64).reshape(k, 3),
        yaw=np.asarray(yaws, np.float64).reshape(k),
        velocity=np.asarray(velocities, np.float64).reshape(k, 2),
        yaw_rate=np.zeros(k) if yaw_rates is None else np.asarray(yaw_rates, np.float64),
    )


def _points_at_every_cell(grid: GridConfig) -> np.ndarray:
    c = cell_centers(grid).reshape(-1, 2)
    return np.concatenate([c, np.zeros((len(c), 1))], axis=1).astype(np.float32)


def test_box_lights_cells_whose_centres_are_inside() -> None:
    """An axis-aligned box at metric (x, y) lights exactly the cells whose centres lie inside it."""
    # Edges on cell boundaries (even multiples of 0.1 m), so no centre sits on an edge.
    boxes = _boxes([[1.0, -2.0, 0.0]], [[1.2, 0.8, 1.5]], [0.0], [[2.0, 0.0]])
    lab = rasterize_labels(GRID, boxes, _points_at_every_cell(GRID))
    c = cell_centers(GRID)
    expected = (np.abs(c[..., 0] - 1.0) <= 0.6) & (np.abs(c[..., 1] + 2.0) <= 0.4)
    assert expected.sum() == 6 * 4  # x centres 0.5..1.5 -> 6 columns, y -2.3..-1.7 -> 4 rows
    np.testing.assert_array_equal(lab.known, expected)
    # Axis convention: column j follows x, row i follows y.
    rows, cols = np.nonzero(lab.known)
    assert set(cols.tolist()) == set(range(22, 28)) and set(rows.tolist()) == set(range(8, 12))
    np.testing.assert_allclose(lab.velocity[0][expected], 2.0)
    assert not lab.velocity[:, ~expected].any()


def test_rotated_box_cells() -> None:
    """A box rotated by 45 degrees lights the cells inside its rotated footprint, not its AABB."""
    yaw = math.pi / 4
    boxes = _boxes([[0.0, 0.0, 0.0]], [[3.0, 0.4, 1.0]], [yaw], [[1.0, 1.0]])
    lab = rasterize_labels(GRID, boxes, _points_at_every_cell(GRID))
    c = cell_centers(GRID)
    along = c[..., 0] * math.cos(yaw) + c[..., 1] * math.sin(yaw)
    across = -c[..., 0] * math.sin(yaw) + c[..., 1] * math.cos(yaw)
    expected = (np.abs(along) <= 1.5) & (np.abs(across) <= 0.2)
    np.testing.assert_array_equal(lab.known, expected)
    # The diagonal cell centred at (0.9, 0.9) (row 24, col 24) is inside; (0.9, -0.9) (row 15),
    # inside the box's axis-aligned bounds, is not.
    assert lab.known[24, 24] and not lab.known[15, 24]


def test_refinement_keeps_only_occupied_cells() -> None:
    """Cells inside a box without points are not known and not dynamic."""
    boxes = _boxes([[0.0, 0.0, 0.0]], [[2.0, 2.0, 1.0]], [0.0], [[3.0, 0.0]])
    pts = np.array([[0.1, 0.1, 0.0], [0.15, 0.05, 0.5], [-0.5, 0.3, 0.0],
                    [0.3, 0.3, 5.0]], np.float32)  # the last one is above the grid's z range
    lab = rasterize_labels(GRID, boxes, pts)
    assert lab.known.sum() == 2
    assert lab.known[20, 20] and lab.known[21, 17]
    assert lab.dynamic.sum() == 2 and lab.dynamic.dtype == np.float32
    assert (lab.velocity[:, ~lab.known] == 0).all()


@pytest.mark.parametrize("speed, dynamic", [(0.79, 0.0), (0.81, 1.0)])
def test_dynamic_threshold(speed: float, dynamic: float) -> None:
    """A known cell is dynamic iff its speed exceeds theta = 0.8 m/s."""
    boxes = _boxes([[0.0, 0.0, 0.0]], [[1.0, 1.0, 1.0]], [0.0], [[0.0, speed]])
    lab = rasterize_labels(GRID, boxes, np.array([[0.05, 0.05, 0.0]], np.float32))
    assert lab.known.sum() == 1
    assert lab.dynamic[20, 20] == dynamic
    assert lab.velocity[1, 20, 20] == pytest.approx(speed)


def test_yaw_rate_gives_rigid_velocity_at_cell_centre() -> None:
    """With a yaw rate w, a cell at offset d from the box centre gets v + w x d."""
    boxes = _boxes([[0.0, 0.0, 0.0]], [[4.0, 2.0, 1.0]], [0.0], [[5.0, 0.0]], yaw_rates=[0.5])
    pts = np.array([[1.5, 0.5, 0.0]], np.float32)  # cell centre (1.5, 0.5)
    lab = rasterize_labels(GRID, boxes, pts)
    i, j = int((0.5 + 4) / 0.2), int((1.5 + 4) / 0.2)
    assert lab.known.sum() == 1 and lab.known[i, j]
    c = cell_centers(GRID)[i, j]
    np.testing.assert_allclose(lab.velocity[:, i, j], [5.0 - 0.5 * c[1], 0.5 * c[0]], rtol=1e-6)


def test_ignore_points_outside_label_boxes() -> None:
    """Cells with ignored (unlabelled-mover) points are ignored unless a label box covers them."""
    boxes = _boxes([[0.0, 0.0, 0.0]], [[1.0, 1.0, 1.0]], [0.0], [[2.0, 0.0]])
    pts = np.array([[0.05, 0.05, 0.0], [2.05, 2.05, 0.0], [-3.0, -3.0, 0.0]], np.float32)
    ignore = np.array([True, True, False])
    lab = rasterize_labels(GRID, boxes, pts, ignore_points=ignore)
    assert lab.ignore.sum() == 1 and lab.ignore[30, 30]
    assert lab.known[20, 20] and not lab.ignore[20, 20]


def test_background_is_the_occupied_static_world() -> None:
    """Background cells: occupied, outside every label box, not ignored (the point of an
    unlabelled mover is neither background nor known; the box's point is known)."""
    boxes = _boxes([[0.0, 0.0, 0.0]], [[1.0, 1.0, 1.0]], [0.0], [[2.0, 0.0]])
    pts = np.array([[0.05, 0.05, 0.0], [2.05, 2.05, 0.0], [-3.0, -3.0, 0.0], [-3.1, 1.5, 0.0]],
                   np.float32)
    lab = rasterize_labels(GRID, boxes, pts, ignore_points=np.array([False, True, False, False]))
    expected = np.zeros(GRID.shape, bool)
    expected[5, 5] = expected[27, 4] = True  # (-3, -3) and (-3.1, 1.5): rows are y, columns x
    np.testing.assert_array_equal(lab.background, expected)
    assert lab.known[20, 20] and lab.ignore[30, 30]
    batch = Labels.stack([lab, lab])
    assert tuple(batch.background.shape) == (2, 40, 40) and batch.background.sum() == 4


def test_boxes_outside_the_grid_are_skipped() -> None:
    """A box entirely outside the grid lights nothing; one straddling the edge is clipped."""
    boxes = _boxes([[10.0, 0.0, 0.0], [4.0, 0.0, 0.0]], [[2, 2, 1], [1.2, 1.2, 1.0]], [0, 0],
                   [[1, 0], [1, 0]])
    lab = rasterize_labels(GRID, boxes, _points_at_every_cell(GRID))
    assert lab.known.sum() == 3 * 6  # columns 37..39 (x 3.5..3.9) x rows 17..22 (y -0.5..0.5)
    assert lab.known[17:23, 37:].all()


def test_stack_makes_batched_tensors() -> None:
    """Labels.stack gives (B, 2, H, W) velocity and (B, H, W) masks as torch tensors."""
    lab = rasterize_labels(GRID, LabelBoxes.empty(), np.zeros((0, 3), np.float32))
    batch = Labels.stack([lab, lab])
    assert tuple(batch.velocity.shape) == (2, 2, 40, 40)
    assert tuple(batch.known.shape) == (2, 40, 40) and batch.known.dtype.is_floating_point is False


def test_label_boxes_require_velocities() -> None:
    """Boxes without velocities (raw detections) are refused with a clear message."""
    from readers.groundtruth import Box

    b = Box(id=3, cls="car", center=np.zeros(3), size=np.ones(3), yaw=0.0, velocity=None)
    with pytest.raises(ValueError, match="velocities"):
        LabelBoxes.from_boxes([b])
