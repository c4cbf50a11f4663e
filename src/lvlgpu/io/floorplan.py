"""floor-plan.json, floor-plan.svg and floor-plan.dxf of a :class:`lvlgpu.planes.floorplan.FloorPlan`.

All three draw the same geometry (CONVENTIONS.md, floor-plan.json): walls as bands (a two-face wall
its measured thickness, a one-face wall a thin band outside its face) with the openings left as gaps,
rooms as closed polygons with their areas, the scan positions and a scale bar. Plan metres; the SVG
turns y up; the DXF is in metres ($INSUNITS 6) on layers WALLS, WALL_LINES, OPENINGS, ROOMS,
POSITIONS and SCALE. Each file is written atomically. ezdxf comes with ``lvlgpu[plan]``.

Every writer draws :meth:`FloorPlan.checked` (degenerate walls left out and counted, openings
clipped to their wall, non-finite positions and rooms left out), so no wall reaches shapely without
a footprint. Drawing lengths (margins, the one-face band, labels, pixels per metre) follow the
plan's ``unit`` (qD / 5 cm): a plan shrunk with its qD is drawn the same, shrunk.
"""

from __future__ import annotations

import io
import json
import math
from html import escape
from pathlib import Path

import numpy as np

from lvlgpu.io.atomic import write_text_atomic

JSON_NAME, SVG_NAME, DXF_NAME = "floor-plan.json", "floor-plan.svg", "floor-plan.dxf"
_PX_PER_M = 60.0
_MARGIN_M = 0.8


def write_floor_plan(out_dir, plan, *, dxf: bool = True) -> dict[str, Path]:
    """Write OUT/floor-plan.json, floor-plan.svg and (``dxf``) floor-plan.dxf; returns their paths."""
    return write_floor_plan_files(out_dir, plan, stem="floor-plan", dxf=dxf)


def write_floor_plan_files(out_dir, plan, *, stem: str, dxf: bool = True) -> dict[str, Path]:
    """OUT/STEM.json, STEM.svg and (``dxf``) STEM.dxf of one plan (``floor-plan-part-2`` for a
    campaign's second part); returns their paths."""
    out = Path(out_dir)
    plan = plan.checked()
    paths = {"json": out / f"{stem}.json", "svg": out / f"{stem}.svg"}
    write_text_atomic(paths["json"], json.dumps(plan.to_json(), indent=1) + "\n")
    write_text_atomic(paths["svg"], floor_plan_svg(plan))
    if dxf:
        paths["dxf"] = out / f"{stem}.dxf"
        write_text_atomic(paths["dxf"], floor_plan_dxf(plan))
    return paths


def wall_pieces(plan):
    """The walls' footprint with the openings cut out (a shapely geometry; None without a wall
    that has a footprint)."""
    import shapely

    from lvlgpu.planes.floorplan import ONE_FACE_BAND_M, wall_bands

    plan = plan.checked()
    unit = _unit(plan)
    pieces = []
    for w in plan.walls:
        for solid in wall_bands([w], one_face_m=ONE_FACE_BAND_M * unit):
            for s0, s1 in w.openings:
                gap = _opening_box(w, s0, s1, unit=unit)
                solid = solid.difference(gap)
            if not solid.is_empty:
                pieces.append(solid)
    return shapely.union_all(pieces) if pieces else None


def _opening_box(w, s0, s1, *, unit: float = 1.0):
    from shapely.geometry import Polygon

    t = w.direction
    n = np.array([-t[1], t[0]])
    a, b = w.p0 + s0 * t, w.p0 + s1 * t
    h = max(0.5 * unit, float(w.thickness_m))  # wider than any wall band
    return Polygon([a - h * n, b - h * n, b + h * n, a + h * n])


def _unit(plan) -> float:
    u = float(getattr(plan, "unit", 1.0))
    return u if math.isfinite(u) and u > 0 else 1.0


def _polygons(geom):
    """The polygons of a shapely geometry (a collection's lines and points left out)."""
    from shapely.geometry import Polygon

    if geom is None or geom.is_empty:
        return []
    parts = list(geom.geoms) if hasattr(geom, "geoms") else [geom]
    out = []
    for p in parts:
        if hasattr(p, "geoms"):
            out.extend(_polygons(p))
        elif isinstance(p, Polygon) and not p.is_empty:
            out.append(p)
    return out


