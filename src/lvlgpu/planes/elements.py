"""Elements of a level image: connected components, their boundaries and their properties.

An element (level-image paper, section 3) is an 8-connected component of occupied cells. Masks
are ``(H, W)`` bool, True = occupied; labels are ``(H, W)`` int32 with 0 = background and
consecutive ids 1..n. Background (holes) is 4-connected, the dual of the 8-connected foreground.

Thin strips that perpendicular surfaces leave where they cross a slab (a floor crossing a wall's
slab is a 1-cell line along the wall's foot) are removed before measuring with a morphological
opening by a ``min_width_px`` square (:func:`remove_thin_parts`), so a door notch is not closed
into a hole and no strip adds area. Measurements use float64 (sums over many points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from lvlgpu.errors import InputError


def _check_mask(mask, name: str = "mask") -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise InputError(f"must be a 2-D array, got shape {mask.shape}", key=name)
    return mask.astype(bool, copy=False)


def label_elements(mask) -> tuple[np.ndarray, int]:
    """Label the 8-connected elements of a mask.

    Args:
        mask: (H, W) bool, True = occupied cell.

    Returns:
        labels: (H, W) int32, 0 = background, elements numbered 1..n in raster order of their
            first cell.
        n: the number of elements.
    """
    mask = _check_mask(mask)
    if mask.size == 0:
        return np.zeros(mask.shape, np.int32), 0
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    return labels.astype(np.int32, copy=False), int(n - 1)


def eq7_boundary(mask) -> np.ndarray:
    """The paper's eq. 7 boundary: the element minus its erosion by a 3-px disk.

    Args:
        mask: (H, W) bool.

    Returns:
        (H, W) bool, True on cells of the mask with a 4-neighbour outside it (the image border
        counts as outside).
    """
    mask = _check_mask(mask)
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    eroded = cv2.erode(mask.astype(np.uint8), disk, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return mask & ~eroded.astype(bool)


def remove_thin_parts(mask, *, min_width_px: int = 2) -> np.ndarray:
    """Remove parts narrower than ``min_width_px`` cells (morphological opening by a square).

    A cell survives when some ``min_width_px`` x ``min_width_px`` block of occupied cells covers
    it, so 1-cell-wide lines (the paper's "1-px parts", strips of perpendicular surfaces) vanish
    while 2-D regions keep their cells, square corners included.

    Args:
        mask: (H, W) bool.
        min_width_px: the narrowest part kept, in cells; 1 keeps everything.

    Returns:
        (H, W) bool, a subset of ``mask``.
    """
    mask = _check_mask(mask)
    if isinstance(min_width_px, bool) or not isinstance(min_width_px, (int, np.integer)) or min_width_px < 1:
        raise InputError(f"must be a whole number >= 1, got {min_width_px!r}", key="min_width_px")
    if min_width_px == 1 or mask.size == 0:
        return mask.copy()
    k = np.ones((min_width_px, min_width_px), np.uint8)
    # explicit anchors: erode marks each block's top-left cell, dilate spreads it back over the block
    # (OpenCV centres even kernels, which would shift the result by a cell)
    blocks = cv2.erode(mask.astype(np.uint8), k, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT,
                       borderValue=0)
    opened = cv2.dilate(blocks, k, anchor=(min_width_px - 1, min_width_px - 1),
                        borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return opened.astype(bool) & mask


def coverage_mask(count, *, min_fraction: float = 0.5, window_px: int = 5, min_count: float = 8.0) -> np.ndarray:
    """Occupied cells that a surface covers at least ``min_fraction`` of.

    A cell on an element's outline is cut by the outline and holds fewer points than its fully
    covered neighbours. An outline cell (one with a 4-neighbour empty, :func:`eq7_boundary`) is
    kept when its count is at least ``min_fraction`` times the mean count of the occupied cells in
    the ``window_px`` square around it; interior cells are always kept. This which keeps cells more than
    about half covered and so removes the bias of counting every touched cell (up to a half-cell
    band round the outline). Where that local mean is below ``min_count`` points (sparse clouds,
    where counts are too noisy to tell), every occupied cell is kept.

    Args:
        count: (H, W) int points per cell.
        min_fraction: 0 keeps every occupied cell.
        window_px: odd window size, cells.
        min_count: local mean below which no cell is dropped.

    Returns:
        (H, W) bool.
    """
    count = np.asarray(count)
    if count.ndim != 2:
        raise InputError(f"must be a 2-D array, got shape {count.shape}", key="count")
    occ = count > 0
    if min_fraction <= 0 or count.size == 0:
        return occ
    c = count.astype(np.float64)
    k = (int(window_px), int(window_px))
    total = cv2.boxFilter(c, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    n = cv2.boxFilter(occ.astype(np.float64), -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    mean = total / np.maximum(n, 1.0)
    return occ & ((c >= min_fraction * mean) | (mean < min_count) | ~eq7_boundary(occ))


SCAN_GAP_STEP_DEG = 2.0  # LevelSettings.max_gap_m is set for lines this far apart (180 steps a turn)


def scan_max_gap_m(max_gap_m: float, frame) -> float:
    """The gap closing's limit on a rotary scan's cloud: ``max_gap_m`` scaled by the scan's own
    angular step over :data:`SCAN_GAP_STEP_DEG`, never below ``max_gap_m``.

    A scan's K frames are one full turn (``scan.steps``), so its lines are 360/K degrees apart and
    lie d * 2 pi / K apart on a wall d away, the gap the closing must bridge. The default 0.25 m
    bridges lines 2 degrees apart up to 7 m away; lines 4 degrees apart (the realistic device's 90
    steps) are 0.3-0.35 m apart on a room's far wall, and get 0.5 m: the same 7 m. K is read off
    the frames, max(frame) + 1 (a cloud keeps every frame that has a point).

    Args:
        max_gap_m: the settings' limit (0 keeps the closing off).
        frame: (N,) the points' frame numbers.
    """
    f = np.asarray(frame)
    if max_gap_m <= 0 or f.size == 0 or not np.issubdtype(f.dtype, np.integer):
        return max_gap_m
    steps = int(f.max()) + 1
    return max_gap_m * max(1.0, (360.0 / steps) / SCAN_GAP_STEP_DEG)


def scan_gap_px(mask, *, axis: int, max_gap_px: int, min_share: float = 0.2) -> int:
    """The regular gap between scan lines along one image axis, in cells (0: none).

    A rotary scanner samples a surface along lines a few centimetres apart; at a cell size below
    that spacing its level image is striped: occupied cells, then a short run of empty ones,
    repeatedly. Along ``axis`` this looks at every run of empty cells bounded by occupied cells
    on both sides; when runs of 1..``max_gap_px`` cells are at least ``min_share`` of all the
    steps between occupied cells, the gap is their 90th percentile. Dense clouds give 0, and
    holes and notches (runs longer than ``max_gap_px``) never count.

    Args:
        mask: (H, W) bool occupancy.
        axis: 0 measures down the columns (gaps between rows), 1 along the rows.
        max_gap_px: the longest run taken for a gap between lines.
        min_share: the share of short gaps among all steps that makes the image striped.

    Returns:
        The gap in cells, 0 <= gap <= max_gap_px.
    """
    occ = _check_mask(mask)
    if max_gap_px < 1 or not occ.any():
        return 0
    lines = occ.T if axis == 0 else occ
    line, pos = np.nonzero(lines)  # sorted by line, then position along it
    same = line[1:] == line[:-1]
    gaps = (pos[1:] - pos[:-1] - 1)[same]
    gaps = gaps[gaps <= max_gap_px]
    short = gaps[gaps >= 1]
    if gaps.size == 0 or short.size < min_share * gaps.size:
        return 0
    return int(np.ceil(np.percentile(short, 90)))


def close_scan_gaps(mask, *, max_gap_px: int, every_run: bool = False, frames=None,
                    line_cap_px: int = 0) -> np.ndarray:
    """Fill the gaps between the scan lines of a striped level image (see :func:`scan_gap_px`).

    Each image axis is closed (dilation then erosion) with a 1-D kernel one cell longer than the
    gap measured along it, so runs of up to that many empty cells between occupied cells fill and
    nothing grows outwards; a dense image comes back unchanged.

    ``every_run`` (a cloud known to be a rotary scan's, whose frames and rows say its stripes are
    scan lines): along a striped axis every run of empty cells between two occupied cells fills
    when it is at most ``max_gap_px`` long, whatever the measured gap. The measured gap (a 90th
    percentile) depends on where the lines fall in the grid, and the lines' spacing grows towards
    a wall's grazing end: the head moved 1 cm or turned 0.5 degrees changed such a wall's area by
    up to 21 %; by run length, up to 8 % (a line coming or going at a wall's end, or where the
    spacing crosses the limit, still moves it; a wall's ends are then moved onto the walls it
    meets, ``planes.extract.bound_walls``). It is not the default: on a striped cloud of
    unknown organisation (room_scan1.pcd's rings) it fills more than the lines' own gap, and a
    hole a rounding flip opens or closes then changes with the cloud's frame.

    ``frames`` (with ``every_run``: the scan frames of each cell's points, (lo, hi) (H, W) int,
    -1 where a cell holds none): a run between two cells whose lines are adjacent frames (k and
    k + 1) also fills up to ``line_cap_px``, whatever its length. Two neighbouring lines on one
    plane sampled the surface between them continuously (as organised-cloud meshing joins
    neighbouring rows), and which lines are neighbours does not change when the head moves a
    centimetre, while their spacing on a wall's grazing end grows past ``max_gap_px`` there
    (0.25-0.75 m): by run length alone the band beyond the last line within the limit came or
    went with a 1 cm move (3-13 % of a 6 m wall). Lines that are not neighbours (an object's
    shadow between them) keep the run-length limit.

    Args:
        mask: (H, W) bool occupancy.
        max_gap_px: the longest gap to fill, cells (0 disables).
        every_run: fill by each run's length (above), not up to the measured gap.
        frames: optional (lo, hi) per-cell frame range (above); only with ``every_run``.
        line_cap_px: the longest gap between neighbouring lines filled, cells.

    Returns:
        (H, W) bool.
    """
    occ = _check_mask(mask)
    out = occ.astype(np.uint8)
    if frames is not None:
        lo, hi = (np.array(f, np.int64) for f in frames)  # copies: the filled cells take frames
    for axis in (0, 1):
        if every_run and frames is not None:
            # no test for stripes: the frames say which runs lie between lines (a wall whose
            # lines are dense at one end and 0.3-0.6 m apart at its grazing end has too few
            # short runs to read as striped, and then had no gap closed at all)
            view = (lambda a: a.T) if axis == 0 else (lambda a: a)  # views: down the columns for axis 0
            _fill_runs_by_frames(view(out), view(lo), view(hi), max_gap_px=max_gap_px,
                                 line_cap_px=max(line_cap_px, max_gap_px))
            continue
        gap = scan_gap_px(occ, axis=axis, max_gap_px=max_gap_px)
        if gap == 0:
            continue
        if every_run:
            _fill_runs(out.T if axis == 0 else out, max_gap_px=max_gap_px)  # out.T: a view, down the columns
            continue
        shape = (1, gap + 1) if axis == 1 else (gap + 1, 1)  # cv2 kernels are (rows, cols)
        kernel = np.ones(shape, np.uint8)
        pad = gap + 1
        padded = cv2.copyMakeBorder(out, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
        closed = cv2.morphologyEx(padded, cv2.MORPH_CLOSE, kernel)
        out = closed[pad:-pad, pad:-pad]
    return out.astype(bool)


def close_runs(mask, *, max_gap_px: int) -> np.ndarray:
    """Every run of at most ``max_gap_px`` empty cells between two occupied cells filled, down
    the columns and then along the rows (whether or not the image is striped), (H, W) bool."""
    out = _check_mask(mask).astype(np.uint8)
    _fill_runs(out.T, max_gap_px=max_gap_px)
    _fill_runs(out, max_gap_px=max_gap_px)
    return out.astype(bool)


def _fill_runs(lines: np.ndarray, *, max_gap_px: int) -> None:
    """In place, along each row of ``lines`` ((n, L) uint8; a view is fine): fill each run of
    empty cells between two occupied cells that is at most ``max_gap_px`` long."""
    line, pos, step = _gaps(lines)
    at = np.flatnonzero((step >= 1) & (step <= max_gap_px))
    lines[_run_cells(line[at], pos[at] + 1, step[at])] = 1


def _gaps(lines: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The occupied cells of ``lines`` (n, L) as (line, pos), sorted along each row, and for
    each cell but the last the empty cells to the next one on its row (-1 where it is the row's
    last)."""
    line, pos = np.nonzero(lines)  # sorted by row, then position along it
    step = np.where(line[1:] == line[:-1], pos[1:] - pos[:-1] - 1, -1)
    return line, pos, step


def _run_cells(r_line: np.ndarray, r_start: np.ndarray, r_len: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows, positions) of every cell of the runs (line, first cell, length)."""
    first = np.repeat(np.cumsum(r_len) - r_len, r_len)  # where each cell's run starts in the list
    return np.repeat(r_line, r_len), np.repeat(r_start, r_len) + np.arange(int(r_len.sum())) - first


def _fill_runs_by_frames(lines: np.ndarray, lo: np.ndarray, hi: np.ndarray, *, max_gap_px: int,
                         line_cap_px: int) -> None:
    """In place, along each row of ``lines`` ((n, L) uint8; views are fine): fill each run of
    empty cells between two occupied cells that is at most ``max_gap_px`` long, or at most
    ``line_cap_px`` long where the two cells' frames (``lo``/``hi`` (n, L) int, -1: none) are
    adjacent (one's lowest frame is the other's highest + 1). The filled cells take the frames of
    both ends (so the next axis sees them as part of those lines)."""
    line, pos, step = _gaps(lines)
    a, b = (line[:-1], pos[:-1]), (line[1:], pos[1:])
    lo_a, hi_a, lo_b, hi_b = lo[a], hi[a], lo[b], hi[b]
    known = (lo_a >= 0) & (lo_b >= 0)
    adjacent = known & ((lo_b == hi_a + 1) | (lo_a == hi_b + 1))
    at = np.flatnonzero((step >= 1) & ((step <= max_gap_px) | (adjacent & (step <= line_cap_px))))
    r_len = step[at]
    rr, cc = _run_cells(line[at], pos[at] + 1, r_len)
    lines[rr, cc] = 1
    both = np.repeat(known[at], r_len)
    lo[rr[both], cc[both]] = np.repeat(np.minimum(lo_a, lo_b)[at], r_len)[both]
    hi[rr[both], cc[both]] = np.repeat(np.maximum(hi_a, hi_b)[at], r_len)[both]


def bound_by_line(mask, edge, *, max_gap_px: int, fill_px: int | None = None, held=None) -> np.ndarray:
    """An element's end moved onto the line where a neighbouring plane cuts it (a room's corner).

    A rotary scan's element ends at its last scan line, which lies anywhere within one line
    spacing of the corner, so its area changes as lines come and go there; the corner itself does
    not move. The line runs across the columns: ``edge[c]`` is its row coordinate in column ``c``
    (cell edges at integers, row r spans [r, r + 1)). The element lies on the side of the line
    that holds most of its cells. In each column:

    - where the element reaches more than ``max_gap_px`` cells past the line, it continues beyond
      the neighbour (a T junction): the column is left as it is;
    - otherwise its cells past the line (their centres beyond it: the neighbour's own strip,
      which the gap closing joined) go, and the cells from its last one up to the line (those
      whose centres lie before it) fill where they are at most ``max_gap_px`` (the gap closing's
      own limit: the corner closes like one more scan line).

    Args:
        mask: (H, W) bool, one element's cells.
        edge: (W,) float row coordinate of the line in each column (may lie outside the image;
            cells outside it are not filled).
        max_gap_px: the widest gap filled, and the farthest the element may reach past the line
            and still end there, cells.
        fill_px: the widest gap filled where it differs from ``max_gap_px`` (a rotary scan's
            neighbouring-line cap: the wall's last line and the next, on the neighbour, are
            neighbouring frames, so the surface between them reaches the corner).
        held: with ``fill_px``, (H, W) bool the cells holding points: in each column the gap
            filled is at most twice the spacing of the element's last two lines there (the
            corner lies before the next line, whose spacing grows by far less than that between
            neighbours; a door between the last line and the corner is wider), and at least
            ``max_gap_px``.

    Returns:
        (H, W) bool, the element bounded by the line.
    """
    mask = _check_mask(mask)
    edge = np.asarray(edge, np.float64)
    if edge.shape != (mask.shape[1],):
        raise InputError(f"must have shape ({mask.shape[1]},), got {edge.shape}", key="edge")
    if not mask.any():
        return mask.copy()
    centre = np.arange(mask.shape[0], dtype=np.float64)[:, None] + 0.5
    beyond = centre - edge[None, :]  # > 0: past the line, on its high-row side
    if np.count_nonzero(mask & (beyond > 0)) > np.count_nonzero(mask & (beyond < 0)):
        beyond = -beyond  # the element lies on the high side: past the line is towards low rows
    past = beyond > 0
    deep = (mask & (beyond > max_gap_px)).any(axis=0)
    near = mask & ~past
    # the nearest near cell's distance to the line, in cells, per column (inf where none)
    last = np.where(near, -beyond, np.inf).min(axis=0)
    # cells between that cell and the line: centres within (0, last) cells before the line
    limit = np.full(mask.shape[1], float(max_gap_px if fill_px is None else fill_px))
    if fill_px is not None and held is not None:
        limit = np.minimum(limit, np.maximum(max_gap_px, 2.0 * _last_spacing(mask & held & ~past, -beyond)))
    fill = ~past & (-beyond < last[None, :]) & (np.ceil(last)[None, :] - 1 <= limit[None, :])
    out = np.where(deep[None, :], mask, (mask & ~past) | (fill & np.isfinite(last)[None, :]))
    return out


def _last_spacing(held: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(W,) per column, the distance (cells) from the held run nearest the line (``dist``: each
    cell's distance before it) to the next held cell beyond that run; 0 where there is none."""
    out = np.zeros(held.shape[1])
    for c in np.flatnonzero(held.any(axis=0)):
        d = np.sort(dist[held[:, c], c])
        breaks = np.flatnonzero(np.diff(d) > 1.5)  # the first empty cell after the nearest run
        if breaks.size:
            out[c] = d[breaks[0] + 1] - d[0]
    return out


