"""``lvlgpu calibrate``: read a captures folder, run every step it holds, build the report.

The folder (CONVENTIONS.md, "Calibration captures and `lvlgpu calibrate`")::

    camera/*.png              board views, laser off (5 or more usable; 10 or more advised)
    laser/NN.png, NN-off.png  laser on, and the same view laser off
    axis/*.png, axis.toml     board fixed, head turned step_deg between images; laser off

The camera step always runs; laser and axis where their folders exist. A view whose board is not
found (or whose laser twin is missing, or whose stripe misses the board) is skipped, named in the
log and in the report. Nothing is written here: :func:`calibrate_folder` returns the
calibration, the report and the overlay image, and the CLI writes them (atomically).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lvlgpu.calibrate.axis import fit_axis
from lvlgpu.calibrate.board import BoardSpec, Detection, detect_board
from lvlgpu.calibrate.camera import CameraCalibration, board_pose, calibrate_camera
from lvlgpu.calibrate.laser import PlaneFit, fit_plane, lift_to_board, stripe_pixels, undistort_rays
from lvlgpu.config import CalibrationConfig, load_toml
from lvlgpu.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MIN_STRIPE_POINTS = 10
IDEAL_AXIS = (0.0, -1.0, 0.0)


@dataclass(frozen=True)
class CalibrationResult:
    """What ``lvlgpu calibrate`` writes: the table, the report (calibration.json) and the
    overlay (calibration.png, (H, W, 3) uint8 RGB)."""

    calibration: CalibrationConfig
    report: dict
    overlay: np.ndarray


class _Views:
    """Reads the images of a captures folder, checks they share one size, records skips."""

    def __init__(self, root: Path):
        self.root = root
        self.size: tuple[int, int] | None = None
        self.skipped: list[dict] = []
        self.drawings: list[np.ndarray] = []

    def name(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()

    def images(self, folder: str) -> list[Path]:
        d = self.root / folder
        if not d.is_dir():
            return []
        return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)

    def read(self, path: Path) -> np.ndarray:
        from lvlgpu.io.images import read_image_rgb

        rgb = read_image_rgb(path)
        size = (rgb.shape[1], rgb.shape[0])
        if self.size is None:
            self.size = size
        elif size != self.size:
            raise InputError(f"image is {size[0]}x{size[1]} px, the other captures "
                             f"{self.size[0]}x{self.size[1]}", path=path)
        return rgb

    def skip(self, path: Path, reason: str) -> None:
        log.warning("%s: skipped (%s)", self.name(path), reason)
        self.skipped.append({"view": self.name(path), "reason": reason})

    def detect(self, path: Path, board: BoardSpec) -> tuple[np.ndarray, Detection | None]:
        rgb = self.read(path)
        det = detect_board(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), board)
        if det is None:
            self.skip(path, "board not found")
        return rgb, det


def _draw(rgb: np.ndarray, det: Detection | None, laser_px: np.ndarray | None, label: str) -> np.ndarray:
    img = rgb.copy()
    if det is not None:
        for u, v in det.image_points:
            cv2.circle(img, (int(round(u)), int(round(v))), 3, (255, 40, 40), 1, cv2.LINE_AA)
    if laser_px is not None:
        for u, v in laser_px:
            cv2.circle(img, (int(round(u)), int(round(v))), 1, (255, 0, 255), -1)
    cv2.putText(img, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1, cv2.LINE_AA)
    return img


def tile(images: list[np.ndarray], *, columns: int = 3, width_px: int = 1296) -> np.ndarray:
    """Images of one size side by side, ``columns`` a row, scaled to ``width_px`` in all."""
    h, w = images[0].shape[:2]
    scale = min(1.0, width_px / (columns * w))
    cell = (max(1, int(w * scale)), max(1, int(h * scale)))
    small = [cv2.resize(im, cell, interpolation=cv2.INTER_AREA) for im in images]
    while len(small) % columns:
        small.append(np.zeros_like(small[0]))
    rows = [np.hstack(small[i:i + columns]) for i in range(0, len(small), columns)]
    return np.vstack(rows)


def _camera_step(views: _Views, board: BoardSpec) -> tuple[CameraCalibration, list[str], list]:
    paths = views.images("camera")
    if not paths:
        raise InputError("no board views (camera/*.png)", path=views.root / "camera")
    found, names, shown = [], [], []
    for path in paths:
        rgb, det = views.detect(path, board)
        if det is not None:
            found.append(det)
            names.append(views.name(path))
            if len(shown) < 3:
                shown.append(_draw(rgb, det, None, views.name(path)))
    cam = calibrate_camera(found, views.size, where=str(views.root / "camera"))
    views.drawings.extend(shown)
    return cam, names, found


def _laser_step(views: _Views, board: BoardSpec, k, dist, color: str) -> tuple[PlaneFit, list[dict]]:
    paths = [p for p in views.images("laser") if not p.stem.endswith("-off")]
    pooled, used, shown = [], [], []
    for path in paths:
        twin = next((p for p in views.images("laser") if p.stem == f"{path.stem}-off"), None)
        if twin is None:
            views.skip(path, f"no laser-off twin {path.stem}-off{path.suffix}")
            continue
        off, det = views.detect(twin, board)  # the board's corners without the stripe across them
        if det is None:
            continue
        on = views.read(path)
        rot, t, pnp_rms = board_pose(det, k, dist)
        px = stripe_pixels(on, off, _printed_outline(board, rot, t, k, dist), color=color)
        if len(px) < MIN_STRIPE_POINTS:
            views.skip(path, f"the laser stripe crosses the board in {len(px)} row(s) only")
            continue
        pooled.append(lift_to_board(undistort_rays(px, k, dist), rot, t))
        used.append({"view": views.name(path), "points": int(len(px)), "board_rms_px": pnp_rms})
        if len(shown) < 3:
            shown.append(_draw(on, det, px, views.name(path)))
    where = str(views.root / "laser")
    if len(used) < 2:
        raise InputError(f"only {len(used)} usable laser pose(s), at least 2 are needed", path=where)
    fit = fit_plane(np.concatenate(pooled), where=where)
    views.drawings.extend(shown)
    return fit, used


def _printed_outline(board: BoardSpec, rot, t, k, dist) -> np.ndarray:
    """(4, 2) pixels of the printed squares' outer corners at the board's pose (the stripe is on
    the board's plane anywhere inside them, beyond the outermost inner corners too)."""
    x0, y0, x1, y1 = board.extent_m()
    corners = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    uv, _ = cv2.projectPoints(corners, cv2.Rodrigues(rot)[0], t, k, dist)
    return uv.reshape(-1, 2)


def _axis_step(views: _Views, board: BoardSpec, k, dist):
    folder = views.root / "axis"
    settings = load_toml(folder / "axis.toml")
    unknown = set(settings) - {"step_deg"}
    if unknown:
        raise InputError("unknown key (known: step_deg)", path=folder / "axis.toml", key=sorted(unknown)[0])
    step = settings.get("step_deg")
    if isinstance(step, bool) or not isinstance(step, (int, float)) or not math.isfinite(step) or step == 0:
        raise InputError(f"must be a non-zero number of degrees, got {step!r}", path=folder / "axis.toml",
                         key="step_deg")
    dets, angles, poses = [], [], []
    for i, path in enumerate(views.images("axis")):
        _, det = views.detect(path, board)
        if det is None:
            continue
        rot, t, _ = board_pose(det, k, dist)
        dets.append(det)
        angles.append(i * float(step))
        poses.append((rot, t))
    return fit_axis(dets, angles, poses, k, dist, where=str(folder)), float(step)


def calibrate_folder(root: str | Path, board: BoardSpec, *, axis_offset_m=None, baseline_m=None,
                     laser_color: str = "green") -> CalibrationResult:
    """Calibrate from a captures folder (module docstring); writes nothing.

    Args:
        root: the captures folder.
        board: the board in the views.
        axis_offset_m: (3,) head_center_m measured by hand (camera frame), used where there are
            no axis captures (the axis direction is then the ideal one).
        baseline_m: the ideal laser sheet's offset, used where there are no laser captures.
        laser_color: the laser's colour.

    Raises:
        InputError: naming the file, folder or flag at fault.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("no such captures folder", path=root)
    views = _Views(root)
    cam, cam_views, _ = _camera_step(views, board)
    k, dist = cam.camera_matrix, cam.distortion
    report: dict = {"captures": str(root), "board": board_spec_text(board),
                    "image_size": list(views.size)}
    report["camera"] = {
        "views_used": len(cam_views),
        "views_skipped": sum(v["view"].startswith("camera/") for v in views.skipped),
        "rms_px": cam.rms_px, "corners": cam.corners,
        "fx": float(k[0, 0]), "fy": float(k[1, 1]), "cx": float(k[0, 2]), "cy": float(k[1, 2]),
        "distortion": [float(v) for v in dist],
        "per_view": [{"view": n, "rms_px": e} for n, e in zip(cam_views, cam.view_rms_px)]}

    if views.images("laser"):
        fit, used = _laser_step(views, board, k, dist, laser_color)
        plane = fit.plane
        report["laser"] = {"source": "captures", "poses_used": len(used), "points": fit.points,
                           "outliers": fit.outliers, "residual_rms_mm": fit.rms_m * 1000.0,
                           "plane": [float(v) for v in plane], "per_pose": used}
    elif baseline_m is not None:
        plane = np.array([1.0, 0.0, 0.0, float(baseline_m)])
        report["laser"] = {"source": "ideal sheet from --baseline-m (no laser captures)",
                           "plane": plane.tolist()}
    else:
        raise InputError("no laser captures (laser/NN.png, NN-off.png); give --baseline-m for the "
                         "ideal laser sheet", path=root / "laser")

    if views.images("axis"):
        if axis_offset_m is not None:
            log.warning("axis captures present: --axis-offset-m is not used")
        ax, step = _axis_step(views, board, k, dist)
        axis, center = ax.axis, ax.center_m
        report["axis"] = {"source": "captures", "step_deg": step, "views_used": ax.views,
                          "residual_rms_px": ax.rms_px,
                          "center_std_mm": [float(v) * 1000.0 for v in ax.center_std_m],
                          "axis_std_deg": ax.axis_std_deg}
        if axis_offset_m is not None:
            report["axis"]["note"] = "--axis-offset-m not used: axis captures present"
    elif axis_offset_m is not None:
        axis, center = np.array(IDEAL_AXIS), np.asarray(axis_offset_m, np.float64)
        report["axis"] = {"source": "measured by hand (--axis-offset-m), ideal axis direction; "
                                    "no axis captures"}
    else:
        axis, center = np.array(IDEAL_AXIS), np.zeros(3)
        report["axis"] = {"source": "ideal: no axis captures and no --axis-offset-m (the camera "
                                    "centre is taken to be on the axis)"}

    calibration = CalibrationConfig(
        camera_matrix=tuple(tuple(float(v) for v in row) for row in
                            ((k[0, 0], 0.0, k[0, 2]), (0.0, k[1, 1], k[1, 2]), (0.0, 0.0, 1.0))),
        distortion=tuple(float(v) for v in dist), laser_plane=tuple(float(v) for v in plane),
        head_axis=tuple(float(v) for v in axis), head_center_m=tuple(float(v) for v in center))
    report["axis"].update({"head_axis": list(calibration.head_axis),
                           "head_center_m": list(calibration.head_center_m),
                           "offset_mm": float(np.linalg.norm(calibration.head_center_m)) * 1000.0})
    report["skipped"] = views.skipped
    report["calibration"] = calibration.to_dict()
    report["digest"] = calibration.digest()
    overlay = tile(views.drawings) if views.drawings else np.zeros((8, 8, 3), np.uint8)
    return CalibrationResult(calibration, report, overlay)


def board_spec_text(board: BoardSpec) -> str:
    """The ``--board`` spec of a board (the inverse of parse_board)."""
    size = f"{board.cols}x{board.rows}"
    if board.kind == "chessboard":
        return f"chessboard:{size}:{board.square_m:g}"
    text = f"charuco:{size}:{board.square_m:g}:{board.marker_m:g}:{board.dictionary}"
    return text + (":legacy" if board.legacy else "")


def calibration_toml(calibration: CalibrationConfig, header: str = "") -> str:
    """The ``[calibration]`` table as TOML text (one line per key, floats exact), comments first."""
    def array(values) -> str:
        return "[" + ", ".join(array(v) if isinstance(v, (list, tuple)) else repr(float(v))
                               for v in values) + "]"

    lines = [f"# {line}" for line in header.splitlines()] + ["[calibration]"]
    lines += [f"{key} = {array(value)}" for key, value in calibration.to_dict().items()]
    return "\n".join(lines) + "\n"
