"""Registration of several scan positions: simulated campaigns with known truth, the PCL pair.

Truth of a simulated position: the frames are rendered from the true head pose (P_true, theta_true)
and scan.toml says (P_nom, theta_nom). A head-frame point x is at P + R_z(theta) x, so the cloud as
scan.toml places it goes into the world (= the reference's frame: its scan.toml is exact) by
``T(P_true, theta_true) T(P_nom, theta_nom)^-1``: the matrix registration.json must hold.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lvlgpu.cli.main import main
from lvlgpu.register import RegisterSettings, invert_pose, make_pose, pose_error, register_clouds
from lvlgpu.register.coarse import PlaneSet, direction_clusters, rotation_hypotheses, translation_candidates
from lvlgpu.register.geometry import apply_pose, rotation_from_vector, vector_from_rotation
from lvlgpu.register.posegraph import Edge, optimise_poses, spanning_tree_poses

# (nominal position, nominal start angle, true position, true start angle); 1: 15 cm and 7.5 deg off;
# 3: the same and 5 cm too low (issue 24: neither position sees floor or ceiling, so nothing the two
# scans share fixes the height)
POSITIONS = [((2.5, 1.8, 1.2), 0.0, (2.5, 1.8, 1.2), 0.0),
             ((3.2, 2.4, 1.3), 0.0, (3.3, 2.512, 1.3), 7.5),
             ((1.8, 2.6, 1.1), 20.0, (1.7, 2.7, 1.12), 14.0),
             ((3.2, 2.4, 1.3), 0.0, (3.3, 2.512, 1.35), 7.5)]
SIZE = ["--steps", "120", "--width", "480", "--height", "360"]


def _rz(deg):
    t = math.radians(deg)
    return np.array([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])


def true_matrix(k: int) -> np.ndarray:
    nom_p, nom_a, true_p, true_a = POSITIONS[k]
    return make_pose(_rz(true_a), true_p) @ invert_pose(make_pose(_rz(nom_a), nom_p))


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """Four scan sets of the simulated room made by `lvlgpu simulate` with true and nominal poses."""
    root = tmp_path_factory.mktemp("campaign")
    paths = []
    for k, (nom_p, nom_a, true_p, true_a) in enumerate(POSITIONS):
        out = root / f"pos{k}"
        rc = main(["-q", "simulate", str(out), *SIZE, "--seed", str(k),
                   "--position", ",".join(map(str, nom_p)), "--start-angle", str(nom_a),
                   "--true-position", ",".join(map(str, true_p)), "--true-start-angle", str(true_a)])
        assert rc == 0
        paths.append(out)
    return paths


def test_simulate_records_true_and_nominal_pose(campaign):
    from lvlgpu.config import load_scanset_config
    from lvlgpu.sim import load_truth

    cfg = load_scanset_config(campaign[1] / "scan.toml")
    truth = load_truth(campaign[1])
    assert cfg.scan.position_m == POSITIONS[1][0] and cfg.scan.start_angle_deg == POSITIONS[1][1]
    np.testing.assert_allclose(truth["position_m"], POSITIONS[1][2])
    assert float(truth["start_angle_deg"]) == POSITIONS[1][3]
    np.testing.assert_allclose(truth["nominal_position_m"], POSITIONS[1][0])
    # the true points lie where the true pose puts the head: the first frame's rays start there
    d = np.linalg.norm(truth["points"][0] - np.array(POSITIONS[1][2]), axis=-1)
    assert np.nanmin(d) > 0.3


@pytest.mark.parametrize("flag,value", [("--true-position", "1,2"), ("--true-position", "9,9,9"),
                                        ("--position", "a,b,c")])
def test_simulate_bad_pose_flags(tmp_path, capsys, flag, value):
    assert main(["simulate", str(tmp_path / "s"), "--steps", "4", flag, value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0]
    assert not (tmp_path / "s").exists()


def _room_distance(points):
    from lvlgpu.sim import default_room

    d = np.full(len(points), np.inf)
    for s in default_room().surfaces:
        p = s.plane_truth()
        d = np.minimum(d, np.abs(points @ np.asarray(p["normal"]) - p["offset_m"]))
    return d


@pytest.mark.slow
def test_two_positions_register_to_truth(campaign, tmp_path):
    from lvlgpu.io.clouds import read_cloud

    out = tmp_path / "reg"
    assert main(["-q", "register", str(campaign[0]), str(campaign[1]), "-o", str(out)]) == 0
    doc = json.loads((out / "registration.json").read_text())
    assert doc["reference"] == 0
    np.testing.assert_allclose(doc["inputs"][0]["matrix"], np.eye(4))
    m = np.array(doc["inputs"][1]["matrix"])
    rot, shift = pose_error(m, true_matrix(1))
    assert rot <= 0.1 and shift <= 0.01, (rot, shift)
    assert doc["inputs"][1]["overlap"] > 0.3 and doc["inputs"][1]["rmse_m"] < 0.02
    assert doc["pairs"][0]["inputs"] == [0, 1]
    merged = read_cloud(out / "merged.ply")
    counts = np.bincount(merged.extra["source"].astype(int))
    assert list(counts) == [doc["inputs"][0]["points"], doc["inputs"][1]["points"]]  # every point once
    second = merged.points[merged.extra["source"] == 1].astype(np.float64)
    assert np.median(_room_distance(second)) <= 0.005
    assert np.median(_room_distance(merged.points.astype(np.float64))) <= 0.005


def _match(planes, truth_planes, *, deg=3.0, dist=0.05):
    """For each found plane, the index of the true plane it lies on (or -1)."""
    out = []
    for p in planes:
        n, d = np.asarray(p["normal"]), p["offset_m"]
        hit = -1
        for k, t in enumerate(truth_planes):
            c = float(n @ np.asarray(t["normal"]))
            if abs(c) >= math.cos(math.radians(deg)) and abs(d - math.copysign(1, c) * t["offset_m"]) <= dist:
                hit = k
        out.append(hit)
    return out


def _assert_merged_e57(out) -> None:
    """merged.e57 (with pye57): one scan per merged position, its pose that position's matrix."""
    pye57 = pytest.importorskip("pye57")
    doc = json.loads((out / "registration.json").read_text())
    merged = [i for i in doc["inputs"] if i["matrix"] is not None]
    e57 = pye57.E57(str(out / "merged.e57"))
    assert e57.scan_count == len(merged)
    for k, inp in enumerate(merged):
        header = e57.get_header(k)
        m = np.asarray(inp["matrix"])
        np.testing.assert_allclose(header.rotation_matrix, m[:3, :3], atol=1e-9)
        np.testing.assert_allclose(header.translation, m[:3, 3], atol=1e-9)
        assert header.point_count == inp["points"]


