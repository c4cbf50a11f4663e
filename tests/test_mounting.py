"""Camera mounting ([camera] rotate / flip), turning direction ([scan] turn), several lasers
([calibration] laser_planes, [laser] index): CONVENTIONS.md, "Camera mounting, turning direction,
several lasers"."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from lvlgpu.cli.main import main
from lvlgpu.config import CalibrationConfig, scanset_config_from_dict
from lvlgpu.errors import InputError
from lvlgpu.io.images import encode_image, orient
from lvlgpu.io.scanset import ScanSet, write_scanset


def _config(*, rotate=0, flip="none", turn="ccw", w=32, h=24, steps=4, index=0):
    return scanset_config_from_dict({
        "camera": {"width_px": w, "height_px": h, "focal_length_mm": 4.0, "pixel_size_mm": 0.01,
                   "rotate": rotate, "flip": flip},
        "laser": {"baseline_m": 0.1, "color": "red", "index": index},
        "scan": {"steps": steps, "turn": turn},
    })


def _frames(cfg, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (cfg.camera.height_px, cfg.camera.width_px, 3), dtype=np.uint8)
            for _ in range(cfg.scan.steps)]


@pytest.mark.parametrize("rotate,code", [(90, cv2.ROTATE_90_CLOCKWISE), (180, cv2.ROTATE_180),
                                         (270, cv2.ROTATE_90_COUNTERCLOCKWISE)])
@pytest.mark.parametrize("flip,flip_code", [("none", None), ("horizontal", 1), ("vertical", 0)])
def test_frames_are_turned_as_opencv_turns_them(tmp_path, rotate, code, flip, flip_code):
    cfg = _config(rotate=rotate, flip=flip)
    frames = _frames(cfg)
    scan = write_scanset(tmp_path / "s", cfg, frames)  # stored as the camera gave them
    want = cv2.rotate(frames[2], code)
    if flip_code is not None:
        want = cv2.flip(want, flip_code)
    got = scan.read_frame(2)
    assert np.array_equal(got, want)
    assert scan.shape == got.shape[:2] == ((32, 24) if rotate in (90, 270) else (24, 32))
    # the default principal point is the turned image's centre
    assert (cfg.camera.cx, cfg.camera.cy) == ((got.shape[1] - 1) / 2, (got.shape[0] - 1) / 2)


def test_fabscans_decoding_is_rotate_90():
    """FabScan Pi reads a frame as cv2.flip(cv2.transpose(img), 1): rotate = 90 (its README)."""
    img = np.random.default_rng(1).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    assert np.array_equal(orient(img, rotate=90), cv2.flip(cv2.transpose(img), 1))


def test_orientation_is_applied_after_the_size_check(tmp_path):
    cfg = _config(rotate=90)
    scan = write_scanset(tmp_path / "s", cfg, _frames(cfg))
    # a frame stored already turned is the wrong size as stored: refused, naming it
    (tmp_path / "s/frames/000001.png").write_bytes(encode_image(np.zeros((32, 24, 3), np.uint8)))
    with pytest.raises(InputError, match=r"000001\.png.*24x32 px, scan.toml says 32x24"):
        scan.read_frame(1)


@pytest.mark.parametrize("value", [45, 91, -90, 360, 90.0, "90", True])
def test_rotate_must_be_a_right_angle(value):
    with pytest.raises(InputError, match="must be 0, 90, 180 or 270") as exc:
        _config(rotate=value)
    assert exc.value.key == "camera.rotate"


def test_bad_flip_and_turn_name_their_key():
    with pytest.raises(InputError) as exc:
        _config(flip="mirror")
    assert exc.value.key == "camera.flip"
    with pytest.raises(InputError) as exc:
        _config(turn="clockwise")
    assert exc.value.key == "scan.turn"


def test_cw_turn_counts_angles_down():
    cw, ccw = _config(turn="cw", steps=8).scan, _config(steps=8).scan
    assert cw.angles_deg() == pytest.approx([-a for a in ccw.angles_deg()])
    assert cw.angles_deg()[3] == pytest.approx(-135.0)


def test_scan_toml_round_trips_and_stays_as_it_was(tmp_path):
    cfg = _config(rotate=270, flip="vertical", turn="cw", index=1)
    scan = write_scanset(tmp_path / "s", cfg, _frames(cfg))
    assert ScanSet(tmp_path / "s").config == cfg
    plain = _config()
    text = write_scanset(tmp_path / "p", plain, _frames(plain)).root.joinpath("scan.toml").read_text()
    for key in ("rotate", "flip", "turn", "index"):  # defaults are not written
        assert key not in text
    assert 'turn = "cw"' in (scan.root / "scan.toml").read_text()


def test_cli_refuses_a_rotate_that_is_not_a_right_angle(tmp_path, capsys):
    cfg = _config()
    write_scanset(tmp_path / "s", cfg, _frames(cfg))
    toml = tmp_path / "s/scan.toml"
    toml.write_text(toml.read_text().replace("[camera]\n", "[camera]\nrotate = 45\n"))
    rc = main(["cloud", str(tmp_path / "s"), "-o", str(tmp_path / "out.ply")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert "scan.toml" in err[0] and "camera.rotate" in err[0] and "0, 90, 180 or 270" in err[0]
    assert not (tmp_path / "out.ply").exists()


PLANE_A = (0.806, -0.025, 0.591, 0.0757)
PLANE_B = (-0.846, -0.022, 0.533, 0.0756)


def _cal(**kw):
    return CalibrationConfig(camera_matrix=((1000.0, 0, 300.0), (0, 1000.0, 200.0), (0, 0, 1.0)), **kw)


def test_laser_planes_first_is_laser_plane():
    cal = _cal(laser_planes=[PLANE_A, PLANE_B])
    na = math.sqrt(sum(v * v for v in PLANE_A[:3]))
    assert cal.laser_plane == pytest.approx((*(v / na for v in PLANE_A[:3]), PLANE_A[3]))
    second = cal.for_laser(1)
    nb = math.sqrt(sum(v * v for v in PLANE_B[:3]))
    assert second.laser_plane == pytest.approx((*(v / nb for v in PLANE_B[:3]), PLANE_B[3]))
    assert cal.for_laser(0) is cal
    assert cal.to_dict()["laser_planes"][1] == pytest.approx(list(second.laser_plane))
    assert "laser_planes" not in _cal(laser_plane=PLANE_A).to_dict()  # one laser: as before
    with pytest.raises(InputError, match="2 laser plane") as exc:
        cal.for_laser(2)
    assert exc.value.key == "laser.index"
    with pytest.raises(InputError, match="first of laser_planes") as exc:
        _cal(laser_plane=PLANE_B, laser_planes=[PLANE_A, PLANE_B])
    with pytest.raises(InputError) as exc:
        _cal(laser_planes=[PLANE_A, (0.0, 0.0, 1.0, -0.1)])
    assert exc.value.key == "calibration.laser_planes"


# -- against the simulated turntable: the same frames, mounted or turning otherwise --------------

@pytest.fixture(scope="module")
def small_table(tmp_path_factory):
    from lvlgpu.sim.turntable import simulate_turntable, turntable_config

    return simulate_turntable(tmp_path_factory.mktemp("mt") / "small",
                              config=turntable_config(steps=40, width=160, height=120), seed=3)


def _variant(sim, dst, *, order, store, **edits):
    """A copy of the simulated scan set whose frame j is the original frame order(j), stored as
    store(image) would store it, with scan.toml's keys edited (section.key = value)."""
    from dataclasses import replace

    from lvlgpu.config import load_scanset_config

    src = sim.scanset()
    cfg = load_scanset_config(src.root / "scan.toml")
    sections = {"camera": cfg.camera, "scan": cfg.scan}
    for key, value in edits.items():
        section, name = key.split("__")
        sections[section] = replace(sections[section], **{name: value})
    new = replace(cfg, camera=sections["camera"], scan=sections["scan"])
    frames = [store(cv2.cvtColor(cv2.imread(str(src.frame_path(order(j)))), cv2.COLOR_BGR2RGB))
              for j in range(len(src))]
    return write_scanset(dst, new, frames)


