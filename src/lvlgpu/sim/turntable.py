"""A hobby turntable scanner, simulated with its truth: objects of known shape turning on a table.

The rig (``configs/turntable-scanner.toml``): a 640x480 webcam-class camera with a little barrel
distortion and a green line laser stay still, 0.38 m from the table's axis and 0.10 m above its
top; the table turns 320 steps of 1.125 deg. On the table (radius 0.11 m, light and gently
textured) stand a cylinder and a sphere of known size, with four ArUco markers (DICT_4X4_50, 2
cm) lying near its edge; a textured wall stands 0.20 m behind the axis and the floor lies 3 cm
below the table top (both still: the working volume must drop them).

Coordinates: the table frame of CONVENTIONS.md ("Turntables"): origin where the axis meets the
table top, z up the axis, x towards the camera. At phi = 0 the table frame is the rest frame in
which the camera, the laser, the wall and the floor are fixed; at turn phi a table point p lies
at ``R_z(phi) p`` of the rest frame. Every frame is ray-cast: pixel centres are undistorted
with OpenCV (float64), the rays cut with the still scene in the rest frame and with the table's
objects in the table frame (the ray turned by ``R_z(-phi)``).

The stripe is rendered as a real one looks (issue 22's measurements of a real webcam): the laser
sheet's light falls off as a Gaussian of the distance from the sheet (sigma 0.4 mm), integrated
over each pixel's width (three sub-columns near the sheet), scaled by the surface's reflectance,
and is seen through channel crosstalk (red 0.30, green 1, blue 0.60 of the light), so the core
clips to white where the laser is strong; a bloom (the lens's glow, a Gaussian of 4 px holding
a quarter of the light) spreads around it; on the markers' black cells the stripe all but
vanishes. Points the laser cannot reach (shadowed from the emitter) get no light. The colours
are uniform-lit albedo, so a surface point's true colour is its albedo (``true_rgb``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lvlgpu.config import CalibrationConfig, ScanSetConfig, load_scanset_config, preset_path
from lvlgpu.io.atomic import atomic_dir
from lvlgpu.io.scanset import ScanSet, write_frame, write_scan_toml
from lvlgpu.sim.render import gaussian_noise

SHEET_SIGMA_M = 0.0004          # the laser sheet's half thickness (Gaussian sigma)
CROSSTALK = np.array([0.30, 1.0, 0.60])  # the green laser's light in the red, green, blue pixels
LASER_DN = 700.0                # the green response to the sheet's centre on a white surface
BLOOM_SIGMA_PX = 4.0
BLOOM_SHARE = 0.25
SUBCOLUMNS = (-1.0 / 3.0, 0.0, 1.0 / 3.0)

# surface ids (the truth's "surface" codes); a box's top and its four sides (its own +x, -x, +y, -y)
WALL, FLOOR, TABLE, RIM, CYLINDER, CAP, SPHERE, BOX_TOP, BOX_XP, BOX_XM, BOX_YP, BOX_YM = range(12)
SURFACE_NAMES = ("wall", "floor", "table", "rim", "cylinder", "cap", "sphere", "box_top", "box_xp", "box_xm",
                 "box_yp", "box_ym")
BACKGROUND = (WALL, FLOOR)
BOX_FACES = (BOX_TOP, BOX_XP, BOX_XM, BOX_YP, BOX_YM)


@dataclass(frozen=True)
class TurntableScene:
    """The table and its objects (table frame, metres) and the still background (rest frame)."""

    table_radius_m: float = 0.11
    rim_depth_m: float = 0.012
    cylinder_xy_m: tuple[float, float] = (0.02, -0.012)
    cylinder_radius_m: float = 0.035
    cylinder_height_m: float = 0.09
    sphere_center_m: tuple[float, float, float] = (-0.036, 0.046, 0.03)
    sphere_radius_m: float = 0.03
    wall_x_m: float = -0.20
    floor_z_m: float = -0.03
    marker_radius_m: float = 0.085  # the markers' centres from the axis
    marker_side_m: float = 0.02
    marker_angles_deg: tuple[float, ...] = (20.0, 110.0, 200.0, 290.0)
    # what stands on the table: any of "cylinder", "sphere", "box"
    objects: tuple[str, ...] = ("cylinder", "sphere")
    box_xy_m: tuple[float, float] = (0.0, 0.0)  # the box's centre on the table
    box_size_m: tuple[float, float, float] = (0.07, 0.05, 0.04)  # along its own x and y; its height
    box_yaw_deg: float = 0.0  # its own x from the table's x, counter-clockwise about z

    @property
    def top_m(self) -> float:
        tops = [0.0]
        if "cylinder" in self.objects:
            tops.append(self.cylinder_height_m)
        if "sphere" in self.objects:
            tops.append(self.sphere_center_m[2] + self.sphere_radius_m)
        if "box" in self.objects:
            tops.append(self.box_size_m[2])
        return max(tops)

    def box_faces(self) -> dict[int, tuple[np.ndarray, float]]:
        """{surface id: (unit normal (3,), offset)} of the box's top and sides, table frame (the
        face is normal . p = offset, the normal pointing out of the box)."""
        a = math.radians(self.box_yaw_deg)
        ex, ey = np.array([math.cos(a), math.sin(a), 0.0]), np.array([-math.sin(a), math.cos(a), 0.0])
        c = np.array([self.box_xy_m[0], self.box_xy_m[1], 0.0])
        hx, hy, h = self.box_size_m[0] / 2.0, self.box_size_m[1] / 2.0, self.box_size_m[2]
        return {BOX_TOP: (np.array([0.0, 0.0, 1.0]), h),
                BOX_XP: (ex, float(ex @ c) + hx), BOX_XM: (-ex, float(-ex @ c) + hx),
                BOX_YP: (ey, float(ey @ c) + hy), BOX_YM: (-ey, float(-ey @ c) + hy)}

    def box_local(self, p: np.ndarray) -> np.ndarray:
        """Table-frame points (N, 3) in the box's own frame (origin at its foot's centre)."""
        a = math.radians(self.box_yaw_deg)
        q = np.asarray(p, np.float64) - np.array([self.box_xy_m[0], self.box_xy_m[1], 0.0])
        return np.stack([math.cos(a) * q[:, 0] + math.sin(a) * q[:, 1], -math.sin(a) * q[:, 0] + math.cos(a) * q[:, 1],
                         q[:, 2]], axis=1)


def turntable_config(*, steps: int | None = None, width: int | None = None,
                     height: int | None = None) -> ScanSetConfig:
    """The preset (presets/turntable-scanner.toml), optionally at another step count or size (the
    intrinsics scale with the width, as the head presets do)."""
    base = load_scanset_config(preset_path("turntable-scanner"))
    scan = base.scan if steps is None else dataclasses.replace(base.scan, steps=steps)
    cam, cal = base.camera, base.calibration
    if width is None and height is None:
        return dataclasses.replace(base, scan=scan)
    width = width or cam.width_px
    height = height or cam.height_px
    s = width / cam.width_px
    k = cal.camera_matrix
    cx = (k[0][2] - (cam.width_px - 1) / 2.0) * s + (width - 1) / 2.0
    cy = (k[1][2] - (cam.height_px - 1) / 2.0) * s + (height - 1) / 2.0
    camera = dataclasses.replace(cam, width_px=width, height_px=height,
                                 focal_length_mm=cam.focal_length_mm * s)
    matrix = ((k[0][0] * s, 0.0, cx), (0.0, k[1][1] * s, cy), (0.0, 0.0, 1.0))
    return dataclasses.replace(base, camera=camera, scan=scan,
                               calibration=dataclasses.replace(cal, camera_matrix=matrix))


def rig_calibration(*, camera_matrix, distortion, distance_m: float = 0.38, height_m: float = 0.10,
                    look_at_z_m: float = 0.045, laser_deg: float = 30.0,
                    working_radius_m: float | None = 0.125) -> CalibrationConfig:
    """The [calibration] table of a camera ``distance_m`` from the axis and ``height_m`` above the
    table top, looking at the axis ``look_at_z_m`` up, with a vertical laser sheet through the axis
    ``laser_deg`` from the camera's direction (how the preset's table was made)."""
    rot, centre = _camera_pose(distance_m, height_m, look_at_z_m)
    a = math.radians(laser_deg)
    n_rest = np.array([-math.sin(a), math.cos(a), 0.0])  # the sheet holds the axis and (cos a, sin a, 0)
    n_cam = rot @ n_rest
    d = float(n_cam @ (rot @ -centre))
    if d < 0:
        n_cam, d = -n_cam, -d
    return CalibrationConfig(camera_matrix=camera_matrix, distortion=distortion,
                             laser_plane=(*map(float, n_cam), d),
                             head_axis=tuple(float(v) for v in rot @ np.array([0.0, 0.0, 1.0])),
                             head_center_m=tuple(float(v) for v in rot @ -centre),
                             mount="turntable", working_radius_m=working_radius_m)


def _camera_pose(distance_m, height_m, look_at_z_m):
    """(R, C): rest-frame vectors into the camera frame (rows x, y, z of the camera), the centre."""
    centre = np.array([distance_m, 0.0, height_m])
    fwd = np.array([0.0, 0.0, look_at_z_m]) - centre
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd]), centre


# -- ray casting ----------------------------------------------------------------------------------

def _plane(o, d, axis, value):
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (value - o[..., axis]) / d[:, axis]
    return np.where(np.isfinite(t), t, np.inf)


def _vertical_cylinder(o, d, cx, cy, r):
    """Nearest t > 0 where the ray meets the infinite vertical cylinder from outside (inf: none)."""
    ox, oy = o[..., 0] - cx, o[..., 1] - cy
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    c = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    return np.where((disc >= 0) & (a > 0) & (t > 1e-9), t, np.inf)


def _sphere(o, d, centre, r):
    oc = o - np.asarray(centre)
    b = np.sum(oc * d, axis=-1)
    c = np.sum(oc * oc, axis=-1) - r * r
    disc = b * b - c * np.sum(d * d, axis=-1)
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / np.sum(d * d, axis=-1)
    return np.where((disc >= 0) & (t > 1e-9), t, np.inf)


def _hit_objects(scene: TurntableScene, o, d):
    """(t, surface) of rays (table frame) with the table and its objects; inf / -1 where none."""
    best = np.full(len(d), np.inf)
    sid = np.full(len(d), -1, np.int16)

    def take(t, code, ok):
        nonlocal best
        t = np.where(ok & (t > 1e-9), t, np.inf)
        better = t < best
        best = np.where(better, t, best)
        sid[better] = code

    def at(t, axis):  # one coordinate of the hit (a whole (N, 3) array each time costs)
        return o[..., axis] + np.where(np.isfinite(t), t, 0.0) * d[:, axis]

    t = _plane(o, d, 2, 0.0)
    take(t, TABLE, at(t, 0) ** 2 + at(t, 1) ** 2 <= scene.table_radius_m ** 2)
    t = _vertical_cylinder(o, d, 0.0, 0.0, scene.table_radius_m)
    z = at(t, 2)
    take(t, RIM, (z <= 0.0) & (z >= -scene.rim_depth_m))
    if "cylinder" in scene.objects:
        cx, cy = scene.cylinder_xy_m
        t = _vertical_cylinder(o, d, cx, cy, scene.cylinder_radius_m)
        z = at(t, 2)
        take(t, CYLINDER, (z >= 0.0) & (z <= scene.cylinder_height_m))
        t = _plane(o, d, 2, scene.cylinder_height_m)
        take(t, CAP, (at(t, 0) - cx) ** 2 + (at(t, 1) - cy) ** 2 <= scene.cylinder_radius_m ** 2)
    if "sphere" in scene.objects:
        take(_sphere(o, d, scene.sphere_center_m, scene.sphere_radius_m), SPHERE, np.ones(len(d), bool))
    if "box" in scene.objects:
        for code, t, ok in _box_hits(scene, o, d):
            take(t, code, ok)
    return best, sid


def _box_hits(scene: TurntableScene, o, d):
    """[(surface, t (N,), within the face (N,) bool)] of rays with the box's top and sides, met
    from outside; in the box's own frame (one turn of the rays, not one per face)."""
    a = math.radians(scene.box_yaw_deg)
    c, s = math.cos(a), math.sin(a)
    ox = np.broadcast_to(o, d.shape)[:, 0] - scene.box_xy_m[0]
    oy = np.broadcast_to(o, d.shape)[:, 1] - scene.box_xy_m[1]
    ol = np.stack([c * ox + s * oy, -s * ox + c * oy, np.broadcast_to(o, d.shape)[:, 2]], axis=1)
    dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    lo = np.array([-scene.box_size_m[0] / 2.0, -scene.box_size_m[1] / 2.0, 0.0])
    hi = np.array([scene.box_size_m[0] / 2.0, scene.box_size_m[1] / 2.0, scene.box_size_m[2]])
    eps = 1e-12
    out = []
    for code, axis, sign in ((BOX_TOP, 2, 1), (BOX_XP, 0, 1), (BOX_XM, 0, -1), (BOX_YP, 1, 1), (BOX_YM, 1, -1)):
        value = hi[axis] if sign > 0 else lo[axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (value - ol[:, axis]) / dl[:, axis]
        t = np.where(np.isfinite(t) & (sign * dl[:, axis] < 0), t, np.inf)  # from outside only
        tt = np.where(np.isfinite(t), t, 0.0)
        ok = np.ones(len(d), bool)
        for other in (0, 1, 2):
            if other != axis:
                q = ol[:, other] + tt * dl[:, other]
                ok &= (q >= lo[other] - eps) & (q <= hi[other] + eps)
        out.append((code, t, ok))
    return out


def _hit_background(scene: TurntableScene, o, d):
    t_wall = _plane(o, d, 0, scene.wall_x_m)
    t_floor = _plane(o, d, 2, scene.floor_z_m)
    t_wall = np.where(t_wall > 0, t_wall, np.inf)
    t_floor = np.where(t_floor > 0, t_floor, np.inf)
    floor = t_floor < t_wall
    return np.where(floor, t_floor, t_wall), np.where(floor, FLOOR, WALL).astype(np.int16)


def rotate_z(v, phi):
    c, s = math.cos(phi), math.sin(phi)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


# -- colours --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Markers:
    """The ArUco markers lying on the table: their cells, black (0) or white (1)."""

    cells: tuple  # per marker a 6x6 tuple of 0/1 (the 4x4 code in a black border)

    @classmethod
    def make(cls, n: int) -> "_Markers":
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
        out = []
        for i in range(n):
            img = cv2.aruco.generateImageMarker(dictionary, i, 6)  # one pixel per cell
            out.append(tuple(tuple(int(v > 127) for v in row) for row in img))
        return cls(tuple(out))


_MARKERS = None


def _markers(scene: TurntableScene) -> _Markers:
    global _MARKERS
    if _MARKERS is None or len(_MARKERS.cells) != len(scene.marker_angles_deg):
        _MARKERS = _Markers.make(len(scene.marker_angles_deg))
    return _MARKERS


def marker_value(scene: TurntableScene, p):
    """(N,) -1 off the markers, else the cell's 0 (black) or 1 (white); p table-frame points on
    the table top. Each marker is a square of ``marker_side_m`` (the 4x4 code and its border),
    its edges along the radius and the tangent at its centre's angle."""
    out = np.full(len(p), -1, np.int8)
    cells = _markers(scene).cells
    side = scene.marker_side_m
    for i, ang in enumerate(scene.marker_angles_deg):
        a = math.radians(ang)
        er, et = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
        q = p[:, :2] - scene.marker_radius_m * er
        s, t = q @ er / side + 0.5, q @ et / side + 0.5
        inside = (s >= 0) & (s < 1) & (t >= 0) & (t < 1)
        ci = np.clip((s * 6).astype(int), 0, 5)
        cj = np.clip((t * 6).astype(int), 0, 5)
        grid = np.asarray(cells[i], np.int8)
        out = np.where(inside, grid[ci, cj], out)
    return out


def true_rgb(scene: TurntableScene, sid: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 3) float albedo (0-255) of surface ``sid`` at points ``p`` (table frame for the table
    and its objects, rest frame for the wall and the floor): smooth textures, sharp markers."""
    rgb = np.zeros((len(p), 3))
    tau = 2 * math.pi
    cx, cy = scene.cylinder_xy_m
    sx, sy, sz = scene.sphere_center_m

    def wall(x, y, z):
        return (150 + 45 * np.sin(tau * y / 0.06) * np.cos(tau * z / 0.05),
                140 + 30 * np.sin(tau * z / 0.04), 120 + 35 * np.cos(tau * (y + z) / 0.07))

    def floor(x, y, z):
        grain = np.sin(tau * x / 0.03)
        return 120 + 25 * grain, 85 + 15 * grain, 55 + 0 * x

    def table(x, y, z):
        return (218 + 12 * np.sin(tau * x / 0.05), 214 + 10 * np.cos(tau * y / 0.045),
                204 + 12 * np.sin(tau * (x + y) / 0.06))

    def rim(x, y, z):
        return 90 + 0 * x, 90 + 0 * x, 95 + 0 * x

    def cylinder(x, y, z):
        theta = np.arctan2(y - cy, x - cx)
        return 175 + 45 * np.sin(theta), 95 + 35 * np.sin(tau * z / 0.06), 70 + 30 * np.cos(2 * theta)

    def cap(x, y, z):
        return 190 + 0 * x, 150 + 20 * np.sin(tau * x / 0.04), 90 + 0 * x

    def sphere(x, y, z):
        return (60 + 30 * np.sin(tau * (z - sz) / 0.04), 120 + 40 * np.sin(np.arctan2(y - sy, x - sx)),
                185 + 25 * np.cos(tau * (x - sx) / 0.05))

    def box(x, y, z):  # cardboard
        return 185 + 15 * np.sin(tau * (x + y) / 0.03), 150 + 10 * np.sin(tau * z / 0.025), 105 + 0 * x

    for code, fn in ((WALL, wall), (FLOOR, floor), (TABLE, table), (RIM, rim), (CYLINDER, cylinder),
                     (CAP, cap), (SPHERE, sphere)) + tuple((f, box) for f in BOX_FACES):
        m = np.flatnonzero(sid == code)
        if m.size:
            q = p[m]
            rgb[m] = np.stack(fn(q[:, 0], q[:, 1], q[:, 2]), axis=1)
    on_table = np.flatnonzero(sid == TABLE)
    if on_table.size:
        cell = marker_value(scene, p[on_table])
        rgb[on_table[cell == 0]] = (25.0, 25.0, 28.0)
        rgb[on_table[cell == 1]] = (235.0, 235.0, 232.0)
    return rgb


# -- frames ---------------------------------------------------------------------------------------

class _Rig:
    """What every frame shares: the camera pose, the pixels' rays and the still background."""

    def __init__(self, config: ScanSetConfig, scene: TurntableScene):
        cal = config.calibration
        self.config, self.scene, self.calibration = config, scene, cal
        cam = config.camera
        self.h, self.w = cam.height_px, cam.width_px
        self.k = np.asarray(cal.camera_matrix, np.float64)
        self.dist = np.asarray(cal.distortion, np.float64)
        from lvlgpu.rangefinder.device import head_rotation

        m = head_rotation(cal)  # camera -> rest (table frame at phi = 0)
        self.m = m
        self.centre = m @ -np.asarray(cal.head_center_m)
        n = np.asarray(cal.laser_plane[:3])
        self.plane_n = m @ n                                  # the sheet in the rest frame
        self.plane_d = float(cal.laser_plane[3] - n @ np.asarray(cal.head_center_m))
        self.emitter = self._emitter()
        uu, vv = np.meshgrid(np.arange(self.w, dtype=np.float64), np.arange(self.h, dtype=np.float64))
        self.dirs = self.rays(uu.ravel(), vv.ravel())
        self.sub_dirs = [self.dirs if du == 0.0 else self.rays(uu.ravel() + du, vv.ravel())
                         for du in SUBCOLUMNS]
        self.bg_t, self.bg_sid = _hit_background(scene, self.centre[None, :], self.dirs)
        self.bg_rgb = true_rgb(scene, self.bg_sid, self.centre[None, :] + self.bg_t[:, None] * self.dirs)
        # rays that can meet the table or its objects: within their bounding cylinder (the same
        # rays at every turn, the cylinder being round)
        r = scene.table_radius_m
        o = self.centre[None, :]
        t_top = _plane(o, self.dirs, 2, scene.top_m)
        t_low = _plane(o, self.dirs, 2, -scene.rim_depth_m)
        t_side = _vertical_cylinder(o, self.dirs, 0.0, 0.0, r)
        cand = np.zeros(len(self.dirs), bool)
        for t in (t_top, t_low, t_side):
            p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * self.dirs
            cand |= np.isfinite(t) & (p[:, 0] ** 2 + p[:, 1] ** 2 <= r * r * 1.0001) \
                & (p[:, 2] <= scene.top_m + 1e-6) & (p[:, 2] >= -scene.rim_depth_m - 1e-6)
        self.cand = np.flatnonzero(cand)

    def _emitter(self):
        return _emitter(self.centre, self.plane_n)

    def rays(self, u, v):
        pts = np.stack([u, v], axis=1).astype(np.float64)[:, None, :]
        xy = cv2.undistortPoints(pts, self.k, self.dist,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14))[:, 0]
        cam = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return cam @ self.m.T  # rest frame

    def cast(self, dirs, phi, *, subset=None):
        """(t, sid, rest point, table point) of rays from the camera centre at turn phi."""
        o = self.centre[None, :]
        if subset is None:
            t, sid = _hit_background(self.scene, o, dirs)
            cand = np.arange(len(dirs))
        else:
            t, sid = self.bg_t.copy(), self.bg_sid.copy()
            cand = subset
        o_t = rotate_z(self.centre, -phi)[None, :]
        d_t = rotate_z(dirs[cand], -phi)
        t_obj, sid_obj = _hit_objects(self.scene, o_t, d_t)
        better = t_obj < t[cand]
        t[cand[better]] = t_obj[better]
        sid[cand[better]] = sid_obj[better]
        rest = o + t[:, None] * dirs
        table = rotate_z(rest, -phi)
        return t, sid, rest, table

    def lit(self, rest, table, phi):
        """(N,) bool: the emitter sees the point (no object of the table between)."""
        to = self.emitter[None, :] - rest
        dist = np.linalg.norm(to, axis=1)
        d = rotate_z(to / dist[:, None], -phi)
        o = table + 1e-6 * d
        t, _ = _hit_objects(self.scene, o, d)
        return ~(t < dist - 1e-6)

    def render(self, phi, rng, *, noise_dn: float = 2.0):
        """(image (H, W, 3) uint8, truth dict) of the frame at turn phi."""
        h, w = self.h, self.w
        t, sid, rest, table = self.cast(self.dirs, phi, subset=self.cand)
        albedo = self.bg_rgb.copy()
        moving = self.cand[~np.isin(sid[self.cand], BACKGROUND)]
        albedo[moving] = true_rgb(self.scene, sid[moving], table[moving])
        # the sheet: Gaussian in the distance from it, over each pixel's width, near it (a sign
        # change between neighbours: the sheet crosses the pixel however steep the surface)
        s = (rest @ self.plane_n - self.plane_d).reshape(h, w)
        close = np.abs(s) < 6 * SHEET_SIGMA_M
        close[:, 1:] |= np.signbit(s[:, 1:]) != np.signbit(s[:, :-1])
        close[:, :-1] |= close[:, 1:].copy()
        close[:, 1:] |= close[:, :-1].copy()
        near = np.flatnonzero(close)
        light = np.zeros(h * w)
        if near.size:
            acc = np.zeros(near.size)
            for sub in self.sub_dirs:
                _, ss, rs, tb = self._cast_near(sub[near], phi)
                dist = rs @ self.plane_n - self.plane_d
                sheet = np.exp(-0.5 * (dist / SHEET_SIGMA_M) ** 2)
                on = np.flatnonzero(sheet > 1e-4)
                if on.size:
                    pts = np.where(np.isin(ss[on], BACKGROUND)[:, None], rs[on], tb[on])
                    refl = _reflectance(true_rgb(self.scene, ss[on], pts))
                    seen = self.lit(rs[on], tb[on], phi)
                    acc[on] += np.where(seen, sheet[on] * refl, 0.0)
            light[near] = LASER_DN * acc / len(SUBCOLUMNS)
        light = light.reshape(h, w).astype(np.float32)
        bloom = cv2.GaussianBlur(light, (0, 0), BLOOM_SIGMA_PX)
        laser = (1 - BLOOM_SHARE) * light + BLOOM_SHARE * bloom
        img = albedo.reshape(h, w, 3) + laser[..., None] * CROSSTALK[None, None, :]
        if noise_dn > 0:
            img = img + noise_dn * gaussian_noise(rng, img.shape)
        image = np.clip(np.round(img), 0, 255).astype(np.uint8)
        return image, {"surface": sid.reshape(h, w)}

    def _cast_near(self, dirs, phi):
        o = self.centre[None, :]
        t, sid = _hit_background(self.scene, o, dirs)
        o_t = rotate_z(self.centre, -phi)[None, :]
        t_obj, sid_obj = _hit_objects(self.scene, o_t, rotate_z(dirs, -phi))
        better = t_obj < t
        t = np.where(better, t_obj, t)
        sid = np.where(better, sid_obj, sid)
        rest = o + t[:, None] * dirs
        return t, sid, rest, rotate_z(rest, -phi)


