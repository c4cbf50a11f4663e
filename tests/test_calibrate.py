"""`lvlgpu calibrate` and `lvlgpu acquire --calibrate` (issue 13): accuracy against the simulator's
truth, the report, the captures layout, and bad input.

The realistic device (configs/realistic-scanner.toml, its [calibration] table is the truth) is
captured through the whole flow once per module: `lvlgpu acquire --port sim:// --camera sim:
--calibrate camera|laser|axis`, then `lvlgpu calibrate`. The renderer itself is checked against
OpenCV's projection of the truth, the axis fit against poses made from rangefinder/device.py.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from lvlgpu.calibrate.axis import fit_axis
from lvlgpu.calibrate.board import Detection, detect_board, parse_board
from lvlgpu.calibrate.laser import fit_plane
from lvlgpu.cli.main import main
from lvlgpu.config import load_calibration, load_scanset_config, preset_path
from lvlgpu.errors import InputError
from lvlgpu.hardware.acquire import acquire_calibration
from lvlgpu.rangefinder.device import camera_to_world, world_to_camera
from lvlgpu.sim.captures import (axis_poses, camera_poses, device_from_config, project,
                                 render_view, turned_pose)

from conftest import CALIBRATION_BOARD

BOARD = CALIBRATION_BOARD
REALISTIC = preset_path("realistic-scanner")


@pytest.fixture(scope="module")
def truth():
    return load_scanset_config(REALISTIC)


def _cli(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, err


def _acquire(out, mode, *extra, config=REALISTIC):
    return main(["-q", "acquire", "--port", "sim://", "--camera", "sim:", "--calibrate", mode,
                 "--config", str(config), "--settle", "0", "-o", str(out), *map(str, extra)])


@pytest.fixture(scope="module")
def captured(realistic_captures):
    """The realistic device's captures, taken through `lvlgpu acquire --calibrate`, and calibrated
    (conftest; tests/test_calibrated_end_to_end.py shares them)."""
    return realistic_captures


def test_captures_follow_the_layout(captured):
    caps, _ = captured
    assert sorted(p.name for p in (caps / "camera").iterdir()) == [f"{i:02d}.png" for i in range(12)]
    assert sorted(p.name for p in (caps / "laser").iterdir()) == sorted(
        [f"{i:02d}.png" for i in range(6)] + [f"{i:02d}-off.png" for i in range(6)])
    assert (caps / "axis" / "axis.toml").read_text().strip() == "step_deg = 3.0"
    assert len(list((caps / "axis").glob("*.png"))) == 7
    on = cv2.imread(str(caps / "laser" / "00.png"))
    off = cv2.imread(str(caps / "laser" / "00-off.png"))
    diff = on.astype(int) - off.astype(int)
    assert diff[..., 1].max() > 60 and np.abs(diff[..., 0]).max() < 40  # a green stripe, nothing else


def test_recovers_the_realistic_device(captured, truth):
    _, out = captured
    got = load_calibration(out / "calibration.toml")
    tr = truth.calibration
    _assert_targets(got, json.loads((out / "calibration.json").read_text()), tr)
    a, a_true = np.array(got.head_axis), np.array(tr.head_axis)
    assert math.degrees(math.acos(min(1.0, float(a @ a_true)))) < 0.5


def _assert_targets(got, report, tr):
    assert abs(got.fx / tr.fx - 1) < 0.003 and abs(got.fy / tr.fy - 1) < 0.003
    assert abs(got.cx - tr.cx) < 1.5 and abs(got.cy - tr.cy) < 1.5
    assert report["camera"]["rms_px"] <= 0.3
    n, n_true = np.array(got.laser_plane[:3]), np.array(tr.laser_plane[:3])
    assert math.degrees(math.acos(min(1.0, float(n @ n_true)))) < 0.1
    assert abs(got.laser_plane[3] - tr.laser_plane[3]) < 0.0005
    assert np.linalg.norm(np.subtract(got.head_center_m, tr.head_center_m)) < 0.003


def test_known_intrinsics_are_used_as_given(captured, truth):
    """calibrate_folder(camera=(K, dist)): the simulator's true intrinsics kept as they are, the
    laser plane and axis found with them to the same targets, and the reprojection error they leave
    on camera/ reported; a principal point 20 px off leaves a larger one (how other programs'
    intrinsics are judged: docs/calibration.md, FabScan)."""
    from lvlgpu.calibrate.captures import calibrate_folder

    caps, out = captured
    tr = truth.calibration
    k, d = np.array(tr.camera_matrix), np.array(tr.distortion)
    res = calibrate_folder(caps, parse_board(BOARD), camera=(k, d))
    cam = res.report["camera"]
    assert cam["source"] == "given" and cam["views_used"] == 12
    assert np.array_equal(np.array(res.calibration.camera_matrix), k)
    assert np.array_equal(np.array(res.calibration.distortion), d)
    _assert_targets(res.calibration, res.report, tr)
    fitted = json.loads((out / "calibration.json").read_text())["camera"]
    assert fitted["source"] == "fitted" and fitted["rms_px"] <= cam["rms_px"] <= 0.3
    off = k.copy()
    off[0, 2] += 20.0
    worse = calibrate_folder(caps, parse_board(BOARD), camera=(off, d)).report["camera"]["rms_px"]
    assert worse > 1.5 * cam["rms_px"], (worse, cam["rms_px"])


@pytest.mark.slow
def test_recovers_the_realistic_device_other_seed(truth, tmp_path):
    """The same targets with other poses and noise (sim:seed=3): the figures are not one seed's."""
    for mode in ("camera", "laser", "axis"):
        assert main(["-q", "acquire", "--port", "sim://", "--camera", "sim:seed=3", "--calibrate", mode,
                     "--config", str(REALISTIC), "--settle", "0", "-o", str(tmp_path / "caps")]) == 0
    out = tmp_path / "calibration.toml"
    assert main(["-q", "calibrate", str(tmp_path / "caps"), "--board", BOARD, "-o", str(out)]) == 0
    _assert_targets(load_calibration(out), json.loads(out.with_suffix(".json").read_text()),
                    truth.calibration)