def hole_labels(mask) -> tuple[np.ndarray, int]:
    """Label the interior holes of a mask: 4-connected background not reaching the image border.

    Args:
        mask: (H, W) bool (usually one element cropped to its bounding box).

    Returns:
        labels: (H, W) int32, 0 outside holes, holes numbered 1..n.
        n: the number of holes.
    """
    mask = _check_mask(mask)
    if mask.size == 0:
        return np.zeros(mask.shape, np.int32), 0
    # the padding joins all background that touches the image border into one component
    background = np.pad(~mask, 1, constant_values=True).astype(np.uint8)
    n, lab = cv2.connectedComponents(background, connectivity=4, ltype=cv2.CV_32S)
    border_label = lab[0, 0]
    lab = lab[1:-1, 1:-1]
    keep = (lab > 0) & (lab != border_label)
    ids = np.unique(lab[keep])
    remap = np.zeros(n, np.int32)
    remap[ids] = np.arange(1, ids.size + 1, dtype=np.int32)
    return np.where(keep, remap[lab], 0).astype(np.int32), int(ids.size)


def fill_holes(mask) -> np.ndarray:
    """The mask with its interior holes filled, (H, W) bool."""
    mask = _check_mask(mask)
    return mask | (hole_labels(mask)[0] > 0)