def _emitter(centre, plane_n):
    """The laser emitter, rest frame: on the sheet, beside the camera, at the camera's height
    and distance from the axis."""
    g = np.cross(plane_n, [0.0, 0.0, 1.0])
    g /= np.linalg.norm(g)
    if g @ centre < 0:
        g = -g
    dist = math.hypot(centre[0], centre[1])
    return np.array([g[0] * dist, g[1] * dist, centre[2]])


def turntable_lines(config: ScanSetConfig, scene: TurntableScene, *, noise_px: float = 0.1, seed: int = 0,
                    rays_per_row: float = 3.0):
    """A turntable scan's cloud straight from the laser's truth, without rendering (the
    turntable's :func:`lvlgpu.sim.lines.scan_lines`): per frame, the sheet's rays from the
    emitter meet the table and its objects (the still wall and floor, which the working volume
    drops, give no point); a point the camera sees is kept with its frame and its camera row
    (one point per row, the ray nearest the row's centre), in the table frame, as ``lvlgpu cloud``
    writes a turntable's cloud. Depth noise along the camera's ray as a stripe ``noise_px`` off
    gives it (D = h f / u).

    Returns:
        :class:`lvlgpu.sim.lines.ScanLines` (surface ids of this module).
    """
    from lvlgpu.rangefinder.device import head_rotation
    from lvlgpu.sim.lines import ScanLines

    cal, cam = config.calibration, config.camera
    m = head_rotation(cal)  # camera -> rest
    centre = m @ -np.asarray(cal.head_center_m, np.float64)
    plane_n = m @ np.asarray(cal.laser_plane[:3], np.float64)
    emitter = _emitter(centre, plane_n)
    k_mat, dist = np.asarray(cal.camera_matrix, np.float64), np.asarray(cal.distortion, np.float64)
    # the sheet's fan: from the emitter towards the axis (horizontal, in the sheet) and up
    inward = -np.array([emitter[0], emitter[1], 0.0]) / math.hypot(emitter[0], emitter[1])
    reach = math.hypot(emitter[0], emitter[1])
    lo = math.atan2(-scene.rim_depth_m - emitter[2], reach - scene.table_radius_m) - 0.02
    hi = math.atan2(scene.top_m - emitter[2], reach + scene.table_radius_m) + 0.02

    def fan(n):
        theta = np.linspace(lo, hi, n)
        return np.cos(theta)[:, None] * inward[None, :] + np.sin(theta)[:, None] * np.array([0.0, 0.0, 1.0])

    # as many rays as the rows the fan spans on the table's axis plane, rays_per_row each
    probe = fan(64)
    on_axis = (emitter[None, :] + (reach / (probe @ inward))[:, None] * probe - centre[None, :]) @ m
    v = cv2.projectPoints(on_axis.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k_mat, dist)[0][:, 0, 1]
    dirs = fan(int(rays_per_row * min(cam.height_px, np.ptp(v) + 2)) + 2)
    bg_t, _ = _hit_background(scene, emitter[None, :], dirs)
    rng = np.random.default_rng([seed, 0x7AB1])
    h, f = config.laser.baseline_m, float(k_mat[0, 0])
    # every frame's rays at once, each turned into the table frame by its frame's angle
    phi = np.radians(np.asarray(config.scan.angles_deg(), np.float64))
    frame = np.repeat(np.arange(len(phi)), len(dirs))
    d_t = _rotate_each(np.tile(dirs, (len(phi), 1)), -phi[frame])
    e_t = _rotate_each(np.broadcast_to(emitter, d_t.shape), -phi[frame])
    t, sid = _hit_objects(scene, e_t, d_t)
    hit = np.flatnonzero(np.isfinite(t) & (t < np.tile(bg_t, len(phi))))
    table = e_t[hit] + t[hit, None] * d_t[hit]
    o_cam = _rotate_each(np.broadcast_to(centre, (len(hit), 3)), -phi[frame[hit]])
    t_cam, _ = _hit_objects(scene, o_cam, table - o_cam)
    rest = _rotate_each(table, phi[frame[hit]])
    cam_pts = (rest - centre[None, :]) @ m  # rest -> camera: m.T p, row-wise
    uv = cv2.projectPoints(cam_pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k_mat, dist)[0][:, 0]
    row = np.rint(uv[:, 1]).astype(np.int64)
    seen = (t_cam >= 1.0 - 1e-7) & (cam_pts[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width_px - 1) \
        & (row >= 0) & (row < cam.height_px)
    idx = np.flatnonzero(seen)
    # one point per frame and row: the ray whose image lies nearest the row's centre
    key = frame[hit[idx]] * cam.height_px + row[idx]
    order = idx[np.lexsort((np.abs(uv[idx, 1] - row[idx]), key))]
    key = frame[hit[order]] * cam.height_px + row[order]
    first = order[np.r_[True, key[1:] != key[:-1]]] if len(order) else order
    depth = np.linalg.norm(cam_pts[first], axis=1)
    noisy = h * f / (h * f / depth + noise_px * rng.standard_normal(len(first)))
    ray = table[first] - o_cam[first]
    points = o_cam[first] + ray * (noisy / depth)[:, None]
    return ScanLines(points, frame[hit[first]].astype(np.int32), row[first].astype(np.int32),
                     sid[hit[first]].astype(np.int32))


def _rotate_each(v, phi):
    """(N, 3) vectors each turned about z by its own angle (N,)."""
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], axis=1)


