"""lvlgpu mesh: closed meshes of the objects on a turntable, measured against their exact shapes.

The oracles: trimesh for closedness and winding (is_watertight, is_winding_consistent) and for the
files read back; the shapes' own distance functions and volumes (lvlgpu.mesh.shapes) for accuracy;
Open3D's RaycastingScene (Embree) for the distance of the true surface to the mesh.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lvlgpu.cli.main import main
from lvlgpu.io.clouds import write_cloud
from lvlgpu.mesh import geometry
from lvlgpu.mesh.shapes import Box, Cylinder, Sphere, default_objects, table_scene_cloud

trimesh = pytest.importorskip("trimesh")


def _open3d():
    try:
        import open3d  # noqa: F401
    except ImportError as exc:  # not installed, or a system library it loads is missing
        pytest.skip(f"open3d does not import ({exc})")


def run_cli(argv, capsys):
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def distance_to_mesh(q: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(M,) exact distance of points to the mesh: Open3D's RaycastingScene (Embree's BVH and a
    point-triangle distance; not the Poisson code under test)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(q, np.float32))).numpy().astype(np.float64)


# --- the pure kernels (no mesh library) --------------------------------------------------------

@pytest.mark.parametrize("shape", ["box", "sphere", "torus"])
def test_cut_and_cap_is_closed_and_keeps_the_volume_above(shape):
    if shape == "box":
        m = trimesh.creation.box((0.04, 0.03, 0.02))  # z from -0.01 to 0.01
        z0, expect = 0.004, 0.04 * 0.03 * 0.006
    elif shape == "sphere":
        m = trimesh.creation.icosphere(subdivisions=5, radius=0.02)
        z0 = -0.005  # the ball above a plane 5 mm under its centre: a ball less its cap
        h = 0.02 - 0.005
        expect = 4 / 3 * math.pi * 0.02 ** 3 - math.pi * h * h * (3 * 0.02 - h) / 3
    else:  # a ring-shaped cut: a hole in the cap
        m = trimesh.creation.torus(major_radius=0.03, minor_radius=0.01, major_sections=192, minor_sections=96)
        z0, r = 0.002, 0.01  # Pappus: the minor circle's segment above z0 turned round the axis
        expect = 2 * math.pi * 0.03 * (r * r * math.acos(z0 / r) - z0 * math.sqrt(r * r - z0 * z0))
    v, t, c = geometry.cut_and_cap(m.vertices, m.faces, np.full((len(m.vertices), 3), 100, np.uint8), z0=z0)
    out = trimesh.Trimesh(v, t, process=False)
    assert out.is_watertight and out.is_winding_consistent
    assert geometry.is_closed(t)
    assert v[:, 2].min() >= z0 - 1e-12
    assert len(c) == len(v)
    # exact for the box; the polygonal sphere and torus hold a little less than the true shapes
    assert out.volume == pytest.approx(expect, rel=1e-6 if shape == "box" else 3e-3)
    assert geometry.volume(v, t) == pytest.approx(out.volume, rel=1e-9)
    assert geometry.area(v, t) == pytest.approx(out.area, rel=1e-9)
    # the cap faces down, flat on the plane
    flat = (np.abs(v[t][:, :, 2] - z0).max(axis=1) < 1e-12) & (out.area_faces > 1e-14)
    assert flat.any() and (out.face_normals[flat][:, 2] < -0.999).all()


def test_is_closed_agrees_with_trimesh():
    m = trimesh.creation.icosphere(subdivisions=2)
    assert geometry.is_closed(m.faces)
    open_ = m.faces[1:]
    flipped = m.faces.copy()
    flipped[3] = flipped[3, ::-1]
    for faces in (open_, flipped):
        t = trimesh.Trimesh(m.vertices, faces, process=False)
        assert geometry.is_closed(faces) == (t.is_watertight and t.is_winding_consistent) == False  # noqa: E712


def test_writers_read_back(tmp_path):
    from lvlgpu.io.meshes import write_mesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    rgb = (np.arange(len(m.vertices))[:, None] * [3, 5, 7] % 256).astype(np.uint8)
    for suffix in (".ply", ".stl", ".obj", ".glb"):
        path = tmp_path / f"m{suffix}"
        write_mesh(path, m.vertices, m.faces, rgb)
        back = trimesh.load(path, force="mesh", process=False)
        assert back.volume == pytest.approx(m.volume, rel=1e-5), suffix
        assert back.is_watertight or suffix in (".stl", ".glb")  # STL/GLB repeat corners per face
        if suffix in (".ply", ".obj"):
            assert len(back.faces) == len(m.faces)
            assert np.array_equal(np.asarray(back.visual.vertex_colors)[:, :3], rgb), suffix
    assert not list(tmp_path.glob(".*tmp"))


# --- the whole command on objects of known shape ----------------------------------------------

@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The cylinder, box and sphere on the table: 80 k points, 0.1 mm noise, stray points."""
    _open3d()
    tmp = tmp_path_factory.mktemp("mesh")
    pts, cols, lab = table_scene_cloud(80_000, noise_m=0.0001, seed=3)
    cloud = tmp / "scene.ply"
    write_cloud(cloud, pts, cols)
    out = tmp / "scene.ply.out" / "objects.ply"
    rc = main(["-q", "mesh", str(cloud), "-o", str(out)])
    assert rc == 0
    report = json.loads(out.with_suffix(".json").read_text())
    mesh = trimesh.load(out, process=False)
    return pts, lab, out, report, mesh


