"""Pure kernels on triangle meshes: cut by the table plane and cap, measure, check closedness.

Every function takes and returns numpy arrays: vertices (V, 3) float64 metres, triangles (T, 3)
int64 with counter-clockwise winding seen from outside (outward normals), colours (V, 3) uint8 or
None. Nothing here imports the mesh library.
"""

from __future__ import annotations

import numpy as np

_ON_PLANE = 1e-12  # a vertex this close to the cutting plane counts as above it (no degenerate cut)


def cut_and_cap(vertices, triangles, colors=None, *, z0: float = 0.0):
    """Keep the part of a closed mesh at z >= z0 and close it with flat caps on the plane z = z0.

    The caps are the cut's loops, triangulated (earcut) with the loops' own vertices only, so
    every cut edge is shared by one side face and one cap face: a closed, consistently wound input
    gives a closed, consistently wound output. Caps face down (normal -z). A loop inside another
    (a ring-shaped footprint) is a hole of it.

    Args:
        vertices: (V, 3) float.
        triangles: (T, 3) int, outward normals.
        colors: optional (V, 3) uint8; cut vertices get the colour interpolated along their edge.
        z0: the plane's height, metres.

    Returns:
        (vertices (V', 3) float64, triangles (T', 3) int64, colors (V', 3) uint8 or None).
    """
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    h = v[:, 2] - z0
    h = np.where(np.abs(h) < _ON_PLANE, _ON_PLANE, h)
    up = h > 0
    n_up = up[t].sum(axis=1)
    keep = t[n_up == 3]
    mixed = t[(n_up == 1) | (n_up == 2)]
    mixed_up = up[mixed]
    if len(mixed) == 0:
        return _compact(v, keep, colors)
    # rotate each mixed triangle so that its odd vertex (the lone one above or below) comes first
    lone_up = mixed_up.sum(axis=1) == 1
    odd = np.where(lone_up, np.argmax(mixed_up, axis=1), np.argmin(mixed_up, axis=1))
    rows = np.arange(len(mixed))[:, None]
    r = mixed[rows, (odd[:, None] + np.arange(3)) % 3]
    a, b, c = r[:, 0], r[:, 1], r[:, 2]
    # one new vertex per cut edge, shared by the two triangles of the edge
    edges = np.concatenate([np.stack([a, b], 1), np.stack([c, a], 1)])
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    key = lo * (len(v) + 1) + hi
    uniq, inv = np.unique(key, return_inverse=True)
    e0, e1 = uniq // (len(v) + 1), uniq % (len(v) + 1)
    s = h[e0] / (h[e0] - h[e1])
    cut = v[e0] + s[:, None] * (v[e1] - v[e0])
    cut[:, 2] = z0
    base = len(v)
    ab, ca = base + inv[:len(a)], base + inv[len(a):]
    v2 = np.concatenate([v, cut])
    c2 = None
    if colors is not None:
        col = np.asarray(colors, np.float64)
        cc = col[e0] + s[:, None] * (col[e1] - col[e0])
        c2 = np.concatenate([col, cc]).round().clip(0, 255).astype(np.uint8)
    # the lone vertex above: one triangle (a, ab, ca); the lone one below: the quad ab, b, c, ca
    t_one = np.stack([a, ab, ca], 1)[lone_up]
    q = ~lone_up
    t_quad = np.concatenate([np.stack([ab, b, c], 1)[q], np.stack([ab, c, ca], 1)[q]])
    sides = np.concatenate([keep, t_one, t_quad])
    caps = _caps(v2, sides, base)
    return _compact(v2, np.concatenate([sides, caps]), c2)


