"""Frames of a calibrated (real) head: rendered through its camera model, with the truth.

The ideal renderer (:mod:`lvlgpu.sim.render`) resamples one panorama around the camera centre,
which is right only while the camera centre lies on the rotation axis. A real head's camera sits
off the axis (``head_center_m``), so here every frame is ray-cast on its own, from where the
camera centre is at that angle: pixel (u, v) -> undistorted ray (OpenCV's ``undistortPoints``,
float64, converged tightly: the renderer uses OpenCV, not the pipeline's own kernel, so the two
are checked against each other) -> world ray by the head pose ``R_z(phi) M`` -> first hit. The
hit point's colour is looked up in the ideal renderer's panorama around the axis point (colours
do not depend on the view point), and computed exactly where the axis point sees another
surface in that direction.

The laser: a lit point lies on the laser plane ``n . X = d`` (camera frame) and on a surface. In
each image row the stripe is where the signed distance ``n . X(u) - d`` of the surface seen at
column u changes sign within one surface; the crossing is refined to float64 precision by regula
falsi with single rays, and kept only where the laser emitter (the foot of the plane's normal
through the camera centre, ``d n``) sees the point. Everything else (stripe profile, amplitude,
noise, reflections) is the ideal renderer's.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from lvlgpu.config import CalibrationConfig, ScanSetConfig
from lvlgpu.rangefinder.device import head_rotation, rotation_z
from lvlgpu.sim.raycast import cast
from lvlgpu.sim.render import _panorama, compose, row_truth
from lvlgpu.sim.room import Room
from lvlgpu.sim.texture import region_mask, surface_rgb

REFINE_STEPS = 30       # regula falsi steps per stripe crossing (stops at 1e-10 px)
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)


def undistorted_rays(calibration: CalibrationConfig, u, v) -> np.ndarray:
    """Camera-frame rays (x, y, 1) of distorted pixels (u, v) (same shape), float64 (N, 3)."""
    k = np.asarray(calibration.camera_matrix, np.float64)
    pts = np.stack([np.ravel(u), np.ravel(v)], axis=1).astype(np.float64)[:, None, :]
    xy = cv2.undistortPoints(pts, k, np.asarray(calibration.distortion, np.float64),
                             criteria=_CRITERIA)[:, 0]
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


@functools.lru_cache(maxsize=2)
def _pixel_rays(calibration: CalibrationConfig, width: int, height: int) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return undistorted_rays(calibration, uu, vv)


def _pose(calibration: CalibrationConfig, position_m, phi_rad: float):
    """(R, C): camera-frame vectors to world (R_z(phi) M), and the camera centre in the world."""
    rot = rotation_z(phi_rad) @ head_rotation(calibration)
    centre = np.asarray(position_m, np.float64) - rot @ np.asarray(calibration.head_center_m)
    return rot, centre


def prepare_calibrated(room: Room, config: ScanSetConfig, calibration: CalibrationConfig) -> None:
    """Build what every frame shares (the pixels' rays, the axis panorama) once, before threads."""
    cam = config.camera
    _pixel_rays(calibration, cam.width_px, cam.height_px)
    tau_lo, tau_hi = _elevation_range(calibration, cam.width_px, cam.height_px)
    _panorama(room, tuple(config.scan.position_m), calibration.fx, tau_lo, tau_hi, config.laser.color)


def render_calibrated(room: Room, config: ScanSetConfig, calibration: CalibrationConfig,
                      phi_rad: float, *, rng=None, noise_dn: float = 2.0, laser: bool = True):
    """One frame of the calibrated head at angle phi, with its truth.

    Returns:
        image: (H, W, 3) uint8 RGB.
        rows: the per-row truth of :func:`lvlgpu.sim.render.laser_rows` (laser_u in distorted
            pixels, depth = the point's z in the camera frame, points in the world), plus
            "saturated".
        sid: (H, W) int16 surface seen at each pixel (-1 none).
        poster: (H, W) bool, the pixel sees the laser-coloured object.
    """
    cam = config.camera
    width, height = cam.width_px, cam.height_px
    rays = _pixel_rays(calibration, width, height)
    rot, centre = _pose(calibration, config.scan.position_m, phi_rad)
    dirs = (rays @ rot.T).astype(np.float32)
    t, hit = cast(room, centre.astype(np.float32), dirs)
    t64 = np.where(np.isfinite(t), t, 0.0).astype(np.float64)
    pts = centre[None, :] + t64[:, None] * dirs.astype(np.float64)
    ambient = _ambient(room, config, calibration, pts, hit)
    poster = np.zeros(len(hit), bool)
    for s in room.surfaces:
        if any(r.kind == "laser_object" for r in s.regions):
            sel = np.flatnonzero(hit == s.id)
            poster[sel[region_mask(s, pts[sel], "laser_object")]] = True
    sid = hit.reshape(height, width).astype(np.int16)
    rows = laser_rows_calibrated(room, config, calibration, phi_rad,
                                 t=np.where(np.isfinite(t), t, np.nan).reshape(height, width),
                                 sid=sid)
    image, saturated = compose(ambient, rows, laser_color=config.laser.color, rng=rng,
                               noise_dn=noise_dn, laser=laser)
    rows["saturated"] = saturated
    return image, rows, sid, poster.reshape(height, width)


def _ambient(room: Room, config: ScanSetConfig, calibration: CalibrationConfig, pts, hit):
    """The colour of each pixel's hit point, (H, W, 3) uint8 (``pts`` (H W, 3), ``hit`` (H W,)
    row by row): looked up in the ideal renderer's
    panorama around the axis point P (colours do not depend on the view point), exactly
    (``surface_rgb``) where P does not see the same surface in that direction (the thin bands
    at depth edges that the camera, off the axis, sees and P does not)."""
    tau_lo, tau_hi = _elevation_range(calibration, config.camera.width_px, config.camera.height_px)
    position = tuple(config.scan.position_m)
    pano = _panorama(room, position, calibration.fx, tau_lo, tau_hi, config.laser.color)
    wp = pano.rgb.shape[1] - 2
    q = (pts - np.asarray(position)).astype(np.float32)
    psi = np.mod(np.arctan2(q[:, 1], q[:, 0]), np.float32(2.0 * np.pi))
    tau = q[:, 2] / np.maximum(np.hypot(q[:, 0], q[:, 1]), np.float32(1e-9))
    shape = (config.camera.height_px, config.camera.width_px)
    map_x = np.minimum(psi / np.float32(pano.dpsi), np.float32(wp + 0.999)).reshape(shape)
    map_y = ((np.float32(pano.tau_top) - tau) / np.float32(pano.dtau)).reshape(shape)
    rgb = cv2.remap(pano.rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    sid = cv2.remap(pano.sid, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    fix = np.flatnonzero(sid.ravel() != hit)
    if len(fix):
        exact = surface_rgb(room, hit[fix], pts[fix], laser_color=config.laser.color)
        rgb.reshape(-1, 3)[fix] = np.rint(exact).astype(np.uint8)
    return rgb


@functools.lru_cache(maxsize=4)
def _elevation_range(calibration: CalibrationConfig, width: int, height: int) -> tuple[float, float]:
    """tan(elevation) over the pixels' rays in the head frame, with a margin for the camera's
    offset from the axis (rounded, so the panorama cache keys on stable values)."""
    head = _pixel_rays(calibration, width, height) @ head_rotation(calibration).T
    tau = head[:, 2] / np.hypot(head[:, 0], head[:, 1])
    return math.floor(tau.min() * 100 - 5) / 100, math.ceil(tau.max() * 100 + 5) / 100


def laser_rows_calibrated(room: Room, config: ScanSetConfig, calibration: CalibrationConfig,
                          phi_rad: float, *, t: np.ndarray, sid: np.ndarray) -> dict:
    """The laser's truth per image row of a calibrated head (see the module docstring).

    Args:
        t: (H, W) ray parameter of each pixel's hit (NaN none; the ray is (x, y, 1), so t is the
            hit's z in the camera frame).
        sid: (H, W) surface id of each pixel's hit.
    """
    height, width = sid.shape
    normal = np.asarray(calibration.laser_plane[:3], np.float64)
    d = calibration.laser_plane[3]
    rays = _pixel_rays(calibration, width, height).reshape(height, width, 3)
    s = t * (rays @ normal) - d                      # signed distance of the seen point to the plane
    returns = np.array([x.laser_return for x in room.surfaces] + [False])
    same = (sid[:, :-1] == sid[:, 1:]) & (sid[:, :-1] >= 0) & returns[sid[:, :-1]]
    cross = same & (s[:, :-1] <= 0) & (s[:, 1:] > 0)
    has = cross.any(axis=1)
    # the rightmost crossing: the nearest surface of the row (the farther ones are its shadow)
    j = np.where(has, width - 2 - np.argmax(cross[:, ::-1], axis=1), 0)
    rows_v = np.arange(height, dtype=np.float64)
    rot, centre = _pose(calibration, config.scan.position_m, phi_rad)

    def signed(u):
        ray = undistorted_rays(calibration, u, rows_v)
        tt, hit = cast(room, centre, ray @ rot.T)
        return tt * (ray @ normal) - d, tt, hit, ray

    lo = j.astype(np.float64)
    hi = lo + 1.0
    f_lo = s[np.arange(height), j]
    f_hi = s[np.arange(height), j + 1]
    f_lo = np.where(has, f_lo, -1.0)
    f_hi = np.where(has, f_hi, 1.0)
    side = np.zeros(height)
    u = lo
    for _ in range(REFINE_STEPS):  # Illinois regula falsi, bracket kept
        u = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
        f, *_ = signed(u)
        f = np.where(np.isfinite(f), f, 0.0)
        left = f <= 0
        lo, f_lo = np.where(left, u, lo), np.where(left, f, f_lo)
        hi, f_hi = np.where(left, hi, u), np.where(left, f_hi, f)
        f_hi = np.where(left & (side == 1), f_hi / 2, f_hi)
        f_lo = np.where(~left & (side == -1), f_lo / 2, f_lo)
        side = np.where(left, 1, -1)
        if np.all(~has | (np.abs(f) < 1e-12) | (hi - lo < 1e-10)):
            break
    _, tt, hit, ray = signed(u)
    cam_pts = tt[:, None] * ray
    world = centre[None, :] + cam_pts @ rot.T
    ok = has & np.isfinite(tt) & (hit == sid[np.arange(height), j])
    # the emitter must see the point (else it lies in the shadow of something nearer the laser)
    emitter = centre + rot @ (d * normal)
    seg = np.where(ok[:, None], world - emitter, np.array([1.0, 0.0, 0.0]))
    t_e, _ = cast(room, emitter, seg)
    visible = ok & (t_e >= 1.0 - 1e-7)
    laser_u = np.where(visible, u, np.nan)
    depth = np.where(visible, tt, np.nan)
    points = np.where(visible[:, None], world, np.nan)
    sid_row = np.where(visible, hit, -1).astype(np.int32)
    out = row_truth(room, config, sid=sid_row, points=points, visible=visible, depth=depth,
                    laser_u=laser_u, dirs=seg)
    out["occluded"] = ok & ~visible
    return out
