"""The laser plane from board views with the laser on (and off, where a twin exists).

Per view: the board's plane from its pose (solvePnP with the intrinsics just found). The stripe's
sub-pixel centre per row, on the board's flat panel (its print and a white margin past it):

- with a laser-off twin, by lvlgpu's own laser detector (rangefinder/laser.py) on the difference
  of the two (the board's print cancels), kept where the print under it is uniform
  (:func:`uniform_print`) and the stripe bright (on black squares it is a tenth as strong);
- without one, in the laser-on view alone (:func:`stripe_on_panel`: a saturated stripe's white
  core, its coloured rim), kept where the print under it is white by the board's own layout at
  its pose (:func:`on_white_print`).

Those pixels undistorted (the step Horus leaves out) to rays, and the rays cut with the board
plane. All views pooled, the plane is fitted robustly: RANSAC on three-point planes, then least
squares (the smallest principal axis) on the inliers; what is off the sheet is rejected.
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
MIN_SPREAD_M = 0.005         # the points must span a plane, not a line: RMS off their best line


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

    if dark_exposure(on_rgb, off_rgb):  # only the stripe shows: nothing to take away
        diff = np.ascontiguousarray(on_rgb)
    else:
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


DARK_FRACTION = 0.25   # a laser view this much darker than its twin is a dark exposure


def dark_exposure(on_rgb: np.ndarray, off_rgb: np.ndarray) -> bool:
    """The laser-on view is a dark exposure (FabScan's: only the stripe shows), its median grey a
    fraction of its lit twin's. The difference of the two would then take the lit board away from
    the stripe (a stripe of 255 on a board lit to 200 leaves 55); the view is used as it is."""
    grey_on = cv2.cvtColor(np.ascontiguousarray(on_rgb[::4, ::4]), cv2.COLOR_RGB2GRAY)
    grey_off = cv2.cvtColor(np.ascontiguousarray(off_rgb[::4, ::4]), cv2.COLOR_RGB2GRAY)
    return float(np.median(grey_on)) < DARK_FRACTION * max(float(np.median(grey_off)), 1.0)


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


# -- laser-on views without a twin -----------------------------------------------------------------

MIN_CONTRAST_DN = 20.0       # the stripe's peak over the panel's level in its row
MIN_COLOUR_DN = 12.0         # the laser's channel over the others somewhere across the stripe
PRINT_WINDOW_PX = 4          # the print under the stripe must be white this far either side


def stripe_on_panel(on_rgb: np.ndarray, panel: np.ndarray, *, color: str = "green",
                    max_width_px: int | None = None) -> tuple[np.ndarray, dict]:
    """(N, 2) float64 sub-pixel stripe centres (u, v), one per row, found on the board's flat
    panel in a laser-on view alone (no laser-off twin), and counts of the rows left out.

    A real stripe on white paper clips: its core is white (every channel at 255, so a colour
    excess is negative exactly where the laser is strongest) inside a glow. So the stripe is
    looked for in the laser's own channel, as the row's brightest narrow peak on the panel: the
    run of pixels above half-way between the row's level (its median on the panel) and the peak,
    at most ``max_width_px`` wide, wholly on the panel, ``MIN_CONTRAST_DN`` above the level, with
    the laser's colour standing out (``MIN_COLOUR_DN``) somewhere across it or in its glow (the
    rim of a white core is coloured). The centre is the run's centre of mass above half-way: the
    middle of a clipped plateau, the peak of an unclipped one.

    Args:
        panel: (H, W) bool, the board's flat panel (print and margin) in the image.
    """
    rgb = np.ascontiguousarray(on_rgb)
    h, w = panel.shape
    li = {"red": 0, "green": 1}[color]
    lum = rgb[..., li].astype(np.float32)
    other = np.maximum(rgb[..., (li + 1) % 3], rgb[..., (li + 2) % 3]).astype(np.float32)
    max_w = int(max_width_px or max(8, w // 50))
    inner = cv2.erode(panel.astype(np.uint8), np.ones((1, 3), np.uint8)) > 0
    masked = np.where(inner, lum, np.nan)
    rows = np.flatnonzero(inner.any(axis=1))
    counts = {"rows_on_panel": int(len(rows)), "no_stripe": 0, "too_wide": 0, "off_panel_edge": 0}
    if not len(rows):
        return np.zeros((0, 2)), counts
    level = np.nanmedian(masked[rows], axis=1)
    out = []
    for r, lvl in zip(rows, level):
        row = masked[r]
        c = int(np.nanargmax(row))
        peak = row[c]
        if not peak - lvl >= MIN_CONTRAST_DN:
            counts["no_stripe"] += 1
            continue
        half = (peak + lvl) / 2.0
        above = np.nan_to_num(row, nan=-1.0) >= half
        left = c
        while left > 0 and above[left - 1]:
            left -= 1
        right = c
        while right < w - 1 and above[right + 1]:
            right += 1
        if right - left + 1 > max_w:
            counts["too_wide"] += 1
            continue
        if not (inner[r, max(left - 1, 0)] and inner[r, min(right + 1, w - 1)]):
            counts["off_panel_edge"] += 1  # cut by the panel's edge: the profile is lopsided
            continue
        lo, hi = max(left - 3, 0), min(right + 4, w)
        if not (lum[r, lo:hi] - other[r, lo:hi]).max() >= MIN_COLOUR_DN:
            counts["no_stripe"] += 1      # bright but not the laser's colour: a glint
            continue
        cols = np.arange(left, right + 1)
        wgt = row[left:right + 1] - half
        out.append((float((cols * wgt).sum() / wgt.sum()) if wgt.sum() > 0 else float(c), float(r)))
    return (np.array(out, np.float64) if out else np.zeros((0, 2))), counts


def on_white_print(pixels: np.ndarray, texture, rot, t, camera_matrix, distortion, *,
                   half_px: int = PRINT_WINDOW_PX) -> np.ndarray:
    """(N,) bool: the board's print is white under the stripe pixel and ``half_px`` either side
    along its row, by the board's own layout at its pose (no laser-off twin needed).

    On black squares a real stripe all but vanishes, and where a black-white edge runs through
    it its profile is lopsided (the centre moves by up to 2 px); those rows are left out.

    Args:
        texture: (image (H, W) float in [0, 1], pixels per metre, board-frame (x, y) of its
            top-left corner), the print; points outside it (the margin beyond) count as white.
    """
    if not len(pixels):
        return np.zeros(0, bool)
    img, ppm, (x0, y0) = texture
    offs = np.arange(-half_px, half_px + 1, dtype=np.float64)
    around = np.repeat(pixels, len(offs), axis=0)
    around[:, 0] += np.tile(offs, len(pixels))
    pts = lift_to_board(undistort_rays(around, camera_matrix, distortion), rot, t)
    board_xy = (pts - np.asarray(t)) @ np.asarray(rot)[:, :2]
    col = np.floor((board_xy[:, 0] - x0) * ppm).astype(np.int64)
    row = np.floor((board_xy[:, 1] - y0) * ppm).astype(np.int64)
    inside = (col >= 0) & (col < img.shape[1]) & (row >= 0) & (row < img.shape[0])
    white = np.ones(len(around), bool)
    white[inside] = img[row[inside], col[inside]] > 0.5
    return white.reshape(len(pixels), len(offs)).all(axis=1)


def panel_mask(size: tuple[int, int], outline_px: np.ndarray) -> np.ndarray:
    """(H, W) bool: inside the polygon ``outline_px`` (the board's sheet, projected)."""
    w, h = size
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round(np.asarray(outline_px) * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return mask > 0


def board_plane(rot, t) -> np.ndarray:
    """[n, d] of the board's plane at a pose (n . X = d, d >= 0), camera frame."""
    n = np.asarray(rot)[:, 2]
    d = float(n @ np.asarray(t))
    return np.array([*(-n if d < 0 else n), abs(d)])


def one_plane_only(planes: list[np.ndarray], *, angle_deg: float = 2.0, offset_m: float = 0.005) -> bool:
    """The boards of all laser views lie on one plane (within the tolerances): the stripe points
    then lie on one line and do not constrain the laser plane."""
    p0 = planes[0]
    return all(np.degrees(np.arccos(min(1.0, abs(float(p[:3] @ p0[:3]))))) < angle_deg
               and abs(p[3] - p0[3]) < offset_m for p in planes[1:])
