"""Calibration boards: the ``--board`` spec, the board's own geometry, and its detection.

Specs (CONVENTIONS.md, "Calibration captures and `lvlgpu calibrate`"):

- ``chessboard:COLSxROWS:SQUARE_M``: COLS x ROWS *inner* corners (OpenCV's pattern size), square
  side in metres; found with ``cv2.findChessboardCornersSB`` (the sector-based detector: sub-pixel
  corners without a separate cornerSubPix pass, robust to blur and uneven light).
- ``charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT[:legacy]``: COLS x ROWS *squares*, as OpenCV's
  ``CharucoBoard`` and the board generators count them; DICT an ArUco dictionary
  (``DICT_4X4_50`` or ``4X4_50``); ``legacy`` for boards printed with OpenCV < 4.6 (or calib.io),
  whose pattern differs for an even number of rows (``CharucoBoard.setLegacyPattern``). Found with
  ``cv2.aruco.CharucoDetector`` (OpenCV >= 4.7; the older ``cv2.aruco.detectMarkers`` /
  ``interpolateCornersCharuco`` functions, which FabScan still calls, were removed then).

Board frame: x along the COLS direction, y along ROWS, z into the board (OpenCV's object points),
metres; the first inner corner at the origin for a chessboard, the board's outer corner for ChArUco.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.errors import InputError

FLAG = "--board"
_SIZE = re.compile(r"^(\d+)[xX](\d+)$")


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    Attributes:
        kind: "chessboard" or "charuco".
        cols, rows: inner corners (chessboard) or squares (ChArUco) along x and y.
        square_m: square side, metres.
        marker_m: ArUco marker side (ChArUco only), metres.
        dictionary: ArUco dictionary name, e.g. "DICT_4X4_50" (ChArUco only).
        legacy: the pre-4.6 ChArUco pattern.
    """

    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float | None = None
    dictionary: str | None = None
    legacy: bool = False

    @property
    def squares(self) -> tuple[int, int]:
        """Squares along x and y."""
        return (self.cols + 1, self.rows + 1) if self.kind == "chessboard" else (self.cols, self.rows)

    @property
    def corner_count(self) -> int:
        """Inner corners of the whole board."""
        sx, sy = self.squares
        return (sx - 1) * (sy - 1)

    def object_points(self) -> np.ndarray:
        """(N, 3) float64 board-frame inner corners, in detection order (ChArUco: by id)."""
        if self.kind == "charuco":
            return np.asarray(self.charuco_board().getChessboardCorners(), np.float64).reshape(-1, 3)
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2) * self.square_m
        return np.column_stack([grid, np.zeros(len(grid))]).astype(np.float64)

    def extent_m(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): the printed squares' area in the board frame, metres."""
        sx, sy = self.squares
        if self.kind == "chessboard":
            return (-self.square_m, -self.square_m, (sx - 1) * self.square_m, (sy - 1) * self.square_m)
        return (0.0, 0.0, sx * self.square_m, sy * self.square_m)

    def charuco_board(self):
        board = cv2.aruco.CharucoBoard(self.squares, self.square_m, self.marker_m,
                                       cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)))
        board.setLegacyPattern(self.legacy)
        return board

    def texture(self, px_per_square: int = 48) -> tuple[np.ndarray, float, tuple[float, float]]:
        """The printed board with a white margin of one square: (image (H, W) uint8, pixels per
        metre, board-frame (x, y) of the image's top-left corner, metres)."""
        sx, sy = self.squares
        p = int(px_per_square)
        if self.kind == "chessboard":
            ix, iy = np.meshgrid(np.arange(sx * p) // p, np.arange(sy * p) // p)
            squares = np.where((ix + iy) % 2 == 0, 0, 255).astype(np.uint8)
        else:
            squares = self.charuco_board().generateImage((sx * p, sy * p), marginSize=0, borderBits=1)
        img = np.full(((sy + 2) * p, (sx + 2) * p), 255, np.uint8)
        img[p:-p, p:-p] = squares
        x0, y0 = self.extent_m()[:2]
        return img, p / self.square_m, (x0 - self.square_m, y0 - self.square_m)


def parse_board(spec: str) -> BoardSpec:
    """Parse a ``--board`` spec (module docstring). InputError naming ``--board`` when it does not."""
    text = str(spec).strip()
    parts = text.split(":")
    kind = parts[0].lower()
    if kind == "chessboard":
        if len(parts) != 3:
            raise _bad(text, "chessboard:COLSxROWS:SQUARE_M")
        cols, rows = _size(parts[1], text)
        if min(cols, rows) < 2:
            raise InputError(f"a chessboard needs at least 2x2 inner corners, got {parts[1]!r}", key=FLAG)
        return BoardSpec("chessboard", cols, rows, _length(parts[2], text, "SQUARE_M"))
    if kind == "charuco":
        legacy = len(parts) == 6 and parts[5].lower() == "legacy"
        if len(parts) not in (5, 6) or (len(parts) == 6 and not legacy):
            raise _bad(text, "charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT[:legacy]")
        cols, rows = _size(parts[1], text)
        if min(cols, rows) < 3:
            raise InputError(f"a ChArUco board needs at least 3x3 squares, got {parts[1]!r}", key=FLAG)
        square = _length(parts[2], text, "SQUARE_M")
        marker = _length(parts[3], text, "MARKER_M")
        if marker >= square:
            raise InputError(f"MARKER_M must be smaller than SQUARE_M, got {marker:g} >= {square:g}",
                             key=FLAG)
        name = parts[4].upper()
        name = name if name.startswith("DICT_") else f"DICT_{name}"
        if not name.startswith("DICT_") or not isinstance(getattr(cv2.aruco, name, None), int):
            raise InputError(f"unknown ArUco dictionary {parts[4]!r} (e.g. DICT_4X4_50, 5X5_100)", key=FLAG)
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        if dictionary.bytesList.shape[0] < (cols * rows) // 2:
            raise InputError(f"{name} holds {dictionary.bytesList.shape[0]} markers, a {cols}x{rows} "
                             f"board needs {(cols * rows) // 2}", key=FLAG)
        return BoardSpec("charuco", cols, rows, square, marker, name, legacy)
    raise _bad(text, "chessboard:COLSxROWS:SQUARE_M or charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT")


def _bad(text: str, form: str) -> InputError:
    return InputError(f"cannot parse {text!r}; expected {form}", key=FLAG)


def _size(part: str, text: str) -> tuple[int, int]:
    m = _SIZE.match(part.strip())
    if not m:
        raise InputError(f"COLSxROWS must be like 9x6, got {part!r} in {text!r}", key=FLAG)
    return int(m.group(1)), int(m.group(2))


def _length(part: str, text: str, name: str) -> float:
    try:
        value = float(part)
    except ValueError:
        raise InputError(f"{name} must be a length in metres, got {part!r} in {text!r}", key=FLAG) from None
    if not (np.isfinite(value) and 0 < value < 10):
        raise InputError(f"{name} must be > 0 and < 10 metres, got {part!r}", key=FLAG)
    return value


@dataclass(frozen=True)
class Detection:
    """A board found in one image: image points and their board-frame object points.

    Attributes:
        image_points: (N, 2) float64 pixels.
        object_points: (N, 3) float64 board frame, metres.
    """

    image_points: np.ndarray
    object_points: np.ndarray


def detect_board(gray: np.ndarray, board: BoardSpec, *, min_corners: int = 6) -> Detection | None:
    """Find the board in a (H, W) uint8 grey image; None where it is not found.

    A chessboard is found whole or not at all; its corner order is made independent of the
    board's 180-degree symmetry (the first corner is the one nearer the image's top-left), so
    the poses of a fixed board agree from view to view. A ChArUco board may be partly visible:
    at least ``min_corners`` identified corners, not all on one line.
    """
    gray = np.ascontiguousarray(gray)
    if board.kind == "chessboard":
        corners = _find_chessboard(gray, (board.cols, board.rows))
        if corners is None:
            return None
        pts = refine_corners(gray, corners.reshape(-1, 2), board.cols, board.rows)
        if pts[0].sum() > pts[-1].sum():
            pts = pts[::-1].copy()
        if not grid_is_plausible(pts, board):
            return None
        return Detection(pts, board.object_points())
    cb = board.charuco_board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cb).detectBoard(gray)
    if ids is None or len(ids) < min_corners:
        return None
    ids = ids.reshape(-1)
    if cb.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return None
    obj = board.object_points()[ids]
    return Detection(corners.reshape(-1, 2).astype(np.float64), obj)


