"""Find the planes of a point cloud in any frame: the up direction and every wall family (at any
angle) and slanted plane found in 3-D, level scanning in each one's levelled frame, elements of each
level image, their polygons with holes and areas. Writes DIR/planes.json, planes.ply, planes.glb,
levels/plane-NNN/, preview.png, summary.json and report.html."""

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
    add_backend_arguments(parser)


def run(args) -> int:
    import json
    import time
    from pathlib import Path

    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import atomic_dir, check_output_dir, write_text_atomic
    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.io.planes import write_planes_outputs
    from lvlgpu.planes.extract import extract_planes, scan_of

    if args.strip < 1:
        raise InputError(f"must be >= 1, got {args.strip}", key="--strip")
    settings = level_settings_from_args(args)
    out = Path(args.out)
    check_output_dir(out, flag="--out")
    t0 = time.perf_counter()
    cloud = read_cloud(args.cloud)
    t_read = time.perf_counter() - t0
    # a scan set's cloud keeps its frame and row columns: the frame search's normals from them
    result = extract_planes(cloud.points, cloud.colors, settings=settings, strip_px=args.strip,
                            scan=scan_of(cloud.extra))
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
        if not args.no_report:
            from lvlgpu.report import write_report

            t = time.perf_counter()
            write_report(tmp, summary, cloud=cloud, planes=result)
            summary["timings_s"]["report_s"] = time.perf_counter() - t
        write_text_atomic(tmp / "summary.json", json.dumps(summary, indent=2) + "\n")
    log.info("%s: %d planes, %.1f m^2, %.2f s", out, len(result.planes), summary["area_m2"],
             time.perf_counter() - t0)
    return 0
