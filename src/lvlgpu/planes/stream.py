"""The planes of a cloud too large for memory: :func:`extract_planes` in passes over a file's chunks.

The same steps as :func:`lvlgpu.planes.extract.extract_planes`, each a pass over the rows of the
file (:mod:`lvlgpu.io.chunks`), keeping only what the step needs:

1. the frame search's subsample (:func:`lvlgpu.levels.frame.frame_sample`: the same indices the
   in-memory search draws) is gathered while streaming, with the finite points counted;
2. the range of each scanned axis' levelled coordinate (min and max);
3. the level histograms, counts and exact fixed-point sums per level
   (:func:`lvlgpu.levels.scanning.bin_sums`), summed over chunks;
4. each level's extent (the image origin and size, eq. 1, 5);
5. each level's cell sums: counts, exact fixed-point depth sums, colour sums
   (:func:`lvlgpu.levels.image.quantise_depth`), accumulated chunk by chunk;
6. the cell moments (:class:`lvlgpu.planes.elements.CellMoments`: exact fixed-point sums of each
   cell's points and their products) of the slabs whose image holds a part larger than min_area,
   only those, for the elements' plane fits; a plane relevelled into its own frame takes two more
   passes for its new slab (extent, then cell sums and moments).

Every sum is exact (integers, or integer-valued float64 below 2**53), so the result does not depend on
the chunking or on the order partial sums are added in: it is bit-identical to ``extract_planes``
on the same points in memory, and to a run whose passes are spread over a Dask cluster
(``client``): the file is split into row ranges, each worker reads its own, and only the images,
histograms and the images' cell sums and moments travel.

Memory: one chunk (``chunk_points`` rows and a few float64 columns of them), the frame sample,
the images of the levels of one pass (40 bytes a cell; 136 with moments); docs/planes.md gives
the formula.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass

import numpy as np

from lvlgpu.config import LevelSettings
from lvlgpu.errors import InputError
from lvlgpu.io.chunks import CHUNK_POINTS, ArrayCloud, open_cloud
from lvlgpu.levels.image import (AXIS_INDEX, IMAGE_AXES, CellMeans, LevelImage, _bincount_packed_colors,
                                 _image_from_means, _levelled_column, depth_bits, depth_of_sums, level_frame,
                                 quantise_depth)
from lvlgpu.levels.scanning import bin_sums, histogram_bins, level_sums, levels_of_histogram

log = logging.getLogger(__name__)

IMAGE_CELLS = 8_000_000  # level-image cells accumulated in one pass (40 bytes each)


@dataclass(frozen=True, eq=False)
class CloudSample:
    """What a streamed run keeps of the cloud: the frame search's subsample (for previews).

    Attributes:
        points: (M, 3) float the subsample, in the order it was drawn.
        colors: (M, 3) uint8 or None.
        count: finite points in the cloud.
        skipped_nonfinite: rows dropped (NaN or infinite coordinates).
    """

    points: np.ndarray
    colors: np.ndarray | None
    count: int
    skipped_nonfinite: int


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
    from lvlgpu.planes.elements import _PAIRS, cell_moment_sums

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
    """floor((x - origin) / qD) as int64: the ops of the in-memory rasteriser, in that order."""
    x = x - origin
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


# --- the pipeline ---------------------------------------------------------------------------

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


def extract_planes_file(cloud, *, settings: LevelSettings | None = None, chunk_points: int = CHUNK_POINTS,
                        client=None, image_cells: int = IMAGE_CELLS,
                        min_width_px: int = 2, max_tilt_deg: float = 10.0, strip_px: int = 1,
                        dedupe_m: float | None = None, min_coverage: float = 0.5, max_rms_m: float | None = None,
                        min_density: float = 0.5, relevel_deg: float = 0.1, progress=None):
    """The planes of a cloud file, out of core: bit-identical to
    :func:`lvlgpu.planes.extract.extract_planes` on the same points in memory.

    Args:
        cloud: a cloud file's path (any format :func:`lvlgpu.io.clouds.read_cloud` reads; the
            binary PLY and PCD, LAS/LAZ and E57 ones in chunks), an :class:`ArrayCloud`, or a
            (points, colors) pair.
        settings: as for ``extract_planes``.
        chunk_points: rows per chunk.
        client: a ``distributed.Client``: the passes run on its workers (each reads its own rows
            of the file, so the path must be the same on every worker: a shared folder).
        image_cells: level-image cells accumulated in one pass.
        the others: as for ``extract_planes``.

    Returns:
        (PlanesResult, CloudSample): the planes, and the frame search's subsample of the cloud
        (for previews and reports).

    Raises:
        InputError: an unreadable or malformed file (naming it), fewer than 10 finite points.
    """
    from lvlgpu.levels.frame import find_frame
    from lvlgpu.planes.extract import PlanesResult, finish_planes, scan_of

    settings = LevelSettings() if settings is None else settings
    t0 = time.perf_counter()
    whole = read_whole(cloud)
    if whole is not None and scan_of(whole.extra) is None:
        if client is not None:
            log.warning("%s: this format is read whole; its passes run here, not on the cluster", whole.path)
        cloud = ArrayCloud(whole.points, whole.colors, whole.path)
    elif whole is not None:
        return _extract_scan_cloud(whole, settings=settings, min_width_px=min_width_px,
                                   max_tilt_deg=max_tilt_deg, strip_px=strip_px, dedupe_m=dedupe_m,
                                   min_coverage=min_coverage, max_rms_m=max_rms_m, min_density=min_density,
                                   relevel_deg=relevel_deg, progress=progress)
    source = open_source(cloud, client=client)
    run = _Runner(source, chunk_points=chunk_points, client=client, backend=settings.backend, device=settings.device,
                  threads=1 if settings.backend != "numpy" else None)
    timings: dict[str, float] = {}

    t = time.perf_counter()
    sample = _draw_sample(run)
    timings["sample_s"] = time.perf_counter() - t
    t = time.perf_counter()
    frame = find_frame(sample.points_for_frame, min_area_m2=settings.min_area_m2, backend=settings.backend,
                       device=settings.device, rng=sample.rng, unit_m=settings.unit_m)
    timings["frame_s"] = time.perf_counter() - t
    timings["rotation_s"] = timings["frame_s"]

    t = time.perf_counter()
    scans = _scan_levels(run, frame, settings, n_points=sample.cloud.count)
    timings["levels_s"] = time.perf_counter() - t

    t = time.perf_counter()
    images = _level_images(run, scans, settings, colored=sample.cloud.colors is not None, image_cells=image_cells)
    timings["images_s"] = time.perf_counter() - t

    t = time.perf_counter()
    opts = dict(settings=settings, min_coverage=min_coverage, min_width_px=min_width_px, max_tilt_deg=max_tilt_deg,
                max_rms_m=settings.qd_m if max_rms_m is None else max_rms_m, min_density=min_density)
    candidates = _candidates(run, scans, images, opts, relevel_deg=relevel_deg, image_cells=image_cells,
                             progress=progress, colored=sample.cloud.colors is not None)
    timings["elements_s"] = time.perf_counter() - t

    final = finish_planes(candidates, settings=settings, strip_px=strip_px, dedupe_m=dedupe_m,
                          max_tilt_deg=max_tilt_deg, timings=timings)
    timings["total_s"] = time.perf_counter() - t0
    timings["passes"] = run.passes
    result = PlanesResult(final, tuple(float(a) for a in frame.rotation_deg), settings, timings,
                          sum(len(s[2]) for s in scans), frame)
    return result, sample.cloud


def read_whole(cloud):
    """The whole cloud (a :class:`lvlgpu.io.clouds.Cloud`) where ``cloud`` is a file that is read
    whole anyway (ascii and compressed formats) or that keeps a rotary scan's frame and row columns
    (``lvlgpu cloud`` writes them); else None (the file streams).

    A scan's cloud is read whole, not streamed: its frame search takes each point's normal from its
    neighbours in the frames before and after (:func:`lvlgpu.levels.frame.scan_normals`), which a
    subsample drawn while streaming does not hold. A scan set's cloud has at most K x H points (a
    few million), so it fits; a huge cloud of no such organisation streams."""
    if isinstance(cloud, ArrayCloud) or hasattr(cloud, "chunks") or isinstance(cloud, tuple):
        return None
    from lvlgpu.io.clouds import read_cloud

    source = open_cloud(cloud)
    if source.layout == "whole" or (source.layout == "records"
                                    and {"frame", "row"} <= set(source.dtype.names or ())):
        return read_cloud(source.path)
    return None


def _extract_scan_cloud(c, *, settings, progress, **opts):
    """:func:`extract_planes` on a rotary scan's whole cloud, with its (frame, row)."""
    from lvlgpu.planes.extract import extract_planes, scan_of

    t = time.perf_counter()
    result = extract_planes(c.points, c.colors, settings=settings, progress=progress, scan=scan_of(c.extra), **opts)
    result.timings_s.setdefault("total_s", time.perf_counter() - t)
    return result, CloudSample(np.asarray(c.points), c.colors, len(c), c.skipped_nonfinite)


