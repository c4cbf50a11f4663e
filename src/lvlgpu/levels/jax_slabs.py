"""Slabs, level images and level histograms on jax with a few compiled programs.

jax compiles every operation, eager ones included, once per array shape. A cloud's slabs all
have their own number of points and its images their own number of cells, so the eager path
compiled some 300 small programs per cloud (15 of its 20 s on the box room's scan, 2 cores), and
again for the next cloud. Here a kernel sees only bucketed shapes (:func:`lvlgpu.backend.size_bucket`):
the cloud's rows padded with NaN, which no slab holds; a slab as a mask over them, never a gather
of its own rows; an image's cells and a histogram's bins rounded up to a power of two. So a new
slab, image or cloud mostly reuses programs compiled before. Every operation is the one the eager
path does (the same float64 formulas, integer sums), so images and histograms are bit-identical.

The kernels take backend arrays of the jax :class:`lvlgpu.backend.Backend` (padded columns:
:class:`lvlgpu.backend.Padded`) and run inside ``jax.enable_x64``; the small results (extents,
cell sums, masks) come back as host numpy.
"""

from __future__ import annotations

import functools

import numpy as np

from lvlgpu.backend import Padded, size_bucket

CELL_MINIMUM = 256  # the smallest cell bucket: tiny images share one program
BIN_MINIMUM = 256  # likewise the level histogram's bins


@functools.lru_cache(maxsize=None)
def _kernels():
    """The jit-compiled kernels (jax imported on first use only). A slab is a mask over the
    whole padded cloud (lo <= c < hi; NaN padding is in none), never a gather of its own rows:
    its kernels' shapes are the cloud's bucket and, for the cell sums, the image's."""
    import jax
    import jax.numpy as jnp

    def _in_slab(c, a, b, lo, hi):
        return (c >= lo) & (c < hi) & jnp.isfinite(a) & jnp.isfinite(b)

    def extent(c, a, b, lo, hi):
        ok = _in_slab(c, a, b, lo, hi)
        return (jnp.sum(ok, dtype=jnp.int64), jnp.min(jnp.where(ok, a, jnp.inf)), jnp.max(jnp.where(ok, a, -jnp.inf)),
                jnp.min(jnp.where(ok, b, jnp.inf)), jnp.max(jnp.where(ok, b, -jnp.inf)))

    def cell_sums(c, a, b, colors, lo, hi, ox, oy, qd, width, level, scale, segments):
        """(segments, 2 or 5) float64 sums per cell of [1, quantised depth, R, G, B]; rows
        outside the slab get an index past the segments, which segment_sum drops."""
        ok = _in_slab(c, a, b, lo, hi)
        col = jnp.floor((a - ox) / qd).astype(jnp.int64)
        row = jnp.floor((b - oy) / qd).astype(jnp.int64)
        flat = jnp.where(ok, row * width + col, segments)
        values = [jnp.ones(c.shape, jnp.float64), jnp.round((c - level) * scale)]
        if colors is not None:
            values += [colors[:, k].astype(jnp.float64) for k in range(colors.shape[1])]
        return jax.ops.segment_sum(jnp.stack(values, axis=1), flat, num_segments=segments)

    def mask(c, lo, hi):
        return (c >= lo) & (c < hi)

    def finite_extent(c):
        ok = jnp.isfinite(c)
        return jnp.sum(ok, dtype=jnp.int64), jnp.min(jnp.where(ok, c, jnp.inf)), jnp.max(jnp.where(ok, c, -jnp.inf))

    def bins(c, anchor, step, first, n_bins, edges, scale, segments):
        """Counts and exact fixed-point sums per level bin (scanning.bin_sums' formulas); the
        non-finite rows are dropped (an index past the segments)."""
        ok = jnp.isfinite(c)
        idx = jnp.clip(jnp.floor((c - anchor) / step).astype(jnp.int64) - first, 0, n_bins - 1)
        q = jnp.round((c - jnp.take(edges, idx)) * scale)
        idx = jnp.where(ok, idx, segments)
        return (jax.ops.segment_sum(jnp.ones(c.shape, jnp.int64), idx, num_segments=segments),
                jax.ops.segment_sum(q, idx, num_segments=segments))

    def segment_sum(values, index, segments):
        return jax.ops.segment_sum(values, index, num_segments=segments)

    return {
        "mask": jax.jit(mask),
        "extent": jax.jit(extent),
        "cell_sums": jax.jit(cell_sums, static_argnames=("segments",)),
        "finite_extent": jax.jit(finite_extent),
        "bins": jax.jit(bins, static_argnames=("segments",)),
        "segment_sum": jax.jit(segment_sum, static_argnames=("segments",)),
    }


