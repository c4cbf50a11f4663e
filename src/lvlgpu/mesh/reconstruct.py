"""A cloud to closed meshes: cleaning, the table, one screened-Poisson surface per object.

The surface reconstruction is Open3D's screened Poisson (``lvlgpu[mesh]``, imported here only when
a mesh is made; docs/mesh.md says why Open3D and not pymeshlab). The steps around it are ours:

1. Cleaning: points not finite, and stray points (fewer than ``STRAY_NEIGHBOURS`` neighbours
   within ``STRAY_RADIUS`` point spacings, or in a piece of the cloud under ``MIN_PIECE`` of its
   points) are dropped and counted.
2. The table (a turntable cloud): the points within ``TABLE_SIGMAS`` of the table top's noise of
   its height are the table; what stands above falls into objects, the connected pieces of an
   occupancy grid of cells of ``PIECE_CELL`` spacings.
3. Each object: normals (PCA of the nearest points), oriented away from the object's centroid;
   its lowest band is mirrored under the table plane and a bottom laid across its footprint, so
   that the Poisson surface crosses the table plane upright; the surface is then cut on the plane
   and the cut closed with a flat cap (lvlgpu.mesh.geometry.cut_and_cap). Of what Poisson gives,
   the largest piece is kept: the surface of the data, not the bubbles of its octree's corners.
"""

from __future__ import annotations

import math
import logging
from dataclasses import asdict, dataclass, field

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.mesh import geometry

log = logging.getLogger("lvlgpu.mesh")

MESH_HINT = "meshing needs Open3D: pip install 'lvlgpu[mesh]'"
STRAY_RADIUS = 4.0        # spacings: the neighbourhood of the stray test
STRAY_NEIGHBOURS = 6      # fewer neighbours than this within it: a stray point
MIN_PIECE = 0.01          # share of the points: a smaller piece is stray (a speck, a clip, a reflection)
MIN_PIECE_POINTS = 200    # a piece of fewer points is no object to print
PIECE_CELL = 4.0          # spacings: the occupancy cell that splits the objects apart
TABLE_SIGMAS = 5.0        # the table's points lie within this many sigmas of its height
TABLE_MIN_M = 0.0005      # ... and never closer than this
VOXEL_SPACINGS = 2.0      # the default Poisson cell, in point spacings
POISSON_SCALE = 1.5       # the octree's cube over the object's box: room for the surface to close
DEPTH_RANGE = (5, 10)
TURNTABLE_MAX_M = 1.0     # a cloud whose box fits in this is a turntable's (else a room's)
MAX_POINTS = 1_000_000    # more are subsampled (memory and time bounded: docs/mesh.md)


@dataclass(frozen=True)
class MeshSettings:
    """How a cloud becomes meshes.

    Attributes:
        depth: Poisson octree depth; None: from the point spacing (a cell of ``VOXEL_SPACINGS``
            spacings over each object's box).
        keep_table: mesh the table too (a closed slab under the objects).
        scene: "turntable", "room" or "auto" (a turntable when the cloud fits in
            ``TURNTABLE_MAX_M``).
        max_points: clouds above this are subsampled evenly first (memory bound).
        seed: the subsampling's seed.
    """

    depth: int | None = None
    keep_table: bool = False
    scene: str = "auto"
    max_points: int = MAX_POINTS
    seed: int = 0

    def __post_init__(self):
        if self.depth is not None and not DEPTH_RANGE[0] <= self.depth <= 12:
            raise InputError(f"must be in {DEPTH_RANGE[0]}..12, got {self.depth}", key="--depth")
        if self.scene not in ("auto", "turntable", "room"):
            raise InputError(f"must be auto, turntable or room, got {self.scene!r}", key="--scene")
        if self.max_points < 1000:
            raise InputError(f"must be >= 1000, got {self.max_points}", key="max_points")


@dataclass
class MeshPiece:
    """One closed surface (or, for a room, one plane or the rest).

    Attributes:
        kind: "object", "table", "plane" or "rest".
        vertices: (V, 3) float64 metres.
        triangles: (T, 3) int64, outward normals.
        colors: (V, 3) uint8 or None.
        points: the cloud points it was made from.
    """

    kind: str
    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray | None = None
    points: int = 0

    def record(self) -> dict:
        """OUT.json's component: volume, area, box, closed."""
        closed = geometry.is_closed(self.triangles)
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        return {"kind": self.kind, "volume_m3": geometry.volume(self.vertices, self.triangles) if closed else None,
                "area_m2": geometry.area(self.vertices, self.triangles),
                "bbox_m": [[float(x) for x in lo], [float(x) for x in hi]], "closed": closed,
                "vertices": int(len(self.vertices)), "triangles": int(len(self.triangles)),
                "points": int(self.points)}


