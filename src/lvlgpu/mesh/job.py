"""The mesh step of ``lvlgpu run`` on a turntable scan set: mesh.ply, mesh.stl and mesh.json
beside cloud.ply (CONVENTIONS.md, "Meshes"), and the mesh for report.html's 3-D view."""

from __future__ import annotations

import logging
import time

log = logging.getLogger("lvlgpu.mesh")

#: triangles drawn in report.html's 3-D view at most (quadric decimation above)
REPORT_TRIANGLES = 150_000


def turntable_mesh(cloud, timings: dict):
    """The MeshResult of a turntable's cloud, or (None, why) where it cannot be made (the mesh
    extra missing, nothing standing on the table): a run's cloud and planes are still written.

    Returns:
        (MeshResult or None, a summary dict for summary.json's "mesh").
    """
    from lvlgpu.errors import InputError
    from lvlgpu.mesh import mesh_cloud

    t = time.perf_counter()
    try:
        from lvlgpu.mesh.reconstruct import scan_lines

        result = mesh_cloud(cloud.points, cloud.colors, lines=scan_lines(getattr(cloud, "extra", None) or {}))
    except InputError as exc:
        log.warning("no mesh: %s", exc)
        return None, {"error": str(exc)}
    timings["mesh_s"] = time.perf_counter() - t
    doc = result.to_json()
    return result, {"files": ["mesh.ply", "mesh.stl", "mesh.json"], "components": doc["components"],
                    "points_used": doc["points_used"], "points_dropped": doc["points_dropped"]}


def write_run_mesh(out_dir, result) -> None:
    """OUT/mesh.ply, OUT/mesh.stl and OUT/mesh.json."""
    from lvlgpu.mesh.write import write_mesh_outputs

    write_mesh_outputs(result, [out_dir / "mesh.ply", out_dir / "mesh.stl"])


def report_mesh(result, *, budget: int = REPORT_TRIANGLES):
    """(vertices, triangles, colors or None) for the report's view: the result's mesh, decimated
    to ``budget`` triangles where it has more (Open3D's quadric decimation)."""
    import numpy as np

    v, t, c = result.arrays()
    if len(t) <= budget:
        return v, t, c
    from lvlgpu.mesh.reconstruct import open3d

    o3d = open3d()
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t.astype(np.int32)))
    if c is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(c / 255.0)
    m = m.simplify_quadric_decimation(budget)
    cc = (np.asarray(m.vertex_colors) * 255).round().astype(np.uint8) if c is not None else None
    return np.asarray(m.vertices), np.asarray(m.triangles, np.int64), cc
