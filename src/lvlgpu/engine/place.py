"""Several scan positions of one place: their clouds, the registration, the merged cloud, planes.

``register_inputs`` is ``lvlgpu register`` (DIR/registration.json, DIR/merged.ply);
``run_place`` is ``lvlgpu run A B ...`` (that, plus each input's cloud and the planes of the
merged cloud in the ``lvlgpu run`` layout). Output folders are built under a temporary name and
renamed when complete.
"""

from __future__ import annotations

import json
import logging
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lvlgpu.config import CloudSettings, LevelSettings
from lvlgpu.errors import InputError
from lvlgpu.io.atomic import atomic_dir, check_output_dir, write_text_atomic

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class PlaceInput:
    """One position: its name (the path given; ``FILE.e57#K`` for scan K of an E57), kind
    ("scanset", "cloud" or "e57"), points, colours, frames, and for an E57 scan its pose (the scan's
    own frame -> the file's common frame, in which ``points`` are; None when the file gives none)."""

    path: str
    kind: str
    points: np.ndarray
    colors: np.ndarray | None
    frames: int = 0
    pose: np.ndarray | None = None
    scan: tuple | None = None  # (frame, row) of a scan set's cloud (or a cloud file with them)

    @property
    def has_pose(self) -> bool:
        return self.kind == "scanset" or self.pose is not None


def load_inputs(paths: list[str], *, cloud_settings: CloudSettings | None = None,
                progress=None) -> list[PlaceInput]:
    """Every path's positions (:func:`load_input`), two or more in all."""
    if len(paths) < 2 and not any(Path(p).suffix.lower() == ".e57" for p in paths):
        raise InputError(f"needs at least two inputs, got {len(paths)}", key="INPUT")
    out = []
    for p in paths:
        out.extend(load_input(p, cloud_settings=cloud_settings, progress=progress))
    if len(out) < 2:
        raise InputError(f"needs at least two positions, got {len(out)}", key="INPUT")
    return out


def load_input(p: str, *, cloud_settings: CloudSettings | None = None, progress=None) -> list[PlaceInput]:
    """A scan set folder becomes its cloud placed by its scan.toml; a cloud file is read as it is;
    each scan of an E57 file is one position placed by its pose (the prior)."""
    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.planes.extract import scan_of

    if Path(p).is_dir():
        from lvlgpu.rangefinder import scan_to_cloud

        scan = ScanSet(p)
        cloud = scan_to_cloud(scan, cloud_settings or CloudSettings(), progress=progress)
        return [PlaceInput(str(p), "scanset", np.asarray(cloud.points), cloud.colors, len(scan),
                           scan=scan_of(cloud.extra))]
    if Path(p).suffix.lower() == ".e57":
        return _e57_inputs(p)
    cloud = read_cloud(p)
    return [PlaceInput(str(p), "cloud", np.asarray(cloud.points), cloud.colors, scan=scan_of(cloud.extra))]


def _e57_inputs(path: str) -> list[PlaceInput]:
    """One position per scan of an E57 file, in its common frame (the scan's pose applied)."""
    from lvlgpu.io.e57 import read_e57_scans

    return [PlaceInput(f"{path}#{k}", "e57", scan.points, scan.colors, pose=scan.pose)
            for k, scan in enumerate(read_e57_scans(path))]


def registration_document(inputs: list[PlaceInput], reg) -> dict:
    """registration.json (CONVENTIONS.md): each input's matrix into the reference input's frame."""

    def num(v):
        return None if v is None or not np.isfinite(v) else float(v)

    return {
        "reference": int(reg.reference),
        "inputs": [{"path": inp.path, "kind": inp.kind, "points": int(len(inp.points)),
                    "matrix": None if pose is None else [[float(v) for v in row] for row in pose],
                    "rmse_m": num(rmse), "overlap": float(ov), "merged": pose is not None}
                   for inp, pose, rmse, ov in zip(inputs, reg.poses, reg.rmse_m, reg.overlap)],
        "pairs": [{"inputs": [e.i, e.j], "matrix": [[float(v) for v in row] for row in e.pose],
                   "rmse_m": float(e.rmse_m), "overlap": float(e.overlap)} for e in reg.edges],
        "warnings": list(reg.warnings),
        "timings_s": {k: round(v, 4) for k, v in reg.timings_s.items()},
    }


