"""The simulated room: axis-aligned textured rectangles, and their plane truth.

Every surface is a rectangle lying in a plane ``x[axis] = offset_m``, bounded along the two other
axes (in increasing axis order: x -> (y, z), y -> (x, z), z -> (x, y)), with rectangular cut-outs
(``holes``: a window is an interior hole, a door a notch that touches the outline). Regions mark
parts of a surface that behave specially: ``laser_object`` (a poster printed in the laser's
colour) and ``glossy`` (a varnished patch that makes a second, weaker, reflected laser line).

Lengths are metres, in room coordinates: x in [0, 5], y in [0, 4], z in [0, 2.6], z up.
"""

from __future__ import annotations

from dataclasses import dataclass

from lvlgpu.errors import InputError

AXES = "xyz"
PLANE_AXES = {0: (1, 2), 1: (0, 2), 2: (0, 1)}

Interval = tuple[float, float]
Rect = tuple[Interval, Interval]


@dataclass(frozen=True)
class Texture:
    """A procedural albedo pattern (see :mod:`lvlgpu.sim.texture`).

    Attributes:
        pattern: "noise", "tiles", "stripes", "wood", "plain" or "sky".
        color_a: RGB (0..255) at one end of the pattern's range.
        color_b: RGB at the other end (grout colour for tiles).
        scale_m: the pattern's main feature size, metres.
        seed: decorrelates surfaces that share a pattern.
    """

    pattern: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale_m: float = 0.3
    seed: int = 0


@dataclass(frozen=True)
class Region:
    """A rectangle on a surface (its in-plane coordinates) with special behaviour."""

    kind: str  # "laser_object" or "glossy"
    bounds: Rect


@dataclass(frozen=True)
class Surface:
    """One axis-aligned rectangle of the room.

    Attributes:
        id: index in :attr:`Room.surfaces` (the ``surface_id`` of the truth).
        name: e.g. "floor", "wall_east".
        kind: "floor", "ceiling", "wall", "table", "box", "corridor" or "outside".
        axis: 0, 1 or 2: the plane is ``x[axis] = offset_m``.
        offset_m: the plane's coordinate along ``axis``.
        bounds: ((lo, hi), (lo, hi)) along the two in-plane axes ``PLANE_AXES[axis]``.
        holes: cut-outs, same form as bounds; interior holes or notches touching the outline.
        texture: the albedo pattern.
        shade: ambient light factor applied to the albedo (what the camera sees).
        reflectivity: laser return strength, 0..1.
        laser_return: False for surfaces that return no laser (the far outside).
        in_room: part of the room proper (sampled into clouds and listed in planes.json).
        regions: special regions (laser-coloured poster, glossy patch).
    """

    id: int
    name: str
    kind: str
    axis: int
    offset_m: float
    bounds: Rect
    texture: Texture
    holes: tuple[Rect, ...] = ()
    shade: float = 1.0
    reflectivity: float = 0.8
    laser_return: bool = True
    in_room: bool = True
    regions: tuple[Region, ...] = ()

    @property
    def rect_area_m2(self) -> float:
        (a0, a1), (b0, b1) = self.bounds
        return (a1 - a0) * (b1 - b0)

    def plane_truth(self) -> dict:
        """The plane record of planes.json (normal along +axis, offset = the coordinate)."""
        (a0, a1), (b0, b1) = self.bounds
        area_rect = (a1 - a0) * (b1 - b0)
        area = area_rect
        total = area_rect
        perimeter = 2.0 * ((a1 - a0) + (b1 - b0))
        n_holes = 0
        cutouts = []
        for hole in self.holes:
            (h0, h1), (g0, g1) = hole
            hw, hh = h1 - h0, g1 - g0
            area -= hw * hh
            touched = _sides_touched(self.bounds, hole)
            if touched == 0:
                n_holes += 1
                perimeter += 2.0 * (hw + hh)
            elif touched == 1:
                total -= hw * hh
                # a notch through one side: its two flanks are added, its mouth replaces outline
                along_a = abs(h0 - a0) < 1e-12 or abs(h1 - a1) < 1e-12
                perimeter += 2.0 * (hw if along_a else hh)
            else:
                raise InputError(f"surface {self.name}: cut-outs touching two sides are not supported",
                                 key="holes")
            cutouts.append({_axis_name(self.axis, 0): [h0, h1], _axis_name(self.axis, 1): [g0, g1],
                            "interior": touched == 0})
        normal = [0.0, 0.0, 0.0]
        normal[self.axis] = 1.0
        return {
            "id": self.id,
            "name": self.name,
            "kind": self.kind,
            "normal": normal,
            "offset_m": float(self.offset_m),
            "area_m2": float(area),
            "total_area_m2": float(total),
            "perimeter_m": float(perimeter),
            "holes": n_holes,
            "axis": AXES[self.axis],
            "extent_m": {_axis_name(self.axis, 0): [a0, a1], _axis_name(self.axis, 1): [b0, b1]},
            "cutouts": cutouts,
        }


