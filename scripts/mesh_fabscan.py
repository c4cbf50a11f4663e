"""The FabScan Pi bust's mesh against its own cloud (issue 32's "real frames" figures).

Needs the bust's merged cloud, both lasers in one table frame: `lvlgpu cloud` of the two sorted
scans with --refine-axis (issue 30's FabScan support; tests/test_fabscan.py shows the steps). Writes
JSON: the components (closed?), the share of the bust's cloud points (above the table's cut) within
1 mm of the mesh, and the median distance of the mesh's vertices above the table to the cloud (the
cap closing the footprint has no data under it, so it is left out).

    .venv/bin/python scripts/mesh_fabscan.py bust.ply [--depth N] [--json FILE]
"""

from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cloud")
    ap.add_argument("--depth", type=int, default=None)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.mesh import MeshSettings, mesh_cloud
    from lvlgpu.mesh import geometry
    from lvlgpu.mesh.measure import cloud_fit
    from lvlgpu.mesh.reconstruct import open3d, scan_lines

    o3d = open3d()
    cloud = read_cloud(args.cloud)
    t = time.perf_counter()
    result = mesh_cloud(cloud.points, cloud.colors, settings=MeshSettings(depth=args.depth),
                        lines=scan_lines(cloud.extra))
    seconds = time.perf_counter() - t
    v, tri, _ = result.arrays()
    fit = cloud_fit(v, tri, cloud.points, table_cut_m=result.settings["table_cut_m"],
                    table_z_m=result.settings["table_z_m"], o3d=o3d)
    out = {"cloud": args.cloud, "points": int(len(cloud.points)), "seconds": seconds,
           "depths": result.settings["depths"], "spacing_m": result.settings["spacing_m"],
           "components": [{"closed": geometry.is_closed(pc.triangles), "points": pc.points,
                           "volume_m3": geometry.volume(pc.vertices, pc.triangles)} for pc in result.pieces],
           "cloud_within_1mm": fit["cloud_within_1mm"],
           "vertex_to_cloud_median_mm": fit["vertex_to_cloud_median_mm"],
           "points_dropped_by": result.points_dropped}
    from lvlgpu.bench.report import emit_json

    emit_json(out, args.json, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
