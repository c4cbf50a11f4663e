"""A FabScan Pi end to end on its own frames (../shared/data/real/fabscan, GPL-2.0 test data; its
README.md says what each frame is and where the traps are): the camera mounted on its side
([camera] rotate = 90), two red lasers (laser/, laser2/), dark exposures without a texture pass,
the board standing on the turning table, a table that turns clockwise.

The oracles: FabScan's own calibration of this run (fabscan-config-d106be4.json) and the plain
OpenCV calibration its README gives. The captures are subsampled (12 camera views, 12 axis views
10.8 deg apart, every other laser position) so that the calibration takes seconds, not minutes.
Why FabScan's principal point is not lvlgpu's: docs/calibration.md, scripts/fabscan_intrinsics.py.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from lvlgpu.cli.main import main

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from fabscan_captures import sort_captures, sort_scan  # noqa: E402

BOARD = "chessboard:10x8:0.007"
MARGIN = "0.012"   # the bottom inner-corner row stands 12 mm above the table (origin_distance)
FABSCAN_K = {"fx": 1319.597, "fy": 1322.35, "cx": 625.54, "cy": 808.36}   # fabscan-config-d106be4.json
PLAIN_K = {"fx": 1322.7, "fy": 1324.4, "cx": 619.4, "cy": 823.7}          # its README: plain OpenCV
PLAIN_PLANES = [((0.806, -0.025, 0.591), 0.0757), ((-0.846, -0.022, 0.533), 0.0756)]


@pytest.fixture(scope="module")
def fabscan(real_data) -> Path:
    src = real_data / "fabscan"
    if not (src / "calibration_8x10").is_dir():
        pytest.skip("../shared/data/real/fabscan is not present")
    return src


@pytest.fixture(scope="module")
def calibrated(fabscan, tmp_path_factory):
    """`lvlgpu calibrate` of the sorted, subsampled captures: (report, calibration.toml path)."""
    out = tmp_path_factory.mktemp("fabscan")
    cap = sort_captures(fabscan, out, camera=range(8, 44, 3), laser_every=2)
    cal = out / "cal.toml"
    rc = main(["calibrate", str(cap), "--board", BOARD, "--laser-color", "red", "--board-margin-m", MARGIN,
               "-o", str(cal)])
    assert rc == 0
    return json.loads(cal.with_suffix(".json").read_text()), cal


def test_the_sorted_captures_are_the_runs_passes(fabscan, tmp_path):
    cap = sort_captures(fabscan, tmp_path)
    assert len(list((cap / "camera").glob("*.jpg"))) == 49          # frames 1-49: 0 is stale
    assert len(list((cap / "axis").glob("*.jpg"))) == 49
    for folder in ("laser", "laser2"):   # 17 positions facing the camera, each with its lit twin
        views = sorted((cap / folder).glob("*.jpg"))
        assert len(views) == 34 and sum(p.stem.endswith("-off") for p in views) == 17
    # laser 0's frame follows its position's lit frame, laser 1's comes after it
    assert (cap / "laser/068.jpg").resolve().name == "calibration_068.jpg"
    assert (cap / "laser/068-off.jpg").resolve().name == "calibration_067.jpg"
    assert (cap / "laser2/069-off.jpg").resolve().name == "calibration_067.jpg"
    assert "rotate = 90" in (cap / "captures.toml").read_text()


def test_camera_against_fabscans_own_intrinsics(calibrated):
    cam = calibrated[0]["camera"]
    assert calibrated[0]["image_size"] == [1232, 1640]   # the portrait image FabScan calibrates
    for key in ("fx", "fy"):
        assert cam[key] == pytest.approx(FABSCAN_K[key], rel=0.01)
    # the principal point from views on both sides of the turn: plain OpenCV's within 1 % (its
    # README: 619.4, 823.7), not FabScan's (625.5, 808.4: 1.1 and 1.8 % off), which comes from
    # views on one side only (the next test)
    for key in ("cx", "cy"):
        assert cam[key] == pytest.approx(PLAIN_K[key], rel=0.01)
    assert cam["rms_px"] < 1.0


ONE_SIDE = range(8, 24, 3)    # the first six of the calibrated captures' twelve camera views
HELD_OUT = (58, 62, 66, 76, 88, 100, 112, 120)   # scanner-pass board views, across its half turn


def _views(fabscan, frames):
    from lvlgpu.calibrate.board import detect_board, parse_board
    from lvlgpu.io.images import read_image_rgb

    board = parse_board(BOARD)
    out = []
    for i in frames:
        rgb = read_image_rgb(fabscan / "calibration_8x10" / f"calibration_{i:03d}.jpg", rotate=90)
        det = detect_board(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), board)
        assert det is not None, i
        out.append(det)
    return out


def _reprojection_rms(views, k, dist) -> float:
    from lvlgpu.calibrate.camera import camera_with_intrinsics

    return camera_with_intrinsics(views, k, dist).rms_px


def test_fabscans_principal_point_is_one_side_of_the_turn(fabscan, calibrated):
    """FabScan fits only the first 15 camera-pass views it finds the board in
    (FSCalibrationActor._capture_camera_calibration: `if len(self.object_points) < 15`), all with
    the board turned to one side. lvlgpu's camera step given such views (the first half of the
    captures' camera views) finds FabScan's camera within 1 %, principal point included. On board
    views neither was fitted on (the scanner pass'), the intrinsics from both sides reproject
    better than FabScan's and than these: they describe the camera better."""
    from lvlgpu.calibrate.camera import calibrate_camera

    side = calibrate_camera(_views(fabscan, ONE_SIDE), (1232, 1640))
    k = side.camera_matrix
    for key, value in zip(("fx", "fy", "cx", "cy"), (k[0, 0], k[1, 1], k[0, 2], k[1, 2])):
        assert value == pytest.approx(FABSCAN_K[key], rel=0.01), key
    assert abs(k[1, 2] - PLAIN_K["cy"]) > 10.0           # and 15 px from both sides' cy
    cam = calibrated[0]["camera"]
    both = (np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]]), cam["distortion"])
    fab = json.loads((fabscan / "fabscan-config-d106be4.json").read_text())["calibration"]
    held = _views(fabscan, HELD_OUT)
    rms_both = _reprojection_rms(held, *both)
    rms_fabscan = _reprojection_rms(held, fab["camera_matrix"], fab["distortion_vector"])
    rms_side = _reprojection_rms(held, k, side.distortion)
    assert rms_both < 0.97 * min(rms_fabscan, rms_side), (rms_both, rms_fabscan, rms_side)


