"""The planes pipeline: a cloud to planes with polygons, areas and level images.

Steps (the level-image paper's section 3, in every level frame of the cloud):

1. find the cloud's frame in 3-D (:func:`lvlgpu.levels.frame.find_frame`): the up direction, the
   wall families (any number, at any angle) and the slanted planes' directions, and a level frame
   (a 3x3 rotation; R(h, v) where it is one) for each group of them;
2. in each level frame, scan levels along the axes its families lie on (histogram peaks = plane
   candidates);
3. rasterise each level into a level image (cell size qD);
4. label its elements (8-connected) after removing 1-cell-wide parts (strips of perpendicular
   surfaces crossing the slab), measure them, keep those with area > min_area;
5. fit a plane to each element's points (least squares, float64) in the input coordinates and
   keep it when its normal is within ``max_tilt_deg`` of the scanning axis (the fitted normal is
   reported: nothing is snapped to its frame or to a neighbour);
6. drop duplicates (the same surface seen in two nearby slabs, or in two frames), keeping the
   element with more points;
7. trace the element's cell-edge rings and build its polygon mesh (edges or strips), mapped onto
   the fitted plane in space.

Everything here is host numpy except the level scanning and rasterisation, which run on the
chosen backend.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from lvlgpu.backend import finite_rows
from lvlgpu.config import LevelSettings
from lvlgpu.errors import InputError
from lvlgpu.planes.elements import (CellMoments, Element, bending_deg, bound_by_line, cell_moment_sums, close_runs,
                                    close_scan_gaps, coverage_mask, fill_small_holes, filter_elements, label_elements,
                                    measure_elements, measure_elements_moments, moment_bits, remove_thin_parts)
from lvlgpu.planes.passes import _cell_index, cell_centres, moment_bounds, slab_image_moments
from lvlgpu.planes.polygons import PlaneMesh, plane_mesh, to_space, triangle_areas_3d
from lvlgpu.planes.trace import trace_cell_edges

log = logging.getLogger(__name__)
_AXIS = {"x": 0, "y": 1, "z": 2}
_RELEVEL_ROUNDS = 6  # fit -> slab -> fit converges in 2-3 rounds; more is a plane that is not flat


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
    def normal(self) -> np.ndarray:
        """(3,) float64 unit normal, in the input cloud's coordinates."""
        return np.asarray(self.record["normal"], np.float64)

    @property
    def offset_m(self) -> float:
        """The plane is normal . x = offset_m."""
        return float(self.record["offset_m"])

    @property
    def area_m2(self) -> float:
        """The element's area (holes excluded), m^2."""
        return float(self.record["area_m2"])

    @property
    def boundary_m(self) -> list[np.ndarray]:
        """The outer ring, then one ring per hole: (K, 3) float64 points on the plane each."""
        return [np.asarray(ring, np.float64) for ring in self.record["boundary_m"]]

    @property
    def mesh_area_m2(self) -> float:
        """Total area of the mesh's triangles in space, m^2."""
        return float(triangle_areas_3d(self.vertices_m, self.triangles).sum())


@dataclass(frozen=True, eq=False)
class PlanesResult:
    """What :func:`extract_planes` found.

    Attributes:
        planes: the planes, largest first; ``planes[i].record["id"] == i``.
        rotation_deg: (h, v) of the dominant level frame's R(h, v), degrees (the nearest R(h, v)
            where the frame is not one: see ``frame``).
        settings: the LevelSettings used.
        timings_s: seconds per stage.
        candidates: number of levels scanned.
        frame: the :class:`lvlgpu.levels.frame.Frame` found (up, families, level frames).
        scale: where the settings asked for the cloud's floor under qD (``qd_floor``), why qD is
            what it is (:func:`lvlgpu.planes.scale.floored_settings`); else None.
    """

    planes: list[Plane]
    rotation_deg: tuple[float, float]
    settings: LevelSettings
    timings_s: dict = field(default_factory=dict)
    candidates: int = 0
    frame: object = None
    scale: dict | None = None

    @property
    def up(self) -> np.ndarray:
        """(3,) the up direction in input coordinates."""
        if self.frame is not None:
            return np.asarray(self.frame.up, np.float64)
        from lvlgpu.levels import rotation_matrix

        return rotation_matrix(*self.rotation_deg)[2]

    @property
    def records(self) -> list[dict]:
        return [p.record for p in self.planes]

    def to_json(self) -> dict:
        """The planes.json object (with "frame": the up vector and the families, where found)."""
        doc = {"qd_m": self.settings.qd_m, "min_area_m2": self.settings.min_area_m2}
        if self.frame is not None:
            doc["frame"] = self.frame.to_json()
        doc["planes"] = self.records
        return doc


def _check_cloud(points, colors):
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"must have shape (N, 3), got {pts.shape}", key="points")
    keep = finite_rows(pts)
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


def _check_scan(scan, points, n_kept: int):
    """The (frame, row) arrays of the finite points (those _check_cloud keeps), or None."""
    if scan is None:
        return None
    frame, row = (np.asarray(a) for a in scan)
    n = len(points)
    if frame.shape != (n,) or row.shape != (n,):
        raise InputError(f"frame and row must have shape ({n},), got {frame.shape} and {row.shape}", key="scan")
    if n_kept != n:
        keep = np.all(np.isfinite(np.asarray(points)), axis=1)
        frame, row = frame[keep], row[keep]
    return frame, row


