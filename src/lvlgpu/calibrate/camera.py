"""Camera intrinsics from board views: ``cv2.calibrateCamera`` and a true RMS reprojection error.

OpenCV's model: fx, fy, cx, cy and the distortion (k1, k2, p1, p2, k3) by default. The error
reported is a true root mean square over all corners of all views, sqrt(sum |e|^2 / N), in
pixels; per view the same over that view's corners. (Horus reports the mean over views of each
view's norm of the error vector divided by the number of points: not an RMS, and smaller the
more corners a board has.)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.calibrate.board import Detection
from lvlgpu.errors import InputError

MIN_VIEWS = 5
ADVISED_VIEWS = 10

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraCalibration:
    """The intrinsics found, and how well they fit.

    Attributes:
        camera_matrix: (3, 3) float64.
        distortion: (5,) float64, OpenCV's (k1, k2, p1, p2, k3).
        rms_px: true RMS reprojection error over all corners, pixels.
        view_rms_px: per view, the same over its corners.
        poses: per view (rvec (3,), tvec (3,)), board to camera.
        corners: total corners used.
    """

    camera_matrix: np.ndarray
    distortion: np.ndarray
    rms_px: float
    view_rms_px: tuple[float, ...]
    poses: tuple[tuple[np.ndarray, np.ndarray], ...]
    corners: int


def reprojection_errors(detection: Detection, rvec, tvec, camera_matrix, distortion) -> np.ndarray:
    """(N,) pixel distance between each detected corner and its reprojection."""
    proj, _ = cv2.projectPoints(detection.object_points, rvec, tvec, camera_matrix, distortion)
    return np.linalg.norm(proj.reshape(-1, 2) - detection.image_points, axis=1)


def calibrate_camera(detections: list[Detection], image_size: tuple[int, int], *,
                     where: str = "camera/") -> CameraCalibration:
    """Intrinsics from the board detections of ``MIN_VIEWS`` or more views.

    Args:
        detections: one per usable view.
        image_size: (width, height) pixels.
        where: the captures folder named in errors.

    Raises:
        InputError: fewer than MIN_VIEWS usable views, or the solver fails (naming ``where``).
    """
    if len(detections) < MIN_VIEWS:
        raise InputError(f"only {len(detections)} usable board view(s), at least {MIN_VIEWS} are "
                         "needed (see the views named as skipped above)", path=where)
    if len(detections) < ADVISED_VIEWS:
        log.warning("%s: %d usable board views; %d or more, tilted and reaching the image corners, "
                    "constrain the distortion better", where, len(detections), ADVISED_VIEWS)
    obj = [d.object_points.astype(np.float32) for d in detections]
    img = [d.image_points.astype(np.float32).reshape(-1, 1, 2) for d in detections]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    try:
        _, k, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, tuple(int(s) for s in image_size),
                                                       None, None, criteria=crit)
    except cv2.error as exc:
        raise InputError(f"camera calibration failed ({exc.err or exc})", path=where) from None
    dist = dist.reshape(-1)
    if not (np.isfinite(k).all() and np.isfinite(dist).all()):
        raise InputError("camera calibration did not converge (too few or too similar views)", path=where)
    errors = [reprojection_errors(d, r, t, k, dist) for d, r, t in zip(detections, rvecs, tvecs)]
    allerr = np.concatenate(errors)
    return CameraCalibration(
        camera_matrix=k, distortion=dist, rms_px=float(np.sqrt(np.mean(allerr ** 2))),
        view_rms_px=tuple(float(np.sqrt(np.mean(e ** 2))) for e in errors),
        poses=tuple((r.reshape(3), t.reshape(3)) for r, t in zip(rvecs, tvecs)),
        corners=int(allerr.size))


def camera_with_intrinsics(detections: list[Detection], camera_matrix, distortion) -> CameraCalibration:
    """A :class:`CameraCalibration` for intrinsics known beforehand (an earlier calibration, or
    another program's): each view's pose by :func:`board_pose`, and the reprojection errors they
    leave, so that known intrinsics are judged on the same views and by the same RMS as fitted ones.

    Args:
        detections: one per usable view.
        camera_matrix: (3, 3) pixels.
        distortion: (5,) OpenCV's (k1, k2, p1, p2, k3).
    """
    k = np.asarray(camera_matrix, np.float64).reshape(3, 3)
    dist = np.asarray(distortion, np.float64).reshape(-1)
    poses, errors = [], []
    for det in detections:
        rot, t, _ = board_pose(det, k, dist)
        rvec = cv2.Rodrigues(rot)[0].reshape(3)
        poses.append((rvec, t))
        errors.append(reprojection_errors(det, rvec, t, k, dist))
    allerr = np.concatenate(errors)
    return CameraCalibration(
        camera_matrix=k, distortion=dist, rms_px=float(np.sqrt(np.mean(allerr ** 2))),
        view_rms_px=tuple(float(np.sqrt(np.mean(e ** 2))) for e in errors), poses=tuple(poses),
        corners=int(allerr.size))


def board_pose(detection: Detection, camera_matrix, distortion) -> tuple[np.ndarray, np.ndarray, float]:
    """(R (3, 3), t (3,), RMS px): the board's pose in the camera frame, X_cam = R X_board + t.

    ``solvePnP`` (iterative, Levenberg-Marquardt on the reprojection error) with the intrinsics
    found; a planar target has a unique pose from four or more corners.
    """
    ok, rvec, tvec = cv2.solvePnP(detection.object_points, detection.image_points, camera_matrix,
                                  distortion, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise ValueError("solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(detection.object_points, detection.image_points, camera_matrix,
                                      distortion, rvec, tvec)
    err = reprojection_errors(detection, rvec, tvec, camera_matrix, distortion)
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3), float(np.sqrt(np.mean(err ** 2)))