def test_report_holds_the_fields(captured):
    _, out = captured
    r = json.loads((out / "calibration.json").read_text())
    cam = r["camera"]
    assert cam["views_used"] == len(cam["per_view"]) == 12 and cam["corners"] == 12 * 54
    assert cam["views_skipped"] == 0
    # a true RMS: the per-view RMS values (54 corners each) pool to the overall one
    pooled = math.sqrt(sum(v["rms_px"] ** 2 for v in cam["per_view"]) / len(cam["per_view"]))
    assert math.isclose(pooled, cam["rms_px"], rel_tol=1e-9)
    las = r["laser"]
    assert las["source"] == "captures" and las["points"] > 100 and 0 < las["residual_rms_mm"] < 0.5
    assert las["poses_used"] == len(las["per_pose"]) >= 5
    ax = r["axis"]
    assert ax["source"] == "captures" and ax["views_used"] == 7 and ax["residual_rms_px"] < 0.3
    assert all(0 < s < 3.0 for s in (ax["center_std_mm"][0], ax["center_std_mm"][2]))
    assert isinstance(r["skipped"], list)
    assert r["calibration"] == load_calibration(out / "calibration.toml").to_dict()
    png = cv2.imread(str(out / "calibration.png"))
    assert png is not None and png.shape[0] > 100


def test_renderer_matches_opencv_projection(truth):
    """Corners found in a rendered view sit where cv2.projectPoints puts the true corners."""
    device = device_from_config(truth)
    board = parse_board(BOARD)
    errs = []
    for rot, t in camera_poses(device, board, 12, seed=3)[::3]:
        det = detect_board(cv2.cvtColor(render_view(device, board, rot, t), cv2.COLOR_RGB2GRAY), board)
        assert det is not None
        errs.append(det.image_points - project(device, rot, t, board.object_points()))
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 0.1 and np.abs(e.mean(axis=0)).max() < 0.03


