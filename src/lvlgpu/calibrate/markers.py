"""Loose ArUco markers: the ``--markers DICT:SIDE_M`` spec, their detection and their poses.

Markers of one size lie anywhere (on a turntable, on a wall in front of a head), in no known
layout; each is tracked on its own through the axis views by its id. Detection is OpenCV's
``cv2.aruco.ArucoDetector`` (OpenCV >= 4.7; the free ``cv2.aruco.detectMarkers`` function was
removed then) on the image enlarged twice with parameters for small markers, with sub-pixel
corner refinement; a marker's pose is ``cv2.solvePnPGeneric`` with
``SOLVEPNP_IPPE_SQUARE``, which returns both poses a square allows (a square seen obliquely has a
mirror pose with nearly the same reprojection error); both are kept, and the axis fit picks the
one that agrees with the marker's other views (:mod:`lvlgpu.calibrate.turntable`).

Marker frame (IPPE_SQUARE's): the centre at the origin, x right, y up in the printed marker, z out
of the print towards the viewer; corners in ArUco's order (top-left, top-right, bottom-right,
bottom-left).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.errors import InputError

FLAG = "--markers"


@dataclass(frozen=True)
class MarkerSpec:
    """Loose markers: ArUco dictionary name (``DICT_4X4_50``) and printed side (metres)."""

    dictionary: str
    side_m: float

    def object_points(self) -> np.ndarray:
        """(4, 3) float64 marker-frame corners in ArUco's order (IPPE_SQUARE's layout)."""
        h = self.side_m / 2.0
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])

    def aruco_dictionary(self):
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def text(self) -> str:
        return f"{self.dictionary}:{self.side_m:g}"


def dictionary_name(text: str, *, key: str = FLAG) -> str:
    """``DICT_4X4_50`` from ``DICT_4X4_50`` or ``4x4_50``; InputError naming ``key`` if unknown."""
    want = str(text).strip().upper()
    want = want if want.startswith("DICT_") else f"DICT_{want}"
    names = {n.upper(): n for n in dir(cv2.aruco)
             if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int)}
    if want in names:
        return names[want]
    raise InputError(f"unknown ArUco dictionary {text!r} (e.g. DICT_4X4_50, 5X5_100, APRILTAG_36h11)",
                     key=key)


def parse_markers(spec: str) -> MarkerSpec:
    """Parse ``--markers DICT:SIDE_M`` (e.g. ``DICT_4X4_50:0.03``); InputError naming the flag."""
    text = str(spec).strip()
    parts = text.split(":")
    if len(parts) != 2 or not parts[0] or not parts[1]:
        raise InputError(f"cannot parse {text!r}; expected DICT:SIDE_M, e.g. DICT_4X4_50:0.03", key=FLAG)
    name = dictionary_name(parts[0])
    try:
        side = float(parts[1])
    except ValueError:
        raise InputError(f"SIDE_M must be the markers' side in metres, got {parts[1]!r} in {text!r}",
                         key=FLAG) from None
    if not (np.isfinite(side) and 0 < side < 2):
        raise InputError(f"SIDE_M must be > 0 and < 2 metres, got {parts[1]!r}", key=FLAG)
    return MarkerSpec(name, side)


UPSAMPLE = 2  # markers are searched in the image enlarged this much: a marker a few pixels across


def _detector(spec: MarkerSpec):
    """An ArucoDetector for small, oblique markers: the default parameters find markers of 25
    px and more; a hobby table's markers, 30 mm seen at 15-25 degrees, are 8-12 px tall. The
    image is searched enlarged (UPSAMPLE), with the shortest perimeter, corner distance and
    border distance lowered and eight pixels a cell for the bit sampling."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    params.minMarkerPerimeterRate = 0.01
    params.polygonalApproxAccuracyRate = 0.06
    params.minCornerDistanceRate = 0.02
    params.minDistanceToBorder = 1
    params.adaptiveThreshWinSizeMin = 3
    params.adaptiveThreshWinSizeMax = 33
    params.adaptiveThreshWinSizeStep = 4
    params.perspectiveRemovePixelPerCell = 8
    params.perspectiveRemoveIgnoredMarginPerCell = 0.25
    return cv2.aruco.ArucoDetector(spec.aruco_dictionary(), params)


def detect_markers(gray: np.ndarray, spec: MarkerSpec) -> dict[int, np.ndarray]:
    """{id: (4, 2) float64 corners} of the markers found in a (H, W) uint8 image.

    The search runs on the image enlarged UPSAMPLE times (cubic), the corners are mapped back
    (pixel centres at integers) and refined on the image itself (:func:`refine_marker_corners`).
    An id seen twice in one view (two prints of one marker) is ambiguous for tracking: both are
    left out.
    """
    gray = np.ascontiguousarray(gray)
    big = cv2.resize(gray, None, fx=UPSAMPLE, fy=UPSAMPLE, interpolation=cv2.INTER_CUBIC)
    corners, ids, _ = _detector(spec).detectMarkers(big)
    if ids is None:
        return {}
    ids = ids.reshape(-1).tolist()
    grey = gray.astype(np.float32)
    return {int(i): refine_marker_corners(
                grey, (np.asarray(c, np.float64).reshape(4, 2) + 0.5) / UPSAMPLE - 0.5)
            for i, c in zip(ids, corners) if ids.count(i) == 1}


