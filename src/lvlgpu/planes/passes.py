"""The passes over a cloud's rows that the planes stage's out-of-core path is made of, and the
one level image with cell moments that both paths take for a relevelled plane.

Each pass is a function ``(source, (start, stop), args, chunk_points) -> partial result`` whose
partial results combine exactly (integer sums, min/max, concatenation in file order), run over
row ranges by :class:`_Runner` (threads, or a Dask cluster's workers). :func:`slab_image_moments`
gives the level image of a slab in any frame with its cell moments in two passes: the in-memory
path (:func:`lvlgpu.planes.extract.array_slab_select`, on an :class:`ArrayCloud`) and the
streamed one (:mod:`lvlgpu.planes.stream`) share it, so a relevelled plane's slab is the same bits
on both.

Its own module so the planes import one way: stream.py -> extract.py -> passes.py (neither of
them is imported here).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import numpy as np

from lvlgpu.io.chunks import CHUNK_POINTS, ArrayCloud, open_cloud
from lvlgpu.levels.image import (AXIS_INDEX, IMAGE_AXES, CellMeans, LevelImage, _bincount_packed_colors,
                                 _image_from_means, _levelled_column, depth_bits, depth_of_sums, level_frame,
                                 quantise_depth)
from lvlgpu.levels.scanning import bin_sums
from lvlgpu.planes.elements import _PAIRS, CellMoments, cell_moment_sums, moment_bits

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Slab:
    """A slab of a level frame: lo <= (r p)_k < hi, with image axes ia, ib (r None: identity)."""

    r: np.ndarray | None
    k: int
    lo: float
    hi: float
    ia: int
    ib: int


def _coord(p: np.ndarray, r, k: int) -> np.ndarray:
    """The levelled coordinate k of rows p in float64, with the in-memory path's formula."""
    return p[:, k].astype(np.float64) if r is None else _levelled_column(np, p, r, k)


class _Coords:
    """Per chunk: each (frame, axis) levelled coordinate computed once, for every level using it."""

    def __init__(self, p):
        self.p = p
        self._cache = {}

    def get(self, r, k):
        key = (None if r is None else id(r), k)
        if key not in self._cache:
            self._cache[key] = _coord(self.p, r, k)
        return self._cache[key]


# --- the passes: (source, (start, stop), args, chunk_points) -> exact partial results ---------

def _pass_sample(source, span, args, chunk_points):
    """(finite points, skipped rows, wanted indices found, their rows, their colours). ``args``:
    (sorted finite-numbered indices, the finite number of the span's first finite point)."""
    want, first = args
    n_fin, skipped, got_i, got_p, got_c = first, 0, [], [], []
    for ch in source.chunks(*span, chunk_points=chunk_points):
        lo, hi = np.searchsorted(want, [n_fin, n_fin + len(ch)])
        if hi > lo:
            local = want[lo:hi] - n_fin
            got_i.append(want[lo:hi])
            got_p.append(ch.points[local])
            if ch.colors is not None:
                got_c.append(ch.colors[local])
        n_fin += len(ch)
        skipped += ch.skipped_nonfinite
    cat = (lambda xs, shape, dt: np.concatenate(xs) if xs else np.zeros(shape, dt))
    pts = cat(got_p, (0, 3), np.float64)
    return (n_fin - first, skipped, cat(got_i, (0,), np.int64), pts,
            (cat(got_c, (0, 3), np.uint8) if got_c else None))


def _pass_ranges(source, span, axes, chunk_points):
    """[(min, max)] of each (r, k) in ``axes`` over the span's points (inf, -inf where none)."""
    out = [[math.inf, -math.inf] for _ in axes]
    for ch in source.chunks(*span, chunk_points=chunk_points, colors=False):
        if not len(ch):
            continue
        co = _Coords(ch.points)
        for o, (r, k) in zip(out, axes):
            c = co.get(r, k)
            o[0], o[1] = min(o[0], float(c.min())), max(o[1], float(c.max()))
    return out


def _pass_histograms(source, span, args, chunk_points):
    """[(counts, exact sums_q)] of each histogram spec (r, k, anchor, first, n_bins, step, edges, bits),
    counted on the backend (:func:`lvlgpu.levels.scanning.bin_sums`, as in memory)."""
    from lvlgpu.backend import get_backend
    from lvlgpu.levels.image import _x64

    (backend, device), hists = args
    bk = get_backend(backend, device)
    out = [(np.zeros(h[4], np.int64), np.zeros(h[4], np.float64)) for h in hists]
    for ch in source.chunks(*span, chunk_points=chunk_points, colors=False):
        if not len(ch):
            continue
        co = _Coords(ch.points)
        for (cnt, sq), (r, k, anchor, first, n_bins, step, edges, bits) in zip(out, hists):
            with _x64(bk):
                c_, s_ = bin_sums(bk, bk.asarray(co.get(r, k)), anchor, first, n_bins, step, edges, bits)
            cnt += c_
            sq += s_
    return out


