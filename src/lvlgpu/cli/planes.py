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
    parser.add_argument("cloud", metavar="CLOUD", help="point cloud (.ply .pcd .xyz .txt .npy .las .laz)")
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


def add_floor_plan_arguments(parser: argparse.ArgumentParser) -> None:
    """--floor-plan and --floor-plan-height-m (also for commands that merge several positions)."""
    g = parser.add_argument_group("floor plan (lvlgpu[plan]: shapely, ezdxf)")
    g.add_argument("--floor-plan", action="store_true",
                   help="write floor-plan.json, floor-plan.svg and floor-plan.dxf: walls, openings, rooms")
    g.add_argument("--floor-plan-height-m", type=float, default=None, metavar="M",
                   help="cut the walls this high above the floor found (default 1.0; implies --floor-plan)")


def floor_plan_settings_from_args(args):
    """FloorPlanSettings, or None when no floor plan was asked for (InputError on a bad height)."""
    from lvlgpu.planes.floorplan import FloorPlanSettings

    height = getattr(args, "floor_plan_height_m", None)
    if not getattr(args, "floor_plan", False) and height is None:
        return None
    settings = FloorPlanSettings(cut_height_m=1.0 if height is None else height)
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
    import json
    import time
    from pathlib import Path

    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import atomic_dir, check_output_dir, write_text_atomic
    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.io.planes import write_planes_outputs
    from lvlgpu.planes.extract import extract_planes

    if args.strip < 1:
        raise InputError(f"must be >= 1, got {args.strip}", key="--strip")
    settings = level_settings_from_args(args)
    plan_settings = floor_plan_settings_from_args(args)
    out = Path(args.out)
    check_output_dir(out, flag="--out")
    t0 = time.perf_counter()
    cloud = read_cloud(args.cloud)
    t_read = time.perf_counter() - t0
    result = extract_planes(cloud.points, cloud.colors, settings=settings, strip_px=args.strip)
    plan = None
    if plan_settings is not None:
        from lvlgpu.planes.floorplan import floor_plan

        t = time.perf_counter()
        plan = floor_plan(cloud.points, result, settings=plan_settings)
        t_plan = time.perf_counter() - t
    with atomic_dir(out) as tmp:  # a failed or interrupted write keeps an earlier OUT intact
        t = time.perf_counter()
        write_planes_outputs(tmp, result, cloud_points=cloud.points, cloud_colors=cloud.colors,
                             texture=args.texture, preview=not args.no_preview)
        t_write = time.perf_counter() - t
        summary = {
            "cloud": str(args.cloud), "points": len(cloud), "skipped_nonfinite": cloud.skipped_nonfinite,
            "planes": len(result.planes), "levels_scanned": result.candidates,
            "rotation_deg": list(result.rotation_deg), "up": [float(v) for v in result.up],
            "families": len(result.frame.families) if result.frame is not None else 0,
            "area_m2": sum(p.record["area_m2"] for p in result.planes),
            "triangles": int(sum(len(p.triangles) for p in result.planes)),
            "timings_s": dict(read_s=t_read, **result.timings_s, write_s=t_write),
            "settings": {"qd_m": settings.qd_m, "min_area_m2": settings.min_area_m2,
                         "level_step_m": settings.level_step_m, "thickness_m": settings.thickness_m,
                         "polygons": settings.polygons, "strip_px": args.strip, "texture": args.texture,
                         "backend": settings.backend, "device": settings.device},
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
        write_text_atomic(tmp / "summary.json", json.dumps(summary, indent=2) + "\n")
    log.info("%s: %d planes, %.1f m^2, %.2f s", out, len(result.planes), summary["area_m2"],
             time.perf_counter() - t0)
    return 0


def floor_plan_summary(plan) -> dict:
    """summary.json's "floor_plan": the counts and the cut."""
    return {"cut_height_m": plan.cut_height_m, "floor_m": plan.floor_m, "walls": len(plan.walls),
            "openings": len(plan.openings()), "rooms": len(plan.rooms),
            "area_m2": float(sum(plan.room_areas_m2)), "warnings": list(plan.warnings)}