def fill_small_holes(mask, *, max_cells: int) -> np.ndarray:
    """The mask with interior holes of at most ``max_cells`` cells filled, (H, W) bool.

    Rows where a scan found no laser, or a few missing returns, leave pin-holes in an element
    that are not openings of the surface; windows and the footprints of objects are far larger.
    """
    mask = _check_mask(mask)
    if max_cells < 1:
        return mask
    labels, n = hole_labels(mask)
    if n == 0:
        return mask
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    small = sizes <= max_cells
    small[0] = False
    return mask | small[labels]


def cell_edge_count(mask) -> int:
    """Number of cell edges between the mask and the rest (outline plus holes), an integer."""
    mask = _check_mask(mask)
    m = np.pad(mask, 1).astype(np.int8)
    return int(np.count_nonzero(np.diff(m, axis=0)) + np.count_nonzero(np.diff(m, axis=1)))


@dataclass(frozen=True)
class Element:
    """One element of a level image, measured.

    Attributes:
        label: its id in the label image (1..n).
        bbox: (row0, col0, row1, col1), rows and columns [row0, row1) x [col0, col1).
        mask: (row1-row0, col1-col0) bool, the element's cells inside its bbox.
        cells: number of cells.
        area_m2: cells x qD^2.
        total_area_m2: with interior holes filled.
        perimeter_m: cell-edge length of the outline plus the holes.
        holes: number of interior holes.
        points: points in the element's cells (0 when no points were given).
        centroid_m: (3,) mean of those points (NaN without points).
        color: (3,) mean RGB, 0-255 floats (NaN without colours).
        normal: (3,) unit normal of the least-squares plane through the points (NaN with < 3).
        offset_m: plane offset, normal . x = offset_m.
        rms_m: rms distance of the points to that plane.
    """

    label: int
    bbox: tuple[int, int, int, int]
    mask: np.ndarray
    cells: int
    area_m2: float
    total_area_m2: float
    perimeter_m: float
    holes: int
    points: int = 0
    centroid_m: np.ndarray | None = None
    color: np.ndarray | None = None
    normal: np.ndarray | None = None
    offset_m: float = float("nan")
    rms_m: float = float("nan")

    def full_mask(self, shape: tuple[int, int]) -> np.ndarray:
        """The element's cells as an (H, W) bool mask of the whole image."""
        out = np.zeros(shape, bool)
        r0, c0, r1, c1 = self.bbox
        out[r0:r1, c0:c1] = self.mask
        return out