_pass_histograms.backend_args = True


def _slab_rows(co: _Coords, slab: _Slab):
    """(rows of the chunk in the slab: indices, or a slice when it is every row; their count; the
    chunk's coordinate along the slab's axis)."""
    c = co.get(slab.r, slab.k)
    inside = (c >= slab.lo) & (c < slab.hi)
    n = int(np.count_nonzero(inside))
    return (slice(None) if n == len(c) else np.flatnonzero(inside)), n, c


def _pass_extents(source, span, slabs, chunk_points):
    """([(points, a_min, a_max, b_min, b_max)] of each slab's image coordinates, non-finite rows)."""
    out = [[0, math.inf, -math.inf, math.inf, -math.inf] for _ in slabs]
    skipped = 0
    for ch in source.chunks(*span, chunk_points=chunk_points, colors=False):
        skipped += ch.skipped_nonfinite
        if not len(ch):
            continue
        co = _Coords(ch.points)
        for o, slab in zip(out, slabs):
            keep, n, _ = _slab_rows(co, slab)
            if not n:
                continue
            sub = ch.points[keep]
            a, b = _coord(sub, slab.r, slab.ia), _coord(sub, slab.r, slab.ib)
            o[0] += n
            o[1], o[2] = min(o[1], float(a.min())), max(o[2], float(a.max()))
            o[3], o[4] = min(o[3], float(b.min())), max(o[4], float(b.max()))
    return out, skipped


def _scatter_columns(bk, flat, columns, size: int) -> list:
    """Per-cell sums of (n,) float64 columns on the backend's scatter-add (every value an integer
    below 2**53 in magnitude, so any backend's order of additions gives the same sums)."""
    if bk.name == "numpy":
        return [np.bincount(flat, weights=c, minlength=size) for c in columns]
    from lvlgpu.levels.image import _segment_sum_jax, _x64

    with _x64(bk):
        values = bk.asarray(np.stack(columns, 1), np.float64)
        index = bk.asarray(flat)
        sums = (_segment_sum_jax(bk, values, index, size) if bk.name == "jax"
                else bk.scatter_add(index, values, size))
        out = bk.to_numpy(bk.block(sums)).astype(np.float64)
    return [out[:, i] for i in range(out.shape[1])]


def _pass_cells(source, span, args, chunk_points):
    """[(counts, exact depth sums, colour sums or None, moment sums s1, s2 or None)] per job
    (slab, origin, qd, width, size, level_m, bits, with colours, cell centres or None, moment
    bits): the level images' cell sums, and the cell moments of the elements' fits."""
    from lvlgpu.backend import get_backend

    (backend, device), jobs = args
    bk = get_backend(backend, device)
    out = []
    for slab, origin, qd, width, size, level_m, bits, colored, centres, mbits in jobs:
        out.append([np.zeros(size, np.int64), np.zeros(size, np.float64),
                    np.zeros((size, 3), np.float64) if colored else None,
                    None if centres is None else np.zeros((size, 3), np.float64),
                    None if centres is None else np.zeros((size, 6), np.float64)])
    for ch in source.chunks(*span, chunk_points=chunk_points):
        if not len(ch):
            continue
        co = _Coords(ch.points)
        for acc, (slab, origin, qd, width, size, level_m, bits, colored, centres, mbits) in zip(out, jobs):
            keep, n, c = _slab_rows(co, slab)
            if not n:
                continue
            sub = ch.points[keep]
            col = _cell_index(_coord(sub, slab.r, slab.ia), origin[0], qd)
            row = _cell_index(_coord(sub, slab.r, slab.ib), origin[1], qd)
            flat = row * width + col
            dq = quantise_depth(np, c[keep], level_m, bits)
            if bk.name == "numpy":  # bincounts; the colours packed into one exact weight
                cnt = np.bincount(flat, minlength=size)
                acc[0] += cnt
                acc[1] += np.bincount(flat, weights=dq, minlength=size)
                if acc[2] is not None and ch.colors is not None:
                    acc[2] += _bincount_packed_colors(flat, ch.colors[keep], size, int(cnt.max()))
                if centres is not None:
                    s1, s2 = cell_moment_sums(sub, flat, centres, mbits, size)
                    acc[3] += s1
                    acc[4] += s2
                continue
            # other backends: every column in one scatter-add (the same integer sums)
            cols = [np.ones(len(flat)), dq]
            if acc[2] is not None and ch.colors is not None:
                cols += [ch.colors[keep, i].astype(np.float64) for i in range(3)]
            if centres is not None:
                u = np.round((sub.astype(np.float64) - centres[flat]) * (2.0 ** mbits))
                cols += [u[:, a] for a in range(3)] + [u[:, a] * u[:, b] for a, b in _PAIRS]
            sums = _scatter_columns(bk, flat, cols, size)
            acc[0] += sums[0].astype(np.int64)
            acc[1] += sums[1]
            at = 2
            if acc[2] is not None and ch.colors is not None:
                acc[2] += np.stack(sums[2:5], 1)
                at = 5
            if centres is not None:
                acc[3] += np.stack(sums[at:at + 3], 1)
                acc[4] += np.stack(sums[at + 3:at + 9], 1)
    return out


