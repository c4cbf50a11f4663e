"""Planes in any frame and at any angle (issue 14): the frame found in 3-D, every family and slanted
plane levelled in its own frame, equivariance under rigid moves, on the simulator's non-orthogonal
room and on the real clouds (../shared/data/real/pcl, PCL's test and tutorial data, BSD licences:
see that folder's README.md)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

from lvlgpu.config import LevelSettings
from lvlgpu.levels.rotation import rotation_matrix
from lvlgpu.planes.extract import extract_planes
from lvlgpu.sim import sample_room_cloud
from lvlgpu.sim.atlanta import rigid_move

QD = 0.05
SETTINGS = LevelSettings(qd_m=QD, min_area_m2=1.0)
# a generic rigid move: 37 degrees about a skew axis, 12 m away (offsets far from the origin)
MOVE = rigid_move((0.3, -0.5, 0.8), 37.0, (12.0, -3.0, 1.5))
# three fixed moves for the real clouds: y down to z up (a Kinect's frame), a generic turn, a site frame
REAL_MOVES = [rigid_move((1.0, 0.0, 0.0), 90.0, (0.0, 0.0, 0.0)),
              rigid_move((0.2, 0.9, -0.4), 37.0, (3.0, -2.0, 0.5)),
              rigid_move((-0.6, 0.1, 0.8), 151.0, (250.0, 40.0, -12.0))]


def _angle_deg(a, b) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(np.dot(a, b))))))


def _match(records, normal, offset, *, max_deg=1.0, max_m=0.02):
    """The record on the plane (normal, offset) within max_deg, its outline's centroid within max_m
    of that plane, or None. (At the outline, not at the origin: a cloud 30 m away turns 0.05
    degrees of normal into 2.6 cm of offset.)"""
    normal = np.asarray(normal, np.float64)
    for p in records:
        n = np.asarray(p["normal"])
        centre = np.asarray(p["boundary_m"][0]).mean(axis=0) if "boundary_m" in p else n * p["offset_m"]
        if _angle_deg(n, normal) <= max_deg and abs(float(normal @ centre) - offset) <= max_m:
            return p
    return None


def _ring_area_3d(ring) -> float:
    r = np.asarray(ring)
    return 0.5 * float(np.linalg.norm(np.cross(r, np.roll(r, -1, axis=0)).sum(axis=0)))


@pytest.fixture(scope="module", params=["z-up", "moved"])
def atlanta(request):
    """The non-orthogonal room, 1 M points, 3 mm noise (the issue's case), z up and moved."""
    move = MOVE if request.param == "moved" else None
    points, colors, truth = sample_room_cloud(1_000_000, room="atlanta", noise_m=0.003, seed=3, move=move)
    return request.param, extract_planes(points, colors, settings=SETTINGS), truth


def test_atlanta_every_true_plane_found_and_nothing_else(atlanta):
    _, result, truth = atlanta
    big = [t for t in truth["planes"] if t["area_m2"] > 1.0]
    assert len(big) == 11
    from test_planes import assert_true_planes_found

    assert_true_planes_found(result.records, big,
                             lambda t: _match(result.records, np.asarray(t["normal"]), t["offset_m"]))


def test_atlanta_rings_on_their_planes(atlanta):
    _, result, _ = atlanta
    for p in result.records:
        n, d = np.asarray(p["normal"]), p["offset_m"]
        rings = p["boundary_m"]
        assert len(rings) == 1 + p["holes"]
        for ring in rings:
            assert np.abs(np.asarray(ring) @ n - d).max() < 1e-6
        area = _ring_area_3d(rings[0]) - sum(_ring_area_3d(r) for r in rings[1:])
        assert area == pytest.approx(p["area_m2"], rel=0.02)


def test_atlanta_frame_found_in_3d(atlanta):
    case, result, truth = atlanta
    rot = np.asarray(truth["move_matrix"])[:3, :3] if case == "moved" else np.eye(3)
    up = rot @ [0.0, 0.0, 1.0]
    frame = result.frame
    assert _angle_deg(frame.up, up) < 0.1
    walls = [f for f in frame.families if f.kind == "wall"]
    # the wall directions of the plan, not snapped to each other: 90, 0, 45, 30, 120 and 11.5 degrees
    for deg in (90.0, 0.0, 45.0, 30.0, 120.0, 11.5):
        n = rot @ [math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.0]
        assert min(_angle_deg(f.normal, n) for f in walls) < 0.2, deg
    assert len(walls) == 6
    slanted = [f for f in frame.families if f.kind == "slanted"]
    assert len(slanted) == 1 and _angle_deg(slanted[0].normal, rot @ [0.0, -0.866025, 0.5]) < 0.2
    doc = json.loads(json.dumps(result.to_json()))
    assert doc["frame"]["up"] == pytest.approx(list(frame.up))
    ids = {f["id"] for f in doc["frame"]["families"]}
    assert all(p["family"] in ids for p in doc["planes"])
    for p in doc["planes"]:  # each plane lies in its family's direction
        fam = doc["frame"]["families"][p["family"]]
        assert _angle_deg(p["normal"], fam["normal"]) < 1.0


def test_atlanta_rotation_kept_as_hv_when_z_is_up(atlanta):
    case, result, _ = atlanta
    dominant = result.frame.frames[0]
    if case == "z-up":
        # the paper's R(h, v) for every wall frame; only the slanted panel needs a 3x3 rotation
        assert dominant.rotation_deg is not None
        assert not any("rotation" in p for p in result.records if p["family"] != 7)
        for p in result.records:  # the frame in force (a 3x3 where needed) levels each plane
            r = np.asarray(p["rotation"]) if "rotation" in p else rotation_matrix(*p["rotation_deg"])
            along = abs(float((r @ np.asarray(p["normal"]))["xyz".index(p["axis"])]))
            assert along >= math.cos(math.radians(1.0)), p["id"]
        assert abs(result.rotation_deg[1]) < 0.05
    else:
        assert dominant.rotation_deg is None and all("rotation" in p for p in result.records)
        for p in result.planes:  # the 3x3 rotation is what levels the plane: its normal is the axis
            axis = "xyz".index(p.record["axis"])
            assert _angle_deg(np.asarray(p.record["rotation"])[axis], p.record["normal"]) < 1.0


def _moved(records, matrix):
    """(normal, offset) of records moved by a 4x4 rigid transform."""
    r, t = matrix[:3, :3], matrix[:3, 3]
    out = []
    for p in records:
        n = r @ np.asarray(p["normal"])
        out.append((n, p["offset_m"] + float(n @ t), p))
    return out


def _same_planes(a_records, b_records, matrix, *, area_rel=0.05):
    """Records b (found in the moved cloud) are records a moved: total area within area_rel, each
    plane of either matched within 1 degree and 2 cm."""
    total_a = sum(p["area_m2"] for p in a_records)
    total_b = sum(p["area_m2"] for p in b_records)
    assert total_b == pytest.approx(total_a, rel=area_rel)
    for n, d, p in _moved(a_records, matrix):
        assert _match(b_records, n, d) is not None, (p["normal"], p["offset_m"], p["area_m2"])
    back = np.linalg.inv(matrix)
    for n, d, p in _moved(b_records, back):
        assert _match(a_records, n, d) is not None, (p["normal"], p["offset_m"], p["area_m2"])


@pytest.fixture(scope="module", params=["atlanta", "default"])
def small_room(request):
    """The simulator's rooms at 0.5 M points: the non-orthogonal one at half the issue's density
    (9 points a cell at qD 5 cm; at 0.3 M the sparsest cells of its south wall open a second,
    spurious hole in some frames), and the furnished box room."""
    points, colors, truth = sample_room_cloud(500_000, room=request.param, noise_m=0.003, seed=11)
    return points, colors, extract_planes(points, colors, settings=SETTINGS)


@hsettings(max_examples=3, deadline=None, derandomize=True, print_blob=False,
           suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(axis=st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda a: np.linalg.norm(a) > 0.2),
       angle=st.floats(-180.0, 180.0), shift=st.tuples(*[st.floats(-50.0, 50.0)] * 3))
def test_rigid_move_moves_the_planes_and_changes_nothing_else(small_room, axis, angle, shift):
    points, colors, base = small_room
    m = rigid_move(axis, angle, shift)
    moved = extract_planes(points @ m[:3, :3].T + m[:3, 3], colors, settings=SETTINGS)
    _same_planes(base.records, moved.records, m)
    # areas, holes and level images do not move: compare plane by plane
    for n, d, p in _moved(base.records, m):
        q = _match(moved.records, n, d)
        assert q["holes"] == p["holes"]
        assert q["area_m2"] == pytest.approx(p["area_m2"], rel=0.05, abs=0.5 * QD * p["perimeter_m"])
        assert q["points"] == pytest.approx(p["points"], rel=0.05)


# ----------------------------------------------------------------------------------------------
# real clouds


def _read(real_data, name):
    from lvlgpu.io.clouds import read_cloud

    cloud = read_cloud(real_data / "pcl" / name)
    return cloud.points.astype(np.float64), cloud.colors


@pytest.fixture(scope="module")
def real_planes(real_data):
    out = {}
    for name in ("room_scan1.pcd", "office1.pcd"):
        pts, cols = _read(real_data, name)
        out[name] = (pts, cols, extract_planes(pts, cols, settings=SETTINGS))
    return out


def _ransac_planes(points, *, count, threshold=0.03, iterations=400, seed=1):
    """Sequential RANSAC (the oracle): the ``count`` largest planes, each refitted to its inliers
    by least squares; (normal, offset, inlier fraction of the cloud)."""
    from test_planes import _ransac

    rest = points
    out = []
    for _ in range(count):
        n, d, inl = _ransac(rest, threshold=threshold, iterations=iterations, seed=seed)
        sel = rest[inl]
        c = sel.mean(axis=0)
        w, v = np.linalg.eigh((sel - c).T @ (sel - c))
        n = v[:, 0]
        out.append((n, float(n @ c), len(sel) / len(points)))
        rest = rest[~inl]
    return out


def test_office1_back_wall_and_the_11_5_degree_wall(real_planes):
    pts, _, result = real_planes["office1.pcd"]
    sample = pts[np.random.default_rng(0).choice(len(pts), 40_000, replace=False)]
    planes = _ransac_planes(sample, count=2)
    assert all(frac > 0.1 for _, _, frac in planes)
    # the two RANSAC planes are the back wall (normal near z, the depth axis) and the wall 11.5
    # degrees off the x axis (in the plane z-x)
    angles = sorted(_angle_deg(n, [1.0, 0.0, 0.0]) for n, _, _ in planes)
    assert angles[0] == pytest.approx(78.5, abs=3.0) or angles[0] == pytest.approx(11.5, abs=3.0)
    for n, d, _ in planes:
        assert _match(result.records, n, d, max_deg=2.0, max_m=0.05) is not None, (n.round(3), d)


def test_office1_planes_against_open3d_segment_plane(real_planes):
    o3d = pytest.importorskip("open3d")
    o3d.utility.random.seed(0)  # its RANSAC draws from a global generator
    pts, _, result = real_planes["office1.pcd"]
    sample = pts[np.random.default_rng(0).choice(len(pts), 40_000, replace=False)]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample))
    for _ in range(2):
        model, inliers = pc.segment_plane(distance_threshold=0.03, ransac_n=3, num_iterations=1000)
        a, b, c, d = model
        n = np.array([a, b, c])
        assert _match(result.records, n / np.linalg.norm(n), -d / np.linalg.norm(n), max_deg=2.0,
                      max_m=0.05) is not None
        pc = pc.select_by_index(inliers, invert=True)