def pad_rows(bk, array, fill) -> Padded:
    """``array`` (host or backend, (N, ...)) on the device, padded with ``fill`` to N's bucket."""
    host = np.asarray(array)
    n = int(host.shape[0])
    out = np.full((size_bucket(n),) + host.shape[1:], fill, dtype=host.dtype)
    out[:n] = host
    return Padded(bk.asarray(out), n)


def slab_mask(c: Padded, lo: float, hi: float) -> np.ndarray:
    """(N,) bool host mask of the rows of a padded column with lo <= c < hi."""
    return np.asarray(_kernels()["mask"](c.data, lo, hi))[:c.n]


def cell_bucket(cells: int) -> int:
    """The cell sums' segments for an image of ``cells`` cells: powers of two (a cloud's images
    span a few octaves; zeroing spare segments costs next to nothing)."""
    return size_bucket(cells, CELL_MINIMUM, per_octave=1)


def slab_sums(bk, c: Padded, a: Padded, b: Padded, colors, *, lo: float, hi: float, level_m: float, qd_m: float,
              bits: int):
    """The level image of the slab lo <= c < hi: (points, (ox, oy), (height, width), sums
    (cells, 2 or 5) float64 host array of [count, quantised depth, R, G, B] per cell), or None
    where no point of the slab has finite image coordinates (a, b; rows with non-finite ones
    leave the slab, as on numpy). c, a, b are padded columns of the whole cloud, ``colors`` a
    padded (N, 3) uint8 array or None; the image's raster is eq. 1's, as :func:`_rasterise`'s."""
    import math

    k = _kernels()
    n, a0, a1, b0, b1 = (v.item() for v in k["extent"](c.data, a.data, b.data, lo, hi))
    if n == 0:
        return None
    ox, oy = float(a0), float(b0)
    width = int(math.floor((float(a1) - ox) / qd_m)) + 1
    height = int(math.floor((float(b1) - oy) / qd_m)) + 1
    size = width * height
    sums = k["cell_sums"](c.data, a.data, b.data, None if colors is None else colors.data, lo, hi, ox, oy, qd_m,
                          width, level_m, 2.0 ** bits, segments=cell_bucket(size))
    return int(n), (ox, oy), (height, width), np.asarray(sums, np.float64)[:size]


def histogram(bk, column: Padded, step_m: float, bins_of):
    """(finite points, counts (L,) int64, sums_q (L,) float64, (anchor, first, n_bins, edges,
    bits)) of a padded column's level histogram; ``bins_of(lo, hi)`` gives the bins
    (:func:`lvlgpu.levels.scanning.histogram_bins`). None where no value is finite."""
    k = _kernels()
    n, lo, hi = (v.item() for v in k["finite_extent"](column.data))
    if n == 0:
        return None
    anchor, first, n_bins, edges, bits = spec = bins_of(float(lo), float(hi))
    segments = size_bucket(n_bins + 1, BIN_MINIMUM, per_octave=1)
    padded_edges = np.zeros(segments + 1, np.float64)
    padded_edges[:len(edges)] = edges
    counts, sums = k["bins"](column.data, anchor, step_m, first, n_bins, bk.asarray(padded_edges),
                             2.0 ** bits, segments=segments)
    return int(n), np.asarray(counts, np.int64)[:n_bins], np.asarray(sums, np.float64)[:n_bins], spec


def segment_sum(bk, values: np.ndarray, index: np.ndarray, size: int) -> np.ndarray:
    """(size, C) float64 host sums of host (n, C) ``values`` by ``index``: rows and segments
    padded on the host (padding dropped: an index past the segments), one compiled program per
    pair of buckets."""
    values = np.asarray(values, np.float64)
    n = len(values)
    rows, segments = size_bucket(n), cell_bucket(size)
    v = np.zeros((rows,) + values.shape[1:], np.float64)
    v[:n] = values
    idx = np.full(rows, segments, np.int64)
    idx[:n] = np.asarray(index)
    out = _kernels()["segment_sum"](bk.asarray(v), bk.asarray(idx), segments=segments)
    return np.asarray(out, np.float64)[:size]
