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

Backends: the same row analysis runs on the array namespace of ``frames`` (numpy, torch via
array-api-compat, jax.numpy). Only the horizontal opening is a per-backend primitive: OpenCV's
``morphologyEx`` on numpy (the rows of all frames as one tall image), ``kornia.morphology`` on
torch, ``lax.reduce_window`` on jax. For a flat min / max, OpenCV's replicated border equals
leaving the outside out (kornia's "geodesic" border, jax's identity padding), so all three agree
exactly on the scores; the row analysis is float32 everywhere. On jax the whole detection is one
jit-compiled function per (frame shape, options); it recompiles only for a new shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import functools

import cv2
import numpy as np

from lvlgpu.backend import array_device, array_namespace
from lvlgpu.errors import InputError

SATURATION_LEVEL = 250
SATURATED_MAX_STEP = 1.5  # detect_laser's max_step for rows whose stripe clips (see there)


@dataclass(frozen=True)
class LaserLine:
    """The laser's column in every row of a batch of frames.

    Arrays are of the namespace of the frames they were found in (numpy, torch, jax).

    Attributes:
        u: (B, H) float32 sub-pixel column of the stripe centre, NaN where no laser was found.
        strength: (B, H) float32 peak score (0-255 scale), 0 where nothing was found.
        width: (B, H) float32 width of the above-half-maximum run in pixels, 0 where none.
        saturated: (B, H) bool, the peak reached the sensor's clipping level.
    """

    u: object
    strength: object
    width: object
    saturated: object

    @property
    def found(self):
        """(B, H) bool: a laser point was found in the row (the namespace of ``u``)."""
        return ~_namespace(self.u).isnan(self.u)

    def to_numpy(self, to_numpy=np.asarray) -> "LaserLine":
        """The same line with host (numpy) arrays, copied by ``to_numpy``."""
        return LaserLine(*(np.asarray(to_numpy(a)) for a in (self.u, self.strength, self.width,
                                                               self.saturated)))


def default_max_width(width_px: int) -> int:
    """The widest stripe accepted, in pixels: W / 40, at least 8 (16 px at 648 px)."""
    return max(8, int(round(width_px / 40)))


def laser_columns(cx: float, width_px: int) -> int:
    """First column worth analysing for the stripe: a little left of the principal point.

    A point in front of the camera has D = h f / ppx > 0, so its stripe lies right of cx (the
    laser sheet is offset towards +u); left of it only laser-coloured objects and reflections can
    show, and they would triangulate behind the camera. Starting ``default_max_width`` pixels left
    of cx keeps the top-hat's window whole for the farthest stripes (D > h f / max_width) and
    halves the laser stage's work.
    """
    return max(0, min(width_px - 1, int(np.floor(cx)) + 1 - default_max_width(width_px)))


def sample_rows(height: int, n: int | None) -> np.ndarray:
    """(n,) int64 evenly spaced rows (the paper's points per frame), or all rows when n is None."""
    if n is None or n >= height:
        return np.arange(height)
    if n < 1:
        raise InputError(f"must be >= 1, got {n}", key="--points-per-frame")
    return np.unique(np.round(np.linspace(0, height - 1, n)).astype(np.int64))


def laser_score(frames, *, color: str = "green", max_width: int | None = None,
                other_weight: float = 0.5):
    """Per-pixel laser score of a batch of RGB frames.

    Args:
        frames: (B, H, W, 3) uint8 RGB (numpy, torch or jax).
        color: "green" or "red", the laser's colour.
        max_width: widest stripe in pixels (default :func:`default_max_width`).
        other_weight: weight of the other channels' top-hat subtracted from the laser channel's.

    Returns:
        score: (B, H, W) float32, 0-255 scale, large on the stripe.
        laser_channel: (B, H, W) uint8, the raw laser channel (for the saturation flag).
    """
    frames = _check_frames(frames)
    b, h, w, _ = frames.shape
    max_width = _check_options(color, max_width, w)
    xp = _namespace(frames)
    score, lum, _ = _scores(frames, color=color, max_width=max_width, other_weight=other_weight)
    return xp.reshape(xp.astype(score, xp.float32), (b, h, w)), xp.reshape(lum, (b, h, w))