@dataclass(frozen=True, eq=False)
class _Sample:
    cloud: CloudSample
    points_for_frame: np.ndarray
    rng: np.random.Generator


def _draw_sample(run: _Runner, *, max_points: int = 200_000, seed: int = 0) -> _Sample:
    """The frame search's subsample, drawn as :func:`find_frame` draws it from the finite points.

    The indices count finite points. The first pass takes every row for finite (so the indices
    are rows, and each row range starts at its first row) and counts them; where some were not,
    each range's finite count is taken and the subsample drawn again from the true count."""
    from lvlgpu.levels.frame import frame_sample

    path = getattr(run.source, "path", None)
    n = run.source.count
    firsts = [p[0] for p in run.parts]
    for _ in range(2):
        pick, rng = frame_sample(n, max_points=max_points, seed=seed)
        want = np.arange(n, dtype=np.int64) if pick is None else np.sort(pick)
        n_fin, skipped, got, pts, cols = run.run(_pass_sample, None, _add_sample,
                                                 per_part_args=[(want, f) for f in firsts])
        if n_fin == n or n_fin < 10:
            break
        counts = run.run(_pass_count, None, lambda a, b: a + b) if len(run.parts) > 1 else [n_fin]
        firsts = [int(v) for v in np.concatenate([[0], np.cumsum(counts)[:-1]])]
        n = n_fin
    if n_fin == 0 and skipped:  # read_cloud's words for it
        raise InputError(f"no points (all {skipped} are NaN or infinite)", path=path)
    if n_fin < 10:
        raise InputError(f"need at least 10 finite points, got {n_fin}", path=path)
    if skipped:
        log.info("%s: skipped %d non-finite points of %d", path or "cloud", skipped, n_fin + skipped)
    if pick is not None:  # rows back in the order drawn (got is sorted)
        pos = np.searchsorted(got, pick)
        pts, cols = pts[pos], None if cols is None else cols[pos]
    return _Sample(CloudSample(pts, cols, n_fin, skipped), pts, rng)


