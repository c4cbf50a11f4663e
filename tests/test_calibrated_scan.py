"""A real head end to end: the simulator renders the realistic device through its camera model,
and the pipeline, given the device's true calibration, makes an accurate, flat-walled cloud.

The true calibration comes from the simulator's truth folder (calibration.toml); recovering it
from calibration captures (`lvlgpu calibrate`) is tested on its own.
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from lvlgpu.cli.main import main
from lvlgpu.config import CloudSettings, load_calibration, load_scanset_config, preset_path
from lvlgpu.rangefinder import scan_to_cloud
from lvlgpu.rangefinder.device import world_to_camera
from lvlgpu.sim.scan import TRUTH_CALIBRATION, realistic_config, simulate_scanset

from conftest import calibrated_accuracy, installed_backends, walls_found


@pytest.fixture(scope="module")
def small_real(tmp_path_factory):
    """The realistic device at 216x162, 36 steps (renderer and CLI checks)."""
    return simulate_scanset(tmp_path_factory.mktemp("real") / "small", seed=2,
                            config=realistic_config(steps=36, width=216, height=162))


@pytest.fixture(scope="module")
def real_scan(realistic_scan):
    """The realistic device at full size (conftest; tests/test_calibrated_end_to_end.py shares it)."""
    return realistic_scan


def test_scan_toml_is_nominal_and_the_truth_holds_the_device(small_real):
    cfg = load_scanset_config(small_real.root / "scan.toml")
    assert cfg.calibration is None
    truth_cal = load_calibration(small_real.truth_dir / TRUTH_CALIBRATION)
    assert truth_cal == small_real.calibration
    preset = load_scanset_config(preset_path("realistic-scanner")).calibration
    assert truth_cal.distortion == preset.distortion and truth_cal.laser_plane == preset.laser_plane
    np.testing.assert_allclose(truth_cal.head_center_m, preset.head_center_m, atol=1e-15)


def test_rendered_stripe_is_the_lit_point_seen_through_the_lens(small_real):
    """OpenCV projects each truth point, through the true pose and lens, onto its own row at the
    stripe's column; the point lies on the laser plane and on its surface."""
    t, cal = small_real.truth, small_real.calibration
    n, d = np.asarray(cal.laser_plane[:3]), cal.laser_plane[3]
    k = np.asarray(cal.camera_matrix)
    seen = 0
    for f in range(len(t["angles_rad"])):
        rows = np.flatnonzero(np.isfinite(t["laser_u"][f]))
        if len(rows) == 0:
            continue
        seen += len(rows)
        cam = world_to_camera(t["points"][f, rows], phi_rad=float(t["angles_rad"][f]),
                              calibration=cal, position_m=t["position_m"])
        np.testing.assert_allclose(cam @ n, d, atol=1e-9)
        px, _ = cv2.projectPoints(cam, np.zeros(3), np.zeros(3), k, np.asarray(cal.distortion))
        np.testing.assert_allclose(px[:, 0, 0], t["laser_u"][f, rows], atol=1e-6)
        np.testing.assert_allclose(px[:, 0, 1], rows, atol=1e-6)
        surf = [small_real.room.surfaces[s] for s in t["surface_id"][f, rows]]
        on = [p[s.axis] - s.offset_m for p, s in zip(t["points"][f, rows], surf)]
        assert np.abs(on).max() < 1e-9
    assert seen > 500


def test_cli_calibration_flag_table_and_summary(small_real, tmp_path):
    cal_file = small_real.truth_dir / TRUTH_CALIBRATION
    digest = small_real.calibration.digest()
    assert main(["-q", "run", str(small_real.root), "-o", str(tmp_path / "a"),
                 "--calibration", str(cal_file)]) == 0
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["calibration"] == {"source": str(cal_file), "digest": digest,
                                "values": json.loads(json.dumps(small_real.calibration.to_dict()))}
    # the same table inside scan.toml: the same cloud, recorded as scan.toml's
    import shutil

    from lvlgpu.config import dumps_scanset_config

    tabled = tmp_path / "tabled"
    shutil.copytree(small_real.root, tabled)
    cfg = dataclasses.replace(small_real.config, calibration=small_real.calibration)
    (tabled / "scan.toml").write_text(dumps_scanset_config(cfg))
    a = scan_to_cloud(small_real.scanset(), CloudSettings(calibration=small_real.calibration))
    from lvlgpu.io.scanset import ScanSet

    b = scan_to_cloud(ScanSet(tabled))
    assert b.stats["calibration"] == {"source": str(tabled / "scan.toml"), "digest": digest,
                                      "values": small_real.calibration.to_dict()}
    np.testing.assert_array_equal(a.points, b.points)
    # the flag wins over the table
    ideal = small_real.config.device
    c = scan_to_cloud(ScanSet(tabled), CloudSettings(calibration=ideal, calibration_source="x.toml"))
    assert c.stats["calibration"] == {"source": "x.toml", "digest": ideal.digest(), "values": ideal.to_dict()}
    assert not np.array_equal(c.points, b.points)


