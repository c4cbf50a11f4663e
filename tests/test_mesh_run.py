"""`lvlgpu run` on a turntable scan set writes mesh.ply, mesh.stl and mesh.json, and report.html
draws the mesh (the simulator's cylinder and sphere on its table)."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest

from lvlgpu.cli.main import main

trimesh = pytest.importorskip("trimesh")


def _open3d():
    try:
        import open3d  # noqa: F401
    except ImportError as exc:
        pytest.skip(f"open3d does not import ({exc})")


def test_run_on_a_turntable_writes_the_mesh(tmp_path, capsys):
    _open3d()
    from lvlgpu.sim.turntable import simulate_turntable, surface_distance, turntable_config

    sim = simulate_turntable(tmp_path / "tt", config=turntable_config(steps=120, width=240, height=180), seed=1)
    out = tmp_path / "out"
    assert main(["-q", "run", str(sim.root), "-o", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    comps = summary["mesh"]["components"]
    assert comps and all(c["closed"] for c in comps)
    stl = trimesh.load(out / "mesh.stl")
    ply = trimesh.load(out / "mesh.ply", process=False)
    assert len(ply.faces) == sum(c["triangles"] for c in comps) == len(stl.faces)
    parts = ply.split(only_watertight=False)
    assert len(parts) == len(comps) and all(p.is_watertight and p.is_winding_consistent for p in parts)
    # the vertices lie on the simulator's true surfaces (the cylinder's, the sphere's, the table's
    # plane under them), and the biggest piece is the cylinder, nearly its true volume
    d, _ = surface_distance(sim.scene, ply.vertices)
    assert np.median(d) < 0.0005
    sc = sim.scene
    cyl = np.pi * sc.cylinder_radius_m ** 2 * sc.cylinder_height_m
    assert max(c["volume_m3"] for c in comps) == pytest.approx(cyl, rel=0.10)
    assert json.loads((out / "mesh.json").read_text())["components"] == comps
    # report.html: the mesh section and the mesh in the 3-D view's data
    html = (out / "report.html").read_text()
    assert 'id="mesh-section"' in html and 'id="show-mesh"' in html
    data = json.loads(re.search(r'<script type="application/json" id="report-data">(.*?)</script>', html,
                                re.S).group(1))
    tris = np.frombuffer(base64.b64decode(data["mesh"]["triangles_u32"]), "<u4")
    verts = np.frombuffer(base64.b64decode(data["mesh"]["vertices_f32"]), "<f4").reshape(-1, 3)
    assert len(tris) == 3 * data["mesh"]["triangles"] and tris.max() < len(verts)
    assert np.allclose(verts.mean(0) + data["origin"], ply.vertices.mean(0), atol=0.005)
    # in a real browser, where Debian's chromium is installed: the mesh is drawn, without errors
    from lvlgpu.report.browser import find_chromium, load_page

    exe = find_chromium()
    if exe is None:
        return
    res = load_page(out / "report.html", ready="window.lvlgpuReport && (window.lvlgpuReport.ready || "
                    "window.lvlgpuReport.error)", chromium=exe,
                    expressions={"state": "({ready: lvlgpuReport.ready, error: lvlgpuReport.error, "
                                          "tris: lvlgpuReport.meshTriangles})"})
    assert res.errors == [], res.errors
    assert res.values["state"]["ready"] and res.values["state"]["error"] is None
    assert res.values["state"]["tris"] == data["mesh"]["triangles"]
    (tmp_path / "report.png").write_bytes(res.screenshot_png)
