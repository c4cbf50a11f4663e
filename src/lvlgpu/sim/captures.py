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

import dataclasses
import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.calibrate.board import BoardSpec
from lvlgpu.config import CalibrationConfig
from lvlgpu.errors import InputError

SUPERSAMPLE = 3
TABLE_SUPERSAMPLE = 2                     # the turntable's views: many, and markers need less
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
def _subpixel_rays(calibration: CalibrationConfig, width: int, height: int,
                   s: int = SUPERSAMPLE) -> np.ndarray:
    """(H s, W s, 2) float64 normalised ray (x, y) of every sub-pixel centre (z = 1)."""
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


def _board_coords(device: Device, rot: np.ndarray, t: np.ndarray, s: int = SUPERSAMPLE):
    """Board-frame (x, y) of every sub-pixel's ray hit, and where the ray hits in front."""
    rays = _subpixel_rays(device.calibration, device.width_px, device.height_px, s)
    rx, ry = rays[..., 0], rays[..., 1]
    normal = rot[:, 2]
    denom = rx * normal[0] + ry * normal[1] + normal[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (normal @ t) / denom
    hit = np.isfinite(s) & (s > 0)
    s = np.where(hit, s, 0.0)
    # R^T (s ray - t), first two rows, without a (H s, W s, 3) temporary: s (R^T ray) - R^T t
    rt = rot[:, :2].T @ t
    bx = s * (rx * rot[0, 0] + ry * rot[1, 0] + rot[2, 0]) - rt[0]
    by = s * (rx * rot[0, 1] + ry * rot[1, 1] + rot[2, 1]) - rt[1]
    return bx, by, hit


def _reflectance(board: BoardSpec, bx, by, hit) -> np.ndarray:
    """Sub-pixel reflectance of the board (background: NaN), (H s, W s) float32."""
    return _sample_texture(_board_texture(board), bx, by, hit)


def _sample_texture(texture, bx, by, hit) -> np.ndarray:
    """Sub-pixel reflectance of a texture (image in [0, 1], negative: not there; pixels per metre;
    plane (x, y) of its top-left corner) at plane coordinates (bx, by); NaN off it."""
    tex, ppm, (x0, y0) = texture
    mx = np.where(hit, (bx - x0) * ppm - 0.5, -10.0).astype(np.float32)
    my = np.where(hit, (by - y0) * ppm - 0.5, -10.0).astype(np.float32)
    val = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    lo, hi = REFLECTANCE
    return np.where(val < 0, np.nan, lo + (hi - lo) * val).astype(np.float32)


def _downsample(a: np.ndarray, s: int = SUPERSAMPLE) -> np.ndarray:
    return cv2.resize(a, None, fx=1.0 / s, fy=1.0 / s, interpolation=cv2.INTER_AREA)


def stripe_centres(device: Device, board: BoardSpec, rot: np.ndarray, t: np.ndarray, *,
                   margin_m: float | None = None) -> np.ndarray:
    """(H,) float64 column of the laser stripe on the board in each row; NaN where none.

    The line where the laser plane cuts the board's plane is sampled across the board (the
    printed squares and a white margin of ``margin_m``, default one square), projected through
    the distorted camera, and its column interpolated at every row it crosses.
    """
    plane = np.asarray(device.calibration.laser_plane, np.float64)
    n, d = plane[:3], plane[3]
    # in board coordinates the line is a x + b y = c: n . (R (x, y, 0) + t) = d
    a, b = n @ rot[:, 0], n @ rot[:, 1]
    c = d - n @ t
    x0, y0, x1, y1 = board.extent_m()
    m = board.square_m if margin_m is None else float(margin_m)
    x0, y0, x1, y1 = x0 - m, y0 - m, x1 + m, y1 + m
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
    return _sheet_in_image(device, board_outline(board), rot, t)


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


# -- do-it-yourself captures: hand-held boards, saturated stripes, a turntable with loose markers -----

@dataclass(frozen=True)
class LaserStyle:
    """How a real stripe looks (issue 22's measurements): bright enough to clip, with a white core
    where the other channels clip too, a glow (bloom) around it, and almost nothing on black print.

    Attributes:
        peak_dn: the stripe's peak on white paper before clipping.
        sigma_px: its Gaussian width across u at 648 px wide.
        spill: the other channels' response to the laser, of the laser channel's (the white core).
        bloom: the glow's peak, of ``peak_dn``; ``bloom_sigma_px`` its width.
        print_power: the stripe scales with (reflectance / white) ** this (2: black squares
            swallow it).
        light_dn: white paper's level under room light.
        wall_m: camera-frame depth of the wall behind, where the stripe shows too; None: none.
    """

    peak_dn: float = 520.0
    sigma_px: float = 0.8
    spill: float = 0.45
    bloom: float = 0.08
    bloom_sigma_px: float = 3.0
    print_power: float = 2.0
    light_dn: float = 175.0
    wall_m: float | None = 0.7


@dataclass(frozen=True)
class Turntable:
    """A turntable in front of the camera (the simulator's truth), camera frame, metres.

    Attributes:
        axis: (3,) unit, the table's axis pointing up (right-handed turn).
        center_m: (3,) where the axis meets the table top.
        radius_m: the table's radius.
        step_deg: the angle the table really turns per commanded step.
        markers: loose markers on it: ((id, x, y, yaw_rad), ...) in the table frame at phi = 0
            (CONVENTIONS.md "Turntables": x towards the camera, z up).
        marker_side_m: their printed side; each is on a white square 1.4 times that.
        dictionary: their ArUco dictionary.
    """

    axis: tuple[float, float, float]
    center_m: tuple[float, float, float]
    radius_m: float
    step_deg: float
    markers: tuple[tuple[int, float, float, float], ...]
    marker_side_m: float = 0.025
    dictionary: str = "DICT_4X4_50"

    def frame(self) -> np.ndarray:
        """(3, 3) columns: the table frame's x, y, z in the camera frame at phi = 0."""
        z = np.asarray(self.axis, np.float64)
        optical = np.array([0.0, 0.0, 1.0])
        x = -(optical - (optical @ z) * z)
        x /= np.linalg.norm(x)
        return np.column_stack([x, np.cross(z, x), z])

    def pose(self, phi_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """The table top's pose (X_cam = R p_table + t) once it has turned phi."""
        from lvlgpu.calibrate.turntable import rotations

        g = rotations(np.asarray(self.axis, np.float64), np.array([phi_rad]))[0]
        return g @ self.frame(), np.asarray(self.center_m, np.float64)


DEFAULT_MARKERS = ((3, 0.075, 0.02, 0.4), (7, -0.03, 0.078, 1.9), (11, -0.07, -0.04, -0.7),
                   (19, 0.02, -0.082, 2.8))


@dataclass(frozen=True)
class TableLook:
    """How the axis views of a table look: the camera's blur and noise, the print's own blur and
    grain, and the webcam's JPEG. The default is the clean look of issue 22's captures;
    :data:`REAL_LOOK` the one real hobby captures have (issue 30).

    Attributes:
        blur_px: the optics' Gaussian blur, pixels.
        noise_dn: sensor noise (Gaussian sigma), DN.
        light_dn: white paper's level.
        print_blur_m: the printed markers' own blur (ink spread, a soft printer), Gaussian sigma
            on the paper, metres.
        grain: the paper's and the print's texture: multiplicative noise of this sigma, in
            0.2 mm cells.
        jpeg_quality: the frames pass through a JPEG of this quality (a webcam's MJPEG); None:
            not.
    """

    blur_px: float = BLUR_SIGMA_PX
    noise_dn: float = 1.5
    light_dn: float = 200.0
    print_blur_m: float = 0.0
    grain: float = 0.0
    jpeg_quality: int | None = None


REAL_LOOK = TableLook(blur_px=0.9, noise_dn=3.0, light_dn=170.0, print_blur_m=0.00015, grain=0.05,
                      jpeg_quality=85)


def real_diy_device(width_px: int = 640, height_px: int = 480) -> tuple[Device, Turntable]:
    """The hobby table as real captures show it (issue 30): the webcam 0.45 m from the axis,
    looking down only 20 degrees, 20 mm markers (25 x 10 px, the oblique sides 8-12 px), whose
    IPPE poses flip; seen with :data:`REAL_LOOK` and a table whose steps are not all alike
    (``diy_captures(angle_jitter_deg=)``)."""
    device, table = diy_device(width_px, height_px, elevation_deg=20.0, distance_m=0.45)
    return device, dataclasses.replace(table, marker_side_m=0.02)


def turntable_of(calibration: CalibrationConfig, *, step_deg: float = 360.0 / 320.0) -> Turntable:
    """The table a turntable's [calibration] places (its axis and table-top point), with the
    default four loose markers (DICT_4X4_50, 25 mm)."""
    return Turntable(axis=tuple(calibration.head_axis), center_m=tuple(calibration.head_center_m),
                     radius_m=0.11, step_deg=step_deg, markers=DEFAULT_MARKERS)


def diy_device(width_px: int = 640, height_px: int = 480, *, elevation_deg: float = 25.0,
               distance_m: float = 0.33, laser_angle_deg: float = 30.0,
               step_deg: float = 360.0 / 320.0) -> tuple[Device, Turntable]:
    """A home-made turntable scanner like issue 22's (a 640x480 webcam, a fixed green line laser,
    a 320-step table carrying four loose markers), and its truth.

    The camera looks down ``elevation_deg`` at the table's axis ``distance_m`` away; the laser
    sheet holds the axis (toed in 0.4 deg) and meets the camera's view of it at
    ``laser_angle_deg``.
    """
    scale = width_px / 640.0
    e = math.radians(elevation_deg)
    up = np.array([0.0, -math.cos(e), -math.sin(e)])
    centre = np.array([0.0, 0.035, distance_m])
    n0 = np.cross(up, centre)
    n0 /= np.linalg.norm(n0)
    from lvlgpu.calibrate.turntable import rotations

    n = rotations(up, np.array([math.radians(laser_angle_deg)]))[0] @ n0
    n = rotations(np.cross(n, up) / np.linalg.norm(np.cross(n, up)), np.array([math.radians(0.4)]))[0] @ n
    d = float(n @ centre) + 0.0015
    if d < 0:
        n, d = -n, -d
    cal = CalibrationConfig(
        camera_matrix=((561.3 * scale, 0.0, 322.4 * scale), (0.0, 560.2 * scale, 236.1 * scale),
                       (0.0, 0.0, 1.0)),
        distortion=(-0.09, 0.11, 0.0007, -0.0005, 0.0),
        laser_plane=(*map(float, n), d))
    table = Turntable(axis=tuple(map(float, up)), center_m=tuple(map(float, centre)), radius_m=0.11,
                      step_deg=step_deg, markers=DEFAULT_MARKERS)
    return Device(cal, width_px, height_px, "green"), table


def _sheet_texture(board: BoardSpec, margin_m: float, px_per_square: int = 48):
    """The printed board on a sheet with a white margin of margin_m: as BoardSpec.texture."""
    img, ppm, (ox, oy) = board.texture(px_per_square)
    p = int(px_per_square)
    extra = int(round(margin_m * ppm)) - p
    if extra > 0:
        img = cv2.copyMakeBorder(img, extra, extra, extra, extra, cv2.BORDER_CONSTANT, value=255)
    elif extra < 0:
        img = img[-extra:extra, -extra:extra]
    return img.astype(np.float32) / 255.0, ppm, (ox - extra / ppm, oy - extra / ppm)


@functools.lru_cache(maxsize=2)
def _table_texture(table: Turntable, ppm: float = 4000.0, print_blur_m: float = 0.0, grain: float = 0.0):
    """The table top: a dark disc with the markers on white squares; -1 off the disc. The print
    blurred by ``print_blur_m`` (sigma, metres) and grained by ``grain`` (TableLook)."""
    r = table.radius_m
    size = int(math.ceil(2 * r * ppm))
    c = (np.arange(size) + 0.5) / ppm - r
    xx, yy = np.meshgrid(c, c)
    tex = np.where(xx ** 2 + yy ** 2 <= r * r, 0.12 / REFLECTANCE[1], -1.0).astype(np.float32)
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, table.dictionary))
    side = table.marker_side_m
    cells = dictionary.markerSize + 2
    px = cells * 40
    for mid, mx, my, yaw in table.markers:
        # seen from above (+z) the texture's rows run along +y, up the view: flip the print
        img = np.flipud(cv2.aruco.generateImageMarker(dictionary, int(mid), px, borderBits=1))
        img = img.astype(np.float32) / 255.0
        paper = 1.4
        # a table point (x, y) -> marker-image pixel: rotate by -yaw about the marker's centre
        cy_, sy_ = math.cos(yaw), math.sin(yaw)
        lx = (xx - mx) * cy_ + (yy - my) * sy_
        ly = -(xx - mx) * sy_ + (yy - my) * cy_
        on_paper = (np.abs(lx) <= side * paper / 2) & (np.abs(ly) <= side * paper / 2)
        mapx = ((lx / side + 0.5) * px - 0.5).astype(np.float32)
        mapy = ((ly / side + 0.5) * px - 0.5).astype(np.float32)
        val = cv2.remap(img, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=1.0)
        tex = np.where(on_paper, val, tex)
    if print_blur_m > 0:
        disc = tex >= 0
        tex = np.where(disc, cv2.GaussianBlur(np.where(disc, tex, 0.12 / REFLECTANCE[1]), (0, 0),
                                              print_blur_m * ppm), -1.0)
    if grain > 0:  # 0.2 mm cells of paper and toner texture, fixed for the table
        cells = max(1, int(round(0.0002 * ppm)))
        rng = np.random.default_rng(12345)
        g = rng.normal(1.0, grain, (size // cells + 1, size // cells + 1)).astype(np.float32)
        g = cv2.resize(g, (size, size), interpolation=cv2.INTER_LINEAR)[:size, :size]
        tex = np.where(tex >= 0, np.clip(tex * g, 0.0, 1.2), -1.0)
    # texture values are reflectance / white (as a print's 0..1); the disc's 0.12 is dark grey
    return tex.astype(np.float32), ppm, (-r, -r)


def render_table_view(device: Device, table: Turntable, phi_rad: float, *,
                      rng: np.random.Generator | None = None, light_dn: float = 200.0,
                      noise_dn: float = 1.5, look: TableLook | None = None) -> np.ndarray:
    """The empty table with its markers once it has turned phi, laser off, (H, W, 3) uint8 RGB.
    ``look`` (TableLook) overrides light_dn and noise_dn."""
    rot, t = table.pose(phi_rad)
    return render_plate(device, table, rot, t, rng=rng, light_dn=light_dn, noise_dn=noise_dn, look=look)


def render_plate(device: Device, table: Turntable, rot, t, *, rng: np.random.Generator | None = None,
                 light_dn: float = 200.0, noise_dn: float = 1.5,
                 look: TableLook | None = None) -> np.ndarray:
    """The table's top (its disc and markers) at any pose X_cam = R p + t: a marker plate fixed
    in front of a turning head, say. (H, W, 3) uint8 RGB."""
    look = TableLook(light_dn=light_dn, noise_dn=noise_dn) if look is None else look
    rot = np.asarray(rot, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    bx, by, hit = _board_coords(device, rot, t, TABLE_SUPERSAMPLE)
    tex = _sample_texture(_table_texture(table, print_blur_m=look.print_blur_m, grain=look.grain),
                          bx, by, hit)
    hi = REFLECTANCE[1]
    wall = BACKGROUND_DN / LIGHT_DN["camera"]
    refl = _downsample(np.where(np.isfinite(tex), tex * hi, wall).astype(np.float32), TABLE_SUPERSAMPLE)
    img = np.repeat((look.light_dn * refl)[..., None], 3, axis=2).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), look.blur_px)
    if rng is not None and look.noise_dn > 0:
        img += rng.normal(0.0, look.noise_dn, img.shape).astype(np.float32)
    out = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    if look.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(look.jpeg_quality)])
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


