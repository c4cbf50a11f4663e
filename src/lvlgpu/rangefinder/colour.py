"""Point colours from the next frame (seed paper eq. 10), by shift or by reprojection.

Frame k holds the laser stripe, so a point found in frame k takes its colour from frame k + 1
(frame 0 for the last), where the stripe has moved on:

- "shift" (eq. 10): sample frame k + 1 at (u + Delta_k, v), one global shift per pair. It is
  exact only at the image centre; towards the edges the rotation moves pixels further
  (f tan(theta + alpha) - f tan(theta)).
- "reproject": project the 3D point into frame k + 1, whose head angle is phi_k + dphi_k with
  dphi_k = atan(Delta_k / f_px) from the measured shift (the nominal step where unreliable), so the
  perspective is right across the whole image.

Both sample bilinearly, clamped to the image, then apply ``gamma``: c' = 255 (c / 255)^(1 / gamma).
Written against the array namespace of the inputs (numpy, torch via array-api-compat, jax).
"""

from __future__ import annotations

import numpy as np

from lvlgpu.backend import array_device, array_namespace
from lvlgpu.errors import InputError

MODES = ("reproject", "shift")


def _xp(*arrays):
    return array_namespace(*arrays)


def bilinear_sample(images, index, x, y):
    """Bilinear colour of points in a batch of images, clamped to the image.

    Args:
        images: (B, H, W, C) uint8 or float images.
        index: (N,) integer image of each point, 0 <= index < B.
        x: (N,) float column, pixels (integer = pixel centre).
        y: (N,) float row, pixels.

    Returns:
        (N, C) float32 sampled values.
    """
    xp = _xp(images, x)
    if images.ndim != 4:
        raise InputError(f"must be (B, H, W, C), got shape {tuple(images.shape)}", key="images")
    b, h, w, c = images.shape
    it = xp.int32 if b * h * w < 2**31 else xp.int64  # jax has no int64 unless x64 is enabled
    x = xp.clip(xp.astype(x, xp.float32), 0.0, float(w - 1))
    y = xp.clip(xp.astype(y, xp.float32), 0.0, float(h - 1))
    x0 = xp.clip(xp.astype(xp.floor(x), it), 0, max(w - 2, 0))
    y0 = xp.clip(xp.astype(xp.floor(y), it), 0, max(h - 2, 0))
    fx = (x - xp.astype(x0, xp.float32))[:, None]
    fy = (y - xp.astype(y0, xp.float32))[:, None]
    x1 = xp.clip(x0 + 1, 0, w - 1)
    y1 = xp.clip(y0 + 1, 0, h - 1)
    flat = xp.reshape(images, (b * h * w, c))
    base = xp.astype(index, it) * (h * w)

    def at(yy, xx):
        return xp.astype(xp.take(flat, base + yy * w + xx, axis=0), xp.float32)

    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bot = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    return top * (1 - fy) + bot * fy


def apply_gamma(colors, *, gamma: float = 1.0):
    """(N, 3) float colours 0-255 to uint8 with c' = 255 (c / 255)^(1 / gamma), rounded."""
    if not (isinstance(gamma, (int, float)) and gamma > 0):
        raise InputError(f"must be a number > 0, got {gamma!r}", key="--gamma")
    xp = _xp(colors)
    c = xp.clip(colors, 0.0, 255.0)
    if gamma != 1.0:
        c = 255.0 * (c / 255.0) ** (1.0 / gamma)
    return xp.astype(xp.round(c), xp.uint8)


def colour_by_shift(next_frames, index, u, v, *, dx, dy=None, gamma: float = 1.0):
    """Eq. 10: colour of the point found at (u, v) in frame k from frame k + 1 at (u + dx_k, v).

    Args:
        next_frames: (B, H, W, 3) uint8, entry k is the frame after the point's frame.
        index: (N,) point's frame within the batch.
        u, v: (N,) pixel of the point in its own frame.
        dx: (B,) shift of each pair (k, k + 1), pixels.
        dy: (B,) optional vertical shift (default none: eq. 10 shifts horizontally only).
        gamma: colour correction.

    Returns:
        (N, 3) uint8 RGB.
    """
    xp = _xp(next_frames, u)
    idx = xp.astype(index, xp.int32)
    x = u + xp.take(xp.astype(dx, u.dtype), idx, axis=0)
    y = v if dy is None else v + xp.take(xp.astype(dy, v.dtype), idx, axis=0)
    return apply_gamma(bilinear_sample(next_frames, idx, x, y), gamma=gamma)


def project(points, *, angles_rad, index, f_px: float, cx: float, cy: float, position_m):
    """Pixel (u, v) of points seen from the head at angle phi (CONVENTIONS.md camera model).

    Args:
        points: (N, 3) metres.
        angles_rad: (B,) head angle of each image.
        index: (N,) image of each point.
        f_px, cx, cy: camera, pixels.
        position_m: (3,) head position P (the camera centre, on the rotation axis).

    Returns:
        u, v: (N,) float pixel coordinates (NaN where the point is behind the camera).
    """
    xp = _xp(points)
    phi = xp.take(xp.astype(angles_rad, points.dtype), xp.astype(index, xp.int32), axis=0)
    q = points - xp.asarray(np.asarray(position_m, dtype=np.float64), dtype=points.dtype,
                            device=array_device(points))
    cos, sin = xp.cos(phi), xp.sin(phi)
    zc = -q[:, 0] * cos - q[:, 1] * sin  # along d = (-cos, -sin, 0)
    xc = -q[:, 0] * sin + q[:, 1] * cos  # along r = (-sin, cos, 0)
    ok = zc > 1e-9
    safe = xp.where(ok, zc, xp.ones_like(zc))
    nan = xp.full_like(zc, float("nan"))
    return (xp.where(ok, cx + f_px * xc / safe, nan), xp.where(ok, cy - f_px * q[:, 2] / safe, nan))


