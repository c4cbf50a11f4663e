"""Campaigns of many positions: candidate pairs, the loop, parts, contradictory priors, thinning, Dask.

The clouds come from tests/building_clouds.py: a ring of six rooms with doors, a position in each
room and one in each door, scanned by ray casting at +-15 deg from 1.2 m (no floor, no ceiling),
scan.toml poses off by up to 15 cm, 8 deg and 5 cm in height, position 0 exact. Small scans
(21,600 rays) keep the tests fast; docs/registration.md gives the full-size figures.
"""

from __future__ import annotations

import numpy as np
import pytest

from building_clouds import campaign
from lvlgpu.register import RegisterSettings, pose_error, register_clouds
from lvlgpu.register.pipeline import merge_clouds, thin_overlaps
from lvlgpu.register.posegraph import Prior

SMALL = {"azimuth": 360, "elevation": 60}


@pytest.fixture(scope="module")
def ring():
    return campaign(seed=3, **SMALL)


@pytest.fixture(scope="module")
def ring_registration(ring):
    clouds, priors, truth, _ = ring
    return register_clouds(clouds, priors=priors, names=[f"p{k}" for k in range(len(clouds))], workers=2)


def _head_error(reg, priors, truth, k):
    head = np.r_[priors[k].position_m, 1.0]
    return (reg.poses[k] @ head - truth[k] @ head)[:3]


def test_ring_campaign_candidates_loop_and_accuracy(ring, ring_registration):
    clouds, priors, truth, _ = ring
    reg = ring_registration
    n = len(clouds)
    assert n == 12 and reg.failed == [] and reg.parts == [list(range(n))]
    assert reg.candidates <= 4 * n  # not the n (n - 1) / 2 = 66 of every pair
    kept = {tuple(e) for e in ((x.i, x.j) for x in reg.edges)}
    # the loop closes: the last door station links back to the first room
    assert any(n - 1 in e and (0 in e or 1 in e) for e in kept), kept
    for k in range(n):
        rot, _ = pose_error(reg.poses[k], truth[k])
        err = _head_error(reg, priors, truth, k)
        assert rot <= 0.5 and np.hypot(err[0], err[1]) <= 0.02, (k, rot, err)
        assert abs(err[2]) <= 0.05 + 0.01, (k, err)  # no floor: the height is scan.toml's at worst
    links = [lk for lk in reg.links if lk["kept"]]
    assert all(lk["residual_m"] is not None and lk["residual_m"] < 0.03 for lk in links)


def test_ring_campaign_sigma_covers_the_truth(ring, ring_registration):
    clouds, priors, truth, _ = ring
    reg = ring_registration
    inside = 0
    for k in range(1, len(clouds)):
        err = _head_error(reg, priors, truth, k)
        sigma = np.asarray(reg.sigma_m[k], float)
        inside += bool(np.all(np.abs(err) <= 2 * sigma + 1e-3))
    assert inside >= 0.9 * (len(clouds) - 1), inside


def test_graph_in_parts_registers_each_and_names_them(ring):
    from lvlgpu.engine.place import registration_failed

    clouds, priors, truth, _ = ring
    pick = [0, 1, 6, 7]  # two rooms on opposite sides of the ring, and their doors
    reg = register_clouds([clouds[k] for k in pick], priors=[priors[k] for k in pick],
                          names=[f"p{k}" for k in pick])
    assert reg.parts == [[0, 1], [2, 3]] and registration_failed(reg)
    assert any(w.startswith("p6, p7: overlap(s) none of the reference part") for w in reg.warnings)
    for local, k in enumerate(pick):  # each part registered; the far one placed by its priors
        err = _head_error(reg, [priors[i] for i in pick], [truth[i] for i in pick], local)
        assert reg.poses[local] is not None and np.linalg.norm(err) < 0.4


def test_contradictory_priors_are_reported_not_averaged(ring):
    clouds, priors, truth, _ = ring
    # position 7 (a door across the ring) with position 2's scan.toml: the two are "at one spot",
    # yet their scans do not overlap
    liar = Prior(tuple(np.add(priors[2].position_m, (0.05, 0.0, 0.0))))
    shifted = clouds[7] - np.asarray(priors[7].position_m) + np.asarray(liar.position_m)
    pick = [0, 1, 2]
    reg = register_clouds([clouds[k] for k in pick] + [shifted], priors=[priors[k] for k in pick] + [liar],
                          names=["p0", "p1", "p2", "p7"])
    # not joined to p2 (its rooms look like another door's, so it may well find a partner elsewhere:
    # the ring's rooms are alike; what matters is that the two are reported, not averaged)
    assert not any(lk["kept"] for lk in reg.links if lk["inputs"] == [2, 3])
    assert any(c["inputs"] == [2, 3] for c in reg.contradictions), reg.contradictions
    assert any("p2 and p7: scan.toml puts them 0.05 m apart" in w for w in reg.warnings), reg.warnings
    rot, _ = pose_error(reg.poses[2], truth[2])  # p2 itself is not pulled towards p7
    assert rot <= 0.5


def test_thinning_keeps_one_position_per_voxel():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (5000, 3))
    b = rng.uniform(0.5, 1.5, (5000, 3))  # overlaps a in [0.5, 1]^3
    pts, _, src = merge_clouds([a, b], [np.eye(4), np.eye(4)], voxel_m=0.1)
    keys = np.floor(pts / 0.1).astype(int)
    cells = {}
    for key, s in zip(map(tuple, keys), src):
        cells.setdefault(key, set()).add(int(s))
    assert all(len(v) == 1 for v in cells.values())
    alone_a = np.all(a < 0.5, axis=1)  # voxels only a sees keep all of a's points there
    assert np.sum((src == 0) & np.all(pts < 0.5, axis=1)) == alone_a.sum()
    assert len(pts) < 10000
    mask = thin_overlaps(np.vstack([a, b]), np.r_[np.zeros(5000, int), np.ones(5000, int)], 10.0)
    assert mask.sum() == 5000  # one voxel: one source wins (a tie goes to either, whole)


def test_dask_client_gives_the_same_registration(ring):
    distributed = pytest.importorskip("distributed")
    clouds, priors, _, _ = ring
    pick = [0, 1, 2, 3]
    kw = {"priors": [priors[k] for k in pick], "settings": RegisterSettings(seed=1)}
    local = register_clouds([clouds[k] for k in pick], **kw)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        remote = register_clouds([clouds[k] for k in pick], client=client, **kw)
    for a, b in zip(local.poses, remote.poses):
        np.testing.assert_allclose(a, b, atol=1e-9)
    assert [lk["inputs"] for lk in local.links] == [lk["inputs"] for lk in remote.links]
