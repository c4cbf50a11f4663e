"""Ray casting against the room's axis-aligned rectangles (vectorised over rays)."""

from __future__ import annotations

import numpy as np

from lvlgpu.sim.room import PLANE_AXES, Room

# bounds are closed by this much (per dtype) so seams between surfaces leak no rays
_EDGE = {np.dtype(np.float32): 2e-5, np.dtype(np.float64): 1e-9}


def cast(room: Room, origin: np.ndarray, dirs: np.ndarray, *, t_min: float = 1e-9,
         skip: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """First hit of rays ``origin + t dirs``, t > t_min.

    Args:
        room: the scene.
        origin: (3,) or (N, 3) ray origins, metres.
        dirs: (N, 3) ray directions (any length; t is in units of that length).
        t_min: smallest accepted t.
        skip: surface ids to ignore.

    Returns:
        t: (N,) ray parameter of the first hit (inf where none), dtype of ``dirs``.
        surface_id: (N,) int32 surface index (-1 where none).
    """
    dirs = np.asarray(dirs)
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise ValueError(f"dirs: expected (N, 3), got {dirs.shape}")
    origin = np.asarray(origin, dtype=dirs.dtype)
    o = np.broadcast_to(origin, dirs.shape) if origin.ndim == 2 else origin[None, :]
    n = len(dirs)
    best = np.full(n, np.inf, dtype=dirs.dtype)
    sid = np.full(n, -1, dtype=np.int32)
    edge = _EDGE.get(dirs.dtype, 1e-9)
    # a ray (nearly) parallel to a plane gives t = +-inf (or overflows in float32): no hit
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for surf in room.surfaces:
            if surf.id in skip:
                continue
            a = surf.axis
            ia, ib = PLANE_AXES[a]
            t = (surf.offset_m - o[:, a]) / dirs[:, a]
            ok = (t > t_min) & (t < best)
            if not ok.any():
                continue
            qa = o[:, ia] + t * dirs[:, ia]
            qb = o[:, ib] + t * dirs[:, ib]
            (a0, a1), (b0, b1) = surf.bounds
            ok &= (qa >= a0 - edge) & (qa <= a1 + edge) & (qb >= b0 - edge) & (qb <= b1 + edge)
            for (h0, h1), (g0, g1) in surf.holes:
                ok &= ~((qa > h0) & (qa < h1) & (qb > g0) & (qb < g1))
            best = np.where(ok, t, best)
            sid = np.where(ok, np.int32(surf.id), sid)
    return best, sid
