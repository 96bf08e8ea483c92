"""The ego-motion compensation layer (model/egomotion.py) and its axis convention."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from readers.transforms import from_xyz_yaw, invert
from workbench.errors import InputError
from workbench.grid import GridConfig, cell_centers, curr_from_prev, point_cells
from workbench.model.egomotion import warp

GRID = GridConfig.square(2.0)  # 20 x 20 cells of 0.2 m


def _cfp(x: float, y: float, yaw: float) -> torch.Tensor:
    """curr_from_prev of an ego that moved by (x, y, yaw) in the previous frame -> (1, 4, 4)."""
    world_from_prev = np.eye(4)
    world_from_curr = from_xyz_yaw(x, y, 0.0, yaw)
    return torch.from_numpy(curr_from_prev(world_from_prev, world_from_curr)[None])


def _cell_of(x: float, y: float) -> tuple[int, int]:
    """(row i, column j) of a metric point, through the grid module."""
    kij, ok = point_cells(GRID, torch.tensor([[x, y, 0.0]], dtype=torch.float64))
    assert ok.all()
    return int(kij[0, 1]), int(kij[0, 2])


def _hot(i: int, j: int, dtype=torch.float32) -> torch.Tensor:
    h = torch.zeros(1, 1, GRID.H, GRID.W, dtype=dtype)
    h[0, 0, i, j] = 1.0
    return h


def test_identity_transform_returns_the_input():
    """An identity ego motion leaves the map unchanged."""
    h = torch.rand(2, 3, GRID.H, GRID.W)
    out = warp(h, torch.eye(4, dtype=torch.float64).repeat(2, 1, 1), GRID)
    torch.testing.assert_close(out, h, atol=1e-5, rtol=0)


def test_forward_motion_moves_content_back_by_whole_cells():
    """Ego moves forward 1 m: static content moves back 5 cells (-x, column j - 5)."""
    out = warp(_hot(7, 12), _cfp(1.0, 0.0, 0.0), GRID)
    expected = _hot(7, 7)
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)


def test_left_motion_moves_content_right_in_rows():
    """Ego moves left (+y) 0.4 m: content moves to row i - 2."""
    out = warp(_hot(9, 4), _cfp(0.0, 0.4, 0.0), GRID)
    torch.testing.assert_close(out, _hot(7, 4), atol=1e-5, rtol=0)


def test_yaw_90_degrees_rotates_content_clockwise_in_the_ego_frame():
    """Ego yaws +90 deg: a point ahead at (x, y) lands at (y, -x) in the current frame."""
    centres = cell_centers(GRID)
    i, j = 8, 15  # metric (1.1, -0.3)
    x, y = centres[i, j]
    out = warp(_hot(i, j), _cfp(0.0, 0.0, math.pi / 2), GRID)
    torch.testing.assert_close(out, _hot(*_cell_of(y, -x)), atol=1e-5, rtol=0)


def test_round_trip_recovers_interior_cells():
    """Warping by T then by T^-1 recovers a smooth map away from the borders."""
    yy, xx = torch.meshgrid(torch.arange(GRID.H), torch.arange(GRID.W), indexing="ij")
    h = (torch.sin(xx / 4.0) + torch.cos(yy / 5.0)).to(torch.float64)[None, None]
    cfp = _cfp(0.37, -0.21, math.radians(7.0))
    back = torch.from_numpy(invert(cfp[0].numpy())[None])
    out = warp(warp(h, cfp, GRID), back, GRID)
    inner = (slice(None), slice(None), slice(5, -5), slice(5, -5))
    torch.testing.assert_close(out[inner], h[inner], atol=2e-2, rtol=0)


def test_warp_is_differentiable_gradcheck():
    """gradcheck of the warp with respect to the map, in float64."""
    g = GridConfig.square(0.6)  # 6 x 6
    h = torch.rand(1, 2, g.H, g.W, dtype=torch.float64, requires_grad=True)
    cfp = _cfp(0.13, 0.07, 0.3)
    assert torch.autograd.gradcheck(lambda t: warp(t, cfp, g), (h,))


def test_voxeliser_and_cell_centres_share_the_axes():
    """A point at metric (x, y) is assigned to the cell whose centre is nearest to it."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1.99, 1.99, size=(50, 2))
    kij, ok = point_cells(GRID, torch.from_numpy(np.c_[xy, np.zeros(50)]))
    assert ok.all()
    centres = cell_centers(GRID).reshape(-1, 2)
    nearest = np.argmin(((xy[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(kij[:, 1].numpy() * GRID.W + kij[:, 2].numpy(), nearest)


def test_warped_content_sits_at_the_transformed_point():
    """After the warp, a point's cell content sits at the cell of `curr_from_prev @ point`."""
    cfp = _cfp(0.6, -0.4, math.pi / 2)  # whole cells and a quarter turn: exact on the grid
    p_prev = np.array([0.9, 0.5, 0.0, 1.0])
    p_curr = cfp[0].numpy() @ p_prev
    ic, jc = _cell_of(*p_curr[:2])
    out = warp(_hot(*_cell_of(*p_prev[:2])), cfp, GRID)
    assert out[0, 0, ic, jc] == pytest.approx(1.0, abs=1e-5)
    assert out.sum() == pytest.approx(1.0, abs=1e-5)


def test_bad_transform_shape_is_a_typed_error():
    """A transform that is not (B, 4, 4) raises InputError naming the shapes."""
    with pytest.raises(InputError, match=r"\(1, 4, 4\)"):
        warp(torch.zeros(1, 1, GRID.H, GRID.W), torch.eye(3)[None], GRID)