def test_axis_poses_follow_the_head_model(truth):
    """A board fixed in the world (device.py's camera_to_world) seen at two head angles."""
    device = device_from_config(truth)
    rot, t = axis_poses(device, parse_board(BOARD), 5, step_deg=3.0)[0]
    pts = np.random.default_rng(0).uniform(-0.2, 0.2, (20, 3))
    world = camera_to_world(pts @ rot.T + t, phi_rad=0.0, calibration=truth.calibration, position_m=(1, 2, 3))
    phi = math.radians(7.0)
    r2, t2 = turned_pose(device, (rot, t), 0.0, phi)
    back = world_to_camera(world, phi_rad=phi, calibration=truth.calibration, position_m=(1, 2, 3))
    np.testing.assert_allclose(pts @ r2.T + t2, back, atol=1e-12)


def test_axis_fit_from_exact_poses(truth):
    """fit_axis recovers the axis from projected corners (0.05 px noise), no images involved."""
    device = device_from_config(truth)
    board = parse_board(BOARD)
    k, dist = device.camera_matrix, device.distortion
    rng = np.random.default_rng(1)
    dets, poses = [], []
    for rot, t in axis_poses(device, board, 7, step_deg=3.0):
        img = project(device, rot, t, board.object_points()) + rng.normal(0, 0.05, (54, 2))
        det = Detection(img, board.object_points())
        _, rv, tv = cv2.solvePnP(det.object_points, det.image_points, k, dist)
        dets.append(det)
        poses.append((cv2.Rodrigues(rv)[0], tv.reshape(3)))
    fit = fit_axis(dets, [3.0 * i for i in range(7)], poses, k, dist)
    tr = truth.calibration
    assert np.linalg.norm(fit.center_m - np.array(tr.head_center_m)) < 0.002
    assert float(fit.axis @ np.array(tr.head_axis)) > math.cos(math.radians(0.3))
    assert fit.rms_px < 0.08 and (fit.center_std_m[[0, 2]] < 0.003).all()


def test_plane_fit_rejects_outliers_and_refuses_a_line():
    rng = np.random.default_rng(2)
    n = np.array([0.99, 0.1, 0.05])
    n /= np.linalg.norm(n)
    uv = rng.uniform(-0.5, 0.5, (400, 2))
    e1 = np.cross(n, [0, 0, 1.0])
    e1 /= np.linalg.norm(e1)
    pts = 0.2 * n + uv[:, :1] * e1 + uv[:, 1:] * np.cross(n, e1) + rng.normal(0, 1e-4, (400, 1)) * n
    pts[:40] += rng.uniform(-0.05, 0.05, (40, 3))
    fit = fit_plane(pts)
    assert math.degrees(math.acos(abs(fit.plane[:3] @ n))) < 0.05 and abs(fit.plane[3] - 0.2) < 1e-4
    assert fit.outliers >= 35 and fit.plane[3] > 0
    line = 0.2 * n + np.linspace(-0.3, 0.3, 100)[:, None] * e1
    with pytest.raises(InputError, match="all alike"):
        fit_plane(line)


def _copy_views(src: Path, dst: Path, names):
    dst.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copy(src / name, dst / Path(name).name)


def test_hand_measured_offset_and_ideal_axis(captured, tmp_path, capsys):
    caps, _ = captured
    shutil.copytree(caps / "camera", tmp_path / "c" / "camera")
    shutil.copytree(caps / "laser", tmp_path / "c" / "laser")
    cv2.imwrite(str(tmp_path / "c" / "camera" / "99-blank.png"), np.full((486, 648, 3), 90, np.uint8))
    out = tmp_path / "hand.toml"
    rc, _ = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "-o", out, "--axis-offset-m",
                  "0,0,-0.035"], capsys)
    assert rc == 0
    r = json.loads(out.with_suffix(".json").read_text())
    assert "measured by hand" in r["axis"]["source"]
    assert r["camera"]["views_skipped"] == 1 and r["camera"]["views_used"] == 12
    assert {"view": "camera/99-blank.png", "reason": "board not found"} in r["skipped"]
    assert load_calibration(out).head_center_m == (0.0, 0.0, -0.035)
    rc, _ = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "-o", tmp_path / "ideal.toml"], capsys)
    assert rc == 0
    assert json.loads((tmp_path / "ideal.json").read_text())["axis"]["source"].startswith("ideal")


