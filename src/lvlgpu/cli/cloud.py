"""Turn a scan set into a coloured point cloud (binary PLY, or PCD by suffix), with its counts,
timings and settings in CLOUD's summary beside it (``room.ply`` -> ``room.summary.json``).

Several scan sets of one turntable (one object, scanned by several lasers: ``[laser] index``)
make one merged cloud: each scan's cloud turned about the table's axis onto the first's (their
start angles differ), and with ``--refine-axis`` the axis' point first refined so that the scans
agree (docs/rangefinder.md, "Several lasers"); the refined [calibration] table is written beside
the cloud (``bust.ply`` -> ``bust.calibration.toml``)."""

from __future__ import annotations


def add_arguments(parser) -> None:
    from lvlgpu.cli.common import add_calibration_argument, add_cloud_arguments

    parser.add_argument("scanset", metavar="SCANSET", nargs="+",
                        help="scan set folder (scan.toml + frames); several: one turntable's scans "
                             "of one object by its lasers, merged into one cloud")
    parser.add_argument("-o", "--out", "--output", dest="output", required=True, metavar="CLOUD",
                        help="output cloud, .ply or .pcd (written atomically)")
    parser.add_argument("--extra", action="store_true",
                        help="also store per-point ppx and shift-reliable properties (frame and row "
                             "are always stored: `lvlgpu planes` takes its normals from them)")
    parser.add_argument("--refine-axis", action="store_true",
                        help="several turntable scans: refine the table's axis (its height from the "
                             "table top, its point across the axis from the scans' agreement)")
    add_cloud_arguments(parser)
    add_calibration_argument(parser)


def run(args) -> int:
    import json
    import logging
    from pathlib import Path

    from lvlgpu.cli.common import cloud_settings_from_args, progress
    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import check_output_path, json_default, write_text_atomic
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.engine.cloud import scan_to_cloud

    log = logging.getLogger("lvlgpu")
    out = Path(args.output)
    if out.suffix.lower() not in (".ply", ".pcd"):
        raise InputError(f"must end in .ply or .pcd, got {out.name!r}", key="-o")
    settings = cloud_settings_from_args(args)
    check_output_path(out, flag="-o")
    if len(args.scanset) > 1 or args.refine_axis:
        return _merged(args, settings, out)
    args.scanset = args.scanset[0]
    scan = ScanSet(args.scanset)
    result = scan_to_cloud(scan, settings, progress=progress)
    if len(result.points) == 0 and result.stats["counts"]["dropped_uncoloured_points"]:
        raise InputError(f"all {result.stats['counts']['dropped_uncoloured_points']} points are seen in "
                         "neither neighbouring frame (uncoloured); leave it out to keep them grey",
                         key="--drop-uncoloured")
    if len(result.points) == 0:
        raise InputError("no laser points found in any frame (check [laser] color)", path=args.scanset)
    # frame and row always: the scan's organisation, from which `planes` finds true surface normals
    # where a voxel holds one sparse scan line (a plain cloud loses that)
    extra = result.extra if args.extra else {k: result.extra[k] for k in ("frame", "row") if k in result.extra}
    write_cloud(out, result.points, result.colors, extra=extra or None)
    write_text_atomic(summary_path(out), json.dumps(cloud_summary(args.scanset, scan, out, result),
                                                    indent=2, default=json_default) + "\n")
    c = result.stats["counts"]
    log.info("%s: %d points from %d frames, %d/%d pairs matched reliably, %d uncoloured, %.2f s", out,
             c["points"], c["frames"], c["reliable_pairs"], c["pairs"], c["uncoloured_points"],
             result.stats["timings"]["total"])
    return 0


def summary_path(cloud):
    """CLOUD's summary beside it: ``room.ply`` -> ``room.summary.json``."""
    from pathlib import Path

    cloud = Path(cloud)
    return cloud.with_name(cloud.stem + ".summary.json")


def cloud_summary(scanset_dir, scan, cloud_path, result) -> dict:
    """What ``lvlgpu cloud`` did: the counts (points, pairs matched, pairs given the standard
    shift, uncoloured points), timings, settings and the calibration used (its source and
    digest), as summary.json's ``cloud_stats`` holds them for ``lvlgpu run``."""
    stats = result.stats
    return {"scanset": str(scanset_dir), "cloud": str(cloud_path), "frames": len(scan),
            "frame_size_px": [scan.shape[1], scan.shape[0]], "points": int(len(result.points)),
            "counts": stats["counts"], "standard_shift_px": stats["standard_shift_px"],
            "timings": stats["timings"], "settings": stats["settings"],
            "calibration": stats["calibration"]}