def _cloud(scan):
    from lvlgpu.config import CloudSettings
    from lvlgpu.engine.cloud import scan_to_cloud

    return scan_to_cloud(scan, CloudSettings())


def test_a_camera_on_its_side_gives_the_same_cloud(small_table, tmp_path):
    """The frames stored as a camera on its side gives them (turned back by 270, flipped), read
    with rotate = 90 and flip: the very images, so the very cloud, with the calibration of the
    turned image."""
    base = _cloud(small_table.scanset())
    side = _variant(small_table, tmp_path / "side", order=lambda j: j,
                    store=lambda im: cv2.rotate(cv2.flip(im, 1), cv2.ROTATE_90_COUNTERCLOCKWISE),
                    camera__width_px=120, camera__height_px=160, camera__rotate=90,
                    camera__flip="horizontal")
    assert side.shape == (120, 160)
    got = _cloud(side)
    assert np.array_equal(got.points, base.points) and np.array_equal(got.colors, base.colors)


def test_a_table_turning_clockwise(small_table, tmp_path):
    """The same positions visited the other way round: frame j is the original frame -j, and
    turn = "cw" counts phi down, so every frame lands where it did."""
    k = len(small_table.scanset())
    base = _cloud(small_table.scanset())
    cw = _variant(small_table, tmp_path / "cw", order=lambda j: (-j) % k, store=lambda im: im,
                  scan__turn="cw")
    got = _cloud(cw)
    assert len(got.points) == len(base.points)
    orig = (-got.extra["frame"]) % k  # each point's original frame
    a = np.lexsort((base.extra["row"], base.extra["frame"]))
    b = np.lexsort((got.extra["row"], orig))
    np.testing.assert_allclose(got.points[b], base.points[a], atol=2e-6)
    # and the colours still come from the object: the same points coloured alike
    diff = np.abs(got.colors[b].astype(int) - base.colors[a].astype(int)).sum(axis=1)
    assert np.median(diff) <= 6