def detect_laser(frames, *, color: str = "green", min_strength: float = 25.0,
                 max_width: int | None = None, other_weight: float = 1.0,
                 min_width: int = 1, max_step: float = 0.35, rows: np.ndarray | None = None,
                 subpixel: str = "auto") -> LaserLine:
    """Find the laser stripe's sub-pixel column in each row of each frame.

    Args:
        frames: (B, H, W, 3) uint8 RGB: numpy (OpenCV), torch (kornia) or jax (jit) array; the
            result's arrays are of the same namespace and device.
        color: "green" or "red".
        min_strength: smallest peak score (0-255) that counts as laser.
        max_width: widest above-half-maximum run ever accepted, pixels (wider: a laser-coloured
            object or a smeared line; the row gets no point). Default W / 40, at least 8.
            Within it, :func:`stripe_width_limit` adapts the limit to the batch's own stripe.
        min_width: narrowest run accepted, pixels.
        max_step: drop unsaturated rows where the scene's grey-level step across the stripe
            (between its flanks) exceeds this fraction of the stripe's amplitude: a texture edge
            under the stripe biases the centre there. Rows whose stripe clips, where the
            amplitude seen is less than the light's, are held to ``SATURATED_MAX_STEP`` (1.5).
        other_weight: see :func:`laser_score`.
        rows: (R,) rows to analyse (``sample_rows``); the others get NaN. Default all.
        subpixel: "auto" (Gaussian fit on unsaturated peaks up to 4 px wide, centre of mass
            otherwise), "gauss" or "centroid".

    Returns:
        LaserLine with (B, H) arrays. All-zero frames (the padding of a short last chunk) find
        nothing and do not change the other frames' result.
    """
    frames = _check_frames(frames)
    if subpixel not in ("auto", "gauss", "centroid"):
        raise InputError(f"must be auto, gauss or centroid, got {subpixel!r}", key="subpixel")
    b, h, w, _ = frames.shape
    max_width = _check_options(color, max_width, w)
    if rows is not None:
        rows = np.asarray(rows, dtype=np.int64)
        if rows.ndim != 1 or (rows.size and (rows.min() < 0 or rows.max() >= h)):
            raise InputError(f"must be 1-D row indices in 0..{h - 1}", key="rows")
        rows = tuple(int(r) for r in rows)
    opts = dict(color=color, min_strength=float(min_strength), max_width=int(max_width),
                other_weight=float(other_weight), min_width=int(min_width),
                max_step=float(max_step), rows=rows, subpixel=subpixel)
    if _kind(frames) == "jax":
        out = _jax_detect(tuple(sorted(opts.items())))(frames)
    else:
        out = _detect(frames, **opts)
    return LaserLine(*out)


def stripe_width_limit(width: np.ndarray, strength: np.ndarray, *, max_width: int,
                       min_width: int = 2) -> float:
    """Widest run accepted in this batch: twice the stripe's own width plus one pixel.

    The stripe's width is the median width of the stronger half of the detections (the laser's
    optics give every row nearly the same profile, while texture blobs that pass the colour test
    are wider). Clamped to [min_width + 1, max_width]; ``max_width`` when nothing was found.
    """
    width = np.asarray(width, np.float32)
    strength = np.asarray(strength, np.float32)
    return float(_width_limit(np, width, strength, max_width=max_width, min_width=min_width))


# -- internals --------------------------------------------------------------------------------

def _namespace(x):
    return array_namespace(x)


def _kind(x) -> str:
    if isinstance(x, np.ndarray):
        return "numpy"
    mod = type(x).__module__
    if mod.startswith("torch"):
        return "torch"
    if mod.startswith("jax"):
        return "jax"
    raise InputError(f"must be a numpy, torch or jax array, got {type(x).__name__}", key="frames")


