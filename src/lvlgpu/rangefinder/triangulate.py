"""Triangulation and placement of laser points (seed paper eq. 1-9, CONVENTIONS.md).

A laser pixel at column u, row v of frame k (head angle phi_k) has ppx = u - cx > 0 and depth
D = h f_px / ppx along the optical axis (eq. 1-2). With d = (-cos phi, -sin phi, 0) the viewing
direction, r = (-sin phi, cos phi, 0) the camera's right and z up:

    paper:  p = P + D d + D (cy - v) / f_px z            (eq. 5, 7-9)
    exact:  p = P + D d + h r + D (cy - v) / f_px z      (the point lies on the laser sheet)

Written against the array namespace of ``u`` (numpy, torch via array-api-compat, jax.numpy);
no in-place updates, no loops over points. Float policy: the dtype of ``u`` (float32 in the
pipeline; float64 when the caller wants the reference).
"""

from __future__ import annotations

import math

import numpy as np

from lvlgpu.backend import array_device, array_namespace
from lvlgpu.errors import InputError

GEOMETRIES = ("exact", "paper")


def _namespace(x):
    return array_namespace(x)


def triangulate(u, *, angles_rad, f_px: float, cx: float, cy: float, baseline_m: float,
                position_m, geometry: str = "exact", v=None):
    """Place laser pixels in space.

    Args:
        u: (B, H) float laser column per frame and row, pixels; NaN where no laser.
        angles_rad: (B,) head angle phi of each frame, radians (same namespace as ``u``, or a
            sequence of numbers).
        f_px: focal length in pixels (f / Hr).
        cx, cy: principal point, pixels.
        baseline_m: laser sheet offset h towards +u, metres.
        position_m: (3,) head position P, metres.
        geometry: "exact" (adds h r) or "paper" (eq. 5 as published).
        v: (H,) row of each column of ``u`` (default 0..H-1, the frame's rows).

    Returns:
        (B, H, 3) points in metres, dtype of ``u``; NaN where ``u`` is NaN or u <= cx (behind the
        sheet's vanishing column, no finite depth).
    """
    if geometry not in GEOMETRIES:
        raise InputError(f"must be exact or paper, got {geometry!r}", key="--geometry")
    if not (isinstance(f_px, (int, float)) and f_px > 0 and math.isfinite(f_px)):
        raise InputError(f"must be a finite number > 0, got {f_px!r}", key="f_px")
    if not (isinstance(baseline_m, (int, float)) and baseline_m > 0):
        raise InputError(f"must be a number > 0, got {baseline_m!r}", key="baseline_m")
    xp = _namespace(u)
    if u.ndim != 2:
        raise InputError(f"must be (B, H), got shape {tuple(u.shape)}", key="u")
    b, h = u.shape
    phi = _like(xp, angles_rad, u)
    if phi.shape != (b,):
        raise InputError(f"must have shape ({b},) to match u, got {tuple(phi.shape)}", key="angles_rad")
    pos = np.asarray(position_m, dtype=np.float64)
    if pos.shape != (3,):
        raise InputError(f"must be 3 numbers, got {position_m!r}", key="position_m")
    vv = _like(xp, np.arange(h) if v is None else v, u)
    if vv.shape != (h,):
        raise InputError(f"must have shape ({h},) to match u, got {tuple(vv.shape)}", key="v")
    return _place(xp, u, phi, vv, f_px=float(f_px), cx=float(cx), cy=float(cy),
                  h=float(baseline_m), pos=tuple(float(p) for p in pos), exact=geometry == "exact")


def _like(xp, x, ref):
    """``x`` (numbers, numpy or native array) as an array of ``ref``'s namespace, device, dtype."""
    if isinstance(x, (list, tuple)) or (isinstance(x, np.ndarray) and not isinstance(ref, np.ndarray)):
        x = xp.asarray(np.asarray(x), device=array_device(ref))
    return xp.astype(x, ref.dtype)


def _place(xp, u, phi, v, *, f_px, cx, cy, h, pos, exact):
    ppx = u - cx
    valid = ppx > 0  # NaN compares False
    safe = xp.where(valid, ppx, xp.ones_like(ppx))
    depth = xp.where(valid, (h * f_px) / safe, xp.full_like(ppx, float("nan")))
    cos = xp.cos(phi)[:, None]
    sin = xp.sin(phi)[:, None]
    x = pos[0] - depth * cos
    y = pos[1] - depth * sin
    z = pos[2] + depth * ((cy - v[None, :]) / f_px)
    if exact:
        x = x - h * sin
        y = y + h * cos
    return xp.stack([x, y, z], axis=-1)


def depth_from_u(u, *, f_px: float, cx: float, baseline_m: float):
    """Depth D = h f_px / (u - cx) along the optical axis (eq. 1-2); NaN where u <= cx."""
    xp = _namespace(u)
    ppx = u - cx
    valid = ppx > 0
    safe = xp.where(valid, ppx, xp.ones_like(ppx))
    return xp.where(valid, (baseline_m * f_px) / safe, xp.full_like(ppx, float("nan")))