def scan_of(extra) -> tuple | None:
    """A cloud's (frame, row) columns where it has both (a scan set's cloud), else None."""
    if extra and "frame" in extra and "row" in extra:
        return extra["frame"], extra["row"]
    return None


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
                   dedupe_m: float | None = None, min_coverage: float = 0.5, frame=None,
                   max_rms_m: float | None = None, min_density: float = 0.5,
                   relevel_deg: float = 0.1, scan=None) -> PlanesResult:
    """Find the planes of a cloud.

    Args:
        points: (N, 3) float points, metres (non-finite rows are skipped).
        colors: optional (N, 3) uint8 RGB.
        settings: qD, min area, level step, slab thickness, polygon method, backend, device. With
            ``scan``, ``max_gap_m`` is the gap of lines 2 degrees apart and scales with the scan's
            angular step (:func:`lvlgpu.planes.elements.scan_max_gap_m`; the result's settings
            hold the limit used).
        progress: a tqdm-like factory, called as ``progress(total=L, desc="planes", unit="level")``
            (the same contract as :func:`lvlgpu.rangefinder.scan_to_cloud`).
        min_width_px: parts of the level images narrower than this (cells) are removed first.
        max_tilt_deg: an element's fitted normal must lie within this of its scanning axis.
        strip_px: strip width nS of ``--polygons strips``.
        dedupe_m: two planes of one axis closer than this that overlap are one plane (default
            :data:`DEDUPE_M` x ``settings.unit_m``: 0.15 m at qD 5 cm).
        min_coverage: cells holding fewer than this fraction of their neighbours' points (cells
            the outline cuts) are left out of the elements (:func:`coverage_mask`); 0 keeps all.
        frame: a :class:`lvlgpu.levels.frame.Frame` to use instead of searching for one.
        max_rms_m: an element whose points lie farther than this (rms) from their fitted plane is
            not a plane (default qD: a slab of scattered points at a grazing view).
        min_density: an element needs at least this many points per cell on average (a few stray
            scan lines joined by the gap closing are not a surface).
        relevel_deg: an element whose fitted normal is farther than this from its scanning axis is
            found again in its own level frame (the axis turned onto its normal, the slab at its
            fitted offset): its slab then follows the plane across the whole cloud.
        scan: optional (frame, row) arrays, (N,) each, of a rotary scan's cloud (``CloudResult.extra``,
            ``cloud``'s PLY columns): the frame search's normals then come from the neighbouring
            scan lines (:func:`lvlgpu.levels.frame.scan_normals`), and the level images' gaps
            between scan lines fill by each run's length (``close_scan_gaps(every_run=True)``) and,
            between lines of adjacent frames, up to :func:`line_cap_px`, and each wall's ends move
            onto the walls it meets (:func:`bound_walls`).

    Returns:
        A :class:`PlanesResult`, planes sorted by area, largest first.
    """
    from lvlgpu.levels.frame import find_frame
    from lvlgpu.planes.elements import scan_max_gap_m
    from lvlgpu.planes.scale import floored_settings

    settings = LevelSettings() if settings is None else settings
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pts, cols = _check_cloud(points, colors)
    scan = _check_scan(scan, points, len(pts))  # the finite points' (frame, row), or None
    t = time.perf_counter()
    settings, scale = floored_settings(settings, pts)  # an object's default qD: not below its cloud's
    if scale is not None:
        timings["floor_s"] = time.perf_counter() - t
    scan_frames = None
    if scan is not None:  # the gaps between a rotary scan's lines as its own angular step sets them
        settings = replace(settings, max_gap_m=scan_max_gap_m(settings.max_gap_m, scan[0]))
        scan_frames = ScanFrames(pts, scan[0])
    t = time.perf_counter()
    if frame is None:
        frame = find_frame(pts, min_area_m2=settings.min_area_m2, backend=settings.backend,
                           device=settings.device, scan=scan, unit_m=settings.unit_m, up=settings.up)
    timings["frame_s"] = time.perf_counter() - t
    timings["rotation_s"] = timings["frame_s"]  # the name earlier summaries used
    log.debug("up %s, %d families, %d level frames", np.round(frame.up, 4), len(frame.families), len(frame.frames))

    totals = {"levels_s": 0.0, "images_s": 0.0, "elements_s": 0.0}
    candidates: list[tuple[object, Element, int]] = []
    n_levels = 0
    for lf in frame.frames:
        found, n = _frame_candidates(pts, cols, lf, settings=settings, progress=progress, totals=totals,
                                     min_width_px=min_width_px, max_tilt_deg=max_tilt_deg,
                                     min_coverage=min_coverage, max_rms_m=max_rms_m, min_density=min_density,
                                     relevel_deg=relevel_deg, every_run=scan is not None,
                                     scan_frames=scan_frames)
        candidates += found
        n_levels += n
    timings.update(totals)

    final = finish_planes(candidates, settings=settings, strip_px=strip_px, dedupe_m=dedupe_m,
                          max_tilt_deg=max_tilt_deg, timings=timings,
                          walls_up=None if scan is None else np.asarray(frame.up, np.float64))
    timings["total_s"] = time.perf_counter() - t0
    return PlanesResult(final, tuple(float(a) for a in frame.rotation_deg), settings, timings, n_levels, frame,
                        scale)


