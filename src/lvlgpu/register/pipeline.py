"""Several clouds of one place, or a whole building, into one frame: planes, coarse pose, ICP, pose graph.

``register_clouds`` takes clouds and, for each, its prior: a scan set's cloud is placed by its
scan.toml, whose pose is known to ``position_sigma_m`` and ``heading_sigma_deg``; a bare cloud file
has none. The steps:

1. **Prepare** each cloud (sampling, normals, planes), in parallel. A scan set's normals point
   towards its head (its prior's position), and a correspondence whose normals disagree is none
   (:func:`lvlgpu.register.icp.agreeing`): the two faces of a thin wall, seen from the rooms either
   side of it, are not one surface.
2. **Candidates**: two posed clouds are a candidate pair when their clouds, as the priors place
   them, share occupied cells (a cheap overlap test, :func:`candidate_pairs`); each position keeps
   its best few partners, so a building of n positions has about 3n pairs, not n^2 / 2. A pair
   with a bare cloud is always a candidate.
3. **Pairs** (in parallel, on local threads or a Dask cluster): coarse candidates from planes,
   then point-to-plane ICP that moves only along the directions the overlap constrains
   (:mod:`lvlgpu.register.degeneracy`); a pair that overlaps enough is an edge carrying its
   information (zero along the free directions).
4. **Graph** per connected part: edges and priors (:mod:`lvlgpu.register.posegraph`); an edge
   that disagrees with the rest after the solve is dropped and reported, and so is a prior that
   the overlap contradicts. The solution's covariance gives each input its 1-sigma, and the
   directions where it is still the prior's are "left to the prior".
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from lvlgpu.errors import BackendUnavailable, InputError
from lvlgpu.register.coarse import PlaneSet, coarse_candidates
from lvlgpu.register.geometry import (apply_pose, cloud_diagonal, invert_pose, rotation_angle_deg, voxel_downsample,
                                     voxel_keys)
from lvlgpu.register.icp import ICP_METHODS, MIN_PLANARITY, Target, evaluate, point_to_plane_icp
from lvlgpu.register.degeneracy import (AXES, CONSTRAINED_MIN, WORDS, analyse, describe_free, is_rotation, release,
                                       residual_components, spread)
from lvlgpu.register.posegraph import (Edge, Prior, components, edge_residual, head_sigmas, solve_graph,
                                      spanning_tree_poses)

log = logging.getLogger(__name__)
GRAPH_SOLVERS = ("auto", "numpy", "gtsam")


@dataclass(frozen=True)
class RegisterSettings:
    """How clouds are registered (lengths in metres; None: from the clouds' size, :func:`scale_length`).

    Attributes:
        voxel_m: ICP sampling voxel (default: the scale length / 350, e.g. 2 cm for a 5 m room).
        cell_m: overlap voxel of the coarse search (default: the scale length / 70).
        min_overlap: a pair whose share of points on the other (a target point within cell_m / 2,
            a point-to-plane residual within 2 voxels) is below this is not an edge.
        min_overlap_posed: the same for two scan sets, a last guard for pairs that share almost
            nothing: their priors bound the search and the graph checks every edge against the
            others and the priors, direction by direction, so a view through a door (a tenth of the
            points) may join two rooms. Measured on the office campaigns (docs/registration.md).
        weak_overlap: a posed pair below this share is a weak link: its information is scaled by
            (overlap / weak_overlap)^2 (an edge with a large sigma, not a refusal).
        weak_constraint: a constrained direction whose scaled eigenvalue
            (:mod:`lvlgpu.register.degeneracy`) is below this is weakly constrained: where the
            solved graph disagrees with an edge along such directions only (a corridor pair along
            the corridor, held by its far end walls), they are left to the other links and the
            priors and the edge is kept for the rest, and its information there is scaled by
            eigenvalue / weak_constraint. 0 (the default): off. Measured on the office campaigns
            (docs/registration.md): 0.05 helped at 11 k points a position and hurt at 87 k.
        free_below_posed: for two scan sets, a translation whose scaled eigenvalue is below this
            carries no information into the graph (:mod:`lvlgpu.register.degeneracy`; default its
            CONSTRAINED_MIN, 0.01, as for bare clouds): raised to 0.05, a corridor pair constrains
            across the corridor and the heading only, and leaves the few per cent of normals its
            end walls and door jambs give along it to the other links and the priors. The ICP
            still moves along them (held at a prior 15 cm off, the jambs would bias the rest).
            Measured on the office (docs/registration.md): 0.05 frees R3's link to the corridor
            too, and its three stations come out 4.5 cm off; not the default.
        range_weight: weigh a scan set's points by their range noise in the ICP and its
            information (:meth:`Target.build`); which directions are held is still judged on the
            unweighted matrix. ``"auto"`` (the default): measure how each scan's noise grows with
            range (:func:`lvlgpu.register.icp.noise_exponent`, sigma ~ D^b) and weigh by
            (D_median / D)^(2 b) where b >= 1 (a triangulating head: b = 2), else not at all (a
            time-of-flight scanner's flat noise); True: (D_median / D)^4 always; False: never.
            Measured (docs/registration.md): on the office's test-scanner campaigns weights halve
            the worst turn (16 positions 0.230 -> 0.108 deg; 30: 0.457 -> 0.160 deg, 42 ->
            24 mm); forced on the +-45 deg campaigns (constant 2 mm range noise) the share within
            2 sigma falls from 100 % to 83 %, which "auto" does not do (b measured -1.5 .. 0.4).
        min_planarity: a coarse cell of an ICP target this flat or less (1 - 3 lambda_min / sum)
            gives no normal and its points are left out (:data:`lvlgpu.register.icp.MIN_PLANARITY`,
            0.9: an edge's, a corner's or a jamb's normal is a blend of its faces'; 0.3 before
            issue 29, measured against it in docs/registration.md).
        line_reach: two scan sets' overlap share counts a point within a cell of the other's
            points, not half a cell (a rotary head's lines lie apart: :func:`shared`). Off by
            default: measured on the office, the links it lets in include a corridor pair that
            slid along the corridor, and the graph then dropped that station's prior.
        judge: what an edge's residual is measured against: "graph" (the solution with every edge,
            the default) or "others" (the graph solved without it, its tolerance widened to 3 sigma
            of where the others put the pair: :func:`judge_edge`; one solve per edge).
        icp: "auto", "numpy" or "small_gicp" (docs/registration.md).
        max_rotation_deg, max_shift_m: how far from a scan.toml pose the coarse search looks.
        sample: points per cloud in the coarse overlap score.
        icp_points: source points (a random subset of the sampled cloud) in the fine ICP.
        refine: coarse candidates refined by a quick ICP before the best is chosen.
        seed: the sampling seed.
        candidates: partners per position kept by the prior overlap test (posed inputs).
        candidate_min: the least prior overlap (two-way share of occupied cells) of a candidate.
        max_edge_deg, max_edge_m: an edge whose residual after the solve exceeds either (the
            motion of its overlap's centre, along the directions it constrains; default
            max(1 voxel, 3 cm)) is dropped.
        max_prior_sigmas: a prior the solution puts farther than this many sigmas from scan.toml
            is contradicted by the overlap: dropped and reported.
        graph: the pose-graph solver: "gtsam", "numpy" (ours), or "auto": GTSAM where installed
            (the ``register`` extra), else ours (docs/registration.md measures both).
        oriented_normals: orient each scan set's normals towards its head (its scan.toml
            position) and drop correspondences whose normals disagree (icp.agreeing): two faces
            of a thin wall are then not one surface. Off only to measure what it does.
    """

    voxel_m: float | None = None
    cell_m: float | None = None
    min_overlap: float = 0.3
    min_overlap_posed: float = 0.15
    weak_overlap: float = 0.15
    weak_constraint: float = 0.0
    judge: str = "graph"
    line_reach: bool = False
    free_below_posed: float = CONSTRAINED_MIN
    range_weight: bool | str = "auto"
    min_planarity: float = MIN_PLANARITY
    icp: str = "auto"
    max_rotation_deg: float = 20.0
    max_shift_m: float = 1.0
    sample: int = 3000
    icp_points: int = 30_000
    refine: int = 5
    seed: int = 0
    candidates: int = 3
    candidate_min: float = 0.05
    max_edge_deg: float = 1.0
    max_edge_m: float | None = None
    max_prior_sigmas: float = 5.0
    graph: str = "auto"
    oriented_normals: bool = True

    def __post_init__(self):
        for key in ("voxel_m", "cell_m"):
            v = getattr(self, key)
            if v is not None and not (isinstance(v, (int, float)) and v > 0):
                raise InputError(f"must be a number > 0, got {v!r}", key=key)
        for key in ("min_overlap", "min_overlap_posed", "weak_overlap"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise InputError(f"must be in [0, 1], got {getattr(self, key)!r}", key=key)
        if self.icp not in ICP_METHODS:
            raise InputError(f"must be one of {', '.join(ICP_METHODS)}, got {self.icp!r}", key="icp")
        if not (isinstance(self.min_planarity, (int, float)) and 0 <= self.min_planarity < 1):
            raise InputError(f"must be a number in [0, 1), got {self.min_planarity!r}", key="min_planarity")
        if self.range_weight not in (True, False, "auto"):
            raise InputError(f"must be true, false or auto, got {self.range_weight!r}", key="range_weight")
        if self.judge not in ("graph", "others"):
            raise InputError(f"must be graph or others, got {self.judge!r}", key="judge")
        if self.graph not in GRAPH_SOLVERS:
            raise InputError(f"must be one of {', '.join(GRAPH_SOLVERS)}, got {self.graph!r}", key="graph")
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or self.candidates < 1:
            raise InputError(f"must be a whole number >= 1, got {self.candidates!r}", key="candidates")


@dataclass(frozen=True, eq=False)
class Prepared:
    """One input ready to register: its sampled points, ICP target, planes, overlap sample, and the
    random subset of the points that the fine ICP moves; with a viewpoint, the oriented normals of
    the sample and of that subset (None without)."""

    points: np.ndarray
    target: Target
    planes: PlaneSet
    sample: np.ndarray
    has_pose: bool
    icp_points: np.ndarray
    edges: np.ndarray
    edge_tree: object
    sample_normals: np.ndarray | None = None
    icp_normals: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Registration:
    """What :func:`register_clouds` found.

    Attributes:
        reference: index of the input whose frame the poses are in.
        poses: one 4x4 per input (None for an input left out).
        rmse_m, overlap: per input, against its best partner under the final poses (NaN / 0 for an
            input left out).
        edges: the pairs used in the graph.
        failed: indices of inputs that overlap no other.
        warnings: what the user should know (a direction left to the prior, a dropped pair).
        timings_s: seconds per step.
        sigma_m, sigma_deg: per input, the 1-sigma of the head position (x, y, z, m) and of the
            rotation (about x, y, z, deg); None where unknown (an input left out).
        unconstrained: per input, the axes (``x y z rx ry rz``) left to the prior.
        links: every candidate pair tried: inputs, kept, reason, matrix, rmse, overlap, strength,
            free axes, residual after the solve.
        parts: the graph's connected parts (input indices), largest first.
        candidates: how many pairs were tried.
        variance_factor: per part, chi^2 / redundancy of the solve.
        contradictions: priors the overlap contradicts, and positions whose priors put them at one
            spot while their scans do not overlap.
        loop_check: what the loops hold (:func:`loop_check`), None without a loop.
    """

    reference: int
    poses: list
    rmse_m: list
    overlap: list
    edges: list[Edge]
    failed: list[int]
    warnings: list[str] = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)
    sigma_m: list = field(default_factory=list)
    sigma_deg: list = field(default_factory=list)
    unconstrained: list = field(default_factory=list)
    links: list = field(default_factory=list)
    parts: list = field(default_factory=list)
    candidates: int = 0
    variance_factor: list = field(default_factory=list)
    contradictions: list = field(default_factory=list)
    loop_check: dict | None = None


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
            seed: int, icp_points: int = 30_000, viewpoint=None, range_weight: bool | str = False,
            min_planarity: float = MIN_PLANARITY) -> Prepared:
    """Sample a cloud, find its planes, build its ICP target (normals towards ``viewpoint``, the
    sensor origin in the cloud's frame, where given)."""
    ds = voxel_downsample(points, voxel_m)
    if len(ds) < 10:
        raise InputError(f"has only {len(ds)} distinct points at {voxel_m:.3g} m", key="points")
    rng = np.random.default_rng(seed)
    from scipy.spatial import cKDTree

    order = rng.permutation(len(ds))
    target = Target.build(ds, normal_voxel_m=cell_m, viewpoint=viewpoint, range_weight=range_weight,
                          min_planarity=min_planarity)
    edges = edge_points(target)
    picked, moved = ds[order[:sample]], ds[order[:icp_points]]
    return Prepared(ds, target, _planes_of(ds, voxel_m), picked, has_pose, moved, edges,
                    cKDTree(edges) if len(edges) else None, target.normals_at(picked), target.normals_at(moved))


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



def _hold_free(pose: np.ndarray, init: np.ndarray, constraint) -> np.ndarray:
    """``pose`` with its motion from ``init`` removed along the free directions (for an ICP that
    cannot solve in a subspace itself)."""
    from lvlgpu.register.posegraph import exp6, vec

    delta = vec(pose @ invert_pose(init))
    a = constraint.scaling
    scaled = np.linalg.solve(a, delta)
    free = constraint.free_vectors
    scaled = scaled - free @ (free.T @ scaled)
    return exp6(a @ scaled) @ init


def edge_information(res, points: np.ndarray, *, patch_m: float, floor_m: float,
                     weak: float = 0.0, free_below: float = CONSTRAINED_MIN) -> tuple[np.ndarray, object]:
    """The information an ICP result gives the pose graph, and its constraint analysis.

    The normal matrix counts every correspondence as an independent measurement with the
    residuals' spread; neighbouring points share their errors (the triangulation's bias varies
    slowly over a wall), so the count is that of ``patch_m`` cells holding inliers, not of points.
    Even so a pair is not registered better than its sampling allows: along every constrained
    direction the 1-sigma is at least ``floor_m`` (a turn: floor_m / L, L the overlap's spread).
    Measured on the 30-position building: without the floor 72 % of the positions were within
    2 sigma of the truth (the errors are the scans' bias, which the residuals do not show).
    Free directions get no information (:meth:`Constraint.project_information`).
    """
    inliers = points[res.mask] if res.mask is not None else points
    centre, scale = spread(apply_pose(res.pose, inliers))
    # which directions are held: where the surfaces face (the unweighted matrix), not their noise
    plain = res.information if getattr(res, "plain", None) is None else res.plain
    constraint = analyse(plain, res.inliers, centre, scale, threshold=free_below)
    patches = len(np.unique(voxel_keys(inliers, patch_m))) if len(inliers) else 1
    per_patch = max(1.0, res.inliers / max(patches, 1))
    sigma2 = max(res.rmse_m, 1e-4) ** 2 * per_patch
    info = constraint.project_information(res.information) / sigma2
    a = constraint.scaling
    if weak > 0:
        # a direction held weakly (few far surfaces: a corridor's end walls, the tilt from a band of
        # wall) is held with their bias too: its sigma grows as sqrt(weak / eigenvalue)
        v = constraint.vectors
        f = np.sqrt(np.clip(constraint.eigenvalues / weak, 0.0, 1.0))
        hs = v.T @ (a.T @ info @ a) @ v
        hs = (f[:, None] * hs * f[None, :])
        a_inv = np.linalg.inv(a)
        info = a_inv.T @ (v @ hs @ v.T) @ a_inv
        info = 0.5 * (info + info.T)
    # cap the information in the centred, scaled frame (metres along every axis there)
    w, v = np.linalg.eigh(0.5 * (a.T @ info @ a + (a.T @ info @ a).T))
    w = np.minimum(np.maximum(w, 0.0), 1.0 / floor_m ** 2)
    a_inv = np.linalg.inv(a)
    capped = a_inv.T @ (v * w) @ v.T @ a_inv
    return 0.5 * (capped + capped.T), constraint


def register_pair(tgt: Prepared, src: Prepared, *, voxel_m: float, cell_m: float,
                  settings: RegisterSettings, label: str = "") -> tuple[Edge | None, dict]:
    """src -> tgt: coarse candidates, quick ICP of each, full ICP of the best. None: no overlap.

    Returns:
        (edge or None, what was found: overlap, rmse_m, reason when no edge).
    """
    init = np.eye(4) if (src.has_pose and tgt.has_pose) else None
    cands, _ = coarse_candidates(src.planes, tgt.planes, src.sample, tgt.sample, cell_m=cell_m, init=init,
                                 max_rotation_deg=settings.max_rotation_deg,
                                 max_shift_m=settings.max_shift_m, top=settings.refine)
    from_planes = [True] * len(cands)
    if init is not None and not any(np.allclose(p, init) for p, _ in cands):
        cands.append((init, 0.0))
        from_planes.append(False)
    if not cands:
        return None, {"reason": "no plane pairs to align and no initial pose", "overlap": 0.0}
    inlier = 2 * voxel_m
    subspace = settings.icp != "small_gicp"
    # two scan sets: a direction held by a few per cent of the normals (a corridor's far end walls,
    # a door's jambs along it) is left to the priors and the other links in the graph; the ICP
    # still uses them (held at a prior 15 cm off, the jambs and openings would bias the rest)
    free_below = settings.free_below_posed if init is not None else CONSTRAINED_MIN
    # a pose from plane pairs is within about a cell; the scan.toml pose alone may be 10 deg off.
    # Wide correspondence distances on a close pose let it slide onto the wrong surface.
    near, far = [cell_m, cell_m / 2], [3 * cell_m, 1.5 * cell_m, cell_m, cell_m / 2]
    sn, fn = src.sample_normals, src.icp_normals  # None without a viewpoint: no normal check
    quick = [point_to_plane_icp(src.sample, tgt.target, pose, max_dist_m=near if planes else far, inlier_m=inlier,
                                iterations=10, method=settings.icp, subspace=subspace, source_normals=sn)
             for (pose, _), planes in zip(cands, from_planes)]
    # the overlap of all points, plus that of the edge points (see edge_points)
    scores = [evaluate(src.sample, tgt.target, q.pose, cell_m, inlier, source_normals=sn).overlap
              + edge_overlap(src, tgt, q.pose, cell_m) for q in quick]
    best = quick[int(np.argmax(scores))]
    # the quick ICP ran both stages already: the fine one needs only the last, on more points
    fine = point_to_plane_icp(src.icp_points, tgt.target, best.pose, max_dist_m=[cell_m / 2],
                              inlier_m=inlier, iterations=30, method=settings.icp, subspace=subspace,
                              source_normals=fn)
    final = evaluate(src.icp_points, tgt.target, fine.pose, cell_m / 2, inlier, source_normals=fn)
    share = shared(src, tgt, final, fine.pose, cell_m=cell_m, inlier_m=inlier, settings=settings)
    log.debug("%s: %d candidates, coarse score %.3f, overlap %.3f, rmse %.4f m", label, len(cands),
              cands[0][1], share, final.rmse_m)
    found = {"overlap": float(share), "rmse_m": float(final.rmse_m)}
    least = settings.min_overlap_posed if init is not None else settings.min_overlap
    if share < least:
        found["reason"] = (f"overlap {share:.2f} below {least:.2f}: they share almost nothing" if init is not None
                           else f"overlap {share:.2f} below {least:.2f}")
        return None, found
    info, constraint = edge_information(final, src.icp_points, patch_m=5 * cell_m, floor_m=voxel_m / 10,
                                        weak=settings.weak_constraint)
    if init is not None and not constraint.constrained.all():
        # the coarse pose moved the free directions too (a triad of slightly tilted planes): put
        # them back where the prior has them and let ICP settle the constrained ones again
        held = _hold_free(final.pose, init, constraint)
        if subspace:
            held = point_to_plane_icp(src.icp_points, tgt.target, held, max_dist_m=[cell_m / 2], inlier_m=inlier,
                                      iterations=30, method=settings.icp, subspace=True, source_normals=fn).pose
        final = evaluate(src.icp_points, tgt.target, held, cell_m / 2, inlier, source_normals=fn)
        share = shared(src, tgt, final, held, cell_m=cell_m, inlier_m=inlier, settings=settings)
    if free_below != CONSTRAINED_MIN:
        info, constraint = edge_information(final, src.icp_points, patch_m=5 * cell_m, floor_m=voxel_m / 10,
                                            weak=settings.weak_constraint, free_below=free_below)
    elif init is not None and not constraint.constrained.all():
        info, constraint = edge_information(final, src.icp_points, patch_m=5 * cell_m, floor_m=voxel_m / 10,
                                            weak=settings.weak_constraint)
    centre = constraint.centre
    found["overlap"] = float(share)
    if init is not None and share < settings.weak_overlap:
        # a weak link: its few shared surfaces may be a door's reveal or a far wall seen edge-on;
        # it joins the graph with a larger sigma, and the graph judges it with the others
        info = info * (share / settings.weak_overlap) ** 2
        found["weak"] = True
    return Edge(-1, -1, final.pose, info, share, final.rmse_m, tuple(constraint.free_axes()),
                constraint.strength, centre, constraint), found


def shared(src: Prepared, tgt: Prepared, final, pose: np.ndarray, *, cell_m: float, inlier_m: float,
           settings: RegisterSettings) -> float:
    """The share of src's points on tgt's surfaces under ``pose`` (what the overlap floor judges).

    ``final`` counts a point with a target point within cell / 2 (the fine ICP's reach). A rotary
    head's cloud is vertical lines 360 / K degrees apart: at the test scanner's 2 deg they are
    14 cm apart at 4 m, so a point of another position that falls between two lines is farther
    than that from both, though on the same wall. With ``settings.line_reach`` two scan sets'
    points count within a whole cell of a target point (the point-to-plane residual and the
    normal check still hold), which is what the share says on lines: measured on the office's
    test-scanner campaigns, a doorway and the room beside it share 0.10 at cell / 2 and 0.19 at a
    cell, the same as two ±45-deg scans of them.
    """
    if not (settings.line_reach and src.has_pose and tgt.has_pose and src.icp_normals is not None):
        return float(final.overlap)
    wide = evaluate(src.icp_points, tgt.target, pose, cell_m, inlier_m, source_normals=src.icp_normals)
    return float(max(wide.overlap, final.overlap))


def prior_overlap(a: Prepared, b: Prepared, *, cell_m: float, scorers: dict | None = None) -> float:
    """Two-way share of occupied ``cell_m`` cells two posed clouds share where their priors place them
    (``scorers``: a cache of each cloud's occupancy, by id)."""
    from lvlgpu.register.coarse import OccupancyScorer, _two_way

    lo = np.maximum(a.sample.min(axis=0), b.sample.min(axis=0)) - cell_m
    hi = np.minimum(a.sample.max(axis=0), b.sample.max(axis=0)) + cell_m
    if np.any(lo > hi):  # boxes apart: nothing shared
        return 0.0
    scorers = {} if scorers is None else scorers
    for p in (a, b):
        if id(p) not in scorers:
            scorers[id(p)] = OccupancyScorer(p.sample, cell_m)
    eye = np.eye(4)[None]
    return float(_two_way(eye, scorers[id(a)], scorers[id(b)], a.sample, b.sample)[0])


def candidate_pairs(prepared: list[Prepared], *, cell_m: float, keep: int, minimum: float
                    ) -> tuple[list[tuple[int, int]], dict]:
    """The pairs worth registering: every pair with a bare cloud; posed pairs by prior overlap.

    Each posed position keeps its ``keep`` best partners whose prior overlap is at least
    ``minimum``; the union of those is the candidate set (about ``keep`` n pairs, not n^2 / 2).
    The test itself is a box check and two sorted lookups of 3000 points a pair (each cloud's
    occupied cells are built once).

    Returns:
        (sorted (i, j) pairs with i < j, {(i, j): prior overlap} of the posed pairs scored).
    """
    n = len(prepared)
    scores: dict[tuple[int, int], float] = {}
    pairs: set[tuple[int, int]] = set()
    scorers: dict = {}
    for i in range(n):
        for j in range(i + 1, n):
            if prepared[i].has_pose and prepared[j].has_pose:
                scores[(i, j)] = prior_overlap(prepared[i], prepared[j], cell_m=cell_m, scorers=scorers)
            else:
                pairs.add((i, j))
    for k in range(n):
        mine = sorted(((s, p) for p, s in scores.items() if k in p and s >= minimum), reverse=True)
        pairs.update(p for _, p in mine[:keep])
    return sorted(pairs), scores


def bridging_pairs(n: int, edges: list[Edge], scores: dict, tried: set, *, minimum: float,
                   per_gap: int = 2) -> list[tuple[int, int]]:
    """Pairs that may join the graph's parts: for each two parts, the ``per_gap`` untried posed
    pairs across them with the best prior overlap (at least ``minimum``).

    Each position keeps only its best few partners, so two neighbours on either side of a door may
    each prefer the positions of their own room and the chain breaks there; these pairs are tried
    next, until the parts join or no pair across them is left.
    """
    parts = components(n, edges)
    if len(parts) < 2:
        return []
    part_of = {k: p for p, part in enumerate(parts) for k in part}
    best: dict[tuple[int, int], list] = {}
    for (i, j), score in scores.items():
        a, b = sorted((part_of[i], part_of[j]))
        if a != b and score >= minimum and (i, j) not in tried:
            best.setdefault((a, b), []).append((score, (i, j)))
    out = []
    for gap in best.values():
        out += [p for _, p in sorted(gap, reverse=True)[:per_gap]]
    return sorted(set(out))


def _map(fn, items: list, *, workers: int = 1, client=None) -> list:
    """fn over items: in order, on ``workers`` local threads (the KD-tree queries and numpy's
    kernels release the GIL) or on a Dask cluster."""
    if client is not None:
        futures = client.map(fn, items, pure=False)
        return client.gather(futures)
    if workers > 1 and len(items) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(fn, items))
    return [fn(x) for x in items]


def _prepare_task(args) -> Prepared:
    points, kw = args
    return prepare(points, **kw)


def _pair_task(args):
    tgt, src, kw = args
    return register_pair(tgt, src, **kw)


def scale_length(clouds: list[np.ndarray], priors: list) -> float:
    """The length the voxel and the cell scale with (D / 350, D / 70).

    Bare clouds: the first cloud's diagonal (the box of 98 % of its points). Scan sets: three times
    the median distance from the heads to their points (the median over the positions): a room's
    diagonal for a position in a room (7.1 m against 7.8 m for the simulated room), where the
    diagonal of a building position that sees through its doors is twice that and its voxels too
    coarse for the tilt (measured: 0.27 deg against 0.05 deg on a ring of rooms).
    """
    medians = [float(np.median(np.linalg.norm(np.asarray(c[:: max(1, len(c) // 20000)], np.float64)
                                             - np.asarray(p.position_m), axis=1)))
               for c, p in zip(clouds, priors) if p is not None]
    if not medians:
        return cloud_diagonal(clouds[0])
    return 3.0 * float(np.median(medians))


def _prior_scale(prior: Prior) -> np.ndarray:
    """The prior's 1-sigma per axis (AXES order: rx, ry, rz in deg; x, y, z in m)."""
    return np.r_[np.degrees(prior.rotation_sigma_rad), prior.position_sigma]


def register_clouds(clouds: list[np.ndarray], *, has_pose: list[bool] | None = None,
                    priors: list[Prior | None] | None = None, names: list[str] | None = None,
                    settings: RegisterSettings | None = None, workers: int = 1, client=None) -> Registration:
    """Register several clouds of one place, or of a building.

    Args:
        clouds: (N_k, 3) points of each input, metres.
        has_pose: per input, whether its cloud is already placed (scan.toml); two placed clouds
            start from the identity between them. Default: those with a prior.
        priors: per input, its scan.toml prior (:class:`~lvlgpu.register.posegraph.Prior`) or
            None. A placed input without one gets the default sigmas at its cloud's centroid.
        names: per input, the name used in warnings.
        settings: :class:`RegisterSettings`.
        workers: local threads for the clouds and the pairs.
        client: a ``distributed.Client`` to run them on instead.

    Returns:
        A :class:`Registration`: the pose of each input in the reference input's frame.
    """
    settings = settings or RegisterSettings()
    require_scipy()
    n = len(clouds)
    if n < 2:
        raise InputError(f"needs at least two inputs, got {n}", key="INPUT")
    priors = [None] * n if priors is None else list(priors)
    if has_pose is None:
        has_pose = [p is not None for p in priors]
    has_pose = list(has_pose)
    given = [p is not None for p in priors]
    for k in range(n):
        if has_pose[k] and priors[k] is None:
            priors[k] = Prior(tuple(float(v) for v in np.asarray(clouds[k], np.float64).mean(axis=0)))
        if not has_pose[k]:
            priors[k] = None
    names = [str(k) for k in range(n)] if names is None else list(names)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    diag = scale_length(clouds, priors)
    voxel = settings.voxel_m or diag / 350.0
    cell = settings.cell_m or diag / 70.0
    # a prior the caller gave is a sensor's station (scan.toml's head, an E57 scan's pose); one made
    # here from a cloud's centroid is not, and its cloud's normals stay unoriented (no check)
    viewpoints = [priors[k].position_m if settings.oriented_normals and has_pose[k] and given[k] else None
                  for k in range(n)]
    tasks = [(np.asarray(c, np.float64), {"has_pose": p, "voxel_m": voxel, "cell_m": cell, "sample": settings.sample,
                                          "seed": settings.seed + k, "icp_points": settings.icp_points,
                                          "viewpoint": viewpoints[k], "range_weight": settings.range_weight,
                                          "min_planarity": settings.min_planarity})
             for k, (c, p) in enumerate(zip(clouds, has_pose))]
    prepared = _map(_prepare_task, tasks, workers=workers, client=client)
    timings["prepare_s"] = time.perf_counter() - t

    t = time.perf_counter()
    pairs, prior_scores = candidate_pairs(prepared, cell_m=max(3 * cell, 0.3), keep=settings.candidates,
                                          minimum=settings.candidate_min)
    timings["candidates_s"] = time.perf_counter() - t
    t = time.perf_counter()
    kw = {"voxel_m": voxel, "cell_m": cell, "settings": settings}
    source = client.scatter(prepared, broadcast=False) if client is not None else prepared
    edges: list[Edge] = []
    links: list[dict] = []
    tried: set[tuple[int, int]] = set()
    while pairs:
        items = [(source[i], source[j], {**kw, "label": f"{names[j]} -> {names[i]}"}) for i, j in pairs]
        results = _map(_pair_task, items, workers=workers, client=client)
        tried.update(pairs)
        for (i, j), (edge, found) in zip(pairs, results):
            link = {"inputs": [i, j], "kept": edge is not None, "reason": found.get("reason"),
                    "overlap": found.get("overlap", 0.0), "rmse_m": found.get("rmse_m"),
                    "prior_overlap": prior_scores.get((i, j))}
            if edge is not None:
                edge = replace(edge, i=i, j=j)
                edges.append(edge)
                link.update(edge=edge)
            links.append(link)
        pairs = bridging_pairs(n, edges, prior_scores, tried, minimum=settings.candidate_min)
    timings["pairs_s"] = time.perf_counter() - t
    pairs = sorted(tried)

    t = time.perf_counter()
    graph = solve_parts(n, edges, priors, names, settings=settings, voxel_m=voxel, links=links)
    timings["graph_s"] = time.perf_counter() - t
    poses, covariance, warnings = graph["poses"], graph["covariance"], graph["warnings"]
    kept_edges = graph["edges"]

    rmse, overlap = [float("nan")] * n, [0.0] * n
    for k in range(n):
        if poses.get(k) is None:
            continue
        mine = [e for e in kept_edges if k in (e.i, e.j)]
        if not mine:
            continue
        e = max(mine, key=lambda e: e.overlap)
        other = e.j if e.i == k else e.i
        rel = invert_pose(poses[other]) @ poses[k]
        res = evaluate(prepared[k].icp_points, prepared[other].target, rel, cell / 2, 2 * voxel,
                       source_normals=prepared[k].icp_normals)
        rmse[k], overlap[k] = res.rmse_m, res.overlap

    sigma_m, sigma_deg, unconstrained = [], [], []
    for k in range(n):
        if poses.get(k) is None:
            sigma_m.append(None)
            sigma_deg.append(None)
            unconstrained.append([])
            continue
        head = priors[k].position_m if priors[k] is not None else np.asarray(clouds[k], np.float64).mean(axis=0)
        sm, sd = head_sigmas(covariance[k], head)
        free = graph["free"].get(k, [])
        # a bare cloud's free axis has no sigma (nothing, not even a prior, bounds it): null
        sigma_m.append([None if a in free and priors[k] is None else float(v) for a, v in zip(AXES[3:], sm)])
        sigma_deg.append([None if a in free and priors[k] is None else float(v) for a, v in zip(AXES[:3], sd)])
        unconstrained.append(free)
    for w in warnings:
        log.warning("%s", w)
    t = time.perf_counter()
    check = loop_check(n, kept_edges, priors, names, poses, settings=settings, voxel_m=voxel)
    timings["loop_check_s"] = time.perf_counter() - t
    return Registration(graph["reference"], [poses.get(k) for k in range(n)], rmse, overlap, kept_edges,
                        graph["failed"], warnings, timings, sigma_m, sigma_deg, unconstrained, links,
                        graph["parts"], len(pairs), graph["variance_factor"], graph["contradictions"], check)


def loop_check(n: int, edges: list[Edge], priors: list, names: list[str], poses: dict, *,
               settings: RegisterSettings, voxel_m: float) -> dict | None:
    """How far the loops move the positions: the graph solved again on a chain alone.

    The chain is the spanning tree that joins positions nearest in input order first (the order a
    surveyor walks); the other links close loops. Solving without them (priors kept) shows the
    drift the loops take out: the largest head motion and turn between the two solutions.
    """
    parent = list(range(n))

    def root(k):
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    chain, loops = [], []
    for e in sorted(edges, key=lambda e: (abs(e.i - e.j), e.i)):
        a, b = root(e.i), root(e.j)
        if a == b:
            loops.append(e)
        else:
            parent[a] = b
            chain.append(e)
    if not loops:
        return None
    open_graph = solve_parts(n, chain, priors, names, settings=settings, voxel_m=voxel_m,
                             links=[{"inputs": [e.i, e.j], "kept": True} for e in chain])
    shift, turn = 0.0, 0.0
    for k, pose in open_graph["poses"].items():
        if poses.get(k) is None:
            continue
        head = np.asarray(priors[k].position_m if priors[k] is not None else (0.0, 0.0, 0.0), np.float64)
        moved = (pose[:3, :3] @ head + pose[:3, 3]) - (poses[k][:3, :3] @ head + poses[k][:3, 3])
        shift = max(shift, float(np.linalg.norm(moved)))
        turn = max(turn, rotation_angle_deg(pose[:3, :3].T @ poses[k][:3, :3]))
    return {"loop_links": [[e.i, e.j] for e in loops], "max_shift_m": shift, "max_turn_deg": turn}


def _solver(settings: RegisterSettings):
    from lvlgpu.register.gtsam_graph import gtsam_available, solve_graph_gtsam

    if settings.graph == "gtsam" or (settings.graph == "auto" and gtsam_available()):
        if not gtsam_available():
            raise BackendUnavailable("--graph gtsam needs GTSAM: pip install 'lvlgpu[register]'")
        return solve_graph_gtsam
    return solve_graph


def solve_parts(n: int, edges: list[Edge], priors: list, names: list[str], *, settings: RegisterSettings,
                voxel_m: float, links: list[dict]) -> dict:
    """Solve each connected part of the graph; drop disagreeing edges and contradicted priors.

    The reference is input 0 (the site frame) unless it overlaps nothing; then the lowest input of
    the largest part. A part without the reference is placed by its priors; a part with neither
    (bare clouds) cannot be placed in the reference frame and is left out, as is a single input
    that overlaps nothing. Dropping an edge may split a part: the parts are then found again.
    """
    solve = _solver(settings)
    max_edge_m = settings.max_edge_m or max(voxel_m, 0.03)
    link_of = {(lk["inputs"][0], lk["inputs"][1]): lk for lk in links}
    edges = list(edges)
    drop_warnings: list[str] = []
    dropped_priors: set[int] = set()
    prior_messages: list[dict] = []
    while True:
        parts = components(n, edges)
        # the first input is the site frame (CONVENTIONS.md) unless it overlaps nothing
        reference = 0 if any(0 in p and len(p) > 1 for p in parts) else parts[0][0]
        solved, split = [], False
        for part in parts:
            fixed = reference if reference in part else None
            part_priors = {k: priors[k] for k in part if priors[k] is not None and k not in dropped_priors}
            if (len(part) == 1 and fixed is None) or (fixed is None and not part_priors):
                solved.append((part, None, [], fixed))
                continue
            part_edges = [e for e in edges if e.i in part]
            start = {k: np.eye(4) for k in part_priors}
            if fixed is not None:
                start[fixed] = np.eye(4)
            init = spanning_tree_poses(n, part_edges, fixed if fixed is not None else min(part_priors), start=start)
            # not robust: a Cauchy pass here (solve(..., robust=True)) fixed the rotations of a sparse
            # campaign but let a partition's two faces shift a position of the 30-position one 12 cm
            sol = solve(init, part_edges, part_priors, fixed=fixed)
            worst, worst_score, loose = None, 1.0, []
            for e in part_edges:
                if settings.judge == "others":
                    # judged against the others: the graph solved without it (its own pull left out)
                    rest = [x for x in part_edges if x is not e]
                    alone = solve({k: v.copy() for k, v in sol.poses.items()}, rest, part_priors, fixed=fixed)
                    score, off = judge_edge(e, alone.poses[e.i], alone.poses[e.j], max_deg=settings.max_edge_deg,
                                            max_m=max_edge_m, weak=settings.weak_constraint,
                                            covariance=alone.covariance[e.i] + alone.covariance[e.j])
                elif settings.weak_constraint > 0:
                    score, off = judge_edge(e, sol.poses[e.i], sol.poses[e.j], max_deg=settings.max_edge_deg,
                                            max_m=max_edge_m, weak=settings.weak_constraint)
                else:  # the overlap centre's motion and turn along the constrained axes
                    rot, shift = edge_residual(e, sol.poses[e.i], sol.poses[e.j])
                    score, off = max(rot / settings.max_edge_deg, shift / max_edge_m), None
                if score > worst_score:
                    worst, worst_score = e, score
                if off is not None:
                    loose.append((e, off))
            if worst is None and loose:
                # the graph disagrees with these edges only along directions they hold weakly (a
                # corridor pair along the corridor): those are left to the other links and the
                # priors, and each edge keeps what it says across them
                for e, off in loose:
                    held, info = release(e.constraint, e.information, off)
                    new = replace(e, information=info, constraint=held, free=tuple(held.free_axes()),
                                  strength=held.strength)
                    edges = [new if x is e else x for x in edges]
                    link = link_of[(e.i, e.j)]
                    link["edge"] = new
                    link.setdefault("released", []).extend(_direction_words(e.constraint, off))
                    log.info("%s -> %s: %s left to the other links (held weakly, disagreed)", names[e.j],
                             names[e.i], ", ".join(_direction_words(e.constraint, off)))
                split = True
                break
            if worst is not None:  # a wrong match pulls every pose: drop the worst, solve again
                edges = [e for e in edges if e is not worst]
                link = link_of[(worst.i, worst.j)]
                link["kept"], link["reason"] = False, "disagrees with the other pairs and the priors (a wrong match)"
                drop_warnings.append(f"{names[worst.j]} -> {names[worst.i]}: disagrees with the other pairs (a "
                                     f"wrong match, overlap {worst.overlap:.2f}); left out of the pose graph")
                split = True
                break
            # a prior the overlap puts far from scan.toml: the scan.toml pose is wrong, not the data
            bad = [k for k, r in sol.prior_residuals.items() if np.linalg.norm(r) > settings.max_prior_sigmas
                   and (fixed is not None or len(part_priors) > 1) and len(part) > 1]
            if bad:
                for k in bad:
                    dropped_priors.add(k)
                    pos = np.asarray(priors[k].position_m)
                    moved = sol.poses[k][:3, :3] @ pos + sol.poses[k][:3, 3]
                    turn = np.degrees(np.linalg.norm(sol.prior_residuals[k][:3] * priors[k].rotation_sigma_rad))
                    msg = (f"{names[k]}: the overlap puts it {np.linalg.norm(moved - pos):.2f} m and {turn:.1f} deg "
                           f"from its scan.toml pose (more than {settings.max_prior_sigmas:g} sigma): scan.toml "
                           "is wrong there; its pose is taken from the overlap alone")
                    drop_warnings.append(msg)
                    prior_messages.append({"inputs": [k], "message": msg})
                split = True
                break
            solved.append((part, sol, part_edges, fixed))
        if not split:
            break

    poses: dict[int, np.ndarray] = {}
    covariance: dict[int, np.ndarray] = {}
    failed, warnings, factors = [], list(drop_warnings), []
    free: dict[int, list[str]] = {}
    kept: list[Edge] = []
    for part, sol, part_edges, fixed in solved:
        if sol is None:
            failed.extend(part)
            continue
        factors.append({"inputs": part, "variance_factor": round(float(sol.variance_factor), 4),
                        "redundancy": int(sol.redundancy)})
        kept += part_edges
        for k in part:
            poses[k] = sol.poses[k]
            covariance[k] = sol.covariance[k]
            free[k] = _free_axes(k, sol, priors[k], part_edges, fixed)
        for e in part_edges:
            rot, shift = edge_residual(e, sol.poses[e.i], sol.poses[e.j])
            link_of[(e.i, e.j)].update(residual_deg=rot, residual_m=shift)
        if fixed is None:
            warnings.append(f"{', '.join(names[k] for k in part)}: overlap(s) none of the reference part; "
                            "placed by scan.toml alone relative to it")
    for k in sorted(free):
        if free[k]:
            how = "kept from scan.toml" if priors[k] is not None else "searched by overlap (no scan.toml pose)"
            warnings.append(f"{names[k]}: {describe_free(free[k])} not constrained by the overlap: {how}")
    if len(parts) > 1:
        warnings += _part_reasons(parts, reference, names, link_of)
    contradictions = prior_messages + _spot_contradictions(priors, names, link_of, warnings)
    return {"poses": poses, "covariance": covariance, "failed": sorted(failed), "warnings": warnings,
            "edges": kept, "free": free, "parts": parts, "reference": reference,
            "variance_factor": factors, "contradictions": contradictions}


def judge_edge(e: Edge, xi: np.ndarray, xj: np.ndarray, *, max_deg: float, max_m: float,
               weak: float, covariance: np.ndarray | None = None) -> tuple[float, np.ndarray | None]:
    """How an edge agrees with the poses ``xi``, ``xj`` the rest of the graph gives, along the
    directions it constrains only.

    The residual (the edge's pose against the graph's) is split along the edge's eigen-directions
    (:func:`lvlgpu.register.degeneracy.residual_components`: a turn about the overlap's centre
    times its spread, metres; a shift, metres) and each compared with ``max_deg`` / ``max_m``, or
    with 3 sigma of where the rest puts it where that is larger (``covariance``: the two nodes'
    (6, 6) covariances summed, left perturbations in the site frame): where only the priors place
    two positions relative to each other, a link that disagrees with them by less than their
    sigma agrees.

    Returns:
        (score, loose): the largest ratio along the strongly constrained directions (over 1: the
        edge disagrees where it is sure, a wrong match); and (6,) bool the weakly constrained
        directions (scaled eigenvalue below ``weak``) where it disagrees, or None.
    """
    if e.constraint is None:  # an edge made elsewhere: its overlap centre's motion, free axes left out
        rot, shift = edge_residual(e, xi, xj)
        return max(rot / max_deg, shift / max_m), None
    c = e.constraint
    from lvlgpu.register.posegraph import vec

    comp = residual_components(c, vec(e.pose @ invert_pose(xj) @ xi))
    limit = np.where(is_rotation(c), np.radians(max_deg) * c.scale_m, max_m)
    if covariance is not None:
        from lvlgpu.register.posegraph import adjoint

        ad = adjoint(invert_pose(xi))  # the site frame's perturbations into the edge's frame i
        m = c.vectors.T @ np.linalg.inv(c.scaling) @ ad
        sigma = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", m, covariance, m), 0.0))
        limit = np.maximum(limit, 3.0 * sigma)
    ratio = np.abs(comp) / limit
    strong = c.constrained & (c.eigenvalues >= weak)
    off = c.constrained & (c.eigenvalues < weak) & (ratio > 1.0)
    return (float(ratio[strong].max()) if strong.any() else 0.0), (off if off.any() else None)


def _direction_words(c, directions: np.ndarray) -> list[str]:
    """Eigen-directions in words: the axis each lies closest to (its largest share)."""
    out = []
    for k in np.flatnonzero(directions):
        v = c.vectors[:, k] ** 2
        out.append(WORDS[AXES[int(np.argmax(v))]])
    return out


def _part_reasons(parts: list[list[int]], reference: int, names: list[str], link_of: dict) -> list[str]:
    """For each part of a graph in several: which links to the rest were tried, and why each
    failed, in words."""
    out = []
    for part in parts:
        inside = set(part)
        tried = [(i, j, lk) for (i, j), lk in sorted(link_of.items()) if (i in inside) != (j in inside)]
        who = ", ".join(names[k] for k in part) if len(part) <= 6 else f"{names[part[0]]} and {len(part) - 1} more"
        what = "the reference part" if reference in inside else "a part"
        if not tried:
            out.append(f"{who} ({what}): no link to the rest was tried: their scan.toml poses put no "
                       "shared surfaces within reach of another part's")
            continue
        why = "; ".join(f"{names[j]} -> {names[i]}: {_in_words(lk)}" for i, j, lk in tried)
        out.append(f"{who} ({what}): links to the rest tried and failed: {why}")
    return out


def _in_words(link: dict) -> str:
    reason = link.get("reason") or "not kept"
    if "disagrees" in reason:
        return f"overlap {link.get('overlap', 0.0):.2f}, but its pose disagrees with the other links and the priors"
    return reason


def _free_axes(k: int, sol, prior: Prior | None, edges: list[Edge], fixed: int | None) -> list[str]:
    """The axes of input k left to its prior: where the solution's 1-sigma is still over 70 % of
    the prior's (the data narrowed it by less than that); for a bare cloud, the axes every one of
    its edges leaves free."""
    if k == fixed:
        return []
    if prior is None:
        mine = [set(e.free) for e in edges if k in (e.i, e.j)]
        return sorted(set.intersection(*mine), key=AXES.index) if mine else []
    sm, sd = head_sigmas(sol.covariance[k], prior.position_m)
    ratio = np.concatenate([sd, sm]) / _prior_scale(prior)
    return [a for a, r in zip(AXES, ratio) if r > 0.7]


def _spot_contradictions(priors: list, names: list[str], link_of: dict, warnings: list[str]) -> list[dict]:
    """Two positions whose scan.toml puts them at one spot (heads within 3 sigma) should see the
    same surfaces; where their pair gave no overlap, one of the priors is wrong. Reported, and
    nothing is averaged: the two are not joined."""
    out = []
    for (i, j), link in sorted(link_of.items()):
        if link["kept"] or priors[i] is None or priors[j] is None or link.get("edge") is not None:
            continue
        d = float(np.linalg.norm(np.subtract(priors[i].position_m, priors[j].position_m)))
        if d <= 3 * np.hypot(priors[i].sigma_m, priors[j].sigma_m):
            msg = (f"{names[i]} and {names[j]}: scan.toml puts them {d:.2f} m apart, but their scans do not "
                   "overlap: one of the two scan.toml poses is wrong (not averaged)")
            warnings.append(msg)
            out.append({"inputs": [i, j], "prior_distance_m": d, "message": msg})
    return out
def merge_clouds(clouds: list[np.ndarray], poses: list, colors: list | None = None, *,
                 voxel_m: float | None = None):
    """Every point of every placed input, in the reference frame; thinned where positions overlap.

    With ``voxel_m`` a voxel that points of several inputs fall into keeps the points of one of
    them only (the one with the most points there: the closest, densest view), so a wall seen from
    five positions is not five times as dense; a voxel only one input sees is left whole.

    Returns:
        (points float64, colors uint8 or None, source int32): ``source`` is the input index.
    """
    keep = [k for k, p in enumerate(poses) if p is not None]
    pts = np.concatenate([apply_pose(poses[k], clouds[k]) for k in keep])
    src = np.concatenate([np.full(len(clouds[k]), k, np.int32) for k in keep])
    cols = None
    if colors is not None and all(colors[k] is not None for k in keep):
        cols = np.concatenate([np.asarray(colors[k], np.uint8) for k in keep])
    if voxel_m is not None and len(pts):
        mask = thin_overlaps(pts, src, voxel_m)
        pts, src = pts[mask], src[mask]
        cols = None if cols is None else cols[mask]
    return pts, cols, src


def thin_overlaps(points: np.ndarray, source: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N,) bool: in each voxel, the points of the source with the most points there."""
    cells = voxel_keys(points, voxel_m)
    # count points per (cell, source); the winner of each cell is the source with the largest count
    pair_keys, pair_inverse, pair_counts = np.unique(np.stack([cells, source.astype(np.int64)], 1), axis=0,
                                                     return_inverse=True, return_counts=True)
    order = np.lexsort((-pair_counts, pair_keys[:, 0]))  # by cell, largest count first
    first = np.ones(len(order), bool)
    first[1:] = pair_keys[order[1:], 0] != pair_keys[order[:-1], 0]
    winner = np.zeros(len(pair_keys), bool)
    winner[order[first]] = True
    return winner[pair_inverse.ravel()]
