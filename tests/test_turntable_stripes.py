"""Issue 30, items 2 and 3 at the kernel level: slanted stripes kept (the table top's stripe and
its bend onto the object), and the second colour pass across the turn."""

from __future__ import annotations

import numpy as np

from lvlgpu.rangefinder.camera_model import CameraModel, world_to_pixels
from lvlgpu.rangefinder.clear import colour_across_turn, keyframe_positions
from lvlgpu.rangefinder.laser import detect_laser
from lvlgpu.sim.turntable import turntable_config


def _line_frame(rows: int, width: int, centre, *, sigma=1.2, amp=140.0, bg=(60, 70, 50), sub=5):
    """(rows, width, 3) uint8: a green line whose centre is centre(v) (v in rows, float), its
    light a Gaussian of the distance across the line, integrated over each pixel's height."""
    img = np.zeros((rows, width), np.float64)
    cols = np.arange(width, dtype=np.float64)
    for s in (np.arange(sub) + 0.5) / sub - 0.5:
        v = np.arange(rows) + s
        c = np.array([centre(x) for x in v])
        slope = np.gradient(c, v)
        across = (cols[None, :] - c[:, None]) / np.sqrt(1.0 + slope[:, None] ** 2)
        img += amp * np.exp(-0.5 * (across / sigma) ** 2) / sub
    out = np.asarray(bg, np.float64) + img[..., None] * np.array([0.16, 1.0, 0.10])
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def test_a_slanted_stripe_is_kept_where_a_wide_blob_is_not():
    """Three frames hold an upright stripe (the batch's own width); the fourth the table top's,
    slanted 2.5 px a row: each of its rows' half-maximum run is wider than twice the upright
    stripe's, by its travel across the row, and is kept (issue 30: the rows dropped at the
    object's foot and all over the table). A laser-coloured blob as wide, upright (no travel from
    row to row), is still dropped."""
    def upright(v):
        return 60.0 + 0.3 * np.sin(v / 7.0)

    def slanted(v):
        return 20.0 + 2.5 * v

    frames = np.stack([_line_frame(120, 340, upright)] * 3 + [_line_frame(120, 340, slanted)])
    frames[3, 5:40, 300:309] = (40, 200, 40)  # the blob, 9 px wide, beside the slanted stripe's rows
    line = detect_laser(frames, color="green")
    u, width = np.asarray(line.u), np.asarray(line.width)
    rows = np.arange(45, 118)
    truth = slanted(rows.astype(np.float64))
    assert np.isfinite(u[3, rows]).all()
    assert np.abs(u[3, rows] - truth).max() < 0.3
    assert np.median(width[3, rows]) > 2 * np.median(width[:3]) + 1
    blob_rows = np.arange(5, 40)
    assert not (np.abs(u[3, blob_rows] - 304) < 3).any()
    assert np.isfinite(u[:3]).all()


def _model():
    cfg = turntable_config(steps=80, width=160, height=120)
    return cfg, CameraModel.from_calibration(cfg.calibration)


def test_colour_across_turn_takes_the_nearest_clear_frame():
    """Points under the stripe in every frame near their own: each takes the nearest frame (of
    those kept) where it lies clear of the stripe; the ones no kept frame clears come from the
    frames read again, as few as clear them all; a point no frame clears is left alone."""
    cfg, model = _model()
    k_total, (h, w) = cfg.scan.steps, (cfg.camera.height_px, cfg.camera.width_px)
    phi = -np.radians(cfg.scan.angles_deg())
    pts = np.array([[0.03, 0.0, 0.02], [-0.02, 0.02, 0.01], [0.0, -0.03, 0.03], [0.01, 0.01, 0.0]],
                   np.float32)
    own = np.array([10, 40, 70, 5])
    # the stripe lies on every point's pixel in every frame, but where a point is to be clear
    stripes = np.full((k_total, h), np.nan, np.float32)
    where = {}
    for j in range(k_total):
        x, y = world_to_pixels(pts, np.full(4, phi[j], np.float32), model, (0.0, 0.0, 0.0))
        where[j] = (x, y)
        for i in range(4):
            stripes[j, int(np.clip(np.round(y[i]), 0, h - 1))] = x[i]
    clear_at = {0: 16, 1: 35, 2: 77}        # point 3: never clear
    for i, j in clear_at.items():
        stripes[j, int(np.clip(np.round(where[j][1][i]), 0, h - 1))] = where[j][0][i] + 20.0
    kept_at = np.array([0, 8, 16, 24, 32, 48, 56, 64, 72])   # 35 and 77 are not kept
    images = np.zeros((k_total, h, w, 3), np.uint8)
    images[..., 0] = np.arange(k_total)[:, None, None]         # a frame's red is its index
    reads = []

    def read(j):
        reads.append(j)
        return images[j]

    colors, found, decodes = colour_across_turn(
        pts, own, stripes, phi, images[kept_at], kept_at, read, model=model, position_m=(0.0, 0.0, 0.0),
        clearance=10.0, gamma=1.0, period=k_total, reach=k_total // 4)
    assert found.tolist() == [True, True, True, False]
    assert colors[:3, 0].tolist() == [16, 35, 77]
    assert sorted(reads) == [35, 77] and decodes == 2


def test_keyframes_fit_the_budget():
    pos = keyframe_positions(320, 640 * 480 * 3, budget=48 * 1024 * 1024)
    assert 50 <= len(pos) <= 55 and pos[0] == 0 and pos[-1] == 319
    assert len(keyframe_positions(10, 640 * 480 * 3)) == 10
    assert len(keyframe_positions(320, 1640 * 1232 * 3, budget=48 * 1024 * 1024)) == 8