def _pass_count(source, span, args, chunk_points):
    return [sum(len(ch) for ch in source.chunks(*span, chunk_points=chunk_points, colors=False))]


def _scan_levels(run, frame, settings, *, n_points):
    """[(level frame, rotation kwargs, levels, r)] per level frame: the levels along its scanned axes."""
    plan = []
    axes = []
    for lf in frame.frames:
        rot = dict(rotation_deg=lf.rotation_deg) if lf.rotation_deg is not None else dict(rotation=lf.matrix)
        r = level_frame(**rot)[2]
        names = [a for a in ("x", "y", "z") if a in lf.axes]
        plan.append((lf, rot, r, names))
        axes += [(r, AXIS_INDEX[a]) for a in names]
    ranges = run.run(_pass_ranges, axes, _add_ranges)
    hists = []
    for (r, k), (lo, hi) in zip(axes, ranges):
        anchor, first, n_bins, edges, bits = histogram_bins(lo, hi, settings.level_step_m, from_minimum=True)
        hists.append((r, k, anchor, first, n_bins, settings.level_step_m, edges, bits))
    sums = run.run(_pass_histograms, hists, _add_histograms)
    out, i = [], 0
    for lf, rot, r, names in plan:
        levels = []
        for a in names:
            cnt, sq = sums[i]
            edges, bits = hists[i][6], hists[i][7]
            levels += levels_of_histogram(cnt, edges, level_sums(cnt, sq, edges, bits), points=n_points, axis=a,
                                          step_m=settings.level_step_m, **rot)
            i += 1
        out.append((lf, rot, levels, r))
    return out


