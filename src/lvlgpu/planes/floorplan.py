"""A floor plan from a cloud's vertical planes: walls cut at a height, their openings, the rooms.

Method (up known; plan coordinates: CONVENTIONS.md, floor-plan.json):

1. the floor: the lowest horizontal plane of at least a quarter of the largest one's area; the cut
   is ``cut_height_m`` above it, a slab ``slab_m`` thick;
2. wall directions: the vertical planes' normals seen along up, grouped within
   ``direction_tol_deg`` (weighted by their points);
3. faces: per direction, a 1-D level histogram of the slab's points along the normal (1 cm bins,
   the level-image idea in plan); each local maximum is a face candidate: one trimmed
   total-least-squares line through its points (within ``face_band_m``), its band's points split
   where they leave a gap of ``min_opening_m`` or more, each piece kept when long, dense and straight
   everywhere (a wall of another direction crossing the band is not). The extractor's planes give
   the directions; the histogram finds both faces of a thin wall, which the 3-D extractor takes for
   one surface seen twice;
4. walls: two parallel runs ``min_thickness_m``..``max_thickness_m`` apart, overlapping along the
   line with no points between them, are the two faces of one wall (its centre line and thickness);
   a run alone is a wall seen from one side (the line on its face). Collinear pieces of one wall
   with a gap of ``min_opening_m``..``max_opening_m`` between them, through which the slab is seen
   on both sides, are one wall with an opening (a door, a passage);
5. ends: a wall end within ``join_m`` of another wall's line is extended to it (a corner, a T);
   each wall names the vertical planes on its faces (``plane_ids``);
6. rooms: the free floor left by the walls (openings closed) within the plan's box, as shapely
   polygons: every piece not touching the box is a room, counter-clockwise, with its area.

The 2-D geometry of step 6 uses shapely (``lvlgpu[plan]``). Everything here is host numpy, float64.
Files (floor-plan.json / .svg / .dxf) are written by :mod:`lvlgpu.io.floorplan`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from lvlgpu.errors import InputError

log = logging.getLogger(__name__)

ONE_FACE_BAND_M = 0.10  # how thick a wall seen from one side is drawn (outwards from its face)
ROOM_BAND_M = 0.01      # ... and how thick it counts for the rooms (a free-standing face takes no floor)


@dataclass(frozen=True)
class FloorPlanSettings:
    """How a floor plan is cut (metres, degrees).

    Attributes:
        cut_height_m: the cut above the floor found (``--floor-plan-height-m``).
        slab_m: thickness of the slab of points around the cut. A rotary head's rows are far apart
            at range (125 rows over 90 deg: 13 cm at 8 m), so a thin slab misses far walls.
        face_band_m: points within this of a face line belong to it (wide enough for the spread of a
            face seen from positions registered a centimetre or two apart); faces, walls and pieces
            within it of each other are one.
        min_opening_m: gaps along a wall at least this wide are openings (doors, passages).
        max_opening_m: wider gaps separate two walls.
        min_thickness_m, max_thickness_m: two parallel faces this far apart are one wall.
        min_wall_m: shorter runs are dropped (a jamb, a stray return).
        min_density: points per metre a run must have.
        direction_tol_deg: vertical planes within this are one wall direction.
        join_m: a wall end this close to another wall's line is extended to it.
    """

    cut_height_m: float = 1.0
    slab_m: float = 0.30
    face_band_m: float = 0.04
    min_opening_m: float = 0.6
    max_opening_m: float = 3.0
    min_thickness_m: float = 0.04
    max_thickness_m: float = 0.45
    min_wall_m: float = 0.3
    min_density: float = 8.0
    direction_tol_deg: float = 1.0
    join_m: float = 0.35

    def __post_init__(self):
        for key in ("cut_height_m", "slab_m", "face_band_m", "min_opening_m", "max_opening_m", "min_thickness_m",
                    "max_thickness_m", "min_wall_m", "direction_tol_deg", "join_m"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                name = "--floor-plan-height-m" if key == "cut_height_m" else key
                raise InputError(f"must be a number > 0, got {v!r}", key=name)


@dataclass
class Wall:
    """A wall at the cut: its line from p0 to p1 (plan metres), thickness where both faces are seen."""

    p0: np.ndarray
    p1: np.ndarray
    thickness_m: float
    faces: int
    plane_ids: list[int] = field(default_factory=list)
    openings: list[tuple[float, float]] = field(default_factory=list)  # s0, s1 along p0 -> p1
    outward: np.ndarray | None = None  # a one-face wall: the unit normal pointing away from the seen side
    caps: list[float] = field(default_factory=lambda: [0.0, 0.0])     # how far its band runs past p0, p1

    @property
    def direction(self) -> np.ndarray:
        d = self.p1 - self.p0
        return d / np.linalg.norm(d)

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.p1 - self.p0))

    def band(self, *, with_caps: bool = True, one_face_m: float = ONE_FACE_BAND_M):
        """The wall's footprint (shapely Polygon): ±thickness/2 about a two-face wall's line, a
        one-face wall's ``one_face_m`` outwards from its face."""
        from shapely.geometry import Polygon

        t = self.direction
        n = np.array([-t[1], t[0]])
        if self.faces == 2:
            lo, hi = -self.thickness_m / 2, self.thickness_m / 2
        else:
            sign = 1.0 if self.outward @ n > 0 else -1.0
            lo, hi = sorted((0.0, sign * one_face_m))
        c0, c1 = (self.caps if with_caps else (0.0, 0.0))
        a = self.p0 - c0 * t
        b = self.p1 + c1 * t
        return Polygon([a + lo * n, b + lo * n, b + hi * n, a + hi * n])


