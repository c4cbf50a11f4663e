"""One scan set to the ``lvlgpu run`` layout (CONVENTIONS.md, "Outputs of lvlgpu run").

OUT/cloud.ply, planes.json, planes.ply, planes.glb, levels/plane-NNN/, preview.png, summary.json,
report.html; a turntable's scan set also mesh.ply, mesh.stl and mesh.json (lvlgpu.mesh.job).
The folder is built under a temporary name beside OUT and renamed when complete, so a failed or
interrupted run leaves no partial output and an earlier OUT intact.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from lvlgpu.config import CloudSettings, LevelSettings
from lvlgpu.errors import InputError
from lvlgpu.io.atomic import atomic_dir, check_output_dir, write_text_atomic
from lvlgpu.io.atomic import json_default as _jsonable

OUTPUT_FILES = ("cloud.ply", "planes.json", "planes.ply", "planes.glb", "preview.png", "summary.json")


def scanset_working_radius(scanset_dir, cloud_settings: CloudSettings | None = None) -> float | None:
    """The working volume's radius of a turntable's scan set (``[scan]``, or its calibration's:
    ``cloud_settings.calibration`` wins over scan.toml's), or None for a rotary head's (a room).

    Only scan.toml is read (the frames are the run's to open and check); a scan set it cannot read
    gets None here and the run's own error."""
    from lvlgpu.config import load_scanset_config, working_volume
    from lvlgpu.io.scanset import SCAN_TOML

    toml = Path(scanset_dir) / SCAN_TOML
    try:
        config = load_scanset_config(toml) if toml.is_file() else None
    except (InputError, OSError):
        return None
    if config is None or config.scan.mount != "turntable":
        return None
    calibration = (cloud_settings.calibration if cloud_settings is not None else None) or config.calibration
    if calibration is None:
        return None
    radius, _ = working_volume(config.scan, calibration)
    return radius


def scanset_level_settings(scanset_dir, cloud_settings: CloudSettings | None = None, *,
                           options: dict | None = None) -> LevelSettings:
    """The planes' settings of a scan set: ``options`` (LevelSettings keyword arguments, None
    values not given) over its scale's defaults: an object's on a turntable (its working volume,
    :func:`lvlgpu.planes.scale.level_settings`), a room's otherwise; the backend and device the
    cloud's where ``options`` gives none. ``lvlgpu run``, ``batch`` and :func:`run_scanset` take them."""
    from lvlgpu.planes.scale import level_settings

    cloud_settings = cloud_settings or CloudSettings()
    opts = {"backend": cloud_settings.backend, "device": cloud_settings.device}
    opts.update({k: v for k, v in (options or {}).items() if v is not None})
    return level_settings(radius_m=scanset_working_radius(scanset_dir, cloud_settings), options=opts)


def run_scanset(scanset_dir: str | Path, out_dir: str | Path, *,
                cloud_settings: CloudSettings | None = None,
                level_settings: LevelSettings | None = None,
                progress: Callable | None = None, report: bool = True) -> dict:
    """Scan set -> coloured cloud -> planes -> preview, written to ``out_dir``.

    Args:
        scanset_dir: a scan set folder (scan.toml + frames).
        out_dir: the output folder; replaced atomically when the run succeeds.
        cloud_settings: how frames become the cloud (defaults: CloudSettings()).
        level_settings: how the cloud becomes planes (default: the scan set's,
            :func:`scanset_level_settings`: a room's qD 5 cm and 1 m^2, a turntable's from its
            working volume).
        progress: optional tqdm-like factory passed to the stages.
        report: write OUT/report.html (its seconds are summary.json's ``timings.report_s``).

    Returns:
        The summary (also written as OUT/summary.json).

    Raises:
        InputError: a bad scan set, or an output folder that cannot be written (checked before
            any work, creating nothing).
    """
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.engine.cloud import scan_to_cloud
    from lvlgpu.io.planes import write_planes_outputs
    from lvlgpu.planes import extract_planes
    from lvlgpu.planes.extract import scan_of

    cloud_settings = cloud_settings or CloudSettings()
    level_settings = level_settings or scanset_level_settings(scanset_dir, cloud_settings)
    t_start = time.perf_counter()
    scan = ScanSet(scanset_dir)
    out_dir = check_output_dir(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("exists and is not a folder", path=out_dir)
    timings: dict[str, float] = {}

    t = time.perf_counter()
    cloud = scan_to_cloud(scan, cloud_settings, progress=progress)
    timings["cloud_s"] = time.perf_counter() - t

    t = time.perf_counter()
    planes = extract_planes(cloud.points, cloud.colors, settings=level_settings, progress=progress,
                            scan=scan_of(cloud.extra))
    timings["planes_s"] = time.perf_counter() - t

    mesh = mesh_summary = None
    if scan.config.scan.mount == "turntable":  # the objects' closed meshes (lvlgpu.mesh.job)
        from lvlgpu.mesh.job import turntable_mesh

        mesh, mesh_summary = turntable_mesh(cloud, timings)

    with atomic_dir(out_dir) as tmp:
        t = time.perf_counter()
        write_cloud(tmp / "cloud.ply", cloud.points, cloud.colors)
        write_planes_outputs(tmp, planes, cloud_points=cloud.points, cloud_colors=cloud.colors)
        if mesh is not None:
            from lvlgpu.mesh.job import write_run_mesh

            write_run_mesh(tmp, mesh)
        timings["write_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t_start
        summary = {
            "scanset": str(Path(scanset_dir)),
            "frames": len(scan),
            "frame_size_px": [scan.shape[1], scan.shape[0]],
            "points": int(len(cloud.points)),
            "planes": len(planes.planes),
            "timings": {**{k: round(v, 4) for k, v in timings.items()},
                        **{f"cloud.{k}": v for k, v in cloud.stats.get("timings", {}).items()},
                        **{f"planes.{k}": v for k, v in getattr(planes, "timings", {}).items()}},
            "calibration": cloud.stats.get("calibration"),  # which camera model: source, digest
            "cloud_stats": {k: v for k, v in cloud.stats.items() if k != "timings"},
            # the planes' settings as taken (an object's qD raised to its cloud's floor: "scale")
            "settings": {"cloud": asdict(cloud_settings), "levels": asdict(_taken(level_settings, planes))},
            "machine": {"python": platform.python_version(), "platform": platform.platform()},
        }
        if planes.scale is not None:
            summary["settings"]["scale"] = planes.scale
        if mesh_summary is not None:
            summary["mesh"] = mesh_summary
        if report:
            from lvlgpu.report import write_report

            t = time.perf_counter()
            write_report(tmp, summary, cloud=cloud, planes=planes, mesh=mesh)
            summary["timings"]["report_s"] = round(time.perf_counter() - t, 4)
        write_text_atomic(tmp / "summary.json", json.dumps(summary, indent=2, default=_jsonable))
    return summary


def _taken(level_settings: LevelSettings, planes) -> LevelSettings:
    """The level settings the planes stage took: those given, at the qD it raised them to where
    the cloud's floor was above an object's default (:func:`lvlgpu.planes.scale.floored_settings`;
    ``planes.settings`` also holds a rotary scan's gap limit, which the summary keeps as given)."""
    if planes.scale is not None and planes.scale["raised"]:
        return level_settings.with_qd(planes.settings.qd_m)
    return level_settings
