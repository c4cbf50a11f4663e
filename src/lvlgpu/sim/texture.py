"""Procedural albedo: hashed value noise, tiles, stripes, wood grain, a plain wall, a dark sky.

Everything is a pure function of the in-plane coordinates (metres) and the texture's seed, so the
truth colour of a point and the rendered pixel come from the same formula. Colours are float32
RGB in 0..255, already multiplied by the surface's ambient ``shade`` (what the camera sees).
"""

from __future__ import annotations

import numpy as np

from lvlgpu.sim.room import PLANE_AXES, Room, Surface, Texture

LASER_OBJECT_RGB = {"green": (38.0, 226.0, 62.0), "red": (228.0, 36.0, 44.0)}


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice -> float32 in [0, 1) (a murmur-style finaliser on uint32)."""
    x = (ix.astype(np.int64).astype(np.uint32) * np.uint32(0x27D4EB2D)) ^ \
        (iy.astype(np.int64).astype(np.uint32) * np.uint32(0x165667B1)) ^ \
        np.uint32((seed * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF)
    x = x ^ (x >> np.uint32(15))
    x = x * np.uint32(0x2C1B3C6D)
    x = x ^ (x >> np.uint32(12))
    x = x * np.uint32(0x297A2D39)
    x = x ^ (x >> np.uint32(15))
    return (x >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) on the unit lattice."""
    fx0 = np.floor(x)
    fy0 = np.floor(y)
    tx = (x - fx0).astype(np.float32)
    ty = (y - fy0).astype(np.float32)
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)
    ix = fx0.astype(np.int64)
    iy = fy0.astype(np.int64)
    v00 = _hash(ix, iy, seed)
    v10 = _hash(ix + 1, iy, seed)
    v01 = _hash(ix, iy + 1, seed)
    v11 = _hash(ix + 1, iy + 1, seed)
    a = v00 + (v10 - v00) * tx
    b = v01 + (v11 - v01) * tx
    return a + (b - a) * ty


def fbm(x: np.ndarray, y: np.ndarray, seed: int, octaves: int = 5) -> np.ndarray:
    """Fractal sum of value noise, normalised to [0, 1)."""
    total = np.zeros(np.shape(x), np.float32)
    amp, norm, freq = 1.0, 0.0, 1.0
    for i in range(octaves):
        total += np.float32(amp) * value_noise(x * freq, y * freq, seed * 31 + i)
        norm += amp
        amp *= 0.55
        freq *= 2.03
    return total / np.float32(norm)


