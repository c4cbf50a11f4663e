"""The benchmarked stages, each beside its baseline, on frames held in memory.

Every ``bench_*`` function measures one stage on one backend and returns a record (a dict, see
:func:`record`); the baseline is measured once per input and passed in, so every backend's figure
sits beside the same baseline of the same run.

Inputs (:class:`Frames`): frames rendered by the simulator once into memory (the paper's
2590x1942 scanner, or the test scanner at 648x486), ``n + 1`` of them: n frames are processed and
the last one is the "next frame" of the last pair. Where a scan set on disk is given (test size),
the whole ``scan_to_cloud`` runs end to end on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from lvlgpu.bench import baselines
from lvlgpu.bench.timing import Timing, measure
from lvlgpu.config import CloudSettings, ScanSetConfig


@dataclass(frozen=True)
class Frames:
    """Frames in memory and where they came from.

    Attributes:
        size: the size's name ("test", "paper", ...).
        config: the scanner (camera, laser, head, K).
        rgb: (n + 1, H, W, 3) uint8 RGB frames at head angles ``angles``.
        angles: (n + 1,) float64 head angle of each frame, radians.
        paths: the n + 1 frames as PNG files (for the decoding stage).
        scanset: a whole scan set on disk at this size (end to end), or None.
    """

    size: str
    config: ScanSetConfig
    rgb: np.ndarray
    angles: np.ndarray
    paths: tuple[Path, ...]
    scanset: Path | None = None

    @property
    def n(self) -> int:
        """Frames processed (the last frame is only the next frame of the last pair)."""
        return int(self.rgb.shape[0]) - 1

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])

    @property
    def expected_dx(self) -> float:
        return self.config.standard_shift_px


def record(stage: str, frames_or_size, backend, *, unit: str, items: int, ours: Timing,
           baseline: str, base: Timing | None, agreement: dict | None = None, note: str = "",
           extra: dict | None = None) -> dict:
    """One result row: our figure beside the baseline's, the speed-up and the agreement.

    ``ratio`` is baseline time / our time (> 1: ours is faster); ``compile_s`` is the first call
    minus the warm median (jit compilation on jax; caches and first allocations elsewhere).
    """
    size = frames_or_size if isinstance(frames_or_size, str) else frames_or_size.size
    row = {"stage": stage, "size": size, "backend": backend.name, "device": backend.device,
           "unit": unit, "items": int(items),
           "ours": dict(ours.summary(), rate_per_s=items / ours.median_s if ours.median_s else None,
                        per_item_ms=1e3 * ours.median_s / items if items else None,
                        compile_s=max(0.0, ours.first_s - ours.median_s)),
           "baseline": None if base is None else dict(
               base.summary(), name=baseline, rate_per_s=items / base.median_s if base.median_s else None,
               per_item_ms=1e3 * base.median_s / items if items else None),
           "ratio": None if base is None else base.median_s / ours.median_s,
           "agreement": agreement or {}, "note": note}
    if base is None:
        row["baseline"] = {"name": baseline, "skipped": note or "not measured"}
    if not isinstance(frames_or_size, str):
        row["frame_px"] = [frames_or_size.shape[1], frames_or_size.shape[0]]
    if extra:
        row.update(extra)
    return row


# -- frame decoding -----------------------------------------------------------------------------

def bench_decode(fr: Frames, *, repeat: int, numpy_backend) -> dict:
    """lvlgpu.io.images.read_image_rgb (checks included) vs cv2.imread alone, per frame."""
    from lvlgpu.io.images import read_image_rgb

    paths = fr.paths[:fr.n]
    ours = measure(lambda: [read_image_rgb(p) for p in paths], repeat=repeat)
    base = measure(lambda: [baselines.decode_frame(p) for p in paths], repeat=repeat)
    same = all(np.array_equal(a, b) for a, b in zip(ours.result, base.result))
    return record("decode", fr, numpy_backend, unit="frames", items=len(paths), ours=ours,
                  baseline="cv2.imread", base=base, agreement={"identical": bool(same)})


# -- laser --------------------------------------------------------------------------------------

def _chunks(n: int, size: int):
    return [(k, min(k + size, n)) for k in range(0, n, size)]


def chunk_frames(fr: Frames, settings: CloudSettings) -> int:
    """Frames per compute chunk, as the pipeline picks it for this frame size."""
    from lvlgpu.engine.cloud import chunk_size

    return chunk_size(settings, fr.shape)


def bench_laser(fr: Frames, *, repeat: int, settings: CloudSettings, numpy_backend) -> tuple[dict, np.ndarray]:
    """detect_laser (numpy + OpenCV, chunked as in the pipeline) vs the plain per-frame detector.

    Returns:
        The record and the (n, H) laser columns found (input of the later stages).
    """
    from lvlgpu.rangefinder.laser import detect_laser

    color = fr.config.laser.color
    parts = _chunks(fr.n, chunk_frames(fr, settings))

    def ours_fn():
        return np.concatenate([detect_laser(fr.rgb[a:b], color=color).u for a, b in parts])

    ours = measure(ours_fn, repeat=repeat)
    base = measure(lambda: np.stack([baselines.plain_laser(f, color=color) for f in fr.rgb[:fr.n]]),
                   repeat=repeat)
    u, ub = ours.result, base.result
    found = np.isfinite(u)
    both = found & np.isfinite(ub)
    agree = float((np.abs(u[both] - ub[both]) <= 1.0).sum() / max(1, found.sum()))
    rec = record("laser", fr, numpy_backend, unit="frames", items=fr.n, ours=ours,
                 baseline="plain per-frame laser (colour difference, row argmax)", base=base,
                 agreement={"rows_found": int(found.sum()), "rows_found_baseline": int(np.isfinite(ub).sum()),
                            "fraction_within_1px": agree},
                 extra={"rows_per_s": fr.n * fr.shape[0] / ours.median_s})
    return rec, u


# -- shift --------------------------------------------------------------------------------------

def grey_frames(fr: Frames) -> np.ndarray:
    from lvlgpu.rangefinder.shift import shift_grey

    return shift_grey(fr.rgb, laser_color=fr.config.laser.color)


def shift_baseline(fr: Frames, grey: np.ndarray, *, repeat: int) -> Timing:
    """OpenCV's windowed matchTemplate on each pair (k, k + 1), the window of ours."""
    from lvlgpu.rangefinder.shift import match_geometry

    g = match_geometry(fr.shape, expected_dx=fr.expected_dx)
    return measure(lambda: np.array([baselines.matchtemplate_shift(grey[k], grey[k + 1], g)[0]
                                     for k in range(fr.n)]), repeat=repeat)


