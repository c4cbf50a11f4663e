"""Frames of the rotary rangefinder: the ambient image plus the laser stripe, and its truth.

The head turns about the vertical axis through the camera centre P, so every frame is a
perspective view from the same point: the ambient (no laser) scene is ray-cast once into a
cylindrical panorama around P (columns uniform in azimuth, rows uniform in tan(elevation), a
little finer than a frame pixel) and each frame resamples it with cv2.remap at the exact
perspective position of every pixel. The laser is exact per row (float64): the sheet ray
``P + h r + t (d + (cy - v)/f z)`` is cast, checked for occlusion from the camera, and drawn
as a Gaussian across u centred at ``u = cx + h f / D``, added in the laser colour and clipped at
255 (a saturated plateau on bright surfaces). Sensor noise is Gaussian, ``noise_dn`` DN.

Conventions: CONVENTIONS.md, "The rotary rangefinder". Angles are radians here.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.config import ScanSetConfig
from lvlgpu.errors import InputError
from lvlgpu.sim.raycast import cast
from lvlgpu.sim.room import Room
from lvlgpu.sim.texture import region_mask, surface_rgb

# the laser's RGB weights (mostly its own channel) and that channel's index
LASER_RGB = {"green": (0.16, 1.0, 0.10), "red": (1.0, 0.14, 0.10)}
LASER_CHANNEL = {"green": 1, "red": 0}

LASER_PEAK_DN = 190.0      # stripe peak at 2 m, reflectivity 1, normal incidence
REFLECTION_GAIN = 0.35     # the glossy patch's second line, relative to the main one
REFLECTION_OFFSET = 0.09   # its column offset, as a fraction of the image width
PANORAMA_OVERSAMPLE = 1.25


def frame_axes(phi_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d, r, z): view direction, image right and up at head angle phi (float64 unit vectors)."""
    c, s = math.cos(phi_rad), math.sin(phi_rad)
    return (np.array([-c, -s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0]))


def stripe_sigma_px(width_px: int) -> float:
    """Gaussian sigma of the laser stripe across u: 1.2 px at 648 px wide, scaled with width.

    Never under 0.7 px, so that small test frames still sample the stripe's peak.
    """
    return max(0.7, 1.2 * width_px / 648.0)


@dataclass(frozen=True)
class _Panorama:
    rgb: np.ndarray        # (Hp, Wp + 2, 3) uint8, the last 2 columns repeat the first (wrap)
    sid: np.ndarray        # (Hp, Wp + 2) int16 surface id, -1 none
    poster: np.ndarray     # (Hp, Wp + 2) uint8 1 on the laser-coloured object
    dpsi: float            # azimuth step, rad per column; column c is azimuth c * dpsi
    tau_top: float         # tan(elevation) of row 0
    dtau: float            # tan(elevation) step per row (decreasing downwards)


def _camera(config: ScanSetConfig):
    cam = config.camera
    return cam.width_px, cam.height_px, cam.f_px, cam.cx, cam.cy