def _pieces(mesh):
    parts = mesh.split(only_watertight=False)
    objs = default_objects()
    found = {}
    for part in parts:
        o = min(objs, key=lambda o: float(np.median(o.distance(part.vertices))))
        found.setdefault(type(o).__name__, []).append((o, part))
    return found


def test_one_closed_component_per_object(scene):
    _, _, _, report, mesh = scene
    found = _pieces(mesh)
    assert sorted(found) == ["Box", "Cylinder", "Sphere"]
    assert all(len(v) == 1 for v in found.values())
    assert len(report["components"]) == 3
    for name, [(o, part)] in found.items():
        assert part.is_watertight and part.is_winding_consistent, name
        assert part.volume > 0, name  # outward normals
    assert all(c["closed"] for c in report["components"])


def test_volume_and_distances_against_the_true_shapes(scene):
    _, _, _, report, mesh = scene
    rng = np.random.default_rng(0)
    vols = sorted(c["volume_m3"] for c in report["components"])
    for name, [(o, part)] in _pieces(mesh).items():
        assert part.volume == pytest.approx(o.volume, rel=0.01), name
        assert any(v == pytest.approx(part.volume, rel=1e-4) for v in vols)
        on_mesh, _ = trimesh.sample.sample_surface(part, 40_000, seed=1)
        d = o.distance(on_mesh)
        assert np.median(d) <= 0.0001, name
        assert np.percentile(d, 95) <= 0.0003, name
        truth = o.surface(20_000, rng)
        cover = distance_to_mesh(truth, part.vertices, part.faces)
        assert np.mean(cover <= 0.0005) >= 0.98, name
        lo, hi = np.asarray(next(c["bbox_m"] for c in report["components"]
                                 if c["volume_m3"] == pytest.approx(part.volume, rel=1e-4)))
        assert np.allclose(lo, part.bounds[0], atol=1e-6) and np.allclose(hi, part.bounds[1], atol=1e-6)


def test_strays_and_table_dropped_and_counted_colours_kept(scene):
    pts, lab, out, report, mesh = scene
    by = report["points_dropped_by"]
    n_stray, n_table = int((lab < 0).sum()), int((lab == 0).sum())
    assert report["points_dropped"] == sum(by.values())
    assert by["stray"] >= 0.9 * n_stray
    assert by["table"] == pytest.approx(n_table, rel=0.1)  # the table's points, and the objects' feet
    assert report["points_used"] + report["points_dropped"] == len(pts)
    # each object's vertices take its colour (table_scene_cloud's palette)
    palette = {"Cylinder": (200, 60, 40), "Box": (40, 160, 60), "Sphere": (50, 80, 200)}
    for name, [(o, part)] in _pieces(mesh).items():
        rgb = np.median(np.asarray(part.visual.vertex_colors)[:, :3], axis=0)
        assert np.abs(rgb - palette[name]).max() <= 12, (name, rgb)


