"""R(h, v): the matrix convention, and the batched search on simulated and synthetic rooms."""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.errors import InputError
from lvlgpu.levels import find_levels, find_rotation, level_points, rotation_matrix, wrap_h
from test_level_image import box_room


def test_rotation_matrix_convention_hand_checked():
    # R_z(90) turns x into y; R_x(90) turns y into z; R(h, v) = R_x(v) R_z(h)
    np.testing.assert_allclose(rotation_matrix(90, 0) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rotation_matrix(0, 90) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(rotation_matrix(90, 90) @ [1, 0, 0], [0, 0, 1], atol=1e-15)
    r = rotation_matrix(23.5, -3.2)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(r) == pytest.approx(1.0)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    np.testing.assert_allclose(rotation_matrix(30, 0), [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(level_points(np.array([[1.0, 0.0, 0.0]]), (30, 0)), [[c, s, 0]], atol=1e-15)


def test_wrap_h_folds_into_half_open_quarter():
    assert [wrap_h(a) for a in (0, 45, -45, 46, 90, -89)] == pytest.approx([0, 45, 45, -44, 0, 1])


def true_levels(truth, rotation_deg):
    """(axis, level) of every true plane in the levelled frame: n . p = d becomes (R n) . q = d."""
    r = rotation_matrix(*rotation_deg)
    out = []
    for plane in truth["planes"]:
        n = r @ np.asarray(plane["normal"], float)
        k = int(np.argmax(np.abs(n)))
        out.append(("xyz"[k], plane["offset_m"] * np.sign(n[k]), abs(n[k]), plane["name"]))
    return out


def test_simulated_rotated_room(rotated_room_cloud):
    points, _, truth = rotated_room_cloud
    res = find_rotation(points)
    expect = truth["rotation_deg"]  # [-yaw, -tilt] = [-23.5, -3.2]
    assert res.h_deg == pytest.approx(expect[0], abs=0.2)
    assert res.v_deg == pytest.approx(expect[1], abs=0.2)
    assert res.step_deg <= 0.1
    levels = {a: find_levels(points, axis=a, rotation_deg=res.rotation_deg) for a in "xyz"}
    for axis, level, alignment, name in true_levels(truth, res.rotation_deg):
        assert alignment > 0.9999, name  # the plane is perpendicular to an axis after levelling
        best = min(levels[axis], key=lambda lv: abs(lv.level_m - level))
        assert abs(best.level_m - level) < 0.01, name
        assert best.rotation_deg == res.rotation_deg


def test_simulated_axis_aligned_room_gives_zero():
    from lvlgpu.sim import sample_room_cloud

    points, _, _ = sample_room_cloud(100_000, noise_m=0.003, seed=2)
    res = find_rotation(points)
    assert (res.h_deg, res.v_deg) == pytest.approx((0.0, 0.0), abs=0.05)
    assert len(res.families) == 1


@pytest.mark.parametrize("yaw,tilt", [(-40.3, -5.7), (44.9, 1.1), (7.0, 0.0)])
def test_synthetic_rooms(yaw, tilt):
    pts, _ = box_room(60_000, yaw=yaw, tilt=tilt, seed=5)
    res = find_rotation(pts)
    assert res.h_deg == pytest.approx(wrap_h(-yaw), abs=0.2)
    assert res.v_deg == pytest.approx(-tilt, abs=0.2)


def test_two_families_of_walls():
    a, _ = box_room(60_000, size=(6, 4, 3), yaw=10.0, seed=1)
    b, _ = box_room(40_000, size=(4, 3, 3), yaw=40.0, seed=2)
    b[:, 0] += 8.0  # a second wing, turned 30 degrees from the first
    res = find_rotation(np.concatenate([a, b]))
    hs = [f.h_deg for f in res.families]
    assert len(hs) == 2
    assert hs[0] == pytest.approx(-10.0, abs=0.2)
    assert hs[1] == pytest.approx(-40.0, abs=0.2)
    assert res.families[0].sharpness >= res.families[1].sharpness


@pytest.mark.parametrize("backend", ["torch", "jax"])
def test_backends_agree(backend):
    pytest.importorskip(backend)
    pts, _ = box_room(20_000, yaw=17.3, tilt=-2.4, seed=9)
    opts = dict(max_points=5_000, coarse_points=5_000, coarse_step_deg=2.0, max_tilt_deg=4.0)
    a = find_rotation(pts, **opts)
    b = find_rotation(pts, backend=backend, **opts)
    assert (b.h_deg, b.v_deg) == pytest.approx((a.h_deg, a.v_deg), abs=0.1)
    assert b.h_deg == pytest.approx(-17.3, abs=0.2) and b.v_deg == pytest.approx(2.4, abs=0.2)


def test_bad_input():
    with pytest.raises(InputError) as err:
        find_rotation(np.zeros((5, 2)))
    assert err.value.key == "points"
    with pytest.raises(InputError) as err:
        find_rotation(np.zeros((100, 3)), max_tilt_deg=50)
    assert err.value.key == "max_tilt_deg"
