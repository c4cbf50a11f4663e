"""Turn a scan set into a coloured point cloud (binary PLY, or PCD by suffix), with its counts,
timings and settings in CLOUD's summary beside it (``room.ply`` -> ``room.summary.json``)."""

from __future__ import annotations


def add_arguments(parser) -> None:
    from lvlgpu.cli.common import add_calibration_argument, add_cloud_arguments

    parser.add_argument("scanset", metavar="SCANSET", help="scan set folder (scan.toml + frames)")
    parser.add_argument("-o", "--out", "--output", dest="output", required=True, metavar="CLOUD",
                        help="output cloud, .ply or .pcd (written atomically)")
    parser.add_argument("--extra", action="store_true",
                        help="also store per-point ppx and shift-reliable properties (frame and row "
                             "are always stored: `lvlgpu planes` takes its normals from them)")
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
