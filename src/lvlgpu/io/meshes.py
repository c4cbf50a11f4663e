"""Triangle meshes on disk: binary PLY with vertex colours, glTF 2.0 binary (.glb), binary STL
and Wavefront OBJ (vertex colours as the common ``v x y z r g b`` extension).

Every writer is atomic (lvlgpu.io.atomic). Coordinates are metres, float32 in the files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.io.atomic import write_bytes_atomic


@dataclass(frozen=True)
class MeshPart:
    """One mesh of a glTF scene (one plane).

    Attributes:
        name: the mesh's name.
        vertices: (V, 3) float metres.
        triangles: (T, 3) int vertex indices.
        color: (3,) uint8 RGB of the whole part.
        uv: optional (V, 2) float texture coordinates in [0, 1] (u right, v down).
        texture_png: optional PNG bytes of the part's texture (used with ``uv``).
        vertex_colors: optional (V, 3) uint8 RGB per vertex (instead of ``color``).
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    color: tuple[int, int, int]
    uv: np.ndarray | None = None
    texture_png: bytes | None = None
    vertex_colors: np.ndarray | None = None


def _check_mesh(vertices, triangles, key: str = "mesh"):
    v = np.asarray(vertices, np.float32).reshape(-1, 3)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(t) and (t.min() < 0 or t.max() >= len(v)):
        raise InputError("triangle index out of range", key=key)
    return v, t


def write_mesh_ply(path: str | Path, vertices, triangles, colors, *,
                   comment: str = "lvlgpu plane polygons") -> None:
    """Write a binary little-endian PLY triangle mesh with per-vertex RGB.

    Args:
        path: output file.
        vertices: (V, 3) float metres.
        triangles: (T, 3) int.
        colors: (V, 3) uint8 RGB.
    """
    v, t = _check_mesh(vertices, triangles)
    c = np.asarray(colors, np.uint8).reshape(-1, 3)
    if len(c) != len(v):
        raise InputError(f"colors must have one row per vertex ({len(v)}), got {len(c)}", key="colors")
    header = (f"ply\nformat binary_little_endian 1.0\ncomment {comment}\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(t)}\nproperty list uchar int vertex_indices\nend_header\n")
    vrec = np.empty(len(v), dtype=[("p", "<f4", 3), ("c", "u1", 3)])
    vrec["p"], vrec["c"] = v, c
    frec = np.empty(len(t), dtype=[("n", "u1"), ("i", "<i4", 3)])
    frec["n"], frec["i"] = 3, t
    write_bytes_atomic(path, header.encode("ascii") + vrec.tobytes() + frec.tobytes())


# glTF 2.0 constants (the specification's numbers; written here so that writing planes.glb
# imports no glTF library: pygltflib and its dataclasses-json / marshmallow cost a fifth of a
# second of start-up in every `lvlgpu planes`)
_FLOAT, _UNSIGNED_INT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_NEAREST = 9728
_GLB_MAGIC, _GLB_VERSION = 0x46546C67, 2  # b"glTF"
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942  # b"JSON", b"BIN\0"


def write_glb(path: str | Path, parts: list[MeshPart]) -> None:
    """Write a glTF 2.0 binary scene: one node and mesh per part, vertex colours, optional textures.

    Textured parts get a material whose base colour texture is the part's PNG (the plane's colour
    level image), sampled with nearest filtering; the others a plain material of their colour.
    """
    write_bytes_atomic(path, glb_bytes(parts))


