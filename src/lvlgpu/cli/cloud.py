"""Turn a scan set into a coloured point cloud (binary PLY, or PCD by suffix)."""

from __future__ import annotations


def add_arguments(parser) -> None:
    from lvlgpu.cli.common import add_calibration_argument, add_cloud_arguments

    parser.add_argument("scanset", metavar="SCANSET", help="scan set folder (scan.toml + frames)")
    parser.add_argument("-o", "--out", "--output", dest="output", required=True, metavar="CLOUD",
                        help="output cloud, .ply or .pcd (written atomically)")
    parser.add_argument("--extra", action="store_true",
                        help="also store per-point frame, row, ppx and shift-reliable properties")
    add_cloud_arguments(parser)
    add_calibration_argument(parser)


def run(args) -> int:
    import logging
    from pathlib import Path

    from lvlgpu.cli.common import cloud_settings_from_args, progress
    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import check_output_path
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.rangefinder import scan_to_cloud

    log = logging.getLogger("lvlgpu")
    out = Path(args.output)
    if out.suffix.lower() not in (".ply", ".pcd"):
        raise InputError(f"must end in .ply or .pcd, got {out.name!r}", key="-o")
    settings = cloud_settings_from_args(args)
    check_output_path(out, flag="-o")
    scan = ScanSet(args.scanset)
    result = scan_to_cloud(scan, settings, progress=progress)
    if len(result.points) == 0:
        raise InputError("no laser points found in any frame (check [laser] color)", path=args.scanset)
    write_cloud(out, result.points, result.colors, extra=result.extra if args.extra else None)
    c = result.stats["counts"]
    log.info("%s: %d points from %d frames, %d/%d pairs matched reliably, %.2f s", out,
             c["points"], c["frames"], c["reliable_pairs"], c["pairs"], result.stats["timings"]["total"])
    return 0