def _write_registration(folder: Path, inputs: list[PlaceInput], reg) -> tuple[np.ndarray, np.ndarray | None]:
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.register import merge_clouds

    pts, cols, src = merge_clouds([i.points for i in inputs], reg.poses, [i.colors for i in inputs])
    write_cloud(folder / "merged.ply", pts.astype(np.float32), cols, extra={"source": src})
    _write_merged_e57(folder / "merged.e57", inputs, reg.poses)
    doc = registration_document(inputs, reg)
    write_text_atomic(folder / "registration.json", json.dumps(doc, indent=1) + "\n")
    return pts, cols


def _write_merged_e57(path: Path, inputs: list[PlaceInput], poses: list) -> None:
    """merged.e57 (where pye57 is installed): one scan per merged position, stored in its own
    frame with its pose into the reference frame (an E57 scan keeps its own frame: its pose is
    the registration's after the file's), and its colour."""
    from lvlgpu.io.e57 import E57Scan, have_pye57, write_e57

    if not have_pye57():
        log.info("merged.e57 not written: pye57 is not installed (pip install 'lvlgpu[e57]')")
        return
    scans = []
    for inp, m in zip(inputs, poses):
        if m is None:
            continue
        m = np.asarray(m, np.float64)
        own = m if inp.pose is None else m @ inp.pose
        placed = inp.points @ m[:3, :3].T + m[:3, 3]
        scans.append(E57Scan(placed, inp.colors, None, own, Path(inp.path).name))
    write_e57(path, scans)


def merged_scan(inputs: list[PlaceInput], reg) -> tuple | None:
    """The merged cloud's (frame, row) (merge_clouds' order: the placed inputs), each input's
    frames numbered apart so no scan line has a neighbour from another position; None where a
    placed input has no scan organisation."""
    keep = [k for k, p in enumerate(reg.poses) if p is not None]
    if not keep or any(inputs[k].scan is None for k in keep):
        return None
    frames, rows, base = [], [], 0
    for k in keep:
        f, r = (np.asarray(a, np.int64) for a in inputs[k].scan)
        frames.append(f - f.min() + base)
        rows.append(r)
        base = int(frames[-1].max()) + 3  # a gap of two frames: no neighbours across it
    return np.concatenate(frames), np.concatenate(rows)


def _report_failed(inputs: list[PlaceInput], reg) -> None:
    for k in reg.failed:
        log.error("%s: overlaps no other input; left out of the merged cloud", inputs[k].path)


def register_inputs(paths: list[str], out_dir: str | Path, *, settings=None,
                    cloud_settings: CloudSettings | None = None, progress=None):
    """``lvlgpu register``: returns the Registration (``failed`` lists inputs left out)."""
    from lvlgpu.register import register_clouds

    out_dir = check_output_dir(out_dir)
    inputs = load_inputs(paths, cloud_settings=cloud_settings, progress=progress)
    reg = register_clouds([i.points for i in inputs], has_pose=[i.has_pose for i in inputs],
                          names=[i.path for i in inputs], settings=settings)
    with atomic_dir(out_dir) as tmp:
        _write_registration(tmp, inputs, reg)
    _report_failed(inputs, reg)
    return reg


def _safe_name(k: int, path: str) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(path).name) or "input"
    return f"{k:02d}-{stem}.ply"