def _level_images(run, scans, settings, *, colored: bool, image_cells: int):
    """{(frame index, level index): LevelImage} of every level, in passes of at most image_cells cells."""
    specs = []
    for fi, (lf, rot, levels, r) in enumerate(scans):
        frame3 = level_frame(**rot)
        for li, lv in enumerate(levels):
            thickness = settings.thickness_m or max(lv.thickness_m, 2 * settings.level_step_m)
            ia, ib = (AXIS_INDEX[a] for a in IMAGE_AXES[lv.axis])
            slab = _Slab(r, AXIS_INDEX[lv.axis], lv.level_m - thickness / 2.0, lv.level_m + thickness / 2.0, ia, ib)
            specs.append(((fi, li), slab, lv, thickness, frame3))
    extents = run.run(_pass_extents, [s[1] for s in specs], _add_extents)[0] if specs else []
    images, jobs = {}, []
    for (key, slab, lv, thickness, frame3), (n, a0, a1, b0, b1) in zip(specs, extents):
        if n == 0:
            images[key] = _empty_image(lv.axis, lv.level_m, thickness, settings.qd_m, frame3)
            continue
        width = int(math.floor((a1 - a0) / settings.qd_m)) + 1
        height = int(math.floor((b1 - b0) / settings.qd_m)) + 1
        jobs.append((key, (slab, (a0, b0), settings.qd_m, width, width * height, lv.level_m, depth_bits(thickness),
                           colored, None, 0), (height, width), lv, thickness, frame3, n))
    for group in _groups(jobs, lambda j: j[1][4], image_cells):
        sums = run.run(_pass_cells, [j[1] for j in group], _add_cells)
        for (key, job, shape, lv, thickness, frame3, n), (cnt, dsum, csum, _, _) in zip(group, sums):
            bits = job[6]
            with np.errstate(invalid="ignore", divide="ignore"):
                means = CellMeans(cnt, depth_of_sums(lv.level_m, dsum, cnt, bits),
                                  None if csum is None else csum / cnt[:, None])
            images[key] = _image_from_means(means, shape, lv.axis, lv.level_m, thickness, settings.qd_m, job[1],
                                            frame3[0], n, frame3[1])
    return images


def _empty_image(axis, level_m, thickness, qd_m, frame3) -> LevelImage:
    return LevelImage(np.zeros((0, 0), np.float32), np.zeros((0, 0, 4), np.uint8), np.zeros((0, 0), np.int32), axis,
                      IMAGE_AXES[axis], level_m, thickness, qd_m, (0.0, 0.0), frame3[0], 0, frame3[1])


def _groups(items, weight, budget):
    """Consecutive items in groups whose weights add up to at most ``budget`` (at least one each)."""
    out, cur, total = [], [], 0
    for it in items:
        w = weight(it)
        if cur and total + w > budget:
            out.append(cur)
            cur, total = [], 0
        cur.append(it)
        total += w
    if cur:
        out.append(cur)
    return out