@pytest.mark.parametrize("spec, kind", [
    ("chessboard:9x6:0.025", "chessboard"), ("charuco:7x5:0.04:0.03:DICT_4X4_50", "charuco"),
    ("charuco:6x6:0.04:0.03:5x5_100:legacy", "charuco")])
def test_board_specs_parse(spec, kind):
    b = parse_board(spec)
    assert b.kind == kind and len(b.object_points()) == b.corner_count


def test_charuco_camera_calibration_and_legacy_pattern(truth, tmp_path, capsys):
    """A ChArUco board (CharucoDetector) calibrates the camera; a legacy-printed board with an
    even number of rows is found only when the spec says legacy."""
    device = device_from_config(truth)
    spec = "charuco:7x5:0.04:0.028:DICT_4X4_50"
    board = parse_board(spec)
    from lvlgpu.io.images import write_image

    for i, (rot, t) in enumerate(camera_poses(device, board, 8, seed=5)):
        write_image(tmp_path / "c" / "camera" / f"{i:02d}.png", render_view(device, board, rot, t))
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", spec, "--baseline-m", "0.2", "-o",
                    tmp_path / "ch.toml"], capsys)
    assert rc == 0, err
    got, tr = load_calibration(tmp_path / "ch.toml"), truth.calibration
    # 8 views of 24 corners: looser than the chessboard's must-show figures, a check of the path
    assert abs(got.fx / tr.fx - 1) < 0.005 and abs(got.cx - tr.cx) < 3 and abs(got.cy - tr.cy) < 3
    assert json.loads((tmp_path / "ch.json").read_text())["camera"]["rms_px"] < 0.3
    legacy = parse_board("charuco:7x6:0.04:0.028:DICT_4X4_50:legacy")
    rot, t = camera_poses(device, legacy, 1, seed=6)[0]
    gray = cv2.cvtColor(render_view(device, legacy, rot, t), cv2.COLOR_RGB2GRAY)
    assert detect_board(gray, legacy) is not None
    assert detect_board(gray, parse_board("charuco:7x6:0.04:0.028:DICT_4X4_50")) is None


class _FakeHead:
    def __init__(self):
        self.laser_is_on, self.events = False, []

    def laser(self, on):
        self.laser_is_on = bool(on)
        self.events.append(("laser", bool(on)))

    def move_to(self, angle, *, feed):
        self.events.append(("move", angle))


class _FakeCamera:
    def __init__(self, head):
        self.head, self.shots = head, []

    def capture(self, k, angle):
        self.shots.append((k, angle, self.head.laser_is_on))
        return np.zeros((8, 8, 3), np.uint8)


def test_acquire_calibration_sequences(tmp_path):
    head = _FakeHead()
    cam = _FakeCamera(head)
    waited = []
    acquire_calibration(head, cam, tmp_path / "laser", "laser", views=2, feed=100, wait=waited.append)
    assert cam.shots == [(0, 0.0, False), (0, 0.0, True), (1, 0.0, False), (1, 0.0, True)]
    assert waited == [0, 1] and not head.laser_is_on
    head = _FakeHead()
    cam = _FakeCamera(head)
    acquire_calibration(head, cam, tmp_path / "axis", "axis", views=3, feed=100, step_deg=4.0)
    assert [e for e in head.events if e[0] == "move"] == [("move", 0.0), ("move", 4.0), ("move", 8.0)]
    assert all(not s[2] for s in cam.shots) and (tmp_path / "axis" / "axis.toml").is_file()


# ----------------------------------------------------------------------------------------------
# Bad input: exit 2, one line naming the file, view, key or flag, nothing written


def _refused(rc, err, *names):
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("lvlgpu ")]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    for name in names:
        assert name in lines[0], (name, lines[0])


def _listing(root: Path):
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*"))


def test_too_few_camera_views(captured, tmp_path, capsys):
    caps, _ = captured
    _copy_views(caps / "camera", tmp_path / "c" / "camera", [f"{i:02d}.png" for i in range(4)])
    cv2.imwrite(str(tmp_path / "c" / "camera" / "blank.png"), np.full((486, 648, 3), 90, np.uint8))
    before = _listing(tmp_path)
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "--baseline-m", "0.2", "-o",
                    tmp_path / "out" / "cal.toml"], capsys)
    _refused(rc, err, str(tmp_path / "c" / "camera"), "only 4 usable")
    assert "camera/blank.png: skipped (board not found)" in err
    assert _listing(tmp_path) == before