def _axis_name(axis: int, i: int) -> str:
    return AXES[PLANE_AXES[axis][i]]


def _sides_touched(bounds: Rect, hole: Rect) -> int:
    (a0, a1), (b0, b1) = bounds
    (h0, h1), (g0, g1) = hole
    if not (a0 <= h0 < h1 <= a1 and b0 <= g0 < g1 <= b1):
        raise InputError(f"cut-out {hole} is not inside the surface bounds {bounds}", key="holes")
    eps = 1e-12
    return sum((abs(h0 - a0) < eps, abs(h1 - a1) < eps, abs(g0 - b0) < eps, abs(g1 - b1) < eps))


@dataclass(frozen=True)
class Room:
    """The scene: surfaces (ids = their index) and the room's interior box.

    Attributes:
        surfaces: every rectangle, including those outside the room proper (corridor, outside).
        extent_m: ((x0, x1), (y0, y1), (z0, z1)), the interior the scanner head must stand in.
        plain_wall: name of the nearly textureless wall.
    """

    surfaces: tuple[Surface, ...]
    extent_m: tuple[Interval, Interval, Interval]
    plain_wall: str = "wall_north"

    def __post_init__(self):
        for i, s in enumerate(self.surfaces):
            if s.id != i:
                raise InputError(f"surface {s.name} has id {s.id}, expected its index {i}", key="surfaces")
            if s.axis not in (0, 1, 2):
                raise InputError(f"surface {s.name}: axis must be 0, 1 or 2", key="axis")

    def surface(self, name: str) -> Surface:
        for s in self.surfaces:
            if s.name == name:
                return s
        raise KeyError(name)

    def check_inside(self, position_m, *, key: str = "scan.position_m") -> None:
        """InputError unless the head position lies strictly inside the room and off every surface."""
        inside = all(lo < p < hi for p, (lo, hi) in zip(position_m, self.extent_m))
        if not inside:
            ext = ", ".join(f"{AXES[i]} {lo:g}..{hi:g}" for i, (lo, hi) in enumerate(self.extent_m))
            raise InputError(f"head {list(position_m)} must be inside the simulated room ({ext})", key=key)
        for s in self.surfaces:
            (a0, a1), (b0, b1) = s.bounds
            ia, ib = PLANE_AXES[s.axis]
            if (abs(position_m[s.axis] - s.offset_m) < 1e-3 and a0 <= position_m[ia] <= a1
                    and b0 <= position_m[ib] <= b1):
                raise InputError(f"head {list(position_m)} lies on surface {s.name}", key=key)
        # inside a box or on top of the table is not a place for a scanner either
        box = [s for s in self.surfaces if s.kind == "box"]
        if box:
            lo = [min(_surface_range(s, a)[0] for s in box) for a in range(3)]
            hi = [max(_surface_range(s, a)[1] for s in box) for a in range(3)]
            if all(lo[a] <= position_m[a] <= hi[a] for a in range(3)):
                raise InputError(f"head {list(position_m)} is inside the box", key=key)

    def planes(self) -> list[dict]:
        """planes.json records of the room's planar surfaces (``in_room`` ones)."""
        return [s.plane_truth() for s in self.surfaces if s.in_room]


