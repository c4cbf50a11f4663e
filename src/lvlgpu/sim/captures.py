"""Calibration captures of a simulated device: the board seen through its real camera.

The device is a :class:`~lvlgpu.config.CalibrationConfig` (the simulator's truth, e.g. the
``[calibration]`` table of configs/realistic-scanner.toml) and an image size. A view is rendered
by inverse mapping: every pixel is split into 3 x 3 sub-pixels, each sub-pixel undistorted to its
ray (``cv2.undistortPoints`` iterated to 1e-9 px, once per device), the ray cut with the board's
plane and the printed board sampled there; the sub-pixels are averaged (antialiasing), a slight
optical blur and sensor noise are added. With the laser on, the stripe is where the laser plane
cuts the board: that line is projected through the distorted camera and drawn per row as a
Gaussian across u (as sim/render.py draws a scan's stripe), scaled by the board's reflectance
under it; the laser-off twin is the same view without it (independent noise).

Poses: ``X_cam = R X_board + t``. Camera views tilt the board up to ~40 degrees and move it into
the image's corners; laser views put the board across the laser sheet at several depths, heights
and tilts; axis views keep the board fixed in the world while the head turns ``step_deg``, the
camera pose taken from lvlgpu.rangefinder.device (``P + R_z(phi) M (X - head_center_m)``).

``lvlgpu acquire --port sim:// --camera sim: --calibrate camera|laser|axis`` takes the captures
folder ``lvlgpu calibrate`` reads with these views (hardware/camera.py, SimBoardCamera).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.calibrate.board import BoardSpec
from lvlgpu.config import CalibrationConfig
from lvlgpu.errors import InputError

SUPERSAMPLE = 3
BLUR_SIGMA_PX = 0.5
BACKGROUND_DN = 95.0                      # the wall behind the board
REFLECTANCE = (0.1, 0.85)                 # printed black and white
LIGHT_DN = {"camera": 235.0, "laser": 150.0, "axis": 235.0}   # white paper's level
LASER_PEAK_DN = 120.0                     # stripe peak on white paper
LASER_SIGMA_PX = 1.2                      # at 648 px wide, as sim/render.py
LASER_RGB = {"green": (0.16, 1.0, 0.10), "red": (1.0, 0.14, 0.10)}
EDGE_MARGIN_PX = 4.0
CORNER_VIEWS = 4


@dataclass(frozen=True)
class Device:
    """What the captures need of a head: its calibration, image size and laser colour."""

    calibration: CalibrationConfig
    width_px: int
    height_px: int
    laser_color: str = "green"

    @property
    def camera_matrix(self) -> np.ndarray:
        return np.asarray(self.calibration.camera_matrix, np.float64)

    @property
    def distortion(self) -> np.ndarray:
        return np.asarray(self.calibration.distortion, np.float64)


def device_from_config(config) -> Device:
    """The device a ScanSetConfig describes: its [calibration] table, or the ideal head."""
    return Device(config.device, config.camera.width_px, config.camera.height_px, config.laser.color)


# -- rendering --------------------------------------------------------------------------------

@functools.lru_cache(maxsize=4)
def _subpixel_rays(calibration: CalibrationConfig, width: int, height: int) -> np.ndarray:
    """(H s, W s, 2) float64 normalised ray (x, y) of every sub-pixel centre (z = 1)."""
    s = SUPERSAMPLE
    u = (np.arange(width * s) + 0.5) / s - 0.5
    v = (np.arange(height * s) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    pts = np.stack([uu, vv], -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    k = np.asarray(calibration.camera_matrix, np.float64)
    d = np.asarray(calibration.distortion, np.float64)
    return cv2.undistortPoints(pts, k, d, criteria=crit).reshape(height * s, width * s, 2)


@functools.lru_cache(maxsize=4)
def _board_texture(board: BoardSpec):
    img, ppm, origin = board.texture()
    return img.astype(np.float32) / 255.0, ppm, origin


def _board_coords(device: Device, rot: np.ndarray, t: np.ndarray):
    """Board-frame (x, y) of every sub-pixel's ray hit, and where the ray hits in front."""
    rays = _subpixel_rays(device.calibration, device.width_px, device.height_px)
    normal = rot[:, 2]
    denom = rays[..., 0] * normal[0] + rays[..., 1] * normal[1] + normal[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (normal @ t) / denom
    hit = np.isfinite(s) & (s > 0)
    s = np.where(hit, s, 0.0)
    q = np.stack([rays[..., 0] * s - t[0], rays[..., 1] * s - t[1], s - t[2]], -1)
    xy = q @ rot[:, :2]               # R^T (X - t), first two rows
    return xy[..., 0], xy[..., 1], hit


def _reflectance(board: BoardSpec, bx, by, hit) -> np.ndarray:
    """Sub-pixel reflectance of the board (background: NaN), (H s, W s) float32."""
    tex, ppm, (x0, y0) = _board_texture(board)
    mx = np.where(hit, (bx - x0) * ppm - 0.5, -10.0).astype(np.float32)
    my = np.where(hit, (by - y0) * ppm - 0.5, -10.0).astype(np.float32)
    val = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    lo, hi = REFLECTANCE
    return np.where(val < 0, np.nan, lo + (hi - lo) * val).astype(np.float32)


def _downsample(a: np.ndarray) -> np.ndarray:
    return cv2.resize(a, None, fx=1.0 / SUPERSAMPLE, fy=1.0 / SUPERSAMPLE, interpolation=cv2.INTER_AREA)


def stripe_centres(device: Device, board: BoardSpec, rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(H,) float64 column of the laser stripe on the board in each row; NaN where none.

    The line where the laser plane cuts the board's plane is sampled across the board, projected
    through the distorted camera, and its column interpolated at every row it crosses.
    """
    plane = np.asarray(device.calibration.laser_plane, np.float64)
    n, d = plane[:3], plane[3]
    # in board coordinates the line is a x + b y = c: n . (R (x, y, 0) + t) = d
    a, b = n @ rot[:, 0], n @ rot[:, 1]
    c = d - n @ t
    x0, y0, x1, y1 = board.extent_m()
    x0, y0, x1, y1 = x0 - board.square_m, y0 - board.square_m, x1 + board.square_m, y1 + board.square_m
    if abs(a) < 1e-9:
        return np.full(device.height_px, np.nan)
    ys = np.linspace(y0, y1, 4000)
    xs = (c - b * ys) / a
    on = (xs >= x0) & (xs <= x1)
    if on.sum() < 2:
        return np.full(device.height_px, np.nan)
    pts = (np.column_stack([xs[on], ys[on], np.zeros(on.sum())]) @ rot.T) + t
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), device.camera_matrix, device.distortion)
    uv = uv.reshape(-1, 2)
    order = np.argsort(uv[:, 1])
    u, v = uv[order, 0], uv[order, 1]
    rows = np.arange(device.height_px, dtype=np.float64)
    inside = (rows >= v[0]) & (rows <= v[-1])
    centre = np.where(inside, np.interp(rows, v, u), np.nan)
    return np.where((centre >= 0) & (centre <= device.width_px - 1), centre, np.nan)


def render_view(device: Device, board: BoardSpec, rot: np.ndarray, t: np.ndarray, *,
                kind: str = "camera", laser: bool = False, rng: np.random.Generator | None = None,
                noise_dn: float = 1.5) -> np.ndarray:
    """One capture: the board at pose (rot, t) through the device's camera, (H, W, 3) uint8 RGB.

    Args:
        kind: "camera", "laser" or "axis": the light level (laser views are darker, so that the
            stripe does not clip on white paper).
        laser: draw the laser stripe.
        rng: sensor noise generator; None: no noise.
    """
    rot = np.asarray(rot, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    bx, by, hit = _board_coords(device, rot, t)
    refl = _downsample(_reflectance(board, bx, by, hit))
    on_board = np.isfinite(refl)
    light = LIGHT_DN[kind]
    grey = np.where(on_board, light * np.nan_to_num(refl), BACKGROUND_DN * light / LIGHT_DN["camera"])
    img = np.repeat(grey[..., None], 3, axis=2).astype(np.float32)
    if laser:
        sigma = LASER_SIGMA_PX * device.width_px / 648.0
        centre = stripe_centres(device, board, rot, t)
        cols = np.arange(device.width_px, dtype=np.float64)
        profile = np.exp(-0.5 * ((cols[None, :] - centre[:, None]) / sigma) ** 2)
        profile = np.nan_to_num(profile) * np.nan_to_num(refl) / REFLECTANCE[1]
        img += (LASER_PEAK_DN * profile).astype(np.float32)[..., None] * \
            np.asarray(LASER_RGB[device.laser_color], np.float32)
    img = cv2.GaussianBlur(img, (0, 0), BLUR_SIGMA_PX)
    if rng is not None and noise_dn > 0:
        img += rng.normal(0.0, noise_dn, img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


# -- poses ------------------------------------------------------------------------------------

def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """R_x(rx) R_y(ry) R_z(rz), radians; identity: the board facing the camera squarely."""
    rv = cv2.Rodrigues
    return rv(np.array([rx, 0.0, 0.0]))[0] @ rv(np.array([0.0, ry, 0.0]))[0] @ rv(np.array([0.0, 0.0, rz]))[0]


def board_outline(board: BoardSpec) -> np.ndarray:
    """(4, 3) board-frame corners of the whole sheet (printed squares plus the margin)."""
    x0, y0, x1, y1 = board.extent_m()
    m = board.square_m
    return np.array([[x0 - m, y0 - m, 0], [x1 + m, y0 - m, 0], [x1 + m, y1 + m, 0], [x0 - m, y1 + m, 0]])


def board_centre(board: BoardSpec) -> np.ndarray:
    x0, y0, x1, y1 = board.extent_m()
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])


def project(device: Device, rot, t, pts) -> np.ndarray:
    """(N, 2) pixels of board-frame points at pose (rot, t), through the distorted camera."""
    cam = np.asarray(pts, np.float64) @ np.asarray(rot).T + np.asarray(t).reshape(3)
    uv, _ = cv2.projectPoints(cam, np.zeros(3), np.zeros(3), device.camera_matrix, device.distortion)
    return uv.reshape(-1, 2)


def fits_in_image(device: Device, board: BoardSpec, rot, t) -> bool:
    """The whole sheet is in front of the camera and inside the image (a few pixels spare)."""
    outline = board_outline(board)
    edges = np.concatenate([a + (b - a) * np.linspace(0, 1, 12)[:, None]
                            for a, b in zip(outline, np.roll(outline, -1, axis=0))])
    cam = edges @ np.asarray(rot).T + np.asarray(t).reshape(3)
    if (cam[:, 2] < 0.1).any():
        return False
    uv = project(device, rot, t, edges)
    m = EDGE_MARGIN_PX
    return bool((uv[:, 0] >= m).all() and (uv[:, 0] <= device.width_px - 1 - m).all()
                and (uv[:, 1] >= m).all() and (uv[:, 1] <= device.height_px - 1 - m).all())


def _ray(device: Device, u: float, v: float) -> np.ndarray:
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    xy = cv2.undistortPoints(np.array([[[u, v]]], np.float64), device.camera_matrix, device.distortion,
                             criteria=crit).reshape(2)
    return np.array([xy[0], xy[1], 1.0])


def _pose_at(device: Device, board: BoardSpec, rot, u: float, v: float, z: float):
    """The translation that puts the board's centre on pixel (u, v) at depth z."""
    return _ray(device, u, v) * z - rot @ board_centre(board)


def camera_poses(device: Device, board: BoardSpec, n: int = 12, *, seed: int = 0):
    """n varied board poses for intrinsics: tilted 20-45 degrees, large or in the corners.

    View i tilts the board about an axis in the image plane that turns by 360/n degrees from view
    to view (so the tilts point every way), aims its centre at a pixel off the image centre on
    the side the board leans to, and takes the nearest depth at which the whole sheet fits: the
    board's near side then reaches the image edges and corners. Deterministic for a seed.
    """
    rng = np.random.default_rng(seed)
    w, h = device.width_px, device.height_px
    poses = []
    for i in range(n):
        for _ in range(200):
            theta = 2.0 * math.pi * (i + rng.uniform(-0.3, 0.3)) / n
            tilt = math.radians(rng.uniform(20.0, 45.0))
            rot = _rotation(tilt * math.sin(theta), tilt * math.cos(theta), rng.normal(0.0, 0.15))
            if i < CORNER_VIEWS:  # into an image corner: where distortion is strongest
                theta = math.pi / 4 + i * math.pi / 2 + rng.uniform(-0.2, 0.2)
                rot = _rotation(tilt * math.sin(theta), tilt * math.cos(theta), rng.normal(0.0, 0.15))
                off = 0.3
            else:
                off = rng.uniform(0.0, 0.18)
            u = (0.5 + off * np.sign(math.cos(theta)) * min(1.0, abs(math.cos(theta)) * 1.5)) * (w - 1)
            v = (0.5 - off * np.sign(math.sin(theta)) * min(1.0, abs(math.sin(theta)) * 1.5)) * (h - 1)
            t = next((_pose_at(device, board, rot, u, v, z) for z in np.arange(0.2, 3.0, 0.01)
                      if fits_in_image(device, board, rot, _pose_at(device, board, rot, u, v, z))), None)
            if t is not None:
                poses.append((rot, t))
                break
        else:
            raise InputError(f"cannot place board view {i} in a {w}x{h} image (board too large?)",
                             key="--board")
    return poses


def laser_poses(device: Device, board: BoardSpec, n: int = 6, *, seed: int = 1):
    """n board poses across the laser sheet: depths from near to far, tilted and raised.

    The sheet's column at depth z is about cx + fx d / z; the board's centre is put on the
    sheet, at a height that varies from view to view, tilted about both axes.
    """
    rng = np.random.default_rng(seed)
    cal = device.calibration
    n_vec, d = np.asarray(cal.laser_plane[:3]), cal.laser_plane[3]
    poses = []
    depths = np.linspace(0.0, 1.0, max(n, 2))
    tries = 0
    while len(poses) < n:
        tries += 1
        if tries > 5000:
            raise InputError(f"cannot place {n} laser views (the laser sheet leaves the image)",
                             key="--board")
        i = len(poses)
        # rolled, so that the stripe runs across the squares' edges rather than along one
        roll = rng.choice([-1.0, 1.0]) * rng.uniform(0.25, 0.5)
        rot = _rotation(rng.uniform(-0.5, 0.5), rng.uniform(-0.6, 0.2), roll)
        vfrac = [0.35, 0.65][i % 2] + rng.normal(0, 0.04)
        placed = False
        for z in np.arange(0.6 + 0.9 * depths[i], 3.0, 0.02):
            # the point of the sheet at depth z on the board centre's row: n . (x, y, z) = d
            y = (vfrac * (device.height_px - 1) - cal.cy) / cal.fy * z
            x = (d - n_vec[1] * y - n_vec[2] * z) / n_vec[0]
            shift = rng.uniform(-0.15, 0.15) * board.squares[0] * board.square_m
            t = np.array([x + shift, y, z]) - rot @ board_centre(board)
            stripe = stripe_centres(device, board, rot, t)
            if fits_in_image(device, board, rot, t) and np.isfinite(stripe).sum() > device.height_px / 5:
                poses.append((rot, t))
                placed = True
                break
        if not placed:
            continue
    return poses


def axis_poses(device: Device, board: BoardSpec, n: int = 7, *, step_deg: float = 3.0,
               distance_m: float | None = None):
    """Board poses in the camera frame while the head turns: the board fixed in the world.

    Image i is taken at phi_i = i step_deg. The board faces the camera squarely at the middle
    angle, centred, at ``distance_m`` (default: the nearest depth at which every view holds the
    whole sheet). See :func:`turned_pose`.
    """
    mid = math.radians(step_deg * (n - 1) / 2.0)
    depths = [distance_m] if distance_m is not None else np.arange(0.3, 4.0, 0.02)
    for z in depths:
        t0 = _pose_at(device, board, np.eye(3), (device.width_px - 1) / 2, (device.height_px - 1) / 2, z)
        poses = [turned_pose(device, (np.eye(3), t0), mid, math.radians(step_deg * i)) for i in range(n)]
        if all(fits_in_image(device, board, r, t) for r, t in poses):
            return poses
    raise InputError(f"the board does not stay in view over {n} turns of {step_deg:g} deg "
                     "(fewer views or a smaller step)", key="--step-deg")


def turned_pose(device: Device, pose, phi0_rad: float, phi_rad: float):
    """The pose of a board fixed in the world, seen at pose (R, t) with the head at phi0, once the
    head is at phi (lvlgpu.rangefinder.device's model: X_cam = M^T R_z(-phi) (X_w - P) + c)."""
    from lvlgpu.rangefinder.device import head_rotation, rotation_z

    m = head_rotation(device.calibration)
    c = np.asarray(device.calibration.head_center_m, np.float64)
    g = m.T @ rotation_z(phi0_rad - phi_rad) @ m
    rot, t = pose
    return g @ rot, g @ (np.asarray(t) - c) + c