_pass_cells.backend_args = True


def _cell_index(x: np.ndarray, origin: float, qd: float) -> np.ndarray:
    """floor((x - origin) / qD) as int64, in float64: the ops of the in-memory rasteriser, in
    that order (both paths bin with this)."""
    x = np.asarray(x, np.float64) - origin
    x /= qd
    np.floor(x, out=x)
    return x.astype(np.int64)


# --- combining partial results (exact: any order gives the same) ------------------------------

def _add_sample(a, b):
    return (a[0] + b[0], a[1] + b[1], np.concatenate([a[2], b[2]]), np.concatenate([a[3], b[3]]),
            None if a[4] is None else np.concatenate([a[4], b[4]]))


def _add_ranges(a, b):
    return [[min(x[0], y[0]), max(x[1], y[1])] for x, y in zip(a, b)]


def _add_histograms(a, b):
    return [(x[0] + y[0], x[1] + y[1]) for x, y in zip(a, b)]


def _add_extents(a, b):
    return ([[x[0] + y[0], min(x[1], y[1]), max(x[2], y[2]), min(x[3], y[3]), max(x[4], y[4])]
             for x, y in zip(a[0], b[0])], a[1] + b[1])


def _add_cells(a, b):
    return [[None if u is None else u + v for u, v in zip(x, y)] for x, y in zip(a, b)]


