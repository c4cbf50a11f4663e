"""Rasterise one level of a cloud: DIR/level.tiff (float32 depth), DIR/color.png (RGBA) and
DIR/level.json. The level is the slab AT - T/2 <= c < AT + T/2 of the scanning axis c of the
levelled points q = R(h, v) p (--rotation H V, degrees; default none), or, with --normal NX,NY,NZ,
of a level frame whose z is that normal: the levels of a plane at any angle (a wall of another
family, a ramp), c = n . p / |n|."""

from __future__ import annotations

import argparse
import logging

from lvlgpu.cli.common import add_backend_arguments

log = logging.getLogger("lvlgpu.cli.levels")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("cloud", metavar="CLOUD", help="point cloud (.ply .pcd .xyz .txt .npy .las .laz .e57)")
    parser.add_argument("-o", "--out", metavar="DIR", required=True, help="output folder (replaced atomically)")
    g = parser.add_mutually_exclusive_group(required=True)
    g.add_argument("--axis", choices=("x", "y", "z"), help="scanning axis")
    g.add_argument("--normal", metavar="NX,NY,NZ",
                   help="scan along this direction instead (any angle; the frame z = the normal, x horizontal, "
                        "is an R(h, v): level.json gives its rotation_deg)")
    parser.add_argument("--at", type=float, required=True, metavar="M", help="level centre, metres")
    parser.add_argument("--thickness", type=float, required=True, metavar="M", help="slab thickness, metres")
    parser.add_argument("--qd", type=float, required=True, metavar="M", help="cell size qD, metres")
    parser.add_argument("--rotation", type=float, nargs=2, metavar=("H", "V"), default=(0.0, 0.0),
                        help="levelling rotation R(h, v) = R_x(v) R_z(h) in degrees, applied first")
    add_backend_arguments(parser)
    from lvlgpu.cli.planes import add_stream_arguments

    add_stream_arguments(parser)


def run(args) -> int:
    import math

    from lvlgpu.errors import InputError
    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.io.level_images import write_level_image
    from lvlgpu.io.ply import read_ply_views
    from lvlgpu.levels import level_image

    for flag, value in (("--at", args.at), ("--thickness", args.thickness), ("--qd", args.qd)):
        if not math.isfinite(value):
            raise InputError(f"must be finite, got {value}", key=flag)
    for flag, value in (("--thickness", args.thickness), ("--qd", args.qd)):
        if value <= 0:
            raise InputError(f"must be positive, got {value}", key=flag)
    if not all(math.isfinite(a) for a in args.rotation):
        raise InputError("angles must be finite", key="--rotation")
    axis, rotation = args.axis, None
    if args.normal is not None:
        from lvlgpu.levels.frame import frame_of_normal

        if tuple(args.rotation) != (0.0, 0.0):
            raise InputError("give --normal or --rotation, not both", key="--normal")

        axis, rotation = "z", frame_of_normal(_parse_normal(args.normal))
    from lvlgpu.cli.planes import stream_client

    client, close = stream_client(args)
    if args.backend == "numpy":
        from lvlgpu.planes.stream import level_image_file

        # two passes over the file's chunks (on the cluster with --scheduler): the image of
        # level_image on the whole cloud, bit for bit, in memory bounded by a chunk and the image
        try:
            image = level_image_file(args.cloud, axis=axis, level_m=args.at, thickness_m=args.thickness,
                                     qd_m=args.qd, rotation_deg=tuple(args.rotation), rotation=rotation,
                                     chunk_points=args.chunk_points, client=client)
        finally:
            close()
    else:
        close()
        # a PLY's vertex block as views: level_image converts only the slab's points
        views = read_ply_views(args.cloud) if str(args.cloud).lower().endswith(".ply") else None
        if views is None:
            cloud = read_cloud(args.cloud)
            points, colors = cloud.points, cloud.colors
        else:
            points, colors, skipped = views.points, views.colors, views.nonfinite
            if skipped:  # read_cloud logs its own count
                log.info("%s: skipped %d non-finite points", args.cloud, skipped)
        image = level_image(points, colors, axis=axis, level_m=args.at,
                            thickness_m=args.thickness, qd_m=args.qd, rotation_deg=tuple(args.rotation),
                            rotation=rotation, backend=args.backend, device=args.device)
    if image.points == 0:
        along = args.axis if args.normal is None else args.normal
        raise InputError(f"no points in the level {args.at} +- {args.thickness / 2} m along {along}",
                         key="--at")
    write_level_image(args.out, image)
    log.info("%s: %dx%d px, %d points", args.out, image.width_px, image.height_px, image.points)
    return 0


def _parse_normal(text: str):
    """NX,NY,NZ to a unit vector (InputError naming --normal)."""
    import math

    from lvlgpu.cli.common import parse_numbers
    from lvlgpu.errors import InputError

    vals = parse_numbers(text, 3, key="--normal", form="NX,NY,NZ")
    norm = math.sqrt(sum(v * v for v in vals))
    if norm < 1e-12:
        raise InputError("must not be the zero vector", key="--normal")
    return [v / norm for v in vals]
