"""Level images (seed paper "Point cloud plane visualization by using level image", eq. 1-6).

A level is the slab ``level_m - thickness_m/2 <= c < level_m + thickness_m/2`` of the scanning
axis c of the levelled points q = R(h, v) p (see :mod:`lvlgpu.levels.rotation`). Its points are
binned into square cells of size qD along the image axes

    scanning axis z -> image axes (y, x);  x -> (z, y);  y -> (z, x)

with the origin at the minimum of the slab's points along each image axis (eq. 1, 5), width
floor((max - min) / qD) + 1 (likewise height), cell index floor((coord - origin) / qD), row 0 at
the minimum. Cell (i, j) covers [origin + i qD, origin + (i + 1) qD). The depth image (eq. 4) is
the mean scanning coordinate per cell (NaN where empty); the colour image (eq. 6) the mean R, G, B
rounded half to even (alpha 0 where empty, 255 elsewhere).

Float policy: cell indices and sums are computed in float64 on every backend (jax inside
``jax.enable_x64``), so every backend puts each point in the same cell; images are float32.

Exact sums: a cell's depth is summed as integers, so that the sum does not depend on the order of
the additions (chunks, threads, a Dask cluster's reduction tree, a GPU's atomics all give the same
bits). Each point's scanning coordinate c is taken as ``q = round((c - level_m) * 2**bits)``, an
integer of at most 2**21 in magnitude (:func:`depth_bits`: 2**-bits is 2**-21 of the half
thickness, 10 nm for a 4 cm slab), so the float64 sum of up to 2**31 of them is exact; the depth is
``level_m + (sum q / count) * 2**-bits``. Colour sums are integers already (uint8).
"""

from __future__ import annotations

import math

import numpy as np

from lvlgpu.backend import Padded, get_backend
from lvlgpu.errors import InputError
from lvlgpu.levels.cells import (AXES, AXIS_INDEX, DEPTH_SUM_BITS, IMAGE_AXES, CellMeans,  # noqa: F401
                                 LevelImage, _bincount_packed_colors, _float32_bounds, _image_from_means,
                                 _levelled_column, depth_bits, depth_of_sums, quantise_depth)
from lvlgpu.levels.chunked import level_image_chunked
from lvlgpu.levels.rotation import _check_rotation, check_rotation_matrix, hv_of_matrix, rotation_matrix

def check_axis(axis) -> str:
    if axis not in AXIS_INDEX:
        raise InputError(f"must be x, y or z, got {axis!r}", key="axis")
    return axis


def _positive(value, key: str) -> float:
    try:
        val = float(value)
    except (TypeError, ValueError):
        raise InputError(f"must be a number, got {value!r}", key=key) from None
    if not (math.isfinite(val) and val > 0):
        raise InputError(f"must be a positive number, got {value!r}", key=key)
    return val


def scatter_mean(index, depth, colors=None, *, size: int, backend: str = "numpy",
                 device: str = "cpu") -> CellMeans:
    """Fused scatter-mean of depth and colour over cells: one vectorised kernel per backend.

    numpy: one np.bincount for the counts, one for the depth sums, and one for all colour
    channels packed exactly into one float64 weight (see ``_bincount_packed_colors``; two or
    three passes only if a cell holds more than 514 points). torch: a single ``index_add_`` of
    (N, 1 + 1 + 3) float64 columns. jax: a single jit-compiled ``segment_sum`` of the same
    columns in x64, on padded fixed shapes (:func:`_segment_sum_jax`).

    Args:
        index: (N,) int cell index of each point, 0 <= index < size (numpy or backend array).
        depth: (N,) scanning coordinate of each point, metres.
        colors: (N, 3) uint8 RGB, or None.
        size: number of cells S.
        backend, device: where to compute.

    Returns:
        CellMeans with host numpy arrays.
    """
    bk = get_backend(backend, device)
    size = int(size)
    if bk.name == "numpy":
        flat = np.asarray(index)
        if flat.dtype != np.intp:
            flat = flat.astype(np.intp)
        count = np.bincount(flat, minlength=size)
        with np.errstate(invalid="ignore", divide="ignore"):
            dmean = np.bincount(flat, weights=np.asarray(depth, np.float64), minlength=size) / count
            cmean = None
            if colors is not None:
                cols = np.asarray(colors)
                max_count = int(count.max()) if size else 0
                if cols.dtype == np.uint8:
                    sums = _bincount_packed_colors(flat, cols, size, max_count)
                else:
                    sums = np.stack([np.bincount(flat, weights=cols[:, c].astype(np.float64), minlength=size)
                                     for c in range(cols.shape[1])], axis=1)
                cmean = sums / count[:, None]
        return CellMeans(count.astype(np.int64), dmean, cmean)
    if bk.name == "jax":
        import jax

        with jax.enable_x64(True):
            return _scatter_mean_xp(bk, index, depth, colors, size)
    return _scatter_mean_xp(bk, index, depth, colors, size)


