"""Plain baselines the bench measures our stages against, in the same run.

Each baseline does the same job the simple way: numpy and OpenCV, one frame (or one pair) at a
time, no batching, no backend layer.

- :func:`matchtemplate_shift`: OpenCV's ``matchTemplate(TM_CCOEFF_NORMED)`` per pair, in the
  same search window around the standard shift as ours, with a parabola sub-pixel peak.
- :func:`bincount_scatter_mean`: five plain ``np.bincount`` calls (count, depth, R, G, B).
- :func:`plain_laser`, :func:`plain_triangulate`, :func:`plain_colour` and :func:`plain_cloud_loop`:
  the per-frame loop (laser colour difference + row argmax, eq. 1-9, eq. 10 by ``cv2.remap``).
- :func:`decode_frame`: ``cv2.imread`` + BGR to RGB, frame decoding alone.
- :func:`open3d_planes`: Open3D's ``detect_planar_patches`` (None when Open3D does not import).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import cv2
import numpy as np

from lvlgpu.rangefinder.shift import MatchGeometry


def decode_frame(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file by ``cv2.imread`` alone (no checks)."""
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _parabola(l: float, c: float, r: float) -> float:
    den = l - 2.0 * c + r
    return float(np.clip(0.5 * (l - r) / den, -0.5, 0.5)) if den < 0 else 0.0


def matchtemplate_shift(grey_a: np.ndarray, grey_b: np.ndarray, geometry: MatchGeometry
                        ) -> tuple[float, float, float]:
    """Shift of one pair by OpenCV's windowed NCC.

    Args:
        grey_a, grey_b: (H, W) float32 grey frames; the template is cut from a.
        geometry: template and window placement (:func:`lvlgpu.rangefinder.shift.match_geometry`).

    Returns:
        (dx, dy, peak): the shift in pixels (parabola-refined peak) and the NCC at the peak.
    """
    g = geometry
    wy, wx, wh, ww = g.window
    tmpl = grey_a[g.ty:g.ty + g.th, g.tx:g.tx + g.tw]
    win = grey_b[wy:wy + wh, wx:wx + ww]
    surf = cv2.matchTemplate(win, tmpl, cv2.TM_CCOEFF_NORMED)
    _, peak, _, (ox, oy) = cv2.minMaxLoc(surf)
    oh, ow = surf.shape
    fx = _parabola(surf[oy, ox - 1], peak, surf[oy, ox + 1]) if 0 < ox < ow - 1 else 0.0
    fy = _parabola(surf[oy - 1, ox], peak, surf[oy + 1, ox]) if 0 < oy < oh - 1 else 0.0
    return g.ex - g.sx + ox + fx, oy - g.sy + fy, float(peak)


def bincount_scatter_mean(index: np.ndarray, depth: np.ndarray, colors: np.ndarray, size: int):
    """Per-cell count, mean depth and mean RGB by five np.bincount calls.

    Returns:
        count (S,) int64, depth (S,) float64 and color (S, 3) float64 means (NaN where empty).
    """
    count = np.bincount(index, minlength=size)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.bincount(index, weights=depth, minlength=size) / count
        rgb = np.stack([np.bincount(index, weights=colors[:, c], minlength=size) / count
                        for c in range(3)], axis=1)
    return count, d, rgb


def plain_laser(frame: np.ndarray, *, color: str = "green", min_strength: float = 25.0) -> np.ndarray:
    """Laser column per row of one frame: laser channel minus the brighter other, row argmax.

    Args:
        frame: (H, W, 3) uint8 RGB.
        color: "green" or "red".
        min_strength: smallest peak difference that counts.

    Returns:
        (H,) float32 sub-pixel column (3-point parabola), NaN where the peak is too weak.
    """
    li, (o1, o2) = (1, (0, 2)) if color == "green" else (0, (1, 2))
    score = cv2.subtract(frame[..., li], cv2.max(frame[..., o1], frame[..., o2]), dtype=cv2.CV_16S)
    h, w = score.shape
    c = np.argmax(score, axis=1)
    rows = np.arange(h)
    peak = score[rows, c].astype(np.float32)
    l = score[rows, np.clip(c - 1, 0, w - 1)].astype(np.float32)
    r = score[rows, np.clip(c + 1, 0, w - 1)].astype(np.float32)
    den = l - 2 * peak + r
    off = np.where(den < 0, 0.5 * (l - r) / np.where(den < 0, den, -1.0), 0.0)
    return np.where(peak >= min_strength, c + np.clip(off, -0.5, 0.5), np.nan).astype(np.float32)