def _candidates(run, scans, images, opts, *, relevel_deg, image_cells, progress, colored):
    """The (image, element, family) candidates of every level, in the in-memory path's order: one
    more pass, over the slabs whose images hold a part larger than min_area only, gives their
    cells' moments (the elements' fits)."""
    from lvlgpu.planes.extract import _has_large_part, level_candidates

    settings = opts["settings"]
    todo = []
    for fi, (lf, rot, levels, r) in enumerate(scans):
        for li, lv in enumerate(levels):
            img = images[(fi, li)]
            if img.points and _has_large_part(img, settings=settings, min_coverage=opts["min_coverage"],
                                              min_width_px=opts["min_width_px"]):
                t = img.thickness_m
                todo.append(((fi, li), _Slab(r, AXIS_INDEX[lv.axis], lv.level_m - t / 2.0, lv.level_m + t / 2.0,
                                             *(AXIS_INDEX[a] for a in IMAGE_AXES[lv.axis])), img))

    def select(rot, axis, level_m, thickness_m, qd_m):  # a relevelled plane's slab: two more passes
        return slab_image_moments(run, rot, axis=axis, level_m=level_m, thickness_m=thickness_m, qd_m=qd_m)

    bar = progress(total=len(todo), desc="planes", unit="slab") if progress is not None else None
    out = []
    for batch in _groups(todo, lambda t: t[2].height_px * t[2].width_px, image_cells // 3):
        moments = run.run(_pass_cells, [_moments_job(slab, img, colored) for _, slab, img in batch], _add_cells)
        for (key, slab, img), acc in zip(batch, moments):
            lf, rot, levels, r = scans[key[0]]
            out += level_candidates(img, _cell_moments(img, acc), family=lf.axes[levels[key[1]].axis],
                                    select=select, relevel_deg=relevel_deg, **opts)
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return out


def _moments_job(slab: _Slab, img: LevelImage, colored: bool):
    """The cells-pass job of an image whose cell moments are wanted."""
    from lvlgpu.planes.elements import moment_bits
    from lvlgpu.planes.extract import cell_centres, moment_bounds

    return (slab, img.origin_m, img.qd_m, img.width_px, img.width_px * img.height_px, img.level_m,
            depth_bits(img.thickness_m), colored, cell_centres(img), moment_bits(*moment_bounds(img)))


def _cell_moments(img: LevelImage, acc):
    from lvlgpu.planes.elements import CellMoments, moment_bits
    from lvlgpu.planes.extract import cell_centres, moment_bounds

    cnt, _, csum, s1, s2 = acc
    return CellMoments(cnt, s1, s2, csum, cell_centres(img), moment_bits(*moment_bounds(img)))


def slab_image_moments(cloud, rot, *, axis: str, level_m: float, thickness_m: float, qd_m: float,
                       chunk_points: int = CHUNK_POINTS):
    """(LevelImage, CellMoments) of a level of ``cloud`` in the frame ``rot`` (q = rot p), or None
    where the slab holds no point: two passes (extent; cell sums and moments)."""
    from lvlgpu.planes.elements import CellMoments, moment_bits
    from lvlgpu.planes.extract import cell_centres, moment_bounds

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


def level_image_file(cloud, *, axis: str, level_m: float, thickness_m: float, qd_m: float, rotation_deg=(0.0, 0.0),
                     rotation=None, chunk_points: int = CHUNK_POINTS, client=None) -> LevelImage:
    """One level image of a cloud file, out of core (two passes: the extent, then the cell sums):
    bit-identical to :func:`lvlgpu.levels.image.level_image` of the same points in memory.

    Args:
        cloud: a path, an :class:`ArrayCloud` or (points, colors).
        axis, level_m, thickness_m, qd_m, rotation_deg, rotation: as for ``level_image``.
        chunk_points: rows per chunk.
        client: a ``distributed.Client`` to run the passes on.

    Raises:
        InputError: an unreadable or malformed file, or one whose every point is NaN (naming it).
    """
    from lvlgpu.levels.image import _check_level_args

    axis, level_m, thickness_m, qd_m, _ = _check_level_args(axis, level_m, thickness_m, qd_m, rotation_deg)
    frame3 = level_frame(rotation_deg, rotation)
    source = open_source(cloud, client=client)
    run = _Runner(source, chunk_points=chunk_points, client=client)
    ia, ib = (AXIS_INDEX[a] for a in IMAGE_AXES[axis])
    slab = _Slab(frame3[2], AXIS_INDEX[axis], level_m - thickness_m / 2.0, level_m + thickness_m / 2.0, ia, ib)
    ((n, a0, a1, b0, b1),), skipped = run.run(_pass_extents, [slab], _add_extents)
    if skipped:
        log.info("%s: skipped %d non-finite points", getattr(source, "path", None) or "cloud", skipped)
    if n == 0:
        finite, skipped = run.run(_pass_census, None, lambda a, b: (a[0] + b[0], a[1] + b[1]))
        if finite == 0:  # read_cloud's words for it
            raise InputError(f"no points (all {skipped} are NaN or infinite)", path=getattr(source, "path", None))
        return _empty_image(axis, level_m, thickness_m, qd_m, frame3)
    width = int(math.floor((a1 - a0) / qd_m)) + 1
    height = int(math.floor((b1 - b0) / qd_m)) + 1
    bits = depth_bits(thickness_m)
    colored = _has_colors(source)
    (cnt, dsum, csum, _, _), = run.run(_pass_cells, [(slab, (a0, b0), qd_m, width, width * height, level_m, bits,
                                                      colored, None, 0)], _add_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = CellMeans(cnt, depth_of_sums(level_m, dsum, cnt, bits), None if csum is None else csum / cnt[:, None])
    return _image_from_means(means, (height, width), axis, level_m, thickness_m, qd_m, (a0, b0), frame3[0], n,
                             frame3[1])


def _pass_census(source, span, args, chunk_points):
    """(finite points, non-finite rows) of the span."""
    finite = skipped = 0
    for ch in source.chunks(*span, chunk_points=chunk_points, colors=False):
        finite += len(ch)
        skipped += ch.skipped_nonfinite
    return finite, skipped


def _has_colors(source) -> bool:
    if isinstance(source, ArrayCloud):
        return source.colors is not None
    if source.layout in ("records", "las"):
        return source.rgb is not None or source.packed is not None
    first = next(iter(source.chunks(0, chunk_points=1)), None)
    return first is not None and first.colors is not None
