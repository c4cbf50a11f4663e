"""Scan set to coloured cloud, streamed chunk by chunk: the engine side of the rangefinder.

This module opens nothing on its own and computes nothing per pixel: it takes frames from the
engine's reader (:mod:`lvlgpu.engine.frames`: decode threads ahead of the compute, chunk
buffers), hands each chunk to the rangefinder's per-chunk kernels
(:class:`lvlgpu.rangefinder.chunk.ChunkWork`: laser line, shifts, triangulation through the camera
model, colour), runs several chunks at once on numpy (OpenCV and numpy release the GIL), merges
what comes back, and colours the points of a piece's first frame that leave their next frame
from the frame before it, which the reader kept (no frame is decoded twice, none on the main
thread). A chunk holds ``chunk_frames`` frames plus the frame after its last (frame 0 for the last
chunk): that frame gives the chunk's last shift pair and its last colours. At most
``compute_threads + 2`` chunk buffers are alive, so memory does not grow with K.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from lvlgpu.config import CalibrationConfig, CloudSettings, working_volume
from lvlgpu.engine.frames import (FrameReader, check_threads, opencv_single_threaded,
                                  set_thread_budget, usable_cpus)
from lvlgpu.engine.memory import keep_freed_memory
from lvlgpu.errors import InputError
from lvlgpu.io.scanset import ScanSet
from lvlgpu.rangefinder.chunk import SHIFT_FIELDS, ChunkWork
from lvlgpu.rangefinder.colour import SOURCE_NAMES, SOURCE_NONE, SOURCE_PREVIOUS
from lvlgpu.rangefinder.shift import ShiftResult

__all__ = ["CloudResult", "calibration_in_force", "chunk_bounds", "chunk_size", "scan_to_cloud",
           "set_thread_budget"]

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


TURNTABLE_CHUNK_SCALE = 2  # a turntable's chunks hold twice the frames (see chunk_size)


def chunk_size(settings: CloudSettings, shape: tuple[int, int], *, mount: str = "head") -> int:
    """Frames per chunk: ``settings.chunk_frames``, capped so a chunk stays near 5 Mpx.

    A turntable's chunk is ``TURNTABLE_CHUNK_SCALE`` times larger (and its cap too): a point near
    the table's axis moves a fraction of a pixel per step, and the frames where it lies clear of
    the stripe's glow, which give its colour, are searched among the chunk's frames.
    """
    h, w = shape
    scale = TURNTABLE_CHUNK_SCALE if mount == "turntable" else 1
    return max(1, min(settings.chunk_frames * scale, scale * PIXELS_PER_CHUNK // (h * w)))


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
    keep_freed_memory()  # frames and chunk buffers reuse freed pages (see lvlgpu.engine.memory)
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
    chunk = chunk_size(settings, tuple(scanset.shape), mount=scanset.config.scan.mount)
    fixed_shapes = be.name == "jax"  # pad the last chunk: one compiled program per scan shape
    calibration, calibration_source = calibration_in_force(scanset, settings)
    if scanset.config.scan.mount == "turntable":
        if settings.colour == "shift":  # eq. 10's one shift per pair is a head's: the object turns here
            raise InputError("a turntable's colours are reprojected (one image shift per pair "
                             "describes a turning head, not a turning object)", key="--colour")
        if settings.shift != "fixed":
            log.debug("turntable: the turn is the stepper's, no image shift is searched (--shift %s)",
                      settings.shift)
    work = ChunkWork(scanset.config, calibration, settings, be, shape=tuple(scanset.shape),
                     angles_rad=scanset.angles_rad(), chunk=chunk, first=first,
                     fixed_shapes=fixed_shapes)
    if work.unsearchable:  # once per scan, not per chunk
        h, w = scanset.shape
        log.warning("frames of %dx%d px are too small to search for the standard shift of %.1f px "
                    "(%d steps): every pair uses the standard shift, as with --shift fixed",
                    w, h, work.expected, k_total)
    # the stripe's glow, measured once for the whole scan. A turntable's on frames spread over the
    # turn (read here); a head's only rules the clear-frame search out (its step is several glows
    # wide), so the first chunk's work measures it on frames 0 and 1 from the stripe it finds there
    # (issue 23: no frame decoded twice, no detection of its own, nothing on the main thread)
    if settings.colour == "reproject" and not work.turntable:
        work.measure_in_first_chunk()
    if settings.colour == "reproject" and work.turntable:
        from lvlgpu.rangefinder.clear import CLEARANCE_FRAMES, sample_frames

        samples = np.stack([scanset.read_frame(int(k)) for k in sample_frames(first, stop, CLEARANCE_FRAMES)])
        if work.check_texture(samples):
            log.info("%s: dark frames, no texture pass: the points take the laser's own colour "
                     "(colour source \"laser\")", scanset.root)
        else:
            work.measure_clearance(samples)
    across = _AcrossTurn.start(work, settings, n_frames, tuple(scanset.shape))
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
            fut, c, k0, n = pending.popleft()
            part, sh, t = fut.result()
            stripes = part.pop("_stripes", None)
            if across is not None and stripes is not None:
                across.stripes[k0:k0 + n] = stripes
            if k0 > 0:  # before the chunk's release (its buffer may hold frame k0 - 1); pair
                # (k0 - 1, k0) is the last of the piece before. Position 0 waits for the turn's end.
                _colour_from_previous(work, part, reader.frame_before(k0), k=first + k0,
                                      dx_prev=float(shift_parts[-1].dx[-1]))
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
            if across is not None:
                across.keep(fr, k0, k1)
            if pool is None:
                fut = concurrent.futures.Future()
                fut.set_result(work(fr, k0, k1))
            else:
                fut = pool.submit(work, fr, k0, k1)
            pending.append((fut, k0 // chunk, k0, k1 - k0))
            while len(pending) > in_flight:
                collect()
            drain()
        while pending:
            collect()
        # position 0's previous frame is the turn's last (decoded last; None for a part of a turn)
        _colour_from_previous(work, parts[0], reader.frame_before(0), k=first,
                              dx_prev=float(shift_parts[-1].dx[-1]))
        timings["decode"] = reader.busy_s
    if bar is not None and hasattr(bar, "close"):
        bar.close()
    merged = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    shifts = ShiftResult(**{name: np.concatenate([getattr(s, name) for s in shift_parts])
                            for name in SHIFT_FIELDS})
    volume_counts = _working_volume(scanset, calibration, merged)  # before colours: fewer to finish
    across_counts = {}
    if across is not None:
        t_across = time.perf_counter()
        across_counts["colour_second_pass"] = across.finish(
            work, merged, lambda pos: scanset.read_frame(first + pos), first=first,
            whole_turn=(first, stop) == (0, k_total))
        timings["colour_second_pass"] = time.perf_counter() - t_across
    colour_counts = _finish_colours(merged, settings)
    timings["total"] = time.perf_counter() - t_start
    timings["overlap"] = max(0.0, 1.0 - timings["decode_wait"] / timings["decode"]) \
        if timings["decode"] > 0 else 0.0
    counts = {"frames": n_frames, "rows_analysed": int(n_frames * len(work.rows)),
              "points": int(len(merged["points"])), "pairs": int(len(shifts)),
              "reliable_pairs": int(shifts.reliable.sum()), "chunk_frames": chunk,
              "decode_threads": decode_threads, "compute_threads": compute_threads,
              "unsearchable_pairs": int(len(shifts)) if work.unsearchable else 0,
              "standard_shift_pairs": int(len(shifts) - shifts.reliable.sum()), **colour_counts,
              **volume_counts, **across_counts, "stripe_clearance_px": work.clearance,
              "stripe_gap_rows": int(timings.pop("stripe_gap_rows", 0)),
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
             "standard_shift_px": work.expected, "mount": scanset.config.scan.mount,
             "calibration": calibration_record(calibration, calibration_source)}
    return CloudResult(points=merged.pop("points"), colors=merged.pop("colors"), extra=merged,
                       stats=stats, shifts=shifts)


class _AcrossTurn:
    """A turntable's second colour pass (issue 30): the points their chunk left under the glow,
    coloured from the nearest frame of the whole turn where they lie clear
    (:func:`lvlgpu.rangefinder.clear.colour_across_turn`). While the scan streams by it keeps
    every chunk's stripes ((K, H) float32) and evenly spaced frames within
    ``clear.KEYFRAME_BYTES``; memory does not grow with K beyond the stripes."""

    def __init__(self, n_frames: int, shape: tuple[int, int]):
        from lvlgpu.rangefinder.clear import keyframe_positions

        h, w = shape
        self.stripes = np.full((n_frames, h), np.nan, np.float32)
        self.kept_at = keyframe_positions(n_frames, h * w * 3)
        self.kept = np.zeros((len(self.kept_at), h, w, 3), np.uint8)

    @classmethod
    def start(cls, work: ChunkWork, settings: CloudSettings, n_frames: int, shape):
        if not (work.turntable and settings.colour == "reproject" and work.clear_search):
            return None
        return cls(n_frames, shape)

    def keep(self, frames: np.ndarray, k0: int, k1: int) -> None:
        """Copy the kept positions among a chunk's frames k0..k1-1 (``frames`` holds them first)."""
        lo, hi = np.searchsorted(self.kept_at, [k0, k1])
        for slot in range(lo, hi):
            self.kept[slot] = frames[self.kept_at[slot] - k0]

    def finish(self, work: ChunkWork, merged: dict, read, *, first: int, whole_turn: bool) -> dict:
        """Recolour ``merged``'s under-glow points in place; the counts for summary.json."""
        from lvlgpu.rangefinder.clear import FILL_ROWS, colour_across_turn, fill_rows
        from lvlgpu.rangefinder.colour import SOURCE_CLEAR, SOURCE_GLOW

        glow = np.flatnonzero(merged["colour_source"] == SOURCE_GLOW)
        n_pos = len(self.stripes)
        counts = {"under_glow_before": int(glow.size), "cleared": 0,
                  "frames_kept": int(len(self.kept_at)), "frames_read_again": 0}
        if glow.size == 0:
            return counts
        phi = np.asarray(work.angles[first:first + n_pos], np.float64)
        colors, found, decodes = colour_across_turn(
            merged["points"][glow], merged["frame"][glow].astype(np.int64) - first,
            fill_rows(self.stripes, FILL_ROWS), phi, self.kept, self.kept_at, read,
            model=work.model, position_m=work.position_m, clearance=float(work.clearance),
            gamma=float(work.settings.gamma), period=n_pos if whole_turn else None,
            reach=max(1, n_pos // 4))
        got = glow[found]
        merged["colors"][got] = colors[found]
        merged["colour_source"][got] = SOURCE_CLEAR
        counts.update(cleared=int(found.sum()), frames_read_again=int(decodes))
        return counts


def _colour_from_previous(work: ChunkWork, part: dict, prev, *, k: int, dx_prev: float) -> None:
    """Colour the points of a piece's first frame k that leave frame k + 1 from frame k - 1
    (``prev``, (1, H, W, 3); None: not read, they stay uncoloured). A piece's kernels saw no
    frame before its first. ``dx_prev``: the shift of the pair (k - 1, k). Edits ``part``."""
    no_previous = part.pop("_no_previous", None)
    if prev is None or no_previous is None:
        return
    source = part["colour_source"]
    sel = np.flatnonzero(no_previous & (source == SOURCE_NONE))
    if len(sel) == 0:
        return
    colors, inside = work.colour_from_previous(prev, part["points"][sel], part["ppx"][sel],
                                               part["row"][sel], k=k, dx_prev=dx_prev)
    got = sel[inside]
    part["colors"][got] = colors[inside]
    source[got] = SOURCE_PREVIOUS


def _finish_colours(merged: dict, settings: CloudSettings) -> dict:
    """Count the points coloured from their previous frame and the uncoloured; drop these if asked.
    Edits ``merged`` in place.

    Returns:
        {"colour_from_previous_points", "uncoloured_points", "dropped_uncoloured_points"}.
    """
    source = merged["colour_source"]
    counts = {"colour_from_previous_points": int(np.count_nonzero(source == SOURCE_PREVIOUS)),
              "uncoloured_points": int(np.count_nonzero(source == SOURCE_NONE)),
              "dropped_uncoloured_points": 0,
              "colour_sources": {name: int(np.count_nonzero(source == code))
                                 for code, name in SOURCE_NAMES.items()}}
    if settings.drop_uncoloured and counts["uncoloured_points"]:
        keep = source != SOURCE_NONE
        for key in list(merged):
            merged[key] = merged[key][keep]
        counts["dropped_uncoloured_points"] = counts["uncoloured_points"]
    return counts


WORKING_FLOOR_M = 0.005  # the table top's points may lie this far below it (noise, a tilted table)


def _working_volume(scanset, calibration, merged) -> dict:
    """Drop a turntable scan's points outside its working volume (the wall, the floor); count them.

    The volume is the cylinder of ``working_volume`` on the table top, from ``WORKING_FLOOR_M``
    below it. Edits ``merged`` in place.

    Raises:
        InputError: no point lies inside (the volume's keys are named: a radius or a height
            that does not hold the object, or a calibration of another table).
    """
    scan = scanset.config.scan
    if scan.mount != "turntable":
        return {}
    radius, height = working_volume(scan, calibration)
    p = merged["points"]
    r2 = p[:, 0].astype(np.float64) ** 2 + p[:, 1].astype(np.float64) ** 2
    keep = (r2 <= radius * radius) & (p[:, 2] >= -WORKING_FLOOR_M) & (p[:, 2] <= height)
    n_in = int(np.count_nonzero(keep))
    if n_in == 0 and len(p):
        raise InputError(f"the working volume (radius {radius:g} m, height {height:g} m) holds none "
                         f"of the {len(p)} points", path=scanset.root / "scan.toml",
                         key="scan.working_radius_m")
    for key in list(merged):
        merged[key] = merged[key][keep]
    return {"background_points_dropped": int(len(p) - n_in),
            "working_volume": {"radius_m": radius, "height_m": height}}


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


def _scan_toml(scanset) -> str:
    """Where a scan set's [laser] index is read, for its errors (a stand-in scan set built in
    memory, as the benchmarks and tests make, has no folder)."""
    root = getattr(scanset, "root", None)
    return "scan.toml" if root is None else str(root / "scan.toml")


def calibration_in_force(scanset: ScanSet, settings: CloudSettings) -> tuple[CalibrationConfig, str]:
    """The camera model a scan set is processed with, and where it came from: ``--calibration
    FILE`` (the flag wins), the scan set's ``[calibration]`` table, or the ideal model ("ideal").

    Raises:
        InputError: the calibration's principal point lies outside the scan set's frames (a
            calibration of another camera, or of another resolution).
    """
    cfg = scanset.config
    turntable = cfg.scan.mount == "turntable"
    if settings.calibration is not None:
        cal, source = settings.calibration, settings.calibration_source or "--calibration"
        if turntable and cal.mount != "turntable" and settings.calibration_source:
            # a hand-written table without `mount`: read again as a turntable's (its
            # head_center_m is the table-top point, not moved along the axis)
            from lvlgpu.config import calibration_from_dict, load_toml

            data = load_toml(source)
            table = data.get("calibration")
            if isinstance(table, dict) and "mount" not in table:
                cal = calibration_from_dict({"calibration": {**table, "mount": "turntable"}},
                                            path=source)
    elif cfg.calibration is not None:
        cal, source = cfg.calibration, str(scanset.root / "scan.toml")
    elif turntable:
        raise InputError("a turntable scan needs the table's axis: a [calibration] table with "
                         "head_axis and head_center_m, or --calibration FILE",
                         path=scanset.root / "scan.toml", key="calibration.head_axis")
    else:
        return cfg.device.for_laser(cfg.laser.index, path=_scan_toml(scanset)), "ideal"
    cal = cal.for_laser(cfg.laser.index, path=_scan_toml(scanset))  # [laser] index
    h, w = scanset.shape
    if not (0 <= cal.cx < w and 0 <= cal.cy < h):
        raise InputError(f"principal point ({cal.cx:g}, {cal.cy:g}) lies outside the {w}x{h} "
                         f"frames of {scanset.root}", path=source, key="calibration.camera_matrix")
    return cal, source


def calibration_record(calibration, source: str) -> dict:
    """summary.json's record of the camera model used: its source and digest, and its values
    where it is not the ideal head."""
    record = {"source": source, "digest": calibration.digest()}
    if source != "ideal":
        record["values"] = calibration.to_dict()
    return record
