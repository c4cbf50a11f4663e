"""One level image of a large cloud on numpy: in chunks, on every core, bit-identical to the contract.

:func:`lvlgpu.levels.image.level_image` on numpy comes here. The whole-cloud path converted and
gathered every slab coordinate to float64 at once (three N-long float64 columns, N-long index
arrays, the colours gathered): for a 10 M-point slab about 1.8 times the memory of a plain
``np.fromfile`` + ``np.bincount`` script, and slower. Here the points are taken in chunks of
``CHUNK_POINTS`` rows of the caller's arrays (strided views of a PLY's records stay views):

1. per chunk, on a thread pool: the slab mask and the extent of the slab's image coordinates;
2. the origin and size from those extents (eq. 1, 5);
3. per chunk, on the pool: cell indices, point counts, exact integer depth sums (the fixed-point
   depths of :func:`lvlgpu.levels.image.quantise_depth`) and exact integer colour sums (packed
   bincounts); the main thread adds them up. Every sum is exact, so the images equal the
   whole-slab path (:func:`lvlgpu.levels.image._rasterise`) bit for bit, in any chunking.

The numpy kernels (compare, floor, divide, cast) release the GIL, so two cores share the work;
memory beyond the input is a few chunks' temporaries, whatever N.
"""

from __future__ import annotations

import collections
import concurrent.futures
import math
import os

import numpy as np

from lvlgpu.levels.cells import (AXIS_INDEX, IMAGE_AXES, CellMeans, LevelImage, _bincount_packed_colors,
                                 _float32_bounds, _image_from_means, _levelled_column, depth_bits,
                                 depth_of_sums, quantise_depth)

CHUNK_POINTS = 1 << 20  # rows per chunk: 1 M points keep each temporary near 8 MB


def level_image_chunked(points, colors, *, axis: str, level_m: float, thickness_m: float, qd_m: float,
                        frame, threads: int | None = None) -> LevelImage:
    """:func:`lvlgpu.levels.image.level_image` on numpy (arguments checked by the caller).

    Args:
        points: (N, 3) float array (any strides), input cloud coordinates.
        colors: (N, 3) uint8 or None.
        axis, level_m, thickness_m, qd_m: the level.
        frame: the levelling, :func:`lvlgpu.levels.image.level_frame`'s ((h, v), matrix or None,
            R or None for the identity); the slab is cut from q = R p.
        threads: worker threads (default: one per usable CPU, at most 4).
    """
    n = int(points.shape[0])
    spans = [(i, min(i + CHUNK_POINTS, n)) for i in range(0, n, CHUNK_POINTS)]
    rot, matrix = tuple(frame[0]), frame[1]
    cut = _SlabCut(points, axis, level_m, thickness_m, frame[2])
    if threads is None:
        threads = max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1))
    with concurrent.futures.ThreadPoolExecutor(max_workers=threads, thread_name_prefix="lvlgpu-level") as pool:
        extents = list(pool.map(cut.extent, spans))
        total = sum(e.points for e in extents)
        if total == 0:
            return LevelImage(np.zeros((0, 0), np.float32), np.zeros((0, 0, 4), np.uint8),
                              np.zeros((0, 0), np.int32), axis, IMAGE_AXES[axis], level_m, thickness_m,
                              qd_m, (0.0, 0.0), rot, 0, matrix)
        ox = min(e.a_min for e in extents if e.points)
        oy = min(e.b_min for e in extents if e.points)
        width = int(math.floor((max(e.a_max for e in extents if e.points) - ox) / qd_m)) + 1
        height = int(math.floor((max(e.b_max for e in extents if e.points) - oy) / qd_m)) + 1
        size = width * height
        count = np.zeros(size, np.int64)
        depth_sum = np.zeros(size, np.float64)
        colour_sum = None if colors is None else np.zeros((size, 3), np.float64)

        bits = depth_bits(thickness_m)

        def cells(job):
            return cut.cells(job, colors, origin=(ox, oy), qd_m=qd_m, width=width, size=size,
                             level_m=level_m, bits=bits)

        jobs = _jobs(spans, extents, min_points=max(CHUNK_POINTS, size))
        ahead = threads + 1 if size <= CHUNK_POINTS else 2  # each job's partial sums are size long
        for dsum, cnt, csum in _in_order(pool, cells, jobs, ahead=ahead):
            depth_sum += dsum  # exact integer sums: any order gives the same bits
            count += cnt
            if colour_sum is not None:
                colour_sum += csum
    with np.errstate(invalid="ignore", divide="ignore"):
        means = CellMeans(count, depth_of_sums(level_m, depth_sum, count, bits),
                          None if colour_sum is None else colour_sum / count[:, None])
    return _image_from_means(means, (height, width), axis, level_m, thickness_m, qd_m, (ox, oy),
                             rot, total, matrix)


def _jobs(spans, extents, *, min_points: int) -> list[list]:
    """Consecutive chunks' (span, slab rows) grouped into jobs of at least ``min_points`` slab
    points: a job's per-cell partial sums cost O(cells), so a job of fewer points than the image
    has cells would spend more on its sums than on its points."""
    jobs, current, n = [], [], 0
    for span, extent in zip(spans, extents):
        if not extent.points:
            continue
        current.append((span, extent.keep))
        n += extent.points
        if n >= min_points:
            jobs.append(current)
            current, n = [], 0
    if current:
        jobs.append(current)
    return jobs