@pytest.mark.slow
def test_run_pair_gives_each_true_plane_once(campaign, tmp_path):
    from lvlgpu.sim import default_room

    truth = [s.plane_truth() for s in default_room().surfaces]
    out, single = tmp_path / "run", tmp_path / "single"
    assert main(["-q", "run", str(campaign[0]), str(campaign[1]), "-o", str(out), "--floor-plan"]) == 0
    assert main(["-q", "run", str(campaign[0]), "-o", str(single)]) == 0
    # the merged cloud's floor plan (issue 24): the room's 5 x 4 m, the registered heads on it
    plan = json.loads((out / "floor-plan.json").read_text())
    assert [round(r["area_m2"], 1) for r in plan["rooms"]] == [20.0]
    for k in (0, 1):
        assert np.hypot(*np.subtract(plan["positions"][k]["xy"], POSITIONS[k][2][:2])) <= 0.01
    assert (out / "floor-plan.svg").is_file() and (out / "floor-plan.dxf").is_file()
    assert json.loads((out / "summary.json").read_text())["floor_plan"]["rooms"] == 1
    for name in ("registration.json", "merged.ply", "cloud.ply", "planes.json", "summary.json",
                 "preview.png", "report.html"):
        assert (out / name).is_file()
    _assert_merged_e57(out)
    planes = json.loads((out / "planes.json").read_text())["planes"]
    page = (out / "report.html").read_text("utf-8")
    assert "2 positions: pos0, pos1" in page and page.count('class="plane-row"') == len(planes)
    hits = _match(planes, truth)
    assert -1 not in hits
    assert len(hits) == len(set(hits)), "a true plane was reported twice"
    names = {truth[k]["name"] if "name" in truth[k] else k for k in hits}
    walls = {k for k, s in enumerate(default_room().surfaces) if s.kind == "wall" and s.in_room}
    assert walls <= set(hits)
    # a wall seen from both positions: its area is what both saw, at least what one saw (less a
    # half-cell band: the merged cloud's grids start elsewhere, and on the gap-closed images of a
    # sparse rotary scan that moves an outline by up to half a cell)
    one = json.loads((single / "planes.json").read_text())["planes"]
    area_one = dict(zip(_match(one, truth), (p["area_m2"] for p in one)))
    area_two = dict(zip(hits, (p["area_m2"] for p in planes)))
    perimeter = dict(zip(_match(one, truth), (p["perimeter_m"] for p in one)))
    assert all(area_two[k] >= area_one[k] - 0.5 * 0.05 * perimeter[k] for k in walls if k in area_one)
    assert sum(area_two[k] for k in walls) > sum(area_one.get(k, 0.0) for k in walls) + 1.0
    assert names


