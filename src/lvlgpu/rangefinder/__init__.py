"""The rangefinder path: frames -> laser line -> triangulation -> inter-frame shift -> colour.

- :mod:`.laser`: laser colour model and row-by-row stripe centres (``detect_laser``)
- :mod:`.triangulate`: eq. 1-9, paper or exact geometry (``triangulate``)
- :mod:`.camera_model`: a calibrated head's camera (OpenCV's lens model, laser plane, head pose):
  undistortion, ray-plane cut and placement (``pixels_to_world``), projection (colour)
- :mod:`.device`: the head pose as a float64 reference
- :mod:`.shift`: NCC / SAD / correlation template matching of frame pairs (``estimate_shifts``)
- :mod:`.colour`: eq. 10 by shift, or by reprojection into the next frame
- :mod:`.chunk`: the per-chunk kernels (``ChunkWork``: frames in, points, colours, shifts out)

The engine feeds them: ``scan_to_cloud`` and ``CloudResult`` (re-exported here, resolved on
first use) are :mod:`lvlgpu.engine.cloud`, which reads the frames (:mod:`lvlgpu.engine.frames`),
runs the chunks and merges them.
"""

from lvlgpu.rangefinder.laser import LaserLine, detect_laser, sample_rows
from lvlgpu.rangefinder.shift import ShiftResult, estimate_shifts, shift_grey, standard_shift
from lvlgpu.rangefinder.triangulate import triangulate

__all__ = ["CloudResult", "LaserLine", "ShiftResult", "detect_laser", "estimate_shifts",
           "sample_rows", "scan_to_cloud", "shift_grey", "standard_shift", "triangulate"]


def __getattr__(name: str):
    # the engine imports the rangefinder's kernels: its names are looked up when first used
    if name in ("CloudResult", "scan_to_cloud"):
        from lvlgpu.engine import cloud

        return getattr(cloud, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