def _mix(a, b, t: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    return a + (b - a) * t[..., None]


def texture_rgb(tex: Texture, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Albedo of a texture at in-plane coordinates.

    Args:
        tex: the texture.
        s, t: (N,) coordinates along the surface's two in-plane axes, metres.

    Returns:
        (N, 3) float32 RGB, 0..255.
    """
    sc = tex.scale_m
    seed = tex.seed
    grain = value_noise(s / 0.011, t / 0.011, seed + 1000) - 0.5  # ~1 cm grain for matching
    if tex.pattern == "noise":
        v = fbm(s / sc, t / sc, seed)
        v = np.clip((v - 0.5) * 1.8 + 0.5 + 0.35 * grain, 0.0, 1.0)
        return _mix(tex.color_a, tex.color_b, v)
    if tex.pattern == "tiles":
        i = np.floor(s / sc)
        j = np.floor(t / sc)
        fs = s / sc - i
        ft = t / sc - j
        grout = (np.minimum(fs, 1.0 - fs) < 0.035) | (np.minimum(ft, 1.0 - ft) < 0.035)
        tint = _hash(i, j, seed)
        mottle = fbm(s / (0.4 * sc), t / (0.4 * sc), seed + 7, octaves=3)
        v = np.clip(0.25 + 0.5 * tint + 0.5 * (mottle - 0.5) + 0.3 * grain, 0.0, 1.0)
        rgb = np.asarray(tex.color_a, np.float32) * (0.7 + 0.45 * v)[:, None]
        return np.where(grout[:, None], np.asarray(tex.color_b, np.float32), rgb)
    if tex.pattern == "stripes":
        # stripes of irregular width along s: each 'cell' of width sc holds one stripe colour
        warp = s / sc + 0.6 * fbm(s / (4 * sc), t / (4 * sc), seed, octaves=2)
        i = np.floor(warp)
        v = _hash(i, np.zeros_like(i), seed)
        pin = np.abs(warp - i - 0.5) < 0.04
        mottle = fbm(s / 0.05, t / 0.05, seed + 3, octaves=3) - 0.5
        v = np.clip(v + 0.45 * mottle + 0.3 * grain, 0.0, 1.0)
        rgb = _mix(tex.color_a, tex.color_b, v)
        return np.where(pin[:, None], rgb * np.float32(0.75), rgb)
    if tex.pattern == "wood":
        ring = np.sin(s / sc * 2.0 * np.pi + 6.0 * fbm(s / 0.3, t / 0.04, seed, octaves=3))
        v = np.clip(0.5 + 0.35 * ring + 0.3 * grain, 0.0, 1.0)
        return _mix(tex.color_a, tex.color_b, v.astype(np.float32))
    if tex.pattern == "plain":
        fine = value_noise(s / sc, t / sc, seed) - 0.5  # +-1 DN at most
        return np.asarray(tex.color_a, np.float32) + (2.0 * fine)[:, None]
    if tex.pattern == "sky":
        v = np.clip(0.5 + 0.5 * (fbm(s / sc, t / sc, seed, octaves=3) - 0.5), 0.0, 1.0)
        return _mix(tex.color_a, tex.color_b, v)
    raise ValueError(f"texture.pattern: unknown pattern {tex.pattern!r}")


def in_rect(s: np.ndarray, t: np.ndarray, rect) -> np.ndarray:
    (a0, a1), (b0, b1) = rect
    return (s >= a0) & (s <= a1) & (t >= b0) & (t <= b1)


def region_mask(surface: Surface, points: np.ndarray, kind: str) -> np.ndarray:
    """(N,) bool: the points (N, 3) lie in one of the surface's regions of this kind."""
    ia, ib = PLANE_AXES[surface.axis]
    s, t = points[:, ia], points[:, ib]
    mask = np.zeros(len(points), bool)
    for reg in surface.regions:
        if reg.kind == kind:
            mask |= in_rect(s, t, reg.bounds)
    return mask


def surface_rgb(room: Room, surface_id: np.ndarray, points: np.ndarray, *,
                laser_color: str = "green") -> np.ndarray:
    """The colour the camera sees (albedo x ambient shade) at points of known surfaces.

    Args:
        room: the scene.
        surface_id: (N,) int surface index, -1 where nothing was hit (colour 0).
        points: (N, 3) points on those surfaces, metres.
        laser_color: colour of the laser, which the laser-coloured poster imitates.

    Returns:
        (N, 3) float32 RGB, 0..255.
    """
    out = np.zeros((len(surface_id), 3), np.float32)
    for sid in np.unique(surface_id):
        if sid < 0:
            continue
        surf = room.surfaces[int(sid)]
        sel = np.flatnonzero(surface_id == sid)
        p = points[sel]
        ia, ib = PLANE_AXES[surf.axis]
        rgb = texture_rgb(surf.texture, p[:, ia], p[:, ib])
        if surf.regions:
            poster = region_mask(surf, p, "laser_object")
            if poster.any():
                base = np.asarray(LASER_OBJECT_RGB[laser_color], np.float32)
                jitter = value_noise(p[poster, ia] / 0.02, p[poster, ib] / 0.02, 99)[:, None] * 10.0 - 5.0
                rgb[poster] = base + jitter
            glossy = region_mask(surf, p, "glossy")
            if glossy.any():
                rgb[glossy] = rgb[glossy] * np.float32(0.8) + np.float32(0.2 * 190.0)  # varnish sheen
        out[sel] = np.clip(rgb * np.float32(surf.shade), 0.0, 255.0)
    return out