def glb_bytes(parts: list[MeshPart]) -> bytes:
    """The .glb file of :func:`write_glb`: the 12-byte header, the JSON chunk (padded with
    spaces) and the binary chunk (padded with zeros), each 4-byte aligned (glTF 2.0, "GLB File
    Format Specification")."""
    import json
    import struct

    blob = bytearray()
    views, accessors, meshes, nodes, materials, images, textures = [], [], [], [], [], [], []

    def add_view(data: bytes, target=None) -> int:
        while len(blob) % 4:
            blob.append(0)
        view = {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        blob.extend(data)
        return len(views) - 1

    def add_accessor(arr: np.ndarray, ctype: int, atype: str, target: int, minmax: bool = False) -> int:
        acc = {"bufferView": add_view(arr.tobytes(), target), "componentType": ctype,
               "count": int(arr.shape[0]), "type": atype}
        if minmax:
            acc["min"] = [float(x) for x in arr.min(axis=0)]
            acc["max"] = [float(x) for x in arr.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    for part in parts:
        v, t = _check_mesh(part.vertices, part.triangles, key=part.name)
        if len(t) == 0:
            continue
        if part.vertex_colors is not None:
            vc = np.asarray(part.vertex_colors, np.float32).reshape(-1, 3) / 255.0
            if len(vc) != len(v):
                raise InputError(f"vertex_colors must have one row per vertex ({len(v)}), got {len(vc)}",
                                 key=part.name)
        else:
            vc = np.tile(np.asarray(part.color, np.float32).reshape(3) / 255.0, (len(v), 1))
        attrs = {"POSITION": add_accessor(np.ascontiguousarray(v, "<f4"), _FLOAT, "VEC3", _ARRAY_BUFFER, True),
                 "COLOR_0": add_accessor(np.ascontiguousarray(vc, "<f4"), _FLOAT, "VEC3", _ARRAY_BUFFER)}
        pbr = {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0}
        if part.uv is not None and part.texture_png is not None:
            attrs["TEXCOORD_0"] = add_accessor(np.asarray(part.uv, "<f4").reshape(-1, 2), _FLOAT,
                                               "VEC2", _ARRAY_BUFFER)
            images.append({"bufferView": add_view(part.texture_png), "mimeType": "image/png"})
            textures.append({"sampler": 0, "source": len(images) - 1})
            pbr["baseColorTexture"] = {"index": len(textures) - 1}
        materials.append({"name": part.name, "pbrMetallicRoughness": pbr, "doubleSided": True})
        idx = add_accessor(np.ascontiguousarray(t.astype("<u4").ravel()), _UNSIGNED_INT, "SCALAR",
                           _ELEMENT_ARRAY_BUFFER)
        meshes.append({"name": part.name, "primitives": [{"attributes": attrs, "indices": idx,
                                                          "material": len(materials) - 1}]})
        nodes.append({"name": part.name, "mesh": len(meshes) - 1})
    doc = {"asset": {"generator": "lvlgpu", "version": "2.0"}, "scene": 0,
           "scenes": [{"nodes": list(range(len(nodes)))} if nodes else {}]}
    for key, items in (("nodes", nodes), ("meshes", meshes), ("materials", materials),
                       ("accessors", accessors), ("bufferViews", views), ("images", images),
                       ("textures", textures)):
        if items:  # glTF forbids empty arrays
            doc[key] = items
    if textures:
        doc["samplers"] = [{"magFilter": _NEAREST, "minFilter": _NEAREST}]
    while len(blob) % 4:
        blob.append(0)
    if blob:
        doc["buffers"] = [{"byteLength": len(blob)}]
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<II", len(text), _CHUNK_JSON) + text
    if blob:
        chunks += struct.pack("<II", len(blob), _CHUNK_BIN) + bytes(blob)
    return struct.pack("<III", _GLB_MAGIC, _GLB_VERSION, 12 + len(chunks)) + chunks


MESH_SUFFIXES = (".ply", ".stl", ".obj", ".glb")


def mesh_suffix(path: str | Path, *, key: str | None = None) -> str:
    """The mesh format of ``path`` (its suffix, lower case), or InputError naming the suffixes."""
    suffix = Path(path).suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"unknown mesh format {Path(path).suffix or '(no suffix)'!r} (expected one of "
                         f"{', '.join(MESH_SUFFIXES)})", path=path, key=key)
    return suffix


def write_mesh(path: str | Path, vertices, triangles, colors=None, *, parts: list[MeshPart] | None = None) -> None:
    """Write a triangle mesh; the format comes from the suffix (.ply, .stl, .obj, .glb).

    Args:
        path: output file.
        vertices: (V, 3) float metres.
        triangles: (T, 3) int, counter-clockwise seen from outside (STL's facet normals follow).
        colors: optional (V, 3) uint8 RGB per vertex (PLY, OBJ, GLB; STL has none). PLY without
            colours gets grey.
        parts: GLB only: the scene's meshes one by one (default: one part of the whole mesh).
    """
    suffix = mesh_suffix(path)
    v, t = _check_mesh(vertices, triangles)
    c = None if colors is None else np.asarray(colors, np.uint8).reshape(-1, 3)
    if c is not None and len(c) != len(v):
        raise InputError(f"colors must have one row per vertex ({len(v)}), got {len(c)}", key="colors")
    if suffix == ".ply":
        write_mesh_ply(path, v, t, c if c is not None else np.full((len(v), 3), 200, np.uint8),
                       comment="lvlgpu mesh")
    elif suffix == ".stl":
        write_bytes_atomic(path, stl_bytes(v, t))
    elif suffix == ".obj":
        write_bytes_atomic(path, obj_bytes(v, t, c))
    else:
        if parts is None:
            parts = [MeshPart(name="mesh", vertices=v, triangles=t, color=(200, 200, 200), vertex_colors=c)]
        write_glb(path, parts)


def stl_bytes(vertices, triangles) -> bytes:
    """Binary STL: an 80-byte header, the facet count, and per facet its unit normal, three
    corners (float32) and a zero attribute word."""
    v, t = _check_mesh(vertices, triangles)
    p = v.astype(np.float64)[t]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    rec = np.zeros(len(t), dtype=[("n", "<f4", 3), ("p", "<f4", (3, 3)), ("a", "<u2")])
    rec["n"], rec["p"] = n, p
    header = b"lvlgpu mesh, metres".ljust(80, b" ")
    return header + np.uint32(len(t)).astype("<u4").tobytes() + rec.tobytes()


def obj_bytes(vertices, triangles, colors=None) -> bytes:
    """Wavefront OBJ text: ``v x y z [r g b]`` (colours 0..1) and 1-based ``f a b c``."""
    v, t = _check_mesh(vertices, triangles)
    if colors is not None:
        cols = np.column_stack([v.astype(np.float64), np.asarray(colors, np.float64) / 255.0])
        vtext = "\n".join("v %.7g %.7g %.7g %.4g %.4g %.4g" % tuple(r) for r in cols.tolist())
    else:
        vtext = "\n".join("v %.7g %.7g %.7g" % tuple(r) for r in v.astype(np.float64).tolist())
    ftext = "\n".join("f %d %d %d" % tuple(r) for r in (t + 1).tolist())
    return ("# lvlgpu mesh, metres\n" + vtext + "\n" + ftext + "\n").encode("ascii")