DEDUPE_M = 0.15  # extract_planes' dedupe distance at qD 5 cm (x LevelSettings.unit_m)
ON_PLANE_TOL_M = 0.01  # the off-plane rule's least tolerance at qD 5 cm (x LevelSettings.unit_m)


def finish_planes(candidates, *, settings, strip_px: int, dedupe_m: float | None, max_tilt_deg: float,
                  timings: dict, walls_up=None) -> list["Plane"]:
    """The candidates' plane polygons, deduplicated and numbered (in memory and streamed alike);
    their times go into ``timings`` (polygons_s, dedupe_s).

    ``walls_up`` (a rotary scan's cloud: its up direction): the candidates are deduplicated on
    their fits first, then each wall's ends move onto the walls it meets (:func:`bound_walls`,
    its time in corners_s), and only then are the polygons built. ``dedupe_m`` None:
    :data:`DEDUPE_M` x ``settings.unit_m``."""
    dedupe_m = DEDUPE_M * settings.unit_m if dedupe_m is None else dedupe_m
    if walls_up is not None:
        t = time.perf_counter()
        kept = _dedupe([_unbuilt_plane(img, e, family=fam) for img, e, fam in candidates], dedupe_m=dedupe_m,
                       max_angle_deg=2.0 * max_tilt_deg)
        timings["dedupe_s"] = time.perf_counter() - t
        t = time.perf_counter()
        candidates = bound_walls([(p.level, p.element, p.record["family"]) for p in kept], up=walls_up,
                                 settings=settings)
        timings["corners_s"] = time.perf_counter() - t
    t = time.perf_counter()
    planes = [_build_plane(img, e, settings=settings, strip_px=strip_px, family=fam) for img, e, fam in candidates]
    timings["polygons_s"] = time.perf_counter() - t
    if walls_up is None:
        t = time.perf_counter()
        kept = _dedupe(planes, dedupe_m=dedupe_m, max_angle_deg=2.0 * max_tilt_deg)
        timings["dedupe_s"] = time.perf_counter() - t
    else:
        kept = sorted(planes, key=lambda p: -p.record["area_m2"])
    final = []
    for i, p in enumerate(kept):
        rec = dict(p.record, id=i, level_image=f"levels/plane-{i:03d}/level.json")
        final.append(Plane(rec, p.level, p.element, p.mesh, p.vertices_m, p.triangles, p.uv))
    return final


def _unbuilt_plane(img, e: Element, *, family: int) -> "Plane":
    """A candidate as :func:`_dedupe` reads it (its fit, area and family; no polygons yet)."""
    normal = np.asarray(e.normal, np.float64)
    if normal @ img.rotation[_AXIS[img.axis]] < 0:
        normal = -normal
    record = {"normal": [float(v) for v in normal], "offset_m": float(normal @ e.centroid_m), "area_m2": e.area_m2,
              "family": int(family)}
    return Plane(record, img, e, None, None, None, None)


_WALL_TILT_DEG = 10.0  # a plane within this of vertical is a wall
_CORNER_MIN_DEG = 30.0  # two walls meeting at less than this make no corner worth snapping to


def bound_walls(candidates, *, up, settings: LevelSettings) -> list[tuple]:
    """Each wall's ends moved onto the walls it meets (a rotary scan's cloud: a room's corners).

    An element of a sparse scan ends at its last scan line, anywhere within a line spacing of
    the corner (lines 2 degrees apart are 10 cm apart on a wall 3 m away), so its area changes as
    the head moves a centimetre and a line comes or goes there. Where another wall (at least
    30 degrees from it) reaches within ``max_gap_m`` (and a cell) of its plane, and its own end
    lies within the lines' cap (:func:`line_cap_px`) and twice its last two lines' spacing of the
    line where the two planes meet (the corner lies before the next frame's line, which is on the
    neighbour: at a grazing end 0.3-0.7 m past the last line; a door there is wider), its end is
    moved onto that line (:func:`bound_by_line`), as room-layout methods close a room at the walls'
    intersections. The element's fit is kept (the cells added hold no points).

    Args:
        candidates: [(level image, element, family)], deduplicated.
        up: (3,) the cloud's up direction.
        settings: qD and max_gap_m.

    Returns:
        The candidates in the same order; a bounded wall's image is its own padded by
        the cap and a cell on every side (the grid where it was), the others as given.
    """
    up = np.asarray(up, np.float64)
    is_wall = [abs(float(np.asarray(e.normal) @ up)) < math.sin(math.radians(_WALL_TILT_DEG)) for _, e, _ in candidates]
    gap_px = int(settings.max_gap_m / settings.qd_m)
    cap_px = line_cap_px(settings)
    pad = cap_px + 1
    reach, near = pad * settings.qd_m, (gap_px + 1) * settings.qd_m
    cells = [_cell_centres_of(img, e) if w else None for (img, e, _), w in zip(candidates, is_wall)]
    cos_min = math.cos(math.radians(_CORNER_MIN_DEG))
    out = []
    for i, (img, e, fam) in enumerate(candidates):
        meets = []
        if is_wall[i]:
            meets = [j for j, (_, f, _) in enumerate(candidates)
                     if j != i and is_wall[j] and abs(float(np.asarray(e.normal) @ np.asarray(f.normal))) < cos_min
                     and _walls_meet(cells[i], cells[j], e, f, reach=reach, reach_q=near)]
        if not meets:
            out.append((img, e, fam))
            continue
        big = _padded_image(img, pad)
        before = np.pad(e.full_mask((img.height_px, img.width_px)), pad)
        mask, held = before, big.count > 0
        for j in meets:
            edge, across_columns = _meeting_line(big, e, candidates[j][1])
            if across_columns:
                mask = bound_by_line(mask, edge, max_gap_px=gap_px, fill_px=cap_px, held=held)
            else:
                mask = bound_by_line(mask.T, edge, max_gap_px=gap_px, fill_px=cap_px, held=held.T).T
        if np.array_equal(mask, before):
            out.append((img, e, fam))
        else:
            out.append((big, _remeasured(e, mask, qd_m=settings.qd_m), fam))
    return out


