"""A room that is not a box: walls at 90, 135 and 101.5 degrees, a chamfered corner, a second wing
turned 30 degrees and a panel slanted 30 degrees from vertical (an Atlanta world, and a plane in no
wall family), as polygons in space with their plane truth; and the rigid moves of whole clouds.

A :class:`PolygonSurface` is a planar polygon: ``origin_m + s u + t v`` for (s, t) inside its
outline and outside its holes. A notch (a door) is part of the outline, not a hole, as in
planes.json. The room's interior is z in [0, 2.6], z up; its floor plan (metres, counter-clockwise)::

    P0 (0, 0)  P1 (7, 0)  P2 (7, 3)  P3 (6, 4)  P4 (2.5, 4)  P5 (1.25, 6.165)  P6 (-1.348, 4.665)
    P7 (-0.732, 3.598)

P1 is a right angle, P2 and P3 the chamfer (135 degrees each), P4..P7 the wing (walls at 30 and 120
degrees), P7 -> P0 the wall at 101.5 degrees to P0 -> P1 (its normal 11.5 degrees off the x axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.sim.room import Texture

Polygon = tuple[tuple[float, float], ...]
HEIGHT_M = 2.6
FLOOR_PLAN = ((0.0, 0.0), (7.0, 0.0), (7.0, 3.0), (6.0, 4.0), (2.5, 4.0), (1.25, 6.165063509461097),
              (-1.348076211353316, 4.665063509461097))


@dataclass(frozen=True)
class PolygonSurface:
    """A planar polygon in space.

    Attributes:
        id: index in :attr:`PolygonRoom.surfaces`.
        name, kind: e.g. "wall_chamfer", "wall".
        origin_m: (3,) the point (s, t) = (0, 0).
        u, v: (3,) orthonormal in-plane axes; the normal is u x v.
        outline: (s, t) vertices of the outer ring, metres (a notch is part of it).
        holes: interior holes, (s, t) rings.
        texture: the albedo pattern, in (s, t).
    """

    id: int
    name: str
    kind: str
    origin_m: tuple[float, float, float]
    u: tuple[float, float, float]
    v: tuple[float, float, float]
    outline: Polygon
    texture: Texture
    holes: tuple[Polygon, ...] = ()

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    def to_space(self, st: np.ndarray) -> np.ndarray:
        """(N, 2) in-plane (s, t) to (N, 3) points."""
        return (np.asarray(self.origin_m)[None] + st[:, :1] * np.asarray(self.u)[None]
                + st[:, 1:2] * np.asarray(self.v)[None])

    def contains(self, st: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the outline and outside every hole."""
        inside = _inside(st, self.outline)
        for hole in self.holes:
            inside &= ~_inside(st, hole)
        return inside

    def plane_truth(self) -> dict:
        """The planes.json record (normal, offset_m, areas, perimeter, holes) and its outline in space."""
        outer = _area(self.outline)
        hole_area = sum(_area(h) for h in self.holes)
        n = self.normal
        return {
            "id": self.id, "name": self.name, "kind": self.kind,
            "normal": [float(x) for x in n], "offset_m": float(n @ np.asarray(self.origin_m)),
            "area_m2": float(outer - hole_area), "total_area_m2": float(outer),
            "perimeter_m": float(_perimeter(self.outline) + sum(_perimeter(h) for h in self.holes)),
            "holes": len(self.holes),
            "outline_m": self.to_space(np.asarray(self.outline, np.float64)).tolist(),
        }


@dataclass(frozen=True)
class PolygonRoom:
    """A scene of planar polygons (sampled into clouds; not rendered as scans)."""

    surfaces: tuple[PolygonSurface, ...]

    def planes(self) -> list[dict]:
        return [s.plane_truth() for s in self.surfaces]


def _inside(st: np.ndarray, ring: Polygon) -> np.ndarray:
    """Even-odd point-in-polygon test, vectorised over points (a loop over the ring's edges)."""
    r = np.asarray(ring, np.float64)
    x, y = st[:, 0], st[:, 1]
    inside = np.zeros(len(st), bool)
    for (x0, y0), (x1, y1) in zip(r, np.roll(r, -1, axis=0)):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < xc)
    return inside