def test_both_laser_planes(calibrated):
    report, path = calibrated
    lasers = report["lasers"]
    assert [las["folder"] for las in lasers] == ["laser/", "laser2/"]
    for las, (normal, d) in zip(lasers, PLAIN_PLANES):
        assert las["residual_rms_mm"] <= 0.2
        n = np.asarray(las["plane"][:3])
        assert np.degrees(np.arccos(abs(n @ normal) / np.linalg.norm(normal))) < 1.0
        assert las["plane"][3] == pytest.approx(d, abs=0.0007)
    text = path.read_text()
    assert "laser_planes = [[" in text


def test_axis_from_the_board_turned_on_the_table(calibrated):
    ax = calibrated[0]["axis"]
    assert ax["mount"] == "turntable" and ax["target"] == "board"
    assert ax["step_measured_deg"] == pytest.approx(10.8, rel=0.003)   # 3 x 64 motor steps of 6400
    # FabScan's platform_translation (mm, camera frame), across the axis: the same point
    fab = np.array([-5.430927137402857, 43.62788603762748, 135.60691021341583]) / 1000.0
    a, c = np.asarray(ax["head_axis"]), np.asarray(ax["head_center_m"])
    d = c - fab
    assert np.linalg.norm(d - (d @ a) * a) < 0.0015
    assert abs(a @ [0.0, -1.0, 0.0]) > 0.998   # the table's up is the portrait image's up