def _surface_range(s: Surface, axis: int) -> Interval:
    if axis == s.axis:
        return (s.offset_m, s.offset_m)
    i = PLANE_AXES[s.axis].index(axis)
    return s.bounds[i]


def default_room() -> Room:
    """The furnished test room (metres), head at (2.5, 1.8, 1.2) by default.

    - floor (z 0, box footprint cut out as an interior hole), ceiling (z 2.6)
    - wall_west (x 0, tiles) with a door notch y 2.6..3.5, z 0..2.05 showing a corridor wall at x -1.5
    - wall_east (x 5, striped wallpaper) with a laser-coloured poster y 2.7..3.4, z 0.85..1.55
    - wall_south (y 0, mottled plaster) with a window hole x 1.6..3.2, z 0.9..1.9, the dark
      outside (y -40, no laser return) behind it
    - wall_north (y 4): the plain, nearly textureless wall
    - table top 0.9 x 1.6 m at z 0.75 (x 4.0..4.9, y 0.9..2.5), with a glossy patch
    - box 0.5 x 0.5 x 0.4 m on the floor (x 0.3..0.8, y 3.2..3.7)
    """
    box_x, box_y, box_h = (0.3, 0.8), (3.2, 3.7), 0.4
    specs = [
        dict(name="floor", kind="floor", axis=2, offset_m=0.0, bounds=((0.0, 5.0), (0.0, 4.0)),
             holes=((box_x, box_y),), shade=0.9,
             texture=Texture("tiles", (150, 128, 105), (88, 76, 66), 0.5, 1)),
        dict(name="ceiling", kind="ceiling", axis=2, offset_m=2.6, bounds=((0.0, 5.0), (0.0, 4.0)),
             shade=0.85, texture=Texture("noise", (170, 170, 160), (120, 118, 112), 0.6, 2)),
        dict(name="wall_west", kind="wall", axis=0, offset_m=0.0, bounds=((0.0, 4.0), (0.0, 2.6)),
             holes=(((2.6, 3.5), (0.0, 2.05)),),
             texture=Texture("tiles", (95, 120, 150), (70, 70, 72), 0.2, 3)),
        dict(name="wall_east", kind="wall", axis=0, offset_m=5.0, bounds=((0.0, 4.0), (0.0, 2.6)),
             regions=(Region("laser_object", ((2.7, 3.4), (0.85, 1.55))),),
             texture=Texture("stripes", (165, 110, 95), (95, 125, 150), 0.12, 4)),
        dict(name="wall_south", kind="wall", axis=1, offset_m=0.0, bounds=((0.0, 5.0), (0.0, 2.6)),
             holes=(((1.6, 3.2), (0.9, 1.9)),),
             texture=Texture("noise", (175, 150, 95), (80, 105, 125), 0.35, 5)),
        dict(name="wall_north", kind="wall", axis=1, offset_m=4.0, bounds=((0.0, 5.0), (0.0, 2.6)),
             reflectivity=1.0, texture=Texture("plain", (158, 150, 140), (158, 150, 140), 0.004, 6)),
        dict(name="table_top", kind="table", axis=2, offset_m=0.75, bounds=((4.0, 4.9), (0.9, 2.5)),
             reflectivity=0.7, regions=(Region("glossy", ((4.15, 4.65), (1.3, 2.1))),),
             texture=Texture("wood", (150, 100, 60), (105, 65, 40), 0.05, 7)),
        dict(name="box_top", kind="box", axis=2, offset_m=box_h, bounds=(box_x, box_y),
             texture=Texture("noise", (175, 140, 90), (130, 100, 70), 0.15, 8)),
        dict(name="box_west", kind="box", axis=0, offset_m=box_x[0], bounds=(box_y, (0.0, box_h)),
             shade=0.9, texture=Texture("noise", (175, 140, 90), (130, 100, 70), 0.15, 9)),
        dict(name="box_east", kind="box", axis=0, offset_m=box_x[1], bounds=(box_y, (0.0, box_h)),
             shade=0.9, texture=Texture("noise", (175, 140, 90), (130, 100, 70), 0.15, 10)),
        dict(name="box_south", kind="box", axis=1, offset_m=box_y[0], bounds=(box_x, (0.0, box_h)),
             shade=0.9, texture=Texture("noise", (175, 140, 90), (130, 100, 70), 0.15, 11)),
        dict(name="box_north", kind="box", axis=1, offset_m=box_y[1], bounds=(box_x, (0.0, box_h)),
             shade=0.9, texture=Texture("noise", (175, 140, 90), (130, 100, 70), 0.15, 12)),
        dict(name="corridor", kind="corridor", axis=0, offset_m=-1.5, bounds=((0.5, 7.0), (-1.0, 4.0)),
             in_room=False, reflectivity=0.6,
             texture=Texture("noise", (120, 150, 120), (70, 80, 100), 0.25, 13)),
        dict(name="outside", kind="outside", axis=1, offset_m=-40.0, bounds=((-300.0, 300.0), (-200.0, 200.0)),
             in_room=False, laser_return=False, texture=Texture("sky", (40, 50, 70), (22, 26, 30), 3.0, 14)),
    ]
    surfaces = tuple(Surface(id=i, **spec) for i, spec in enumerate(specs))
    return Room(surfaces=surfaces, extent_m=((0.0, 5.0), (0.0, 4.0), (0.0, 2.6)))