@dataclass
class MeshResult:
    """The meshes of a cloud and what was counted on the way."""

    pieces: list[MeshPiece]
    scene: str
    points_used: int
    points_dropped: dict
    settings: dict
    timings_s: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        """OUT.json (CONVENTIONS.md, "Meshes")."""
        return {"components": [p.record() for p in self.pieces], "scene": self.scene,
                "points_used": int(self.points_used),
                "points_dropped": int(sum(self.points_dropped.values())),
                "points_dropped_by": {k: int(v) for k, v in self.points_dropped.items()},
                "settings": self.settings, "timings_s": {k: round(v, 4) for k, v in self.timings_s.items()}}

    def arrays(self):
        """All pieces as one mesh: (vertices, triangles, colors or None)."""
        return join_pieces(self.pieces)


def join_pieces(pieces):
    """(V, 3) float64, (T, 3) int64, (V, 3) uint8 or None (grey where a piece has none)."""
    if not pieces:
        return np.empty((0, 3)), np.empty((0, 3), np.int64), None
    vs, ts, cs, base = [], [], [], 0
    coloured = any(p.colors is not None for p in pieces)
    for p in pieces:
        vs.append(p.vertices)
        ts.append(p.triangles + base)
        base += len(p.vertices)
        if coloured:
            cs.append(p.colors if p.colors is not None else np.full((len(p.vertices), 3), 160, np.uint8))
    return np.concatenate(vs), np.concatenate(ts), (np.concatenate(cs) if coloured else None)


def scan_lines(extra: dict):
    """(N,) int64 scan line of each point from a cloud's ``frame`` (and ``scan``) columns, or None."""
    frame = extra.get("frame")
    if frame is None or np.ndim(frame) != 1:
        return None
    lines = np.asarray(frame, np.int64)
    scan = extra.get("scan")
    if scan is not None and np.shape(scan) == lines.shape:
        lines = lines + np.asarray(scan, np.int64) * (int(lines.max(initial=0)) + 1)
    return lines


def open3d():
    """The Open3D module, or InputError with the extra to install."""
    try:
        import open3d as o3d
    except ImportError as exc:  # also a missing system library (libusb-1.0 for open3d-cpu)
        raise InputError(f"{MESH_HINT} ({exc})", key="mesh") from None
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def mesh_cloud(points, colors=None, *, settings: MeshSettings | None = None, lines=None) -> MeshResult:
    """Closed meshes of a cloud's objects (or, for a room, its planes and the rest).

    Args:
        points: (N, 3) float metres. Non-finite rows are dropped and counted.
        colors: optional (N, 3) uint8 RGB.
        settings: MeshSettings (defaults: depth from the spacing, the table left out).
        lines: optional (N,) int, the scan line (frame) of each point. A laser scanner's points
            are dense along its lines and sparse across them; with ``lines`` the default detail
            comes from both spacings (:func:`point_spacing`), not from the dense one alone.

    Returns:
        MeshResult.

    Raises:
        InputError: no finite point, too few points, or nothing standing on the table.
    """
    import time

    settings = settings or MeshSettings()
    t0 = time.perf_counter()
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"must be (N, 3), got {p.shape}", key="points")
    c = None if colors is None else np.asarray(colors, np.uint8).reshape(-1, 3)
    if c is not None and len(c) != len(p):
        raise InputError(f"must have one row per point ({len(p)}), got {len(c)}", key="colors")
    ln = None if lines is None else np.asarray(lines).reshape(-1)
    if ln is not None and len(ln) != len(p):
        raise InputError(f"must have one entry per point ({len(p)}), got {len(ln)}", key="lines")
    dropped = {"nonfinite": 0, "subsampled": 0, "stray": 0, "table": 0}
    ok = np.isfinite(p).all(axis=1)
    if not ok.all():
        dropped["nonfinite"] = int(len(p) - ok.sum())
        p, c = p[ok], (None if c is None else c[ok])
        ln = None if ln is None else ln[ok]
    if len(p) < 100:
        raise InputError(f"too few points to mesh ({len(p)} finite, at least 100)", key="points")
    if len(p) > settings.max_points:
        keep = np.sort(np.random.default_rng(settings.seed).choice(len(p), settings.max_points, replace=False))
        dropped["subsampled"] = int(len(p) - len(keep))
        p, c = p[keep], (None if c is None else c[keep])
        ln = None if ln is None else ln[keep]
    p = p.astype(np.float64)
    scene = settings.scene
    if scene == "auto":
        lo, hi = np.percentile(p, [0.5, 99.5], axis=0)
        scene = "turntable" if float((hi - lo).max()) <= TURNTABLE_MAX_M else "room"
    o3d = open3d()
    timings = {}
    t = time.perf_counter()
    spacing = point_spacing(p, o3d, lines=ln)
    timings["spacing_s"] = time.perf_counter() - t
    info = {"spacing_m": spacing}
    if scene == "turntable":
        pieces = _turntable(p, c, spacing, settings, o3d, dropped, timings, info)
    else:
        from lvlgpu.mesh.room import mesh_room

        t = time.perf_counter()
        keep = not_stray(p, spacing, o3d)
        dropped["stray"] = int(len(p) - keep.sum())
        p, c = p[keep], (None if c is None else c[keep])
        timings["clean_s"] = time.perf_counter() - t
        pieces = mesh_room(p, c, spacing=spacing, settings=settings, o3d=o3d, dropped=dropped,
                           timings=timings, info=info)
    timings["total_s"] = time.perf_counter() - t0
    used = int(sum(pc.points for pc in pieces))
    return MeshResult(pieces, scene, used, dropped, {**asdict(settings), **info}, timings)


