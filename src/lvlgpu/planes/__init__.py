"""Planes from level images: elements, boundary tracing, polygons, the planes pipeline, exports.

The pipeline (:func:`extract_planes`) and the writer (:func:`write_planes_outputs`) are imported
lazily so that the 2-D kernels can be used without the level-image package.
"""

from __future__ import annotations

__all__ = ["extract_planes", "write_planes_outputs", "PlanesResult"]


def __getattr__(name):
    if name in ("extract_planes", "PlanesResult"):
        from lvlgpu.planes import extract

        return getattr(extract, name)
    if name == "write_planes_outputs":
        from lvlgpu.planes.export import write_planes_outputs

        return write_planes_outputs
    raise AttributeError(name)
