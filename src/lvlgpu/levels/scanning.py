"""3D level scanning: the number of points per level along an axis, and its peaks.

For a scanning axis and a level size dL (``step_m``) the levelled points q = R(h, v) p are
counted per level [e_k, e_k + dL), with edges at integer multiples of dL. A plane perpendicular
to the axis is a peak of that histogram: it holds many more points than the levels beside it
(which see only the planes crossing it). Each peak is reported as a :class:`Level`: the mean
coordinate of its points, the thickness of the bins it spans and their point count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lvlgpu.backend import Padded, get_backend
from lvlgpu.errors import InputError
from lvlgpu.levels.image import AXIS_INDEX, _positive, check_axis
from lvlgpu.levels.image import level_frame
from lvlgpu.levels.rotation import _check_rotation


@dataclass(frozen=True)
class Level:
    """A peak of the level histogram: a plane candidate perpendicular to ``axis``.

    Attributes:
        axis: scanning axis of the levelled frame.
        level_m: mean coordinate of the peak's points along ``axis``, metres.
        thickness_m: extent of the peak's bins (a multiple of the step), metres.
        points: points in those bins.
        rotation_deg: (h, v) of R(h, v) applied before levelling, degrees (the nearest R(h, v)
            where ``rotation`` is set).
        rotation: the (3, 3) levelling rotation as a tuple of rows, where R(h, v) cannot express
            it; None otherwise.
    """

    axis: str
    level_m: float
    thickness_m: float
    points: int
    rotation_deg: tuple[float, float] = (0.0, 0.0)
    rotation: tuple | None = None


def _axis_coords(bk, points, axis: str, rmat):
    xp = bk.xp
    pts = bk.asarray(points)
    if len(pts.shape) != 2 or pts.shape[1] != 3:
        raise InputError(f"must have shape (N, 3), got {tuple(pts.shape)}", key="points")
    k = AXIS_INDEX[axis]
    if rmat is None:
        c = xp.astype(pts[:, k], xp.float64)
    else:
        row = bk.asarray(rmat[k], np.float64)
        c = (pts if pts.dtype == xp.float64 else xp.astype(pts, xp.float64)) @ row
    return xp.take(c, xp.nonzero(xp.isfinite(c))[0])


SUM_BITS = 21  # a point's offset from its bin's edge in fixed point: |q| <= 2**21


def histogram_bins(lo: float, hi: float, step_m: float, *, from_minimum: bool = False):
    """(anchor, first, n_bins, edges, bits) of the level histogram of coordinates in [lo, hi]:
    edges at integer multiples of step_m, or (``from_minimum``) at lo plus multiples of it; bits
    of the exact bin sums (:func:`bin_sums`)."""
    anchor = lo if from_minimum else 0.0
    first = 0 if from_minimum else math.floor(lo / step_m)
    n_bins = int(math.floor((hi - anchor) / step_m)) - first + 1
    edges = anchor + (first + np.arange(n_bins + 1)) * step_m
    bits = int(min(60, SUM_BITS - math.ceil(math.log2(2.0 * step_m))))
    return anchor, first, n_bins, edges, bits


def bin_sums(bk, c, anchor: float, first: int, n_bins: int, step_m: float, edges: np.ndarray, bits: int):
    """Counts and exact coordinate sums per level of coordinates ``c`` (a backend array).

    A point's offset from its level's lower edge is taken in fixed point, q = round((c - edge)
    * 2**bits), |q| <= 2**21 (the offset is under two steps), so float64 sums of up to 2**31 of
    them are exact integers: the sums, and the levels' means, do not depend on the order of the
    additions (chunks, a cluster's reduction, a GPU). The coordinate sum of level k is
    ``counts[k] * edges[k] + sums_q[k] * 2**-bits`` (:func:`level_sums`).

    Returns:
        counts (L,) int64 and sums_q (L,) float64 (integers), host numpy.
    """
    xp = bk.xp
    idx = xp.clip(xp.astype(xp.floor((c - anchor) / step_m), xp.int64) - first, 0, n_bins - 1)
    counts = bk.to_numpy(bk.bincount(idx, n_bins)).astype(np.int64)
    e = xp.take(bk.asarray(edges, np.float64), idx)
    q = xp.round((c - e) * (2.0 ** bits))
    sums_q = bk.to_numpy(bk.scatter_add(idx, q, n_bins)).astype(np.float64)
    return counts, sums_q


def level_sums(counts: np.ndarray, sums_q: np.ndarray, edges: np.ndarray, bits: int) -> np.ndarray:
    """(L,) coordinate sum of each level from :func:`bin_sums`' exact parts."""
    return counts * edges[:-1] + sums_q * (2.0 ** -bits)


def _histogram(bk, c, step_m: float, with_sums: bool, *, from_minimum: bool = False):
    """Counts (and coordinate sums) per level; edges at integer multiples of step_m, or (with
    ``from_minimum``) at the minimum coordinate plus multiples of it."""
    xp = bk.xp
    if int(c.shape[0]) == 0:
        raise InputError("no finite points", key="points")
    lo = float(xp.min(c))
    anchor, first, n_bins, edges, bits = histogram_bins(lo, float(xp.max(c)), step_m, from_minimum=from_minimum)
    if not with_sums:
        idx = xp.clip(xp.astype(xp.floor((c - anchor) / step_m), xp.int64) - first, 0, n_bins - 1)
        return bk.to_numpy(bk.bincount(idx, n_bins)).astype(np.int64), edges, None
    counts, sums_q = bin_sums(bk, c, anchor, first, n_bins, step_m, edges, bits)
    return counts, edges, level_sums(counts, sums_q, edges, bits)


def _padded_histogram(bk, column, step_m: float):
    """(finite points, (counts, edges, sums)) of a :class:`Padded` column on jax, as
    :func:`_histogram` gives them with ``from_minimum`` (the same bins and exact sums)."""
    from lvlgpu.levels.jax_slabs import histogram

    got = histogram(bk, column, step_m, lambda lo, hi: histogram_bins(lo, hi, step_m, from_minimum=True))
    if got is None:
        raise InputError("no finite points", key="points")
    n, counts, sums_q, (_, _, _, edges, bits) = got
    return n, (counts, edges, level_sums(counts, sums_q, edges, bits))


def _run(bk, fn, *args):
    if bk.name == "jax":
        import jax

        with jax.enable_x64(True):
            return fn(*args)
    return fn(*args)


def level_histogram(points, *, axis: str, step_m: float, rotation_deg=(0.0, 0.0), rotation=None,
                    backend: str = "numpy", device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Points per level along an axis (scatter-count).

    Args:
        points: (N, 3) metres; non-finite rows are skipped.
        axis: "x", "y" or "z" of the levelled frame.
        step_m: level size dL, metres; edges are integer multiples of it.
        rotation_deg: (h, v) applied before levelling, degrees.
        rotation: optional (3, 3) levelling rotation, q = R p (wins over ``rotation_deg``).
        backend, device: where to count.

    Returns:
        counts (L,) int64 and edges (L + 1,) float64 metres; level k is [edges[k], edges[k+1]).
    """
    axis = check_axis(axis)
    step_m = _positive(step_m, "step_m")
    bk = get_backend(backend, device)
    rmat = level_frame(rotation_deg, rotation)[2]

    def go():
        c = _axis_coords(bk, points, axis, rmat)
        counts, edges, _ = _histogram(bk, c, step_m, False)
        return counts, edges

    return _run(bk, go)


BACKGROUND_STEPS = 25  # the background's window each side, in level steps (0.5 m at 2 cm)
SEPARATION_STEPS = 5  # peaks closer than this many level steps are one (0.1 m at 2 cm)


def find_levels(points, *, axis: str, step_m: float = 0.02, min_points: int | None = None,
                min_fraction: float = 0.001, prominence: float = 1.2, significance: float = 6.0,
                background_m: float | None = None,
                min_separation_m: float | None = None, rotation_deg=(0.0, 0.0), rotation=None,
                backend: str = "numpy", device: str = "cpu", coordinate=None) -> list[Level]:
    """Peaks of the level histogram: plane candidates perpendicular to ``axis``.

    Peaks are sought in the counts of adjacent pairs of levels (a plane on a level edge splits
    over two). A pair is a peak when it is the largest within ``min_separation_m`` and rises above
    the background b (the median pair count within ``background_m`` each side) by at least ``min_points``
    (default: ``min_fraction`` of the finite points, at least 20) and by ``significance``
    standard deviations of a Poisson background (sqrt b), to at least ``prominence`` times b.
    The peak grows over neighbouring bins while they stay above half its height over the
    background; its level is the mean coordinate of the points in those bins.

    Scale-free by default: ``background_m`` and ``min_separation_m`` left None are
    :data:`BACKGROUND_STEPS` and :data:`SEPARATION_STEPS` level steps (0.5 m and 0.1 m at the
    default 2 cm step, which is 0.4 qD: LevelSettings), so a cloud shrunk with its step finds
    the same peaks.

    Args:
        points: (N, 3) metres.
        axis: "x", "y" or "z" of the levelled frame.
        step_m: level size dL, metres.
        min_points, min_fraction, prominence, significance, background_m, min_separation_m:
            the peak criteria above.
        rotation_deg: (h, v) applied before levelling, degrees (recorded in each Level).
        rotation: optional (3, 3) levelling rotation, q = R p (wins over ``rotation_deg``).
        backend, device: where to count.
        coordinate: optional (N,) float64 backend array, the points' levelled coordinate along
            ``axis`` already computed (:meth:`LevelledCloud.coordinate`); ``points`` is then unused.

    Returns:
        Levels sorted by level_m.
    """
    axis = check_axis(axis)
    step_m = _positive(step_m, "step_m")
    _check_rotation(rotation_deg)
    rmat = level_frame(rotation_deg, rotation)[2]
    bk = get_backend(backend, device)

    def go():
        if isinstance(coordinate, Padded):  # jax: masked, on bucketed shapes (no compile per cloud)
            return _padded_histogram(bk, coordinate, step_m)
        if coordinate is None:
            c = _axis_coords(bk, points, axis, rmat)
        else:  # the caller's levelled coordinate along this axis (no second pass over the points)
            c = bk.xp.take(coordinate, bk.xp.nonzero(bk.xp.isfinite(coordinate))[0])
        # levels from the cloud's lowest point, not from the frame's origin: a moved cloud gets
        # the same levels (a plane's slab does not depend on where the origin happens to be)
        return int(c.shape[0]), _histogram(bk, c, step_m, True, from_minimum=True)

    n, (counts, edges, sums) = _run(bk, go)
    return levels_of_histogram(counts, edges, sums, points=n, axis=axis, step_m=step_m, min_points=min_points,
                               min_fraction=min_fraction, prominence=prominence, significance=significance,
                               background_m=background_m, min_separation_m=min_separation_m,
                               rotation_deg=rotation_deg, rotation=rotation)


def levels_of_histogram(counts, edges, sums, *, points: int, axis: str, step_m: float, min_points: int | None = None,
                        min_fraction: float = 0.001, prominence: float = 1.2, significance: float = 6.0,
                        background_m: float | None = None, min_separation_m: float | None = None,
                        rotation_deg=(0.0, 0.0),
                        rotation=None) -> list[Level]:
    """:func:`find_levels`' peaks of a histogram already counted (out of core: summed over chunks).

    Args:
        counts, edges, sums: (L,) counts, (L + 1,) edges and (L,) coordinate sums per level
            (:func:`histogram_bins`, :func:`bin_sums`, :func:`level_sums`).
        points: the finite points counted.
        the others: as for :func:`find_levels`.
    """
    axis = check_axis(axis)
    step_m = _positive(step_m, "step_m")
    prominence = _positive(prominence, "prominence")
    significance = _positive(significance, "significance")
    bg_bins, sep_bins = BACKGROUND_STEPS, SEPARATION_STEPS
    if background_m is not None:
        bg_bins = max(2, int(round(_positive(background_m, "background_m") / step_m)))
    if min_separation_m is not None:
        sep_bins = max(1, int(round(_positive(min_separation_m, "min_separation_m") / step_m)))
    (h, v), matrix, _ = level_frame(rotation_deg, rotation)
    if min_points is None:
        min_points = max(20, int(math.ceil(min_fraction * points)))
    return _peaks(counts, edges, sums, axis=axis, step_m=step_m, min_points=int(min_points),
                  prominence=prominence, significance=significance, bg_bins=bg_bins, sep_bins=sep_bins,
                  rotation=(h, v),
                  matrix=None if matrix is None else tuple(tuple(float(x) for x in row) for row in matrix))


def _sliding(counts: np.ndarray, half: int, fn) -> np.ndarray:
    pad = np.pad(counts.astype(np.float64), half, mode="constant", constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)
    return fn(win, axis=1)


def _peaks(counts, edges, sums, *, axis, step_m, min_points, prominence, significance, bg_bins, sep_bins,
           rotation, matrix=None):
    # a plane on a bin edge splits over two bins: detect peaks on the sums of adjacent pairs
    pair = counts[:-1] + counts[1:] if len(counts) > 1 else counts.copy()
    local_max = _sliding(pair, sep_bins, np.nanmax)
    background = np.maximum(_sliding(pair, bg_bins, np.nanmedian), 1.0)
    excess = pair - background
    cand = np.flatnonzero((pair >= local_max) & (excess >= min_points) & (pair >= prominence * background)
                          & (excess >= significance * np.sqrt(background)))
    levels = []
    taken = np.zeros(len(counts), bool)
    for k in cand[np.argsort(-pair[cand], kind="stable")]:  # a handful of peaks, not points
        if taken[max(0, k - sep_bins):k + sep_bins + 2].any():
            continue
        bin_bg = background[k] / 2.0
        top = k + 1 if len(counts) > 1 and counts[k + 1] > counts[k] else k
        half = bin_bg + 0.5 * (counts[top] - bin_bg)
        lo = hi = top
        while lo > 0 and counts[lo - 1] >= half and not taken[lo - 1]:
            lo -= 1
        while hi < len(counts) - 1 and counts[hi + 1] >= half and not taken[hi + 1]:
            hi += 1
        taken[lo:hi + 1] = True
        pts = int(counts[lo:hi + 1].sum())
        levels.append(Level(axis, float(sums[lo:hi + 1].sum() / pts), float((hi - lo + 1) * step_m), pts,
                            rotation, matrix))
    return sorted(levels, key=lambda lv: lv.level_m)


def scan_levels(points, *, step_m: float = 0.02, rotation_deg=(0.0, 0.0), rotation=None,
                **options) -> dict[str, list[Level]]:
    """:func:`find_levels` along x, y and z (the 3D level scanning); options as there."""
    return {axis: find_levels(points, axis=axis, step_m=step_m, rotation_deg=rotation_deg, rotation=rotation,
                              **options)
            for axis in ("x", "y", "z")}
