"""Several scan positions of one place into one frame: DIR/registration.json, DIR/merged.ply and
DIR/merged.e57 (one scan per position with its pose, where pye57 is installed).

INPUT is a scan set folder (its cloud placed by scan.toml, the initial pose), a cloud file (no
initial pose) or an E57 file (each scan one position, its pose the initial pose). The first
position is the reference frame. Exit 1 when a position overlaps no other (it is named; the others
are still merged).

Examples:
  lvlgpu register pos1 pos2 pos3 -o place
  lvlgpu register room_scan1.pcd room_scan2.pcd -o pair
  lvlgpu register stations.e57 -o site
"""

from __future__ import annotations

from lvlgpu.cli.common import add_cloud_arguments


def add_register_arguments(parser) -> None:
    """The registration flags (also taken by ``run`` with several scan sets)."""
    g = parser.add_argument_group("registration")
    g.add_argument("--voxel", type=float, default=None, metavar="M",
                   help="ICP sampling voxel (default: the first cloud's diagonal / 350)")
    g.add_argument("--min-overlap", type=float, default=0.3, metavar="F",
                   help="a pair sharing less than this fraction of points is not registered (default 0.3)")
    g.add_argument("--icp", choices=("auto", "numpy", "small_gicp"), default="auto",
                   help="point-to-plane ICP: ours (numpy, the default under auto) or small_gicp")


def register_settings_from_args(args):
    from lvlgpu.errors import InputError
    from lvlgpu.register import RegisterSettings

    if args.voxel is not None and not args.voxel > 0:
        raise InputError(f"must be > 0, got {args.voxel}", key="--voxel")
    if not 0.0 <= args.min_overlap <= 1.0:
        raise InputError(f"must be in [0, 1], got {args.min_overlap}", key="--min-overlap")
    return RegisterSettings(voxel_m=args.voxel, min_overlap=args.min_overlap, icp=args.icp)


def add_arguments(parser):
    parser.add_argument("inputs", metavar="INPUT", nargs="+", help="scan set folders, cloud files and/or E57 files")
    parser.add_argument("-o", "--out", required=True, metavar="DIR", help="output folder")
    add_register_arguments(parser)
    add_cloud_arguments(parser)


def run(args) -> int:
    import json
    import logging
    from pathlib import Path

    from lvlgpu.cli.common import cloud_settings_from_args, progress
    from lvlgpu.engine.place import register_inputs

    reg = register_inputs(args.inputs, args.out, settings=register_settings_from_args(args),
                          cloud_settings=cloud_settings_from_args(args), progress=progress)
    log = logging.getLogger("lvlgpu")
    # The positions as registered (an E57 file gives one per scan), named as registration.json does.
    doc = json.loads((Path(args.out) / "registration.json").read_text())
    names = [inp["path"] for inp in doc["inputs"]]
    for k, path in enumerate(names):
        if reg.poses[k] is not None:
            log.info("%s: overlap %.2f, rmse %.4f m", path, reg.overlap[k], reg.rmse_m[k])
    log.info("%d of %d inputs merged -> %s", len(names) - len(reg.failed), len(names), args.out)
    return 1 if reg.failed else 0


def run_several(args) -> int:
    """``lvlgpu run A B ... -o DIR``: several scan sets of one place, registered, one set of planes."""
    import logging

    from lvlgpu.cli.common import cloud_settings_from_args, level_settings_from_args, progress
    from lvlgpu.engine.place import run_place

    summary = run_place(args.scanset, args.out, settings=register_settings_from_args(args),
                        cloud_settings=cloud_settings_from_args(args),
                        level_settings=level_settings_from_args(args), progress=progress,
                        report=not getattr(args, "no_report", False))
    logging.getLogger("lvlgpu").info("%d scan sets -> %d points, %d planes in %.1f s -> %s",
                                     len(args.scanset), summary["points"], summary["planes"],
                                     summary["timings"]["total_s"], args.out)
    return 1 if summary["failed"] else 0