def board_on_table_pose(table: Turntable, board: BoardSpec, phi_rad: float, *,
                        offset_m=(0.01, 0.005)) -> tuple[np.ndarray, np.ndarray]:
    """The pose (X_cam = R X_board + t) of a board lying face up on the table, its centre
    ``offset_m`` (table x, y) off the axis, once the table has turned phi."""
    flat = np.diag([1.0, -1.0, -1.0])  # board x along the table's x, its z into the table
    centre = -flat @ board_centre(board) + np.array([offset_m[0], offset_m[1], 0.0])
    rot, t = table.pose(phi_rad)
    return rot @ flat, t + rot @ centre


def _plane_line_columns(device: Device, normal: np.ndarray, offset: float) -> np.ndarray:
    """(H,) column of the laser on a plane n . X = offset (camera frame) in each row; NaN where none."""
    lp = np.asarray(device.calibration.laser_plane, np.float64)
    direction = np.cross(lp[:3], normal)
    if np.linalg.norm(direction) < 1e-9:
        return np.full(device.height_px, np.nan)
    direction /= np.linalg.norm(direction)
    a = np.vstack([lp[:3], normal, direction])
    base = np.linalg.solve(a, np.array([lp[3], offset, 0.0]))
    pts = base + np.linspace(-3.0, 3.0, 6000)[:, None] * direction
    pts = pts[pts[:, 2] > 0.05]
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), device.camera_matrix, device.distortion)
    uv = uv.reshape(-1, 2)
    ok = ((uv[:, 1] > -5) & (uv[:, 1] < device.height_px + 5)
          & (uv[:, 0] > -5) & (uv[:, 0] < device.width_px + 5))
    uv = uv[ok]
    if len(uv) < 2:
        return np.full(device.height_px, np.nan)
    order = np.argsort(uv[:, 1])
    u, v = uv[order, 0], uv[order, 1]
    rows = np.arange(device.height_px, dtype=np.float64)
    return np.where((rows >= v[0]) & (rows <= v[-1]), np.interp(rows, v, u), np.nan)


