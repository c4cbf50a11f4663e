"""Degeneracy analysis, ICP that does not slide, and the pose graph against GTSAM (the oracle).

The graph's own solver (Levenberg-Marquardt, analytic Jacobians) and GTSAM 4.3 solve the same
factors in their own conventions (gtsam_graph.py converts them): poses and marginal covariances
must agree. The analysis must find the direction walls leave free, and only that one.
"""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.register import apply_pose, invert_pose, make_pose, pose_error
from lvlgpu.register.degeneracy import analyse, describe_free, spread
from lvlgpu.register.geometry import rotation_from_vector, voxel_downsample
from lvlgpu.register.icp import Target, evaluate, icp_numpy
from lvlgpu.register.posegraph import Edge, Prior, head_sigmas, solve_graph


def _walls(seed, n=60000, *, floor=False, corridor=False):
    """A 5 x 4 m room's walls in a 2 m band (no floor or ceiling), a box in a corner; or a corridor."""
    rng = np.random.default_rng(seed)
    if corridor:  # two long walls and a floor: nothing fixes x
        x = rng.uniform(0, 20, n)
        side = rng.integers(0, 3, n)
        y = np.choose(side, [np.zeros(n), np.full(n, 2.0), rng.uniform(0, 2, n)])
        z = np.where(side == 2, 0.0, rng.uniform(0.2, 2.2, n))
        return np.stack([x, y, z], 1) + rng.normal(0, 0.002, (n, 3))
    k = rng.integers(0, 4, n)
    u = rng.random(n)
    x = np.choose(k, [u * 5, u * 5, np.zeros(n), np.full(n, 5.0)])
    y = np.choose(k, [np.zeros(n), np.full(n, 4.0), u * 4, u * 4])
    z = rng.uniform(0.6, 1.8, n)
    pts = np.stack([x, y, z], 1)
    if floor:
        f = np.stack([rng.uniform(0, 5, n // 4), rng.uniform(0, 4, n // 4), np.zeros(n // 4)], 1)
        pts = np.vstack([pts, f])
    return pts + rng.normal(0, 0.002, pts.shape)


def _information(points, normals):
    jac = np.hstack([np.cross(points, normals), normals])
    return jac.T @ jac


@pytest.mark.parametrize("case,free", [("walls", ["z"]), ("box", []), ("corridor", ["x"])])
def test_analysis_finds_what_the_surfaces_leave_free(case, free):
    pts = _walls(0, floor=case == "box", corridor=case == "corridor")
    target = Target.build(pts, normal_voxel_m=0.1)
    c, scale = spread(target.points)
    con = analyse(_information(target.points, target.normals), len(target.points), c, scale)
    assert con.free_axes() == free
    if free:
        # the free direction is the axis itself, the constrained ones orthogonal to it
        k = ["rx", "ry", "rz", "x", "y", "z"].index(free[0])
        np.testing.assert_allclose(np.abs(con.free_vectors[:, 0]), np.eye(6)[k], atol=1e-12)
    assert con.strength > 0.002


def test_describe_free_in_words():
    assert describe_free(["z"]) == "height"
    assert describe_free(["x", "z"]) == "position along x and height"
    assert describe_free(["rz", "x", "z"]) == "heading, position along x and height"


def test_subspace_icp_keeps_the_height_where_the_prior_put_it():
    a = voxel_downsample(_walls(1), 0.02)
    b = voxel_downsample(_walls(2), 0.02)
    truth = make_pose(rotation_from_vector([0.0, 0.0, np.radians(2.0)]), [0.06, -0.04, 0.0])
    src = apply_pose(invert_pose(truth), b)
    target = Target.build(a, normal_voxel_m=0.1)
    prior = make_pose(np.eye(3), [0.0, 0.0, 0.05])  # scan.toml: 5 cm too high, the rest unknown
    res = icp_numpy(src, target, prior, max_dist_m=[0.2, 0.1, 0.05], inlier_m=0.02, subspace=True)
    rot, _ = pose_error(res.pose, truth)
    assert rot < 0.02
    np.testing.assert_allclose(res.pose[:2, 3], truth[:2, 3], atol=0.002)
    # not moved along z: the overlap's centre is as high as the prior put it (a tilt about that
    # centre, which the walls do fix, moves the origin's z a little, never the centre's)
    c = src.mean(axis=0)
    assert apply_pose(res.pose, c[None])[0, 2] == pytest.approx(apply_pose(prior, c[None])[0, 2], abs=2e-4)
    assert evaluate(src, target, res.pose, 0.05, 0.02).overlap > 0.8


def _loop_graph(seed=0, n=30):
    """A 5 x 6 grid of positions, edges to right and upper neighbours, z free in every edge."""
    rng = np.random.default_rng(seed)
    heads = [np.array([3.0 * (k % 6), 3.0 * (k // 6), 1.2]) for k in range(n)]
    truth = {0: np.eye(4)}
    for k in range(1, n):
        r = rotation_from_vector([0, 0, rng.normal(0, 0.08)])
        truth[k] = make_pose(r, heads[k] - r @ heads[k] + rng.normal(0, 0.08, 3) * [1, 1, 0.3])
    h = np.diag([4e6, 4e6, 4e6, 1e6, 1e6, 0.0])
    edges = []
    for i, j in [(k, k + 1) for k in range(n - 1) if (k + 1) % 6] + [(k, k + 6) for k in range(n - 6)]:
        rel = invert_pose(truth[i]) @ truth[j]
        noise = make_pose(rotation_from_vector(rng.normal(0, 5e-4, 3)), np.r_[rng.normal(0, 1e-3, 2), 0.0])
        edges.append(Edge(i, j, noise @ rel, h, 0.5, 0.005))
    priors = {k: Prior(tuple(heads[k]), 0.1, 5.0) for k in range(1, n)}
    return heads, truth, edges, priors


def test_graph_solver_agrees_with_gtsam():
    pytest.importorskip("gtsam")
    from lvlgpu.register.gtsam_graph import solve_graph_gtsam

    heads, truth, edges, priors = _loop_graph()
    init = {k: np.eye(4) for k in truth}
    ours = solve_graph(init, edges, priors, fixed=0)
    theirs = solve_graph_gtsam(init, edges, priors, fixed=0)
    assert ours.converged
    for k in truth:
        rot, _ = pose_error(ours.poses[k], theirs.poses[k])
        p = np.r_[heads[k], 1.0]
        d = (ours.poses[k] @ p - theirs.poses[k] @ p)[:3]
        # z, free in every edge, carries centimetre residuals that the two charts (our rotation
        # vector + translation, GTSAM's SE(3) Log) weigh a little differently
        assert rot < 1e-3 and np.abs(d[:2]).max() < 1e-4 and abs(d[2]) < 1e-2, (k, rot, d)
        if k:
            s_ours, r_ours = head_sigmas(ours.covariance[k] / max(1.0, ours.variance_factor), heads[k])
            s_theirs, r_theirs = head_sigmas(theirs.covariance[k], heads[k])
            np.testing.assert_allclose(s_ours, s_theirs, rtol=0.02)
            np.testing.assert_allclose(r_ours, r_theirs, rtol=0.02)


def test_graph_holds_the_free_height_at_the_prior_and_says_so():
    heads, truth, edges, priors = _loop_graph(1)
    sol = solve_graph({k: np.eye(4) for k in truth}, edges, priors, fixed=0)
    for k in range(1, 30):
        sm, _ = head_sigmas(sol.covariance[k], heads[k])
        # z: no edge says anything, so it is scan.toml's (X = I there) with scan.toml's sigma, up
        # to the centimetre a 1 mrad tilt difference between the edges' frames lends it 15 m out
        moved = sol.poses[k] @ np.r_[heads[k], 1.0]
        assert moved[2] == pytest.approx(heads[k][2], abs=0.015)
        assert sm[2] == pytest.approx(0.1, rel=0.02)
        # across the grid the edges fix the positions to millimetres, 1-sigma covering the truth
        err = (moved - truth[k] @ np.r_[heads[k], 1.0])[:2]
        assert np.all(np.abs(err) <= 4 * sm[:2] + 1e-4), (k, err, sm)


def _thin_wall_views(seed):
    """Two views of a 12 cm partition (x -0.06 .. 0.06): A (head at x -2) sees its west face, B
    (head at x 2) its east face; both see the room's east wall (x 4; A through a door), a floor
    and a north wall (y 2). The partition's faces are the largest surfaces of each view; only the
    others are really shared."""
    rng = np.random.default_rng(seed)

    def wall_x(n, x, y0, y1):
        return np.stack([np.full(n, x), rng.uniform(y0, y1, n), rng.uniform(0.3, 2.0, n)], 1)

    def shared():
        floor = np.stack([rng.uniform(0.5, 4.0, 8000), rng.uniform(-2.0, 2.0, 8000), np.zeros(8000)], 1)
        north = np.stack([rng.uniform(0.5, 4.0, 4000), np.full(4000, 2.0), rng.uniform(0.3, 2.0, 4000)], 1)
        return [wall_x(6000, 4.0, -0.5, 0.5), floor, north]

    a = np.vstack([wall_x(30000, -0.06, -2.0, 2.0)] + shared())
    b = np.vstack([wall_x(30000, 0.06, -2.0, 2.0)] + shared())
    return (voxel_downsample(p + rng.normal(0, 0.002, p.shape), 0.02) for p in (a, b))


def test_oriented_normals_tell_a_thin_wall_s_two_faces_apart():
    """Issue 24's sparse campaign in small: B's prior puts it 8 cm west of the truth, its face of
    the partition 4 cm from A's face. Unoriented, ICP lays face on face (12 cm off); with each
    view's normals turned towards its head the two faces point apart (180 deg), their pairs are
    dropped, and the shared east wall brings B home."""
    a, b = _thin_wall_views(3)
    start = make_pose(np.eye(3), [-0.08, 0.0, 0.0])
    stages, inlier = [0.15, 0.08, 0.04], 0.02
    plain = icp_numpy(b, Target.build(a, normal_voxel_m=0.1), start, max_dist_m=stages, inlier_m=inlier)
    assert plain.pose[0, 3] == pytest.approx(-0.12, abs=0.01)  # the trap: face on face
    target = Target.build(a, normal_voxel_m=0.1, viewpoint=(-2.0, 0.0, 1.2))
    normals = Target.build(b, normal_voxel_m=0.1, viewpoint=(2.0, 0.0, 1.2)).normals_at(b)
    assert target.oriented and normals.shape == b.shape
    assert Target.build(a, normal_voxel_m=0.1).normals_at(a) is None  # no viewpoint: no check
    res = icp_numpy(b, target, start, max_dist_m=stages, inlier_m=inlier, source_normals=normals)
    np.testing.assert_allclose(res.pose[:3, 3], 0.0, atol=0.003)
    # the overlap counts agreeing normals only: face on face looks best unoriented, worst oriented
    right = evaluate(b, target, res.pose, 0.04, inlier, source_normals=normals).overlap
    wrong = evaluate(b, target, plain.pose, 0.04, inlier, source_normals=normals).overlap
    assert plain.overlap > 0.8 > right > wrong + 0.1, (plain.overlap, right, wrong)


def test_a_taped_height_holds_the_free_height_in_both_solvers():
    """scan.toml's height_sigma_m: z, which no edge of the grid constrains, is held to it (not to
    position_sigma_m), in our solver and in GTSAM's; x and y keep position_sigma_m's prior."""
    from dataclasses import replace

    heads, truth, edges, priors = _loop_graph(1)
    taped = {k: replace(p, height_sigma_m=0.003) for k, p in priors.items()}
    assert np.allclose(taped[1].position_sigma, [0.1, 0.1, 0.003])
    solvers = [solve_graph]
    try:
        from lvlgpu.register.gtsam_graph import solve_graph_gtsam
        solvers.append(solve_graph_gtsam)
    except ImportError:
        pass
    for solve in solvers:
        sol = solve({k: np.eye(4) for k in truth}, edges, taped, fixed=0)
        for k in range(1, 30):
            sm, _ = head_sigmas(sol.covariance[k] / max(1.0, getattr(sol, "variance_factor", 1.0)), heads[k])
            assert sm[2] == pytest.approx(0.003, rel=0.05), (solve.__name__, k, sm)
            assert sm[0] < 0.05 and sm[1] < 0.05  # the grid's edges hold x and y
            moved = sol.poses[k] @ np.r_[heads[k], 1.0]
            assert moved[2] == pytest.approx(heads[k][2], abs=0.01)