def box_room(size_m: tuple[float, float, float] = (6.0, 4.0, 2.7)) -> Room:
    """A plain box room (floor, ceiling, four walls; no openings, no furniture), x in [0, sx],
    y in [0, sy], z in [0, sz]: the seed papers' simplest case, for tests across head positions."""
    sx, sy, sz = (float(v) for v in size_m)
    if not all(v > 0.5 for v in (sx, sy, sz)):
        raise InputError(f"room sides must exceed 0.5 m, got {size_m}", key="size_m")
    specs = [
        dict(name="floor", kind="floor", axis=2, offset_m=0.0, bounds=((0.0, sx), (0.0, sy)), shade=0.9,
             texture=Texture("tiles", (150, 128, 105), (88, 76, 66), 0.5, 1)),
        dict(name="ceiling", kind="ceiling", axis=2, offset_m=sz, bounds=((0.0, sx), (0.0, sy)), shade=0.85,
             texture=Texture("noise", (170, 170, 160), (120, 118, 112), 0.6, 2)),
        dict(name="wall_west", kind="wall", axis=0, offset_m=0.0, bounds=((0.0, sy), (0.0, sz)),
             texture=Texture("tiles", (95, 120, 150), (70, 70, 72), 0.2, 3)),
        dict(name="wall_east", kind="wall", axis=0, offset_m=sx, bounds=((0.0, sy), (0.0, sz)),
             texture=Texture("stripes", (165, 110, 95), (95, 125, 150), 0.12, 4)),
        dict(name="wall_south", kind="wall", axis=1, offset_m=0.0, bounds=((0.0, sx), (0.0, sz)),
             texture=Texture("noise", (175, 150, 95), (80, 105, 125), 0.35, 5)),
        dict(name="wall_north", kind="wall", axis=1, offset_m=sy, bounds=((0.0, sx), (0.0, sz)),
             reflectivity=1.0, texture=Texture("plain", (158, 150, 140), (158, 150, 140), 0.004, 6)),
    ]
    surfaces = tuple(Surface(id=i, **spec) for i, spec in enumerate(specs))
    return Room(surfaces=surfaces, extent_m=((0.0, sx), (0.0, sy), (0.0, sz)))
