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

Every length is a building's at qD = 5 cm times qD / 5 cm (:class:`FloorPlanSettings`): a cloud and its
qD scaled by s give the plan scaled by s. A wall whose footprint comes out degenerate (ends not finite,
no length, no thickness or side) is dropped and counted (:func:`degenerate_reason`), never handed to
shapely. The 2-D geometry of step 6 uses shapely (``lvlgpu[plan]``). Everything here is host numpy, float64.
Files (floor-plan.json / .svg / .dxf) are written by :mod:`lvlgpu.io.floorplan`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from lvlgpu.errors import InputError

log = logging.getLogger(__name__)

REFERENCE_QD_M = 0.05   # the qD the building lengths below are given at; every default scales with qD
ONE_FACE_BAND_M = 0.10  # how thick a wall seen from one side is drawn (outwards from its face), at 5 cm qD
ROOM_BAND_M = 0.01      # ... and how thick it counts for the rooms (a free-standing face takes no floor)
MIN_ROOM_M2 = 1.0       # smaller free pieces are not rooms (at 5 cm qD; scales with qD squared)

# A building's lengths at qD 5 cm (FloorPlanSettings' defaults, each scaled by qD / 5 cm)
_BUILDING = {"cut_height_m": 1.0, "slab_m": 0.30, "face_band_m": 0.04, "min_opening_m": 0.6, "max_opening_m": 3.0,
             "min_thickness_m": 0.04, "max_thickness_m": 0.45, "min_wall_m": 0.3, "join_m": 0.35}
_MIN_DENSITY = 8.0  # points per metre at 5 cm qD (divided by the scale: the same points per wall)


@dataclass(frozen=True)
class FloorPlanSettings:
    """How a floor plan is cut (metres, degrees).

    Every length left None is its building value below times ``unit`` = qD / 5 cm (issue 31: a plan
    is scale-free; at qD 5 cm it is the building's): a cloud and its qD shrunk by s give the plan
    shrunk by s. A length given is used as it is (``--floor-plan-height-m 1.2`` is 1.2 m at any qD).

    Attributes:
        cut_height_m: the cut above the floor found (``--floor-plan-height-m``; 1.0 m at 5 cm qD).
        slab_m: thickness of the slab of points around the cut (0.30 m). A rotary head's rows are far
            apart at range (125 rows over 90 deg: 13 cm at 8 m), so a thin slab misses far walls.
        face_band_m: points within this of a face line belong to it (4 cm: wide enough for the spread
            of a face seen from positions registered a centimetre or two apart); faces, walls and
            pieces within it of each other are one.
        min_opening_m: gaps along a wall at least this wide are openings (doors, passages; 0.6 m).
        max_opening_m: wider gaps separate two walls (3 m).
        min_thickness_m, max_thickness_m: two parallel faces this far apart are one wall (4..45 cm).
        min_wall_m: shorter runs are dropped (a jamb, a stray return; 0.3 m).
        min_density: points per metre a run must have (8 at 5 cm qD, divided by ``unit``).
        direction_tol_deg: vertical planes within this are one wall direction.
        join_m: a wall end this close to another wall's line is extended to it (0.35 m).
        qd_m: the qD the lengths follow (None: the planes' own, a PlanesResult's settings.qd_m, else
            5 cm).
    """

    cut_height_m: float | None = None
    slab_m: float | None = None
    face_band_m: float | None = None
    min_opening_m: float | None = None
    max_opening_m: float | None = None
    min_thickness_m: float | None = None
    max_thickness_m: float | None = None
    min_wall_m: float | None = None
    min_density: float | None = None
    direction_tol_deg: float = 1.0
    join_m: float | None = None
    qd_m: float | None = None

    def __post_init__(self):
        for key in (*_BUILDING, "min_density", "direction_tol_deg", "qd_m"):
            v = getattr(self, key)
            if v is None and key != "direction_tol_deg":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                name = {"cut_height_m": "--floor-plan-height-m", "qd_m": "--qd"}.get(key, key)
                raise InputError(f"must be a number > 0, got {v!r}", key=name)

    @property
    def unit(self) -> float:
        """qD / 5 cm: the factor every building length is scaled by (1.0 at the building's qD)."""
        return (self.qd_m or REFERENCE_QD_M) / REFERENCE_QD_M

    def resolved(self, qd_m: float | None = None) -> FloorPlanSettings:
        """Every length a number: the ones left None at the building's value times qD / 5 cm, with
        ``qd_m`` (the planes') where the settings name none."""
        import dataclasses

        qd = self.qd_m if self.qd_m is not None else qd_m if qd_m is not None else REFERENCE_QD_M
        if isinstance(qd, bool) or not isinstance(qd, (int, float)) or not math.isfinite(qd) or qd <= 0:
            raise InputError(f"must be a number > 0, got {qd!r}", key="--qd")
        unit = qd / REFERENCE_QD_M
        filled = {k: v * unit for k, v in _BUILDING.items() if getattr(self, k) is None}
        if self.min_density is None:
            filled["min_density"] = _MIN_DENSITY / unit
        return dataclasses.replace(self, qd_m=qd, **filled)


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
        """Unit p0 -> p1 ((0, 0) for a wall of no length: see :func:`degenerate_reason`)."""
        d = np.asarray(self.p1, np.float64) - np.asarray(self.p0, np.float64)
        norm = float(np.linalg.norm(d))
        return d / norm if norm > 0 and math.isfinite(norm) else np.zeros(2)

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.asarray(self.p1, np.float64) - np.asarray(self.p0, np.float64)))

    def band(self, *, with_caps: bool = True, one_face_m: float = ONE_FACE_BAND_M):
        """The wall's footprint (shapely Polygon): ±thickness/2 about a two-face wall's line, a
        one-face wall's ``one_face_m`` outwards from its face; an empty Polygon for a degenerate
        wall (:func:`degenerate_reason`), which has no footprint."""
        from shapely.geometry import Polygon

        if degenerate_reason(self) is not None or not (math.isfinite(one_face_m) and one_face_m > 0):
            return Polygon()
        t = self.direction
        n = np.array([-t[1], t[0]])
        if self.faces == 2:
            lo, hi = -self.thickness_m / 2, self.thickness_m / 2
        else:
            sign = 1.0 if np.asarray(self.outward, np.float64) @ n > 0 else -1.0
            lo, hi = sorted((0.0, sign * one_face_m))
        c0, c1 = (_cap(c) for c in self.caps) if with_caps else (0.0, 0.0)
        a = np.asarray(self.p0, np.float64) - c0 * t
        b = np.asarray(self.p1, np.float64) + c1 * t
        return Polygon([a + lo * n, b + lo * n, b + hi * n, a + hi * n])


