"""The rigid-motion check (`workbench.methods.rigid`) and the methods around it
(`workbench.methods`)."""

from __future__ import annotations

import numpy as np

from workbench.grid import GridConfig
from workbench.methods import Method, published_tracker, rasterise, rasterise_bodies
from workbench.methods.rigid import RigidConfig, height_above_ground, rigid_motion
from workbench.objects.tracking import TrackerConfig

GRID = GridConfig()
DT = 0.1


def _box_shell(rng, n, centre, size, z0=-1.8):
    """(n, 3) points on the four sides and the top of a box standing on z0."""
    L, W, H = size
    face = rng.integers(0, 5, n)
    u, v = rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, 1.0, n)
    x = np.where(face == 0, L / 2, np.where(face == 1, -L / 2, u * L))
    y = np.where(face == 2, W / 2, np.where(face == 3, -W / 2, rng.uniform(-0.5, 0.5, n) * W))
    z = np.where(face == 4, H, v * H)
    return np.c_[x + centre[0], y + centre[1], z + z0 + 0.05]


def scene(rng, car_x: float, *, car: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(points, is_car) of one sweep in a sensor frame 1.8 m above a flat road: road, a wall,
    poles, a parked box and (optionally) a car whose centre is at x = car_x, y = 6 m."""
    parts = [np.c_[rng.uniform(-30, 30, 15000), rng.uniform(-20, 20, 15000),
                   np.full(15000, -1.8) + rng.normal(0, 0.01, 15000)],
             np.c_[rng.uniform(-30, 30, 4000), np.full(4000, -12.0), rng.uniform(-1.8, 3, 4000)],
             _box_shell(rng, 1500, (12.0, -6.0), (4.5, 1.9, 1.5))]
    for x in (-20, -5, 8, 22):
        parts.append(np.c_[rng.normal(x, 0.05, 200), rng.normal(9, 0.05, 200),
                           rng.uniform(-1.8, 2, 200)])
    static = np.concatenate(parts)
    moving = _box_shell(rng, 1200, (car_x, 6.0), (4.5, 1.9, 1.5)) if car else np.zeros((0, 3))
    pts = np.concatenate([static, moving]).astype(np.float32)
    return pts, np.r_[np.zeros(len(static), bool), np.ones(len(moving), bool)]


def test_a_moving_car_gets_its_velocity_and_the_static_world_stays_still():
    """A car at 8 m/s among static things (ego still): its points move, nothing else does."""
    rng = np.random.default_rng(0)
    prev, _ = scene(rng, 4.0)
    curr, is_car = scene(rng, 4.8)
    res = rigid_motion(curr, prev, np.eye(4), DT, GRID)
    assert res.accepted == 1
    body = is_car & (curr[:, 2] > -1.8 + 0.3)  # below the ground clearance points stay unlabelled
    assert res.point_dynamic[body].mean() > 0.95
    assert not res.point_dynamic[~is_car].any()
    moving = body & res.point_dynamic  # the velocity the car's published points carry
    np.testing.assert_allclose(res.point_velocity[moving].mean(axis=0), [8.0, 0.0], atol=0.4)
    # One body, numbered on exactly the published points; its cells carry it into the objects.
    assert np.array_equal(res.point_body > 0, res.point_dynamic)
    assert set(np.unique(res.point_body[res.point_dynamic])) == {1}
    bodies = rasterise_bodies(GRID, curr, res.point_body)
    assert set(np.unique(bodies)) == {0, 1}
    assert (rasterise(GRID, curr, res.point_velocity, res.point_dynamic)[1] > 0).sum() == \
        (bodies > 0).sum()


def test_the_ego_motion_is_taken_out_before_the_check():
    """The ego drives 1 m a sweep past a parked world: with its motion, nothing moves."""
    rng = np.random.default_rng(1)
    prev, _ = scene(rng, 0.0, car=False)
    curr, _ = scene(rng, 0.0, car=False)
    curr[:, 0] -= 1.0  # the world seen 1 m further on
    curr_from_prev = np.eye(4)
    curr_from_prev[0, 3] = -1.0
    res = rigid_motion(curr, prev, curr_from_prev, DT, GRID)
    assert res.accepted == 0 and not res.point_dynamic.any()
    # Without it (a pose error of 10 m/s), the parked world would be called moving.
    wrong = rigid_motion(curr, prev, np.eye(4), DT, GRID)
    assert wrong.point_dynamic.any()


def test_a_wrong_network_proposal_on_a_static_thing_is_rejected():
    """Hybrid: the network calls the parked box moving at 5 m/s; the check publishes it static."""
    rng = np.random.default_rng(2)
    prev, _ = scene(rng, 0.0, car=False)
    curr, _ = scene(rng, 0.0, car=False)
    box = (np.abs(curr[:, 0] - 12.0) < 2.5) & (np.abs(curr[:, 1] + 6.0) < 1.2) & (curr[:, 2] > -1.7)
    proposed = np.zeros((len(curr), 2), np.float32)
    proposed[box] = (5.0, 0.0)
    res = rigid_motion(curr, prev, np.eye(4), DT, GRID, candidates=box, proposed_velocity=proposed)
    assert res.clusters >= 1 and res.accepted == 0 and not res.point_dynamic.any()


def test_a_proposed_mover_is_accepted_with_the_fitted_velocity():
    """Hybrid: a proposal with a velocity 30 % off gets the car's own fitted velocity."""
    rng = np.random.default_rng(3)
    prev, _ = scene(rng, 4.0)
    curr, is_car = scene(rng, 4.8)
    proposed = np.zeros((len(curr), 2), np.float32)
    proposed[is_car] = (5.6, 0.0)
    res = rigid_motion(curr, prev, np.eye(4), DT, GRID, candidates=is_car,
                       proposed_velocity=proposed)
    body = is_car & (curr[:, 2] > -1.8 + 0.3)
    published = body & res.point_dynamic
    assert published.sum() > 0.9 * body.sum()
    np.testing.assert_allclose(res.point_velocity[published].mean(axis=0), [8.0, 0.0], atol=0.4)
    assert not res.point_dynamic[~is_car].any()


def test_a_turning_bus_far_away_gets_its_turn():
    """A 12 m bus 24 m ahead turning 4 degrees in a sweep: the fit runs about the bus, so the turn
    does not make it wander, and its published points get their own velocities (the ends of the
    bus move 0.4 m/s apart from its middle)."""
    rng = np.random.default_rng(5)
    prev, _ = scene(rng, 0.0, car=False)
    curr, _ = scene(rng, 0.0, car=False)
    c0, turn = np.array([24.0, 2.0]), np.radians(4.0)
    c1 = c0 + 0.8 * np.array([np.cos(turn / 2), np.sin(turn / 2)])
    rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    bus_prev = _box_shell(rng, 3000, c0, (12.0, 2.5, 3.0))
    bus = _box_shell(rng, 3000, (0.0, 0.0), (12.0, 2.5, 3.0))
    bus[:, :2] = bus[:, :2] @ rot.T + c1
    curr = np.r_[curr, bus].astype(np.float32)
    is_bus = np.r_[np.zeros(len(curr) - len(bus), bool), np.ones(len(bus), bool)]
    res = rigid_motion(curr, np.r_[prev, bus_prev].astype(np.float32), np.eye(4), DT, GRID)
    published = is_bus & res.point_dynamic
    assert res.accepted == 1 and published.sum() > 0.6 * is_bus.sum()
    was = (curr[:, :2] - c1) @ rot + c0  # each point one sweep ago
    truth = (curr[:, :2] - was) / DT
    err = np.linalg.norm(res.point_velocity[published] - truth[published], axis=1)
    assert err.mean() < 0.2
    assert not res.point_dynamic[~is_bus].any()


def test_a_van_that_turns_on_the_spot_is_not_published():
    """A 4.5 m van that turns 6 degrees about its middle while moving 8 cm: a turn on a 0.8 m
    radius, which nothing that steers does (a static thing under a small pose error fits such
    motions). The same fit is published without the rule."""
    rng = np.random.default_rng(0)
    prev, _ = scene(rng, 0.0, car=False)
    curr, _ = scene(rng, 0.0, car=False)
    c0, turn = np.array([10.0, -3.0]), np.radians(6.0)
    rot = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    van_prev = _box_shell(rng, 2000, c0, (4.5, 2.0, 2.0))
    van = _box_shell(rng, 2000, (0.0, 0.0), (4.5, 2.0, 2.0))
    van[:, :2] = van[:, :2] @ rot.T + c0 + (0.08, 0.0)
    prev, curr = np.r_[prev, van_prev].astype(np.float32), np.r_[curr, van].astype(np.float32)
    is_van = np.r_[np.zeros(len(curr) - len(van), bool), np.ones(len(van), bool)]
    assert not rigid_motion(curr, prev, np.eye(4), DT, GRID).point_dynamic.any()
    unruled = rigid_motion(curr, prev, np.eye(4), DT, GRID, RigidConfig(min_turn_radius_m=0.0))
    assert unruled.point_dynamic[is_van].mean() > 0.8


def test_canopy_above_the_road_is_not_a_candidate():
    """Points 4-6 m above the ground (tree crowns) are left out of the clusters."""
    rng = np.random.default_rng(4)
    prev, _ = scene(rng, 0.0, car=False)
    curr, _ = scene(rng, 0.0, car=False)
    crown = np.c_[rng.uniform(0, 4, 800), rng.uniform(2, 5, 800), rng.uniform(2.2, 4.2, 800)]
    res = rigid_motion(np.r_[curr, crown + (0.5, 0, 0)].astype(np.float32),
                       np.r_[prev, crown].astype(np.float32), np.eye(4), DT, GRID)
    assert not res.point_dynamic.any()


def test_height_above_ground_follows_a_slope():
    """On a 5 % slope a point 1 m above the road reads ~1 m, the road itself ~0."""
    x = np.linspace(-20, 20, 4001)
    road = np.c_[x, np.zeros_like(x), 0.05 * x]
    h = height_above_ground(road[:, :2], road[:, 2])
    assert np.abs(h).max() < 0.16  # the 3 x 3 block minimum sits up to 1.5 m downhill
    post = height_above_ground(np.r_[road[:, :2], [[3.0, 0.0]]], np.r_[road[:, 2], 0.15 + 1.0])
    assert abs(post[-1] - 1.0) < 0.16


def test_rasterise_puts_the_moving_points_velocity_in_their_cells():
    """Per-point decisions -> grids: a moving point's cell holds its velocity, others stay 0."""
    xyz = np.array([[1.05, 2.05, 0.0], [1.05, 2.05, 0.5], [-3.0, -3.0, 0.0]], np.float32)
    v = np.array([[2.0, 0.0], [4.0, 0.0], [9.0, 9.0]], np.float32)
    vel, p = rasterise(GRID, xyz, v, np.array([True, True, False]))
    assert p.sum() == 1 and vel[0].max() == 3.0 and vel[1].max() == 0.0


def test_checked_methods_confirm_tracks_at_the_second_detection():
    """The rigid and hybrid methods publish a track from its second detection, amdnet its third."""
    base = TrackerConfig()
    assert published_tracker(Method.AMDNET, base) is base
    assert published_tracker(Method.HYBRID, base).min_hits == 2
    assert published_tracker(Method.RIGID, base).min_hits == 2


def test_config_rejects_nonsense():
    """A ratio outside (0, 1] is a clear error."""
    import pytest

    from workbench.errors import ConfigError

    with pytest.raises(ConfigError, match="accept_ratio"):
        RigidConfig(accept_ratio=1.5)


def _walker(rng, x: float, y: float, n: int = 250) -> np.ndarray:
    """(n, 3) points of a person-sized box (0.5 x 0.5 x 1.7 m) centred at (x, y)."""
    return _box_shell(rng, n, (x, y), (0.5, 0.5, 1.7)).astype(np.float32)


def _walker_scene(rng, shift: float, y: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(prev, curr, is_walker of curr): the static scene, a walker at (0, y) then at (shift, y)."""
    prev, _ = scene(rng, 0.0, car=False)
    curr, _ = scene(rng, 0.0, car=False)
    prev = np.concatenate([prev, _walker(rng, 0.0, y)])
    walker = _walker(rng, shift, y)
    return prev, np.concatenate([curr, walker]), np.r_[np.zeros(len(curr), bool),
                                                     np.ones(len(walker), bool)]


def test_a_walker_along_a_long_wall_is_fitted_on_its_own():
    """A walker 0.5 m from a 60 m wall, at 3 m/s along it: the clustering's dilation joins the
    two into one cluster too long to fit; split again without the dilation, the walker moves."""
    rng = np.random.default_rng(3)
    prev, curr, walker = _walker_scene(rng, 0.3, -11.25)  # the wall's face is at y = -12
    res = rigid_motion(curr, prev, np.eye(4), DT, GRID)
    body = walker & (curr[:, 2] > -1.8 + 0.3)
    assert res.point_dynamic[body].mean() > 0.8
    assert not res.point_dynamic[~walker].any()
    moving = body & res.point_dynamic
    np.testing.assert_allclose(res.point_velocity[moving].mean(axis=0), [3.0, 0.0], atol=0.5)


def test_a_slow_walker_is_fitted_and_a_low_slow_thing_is_not():
    """A walker at 1.2 m/s moves 12 cm a sweep, less than `still_m`: all its points lie near the
    last sweep's. Standing `slow_min_height_m` tall it is fitted anyway (and moves); a thing of
    the same motion below that height (a bump of rough ground seen anew) is left static."""
    rng = np.random.default_rng(4)
    prev, curr, walker = _walker_scene(rng, 0.12, 3.0)
    body = walker & (curr[:, 2] > -1.8 + 0.3)
    res = rigid_motion(curr, prev, np.eye(4), DT, GRID)
    assert res.point_dynamic[body].mean() > 0.8
    assert not res.point_dynamic[~walker].any()
    np.testing.assert_allclose(res.point_velocity[body & res.point_dynamic].mean(axis=0),
                               [1.2, 0.0], atol=0.4)
    low = rigid_motion(curr, prev, np.eye(4), DT, GRID, RigidConfig(slow_min_height_m=2.0))
    assert not low.point_dynamic.any()
