"""A building to scan: rooms, a corridor, doors, a slanted wall and a loop; campaigns of tripod
positions whose scan.toml poses are off, each position's cloud sampled as a rotary head sees it.

The building (metres, z up, floor z 0, ceiling z 2.6; inner faces of the exterior walls at x 0, 12
and y 0, 9.6)::

    y 9.6 +---------------------+----------------------------+
          |                      \\                           |
          |   R3                  \\ D6          R4           |
          |                        \\                         |
    y 5.72+--D4-------------------+\\--------------D5(passage)-+
          |   corridor                                        |
    y 4.0 +-----D1------------+----------------D2-------------+
          |   R1              |D3          R2      [table]     |
    y 0   +-------------------+-------------------------------+
          x 0               x 5.0                          x 12

- exterior walls 0.30 m thick (only their inner face is ever seen), partitions 0.12 m;
- the partition between R3 and R4 runs from (6.0, 5.72) to (7.0, 9.6): 75.5 deg to the x axis;
- doors D1..D4, D6 (2.05 m high) and the passage D5 (2.3 m); D1, D3 and D2 close a loop
  corridor -> R1 -> R2 -> corridor (and D5, D6, D4 a second one through R4 and R3);
- a table (1.5 x 0.8 m, 0.75 m high) in R2: surfaces below the floor plan's cut.

A wall is a box in plan (its centre line and thickness) from the floor to the ceiling, less its
openings; what stands above an opening (the lintel) is a box of its own, so rays through a door see
the jambs and the lintel's underside as a real doorway has them.

The cloud of a position is sampled directly, without frames: the rays of a rotary head (``steps``
azimuths, ``rows`` elevations uniform in tan(elevation), from the laser sheet's origin ``P + h r``)
cast against the boxes, the floor and the ceiling; every point is what the head sees first along
its ray (walls occlude), with Gaussian range noise. The head's camera occlusion and the laser
sheet's lateral shape are not modelled (a point is where its ray first hits).

Conventions: CONVENTIONS.md, "The rotary rangefinder" (d = (-cos phi, -sin phi, 0), r = (-sin phi,
cos phi, 0)). A position's cloud is given as its scan.toml places it, as ``lvlgpu cloud`` would
make it from its frames: the head's view from its TRUE pose, placed by its NOMINAL pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.sim.room import Texture

HEIGHT_M = 2.6
DOOR_HEIGHT_M = 2.05
EXTERIOR_M = 0.30
PARTITION_M = 0.12
HEAD_CLEARANCE_M = 0.3   # a tripod stands at least this far from any wall
MIN_POSITIONS, MAX_POSITIONS = 12, 40
FLOOR_ID, CEILING_ID = -1, -2

Point2 = tuple[float, float]


@dataclass(frozen=True)
class Opening:
    """A door or passage through a wall: ``s0 .. s1`` metres along its centre line from p0."""

    name: str
    s0: float
    s1: float
    height_m: float = DOOR_HEIGHT_M
    kind: str = "door"  # or "passage"
    rooms: tuple[str, str] = ("", "")

    @property
    def width_m(self) -> float:
        return self.s1 - self.s0


@dataclass(frozen=True)
class Wall:
    """A wall in plan: centre line p0 -> p1, thickness, openings, floor to ceiling.

    Attributes:
        id: index in :attr:`Building.walls` (the ``surface`` id of its points).
        name: e.g. "corridor_south".
        p0, p1: the centre line's ends, metres (where the wall is seen to end: a wall that meets
            another at a slant is boxed ``extend_m`` further, hidden inside its neighbour).
        thickness_m: the wall's thickness.
        openings: doors and passages, along p0 -> p1.
        exterior: only the left face (seen walking p0 -> p1) faces the building; the right one
            faces outside and is never scanned.
        extend_m: how far the box runs past p0 and p1 (into the walls it meets).
        texture: the albedo of its faces.
    """

    id: int
    name: str
    p0: Point2
    p1: Point2
    thickness_m: float
    texture: Texture
    openings: tuple[Opening, ...] = ()
    exterior: bool = False
    extend_m: float = 0.0

    @property
    def length_m(self) -> float:
        return float(math.dist(self.p0, self.p1))

    @property
    def direction(self) -> np.ndarray:
        d = np.subtract(self.p1, self.p0).astype(np.float64)
        return d / np.linalg.norm(d)

    @property
    def left(self) -> np.ndarray:
        """The unit normal to the left of p0 -> p1."""
        d = self.direction
        return np.array([-d[1], d[0]])

    def face_line(self, side: int) -> tuple[np.ndarray, np.ndarray]:
        """The face's line at the seen ends: side +1 the left face, -1 the right one."""
        off = side * self.thickness_m / 2.0 * self.left
        return np.asarray(self.p0) + off, np.asarray(self.p1) + off

    def plan_line(self) -> dict:
        """What a floor plan reports for this wall at the cut (CONVENTIONS.md floor-plan.json): the
        centre line where both faces are seen (thickness), the inner face of an exterior wall."""
        if self.exterior:
            a, b = self.face_line(+1)
            return {"wall": self.id, "name": self.name, "p0": _xy(a), "p1": _xy(b), "faces": 1,
                    "thickness_m": 0.0}
        return {"wall": self.id, "name": self.name, "p0": _xy(self.p0), "p1": _xy(self.p1), "faces": 2,
                "thickness_m": self.thickness_m}

    def boxes(self, height_m: float) -> list[tuple[float, float, float, float]]:
        """The solid parts as (s0, s1, z0, z1) along the centre line (s from p0): the pieces between
        openings, floor to ceiling, and the lintels above them."""
        s_lo, s_hi = -self.extend_m, self.length_m + self.extend_m
        out, s = [], s_lo
        for o in sorted(self.openings, key=lambda o: o.s0):
            if o.s0 > s:
                out.append((s, o.s0, 0.0, height_m))
            if o.height_m < height_m:
                out.append((o.s0, o.s1, o.height_m, height_m))
            s = o.s1
        if s < s_hi:
            out.append((s, s_hi, 0.0, height_m))
        return out


@dataclass(frozen=True)
class Furniture:
    """An axis-aligned box standing on the floor (below the floor plan's cut)."""

    id: int
    name: str
    x: tuple[float, float]
    y: tuple[float, float]
    height_m: float
    texture: Texture


@dataclass(frozen=True)
class Room:
    name: str
    polygon: tuple[Point2, ...]  # free floor, counter-clockwise, bounded by wall faces and door lines

    @property
    def area_m2(self) -> float:
        r = np.asarray(self.polygon, np.float64)
        return 0.5 * float(np.sum(r[:, 0] * np.roll(r[:, 1], -1) - np.roll(r[:, 0], -1) * r[:, 1]))