def _cap(c) -> float:
    """A cap as drawn: a finite length >= 0 (anything else draws none)."""
    try:
        c = float(c)
    except (TypeError, ValueError):
        return 0.0
    return c if math.isfinite(c) and c > 0 else 0.0


def degenerate_reason(w, *, min_length_m: float = 0.0) -> str | None:
    """Why a wall has no footprint a plan can draw, or None when it has one.

    Degenerate: ends that are not two finite plan points, ends ``min_length_m`` or less apart (zero
    length, near-duplicate ends; at least 1e-9 of the coordinates' size), a thickness that is not
    finite or (two faces) not > 0, faces other than 1 or 2, or a one-face wall without a finite
    outward normal off its line. Such a wall would give shapely/GEOS a ring that does not close
    (NaN) or a polygon of no area.
    """
    try:
        p0, p1 = (np.asarray(p, np.float64) for p in (w.p0, w.p1))
    except (TypeError, ValueError):
        return "ends that are not numbers"
    if p0.shape != (2,) or p1.shape != (2,) or not (np.all(np.isfinite(p0)) and np.all(np.isfinite(p1))):
        return "ends that are not finite plan points"
    length = float(np.linalg.norm(p1 - p0))
    # ends a few float roundings apart tell no direction (1e-9 of the coordinates' size)
    rounding = 1e-9 * max(1.0, float(np.abs(p0).max()), float(np.abs(p1).max()))
    if not math.isfinite(length) or length <= max(min_length_m, rounding):
        return f"ends {length:.3g} m apart"
    if w.faces not in (1, 2):
        return f"{w.faces!r} faces"
    try:
        thickness = float(w.thickness_m)
    except (TypeError, ValueError):
        return "a thickness that is not a number"
    if not math.isfinite(thickness) or thickness < 0 or (w.faces == 2 and thickness <= 0):
        return f"thickness {thickness:g} m"
    if w.faces == 1:
        if w.outward is None:
            return "one face and no side it was seen from"
        try:
            out = np.asarray(w.outward, np.float64)
        except (TypeError, ValueError):
            return "an outward normal that is not numbers"
        d = (p1 - p0) / length
        if out.shape != (2,) or not np.all(np.isfinite(out)) or abs(float(out @ np.array([-d[1], d[0]]))) < 1e-9:
            return "an outward normal that is not finite or lies along it"
    return None


def drop_degenerate(walls, *, min_length_m: float = 0.0, warnings: list[str] | None = None) -> tuple[list, int]:
    """(the walls that have a footprint, how many were dropped); each dropped one is logged (and
    added to ``warnings``) with why. Openings of a kept wall outside it or not finite are dropped
    too, and non-finite caps drawn as none."""
    kept, dropped = [], 0
    for k, w in enumerate(walls):
        why = degenerate_reason(w, min_length_m=min_length_m)
        if why is not None:
            dropped += 1
            log.warning("floor plan: wall %d dropped (%s)", k, why)
            continue
        length = w.length_m
        good = []
        for o in w.openings:
            try:
                s0, s1 = (float(v) for v in o)
            except (TypeError, ValueError):
                continue
            if math.isfinite(s0) and math.isfinite(s1):
                s0, s1 = max(min(s0, s1), 0.0), min(max(s0, s1), length)
                if s1 > s0:
                    good.append((s0, s1))
        w.openings = good
        w.caps = [_cap(c) for c in (list(w.caps) + [0.0, 0.0])[:2]]
        kept.append(w)
    if dropped and warnings is not None:
        warnings.append(f"{dropped} degenerate wall(s) dropped (no length, or ends that are not finite)")
    return kept, dropped


