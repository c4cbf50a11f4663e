"""Plane polygons: rings of cell corners -> simplified rings -> triangles -> space.

Two ways to turn an element into a polygon mesh, both in continuous image coordinates (x, y),
cell edges at integers (cell (row r, col c) covers [c, c+1] x [r, r+1]):

* ``edges`` (default): the cell-edge rings of :func:`lvlgpu.planes.trace.trace_cell_edges`
  (collinear corners dropped, which is exact), further simplified by Douglas-Peucker only while
  the polygon's area changes by less than ``max_area_change`` (1 %), then triangulated with
  holes by mapbox-earcut. Its area equals the element's area.
* ``strips``: the level-image paper's column strips: the image is cut into strips ``strip_px``
  columns wide; in each strip a row is filled when at least half of the strip's cells in it are
  occupied, and each run of filled rows becomes one rectangle (two triangles). Runs one cell long
  (1-px parts) are skipped.

:func:`to_space` maps image coordinates onto the element's fitted plane in the input cloud's
coordinates, through :meth:`LevelImage.cell_corner_to_space` (eq. 9-10, R(h, v) undone).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import mapbox_earcut
import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.planes.trace import ring_area, trace_cell_edges

POLYGON_METHODS = ("edges", "strips")


@dataclass(frozen=True)
class PlaneMesh:
    """A plane's polygon mesh in image coordinates.

    Attributes:
        rings: outer ring then holes, each (M, 2) float64 (x, y) image coordinates.
        vertices: (V, 2) float64 image coordinates of the mesh vertices.
        triangles: (T, 3) int64 vertex indices, counter-clockwise in (x, y).
        method: "edges" or "strips".
    """

    rings: list[np.ndarray]
    vertices: np.ndarray
    triangles: np.ndarray
    method: str

    @property
    def area(self) -> float:
        """Total triangle area in cells (qD^2 units)."""
        return float(triangle_areas_2d(self.vertices, self.triangles).sum())


def triangle_areas_2d(vertices, triangles) -> np.ndarray:
    """Signed areas of 2-D triangles, (T,) float64 (positive counter-clockwise)."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def simplify_rings(rings, *, max_area_change: float = 0.01, max_epsilon: float = 1.0) -> list[np.ndarray]:
    """Douglas-Peucker simplification of a polygon's rings while its area stays within bounds.

    Args:
        rings: outer ring then holes, (M, 2) coordinates in cells.
        max_area_change: largest accepted |area change| / area (0.01 = 1 %).
        max_epsilon: largest Douglas-Peucker tolerance tried, in cells.

    Returns:
        The simplified rings (float64), each with at least 3 vertices and its orientation kept;
        the input rings where no tolerance passes.
    """
    if not 0 <= max_area_change < 1:
        raise InputError(f"must be in [0, 1), got {max_area_change!r}", key="max_area_change")
    rings = [np.asarray(r, np.float64) for r in rings]
    area0 = sum(ring_area(r) for r in rings)
    best = rings
    for eps in (0.25, 0.5, 0.75, 1.0, 1.5, 2.0):
        if eps > max_epsilon:
            break
        cand = []
        for r in rings:
            s = cv2.approxPolyDP(r.astype(np.float32).reshape(-1, 1, 2), eps, True).reshape(-1, 2)
            if len(s) < 3 or np.sign(ring_area(s)) != np.sign(ring_area(r)):
                s = r
            cand.append(s.astype(np.float64))
        area = sum(ring_area(r) for r in cand)
        if area0 <= 0 or abs(area - area0) > max_area_change * area0:
            break
        best = cand
    return best


