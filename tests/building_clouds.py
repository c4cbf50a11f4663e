"""Small campaigns for the registration tests: a ring of rooms, scanned by ray casting, with truth.

Each room is square, its walls axis-aligned rectangles with door holes to the next room of the
ring (so the campaign closes a loop), a box or two of furniture per room to break the symmetry.
A position sees what a test-scanner head at 1.2 m sees: rays over 360 deg of azimuth and +-15 deg
of elevation (no floor or ceiling close by), first hits only, noise added. Its cloud is expressed
as its scan.toml places it: the nominal pose is the true one perturbed by up to ``offset_m`` and
``offset_deg`` (position 0 exact: it defines the site frame).
"""

from __future__ import annotations

import math

import numpy as np

from lvlgpu.register import invert_pose, make_pose
from lvlgpu.sim.raycast import cast
from lvlgpu.sim.room import Room, Surface, Texture

TEX = Texture("plain", (150, 150, 150), (150, 150, 150))


def rz(deg: float) -> np.ndarray:
    t = math.radians(deg)
    return np.array([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])


def ring_building(rooms_x: int = 3, rooms_y: int = 2, size_m: float = 4.0, height_m: float = 2.6,
                  door_m: float = 0.9, seed: int = 0) -> Room:
    """rooms_x x rooms_y rooms on a grid; doors join neighbours along the ring (the grid's outline)."""
    rng = np.random.default_rng(seed)
    ring = [(i, 0) for i in range(rooms_x)] + [(rooms_x - 1, j) for j in range(1, rooms_y)]
    ring += [(i, rooms_y - 1) for i in range(rooms_x - 2, -1, -1)] + [(0, j) for j in range(rooms_y - 2, 0, -1)]
    doors = {tuple(sorted((ring[k], ring[(k + 1) % len(ring)]))) for k in range(len(ring))}
    specs = []

    def wall(axis, offset, lo, hi, holes=()):
        specs.append(dict(name=f"wall{len(specs)}", kind="wall", axis=axis, offset_m=offset,
                          bounds=((lo, hi), (0.0, height_m)), holes=holes, texture=TEX))

    for gx in range(rooms_x + 1):  # walls x = const
        for gy in range(rooms_y):
            a, b = (gx - 1, gy), (gx, gy)
            lo, hi = gy * size_m, (gy + 1) * size_m
            holes = ()
            if tuple(sorted((a, b))) in doors:
                c = lo + rng.uniform(1.0, size_m - 1.0 - door_m)
                holes = (((c, c + door_m), (0.0, 2.05)),)
            wall(0, gx * size_m, lo, hi, holes)
    for gy in range(rooms_y + 1):  # walls y = const
        for gx in range(rooms_x):
            a, b = (gx, gy - 1), (gx, gy)
            lo, hi = gx * size_m, (gx + 1) * size_m
            holes = ()
            if tuple(sorted((a, b))) in doors:
                c = lo + rng.uniform(1.0, size_m - 1.0 - door_m)
                holes = (((c, c + door_m), (0.0, 2.05)),)
            wall(1, gy * size_m, lo, hi, holes)
    for gx in range(rooms_x):  # a box per room, somewhere along a wall
        for gy in range(rooms_y):
            x0 = gx * size_m + rng.uniform(0.3, size_m - 1.3)
            y0 = gy * size_m + rng.uniform(0.3, size_m - 1.3)
            w, d, h = rng.uniform(0.5, 1.0), rng.uniform(0.5, 1.0), rng.uniform(0.8, 1.8)
            for axis, off, b in ((0, x0, ((y0, y0 + d), (0.0, h))), (0, x0 + w, ((y0, y0 + d), (0.0, h))),
                                 (1, y0, ((x0, x0 + w), (0.0, h))), (1, y0 + d, ((x0, x0 + w), (0.0, h))),
                                 (2, h, ((x0, x0 + w), (y0, y0 + d)))):
                specs.append(dict(name=f"box{len(specs)}", kind="box", axis=axis, offset_m=off, bounds=b,
                                  texture=TEX))
    w_all, h_all = rooms_x * size_m, rooms_y * size_m
    specs.append(dict(name="floor", kind="floor", axis=2, offset_m=0.0, bounds=((0, w_all), (0, h_all)), texture=TEX))
    specs.append(dict(name="ceiling", kind="ceiling", axis=2, offset_m=height_m, bounds=((0, w_all), (0, h_all)),
                      texture=TEX))
    surfaces = tuple(Surface(id=i, **s) for i, s in enumerate(specs))
    return Room(surfaces=surfaces, extent_m=((0.0, w_all), (0.0, h_all), (0.0, height_m)))


