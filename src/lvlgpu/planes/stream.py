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
import time
from dataclasses import dataclass

import numpy as np

from lvlgpu.config import LevelSettings
from lvlgpu.errors import InputError
from lvlgpu.io.chunks import CHUNK_POINTS, ArrayCloud, open_cloud
from lvlgpu.levels.image import (AXIS_INDEX, IMAGE_AXES, CellMeans, LevelImage, _image_from_means, depth_bits,
                                 depth_of_sums, level_frame)
from lvlgpu.levels.scanning import histogram_bins, level_sums, levels_of_histogram
from lvlgpu.planes.elements import CellMoments, moment_bits
from lvlgpu.planes.extract import (PlanesResult, _has_large_part, cell_centres, extract_planes, finish_planes,
                                   level_candidates, moment_bounds, scan_of)
from lvlgpu.planes.passes import (_add_cells, _add_extents, _add_histograms, _add_ranges, _add_sample,  # noqa: F401
                                  _has_colors, _pass_cells, _pass_census, _pass_count, _pass_extents,
                                  _pass_histograms, _pass_ranges, _pass_sample, _Runner, _Slab, open_source,
                                  slab_image_moments)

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


# --- the pipeline ---------------------------------------------------------------------------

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
    from lvlgpu.planes.scale import floored_settings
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
    # an object's default qD: not below what its cloud supports, measured on the frame's sample
    # (a thinned cloud's, so over 200 k points the floor comes out higher than the whole cloud's)
    t = time.perf_counter()
    settings, scale = floored_settings(settings, sample.points_for_frame)
    if scale is not None:
        timings["floor_s"] = time.perf_counter() - t
    t = time.perf_counter()
    frame = find_frame(sample.points_for_frame, min_area_m2=settings.min_area_m2, backend=settings.backend,
                       device=settings.device, rng=sample.rng, unit_m=settings.unit_m, up=settings.up)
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
                          sum(len(s[2]) for s in scans), frame, scale)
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
    return (slab, img.origin_m, img.qd_m, img.width_px, img.width_px * img.height_px, img.level_m,
            depth_bits(img.thickness_m), colored, cell_centres(img), moment_bits(*moment_bounds(img)))


def _cell_moments(img: LevelImage, acc):
    cnt, _, csum, s1, s2 = acc
    return CellMoments(cnt, s1, s2, csum, cell_centres(img), moment_bits(*moment_bounds(img)))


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
