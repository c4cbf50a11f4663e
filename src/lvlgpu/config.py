"""Configuration: frozen dataclasses, loaded from TOML and validated on construction.

The scan-set file ``scan.toml`` is a contract (CONVENTIONS.md, "Scan set on disk"): unknown keys
are errors, missing required keys and bad values name the key. Angles are degrees in files,
lengths metres (the sensor's focal length and pixel size are millimetres, as camera data sheets
give them).
"""

from __future__ import annotations

import math
import re
import string
import tomllib
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any

from lvlgpu.errors import InputError

LASER_COLORS = ("green", "red")
ROTATIONS = (0, 90, 180, 270)   # [camera] rotate: degrees clockwise, as cv2.ROTATE_90_CLOCKWISE
FLIPS = ("none", "horizontal", "vertical")   # [camera] flip, after the turn
TURNS = ("ccw", "cw")   # [scan] turn: right-handed about head_axis (phi increasing), or left-handed
MOUNTS = ("head", "turntable")   # the seed paper's rotary head; a turntable under a fixed camera
MAX_SIDE_PX = 65536        # frame width and height: larger is a typo, not a camera
MAX_STEPS = 1_000_000      # frames per turn (0.00036 deg a step)
# A frame pattern's {k} format spec: fill/align, sign, 0, a width of at most two digits, integer type.
_FRAME_SPEC = re.compile(r"(?:.?[<>=^])?[+ -]?#?0?\d{0,2}[dxXob]?")


def _require_number(value: Any, key: str, *, positive: bool = False, nonnegative: bool = False,
                    integer: bool = False, path: str | None = None) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"must be a number, got {value!r}", path=path, key=key)
    if integer and not isinstance(value, int):
        raise InputError(f"must be a whole number, got {value!r}", path=path, key=key)
    if not math.isfinite(value):
        raise InputError(f"must be finite, got {value!r}", path=path, key=key)
    if positive and value <= 0:
        raise InputError(f"must be > 0, got {value!r}", path=path, key=key)
    if nonnegative and value < 0:
        raise InputError(f"must be >= 0, got {value!r}", path=path, key=key)
    return value


def _require_vector(value: Any, key: str, n: int, *, path: str | None = None) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise InputError(f"must be a list of {n} numbers, got {value!r}", path=path, key=key)
    return tuple(float(_require_number(v, key, path=path)) for v in value)


