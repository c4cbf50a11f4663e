"""Colour sampling: bilinear against OpenCV, gamma, eq. 10 shift and reprojection, backend parity."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lvlgpu.errors import InputError
from lvlgpu.rangefinder.colour import (apply_gamma, bilinear_sample, colour_by_reprojection,
                                       colour_by_shift, project)
from lvlgpu.rangefinder.triangulate import triangulate

CAM = dict(f_px=909.0909, cx=323.5, cy=242.5, position_m=(2.5, 1.8, 1.2))


@pytest.fixture(scope="module")
def images():
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (3, 20, 30, 3)).astype(np.uint8)


def test_bilinear_equals_opencv_remap_and_clamps(images):
    rng = np.random.default_rng(1)
    n = 400
    idx = rng.integers(0, 3, n)
    x = rng.uniform(-3, 33, n).astype(np.float32)
    y = rng.uniform(-3, 23, n).astype(np.float32)
    got = bilinear_sample(images, idx, x, y)
    ref = np.zeros_like(got)
    for i in range(3):
        m = idx == i
        ref[m] = cv2.remap(images[i].astype(np.float32), np.clip(x[m], 0, 29)[None],
                           np.clip(y[m], 0, 19)[None], cv2.INTER_LINEAR)[0]
    np.testing.assert_allclose(got, ref, atol=1e-3)


def test_integer_positions_give_pixels(images):
    got = bilinear_sample(images, np.array([1, 2]), np.array([4.0, 29.0]), np.array([7.0, 0.0]))
    np.testing.assert_array_equal(got, np.stack([images[1, 7, 4], images[2, 0, 29]]).astype(np.float32))


def test_gamma():
    c = np.array([[0.0, 64.0, 255.0]], np.float32)
    np.testing.assert_array_equal(apply_gamma(c), [[0, 64, 255]])
    assert apply_gamma(c, gamma=2.0)[0, 1] == round(255 * (64 / 255) ** 0.5)  # 128
    with pytest.raises(InputError, match="--gamma"):
        apply_gamma(c, gamma=0)


def test_colour_by_shift_reads_shifted_pixel(images):
    u = np.array([3.0, 10.0])
    v = np.array([5.0, 19.0])
    out = colour_by_shift(images[1:], np.array([0, 1]), u, v, dx=np.array([2.0, 30.0]))
    np.testing.assert_array_equal(out, np.stack([images[1, 5, 5], images[2, 19, 29]]))


def test_project_inverts_triangulate():
    rng = np.random.default_rng(2)
    u = rng.uniform(330, 640, (3, 40))
    phi = rng.uniform(0, 6.2, 3)
    pts = triangulate(u, angles_rad=phi, baseline_m=0.2, cx=CAM["cx"], cy=CAM["cy"], f_px=CAM["f_px"],
                      position_m=CAM["position_m"]).reshape(-1, 3)
    idx = np.repeat(np.arange(3), 40)
    up, vp = project(pts, angles_rad=phi, index=idx, **CAM)
    np.testing.assert_allclose(up, u.reshape(-1), atol=1e-6)
    np.testing.assert_allclose(vp, np.tile(np.arange(40), 3), atol=1e-6)


def test_reprojection_at_centre_matches_shift():
    # a point on the optical axis of frame k lands at cx + f tan(alpha) in frame k + 1
    alpha = np.deg2rad(2.0)
    depth = 3.0
    p = np.array([[2.5 - depth, 1.8, 1.2]])  # phi = 0, straight ahead at the image centre
    up, vp = project(p, angles_rad=np.array([alpha]), index=np.array([0]), **CAM)
    assert up[0] == pytest.approx(CAM["cx"] + CAM["f_px"] * np.tan(alpha), abs=1e-6)
    assert vp[0] == pytest.approx(CAM["cy"], abs=1e-9)


@pytest.mark.parametrize("name", ["torch", "jax"])
def test_backend_parity(images, name):
    from lvlgpu.backend import available_backends, get_backend

    if name not in available_backends():
        pytest.skip(f"{name} not installed")
    be = get_backend(name)
    rng = np.random.default_rng(3)
    idx = rng.integers(0, 3, 50).astype(np.int32)
    x = rng.uniform(0, 29, 50).astype(np.float32)
    y = rng.uniform(0, 19, 50).astype(np.float32)
    ref = bilinear_sample(images, idx, x, y)
    got = be.to_numpy(bilinear_sample(be.asarray(images), be.asarray(idx), be.asarray(x), be.asarray(y)))
    np.testing.assert_allclose(got, ref, atol=1e-3)
    pts = rng.uniform(-1, 1, (50, 3)).astype(np.float32) + np.float32([0.0, 1.8, 1.2])
    ang = np.zeros(3, np.float32)
    big = np.zeros((3, 486, 648, 3), np.uint8) + rng.integers(0, 255, (1, 486, 648, 3)).astype(np.uint8)
    ref_c = colour_by_reprojection(big, idx, pts, next_angles_rad=ang, **{**CAM, "position_m": CAM["position_m"]})
    got_c = be.to_numpy(colour_by_reprojection(be.asarray(big), be.asarray(idx), be.asarray(pts),
                                               next_angles_rad=be.asarray(ang), **CAM))
    assert np.abs(got_c.astype(int) - ref_c).max() <= 1
