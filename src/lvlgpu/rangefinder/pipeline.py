"""Scan set to coloured cloud, streamed chunk by chunk.

Frames are decoded by a small thread pool ahead of the chunks being processed (OpenCV's decoder
releases the GIL; the reader and its buffers are the engine's, :mod:`lvlgpu.engine.frames`), so
decoding overlaps laser detection, matching, triangulation and colouring;
on numpy, several chunks are computed at once on a second pool. A chunk holds ``chunk_frames``
frames plus the frame after its last (frame 0 for the last chunk): that frame gives the chunk's
last shift pair and its last colours. At most ``compute_threads + 2`` chunk buffers are alive,
so memory does not grow with K.

Stages per chunk (B frames, B pairs), all on the chosen backend and device:
1. laser line: :func:`lvlgpu.rangefinder.laser.detect_laser`,
2. shift of each pair (k, k + 1): :func:`lvlgpu.rangefinder.shift.estimate_shifts` on the grey
   match crop only (the template and its search window),
3. triangulation: the laser pixel undistorted, its ray cut with the laser plane and placed by the
   frame's head pose (:func:`lvlgpu.rangefinder.camera_model.pixels_to_world`; the camera model
   of ``--calibration``, of scan.toml's [calibration] table, or the ideal one, which is
   ``--geometry exact``); ``--geometry paper``: :func:`lvlgpu.rangefinder.triangulate.triangulate`,
4. colour from frame k + 1: by reprojection through the same camera model, or by shift, for
   every (frame, row) of the chunk.

The frames go to the device once per chunk; what comes back is the (B, H) laser columns, the
(B, H, 3) points and colours and the small match surfaces. On jax every stage is jit-compiled and
the last chunk is padded with all-zero frames to the chunk size, so a scan set compiles one
program per stage, whatever its K.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import functools
import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from lvlgpu.backend import array_device
from lvlgpu.config import CalibrationConfig, CloudSettings
from lvlgpu.engine.frames import (FrameReader, check_threads, opencv_single_threaded,
                                  set_thread_budget, usable_cpus)
from lvlgpu.errors import InputError
from lvlgpu.io.scanset import ScanSet
from lvlgpu.rangefinder.camera_model import CameraModel, pixels_to_world
from lvlgpu.rangefinder.colour import (SOURCE_NONE, SOURCE_PREVIOUS, apply_gamma, bilinear_sample,
                                      colour_by_reprojection, colour_by_shift,
                                      colour_next_or_previous, inside_image, project_points)
from lvlgpu.rangefinder.laser import LaserLine, default_max_width, detect_laser, laser_columns, sample_rows
from lvlgpu.rangefinder.shift import (ShiftResult, estimate_shifts, match_crop, match_geometry,
                                      searchable_geometry, shift_grey, standard_shift)
from lvlgpu.rangefinder.triangulate import triangulate

__all__ = ["CloudResult", "calibration_in_force", "chunk_bounds", "chunk_size", "scan_to_cloud",
           "set_thread_budget"]  # set_thread_budget lives in the engine; re-exported here

log = logging.getLogger(__name__)

PIXELS_PER_CHUNK = 16 * 648 * 486  # caps the chunk on large frames (the paper's 2590 x 1942: 1 frame)
TAPER = 4  # the last chunk's frames are split into this many chunks (see chunk_bounds)


@dataclass
class CloudResult:
    """A coloured cloud made from a scan set.

    Attributes:
        points: (N, 3) float32 metres.
        colors: (N, 3) uint8 RGB.
        extra: per-point (N,) arrays: "frame" int32, "row" int32, "ppx" float32 (u - cx),
            "reliable" uint8 (1 where the shift of the point's pair was measured reliably).
        stats: "timings" per stage in seconds, "counts" (frames, rows, points, reliable pairs), settings.
        shifts: the shift of every pair (k, k + 1 mod K).
    """

    points: np.ndarray
    colors: np.ndarray
    extra: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    shifts: ShiftResult | None = None


def chunk_size(settings: CloudSettings, shape: tuple[int, int]) -> int:
    """Frames per chunk: ``settings.chunk_frames``, capped so a chunk stays near 5 Mpx."""
    h, w = shape
    return max(1, min(settings.chunk_frames, PIXELS_PER_CHUNK // (h * w)))


def chunk_bounds(k_total: int, chunk: int, *, taper: bool = True) -> list[tuple[int, int]]:
    """(k0, k1) frame ranges processed one after the other: ``chunk`` frames each.

    With ``taper`` the last ``chunk`` frames are processed in ``TAPER`` smaller pieces: the
    compute of the last piece runs after all decoding is done, on one core, so a small last
    piece leaves the other cores idle for less time. Pieces never straddle a multiple of
    ``chunk`` (the decode buffers hold whole chunks).
    """
    edges = set(range(0, k_total, chunk)) | {k_total}
    if taper and chunk >= 2 * TAPER:
        start = max(0, k_total - chunk)
        edges |= {int(e) for e in np.linspace(start, k_total, TAPER + 1).round()}
    edges = sorted(edges)
    return list(zip(edges[:-1], edges[1:]))


def scan_to_cloud(scanset: ScanSet, settings: CloudSettings | None = None, *,
                  progress: Callable | None = None, decode_threads: int | None = None,
                  compute_threads: int | None = None, frames: tuple[int, int] | None = None
                  ) -> CloudResult:
    """Turn a scan set into a coloured point cloud.

    Args:
        scanset: the scan set (frames are read lazily).
        settings: geometry, shift method, colour mode, points per frame, gamma, backend, chunk.
        progress: a tqdm-like factory, called as ``progress(total=K, desc="cloud", unit="frame")``;
            the bar it returns gets ``update(n)`` after each chunk and ``close()`` at the end.
        decode_threads: threads decoding frames ahead of processing (>= 1); default one per
            usable CPU, at least 2 and at most 8 (decoding is most of the work).
        compute_threads: chunks processed at once (>= 1). Default: one per usable CPU (at most
            8) on the numpy backend, whose OpenCV and numpy kernels release the GIL, and 1 on
            torch and jax (their own thread pools or the device do the parallel work).
        frames: (first, stop): only frames first..stop-1 (stop <= K), a part of the turn; the
            last pairs with frame stop (frame 0 when stop = K). Default the whole turn.

    Returns:
        CloudResult. ``stats["timings"]`` holds the seconds per stage summed over the compute
        threads, "decode_wait" (the main thread waiting for frames), "decode" (decoding seconds
        summed over the decode threads) and "overlap" (the share of decoding hidden behind
        compute, 1 - decode_wait / decode).
    """
    from lvlgpu.backend import get_backend

    settings = settings or CloudSettings()
    if decode_threads is None:
        decode_threads = min(8, max(2, usable_cpus()))
    check_threads(decode_threads, "decode_threads")
    be = get_backend(settings.backend, settings.device)
    if compute_threads is None:
        compute_threads = min(8, usable_cpus()) if be.name == "numpy" else 1
    check_threads(compute_threads, "compute_threads")
    k_total = len(scanset)
    first, stop = _frame_range(frames, k_total)
    n_frames = stop - first
    chunk = chunk_size(settings, tuple(scanset.shape))
    fixed_shapes = be.name == "jax"  # pad the last chunk: one compiled program per scan shape
    work = _ChunkWork(scanset, settings, be, chunk=chunk, first=first, fixed_shapes=fixed_shapes)
    if work.unsearchable:  # once per scan, not per chunk
        h, w = scanset.shape
        log.warning("frames of %dx%d px are too small to search for the standard shift of %.1f px "
                    "(%d steps): every pair uses the standard shift, as with --shift fixed",
                    w, h, work.expected, k_total)
    bounds = chunk_bounds(n_frames, chunk, taper=not fixed_shapes)
    pieces_left = collections.Counter(k0 // chunk for k0, _ in bounds)
    timings = collections.defaultdict(float)
    parts: list[dict] = []
    shift_parts: list[ShiftResult] = []
    bar = progress(total=n_frames, desc="cloud", unit="frame") if progress is not None else None
    t_start = time.perf_counter()
    pool = None if compute_threads == 1 else concurrent.futures.ThreadPoolExecutor(
        max_workers=compute_threads, thread_name_prefix="lvlgpu-compute")
    in_flight = 0 if pool is None else compute_threads  # chunks computing while the next is fetched
    pending: collections.deque = collections.deque()

    with opencv_single_threaded(), contextlib.ExitStack() as stack, \
            FrameReader(scanset, threads=decode_threads, chunk=chunk, first=first, stop=stop,
                         buffers=compute_threads + 2) as reader:
        if pool is not None:
            stack.callback(pool.shutdown, wait=True, cancel_futures=True)

        def collect():
            fut, c, n = pending.popleft()
            part, sh, t = fut.result()
            parts.append(part)
            shift_parts.append(sh)
            for key, v in t.items():
                timings[key] += v
            pieces_left[c] -= 1
            if pieces_left[c] == 0:
                reader.release(c)  # its buffer takes a later chunk
            if bar is not None:
                bar.update(n)

        def drain():
            # collect finished chunks at once (in order: buffers are reused in order), so their
            # buffers take the next frames while the decode threads would otherwise idle
            while pending and pending[0][0].done():
                collect()

        for k0, k1 in bounds:
            while not reader.submitted(min(k1, n_frames - 1) // chunk):
                collect()  # the frames wait for a buffer that an earlier chunk still holds
            t0 = time.perf_counter()
            while True:
                drain()
                waiting = reader.waiting(k0, k1)
                if not waiting:
                    break
                concurrent.futures.wait(waiting + ([pending[0][0]] if pending else []),
                                        return_when=concurrent.futures.FIRST_COMPLETED)
            fr = reader.get(k0, k1)
            timings["decode_wait"] += time.perf_counter() - t0
            if pool is None:
                fut = concurrent.futures.Future()
                fut.set_result(work(fr, k0, k1))
            else:
                fut = pool.submit(work, fr, k0, k1)
            pending.append((fut, k0 // chunk, k1 - k0))
            while len(pending) > in_flight:
                collect()
            drain()
        while pending:
            collect()
        timings["decode"] = reader.busy_s
    if bar is not None and hasattr(bar, "close"):
        bar.close()
    merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    shifts = ShiftResult(**{name: np.concatenate([getattr(s, name) for s in shift_parts])
                            for name in _SHIFT_FIELDS})
    colour_counts = _finish_colours(scanset, work, merged, shifts, settings, first=first, stop=stop)
    timings["total"] = time.perf_counter() - t_start
    timings["overlap"] = max(0.0, 1.0 - timings["decode_wait"] / timings["decode"]) \
        if timings["decode"] > 0 else 0.0
    counts = {"frames": n_frames, "rows_analysed": int(n_frames * len(work.rows)),
              "points": int(len(merged["points"])), "pairs": int(len(shifts)),
              "reliable_pairs": int(shifts.reliable.sum()), "chunk_frames": chunk,
              "decode_threads": decode_threads, "compute_threads": compute_threads,
              "unsearchable_pairs": int(len(shifts)) if work.unsearchable else 0,
              "standard_shift_pairs": int(len(shifts) - shifts.reliable.sum()), **colour_counts,
              "undistort_failed": int(timings.pop("undistort_failed", 0))}
    if counts["undistort_failed"]:
        log.warning("cloud: %d laser pixels could not be undistorted (outside the lens model's "
                    "range?) and were dropped", counts["undistort_failed"])
    log.debug("cloud: %d points from %d frames in %.2f s", counts["points"], n_frames, timings["total"])
    stats = {"timings": dict(timings), "counts": counts,
             "settings": {"geometry": settings.geometry, "shift": settings.shift,
                          "colour": settings.colour, "points_per_frame": settings.points_per_frame,
                          "gamma": settings.gamma, "backend": settings.backend, "device": settings.device,
                          "drop_uncoloured": settings.drop_uncoloured},
             "standard_shift_px": work.expected,
             "calibration": _calibration_record(work)}
    return CloudResult(points=merged.pop("points"), colors=merged.pop("colors"), extra=merged,
                       stats=stats, shifts=shifts)


def _finish_colours(scanset, work, merged, shifts, settings, *, first, stop) -> dict:
    """Colour the points that need a frame no chunk held, count the uncoloured, drop them if asked.

    A chunk's first frame has no previous frame in its chunk: its points that leave their next
    frame are coloured here from frame k - 1 (read once more; at most one frame per chunk, and only
    where such points exist). Part of a turn (``frames=(first, stop)``) reads no frame before
    ``first``: that frame's points stay uncoloured where they leave frame first + 1. Edits
    ``merged`` in place.

    Returns:
        {"colour_from_previous_points", "uncoloured_points", "dropped_uncoloured_points"}.
    """
    source = merged["colour_source"]
    pending = np.flatnonzero(merged.pop("_no_previous") & (source == SOURCE_NONE))
    k_total = len(scanset)
    frames = merged["frame"][pending]
    for k in np.unique(frames):
        sel = pending[frames == k]
        pos = int(k) - first
        if pos == 0 and (first, stop) != (0, k_total):
            continue  # part of a turn: frames first..stop only are read, frame first - 1 is not
        dx_prev = float(shifts.dx[pos - 1])  # pair (k - 1, k); pos - 1 = -1 is pair (K - 1, 0)
        prev = scanset.read_frame((int(k) - 1) % k_total)[None]
        if settings.colour == "shift":
            x = (merged["ppx"][sel] + np.float32(work.cx)) - np.float32(dx_prev)
            y = merged["row"][sel].astype(np.float32)
        else:
            angle = np.float32(work.angles[k] - np.arctan(dx_prev / work.f_px))
            x, y = project_points(merged["points"][sel], angles_rad=np.array([angle]),
                                  index=np.zeros(len(sel), np.int32), f_px=work.f_px, cx=work.cx,
                                  cy=work.cy, position_m=work.position_m, model=work.model)
        inside = inside_image(x, y, width=prev.shape[2], height=prev.shape[1])
        if inside.any():
            got = sel[inside]
            merged["colors"][got] = apply_gamma(bilinear_sample(prev, np.zeros(len(got), np.int32), x[inside],
                                                                y[inside]), gamma=float(settings.gamma))
            source[got] = SOURCE_PREVIOUS
    counts = {"colour_from_previous_points": int(np.count_nonzero(source == SOURCE_PREVIOUS)),
              "uncoloured_points": int(np.count_nonzero(source == SOURCE_NONE)),
              "dropped_uncoloured_points": 0}
    if settings.drop_uncoloured and counts["uncoloured_points"]:
        keep = source != SOURCE_NONE
        for key in list(merged):
            merged[key] = merged[key][keep]
        counts["dropped_uncoloured_points"] = counts["uncoloured_points"]
    return counts


def _calibration_record(work) -> dict:
    """summary.json's record of the camera model used: its source and digest, and its values
    where it is not the ideal head."""
    record = {"source": work.calibration_source, "digest": work.calibration.digest()}
    if work.calibration_source != "ideal":
        record["values"] = work.calibration.to_dict()
    return record


def _frame_range(frames, k_total: int) -> tuple[int, int]:
    if frames is None:
        return 0, k_total
    try:
        first, stop = frames
    except (TypeError, ValueError):
        raise InputError(f"must be (first, stop), got {frames!r}", key="frames") from None
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (first, stop)):
        raise InputError(f"must be two whole numbers, got {frames!r}", key="frames")
    first, stop = int(first), int(stop)
    if not 0 <= first < stop <= k_total:
        raise InputError(f"must satisfy 0 <= first < stop <= {k_total}, got ({first}, {stop})",
                         key="frames")
    return first, stop


class _ChunkWork:
    """The per-chunk compute of :func:`scan_to_cloud`, callable from any thread.

    ``work(frames, k0, k1) -> (part, shifts, timings)`` for frames at positions k0..k1-1 of the
    processed range (``frames`` holds them and the next frame): laser line, shift of each pair,
    triangulation and colour, all on the backend; ``part`` holds the chunk's points, colours and
    per-point extras, ``timings`` its seconds per stage.
    """

    def __init__(self, scanset, settings, be, *, chunk, first, fixed_shapes):
        cfg = scanset.config
        cam, las, scan = cfg.camera, cfg.laser, cfg.scan
        h, w = scanset.shape
        self.settings, self.be, self.chunk, self.first = settings, be, chunk, first
        self.fixed_shapes, self.shape, self.laser_color = fixed_shapes, (h, w), las.color
        self.calibration, self.calibration_source = calibration_in_force(scanset, settings)
        model = CameraModel.from_calibration(self.calibration)
        self.model = model
        self.f_px, self.cx, self.cy, self.position_m = model.fx, model.cx, model.cy, scan.position_m
        self.expected = standard_shift(cam.f_px, len(scanset))
        self.angles = scanset.angles_rad()
        self.rows = sample_rows(h, settings.points_per_frame)
        self.row_sel = None if settings.points_per_frame is None else self.rows
        position = _hashable(scan.position_m)
        if settings.geometry == "paper":  # the paper's formula with the nominal camera, as published
            self.place = _placer(be, "paper", baseline_m=las.baseline_m, f_px=cam.f_px, cx=cam.cx,
                                 cy=cam.cy, position_m=position)
        else:
            self.place = _model_placer(be, model, position, h)
        self.colour = _grid_colourer(be, settings.colour, float(settings.gamma), f_px=model.fx,
                                     cx=model.cx, cy=model.cy, position_m=position, model=model)
        self.grey = None
        # frames too small to be searched for the standard shift (a coarse scan) use it as given
        self.unsearchable = settings.shift != "fixed" and searchable_geometry((h, w), self.expected) is None
        if settings.shift != "fixed" and not self.unsearchable:
            crop = match_crop(match_geometry((h, w), expected_dx=self.expected), (h, w))
            self.grey = _grey_fn(be, las.color, crop)
        self.c0, self.max_width = laser_columns(model.cx, w), default_max_width(w)  # stripe right of cx

    def __call__(self, frames: np.ndarray, k0: int, k1: int):
        be, settings, expected = self.be, self.settings, self.expected
        h, w = self.shape
        n = k1 - k0
        b = self.chunk if self.fixed_shapes else n
        t = {}
        t1 = time.perf_counter()
        # layout: the chunk's n frames, b - n all-zero frames (find nothing), the next frame;
        # frame k's pair and colours are in image nxt[k] (padding pairs with itself)
        if b > n:
            frames = np.concatenate([frames[:n], np.zeros((b - n,) + frames.shape[1:], np.uint8),
                                     frames[n:]])
        nxt = np.arange(1, b + 1)
        nxt[n - 1] = b
        nxt[n:] = np.arange(n, b)
        ang = np.zeros(b)
        ang[:n] = self.angles[self.first + k0:self.first + k1]
        dev = be.asarray(frames)  # the frames' only trip to the device
        c0 = self.c0
        found = detect_laser(dev[:b, :, c0:], color=self.laser_color, rows=self.row_sel,
                             max_width=self.max_width)
        line = LaserLine(found.u + c0, found.strength, found.width, found.saturated)
        t2 = time.perf_counter()
        t["laser"] = t2 - t1
        if self.grey is None:  # --shift fixed, or frames that cannot be searched
            sh = ShiftResult(dx=np.full(b, expected), dy=np.zeros(b), score=np.full(b, np.nan),
                             reliable=np.zeros(b, bool), measured_dx=np.full(b, np.nan),
                             psr=np.full(b, np.nan))
        else:
            sh = estimate_shifts(self.grey(dev), expected_dx=expected, method=settings.shift,
                                 pairs=(np.arange(b), nxt), frame_shape=(h, w), f_px=self.f_px,
                                 to_numpy=be.to_numpy)
        sh = ShiftResult(**{name: getattr(sh, name)[:n] for name in _SHIFT_FIELDS})
        t3 = time.perf_counter()
        t["shift"] = t3 - t2
        pts, failed = self.place(line.u, be.asarray(ang.astype(np.float32)))
        t4 = time.perf_counter()
        t["triangulate"] = t4 - t3
        dx = np.full(b, expected)
        dx[:n] = sh.dx
        cols, source = self.colour(dev, line.u, pts, nxt, dx, ang, b=b, h=h)
        u_h = be.to_numpy(line.u)[:n]
        pts_h, cols_h = be.to_numpy(pts)[:n], be.to_numpy(cols)[:n]
        fi, ri = np.nonzero(np.isfinite(u_h) & np.all(np.isfinite(pts_h), axis=2))
        part = {"points": pts_h[fi, ri].astype(np.float32), "colors": cols_h[fi, ri],
                "frame": (fi + self.first + k0).astype(np.int32), "row": ri.astype(np.int32),
                "ppx": (u_h[fi, ri] - self.cx).astype(np.float32),
                "reliable": sh.reliable[fi].astype(np.uint8),
                "colour_source": be.to_numpy(source)[:n][fi, ri].astype(np.uint8),
                "_no_previous": fi == 0}  # the chunk's first frame: its previous one is read later
        t["colour"] = time.perf_counter() - t4
        # laser pixels the lens model could not invert (reported, never placed)
        t["undistort_failed"] = 0 if failed is None else int(be.to_numpy(failed)[:n].sum())
        return part, sh, t


_SHIFT_FIELDS = ("dx", "dy", "score", "reliable", "measured_dx", "psr")


@functools.lru_cache(maxsize=16)
def _grid_colourer(be, mode, gamma, *, f_px, cx, cy, position_m, model=None):
    """Colours of every (frame, row) of a chunk, computed on the device (jit on jax).

    Returns ``fn(images, u, points, nxt, dx, angles, *, b, h) -> ((b, h, 3) uint8, (b, h) uint8
    colour source)``: images (b + 1, H, W, 3) on the device; u (b, h) and points (b, h, 3) on the
    device (NaN where no laser: those rows get a colour that the caller drops); nxt (b,) the
    image holding frame k's next frame; dx (b,) the shift of each pair and angles (b,) the head
    angle of each frame, on the host. A point takes its colour from its next frame where it lands
    inside it, else from its previous frame (image k - 1; the chunk's first frame has none here:
    :func:`_colour_from_previous_frames` reads it), else none
    (:func:`lvlgpu.rangefinder.colour.colour_next_or_previous`).
    """
    def grid(images, u, points, index, per_image, prev_index, prev_per_image, rows):
        b, h = u.shape
        xp = be.xp
        if mode == "shift":
            uu = xp.reshape(xp.where(xp.isnan(u), cx, u), (-1,))
            nxt_xy = uu + xp.take(per_image, index, axis=0), rows
            prev_xy = uu - xp.take(prev_per_image, prev_index, axis=0), rows
        else:
            pts = xp.reshape(points, (-1, 3))
            kw = dict(f_px=f_px, cx=cx, cy=cy, position_m=position_m, model=model)
            nxt_xy = project_points(pts, angles_rad=per_image, index=index, **kw)
            prev_xy = project_points(pts, angles_rad=prev_per_image, index=prev_index, **kw)
        out, source = colour_next_or_previous(images, next_index=index, next_xy=nxt_xy,
                                              prev_index=prev_index, prev_xy=prev_xy, gamma=gamma)
        return xp.reshape(out, (b, h, 3)), xp.reshape(source, (b, h))

    compiled = be.jit(grid)

    def run(images, u, points, nxt, dx, angles, *, b, h):
        per_image = np.zeros(b + 1, np.float32)
        # eq. 10 samples at u + dx; reprojection at the next frame's angle phi_k + atan(dx / f)
        per_image[nxt] = dx if mode == "shift" else angles + np.arctan(dx / f_px)
        # frame k's previous frame is image k - 1 (shifted by dx[k - 1]); frame 0's is not here
        prev_per_image = np.full(b + 1, np.nan, np.float32)
        prev_per_image[:b - 1] = dx[:-1] if mode == "shift" else angles[1:] - np.arctan(dx[:-1] / f_px)
        prev = np.concatenate([[b], np.arange(b - 1)])
        index = np.repeat(nxt, h).astype(np.int32)
        prev_index = np.repeat(prev, h).astype(np.int32)
        rows = np.tile(np.arange(h, dtype=np.float32), b)
        return compiled(images, u, points, be.asarray(index), be.asarray(per_image),
                        be.asarray(prev_index), be.asarray(prev_per_image), be.asarray(rows))

    return run


def _placer(be, geometry, **kw):
    """triangulate() bound to the scan's camera, jit-compiled on jax (one program per camera)."""
    return _placer_cached(be, geometry, tuple(sorted((k, _hashable(v)) for k, v in kw.items())))


def _hashable(v):
    return tuple(float(x) for x in v) if isinstance(v, (list, tuple, np.ndarray)) else v


@functools.lru_cache(maxsize=16)
def _placer_cached(be, geometry, items):
    fn = functools.partial(_place_fn, geometry=geometry, **dict(items))
    return be.jit(fn)


@functools.lru_cache(maxsize=16)
def _grey_fn(be, color, crop):
    """shift_grey of the match crop, jit-compiled on jax; kept across scan sets (a new jax.jit
    wrapper would compile again)."""
    return be.jit(functools.partial(shift_grey, laser_color=color, crop=crop))


def _place_fn(u, angles, *, geometry, f_px, cx, cy, baseline_m, position_m):
    return triangulate(u, angles_rad=angles, f_px=f_px, cx=cx, cy=cy, baseline_m=baseline_m,
                       position_m=position_m, geometry=geometry), None


@functools.lru_cache(maxsize=16)
def _model_placer(be, model, position_m, height):
    """pixels_to_world bound to the scan's camera model and rows, jit-compiled on jax."""
    rows = np.arange(height, dtype=np.float32)

    def place(u, angles):
        return pixels_to_world(u, be.xp.asarray(rows, device=array_device(u)), angles, model,
                               position_m)

    return be.jit(place)


def calibration_in_force(scanset: ScanSet, settings: CloudSettings) -> tuple[CalibrationConfig, str]:
    """The camera model a scan set is processed with, and where it came from: ``--calibration
    FILE`` (the flag wins), the scan set's ``[calibration]`` table, or the ideal model ("ideal").

    Raises:
        InputError: the calibration's principal point lies outside the scan set's frames (a
            calibration of another camera, or of another resolution).
    """
    cfg = scanset.config
    if settings.calibration is not None:
        cal, source = settings.calibration, settings.calibration_source or "--calibration"
    elif cfg.calibration is not None:
        cal, source = cfg.calibration, str(scanset.root / "scan.toml")
    else:
        return cfg.device, "ideal"
    h, w = scanset.shape
    if not (0 <= cal.cx < w and 0 <= cal.cy < h):
        raise InputError(f"principal point ({cal.cx:g}, {cal.cy:g}) lies outside the {w}x{h} "
                         f"frames of {scanset.root}", path=source, key="calibration.camera_matrix")
    return cal, source


def _colour(be, settings, next_frames, fi, ri, u_pts, pts, sh, angles, *, f_px, cx, cy, position_m):
    if len(fi) == 0:
        return np.zeros((0, 3), np.uint8)
    nf = be.asarray(next_frames)
    idx = be.asarray(fi.astype(np.int32))
    if settings.colour == "shift":
        out = colour_by_shift(nf, idx, be.asarray(u_pts.astype(np.float32)),
                              be.asarray(ri.astype(np.float32)), dx=be.asarray(sh.dx.astype(np.float32)),
                              gamma=settings.gamma)
    else:
        nxt = angles + np.arctan(sh.dx / f_px)
        out = colour_by_reprojection(nf, idx, be.asarray(pts.astype(np.float32)),
                                     next_angles_rad=be.asarray(nxt.astype(np.float32)), f_px=f_px,
                                     cx=cx, cy=cy, position_m=position_m, gamma=settings.gamma)
    return be.to_numpy(out)
