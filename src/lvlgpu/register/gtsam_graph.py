"""The pose graph of :mod:`lvlgpu.register.posegraph`, solved by GTSAM 4.3 (``lvlgpu[gtsam]``).

The same factors in GTSAM's conventions: Pose3's tangent is (rotation, translation) with a
**right** perturbation X exp(xi), and BetweenFactor's error is Log(Z^-1 X_i^-1 X_j). Our edge
information is for a left perturbation in frame i (T_ij = exp(delta) X_i^-1 X_j), so it becomes
Ad_Z^T H Ad_Z; our prior (head position and rotation about the head) becomes a Gaussian on the
tangent at I through B = [[I, 0], [[P]x, I]]. Covariances come back through Ad_X (left about the
site origin), so :func:`solve_graph_gtsam` returns what :func:`~lvlgpu.register.posegraph.solve_graph`
does. docs/registration.md measures the two against each other.
"""

from __future__ import annotations

import numpy as np

from lvlgpu.register.posegraph import (Edge, GraphSolution, Prior, adjoint, edge_error, finish_solution, prior_error,
                                      skew, sqrt_information)


def gtsam_available() -> bool:
    try:
        import gtsam  # noqa: F401
    except ImportError:
        return False
    return True


def _edge_noise(gtsam, info: np.ndarray, robust: bool):
    noise = _information_noise(gtsam, info)
    if not robust:
        return noise
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(ROBUST_K), noise)


def _information_noise(gtsam, info: np.ndarray):
    info = 0.5 * (info + info.T)
    # GTSAM's Gaussian needs a positive definite matrix: a free direction gets a tiny weight
    floor = 1e-12 * max(float(np.trace(info)), 1.0)
    return gtsam.noiseModel.Gaussian.Information(info + floor * np.eye(6))


ROBUST_K = 3.0  # Cauchy's scale, in whitened units (sigmas): a wrong match weighs little beyond it


def solve_graph_gtsam(poses: dict[int, np.ndarray], edges: list[Edge], priors: dict[int, Prior], *,
                      fixed: int | None = None, iterations: int = 50, robust: bool = False) -> GraphSolution:
    """:func:`lvlgpu.register.posegraph.solve_graph` by GTSAM's Levenberg-Marquardt and Marginals.

    ``robust``: the edges under a Cauchy kernel, so that one wrong match cannot pull the others
    towards it; the caller then finds it by its residual (the covariances of a robust solve are
    not the model's: solve again without it for those).
    """
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, p in poses.items():
        values.insert(k, gtsam.Pose3(np.asarray(p, np.float64)))
    used = [e for e in edges if e.i in poses and e.j in poses]
    for e in used:
        ad = adjoint(e.pose)
        graph.add(gtsam.BetweenFactorPose3(e.i, e.j, gtsam.Pose3(e.pose),
                                           _edge_noise(gtsam, ad.T @ e.information @ ad, robust)))
    for k, p in priors.items():
        if k not in poses:
            continue
        b = np.eye(6)
        b[3:, :3] = skew(p.position_m)
        cov = b @ np.diag(np.r_[p.rotation_sigma_rad ** 2, p.position_sigma ** 2]) @ b.T
        graph.add(gtsam.PriorFactorPose3(k, gtsam.Pose3(np.eye(4)), gtsam.noiseModel.Gaussian.Covariance(cov)))
    if fixed is not None and fixed in poses:
        graph.add(gtsam.NonlinearEqualityPose3(fixed, gtsam.Pose3(np.asarray(poses[fixed], np.float64))))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    try:
        result = optimizer.optimize()
        marginals = gtsam.Marginals(graph, result)
        solved = {k: result.atPose3(k).matrix() for k in poses}
        covariance = {}
        for k in poses:
            if k == fixed:
                covariance[k] = np.zeros((6, 6))
                continue
            ad = adjoint(solved[k])  # right -> left about the site origin
            covariance[k] = ad @ marginals.marginalCovariance(k) @ ad.T
    except RuntimeError:
        # an indeterminate system (a node left with a free direction and no prior there: GTSAM
        # does not solve it); ours keeps a free direction's step at zero and gives its covariance
        from lvlgpu.register.posegraph import solve_graph

        return solve_graph(poses, edges, priors, fixed=fixed, iterations=iterations)
    edge_res = [sqrt_information(e.information) @ edge_error(e, solved[e.i], solved[e.j]) for e in used]
    prior_res = {k: prior_error(p, solved[k]) for k, p in priors.items() if k in solved}
    free_nodes = len([k for k in poses if k != fixed])
    return finish_solution(solved, covariance, used, edge_res, prior_res, free_nodes, int(optimizer.iterations()),
                           True)