def test_dark_frames_take_the_stripes_own_colour(small_table):
    """No texture pass (frames dark but for the stripe): the points are coloured by the stripe
    itself, marked "laser"; frames with a scene are not taken for such."""
    from lvlgpu.config import CloudSettings
    from lvlgpu.engine.cloud import calibration_in_force
    from lvlgpu.backend import get_backend
    from lvlgpu.rangefinder.chunk import ChunkWork, laser_colours

    scan = small_table.scanset()
    cal, _ = calibration_in_force(scan, CloudSettings())
    work = ChunkWork(scan.config, cal, CloudSettings(), get_backend("numpy", "cpu"), shape=scan.shape,
                     angles_rad=scan.angles_rad(), chunk=8, first=0, fixed_shapes=False)
    lit = np.stack([scan.read_frame(k) for k in range(4)])
    assert not work.check_texture(lit)
    dark = np.zeros_like(lit)
    dark[:, :, 70:74, 0] = 240   # a red stripe, the rest black
    assert work.check_texture(dark)
    u = np.full((4, dark.shape[1]), np.nan, np.float32)
    u[:, 10:20] = 71.6
    fi, ri = np.nonzero(np.isfinite(u))
    assert (laser_colours(dark, u, fi, ri) == [240, 0, 0]).all()


