"""Objects of known shape standing on a turntable, as clouds with their exact surfaces.

The truth of the mesh tests and of scripts/bench_mesh.py: a cylinder, a box and a sphere on the
table top (the table frame of CONVENTIONS.md: z up the axis, the table top at z = 0). The cloud
samples what a turntable scanner sees — every face but the ones resting on the table, and for the
sphere all but a small cap round its contact point — area-uniformly, with isotropic Gaussian
noise, plus the table top's disc and stray points in the air. Each object's exact distance
function and volume are the oracle a mesh is measured against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Cylinder:
    """An upright cylinder on the table: axis at (x, y), radius and height, metres."""

    xy: tuple[float, float] = (0.035, -0.03)
    radius: float = 0.025
    height: float = 0.06

    @property
    def volume(self) -> float:
        return math.pi * self.radius ** 2 * self.height

    @property
    def seen_area(self) -> float:  # the side and the top
        return 2 * math.pi * self.radius * self.height + math.pi * self.radius ** 2

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        side = 2 * math.pi * self.radius * self.height
        on_side = rng.random(n) < side / self.seen_area
        phi = rng.uniform(0, 2 * math.pi, n)
        r = np.where(on_side, self.radius, self.radius * np.sqrt(rng.random(n)))
        z = np.where(on_side, rng.uniform(0, self.height, n), self.height)
        return np.column_stack([self.xy[0] + r * np.cos(phi), self.xy[1] + r * np.sin(phi), z])

    def surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) area-uniform points on the whole closed surface (the bottom too)."""
        a = np.array([2 * math.pi * self.radius * self.height, math.pi * self.radius ** 2,
                      math.pi * self.radius ** 2])
        part = rng.choice(3, n, p=a / a.sum())
        phi = rng.uniform(0, 2 * math.pi, n)
        r = np.where(part == 0, self.radius, self.radius * np.sqrt(rng.random(n)))
        z = np.where(part == 0, rng.uniform(0, self.height, n), np.where(part == 1, self.height, 0.0))
        return np.column_stack([self.xy[0] + r * np.cos(phi), self.xy[1] + r * np.sin(phi), z])

    def distance(self, p: np.ndarray) -> np.ndarray:
        """(N,) unsigned distance of points (N, 3) to the closed surface, metres."""
        q = np.asarray(p, np.float64)
        dr = np.hypot(q[:, 0] - self.xy[0], q[:, 1] - self.xy[1]) - self.radius
        dz = np.abs(q[:, 2] - self.height / 2) - self.height / 2
        outside = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
        return np.abs(np.where((dr > 0) | (dz > 0), outside, np.maximum(dr, dz)))


@dataclass(frozen=True)
class Box:
    """A box on the table: centre (x, y), size along its own x, y and its height, yaw about z."""

    xy: tuple[float, float] = (-0.04, -0.025)
    size: tuple[float, float, float] = (0.05, 0.035, 0.03)
    yaw_deg: float = 25.0

    @property
    def volume(self) -> float:
        return float(np.prod(self.size))

    def _to_world(self, local: np.ndarray) -> np.ndarray:
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        x, y = local[:, 0], local[:, 1]
        return np.column_stack([self.xy[0] + c * x - s * y, self.xy[1] + s * x + c * y, local[:, 2]])

    def _local(self, p: np.ndarray) -> np.ndarray:
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        x, y = p[:, 0] - self.xy[0], p[:, 1] - self.xy[1]
        return np.column_stack([c * x + s * y, -s * x + c * y, p[:, 2] - self.size[2] / 2])

    def _faces(self, n: int, rng: np.random.Generator, *, bottom: bool) -> np.ndarray:
        a, b, h = self.size
        # faces: +x, -x, +y, -y, top, (bottom)
        areas = np.array([b * h, b * h, a * h, a * h, a * b] + ([a * b] if bottom else []))
        face = rng.choice(len(areas), n, p=areas / areas.sum())
        u, v = rng.random(n) - 0.5, rng.random(n) - 0.5
        loc = np.empty((n, 3))
        for f, (ax, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)][:len(areas)]):
            m = face == f
            o1, o2 = [k for k in range(3) if k != ax]
            loc[m, ax] = sign * self.size[ax] / 2
            loc[m, o1] = u[m] * self.size[o1]
            loc[m, o2] = v[m] * self.size[o2]
        loc[:, 2] += h / 2
        return self._to_world(loc)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self._faces(n, rng, bottom=False)

    def surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self._faces(n, rng, bottom=True)

    def distance(self, p: np.ndarray) -> np.ndarray:
        d = np.abs(self._local(np.asarray(p, np.float64))) - np.asarray(self.size) / 2
        outside = np.linalg.norm(np.maximum(d, 0), axis=1)
        return np.abs(np.where((d > 0).any(axis=1), outside, d.max(axis=1)))


