"""The Python API at the top level (lvlgpu/api.py): the README's example run as written, the lazy
imports, and each call against the function the command runs (or Open3D / laspy as oracles)."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys

import numpy as np
import pytest

import lvlgpu
from lvlgpu.cli.main import main

from conftest import REPO


def readme_python_section() -> str:
    text = (REPO / "README.md").read_text()
    start = text.index("\n## Python\n")
    return text[start:text.index("\n## ", start + 1)]


def test_readme_python_example_runs_as_written(tmp_path, monkeypatch, capsys):
    section = readme_python_section()
    command = re.search(r"`(lvlgpu simulate --cloud [^`]+)`", section).group(1)
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    assert main(shlex.split(command)[1:]) == 0
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - the README's own code
    out = capsys.readouterr().out
    assert out.startswith("200000 float32")

    truth = json.loads((tmp_path / "room.truth.json").read_text())["planes"]
    big = [p for p in truth if p["area_m2"] >= 1.5]
    found = namespace["result"].planes
    for p in big:  # every large true plane found, at its offset
        n = np.asarray(p["normal"])
        assert any(abs(abs(q.normal @ n) - 1) < 1e-3 and abs(q.offset_m * np.sign(q.normal @ n) - p["offset_m"]) < 0.02
                   for q in found), p

    # the pose found undoes the README's own turn and move
    a = np.radians(10.0)
    move = np.eye(4)
    move[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    move[:3, 3] = [0.3, -0.2, 0.0]
    err = namespace["reg"].poses[1] @ move
    assert np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))) < 0.1
    assert np.linalg.norm(err[:3, 3]) < 0.01
    merged = lvlgpu.read_cloud(tmp_path / "merged.e57")
    assert len(merged) == 400_000


@pytest.mark.slow
def test_docs_python_example_runs(tmp_path, monkeypatch, capsys):
    pytest.importorskip("pye57")
    code = re.search(r"```python\n(.*?)```", (REPO / "docs" / "python.md").read_text(), re.S).group(1)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, "docs/python.md", "exec"), namespace)  # noqa: S102
    out = capsys.readouterr().out
    assert f"{len(namespace['planes'].planes)} planes from the E57 file, " in out
    assert len(namespace["same"].planes) == len(namespace["planes"].planes) >= 6
    assert (tmp_path / "merged.ply").exists()


def test_import_is_light_and_names_resolve():
    code = ("import sys, lvlgpu\n"
            "names = [n for n in lvlgpu.__all__ if getattr(lvlgpu, n) is None]\n"
            "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'jax', 'kornia', 'dask', "
            "'open3d', 'laspy', 'pye57', 'scipy', 'cv2'})\n"
            "print('NONE', names, 'HEAVY', heavy)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "NONE [] HEAVY []" in out, out
    assert set(lvlgpu.__all__) <= set(dir(lvlgpu))
    with pytest.raises(AttributeError, match="no_such_call"):
        lvlgpu.no_such_call  # noqa: B018


def test_find_planes_is_what_the_command_computes(tmp_path):
    from lvlgpu.config import LevelSettings
    from lvlgpu.planes.extract import extract_planes

    path = tmp_path / "room.ply"
    assert main(["-q", "simulate", "--cloud", str(path), "--points", "60000", "--yaw", "20"]) == 0
    cloud = lvlgpu.read_cloud(path)
    got = lvlgpu.find_planes(cloud, qd_m=0.1, min_area_m2=2.0)
    want = extract_planes(cloud.points, cloud.colors, settings=LevelSettings(qd_m=0.1, min_area_m2=2.0))
    assert [p.record for p in got.planes] == [p.record for p in want.planes] and len(got.planes) >= 5
    assert got.planes[0].area_m2 == want.planes[0].record["area_m2"]
    np.testing.assert_array_equal(got.planes[0].normal, want.planes[0].record["normal"])
    ring = got.planes[0].boundary_m[0]  # rings lie on the plane
    assert ring.shape[1] == 3 and np.abs(ring @ got.planes[0].normal - got.planes[0].offset_m).max() < 1e-6
    assert main(["-q", "planes", str(path), "-o", str(tmp_path / "p"), "--qd", "0.1", "--min-area", "2",
                 "--no-report", "--no-preview"]) == 0
    written = json.loads((tmp_path / "p" / "planes.json").read_text())["planes"]
    assert [p["area_m2"] for p in written] == [p.area_m2 for p in got.planes]


def test_scan_to_cloud(small_scan):
    from lvlgpu.config import CloudSettings
    from lvlgpu.engine.cloud import scan_to_cloud
    from lvlgpu.io.scanset import ScanSet

    got = lvlgpu.scan_to_cloud(small_scan.root, geometry="paper")
    want = scan_to_cloud(ScanSet(small_scan.root), CloudSettings(geometry="paper"))
    np.testing.assert_array_equal(got.points, want.points)
    np.testing.assert_array_equal(got.colors, want.colors)
    with pytest.raises(lvlgpu.InputError, match="--geometry"):
        lvlgpu.scan_to_cloud(small_scan.root, geometry="bent")


def test_register_clouds_from_arrays_and_e57(tmp_path):
    pytest.importorskip("pye57")
    from lvlgpu.io.e57 import E57Scan, write_e57

    path = tmp_path / "room.ply"
    assert main(["-q", "simulate", "--cloud", str(path), "--points", "80000", "--noise", "0.002"]) == 0
    cloud = lvlgpu.read_cloud(path)
    pose = np.eye(4)
    a = np.radians(4.0)
    pose[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    pose[:3, 3] = [0.1, 0.05, 0.0]
    stations = tmp_path / "stations.e57"
    # the same room seen twice: the second station's points stored in its own frame, its pose exact
    write_e57(stations, [E57Scan(cloud.points[0::2], cloud.colors[0::2]),
                         E57Scan(cloud.points[1::2], cloud.colors[1::2], None, pose)])
    reg = lvlgpu.register_clouds([stations])
    assert reg.names == [f"{stations}#0", f"{stations}#1"]
    assert np.abs(reg.poses[1] - np.eye(4)).max() < 0.01  # the prior held
    assert len(reg.points) == len(cloud) and reg.colors is not None
    # arrays, no prior: the second cloud moved; its pose undoes the move
    moved = cloud.points @ pose[:3, :3].T + pose[:3, 3]
    reg = lvlgpu.register_clouds([cloud, moved])
    np.testing.assert_allclose(reg.poses[1] @ pose, np.eye(4), atol=0.01)
    assert reg.colors is None and reg.names == [str(path), "cloud 1"]
    with pytest.raises(lvlgpu.InputError, match="two positions"):
        lvlgpu.register_clouds([cloud])


def test_open3d_round_trip():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(0)
    cloud = lvlgpu.Cloud(rng.normal(size=(500, 3)), rng.integers(0, 256, (500, 3), dtype=np.uint8))
    pcd = lvlgpu.to_open3d(cloud)
    assert isinstance(pcd, o3d.geometry.PointCloud) and len(pcd.points) == 500
    np.testing.assert_array_equal(np.asarray(pcd.points), cloud.points)
    back = lvlgpu.from_open3d(pcd)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    pcd.estimate_normals()
    assert set(lvlgpu.from_open3d(pcd).extra) == {"normal_x", "normal_y", "normal_z"}


def test_laspy_round_trip(tmp_path):
    laspy = pytest.importorskip("laspy")
    rng = np.random.default_rng(1)
    cloud = lvlgpu.Cloud(rng.uniform(-50, 50, (400, 3)), rng.integers(0, 256, (400, 3), dtype=np.uint8))
    las = lvlgpu.to_laspy(cloud)
    las.write(str(tmp_path / "c.las"))
    back = lvlgpu.read_cloud(tmp_path / "c.las")  # our LAS reader as the second opinion
    np.testing.assert_allclose(back.points, cloud.points, atol=2 ** -13)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    again = lvlgpu.from_laspy(laspy.read(str(tmp_path / "c.las")))
    np.testing.assert_array_equal(again.points, back.points)
    np.testing.assert_array_equal(again.colors, cloud.colors)
