"""Several scan positions of one place into one frame: DIR/registration.json, DIR/merged.ply and
DIR/merged.e57 (one scan per position with its pose, where pye57 is installed).

INPUT is a scan set folder (its cloud placed by scan.toml: the prior, known to [scan]
position_sigma_m and heading_sigma_deg), a cloud file (no prior) or an E57 file (each scan one
position, its pose the prior). The reference input's frame is the site frame. Only pairs whose
priors overlap are registered; along a direction no overlap constrains, the prior holds. Exit 1
when an input overlaps no other (it is named; the others are still merged) or when the positions
fall into parts (each is registered and named).

Examples:
  lvlgpu register pos1 pos2 pos3 -o place
  lvlgpu register building/pos* -o site --workers 2 --merge-voxel-m 0.01
  lvlgpu register building/pos* -o site --scheduler tcp://10.0.0.5:8786
  lvlgpu register room_scan1.pcd room_scan2.pcd -o pair
  lvlgpu register stations.e57 -o site
"""

from __future__ import annotations

from lvlgpu.cli.common import add_cloud_arguments


def add_register_arguments(parser) -> None:
    """The registration flags (also taken by ``run`` with several scan sets)."""
    g = parser.add_argument_group("registration")
    g.add_argument("--voxel", type=float, default=None, metavar="M",
                   help="ICP sampling voxel (default: 3x the heads' median distance to their points / 350; "
                        "bare clouds: the first cloud's diagonal / 350)")
    g.add_argument("--min-overlap", type=float, default=None, metavar="F",
                   help="a pair sharing less than this fraction of points is not registered (default 0.3 for "
                        "bare clouds; two scan sets: 0.15, their priors and the pose graph check the pair); "
                        "given, it applies to both: below 0.15 a pair of scan sets is a weak link, an edge with a "
                        "larger sigma")
    g.add_argument("--icp", choices=("auto", "numpy", "small_gicp"), default="auto",
                   help="point-to-plane ICP: ours (numpy, the default under auto) or small_gicp")
    g.add_argument("--graph", choices=("auto", "numpy", "gtsam"), default="auto",
                   help="pose-graph solver: GTSAM (auto, where installed) or ours (docs/registration.md)")
    g.add_argument("--candidates", type=int, default=3, metavar="K",
                   help="partners per position picked by the scan.toml overlap test (default 3)")
    g.add_argument("--merge-voxel-m", type=float, default=None, metavar="M",
                   help="thin merged.ply where positions overlap: one position's points per M voxel")
    g.add_argument("--register-workers", type=int, default=2, metavar="N",
                   help="threads for the clouds and pairs of the registration (default 2)")
    g.add_argument("--register-scheduler", metavar="tcp://HOST:PORT",
                   help="run the registration's pairs on this Dask scheduler")


def register_settings_from_args(args):
    from lvlgpu.errors import InputError
    from lvlgpu.register import RegisterSettings

    if args.voxel is not None and not args.voxel > 0:
        raise InputError(f"must be > 0, got {args.voxel}", key="--voxel")
    if args.min_overlap is not None and not 0.0 <= args.min_overlap <= 1.0:
        raise InputError(f"must be in [0, 1], got {args.min_overlap}", key="--min-overlap")
    if args.candidates < 1:
        raise InputError(f"must be >= 1, got {args.candidates}", key="--candidates")
    if args.merge_voxel_m is not None and not args.merge_voxel_m > 0:
        raise InputError(f"must be > 0, got {args.merge_voxel_m}", key="--merge-voxel-m")
    if args.register_workers < 1:
        raise InputError(f"must be >= 1, got {args.register_workers}", key="--register-workers")
    overlap = {} if args.min_overlap is None else {"min_overlap": args.min_overlap,
                                                    "min_overlap_posed": args.min_overlap}
    return RegisterSettings(voxel_m=args.voxel, icp=args.icp, graph=args.graph, candidates=args.candidates,
                            **overlap)


def execution_from_args(args, scheduler_flag: str = "--register-scheduler"):
    """(workers, client or None, merge_voxel_m) of the registration flags; the caller closes the client."""
    scheduler = getattr(args, "register_scheduler", None)
    client = None
    if scheduler:
        from lvlgpu.engine.batch import connect_scheduler

        client = connect_scheduler(scheduler, flag=scheduler_flag)
    return args.register_workers, client, args.merge_voxel_m


def add_arguments(parser):
    parser.add_argument("inputs", metavar="INPUT", nargs="+", help="scan set folders, cloud files and/or E57 files")
    parser.add_argument("-o", "--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="threads for the clouds and pairs (default 2; same as --register-workers)")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="run the pairs on this Dask scheduler (its workers need lvlgpu)")
    add_register_arguments(parser)
    add_cloud_arguments(parser)


def run(args) -> int:
    import json
    import logging
    from pathlib import Path

    from lvlgpu.cli.common import cloud_settings_from_args, progress
    from lvlgpu.engine.place import register_inputs, registration_failed

    if args.workers is not None:
        args.register_workers = args.workers
    if args.scheduler:
        args.register_scheduler = args.scheduler
    settings = register_settings_from_args(args)
    workers, client, merge_voxel = execution_from_args(args, "--scheduler" if args.scheduler else "--register-scheduler")
    try:
        reg = register_inputs(args.inputs, args.out, settings=settings, cloud_settings=cloud_settings_from_args(args),
                              progress=progress, workers=workers, client=client, merge_voxel_m=merge_voxel)
    finally:
        if client is not None:
            client.close()
    log = logging.getLogger("lvlgpu")
    # The positions as registered (an E57 file gives one per scan), named as registration.json does.
    doc = json.loads((Path(args.out) / "registration.json").read_text())
    names = [inp["path"] for inp in doc["inputs"]]
    for k, path in enumerate(names):
        if reg.poses[k] is not None:
            log.info("%s: overlap %.2f, rmse %.4f m", path, reg.overlap[k], reg.rmse_m[k])
    log.info("%d of %d inputs merged (%d pairs tried) -> %s", len(names) - len(reg.failed), len(names),
             reg.candidates, args.out)
    return 1 if registration_failed(reg) else 0


def run_several(args) -> int:
    """``lvlgpu run A B ... -o DIR``: several scan sets of one place, registered, one set of planes."""
    import logging

    from lvlgpu.cli.common import cloud_settings_from_args, level_settings_from_args, progress
    from lvlgpu.cli.planes import floor_plan_settings_from_args
    from lvlgpu.engine.place import run_place

    settings = register_settings_from_args(args)
    plan_settings = floor_plan_settings_from_args(args)
    workers, client, merge_voxel = execution_from_args(args)
    try:
        summary = run_place(args.scanset, args.out, settings=settings,
                            cloud_settings=cloud_settings_from_args(args),
                            level_settings=level_settings_from_args(args), progress=progress,
                            report=not getattr(args, "no_report", False), workers=workers, client=client,
                            merge_voxel_m=merge_voxel, floor_plan_settings=plan_settings)
    finally:
        if client is not None:
            client.close()
    logging.getLogger("lvlgpu").info("%d scan sets -> %d points, %d planes in %.1f s -> %s",
                                     len(args.scanset), summary["points"], summary["planes"],
                                     summary["timings"]["total_s"], args.out)
    return 1 if summary["failed"] or len([p for p in summary["parts"] if len(p) > 1]) > 1 else 0
