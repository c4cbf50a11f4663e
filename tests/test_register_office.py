"""Issue 29: building campaigns at the devices' own geometry (the office of
lvlgpu.sim.building.office_building scanned by the test scanner's and the paper scanner's laser
lines from surveyor stations), and links judged by what they constrain.

The campaign's truth is the simulator's (true poses, the building's surfaces); the registration
is judged against it after the site's one rigid motion (sim.building.campaign_errors).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lvlgpu.register import RegisterSettings, register_clouds
from lvlgpu.register.degeneracy import analyse, release
from lvlgpu.register.pipeline import _part_reasons, judge_edge
from lvlgpu.register.posegraph import Edge, Prior, exp6
from lvlgpu.sim.building import (CEILING_ID, FLOOR_ID, campaign_errors, office_building, simulate_campaign,
                                 surveyor_stations)


@pytest.fixture(scope="module")
def office16():
    return simulate_campaign(16, seed=0, scanner="test", row_step=8)


@pytest.fixture(scope="module")
def office16_full():
    return simulate_campaign(16, seed=0, scanner="test")  # 180 lines x 486 rows: ~87 k points a position


def test_the_office_is_the_issues_building():
    b = office_building()
    assert b.height_m == pytest.approx(2.7)
    assert {w.thickness_m for w in b.walls} == {0.12}
    doors = b.doors()
    assert len(doors) == 5 and all(d["width_m"] == pytest.approx(1.0) for d in doors)
    pairs = {tuple(sorted(d["rooms"])) for d in doors}
    assert ("R1", "R2") in pairs  # corridor - R1 - R2 - corridor is a loop
    assert {"R1", "R2", "R3", "R4"} <= {r for d in doors for r in d["rooms"]}
    angles = [math.degrees(math.atan2(*np.subtract(w.p1, w.p0)[::-1])) % 180 for w in b.walls]
    assert sum(1 for a in angles if min(a % 90, 90 - a % 90) > 5) == 1  # one wall leans in plan


@pytest.mark.parametrize("n, doorway, per_room, corridor", [(16, 5, 2, 3), (30, 5, 4, 9)])
def test_surveyor_stations(n, doorway, per_room, corridor):
    b = office_building()
    st = surveyor_stations(b, n, rng=np.random.default_rng(0))
    where = [w for _, w in st]
    assert len(st) == n
    assert sum(w.startswith("D") for w in where) == doorway
    assert all(where.count(r) == per_room for r in ("R1", "R2", "R3", "R4"))
    assert where.count("corridor") == corridor
    door_xy = {d["name"]: 0.5 * (np.asarray(d["p0"]) + np.asarray(d["p1"])) for d in b.doors()}
    for xy, w in st:  # a doorway station stands in its door; the others clear of the walls
        if w in door_xy:
            assert np.allclose(xy, door_xy[w])
        else:
            assert b.clearance(xy) >= 0.5
    xs = sorted(xy[0] for xy, w in st if w == "corridor")
    assert xs[0] < 2.5 and xs[-1] > 9.5  # the corridor covered


def test_test_scanner_campaign_geometry(office16):
    c = office16
    assert c.settings["scanner"] == "test" and c.settings["steps"] == 180
    for p in c.positions:
        rel = p.points @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3] - np.asarray(p.true_position_m)
        # vertical lines within the camera's +-14.9 deg: the floor and the ceiling only 4 m away
        # and more (a head at 1.1 .. 1.5 m), a few per cent of the points
        horiz = np.hypot(rel[:, 0], rel[:, 1])
        far = np.isin(p.surface, [FLOOR_ID, CEILING_ID])
        assert far.mean() < 0.06 and (horiz[far] > 4.0).all()
        depth = np.sqrt(np.maximum(horiz ** 2 - 0.2 ** 2, 1e-12))  # along d, from the laser at P + h r
        assert np.degrees(np.arctan2(np.abs(rel[:, 2]), depth)).max() < 15.0
        # the tripod height is exact, the rest within 15 cm and 8 deg
        assert p.position_m[2] == p.true_position_m[2]
        assert math.dist(p.position_m[:2], p.true_position_m[:2]) <= 0.15 + 1e-9
        assert abs(p.start_angle_deg - p.true_start_angle_deg) <= 8.0 + 1e-9
    # lines 2 deg apart: azimuths of one position's points fall on 180 lines (phi_k, seen from P + h r)
    assert sum(p.room.startswith("D") for p in c.positions) == 5


def test_paper_scanner_sees_the_floor_nearby_and_more_rows():
    c = simulate_campaign(16, seed=1, scanner="paper", row_step=64)
    assert c.settings["steps"] == 336
    p = c.positions[0]
    assert np.isin(p.surface, [FLOOR_ID]).any()  # +-28 deg reaches the floor 2.3 m from a 1.2 m head
    truth = p.points @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3]
    from lvlgpu.sim.building import surface_distance

    assert np.nanmedian(surface_distance(c.building, truth, p.surface)) < 0.005


def _constraint(weak_axis_eig: float):
    """A corridor-like analysis: x (along) weakly held, y and heading strongly, z free."""
    h = np.diag([0.05, 0.05, 0.5, weak_axis_eig, 0.9, 0.0]) * 1000.0
    return analyse(h, 1000, np.zeros(3), 1.0), h


def test_a_corridor_link_disagreeing_along_its_length_is_released_not_dropped():
    c, h = _constraint(0.02)
    e = Edge(0, 1, exp6(np.r_[0, 0, 0, 0.08, 0.0, 0.0]), h, 0.3, 0.01, ("z",), c.strength, np.zeros(3), c)
    score, off = judge_edge(e, np.eye(4), np.eye(4), max_deg=1.0, max_m=0.03, weak=0.05)
    assert score < 1.0 and off is not None
    held, info = release(c, h, off)
    assert "x" in held.free_axes() and np.allclose(info[3, 3], 0.0, atol=1e-9)
    # the same 8 cm across the corridor is a wrong match
    e = Edge(0, 1, exp6(np.r_[0, 0, 0, 0.0, 0.08, 0.0]), h, 0.3, 0.01, ("z",), c.strength, np.zeros(3), c)
    score, off = judge_edge(e, np.eye(4), np.eye(4), max_deg=1.0, max_m=0.03, weak=0.05)
    assert score > 1.0
    # ... unless the rest of the graph places the two no better than 5 cm there (priors alone)
    cov = np.diag([1e-6] * 3 + [0.05 ** 2] * 3)
    score, _ = judge_edge(e, np.eye(4), np.eye(4), max_deg=1.0, max_m=0.03, weak=0.05, covariance=cov)
    assert score < 1.0


def test_parts_say_which_links_were_tried_and_why():
    links = {(0, 1): {"inputs": [0, 1], "kept": True, "reason": None},
             (1, 2): {"inputs": [1, 2], "kept": False, "reason": "overlap 0.03 below 0.05: they share almost nothing"},
             (0, 2): {"inputs": [0, 2], "kept": False, "overlap": 0.2,
                      "reason": "disagrees with the other pairs and the priors (a wrong match)"}}
    out = _part_reasons([[0, 1], [2], [3]], 0, ["a", "b", "c", "d"], links)
    assert "share almost nothing" in out[0] and "disagrees" in out[0]
    assert out[1].startswith("c (a part)") and "c -> b" in out[1]
    assert "no link to the rest was tried" in out[2]


def test_min_overlap_flag_applies_to_scan_sets():
    import argparse

    from lvlgpu.cli.register import add_register_arguments, register_settings_from_args

    ap = argparse.ArgumentParser()
    add_register_arguments(ap)
    s = register_settings_from_args(ap.parse_args(["--min-overlap", "0.12"]))
    assert s.min_overlap == s.min_overlap_posed == 0.12
    s = register_settings_from_args(ap.parse_args([]))
    assert s.min_overlap == 0.3 and s.min_overlap_posed == RegisterSettings().min_overlap_posed


def _register(c, **kw):
    clouds = [p.points for p in c.positions]
    priors = c.priors()
    return register_clouds(clouds, priors=priors, names=[p.name for p in c.positions], workers=2,
                           settings=RegisterSettings(**kw))


def _surface_distance(c, reg):
    """Median distance of the merged cloud (registered poses, the site's motion removed) to the
    surfaces each point was drawn from."""
    from lvlgpu.sim.building import surface_distance

    e = campaign_errors(c, reg.poses)
    ref = c.positions[0].world_from_scan @ np.linalg.inv(c.positions[0].matrix)  # reference -> building
    d = []
    for k, p in enumerate(c.positions):
        m = ref @ e["motion"] @ reg.poses[k]
        d.append(surface_distance(c.building, p.points @ m[:3, :3].T + m[:3, 3], p.surface))
    return float(np.nanmedian(np.concatenate(d)))


@pytest.fixture(scope="module")
def office16_registered(office16_full):
    return _register(office16_full)  # once for the module: the registration and its floor plan


@pytest.mark.slow
def test_sixteen_positions_at_the_test_scanners_geometry(office16_full, office16_registered):
    """The issue's 16 positions at the test scanner's full lines: one part, every position within
    0.25 deg and 3 cm after the site's motion, the merged cloud within 5 mm of the surfaces."""
    reg = office16_registered
    assert reg.failed == [] and len(reg.parts) == 1
    e = campaign_errors(office16_full, reg.poses, reg.sigma_m)
    assert np.nanmax(e["head_m"]) <= 0.03, e["head_m"]
    assert np.nanmax(e["rot_deg"]) <= 0.25, e["rot_deg"]
    assert _surface_distance(office16_full, reg) <= 0.005


@pytest.mark.slow
def test_thirty_positions_at_the_test_scanners_geometry():
    """The issue's 30 stations (5 in doorways, 16 in rooms, 9 in the corridor) at the test
    scanner's full lines, heights taped: one part, every pose within 0.2 deg and 2 cm of the truth
    after the site's motion, at least 90 % of the positions within 2 sigma (measured: 0.117 deg,
    5.4 mm, 100 %; with the blended normals of before, 21 mm and 79 %)."""
    c = simulate_campaign(30, seed=0, scanner="test")
    reg = _register(c)
    assert reg.failed == [] and len(reg.parts) == 1
    e = campaign_errors(c, reg.poses, reg.sigma_m)
    assert np.nanmax(e["rot_deg"]) <= 0.2, e["rot_deg"]
    assert np.nanmax(e["head_m"]) <= 0.02, e["head_m"]
    assert e["within_2_sigma"] >= 0.9


@pytest.mark.slow
def test_floor_plan_of_the_registered_sixteen_positions(office16_full, office16_registered):
    """The plan of the 16 test-scanner positions merged at their registered poses (the site's one
    rigid motion removed, so the plan is in the building's frame), cut as ``lvlgpu run --floor-plan``
    cuts it: every wall within 2 cm and 0.5 deg, every room within 1.5 %, every door found, its
    width within 5 cm (measured from the reveal's points: the last face points fall up to a line
    spacing, 10 cm at 3 m, short of the jamb), and no wall where there is none (the short pieces an
    exterior wall leaves where seen edge-on from afar dropped): 8 walls for 8."""
    pytest.importorskip("shapely")
    from test_floorplan import (STRAY_M, WALL_ANGLE_DEG, WALL_OFFSET_M, _angle_deg, _line_distance, _seg_distance,
                                check_openings, check_rooms)

    from lvlgpu.planes import extract_planes
    from lvlgpu.planes.floorplan import floor_plan
    from lvlgpu.register.pipeline import merge_clouds

    c, reg = office16_full, office16_registered
    motion = campaign_errors(c, reg.poses)["motion"]
    ref = c.positions[0].world_from_scan @ np.linalg.inv(c.positions[0].matrix)  # reference -> building
    poses = [ref @ motion @ m for m in reg.poses]
    pts, cols, _ = merge_clouds([p.points for p in c.positions], poses, [p.colors for p in c.positions])
    heads = [(m @ np.r_[p.position_m, 1.0])[:3] for m, p in zip(poses, c.positions)]
    doc = floor_plan(pts, extract_planes(pts, cols), positions=heads).to_json()
    truth = c.building.to_json()
    walls = doc["walls"]
    for tw in truth["plan_walls"]:  # the leaning partition included
        match = [w for w in walls if w["faces"] == tw["faces"]
                 and _angle_deg(w["p0"], w["p1"], tw["p0"], tw["p1"]) <= WALL_ANGLE_DEG
                 and max(_line_distance(tw["p0"], w["p0"], w["p1"]),
                         _line_distance(tw["p1"], w["p0"], w["p1"])) <= WALL_OFFSET_M
                 and math.dist(w["p0"], w["p1"]) >= 0.9 * math.dist(tw["p0"], tw["p1"])]
        assert match, f"no wall found for {tw['name']}"
        if tw["faces"] == 2:
            assert all(abs(w["thickness_m"] - tw["thickness_m"]) <= WALL_OFFSET_M for w in match), tw["name"]
    check_rooms(doc, truth)
    check_openings(doc, truth)
    # no wall where there is none: as many walls as the truth's, every point of each (ends included)
    # within 5 cm of a true wall
    assert len(walls) == len(truth["plan_walls"]), [(w["p0"], w["p1"]) for w in walls]
    for w in walls:
        d = max(min(_seg_distance((1 - f) * np.asarray(w["p0"]) + f * np.asarray(w["p1"]), tw["p0"], tw["p1"])
                    for tw in truth["plan_walls"]) for f in np.linspace(0.0, 1.0, 41))
        assert d <= STRAY_M, (w, d)


@pytest.mark.slow
def test_small_campaign_through_frames_cloud_and_register(tmp_path, office16):
    """Three of the office's stations (two in R1 and the doorway D3 to R2) rendered as the test
    scanner's frames (40 steps of 120 x 90 px), each turned into a cloud by ``lvlgpu cloud``, then
    registered by ``lvlgpu register`` from the frames: one part, the clouds on the building's
    surfaces, and every pose closer to the truth than its scan.toml."""
    import json

    from lvlgpu.cli.main import main
    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.sim.building import Campaign, write_campaign

    keep = [0, 1, 15]
    small = Campaign(office16.building, tuple(office16.positions[k] for k in keep), office16.settings)
    site = tmp_path / "site"
    write_campaign(small, site, frames=(40, 120, 90), seed=0)
    for p in small.positions:
        (site / p.name / "cloud.ply").unlink()  # only the frames remain
        assert main(["-q", "cloud", str(site / p.name), "-o", str(tmp_path / f"{p.name}.ply")]) == 0
        pts = np.asarray(read_cloud(tmp_path / f"{p.name}.ply").points, np.float64)
        world = pts @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3]
        # the cloud's own surface: the nearest face of any wall, the floor or the ceiling
        from lvlgpu.sim.building import surface_distance

        d = np.min([surface_distance(office16.building, world, np.full(len(world), sid))
                    for sid in [w.id for w in office16.building.walls] + [-1, -2]], axis=0)
        assert len(world) > 1000 and np.median(d) < 0.02
    # at 120 px a pixel of stripe is 0.3 m of depth at 3 m: the clouds are noisy and the shares low;
    # --min-overlap (now also for scan sets) lets the pair in R1 join as a weak link
    out = tmp_path / "reg"
    rc = main(["-q", "register", *[str(site / p.name) for p in small.positions], "-o", str(out),
               "--min-overlap", "0.05"])
    doc = json.loads((out / "registration.json").read_text())
    assert rc in (0, 1)
    ref = small.positions[0].matrix
    errors = []
    for k, p in enumerate(small.positions):
        m = doc["inputs"][k]["matrix"]
        truth = np.linalg.inv(ref) @ p.matrix
        head = np.r_[p.position_m, 1.0]
        prior = np.linalg.norm((head - truth @ head)[:3])
        errors.append((None if m is None else np.linalg.norm((np.asarray(m) @ head - truth @ head)[:3]), prior))
    err, prior = errors[1]  # the second R1 station: joined, and closer to the truth than scan.toml
    assert err is not None and err <= min(0.03, 0.5 * prior), errors
    text = " ".join(doc.get("warnings", []))
    err, prior = errors[2]  # the doorway: joined within 3 cm, or the warnings say why not, in words
    linked = any(2 in part and len(part) > 1 for part in doc["parts"]) and err is not None and err <= 0.03
    assert linked or ("pos-15" in text and "share almost nothing" in text), (errors, text)