def test_captures_toml_is_checked(tmp_path, capsys):
    (tmp_path / "cap" / "camera").mkdir(parents=True)
    (tmp_path / "cap" / "camera" / "0.png").write_bytes(encode_image(np.zeros((16, 16, 3), np.uint8)))
    (tmp_path / "cap" / "captures.toml").write_text("[camera]\nrotate = 45\n")
    rc = main(["calibrate", str(tmp_path / "cap"), "--board", "chessboard:4x3:0.02", "-o",
               str(tmp_path / "c.toml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "captures.toml" in err[0] and "camera.rotate" in err[0]
    (tmp_path / "cap" / "captures.toml").write_text("[camera]\nturn = 90\n")
    rc = main(["calibrate", str(tmp_path / "cap"), "--board", "chessboard:4x3:0.02", "-o",
               str(tmp_path / "c.toml")])
    assert rc == 2 and "camera.turn" in capsys.readouterr().err
    assert not (tmp_path / "c.toml").exists()


def test_axis_toml_turn_and_laser_folders(tmp_path):
    from lvlgpu.calibrate.captures import _axis_settings, laser_folders

    (tmp_path / "axis").mkdir()
    (tmp_path / "axis" / "axis.toml").write_text('step_deg = 3.6\nmount = "turntable"\nturn = "cw"\n')
    assert _axis_settings(tmp_path / "axis") == (-3.6, "turntable")
    (tmp_path / "axis" / "axis.toml").write_text('step_deg = 3.6\nturn = "left"\n')
    with pytest.raises(InputError) as exc:
        _axis_settings(tmp_path / "axis")
    assert exc.value.key == "turn"
    for name in ("laser", "laser2", "laser3", "laser10"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "0.png").write_bytes(b"")
    (tmp_path / "laser4").mkdir()   # empty: not a laser's views
    assert laser_folders(tmp_path) == ["laser", "laser2", "laser3", "laser10"]


def test_table_flatness_leaves_the_foot_and_the_rim_out():
    """A flat table (0.1 mm noise) with an object's flared foot and a rounded rim falling into its
    layer: the free table top is the table's noise, the whole layer is not."""
    from lvlgpu.calibrate.turntable import table_flatness

    rng = np.random.default_rng(0)
    r = np.sqrt(rng.uniform(0.0, 0.06 ** 2, 40000))
    t = rng.uniform(0, 2 * np.pi, len(r))
    z = rng.normal(0.0, 0.0001, len(r))
    z += np.where(r < 0.022, 0.0012 * (0.022 - r) / 0.004, 0.0)   # the foot rising into the layer
    z -= np.where(r > 0.058, 0.0012 * (r - 0.058) / 0.002, 0.0)   # the rim falling off
    table = np.column_stack([r * np.cos(t), r * np.sin(t), z])[r >= 0.018]
    bust = np.column_stack([0.018 * np.cos(t[:5000]), 0.018 * np.sin(t[:5000]),
                            rng.uniform(0.004, 0.05, 5000)])
    cloud = np.concatenate([table, bust])
    assert table_flatness(cloud) == pytest.approx(0.0001, rel=0.1)
    assert table_flatness(cloud, free=False) > 0.00025


def test_a_head_turning_clockwise(tmp_path):
    """A head's frames visited the other way round, turn = "cw": every point where it was, and
    the colours (the standard shift with the turn's sign: the search looks for +Delta only) still
    those of the same points."""
    from dataclasses import replace

    from lvlgpu.sim import simulate_scanset

    sim = simulate_scanset(tmp_path / "head", steps=36, width=192, height=144, seed=2)
    src = ScanSet(tmp_path / "head")
    k = len(src)
    cfg = replace(src.config, scan=replace(src.config.scan, turn="cw"))
    cw = write_scanset(tmp_path / "cw", cfg, [src.read_frame((-j) % k) for j in range(k)])
    base, got = _cloud(src), _cloud(cw)
    assert len(got.points) == len(base.points) > 1000
    a = np.lexsort((base.extra["row"], base.extra["frame"]))
    b = np.lexsort((got.extra["row"], (-got.extra["frame"]) % k))
    np.testing.assert_allclose(got.points[b], base.points[a], atol=2e-5)
    diff = np.abs(got.colors[b].astype(int) - base.colors[a].astype(int)).sum(axis=1)
    assert np.median(diff) <= 12


def test_laser_index_picks_the_plane_in_force(tmp_path):
    from lvlgpu.config import CloudSettings
    from lvlgpu.engine.cloud import calibration_in_force

    cfg = _config(index=1)
    scan = write_scanset(tmp_path / "s", cfg, _frames(cfg))
    with pytest.raises(InputError) as exc:   # the ideal head has one sheet
        calibration_in_force(scan, CloudSettings())
    assert exc.value.key == "laser.index"
    cal = CalibrationConfig(camera_matrix=((400.0, 0, 15.5), (0, 400.0, 11.5), (0, 0, 1.0)),
                            laser_planes=[PLANE_A, PLANE_B])
    got, _ = calibration_in_force(scan, CloudSettings(calibration=cal, calibration_source="x.toml"))
    assert got.laser_plane == pytest.approx(cal.for_laser(1).laser_plane)


def _object_scans(rng, a, c_true, turn_rad):
    """Two lasers' scans of one object on a table (camera frame, synthetic): each point seen at the
    table angle where it faces its laser (one 60 deg to one side of the camera, one to the other),
    the second scan started turn_rad later."""
    from lvlgpu.calibrate.turntable import ScanPoints, from_table

    n = 6000
    u, v = rng.uniform(0, 2 * np.pi, n), rng.uniform(-1, 1, n)
    s = np.sqrt(1 - v * v)
    body = np.column_stack([0.020 * s * np.cos(u) + 0.003, 0.028 * s * np.sin(u) - 0.002,
                            0.035 * v + 0.040])           # an ellipsoid standing on the table
    body = body[body[:, 2] > 0.006]
    r, t = np.sqrt(rng.uniform(0.025 ** 2, 0.055 ** 2, 3000)), rng.uniform(0, 2 * np.pi, 3000)
    table = np.column_stack([r * np.cos(t), r * np.sin(t), np.zeros(len(r))])
    scans = []
    for j, side in enumerate((np.radians(60.0), np.radians(-60.0))):
        p = np.concatenate([body, table]) + rng.normal(0, 0.0001, (len(body) + len(table), 3))
        az = np.arctan2(p[:, 1], p[:, 0])
        phi = np.round((az - side) / np.radians(3.6)) * np.radians(3.6)   # the frame that saw it
        phi = phi + (turn_rad if j else 0.0)
        # in the table frame of scan j the object stands turned by -turn: p_j = R(-turn) p
        psi = -turn_rad if j else 0.0
        pj = np.column_stack([np.cos(psi) * p[:, 0] - np.sin(psi) * p[:, 1],
                              np.sin(psi) * p[:, 0] + np.cos(psi) * p[:, 1], p[:, 2]])
        scans.append(ScanPoints(from_table(pj, phi, a, c_true), phi))
    return scans


def test_merge_finds_the_axis_and_the_turn():
    """Synthetic scans by two lasers of one object, the calibration's axis 4 mm off across it and
    2 mm along it: the merge moves it back, turns the second scan onto the first, and the clouds
    agree; without refining they do not."""
    from lvlgpu.calibrate.turntable import merge_scans

    rng = np.random.default_rng(5)
    a = np.array([0.0, -0.9995, -0.0316])
    a /= np.linalg.norm(a)
    c_true = np.array([-0.005, 0.041, 0.135])
    scans = _object_scans(rng, a, c_true, np.radians(40.0))
    e = np.cross(a, [1.0, 0.0, 0.0])
    e /= np.linalg.norm(e)
    c_wrong = c_true + 0.004 * e + 0.002 * a
    plain = merge_scans(scans, a, c_wrong, refine=False)
    fit = merge_scans(scans, a, c_wrong, refine=True)
    assert plain.refinement.agree_after < 0.5
    assert fit.refinement.agree_after > 0.98
    assert np.linalg.norm(fit.refinement.center_m - c_true) < 0.0003
    assert fit.refinement.center_shift_m == pytest.approx(0.004, abs=0.0003)
    assert fit.refinement.height_shift_m == pytest.approx(-0.002, abs=0.0002)
    assert fit.refinement.turns_deg[1] == pytest.approx(40.0, abs=0.1)
    assert fit.refinement.table_rms_m[0] < 0.00015


def test_merging_asks_for_turntable_scans(tmp_path, capsys):
    cfg = _config()
    for name in ("a", "b"):
        write_scanset(tmp_path / name, cfg, _frames(cfg))
    rc = main(["cloud", str(tmp_path / "a"), str(tmp_path / "b"), "-o", str(tmp_path / "m.ply")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "scan.mount" in err[0] and "turntable" in err[0]
    rc = main(["cloud", str(tmp_path / "a"), "--refine-axis", "-o", str(tmp_path / "m.ply")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "two or more scan sets" in err[0]
    assert not (tmp_path / "m.ply").exists()