@pytest.mark.parametrize("name", ["room_scan1.pcd", "office1.pcd"])
@pytest.mark.parametrize("k", range(len(REAL_MOVES)))
def test_real_clouds_moved_give_the_same_planes(real_planes, name, k):
    """Moved real clouds give the same planes, to the issue's criteria: total area within 5 %, every
    plane of either matched within 1 degree and 2 cm; and plane by plane the same area and holes
    (the frame moves with the cloud, signs included, so its level images do too)."""
    pts, cols, base = real_planes[name]
    m = REAL_MOVES[k]
    moved = extract_planes(pts @ m[:3, :3].T + m[:3, 3], cols, settings=SETTINGS)
    _same_planes(base.records, moved.records, m)
    for n, d, p in _moved(base.records, m):
        q = _match(moved.records, n, d)
        # a point within float rounding of a cell edge (the moved points are rounded anew) can
        # open or close one of a ragged wall's dozens of holes
        assert abs(q["holes"] - p["holes"]) <= (1 if p["holes"] > 10 else 0)
        assert q["area_m2"] == pytest.approx(p["area_m2"], rel=0.05, abs=0.5 * QD * p["perimeter_m"])
    if name == "office1.pcd":  # the two RANSAC planes, moved
        sample = pts[np.random.default_rng(0).choice(len(pts), 40_000, replace=False)]
        for n, d, _ in _ransac_planes(sample, count=2):
            (n2, d2, _), = _moved([{"normal": n, "offset_m": d}], m)
            assert _match(moved.records, n2, d2, max_deg=2.0, max_m=0.05) is not None


