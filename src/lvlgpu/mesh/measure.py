"""How well a turntable object's mesh covers its own cloud (issue 32's "real frames" figures:
scripts/mesh_fabscan.py and tests/test_fabscan.py share it).

Two figures, both against the cloud's points above the table's cut (the object's, not the table's):
the share of those points within ``tol_m`` of the mesh (the mesh covers the data), and the median
distance of the mesh's vertices above the table plane to the nearest of them (the mesh invents no
surface; the flat cap closing the footprint has no data under it, so its vertices are left out).
"""

from __future__ import annotations

import numpy as np


def cloud_fit(vertices, triangles, points, *, table_cut_m: float, table_z_m: float, o3d=None,
              tol_m: float = 0.001) -> dict:
    """The mesh against the object's cloud.

    Args:
        vertices: (V, 3) float metres, the mesh.
        triangles: (T, 3) int.
        points: (N, 3) float metres, the whole cloud (the table's points are left out here).
        table_cut_m: the height below which a point is the table's (MeshResult.settings["table_cut_m"]).
        table_z_m: the table plane (settings["table_z_m"]); vertices within 0.1 mm of it are the cap's.
        o3d: the Open3D module (its raycasting scene gives the point-to-triangle distances).
        tol_m: the distance counted as "on the mesh".

    Returns:
        {"cloud_points": int, "cloud_within_1mm": share in [0, 1], "vertex_to_cloud_median_mm": float}
        ("within_1mm" names the default ``tol_m``).
    """
    from scipy.spatial import cKDTree

    if o3d is None:
        from lvlgpu.mesh.reconstruct import open3d

        o3d = open3d()
    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles, np.int64)
    p = np.asarray(points, np.float64)
    p = p[p[:, 2] > table_cut_m]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(tri.astype(np.uint32)))
    d_points = scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
    above = v[:, 2] > table_z_m + 1e-4
    d_vertices, _ = cKDTree(p).query(v[above])
    return {"cloud_points": int(len(p)), "cloud_within_1mm": float(np.mean(d_points <= tol_m)),
            "vertex_to_cloud_median_mm": float(np.median(d_vertices) * 1e3)}
