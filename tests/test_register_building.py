"""Issue 24's building: 30 positions through rooms, corridor and doors, around a loop.

The campaign is part B's simulator (lvlgpu.sim.building.simulate_campaign): scan.toml poses off by
up to 15 cm, 5 cm in height and 8 deg; position 0 exact (the site frame is the building's). Every
pose must come out within 0.2 deg and 2 cm of the truth, the stated 1-sigma must cover the error
(at least 90 % of the positions within 2 sigma), and without the loop's links the same campaign
must show its drift (the loop is what holds it). The same holds for a sparse campaign of 12
positions (3.5 m apart, most pairs joined through a door, where two faces of a thin partition are
a repeated structure), and the floor plan drawn from the registered 30 positions meets the plan's
own criteria (tests/test_floorplan.py checks it at the true poses).
"""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.register import RegisterSettings, pose_error, register_clouds
from lvlgpu.register.pipeline import solve_parts
from lvlgpu.register.posegraph import Prior

N = 30
SCAN = {"steps": 480, "rows": 100}  # 48 k points a position: the test's budget; the bench runs 90 k


def _registered(n: int, **settings):
    from lvlgpu.sim.building import simulate_campaign

    camp = simulate_campaign(n, seed=0, **SCAN)
    clouds = [p.points for p in camp.positions]
    priors = camp.priors()
    truth = [p.matrix for p in camp.positions]
    reg = register_clouds(clouds, priors=priors, names=[p.name for p in camp.positions], workers=2,
                          settings=RegisterSettings(**settings))
    return camp, priors, truth, reg


@pytest.fixture(scope="module")
def building():
    return _registered(N)


@pytest.fixture(scope="module")
def sparse():
    return _registered(12)


def _errors(poses, priors, truth):
    rot, dist = [], []
    for k in range(len(truth)):
        head = np.r_[priors[k].position_m, 1.0]
        rot.append(pose_error(poses[k], truth[k])[0])
        dist.append((poses[k] @ head - truth[k] @ head)[:3])
    return np.array(rot), np.array(dist)


@pytest.mark.slow
def test_building_every_pose_within_tolerance(building):
    _, priors, truth, reg = building
    assert reg.failed == [] and len(reg.parts) == 1
    assert reg.candidates <= 4 * N
    rot, err = _errors(reg.poses, priors, truth)
    assert rot.max() <= 0.2, rot.round(3)
    assert np.linalg.norm(err, axis=1).max() <= 0.02, np.abs(err).max(axis=0)


@pytest.mark.slow
def test_building_sigma_covers_the_truth(building):
    _, priors, truth, reg = building
    _, err = _errors(reg.poses, priors, truth)
    inside = [bool(np.all(np.abs(err[k]) <= 2 * np.asarray(reg.sigma_m[k], float) + 1e-4)) for k in range(1, N)]
    assert np.mean(inside) >= 0.9, inside


@pytest.mark.slow
def test_building_without_the_loop_drifts(building):
    _, priors, truth, reg = building
    loop = [e for e in reg.edges if abs(e.i - e.j) > N / 2]  # the route's end back to its start
    assert loop, "the campaign closes its loop"
    chain = [e for e in reg.edges if abs(e.i - e.j) <= N / 2]
    links = [dict(lk) for lk in reg.links]
    open_graph = solve_parts(N, chain, priors, [str(k) for k in range(N)], settings=RegisterSettings(),
                             voxel_m=0.02, links=links)
    rot_open, err_open = _errors([open_graph["poses"][k] for k in range(N)], priors, truth)
    rot_loop, err_loop = _errors(reg.poses, priors, truth)
    drift, closed = np.linalg.norm(err_open, axis=1).max(), np.linalg.norm(err_loop, axis=1).max()
    # the heading drifts along the chain (measured: 0.0119 deg against 0.0079 deg with the loop at
    # this size, 0.0066 against 0.0033 deg on average). Since the ICP takes normals from flat cells
    # only (issue 29) the chain's positions no longer drift measurably at 30 positions (1.0 mm on
    # average open, 1.2 mm closed; the worst 2.9 and 3.0 mm): the priors and the chain hold them
    assert rot_open.max() > 1.25 * rot_loop.max(), (rot_open.max(), rot_loop.max())
    assert rot_open.mean() > 1.5 * rot_loop.mean(), (rot_open.mean(), rot_loop.mean())
    assert drift < 0.01 and closed < 0.01, (drift, closed)
    # registration.json states it without the truth: how far the loops move the positions
    check = reg.loop_check
    assert check is not None and check["loop_links"]
    assert check["max_turn_deg"] > 0.5 * (rot_open.max() - rot_loop.max())


@pytest.mark.slow
def test_sparse_campaign_every_pose_within_tolerance(sparse):
    """12 positions: without the normal check pairs laid one face of a 12 cm partition, seen through
    a door, on its other face, and 8 positions came out 12-23 cm off in y (docs/registration.md)."""
    _, priors, truth, reg = sparse
    n = len(truth)
    assert reg.failed == [] and len(reg.parts) == 1
    assert reg.candidates <= 4 * n
    rot, err = _errors(reg.poses, priors, truth)
    assert rot.max() <= 0.2, rot.round(3)
    assert np.linalg.norm(err, axis=1).max() <= 0.02, np.abs(err).max(axis=0)
    inside = [bool(np.all(np.abs(err[k]) <= 2 * np.asarray(reg.sigma_m[k], float) + 1e-4)) for k in range(1, n)]
    assert np.mean(inside) >= 0.9, inside
    # every edge the graph kept is a right match: within 1 cm of the truth's relative pose
    for e in reg.edges:
        rel = np.linalg.inv(truth[e.i]) @ truth[e.j]
        head = np.r_[priors[e.j].position_m, 1.0]
        assert np.linalg.norm((e.pose @ head - rel @ head)[:3]) <= 0.01, (e.i, e.j)


def _check_registered_plan(camp, priors, reg) -> None:
    """The plan of the positions merged at their registered poses (not the true ones): every wall
    within 2 cm and 0.5 deg, every room's area within 1.5 %, every door within 5 cm of its width,
    nothing more than 5 cm from a true wall (tests/test_floorplan.py's checks)."""
    pytest.importorskip("shapely")
    from test_floorplan import check_plan_against_truth

    from lvlgpu.planes import extract_planes
    from lvlgpu.planes.floorplan import floor_plan
    from lvlgpu.register.pipeline import merge_clouds

    pts, cols, _ = merge_clouds([p.points for p in camp.positions], reg.poses, [p.colors for p in camp.positions])
    heads = [(pose @ np.r_[pr.position_m, 1.0])[:3] for pose, pr in zip(reg.poses, priors)]
    doc = floor_plan(pts, extract_planes(pts, cols), positions=heads).to_json()
    check_plan_against_truth(doc, camp.building.to_json())


@pytest.mark.slow
def test_floor_plan_of_the_registered_building(building):
    camp, priors, _, reg = building
    _check_registered_plan(camp, priors, reg)


@pytest.mark.slow
def test_floor_plan_of_the_registered_sparse_campaign(sparse):
    camp, priors, _, reg = sparse
    _check_registered_plan(camp, priors, reg)
