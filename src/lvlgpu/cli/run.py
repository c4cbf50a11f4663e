"""Scan set to cloud, planes and preview: OUT/cloud.ply, planes.json, planes.ply, planes.glb,
levels/plane-NNN/, preview.png, summary.json, report.html (CONVENTIONS.md).

Several scan sets of one place (``lvlgpu run A B ... -o DIR``) are registered first
(DIR/registration.json, DIR/merged.ply, DIR/clouds/) and the planes are those of the merged cloud;
with --floor-plan also DIR/floor-plan.json, .svg, .dxf, and where the positions fall into parts
DIR/floor-plan-part-N.* for each part (exit 1, everything written; docs/floorplan.md)."""

from __future__ import annotations

from lvlgpu.cli.common import (add_calibration_argument, add_cloud_arguments, add_level_arguments,
                               add_report_argument,
                               cloud_settings_from_args, level_options_from_args)


def add_arguments(parser):
    parser.add_argument("scanset", metavar="SCANSET", nargs="+",
                        help="scan set folder (scan.toml + frames); several: positions of one place")
    parser.add_argument("-o", "--out", required=True, metavar="DIR", help="output folder")
    add_cloud_arguments(parser)
    add_calibration_argument(parser)
    add_level_arguments(parser)
    add_report_argument(parser)
    from lvlgpu.cli.planes import add_floor_plan_arguments
    from lvlgpu.cli.register import add_register_arguments

    add_register_arguments(parser)
    add_floor_plan_arguments(parser)  # several positions: the merged cloud's floor plan


def run(args) -> int:
    import logging

    if len(args.scanset) > 1:
        from lvlgpu.cli.register import run_several

        return run_several(args)
    args.scanset = args.scanset[0]
    if args.floor_plan or args.floor_plan_height_m is not None:
        from lvlgpu.errors import InputError

        raise InputError("a floor plan is drawn from several positions here (run A B ...); for one cloud: "
                         "lvlgpu planes CLOUD --floor-plan", key="--floor-plan")

    from lvlgpu.engine.job import run_scanset, scanset_level_settings

    log = logging.getLogger("lvlgpu")
    cloud_settings = cloud_settings_from_args(args)
    level_settings = scanset_level_settings(args.scanset, cloud_settings, options=level_options_from_args(args))
    if level_settings.up is not None:  # a turntable's: what the planes take, and why (summary.json too)
        log.info("%s: a turntable's scan: planes at qD %.3g mm, min area %.3g cm^2 (from its working volume%s; "
                 "--qd / --min-area to change)", args.scanset, level_settings.qd_m * 1e3,
                 level_settings.min_area_m2 * 1e4, ", or the cloud's floor" if level_settings.qd_floor else "")
    summary = run_scanset(args.scanset, args.out, cloud_settings=cloud_settings,
                          level_settings=level_settings, report=not args.no_report)
    if "scale" in summary["settings"]:
        from lvlgpu.planes.scale import floor_note

        log.info("%s: %s", args.scanset, floor_note(summary["settings"]["scale"]))
    log.info("%s: %d frames -> %d points, %d planes in %.1f s -> %s", args.scanset, summary["frames"],
             summary["points"], summary["planes"], summary["timings"]["total_s"], args.out)
    return 0
