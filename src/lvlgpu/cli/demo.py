"""The whole job on the built-in simulated scan: simulate the default scan (648x486, 180 steps)
in a temporary folder, then run it (cloud, planes, preview, report.html) into OUT (default
./lvlgpu-demo)."""

from __future__ import annotations

from lvlgpu.cli.common import add_backend_arguments, add_report_argument


def add_arguments(parser):
    parser.add_argument("--out", default="lvlgpu-demo", metavar="DIR",
                        help="output folder (default ./lvlgpu-demo)")
    parser.add_argument("--steps", type=int, default=180, metavar="K", help="frames (default 180)")
    parser.add_argument("--width", type=int, default=648, metavar="W")
    parser.add_argument("--height", type=int, default=486, metavar="H")
    parser.add_argument("--seed", type=int, default=0, metavar="S")
    parser.add_argument("--keep-scan", action="store_true",
                        help="also keep the simulated scan set (and its truth) under OUT/scanset")
    add_backend_arguments(parser)
    add_report_argument(parser)


def run(args) -> int:
    import logging
    import shutil
    import tempfile
    import time
    from pathlib import Path

    from lvlgpu.config import CloudSettings, LevelSettings
    from lvlgpu.engine.job import run_scanset
    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import check_output_dir
    from lvlgpu.sim import simulate_scanset

    log = logging.getLogger("lvlgpu")
    for flag, value in (("--steps", args.steps), ("--width", args.width), ("--height", args.height)):
        if value < (4 if flag == "--steps" else 32):
            raise InputError(f"too small: {value}", key=flag)
    out = check_output_dir(Path(args.out), flag="--out")
    with tempfile.TemporaryDirectory(prefix="lvlgpu-demo-") as tmp:
        t = time.perf_counter()
        scan_dir = Path(tmp) / "simulated-room"  # the report heading names the scan set
        log.info("simulating %dx%d, %d frames ...", args.width, args.height, args.steps)
        simulate_scanset(scan_dir, steps=args.steps, width=args.width, height=args.height, seed=args.seed)
        log.info("simulated in %.1f s; running cloud + planes ...", time.perf_counter() - t)
        summary = run_scanset(scan_dir, out,
                              cloud_settings=CloudSettings(backend=args.backend, device=args.device),
                              level_settings=LevelSettings(backend=args.backend, device=args.device),
                              report=not args.no_report)
        if args.keep_scan:
            shutil.copytree(scan_dir, out / "scanset")
            truth = scan_dir.parent / (scan_dir.name + ".truth")
            if truth.is_dir():
                shutil.copytree(truth, out / "scanset.truth")
    log.info("demo: %d points, %d planes -> %s (report.html, cloud.ply, planes.json, planes.glb, "
             "preview.png, ...)", summary["points"], summary["planes"], out)
    print(out / "preview.png")
    return 0
