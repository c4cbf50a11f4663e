"""The level image's data and its exact sums: :class:`LevelImage`, the per-cell means, the
fixed-point depths and the packed colour sums, and the levelled coordinate's formula.

Their own module (importing no other level module but rotation), so the level images import one
way: levels/image.py -> levels/chunked.py -> here (image.py keeps every name, imported from here).
See :mod:`lvlgpu.levels.image` for the contract (eq. 1-6, the float policy, the exact sums).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lvlgpu.levels.rotation import level_points, rotation_matrix

AXES = ("x", "y", "z")
AXIS_INDEX = {"x": 0, "y": 1, "z": 2}
IMAGE_AXES = {"z": ("y", "x"), "x": ("z", "y"), "y": ("z", "x")}


@dataclass(frozen=True, eq=False)
class LevelImage:
    """One level rasterised: depth, colour and count images plus the raster's placement.

    Attributes:
        depth: (H, W) float32 mean scanning coordinate (levelled frame, metres), NaN empty.
        color: (H, W, 4) uint8 RGBA, alpha 0 where empty.
        count: (H, W) int32 points per cell.
        axis: scanning axis, "x" | "y" | "z".
        image_axes: (image x, image y) axis names.
        level_m, thickness_m, qd_m: the slab centre, its thickness and the cell size, metres.
        origin_m: (o_x, o_y) minimum of the slab along (image x, image y), levelled frame.
        rotation_deg: (h, v) of R applied before levelling, degrees; (0, 0) when none. With
            ``matrix``, the nearest R(h, v) (for display; ``matrix`` is the levelling).
        points: number of points in the slab.
        matrix: the (3, 3) levelling rotation where R(h, v) cannot express it (a cloud whose up
            axis is not z, a plane in no wall family), else None.
    """

    depth: np.ndarray
    color: np.ndarray
    count: np.ndarray
    axis: str
    image_axes: tuple[str, str]
    level_m: float
    thickness_m: float
    qd_m: float
    origin_m: tuple[float, float]
    rotation_deg: tuple[float, float]
    points: int
    matrix: np.ndarray | None = None

    @property
    def height_px(self) -> int:
        return int(self.count.shape[0])

    @property
    def width_px(self) -> int:
        return int(self.count.shape[1])

    @property
    def occupancy(self) -> np.ndarray:
        """(H, W) bool, True where the cell holds at least one point."""
        return self.count > 0

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64 levelling rotation (q = R p): ``matrix`` or R(h, v)."""
        if self.matrix is not None:
            return np.asarray(self.matrix, np.float64)
        return rotation_matrix(*self.rotation_deg)

    def _levelled_to_space(self, img_x, img_y, c) -> np.ndarray:
        img_x, img_y, c = np.broadcast_arrays(np.asarray(img_x, np.float64), np.asarray(img_y, np.float64),
                                              np.asarray(c, np.float64))
        q = np.empty(img_x.shape + (3,), np.float64)
        q[..., AXIS_INDEX[self.image_axes[0]]] = img_x
        q[..., AXIS_INDEX[self.image_axes[1]]] = img_y
        q[..., AXIS_INDEX[self.axis]] = c
        if self.matrix is None and tuple(self.rotation_deg) == (0.0, 0.0):
            return q
        return q @ self.rotation  # p = R^T q, row-wise

    def cell_to_space(self, i_col, j_row, *, use_depth: bool = True) -> np.ndarray:
        """Centres of cells (i_col, j_row) in the input cloud's coordinates (R undone).

        Args:
            i_col, j_row: (N,) integer column and row indices (broadcastable).
            use_depth: scanning coordinate from the depth image where the cell is occupied
                (``level_m`` where empty); False: always ``level_m``.

        Returns:
            (N, 3) float64 points, metres.
        """
        i = np.asarray(i_col)
        j = np.asarray(j_row)
        x = self.origin_m[0] + (i + 0.5) * self.qd_m
        y = self.origin_m[1] + (j + 0.5) * self.qd_m
        c = np.full(np.broadcast_shapes(i.shape, j.shape), self.level_m, np.float64)
        if use_depth:
            inside = (i >= 0) & (i < self.width_px) & (j >= 0) & (j < self.height_px)
            ii, jj = np.broadcast_arrays(i, j)
            d = np.full(c.shape, np.nan)
            d[inside] = self.depth[jj[inside], ii[inside]]
            c = np.where(np.isfinite(d), d, c)
        return self._levelled_to_space(x, y, c)

    def cell_corner_to_space(self, x_img, y_img, *, level_m=None) -> np.ndarray:
        """Continuous image coordinates (cell edges at integers) to space, for polygons.

        Args:
            x_img, y_img: (N,) image coordinates; x_img = i is the left edge of column i.
            level_m: scanning coordinate (scalar or (N,)); default the level's centre.

        Returns:
            (N, 3) float64 points in the input cloud's coordinates, metres.
        """
        x = self.origin_m[0] + np.asarray(x_img, np.float64) * self.qd_m
        y = self.origin_m[1] + np.asarray(y_img, np.float64) * self.qd_m
        return self._levelled_to_space(x, y, self.level_m if level_m is None else level_m)

    def space_to_cell(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Cells holding ``points`` (input coordinates): (cols, rows) int64, possibly outside.

        Args:
            points: (N, 3) metres.

        Returns:
            cols, rows: (N,) int64 = floor((coord - origin) / qD) along (image x, image y); the
            caller checks 0 <= cols < width_px and 0 <= rows < height_px.
        """
        q = level_points(points, self.rotation_deg, rotation=self.matrix)
        a = q[:, AXIS_INDEX[self.image_axes[0]]]
        b = q[:, AXIS_INDEX[self.image_axes[1]]]
        return (np.floor((a - self.origin_m[0]) / self.qd_m).astype(np.int64),
                np.floor((b - self.origin_m[1]) / self.qd_m).astype(np.int64))

    def to_json(self) -> dict:
        """The level.json object (CONVENTIONS.md; "rotation" only where ``matrix`` is set)."""
        doc = {
            "axis": self.axis,
            "image_axes": list(self.image_axes),
            "level_m": float(self.level_m),
            "thickness_m": float(self.thickness_m),
            "qd_m": float(self.qd_m),
            "origin_m": [float(self.origin_m[0]), float(self.origin_m[1])],
            "width_px": self.width_px,
            "height_px": self.height_px,
            "rotation_deg": [float(self.rotation_deg[0]), float(self.rotation_deg[1])],
            "points": int(self.points),
        }
        if self.matrix is not None:
            doc["rotation"] = [[float(v) for v in row] for row in np.asarray(self.matrix)]
        return doc


DEPTH_SUM_BITS = 21  # |q| <= 2**21: float64 sums of 2**31 such integers are exact


def depth_bits(thickness_m: float) -> int:
    """Fixed-point bits of a slab's depth sums: (c - level_m) * 2**bits is at most 2**21 in
    magnitude for every c in the slab (|c - level_m| <= thickness_m / 2)."""
    return int(min(60, DEPTH_SUM_BITS - math.ceil(math.log2(thickness_m / 2.0))))


def quantise_depth(xp, c, level_m: float, bits: int):
    """The integers (as float64) whose sums give a slab's depth exactly, in any order."""
    return xp.round((c - level_m) * (2.0 ** bits))


def depth_of_sums(level_m: float, sum_q, count, bits: int) -> np.ndarray:
    """(count,) mean depth from the exact sums of :func:`quantise_depth`; NaN where empty."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return level_m + (np.asarray(sum_q, np.float64) / count) * (2.0 ** -bits)


@dataclass(frozen=True)
class CellMeans:
    """Result of :func:`scatter_mean` (host numpy arrays).

    Attributes:
        count: (S,) int64 points per cell.
        depth: (S,) float64 mean depth, NaN where empty.
        color: (S, 3) float64 mean colour, NaN where empty; None when no colours were given.
    """

    count: np.ndarray
    depth: np.ndarray
    color: np.ndarray | None


def _bincount_packed_colors(flat: np.ndarray, colors: np.ndarray, size: int, max_count: int) -> np.ndarray:
    """Per-cell sums of uint8 colour channels with as few np.bincount passes as exactness allows.

    A cell's channel sum is at most 255 * max_count < 2^b; float64 holds integers exactly up to
    2^53, so floor(53 / b) channels are packed into one weight (c0 + c1 2^b + c2 2^2b) and one
    bincount sums them all; the integer sums are unpacked exactly afterwards.
    """
    bits = max(1, (255 * max_count).bit_length())
    per_pass = max(1, 53 // bits)
    n_ch = colors.shape[1]
    out = np.empty((size, n_ch), np.float64)
    for c0 in range(0, n_ch, per_pass):  # at most 3 passes over the channels, never over points
        chans = range(c0, min(n_ch, c0 + per_pass))
        # Horner, in place: w = c0 + 2^b (c1 + 2^b c2), one float64 array and no temporaries
        w = colors[:, chans[-1]].astype(np.float64)
        for c in reversed(chans[:-1]):
            w *= float(1 << bits)
            w += colors[:, c]
        total = np.bincount(flat, weights=w, minlength=size).astype(np.int64)
        mask = (1 << bits) - 1
        for k, c in enumerate(chans):
            out[:, c] = (total >> (bits * k)) & mask
    return out


def _float32_bounds(lo: float, hi: float) -> tuple[np.float32, np.float32]:
    """float32 thresholds t_lo, t_hi with (c >= t_lo) == (c >= lo) and (c < t_hi) == (c < hi) for
    every float32 c: the smallest float32 at or above each bound (so no float64 copy is needed)."""
    out = []
    with np.errstate(over="ignore"):
        for bound in (lo, hi):
            t = np.float32(bound)
            if float(t) < bound:
                t = np.nextafter(t, np.float32(np.inf))
            out.append(t)
    return out[0], out[1]


def _levelled_column(xp, p, rmat: np.ndarray, k: int):
    """Levelled coordinate q_k = R[k] . p of (N, 3) points in float64, one fixed formula (the
    single-level path and :class:`LevelledCloud` give bit-identical values)."""
    row = [float(v) for v in rmat[k]]
    out = None
    for j in range(3):
        if row[j] == 0.0:
            continue
        col = p[:, j]
        # a float64 column is used as it is (astype would copy it; the product is the same)
        term = (col if col.dtype == xp.float64 else xp.astype(col, xp.float64)) * row[j]
        out = term if out is None else out + term
    if out is None:
        return xp.astype(p[:, k], xp.float64) * 0.0
    return out


def _image_from_means(means: CellMeans, shape, axis, level_m, thickness_m, qd_m, origin, rot, n,
                      matrix=None) -> LevelImage:
    """The depth, colour and count images (eq. 4, 6) of a level's per-cell means."""
    height, width = shape
    image_axes = IMAGE_AXES[axis]
    count = means.count.reshape(height, width)
    depth = means.depth.reshape(height, width).astype(np.float32)
    color = np.zeros((height, width, 4), np.uint8)
    occ = count > 0
    if means.color is not None:
        rgb = np.rint(np.nan_to_num(means.color)).clip(0, 255).astype(np.uint8).reshape(height, width, 3)
        color[..., :3] = np.where(occ[..., None], rgb, 0)
    else:
        color[..., :3] = np.where(occ[..., None], 128, 0).astype(np.uint8)
    color[..., 3] = np.where(occ, 255, 0).astype(np.uint8)
    return LevelImage(depth, color, count.astype(np.int32), axis, image_axes, level_m, thickness_m, qd_m,
                      origin, rot, n, matrix)