@dataclass
class FloorPlan:
    """What :func:`floor_plan` found (plan coordinates, metres).

    ``dropped_walls``: degenerate walls left out (:func:`degenerate_reason`); ``unit``: qD / 5 cm,
    the scale its drawing lengths follow (a one-face wall's band, the SVG's pixels per metre);
    ``parts``: where the campaign fell into parts, one dict per part (``part`` numbered from 1,
    ``inputs``, ``file`` of its own plan or None, ``error``), else empty."""

    up: np.ndarray
    x_axis: np.ndarray
    floor_m: float
    cut_height_m: float
    walls: list[Wall]
    rooms: list[np.ndarray]           # (V, 2) counter-clockwise rings
    room_areas_m2: list[float]
    positions: list[tuple[int, np.ndarray]]
    warnings: list[str] = field(default_factory=list)
    dropped_walls: int = 0
    unit: float = 1.0
    parts: list[dict] = field(default_factory=list)

    def checked(self) -> FloorPlan:
        """A copy fit to draw and write: degenerate walls dropped (and counted), openings clipped to
        their wall, non-finite positions and rooms that are not finite rings of 3 or more left out.
        The writers and :meth:`to_json` draw this; a plan :func:`floor_plan` made is unchanged by it."""
        import dataclasses

        walls = [dataclasses.replace(w, openings=list(w.openings), caps=list(w.caps)) for w in self.walls]
        walls, dropped = drop_degenerate(walls)
        rooms, areas = [], []
        for ring, area in zip(self.rooms, self.room_areas_m2):
            r = np.asarray(ring, np.float64)
            if (r.ndim == 2 and r.shape[1] == 2 and len(r) >= 3 and np.all(np.isfinite(r))
                    and math.isfinite(float(area))):
                rooms.append(r)
                areas.append(float(area))
        positions = [(i, np.asarray(p, np.float64)) for i, p in self.positions
                     if np.asarray(p, np.float64).shape == (2,) and np.all(np.isfinite(np.asarray(p, np.float64)))]
        unit = float(self.unit) if math.isfinite(float(self.unit)) and self.unit > 0 else 1.0
        return dataclasses.replace(self, walls=walls, rooms=rooms, room_areas_m2=areas, positions=positions,
                                   dropped_walls=int(self.dropped_walls) + dropped, unit=unit,
                                   warnings=list(self.warnings), parts=[dict(p) for p in self.parts])

    def openings(self) -> list[dict]:
        out = []
        for k, w in enumerate(self.walls):
            for s0, s1 in w.openings:
                out.append({"wall": k, "p0": _xy(w.p0 + s0 * w.direction), "p1": _xy(w.p0 + s1 * w.direction),
                            "width_m": float(s1 - s0)})
        return out

    def to_json(self) -> dict:
        """The floor-plan.json document (CONVENTIONS.md), of :meth:`checked`."""
        plan = self.checked()
        part_of = {int(k): p["part"] for p in plan.parts for k in p.get("inputs", [])}
        doc = {
            "up": _list(plan.up), "x_axis": _list(plan.x_axis), "floor_m": float(plan.floor_m),
            "cut_height_m": float(plan.cut_height_m),
            "walls": [{"p0": _xy(w.p0), "p1": _xy(w.p1), "thickness_m": float(w.thickness_m), "faces": int(w.faces),
                       "length_m": w.length_m, "plane_ids": sorted(set(int(i) for i in w.plane_ids))}
                      for w in plan.walls],
            "openings": plan.openings(),
            "rooms": [{"polygon": [_xy(p) for p in ring], "area_m2": float(a)}
                      for ring, a in zip(plan.rooms, plan.room_areas_m2)],
            "positions": [{"input": int(i), "xy": _xy(p), **({"part": part_of[int(i)]} if int(i) in part_of else {})}
                          for i, p in plan.positions],
            "dropped_walls": int(plan.dropped_walls),
            "qd_m": float(plan.unit * REFERENCE_QD_M),  # the qD its lengths followed
            "warnings": list(plan.warnings),
        }
        if plan.parts:
            doc["parts"] = plan.parts
        return doc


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
               cut_height_m: float | None = None, plane_records=None) -> FloorPlan:
    """The floor plan of a cloud from its planes.

    Args:
        points: (N, 3) the cloud (metres), the one the planes were found in; rows that are not
            finite are left out.
        planes: a PlanesResult, or planes.json records (normal, offset_m, points, id); records
            without a finite, non-zero normal and a finite offset are left out (with a warning).
        up: (3,) the up direction (default: the PlanesResult's, else +z).
        positions: scan head positions (K, 3) in the cloud's frame, or None (an entry None: not placed).
        settings: the cut (default FloorPlanSettings(): the building's lengths scaled by the planes'
            qD / 5 cm); ``cut_height_m`` overrides its cut height.
        plane_records: the planes the walls' ``plane_ids`` name (default: ``planes``), e.g. the
            merged cloud's planes.json for the plan of one part of a campaign.

    Returns:
        A :class:`FloorPlan`; walls whose footprint came out degenerate are dropped and counted
        (``dropped_walls``, a warning).

    Raises:
        InputError: no vertical plane, or no points at the cut (key "--floor-plan-height-m"), or a
            position that is not a finite (x, y, z).
    """
    settings = settings or FloorPlanSettings()
    if cut_height_m is not None:
        import dataclasses

        settings = dataclasses.replace(settings, cut_height_m=cut_height_m)
    settings = settings.resolved(_planes_qd(planes))
    unit = settings.unit
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(f"points: expected (N, 3) with N >= 1, got {pts.shape}", key="points")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        pts = pts[finite]
        if len(pts) == 0:
            raise InputError("points: none is finite", key="points")
    if up is None:
        up = planes.up if hasattr(planes, "up") else (0.0, 0.0, 1.0)
    u, ex, ey = plan_axes(up)
    warnings: list[str] = []
    records = _usable_records(_records(planes), warnings)
    height = pts @ u
    floor_m = _floor_height(records, u, height, warnings)
    cut = floor_m + settings.cut_height_m
    slab = np.abs(height - cut) <= settings.slab_m / 2
    xy = _without_far_strays(np.stack([pts[slab] @ ex, pts[slab] @ ey], 1))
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
    min_length = _MIN_WALL_FRACTION * settings.min_wall_m
    walls, dropped = drop_degenerate(_walls(runs, xy, settings, pos_xy), min_length_m=min_length)
    walls = _without_edge_on_strays(walls, settings)
    _join_ends(walls, settings, min_length_m=min_length)
    walls, more = drop_degenerate(walls, min_length_m=min_length)
    dropped += more
    if dropped:
        warnings.append(f"{dropped} degenerate wall(s) dropped (no length, or ends that are not finite)")
    named = records if plane_records is None else _usable_records(_records(plane_records), [])
    _name_planes(walls, named, u, ex, ey, settings)
    rooms, areas = _rooms(walls, unit=unit)
    log.info("floor plan at %.2f m (floor %.3f m): %d walls, %d openings, %d rooms", cut, floor_m, len(walls),
             sum(len(w.openings) for w in walls), len(rooms))
    return FloorPlan(up=u, x_axis=ex, floor_m=floor_m, cut_height_m=settings.cut_height_m, walls=walls,
                     rooms=rooms, room_areas_m2=areas, positions=pos, warnings=warnings, dropped_walls=dropped,
                     unit=unit)


