"""Several clouds of one place into one frame: planes, coarse pose, ICP, pose graph.

``register_clouds`` takes clouds and, for each, whether it comes with a pose (a scan set's cloud
is placed by its scan.toml, so two posed clouds start from the identity between them; a bare cloud
file starts with none). Every pair is aligned (:mod:`lvlgpu.register.coarse`, then ICP); pairs
that overlap enough become edges of a pose graph, which gives each input one pose in the reference
input's frame.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from lvlgpu.errors import BackendUnavailable, InputError
from lvlgpu.register.coarse import PlaneSet, coarse_candidates
from lvlgpu.register.geometry import apply_pose, cloud_diagonal, invert_pose, voxel_downsample
from lvlgpu.register.icp import ICP_METHODS, Target, evaluate, point_to_plane_icp
from lvlgpu.register.posegraph import (Edge, connected_component, consistent_edges, optimise_poses,
                                      spanning_tree_poses)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RegisterSettings:
    """How clouds are registered (lengths in metres; None: from the size of the first cloud).

    Attributes:
        voxel_m: ICP sampling voxel (default: the cloud's diagonal / 350, e.g. 2 cm for a 5 m room).
        cell_m: overlap voxel of the coarse search (default: the diagonal / 70).
        min_overlap: a pair whose share of points on the other (a target point within cell_m / 2,
            a point-to-plane residual within 2 voxels) is below this is not an edge.
        icp: "auto", "numpy" or "small_gicp" (docs/registration.md).
        max_rotation_deg, max_shift_m: how far from a scan.toml pose the coarse search looks.
        sample: points per cloud in the coarse overlap score.
        icp_points: source points (a random subset of the sampled cloud) in the fine ICP.
        refine: coarse candidates refined by a quick ICP before the best is chosen.
        seed: the sampling seed.
    """

    voxel_m: float | None = None
    cell_m: float | None = None
    min_overlap: float = 0.3
    icp: str = "auto"
    max_rotation_deg: float = 20.0
    max_shift_m: float = 1.0
    sample: int = 3000
    icp_points: int = 30_000
    refine: int = 5
    seed: int = 0

    def __post_init__(self):
        for key in ("voxel_m", "cell_m"):
            v = getattr(self, key)
            if v is not None and not (isinstance(v, (int, float)) and v > 0):
                raise InputError(f"must be a number > 0, got {v!r}", key=key)
        if not 0.0 <= self.min_overlap <= 1.0:
            raise InputError(f"must be in [0, 1], got {self.min_overlap!r}", key="min_overlap")
        if self.icp not in ICP_METHODS:
            raise InputError(f"must be one of {', '.join(ICP_METHODS)}, got {self.icp!r}", key="icp")


@dataclass(frozen=True, eq=False)
class Prepared:
    """One input ready to register: its sampled points, ICP target, planes, overlap sample, and the
    random subset of the points that the fine ICP moves."""

    points: np.ndarray
    target: Target
    planes: PlaneSet
    sample: np.ndarray
    has_pose: bool
    icp_points: np.ndarray
    edges: np.ndarray
    edge_tree: object


@dataclass(frozen=True, eq=False)
class Registration:
    """What :func:`register_clouds` found.

    Attributes:
        reference: index of the input whose frame the poses are in.
        poses: one 4x4 per input (None for an input that overlaps no other).
        rmse_m, overlap: per input, against its best partner under the final poses (NaN / 0 for an
            input left out).
        edges: the pairs used.
        failed: indices of inputs that overlap no other.
        warnings: what the user should know (an unconstrained direction, a weak pair).
        timings_s: seconds per step.
    """

    reference: int
    poses: list
    rmse_m: list
    overlap: list
    edges: list[Edge]
    failed: list[int]
    warnings: list[str] = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)


def require_scipy() -> None:
    """Registration's nearest neighbours are scipy's cKDTree (the ``register`` extra)."""
    try:
        import scipy.spatial  # noqa: F401
    except ImportError:
        raise BackendUnavailable("registration needs scipy: pip install 'lvlgpu[register]'") from None


def _planes_of(points: np.ndarray, voxel: float) -> PlaneSet:
    from lvlgpu.config import LevelSettings
    from lvlgpu.planes import extract_planes

    qd = max(0.05, 2.5 * voxel)
    settings = LevelSettings(qd_m=qd, min_area_m2=max(0.5, 200.0 * qd * qd),
                             level_step_m=max(0.02, qd / 2.5), max_gap_m=max(0.25, 5 * qd))
    try:
        # one point per cell is enough for the level images, and the rotation search is 4x faster;
        # so the cells a scan's lines leave between them (filled across gaps) hold few points:
        # planes' density floor (0.5 a cell, against stray points) would drop every wall of a
        # rotary scan whose lines are more than two cells apart
        result = extract_planes(voxel_downsample(points, qd), settings=settings, min_density=0.1)
    except InputError:
        return PlaneSet(np.empty((0, 3)), np.empty(0), np.empty(0))
    return PlaneSet.from_records(result.records)


def prepare(points: np.ndarray, *, has_pose: bool, voxel_m: float, cell_m: float, sample: int,
            seed: int, icp_points: int = 30_000) -> Prepared:
    """Sample a cloud, find its planes, build its ICP target."""
    ds = voxel_downsample(points, voxel_m)
    if len(ds) < 10:
        raise InputError(f"has only {len(ds)} distinct points at {voxel_m:.3g} m", key="points")
    rng = np.random.default_rng(seed)
    from scipy.spatial import cKDTree

    order = rng.permutation(len(ds))
    target = Target.build(ds, normal_voxel_m=cell_m)
    edges = edge_points(target)
    return Prepared(ds, target, _planes_of(ds, voxel_m), ds[order[:sample]],
                    has_pose, ds[order[:icp_points]], edges, cKDTree(edges) if len(edges) else None)


EDGE_PLANARITY = 0.85  # below this a neighbourhood is bent: an edge, a corner, a frame, furniture


def edge_points(target: Target) -> np.ndarray:
    """The points of the target's coarse grid where the surface bends: what tells a room from its
    mirror.

    In a box-like room a wrong turn can put walls on walls as well as the right pose does; the
    edges of the furniture, the window and door frames only meet under the right one.
    """
    if target.coarse is None:
        return np.empty((0, 3))
    return target.coarse[target.coarse_planarity < EDGE_PLANARITY]


def edge_overlap(src: Prepared, tgt: Prepared, pose: np.ndarray, dist_m: float) -> float:
    """Share of src's edge points that ``pose`` puts within ``dist_m`` of tgt's edge points."""
    if tgt.edge_tree is None or len(src.edges) < 20 or len(tgt.edges) < 20:
        return 0.0
    d, _ = tgt.edge_tree.query(apply_pose(pose, src.edges), distance_upper_bound=dist_m, workers=-1)
    return float(np.isfinite(d).mean())


def register_pair(tgt: Prepared, src: Prepared, *, voxel_m: float, cell_m: float,
                  settings: RegisterSettings, label: str = "") -> tuple[Edge | None, list[str]]:
    """src -> tgt: coarse candidates, quick ICP of each, full ICP of the best. None: no overlap."""
    warnings: list[str] = []
    init = np.eye(4) if (src.has_pose and tgt.has_pose) else None
    cands, free = coarse_candidates(src.planes, tgt.planes, src.sample, tgt.sample, cell_m=cell_m, init=init,
                                    max_rotation_deg=settings.max_rotation_deg,
                                    max_shift_m=settings.max_shift_m, top=settings.refine)
    if free is not None:
        free = free * np.sign(free[np.argmax(np.abs(free))])  # one sign: the largest component > 0
        f = ", ".join(f"{v + 0.0:.2f}".replace("-0.00", "0.00") for v in free)
        how = "kept from the initial pose" if init is not None else "searched by overlap"
        warnings.append(f"{label}: the planes do not constrain direction [{f}] (only parallel planes "
                        f"across it); that component is {how} and ICP refines it from there")
    from_planes = [True] * len(cands)
    if init is not None and not any(np.allclose(p, init) for p, _ in cands):
        cands.append((init, 0.0))
        from_planes.append(False)
    if not cands:
        return None, warnings + [f"{label}: no plane pairs to align and no initial pose"]
    inlier = 2 * voxel_m
    # a pose from plane pairs is within about a cell; the scan.toml pose alone may be 10 deg off.
    # Wide correspondence distances on a close pose let it slide onto the wrong surface.
    near, far = [cell_m, cell_m / 2], [3 * cell_m, 1.5 * cell_m, cell_m, cell_m / 2]
    quick = [point_to_plane_icp(src.sample, tgt.target, pose, max_dist_m=near if planes else far, inlier_m=inlier,
                                iterations=10, method=settings.icp) for (pose, _), planes in zip(cands, from_planes)]
    # the overlap of all points, plus that of the edge points (see edge_points)
    scores = [evaluate(src.sample, tgt.target, q.pose, cell_m, inlier).overlap
              + edge_overlap(src, tgt, q.pose, cell_m) for q in quick]
    best = quick[int(np.argmax(scores))]
    fine = point_to_plane_icp(src.icp_points, tgt.target, best.pose, max_dist_m=[cell_m, cell_m / 2],
                              inlier_m=inlier, iterations=30, method=settings.icp)
    final = evaluate(src.icp_points, tgt.target, fine.pose, cell_m / 2, inlier)
    log.debug("%s: %d candidates, coarse score %.3f, overlap %.3f, rmse %.4f m", label, len(cands),
              cands[0][1], final.overlap, final.rmse_m)
    if final.overlap < settings.min_overlap:
        return None, warnings
    return Edge(-1, -1, fine.pose, final.information, final.overlap, final.rmse_m), warnings


def register_clouds(clouds: list[np.ndarray], *, has_pose: list[bool] | None = None,
                    names: list[str] | None = None, settings: RegisterSettings | None = None) -> Registration:
    """Register several clouds of one place.

    Args:
        clouds: (N_k, 3) points of each input, metres.
        has_pose: per input, whether its cloud is already placed (scan.toml); two placed clouds
            start from the identity between them. Default: none placed.
        names: per input, the name used in warnings.
        settings: :class:`RegisterSettings`.

    Returns:
        A :class:`Registration`: the pose of each input in the reference input's frame.
    """
    settings = settings or RegisterSettings()
    require_scipy()
    n = len(clouds)
    if n < 2:
        raise InputError(f"needs at least two inputs, got {n}", key="INPUT")
    has_pose = [False] * n if has_pose is None else list(has_pose)
    names = [str(k) for k in range(n)] if names is None else list(names)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    diag = cloud_diagonal(clouds[0])
    voxel = settings.voxel_m or diag / 350.0
    cell = settings.cell_m or diag / 70.0
    prepared = [prepare(np.asarray(c, np.float64), has_pose=p, voxel_m=voxel, cell_m=cell, sample=settings.sample,
                        seed=settings.seed + k, icp_points=settings.icp_points)
                for k, (c, p) in enumerate(zip(clouds, has_pose))]
    timings["prepare_s"] = time.perf_counter() - t

    t = time.perf_counter()
    edges: list[Edge] = []
    warnings: list[str] = []
    for i in range(n):
        for j in range(i + 1, n):
            edge, warn = register_pair(prepared[i], prepared[j], voxel_m=voxel, cell_m=cell, settings=settings,
                                       label=f"{names[j]} -> {names[i]}")
            warnings += warn
            if edge is not None:
                edges.append(Edge(i, j, edge.pose, edge.information, edge.overlap, edge.rmse_m))
    timings["pairs_s"] = time.perf_counter() - t

    t = time.perf_counter()
    components = sorted((connected_component(n, edges, k) for k in range(n)), key=lambda c: (-len(c), min(c)))
    group = components[0]
    reference = min(group)
    failed = [k for k in range(n) if k not in group]
    poses = spanning_tree_poses(n, [e for e in edges if e.i in group], reference)
    if len(edges) > len(group) - 1:
        # a loop: keep the edges that agree with the tree of best overlaps, then solve them all
        edges, dropped = consistent_edges(poses, edges, {k: p.sample for k, p in enumerate(prepared)},
                                          max_rotation_deg=1.0, max_shift_m=max(5 * voxel, 0.05))
        for e in dropped:
            warnings.append(f"{names[e.j]} -> {names[e.i]}: disagrees with the other pairs (a wrong "
                            f"match, overlap {e.overlap:.2f}); left out of the pose graph")
        poses = optimise_poses(poses, edges, reference)
    timings["graph_s"] = time.perf_counter() - t

    rmse, overlap = [float("nan")] * n, [0.0] * n
    for k in group:
        if len(group) == 1:
            break
        best = None
        for e in edges:
            if k not in (e.i, e.j):
                continue
            other = e.j if e.i == k else e.i
            rel = invert_pose(poses[other]) @ poses[k]
            res = evaluate(prepared[k].icp_points, prepared[other].target, rel, cell / 2, 2 * voxel)
            if best is None or res.overlap > best.overlap:
                best = res
        rmse[k], overlap[k] = best.rmse_m, best.overlap
    for w in warnings:
        log.warning("%s", w)
    return Registration(reference, [poses.get(k) for k in range(n)], rmse, overlap, edges, failed,
                        warnings, timings)


def merge_clouds(clouds: list[np.ndarray], poses: list, colors: list | None = None):
    """Every point of every placed input once, in the reference frame.

    Returns:
        (points float64, colors uint8 or None, source int32): ``source`` is the input index.
    """
    keep = [k for k, p in enumerate(poses) if p is not None]
    pts = np.concatenate([apply_pose(poses[k], clouds[k]) for k in keep])
    src = np.concatenate([np.full(len(clouds[k]), k, np.int32) for k in keep])
    cols = None
    if colors is not None and all(colors[k] is not None for k in keep):
        cols = np.concatenate([np.asarray(colors[k], np.uint8) for k in keep])
    return pts, cols, src
