"""The camera model of a calibrated head (CONVENTIONS.md, "Calibrated devices").

OpenCV's pinhole camera with its distortion model (4, 5, 8, 12 or 14 coefficients:
k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tau_x, tau_y]]]]), the laser plane and the head
pose, as one hashable host-side :class:`CameraModel` (per-scan constants, float64) and kernels over
arrays written against the array namespace (numpy, torch via array-api-compat, jax.numpy):

- :func:`project_camera_points`: camera-frame points -> distorted pixels (OpenCV's projectPoints
  without the extrinsics),
- :func:`undistort_pixels`: distorted pixels -> normalised image coordinates, by Newton's method
  on the forward model to a tolerance in pixels (the tilt of a 14-coefficient sensor is a
  homography, undone exactly first); points that do not converge are reported, not guessed,
- :func:`pixels_to_world`: a laser pixel's ray cut with the laser plane and placed by its frame's
  head pose ``P + R_z(phi) M (X - head_center_m)``,
- :func:`world_to_pixels`: a world point into the image of the head at angle phi (colour).

On the ideal model (no distortion, fx = fy, laser plane x = h, axis -y, centre 0) the arithmetic
reduces to the closed form of ``--geometry exact`` operation for operation (the pose matrix is a
signed permutation, so its products are exact), which is why the two agree to float rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lvlgpu.backend import array_namespace
from lvlgpu.config import CalibrationConfig

MAX_NEWTON_STEPS = 20
# convergence: the forward model of the solution within this many pixels of the measured pixel
TOLERANCE_PX = {np.dtype(np.float32): 2e-3, np.dtype(np.float64): 1e-9}


@dataclass(frozen=True)
class CameraModel:
    """Per-scan constants of the camera model, float64 tuples (hashable: jit caches key on it).

    Attributes:
        fx, fy, cx, cy: intrinsics, pixels.
        dist: the 12 coefficients (k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4), zero-padded.
        tilt: OpenCV's 3x3 tilt projection (tau_x, tau_y), row-major, or None without tilt.
        plane: (nx, ny, nz, d) of the laser plane n . X = d, camera frame.
        rotation: M, 3x3 row-major: camera-frame vectors into the head frame at phi = 0.
        center: head_center_m, camera frame.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...]
    tilt: tuple[float, ...] | None
    plane: tuple[float, float, float, float]
    rotation: tuple[float, ...]
    center: tuple[float, float, float]

    @classmethod
    def from_calibration(cls, calibration: CalibrationConfig) -> "CameraModel":
        from lvlgpu.rangefinder.device import head_rotation

        coeffs = tuple(calibration.distortion) + (0.0,) * (14 - len(calibration.distortion))
        tau_x, tau_y = coeffs[12], coeffs[13]
        tilt = None
        if tau_x != 0.0 or tau_y != 0.0:
            tilt = tuple(float(v) for v in tilt_matrix(tau_x, tau_y).ravel())
        return cls(fx=calibration.fx, fy=calibration.fy, cx=calibration.cx, cy=calibration.cy,
                   dist=tuple(float(v) for v in coeffs[:12]), tilt=tilt,
                   plane=tuple(float(v) for v in calibration.laser_plane),
                   rotation=tuple(float(v) for v in head_rotation(calibration).ravel()),
                   center=tuple(float(v) for v in calibration.head_center_m))

    @property
    def distorted(self) -> bool:
        return any(self.dist) or self.tilt is not None

    def without_distortion(self) -> "CameraModel":
        """The same camera with its lens taken as perfect (Horus's shortcut for laser pixels)."""
        from dataclasses import replace

        return replace(self, dist=(0.0,) * 12, tilt=None)


def tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """OpenCV's computeTiltProjectionMatrix: the trapezoid of a sensor tilted by tau_x, tau_y (rad)."""
    cx_, sx = math.cos(tau_x), math.sin(tau_x)
    cy_, sy = math.cos(tau_y), math.sin(tau_y)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cx_, sx], [0.0, -sx, cx_]])
    rot_y = np.array([[cy_, 0.0, -sy], [0.0, 1.0, 0.0], [sy, 0.0, cy_]])
    rot = rot_y @ rot_x
    proj_z = np.array([[rot[2, 2], 0.0, -rot[0, 2]], [0.0, rot[2, 2], -rot[1, 2]], [0.0, 0.0, 1.0]])
    return proj_z @ rot


# -- distortion ---------------------------------------------------------------------------------