def _check_frames(frames):
    if isinstance(frames, (list, tuple)) or not hasattr(frames, "shape"):
        frames = np.asarray(frames)
    _kind(frames)
    if frames.ndim == 3:
        frames = frames[None]
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise InputError(f"must be (B, H, W, 3) RGB, got shape {tuple(frames.shape)}", key="frames")
    if not str(frames.dtype).endswith("uint8"):
        raise InputError(f"must be uint8, got {frames.dtype}", key="frames")
    return frames


def _check_options(color, max_width, width_px) -> int:
    if color not in ("green", "red"):
        raise InputError(f"must be green or red, got {color!r}", key="laser.color")
    if max_width is None:
        max_width = default_max_width(width_px)
    if max_width < 1:
        raise InputError(f"must be >= 1, got {max_width}", key="max_width")
    return int(max_width)


def _index_dtype(xp):
    import array_api_compat

    return xp.int32 if array_api_compat.is_jax_namespace(xp) else xp.int64


def _detect(frames, *, color, min_strength, max_width, other_weight, min_width, max_step, rows,
            subpixel):
    """detect_laser's body on any namespace: (u, strength, width, saturated), each (B, H)."""
    xp = _namespace(frames)
    b, h, w, _ = frames.shape
    if rows is not None:
        sel = xp.asarray(np.asarray(rows, np.int64), device=array_device(frames))
        frames = xp.take(frames, xp.astype(sel, _index_dtype(xp)), axis=1)
    r = frames.shape[1]
    score, lum, prof = _scores(frames, color=color, max_width=max_width, other_weight=other_weight,
                               clamp=min_strength > 0)  # a clamped score finds the same peaks
    u, strength, width, saturated = _row_peaks(xp, score, lum, prof, min_strength=min_strength,
                                               max_width=max_width, subpixel=subpixel,
                                               max_step=max_step)
    limit = _width_limit(xp, width, strength, max_width=max_width, min_width=min_width)
    # a slanted stripe covers its own width plus its travel across the row: the table top's
    # stripe runs 2-3 px a row (issue 30)
    spacing = 1.0 if rows is None else float(np.median(np.diff(rows))) if len(rows) > 1 else 1.0
    slope = _row_travel(xp, xp.reshape(u, (b, r)), spacing)
    bad = (width > xp.minimum(limit + xp.reshape(slope, (-1,)), float(max_width))) | (width < min_width)
    out = [xp.where(bad, float("nan"), u), xp.where(bad, 0.0, strength), xp.where(bad, 0.0, width),
           saturated & ~bad]
    out = [xp.reshape(a, (b, r)) for a in out]
    if rows is not None:
        pos = np.full(h, -1, np.int64)
        pos[np.asarray(rows)] = np.arange(r)
        has = xp.asarray(pos >= 0, device=array_device(u))[None, :]
        back = xp.asarray(np.maximum(pos, 0), device=array_device(u))
        back = xp.astype(back, _index_dtype(xp))
        fills = (float("nan"), 0.0, 0.0, False)
        out = [xp.where(has, xp.take(a, back, axis=1), fill) for a, fill in zip(out, fills)]
    return tuple(out)


@functools.lru_cache(maxsize=32)
def _jax_detect(opts: tuple):
    """The jit-compiled detection for one set of options (jax caches one program per shape)."""
    import jax

    return jax.jit(functools.partial(_detect, **dict(opts)))


