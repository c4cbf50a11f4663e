"""Drive a rotary head over GRBL 1.1 and capture a scan set.

For k in 0..K-1: move the head (GRBL X axis, degrees) to phi_k, wait until Idle and the settle
time, laser on, capture, write frame k atomically and log it (acquisition.jsonl). The laser is
switched off at the end and on any error or Ctrl-C. --resume finishes an interrupted scan set.
Ports: /dev/ttyUSB0, COM3, any pyserial URL, or sim:// (the simulated head). Cameras: an OpenCV
index, /dev/videoN, replay:DIR or sim: (the simulator's view at the commanded angle).

--calibrate camera|laser|axis takes calibration captures into OUT/camera, OUT/laser or OUT/axis
(for `lvlgpu calibrate OUT`): board views with the laser off; laser-on/off pairs; or the head
turned --step-deg between views of a fixed board. For camera and laser views you place the board
and press Enter before each (not with replay: or sim:, where sim: renders --board through the
config's [calibration] device). See docs/calibration.md.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", required=True, help="serial port or URL: /dev/ttyUSB0, COM3, sim://")
    parser.add_argument("--camera", required=True, help="N, /dev/videoN, replay:DIR, sim: or sim:seed=S")
    parser.add_argument("-o", "--out", "--output", dest="output", required=True, metavar="SCANSET",
                        help="scan set folder to write (--calibrate: the captures folder)")
    parser.add_argument("--config", metavar="FILE", help="scan.toml with the camera, laser and scan "
                        "settings (a new scan needs it; --resume reads the scan set's own)")
    parser.add_argument("--steps", type=int, metavar="K", help="frames per turn (overrides scan.steps)")
    parser.add_argument("--resume", action="store_true", help="capture only the frames still missing")
    parser.add_argument("--settle", type=float, default=0.2, metavar="S",
                        help="seconds to wait after each move (default 0.2)")
    parser.add_argument("--feed", type=float, default=1800.0, metavar="F",
                        help="head speed, degrees per minute (default 1800)")
    parser.add_argument("--baud", type=int, default=115200, metavar="B", help="baud rate (default 115200)")
    parser.add_argument("--timeout", type=float, default=5.0, metavar="S",
                        help="seconds to wait for any answer of the controller (default 5)")
    parser.add_argument("--move-cmd", default="G90 G1 X{angle:.4f} F{feed:g}", metavar="FMT",
                        help="move command, formatted with {angle} (deg) and {feed} (deg/min)")
    parser.add_argument("--laser-on-cmd", default="M3 S1000", metavar="CMD", help="default 'M3 S1000'")
    parser.add_argument("--laser-off-cmd", default="M5", metavar="CMD", help="default 'M5'")
    parser.add_argument("--exposure", type=float, help="OpenCV camera exposure (driver units)")
    parser.add_argument("--discard", type=int, default=4, metavar="N",
                        help="buffered camera frames dropped after each move (default 4)")
    g = parser.add_argument_group("calibration captures")
    g.add_argument("--calibrate", choices=("camera", "laser", "axis"),
                   help="take calibration captures into OUT/camera, OUT/laser or OUT/axis")
    g.add_argument("--views", type=int, metavar="N",
                   help="views to take (default 12 camera, 6 laser poses, 7 axis)")
    g.add_argument("--step-deg", type=float, default=3.0, metavar="DEG",
                   help="head turn between axis views (default 3)")
    g.add_argument("--board", default="chessboard:9x6:0.025", metavar="SPEC",
                   help="the board sim: renders (default chessboard:9x6:0.025)")


def run(args) -> int:
    import logging

    from lvlgpu.cli.common import progress
    from lvlgpu.config import load_scanset_config
    from lvlgpu.errors import InputError
    from lvlgpu.hardware.acquire import acquire, missing_frames, resolve_config, start_scanset
    from lvlgpu.hardware.camera import open_camera
    from lvlgpu.hardware.grbl import GrblCommands, GrblHead
    from lvlgpu.io.scanset import ScanSet

    log = logging.getLogger("lvlgpu.acquire")
    if args.steps is not None and args.steps < 2:
        raise InputError(f"must be >= 2, got {args.steps}", key="--steps")
    if args.feed <= 0:
        raise InputError(f"must be > 0 degrees per minute, got {args.feed:g}", key="--feed")
    if args.settle < 0:
        raise InputError(f"must be >= 0 seconds, got {args.settle:g}", key="--settle")
    if args.timeout <= 0:
        raise InputError(f"must be > 0 seconds, got {args.timeout:g}", key="--timeout")
    commands = GrblCommands(move=args.move_cmd, laser_on=args.laser_on_cmd, laser_off=args.laser_off_cmd)
    if args.calibrate is not None:
        return _run_calibration(args, commands)
    config = None if args.config is None else load_scanset_config(args.config)
    # Everything is checked before the hardware is touched, and nothing is written until the
    # camera and the controller are both answering.
    config = resolve_config(args.output, config, resume=args.resume, steps=args.steps)
    with open_camera(args.camera, config=config, exposure=args.exposure, discard=args.discard) as camera:
        with GrblHead(args.port, baudrate=args.baud, timeout=args.timeout, commands=commands) as head:
            log.info("connected to Grbl %s at %s", head.version, args.port)
            start_scanset(args.output, config)
            todo = missing_frames(args.output, config)
            bar = lambda it: progress(it, total=len(todo), desc="acquire", unit="frame")  # noqa: E731
            result = acquire(head, camera, args.output, config, feed=args.feed, settle_s=args.settle,
                             indices=todo, progress=bar)
    ScanSet(args.output)  # every frame is there and readable as a scan set
    log.info("%s: %d frames captured, %d already present", args.output, len(result.captured), result.skipped)
    return 0


def _run_calibration(args, commands) -> int:
    """``--calibrate MODE``: one step's captures (hardware/acquire.acquire_calibration)."""
    import logging
    import sys

    from lvlgpu.calibrate.board import parse_board
    from lvlgpu.cli.common import progress
    from lvlgpu.config import load_scanset_config
    from lvlgpu.errors import InputError
    from lvlgpu.hardware.acquire import (DEFAULT_VIEWS, acquire_calibration, captures_folder,
                                         check_captures_folder)
    from lvlgpu.hardware.camera import SimBoardCamera, open_camera, sim_seed
    from lvlgpu.hardware.grbl import GrblHead

    log = logging.getLogger("lvlgpu.acquire")
    mode = args.calibrate
    if args.resume:
        raise InputError("calibration captures are taken in one go; drop --resume", key="--resume")
    if args.config is None:
        raise InputError("calibration captures need --config (the camera's image size)", key="--config")
    views = DEFAULT_VIEWS[mode] if args.views is None else args.views
    if views < 1:
        raise InputError(f"must be >= 1, got {views}", key="--views")
    if not (args.step_deg == args.step_deg and abs(args.step_deg) <= 90 and args.step_deg != 0):
        raise InputError(f"must be a non-zero number of degrees up to 90, got {args.step_deg:g}",
                         key="--step-deg")
    config = load_scanset_config(args.config)
    folder = check_captures_folder(captures_folder(args.output, mode))
    spec = str(args.camera).strip()
    wait = None
    if spec.startswith("sim:"):
        camera = SimBoardCamera(config, board=parse_board(args.board), mode=mode, views=views,
                                step_deg=args.step_deg, seed=sim_seed(spec))
    else:
        camera = open_camera(spec, config=config, exposure=args.exposure, discard=args.discard)
        if not spec.startswith("replay:") and mode != "axis":
            def wait(i):  # noqa: E306 - the user places the board
                print(f"view {i + 1}/{views}: place the board, then press Enter", file=sys.stderr)
                sys.stdin.readline()
    with camera:
        with GrblHead(args.port, baudrate=args.baud, timeout=args.timeout, commands=commands) as head:
            log.info("connected to Grbl %s at %s", head.version, args.port)
            if isinstance(camera, SimBoardCamera):
                camera.attach(head)
            bar = lambda it: progress(it, total=views, desc=f"calibrate {mode}", unit="view")  # noqa: E731
            written = acquire_calibration(head, camera, folder, mode, views=views, feed=args.feed,
                                          step_deg=args.step_deg, settle_s=args.settle, wait=wait,
                                          progress=bar, mount=config.device.mount)
    log.info("%s: %d files written", folder, len(written))
    return 0
