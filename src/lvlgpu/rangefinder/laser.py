"""Laser-line detection: a colour model of the laser, then row-by-row peak analysis.

The colour model. A laser stripe is a *narrow* vertical line whose light adds mostly to one
channel (green or red, ``[laser] color``). Per row, a horizontal morphological opening of width
``2 max_width + 1`` estimates the scene under the stripe; the white top-hat (channel minus its
opening) keeps only structures narrower than that. The laser score is

    score = tophat(L) - other_weight * tophat(max(O1, O2))

with L the laser channel and O1, O2 the other two. Laser-coloured objects wider than the stripe
vanish in the top-hat (they are "present also without the narrow stripe profile"); narrow white
or grey details raise L and O alike and are damped by the second term. A saturated core, where
the sensor clips and the other channels bleed up too, keeps at least ``1 - other_weight`` of its
score, so plateaus are still found. The paper fits a Gaussian mixture on colour; a fixed model is
used here because the stripe's shape, not its colour alone, is what separates it from green
objects, and a fixed model needs no per-scan fitting (it is deterministic and chunk-independent).

Row analysis, vectorised over frames and rows: the strongest score in the row (so a weaker
reflected second stripe is never averaged in), the contiguous run above half that peak around it
(rejected when wider than ``max_width``), and a sub-pixel centre: a three-point Gaussian fit on
unsaturated narrow peaks, the centre of mass of the above-half-maximum run on saturated plateaus
and wide peaks.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.errors import InputError

SATURATION_LEVEL = 250


@dataclass(frozen=True)
class LaserLine:
    """The laser's column in every row of a batch of frames.

    Attributes:
        u: (B, H) float32 sub-pixel column of the stripe centre, NaN where no laser was found.
        strength: (B, H) float32 peak score (0-255 scale), 0 where nothing was found.
        width: (B, H) float32 width of the above-half-maximum run in pixels, 0 where none.
        saturated: (B, H) bool, the peak reached the sensor's clipping level.
    """

    u: np.ndarray
    strength: np.ndarray
    width: np.ndarray
    saturated: np.ndarray

    @property
    def found(self) -> np.ndarray:
        """(B, H) bool: a laser point was found in the row."""
        return ~np.isnan(self.u)


def default_max_width(width_px: int) -> int:
    """The widest stripe accepted, in pixels: W / 40, at least 8 (16 px at 648 px)."""
    return max(8, int(round(width_px / 40)))


def sample_rows(height: int, n: int | None) -> np.ndarray:
    """(n,) int64 evenly spaced rows (the paper's points per frame), or all rows when n is None."""
    if n is None or n >= height:
        return np.arange(height)
    if n < 1:
        raise InputError(f"must be >= 1, got {n}", key="--points-per-frame")
    return np.unique(np.round(np.linspace(0, height - 1, n)).astype(np.int64))


def laser_score(frames: np.ndarray, *, color: str = "green", max_width: int | None = None,
                other_weight: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel laser score of a batch of RGB frames.

    Args:
        frames: (B, H, W, 3) uint8 RGB.
        color: "green" or "red", the laser's colour.
        max_width: widest stripe in pixels (default :func:`default_max_width`).
        other_weight: weight of the other channels' top-hat subtracted from the laser channel's.

    Returns:
        score: (B, H, W) float32, 0-255 scale, large on the stripe.
        laser_channel: (B, H, W) uint8, the raw laser channel (for the saturation flag).
    """
    score, lum, _ = _scores(frames, color=color, max_width=max_width, other_weight=other_weight)
    return score, lum


def _scores(frames, *, color, max_width, other_weight):
    """laser_score's (score, laser channel) plus the laser channel's own top-hat (float32)."""
    frames = _check_frames(frames)
    if color not in ("green", "red"):
        raise InputError(f"must be green or red, got {color!r}", key="laser.color")
    b, h, w, _ = frames.shape
    if max_width is None:
        max_width = default_max_width(w)
    if max_width < 1:
        raise InputError(f"must be >= 1, got {max_width}", key="max_width")
    li, oi = (1, (0, 2)) if color == "green" else (0, (1, 2))
    flat = frames.reshape(b * h, w, 3)  # rows of all frames stacked: a horizontal kernel never mixes rows
    chans = cv2.split(np.ascontiguousarray(flat))
    lum = chans[li]
    oth = cv2.max(chans[oi[0]], chans[oi[1]])
    kernel = np.ones((1, 2 * max_width + 1), np.uint8)
    top_l = cv2.morphologyEx(lum, cv2.MORPH_TOPHAT, kernel, borderType=cv2.BORDER_REPLICATE)
    top_o = cv2.morphologyEx(oth, cv2.MORPH_TOPHAT, kernel, borderType=cv2.BORDER_REPLICATE)
    score = cv2.addWeighted(top_l, 1.0, top_o, -float(other_weight), 0.0, dtype=cv2.CV_32F)
    clipped = lum >= SATURATION_LEVEL  # a clipped laser channel: the other channels bleed up there
    top_l = top_l.astype(np.float32)
    score = np.where(clipped, top_l, score)
    return score.reshape(b, h, w), lum.reshape(b, h, w), top_l.reshape(b, h, w)


def detect_laser(frames: np.ndarray, *, color: str = "green", min_strength: float = 25.0,
                 max_width: int | None = None, other_weight: float = 1.0,
                 min_width: int = 1, max_step: float = 0.35, rows: np.ndarray | None = None,
                 subpixel: str = "auto") -> LaserLine:
    """Find the laser stripe's sub-pixel column in each row of each frame.

    Args:
        frames: (B, H, W, 3) uint8 RGB.
        color: "green" or "red".
        min_strength: smallest peak score (0-255) that counts as laser.
        max_width: widest above-half-maximum run ever accepted, pixels (wider: a laser-coloured
            object or a smeared line; the row gets no point). Default W / 40, at least 8.
            Within it, :func:`stripe_width_limit` adapts the limit to the batch's own stripe.
        min_width: narrowest run accepted, pixels.
        max_step: drop unsaturated rows where the scene's grey-level step across the stripe
            (between its flanks) exceeds this fraction of the stripe's amplitude: a texture edge
            under the stripe biases the centre there.
        other_weight: see :func:`laser_score`.
        rows: (R,) rows to analyse (``sample_rows``); the others get NaN. Default all.
        subpixel: "auto" (Gaussian fit on unsaturated peaks up to 4 px wide, centre of mass
            otherwise), "gauss" or "centroid".

    Returns:
        LaserLine with (B, H) arrays.
    """
    frames = _check_frames(frames)
    if subpixel not in ("auto", "gauss", "centroid"):
        raise InputError(f"must be auto, gauss or centroid, got {subpixel!r}", key="subpixel")
    b, h, w, _ = frames.shape
    if max_width is None:
        max_width = default_max_width(w)
    if rows is not None:
        rows = np.asarray(rows, dtype=np.int64)
        if rows.ndim != 1 or (rows.size and (rows.min() < 0 or rows.max() >= h)):
            raise InputError(f"must be 1-D row indices in 0..{h - 1}", key="rows")
        frames = frames[:, rows]
    score, lum, profile = _scores(frames, color=color, max_width=max_width, other_weight=other_weight)
    u, strength, width, saturated = _row_peaks(score, lum, profile, min_strength=min_strength,
                                               max_width=max_width, subpixel=subpixel,
                                               max_step=max_step)
    limit = stripe_width_limit(width, strength, max_width=max_width, min_width=min_width)
    bad = (width > limit) | (width < min_width)
    u = np.where(bad, np.nan, u).astype(np.float32)
    strength, width = np.where(bad, 0, strength), np.where(bad, 0, width)
    saturated = saturated & ~bad
    if rows is not None:
        shape = (b, h)
        out = [np.full(shape, np.nan, np.float32), np.zeros(shape, np.float32),
               np.zeros(shape, np.float32), np.zeros(shape, bool)]
        for full, part in zip(out, (u, strength, width, saturated)):
            full[:, rows] = part
        u, strength, width, saturated = out
    return LaserLine(u=u, strength=strength, width=width, saturated=saturated)


def stripe_width_limit(width: np.ndarray, strength: np.ndarray, *, max_width: int,
                       min_width: int = 2) -> float:
    """Widest run accepted in this batch: twice the stripe's own width plus one pixel.

    The stripe's width is the median width of the stronger half of the detections (the laser's
    optics give every row nearly the same profile, while texture blobs that pass the colour test
    are wider). Clamped to [min_width + 1, max_width]; ``max_width`` when nothing was found.
    """
    found = (width >= min_width) & (width <= max_width) & (strength > 0)
    if found.sum() < 8:
        return float(max_width)
    s = strength[found]
    ref = float(np.median(width[found][s >= np.median(s)]))
    return float(min(max_width, max(min_width + 1, 2.0 * ref + 1.0)))


def _check_frames(frames) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim == 3:
        frames = frames[None]
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise InputError(f"must be (B, H, W, 3) RGB, got shape {frames.shape}", key="frames")
    if frames.dtype != np.uint8:
        raise InputError(f"must be uint8, got {frames.dtype}", key="frames")
    return frames


def _row_peaks(score: np.ndarray, lum: np.ndarray, profile: np.ndarray, *, min_strength: float,
               max_width: int, subpixel: str, max_step: float):
    """Strongest narrow peak per row: (u, strength, width, saturated), each (B, H).

    ``score`` finds the peak (colour-gated); ``profile`` (the laser channel's top-hat, with less
    noise than the score) gives its half-maximum run and sub-pixel centre.
    """
    b, h, w = score.shape
    s = score.reshape(b * h, w)
    prof = profile.reshape(b * h, w)
    n = s.shape[0]
    c0 = np.argmax(s, axis=1)
    ar = np.arange(n)
    peak = s[ar, c0]
    near = np.clip(c0[:, None] + np.arange(-2, 3)[None, :], 0, w - 1)  # the profile's own top nearby
    c0 = np.take_along_axis(near, np.argmax(np.take_along_axis(prof, near, axis=1), axis=1)[:, None],
                            axis=1)[:, 0]
    m = max_width + 1  # a window of +-m around the peak; a run touching its ends is too wide
    offs = np.arange(-m, m + 1)
    idx = c0[:, None] + offs[None, :]
    inside = (idx >= 0) & (idx < w)
    idx_c = np.clip(idx, 0, w - 1)
    win = np.where(inside, np.take_along_axis(prof, idx_c, axis=1), -np.inf)
    lwin = np.where(inside, np.take_along_axis(lum.reshape(n, w), idx_c, axis=1), 0)
    half = 0.5 * win[:, m]
    above = win >= half[:, None]
    k = np.arange(2 * m + 1)
    left = np.maximum.accumulate(np.where(~above, k, -1), axis=1)[:, m]  # last index below, left of peak
    right = np.minimum.accumulate(np.where(~above, k, 2 * m + 1)[:, ::-1], axis=1)[:, ::-1][:, m]
    run = (k[None, :] > left[:, None]) & (k[None, :] < right[:, None])
    width = (right - left - 1).astype(np.float32)
    touches = (left < 0) | (right > 2 * m) | ~inside[ar, np.clip(left, 0, 2 * m)] \
        | ~inside[ar, np.clip(right, 0, 2 * m)]
    ok = (peak >= min_strength) & (width <= max_width) & ~touches
    sat_run = (lwin >= SATURATION_LEVEL) & run
    saturated = sat_run.any(axis=1)

    # the scene under the stripe as a ramp between the run's outer flanks (one pixel beyond the
    # half-maximum crossings): a texture edge under the stripe would otherwise pull the centre
    fa = np.clip(left - 1, 0, 2 * m)
    fb = np.clip(right + 1, 0, 2 * m)
    fa2, fb2 = np.clip(fa - 1, 0, 2 * m), np.clip(fb + 1, 0, 2 * m)
    la = 0.5 * (lwin[ar, fa].astype(np.float32) + lwin[ar, fa2])  # two pixels each side: less noise
    lb = 0.5 * (lwin[ar, fb].astype(np.float32) + lwin[ar, fb2])
    fa, fb = fa - 0.5, fb + 0.5
    span = np.maximum(fb - fa, 1).astype(np.float32)
    ramp = la[:, None] + (lb - la)[:, None] * ((k[None, :] - fa[:, None]) / span[:, None])
    flanks_ok = (left >= 2) & (right <= 2 * m - 2) & inside[ar, fa2] & inside[ar, fb2]
    win = np.where(flanks_ok[:, None], lwin - ramp, win)
    step = np.abs(la - lb) / np.maximum(win[:, m], 1.0)  # scene step across the stripe / amplitude
    half = 0.5 * win[:, m]
    wts = np.where(run, np.maximum(win - half[:, None], 0.0), 0.0)
    tot = wts.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        centroid = (wts * offs[None, :]).sum(axis=1) / tot
        a = np.log(np.maximum(win[:, m - 1], 1e-3))
        c = np.log(np.maximum(win[:, m], 1e-3))
        d = np.log(np.maximum(win[:, m + 1], 1e-3))
        den = a - 2 * c + d
        gauss = np.where(den < 0, 0.5 * (a - d) / den, 0.0)
    gauss = np.clip(gauss, -0.5, 0.5)
    if subpixel == "gauss":
        use_gauss = np.ones(n, bool)
    elif subpixel == "centroid":
        use_gauss = np.zeros(n, bool)
    else:
        use_gauss = ~saturated & (width <= 4)
    off = np.where(use_gauss, gauss, centroid)
    ok &= saturated | (step <= max_step)
    u = np.where(ok, c0 + off, np.nan).astype(np.float32)
    strength = np.where(ok, peak, 0.0).astype(np.float32)
    width = np.where(ok, width, 0.0).astype(np.float32)
    return (u.reshape(b, h), strength.reshape(b, h), width.reshape(b, h),
            (saturated & ok).reshape(b, h))