def _reflectance(rgb):
    """The green laser's share reflected: the green albedo (0-1)."""
    return rgb[:, 1] / 255.0


def render_turntable_frame(config: ScanSetConfig, scene: TurntableScene, phi_rad: float, *,
                           rng=None, noise_dn: float = 2.0):
    """One frame at table turn phi: (image (H, W, 3) uint8 RGB, truth {"surface": (H, W)})."""
    rng = np.random.default_rng(0) if rng is None else rng
    return _rig(config, scene).render(phi_rad, rng, noise_dn=noise_dn)


_RIGS: dict = {}


def _rig(config, scene) -> _Rig:
    key = (config, scene)
    if key not in _RIGS:
        _RIGS.clear()
        _RIGS[key] = _Rig(config, scene)
    return _RIGS[key]


@dataclass(frozen=True)
class TurntableResult:
    config: ScanSetConfig
    root: Path
    scene: TurntableScene

    def scanset(self) -> ScanSet:
        return ScanSet(self.root)


def simulate_turntable(out_dir: str | Path, *, config: ScanSetConfig | None = None,
                       scene: TurntableScene | None = None, seed: int = 0, noise_dn: float = 2.0,
                       workers: int | None = None) -> TurntableResult:
    """Render a turntable scan set into ``out_dir`` (scan.toml with the rig's true [calibration],
    frames) and its truth into ``<out_dir>.truth/turntable.json`` (the scene)."""
    from lvlgpu.sim.scan import truth_dir_for

    config = config or turntable_config()
    scene = scene or TurntableScene()
    out = Path(out_dir)
    rig = _rig(config, scene)
    k_total = config.scan.steps
    angles = np.radians(config.scan.angles_deg())
    if workers is None:
        from lvlgpu.engine.frames import usable_cpus

        workers = min(8, max(1, usable_cpus()))

    def one(k):
        rng = np.random.default_rng([seed, k])
        image, _ = rig.render(float(angles[k]), rng, noise_dn=noise_dn)
        write_frame(out, config, k, image)

    out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        list(pool.map(one, range(k_total)))
    write_scan_toml(out, config)
    truth = truth_dir_for(out)
    with atomic_dir(truth) as tmp:
        (Path(tmp) / "turntable.json").write_text(json.dumps(dataclasses.asdict(scene), indent=1))
    return TurntableResult(config=config, root=out, scene=scene)