HAND_OFFSET_M = 0.012          # a thumb on the sheet's edge stands this far in front of it
HAND_AXES_M = (0.018, 0.03)     # the hand's half-width across and along the edge, an ellipse
SKIN_RGB = (0.78, 0.58, 0.48)


def render_diy_laser_view(device: Device, board: BoardSpec, rot, t, *, margin_m: float,
                          style: LaserStyle = LaserStyle(), rng: np.random.Generator | None = None,
                          noise_dn: float = 1.5, hand: bool = False) -> np.ndarray:
    """A hand-held board on a sheet with a ``margin_m`` white margin, the laser on (no twin): the
    stripe saturates on white paper into a white core with bloom, all but vanishes on black
    squares, and goes on across the wall behind. With ``hand``, a hand holds the sheet where the
    stripe crosses its bottom edge, ``HAND_OFFSET_M`` in front of it, and the stripe runs over it
    (points the calibration must reject: they are not on the sheet). (H, W, 3) uint8 RGB."""
    rot = np.asarray(rot, np.float64)
    t = np.asarray(t, np.float64).reshape(3)
    bx, by, hit = _board_coords(device, rot, t)
    refl = _downsample(_sample_texture(_sheet_texture(board, margin_m), bx, by, hit))
    lo, hi = REFLECTANCE
    refl = np.where(np.isfinite(refl), lo + (hi - lo) * np.nan_to_num(refl), np.nan)
    on_board = np.isfinite(refl)
    wall = 0.5
    grey = np.where(on_board, style.light_dn * np.nan_to_num(refl), style.light_dn * wall)
    scale = device.width_px / 648.0
    cols = np.arange(device.width_px, dtype=np.float64)
    centre = stripe_centres(device, board, rot, t, margin_m=margin_m)
    gain = np.where(on_board, (np.nan_to_num(refl) / hi) ** style.print_power, 0.0)
    if style.wall_m is not None:
        wall_c = _plane_line_columns(device, np.array([0.0, 0.0, 1.0]), style.wall_m)
        centre_w = np.where(np.isfinite(wall_c), wall_c, np.nan)
    light = np.zeros(grey.shape, np.float64)
    for c, g in ((centre, gain), (centre_w if style.wall_m is not None else None, None)):
        if c is None:
            continue
        if g is None:
            g = np.where(on_board, 0.0, wall ** style.print_power)
        d = cols[None, :] - c[:, None]
        core = np.exp(-0.5 * (d / (style.sigma_px * scale)) ** 2)
        glow = style.bloom * np.exp(-0.5 * (d / (style.bloom_sigma_px * scale)) ** 2)
        light += style.peak_dn * np.nan_to_num(core + glow) * g
    tint = np.asarray(LASER_RGB[device.laser_color], np.float64)
    tint = np.where(tint >= 1.0, 1.0, style.spill)
    img = grey[..., None] + light[..., None] * tint
    if hand:
        img = _draw_hand(img, device, board, rot, t, margin_m, style, tint, cols)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), BLUR_SIGMA_PX)
    if rng is not None and noise_dn > 0:
        img += rng.normal(0.0, noise_dn, img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def _draw_hand(img, device: Device, board: BoardSpec, rot, t, margin_m: float, style: LaserStyle,
               tint, cols) -> np.ndarray:
    """A hand (an ellipse of skin on a plane HAND_OFFSET_M in front of the sheet) over the sheet's
    bottom edge where the stripe crosses it, the stripe drawn across it."""
    n = np.asarray(device.calibration.laser_plane, np.float64)
    a, b = n[:3] @ rot[:, 0], n[:3] @ rot[:, 1]
    if abs(a) < 1e-6:
        return img
    y_edge = board.extent_m()[3] + margin_m
    x_edge = (n[3] - n[:3] @ t - b * y_edge) / a       # the stripe's line on the sheet at the edge
    t_hand = t - rot[:, 2] * HAND_OFFSET_M               # board z points away from the camera
    bx, by, hit = _board_coords(device, rot, t_hand)
    inside = hit & (((bx - x_edge) / HAND_AXES_M[0]) ** 2 + ((by - y_edge) / HAND_AXES_M[1]) ** 2 <= 1)
    alpha = _downsample(inside.astype(np.float32))[..., None].astype(np.float64)
    if not alpha.any():
        return img
    skin = np.asarray(SKIN_RGB) * style.light_dn
    normal = rot[:, 2]
    centre = _plane_line_columns(device, normal, float(normal @ t_hand))
    d = cols[None, :] - centre[:, None]
    profile = np.exp(-0.5 * (d / (style.sigma_px * device.width_px / 648.0)) ** 2)
    light = style.peak_dn * 0.5 * np.nan_to_num(profile)
    return img * (1 - alpha) + alpha * (skin + light[..., None] * tint)


def sheet_outline(board: BoardSpec, margin_m: float) -> np.ndarray:
    """(4, 3) board-frame corners of the sheet: the printed squares and a margin of margin_m."""
    x0, y0, x1, y1 = board.extent_m()
    m = margin_m
    return np.array([[x0 - m, y0 - m, 0], [x1 + m, y0 - m, 0], [x1 + m, y1 + m, 0], [x0 - m, y1 + m, 0]])


def _sheet_in_image(device: Device, outline: np.ndarray, rot, t) -> bool:
    edges = np.concatenate([a + (b - a) * np.linspace(0, 1, 12)[:, None]
                            for a, b in zip(outline, np.roll(outline, -1, axis=0))])
    cam = edges @ np.asarray(rot).T + np.asarray(t).reshape(3)
    if (cam[:, 2] < 0.1).any():
        return False
    uv = project(device, rot, t, edges)
    m = EDGE_MARGIN_PX
    return bool((uv[:, 0] >= m).all() and (uv[:, 0] <= device.width_px - 1 - m).all()
                and (uv[:, 1] >= m).all() and (uv[:, 1] <= device.height_px - 1 - m).all())


def diy_laser_poses(device: Device, board: BoardSpec, n: int = 8, *, margin_m: float, seed: int = 1,
                    depth_m: tuple[float, float] = (0.24, 0.42), margin_only: int = 2):
    """n hand-held board poses across the laser sheet: near to far, tilted every way, the stripe
    crossing the sheet anywhere from one margin to the other; the last ``margin_only`` of them
    put the stripe on the white margin past the outer squares only."""
    rng = np.random.default_rng(seed)
    cal = device.calibration
    n_vec, d = np.asarray(cal.laser_plane[:3]), cal.laser_plane[3]
    x0, y0, x1, y1 = board.extent_m()
    outline = sheet_outline(board, margin_m)
    depths = np.linspace(depth_m[0], depth_m[1], max(n, 2))
    poses, tries = [], 0
    while len(poses) < n:
        tries += 1
        if tries > 20000:
            raise InputError(f"cannot place {n} hand-held laser views (the board does not fit the "
                             "image where the laser sheet crosses it; a smaller board?)", key="--board")
        i = len(poses)
        rot = _rotation(rng.uniform(-0.55, 0.55), rng.uniform(-0.6, 0.6), rng.uniform(-0.35, 0.35))
        if i >= n - margin_only:
            side = rng.choice([-1.0, 1.0])
            sx = (x1 + margin_m * 0.55) if side > 0 else (x0 - margin_m * 0.55)
            rot = _rotation(rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4), rng.uniform(-0.06, 0.06))
        else:
            sx = rng.uniform(x0 - 0.5 * margin_m, x1 + 0.5 * margin_m)
        sy = (y0 + y1) / 2 + rng.uniform(-0.2, 0.2) * (y1 - y0)
        z = depths[i] + rng.uniform(-0.02, 0.02)
        vrow = (0.5 + rng.uniform(-0.15, 0.15)) * (device.height_px - 1)
        y = (vrow - cal.cy) / cal.fy * z
        x = (d - n_vec[1] * y - n_vec[2] * z) / n_vec[0]
        t = np.array([x, y, z]) - rot @ np.array([sx, sy, 0.0])
        stripe = stripe_centres(device, board, rot, t, margin_m=margin_m)
        if _sheet_in_image(device, outline, rot, t) and np.isfinite(stripe).sum() > device.height_px / 6:
            poses.append((rot, t))
    return poses


