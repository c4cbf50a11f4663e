"""``lvlgpu calibrate``: read a captures folder, run every step it holds, build the report.

The folder (CONVENTIONS.md, "Calibration captures and `lvlgpu calibrate`")::

    camera/*.png                board views, laser off (5 or more usable; 10 or more advised)
    laser/NN.png[, NN-off.png]  laser on, and where it exists the same view laser off (a twin);
                                without one the board is found in the laser-on view itself
    axis/*.png, axis.toml       the board or loose markers (--markers), fixed in front of a head or
                                on a turntable, turned step_deg between images; laser off

The camera step always runs; laser and axis where their folders exist. A view whose board is not
found (or whose stripe misses the board) is skipped, named in the log and in the report, per step
(``views``: used or not, and why). The laser plane: calibrate/laser.py; the axis on a head from a
board: calibrate/axis.py (the step as given); on a turntable, or from markers:
calibrate/turntable.py (the step measured). Nothing is written here: :func:`calibrate_folder`
returns the calibration, the report and the overlay image, and the CLI writes them (atomically).
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lvlgpu.calibrate.axis import fit_axis
from lvlgpu.calibrate.board import (BoardSpec, Detection, board_images, clear_of_stripe, detect_board,
                                    stripe_mask)
from lvlgpu.calibrate.camera import CameraCalibration, board_pose, calibrate_camera, camera_with_intrinsics
from lvlgpu.calibrate.laser import (RANSAC_THRESHOLD_M, PlaneFit, board_plane, fit_plane, lift_to_board,
                                    on_white_print, one_plane_only, panel_mask, stripe_on_panel,
                                    stripe_pixels, undistort_rays)
from lvlgpu.calibrate.markers import MarkerSpec, detect_markers, marker_poses
from lvlgpu.calibrate.turntable import Track, fit_rotation
from lvlgpu.config import CalibrationConfig, check_orientation, check_turn, load_toml
from lvlgpu.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MIN_STRIPE_POINTS = 10
IDEAL_AXIS = (0.0, -1.0, 0.0)
STEP_WARN_PCT = 1.0          # warn where the measured step differs from step_deg by more


@dataclass(frozen=True)
class CalibrationResult:
    """What ``lvlgpu calibrate`` writes: the table, the report (calibration.json) and the
    overlay (calibration.png, (H, W, 3) uint8 RGB)."""

    calibration: CalibrationConfig
    report: dict
    overlay: np.ndarray


CAPTURES_TOML = "captures.toml"


def captures_orientation(root: Path) -> dict:
    """{"rotate", "flip"} of ROOT/captures.toml's ``[camera]`` table (none: no turn).

    Raises:
        InputError: an unknown key or table, or a rotate that is not a right angle (naming it).
    """
    path = root / CAPTURES_TOML
    if not path.is_file():
        return {"rotate": 0, "flip": "none"}
    data = load_toml(path)
    for key in data:
        if key != "camera":
            raise InputError("unknown table (known: camera)", path=path, key=key)
    cam = data.get("camera", {})
    if not isinstance(cam, dict):
        raise InputError("must be a table", path=path, key="camera")
    for key in cam:
        if key not in ("rotate", "flip"):
            raise InputError("unknown key (known: rotate, flip)", path=path, key=f"camera.{key}")
    out = {"rotate": cam.get("rotate", 0), "flip": cam.get("flip", "none")}
    check_orientation(out["rotate"], out["flip"], section="camera", path=str(path))
    return out


def laser_folders(root: Path) -> list[str]:
    """The laser capture folders present, in laser order: laser/, laser2/, laser3/ ..."""
    names = ["laser"] + [f"laser{i}" for i in range(2, 100)]
    return [n for n in names if (root / n).is_dir() and any(
        p.suffix.lower() in IMAGE_SUFFIXES for p in (root / n).iterdir())]


class _Views:
    """Reads the images of a captures folder, turned as captures.toml says, checks they share one
    size, records skips."""

    def __init__(self, root: Path):
        self.root = root
        self.size: tuple[int, int] | None = None
        self.skipped: list[dict] = []
        self.drawings: list[np.ndarray] = []
        self.orientation = captures_orientation(root)
        self._found: dict = {}  # (resolved path, how) -> Detection or None

    def name(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()

    def images(self, folder: str) -> list[Path]:
        d = self.root / folder
        if not d.is_dir():
            return []
        return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)

    def read(self, path: Path) -> np.ndarray:
        from lvlgpu.io.images import read_image_rgb

        rgb = read_image_rgb(path, **self.orientation)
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

    def reason(self, path: Path) -> str | None:
        name = self.name(path)
        return next((s["reason"] for s in self.skipped if s["view"] == name), None)

    def find_board(self, rgb: np.ndarray, board: BoardSpec, *, laser_color: str | None = None,
                   path: Path | None = None):
        """The board in a view, looked for in each of board_images' greys in turn. A laser-off
        view read before under another name (``path``: camera/ and axis/, and the twins of laser/
        and laser2/, may link to the same files, as a FabScan run's do) is not searched again: a
        miss costs seconds on large views."""
        key = (path.resolve(), "find") if path is not None and laser_color is None else None
        if key is not None and key in self._found:
            return self._found[key]
        if key is not None and self._found.get((key[0], "grey")) is not None:
            return self._found[(key[0], "grey")]  # board_images' first grey is that view's grey
        det = None
        for grey in board_images(rgb, laser_color=laser_color):
            det = detect_board(grey, board)
            if det is not None:
                det = det if laser_color is None else clear_of_stripe(det, stripe_mask(rgb, laser_color))
                break
        if key is not None:
            self._found[key] = det
        return det

    def detect(self, path: Path, board: BoardSpec) -> tuple[np.ndarray, Detection | None]:
        rgb = self.read(path)
        key = (path.resolve(), "grey")
        if key not in self._found:
            self._found[key] = detect_board(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), board)
        det = self._found[key]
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


def _camera_step(views: _Views, board: BoardSpec, known=None) -> tuple[CameraCalibration, list[str], list]:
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
    if known is None:
        cam = calibrate_camera(found, views.size, where=str(views.root / "camera"))
    elif not found:
        raise InputError("no usable board view to judge the given intrinsics on", path=views.root / "camera")
    else:
        cam = camera_with_intrinsics(found, *known)
    views.drawings.extend(shown)
    return cam, names, found


def _laser_step(views: _Views, board: BoardSpec, k, dist, color: str,
                margin_m: float, folder: str = "laser") -> tuple[PlaneFit, list[dict]]:
    """The laser plane from FOLDER/NN.png (with NN-off.png where it exists); module docstring."""
    paths = [p for p in views.images(folder) if not p.stem.endswith("-off")]
    twins = {p.stem[:-4]: p for p in views.images(folder) if p.stem.endswith("-off")}
    texture = _print_texture(board)
    pooled, used, planes, shown = [], [], [], []
    for path in paths:
        twin = twins.get(path.stem)
        on = views.read(path)
        off = views.read(twin) if twin is not None else None
        det, found_in = None, None
        if off is not None:  # the board's corners without the stripe across them
            det, found_in = views.find_board(off, board, path=twin), "laser-off twin"
        if det is None:
            det, found_in = views.find_board(on, board, laser_color=color), "laser-on view"
        if det is None:
            views.skip(path, "board not found" + (" (nor in its laser-off twin)" if off is not None else
                                                  " in the laser-on view (no laser-off twin)"))
            continue
        rot, t, pnp_rms = board_pose(det, k, dist)
        outline = _sheet_outline(board, margin_m, rot, t, k, dist)
        entry = {"view": views.name(path), "used": True,
                 "twin": views.name(twin) if twin is not None else None, "board_found_in": found_in}
        if off is not None:
            px = stripe_pixels(on, off, outline, color=color)
        else:
            px, counts = stripe_on_panel(on, panel_mask(views.size, outline), color=color)
            white = on_white_print(px, texture, rot, t, k, dist)
            counts["on_black_or_edge"] = int((~white).sum())
            px = px[white]
            entry["rows"] = counts
        if len(px) < MIN_STRIPE_POINTS:
            views.skip(path, f"the laser stripe crosses the board in {len(px)} usable row(s) only")
            continue
        pooled.append(lift_to_board(undistort_rays(px, k, dist), rot, t))
        planes.append(board_plane(rot, t))
        entry.update({"points": int(len(px)), "board_rms_px": pnp_rms})
        used.append(entry)
        if len(shown) < 3:
            shown.append(_draw(on, det, px, views.name(path)))
    where = str(views.root / folder)
    if len(used) < 2:
        raise InputError(f"only {len(used)} usable laser pose(s), at least 2 are needed (see the "
                         "views named as skipped above)", path=where)
    if one_plane_only(planes):
        raise InputError(f"the laser poses are all alike: the {len(used)} usable laser views show "
                         "the board on one plane only; move and tilt the board between laser views",
                         path=where)
    fit = fit_plane(np.concatenate(pooled), where=where)
    for entry, pts in zip(used, pooled):  # what the robust fit kept of each view
        dist_m = np.abs(pts @ fit.plane[:3] - fit.plane[3])
        entry["inliers"] = int((dist_m < RANSAC_THRESHOLD_M).sum())
        entry["residual_rms_mm"] = float(np.sqrt(np.mean(np.minimum(dist_m, RANSAC_THRESHOLD_M) ** 2)) * 1000)
    views.drawings.extend(shown)
    return fit, used


@functools.lru_cache(maxsize=4)
def _print_texture(board: BoardSpec):
    img, ppm, origin = board.texture()
    return img.astype(np.float32) / 255.0, ppm, origin


def _sheet_outline(board: BoardSpec, margin_m: float, rot, t, k, dist) -> np.ndarray:
    """(4, 2) pixels of the board's flat panel at its pose: the printed squares and a white
    margin of ``margin_m`` past them (the stripe is on the board's plane anywhere there)."""
    x0, y0, x1, y1 = board.extent_m()
    m = float(margin_m)
    corners = np.array([[x0 - m, y0 - m, 0.0], [x1 + m, y0 - m, 0.0], [x1 + m, y1 + m, 0.0],
                        [x0 - m, y1 + m, 0.0]])
    uv, _ = cv2.projectPoints(corners, cv2.Rodrigues(rot)[0], t, k, dist)
    return uv.reshape(-1, 2)


AXIS_KEYS = ("step_deg", "mount", "turn")


def _axis_settings(folder: Path) -> tuple[float, str]:
    """(step_deg, mount) of axis.toml; ``turn = "cw"`` gives the step its sign (phi decreasing)."""
    settings = load_toml(folder / "axis.toml")
    unknown = set(settings) - set(AXIS_KEYS)
    if unknown:
        raise InputError(f"unknown key (known: {', '.join(AXIS_KEYS)})", path=folder / "axis.toml",
                         key=sorted(unknown)[0])
    step = settings.get("step_deg")
    if isinstance(step, bool) or not isinstance(step, (int, float)) or not math.isfinite(step) or step == 0:
        raise InputError(f"must be a non-zero number of degrees, got {step!r}", path=folder / "axis.toml",
                         key="step_deg")
    mount = settings.get("mount", "head")
    if mount not in ("head", "turntable"):
        raise InputError(f'must be "head" or "turntable", got {mount!r}', path=folder / "axis.toml",
                         key="mount")
    sign = check_turn(settings.get("turn", "ccw"), key="turn", path=str(folder / "axis.toml"))
    return sign * float(step), mount


def _axis_step(views: _Views, board: BoardSpec, k, dist, *, markers: MarkerSpec | None,
               margin_m: float) -> tuple[dict, np.ndarray, np.ndarray, float | None]:
    """The axis from axis/: (report, axis, centre, working radius or None)."""
    folder = views.root / "axis"
    step, mount = _axis_settings(folder)
    paths = views.images("axis")
    if mount == "head" and markers is None:  # the head's board-based fit, the step as given
        dets, angles, poses, names = [], [], [], []
        for i, path in enumerate(paths):
            _, det = views.detect(path, board)
            if det is None:
                continue
            rot, t, _ = board_pose(det, k, dist)
            dets.append(det)
            angles.append(i * step)
            poses.append((rot, t))
            names.append(views.name(path))
        ax = fit_axis(dets, angles, poses, k, dist, where=str(folder))
        report = {"source": "captures", "mount": mount, "target": "board", "step_deg": step,
                  "views_used": ax.views, "residual_rms_px": ax.rms_px,
                  "center_std_mm": [float(v) * 1000.0 for v in ax.center_std_m],
                  "axis_std_deg": ax.axis_std_deg,
                  "views": [{"view": n, "used": True} for n in names] + _skipped_in(views, "axis/")}
        return report, ax.axis, ax.center_m, None
    tracks = _track_objects(views, paths, board, k, dist, markers=markers, margin_m=margin_m)
    fit = fit_rotation(list(tracks.values()), step, k, dist, mount=mount, where=str(folder))
    error_pct = (fit.step_deg / step - 1.0) * 100.0
    if abs(error_pct) > STEP_WARN_PCT:
        log.warning("%s: the table turned %.4f deg a view (+-%.4f), not the %.4f deg axis.toml says "
                    "(%+.2f %%); check the steps per degree (the measured step is reported, the scan "
                    "uses its own step count)", folder, fit.step_deg, fit.step_std_deg, step, error_pct)
    by_view: dict[int, list] = {}
    for name, v, rms, ok in fit.observations:
        by_view.setdefault(v, []).append((name, rms, ok))
    per_view = []
    for i, path in enumerate(paths):
        seen = by_view.get(i, [])
        used_objs = [n for n, _, ok in seen if ok]
        entry = {"view": views.name(path), "used": bool(used_objs)}
        if used_objs:
            entry["objects"] = used_objs
        dropped = [f"{n} (reprojection {r:.2f} px over the rest, left out)" if np.isfinite(r) else
                   f"{n} (left out: its error stayed far above the rest)" for n, r, ok in seen if not ok]
        if dropped:
            entry["left_out"] = dropped
        if not seen:
            entry["reason"] = views.reason(path) or "no marker or board tracked in it"
        per_view.append(entry)
    report = {"source": "captures", "mount": mount,
              "target": markers.text() if markers is not None else "board",
              "step_deg": step, "step_measured_deg": fit.step_deg, "step_std_deg": fit.step_std_deg,
              "step_error_pct": error_pct, "views_used": len(fit.views_used),
              "objects": sorted({n for n, _, _, ok in fit.observations if ok}),
              "residual_rms_px": fit.rms_px, "corners": fit.points,
              "center_std_mm": [float(v) * 1000.0 for v in fit.center_std_m],
              "axis_std_deg": fit.axis_std_deg, "reach_radius_m": fit.reach_radius_m,
              "views": per_view}
    if fit.circles is not None:  # loose markers on a turntable: the circles checked (issue 30)
        report["circles"] = fit.circles
    radius = None
    if mount == "turntable":
        radius = fit.working_radius_m
        report["working_radius_m"] = radius
        if float(fit.axis @ -fit.center_m) <= 0:
            log.warning("%s: the table's axis, right-handed for phi increasing, points away from the "
                        "camera's side of the table top: the table turns the other way than "
                        "step_deg says (give step_deg = %g)", folder, -step)
    return report, fit.axis, fit.center_m, radius


def _skipped_in(views: _Views, prefix: str) -> list[dict]:
    return [{"view": s["view"], "used": False, "reason": s["reason"]} for s in views.skipped
            if s["view"].startswith(prefix)]


def _track_objects(views: _Views, paths, board: BoardSpec, k, dist, *, markers: MarkerSpec | None,
                   margin_m: float) -> dict:
    """Each marker (by id), or the board, through the axis views: {name: Track}."""
    tracks: dict = {}
    for i, path in enumerate(paths):
        rgb = views.read(path)
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if markers is not None:
            found = detect_markers(grey, markers)
            if not found:
                views.skip(path, f"no {markers.dictionary} marker found")
            for mid, corners in found.items():
                name = f"marker {mid}"
                tr = tracks.get(name)
                if tr is None:
                    obj = markers.object_points()
                    tr = tracks[name] = Track(name, obj, np.zeros((1, 3)), obj)
                tr.image_points[i] = corners
                tr.poses[i] = [(r, t) for r, t, _ in marker_poses(corners, markers, k, dist)]
            continue
        det = views.find_board(rgb, board, path=path)
        if det is None:
            views.skip(path, "board not found")
            continue
        tr = tracks.get("board")
        if tr is None:
            sheet = _sheet_corners(board, margin_m)
            tr = tracks["board"] = Track("board", det.object_points, sheet, sheet)
        if len(det.object_points) != len(tr.object_points):
            views.skip(path, "board partly found (a ChArUco board must be whole in axis views)")
            continue
        rot, t, _ = board_pose(det, k, dist)
        tr.image_points[i] = det.image_points
        tr.poses[i] = [(rot, t)]
    if "board" in tracks and board.kind == "chessboard":
        _unflip_chessboard(tracks["board"], k, dist)
    for name, tr in list(tracks.items()):
        if len(tr.poses) < 3:
            log.warning("%s: %s seen in %d view(s) only, not tracked", views.root / "axis", name,
                        len(tr.poses))
    return tracks


def _unflip_chessboard(track: Track, k, dist) -> None:
    """A chessboard looks the same turned by 180 degrees, and detect_board numbers its corners
    from the one nearer the image's top-left: on a table turning a whole turn the numbering flips
    between views. Each view's numbering is kept or reversed (the board turned by 180 degrees
    about its centre) so that it turns by less than 90 degrees from the view before."""
    prev = None
    for v in sorted(track.poses):
        rot = track.poses[v][0][0]
        if prev is not None and np.degrees(np.linalg.norm(cv2.Rodrigues(rot @ prev.T)[0])) > 90:
            flipped = Detection(track.image_points[v][::-1].copy(), track.object_points)
            r2, t2, _ = board_pose(flipped, k, dist)
            track.image_points[v] = flipped.image_points
            track.poses[v] = [(r2, t2)]
            rot = r2
        prev = rot


def _sheet_corners(board: BoardSpec, margin_m: float) -> np.ndarray:
    x0, y0, x1, y1 = board.extent_m()
    m = float(margin_m)
    return np.array([[x0 - m, y0 - m, 0.0], [x1 + m, y0 - m, 0.0], [x1 + m, y1 + m, 0.0],
                     [x0 - m, y1 + m, 0.0]])


def calibrate_folder(root: str | Path, board: BoardSpec, *, axis_offset_m=None, baseline_m=None,
                     laser_color: str = "green", board_margin_m: float | None = None,
                     markers: MarkerSpec | None = None, camera=None) -> CalibrationResult:
    """Calibrate from a captures folder (module docstring); writes nothing.

    Args:
        root: the captures folder.
        board: the board in the views.
        axis_offset_m: (3,) head_center_m measured by hand (camera frame), used where there are
            no axis captures (the axis direction is then the ideal one).
        baseline_m: the ideal laser sheet's offset, used where there are no laser captures.
        laser_color: the laser's colour.
        board_margin_m: the white margin of the board's flat panel past its printed squares
            (default: one square).
        markers: loose ArUco markers tracked in the axis views instead of the board.
        camera: (camera_matrix (3, 3), distortion (5,)) known beforehand, for the turned image:
            used as they are (the camera step only finds the board in camera/ and reports the
            reprojection error these intrinsics leave there); None to fit them.

    Raises:
        InputError: naming the file, folder or flag at fault.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("no such captures folder", path=root)
    margin = board.square_m if board_margin_m is None else float(board_margin_m)
    views = _Views(root)
    cam, cam_views, _ = _camera_step(views, board, camera)
    k, dist = cam.camera_matrix, cam.distortion
    report: dict = {"captures": str(root), "board": board_spec_text(board), "board_margin_m": margin,
                    "image_size": list(views.size)}
    report["camera"] = {
        "source": "fitted" if camera is None else "given",
        "views_used": len(cam_views),
        "views_skipped": sum(v["view"].startswith("camera/") for v in views.skipped),
        "rms_px": cam.rms_px, "corners": cam.corners,
        "fx": float(k[0, 0]), "fy": float(k[1, 1]), "cx": float(k[0, 2]), "cy": float(k[1, 2]),
        "distortion": [float(v) for v in dist],
        "per_view": [{"view": n, "rms_px": e} for n, e in zip(cam_views, cam.view_rms_px)],
        "views": [{"view": n, "used": True} for n in cam_views] + _skipped_in(views, "camera/")}

    folders = laser_folders(root)
    planes = []
    if folders and folders[0] != "laser":
        raise InputError(f"{folders[0]}/ without laser/: the first laser's views go in laser/",
                         path=root / "laser")
    for folder in folders:  # laser/, laser2/ ...: one plane each, in that order (laser_planes)
        fit, used = _laser_step(views, board, k, dist, laser_color, margin, folder)
        if abs(fit.plane[1]) > abs(fit.plane[0]):  # the sheet lies across the rows, not down them
            log.warning("%s: the laser sheet runs across the image rows (normal %s); the stripe is "
                        "analysed row by row: give captures.toml and scan.toml [camera] rotate = 90 "
                        "(or 270) so that it runs down them", root / folder,
                        np.round(fit.plane[:3], 3).tolist())
        planes.append(fit.plane)
        entry = {"source": "captures", "folder": f"{folder}/", "poses_used": len(used),
                 "points": fit.points, "outliers": fit.outliers, "residual_rms_mm": fit.rms_m * 1000.0,
                 "plane": [float(v) for v in fit.plane], "per_pose": used,
                 "views": used + _skipped_in(views, f"{folder}/")}
        if len(folders) > 1:
            report.setdefault("lasers", []).append(entry)
        report.setdefault("laser", entry)
    if planes:
        plane = planes[0]
    elif baseline_m is not None:
        plane = np.array([1.0, 0.0, 0.0, float(baseline_m)])
        report["laser"] = {"source": "ideal sheet from --baseline-m (no laser captures)",
                           "plane": plane.tolist()}
    else:
        raise InputError("no laser captures (laser/NN.png, NN-off.png); give --baseline-m for the "
                         "ideal laser sheet", path=root / "laser")

    mount, radius = "head", None
    if views.images("axis"):
        if axis_offset_m is not None:
            log.warning("axis captures present: --axis-offset-m is not used")
        report["axis"], axis, center, radius = _axis_step(views, board, k, dist, markers=markers,
                                                          margin_m=margin)
        mount = report["axis"]["mount"]
        if axis_offset_m is not None:
            report["axis"]["note"] = "--axis-offset-m not used: axis captures present"
    elif markers is not None:
        raise InputError("no axis captures (axis/*.png, axis.toml) to track the markers in",
                         path=root / "axis", key="--markers")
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
        laser_planes=tuple(tuple(float(v) for v in p) for p in planes) if len(planes) > 1 else None,
        head_axis=tuple(float(v) for v in axis), head_center_m=tuple(float(v) for v in center),
        mount=mount, working_radius_m=radius)
    report["axis"].update({"head_axis": list(calibration.head_axis),
                           "head_center_m": list(calibration.head_center_m),
                           "offset_mm": float(np.linalg.norm(calibration.head_center_m)) * 1000.0})
    report["skipped"] = views.skipped
    report["calibration"] = calibration.to_dict()
    report["digest"] = calibration.digest()
    overlay = tile(views.drawings) if views.drawings else np.zeros((8, 8, 3), np.uint8)
    return CalibrationResult(calibration, report, overlay)


def calibrate_laser(root: str | Path, board: BoardSpec, camera_matrix, distortion, *,
                    laser_color: str = "green", board_margin_m: float | None = None):
    """The laser step alone, with intrinsics known (a camera calibrated before): the plane from
    ROOT/laser/ as :func:`calibrate_folder` finds it. Returns (PlaneFit, per-view list, skipped)."""
    views = _Views(Path(root))
    margin = board.square_m if board_margin_m is None else float(board_margin_m)
    fit, used = _laser_step(views, board, np.asarray(camera_matrix, np.float64),
                            np.asarray(distortion, np.float64), laser_color, margin)
    return fit, used, views.skipped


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

    def value(v) -> str:
        if isinstance(v, str):
            return f'"{v}"'
        return array(v) if isinstance(v, (list, tuple)) else repr(float(v))

    lines = [f"# {line}" for line in header.splitlines()] + ["[calibration]"]
    lines += [f"{key} = {value(v)}" for key, v in calibration.to_dict().items()]
    return "\n".join(lines) + "\n"