def _cell_centres_of(img, e: Element) -> np.ndarray:
    """(C, 3) the centres of an element's cells on its level, in space."""
    rows, cols = np.nonzero(e.mask)
    return img.cell_to_space(cols + e.bbox[1], rows + e.bbox[0], use_depth=False)


def _walls_meet(cells_p: np.ndarray, cells_q: np.ndarray, p: Element, q: Element, *, reach: float,
                reach_q: float | None = None) -> bool:
    """Whether two walls reach within ``reach`` of each other's planes at the same place: the
    cells of each near the other's plane (q's within ``reach_q`` of p's, where given) have
    overlapping bounding boxes (grown by ``reach``)."""
    reach_q = reach if reach_q is None else reach_q
    near_p = cells_p[np.abs(cells_p @ np.asarray(q.normal, np.float64) - q.offset_m) <= reach]
    near_q = cells_q[np.abs(cells_q @ np.asarray(p.normal, np.float64) - p.offset_m) <= reach_q]
    if not len(near_p) or not len(near_q):
        return False
    lo = np.maximum(near_p.min(axis=0), near_q.min(axis=0))
    hi = np.minimum(near_p.max(axis=0), near_q.max(axis=0))
    return bool(np.all(lo <= hi + 2.0 * reach))


def _padded_image(img, pad: int):
    """The level image with ``pad`` empty cells added on every side (the origin moved by whole
    cells, so the grid stays where it was): room for an element to grow to a corner."""
    qd = img.qd_m
    return replace(img, depth=np.pad(img.depth, pad, constant_values=np.nan),
                   color=np.pad(img.color, ((pad, pad), (pad, pad), (0, 0))), count=np.pad(img.count, pad),
                   origin_m=(img.origin_m[0] - pad * qd, img.origin_m[1] - pad * qd))


def _meeting_line(img, p: Element, q: Element) -> tuple[np.ndarray, bool]:
    """Where q's fitted plane cuts p's, in p's image: (edge, True) with edge (W,) the line's row
    coordinate in each column, where the line runs more across the columns than the rows; else
    (edge (H,), False), its column coordinate in each row."""
    k = _AXIS[img.axis]
    ia, ib = (_AXIS[a] for a in img.image_axes)
    rot = img.rotation
    n_p = rot @ np.asarray(p.normal, np.float64)  # both planes in the levelled frame (q = R x)
    n_q = rot @ np.asarray(q.normal, np.float64)
    # p: n_p . x = o_p gives x_k from (a, b); put it into q: alpha a + beta b = gamma
    alpha = n_q[ia] - n_q[k] * n_p[ia] / n_p[k]
    beta = n_q[ib] - n_q[k] * n_p[ib] / n_p[k]
    gamma = q.offset_m - n_q[k] * p.offset_m / n_p[k]
    qd, (ox, oy) = img.qd_m, img.origin_m
    if abs(beta) >= abs(alpha):
        a = ox + (np.arange(img.width_px) + 0.5) * qd
        return ((gamma - alpha * a) / beta - oy) / qd, True
    b = oy + (np.arange(img.height_px) + 0.5) * qd
    return ((gamma - beta * b) / alpha - ox) / qd, False


def _remeasured(e: Element, mask: np.ndarray, *, qd_m: float) -> Element:
    """The element with its cells replaced by ``mask`` (its largest 8-connected part): the outline
    measured again, the points' fit kept (the cells added hold no points)."""
    labels, n = label_elements(mask)
    if n > 1:
        labels = np.where(labels == np.argmax(np.bincount(labels.ravel())[1:]) + 1, 1, 0).astype(np.int32)
    g = measure_elements(labels, qd_m=qd_m)[0]
    return replace(e, bbox=g.bbox, mask=g.mask, cells=g.cells, area_m2=g.area_m2, total_area_m2=g.total_area_m2,
                   perimeter_m=g.perimeter_m, holes=g.holes)


