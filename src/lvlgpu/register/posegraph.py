"""One consistent set of poses from pairwise registrations and scan.toml priors (a factor graph).

Node k has pose X_k: its cloud (a scan set's as its scan.toml places it) into the site frame.
Two kinds of factor, each a whitened 6-vector:

- an **edge** (i, j) holds T_ij, which takes cloud j into cloud i, and the 6x6 information H_ij
  of its ICP for a left perturbation in frame i (rotation first): the error is
  ``delta = vec(T_ij X_j^-1 X_i)`` (T_ij = exp(delta) X_i^-1 X_j), weighted by H_ij. Along a
  direction the overlap leaves free H_ij is zero (:mod:`lvlgpu.register.degeneracy`), so the
  edge says nothing there;
- a **prior** on node k: scan.toml's pose, X_k = I, with the head position P_k known to
  ``sigma_m`` (its height to ``height_sigma_m`` where given) and the rotation to ``sigma_rad``
  (tilt, tilt, heading): ``[vec(R_k) / sigma_rad, (X_k P_k - P_k) / sigma_xyz]``.

:func:`solve_graph` minimises the sum of squares by Levenberg-Marquardt (analytic first-order
Jacobians, each factor touching one or two nodes; a dense normal matrix: a building has at most
a few hundred positions), with the reference node fixed when given. The inverse of the normal matrix at
the solution is the poses' covariance (marginals: its diagonal blocks), scaled by the a-posteriori
variance factor when the graph has redundancy. :mod:`lvlgpu.register.gtsam_graph` solves the same
graph with GTSAM (docs/registration.md compares the two).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from lvlgpu.register.geometry import invert_pose, make_pose, rotation_from_vector, vector_from_rotation


@dataclass(frozen=True, eq=False)
class Edge:
    """A registered pair: ``pose`` takes cloud j into cloud i; information (6, 6); overlap, rmse.

    ``free``: the axes its overlap leaves to the prior (:data:`lvlgpu.register.degeneracy.AXES`);
    ``strength``: the smallest constrained scaled eigenvalue; ``centre``: where in cloud i the
    overlap lies (the residual after optimisation is the motion of that point); ``constraint``:
    the analysis (:class:`lvlgpu.register.degeneracy.Constraint`) whose constrained directions the
    information holds, by which the graph judges the edge direction by direction.
    """

    i: int
    j: int
    pose: np.ndarray
    information: np.ndarray
    overlap: float
    rmse_m: float
    free: tuple[str, ...] = ()
    strength: float = 0.0
    centre: np.ndarray | None = None
    constraint: object | None = None  # its degeneracy.Constraint: the directions it constrains


@dataclass(frozen=True)
class Prior:
    """A node's prior: X = I, the head at ``position_m`` (site frame) within ``sigma_m``, the heading
    within ``sigma_deg`` and the tilt (about x and y) within ``tilt_deg`` (a levelled head); the
    height within ``height_sigma_m`` where given (a tripod's height taped), else ``sigma_m``."""

    position_m: tuple[float, float, float]
    sigma_m: float = 0.10
    sigma_deg: float = 5.0
    tilt_deg: float = 1.0
    height_sigma_m: float | None = None

    @property
    def position_sigma(self) -> np.ndarray:
        """(3,) m along x, y, z."""
        return np.array([self.sigma_m, self.sigma_m, self.sigma_m if self.height_sigma_m is None
                         else self.height_sigma_m])

    @property
    def rotation_sigma_rad(self) -> np.ndarray:
        """(3,) about x, y, z."""
        return np.radians([self.tilt_deg, self.tilt_deg, self.sigma_deg])


def vec(pose: np.ndarray) -> np.ndarray:
    """The 6-vector (rotation vector, translation) of a pose near I: the graph's local chart."""
    return np.concatenate([vector_from_rotation(pose[:3, :3]), pose[:3, 3]])


def exp6(dx: np.ndarray) -> np.ndarray:
    """The inverse of :func:`vec`."""
    return make_pose(rotation_from_vector(dx[:3]), dx[3:])


def connected_component(n: int, edges: list[Edge], start: int) -> set[int]:
    """The nodes reachable from ``start``."""
    adjacency: dict[int, list[int]] = {}
    for e in edges:
        adjacency.setdefault(e.i, []).append(e.j)
        adjacency.setdefault(e.j, []).append(e.i)
    seen, todo = {start}, deque([start])
    while todo:
        for b in adjacency.get(todo.popleft(), []):
            if b not in seen:
                seen.add(b)
                todo.append(b)
    return seen


def components(n: int, edges: list[Edge]) -> list[list[int]]:
    """The graph's parts, largest first (ties: lowest index first), each sorted."""
    left, parts = set(range(n)), []
    while left:
        part = connected_component(n, edges, min(left))
        parts.append(sorted(part))
        left -= part
    return sorted(parts, key=lambda c: (-len(c), c[0]))


def spanning_tree_poses(n: int, edges: list[Edge], reference: int,
                        start: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
    """Initial poses by chaining the best-overlap edges outward from the reference (Prim).

    ``start`` gives nodes whose initial pose is known already (their priors): they are not chained.
    """
    poses = {reference: np.eye(4)} if not start else dict(start)
    while True:
        best = None
        for e in edges:
            if (e.i in poses) != (e.j in poses) and (best is None or e.overlap > best.overlap):
                best = e
        if best is None:
            return poses
        if best.i in poses:  # X_j = X_i T_ij
            poses[best.j] = poses[best.i] @ best.pose
        else:
            poses[best.i] = poses[best.j] @ invert_pose(best.pose)


def skew(v) -> np.ndarray:
    """[v]x: skew(v) @ w == cross(v, w)."""
    x, y, z = np.asarray(v, np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def adjoint(pose: np.ndarray) -> np.ndarray:
    """Ad_T for the (rotation, translation) tangent: exp(Ad_T xi) = T exp(xi) T^-1."""
    r, t = pose[:3, :3], pose[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = r
    out[3:, 3:] = r
    out[3:, :3] = skew(t) @ r
    return out


def sqrt_information(h: np.ndarray) -> np.ndarray:
    """S with S^T S = H for a symmetric positive semi-definite H (zero rows where H has none)."""
    h = 0.5 * (h + h.T)
    w, v = np.linalg.eigh(h)
    return (v * np.sqrt(np.maximum(w, 0.0))).T


def edge_error(e: Edge, xi: np.ndarray, xj: np.ndarray) -> np.ndarray:
    """delta with T_ij = exp(delta) X_i^-1 X_j (unweighted)."""
    return vec(e.pose @ invert_pose(xj) @ xi)


def prior_error(p: Prior, x: np.ndarray) -> np.ndarray:
    """[vec(R) / sigma_rad, (X P - P) / sigma_m]: whitened."""
    pos = np.asarray(p.position_m, np.float64)
    moved = x[:3, :3] @ pos + x[:3, 3] - pos
    return np.concatenate([vector_from_rotation(x[:3, :3]) / p.rotation_sigma_rad, moved / p.position_sigma])


@dataclass
class GraphSolution:
    """What :func:`solve_graph` found.

    Attributes:
        poses: node -> 4x4.
        covariance: node -> (6, 6) of the left perturbation about the site origin (rotation
            first); zeros for the fixed reference.
        edge_residuals: per edge, the whitened error at the solution (6,).
        prior_residuals: node -> whitened prior error (6,).
        variance_factor: chi^2 / redundancy (1.0 where there is none); covariances are scaled by
            it where it exceeds 1.
        iterations, converged.
    """

    poses: dict[int, np.ndarray]
    covariance: dict[int, np.ndarray]
    edge_residuals: list[np.ndarray]
    prior_residuals: dict[int, np.ndarray]
    variance_factor: float = 1.0
    iterations: int = 0
    converged: bool = True
    redundancy: int = 0
    extra: dict = field(default_factory=dict)


def solve_graph(poses: dict[int, np.ndarray], edges: list[Edge], priors: dict[int, Prior], *,
                fixed: int | None = None, iterations: int = 50, tol: float = 1e-9,
                robust: bool = False) -> GraphSolution:
    """Levenberg-Marquardt over the non-fixed nodes of ``poses`` (see the module docstring).

    Args:
        poses: node -> initial 4x4 (every node of the graph).
        edges: between nodes of ``poses``.
        priors: node -> Prior (nodes without one are bare clouds).
        fixed: a node held at its initial pose (the reference), or None (priors fix the frame).
        iterations: the most steps; ``converged`` says whether the step fell below ``tol``.
        robust: accepted for the solvers' common signature; this one has no robust kernel (GTSAM's
            has: :func:`lvlgpu.register.gtsam_graph.solve_graph_gtsam`).
    """
    nodes = sorted(k for k in poses if k != fixed)
    col = {k: 6 * c for c, k in enumerate(nodes)}
    used = [e for e in edges if e.i in poses and e.j in poses]
    sqrt_h = [sqrt_information(e.information) for e in used]
    current = {k: np.array(p, np.float64) for k, p in poses.items()}
    size = 6 * len(nodes)

    prior_items = [(k, p) for k, p in priors.items() if k in current]

    def cost(state) -> float:
        total = sum(float(np.sum((s @ edge_error(e, state[e.i], state[e.j])) ** 2)) for e, s in zip(used, sqrt_h))
        return total + sum(float(np.sum(prior_error(p, state[k]) ** 2)) for k, p in prior_items)

    def add(h, g, blocks, r):
        for ca, ja in blocks:
            g[ca:ca + 6] += ja.T @ r
            for cb, jb in blocks:
                h[ca:ca + 6, cb:cb + 6] += ja.T @ jb

    def linearise(state):
        # analytic Jacobians for left perturbations X <- exp(a) X, first order about the solution:
        # T X_j^-1 exp(a_i - a_j) X_i = exp(Ad(T X_j^-1) (a_i - a_j)) E  (E = T X_j^-1 X_i near I)
        h, g = np.zeros((size, size)), np.zeros(size)
        for e, s in zip(used, sqrt_h):
            m = e.pose @ invert_pose(state[e.j])
            err = m @ state[e.i]
            r = s @ vec(err)
            # vec(exp(u) E) moves E's translation by omega x t_E + v: the chart's Jacobian at E
            chart = np.eye(6)
            chart[3:, :3] = -skew(err[:3, 3])
            j = s @ chart @ adjoint(m)
            add(h, g, [(col[k], sign * j) for k, sign in ((e.i, 1.0), (e.j, -1.0)) if k in col], r)
        for k, p in prior_items:
            if k not in col:
                continue
            x = state[k][:3, :3] @ np.asarray(p.position_m, np.float64) + state[k][:3, 3]
            j = np.zeros((6, 6))
            j[:3, :3] = np.diag(1.0 / p.rotation_sigma_rad)
            j[3:, :3] = -skew(x) / p.position_sigma[:, None]
            j[3:, 3:] = np.diag(1.0 / p.position_sigma)
            add(h, g, [(col[k], j)], prior_error(p, state[k]))
        return h, g

    lam, converged, steps = 1e-6, False, 0
    total = cost(current)
    h = np.zeros((size, size))
    for steps in range(1, iterations + 1):
        if not nodes:
            converged = True
            break
        h, g = linearise(current)
        # a direction nothing constrains (a bare cloud's free axis) has no curvature: a small
        # floor keeps the step there zero instead of singular
        floor = 1e-12 * max(float(np.max(np.diag(h))), 1.0)
        while True:
            a = h + np.diag(lam * np.diag(h) + floor)
            step = np.linalg.solve(a, -g)
            trial = {k: (exp6(step[col[k]:col[k] + 6]) @ current[k] if k in col else current[k]) for k in current}
            new = cost(trial)
            if new <= total or lam > 1e6:
                break
            lam *= 10.0
        if new <= total:
            current, total = trial, new
            lam = max(lam / 10.0, 1e-9)
        if np.abs(step).max() < tol or new > total:
            converged = np.abs(step).max() < tol
            break
    h, _ = linearise(current)
    cov_all = np.linalg.pinv(h, rcond=1e-12, hermitian=True) if size else np.zeros((0, 0))

    edge_res = [s @ edge_error(e, current[e.i], current[e.j]) for e, s in zip(used, sqrt_h)]
    prior_res = {k: prior_error(p, current[k]) for k, p in priors.items() if k in current}
    covariance = {k: (cov_all[col[k]:col[k] + 6, col[k]:col[k] + 6] if k in col else np.zeros((6, 6))) for k in current}
    return finish_solution(current, covariance, used, edge_res, prior_res, len(nodes), steps, converged)


def finish_solution(poses, covariance, edges, edge_res, prior_res, free_nodes: int, iterations: int,
                    converged: bool) -> GraphSolution:
    """The a-posteriori variance factor (chi^2 over the redundancy: observations the edges and
    priors make, less the unknowns) and the covariances scaled by it where it exceeds 1 (the
    edges' noise model was too optimistic; below 1 it is kept, the safe side)."""
    observations = sum(int(np.sum(np.linalg.eigvalsh(e.information) > 1e-12 * max(np.trace(e.information), 1e-30)))
                       for e in edges) + 6 * len(prior_res)
    redundancy = observations - 6 * free_nodes
    chi2 = float(sum(np.sum(r ** 2) for r in edge_res) + sum(np.sum(r ** 2) for r in prior_res.values()))
    factor = chi2 / redundancy if redundancy > 0 else 1.0
    scale = max(1.0, factor)
    covariance = {k: scale * c for k, c in covariance.items()}
    return GraphSolution(poses, covariance, edge_res, prior_res, float(factor), iterations, converged, redundancy)


def optimise_poses(poses: dict[int, np.ndarray], edges: list[Edge], reference: int, **kw) -> dict[int, np.ndarray]:
    """The edges alone, the reference fixed (a graph without priors): the solved poses."""
    return solve_graph(poses, edges, {}, fixed=reference, **kw).poses


def head_sigmas(covariance: np.ndarray, position_m) -> tuple[np.ndarray, np.ndarray]:
    """1-sigma of the head position (m, per axis) and of the rotation (deg, per axis) of a node.

    ``covariance`` is of the left perturbation about the site origin; the head at x moves by
    ``omega x x + v``, so its covariance is J C J^T with J = [-[x]x, I].
    """
    x = np.asarray(position_m, np.float64)
    jac = np.hstack([-skew(x), np.eye(3)])
    pos_cov = jac @ covariance @ jac.T
    rot_cov = covariance[:3, :3]
    return (np.sqrt(np.maximum(np.diag(pos_cov), 0.0)),
            np.degrees(np.sqrt(np.maximum(np.diag(rot_cov), 0.0))))


def edge_residual(e: Edge, xi: np.ndarray, xj: np.ndarray) -> tuple[float, float]:
    """(rotation deg, motion m of the overlap's centre) between the edge's pose and the graph's,
    along the directions the edge constrains (its free axes, where the prior decides, left out)."""
    diff = e.pose @ invert_pose(xj) @ xi  # I when the graph agrees with the edge
    c = np.zeros(3) if e.centre is None else np.asarray(e.centre, np.float64)
    omega = vector_from_rotation(diff[:3, :3])
    shift = diff[:3, :3] @ c + diff[:3, 3] - c  # the centre's motion: v' of the centred frame
    for axis in e.free:
        k = "xyz".index(axis[-1])
        if axis.startswith("r"):
            omega[k] = 0.0
        else:
            shift[k] = 0.0
    return float(np.degrees(np.linalg.norm(omega))), float(np.linalg.norm(shift))
