"""Boundary tracing of elements: the paper's ordered pixel tracer and the cell-edge tracer.

Two tracers, both on (H, W) bool masks (True = element), both 8-connected foreground and
4-connected background (holes):

* :func:`trace_boundary` / :func:`trace_pixels` - the level-image paper's ordered 8-neighbour
  tracer (Fig. 10-12, a Moore-neighbour tracer): from each boundary pixel the 8 neighbours are
  searched clockwise (on screen) starting next to the background pixel it was entered from;
  diagonal steps are taken directly; the direction code of the step leaving each pixel is stored
  (Freeman codes, :data:`DIRECTIONS`). It stops when it would leave the start pixel towards the
  second pixel again (Jacob's stopping criterion), so 1-pixel elements and spurs terminate and a
  spur's pixels appear twice, as in OpenCV's ``findContours``.
* :func:`trace_cell_edges` - crack following along cell EDGES: rings of integer corner
  coordinates ``(x, y)`` = (column, row) with cell (row r, col c) covering [c, c+1] x [r, r+1].
  The outer ring is counter-clockwise and holes clockwise in the (x, y) frame taken as a
  right-handed plane (positive shoelace area outside, negative in holes; on a screen with rows
  growing downwards they look mirrored). Ring area (outer minus holes) equals the cell count.
  At a corner where two element cells touch only diagonally the ring turns right, which keeps
  the two cells in one ring (8-connectivity); such a ring touches itself at that corner.

The images are small (tens to hundreds of cells a side), so the tracers step in Python; the edge
extraction and linking of the cell-edge tracer are vectorised with numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.planes.elements import hole_labels

#: Freeman direction codes: code -> (d_row, d_col); 0 = east, counting counter-clockwise on screen.
DIRECTIONS = np.array([(0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1)], np.int64)
_CODE = {tuple(d): k for k, d in enumerate(DIRECTIONS.tolist())}


@dataclass(frozen=True)
class Boundary:
    """One traced boundary (the outline or a hole) of an element.

    Attributes:
        pixels: (M, 2) int (row, col) of the boundary pixels in tracing order (a spur's pixels
            appear twice, once each way).
        codes: (M,) int8 direction code of the step from ``pixels[i]`` to ``pixels[i+1]``
            (cyclically); -1 for a 1-pixel element.
        hole: False for the outline, True for a hole.
    """

    pixels: np.ndarray
    codes: np.ndarray
    hole: bool


def _check(mask) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise InputError(f"must be a 2-D array, got shape {mask.shape}", key="mask")
    return mask.astype(bool, copy=False)


def trace_boundary(mask, start: tuple[int, int], *, entered_from: int = 4, hole: bool = False) -> Boundary:
    """Trace one boundary of the element that contains ``start`` (the paper's Fig. 10-12).

    Args:
        mask: (H, W) bool.
        start: (row, col) of a boundary pixel of the element.
        entered_from: direction code from ``start`` to a background pixel next to it, on the
            boundary to trace (4 = west for the topmost-leftmost pixel of an outline; 6 = south
            for the pixel above a hole's first pixel).
        hole: recorded in the result.

    Returns:
        The boundary, from ``start``, clockwise on screen around the element's outline (the
        background kept on the left in raster coordinates).
    """
    mask = _check(mask)
    h, w = mask.shape
    r0, c0 = int(start[0]), int(start[1])
    if not (0 <= r0 < h and 0 <= c0 < w) or not mask[r0, c0]:
        raise InputError(f"start {start} is not a cell of the element", key="start")

    def occupied(r, c):
        return 0 <= r < h and 0 <= c < w and bool(mask[r, c])

    def step(r, c, back):
        """From pixel (r, c) entered next to background neighbour ``back``: next pixel, its back."""
        for i in range(1, 9):
            d = (back - i) % 8
            nr, nc = r + DIRECTIONS[d, 0], c + DIRECTIONS[d, 1]
            if occupied(nr, nc):
                prev = (d + 1) % 8  # the last background neighbour passed in the rotation
                br, bc = r + DIRECTIONS[prev, 0] - nr, c + DIRECTIONS[prev, 1] - nc
                return int(nr), int(nc), d, _CODE[(int(br), int(bc))]
        return None

    first = step(r0, c0, entered_from)
    if first is None:  # a 1-pixel element
        return Boundary(np.array([[r0, c0]], np.int64), np.array([-1], np.int8), hole)
    pixels, codes = [(r0, c0)], [first[2]]
    r, c, back = first[0], first[1], first[3]
    limit = 4 * mask.size + 8  # each pixel is left at most 4 times; guards against a bad start
    for _ in range(limit):
        nr, nc, d, nback = step(r, c, back)
        if (r, c) == (r0, c0) and (nr, nc) == (first[0], first[1]):
            break  # Jacob's criterion: leaving the start pixel the way we first left it
        pixels.append((r, c))
        codes.append(d)
        r, c, back = nr, nc, nback
    else:
        raise RuntimeError("boundary tracing did not close; the start pixel is not on a boundary")
    return Boundary(np.array(pixels, np.int64), np.array(codes, np.int8), hole)


def trace_pixels(mask) -> list[Boundary]:
    """Trace the outline and every hole of ONE element (an 8-connected mask).

    Args:
        mask: (H, W) bool holding one 8-connected element.

    Returns:
        The outline first, then one boundary per interior hole (in raster order of the holes'
        first pixels).
    """
    mask = _check(mask)
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return []
    k = np.lexsort((cols, rows))[0]
    out = [trace_boundary(mask, (rows[k], cols[k]), entered_from=4)]
    holes, n = hole_labels(mask)
    if n:
        flat = holes.ravel()
        idx = np.flatnonzero(flat)
        first_idx = idx[np.unique(flat[idx], return_index=True)[1]]
        for f in np.sort(first_idx):
            hr, hc = divmod(int(f), mask.shape[1])
            out.append(trace_boundary(mask, (hr - 1, hc), entered_from=6, hole=True))
    return out


# ----------------------------------------------------------------------------------------------
# cell-edge (crack) tracer


def _directed_edges(mask: np.ndarray):
    """Boundary edges of the mask with the element on their left, as (start_xy, end_xy) arrays."""
    m = np.pad(mask, 1)
    core = m[1:-1, 1:-1]
    r, c = np.nonzero(core & ~m[:-2, 1:-1])   # background above (smaller y): travel +x at y = r
    starts, ends = [np.stack([c, r], 1)], [np.stack([c + 1, r], 1)]
    r, c = np.nonzero(core & ~m[2:, 1:-1])    # below: travel -x at y = r + 1
    starts.append(np.stack([c + 1, r + 1], 1)); ends.append(np.stack([c, r + 1], 1))
    r, c = np.nonzero(core & ~m[1:-1, :-2])   # left: travel -y at x = c
    starts.append(np.stack([c, r + 1], 1)); ends.append(np.stack([c, r], 1))
    r, c = np.nonzero(core & ~m[1:-1, 2:])    # right: travel +y at x = c + 1
    starts.append(np.stack([c + 1, r], 1)); ends.append(np.stack([c + 1, r + 1], 1))
    return np.concatenate(starts).astype(np.int64), np.concatenate(ends).astype(np.int64)


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0].astype(np.float64), ring[:, 1].astype(np.float64)
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def trace_cell_edges(mask, *, drop_collinear: bool = True) -> list[np.ndarray]:
    """Trace the outline and holes of ONE element along cell edges.

    Args:
        mask: (H, W) bool holding one 8-connected element.
        drop_collinear: keep only the corners where the ring turns (exact: the ring is the same
            polygon); False keeps every cell corner on the ring.

    Returns:
        Rings of (x, y) integer corner coordinates, (M, 2) int64, closed (last vertex not
        repeated): the outer ring first (counter-clockwise, positive area), then one ring per
        hole (clockwise), holes ordered by their first vertex.
    """
    mask = _check(mask)
    if not mask.any():
        return []
    start, end = _directed_edges(mask)
    width = mask.shape[1] + 3
    skey = start[:, 1] * width + start[:, 0]
    ekey = end[:, 1] * width + end[:, 0]
    order = np.argsort(skey, kind="stable")
    sorted_keys = skey[order]
    lo = np.searchsorted(sorted_keys, ekey, "left")
    hi = np.searchsorted(sorted_keys, ekey, "right")
    direction = end - start
    nxt = order[lo]
    saddle = (hi - lo) == 2
    if saddle.any():
        # two edges leave this corner: take the right turn (8-connected element)
        a, b = order[lo[saddle]], order[lo[saddle] + 1]
        d = direction[saddle]
        right = np.stack([d[:, 1], -d[:, 0]], 1)  # (dx, dy) turned right in a right-handed frame
        take_a = np.all(direction[a] == right, axis=1)
        nxt[saddle] = np.where(take_a, a, b)
    seen = np.zeros(len(start), bool)
    rings = []
    for e0 in range(len(start)):
        if seen[e0]:
            continue
        ring = []
        e = e0
        while not seen[e]:
            seen[e] = True
            ring.append(e)
            e = nxt[e]
        if e != e0:
            raise RuntimeError("cell-edge tracing did not close a ring")
        idx = np.array(ring)
        pts = start[idx]
        if drop_collinear:
            d_in = direction[idx]
            d_out = direction[nxt[idx]]
            turn = np.any(d_in != d_out, axis=1)  # the vertex at the END of each edge turns
            pts = end[idx][turn]
        rings.append(pts)
    areas = np.array([_signed_area(r) for r in rings])
    outer = [r for r, a in zip(rings, areas) if a > 0]
    holes = [r for r, a in zip(rings, areas) if a < 0]
    if len(outer) != 1:
        raise InputError(f"mask holds {len(outer)} elements, expected one 8-connected element", key="mask")
    holes.sort(key=lambda r: (int(r[:, 1].min()), int(r[r[:, 1] == r[:, 1].min(), 0].min())))
    return [_start_at_min(outer[0])] + [_start_at_min(h) for h in holes]


def _start_at_min(ring: np.ndarray) -> np.ndarray:
    """Rotate a ring to start at its smallest (y, x) vertex (a canonical start)."""
    k = int(np.lexsort((ring[:, 0], ring[:, 1]))[0])
    return np.roll(ring, -k, axis=0)


def ring_area(ring) -> float:
    """Signed shoelace area of a closed (M, 2) ring: positive counter-clockwise."""
    return _signed_area(np.asarray(ring))