# -- the truth of a cloud -------------------------------------------------------------------------

def surface_distance(scene: TurntableScene, p: np.ndarray):
    """(distance (N,) m, surface (N,)) of table-frame points to the nearest surface of the table
    and its objects (the still background is not in the table frame: far from all of them)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    r = np.hypot(x, y)
    cands = []
    # the table top: the disc; off it, the distance to its edge
    edge = np.maximum(r - scene.table_radius_m, 0.0)
    cands.append(np.hypot(z, edge))
    rim_out = np.maximum(np.maximum(z, -scene.rim_depth_m - z), 0.0)
    cands.append(np.hypot(r - scene.table_radius_m, rim_out))
    codes = [TABLE, RIM]
    if "cylinder" in scene.objects:
        cx, cy = scene.cylinder_xy_m
        rc = np.hypot(x - cx, y - cy)
        hz = scene.cylinder_height_m
        out_z = np.maximum(np.maximum(-z, z - hz), 0.0)
        cands.append(np.hypot(rc - scene.cylinder_radius_m, out_z))
        cands.append(np.hypot(z - hz, np.maximum(rc - scene.cylinder_radius_m, 0.0)))
        codes += [CYLINDER, CAP]
    if "sphere" in scene.objects:
        cands.append(np.abs(np.linalg.norm(p - np.asarray(scene.sphere_center_m), axis=1) - scene.sphere_radius_m))
        codes.append(SPHERE)
    if "box" in scene.objects:  # the distance to each face's rectangle
        q = scene.box_local(p)
        half = np.array([scene.box_size_m[0] / 2.0, scene.box_size_m[1] / 2.0])
        h = scene.box_size_m[2]
        out_xy = np.maximum(np.abs(q[:, :2]) - half, 0.0)
        out_z = np.maximum(np.maximum(-q[:, 2], q[:, 2] - h), 0.0)
        cands.append(np.hypot(q[:, 2] - h, np.hypot(out_xy[:, 0], out_xy[:, 1])))
        for axis, sign, code in ((0, 1, BOX_XP), (0, -1, BOX_XM), (1, 1, BOX_YP), (1, -1, BOX_YM)):
            other = out_xy[:, 1 - axis]
            cands.append(np.sqrt((sign * q[:, axis] - half[axis]) ** 2 + other ** 2 + out_z ** 2))
            codes.append(code)
        codes.insert(len(codes) - 4, BOX_TOP)
    d = np.stack(cands, axis=1)
    codes = np.array(codes)
    i = np.argmin(d, axis=1)
    return d[np.arange(len(p)), i], codes[i]


def nearest_surface_point(scene: TurntableScene, p: np.ndarray, sid: np.ndarray) -> np.ndarray:
    """Points moved onto their surface (for the true colour at a cloud point)."""
    q = p.astype(np.float64).copy()
    q[sid == TABLE, 2] = 0.0
    q[sid == CAP, 2] = scene.cylinder_height_m
    cx, cy = scene.cylinder_xy_m
    m = sid == CYLINDER
    v = q[m, :2] - (cx, cy)
    q[m, :2] = (cx, cy) + v / np.linalg.norm(v, axis=1, keepdims=True) * scene.cylinder_radius_m
    m = sid == SPHERE
    c = np.asarray(scene.sphere_center_m)
    v = q[m] - c
    q[m] = c + v / np.linalg.norm(v, axis=1, keepdims=True) * scene.sphere_radius_m
    if "box" in scene.objects:
        for code, (n, off) in scene.box_faces().items():
            m = sid == code
            q[m] -= (q[m] @ n - off)[:, None] * n[None, :]
    return q
