"""Which directions of a pose the overlap constrains: the eigen-analysis of point-to-plane information.

The point-to-plane normal matrix ``H = sum J^T J`` (J = [p x n, n] per correspondence, a left
perturbation: rotation vector first, then translation) is what the data say about a pose. Its
eigenvalues depend on units and on where the origin is (a rotation about a far origin is mostly a
translation), so the analysis is done in a frame centred on the points, rotations scaled by their
spread ``L`` (radians times L are metres) and divided by the number of correspondences: then an
eigenvalue is the mean squared residual change per unit of motion, 1 for a translation along the
normals of every point, 0 along a direction no surface faces. Two walls and no floor give z an
eigenvalue near 0 (only the slight tilt of estimated normals) and the wall directions about 0.5.

A direction whose scaled eigenvalue is below ``CONSTRAINED_MIN`` (a turn: ``ROTATION_MIN``) is left to the prior: ICP does not
move along it (the step is solved in the constrained subspace) and the pose graph gets no
information there, so scan.toml's pose holds (CONVENTIONS.md, "Command line").
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from lvlgpu.register.posegraph import skew

# a direction is constrained when the surfaces it moves against carry at least 1 % of the
# normals' weight (a table top in a room of walls does; the normals' tilt noise, ~1e-4, does not)
CONSTRAINED_MIN = 0.01
# a turn moves the points by their distance from the centre, less than L for most: walls of a
# 2 m band seen from the middle of a room give a tilt eigenvalue near 0.01, and they do fix the tilt
ROTATION_MIN = 0.002
SNAP_DEG = 10.0  # a free direction this close to an axis is that axis (see snap_free)

AXES = ("rx", "ry", "rz", "x", "y", "z")
WORDS = {"x": "position along x", "y": "position along y", "z": "height",
         "rx": "tilt about x", "ry": "tilt about y", "rz": "heading"}


def centred_scaling(centre, scale_m: float) -> np.ndarray:
    """A (6, 6): the left perturbation delta = A delta' of one about ``centre`` with rotation * L.

    delta' = (L omega, v') moves x by omega x (x - c) + v'; in the origin's terms v = v' - omega x c.
    """
    a = np.zeros((6, 6))
    a[:3, :3] = np.eye(3) / scale_m
    a[3:, :3] = skew(centre) / scale_m
    a[3:, 3:] = np.eye(3)
    return a


@dataclass(frozen=True, eq=False)
class Constraint:
    """The analysis of one information matrix.

    Attributes:
        scaling: (6, 6) A with delta = A delta' (:func:`centred_scaling`).
        eigenvalues: (6,) of the scaled, per-correspondence matrix, ascending.
        vectors: (6, 6) its eigenvectors (columns), in the scaled coordinates.
        constrained: (6,) bool per eigenvalue.
        centre, scale_m: the frame of the analysis.
    """

    scaling: np.ndarray
    eigenvalues: np.ndarray
    vectors: np.ndarray
    constrained: np.ndarray
    centre: np.ndarray
    scale_m: float

    @property
    def strength(self) -> float:
        """The smallest constrained eigenvalue (0 when nothing is)."""
        w = self.eigenvalues[self.constrained]
        return float(w.min()) if len(w) else 0.0

    @property
    def free_vectors(self) -> np.ndarray:
        """(6, k) the unconstrained directions, in the scaled coordinates."""
        return self.vectors[:, ~self.constrained]

    def solve(self, h: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The step -H^+ g restricted to the constrained subspace (zero along the free directions)."""
        a = self.scaling
        hs, gs = a.T @ h @ a, a.T @ g
        u = self.vectors[:, self.constrained]
        if u.shape[1] == 0:
            return np.zeros(6)
        reduced = u.T @ hs @ u
        step = -u @ np.linalg.solve(reduced, u.T @ gs)
        return a @ step

    def project_information(self, h: np.ndarray) -> np.ndarray:
        """H with the free directions removed (what the pose graph may trust), original coordinates."""
        a = self.scaling
        a_inv = np.linalg.inv(a)
        u = self.vectors[:, self.constrained]
        hs = a.T @ h @ a
        kept = u @ (u.T @ hs @ u) @ u.T
        out = a_inv.T @ kept @ a_inv
        return 0.5 * (out + out.T)

    def free_axes(self, *, share: float = 0.5) -> list[str]:
        """Names (AXES) of the axes of the centred frame that lie mostly in the free subspace."""
        f = self.free_vectors
        if f.shape[1] == 0:
            return []
        # an axis e is free when its projection onto the free subspace holds over `share` of it
        return [name for k, name in enumerate(AXES) if float(np.sum(f[k] ** 2)) > share]