def _scatter_mean_xp(bk, index, depth, colors, size):
    xp = bk.xp
    idx = bk.asarray(index)
    d = bk.asarray(depth, np.float64)
    n = int(d.shape[0])
    cols = [xp.ones((n,), dtype=xp.float64, device=_dev(bk, d)), d]
    if colors is not None:
        c = xp.astype(bk.asarray(colors), xp.float64)
        cols += [c[:, k] for k in range(c.shape[1])]
    values = xp.stack(cols, axis=1)
    if bk.name == "jax":
        sums = _segment_sum_jax(bk, values, xp.astype(idx, xp.int64), size)
    else:
        sums = bk.to_numpy(bk.block(bk.scatter_add(idx, values, size))).astype(np.float64)
    return _means_of_sums(sums, colors is not None)


def _means_of_sums(sums: np.ndarray, colored: bool) -> CellMeans:
    """CellMeans of (S, 2 or 5) host sums of [1, depth, R, G, B] per cell."""
    count = sums[:, 0].astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = sums[:, 1:] / count[:, None]
    return CellMeans(count, means[:, 0], means[:, 1:] if colored else None)


def _segment_sum_jax(bk, values, index, size: int):
    """jit-compiled segment sums with fixed shapes (:func:`lvlgpu.levels.jax_slabs.segment_sum`:
    the rows and segments padded to size buckets on the host), so images of any size share a few
    compiled kernels instead of one per slab."""
    from lvlgpu.levels.jax_slabs import segment_sum

    return segment_sum(bk, bk.to_numpy(values), bk.to_numpy(index), size)


def _nonzero(bk, mask):
    if bk.name == "numpy":
        return np.flatnonzero(mask)
    return bk.xp.nonzero(mask)[0]


def _take(bk, arr, index):
    """arr[index] along the first axis. numpy: fancy indexing, which reads a strided view in
    place (np.take would first copy all of a non-contiguous input)."""
    if bk.name == "numpy":
        return arr[index]
    return bk.xp.take(arr, index, axis=0)


def _dev(bk, arr):
    if bk.name == "torch":
        return arr.device
    return None


def level_image(points, colors=None, *, axis: str, level_m: float, thickness_m: float, qd_m: float,
                rotation_deg=(0.0, 0.0), rotation=None, backend: str = "numpy",
                device: str = "cpu") -> LevelImage:
    """Rasterise one level of a cloud (eq. 1-6).

    Only the slab's points are converted to float64: without a rotation the slab is cut from the
    float32 (or float64) scanning coordinate itself, so a strided view of a file's records (the
    binary PLY fast path of ``lvlgpu levels``) is never copied whole. On numpy the points are
    taken in chunks on a thread pool (:mod:`lvlgpu.levels.chunked`), with images bit-identical
    to one whole-slab scatter-mean. For many levels of one cloud use :class:`LevelledCloud`,
    which levels the points once.

    Args:
        points: (N, 3) points, metres, input cloud coordinates (non-finite rows never fall in a
            slab).
        colors: (N, 3) uint8 RGB, or None (the colour image is then grey 128 where occupied).
        axis: scanning axis "x", "y" or "z" (of the levelled frame).
        level_m: slab centre, metres; the slab is level_m - t/2 <= c < level_m + t/2.
        thickness_m: slab thickness t, metres.
        qd_m: cell size qD, metres.
        rotation_deg: (h, v), degrees: the slab is cut from q = R(h, v) p.
        rotation: optional (3, 3) levelling rotation, q = R p (wins over ``rotation_deg``).
        backend, device: where the slab selection, binning and scatter-mean run.

    Returns:
        LevelImage (host numpy images). A slab without points gives a 0x0 image.

    Raises:
        InputError: bad shapes or option values (the message names the argument).
    """
    axis, level_m, thickness_m, qd_m, _ = _check_level_args(axis, level_m, thickness_m, qd_m, rotation_deg)
    frame = level_frame(rotation_deg, rotation)
    pts = points if not isinstance(points, (list, tuple)) else np.asarray(points)
    if len(pts.shape) != 2 or pts.shape[1] != 3:
        raise InputError(f"must have shape (N, 3), got {tuple(pts.shape)}", key="points")
    _check_colors(colors, pts.shape[0])
    bk = get_backend(backend, device)
    if bk.name == "numpy":  # in chunks on every core, never a copy of the whole cloud
        return level_image_chunked(pts, colors, axis=axis, level_m=level_m, thickness_m=thickness_m,
                                   qd_m=qd_m, frame=frame)
    if bk.name == "jax":  # the bucketed kernels: a few compiled programs for every slab and cloud
        return LevelledCloud(pts, colors, rotation_deg=rotation_deg, rotation=rotation, backend=backend,
                             device=device).image(axis=axis, level_m=level_m, thickness_m=thickness_m, qd_m=qd_m)
    with _x64(bk):
        keep, a, b, c = _select_slab(bk, pts, axis, level_m, thickness_m, frame[2])
        return _rasterise(bk, keep, a, b, c, colors, axis, level_m, thickness_m, qd_m, frame)