def _frame_candidates(pts, cols, lf, *, settings, progress, totals, min_width_px, max_tilt_deg, min_coverage,
                      max_rms_m, min_density, relevel_deg, every_run=False, scan_frames=None):
    """Level scanning, level images and elements in one level frame: [(image, element, family)].

    ``scan_frames`` (a rotary scan's cloud): its :class:`ScanFrames`, for the frames of each
    level image's cells (:func:`cell_frames`)."""
    from lvlgpu.backend import get_backend
    from lvlgpu.levels import IMAGE_AXES, LevelledCloud, find_levels

    rot = dict(rotation_deg=lf.rotation_deg) if lf.rotation_deg is not None else dict(rotation=lf.matrix)
    t = time.perf_counter()
    bk = get_backend(settings.backend, settings.device)
    # the scanned axes' levelled coordinates once (not per level), on the backend; the image axes'
    # for each slab's rows
    cloud = LevelledCloud(pts, cols, backend=settings.backend, device=settings.device, **rot)
    levels = []
    for axis in ("x", "y", "z"):
        if axis in lf.axes:
            levels += find_levels(pts, axis=axis, step_m=settings.level_step_m, backend=settings.backend,
                                  device=settings.device, coordinate=cloud.coordinate(axis), **rot)
    totals["levels_s"] += time.perf_counter() - t
    t_img = t_elem = 0.0
    candidates = []
    opts = dict(settings=settings, min_coverage=min_coverage, min_width_px=min_width_px, max_tilt_deg=max_tilt_deg,
                every_run=every_run, scan_frames=scan_frames,
                max_rms_m=settings.qd_m if max_rms_m is None else max_rms_m, min_density=min_density)
    bar = progress(total=len(levels), desc="planes", unit="level") if progress is not None else None
    select = array_slab_select(pts, cols)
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
        sel = None
        if _has_large_part(img, settings=settings, min_coverage=min_coverage, min_width_px=min_width_px,
                           every_run=every_run) or (
                scan_frames is not None
                and _has_large_part(img, settings=settings, min_coverage=min_coverage, min_width_px=min_width_px,
                                    every_run=every_run, frames=cell_frames(img, scan_frames))):
            sel = bk.to_numpy(keep)  # the slab's indices (input order), its points and cells on the host
            ia, ib = IMAGE_AXES[lv.axis]
            moments = image_moments(img, pts[sel], None if cols is None else cols[sel],
                                    bk.to_numpy(cloud.slab_coordinate(ia, keep)),
                                    bk.to_numpy(cloud.slab_coordinate(ib, keep)))
            candidates += level_candidates(img, moments, family=lf.axes[lv.axis], select=select,
                                           relevel_deg=relevel_deg, **opts)
        t_elem += time.perf_counter() - t
    if bar is not None:
        bar.close()
    totals["images_s"] += t_img
    totals["elements_s"] += t_elem
    return candidates, len(levels)


def level_candidates(img, moments, *, family: int, select, relevel_deg: float, **opts):
    """[(image, element, family)] of one level image's planes (its points' :class:`CellMoments`),
    each relevelled where its fit leans off the axis: ``select(rot, axis, level_m, thickness_m,
    qd_m)`` gives the (image, moments) of a slab of another frame (:func:`array_slab_select` in
    memory; out of core, passes over the file)."""
    out = []
    for e in _image_elements(img, moments, **opts):
        img_e, others = img, []
        for _ in range(_RELEVEL_ROUNDS):
            if _tilt_deg(e.normal, img_e.rotation[_AXIS[img.axis]]) <= relevel_deg:
                break
            # the plane is not quite parallel to its family (a floor 1 degree off the
            # ceiling): its own level frame, so the slab follows it across the room; a fit
            # to a slab that cut the plane short leans towards the old axis: again
            img_e, e, others = _relevel(select, img_e, e, **opts)
        # the plane's own frame can show it in parts (a floor split where furniture
        # narrows it): each part is a candidate, not only the one the search followed
        out += [(img_e, f, family) for f in [e] + others]
    return out


def array_slab_select(pts, cols):
    """``select(rot, axis, level_m, thickness_m, qd_m)``: the level image of the cloud in frame
    ``rot`` and its cell moments, by the out-of-core code on the arrays (so that a file's chunks
    give exactly the same)."""
    from lvlgpu.io.chunks import ArrayCloud

    cloud = ArrayCloud(pts, cols)

    def select(rot, axis, level_m, thickness_m, qd_m):
        return slab_image_moments(cloud, rot, axis=axis, level_m=level_m, thickness_m=thickness_m, qd_m=qd_m)

    return select