def analyse(h: np.ndarray, count: int, centre, scale_m: float, *, threshold: float = CONSTRAINED_MIN,
            rotation_threshold: float = ROTATION_MIN) -> Constraint:
    """Constrained and free directions of an information matrix ``h`` (6, 6) of ``count`` terms.

    The translation block and the rotation block (about the centre, scaled by L) are analysed
    apart, so a free direction is a pure translation (the height between walls) or a pure turn
    about the points' centre, never a mix: the prior that then holds it is a plain statement
    ("the height is scan.toml's"), and the pose graph's head-centred prior does not trade it
    against the constrained directions.

    Args:
        h: sum of J^T J (rotation first, about the origin of the points' frame).
        count: the number of correspondences in h.
        centre: (3,) the centre of the points (the analysis frame's origin), metres.
        scale_m: their spread (RMS distance from the centre), metres.
        threshold: the smallest scaled translation eigenvalue that counts as constrained.
        rotation_threshold: the same for rotations.
    """
    a = centred_scaling(np.asarray(centre, np.float64), float(scale_m))
    hs = a.T @ np.asarray(h, np.float64) @ a / max(int(count), 1)
    hs = 0.5 * (hs + hs.T)
    values, vectors, constrained = np.zeros(6), np.zeros((6, 6)), np.zeros(6, bool)
    for block, limit in ((slice(0, 3), rotation_threshold), (slice(3, 6), threshold)):
        w, v = np.linalg.eigh(hs[block, block])
        v = snap_free(v, w >= limit)
        values[block] = np.einsum("ik,ij,jk->k", v, hs[block, block], v)
        vectors[block, block] = v
        constrained[block] = w >= limit
    order = np.argsort(values)
    return Constraint(a, values[order], vectors[:, order], constrained[order], np.asarray(centre, np.float64),
                      float(scale_m))


def snap_free(vectors: np.ndarray, constrained: np.ndarray, *, max_deg: float = SNAP_DEG) -> np.ndarray:
    """(3, 3) eigenvectors with the free ones put on the coordinate axes they lie within ``max_deg`` of.

    Walls are vertical: the direction they leave free is the vertical, and the few degrees an
    eigenvector leans from it are the normals' noise. Left leaning, the constrained directions
    would lean too and hand the pose graph a sliver of information along the vertical, from the
    wall positions, that is as large as scan.toml's and wrong. The constrained vectors are made
    orthogonal to the snapped free ones.
    """
    free = np.flatnonzero(~constrained)
    if len(free) == 0 or len(free) == 3:
        return vectors
    f = vectors[:, free]
    for axes in itertools.combinations(range(3), len(free)):
        e = np.eye(3)[:, list(axes)]
        if np.linalg.svd(f.T @ e, compute_uv=False).min() >= np.cos(np.radians(max_deg)):
            out = vectors.copy()
            out[:, free] = e
            rest = np.flatnonzero(constrained)
            # the orthogonal complement of the snapped axes, in the order of the old constrained vectors
            comp = np.eye(3)[:, [k for k in range(3) if k not in axes]]
            q = comp @ np.linalg.qr(comp.T @ vectors[:, rest])[0]
            out[:, rest] = q
            return out
    return vectors


def spread(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre, RMS distance from it) of (N, 3) points."""
    pts = np.asarray(points, np.float64)
    c = pts.mean(axis=0)
    return c, float(max(np.sqrt(np.mean(np.sum((pts - c) ** 2, axis=1))), 1e-6))


def describe_free(axes: list[str]) -> str:
    """'height', 'height and heading' ... in words a user understands."""
    words = [WORDS[a] for a in axes]
    if len(words) <= 1:
        return "".join(words)
    return ", ".join(words[:-1]) + " and " + words[-1]


def residual_components(constraint: Constraint, delta: np.ndarray) -> np.ndarray:
    """(6,) a left perturbation ``delta`` (rotation vector, translation; the edge's frame) along
    each eigen-direction of ``constraint``, in its scaled units (metres: a turn times the spread L)."""
    return constraint.vectors.T @ np.linalg.solve(constraint.scaling, np.asarray(delta, np.float64))


def is_rotation(constraint: Constraint) -> np.ndarray:
    """(6,) bool per eigen-direction: a turn about the centre (the blocks are analysed apart)."""
    return np.sum(constraint.vectors[:3] ** 2, axis=0) > 0.5


def release(constraint: Constraint, h: np.ndarray, directions: np.ndarray) -> tuple[Constraint, np.ndarray]:
    """The constraint and information ``h`` with the eigen-directions where ``directions`` (6,) bool
    is set left free: what an edge says once the graph has shown it wrong along those alone (a
    corridor pair along the corridor)."""
    constrained = constraint.constrained & ~np.asarray(directions, bool)
    out = Constraint(constraint.scaling, constraint.eigenvalues, constraint.vectors, constrained,
                     constraint.centre, constraint.scale_m)
    return out, out.project_information(h)
