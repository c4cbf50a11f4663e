"""The old home of the scan-set-to-cloud pipeline, kept so that existing imports still work.

The orchestration (``scan_to_cloud``, ``CloudResult``, the chunk sizes, the calibration in force)
is the engine's, :mod:`lvlgpu.engine.cloud`; the per-chunk kernels over arrays are
:mod:`lvlgpu.rangefinder.chunk`. Names are resolved on first use (the engine imports the
rangefinder, so importing it here eagerly would be circular).
"""

from __future__ import annotations

import importlib

_HOMES = {
    **{name: "lvlgpu.engine.cloud" for name in (
        "CloudResult", "PIXELS_PER_CHUNK", "TAPER", "calibration_in_force", "chunk_bounds",
        "chunk_size", "scan_to_cloud", "set_thread_budget")},
    **{name: "lvlgpu.rangefinder.chunk" for name in (
        "ChunkWork", "SHIFT_FIELDS", "_colour", "_grid_colourer", "_model_placer", "_placer")},
}

__all__ = ["CloudResult", "calibration_in_force", "chunk_bounds", "chunk_size", "scan_to_cloud",
           "set_thread_budget"]


def __getattr__(name: str):
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