def image_moments(img, slab, slab_cols, a: np.ndarray, b: np.ndarray) -> CellMoments:
    """The :class:`CellMoments` of a level image's own points (image coordinates a, b)."""
    from lvlgpu.levels.image import _bincount_packed_colors

    size = img.height_px * img.width_px
    col = _cell_index(a, img.origin_m[0], img.qd_m)
    row = _cell_index(b, img.origin_m[1], img.qd_m)
    flat = row * img.width_px + col
    centres = cell_centres(img)
    bits = moment_bits(*moment_bounds(img))
    s1, s2 = cell_moment_sums(slab, flat, centres, bits, size)
    count = np.bincount(flat, minlength=size)
    color = None
    if slab_cols is not None:
        color = _bincount_packed_colors(flat, np.asarray(slab_cols, np.uint8), size, int(count.max()))
    return CellMoments(count.astype(np.int64), s1, s2, color, centres, bits)


def _tilt_deg(normal, axis_dir) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(np.asarray(normal, np.float64) @ axis_dir)))))


def _cells(img, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 2) int64 (row, col) cells of points with image coordinates (a, b)."""
    ci = np.floor((a - img.origin_m[0]) / img.qd_m).astype(np.int64)
    ri = np.floor((b - img.origin_m[1]) / img.qd_m).astype(np.int64)
    return np.stack([ri, ci], 1)


def _element_mask(img, *, settings, min_coverage, min_width_px, every_run=False, frames=None) -> np.ndarray:
    """The level image's cells that can be part of an element (the paper's occupancy, cleaned);
    ``frames``: the cells' scan frames (:func:`cell_frames`), or None."""
    covered = coverage_mask(img.count, min_fraction=min_coverage)
    # scan lines first: 1-cell lines with gaps between them would be removed as thin parts
    covered = close_scan_gaps(covered, max_gap_px=int(settings.max_gap_m / settings.qd_m), every_run=every_run,
                              frames=frames, line_cap_px=line_cap_px(settings))
    covered = fill_small_holes(covered, max_cells=int(settings.min_hole_m2 / settings.qd_m ** 2))
    return remove_thin_parts(covered, min_width_px=min_width_px)


LINE_CAP = 4.0  # the widest gap between neighbouring scan lines filled, in max_gap_m


def line_cap_px(settings) -> int:
    """The widest gap between two neighbouring scan lines (adjacent frames) a level image fills,
    cells: ``LINE_CAP`` x ``max_gap_m`` (1 m at the defaults; lines 2 degrees apart are that far
    apart on a wall 1.2 m away at 78 degrees from its normal)."""
    return int(LINE_CAP * settings.max_gap_m / settings.qd_m)


class ScanFrames:
    """A rotary scan's points and each one's frame, with their levelled coordinates kept per
    level frame (every level image of a frame shares them)."""

    def __init__(self, pts: np.ndarray, frame: np.ndarray):
        self.pts, self.frame = pts, np.asarray(frame, np.int64)
        self._levelled: dict = {}

    def levelled(self, img) -> np.ndarray:
        from lvlgpu.levels.rotation import level_points

        key = (tuple(img.rotation_deg), None if img.matrix is None else np.asarray(img.matrix).tobytes())
        if key not in self._levelled:
            if len(self._levelled) > 8:
                self._levelled.clear()
            self._levelled[key] = level_points(self.pts, img.rotation_deg, rotation=img.matrix)
        return self._levelled[key]


