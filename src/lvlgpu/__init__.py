"""lvlgpu: rotary laser rangefinder frames to coloured point clouds, and clouds to planes.

The package is laid out by pipeline stage (see README.md):

- ``rangefinder``: laser line, triangulation, inter-frame shift, colour (frames -> cloud)
- ``levels``: level scanning, rotation search, level images (cloud -> rasters)
- ``planes``: elements, boundary tracing, polygons, exports (rasters -> planes)
- ``io``, ``hardware``, ``cli``: the edges; ``backend``: numpy / torch / jax arrays
- ``sim``: the scanner simulator and its ground truth

Heavy backends (torch, jax) are imported lazily, only when selected.
"""

from lvlgpu.errors import BackendUnavailable, InputError, LvlgpuError

__version__ = "0.1.0"
__all__ = ["LvlgpuError", "InputError", "BackendUnavailable", "__version__"]