def run_place(paths: list[str], out_dir: str | Path, *, settings=None,
              cloud_settings: CloudSettings | None = None, level_settings: LevelSettings | None = None,
              progress=None, report: bool = True) -> dict:
    """``lvlgpu run A B ...``: clouds, registration, merged cloud, and the planes of the merged cloud.

    OUT/clouds/NN-name.ply (each input's own cloud), OUT/registration.json, OUT/merged.ply,
    OUT/cloud.ply (the merged cloud), the planes outputs of ``lvlgpu run`` and (``report``)
    OUT/report.html of the merged cloud and its planes; a wall seen from two positions is one
    plane, its area what both saw together.
    """
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.planes import write_planes_outputs
    from lvlgpu.planes import extract_planes
    from lvlgpu.register import register_clouds

    cloud_settings = cloud_settings or CloudSettings()
    level_settings = level_settings or LevelSettings(backend=cloud_settings.backend, device=cloud_settings.device)
    t0 = time.perf_counter()
    out_dir = check_output_dir(out_dir)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    inputs = load_inputs(paths, cloud_settings=cloud_settings, progress=progress)
    timings["clouds_s"] = time.perf_counter() - t
    t = time.perf_counter()
    reg = register_clouds([i.points for i in inputs], has_pose=[i.has_pose for i in inputs],
                          names=[i.path for i in inputs], settings=settings)
    timings["register_s"] = time.perf_counter() - t
    with atomic_dir(out_dir) as tmp:
        (tmp / "clouds").mkdir()
        for k, inp in enumerate(inputs):
            write_cloud(tmp / "clouds" / _safe_name(k, inp.path), inp.points, inp.colors)
        pts, cols = _write_registration(tmp, inputs, reg)
        t = time.perf_counter()
        planes = extract_planes(pts, cols, settings=level_settings, progress=progress,
                                scan=merged_scan(inputs, reg))
        timings["planes_s"] = time.perf_counter() - t
        write_cloud(tmp / "cloud.ply", pts.astype(np.float32), cols)
        write_planes_outputs(tmp, planes, cloud_points=pts, cloud_colors=cols)
        timings["total_s"] = time.perf_counter() - t0
        summary = {"inputs": [i.path for i in inputs], "reference": reg.reference,
                   "failed": [inputs[k].path for k in reg.failed], "points": int(len(pts)),
                   "frames": int(sum(i.frames for i in inputs)),
                   "planes": len(planes.planes), "timings": {k: round(v, 4) for k, v in timings.items()},
                   "settings": {"cloud": asdict(cloud_settings), "levels": asdict(level_settings),
                                "register": asdict(settings) if settings is not None else None}}
        if report:
            from types import SimpleNamespace

            from lvlgpu.report import write_report

            t = time.perf_counter()
            names = ", ".join(Path(i.path).name for i in inputs)
            write_report(tmp, summary, cloud=SimpleNamespace(points=pts, colors=cols), planes=planes,
                         title=f"{len(inputs)} positions: {names}")
            summary["timings"]["report_s"] = round(time.perf_counter() - t, 4)
        write_text_atomic(tmp / "summary.json", json.dumps(summary, indent=2, default=str))
    _report_failed(inputs, reg)
    return summary


def run_group(place_dir: str | Path, out_dir: str | Path, *, cloud_settings: CloudSettings | None = None,
              level_settings: LevelSettings | None = None, progress=None, report: bool = True) -> dict:
    """One place of ``lvlgpu batch --groups``: its scan sets through :func:`run_place`.

    Raises:
        LvlgpuError: when a scan set overlaps no other (after the others are written), so the
            batch counts the place as failed and names it.
    """
    from lvlgpu.engine.batch import group_scansets
    from lvlgpu.errors import LvlgpuError

    scansets = group_scansets(Path(place_dir))
    if len(scansets) < 2:
        raise InputError(f"a place needs two or more scan sets in it (found {len(scansets)})", path=place_dir)
    summary = run_place([str(s) for s in scansets], out_dir, cloud_settings=cloud_settings,
                        level_settings=level_settings, progress=progress, report=report)
    if summary["failed"]:
        raise LvlgpuError(f"{place_dir}: {', '.join(summary['failed'])} overlap(s) no other scan set of the "
                          f"place (left out; the others are merged in {out_dir})")
    return summary