def _scores(frames, *, color, max_width, other_weight, clamp=False):
    """(score (N, W), laser channel (N, W) uint8, its top-hat (N, W)) over N = B H rows.

    On numpy the top-hat is uint8 and the score int16 when ``other_weight`` is 1 (float32
    otherwise); elsewhere both are float32. The values are the same integers on every backend.
    ``clamp`` (numpy, ``other_weight`` 1): the score as uint8, negative scores as 0. The row
    analysis finds the same points either way: a row's peak must reach ``min_strength`` > 0.
    """
    xp = _namespace(frames)
    b, h, w, _ = frames.shape
    li, (o1, o2) = (1, (0, 2)) if color == "green" else (0, (1, 2))
    kind = _kind(frames)
    if kind == "numpy":  # rows of all frames stacked: a horizontal kernel never mixes rows
        flat = _rows_view(frames)
        lum = cv2.extractChannel(flat, li)
        oth = cv2.max(cv2.extractChannel(flat, o1), cv2.extractChannel(flat, o2))
        top_l, top_o = _tophat_rows_opencv(lum, max_width), _tophat_rows_opencv(oth, max_width)
        # a clipped laser channel: the other channels bleed up there, so the score is top_l alone
        top_o = cv2.bitwise_and(top_o, cv2.compare(lum, SATURATION_LEVEL, cv2.CMP_LT))
        if other_weight == 1.0 and clamp:  # detection: scores < 0 never make a point
            score = cv2.subtract(top_l, top_o)  # uint8, saturating at 0
        elif other_weight == 1.0:  # exact in int16, half the bytes of float32
            score = cv2.subtract(top_l, top_o, dtype=cv2.CV_16S)
        else:
            score = cv2.addWeighted(top_l, 1.0, top_o, -float(other_weight), 0.0, dtype=cv2.CV_32F)
        return score, lum, top_l
    flat = xp.reshape(frames, (b * h, w, 3))
    lum = flat[..., li]
    oth = xp.maximum(flat[..., o1], flat[..., o2])
    if kind == "torch":
        top_l, top_o = _tophat_torch(xp.stack([lum, oth]), max_width)
    else:
        top_l, top_o = _tophat_jax(xp.stack([lum, oth]), max_width)
    clipped = lum >= SATURATION_LEVEL
    score = xp.where(clipped, top_l, top_l - float(other_weight) * top_o)
    return score, lum, top_l


def _rows_view(frames: np.ndarray) -> np.ndarray:
    """(B, H, W, 3) -> (B H, W, 3) without a copy where the strides allow (a column crop of
    whole frames does: OpenCV takes rows at any stride)."""
    b, h, w, _ = frames.shape
    if frames.strides[2:] == (3, 1) and frames.strides[0] == h * frames.strides[1]:
        return np.lib.stride_tricks.as_strided(frames, (b * h, w, 3), (frames.strides[1], 3, 1))
    return np.ascontiguousarray(frames).reshape(b * h, w, 3)


def _tophat_rows_opencv(img: np.ndarray, r: int) -> np.ndarray:
    """White top-hat of each row of (N, W) uint8 over a window of 2 r + 1, replicated border.

    OpenCV's column filters vectorise across a whole row, its row filters only across the
    window: on the transposed image the same top-hat is about 2.5x faster (transposes included).
    """
    kernel = np.ones((2 * r + 1, 1), np.uint8)
    t = cv2.morphologyEx(cv2.transpose(img), cv2.MORPH_TOPHAT, kernel, borderType=cv2.BORDER_REPLICATE)
    return cv2.transpose(t)


def _tophat_torch(imgs, r):
    """(2, N, W) uint8 -> white top-hats (float32), window 2 r + 1, on torch.

    kornia 0.9's ``morphology.top_hat`` (any engine) and ``max_pool2d`` take seconds per chunk
    on CPU for a 1 x 33 window; the doubling opening of :func:`window_extreme` needs 6 min / max
    passes per direction and equals kornia's geodesic top-hat exactly (tested).
    """
    xp = _namespace(imgs)
    return _tophat_xp(xp, imgs, r)


def _tophat_jax(imgs, r):
    """(2, N, W) uint8 -> white top-hats (float32), window 2 r + 1, on jax.

    Equal to the opening by ``lax.reduce_window`` (tested), which XLA's CPU backend runs as a
    naive window loop (2 r + 1 comparisons a pixel); the doubling needs about log2(2 r + 1).
    """
    import jax.numpy as jnp

    return _tophat_xp(jnp, imgs, r)


