"""`lvlgpu calibrate` on the captures owners take (issue 22, part B): laser views with no laser-off
twin (hand-held boards, stripes on the white margin, saturated white cores with bloom, vanishing on
black squares), a turntable's axis from loose ArUco markers, the step measured; the real Ciclop
pattern views with and without their twins; bad input.

The simulated owner (sim/captures.py, diy_device / diy_captures): a 640x480 webcam, a green line
laser fixed at 30 degrees to the view, a 320-step turntable 0.33 m away carrying four loose
25 mm markers, a chessboard of 8x6 inner corners (20 mm) on a sheet with a 25 mm margin. Its
truth is the device's [calibration] table and the Turntable.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from lvlgpu.calibrate.board import parse_board
from lvlgpu.calibrate.markers import detect_markers, marker_poses, parse_markers
from lvlgpu.calibrate.turntable import Track, fit_rotation
from lvlgpu.cli.main import main
from lvlgpu.config import load_calibration, load_scanset_config, preset_path
from lvlgpu.sim.captures import (device_from_config, diy_captures, diy_device, render_plate,
                                 turned_pose)
from test_calibrate import _listing, _refused  # the bad-input checks of the twin path's tests

BOARD = "chessboard:8x6:0.02"
MARKERS = "DICT_4X4_50:0.025"
MARGIN_M = 0.025
AXIS_EVERY = 20            # table steps between axis views: 16 views of 22.5 deg


def _cli(argv, capsys):
    rc = main([str(a) for a in argv])
    _, err = capsys.readouterr()
    return rc, err


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)) / np.linalg.norm(a) / np.linalg.norm(b))))


@pytest.fixture(scope="module")
def owner(tmp_path_factory):
    """The owner's captures (camera/, laser/ without twins, axis/ with the markers) and
    `lvlgpu calibrate` on them: (device, table, captures, out folder)."""
    device, table = diy_device()
    root = tmp_path_factory.mktemp("diy")
    caps = diy_captures(root / "captures", device, table, parse_board(BOARD), margin_m=MARGIN_M,
                        camera_views=10, laser_views=6, axis_views=16, axis_every=AXIS_EVERY)
    out = root / "out" / "calibration.toml"
    assert main(["-q", "calibrate", str(caps), "--board", BOARD, "--markers", MARKERS,
                 "--board-margin-m", str(MARGIN_M), "-o", str(out)]) == 0
    return device, table, caps, out


def test_captures_are_like_the_owners(owner):
    """No laser-off twins; the stripe clips to a white core on white paper; two views put it on
    the white margin only; a hand holds the sheet in some; the axis views are the empty table
    turning, mount = turntable."""
    device, table, caps, _ = owner
    names = sorted(p.name for p in (caps / "laser").iterdir())
    assert names == [f"{i:02d}.png" for i in range(6)]
    white_core = 0
    for name in names:
        rgb = cv2.imread(str(caps / "laser" / name))
        white_core += int((rgb.min(axis=2) >= 250).any(axis=1).sum())
    assert white_core > 6 * 60  # rows whose stripe clips in all three channels
    text = (caps / "axis" / "axis.toml").read_text()
    assert 'mount = "turntable"' in text and f"step_deg = {AXIS_EVERY * 360 / 320!r}" in text
    assert len(list((caps / "axis").glob("*.png"))) == 16


def test_recovers_the_owners_device(owner):
    """The must-show targets: fx, fy within 0.3 %, cx, cy within 1.5 px; the laser plane within
    0.1 deg and 0.5 mm; the axis within 0.2 deg and 1 mm (its point on the table top); the step
    within 0.5 %."""
    device, table, _, out = owner
    got, tr = load_calibration(out), device.calibration
    report = json.loads(out.with_suffix(".json").read_text())
    assert abs(got.fx / tr.fx - 1) < 0.003 and abs(got.fy / tr.fy - 1) < 0.003
    assert abs(got.cx - tr.cx) < 1.5 and abs(got.cy - tr.cy) < 1.5
    assert _angle_deg(got.laser_plane[:3], tr.laser_plane[:3]) < 0.1
    assert abs(got.laser_plane[3] - tr.laser_plane[3]) < 0.0005
    assert got.mount == "turntable"
    assert float(np.dot(got.head_axis, table.axis)) > math.cos(math.radians(0.2))
    assert np.linalg.norm(np.subtract(got.head_center_m, table.center_m)) < 0.001
    ax = report["axis"]
    true_step = AXIS_EVERY * table.step_deg
    assert abs(ax["step_measured_deg"] / true_step - 1) < 0.005
    assert 0 < ax["step_std_deg"] < 0.05 and 0 < ax["axis_std_deg"] < 0.2
    assert all(0 <= s < 1.0 for s in ax["center_std_mm"]) and max(ax["center_std_mm"]) > 0
    # the working radius: the markers' reach (outer corners, 0.09-0.1 m out) with a margin
    reach = max(math.hypot(x, y) for _, x, y, _ in table.markers)
    assert reach < ax["reach_radius_m"] < reach + 0.03 and got.working_radius_m > ax["reach_radius_m"]


def test_report_says_what_each_step_used(owner):
    _, _, _, out = owner
    r = json.loads(out.with_suffix(".json").read_text())
    assert [v["used"] for v in r["camera"]["views"]] == [True] * 10
    laser = r["laser"]
    assert laser["poses_used"] == 6 and all(v["twin"] is None and v["board_found_in"] == "laser-on view"
                                            for v in laser["per_pose"])
    for v in laser["per_pose"]:
        rows = v["rows"]
        assert v["points"] >= 40 and v["inliers"] >= 0.7 * v["points"]
        assert set(rows) == {"rows_on_panel", "no_stripe", "too_wide", "off_panel_edge", "on_black_or_edge"}
    # the stripe across a hand on the sheet's edge (12 mm in front of it) is on the panel and white,
    # so it is lifted; the robust fit rejects it
    off_sheet = sum(v["points"] - v["inliers"] for v in laser["per_pose"])
    assert off_sheet >= 20 and laser["outliers"] >= 20
    # the stripe vanishes on black squares and is lopsided on edges: those rows are counted
    assert sum(v["rows"]["on_black_or_edge"] + v["rows"]["no_stripe"] for v in laser["per_pose"]) > 300
    # the last two views hold the stripe on the white margin only: used all the same
    assert all(v["points"] >= 40 for v in laser["per_pose"][-2:])
    ax = r["axis"]
    assert ax["views_used"] == 16 and len(ax["views"]) == 16 and all(v["used"] for v in ax["views"])
    assert ax["objects"] == ["marker 11", "marker 19", "marker 3", "marker 7"]
    assert ax["target"] == MARKERS and ax["mount"] == "turntable"
    # the clean kind of issue 30's check: four circles about one centre, in one plane
    circles = ax["circles"]
    assert len(circles["circles"]) == 4 and all(c["views"] == 16 for c in circles["circles"])
    assert circles["centre_spread_mm"] < 0.5 and circles["plane_spread_mm"] < 0.2
    assert circles["misread_left_out"] == 0 and circles["outliers_left_out"] == 0


def test_a_step_mismatch_warns_and_measures(owner, tmp_path, capsys):
    """axis.toml says 1.5 % less than the table turns: a warning, exit 0, the true step measured."""
    _, table, caps, _ = owner
    shutil.copytree(caps / "camera", tmp_path / "c" / "camera")
    shutil.copytree(caps / "axis", tmp_path / "c" / "axis")
    nominal = AXIS_EVERY * table.step_deg / 1.015
    (tmp_path / "c" / "axis" / "axis.toml").write_text(f'step_deg = {nominal!r}\nmount = "turntable"\n')
    out = tmp_path / "cal.toml"
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "--markers", MARKERS,
                    "--baseline-m", "0.15", "-o", out], capsys)
    assert rc == 0, err
    assert "not the" in err and "axis.toml says" in err
    ax = json.loads(out.with_suffix(".json").read_text())["axis"]
    assert abs(ax["step_error_pct"] - 1.5) < 0.3
    assert abs(ax["step_measured_deg"] / (AXIS_EVERY * table.step_deg) - 1) < 0.005


def test_head_mount_tracks_markers_too():
    """A marker plate fixed in front of the realistic head while it turns 7 x 3 deg: the head's
    axis (and the step) from loose markers, against the device's truth."""
    config = load_scanset_config(preset_path("realistic-scanner"))
    device = device_from_config(config)
    _, plate = diy_device()
    spec = parse_markers(MARKERS)
    facing = np.diag([1.0, -1.0, -1.0])  # the plate's top towards the camera
    tracks: dict = {}
    for i in range(7):
        rot, t = turned_pose(device, (facing, np.array([0.0, 0.0, 0.5])), math.radians(9.0),
                             math.radians(3.0 * i))
        rgb = render_plate(device, plate, rot, t, rng=np.random.default_rng(i))
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        for mid, corners in detect_markers(grey, spec).items():
            tr = tracks.setdefault(mid, Track(f"marker {mid}", spec.object_points(), np.zeros((1, 3)),
                                              spec.object_points()))
            tr.image_points[i] = corners
            tr.poses[i] = [(r, tt) for r, tt, _ in marker_poses(corners, spec, device.camera_matrix,
                                                                 device.distortion)]
    assert len(tracks) == 4
    fit = fit_rotation(list(tracks.values()), 3.0, device.camera_matrix, device.distortion, mount="head")
    truth = config.calibration
    assert float(fit.axis @ np.array(truth.head_axis)) > math.cos(math.radians(0.2))
    assert np.linalg.norm(fit.center_m - np.array(truth.head_center_m)) < 0.002
    assert abs(fit.step_deg / 3.0 - 1) < 0.01 and fit.rms_px < 0.3