class _Runner:
    """Runs a pass over the source: locally over the whole file (one running partial), or on a
    Dask cluster, one task per row range, the partial results combined on the cluster in a tree
    (only the combined result comes back)."""

    def __init__(self, source, *, chunk_points: int, client=None, parts_per_worker: int = 2,
                 threads: int | None = None, backend: str = "numpy", device: str = "cpu"):
        self.source = source
        self.backend = (backend, device)
        self.chunk_points = chunk_points
        self.client = client
        n = source.count
        if client is None:  # one row range per thread (numpy's kernels release the GIL)
            if threads is None:
                threads = min(2, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
            ranges = max(1, min(int(threads), -(-n // chunk_points)))
            self.threads = ranges
        else:
            workers = max(1, len(client.scheduler_info().get("workers", {})) or 1)
            ranges = workers * parts_per_worker
            self.threads = 1
        per = max(chunk_points, -(-n // ranges))
        per = -(-per // chunk_points) * chunk_points  # whole chunks: the same chunks as a local run
        self.parts = [(i, min(n, i + per)) for i in range(0, n, per)] or [(0, 0)]
        self.passes = 0

    def run(self, fn, args, combine, *, per_part_args=None):
        self.passes += 1
        arglist = per_part_args if per_part_args is not None else [args] * len(self.parts)
        if getattr(fn, "backend_args", False):  # the scatter-adds run on the chosen backend
            arglist = [(self.backend, a) for a in arglist]
        if self.client is None:
            if self.threads > 1 and len(self.parts) > 1:
                import concurrent.futures

                with concurrent.futures.ThreadPoolExecutor(self.threads, thread_name_prefix="lvlgpu-pass") as pool:
                    results = list(pool.map(lambda pa: fn(self.source, pa[0], pa[1], self.chunk_points),
                                            zip(self.parts, arglist)))
            else:
                results = [fn(self.source, part, a, self.chunk_points) for part, a in zip(self.parts, arglist)]
            acc = results[0]
            for r in results[1:]:  # in file order (the samples' rows are concatenated)
                acc = combine(acc, r)
            return acc
        c = self.client
        futures = [c.submit(fn, self.source, part, a, self.chunk_points, pure=False)
                   for part, a in zip(self.parts, arglist)]
        while len(futures) > 1:  # pairwise, in order (the gathers are concatenated in file order)
            nxt = [c.submit(combine, futures[i], futures[i + 1], pure=False) for i in range(0, len(futures) - 1, 2)]
            if len(futures) % 2:
                nxt.append(futures[-1])
            futures = nxt
        return futures[0].result()


def open_source(cloud, *, client=None):
    """A chunk source for ``cloud``: a path (:func:`lvlgpu.io.chunks.open_cloud`; a format read
    whole is read here), an :class:`ArrayCloud`, or (points, colors) arrays."""
    if isinstance(cloud, ArrayCloud) or hasattr(cloud, "chunks"):
        return cloud
    if isinstance(cloud, tuple):
        return ArrayCloud(np.asarray(cloud[0]), None if cloud[1] is None else np.asarray(cloud[1]))
    source = open_cloud(cloud)
    if source.layout == "whole":  # ascii and compressed formats: in memory, read once
        from lvlgpu.io.clouds import read_cloud

        c = read_cloud(source.path)
        if client is not None:
            log.warning("%s: this format is read whole; its passes run here, not on the cluster", source.path)
        return ArrayCloud(c.points, c.colors, source.path)
    return source


def _pass_count(source, span, args, chunk_points):
    return [sum(len(ch) for ch in source.chunks(*span, chunk_points=chunk_points, colors=False))]


def _pass_census(source, span, args, chunk_points):
    """(finite points, non-finite rows) of the span."""
    finite = skipped = 0
    for ch in source.chunks(*span, chunk_points=chunk_points, colors=False):
        finite += len(ch)
        skipped += ch.skipped_nonfinite
    return finite, skipped


def cell_centres(img) -> np.ndarray:
    """(H x W, 3) float64 the cells' centres on the level, in space, raster order."""
    rows, cols = np.divmod(np.arange(img.height_px * img.width_px), img.width_px)
    return img.cell_to_space(cols, rows, use_depth=False)


def moment_bounds(img) -> tuple[int, float]:
    """(points, bound) for :func:`moment_bits`: a point lies within qD + t of its cell's centre."""
    return img.points, img.qd_m + img.thickness_m


def slab_image_moments(cloud, rot, *, axis: str, level_m: float, thickness_m: float, qd_m: float,
                       chunk_points: int = CHUNK_POINTS):
    """(LevelImage, CellMoments) of a level of ``cloud`` in the frame ``rot`` (q = rot p), or None
    where the slab holds no point: two passes (extent; cell sums and moments)."""
    run = cloud if isinstance(cloud, _Runner) else _Runner(open_source(cloud), chunk_points=chunk_points)
    frame3 = level_frame(rotation=rot)
    ia, ib = (AXIS_INDEX[a] for a in IMAGE_AXES[axis])
    slab = _Slab(frame3[2], AXIS_INDEX[axis], level_m - thickness_m / 2.0, level_m + thickness_m / 2.0, ia, ib)
    ((n, a0, a1, b0, b1),), _ = run.run(_pass_extents, [slab], _add_extents)
    if n == 0:
        return None
    width = int(math.floor((a1 - a0) / qd_m)) + 1
    height = int(math.floor((b1 - b0) / qd_m)) + 1
    geometry = LevelImage(np.zeros((height, width), np.float32), np.zeros((height, width, 4), np.uint8),
                          np.zeros((height, width), np.int32), axis, IMAGE_AXES[axis], level_m, thickness_m, qd_m,
                          (a0, b0), frame3[0], n, frame3[1])
    centres = cell_centres(geometry)
    bits, mbits = depth_bits(thickness_m), moment_bits(*moment_bounds(geometry))
    colored = _has_colors(run.source)
    (cnt, dsum, csum, s1, s2), = run.run(_pass_cells, [(slab, (a0, b0), qd_m, width, width * height, level_m, bits,
                                                        colored, centres, mbits)], _add_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = CellMeans(cnt, depth_of_sums(level_m, dsum, cnt, bits), None if csum is None else csum / cnt[:, None])
    img = _image_from_means(means, (height, width), axis, level_m, thickness_m, qd_m, (a0, b0), frame3[0], n, frame3[1])
    return img, CellMoments(cnt, s1, s2, csum, centres, mbits)


def _has_colors(source) -> bool:
    if isinstance(source, ArrayCloud):
        return source.colors is not None
    if source.layout in ("records", "las"):
        return source.rgb is not None or source.packed is not None
    first = next(iter(source.chunks(0, chunk_points=1)), None)
    return first is not None and first.colors is not None