def point_spacing(p: np.ndarray, o3d, *, lines=None) -> float:
    """The point spacing, metres: the median distance to the nearest other point (on up to 200 k
    points). With ``lines`` (N,) (each point's scan line), the geometric mean of that and the
    median distance to the nearest point of another line: a scanner's points lie 0.2 mm apart
    along its stripe and 2.5 mm across (FabScan's bust), and the surface's density is their
    product's."""
    sub = p if len(p) <= 200_000 else p[np.random.default_rng(1).choice(len(p), 200_000, replace=False)]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sub))
    d = np.asarray(pc.compute_nearest_neighbor_distance())
    d = d[d > 0]
    if len(d) == 0:
        raise InputError("every point is at the same place", key="points")
    # a subsample's spacing is wider: scale back to the full density (surface: sqrt of the ratio)
    along = float(np.median(d) * math.sqrt(len(sub) / len(p)))
    if lines is None or len(np.unique(lines[: min(len(lines), 100_000)])) < 2:
        return along
    from scipy.spatial import cKDTree

    q = np.random.default_rng(2).choice(len(p), min(len(p), 20_000), replace=False)
    dist, idx = cKDTree(p).query(p[q], k=48)
    other = lines[idx] != lines[q][:, None]
    has = other.any(axis=1)
    if not has.any():
        return along
    first = np.argmax(other, axis=1)
    across = float(np.median(dist[np.arange(len(q)), first][has]))
    return max(along, math.sqrt(along * across))


def not_stray(p: np.ndarray, spacing: float, o3d) -> np.ndarray:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    _, idx = pc.remove_radius_outlier(nb_points=STRAY_NEIGHBOURS, radius=STRAY_RADIUS * spacing)
    keep = np.zeros(len(p), bool)
    keep[np.asarray(idx, np.int64)] = True
    return keep


def pieces_of(p: np.ndarray, cell: float) -> np.ndarray:
    """(N,) int32 label of each point's connected piece (26-connected occupancy cells of ``cell``
    metres), 0 the largest; pieces numbered by size."""
    from scipy import ndimage

    lo = p.min(axis=0)
    ijk = np.floor((p - lo) / cell).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    if np.prod(dims.astype(np.float64)) > 4e8:  # coarser cells rather than gigabytes of grid
        return pieces_of(p, cell * 2)
    grid = np.zeros(tuple(dims), bool)
    grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    lab, n = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    pl = lab[ijk[:, 0], ijk[:, 1], ijk[:, 2]] - 1
    counts = np.bincount(pl, minlength=n)
    order = np.argsort(-counts, kind="stable")
    rank = np.empty(n, np.int32)
    rank[order] = np.arange(n, dtype=np.int32)
    return rank[pl]


