"""Point-to-plane ICP: our numpy kernel (KD-tree nearest neighbours) and small_gicp where installed.

Both minimise ``sum w (n_q . (R p + t - q))^2`` over the correspondences (p, nearest q within
``max_dist``), the target's normals n_q from PCA of its neighbours. The numpy kernel solves the
linearised 6x6 system each step (rotation by a small-angle vector, applied exactly by Rodrigues)
with Huber weights, and lowers the correspondence distance in stages so a coarse start converges.
docs/registration.md compares the two.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from lvlgpu.register.geometry import apply_pose, estimate_normals, make_pose, rotation_from_vector, voxel_downsample

log = logging.getLogger(__name__)
ICP_METHODS = ("auto", "numpy", "small_gicp")


@dataclass(frozen=True, eq=False)
class Target:
    """A fixed cloud prepared for ICP: points, their KD-tree, unit normals; and the coarse grid the
    normals came from, with its planarity (NaN where only one scan line is seen)."""

    points: np.ndarray
    tree: object
    normals: np.ndarray
    coarse: np.ndarray | None = None
    coarse_planarity: np.ndarray | None = None

    @classmethod
    def build(cls, points: np.ndarray, *, normal_voxel_m: float, k: int = 16) -> "Target":
        """Normals by PCA on the cloud sampled at ``normal_voxel_m``, each point taking its nearest.

        A rotary scan is a fan of dense vertical lines a few degrees apart: the nearest neighbours
        of a point all lie on its own line, which gives no normal. On a grid coarser than the line
        spacing the neighbours reach the next lines.
        """
        from scipy.spatial import cKDTree

        pts = np.ascontiguousarray(points, np.float64)
        coarse = voxel_downsample(pts, normal_voxel_m)
        coarse_tree = cKDTree(coarse)
        coarse_normals, coarse_planarity = estimate_normals(coarse, coarse_tree, k=k)
        _, nearest = coarse_tree.query(pts, workers=-1)
        normals, planarity = coarse_normals[nearest], coarse_planarity[nearest]
        tree = cKDTree(pts)
        keep = planarity > 0.3  # points on a line or in a blob give no trustworthy normal
        if keep.sum() >= 3 and not keep.all():
            pts, normals = pts[keep], normals[keep]
            tree = cKDTree(pts)
        return cls(pts, tree, normals, coarse, coarse_planarity)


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
    jw = jac * w[:, None]
    return jw.T @ jac, jw.T @ r, r


def icp_numpy(source: np.ndarray, target: Target, init: np.ndarray, *, max_dist_m, inlier_m: float,
              iterations: int = 30, tol: float = 1e-5, subspace: bool = False) -> IcpResult:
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
        subspace: move only along the directions the correspondences constrain
            (:mod:`lvlgpu.register.degeneracy`); along the others the pose stays where ``init``
            put it, so ICP cannot slide along a wall (the prior holds there).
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
            if ok.sum() < 6:
                break
            h, g, _ = _system(target, moved, ok, idx, huber)
            if subspace:
                centre, scale = spread(moved[ok])
                dx = analyse(h, int(ok.sum()), centre, scale).solve(h, g)
            else:
                # a little damping keeps a direction the planes do not constrain where it started
                damp = 1e-6 * np.trace(h) / 6.0
                dx = -np.linalg.solve(h + damp * np.eye(6), g)
            step = make_pose(rotation_from_vector(dx[:3]), dx[3:])
            pose = step @ pose
            steps += 1
            if np.linalg.norm(dx[:3]) < tol and np.linalg.norm(dx[3:]) < tol:
                break
    return evaluate(src, target, pose, float(stages[-1]), inlier_m, iterations=steps)


def evaluate(source: np.ndarray, target: Target, pose: np.ndarray, max_dist_m: float, inlier_m: float, *,
             iterations: int = 0) -> IcpResult:
    """RMSE, overlap and information of ``pose``.

    An inlier has a target point within ``max_dist_m`` and a point-to-plane residual within
    ``inlier_m``; overlap is the inliers' share of the source points, rmse_m their RMS residual.
    """
    moved = apply_pose(pose, source)
    ok, idx = _correspond(target, moved, max_dist_m)
    if ok.sum() >= 6:
        r = np.einsum("ij,ij->i", moved[ok] - target.points[idx], target.normals[idx])
        good = np.abs(r) <= inlier_m
        ok[np.flatnonzero(ok)[~good]] = False
        idx = idx[good]
    if ok.sum() < 6:
        return IcpResult(pose, float("inf"), float(ok.mean()) if len(ok) else 0.0, int(ok.sum()),
                         np.zeros((6, 6)), iterations)
    h, _, r = _system(target, moved, ok, idx, inlier_m)
    return IcpResult(pose, float(np.sqrt(np.mean(r * r))), float(ok.mean()), int(ok.sum()), h, iterations, ok)


def small_gicp_available() -> bool:
    try:
        import small_gicp  # noqa: F401
    except ImportError:
        return False
    return True


def icp_small_gicp(source: np.ndarray, target: Target, init: np.ndarray, *, max_dist_m, inlier_m: float,
                   iterations: int = 30, threads: int = 2) -> IcpResult:
    """The same problem solved by small_gicp's point-to-plane ICP (one stage per distance)."""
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
                       method: str = "auto", subspace: bool = False) -> IcpResult:
    """Dispatch: ``numpy`` (ours), ``small_gicp``, or ``auto`` (numpy: see docs/registration.md).

    ``subspace`` (numpy only; small_gicp has no such option) keeps unconstrained directions fixed.
    """
    if method not in ICP_METHODS:
        from lvlgpu.errors import InputError

        raise InputError(f"must be one of {', '.join(ICP_METHODS)}, got {method!r}", key="--icp")
    if method == "small_gicp":
        if not small_gicp_available():
            from lvlgpu.errors import InputError

            raise InputError("small_gicp is not installed: pip install 'lvlgpu[register]'", key="--icp")
        return icp_small_gicp(source, target, init, max_dist_m=max_dist_m, inlier_m=inlier_m,
                              iterations=iterations)
    return icp_numpy(source, target, init, max_dist_m=max_dist_m, inlier_m=inlier_m, iterations=iterations,
                     subspace=subspace)
