"""Point-to-plane ICP: our numpy kernel (KD-tree nearest neighbours) and small_gicp where installed.

Both minimise ``sum w (n_q . (R p + t - q))^2`` over the correspondences (p, nearest q within
``max_dist``), the target's normals n_q from PCA of its neighbours. The numpy kernel solves the
linearised 6x6 system each step (rotation by a small-angle vector, applied exactly by Rodrigues)
with Huber weights, and lowers the correspondence distance in stages so a coarse start converges.
docs/registration.md compares the two.

Where each cloud's sensor origin is known (a scan set's head), its normals point towards the
sensor that saw the surface, and a correspondence whose two normals, the source's turned by the
current pose, differ by more than ``NORMAL_AGREE_DEG`` is no correspondence (:func:`agreeing`): a
thin wall's face seen from room A points into A, its other face seen from room B into B, so the
two faces 12 cm apart are no longer one repeated surface (docs/registration.md, "the sparse
campaign").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from lvlgpu.register.geometry import apply_pose, estimate_normals, make_pose, rotation_from_vector, voxel_downsample

log = logging.getLogger(__name__)
ICP_METHODS = ("auto", "numpy", "small_gicp")
# two oriented normals this far apart are not one surface: two faces of a wall, 180 deg apart, are
# told apart; a surface seen from two sides of its normal (a few degrees of normal noise, a corner's
# blended normals) is not
NORMAL_AGREE_DEG = 60.0
# a target point takes its coarse cell's normal only where the cell is flat: at an edge, a corner
# or a door's jamb (planarity below 0.9) the normal is a blend of the faces', and its residuals
# pull the very directions few surfaces hold. Measured on the office's test-scanner campaigns
# (docs/registration.md): with 0.3, a corridor pair slid 27 mm along the corridor, pulled by the
# jamb cells of a passage, and the 30 stations came out 21 mm off, 79 % within 2 sigma; with 0.9,
# 5.4 mm and 100 %. Such points are left out of the target, and a source point there has no
# normal (it passes the normal check)
MIN_PLANARITY = 0.9
# a scan whose measured noise grows at least this fast with range (sigma ~ D^b) is weighed by it:
# a triangulating head's depth error grows as D^2 (b = 2: 1.7-2.4 measured on the test scanner's
# office stations); a time-of-flight scanner's, or the simulator's constant 2 mm, is flat (b -1.5
# .. 0.4 measured on the +-45 deg campaigns: near furniture and edges make the near bins rougher)
NOISE_EXPONENT_MIN = 1.0
NOISE_EXPONENT_MAX = 3.0


@dataclass(frozen=True, eq=False)
class Target:
    """A fixed cloud prepared for ICP: points, their KD-tree, unit normals; and the coarse grid the
    normals came from, with its planarity (NaN where only one scan line is seen)."""

    points: np.ndarray
    tree: object
    normals: np.ndarray
    coarse: np.ndarray | None = None
    coarse_planarity: np.ndarray | None = None
    coarse_normals: np.ndarray | None = None
    coarse_tree: object = None
    oriented: bool = False  # the normals point towards the sensor (a viewpoint was given)
    weights: np.ndarray | None = None  # per point, 1 / its range noise's variance (relative), or None
    noise_exponent: float | None = None  # b in sigma ~ D^b as measured (range_weight="auto"), or None
    min_planarity: float = MIN_PLANARITY  # a coarse cell this flat or less gives no normal

    @classmethod
    def build(cls, points: np.ndarray, *, normal_voxel_m: float, k: int = 16, viewpoint=None,
              range_weight: bool | str = False, min_planarity: float = MIN_PLANARITY) -> "Target":
        """Normals by PCA on the cloud sampled at ``normal_voxel_m``, each point taking its nearest.

        A rotary scan is a fan of dense vertical lines a few degrees apart: the nearest neighbours
        of a point all lie on its own line, which gives no normal. On a grid coarser than the line
        spacing the neighbours reach the next lines.

        ``viewpoint`` (3,): the sensor origin in the cloud's frame; each normal is turned to face
        it (a surface is seen from the side its normal points to).

        ``range_weight`` (with a viewpoint): a triangulating head's depth error grows as the
        range squared (D^2 / (h f) per pixel of stripe), so each point weighs (D_median / D)^4 in
        the ICP's normal equations and its information (clipped to 0.01 .. 4): a corridor's far
        end walls, 5-10 m off and 2-7 cm noisy, no longer hold its length and tilt as firmly as
        the near side walls hold the rest. ``"auto"``: the growth is measured on the scan itself
        (:func:`noise_exponent`); a scan whose noise grows as D^b with b >= NOISE_EXPONENT_MIN
        weighs (D_median / D)^(2 b), any other is unweighted.
        """
        from scipy.spatial import cKDTree

        pts = np.ascontiguousarray(points, np.float64)
        coarse = voxel_downsample(pts, normal_voxel_m)
        coarse_tree = cKDTree(coarse)
        coarse_normals, coarse_planarity = estimate_normals(coarse, coarse_tree, k=k)
        if viewpoint is not None:
            coarse_normals = orient_towards(coarse_normals, coarse, viewpoint)
        _, nearest = coarse_tree.query(pts, workers=-1)
        normals, planarity = coarse_normals[nearest], coarse_planarity[nearest]
        tree = cKDTree(pts)
        keep = planarity > min_planarity
        if keep.sum() >= 3 and not keep.all():
            pts, normals = pts[keep], normals[keep]
            tree = cKDTree(pts)
        weights, exponent = None, None
        if range_weight and viewpoint is not None:
            if range_weight == "auto":
                exponent = noise_exponent(np.asarray(points, np.float64), viewpoint, coarse, coarse_normals,
                                          coarse_planarity, coarse_tree)
                power = None if exponent is None or exponent < NOISE_EXPONENT_MIN else min(exponent, NOISE_EXPONENT_MAX)
            else:
                power = 2.0
            if power is not None:
                rng = np.linalg.norm(pts - np.asarray(viewpoint, np.float64), axis=1)
                weights = np.clip((np.median(rng) / np.maximum(rng, 1e-3)) ** (2.0 * power), 0.01, 4.0)
        return cls(pts, tree, normals, coarse, coarse_planarity, coarse_normals, coarse_tree, viewpoint is not None,
                   weights, exponent, min_planarity)

    def normals_at(self, points: np.ndarray) -> np.ndarray | None:
        """(N, 3) the oriented normals of points of this same cloud (their nearest coarse cell's),
        NaN where that cell gives no trustworthy normal; None when the normals are not oriented."""
        if not self.oriented:
            return None
        _, nearest = self.coarse_tree.query(np.asarray(points, np.float64), workers=-1)
        out = self.coarse_normals[nearest].copy()
        planarity = self.coarse_planarity[nearest]
        out[~(planarity > self.min_planarity)] = np.nan
        return out


def noise_exponent(points: np.ndarray, viewpoint, coarse: np.ndarray, coarse_normals: np.ndarray,
                   coarse_planarity: np.ndarray, coarse_tree, *, sample: int = 20_000, bins: int = 8,
                   seed: int = 0) -> float | None:
    """How a scan's noise grows with range: b in sigma ~ D^b, measured on its own flat surfaces.

    Each (sampled) point's offset from its coarse cell's plane, along its ray (offset / |cos| of
    the incidence: a head's error lies along the ray), is its noise; the median offset in
    ``bins`` range bins (equal counts) against the bins' median range gives b as the slope of a
    line in log-log (Theil-Sen: a bin of furniture or edges does not tilt it). Cells that are not
    flat (planarity <= 0.95) or seen within 17 deg of edge-on are left out. None: too few such
    points (fewer than 50 a bin) or too short a range span to tell.
    """
    pts = points[:: max(1, len(points) // sample)]
    _, near = coarse_tree.query(pts, workers=1)
    n, c, flat = coarse_normals[near], coarse[near], coarse_planarity[near]
    ray = pts - np.asarray(viewpoint, np.float64)
    dist = np.linalg.norm(ray, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", ray, n)) / np.maximum(dist, 1e-9)
    ok = (flat > 0.95) & (cos > 0.3) & (dist > 0)
    if ok.sum() < 50 * bins:
        return None
    along = np.abs(np.einsum("ij,ij->i", pts[ok] - c[ok], n[ok])) / cos[ok]
    dist = dist[ok]
    order = np.argsort(dist)
    groups = np.array_split(order, bins)
    d = np.log([np.median(dist[g]) for g in groups])
    e = np.log([max(np.median(along[g]), 1e-9) for g in groups])
    if d[-1] - d[0] < np.log(1.5):
        return None
    i, j = np.triu_indices(bins, 1)
    apart = d[j] - d[i] >= 0.1  # bins at nearly one range give no slope, only noise
    return float(np.median((e[j] - e[i])[apart] / (d[j] - d[i])[apart]))


def orient_towards(normals: np.ndarray, points: np.ndarray, viewpoint) -> np.ndarray:
    """(N, 3) ``normals`` flipped where they point away from ``viewpoint`` (PCL's
    flipNormalTowardsViewpoint, Open3D's orient_normals_towards_camera_location)."""
    away = np.einsum("ij,ij->i", normals, np.asarray(viewpoint, np.float64) - points) < 0
    out = normals.copy()
    out[away] *= -1.0
    return out


def agreeing(target: Target, pose: np.ndarray, source_normals: np.ndarray | None, ok: np.ndarray,
             idx: np.ndarray, *, max_deg: float = NORMAL_AGREE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """The correspondences (``ok`` over the source points, ``idx`` into the target for each True)
    whose oriented normals agree within ``max_deg`` under ``pose``; all of them where either side
    has no oriented normals (no viewpoint; a source point whose normal is NaN passes)."""
    if source_normals is None or not target.oriented or not ok.any():
        return ok, idx
    turned = source_normals[ok] @ pose[:3, :3].T
    cos = np.einsum("ij,ij->i", turned, target.normals[idx])
    good = ~(cos < np.cos(np.radians(max_deg)))  # NaN (no source normal) passes
    if good.all():
        return ok, idx
    ok = ok.copy()
    ok[np.flatnonzero(ok)[~good]] = False
    return ok, idx[good]


@dataclass(frozen=True, eq=False)
class IcpResult:
    """pose (src -> tgt), RMS of the point-to-plane residuals of the inliers, inlier share of the
    source points, their count, the final 6x6 normal matrix (information: rotation, then translation),
    iterations run."""

    pose: np.ndarray
    rmse_m: float
    overlap: float
    inliers: int
    information: np.ndarray
    iterations: int
    mask: np.ndarray | None = None  # (N,) bool: the source points that are inliers
    plain: np.ndarray | None = None  # the normal matrix without range weights (None: information is)


def _correspond(target: Target, moved: np.ndarray, max_dist: float):
    # one thread: each query with workers > 1 starts its own threads, and ICP queries ~30 k points
    # some 60 times a pair; on 2 busy cores those starts and joins cost 4x the search itself
    # (measured: 4.1 s of 6.1 s a pair). The cores are used by running pairs side by side.
    dist, idx = target.tree.query(moved, distance_upper_bound=max_dist, workers=1)
    ok = np.isfinite(dist)
    return ok, idx[ok]


def _system(target: Target, moved: np.ndarray, ok, idx, huber_m: float):
    p = moved[ok]
    n = target.normals[idx]
    r = np.einsum("ij,ij->i", p - target.points[idx], n)
    jac = np.hstack([np.cross(p, n), n])
    abs_r = np.abs(r)
    w = np.where(abs_r <= huber_m, 1.0, huber_m / np.maximum(abs_r, 1e-30))
    if target.weights is not None:
        w = w * target.weights[idx]
    jw = jac * w[:, None]
    return jw.T @ jac, jw.T @ r, r


def _plain_information(target: Target, moved: np.ndarray, ok, idx, huber_m: float) -> np.ndarray:
    """The normal matrix without the range weights: which directions the surfaces constrain is a
    matter of where they face, not of how noisy they are (the degeneracy analysis uses this)."""
    if target.weights is None:
        return _system(target, moved, ok, idx, huber_m)[0]
    return _system(replace(target, weights=None), moved, ok, idx, huber_m)[0]


def icp_numpy(source: np.ndarray, target: Target, init: np.ndarray, *, max_dist_m, inlier_m: float,
              iterations: int = 30, tol: float = 1e-5, subspace: bool = False, free_below: float | None = None,
              source_normals: np.ndarray | None = None) -> IcpResult:
    """Point-to-plane ICP of ``source`` onto ``target`` from ``init``.

    Args:
        source: (N, 3) points (already sampled).
        target: the prepared fixed cloud.
        init: 4x4 starting pose.
        max_dist_m: the correspondence distance, or a sequence of them (stages, each run to
            convergence or ``iterations``); at least the spacing of the scan lines.
        inlier_m: point-to-plane residuals above this are down-weighted (Huber), and are not
            inliers in the result.
        iterations: the most steps per stage.
        tol: stop a stage when the step's rotation (rad) and translation (m) are below this (10 um:
            far below the scans' noise; at 1 um a stage can dither to its cap without gaining).
        free_below: with subspace, the scaled eigenvalue below which a translation counts as free
            (default :data:`lvlgpu.register.degeneracy.CONSTRAINED_MIN`).
        subspace: move only along the directions the correspondences constrain
            (:mod:`lvlgpu.register.degeneracy`); along the others the pose stays where ``init``
            put it, so ICP cannot slide along a wall (the prior holds there).
        source_normals: (N, 3) the source points' oriented normals (:meth:`Target.normals_at`);
            with an oriented target, correspondences whose normals disagree are dropped
            (:func:`agreeing`).
    """
    from lvlgpu.register.degeneracy import analyse, spread

    src = np.asarray(source, np.float64)
    pose = np.array(init, np.float64)
    stages = np.atleast_1d(np.asarray(max_dist_m, np.float64))
    steps = 0
    for max_dist in stages:
        huber = min(inlier_m, max_dist / 3.0) if max_dist != stages[-1] else inlier_m
        for _ in range(iterations):
            moved = apply_pose(pose, src)
            ok, idx = _correspond(target, moved, max_dist)
            ok, idx = agreeing(target, pose, source_normals, ok, idx)
            if ok.sum() < 6:
                break
            h, g, _ = _system(target, moved, ok, idx, huber)
            if subspace:
                centre, scale = spread(moved[ok])
                kw = {} if free_below is None else {"threshold": free_below}
                plain = h if target.weights is None else _plain_information(target, moved, ok, idx, huber)
                dx = analyse(plain, int(ok.sum()), centre, scale, **kw).solve(h, g)
            else:
                # a little damping keeps a direction the planes do not constrain where it started
                damp = 1e-6 * np.trace(h) / 6.0
                dx = -np.linalg.solve(h + damp * np.eye(6), g)
            step = make_pose(rotation_from_vector(dx[:3]), dx[3:])
            pose = step @ pose
            steps += 1
            if np.linalg.norm(dx[:3]) < tol and np.linalg.norm(dx[3:]) < tol:
                break
    return evaluate(src, target, pose, float(stages[-1]), inlier_m, iterations=steps,
                    source_normals=source_normals)


def evaluate(source: np.ndarray, target: Target, pose: np.ndarray, max_dist_m: float, inlier_m: float, *,
             iterations: int = 0, source_normals: np.ndarray | None = None) -> IcpResult:
    """RMSE, overlap and information of ``pose``.

    An inlier has a target point within ``max_dist_m``, a point-to-plane residual within
    ``inlier_m`` and, with oriented normals on both sides, a normal that agrees (:func:`agreeing`);
    overlap is the inliers' share of the source points, rmse_m their RMS residual.
    """
    moved = apply_pose(pose, source)
    ok, idx = _correspond(target, moved, max_dist_m)
    ok, idx = agreeing(target, pose, source_normals, ok, idx)
    if ok.sum() >= 6:
        r = np.einsum("ij,ij->i", moved[ok] - target.points[idx], target.normals[idx])
        good = np.abs(r) <= inlier_m
        ok[np.flatnonzero(ok)[~good]] = False
        idx = idx[good]
    if ok.sum() < 6:
        return IcpResult(pose, float("inf"), float(ok.mean()) if len(ok) else 0.0, int(ok.sum()),
                         np.zeros((6, 6)), iterations)
    h, _, r = _system(target, moved, ok, idx, inlier_m)
    plain = None if target.weights is None else _plain_information(target, moved, ok, idx, inlier_m)
    return IcpResult(pose, float(np.sqrt(np.mean(r * r))), float(ok.mean()), int(ok.sum()), h, iterations, ok,
                     plain)


def small_gicp_available() -> bool:
    try:
        import small_gicp  # noqa: F401
    except ImportError:
        return False
    return True


def icp_small_gicp(source: np.ndarray, target: Target, init: np.ndarray, *, max_dist_m, inlier_m: float,
                   iterations: int = 30, threads: int = 2, source_normals: np.ndarray | None = None) -> IcpResult:
    """The same problem solved by small_gicp's point-to-plane ICP (one stage per distance); it has
    no normal check of its own, so ``source_normals`` only enter the final evaluation."""
    import small_gicp

    src = np.asarray(source, np.float64)
    tgt = small_gicp.PointCloud(target.points)
    tree = small_gicp.KdTree(tgt, num_threads=threads)
    small_gicp.estimate_normals(tgt, tree, num_threads=threads)
    scloud = small_gicp.PointCloud(src)
    pose = np.array(init, np.float64)
    steps = 0
    for max_dist in np.atleast_1d(np.asarray(max_dist_m, np.float64)):
        res = small_gicp.align(tgt, scloud, tree, init_T_target_source=pose, registration_type="PLANE_ICP",
                               max_correspondence_distance=float(max_dist), num_threads=threads,
                               max_iterations=iterations, rotation_epsilon=1e-6, translation_epsilon=1e-6)
        pose = np.array(res.T_target_source)
        steps += int(res.iterations)
    return evaluate(src, target, pose, float(np.atleast_1d(max_dist_m)[-1]), inlier_m, iterations=steps)


def point_to_plane_icp(source, target: Target, init, *, max_dist_m, inlier_m: float, iterations: int = 30,
                       method: str = "auto", subspace: bool = False,
                       source_normals: np.ndarray | None = None, free_below: float | None = None) -> IcpResult:
    """Dispatch: ``numpy`` (ours), ``small_gicp``, or ``auto`` (numpy: see docs/registration.md).

    ``subspace`` (numpy only; small_gicp has no such option) keeps unconstrained directions fixed
    (``free_below``: the translation threshold, :func:`icp_numpy`).
    """
    if method not in ICP_METHODS:
        from lvlgpu.errors import InputError

        raise InputError(f"must be one of {', '.join(ICP_METHODS)}, got {method!r}", key="--icp")
    if method == "small_gicp":
        if not small_gicp_available():
            from lvlgpu.errors import InputError

            raise InputError("small_gicp is not installed: pip install 'lvlgpu[register]'", key="--icp")
        return icp_small_gicp(source, target, init, max_dist_m=max_dist_m, inlier_m=inlier_m,
                              iterations=iterations, source_normals=source_normals)
    return icp_numpy(source, target, init, max_dist_m=max_dist_m, inlier_m=inlier_m, iterations=iterations,
                     subspace=subspace, source_normals=source_normals, free_below=free_below)
