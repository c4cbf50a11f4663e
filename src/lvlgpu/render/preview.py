"""Preview pictures: a software render of a cloud and its plane polygons (numpy + OpenCV, no GUI).

The view is orthographic and oblique (azimuth / elevation about the scene's centre). Points are
splatted with a z-buffer (the nearest point wins each pixel, drawn as a small square); plane
polygons are filled semi-transparently back to front and outlined, holes left open.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from lvlgpu.backend import finite_rows
from lvlgpu.errors import InputError

#: distinct plane colours (RGB), cycled.
PALETTE = np.array([(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                    (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207), (127, 127, 127)],
                   np.uint8)


def plane_color(i: int) -> tuple[int, int, int]:
    """The i-th palette colour, RGB."""
    return tuple(int(v) for v in PALETTE[i % len(PALETTE)])


def _view_matrix(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Rows: screen right, screen up, towards the viewer (camera looks along -row 2)."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    toward = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    right = np.cross([0.0, 0.0, 1.0], toward)
    right /= np.linalg.norm(right)
    up = np.cross(toward, right)
    return np.stack([right, up, toward])


class _Camera:
    def __init__(self, lo, hi, size, azimuth_deg, elevation_deg, up_vector=None):
        self.r = _view_matrix(azimuth_deg, elevation_deg)
        if up_vector is not None:  # the cloud's own up (a tilted cloud): rotate z onto it
            up = np.asarray(up_vector, np.float64)
            up /= np.linalg.norm(up)
            self.r = self.r @ _align(up)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self.centre = (lo + hi) / 2
        s = (corners - self.centre) @ self.r.T
        w, h = size
        span = max((s[:, 0].max() - s[:, 0].min()) / (w * 0.9), (s[:, 1].max() - s[:, 1].min()) / (h * 0.9), 1e-9)
        self.scale = 1.0 / span
        self.size = size
        self.mid = np.array([(s[:, 0].max() + s[:, 0].min()) / 2, (s[:, 1].max() + s[:, 1].min()) / 2])

    def project(self, p):
        s = (np.asarray(p, np.float64) - self.centre) @ self.r.T
        u = (s[:, 0] - self.mid[0]) * self.scale + self.size[0] / 2
        v = self.size[1] / 2 - (s[:, 1] - self.mid[1]) * self.scale
        return np.stack([u, v], 1), s[:, 2]


def _align(up: np.ndarray) -> np.ndarray:
    """Rotation taking ``up`` to +z (so a tilted cloud is drawn upright)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(up, z)
    c = float(up @ z)
    if np.linalg.norm(v) < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _splat(img, uv, depth, colors, radius):
    """Each point as a (2 radius + 1)-px square; the nearest point's square wins each pixel.

    A z-buffer by ranks: the points sorted far to near, each pixel centre keeps the nearest rank
    landing on it (the last write of an ascending order), and a grey dilation by the square gives
    every pixel the nearest rank whose square covers it (one write and one dilation, not one write
    per offset). Squares reaching past the border are clipped there."""
    h, w = img.shape[:2]
    order = np.argsort(depth, kind="stable")  # far first (depth grows towards the viewer)
    ui = np.rint(uv[order, 0]).astype(np.int64)
    vi = np.rint(uv[order, 1]).astype(np.int64)
    rank = np.arange(len(order), dtype=np.float32)  # exact in float32 below 2**24 points
    pad = radius  # centres just outside the image still cover its border pixels
    ok = (ui >= -pad) & (ui < w + pad) & (vi >= -pad) & (vi < h + pad)
    zbuf = np.full((h + 2 * pad, w + 2 * pad), -1.0, np.float32)
    zbuf[vi[ok] + pad, ui[ok] + pad] = rank[ok]
    if radius:
        zbuf = cv2.dilate(zbuf, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8),
                          borderType=cv2.BORDER_CONSTANT, borderValue=-1.0)
    ranks = zbuf[pad:pad + h, pad:pad + w].astype(np.int64)
    hit = ranks >= 0
    ranks[~hit] = len(order)  # a spare row of the colour table (a gather is faster than a masked write)
    table = np.concatenate([np.asarray(colors, np.uint8)[order], np.zeros((1, 3), np.uint8)])
    np.copyto(img, np.take(table, ranks, axis=0), where=hit[..., None])