def diy_captures(root, device: Device, table: Turntable, board: BoardSpec, *, margin_m: float = 0.02,
                 camera_views: int = 12, laser_views: int = 8, axis_views: int = 40,
                 axis_every: int = 8, nominal_step_deg: float | None = None,
                 style: LaserStyle = LaserStyle(), hands: bool = True, seed: int = 0,
                 look: TableLook = TableLook(), angle_jitter_deg: float = 0.0):
    """Write a captures folder as an owner of a home-made turntable takes it (issue 22):
    camera/ (board views), laser/ (hand-held, laser on only: no twins; saturated stripes, some on
    the margin only; with ``hands``, a hand over the sheet's edge in the stripe's way in every
    other view), axis/ (the empty table with its loose markers, one image every
    ``axis_every`` table steps; axis.toml says mount = "turntable" and step_deg =
    axis_every x ``nominal_step_deg``, default the table's true step). The axis views look as
    ``look`` says, and the table stands ``angle_jitter_deg`` (Gaussian sigma) off each commanded
    angle (a belt's and a stepper's irregular steps).

    Returns the root (a Path).
    """
    from pathlib import Path

    from lvlgpu.io.images import write_image

    root = Path(root)
    for i, (rot, t) in enumerate(camera_poses(device, board, camera_views, seed=seed)):
        write_image(root / "camera" / f"{i:02d}.png",
                    render_view(device, board, rot, t, rng=np.random.default_rng([seed, 0, i])))
    for i, (rot, t) in enumerate(diy_laser_poses(device, board, laser_views, margin_m=margin_m,
                                                 seed=seed + 1)):
        write_image(root / "laser" / f"{i:02d}.png",
                    render_diy_laser_view(device, board, rot, t, margin_m=margin_m, style=style,
                                          rng=np.random.default_rng([seed, 1, i]),
                                          hand=hands and i % 2 == 0 and i < laser_views - 2))
    nominal = table.step_deg if nominal_step_deg is None else nominal_step_deg
    (root / "axis").mkdir(parents=True, exist_ok=True)
    (root / "axis" / "axis.toml").write_text(
        f'step_deg = {axis_every * nominal!r}\nmount = "turntable"\n')
    jitter = np.random.default_rng([seed, 3]).normal(0.0, angle_jitter_deg, axis_views)
    for i in range(axis_views):
        phi = math.radians(i * axis_every * table.step_deg + (jitter[i] if i else 0.0))
        write_image(root / "axis" / f"{i:03d}.png",
                    render_table_view(device, table, phi, rng=np.random.default_rng([seed, 2, i]),
                                      look=look))
    return root