def test_keep_table_and_depth_and_other_formats(scene, tmp_path, capsys):
    pts, _, out, _, _ = scene
    cloud = out.parent.parent / "scene.ply"
    stl = tmp_path / "t.stl"
    rc, _, err = run_cli(["-q", "mesh", str(cloud), "-o", str(stl), "--keep-table", "--depth", "6"], capsys)
    assert rc == 0, err
    rep = json.loads(stl.with_suffix(".json").read_text())
    kinds = [c["kind"] for c in rep["components"]]
    assert kinds.count("table") == 1 and kinds.count("object") == 3
    assert rep["settings"]["depths"] == [6, 6, 6] and rep["settings"]["keep_table"] is True
    assert all(c["closed"] for c in rep["components"])
    table = next(c for c in rep["components"] if c["kind"] == "table")
    assert table["bbox_m"][1][2] == pytest.approx(0.0, abs=0.0003)
    assert math.hypot(*np.subtract(table["bbox_m"][1][:2], table["bbox_m"][0][:2])) > 0.25
    assert trimesh.load(stl).is_watertight


# --- bad input ----------------------------------------------------------------------------------

def _refused(rc, err, *words):
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], lines[0]


def test_unknown_suffix_and_empty_cloud_refused(tmp_path, capsys):
    cloud = tmp_path / "c.ply"
    write_cloud(cloud, np.zeros((10, 3)))
    rc, _, err = run_cli(["mesh", str(cloud), "-o", str(tmp_path / "m.foo")], capsys)
    _refused(rc, err, "--out", ".foo")
    rc, _, err = run_cli(["mesh", str(tmp_path / "c.foo"), "-o", str(tmp_path / "m.stl")], capsys)
    _refused(rc, err, ".foo")
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
                      b"property float y\nproperty float z\nend_header\n")
    rc, _, err = run_cli(["mesh", str(empty), "-o", str(tmp_path / "m.stl")], capsys)
    _refused(rc, err, "empty.ply")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.ply", "empty.ply"]


def test_a_plane_alone_and_nan_points(tmp_path, capsys):
    _open3d()
    rng = np.random.default_rng(0)
    plane = np.column_stack([rng.uniform(-0.1, 0.1, (20000, 2)), rng.normal(0, 1e-4, 20000)])
    cloud = tmp_path / "plane.ply"
    write_cloud(cloud, plane)
    rc, _, err = run_cli(["mesh", str(cloud), "-o", str(tmp_path / "m.stl")], capsys)
    _refused(rc, err, "nothing stands on the table")
    assert not (tmp_path / "m.stl").exists() and not (tmp_path / "m.json").exists()
    # NaN rows among a cylinder's points: dropped, counted, the mesh made
    cyl = Cylinder(xy=(0.0, 0.0))
    p = np.concatenate([cyl.sample(20000, rng) + rng.normal(0, 1e-4, (20000, 3)), plane])
    p[::97] = np.nan
    cloud = tmp_path / "nan.npy"
    write_cloud(cloud, p)
    out = tmp_path / "nan.obj"
    rc, _, err = run_cli(["-q", "mesh", str(cloud), "-o", str(out), "--depth", "7"], capsys)
    assert rc == 0, err
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["points_dropped_by"]["nonfinite"] == len(p[::97])
    assert len(rep["components"]) == 1 and rep["components"][0]["closed"]
    assert rep["components"][0]["volume_m3"] == pytest.approx(cyl.volume, rel=0.02)
    assert trimesh.load(out, process=False).is_watertight