@dataclass(frozen=True)
class Building:
    """Walls, furniture, rooms and the route a campaign walks (a closed polyline through the doors)."""

    walls: tuple[Wall, ...]
    rooms: tuple[Room, ...]
    route: tuple[Point2, ...]
    furniture: tuple[Furniture, ...] = ()
    height_m: float = HEIGHT_M
    floor_texture: Texture = Texture("tiles", (150, 128, 105), (88, 76, 66), 0.5, 101)
    ceiling_texture: Texture = Texture("noise", (170, 170, 160), (120, 118, 112), 0.6, 102)

    def __post_init__(self):
        for i, w in enumerate(self.walls):
            if w.id != i:
                raise InputError(f"wall {w.name} has id {w.id}, expected its index {i}", key="walls")

    @property
    def extent_m(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The plan's bounding box over all wall boxes."""
        pts = np.concatenate([_box_corners(w, s0, s1) for w in self.walls for s0, s1, _, _ in w.boxes(1.0)])
        return (float(pts[:, 0].min()), float(pts[:, 0].max())), (float(pts[:, 1].min()), float(pts[:, 1].max()))

    def clearance(self, xy) -> float:
        """Distance in plan from ``xy`` to the nearest solid box (wall piece at head height or
        furniture), metres; negative inside one."""
        p = np.asarray(xy, np.float64)
        best = np.inf
        for w in self.walls:
            for s0, s1, z0, z1 in w.boxes(self.height_m):
                if z0 > 1.0:  # lintels are above a head
                    continue
                q = p - np.asarray(w.p0)
                s, n = float(q @ w.direction), float(q @ w.left)
                best = min(best, _box_distance(s, n, s0, s1, -w.thickness_m / 2, w.thickness_m / 2))
        for f in self.furniture:
            best = min(best, _box_distance(p[0], p[1], *f.x, *f.y))
        return best

    def doors(self) -> list[dict]:
        out = []
        for w in self.walls:
            for o in w.openings:
                a = np.asarray(w.p0) + o.s0 * w.direction
                b = np.asarray(w.p0) + o.s1 * w.direction
                out.append({"name": o.name, "kind": o.kind, "wall": w.id, "p0": _xy(a), "p1": _xy(b),
                            "width_m": float(o.width_m), "height_m": float(o.height_m), "rooms": list(o.rooms)})
        return out

    def to_json(self) -> dict:
        return {
            "height_m": self.height_m, "floor_m": 0.0,
            "walls": [{"id": w.id, "name": w.name, "p0": _xy(w.p0), "p1": _xy(w.p1),
                       "thickness_m": w.thickness_m, "exterior": w.exterior,
                       "openings": [o.name for o in w.openings]} for w in self.walls],
            "plan_walls": [w.plan_line() for w in self.walls],
            "rooms": [{"name": r.name, "polygon": [list(p) for p in r.polygon], "area_m2": r.area_m2}
                      for r in self.rooms],
            "doors": self.doors(),
            "furniture": [{"id": f.id, "name": f.name, "x": list(f.x), "y": list(f.y), "height_m": f.height_m}
                          for f in self.furniture],
        }


def _xy(p) -> list[float]:
    return [float(p[0]), float(p[1])]


def _box_distance(s, n, s0, s1, n0, n1) -> float:
    ds = max(s0 - s, 0.0, s - s1)
    dn = max(n0 - n, 0.0, n - n1)
    if ds == 0.0 and dn == 0.0:
        return -min(s - s0, s1 - s, n - n0, n1 - n)
    return math.hypot(ds, dn)


def _box_corners(w: Wall, s0: float, s1: float) -> np.ndarray:
    h = w.thickness_m / 2.0
    st = np.array([[s0, -h], [s1, -h], [s1, h], [s0, h]])
    return np.asarray(w.p0) + st[:, :1] * w.direction + st[:, 1:] * w.left


def default_building() -> Building:
    """The building of the module docstring."""
    tex = [Texture(p, a, b, sc, 200 + k) for k, (p, a, b, sc) in enumerate([
        ("noise", (175, 150, 95), (80, 105, 125), 0.35), ("stripes", (165, 110, 95), (95, 125, 150), 0.12),
        ("tiles", (95, 120, 150), (70, 70, 72), 0.2), ("noise", (120, 150, 120), (70, 80, 100), 0.25),
        ("stripes", (120, 90, 140), (200, 190, 170), 0.2), ("noise", (140, 160, 180), (90, 90, 110), 0.3),
        ("wood", (150, 100, 60), (105, 65, 40), 0.05)])]
    x1, y1 = 12.0, 9.6
    t = PARTITION_M / 2.0
    cs, cn = 4.0 - t, 5.6 + t  # corridor walls' centre lines (corridor y 4.0 .. 5.6)
    slant0, slant1 = (6.0, cn + t), (7.0, y1)
    walls = _exterior_walls(x1, y1, EXTERIOR_M, tex) + [
        Wall(4, "corridor_south", (0.0, cs), (x1, cs), PARTITION_M, tex[3], openings=(
            Opening("D1", 1.5, 2.4, rooms=("R1", "corridor")), Opening("D2", 8.0, 9.0, rooms=("R2", "corridor")))),
        Wall(5, "corridor_north", (0.0, cn), (x1, cn), PARTITION_M, tex[4], openings=(
            Opening("D4", 2.0, 2.85, rooms=("corridor", "R3")),
            Opening("D5", 9.5, 10.7, height_m=2.3, kind="passage", rooms=("corridor", "R4")))),
        Wall(6, "partition_south", (5.0, 0.0), (5.0, cs - t), PARTITION_M, tex[5], openings=(
            Opening("D3", 1.0, 1.8, rooms=("R1", "R2")),)),
        # slanted: the box runs on into the corridor wall and the exterior wall, which cut it at its
        # seen ends (its end faces would otherwise stand out at a slant)
        Wall(7, "partition_slanted", slant0, slant1, PARTITION_M, tex[1], openings=(
            Opening("D6", 1.2, 2.0, rooms=("R3", "R4")),), extend_m=0.09),
    ]
    furniture = (Furniture(len(walls), "table", (9.5, 11.0), (0.8, 1.6), 0.75, tex[6]),)
    # rooms: free floor between wall faces (counter-clockwise), closed across doors on the face line
    d = np.subtract(slant1, slant0) / math.dist(slant0, slant1)
    left = np.array([-d[1], d[0]])
    rooms = _rooms(x1, y1, t, slant0, slant1)
    # the route: through every room, crossing each door square to it (0.5 m either side)
    sd = np.asarray(slant0) + 1.6 * d
    r4_side, r3_side = sd - 0.5 * left, sd + 0.5 * left
    route = ((2.2, 2.6), (3.6, 1.4), (4.5, 1.4), (5.5, 1.4), (6.8, 2.3), (8.2, 2.8), (8.5, 3.4), (8.5, 4.5),
             (10.1, 4.8), (10.1, 6.2), (10.2, 7.8), (8.0, 8.3), (float(r4_side[0]), float(r4_side[1])),
             (float(r3_side[0]), float(r3_side[1])), (4.2, 7.9), (2.2, 7.0), (2.425, 6.2), (2.425, 5.1),
             (5.5, 4.8), (1.95, 4.5), (1.95, 3.4))
    return Building(walls=tuple(walls), rooms=rooms, route=route, furniture=furniture)


def _rooms(x1: float, y1: float, t: float, slant0, slant1) -> tuple[Room, ...]:
    """The five rooms both buildings share (R1, R2 south of the corridor y 4.0 .. 5.6, split at x 5;
    R3, R4 north of it, split by the slanted partition slant0 -> slant1 of half-thickness t): free
    floor between wall faces, counter-clockwise, closed across doors on the face line."""
    cn = 5.6 + t
    d = np.subtract(slant1, slant0) / math.dist(slant0, slant1)
    left = np.array([-d[1], d[0]])
    west_face = [np.asarray(p) + t * left for p in (slant0, slant1)]   # R3's side
    east_face = [np.asarray(p) - t * left for p in (slant0, slant1)]   # R4's side
    return (
        Room("R1", ((0.0, 0.0), (5.0 - t, 0.0), (5.0 - t, 4.0 - 2 * t), (0.0, 4.0 - 2 * t))),
        Room("R2", ((5.0 + t, 0.0), (x1, 0.0), (x1, 4.0 - 2 * t), (5.0 + t, 4.0 - 2 * t))),
        Room("corridor", ((0.0, 4.0), (x1, 4.0), (x1, 5.6), (0.0, 5.6))),
        Room("R3", ((0.0, cn + t), (_at_y(west_face, cn + t), cn + t), (_at_y(west_face, y1), y1), (0.0, y1))),
        Room("R4", ((_at_y(east_face, cn + t), cn + t), (x1, cn + t), (x1, y1), (_at_y(east_face, y1), y1))),
    )


def _exterior_walls(x1: float, y1: float, thickness_m: float, tex) -> list[Wall]:
    """Walls 0..3: the exterior counter-clockwise (their left face is the inner one, at x 0, x1 and
    y 0, y1), boxed to the outer corners."""
    e = thickness_m / 2.0
    return [
        Wall(0, "exterior_south", (0.0, -e), (x1, -e), thickness_m, tex[0], exterior=True, extend_m=2 * e),
        Wall(1, "exterior_east", (x1 + e, 0.0), (x1 + e, y1), thickness_m, tex[1], exterior=True, extend_m=2 * e),
        Wall(2, "exterior_north", (x1, y1 + e), (0.0, y1 + e), thickness_m, tex[0], exterior=True, extend_m=2 * e),
        Wall(3, "exterior_west", (-e, y1), (-e, 0.0), thickness_m, tex[2], exterior=True, extend_m=2 * e),
    ]


def _at_y(line, y: float) -> float:
    (ax, ay), (bx, by) = line
    return float(ax + (y - ay) * (bx - ax) / (by - ay))


OFFICE_HEIGHT_M = 2.7
OFFICE_DOOR_M = 1.0


def office_building() -> Building:
    """Issue 29's office: four rooms and a corridor, every wall 12 cm thick, 2.7 m high, five 1 m
    doors (D3 between R1 and R2, so corridor -> R1 -> R2 -> corridor is a loop; D1, D2, D4, D5 to
    the corridor) and one wall that leans in plan (R3 | R4: from (6.0, 5.72) to (7.0, 9.6), 75.5
    deg to the x axis). No furniture. Inner faces of the exterior walls at x 0, 12 and y 0, 9.6;
    the corridor y 4.0 .. 5.6::

        y 9.6 +-----------------------+----------------------+
              |   R3                   \\         R4          |
        y 5.72+------D4----------------+\\--------------D5----+
              |   corridor                                   |
        y 4.0 +------D1------+--------------------D2---------+
              |   R1         D3        R2                    |
        y 0   +--------------+-------------------------------+
              x 0          x 5.0                          x 12
    """
    tex = [Texture(p, a, b, sc, 300 + k) for k, (p, a, b, sc) in enumerate([
        ("noise", (175, 150, 95), (80, 105, 125), 0.35), ("stripes", (165, 110, 95), (95, 125, 150), 0.12),
        ("tiles", (95, 120, 150), (70, 70, 72), 0.2), ("noise", (120, 150, 120), (70, 80, 100), 0.25),
        ("stripes", (120, 90, 140), (200, 190, 170), 0.2), ("noise", (140, 160, 180), (90, 90, 110), 0.3)])]
    x1, y1 = 12.0, 9.6
    t = PARTITION_M / 2.0
    cs, cn = 4.0 - t, 5.6 + t
    slant0, slant1 = (6.0, cn + t), (7.0, y1)
    w = OFFICE_DOOR_M
    walls = _exterior_walls(x1, y1, PARTITION_M, tex) + [
        Wall(4, "corridor_south", (0.0, cs), (x1, cs), PARTITION_M, tex[3], openings=(
            Opening("D1", 1.5, 1.5 + w, rooms=("R1", "corridor")),
            Opening("D2", 8.5, 8.5 + w, rooms=("R2", "corridor")))),
        Wall(5, "corridor_north", (0.0, cn), (x1, cn), PARTITION_M, tex[4], openings=(
            Opening("D4", 2.0, 2.0 + w, rooms=("corridor", "R3")),
            Opening("D5", 9.8, 9.8 + w, rooms=("corridor", "R4")))),
        Wall(6, "partition_south", (5.0, 0.0), (5.0, cs - t), PARTITION_M, tex[5], openings=(
            Opening("D3", 1.0, 1.0 + w, rooms=("R1", "R2")),)),
        Wall(7, "partition_slanted", slant0, slant1, PARTITION_M, tex[1], extend_m=0.09),
    ]
    rooms = _rooms(x1, y1, t, slant0, slant1)
    # the default route (the dense campaigns' walk): through every room and door
    route = ((1.4, 1.4), (3.6, 1.5), (5.0, 1.5), (6.6, 1.5), (9.0, 2.4), (9.0, 4.8), (10.3, 4.8), (10.3, 7.2),
             (9.4, 8.4), (10.3, 6.6), (10.3, 4.8), (2.5, 4.8), (2.5, 7.2), (3.5, 8.4), (2.5, 6.4), (2.0, 4.8),
             (2.0, 2.6))
    return Building(walls=tuple(walls), rooms=rooms, route=route, height_m=OFFICE_HEIGHT_M)


def surveyor_stations(building: Building, n_positions: int, *, rng=None) -> list[tuple[tuple[float, float], str]]:
    """Tripod stations as surveyors place them: one standing in every doorway (on the wall's centre
    line, the door's middle: it sees both rooms through the reveal), the rest spread over the rooms
    and the corridor (the room named "corridor" covered along its length), in walking order
    (greedy nearest neighbour from the first room's first station).

    16 positions: 5 doorways, two per room, three in the corridor (the office). Generally: one per
    door, then the rest shared out, the corridor getting ``3 / 16`` of them and each room an equal
    share of the remainder. ``rng`` shifts the room and corridor stations by up to 0.2 m (a
    surveyor does not stand on a grid).

    Returns:
        [((x, y), where)]: where is the room's name or the door's.
    """
    doors = building.doors()
    rooms = [r for r in building.rooms if r.name != "corridor"]
    corridor = [r for r in building.rooms if r.name == "corridor"]
    rest = int(n_positions) - len(doors)
    n_corr = int(round(rest * 3 / 11)) if corridor else 0
    per_room = (rest - n_corr) // max(len(rooms), 1)
    n_corr = rest - per_room * len(rooms)
    if per_room < 1 or rest < 0:
        raise InputError(f"needs at least {len(doors) + len(rooms) + 1} positions for {len(doors)} doors and "
                         f"{len(rooms)} rooms, got {n_positions}", key="--positions")
    out = [(tuple(0.5 * (np.asarray(d["p0"]) + np.asarray(d["p1"]))), d["name"]) for d in doors]

    def jitter():
        return np.zeros(2) if rng is None else rng.uniform(-0.2, 0.2, 2)

    def spread_in(room: Room, k: int, along_only: bool = False):
        r = np.asarray(room.polygon, np.float64)
        lo, hi = r.min(axis=0), r.max(axis=0)
        size = hi - lo
        long_axis = int(np.argmax(size))
        if along_only or k <= 2:
            cols, rows_ = (k, 1) if long_axis == 0 else (1, k)
        else:
            cols = int(math.ceil(math.sqrt(k * size[0] / size[1])))
            rows_ = int(math.ceil(k / cols))
        placed = []
        for c in range(cols):
            for rr in range(rows_):
                if len(placed) == k:
                    break
                f = np.array([(c + 0.5) / cols, (rr + 0.5) / rows_])
                if k == 2 and not along_only:  # two in a room: across its diagonal
                    f = np.array([0.3, 0.35]) if c + rr == 0 else np.array([0.7, 0.65])
                p = lo + f * size + (0.0 if along_only else jitter())
                if along_only:
                    p[1 - long_axis] = lo[1 - long_axis] + 0.5 * size[1 - long_axis]
                    p[long_axis] += 0.0 if rng is None else rng.uniform(-0.2, 0.2)
                # a station inside the room and clear of its walls
                for _ in range(50):
                    from lvlgpu.sim.atlanta import _inside

                    if _inside(p[None], room.polygon)[0] and building.clearance(p) >= 0.6:
                        break
                    p = p + 0.1 * (np.mean(r, axis=0) - p) / max(np.linalg.norm(np.mean(r, axis=0) - p), 1e-9)
                placed.append((tuple(float(v) for v in p), room.name))
        return placed

    for room in rooms:
        out += spread_in(room, per_room)
    for room in corridor:
        out += spread_in(room, n_corr, along_only=True)
    # walking order: nearest neighbour from the first room's first station
    start = next(k for k, (_, where) in enumerate(out) if where == rooms[0].name)
    order, left = [start], set(range(len(out))) - {start}
    while left:
        here = np.asarray(out[order[-1]][0])
        nxt = min(left, key=lambda k: (float(np.linalg.norm(np.asarray(out[k][0]) - here)), k))
        order.append(nxt)
        left.remove(nxt)
    return [((float(out[k][0][0]), float(out[k][0][1])), out[k][1]) for k in order]


# ----------------------------------------------------------------------------------------------
# Ray casting


def cast_building(building: Building, origins: np.ndarray, dirs: np.ndarray):
    """First hit of rays ``o + t d`` (t > 0) on the building's boxes, floor and ceiling.

    Args:
        origins: (N, 3) ray origins, metres, inside the building.
        dirs: (N, 3) directions (t is in units of their length).

    Returns:
        t: (N,) float64 ray parameter of the first hit (inf where none).
        surface: (N,) int32: the wall id or furniture id (>= 0), FLOOR_ID, CEILING_ID, or -9 none.
        st: (N, 2) float64 in-surface coordinates of the hit (for the texture).
    """
    o = np.asarray(origins, np.float64)
    d = np.asarray(dirs, np.float64)
    n = len(d)
    best = np.full(n, np.inf)
    sid = np.full(n, -9, np.int32)
    st = np.zeros((n, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        for z, surf in ((0.0, FLOOR_ID), (building.height_m, CEILING_ID)):
            t = (z - o[:, 2]) / d[:, 2]
            ok = (t > 1e-9) & (t < best)
            best = np.where(ok, t, best)
            sid = np.where(ok, np.int32(surf), sid)
            hit = o + best[:, None] * d
            st = np.where(ok[:, None], hit[:, :2], st)
        for w in building.walls:
            u, left, p0 = w.direction, w.left, np.asarray(w.p0)
            rel = o[:, :2] - p0
            os_, on_ = rel @ u, rel @ left
            ds_, dn_ = d[:, :2] @ u, d[:, :2] @ left
            h = w.thickness_m / 2.0
            for s0, s1, z0, z1 in w.boxes(building.height_m):
                t, face = _slab_hit((os_, on_, o[:, 2]), (ds_, dn_, d[:, 2]), (s0, -h, z0), (s1, h, z1))
                ok = t < best
                if not ok.any():
                    continue
                best = np.where(ok, t, best)
                sid = np.where(ok, np.int32(w.id), sid)
                # texture coordinates: along the wall and up on its faces and jambs, along and across
                # on a lintel's underside
                s_hit = os_ + t * ds_
                z_hit = o[:, 2] + t * d[:, 2]
                n_hit = on_ + t * dn_
                tex = np.where((face == 2)[:, None], np.stack([s_hit, n_hit], 1),
                               np.stack([np.where(face == 0, n_hit, s_hit), z_hit], 1))
                st = np.where(ok[:, None], tex, st)
        for f in building.furniture:
            zeros = np.zeros(n)
            t, face = _slab_hit((o[:, 0], o[:, 1], o[:, 2]), (d[:, 0], d[:, 1], d[:, 2]),
                                (f.x[0], f.y[0], 0.0), (f.x[1], f.y[1], f.height_m))
            ok = t < best
            best = np.where(ok, t, best)
            sid = np.where(ok, np.int32(f.id), sid)
            hit = o + np.where(np.isfinite(t), t, zeros)[:, None] * d
            st = np.where(ok[:, None], np.where((face == 0)[:, None], hit[:, 1:3],
                                                np.where((face == 1)[:, None], hit[:, [0, 2]], hit[:, :2])), st)
    return best, sid, st


def _slab_hit(origin, direction, lo, hi):
    """Entry t of rays into an axis-aligned box (in its own frame) and the axis of the entry face;
    t = inf where the ray misses or starts inside."""
    t_near = np.full(len(origin[0]), -np.inf)
    t_far = np.full(len(origin[0]), np.inf)
    face = np.zeros(len(origin[0]), np.int8)
    for axis, (oa, da, a0, a1) in enumerate(zip(origin, direction, lo, hi)):
        ta = (a0 - oa) / da
        tb = (a1 - oa) / da
        near = np.minimum(ta, tb)
        far = np.maximum(ta, tb)
        # a ray parallel to the slab is inside it for all t or never
        parallel = da == 0
        inside = (oa >= a0) & (oa <= a1)
        near = np.where(parallel, np.where(inside, -np.inf, np.inf), near)
        far = np.where(parallel, np.where(inside, np.inf, -np.inf), far)
        face = np.where(near > t_near, np.int8(axis), face)
        t_near = np.maximum(t_near, near)
        t_far = np.minimum(t_far, far)
    hit = (t_near <= t_far) & (t_near > 1e-9)
    return np.where(hit, t_near, np.inf), face


# ----------------------------------------------------------------------------------------------
# Campaigns


# a tripod's height taped from the mark: what a surveyor's scan.toml states where it is exact
TAPED_HEIGHT_SIGMA_M = 0.003


@dataclass(frozen=True, eq=False)
class CampaignPosition:
    """One tripod position: its cloud as its scan.toml places it, its nominal and true poses.

    Attributes:
        name: "pos-00", ...
        points: (N, 3) float64, the cloud as scan.toml places it (the true view, nominal pose).
        colors: (N, 3) uint8 RGB.
        surface: (N,) int32: wall / furniture id, FLOOR_ID or CEILING_ID.
        position_m, start_angle_deg: the nominal pose (scan.toml).
        true_position_m, true_start_angle_deg: where the head really stood.
        world_from_scan: (4, 4) takes ``points`` into the building's frame.
        matrix: (4, 4) takes ``points`` into the reference position's frame (registration.json's).
        room: the room it stands in.
    """

    name: str
    points: np.ndarray
    colors: np.ndarray
    surface: np.ndarray
    position_m: tuple[float, float, float]
    start_angle_deg: float
    true_position_m: tuple[float, float, float]
    true_start_angle_deg: float
    world_from_scan: np.ndarray
    matrix: np.ndarray
    room: str

    def truth(self) -> dict:
        return {"name": self.name, "path": self.name, "position_m": list(self.position_m),
                "start_angle_deg": self.start_angle_deg, "true_position_m": list(self.true_position_m),
                "true_start_angle_deg": self.true_start_angle_deg,
                "world_from_scan": self.world_from_scan.tolist(), "matrix": self.matrix.tolist(),
                "points": int(len(self.points)), "room": self.room}


@dataclass(frozen=True, eq=False)
class Campaign:
    building: Building
    positions: tuple[CampaignPosition, ...]
    settings: dict = field(default_factory=dict)

    def priors(self) -> list:
        """What each position's scan.toml says of its pose (:class:`~lvlgpu.register.posegraph.Prior`,
        the default sigmas), with the height known to a tape's TAPED_HEIGHT_SIGMA_M where the
        campaign's heights are exact (a line scanner's: ``height_error_m`` 0)."""
        from lvlgpu.register.posegraph import Prior

        return [Prior(p.position_m, height_sigma_m=self.height_sigma_m) for p in self.positions]

    @property
    def height_sigma_m(self) -> float | None:
        """scan.toml's height_sigma_m: TAPED_HEIGHT_SIGMA_M where the heights are exact, else None."""
        return TAPED_HEIGHT_SIGMA_M if self.settings.get("height_error_m", 1.0) == 0 else None

    @property
    def truth(self) -> dict:
        """truth.json: the positions' poses, the building's walls, rooms and doors."""
        return {"reference": 0, "site_frame": "building", "n_positions": len(self.positions),
                "route": [p.name for p in self.positions], "loop": True, **self.settings,
                "positions": [p.truth() for p in self.positions], "building": self.building.to_json()}


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def head_pose(position_m, start_angle_deg: float) -> np.ndarray:
    """(4, 4) world from head: the head's frame at phi = 0 placed at position_m, turned start_angle_deg."""
    m = np.eye(4)
    m[:3, :3] = rot_z(start_angle_deg)
    m[:3, 3] = position_m
    return m


def head_rays(position_m, start_angle_deg: float, *, steps: int, rows: int, elevation_deg: float = 45.0,
              baseline_m: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """The rays of a rotary head: frame k at phi_k = start + 360 k / K looks along d(phi), the laser
    sheet h to its right; rows uniform in tan(elevation) within +-elevation_deg.

    Returns:
        origins (K R, 3), directions (K R, 3): d + tau z, so t is the distance along d (D).
    """
    phi = np.deg2rad(start_angle_deg + 360.0 * np.arange(steps) / steps)
    tau = np.linspace(math.tan(math.radians(elevation_deg)), -math.tan(math.radians(elevation_deg)), rows)
    d = np.stack([-np.cos(phi), -np.sin(phi), np.zeros(steps)], 1)
    r = np.stack([-np.sin(phi), np.cos(phi), np.zeros(steps)], 1)
    origins = np.asarray(position_m, np.float64)[None] + baseline_m * r
    dirs = d[:, None, :] + tau[None, :, None] * np.array([0.0, 0.0, 1.0])
    return np.repeat(origins, rows, axis=0), dirs.reshape(-1, 3)


SCANNERS = ("dense", "test", "paper")


def scanner_config(scanner: str):
    """The scan set configuration of a line scanner: "test" (the test scanner, 648 x 486 px, 180
    steps, +-14.9 deg) or "paper" (configs/paper-scanner.toml: 2590 x 1942 px, 336 steps, +-28.1
    deg); None for "dense" (rays straight from geometry, :func:`head_rays`)."""
    if scanner not in SCANNERS:
        raise InputError(f"must be one of {', '.join(SCANNERS)}, got {scanner!r}", key="--scanner")
    from lvlgpu.sim.scan import sim_config

    if scanner == "dense":
        return None
    if scanner == "test":
        return sim_config()
    from lvlgpu.config import CameraConfig, ScanConfig, ScanSetConfig
    from lvlgpu.config import LaserConfig

    # configs/paper-scanner.toml (kept here too: the package does not ship the repository's configs)
    return ScanSetConfig(camera=CameraConfig(width_px=2590, height_px=1942, focal_length_mm=4.0, pixel_size_mm=0.0022),
                         laser=LaserConfig(baseline_m=0.2, color="green"),
                         scan=ScanConfig(steps=336, start_angle_deg=0.0, position_m=(2.5, 1.8, 1.2),
                                         frames="frames/{k:06d}.png"))


def line_rays(position_m, start_angle_deg: float, config, *, steps: int | None = None,
              row_step: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The laser rays of a rotary line scanner (:mod:`lvlgpu.sim.lines`' geometry): frame k at
    phi_k = start + 360 k / K, its sheet through P + h r spanned by d and z, row v's ray d + b z with
    b = (cy - v) / f; every ``row_step``-th row (fewer points per line, the same lines).

    Returns:
        origins (K R', 3), directions (K R', 3) (t is the depth along d), frame (K R',), row (K R',).
    """
    cam = config.camera
    k_n = int(config.scan.steps if steps is None else steps)
    phi = np.deg2rad(start_angle_deg + 360.0 * np.arange(k_n) / k_n)
    rows = np.arange(0, cam.height_px, int(row_step))
    b = (cam.cy - rows.astype(np.float64)) / cam.f_px
    d = np.stack([-np.cos(phi), -np.sin(phi), np.zeros(k_n)], 1)
    r = np.stack([-np.sin(phi), np.cos(phi), np.zeros(k_n)], 1)
    origins = np.asarray(position_m, np.float64)[None] + config.laser.baseline_m * r
    dirs = d[:, None, :] + b[None, :, None] * np.array([0.0, 0.0, 1.0])
    frame = np.repeat(np.arange(k_n, dtype=np.int32), len(rows))
    return (np.repeat(origins, len(rows), axis=0), dirs.reshape(-1, 3), frame,
            np.tile(rows.astype(np.int32), k_n))


def line_scan(building: Building, position_m, start_angle_deg: float, config, *, rng, noise_px: float = 0.1,
              steps: int | None = None, row_step: int = 1):
    """What a line scanner at ``position_m`` gives: the first hit of each laser ray where the stripe
    lies inside the image (depth >= h f / (W - 0.5 - cx)) and the camera at P sees it (nothing
    nearer on its ray), its depth off by the triangulation's error (a stripe ``noise_px`` off moves
    a point at depth D by D^2 / (h f) per pixel: at the test scanner's 4 m, 8.8 mm a 0.1 px).

    Returns:
        (points (N, 3) world, surface (N,), st (N, 2) texture coordinates).
    """
    cam = config.camera
    h, f = config.laser.baseline_m, cam.f_px
    origins, dirs, _, _ = line_rays(position_m, start_angle_deg, config, steps=steps, row_step=row_step)
    t, sid, st = cast_building(building, origins, dirs)
    with np.errstate(invalid="ignore", divide="ignore"):
        keep = np.isfinite(t) & (cam.cx + h * f / t <= cam.width_px - 0.5)
    t, sid, st, origins, dirs = t[keep], sid[keep], st[keep], origins[keep], dirs[keep]
    pts = origins + t[:, None] * dirs
    pos = np.asarray(position_m, np.float64)
    t_cam, _, _ = cast_building(building, np.broadcast_to(pos, pts.shape), pts - pos)
    seen = t_cam >= 1.0 - 1e-7
    t, sid, st, origins, dirs = t[seen], sid[seen], st[seen], origins[seen], dirs[seen]
    if noise_px > 0:
        t = h * f / (h * f / t + noise_px * rng.standard_normal(len(t)))
    return origins + t[:, None] * dirs, sid, st


def _route_points(route, n: int) -> np.ndarray:
    """n points evenly spaced by arc length along the closed polyline ``route``, from its start."""
    r = np.asarray(route, np.float64)
    seg = np.roll(r, -1, axis=0) - r
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    at = np.arange(n) * cum[-1] / n
    k = np.searchsorted(cum, at, side="right") - 1
    f = (at - cum[k]) / lengths[k]
    return r[k] + f[:, None] * seg[k]


def _room_of(building: Building, xy) -> str:
    from lvlgpu.sim.atlanta import _inside

    for room in building.rooms:
        if _inside(np.asarray([xy], np.float64), room.polygon)[0]:
            return room.name
    return "door"


def simulate_campaign(n_positions: int = 30, *, seed: int = 0, steps: int | None = None, rows: int = 125,
                      position_error_m: float = 0.15, height_error_m: float | None = None,
                      heading_error_deg: float = 8.0, noise_m: float = 0.002, elevation_deg: float = 45.0,
                      baseline_m: float = 0.2, building: Building | None = None,
                      exact_reference: bool = True, scanner: str = "dense", layout: str | None = None,
                      row_step: int = 1, noise_px: float = 0.1) -> Campaign:
    """A campaign of ``n_positions`` tripod positions through a building.

    Each position's true pose: at a station of the ``layout`` -- "route": evenly spaced along the
    building's closed route, in walking order (the last closes the loop back to the first);
    "surveyor": :func:`surveyor_stations` (one in every doorway, the rooms and the corridor
    covered) -- the head 1.1 .. 1.5 m high, any start angle. Its scan.toml (nominal) pose is off
    by a horizontal shift of up to ``position_error_m`` (uniform magnitude in [0.2, 1] of it, any
    direction), up to ``height_error_m`` vertically and up to ``heading_error_deg`` in heading
    (seeded); the reference position 0 is exact when ``exact_reference`` (the site frame is the
    building's).

    What a position sees is the ``scanner``'s (:data:`SCANNERS`): "dense" samples rays straight
    from geometry (``steps`` azimuths x ``rows`` elevations within +-``elevation_deg``: floor,
    ceiling and every wall densely); "test" and "paper" are the line scanners of
    :func:`scanner_config` (:func:`line_scan`: vertical lines 360 / K degrees apart within the
    camera's field of view, the camera's occlusion, triangulation noise ``noise_px``).

    Args:
        n_positions: 12 .. 40.
        seed: seeds the poses, their errors and the noise.
        steps: "dense": rays per turn (default 720); a line scanner: frames per turn (default
            its own: 180 test, 336 paper).
        rows: "dense": rays per frame (720 x 125 ~ 90 k points).
        row_step: a line scanner: every row_step-th row of its image (fewer points per line).
        noise_m: "dense": range noise, standard deviation along the ray, metres.
        noise_px: a line scanner: the stripe's sub-pixel error, standard deviation, px.
        elevation_deg: "dense": the head sees +-elevation_deg vertically.
        baseline_m: "dense": the laser sheet's offset to the right of the head axis.
        height_error_m: default 0.05 for "dense" (today's campaigns), 0 for a line scanner (the
            tripod's height is measured).
        building: default :func:`default_building` ("route"), :func:`office_building` ("surveyor").
        layout: default "route" for "dense", "surveyor" for a line scanner.

    Returns:
        A :class:`Campaign` (its ``truth`` is truth.json).

    Raises:
        InputError: a count or size out of range (key names the argument).
    """
    config = scanner_config(scanner)
    layout = ("route" if config is None else "surveyor") if layout is None else layout
    if layout not in ("route", "surveyor"):
        raise InputError(f"must be route or surveyor, got {layout!r}", key="layout")
    if steps is None:
        steps = 720 if config is None else config.scan.steps
    if height_error_m is None:
        height_error_m = 0.05 if config is None else 0.0
    for key, value, lo, hi in (("--positions", n_positions, MIN_POSITIONS, MAX_POSITIONS),
                               ("--steps", steps, 8, 20000), ("--rows", rows, 2, 20000),
                               ("--row-step", row_step, 1, 1000)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
            raise InputError(f"must be a whole number in {lo}..{hi}, got {value!r}", key=key)
    for key, value in (("position_error_m", position_error_m), ("height_error_m", height_error_m),
                       ("heading_error_deg", heading_error_deg), ("--noise", noise_m), ("noise_px", noise_px)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise InputError(f"must be a number >= 0, got {value!r}", key=key)
    if building is None:
        building = default_building() if layout == "route" else office_building()
    rng = np.random.default_rng([seed, 24])
    if layout == "route":
        xy = _route_points(building.route, int(n_positions))
        where = [None] * len(xy)
    else:
        stations = surveyor_stations(building, int(n_positions), rng=np.random.default_rng([seed, 29]))
        xy = np.array([p for p, _ in stations])
        doors = {d["name"] for d in building.doors()}
        where = [w if w in doors else None for _, w in stations]
    textures = _textures(building)
    reference_from_world = None
    positions = []
    for k in range(int(n_positions)):
        # a doorway station stands between the jambs, 0.5 m from each: closer than a room's
        if where[k] is None and building.clearance(xy[k]) < HEAD_CLEARANCE_M:
            raise InputError(f"position {k} at {xy[k].round(3).tolist()} stands within {HEAD_CLEARANCE_M} m "
                             "of a wall", key="route")
        true_p = np.array([xy[k][0], xy[k][1], rng.uniform(1.1, 1.5)])
        true_a = float(rng.uniform(0.0, 360.0))
        ang = rng.uniform(0.0, 2.0 * math.pi)
        mag = position_error_m * rng.uniform(0.2, 1.0)
        err = np.array([mag * math.cos(ang), mag * math.sin(ang), rng.uniform(-height_error_m, height_error_m)])
        err_a = float(rng.uniform(-heading_error_deg, heading_error_deg))
        if k == 0 and exact_reference:
            err, err_a = np.zeros(3), 0.0
        nom_p, nom_a = true_p + err, true_a + err_a
        if config is None:
            origins, dirs = head_rays(true_p, true_a, steps=int(steps), rows=int(rows), elevation_deg=elevation_deg,
                                      baseline_m=baseline_m)
            t, sid, st = cast_building(building, origins, dirs)
            keep = np.isfinite(t)
            t, sid, st, origins, dirs = t[keep], sid[keep], st[keep], origins[keep], dirs[keep]
            if noise_m > 0:
                t = t + rng.normal(0.0, noise_m, len(t))
            world = origins + t[:, None] * dirs
        else:
            world, sid, st = line_scan(building, true_p, true_a, config, rng=rng, noise_px=noise_px,
                                       steps=int(steps), row_step=int(row_step))
        rgb = _colours(textures, sid, st)
        world_from_head = head_pose(true_p, true_a)
        scan_from_head = head_pose(nom_p, nom_a)
        world_from_scan = world_from_head @ np.linalg.inv(scan_from_head)
        scan_from_world = np.linalg.inv(world_from_scan)
        pts = world @ scan_from_world[:3, :3].T + scan_from_world[:3, 3]
        if reference_from_world is None:
            reference_from_world = scan_from_world
        positions.append(CampaignPosition(
            name=f"pos-{k:02d}", points=pts, colors=np.clip(np.rint(rgb), 0, 255).astype(np.uint8),
            surface=sid.astype(np.int32), position_m=tuple(float(v) for v in nom_p),
            start_angle_deg=float(nom_a), true_position_m=tuple(float(v) for v in true_p),
            true_start_angle_deg=true_a, world_from_scan=world_from_scan,
            matrix=reference_from_world @ world_from_scan, room=where[k] or _room_of(building, xy[k])))
    settings = {"seed": int(seed), "steps": int(steps), "rows": int(rows), "position_error_m": position_error_m,
                "height_error_m": height_error_m, "heading_error_deg": heading_error_deg, "noise_m": noise_m,
                "elevation_deg": elevation_deg, "baseline_m": baseline_m, "exact_reference": exact_reference,
                "scanner": scanner, "layout": layout}
    if config is not None:
        settings.update(row_step=int(row_step), noise_px=noise_px, rows=len(range(0, config.camera.height_px,
                                                                                  int(row_step))))
    return Campaign(building=building, positions=tuple(positions), settings=settings)


def _textures(building: Building) -> dict:
    textures = {w.id: w.texture for w in building.walls} | {f.id: f.texture for f in building.furniture}
    textures[FLOOR_ID], textures[CEILING_ID] = building.floor_texture, building.ceiling_texture
    return textures


def _colours(textures: dict, sid: np.ndarray, st: np.ndarray) -> np.ndarray:
    """(N, 3) float32 RGB of hits (surface ids, in-surface coordinates); black where nothing was hit."""
    from lvlgpu.sim.texture import texture_rgb

    rgb = np.zeros((len(sid), 3), np.float32)
    for k in np.unique(sid):
        if int(k) in textures:
            m = sid == k
            rgb[m] = texture_rgb(textures[int(k)], st[m, 0], st[m, 1])
    return rgb


def render_building_frame(building: Building, config, phi_rad: float, *, rng=None, noise_dn: float = 2.0,
                          textures: dict | None = None) -> np.ndarray:
    """One frame of the ideal rotary head (CONVENTIONS.md) in the building: (H, W, 3) uint8 RGB.

    The ambient image is cast per pixel from the camera centre P; the laser per row along the sheet
    (from P + h r), drawn where the camera sees the lit point, as the room's renderer draws it
    (:func:`lvlgpu.sim.render.compose`: a Gaussian stripe, sensor noise). The stripe's strength
    falls with distance; incidence and reflectivity are left out (every surface returns 0.8).
    """
    from lvlgpu.sim.render import LASER_PEAK_DN, compose, frame_axes

    cam = config.camera
    width, height, f, cx, cy = cam.width_px, cam.height_px, cam.f_px, cam.cx, cam.cy
    textures = _textures(building) if textures is None else textures
    pos = np.asarray(config.scan.position_m, np.float64)
    d, r, z = frame_axes(phi_rad)
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    dirs = (d[None] + ((uu.ravel() - cx) / f)[:, None] * r[None] + ((cy - vv.ravel()) / f)[:, None] * z[None])
    _, sid, st = cast_building(building, np.broadcast_to(pos, dirs.shape), dirs)
    ambient = np.clip(np.rint(_colours(textures, sid, st) * np.float32(0.9)), 0, 255).astype(np.uint8)
    ambient = ambient.reshape(height, width, 3)
    b = (cy - np.arange(height, dtype=np.float64)) / f
    origin = pos + config.laser.baseline_m * r
    sheet = d[None] + b[:, None] * z[None]
    depth, _, _ = cast_building(building, np.broadcast_to(origin, sheet.shape), sheet)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cx + config.laser.baseline_m * f / depth
    in_image = np.isfinite(depth) & (u <= width - 0.5)
    points = origin[None] + np.where(in_image, depth, 0.0)[:, None] * sheet
    # the camera must see the lit point: nothing between P and it
    t_cam, _, _ = cast_building(building, np.broadcast_to(pos, sheet.shape),
                                np.where(in_image[:, None], points - pos, d[None]))
    visible = in_image & (t_cam >= 1.0 - 1e-7)
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = np.clip(2.0 / depth, 0.35, 1.6)
    rows = {"laser_u": np.where(visible, u, np.nan), "reflection_u": np.full(height, np.nan),
            "amplitude": np.where(visible, LASER_PEAK_DN * 0.8 * gain, 0.0)}
    image, _ = compose(ambient, rows, laser_color=config.laser.color, rng=rng, noise_dn=noise_dn)
    return image


def merged_true_cloud(campaign: Campaign) -> tuple[np.ndarray, np.ndarray]:
    """Every position's cloud at its TRUE pose, in the building's frame: (N, 3) float64, (N, 3) uint8."""
    pts = [p.points @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3] for p in campaign.positions]
    return np.concatenate(pts), np.concatenate([p.colors for p in campaign.positions])


def write_campaign(campaign: Campaign, out_dir, *, frames: tuple[int, int, int] | None = None,
                   seed: int = 0) -> None:
    """OUT/pos-NN/scan.toml (nominal pose), OUT/pos-NN/cloud.ply (the cloud as scan.toml places it)
    and OUT/truth.json; built under a temporary name and renamed when complete.

    ``frames`` = (steps, width, height): also render each position's frames (the test scanner at that
    size, from its true pose; scan.toml then has that many steps) -- a scan set ``lvlgpu cloud`` reads.
    Small sizes only: every pixel is ray-cast (96 x 72 px, 36 steps: about 0.1 s a frame)."""
    import dataclasses
    import json
    from pathlib import Path

    from lvlgpu.config import ScanSetConfig
    from lvlgpu.io.atomic import atomic_dir, write_text_atomic
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.scanset import write_frame, write_scan_toml
    from lvlgpu.sim.scan import sim_config

    line_config = scanner_config(campaign.settings.get("scanner", "dense"))
    if frames is None and line_config is not None:  # the line scanner's own scan.toml
        base = dataclasses.replace(line_config, scan=dataclasses.replace(
            line_config.scan, steps=int(campaign.settings["steps"])))
    elif frames is None:
        base = sim_config(steps=int(campaign.settings.get("steps", 180)))
    else:
        steps, width, height = (int(v) for v in frames)
        for key, value, lo in (("--steps", steps, 2), ("--width", width, 8), ("--height", height, 8)):
            if value < lo:
                raise InputError(f"must be >= {lo}, got {value}", key=key)
        base = sim_config(steps=steps, width=width, height=height)
    textures = _textures(campaign.building)
    with atomic_dir(Path(out_dir)) as tmp:
        for k, p in enumerate(campaign.positions):
            folder = tmp / p.name
            folder.mkdir()
            scan = dataclasses.replace(base.scan, position_m=p.position_m, start_angle_deg=p.start_angle_deg,
                                       height_sigma_m=campaign.height_sigma_m)
            nominal = ScanSetConfig(camera=base.camera, laser=base.laser, scan=scan)
            if frames is not None:
                true = ScanSetConfig(camera=base.camera, laser=base.laser, scan=dataclasses.replace(
                    base.scan, position_m=p.true_position_m, start_angle_deg=p.true_start_angle_deg))
                for j, phi in enumerate(np.deg2rad(true.scan.angles_deg())):
                    image = render_building_frame(campaign.building, true, float(phi), textures=textures,
                                                  rng=np.random.default_rng([seed, k, j]))
                    write_frame(folder, nominal, j, image)
            write_scan_toml(folder, nominal)
            write_cloud(folder / "cloud.ply", p.points.astype(np.float32), p.colors)
        write_text_atomic(tmp / "truth.json", json.dumps(campaign.truth, indent=1) + "\n")


def campaign_errors(campaign: Campaign, poses: list, sigma_m: list | None = None) -> dict:
    """How far registered poses lie from the truth once the site's one rigid motion is removed.

    ``poses[k]`` takes position k's cloud into the reference frame (registration.json's matrix;
    None: left out). The rigid motion best putting the registered heads, and points 1 m from
    them along each axis, on the true ones (a least-squares fit, Kabsch) is removed first: a registration is free to place the whole site
    within its reference's prior.

    Returns:
        {"rot_deg": (n,), "head_m": (n,) (NaN where left out), "motion": (4, 4) the motion removed,
        "within_2_sigma": share of the placed positions other than 0 whose head error lies within
        2 ``sigma_m`` on every axis (None without sigma_m)}. sigma_m is registration.json's: the
        1-sigma with the reference held, so this share is counted in the reference's frame (the
        truth's ``matrix``), not after the site's motion, which moves the reference too (on the
        paper scanner's 30 positions by 3.5 mm, against sigmas of 1.2 mm beside the reference).
    """
    from lvlgpu.register.geometry import rotation_angle_deg

    n = len(campaign.positions)
    placed = [k for k in range(n) if poses[k] is not None]
    heads = [np.r_[campaign.positions[k].position_m, 1.0] for k in range(n)]
    # each pose by its head and six points 1 m from it: the fit sees the turns (a common tilt) too
    arms = np.vstack([np.zeros(3), np.eye(3), -np.eye(3)])
    est = np.array([(poses[k] @ np.r_[heads[k][:3] + a, 1.0])[:3] for k in placed for a in arms])
    true = np.array([(campaign.positions[k].matrix @ np.r_[heads[k][:3] + a, 1.0])[:3] for k in placed for a in arms])
    ce, ct = est.mean(axis=0), true.mean(axis=0)
    u, _, vt = np.linalg.svd((est - ce).T @ (true - ct))
    r = (u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt).T
    motion = np.eye(4)
    motion[:3, :3], motion[:3, 3] = r, ct - r @ ce
    rot, dist = np.full(n, np.nan), np.full(n, np.nan)
    inside = []
    for k in placed:
        m = motion @ poses[k]
        t = campaign.positions[k].matrix
        rot[k] = rotation_angle_deg(m[:3, :3].T @ t[:3, :3])
        err = (m @ heads[k] - t @ heads[k])[:3]
        dist[k] = float(np.linalg.norm(err))
        if sigma_m is not None and k and sigma_m[k] is not None:
            held = (poses[k] @ heads[k] - t @ heads[k])[:3]  # the reference held, as sigma_m is
            inside.append(bool(np.all(np.abs(held) <= 2 * np.asarray(sigma_m[k], float) + 1e-4)))
    return {"rot_deg": rot, "head_m": dist, "motion": motion,
            "within_2_sigma": float(np.mean(inside)) if inside else None}


def surface_distance(building: Building, points: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """(N,) distance of each point (building frame) to the nearest face plane of the surface it was
    drawn from (``surface``: a wall's id, FLOOR_ID or CEILING_ID; NaN for furniture): a wall's two
    faces, its ends, its openings' jambs and lintel undersides. For points near their surface, as
    a registered cloud's are, this is their distance to it."""
    pts = np.asarray(points, np.float64)
    out = np.full(len(pts), np.nan)
    out[surface == FLOOR_ID] = np.abs(pts[surface == FLOOR_ID, 2])
    out[surface == CEILING_ID] = np.abs(pts[surface == CEILING_ID, 2] - building.height_m)
    for w in building.walls:
        m = surface == w.id
        if not m.any():
            continue
        rel = pts[m, :2] - np.asarray(w.p0)
        s, n, z = rel @ w.direction, rel @ w.left, pts[m, 2]
        cands = [np.abs(np.abs(n) - w.thickness_m / 2.0), np.abs(s + w.extend_m),
                 np.abs(s - w.length_m - w.extend_m)]
        for o in w.openings:
            cands += [np.abs(s - o.s0), np.abs(s - o.s1), np.abs(z - o.height_m)]
        out[m] = np.min(cands, axis=0)
    return out