@pytest.mark.slow
def test_walls_only_pair_keeps_the_height_from_scan_toml(campaign, tmp_path, capsys):
    """Issue 24: the overlap fixes rotation and horizontal position, not the height; ICP must not
    slide along it, the height stays scan.toml's (5 cm off), and registration says so."""
    out = tmp_path / "walls"
    assert main(["register", str(campaign[0]), str(campaign[3]), "-o", str(out)]) == 0
    doc = json.loads((out / "registration.json").read_text())
    m = np.array(doc["inputs"][1]["matrix"])
    rot, _ = pose_error(m, true_matrix(3))
    head = np.r_[POSITIONS[3][0], 1.0]
    err = m @ head - true_matrix(3) @ head
    assert rot <= 0.1, rot
    assert np.hypot(err[0], err[1]) <= 0.01, err
    assert abs(err[2]) <= 0.05 + 0.01, err  # the prior's own error plus 1 cm (it was 54 cm)
    one = doc["inputs"][1]
    assert one["unconstrained"] == ["z"] and doc["inputs"][0]["unconstrained"] == []
    # the 1-sigma: scan.toml's 10 cm in z, millimetres across; the truth within 2 sigma
    assert one["sigma_m"][2] == pytest.approx(0.10, rel=0.05)
    assert max(one["sigma_m"][:2]) < 0.01 and max(one["sigma_deg"]) < 0.5
    assert np.all(np.abs(err[:3]) <= 2 * np.maximum(one["sigma_m"], 1e-3) + 1e-3)
    link = doc["links"][0]
    assert link["kept"] and link["free"] == ["z"] and link["strength"] > 0.002
    warning = f"{campaign[3]}: height not constrained by the overlap: kept from scan.toml"
    assert doc["warnings"] == [warning]
    assert capsys.readouterr().err.count("not constrained") == 1  # named once
    assert (out / "clouds" / "00-pos0.ply").is_file() and (out / "clouds" / "01-pos3.ply").is_file()
    page = (out / "report.html").read_text("utf-8")  # the top view and the link table
    assert page.count('class="link-row"') == 1 and '<svg class="top-view"' in page and "pos3" in page


@pytest.mark.slow
def test_three_positions_pose_graph(campaign):
    from lvlgpu.engine.place import load_inputs

    inputs = load_inputs([str(p) for p in campaign[:3]])
    reg = register_clouds([i.points for i in inputs], priors=[i.prior for i in inputs])
    assert reg.failed == [] and reg.reference == 0
    assert len(reg.edges) == 3  # every pair overlaps: a loop, solved as one pose graph
    for k in range(3):
        rot, shift = pose_error(reg.poses[k], true_matrix(k))
        assert rot <= 0.2 and shift <= 0.02, (k, rot, shift)