def level_frame(rotation_deg=(0.0, 0.0), rotation=None):
    """The levelling of an image: ((h, v), matrix or None, R or None for the identity).

    A 3x3 ``rotation`` that is exactly some R(h, v) is stored as (h, v) alone (level.json keeps
    the paper's form); otherwise it is kept as ``matrix``, with the nearest (h, v) beside it.
    """
    if rotation is None:
        rot = _check_rotation(rotation_deg)
        return rot, None, (None if rot == (0.0, 0.0) else rotation_matrix(*rot))
    r = check_rotation_matrix(rotation)
    hv, err_deg = hv_of_matrix(r)
    if err_deg < 1e-6:
        return hv, None, rotation_matrix(*hv)
    return hv, r, r


def _check_level_args(axis, level_m, thickness_m, qd_m, rotation_deg):
    axis = check_axis(axis)
    level_m = float(level_m)
    if not math.isfinite(level_m):
        raise InputError(f"must be finite, got {level_m!r}", key="level_m")
    return axis, level_m, _positive(thickness_m, "thickness_m"), _positive(qd_m, "qd_m"), \
        _check_rotation(rotation_deg)


def _check_colors(colors, n: int) -> None:
    if colors is not None and tuple(colors.shape) != (n, 3):
        raise InputError(f"must have shape ({n}, 3), got {tuple(colors.shape)}", key="colors")


class _x64:
    """Context: float64 enabled on jax (cell indices and sums are float64 on every backend)."""

    def __init__(self, bk):
        self._ctx = None
        if bk.name == "jax":
            import jax

            self._ctx = jax.enable_x64(True)

    def __enter__(self):
        if self._ctx is not None:
            self._ctx.__enter__()
        return self

    def __exit__(self, *exc):
        if self._ctx is not None:
            return self._ctx.__exit__(*exc)
        return False


def _select_slab(bk, pts, axis, level_m, thickness_m, r):
    """Indices (input order) and float64 image/scanning coordinates of the slab's points."""
    xp = bk.xp
    ia, ib = (AXIS_INDEX[a] for a in IMAGE_AXES[axis])
    ic = AXIS_INDEX[axis]
    p = bk.asarray(pts)
    lo, hi = level_m - thickness_m / 2.0, level_m + thickness_m / 2.0
    if r is not None:
        c = _levelled_column(xp, p, r, ic)
        keep = _nonzero(bk, (c >= lo) & (c < hi))
        sub = _take(bk, p, keep)
        return keep, _levelled_column(xp, sub, r, ia), _levelled_column(xp, sub, r, ib), _take(bk, c, keep)
    col = p[:, ic]
    if col.dtype == xp.float32:  # exact float32 thresholds: no float64 copy of the whole column
        t_lo, t_hi = _float32_bounds(lo, hi)
        keep = _nonzero(bk, (col >= bk.asarray(t_lo)) & (col < bk.asarray(t_hi)))
    else:
        c64 = xp.astype(col, xp.float64)
        keep = _nonzero(bk, (c64 >= lo) & (c64 < hi))
    sub = _take(bk, p, keep)  # one gather of the slab's rows
    return keep, xp.astype(sub[:, ia], xp.float64), xp.astype(sub[:, ib], xp.float64), \
        xp.astype(sub[:, ic], xp.float64)