def test_real_clouds_up_points_up(real_planes):
    """Up's sign comes from the cloud (the median sits below the middle of a room's range): z
    for the two LiDAR rooms, -y for office1 (a Kinect view, y down), whatever frame they come in."""
    truth = {"room_scan1.pcd": [0.0, 0.0, 1.0], "office1.pcd": [0.0, -1.0, 0.0]}
    for name, want in truth.items():
        pts, _, result = real_planes[name]
        assert float(result.frame.up @ want) > math.cos(math.radians(3.0)), name
        m = REAL_MOVES[2]
        from lvlgpu.levels.frame import find_frame

        moved = find_frame(pts @ m[:3, :3].T + m[:3, 3])
        assert float(moved.up @ (m[:3, :3] @ want)) > math.cos(math.radians(3.0)), name


def test_orientation_moves_with_the_points():
    """lean() and the signs it picks are unchanged by a rigid move (the direction moved too), and
    flip with the direction."""
    from lvlgpu.levels.frame import _orient, lean

    rng = np.random.default_rng(4)
    # a floor of many points, a ceiling of few, 2.5 m apart: the median is low along +z
    pts = np.concatenate([rng.uniform([0, 0, 0], [4, 3, 0.01], (3000, 3)),
                          rng.uniform([0, 0, 2.5], [4, 3, 2.51], (1000, 3))])
    assert lean(pts, np.array([0.0, 0.0, 1.0])) == pytest.approx(0.5, abs=0.01)
    assert lean(pts, np.array([0.0, 0.0, -1.0])) == pytest.approx(-0.5, abs=0.01)
    assert np.allclose(_orient(np.array([0.0, 0.0, -1.0]), pts, up=True), [0.0, 0.0, 1.0])
    m = MOVE
    moved = pts @ m[:3, :3].T + m[:3, 3]
    for n in (np.array([0.0, 0.0, -1.0]), np.array([0.6, 0.8, 0.0])):
        assert np.allclose(_orient(m[:3, :3] @ n, moved), m[:3, :3] @ _orient(n, pts))


