"""The laser plane from board views with the laser on and off.

Per pose: the board's plane from its pose (solvePnP with the intrinsics just found); the stripe's
sub-pixel centre per row by lvlgpu's own laser detector (rangefinder/laser.py) on the difference
of the laser-on image and its laser-off twin (the board's print cancels, only the stripe stays),
kept only inside the board's outline, where the print under it is uniform (:func:`uniform_print`)
and the stripe is bright (on black squares it is a tenth as strong, and its centre noisy); those
pixels undistorted (the step Horus leaves out) to rays, and the rays cut with the board plane.
All poses pooled, the plane is fitted robustly: RANSAC on three-point planes, then least squares
(the smallest principal axis) on the inliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.errors import InputError

UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)
MIN_STRENGTH = 12.0          # the difference image has no ambient: a weak stripe is still the stripe
RANSAC_THRESHOLD_M = 0.002   # inlier distance from a candidate plane
BRIGHT_FRACTION = 0.5        # of the view's bright stripe (90th percentile of the rows' peaks)
UNIFORM_STEP = 0.25          # the print's grey range under a usable stripe, of its maximum
MIN_SPREAD_M = 0.01          # the points must span a plane, not a line: RMS off their best line


@dataclass(frozen=True)
class PlaneFit:
    """A fitted plane n . X = d (|n| = 1, d > 0) and how well the points fit it.

    Attributes:
        plane: (4,) float64 [nx, ny, nz, d].
        rms_m: RMS distance of the inliers from the plane, metres.
        points: inliers used.
        outliers: points RANSAC rejected.
    """

    plane: np.ndarray
    rms_m: float
    points: int
    outliers: int


def stripe_pixels(on_rgb: np.ndarray, off_rgb: np.ndarray, outline_px: np.ndarray, *,
                  color: str = "green") -> np.ndarray:
    """(N, 2) float64 sub-pixel stripe centres (u, v), one per row, inside the board's outline.

    Args:
        on_rgb, off_rgb: (H, W, 3) uint8 RGB, the same view with the laser on and off.
        outline_px: (K, 2) pixels of a polygon (the board's detected outer corners); a centre is
            kept where it lies inside it.
    """
    from lvlgpu.rangefinder.laser import detect_laser

    diff = cv2.subtract(np.ascontiguousarray(on_rgb), np.ascontiguousarray(off_rgb))  # saturates at 0
    line = detect_laser(diff[None], color=color, min_strength=MIN_STRENGTH).to_numpy()
    v = np.flatnonzero(line.found[0])
    u = line.u[0, v].astype(np.float64)
    keep = uniform_print(cv2.cvtColor(np.ascontiguousarray(off_rgb), cv2.COLOR_RGB2GRAY), u, v)
    strength = line.strength[0, v]
    if len(v):
        keep &= strength >= BRIGHT_FRACTION * np.percentile(strength, 90)
    u, v = u[keep], v[keep]
    hull = cv2.convexHull(np.asarray(outline_px, np.float32))
    inside = np.array([cv2.pointPolygonTest(hull, (float(a), float(b)), False) > 0 for a, b in zip(u, v)],
                      bool)
    return np.column_stack([u[inside], v[inside].astype(np.float64)]) if len(u) else np.zeros((0, 2))


def uniform_print(off_grey: np.ndarray, u: np.ndarray, v: np.ndarray, *, half_px: int = 4,
                  max_step: float = UNIFORM_STEP) -> np.ndarray:
    """(N,) bool: the print under the stripe at (u, v) is uniform (no square edge within +-half_px).

    The stripe's light is scaled by the print's reflectance, so where a black-white edge runs
    through the stripe its profile is lopsided and its centre moves (up to 2 px on our renders);
    those rows are left out. Uniform: the laser-off grey level's range over the window is at most
    ``max_step`` of its maximum.
    """
    h, w = off_grey.shape
    cols = np.clip(np.rint(u).astype(np.int64)[:, None] + np.arange(-half_px, half_px + 1), 0, w - 1)
    win = off_grey[np.asarray(v, np.int64)[:, None], cols].astype(np.float32)
    hi = win.max(axis=1)
    return (hi - win.min(axis=1)) <= max_step * np.maximum(hi, 1.0)


def undistort_rays(pixels: np.ndarray, camera_matrix, distortion) -> np.ndarray:
    """(N, 3) float64 rays (x, y, 1) of distorted pixels, iterated to convergence."""
    pixels = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
    if not len(pixels):
        return np.zeros((0, 3))
    xy = cv2.undistortPoints(pixels, np.asarray(camera_matrix, np.float64),
                             np.asarray(distortion, np.float64), criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
    return np.column_stack([xy, np.ones(len(xy))])


def lift_to_board(rays: np.ndarray, rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points where the rays cut the board's plane (pose X = R X_b + t)."""
    normal = np.asarray(rot)[:, 2]
    s = (normal @ np.asarray(t)) / (rays @ normal)
    return rays * s[:, None]


def _plane_through(points: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares plane: (unit normal, d, singular values of the centred points)."""
    centre = points.mean(axis=0)
    _, sv, vt = np.linalg.svd(points - centre, full_matrices=False)
    n = vt[2]
    return n, float(n @ centre), sv


def fit_plane(points: np.ndarray, *, threshold_m: float = RANSAC_THRESHOLD_M, iterations: int = 500,
              seed: int = 0, where: str = "laser/") -> PlaneFit:
    """Robust plane through (N, 3) points: RANSAC, then least squares on the inliers.

    Raises:
        InputError: too few points, or points that do not constrain a plane (all on one line:
            the laser poses are all alike), naming ``where``.
    """
    points = np.asarray(points, np.float64)
    if len(points) < 10:
        raise InputError(f"only {len(points)} laser point(s) on the board; the stripe must cross "
                         "the board in the laser views", path=where)
    _, _, sv = _plane_through(points)
    spread = sv[1] / np.sqrt(len(points))
    if spread < MIN_SPREAD_M:
        raise InputError(f"the laser poses are all alike: the stripe points lie on one line "
                         f"(spread {spread * 1000:.1f} mm off it), so the plane is not constrained; "
                         "move and tilt the board between laser views", path=where)
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(iterations):
        sample = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(sample[1] - sample[0], sample[2] - sample[0])
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        inliers = np.abs(points @ n - n @ sample[0]) < threshold_m
        if best is None or inliers.sum() > best.sum():
            best = inliers
    n, d, _ = _plane_through(points[best])
    for _ in range(3):  # refit: the inliers of the least-squares plane
        inliers = np.abs(points @ n - d) < threshold_m
        n, d, _ = _plane_through(points[inliers])
    if d < 0:
        n, d = -n, -d
    resid = points[inliers] @ n - d
    return PlaneFit(np.array([*n, d]), float(np.sqrt(np.mean(resid ** 2))), int(inliers.sum()),
                    int((~inliers).sum()))
