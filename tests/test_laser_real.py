"""Issue 22: the stripe on real frames (shared/data/real/ciclop, CC BY-SA 4.0, Jesus89/3DScanScience).

A Ciclop's red line laser on a bust (960x1280, the core saturated in most rows) and on its
chessboard (the stripe dims on the black squares), each with its laser-off twin: the twin
difference is the oracle for where the stripe is, how far its glow reaches, and where it is
missing. The detector never sees the twins.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from lvlgpu.rangefinder.chunk import stripe_gap_rows
from lvlgpu.rangefinder.clear import stripe_clearance
from lvlgpu.rangefinder.laser import detect_laser

CICLOP = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "ciclop"
if not CICLOP.is_dir():  # the worktrees' shared data; the main checkout's tests/data otherwise
    CICLOP = Path("/work/wt/shared/data/real/ciclop")
pytestmark = pytest.mark.skipif(not CICLOP.is_dir(), reason="real Ciclop frames not present")


def _rgb(name: str) -> np.ndarray:
    return cv2.imread(str(CICLOP / name), cv2.IMREAD_COLOR)[..., ::-1].copy()


def _twin_centres(laser: np.ndarray, dark: np.ndarray, *, min_dn: float = 30.0):
    """Per row: the centroid of the red twin difference's above-half-maximum run around its peak
    (NaN where the difference peaks below ``min_dn``), and the peak."""
    d = np.clip(laser[..., 0].astype(np.float64) - dark[..., 0], 0, None)
    peak_col = d.argmax(axis=1)
    peak = d.max(axis=1)
    out = np.full(len(d), np.nan)
    for r in np.flatnonzero(peak >= min_dn):
        lo, hi = max(0, peak_col[r] - 15), min(d.shape[1], peak_col[r] + 16)
        w = np.clip(d[r, lo:hi] - 0.5 * peak[r], 0, None)
        out[r] = lo + (w * np.arange(hi - lo)).sum() / w.sum()
    return out, peak


def test_saturated_real_stripe_found_where_the_twin_shows_it():
    """The bust: most rows saturated; the stripe found in >= 97 % of the rows where the twin
    difference shows it, within 0.3 px of the difference's centre (median), and nowhere else."""
    laser, dark = _rgb("laser.png"), _rgb("laser_background.png")
    line = detect_laser(laser[None], color="red")
    u = np.asarray(line.u)[0]
    truth, peak = _twin_centres(laser, dark)
    shown = np.isfinite(truth)
    found = np.isfinite(u)
    assert np.asarray(line.saturated)[0][found].mean() >= 0.3  # the real white/clipped cores
    assert (found & shown).sum() >= 0.97 * shown.sum()
    err = np.abs(u - truth)[found & shown]
    assert np.median(err) <= 0.3 and np.percentile(err, 90) <= 1.0
    assert (found & (peak < 15)).sum() == 0  # no row without a stripe gets one


def test_clearance_is_where_the_real_glow_ends():
    """The clearance measured from the laser frame alone: beyond it the frame matches its laser-off
    twin (median |dRGB| <= 6, worst channel), at a third of it the glow is still plain (> 10 DN)."""
    laser, dark = _rgb("laser.png"), _rgb("laser_background.png")
    u = np.asarray(detect_laser(laser[None], color="red").u)
    c = stripe_clearance(laser[None], u)
    assert 10 <= c <= 70  # the real bloom of a saturated core reaches far
    rows = np.flatnonzero(np.isfinite(u[0]))
    centre = np.round(u[0, rows]).astype(int)

    def twin_diff(dist):
        cols = centre + int(round(dist))
        ok = (cols >= 0) & (cols < laser.shape[1])
        diff = np.abs(laser[rows[ok], cols[ok]].astype(int) - dark[rows[ok], cols[ok]])
        return np.median(diff, axis=0).max()  # the worst channel (the red glow)

    assert max(twin_diff(c), twin_diff(-c)) <= 6
    assert min(twin_diff(c / 3), twin_diff(-c / 3)) > 10


def test_stripe_on_black_squares_is_counted_not_guessed():
    """The chessboard: where the stripe dims on the black squares a row gets a point only where the
    twin difference shows the stripe, at its place; the rows lost are counted."""
    laser, dark = _rgb("pattern/laser-0-255-255-8.png"), _rgb("pattern/laser-background-0-255-255-8.png")
    half = slice(0, laser.shape[1] // 2)  # one of the Ciclop's two lasers (as the source notebook)
    laser, dark = laser[:, half].copy(), dark[:, half].copy()
    u = np.asarray(detect_laser(laser[None], color="red").u)[0]
    truth, peak = _twin_centres(laser, dark)
    found = np.isfinite(u)
    assert (found & (peak < 15)).sum() == 0
    both = found & np.isfinite(truth)
    assert both.sum() >= 0.9 * np.isfinite(truth).sum()
    assert np.percentile(np.abs(u - truth)[both], 95) <= 1.5
    gaps = stripe_gap_rows(u[None])
    lost = (~found & np.isfinite(truth)).sum()
    assert gaps >= lost * 0.5 and gaps > 0  # counted in the summary as stripe_gap_rows


def test_white_core_as_measured_on_the_real_webcam():
    """Issue 22's real stripe: in the core all three channels clip (blue 255, green 253, red 188), so
    green's excess over red and blue is negative where the laser is strongest; with bloom around it
    and texture under it. The centre is still found in every row, unbiased to 0.05 px."""
    rng = np.random.default_rng(5)
    h, w = 64, 240
    cols = np.arange(w, dtype=np.float64)
    centres = 100.0 + 0.37 * np.arange(h)  # a slanted stripe: every sub-pixel phase
    frame = np.zeros((h, w, 3))
    texture = 90 + 40 * np.sin(cols / 7.0)[None, :] + 20 * np.cos(np.arange(h) / 5.0)[:, None]
    for r, u0 in enumerate(centres):
        light = 320 * np.exp(-0.5 * ((cols - u0) / 1.1) ** 2)      # the core
        light += 40 * np.exp(-0.5 * ((cols - u0) / 5.0) ** 2)      # the bloom
        frame[r, :, 0] = texture[r] * 0.5 + 0.3 * light
        frame[r, :, 1] = texture[r] + light
        frame[r, :, 2] = texture[r] * 0.9 + 1.0 * light
    frame += rng.normal(0, 1.5, frame.shape)
    frame = np.minimum(frame, np.array([255.0, 253.0, 255.0]))     # green's plateau at 253
    frame = np.clip(frame, 0, 255).round().astype(np.uint8)
    core = frame[np.arange(h), np.round(centres).astype(int)]
    assert (core[:, 1].astype(int) < core[:, 2]).all() and (core[:, 0] < 200).all()  # green not the top
    line = detect_laser(frame[None], color="green")
    u = np.asarray(line.u)[0]
    assert np.isfinite(u).all() and np.asarray(line.saturated)[0].all()
    err = u - centres
    assert np.sqrt(np.mean(err ** 2)) <= 0.2 and abs(np.mean(err)) <= 0.05  # README: saturated rows <= 0.2 px RMS