def scan_points(room: Room, head, *, azimuth: int = 720, elevation: int = 125, half_fov_deg: float = 15.0,
                noise_m: float = 0.003, seed: int = 0) -> np.ndarray:
    """First hits of a +-half_fov fan of rays from ``head`` (world frame), noisy."""
    az = np.radians(np.arange(azimuth) * 360.0 / azimuth)
    el = np.radians(np.linspace(-half_fov_deg, half_fov_deg, elevation))
    a, e = np.meshgrid(az, el, indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    t, sid = cast(room, np.asarray(head, np.float64), dirs)
    ok = np.isfinite(t) & (t < 30.0)
    pts = np.asarray(head) + dirs[ok] * t[ok, None]
    return pts + np.random.default_rng(seed).normal(0.0, noise_m, pts.shape)


def ring_positions(rooms_x: int = 3, rooms_y: int = 2, size_m: float = 4.0, per_room: int = 1,
                   seed: int = 0, room: Room | None = None) -> list[np.ndarray]:
    """Head positions at 1.2 m, in ring order: ``per_room`` in each room, and one in each door of
    the ring (a surveyor's station that sees both rooms), so neighbours share a good view."""
    rng = np.random.default_rng(seed + 100)
    out = []
    ring = [(i, 0) for i in range(rooms_x)] + [(rooms_x - 1, j) for j in range(1, rooms_y)]
    ring += [(i, rooms_y - 1) for i in range(rooms_x - 2, -1, -1)] + [(0, j) for j in range(rooms_y - 2, 0, -1)]
    doors = [s for s in (room.surfaces if room is not None else ()) if s.kind == "wall" and s.holes]
    for k, (gx, gy) in enumerate(ring):
        for _ in range(per_room):
            c = np.array([(gx + 0.5) * size_m, (gy + 0.5) * size_m, 1.2])
            out.append(c + np.r_[rng.uniform(-1.0, 1.0, 2), 0.0] * (size_m / 5))
        nx, ny = ring[(k + 1) % len(ring)]
        for s in doors:  # the door between this room and the next
            (h0, h1), _ = s.holes[0]
            mid = 0.5 * (h0 + h1)
            p = np.array([mid, s.offset_m, 1.2]) if s.axis == 1 else np.array([s.offset_m, mid, 1.2])
            a = np.floor(p[:2] / size_m - 0.5 * np.eye(2)[s.axis]).astype(int)
            b = a + np.eye(2, dtype=int)[s.axis]
            if {tuple(a), tuple(b)} == {(gx, gy), (nx, ny)}:
                out.append(p)
    return out


def campaign(*, rooms_x: int = 3, rooms_y: int = 2, per_room: int = 1, offset_m: float = 0.15,
             offset_deg: float = 8.0, dz_m: float = 0.05, seed: int = 0, **scan):
    """Clouds as their scan.toml places them, priors, and the truth.

    Returns:
        (clouds, heads_nominal (n, 3), truth 4x4 per position: T(true) T(nominal)^-1, room)
    """
    from lvlgpu.register.posegraph import Prior

    room = ring_building(rooms_x, rooms_y, seed=seed)
    heads = ring_positions(rooms_x, rooms_y, per_room=per_room, seed=seed, room=room)
    rng = np.random.default_rng(seed + 7)
    clouds, priors, truth = [], [], []
    for k, head in enumerate(heads):
        yaw_true = rng.uniform(0, 360)
        if k == 0:
            nom_p, yaw_nom = head, yaw_true
        else:
            d = rng.normal(0, 1, 2)
            nom_p = head + np.r_[d / np.linalg.norm(d) * rng.uniform(0.5, 1.0) * offset_m,
                                 rng.choice([-1, 1]) * dz_m]
            yaw_nom = yaw_true + rng.choice([-1, 1]) * rng.uniform(0.5, 1.0) * offset_deg
        world = scan_points(room, head, seed=seed + k, **scan)
        t_true, t_nom = make_pose(rz(yaw_true), head), make_pose(rz(yaw_nom), nom_p)
        local = (world - head) @ rz(yaw_true)  # head frame
        clouds.append(local @ rz(yaw_nom).T + nom_p)
        priors.append(Prior(tuple(float(v) for v in nom_p)))
        truth.append(t_true @ invert_pose(t_nom))
    return clouds, priors, truth, room
