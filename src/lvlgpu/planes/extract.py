"""The planes pipeline: a cloud to planes with polygons, areas and level images.

Steps (the level-image paper's section 3, with the rotation search of the level path):

1. find R(h, v) that levels the dominant planes (:func:`lvlgpu.levels.find_rotation`);
2. scan levels along x, y and z of the levelled frame (histogram peaks = plane candidates);
3. rasterise each level into a level image (cell size qD);
4. label its elements (8-connected) after removing 1-cell-wide parts (strips of perpendicular
   surfaces crossing the slab), measure them, keep those with area > min_area;
5. fit a plane to each element's points (least squares, float64) in the input coordinates and
   keep it when its normal is within ``max_tilt_deg`` of the scanning axis;
6. drop duplicates (the same surface seen in two nearby slabs of one axis), keeping the element
   with more points;
7. trace the element's cell-edge rings and build its polygon mesh (edges or strips), mapped onto
   the fitted plane in space.

Everything here is host numpy except the level scanning and rasterisation, which run on the
chosen backend.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from lvlgpu.config import LevelSettings
from lvlgpu.errors import InputError
from lvlgpu.planes.elements import (Element, close_scan_gaps, coverage_mask, fill_small_holes, filter_elements, label_elements, measure_elements,
                                    remove_thin_parts)
from lvlgpu.planes.polygons import PlaneMesh, plane_mesh, to_space, triangle_areas_3d
from lvlgpu.planes.trace import trace_cell_edges

log = logging.getLogger(__name__)
_AXIS = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True, eq=False)
class Plane:
    """One reported plane.

    Attributes:
        record: the planes.json object (CONVENTIONS.md), boundary_m included.
        level: its :class:`lvlgpu.levels.LevelImage`.
        element: the measured :class:`Element` in that image.
        mesh: its polygon mesh in image coordinates.
        vertices_m: (V, 3) float64 mesh vertices in space (on the plane).
        triangles: (T, 3) int64, wound counter-clockwise about ``record["normal"]``.
        uv: (V, 2) float64 texture coordinates of the vertices in the level image, [0, 1].
    """

    record: dict
    level: object
    element: Element
    mesh: PlaneMesh
    vertices_m: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray

    @property
    def mesh_area_m2(self) -> float:
        """Total area of the mesh's triangles in space, m^2."""
        return float(triangle_areas_3d(self.vertices_m, self.triangles).sum())


@dataclass(frozen=True, eq=False)
class PlanesResult:
    """What :func:`extract_planes` found.

    Attributes:
        planes: the planes, largest first; ``planes[i].record["id"] == i``.
        rotation_deg: (h, v) of R(h, v), degrees.
        settings: the LevelSettings used.
        timings_s: seconds per stage.
        candidates: number of levels scanned.
    """

    planes: list[Plane]
    rotation_deg: tuple[float, float]
    settings: LevelSettings
    timings_s: dict = field(default_factory=dict)
    candidates: int = 0

    @property
    def records(self) -> list[dict]:
        return [p.record for p in self.planes]

    def to_json(self) -> dict:
        """The planes.json object."""
        return {"qd_m": self.settings.qd_m, "min_area_m2": self.settings.min_area_m2,
                "planes": self.records}


def _check_cloud(points, colors):
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"must have shape (N, 3), got {pts.shape}", key="points")
    keep = np.all(np.isfinite(pts), axis=1)
    cols = None
    if colors is not None:
        cols = np.asarray(colors)
        if cols.shape != pts.shape:
            raise InputError(f"must have shape {pts.shape}, got {cols.shape}", key="colors")
        if cols.dtype != np.uint8:
            cols = np.clip(np.rint(cols), 0, 255).astype(np.uint8)
    if not keep.all():
        pts = pts[keep]
        cols = None if cols is None else cols[keep]
    if len(pts) < 3:
        raise InputError(f"needs at least 3 finite points, got {len(pts)}", key="points")
    return pts, cols


def _overlap(a: "Plane", b: "Plane") -> float:
    """Fraction of the smaller plane's cells that the other covers, in a's image frame."""
    la, lb = a.level, b.level
    ea, eb = a.element, b.element
    ra, ca = np.nonzero(ea.mask)
    cb_rows, cb_cols = np.nonzero(eb.mask)
    # centres of b's cells in space, then into a's image
    pb = lb.cell_to_space(cb_cols + eb.bbox[1], cb_rows + eb.bbox[0], use_depth=False)
    cols, rows = la.space_to_cell(pb)
    occ = np.zeros((la.height_px, la.width_px), bool)
    occ[ra + ea.bbox[0], ca + ea.bbox[1]] = True
    inside = (rows >= 0) & (rows < la.height_px) & (cols >= 0) & (cols < la.width_px)
    hit = np.zeros(len(rows), bool)
    hit[inside] = occ[rows[inside], cols[inside]]
    return float(hit.sum()) / max(1, min(ea.cells, eb.cells))