@dataclass
class FloorPlan:
    """What :func:`floor_plan` found (plan coordinates, metres)."""

    up: np.ndarray
    x_axis: np.ndarray
    floor_m: float
    cut_height_m: float
    walls: list[Wall]
    rooms: list[np.ndarray]           # (V, 2) counter-clockwise rings
    room_areas_m2: list[float]
    positions: list[tuple[int, np.ndarray]]
    warnings: list[str] = field(default_factory=list)

    def openings(self) -> list[dict]:
        out = []
        for k, w in enumerate(self.walls):
            for s0, s1 in w.openings:
                out.append({"wall": k, "p0": _xy(w.p0 + s0 * w.direction), "p1": _xy(w.p0 + s1 * w.direction),
                            "width_m": float(s1 - s0)})
        return out

    def to_json(self) -> dict:
        """The floor-plan.json document (CONVENTIONS.md)."""
        return {
            "up": _list(self.up), "x_axis": _list(self.x_axis), "floor_m": float(self.floor_m),
            "cut_height_m": float(self.cut_height_m),
            "walls": [{"p0": _xy(w.p0), "p1": _xy(w.p1), "thickness_m": float(w.thickness_m), "faces": int(w.faces),
                       "length_m": w.length_m, "plane_ids": sorted(set(int(i) for i in w.plane_ids))}
                      for w in self.walls],
            "openings": self.openings(),
            "rooms": [{"polygon": [_xy(p) for p in ring], "area_m2": float(a)}
                      for ring, a in zip(self.rooms, self.room_areas_m2)],
            "positions": [{"input": int(i), "xy": _xy(p)} for i, p in self.positions],
            "warnings": list(self.warnings),
        }


def _xy(p) -> list[float]:
    return [round(float(p[0]), 6), round(float(p[1]), 6)]


def _list(v) -> list[float]:
    return [float(x) for x in v]


@dataclass
class _Run:
    """A face: points along a line (centre c, unit direction t, normal n), between s0 and s1."""

    c: np.ndarray
    t: np.ndarray
    n: np.ndarray
    s0: float
    s1: float
    idx: np.ndarray
    plane_ids: list[int]
    occupied: np.ndarray  # (M,) sorted s of its points

    @property
    def offset(self) -> float:
        return float(self.c @ self.n)


# ----------------------------------------------------------------------------------------------


def plan_axes(up) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(up, x_axis, y_axis): the cloud's x made perpendicular to up (its y where x is up)."""
    u = np.asarray(up, np.float64)
    if u.shape != (3,) or not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
        raise InputError("must be a finite, non-zero 3-vector", key="up")
    u = u / np.linalg.norm(u)
    for e in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        x = e - (e @ u) * u
        if np.linalg.norm(x) > 0.1:
            x = x / np.linalg.norm(x)
            return u, x, np.cross(u, x)
    raise AssertionError("unreachable: x or y is off up")


def _records(planes) -> list[dict]:
    if hasattr(planes, "records"):
        return planes.records
    return [p.record if hasattr(p, "record") else p for p in planes]