# ----------------------------------------------------------------------------------------------
# level frames as 3x3 rotations: level.json, io round trip, lvlgpu levels --normal


def test_level_image_with_a_3x3_rotation_round_trips_and_maps_back(tmp_path):
    from lvlgpu.io.level_images import read_level_image, write_level_image
    from lvlgpu.levels import level_image, level_points

    points, colors, truth = sample_room_cloud(100_000, room="atlanta", noise_m=0.0, seed=2, move=MOVE)
    panel = next(t for t in truth["planes"] if t["name"] == "panel")
    from lvlgpu.levels.frame import frame_of_normal

    # a frame no R(h, v) is: the panel's normal as x, turned about it
    z = frame_of_normal(panel["normal"])
    rot = np.stack([z[2], z[0], z[1]])
    img = level_image(points, colors, axis="x", level_m=panel["offset_m"], thickness_m=0.02, qd_m=QD, rotation=rot)
    # noise-free: every panel point, and the few where the floor and a wall cross the panel's plane
    assert img.matrix is not None and panel["points"] <= img.points < 1.25 * panel["points"]
    doc = img.to_json()
    assert np.allclose(doc["rotation"], rot)
    write_level_image(tmp_path / "lv", img)
    back = read_level_image(tmp_path / "lv")
    assert np.allclose(back.matrix, rot) and back.to_json() == json.loads(json.dumps(doc))
    # cell centres lie on the panel, in the input frame; points fall back in their cells
    rows, cols = np.nonzero(img.occupancy)
    centres = back.cell_to_space(cols, rows, use_depth=False)
    assert np.abs(centres @ panel["normal"] - panel["offset_m"]).max() < 1e-6
    on_depth = back.cell_to_space(cols, rows)  # the cells' mean points: inside the slab
    assert np.abs(on_depth @ panel["normal"] - panel["offset_m"]).max() <= 0.01
    sel = np.abs(level_points(points, rotation=rot)[:, 0] - panel["offset_m"]) < 0.01
    c, r = back.space_to_cell(points[sel])
    assert back.occupancy[r, c].all()


