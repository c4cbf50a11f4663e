"""The head's rotation axis from views of a fixed board while the head turns by a known step.

Model (CONVENTIONS.md, "Calibrated devices"): the camera frame at head angle phi is the one at
phi_0 turned by -(phi - phi_0) about the head axis (direction a, through the point c), so a
board point X seen at pose (R_0, t_0) in the reference view is, in view i,

    X_i = G_i (R_0 X + t_0 - c) + c,    G_i = Rot(a, -(phi_i - phi_0)).

Start: a from the relative rotations of the per-view PnP poses (their rotation vectors are
-(phi_i - phi_0) a), c from the relative translations (t_i - G_i t_0 = (I - G_i) c, linear).
Then all views at once: a Levenberg-Marquardt fit of (a, c, R_0, t_0) to every corner's
reprojection error (:func:`levenberg_marquardt`, ten parameters, a numeric Jacobian), whose
Jacobian gives the uncertainty of a and c (covariance (J^T J)^-1 times the residual variance).
c is kept perpendicular to a (a point along the axis is not observable); it is the axis' point
nearest the camera centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.calibrate.board import Detection
from lvlgpu.errors import InputError

MIN_VIEWS = 3


@dataclass(frozen=True)
class AxisFit:
    """The head axis found.

    Attributes:
        axis: (3,) unit direction in the camera frame (the head's "up").
        center_m: (3,) the axis' point nearest the camera centre, metres.
        rms_px: RMS reprojection error of the joint fit over all corners, pixels.
        center_std_m: (3,) one-sigma uncertainty of center_m, metres.
        axis_std_deg: one-sigma uncertainty of the axis direction, degrees.
        views: views used.
    """

    axis: np.ndarray
    center_m: np.ndarray
    rms_px: float
    center_std_m: np.ndarray
    axis_std_deg: float
    views: int


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, np.float64) * angle_rad)[0]


def _perpendicular_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def initial_axis(poses: list[tuple[np.ndarray, np.ndarray]], dphi: np.ndarray):
    """Closed-form (axis, centre) from per-view poses (R_i, t_i) and angles phi_i - phi_0."""
    r0, t0 = poses[0]
    num = np.zeros(3)
    for (ri, _), dp in zip(poses[1:], dphi[1:]):
        omega = cv2.Rodrigues(ri @ r0.T)[0].reshape(3)
        num -= dp * omega
    a = num / np.linalg.norm(num)
    rows, rhs = [], []
    for (ri, ti), dp in zip(poses[1:], dphi[1:]):
        g = rotation_about(a, -dp)
        rows.append(np.eye(3) - g)
        rhs.append(ti - g @ t0)
    c = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    return a, c - (c @ a) * a


def numeric_jacobian(fun, x: np.ndarray, f0: np.ndarray, step: float = 1e-7) -> np.ndarray:
    """(M, P) central-difference Jacobian of ``fun`` at x (f0 = fun(x), unused but for shape)."""
    jac = np.empty((f0.size, x.size))
    for j in range(x.size):
        h = step * max(1.0, abs(x[j]))
        dx = np.zeros_like(x)
        dx[j] = h
        jac[:, j] = (fun(x + dx) - fun(x - dx)) / (2.0 * h)
    return jac


def levenberg_marquardt(fun, x0: np.ndarray, *, iterations: int = 100, tol: float = 1e-12):
    """Minimise |fun(x)|^2 from x0: (x, residuals, Jacobian at x).

    Marquardt's scaling (the damping is lambda times diag(J^T J)), so parameters of different
    units (radians, metres) need no hand scaling; small problems only (a dense Jacobian).
    """
    x = np.asarray(x0, np.float64).copy()
    f = fun(x)
    cost = float(f @ f)
    lam = 1e-3
    jac = numeric_jacobian(fun, x, f)
    for _ in range(iterations):
        jtj, jtf = jac.T @ jac, jac.T @ f
        diag = np.diag(np.maximum(np.diag(jtj), 1e-12))
        try:
            delta = -np.linalg.solve(jtj + lam * diag, jtf)
        except np.linalg.LinAlgError:
            lam *= 10.0
            continue
        f_new = fun(x + delta)
        cost_new = float(f_new @ f_new)
        if cost_new < cost:
            done = (cost - cost_new <= tol * max(cost, 1e-30)
                    and np.abs(delta).max() < 1e-12 + 1e-9 * np.abs(x).max())
            x, f, cost = x + delta, f_new, cost_new
            lam = max(lam / 10.0, 1e-12)
            jac = numeric_jacobian(fun, x, f)
            if done:
                break
        else:
            lam *= 10.0
            if lam > 1e12:
                break
    return x, f, jac


def fit_axis(detections: list[Detection], angles_deg: list[float], poses, camera_matrix, distortion,
             *, where: str = "axis/") -> AxisFit:
    """Joint fit of the head axis over all views (module docstring).

    Args:
        detections: the board found in each usable view.
        angles_deg: the head angle of each of those views.
        poses: their PnP poses (R (3, 3), t (3,)) with the intrinsics found.
        camera_matrix, distortion: the intrinsics.

    Raises:
        InputError: fewer than MIN_VIEWS views, or a turn too small to see the axis.
    """
    if len(detections) < MIN_VIEWS:
        raise InputError(f"only {len(detections)} usable axis view(s), at least {MIN_VIEWS} are "
                         "needed", path=where)
    phi = np.radians(np.asarray(angles_deg, np.float64))
    dphi = phi - phi[0]
    if np.ptp(dphi) < math.radians(2.0):
        raise InputError(f"the head turned only {math.degrees(np.ptp(dphi)):.2f} deg over the axis "
                         "views; turn it 10 deg or more", path=where)
    k = np.asarray(camera_matrix, np.float64)
    dist = np.asarray(distortion, np.float64)
    a0, c0 = initial_axis(list(poses), dphi)
    e1, e2 = _perpendicular_basis(a0)
    r0, t0 = poses[0]
    x0 = np.concatenate([[0.0, 0.0, 0.0, 0.0], cv2.Rodrigues(r0)[0].reshape(3), t0])

    def unpack(x):
        a = a0 + x[0] * e1 + x[1] * e2
        a = a / np.linalg.norm(a)
        c = c0 + x[2] * e1 + x[3] * e2
        return a, c, cv2.Rodrigues(x[4:7])[0], x[7:10]

    def residuals(x):
        a, c, rb, tb = unpack(x)
        out = []
        for det, dp in zip(detections, dphi):
            g = rotation_about(a, -dp)
            rot, t = g @ rb, g @ (tb - c) + c
            proj, _ = cv2.projectPoints(det.object_points, cv2.Rodrigues(rot)[0], t, k, dist)
            out.append((proj.reshape(-1, 2) - det.image_points).reshape(-1))
        return np.concatenate(out)

    x, res, jac = levenberg_marquardt(residuals, x0)
    a, c, _, _ = unpack(x)
    c = c - (c @ a) * a
    dof = max(1, res.size - x.size)
    sigma2 = float(res @ res) / dof
    try:
        cov = np.linalg.inv(jac.T @ jac) * sigma2
    except np.linalg.LinAlgError:
        raise InputError("the axis views do not constrain the axis (the board must stay fixed while "
                         "the head turns)", path=where) from None
    cov_c = np.outer(e1, e1) * cov[2, 2] + np.outer(e2, e2) * cov[3, 3] + \
        (np.outer(e1, e2) + np.outer(e2, e1)) * cov[2, 3]
    center_std = np.sqrt(np.clip(np.diag(cov_c), 0.0, None))
    axis_std = math.degrees(math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)))
    n = res.size // 2
    return AxisFit(a, c, float(np.sqrt(np.sum(res ** 2) / n)), center_std, axis_std, len(detections))
