"""Inter-frame shift by template matching (seed paper eq. 11-13), batched over frame pairs.

A template cut from frame a (the middle half of the image in both directions)
is searched in frame b within a window around the expected shift (the standard shift
f_px tan(360 deg / K)): +-search_x columns, +-search_y rows. Three scores, larger-is-better
surfaces of shape (P, 2 search_y + 1, 2 search_x + 1):

- "ncc" (eq. 13): the zero-mean normalised cross-correlation, equal to OpenCV's
  ``matchTemplate(..., TM_CCOEFF_NORMED)``; numerator by FFT, window sums by integral images.
- "corr" (eq. 12): the plain correlation sum T S by FFT (no normalisation: biased to bright areas).
- "sad" (eq. 11): minus the mean absolute difference (one vectorised pass per offset).

The search is coarse to fine (``coarse``, default :func:`coarse_factor`: 2 for a 648 px wide
frame, 8 at the paper's 2590 px, 1 below 320 px of template): the whole window is searched on
s x s block means, where the reliability tests below run, and the peak is then refined at full
resolution within +-2 px with the template's central block (:func:`fine_block`, at most
96 x 128 px). The work per pair no longer grows with the template's area, so at 2590 x 1942 a
pair costs a fraction of one full-resolution matchTemplate, and the sub-pixel shift is still
measured at full resolution (within 0.15 px of the single-level search on the real photographs).
The peak is refined to sub-pixel precision by a parabola through its neighbours in x and y.
Reliability: a pair is reliable when the template has texture (grey-level std >= ``min_std``
and at least ``min_texture`` of it textured: local std >= ``texture_std`` over windows of about
W / 20 px, both on every s-th pixel of the template, so a mostly plain wall with a textured
corner is not trusted), the coarse peak is inside the window (not on its edge), it stands out
of the rest of the coarse surface (peak-to-sidelobe ratio >= ``min_psr``, sidelobe = the
surface outside +-``exclude`` px of the peak, ``exclude / s`` coarse px) and, for NCC, the peak
coefficient is >= ``min_score``. An unreliable pair gets the expected shift (dx = expected_dx,
dy = 0), which is what eq. 10 falls back to.

The FFT part runs on any backend (``xp`` of the inputs); the small surfaces are analysed on the
host.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.backend import array_device, array_namespace
from lvlgpu.errors import InputError

METHODS = ("ncc", "sad", "corr")


@dataclass(frozen=True)
class ShiftResult:
    """Shift of each consecutive pair (a, b): a point at (u, v) in a is near (u + dx, v + dy) in b.

    Attributes:
        dx: (P,) float64 horizontal shift, pixels (the expected shift where unreliable).
        dy: (P,) float64 vertical shift, pixels (0 where unreliable).
        score: (P,) float64 peak score: NCC coefficient (ncc), correlation per pixel (corr) or
            minus the mean absolute difference in grey levels (sad); of the full-resolution
            refinement where it gave the shift, else of the coarse level (whose peak is what
            ``min_score`` tests).
        reliable: (P,) bool, the match was trusted.
        measured_dx: (P,) float64 the peak's dx before the fallback (NaN where there was no peak).
        psr: (P,) float64 peak-to-sidelobe ratio.
    """

    dx: np.ndarray
    dy: np.ndarray
    score: np.ndarray
    reliable: np.ndarray
    measured_dx: np.ndarray
    psr: np.ndarray

    def __len__(self) -> int:
        return len(self.dx)

    def to_records(self, pairs) -> list[dict]:
        """JSON-ready list: ``{"pair": [i, j], "dx", "dy", "score", "reliable"}`` per pair."""
        return [{"pair": [int(i), int(j)], "dx": round(float(self.dx[n]), 3),
                 "dy": round(float(self.dy[n]), 3), "score": round(float(self.score[n]), 4),
                 "reliable": bool(self.reliable[n])} for n, (i, j) in enumerate(pairs)]


def shift_grey(frames, *, laser_color: str | None = None, crop: tuple[int, int, int, int] | None = None):
    """Grey images for matching, leaving out the laser's channel.

    Args:
        frames: (B, H, W, 3) uint8 RGB, numpy (OpenCV) or a torch / jax array.
        laser_color: "green" (grey = (R + B) / 2), "red" (grey = (G + B) / 2) or None
            (OpenCV's luma, its fixed-point formula on every backend), so the laser stripe, which
            does not move with the scene, does not pull the match towards zero shift.
        crop: (row0, row1, col0, col1): only that part of the frames (:func:`match_crop`: the
            template and the search window, about a third of the frame).

    Returns:
        (B, H, W) float32 grey levels 0-255 (the crop's size with ``crop``), of the namespace of
        ``frames``.
    """

    if isinstance(frames, (list, tuple)) or not hasattr(frames, "shape"):
        frames = np.asarray(frames)
    if frames.ndim == 3:
        frames = frames[None]
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise InputError(f"must be (B, H, W, 3) RGB, got shape {tuple(frames.shape)}", key="frames")
    pick = {"green": (0, 2), "red": (1, 2)}
    if laser_color is not None and laser_color not in pick:
        raise InputError(f"must be green, red or None, got {laser_color!r}", key="laser_color")
    if crop is not None:
        r0, r1, c0, c1 = crop
        frames = frames[:, r0:r1, c0:c1]
    b, h, w, _ = frames.shape
    if isinstance(frames, np.ndarray):
        if laser_color is None:
            flat = np.ascontiguousarray(frames).reshape(b * h, w, 3)
            grey = cv2.cvtColor(flat, cv2.COLOR_RGB2GRAY)
            return grey.reshape(b, h, w).astype(np.float32)
        i, j = pick[laser_color]
        out = np.empty((b, h, w), np.float32)
        for f, dst in zip(frames, out):  # frame by frame: a crop's rows are views, not copied
            cv2.addWeighted(cv2.extractChannel(f, i), 0.5, cv2.extractChannel(f, j), 0.5, 0.0,
                            dst=dst, dtype=cv2.CV_32F)
        return out
    xp = array_namespace(frames)
    if laser_color is None:  # OpenCV's RGB2GRAY: (4899 R + 9617 G + 1868 B + 2^13) >> 14
        c = xp.astype(frames, xp.int32)
        y = (c[..., 0] * 4899 + c[..., 1] * 9617 + c[..., 2] * 1868 + 8192) // 16384
        return xp.astype(y, xp.float32)
    i, j = pick[laser_color]
    return (xp.astype(frames[..., i], xp.float32) + xp.astype(frames[..., j], xp.float32)) * 0.5


def match_crop(g: "MatchGeometry", shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """(row0, row1, col0, col1) of the frames that the template and the search window cover."""
    h, w = shape
    wy, wx, wh, ww = g.window
    r0, r1 = max(0, min(g.ty, wy)), min(h, max(g.ty + g.th, wy + wh))
    c0, c1 = max(0, min(g.tx, wx)), min(w, max(g.tx + g.tw, wx + ww))
    return r0, r1, c0, c1


def standard_shift(f_px: float, steps: int) -> float:
    """f_px tan(360 deg / K), the shift of a point at the image centre (CONVENTIONS.md)."""
    return f_px * math.tan(2.0 * math.pi / steps)


@dataclass(frozen=True)
class MatchGeometry:
    """Where the template and the search window sit (integer pixels)."""

    ty: int
    tx: int
    th: int
    tw: int
    sy: int
    sx: int
    ex: int

    @property
    def window(self) -> tuple[int, int, int, int]:
        """(row0, col0, rows, cols) of the search window in frame b."""
        return (self.ty - self.sy, self.tx + self.ex - self.sx, self.th + 2 * self.sy,
                self.tw + 2 * self.sx)


def match_geometry(shape: tuple[int, int], *, expected_dx: float, search_x: int | None = None,
                   search_y: int | None = None, template_size: tuple[int, int] | None = None
                   ) -> MatchGeometry:
    """Template and window placement for (H, W) frames.

    Args:
        shape: (H, W) of the frames.
        expected_dx: the expected horizontal shift, pixels.
        search_x: half-width of the search in x (default max(8, ceil(|expected| / 2))).
        search_y: half-height in y (default max(2, H / 50)).
        template_size: (th, tw) (default (H / 2, W / 2), shrunk to fit).
    """
    h, w = shape
    if not math.isfinite(expected_dx):
        raise InputError(f"must be finite, got {expected_dx!r}", key="expected_dx")
    ex = int(round(expected_dx))
    sx = max(8, math.ceil(abs(expected_dx) / 2)) if search_x is None else int(search_x)
    sy = max(2, h // 50) if search_y is None else int(search_y)
    if sx < 1 or sy < 0:
        raise InputError(f"search window must be >= 1 x 0, got {sx} x {sy}", key="search_x")
    th, tw = (h // 2, w // 2) if template_size is None else (int(template_size[0]), int(template_size[1]))
    tw = min(tw, w - abs(ex) - 2 * sx)
    th = min(th, h - 2 * sy)
    if tw < 8 or th < 8:
        raise InputError(f"frames of {w}x{h} px are too small for a shift of {expected_dx:.1f} px "
                         f"searched +-{sx} px", key="expected_dx")
    # the template's centre sits half the shift left of the image centre, its match half right
    tx = int(round((w - tw) / 2 - ex / 2))
    tx = min(max(tx, sx - min(ex, 0)), w - tw - ex - sx)
    ty = (h - th) // 2
    return MatchGeometry(ty=ty, tx=tx, th=th, tw=tw, sy=sy, sx=sx, ex=ex)


def searchable_geometry(shape: tuple[int, int], expected_dx: float) -> MatchGeometry | None:
    """The default :func:`match_geometry` for (H, W) frames, or None where they are too small to be
    searched for ``expected_dx`` (a coarse scan: 12 steps at 320 px wide give a standard shift of
    259 px, more than the frame can hold a template and its window for)."""
    try:
        return match_geometry(shape, expected_dx=expected_dx)
    except InputError as exc:
        if exc.key != "expected_dx" or not math.isfinite(expected_dx):
            raise
        return None


def match_surfaces(templates, windows, *, method: str = "ncc"):
    """Score surfaces of templates slid over windows (batched, any backend).

    Args:
        templates: (P, th, tw) float32 grey.
        windows: (P, th + 2 sy, tw + 2 sx) float32 grey.
        method: "ncc", "corr" or "sad".

    Returns:
        (P, 2 sy + 1, 2 sx + 1) float32, larger is better; entry (oy, ox) compares the template
        with ``windows[:, oy:oy + th, ox:ox + tw]`` (OpenCV's matchTemplate layout).
    """
    import array_api_compat

    if method not in METHODS:
        raise InputError(f"must be one of {', '.join(METHODS)}, got {method!r}", key="--shift")
    xp = array_namespace(templates, windows)
    p, th, tw = templates.shape
    _, wh, ww = windows.shape
    oh, ow = wh - th + 1, ww - tw + 1
    if oh < 1 or ow < 1:
        raise InputError("window must be at least as large as the template", key="windows")
    if method == "sad":
        rows = []
        for oy in range(oh):
            cols = [xp.mean(xp.abs(windows[:, oy:oy + th, ox:ox + tw] - templates), axis=(1, 2))
                    for ox in range(ow)]
            rows.append(xp.stack(cols, axis=-1))
        return -xp.stack(rows, axis=1)
    n = float(th * tw)
    if array_api_compat.is_numpy_namespace(xp) and method in ("ncc", "corr"):
        return _opencv_surfaces(templates, windows, method=method, n=n)
    if method == "ncc":
        t = templates - xp.mean(templates, axis=(1, 2), keepdims=True)
        s = windows - xp.mean(windows, axis=(1, 2), keepdims=True)  # NCC ignores constant offsets
    else:
        t, s = templates, windows
    fh, fw = _fast_len(wh), _fast_len(ww)  # zero padding past wh x ww leaves the valid part exact
    ft = xp.fft.rfftn(t, s=(fh, fw), axes=(1, 2))
    fs = xp.fft.rfftn(s, s=(fh, fw), axes=(1, 2))
    num = xp.fft.irfftn(fs * xp.conj(ft), s=(fh, fw), axes=(1, 2))[:, :oh, :ow]
    if method == "corr":
        return num / n
    s1 = _box_sums(xp, s, th, tw)
    s2 = _box_sums(xp, s * s, th, tw)
    var_s = s2 - s1 * s1 / n
    var_t = xp.sum(t * t, axis=(1, 2))[:, None, None]
    den = var_t * var_s
    eps = 1e-6 * n
    ok = (var_s > eps) & (var_t > eps)
    safe = xp.where(ok, den, xp.ones_like(den))
    return xp.where(ok, num / xp.sqrt(safe), xp.zeros_like(num))


def _fast_len(n: int) -> int:
    """Smallest 2^a 3^b 5^c >= n (FFT sizes that every backend transforms quickly)."""
    best = 1 << max(n - 1, 0).bit_length()
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def _opencv_surfaces(templates, windows, *, method, n):
    """numpy fast path: OpenCV's matchTemplate (its DFT-based correlation), pair by pair."""
    flag = cv2.TM_CCOEFF_NORMED if method == "ncc" else cv2.TM_CCORR
    t = np.ascontiguousarray(templates, dtype=np.float32)
    w = np.ascontiguousarray(windows, dtype=np.float32)
    out = np.stack([cv2.matchTemplate(w[i], t[i], flag) for i in range(len(t))])
    if method == "ncc":
        return np.clip(out, -1.0, 1.0)
    return out / np.float32(n)


def _box_sums(xp, a, th, tw):
    """Sums of a over every th x tw window: (P, Hs - th + 1, Ws - tw + 1), by integral images."""
    p, hs, ws = a.shape
    c = xp.cumulative_sum(xp.cumulative_sum(a, axis=1), axis=2)
    c = xp.concat([xp.zeros_like(c[:, :1, :]), c], axis=1)
    c = xp.concat([xp.zeros_like(c[:, :, :1]), c], axis=2)
    return c[:, th:, tw:] - c[:, :-th, tw:] - c[:, th:, :-tw] + c[:, :-th, :-tw]


def estimate_shifts(grey, *, expected_dx: float, method: str = "ncc", cyclic: bool = True,
                    search_x: int | None = None, search_y: int | None = None,
                    template_size: tuple[int, int] | None = None, min_std: float = 6.0,
                    min_texture: float = 0.6, texture_std: float = 3.0, min_score: float = 0.5,
                    min_psr: float = 1.5, exclude: int = 3, f_px: float | None = None,
                    to_numpy=None, pairs=None, frame_shape: tuple[int, int] | None = None,
                    coarse: int | None = None) -> ShiftResult:
    """Shift of every consecutive pair of grey frames (batched).

    Args:
        grey: (B, H, W) float32 grey frames (:func:`shift_grey`), numpy or any backend's array
            (jit-compiled on jax, one program per shape).
        expected_dx: the expected shift (the standard shift), pixels.
        method: "ncc" (eq. 13), "sad" (eq. 11) or "corr" (eq. 12).
        cyclic: pair the last frame with the first (B pairs) or not (B - 1 pairs).
        search_x, search_y, template_size: see :func:`match_geometry`.
        min_std: smallest template grey-level std that counts as texture.
        min_texture: smallest fraction of the template whose local std is >= ``texture_std``.
        texture_std: local grey-level std that counts as texture (sensor noise is about 1-2).
        min_score: smallest NCC peak that counts (ncc only).
        min_psr: smallest peak-to-sidelobe ratio.
        exclude: half-size in px of the peak's neighbourhood left out of the sidelobe.
        f_px: focal length in pixels of a rotating camera. When given, the measured shift is
            corrected to the shift at the image centre: under a rotation by alpha a pixel at
            column u moves f tan(theta + alpha) - f tan(theta) (tan theta = (u - cx) / f), more
            towards the edges, and a wide template measures about the mean of that over its
            columns (+0.3 px for a 324 px template at f = 909 px, alpha = 2 deg).
        to_numpy: function copying a backend array to numpy (default ``numpy.asarray``).
        pairs: (a, b) two equal-length sequences of frame indices into ``grey``: match a[i] in
            b[i] (overrides ``cyclic``).
        frame_shape: (H, W) of the whole frames when ``grey`` is only their
            :func:`match_crop` (``shift_grey(..., crop=match_crop(g, frame_shape))``).
        coarse: decimation factor of the coarse-to-fine search (1: one full-resolution search;
            default :func:`coarse_factor`, 2 at 648 px wide frames, 8 at 2590 px). The whole
            window is searched on block-mean images ``coarse`` times smaller, where the
            reliability tests run; the peak is then refined at full resolution on a 5 x 5
            neighbourhood with a central block of the template (:func:`fine_block`).

    Returns:
        ShiftResult with one entry per pair (i, i + 1), and (B - 1, 0) last when cyclic.
    """
    if method not in METHODS:
        raise InputError(f"must be one of {', '.join(METHODS)}, got {method!r}", key="--shift")
    if grey.ndim != 3:
        raise InputError(f"must be (B, H, W) grey, got shape {tuple(grey.shape)}", key="grey")
    b = grey.shape[0]
    if b < 2:
        raise InputError(f"need at least 2 frames, got {b}", key="frames")
    to_numpy = to_numpy or np.asarray
    h, w = frame_shape if frame_shape is not None else tuple(grey.shape[1:])
    if pairs is None:
        a_idx = list(range(b - 1)) + ([b - 1] if cyclic else [])
        b_idx = list(range(1, b)) + ([0] if cyclic else [])
    else:
        a_idx, b_idx = (np.asarray(p, np.int64).reshape(-1) for p in pairs)
        if len(a_idx) != len(b_idx) or len(a_idx) == 0 or min(a_idx.min(), b_idx.min()) < 0 \
                or max(a_idx.max(), b_idx.max()) >= b:
            raise InputError(f"must be two equal, non-empty lists of indices in 0..{b - 1}", key="pairs")
    opts = dict(method=method, min_std=min_std, min_texture=min_texture, texture_std=texture_std,
                min_score=min_score, min_psr=min_psr, exclude=exclude, to_numpy=to_numpy, coarse=coarse)
    if expected_dx is None:  # no expected shift: every offset up to W / 2, both ways
        if frame_shape is not None or search_x is not None:
            raise InputError("a search without an expected shift takes whole frames and no search_x",
                             key="expected_dx")
        found = [_shifts_in(grey, g, (h, w), None, a_idx, b_idx, expected_dx=0.0, f_px=None, **opts)
                 for g in wide_geometries((h, w), search_y=search_y, template_size=template_size)]
        return _better_match(*found, fallback_dx=0.0)
    g = match_geometry((h, w), expected_dx=expected_dx, search_x=search_x, search_y=search_y,
                       template_size=template_size)
    return _shifts_in(grey, g, (h, w), frame_shape, a_idx, b_idx, expected_dx=expected_dx, f_px=f_px, **opts)


def _shifts_in(grey, g: MatchGeometry, shape, frame_shape, a_idx, b_idx, *, expected_dx, f_px, method,
               min_std, min_texture, texture_std, min_score, min_psr, exclude, to_numpy, coarse) -> ShiftResult:
    """:func:`estimate_shifts` with one template and window placement ``g``."""
    h, w = shape
    if frame_shape is not None:
        r0, r1, c0, c1 = match_crop(g, (h, w))
        if tuple(grey.shape[1:]) != (r1 - r0, c1 - c0):
            raise InputError(f"must be the match crop {r1 - r0}x{c1 - c0} of {h}x{w} frames, got "
                             f"{tuple(grey.shape[1:])}", key="grey")
    else:
        r0 = c0 = 0
    s = coarse_factor(g) if coarse is None else _check_coarse(coarse, g)
    idx = _as_index(grey, a_idx), _as_index(grey, b_idx)
    stats = _stats_fn(grey, g, origin=(r0, c0), method=method, texture_std=texture_std, factor=s)
    surf, t_std, texture = (to_numpy(x).astype(np.float64) for x in stats(grey, *idx))
    t_std = np.where(texture >= min_texture, t_std, 0.0)  # too little texture counts as none
    bias = 0.0 if f_px is None else perspective_bias(g, width=w, f_px=f_px, expected_dx=expected_dx)
    pk = _peaks(surf)
    psr, n_far = _psr(surf, pk, exclude=max(1, round(exclude / s)))
    reliable = (t_std >= min_std) & pk.interior & (psr >= min_psr) & (n_far > 0)
    if method == "ncc":
        reliable &= pk.value >= min_score
    # window offsets (oy, ox): the template matches window[oy:oy + th, ox:ox + tw]
    oy, ox, score = s * (pk.oy + pk.fy), s * (pk.ox + pk.fx), pk.value
    if s > 1:
        oy, ox, score, bias = _refine(grey, idx, g, (r0, c0), s, method=method, coarse_oy=oy,
                                      coarse_ox=ox, coarse_score=score, bias=bias, width=w,
                                      f_px=f_px, expected_dx=expected_dx, min_std=min_std,
                                      to_numpy=to_numpy)
    dx = g.ex - g.sx + ox - bias
    dy = oy - g.sy
    return ShiftResult(dx=np.where(reliable, dx, float(expected_dx)), dy=np.where(reliable, dy, 0.0),
                       score=score, reliable=reliable, measured_dx=dx.astype(np.float64), psr=psr)


def wide_geometries(shape: tuple[int, int], *, search_y: int | None = None,
                    template_size: tuple[int, int] | None = None,
                    overlap: int = 8) -> tuple[MatchGeometry, MatchGeometry]:
    """Template and window placements that together search every shift -W/2..W/2.

    No single template can: a template of frame a moved by up to W / 2 either way must leave the
    frame. So the left part of frame a is searched for shifts -overlap..W/2 (the scene moved
    right) and the right part for -W/2..overlap, each window the whole width of frame b; a shift
    near 0 lies inside both searches, not on an edge of either.

    Args:
        shape: (H, W) of the frames.
        search_y: half-height of the vertical search (default max(2, H / 50)).
        template_size: (th, tw) (default H / 2 rows, and the width each search leaves).
        overlap: px by which the two searches overlap around 0.

    Raises:
        InputError: frames too small (under about 40 px wide) to hold such a template.
    """
    h, w = shape
    reach = w // 2
    sx = -(-(reach + overlap) // 2)
    ex = reach - sx  # offsets ex - sx .. ex + sx: about -overlap .. reach
    sy = max(2, h // 50) if search_y is None else int(search_y)
    tw = w - 2 * sx
    th = h // 2
    if template_size is not None:
        th, tw = min(int(template_size[0]), th), min(int(template_size[1]), tw)
    th = min(th, h - 2 * sy)
    if tw < 8 or th < 8 or sy < 0:
        raise InputError(f"frames of {w}x{h} px are too small to search shifts of up to {reach} px "
                         "either way", key="expected_dx")
    ty = (h - th) // 2
    right = MatchGeometry(ty=ty, tx=sx - ex, th=th, tw=tw, sy=sy, sx=sx, ex=ex)
    left = MatchGeometry(ty=ty, tx=w - tw - (sx - ex), th=th, tw=tw, sy=sy, sx=sx, ex=-ex)
    return right, left


def _better_match(a: ShiftResult, b: ShiftResult, *, fallback_dx: float) -> ShiftResult:
    """Per pair, the reliable one of two searches (the higher score where both are)."""
    take_b = (b.reliable & ~a.reliable) | (b.reliable == a.reliable) & (b.score > a.score)
    out = ShiftResult(**{f: np.where(take_b, getattr(b, f), getattr(a, f)) for f in ShiftResult.__dataclass_fields__})
    return ShiftResult(dx=np.where(out.reliable, out.dx, fallback_dx), dy=out.dy, score=out.score,
                       reliable=out.reliable, measured_dx=out.measured_dx, psr=out.psr)


COARSE_TEMPLATE_PX = 160  # template width at the coarse level of the default coarse-to-fine search
FINE_BLOCK = (96, 128)  # largest template block (rows, cols) of the full-resolution refinement


def coarse_factor(g: MatchGeometry) -> int:
    """Default decimation of the coarse search: the template about 160 px wide at the coarse level.

    1 (a single full-resolution search) for templates narrower than 320 px. The factor is kept
    small enough that the coarse template stays >= 16 px a side and the coarse surface >= 5 px
    a side (its peak must be interior, with a sidelobe around it); a search of +-0 rows
    (``search_y=0``) is never decimated.
    """
    s = max(1, g.tw // COARSE_TEMPLATE_PX)
    while s > 1 and not _coarse_fits(g, s):
        s -= 1
    return s


def _coarse_fits(g: MatchGeometry, s: int) -> bool:
    wy, wx, wh, ww = g.window
    oh, ow = wh // s - g.th // s + 1, ww // s - g.tw // s + 1
    return g.th // s >= 16 and g.tw // s >= 16 and ow >= 5 and oh >= 5


def _check_coarse(coarse, g: MatchGeometry) -> int:
    if not (isinstance(coarse, (int, np.integer)) and coarse >= 1):
        raise InputError(f"must be a whole number >= 1, got {coarse!r}", key="coarse")
    if coarse > 1 and not _coarse_fits(g, int(coarse)):
        raise InputError(f"a {g.tw}x{g.th} px template searched +-{g.sx} x +-{g.sy} px is too small "
                         f"to decimate by {coarse}", key="coarse")
    return int(coarse)


def fine_block(g: MatchGeometry) -> tuple[int, int, int, int]:
    """(row0, col0, rows, cols) of the template block the full-resolution refinement matches.

    The template's central ``FINE_BLOCK`` (the whole template when smaller): the coarse level
    has already located the peak to about a pixel with the whole template, so the refinement
    needs only enough texture for a sub-pixel parabola, and its cost no longer grows with the
    frame size.
    """
    fh, fw = min(g.th, FINE_BLOCK[0]), min(g.tw, FINE_BLOCK[1])
    return (g.th - fh) // 2, (g.tw - fw) // 2, fh, fw


@dataclass(frozen=True)
class _Peak:
    oy: np.ndarray  # (P,) int, the surface's argmax
    ox: np.ndarray
    fy: np.ndarray  # (P,) sub-pixel parabola offsets in [-0.5, 0.5]
    fx: np.ndarray
    value: np.ndarray  # (P,) the surface at its argmax
    interior: np.ndarray  # (P,) bool, the argmax is not on the surface's edge (in y only when oh > 1)


def _peaks(surf: np.ndarray) -> _Peak:
    """Argmax and parabola sub-pixel peak of each (oh, ow) surface."""
    p, oh, ow = surf.shape
    flat = surf.reshape(p, -1)
    k = np.argmax(flat, axis=1)
    oy, ox = np.divmod(k, ow)
    ar = np.arange(p)
    peak = flat[ar, k]
    interior_x = (ox > 0) & (ox < ow - 1)
    interior_y = (oy > 0) & (oy < oh - 1) if oh > 1 else np.ones(p, bool)

    def parabola(lo, hi, inside):
        den = lo - 2 * peak + hi
        return np.clip(np.where(inside & (den < 0), 0.5 * (lo - hi) / np.where(den < 0, den, -1.0), 0.0),
                       -0.5, 0.5)

    fx = parabola(surf[ar, oy, np.clip(ox - 1, 0, ow - 1)], surf[ar, oy, np.clip(ox + 1, 0, ow - 1)],
                  interior_x)
    fy = parabola(surf[ar, np.clip(oy - 1, 0, oh - 1), ox], surf[ar, np.clip(oy + 1, 0, oh - 1), ox],
                  interior_y) if oh > 1 else np.zeros(p)
    return _Peak(oy=oy, ox=ox, fy=fy, fx=fx, value=peak, interior=interior_x & interior_y)


def _psr(surf: np.ndarray, pk: _Peak, *, exclude: int) -> tuple[np.ndarray, np.ndarray]:
    """(peak-to-sidelobe ratio, sidelobe size) of each surface: the sidelobe is the surface
    outside +-exclude px of the peak."""
    p, oh, ow = surf.shape
    yy, xx = np.mgrid[0:oh, 0:ow]
    far = (np.abs(yy[None] - pk.oy[:, None, None]) > exclude) | (np.abs(xx[None] - pk.ox[:, None, None]) > exclude)
    n_far = far.sum(axis=(1, 2))
    side_mean = np.where(far, surf, 0).sum(axis=(1, 2)) / np.maximum(n_far, 1)
    side_var = np.where(far, (surf - side_mean[:, None, None]) ** 2, 0).sum(axis=(1, 2)) / np.maximum(n_far, 1)
    side_std = np.sqrt(side_var)
    with np.errstate(divide="ignore", invalid="ignore"):
        psr = np.where(side_std > 0, (pk.value - side_mean) / side_std, 0.0)
    return psr, n_far


FINE_REACH = 2  # the refinement searches +-2 px around the coarse peak (a 5 x 5 surface)


def _refine(grey, idx, g, origin, s, *, method, coarse_oy, coarse_ox, coarse_score, bias, width,
            f_px, expected_dx, min_std, to_numpy):
    """Full-resolution refinement of the coarse peaks: (oy, ox, score, bias), each (P,).

    The template's :func:`fine_block` is matched at full resolution within +-FINE_REACH px of
    the coarse peak (a 5 x 5 surface); its argmax and parabola give the shift. Pairs whose block
    is too plain (std < ``min_std``) keep the coarse estimate (and the whole template's
    perspective bias), as do those whose fine peak still lies on the 5 x 5 surface's edge after
    a second search centred on it.
    """
    wy, wx, wh, ww = g.window
    by, bx, bh, bw = fine_block(g)
    n = 2 * FINE_REACH + bh, 2 * FINE_REACH + bw
    # the fine window's top-left in window coordinates, kept inside the window
    top = np.clip(np.rint(coarse_oy).astype(np.int64) - FINE_REACH + by, 0, wh - n[0])
    left = np.clip(np.rint(coarse_ox).astype(np.int64) - FINE_REACH + bx, 0, ww - n[1])
    r0, c0 = origin
    fine = _fine_fn(grey, g, origin, method, (by, bx, bh, bw))

    def run(top, left):
        rows, cols = top + (wy - r0), left + (wx - c0)  # in crop coordinates
        surf, b_std = (to_numpy(x).astype(np.float64) for x in
                       fine(grey, *idx, _as_index(grey, rows), _as_index(grey, cols)))
        return _peaks(surf), b_std

    pk, b_std = run(top, left)
    # a peak on the 5 x 5 surface's edge: the coarse estimate was off by more than a pixel or
    # so (likelier at large factors); search once more around that edge peak
    again = ~pk.interior & (b_std >= min_std)
    if again.any():
        top2 = np.where(again, np.clip(top + pk.oy - FINE_REACH, 0, wh - n[0]), top)
        left2 = np.where(again, np.clip(left + pk.ox - FINE_REACH, 0, ww - n[1]), left)
        pk2, _ = run(top2, left2)
        pk = _Peak(*(np.where(again, getattr(pk2, f), getattr(pk, f)) for f in _Peak.__dataclass_fields__))
        top, left = top2, left2
    use = pk.interior & (b_std >= min_std)
    oy = np.where(use, top - by + pk.oy + pk.fy, coarse_oy)
    ox = np.where(use, left - bx + pk.ox + pk.fx, coarse_ox)
    score = np.where(use, pk.value, coarse_score)
    if f_px is not None:
        fine_bias = perspective_bias(MatchGeometry(ty=g.ty + by, tx=g.tx + bx, th=bh, tw=bw, sy=g.sy,
                                                   sx=g.sx, ex=g.ex), width=width, f_px=f_px,
                                     expected_dx=expected_dx)
        bias = np.where(use, fine_bias, bias)
    return oy, ox, score, bias


def _fine_fn(grey, g, origin, method, block):
    """``fn(grey, a_idx, b_idx, rows, cols) -> (surfaces (P, 5, 5), block std (P,))``: the
    template blocks of frames a against the fine windows of frames b whose top-left corners (in
    ``grey``'s coordinates) are (rows, cols); jit-compiled on jax."""
    key = (g, tuple(origin), method, tuple(block))
    if type(grey).__module__.startswith("jax"):
        import jax

        return _JAX_FINE.setdefault(key, jax.jit(functools.partial(_fine_stats, g=g, origin=origin,
                                                                   method=method, block=block)))
    return functools.partial(_fine_stats, g=g, origin=origin, method=method, block=block)


_JAX_FINE: dict = {}


def _fine_stats(grey, a_idx, b_idx, rows, cols, *, g, origin, method, block):
    r0, c0 = origin
    by, bx, bh, bw = block
    nh, nw = bh + 2 * FINE_REACH, bw + 2 * FINE_REACH
    ty, tx = g.ty - r0 + by, g.tx - c0 + bx
    if isinstance(grey, np.ndarray):  # views, no gather
        templates = np.stack([grey[a, ty:ty + bh, tx:tx + bw] for a in a_idx])
        windows = np.stack([grey[bb, r:r + nh, c:c + nw] for bb, r, c in zip(b_idx, rows, cols)])
    else:
        xp = array_namespace(grey)
        templates = xp.take(grey[:, ty:ty + bh, tx:tx + bw], a_idx, axis=0)
        dev = array_device(grey)
        rr = rows[:, None] + xp.arange(nh, dtype=rows.dtype, device=dev)[None, :]
        cc = cols[:, None] + xp.arange(nw, dtype=cols.dtype, device=dev)[None, :]
        windows = grey[b_idx[:, None, None], rr[:, :, None], cc[:, None, :]]
    xp = array_namespace(templates)
    return match_surfaces(templates, windows, method=method), xp.std(templates, axis=(1, 2))


def _as_index(like, idx):
    """Integer indices on the namespace and device of ``like`` (int32 on jax)."""
    import array_api_compat

    idx = np.asarray(idx, np.int64)
    if isinstance(like, np.ndarray):
        return idx
    xp = array_namespace(like)
    dt = xp.int32 if array_api_compat.is_jax_namespace(xp) else xp.int64
    return xp.asarray(idx.astype(np.int32 if dt == xp.int32 else np.int64), device=array_device(like))


def _stats_fn(grey, g, *, origin, method, texture_std, factor=1):
    """The device part of :func:`estimate_shifts`: (surfaces, template std, texture fraction),
    all on the coarse level when ``factor`` > 1.

    Called as ``fn(grey, a_idx, b_idx)``; jit-compiled on jax (cached per geometry and options).
    """
    key = (g, tuple(origin), method, float(texture_std), int(factor))
    if type(grey).__module__.startswith("jax"):
        return _jax_stats(key)
    return functools.partial(_pair_stats, g=g, origin=origin, method=method, texture_std=texture_std,
                             factor=factor)


def _jax_stats(key):
    import jax

    g, origin, method, texture_std, factor = key
    return _JAX_STATS.setdefault(key, jax.jit(lambda grey, a, b: _pair_stats(
        grey, a, b, g=g, origin=origin, method=method, texture_std=texture_std, factor=factor)))


_JAX_STATS: dict = {}


def _pair_stats(grey, a_idx, b_idx, *, g, origin, method, texture_std, factor=1):

    xp = array_namespace(grey)
    r0, c0 = origin
    wy, wx, wh, ww = g.window
    ty, tx, wy, wx = g.ty - r0, g.tx - c0, wy - r0, wx - c0
    tmpl = grey[:, ty:ty + g.th, tx:tx + g.tw]
    win = grey[:, wy:wy + wh, wx:wx + ww]
    # texture is judged on every factor-th pixel, not on block means: sampling keeps the grey
    # levels' local spread (sensor noise included) that the thresholds are set for
    if isinstance(grey, np.ndarray):
        sampled = tmpl[a_idx, ::factor, ::factor]
        if factor > 1:  # decimate each frame once (a frame is one pair's a, another's b)
            templates = block_mean(tmpl, factor, only=a_idx)
            windows = block_mean(win, factor, only=b_idx)
        else:
            templates, windows = tmpl[a_idx], win[b_idx]
    else:
        templates, windows = xp.take(tmpl, a_idx, axis=0), xp.take(win, b_idx, axis=0)
        sampled = templates[:, ::factor, ::factor]
        if factor > 1:
            templates, windows = block_mean(templates, factor), block_mean(windows, factor)
    surf = match_surfaces(templates, windows, method=method)
    return surf, xp.std(sampled, axis=(1, 2)), texture_fraction(sampled, threshold=texture_std)


def block_mean(images, s: int, *, only=None):
    """(P, h // s, w // s) means of s x s blocks (the images' bottom / right remainders dropped).

    Args:
        images: (B, h, w) float32, numpy or any backend's array.
        s: block size, >= 1.
        only: numpy only: the indices of the images wanted (default all), in that order.
    """
    p, h, w = images.shape
    hs, ws = h // s, w // s
    if isinstance(images, np.ndarray):  # OpenCV's area resize is the block mean for whole factors
        pick = range(p) if only is None else only
        return np.stack([cv2.resize(images[i, :hs * s, :ws * s], (ws, hs), interpolation=cv2.INTER_AREA)
                         for i in pick])
    xp = array_namespace(images)
    blocks = xp.reshape(images[:, :hs * s, :ws * s], (p, hs, s, ws, s))
    return xp.mean(blocks, axis=(2, 4))


def perspective_bias(g: MatchGeometry, *, width: int, f_px: float, expected_dx: float) -> float:
    """Mean over the template's columns of the rotation shift, minus the shift at the centre."""
    if not f_px > 0:
        raise InputError(f"must be > 0, got {f_px!r}", key="f_px")
    cx = (width - 1) / 2.0
    alpha = math.atan(expected_dx / f_px)
    tan_t = (np.arange(g.tx, g.tx + g.tw) - cx) / f_px
    moved = f_px * np.tan(np.arctan(tan_t) + alpha) - f_px * tan_t
    return float(moved.mean() - f_px * math.tan(alpha))


def texture_fraction(images, *, threshold: float = 3.0, window: int | None = None):
    """(P,) fraction of each image whose local grey-level std (window x window) is >= threshold.

    Args:
        images: (P, h, w) float32 grey.
        threshold: local std that counts as texture, grey levels.
        window: box size in px (default about w / 10, odd, >= 9: W / 20 of a frame whose
            template is half its width).
    """
    import array_api_compat

    xp = array_namespace(images)
    p, h, w = images.shape
    if window is None:
        window = max(9, (w // 10) | 1)
    window = min(window, h, w)
    if array_api_compat.is_numpy_namespace(xp):  # OpenCV box filters, the valid part only
        r0, r1 = window // 2, window // 2 + h - window + 1
        c0, c1 = window // 2, window // 2 + w - window + 1
        # the images stacked into one tall image: one box filter each for all of them (the valid
        # parts never reach across an image boundary)
        imgs = np.asarray(images, np.float32)
        a = (imgs - imgs.mean(axis=(1, 2), keepdims=True)).reshape(p * h, w)
        m1 = cv2.blur(a, (window, window)).reshape(p, h, w)[:, r0:r1, c0:c1]
        m2 = cv2.blur(a * a, (window, window)).reshape(p, h, w)[:, r0:r1, c0:c1]
        return np.mean((m2 - m1 * m1) >= threshold * threshold, axis=(1, 2)).astype(np.float32)
    a = images - xp.mean(images, axis=(1, 2), keepdims=True)
    n = float(window * window)
    s1 = _box_sums(xp, a, window, window)
    s2 = _box_sums(xp, a * a, window, window)
    var = (s2 - s1 * s1 / n) / n
    return xp.mean(xp.astype(var >= threshold * threshold, xp.float32), axis=(1, 2))
