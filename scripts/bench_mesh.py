"""lvlgpu mesh: speed against plain Poisson, and the candidate libraries compared on the same clouds.

Two parts, one JSON (stdout, or --json FILE):

1. ``speed``: `mesh_cloud` on the cylinder, box and sphere on the table (--points, 0.1 mm noise,
   stray points) against Open3D's plain Poisson of the same points (its own recipe: PCA normals,
   orient_normals_consistent_tangent_plane, create_from_point_cloud_poisson at the depth whose
   cell matches ours over the whole cloud), both timed in the same run: the median of --repeats
   after a warm-up; the ratio is ours over plain.
2. ``libraries`` (--libraries): each object's points, with the same oriented normals, through
   Open3D's and pymeshlab's screened Poisson at the same depth: seconds, mesh-to-true-surface
   median and p95, volume over the true volume, closed (trimesh: watertight and consistently
   wound), pieces.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python scripts/bench_mesh.py --points 250000 --repeats 3 \
        --libraries --json docs/figures/mesh-bench.json
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time

import numpy as np


def _plain_poisson(o3d, pts, depth):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    pc.orient_normals_consistent_tangent_plane(10)
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth)
    return mesh


def speed(points: int, repeats: int) -> dict:
    from lvlgpu.mesh import mesh_cloud
    from lvlgpu.mesh.reconstruct import POISSON_SCALE, open3d
    from lvlgpu.mesh.shapes import default_objects, table_scene_cloud

    o3d = open3d()
    pts, cols, lab = table_scene_cloud(points, seed=7)
    mesh_cloud(pts[:20000], cols[:20000])  # warm-up: imports, first allocations
    ours, plain, result = [], [], None
    for _ in range(repeats):
        t = time.perf_counter()
        result = mesh_cloud(pts, cols)
        ours.append(time.perf_counter() - t)
    # plain Poisson at the same cell as our deepest object's, over the whole cloud's cube (1.1)
    objs = [p for p in result.pieces if p.kind == "object"]
    cell = min(float((p.vertices.max(0) - p.vertices.min(0)).max()) * POISSON_SCALE / 2 ** d
               for p, d in zip(objs, result.settings["depths"]))
    extent = float((pts.max(0) - pts.min(0)).max())
    depth_plain = int(math.ceil(math.log2(extent * 1.1 / cell)))
    for _ in range(repeats):
        t = time.perf_counter()
        _plain_poisson(o3d, pts, depth_plain)
        plain.append(time.perf_counter() - t)
    truth = default_objects()
    comps = []
    for p in objs:
        o = min(truth, key=lambda o: float(np.median(o.distance(p.vertices))))
        rec = p.record()
        comps.append({"shape": type(o).__name__, "closed": rec["closed"],
                      "volume_ratio": rec["volume_m3"] / o.volume if rec["volume_m3"] else None,
                      "vertex_distance_median_mm": float(np.median(o.distance(p.vertices)) * 1e3),
                      "vertex_distance_p95_mm": float(np.percentile(o.distance(p.vertices), 95) * 1e3)})
    return {"points": int(len(pts)), "ours_s": statistics.median(ours), "ours_runs_s": ours,
            "plain_poisson_s": statistics.median(plain), "plain_runs_s": plain,
            "ratio": statistics.median(ours) / statistics.median(plain),
            "plain_depth": depth_plain, "our_depths": result.settings["depths"],
            "timings_s": result.timings_s, "components": comps}


def libraries(points: int, depth: int) -> list[dict]:
    import trimesh

    from lvlgpu.mesh.reconstruct import open3d
    from lvlgpu.mesh.shapes import default_objects, table_scene_cloud

    o3d = open3d()
    pts, _, lab = table_scene_cloud(points, seed=7)
    rows = []
    for i, o in enumerate(default_objects()):
        p = pts[lab == i + 1]
        p = p[p[:, 2] > 0.0005]
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
        n = np.asarray(pc.normals)
        n = np.where((np.einsum("ij,ij->i", n, p - p.mean(0)) < 0)[:, None], -n, n)
        pc.normals = o3d.utility.Vector3dVector(n)
        for lib in ("open3d", "pymeshlab"):
            t = time.perf_counter()
            if lib == "open3d":
                m, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, scale=1.5)
                v, f = np.asarray(m.vertices), np.asarray(m.triangles)
            else:
                try:
                    import pymeshlab
                except ImportError:
                    continue
                ms = pymeshlab.MeshSet()
                ms.add_mesh(pymeshlab.Mesh(vertex_matrix=p, v_normals_matrix=n))
                ms.generate_surface_reconstruction_screened_poisson(depth=depth, scale=1.5, preclean=False,
                                                                   threads=os.cpu_count() or 1)
                m = ms.current_mesh()
                v, f = m.vertex_matrix(), m.face_matrix()
            dt = time.perf_counter() - t
            tm = trimesh.Trimesh(v, f, process=False)
            on, _ = trimesh.sample.sample_surface(tm, 40000, seed=1)
            d = o.distance(on)
            rows.append({"library": lib, "shape": type(o).__name__, "points": int(len(p)), "depth": depth,
                         "seconds": dt, "median_mm": float(np.median(d) * 1e3),
                         "p95_mm": float(np.percentile(d, 95) * 1e3),
                         "volume_ratio_open_bottom": float(tm.volume / o.volume),
                         "closed": bool(tm.is_watertight and tm.is_winding_consistent),
                         "pieces": len(tm.split(only_watertight=False))})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=250_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--libraries", action="store_true", help="also compare Open3D and pymeshlab")
    ap.add_argument("--no-speed", action="store_true", help="only the libraries' comparison")
    ap.add_argument("--library-points", type=int, default=100_000)
    ap.add_argument("--library-depth", type=int, default=8)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    out = {"machine": {"python": platform.python_version(), "platform": platform.platform(),
                       "cpus": os.cpu_count(), "load_1min": os.getloadavg()[0]}}
    if not args.no_speed:
        out["speed"] = speed(args.points, args.repeats)
    if args.libraries:
        out["libraries"] = libraries(args.library_points, args.library_depth)
    out["machine"]["load_1min_after"] = os.getloadavg()[0]
    from lvlgpu.bench.report import emit_json

    emit_json(out, args.json, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
