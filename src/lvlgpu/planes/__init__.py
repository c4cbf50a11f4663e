"""Planes from level images: elements, boundary tracing, polygons, the planes pipeline, exports.

The pipeline (:func:`extract_planes`) is imported lazily so that the 2-D kernels can be used without
the level-image package. The planes package returns meshes and rings; the files are written by
:func:`lvlgpu.io.planes.write_planes_outputs` (kernels take arrays; io/ writes files).
"""

from __future__ import annotations

__all__ = ["extract_planes", "PlanesResult"]


def __getattr__(name):
    if name in ("extract_planes", "PlanesResult"):
        from lvlgpu.planes import extract

        return getattr(extract, name)
    raise AttributeError(name)