def _tophat_xp(xp, imgs, r):
    opened = window_extreme(window_extreme(imgs, 2 * r + 1, op="min"), 2 * r + 1, op="max")
    top = xp.astype(imgs - opened, xp.float32)
    return top[0], top[1]


def window_extreme(x, n: int, *, op: str):
    """Running min or max over a centred window of n (odd) along the last axis, any namespace.

    Pixels outside the array are left out of the window (OpenCV's replicated border, kornia's
    geodesic one). By doubling: m_1 = x, m_2j[i] = op(m_j[i], m_j[i + j]), then the window
    [i - n//2, i + n//2] is op(m_p[i - n//2], m_p[i + n//2 - p + 1]) with p the largest power
    of two <= n. No in-place updates (jax).

    Args:
        x: (..., W) uint8 or float array.
        n: window length, odd, >= 1.
        op: "min" or "max".

    Returns:
        (..., W) array of x's dtype.
    """
    if n < 1 or n % 2 != 1:
        raise InputError(f"must be odd and >= 1, got {n}", key="n")
    if op not in ("min", "max"):
        raise InputError(f"must be min or max, got {op!r}", key="op")
    xp = _namespace(x)
    fn = xp.minimum if op == "min" else xp.maximum
    if "int" in str(x.dtype):
        info = xp.iinfo(x.dtype)
        ident = info.max if op == "min" else info.min
    else:
        ident = float("inf") if op == "min" else -float("inf")
    r = n // 2
    p = 1 << (n.bit_length() - 1)
    pad = xp.full(x.shape[:-1] + (r,), ident, dtype=x.dtype, device=array_device(x))
    m = xp.concat([pad, x, pad], axis=-1)  # (..., W + 2 r); m_j[i] covers [i, i + j)
    j = 1
    while j < p:  # each step drops the j entries whose window would leave the padded row
        m = fn(m[..., :-j], m[..., j:])
        j *= 2
    w = x.shape[-1]
    return fn(m[..., :w], m[..., n - p:n - p + w])


def _take(xp, a, idx):
    """a[i, idx[i, j]] for every i, j."""
    if isinstance(a, np.ndarray) and a.flags.c_contiguous:  # flat indexing: 2x take_along_axis
        n, w = a.shape
        return a.reshape(-1)[idx + (np.arange(n) * w)[:, None]]
    return xp.take_along_axis(a, idx, axis=1)


def _width_limit(xp, width, strength, *, max_width: int, min_width: int):
    """:func:`stripe_width_limit` on any namespace, as a 0-d float32 array."""
    width = xp.reshape(width, (-1,))
    strength = xp.reshape(strength, (-1,))
    found = (width >= min_width) & (width <= max_width) & (strength > 0)
    med_s = _masked_median(xp, strength, found)
    ref = _masked_median(xp, width, found & (strength >= med_s))
    lim = xp.minimum(xp.maximum(2.0 * ref + 1.0, float(min_width + 1)), float(max_width))
    n = xp.sum(xp.astype(found, xp.int32))
    return xp.where(n < 8, float(max_width), lim)


def _row_travel(xp, u, spacing: float):
    """(B, R) float32: how far the stripe moves across u per image row at each row: a stripe
    slanted by s px a row is s px wider in its row than upright. ``spacing``: image rows between
    analysed rows.

    From the rows above and below: the larger move where both hold a peak and agree within
    1 px a row (a straight slant), the smaller where they disagree (a bend, or a jump onto
    another surface: a row there whose run straddles both has a centre of mass between them,
    0.3 mm RMS off the simulated table top, issue 30), 0 where either holds none."""
    f32 = xp.float32
    d = xp.astype(xp.abs(u[:, 1:] - u[:, :-1]) / float(spacing), f32)
    has = ~xp.isnan(d)
    d = xp.where(has, d, 0.0)
    no = xp.zeros((u.shape[0], 1), dtype=xp.bool, device=array_device(u))
    zero = xp.zeros((u.shape[0], 1), dtype=f32, device=array_device(u))
    up, down = xp.concat([zero, d], axis=1), xp.concat([d, zero], axis=1)
    both = xp.concat([no, has], axis=1) & xp.concat([has, no], axis=1)
    agree = xp.abs(up - down) <= 1.0
    return xp.where(both, xp.where(agree, xp.maximum(up, down), xp.minimum(up, down)), 0.0)