def _plane_fits(sums, n: np.ndarray):
    """Least-squares planes from per-element moment sums (float64).

    Args:
        sums: dict of (E,) arrays: x, y, z, xx, xy, xz, yy, yz, zz.
        n: (E,) point counts.

    Returns:
        centroid (E, 3), normal (E, 3), offset (E,), rms (E,); NaN where n < 3.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        nn = np.maximum(n, 1).astype(np.float64)
        c = np.stack([sums["x"], sums["y"], sums["z"]], 1) / nn[:, None]
        names = (("xx", "xy", "xz"), ("xy", "yy", "yz"), ("xz", "yz", "zz"))
        cov = np.empty((n.size, 3, 3))
        for a in range(3):
            for b in range(3):
                cov[:, a, b] = sums[names[a][b]] / nn - c[:, a] * c[:, b]
        w, v = np.linalg.eigh(cov)
        normal = v[:, :, 0]
        rms = np.sqrt(np.maximum(w[:, 0], 0.0))
        offset = np.einsum("ij,ij->i", normal, c)
    bad = n < 3
    normal[bad] = np.nan
    offset[bad] = np.nan
    rms[bad] = np.nan
    c[n < 1] = np.nan
    return c, normal, offset, rms


def measure_elements(labels, *, qd_m: float, point_cells=None, points=None, colors=None) -> list[Element]:
    """Measure every element of a label image.

    Args:
        labels: (H, W) int32 label image (0 = background, 1..n).
        qd_m: cell size qD in metres.
        point_cells: optional (N, 2) int (row, col) cell of each point; rows outside the image
            or on background are ignored.
        points: (N, 3) float points in the input cloud's coordinates, with ``point_cells``.
        colors: optional (N, 3) uint8 RGB of the points.

    Returns:
        One :class:`Element` per label, in label order.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise InputError(f"must be a 2-D label image, got shape {labels.shape}", key="labels")
    if not (qd_m > 0):
        raise InputError(f"must be > 0, got {qd_m!r}", key="qd_m")
    n = int(labels.max()) if labels.size else 0
    if n == 0:
        return []
    cell_area = qd_m * qd_m
    # bounding boxes of each label, vectorised
    rows, cols = np.nonzero(labels)
    lab = labels[rows, cols]
    r0 = np.full(n + 1, labels.shape[0]); c0 = np.full(n + 1, labels.shape[1])
    r1 = np.zeros(n + 1, int); c1 = np.zeros(n + 1, int)
    np.minimum.at(r0, lab, rows); np.minimum.at(c0, lab, cols)
    np.maximum.at(r1, lab, rows + 1); np.maximum.at(c1, lab, cols + 1)
    counts = np.bincount(lab, minlength=n + 1)

    per_point = None
    if point_cells is not None and points is not None:
        pc = np.asarray(point_cells)
        pts = np.asarray(points)
        if pc.ndim != 2 or pc.shape[1] != 2 or pts.shape != (pc.shape[0], 3):
            raise InputError(f"point_cells (N, 2) and points (N, 3) must match, got {pc.shape} and "
                             f"{pts.shape}", key="points")
        rows_, cols_ = pc[:, 0], pc[:, 1]
        inside = (rows_ >= 0) & (rows_ < labels.shape[0]) & (cols_ >= 0) & (cols_ < labels.shape[1])
        if inside.all():  # the slab's own image holds every point: no masked gather
            pl = labels[rows_, cols_].astype(np.int64)
        else:
            pl = np.zeros(pc.shape[0], np.int64)
            pl[inside] = labels[rows_[inside], cols_[inside]]
        sel = np.flatnonzero(pl > 0)
        # the points of labelled cells only, then float64 (the same values as converting first)
        pl, pts = pl[sel], pts[sel].astype(np.float64)
        np_ = np.bincount(pl, minlength=n + 1).astype(np.int64)
        # moments about a reference point keep float64 sums well-conditioned
        ref = pts.mean(axis=0) if pts.size else np.zeros(3)
        q = [np.ascontiguousarray(pts[:, i]) - ref[i] for i in range(3)]  # contiguous columns
        sums = {}
        for i, a in enumerate("xyz"):
            sums[a] = np.bincount(pl, weights=q[i], minlength=n + 1)
        for a, b in (("x", "x"), ("x", "y"), ("x", "z"), ("y", "y"), ("y", "z"), ("z", "z")):
            sums[a + b] = np.bincount(pl, weights=q["xyz".index(a)] * q["xyz".index(b)], minlength=n + 1)
        cent, normal, offset, rms = _plane_fits(sums, np_)
        cent = cent + ref
        offset = offset + normal @ ref
        col = np.full((n + 1, 3), np.nan)
        if colors is not None:
            cl = np.asarray(colors)[sel]  # bincount takes the weights as float64 itself
            with np.errstate(invalid="ignore", divide="ignore"):
                col = np.stack([np.bincount(pl, weights=cl[:, i], minlength=n + 1) for i in range(3)], 1)
                col = col / np_[:, None]
        per_point = (np_, cent, col, normal, offset, rms)

    out = []
    for k in range(1, n + 1):
        sub = labels[r0[k]:r1[k], c0[k]:c1[k]] == k
        filled = fill_holes(sub)
        extra = {}
        if per_point is not None:
            np_, cent, col, normal, offset, rms = per_point
            extra = dict(points=int(np_[k]), centroid_m=cent[k], color=col[k], normal=normal[k],
                         offset_m=float(offset[k]), rms_m=float(rms[k]))
        out.append(Element(
            label=k, bbox=(int(r0[k]), int(c0[k]), int(r1[k]), int(c1[k])), mask=sub,
            cells=int(counts[k]), area_m2=float(counts[k] * cell_area),
            total_area_m2=float(np.count_nonzero(filled) * cell_area),
            perimeter_m=float(cell_edge_count(sub) * qd_m), holes=hole_labels(sub)[1], **extra))
    return out


