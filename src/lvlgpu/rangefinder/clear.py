"""True colours: each point from the nearest frame where it lies clear of the stripe and its glow.

The seed paper colours a point from the next frame, where the head has turned 2 deg and the
stripe has moved some 30 px away. On a turntable of 320 steps the next frame is 1.125 deg later
and a point near the axis has moved a pixel or two: it still lies under the stripe and its
bloom, and takes the laser's colour. So every point is projected (through the calibrated camera
model) into the frames around its own, nearest first, the next frame first of all (the paper's
rule stays wherever that frame is clear): +1, -1, +2, -2, ... (:func:`offsets`). The first frame in which the point
lands inside the image and at least ``clearance`` pixels from that frame's stripe in its row
gives the colour; where none is clear, the one where it lay farthest from the stripe does.

The clearance is measured, not assumed (:func:`stripe_clearance`): the profile of the frames
across their stripes, each side on its own (every channel, relative to the scene a little
farther out, the median over rows, so texture cancels and glow does not), and the distance at
which the brighter side first falls to ``GLOW_DN``, plus a pixel for the bilinear sample's
footprint.
A saturated white core with bloom measures wider than a thin dim stripe.

Host-side numpy over one chunk's frames (the frames a chunk holds are the frames searched).
"""

from __future__ import annotations

import math

import numpy as np

from lvlgpu.rangefinder.camera_model import world_to_pixels
from lvlgpu.rangefinder.colour import (SOURCE_CLEAR, SOURCE_GLOW, SOURCE_NEXT, SOURCE_PREVIOUS,
                                      apply_gamma, bilinear_sample, inside_image)

GLOW_DN = 3.0          # the stripe's light below this (mean, any channel) no longer colours a point
MIN_REACH_PX = 8       # the glow is measured at least this far (the frame's W / 16 otherwise)
MAX_PROFILE_ROWS = 1000  # rows sampled for the profile
MIN_PROFILE_ROWS = 20    # fewer detections: the profile is noise, the reach is used
CLEARANCE_FRAMES = 8     # frames of the scan measured (the same whatever the chunks)
MAX_OFFSET = 32          # frames searched each side
FILL_ROWS = 12           # a row without a stripe takes the nearest row's within this many rows


def fill_rows(u: np.ndarray, reach: int) -> np.ndarray:
    """(B, H) stripe columns with each NaN row replaced by the nearest found row's within
    ``reach`` rows (the upper one on a tie); NaN where none is that near."""
    b, h = u.shape
    found = np.isfinite(u)
    idx = np.where(found, np.arange(h)[None, :], -1)
    above = np.maximum.accumulate(idx, axis=1)                    # the last found row at or above
    idx2 = np.where(found, np.arange(h)[None, :], h)
    below = np.minimum.accumulate(idx2[:, ::-1], axis=1)[:, ::-1]  # the first found row at or below
    rows = np.arange(h)[None, :]
    d_up = np.where(above >= 0, rows - above, h + 1)
    d_dn = np.where(below < h, below - rows, h + 1)
    pick = np.where(d_up <= d_dn, above, below)
    near = np.minimum(d_up, d_dn) <= reach
    out = np.take_along_axis(u, np.clip(pick, 0, h - 1), axis=1)
    return np.where(near, out, np.nan)