# a wall shorter than this share of min_wall_m after its ends are joined has no direction to draw
_MIN_WALL_FRACTION = 1.0 / 30.0


def _planes_qd(planes) -> float | None:
    """The qD the planes were found at (a PlanesResult's settings), or None."""
    qd = getattr(getattr(planes, "settings", None), "qd_m", None)
    return float(qd) if isinstance(qd, (int, float)) and math.isfinite(qd) and qd > 0 else None


def _usable_records(records, warnings: list[str]) -> list[dict]:
    """The plane records with a finite, non-zero 3-vector normal and a finite offset (the others
    cannot be cut; each is counted in a warning)."""
    out, bad = [], 0
    for r in records:
        try:
            n = np.asarray(r["normal"], np.float64)
            d = float(r["offset_m"])
        except (KeyError, TypeError, ValueError):
            bad += 1
            continue
        if n.shape != (3,) or not np.all(np.isfinite(n)) or not math.isfinite(d) or np.linalg.norm(n) < 1e-9:
            bad += 1
            continue
        out.append(r)
    if bad:
        warnings.append(f"{bad} plane record(s) without a finite normal and offset left out")
        log.warning("floor plan: %d plane record(s) without a finite normal and offset left out", bad)
    return out


def _id(r, default: int) -> int:
    """A record's planes.json id (``default`` where it has none that is a whole number)."""
    v = r.get("id", default)
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return int(v)
    if isinstance(v, float) and math.isfinite(v) and v == int(v):
        return int(v)
    return default


def _weight(r, *keys) -> float:
    """A record's weight: the first of ``keys`` it has as a finite number > 0, else 1."""
    for k in keys:
        v = r.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0:
            return float(v)
    return 1.0


def _without_far_strays(xy: np.ndarray) -> np.ndarray:
    """The cut's points less strays far outside the rest (beyond the central 99 % by more than its
    own span): one stray point a kilometre off would make the face histograms that long."""
    if len(xy) < 200:
        return xy
    lo, hi = np.percentile(xy, [0.5, 99.5], axis=0)
    span = np.maximum(hi - lo, 1e-9)
    if np.all(xy.max(axis=0) - xy.min(axis=0) <= 4.0 * span):
        return xy
    keep = np.all((xy >= lo - span) & (xy <= hi + span), axis=1)
    return xy[keep]


