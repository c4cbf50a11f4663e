"""Sort a FabScan Pi's own run into lvlgpu's captures and scan sets, by links (nothing copied).

    python scripts/fabscan_captures.py ../shared/data/real/fabscan OUT

writes OUT/captures/ (camera/, axis/ + axis.toml, laser/ and laser2/ with their twins,
captures.toml: rotate = 90) and OUT/scan-1/, OUT/scan-2/ (scan.toml, frames/ a folder of links),
as the data's README.md describes the run (mariolukas/FabScanPi-Server, folder dummy/):

- calibration frames 0-49: the camera pass, one lit frame per table position, turned -64 motor
  steps (3.6 deg counter-clockwise seen from above) from one to the next; frame 0 is stale (the
  board before the quarter turn) and left out. camera/ and axis/ take frames 1-49.
- calibration frames 50-133: the scanner pass; frame 50 is stale. At each position a lit frame
  and, where the board faces the camera, a dark laser-0 and a dark laser-1 frame after it. The
  dark frames are found by their brightness (not by position), each laser frame gets its
  position's lit frame as twin (NN-off).
- the scans: 1_1/ (laser 0) and 1_2/ (laser 1), 101 frames, +64 steps (3.6 deg clockwise) apart,
  frame 100 repeating frame 0; in 1_1/ the camera lagged a frame (its frame 0 repeats frame 1),
  so there frames 1-100 are the turn's 100 positions.

The frames are 1640 x 1232 as stored; FabScan reads them as ``cv2.flip(cv2.transpose(img), 1)``,
which is ``[camera] rotate = 90``. The Raspberry Pi camera's nominal focal length (3.04 mm, 2.24 um
binned pixels) only fills scan.toml's required keys: the calibration replaces it.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

CAMERA_PASS = range(1, 50)        # frame 0 is stale
SCANNER_PASS = range(51, 134)     # frame 50 is stale
DARK_MEAN = 30.0                  # a laser frame's mean grey level (the lit ones are 100-140)
STEPS = 100                       # positions a turn (6400 motor steps / 64)
STEP_DEG = 3.6

SCAN_TOML = """\
# A FabScan Pi scan ({source}), sorted by scripts/fabscan_captures.py
[camera]
width_px = 1640
height_px = 1232
focal_length_mm = 3.04
pixel_size_mm = 0.00224
rotate = 90

[laser]
baseline_m = 0.08
color = "red"
index = {index}

[scan]
mount = "turntable"
turn = "cw"
steps = {steps}
start_angle_deg = 0.0
frames = "frames/{{k:06d}}.jpg"
# the working volume: the table (57.7 mm radius) and the bust (76 mm tall); the static laser line
# on the housing behind, a ring 63 mm from the axis and 95-125 mm up, stays out
working_radius_m = 0.06
working_height_m = 0.09
"""


def _link(dst: Path, src: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    dst.symlink_to(src.resolve())


def _mean_grey(path: Path) -> float:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_REDUCED_GRAYSCALE_8)
    if img is None:
        raise SystemExit(f"{path}: not a readable JPEG")
    return float(img.mean())


def sort_captures(src: Path, out: Path, *, camera=CAMERA_PASS, scanner=SCANNER_PASS,
                  laser_every: int = 1) -> Path:
    """OUT/captures from SRC/calibration_8x10 (module docstring). Returns the captures folder.

    ``camera``: the camera pass' frames for camera/ and axis/, evenly spaced (a subsample, e.g.
    range(8, 44, 3), makes axis.toml's step a multiple of 3.6 deg); ``laser_every``: keep every
    n-th laser position (fewer views, a faster calibration)."""
    camera = list(camera)
    spacing = {b - a for a, b in zip(camera, camera[1:])}
    if len(spacing) > 1:
        raise SystemExit(f"camera frames must be evenly spaced, got {camera}")
    cal = src / "calibration_8x10"
    frame = {i: cal / f"calibration_{i:03d}.jpg" for i in range(134)}
    missing = [str(p) for i, p in frame.items() if (i in camera or i in scanner) and not p.is_file()]
    if missing:
        raise SystemExit(f"{missing[0]}: missing calibration frame")
    cap = out / "captures"
    for n, i in enumerate(camera):
        _link(cap / "camera" / f"{i:03d}.jpg", frame[i])
        _link(cap / "axis" / f"{n:03d}.jpg", frame[i])  # consecutive positions, 3.6 deg apart
    (cap / "axis" / "axis.toml").write_text(
        f'# the camera pass: -64 motor steps (3.6 deg counter-clockwise from above) a view\n'
        f'step_deg = {STEP_DEG * (spacing.pop() if spacing else 1):g}\nmount = "turntable"\nturn = "ccw"\n')
    lit, lasers, position = None, [], -1
    for i in scanner:
        if _mean_grey(frame[i]) >= DARK_MEAN:
            lit, lasers = i, []
            continue
        lasers.append(i)
        if len(lasers) == 1:
            position += 1
        if lit is None or position % laser_every:
            continue
        folder = "laser" if len(lasers) == 1 else f"laser{len(lasers)}"
        _link(cap / folder / f"{i:03d}.jpg", frame[i])
        _link(cap / folder / f"{i:03d}-off.jpg", frame[lit])
    (cap / "captures.toml").write_text("# FabScan reads its frames as cv2.flip(cv2.transpose(img), 1)\n"
                                       "[camera]\nrotate = 90\n")
    return cap


def sort_scan(src: Path, out: Path, name: str, *, index: int, lag: int, steps: int = STEPS,
              every: int = 1) -> Path:
    """OUT/NAME: a scan set of SRC/NAME's frames lag..lag+steps-1 (every ``every``-th: a coarser
    turn of steps / every positions), laser ``index``."""
    frames = sorted((src / name).glob("*.jpg"))
    if len(frames) < lag + steps:
        raise SystemExit(f"{src / name}: {len(frames)} frames, {lag + steps} needed")
    root = out / f"scan-{name}"
    picked = frames[lag:lag + steps:every]
    for k, p in enumerate(picked):
        _link(root / "frames" / f"{k:06d}.jpg", p)
    (root / "scan.toml").write_text(SCAN_TOML.format(source=f"{name}/, frames {lag}-{lag + steps - 1}",
                                                     index=index, steps=len(picked)))
    return root


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("fabscan", type=Path, help="../shared/data/real/fabscan")
    ap.add_argument("out", type=Path)
    ap.add_argument("--every", type=int, default=1, help="keep every n-th scan frame (default all)")
    args = ap.parse_args(argv)
    if not (args.fabscan / "calibration_8x10").is_dir():
        print(f"{args.fabscan}: no calibration_8x10/ (not FabScan's dummy/ folder)", file=sys.stderr)
        return 2
    cap = sort_captures(args.fabscan, args.out)
    s1 = sort_scan(args.fabscan, args.out, "1_1", index=0, lag=1, every=args.every)
    s2 = sort_scan(args.fabscan, args.out, "1_2", index=1, lag=0, every=args.every)
    for p in (cap, s1, s2):
        print(os.fspath(p))
    return 0


if __name__ == "__main__":
    sys.exit(main())