def floor_plan(points, planes, *, up=None, positions=None, settings: FloorPlanSettings | None = None,
               cut_height_m: float | None = None) -> FloorPlan:
    """The floor plan of a cloud from its planes.

    Args:
        points: (N, 3) the cloud (metres), the one the planes were found in.
        planes: a PlanesResult, or planes.json records (normal, offset_m, points, id).
        up: (3,) the up direction (default: the PlanesResult's, else +z).
        positions: scan head positions (K, 3) in the cloud's frame, or None.
        settings: the cut (default FloorPlanSettings()); ``cut_height_m`` overrides its cut height.

    Returns:
        A :class:`FloorPlan`.

    Raises:
        InputError: no vertical plane, or no points at the cut (key "--floor-plan-height-m").
    """
    settings = settings or FloorPlanSettings()
    if cut_height_m is not None:
        import dataclasses

        settings = dataclasses.replace(settings, cut_height_m=cut_height_m)
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"points: expected (N, 3) with N >= 1, got {pts.shape}", key="points")
    if up is None:
        up = planes.up if hasattr(planes, "up") else (0.0, 0.0, 1.0)
    u, ex, ey = plan_axes(up)
    records = _records(planes)
    warnings: list[str] = []
    height = pts @ u
    floor_m = _floor_height(records, u, height, warnings)
    cut = floor_m + settings.cut_height_m
    slab = np.abs(height - cut) <= settings.slab_m / 2
    xy = np.stack([pts[slab] @ ex, pts[slab] @ ey], 1)
    if len(xy) < 20:
        raise InputError(f"no wall at {settings.cut_height_m:g} m above the floor found ({floor_m:.3f} m): "
                         f"{len(xy)} points in the cut", key="--floor-plan-height-m")
    directions = _wall_directions(records, u, ex, ey, settings)
    if not directions:
        raise InputError("the cloud has no vertical planes to cut", key="planes")
    pos = []
    if positions is not None:
        for i, p in enumerate(positions):
            if p is not None:
                p = np.asarray(p, np.float64)
                if p.shape != (3,) or not np.all(np.isfinite(p)):
                    raise InputError(f"position {i}: expected a finite (x, y, z), got {p.tolist()}", key="positions")
                pos.append((i, np.array([p @ ex, p @ ey])))
    pos_xy = np.array([p for _, p in pos]) if pos else None
    runs = _face_runs(xy, directions, settings)
    walls = _walls(runs, xy, settings, pos_xy)
    _join_ends(walls, settings)
    _name_planes(walls, records, u, ex, ey, settings)
    rooms, areas = _rooms(walls)
    log.info("floor plan at %.2f m (floor %.3f m): %d walls, %d openings, %d rooms", cut, floor_m, len(walls),
             sum(len(w.openings) for w in walls), len(rooms))
    return FloorPlan(up=u, x_axis=ex, floor_m=floor_m, cut_height_m=settings.cut_height_m, walls=walls,
                     rooms=rooms, room_areas_m2=areas, positions=pos, warnings=warnings)


def _name_planes(walls, records, u, ex, ey, settings) -> None:
    """Each wall's plane_ids: the vertical planes (planes.json ids) lying on one of its faces."""
    planes = []
    for r in records:
        n = np.asarray(r["normal"], np.float64)
        m = np.array([n @ ex, n @ ey])
        if abs(n @ u) > math.sin(math.radians(10.0)) or np.linalg.norm(m) < 1e-9:
            continue
        # n . x = d with x = a ex + b ey + h u: in plan m . (a, b) = d - h (n . u), h ~ the cut
        planes.append((int(r.get("id", len(planes))), m / np.linalg.norm(m), float(r["offset_m"]) / np.linalg.norm(m)))
    for w in walls:
        t = w.direction
        nn = np.array([-t[1], t[0]])
        mid = (w.p0 + w.p1) / 2
        faces = [mid + nn * w.thickness_m / 2, mid - nn * w.thickness_m / 2] if w.faces == 2 else [mid]
        w.plane_ids = sorted({pid for pid, m, d in planes for f in faces
                              if abs(m @ nn) > math.cos(math.radians(2.0)) and abs(m @ f - d) <= settings.face_band_m})


def _floor_height(records, u, height, warnings) -> float:
    horizontal = []
    for r in records:
        n = np.asarray(r["normal"], np.float64)
        c = float(n @ u)
        if abs(c) > math.cos(math.radians(5.0)):
            horizontal.append((float(r["offset_m"]) / c, float(r.get("area_m2", r.get("points", 1)))))
    if horizontal:
        biggest = max(a for _, a in horizontal)
        return min(h for h, a in horizontal if a >= 0.25 * biggest)
    warnings.append("no floor plane found: the cut is measured from the lowest points (1st percentile)")
    return float(np.percentile(height, 1.0))