def test_gtsam_indeterminate_system_falls_back_to_our_solver():
    """Nodes with no prior joined by edges that say nothing about their tilt: GTSAM finds the
    system indeterminate (it raised); the graph is solved by ours instead."""
    pytest.importorskip("gtsam")
    from lvlgpu.register.gtsam_graph import solve_graph_gtsam

    h = np.diag([0.0, 0.0, 1e4, 1e4, 1e4, 1e4])  # tilts free
    step = exp6(np.r_[0, 0, 0.01, 0.1, 0.0, 0.0])
    edges = [Edge(0, 1, step, h, 0.5, 0.01, ("rx", "ry")), Edge(1, 2, step, h, 0.5, 0.01, ("rx", "ry"))]
    sol = solve_graph_gtsam({k: np.eye(4) for k in range(3)}, edges, {}, fixed=0)
    assert np.allclose(sol.poses[1], step, atol=1e-6)
    assert np.allclose(sol.poses[2], step @ step, atol=1e-6)


def test_simulate_building_cli_line_scanner(tmp_path):
    import json

    from lvlgpu.cli.main import main
    from lvlgpu.config import load_scanset_config

    out = tmp_path / "office"
    assert main(["-q", "simulate", "--building", str(out), "--positions", "16", "--scanner", "paper",
                 "--row-step", "64"]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["scanner"] == "paper" and truth["layout"] == "surveyor" and truth["n_positions"] == 16
    cfg = load_scanset_config(out / "pos-03" / "scan.toml")
    assert (cfg.camera.width_px, cfg.camera.height_px, cfg.scan.steps) == (2590, 1942, 336)
    assert sum(p["room"].startswith("D") for p in truth["positions"]) == 5
    assert main(["-q", "simulate", "--building", str(tmp_path / "x"), "--scanner", "test", "--row-step", "0"]) == 2
    assert not (tmp_path / "x").exists()


def test_range_weights_follow_the_triangulation_noise():
    """A scan set's points weigh (D_median / D)^4 (depth noise grows as D^2), clipped; which
    directions are held is judged on the unweighted matrix, so a far wall still holds its axis."""
    from lvlgpu.register.icp import Target, evaluate

    rng = np.random.default_rng(0)
    near = np.c_[np.full(2000, 1.0), rng.uniform(-1, 1, 2000), rng.uniform(-0.5, 0.5, 2000)]  # x = 1 wall
    far = np.c_[rng.uniform(-1, 1, 2000), np.full(2000, 8.0), rng.uniform(-0.5, 0.5, 2000)]   # y = 8 wall
    pts = np.vstack([near, far])
    t = Target.build(pts, normal_voxel_m=0.2, viewpoint=(0.0, 0.0, 0.0), range_weight=True)
    d = np.linalg.norm(t.points, axis=1)
    assert t.weights.max() <= 4.0 and t.weights.min() >= 0.01
    med = np.median(d)
    assert np.allclose(t.weights[d > 7.5], np.clip((med / d[d > 7.5]) ** 4, 0.01, 4.0))
    assert np.all(t.weights[d < 1.5] == 4.0)
    res = evaluate(pts[::7], t, np.eye(4), 0.1, 0.05)
    assert res.plain is not None
    # the far wall holds y in the plain matrix as much as the near wall holds x; weighted, far less
    assert res.plain[4, 4] == pytest.approx(res.plain[3, 3], rel=0.2)
    assert res.information[4, 4] < 0.05 * res.information[3, 3]
    assert Target.build(pts, normal_voxel_m=0.2, viewpoint=(0.0, 0.0, 0.0)).weights is None


def test_edge_on_strays_dropped_a_pilaster_and_a_cavity_wall_kept():
    """The rule that drops the office's stray pieces (issue 29): a short piece slanted 15 deg beside
    a long exterior face, or one crossing its line, goes; a short stub standing on one side across
    the face (a pilaster's side), and a piece farther off than 2.5 wall thicknesses, stay."""
    from lvlgpu.planes.floorplan import FloorPlanSettings, Wall, _without_edge_on_strays

    def wall(p0, p1, faces=1):
        return Wall(p0=np.array(p0, float), p1=np.array(p1, float), thickness_m=0.0 if faces == 1 else 0.12,
                    faces=faces, outward=np.array([1.0, 0.0]) if faces == 1 else None)

    face = wall((12.0, 0.0), (12.0, 9.6))
    slanted = wall((11.74, 5.65), (12.12, 4.22))       # 15 deg to the face, 21 cm off at most
    across = wall((11.83, 0.975), (12.16, 0.951))      # 33 cm across the face's line
    stub = wall((11.75, 3.0), (12.0, 3.0))             # 25 cm on the inner side only
    apart = wall((11.5, 6.0), (11.5, 8.0))              # 50 cm off, parallel: a wall of its own
    kept = _without_edge_on_strays([face, slanted, across, stub, apart], FloorPlanSettings().resolved())
    assert [id(w) for w in kept] == [id(face), id(stub), id(apart)]


def _room_walls(noise, seed=0):
    """A 12 x 8 m room of walls seen from (2, 3, 0): each point off along its ray by noise(D)."""
    rng = np.random.default_rng(seed)
    walls = [np.c_[np.full(6000, -2.0), rng.uniform(-3, 5, 6000), rng.uniform(-1, 1, 6000)],
             np.c_[np.full(6000, 10.0), rng.uniform(-3, 5, 6000), rng.uniform(-1, 1, 6000)],
             np.c_[rng.uniform(-2, 10, 8000), np.full(8000, -3.0), rng.uniform(-1, 1, 8000)],
             np.c_[rng.uniform(-2, 10, 8000), np.full(8000, 5.0), rng.uniform(-1, 1, 8000)]]
    pts = np.vstack(walls)
    ray = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    d = np.linalg.norm(pts, axis=1)
    return pts + ray * (noise(d) * rng.standard_normal(len(d)))[:, None] + np.array([2.0, 3.0, 0.0])


def test_noise_exponent_is_measured_on_the_scan_itself():
    """A triangulating head's noise grows as D^2, a time-of-flight scanner's is flat: "auto" range
    weights tell them apart from the scan's own walls (the office's stations measure 1.6-2.7,
    the +-45 deg campaigns -1.8 .. 0.3)."""
    from lvlgpu.register.icp import NOISE_EXPONENT_MIN, Target

    view = (2.0, 3.0, 0.0)
    head = _room_walls(lambda d: 0.0008 * d ** 2)
    flat = _room_walls(lambda d: np.full_like(d, 0.004))
    t_head = Target.build(head, normal_voxel_m=0.2, viewpoint=view, range_weight="auto")
    t_flat = Target.build(flat, normal_voxel_m=0.2, viewpoint=view, range_weight="auto")
    assert t_head.noise_exponent == pytest.approx(2.0, abs=0.4)
    assert abs(t_flat.noise_exponent) < 0.5 < NOISE_EXPONENT_MIN
    assert t_flat.weights is None
    # weighed by its own exponent: (D_median / D)^(2 b), clipped
    d = np.linalg.norm(t_head.points - np.asarray(view), axis=1)
    b = min(t_head.noise_exponent, 3.0)
    assert np.allclose(t_head.weights, np.clip((np.median(d) / d) ** (2 * b), 0.01, 4.0))
    # no viewpoint, no ranges: nothing measured, nothing weighed
    bare = Target.build(head, normal_voxel_m=0.2, range_weight="auto")
    assert bare.weights is None and bare.noise_exponent is None


def test_range_weight_setting_is_checked():
    from lvlgpu.errors import InputError
    from lvlgpu.register import RegisterSettings

    assert RegisterSettings().range_weight == "auto"
    with pytest.raises(InputError, match="range_weight"):
        RegisterSettings(range_weight="sometimes")
    assert RegisterSettings().min_planarity == 0.9
    with pytest.raises(InputError, match="min_planarity"):
        RegisterSettings(min_planarity=1.5)


def test_target_normals_are_never_a_corners_blend():
    """At a corner or a jamb a coarse cell straddles two faces; its PCA normal is a blend of
    theirs (up to 45 deg off both at a right angle). The cells that bend most are left out of the
    ICP target (their residuals pulled a corridor pair 27 mm along the corridor): the normals kept
    are the faces' but for a few within 15 deg."""
    from lvlgpu.register.geometry import estimate_normals, voxel_downsample
    from lvlgpu.register.icp import Target
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    east = np.c_[np.full(20000, 3.0), rng.uniform(-2, 2, 20000), rng.uniform(-1, 1, 20000)]   # x = 3
    north = np.c_[rng.uniform(-2, 3, 20000), np.full(20000, 2.0), rng.uniform(-1, 1, 20000)]  # y = 2
    pts = np.vstack([east, north]) + rng.normal(0, 0.002, (40000, 3))

    def off_deg(normals):
        return np.degrees(np.arccos(np.clip(np.max(np.abs(normals[:, :2]), axis=1), -1, 1)))

    t = Target.build(pts, normal_voxel_m=0.2, viewpoint=(0.0, 0.0, 0.0))
    kept = off_deg(t.normals)
    assert kept.max() < 15.0
    assert len(t.points) > 0.85 * len(pts)           # only the corner's strip is left out
    # every cell with a normal (the old 0.3): the corner's blends reach 30 deg and beyond
    coarse = voxel_downsample(pts, 0.2)
    normals, planarity = estimate_normals(coarse, cKDTree(coarse))
    every = off_deg(normals[planarity > 0.3])
    assert every.max() > 30.0
    assert np.mean(kept > 5.0) < 0.5 * np.mean(every > 5.0)