# ----------------------------------------------------------------------------------------------
# The real Ciclop pattern views (shared/data/real/ciclop/pattern, CC BY-SA 4.0, Jesus89/3DScanScience):
# the board on the turntable at two angles, each with the red lasers on and with its laser-off twin.

CICLOP_BOARD = "chessboard:11x6:0.013"
CICLOP_K = np.array([[1430.0, 0.0, 480.0], [0.0, 1430.0, 640.0], [0.0, 0.0, 1.0]])  # the notebook's


def _one_laser(rgb_bgr: np.ndarray, keep: str) -> np.ndarray:
    """The view with the Ciclop's other laser painted out (the source notebook masks an image
    half; the board must stay whole here, so only the other stripe is painted over)."""
    from lvlgpu.calibrate.board import stripe_mask

    mask = stripe_mask(np.ascontiguousarray(rgb_bgr[..., ::-1]), "red", grow_px=6)
    mask[:, :480] = 0 if keep == "left" else mask[:, :480]
    mask[:, 480:] = 0 if keep == "right" else mask[:, 480:]
    return cv2.inpaint(rgb_bgr, mask, 5, cv2.INPAINT_TELEA)


def _ciclop_folder(real: Path, dst: Path, keep: str, twins: tuple[bool, bool]) -> Path:
    src = real / "ciclop" / "pattern"
    (dst / "laser").mkdir(parents=True)
    for i, (suffix, twin) in enumerate(zip(("", "-x"), twins)):
        cv2.imwrite(str(dst / "laser" / f"{i:02d}.png"),
                    _one_laser(cv2.imread(str(src / f"laser-0-255-255-8{suffix}.png")), keep))
        if twin:
            shutil.copy(src / f"laser-background-0-255-255-8{suffix}.png", dst / "laser" / f"{i:02d}-off.png")
    return dst