def bench_shift(fr: Frames, be, grey: np.ndarray, base: Timing, *, repeat: int) -> dict:
    """estimate_shifts (coarse-to-fine NCC on the backend, grey frames resident) vs matchTemplate.

    Both are judged against the true shift at the image centre, f tan(phi_k+1 - phi_k) (the
    frames are rendered at the nominal angles): ours with its perspective correction
    (``f_px``), the baseline's full-template peak minus the same correction for its template.
    """
    from lvlgpu.rangefinder.shift import estimate_shifts, match_geometry, perspective_bias

    f_px = fr.config.camera.f_px
    g_dev = be.asarray(grey)
    ours = measure(lambda: estimate_shifts(g_dev, expected_dx=fr.expected_dx, cyclic=False, f_px=f_px,
                                           to_numpy=be.to_numpy), repeat=repeat, backend=be)
    sh = ours.result
    g = match_geometry(fr.shape, expected_dx=fr.expected_dx)
    baseline_dx = base.result - perspective_bias(g, width=fr.shape[1], f_px=f_px, expected_dx=fr.expected_dx)
    truth = f_px * np.tan(np.diff(fr.angles[:fr.n + 1]))
    rel = sh.reliable

    def worst(a):
        return float(np.max(np.abs(a[rel]))) if rel.any() else None

    return record("shift", fr, be, unit="pairs", items=fr.n, ours=ours,
                  baseline="cv2.matchTemplate TM_CCOEFF_NORMED per pair (same window)", base=base,
                  agreement={"pairs_reliable": int(rel.sum()),
                             "max_abs_err_px": worst(sh.dx - truth),
                             "baseline_max_abs_err_px": worst(baseline_dx - truth),
                             "max_abs_dx_diff_px": worst(sh.dx - baseline_dx)})


# -- triangulation and colour -------------------------------------------------------------------

def _scanner(fr: Frames) -> dict:
    cam, las, scan = fr.config.camera, fr.config.laser, fr.config.scan
    return {"f_px": cam.f_px, "cx": cam.cx, "cy": cam.cy, "baseline_m": las.baseline_m,
            "position_m": scan.position_m}


def triangulate_baseline(fr: Frames, u: np.ndarray, *, repeat: int) -> Timing:
    kw = _scanner(fr)
    return measure(lambda: np.stack([baselines.plain_triangulate(u[k], float(fr.angles[k]), **kw)
                                     for k in range(fr.n)]), repeat=repeat)