def _in_order(pool, fn, items, *, ahead: int):
    """fn(item) for each item on ``pool``, yielded in order, at most ``ahead`` results pending
    (a bounded pool.map: results the consumer has not taken yet are not all held at once)."""
    pending: collections.deque = collections.deque()
    it = iter(items)
    for item in it:
        pending.append(pool.submit(fn, item))
        if len(pending) >= ahead:
            break
    while pending:
        yield pending.popleft().result()
        for item in it:
            pending.append(pool.submit(fn, item))
            break


class _Extent:
    __slots__ = ("keep", "points", "a_min", "a_max", "b_min", "b_max")

    def __init__(self, keep, points, a=None, b=None):
        self.keep, self.points = keep, points  # keep: slab rows of the chunk, None for all
        if points:
            self.a_min, self.a_max = float(a.min()), float(a.max())
            self.b_min, self.b_max = float(b.min()), float(b.max())


class _SlabCut:
    """The slab test and the levelled coordinates of one level, chunk by chunk, with the formulas
    of :func:`lvlgpu.levels.image.level_image` (so each point gets the same float64 values)."""

    def __init__(self, points, axis, level_m, thickness_m, rotation):
        self.points = points
        self.ia, self.ib = (AXIS_INDEX[a] for a in IMAGE_AXES[axis])
        self.ic = AXIS_INDEX[axis]
        self.lo, self.hi = level_m - thickness_m / 2.0, level_m + thickness_m / 2.0
        self.rot = rotation  # (3, 3) float64, or None for the identity

    def _rows(self, span):
        """The chunk's points with each coordinate contiguous (one copy of the chunk): every pass
        over a column of a PLY's 15-byte records would otherwise read them strided."""
        return np.asfortranarray(self.points[span[0]:span[1]])

    def _column(self, p, k):
        """Coordinate k of rows p: levelled float64, or the column itself (exact in float64)."""
        return p[:, k] if self.rot is None else _levelled_column(np, p, self.rot, k)

    def _in_slab(self, p):
        c = self._column(p, self.ic)
        if self.rot is None and c.dtype == np.float32:  # exact float32 bounds, no float64 copy
            t_lo, t_hi = _float32_bounds(self.lo, self.hi)
            return (c >= t_lo) & (c < t_hi)
        c = c.astype(np.float64, copy=False)
        return (c >= self.lo) & (c < self.hi)

    def extent(self, span) -> _Extent:
        p = self._rows(span)
        mask = self._in_slab(p)
        every = bool(mask.all())
        sub = p if every else p[mask]
        a, b = self._column(sub, self.ia), self._column(sub, self.ib)
        if len(a) == 0:
            return _Extent(np.zeros(0, np.int64), 0)
        # min and max propagate NaN: finite extremes mean every point is finite (no mask pass)
        extremes = np.array([a.min(), a.max(), b.min(), b.max()], np.float64)
        if not np.isfinite(extremes).all():
            finite = np.isfinite(a) & np.isfinite(b)  # a point off the image axes is in no cell
            every = False
            mask[np.flatnonzero(mask)[~finite]] = False
            a, b = a[finite], b[finite]
        keep = None if every else np.flatnonzero(mask)
        return _Extent(keep, len(a), a, b)

    def _cell(self, p, k, origin: float, qd_m: float):
        """floor((coord - origin) / qD) as int64, in place on one float64 temporary."""
        x = self._column(p, k).astype(np.float64, copy=self.rot is None)  # never the caller's column
        x -= origin
        x /= qd_m
        np.floor(x, out=x)
        return x.astype(np.int64)

    def cells(self, job, colors, *, origin, qd_m, width, size, level_m, bits):
        """((size,) exact depth sums, (size,) counts, (size, 3) colour sums or None) of one job's
        slab points (its chunks' (span, slab rows))."""
        flats, depths, cols = [], [], []
        for span, keep in job:
            p = self._rows(span)
            sub = p if keep is None else p[keep]
            flat = self._cell(sub, self.ia, origin[0], qd_m)
            row = self._cell(sub, self.ib, origin[1], qd_m)
            row *= width
            flat += row
            flats.append(flat)
            depths.append(self._column(sub, self.ic).astype(np.float64, copy=False))
            if colors is not None:
                c = np.asfortranarray(colors[span[0]:span[1]])  # each channel contiguous
                cols.append(c if keep is None else c[keep])
        flat = flats[0] if len(flats) == 1 else np.concatenate(flats)
        depth = depths[0] if len(depths) == 1 else np.concatenate(depths)
        cnt = np.bincount(flat, minlength=size)
        dsum = np.bincount(flat, weights=quantise_depth(np, depth, level_m, bits), minlength=size)
        csum = None
        if colors is not None:
            c = cols[0] if len(cols) == 1 else np.concatenate(cols)
            if c.dtype == np.uint8:
                csum = _bincount_packed_colors(flat, c, size, int(cnt.max()))
            else:
                csum = np.stack([np.bincount(flat, weights=c[:, k].astype(np.float64), minlength=size)
                                 for k in range(c.shape[1])], axis=1)
        return dsum, cnt, csum
