"""planes.ply / planes.glb load in trimesh (and Open3D if it imports); triangle area = plane area."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lvlgpu.config import LevelSettings
from lvlgpu.io.planes import write_planes_outputs
from lvlgpu.planes.export import intensity_level_colors
from lvlgpu.planes.extract import extract_planes


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    from lvlgpu.sim import sample_room_cloud

    pts, cols, _ = sample_room_cloud(200_000, yaw_deg=10.0, tilt_deg=1.0, noise_m=0.003, seed=3)
    result = extract_planes(pts, cols, settings=LevelSettings())
    out = tmp_path_factory.mktemp("planes")
    write_planes_outputs(out, result, cloud_points=pts, cloud_colors=cols)
    return out, result


def test_ply_and_glb_areas(outputs):
    import trimesh

    out, result = outputs
    area = sum(p.record["area_m2"] for p in result.planes)
    ply = trimesh.load(out / "planes.ply")
    assert ply.area == pytest.approx(area, rel=0.01)
    scene = trimesh.load(out / "planes.glb")
    assert len(scene.geometry) == len(result.planes)
    assert sum(g.area for g in scene.geometry.values()) == pytest.approx(area, rel=0.01)
    doc = json.loads((out / "planes.json").read_text())
    assert len(doc["planes"]) == len(result.planes) == 7
    for i in range(len(result.planes)):
        assert (out / "levels" / f"plane-{i:03d}" / "level.json").is_file()
    assert (out / "preview.png").stat().st_size > 10_000


def test_open3d_reads_meshes(outputs):
    try:
        import open3d as o3d
    except Exception:  # libusb and friends
        pytest.skip("open3d does not import")
    out, result = outputs
    area = sum(p.record["area_m2"] for p in result.planes)
    for name in ("planes.ply", "planes.glb"):
        m = o3d.io.read_triangle_mesh(str(out / name))
        assert m.get_surface_area() == pytest.approx(area, rel=0.01)


def test_eq11_intensity_levels():
    c = np.zeros((2, 4, 4), np.uint8)
    c[..., 3] = 255
    c[:, :2, :3] = [[10, 20, 30], [20, 30, 40]][0]
    c[1, 1, :3] = [14, 24, 34]
    c[:, 2:, :3] = 200
    out = intensity_level_colors(c, levels=4)
    assert np.all(out[:, :2, :3] == [11, 21, 31])  # one region, its mean colour
    assert np.all(out[:, 2:, :3] == 200) and np.all(out[..., 3] == 255)


def test_glb_reads_back_in_pygltflib(outputs):
    """planes.glb (written without a glTF library) against pygltflib's reader: a valid GLB whose
    accessors hold each plane's vertices and triangles, textures where the planes have them."""
    g = pytest.importorskip("pygltflib")
    out, result = outputs
    data = (out / "planes.glb").read_bytes()
    doc = g.GLTF2.load_from_bytes(data)
    blob = doc.binary_blob()
    assert len(doc.meshes) == len(doc.nodes) == len(result.planes)
    assert doc.scenes[doc.scene].nodes == list(range(len(result.planes)))

    def array(index, dtype, width):
        acc = doc.accessors[index]
        view = doc.bufferViews[acc.bufferView]
        assert view.byteOffset % 4 == 0
        raw = blob[view.byteOffset:view.byteOffset + view.byteLength]
        return np.frombuffer(raw, dtype).reshape(acc.count, width) if width > 1 else np.frombuffer(raw, dtype)

    for mesh, plane in zip(doc.meshes, result.planes):
        prim = mesh.primitives[0]
        v = array(prim.attributes.POSITION, "<f4", 3)
        np.testing.assert_array_equal(v, np.asarray(plane.vertices_m, np.float32))
        acc = doc.accessors[prim.attributes.POSITION]
        np.testing.assert_allclose(acc.min, v.min(0)) and np.testing.assert_allclose(acc.max, v.max(0))
        np.testing.assert_array_equal(array(prim.indices, "<u4", 1).reshape(-1, 3), plane.triangles)
        material = doc.materials[prim.material]
        assert material.doubleSided
        tex = material.pbrMetallicRoughness.baseColorTexture
        if plane.uv is not None:
            image = doc.images[doc.textures[tex.index].source]
            png = blob[doc.bufferViews[image.bufferView].byteOffset:][:doc.bufferViews[image.bufferView].byteLength]
            assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) % 4 == 0 and int.from_bytes(data[8:12], "little") == len(data)
