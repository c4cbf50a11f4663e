"""Triangulation (eq. 1-9): hand-checked numbers, ground truth, exact vs paper, backend parity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lvlgpu.errors import InputError
from lvlgpu.rangefinder.triangulate import depth_from_u, triangulate

CAM = dict(f_px=909.0909, cx=323.5, cy=242.5, baseline_m=0.2, position_m=(2.5, 1.8, 1.2))


def test_hand_checked_point():
    # phi = 0: d = (-1, 0, 0), r = (0, 1, 0); ppx = 76.5, D = 0.2 * 909.0909 / 76.5 = 2.37671
    u = np.array([[400.0]])
    v = np.array([0.0])
    p = triangulate(u, angles_rad=np.array([0.0]), v=v, geometry="exact", **CAM)[0, 0]
    depth = 0.2 * 909.0909 / 76.5
    assert p == pytest.approx([2.5 - depth, 1.8 + 0.2, 1.2 + depth * 242.5 / 909.0909], abs=1e-9)
    q = triangulate(u, angles_rad=np.array([0.0]), v=v, geometry="paper", **CAM)[0, 0]
    assert q == pytest.approx([2.5 - depth, 1.8, 1.2 + depth * 242.5 / 909.0909], abs=1e-9)
    # phi = 90 deg: d = (0, -1, 0), r = (-1, 0, 0)
    p90 = triangulate(u, angles_rad=np.array([math.pi / 2]), v=v, **CAM)[0, 0]
    assert p90 == pytest.approx([2.5 - 0.2, 1.8 - depth, 1.2 + depth * 242.5 / 909.0909], abs=1e-9)


def test_nan_and_behind_the_sheet():
    u = np.array([[np.nan, 323.5, 300.0, 330.0]])
    p = triangulate(u, angles_rad=np.array([0.3]), **CAM)
    assert np.isnan(p[0, :3]).all() and np.isfinite(p[0, 3]).all()
    assert np.isnan(depth_from_u(u, f_px=900.0, cx=323.5, baseline_m=0.2)[0, :3]).all()


def test_point_lies_on_the_laser_sheet_and_projects_back():
    rng = np.random.default_rng(0)
    u = rng.uniform(330, 640, (5, 30))
    phi = rng.uniform(0, 2 * math.pi, 5)
    p = triangulate(u, angles_rad=phi, **CAM)
    q = p - np.asarray(CAM["position_m"])
    r = np.stack([-np.sin(phi), np.cos(phi), np.zeros(5)], axis=1)
    d = np.stack([-np.cos(phi), -np.sin(phi), np.zeros(5)], axis=1)
    lateral = np.einsum("bhk,bk->bh", q, r)
    np.testing.assert_allclose(lateral, 0.2, atol=1e-9)  # on the sheet, h to the right
    depth = np.einsum("bhk,bk->bh", q, d)
    np.testing.assert_allclose(CAM["cx"] + CAM["f_px"] * lateral / depth, u, atol=1e-6)


def test_bad_arguments():
    with pytest.raises(InputError, match="geometry"):
        triangulate(np.zeros((1, 2)), angles_rad=np.zeros(1), geometry="fast", **CAM)
    with pytest.raises(InputError, match="angles_rad"):
        triangulate(np.zeros((2, 2)), angles_rad=np.zeros(3), **CAM)
    with pytest.raises(InputError, match="u"):
        triangulate(np.zeros(4), angles_rad=np.zeros(1), **CAM)


def test_ground_truth_exact_beats_paper(default_scan):
    t = default_scan.truth
    u = t["laser_u"]
    kw = dict(angles_rad=t["angles_rad"], f_px=float(t["f_px"]), cx=float(t["cx"]), cy=float(t["cy"]),
              baseline_m=float(t["baseline_m"]), position_m=t["position_m"])
    exact = triangulate(u, geometry="exact", **kw)
    paper = triangulate(u, geometry="paper", **kw)
    ok = np.isfinite(u)
    e_exact = np.linalg.norm(exact - t["points"], axis=-1)[ok]
    e_paper = np.linalg.norm(paper - t["points"], axis=-1)[ok]
    assert np.median(e_exact) < 1e-6  # the simulator's own geometry, noise-free input
    assert np.median(e_paper) == pytest.approx(0.2, abs=1e-6)  # eq. 5 drops h r: off by h


@pytest.mark.parametrize("name", ["torch", "jax"])
def test_backend_parity(name):
    from lvlgpu.backend import available_backends, get_backend

    if name not in available_backends():
        pytest.skip(f"{name} not installed")
    be = get_backend(name)
    rng = np.random.default_rng(1)
    u = rng.uniform(300, 640, (4, 50)).astype(np.float32)
    u[0, :5] = np.nan
    phi = rng.uniform(0, 6, 4).astype(np.float32)
    ref = triangulate(u, angles_rad=phi, **CAM)
    got = be.to_numpy(triangulate(be.asarray(u), angles_rad=be.asarray(phi), **CAM))
    np.testing.assert_allclose(got, ref, rtol=2e-6, atol=2e-6, equal_nan=True)
    jitted = be.jit(lambda x, a: triangulate(x, angles_rad=a, **CAM))
    np.testing.assert_allclose(be.to_numpy(jitted(be.asarray(u), be.asarray(phi))), ref, rtol=2e-6,
                               atol=2e-6, equal_nan=True)