# Reference for room_scan2 -> room_scan1, computed once offline by a method independent of ours:
# Open3D 0.20 FPFH features + RANSAC (voxel 0.2 m, 5 seeds, all in one basin: yaw 40.78 deg),
# point-to-plane ICP at 0.2 m, then point-to-plane ICP at 5 cm voxels with distances 0.3, 0.15,
# 0.1 m (fitness 0.695, inlier RMSE 4.8 cm at 0.1 m). Checked by hand: a turn of 40.8 deg about
# z and 1.97 m along x, near PCL's tutorial guess (39.7 deg, (1.79, 0.72, 0)) but not the minimum
# an ICP from that guess falls into (22 deg away).
PCL_REFERENCE = np.array([[0.756019, -0.654235, 0.020298, 1.973857],
                          [0.654076, 0.756288, 0.014588, 0.057998],
                          [-0.024895, 0.002247, 0.999688, 0.026561],
                          [0.0, 0.0, 0.0, 1.0]])


@pytest.mark.slow
def test_pcl_room_scans_bare_clouds(real_data, tmp_path):
    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.register.icp import Target, evaluate
    from lvlgpu.register.geometry import voxel_downsample

    a, b = (real_data / "pcl" / f"room_scan{k}.pcd" for k in (1, 2))
    out = tmp_path / "pcl"
    assert main(["-q", "register", str(a), str(b), "-o", str(out)]) == 0
    doc = json.loads((out / "registration.json").read_text())
    m = np.array(doc["inputs"][1]["matrix"])
    rot, shift = pose_error(m, PCL_REFERENCE)
    assert rot <= 1.0 and shift <= 0.05, (rot, shift)
    # the ICP residual: ours no worse than the reference pose's on the same correspondences
    pa = voxel_downsample(read_cloud(a).points, 0.05)
    pb = voxel_downsample(read_cloud(b).points, 0.05)
    target = Target.build(pa, normal_voxel_m=0.3)
    ours, ref = (evaluate(pb, target, pose, 0.2, 0.1) for pose in (m, PCL_REFERENCE))
    assert ours.rmse_m <= 1.1 * ref.rmse_m and ours.overlap >= 0.95 * ref.overlap, (ours, ref)


def _box_planes(pose):
    """Planes of an axis-aligned box room moved by pose: x = 0, 5; y = 0, 4; z = 0, 2.6."""
    raw = [((1, 0, 0), 0.0, 10.0), ((1, 0, 0), 5.0, 10.0), ((0, 1, 0), 0.0, 13.0), ((0, 1, 0), 4.0, 13.0),
           ((0, 0, 1), 0.0, 20.0), ((0, 0, 1), 2.6, 20.0)]
    n = np.array([r[0] for r in raw], float) @ pose[:3, :3].T
    d = np.array([r[1] for r in raw]) + n @ pose[:3, 3]
    return PlaneSet(n, d, np.array([r[2] for r in raw]))


def test_closed_form_from_plane_pairs_recovers_the_pose():
    truth = make_pose(rotation_from_vector([0.02, -0.03, 0.6]), [0.4, -0.7, 0.05])
    src, tgt = _box_planes(np.eye(4)), _box_planes(truth)
    ds, dt = direction_clusters(src), direction_clusters(tgt)
    rotations = rotation_hypotheses(ds, dt)
    assert len(rotations) == 24  # a box: the 24 turns of a cube; overlap decides among them
    best = min(rotations, key=lambda r: pose_error(make_pose(r, [0, 0, 0]), truth)[0])
    assert pose_error(make_pose(best, [0, 0, 0]), truth)[0] < 1e-6
    ts, free = translation_candidates(src, tgt, ds, dt, best, merge_m=0.05)
    assert free is None
    assert min(np.linalg.norm(ts - truth[:3, 3], axis=1)) < 1e-9


