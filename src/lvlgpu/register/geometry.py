"""Rigid transforms, voxel sampling and normals: the small kernels the registration steps share.

A pose is a (4, 4) float64 matrix T with ``x' = T[:3, :3] x + T[:3, 3]``.
"""

from __future__ import annotations

import math

import numpy as np


def make_pose(rotation: np.ndarray, translation) -> np.ndarray:
    """The 4x4 matrix of ``x' = R x + t``."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """T^-1 of a rigid T (transpose of the rotation, not a general inverse)."""
    r = pose[:3, :3]
    return make_pose(r.T, -r.T @ pose[:3, 3])


def apply_pose(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``R p + t`` for each row of points, float64."""
    return np.asarray(points, np.float64) @ pose[:3, :3].T + pose[:3, 3]


def rotation_from_vector(omega) -> np.ndarray:
    """Rodrigues: the rotation by |omega| radians about omega."""
    omega = np.asarray(omega, np.float64)
    angle = float(np.linalg.norm(omega))
    if angle < 1e-15:
        return np.eye(3)
    k = omega / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def vector_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """The inverse of :func:`rotation_from_vector` (angle in [0, pi])."""
    r = np.asarray(rotation, np.float64)
    cos = min(1.0, max(-1.0, (np.trace(r) - 1.0) / 2.0))
    angle = math.acos(cos)
    if angle < 1e-12:
        return np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    if math.pi - angle < 1e-6:  # near a half turn the antisymmetric part vanishes: use the diagonal
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        axis[np.arange(3) != i] *= np.sign(r[i, np.arange(3) != i] + r[np.arange(3) != i, i])
        return axis / np.linalg.norm(axis) * angle
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w / (2.0 * math.sin(angle)) * angle


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """The angle of a rotation, degrees."""
    cos = (np.trace(np.asarray(rotation)[:3, :3]) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(rotation angle of a^-1 b in degrees, |t_a - t_b| in metres)."""
    return rotation_angle_deg(a[:3, :3].T @ b[:3, :3]), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def triad_rotation(a1, a2, b1, b2) -> np.ndarray:
    """The rotation taking direction a1 to b1 and the plane (a1, a2) to (b1, b2)."""

    def frame(u, v):
        e1 = u / np.linalg.norm(u)
        e2 = v - (v @ e1) * e1
        e2 = e2 / np.linalg.norm(e2)
        return np.stack([e1, e2, np.cross(e1, e2)], axis=1)

    return frame(np.asarray(b1, float), np.asarray(b2, float)) @ frame(np.asarray(a1, float),
                                                                       np.asarray(a2, float)).T


def voxel_keys(points: np.ndarray, size_m: float, origin: np.ndarray | None = None) -> np.ndarray:
    """One int64 key per point: its voxel of side ``size_m`` (21 bits per axis, about 2 M cells)."""
    origin = np.zeros(3) if origin is None else origin
    idx = np.floor((np.asarray(points, np.float64) - origin) / size_m).astype(np.int64) + (1 << 20)
    idx = np.clip(idx, 0, (1 << 21) - 1)
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]


def voxel_downsample(points: np.ndarray, size_m: float) -> np.ndarray:
    """The centroid of the points in each occupied voxel, float64 (order: by voxel key)."""
    pts = np.asarray(points, np.float64)
    keys = voxel_keys(pts, size_m)
    uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    out = np.empty((len(uniq), 3))
    for axis in range(3):
        out[:, axis] = np.bincount(inverse, weights=pts[:, axis], minlength=len(uniq)) / counts
    return out


def estimate_normals(points: np.ndarray, tree, k: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals by PCA of each point's k nearest neighbours, and their planarity in [0, 1].

    Planarity is ``1 - 3 lambda_min / (sum lambda)``: 1 on a plane, 0 for an isotropic blob, lower
    than a plane's at edges and corners; NaN for a point whose neighbours lie on one line (a single
    scan line), whose normal is not defined.
    """
    k = int(min(k, len(points)))
    _, idx = tree.query(points, k=k, workers=-1)
    nb = points[idx]  # (N, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.matmul(centred.transpose(0, 2, 1), centred) / k  # batched matmul: much faster than einsum
    evals, evecs = np.linalg.eigh(cov)
    normals = evecs[:, :, 0]
    total = np.maximum(evals.sum(axis=1), 1e-30)
    planarity = 1.0 - 3.0 * evals[:, 0] / total
    # a line: two eigenvalues near zero; the normal is then any direction across the line, and
    # whether the surface is flat there is unknown (NaN)
    line_like = evals[:, 1] < 0.05 * evals[:, 2]
    planarity[line_like] = np.nan
    return normals, planarity


def cloud_diagonal(points: np.ndarray) -> float:
    """The diagonal of the box holding 98 % of the points along each axis (outliers aside), m."""
    pts = np.asarray(points)
    sample = pts[:: max(1, len(pts) // 100_000)]
    lo, hi = np.percentile(sample, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo))
