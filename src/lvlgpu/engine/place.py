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
    ("scanset", "cloud" or "e57"), points, colours, frames, its prior (a scan set's scan.toml pose
    and sigmas, an E57 scan's pose; None for a cloud file), for an E57 scan its pose (the scan's own
    frame -> the file's common frame, in which ``points`` are), and a scan's (frame, row)."""

    path: str
    kind: str
    points: np.ndarray
    colors: np.ndarray | None
    frames: int = 0
    pose: np.ndarray | None = None
    prior: object = None
    scan: tuple | None = None  # (frame, row) of a scan set's cloud (or a cloud file with them)
    posed: bool = True  # False: a turntable's scan set, its cloud in the table's frame (no site pose)

    @property
    def has_pose(self) -> bool:
        return (self.kind == "scanset" and self.posed) or self.pose is not None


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

        from lvlgpu.register.posegraph import Prior

        scan = ScanSet(p)
        cloud = scan_to_cloud(scan, cloud_settings or CloudSettings(), progress=progress)
        sc = scan.config.scan
        if sc.mount == "turntable":  # the object in the table's frame: each placement of it on the
            # table is a pose nothing measured, so it registers as a cloud file does (no prior)
            return [PlaceInput(str(p), "scanset", np.asarray(cloud.points), cloud.colors, len(scan),
                               scan=scan_of(cloud.extra), posed=False)]
        prior = Prior(tuple(sc.position_m), sc.position_sigma_m, sc.heading_sigma_deg, sc.tilt_sigma_deg,
                      sc.height_sigma_m)
        return [PlaceInput(str(p), "scanset", np.asarray(cloud.points), cloud.colors, len(scan), prior=prior,
                           scan=scan_of(cloud.extra))]
    if Path(p).suffix.lower() == ".e57":
        return _e57_inputs(p)
    cloud = read_cloud(p)
    return [PlaceInput(str(p), "cloud", np.asarray(cloud.points), cloud.colors, scan=scan_of(cloud.extra))]


def _e57_inputs(path: str) -> list[PlaceInput]:
    """One position per scan of an E57 file, in its common frame (the scan's pose applied)."""
    from lvlgpu.io.e57 import read_e57_scans
    from lvlgpu.register.posegraph import Prior

    # the scan's pose is the prior: its station (the pose's translation) within the default sigmas
    return [PlaceInput(f"{path}#{k}", "e57", scan.points, scan.colors, pose=scan.pose,
                       prior=None if scan.pose is None else Prior(tuple(float(v) for v in scan.pose[:3, 3])))
            for k, scan in enumerate(read_e57_scans(path))]


def _num(v):
    return None if v is None or not np.isfinite(v) else float(v)


def _matrix(pose):
    return None if pose is None else [[float(v) for v in row] for row in pose]


def _head(inp: PlaceInput, pose) -> list[float] | None:
    """The registered head position in the site frame (a cloud file: its cloud's centre)."""
    if pose is None:
        return None
    p = np.asarray(inp.prior.position_m if inp.prior is not None else np.mean(inp.points, axis=0), np.float64)
    return [float(v) for v in pose[:3, :3] @ p + pose[:3, 3]]


def link_records(reg) -> list[dict]:
    """registration.json's links: every candidate pair tried, kept or not, and why."""
    out = []
    for link in reg.links:
        e = link.get("edge")
        rec = {"inputs": list(link["inputs"]), "kept": bool(link["kept"]), "reason": link.get("reason"),
               "matrix": _matrix(e.pose) if e is not None else None,
               "rmse_m": _num(link.get("rmse_m")), "overlap": _num(link.get("overlap")),
               "prior_overlap": _num(link.get("prior_overlap")),
               "strength": _num(e.strength) if e is not None else None,
               "free": list(e.free) if e is not None else [],
               "residual_m": _num(link.get("residual_m")), "residual_deg": _num(link.get("residual_deg"))}
        out.append(rec)
    return out


def registration_document(inputs: list[PlaceInput], reg) -> dict:
    """registration.json (CONVENTIONS.md): each input's matrix into the reference input's frame,
    its 1-sigma and the axes left to its prior; the pairs used and every link tried."""
    part_of = {k: p for p, part in enumerate(reg.parts) for k in part}
    n = len(inputs)
    sigma_m = reg.sigma_m or [None] * n
    sigma_deg = reg.sigma_deg or [None] * n
    free = reg.unconstrained or [[] for _ in range(n)]
    return {
        "reference": int(reg.reference),
        "inputs": [{"path": inp.path, "kind": inp.kind, "points": int(len(inp.points)), "matrix": _matrix(pose),
                    "rmse_m": _num(rmse), "overlap": float(ov), "merged": pose is not None,
                    "sigma_m": None if sm is None else [_num(v) for v in sm],
                    "sigma_deg": None if sd is None else [_num(v) for v in sd],
                    "unconstrained": list(fr), "part": part_of.get(k),
                    "position_m": _head(inp, pose)}
                   for k, (inp, pose, rmse, ov, sm, sd, fr) in enumerate(zip(inputs, reg.poses, reg.rmse_m,
                                                                         reg.overlap, sigma_m, sigma_deg, free))],
        "pairs": [{"inputs": [e.i, e.j], "matrix": _matrix(e.pose),
                   "rmse_m": float(e.rmse_m), "overlap": float(e.overlap)} for e in reg.edges],
        "links": link_records(reg),
        "parts": [[int(k) for k in part] for part in reg.parts],
        "candidates": int(reg.candidates),
        "variance_factor": list(reg.variance_factor),
        "contradictions": list(reg.contradictions),
        "loop_check": reg.loop_check,
        "warnings": list(reg.warnings),
        "timings_s": {k: round(v, 4) for k, v in reg.timings_s.items()},
    }


def _write_registration(folder: Path, inputs: list[PlaceInput], reg, *, merge_voxel_m: float | None = None,
                        clouds: bool = False, report: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """merged.ply (thinned where positions overlap with ``merge_voxel_m``), registration.json, and
    (``clouds``) clouds/NN-name.ply: each placed input's cloud in the site frame."""
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.register import apply_pose, merge_clouds

    pts, cols, src = merge_clouds([i.points for i in inputs], reg.poses, [i.colors for i in inputs],
                                  voxel_m=merge_voxel_m)
    write_cloud(folder / "merged.ply", pts.astype(np.float32), cols, extra={"source": src})
    _write_merged_e57(folder / "merged.e57", inputs, reg.poses)
    if clouds:
        (folder / "clouds").mkdir(exist_ok=True)
        for k, (inp, pose) in enumerate(zip(inputs, reg.poses)):
            if pose is not None:
                write_cloud(folder / "clouds" / _safe_name(k, inp.path), apply_pose(pose, inp.points).astype(np.float32),
                            inp.colors)
    doc = registration_document(inputs, reg)
    write_text_atomic(folder / "registration.json", json.dumps(doc, indent=1) + "\n")
    if clouds and report:
        from lvlgpu.report.registration import registration_page

        write_text_atomic(folder / "report.html", registration_page(doc, f"{len(inputs)} positions"))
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
    if len([p for p in reg.parts if len(p) > 1]) > 1:
        for p, part in enumerate(reg.parts):
            if len(part) > 1:
                log.error("part %d: %s", p + 1, ", ".join(inputs[k].path for k in part))
        log.error("the positions fall into %d parts that share no overlap; each part is registered on its own",
                  len(reg.parts))


def registration_failed(reg) -> bool:
    """Exit 1: an input overlaps nothing, or the graph falls into parts."""
    return bool(reg.failed) or len(reg.parts) > 1


def _register(inputs: list[PlaceInput], settings, workers: int, client):
    from lvlgpu.register import register_clouds

    return register_clouds([i.points for i in inputs], has_pose=[i.has_pose for i in inputs],
                           priors=[i.prior for i in inputs], names=[i.path for i in inputs], settings=settings,
                           workers=workers, client=client)


def register_inputs(paths: list[str], out_dir: str | Path, *, settings=None,
                    cloud_settings: CloudSettings | None = None, progress=None, workers: int = 1,
                    client=None, merge_voxel_m: float | None = None):
    """``lvlgpu register``: returns the Registration (``failed`` lists inputs left out).

    Writes OUT/registration.json, OUT/merged.ply, OUT/clouds/ (each position in the site frame) and
    OUT/report.html (the positions and links seen from above, the link table).
    """
    out_dir = check_output_dir(out_dir)
    inputs = load_inputs(paths, cloud_settings=cloud_settings, progress=progress)
    reg = _register(inputs, settings, workers, client)
    with atomic_dir(out_dir) as tmp:
        _write_registration(tmp, inputs, reg, merge_voxel_m=merge_voxel_m, clouds=True, report=True)
    _report_failed(inputs, reg)
    return reg


def _safe_name(k: int, path: str) -> str:
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(path).name) or "input"
    return f"{k:02d}-{stem}.ply"


def run_place(paths: list[str], out_dir: str | Path, *, settings=None,
              cloud_settings: CloudSettings | None = None, level_settings: LevelSettings | None = None,
              progress=None, report: bool = True, workers: int = 1, client=None,
              merge_voxel_m: float | None = None, floor_plan_settings=None) -> dict:
    """``lvlgpu run A B ...``: clouds, registration, merged cloud, and the planes of the merged cloud.

    ``floor_plan_settings`` (a :class:`lvlgpu.planes.floorplan.FloorPlanSettings`): also the merged
    cloud's floor plan, OUT/floor-plan.json, .svg and .dxf, with the registered head positions.

    OUT/clouds/NN-name.ply (each input's cloud in the site frame), OUT/registration.json, OUT/merged.ply,
    OUT/cloud.ply (the merged cloud), the planes outputs of ``lvlgpu run`` and (``report``)
    OUT/report.html of the merged cloud and its planes; a wall seen from two positions is one
    plane, its area what both saw together.
    """
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.planes import write_planes_outputs
    from lvlgpu.planes import extract_planes

    cloud_settings = cloud_settings or CloudSettings()
    level_settings = level_settings or LevelSettings(backend=cloud_settings.backend, device=cloud_settings.device)
    t0 = time.perf_counter()
    out_dir = check_output_dir(out_dir)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    inputs = load_inputs(paths, cloud_settings=cloud_settings, progress=progress)
    timings["clouds_s"] = time.perf_counter() - t
    t = time.perf_counter()
    reg = _register(inputs, settings, workers, client)
    timings["register_s"] = time.perf_counter() - t
    with atomic_dir(out_dir) as tmp:
        pts, cols = _write_registration(tmp, inputs, reg, merge_voxel_m=merge_voxel_m, clouds=True)
        t = time.perf_counter()
        scan = merged_scan(inputs, reg)
        if scan is not None and len(scan[0]) != len(pts):  # thinned where positions overlap
            scan = None
        planes = extract_planes(pts, cols, settings=level_settings, progress=progress, scan=scan)
        timings["planes_s"] = time.perf_counter() - t
        write_cloud(tmp / "cloud.ply", pts.astype(np.float32), cols)
        write_planes_outputs(tmp, planes, cloud_points=pts, cloud_colors=cols)
        plan = None
        if floor_plan_settings is not None:
            t = time.perf_counter()
            plan = _floor_plans(tmp, inputs, reg, pts, planes, settings=floor_plan_settings,
                                level_settings=level_settings, merge_voxel_m=merge_voxel_m)
            timings["floor_plan_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t0
        summary = {"inputs": [i.path for i in inputs], "reference": reg.reference,
                   "failed": [inputs[k].path for k in reg.failed],
                   "parts": [[inputs[k].path for k in part] for part in reg.parts], "points": int(len(pts)),
                   "frames": int(sum(i.frames for i in inputs)),
                   "planes": len(planes.planes), "timings": {k: round(v, 4) for k, v in timings.items()},
                   "settings": {"cloud": asdict(cloud_settings), "levels": asdict(level_settings),
                                "register": asdict(settings) if settings is not None else None}}
        if plan is not None:
            from lvlgpu.planes.floorplan import floor_plan_summary

            summary["floor_plan"] = floor_plan_summary(plan)
        if report:
            from types import SimpleNamespace

            from lvlgpu.report import write_report

            t = time.perf_counter()
            names = ", ".join(Path(i.path).name for i in inputs)
            write_report(tmp, summary, cloud=SimpleNamespace(points=pts, colors=cols), planes=planes,
                         title=f"{len(inputs)} positions: {names}",
                         registration=registration_document(inputs, reg))
            summary["timings"]["report_s"] = round(time.perf_counter() - t, 4)
        write_text_atomic(tmp / "summary.json", json.dumps(summary, indent=2, default=str))
    _report_failed(inputs, reg)
    return summary


def _floor_plans(folder: Path, inputs: list[PlaceInput], reg, pts: np.ndarray, planes, *, settings,
                 level_settings: LevelSettings, merge_voxel_m: float | None = None):
    """FOLDER/floor-plan.json, .svg, .dxf: the merged cloud's plan, each position numbered by input.

    Where the campaign falls into parts (two or more with placed positions: the graph has no link
    between them, so they stand where their scan.toml poses put them relative to each other), each
    part also gets its own plan, FOLDER/floor-plan-part-N.json, .svg, .dxf (N: registration.json's
    ``parts[N - 1]``, as the log's "part N"), from its own positions' cloud and planes, its walls
    naming the merged cloud's planes.json ids; floor-plan.json marks the parts (``parts``, each
    position's ``part``). A part whose plan cannot be cut (no wall in its cut) is named in a warning
    and gets no files; the others are written. Returns the merged cloud's FloorPlan.
    """
    from types import SimpleNamespace

    from lvlgpu.errors import LvlgpuError
    from lvlgpu.io.floorplan import write_floor_plan, write_floor_plan_files
    from lvlgpu.planes import extract_planes
    from lvlgpu.planes.floorplan import floor_plan, floor_plan_summary
    from lvlgpu.register import merge_clouds

    heads = [_head(inp, pose) for inp, pose in zip(inputs, reg.poses)]  # None: not placed
    plan = floor_plan(pts, planes, positions=heads, settings=settings)
    placed = [(n, [k for k in part if reg.poses[k] is not None]) for n, part in enumerate(reg.parts, 1)]
    placed = [(n, part) for n, part in placed if part]
    if len(placed) > 1:
        entries = []
        for n, part in placed:
            names = [inputs[k].path for k in part]
            entry = {"part": n, "inputs": [int(k) for k in part], "names": names, "file": None}
            try:
                part_pts, part_cols, _ = merge_clouds([inputs[k].points for k in part], [reg.poses[k] for k in part],
                                                      [inputs[k].colors for k in part], voxel_m=merge_voxel_m)
                scan = merged_scan([inputs[k] for k in part], SimpleNamespace(poses=[reg.poses[k] for k in part]))
                if scan is not None and len(scan[0]) != len(part_pts):  # thinned where positions overlap
                    scan = None
                part_planes = extract_planes(part_pts, part_cols, settings=level_settings, scan=scan)
                part_plan = floor_plan(part_pts, part_planes, positions=[h if k in part else None
                                                                         for k, h in enumerate(heads)],
                                       settings=settings, plane_records=planes)
                part_plan.parts = [{"part": n, "inputs": entry["inputs"], "names": names, "file": None}]
                stem = f"floor-plan-part-{n}"
                write_floor_plan_files(folder, part_plan, stem=stem)
                entry["file"] = f"{stem}.json"
                entry.update({k: v for k, v in floor_plan_summary(part_plan).items()
                              if k in ("walls", "openings", "rooms", "area_m2", "dropped_walls")})
            except LvlgpuError as exc:
                entry["error"] = str(exc)
                log.warning("part %d (%s): no floor plan of its own: %s", n, ", ".join(names), exc)
            entries.append(entry)
        plan.parts = entries
        plan.warnings.append(f"the positions fall into {len(placed)} parts with no link between them: this plan "
                             "places them by their scan.toml poses relative to each other; "
                             "floor-plan-part-N.json is each part's own")
    write_floor_plan(folder, plan)
    return plan


def run_group(place_dir: str | Path, out_dir: str | Path, *, cloud_settings: CloudSettings | None = None,
              level_settings: LevelSettings | None = None, progress=None, report: bool = True) -> dict:
    """One place of ``lvlgpu batch --groups``: its scan sets through :func:`run_place`.

    Raises:
        LvlgpuError: when a scan set overlaps no other (after the others are written), so the
            batch counts the place as failed and names it.
    """
    from lvlgpu.engine.layout import group_scansets
    from lvlgpu.errors import LvlgpuError

    scansets = group_scansets(Path(place_dir))
    if len(scansets) < 2:
        raise InputError(f"a place needs two or more scan sets in it (found {len(scansets)})", path=place_dir)
    summary = run_place([str(s) for s in scansets], out_dir, cloud_settings=cloud_settings,
                        level_settings=level_settings, progress=progress, report=report)
    split = [p for p in summary["parts"] if len(p) > 1]
    if len(split) > 1 and not summary["failed"]:
        raise LvlgpuError(f"{place_dir}: the scan sets fall into {len(split)} parts that share no overlap ("
                          + "; ".join(", ".join(Path(x).name for x in p) for p in split)
                          + f"); each is registered on its own in {out_dir}")
    if summary["failed"]:
        raise LvlgpuError(f"{place_dir}: {', '.join(summary['failed'])} overlap(s) no other scan set of the "
                          f"place (left out; the others are merged in {out_dir})")
    return summary
