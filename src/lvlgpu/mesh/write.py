"""Writing a :class:`lvlgpu.mesh.MeshResult`: the mesh files and their JSON (CONVENTIONS.md,
"Meshes"). Everything is encoded before the first file is written, and each file is written
atomically, so a failure leaves no half-written file."""

from __future__ import annotations

import json
from pathlib import Path

from lvlgpu.io.atomic import json_default, write_text_atomic


def json_path(out: str | Path) -> Path:
    """OUT.json: the mesh's path with its suffix replaced (mesh.stl -> mesh.json)."""
    return Path(out).with_suffix(".json")


def write_mesh_outputs(result, outs: list[str | Path], *, json_out: str | Path | None = None) -> list[Path]:
    """Write the result's mesh to each path in ``outs`` (format by suffix) and its JSON beside
    the first (or at ``json_out``).

    Returns:
        The paths written, the JSON last.
    """
    from lvlgpu.io.meshes import MeshPart, mesh_suffix, write_mesh

    outs = [Path(o) for o in outs]
    for o in outs:
        mesh_suffix(o, key="--out")
    v, t, c = result.arrays()
    doc = json.dumps(result.to_json(), indent=1, default=json_default) + "\n"
    parts = [MeshPart(name=f"{p.kind}-{i:03d}", vertices=p.vertices, triangles=p.triangles,
                      color=(200, 200, 200), vertex_colors=p.colors) for i, p in enumerate(result.pieces)]
    for o in outs:
        write_mesh(o, v, t, c, parts=parts if o.suffix.lower() == ".glb" else None)
    j = json_path(outs[0]) if json_out is None else Path(json_out)
    write_text_atomic(j, doc)
    return outs + [j]