def _rasterise(bk, keep, a, b, c, colors, axis, level_m, thickness_m, qd_m, frame) -> LevelImage:
    """Eq. 1-6 on the slab's points: origin, size, cell indices, fused scatter-mean, images."""
    xp = bk.xp
    rot, matrix = frame[0], frame[1]
    ok = xp.isfinite(a) & xp.isfinite(b)
    if not bool(xp.all(ok)):
        sub = _nonzero(bk, ok)
        keep, a, b, c = (_take(bk, x, sub) for x in (keep, a, b, c))
    n = int(keep.shape[0])
    if n == 0:
        return _empty_image(axis, level_m, thickness_m, qd_m, frame)
    ox, oy = float(xp.min(a)), float(xp.min(b))
    width = int(math.floor((float(xp.max(a)) - ox) / qd_m)) + 1
    height = int(math.floor((float(xp.max(b)) - oy) / qd_m)) + 1
    col = xp.astype(xp.floor((a - ox) / qd_m), xp.int64)
    row = xp.astype(xp.floor((b - oy) / qd_m), xp.int64)
    flat = row * width + col
    cols = None
    if colors is not None:
        cols = _take(bk, bk.asarray(colors), keep)
    bits = depth_bits(thickness_m)
    means = scatter_mean(flat, quantise_depth(xp, c, level_m, bits), cols, size=width * height,
                         backend=bk.name, device=bk.device)
    # the mean of exact integer sums: the same bits whatever the order the points were added in
    means = CellMeans(means.count, level_m + means.depth * (2.0 ** -bits), means.color)
    return _image_from_means(means, (height, width), axis, level_m, thickness_m, qd_m, (ox, oy), rot, n,
                             matrix)


def _empty_image(axis, level_m, thickness_m, qd_m, frame) -> LevelImage:
    """The 0x0 image of a slab without points."""
    return LevelImage(np.zeros((0, 0), np.float32), np.zeros((0, 0, 4), np.uint8), np.zeros((0, 0), np.int32),
                      axis, IMAGE_AXES[axis], level_m, thickness_m, qd_m, (0.0, 0.0), frame[0], 0, frame[1])