def table_height(p: np.ndarray) -> tuple[float, float]:
    """(z0, sigma): the table top's height and noise, from the points within 3 mm of z = 0."""
    z = p[np.abs(p[:, 2]) < 0.003, 2]
    if len(z) < 30:
        return 0.0, 0.0
    # the peak of the heights (the objects' feet above it would pull a median up)
    hist, edges = np.histogram(z, bins=120, range=(-0.003, 0.003))
    hist = np.convolve(hist, np.ones(5) / 5, mode="same")
    peak = 0.5 * (edges[np.argmax(hist)] + edges[np.argmax(hist) + 1])
    z0 = float(np.median(z[np.abs(z - peak) < 0.0003]))
    near = z[np.abs(z - z0) < 0.001]
    sigma = float(1.4826 * np.median(np.abs(near - np.median(near)))) if len(near) else 0.0
    return z0, sigma


def _turntable(p, c, spacing, settings, o3d, dropped, timings, info):
    import time

    t = time.perf_counter()
    z0, sigma = table_height(p)
    z_tab = z0 + max(TABLE_SIGMAS * sigma, TABLE_MIN_M)
    table = p[:, 2] <= z_tab
    info.update(table_z_m=z0, table_sigma_m=sigma, table_cut_m=z_tab)
    obj_p, obj_c = p[~table], (None if c is None else c[~table])
    tab_p, tab_c = p[table], (None if c is None else c[table])
    if not settings.keep_table:
        dropped["table"] = int(table.sum())
    # strays among the objects' points (the table's own, sparser, are the table's)
    keep = not_stray(obj_p, spacing, o3d) if len(obj_p) else np.zeros(0, bool)
    dropped["stray"] = int(len(obj_p) - keep.sum())
    obj_p, obj_c = obj_p[keep], (None if obj_c is None else obj_c[keep])
    if len(obj_p) < MIN_PIECE_POINTS:
        raise InputError(f"nothing stands on the table: {len(obj_p)} points above it "
                         f"(z > {z_tab * 1000:.2f} mm)", key="points")
    lab = pieces_of(obj_p, PIECE_CELL * spacing)
    counts = np.bincount(lab)
    min_n = max(MIN_PIECE_POINTS, MIN_PIECE * len(obj_p))
    big = np.flatnonzero(counts >= min_n)
    dropped["stray"] += int(counts[counts < min_n].sum())
    timings["split_s"] = time.perf_counter() - t
    pieces = []
    t = time.perf_counter()
    depths = []
    for k in big:
        m = lab == k
        piece, depth, n_flat = _object(obj_p[m], None if obj_c is None else obj_c[m], z0=z0, z_tab=z_tab,
                                       spacing=spacing, settings=settings, o3d=o3d)
        dropped["table"] += n_flat
        if piece is not None:
            pieces.append(piece)
            depths.append(depth)
    timings["objects_s"] = time.perf_counter() - t
    info["depths"] = depths
    if not pieces:
        raise InputError("no object could be meshed", key="points")
    if settings.keep_table and len(tab_p) >= MIN_PIECE_POINTS:
        pieces.append(_table_slab(tab_p, tab_c, z0=z0, spacing=spacing))
    return pieces