def test_laser_poses_all_alike(captured, tmp_path, capsys):
    caps, _ = captured
    shutil.copytree(caps / "camera", tmp_path / "c" / "camera")
    for i in range(3):
        for suffix in ("", "-off"):
            (tmp_path / "c" / "laser").mkdir(parents=True, exist_ok=True)
            shutil.copy(caps / "laser" / f"00{suffix}.png", tmp_path / "c" / "laser" / f"{i:02d}{suffix}.png")
    before = _listing(tmp_path)
    rc, err = _cli(["calibrate", tmp_path / "c", "--board", BOARD, "-o", tmp_path / "out.toml"], capsys)
    _refused(rc, err, str(tmp_path / "c" / "laser"), "all alike")
    assert _listing(tmp_path) == before


@pytest.mark.parametrize("spec", ["chessboard:9x:0.025", "chessboard:9x6", "chessboard:9x6:-1",
                                  "charuco:7x5:0.04:0.05:DICT_4X4_50", "charuco:7x5:0.04:0.03:DICT_9X9",
                                  "circles:4x11:0.02"])
def test_board_spec_that_does_not_parse(captured, tmp_path, capsys, spec):
    caps, _ = captured
    rc, err = _cli(["calibrate", caps, "--board", spec, "-o", tmp_path / "out.toml"], capsys)
    _refused(rc, err, "--board")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("extra, flag", [
    (["--axis-offset-m", "0,0"], "--axis-offset-m"), (["--axis-offset-m", "0,0,nan"], "--axis-offset-m"),
    (["--baseline-m", "-0.2"], "--baseline-m"), (["-o", "{tmp}/calibration.txt"], "-o")])
def test_bad_flags(captured, tmp_path, capsys, extra, flag):
    caps, _ = captured
    argv = ["calibrate", caps, "--board", BOARD, "-o", tmp_path / "out.toml"]
    argv += [a.format(tmp=tmp_path) for a in extra]
    rc, err = _cli(argv, capsys)
    _refused(rc, err, flag)
    assert not list(tmp_path.iterdir())


BAD_TABLES = [
    ("laser_plane = [0.9, 0.0, 0.0, 0.2]", "calibration.laser_plane", "unit vector"),
    ("camera_matrix = [[922.7, 0.0], [0.0, 920.0], [0.0, 0.0]]", "calibration.camera_matrix", "3x3"),
    ("distortion = [-0.22, 0.08, 0.0015, -0.001, 0.0, 0.0]", "calibration.distortion", "4, 5, 8, 12"),
]


@pytest.mark.parametrize("line, key, what", BAD_TABLES, ids=["non-unit-normal", "3x2-matrix", "6-distortion"])
def test_bad_calibration_tables(tmp_path, capsys, line, key, what):
    name = line.split(" =")[0]
    text = "\n".join(line if ln.startswith(name + " =") else ln for ln in REALISTIC.read_text().splitlines())
    bad = tmp_path / "bad.toml"
    bad.write_text(text + "\n")
    with pytest.raises(InputError, match=f"{bad}: {key}: .*{what}"):
        load_calibration(bad)
    # the simulated head of `lvlgpu acquire --calibrate` is that table: refused before capturing
    rc = _acquire(tmp_path / "caps", "camera", config=bad)
    _refused(rc, capsys.readouterr().err, str(bad), key)
    assert not (tmp_path / "caps").exists()


def test_acquire_refuses_a_used_folder(tmp_path, capsys):
    (tmp_path / "caps" / "camera").mkdir(parents=True)
    (tmp_path / "caps" / "camera" / "old.png").write_bytes(b"x")
    rc = _acquire(tmp_path / "caps", "camera")
    _refused(rc, capsys.readouterr().err, str(tmp_path / "caps" / "camera"), "-o")
    assert _listing(tmp_path) == ["caps", "caps/camera", "caps/camera/old.png"]
