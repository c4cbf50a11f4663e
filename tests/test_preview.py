"""preview.png: the cloud on the left, planes over the faded cloud on the right."""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.errors import InputError
from lvlgpu.render.preview import render_preview


def _floor(n=20_000, seed=0):
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(0, 4, n), rng.uniform(0, 3, n), np.zeros(n)])
    return pts, np.tile(np.array([[200, 30, 30]], np.uint8), (n, 1))


def test_panels_show_the_cloud_and_the_plane():
    pts, cols = _floor()
    ring = np.array([[0, 0, 0], [4, 0, 0], [4, 3, 0], [0, 3, 0]], float)
    img = render_preview(pts, cols, [([ring], (20, 40, 230))], size=(320, 240), cutaway=1.0)
    assert img.shape == (240, 2 * 320 + 4, 3) and img.dtype == np.uint8
    left, right = img[:, :320].reshape(-1, 3), img[:, 324:].reshape(-1, 3)
    assert np.all(left == (250, 250, 250), axis=1).mean() < 0.98  # something was drawn
    assert (np.all(left == (200, 30, 30), axis=1)).sum() > 500     # the points, in their colour
    blueish = (right[:, 2] > right[:, 0] + 40).sum()
    assert blueish > 2000                                          # the plane fill on the right


def test_one_panel_and_empty_scene():
    pts, cols = _floor(2_000)
    assert render_preview(pts, cols, panels=1, size=(200, 100)).shape == (100, 200, 3)
    empty = render_preview(None, None, size=(64, 48))
    assert empty.shape == (48, 128, 3) and (empty == 250).all()
    with pytest.raises(InputError, match="panels"):
        render_preview(pts, cols, panels=3)


def test_splat_is_a_z_buffer():
    """Every pixel takes the colour of the nearest point whose square covers it (brute force over
    the points), squares clipped at the border: the docstring's rule, checked on random points."""
    from lvlgpu.render.preview import _splat

    rng = np.random.default_rng(3)
    h, w, radius, n = 23, 31, 1, 400
    uv = rng.uniform(-2, [w + 1, h + 1], (n, 2))
    depth = rng.permutation(n).astype(np.float64)  # distinct depths: one nearest point
    colors = rng.integers(0, 255, (n, 3), dtype=np.uint8)
    img = np.zeros((h, w, 3), np.uint8)
    _splat(img, uv, depth, colors, radius)
    ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    want = np.zeros_like(img)
    for y in range(h):
        for x in range(w):
            cover = (np.abs(ui - x) <= radius) & (np.abs(vi - y) <= radius)
            if cover.any():
                want[y, x] = colors[np.flatnonzero(cover)[np.argmax(depth[cover])]]
    np.testing.assert_array_equal(img, want)