def test_pose_graph_makes_a_loop_consistent():
    rng = np.random.default_rng(3)
    truth = {0: np.eye(4)}
    for k in (1, 2, 3):
        truth[k] = make_pose(rotation_from_vector(rng.normal(0, 0.3, 3)), rng.normal(0, 1.0, 3))
    edges = []
    for i, j in [(0, 1), (1, 2), (2, 3), (0, 3), (0, 2)]:
        rel = invert_pose(truth[i]) @ truth[j]
        noise = make_pose(rotation_from_vector(rng.normal(0, 0.002, 3)), rng.normal(0, 0.003, 3))
        edges.append(Edge(i, j, noise @ rel, np.eye(6), 0.8, 0.01))
    init = spanning_tree_poses(4, edges, 0)
    opt = optimise_poses(init, edges, 0)
    err_init = max(pose_error(init[k], truth[k])[1] for k in truth)
    err_opt = max(pose_error(opt[k], truth[k])[1] for k in truth)
    assert err_opt < 0.01 and err_opt <= err_init + 1e-9
    # the solution makes the edge errors no larger than the chained start's
    def cost(p):
        return sum(np.sum(np.concatenate([vector_from_rotation(m[:3, :3]), m[:3, 3]]) ** 2)
                   for m in (invert_pose(p[e.i]) @ p[e.j] @ invert_pose(e.pose) for e in edges))
    assert cost(opt) <= cost(init)


def _corridor(seed, n=40000):
    """Two long side walls and a floor: every normal is across x, so x is not constrained."""
    rng = np.random.default_rng(seed)
    k = n // 3
    x = rng.uniform(0, 20, n)
    y = np.concatenate([np.zeros(k), np.full(k, 2.0), rng.uniform(0, 2, n - 2 * k)])
    z = np.concatenate([rng.uniform(0, 2.5, 2 * k), np.zeros(n - 2 * k)])
    return np.stack([x, y, z], 1) + rng.normal(0, 0.002, (n, 3))


def test_degenerate_corridor_warns_and_keeps_the_free_direction(caplog):
    a = _corridor(0)
    shift = make_pose(rotation_from_vector([0, 0, math.radians(1.0)]), [0.0, 0.05, 0.03])
    b = apply_pose(invert_pose(shift), _corridor(1))  # b's own frame; truth: shift takes it to a
    with caplog.at_level("WARNING", logger="lvlgpu"):
        reg = register_clouds([a, b], has_pose=[True, True], names=["a", "b"])
    assert reg.warnings == ["b: position along x not constrained by the overlap: kept from scan.toml"], reg.warnings
    assert any("position along x not constrained" in r.message for r in caplog.records)
    assert reg.unconstrained == [[], ["x"]]
    assert reg.links[0]["edge"].free == ("x",)
    pose = reg.poses[1]
    rot, _ = pose_error(pose, shift)
    assert rot < 0.1
    # across the corridor and vertically it is registered; along it, the initial pose is kept
    moved = apply_pose(pose, np.array([[10.0, 1.0, 1.0]]))[0]
    want = apply_pose(shift, np.array([[10.0, 1.0, 1.0]]))[0]
    assert abs(moved[1] - want[1]) < 0.01 and abs(moved[2] - want[2]) < 0.01
    assert abs(moved[0] - 10.0 - (want[0] - 10.0)) < 0.25


def test_input_overlapping_no_other_exits_1_and_others_merge(tmp_path, capsys):
    from lvlgpu.io.clouds import read_cloud, write_cloud
    from lvlgpu.sim import sample_room_cloud

    a, _, _ = sample_room_cloud(20000, noise_m=0.002, seed=1)
    b, _, _ = sample_room_cloud(20000, noise_m=0.002, seed=2)
    pose = make_pose(rotation_from_vector([0, 0, 0.4]), [0.3, -0.2, 0.0])
    rng = np.random.default_rng(0)
    blob = rng.normal(0, 1, (5000, 3))
    blob = 30.0 + 0.5 * blob / np.linalg.norm(blob, axis=1, keepdims=True)  # a ball far away
    paths = []
    for name, pts in (("a.ply", a), ("b.ply", apply_pose(pose, b)), ("ball.ply", blob)):
        write_cloud(tmp_path / name, pts.astype(np.float32))
        paths.append(str(tmp_path / name))
    out = tmp_path / "out"
    rc = main(["register", *paths, "-o", str(out)])
    assert rc == 1
    err = capsys.readouterr().err
    assert any("ball.ply" in line and "overlaps no other" in line for line in err.splitlines()), err
    doc = json.loads((out / "registration.json").read_text())
    assert doc["inputs"][2]["matrix"] is None and not doc["inputs"][2]["merged"]
    rot, shift = pose_error(np.array(doc["inputs"][1]["matrix"]), invert_pose(pose))
    assert rot < 0.1 and shift < 0.01
    merged = read_cloud(out / "merged.ply")
    assert len(merged) == 40000 and set(np.unique(merged.extra["source"])) == {0, 1}