def _merged(args, settings, out) -> int:
    """Several turntable scans of one object -> one cloud (module docstring)."""
    import json
    import logging

    import numpy as np

    from lvlgpu.calibrate.captures import calibration_toml
    from lvlgpu.calibrate.turntable import ScanPoints, from_table, merge_scans
    from lvlgpu.cli.common import progress
    from lvlgpu.engine.cloud import calibration_in_force, scan_to_cloud
    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import check_output_path, json_default, write_text_atomic
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.scanset import ScanSet

    log = logging.getLogger("lvlgpu")
    if len(args.scanset) < 2:
        raise InputError("needs two or more scan sets of one turntable (one per laser)", key="--refine-axis")
    scans = [ScanSet(p) for p in args.scanset]
    cals = []
    for scan in scans:
        if scan.config.scan.mount != "turntable":
            raise InputError("several scan sets make one cloud on a turntable only (scan.mount)",
                             path=scan.root / "scan.toml", key="scan.mount")
        cals.append(calibration_in_force(scan, settings)[0])
    base = cals[0]
    for scan, cal in zip(scans[1:], cals[1:]):
        if (cal.head_axis, cal.head_center_m, cal.camera_matrix) != (base.head_axis, base.head_center_m,
                                                                      base.camera_matrix):
            raise InputError("its calibration is not the first scan set's: the scans of one merged "
                             "cloud share the camera and the table", path=scan.root / "scan.toml",
                             key="calibration")
    results, points = [], []
    for scan, cal in zip(scans, cals):
        res = scan_to_cloud(scan, settings, progress=progress)
        if len(res.points) == 0:
            raise InputError("no laser points found in any frame (check [laser] color)", path=scan.root)
        phi = scan.angles_rad()[res.extra["frame"]]
        points.append(ScanPoints(from_table(res.points, phi, cal.head_axis, cal.head_center_m), phi))
        results.append(res)
    merged = merge_scans(points, base.head_axis, base.head_center_m, refine=args.refine_axis,
                         where=str(args.scanset[0]))
    cloud = np.concatenate(merged.points).astype(np.float32)
    colors = np.concatenate([r.colors for r in results])
    extra = {"frame": np.concatenate([r.extra["frame"] for r in results]),
             "row": np.concatenate([r.extra["row"] for r in results]),
             "scan": np.concatenate([np.full(len(r.points), i, np.int32) for i, r in enumerate(results)])}
    outputs = [out, summary_path(out)]
    cal_out = out.with_name(out.stem + ".calibration.toml")
    if args.refine_axis:
        outputs.append(cal_out)
    for path in outputs[1:]:
        check_output_path(path, flag="-o")
    write_cloud(out, cloud, colors, extra=extra)
    fit = merged.refinement
    summary = {"scansets": [str(p) for p in args.scanset], "cloud": str(out), "points": int(len(cloud)),
               "per_scan": [cloud_summary(p, s, out, r) for p, s, r in zip(args.scanset, scans, results)],
               "merge": merged.record()}
    if args.refine_axis:
        from dataclasses import replace

        refined = replace(base, head_axis=tuple(map(float, fit.axis)),
                          head_center_m=tuple(map(float, fit.center_m)))
        write_text_atomic(cal_out, calibration_toml(
            refined, f"the table's axis refined from {len(scans)} scans (lvlgpu cloud --refine-axis)\n"
                     f"height {fit.height_shift_m * 1000:+.2f} mm, across the axis "
                     f"{fit.center_shift_m * 1000:.2f} mm"))
        summary["calibration"] = str(cal_out)
    write_text_atomic(summary_path(out), json.dumps(summary, indent=2, default=json_default) + "\n")
    rec = summary["merge"]
    log.info("%s: %d points from %d scans; turns %s deg; %.1f %% of the other scans' object points "
             "within 1 mm of the first's%s", out, len(cloud), len(scans),
             ", ".join(f"{t:.2f}" for t in rec["turns_deg"]), 100 * rec["agree_1mm"],
             f" (axis refined: {rec['center_shift_mm']:.2f} mm across, {rec['height_shift_mm']:+.2f} mm "
             f"along; {100 * rec['agree_1mm_before']:.1f} % before)" if args.refine_axis else "")
    return 0