def _extent(plan):
    unit = _unit(plan)
    pts = [w.p0 for w in plan.walls] + [w.p1 for w in plan.walls] + [p for _, p in plan.positions]
    pts += [p for ring in plan.rooms for p in ring]
    pts = np.asarray(pts, np.float64).reshape(-1, 2) if pts else np.zeros((1, 2))
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(pts):
        pts = np.zeros((1, 2))
    lo, hi = pts.min(axis=0) - _MARGIN_M * unit, pts.max(axis=0) + _MARGIN_M * unit
    lo[1] -= 0.6 * unit  # room for the scale bar
    return lo, hi


def _scale_bar_m(width_m: float) -> float:
    """A round length near a fifth of the plan's width: 0.5, 1, 2 or 5 times a power of ten."""
    target = max(width_m / 5.0, 1e-3)
    base = 10.0 ** math.floor(math.log10(target))
    return max(f * base for f in (1.0, 2.0, 5.0) if f * base <= target) if target >= base else base


def floor_plan_svg(plan) -> str:
    """The plan as one SVG document (metres scaled to _PX_PER_M px over the plan's unit, y up)."""
    plan = plan.checked()
    unit = _unit(plan)
    px = _PX_PER_M / unit
    lo, hi = _extent(plan)
    w_px, h_px = (hi - lo) * px

    def xy(p):
        return f"{(p[0] - lo[0]) * px:.2f},{(hi[1] - p[1]) * px:.2f}"

    def ring_path(coords):
        pts = list(coords)
        return "M" + " L".join(xy(p) for p in pts) + " Z"

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" class="floor-plan" width="{w_px:.0f}" height="{h_px:.0f}" '
           f'viewBox="0 0 {w_px:.2f} {h_px:.2f}" font-family="sans-serif" font-size="12">',
           f'<title>floor plan: cut {plan.cut_height_m:g} m above the floor</title>',
           f'<rect width="{w_px:.2f}" height="{h_px:.2f}" fill="#ffffff"/>', '<g class="rooms">']
    for k, (ring, area) in enumerate(zip(plan.rooms, plan.room_areas_m2)):
        out.append(f'<path d="{ring_path(ring)}" fill="{_room_colour(k)}" stroke="none"/>')
    out.append("</g><g class=\"walls\">")
    for poly in _polygons(wall_pieces(plan)):
        d = ring_path(poly.exterior.coords[:-1]) + "".join(" " + ring_path(r.coords[:-1]) for r in poly.interiors)
        out.append(f'<path d="{d}" fill="#222222" fill-rule="evenodd" stroke="none"/>')
    out.append('</g><g class="openings" stroke="#c0392b" stroke-width="1.5" stroke-dasharray="4 3">')
    for o in plan.openings():
        out.append(f'<line x1="{xy(o["p0"]).split(",")[0]}" y1="{xy(o["p0"]).split(",")[1]}" '
                   f'x2="{xy(o["p1"]).split(",")[0]}" y2="{xy(o["p1"]).split(",")[1]}"/>')
    out.append('</g><g class="labels" text-anchor="middle" fill="#333333">')
    for k, (ring, area) in enumerate(zip(plan.rooms, plan.room_areas_m2)):
        c = _label_point(ring)
        out.append(f'<text x="{xy(c).split(",")[0]}" y="{xy(c).split(",")[1]}">{escape(f"{area:.2f} m²")}</text>')
    for o in plan.openings():
        m = (np.asarray(o["p0"]) + np.asarray(o["p1"])) / 2
        x, y = xy(m).split(",")
        out.append(f'<text x="{x}" y="{float(y) - 6:.2f}" font-size="10" fill="#c0392b">{o["width_m"]:.2f}</text>')
    out.append('</g><g class="positions" fill="#1f6fb2">')
    for i, p in plan.positions:
        x, y = xy(p).split(",")
        out.append(f'<circle cx="{x}" cy="{y}" r="4"/><text x="{float(x) + 6:.2f}" y="{float(y) - 4:.2f}" '
                   f'font-size="10">{int(i)}</text>')
    bar = _scale_bar_m(hi[0] - lo[0])
    x0, y0 = 0.4 * unit * px, (hi[1] - lo[1] - 0.35 * unit) * px
    out.append(f'</g><g class="scale-bar"><rect x="{x0:.2f}" y="{y0:.2f}" width="{bar * px:.2f}" height="5" '
               f'fill="#000000"/><text x="{x0:.2f}" y="{y0 - 4:.2f}">{bar:g} m</text></g>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def _label_point(ring):
    """A point inside the room to write its area at (the ring's mean where it is not a valid polygon)."""
    import shapely
    from shapely.geometry import Polygon

    poly = Polygon(ring)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    if poly.is_empty:
        return np.asarray(ring, np.float64).mean(axis=0)
    p = poly.representative_point()
    return np.array([p.x, p.y])


def _room_colour(k: int) -> str:
    palette = ("#f3e9d2", "#d8ecf3", "#e4f1d8", "#f6dede", "#e6e0f3", "#f3f0d8", "#dff3ee")
    return palette[k % len(palette)]


def floor_plan_dxf(plan) -> str:
    """The plan as DXF text (R2010, metres)."""
    import ezdxf
    from ezdxf import units

    plan = plan.checked()
    unit = _unit(plan)

    doc = ezdxf.new("R2010")
    doc.units = units.M
    for name, colour in (("WALLS", 7), ("WALL_LINES", 8), ("OPENINGS", 1), ("ROOMS", 3), ("POSITIONS", 5),
                         ("SCALE", 7)):
        doc.layers.add(name, color=colour)
    msp = doc.modelspace()
    for poly in _polygons(wall_pieces(plan)):
        hatch = msp.add_hatch(color=7, dxfattribs={"layer": "WALLS"})
        hatch.paths.add_polyline_path([tuple(p) for p in poly.exterior.coords[:-1]], is_closed=True)
        for r in poly.interiors:
            hatch.paths.add_polyline_path([tuple(p) for p in r.coords[:-1]], is_closed=True)
        msp.add_lwpolyline([tuple(p) for p in poly.exterior.coords[:-1]], close=True, dxfattribs={"layer": "WALLS"})
    for w in plan.walls:
        msp.add_line(tuple(w.p0), tuple(w.p1), dxfattribs={"layer": "WALL_LINES"})
    for o in plan.openings():
        msp.add_line(tuple(o["p0"]), tuple(o["p1"]), dxfattribs={"layer": "OPENINGS"})
    for ring, area in zip(plan.rooms, plan.room_areas_m2):
        msp.add_lwpolyline([tuple(p) for p in ring], close=True, dxfattribs={"layer": "ROOMS"})
        c = _label_point(ring)
        msp.add_text(f"{area:.2f} m2", height=0.2 * unit, dxfattribs={"layer": "ROOMS"}).set_placement(
            tuple(c), align=ezdxf.enums.TextEntityAlignment.MIDDLE_CENTER)
    for i, p in plan.positions:
        msp.add_circle(tuple(p), radius=0.08 * unit, dxfattribs={"layer": "POSITIONS"})
        msp.add_text(str(int(i)), height=0.15 * unit, dxfattribs={"layer": "POSITIONS"}).set_placement(
            (float(p[0]) + 0.1 * unit, float(p[1]) + 0.1 * unit))
    lo, hi = _extent(plan)
    bar = _scale_bar_m(hi[0] - lo[0])
    x0, y0 = lo[0] + 0.4 * unit, lo[1] + 0.2 * unit
    tall = 0.08 * unit
    msp.add_lwpolyline([(x0, y0), (x0 + bar, y0), (x0 + bar, y0 + tall), (x0, y0 + tall)], close=True,
                       dxfattribs={"layer": "SCALE"})
    msp.add_text(f"{bar:g} m", height=0.15 * unit, dxfattribs={"layer": "SCALE"}).set_placement(
        (x0, y0 + 0.15 * unit))
    buf = io.StringIO()
    doc.write(buf)
    return buf.getvalue()