@pytest.mark.slow
def test_real_ciclop_laser_plane_with_and_without_twins(real_data, tmp_path):
    """The left laser's plane from both views with their twins, and again with the first view's
    twin gone (its board found in the laser-on view itself, its stripe taken from it alone): the
    two planes agree within 0.5 deg and 1.5 mm. The right laser's plane (without the twin) crosses
    the left one's along a near-vertical line 0.25-0.40 m in front of the camera: the table's axis,
    where the Ciclop's lasers are aimed."""
    from lvlgpu.calibrate.captures import calibrate_laser

    board = parse_board(CICLOP_BOARD)
    twins, used_t, _ = calibrate_laser(_ciclop_folder(real_data, tmp_path / "t", "left", (True, True)),
                                       board, CICLOP_K, np.zeros(5), laser_color="red")
    mixed, used_m, _ = calibrate_laser(_ciclop_folder(real_data, tmp_path / "m", "left", (False, True)),
                                       board, CICLOP_K, np.zeros(5), laser_color="red")
    assert [u["board_found_in"] for u in used_t] == ["laser-off twin"] * 2
    assert [u["board_found_in"] for u in used_m] == ["laser-on view", "laser-off twin"]
    assert used_m[0]["points"] > 150 and used_m[0]["twin"] is None
    assert _angle_deg(twins.plane[:3], mixed.plane[:3]) < 0.5
    assert abs(twins.plane[3] - mixed.plane[3]) < 0.0015
    assert twins.rms_m < 0.0005 and mixed.rms_m < 0.0005
    right, _, _ = calibrate_laser(_ciclop_folder(real_data, tmp_path / "r", "right", (False, True)),
                                  board, CICLOP_K, np.zeros(5), laser_color="red")
    line = np.cross(mixed.plane[:3], right.plane[:3])
    line /= np.linalg.norm(line)
    point = np.linalg.solve(np.vstack([mixed.plane[:3], right.plane[:3], line]),
                            [mixed.plane[3], right.plane[3], 0.0])
    assert abs(line[1]) > math.cos(math.radians(5)) and 0.25 < point[2] < 0.40


