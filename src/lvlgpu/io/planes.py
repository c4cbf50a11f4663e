"""Writing a :class:`lvlgpu.planes.extract.PlanesResult`: planes.json, planes.ply, planes.glb,
levels/, preview.png.

Layout and formats are CONVENTIONS.md's "planes.json" and "Outputs". Every file is written
atomically; levels/ is replaced as one folder. The meshes, textures and rings come from
:mod:`lvlgpu.planes.export`; this module only writes them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from lvlgpu.errors import InputError
from lvlgpu.io.atomic import atomic_dir, write_text_atomic


def write_planes_outputs(out_dir: str | Path, result, *, cloud_points=None, cloud_colors=None,
                         texture: str = "color", preview: bool = True,
                         timings: dict | None = None) -> dict[str, Path]:
    """Write the planes outputs of one job.

    Args:
        out_dir: the output folder (created).
        result: a :class:`lvlgpu.planes.extract.PlanesResult`.
        cloud_points, cloud_colors: the cloud, drawn in preview.png (subsampled).
        texture: glTF plane colouring, one of :data:`lvlgpu.planes.export.TEXTURE_MODES`.
        preview: write preview.png.
        timings: a dict that gets the seconds of each output (its name -> seconds), where given.

    Returns:
        name -> path of each file or folder written: planes.json, planes.ply, planes.glb,
        levels, preview.png.
    """
    from lvlgpu.io.images import encode_image
    from lvlgpu.io.level_images import write_level_image
    from lvlgpu.io.meshes import MeshPart, write_glb, write_mesh_ply
    from lvlgpu.planes.export import TEXTURE_MODES, planes_mesh_arrays, texture_rgba
    from lvlgpu.render.preview import plane_color

    if texture not in TEXTURE_MODES:
        raise InputError(f"must be one of {', '.join(TEXTURE_MODES)}, got {texture!r}", key="--texture")
    out = Path(out_dir)
    written: dict[str, Path] = {}
    clock = [time.perf_counter()]

    def done(name: str) -> None:
        written[name] = out / name
        now = time.perf_counter()
        if timings is not None:
            timings[name] = now - clock[0]
        clock[0] = now

    write_text_atomic(out / "planes.json", json.dumps(result.to_json(), indent=1) + "\n")
    done("planes.json")

    v, t, c = planes_mesh_arrays(result)
    write_mesh_ply(out / "planes.ply", v, t, c)
    done("planes.ply")

    parts = []
    for i, p in enumerate(result.planes):
        tex = texture_rgba(p, texture)
        parts.append(MeshPart(name=f"plane-{i:03d}", vertices=p.vertices_m, triangles=p.triangles,
                              color=plane_color(i), uv=p.uv,
                              texture_png=None if tex is None else encode_image(tex, ".png")))
    write_glb(out / "planes.glb", parts)
    done("planes.glb")

    with atomic_dir(out / "levels") as tmp:
        for i, p in enumerate(result.planes):
            write_level_image(tmp / f"plane-{i:03d}", p.level)
    done("levels")

    if preview:
        write_preview(out, result, cloud_points, cloud_colors)
        done("preview.png")
    return written


def write_preview(out_dir: str | Path, result, cloud_points=None, cloud_colors=None) -> float:
    """OUT/preview.png: the cloud (subsampled) and the plane polygons; returns its seconds.

    Thread-safe beside the other outputs (it writes only preview.png, and its numpy and OpenCV work
    releases the GIL): ``lvlgpu planes`` draws it while it writes the rest and report.html."""
    from lvlgpu.io.images import write_image
    from lvlgpu.planes.export import plane_rings
    from lvlgpu.render.preview import render_preview

    t = time.perf_counter()
    up = result.up if result.planes else None  # the frame's up, in input coordinates
    img = render_preview(cloud_points, cloud_colors, plane_rings(result), up_vector=up)
    write_image(Path(out_dir) / "preview.png", img)
    return time.perf_counter() - t