def _object(p, c, *, z0, z_tab, spacing, settings, o3d):
    """One object's closed mesh: (MeshPiece or None where Poisson gave nothing, depth, the
    table's points at its foot left out)."""
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    n = np.asarray(pc.normals)
    centre = p.mean(axis=0)
    # outward: away from the object's centroid (an object on a turntable is seen from all round)
    n = np.where((np.einsum("ij,ij->i", n, p - centre) < 0)[:, None], -n, n)
    # the base: the lowest band mirrored under the table plane, and a bottom across the footprint
    band = z_tab + 3.0 * spacing
    # the table's own noisy top just above the cut, at the object's foot (not the object's wall)
    flat = (p[:, 2] < band) & (np.abs(n[:, 2]) > 0.7)
    n_flat = int(flat.sum())
    if n_flat:
        p, n = p[~flat], n[~flat]
        c = None if c is None else c[~flat]
    low = p[:, 2] < band
    extra_p, extra_n = [], []
    if low.sum() >= 10:
        mp = p[low].copy()
        mp[:, 2] = 2 * z0 - mp[:, 2]
        mn = n[low].copy()
        mn[:, 2] = -mn[:, 2]
        # the outline from a taller band: the thin one holds too few points to close a ring
        # (the walls' points only: a noisy table's top above the cut would widen it into a skirt)
        foot = (p[:, 2] < z_tab + max(10.0 * spacing, 0.002)) & (np.abs(n[:, 2]) < 0.7)
        bottom = _footprint_points(p[foot, :2], cell=2.0 * spacing, z=2 * z0 - band)
        extra_p += [mp, bottom]
        extra_n += [mn, np.tile([0.0, 0.0, -1.0], (len(bottom), 1))]
    allp = np.concatenate([p] + extra_p)
    alln = np.concatenate([n] + extra_n)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(allp))
    pc.normals = o3d.utility.Vector3dVector(alln)
    if c is not None:
        cc = np.concatenate([c] + [_nearest_colors(p, c, e, o3d) for e in extra_p]) if extra_p else c
        pc.colors = o3d.utility.Vector3dVector(cc.astype(np.float64) / 255.0)
    extent = float((allp.max(axis=0) - allp.min(axis=0)).max())
    depth = settings.depth or default_depth(extent, spacing)
    v = tri = None
    # sheets that touch along a chain of edges (which cannot be unzipped) come and go with the
    # octree's grid: the same cell on a shifted grid first (a wider cube), then coarser cells;
    # sparse or one-sided data can carry the surface out of the cube, where it ends open: in a
    # cube twice as wide (one level deeper: the same cell). Each coarser level gets the same
    # three shifted grids and the wide cube (its cell twice as coarse) before the next is tried:
    # FabScan's bust closes at depth 7 only on these added grids, and depth 6 no longer
    # covers its data (85-90 % of its points within 1 mm, not 90 %)
    shifts = (POISSON_SCALE, 1.9, 1.7)
    tries = [(s, depth) for s in shifts] + [(2 * POISSON_SCALE, depth + (settings.depth is None))]
    if settings.depth is None:
        for d in range(depth - 1, max(DEPTH_RANGE[0], depth - 2) - 1, -1):
            tries += [(s, d) for s in shifts] + [(2 * POISSON_SCALE, d)]
    for scale, d in tries:
        mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=d, scale=scale)
        v, tri = np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int64)
        if len(tri) == 0:
            continue
        col = None
        if c is not None and mesh.has_vertex_colors():
            col = (np.asarray(mesh.vertex_colors) * 255).round().clip(0, 255).astype(np.uint8)
        keep = geometry.largest_components(tri, len(v))
        v, tri, col = geometry._compact(v, tri[keep], col)
        # marching cubes lets two sheets share an edge where they touch (a bust's ear): unzipped
        v, tri, col = geometry.split_nonmanifold_edges(v, tri, col)
        depth = d
        if not geometry.is_closed(tri):
            continue
        cut = _cut_closed(v, tri, col, z0=z0, spacing=spacing)
        if cut is not None:
            v, tri, col = cut
            # the cut's specks (closed slivers hanging at a vertex) are not the object
            v, tri, col = geometry._compact(v, tri[geometry.largest_edge_piece(tri)], col)
            break
    if tri is None or len(tri) == 0:
        return None, depth, n_flat
    return MeshPiece("object", v, tri, col, points=len(p)), depth, n_flat


def _cut_closed(v, tri, col, *, z0, spacing):
    """The closed mesh cut and capped on the table plane; where a cut's loop folds over itself
    (the cap cannot close it), the cut a little higher, at up to 2 spacings; None where none closes."""
    for lift in (0.0, 0.5, 1.0, 2.0):
        out = geometry.cut_and_cap(v, tri, col, z0=z0 + lift * spacing)
        if len(out[1]) and geometry.is_closed(out[1]):
            return out
    return None


def default_depth(extent_m: float, spacing_m: float) -> int:
    """The octree depth whose cell is about ``VOXEL_SPACINGS`` point spacings over a cube of
    ``POISSON_SCALE`` times the extent."""
    cells = extent_m * POISSON_SCALE / (VOXEL_SPACINGS * spacing_m)
    return int(np.clip(math.ceil(math.log2(max(cells, 2.0))), *DEPTH_RANGE))