# ----------------------------------------------------------------------------------------------
# Bad input: exit 2, one line naming the flag or folder, nothing written




@pytest.mark.parametrize("spec", ["DICT_9X9_50:0.03", "DICT_4X4_50", "DICT_4X4_50:0.03:x",
                                  "DICT_4X4_50:abc", "DICT_4X4_50:-0.03", ":0.03"])
def test_bad_markers_spec(owner, tmp_path, capsys, spec):
    _, _, caps, _ = owner
    rc, err = _cli(["calibrate", caps, "--board", BOARD, "--markers", spec, "-o", tmp_path / "o.toml"],
                   capsys)
    _refused(rc, err, "--markers")
    assert not list(tmp_path.iterdir())


def test_fewer_than_three_axis_views_with_a_marker(owner, tmp_path, capsys):
    _, _, caps, _ = owner
    shutil.copytree(caps / "camera", tmp_path / "c" / "camera")
    (tmp_path / "c" / "axis").mkdir()
    shutil.copy(caps / "axis" / "axis.toml", tmp_path / "c" / "axis" / "axis.toml")
    for name in ("000.png", "001.png"):
        shutil.copy(caps / "axis" / name, tmp_path / "c" / "axis" / name)
    cv2.imwrite(str(tmp_path / "c" / "axis" / "002.png"), np.full((480, 640, 3), 90, np.uint8))
    before = _listing(tmp_path)
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "--markers", MARKERS,
                    "--baseline-m", "0.15", "-o", tmp_path / "out" / "cal.toml"], capsys)
    _refused(rc, err, str(tmp_path / "c" / "axis"), "only 2 axis view(s)")
    assert "axis/002.png: skipped (no DICT_4X4_50 marker found)" in err
    assert _listing(tmp_path) == before


def test_laser_views_on_one_plane_only(owner, tmp_path, capsys):
    """Three copies of one twin-free laser view: the board on one plane only."""
    _, _, caps, _ = owner
    shutil.copytree(caps / "camera", tmp_path / "c" / "camera")
    (tmp_path / "c" / "laser").mkdir()
    for i in range(3):
        shutil.copy(caps / "laser" / "00.png", tmp_path / "c" / "laser" / f"{i:02d}.png")
    before = _listing(tmp_path)
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "-o", tmp_path / "cal.toml"], capsys)
    _refused(rc, err, str(tmp_path / "c" / "laser"), "one plane only")
    assert _listing(tmp_path) == before


@pytest.mark.parametrize("value", ["-0.01", "nan", "2"])
def test_bad_board_margin(owner, tmp_path, capsys, value):
    _, _, caps, _ = owner
    rc, err = _cli(["calibrate", caps, "--board", BOARD, "--board-margin-m", value, "-o",
                    tmp_path / "o.toml"], capsys)
    _refused(rc, err, "--board-margin-m")
    assert not list(tmp_path.iterdir())


def test_axis_toml_mount_must_be_known(owner, tmp_path, capsys):
    _, _, caps, _ = owner
    shutil.copytree(caps / "camera", tmp_path / "c" / "camera")
    shutil.copytree(caps / "axis", tmp_path / "c" / "axis")
    (tmp_path / "c" / "axis" / "axis.toml").write_text('step_deg = 22.5\nmount = "table"\n')
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "--baseline-m", "0.15", "-o",
                    tmp_path / "o.toml"], capsys)
    _refused(rc, err, "axis.toml", "mount")