def _masked_median(xp, values, mask):
    """Median of ``values[mask]`` (mean of the two middle ones), inf when the mask is empty."""
    idt = _index_dtype(xp)
    n = xp.astype(xp.sum(xp.astype(mask, xp.int32)), idt)
    srt = xp.sort(xp.where(mask, values, float("inf")))
    last = values.shape[0] - 1
    pick = xp.clip(xp.stack([(n - 1) // 2, n // 2]), 0, last)
    two = xp.take(srt, xp.astype(pick, idt), axis=0)
    return (two[0] + two[1]) / 2


NARROW_HALF_WIDTH = 12  # numpy: rows are first analysed within +-12 px of their peak


def _row_peaks(xp, s, lum, prof, *, min_strength: float, max_width: int, subpixel: str,
               max_step: float):
    """Strongest narrow peak per row: (u, strength, width, saturated), each (N,).

    ``s`` (N, W) finds the peak (colour-gated); ``prof`` (the laser channel's top-hat, with less
    noise than the score) gives its half-maximum run and sub-pixel centre. float32 throughout.

    The run analysis looks at +-(max_width + 1) px around the peak. On numpy, where rows can be
    picked out, it first runs within +-NARROW_HALF_WIDTH px and again with the whole window only
    for the rows whose run or flanks reach that narrow window's edge: the others see the very
    same pixels either way (their centres agree to float32 rounding of the sums, < 1e-4 px). At
    2590 px wide frames the whole window is 133 px, a stripe about 10: a third of the time.
    """
    f32 = xp.float32
    n, w = s.shape
    idt = _index_dtype(xp)
    dev = array_device(s)
    c0 = xp.astype(xp.argmax(s, axis=1), idt)
    peak = xp.astype(_take(xp, s, c0[:, None])[:, 0], f32)
    near = xp.clip(c0[:, None] + xp.arange(-2, 3, dtype=idt, device=dev)[None, :], 0, w - 1)
    j = xp.astype(xp.argmax(_take(xp, prof, near), axis=1), idt)  # the profile's own top nearby
    c0 = _take(xp, near, j[:, None])[:, 0]
    kw = dict(min_strength=min_strength, max_width=max_width, subpixel=subpixel, max_step=max_step)
    m = max_width + 1
    if not isinstance(s, np.ndarray) or m <= NARROW_HALF_WIDTH + 2:
        return _run_analysis(xp, lum, prof, c0, peak, m=m, **kw)[:4]
    *out, edge = _run_analysis(xp, lum, prof, c0, peak, m=NARROW_HALF_WIDTH, **kw)
    redo = np.flatnonzero(edge & (peak >= min_strength))
    if redo.size:
        full = _run_analysis(xp, lum[redo], prof[redo], c0[redo], peak[redo], m=m, **kw)[:4]
        for a, b in zip(out, full):
            a[redo] = b
    return tuple(out)


def _run_analysis(xp, lum, prof, c0, peak, *, m: int, min_strength: float, max_width: int,
                  subpixel: str, max_step: float):
    """The half-maximum run around each row's peak c0 within +-m px: (u, strength, width,
    saturated, edge), each (N,); ``edge``: the run or its flanks reach the window's edge, so a
    wider window could see more."""
    f32 = xp.float32
    n, w = prof.shape
    idt = _index_dtype(xp)
    dev = array_device(prof)
    # a window of +-m around the peak; a run touching its ends is too wide (at m = max_width + 1)
    k = xp.arange(2 * m + 1, dtype=idt, device=dev)
    idx = c0[:, None] + (k[None, :] - m)
    inside = (idx >= 0) & (idx < w)
    idx_c = xp.clip(idx, 0, w - 1)
    win = xp.where(inside, xp.astype(_take(xp, prof, idx_c), f32), -float("inf"))
    lwin = xp.where(inside, xp.astype(_take(xp, lum, idx_c), f32), 0.0)
    half = 0.5 * win[:, m]
    above = win >= half[:, None]
    below = ~above
    left = xp.max(xp.where(below & (k <= m)[None, :], k[None, :], -1), axis=1)  # last below, left
    right = xp.min(xp.where(below & (k >= m)[None, :], k[None, :], 2 * m + 1), axis=1)
    run = (k[None, :] > left[:, None]) & (k[None, :] < right[:, None])
    width = xp.astype(right - left - 1, f32)

    def at(a, i):
        return _take(xp, a, xp.clip(i, 0, 2 * m)[:, None])[:, 0]

    touches = (left < 0) | (right > 2 * m) | ~at(inside, left) | ~at(inside, right)
    ok = (peak >= min_strength) & (width <= max_width) & ~touches
    saturated = xp.any((lwin >= SATURATION_LEVEL) & run, axis=1)

    # the scene under the stripe as a ramp between the run's outer flanks (one pixel beyond the
    # half-maximum crossings): a texture edge under the stripe would otherwise pull the centre
    fa, fb = xp.clip(left - 1, 0, 2 * m), xp.clip(right + 1, 0, 2 * m)
    fa2, fb2 = xp.clip(fa - 1, 0, 2 * m), xp.clip(fb + 1, 0, 2 * m)
    la = 0.5 * (at(lwin, fa) + at(lwin, fa2))  # two pixels each side: less noise
    lb = 0.5 * (at(lwin, fb) + at(lwin, fb2))
    faf = xp.astype(fa, f32) - 0.5
    span = xp.maximum(xp.astype(fb, f32) + 0.5 - faf, 1.0)
    kf = xp.astype(k, f32)
    ramp = la[:, None] + (lb - la)[:, None] * ((kf[None, :] - faf[:, None]) / span[:, None])
    flanks_ok = (left >= 2) & (right <= 2 * m - 2) & at(inside, fa2) & at(inside, fb2)
    win = xp.where(flanks_ok[:, None], lwin - ramp, win)
    step = xp.abs(la - lb) / xp.maximum(win[:, m], 1.0)  # scene step across the stripe / amplitude
    half = 0.5 * win[:, m]
    wts = xp.where(run, xp.maximum(win - half[:, None], 0.0), 0.0)
    tot = xp.sum(wts, axis=1)
    centroid = xp.where(tot > 0, xp.sum(wts * (kf - m)[None, :], axis=1)
                        / xp.where(tot > 0, tot, 1.0), float("nan"))
    a = xp.log(xp.maximum(win[:, m - 1], 1e-3))
    c = xp.log(xp.maximum(win[:, m], 1e-3))
    d = xp.log(xp.maximum(win[:, m + 1], 1e-3))
    den = a - 2 * c + d
    gauss = xp.where(den < 0, 0.5 * (a - d) / xp.where(den < 0, den, -1.0), 0.0)
    gauss = xp.clip(gauss, -0.5, 0.5)
    if subpixel == "gauss":
        off = gauss
    elif subpixel == "centroid":
        off = centroid
    else:
        off = xp.where(~saturated & (width <= 4), gauss, centroid)
    # a clipped stripe's amplitude is understated, so its step is held to a looser limit; exempt
    # altogether, the stripe on a marker's black-white cell edges kept rows 0.2-0.4 mm off the
    # simulated table top (issue 30)
    ok = ok & (step <= xp.where(saturated, SATURATED_MAX_STEP, max_step))
    u = xp.where(ok, xp.astype(c0, f32) + off, float("nan"))
    edge = (left < 2) | (right > 2 * m - 2)
    return (u, xp.where(ok, peak, 0.0), xp.where(ok, width, 0.0), saturated & ok, edge)
