"""Render a simulated scan set of the built-in room, with ground truth beside it (OUT.truth/),
or (--cloud) sample the room as a rotated, noisy point cloud with its truth (OUT.truth.json).

Examples:
  lvlgpu simulate myscan                         648x486, 180 steps, truth in myscan.truth/
  lvlgpu simulate myscan --steps 36 --width 160 --height 120 --seed 3
  lvlgpu simulate myscan --config scan.toml      camera, laser and scan from a scan.toml
  lvlgpu simulate mytable --device turntable     a hobby turntable scanner: 640x480, 320 steps,
                                                 objects on a table, its true calibration in scan.toml
  lvlgpu simulate myscan --device realistic      a real head (lens distortion, toed-in laser,
                                                 camera off the axis); its true calibration in
                                                 myscan.truth/calibration.toml, scan.toml nominal
  lvlgpu simulate pos2 --position 3.4,2.2,1.2 --start-angle 0 --true-position 3.5,2.3,1.2 \
                  --true-start-angle 7.5           scan.toml says one pose, the frames show another
  lvlgpu simulate --cloud room.ply --points 1000000 --yaw 23.5 --tilt 3.2 --noise 0.003
  lvlgpu simulate --cloud atlanta.ply --room atlanta --noise 0.003 --move 0.3,-0.5,0.8,37,12,-3,1.5
  lvlgpu simulate --building site --positions 30 --seed 1
                                                 a building campaign: site/pos-NN/{scan.toml,cloud.ply}
                                                 (scan.toml off by up to 15 cm and 8 deg), site/truth.json
"""

from __future__ import annotations


