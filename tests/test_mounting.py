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
from lvlgpu.io.images import encode_image, orient, read_image_rgb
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
