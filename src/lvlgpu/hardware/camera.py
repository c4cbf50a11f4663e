"""Cameras for acquisition: OpenCV devices, replayed image folders and the simulator.

Every camera returns frames as (H, W, 3) uint8 RGB of the size ``scan.toml`` gives, and is
told which frame k and head angle it is capturing (a replayed folder returns its k-th image,
the simulator renders the view at that angle; a real camera ignores both but drops the frames
buffered while the head was moving, so a frame never shows the previous angle).

Specs for :func:`open_camera`: ``0`` (an OpenCV index), ``/dev/video0``, ``replay:DIR``, ``sim:``
(or ``sim:seed=N``). For calibration captures, ``sim:`` is a :class:`SimBoardCamera` (made by
``lvlgpu acquire --calibrate``).
"""

from __future__ import annotations

import abc
import logging
import math
from pathlib import Path

import numpy as np

from lvlgpu.config import ScanSetConfig
from lvlgpu.errors import HardwareError, InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class Camera(abc.ABC):
    """Base class: ``capture(k, angle_deg)`` returns (H, W, 3) uint8 RGB; ``close()``."""

    def __init__(self, *, width_px: int, height_px: int):
        self.width_px = int(width_px)
        self.height_px = int(height_px)

    @abc.abstractmethod
    def capture(self, k: int, angle_deg: float) -> np.ndarray:
        """Frame k, taken with the head at ``angle_deg``: (H, W, 3) uint8 RGB."""

    def close(self) -> None:
        """Release the device (nothing to do for most cameras)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _checked(self, rgb: np.ndarray, what: str) -> np.ndarray:
        expect = (self.height_px, self.width_px, 3)
        if rgb.shape != expect or rgb.dtype != np.uint8:
            raise HardwareError(f"{what} is {rgb.shape} {rgb.dtype}, scan.toml asks for "
                                f"{self.width_px}x{self.height_px} RGB uint8")
        return rgb


class OpenCVCamera(Camera):
    """A camera through ``cv2.VideoCapture``.

    Args:
        device: integer index or device path (``/dev/video0``).
        width_px, height_px: resolution to request; a camera that delivers another size is an
            error (the calibration in scan.toml would not fit).
        exposure: value for ``CAP_PROP_EXPOSURE`` (driver units), or None to leave auto.
        discard: frames grabbed and dropped before each capture (the driver's buffer holds
            frames taken while the head was turning).
    """

    def __init__(self, device: int | str, *, width_px: int, height_px: int,
                 exposure: float | None = None, discard: int = 4):
        super().__init__(width_px=width_px, height_px=height_px)
        import cv2

        if discard < 0:
            raise InputError(f"must be >= 0, got {discard}", key="--discard")
        self.device = device
        self.discard = int(discard)
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise HardwareError(f"cannot open camera {device!r} (is it connected and free?)")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width_px)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height_px)
        if exposure is not None:
            self._cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual
            self._cap.set(cv2.CAP_PROP_EXPOSURE, float(exposure))

    def capture(self, k: int, angle_deg: float) -> np.ndarray:
        import cv2

        for _ in range(self.discard):
            self._cap.grab()
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            raise HardwareError(f"camera {self.device!r} returned no frame (frame {k})")
        if bgr.ndim == 2:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
        return self._checked(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), f"camera {self.device!r} frame")

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class ReplayCamera(Camera):
    """The images of a folder, in sorted file-name order: capture k returns image k."""

    def __init__(self, folder: str | Path, *, width_px: int, height_px: int):
        super().__init__(width_px=width_px, height_px=height_px)
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError("no such folder to replay", path=self.folder, key="--camera")
        self.paths = sorted(p for p in self.folder.iterdir()
                            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.paths:
            raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) to replay", path=self.folder,
                             key="--camera")

    def __len__(self) -> int:
        return len(self.paths)

    def capture(self, k: int, angle_deg: float) -> np.ndarray:
        from lvlgpu.io.images import read_image_rgb

        if not 0 <= k < len(self.paths):
            raise HardwareError(f"replay folder {self.folder} has {len(self.paths)} images, "
                                f"frame {k} was asked for")
        path = self.paths[k]
        rgb = read_image_rgb(path)
        if rgb.shape[:2] != (self.height_px, self.width_px):
            raise InputError(f"image is {rgb.shape[1]}x{rgb.shape[0]} px, scan.toml says "
                             f"{self.width_px}x{self.height_px}", path=path, key="--camera")
        return rgb


class SimCamera(Camera):
    """The simulator's view of its room at the commanded angle.

    A config with a ``[calibration]`` table is a real head: its frames are rendered through that
    camera model (lens distortion, laser plane, camera off the axis; lvlgpu.sim.calibrated, as
    ``lvlgpu simulate --device realistic`` renders them); without one the ideal head
    (lvlgpu.sim.render_frame). A turntable (``[scan] mount = "turntable"``, its calibration
    placing the table) shows the simulator's table and objects turned to the commanded angle
    (lvlgpu.sim.turntable, as ``lvlgpu simulate --device turntable``).

    Args:
        config: the scan set's settings (camera, laser, head position, calibration).
        room: the simulator's room; its default room when None.
        seed: seed of the sensor noise; frame k uses a generator seeded with (seed, k), so a
            resumed scan renders the same frames as an uninterrupted one.
    """

    def __init__(self, config: ScanSetConfig, *, room=None, seed: int = 0):
        super().__init__(width_px=config.camera.width_px, height_px=config.camera.height_px)
        from lvlgpu import sim

        self._sim = sim
        self.config = config
        self.room = room if room is not None else sim.default_room()
        self.seed = int(seed)
        self.device = config.calibration

    def capture(self, k: int, angle_deg: float) -> np.ndarray:
        rng = np.random.default_rng([self.seed, int(k)])
        phi = math.radians(angle_deg)
        if self.config.scan.mount == "turntable":  # the table turned to phi under the still camera
            from lvlgpu.sim.turntable import TurntableScene, render_turntable_frame

            rgb, _ = render_turntable_frame(self.config, TurntableScene(), phi, rng=rng)
        elif self.device is not None:
            from lvlgpu.sim.calibrated import render_calibrated

            rgb, _, _, _ = render_calibrated(self.room, self.config, self.device, phi, rng=rng)
        else:
            rgb = self._sim.render_frame(self.room, self.config, phi, rng=rng, laser=True)
        return self._checked(np.asarray(rgb), "simulated frame")


class SimBoardCamera(Camera):
    """The simulator's calibration captures: a board through the device's real camera.

    The device is the config's ``[calibration]`` table (the simulator's truth; the ideal head
    without one). A turntable's table (``mount = "turntable"``) places the table: its axis views
    show it carrying loose markers (lvlgpu.sim.captures.turntable_of: DICT_4X4_50, 25 mm), turned
    to the commanded angle, and its laser views hold the board by hand across the nearby sheet.
    Capture k renders pose k of the mode's planned views
    (lvlgpu.sim.captures): ``camera`` and ``laser`` views move the board, ``axis`` keeps it fixed
    in the world and renders it at the commanded head angle. The laser is drawn while the head
    says it is on (:meth:`attach`), so a laser-off twin is the same view without the stripe.

    Args:
        config: the scan set's settings (image size, laser colour, calibration truth).
        board: the board to render.
        mode: "camera", "laser" or "axis".
        views: how many views are planned.
        step_deg: the head's turn between axis views.
        seed: poses and sensor noise (capture k, laser state s: generator (seed, k, s)).
    """

    def __init__(self, config: ScanSetConfig, *, board, mode: str, views: int, step_deg: float = 3.0,
                 seed: int = 0):
        super().__init__(width_px=config.camera.width_px, height_px=config.camera.height_px)
        from lvlgpu.sim import captures

        self._sim = captures
        self.device = captures.device_from_config(config)
        self.board, self.mode, self.seed = board, mode, int(seed)
        self.table = None
        if self.device.calibration.mount == "turntable":  # the owner's rig: board held by hand,
            # the laser sheet close by; the axis views show the table carrying loose markers
            self.table = captures.turntable_of(self.device.calibration)
            plan = {"camera": captures.camera_poses,
                    "laser": lambda d, b, n, seed: captures.diy_laser_poses(d, b, n, margin_m=b.square_m,
                                                                            seed=seed)}
        else:
            plan = {"camera": captures.camera_poses, "laser": captures.laser_poses}
        if mode == "axis" and self.table is None:
            self.poses = captures.axis_poses(self.device, board, views, step_deg=step_deg)
        elif mode != "axis":
            self.poses = plan[mode](self.device, board, views, seed=self.seed)
        self._head = None

    def attach(self, head) -> None:
        """The head whose ``laser_is_on`` says whether to draw the stripe."""
        self._head = head

    def capture(self, k: int, angle_deg: float) -> np.ndarray:
        laser = bool(self._head is not None and self._head.laser_is_on)
        if self.mode == "axis" and self.table is not None:  # the table turned to the angle
            rgb = self._sim.render_table_view(self.device, self.table, math.radians(angle_deg),
                                              rng=np.random.default_rng([self.seed, int(k), 0]))
            return self._checked(rgb, "simulated turntable view")
        if self.mode == "axis":  # the board stays put; where it appears follows the head's angle
            rot, t = self._sim.turned_pose(self.device, self.poses[0], 0.0, math.radians(angle_deg))
        else:
            rot, t = self.poses[k]
        rng = np.random.default_rng([self.seed, int(k), int(laser)])
        rgb = self._sim.render_view(self.device, self.board, rot, t, kind=self.mode, laser=laser, rng=rng)
        return self._checked(rgb, "simulated board view")


def sim_seed(spec: str) -> int:
    """The seed of a ``sim:`` or ``sim:seed=N`` camera spec."""
    opts = spec[len("sim:"):]
    if not opts:
        return 0
    key, sep, value = opts.partition("=")
    if key != "seed" or not sep:
        raise InputError(f"expected sim: or sim:seed=N, got {spec!r}", key="--camera")
    try:
        return int(value)
    except ValueError:
        raise InputError(f"seed must be a whole number, got {value!r}", key="--camera") from None


def open_camera(spec: str, *, config: ScanSetConfig, exposure: float | None = None,
                discard: int = 4) -> Camera:
    """Open the camera a ``--camera`` spec names.

    Args:
        spec: ``N`` (OpenCV index), ``/dev/videoN`` (or another device path), ``replay:DIR``,
            ``sim:`` or ``sim:seed=S``.
        config: the scan set's settings; the frame size comes from ``config.camera``.
        exposure, discard: passed to :class:`OpenCVCamera`.

    Raises:
        InputError: a malformed spec or a replay folder that does not exist.
        HardwareError: a device that cannot be opened.
    """
    size = dict(width_px=config.camera.width_px, height_px=config.camera.height_px)
    spec = str(spec).strip()
    if spec.startswith("replay:"):
        return ReplayCamera(spec[len("replay:"):], **size)
    if spec.startswith("sim:"):
        return SimCamera(config, seed=sim_seed(spec))
    if spec.isdigit():
        return OpenCVCamera(int(spec), exposure=exposure, discard=discard, **size)
    if spec.startswith("/dev/") or Path(spec).exists():
        return OpenCVCamera(spec, exposure=exposure, discard=discard, **size)
    raise InputError(f"unknown camera {spec!r} (use an index, /dev/videoN, replay:DIR or sim:)",
                     key="--camera")