def _find_chessboard(gray: np.ndarray, size: tuple[int, int]) -> np.ndarray | None:
    """findChessboardCornersSB's corners, or None.

    The plain call first; where it fails, the exhaustive search on a contrast-equalised image
    (CLAHE): a dim laser view (the room dark so that the stripe does not clip; the Ciclop's real
    pattern views are 20 DN on black paper, 50 on white) is found only so. The exhaustive search
    is slow (seconds on 1280x960), so it runs only on a miss and, on large images, at half size
    (the corners are refined at full size afterwards).
    """
    found, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    if found:
        return corners
    if gray.std() < 2.0:  # nothing in the view at all
        return None
    half = max(gray.shape) > 1000
    small = cv2.resize(gray, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA) if half else gray
    boosted = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(small)
    for extra in (cv2.CALIB_CB_ACCURACY, 0):  # the detector is fickle on dim views: both
        found, corners = cv2.findChessboardCornersSB(
            boosted, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | extra)
        if found:
            return corners * 2.0 + 0.5 if half else corners
    return None


def board_images(rgb: np.ndarray, *, laser_color: str | None = None) -> list[np.ndarray]:
    """The grey images to look for the board in, best first: the grey view; its brightest
    channel (a dim view lit by a red laser's glow shows the board only in red); with the laser
    on (``laser_color``), each again with the stripe painted out (cv2.inpaint over the pixels
    where the laser's channel stands out), so that a stripe across the corners does not break
    the detection."""
    rgb = np.ascontiguousarray(rgb)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    channel = rgb[..., int(np.argmax(rgb.reshape(-1, 3).mean(axis=0)))]
    out = [grey] if channel.mean() < 1.5 * max(grey.mean(), 1.0) else [grey, np.ascontiguousarray(channel)]
    if laser_color is None:
        return out
    mask = stripe_mask(rgb, laser_color)
    if not mask.any():
        return out
    return [cv2.inpaint(g, mask, 3, cv2.INPAINT_TELEA) for g in out] + out