def add_arguments(parser):
    parser.add_argument("out", metavar="OUT", nargs="?",
                        help="scan set folder to write (truth goes to OUT.truth/)")
    parser.add_argument("--steps", type=int, default=None, metavar="K",
                        help="frames per turn (default 180; the turntable's 320; --building: 720)")
    parser.add_argument("--width", type=int, default=None, metavar="W",
                        help="frame width, px (default 648; the turntable's 640)")
    parser.add_argument("--height", type=int, default=None, metavar="H",
                        help="frame height, px (default 486; the turntable's 480)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="noise / sampling seed (default 0)")
    parser.add_argument("--config", metavar="FILE",
                        help="a scan.toml to take camera, laser and scan from (overrides the size flags)")
    parser.add_argument("--device", choices=("ideal", "realistic", "turntable"), default="ideal",
                        help="the head simulated at --width/--height/--steps: ideal (default) or "
                             "realistic (presets/realistic-scanner.toml's calibration); a --config "
                             "with a [calibration] table renders that device; turntable: the "
                             "hobby turntable scanner (presets/turntable-scanner.toml), a cylinder "
                             "and a sphere on a table with ArUco markers, a wall behind")
    parser.add_argument("--jitter", type=float, default=0.0, metavar="DEG",
                        help="stepper angle error per frame, standard deviation in degrees (default 0)")
    parser.add_argument("--noise-dn", type=float, default=2.0, metavar="DN",
                        help="sensor noise standard deviation, DN (default 2)")
    g = parser.add_argument_group("head pose (several positions of one room, with known truth)")
    g.add_argument("--position", metavar="X,Y,Z", help="the head position written to scan.toml, m "
                   "(default: the preset's or --config's)")
    g.add_argument("--start-angle", type=float, default=None, metavar="DEG",
                   help="the start angle written to scan.toml (default: the preset's or --config's)")
    g.add_argument("--true-position", metavar="X,Y,Z",
                   help="where the head really is when rendering (default: --position); in the truth")
    g.add_argument("--true-start-angle", type=float, default=None, metavar="DEG",
                   help="the real start angle when rendering (default: --start-angle); in the truth")
    parser.add_argument("--cloud", metavar="OUT.ply",
                        help="write the room as a point cloud instead (truth beside it: OUT.truth.json)")
    parser.add_argument("--points", type=int, default=1_000_000, metavar="N",
                        help="--cloud: number of points (default 1000000)")
    parser.add_argument("--yaw", type=float, default=0.0, metavar="DEG", help="--cloud: rotation about z")
    parser.add_argument("--tilt", type=float, default=0.0, metavar="DEG",
                        help="--cloud: rotation about x (p' = Rz(yaw) Rx(tilt) p, about the origin)")
    parser.add_argument("--noise", type=float, default=None, metavar="M",
                        help="--cloud: Gaussian noise per coordinate, metres (default 0); --building: range noise (default 0.002)")
    parser.add_argument("--room", choices=("box", "default", "atlanta"), default="box",
                        help="--cloud: the furnished box room ('default' is its old name), or the non-orthogonal one (walls at 90, 135 "
                             "and 101.5 deg, a chamfer, a wing turned 30 deg, a panel 30 deg from vertical)")
    parser.add_argument("--move", metavar="AX,AY,AZ,DEG,TX,TY,TZ",
                        help="--cloud: then move the whole cloud rigidly: turn DEG about the axis (AX,AY,AZ) "
                             "through the origin, then shift by (TX,TY,TZ) metres; the truth moves with it")
    b = parser.add_argument_group("building campaign (--building)")
    b.add_argument("--building", metavar="OUT",
                   help="simulate a campaign through a building (4 rooms, a corridor, doors, a slanted wall, a "
                        "loop): OUT/pos-NN/scan.toml (the nominal pose), OUT/pos-NN/cloud.ply (that position's "
                        "cloud as its scan.toml places it), OUT/truth.json (true poses, walls, rooms, doors)")
    b.add_argument("--positions", type=int, default=30, metavar="N", help="--building: tripod positions, 12..40 "
                   "(default 30)")
    b.add_argument("--rows", type=int, default=125, metavar="R",
                   help="--building: points per frame (default 125; with 720 steps ~90 k points a position)")
    b.add_argument("--position-error-m", type=float, default=0.15, metavar="M",
                   help="--building: largest horizontal error of a scan.toml position (default 0.15)")
    b.add_argument("--frames", metavar="K,W,H",
                   help="--building: also render each position's frames, K steps of W x H px (the test scanner "
                        "from its true pose), so each pos-NN is a scan set `lvlgpu cloud` reads; small sizes only "
                        "(every pixel is ray-cast: 36,96,72 takes ~0.1 s a frame)")
    b.add_argument("--heading-error-deg", type=float, default=8.0, metavar="DEG",
                   help="--building: largest heading error of a scan.toml pose (default 8)")
    b.add_argument("--scanner", choices=("dense", "test", "paper"), default="dense",
                   help="--building: what a position sees: dense (rays straight from geometry, 720 x 125 within "
                        "+-45 deg: floor, ceiling, every wall; the default), test (the test scanner's laser lines: "
                        "180 steps, +-15 deg) or paper (configs/paper-scanner.toml: 2590x1942, 336 steps); a line "
                        "scanner scans issue 29's office from surveyor stations (one in every doorway), the "
                        "tripod height exact")
    b.add_argument("--row-step", type=int, default=1, metavar="N",
                   help="--building with a line scanner: every N-th row of its image (fewer points a line)")


def _cloud(args) -> int:
    import json
    import logging
    from pathlib import Path

    from lvlgpu.io.atomic import check_writable_dir, write_text_atomic
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.sim import sample_room_cloud

    out = Path(args.cloud)
    if out.suffix.lower() != ".ply":
        from lvlgpu.errors import InputError

        raise InputError("the room cloud is written as PLY; give a .ply name", path=out, key="--cloud")
    check_writable_dir(out, flag="--cloud")
    move = None if args.move is None else parse_move(args.move)
    room = "default" if args.room == "box" else args.room  # the contract's "box" is the sampler's "default"
    points, colors, truth = sample_room_cloud(args.points, yaw_deg=args.yaw, tilt_deg=args.tilt,
                                              noise_m=0.0 if args.noise is None else args.noise,
                                              seed=args.seed, room=room, move=move)
    truth = {k: v for k, v in truth.items() if k != "surface_id"}
    write_cloud(out, points, colors)
    truth_path = out.with_name(out.name[: -len(out.suffix)] + ".truth.json")
    write_text_atomic(truth_path, json.dumps(truth, indent=1) + "\n")
    logging.getLogger("lvlgpu").info("%d points -> %s (truth %s)", len(points), out, truth_path)
    return 0


def _building(args) -> int:
    import logging
    import math
    import time

    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import check_output_dir
    from lvlgpu.sim.building import simulate_campaign, write_campaign

    check_output_dir(args.building, flag="--building")
    noise = 0.002 if args.noise is None else args.noise
    for flag, value in (("--noise", noise), ("--position-error-m", args.position_error_m),
                        ("--heading-error-deg", args.heading_error_deg)):
        if not (math.isfinite(value) and value >= 0):
            raise InputError(f"must be a number >= 0, got {value}", key=flag)
    t = time.perf_counter()
    campaign = simulate_campaign(args.positions, seed=args.seed, steps=args.steps,
                                 rows=args.rows, position_error_m=args.position_error_m,
                                 heading_error_deg=args.heading_error_deg,
                                 noise_m=noise, scanner=args.scanner, row_step=args.row_step)
    frames = None
    if args.frames is not None:
        from lvlgpu.cli.common import parse_numbers

        vals = parse_numbers(args.frames, 3, key="--frames", form="K,W,H")
        if any(v != int(v) for v in vals):
            raise InputError(f"must be three whole numbers K,W,H, got {args.frames}", key="--frames")
        frames = tuple(int(v) for v in vals)
        if frames[0] < 2 or frames[1] < 8 or frames[2] < 8:
            raise InputError(f"K must be >= 2, W and H >= 8, got {args.frames}", key="--frames")
    write_campaign(campaign, args.building, frames=frames, seed=args.seed)
    logging.getLogger("lvlgpu").info("%d positions, %d points in %.1f s -> %s (truth %s/truth.json)",
                                     len(campaign.positions), sum(len(p.points) for p in campaign.positions),
                                     time.perf_counter() - t, args.building, args.building)
    return 0


def parse_move(text: str):
    """``AX,AY,AZ,DEG,TX,TY,TZ`` to the 4x4 rigid transform (InputError naming --move)."""
    from lvlgpu.cli.common import parse_numbers
    from lvlgpu.sim.atlanta import rigid_move

    vals = parse_numbers(text, 7, key="--move", form="AX,AY,AZ,DEG,TX,TY,TZ")
    return rigid_move(vals[:3], vals[3], vals[4:])


def run(args) -> int:
    import logging
    import time

    from lvlgpu.errors import InputError

    if args.building is not None:
        if args.out is not None or args.cloud is not None:
            raise InputError("give one of OUT, --cloud OUT.ply or --building OUT", key="--building")
        return _building(args)
    if args.cloud is not None:
        if args.out is not None:
            raise InputError("give either OUT or --cloud OUT.ply, not both", key="--cloud")
        if args.steps is None:
            args.steps = 180
        return _cloud(args)
    if args.out is None:
        raise InputError("missing the output folder (or --cloud OUT.ply)", key="OUT")

    from lvlgpu.cli.common import progress
    from lvlgpu.config import load_scanset_config
    from lvlgpu.sim import sim_config, simulate_scanset

    turntable = args.device == "turntable"
    defaults = (320, 640, 480) if turntable else (180, 648, 486)
    for name, default in zip(("steps", "width", "height"), defaults):
        if getattr(args, name) is None:
            setattr(args, name, default)
    if turntable:
        return _turntable(args)
    if args.config is not None:
        from lvlgpu.sim import default_room

        config = load_scanset_config(args.config)
        try:
            default_room().check_inside(config.scan.position_m)
        except InputError as exc:
            raise InputError(exc.reason, path=args.config, key=exc.key) from None
    else:
        for flag, value in (("--steps", args.steps), ("--width", args.width), ("--height", args.height)):
            if value < (2 if flag == "--steps" else 8):
                raise InputError(f"must be >= {2 if flag == '--steps' else 8}, got {value}", key=flag)
        config = sim_config(steps=args.steps, width=args.width, height=args.height)
        if args.device == "realistic":
            from lvlgpu.sim.scan import realistic_config

            config = realistic_config(steps=args.steps, width=args.width, height=args.height)
    config, true_position, true_angle = _poses(args, config)
    t = time.perf_counter()
    with progress(total=config.scan.steps, desc="frames", unit="frame") as bar:
        res = simulate_scanset(args.out, seed=args.seed, config=config, jitter_deg=args.jitter,
                               noise_dn=args.noise_dn, progress=bar.update, true_position_m=true_position,
                               true_start_angle_deg=true_angle)
    cam = config.camera
    logging.getLogger("lvlgpu").info("%d frames %dx%d in %.1f s -> %s (truth %s)", config.scan.steps,
                                     cam.width_px, cam.height_px, time.perf_counter() - t, res.root,
                                     res.truth_dir)
    return 0


def _turntable(args) -> int:
    import logging
    import time

    from lvlgpu.errors import InputError
    from lvlgpu.sim.turntable import simulate_turntable, turntable_config

    for flag in ("--config", "--position", "--true-position", "--start-angle", "--true-start-angle"):
        if getattr(args, flag[2:].replace("-", "_")) is not None:
            raise InputError("is not used with --device turntable", key=flag)
    if args.jitter:
        raise InputError("is not used with --device turntable (the table turns exactly)", key="--jitter")
    for flag, value in (("--steps", args.steps), ("--width", args.width), ("--height", args.height)):
        if value < (2 if flag == "--steps" else 8):
            raise InputError(f"must be >= {2 if flag == '--steps' else 8}, got {value}", key=flag)
    config = turntable_config(steps=args.steps, width=args.width, height=args.height)
    t = time.perf_counter()
    res = simulate_turntable(args.out, config=config, seed=args.seed, noise_dn=args.noise_dn)
    logging.getLogger("lvlgpu").info("%d turntable frames %dx%d in %.1f s -> %s", config.scan.steps,
                                     config.camera.width_px, config.camera.height_px,
                                     time.perf_counter() - t, res.root)
    return 0


def _vector(text: str | None, flag: str):
    from lvlgpu.cli.common import parse_numbers

    return None if text is None else parse_numbers(text, 3, key=flag, form="X,Y,Z")


def _poses(args, config):
    """The nominal config (--position, --start-angle) and the true pose (--true-*), checked."""
    import dataclasses
    import math

    from lvlgpu.errors import InputError
    from lvlgpu.sim import default_room

    for flag, value in (("--start-angle", args.start_angle), ("--true-start-angle", args.true_start_angle)):
        if value is not None and not math.isfinite(value):
            raise InputError(f"must be a finite number, got {value}", key=flag)
    changes = {}
    position = _vector(args.position, "--position")
    if position is not None:
        changes["position_m"] = position
    if args.start_angle is not None:
        changes["start_angle_deg"] = args.start_angle
    if changes:
        config = dataclasses.replace(config, scan=dataclasses.replace(config.scan, **changes))
    room = default_room()
    for flag, pos in (("--position", config.scan.position_m),
                      ("--true-position", _vector(args.true_position, "--true-position"))):
        if pos is not None:
            try:
                room.check_inside(pos)
            except InputError as exc:
                raise InputError(exc.reason, key=flag) from None
    return config, _vector(args.true_position, "--true-position"), args.true_start_angle