def filter_elements(elements, *, min_area_m2: float = 1.0, max_rms_m: float | None = None,
                    min_points: int = 0) -> list[Element]:
    """Keep the elements with area > ``min_area_m2`` (the paper: > 1 m^2 at qD = 5 cm).

    Args:
        elements: measured :class:`Element` objects.
        min_area_m2: keep area_m2 strictly above this.
        max_rms_m: if given, drop elements whose points lie farther than this (rms) from their
            plane.
        min_points: drop elements backed by fewer points.
    """
    if min_area_m2 < 0:
        raise InputError(f"must be >= 0, got {min_area_m2!r}", key="min_area_m2")
    kept = []
    for e in elements:
        if e.area_m2 <= min_area_m2 or e.points < min_points:
            continue
        if max_rms_m is not None and not (e.rms_m <= max_rms_m):
            continue
        kept.append(e)
    return kept


# ---------------------------------------------------------------------------------------------
# elements measured from per-cell moments (exact, so any chunking or reduction gives the same bits)

_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_PAIR_NAMES = ("xx", "xy", "xz", "yy", "yz", "zz")


@dataclass(frozen=True, eq=False)
class CellMoments:
    """Per-cell sums of a level image's points, for fitting its elements' planes.

    Each point p of cell s is taken relative to the cell's reference point ``centres[s]`` in fixed
    point, u = round((p - centres[s]) * 2**bits) (integers of at most 2**k, :func:`moment_bits`), so
    the sums of u and of the products u_a u_b are exact in float64: they do not depend on the order
    the points are added in (chunks, a cluster's reduction).

    Attributes:
        count: (S,) int64 points per cell (S = H x W, raster order).
        s1: (S, 3) float64 sums of u.
        s2: (S, 6) float64 sums of u_a u_b (xx, xy, xz, yy, yz, zz).
        color: (S, 3) float64 sums of RGB, or None.
        centres: (S, 3) float64 the cells' reference points in space (their centres on the level).
        bits: the fixed point's bits.
    """

    count: np.ndarray
    s1: np.ndarray
    s2: np.ndarray
    color: np.ndarray | None
    centres: np.ndarray
    bits: int


