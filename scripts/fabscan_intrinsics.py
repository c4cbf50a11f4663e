"""Why FabScan's principal point is not lvlgpu's on FabScan's own calibration run, measured.

FabScan Pi (mariolukas/FabScanPi-Server, FSCalibrationActor._capture_camera_calibration) keeps only
the first 15 camera-pass views in which ``cv2.findChessboardCorners`` (ADAPTIVE_THRESH |
NORMALIZE_IMAGE | FAST_CHECK, then ``cornerSubPix`` 11x11) finds the board (``if
len(self.object_points) < 15``), and fits them with a plain ``cv2.calibrateCamera`` (no flags, the
image size passed as ``image[:, :, 0].shape``, i.e. (rows, cols): swapped, but without an intrinsic
guess OpenCV uses it only for its starting point). The camera pass turns the board through 180
degrees, so those 15 views all show it turned to one side. lvlgpu fits every view of the pass.
This script measures, on ../shared/data/real/fabscan (its README):

- ``fabscan_procedure``: FabScan's procedure on these JPEGs, plain OpenCV;
- ``windows``: every run of 15 consecutive camera-pass views, lvlgpu's corners, fitted as FabScan
  does: how far the principal point moves with the views, and the run whose distortion is nearest
  FabScan's (a fingerprint of the views it used);
- ``sets``: the pass' views on each side, all of them, both passes; OpenCV's formal sigma;
- ``models``: all views with other lens models (k3 fixed, no tangential terms, k1 alone, fixed
  aspect, rational);
- ``held_out``: the reprojection RMS each candidate's intrinsics leave on views none was fitted
  on (the scanner pass' lit board views; each side's fit on the other side), a pose per view by
  PnP with the intrinsics fixed;
- ``principal_point_sweep``: the principal point held, the rest fitted on all camera-pass views;
- ``downstream`` (``--downstream``, about 3 minutes): `lvlgpu calibrate` of the captures
  tests/test_fabscan.py sorts, with lvlgpu's own camera and with given intrinsics (FabScan's, the
  fingerprint run's, FabScan's principal point with the rest fitted on all views), then `lvlgpu
  cloud` of both scans with --refine-axis: the two lasers' clouds agreeing within 1 mm, the table
  top's flatness, the laser planes' RMS, and where in the image the table top was seen.

    .venv/bin/python scripts/fabscan_intrinsics.py ../shared/data/real/fabscan [--downstream] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

BOARD = "chessboard:10x8:0.007"
KEEP = 15                      # FabScan's cap on the camera views it fits
CAMERA_PASS = range(0, 50)     # frame 0 is stale (the board before the quarter turn), FabScan uses it
SCANNER_PASS = range(51, 134)  # its lit frames: views of the same board no fit here uses
DARK_MEAN = 30.0
SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)   # FabScan's criteria


def _grey(path: Path) -> np.ndarray:
    from lvlgpu.io.images import read_image_rgb

    return cv2.cvtColor(read_image_rgb(path, rotate=90), cv2.COLOR_RGB2GRAY)   # FabScan's portrait image


def fabscan_corners(grey: np.ndarray, board) -> np.ndarray | None:
    """FabScan's detection (FSImageProcessor._detect_chessboard): (N, 2) or None."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, c = cv2.findChessboardCorners(grey, (board.cols, board.rows), flags=flags)
    if not ok:
        return None
    return cv2.cornerSubPix(grey, c, (11, 11), (-1, -1), SUBPIX).reshape(-1, 2).astype(np.float64)


def fit(corners: dict, ids, obj, size, *, flags=0, guess=None) -> dict:
    """Plain cv2.calibrateCamera(Extended) of the views ``ids``: K, distortion, RMS, sigma."""
    ids = list(ids)
    args = ([obj.astype(np.float32)] * len(ids), [corners[i].astype(np.float32).reshape(-1, 1, 2) for i in ids],
            size, None if guess is None else guess.copy(), None)
    rms, k, d, _, _, sigma, _, _ = cv2.calibrateCameraExtended(*args, flags=flags)
    sigma = sigma.reshape(-1)
    return {"views": ids, "K": k, "d": d.reshape(-1)[:5], "rms_px": float(rms),
            "sigma_cx_cy_px": [float(sigma[2]), float(sigma[3])]}


def held_out_rms(corners: dict, ids, obj, k, d) -> float:
    """Pooled reprojection RMS (px) over views ``ids``, each posed by PnP with (k, d) fixed."""
    sq = []
    for i in ids:
        _, r, t = cv2.solvePnP(obj, corners[i], k, d)
        r, t = cv2.solvePnPRefineLM(obj, corners[i], k, d, r, t)
        p, _ = cv2.projectPoints(obj, r, t, k, d)
        sq.append(np.sum((p.reshape(-1, 2) - corners[i]) ** 2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(sq))))