def marker_centre(corners: np.ndarray, camera_matrix, distortion) -> np.ndarray:
    """(3,) unit ray of a marker's centre: where its diagonals cross, in undistorted normalised
    coordinates (a projective image of the square's centre, unlike the corners' mean)."""
    xy = cv2.undistortPoints(np.asarray(corners, np.float64).reshape(4, 1, 2),
                             np.asarray(camera_matrix, np.float64),
                             np.asarray(distortion, np.float64)).reshape(4, 2)
    p = np.column_stack([xy, np.ones(4)])
    x = np.cross(np.cross(p[0], p[2]), np.cross(p[1], p[3]))
    ray = x / x[2] if abs(x[2]) > 1e-12 else p.mean(axis=0)
    return ray / np.linalg.norm(ray)


def marker_size_px(corners: np.ndarray) -> float:
    """A marker's size in the image, pixels: the mean of its longer pair of opposite sides (an
    oblique marker's depth comes from the sides the view does not shorten)."""
    c = np.asarray(corners, np.float64)
    side = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    return float(max(side[0] + side[2], side[1] + side[3]) / 2.0)


def refine_marker_corners(grey: np.ndarray, corners: np.ndarray, *, iterations: int = 2) -> np.ndarray:
    """(4, 2) corners as the intersections of the marker's four border edges, each a line fitted
    to sub-pixel edge points along its middle 70 %.

    OpenCV's refinements are biased on small blurred markers (our renders of 25 mm markers at
    40 px: CORNER_REFINE_SUBPIX puts the corners 1.3 % inside, a depth error of 4 mm at 0.33 m;
    CORNER_REFINE_APRILTAG is off by half a pixel, the AprilTag library's pixel-centre
    convention, which OpenCV versions treat differently). An edge's gradient peak does not move
    under a symmetric blur, and a corner fitted from two lines does not see the rounded tip.
    Where an edge gives too few points the corner stays as found.
    """
    c = np.asarray(corners, np.float64).copy()
    h, w = grey.shape
    for _ in range(iterations):
        lines = []
        for i in range(4):
            a, b = c[i], c[(i + 1) % 4]
            length = float(np.linalg.norm(b - a))
            if length < 6:
                return np.asarray(corners, np.float64)
            along = (b - a) / length
            normal = np.array([-along[1], along[0]])
            if normal @ ((a + b) / 2 - c.mean(axis=0)) < 0:  # outwards: from the black border to the paper
                normal = -normal
            ts = np.linspace(0.15, 0.85, max(6, int(length * 0.7)))
            offs = np.linspace(-2.5, 2.5, 21)
            pts = a + np.outer(ts * length, along)
            grid = pts[:, None, :] + offs[None, :, None] * normal
            inside = ((grid[..., 0] >= 1) & (grid[..., 0] <= w - 2) & (grid[..., 1] >= 1)
                      & (grid[..., 1] <= h - 2)).all(axis=1)
            if inside.sum() < 4:
                return np.asarray(corners, np.float64)
            grid = grid[inside]
            prof = cv2.remap(grey, grid[..., 0].astype(np.float32), grid[..., 1].astype(np.float32),
                             cv2.INTER_LINEAR)
            grad = np.clip(np.gradient(prof.astype(np.float64), axis=1), 0.0, None)
            j = np.clip(grad.argmax(axis=1), 1, len(offs) - 2)
            r = np.arange(len(j))
            g0, g1, g2 = grad[r, j - 1], grad[r, j], grad[r, j + 1]
            den = g0 - 2 * g1 + g2
            frac = np.where(np.abs(den) > 1e-9, 0.5 * (g0 - g2) / np.where(np.abs(den) > 1e-9, den, 1.0), 0.0)
            off = offs[j] + np.clip(frac, -1, 1) * (offs[1] - offs[0])
            edge = pts[inside] + off[:, None] * normal
            centre = edge.mean(axis=0)
            _, _, vt = np.linalg.svd(edge - centre)
            lines.append((centre, vt[0]))
        new = []
        for i in range(4):  # corner i is where edge i-1 meets edge i
            (p1, d1), (p2, d2) = lines[i - 1], lines[i]
            m = np.column_stack([d1, -d2])
            if abs(np.linalg.det(m)) < 1e-6:
                return np.asarray(corners, np.float64)
            s_ = np.linalg.solve(m, p2 - p1)
            new.append(p1 + s_[0] * d1)
        new = np.array(new)
        if np.abs(new - c).max() > 3.0:  # not the marker's border: keep the detector's corners
            return np.asarray(corners, np.float64)
        c = new
    return c


def marker_poses(corners: np.ndarray, spec: MarkerSpec, camera_matrix, distortion):
    """Both IPPE_SQUARE poses of one marker: [(R (3, 3), t (3,), RMS px)], best first."""
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        spec.object_points(), np.asarray(corners, np.float64).reshape(4, 1, 2),
        np.asarray(camera_matrix, np.float64), np.asarray(distortion, np.float64),
        flags=cv2.SOLVEPNP_IPPE_SQUARE)
    out = [(cv2.Rodrigues(r)[0], np.asarray(t, np.float64).reshape(3), float(np.ravel(e)[0]))
           for r, t, e in zip(rvecs, tvecs, errs)][:n]
    return sorted(out, key=lambda p: p[2])