@functools.lru_cache(maxsize=2)  # a paper-size panorama is ~200 MB
def _panorama(room: Room, position: tuple[float, float, float], f_px: float, tau_lo: float,
              tau_hi: float, laser_color: str) -> _Panorama:
    oversample = min(PANORAMA_OVERSAMPLE, 32000.0 / (2.0 * math.pi * f_px))  # cv2.remap size limit
    wp = int(math.ceil(2.0 * math.pi * f_px * oversample))
    dpsi = 2.0 * math.pi / wp
    dtau = 1.0 / (f_px * oversample)
    tau_top = tau_hi + 2.0 * dtau
    hp = int(math.ceil((tau_hi - tau_lo) / dtau)) + 5
    psi = np.arange(wp, dtype=np.float64) * dpsi
    cos_psi = np.cos(psi).astype(np.float32)
    sin_psi = np.sin(psi).astype(np.float32)
    origin = np.asarray(position, np.float64)
    rgb = np.empty((hp, wp + 2, 3), np.uint8)
    sid = np.empty((hp, wp + 2), np.int16)
    poster = np.zeros((hp, wp + 2), np.uint8)
    poster_ids = [s.id for s in room.surfaces if any(r.kind == "laser_object" for r in s.regions)]
    rows_per_chunk = max(1, (1 << 19) // wp)
    for r0 in range(0, hp, rows_per_chunk):
        r1 = min(hp, r0 + rows_per_chunk)
        tau = (tau_top - np.arange(r0, r1, dtype=np.float64) * dtau).astype(np.float32)
        n = (r1 - r0) * wp
        dirs = np.empty((n, 3), np.float32)
        dirs[:, 0] = np.tile(cos_psi, r1 - r0)
        dirs[:, 1] = np.tile(sin_psi, r1 - r0)
        dirs[:, 2] = np.repeat(tau, wp)
        t, hit = cast(room, origin.astype(np.float32), dirs)
        pts = origin[None, :] + np.where(np.isfinite(t), t, 0.0)[:, None].astype(np.float64) * dirs
        col = surface_rgb(room, hit, pts, laser_color=laser_color)
        rgb[r0:r1, :wp] = np.rint(col).astype(np.uint8).reshape(r1 - r0, wp, 3)
        sid[r0:r1, :wp] = hit.reshape(r1 - r0, wp)
        on_poster = np.zeros(n, np.uint8)
        for pid in poster_ids:
            sel = np.flatnonzero(hit == pid)
            if len(sel):
                on_poster[sel[region_mask(room.surfaces[pid], pts[sel], "laser_object")]] = 1
        poster[r0:r1, :wp] = on_poster.reshape(r1 - r0, wp)
    for a in (rgb, sid, poster):
        a[:, wp:] = a[:, :2]
    return _Panorama(rgb, sid, poster, dpsi, tau_top, dtau)


@functools.lru_cache(maxsize=4)
def _pixel_angles(width: int, height: int, f_px: float, cx: float, cy: float):
    """atan(a) per column (W,) and tan(elevation) per pixel (H, W), float64."""
    a = (np.arange(width, dtype=np.float64) - cx) / f_px
    b = (cy - np.arange(height, dtype=np.float64)) / f_px
    tau = b[:, None] / np.sqrt(1.0 + a * a)[None, :]
    return np.arctan(a), tau


def _maps(room: Room, config: ScanSetConfig, phi_rad: float):
    width, height, f, cx, cy = _camera(config)
    atan_a, tau = _pixel_angles(width, height, f, cx, cy)
    pano = _panorama(room, tuple(config.scan.position_m), f, float(tau.min()), float(tau.max()),
                     config.laser.color)
    wp = pano.rgb.shape[1] - 2
    # a pixel's ray d + a r + b z has azimuth phi + pi - atan(a) and tan(elevation) tau
    psi = np.mod(phi_rad + math.pi - atan_a, 2.0 * math.pi)
    map_x = np.broadcast_to((psi / pano.dpsi).astype(np.float32)[None, :], (height, width))
    map_x = np.ascontiguousarray(np.minimum(map_x, np.float32(wp + 0.999)))
    map_y = ((pano.tau_top - tau) / pano.dtau).astype(np.float32)
    return pano, map_x, map_y


def ambient_frame(room: Room, config: ScanSetConfig, phi_rad: float) -> np.ndarray:
    """The frame without laser and without noise: (H, W, 3) uint8 RGB."""
    pano, map_x, map_y = _maps(room, config, phi_rad)
    return cv2.remap(pano.rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def laser_rows(room: Room, config: ScanSetConfig, phi_rad: float) -> dict[str, np.ndarray]:
    """The laser's truth for one frame, per image row (float64, exact geometry).

    Args:
        room: the scene.
        config: camera, laser and head position.
        phi_rad: the head's actual angle, radians.

    Returns:
        dict of (H,) arrays: ``laser_u`` (NaN: no laser in the row), ``depth`` D, ``points``
        (H, 3), ``surface_id`` (-1 none), ``visible``, ``occluded`` (the sheet hits a surface in
        the image but the camera's view of that point is blocked), ``amplitude`` (stripe peak, DN),
        ``reflection_u`` (NaN none), ``laser_object``, ``glossy``, ``colors`` (H, 3) float32
        (the ambient colour at the point, 0..255).
    """
    width, height, f, cx, cy = _camera(config)
    h = config.laser.baseline_m
    pos = np.asarray(config.scan.position_m, np.float64)
    d, r, z = frame_axes(phi_rad)
    b = (cy - np.arange(height, dtype=np.float64)) / f
    origin = pos + h * r
    dirs = d[None, :] + b[:, None] * z[None, :]
    t, sid = cast(room, origin, dirs)
    returns = np.array([s.laser_return for s in room.surfaces] + [False])
    hit = np.isfinite(t) & returns[sid]
    depth = np.where(hit, t, np.nan)
    points = origin[None, :] + depth[:, None] * dirs          # = P + D d + D b z + h r
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cx + h * f / depth
    in_image = hit & (u <= width - 0.5)
    # the camera must see the point: nothing on the segment P -> p before it
    t_cam, _ = cast(room, pos, np.where(in_image[:, None], points - pos, d[None, :]))
    visible = in_image & (t_cam >= 1.0 - 1e-7)
    occluded = in_image & ~visible
    sid = np.where(visible, sid, -1).astype(np.int32)
    laser_u = np.where(visible, u, np.nan)
    depth = np.where(visible, depth, np.nan)
    points = np.where(visible[:, None], points, np.nan)
    rows = row_truth(room, config, sid=sid, points=points, visible=visible, depth=depth,
                     laser_u=laser_u, dirs=dirs)
    rows["occluded"] = occluded
    return rows


def row_truth(room: Room, config: ScanSetConfig, *, sid, points, visible, depth, laser_u, dirs):
    """The rest of :func:`laser_rows`' truth from the lit point of each row: colour, stripe
    amplitude (reflectivity, incidence of the laser ray ``dirs``, distance), regions, reflection.
    ``occluded`` is left to the caller."""
    height = len(sid)
    width = config.camera.width_px
    safe_pts = np.where(visible[:, None], points, 0.0)
    colors = surface_rgb(room, sid, safe_pts, laser_color=config.laser.color)
    refl = np.array([s.reflectivity for s in room.surfaces] + [0.0])[sid]
    axis = np.array([s.axis for s in room.surfaces] + [0])[sid]
    cos_inc = np.abs(dirs[np.arange(height), axis]) / np.linalg.norm(dirs, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        distance_gain = np.clip(2.0 / depth, 0.35, 1.6)
    amplitude = np.where(visible, LASER_PEAK_DN * refl * (0.45 + 0.55 * cos_inc) * distance_gain, 0.0)

    laser_object = np.zeros(height, bool)
    glossy = np.zeros(height, bool)
    for s in room.surfaces:
        if not s.regions:
            continue
        on = np.flatnonzero(sid == s.id)
        if len(on):
            laser_object[on] = region_mask(s, points[on], "laser_object")
            glossy[on] = region_mask(s, points[on], "glossy")
    sigma = stripe_sigma_px(width)
    offset = REFLECTION_OFFSET * width
    right = laser_u + offset
    reflection_u = np.where(right <= width - 1 - 3 * sigma, right, laser_u - offset)
    reflection_u = np.where(glossy, reflection_u, np.nan)
    return {"laser_u": laser_u, "depth": depth, "points": points, "surface_id": sid,
            "visible": visible, "amplitude": amplitude, "reflection_u": reflection_u,
            "laser_object": laser_object, "glossy": glossy, "colors": colors}


def compose(ambient: np.ndarray, rows: dict, *, laser_color: str, rng=None, noise_dn: float = 2.0,
            laser: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Add the laser stripes and sensor noise to an ambient frame.

    Args:
        ambient: (H, W, 3) uint8 RGB.
        rows: :func:`laser_rows` output for this frame.
        laser_color: "green" or "red".
        rng: numpy Generator for the sensor noise; None: no noise.
        noise_dn: noise standard deviation, DN.
        laser: draw the laser (False: the ambient frame plus noise).

    Returns:
        image: (H, W, 3) uint8 RGB.
        saturated: (H,) bool, the stripe's peak pixel reached 255 in the laser channel.
    """
    height, width = ambient.shape[:2]
    img = ambient.astype(np.float32)
    saturated = np.zeros(height, bool)
    if laser:
        sigma = stripe_sigma_px(width)
        half = int(math.ceil(4.0 * sigma))
        offsets = np.arange(-half, half + 1)
        colour = np.asarray(LASER_RGB[laser_color], np.float32)
        for key, gain in (("laser_u", 1.0), ("reflection_u", REFLECTION_GAIN)):
            centre = rows[key]
            on = np.flatnonzero(np.isfinite(centre))
            if len(on):
                # the Gaussian within +-4 sigma of each centre (columns unique within a row, so
                # the fancy-indexed += adds each value once)
                cols = np.rint(centre[on]).astype(np.int64)[:, None] + offsets[None, :]
                dx = (cols - centre[on, None]).astype(np.float32)
                val = (gain * rows["amplitude"][on]).astype(np.float32)[:, None] * \
                    np.exp(dx * dx * np.float32(-0.5 / sigma ** 2))
                keep = (cols >= 0) & (cols < width)
                rr = np.broadcast_to(on[:, None], cols.shape)[keep]
                img[rr, cols[keep]] += val[keep][:, None] * colour[None, :]
        on = np.flatnonzero(np.isfinite(rows["laser_u"]))
        uc = np.clip(np.rint(rows["laser_u"][on]).astype(np.int64), 0, width - 1)
        saturated[on] = img[on, uc, LASER_CHANNEL[laser_color]] >= 255.0
    if rng is not None and noise_dn > 0:
        img += gaussian_noise(rng, img.shape) * np.float32(noise_dn)
    img += np.float32(0.5)  # round half up by truncation after clipping
    np.clip(img, 0.0, 255.0, out=img)
    return img.astype(np.uint8), saturated


@functools.lru_cache(maxsize=1)
def _normal_table() -> np.ndarray:
    from statistics import NormalDist

    inv = NormalDist().inv_cdf
    q = (np.arange(65536) + 0.5) / 65536.0
    return np.array([inv(x) for x in q], np.float32)


def gaussian_noise(rng: np.random.Generator, shape) -> np.ndarray:
    """Standard normal float32 noise, fast: 16 random bits per value through the inverse CDF.

    The distribution is the normal one quantised to 65536 equiprobable levels (tails end at
    4.3 sigma); about 4x faster than ``rng.standard_normal`` for frame-sized arrays.
    """
    n = int(np.prod(shape))
    idx = np.frombuffer(rng.bytes(2 * n), np.uint16)
    return _normal_table()[idx].reshape(shape)


def render_frame(room: Room, config: ScanSetConfig, phi_rad: float, *, rng=None, laser: bool = True,
                 noise_dn: float = 2.0) -> np.ndarray:
    """The camera's frame at head angle phi: (H, W, 3) uint8 RGB.

    Args:
        room: the scene (e.g. :func:`lvlgpu.sim.default_room`).
        config: camera, laser and head position (``scan.position_m``).
        phi_rad: head angle, radians.
        rng: numpy Generator for the sensor noise; None renders without noise.
        laser: draw the laser line.
        noise_dn: sensor noise standard deviation, DN.
    """
    if not math.isfinite(phi_rad):
        raise InputError(f"must be finite, got {phi_rad!r}", key="phi_rad")
    room.check_inside(config.scan.position_m)
    rows = laser_rows(room, config, phi_rad) if laser else None
    image, _ = compose(ambient_frame(room, config, phi_rad), rows, laser_color=config.laser.color,
                       rng=rng, noise_dn=noise_dn, laser=laser)
    return image


def frame_labels(room: Room, config: ScanSetConfig, phi_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel surface id (H, W) int16 and laser-coloured-object mask (H, W) bool (nearest)."""
    pano, map_x, map_y = _maps(room, config, phi_rad)
    sid = cv2.remap(pano.sid, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    poster = cv2.remap(pano.poster, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    return sid, poster.astype(bool)