def test_register_bad_input(tmp_path, capsys):
    assert main(["register", str(tmp_path / "missing.ply"), str(tmp_path / "x.ply"), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.ply" in err[0]
    assert not (tmp_path / "o").exists()
    assert main(["register", str(tmp_path / "x.ply"), "-o", str(tmp_path / "o")]) == 2
    assert main(["register", "a.ply", "b.ply", "-o", str(tmp_path / "o"), "--voxel", "-1"]) == 2


def test_settings_validation():
    with pytest.raises(ValueError, match="min_overlap"):
        RegisterSettings(min_overlap=2.0)
    with pytest.raises(ValueError, match="voxel_m"):
        RegisterSettings(voxel_m=0.0)


@pytest.mark.slow
def test_batch_groups_register_each_place(campaign, tmp_path):
    place = tmp_path / "places" / "room"
    place.mkdir(parents=True)
    for k in (0, 1):
        (place / f"pos{k}").symlink_to(campaign[k], target_is_directory=True)
    (tmp_path / "places" / "lonely").mkdir()
    (tmp_path / "places" / "lonely" / "pos0").symlink_to(campaign[0], target_is_directory=True)
    out = tmp_path / "out"
    # a folder with one scan set is not a place: bad input, nothing run
    assert main(["-q", "batch", "--groups", str(tmp_path / "places" / "lonely"), "-o", str(out)]) == 2
    assert main(["-q", "batch", "--groups", str(place), "-o", str(out)]) == 0
    batch = json.loads((out / "batch.json").read_text())
    assert [r["status"] for r in batch["scansets"]] == ["ok"]
    doc = json.loads((out / "room" / "registration.json").read_text())
    rot, shift = pose_error(np.array(doc["inputs"][1]["matrix"]), true_matrix(1))
    assert rot <= 0.1 and shift <= 0.01
    assert (out / "room" / "planes.json").is_file()
    # unchanged inputs and settings: skipped on a rerun
    assert main(["-q", "batch", "--groups", str(place), "-o", str(out)]) == 0
    assert json.loads((out / "batch.json").read_text())["scansets"][0]["status"] == "skipped"


@pytest.mark.parametrize("method", ["numpy", "small_gicp"])
def test_icp_methods_recover_a_small_offset(method):
    from lvlgpu.register.geometry import voxel_downsample
    from lvlgpu.register.icp import Target, point_to_plane_icp
    from lvlgpu.sim import sample_room_cloud

    if method == "small_gicp":
        pytest.importorskip("small_gicp")
    a, _, _ = sample_room_cloud(60000, noise_m=0.002, seed=4)
    b, _, _ = sample_room_cloud(60000, noise_m=0.002, seed=5)
    truth = make_pose(rotation_from_vector([0.004, -0.006, 0.02]), [0.04, -0.03, 0.02])
    src = voxel_downsample(apply_pose(invert_pose(truth), b), 0.02)
    target = Target.build(voxel_downsample(a, 0.02), normal_voxel_m=0.1)
    res = point_to_plane_icp(src, target, np.eye(4), max_dist_m=[0.2, 0.1, 0.05], inlier_m=0.04, method=method)
    rot, shift = pose_error(res.pose, truth)
    assert rot < 0.05 and shift < 0.003, (rot, shift)
    assert res.overlap > 0.9 and res.rmse_m < 0.005
