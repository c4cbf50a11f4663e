"""The planes stage's default scale: a room's (the paper's qD 5 cm, planes over 1 m^2) or an
object's, from a turntable's working volume.

Every other length of the stage derives from qD (:class:`lvlgpu.config.LevelSettings`), so the
two numbers here are all that a scale needs. A turntable's working volume (``[scan]
working_radius_m``, or the calibration's) is the object's size: qD is its diameter over
:data:`OBJECT_CELLS` (1 mm for a 25 cm table) and the least area a square of
1 / :data:`OBJECT_AREA_SIDE` of it on a side (1 cm^2), so a table top and a box's faces of a
centimetre or two are planes, as a room's walls are at 5 cm and 1 m^2.

Pure functions; the callers read the scan set or the cloud's summary (cli/run.py, cli/planes.py).
"""

from __future__ import annotations

import math

from lvlgpu.config import ROOM_QD_M

ROOM_MIN_AREA_M2 = 1.0
OBJECT_CELLS = 250.0  # a working volume's diameter, in cells of qD
OBJECT_AREA_SIDE = 25.0  # the least area's side, as a share of the diameter (1 / this)


def object_defaults(*, radius_m: float) -> tuple[float, float]:
    """(qD metres, least area m^2) of an object in a working volume of radius ``radius_m``:
    (2 r / 250, (2 r / 25)^2): 1 mm and 1 cm^2 for a 25 cm table."""
    diameter = 2.0 * float(radius_m)
    return diameter / OBJECT_CELLS, (diameter / OBJECT_AREA_SIDE) ** 2


def room_defaults() -> tuple[float, float]:
    """(qD, least area) of a room: 5 cm and 1 m^2 (the paper's)."""
    return ROOM_QD_M, ROOM_MIN_AREA_M2


def working_radius_of_summary(summary: dict) -> float | None:
    """The working volume's radius recorded in a cloud's summary (``lvlgpu cloud``'s
    CLOUD.summary.json: ``counts``, or each of ``per_scan`` for several lasers' scans merged;
    ``lvlgpu run``'s summary.json: ``cloud_stats.counts``), or
    None where it records none (a rotary head's scan, a cloud from elsewhere)."""
    if not isinstance(summary, dict):
        return None
    per_scan = summary.get("per_scan")
    if isinstance(per_scan, list) and per_scan and "counts" not in summary:
        # `lvlgpu cloud A B --refine-axis`: one turntable's scans merged in the first's table frame
        radii = [working_radius_of_summary(one) for one in per_scan]
        return max(radii) if radii and all(r is not None for r in radii) else None
    counts = summary.get("counts")
    if not isinstance(counts, dict):
        stats = summary.get("cloud_stats")
        counts = stats.get("counts") if isinstance(stats, dict) else None
    volume = counts.get("working_volume") if isinstance(counts, dict) else None
    radius = volume.get("radius_m") if isinstance(volume, dict) else None
    if isinstance(radius, (int, float)) and not isinstance(radius, bool) and math.isfinite(radius) and radius > 0:
        return float(radius)
    return None