def clear_of_stripe(det: Detection, mask: np.ndarray, *, clearance_px: int = 4,
                    keep_at_least: float = 0.5) -> Detection:
    """The detection less its corners within ``clearance_px`` of the stripe mask: the stripe's
    light (and the paint-out under it) moves a corner's refinement by up to a pixel. All corners
    stay where fewer than ``keep_at_least`` of them would."""
    if not mask.any():
        return det
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * clearance_px + 1, 2 * clearance_px + 1))
    near = cv2.dilate(mask, kernel) > 0
    h, w = near.shape
    uv = np.clip(np.rint(det.image_points).astype(np.int64), 0, [w - 1, h - 1])
    keep = ~near[uv[:, 1], uv[:, 0]]
    if keep.sum() < max(6, keep_at_least * len(keep)):
        return det
    return Detection(det.image_points[keep], det.object_points[keep])


def stripe_mask(rgb: np.ndarray, laser_color: str, *, excess: float = 20.0, grow_px: int = 4) -> np.ndarray:
    """(H, W) uint8 mask (255) of the laser stripe and its glow, grown by ``grow_px``.

    The stripe is narrow: per row, the laser channel's white top-hat (the channel minus its
    horizontal opening, wider than the stripe) less the other channels' stands out by
    ``excess`` (a red-lit board is red all over, the stripe only where it is narrow); the
    clipped white core next to it counts too.
    """
    rgb = np.ascontiguousarray(rgb)
    li = {"red": 0, "green": 1}[laser_color]
    others = [c for c in range(3) if c != li]
    width = max(7, rgb.shape[1] // 40) | 1
    kernel_row = cv2.getStructuringElement(cv2.MORPH_RECT, (width, 1))
    def tophat(x):
        return cv2.morphologyEx(np.ascontiguousarray(x), cv2.MORPH_TOPHAT, kernel_row).astype(np.int16)
    score = tophat(rgb[..., li]) - tophat(np.maximum(rgb[..., others[0]], rgb[..., others[1]]))
    # the stripe is each row's strongest narrow structure; print edges and noise are weaker
    colour = (score > excess) & (score >= 0.4 * score.max(axis=1, keepdims=True))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1, 2 * grow_px + 1))
    near = cv2.dilate(colour.astype(np.uint8), kernel) > 0
    clipped = (rgb[..., li] >= 250) & near
    return cv2.dilate(((colour | clipped) * 255).astype(np.uint8), kernel)


def grid_is_plausible(image_points: np.ndarray, board: BoardSpec, *, tolerance: float = 0.25) -> bool:
    """The corners are one perspective view of the board: no corner lies farther than
    ``tolerance`` of the grid's smallest corner spacing from the homography through all of them.

    The exhaustive search can lock onto a wrong grid on dim views (a row of corners taken from the
    white margin's edge: corners 60 px off on the Ciclop's real views); lens distortion moves a
    corner off the homography by a few pixels only.
    """
    obj = board.object_points()[:, :2]
    h, _ = cv2.findHomography(obj, image_points, 0)
    if h is None:
        return False
    fit = cv2.perspectiveTransform(obj[None], h)[0]
    grid = image_points.reshape(board.rows, board.cols, 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
                  np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
    return bool(np.linalg.norm(fit - image_points, axis=1).max() <= tolerance * spacing)


SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-4)


def refine_corners(gray: np.ndarray, corners: np.ndarray, cols: int, rows: int) -> np.ndarray:
    """(N, 2) float64 chessboard corners refined by ``cv2.cornerSubPix``.

    findChessboardCornersSB's own sub-pixel corners are biased on small, foreshortened squares
    (up to 0.2 px RMS on our renders of a tilted board in an image corner, against 0.03-0.06 px
    after this pass). The window is kept inside the squares: 0.4 of the shortest corner spacing.
    """
    grid = np.asarray(corners, np.float32).reshape(rows, cols, 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
                  np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
    half = int(max(2, min(11, np.floor(0.4 * spacing))))
    refined = cv2.cornerSubPix(gray, grid.reshape(-1, 1, 2).copy(), (half, half), (-1, -1),
                               SUBPIX_CRITERIA)
    return refined.reshape(-1, 2).astype(np.float64)