def _footprint_points(xy: np.ndarray, *, cell: float, z: float, outline_cells: float = 3.0) -> np.ndarray:
    """Grid points (M, 3), ``cell`` apart, at height z over the filled outline of the 2-D points.

    The outline is drawn on a grid of ``outline_cells`` cells (at most 2 mm) and closed there by the smallest
    kernel that makes it hold most of its convex hull, so that the gaps of a wall's foot (a ring of
    points with holes in it) do not open it; its inside is filled: the floor of the object.
    """
    import cv2

    # at most 2 mm: a sparse cloud's coarse cells would widen the footprint into a skirt
    coarse = max(cell, min(cell * outline_cells, 0.002))
    lo = xy.min(axis=0) - 2 * coarse
    ij = np.floor((xy - lo) / coarse).astype(np.int64)
    w, h = ij.max(axis=0) + 3
    img = np.zeros((int(h), int(w)), np.uint8)
    img[ij[:, 1], ij[:, 0]] = 255
    hull = np.zeros_like(img)
    cv2.fillConvexPoly(hull, cv2.convexHull(np.column_stack([ij[:, 0], ij[:, 1]]).astype(np.int32)), 255)
    filled = hull
    for k in (3, 5, 9, 13, 17):  # the smallest closing whose outline holds most of the hull
        closed = cv2.morphologyEx(img, cv2.MORPH_CLOSE, np.ones((k, k), np.uint8))
        contours, _ = cv2.findContours(closed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        inside = np.zeros_like(img)
        cv2.drawContours(inside, contours, -1, 255, thickness=cv2.FILLED)
        if np.count_nonzero(inside) >= 0.7 * np.count_nonzero(hull):
            filled = inside
            break
    thinner = cv2.erode(filled, np.ones((3, 3), np.uint8))  # the closing's growth taken back
    filled = thinner if thinner.any() else filled
    # the fine grid over the coarse mask
    gx = np.arange(lo[0] + cell / 2, lo[0] + w * coarse, cell)
    gy = np.arange(lo[1] + cell / 2, lo[1] + h * coarse, cell)
    X, Y = np.meshgrid(gx, gy)
    ci = np.clip(((X - lo[0]) / coarse).astype(np.int64), 0, w - 1)
    cj = np.clip(((Y - lo[1]) / coarse).astype(np.int64), 0, h - 1)
    inside = filled[cj, ci] > 0
    return np.column_stack([X[inside], Y[inside], np.full(int(inside.sum()), z)])


def _nearest_colors(p, c, q, o3d) -> np.ndarray:
    """(M, 3) uint8: the colour of each query point's nearest cloud point."""
    if len(q) == 0:
        return np.empty((0, 3), np.uint8)
    from scipy.spatial import cKDTree

    _, idx = cKDTree(p).query(q, k=1)
    return c[idx]


def _table_slab(p, c, *, z0, spacing, thickness: float = 0.003) -> MeshPiece:
    """The table top as a closed slab: its outline at z0, extruded ``thickness`` down."""
    import cv2

    cell = 4.0 * spacing
    lo = p[:, :2].min(axis=0) - 2 * cell
    ij = np.floor((p[:, :2] - lo) / cell).astype(np.int64)
    w, h = ij.max(axis=0) + 3
    img = np.zeros((int(h), int(w)), np.uint8)
    img[ij[:, 1], ij[:, 0]] = 255
    img = cv2.morphologyEx(img, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    contours, _ = cv2.findContours(img, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    outline = max(contours, key=cv2.contourArea)
    outline = cv2.approxPolyDP(outline, 1.0, True).reshape(-1, 2).astype(np.float64)  # a cell's tolerance
    xy = lo + (outline + 0.5) * cell
    if geometry._signed_area(xy) < 0:
        xy = xy[::-1]
    m = len(xy)
    top = geometry.triangulate_polygon(xy, np.array([m]))
    p3 = np.column_stack([xy, np.zeros(m)])
    nz = np.cross(p3[top[:, 1]] - p3[top[:, 0]], p3[top[:, 2]] - p3[top[:, 0]])[:, 2]
    top = np.where((nz < 0)[:, None], top[:, ::-1], top)  # facing up
    v = np.concatenate([np.column_stack([xy, np.full(m, z0)]), np.column_stack([xy, np.full(m, z0 - thickness)])])
    i = np.arange(m)
    j = (i + 1) % m
    sides = np.concatenate([np.stack([i, i + m, j], 1), np.stack([j, i + m, j + m], 1)])
    tri = np.concatenate([top, top[:, ::-1] + m, sides])
    col = None
    if c is not None:
        col = np.tile(np.median(c, axis=0).astype(np.uint8), (len(v), 1))
    return MeshPiece("table", v, tri, col, points=len(p))
