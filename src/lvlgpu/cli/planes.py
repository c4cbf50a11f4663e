"""Find the planes of a point cloud in any frame: the up direction and every wall family (at any
angle) and slanted plane found in 3-D, level scanning in each one's levelled frame, elements of each
level image, their polygons with holes and areas. Writes DIR/planes.json, planes.ply, planes.glb,
levels/plane-NNN/, preview.png, summary.json and report.html; with --floor-plan also floor-plan.json,
floor-plan.svg and floor-plan.dxf (the vertical planes cut at a height above the floor found).

Examples:
  lvlgpu planes room.ply -o room
  lvlgpu planes building.ply -o building --floor-plan --floor-plan-height-m 1.2
"""

from __future__ import annotations

import argparse
import logging

from lvlgpu.cli.common import (add_backend_arguments, add_level_arguments, add_report_argument,
                               level_settings_from_args)

log = logging.getLogger("lvlgpu.cli.planes")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cloud", metavar="CLOUD", help="point cloud (.ply .pcd .xyz .txt .npy .las .laz .e57)")
    parser.add_argument("-o", "--out", metavar="DIR", required=True, help="output folder")
    add_level_arguments(parser)
    g = parser.add_argument_group("outputs")
    g.add_argument("--strip", type=int, default=1, metavar="N", help="strip width nS in cells (strips)")
    g.add_argument("--texture", choices=("color", "levels", "none"), default="color",
                   help="glTF plane colouring: colour level image, eq. 11 intensity levels, or flat")
    g.add_argument("--no-preview", action="store_true", help="do not render preview.png")
    add_report_argument(g)
    add_floor_plan_arguments(parser)
    add_backend_arguments(parser)
    add_stream_arguments(parser)


def add_stream_arguments(parser: argparse.ArgumentParser) -> None:
    """--chunk-points and --scheduler: the cloud is read in chunks, on this machine or a cluster."""
    g = parser.add_argument_group("large clouds")
    g.add_argument("--chunk-points", type=int, default=1 << 20, metavar="N",
                   help="points read at a time (memory is a few chunks plus the level images; default 1048576)")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run the passes over the cloud on this Dask scheduler's workers (each reads its own "
                        "rows of the file: the path must be the same on every worker, a shared folder)")


def stream_client(args):
    """(client or None, close): a Dask client for --scheduler, checked --chunk-points."""
    from lvlgpu.errors import InputError

    if args.chunk_points < 1:
        raise InputError(f"must be >= 1, got {args.chunk_points}", key="--chunk-points")
    if not args.scheduler:
        return None, lambda: None
    from lvlgpu.engine.batch import connect_scheduler

    client = connect_scheduler(args.scheduler)
    return client, client.close


def add_floor_plan_arguments(parser: argparse.ArgumentParser) -> None:
    """--floor-plan and --floor-plan-height-m (also for commands that merge several positions)."""
    g = parser.add_argument_group("floor plan (lvlgpu[plan]: shapely, ezdxf)")
    g.add_argument("--floor-plan", action="store_true",
                   help="write floor-plan.json, floor-plan.svg and floor-plan.dxf: walls, openings, rooms")
    g.add_argument("--floor-plan-height-m", type=float, default=None, metavar="M",
                   help="cut the walls this high above the floor found (default 1.0 m at --qd 0.05, "
                        "scaled with qD like every length of the plan; implies --floor-plan)")


def floor_plan_settings_from_args(args):
    """FloorPlanSettings, or None when no floor plan was asked for (InputError on a bad height)."""
    from lvlgpu.planes.floorplan import FloorPlanSettings

    height = getattr(args, "floor_plan_height_m", None)
    if not getattr(args, "floor_plan", False) and height is None:
        return None
    # lengths left unset follow the planes' qD (1.0 m cut and the building's sizes at 5 cm)
    settings = FloorPlanSettings(cut_height_m=height)
    _require_plan_libraries()
    return settings


def _require_plan_libraries() -> None:
    from lvlgpu.errors import InputError

    for name in ("shapely", "ezdxf"):
        try:
            __import__(name)
        except ImportError:
            raise InputError(f"needs {name}: pip install 'lvlgpu[plan]'", key="--floor-plan") from None