def plain_triangulate(u: np.ndarray, phi: float, *, f_px: float, cx: float, cy: float,
                      baseline_m: float, position_m) -> np.ndarray:
    """Exact-geometry points of one frame's laser columns (CONVENTIONS.md), numpy.

    Args:
        u: (H,) laser column per row, NaN where none.
        phi: head angle, radians.

    Returns:
        (H, 3) float64 metres, NaN where no point.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        ppx = u.astype(np.float64) - cx
        depth = np.where(ppx > 0, baseline_m * f_px / ppx, np.nan)
    v = np.arange(len(u), dtype=np.float64)
    c, s = math.cos(phi), math.sin(phi)
    px, py, pz = position_m
    return np.stack([px - depth * c - baseline_m * s, py - depth * s + baseline_m * c,
                     pz + depth * (cy - v) / f_px], axis=1)


def plain_colour(next_frame: np.ndarray, u: np.ndarray, v: np.ndarray, dx: float) -> np.ndarray:
    """Eq. 10 by ``cv2.remap``: (N, 3) uint8 colours of frame k + 1 at (u + dx, v), bilinear."""
    mx = (u + dx).astype(np.float32).reshape(1, -1)
    my = v.astype(np.float32).reshape(1, -1)
    return cv2.remap(next_frame, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]


def plain_cloud_loop(get_frame: Callable[[int], np.ndarray], n_frames: int, *, angles: Sequence[float],
                     color: str, f_px: float, cx: float, cy: float, baseline_m: float, position_m,
                     geometry: MatchGeometry, next_index: Callable[[int], int] | None = None):
    """The plain per-frame loop: one frame at a time, decode (or fetch), laser, shift, points, colour.

    Args:
        get_frame: frame k as (H, W, 3) uint8 RGB (a decoder, or a lookup of frames in memory).
        n_frames: frames processed (0 .. n_frames - 1); each pairs with ``next_index(k)``
            (default k + 1).
        angles: head angle of each frame, radians.
        color, f_px, cx, cy, baseline_m, position_m: scanner (see :func:`plain_triangulate`).
        geometry: the matching window of the shift (as ours).

    Returns:
        points (N, 3) float32, colors (N, 3) uint8, u (n_frames, H) float32 laser columns,
        dx (n_frames,) float64 shifts.
    """
    next_index = next_index or (lambda k: k + 1)
    pts, cols, us, dxs = [], [], [], []
    cur = get_frame(0)
    for k in range(n_frames):
        nxt = get_frame(next_index(k))
        u = plain_laser(cur, color=color)
        ga = cv2.cvtColor(cur, cv2.COLOR_RGB2GRAY).astype(np.float32)
        gb = cv2.cvtColor(nxt, cv2.COLOR_RGB2GRAY).astype(np.float32)
        dx, _, _ = matchtemplate_shift(ga, gb, geometry)
        p = plain_triangulate(u, float(angles[k]), f_px=f_px, cx=cx, cy=cy, baseline_m=baseline_m,
                              position_m=position_m)
        ok = np.flatnonzero(np.isfinite(p[:, 0]))
        pts.append(p[ok].astype(np.float32))
        cols.append(plain_colour(nxt, u[ok], ok.astype(np.float32), dx))
        us.append(u)
        dxs.append(dx)
        cur = nxt
    return np.concatenate(pts), np.concatenate(cols), np.stack(us), np.asarray(dxs)


def open3d_planes(points: np.ndarray):
    """Open3D's plane detection (normals by 30-NN, then ``detect_planar_patches``).

    Returns:
        The list of patches, or None when Open3D does not import.
    """
    try:
        import open3d as o3d
    except Exception:  # noqa: BLE001 - any import failure (libusb, ABI) means no baseline
        return None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    return pc.detect_planar_patches()


def open3d_available() -> tuple[bool, str]:
    """(True, version) when Open3D imports, else (False, why)."""
    try:
        import open3d as o3d
    except Exception as exc:  # noqa: BLE001
        return False, f"{type(exc).__name__}: {exc}"
    return True, str(o3d.__version__)