def _name_planes(walls, records, u, ex, ey, settings) -> None:
    """Each wall's plane_ids: the vertical planes (planes.json ids) lying on one of its faces."""
    planes = []
    for r in records:
        n = np.asarray(r["normal"], np.float64)
        m = np.array([n @ ex, n @ ey])
        if abs(n @ u) > math.sin(math.radians(10.0)) or np.linalg.norm(m) < 1e-9:
            continue
        # n . x = d with x = a ex + b ey + h u: in plan m . (a, b) = d - h (n . u), h ~ the cut
        planes.append((_id(r, len(planes)), m / np.linalg.norm(m), float(r["offset_m"]) / np.linalg.norm(m)))
    for w in walls:
        if degenerate_reason(w) is not None:  # no faces to name planes on
            w.plane_ids = []
            continue
        t = w.direction
        nn = np.array([-t[1], t[0]])
        mid = (np.asarray(w.p0, np.float64) + np.asarray(w.p1, np.float64)) / 2
        faces = [mid + nn * w.thickness_m / 2, mid - nn * w.thickness_m / 2] if w.faces == 2 else [mid]
        w.plane_ids = sorted({pid for pid, m, d in planes for f in faces
                              if abs(m @ nn) > math.cos(math.radians(2.0)) and abs(m @ f - d) <= settings.face_band_m})


def _floor_height(records, u, height, warnings) -> float:
    horizontal = []
    for r in records:
        n = np.asarray(r["normal"], np.float64)
        c = float(n @ u)
        if abs(c) > math.cos(math.radians(5.0)):
            horizontal.append((float(r["offset_m"]) / c, _weight(r, "area_m2", "points")))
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
        if np.linalg.norm(m) < 1e-12:
            continue
        m /= np.linalg.norm(m)
        cand.append((_weight(r, "points", "area_m2"), m, _id(r, len(cand))))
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