def bench_triangulate(fr: Frames, be, u: np.ndarray, base: Timing, *, repeat: int,
                      geometry: str = "exact") -> dict:
    """triangulate (jit on jax, inputs resident) vs the per-frame numpy formula."""
    from lvlgpu.rangefinder.chunk import _placer

    place = _placer(be, geometry, **_scanner(fr))
    u_dev = be.asarray(u)
    a_dev = be.asarray(fr.angles[:fr.n])
    ours = measure(lambda: be.block(place(u_dev, a_dev)[0]), repeat=repeat, backend=be)
    got = be.to_numpy(ours.result).astype(np.float64)
    ref = base.result
    ok = np.isfinite(ref[..., 0]) & np.isfinite(got[..., 0])
    n_pts = int(np.isfinite(got[..., 0]).sum())
    return record("triangulate", fr, be, unit="points", items=max(1, n_pts), ours=ours,
                  baseline="plain numpy eq. 1-9 per frame", base=base,
                  agreement={"max_abs_diff_m": float(np.abs(got[ok] - ref[ok]).max()) if ok.any() else None,
                             "same_valid": bool(np.array_equal(np.isfinite(got[..., 0]),
                                                               np.isfinite(ref[..., 0])))})


@dataclass(frozen=True)
class _Points:
    fi: np.ndarray
    ri: np.ndarray
    u: np.ndarray
    pts: np.ndarray


def laser_points(fr: Frames, u: np.ndarray) -> _Points:
    """The found laser pixels of the n frames and their (exact-geometry) points, numpy."""
    from lvlgpu.rangefinder.triangulate import triangulate

    kw = _scanner(fr)
    p = triangulate(u, angles_rad=fr.angles[:fr.n], geometry="exact", **kw)
    fi, ri = np.nonzero(np.isfinite(p[..., 0]))
    return _Points(fi, ri, u[fi, ri], p[fi, ri].astype(np.float32))


def colour_baseline(fr: Frames, lp: _Points, dx: np.ndarray, *, repeat: int) -> Timing:
    """cv2.remap of frame k + 1 at (u + dx_k, v), frame by frame (eq. 10)."""
    def fn():
        out = np.empty((len(lp.fi), 3), np.uint8)
        for k in range(fr.n):
            sel = np.flatnonzero(lp.fi == k)
            out[sel] = baselines.plain_colour(fr.rgb[k + 1], lp.u[sel], lp.ri[sel].astype(np.float32), dx[k])
        return out

    return measure(fn, repeat=repeat)


def bench_colour(fr: Frames, be, lp: _Points, shifts, base: Timing, *, repeat: int,
                 settings: CloudSettings) -> dict:
    """The pipeline's colour step (reprojection by default; host in, host out) vs cv2.remap."""
    from lvlgpu.rangefinder.chunk import _colour

    kw = _scanner(fr)
    nxt = fr.rgb[1:]
    angles = fr.angles[:fr.n]
    ours = measure(lambda: _colour(be, settings, nxt, lp.fi, lp.ri, lp.u, lp.pts, shifts, angles,
                                   f_px=kw["f_px"], cx=kw["cx"], cy=kw["cy"], position_m=kw["position_m"]),
                   repeat=repeat, backend=be)
    diff = np.abs(ours.result.astype(np.int16) - base.result.astype(np.int16))
    # eq. 10 itself (the "shift" mode) is the baseline's maths: it must agree to rounding
    by_shift = _colour(be, replace(settings, colour="shift"), nxt, lp.fi, lp.ri, lp.u, lp.pts, shifts,
                       angles, f_px=kw["f_px"], cx=kw["cx"], cy=kw["cy"], position_m=kw["position_m"])
    d_shift = np.abs(by_shift.astype(np.int16) - base.result.astype(np.int16))
    return record("colour", fr, be, unit="points", items=max(1, len(lp.fi)), ours=ours,
                  baseline="cv2.remap of frame k+1 at (u + dx, v) per frame", base=base,
                  agreement={"mode": settings.colour,
                             "median_abs_diff": float(np.median(diff)) if diff.size else None,
                             "p95_abs_diff": float(np.percentile(diff, 95)) if diff.size else None,
                             "shift_mode_max_abs_diff": int(d_shift.max()) if d_shift.size else None})


# -- the whole cloud stage ----------------------------------------------------------------------

