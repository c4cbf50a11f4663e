"""Triangle meshes on disk: binary PLY with vertex colours, and glTF 2.0 binary (.glb).

Both writers are atomic (lvlgpu.io.atomic). Coordinates are metres, float32 in the files.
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
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    color: tuple[int, int, int]
    uv: np.ndarray | None = None
    texture_png: bytes | None = None


def _check_mesh(vertices, triangles, key: str = "mesh"):
    v = np.asarray(vertices, np.float32).reshape(-1, 3)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(t) and (t.min() < 0 or t.max() >= len(v)):
        raise InputError("triangle index out of range", key=key)
    return v, t


def write_mesh_ply(path: str | Path, vertices, triangles, colors) -> None:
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
    header = ("ply\nformat binary_little_endian 1.0\ncomment lvlgpu plane polygons\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(t)}\nproperty list uchar int vertex_indices\nend_header\n")
    vrec = np.empty(len(v), dtype=[("p", "<f4", 3), ("c", "u1", 3)])
    vrec["p"], vrec["c"] = v, c
    frec = np.empty(len(t), dtype=[("n", "u1"), ("i", "<i4", 3)])
    frec["n"], frec["i"] = 3, t
    write_bytes_atomic(path, header.encode("ascii") + vrec.tobytes() + frec.tobytes())


def write_glb(path: str | Path, parts: list[MeshPart]) -> None:
    """Write a glTF 2.0 binary scene: one node and mesh per part, vertex colours, optional textures.

    Textured parts get a material whose base colour texture is the part's PNG (the plane's colour
    level image), sampled with nearest filtering; the others a plain material of their colour.
    """
    import pygltflib as g

    blob = bytearray()
    views, accessors, meshes, nodes, materials, images, textures = [], [], [], [], [], [], []

    def add_view(data: bytes, target=None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        return len(views) - 1

    def add_accessor(arr: np.ndarray, ctype, atype, target, minmax=False) -> int:
        view = add_view(arr.tobytes(), target)
        acc = g.Accessor(bufferView=view, componentType=ctype, count=int(arr.shape[0]), type=atype)
        if minmax:
            acc.min = [float(x) for x in arr.min(axis=0)]
            acc.max = [float(x) for x in arr.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    for part in parts:
        v, t = _check_mesh(part.vertices, part.triangles, key=part.name)
        if len(t) == 0:
            continue
        rgb = np.asarray(part.color, np.float32).reshape(3) / 255.0
        attrs = {"POSITION": add_accessor(np.ascontiguousarray(v), g.FLOAT, g.VEC3, g.ARRAY_BUFFER, True),
                 "COLOR_0": add_accessor(np.tile(rgb, (len(v), 1)).astype(np.float32), g.FLOAT, g.VEC3,
                                         g.ARRAY_BUFFER)}
        pbr = g.PbrMetallicRoughness(baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0,
                                     roughnessFactor=1.0)
        if part.uv is not None and part.texture_png is not None:
            attrs["TEXCOORD_0"] = add_accessor(np.asarray(part.uv, np.float32).reshape(-1, 2), g.FLOAT,
                                               g.VEC2, g.ARRAY_BUFFER)
            images.append(g.Image(bufferView=add_view(part.texture_png), mimeType="image/png"))
            textures.append(g.Texture(source=len(images) - 1, sampler=0))
            pbr.baseColorTexture = g.TextureInfo(index=len(textures) - 1)
        materials.append(g.Material(name=part.name, pbrMetallicRoughness=pbr, doubleSided=True))
        idx = add_accessor(np.ascontiguousarray(t.astype(np.uint32).ravel()), g.UNSIGNED_INT, g.SCALAR,
                           g.ELEMENT_ARRAY_BUFFER)
        prim = g.Primitive(attributes=g.Attributes(**attrs), indices=idx, material=len(materials) - 1)
        meshes.append(g.Mesh(name=part.name, primitives=[prim]))
        nodes.append(g.Node(name=part.name, mesh=len(meshes) - 1))
    gltf = g.GLTF2(asset=g.Asset(generator="lvlgpu", version="2.0"), scene=0,
                   scenes=[g.Scene(nodes=list(range(len(nodes))))], nodes=nodes, meshes=meshes,
                   materials=materials, accessors=accessors, bufferViews=views,
                   buffers=[g.Buffer(byteLength=len(blob))] if blob else [],
                   images=images, textures=textures,
                   samplers=[g.Sampler(magFilter=g.NEAREST, minFilter=g.NEAREST)] if textures else [])
    if blob:
        gltf.set_binary_blob(bytes(blob))
    write_bytes_atomic(path, b"".join(gltf.save_to_bytes()))
