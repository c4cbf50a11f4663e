"""One consistent set of poses from pairwise registrations (a pose graph, Gauss-Newton).

Node k has pose X_k (its cloud into the reference frame; X_ref = I, fixed). Edge (i, j) holds
T_ij, which takes cloud j into cloud i, and the 6x6 information H_ij of that ICP (for a left
perturbation in frame i, rotation first). The error of an edge is the 6-vector of
``X_i^-1 X_j T_ij^-1`` (rotation vector, translation), weighted by H_ij.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from lvlgpu.register.geometry import invert_pose, make_pose, rotation_from_vector, vector_from_rotation


@dataclass(frozen=True, eq=False)
class Edge:
    """A registered pair: ``pose`` takes cloud j into cloud i; information (6, 6); overlap, rmse."""

    i: int
    j: int
    pose: np.ndarray
    information: np.ndarray
    overlap: float
    rmse_m: float


def _vec(pose: np.ndarray) -> np.ndarray:
    return np.concatenate([vector_from_rotation(pose[:3, :3]), pose[:3, 3]])


def _exp(dx: np.ndarray) -> np.ndarray:
    return make_pose(rotation_from_vector(dx[:3]), dx[3:])


def connected_component(n: int, edges: list[Edge], start: int) -> set[int]:
    """The nodes reachable from ``start``."""
    seen, todo = {start}, deque([start])
    while todo:
        k = todo.popleft()
        for e in edges:
            for a, b in ((e.i, e.j), (e.j, e.i)):
                if a == k and b not in seen:
                    seen.add(b)
                    todo.append(b)
    return seen


def spanning_tree_poses(n: int, edges: list[Edge], reference: int) -> dict[int, np.ndarray]:
    """Initial poses by chaining the best-overlap edges outward from the reference (Prim)."""
    poses = {reference: np.eye(4)}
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


def _sqrt_info(h: np.ndarray) -> np.ndarray:
    h = 0.5 * (h + h.T)
    w, v = np.linalg.eigh(h)
    floor = max(float(w.max()), 1e-12) * 1e-9
    return (v * np.sqrt(np.maximum(w, floor))).T


def optimise_poses(poses: dict[int, np.ndarray], edges: list[Edge], reference: int, *,
                   iterations: int = 20, tol: float = 1e-10) -> dict[int, np.ndarray]:
    """Gauss-Newton over the poses of the non-reference nodes (numerical Jacobians: few nodes)."""
    nodes = sorted(k for k in poses if k != reference)
    if not nodes:
        return dict(poses)
    col = {k: 6 * c for c, k in enumerate(nodes)}
    used = [e for e in edges if e.i in poses and e.j in poses]
    sqrt_h = [_sqrt_info(e.information / max(np.trace(e.information), 1e-30) * 6.0) for e in used]
    current = {k: np.array(p) for k, p in poses.items()}

    def residuals(state):
        return np.concatenate([s @ _vec(invert_pose(state[e.i]) @ state[e.j] @ invert_pose(e.pose))
                               for e, s in zip(used, sqrt_h)])

    eps = 1e-7
    for _ in range(iterations):
        r0 = residuals(current)
        jac = np.zeros((len(r0), 6 * len(nodes)))
        for k in nodes:
            for d in range(6):
                dx = np.zeros(6)
                dx[d] = eps
                trial = dict(current)
                trial[k] = _exp(dx) @ current[k]
                jac[:, col[k] + d] = (residuals(trial) - r0) / eps
        step = np.linalg.lstsq(jac, -r0, rcond=None)[0]
        for k in nodes:
            current[k] = _exp(step[col[k]:col[k] + 6]) @ current[k]
        if np.abs(step).max() < tol:
            break
    return current


def consistent_edges(poses: dict[int, np.ndarray], edges: list[Edge], points: dict[int, np.ndarray], *,
                     max_rotation_deg: float, max_shift_m: float) -> tuple[list[Edge], list[Edge]]:
    """Split the edges into those that agree with the spanning-tree poses and those that do not.

    An edge agrees when the pose it gives and the pose the tree gives for the same pair differ by
    at most ``max_rotation_deg`` and move the j-th cloud's centroid (``points[j]``) by at most
    ``max_shift_m``. A pair that locked onto the wrong wall agrees with nothing and would pull the
    whole graph; tree edges agree by construction.
    """
    from lvlgpu.register.geometry import rotation_angle_deg

    good, bad = [], []
    for e in edges:
        if e.i not in poses or e.j not in poses:
            continue
        tree = invert_pose(poses[e.i]) @ poses[e.j]
        diff = invert_pose(tree) @ e.pose
        c = points[e.j].mean(axis=0)
        moved = diff[:3, :3] @ c + diff[:3, 3] - c
        if rotation_angle_deg(diff[:3, :3]) <= max_rotation_deg and np.linalg.norm(moved) <= max_shift_m:
            good.append(e)
        else:
            bad.append(e)
    return good, bad