def test_realistic_head_without_twins(realistic_captures, tmp_path, capsys):
    """The realistic head's laser views (unsaturated stripes) with their twins deleted: the board
    found in the laser-on views, the plane within the same targets as with the twins."""
    from lvlgpu.config import load_scanset_config, preset_path

    caps, with_twins = realistic_captures
    shutil.copytree(caps / "camera", tmp_path / "c" / "camera")
    (tmp_path / "c" / "laser").mkdir()
    for p in (caps / "laser").glob("??.png"):
        shutil.copy(p, tmp_path / "c" / "laser" / p.name)
    out = tmp_path / "cal.toml"
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", "chessboard:9x6:0.025", "-o", out], capsys)
    assert rc == 0, err
    got = load_calibration(out)
    tr = load_scanset_config(preset_path("realistic-scanner")).calibration
    twin = load_calibration(with_twins / "calibration.toml")
    assert _angle_deg(got.laser_plane[:3], tr.laser_plane[:3]) < 0.1
    assert abs(got.laser_plane[3] - tr.laser_plane[3]) < 0.0005
    assert _angle_deg(got.laser_plane[:3], twin.laser_plane[:3]) < 0.1
    laser = json.loads(out.with_suffix(".json").read_text())["laser"]
    assert all(v["board_found_in"] == "laser-on view" for v in laser["per_pose"])


def test_turntable_axis_from_a_board_lying_on_it(owner, tmp_path, capsys):
    """The board lying on the table instead of markers (12 views of 30 deg, a whole turn: the
    chessboard's 180-degree symmetry flips its corner numbering, which the tracking undoes): the
    axis, its point on the table top (the board's plane) and the step."""
    from lvlgpu.io.images import write_image
    from lvlgpu.sim.captures import board_on_table_pose, render_view

    device, table, caps, _ = owner
    board = parse_board(BOARD)
    shutil.copytree(caps / "camera", tmp_path / "c" / "camera")
    axis = tmp_path / "c" / "axis"
    axis.mkdir()
    (axis / "axis.toml").write_text('step_deg = 30.0\nmount = "turntable"\n')
    for i in range(12):
        rot, t = board_on_table_pose(table, board, math.radians(30.0 * i))
        write_image(axis / f"{i:02d}.png", render_view(device, board, rot, t, rng=np.random.default_rng(i)))
    out = tmp_path / "cal.toml"
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "--baseline-m", "0.15", "-o", out], capsys)
    assert rc == 0, err
    got = load_calibration(out)
    ax = json.loads(out.with_suffix(".json").read_text())["axis"]
    assert ax["target"] == "board" and ax["views_used"] == 12
    assert got.mount == "turntable"
    assert float(np.dot(got.head_axis, table.axis)) > math.cos(math.radians(0.2))
    assert np.linalg.norm(np.subtract(got.head_center_m, table.center_m)) < 0.001
    assert abs(ax["step_measured_deg"] / 30.0 - 1) < 0.005


def _turntable_toml(device, table, path: Path) -> Path:
    """A scan.toml of the owner's rig whose [calibration] table (mount = "turntable") is the
    simulator's truth, for `lvlgpu acquire --camera sim: --calibrate`."""
    from lvlgpu.calibrate.captures import calibration_toml
    from lvlgpu.config import CalibrationConfig

    cal = device.calibration
    truth = CalibrationConfig(camera_matrix=cal.camera_matrix, distortion=cal.distortion,
                              laser_plane=cal.laser_plane, head_axis=table.axis,
                              head_center_m=table.center_m, mount="turntable")
    path.write_text("[camera]\nwidth_px = 640\nheight_px = 480\nfocal_length_mm = 3.143\n"
                    "pixel_size_mm = 0.0056\n\n[laser]\nbaseline_m = 0.15\ncolor = \"green\"\n\n"
                    "[scan]\nsteps = 320\n\n" + calibration_toml(truth))
    return path


def test_acquire_calibrate_axis_on_a_simulated_turntable(owner, tmp_path, capsys):
    """`lvlgpu acquire --port sim:// --camera sim: --calibrate axis` on a turntable's config: the
    table turns, carrying the loose markers; axis.toml says mount = "turntable"; calibrate finds
    the table's axis from those views."""
    device, table, caps, _ = owner
    config = _turntable_toml(device, table, tmp_path / "scan.toml")
    assert main(["-q", "acquire", "--port", "sim://", "--camera", "sim:", "--calibrate", "axis",
                 "--config", str(config), "--settle", "0", "--views", "12", "--step-deg", "30",
                 "-o", str(tmp_path / "c")]) == 0
    assert (tmp_path / "c" / "axis" / "axis.toml").read_text() == 'step_deg = 30.0\nmount = "turntable"\n'
    grey = cv2.imread(str(tmp_path / "c" / "axis" / "00.png"), cv2.IMREAD_GRAYSCALE)
    assert sorted(detect_markers(grey, parse_markers(MARKERS))) == [3, 7, 11, 19]
    shutil.copytree(caps / "camera", tmp_path / "c" / "camera")
    out = tmp_path / "cal.toml"
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "--markers", MARKERS, "--baseline-m",
                    "0.15", "-o", out], capsys)
    assert rc == 0, err
    got = load_calibration(out)
    assert got.mount == "turntable"
    assert float(np.dot(got.head_axis, table.axis)) > math.cos(math.radians(0.2))
    assert np.linalg.norm(np.subtract(got.head_center_m, table.center_m)) < 0.001


