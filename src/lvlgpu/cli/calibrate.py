"""Calibrate a real head or turntable from its captures: camera intrinsics, laser plane and axis.

CAPTURES holds camera/*.png (board views, laser off), laser/NN.png (laser on; with NN-off.png, the
same view laser off, where the owner took one; laser2/, laser3/ ... for more lasers: laser_planes),
captures.toml ([camera] rotate / flip, applied to every capture) and axis/*.png with axis.toml (step_deg, mount =
"head" or "turntable": the board or loose ArUco markers, --markers DICT:SIDE_M, turned step_deg
between images); every step whose folder is there runs (camera always). Writes the [calibration]
table to -o (with mount and working_radius_m on a turntable), and beside it calibration.json
(true RMS reprojection error, per-view errors, laser-plane residual, axis residual and
uncertainty, the measured step, per step which views were used and which skipped and why) and
calibration.png (detections drawn). Boards: chessboard:COLSxROWS:SQUARE_M (inner corners) or
charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT[:legacy] (squares). See docs/calibration.md.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("captures", metavar="CAPTURES",
                        help="captures folder (camera/, laser/[, laser2/ ...], axis/[, captures.toml])")
    parser.add_argument("--board", required=True, metavar="SPEC",
                        help="chessboard:9x6:0.025 or charuco:7x5:0.04:0.03:DICT_4X4_50[:legacy]")
    parser.add_argument("-o", "--out", "--output", dest="output", required=True, metavar="FILE",
                        help="calibration.toml to write (.json and .png reports beside it)")
    parser.add_argument("--axis-offset-m", metavar="X,Y,Z",
                        help="head_center_m measured by hand (camera frame, metres), used where "
                             "there are no axis captures, e.g. 0,0,-0.035")
    parser.add_argument("--baseline-m", type=float, metavar="H",
                        help="the ideal laser sheet's offset, used where there are no laser captures")
    parser.add_argument("--laser-color", choices=("green", "red"), default="green",
                        help="the laser's colour (default green)")
    parser.add_argument("--board-margin-m", type=float, metavar="M",
                        help="the board's white margin past its printed squares, metres: laser "
                             "stripe points there count (default: one square)")
    parser.add_argument("--markers", metavar="DICT:SIDE_M",
                        help="loose ArUco markers tracked in the axis views instead of the board, "
                             "e.g. DICT_4X4_50:0.03")


def _vector(text: str, flag: str) -> tuple[float, float, float]:
    from lvlgpu.cli.common import parse_numbers

    return parse_numbers(text, 3, key=flag, form="X,Y,Z in metres")


def run(args) -> int:
    import json
    import logging
    from pathlib import Path

    from lvlgpu.calibrate.board import parse_board
    from lvlgpu.calibrate.captures import calibrate_folder, calibration_toml
    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import check_output_path, write_text_atomic
    from lvlgpu.io.images import write_image

    log = logging.getLogger("lvlgpu.calibrate")
    board = parse_board(args.board)
    offset = None if args.axis_offset_m is None else _vector(args.axis_offset_m, "--axis-offset-m")
    if args.baseline_m is not None and not (args.baseline_m > 0 and args.baseline_m < 10):
        raise InputError(f"must be > 0 and < 10 metres, got {args.baseline_m:g}", key="--baseline-m")
    if args.board_margin_m is not None and not (0 <= args.board_margin_m < 1):
        raise InputError(f"must be >= 0 and < 1 metre, got {args.board_margin_m:g}", key="--board-margin-m")
    markers = None
    if args.markers is not None:
        from lvlgpu.calibrate.markers import parse_markers

        markers = parse_markers(args.markers)
    out = Path(args.output)
    if out.suffix.lower() != ".toml":
        raise InputError("must be a .toml file (the [calibration] table)", path=out, key="-o")
    report_path, overlay_path = out.with_suffix(".json"), out.with_suffix(".png")
    for path in (out, report_path, overlay_path):
        check_output_path(path, flag="-o")
    result = calibrate_folder(args.captures, board, axis_offset_m=offset, baseline_m=args.baseline_m,
                              laser_color=args.laser_color, board_margin_m=args.board_margin_m,
                              markers=markers)
    report = dict(result.report, outputs={"calibration": out.name, "report": report_path.name,
                                          "overlay": overlay_path.name})
    write_image(overlay_path, result.overlay)
    write_text_atomic(report_path, json.dumps(report, indent=2) + "\n")
    header = (f"lvlgpu calibrate {args.captures} --board {args.board}\n"
              f"camera RMS {report['camera']['rms_px']:.3f} px; laser: {report['laser']['source']}; "
              f"axis: {report['axis']['source'].split(':')[0].split(' (')[0]}\nreport: {report_path.name}")
    write_text_atomic(out, calibration_toml(result.calibration, header))
    cam = report["camera"]
    log.info("camera: %d views, RMS %.3f px (fx %.2f fy %.2f cx %.2f cy %.2f)", cam["views_used"],
             cam["rms_px"], cam["fx"], cam["fy"], cam["cx"], cam["cy"])
    for i, las in enumerate(report.get("lasers", [report["laser"]])):
        if "points" in las:
            log.info("laser %d (%s): %d poses, %d points, residual RMS %.3f mm", i,
                     las.get("folder", "laser/"), las["poses_used"], las["points"], las["residual_rms_mm"])
    ax = report["axis"]
    log.info("axis: %s; offset %.1f mm", ax["source"], ax["offset_mm"])
    if "step_measured_deg" in ax:
        log.info("axis (%s, %s): step %.4f deg measured (+-%.4f; axis.toml %.4f), axis +-%.3f deg, "
                 "residual %.3f px, working radius %s", ax["mount"], ax["target"], ax["step_measured_deg"],
                 ax["step_std_deg"], ax["step_deg"], ax["axis_std_deg"], ax["residual_rms_px"],
                 f"{ax['working_radius_m']:.3f} m" if "working_radius_m" in ax else "-")
    if report["skipped"]:
        log.info("skipped %d view(s): see %s", len(report["skipped"]), report_path)
    log.info("wrote %s (digest %s)", out, report["digest"])
    return 0