class _FramesScanSet:
    """The bench's frames in memory as the first n + 1 frames of a scan set of K steps."""

    def __init__(self, fr: Frames):
        self.config = fr.config
        self._fr = fr

    def __len__(self) -> int:
        return self.config.scan.steps

    @property
    def shape(self) -> tuple[int, int]:
        return self._fr.shape

    def angles_rad(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.config.scan.angles_deg(), np.float64))

    def read_frame(self, k: int) -> np.ndarray:
        return self._fr.rgb[k]


def cloud_compute(fr: Frames, be, settings: CloudSettings):
    """The pipeline's compute beyond decoding: :func:`scan_to_cloud` on the frames in memory.

    Frames 0..n-1 of the turn (``scan_to_cloud(..., frames=(0, n))``), so the same chunks,
    crops, threads and kernels run as on a scan set; "decoding" is a lookup. Returns
    (points (N, 3) float32, colors (N, 3) uint8).
    """
    from lvlgpu.engine.cloud import scan_to_cloud

    res = scan_to_cloud(_FramesScanSet(fr), settings, frames=(0, fr.n))
    return res.points, res.colors


def cloud_loop_baseline(fr: Frames, *, repeat: int) -> Timing:
    """The plain per-frame loop on the frames in memory (no decoding)."""
    from lvlgpu.rangefinder.shift import match_geometry

    g = match_geometry(fr.shape, expected_dx=fr.expected_dx)
    kw = _scanner(fr)
    return measure(lambda: baselines.plain_cloud_loop(fr.rgb.__getitem__, fr.n, angles=fr.angles,
                                                      color=fr.config.laser.color, geometry=g, **kw),
                   repeat=repeat)


def bench_cloud_compute(fr: Frames, be, base: Timing, *, repeat: int, settings: CloudSettings) -> dict:
    """Per-frame compute beyond decoding: our chunked stages vs the plain per-frame loop."""
    ours = measure(lambda: cloud_compute(fr, be, settings), repeat=repeat, backend=be)
    n_ours, n_base = len(ours.result[0]), len(base.result[0])
    return record("cloud_compute", fr, be, unit="frames", items=fr.n, ours=ours,
                  baseline="plain per-frame loop (numpy + OpenCV), frames in memory", base=base,
                  agreement={"points": n_ours, "points_baseline": n_base,
                             "points_ratio": n_ours / max(1, n_base)},
                  extra={"points_per_s": n_ours / ours.median_s})


def bench_cloud_end_to_end(fr: Frames, be, base: Timing, decode: Timing, *, repeat: int,
                           settings: CloudSettings) -> dict:
    """scan_to_cloud on the whole scan set on disk vs the plain loop decoding as it goes."""
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.engine.cloud import scan_to_cloud

    scanset = ScanSet(fr.scanset)
    k = len(scanset)
    ours = measure(lambda: scan_to_cloud(scanset, settings), repeat=repeat, backend=be)
    res = ours.result
    n_base = len(base.result[0])
    return record("cloud", fr, be, unit="frames", items=k, ours=ours,
                  baseline="plain per-frame loop with cv2.imread", base=base,
                  agreement={"points": len(res.points), "points_baseline": n_base,
                             "points_ratio": len(res.points) / max(1, n_base)},
                  extra={"points_per_s": len(res.points) / ours.median_s,
                         "pairs_per_s": len(res.shifts) / ours.median_s,
                         "decode_only": dict(decode.summary(), rate_per_s=k / decode.median_s),
                         "ratio_to_decode_only": ours.median_s / decode.median_s,
                         "stage_timings_s": res.stats.get("timings", {})})


def end_to_end_baselines(fr: Frames, *, repeat: int) -> tuple[Timing, Timing]:
    """(plain loop decoding each frame, decoding alone) over the scan set on disk."""
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.rangefinder.shift import match_geometry

    scanset = ScanSet(fr.scanset)
    k = len(scanset)
    paths = [scanset.frame_path(i) for i in range(k)]
    angles = scanset.angles_rad()
    g = match_geometry(scanset.shape, expected_dx=fr.expected_dx)
    kw = _scanner(fr)
    loop = measure(lambda: baselines.plain_cloud_loop(lambda i: baselines.decode_frame(paths[i]), k,
                                                      angles=angles, color=fr.config.laser.color,
                                                      geometry=g, next_index=lambda i: (i + 1) % k,
                                                      **kw), repeat=repeat)
    decode = measure(lambda: [baselines.decode_frame(p) for p in paths], repeat=repeat)
    return loop, decode


# -- level path ---------------------------------------------------------------------------------