def _caps(v: np.ndarray, tri: np.ndarray, first_cut: int) -> np.ndarray:
    """Cap triangles (normal -z) over the cut's boundary loops (vertices >= first_cut)."""
    d = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    d = d[(d[:, 0] >= first_cut) & (d[:, 1] >= first_cut)]
    if len(d) == 0:
        return np.empty((0, 3), np.int64)
    # a boundary edge has no reverse twin
    n = len(v) + 1
    fwd = d[:, 0] * n + d[:, 1]
    rev = d[:, 1] * n + d[:, 0]
    d = d[~np.isin(fwd, rev)]
    nxt = dict(zip(d[:, 0].tolist(), d[:, 1].tolist()))
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, i = [], start
        while i not in seen and i in nxt:
            seen.add(i)
            loop.append(i)
            i = nxt[i]
        if len(loop) >= 3 and i == start:
            loops.append(np.array(loop))
    xy = v[:, :2]
    areas = [_signed_area(xy[lp]) for lp in loops]
    outers = [k for k, a in enumerate(areas) if a > 0]
    holes = [k for k, a in enumerate(areas) if a <= 0]
    owner = {k: [] for k in outers}
    for k in holes:
        p = xy[loops[k][0]]
        inside = [o for o in outers if _inside(p, xy[loops[o]])]
        if inside:  # the smallest loop around it
            owner[min(inside, key=lambda o: areas[o])].append(k)
    out = []
    for o in outers:
        rings = [loops[o]] + [loops[k] for k in owner[o]]
        idx = np.concatenate(rings)
        ends = np.cumsum([len(rg) for rg in rings]).astype(np.uint32)
        tri_c = idx[triangulate_polygon(xy[idx], ends)]
        p = v[tri_c]
        nz = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])[:, 2]
        tri_c = np.where((nz > 0)[:, None], tri_c[:, ::-1], tri_c)  # facing down
        out.append(tri_c)
    return np.concatenate(out) if out else np.empty((0, 3), np.int64)