def _true_marker_corners(device, table, mid: int, phi: float) -> np.ndarray:
    """(4, 2) pixels of marker mid's outer corners, projected from the simulator's table."""
    from lvlgpu.sim.captures import project

    _, mx, my, yaw = next(m for m in table.markers if m[0] == mid)
    h = table.marker_side_m / 2
    local = [(-h, -h), (h, -h), (h, h), (-h, h)]
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.array([[mx + lx * c - ly * s, my + lx * s + ly * c, 0.0] for lx, ly in local])
    return project(device, *table.pose(phi), pts)


def test_marker_corners_against_the_projected_truth():
    """Our border-line corners against cv2.projectPoints of the true corners: unbiased (the
    markers' mean size right to 0.2 %) and 0.2 px RMS, where OpenCV's CORNER_REFINE_SUBPIX puts
    them about 1 % inside (the depth error it would give is what the fit then inherits)."""
    from lvlgpu.sim.captures import render_table_view

    device, table = diy_device()
    spec = parse_markers(MARKERS)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    subpix = cv2.aruco.ArucoDetector(spec.aruco_dictionary(), params)
    errs, scale, scale_cv = [], [], []
    for i, phi in enumerate(np.radians([0.0, 100.0, 230.0])):
        rgb = render_table_view(device, table, phi, rng=np.random.default_rng(i))
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        ours = detect_markers(grey, spec)
        assert sorted(ours) == [3, 7, 11, 19]
        cv_corners, cv_ids, _ = subpix.detectMarkers(grey)
        theirs = {int(m): c.reshape(4, 2) for m, c in zip(cv_ids.ravel(), cv_corners)}
        for mid, corners in ours.items():
            truth = _true_marker_corners(device, table, mid, phi)
            centre = truth.mean(axis=0)
            match = truth[np.linalg.norm(corners[:, None] - truth[None], axis=2).argmin(axis=1)]
            errs.append(corners - match)
            size = np.linalg.norm(match - centre, axis=1).mean()
            scale.append(np.linalg.norm(corners - centre, axis=1).mean() / size - 1)
            scale_cv.append(np.linalg.norm(theirs[mid] - centre, axis=1).mean() / size - 1)
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 0.2
    assert abs(np.mean(scale)) < 0.002 and np.mean(scale_cv) < -0.005


def test_saturated_stripe_centres_against_the_truth():
    """stripe_on_panel on a saturated, twin-free view (white core, bloom) against the simulator's
    stripe line, on the white print where the calibration keeps it: median error below 0.1 px."""
    from lvlgpu.calibrate.captures import _print_texture, _sheet_outline
    from lvlgpu.calibrate.laser import on_white_print, panel_mask, stripe_on_panel
    from lvlgpu.sim.captures import diy_laser_poses, render_diy_laser_view, stripe_centres

    device, _ = diy_device()
    board = parse_board(BOARD)
    k, dist = device.camera_matrix, device.distortion
    errs = []
    for rot, t in diy_laser_poses(device, board, 3, margin_m=MARGIN_M, seed=4, margin_only=0):
        rgb = render_diy_laser_view(device, board, rot, t, margin_m=MARGIN_M, rng=np.random.default_rng(0))
        outline = _sheet_outline(board, MARGIN_M, rot, t, k, dist)
        px, _ = stripe_on_panel(rgb, panel_mask((640, 480), outline), color="green")
        px = px[on_white_print(px, _print_texture(board), rot, t, k, dist)]
        truth = stripe_centres(device, board, rot, t, margin_m=MARGIN_M)[px[:, 1].astype(int)]
        ok = np.isfinite(truth)
        assert ok.mean() > 0.95 and ok.sum() > 60
        errs.append(px[ok, 0] - truth[ok])
    e = np.abs(np.concatenate(errs))
    assert np.median(e) < 0.1 and np.percentile(e, 95) < 0.4