def run(args) -> int:
    import concurrent.futures
    import json
    import time
    from pathlib import Path

    from lvlgpu.engine.memory import keep_freed_memory
    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import atomic_dir, check_output_dir, write_text_atomic
    from lvlgpu.io.clouds import Cloud, read_cloud
    from lvlgpu.io.planes import write_planes_outputs, write_preview
    from lvlgpu.planes.stream import extract_planes_file

    keep_freed_memory()  # chunk columns and level images reuse freed pages (lvlgpu.engine.memory)
    if args.strip < 1:
        raise InputError(f"must be >= 1, got {args.strip}", key="--strip")
    radius = cloud_working_radius(args.cloud)
    settings = level_settings_from_args(args, radius_m=radius)
    if radius is not None:
        log.info("%s: a turntable's cloud (working volume radius %.3g m): planes at qD %.3g mm%s, min area "
                 "%.3g cm^2 (--qd / --min-area to change)", args.cloud, radius, settings.qd_m * 1e3,
                 " or the cloud's floor" if settings.qd_floor else "", settings.min_area_m2 * 1e4)
    plan_settings = floor_plan_settings_from_args(args)
    out = Path(args.out)
    check_output_dir(out, flag="--out")
    client, close = stream_client(args)
    t0 = time.perf_counter()
    try:
        # in passes over the file's chunks: the planes of extract_planes on the whole cloud, bit for
        # bit, in memory bounded by the chunks and the level images (docs/planes.md)
        result, sample = extract_planes_file(args.cloud, settings=settings, strip_px=args.strip,
                                             chunk_points=args.chunk_points, client=client)
    finally:
        close()
    if result.scale is not None:  # qD raised to the cloud's floor, or why not
        from lvlgpu.planes.scale import floor_note

        settings = settings.with_qd(result.settings.qd_m) if result.scale["raised"] else settings
        log.info("%s: %s", args.cloud, floor_note(result.scale))
    t_read = result.timings_s.get("sample_s", 0.0)
    cloud = Cloud(sample.points, sample.colors, path=Path(args.cloud))  # the frame's subsample: previews
    plan = None
    if plan_settings is not None:
        from lvlgpu.planes.floorplan import floor_plan

        # the plan cuts the walls' own points at a height: it reads the whole cloud (a building's
        # merged campaign fits; the planes above came from the streamed passes)
        t = time.perf_counter()
        plan = floor_plan(read_cloud(args.cloud).points, result, settings=plan_settings)
        t_plan = time.perf_counter() - t
    # a failed or interrupted write keeps an earlier OUT intact; preview.png is drawn on a thread
    # beside the other writes and report.html (the pool is joined before the folder is renamed)
    with atomic_dir(out) as tmp, concurrent.futures.ThreadPoolExecutor(1) as pool:
        preview = None if args.no_preview else pool.submit(write_preview, tmp, result, cloud.points,
                                                           cloud.colors)
        t = time.perf_counter()
        writes: dict[str, float] = {}
        write_planes_outputs(tmp, result, cloud_points=cloud.points, cloud_colors=cloud.colors,
                             texture=args.texture, preview=False, timings=writes)
        t_write = time.perf_counter() - t
        summary = {
            "cloud": str(args.cloud), "points": sample.count, "skipped_nonfinite": sample.skipped_nonfinite,
            "planes": len(result.planes), "levels_scanned": result.candidates,
            "rotation_deg": list(result.rotation_deg), "up": [float(v) for v in result.up],
            "families": len(result.frame.families) if result.frame is not None else 0,
            "area_m2": sum(p.record["area_m2"] for p in result.planes),
            "triangles": int(sum(len(p.triangles) for p in result.planes)),
            # the stages: read, frame search (its steps apart), levels, images, elements,
            # polygons, the writes (each output apart) and, below, the report
            "timings_s": dict(read_s=t_read, **result.timings_s, write_s=t_write),
            "frame_steps_s": dict(result.frame.timings_s) if result.frame is not None else {},
            "writes_s": writes,
            "settings": {"qd_m": settings.qd_m, "min_area_m2": settings.min_area_m2,
                         "scale": ("room" if radius is None else
                                   {"working_radius_m": radius, "from": "turntable working volume",
                                    "qd_floor": result.scale}),
                         "level_step_m": settings.level_step_m, "thickness_m": settings.thickness_m,
                         "max_gap_m": settings.max_gap_m, "min_hole_m2": settings.min_hole_m2,
                         "polygons": settings.polygons, "strip_px": args.strip, "texture": args.texture,
                         "backend": settings.backend, "device": settings.device,
                         "chunk_points": args.chunk_points, "scheduler": args.scheduler},
        }
        if plan is not None:
            from lvlgpu.io.floorplan import write_floor_plan

            write_floor_plan(tmp, plan)
            summary["floor_plan"] = floor_plan_summary(plan)
            summary["timings_s"]["floor_plan_s"] = t_plan
        if not args.no_report:
            from lvlgpu.report import write_report

            t = time.perf_counter()
            write_report(tmp, summary, cloud=cloud, planes=result)
            summary["timings_s"]["report_s"] = time.perf_counter() - t
        if preview is not None:
            t = time.perf_counter()
            writes["preview.png"] = preview.result()  # its own seconds, beside the writes above
            summary["timings_s"]["write_s"] += time.perf_counter() - t  # the main thread's wait for it
        summary["timings_s"]["run_s"] = time.perf_counter() - t0  # read to report, in all
        write_text_atomic(tmp / "summary.json", json.dumps(summary, indent=2) + "\n")
    log.info("%s: %d planes, %.1f m^2, %.2f s", out, len(result.planes), summary["area_m2"],
             time.perf_counter() - t0)
    return 0


def cloud_working_radius(cloud) -> float | None:
    """The working volume's radius of a turntable's cloud, from the summary ``lvlgpu cloud``
    wrote beside it (CLOUD.summary.json) or, for ``lvlgpu run``'s OUT/cloud.ply, OUT/summary.json;
    None where neither records one (a room's cloud, a file from elsewhere: a room's scale). An
    unreadable summary is no summary (the cloud itself is what the command reads)."""
    import json
    from pathlib import Path

    from lvlgpu.cli.cloud import summary_path
    from lvlgpu.planes.scale import working_radius_of_summary

    path = Path(cloud)
    for candidate in (summary_path(path), path.with_name("summary.json") if path.name == "cloud.ply" else None):
        if candidate is None or not candidate.is_file():
            continue
        try:
            radius = working_radius_of_summary(json.loads(candidate.read_text()))
        except (OSError, ValueError, UnicodeDecodeError):
            continue
        if radius is not None:
            return radius
    return None


def floor_plan_summary(plan) -> dict:
    """summary.json's "floor_plan" (:func:`lvlgpu.planes.floorplan.floor_plan_summary`)."""
    from lvlgpu.planes.floorplan import floor_plan_summary as summary

    return summary(plan)
