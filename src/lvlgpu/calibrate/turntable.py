"""A rotation axis and its step from rigid objects tracked through views of a turn.

The objects are a board, or loose ArUco markers each tracked on its own (one object per id); the
views were taken ``step_deg`` apart. On a turntable the objects turn with the table, right-handed
about the axis a (through the point c) by phi_i = i s; on a head the objects stay and the camera
turns, so in the camera frame they turn by -phi_i. Object m's point q is, in view i,

    X = c + G_i (R_m q + t_m - c),    G_i = Rot(a, sign phi_i),    sign = +1 table, -1 head,

with (R_m, t_m) the object's pose in view 0 (where it may be unseen). Unlike the head's board fit
(:mod:`lvlgpu.calibrate.axis`), the step s is measured, not assumed: a turntable's gearing (a
16-tooth pulley on a 200-step motor ...) is what the owner believes it is, not always what it is.

Start (closed form): each object's centre in each view from its PnP pose; the axis direction as
the direction in which the objects' centred trajectories spread least (they are circles about
the axis), oriented so that they turn the way step_deg says; the point from Kasa circle fits of
the trajectories in the plane across the axis; the step from the unwrapped angles. Each object's
pose in view 0 is the candidate (every view's pose, both IPPE solutions, turned back) that
reprojects best over all its views. Then one Levenberg-Marquardt fit of everything to every
corner's reprojection error (a, c across a, s, each object's pose: 5 + 6 M parameters); its
Jacobian gives the uncertainties. Observations (an object in one view) whose error stays far
above the rest (a marker's corners misread) are left out and the fit is run again.

The point reported: on a turntable, where the axis meets the table top (the lowest of the
objects' footprints along the axis: markers lie on the table, a board stands or lies on it); on
a head, the axis' point nearest the camera centre (CONVENTIONS.md).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from lvlgpu.calibrate.axis import _perpendicular_basis, levenberg_marquardt
from lvlgpu.errors import InputError

__all__ = ["AxisRefinement", "MergedScans", "RotationFit", "ScanPoints", "Track", "fit_rotation",
           "from_table", "merge_scans", "table_flatness", "table_top", "to_table"]

MIN_VIEWS = 3
OUTLIER_PX = 1.0           # an observation is an outlier above max(this, OUTLIER_FACTOR x median)
OUTLIER_FACTOR = 6.0
REACH_MARGIN = 1.10        # the working radius: the objects' reach x this + REACH_PAD_M
REACH_PAD_M = 0.005


@dataclass
class Track:
    """One rigid object through the views.

    Attributes:
        name: e.g. "board" or "marker 7".
        object_points: (N, 3) its own frame, metres.
        footprint: (K, 3) its own frame: the points that may touch the table (markers: the
            centre; a board: its sheet's corners).
        extent: (K, 3) its own frame: its outermost points (the working radius' reach).
        image_points: {view index: (N, 2) pixels} (all N points, in object_points' order).
        poses: {view index: [(R, t), ...]} PnP candidates (IPPE's two for a marker).
    """

    name: str
    object_points: np.ndarray
    footprint: np.ndarray
    extent: np.ndarray
    image_points: dict = field(default_factory=dict)
    poses: dict = field(default_factory=dict)

    @property
    def is_marker(self) -> bool:
        """A loose marker (named "marker ID"), not a board."""
        return self.name.startswith("marker ")


@dataclass(frozen=True)
class RotationFit:
    """The axis found.

    Attributes:
        axis: (3,) unit, camera frame; phi increases right-handed about it.
        center_m: (3,) turntable: the axis on the table top; head: nearest the camera centre.
        step_deg: the measured step (the sign of step_deg given).
        step_std_deg, axis_std_deg: one-sigma uncertainties, degrees.
        center_std_m: (3,) one sigma of center_m across the axis, metres.
        rms_px: RMS reprojection error over the corners used, pixels.
        reach_radius_m: the farthest the objects reached from the axis, metres.
        views_used: view indices with at least one observation used.
        observations: [(track name, view index, rms px, used)].
        points: corners used (a marker fit: centres used).
        circles: a turntable's marker fit: the circles' check (:func:`fit_marker_circles`);
            None otherwise.
    """

    axis: np.ndarray
    center_m: np.ndarray
    step_deg: float
    step_std_deg: float
    axis_std_deg: float
    center_std_m: np.ndarray
    rms_px: float
    reach_radius_m: float
    views_used: tuple[int, ...]
    observations: tuple[tuple[str, int, float, bool], ...]
    points: int
    circles: dict | None = None

    @property
    def working_radius_m(self) -> float:
        return self.reach_radius_m * REACH_MARGIN + REACH_PAD_M


def rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations by ``angles`` (rad) about one unit axis (Rodrigues, vectorised)."""
    a = np.asarray(axis, np.float64)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def _circle_2d(xy: np.ndarray) -> np.ndarray | None:
    """Kasa's algebraic circle fit: the centre (2,), None where the points are on a line."""
    a = np.column_stack([2 * xy, np.ones(len(xy))])
    b = (xy ** 2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    if not np.isfinite(sol).all() or np.linalg.cond(a) > 1e8:
        return None
    return sol[:2]


def _centres(track: Track) -> tuple[np.ndarray, np.ndarray]:
    """(views, (V, 3) camera-frame centres) of a track's best poses."""
    q = track.object_points.mean(axis=0)
    views = np.array(sorted(track.poses))
    return views, np.array([track.poses[v][0][0] @ q + track.poses[v][0][1] for v in views])


def initial_rotation(tracks: list[Track], step_rad: float, sign: int):
    """Closed-form (axis, point, step rad) from the tracks' centres (module docstring)."""
    pooled = []
    for tr in tracks:
        _, cen = _centres(tr)
        pooled.append(cen - cen.mean(axis=0))
    _, sv, vt = np.linalg.svd(np.concatenate(pooled), full_matrices=False)
    n = vt[2]
    e1, e2 = _perpendicular_basis(n)
    centres, weights, slopes = [], [], []
    for tr in tracks:
        views, cen = _centres(tr)
        xy = np.column_stack([cen @ e1, cen @ e2])
        c2 = _circle_2d(xy)
        if c2 is None:
            continue
        centres.append(c2[0] * e1 + c2[1] * e2)
        weights.append(len(views))
        ang = np.arctan2(xy[:, 1] - c2[1], xy[:, 0] - c2[0])
        d = np.angle(np.exp(1j * np.diff(ang))) / np.diff(views)   # per step, wrapped
        slopes.extend(d.tolist())
    if not centres:
        raise InputError("the axis views do not show a turn (the objects' centres lie on a line)")
    c = np.average(np.array(centres), axis=0, weights=weights)
    slope = float(np.median(slopes))
    # phi grows right-handed about a; on a head the objects turn the other way in the camera frame
    a = n * np.sign(slope) * sign * np.sign(step_rad)
    return a, c, abs(slope) * np.sign(step_rad)


class _Problem:
    """All observations flattened, for a vectorised residual."""

    def __init__(self, tracks: list[Track], keep: set, k, dist, sign: int):
        self.tracks, self.k, self.dist, self.sign = tracks, k, dist, sign
        q, uv, ti, vi, oi, self.obs = [], [], [], [], [], []
        for m, tr in enumerate(tracks):
            for v in sorted(tr.image_points):
                if (m, v) not in keep:
                    continue
                q.append(tr.object_points)
                uv.append(tr.image_points[v])
                n = len(tr.object_points)
                ti.append(np.full(n, m))
                vi.append(np.full(n, v))
                oi.append(np.full(n, len(self.obs)))
                self.obs.append((m, v))
        self.q, self.uv = np.concatenate(q), np.concatenate(uv)
        self.track_of, self.view_of, self.obs_of = np.concatenate(ti), np.concatenate(vi), np.concatenate(oi)

    def project(self, a, c, step, poses) -> np.ndarray:
        rot = np.array([cv2.Rodrigues(r)[0] for r, _ in poses])
        t = np.array([tt for _, tt in poses])
        xm = np.einsum("nij,nj->ni", rot[self.track_of], self.q) + t[self.track_of]
        g = rotations(a, self.sign * step * self.view_of.astype(np.float64))
        x = c + np.einsum("nij,nj->ni", g, xm - c)
        uv, _ = cv2.projectPoints(x.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.k, self.dist)
        return uv.reshape(-1, 2)

    def obs_rms(self, residual: np.ndarray) -> np.ndarray:
        sq = np.bincount(self.obs_of, weights=(residual.reshape(-1, 2) ** 2).sum(axis=1),
                         minlength=len(self.obs))
        return np.sqrt(sq / np.bincount(self.obs_of, minlength=len(self.obs)))


def _best_start_pose(problem: _Problem, m: int, a, c, step):
    """Track m's pose in view 0: the candidate that reprojects best over its views."""
    tr = problem.tracks[m]
    views = sorted(tr.poses)
    pick = views if len(views) <= 12 else [views[i] for i in np.linspace(0, len(views) - 1, 12).astype(int)]
    mask = problem.track_of == m
    best, best_err = None, np.inf
    for v in pick:
        g = rotations(a, np.array([problem.sign * step * v]))[0]
        for rot, t in tr.poses[v]:
            r0, t0 = g.T @ rot, g.T @ (t - c) + c
            poses = [(np.zeros(3), np.zeros(3))] * len(problem.tracks)
            poses[m] = (cv2.Rodrigues(r0)[0].reshape(3), t0)
            err = np.sum((problem.project(a, c, step, poses)[mask] - problem.uv[mask]) ** 2)
            if err < best_err:
                best, best_err = poses[m], err
    return best


def fit_rotation(tracks: list[Track], step_deg: float, camera_matrix, distortion, *, mount: str,
                 where: str = "axis/") -> RotationFit:
    """The axis, its point and the step from tracked objects (module docstring).

    Raises:
        InputError: fewer than MIN_VIEWS views with an object, or no turn to see.
    """
    sign = 1 if mount == "turntable" else -1
    seen = {v for t in tracks for v in t.poses}
    if len(seen) < MIN_VIEWS:
        raise InputError(f"only {len(seen)} axis view(s) show a marker or the board, at least "
                         f"{MIN_VIEWS} are needed", path=where)
    tracks = [t for t in tracks if len(t.poses) >= MIN_VIEWS]
    if not tracks:
        raise InputError(f"no marker (or board) is seen in {MIN_VIEWS} or more axis views; turn the "
                         "table by smaller steps or keep the markers in view", path=where)
    if mount == "turntable" and all(t.is_marker for t in tracks):
        fit, circles = fit_marker_circles(tracks, step_deg, camera_matrix, distortion, where=where)
        return dataclasses.replace(fit, circles=circles)
    k = np.asarray(camera_matrix, np.float64)
    dist = np.asarray(distortion, np.float64)
    try:
        a0, c0, s0 = initial_rotation(tracks, math.radians(step_deg), sign)
    except InputError as exc:
        raise InputError(exc.reason, path=where) from None
    keep = {(m, v) for m, t in enumerate(tracks) for v in t.image_points if v in t.poses}
    for _ in range(3):
        problem = _Problem(tracks, keep, k, dist, sign)
        x, res, jac, e1, e2 = _solve(problem, a0, c0, s0)
        rms = problem.obs_rms(res)
        limit = max(OUTLIER_PX, OUTLIER_FACTOR * float(np.median(rms)))
        bad = {problem.obs[i] for i in np.flatnonzero(rms > limit)}
        if not bad:
            break
        keep -= bad
        a0, c0, s0 = _unpack(x, a0, c0, e1, e2)[:3]
    a, c, step, poses = _unpack(x, a0, c0, e1, e2)
    used_views = sorted({v for _, v in problem.obs})
    if len(used_views) < MIN_VIEWS:
        raise InputError(f"only {len(used_views)} axis view(s) agree on one rotation", path=where)
    dof = max(1, res.size - x.size)
    cov = np.linalg.pinv(jac.T @ jac) * float(res @ res) / dof
    cov_c = np.outer(e1, e1) * cov[2, 2] + np.outer(e2, e2) * cov[3, 3] + \
        (np.outer(e1, e2) + np.outer(e2, e1)) * cov[2, 3]
    c = c - (c @ a) * a
    world = [(cv2.Rodrigues(r)[0], t) for r, t in poses]
    reach = max(_radius(tr.extent @ rot.T + t, a, c).max() for tr, (rot, t) in zip(tracks, world))
    if mount == "turntable":
        c = c + a * min(float(((tr.footprint @ rot.T + t - c) @ a).min())
                        for tr, (rot, t) in zip(tracks, world))
    rms_all = problem.obs_rms(res)
    observations = []
    for m, tr in enumerate(tracks):
        for v in sorted(tr.image_points):
            if (m, v) in keep:
                observations.append((tr.name, v, float(rms_all[problem.obs.index((m, v))]), True))
            elif v in tr.poses:
                observations.append((tr.name, v, float("nan"), False))
    return RotationFit(
        axis=a, center_m=c, step_deg=math.degrees(step),
        step_std_deg=math.degrees(math.sqrt(max(cov[4, 4], 0.0))),
        axis_std_deg=math.degrees(math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))),
        center_std_m=np.sqrt(np.clip(np.diag(cov_c), 0.0, None)),
        rms_px=float(np.sqrt(np.mean(np.sum(res.reshape(-1, 2) ** 2, axis=1)))),
        reach_radius_m=float(reach), views_used=tuple(used_views), observations=tuple(observations),
        points=int(res.size // 2))


def _radius(points: np.ndarray, a: np.ndarray, c: np.ndarray) -> np.ndarray:
    d = points - c
    return np.linalg.norm(d - np.outer(d @ a, a), axis=1)


def _unpack(x, a0, c0, e1, e2):
    a = a0 + x[0] * e1 + x[1] * e2
    a = a / np.linalg.norm(a)
    c = c0 + x[2] * e1 + x[3] * e2
    poses = [(x[5 + 6 * m: 8 + 6 * m], x[8 + 6 * m: 11 + 6 * m]) for m in range((x.size - 5) // 6)]
    return a, c, x[4], poses


def _solve(problem: _Problem, a0, c0, s0):
    e1, e2 = _perpendicular_basis(a0)
    starts = [_best_start_pose(problem, m, a0, c0, s0) for m in range(len(problem.tracks))]
    x0 = np.concatenate([[0.0, 0.0, 0.0, 0.0, s0]] + [np.concatenate(p) for p in starts])

    def residuals(x):
        a, c, step, poses = _unpack(x, a0, c0, e1, e2)
        return (problem.project(a, c, step, poses) - problem.uv).reshape(-1)

    x, res, jac = levenberg_marquardt(residuals, x0)
    return x, res, jac, e1, e2


# -- loose markers on a turntable: the axis from the markers' centres ------------------------------

FLIP_LIMIT_DEG = 30.0      # a marker whose pose (either IPPE solution) tilts more off the table: misread
CENTRE_NOISE = 0.5         # a centre's image noise, of the corners' (four corners' diagonals)
SIZE_NOISE = 0.7           # a marker's size noise, of the corners'


@dataclass(frozen=True)
class _Obs:
    """Every marker observation's centre, flattened: ray (N, 3) unit, range_m (N,) along it from
    IPPE, size (N,) px, track (N,), view (N,), flipped (N,) bool (the pose kept is not IPPE's
    first)."""

    ray: np.ndarray
    range_m: np.ndarray
    size: np.ndarray
    track: np.ndarray
    view: np.ndarray
    flipped: np.ndarray


def _marker_observations(tracks: list[Track], k, dist) -> tuple[_Obs, np.ndarray, int]:
    """Each observation's centre from its IPPE pose, the flips resolved against the table plane.

    IPPE gives a square two poses, mirrored about the line of sight; a small oblique marker's
    two reproject almost alike, and the first is often the wrong one. Both put the centre nearly
    on the same spot, so a plane through the best poses' centres (weighted by the markers' size
    squared) is the table's whatever the flips; each observation then keeps the pose whose
    normal is nearer that plane's, and one whose both poses tilt more than FLIP_LIMIT_DEG off it
    is dropped (its corners misread). Returns (observations, the plane's normal, dropped).
    """
    from lvlgpu.calibrate.markers import marker_centre, marker_size_px

    rows = []
    for m, tr in enumerate(tracks):
        for v in sorted(tr.poses):
            corners = tr.image_points[v]
            rows.append((m, v, marker_centre(corners, k, dist), marker_size_px(corners), tr.poses[v]))
    size = np.array([r[3] for r in rows])
    best = np.array([r[4][0][1] for r in rows])
    w = size ** 2
    mean = np.average(best, axis=0, weights=w)
    _, _, vt = np.linalg.svd((best - mean) * np.sqrt(w)[:, None], full_matrices=False)
    normal = vt[2]
    keep, t_kept, flipped = [], [], []
    limit = math.cos(math.radians(FLIP_LIMIT_DEG))
    for i, (m, v, ray, s, cands) in enumerate(rows):
        dots = [abs(float(rot[:, 2] @ normal)) for rot, _ in cands]
        j = int(np.argmax(dots))
        if dots[j] < limit:
            continue
        keep.append(i)
        t_kept.append(cands[j][1])
        flipped.append(j != 0)
    keep = np.array(keep, dtype=np.int64)
    t_kept = np.array(t_kept).reshape(-1, 3)
    rays = np.array([rows[i][2] for i in keep]).reshape(-1, 3)
    obs = _Obs(ray=rays, range_m=np.einsum("ij,ij->i", t_kept, rays), size=size[keep],
               track=np.array([rows[i][0] for i in keep], np.int64),
               view=np.array([rows[i][1] for i in keep], np.int64), flipped=np.array(flipped, bool))
    return obs, normal, len(rows) - len(keep)


class _Circles:
    """Coaxial circles through the observations' centres, the table's angle free in every view.

    Marker m's centre in view v is ``c + h_m a + r_m (cos psi e1 + sin psi e2)``, psi = theta_m
    + phi_v, (e1, e2) across the axis a. The angles are free (a hobby table's steps are not all
    alike: belts, backlash); the step is measured from them afterwards. A centre's residual is
    whitened by its uncertainty: across the ray its image noise (CENTRE_NOISE of a corner's, in
    pixels at the focal length), along it the range's from the marker's size (SIZE_NOISE of a
    corner's over the size in pixels): the larger a marker looks, the more its range counts.
    With ``own_centres`` each marker also gets its own centre offset (the circles' spread).
    """

    def __init__(self, obs: _Obs, n_tracks: int, f_px: float, a0, c0, *, own_centres: bool = False):
        self.obs, self.m, self.f = obs, n_tracks, f_px
        self.a0, self.c0 = a0, c0
        self.e1, self.e2 = _perpendicular_basis(a0)
        self.views = np.unique(obs.view)
        self.view_pos = np.searchsorted(self.views, obs.view)
        self.own = own_centres
        self.w_lat = f_px / (obs.range_m * CENTRE_NOISE)      # 1 / (the centre's sigma across the ray)
        self.w_rng = obs.size / (obs.range_m * SIZE_NOISE)    # 1 / (its range's sigma)
        helper = np.where(np.abs(obs.ray[:, 0:1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        u1 = np.cross(obs.ray, helper)
        self.u1 = u1 / np.linalg.norm(u1, axis=1, keepdims=True)
        self.u2 = np.cross(obs.ray, self.u1)
        self.x_obs = obs.ray * obs.range_m[:, None]

    def split(self, x):
        nv, m = len(self.views), self.m
        a = self.a0 + x[0] * self.e1 + x[1] * self.e2
        a = a / np.linalg.norm(a)
        c = self.c0 + x[2] * self.e1 + x[3] * self.e2
        phi = np.concatenate([[0.0], x[4:4 + nv - 1]])
        per = x[4 + nv - 1:].reshape(m, -1)
        return a, c, phi, per

    def predict(self, x):
        a, c, phi, per = self.split(x)
        b1 = self.e1 - (self.e1 @ a) * a
        b1 /= np.linalg.norm(b1)
        b2 = np.cross(a, b1)
        t = self.obs.track
        h, r, theta = per[t, 0], per[t, 1], per[t, 2]
        psi = theta + phi[self.view_pos]
        p = c + h[:, None] * a + r[:, None] * (np.cos(psi)[:, None] * b1 + np.sin(psi)[:, None] * b2)
        if self.own:
            p = p + per[t, 3:4] * b1 + per[t, 4:5] * b2
        return p

    def residuals(self, x):
        e = self.x_obs - self.predict(x)
        return np.concatenate([np.einsum("ij,ij->i", e, self.u1) * self.w_lat,
                               np.einsum("ij,ij->i", e, self.u2) * self.w_lat,
                               np.einsum("ij,ij->i", e, self.obs.ray) * self.w_rng])

    def obs_norm(self, res):
        n = len(self.obs.range_m)
        return np.sqrt(res[:n] ** 2 + res[n:2 * n] ** 2 + res[2 * n:] ** 2)


def _initial_circles(obs: _Obs, normal: np.ndarray, n_tracks: int):
    """Closed-form start: circles in the plane across the normal (Kasa), the common centre
    weighted by views, each view's angle the circular mean of its markers' angles."""
    e1, e2 = _perpendicular_basis(normal)
    x = obs.ray * obs.range_m[:, None]
    xy = np.column_stack([x @ e1, x @ e2])
    centres, weights = [], []
    for m in range(n_tracks):
        sel = obs.track == m
        c2 = _circle_2d(xy[sel]) if sel.sum() >= MIN_VIEWS else None
        if c2 is not None:
            centres.append(c2)
            weights.append(sel.sum())
    if not centres:
        raise InputError("the axis views do not show a turn (the markers' centres lie on a line)")
    c2 = np.average(np.array(centres), axis=0, weights=weights)
    ang = np.arctan2(xy[:, 1] - c2[1], xy[:, 0] - c2[0])
    heights = x @ normal
    c = c2[0] * e1 + c2[1] * e2 + float(np.median(heights)) * normal
    # theta_m of the reference marker 0 is 0 (the gauge): phi_v from it where seen, then the rest
    views = np.unique(obs.view)
    phi = np.full(len(views), np.nan)
    theta = np.full(n_tracks, np.nan)
    order = np.argsort(-np.bincount(obs.track, minlength=n_tracks))
    theta[order[0]] = 0.0
    for _ in range(n_tracks + 1):
        for i, v in enumerate(views):
            sel = (obs.view == v) & np.isfinite(theta[obs.track])
            if np.isnan(phi[i]) and sel.any():
                phi[i] = np.angle(np.exp(1j * (ang[sel] - theta[obs.track[sel]])).mean())
        for m in range(n_tracks):
            sel = (obs.track == m) & np.isfinite(phi[np.searchsorted(views, obs.view)])
            if np.isnan(theta[m]) and sel.any():
                theta[m] = np.angle(np.exp(1j * (ang[sel] - phi[np.searchsorted(views, obs.view[sel])])).mean())
    phi = np.nan_to_num(phi)
    theta = np.nan_to_num(theta)
    per = []
    for m in range(n_tracks):
        sel = obs.track == m
        rad = np.hypot(xy[sel, 0] - c2[0], xy[sel, 1] - c2[1])
        per.append([float(np.median(heights[sel])) - float(np.median(heights)),
                    float(np.median(rad)) if sel.any() else 0.0, theta[m]])
    return normal, c, phi, np.array(per)


def fit_marker_circles(tracks: list[Track], step_deg: float, camera_matrix, distortion, *,
                       where: str = "axis/") -> tuple[RotationFit, dict]:
    """A turntable's axis from loose markers' centres: a plane, then coaxial circles.

    Each observation's centre comes from its IPPE pose with the flips resolved
    (:func:`_marker_observations`); the circles are fitted jointly (:class:`_Circles`); an
    observation whose whitened residual stays far above the rest's is left out and the fit run
    again. Then each marker's circle is fitted on its own (its own centre, the axis and the
    angles held) and the circles' spread reported: how far their centres lie from the common
    one, across the axis, and how far their planes lie apart along it.

    Returns:
        (the fit, the circles' report: per marker its radius, height, own centre's offset and
        views; the spreads; the flips resolved; the step's irregularity).
    """
    tracks = [t for t in tracks if len(t.poses) >= MIN_VIEWS]
    if not tracks:
        raise InputError(f"no marker is seen in {MIN_VIEWS} or more axis views; turn the table by "
                         "smaller steps or keep the markers in view", path=where)
    k = np.asarray(camera_matrix, np.float64)
    dist = np.asarray(distortion, np.float64)
    f_px = float(np.sqrt(k[0, 0] * k[1, 1]))
    obs, normal, misread = _marker_observations(tracks, k, dist)
    if len(np.unique(obs.view)) < MIN_VIEWS:
        raise InputError(f"only {len(np.unique(obs.view))} axis view(s) show a marker lying on the "
                         f"table, at least {MIN_VIEWS} are needed", path=where)
    try:
        a0, c0, phi0, per0 = _initial_circles(obs, normal, len(tracks))
    except InputError as exc:
        raise InputError(exc.reason, path=where) from None
    keep = np.ones(len(obs.range_m), bool)
    outliers = np.zeros(len(obs.range_m), bool)
    for _ in range(4):
        sub = _subset(obs, keep)
        model = _Circles(sub, len(tracks), f_px, a0, c0)
        views = model.views
        phi_init = phi0[np.searchsorted(np.unique(obs.view), views)]
        # the first view's angle is the gauge (0): every marker's theta takes it up
        x0 = np.concatenate([[0.0] * 4, phi_init[1:] - phi_init[0], (per0 + [0, 0, phi_init[0]]).ravel()])
        x, res, jac = levenberg_marquardt(model.residuals, x0)
        norm = model.obs_norm(res)
        limit = max(3.0, OUTLIER_FACTOR * float(np.median(norm)))
        bad = norm > limit
        if not bad.any():
            break
        idx = np.flatnonzero(keep)
        keep[idx[bad]] = False
        outliers[idx[bad]] = True
    a, c, phi, per = model.split(x)
    views = model.views
    # the step: the angles' slope over the view index; a as phi grows the way step_deg says
    vv = views.astype(np.float64)
    slope = float(np.polyfit(vv, np.unwrap(phi), 1)[0])
    if slope * step_deg < 0:  # the axis the other way up: the heights along it turn too
        a, slope, phi = -a, -slope, -phi
        per = per * [-1.0, 1.0, 1.0]
    resid = np.unwrap(phi) - np.polyval(np.polyfit(vv, np.unwrap(phi), 1), vv)
    dof = max(1, res.size - x.size)
    sigma2 = float(res @ res) / dof
    cov = np.linalg.pinv(jac.T @ jac) * sigma2
    nv = len(views)
    g = np.zeros(x.size)
    vc = vv - vv.mean()
    g[4:4 + nv - 1] = (vc / (vc @ vc))[1:]   # d slope / d phi_v (phi_0 = 0 is the gauge)
    step_std = math.sqrt(max(float(g @ cov @ g), 0.0))
    e1, e2 = model.e1, model.e2
    cov_c = np.outer(e1, e1) * cov[2, 2] + np.outer(e2, e2) * cov[3, 3] + \
        (np.outer(e1, e2) + np.outer(e2, e1)) * cov[2, 3]
    heights, radii = per[:, 0], per[:, 1]
    # where the axis meets the table top: the lowest marker's plane (all lie on the table)
    top = c + a * float(heights.min())
    own = _own_circles(sub, len(tracks), f_px, x, model)
    n_res = len(sub.range_m)
    # the centres' image residual, pixels (the whitening undone)
    rms_px = float(np.sqrt(np.mean(res[:n_res] ** 2 + res[n_res:2 * n_res] ** 2)) * CENTRE_NOISE)
    reach = float(max(radii) + math.sqrt(2) * max(t.extent[:, :2].max() for t in tracks))
    observations = []
    kept_set = {(int(sub.track[i]), int(sub.view[i])): float(model.obs_norm(res)[i] * CENTRE_NOISE)
                for i in range(n_res)}
    for m, tr in enumerate(tracks):
        for v in sorted(tr.image_points):
            r = kept_set.get((m, v))
            observations.append((tr.name, v, float("nan") if r is None else r, r is not None))
    fit = RotationFit(
        axis=a, center_m=top, step_deg=math.degrees(slope), step_std_deg=math.degrees(step_std),
        axis_std_deg=math.degrees(math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0))),
        center_std_m=np.sqrt(np.clip(np.diag(cov_c), 0.0, None)), rms_px=rms_px,
        reach_radius_m=reach, views_used=tuple(int(v) for v in views),
        observations=tuple(observations), points=int(n_res))
    circles = []
    for m, tr in enumerate(tracks):
        n_m = int((sub.track == m).sum())
        circles.append({"object": tr.name, "views": n_m, "radius_mm": float(radii[m]) * 1e3,
                        "height_mm": float(heights[m] - heights.min()) * 1e3,
                        "own_centre_off_mm": float(own[m]) * 1e3 if np.isfinite(own[m]) else None})
    offs = [o for o in own if np.isfinite(o)]
    report = {"method": "marker centres (IPPE, flips resolved against the table plane), coaxial "
                        "circles, the table's angle free in every view",
              "circles": circles,
              "centre_spread_mm": float(np.sqrt(np.mean(np.square(offs)))) * 1e3 if offs else None,
              "plane_spread_mm": float(np.ptp(heights)) * 1e3,
              "ippe_flips_resolved": int(sub.flipped.sum()),
              "misread_left_out": int(misread), "outliers_left_out": int(outliers.sum()),
              "step_irregularity_deg": float(np.degrees(np.sqrt(np.mean(resid ** 2))))}
    return fit, report


def _subset(obs: _Obs, keep: np.ndarray) -> _Obs:
    return _Obs(*(getattr(obs, f)[keep] for f in ("ray", "range_m", "size", "track", "view", "flipped")))


def _own_circles(obs: _Obs, n_tracks: int, f_px: float, x, joint: _Circles) -> np.ndarray:
    """(M,) each marker's own circle centre's offset from the common one, across the axis, m
    (the axis and the angles held at the joint fit's): NaN for a marker seen in too few views."""
    out = np.full(n_tracks, np.nan)
    _, _, phi, per = joint.split(x)
    for m in range(n_tracks):
        sel = obs.track == m
        if sel.sum() < MIN_VIEWS + 2:
            continue
        sub = _subset(obs, sel)
        sub = _Obs(sub.ray, sub.range_m, sub.size, np.zeros(sel.sum(), np.int64), sub.view, sub.flipped)
        one = _Circles(sub, 1, f_px, joint.a0, joint.c0, own_centres=True)  # the joint's basis
        phis = phi[np.searchsorted(joint.views, one.views)]

        def res(y, one=one, phis=phis):
            full = np.concatenate([x[:4], phis[1:] - phis[0], [y[0], y[1], y[2] + phis[0], y[3], y[4]]])
            return one.residuals(full)

        y, _, _ = levenberg_marquardt(res, np.array([per[m, 0], per[m, 1], per[m, 2], 0.0, 0.0]))
        out[m] = math.hypot(y[3], y[4])
    return out


# -- the axis refined from scans of one object by several lasers ----------------------------------
#
# A board turned on the table fixes the axis as it was for the calibration; a table taken apart
# and put back, or calibrated months after the scans (FabScan's run: two months), may not be where
# the board says. Scans of one object by two lasers (one on each side of the camera) see the
# object from two sides: with the axis' point off by delta across the axis, each laser's cloud is
# wrong by about the same radius delta, with opposite signs, and the clouds disagree. The scans
# themselves fix what the board cannot:
#
# 1. The table top's height: the densest thin layer low in each scan's cloud (a fifth of its
#    points); the axis' point moves along the axis onto it.
# 2. The axis' point across the axis: the shift s (table frame, 2 DOF) and each further scan's
#    turn psi_j about the axis (its start angle differs) that bring the clouds together: a robust
#    (truncated) mean squared distance of each scan's object points to the first scan's, minimised
#    by Nelder-Mead from the best psi of a coarse search.
#
# The axis' direction is the board's: fitted instead to the table top's own plane (its points of
# every frame lie on one plane in the camera frame where the table is square to its axis), it
# tilted by 1.5 deg on FabScan's scans and the clouds agreed less (81 % against 91 % within 1 mm),
# the table no flatter.

TABLE_BIN_M = 0.0005         # the table-top search's histogram bin
TABLE_BAND_M = 0.0015        # table-top points: this near the densest layer at the bottom
OBJECT_ABOVE_M = 0.003       # object points: this far above the table top
TABLE_CLEAR_M = 0.003        # the free table top: this far from the object's foot and the table's rim
AGREE_M = 0.001              # "agreeing": within this of the other cloud
TRUNCATE_M = 0.003           # the merge's cost counts no distance beyond this
MERGE_POINTS = 20000         # points per scan the merge's cost uses (a fixed random subsample)


@dataclass(frozen=True)
class ScanPoints:
    """One scan's laser points in the camera frame.

    Attributes:
        points: (N, 3) float64 camera frame, metres.
        phi: (N,) float64 the table's angle phi of each point's frame, radians.
    """

    points: np.ndarray
    phi: np.ndarray


@dataclass(frozen=True)
class AxisRefinement:
    """The axis as the scans place it.

    Attributes:
        axis: (3,) unit, camera frame (phi increasing right-handed about it).
        center_m: (3,) the axis' point on the table top, camera frame.
        turns_deg: (J,) each scan's turn about the axis onto the first (0 for the first).
        height_shift_m: how far the table top moved along the axis.
        center_shift_m: how far the axis' point moved across the axis.
        table_rms_m: (J,) the free table top's RMS off its plane in each scan's cloud, metres
            (:func:`table_flatness`); table_layer_rms_m the same of the whole layer (the object's
            foot and the table's rim in it).
        agree_before, agree_after: the share of the other scans' object points within AGREE_M
            of the first scan's after the best turn alone, with the board's axis and with this.
        refined: whether the axis was refined (else it is the calibration's).
    """

    axis: np.ndarray
    center_m: np.ndarray
    turns_deg: np.ndarray
    height_shift_m: float
    center_shift_m: float
    table_rms_m: np.ndarray
    agree_before: float
    agree_after: float
    refined: bool = True
    table_layer_rms_m: np.ndarray | None = None


def _head_rotation(axis) -> np.ndarray:
    """M of a turntable with this axis (:func:`lvlgpu.rangefinder.device.head_rotation`)."""
    from types import SimpleNamespace

    from lvlgpu.rangefinder.device import head_rotation

    return head_rotation(SimpleNamespace(head_axis=tuple(np.asarray(axis, np.float64))))


def to_table(points: np.ndarray, phi: np.ndarray, axis, center) -> np.ndarray:
    """(N, 3) table-frame points of camera-frame points seen at table angles phi:
    R_z(-phi) M (X - c) (CONVENTIONS.md, "Turntables")."""
    m = _head_rotation(axis)
    q = (np.asarray(points, np.float64) - np.asarray(center, np.float64)) @ m.T
    c, s = np.cos(-phi), np.sin(-phi)
    return np.column_stack([c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1], q[:, 2]])


def from_table(points: np.ndarray, phi: np.ndarray, axis, center) -> np.ndarray:
    """The inverse of :func:`to_table`: camera-frame points of table-frame points."""
    m = _head_rotation(axis)
    p = np.asarray(points, np.float64)
    c, s = np.cos(phi), np.sin(phi)
    q = np.column_stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]])
    return q @ m + np.asarray(center, np.float64)


def table_top(z: np.ndarray, *, band_m: float = TABLE_BAND_M) -> np.ndarray:
    """(N,) bool: the points of the densest thin layer in the lowest quarter of the heights z (a
    turntable cloud's table top: a fifth of its points in a millimetre)."""
    lo, hi = np.percentile(z, [0.5, 99.5])
    low = z[(z >= lo) & (z <= lo + 0.25 * (hi - lo))]
    if len(low) < 10:
        return np.zeros(len(z), bool)
    hist, edges = np.histogram(low, bins=max(1, int(np.ceil((low.max() - low.min()) / TABLE_BIN_M))))
    peak = edges[int(np.argmax(hist))] + TABLE_BIN_M / 2
    return np.abs(z - peak) < band_m


def _turned(p: np.ndarray, psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.column_stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]])


def _moved(p: np.ndarray, phi: np.ndarray, shift) -> np.ndarray:
    """Table-frame points as placed with the axis' point moved by ``shift`` (table frame at
    phi = 0, across the axis): p' = p - R_z(-phi) shift."""
    c, sn = np.cos(-phi), np.sin(-phi)
    return p - np.column_stack([c * shift[0] - sn * shift[1], sn * shift[0] + c * shift[1],
                                np.zeros(len(p))])


def table_flatness(points: np.ndarray, *, free: bool = True, clear_m: float = TABLE_CLEAR_M,
                   rim_m: float = TABLE_CLEAR_M) -> float:
    """RMS distance (metres) of a table-frame cloud's free table top from its least-squares plane;
    NaN where none is found (``free=False``: of the table's whole layer).

    The free table top: the points of the table's layer (:func:`table_top`) farther than
    ``clear_m`` across the axis from every point of the object above it (where the object's foot
    meets the table, its lowest points fall in the layer) and ``rim_m`` inside the layer's outer
    radius (the table's rounded rim). On FabScan's scans the whole layer is 0.51 / 0.58 mm off
    its plane, its 15-25 mm ring at the bust's foot 0.66 / 0.94 mm and its outer 5 mm 0.66 /
    0.61 mm, the free top between them 0.10-0.18 mm.
    """
    from scipy.spatial import cKDTree

    layer = table_top(points[:, 2])
    top = points[layer]
    if len(top) < 10:
        return float("nan")
    obj = points[points[:, 2] > float(np.median(top[:, 2])) + OBJECT_ABOVE_M]
    r = np.hypot(top[:, 0], top[:, 1])
    keep = r < np.percentile(r, 99.5) - rim_m if free else np.ones(len(top), bool)
    if len(obj) and free:
        keep &= cKDTree(obj[:, :2]).query(top[:, :2], distance_upper_bound=clear_m)[0] > clear_m
    top = top[keep]
    if len(top) < 10:
        return float("nan")
    centre = top.mean(axis=0)
    _, _, vt = np.linalg.svd(top - centre, full_matrices=False)
    return float(np.sqrt(np.mean(((top - centre) @ vt[2]) ** 2)))


@dataclass(frozen=True)
class MergedScans:
    """Several scans of one object in one table frame (:func:`merge_scans`).

    Attributes:
        points: per scan (N_j, 3) float64 table-frame points, turned onto the first scan.
        refinement: the axis as placed (refined or the board's) and the agreement figures.
    """

    points: list
    refinement: "AxisRefinement"

    def record(self) -> dict:
        """summary.json's ``merge``: turns, shifts, agreement and table flatness (mm, deg)."""
        r = self.refinement
        return {"turns_deg": [float(v) for v in r.turns_deg], "refined": r.refined,
                "head_axis": [float(v) for v in r.axis], "head_center_m": [float(v) for v in r.center_m],
                "height_shift_mm": r.height_shift_m * 1000.0, "center_shift_mm": r.center_shift_m * 1000.0,
                "agree_1mm_before": r.agree_before, "agree_1mm": r.agree_after,
                "table_rms_mm": [float(v) * 1000.0 for v in r.table_rms_m],
                "table_layer_rms_mm": [float(v) * 1000.0 for v in r.table_layer_rms_m]}


def merge_scans(scans: list[ScanPoints], axis, center, *, refine: bool, seed: int = 0,
                where: str = "scans") -> MergedScans:
    """One table frame for several lasers' scans of one object (the comment above).

    Args:
        scans: two or more, camera frame; the first is the reference of the turns.
        axis, center: the calibration's axis and its point on the table top (camera frame).
        refine: move the axis' point onto the scans' table top (along the axis) and across the
            axis to where the scans agree best; else only each scan's turn is found.

    Raises:
        InputError: fewer than two scans, no table top where refining, or scipy missing.
    """
    try:
        from scipy.optimize import minimize
        from scipy.spatial import cKDTree
    except ImportError:
        raise InputError("merging scans needs scipy (pip install 'lvlgpu[register]')", path=where) from None
    if len(scans) < 2:
        raise InputError("merging needs scans by two or more lasers", path=where)
    a, c0 = np.asarray(axis, np.float64), np.asarray(center, np.float64)
    c1 = c0
    if refine:  # the table top: the densest layer low in each scan, along the board's axis
        heights = []
        for sc in scans:
            z = to_table(sc.points, sc.phi, a, c0)[:, 2]
            heights.append(z[table_top(z)])
        pooled = np.concatenate(heights)
        if len(pooled) < 100:
            raise InputError(f"only {len(pooled)} table-top points in the scans: the table top must "
                             "show around the object to refine the axis", path=where)
        c1 = c0 + float(np.median(pooled)) * a
    rng = np.random.default_rng(seed)
    objs, whole = [], []   # the cost's subsample of each scan's object points, and all of them
    for sc in scans:
        t = to_table(sc.points, sc.phi, a, c1)
        top = t[table_top(t[:, 2]), 2]  # the object: above the table top the scan shows
        floor = float(np.median(top)) if len(top) >= 10 else 0.0
        keep = np.flatnonzero(t[:, 2] > floor + OBJECT_ABOVE_M)
        whole.append((t[keep], sc.phi[keep]))
        keep = np.arange(len(keep)) if len(keep) <= MERGE_POINTS else rng.choice(len(keep), MERGE_POINTS,
                                                                                  replace=False)
        objs.append((whole[-1][0][keep], whole[-1][1][keep]))

    def cost(shift, psis, *, truncate=TRUNCATE_M, stride=1):
        tree = cKDTree(_moved(*objs[0], shift))
        total = 0.0
        for j in range(1, len(objs)):
            p = _turned(_moved(*objs[j], shift)[::stride], psis[j - 1])
            dist, _ = tree.query(p, distance_upper_bound=truncate)
            total += float(np.mean(np.minimum(dist, truncate) ** 2))
        return total / truncate ** 2

    def agree(shift, psis) -> float:  # all the points: a subsample would leave gaps between them
        tree = cKDTree(_moved(*whole[0], shift))
        near = [tree.query(_turned(_moved(*whole[j], shift), psis[j - 1]),
                           distance_upper_bound=AGREE_M)[0] < AGREE_M for j in range(1, len(whole))]
        return float(np.mean(np.concatenate(near)))

    zero = np.zeros(2)
    psis = []
    for j in range(1, len(objs)):  # each scan's turn: a coarse search, then a finer one
        def one(psi, j=j):
            return cost(zero, [psi if i == j - 1 else 0.0 for i in range(len(objs) - 1)],
                        truncate=4 * TRUNCATE_M, stride=4)
        grid = np.radians(np.arange(0.0, 360.0, 2.0))
        best = grid[int(np.argmin([one(p) for p in grid]))]
        fine = best + np.radians(np.arange(-2.0, 2.01, 0.25))
        psis.append(float(fine[int(np.argmin([one(p) for p in fine]))]))
    before = agree(zero, psis)
    n_shift = 2 if refine else 0
    x0 = np.concatenate([np.zeros(n_shift), psis])
    step = np.concatenate([np.full(n_shift, 0.002), np.full(len(psis), np.radians(1.0))])

    def fun(x):
        return cost(x[:2] if refine else zero, list(x[n_shift:]))

    res = minimize(fun, x0, method="Nelder-Mead",
                   options={"initial_simplex": np.vstack([x0] + [x0 + np.eye(len(x0))[i] * step[i]
                                                                 for i in range(len(x0))]),
                            "xatol": 1e-6, "fatol": 1e-7, "maxiter": 400 * len(x0)})
    shift = res.x[:2] if refine else zero
    psis = [float(v) for v in res.x[n_shift:]]
    after = agree(shift, psis)
    c2 = from_table(np.array([[shift[0], shift[1], 0.0]]), np.zeros(1), a, c1)[0]
    placed = []
    for j, sc in enumerate(scans):
        t = to_table(sc.points, sc.phi, a, c2)
        placed.append(t if j == 0 else _turned(t, psis[j - 1]))
    fit = AxisRefinement(axis=a, center_m=c2, turns_deg=np.degrees([0.0] + psis) % 360.0,
                         height_shift_m=float(a @ (c1 - c0)), center_shift_m=float(np.hypot(*shift)),
                         table_rms_m=np.array([table_flatness(p) for p in placed]),
                         table_layer_rms_m=np.array([table_flatness(p, free=False)
                                                     for p in placed]),
                         agree_before=before, agree_after=after, refined=refine)
    return MergedScans(placed, fit)
