"""Levelling rotation R(h, v) and the search for it.

Convention (CONVENTIONS.md; the plane stage relies on it):

    q = R(h, v) p,   R(h, v) = R_x(v) @ R_z(h)

with R_z, R_x the usual right-handed rotation matrices,

    R_z(h) = [[cos h, -sin h, 0], [sin h, cos h, 0], [0, 0, 1]]
    R_x(v) = [[1, 0, 0], [0, cos v, -sin v], [0, sin v, cos v]]

p is a point of the input cloud, q the same point in the levelled frame, where the dominant
planes are perpendicular to the axes. Angles are degrees in files and in this module's
arguments named ``*_deg``; the kernels convert to radians once. A room sampled as
p' = R_z(yaw) R_x(tilt) p is levelled by [h, v] = [-yaw, -tilt]; because a box room looks the same
after a quarter turn, h is reported in (-45, 45].

The search scores histogram sharpness (the sum of squared bin counts, normalised) along x, y
and z of the levelled points, for a batch of candidate rotations at a time: rotations x points
in one vectorised pass on the chosen backend, on a random subsample of the points. It runs
coarse to fine: a full grid over h in (-45, 45] and v in [-max_tilt, max_tilt], then finer grids
around the best, with finer bins, down to ``tolerance_deg``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from lvlgpu.backend import finite_rows, get_backend
from lvlgpu.errors import InputError


def rotation_matrix(h_deg: float, v_deg: float) -> np.ndarray:
    """R(h, v) = R_x(v) @ R_z(h).

    Args:
        h_deg: horizontal rotation about z, degrees.
        v_deg: vertical rotation about x (applied after h), degrees.

    Returns:
        (3, 3) float64 rotation matrix; levelled points are q = R p.
    """
    h, v = math.radians(float(h_deg)), math.radians(float(v_deg))
    ch, sh, cv, sv = math.cos(h), math.sin(h), math.cos(v), math.sin(v)
    rz = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cv, -sv], [0.0, sv, cv]])
    return rx @ rz


def check_rotation_matrix(rotation, key: str = "rotation") -> np.ndarray:
    """A (3, 3) proper rotation (q = R p) as float64, re-orthonormalised where it is off by more
    than float64 rounding; InputError otherwise.

    Args:
        rotation: (3, 3) array-like; rows are the levelled axes in input coordinates.
        key: the argument's name in the error message.
    """
    try:
        r = np.asarray(rotation, np.float64)
    except (TypeError, ValueError):
        raise InputError(f"must be a 3x3 matrix of numbers, got {rotation!r}", key=key) from None
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise InputError(f"must be a finite 3x3 matrix, got shape {r.shape}", key=key)
    if np.abs(r @ r.T - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
        raise InputError("must be a rotation (orthonormal rows, determinant +1)", key=key)
    if np.abs(r @ r.T - np.eye(3)).max() <= 1e-12:
        return r  # as given (a level.json read back is the matrix that was written)
    u, _, vt = np.linalg.svd(r)  # the nearest rotation: rows orthonormal to float64 rounding
    return u @ vt


def hv_of_matrix(rotation) -> tuple[tuple[float, float], float]:
    """The nearest R(h, v) to a rotation and how far it is.

    R(h, v) = R_x(v) R_z(h) has rows (ch, -sh, 0), (cv sh, cv ch, -sv), (sv sh, sv ch, cv), so
    h = atan2(-R01, R00) and v = atan2(-R12, R22).

    Returns:
        ((h, v) in degrees, the angle of R(h, v) R^T in degrees).
    """
    r = np.asarray(rotation, np.float64)
    h = math.degrees(math.atan2(-r[0, 1], r[0, 0]))
    v = math.degrees(math.atan2(-r[1, 2], r[2, 2]))
    return (h, v), rotation_angle_deg(rotation_matrix(h, v) @ r.T)


def rotation_angle_deg(rotation) -> float:
    """The angle of a rotation matrix, degrees (0 for the identity)."""
    c = (float(np.trace(np.asarray(rotation, np.float64))) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def level_matrix(rotation_deg=(0.0, 0.0), rotation=None) -> np.ndarray | None:
    """The levelling matrix: ``rotation`` (3x3) where given, else R(h, v); None for the identity
    (no levelling: the input coordinates are used as they are)."""
    if rotation is not None:
        return check_rotation_matrix(rotation)
    h, v = _check_rotation(rotation_deg)
    if (h, v) == (0.0, 0.0):
        return None
    return rotation_matrix(h, v)


def _check_points(points, name: str = "points") -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"must have shape (N, 3), got {arr.shape}", key=name)
    return arr


def level_points(points, rotation_deg=(0.0, 0.0), *, rotation=None) -> np.ndarray:
    """Levelled points q = R p, R = R(h, v) or the 3x3 ``rotation`` where given.

    Args:
        points: (N, 3) points in metres, input cloud coordinates.
        rotation_deg: (h, v) in degrees.
        rotation: optional (3, 3) levelling matrix (wins over ``rotation_deg``).

    Returns:
        (N, 3) float64 levelled points (the input itself, as float64, without a rotation).
    """
    pts = _check_points(points)
    r = level_matrix(rotation_deg, rotation)
    if r is None:
        return pts.astype(np.float64, copy=False)
    return pts.astype(np.float64, copy=False) @ r.T


def _check_rotation(rotation_deg) -> tuple[float, float]:
    try:
        h, v = (float(a) for a in rotation_deg)
    except (TypeError, ValueError):
        raise InputError(f"must be two angles (h, v) in degrees, got {rotation_deg!r}",
                         key="rotation_deg") from None
    if not (math.isfinite(h) and math.isfinite(v)):
        raise InputError(f"angles must be finite, got {rotation_deg!r}", key="rotation_deg")
    return h, v


def wrap_h(h_deg: float) -> float:
    """The horizontal angle folded into (-45, 45] (a box room's quarter-turn symmetry)."""
    h = math.fmod(float(h_deg) + 45.0, 90.0)
    if h <= 0.0:
        h += 90.0
    return h - 45.0


@dataclass(frozen=True)
class RotationFamily:
    """One family of wall directions: the rotation that levels it and how sharp it is."""

    h_deg: float
    v_deg: float
    sharpness: float


@dataclass(frozen=True)
class RotationResult:
    """The levelling rotation found by :func:`find_rotation`.

    Attributes:
        h_deg, v_deg: the dominant family's rotation (degrees), h in (-45, 45].
        sharpness: its score (sum over x, y, z of sum(counts^2) / M^2 of the subsample).
        families: every family of wall directions found, the dominant first; several where the
            walls of the cloud run in more than one set of directions (h differs, v shared).
        step_deg: the grid step of the last refinement (the search's resolution).
    """

    h_deg: float
    v_deg: float
    sharpness: float
    families: list[RotationFamily] = field(default_factory=list)
    step_deg: float = 0.0

    @property
    def rotation_deg(self) -> tuple[float, float]:
        return (self.h_deg, self.v_deg)


def _rotation_rows(hs_deg, vs_deg, axes) -> np.ndarray:
    """(B, A, 3) float64 rows of R(h, v) = R_x(v) R_z(h) for the levelled ``axes``."""
    h = np.radians(np.asarray(hs_deg, np.float64))
    v = np.radians(np.asarray(vs_deg, np.float64))
    ch, sh, cv, sv = np.cos(h), np.sin(h), np.cos(v), np.sin(v)
    # rows of R = R_x(v) R_z(h): x' = (ch, -sh, 0); y' = cv (sh, ch, 0) - sv (0, 0, 1) ...
    return np.stack([
        np.stack([ch, -sh, np.zeros_like(h)], -1),
        np.stack([cv * sh, cv * ch, -sv], -1),
        np.stack([sv * sh, sv * ch, cv], -1),
    ], 1)[:, list(axes), :]


def _scores(bk, pts, hs_deg, vs_deg, *, bin_m: float, radius: float, axes=(0, 1, 2),
            chunk_elems: int = 6_000_000) -> np.ndarray:
    """Sharpness of the levelled histograms for each candidate rotation.

    Each distinct row of R is scored once: x' = (cos h, -sin h, 0) does not depend on v, so on a
    grid of (h, v) a third of the rows repeat. A row r is histogrammed as
    floor(r p / bin + radius / bin + 1), in bins 1 .. 2 radius / bin + 1 (|r p| <= radius).

    Args:
        bk: backend.
        pts: (M, 3) centred points on the backend, float32 (:class:`_Sample`).
        hs_deg, vs_deg: (B,) candidate angles, degrees.
        bin_m: histogram bin, metres.
        radius: bound on |p| of the centred points (all rotations fit in [-radius, radius]).
        axes: which levelled axes to score.

    Returns:
        (B, A) float64 scores: per axis of ``axes``, sum(counts^2) / M^2.
    """
    rows = _rotation_rows(hs_deg, vs_deg, axes)  # (B, A, 3)
    b, n_axes = rows.shape[0], rows.shape[1]
    uniq, inverse = np.unique(rows.reshape(-1, 3), axis=0, return_inverse=True)
    scores = direction_scores(bk, pts, uniq, bin_m=bin_m, radius=radius, chunk_elems=chunk_elems)
    return scores[inverse.reshape(-1)].reshape(b, n_axes)


def direction_scores(bk, pts, dirs: np.ndarray, *, bin_m: float, radius: float,
                     chunk_elems: int = 6_000_000) -> np.ndarray:
    """Sharpness sum(counts^2) / M^2 of the level histogram of centred points along each
    direction (B, 3) (see :func:`_scores` for the binning); (B,) float64."""
    n_bins = int(math.ceil(2.0 * radius / bin_m)) + 4
    scaled = (np.asarray(dirs) / bin_m).astype(np.float32)
    shift = np.float32(radius / bin_m + 1.0)
    if bk.name == "jax":
        sums = _row_scores_jax(bk, scaled, shift, pts, n_bins)
    else:
        sums = _row_scores_xp(bk, scaled, shift, pts, n_bins, chunk_elems)
    m = float(pts.n) if isinstance(pts, _Sample) else float(pts.shape[0])
    return sums / (m * m)


def _row_scores_xp(bk, scaled, shift, pts, n_bins: int, chunk_elems: int) -> np.ndarray:
    """sum(counts^2) per row on numpy / torch: chunks of rows x points, one bincount per chunk."""
    xp = bk.xp
    p_t = pts.points_t if isinstance(pts, _Sample) else xp.permute_dims(pts, (1, 0))  # (3, M)
    m = int(p_t.shape[1])
    per_chunk = max(1, chunk_elems // max(1, m))
    out = []
    for start in range(0, len(scaled), per_chunk):  # chunks of rotations bound memory, not a point loop
        r = bk.asarray(scaled[start:start + per_chunk])
        k = int(r.shape[0])
        q = r @ p_t  # (k, M) float32, in bins
        if bk.name == "numpy":
            q += shift
            idx = q.astype(np.intp)
            idx += (np.arange(k, dtype=np.intp) * n_bins)[:, None]
            counts = np.bincount(idx.reshape(-1), minlength=k * n_bins)
            out.append((counts.reshape(k, n_bins).astype(np.float64) ** 2).sum(axis=1))
            continue
        idx = xp.astype(q + float(shift), xp.int64)
        idx = idx + xp.reshape(xp.arange(k, dtype=xp.int64, device=idx.device) * n_bins, (k, 1))
        counts = xp.astype(bk.bincount(xp.reshape(idx, (-1,)), k * n_bins), xp.float64)
        counts = xp.reshape(counts, (k, n_bins))
        out.append(bk.to_numpy(xp.sum(counts * counts, axis=1)))
    return np.concatenate(out).astype(np.float64)


def _bucket(n: int, minimum: int) -> int:
    """The power of two at or above ``n`` (at least ``minimum``): padded sizes, few compiles."""
    return max(minimum, 1 << max(0, int(n) - 1).bit_length())


@functools.lru_cache(maxsize=None)
def _jax_score_kernel(rows: int, n_bins: int):
    """jit-compiled sum(counts^2) of ``rows`` rows over padded points (weight 0 = padding)."""
    import jax
    import jax.numpy as jnp

    def kernel(scaled, shift, p_t, weight):
        q = scaled @ p_t + shift  # (rows, M) in bins
        idx = jnp.clip(q.astype(jnp.int32), 0, n_bins - 1) + (jnp.arange(rows, dtype=jnp.int32) * n_bins)[:, None]
        w = jnp.broadcast_to(weight[None, :], q.shape)
        counts = jnp.zeros((rows * n_bins,), jnp.float32).at[idx.reshape(-1)].add(w.reshape(-1))
        counts = counts.reshape(rows, n_bins)
        return jnp.sum(counts * counts, axis=1)

    return jax.jit(kernel)


def _row_scores_jax(bk, scaled, shift, pts, n_bins: int) -> np.ndarray:
    """The jax path: fixed shapes (rows per call, padded points, bins rounded up to a power of
    two), so one compiled kernel serves every cloud of a size class; counts are float32 sums of
    0/1 weights, exact up to 2^24 points."""
    sample = pts if isinstance(pts, _Sample) else _Sample.of(bk, pts)
    m_pad = int(sample.points_t.shape[1])
    rows = max(8, _bucket(max(1, 4_000_000 // m_pad), 8) // 2)
    bins = _bucket(n_bins, 256)
    kernel = _jax_score_kernel(rows, bins)
    n = len(scaled)
    padded = np.zeros((-(-n // rows) * rows, 3), np.float32)
    padded[:n] = scaled
    out = []
    shift_dev = bk.asarray(np.float32(shift))
    for start in range(0, len(padded), rows):  # chunks of rotations, all the same shape
        out.append(kernel(bk.asarray(padded[start:start + rows]), shift_dev, sample.points_t, sample.weight))
    return np.concatenate([np.asarray(o, np.float64) for o in out])[:n]


@dataclass(frozen=True, eq=False)
class _Sample:
    """Centred points on the backend, transposed (3, M); on jax padded to a power of two with
    weight 0 on the padding (fixed shapes for the compiled kernel)."""

    points_t: object
    weight: object
    n: int

    @classmethod
    def of(cls, bk, pts_host: np.ndarray) -> "_Sample":
        pts_host = np.asarray(pts_host, np.float32)
        n = len(pts_host)
        if bk.name != "jax":
            return cls(bk.asarray(np.ascontiguousarray(pts_host.T)), None, n)
        m_pad = _bucket(n, 1024)
        p_t = np.zeros((3, m_pad), np.float32)
        p_t[:, :n] = pts_host.T
        w = np.zeros(m_pad, np.float32)
        w[:n] = 1.0
        return cls(bk.asarray(p_t), bk.asarray(w), n)

    def head(self, bk, k: int, host: np.ndarray) -> "_Sample":
        """The first ``k`` points (a fair subsample: the points are in random order)."""
        if k >= self.n:
            return self
        return _Sample.of(bk, host[:k])


def voxel_thin(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel (the first in input order): an even density.

    Scanners sample near surfaces far more densely than far ones; a dense patch would otherwise
    dominate the sharpness score whatever the rotation.

    Args:
        points: (N, 3) metres.
        voxel_m: voxel edge, metres.

    Returns:
        (M, 3) points, M <= N, in input order.
    """
    keys = np.floor((points - points.min(axis=0)) / voxel_m).astype(np.int64)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    n = len(flat)
    if n and int(flat.max()) < (1 << 62) // n:
        # one sort of (voxel, position) keys: the first of each voxel run is its first point
        # (np.unique(return_index=True) does the same with a slower stable argsort)
        order = np.arange(n, dtype=np.int64)
        keyed = np.sort(flat * n + order)
        vox = keyed // n
        start = np.empty(n, bool)
        start[0] = True
        np.not_equal(vox[1:], vox[:-1], out=start[1:])
        first = keyed[start] - vox[start] * n
    else:
        _, first = np.unique(flat, return_index=True)
    return points[np.sort(first)]


def _prepare(points, max_points: int, seed: int, bk, voxel_m: float | None):
    pts = _check_points(points)
    finite = finite_rows(pts)
    if not finite.all():
        pts = pts[finite]
    if len(pts) < 10:
        raise InputError(f"need at least 10 finite points, got {len(pts)}", key="points")
    if voxel_m is not None:
        pts = voxel_thin(pts, voxel_m)
    rng = np.random.default_rng(seed)  # a random order: any prefix is a fair subsample
    pts = pts[rng.permutation(len(pts))[:max_points]]
    pts = pts.astype(np.float64)
    centred = pts - pts.mean(axis=0)
    radius = float(np.sqrt((centred ** 2).sum(axis=1).max())) + 1e-6
    host = centred.astype(np.float32)
    return _Sample.of(bk, host), host, radius


def _grid(centre: float, half: float, step: float) -> np.ndarray:
    n = int(round(half / step))
    return centre + step * np.arange(-n, n + 1)


def _local_maxima_circular(s: np.ndarray) -> np.ndarray:
    left, right = np.roll(s, 1), np.roll(s, -1)
    return np.flatnonzero((s >= left) & (s > right))


def find_rotation(points, *, backend: str = "numpy", device: str = "cpu", max_tilt_deg: float = 10.0,
                  coarse_step_deg: float = 1.0, tolerance_deg: float = 0.05, bin_m: float = 0.05,
                  min_bin_m: float = 0.005, max_points: int = 50_000, coarse_points: int = 5_000,
                  family_ratio: float = 0.25, family_separation_deg: float = 5.0,
                  voxel_m: float | None = 0.05, seed: int = 0, unit_m: float = 1.0) -> RotationResult:
    """Find R(h, v) that makes the dominant planes perpendicular to the axes.

    Scale-free with ``unit_m`` (qD / 5 cm, as :func:`lvlgpu.levels.frame.find_frame`): the points
    are divided by it first, so ``bin_m``, ``min_bin_m`` and ``voxel_m`` (room-sized defaults)
    are in its units; a cloud shrunk by s with ``unit_m`` = s gives the same (h, v).

    Args:
        points: (N, 3) cloud, metres (non-finite rows are ignored).
        backend, device: array backend for the batched scoring.
        max_tilt_deg: v is searched in [-max_tilt_deg, max_tilt_deg].
        coarse_step_deg: step of the first, full grid.
        tolerance_deg: the refinement stops when the grid step is at most this (<= 0.1).
        bin_m: histogram bin of the coarse grid; each refinement halves it down to ``min_bin_m``.
        max_points: subsample size of the finest refinement; ``coarse_points`` for the coarse grid.
            Coarse to fine on the points too: the h profile and refinement k use the first
            ``coarse_points * 3**k`` points of the (random-order) subsample, at most ``max_points``.
        family_ratio: a secondary family of wall directions is kept when its sharpness above the
            median of the h profile is at least this fraction of the dominant family's.
        family_separation_deg: families closer than this in h are one family.
        voxel_m: thin the cloud to one point per voxel of this edge first (even density);
            None keeps every point.
        seed: seed of the subsample (the result is deterministic).
        unit_m: the length unit of the bins and the voxel, metres (> 0).

    Returns:
        RotationResult with the dominant (h, v), h in (-45, 45], and every family found.

    Raises:
        InputError: bad shape, too few points or bad options.
    """
    for name, val in (("max_tilt_deg", max_tilt_deg), ("coarse_step_deg", coarse_step_deg),
                      ("tolerance_deg", tolerance_deg), ("bin_m", bin_m), ("min_bin_m", min_bin_m)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise InputError(f"must be a positive number, got {val!r}", key=name)
    if max_tilt_deg >= 45:
        raise InputError("must be below 45 degrees", key="max_tilt_deg")
    if not (isinstance(unit_m, (int, float)) and math.isfinite(unit_m) and unit_m > 0):
        raise InputError(f"must be a positive number, got {unit_m!r}", key="unit_m")
    if unit_m != 1.0:  # the bins and the voxel are in units of unit_m
        points = np.asarray(points, np.float64) / float(unit_m)
    bk = get_backend(backend, device)
    pts, host, radius = _prepare(points, max_points, seed, bk, voxel_m)
    heads: dict[int, _Sample] = {}

    def sample(k: int) -> _Sample:  # the first k points, on the backend once per size
        k = min(k, pts.n)
        if k not in heads:
            heads[k] = pts.head(bk, k, host)
        return heads[k]

    coarse = sample(coarse_points)

    # coarse: the full grid of h in (-45, 45], v in [-max_tilt, max_tilt]
    # h over (-45, 45] plus a margin: near +-45 both quarter-turn twins compete, and only one
    # of them can take out a tilt with R_x(v)
    hs = np.arange(-47.0 + coarse_step_deg, 47.0 + 1e-9, coarse_step_deg)
    vs = _grid(0.0, max_tilt_deg, coarse_step_deg)
    hh, vv = np.meshgrid(hs, vs, indexing="ij")
    s = _scores(bk, coarse, hh.ravel(), vv.ravel(), bin_m=bin_m, radius=radius)
    h0, v0, _ = _pick(hh.ravel(), vv.ravel(), s)

    # families: local maxima of the wall-only (x, y) h profile at the best v
    prof_step = min(coarse_step_deg, 0.5)
    hp = np.arange(-45.0 + prof_step, 45.0 + 1e-9, prof_step)
    prof = _scores(bk, sample(4 * coarse_points), hp, np.full_like(hp, v0), bin_m=min(bin_m, 0.02), radius=radius,
                   axes=(0, 1)).sum(axis=1)
    peaks = _local_maxima_circular(prof)
    base = float(np.median(prof))
    top = float(prof.max()) - base
    cands = sorted((p for p in peaks if prof[p] - base >= family_ratio * top), key=lambda p: -prof[p])
    fam_h: list[float] = []
    for p in cands:
        hc = float(hp[p])
        if all(abs(wrap_h(hc - f)) >= family_separation_deg for f in fam_h):
            fam_h.append(hc)
    # the dominant family is the one the full (x, y, z) coarse grid chose
    fam_h = [h0] + [f for f in fam_h if abs(wrap_h(f - h0)) >= family_separation_deg]

    families = []
    final_step = coarse_step_deg
    for k, hf in enumerate(fam_h):
        h, v, score, final_step = _refine(bk, sample, coarse_points, hf, v0, coarse_step_deg, tolerance_deg, bin_m,
                                          min_bin_m, radius, max_tilt_deg, refine_v=(k == 0))
        if wrap_h(h) != h and k == 0:  # the twin in range: its v is about another axis, find it again
            h = wrap_h(h)
            vs = _grid(0.0, max_tilt_deg, coarse_step_deg)
            s = _scores(bk, sample(pts.n), np.full_like(vs, h), vs, bin_m=bin_m, radius=radius)
            _, v, _ = _pick(np.full_like(vs, h), vs, s)
            h, v, score, final_step = _refine(bk, sample, coarse_points, h, v, coarse_step_deg, tolerance_deg, bin_m,
                                              min_bin_m, radius, max_tilt_deg, refine_v=True, refine_h=False)
        if k == 0:
            v0 = v
        families.append(RotationFamily(wrap_h(h), v, score))
    dom = families[0]
    return RotationResult(dom.h_deg, dom.v_deg, dom.sharpness, families, final_step)


def _pick(hs: np.ndarray, vs: np.ndarray, s: np.ndarray) -> tuple[float, float, float]:
    """Choose (h, v) on a grid from per-axis scores s (B, 3).

    h aligns the walls: the best x + y sharpness over the grid. v then levels the floor and the
    walls v turns (y, z) at that h. Scoring z for h too would let a floor tilted about another
    axis than x (R(h, v) has two degrees of freedom, not three) pull h off the walls.
    """
    walls = s[:, 0] + s[:, 1]
    h = float(hs[int(np.argmax(walls))])
    at_h = np.flatnonzero(np.isclose(hs, h, rtol=0.0, atol=1e-9))
    k = int(at_h[np.argmax(s[at_h, 1] + s[at_h, 2])])
    return h, float(vs[k]), float(s[k].sum())


def _refine(bk, sample, n0, h, v, step, tol, bin_m, min_bin_m, radius, max_tilt, *, refine_v: bool,
            refine_h: bool = True):
    """Coarse-to-fine grids around (h, v): each covers +-1 old step with a third of it; bins halve
    and the points triple (``sample(n0 * 3**k)``) each time."""
    k = 0
    while True:
        k += 1
        step = step / 3.0
        bin_m = max(min_bin_m, bin_m / 2.0)
        hs = _grid(h, 3 * step, step) if refine_h else np.array([h])
        vs = _grid(v, 3 * step, step) if refine_v else np.array([v])
        vs = vs[np.abs(vs) <= max_tilt + 1e-9]
        hh, vv = np.meshgrid(hs, vs, indexing="ij")
        s = _scores(bk, sample(n0 * 3 ** k), hh.ravel(), vv.ravel(), bin_m=bin_m, radius=radius)
        h, v, score = _pick(hh.ravel(), vv.ravel(), s)
        if step <= tol:
            return h, v, score, step
