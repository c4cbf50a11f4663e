"""The camera model of a calibrated head against OpenCV (projectPoints, undistortPoints) and the
float64 head-pose reference; the ideal model against --geometry exact on every backend."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lvlgpu.backend import get_backend
from lvlgpu.config import CalibrationConfig, load_scanset_config, preset_path
from lvlgpu.rangefinder.camera_model import (CameraModel, pixels_to_world, project_camera_points,
                                             undistort_pixels, world_to_pixels)
from lvlgpu.rangefinder.device import camera_to_world, world_to_camera
from lvlgpu.rangefinder.triangulate import triangulate

from conftest import installed_backends

K = [[922.727, 0.0, 332.5], [0.0, 920.0, 236.5], [0.0, 0.0, 1.0]]
W, H = 648, 486
# a webcam-class lens (17 px of barrel at the corners) with each longer model's extra terms
COEFFS = {
    4: [-0.22, 0.08, 0.0015, -0.001],
    5: [-0.22, 0.08, 0.0015, -0.001, 0.01],
    8: [-0.22, 0.08, 0.0015, -0.001, 0.01, 0.02, 0.01, 0.005],
    12: [-0.22, 0.08, 0.0015, -0.001, 0.01, 0.02, 0.01, 0.005, 0.002, -0.001, 0.001, 0.0005],
    14: [-0.22, 0.08, 0.0015, -0.001, 0.01, 0.02, 0.01, 0.005, 0.002, -0.001, 0.001, 0.0005,
         0.01, -0.02],
}


def _model(dist, **kw):
    cal = CalibrationConfig(camera_matrix=K, distortion=dist, **kw)
    return cal, CameraModel.from_calibration(cal)


def _grid():
    """Pixels over the whole image, its outer corners (-0.5, W - 0.5) included."""
    uu, vv = np.meshgrid(np.linspace(-0.5, W - 0.5, 41), np.linspace(-0.5, H - 0.5, 31))
    return uu.ravel(), vv.ravel()


def _cv_project(cam_points, dist):
    px, _ = cv2.projectPoints(np.ascontiguousarray(cam_points, np.float64), np.zeros(3), np.zeros(3),
                              np.array(K), np.array(dist, np.float64))
    return px[:, 0]


@pytest.mark.parametrize("n", sorted(COEFFS))
def test_projection_is_opencvs(n):
    _, model = _model(COEFFS[n])
    rng = np.random.default_rng(n)
    pts = np.column_stack([rng.uniform(-1.2, 1.2, 500), rng.uniform(-0.9, 0.9, 500),
                           rng.uniform(0.5, 4.0, 500)])
    pts[:, :2] *= pts[:, 2:] * 0.4
    u, v = project_camera_points(pts, model)
    np.testing.assert_allclose(np.column_stack([u, v]), _cv_project(pts, COEFFS[n]), atol=1e-9)


@pytest.mark.parametrize("n", sorted(COEFFS))
def test_undistortion_inverts_the_forward_model_to_the_corners(n):
    dist = COEFFS[n]
    _, model = _model(dist)
    u, v = _grid()
    x, y, ok = undistort_pixels(u, v, model)
    assert ok.all()
    back = _cv_project(np.column_stack([x, y, np.ones_like(x)]), dist)
    np.testing.assert_allclose(back, np.column_stack([u, v]), atol=1e-8)  # pixels
    ref = cv2.undistortPoints(np.column_stack([u, v])[:, None, :], np.array(K), np.array(dist),
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-15))
    np.testing.assert_allclose(np.column_stack([x, y]), ref[:, 0], atol=1e-11)  # normalised


@pytest.mark.parametrize("name", installed_backends())
def test_undistortion_float32_on_every_backend(name):
    """float32 on each backend (jit-compiled on jax) converges to the float64 solution."""
    be = get_backend(name)
    _, model = _model(COEFFS[12])
    u, v = _grid()
    x64, y64, _ = undistort_pixels(u, v, model)
    fn = be.jit(lambda a, b: undistort_pixels(a, b, model))
    x, y, ok = (be.to_numpy(t) for t in fn(be.asarray(u.astype(np.float32)),
                                          be.asarray(v.astype(np.float32))))
    assert ok.all()
    assert np.abs(x - x64).max() * K[0][0] < 2e-3 and np.abs(y - y64).max() * K[1][1] < 2e-3


def test_non_convergence_is_reported_not_guessed():
    # strong barrel: the lens maps no ray beyond normalised radius 0.544 (k1 = -0.5); a pixel out
    # there has no undistorted ray
    _, model = _model([-0.5, 0.0, 0.0, 0.0])
    u = np.array([332.5 + 0.3 * 922.727, 332.5 + 0.8 * 922.727, np.nan])
    v = np.array([236.5, 236.5, 236.5])
    x, y, ok = undistort_pixels(u, v, model)
    assert ok.tolist() == [True, False, True]
    assert np.isfinite(x[0]) and np.isnan(x[1]) and np.isnan(x[2])


def test_a_runaway_newton_step_is_reported_without_numpy_warnings():
    """FabScan's own lens (k3 -1.15) folds back near the corners of its 1232 x 1640 image: Newton
    runs away there and overflows float32. Those pixels are reported as not converged (NaN), the
    rest undistorted, and numpy raises no overflow warning."""
    import warnings

    k = [[1319.6, 0.0, 625.5], [0.0, 1322.4, 808.4], [0.0, 0.0, 1.0]]
    model = CameraModel.from_calibration(CalibrationConfig(camera_matrix=k,
                                                           distortion=[0.145, 0.154, -0.006, 0.006, -1.15]))
    u, v = np.meshgrid(np.arange(0, 1232, 2.0, dtype=np.float32), np.arange(0, 1640, 2.0, dtype=np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        x, y, ok = undistort_pixels(u.ravel(), v.ravel(), model)
    assert 0 < (~ok).sum() < 0.2 * ok.size
    assert np.all(np.isnan(x[~ok])) and np.all(np.isfinite(x[ok]))
    centre = (np.abs(u.ravel() - 625.5) < 200) & (np.abs(v.ravel() - 808.4) < 200)
    assert ok[centre].all()


def test_pixels_to_world_against_the_head_pose_reference():
    """Points on the realistic device's laser plane, projected by OpenCV, come back where the
    float64 pose reference puts them."""
    cal = load_scanset_config(preset_path("realistic-scanner")).calibration
    model = CameraModel.from_calibration(cal)
    rng = np.random.default_rng(3)
    n, d = np.asarray(cal.laser_plane[:3]), cal.laser_plane[3]
    z = rng.uniform(0.6, 4.0, 300)
    y = rng.uniform(-0.2, 0.2, 300) * z
    cam = np.column_stack([(d - n[1] * y - n[2] * z) / n[0], y, z])
    px = _cv_project(cam, cal.distortion)
    pos, phi = (2.5, 1.8, 1.2), 1.234
    got, failed = pixels_to_world(px[None, :, 0], px[:, 1], np.array([phi]), model, pos)
    ref = camera_to_world(cam, phi_rad=phi, calibration=cal, position_m=pos)
    assert not failed.any()
    np.testing.assert_allclose(got[0], ref, atol=1e-9)
    # and back into the image for colour: the same pixels
    u, v = world_to_pixels(ref, np.full(len(ref), phi), model, pos)
    np.testing.assert_allclose(np.column_stack([u, v]), px, atol=1e-7)
    np.testing.assert_allclose(world_to_camera(ref, phi_rad=phi, calibration=cal, position_m=pos),
                               cam, atol=1e-12)


@pytest.mark.parametrize("name", installed_backends())
def test_ideal_model_is_exact_geometry_on_every_backend(name, small_scan):
    """Without a [calibration] table the model is the ideal one, and it places the laser pixels
    of the small scan as --geometry exact does, to 1e-6 m, in the pipeline's float32."""
    from lvlgpu.rangefinder.laser import detect_laser

    be = get_backend(name)
    ss = small_scan.scanset()
    cfg = ss.config
    frames = np.stack([ss.read_frame(k) for k in range(8)])
    u = detect_laser(frames, color=cfg.laser.color).u
    assert np.isfinite(u).sum() > 500
    angles = ss.angles_rad()[:8].astype(np.float32)
    model = CameraModel.from_calibration(cfg.device)
    pos = tuple(cfg.scan.position_m)
    rows = be.asarray(np.arange(u.shape[1], dtype=np.float32))
    place = be.jit(lambda uu, aa: pixels_to_world(uu, rows, aa, model, pos)[0])
    got = be.to_numpy(place(be.asarray(u), be.asarray(angles)))
    ref = triangulate(u, angles_rad=angles, f_px=cfg.camera.f_px, cx=cfg.camera.cx,
                      cy=cfg.camera.cy, baseline_m=cfg.laser.baseline_m, position_m=pos)
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    ok = np.isfinite(ref)
    assert np.abs(got[ok] - ref[ok]).max() <= 1e-6