def _distort(x, y, dist):
    """OpenCV's lens model on normalised coordinates (before the tilt): (xd, yd)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if k4 or k5 or k6:
        radial = radial / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xy2 = 2.0 * x * y
    xd = x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x * x) + r2 * (s1 + r2 * s2)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + p2 * xy2 + r2 * (s3 + r2 * s4)
    return xd, yd


def _distort_with_jacobian(x, y, dist):
    """(xd, yd) and the 2x2 Jacobian d(xd, yd)/d(x, y) of :func:`_distort`."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = dist
    r2 = x * x + y * y
    num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dnum = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    dden = k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2)
    radial = num / den
    drad = (dnum * den - num * dden) / (den * den)  # d radial / d r2
    sx = s1 + 2.0 * s2 * r2                          # d (r2 (s1 + r2 s2)) / d r2
    sy = s3 + 2.0 * s4 * r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) + r2 * (s1 + r2 * s2)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y + r2 * (s3 + r2 * s4)
    j00 = radial + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x + 2.0 * x * sx
    j01 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y + 2.0 * y * sx
    j10 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y + 2.0 * x * sy
    j11 = radial + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x + 2.0 * y * sy
    return xd, yd, j00, j01, j10, j11


def _homography(xp, x, y, h):
    """(x, y) through the 3x3 row-major ``h`` (the tilt), dividing by the third coordinate."""
    w = h[6] * x + h[7] * y + h[8]
    return (h[0] * x + h[1] * y + h[2]) / w, (h[3] * x + h[4] * y + h[5]) / w


def project_camera_points(points, model: CameraModel):
    """Camera-frame points (N, 3) to distorted pixels (u, v), each (N,); NaN behind the camera.

    The same model as ``cv2.projectPoints`` with a zero pose (tested against it).
    """
    xp = array_namespace(points)
    z = points[:, 2]
    ok = z > 1e-9
    safe = xp.where(ok, z, xp.ones_like(z))
    u, v = _normalised_to_pixels(xp, points[:, 0] / safe, points[:, 1] / safe, model)
    nan = xp.full_like(z, float("nan"))
    return xp.where(ok, u, nan), xp.where(ok, v, nan)


def _normalised_to_pixels(xp, x, y, model: CameraModel):
    if model.distorted:
        x, y = _distort(x, y, model.dist)
        if model.tilt is not None:
            x, y = _homography(xp, x, y, model.tilt)
    return model.fx * x + model.cx, model.fy * y + model.cy


def undistort_pixels(u, v, model: CameraModel, *, tol_px: float | None = None,
                     max_steps: int = MAX_NEWTON_STEPS):
    """Distorted pixels to normalised image coordinates: the inverse of the lens model.

    Newton's method on ``distort(x, y) = (xd, yd)`` from the distorted point itself, stopping when
    every point's forward model lies within ``tol_px`` of its pixel or after ``max_steps`` steps
    (on jax a ``lax.while_loop``, so it stays inside a jit-compiled program).

    Args:
        u, v: distorted pixel coordinates, same shape, float (NaN allowed: stays NaN).
        model: the camera model.
        tol_px: convergence tolerance in pixels (default: 2e-3 for float32, 1e-9 for float64).
        max_steps: most Newton steps.

    Returns:
        x, y: normalised undistorted coordinates (X/Z, Y/Z), NaN where not converged.
        converged: bool array, False where the model could not be inverted to the tolerance
            (NaN input counts as converged: there was nothing to invert).
    """
    xp = array_namespace(u, v)
    if tol_px is None:
        tol_px = TOLERANCE_PX.get(np.dtype(str(u.dtype).split(".")[-1]), 2e-3)
    xd = (u - model.cx) / model.fx
    yd = (v - model.cy) / model.fy
    if model.tilt is not None:
        inv = tuple(float(a) for a in np.linalg.inv(np.asarray(model.tilt).reshape(3, 3)).ravel())
        xd, yd = _homography(xp, xd, yd, inv)
    if not any(model.dist):
        return xd, yd, xp.isfinite(xd) | xp.isnan(u) | xp.isnan(v)
    tol_x, tol_y = tol_px / model.fx, tol_px / model.fy

    def residual(x, y):
        fx_, fy_ = _distort(x, y, model.dist)
        return fx_ - xd, fy_ - yd

    def step(x, y):
        dx_, dy_, j00, j01, j10, j11 = _distort_with_jacobian(x, y, model.dist)
        rx, ry = dx_ - xd, dy_ - yd
        det = j00 * j11 - j01 * j10
        return x - (j11 * rx - j01 * ry) / det, y - (j00 * ry - j10 * rx) / det

    def done(x, y):
        rx, ry = residual(x, y)
        return (xp.abs(rx) <= tol_x) & (xp.abs(ry) <= tol_y)

    skip = xp.isnan(xd) | xp.isnan(yd)
    if type(xd).__module__.startswith("jax"):
        from jax import lax

        def cond(state):
            i, x, y = state
            return (i < max_steps) & ~xp.all(done(x, y) | skip)

        def body(state):
            i, x, y = state
            return (i + 1, *step(x, y))

        _, x, y = lax.while_loop(cond, body, (0, xd, yd))
        ok = done(x, y)
    else:
        # a Newton step that runs away (a strong k3 far out, where the lens folds back) overflows
        # float32 before it is judged: such pixels come back not converged, reported, and numpy's
        # warnings would only repeat that (FabScan's own lens, k3 -1.15, raised them per chunk)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            x, y = xd, yd
            for _ in range(max_steps):
                if bool(xp.all(done(x, y) | skip)):
                    break
                x, y = step(x, y)
            ok = done(x, y)
    nan = xp.full_like(x, float("nan"))
    return xp.where(ok, x, nan), xp.where(ok, y, nan), ok | skip