@pytest.mark.parametrize("name", [b for b in installed_backends() if b != "numpy"])
def test_calibrated_pipeline_backend_parity(small_real, name):
    """The calibrated pipeline (undistortion in a jitted while loop on jax) on every backend."""
    settings = CloudSettings(calibration=small_real.calibration)
    ref = scan_to_cloud(small_real.scanset(), settings)
    got = scan_to_cloud(small_real.scanset(), dataclasses.replace(settings, backend=name))
    assert np.array_equal(got.extra["frame"], ref.extra["frame"])
    assert np.array_equal(got.extra["row"], ref.extra["row"])
    np.testing.assert_allclose(got.points, ref.points, atol=1e-4)  # cloud_points_m of the parity table
    assert np.abs(got.colors.astype(int) - ref.colors).max() <= 1


@pytest.mark.parametrize("table, key", [
    ('camera_matrix = [[900.0, 0.0, 100.0], [0.0, 900.0, 80.0]]', "calibration.camera_matrix"),
    ('camera_matrix = [[900.0, 0.0, 100.0], [0.0, 900.0, 80.0], [0.0, 0.0, 1.0]]\n'
     'distortion = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]', "calibration.distortion"),
    ('camera_matrix = [[900.0, 0.0, 100.0], [0.0, 900.0, 80.0], [0.0, 0.0, 1.0]]\n'
     'laser_plane = [0.9, 0.0, 0.0, 0.2]', "calibration.laser_plane"),
    ('camera_matrix = [[900.0, 0.0, 1000.0], [0.0, 900.0, 80.0], [0.0, 0.0, 1.0]]',
     "calibration.camera_matrix"),  # principal point outside the frames
])
def test_bad_calibration_file_exits_2_naming_file_and_key(small_real, tmp_path, capsys, table, key):
    bad = tmp_path / "bad.toml"
    bad.write_text("[calibration]\n" + table + "\n")
    out = tmp_path / "cloud.ply"
    assert main(["cloud", str(small_real.root), "-o", str(out), "--calibration", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and key in err
    assert not out.exists()


# -- the must-show figures on the full-size realistic scan ---------------------------------------

@pytest.fixture(scope="module")
def real_clouds(real_scan):
    cal = real_scan.calibration
    scan = real_scan.scanset()
    horus = dataclasses.replace(cal, distortion=(0.0,) * len(cal.distortion))
    return {"calibrated": scan_to_cloud(scan, CloudSettings(calibration=cal)),
            "nominal": scan_to_cloud(scan),
            "horus": scan_to_cloud(scan, CloudSettings(calibration=horus))}


@pytest.mark.slow
def test_calibrated_cloud_is_accurate(real_scan, real_clouds):
    dist, rows, colour = calibrated_accuracy(real_clouds["calibrated"], real_scan.truth, real_scan.room,
                                   real_scan.calibration.cx)
    assert np.median(dist) <= 0.004
    assert np.percentile(dist, 95) <= 0.012
    assert rows >= 0.95
    assert np.median(colour) <= 6
    assert real_clouds["calibrated"].stats["counts"]["undistort_failed"] == 0


@pytest.mark.slow
def test_without_the_calibration_the_cloud_is_off_by_centimetres(real_scan, real_clouds):
    cal_d, _, _ = calibrated_accuracy(real_clouds["calibrated"], real_scan.truth, real_scan.room,
                            real_scan.calibration.cx)
    nominal, _, _ = calibrated_accuracy(real_clouds["nominal"], real_scan.truth, real_scan.room,
                              real_scan.config.camera.cx)
    horus, _, _ = calibrated_accuracy(real_clouds["horus"], real_scan.truth, real_scan.room,
                            real_scan.calibration.cx)
    assert np.median(nominal) >= 0.02
    assert np.median(horus) >= 2 * np.median(cal_d) and np.percentile(horus, 95) >= 0.015


@pytest.mark.slow
def test_calibrated_walls_are_flat(real_scan, real_clouds, tmp_path):
    """`lvlgpu planes` (default settings) finds every wall of the calibrated cloud, each fit RMS
    <= 5 mm (the east wall's is the largest, 3.1 mm; docs/rangefinder.md)."""
    from lvlgpu.io.clouds import write_cloud

    cloud = real_clouds["calibrated"]
    path = tmp_path / "cloud.ply"
    write_cloud(path, cloud.points, cloud.colors)
    assert main(["-q", "planes", str(path), "-o", str(tmp_path / "planes")]) == 0
    found = json.loads((tmp_path / "planes" / "planes.json").read_text())["planes"]
    walls = walls_found(found, real_scan.truth["planes"])
    assert len(walls) == 4
    for name, match in walls.items():
        assert len(match) == 1, name
        assert match[0]["rms_m"] <= 0.005, (name, match[0]["rms_m"])