def summary(k, d, ref=None) -> dict:
    out = {"fx": float(k[0, 0]), "fy": float(k[1, 1]), "cx": float(k[0, 2]), "cy": float(k[1, 2]),
           "distortion": [round(float(v), 4) for v in d]}
    if ref is not None:
        out["vs_fabscan_pct"] = {key: round(100.0 * (out[key] / ref[key] - 1.0), 2) for key in ("fx", "fy", "cx", "cy")}
    return out


def downstream(src: Path, candidates: dict, *, lowest_corner_row: float) -> dict:
    """`lvlgpu calibrate` + `lvlgpu cloud --refine-axis` of tests/test_fabscan.py's captures with
    each candidate's intrinsics (None: lvlgpu's own fit); with each, the share of the table top's
    points (within 1.5 mm of z = 0) seen below ``lowest_corner_row``, where no board corner was."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from fabscan_captures import sort_captures, sort_scan

    from lvlgpu.calibrate.board import parse_board
    from lvlgpu.calibrate.captures import calibrate_folder, calibration_toml
    from lvlgpu.cli.main import main
    from lvlgpu.io.clouds import read_cloud

    out = {}
    with tempfile.TemporaryDirectory(prefix="fabscan-intrinsics-") as tmp:
        tmp = Path(tmp)
        cap = sort_captures(src, tmp, camera=range(8, 44, 3), laser_every=2)
        scans = [sort_scan(src, tmp, "1_1", index=0, lag=1), sort_scan(src, tmp, "1_2", index=1, lag=0)]
        for name, camera in candidates.items():
            res = calibrate_folder(cap, parse_board(BOARD), laser_color="red", board_margin_m=0.012, camera=camera)
            cal = tmp / f"{name}.toml"
            cal.write_text(calibration_toml(res.calibration))
            ply = tmp / f"{name}.ply"
            if main(["-q", "cloud", *map(str, scans), "--calibration", str(cal), "--refine-axis",
                     "--points-per-frame", "820", "-o", str(ply)]) != 0:
                raise SystemExit(f"lvlgpu cloud failed with the {name} intrinsics")
            merge = json.loads(ply.with_suffix(".summary.json").read_text())["merge"]
            cloud = read_cloud(ply)
            table = np.abs(cloud.points[:, 2]) < 0.0015
            rows = np.asarray(cloud.extra["row"])[table]
            cam = res.report["camera"]
            out[name] = {"cx": cam["cx"], "cy": cam["cy"], "camera_rms_px": cam["rms_px"],
                         "laser_rms_mm": [las["residual_rms_mm"] for las in res.report["lasers"]],
                         "agree_1mm": merge["agree_1mm"], "center_shift_mm": merge["center_shift_mm"],
                         "table_rms_mm": merge["table_rms_mm"],
                         "table_points_below_corners": float(np.mean(rows > lowest_corner_row)),
                         "table_rows_5_50_95": [float(v) for v in np.percentile(rows, [5, 50, 95])]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fabscan", type=Path, help="../shared/data/real/fabscan")
    ap.add_argument("--downstream", action="store_true", help="also the clouds' figures (about 2 minutes)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    from lvlgpu.bench.report import emit_json
    from lvlgpu.calibrate.board import detect_board, parse_board

    cal_dir = args.fabscan / "calibration_8x10"
    config = args.fabscan / "fabscan-config-d106be4.json"
    if not cal_dir.is_dir() or not config.is_file():
        print(f"{args.fabscan}: no calibration_8x10/ or fabscan-config-d106be4.json (not FabScan's dummy/ folder)",
              file=sys.stderr)
        return 2
    fab = json.loads(config.read_text())["calibration"]
    fab_k, fab_d = np.array(fab["camera_matrix"], np.float64), np.array(fab["distortion_vector"], np.float64)
    ref = summary(fab_k, fab_d)
    board = parse_board(BOARD)
    obj = board.object_points()
    frames = {i: cal_dir / f"calibration_{i:03d}.jpg" for i in (*CAMERA_PASS, *SCANNER_PASS)}
    greys = {i: _grey(p) for i, p in frames.items()}
    greys = {i: g for i, g in greys.items() if g.mean() >= DARK_MEAN}   # the scanner pass' laser frames out
    size = greys[0].shape[::-1]                                         # (1232, 1640)
    ours = {i: det.image_points for i, g in greys.items() if (det := detect_board(g, board)) is not None}
    cam_views = [i for i in CAMERA_PASS if i in ours and i > 0]
    lit_views = [i for i in SCANNER_PASS if i in ours]
    doc: dict = {"fabscan": ref, "image_size": list(size), "views_found": {"camera_pass": cam_views,
                                                                             "scanner_pass": lit_views},
                 "lowest_corner_row": float(max(ours[i][:, 1].max() for i in ours))}

    # FabScan's own procedure on these JPEGs: the first 15 camera-pass views its detector finds
    theirs = {}
    for i in CAMERA_PASS:
        if len(theirs) < KEEP and (c := fabscan_corners(greys[i], board)) is not None:
            theirs[i] = c
    proc = fit(theirs, theirs, obj, tuple(greys[0].shape))   # FabScan's (rows, cols) image size
    doc["fabscan_procedure"] = dict(summary(proc["K"], proc["d"], ref), views=proc["views"], rms_px=proc["rms_px"])

    # every run of 15 consecutive camera-pass views, lvlgpu's corners
    runs = [cam_views[s:s + KEEP] for s in range(len(cam_views) - KEEP + 1)]
    runs = [r for r in runs if r[-1] - r[0] == KEEP - 1]
    windows = [dict(first=r[0], **summary(f["K"], f["d"], ref), rms_px=f["rms_px"])
               for r in runs for f in [fit(ours, r, obj, size)]]
    nearest = min(windows, key=lambda w: float(np.abs(np.subtract(w["distortion"], fab_d)).max()))
    doc["windows"] = {"cx_range": [min(w["cx"] for w in windows), max(w["cx"] for w in windows)],
                      "cy_range": [min(w["cy"] for w in windows), max(w["cy"] for w in windows)],
                      "nearest_fabscan_distortion": nearest, "runs": windows}

    half = len(cam_views) // 2
    sets = {"all camera-pass views (lvlgpu)": cam_views, "first side": cam_views[:half],
            "second side": cam_views[half:], "both passes": cam_views + lit_views,
            "fingerprint run": list(range(nearest["first"], nearest["first"] + KEEP))}
    fits = {name: fit(ours, ids, obj, size) for name, ids in sets.items()}
    doc["sets"] = {name: dict(summary(f["K"], f["d"], ref), views=len(f["views"]), rms_px=f["rms_px"],
                              sigma_cx_cy_px=f["sigma_cx_cy_px"]) for name, f in fits.items()}

    models = {"k3 fixed": cv2.CALIB_FIX_K3, "k3 fixed, no tangential": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
              "k1 alone": cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3, "fixed aspect": cv2.CALIB_FIX_ASPECT_RATIO,
              "rational": cv2.CALIB_RATIONAL_MODEL}
    doc["models"] = {name: {key: dict(summary(f["K"], f["d"], ref), rms_px=f["rms_px"])
                            for key, ids in (("camera pass", cam_views), ("both passes", cam_views + lit_views))
                            for f in [fit(ours, ids, obj, size, flags=flag)]}
                     for name, flag in models.items()}

    cands = {"FabScan's config": (fab_k, fab_d), "FabScan's procedure here": (proc["K"], proc["d"]),
             **{name: (f["K"], f["d"]) for name, f in fits.items() if name != "both passes"}}
    doc["held_out"] = {
        "scanner_pass_views": {name: held_out_rms(ours, lit_views, obj, k, d) for name, (k, d) in cands.items()},
        "first side's fit on the second side": held_out_rms(ours, sets["second side"], obj, *cands["first side"]),
        "all views' fit on the second side": held_out_rms(ours, sets["second side"], obj,
                                                         *cands["all camera-pass views (lvlgpu)"]),
        "second side's fit on the first side": held_out_rms(ours, sets["first side"], obj, *cands["second side"]),
        "all views' fit on the first side": held_out_rms(ours, sets["first side"], obj,
                                                        *cands["all camera-pass views (lvlgpu)"])}

    base = fits["all camera-pass views (lvlgpu)"]["K"]
    sweep, held_pp = [], None
    held_cy = (808.0, 816.0, base[1, 2], 832.0, 840.0, 848.0)
    for cx, cy in [(ref["cx"], ref["cy"])] + [(base[0, 2], cy) for cy in held_cy]:
        guess = base.copy()
        guess[0, 2], guess[1, 2] = cx, cy
        f = fit(ours, cam_views, obj, size, guess=guess,
                flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT)
        sweep.append({"cx": float(cx), "cy": float(cy), "fit_rms_px": f["rms_px"],
                      "held_out_rms_px": held_out_rms(ours, lit_views, obj, f["K"], f["d"])})
        held_pp = held_pp or (f["K"], f["d"])   # the first: FabScan's principal point
    doc["principal_point_sweep"] = sweep

    if args.downstream:
        fp = fits["fingerprint run"]
        doc["downstream"] = downstream(args.fabscan, {"lvlgpu": None, "fabscan": (fab_k, fab_d),
                                                      "fingerprint run": (fp["K"], fp["d"]),
                                                      "fabscan principal point, rest fitted": held_pp},
                                       lowest_corner_row=doc["lowest_corner_row"])
    emit_json(doc, args.json, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
