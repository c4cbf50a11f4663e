"""lvlgpu: rotary laser rangefinder frames to coloured point clouds, and clouds to planes.

The package is laid out by pipeline stage (see README.md):

- ``rangefinder``: laser line, triangulation, inter-frame shift, colour (frames -> cloud)
- ``levels``: level scanning, rotation search, level images (cloud -> rasters)
- ``planes``: elements, boundary tracing, polygons, exports (rasters -> planes)
- ``io``, ``hardware``, ``cli``: the edges; ``backend``: numpy / torch / jax arrays
- ``sim``: the scanner simulator and its ground truth

The top level holds the Python API (:mod:`lvlgpu.api`): ``read_cloud``, ``write_cloud``,
``find_planes``, ``scan_to_cloud``, ``register_clouds``, conversions to and from Open3D and
laspy. They are imported on first use, so ``import lvlgpu`` stays light; heavy backends (torch,
jax) are imported only when selected.
"""

from lvlgpu.errors import BackendUnavailable, InputError, LvlgpuError

__version__ = "0.1.0"

# name -> "module:attribute", imported when first looked up (PEP 562).
_LAZY = {
    "Cloud": "lvlgpu.io.clouds:Cloud",
    "read_cloud": "lvlgpu.io.clouds:read_cloud",
    "write_cloud": "lvlgpu.io.clouds:write_cloud",
    "find_planes": "lvlgpu.api:find_planes",
    "find_planes_file": "lvlgpu.api:find_planes_file",
    "iter_cloud_chunks": "lvlgpu.io.chunks:iter_cloud_chunks",
    "CloudChunk": "lvlgpu.io.chunks:CloudChunk",
    "scan_to_cloud": "lvlgpu.api:scan_to_cloud",
    "register_clouds": "lvlgpu.api:register_clouds",
    "RegisterResult": "lvlgpu.api:RegisterResult",
    "to_open3d": "lvlgpu.api:to_open3d",
    "from_open3d": "lvlgpu.api:from_open3d",
    "to_laspy": "lvlgpu.api:to_laspy",
    "from_laspy": "lvlgpu.api:from_laspy",
}

__all__ = ["LvlgpuError", "InputError", "BackendUnavailable", "__version__", *_LAZY]


def __getattr__(name: str):
    target = _LAZY.get(name)
    if target is None:
        raise AttributeError(f"module 'lvlgpu' has no attribute {name!r}")
    import importlib

    module, attr = target.split(":")
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # looked up once
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