def _area(ring: Polygon) -> float:
    r = np.asarray(ring, np.float64)
    return 0.5 * abs(float(np.sum(r[:, 0] * np.roll(r[:, 1], -1) - np.roll(r[:, 0], -1) * r[:, 1])))


def _perimeter(ring: Polygon) -> float:
    r = np.asarray(ring, np.float64)
    return float(np.linalg.norm(np.roll(r, -1, axis=0) - r, axis=1).sum())


def _rect(s0, s1, t0, t1) -> Polygon:
    return ((s0, t0), (s1, t0), (s1, t1), (s0, t1))


def _wall(i, name, a, b, texture, *, holes=(), notch=None) -> PolygonSurface:
    """A vertical wall from floor-plan point a to b (s along a -> b, t up; for a counter-clockwise plan its
    normal u x v points out of the room). ``notch``: (s0, s1, t1), a door cut from the floor."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    length = float(np.linalg.norm(b - a))
    d = (b - a) / length
    u = (float(d[0]), float(d[1]), 0.0)
    if notch is None:
        outline = _rect(0.0, length, 0.0, HEIGHT_M)
    else:
        s0, s1, t1 = notch
        outline = ((0.0, 0.0), (s0, 0.0), (s0, t1), (s1, t1), (s1, 0.0), (length, 0.0), (length, HEIGHT_M),
                   (0.0, HEIGHT_M))
    return PolygonSurface(i, name, "wall", (float(a[0]), float(a[1]), 0.0), u, (0.0, 0.0, 1.0), outline, texture,
                          tuple(holes))


def atlanta_room() -> PolygonRoom:
    """The non-orthogonal room (see the module docstring), 13 planes of more than 1 m^2.

    - floor (a 1.0 x 0.8 m grate cut out: one hole) and ceiling, the 8-sided plan, z 0 and 2.6
    - wall_south P0 -> P1 with a window (one hole); wall_east P1 -> P2 with a door (a notch);
      the chamfer P2 -> P3; wall_north P3 -> P4; the wing's walls P4 -> P5, P5 -> P6 (a window),
      P6 -> P7; wall_west P7 -> P0 at 101.5 degrees
    - a panel 2.0 x 1.5 m, 30 degrees from vertical, with a 0.5 x 0.4 m opening (one hole)
    """
    plan = FLOOR_PLAN + (_west_corner(),)
    tex = [Texture(p, a, b, sc, k) for k, (p, a, b, sc) in enumerate([
        ("tiles", (150, 128, 105), (88, 76, 66), 0.5), ("noise", (170, 170, 160), (120, 118, 112), 0.6),
        ("noise", (175, 150, 95), (80, 105, 125), 0.35), ("stripes", (165, 110, 95), (95, 125, 150), 0.12),
        ("tiles", (95, 120, 150), (70, 70, 72), 0.2), ("noise", (120, 150, 120), (70, 80, 100), 0.25),
        ("wood", (150, 100, 60), (105, 65, 40), 0.05), ("noise", (175, 140, 90), (130, 100, 70), 0.15),
        ("plain", (158, 150, 140), (158, 150, 140), 0.004), ("stripes", (120, 90, 140), (200, 190, 170), 0.2),
        ("noise", (140, 160, 180), (90, 90, 110), 0.3)])]
    floor_plan = tuple((float(x), float(y)) for x, y in plan)
    surfaces = [
        PolygonSurface(0, "floor", "floor", (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), floor_plan, tex[0],
                       (_rect(1.0, 2.0, 1.0, 1.8),)),
        PolygonSurface(1, "ceiling", "ceiling", (0.0, 0.0, HEIGHT_M), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), floor_plan,
                       tex[1]),
    ]
    walls = [("wall_south", 0, dict(holes=(_rect(2.0, 3.5, 1.0, 2.0),))),
             ("wall_east", 1, dict(notch=(1.0, 2.0, 2.05))),
             ("wall_chamfer", 2, {}), ("wall_north", 3, {}), ("wing_east", 4, {}),
             ("wing_north", 5, dict(holes=(_rect(1.0, 2.0, 0.9, 1.8),))), ("wing_west", 6, {}),
             ("wall_west", 7, {})]
    for name, k, extra in walls:
        surfaces.append(_wall(len(surfaces), name, plan[k], plan[(k + 1) % len(plan)], tex[2 + k % 9], **extra))
    # 30 degrees from vertical: v climbs 30 degrees off z towards +y
    c30, s30 = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    surfaces.append(PolygonSurface(len(surfaces), "panel", "panel", (3.5, 2.6, 0.3), (1.0, 0.0, 0.0),
                                   (0.0, s30, c30), _rect(0.0, 2.0, 0.0, 1.5), tex[10],
                                   (_rect(0.7, 1.2, 0.5, 0.9),)))
    return PolygonRoom(tuple(surfaces))


def _west_corner() -> tuple[float, float]:
    """P7: where the wing's west wall (from P6 along -w, w = (-sin 30, cos 30)) meets the wall
    through P0 at 101.5 degrees to the x axis."""
    p6 = np.asarray(FLOOR_PLAN[6])
    w = np.array([-math.sin(math.radians(30.0)), math.cos(math.radians(30.0))])
    d = np.array([math.cos(math.radians(101.5)), math.sin(math.radians(101.5))])
    # p6 - c w = s d
    c, s = np.linalg.solve(np.stack([w, d], 1), p6)
    return float(s * d[0]), float(s * d[1])


def sample_polygon_room(room: PolygonRoom, n_points: int, rng: np.random.Generator):
    """Area-uniform samples of every surface: (N, 3) points, (N,) int32 surface ids, (N, 3) float
    RGB, and the samples per surface."""
    from lvlgpu.sim.texture import texture_rgb

    truth = [s.plane_truth() for s in room.surfaces]
    areas = np.array([t["area_m2"] for t in truth])
    counts = rng.multinomial(int(n_points), areas / areas.sum())
    pts, ids, rgb = [], [], []
    for surf, count in zip(room.surfaces, counts):
        ring = np.asarray(surf.outline, np.float64)
        lo, hi = ring.min(axis=0), ring.max(axis=0)
        got, have = [], 0
        for _ in range(64):  # rejection rounds; the outline fills far more than half its box
            if have >= count:
                break
            m = int((count - have) * 1.5) + 16
            st = rng.uniform(lo, hi, (m, 2))
            st = st[surf.contains(st)]
            got.append(st)
            have += len(st)
        if have < count:
            raise RuntimeError(f"sampling {surf.name}: {have} of {count} points")
        st = np.concatenate(got)[:count]
        pts.append(surf.to_space(st))
        ids.append(np.full(count, surf.id, np.int32))
        rgb.append(texture_rgb(surf.texture, st[:, 0], st[:, 1]))
    return np.concatenate(pts), np.concatenate(ids), np.concatenate(rgb), counts


def rigid_move(axis, angle_deg: float, shift_m) -> np.ndarray:
    """The 4x4 rigid transform: a turn of ``angle_deg`` about ``axis`` (through the origin), then
    a shift (Rodrigues' formula).

    Raises:
        InputError: a zero or non-finite axis, a non-finite angle or shift (key "--move").
    """
    a = np.asarray(axis, np.float64)
    t = np.asarray(shift_m, np.float64)
    if a.shape != (3,) or t.shape != (3,) or not (np.all(np.isfinite(a)) and np.all(np.isfinite(t))
                                                 and math.isfinite(angle_deg)):
        raise InputError("must be AX,AY,AZ,DEG,TX,TY,TZ: a rotation axis, an angle and a shift, finite",
                         key="--move")
    if np.linalg.norm(a) < 1e-12:
        raise InputError("the rotation axis must not be zero", key="--move")
    k = a / np.linalg.norm(a)
    th = math.radians(angle_deg)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    out = np.eye(4)
    out[:3, :3] = np.eye(3) + math.sin(th) * kx + (1.0 - math.cos(th)) * (kx @ kx)
    out[:3, 3] = t
    return out


def move_truth(planes: list[dict], matrix: np.ndarray) -> None:
    """Move plane records (normal, offset_m, outline_m where present) by a 4x4 rigid transform, in
    place: n' = R n, d' = d + n' . t."""
    r, t = matrix[:3, :3], matrix[:3, 3]
    for p in planes:
        n = r @ np.asarray(p["normal"], np.float64)
        p["normal"] = [float(x) for x in n]
        p["offset_m"] = float(p["offset_m"] + n @ t)
        if "outline_m" in p:
            p["outline_m"] = (np.asarray(p["outline_m"]) @ r.T + t).tolist()
