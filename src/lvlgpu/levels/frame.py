"""The cloud's frame in 3-D: the up direction and every family of plane directions (an Atlanta world).

R(h, v) has two degrees of freedom and one family of walls; real clouds come in any frame (a
Kinect's y is down, a registered scan sits in a site frame) and real rooms have walls at any angle,
chamfers, ramps and slanted panels. This finds, from the cloud itself:

* the **up** direction u (any direction, not only near z);
* any number of horizontal **wall** directions (normals perpendicular to u), not necessarily at
  right angles to each other;
* **slanted** directions: planes in no family (a ramp, a panel, a sloped ceiling).

Method (host numpy for the small steps, the backend for the scoring):

1. normals: the points are binned into voxels (``normal_voxel_m``); each voxel's covariance
   (sums by ``np.bincount``) gives a normal and a planarity; planar voxels vote, one vote each
   (an even weight per area whatever the scanner's density);
2. modes on the sphere of normals (axial: n and -n are one direction): votes are counted within
   ``mode_radius_deg`` of a Fibonacci grid of directions; the best is refined by a mean shift
   (principal axis of the votes near it), its votes removed, and so on while a mode holds enough
   votes for a plane of ``min_area_m2``;
3. up: the mode (or the cross product of two modes) that most votes are parallel or perpendicular to
   (the input's z wins near-ties within 1 degree, so a z-up cloud keeps z; a cloud with no floor
   takes the walls' common perpendicular); every direction's sign is the cloud's own
   (:func:`lean`: a room's median sits low along up), so the frame moves with the cloud;
4. each direction is refined by the level-scanning sharpness of the points whose normals are near
   it (sum of squared level-histogram counts; the same score as :func:`find_rotation`), coarse to
   fine down to ``tolerance_deg``; wall directions are then made exactly perpendicular to up;
5. level frames: a rotation q = R p per group of directions, rows (x', y', z') = (wall, up x wall,
   up) for the walls (y' scanned where another wall family lies there) and z' = the normal for a
   slanted direction. A frame within ``hv_tolerance_deg`` of some R(h, v) is that R(h, v): a
   z-up cloud keeps the paper's rotation.

No direction is snapped to another one: two families are merged only when they are within the
search's own resolution (``merge_deg``), and the planes' normals are fitted to their points later.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from lvlgpu.backend import finite_rows, get_backend
from lvlgpu.errors import InputError
from lvlgpu.levels.rotation import _Sample, direction_scores, hv_of_matrix, rotation_matrix


@dataclass(frozen=True)
class Family:
    """One direction family: the planes whose normals are parallel to ``normal``.

    Attributes:
        id: index in :attr:`Frame.families` (planes.json's "family").
        kind: "up" (floors, ceilings, table tops), "wall" (perpendicular to up) or "slanted".
        normal: (3,) unit normal in input coordinates (for walls, exactly perpendicular to up).
        votes: planar voxels that voted for it (a measure of its area).
    """

    id: int
    kind: str
    normal: tuple[float, float, float]
    votes: int

    def to_json(self) -> dict:
        return {"id": self.id, "kind": self.kind, "normal": [float(v) for v in self.normal],
                "votes": int(self.votes)}


@dataclass(frozen=True)
class LevelFrame:
    """One levelled frame and the axes scanned in it.

    Attributes:
        matrix: (3, 3) float64 rotation, q = R p (rows: the levelled axes in input coordinates).
        axes: {axis name: family id} of the axes to scan.
        rotation_deg: (h, v) when the frame is exactly R(h, v); None otherwise.
    """

    matrix: np.ndarray
    axes: dict
    rotation_deg: tuple[float, float] | None


@dataclass(frozen=True, eq=False)
class Frame:
    """What :func:`find_frame` found.

    Attributes:
        up: (3,) unit up direction in input coordinates.
        families: the up family first (id 0), then the walls (largest first), then slanted ones.
        frames: the level frames, the dominant (up + largest wall family) first.
        timings_s: seconds per step.
    """

    up: np.ndarray
    families: list[Family]
    frames: list[LevelFrame]
    timings_s: dict = field(default_factory=dict)

    @property
    def rotation_deg(self) -> tuple[float, float]:
        """The dominant frame's R(h, v) (degrees), or the nearest R(h, v) where it is not one."""
        f = self.frames[0]
        return f.rotation_deg if f.rotation_deg is not None else hv_of_matrix(f.matrix)[0]

    def to_json(self) -> dict:
        """planes.json's "frame": the up vector and the families."""
        return {"up": [float(v) for v in self.up], "families": [f.to_json() for f in self.families]}


# ---------------------------------------------------------------------------------------------
# 1. normals of voxels


def voxel_normals(points: np.ndarray, voxel_m: float, *, min_points: int = 6,
                  max_flatness: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Normals of the planar voxels of a cloud, from per-voxel covariances.

    Args:
        points: (N, 3) float64 metres.
        voxel_m: voxel edge, metres.
        min_points: voxels with fewer points give no normal.
        max_flatness: a voxel is planar when its smallest covariance eigenvalue is at most this
            fraction of the middle one (and the middle one is not tiny: a line is not a plane).

    Returns:
        normals (M, 3) float64 unit vectors of the planar voxels, and the voxel index (N,) int64
        of every point into them (-1 for points of voxels that are not planar).
    """
    lo = points.min(axis=0)
    keys = np.floor((points - lo) / voxel_m).astype(np.int64)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    m = len(uniq)
    local = points - lo - keys * voxel_m  # small numbers: the covariance sums lose no precision
    cnt = np.bincount(inv, minlength=m).astype(np.float64)
    s = np.stack([np.bincount(inv, weights=local[:, a], minlength=m) for a in range(3)], 1)
    ss = np.empty((m, 3, 3))
    for a in range(3):  # six bincounts of products, not a loop over points
        for b in range(a, 3):
            ss[:, a, b] = ss[:, b, a] = np.bincount(inv, weights=local[:, a] * local[:, b], minlength=m)
    ok = cnt >= min_points
    mean = s[ok] / cnt[ok, None]
    cov = ss[ok] / cnt[ok, None, None] - mean[:, :, None] * mean[:, None, :]
    w, v = np.linalg.eigh(cov)
    planar = (w[:, 0] <= max_flatness * w[:, 1]) & (w[:, 1] > (0.1 * voxel_m) ** 2)
    normals = v[planar, :, 0]
    index = np.full(m, -1, np.int64)
    ids = np.flatnonzero(ok)[planar]
    index[ids] = np.arange(len(ids))
    return normals, index[inv]


SCAN_ALONG_M = 0.08  # the along-line baseline of a scan normal (rows a few mm apart: their noise)
SCAN_ACROSS_MAX_M = 0.6  # next-frame neighbours farther than this are across a depth edge
SCAN_NORMAL_POINTS = 50_000  # points given a scan normal (a share of a larger cloud)
SCAN_COPLANAR = 0.05  # the three lines' misfit, as a share of their spacing, that is still a plane


def scan_normals(points: np.ndarray, frame: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Surface normals of a rotary scan's cloud from its organisation (frame k, image row r).

    A rotary scan is sparse lines: one per frame, its points a few mm apart along the line, the
    lines 2-4 degrees apart (10-25 cm on a wall 3 m away). A voxel holding one line has no
    plane's covariance, but the point's neighbours in the frames before and after (the same
    row) do span the surface: the normal is (along the line) x (from the previous line to the
    next one). The three lines must lie on one plane (misfit within ``SCAN_COPLANAR`` of their
    spacing): at a corner or a depth edge the neighbours lie on another surface and the point gets
    no normal.

    Args:
        points: (N, 3) float64.
        frame, row: (N,) ints, each point's frame and image row (``cloud --extra``'s columns; a
            scan set's cloud carries them in ``CloudResult.extra``).

    Returns:
        (N, 3) float64 unit normals (axial, sign arbitrary); NaN rows where there is none (and
        for all but every k-th point of a cloud over SCAN_NORMAL_POINTS: a share is enough).
    """
    n_pts = len(points)
    out = np.full((n_pts, 3), np.nan)
    if n_pts < 3:
        return out
    f = np.asarray(frame, np.int64)
    r = np.asarray(row, np.int64)
    span = int(r.max()) + 2
    key = f * span + r
    order = np.argsort(key, kind="stable")
    skey = key[order]

    def at(k_frame, k_row, slack):
        """Index (into points) of the point at (frame, row), or the nearest row within slack; -1."""
        want = k_frame * span + k_row
        pos = np.searchsorted(skey, want)
        best = np.full(len(want), -1, np.int64)
        gap = np.full(len(want), slack + 1, np.int64)
        for cand in (pos - 1, pos):
            ok = (cand >= 0) & (cand < len(skey))
            c = np.clip(cand, 0, len(skey) - 1)
            d = np.abs(skey[c] - want)
            ok &= (skey[c] // span == k_frame) & (d <= slack) & (d < gap)
            best[ok], gap[ok] = order[c[ok]], d[ok]
        return best

    # the along-line baseline in rows: about SCAN_ALONG_M at the cloud's own row spacing
    probe = np.arange(0, n_pts, max(1, n_pts // 5000))
    nxt = at(f[probe], r[probe] + 1, 0)
    has = nxt >= 0
    if not has.any():
        return out
    step = float(np.median(np.linalg.norm(points[nxt[has]] - points[probe[has]], axis=1)))
    s = int(np.clip(round(SCAN_ALONG_M / max(step, 1e-6)), 1, 64))
    # every point of a small cloud, a share of a large one (a voxel's vote needs a few normals)
    q = np.arange(0, n_pts, max(1, n_pts // SCAN_NORMAL_POINTS))
    fq, rq = f[q], r[q]
    up_i, dn_i = at(fq, rq + s, s // 2), at(fq, rq - s, s // 2)
    prev_i, next_i = at(fq - 1, rq, 1), at(fq + 1, rq, 1)
    ok = (up_i >= 0) & (dn_i >= 0) & (prev_i >= 0) & (next_i >= 0)
    up_i, dn_i, prev_i, next_i = up_i[ok], dn_i[ok], prev_i[ok], next_i[ok]
    idx = q[ok]
    p = points[idx]
    along = points[up_i] - points[dn_i]
    to_prev, to_next = points[prev_i] - p, points[next_i] - p
    across = to_next - to_prev
    n = np.cross(along, across)
    norm = np.linalg.norm(n, axis=1)
    la, lc = np.linalg.norm(along, axis=1), np.linalg.norm(across, axis=1)
    good = (norm > 0.3 * la * lc) & (np.linalg.norm(to_prev, axis=1) <= SCAN_ACROSS_MAX_M) \
        & (np.linalg.norm(to_next, axis=1) <= SCAN_ACROSS_MAX_M)
    n = n / np.maximum(norm, 1e-300)[:, None]
    # the point itself on the plane of its two neighbours' lines (a corner puts it off)
    misfit = np.abs(np.einsum("ij,ij->i", n, to_next)) + np.abs(np.einsum("ij,ij->i", n, to_prev))
    good &= misfit <= SCAN_COPLANAR * lc + 0.004
    out[idx[good]] = n[good]
    return out


def scan_voxel_normals(points: np.ndarray, point_normals: np.ndarray, voxel_m: float, *, min_points: int = 4,
                       min_coherence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """One normal per voxel from the points' own normals (:func:`scan_normals`): the principal
    axis of their axial scatter, where they agree (its eigenvalue at least ``min_coherence`` of
    their count). The same contract as :func:`voxel_normals`: one vote per planar voxel.

    Returns:
        normals (M, 3) float64 of the planar voxels, and every point's voxel index into them (-1).
    """
    valid = np.all(np.isfinite(point_normals), axis=1)
    index = np.full(len(points), -1, np.int64)
    if not valid.any():
        return np.zeros((0, 3)), index
    pts, nrm = points[valid], point_normals[valid]
    keys = np.floor((pts - pts.min(axis=0)) / voxel_m).astype(np.int64)
    spn = keys.max(axis=0) + 1
    uniq, inv = np.unique((keys[:, 0] * spn[1] + keys[:, 1]) * spn[2] + keys[:, 2], return_inverse=True)
    m = len(uniq)
    cnt = np.bincount(inv, minlength=m).astype(np.float64)
    ss = np.empty((m, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            ss[:, a, b] = ss[:, b, a] = np.bincount(inv, weights=nrm[:, a] * nrm[:, b], minlength=m)
    ok = cnt >= min_points
    w, v = np.linalg.eigh(ss[ok])
    planar = w[:, 2] >= min_coherence * cnt[ok]
    normals = v[planar, :, 2]
    vox = np.full(m, -1, np.int64)
    ids = np.flatnonzero(ok)[planar]
    vox[ids] = np.arange(len(ids))
    index[valid] = vox[inv]
    return normals, index


# ---------------------------------------------------------------------------------------------
# 2. modes on the sphere


LARGE_FAMILY_SHARE = 0.05  # a direction with this share of the votes is a family, however few


def fibonacci_hemisphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit directions with z >= 0 (axial directions: one per +-pair)."""
    k = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def _principal_axis(vectors: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(vectors.T @ vectors)
    return v[:, -1]


def sphere_modes(normals: np.ndarray, *, min_votes: int, radius_deg: float = 4.0, grid: int = 2000,
                 max_modes: int = 16, tail_deg: float = 10.0, tail_ratio: float = 0.1,
                 large_share: float = LARGE_FAMILY_SHARE) -> list[tuple[np.ndarray, int]]:
    """Directions that many normals share (axial: n and -n vote alike), largest first.

    Greedy: the grid direction with most votes within ``radius_deg`` is refined by a mean shift
    (the principal axis of the votes within the radius, until it moves less than 0.01 degrees or
    20 steps), its votes (within 1.5 radius) are removed, and the next one is sought. A mode within
    ``tail_deg`` of a mode with more than 1 / ``tail_ratio`` times its votes is that mode's tail
    (voxels across edges and corners) and is dropped. A mode holding ``large_share`` of all the
    votes is kept whatever ``min_votes`` asks (an area threshold must not lose a family that is a
    large part of the cloud: a sparse scan's far walls give few votes).

    Returns:
        [(unit direction (3,), votes)] with votes >= ``min_votes`` (or that share).
    """
    if len(normals) == 0:
        return []
    min_votes = min(int(min_votes), max(3, int(math.ceil(large_share * len(normals)))))
    dirs = fibonacci_hemisphere(grid).astype(np.float32)
    n32 = normals.astype(np.float32)
    cos_r = math.cos(math.radians(radius_deg))
    near = np.abs(n32 @ dirs.T) >= cos_r  # (M, K) bool
    votes = near.sum(axis=0).astype(np.int64)
    alive = np.ones(len(normals), bool)
    modes, bands = [], []
    while len(modes) < max_modes:
        k = int(np.argmax(votes))
        if votes[k] < min_votes // 2:  # a grid cell sees part of a mode: its mean shift gathers the rest
            break
        m = dirs[k].astype(np.float64)
        for _ in range(20):  # mean shift on the axial votes; converges in a few steps
            sel = alive & (np.abs(normals @ m) >= cos_r)
            if not sel.any():
                break
            m_new = _principal_axis(normals[sel])
            if m_new @ m < 0:
                m_new = -m_new
            moved = math.degrees(math.acos(min(1.0, float(m_new @ m))))
            m = m_new
            if moved < 0.01:
                break
        members = alive & (np.abs(normals @ m) >= math.cos(math.radians(1.5 * radius_deg)))
        count = int(members.sum())
        if count == 0:  # the grid's votes were taken already: drop that cell and go on
            votes[k] = 0
            continue
        m = m / np.linalg.norm(m)
        # the tail of a larger mode's votes (voxels across an edge) is not a direction of its own
        tail = any(c * tail_ratio > count and _angle_deg(m, d) <= tail_deg for d, c in modes)
        if count >= min_votes and not tail and count < large_share * len(normals) \
                and _spread_mode(normals, m, radius_deg, count):
            tail = True  # a curved surface's band of normals, not a family
            bands.append(m)
        if count >= min_votes and not tail:
            modes.append((m, count))
        votes -= near[members].sum(axis=0)
        alive &= ~members
    return _without_band_ends(modes, bands, radius_deg, large_share * len(normals))


def _without_band_ends(modes: list, bands: list, radius_deg: float, large: float) -> list:
    """The modes less the ends of bands: a mode (under ``large`` votes) within 3 radii of a
    mode :func:`_spread_mode` found to be a band's point is that band's too (a band the box on a
    turntable interrupts ends in modes whose rings are one-sided). Families are never band points
    (office1's walls, the atlanta room's), so none of theirs is near one."""
    reach = math.cos(math.radians(3.0 * radius_deg))
    return [(m, c) for m, c in modes if c >= large or not any(abs(float(b @ m)) >= reach for b in bands)]


SPREAD_SHARE = 0.1  # a mode with this share of its votes again on both sides beyond it is a curve's band
SPREAD_BALANCE = 0.4  # ... and the sides within this ratio of each other (office1's walls: 0.25 is too loose)


def _spread_mode(others: np.ndarray, m: np.ndarray, radius_deg: float, count: int) -> bool:
    """Whether a mode is a point of a band of normals (a cylinder's: a turntable's rim, a
    column) rather than a family: beyond its votes (1.5 to 3 radii from it) the other normals
    hold at least :data:`SPREAD_SHARE` of its count on *both* sides along their main spread, the
    two sides within :data:`SPREAD_BALANCE` of each other (all
    the normals, those of modes taken before too: a band taken mode by mode stays a band).

    A plane family's normals are a concentration: what lies beyond it is a neighbouring family
    (on one side: the atlanta room's walls 11.5 degrees apart) or the thin tails of voxels across
    its edges. A cylinder's normals are spread evenly along a great circle, so each of its modes
    has as many beyond it on both sides; its slabs would cut tangent strips off the curve."""
    if len(others) == 0:
        return False
    cos_in, cos_out = math.cos(math.radians(1.5 * radius_deg)), math.cos(math.radians(3.0 * radius_deg))
    dot = others @ m
    ring = (np.abs(dot) < cos_in) & (np.abs(dot) >= cos_out)
    if np.count_nonzero(ring) < 2 * SPREAD_SHARE * count:
        return False
    v = others[ring] * np.sign(dot[ring])[:, None]
    d = v - (v @ m)[:, None] * m[None, :]  # the ring's offsets from the mode, in its tangent plane
    side = d @ _principal_axis(d)
    lo, hi = sorted((np.count_nonzero(side < 0), np.count_nonzero(side > 0)))
    # even on both sides, as a band is (a neighbouring family or an edge's tail is on one)
    return bool(lo >= SPREAD_SHARE * count and lo >= SPREAD_BALANCE * hi)


# ---------------------------------------------------------------------------------------------
# 3. up


def choose_up(modes: list[tuple[np.ndarray, int]], *, parallel_deg: float = 3.0,
              tie: float = 0.01) -> np.ndarray:
    """The up direction: the candidate most votes are parallel or perpendicular to.

    Candidates are the modes, the cross products of pairs of modes (walls without a floor) and the
    input's own z (a scan that sees one wall family and no floor: every wall is perpendicular to
    z and to each other wall's normal alike). Candidates within ``tie`` (fraction) of the best
    score are a tie: see below.
    """
    if not modes:
        return np.array([0.0, 0.0, 1.0])
    dirs = np.array([m for m, _ in modes])
    w = np.array([c for _, c in modes], np.float64)
    cands = [np.array([0.0, 0.0, 1.0])] + [d for d in dirs]
    for i in range(len(dirs)):
        for j in range(i + 1, len(dirs)):
            c = np.cross(dirs[i], dirs[j])
            if np.linalg.norm(c) > 0.2:
                cands.append(c / np.linalg.norm(c))
    cands = np.array(cands)
    dots = np.abs(cands @ dirs.T)
    s_par, s_perp = math.cos(math.radians(parallel_deg)), math.sin(math.radians(parallel_deg))
    score = ((dots >= s_par) | (dots <= s_perp)).astype(np.float64) @ w
    best = float(score.max())
    close = np.flatnonzero(score >= (1.0 - tie) * best)
    # a tie (a box room: every axis scores alike): the input's z where a candidate is within 1
    # degree of it (a z-up cloud keeps z), else the candidate with the most planes of its own (the
    # floor and ceiling of a room) -- a rule that moves with the cloud
    near_z = close[np.abs(cands[close, 2]) >= math.cos(math.radians(1.0))]
    if len(near_z):
        k = int(near_z[np.argmax(np.abs(cands[near_z, 2]))])
    else:
        own = (dots[close] >= s_par).astype(np.float64) @ w  # the votes parallel to each
        k = int(close[np.argmax(own + 1e-6 * score[close])])
    up = cands[k]
    # a start sign only (+z where up is nearer z than x and y, else the largest component
    # positive): find_frame gives up the cloud's own sign (_orient)
    return up if up[int(np.argmax(np.abs(up)))] > 0 else -up


# ---------------------------------------------------------------------------------------------
# 4. refinement by level-scanning sharpness


def _perp_basis(n: np.ndarray, axes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to n, built from ``axes`` (rows; default the input's x, y, z:
    give the cloud's principal axes for a basis, so a search grid, that moves with the cloud)."""
    ref = np.eye(3) if axes is None else np.asarray(axes, np.float64)
    a = ref[0] if abs(float(n @ ref[0])) < 0.9 else ref[1]
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def refine_direction(bk, points: np.ndarray, n0: np.ndarray, *, within: np.ndarray | None = None,
                     start_deg: float = 2.0, tolerance_deg: float = 0.02, bin_m: float = 0.02,
                     min_bin_m: float = 0.004, axes: np.ndarray | None = None) -> np.ndarray:
    """The direction near ``n0`` along which the points' level histogram is sharpest.

    Coarse to fine: a 7 x 7 grid of tilts of +-``start_deg`` about ``n0`` (9 turns, one degree of
    freedom, in the plane of n0 and ``within``, when ``within`` is given: a wall turned about up), then
    grids of a third of the step about the best, the bin halving to ``min_bin_m``, until the step
    is at most ``tolerance_deg``.

    Args:
        bk: backend.
        points: (M, 3) float64 points (those whose normals are near n0).
        n0: (3,) start direction.
        within: optional (3,) axis the direction must stay perpendicular to.
        axes: optional (3, 3) rows the tilt grid is laid along (the cloud's principal axes, so
            the search moves with the cloud); default the input's axes.

    Returns:
        (3,) unit direction.
    """
    centred = points - points.mean(axis=0)
    radius = float(np.sqrt((centred ** 2).sum(axis=1).max())) + 1e-6
    sample = _Sample.of(bk, centred.astype(np.float32))
    n = n0 / np.linalg.norm(n0)
    # n and -n are one direction, but not one search grid (its basis mirrors): search from the
    # sign the cloud's own axes choose, hand back n0's
    sign = 1.0
    if axes is not None and float(n @ (np.asarray(axes).T @ np.array([1.0, 0.1, 0.01]))) < 0:
        sign, n = -1.0, -n
    if within is not None:
        e1, e2 = np.cross(within, n), None
        e1 /= np.linalg.norm(e1)
    else:
        e1, e2 = _perp_basis(n, axes)
    half = 4 if e2 is None else 3  # 9 turns about up; 7 x 7 tilts in two directions
    step = start_deg / half
    while True:
        t = np.radians(step * np.arange(-half, half + 1))
        if e2 is None:
            a, b = t, np.zeros(1)
        else:
            a, b = t, t
        aa, bb = np.meshgrid(np.tan(a), np.tan(b), indexing="ij")
        cand = n[None] + aa.reshape(-1, 1) * e1[None] + (0.0 if e2 is None else bb.reshape(-1, 1) * e2[None])
        cand /= np.linalg.norm(cand, axis=1, keepdims=True)
        s = direction_scores(bk, sample, cand, bin_m=bin_m, radius=radius)
        best = cand[int(np.argmax(s))]
        n = best
        if e2 is None:
            e1 = np.cross(within, n)
            e1 /= np.linalg.norm(e1)
        else:
            e1, e2 = _perp_basis(n, axes)
        if step <= tolerance_deg:
            return sign * n
        step /= 3.0
        bin_m = max(min_bin_m, bin_m / 2.0)


# ---------------------------------------------------------------------------------------------
# 5. level frames


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two axial directions, degrees, in [0, 90]."""
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def _as_hv(matrix: np.ndarray, tolerance_deg: float):
    """R(h, v) in place of ``matrix`` where it is within ``tolerance_deg`` (with h in (-45, 45]
    among the quarter turns about up that keep it so); else None."""
    (h, v), err = hv_of_matrix(matrix)
    if err > tolerance_deg:
        return None
    return (h, v)


def _wall_frame(wall: np.ndarray, up: np.ndarray) -> np.ndarray:
    x = wall - (wall @ up) * up
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(up, x), up])


def frame_of_normal(normal) -> np.ndarray:
    """The level frame whose z' is ``normal`` (unit): x' horizontal (perpendicular to z and the
    normal; the input's x where the normal is z itself), y' = z' x x'. Exactly R(h, v) where the
    normal is perpendicular to some horizontal direction that R_z(h) can take to x (any normal:
    z' = (sv sh, sv ch, cv)); so a z-up plane keeps the paper's form.

    Returns:
        (3, 3) float64 rotation, q = R p.
    """
    z = np.asarray(normal, np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(x) < 1e-9:
        return np.eye(3) if z[2] > 0 else np.diag([1.0, -1.0, -1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def level_frames(up: np.ndarray, families: list[Family], *, perpendicular_deg: float = 0.5,
                 hv_tolerance_deg: float = 0.05) -> list[LevelFrame]:
    """The level frames of the families: walls paired with a family at right angles to them.

    The first frame holds the up family (z) and the largest wall family (x, and y where a family
    lies there). A wall frame is tried in its four quarter turns about up; one within
    ``hv_tolerance_deg`` of an R(h, v) with h in (-45, 45] is taken as that R(h, v).
    """
    walls = [f for f in families if f.kind == "wall"]
    frames: list[LevelFrame] = []
    used: set[int] = set()
    for f in walls:
        if f.id in used:
            continue
        x = np.asarray(f.normal)
        mate = None
        for g in walls:
            free = g.id != f.id and g.id not in used
            if free and _angle_deg(np.cross(up, x), np.asarray(g.normal)) <= perpendicular_deg:
                mate = g
                break
        used.add(f.id)
        axes = {"x": f.id}
        if mate is not None:
            used.add(mate.id)
            axes["y"] = mate.id
        if not frames:
            axes["z"] = 0
        frames.append(_choose_turn(_wall_frame(x, up), axes, hv_tolerance_deg))
    if not frames:  # no walls: any horizontal x (the input's x, or y, made perpendicular to up)
        ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        frames.append(_choose_turn(_wall_frame(ref, up), {"z": 0}, hv_tolerance_deg))
    for f in families:
        if f.kind != "slanted":
            continue
        z = np.asarray(f.normal)
        x = np.cross(up, z)
        x /= np.linalg.norm(x)
        m = np.stack([x, np.cross(z, x), z])
        frames.append(LevelFrame(m, {"z": f.id}, None))
    return frames


HV_UP_DEG = 10.0  # a level frame whose z' is this close to the input's z may be an R(h, v)


def _choose_turn(matrix: np.ndarray, axes: dict, tolerance_deg: float) -> LevelFrame:
    """Of the frame's four quarter turns about z', the one that is an R(h, v) with h in (-45, 45]
    (the paper's form), if any, where z' is within HV_UP_DEG of the input's +z; else the frame as
    it is.

    The quarter turn is chosen against the input's x, so it does not move with the cloud: it is
    kept for the paper's case (a z-up cloud, a small tilt v) and not taken for a cloud whose up is
    elsewhere (office1.pcd's -y), whose frame then moves with it."""
    x, y, z = matrix
    if z[2] < math.cos(math.radians(HV_UP_DEG)):
        return LevelFrame(matrix, axes, None)
    # turn k: the new (x', y') rows, and the old axis each new one carries (x and y swap on odd k)
    turns = (((x, y), False), ((y, -x), True), ((-x, -y), False), ((-y, x), True))
    for (nx, ny), swap in turns:
        m = np.stack([nx, ny, z])
        hv = _as_hv(m, tolerance_deg)
        if hv is None or not -45.0 < round(hv[0], 9) <= 45.0:
            continue
        turned = {({"x": "y", "y": "x"}.get(a, a) if swap else a): fid for a, fid in axes.items()}
        return LevelFrame(rotation_matrix(*hv), turned, hv)
    return LevelFrame(matrix, axes, None)


# ---------------------------------------------------------------------------------------------
# the search


def find_frame(points, *, min_area_m2: float = 1.0, backend: str = "numpy", device: str = "cpu",
               max_points: int = 200_000, max_votes: int = 5_000, normal_voxel_m: float | None = None,
               mode_radius_deg: float = 4.0,
               parallel_deg: float = 3.0, merge_deg: float = 1.0, refine_points: int = 20_000,
               tolerance_deg: float = 0.02, hv_tolerance_deg: float = 0.05, seed: int = 0,
               rng: np.random.Generator | None = None, scan=None, unit_m: float = 1.0,
               up=None) -> Frame:
    """Find the up direction, the wall families and the slanted planes' directions of a cloud.

    Scale-free: the search's lengths (the voxels' 0.1-0.6 m, the density grid's 0.2 m, the
    refinement's 2 cm to 4 mm bins, the scan normals' baselines) are room-sized constants in
    units of ``unit_m`` metres (the planes' qD / 5 cm, :attr:`lvlgpu.config.LevelSettings.unit_m`):
    the points are divided by it first, so a cloud shrunk by s with ``unit_m`` and
    ``min_area_m2`` shrunk alike (s, s^2) gives the same directions, to rounding. At 1.0 (qD 5 cm)
    nothing is divided.

    Args:
        points: (N, 3) metres, any frame (non-finite rows are ignored).
        min_area_m2: a direction is kept when its planar voxels could hold a plane of this area.
        backend, device: where the sharpness refinement scores.
        max_points: random subsample for the normals and the refinement.
        max_votes: planar voxels that vote for the modes on the sphere (a random share of them).
        normal_voxel_m: voxel edge of the normals; default from the density (about 20 points a
            voxel on a surface, 0.1 .. 0.4 m).
        mode_radius_deg: the vote radius on the sphere of normals.
        parallel_deg: a mode this close to up (or to perpendicular) is the up family (a wall).
        merge_deg: refined directions closer than this are one family.
        refine_points: points per direction for the sharpness refinement.
        tolerance_deg: the refinement's final step.
        hv_tolerance_deg: a frame this close to an R(h, v) is that R(h, v).
        seed: seed of the subsample (the result is deterministic).
        rng: the generator of :func:`frame_sample` when ``points`` is that sample, drawn already
            (out of core, while streaming): the search then goes on exactly as on the whole cloud.
        scan: optional (frame, row) arrays, (N,) each: a rotary scan's organisation. The normals
            then come from each point's neighbours in the frames before and after
            (:func:`scan_normals`), which span the surface where a voxel holds one scan line.
        unit_m: the length unit of the search's constants, metres (above; > 0).
        up: optional (3,) the cloud's up where its frame says it (a turntable's table frame: z
            up the axis); it is refined on its own planes where there are, and its sign kept.
            None: the up is searched.

    Returns:
        A :class:`Frame`.

    Raises:
        InputError: bad shape or too few points.
    """
    t0 = time.perf_counter()
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"must have shape (N, 3), got {pts.shape}", key="points")
    finite = finite_rows(pts)
    if not finite.all():  # a cloud from a reader is finite already: no copy of it
        pts = pts[finite]
    if len(pts) < 10:
        raise InputError(f"need at least 10 finite points, got {len(pts)}", key="points")
    unit = float(unit_m) if isinstance(unit_m, (int, float, np.floating)) else math.nan
    if not (math.isfinite(unit) and unit > 0):
        raise InputError(f"must be a number > 0, got {unit_m!r}", key="unit_m")
    min_area_m2 = min_area_m2 / (unit * unit)  # in units^2, as the points below
    normal_voxel_m = None if normal_voxel_m is None else normal_voxel_m / unit
    timings = {}
    t = time.perf_counter()
    point_normals = None
    if scan is not None:  # before the subsample: a point's neighbours are the scan's, all of them
        frame_ids, rows = (np.asarray(a)[finite] for a in scan)
        point_normals = scan_normals(_in_units(pts, unit), frame_ids, rows)
    if scan is not None and rng is not None:
        raise InputError("scan normals need the whole cloud, not a subsample drawn already", key="scan")
    if rng is None:  # else ``points`` is frame_sample's subsample, drawn while streaming
        pick, rng = frame_sample(len(pts), max_points=max_points, seed=seed)
        if pick is not None:
            pts = pts[pick]
            point_normals = None if point_normals is None else point_normals[pick]
    pts = _in_units(pts, unit)
    # the voxel grid and the sphere's vote grid are laid in the cloud's own principal axes, so a
    # rigidly moved cloud gets the same voxels, normals and modes (equivariance), not a grid
    # that depends on the frame the cloud arrived in
    canon = canonical_axes(pts)
    local = (pts - pts.mean(axis=0)) @ canon.T
    normals = None
    if point_normals is not None:
        voxel = _normal_voxel(local) if normal_voxel_m is None else float(normal_voxel_m)
        normals, vox = scan_voxel_normals(local, point_normals @ canon.T, voxel)
        if np.count_nonzero(vox >= 0) < PLANAR_SHARE * len(local):
            normals = None  # too few scan normals (a cloud of another organisation): the voxels'
    if normals is None and normal_voxel_m is None:
        voxel, normals, vox = _planar_voxels(local)
    elif normals is None:
        voxel = float(normal_voxel_m)
        normals, vox = voxel_normals(local, voxel)
    timings["normals_s"] = time.perf_counter() - t

    t = time.perf_counter()
    min_votes = max(8, int(0.3 * min_area_m2 / voxel ** 2))
    # the modes from a random share of the votes (they are counts: a share finds the same modes),
    # their vote counts scaled back
    share = min(1.0, max_votes / max(1, len(normals)))
    voters = normals if share == 1.0 else normals[rng.choice(len(normals), max_votes, replace=False)]
    modes = sphere_modes(voters, min_votes=max(8, int(min_votes * share)), radius_deg=mode_radius_deg)
    modes = [(m @ canon, int(round(c / share))) for m, c in modes]  # back to the input's frame
    normals = normals @ canon
    known_up = up is not None
    if known_up:
        up0 = np.asarray(up, np.float64)
        up0 = up0 / np.linalg.norm(up0)
    else:
        up0 = choose_up(modes, parallel_deg=parallel_deg)
    timings["modes_s"] = time.perf_counter() - t

    t = time.perf_counter()
    bk = get_backend(backend, device)
    pn = np.zeros((len(pts), 3))
    has = vox >= 0
    pn[has] = normals[vox[has]]
    cos_near = math.cos(math.radians(2.5 * mode_radius_deg))

    def members(direction):
        sel = np.flatnonzero(has & (np.abs(pn @ direction) >= cos_near))
        if len(sel) > refine_points:
            sel = sel[:: int(math.ceil(len(sel) / refine_points))]
        return pts[sel]

    # up first (its own planes where there are, else it stays the walls' common perpendicular)
    par = [(m, c) for m, c in modes if _angle_deg(m, up0) <= parallel_deg]
    up = up0
    if par:
        member = members(up0)
        if len(member) >= 10:
            up = refine_direction(bk, member, up0, tolerance_deg=tolerance_deg, axes=canon)
    elif not known_up:
        # no floor or ceiling: the walls' common perpendicular, from the walls refined on their own
        sharp = []
        for m, c in modes:
            member = members(m)
            if _angle_deg(m, up0) >= 90.0 - parallel_deg and len(member) >= 10:
                sharp.append((refine_direction(bk, member, m, tolerance_deg=tolerance_deg, axes=canon), c))
        up = _common_perpendicular(sharp, up0, parallel_deg)
    up = _orient(up, pts, up=True) if not known_up else (up if up @ up0 > 0 else -up)
    up_votes = int(sum(c for _, c in par))
    walls, slanted = [], []
    for m, c in modes:
        ang = _angle_deg(m, up)
        if ang <= parallel_deg:
            continue
        member = members(m)
        if len(member) < 10:
            continue
        if ang >= 90.0 - parallel_deg:
            wall = m - (m @ up) * up
            n = refine_direction(bk, member, wall / np.linalg.norm(wall), within=up, tolerance_deg=tolerance_deg)
            _merge(walls, n, c, merge_deg)
        else:
            n = refine_direction(bk, member, m, tolerance_deg=tolerance_deg, axes=canon)
            _merge(slanted, n, c, merge_deg)
    timings["refine_s"] = time.perf_counter() - t
    walls.sort(key=lambda nc: -nc[1])
    slanted.sort(key=lambda nc: -nc[1])
    families = [Family(0, "up", tuple(float(v) for v in up), up_votes)]
    for kind, group in (("wall", walls), ("slanted", slanted)):
        for n, c in group:
            n = _orient(n, pts)
            families.append(Family(len(families), kind, tuple(float(v) for v in n), int(c)))
    _add_manhattan_mate(families, up, pts)
    frames = level_frames(up, families, hv_tolerance_deg=hv_tolerance_deg)
    timings["total_s"] = time.perf_counter() - t0
    return Frame(up, families, frames, timings)


def _in_units(points: np.ndarray, unit: float) -> np.ndarray:
    """The points in float64 units of ``unit`` metres (a copy; not divided at 1.0)."""
    pts = np.asarray(points).astype(np.float64)
    if unit != 1.0:
        pts /= unit
    return pts


def frame_sample(n: int, *, max_points: int = 200_000, seed: int = 0):
    """The subsample :func:`find_frame` searches: (indices into the n finite points, or None for
    all of them; the generator, to hand to ``find_frame(sample, rng=...)``)."""
    rng = np.random.default_rng(seed)
    if n > max_points:
        return rng.choice(n, max_points, replace=False), rng
    return None, rng


MANHATTAN_FREE_DEG = 15.0  # the Manhattan mate joins where no wall family is this near it


def _add_manhattan_mate(families: list[Family], up: np.ndarray, points: np.ndarray,
                        free_deg: float = MANHATTAN_FREE_DEG) -> None:
    """The paper's Manhattan pair for the dominant wall family: where no wall family lies
    within ``free_deg`` of its perpendicular (about up), that perpendicular joins as a wall family
    with 0 votes, so the dominant level frame scans both horizontal axes as R(h, v) does. A sparse
    scan's far walls can give too few normals to be a family of their own; their levels are found
    all the same. (A family near the perpendicular, office1's walls 2 and 11 degrees off it, is
    scanned in its own frame; a mate beside it would only slab across them.)"""
    walls = [f for f in families if f.kind == "wall"]
    if not walls:
        return
    mate = np.cross(up, np.asarray(walls[0].normal))
    mate /= np.linalg.norm(mate)
    if any(_angle_deg(mate, np.asarray(f.normal)) <= free_deg for f in walls):
        return
    n = _orient(mate, points)
    families.insert(len(walls) + 1, Family(len(walls) + 1, "wall", tuple(float(v) for v in n), 0))
    for i, f in enumerate(families):  # ids stay the indices (planes.json's "family")
        if f.id != i:
            families[i] = Family(i, f.kind, f.normal, f.votes)


def _common_perpendicular(modes: list, up0: np.ndarray, parallel_deg: float) -> np.ndarray:
    """Up for a cloud with no floor or ceiling: the direction the wall modes (those within
    ``parallel_deg`` of perpendicular to ``up0``) are most nearly perpendicular to, weighted by
    their votes. up0 may be the input's z, which a tie favours; this moves with the cloud."""
    walls = [(m, c) for m, c in modes if _angle_deg(m, up0) >= 90.0 - parallel_deg]
    if len(walls) < 2:
        return up0
    scatter = sum(c * np.outer(m, m) for m, c in walls)
    w, v = np.linalg.eigh(scatter)
    if w[1] < 1e-3 * w[2]:  # one wall direction only: its perpendicular is not unique
        return up0
    up = v[:, 0]
    return up if up @ up0 >= 0 else -up


def _merge(group: list, n: np.ndarray, votes: int, merge_deg: float) -> None:
    for i, (g, c) in enumerate(group):
        if _angle_deg(g, n) <= merge_deg:
            if votes > c:
                group[i] = (n, c + votes)
            else:
                group[i] = (g, c + votes)
            return
    group.append((n, votes))


def _canonical(n: np.ndarray) -> np.ndarray:
    """The sign of an axial direction: its largest component positive."""
    return n if n[int(np.argmax(np.abs(n)))] > 0 else -n


ORIENT_POINTS = 50_000
UP_LEAN = 0.02  # the median this far (share of the range) below the middle tells up from down


def lean(points: np.ndarray, n: np.ndarray) -> float:
    """How far the points' median along n lies below the middle of their range (the 1st to 99th
    percentile), as a share of that range: > 0 where most of the cloud sits at the low end.

    It moves with the cloud (a rigid move changes neither the points' order along n nor their
    spacing), so a sign chosen by it does too. A room's content sits low (floors, furniture,
    the scanner's own view down): the median lies below the middle along up (5-8 % of the range in
    room_scan1, room_scan2 and office1 alike; a third moment picks the wrong sign in two of them).
    """
    t = points @ n
    lo, mid, hi = np.percentile(t, [1.0, 50.0, 99.0])
    return float(((lo + hi) / 2.0 - mid) / max(hi - lo, 1e-12))


def _orient(n: np.ndarray, points: np.ndarray, *, up: bool = False) -> np.ndarray:
    """The sign of an axial direction, chosen by the cloud so that it moves with the cloud.

    The median's lean (:func:`lean`) where it is clear; else, for up, +z where up is within 45
    degrees of the input's z (a simulated room's floor and ceiling alike: the input's frame
    decides); else the sign of the third moment; else the largest component positive. Every level
    frame is built from these signs (its rows and their grids), so a moved cloud gets the moved
    frame and the same level images, not mirrored ones.
    """
    n = np.asarray(n, np.float64)
    # a fixed share of the (already random) subsample: the same points whatever the frame, and
    # percentiles of 50 k points tell a 2 % lean as well as 200 k do
    points = points[:: max(1, len(points) // ORIENT_POINTS)]
    s = lean(points, n)
    if abs(s) >= (UP_LEAN if up else 1e-3):
        return n if s > 0 else -n
    if up and abs(n[2]) >= math.cos(math.radians(45.0)):
        return n if n[2] > 0 else -n
    t = (points - points.mean(axis=0)) @ n
    m3 = float(np.mean(t ** 3))
    if abs(m3) > 1e-6 * float(np.mean(t ** 2)) ** 1.5:
        return n if m3 > 0 else -n
    return _canonical(n)


PLANAR_SHARE = 0.15  # points in planar voxels that make a voxel edge good enough
MAX_NORMAL_VOXEL_M = 0.6


def canonical_axes(points: np.ndarray) -> np.ndarray:
    """(3, 3) rows: the principal axes of a cloud, largest variance first, each signed so the
    points' third moment along it is >= 0. They move with the cloud: for q = R p + t the axes
    are those of p turned by R (up to a sign where a third moment is zero)."""
    centred = points - points.mean(axis=0)
    _, vectors = np.linalg.eigh(centred.T @ centred)
    axes = vectors[:, ::-1].T.copy()
    for k in range(2):
        if np.sum((centred @ axes[k]) ** 3) < 0:
            axes[k] = -axes[k]
    axes[2] = np.cross(axes[0], axes[1])  # right-handed
    return axes


def _planar_voxels(points: np.ndarray):
    """Voxel normals at the density's voxel edge, or a coarser one where too few voxels are planar.

    A rotary scan is sparse lines (4 deg apart: 15-20 cm at 2.5 m): a voxel that holds one line is a
    line, not a plane, so the density's edge finds almost no planar voxel on such a cloud. The edge
    grows (x1.5 a step, up to MAX_NORMAL_VOXEL_M) until PLANAR_SHARE of the points lie in planar
    voxels; the edge with the largest share wins where none reaches it.

    Returns:
        (voxel edge, normals, voxel index of every point): see :func:`voxel_normals`.
    """
    voxel = _normal_voxel(points)
    best = None
    while True:
        normals, vox = voxel_normals(points, voxel)
        share = float(np.count_nonzero(vox >= 0)) / max(1, len(points))
        if best is None or share > best[0]:
            best = (share, voxel, normals, vox)
        if share >= PLANAR_SHARE or voxel >= MAX_NORMAL_VOXEL_M:
            return best[1:]
        voxel = min(MAX_NORMAL_VOXEL_M, voxel * 1.5)


def _normal_voxel(points: np.ndarray, target: int = 20) -> float:
    """A voxel edge holding about ``target`` points on a surface: the surface density is estimated
    on a 0.2 m grid (points per occupied voxel / 0.04 m^2), clipped to 0.1 .. 0.4 m."""
    keys = np.floor((points - points.min(axis=0)) / 0.2).astype(np.int64)
    span = keys.max(axis=0) + 1
    _, counts = np.unique((keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2], return_counts=True)
    density = float(np.median(counts)) / 0.04  # points per m^2 of surface
    return float(np.clip(math.sqrt(target / max(density, 1e-9)), 0.1, 0.4))
