"""Simulator presets and kinematics: data-sheet beam tables, held-out seeds, smooth paths."""

from __future__ import annotations

import numpy as np
import pytest

from readers.groundtruth import LABELLED_CLASSES
from workbench.errors import ConfigError
from workbench.sim import preset_config, sensor_preset
from workbench.sim.paths import SpeedPlan, integrate, path_from_corners
from workbench.sim.scene import build_scene


@pytest.mark.parametrize("name, beams, lo, hi", [
    ("hdl64", 64, -24.33, 2.0), ("vlp32c", 32, -25.0, 15.0), ("os128", 128, -22.5, 22.5)])
def test_sensor_presets_follow_the_data_sheets(name, beams, lo, hi):
    """Beam counts and vertical fields of view match the real sensors."""
    s = sensor_preset(name)
    assert s.beams == beams
    assert min(s.beam_elevations_deg) == pytest.approx(lo)
    assert max(s.beam_elevations_deg) == pytest.approx(hi)
    assert s.mount_xyz_m[2] == pytest.approx(1.8) and s.max_range_m >= 100


def test_sensor_override_and_bad_field():
    """Fields can be overridden; an unknown one is a ConfigError."""
    assert sensor_preset("vlp32c", columns=300).columns == 300
    with pytest.raises(ConfigError, match="bad sensor override"):
        sensor_preset("vlp32c", colums=300)


def test_benchmark_seeds_are_held_out_from_training():
    """The same seed number builds different worlds under train and benchmark."""
    small = sensor_preset("vlp32c", columns=90)
    a = build_scene(preset_config("train", seed=3, duration_s=1.0, sensor=small))
    b = build_scene(preset_config("benchmark", seed=3, duration_s=1.0, sensor=small))
    assert not np.allclose(a.ego.x_m[:, :50], b.ego.x_m[:, :50]) or \
        a.movers.classes != b.movers.classes


def test_benchmark_weights_unseen_classes_up():
    """Benchmark traffic gives unlabelled classes a larger share than train traffic."""
    def unseen_share(preset):
        w = dict(preset_config(preset).traffic.class_weights)
        return sum(v for c, v in w.items() if c not in LABELLED_CLASSES) / sum(w.values())
    assert unseen_share("benchmark") > 1.5 * unseen_share("train")


def test_fillet_turns_with_the_given_radius():
    """A right-angle corner becomes a quarter circle of curvature 1/R."""
    p = path_from_corners(np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]]), 8.0)
    assert p.heading_rad[-1] == pytest.approx(np.pi / 2)
    assert np.abs(p.curvature_per_m).max() == pytest.approx(1 / 8.0)
    assert p.length_m == pytest.approx(2 * 42.0 + np.pi / 2 * 8.0, abs=0.01)
    step = np.linalg.norm(np.diff(p.xy_m, axis=0), axis=1)
    assert step.max() < 0.3  # dense and gap-free


def test_agents_respect_acceleration_and_stop_at_the_path_end():
    """Speed changes within the limits, turns are taken slower, and nobody overruns the path."""
    p = path_from_corners(np.array([[0.0, 0.0], [60.0, 0.0], [60.0, 40.0]]), 6.0)
    plan = SpeedPlan((), (), 12.0, 2.0, 4.0, lateral_accel_mps2=2.5)
    tr = integrate([p], [plan], 0.0, 30.0)
    dv = np.diff(tr.speed_mps[0]) / tr.dt_s
    assert dv.max() <= 2.0 + 1e-6 and dv.min() >= -4.0 - 1e-6
    in_turn = np.abs(tr.yaw_rate_rps[0]) > 0.05
    assert tr.speed_mps[0][in_turn].max() <= np.sqrt(2.5 * 6.0) + 0.05
    assert tr.speed_mps[0][-1] == 0.0
    end = p.xy_m[-1]
    assert np.hypot(tr.x_m[0, -1] - end[0], tr.y_m[0, -1] - end[1]) < 1.5
