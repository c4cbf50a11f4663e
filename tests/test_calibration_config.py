"""The [calibration] table (CONVENTIONS.md, "Calibrated devices") and the head pose it defines."""

import math

import numpy as np
import pytest

from lvlgpu.config import (CalibrationConfig, load_calibration, load_scanset_config, preset_path,
                           scanset_config_from_dict)
from lvlgpu.errors import InputError
from lvlgpu.rangefinder.device import camera_to_world, head_rotation, world_to_camera

K = [[900.0, 0.0, 320.0], [0.0, 901.0, 240.0], [0.0, 0.0, 1.0]]


def _table(**over):
    t = {"camera_matrix": K, "distortion": [-0.1, 0.02, 0.0, 0.0, 0.0],
         "laser_plane": [1.0, 0.0, 0.0, 0.2], "head_axis": [0.0, -1.0, 0.0],
         "head_center_m": [0.0, 0.0, -0.035]}
    t.update(over)
    return t


def _scan(**over):
    return {"camera": {"width_px": 640, "height_px": 480, "focal_length_mm": 8.0, "pixel_size_mm": 0.0088},
            "laser": {"baseline_m": 0.2}, "scan": {"steps": 90}, "calibration": _table(**over)}


def test_table_loads_and_normalises():
    c = scanset_config_from_dict(_scan(laser_plane=[0.9998, 0.0070, 0.0209, 0.2001])).calibration
    assert math.isclose(float(np.linalg.norm(c.laser_plane[:3])), 1.0, abs_tol=1e-12)
    assert (c.fx, c.fy, c.cx, c.cy) == (900.0, 901.0, 320.0, 240.0)


@pytest.mark.parametrize("key, value, match", [
    ("laser_plane", [0.9, 0.0, 0.0, 0.2], "calibration.laser_plane: must be a unit vector"),
    ("laser_plane", [1.0, 0.0, 0.0, -0.2], "calibration.laser_plane: d must be > 0"),
    ("camera_matrix", [[900.0, 0.0], [0.0, 900.0], [0.0, 0.0]], "calibration.camera_matrix: must be a 3x3"),
    ("camera_matrix", [[900.0, 0.0, 1.0], [0.0, 900.0, 1.0], [0.0, 1.0, 1.0]], "calibration.camera_matrix"),
    ("distortion", [0.1, 0.0, 0.0, 0.0, 0.0, 0.0], "calibration.distortion: must hold 4, 5, 8, 12, 14"),
    ("head_axis", [0.0, -2.0, 0.0], "calibration.head_axis: must be a unit vector"),
    ("head_axis", [0.0, 0.0, 1.0], None),
])
def test_bad_tables_name_the_key(key, value, match, tmp_path):
    if match is None:  # an axis along the optical axis parses but has no heading
        cal = CalibrationConfig(**_table(**{key: value}))
        with pytest.raises(ValueError, match="head_axis"):
            head_rotation(cal)
        return
    with pytest.raises(InputError, match=match):
        scanset_config_from_dict(_scan(**{key: value}))


def test_unknown_and_missing_keys(tmp_path):
    with pytest.raises(InputError, match="calibration.laser_plnae: unknown key"):
        scanset_config_from_dict(_scan(laser_plnae=[1, 0, 0, 0.2]))
    t = _scan()
    del t["calibration"]["camera_matrix"]
    with pytest.raises(InputError, match="calibration.camera_matrix: missing required key"):
        scanset_config_from_dict(t)
    f = tmp_path / "cal.toml"
    f.write_text("[camera]\nwidth_px = 64\n")
    with pytest.raises(InputError, match=r"cal.toml: \[calibration\]: missing"):
        load_calibration(f)


def test_head_center_is_the_nearest_point_of_the_axis():
    c = CalibrationConfig(**_table(head_axis=[0.0, -1.0, 0.0], head_center_m=[0.01, 0.3, -0.035]))
    assert c.head_center_m == pytest.approx((0.01, 0.0, -0.035))


def test_ideal_head_is_the_exact_geometry():
    """X on the ideal laser sheet at depth D, row v: P + D d + h r + D (cy - v)/f z (CONVENTIONS)."""
    cfg = load_scanset_config(preset_path("test-scanner"))
    cam, h = cfg.camera, cfg.laser.baseline_m
    assert cfg.calibration is None
    phi, depth, v = math.radians(37.0), 2.3, 100.0
    x_cam = np.array([[h, depth * (v - cam.cy) / cam.f_px, depth]])
    got = camera_to_world(x_cam, phi_rad=phi, calibration=cfg.device, position_m=cfg.scan.position_m)[0]
    d = np.array([-math.cos(phi), -math.sin(phi), 0.0])
    r = np.array([-math.sin(phi), math.cos(phi), 0.0])
    want = np.array(cfg.scan.position_m) + depth * d + h * r + depth * (cam.cy - v) / cam.f_px * np.array([0, 0, 1.0])
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_realistic_preset_pose_round_trips():
    cfg = load_scanset_config(preset_path("realistic-scanner"))
    cal = cfg.calibration
    m = head_rotation(cal)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(m @ np.asarray(cal.head_axis), [0, 0, 1], atol=1e-12)
    pts = np.random.default_rng(0).normal(size=(20, 3))
    back = world_to_camera(camera_to_world(pts, phi_rad=1.1, calibration=cal, position_m=(1, 2, 3)),
                           phi_rad=1.1, calibration=cal, position_m=(1, 2, 3))
    np.testing.assert_allclose(back, pts, atol=1e-12)
    # the camera sits 3.5 cm in front of the axis: its centre is 3.5 cm from P along d(phi)
    centre = camera_to_world(np.zeros((1, 3)), phi_rad=0.0, calibration=cal, position_m=(0, 0, 0))[0]
    assert math.hypot(centre[0], centre[1]) == pytest.approx(0.035, abs=2e-3) and centre[0] < 0
    assert cal.digest() != CalibrationConfig.ideal(cfg.camera, cfg.laser).digest()


def test_turntable_calibration_keeps_its_table_top_point():
    """On a turntable head_center_m is where the axis meets the table top: not moved along the axis."""
    from lvlgpu.config import CalibrationConfig

    k = ((600.0, 0.0, 320.0), (0.0, 600.0, 240.0), (0.0, 0.0, 1.0))
    typed = (0.01, 0.05, 0.4)
    head = CalibrationConfig(camera_matrix=k, head_axis=(0.0, -1.0, 0.0), head_center_m=typed)
    table = CalibrationConfig(camera_matrix=k, head_axis=(0.0, -1.0, 0.0), head_center_m=typed,
                              mount="turntable", working_radius_m=0.15)
    assert head.head_center_m == pytest.approx((0.01, 0.0, 0.4))
    assert table.head_center_m == pytest.approx(typed)
    assert table.to_dict()["mount"] == "turntable" and table.to_dict()["working_radius_m"] == 0.15
    assert "mount" not in head.to_dict() and "working_radius_m" not in head.to_dict()
    with pytest.raises(InputError, match="calibration.mount"):
        CalibrationConfig(camera_matrix=k, mount="gantry")
    with pytest.raises(InputError, match="calibration.working_radius_m"):
        CalibrationConfig(camera_matrix=k, working_radius_m=-1.0)
