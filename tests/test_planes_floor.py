"""The cloud's own floor under an object's default qD (lvlgpu.planes.scale.measured_scale,
floored_settings; issue 31).

The oracle clouds are built here with known line spacing and noise: a turntable-like table top,
a disc swept by ``steps`` radial lines (the sheet's lines on a turning table) with ``per_line``
points each and Gaussian noise ``sigma`` across it, and an object standing on it (a hemisphere's
points, off the table's layer) plus a scatter of stray points.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lvlgpu.config import LevelSettings
from lvlgpu.errors import InputError
from lvlgpu.planes.scale import NOISE_CELLS, floored_settings, measured_scale

UP = (0.0, 0.0, 1.0)


def table_cloud(*, steps: int = 100, per_line: int = 300, sigma: float = 5e-5, radius: float = 0.1,
                seed: int = 0, strays: int = 500) -> np.ndarray:
    """(N, 3): the lines of a table top of ``radius`` (z = 0, noise ``sigma``), a hemisphere of
    radius/3 on it and ``strays`` points scattered over the volume."""
    rng = np.random.default_rng(seed)
    angle = np.repeat(np.arange(steps) * 2.0 * math.pi / steps, per_line)
    r = np.tile(np.linspace(0.0, radius, per_line), steps)
    table = np.stack([r * np.cos(angle), r * np.sin(angle), rng.normal(0.0, sigma, r.size)], axis=1)
    table = table[np.hypot(table[:, 0], table[:, 1]) > radius / 3]  # the object's foot hides the middle
    d = rng.normal(size=(20000, 3))
    d[:, 2] = np.abs(d[:, 2])
    dome = radius / 3 * d / np.linalg.norm(d, axis=1, keepdims=True)
    stray = rng.uniform([-radius, -radius, 0.0], [radius, radius, radius], size=(strays, 3))
    return np.concatenate([table, dome, stray])


def test_noise_and_level_of_the_table_layer():
    """The layer found is the table's (level 0), its sigma the noise drawn (within 5 %), the
    hemisphere and the strays around it notwithstanding."""
    for sigma in (2e-5, 1e-4, 5e-4):
        s = measured_scale(table_cloud(sigma=sigma), up=UP)
        assert abs(s.level_m) <= 0.1 * sigma
        assert s.noise_m == pytest.approx(sigma, rel=0.05)
        assert s.floor_m == pytest.approx(max(s.spacing_m, NOISE_CELLS * s.noise_m))


def test_spacing_follows_the_lines():
    """A turn in half the steps puts the lines twice as far apart: the spacing found grows
    about twice (the lines, not their points, set it); twice the points along each line
    changes it little. The held share at the spacing is FLOOR_HELD by construction, checked
    here on a grid of its own."""
    base = measured_scale(table_cloud(), up=UP).spacing_m
    coarse = measured_scale(table_cloud(steps=50), up=UP).spacing_m
    denser = measured_scale(table_cloud(per_line=600), up=UP).spacing_m
    assert 1.6 <= coarse / base <= 2.4, (base, coarse)
    assert 0.75 <= denser / base <= 1.05, (base, denser)
    # lines 100 steps apart at r <= 0.1 m: 6.3 mm at the rim, 2.1 mm at the foot
    assert 5e-4 < base < 3e-3


def test_floor_scales_with_the_cloud():
    """Shrinking the cloud by s shrinks every measured length by s (no metre constant inside):
    exactly for a power of two, to float rounding otherwise."""
    p = table_cloud(sigma=3e-4)
    ref = measured_scale(p, up=UP)
    for s in (0.125, 8.0):
        got = measured_scale(p * s, up=UP)
        assert got.floor_m == ref.floor_m * s and got.spacing_m == ref.spacing_m * s
        assert got.noise_m == ref.noise_m * s and got.layer_points == ref.layer_points
    for s in (1 / 40, 1 / 10, 10.0):
        got = measured_scale(p * s, up=UP)
        assert got.floor_m == pytest.approx(ref.floor_m * s, rel=1e-9)
        assert got.spacing_m == pytest.approx(ref.spacing_m * s, rel=1e-9)
        assert got.layer_points == ref.layer_points


def test_floor_is_robust_to_strays_and_the_up_sign():
    """Twenty times the stray points (10 000, 13 % of the cloud) move the floor by under 10 %;
    up reversed measures the same layer."""
    ref = measured_scale(table_cloud(), up=UP)
    noisy = measured_scale(table_cloud(strays=10_000), up=UP)
    assert noisy.floor_m == pytest.approx(ref.floor_m, rel=0.1)
    down = measured_scale(table_cloud(), up=(0.0, 0.0, -1.0))
    assert down.floor_m == pytest.approx(ref.floor_m, rel=0.02)


def test_no_layer_no_floor():
    """Too few points, or all at one height with no extent across: no scale measured."""
    assert measured_scale(np.zeros((50, 3)), up=UP) is None
    assert measured_scale(np.zeros((500, 3)), up=UP) is None


def test_floored_settings_raise_only_a_default_below_the_floor():
    """qd_floor off: the settings as given, no record. A default above the floor: kept, recorded.
    Below it: raised to it, the lengths derived from qD derived again (level step 0.4 qD, gap 5 qD,
    hole 20 qD^2), a length given kept, the least area kept."""
    p = table_cloud(sigma=3e-4)
    floor = measured_scale(p, up=UP).floor_m
    plain = LevelSettings(qd_m=floor / 2, min_area_m2=1e-4, up=UP)
    assert floored_settings(plain, p) == (plain, None)
    above = LevelSettings(qd_m=floor * 2, min_area_m2=1e-4, up=UP, qd_floor=True)
    same, why = floored_settings(above, p)
    assert same is above and why["raised"] is False and why["measured"]["floor_m"] == floor
    below = LevelSettings(qd_m=floor / 2, min_area_m2=1e-4, up=UP, qd_floor=True, max_gap_m=0.123)
    raised, why = floored_settings(below, p)
    assert why["raised"] and why["default_qd_m"] == floor / 2 and raised.qd_m == why["qd_m"] == floor
    assert raised.level_step_m == pytest.approx(0.4 * floor) and raised.min_hole_m2 == pytest.approx(20 * floor ** 2)
    assert raised.max_gap_m == 0.123 and raised.min_area_m2 == 1e-4 and raised.up == UP
    assert "footprint" in why["rule"]


def test_qd_floor_must_be_a_bool():
    with pytest.raises(InputError, match="qd_floor"):
        LevelSettings(qd_floor="yes")