def _wall_directions(records, u, ex, ey, settings) -> list[tuple[np.ndarray, list[int]]]:
    """Unit plan normals of the vertical planes, grouped (axial: n and -n are one), heaviest first."""
    cand = []
    for r in records:
        n = np.asarray(r["normal"], np.float64)
        if abs(n @ u) > math.sin(math.radians(10.0)):
            continue
        m = np.array([n @ ex, n @ ey])
        m /= np.linalg.norm(m)
        cand.append((float(r.get("points", r.get("area_m2", 1.0))), m, int(r.get("id", len(cand)))))
    cand.sort(key=lambda c: -c[0])
    groups: list[list] = []
    tol = math.cos(math.radians(settings.direction_tol_deg))
    for w, m, pid in cand:
        for g in groups:
            if abs(m @ g[1]) >= tol:
                g[2].append(pid)
                g[0] += w
                break
        else:
            groups.append([w, m, [pid]])
    # the heaviest direction first: its faces take their points before a direction near them can
    groups.sort(key=lambda g: -g[0])
    return [(g[1], g[2]) for g in groups]


def _tls_line(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and unit direction of the total-least-squares line through (M, 2) points, trimmed: points
    far off the line (a wall it meets at a corner, a jamb, inside the face band) are left out."""
    keep = np.ones(len(p), bool)
    for _ in range(3):
        c = p[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(p[keep] - c, full_matrices=False)
        res = np.abs((p - c) @ np.array([-vt[0][1], vt[0][0]]))
        limit = max(3.0 * 1.4826 * float(np.median(res[keep])), 0.004)
        new = res <= limit
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    return c, vt[0]


def _split(s: np.ndarray, gap: float) -> list[tuple[int, int]]:
    """Index ranges [i, j) of sorted ``s`` between gaps of at least ``gap``."""
    cuts = np.flatnonzero(np.diff(s) >= gap) + 1
    bounds = np.concatenate([[0], cuts, [len(s)]])
    return list(zip(bounds[:-1], bounds[1:]))


def _face_runs(xy: np.ndarray, directions, settings: FloorPlanSettings) -> list[_Run]:
    """Faces along each wall direction: histogram peaks, split at gaps, refitted; a point is used once."""
    free = np.ones(len(xy), bool)
    runs: list[_Run] = []
    band = settings.face_band_m
    for m, pids in directions:
        t = np.array([-m[1], m[0]])
        off = xy @ m
        lo = off.min()
        bins = np.floor((off - lo) / 0.01).astype(np.int64)
        counts = np.bincount(bins[free], minlength=bins.max() + 1).astype(np.float64)
        smooth = np.convolve(counts, np.ones(5), mode="same")  # ±2 cm
        # local maxima of the smoothed histogram (a face is a peak a few bins wide), strongest first
        left = np.concatenate([[-1.0, -1.0], smooth[:-2]])
        right = np.concatenate([smooth[2:], [-1.0, -1.0]])
        near_l = np.concatenate([[-1.0], smooth[:-1]])
        near_r = np.concatenate([smooth[1:], [-1.0]])
        is_peak = (smooth >= near_l) & (smooth > near_r) & (smooth >= left) & (smooth > right)
        is_peak &= smooth >= settings.min_density * settings.min_wall_m
        peaks = np.flatnonzero(is_peak)[np.argsort(-smooth[is_peak])]
        by_offset = np.argsort(off)
        sorted_off = off[by_offset]
        for i in peaks:
            centre = lo + (i + 0.5) * 0.01
            # the points a line within 1 degree of this direction can reach (a 12 m wall: 21 cm)
            a, b = np.searchsorted(sorted_off, [centre - band - 0.25, centre + band + 0.25])
            window = by_offset[a:b]
            window = window[free[window]]
            idx = window[np.abs(off[window] - centre) <= band]
            if len(idx) < settings.min_density * settings.min_wall_m:
                continue
            line = _line_runs(xy, idx, window, settings, pids, m)
            if line:  # one line through the peak, its pieces along it
                for run in line:
                    runs.append(run)
                    free[run.idx] = False
                continue
            # else the peak holds faces of several lines (a few cm apart, slightly turned): one at a time
            s = xy[idx] @ t
            order = np.argsort(s)
            idx, s = idx[order], s[order]
            for a, b in _split(s, settings.min_opening_m):
                if s[b - 1] - s[a] < settings.min_wall_m or b - a < settings.min_density * settings.min_wall_m:
                    continue
                run = _fit_run(xy, idx[a:b], free, settings, pids, m)
                if run is not None:
                    runs.append(run)
                    free[run.idx] = False
    return runs


def _line_runs(xy, idx, window, settings, pids, family) -> list[_Run]:
    """The pieces of one face line through a peak's points: the line fitted to all of them (trimmed),
    its band's points split at gaps of min_opening_m, each piece long, dense and straight enough.
    A sparse stretch (a far end seen at a grazing angle) is kept on the line the rest of it gives.
    ``window``: the free points the line may take. Empty when the line is off its family's direction
    (the peak is not one line)."""
    if len(idx) < 3:
        return []
    c, t = _tls_line(xy[idx])
    if abs(t @ family) > math.sin(math.radians(settings.direction_tol_deg)):
        return []
    n = np.array([-t[1], t[0]])
    near = window[np.abs((xy[window] - c) @ n) <= settings.face_band_m]
    c, t = _tls_line(xy[near])
    if abs(t @ family) > math.sin(math.radians(settings.direction_tol_deg)):
        return []
    if t @ np.array([1.0, 1e-9]) < 0:  # a fixed sense for each direction, so pieces line up
        t = -t
    n = np.array([-t[1], t[0]])
    near = window[np.abs((xy[window] - c) @ n) <= settings.face_band_m]
    s = (xy[near] - c) @ t
    order = np.argsort(s)
    near, s = near[order], s[order]
    out = []
    for a, b in _split(s, settings.min_opening_m):
        length = float(s[b - 1] - s[a])
        if length < settings.min_wall_m or b - a < settings.min_density * max(length, settings.min_wall_m):
            continue
        if not _straight_everywhere(xy[near[a:b]], c, t):
            continue
        out.append(_Run(c=c, t=t, n=n, s0=float(s[a]), s1=float(s[b - 1]), idx=near[a:b], plane_ids=list(pids),
                        occupied=s[a:b].copy()))
    return out


def _fit_run(xy, idx, free, settings, pids, family) -> _Run | None:
    """Refit a candidate run twice (line, then its band's points); None when too short, sparse, not
    straight or off its family's direction (points of a wall of another direction crossing the band)."""
    for _ in range(2):
        if len(idx) < 3:
            return None
        c, t = _tls_line(xy[idx])
        n = np.array([-t[1], t[0]])
        s_all = (xy - c) @ t
        near = free & (np.abs((xy - c) @ n) <= settings.face_band_m)
        near &= (s_all >= s_all[idx].min() - 0.05) & (s_all <= s_all[idx].max() + 0.05)
        idx = np.flatnonzero(near)
    s = (xy[idx] - c) @ t
    order = np.argsort(s)
    idx, s = idx[order], s[order]
    # the band may reach past a gap: keep the longest piece only
    pieces = _split(s, settings.min_opening_m)
    a, b = max(pieces, key=lambda ab: s[ab[1] - 1] - s[ab[0]])
    idx, s = idx[a:b], s[a:b]
    length = float(s[-1] - s[0]) if len(s) else 0.0
    if length < settings.min_wall_m or len(s) < settings.min_density * max(length, settings.min_wall_m):
        return None
    c, t = _tls_line(xy[idx])
    if abs(t @ family) > math.sin(math.radians(settings.direction_tol_deg)):
        return None
    if t @ np.array([1.0, 1e-9]) < 0:  # a fixed sense for each direction, so pieces line up
        t = -t
    n = np.array([-t[1], t[0]])
    if not _straight_everywhere(xy[idx], c, t):
        return None
    s = np.sort((xy[idx] - c) @ t)
    return _Run(c=c, t=t, n=n, s0=float(s[0]), s1=float(s[-1]), idx=idx, plane_ids=list(pids), occupied=s)


def _straight_everywhere(p: np.ndarray, c: np.ndarray, t: np.ndarray, *, chunk_m: float = 0.4,
                         max_deg: float = 5.0) -> bool:
    """Every stretch of a face runs along it: the points in most chunk_m stretches lie along t (within
    max_deg). A wall of another direction crossing a face's band leaves short streaks at its own angle,
    which a fit of all of them together would hide (they fill the band evenly, along it); a face seen
    twice a centimetre apart (two registered positions) stays two lines along t."""
    s = (p - c) @ t
    k = np.floor((s - s.min()) / chunk_m).astype(np.int64)
    good = total = 0
    for j in np.unique(k):
        q = p[k == j]
        # a few columns of a far face (a rotary head's points stand in vertical lines, one spot in
        # plan each) tell no direction
        if len(q) < 8 or np.ptp((q - c) @ t) < 0.25 * chunk_m:
            continue
        q = q - q.mean(axis=0)
        _, sv, vt = np.linalg.svd(q, full_matrices=False)
        total += 1
        good += abs(vt[0] @ np.array([-t[1], t[0]])) <= math.sin(math.radians(max_deg))
    return total == 0 or good >= 0.6 * total


def _overlap(a: _Run, b: _Run) -> float:
    """Overlap of two parallel runs along a's line, metres."""
    b0 = (b.c + b.s0 * b.t - a.c) @ a.t
    b1 = (b.c + b.s1 * b.t - a.c) @ a.t
    lo, hi = sorted((b0, b1))
    return min(a.s1, hi) - max(a.s0, lo)


def _walls(runs: list[_Run], xy: np.ndarray, settings: FloorPlanSettings, positions=None) -> list[Wall]:
    pieces = _pair_faces(runs, xy, settings, positions)
    return _merge_collinear(pieces, xy, settings)


def _pair_faces(runs, xy, settings, positions=None):
    """Two-face pieces (parallel runs a wall's thickness apart, solid between) and one-face ones.

    Returns dicts: line centre c, direction t, normal n, s0, s1 (along t from c), thickness, faces,
    plane ids, the occupied s of its points, and (one face) which side it was seen from."""
    used = set()
    pieces = []
    order = sorted(range(len(runs)), key=lambda k: -(runs[k].s1 - runs[k].s0))
    for i in order:
        if i in used:
            continue
        a = runs[i]
        best = None
        for j in order:
            if j == i or j in used:
                continue
            b = runs[j]
            if abs(a.t @ b.t) < math.cos(math.radians(1.0)):
                continue
            gap = (b.c - a.c) @ a.n
            if not settings.min_thickness_m <= abs(gap) <= settings.max_thickness_m:
                continue
            ov = _overlap(a, b)
            if ov < 0.5 * min(a.s1 - a.s0, b.s1 - b.s0):
                continue
            # solid between the faces: (almost) no points of the slab strictly inside
            rel = xy - a.c
            s, d = rel @ a.t, rel @ a.n
            lo, hi = sorted((0.0, gap))
            inside = (d > lo + settings.face_band_m) & (d < hi - settings.face_band_m)
            # (the jambs of an opening at the ends stand between the faces: leave 5 cm at each end)
            ends = sorted(((b.c + b.s0 * b.t - a.c) @ a.t, (b.c + b.s1 * b.t - a.c) @ a.t))
            inside &= (s > max(a.s0, ends[0]) + 0.05) & (s < min(a.s1, ends[1]) - 0.05)
            if inside.sum() > 0.05 * (len(a.idx) + len(b.idx)):
                continue
            if best is None or abs(gap) < abs(best[1]):
                best = (j, gap)
        if best is None:
            pieces.append(_one_face_piece(a, xy, positions))
            used.add(i)
            continue
        j, gap = best
        b = runs[j]
        used.update((i, j))
        t = a.t + (b.t if a.t @ b.t > 0 else -b.t)
        t /= np.linalg.norm(t)
        n = np.array([-t[1], t[0]])
        c = (a.c + b.c) / 2
        thickness = abs((b.c - a.c) @ n)
        occ = np.sort(np.concatenate([(xy[a.idx] - c) @ t, (xy[b.idx] - c) @ t]))
        pieces.append({"c": c - (c @ n - (a.c @ n + b.c @ n) / 2) * n, "t": t, "n": n, "s0": float(occ[0]),
                       "s1": float(occ[-1]), "thickness": float(thickness), "faces": 2,
                       "plane_ids": a.plane_ids + b.plane_ids, "occupied": occ, "outward": None,
                       "idx": np.concatenate([a.idx, b.idx])})
    return pieces


def _one_face_piece(a: _Run, xy: np.ndarray, positions: np.ndarray | None) -> dict:
    """A face seen from one side: the seen side is the side of the scan positions facing it (the
    nearer weigh more), else where more of the slab's other points lie."""
    plus = minus = 0.0
    if positions is not None and len(positions):
        rel = positions - a.c
        s, d = rel @ a.t, rel @ a.n
        near = (s > a.s0 - 2.0) & (s < a.s1 + 2.0) & (np.abs(d) > 0.05)
        w = 1.0 / (1.0 + np.abs(d[near]))
        plus, minus = float(w[d[near] > 0].sum()), float(w[d[near] < 0].sum())
    if plus == minus:
        rel = xy - a.c
        s, d = rel @ a.t, rel @ a.n
        along = (s > a.s0) & (s < a.s1)
        plus = float((along & (d > 0.1) & (d < 20.0)).sum())
        minus = float((along & (d < -0.1) & (d > -20.0)).sum())
    outward = -a.n if plus >= minus else a.n
    return {"c": a.c, "t": a.t, "n": a.n, "s0": a.s0, "s1": a.s1, "thickness": 0.0, "faces": 1,
            "plane_ids": a.plane_ids, "occupied": a.occupied, "outward": outward, "idx": a.idx}


def _adopt_faces(pieces, settings) -> None:
    """A one-face piece on the line of a two-face wall's face is that wall where its other face was
    not seen (from far, at a grazing angle): it becomes a two-face piece of that thickness, in place."""
    two = [p for p in pieces if p["faces"] == 2]
    for p in pieces:
        if p["faces"] != 1:
            continue
        for q in two:
            if abs(p["t"] @ q["t"]) < math.cos(math.radians(1.0)):
                continue
            d = (p["c"] - q["c"]) @ q["n"]
            if abs(abs(d) - q["thickness"] / 2) > settings.face_band_m:
                continue
            p["c"] = p["c"] - np.sign(d) * (q["thickness"] / 2) * q["n"]
            if p["t"] @ q["t"] < 0:  # the same line walked the other way
                p["s0"], p["s1"] = -p["s1"], -p["s0"]
            p["t"], p["n"] = q["t"], q["n"]
            p["faces"], p["thickness"], p["outward"] = 2, q["thickness"], None
            break


def _merge_collinear(pieces, xy, settings) -> list[Wall]:
    """Collinear pieces of one kind, in line order: a gap up to max_opening_m is part of one wall (an
    opening when wide enough and seen through), a wider one separates walls."""
    _adopt_faces(pieces, settings)
    groups: list[list[dict]] = []
    for p in sorted(pieces, key=lambda p: -(p["s1"] - p["s0"])):
        for g in groups:
            q = g[0]
            if (p["faces"] == q["faces"] and abs(p["t"] @ q["t"]) > math.cos(math.radians(1.0))
                    and abs((p["c"] - q["c"]) @ q["n"]) < settings.face_band_m
                    and (p["faces"] == 1 and p["outward"] @ q["outward"] > 0
                         or p["faces"] == 2 and abs(p["thickness"] - q["thickness"]) < settings.face_band_m)):
                g.append(p)
                break
        else:
            groups.append([p])
    walls = []
    for g in groups:
        ref = g[0]
        c, t, n = ref["c"], ref["t"], ref["n"]
        spans = []
        for p in g:
            a = (p["c"] + p["s0"] * p["t"] - c) @ t
            b = (p["c"] + p["s1"] * p["t"] - c) @ t
            spans.append((min(a, b), max(a, b), p))
        spans.sort(key=lambda x: x[0])
        current = [spans[0]]
        for span in spans[1:]:
            gap = span[0] - max(x[1] for x in current)
            if gap > settings.max_opening_m:
                walls.append(_wall_of(current, c, t, n, xy, settings))
                current = [span]
            else:
                current.append(span)
        walls.append(_wall_of(current, c, t, n, xy, settings))
    return walls


def _wall_of(spans, c, t, n, xy, settings) -> Wall:
    """One wall from collinear pieces: one line fitted to all their points (two faces: one direction,
    two offsets, by total least squares on each face's centred points), openings at the gaps."""
    pieces = [p for _, _, p in spans]
    faces = pieces[0]["faces"]
    pts = xy[np.concatenate([p["idx"] for p in pieces])]
    offset0 = float(np.mean([p["c"] @ n for p in pieces]))
    if faces == 2:
        side = (pts @ n - offset0) > 0
        groups = [pts[side], pts[~side]]
    else:
        groups = [pts]
    tt, offsets = _joint_lines(groups, t)
    nn = np.array([-tt[1], tt[0]])
    offset = float(np.mean(offsets))
    thickness = abs(offsets[0] - offsets[1]) if faces == 2 else 0.0
    origin = offset * nn
    s_all = [(xy[p["idx"]] - origin) @ tt for p in pieces]
    order = np.argsort([v.min() for v in s_all])
    spans = [(float(s_all[k].min()), float(s_all[k].max())) for k in order]
    s0, s1 = spans[0][0], max(b for _, b in spans)
    wall = Wall(p0=origin + s0 * tt, p1=origin + s1 * tt, thickness_m=thickness, faces=faces,
                plane_ids=[i for p in pieces for i in p["plane_ids"]], outward=pieces[0]["outward"])
    # openings: gaps between consecutive pieces, at least min_opening_m wide, seen through
    reach = spans[0][1]
    for a, b in spans[1:]:
        if a - reach >= settings.min_opening_m and _seen_through(xy, origin, tt, nn, reach, a):
            wall.openings.append((float(reach - s0), float(a - s0)))
        reach = max(reach, b)
    return wall


def _joint_lines(groups, t) -> tuple[np.ndarray, list[float]]:
    """One direction and an offset per group of points (a wall's faces), by total least squares on each
    group's centred points, trimmed as :func:`_tls_line` trims."""
    keeps = [np.ones(len(g), bool) for g in groups]
    for _ in range(3):
        means = [g[k].mean(axis=0) for g, k in zip(groups, keeps)]
        centred = np.concatenate([g[k] - m for g, k, m in zip(groups, keeps, means)])
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        tt = vt[0] if vt[0] @ t > 0 else -vt[0]
        nn = np.array([-tt[1], tt[0]])
        res = [np.abs((g - m) @ nn) for g, m in zip(groups, means)]
        med = float(np.median(np.concatenate([r[k] for r, k in zip(res, keeps)])))
        limit = max(3.0 * 1.4826 * med, 0.004)
        new = [r <= limit for r in res]
        if any(k.sum() < 3 for k in new) or all(np.array_equal(a, b) for a, b in zip(new, keeps)):
            break
        keeps = new
    return tt, [float(m @ nn) for m in means]


def _seen_through(xy, origin, t, n, s0, s1) -> bool:
    """An opening lets the scanner see past the wall line: slab points beyond it on both sides, within
    the gap's span (an unseen stretch of an outer wall has nothing behind it)."""
    rel = xy - origin
    s, d = rel @ t, rel @ n
    inside = (s > s0 + 0.05) & (s < s1 - 0.05)
    return bool((inside & (d > 0.2)).sum() >= 3 and (inside & (d < -0.2)).sum() >= 3)


def _join_ends(walls: list[Wall], settings: FloorPlanSettings) -> None:
    """Extend each wall end that stops short of another wall (within join_m) onto its line: a two-face
    wall onto the other's centre line, a face onto the other's face; bands then overlap at the joint."""
    ends = []
    for i, w in enumerate(walls):
        for k in (0, 1):
            best = None
            end = w.p0 if k == 0 else w.p1
            out = -w.direction if k == 0 else w.direction
            for j, v in enumerate(walls):
                # any wall that is not (nearly) parallel: two walls at 18.5 deg meet too
                if j == i or abs(w.direction @ v.direction) > math.cos(math.radians(5.0)):
                    continue
                vn = np.array([-v.direction[1], v.direction[0]])
                # onto v's line: its centre line (two faces) or its face (one face)
                along = ((v.p0 - end) @ vn) / (out @ vn)
                if not -0.2 <= along <= settings.join_m:
                    continue
                hit = end + along * out
                sv = (hit - v.p0) @ v.direction
                if not -settings.join_m <= sv <= v.length_m + settings.join_m:
                    continue
                # how far its band must run past the joint to overlap v's band
                # (a face meeting a face closes the outer corner square; a thick wall meeting a face
                # goes half way into its band, so a slanted one does not stick out beyond it)
                cap = 0.0 if v.faces == 2 else ONE_FACE_BAND_M if w.faces == 1 else ONE_FACE_BAND_M / 2
                if best is None or abs(along) < abs(best[0]):
                    best = (along, hit, cap)
            ends.append((i, k, best))
    for i, k, best in ends:
        if best is None:
            continue
        _, hit, cap = best
        w = walls[i]
        shift = (hit - (w.p0 if k == 0 else w.p1)) @ w.direction
        for o in range(len(w.openings)):  # openings are measured from p0
            if k == 0:
                w.openings[o] = (w.openings[o][0] - shift, w.openings[o][1] - shift)
        if k == 0:
            w.p0 = hit
        else:
            w.p1 = hit
        w.caps[k] = cap


def _rooms(walls: list[Wall]) -> tuple[list[np.ndarray], list[float]]:
    """Free floor bounded by walls (openings closed): pieces of the plan's box not touching its edge."""
    import shapely
    from shapely.geometry import Polygon, box
    from shapely.geometry.polygon import orient

    if not walls:
        return [], []
    solid = shapely.union_all([w.band(one_face_m=ROOM_BAND_M) for w in walls])
    x0, y0, x1, y1 = solid.bounds
    frame = box(x0 - 1.0, y0 - 1.0, x1 + 1.0, y1 + 1.0)
    free = frame.difference(solid)
    parts = list(free.geoms) if hasattr(free, "geoms") else [free]
    rings, areas = [], []
    for part in parts:
        if not isinstance(part, Polygon) or part.area < 1.0:
            continue
        if part.exterior.intersects(frame.exterior):
            continue  # the outside
        areas.append(float(part.area))
        part = orient(part.simplify(0.001), sign=1.0)
        rings.append(np.asarray(part.exterior.coords[:-1], np.float64))
    order = np.argsort([-a for a in areas])
    return [rings[k] for k in order], [areas[k] for k in order]


def floor_plan_summary(plan) -> dict:
    """summary.json's "floor_plan": the counts and the cut."""
    return {"cut_height_m": plan.cut_height_m, "floor_m": plan.floor_m, "walls": len(plan.walls),
            "openings": len(plan.openings()), "rooms": len(plan.rooms),
            "area_m2": float(sum(plan.room_areas_m2)), "warnings": list(plan.warnings)}