def render_preview(points=None, colors=None, planes=(), *, size=(960, 720), azimuth_deg=-60.0,
                   elevation_deg=50.0, max_points=200_000, panels: int = 2, up_vector=None,
                   background=(250, 250, 250), alpha: float = 0.45, seed: int = 0,
                   cutaway: float = 0.85) -> np.ndarray:
    """Render the cloud and plane polygons.

    Args:
        points: (N, 3) metres, or None.
        colors: (N, 3) uint8 RGB, or None (grey).
        planes: sequence of (rings, color): rings as a list of (M, 3) arrays (outer ring first,
            then holes), color an RGB triple.
        size: (width, height) of one panel, pixels.
        azimuth_deg, elevation_deg: viewing direction, degrees (from the scene's centre).
        max_points: points drawn (an even random subsample).
        panels: 2 = cloud on the left, planes over a faint cloud on the right; 1 = planes over
            the cloud in one picture.
        up_vector: the scene's up direction (default +z).
        background: RGB.
        alpha: opacity of the plane fills.
        seed: seed of the subsample.
        cutaway: points higher than this fraction of the scene's height are left out and planes
            entirely above it are only outlined, so a room is seen from above without its ceiling
            (1 draws everything).

    Returns:
        (height, panels * width + 4 * (panels - 1), 3) uint8 RGB (a 4-px gap between panels).
    """
    if panels not in (1, 2):
        raise InputError(f"must be 1 or 2, got {panels!r}", key="panels")
    w, h = int(size[0]), int(size[1])
    pts = None if points is None else np.asarray(points).reshape(-1, 3)
    if pts is not None:
        ok = finite_rows(pts)
        cols = (np.full((len(pts), 3), 110, np.uint8) if colors is None else np.asarray(colors, np.uint8))
        if not ok.all():
            pts, cols = pts[ok], cols[ok]
        if len(pts) > max_points:
            sel = np.random.default_rng(seed).choice(len(pts), max_points, replace=False)
            pts, cols = pts[sel], cols[sel]
        pts = pts.astype(np.float64)  # the drawn subsample only, not the whole cloud
    ring_pts = [np.concatenate(r) for r, _ in planes if len(r)]
    allp = [a for a in ([pts] if pts is not None and len(pts) else []) + ring_pts]
    if not allp:
        return np.full((h, w * panels, 3), background, np.uint8)
    stack = np.concatenate(allp)
    lo, hi = np.percentile(stack, [0.5, 99.5], axis=0)
    if ring_pts:
        rp = np.concatenate(ring_pts)
        lo, hi = np.minimum(lo, rp.min(0)), np.maximum(hi, rp.max(0))
    cam = _Camera(lo, hi, (w, h), azimuth_deg, elevation_deg, up_vector)
    up = np.array([0.0, 0.0, 1.0]) if up_vector is None else np.asarray(up_vector, np.float64)
    up = up / np.linalg.norm(up)
    h_lo, h_hi = np.percentile(stack @ up, [0.5, 99.5])
    cut = h_lo + cutaway * (h_hi - h_lo)
    if pts is not None and cutaway < 1:
        low = pts @ up <= cut
        pts, cols = pts[low], cols[low]
    radius = 1 if w >= 600 else 0

    def cloud_layer():
        img = np.full((h, w, 3), background, np.uint8)
        if pts is not None and len(pts):
            uv, depth = cam.project(pts)
            _splat(img, uv, depth, cols, radius)
        return img

    def faded(img, fade: float):
        # every drawn pixel holds one point's colour, so fading the picture equals fading the points
        bg = np.asarray(background, np.float32)
        return (img.astype(np.float32) * (1 - fade) + bg * fade).astype(np.uint8)

    def planes_layer(img):
        order = []
        for k, (rings, color) in enumerate(planes):
            if not len(rings):
                continue
            uv, depth = cam.project(np.concatenate(rings))
            order.append((float(depth.mean()), k))
        out = img.astype(np.float32)
        for _, k in sorted(order):  # far (small depth toward viewer) first
            rings, color = planes[k]
            polys = [np.rint(cam.project(r)[0] * 4).astype(np.int32) for r in rings]
            fill = np.zeros((h, w), np.uint8)
            cv2.fillPoly(fill, polys, 255, lineType=cv2.LINE_AA, shift=2)
            edge = np.zeros((h, w), np.uint8)
            cv2.polylines(edge, polys, True, 255, 2, lineType=cv2.LINE_AA, shift=2)
            rows, cols_ = np.nonzero(fill | edge)
            if rows.size == 0:
                continue
            box = (slice(rows.min(), rows.max() + 1), slice(cols_.min(), cols_.max() + 1))  # blend there only
            above = cutaway < 1 and float(min((r @ up).min() for r in rings)) > cut
            a = (fill[box].astype(np.float32) / 255.0 * (0.0 if above else alpha))[..., None]
            rgb = np.asarray(color, np.float32)[None, None, :]
            part = out[box] * (1 - a) + rgb * a
            e = (edge[box].astype(np.float32) / 255.0)[..., None]
            out[box] = part * (1 - e) + rgb * 0.55 * e
        return np.clip(out, 0, 255).astype(np.uint8)

    left = cloud_layer()
    if panels == 1:
        return planes_layer(left)
    right = planes_layer(faded(left, 0.75))
    gap = np.full((h, 4, 3), 200, np.uint8)
    return np.concatenate([left, gap, right], axis=1)