def test_a_capture_without_the_board_is_refused(fabscan, tmp_path, capsys):
    cap = sort_captures(fabscan, tmp_path, camera=range(1, 3))   # the board edge-on: not found
    rc = main(["calibrate", str(cap), "--board", BOARD, "--laser-color", "red", "-o", str(tmp_path / "c.toml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    errors = [line for line in err if ": error:" in line]   # the views skipped are logged before it
    assert len(errors) == 1 and errors[0] == err[-1]
    assert "camera" in err[-1] and "usable board view" in err[-1] and "Traceback" not in "\n".join(err)
    assert not (tmp_path / "c.toml").exists()


@pytest.fixture(scope="module")
def bust(fabscan, calibrated, tmp_path_factory) -> Path:
    """The bust's cloud, both lasers merged (`lvlgpu cloud 1_1 1_2 --refine-axis`): bust.ply, with
    bust.summary.json and bust.calibration.toml beside it. Made once for the module's tests."""
    _, cal = calibrated
    out = tmp_path_factory.mktemp("bust")
    scans = [sort_scan(fabscan, out, "1_1", index=0, lag=1),   # 1_1/ lags a frame
             sort_scan(fabscan, out, "1_2", index=1, lag=0)]
    rc = main(["cloud", *map(str, scans), "--calibration", str(cal), "--refine-axis",
               "--points-per-frame", "820", "-o", str(out / "bust.ply")])
    assert rc == 0
    return out / "bust.ply"


@pytest.mark.slow
def test_the_bust_from_both_lasers(bust):
    """Each laser's scan, and the two merged: after a turn about the axis (the scans start at other
    table angles) and the axis refined from them, 90 % of one within 1 mm of the other."""
    summary = json.loads(bust.with_suffix(".summary.json").read_text())
    merge = summary["merge"]
    assert merge["agree_1mm"] >= 0.9 > merge["agree_1mm_before"]
    assert 2.0 < merge["center_shift_mm"] < 6.0      # its README: an axis moved about 4 mm
    assert max(merge["table_rms_mm"]) <= 0.4          # the free table top, in each scan's cloud
    for per in summary["per_scan"]:
        assert per["counts"]["colour_sources"]["laser"] == per["points"]   # no texture pass
    refined = bust.with_suffix(".calibration.toml").read_text()
    assert "head_center_m" in refined


@pytest.mark.slow
def test_the_bust_meshed_closed_and_on_its_data(bust, tmp_path):
    """`lvlgpu mesh` at its default depth: one closed piece (trimesh the oracle) that covers the
    bust's data without inventing it (issue 32's "real frames")."""
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("open3d")
    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.mesh.measure import cloud_fit

    out = tmp_path / "bust.stl"
    assert main(["mesh", str(bust), "-o", str(out)]) == 0
    mesh = trimesh.load(out, force="mesh", process=True)   # STL: vertices merged on load
    parts = mesh.split(only_watertight=False)
    assert len(parts) == 1
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    doc = json.loads(out.with_suffix(".json").read_text())
    fit = cloud_fit(mesh.vertices, mesh.faces, read_cloud(bust).points,
                    table_cut_m=doc["settings"]["table_cut_m"], table_z_m=doc["settings"]["table_z_m"])
    assert fit["cloud_points"] > 50_000
    assert fit["cloud_within_1mm"] >= 0.90
    assert fit["vertex_to_cloud_median_mm"] <= 1.0


@pytest.mark.slow
def test_the_bust_cloud_is_levelled_along_its_table_frame(bust, tmp_path):
    """`lvlgpu planes` of the bust's cloud, no options, takes its up from the table frame (z up the
    axis) and refines it on the table top, where searching it let the bust's curved patches
    outvote the table (FabScan's laser-0 cloud: up came out horizontal, (-0.82, 0.57, 0.00)); qD is
    the working volume's 0.48 mm raised to the cloud's floor (both lasers' table layers merged
    spread 1 mm: some 2 mm), and the table top is a plane within 0.5 deg of z (up within 1 deg)."""
    out = tmp_path / "planes"
    assert main(["-q", "planes", str(bust), "-o", str(out), "--no-report", "--no-preview"]) == 0
    doc = json.loads((out / "planes.json").read_text())
    floor = json.loads((out / "summary.json").read_text())["settings"]["scale"]["qd_floor"]
    assert floor["raised"] and floor["default_qd_m"] == pytest.approx(0.00048) and doc["qd_m"] == floor["qd_m"]
    up = np.asarray(doc["frame"]["up"])
    assert np.degrees(np.arccos(min(1.0, up[2]))) <= 1.0, up   # measured 0.54 deg (0.5 at qD 1 mm)
    top = [p for p in doc["planes"] if abs(p["normal"][2]) >= np.cos(np.radians(0.5)) and abs(p["offset_m"]) <= 0.02]
    assert top and max(p["area_m2"] for p in top) >= 0.005, [(p["normal"], p["offset_m"], p["area_m2"])
                                                               for p in doc["planes"]]


@pytest.fixture(scope="module")
def laser0(fabscan, calibrated, tmp_path_factory) -> Path:
    """Laser 0's cloud alone (`lvlgpu cloud 1_1`, issue 31's real turntable): l0.ply with
    l0.summary.json beside it."""
    _, cal = calibrated
    out = tmp_path_factory.mktemp("laser0")
    scan = sort_scan(fabscan, out, "1_1", index=0, lag=1)
    assert main(["-q", "cloud", str(scan), "--calibration", str(cal), "-o", str(out / "l0.ply")]) == 0
    return out / "l0.ply"


def _free_table(points, level_m: float):
    """The oracle's table top: the least-squares plane of the points within 2 mm of the table's
    level and inside 55 mm of the axis (the working volume's edge, 57 mm, holds a ring of other
    points), and the free table's area: the annulus between the layer's 1st and 99th percentile
    radii (the bust's foot, the table's edge)."""
    z = points[:, 2]
    r = np.hypot(points[:, 0], points[:, 1])
    q = points[(np.abs(z - level_m) <= 0.002) & (r <= 0.055)]
    a = np.c_[q[:, :2], np.ones(len(q))]
    (gx, gy, _), *_ = np.linalg.lstsq(a, q[:, 2], rcond=None)
    normal = np.array([-gx, -gy, 1.0]) / np.linalg.norm([gx, gy, 1.0])
    r_in, r_out = np.quantile(np.hypot(q[:, 0], q[:, 1]), [0.01, 0.99])
    return normal, np.pi * (r_out ** 2 - r_in ** 2)


@pytest.mark.slow
def test_laser0_table_top_at_the_defaults(laser0, tmp_path):
    """`lvlgpu planes l0.ply`, no options (issue 31: at the working volume's qD 0.48 mm the table's
    cells held points in 19 % of it, below the fifth an element needs, and no table top was
    found): qD is raised to the cloud's floor, 2 x the table layer's noise (0.46 mm robust sigma;
    its lines fill cells of 0.58 mm), 0.92 mm, recorded in summary.json with why; the table top is
    one plane within 0.1 deg of the oracle's least-squares table (and 1 deg of z), its area
    90-115 % of the free table's annulus (measured: 86.6 cm^2, 106 % of 81.6; the outline is rounded out
    by up to a cell, and the bust's foot is no circle)."""
    from lvlgpu.io.clouds import read_cloud

    out = tmp_path / "planes"
    assert main(["-q", "planes", str(laser0), "-o", str(out), "--no-report", "--no-preview"]) == 0
    doc = json.loads((out / "planes.json").read_text())
    floor = json.loads((out / "summary.json").read_text())["settings"]["scale"]["qd_floor"]
    measured = floor["measured"]
    assert floor["raised"] and floor["default_qd_m"] == pytest.approx(0.00048)
    assert 0.0003 <= measured["noise_m"] <= 0.0007 and measured["spacing_m"] <= measured["floor_m"]
    assert 0.0006 <= doc["qd_m"] == measured["floor_m"] <= 0.002
    top = [p for p in doc["planes"] if abs(p["normal"][2]) >= np.cos(np.radians(1.0))]
    assert len(top) == 1, [(p["normal"], p["offset_m"], p["area_m2"]) for p in doc["planes"]]
    normal, free_m2 = _free_table(read_cloud(laser0).points.astype(np.float64), measured["level_m"])
    assert np.degrees(np.arccos(min(1.0, abs(float(np.dot(top[0]["normal"], normal)))))) <= 0.1
    assert 0.9 * free_m2 <= top[0]["area_m2"] <= 1.15 * free_m2, (top[0]["area_m2"], free_m2)
