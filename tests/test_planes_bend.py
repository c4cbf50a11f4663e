"""An object's curved patches are no planes (LevelSettings.max_bend_deg, elements.bending_deg;
issue 31): oracle clouds of a flat table and a spherical cap of known radius."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lvlgpu.config import LevelSettings
from lvlgpu.planes.extract import extract_planes

QD = 0.001


def _grid(half: float, step: float) -> np.ndarray:
    g = np.arange(-half, half + step / 2, step)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel()], axis=1)


def scene(*, radius_m: float, seed: int = 0) -> np.ndarray:
    """A 10 x 10 cm table (z = 0, 0.05 mm noise) and, 5 cm above it, a cap of a sphere of
    ``radius_m`` 6 cm across (top at z = 5 cm, facing up), both sampled every 0.4 mm."""
    rng = np.random.default_rng(seed)
    xy = _grid(0.05, 0.0004)
    table = np.c_[xy, rng.normal(0.0, 5e-5, len(xy))]
    cap = _grid(0.03, 0.0004)
    cap = cap[np.hypot(cap[:, 0], cap[:, 1]) <= 0.03]
    z = 0.05 - (radius_m - np.sqrt(radius_m ** 2 - (cap ** 2).sum(axis=1))) + rng.normal(0.0, 5e-5, len(cap))
    return np.concatenate([table, np.c_[cap + 0.2, z]])


def _levels(points, max_bend_deg):
    s = LevelSettings(qd_m=QD, min_area_m2=1e-4, up=(0.0, 0.0, 1.0), max_bend_deg=max_bend_deg)
    return sorted(round(p.record["offset_m"] * np.sign(p.record["normal"][2]), 2) for p in
                  extract_planes(points, settings=s).planes)


def test_a_curved_cap_is_no_plane_with_the_bend_test():
    """A cap of a 40 cm sphere 6 cm across bends L / R = 8.6 deg (its sagitta 1.1 mm, its rms
    from a plane 0.33 mm, under qD): without the test it is a plane at 5 cm; at 5 deg it is not,
    and the table stays. A 2 m sphere's cap (1.7 deg) stays a plane at 5 deg."""
    curved = scene(radius_m=0.4)
    assert _levels(curved, None) == [0.0, 0.05]
    assert _levels(curved, 5.0) == [0.0]
    assert _levels(scene(radius_m=2.0), 5.0) == [0.0, 0.05]


def test_bending_is_the_caps_angle():
    """bending_deg of the cap's element against L / R, the angle its normal turns across it."""
    from lvlgpu.planes import extract as ex

    seen = []
    orig = ex.bending_deg

    def spy(e, moments, **kw):
        value = orig(e, moments, **kw)
        seen.append((float(e.centroid_m[2]), value))
        return value

    for radius in (0.4, 1.0):
        seen.clear()
        ex.bending_deg = spy
        try:
            _levels(scene(radius_m=radius), 90.0)
        finally:
            ex.bending_deg = orig
        cap = [v for z, v in seen if z > 0.04]
        table = [v for z, v in seen if abs(z) < 0.01]
        assert cap and table
        assert max(cap) == pytest.approx(math.degrees(0.06 / radius), rel=0.15)
        assert max(table) < 0.5


def test_max_bend_must_be_positive():
    from lvlgpu.errors import InputError

    with pytest.raises(InputError, match="max_bend_deg"):
        LevelSettings(max_bend_deg=0.0)