def default_reach(width_px: int) -> int:
    """How far from the stripe its glow is measured: W / 16 (40 px at 640, 60 at 960: a lens's
    haze scales with the image), at least ``MIN_REACH_PX``."""
    return max(MIN_REACH_PX, width_px // 16)


def sample_frames(first: int, stop: int, n: int = CLEARANCE_FRAMES) -> np.ndarray:
    """The frames the scan's clearance is measured on: ``n`` spread evenly over first..stop-1."""
    return np.unique(np.linspace(first, stop - 1, min(n, stop - first)).round().astype(np.int64))


def _median(a: np.ndarray, *, axis: int, keepdims: bool = False) -> np.ndarray:
    """np.median of finite values by sorting: np.median's NaN check imports numpy.ma (18 ms of
    every `lvlgpu cloud`'s start, issue 23), and these profiles are never NaN."""
    s = np.sort(a, axis=axis)
    n = s.shape[axis]
    lo = np.take(s, [(n - 1) // 2], axis=axis).astype(np.float64)
    hi = np.take(s, [n // 2], axis=axis).astype(np.float64)
    m = (lo + hi) / 2.0
    return m if keepdims else np.squeeze(m, axis=axis)


def stripe_clearance(frames: np.ndarray, u: np.ndarray, *, reach: int | None = None,
                     glow_dn: float = GLOW_DN) -> float:
    """Pixels from the stripe centre beyond which the laser no longer lights the scene.

    Args:
        frames: (B, H, W, 3) uint8 frames with the stripe.
        u: (B, H) float stripe centre per row, NaN where none.
        reach: the farthest distance measured (the baseline is taken just beyond it); default
            :func:`default_reach`.
        glow_dn: the light (DN) that still counts as glow.

    Returns:
        The clearance in pixels (>= 1), ``reach + 1`` where the glow reaches farther or too few
        rows were found.
    """
    b, h, w, _ = frames.shape
    reach = default_reach(w) if reach is None else int(reach)
    fi, ri = np.nonzero(np.isfinite(u))
    if len(fi) == 0:
        return float(reach + 1)
    c = np.round(u[fi, ri]).astype(np.int64)
    far = reach + 4
    ok = (c - far >= 0) & (c + far < w)
    fi, ri, c = fi[ok], ri[ok], c[ok]
    if len(fi) < MIN_PROFILE_ROWS:
        return float(reach + 1)
    if len(fi) > MAX_PROFILE_ROWS:  # evenly spread over the chunk: deterministic
        pick = np.linspace(0, len(fi) - 1, MAX_PROFILE_ROWS).round().astype(np.int64)
        fi, ri, c = fi[pick], ri[pick], c[pick]
    d = np.arange(-far, far + 1)
    prof = frames[fi[:, None], ri[:, None], c[:, None] + d[None, :]].astype(np.int16)  # (n, D, 3)
    base = _median(prof[:, np.abs(d) > reach], axis=1, keepdims=True)  # the scene beyond
    clear_at = []
    for side in (prof[:, far:far + reach + 1], prof[:, far::-1][:, :reach + 1]):
        # the median over rows (texture cancels, glow does not), the worst channel (a white core
        # lights all three); the glow ends where it first falls to glow_dn, walking outwards
        excess = _median(side - base, axis=0).max(axis=1)  # (reach + 1,) at 0..reach px
        dim = np.flatnonzero(excess <= glow_dn)
        clear_at.append(int(dim[0]) if dim.size else reach + 1)
    clearance = max(clear_at) + 1  # + 1: the bilinear sample's footprint
    return float(max(clearance, 1))


def offsets(max_offset: int = MAX_OFFSET) -> list[int]:
    """The frames searched, nearest first and the next before the previous: +1, -1, +2, -2, ...
    every offset up to 4, then a quarter farther each time (a point leaves the glow steadily:
    the frame found is within a quarter of the nearest clear one, at a fifth of the work)."""
    steps, o = [], 1
    while o <= max_offset:
        steps.append(o)
        o = o + 1 if o < 4 else int(math.ceil(o * 1.25))
    return [s * o for o in steps for s in (1, -1)]


def clear_colours(images: np.ndarray, stripes: np.ndarray, points: np.ndarray, frame: np.ndarray,
                  image_phi: np.ndarray, *, model, position_m, clearance: float, gamma: float,
                  phi_shift: np.ndarray | None = None, max_offset: int = MAX_OFFSET):
    """Colour points from the nearest image where they lie clear of the stripe.

    Args:
        images: (I, H, W, 3) uint8, the chunk's frames in order (the point's own among them).
        stripes: (I, H) float, the stripe centre of each image and row (NaN: none found there;
            a row without a stripe is clear).
        points: (N, 3) float points; frame: (N,) int the image each was found in.
        image_phi: (I,) the pose angle of each image (the camera model's phi).
        phi_shift: (N,) added to image_phi for each point (the point's own frame's angle less its
            image's: the images' angles are measured relative to each other); default 0.
        model, position_m: the camera model and the pose's position.
        clearance: pixels (:func:`stripe_clearance`).
        gamma: colour correction.

    Returns:
        colors (N, 3) uint8, source (N,) uint8 (SOURCE_NEXT for +1, SOURCE_PREVIOUS for -1,
        SOURCE_CLEAR for a farther frame; SOURCE_GLOW where no image is clear: the colour of the
        image where the point lay farthest from the stripe, the least glow; 0 where the point
        landed in no image: keep what the caller has), and offset (N,) int8 (0 where none).
    """
    n_img, h, w, _ = images.shape
    n = len(points)
    colors = np.zeros((n, 3), np.uint8)
    source = np.zeros(n, np.uint8)
    offset = np.zeros(n, np.int8)
    todo = np.arange(n)
    pts = np.asarray(points, np.float32)
    # the least glowing image seen so far of every point: its distance from the stripe, where
    best_d = np.full(n, -1.0, np.float32)
    best = np.zeros((n, 3), np.float32)  # image, x, y
    for o in offsets(max_offset):
        if todo.size == 0:
            break
        j = frame[todo] + o
        has = (j >= 0) & (j < n_img)
        cand, j = todo[has], j[has]
        if cand.size == 0:
            continue
        phi = image_phi[j] if phi_shift is None else image_phi[j] + phi_shift[cand]
        x, y = world_to_pixels(pts[cand], phi.astype(np.float32), model, position_m)
        inside = inside_image(x, y, width=w, height=h)
        row = np.clip(np.round(np.nan_to_num(y)), 0, h - 1).astype(np.int64)
        stripe = stripes[j, row]
        dist = np.where(np.isnan(stripe), np.inf, np.abs(x - stripe))
        clear = inside & (dist > clearance)
        better = inside & (dist > best_d[cand])
        if better.any():
            b = cand[better]
            best_d[b] = dist[better]
            best[b] = np.stack([j[better], x[better], y[better]], axis=1)
        got, jj = cand[clear], j[clear]
        if got.size:
            colors[got] = apply_gamma(bilinear_sample(images, jj.astype(np.int32), x[clear], y[clear]),
                                      gamma=gamma)
            source[got] = SOURCE_NEXT if o == 1 else (SOURCE_PREVIOUS if o == -1 else SOURCE_CLEAR)
            offset[got] = o
            todo = np.setdiff1d(todo, got, assume_unique=True)
    glow = todo[best_d[todo] >= 0]
    if glow.size:
        colors[glow] = apply_gamma(bilinear_sample(images, best[glow, 0].astype(np.int32), best[glow, 1],
                                                   best[glow, 2]), gamma=gamma)
        source[glow] = SOURCE_GLOW
    return colors, source, offset


# -- across the whole turn: the points a chunk left under the glow ----------------------------------

KEYFRAME_BYTES = 48 * 1024 * 1024  # frames kept during the pass for the second one, at most this much
MAX_DECODES = 32                   # frames decoded again at most, for the points the kept ones miss


def keyframe_positions(n_frames: int, frame_bytes: int, *, budget: int = KEYFRAME_BYTES) -> np.ndarray:
    """The positions (0..n_frames-1) whose frames are kept while the scan streams by: evenly
    spaced, as many as ``budget`` bytes hold (at least 2, at most every frame)."""
    n_key = int(min(n_frames, max(2, budget // max(1, int(frame_bytes)))))
    return np.unique(np.linspace(0, n_frames - 1, n_key).round().astype(np.int64))


def _circular(d: np.ndarray, period: int | None) -> np.ndarray:
    return d if period is None else (d + period // 2) % period - period // 2


def clear_in(points: np.ndarray, phi: np.ndarray, stripes: np.ndarray, image: np.ndarray, *, model,
             position_m, clearance: float, width: int, height: int):
    """Where points (N, 3) land in images ``image`` (N,) (indices into ``stripes`` (P, H)) at
    pose angles phi (N,), and whether they lie clear of those images' stripes: (x, y, clear)."""
    x, y = world_to_pixels(np.asarray(points, np.float32), np.asarray(phi, np.float32), model, position_m)
    inside = inside_image(x, y, width=width, height=height)
    row = np.clip(np.round(np.nan_to_num(y)), 0, height - 1).astype(np.int64)
    stripe = stripes[image, row]
    dist = np.where(np.isnan(stripe), np.inf, np.abs(x - stripe))
    return x, y, inside & (dist > clearance)


def colour_across_turn(points: np.ndarray, position: np.ndarray, stripes: np.ndarray,
                       phi: np.ndarray, kept: np.ndarray, kept_at: np.ndarray, read, *, model,
                       position_m, clearance: float, gamma: float, period: int | None,
                       reach: int, max_decodes: int = MAX_DECODES):
    """Colours of points that lay under the glow in every frame of their chunk, from the
    nearest frame of the turn where they lie clear (the second pass).

    First the frames kept during the pass (``kept`` (F, H, W, 3) uint8 at positions
    ``kept_at`` (F,)), nearest first; then, for the points none of them shows clear, the frames
    that show the most of them clear (the nearest on a tie), read again one at a time
    (``read(position)``), at most ``max_decodes``. The stripe of every frame is known from the
    pass, so telling where a point lies clear needs no frame: only frames that colour points are
    read. Frames farther than ``reach`` positions are not used (occlusion is not checked, and a
    point turned a quarter turn away faces elsewhere).

    Args:
        points: (N, 3) the points; position: (N,) int the position of each one's own frame.
        stripes: (P, H) the stripe of every position (rows filled, :func:`fill_rows`).
        phi: (P,) the pose angle of every position.
        period: P for a whole turn (position P is position 0 again), None for a part of one.

    Returns:
        (colors (N, 3) uint8, found (N,) bool, frames read again).
    """
    n = len(points)
    n_pos, h = stripes.shape
    colors = np.zeros((n, 3), np.uint8)
    found = np.zeros(n, bool)
    if n == 0:
        return colors, found, 0
    width = kept.shape[2]
    pts = np.asarray(points, np.float32)
    if len(kept_at):
        dist = np.abs(_circular(kept_at[None, :] - position[:, None], period))
        order = np.argsort(dist, axis=1, kind="stable")
        todo = np.arange(n)
        for r in range(len(kept_at)):
            slot = order[todo, r]
            near = dist[todo, slot] <= reach
            todo, slot = todo[near], slot[near]
            if todo.size == 0:
                break
            key = kept_at[slot]
            x, y, ok = clear_in(pts[todo], phi[key], stripes, key, model=model, position_m=position_m,
                                clearance=clearance, width=width, height=h)
            got = todo[ok]
            if got.size:
                colors[got] = apply_gamma(bilinear_sample(kept, slot[ok].astype(np.int32), x[ok], y[ok]),
                                          gamma=gamma)
                found[got] = True
            todo = todo[~ok]
    # the rest: every frame in reach tested by its stripe, the ones that clear the most read again
    rest = np.flatnonzero(~found)
    decodes = 0
    if rest.size and max_decodes > 0:
        offs = np.arange(-reach, reach + 1)
        cand = position[rest][:, None] + offs[None, :]
        valid = (cand >= 0) & (cand < n_pos) if period is None else np.ones(cand.shape, bool)
        cand = cand % n_pos
        r_idx = np.repeat(np.arange(rest.size), offs.size)
        flat = cand.ravel()
        x, y, ok = clear_in(pts[rest][r_idx], phi[flat], stripes, flat, model=model,
                            position_m=position_m, clearance=clearance, width=width, height=h)
        ok &= valid.ravel()
        clear = np.zeros((rest.size, n_pos), bool)
        clear[r_idx[ok], flat[ok]] = True
        near = np.full((rest.size, n_pos), np.iinfo(np.int64).max // 4, np.int64)
        near[r_idx[ok], flat[ok]] = np.abs(np.tile(offs, rest.size))[ok]
        xs = np.zeros((rest.size, n_pos), np.float32)
        ys = np.zeros((rest.size, n_pos), np.float32)
        xs[r_idx[ok], flat[ok]], ys[r_idx[ok], flat[ok]] = x[ok], y[ok]
        left = clear.any(axis=1)
        while left.any() and decodes < max_decodes:
            count = clear[left].sum(axis=0)
            cost = np.where(clear[left], near[left], 0).sum(axis=0)
            key = int(np.lexsort((cost, -count))[0])
            pick = np.flatnonzero(left & clear[:, key])
            img = np.ascontiguousarray(read(key))[None]
            decodes += 1
            got = rest[pick]
            colors[got] = apply_gamma(bilinear_sample(img, np.zeros(pick.size, np.int32), xs[pick, key],
                                                      ys[pick, key]), gamma=gamma)
            found[got] = True
            left[pick] = False
    return colors, found, decodes