def triangulate_rings(rings) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a polygon with holes (mapbox-earcut).

    Args:
        rings: outer ring then holes, (M, 2) float coordinates, closed (last vertex not repeated).

    Returns:
        vertices: (V, 2) float64, the rings' vertices concatenated.
        triangles: (T, 3) int64, counter-clockwise.
    """
    rings = [np.asarray(r, np.float64).reshape(-1, 2) for r in rings]
    if not rings or len(rings[0]) < 3:
        return np.zeros((0, 2)), np.zeros((0, 3), np.int64)
    verts = np.concatenate(rings)
    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    tri = mapbox_earcut.triangulate_float64(verts, ends).astype(np.int64).reshape(-1, 3)
    flip = triangle_areas_2d(verts, tri) < 0
    tri[flip] = tri[flip][:, ::-1]
    return verts, tri


def edge_mesh(mask, *, simplify: bool = True, max_area_change: float = 0.01) -> PlaneMesh:
    """The ``edges`` polygon of one element: cell-edge rings, simplified, triangulated.

    Args:
        mask: (H, W) bool holding one 8-connected element.
        simplify: apply :func:`simplify_rings`.
        max_area_change: its area bound.
    """
    rings = [r.astype(np.float64) for r in trace_cell_edges(mask)]
    if simplify:
        rings = simplify_rings(rings, max_area_change=max_area_change)
    verts, tri = triangulate_rings(rings)
    area = float(triangle_areas_2d(verts, tri).sum())
    target = sum(ring_area(r) for r in rings)
    if simplify and abs(area - target) > 1e-6 * max(target, 1.0):
        # Douglas-Peucker made a ring touch itself and earcut lost area: keep the exact rings
        return edge_mesh(mask, simplify=False)
    return PlaneMesh(rings, verts, tri, "edges")


def strip_mesh(mask, *, strip_px: int = 1) -> PlaneMesh:
    """The paper's column-strip polygons of one element (``--polygons strips``).

    Args:
        mask: (H, W) bool.
        strip_px: strip width nS in cells.

    Returns:
        A mesh of rectangles, one per run of filled rows in each strip (runs of one row are
        skipped); ``rings`` holds each rectangle as a ring.
    """
    mask = np.asarray(mask, bool)
    if isinstance(strip_px, bool) or not isinstance(strip_px, (int, np.integer)) or strip_px < 1:
        raise InputError(f"must be a whole number >= 1, got {strip_px!r}", key="strip_px")
    h, w = mask.shape
    n_strips = -(-w // strip_px)
    padded = np.zeros((h, n_strips * strip_px), bool)
    padded[:, :w] = mask
    per_strip = padded.reshape(h, n_strips, strip_px).sum(axis=2)
    widths = np.minimum(strip_px, w - np.arange(n_strips) * strip_px)
    filled = per_strip * 2 >= widths[None, :]
    filled &= per_strip > 0
    # runs of filled rows per strip, vectorised over strips
    f = np.pad(filled, ((1, 1), (0, 0))).astype(np.int8)
    d = np.diff(f, axis=0)
    # nonzero on the transpose orders by strip, then row, so the starts and ends of runs pair up
    run_strip, y0 = np.nonzero(d.T == 1)
    y1 = np.nonzero(d.T == -1)[1]
    keep = (y1 - y0) >= 2
    run_strip, y0, y1 = run_strip[keep], y0[keep], y1[keep]
    x0 = run_strip * strip_px
    x1 = np.minimum(x0 + strip_px, w)
    quads = np.stack([np.stack([x0, y0], 1), np.stack([x1, y0], 1), np.stack([x1, y1], 1),
                      np.stack([x0, y1], 1)], 1).astype(np.float64)
    verts = quads.reshape(-1, 2)
    base = 4 * np.arange(len(quads))[:, None]
    tri = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]]).astype(np.int64)
    return PlaneMesh(list(quads), verts, tri, "strips")


def plane_mesh(mask, *, method: str = "edges", strip_px: int = 1,
               max_area_change: float = 0.01) -> PlaneMesh:
    """:func:`edge_mesh` or :func:`strip_mesh` by name."""
    if method == "edges":
        return edge_mesh(mask, max_area_change=max_area_change)
    if method == "strips":
        return strip_mesh(mask, strip_px=strip_px)
    raise InputError(f"must be edges or strips, got {method!r}", key="--polygons")


def to_space(xy, level_image, *, normal=None, offset_m=None) -> np.ndarray:
    """Image coordinates to points in the input cloud's coordinates, on the element's plane.

    Args:
        xy: (M, 2) image coordinates (x, y), cells.
        level_image: the element's :class:`lvlgpu.levels.LevelImage` (origin, qD, axes, R).
        normal, offset_m: the fitted plane ``normal . p = offset_m``; the points are moved along
            the scanning axis onto it. Without them the points lie at the level's centre.

    Returns:
        (M, 3) float64 metres.
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    p = level_image.cell_corner_to_space(xy[:, 0], xy[:, 1])
    if normal is None:
        return p
    normal = np.asarray(normal, np.float64)
    # the scanning axis in input coordinates: p = R^T q, so the axis is row `axis` of R
    axis_dir = level_image.rotation[{"x": 0, "y": 1, "z": 2}[level_image.axis]]
    denom = float(normal @ axis_dir)
    if abs(denom) < 1e-6:
        raise InputError("the plane is parallel to its scanning axis", key="normal")
    t = (float(offset_m) - p @ normal) / denom
    return p + t[:, None] * axis_dir[None, :]


def triangle_areas_3d(vertices, triangles) -> np.ndarray:
    """Areas of 3-D triangles, (T,) float64 m^2."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    return 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