def extract_planes(points, colors=None, *, settings: LevelSettings | None = None,
                   progress: Callable | None = None,
                   min_width_px: int = 2, max_tilt_deg: float = 10.0, strip_px: int = 1,
                   dedupe_m: float = 0.15, min_coverage: float = 0.5) -> PlanesResult:
    """Find the planes of a cloud.

    Args:
        points: (N, 3) float points, metres (non-finite rows are skipped).
        colors: optional (N, 3) uint8 RGB.
        settings: qD, min area, level step, slab thickness, polygon method, backend, device.
        progress: a tqdm-like factory, called as ``progress(total=L, desc="planes", unit="level")``
            (the same contract as :func:`lvlgpu.rangefinder.scan_to_cloud`).
        min_width_px: parts of the level images narrower than this (cells) are removed first.
        max_tilt_deg: an element's fitted normal must lie within this of its scanning axis.
        strip_px: strip width nS of ``--polygons strips``.
        dedupe_m: two planes of one axis closer than this that overlap are one plane.
        min_coverage: cells holding fewer than this fraction of their neighbours' points (cells
            the outline cuts) are left out of the elements (:func:`coverage_mask`); 0 keeps all.

    Returns:
        A :class:`PlanesResult`, planes sorted by area, largest first.
    """
    from lvlgpu.levels import IMAGE_AXES, find_levels, find_rotation

    settings = LevelSettings() if settings is None else settings
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pts, cols = _check_cloud(points, colors)
    t = time.perf_counter()
    rot = find_rotation(pts, backend=settings.backend, device=settings.device)
    rotation = (float(rot.h_deg), float(rot.v_deg))
    timings["rotation_s"] = time.perf_counter() - t
    log.debug("levelling rotation h %.3f v %.3f deg", *rotation)

    t = time.perf_counter()
    levels = []
    for axis in ("x", "y", "z"):
        levels += find_levels(pts, axis=axis, step_m=settings.level_step_m, rotation_deg=rotation,
                              backend=settings.backend, device=settings.device)
    timings["levels_s"] = time.perf_counter() - t

    from lvlgpu.backend import get_backend
    from lvlgpu.levels import LevelledCloud, rotation_matrix

    rmat = rotation_matrix(*rotation)
    bk = get_backend(settings.backend, settings.device)
    # the levelled coordinates once (not per level), on the backend; their host copies once per axis
    cloud = LevelledCloud(pts, cols, rotation_deg=rotation, backend=settings.backend, device=settings.device)
    host_coord: dict[str, np.ndarray] = {}

    def host(axis: str) -> np.ndarray:
        if axis not in host_coord:
            host_coord[axis] = bk.to_numpy(cloud.coordinate(axis))
        return host_coord[axis]

    t_img = t_elem = 0.0
    candidates: list[tuple[object, Element]] = []
    bar = progress(total=len(levels), desc="planes", unit="level") if progress is not None else None
    for lv in levels:
        if bar is not None:
            bar.update(1)
        # the automatic slab is the peak's own bins (at least two levels, which cover a plane's
        # noise either side of one level edge): no extra level on top, since a plane that
        # straddles an edge already spans two bins, and a margin beyond them only takes in the
        # points of the perpendicular surfaces at its outline (a wall's corner, a floor's foot),
        # which the element's cells share and its least-squares fit then counts as residual
        thickness = settings.thickness_m or max(lv.thickness_m, 2 * settings.level_step_m)
        t = time.perf_counter()
        keep = cloud.slab(lv.axis, lv.level_m, thickness)
        img = cloud.image(axis=lv.axis, level_m=lv.level_m, thickness_m=thickness, qd_m=settings.qd_m, slab=keep)
        t_img += time.perf_counter() - t
        if img.points == 0:
            continue
        t = time.perf_counter()
        covered = coverage_mask(img.count, min_fraction=min_coverage)
        # scan lines first: 1-cell lines with gaps between them would be removed as thin parts
        covered = close_scan_gaps(covered, max_gap_px=int(settings.max_gap_m / settings.qd_m))
        covered = fill_small_holes(covered, max_cells=int(settings.min_hole_m2 / settings.qd_m ** 2))
        mask = remove_thin_parts(covered, min_width_px=min_width_px)
        labels, n = label_elements(mask)
        if n == 0:
            t_elem += time.perf_counter() - t
            continue
        cell_area = settings.qd_m ** 2
        counts = np.bincount(labels.ravel(), minlength=n + 1)
        if not (counts[1:] * cell_area > settings.min_area_m2).any():
            t_elem += time.perf_counter() - t
            continue
        sel = bk.to_numpy(keep)  # the slab's indices (input order), its points and cells on the host
        slab = pts[sel]
        ia, ib = IMAGE_AXES[lv.axis]
        ci = np.floor((host(ia)[sel] - img.origin_m[0]) / img.qd_m).astype(np.int64)
        ri = np.floor((host(ib)[sel] - img.origin_m[1]) / img.qd_m).astype(np.int64)
        elems = measure_elements(labels, qd_m=settings.qd_m, point_cells=np.stack([ri, ci], 1),
                                 points=slab, colors=None if cols is None else cols[sel])
        axis_dir = rmat[_AXIS[lv.axis]]
        for e in filter_elements(elems, min_area_m2=settings.min_area_m2, min_points=3):
            tilt = math.degrees(math.acos(min(1.0, abs(float(e.normal @ axis_dir)))))
            if tilt <= max_tilt_deg:
                candidates.append((img, e))
        t_elem += time.perf_counter() - t
    if bar is not None:
        bar.close()
    timings["images_s"] = t_img
    timings["elements_s"] = t_elem

    t = time.perf_counter()
    planes = [_build_plane(img, e, settings=settings, strip_px=strip_px) for img, e in candidates]
    timings["polygons_s"] = time.perf_counter() - t

    t = time.perf_counter()
    planes.sort(key=lambda p: -p.element.points)
    kept: list[Plane] = []
    for p in planes:
        dup = False
        for q in kept:
            if p.level.axis != q.level.axis:
                continue
            if abs(p.record["offset_m"] - q.record["offset_m"] * float(
                    np.sign(np.dot(p.record["normal"], q.record["normal"])))) > dedupe_m:
                continue
            if _overlap(q, p) > 0.2:
                dup = True
                break
        if not dup:
            kept.append(p)
    kept.sort(key=lambda p: -p.record["area_m2"])
    final = []
    for i, p in enumerate(kept):
        rec = dict(p.record, id=i, level_image=f"levels/plane-{i:03d}/level.json")
        final.append(Plane(rec, p.level, p.element, p.mesh, p.vertices_m, p.triangles, p.uv))
    timings["dedupe_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    return PlanesResult(final, rotation, settings, timings, len(levels))


def _build_plane(img, e: Element, *, settings: LevelSettings, strip_px: int) -> Plane:
    """Rings, mesh and the planes.json record of one element."""
    axis_dir = img.rotation[_AXIS[img.axis]]
    normal = np.asarray(e.normal, np.float64)
    if normal @ axis_dir < 0:
        normal = -normal
    offset = float(normal @ e.centroid_m)
    r0, c0 = e.bbox[0], e.bbox[1]
    shift = np.array([c0, r0], np.float64)
    rings = trace_cell_edges(e.mask)
    boundary = [to_space(r + shift, img, normal=normal, offset_m=offset) for r in rings]
    mesh = plane_mesh(e.mask, method=settings.polygons, strip_px=strip_px)
    verts = to_space(mesh.vertices + shift, img, normal=normal, offset_m=offset)
    tri = mesh.triangles.copy()
    if len(tri):
        # image (x, y) orientation vs the plane normal: flip so triangles wind about the normal
        n_tri = np.cross(verts[tri[:, 1]] - verts[tri[:, 0]], verts[tri[:, 2]] - verts[tri[:, 0]])
        if float((n_tri @ normal).sum()) < 0:
            tri = tri[:, ::-1].copy()
    uv = (mesh.vertices + shift) / np.array([img.width_px, img.height_px], np.float64)
    color = [int(round(v)) for v in np.nan_to_num(e.color, nan=128.0)] if e.color is not None else [128] * 3
    record = {
        "id": 0,
        "normal": [float(v) for v in normal],
        "offset_m": offset,
        "area_m2": e.area_m2,
        "total_area_m2": e.total_area_m2,
        "perimeter_m": e.perimeter_m,
        "holes": int(e.holes),
        "points": int(e.points),
        "rms_m": float(e.rms_m),
        "color": color,
        "axis": img.axis,
        "rotation_deg": [float(a) for a in img.rotation_deg],
        "level_m": float(img.level_m),
        "boundary_m": [[[float(v) for v in p] for p in ring] for ring in boundary],
        "level_image": "",
    }
    return Plane(record, img, e, mesh, verts, tri, uv)