def cell_frames(img, scan: ScanFrames) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): the lowest and highest scan frame of each cell's points in the level image's slab,
    (H, W) int64, -1 where a cell holds none."""
    from lvlgpu.levels.image import AXIS_INDEX

    q, frame = scan.levelled(img), scan.frame
    inside = np.flatnonzero(np.abs(q[:, AXIS_INDEX[img.axis]] - img.level_m) <= 0.5 * img.thickness_m)
    col = np.floor((q[inside, AXIS_INDEX[img.image_axes[0]]] - img.origin_m[0]) / img.qd_m).astype(np.int64)
    row = np.floor((q[inside, AXIS_INDEX[img.image_axes[1]]] - img.origin_m[1]) / img.qd_m).astype(np.int64)
    h, w = img.height_px, img.width_px
    sel = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    flat, f = row[sel] * w + col[sel], frame[inside[sel]]
    lo = np.full(h * w, np.iinfo(np.int64).max)
    hi = np.full(h * w, -1, np.int64)
    np.minimum.at(lo, flat, f)
    np.maximum.at(hi, flat, f)
    lo[hi < 0] = -1
    return lo.reshape(h, w), hi.reshape(h, w)


def _has_large_part(img, *, settings, min_coverage, min_width_px, every_run=False, frames=None) -> bool:
    """Whether any element of the image could exceed min_area (checked before the slab's points
    are gathered on the host; ``frames``: its cells' scan frames, where the run-length closing
    alone found none, :func:`cell_frames`)."""
    if img.points == 0:
        return False
    labels, n = label_elements(_element_mask(img, settings=settings, min_coverage=min_coverage,
                                             min_width_px=min_width_px, every_run=every_run, frames=frames))
    counts = np.bincount(labels.ravel(), minlength=n + 1)
    return n > 0 and bool((counts[1:] * settings.qd_m ** 2 > settings.min_area_m2).any())


def _image_elements(img, moments, *, settings, min_coverage, min_width_px, max_tilt_deg,
                    max_rms_m, min_density, every_run=False, scan_frames=None) -> list[Element]:
    """The elements of one level image that are planes along its scanning axis.

    Labelled (8-connected) on the cleaned occupancy, measured with the slab's points, kept when
    larger than min_area, flat (rms), dense enough and within max_tilt_deg of the axis; then the
    cells off each fitted plane are dropped and the elements measured again.
    """
    axis_dir = img.rotation[_AXIS[img.axis]]
    frames = None if scan_frames is None else cell_frames(img, scan_frames)
    mask = _element_mask(img, settings=settings, min_coverage=min_coverage, min_width_px=min_width_px,
                         every_run=every_run, frames=frames)

    def planes_of(labels):
        labels = _large_labels(labels, min_cells=settings.min_area_m2 / settings.qd_m ** 2)
        elems = measure_elements_moments(labels, qd_m=settings.qd_m, moments=moments)
        return [e for e in filter_elements(elems, min_area_m2=settings.min_area_m2, min_points=3, max_rms_m=max_rms_m)
                if _tilt_deg(e.normal, axis_dir) <= max_tilt_deg and _dense(e, img, min_density, frames)
                and (frames is None or _lines_in(e, frames) >= _MIN_LINES)]

    found = planes_of(label_elements(mask)[0])
    if not found:
        return []
    # cells off the fitted planes (a neighbour crossing the slab at a shallow angle) out, then the
    # elements again: their outlines and fits without the neighbour (where any cell went)
    on_plane = _on_plane_mask(img, found, min_width_px=min_width_px, held_only=every_run,
                              min_tol_m=ON_PLANE_TOL_M * settings.unit_m,
                              refill_px=int(settings.max_gap_m / settings.qd_m) if every_run else 0)
    if not np.array_equal(on_plane, _union(found, on_plane.shape)):
        found = planes_of(label_elements(on_plane)[0])
    if settings.max_bend_deg is None:
        return found
    # a curved surface's patch is no plane however flat its slab makes it look (a bust's cheek, a
    # table's rim): its surface turns across it (measured last, on the cleaned outline, so that a
    # neighbour's strip at the outline does not count as a bend)
    return [e for e in found if bending_deg(e, moments, width_px=img.width_px) <= settings.max_bend_deg]


_MIN_LINES = 3  # the scan lines an element of a rotary scan's cloud needs
HELD_SHARE = 0.2  # a rotary scan's element whose cells hold points this often is a surface, however few


def _dense(e: Element, img, min_density: float, frames) -> bool:
    """Whether an element holds enough points to be a surface: ``min_density`` points a cell on
    average, or (a rotary scan's cloud: ``frames`` given) points in at least :data:`HELD_SHARE`
    of its cells. A scan's rows can lie farther apart than qD along its lines (a turntable's
    table top at qD 1 mm: rows 2-3 mm apart, 0.4 points a cell, though its lines sweep it all);
    a few stray lines joined across a void by the gap closing hold points in a few of its cells."""
    if e.points >= min_density * e.cells:
        return True
    if frames is None:
        return False
    r0, c0, r1, c1 = e.bbox
    held = np.count_nonzero(img.count[r0:r1, c0:c1][e.mask] > 0)
    return held >= HELD_SHARE * e.cells


def _lines_in(e: Element, frames) -> int:
    """How many scan frames an element's cells hold. Two lines of adjacent frames on two
    surfaces that both cross a slab (a wall's strip and a corridor's seen through a door
    beside it, 1.5 m apart) lie in its plane and the gap closing joins them across; a surface
    is swept by more lines than two."""
    r0, c0, r1, c1 = e.bbox
    lo, hi = (f[r0:r1, c0:c1][e.mask] for f in frames)
    held = lo >= 0
    return int(np.unique(np.concatenate([lo[held], hi[held]])).size)


def _union(elements, shape) -> np.ndarray:
    out = np.zeros(shape, bool)
    for e in elements:
        out[e.bbox[0]:e.bbox[2], e.bbox[1]:e.bbox[3]] |= e.mask
    return out


def _large_labels(labels: np.ndarray, *, min_cells: float) -> np.ndarray:
    """The labels of more than ``min_cells`` cells, renumbered 1..n (the others background): only
    they can become planes, and measuring the small ones is most of the measuring."""
    counts = np.bincount(labels.ravel())
    big = counts > min_cells
    big[0] = False
    lut = np.zeros(len(counts), np.int32)
    lut[big] = np.arange(1, int(big.sum()) + 1, dtype=np.int32)
    return lut[labels]


def _rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b (Rodrigues)."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-15:
        return np.eye(3)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def _relevel(select, img, e: Element, **opts):
    """The element found again in its own level frame: the image's frame turned (the least turn)
    so that its scanning axis is the element's fitted normal, the slab centred on the fitted plane.
    Returns (image, element, the image's other elements on the plane); the given ones (and no
    others) where that finds no element at the same place."""
    k = _AXIS[img.axis]
    r0 = img.rotation
    n = np.asarray(e.normal, np.float64)
    n = n if n @ r0[k] >= 0 else -n
    rot = r0 @ _rotation_onto(r0[k], n).T  # rows r_i turned by the same rotation: row k is n
    level = float(n @ e.centroid_m)
    got = select(rot, img.axis, level, img.thickness_m, img.qd_m)
    if got is None or got[0].points < 3:
        return img, e, []
    new, moments = got
    found = _image_elements(new, moments, **opts)
    # the element at the old one's centroid (its largest, where the centroid cell is empty)
    col, row = new.space_to_cell(e.centroid_m[None])
    at = [f for f in found if f.bbox[0] <= row[0] < f.bbox[2] and f.bbox[1] <= col[0] < f.bbox[3]
          and f.mask[row[0] - f.bbox[0], col[0] - f.bbox[1]]]
    near = [f for f in found if abs(float(n @ f.centroid_m) - level) < img.thickness_m]
    best = at or sorted(near, key=lambda f: -f.points)
    if not best:
        return img, e, []
    return new, best[0], [f for f in near if f is not best[0]]


def _on_plane_mask(img, elements, *, min_width_px: int, min_tol_m: float, sigmas: float = 4.0,
                   held_only: bool = False, refill_px: int = 0) -> np.ndarray:
    """The elements' cells whose mean point lies on the element's fitted plane, thin parts removed.

    A cell is off its plane when its distance from it exceeds ``sigmas`` robust standard
    deviations (1.4826 MAD) of the element's cell distances, and at least ``min_tol_m``
    (:data:`ON_PLANE_TOL_M` x qD / 5 cm). Where a
    neighbouring surface meets a plane at a shallow angle (a 160-degree corner), it crosses the
    slab over several cells, wide enough to pass the thin-part opening; its cells lie off the plane.

    ``held_only`` (a rotary scan's cloud): the spread is that of the cells holding points. The
    cells the gap closing filled sit on the level; a sparse scan has as many of them as cells
    with points, and they shrank the tolerance to ``min_tol_m``, which cut cells of the far,
    noisier lines (a wall 4 m away lost its two end lines to it under a 0.5 degree turn).
    ``refill_px`` (a rotary scan's ``max_gap_m`` in cells): the element's cells that lie in a run
    of at most that many dropped cells between kept ones, down a column or along a row, come
    back. A line's depth noise runs along its rays, which cross a wall at an angle, so a line
    spills into the next row of cells with the points that lie deeper or shallower than the
    rest: that row's mean is off the plane by 1-2 cm at 4 m while the surface there is the plane,
    and dropping it cut rows of cells across a wall (up to 6 % of its area, changing with the
    grid's phase). A neighbour crossing the slab lies at the element's outline, not between kept
    cells, and stays out.
    """
    keep = np.zeros((img.height_px, img.width_px), bool)
    for e in elements:
        rows, cols = np.nonzero(e.mask)
        rows, cols = rows + e.bbox[0], cols + e.bbox[1]
        centres = img.cell_to_space(cols, rows, use_depth=True)
        dist = np.abs(centres @ np.asarray(e.normal, np.float64) - e.offset_m)
        spread = dist
        if held_only and img.count[rows, cols].any():
            spread = dist[img.count[rows, cols] > 0]
        mad = float(np.median(np.abs(spread - np.median(spread))))
        ok = dist <= max(min_tol_m, sigmas * 1.4826 * mad)
        keep[rows[ok], cols[ok]] = True
    if refill_px > 0:
        keep |= _union(elements, keep.shape) & close_runs(keep, max_gap_px=refill_px)
    return remove_thin_parts(keep, min_width_px=min_width_px)


def _dedupe(planes: list[Plane], *, dedupe_m: float, max_angle_deg: float) -> list[Plane]:
    """One plane per surface, largest first: a plane is dropped when one with more points has a
    normal within ``max_angle_deg``, each centroid within ``dedupe_m`` of the other's plane, and
    more than a fifth of the smaller one's cells in common (the same surface seen in two nearby
    slabs, or in two level frames). Distances to the planes, not offsets, so that a cloud far from
    the origin dedupes as it does near it."""
    cos_max = math.cos(math.radians(max_angle_deg))
    planes = sorted(planes, key=lambda p: -p.element.points)
    kept: list[Plane] = []
    for p in planes:
        n_p = np.asarray(p.record["normal"])
        dup = False
        for q in kept:
            n_q = np.asarray(q.record["normal"])
            if abs(float(n_p @ n_q)) < cos_max:
                continue
            if abs(float(n_q @ p.element.centroid_m) - q.record["offset_m"]) > dedupe_m or \
                    abs(float(n_p @ q.element.centroid_m) - p.record["offset_m"]) > dedupe_m:
                continue
            if _overlap(q, p) > 0.2:
                dup = True
                break
        if not dup:
            kept.append(p)
    kept.sort(key=lambda p: -p.record["area_m2"])
    return kept


def _build_plane(img, e: Element, *, settings: LevelSettings, strip_px: int, family: int = 0) -> Plane:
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
        "family": int(family),
        "boundary_m": [[[float(v) for v in p] for p in ring] for ring in boundary],
        "level_image": "",
    }
    if img.matrix is not None:
        record["rotation"] = [[float(v) for v in row] for row in img.matrix]
    return Plane(record, img, e, mesh, verts, tri, uv)
