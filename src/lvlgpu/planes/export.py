"""What the planes outputs are made of: one mesh of all planes, each plane's texture and rings.

The files themselves (planes.json, planes.ply, planes.glb, levels/, preview.png) are written by
:func:`lvlgpu.io.planes.write_planes_outputs` from these arrays.

Plane colouring in the glTF (``texture``):

* ``"color"`` (default): each plane textured with its colour level image (eq. 6);
* ``"levels"``: the level-image paper's eq. 11: the colour level image's intensity is cut into
  ``intensity_levels`` levels and each connected region of one level is painted its mean colour;
* ``"none"``: one flat colour per plane.
"""

from __future__ import annotations

import cv2
import numpy as np

from lvlgpu.errors import InputError

TEXTURE_MODES = ("color", "levels", "none")


def intensity_level_colors(color, mask=None, *, levels: int = 8) -> np.ndarray:
    """Eq. 11: colour each intensity-level region of a colour level image by its mean colour.

    Args:
        color: (H, W, 4) uint8 RGBA colour level image (alpha 0 = empty).
        mask: optional (H, W) bool cells to colour (default: alpha > 0).
        levels: number of intensity levels over 0..255.

    Returns:
        (H, W, 4) uint8 RGBA: every 4-connected region of cells in one intensity level holds the
        mean RGB of its cells; alpha 255 inside the mask, 0 elsewhere.
    """
    color = np.asarray(color)
    if color.ndim != 3 or color.shape[2] != 4:
        raise InputError(f"must be (H, W, 4) RGBA, got {color.shape}", key="color")
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
        raise InputError(f"must be a whole number >= 1, got {levels!r}", key="levels")
    mask = color[..., 3] > 0 if mask is None else np.asarray(mask, bool)
    rgb = color[..., :3].astype(np.float64)
    intensity = rgb.mean(axis=2)
    lvl = np.minimum((intensity * levels / 256.0).astype(np.int64), levels - 1)
    region = np.zeros(mask.shape, np.int64)
    offset = 0
    for k in range(levels):  # a handful of levels, each labelled at once
        n, lab = cv2.connectedComponents(((lvl == k) & mask).astype(np.uint8), connectivity=4)
        region = np.where(lab > 0, lab + offset, region)
        offset += n
    flat = region.ravel()
    cnt = np.bincount(flat, minlength=offset + 1).astype(np.float64)
    means = np.stack([np.bincount(flat, weights=rgb[..., c].ravel(), minlength=offset + 1) for c in range(3)], 1)
    means /= np.maximum(cnt, 1)[:, None]
    out = np.zeros_like(color)
    out[..., :3] = np.rint(means[region]).astype(np.uint8)
    out[..., 3] = np.where(mask, 255, 0)
    out[~mask, :3] = 0
    return out


def texture_rgba(plane, mode: str) -> np.ndarray | None:
    """The (H, W, 4) uint8 texture of a plane's mesh (None for ``"none"``): its colour level image
    (``"color"``) or eq. 11's intensity levels (``"levels"``), opaque everywhere (the mesh decides
    what is drawn; empty cells inside a plane stay visible). Texture rows run along image y = v,
    as glTF's v does."""
    if mode not in TEXTURE_MODES:
        raise InputError(f"must be one of {', '.join(TEXTURE_MODES)}, got {mode!r}", key="--texture")
    if mode == "none":
        return None
    img = plane.level
    mask = plane.element.full_mask((img.height_px, img.width_px))
    tex = img.color.copy() if mode == "color" else intensity_level_colors(img.color, mask)
    tex[..., 3] = 255
    return tex


def plane_rings(result) -> list[tuple[list[np.ndarray], tuple[int, int, int]]]:
    """Each plane's boundary rings in space, with its display colour (for previews)."""
    from lvlgpu.render.preview import plane_color

    return [([np.asarray(r) for r in p.record["boundary_m"]], plane_color(i)) for i, p in enumerate(result.planes)]


def planes_mesh_arrays(result):
    """All planes as one mesh: vertices (V, 3), triangles (T, 3), colours (V, 3) uint8."""
    from lvlgpu.render.preview import plane_color

    verts, tris, cols = [], [], []
    base = 0
    for i, p in enumerate(result.planes):
        verts.append(p.vertices_m)
        tris.append(p.triangles + base)
        cols.append(np.tile(np.array(plane_color(i), np.uint8), (len(p.vertices_m), 1)))
        base += len(p.vertices_m)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(cols)