@dataclass(frozen=True)
class Sphere:
    """A ball resting on the table (its centre ``radius`` above the top); the scanner misses the
    cap of ``unseen_m`` height round the contact point."""

    xy: tuple[float, float] = (-0.01, 0.045)
    radius: float = 0.022
    unseen_m: float = 0.003

    @property
    def volume(self) -> float:
        return 4.0 / 3.0 * math.pi * self.radius ** 3

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.xy[0], self.xy[1], self.radius])

    def _zone(self, n: int, rng: np.random.Generator, z0: float) -> np.ndarray:
        # area-uniform on a sphere: z uniform (Archimedes), here over [z0, 2r]
        z = rng.uniform(z0, 2 * self.radius, n)
        phi = rng.uniform(0, 2 * math.pi, n)
        rho = np.sqrt(np.maximum(self.radius ** 2 - (z - self.radius) ** 2, 0))
        return np.column_stack([self.xy[0] + rho * np.cos(phi), self.xy[1] + rho * np.sin(phi), z])

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self._zone(n, rng, self.unseen_m)

    def surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self._zone(n, rng, 0.0)

    def distance(self, p: np.ndarray) -> np.ndarray:
        return np.abs(np.linalg.norm(np.asarray(p, np.float64) - self.centre, axis=1) - self.radius)


def default_objects() -> tuple:
    """The cylinder, the box and the sphere of the tests, apart from each other on the table."""
    return (Cylinder(), Box(), Sphere())


def table_scene_cloud(n_points: int = 250_000, *, objects=None, noise_m: float = 0.0001,
                      stray_fraction: float = 0.002, table_radius_m: float = 0.1,
                      table_fraction: float = 0.25, seed: int = 0, colors: bool = True):
    """A turntable cloud of objects on the table, with noise and stray points.

    Args:
        n_points: points on the objects and the table (stray points come on top).
        objects: the shapes (default :func:`default_objects`).
        noise_m: isotropic Gaussian noise sigma, metres.
        stray_fraction: stray points, as a share of ``n_points``, uniform in the box over the table.
        table_radius_m: the table top's disc (z = 0).
        table_fraction: the share of ``n_points`` on the table top.
        seed: random seed.
        colors: give each object its own colour (the table grey, strays white).

    Returns:
        points (M, 3) float64, colors (M, 3) uint8 or None, labels (M,) int32: 0 the table,
        i + 1 object i, -1 a stray point.
    """
    rng = np.random.default_rng(seed)
    objects = default_objects() if objects is None else tuple(objects)
    n_table = int(n_points * table_fraction)
    n_obj = n_points - n_table
    areas = np.array([_seen_area(o) for o in objects])
    counts = np.floor(n_obj * areas / areas.sum()).astype(int)
    parts, labels = [], []
    r = table_radius_m * np.sqrt(rng.random(n_table))
    phi = rng.uniform(0, 2 * math.pi, n_table)
    table = np.column_stack([r * np.cos(phi), r * np.sin(phi), np.zeros(n_table)])
    # the table top hidden under each object is not seen
    hidden = np.zeros(n_table, bool)
    for o in objects:
        hidden |= _under(o, table)
    parts.append(table[~hidden])
    labels.append(np.zeros(int((~hidden).sum()), np.int32))
    for i, (o, k) in enumerate(zip(objects, counts)):
        parts.append(o.sample(int(k), rng))
        labels.append(np.full(int(k), i + 1, np.int32))
    pts = np.concatenate(parts)
    pts = pts + rng.normal(0.0, noise_m, pts.shape)
    n_stray = int(round(n_points * stray_fraction))
    top = max(_top(o) for o in objects) if objects else 0.05
    stray = np.column_stack([rng.uniform(-table_radius_m, table_radius_m, (n_stray, 2)),
                             rng.uniform(0.002, 1.3 * top, n_stray)])
    # a stray point is one off every surface: those that fell within 2 mm of one are not strays
    off = np.ones(n_stray, bool)
    for o in objects:
        off &= o.distance(stray) > 0.002
    stray = stray[off]
    pts = np.concatenate([pts, stray])
    lab = np.concatenate(labels + [np.full(len(stray), -1, np.int32)])
    cols = None
    if colors:
        palette = np.array([[150, 150, 150], [200, 60, 40], [40, 160, 60], [50, 80, 200], [220, 200, 40]],
                           np.uint8)
        cols = np.where(lab[:, None] < 0, np.uint8(255), palette[np.clip(lab, 0, None) % len(palette)])
        cols = cols.astype(np.uint8)
    order = rng.permutation(len(pts))
    return pts[order], (None if cols is None else cols[order]), lab[order]


def _seen_area(o) -> float:
    if isinstance(o, Cylinder):
        return o.seen_area
    if isinstance(o, Box):
        a, b, h = o.size
        return 2 * (a + b) * h + a * b
    return 2 * math.pi * o.radius * (2 * o.radius - o.unseen_m)


def _top(o) -> float:
    return o.height if isinstance(o, Cylinder) else (o.size[2] if isinstance(o, Box) else 2 * o.radius)


def _under(o, p: np.ndarray) -> np.ndarray:
    """Table points covered by the object's footprint."""
    if isinstance(o, Cylinder):
        return np.hypot(p[:, 0] - o.xy[0], p[:, 1] - o.xy[1]) < o.radius
    if isinstance(o, Box):
        loc = o._local(p)
        return (np.abs(loc[:, 0]) < o.size[0] / 2) & (np.abs(loc[:, 1]) < o.size[1] / 2)
    return np.hypot(p[:, 0] - o.xy[0], p[:, 1] - o.xy[1]) < 0.2 * o.radius
