"""Closed meshes of a cloud's objects, to print or measure: on a turntable cloud (the table frame,
z up the axis, the table top at z = 0) each object standing on the table is meshed on its own by
screened Poisson (Open3D: pip install 'lvlgpu[mesh]') and closed on the table plane across its
footprint; the table is left out. A room cloud gives its plane polygons joined to a reconstruction
of what is not planar. OUT.json beside OUT: each component's volume, area, box and closedness.

Examples:
  lvlgpu mesh scan/cloud.ply -o bust.stl
  lvlgpu mesh scan/cloud.ply -o objects.ply --depth 9 --keep-table
"""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger("lvlgpu.cli.mesh")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cloud", metavar="CLOUD", help="point cloud (.ply .pcd .xyz .txt .npy .las .laz .e57)")
    parser.add_argument("-o", "--out", metavar="OUT", required=True,
                        help="the mesh: .ply, .stl, .obj or .glb (OUT.json beside it: volumes, areas, boxes)")
    parser.add_argument("--depth", type=int, default=None, metavar="N",
                        help="Poisson octree depth, the detail (5..12; default: a cell of two point "
                             "spacings over each object)")
    parser.add_argument("--keep-table", action="store_true",
                        help="a turntable cloud: mesh the table top too (a closed slab under the objects)")
    parser.add_argument("--scene", choices=("auto", "turntable", "room"), default="auto",
                        help="turntable (the table frame) or room; auto: a turntable when the cloud "
                             "fits in a 1 m box")


def run(args) -> int:
    from pathlib import Path

    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.io.meshes import mesh_suffix
    from lvlgpu.mesh.reconstruct import MeshSettings, open3d, scan_lines
    from lvlgpu.mesh.write import write_mesh_outputs

    out = Path(args.out)
    mesh_suffix(out, key="--out")  # before any work: an unknown suffix is a usage error
    from lvlgpu.io.atomic import check_output_path

    check_output_path(out, flag="--out")
    settings = MeshSettings(depth=args.depth, keep_table=args.keep_table, scene=args.scene)
    open3d()  # the extra's absence said before the cloud is read
    cloud = read_cloud(args.cloud)
    from lvlgpu.mesh import mesh_cloud

    result = mesh_cloud(cloud.points, cloud.colors, settings=settings, lines=scan_lines(cloud.extra))
    result.points_dropped["nonfinite"] += cloud.skipped_nonfinite
    paths = write_mesh_outputs(result, [out])
    comps = result.to_json()["components"]
    log.info("%s: %d components (%d closed), %d points used, %d dropped, %.1f s -> %s", args.cloud, len(comps),
             sum(c["closed"] for c in comps), result.points_used, sum(result.points_dropped.values()),
             result.timings_s.get("total_s", 0.0), ", ".join(str(p) for p in paths))
    return 0