class LevelledCloud:
    """A cloud levelled once by R(h, v), for rasterising many of its levels.

    ``extract_planes`` rasterises 10-30 levels of one cloud; :func:`level_image` would level all
    N points for each. This computes each levelled coordinate once (float64, on the backend,
    lazily per axis) with the same formula as :func:`level_image`, so every image is identical
    to the one :func:`level_image` gives. A slab is then one compare-and-select pass over the
    cached coordinate (about 2 ns a point; cheaper than sorting each axis for fewer than ~50
    levels per axis) and a gather of the slab's points only.

    Args:
        points: (N, 3) metres, input cloud coordinates.
        colors: (N, 3) uint8 RGB, or None.
        rotation_deg: (h, v) of R(h, v), degrees.
        rotation: optional (3, 3) levelling rotation, q = R p (wins over ``rotation_deg``).
        backend, device: where the coordinates live and the images are binned.
    """

    def __init__(self, points, colors=None, *, rotation_deg=(0.0, 0.0), rotation=None, backend: str = "numpy",
                 device: str = "cpu"):
        pts = points if not isinstance(points, (list, tuple)) else np.asarray(points)
        if len(pts.shape) != 2 or pts.shape[1] != 3:
            raise InputError(f"must have shape (N, 3), got {tuple(pts.shape)}", key="points")
        _check_colors(colors, pts.shape[0])
        self._frame = level_frame(rotation_deg, rotation)
        self.rotation_deg = self._frame[0]
        self._bk = get_backend(backend, device)
        self._n = int(pts.shape[0])
        # jax: the rows padded with NaN to a size bucket (NaN is in no slab), so that clouds of
        # nearby sizes run the same compiled programs (lvlgpu.levels.jax_slabs)
        self._padded = self._bk.name == "jax"
        with _x64(self._bk):
            if self._padded:
                from lvlgpu.levels.jax_slabs import pad_rows

                self._points = pad_rows(self._bk, pts, np.nan).data
                self._colors = None if colors is None else pad_rows(self._bk, colors, 0)
            else:
                self._points = self._bk.asarray(pts)
                self._colors = None if colors is None else self._bk.asarray(colors)
        self._coords: dict[str, object] = {}

    def __len__(self) -> int:
        return self._n

    def coordinate(self, axis: str):
        """(N,) float64 levelled coordinate along ``axis`` (a backend array, cached); on jax a
        :class:`lvlgpu.backend.Padded` one (rows past N are NaN)."""
        axis = check_axis(axis)
        if axis not in self._coords:
            bk = self._bk
            with _x64(bk):
                if self._frame[2] is None:
                    col = bk.xp.astype(self._points[:, AXIS_INDEX[axis]], bk.xp.float64)
                else:
                    col = _levelled_column(bk.xp, self._points, self._frame[2], AXIS_INDEX[axis])
            self._coords[axis] = Padded(col, self._n) if self._padded else col
        return self._coords[axis]

    def slab_coordinate(self, axis: str, index):
        """The levelled coordinate along ``axis`` of the points ``index`` (backend int64): the
        cached column where there is one, else computed for those rows only (same formula, same
        values: a frame that scans one axis never levels all points along its image axes)."""
        axis = check_axis(axis)
        bk = self._bk
        with _x64(bk):
            if self._padded:  # jax: the slab's indices are host ones (see slab)
                return self._host_column(axis)[np.asarray(index)]
            if axis in self._coords or self._frame[2] is None:
                return _take(bk, self.coordinate(axis), index)
            return _levelled_column(bk.xp, _take(bk, self._points, index), self._frame[2], AXIS_INDEX[axis])

    def slab(self, axis: str, level_m: float, thickness_m: float):
        """Indices (input order, backend int64) of the points with level_m - t/2 <= c < level_m + t/2
        (on jax host numpy ones: a new shape per slab would compile every program anew; the
        slab's images there come from masks over the whole padded cloud)."""
        c = self.coordinate(axis)
        lo, hi = float(level_m) - thickness_m / 2.0, float(level_m) + thickness_m / 2.0
        with _x64(self._bk):
            if self._padded:
                from lvlgpu.levels.jax_slabs import slab_mask

                return np.flatnonzero(slab_mask(c, lo, hi))
            return _nonzero(self._bk, (c >= lo) & (c < hi))

    def _host_column(self, axis: str) -> np.ndarray:
        """(N,) float64 host copy of a levelled coordinate (jax: the slabs' rows are gathered on
        the host; the column is copied once per axis)."""
        key = ("host", axis)
        if key not in self._coords:
            self._coords[key] = self._bk.to_numpy(self.coordinate(axis))
        return self._coords[key]

    def image(self, *, axis: str, level_m: float, thickness_m: float, qd_m: float, slab=None) -> LevelImage:
        """The level image of one slab; identical to :func:`level_image` of the same cloud.

        Args:
            axis, level_m, thickness_m, qd_m: as for :func:`level_image`.
            slab: the slab's indices from :meth:`slab` when the caller has them already.
        """
        axis, level_m, thickness_m, qd_m, _ = _check_level_args(axis, level_m, thickness_m, qd_m,
                                                                self.rotation_deg)
        bk = self._bk
        if self._padded:  # the slab is the mask of its bounds (``slab`` would give these rows)
            return self._padded_image(axis, level_m, thickness_m, qd_m)
        keep = self.slab(axis, level_m, thickness_m) if slab is None else slab
        ia, ib = (a for a in IMAGE_AXES[axis])
        with _x64(bk):
            a = self.slab_coordinate(ia, keep)
            b = self.slab_coordinate(ib, keep)
            c = _take(bk, self.coordinate(axis), keep)
            return _rasterise(bk, keep, a, b, c, self._colors, axis, level_m, thickness_m, qd_m, self._frame)

    def _padded_image(self, axis: str, level_m: float, thickness_m: float, qd_m: float) -> LevelImage:
        """:meth:`image` on jax: the bucketed kernels of :mod:`lvlgpu.levels.jax_slabs` (the same
        formulas as :func:`_rasterise`, so the same image)."""
        from lvlgpu.levels.jax_slabs import slab_sums

        bk = self._bk
        ia, ib = IMAGE_AXES[axis]
        bits = depth_bits(thickness_m)
        lo, hi = level_m - thickness_m / 2.0, level_m + thickness_m / 2.0
        with _x64(bk):
            got = slab_sums(bk, self.coordinate(axis), self.coordinate(ia), self.coordinate(ib), self._colors,
                            lo=lo, hi=hi, level_m=level_m, qd_m=qd_m, bits=bits)
        if got is None:
            return _empty_image(axis, level_m, thickness_m, qd_m, self._frame)
        n, origin, shape, sums = got
        means = _means_of_sums(sums, self._colors is not None)
        means = CellMeans(means.count, level_m + means.depth * (2.0 ** -bits), means.color)
        return _image_from_means(means, shape, axis, level_m, thickness_m, qd_m, origin, self._frame[0], n,
                                 self._frame[1])