def project_points(points, *, angles_rad, index, f_px: float, cx: float, cy: float, position_m,
                   model=None):
    """:func:`project` on the ideal head (``model`` None), else through the calibrated model.

    ``model`` is a :class:`lvlgpu.rangefinder.camera_model.CameraModel`: lens distortion, the
    camera off the axis. Returns distorted pixels (u, v), NaN behind the camera.
    """
    if model is None:
        return project(points, angles_rad=angles_rad, index=index, f_px=f_px, cx=cx, cy=cy,
                       position_m=position_m)
    from lvlgpu.rangefinder.camera_model import world_to_pixels

    xp = _xp(points)
    phi = xp.take(xp.astype(angles_rad, points.dtype), xp.astype(index, xp.int32), axis=0)
    return world_to_pixels(points, phi, model, tuple(float(p) for p in position_m))


def colour_by_reprojection(next_frames, index, points, *, next_angles_rad, f_px: float, cx: float,
                           cy: float, position_m, gamma: float = 1.0, model=None):
    """Colour each 3D point from the frame after its own, by projecting it into that frame.

    Args:
        next_frames: (B, H, W, 3) uint8, entry k is the frame after the point's frame.
        index: (N,) point's frame within the batch.
        points: (N, 3) metres.
        next_angles_rad: (B,) head angle of each next frame, phi_k + atan(dx_k / f_px).
        f_px, cx, cy, position_m: camera and head (see :func:`project`).
        gamma: colour correction.
        model: a :class:`lvlgpu.rangefinder.camera_model.CameraModel` (a calibrated head: lens
            distortion, the camera off the axis); None projects with the ideal head's f_px, cx, cy.

    Returns:
        (N, 3) uint8 RGB (clamped to the image; points behind the camera sample its centre).
    """
    xp = _xp(next_frames, points)
    up, vp = project_points(points, angles_rad=next_angles_rad, index=index, f_px=f_px, cx=cx, cy=cy,
                            position_m=position_m, model=model)
    up = xp.where(xp.isnan(up), xp.full_like(up, cx), up)
    vp = xp.where(xp.isnan(vp), xp.full_like(vp, cy), vp)
    return apply_gamma(bilinear_sample(next_frames, index, up, vp), gamma=gamma)


UNCOLOURED_RGB = (128, 128, 128)  # the colour of a point that lands in neither neighbouring frame
SOURCE_NONE, SOURCE_NEXT, SOURCE_PREVIOUS = 0, 1, 2  # where a point's colour came from
SOURCE_CLEAR = 3  # a farther frame, the nearest where the point lies clear of the stripe
SOURCE_GLOW = 4   # the next (or previous) frame, though the stripe's glow still lies on the point
SOURCE_LASER = 5  # no texture pass (dark frames): the stripe's own colour at the point
SOURCE_NAMES = {SOURCE_NONE: "none", SOURCE_NEXT: "next", SOURCE_PREVIOUS: "previous",
                SOURCE_CLEAR: "nearest_clear", SOURCE_GLOW: "under_glow", SOURCE_LASER: "laser"}


def inside_image(x, y, *, width: int, height: int):
    """(N,) bool: (x, y) lies within the image's pixel centres (0..W-1, 0..H-1); False for NaN."""
    return (x >= 0.0) & (x <= float(width - 1)) & (y >= 0.0) & (y <= float(height - 1))


def colour_next_or_previous(images, *, next_index, next_xy, prev_index, prev_xy, gamma: float = 1.0):
    """Colour each point from the next frame where it lands inside it, else from the previous one.

    A point near the edge of its frame may leave the next frame altogether (a coarse scan's step
    is close to the field of view); clamping would paint it with the edge's colour. Such a point
    takes its colour from the previous frame, where it lands inside, and one in neither frame
    gets ``UNCOLOURED_RGB``.

    Args:
        images: (B, H, W, 3) uint8.
        next_index, prev_index: (N,) image of the point's next and previous frame.
        next_xy, prev_xy: ((N,), (N,)) pixel (x, y) of the point in those images (NaN: not seen).
        gamma: colour correction.

    Returns:
        (colors (N, 3) uint8, source (N,) uint8: SOURCE_NEXT, SOURCE_PREVIOUS or SOURCE_NONE).
    """
    xp = _xp(images, next_xy[0])
    b, h, w, _ = images.shape
    in_next = inside_image(*next_xy, width=w, height=h)
    in_prev = inside_image(*prev_xy, width=w, height=h) & ~in_next
    zero = xp.zeros_like(next_xy[0])
    x = xp.where(in_next, next_xy[0], xp.where(in_prev, prev_xy[0], zero))
    y = xp.where(in_next, next_xy[1], xp.where(in_prev, prev_xy[1], zero))
    index = xp.where(in_next, xp.astype(next_index, xp.int32), xp.astype(prev_index, xp.int32))
    sampled = apply_gamma(bilinear_sample(images, index, x, y), gamma=gamma)
    seen = in_next | in_prev
    grey = xp.asarray(np.asarray(UNCOLOURED_RGB, np.uint8), device=array_device(sampled))
    colors = xp.where(seen[:, None], sampled, grey[None, :])
    source = xp.astype(in_next, xp.uint8) * SOURCE_NEXT + xp.astype(in_prev, xp.uint8) * SOURCE_PREVIOUS
    return colors, source