# -- the laser ray, the plane and the head pose -------------------------------------------------

def pixels_to_world(u, v, phi, model: CameraModel, position_m):
    """Laser pixels (u, v) of frames at head angles phi to world points: the ray cut with the
    laser plane, placed by the frame's pose.

    Args:
        u: (B, H) laser column per frame and row (NaN: none).
        v: (H,) row of each column of ``u``.
        phi: (B,) head angle of each frame, radians.
        model: the camera model.
        position_m: (3,) head position P (floats).

    Returns:
        points: (B, H, 3), dtype of ``u``; NaN where there is no laser, the ray does not reach
            the plane in front of the camera, or the pixel could not be undistorted.
        failed: (B, H) bool, True where undistortion did not converge.
    """
    xp = array_namespace(u)
    vv = xp.broadcast_to(v[None, :], u.shape)
    fx = model.fx
    if model.distorted:
        xn, yn, ok = undistort_pixels(u, vv, model)
        px, py = xn * fx, yn * fx
        failed = ~ok
    else:
        # the ray in pixel units (fx scale): on the ideal head px is today's ppx, bit for bit
        px, py = u - model.cx, (vv - model.cy) * (fx / model.fy)
        failed = xp.zeros(u.shape, dtype=xp.bool)
    nx, ny, nz, d = model.plane
    denom = nx * px + ny * py + nz * fx
    valid = denom > 0  # NaN compares False
    safe = xp.where(valid, denom, xp.ones_like(denom))
    depth = xp.where(valid, (d * fx) / safe, xp.full_like(denom, float("nan")))
    cam = (depth * (px / fx), depth * (py / fx), depth)
    a = _rotate(model.rotation, tuple(c - o for c, o in zip(cam, model.center)))
    cos = xp.cos(phi)[:, None]
    sin = xp.sin(phi)[:, None]
    x = (position_m[0] + a[0] * cos) - a[1] * sin
    y = (position_m[1] + a[0] * sin) + a[1] * cos
    z = position_m[2] + a[2]
    return xp.stack([x, y, z], axis=-1), failed


def _rotate(m, vec, *, transpose: bool = False):
    """3x3 row-major ``m`` (or its transpose) times a 3-vector of arrays; zero entries skipped
    (so the ideal head's signed permutation is exact)."""
    out = []
    for i in range(3):
        acc = None
        for j in range(3):
            c = m[3 * j + i] if transpose else m[3 * i + j]
            if c == 0.0:
                continue
            term = vec[j] if c == 1.0 else (-vec[j] if c == -1.0 else c * vec[j])
            acc = term if acc is None else acc + term
        out.append(acc if acc is not None else vec[0] * 0.0)
    return out


def world_to_camera_points(points, phi, model: CameraModel, position_m):
    """World points (N, 3) into the camera frames of heads at angles phi (N,): (N, 3)."""
    xp = array_namespace(points)
    q = [points[:, i] - position_m[i] for i in range(3)]
    cos, sin = xp.cos(phi), xp.sin(phi)
    a = (q[0] * cos + q[1] * sin, q[1] * cos - q[0] * sin, q[2])  # R_z(-phi) (p - P)
    cam = _rotate(model.rotation, a, transpose=True)
    return xp.stack([c + o if o != 0.0 else c for c, o in zip(cam, model.center)], axis=-1)


def world_to_pixels(points, phi, model: CameraModel, position_m):
    """World points (N, 3) seen from heads at angles phi (N,): distorted pixels (u, v), NaN behind."""
    return project_camera_points(world_to_camera_points(points, phi, model, position_m), model)
