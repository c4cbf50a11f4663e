"""Coarse alignment from planes: match plane sets, solve the pose in closed form, score by overlap.

Each cloud's planes (normal n, offset d with ``n . x = d``, area) are grouped into directions
(normals within ``cluster_deg`` of each other, sign ignored). Two non-parallel direction pairs fix
the rotation (:func:`rotation_hypotheses`); a matched plane pair then fixes the translation along
its normal, ``(R n_a) . t = d_b - d_a`` (:func:`translation_candidates`). Three non-parallel
directions fix t; with two, the third component comes from the initial pose or from a search
along the free direction. Every candidate is scored by overlap (:class:`OccupancyScorer`), both
ways, so a symmetric room does not fool it: only the true pose puts the furniture, the doors and
the room's uneven extent on each other.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from lvlgpu.register.geometry import apply_pose, make_pose, rotation_angle_deg, triad_rotation, voxel_keys


@dataclass(frozen=True)
class PlaneSet:
    """The planes of one cloud: (P, 3) unit normals, (P,) offsets (``n . x = d``), (P,) areas m^2."""

    normals: np.ndarray
    offsets: np.ndarray
    areas: np.ndarray

    @classmethod
    def from_records(cls, records: list[dict]) -> "PlaneSet":
        n = np.array([r["normal"] for r in records], np.float64).reshape(-1, 3)
        d = np.array([r["offset_m"] for r in records], np.float64)
        a = np.array([r["area_m2"] for r in records], np.float64)
        return cls(n, d, a)

    def __len__(self) -> int:
        return len(self.offsets)


@dataclass(frozen=True)
class Direction:
    """Planes of one direction: ``axis`` (unit), total area, members (index, sign: n = sign axis)."""

    axis: np.ndarray
    area: float
    members: tuple[tuple[int, float], ...]


def direction_clusters(planes: PlaneSet, *, cluster_deg: float = 10.0) -> list[Direction]:
    """Group the normals (sign ignored), largest total area first."""
    cos_tol = math.cos(math.radians(cluster_deg))
    groups: list[dict] = []
    for i in np.argsort(-planes.areas):
        n = planes.normals[i]
        for g in groups:
            c = float(n @ g["axis"])
            if abs(c) >= cos_tol:
                s = 1.0 if c > 0 else -1.0
                g["sum"] += s * planes.areas[i] * n
                g["axis"] = g["sum"] / np.linalg.norm(g["sum"])
                g["area"] += planes.areas[i]
                g["members"].append((int(i), s))
                break
        else:
            groups.append({"axis": n.copy(), "sum": planes.areas[i] * n, "area": float(planes.areas[i]),
                           "members": [(int(i), 1.0)]})
    groups.sort(key=lambda g: -g["area"])
    return [Direction(g["axis"], g["area"], tuple(g["members"])) for g in groups]


def spanned_rank(directions: list[Direction], *, min_angle_deg: float = 20.0) -> int:
    """How many independent directions (pairwise at least ``min_angle_deg`` apart, 3 at most)."""
    return len(independent_directions(directions, min_angle_deg=min_angle_deg))


def independent_directions(directions: list[Direction], *, min_angle_deg: float = 20.0) -> list[int]:
    """Indices of up to three well-separated directions, largest area first."""
    sin_min = math.sin(math.radians(min_angle_deg))
    chosen: list[int] = []
    for i, d in enumerate(directions):
        if len(chosen) == 0:
            chosen.append(i)
        elif len(chosen) == 1:
            if np.linalg.norm(np.cross(directions[chosen[0]].axis, d.axis)) >= sin_min:
                chosen.append(i)
        else:
            a, b = directions[chosen[0]].axis, directions[chosen[1]].axis
            n = np.cross(a, b)
            if abs(float(d.axis @ n)) / np.linalg.norm(n) >= sin_min:
                chosen.append(i)
                break
    return chosen


def free_direction(directions: list[Direction]) -> np.ndarray | None:
    """The direction no plane constrains when the normals span only a plane (None if they span 3D)."""
    idx = independent_directions(directions)
    if len(idx) >= 3 or len(idx) == 0:
        return None
    if len(idx) == 1:
        return directions[idx[0]].axis
    n = np.cross(directions[idx[0]].axis, directions[idx[1]].axis)
    return n / np.linalg.norm(n)


def rotation_hypotheses(src: list[Direction], tgt: list[Direction], *, max_directions: int = 6,
                        angle_tol_deg: float = 5.0, dedupe_deg: float = 2.0) -> list[np.ndarray]:
    """Rotations R with R a_i = +-b_j for two non-parallel direction pairs whose angles agree."""
    src, tgt = src[:max_directions], tgt[:max_directions]
    out: list[np.ndarray] = []

    def angle(u, v):
        return math.degrees(math.acos(min(1.0, abs(float(u @ v)))))

    for (i1, i2) in itertools.permutations(range(len(src)), 2):
        a1, a2 = src[i1].axis, src[i2].axis
        ang_a = angle(a1, a2)
        if ang_a < 20.0:
            continue
        for (j1, j2) in itertools.permutations(range(len(tgt)), 2):
            b1, b2 = tgt[j1].axis, tgt[j2].axis
            if abs(angle(b1, b2) - ang_a) > angle_tol_deg:
                continue
            for s1, s2 in itertools.product((1.0, -1.0), repeat=2):
                # the signed angle must agree too, else the triad mirrors one pair
                if abs(float((s1 * b1) @ (s2 * b2)) - float(a1 @ a2)) > math.radians(angle_tol_deg):
                    continue
                r = triad_rotation(a1, a2, s1 * b1, s2 * b2)
                if all(rotation_angle_deg(r.T @ q) > dedupe_deg for q in out):
                    out.append(r)
    return out


def _values(src_planes: PlaneSet, tgt_planes: PlaneSet, a: Direction, b: Direction, rotation: np.ndarray,
            *, merge_m: float, keep: int) -> np.ndarray:
    """Candidate values of ``u . t`` (u = b's axis) from every plane pair of directions a and b."""
    u = b.axis
    sign_a = 1.0 if float((rotation @ a.axis) @ u) > 0 else -1.0
    vals, weights = [], []
    for ia, sa in a.members:
        for ib, sb in b.members:
            # orient both planes along u: n = s axis, so u . x = s d
            vals.append(sb * tgt_planes.offsets[ib] - sign_a * sa * src_planes.offsets[ia])
            weights.append(min(src_planes.areas[ia], tgt_planes.areas[ib]))
    vals, weights = np.array(vals), np.array(weights)
    order = np.argsort(-weights)
    chosen: list[float] = []
    votes: list[float] = []
    for v, w in zip(vals[order], weights[order]):
        for k, c in enumerate(chosen):
            if abs(c - v) <= merge_m:
                votes[k] += w
                break
        else:
            chosen.append(float(v))
            votes.append(float(w))
    best = np.argsort(-np.array(votes))[:keep]
    return np.array(chosen)[best]


def translation_candidates(src_planes: PlaneSet, tgt_planes: PlaneSet, src: list[Direction],
                           tgt: list[Direction], rotation: np.ndarray, *, merge_m: float, keep: int = 5,
                           match_deg: float = 8.0) -> tuple[np.ndarray, np.ndarray | None]:
    """Translations of one rotation: (T, 3) candidates, and the free direction if only two are fixed.

    With a free direction f the candidates have ``f . t = 0``; the caller sets that component.
    """
    cos_tol = math.cos(math.radians(match_deg))
    pairs = []  # (tgt direction, src direction)
    for b in tgt:
        best = None
        for a in src:
            c = abs(float((rotation @ a.axis) @ b.axis))
            if c >= cos_tol and (best is None or a.area > best.area):
                best = a
        if best is not None:
            pairs.append((b, best))
    idx = independent_directions([b for b, _ in pairs])
    if len(idx) < 2:
        return np.empty((0, 3)), None
    axes = np.stack([pairs[i][0].axis for i in idx])
    values = [_values(src_planes, tgt_planes, pairs[i][1], pairs[i][0], rotation, merge_m=merge_m, keep=keep)
              for i in idx]
    combos = np.array(list(itertools.product(*values)))
    if len(idx) == 3:
        return np.linalg.solve(axes, combos.T).T, None
    free = np.cross(axes[0], axes[1])
    free /= np.linalg.norm(free)
    full = np.vstack([axes, free])
    combos = np.hstack([combos, np.zeros((len(combos), 1))])
    return np.linalg.solve(full, combos.T).T, free


class OccupancyScorer:
    """Overlap of a moved cloud with a fixed one: the share of its samples in occupied voxels.

    The fixed cloud's voxels (side ``cell_m``) are dilated by one voxel, so a point within about a
    voxel of the fixed cloud counts. Many poses are scored at once (one sorted lookup).
    """

    def __init__(self, fixed_points: np.ndarray, cell_m: float):
        self.cell_m = float(cell_m)
        self.origin = np.asarray(fixed_points, np.float64).min(axis=0) - 4 * cell_m
        base = np.floor((fixed_points - self.origin) / cell_m).astype(np.int64)
        base = np.unique(base, axis=0)
        offsets = np.array(list(itertools.product((-1, 0, 1), repeat=3)), np.int64)
        cells = (base[:, None, :] + offsets[None]).reshape(-1, 3)
        self.keys = np.unique(voxel_keys(cells * cell_m + 0.5 * cell_m, cell_m, np.zeros(3)))

    def score(self, poses: np.ndarray, moving_points: np.ndarray) -> np.ndarray:
        """(K,) share of ``moving_points`` that each (K, 4, 4) pose puts on the fixed cloud."""
        pts = np.asarray(moving_points, np.float64)
        moved = np.matmul(poses[:, :3, :3], pts.T).transpose(0, 2, 1) + poses[:, None, :3, 3]
        keys = voxel_keys(moved.reshape(-1, 3), self.cell_m, self.origin)
        pos = np.searchsorted(self.keys, keys)
        hit = self.keys[np.minimum(pos, len(self.keys) - 1)] == keys
        return hit.reshape(len(poses), len(pts)).mean(axis=1)


def coarse_candidates(src_planes: PlaneSet, tgt_planes: PlaneSet, src_sample: np.ndarray,
                      tgt_sample: np.ndarray, *, cell_m: float, init: np.ndarray | None = None,
                      max_rotation_deg: float = 20.0, max_shift_m: float = 1.0, top: int = 5,
                      ) -> tuple[list[tuple[np.ndarray, float]], np.ndarray | None]:
    """The best poses (src -> tgt) by two-way overlap, and the free direction if any.

    Args:
        src_planes, tgt_planes: the planes of the two clouds.
        src_sample, tgt_sample: a few thousand points of each cloud (for the overlap score).
        cell_m: the overlap voxel size.
        init: a prior pose (e.g. from scan.toml); when given only poses within
            ``max_rotation_deg`` of it that move the src centroid at most ``max_shift_m`` from
            where ``init`` puts it are kept, and ``init`` itself is a candidate.
        top: how many candidates to return.

    Returns:
        ([(pose, score)], free): at most ``top`` poses, best first; free is the direction the
        planes leave unconstrained (None when they fix all three).
    """
    src_dirs, tgt_dirs = direction_clusters(src_planes), direction_clusters(tgt_planes)
    src_scorer = OccupancyScorer(src_sample, cell_m)
    tgt_scorer = OccupancyScorer(tgt_sample, cell_m)
    centroid = src_sample.mean(axis=0)
    poses: list[np.ndarray] = [] if init is None else [init]
    free_any = None
    if min(spanned_rank(src_dirs), spanned_rank(tgt_dirs)) >= 2:
        rotations = rotation_hypotheses(src_dirs, tgt_dirs)
        if init is not None:
            rotations = [r for r in rotations if rotation_angle_deg(r.T @ init[:3, :3]) <= max_rotation_deg]
        extent = np.ptp(np.vstack([src_sample, tgt_sample]), axis=0).max()
        for r in rotations:
            ts, free = translation_candidates(src_planes, tgt_planes, src_dirs, tgt_dirs, r, merge_m=cell_m)
            if len(ts) == 0:
                continue
            if free is not None:
                free_any = free
                if init is not None:
                    lam = np.array([float(free @ (init[:3, 3] + init[:3, :3] @ centroid - r @ centroid))])
                else:
                    lam = np.arange(-extent, extent + cell_m, cell_m)
                ts = (ts[:, None, :] + lam[None, :, None] * free).reshape(-1, 3)
            for t in ts:
                poses.append(make_pose(r, t))
    else:
        free_any = free_direction(tgt_dirs if spanned_rank(tgt_dirs) < 2 else src_dirs)
    if not poses:
        return [], free_any
    stack = np.stack(poses)
    if init is not None:
        moved = apply_pose(init, centroid[None])[0]
        shift = np.linalg.norm(np.einsum("kij,j->ki", stack[:, :3, :3], centroid) + stack[:, :3, 3] - moved, axis=1)
        stack = stack[(shift <= max_shift_m) | (np.arange(len(stack)) == 0)]
    # score every pose on a few hundred points, then the best few dozen on the whole sample
    few = max(1, len(src_sample) // 8), max(1, len(tgt_sample) // 8)
    rough = np.concatenate([_two_way(stack[i:i + 256], src_scorer, tgt_scorer, src_sample[:few[0]],
                                     tgt_sample[:few[1]]) for i in range(0, len(stack), 256)])
    keep = np.argsort(-rough)[:max(8 * top, 32)]
    if init is not None and 0 not in keep:
        keep = np.append(keep, 0)
    stack = stack[keep]
    scores = _two_way(stack, src_scorer, tgt_scorer, src_sample, tgt_sample)
    order = np.argsort(-scores)
    # the best pose of each distinct rotation first: in a near-symmetric room the turned solution
    # scores close to the true one, and both must reach the ICP stage
    picked: list[tuple[np.ndarray, float]] = []
    for k in order:
        if len(picked) >= top:
            break
        pose = stack[k]
        if all(rotation_angle_deg(pose[:3, :3].T @ p[:3, :3]) > 2.0 for p, _ in picked):
            picked.append((pose, float(scores[k])))
    for k in order:
        if len(picked) >= top:
            break
        pose = stack[k]
        if all(rotation_angle_deg(pose[:3, :3].T @ p[:3, :3]) > 2.0 or
               np.linalg.norm(pose[:3, 3] - p[:3, 3]) > cell_m for p, _ in picked):
            picked.append((pose, float(scores[k])))
    return picked, free_any


def _two_way(poses, src_scorer, tgt_scorer, src_sample, tgt_sample) -> np.ndarray:
    """Mean of src-on-tgt and tgt-on-src overlap for each pose."""
    inv = np.zeros_like(poses)
    rt = np.transpose(poses[:, :3, :3], (0, 2, 1))
    inv[:, :3, :3] = rt
    inv[:, :3, 3] = -np.einsum("kij,kj->ki", rt, poses[:, :3, 3])
    inv[:, 3, 3] = 1.0
    return 0.5 * (tgt_scorer.score(poses, src_sample) + src_scorer.score(inv, tgt_sample))