@dataclass(frozen=True)
class CameraConfig:
    """The camera: image size, focal length and pixel pitch (square pixels).

    ``width_px`` / ``height_px`` are the frames as stored. ``rotate`` (degrees clockwise) and
    ``flip`` (after the turn) say how the camera was mounted: every frame is turned so as it is
    read (CONVENTIONS.md, "Camera mounting"), and pixel coordinates, the principal point and the
    calibration are those of the turned image (:attr:`image_shape`).
    """

    width_px: int
    height_px: int
    focal_length_mm: float
    pixel_size_mm: float
    principal_point_px: tuple[float, float] | None = None
    rotate: int = 0
    flip: str = "none"

    def __post_init__(self):
        check_orientation(self.rotate, self.flip, section="camera")
        _require_number(self.width_px, "camera.width_px", positive=True, integer=True)
        _require_number(self.height_px, "camera.height_px", positive=True, integer=True)
        _require_number(self.focal_length_mm, "camera.focal_length_mm", positive=True)
        _require_number(self.pixel_size_mm, "camera.pixel_size_mm", positive=True)
        for key, side in (("camera.width_px", self.width_px), ("camera.height_px", self.height_px)):
            if side < 8:
                raise InputError(f"image must be at least 8x8 pixels, got {side}", key=key)
            if side > MAX_SIDE_PX:
                raise InputError(f"must be <= {MAX_SIDE_PX}, got {side}", key=key)
        if not math.isfinite(self.f_px):
            raise InputError(f"focal_length_mm / pixel_size_mm overflows "
                             f"({self.focal_length_mm!r} / {self.pixel_size_mm!r})",
                             key="camera.pixel_size_mm")
        if self.principal_point_px is not None:
            object.__setattr__(self, "principal_point_px",
                               _require_vector(self.principal_point_px, "camera.principal_point_px", 2))

    @property
    def f_px(self) -> float:
        """Focal length in pixels, f / Hr."""
        return self.focal_length_mm / self.pixel_size_mm

    @property
    def stored_shape(self) -> tuple[int, int]:
        """(H, W) of the frames as stored."""
        return self.height_px, self.width_px

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of the frames as turned by ``rotate`` (what every stage sees)."""
        return turned_shape(self.stored_shape, self.rotate)

    @property
    def cx(self) -> float:
        return (self.image_shape[1] - 1) / 2.0 if self.principal_point_px is None else self.principal_point_px[0]

    @property
    def cy(self) -> float:
        return (self.image_shape[0] - 1) / 2.0 if self.principal_point_px is None else self.principal_point_px[1]


def check_orientation(rotate: Any, flip: Any, *, section: str, path: str | None = None) -> None:
    """InputError naming ``SECTION.rotate`` / ``SECTION.flip`` unless they are a right angle and
    one of FLIPS."""
    if isinstance(rotate, bool) or not isinstance(rotate, int) or rotate not in ROTATIONS:
        raise InputError(f"must be 0, 90, 180 or 270 (degrees clockwise), got {rotate!r}", path=path,
                         key=f"{section}.rotate")
    if flip not in FLIPS:
        raise InputError(f"must be one of {', '.join(repr(f) for f in FLIPS)}, got {flip!r}", path=path,
                         key=f"{section}.flip")


def turned_shape(shape: tuple[int, int], rotate: int) -> tuple[int, int]:
    """(H, W) of an image of ``shape`` (H, W) turned by ``rotate`` degrees."""
    h, w = shape
    return (w, h) if rotate in (90, 270) else (h, w)


def check_turn(turn: Any, *, key: str, path: str | None = None) -> int:
    """+1 for "ccw" (phi increasing), -1 for "cw"; InputError naming ``key`` otherwise."""
    if turn not in TURNS:
        raise InputError(f'must be "ccw" (right-handed about the axis, phi increasing) or "cw", '
                         f"got {turn!r}", path=path, key=key)
    return 1 if turn == "ccw" else -1


@dataclass(frozen=True)
class LaserConfig:
    """The laser sheet: lateral offset h from the optical axis (towards +u) and its colour.

    ``index``: which of the calibration's ``laser_planes`` lit these frames (0-based).
    """

    baseline_m: float
    color: str = "green"
    index: int = 0

    def __post_init__(self):
        _require_number(self.baseline_m, "laser.baseline_m", positive=True)
        _require_number(self.index, "laser.index", nonnegative=True, integer=True)
        if self.color not in LASER_COLORS:
            raise InputError(f"must be one of {', '.join(LASER_COLORS)}, got {self.color!r}",
                             key="laser.color")


@dataclass(frozen=True)
class ScanConfig:
    """The motion: K steps over a full turn, starting angle, head position P.

    ``mount``: "head" (the seed paper's rotary head, the default) or "turntable" (the camera and
    laser stay, the object turns: CONVENTIONS.md, "Turntables"; position_m is ignored there).
    ``working_radius_m`` / ``working_height_m``: the turntable's working volume, a cylinder on the
    table top; None takes the calibration's radius (see :func:`working_volume`).

    position_sigma_m and heading_sigma_deg are the 1-sigma errors of position_m and of the
    heading (start_angle_deg) as measured, tilt_sigma_deg that of the head's levelling (the cloud
    takes the head axis as vertical), height_sigma_m that of the head's height alone where it is
    measured better than its place (a tripod's height taped to a few mm; None: position_sigma_m):
    registration holds the pose there where no overlap constrains it (docs/registration.md).
    """

    steps: int
    start_angle_deg: float = 0.0
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    frames: str = "frames/{k:06d}.png"
    mount: str = "head"
    working_radius_m: float | None = None
    working_height_m: float | None = None
    position_sigma_m: float = 0.10
    heading_sigma_deg: float = 5.0
    tilt_sigma_deg: float = 1.0
    turn: str = "ccw"
    height_sigma_m: float | None = None

    def __post_init__(self):
        check_turn(self.turn, key="scan.turn")
        if self.mount not in MOUNTS:
            raise InputError(f"must be one of {', '.join(MOUNTS)}, got {self.mount!r}", key="scan.mount")
        for name in ("working_radius_m", "working_height_m"):
            if getattr(self, name) is not None:
                _require_number(getattr(self, name), f"scan.{name}", positive=True)
        _require_number(self.steps, "scan.steps", positive=True, integer=True)
        if self.steps < 2:
            raise InputError(f"must be >= 2, got {self.steps}", key="scan.steps")
        if self.steps > MAX_STEPS:
            raise InputError(f"must be <= {MAX_STEPS}, got {self.steps}", key="scan.steps")
        _require_number(self.start_angle_deg, "scan.start_angle_deg")
        object.__setattr__(self, "position_m", _require_vector(self.position_m, "scan.position_m", 3))
        _check_frame_pattern(self.frames)
        _require_number(self.position_sigma_m, "scan.position_sigma_m", positive=True)
        _require_number(self.heading_sigma_deg, "scan.heading_sigma_deg", positive=True)
        _require_number(self.tilt_sigma_deg, "scan.tilt_sigma_deg", positive=True)
        if self.height_sigma_m is not None:
            _require_number(self.height_sigma_m, "scan.height_sigma_m", positive=True)

    @property
    def turn_sign(self) -> int:
        """+1 where phi increases from frame to frame (turn = "ccw"), -1 where it decreases."""
        return 1 if self.turn == "ccw" else -1

    def angles_deg(self) -> list[float]:
        """phi_k = start +- 360 k / K, k = 0..K-1 (eq. 6, counting from 0; minus where turn = "cw")."""
        s = 360.0 * self.turn_sign
        return [self.start_angle_deg + s * k / self.steps for k in range(self.steps)]


def _check_frame_pattern(pattern: str) -> None:
    key = "scan.frames"
    if not isinstance(pattern, str) or not pattern:
        raise InputError(f"must be a non-empty string, got {pattern!r}", key=key)
    if len(pattern) > 1024 or "\0" in pattern:
        raise InputError("must be a file name pattern of at most 1024 characters, without NUL", key=key)
    try:
        parsed = list(string.Formatter().parse(pattern))
    except ValueError as exc:
        raise InputError(f"must be a format string using {{k}}, got {pattern!r} ({exc})", key=key) from None
    for _, field, spec, conversion in parsed:
        if field is None:
            continue
        if field != "k" or conversion is not None or not _FRAME_SPEC.fullmatch(spec or ""):
            raise InputError(f"may only hold {{k}} or {{k:06d}}-like fields, got {pattern!r}", key=key)
    try:
        a, b = pattern.format(k=0), pattern.format(k=1)
    except (KeyError, IndexError, ValueError, AttributeError, TypeError) as exc:
        raise InputError(f"must be a format string using {{k}}, got {pattern!r} ({exc})", key=key) from None
    if a == b:
        raise InputError(f"must contain {{k}} so each frame has its own file, got {pattern!r}", key=key)
    p = Path(a)
    if p.is_absolute() or ".." in p.parts or pattern.startswith(("/", "\\")):
        raise InputError(f"must stay inside the scan set, got {pattern!r}", key=key)
    if p.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise InputError(f"frames must be .png or .jpg, got {pattern!r}", key=key)


DISTORTION_LENGTHS = (4, 5, 8, 12, 14)   # OpenCV's distortion models
UNIT_TOLERANCE = 1e-3                    # |n| of a unit vector typed with 4 decimals


def _require_matrix(value: Any, key: str, rows: int, cols: int, *, path: str | None = None):
    if (not isinstance(value, (list, tuple)) or len(value) != rows
            or any(not isinstance(r, (list, tuple)) or len(r) != cols for r in value)):
        raise InputError(f"must be a {rows}x{cols} matrix (a list of {rows} lists of {cols} numbers), "
                         f"got {value!r}", path=path, key=key)
    return tuple(tuple(float(_require_number(v, key, path=path)) for v in r) for r in value)


def _require_unit(vector: tuple[float, ...], key: str) -> tuple[float, ...]:
    norm = math.sqrt(sum(v * v for v in vector))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise InputError(f"must be a unit vector, got length {norm:.6g}", key=key)
    return tuple(v / norm for v in vector)


def _checked_plane(value: Any, key: str) -> tuple[float, float, float, float]:
    """[nx, ny, nz, d] with |n| = 1 (normalised) and d > 0."""
    plane = _require_vector(value, key, 4)
    normal = _require_unit(plane[:3], key)
    if plane[3] <= 0:
        raise InputError(f"d must be > 0 (n . X = d, n pointing away from the camera), "
                         f"got {plane[3]!r}", key=key)
    return (*normal, plane[3])


@dataclass(frozen=True)
class CalibrationConfig:
    """A real head's calibration: the ``[calibration]`` table (CONVENTIONS.md, "Calibrated devices").

    Vectors are in the camera frame (OpenCV's: x right, y down, z forward), metres. On load the
    laser normal and the head axis are normalised (they are typed to a few decimals) and, on a
    head, ``head_center_m`` is moved along the axis to the point nearest the camera centre (any
    point of the axis names the same line). On a turntable (``mount = "turntable"``) it stays
    where it is typed: there it is the point where the axis meets the table top, the origin of
    the cloud. ``working_radius_m`` is the radius the axis captures reached (with a margin), the
    default working volume of a turntable scan.
    """

    camera_matrix: tuple[tuple[float, float, float], ...]
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    laser_plane: tuple[float, float, float, float] | None = None   # None: laser_planes[0], else (1, 0, 0, 0.2)
    head_axis: tuple[float, float, float] = (0.0, -1.0, 0.0)
    head_center_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount: str = "head"
    working_radius_m: float | None = None
    laser_planes: tuple[tuple[float, float, float, float], ...] | None = None

    def __post_init__(self):
        if self.mount not in MOUNTS:
            raise InputError(f"must be one of {', '.join(MOUNTS)}, got {self.mount!r}",
                             key="calibration.mount")
        self._set_laser_planes()
        if self.working_radius_m is not None:
            _require_number(self.working_radius_m, "calibration.working_radius_m", positive=True)
        k = _require_matrix(self.camera_matrix, "calibration.camera_matrix", 3, 3)
        if k[1][0] != 0 or k[2] != (0.0, 0.0, 1.0):
            raise InputError("must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]",
                             key="calibration.camera_matrix")
        if k[0][1] != 0:
            raise InputError(f"skew must be 0, got {k[0][1]!r}", key="calibration.camera_matrix")
        if k[0][0] <= 0 or k[1][1] <= 0:
            raise InputError("fx and fy must be > 0", key="calibration.camera_matrix")
        object.__setattr__(self, "camera_matrix", k)
        dist = self.distortion
        if not isinstance(dist, (list, tuple)) or len(dist) not in DISTORTION_LENGTHS:
            n = len(dist) if isinstance(dist, (list, tuple)) else dist
            raise InputError(f"must hold {', '.join(map(str, DISTORTION_LENGTHS))} coefficients "
                             f"(OpenCV's models), got {n!r}", key="calibration.distortion")
        object.__setattr__(self, "distortion",
                           tuple(float(_require_number(v, "calibration.distortion")) for v in dist))
        axis = _require_unit(_require_vector(self.head_axis, "calibration.head_axis", 3),
                             "calibration.head_axis")
        object.__setattr__(self, "head_axis", axis)
        c = _require_vector(self.head_center_m, "calibration.head_center_m", 3)
        along = 0.0 if self.mount == "turntable" else sum(a * b for a, b in zip(c, axis))
        object.__setattr__(self, "head_center_m", tuple(ci - along * ai for ci, ai in zip(c, axis)))

    def _set_laser_planes(self) -> None:
        """Check laser_plane and laser_planes; laser_plane is the first of laser_planes."""
        planes = None
        if self.laser_planes is not None:
            key = "calibration.laser_planes"
            if not isinstance(self.laser_planes, (list, tuple)) or not self.laser_planes:
                raise InputError(f"must be a list of [nx, ny, nz, d] planes, got {self.laser_planes!r}",
                                 key=key)
            planes = tuple(_checked_plane(p, key) for p in self.laser_planes)
            object.__setattr__(self, "laser_planes", planes)
        if self.laser_plane is None:
            object.__setattr__(self, "laser_plane", planes[0] if planes else (1.0, 0.0, 0.0, 0.2))
            return
        plane = _checked_plane(self.laser_plane, "calibration.laser_plane")
        if planes and max(abs(a - b) for a, b in zip(plane, planes[0])) > UNIT_TOLERANCE:
            raise InputError(f"must be the first of laser_planes ({list(planes[0])}), got {list(plane)}",
                             key="calibration.laser_plane")
        object.__setattr__(self, "laser_plane", planes[0] if planes else plane)

    def for_laser(self, index: int, *, path: str | None = None) -> "CalibrationConfig":
        """The calibration with ``laser_plane`` the plane of laser ``index`` (0-based, a scan
        set's ``[laser] index``); laser 0 is the calibration itself.

        Raises:
            InputError: naming ``laser.index`` where there is no such laser.
        """
        planes = self.laser_planes or (self.laser_plane,)
        if not 0 <= index < len(planes):
            raise InputError(f"is {index} but the calibration has {len(planes)} laser plane(s) "
                             f"(laser_planes, 0-based)", path=path, key="laser.index")
        if index == 0:
            return self
        from dataclasses import replace

        return replace(self, laser_plane=planes[index], laser_planes=None)

    @property
    def fx(self) -> float:
        return self.camera_matrix[0][0]

    @property
    def fy(self) -> float:
        return self.camera_matrix[1][1]

    @property
    def cx(self) -> float:
        return self.camera_matrix[0][2]

    @property
    def cy(self) -> float:
        return self.camera_matrix[1][2]

    @classmethod
    def ideal(cls, camera: CameraConfig, laser: LaserConfig) -> "CalibrationConfig":
        """The model an uncalibrated scan.toml implies (CONVENTIONS.md)."""
        f = camera.f_px
        return cls(camera_matrix=((f, 0.0, camera.cx), (0.0, f, camera.cy), (0.0, 0.0, 1.0)),
                   distortion=(0.0, 0.0, 0.0, 0.0, 0.0),
                   laser_plane=(1.0, 0.0, 0.0, laser.baseline_m))

    def to_dict(self) -> dict:
        d = {"camera_matrix": [list(r) for r in self.camera_matrix],
             "distortion": list(self.distortion), "laser_plane": list(self.laser_plane),
             "head_axis": list(self.head_axis), "head_center_m": list(self.head_center_m)}
        if self.mount != "head":  # written only when set: a head's table (and digest) is unchanged
            d["mount"] = self.mount
        if self.working_radius_m is not None:
            d["working_radius_m"] = float(self.working_radius_m)
        if self.laser_planes is not None and len(self.laser_planes) > 1:
            d["laser_planes"] = [list(p) for p in self.laser_planes]
        return d

    def digest(self) -> str:
        """A short hash of the values (summary.json records which calibration was used)."""
        import hashlib
        import json

        text = json.dumps(self.to_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ScanSetConfig:
    """Everything in ``scan.toml``; ``calibration`` is None for an uncalibrated (ideal) head."""

    camera: CameraConfig
    laser: LaserConfig
    scan: ScanConfig
    calibration: CalibrationConfig | None = None

    @property
    def device(self) -> CalibrationConfig:
        """The calibration in force: the table, or the ideal model scan.toml implies."""
        return self.calibration or CalibrationConfig.ideal(self.camera, self.laser)

    @property
    def standard_shift_px(self) -> float:
        """The standard inter-frame shift f_px tan(360 deg / K) (CONVENTIONS.md, eq. 10)."""
        return self.camera.f_px * math.tan(2.0 * math.pi / self.scan.steps)

    def to_dict(self) -> dict:
        d = {"camera": asdict(self.camera), "laser": asdict(self.laser), "scan": asdict(self.scan)}
        for section, key, default in (("camera", "rotate", 0), ("camera", "flip", "none"),
                                      ("laser", "index", 0), ("scan", "turn", "ccw")):
            if d[section][key] == default:  # written only where set: older scan.toml files stay as they were
                del d[section][key]
        if d["camera"]["principal_point_px"] is None:
            del d["camera"]["principal_point_px"]
        else:
            d["camera"]["principal_point_px"] = list(d["camera"]["principal_point_px"])
        d["scan"]["position_m"] = list(d["scan"]["position_m"])
        for key, default in (("mount", "head"), ("working_radius_m", None), ("working_height_m", None),
                             *((k, ScanConfig.__dataclass_fields__[k].default)
                               for k in ("position_sigma_m", "heading_sigma_deg", "tilt_sigma_deg",
                                         "height_sigma_m"))):
            if d["scan"][key] == default:  # written only where not the default: a head's scan.toml stays as it was
                del d["scan"][key]
        if self.calibration is not None:
            d["calibration"] = self.calibration.to_dict()
        return d


_SECTIONS = {"camera": CameraConfig, "laser": LaserConfig, "scan": ScanConfig}
_OPTIONAL_SECTIONS = {"calibration": CalibrationConfig}


def _build_section(cls, table: Any, section: str, path: str | None):
    if not isinstance(table, dict):
        raise InputError("must be a table", path=path, key=section)
    known = {f.name: f for f in fields(cls)}
    for key in table:
        if key not in known:
            raise InputError(f"unknown key (known: {', '.join(known)})", path=path, key=f"{section}.{key}")
    for name, f in known.items():
        if name not in table and f.default is MISSING and f.default_factory is MISSING:
            raise InputError("missing required key", path=path, key=f"{section}.{name}")
    try:
        return cls(**table)
    except InputError as exc:
        raise InputError(exc.reason, path=path, key=exc.key) from None
    except TypeError as exc:  # wrong value types that slipped past the checks
        raise InputError(str(exc), path=path, key=section) from None



def scanset_config_from_dict(data: dict, *, path: str | None = None) -> ScanSetConfig:
    """Validate a parsed ``scan.toml`` and build the config; errors name the key."""
    known = {**_SECTIONS, **_OPTIONAL_SECTIONS}
    for key in data:
        if key not in known:
            raise InputError(f"unknown section (known: {', '.join(known)})", path=path, key=key)
    for section in _SECTIONS:
        if section not in data:
            raise InputError("missing required section", path=path, key=f"[{section}]")
    data = _turntable_calibration(data, path)
    built = {name: _build_section(cls, data[name], name, path) for name, cls in known.items()
             if name in data}
    return ScanSetConfig(**built)


def _turntable_calibration(data: dict, path: str | None) -> dict:
    """A turntable's [calibration] table: it must place the table (head_axis, head_center_m), and
    it is read as a turntable's (its head_center_m is the table-top point, kept as typed)."""
    scan, cal = data.get("scan"), data.get("calibration")
    if not (isinstance(scan, dict) and scan.get("mount") == "turntable" and isinstance(cal, dict)):
        return data  # no table here: --calibration or the check in the engine names what is missing
    for key in ("head_axis", "head_center_m"):
        if key not in cal:
            raise InputError("missing required key: a turntable needs the table's axis and its "
                             "point on the table top", path=path, key=f"calibration.{key}")
    if "mount" not in cal:
        data = {**data, "calibration": {**cal, "mount": "turntable"}}
    elif cal["mount"] != "turntable":
        raise InputError(f"is {cal['mount']!r} but scan.mount is 'turntable'", path=path,
                         key="calibration.mount")
    return data


def working_volume(scan: ScanConfig, calibration: CalibrationConfig) -> tuple[float, float]:
    """(radius, height) of a turntable's working volume, metres.

    The radius: ``[scan] working_radius_m``, else the calibration's (the radius the axis captures
    reached, with a margin), else half the distance from the camera centre to the table's centre
    (a table the camera sees whole is no wider). The height: ``[scan] working_height_m``, else
    twice the radius (a tall object on a small table still fits).
    """
    radius = scan.working_radius_m or calibration.working_radius_m
    if radius is None:
        radius = 0.5 * math.sqrt(sum(c * c for c in calibration.head_center_m))
    height = scan.working_height_m or 2.0 * radius
    return float(radius), float(height)


def calibration_from_dict(data: dict, *, path: str | None = None) -> CalibrationConfig:
    """The ``[calibration]`` table of a parsed file (a scan.toml or a ``--calibration`` file)."""
    if "calibration" not in data:
        raise InputError("missing required section", path=path, key="[calibration]")
    return _build_section(CalibrationConfig, data["calibration"], "calibration", path)


def load_calibration(path: str | Path) -> CalibrationConfig:
    """Load the ``[calibration]`` table of a ``--calibration FILE`` (other tables are ignored,
    so a whole scan.toml of the calibrated head serves too)."""
    return calibration_from_dict(load_toml(path), path=str(path))


def load_toml(path: str | Path) -> dict:
    """Read a TOML file, turning I/O and syntax errors into InputError naming the file."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except IsADirectoryError:
        raise InputError("is a folder, not a file", path=path) from None
    except PermissionError:
        raise InputError("permission denied", path=path) from None
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path=path) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"bad TOML ({exc})", path=path) from None
    except RecursionError:
        raise InputError("bad TOML (nested too deeply)", path=path) from None


def load_scanset_config(path: str | Path) -> ScanSetConfig:
    """Load and validate a ``scan.toml``."""
    return scanset_config_from_dict(load_toml(path), path=str(path))


def dumps_scanset_config(config: ScanSetConfig) -> str:
    import tomli_w

    return tomli_w.dumps(config.to_dict())


# ----------------------------------------------------------------------------------------------
# Pipeline settings


GEOMETRIES = ("exact", "paper")
SHIFT_METHODS = ("ncc", "sad", "corr", "fixed")
COLOUR_MODES = ("reproject", "shift")
BACKENDS = ("numpy", "torch", "jax")


@dataclass(frozen=True)
class CloudSettings:
    """How frames become a cloud (``lvlgpu cloud`` flags).

    ``calibration`` is the device's camera model from ``--calibration FILE``; without it the
    scan set's own ``[calibration]`` table applies, and without that the ideal model.
    """

    geometry: str = "exact"
    shift: str = "ncc"
    colour: str = "reproject"
    points_per_frame: int | None = None
    gamma: float = 1.0
    backend: str = "numpy"
    device: str = "cpu"
    chunk_frames: int = 16
    drop_uncoloured: bool = False  # leave out points that land in neither neighbouring frame
    calibration: CalibrationConfig | None = None   # --calibration FILE (wins over scan.toml's)
    calibration_source: str | None = None         # that file, recorded in summary.json

    def __post_init__(self):
        if self.calibration is not None and not isinstance(self.calibration, CalibrationConfig):
            raise InputError(f"must be a CalibrationConfig, got {type(self.calibration).__name__}",
                             key="--calibration")
        for name, allowed in (("geometry", GEOMETRIES), ("shift", SHIFT_METHODS),
                              ("colour", COLOUR_MODES), ("backend", BACKENDS)):
            value = getattr(self, name)
            if value not in allowed:
                raise InputError(f"must be one of {', '.join(allowed)}, got {value!r}", key=f"--{name}")
        if self.points_per_frame is not None:
            _require_number(self.points_per_frame, "--points-per-frame", positive=True, integer=True)
        _require_number(self.gamma, "--gamma", positive=True)
        _require_number(self.chunk_frames, "--chunk", positive=True, integer=True)
        if not isinstance(self.drop_uncoloured, bool):
            raise InputError(f"must be true or false, got {self.drop_uncoloured!r}", key="--drop-uncoloured")


ROOM_QD_M = 0.05  # the paper's qD: the planes stage's default lengths are set at it (LevelSettings.unit_m)


@dataclass(frozen=True)
class LevelSettings:
    """How a cloud becomes planes (``lvlgpu planes`` flags; the paper: qD 5 cm, area > 1 m^2).

    ``max_gap_m`` is the widest gap between a rotary scanner's lines that a level image fills
    before its elements are labelled (lines 2 deg apart are 9 cm apart at 2.5 m); 0 disables.
    Holes of at most ``min_hole_m2`` (missing returns, not openings) are filled likewise.

    Scale-free: ``level_step_m``, ``max_gap_m`` and ``min_hole_m2`` left None are taken from qD,
    as multiples of :attr:`unit_m` = qD / 5 cm (0.02 m, 0.25 m and 0.05 m^2 at qD 5 cm, exactly
    the paper's; 0.4, 5 and 20 qD^2 in general), and every other length of the planes stage is
    too (docs/planes.md, "Scale"). So a cloud shrunk by s, with qD and min_area shrunk by s and
    s^2, gives the same planes shrunk by s. ``dataclasses.replace(settings, qd_m=...)`` keeps
    the lengths already resolved: build a new LevelSettings for another qD.
    """

    qd_m: float = ROOM_QD_M
    min_area_m2: float = 1.0
    level_step_m: float | None = None
    thickness_m: float | None = None
    polygons: str = "edges"
    max_gap_m: float | None = None
    min_hole_m2: float | None = None
    backend: str = "numpy"
    device: str = "cpu"
    # the cloud's up where its frame says it (a turntable's cloud is in the table frame, z up the
    # axis: CONVENTIONS.md); None: the frame search finds it. An object's curved patches can
    # outvote a small table top in that search (the FabScan Pi's bust: up came out horizontal)
    up: tuple[float, float, float] | None = None
    # qD (and the lengths left to derive from it) is a default, to be raised to the cloud's own
    # measured floor where that is larger (:func:`lvlgpu.planes.scale.floored_settings`: an
    # object's working volume can ask for finer cells than its scanner's lines and noise fill)
    qd_floor: bool = False
    # the most an element's surface may turn across it, degrees (an object's curved patches are
    # no planes: lvlgpu.planes.elements.bending_deg); None: no such test (a room's planes are its
    # walls and floors, uneven or not)
    max_bend_deg: float | None = None

    def __post_init__(self):
        _require_number(self.qd_m, "--qd", positive=True)
        if not isinstance(self.qd_floor, bool):
            raise InputError(f"must be true or false, got {self.qd_floor!r}", key="qd_floor")
        if self.max_bend_deg is not None:
            _require_number(self.max_bend_deg, "max_bend_deg", positive=True)
        if self.up is not None:
            try:
                up = [float(v) for v in self.up]
            except (TypeError, ValueError):
                up = []
            norm = math.sqrt(sum(v * v for v in up)) if len(up) == 3 else math.nan
            if not (math.isfinite(norm) and norm > 0):
                raise InputError(f"must be three finite numbers, not all zero, got {self.up!r}", key="up")
            object.__setattr__(self, "up", tuple(v / norm for v in up))
        unit = self.qd_m / ROOM_QD_M  # exactly 1.0 at qD 5 cm: the defaults are the paper's values
        derived = []
        for name, room, power in (("level_step_m", 0.02, 1), ("max_gap_m", 0.25, 1), ("min_hole_m2", 0.05, 2)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, room * unit ** power)
                derived.append(name)
        # not a field (asdict and replace leave it out): which lengths came from qD, so that a
        # raised qD derives them again (floored_settings)
        object.__setattr__(self, "_derived", tuple(derived))
        _require_number(self.max_gap_m, "--max-gap", nonnegative=True)
        _require_number(self.min_hole_m2, "--min-hole", nonnegative=True)
        _require_number(self.min_area_m2, "--min-area", nonnegative=True)
        _require_number(self.level_step_m, "--level-step", positive=True)
        if self.thickness_m is not None:
            _require_number(self.thickness_m, "--thickness", positive=True)
        if self.polygons not in ("edges", "strips"):
            raise InputError(f"must be edges or strips, got {self.polygons!r}", key="--polygons")
        if self.backend not in BACKENDS:
            raise InputError(f"must be one of {', '.join(BACKENDS)}, got {self.backend!r}", key="--backend")

    def with_qd(self, qd_m: float) -> "LevelSettings":
        """These settings at another qD, the lengths that were derived from qD derived again
        from the new one (those given are kept; ``dataclasses.replace`` keeps them all)."""
        from dataclasses import fields

        given = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in self._derived}
        return LevelSettings(**dict(given, qd_m=qd_m))

    @property
    def unit_m(self) -> float:
        """qD / 5 cm: the planes stage's room-sized constants (the frame search's voxels, the
        dedupe distance, ...) are multiplied by it, so they scale with qD (1.0 at qD 5 cm)."""
        return self.qd_m / ROOM_QD_M


def preset_path(name: str) -> Path:
    """Path of a preset shipped in the package (``lvlgpu/presets/NAME.toml``)."""
    p = Path(__file__).parent / "presets" / f"{name}.toml"
    if not p.is_file():
        raise InputError("no such preset", key=name)
    return p