def test_levels_cli_normal_gives_the_plane_level(tmp_path):
    from lvlgpu.cli.main import main
    from lvlgpu.io.clouds import write_cloud

    points, colors, truth = sample_room_cloud(400_000, room="atlanta", noise_m=0.0, seed=2, move=MOVE)
    write_cloud(tmp_path / "a.ply", points, colors)
    wall = next(t for t in truth["planes"] if t["name"] == "wall_west")  # the 101.5-degree wall, moved
    normal = ",".join(repr(v) for v in wall["normal"])
    rc = main(["levels", str(tmp_path / "a.ply"), "-o", str(tmp_path / "lv"), f"--normal={normal}",
               "--at", repr(wall["offset_m"]), "--thickness", "0.02", "--qd", str(QD)])
    assert rc == 0
    doc = json.loads((tmp_path / "lv" / "level.json").read_text())
    assert doc["axis"] == "z" and doc["points"] >= wall["points"]  # its corners' neighbours too
    assert doc["points"] < 1.05 * wall["points"]
    # the cells cover the wall (7.6 points a cell): 9.55 m^2 at qD 5 cm, within the half-cell band
    from lvlgpu.io.level_images import read_level_image

    area = float(read_level_image(tmp_path / "lv").occupancy.sum()) * QD ** 2
    assert area == pytest.approx(wall["area_m2"], rel=0.1)

    # lvlgpu planes on the same moved cloud: the frame and families in planes.json, each plane's
    # level.json with the 3x3 rotation that levels it
    assert main(["planes", str(tmp_path / "a.ply"), "-o", str(tmp_path / "pl"), "--no-preview"]) == 0
    doc = json.loads((tmp_path / "pl" / "planes.json").read_text())
    up = MOVE[:3, :3] @ [0.0, 0.0, 1.0]
    assert _angle_deg(doc["frame"]["up"], up) < 0.1
    assert {f["kind"] for f in doc["frame"]["families"]} == {"up", "wall", "slanted"}
    assert _match(doc["planes"], np.asarray(wall["normal"]), wall["offset_m"]) is not None
    for p in doc["planes"]:
        level = json.loads((tmp_path / "pl" / p["level_image"]).read_text())
        assert np.allclose(level["rotation"], p["rotation"])
        assert _angle_deg(np.asarray(level["rotation"])["xyz".index(level["axis"])], p["normal"]) < 1.0
    summary = json.loads((tmp_path / "pl" / "summary.json").read_text())
    assert summary["up"] == pytest.approx(doc["frame"]["up"])


def test_sparse_scan_lines_give_the_frame():
    """A rotary scan's cloud is vertical lines 4 deg apart (15-20 cm on the walls): a voxel at the
    density's edge holds one line and is no plane, so the normals' voxel grows until enough voxels
    are planar. Two walls at 20 and 110 deg, no floor: up is z and both walls are families."""
    from lvlgpu.levels.frame import find_frame

    rng = np.random.default_rng(5)
    pts = []
    for deg, offset in ((20.0, 2.5), (110.0, 3.0)):
        n = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.0])
        t = np.array([-n[1], n[0], 0.0])
        for s in np.arange(-2.0, 2.0, 0.18):  # one vertical line every 18 cm
            z = rng.uniform(0.2, 2.2, 300)
            pts.append(offset * n + s * t + z[:, None] * np.array([0.0, 0.0, 1.0])
                       + rng.normal(0, 0.002, (300, 3)))
    frame = find_frame(np.concatenate(pts))
    assert _angle_deg(frame.up, [0.0, 0.0, 1.0]) < 0.5
    walls = [f for f in frame.families if f.kind == "wall"]
    assert len(walls) == 2
    for deg in (20.0, 110.0):
        n = [math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.0]
        assert min(_angle_deg(f.normal, n) for f in walls) < 0.3, deg


@pytest.mark.parametrize("name", ["room_scan1.pcd", "office1.pcd"])
def test_real_cloud_frame_moves_with_the_cloud(real_planes, name):
    """The frame search is equivariant: its voxel grid and vote grid lie in the cloud's principal
    axes, a tie between box axes goes to the one with most planes of its own, up without a floor
    is the walls' common perpendicular and every sign is the cloud's (lean), so a moved cloud gets
    the moved frame (the same families, the same votes, the same signs) -- not one that depends
    on the frame the cloud arrived in."""
    from lvlgpu.levels.frame import find_frame

    pts, _, base = real_planes[name]
    for m in REAL_MOVES:
        moved = find_frame(pts @ m[:3, :3].T + m[:3, 3])
        assert float(moved.up @ (m[:3, :3] @ base.frame.up)) > math.cos(math.radians(0.1))  # signed
        want = sorted((f.kind, f.votes) for f in base.frame.families)
        got = sorted((f.kind, f.votes) for f in moved.families)
        assert len(got) == len(want)
        for f in base.frame.families:
            n = m[:3, :3] @ np.asarray(f.normal)
            # walls are refined perpendicular to up: up's 0.6 degrees can tip a small family's peak
            assert min(_angle_deg(g.normal, n) for g in moved.families if g.kind == f.kind) < 2.0, f
            # and signed: the level frames built from them move with the cloud, not mirrored
            assert max(float(np.dot(g.normal, n)) for g in moved.families if g.kind == f.kind) > 0.99, f
