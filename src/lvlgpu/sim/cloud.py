"""The room as a point cloud: area-uniform samples of its surfaces, rotated, with noise and truth."""

from __future__ import annotations

import math

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.sim.atlanta import PolygonRoom, atlanta_room, move_truth, sample_polygon_room
from lvlgpu.sim.room import PLANE_AXES, Room, default_room
from lvlgpu.sim.texture import surface_rgb

ROOMS = {"default": default_room, "atlanta": atlanta_room}
_MAX_DRAWS = 64  # rejection rounds per surface; holes cover far less than half of any surface


def rotation_matrix(yaw_deg: float, tilt_deg: float) -> np.ndarray:
    """R = R_z(yaw) R_x(tilt), right-handed, (3, 3) float64."""
    y, t = math.radians(yaw_deg), math.radians(tilt_deg)
    rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(t), -math.sin(t)], [0.0, math.sin(t), math.cos(t)]])
    return rz @ rx


def _sample_surface(surf, count: int, rng: np.random.Generator) -> np.ndarray:
    (a0, a1), (b0, b1) = surf.bounds
    ia, ib = PLANE_AXES[surf.axis]
    chunks, have = [np.empty((0, 3))], 0
    for _ in range(_MAX_DRAWS):
        if have >= count:
            break
        m = int((count - have) * 1.2) + 16
        s = rng.uniform(a0, a1, m)
        t = rng.uniform(b0, b1, m)
        keep = np.ones(m, bool)
        for (h0, h1), (g0, g1) in surf.holes:
            keep &= ~((s > h0) & (s < h1) & (t > g0) & (t < g1))
        pts = np.empty((int(keep.sum()), 3))
        pts[:, surf.axis] = surf.offset_m
        pts[:, ia] = s[keep]
        pts[:, ib] = t[keep]
        chunks.append(pts)
        have += len(pts)
    if have < count:
        raise RuntimeError(f"sampling {surf.name}: {have} of {count} points after {_MAX_DRAWS} rounds")
    return np.concatenate(chunks)[:count]


def sample_room_cloud(n_points: int, *, yaw_deg: float = 0.0, tilt_deg: float = 0.0,
                      noise_m: float = 0.0, seed: int = 0, room: Room | PolygonRoom | str | None = None,
                      laser_color: str = "green", move=None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Area-uniform samples of the room's surfaces with their colours, rotated and noisy.

    The cloud is rotated about the room's origin (0, 0, 0): ``p' = R_z(yaw) R_x(tilt) p``, then
    isotropic Gaussian noise of ``noise_m`` is added. Levelling with ``q = R_x(v) R_z(h) p'``,
    ``[h, v] = truth["rotation_deg"] = [-yaw, -tilt]``, gives back the room's axes. ``move``, a 4x4
    rigid transform (:func:`lvlgpu.sim.atlanta.rigid_move`), then moves the whole cloud and its truth.

    Args:
        n_points: N, the number of points.
        yaw_deg: rotation about z, degrees.
        tilt_deg: rotation about x, degrees (applied first).
        noise_m: noise standard deviation per coordinate, metres.
        seed: seeds positions and noise.
        room: the scene (default :func:`default_room`; "atlanta" or a :class:`PolygonRoom` for the
            non-orthogonal room of :func:`lvlgpu.sim.atlanta.atlanta_room`); only ``in_room``
            surfaces are sampled.
        laser_color: colour of the laser-coloured poster.
        move: optional (4, 4) rigid transform applied last (truth "move_matrix").

    Returns:
        points: (N, 3) float64, metres.
        colors: (N, 3) uint8 RGB, the surface colour at the unrotated, noise-free point.
        truth: dict with "rotation_deg" [-yaw, -tilt], "yaw_deg", "tilt_deg", "rotation_matrix"
            (3x3 list), "rotation_about" [0, 0, 0], "noise_m", "seed", "n_points", "planes"
            (the planes.json records with normal and offset_m in the rotated frame and "points",
            the number of samples on each; extent_m / cutouts stay in room coordinates) and
            "surface_id" (N,) int32. The atlanta room's planes also carry "outline_m" (moved
            with the cloud) and "name"; its truth has "room": "atlanta".
    """
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 1:
        raise InputError(f"must be a whole number >= 1, got {n_points!r}", key="--points")
    for name, value in (("--yaw", yaw_deg), ("--tilt", tilt_deg), ("--noise", noise_m)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"must be a finite number, got {value!r}", key=name)
    if noise_m < 0:
        raise InputError(f"must be >= 0, got {noise_m!r}", key="--noise")
    matrix = _check_move(move)
    room = ROOMS[room]() if isinstance(room, str) and room in ROOMS else room
    if isinstance(room, str):
        raise InputError(f"must be one of {', '.join(ROOMS)}, got {room!r}", key="--room")
    room = default_room() if room is None else room
    rng = np.random.default_rng(seed)
    if isinstance(room, PolygonRoom):
        planes = room.planes()
        pts, sid, rgb, counts = sample_polygon_room(room, int(n_points), rng)
        order = rng.permutation(len(pts))
        pts, sid, rgb = pts[order], sid[order], rgb[order]
        colors = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    else:
        surfs = [s for s in room.surfaces if s.in_room]
        planes = [s.plane_truth() for s in surfs]
        areas = np.array([p["area_m2"] for p in planes])
        counts = rng.multinomial(int(n_points), areas / areas.sum())
        pts = np.concatenate([_sample_surface(s, int(c), rng) for s, c in zip(surfs, counts)])
        sid = np.repeat(np.array([s.id for s in surfs], np.int32), counts)
        order = rng.permutation(len(pts))
        pts, sid = pts[order], sid[order]
        colors = np.clip(np.rint(surface_rgb(room, sid, pts, laser_color=laser_color)), 0, 255).astype(np.uint8)
    rot = rotation_matrix(yaw_deg, tilt_deg)
    out = pts @ rot.T
    if noise_m > 0:
        out = out + rng.normal(0.0, noise_m, out.shape)
    for p, c in zip(planes, counts):
        n = rot @ np.asarray(p["normal"])
        p["normal"] = [float(v) for v in n]
        p["points"] = int(c)
        if "outline_m" in p:
            p["outline_m"] = (np.asarray(p["outline_m"]) @ rot.T).tolist()
    if matrix is not None:
        out = out @ matrix[:3, :3].T + matrix[:3, 3]
        move_truth(planes, matrix)
    truth = {"rotation_deg": [0.0 - float(yaw_deg), 0.0 - float(tilt_deg)], "yaw_deg": float(yaw_deg),
             "tilt_deg": float(tilt_deg), "rotation_matrix": rot.tolist(), "rotation_about": [0.0, 0.0, 0.0],
             "noise_m": float(noise_m), "seed": int(seed), "n_points": int(n_points), "planes": planes,
             "surface_id": sid}
    if isinstance(room, PolygonRoom):
        truth["room"] = "atlanta"
    if matrix is not None:
        truth["move_matrix"] = matrix.tolist()
    return out, colors, truth


def _check_move(move) -> np.ndarray | None:
    if move is None:
        return None
    m = np.asarray(move, np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)) or np.abs(m[:3, :3] @ m[:3, :3].T - np.eye(3)).max() > 1e-9 \
            or np.linalg.det(m[:3, :3]) < 0 or np.abs(m[3] - [0, 0, 0, 1]).max() > 0:
        raise InputError("must be a 4x4 rigid transform (a rotation and a shift)", key="--move")
    return m
