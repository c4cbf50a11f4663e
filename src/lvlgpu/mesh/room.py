"""A room cloud's mesh: its plane polygons (as planes.glb draws them) joined to a screened-Poisson
reconstruction of what is not planar (furniture, pipes, a column), trimmed to the data.

The planes are lvlgpu.planes.extract_planes's (the paper's defaults: qD 5 cm, > 1 m^2). A point
is the planes' when it lies within ``SLAB_SIGMAS`` times its plane's RMS (at least ``SLAB_MIN_M``)
of one plane and over that plane's polygon (rasterised at qD, grown by one cell); the others are
meshed piece by piece (connected cells of ``PIECE_CELL`` spacings), and the Poisson surface of each
is trimmed to the vertices within ``TRIM_SPACINGS`` point spacings of its points: a room's objects
are seen from one side, and a surface closed round the unseen side would be invented.
"""

from __future__ import annotations

import time

import numpy as np

from lvlgpu.mesh import geometry

SLAB_SIGMAS = 3.0
SLAB_MIN_M = 0.01
TRIM_SPACINGS = 3.0
MIN_REST_POINTS = 500


def plane_members(points: np.ndarray, planes, *, qd_m: float) -> np.ndarray:
    """(N,) bool: the points that lie on one of the planes' polygons (see the module)."""
    import cv2

    on = np.zeros(len(points), bool)
    for pl in planes.planes:
        n = np.asarray(pl.record["normal"], np.float64)
        d = float(pl.record["offset_m"])
        slab = max(SLAB_SIGMAS * float(pl.record.get("rms_m") or 0.0), SLAB_MIN_M)
        near = np.flatnonzero(np.abs(points @ n - d) <= slab)
        if len(near) == 0 or len(pl.triangles) == 0:
            continue
        u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        w = np.cross(n, u)
        tv = np.asarray(pl.vertices_m, np.float64)
        uv = np.column_stack([tv @ u, tv @ w])
        lo = uv.min(axis=0) - 2 * qd_m
        size = np.ceil((uv.max(axis=0) + 2 * qd_m - lo) / qd_m).astype(int) + 1
        if size.prod() > 5e7:  # a huge plane at a fine qD: coarser cells for the test
            qd_m *= float(np.sqrt(size.prod() / 5e7))
            size = np.ceil((uv.max(axis=0) + 2 * qd_m - lo) / qd_m).astype(int) + 1
        mask = np.zeros((int(size[1]), int(size[0])), np.uint8)
        px = np.round((uv - lo) / qd_m * 4).astype(np.int32)  # 2 fractional bits
        cv2.fillPoly(mask, list(px[np.asarray(pl.triangles)]), 1, shift=2)
        mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
        q = points[near]
        ij = np.floor((np.column_stack([q @ u, q @ w]) - lo) / qd_m).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < size[0]) & (ij[:, 1] < size[1])
        hit = np.zeros(len(near), bool)
        hit[inside] = mask[ij[inside, 1], ij[inside, 0]] > 0
        on[near[hit]] = True
    return on


def mesh_room(p, c, *, spacing, settings, o3d, dropped, timings, info):
    """The room's MeshPieces: one "plane" per plane polygon, one "rest" per non-planar piece."""
    from lvlgpu.config import LevelSettings
    from lvlgpu.mesh.reconstruct import MeshPiece, PIECE_CELL, default_depth, pieces_of
    from lvlgpu.planes import extract_planes
    from lvlgpu.render.preview import plane_color

    t = time.perf_counter()
    level = LevelSettings()
    planes = extract_planes(p.astype(np.float32), c, settings=level)
    timings["planes_s"] = time.perf_counter() - t
    pieces = []
    for i, pl in enumerate(planes.planes):
        if len(pl.triangles):
            pieces.append(MeshPiece("plane", np.asarray(pl.vertices_m, np.float64),
                                    np.asarray(pl.triangles, np.int64),
                                    np.tile(np.array(plane_color(i), np.uint8), (len(pl.vertices_m), 1)),
                                    points=int(pl.record.get("points", 0))))
    t = time.perf_counter()
    on = plane_members(p, planes, qd_m=level.qd_m)
    rest_p, rest_c = p[~on], (None if c is None else c[~on])
    info.update(planes=len(planes.planes), plane_points=int(on.sum()), rest_points=int(len(rest_p)))
    depths = []
    lo, hi = np.percentile(p, [1, 99], axis=0)
    centre = (lo + hi) / 2  # where a room is seen from, near enough: its middle
    if len(rest_p) >= MIN_REST_POINTS:
        rest_spacing = _spacing(rest_p, o3d)
        lab = pieces_of(rest_p, PIECE_CELL * rest_spacing)
        counts = np.bincount(lab)
        small = counts < MIN_REST_POINTS
        dropped["stray"] += int(counts[small].sum())
        for k in np.flatnonzero(~small):
            m = lab == k
            piece, depth = _rest_piece(rest_p[m], None if rest_c is None else rest_c[m], rest_spacing,
                                       settings, o3d, default_depth, centre)
            depths.append(depth)
            if piece is not None:
                pieces.append(piece)
    else:
        dropped["stray"] += int(len(rest_p))
    info["depths"] = depths
    timings["rest_s"] = time.perf_counter() - t
    if not pieces:
        from lvlgpu.errors import InputError

        raise InputError("found no plane and nothing else to mesh", key="points")
    return pieces


def _spacing(p, o3d) -> float:
    from lvlgpu.mesh.reconstruct import point_spacing

    return point_spacing(p, o3d)


def _rest_piece(p, c, spacing, settings, o3d, default_depth, centre):
    """A non-planar piece's Poisson surface, trimmed to its points (open where unseen)."""
    from scipy.spatial import cKDTree

    from lvlgpu.mesh.reconstruct import MeshPiece, POISSON_SCALE

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    n = np.asarray(pc.normals)
    # a room's surfaces are seen from inside: normals towards the room's middle (the scanner's side)
    n = np.where((np.einsum("ij,ij->i", n, centre - p) < 0)[:, None], -n, n)
    pc.normals = o3d.utility.Vector3dVector(n)
    if c is not None:
        pc.colors = o3d.utility.Vector3dVector(c.astype(np.float64) / 255.0)
    extent = float((p.max(axis=0) - p.min(axis=0)).max())
    depth = settings.depth or default_depth(extent, spacing)
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, scale=POISSON_SCALE)
    v, tri = np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int64)
    if len(tri) == 0:
        return None, depth
    col = None
    if c is not None and mesh.has_vertex_colors():
        col = (np.asarray(mesh.vertex_colors) * 255).round().clip(0, 255).astype(np.uint8)
    dist, _ = cKDTree(p).query(v, k=1)
    near = dist <= TRIM_SPACINGS * max(spacing, extent * POISSON_SCALE / 2 ** depth)
    tri = tri[near[tri].all(axis=1)]
    v, tri, col = geometry._compact(v, tri, col)
    if len(tri) == 0:
        return None, depth
    return MeshPiece("rest", v, tri, col, points=len(p)), depth