def test_many_points_are_subsampled_to_a_bound():
    _open3d()
    from lvlgpu.mesh import MeshSettings, mesh_cloud

    rng = np.random.default_rng(2)
    s = Sphere(xy=(0.0, 0.0))
    p = s.sample(30000, rng)
    r = mesh_cloud(p, settings=MeshSettings(max_points=10000, depth=6))
    assert r.points_dropped["subsampled"] == 20000
    assert r.points_used <= 10000
    assert len(r.pieces) == 1 and geometry.is_closed(r.pieces[0].triangles)
    assert geometry.volume(r.pieces[0].vertices, r.pieces[0].triangles) == pytest.approx(s.volume, rel=0.03)


def test_bad_settings_refused():
    from lvlgpu.errors import InputError
    from lvlgpu.mesh import MeshSettings

    with pytest.raises(InputError, match="--depth"):
        MeshSettings(depth=3)
    with pytest.raises(InputError, match="--scene"):
        MeshSettings(scene="garden")


def test_shapes_truth_is_exact():
    rng = np.random.default_rng(5)
    for o in (Cylinder(), Box(), Sphere()):
        s = o.surface(2000, rng)
        assert np.abs(o.distance(s)).max() < 1e-12
        # points pushed off along a random direction lie within the push of the surface
        off = s + rng.normal(size=s.shape) * 1e-3
        assert (o.distance(off) <= np.linalg.norm(off - s, axis=1) + 1e-12).all()


# --- a room: plane polygons joined to the rest ----------------------------------------------------

@pytest.mark.slow
def test_room_cloud_gives_planes_and_the_rest(tmp_path, capsys):
    """A room of the simulator with a ball in it (2 mm noise): the planes come as planes.glb's
    polygons, the ball as a Poisson surface trimmed to its points, on the true ball."""
    _open3d()
    from lvlgpu.sim.cloud import sample_room_cloud

    rng = np.random.default_rng(4)
    p, c, _ = sample_room_cloud(120_000, noise_m=0.002, seed=4)
    ball = Sphere(xy=(2.0, 1.5), radius=0.3, unseen_m=0.05)
    bp = ball.sample(15_000, rng) + rng.normal(0, 0.002, (15_000, 3))
    cloud = tmp_path / "room.ply"
    write_cloud(cloud, np.concatenate([p, bp]), np.concatenate([c, np.full((len(bp), 3), 220, np.uint8)]))
    out = tmp_path / "room.glb"
    rc, _, err = run_cli(["-q", "mesh", str(cloud), "-o", str(out)], capsys)
    assert rc == 0, err
    rep = json.loads(out.with_suffix(".json").read_text())
    assert rep["scene"] == "room"
    planes = [x for x in rep["components"] if x["kind"] == "plane"]
    rest = [x for x in rep["components"] if x["kind"] == "rest"]
    assert len(planes) >= 6 and sum(x["area_m2"] for x in planes) > 50  # floor, ceiling, walls
    scene = trimesh.load(out)
    geoms = list(scene.geometry.values())
    assert len(geoms) == len(rep["components"])
    on_ball = [g for g in geoms if np.median(ball.distance(g.vertices)) < 0.01]
    assert len(on_ball) == 1 and rest
    d = ball.distance(on_ball[0].vertices)
    assert np.median(d) <= 0.002 and np.percentile(d, 90) <= 0.01
    cover = distance_to_mesh(ball.sample(5000, rng), on_ball[0].vertices, on_ball[0].faces)
    assert np.mean(cover <= 0.005) >= 0.95


def test_edges_of_touching_sheets_are_unzipped():
    """Two closed cubes that share one edge (four faces on it): each keeps its own copy."""
    a = trimesh.creation.box((1, 1, 1))
    b = trimesh.creation.box((1, 1, 1))
    b.apply_translation((1, 1, 0))  # touching a along the vertical edge x = y = 0.5
    m = trimesh.util.concatenate([a, b])
    m.merge_vertices()
    assert not geometry.is_closed(m.faces)  # the shared edge has four faces
    v, t, _ = geometry.split_nonmanifold_edges(m.vertices, m.faces)
    assert geometry.is_closed(t)
    back = trimesh.Trimesh(v, t)  # merged by position again, as an STL reader does
    assert back.is_watertight and back.is_winding_consistent
    assert back.volume == pytest.approx(2.0, rel=1e-4)