def _tls_line(p: np.ndarray, *, floor_m: float = 0.004) -> tuple[np.ndarray, np.ndarray]:
    """Centre and unit direction of the total-least-squares line through (M, 2) points, trimmed: points
    far off the line (a wall it meets at a corner, a jamb, inside the face band) are left out (farther
    than 3 robust sigmas and ``floor_m``)."""
    keep = np.ones(len(p), bool)
    for _ in range(3):
        c = p[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(p[keep] - c, full_matrices=False)
        res = np.abs((p - c) @ np.array([-vt[0][1], vt[0][0]]))
        limit = max(3.0 * 1.4826 * float(np.median(res[keep])), floor_m)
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
    bin_m = 0.01 * settings.unit  # 1 cm at 5 cm qD
    for m, pids in directions:
        t = np.array([-m[1], m[0]])
        off = xy @ m
        lo = off.min()
        bins = np.floor((off - lo) / bin_m).astype(np.int64)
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
            centre = lo + (i + 0.5) * bin_m
            # the points a line within 1 degree of this direction can reach (a 12 m wall: 21 cm)
            reach = 0.25 * settings.unit
            a, b = np.searchsorted(sorted_off, [centre - band - reach, centre + band + reach])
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
    trim = 0.004 * settings.unit
    c, t = _tls_line(xy[idx], floor_m=trim)
    if abs(t @ family) > math.sin(math.radians(settings.direction_tol_deg)):
        return []
    n = np.array([-t[1], t[0]])
    near = window[np.abs((xy[window] - c) @ n) <= settings.face_band_m]
    if len(near) < 3:
        return []
    c, t = _tls_line(xy[near], floor_m=trim)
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
        if not _straight_everywhere(xy[near[a:b]], c, t, chunk_m=0.4 * settings.unit):
            continue
        out.append(_Run(c=c, t=t, n=n, s0=float(s[a]), s1=float(s[b - 1]), idx=near[a:b], plane_ids=list(pids),
                        occupied=s[a:b].copy()))
    return out


def _fit_run(xy, idx, free, settings, pids, family) -> _Run | None:
    """Refit a candidate run twice (line, then its band's points); None when too short, sparse, not
    straight or off its family's direction (points of a wall of another direction crossing the band)."""
    trim, margin = 0.004 * settings.unit, 0.05 * settings.unit
    for _ in range(2):
        if len(idx) < 3:
            return None
        c, t = _tls_line(xy[idx], floor_m=trim)
        n = np.array([-t[1], t[0]])
        s_all = (xy - c) @ t
        near = free & (np.abs((xy - c) @ n) <= settings.face_band_m)
        near &= (s_all >= s_all[idx].min() - margin) & (s_all <= s_all[idx].max() + margin)
        idx = np.flatnonzero(near)
    if len(idx) < 3:
        return None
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
    c, t = _tls_line(xy[idx], floor_m=trim)
    if abs(t @ family) > math.sin(math.radians(settings.direction_tol_deg)):
        return None
    if t @ np.array([1.0, 1e-9]) < 0:  # a fixed sense for each direction, so pieces line up
        t = -t
    n = np.array([-t[1], t[0]])
    if not _straight_everywhere(xy[idx], c, t, chunk_m=0.4 * settings.unit):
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
        plus, minus = _position_votes(a, positions, unit=settings.unit, window_m=math.inf)
        one_sided = (plus > 0) != (minus > 0)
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
            jamb = 0.05 * settings.unit
            inside &= (s > max(a.s0, ends[0]) + jamb) & (s < min(a.s1, ends[1]) - jamb)
            if inside.sum() > 0.05 * (len(a.idx) + len(b.idx)):
                continue
            # the two faces of one wall are seen from its two sides: where every scan position stands
            # on one side and nothing is seen beyond the far run (an outer wall's face), the near run
            # is that face's points spread (seen edge-on from afar: the range noise, the registration)
            if one_sided:
                out = -1.0 if plus > 0 else 1.0  # along a.n, away from the positions
                far = max(0.0, gap, key=lambda v: out * v)  # the far run's d
                beyond = (out * (d - far) > settings.face_band_m) & (s > a.s0) & (s < a.s1)
                if beyond.sum() <= 0.05 * (len(a.idx) + len(b.idx)):
                    continue
            if best is None or abs(gap) < abs(best[1]):
                best = (j, gap)
        if best is None:
            pieces.append(_one_face_piece(a, xy, positions, unit=settings.unit))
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


def _position_votes(a: _Run, positions, *, unit: float = 1.0, window_m: float = 2.0) -> tuple[float, float]:
    """The weights (1 / (1 m + d)) of the finite scan positions on run ``a``'s +n and -n sides, of
    those within ``window_m`` (times ``unit``) past its ends along it."""
    if positions is None:
        return 0.0, 0.0
    positions = np.asarray(positions, np.float64).reshape(-1, 2)
    positions = positions[np.all(np.isfinite(positions), axis=1)]  # a position not finite tells no side
    if not len(positions):
        return 0.0, 0.0
    rel = positions - a.c
    s, d = rel @ a.t, rel @ a.n
    near = (s > a.s0 - window_m * unit) & (s < a.s1 + window_m * unit) & (np.abs(d) > 0.05 * unit)
    w = 1.0 / (1.0 * unit + np.abs(d[near]))
    return float(w[d[near] > 0].sum()), float(w[d[near] < 0].sum())


def _one_face_piece(a: _Run, xy: np.ndarray, positions: np.ndarray | None, *, unit: float = 1.0) -> dict:
    """A face seen from one side: the seen side is the side of the scan positions facing it (the
    nearer weigh more), else where more of the slab's other points lie (lengths at 5 cm qD, times
    ``unit``)."""
    plus, minus = _position_votes(a, positions, unit=unit)
    if plus == minus:
        rel = xy - a.c
        s, d = rel @ a.t, rel @ a.n
        along = (s > a.s0) & (s < a.s1)
        plus = float((along & (d > 0.1 * unit) & (d < 20.0 * unit)).sum())
        minus = float((along & (d < -0.1 * unit) & (d > -20.0 * unit)).sum())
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


# a short piece lying wholly within this of a longer wall's line (at 5 cm qD, times the unit: 2.5 wall
# thicknesses of 12 cm) is that wall's face seen edge-on from afar
_EDGE_ON_BAND_M = 0.30
_EDGE_ON_DEG = 20.0


def _without_edge_on_strays(walls: list[Wall], settings: FloorPlanSettings) -> list[Wall]:
    """Drop the short pieces that a longer wall's face leaves beside it where seen edge-on from far
    along it: the range noise grows with the depth and spreads the face's points, at a grazing angle,
    into slanted bands a few wall thicknesses wide, whose leftovers (once the face took its own) fit
    short lines of their own (issue 29: up to 21 cm off the face, 15 deg to it).

    A wall is such a piece when it is at most max_opening_m long and half as long as another wall,
    within _EDGE_ON_DEG of it (or, at any angle, with its ends either side of that wall's line: no
    true wall runs through another), and both its ends lie within _EDGE_ON_BAND_M of that wall's
    line and within its span (join_m past its ends). A true wall there would stand a cavity's width
    from the longer one, along it; a short wall on one side of it (a pilaster's side) is kept.
    """
    unit = settings.unit
    band = _EDGE_ON_BAND_M * unit
    keep = []
    lengths = [w.length_m for w in walls]
    for i, w in enumerate(walls):
        stray = False
        if degenerate_reason(w) is None and lengths[i] <= settings.max_opening_m:
            for j, v in enumerate(walls):
                if j == i or lengths[j] < 2.0 * lengths[i] or degenerate_reason(v) is not None:
                    continue
                vn = np.array([-v.direction[1], v.direction[0]])
                ends = np.array([w.p0, w.p1], np.float64) - v.p0
                off, along = ends @ vn, ends @ v.direction
                if abs(w.direction @ v.direction) < math.cos(math.radians(_EDGE_ON_DEG)) and off[0] * off[1] > 0:
                    continue
                if (np.abs(off) <= band).all() and (along >= -settings.join_m).all() \
                        and (along <= lengths[j] + settings.join_m).all():
                    stray = True
                    break
        if not stray:
            keep.append(w)
    if len(keep) < len(walls):
        log.info("floor plan: %d short piece(s) beside longer walls dropped (their faces seen edge-on)",
                 len(walls) - len(keep))
    return keep


def _wall_of(spans, c, t, n, xy, settings) -> Wall:
    """One wall from collinear pieces: one line fitted to all their points (two faces: one direction,
    two offsets, by total least squares on each face's centred points), openings at the gaps."""
    pieces = [p for _, _, p in spans]
    faces = pieces[0]["faces"]
    pts = xy[np.concatenate([p["idx"] for p in pieces])]
    offset0 = float(np.mean([p["c"] @ n for p in pieces]))
    trim = 0.004 * settings.unit
    side = (pts @ n - offset0) > 0
    if faces == 2 and side.any() and not side.all():
        tt, offsets = _joint_lines([pts[side], pts[~side]], t, floor_m=trim)
        offset, thickness = float(np.mean(offsets)), abs(offsets[0] - offsets[1])
    elif faces == 2:
        # one face's points only (faces adopted onto a wall's face line, its other face unseen
        # here): the line on that face, the centre line half the wall's thickness behind it
        thickness = float(np.mean([p["thickness"] for p in pieces]))
        tt, offsets = _joint_lines([pts], t, floor_m=trim)
        behind = -1.0 if side.all() else 1.0  # all on the +n side: the centre is on its -n side
        offset = offsets[0] + behind * thickness / 2
    else:
        tt, offsets = _joint_lines([pts], t, floor_m=trim)
        offset, thickness = float(np.mean(offsets)), 0.0
    nn = np.array([-tt[1], tt[0]])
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
        if a - reach >= settings.min_opening_m and _seen_through(xy, origin, tt, nn, reach, a, unit=settings.unit):
            lo, hi = _opening_edges(xy, s_all, origin, tt, nn, reach, a, thickness=thickness, settings=settings)
            wall.openings.append((float(lo - s0), float(hi - s0)))
        reach = max(reach, b)
    return wall


def _opening_edges(xy, s_faces, origin, t, n, s0, s1, *, thickness, settings) -> tuple[float, float]:
    """The edges of an opening between the last face points at ``s0`` and ``s1`` (metres along ``t``
    from ``origin``; ``xy`` (N, 2) the slab's points, ``s_faces`` the wall's face points' s, ``n``
    the wall's normal, ``thickness`` its thickness, 0 for one face): the scan lines sample a face
    every line spacing, so its last point falls short of the edge by up to one spacing (a door
    measured narrow by up to two; 10 cm at 3 m with lines 2 deg apart).

    Where the reveal (the jamb face, across the wall's thickness at the edge) is in the cut, the edge
    is the median s of its points: those strictly between the faces within max(10 cm, two local
    spacings) of the last face point, either way (its points spread along the wall by their range
    noise, and the last face point may be one of them). Else the edge is moved half the local
    spacing into the gap (the expected shortfall of a uniformly placed last line), the spacing the
    median step between the face's points over the last 0.3 m before the edge (lengths times
    ``unit``). Edges that would cross stay at ``s0``, ``s1``."""
    unit = settings.unit
    faces = np.sort(np.concatenate(s_faces))
    rel = xy - origin
    s, d = rel @ t, rel @ n
    between = np.abs(d) < thickness / 2 - settings.face_band_m / 2 if thickness > 0 else np.zeros(len(xy), bool)
    edges = []
    for edge, into in ((s0, 1.0), (s1, -1.0)):
        side = faces[(faces <= edge + 1e-9) & (faces >= edge - 0.3 * unit)] if into > 0 else \
            faces[(faces >= edge - 1e-9) & (faces <= edge + 0.3 * unit)]
        step = float(np.median(np.diff(side))) if len(side) >= 3 else 0.0
        reach = min(max(2.0 * step, 0.05 * unit), 0.25 * unit, (s1 - s0) / 4)
        span = max(reach, 0.1 * unit)  # both ways: the last face point may be a reveal point's outlier
        jamb = s[between & (s >= edge - span) & (s <= edge + span)]
        if len(jamb) >= 3:
            edges.append(float(np.median(jamb)))
        else:
            edges.append(edge + into * min(step / 2, reach))
    if not edges[0] < edges[1]:
        return s0, s1
    return edges[0], edges[1]


def _joint_lines(groups, t, *, floor_m: float = 0.004) -> tuple[np.ndarray, list[float]]:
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
        limit = max(3.0 * 1.4826 * med, floor_m)
        new = [r <= limit for r in res]
        if any(k.sum() < 3 for k in new) or all(np.array_equal(a, b) for a, b in zip(new, keeps)):
            break
        keeps = new
    return tt, [float(m @ nn) for m in means]


def _seen_through(xy, origin, t, n, s0, s1, *, unit: float = 1.0) -> bool:
    """An opening lets the scanner see past the wall line: slab points beyond it on both sides, within
    the gap's span (an unseen stretch of an outer wall has nothing behind it)."""
    rel = xy - origin
    s, d = rel @ t, rel @ n
    inside = (s > s0 + 0.05 * unit) & (s < s1 - 0.05 * unit)
    return bool((inside & (d > 0.2 * unit)).sum() >= 3 and (inside & (d < -0.2 * unit)).sum() >= 3)


def _join_ends(walls: list[Wall], settings: FloorPlanSettings, *, min_length_m: float = 0.0) -> None:
    """Extend each wall end that stops short of another wall (within join_m) onto its line: a two-face
    wall onto the other's centre line, a face onto the other's face; bands then overlap at the joint.
    A move that would leave the wall ``min_length_m`` long or less, or turn it end for end, is not
    made (two joints pulling a short wall's ends past each other). Degenerate walls
    (:func:`degenerate_reason`) neither move nor take others' ends."""
    unit = settings.unit
    one_face_band = ONE_FACE_BAND_M * unit
    good = [degenerate_reason(w) is None for w in walls]
    for w, ok in zip(walls, good):
        if ok:
            w.p0, w.p1 = np.asarray(w.p0, np.float64), np.asarray(w.p1, np.float64)
            w.caps = [_cap(c) for c in (list(w.caps) + [0.0, 0.0])[:2]]
    ends = []
    for i, w in enumerate(walls):
        for k in (0, 1):
            best = None
            if not good[i]:
                break
            end = w.p0 if k == 0 else w.p1
            out = -w.direction if k == 0 else w.direction
            for j, v in enumerate(walls):
                # any wall that is not (nearly) parallel: two walls at 18.5 deg meet too
                if j == i or not good[j] or abs(w.direction @ v.direction) > math.cos(math.radians(5.0)):
                    continue
                vn = np.array([-v.direction[1], v.direction[0]])
                # onto v's line: its centre line (two faces) or its face (one face)
                along = ((v.p0 - end) @ vn) / (out @ vn)
                if not -0.2 * unit <= along <= settings.join_m:
                    continue
                hit = end + along * out
                sv = (hit - v.p0) @ v.direction
                if not -settings.join_m <= sv <= v.length_m + settings.join_m:
                    continue
                # how far its band must run past the joint to overlap v's band
                # (a face meeting a face closes the outer corner square; a thick wall meeting a face
                # goes half way into its band, so a slanted one does not stick out beyond it)
                cap = 0.0 if v.faces == 2 else one_face_band if w.faces == 1 else one_face_band / 2
                if best is None or abs(along) < abs(best[0]):
                    best = (along, hit, cap)
            ends.append((i, k, best))
    for i, k, best in ends:
        if best is None:
            continue
        _, hit, cap = best
        w = walls[i]
        d = w.direction
        if ((w.p1 - hit) if k == 0 else (hit - w.p0)) @ d <= min_length_m:
            continue  # its ends would meet or cross: the wall stays as it was found there
        shift = (hit - (w.p0 if k == 0 else w.p1)) @ d
        for o in range(len(w.openings)):  # openings are measured from p0
            if k == 0:
                w.openings[o] = (w.openings[o][0] - shift, w.openings[o][1] - shift)
        if k == 0:
            w.p0 = hit
        else:
            w.p1 = hit
        w.caps[k] = cap


def wall_bands(walls, *, one_face_m: float = ONE_FACE_BAND_M, with_caps: bool = True) -> list:
    """The footprints of the walls that have one (shapely Polygons of area > 0, made valid): a
    degenerate wall gives none (:func:`degenerate_reason`)."""
    import shapely

    out = []
    for w in walls:
        b = w.band(one_face_m=one_face_m, with_caps=with_caps)
        if b.is_empty:
            continue
        if not b.is_valid:
            b = shapely.make_valid(b)
        if b.area > 0:
            out.append(b)
    return out


def _rooms(walls: list[Wall], *, unit: float = 1.0) -> tuple[list[np.ndarray], list[float]]:
    """Free floor bounded by walls (openings closed): pieces of the plan's box not touching its edge
    (at least 1 m² times ``unit`` squared); degenerate walls take no floor."""
    import shapely
    from shapely.geometry import Polygon, box
    from shapely.geometry.polygon import orient

    bands = wall_bands(walls, one_face_m=ROOM_BAND_M * unit)
    if not bands:
        return [], []
    solid = shapely.union_all(bands)
    x0, y0, x1, y1 = solid.bounds
    frame = box(x0 - 1.0 * unit, y0 - 1.0 * unit, x1 + 1.0 * unit, y1 + 1.0 * unit)
    free = frame.difference(solid)
    parts = list(free.geoms) if hasattr(free, "geoms") else [free]
    rings, areas = [], []
    for part in parts:
        if not isinstance(part, Polygon) or part.area < MIN_ROOM_M2 * unit * unit:
            continue
        if part.exterior.intersects(frame.exterior):
            continue  # the outside
        areas.append(float(part.area))
        part = orient(part.simplify(0.001 * unit), sign=1.0)
        rings.append(np.asarray(part.exterior.coords[:-1], np.float64))
    order = np.argsort([-a for a in areas])
    return [rings[k] for k in order], [areas[k] for k in order]


def floor_plan_summary(plan) -> dict:
    """summary.json's "floor_plan": the counts and the cut (of :meth:`FloorPlan.checked`), the
    walls dropped as degenerate, and the campaign's parts where it fell into parts."""
    plan = plan.checked()
    out = {"cut_height_m": plan.cut_height_m, "floor_m": plan.floor_m, "walls": len(plan.walls),
           "openings": len(plan.openings()), "rooms": len(plan.rooms),
           "area_m2": float(sum(plan.room_areas_m2)), "dropped_walls": int(plan.dropped_walls),
           "qd_m": float(plan.unit * REFERENCE_QD_M), "warnings": list(plan.warnings)}
    if plan.parts:
        out["parts"] = [dict(p) for p in plan.parts]
    return out
