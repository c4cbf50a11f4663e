"""The head's geometry under a calibration (CONVENTIONS.md, "Calibrated devices"), float64 numpy.

A point X in the camera frame of frame k (OpenCV's camera frame: x right, y down, z forward) is,
in the world, ``P + R_z(phi_k) M (X - head_center_m)``. M takes the head axis to +z and the
optical axis, made perpendicular to the head axis, to d(0) = (-1, 0, 0). On the ideal head
(head_axis = -y, head_center_m = 0) M is the fixed permutation that makes this exactly
``--geometry exact``.

These are small per-scan matrices, computed once on the host; the per-point kernels take them
as arguments.
"""

from __future__ import annotations

import math

import numpy as np

from lvlgpu.config import CalibrationConfig

OPTICAL_AXIS = np.array([0.0, 0.0, 1.0])


def head_rotation(calibration: CalibrationConfig) -> np.ndarray:
    """M, (3, 3) float64: camera-frame vectors into the head frame at phi = 0.

    Raises:
        ValueError: the head axis is (nearly) the optical axis, so the heading is undefined.
    """
    axis = np.asarray(calibration.head_axis, dtype=np.float64)
    forward = OPTICAL_AXIS - (OPTICAL_AXIS @ axis) * axis
    norm = np.linalg.norm(forward)
    if norm < 1e-6:
        raise ValueError("calibration.head_axis: must not be parallel to the optical axis")
    forward /= norm
    camera_basis = np.stack([forward, axis, np.cross(forward, axis)], axis=1)
    world_basis = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]).T
    return world_basis @ camera_basis.T


def rotation_z(phi_rad: float) -> np.ndarray:
    """R_z(phi), (3, 3) float64."""
    c, s = math.cos(phi_rad), math.sin(phi_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_to_world(points_cam, *, phi_rad: float, calibration: CalibrationConfig, position_m):
    """Reference placement: (N, 3) camera-frame points of one frame into the world, float64."""
    rot = rotation_z(phi_rad) @ head_rotation(calibration)
    x = np.asarray(points_cam, dtype=np.float64) - np.asarray(calibration.head_center_m)
    return np.asarray(position_m, dtype=np.float64) + x @ rot.T


def world_to_camera(points, *, phi_rad: float, calibration: CalibrationConfig, position_m):
    """Inverse of :func:`camera_to_world`: (N, 3) world points into frame phi's camera frame."""
    rot = rotation_z(phi_rad) @ head_rotation(calibration)
    q = np.asarray(points, dtype=np.float64) - np.asarray(position_m, dtype=np.float64)
    return q @ rot + np.asarray(calibration.head_center_m)


def camera_center_world(*, phi_rad: float, calibration: CalibrationConfig, position_m) -> np.ndarray:
    """Where the camera centre is at head angle phi (on the axis on an ideal head)."""
    return camera_to_world(np.zeros((1, 3)), phi_rad=phi_rad, calibration=calibration,
                           position_m=position_m)[0]