def scatter_inputs(n_points: int, *, seed: int = 0):
    """(index, depth, colors, size): n points in about n / 50 cells, a level image's load."""
    rng = np.random.default_rng(seed)
    size = max(1, n_points // 50)
    idx = rng.integers(0, size, n_points)
    depth = 1.2 + 0.1 * rng.random(n_points)
    colors = rng.integers(0, 256, (n_points, 3), dtype=np.uint8)
    return idx, depth, colors, size


def bench_scatter_mean(inputs, be, base: Timing, *, repeat: int) -> dict:
    """lvlgpu.levels.scatter_mean (inputs resident on the backend) vs five np.bincount calls."""
    from lvlgpu.levels import scatter_mean

    idx, depth, colors, size = inputs
    if be.name == "jax":
        import jax

        with jax.enable_x64(True):
            args = (be.asarray(idx), be.asarray(depth), be.asarray(colors))
    else:
        args = (be.asarray(idx), be.asarray(depth), be.asarray(colors))
    ours = measure(lambda: scatter_mean(*args, size=size, backend=be.name, device=be.device),
                   repeat=repeat, backend=be)
    cnt, d, rgb = base.result
    m = ours.result
    occ = cnt > 0
    return record("scatter_mean", "points", be, unit="points", items=len(idx), ours=ours,
                  baseline="np.bincount x5", base=base,
                  agreement={"same_counts": bool(np.array_equal(m.count, cnt)),
                             "max_abs_depth_diff_m": float(np.abs(m.depth[occ] - d[occ]).max()),
                             "max_abs_color_diff": float(np.abs(m.color[occ] - rgb[occ]).max())},
                  extra={"cells": size})


def planes_inputs(n_points: int):
    """The simulator's room as a rotated noisy cloud: (points, colors, truth)."""
    from lvlgpu.sim import sample_room_cloud

    return sample_room_cloud(n_points, yaw_deg=23.5, tilt_deg=3.2, noise_m=0.003, seed=7)


def open3d_baseline(points: np.ndarray, *, repeat: int) -> tuple[Timing | None, str]:
    ok, why = baselines.open3d_available()
    if not ok:
        return None, f"skipped: Open3D does not import ({why})"
    return measure(lambda: baselines.open3d_planes(points), repeat=repeat), f"open3d {why}"


def bench_planes(inputs, be, base: Timing | None, note: str, *, repeat: int) -> dict:
    """extract_planes (rotation, levels, level images, elements, polygons) vs Open3D's patches."""
    from lvlgpu.config import LevelSettings
    from lvlgpu.planes import extract_planes

    pts, cols, truth = inputs
    settings = LevelSettings(backend=be.name, device=be.device)
    ours = measure(lambda: extract_planes(pts, cols, settings=settings), repeat=repeat, backend=be)
    n_truth = len(truth.get("planes", [])) if isinstance(truth, dict) else None
    return record("planes", "points", be, unit="points", items=len(pts), ours=ours,
                  baseline="open3d detect_planar_patches", base=base,
                  agreement={"planes": len(ours.result.planes), "truth_planes": n_truth,
                             "open3d_patches": None if base is None else len(base.result)},
                  note=note, extra={"stage_timings_s": ours.result.timings_s})


def must_show(rows: list[dict]) -> dict:
    """The issue's CPU targets at 2590x1942 from this run's rows (numpy backend on the CPU)."""
    def find(stage):
        for r in rows:
            if r["stage"] == stage and r["size"] == "paper" and r["backend"] == "numpy":
                return r
        return None

    out = {}
    sh = find("shift")
    if sh is not None:
        ours, base = sh["ours"]["per_item_ms"], sh["baseline"]["per_item_ms"]
        out["shift_per_pair_ms"] = {"ours": ours, "opencv_matchtemplate": base, "pass": ours <= base}
    cc = find("cloud_compute")
    if cc is not None:
        ms = cc["ours"]["per_item_ms"]
        out["compute_per_frame_ms"] = {"ours": ms, "target": 30.0, "pass": ms <= 30.0}
    best = {}
    for r in rows:
        if r["stage"] in ("shift", "cloud_compute") and r["size"] == "paper" and math.isfinite(
                r["ours"]["per_item_ms"] or math.inf):
            key = r["stage"]
            if key not in best or r["ours"]["per_item_ms"] < best[key]["per_item_ms"]:
                best[key] = {"backend": r["backend"], "device": r["device"],
                             "per_item_ms": r["ours"]["per_item_ms"]}
    if best:
        out["fastest_backend"] = best
    return out