def moment_bits(points: int, bound_m: float) -> int:
    """Fixed-point bits for moments of ``points`` points each within ``bound_m`` of its cell's
    reference: |u| <= 2**k with points * 2**(2k) <= 2**53, so every sum of products is exact."""
    k = (53 - int(math.ceil(math.log2(int(points) + 1)))) // 2
    return int(k - math.ceil(math.log2(bound_m)))


def cell_moment_sums(points, flat, centres, bits: int, size: int):
    """(s1 (size, 3), s2 (size, 6)) exact moment sums of points (n, 3) in cells ``flat``."""
    u = np.asarray(points, np.float64) - centres[flat]
    u *= 2.0 ** bits
    np.round(u, out=u)
    s1 = np.stack([np.bincount(flat, weights=u[:, a], minlength=size) for a in range(3)], 1)
    s2 = np.stack([np.bincount(flat, weights=u[:, a] * u[:, b], minlength=size) for a, b in _PAIRS], 1)
    return s1, s2


def measure_elements_moments(labels, *, qd_m: float, moments: CellMoments) -> list[Element]:
    """:func:`measure_elements` with each element's points given by its cells' moments.

    The element's centroid, least-squares plane and rms follow from the sums over its cells
    (about the element's centroid, in float64, cells in raster order), the colour from the colour
    sums.

    Args:
        labels: (H, W) int32 label image.
        qd_m: cell size.
        moments: the image's :class:`CellMoments` (S = H x W cells).
    """
    elements = measure_elements(labels, qd_m=qd_m)
    if not elements:
        return elements
    labels = np.asarray(labels)
    n = int(labels.max())
    lab = labels.ravel()
    sel = np.flatnonzero((lab > 0) & (moments.count > 0))
    lab = lab[sel]
    cnt = moments.count[sel].astype(np.float64)
    scale = 2.0 ** -moments.bits
    m1 = moments.s1[sel] * scale  # exact: a power of two
    c = moments.centres[sel]
    np_ = np.bincount(lab, weights=cnt, minlength=n + 1).astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        ref = np.stack([np.bincount(lab, weights=cnt * c[:, a] + m1[:, a], minlength=n + 1) for a in range(3)], 1)
        ref = ref / np.maximum(np_, 1)[:, None]
    dc = c - ref[lab]  # each cell's reference from its element's centroid
    sums = {}
    for a, name in enumerate("xyz"):
        sums[name] = np.bincount(lab, weights=m1[:, a] + cnt * dc[:, a], minlength=n + 1)
    for (a, b), name, k in zip(_PAIRS, _PAIR_NAMES, range(6)):
        w = moments.s2[sel, k] * scale * scale + m1[:, a] * dc[:, b] + dc[:, a] * m1[:, b] + cnt * dc[:, a] * dc[:, b]
        sums[name] = np.bincount(lab, weights=w, minlength=n + 1)
    cent, normal, offset, rms = _plane_fits(sums, np_)
    cent = cent + ref
    offset = offset + np.einsum("ij,ij->i", normal, ref)
    col = np.full((n + 1, 3), np.nan)
    if moments.color is not None:
        with np.errstate(invalid="ignore", divide="ignore"):
            col = np.stack([np.bincount(lab, weights=moments.color[sel, i], minlength=n + 1) for i in range(3)], 1)
            col = col / np_[:, None]
    out = []
    for e in elements:
        k = e.label
        out.append(Element(e.label, e.bbox, e.mask, e.cells, e.area_m2, e.total_area_m2, e.perimeter_m, e.holes,
                           points=int(np_[k]), centroid_m=cent[k], color=col[k], normal=normal[k],
                           offset_m=float(offset[k]), rms_m=float(rms[k])))
    return out


