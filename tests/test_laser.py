"""Laser-line detection: synthetic stripes with known centres, the real Ciclop frame, the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.errors import InputError
from lvlgpu.rangefinder.laser import detect_laser, laser_score, sample_rows


def _stripe_frames(centres, *, amp=120.0, sigma=1.2, width=96, bg=(60, 70, 50), color="green",
                   noise=0.0, seed=0):
    """(B, H, W, 3) frames with one Gaussian stripe per row at ``centres`` (B, H) (NaN: none)."""
    rng = np.random.default_rng(seed)
    b, h = centres.shape
    cols = np.arange(width, dtype=np.float64)
    prof = np.where(np.isfinite(centres)[..., None],
                    amp * np.exp(-0.5 * ((cols - np.nan_to_num(centres)[..., None]) / sigma) ** 2), 0.0)
    weights = np.array((0.16, 1.0, 0.10) if color == "green" else (1.0, 0.14, 0.10))
    img = np.asarray(bg, np.float64) + prof[..., None] * weights
    img = img + rng.normal(0, noise, img.shape) if noise else img
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def centres():
    rng = np.random.default_rng(3)
    return rng.uniform(20, 75, (3, 40))


def test_subpixel_centre_unsaturated(centres):
    frames = _stripe_frames(centres, noise=1.0)
    line = detect_laser(frames, color="green")
    err = line.u - centres
    assert line.found.all()
    assert np.sqrt(np.mean(err ** 2)) < 0.06
    assert not line.saturated.any()


def test_saturated_plateau_centre(centres):
    frames = _stripe_frames(centres, amp=600.0, sigma=2.0, noise=1.0)
    line = detect_laser(frames, color="green")
    assert line.saturated.all()
    assert np.sqrt(np.nanmean((line.u - centres) ** 2)) < 0.15
    assert line.found.mean() == 1.0


def test_red_laser_and_wrong_colour(centres):
    frames = _stripe_frames(centres, color="red", noise=1.0)
    assert np.sqrt(np.mean((detect_laser(frames, color="red").u - centres) ** 2)) < 0.06
    assert detect_laser(frames, color="green").found.mean() < 0.05


def test_second_weaker_line_is_not_averaged(centres):
    main = _stripe_frames(centres, amp=120.0).astype(np.float64)
    ghost = _stripe_frames(centres - 15.0, amp=45.0, bg=(0, 0, 0)).astype(np.float64)
    frames = np.clip(main + ghost, 0, 255).astype(np.uint8)
    line = detect_laser(frames, color="green")
    ok = centres - 15.0 > 3
    assert np.abs(line.u - centres)[ok].max() < 0.2


def test_wide_green_object_is_rejected():
    frames = np.full((1, 30, 120, 3), (60, 60, 60), np.uint8)
    frames[:, :, 40:80] = (40, 200, 40)  # a laser-coloured poster, 40 px wide
    line = detect_laser(frames, color="green")
    assert not line.found.any()


def test_points_per_frame_samples_rows(centres):
    frames = _stripe_frames(centres)
    rows = sample_rows(40, 8)
    assert len(rows) == 8 and rows[0] == 0 and rows[-1] == 39
    line = detect_laser(frames, color="green", rows=rows)
    assert line.found[:, rows].all()
    assert line.found.sum() == 3 * 8


def test_batched_equals_per_frame(centres):
    frames = _stripe_frames(centres, noise=2.0)
    whole = detect_laser(frames, color="green").u
    one = np.stack([detect_laser(f[None], color="green").u[0] for f in frames])
    np.testing.assert_array_equal(whole, one)


def test_bad_arguments():
    with pytest.raises(InputError, match="frames"):
        detect_laser(np.zeros((2, 10, 10), np.uint8))
    with pytest.raises(InputError, match="laser.color"):
        laser_score(np.zeros((1, 10, 10, 3), np.uint8), color="blue")
    with pytest.raises(InputError, match="uint8"):
        detect_laser(np.zeros((1, 10, 10, 3), np.float32))


def test_real_ciclop_frame_matches_background_difference(real_data):
    from lvlgpu.io.images import read_image_rgb

    laser = read_image_rgb(real_data / "ciclop" / "laser.png")
    back = read_image_rgb(real_data / "ciclop" / "laser_background.png")
    diff = np.clip(laser[..., 0].astype(np.float32) - back[..., 0], 0, None)
    peak_col = diff.argmax(axis=1)
    peak = diff.max(axis=1)
    strong = peak >= 60
    cols = np.arange(diff.shape[1])
    # reference: centre of mass of the difference above half its maximum, contiguous around the peak
    half = peak / 2
    above = diff >= half[:, None]
    ar = np.arange(len(diff))
    left = np.maximum.accumulate(np.where(~above, cols, -1), axis=1)[ar, peak_col]
    right = np.minimum.accumulate(np.where(~above, cols, diff.shape[1])[:, ::-1], axis=1)[:, ::-1][ar, peak_col]
    wts = np.where((cols > left[:, None]) & (cols < right[:, None]), diff - half[:, None], 0)
    ref = (wts * cols).sum(axis=1) / np.maximum(wts.sum(axis=1), 1e-9)
    line = detect_laser(laser, color="red")
    agree = np.abs(line.u[0] - ref) <= 1.0
    assert strong.sum() > 900
    assert agree[strong].mean() >= 0.95


@pytest.fixture(scope="module")
def sim_line(default_scan):
    from lvlgpu.io.scanset import ScanSet

    scan = ScanSet(default_scan.root)
    frames = list(range(0, len(scan), 3))
    lines = [detect_laser(np.stack([scan.read_frame(k) for k in frames[i:i + 15]]), color="green")
             for i in range(0, len(frames), 15)]
    u = np.concatenate([ln.u for ln in lines])
    return frames, u, default_scan.truth


def test_simulator_centre_accuracy_and_recall(sim_line):
    frames, u, truth = sim_line
    tu = truth["laser_u"][frames]
    sat = truth["saturated"][frames]
    visible = truth["visible"][frames]
    err = u - tu
    good = np.abs(err) <= 2
    assert np.sqrt(np.mean(err[good & ~sat] ** 2)) <= 0.1
    assert np.sqrt(np.mean(err[good & sat] ** 2)) <= 0.2
    assert good[visible].mean() >= 0.95
    found = np.isfinite(u)
    assert (found & ~good).sum() / found.sum() <= 0.005


# -- backends: the same detection on torch and jax, the opening against its references ----------

LASER_TOL_PX = 1e-3  # laser centre, every backend vs numpy (float32 row analysis on each)


def _backends():
    from lvlgpu.backend import available_backends

    return [b for b in available_backends() if b != "numpy"]


def test_window_extreme_against_opencv_and_references():
    import cv2

    from lvlgpu.rangefinder.laser import window_extreme

    rng = np.random.default_rng(5)
    x = rng.integers(0, 256, (7, 53), dtype=np.uint8)
    for n in (1, 3, 5, 9, 33, 61):
        kernel = np.ones((1, n), np.uint8)
        np.testing.assert_array_equal(window_extreme(x, n, op="min"),
                                      cv2.erode(x, kernel, borderType=cv2.BORDER_REPLICATE))
        np.testing.assert_array_equal(window_extreme(x, n, op="max"),
                                      cv2.dilate(x, kernel, borderType=cv2.BORDER_REPLICATE))
    # hand-checked: a window of 3 at the ends only sees the pixels inside
    np.testing.assert_array_equal(window_extreme(np.array([[5, 1, 7, 3]], np.uint8), 3, op="max"),
                                  [[5, 7, 7, 7]])
    with pytest.raises(InputError, match="n"):
        window_extreme(x, 4, op="min")
    names = _backends()
    if "torch" in names:  # kornia's geodesic top-hat is the torch reference
        import kornia
        import torch

        from lvlgpu.rangefinder.laser import _tophat_torch

        t = torch.as_tensor(np.stack([x, x[::-1]]))
        got = _tophat_torch(t, 8)
        ref = kornia.morphology.top_hat(t.float()[:, None], torch.ones(1, 17), border_type="geodesic")
        np.testing.assert_array_equal(got[0].numpy(), ref[0, 0].numpy())
        np.testing.assert_array_equal(got[1].numpy(), ref[1, 0].numpy())
    if "jax" in names:  # lax.reduce_window is the jax reference
        import jax.numpy as jnp
        from jax import lax

        from lvlgpu.rangefinder.laser import _tophat_jax

        j = jnp.asarray(np.stack([x, x[::-1]]))
        win, pad = (1, 1, 17), ((0, 0), (0, 0), (8, 8))
        ero = lax.reduce_window(j, jnp.uint8(255), lax.min, win, (1, 1, 1), pad)
        ref = j - lax.reduce_window(ero, jnp.uint8(0), lax.max, win, (1, 1, 1), pad)
        got = _tophat_jax(j, 8)
        np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(ref[0]))
        np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(ref[1]))


@pytest.fixture(scope="module")
def small_frames(small_scan):
    scan = small_scan.scanset()
    return np.stack([scan.read_frame(k) for k in range(0, 24, 2)])


@pytest.mark.parametrize("name", ["torch", "jax"])
def test_backend_parity_laser(name, small_frames, centres):
    from lvlgpu.backend import get_backend

    if name not in _backends():
        pytest.skip(f"{name} not installed")
    be = get_backend(name)
    stripes = _stripe_frames(centres, amp=600.0, sigma=2.0, noise=1.0)  # saturated plateaus too
    for frames, rows in ((small_frames, None), (small_frames, sample_rows(162, 30)), (stripes, None)):
        ref = detect_laser(frames, color="green", rows=rows)
        got = detect_laser(be.asarray(frames), color="green", rows=rows).to_numpy(be.to_numpy)
        n_rows = frames.shape[0] * (frames.shape[1] if rows is None else len(rows))
        assert ref.found.sum() > 0.3 * n_rows  # the laser is there to compare
        np.testing.assert_array_equal(got.found, ref.found)
        np.testing.assert_allclose(got.u[ref.found], ref.u[ref.found], atol=LASER_TOL_PX, rtol=0)
        np.testing.assert_array_equal(got.saturated, ref.saturated)
        np.testing.assert_array_equal(got.width, ref.width)
    score_ref, lum_ref = laser_score(small_frames[:2], color="green")
    score, lum = laser_score(be.asarray(small_frames[:2]), color="green")
    np.testing.assert_array_equal(be.to_numpy(score), score_ref)
    np.testing.assert_array_equal(be.to_numpy(lum), lum_ref)


def test_jax_compiles_once_per_shape(small_frames):
    if "jax" not in _backends():
        pytest.skip("jax not installed")
    import jax.numpy as jnp

    from lvlgpu.rangefinder.laser import _jax_detect

    frames = jnp.asarray(small_frames[:4])
    detect_laser(frames, color="green")
    fn = _jax_detect.cache_info()
    compiled = _jax_detect(tuple(sorted(dict(
        color="green", min_strength=25.0, max_width=8, other_weight=1.0, min_width=1, max_step=0.35,
        rows=None, subpixel="auto").items())))
    before = compiled._cache_size()
    for k in range(3):  # new frames of the same shape: no new program
        detect_laser(jnp.asarray(small_frames[4 + 2 * k:8 + 2 * k]), color="green")
    assert compiled._cache_size() == before
    assert _jax_detect.cache_info().currsize == fn.currsize


def test_narrow_first_row_analysis_equals_the_whole_window(monkeypatch):
    """numpy analyses rows within +-12 px first and redoes the rows whose run reaches that edge:
    the result equals the whole-window analysis (the generic path of every other backend)."""
    from lvlgpu.rangefinder import laser as L

    rng = np.random.default_rng(3)
    h, w = 200, 400
    frames = rng.integers(0, 40, (2, h, w, 3)).astype(np.uint8)
    cols = rng.uniform(40, 360, (2, h))
    widths = rng.choice([1.5, 9.0, 10.0], (2, h))  # FWHM 3.5 or 21-24 px: past the +-12 px window
    x = np.arange(w)
    for b in range(2):
        prof = 200 * np.exp(-0.5 * ((x[None, :] - cols[b][:, None]) / widths[b][:, None]) ** 2)
        frames[b, :, :, 1] = np.clip(frames[b, :, :, 1] + prof, 0, 255).astype(np.uint8)
    got = L.detect_laser(frames, max_width=30)
    monkeypatch.setattr(L, "NARROW_HALF_WIDTH", 10_000)  # never narrower than the whole window
    ref = L.detect_laser(frames, max_width=30)
    assert np.isfinite(ref.u).sum() > 100 and (ref.width > 20).sum() > 50  # redone rows, kept
    np.testing.assert_array_equal(np.isfinite(got.u), np.isfinite(ref.u))
    np.testing.assert_allclose(got.u, ref.u, atol=1e-4)
    np.testing.assert_array_equal(got.width, ref.width)
    np.testing.assert_array_equal(got.saturated, ref.saturated)