def triangulate_polygon(xy: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(K, 3) indices into ``xy`` (M, 2) triangulating the polygon whose rings (the outer first,
    then its holes) end at ``ends``, with its own vertices only: earcut, and where earcut leaves out
    a triangle or two (it does where a long ring runs nearly straight) GEOS's constrained Delaunay
    triangulation (shapely, where installed)."""
    import mapbox_earcut

    ends = np.asarray(ends, np.uint32)
    local = mapbox_earcut.triangulate_float64(np.asarray(xy, np.float64), ends).reshape(-1, 3).astype(np.int64)
    if len(local) != len(xy) + 2 * (len(ends) - 1) - 2:
        local = _cdt(np.asarray(xy, np.float64), ends, local)
    return local


def _cdt(xy: np.ndarray, ends: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """(K, 3) indices into ``xy`` of a constrained Delaunay triangulation of the polygon whose
    rings end at ``ends`` (the outer first), or ``fallback`` where shapely is missing or the
    triangulation needs points of its own."""
    try:
        import shapely
    except ImportError:
        return fallback
    starts = np.concatenate([[0], ends[:-1]]).astype(int)
    rings = [xy[a:b] for a, b in zip(starts, ends.astype(int))]
    tris = shapely.constrained_delaunay_triangles(shapely.Polygon(rings[0], rings[1:]))
    coords = shapely.get_coordinates(shapely.get_exterior_ring(shapely.get_parts(tris)))
    coords = coords.reshape(-1, 4, 2)[:, :3]
    lookup = {(float(x), float(y)): i for i, (x, y) in enumerate(xy.tolist())}
    try:
        return np.array([[lookup[(float(x), float(y))] for x, y in tri] for tri in coords.tolist()],
                        np.int64).reshape(-1, 3)
    except KeyError:  # a Steiner point: not ours to add
        return fallback


def _signed_area(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _inside(p: np.ndarray, poly: np.ndarray) -> bool:
    """Even-odd ray casting: is the 2-D point inside the polygon (M, 2)?"""
    x, y = poly[:, 0], poly[:, 1]
    x2, y2 = np.roll(x, -1), np.roll(y, -1)
    crosses = (y > p[1]) != (y2 > p[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = x + (p[1] - y) * (x2 - x) / (y2 - y)
    return bool(np.count_nonzero(crosses & (xs > p[0])) % 2)


def _compact(v, t, c):
    """Drop unreferenced vertices and degenerate triangles (two equal indices)."""
    t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])]
    used = np.zeros(len(v), bool)
    used[t.ravel()] = True
    remap = np.cumsum(used) - 1
    return (np.asarray(v, np.float64)[used], remap[t].astype(np.int64),
            None if c is None else np.asarray(c, np.uint8)[used])


def volume(vertices, triangles) -> float:
    """Enclosed volume, m^3 (the divergence theorem: signed tetrahedra from the origin)."""
    p = np.asarray(vertices, np.float64)[np.asarray(triangles)]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def area(vertices, triangles) -> float:
    """Surface area, m^2."""
    p = np.asarray(vertices, np.float64)[np.asarray(triangles)]
    return float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())


def is_closed(triangles) -> bool:
    """Every edge shared by exactly two faces, which run it in opposite directions (a closed,
    consistently wound surface)."""
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(t) == 0:
        return False
    d = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    n = int(t.max()) + 1
    fwd = d[:, 0] * n + d[:, 1]
    u, counts = np.unique(fwd, return_counts=True)
    if (counts != 1).any():  # a directed edge twice: inconsistent winding or a non-manifold edge
        return False
    rev = d[:, 1] * n + d[:, 0]
    return bool(np.isin(rev, u, assume_unique=False).all())


def split_nonmanifold_edges(vertices, triangles, colors=None, *, nudge_m: float = 2e-6, rounds: int = 8):
    """Unzip the edges that four (or more) faces share (see :func:`_split_once`), round after
    round while some are left and fewer each time (a chain of them frees one more end a round)."""
    v, t, c = vertices, triangles, colors
    left = None
    for _ in range(rounds):
        v, t, c, bad = _split_once(v, t, c, nudge_m=nudge_m)
        if bad == 0 or (left is not None and bad >= left):
            break
        left = bad
    return np.asarray(v, np.float64), np.asarray(t, np.int64), c


def _split_once(vertices, triangles, colors=None, *, nudge_m: float = 2e-6):
    """Unzip the edges that four (or more) faces share: where two sheets of a marching-cubes
    surface touch along an edge, each vertex of such an edge gets one copy per fan of faces round
    it (the fans joined across manifold edges only), so each sheet keeps its own edge.

    Every copy is moved ``nudge_m`` towards its fan's centre, so that a format without shared
    vertices (STL), read back and merged by position, does not join the sheets again.

    Returns:
        (vertices, triangles, colors) with every edge shared by at most two faces (where the
        input was consistently wound, by two of opposite directions).
    """
    v = np.array(vertices, np.float64)
    t = np.array(triangles, np.int64)
    c = None if colors is None else np.asarray(colors, np.uint8)
    n = len(v) + 1
    und = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    key = und[:, 0] * n + und[:, 1]
    uk, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    bad = cnt[inv] > 2
    if not bad.any():
        return v, t, c, 0
    bad_keys = set(uk[cnt > 2].tolist())
    touched = set(np.unique(und[bad]).tolist())
    faces_of: dict[int, list[int]] = {}
    for f in np.flatnonzero(np.isin(t, list(touched)).any(axis=1)).tolist():
        for x in t[f].tolist():
            if x in touched:
                faces_of.setdefault(x, []).append(f)
    orig, t0 = v.copy(), t.copy()  # the fans and centres are the input's

    def fans_at(x, fs, pairs_of):
        """The faces round x in groups joined across x's manifold edges and the given pairs of
        the faces on its non-manifold ones."""
        parent = {f: f for f in fs}

        def find(a):
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        by_other: dict[int, list[int]] = {}
        for f in fs:
            for y in t0[f].tolist():
                if y != x:
                    by_other.setdefault(y, []).append(f)
        for y, group in by_other.items():
            k = min(x, y) * n + max(x, y)
            if k not in bad_keys:
                if len(group) == 2:
                    parent[find(group[0])] = find(group[1])
            else:
                for f, g in pairs_of.get(k, []):
                    parent[find(f)] = find(g)
        groups: dict[int, list[int]] = {}
        for f in fs:
            groups.setdefault(find(f), []).append(f)
        return list(groups.values()), by_other

    # each non-manifold edge's faces in pairs, one pair per sheet: the sheets round its first
    # end (two faces of the edge in each), else round the edge by the solid wedges between them
    pairs_of: dict[int, list[tuple[int, int]]] = {}
    for k in sorted(bad_keys):
        x, y = k // n, k % n
        groups, by_other = fans_at(x, faces_of[x], {})
        on_edge = set(by_other.get(y, []))
        pairs = [tuple(sorted(set(g) & on_edge)) for g in groups if len(set(g) & on_edge) == 2]
        if 2 * len(pairs) != len(on_edge):
            pairs = _sheet_pairs(orig, t0, x, y, sorted(on_edge))
        pairs_of[k] = pairs
    extra_v, extra_c = [], []
    nv = len(v)
    for x, fs in faces_of.items():
        fans, _ = fans_at(x, fs, pairs_of)
        if len(fans) < 2:
            continue
        for i, fan in enumerate(fans):
            step = orig[t0[fan]].reshape(-1, 3).mean(axis=0) - orig[x]
            norm = np.linalg.norm(step)
            pos = orig[x] + (step / norm * nudge_m if norm > 0 else 0.0)
            if i == 0:  # the first fan keeps x
                v[x] = pos
                continue
            extra_v.append(pos)
            if c is not None:
                extra_c.append(c[x])
            for f in fan:
                t[f][t[f] == x] = nv
            nv += 1
    if extra_v:
        v = np.concatenate([v, np.asarray(extra_v)])
        if c is not None:
            c = np.concatenate([c, np.asarray(extra_c, np.uint8)])
    return v, t, c, len(bad_keys)


def _sheet_pairs(v, t, x, y, faces):
    """Pairs of the faces on a non-manifold edge (x, y) that bound the same solid: round the edge,
    the wedge between two neighbouring faces is inside a solid where the first face's outward
    normal points away from it."""
    o, axis = v[x], v[y] - v[x]
    axis = axis / (np.linalg.norm(axis) or 1.0)
    e1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    angles, sides = [], []
    for f in faces:
        w = [k for k in t[f].tolist() if k != x and k != y]
        if not w:
            return []
        r = v[w[0]] - o
        theta = np.arctan2(r @ e2, r @ e1)
        p = v[t[f]]
        nrm = np.cross(p[1] - p[0], p[2] - p[0])
        tang = np.array([-np.sin(theta), np.cos(theta)])  # the direction of increasing angle
        angles.append(theta)
        sides.append(float(np.array([nrm @ e1, nrm @ e2]) @ tang))
    order = np.argsort(angles)
    pairs = []
    m = len(order)
    for i in range(m):
        a, b = order[i], order[(i + 1) % m]
        if sides[a] < 0:  # a's outside lies towards decreasing angle: the wedge a -> b is solid
            pairs.append((faces[a], faces[b]))
    return pairs


def largest_components(triangles, n_vertices: int, *, keep: int = 1) -> np.ndarray:
    """(T,) bool: the faces of the ``keep`` largest edge-connected pieces (by face count)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(t) == 0:
        return np.zeros(0, bool)
    rows = np.concatenate([t[:, 0], t[:, 1], t[:, 2]])
    cols = np.concatenate([t[:, 1], t[:, 2], t[:, 0]])
    g = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    _, lab = connected_components(g, directed=False)
    face_lab = lab[t[:, 0]]
    counts = np.bincount(face_lab)
    best = np.argsort(counts)[::-1][:keep]
    return np.isin(face_lab, best)


def largest_edge_piece(triangles) -> np.ndarray:
    """(T,) bool: the faces of the largest piece (by face count) whose faces join along edges.

    Unlike :func:`largest_components` (pieces joined at any vertex), a piece touching the rest at a
    single vertex counts apart: after the cut on the table, a sliver of the surface poking through
    the plane becomes a closed speck of two to four faces hanging at a vertex of the object.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(t) == 0:
        return np.zeros(0, bool)
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    face = np.tile(np.arange(len(t)), 3)
    _, edge_id = np.unique(e, axis=0, return_inverse=True)
    edge_id = edge_id.reshape(-1)
    # faces and edges as one bipartite graph: faces 0..T-1, edges T..
    g = coo_matrix((np.ones(len(face), np.int8), (face, len(t) + edge_id)),
                   shape=(len(t) + edge_id.max() + 1,) * 2)
    _, lab = connected_components(g, directed=False)
    face_lab = lab[: len(t)]
    return face_lab == np.argmax(np.bincount(face_lab))