def bending_deg(e: Element, moments: CellMoments, *, width_px: int) -> float:
    """How far an element's surface turns across it, degrees: a curved patch's normal turns
    (a bust's cheek, a cylinder's side), a plane's does not, whatever its noise.

    The mean point of each of its cells that holds points (from the level image's
    :class:`CellMoments`; ``width_px`` its width) is taken in the element's fitted plane frame,
    height h over (u, v), and fitted with a quadric h = a + b u + c v + d u^2 + e uv + f v^2,
    weighted by the cells' points. The bending is twice the largest deviation of the quadric's
    slope (b + 2 d u + e v, c + e u + 2 f v) from its mean over the cells, as an angle: for a
    cap of a sphere of radius R and width L, about L / R. Scale-free (an angle); the cells'
    noise enters the fit as noise of its slope only, which averages out over the cells."""
    r0, c0, _, _ = e.bbox
    rr, cc = np.nonzero(e.mask)
    flat = (rr + r0) * int(width_px) + (cc + c0)
    cnt = moments.count[flat]
    held = cnt > 0
    if np.count_nonzero(held) < 12:  # twice the quadric's six terms
        return 0.0
    flat, w = flat[held], cnt[held].astype(np.float64)
    d = moments.centres[flat] + moments.s1[flat] * (2.0 ** -moments.bits) / w[:, None] - np.asarray(e.centroid_m)
    n = np.asarray(e.normal, np.float64)
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    u, v, h = d @ a, d @ np.cross(n, a), d @ n
    size = max(float(np.ptp(u)), float(np.ptp(v)))
    if not size > 0:
        return 0.0
    u, v = u / size, v / size  # a well-conditioned fit; its slopes are per ``size``, below per metre
    design = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=1)
    sw = np.sqrt(w)
    (_, b, c, dd, ee, ff), *_ = np.linalg.lstsq(design * sw[:, None], h * sw, rcond=None)
    gu, gv = (b + 2.0 * dd * u + ee * v) / size, (c + ee * u + 2.0 * ff * v) / size
    dev = np.hypot(gu - np.average(gu, weights=w), gv - np.average(gv, weights=w))
    return float(np.degrees(2.0 * np.arctan(float(dev.max()))))
