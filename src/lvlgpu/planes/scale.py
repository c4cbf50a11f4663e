"""The planes stage's default scale: a room's (the paper's qD 5 cm, planes over 1 m^2) or an
object's, from a turntable's working volume.

Every other length of the stage derives from qD (:class:`lvlgpu.config.LevelSettings`), so the
two numbers here are all that a scale needs. A turntable's working volume (``[scan]
working_radius_m``, or the calibration's) is the object's size: qD is its diameter over
:data:`OBJECT_CELLS` (1 mm for a 25 cm table) and the least area a square of
1 / :data:`OBJECT_AREA_SIDE` of it on a side (1 cm^2), so a table top and a box's faces of a
centimetre or two are planes, as a room's walls are at 5 cm and 1 m^2.

A working volume's qD can be finer than what its scanner's lines fill: the FabScan Pi's 6 cm radius
gives 0.48 mm, while its table top's lines lie 2.5-3.5 mm apart (100 steps of 3.6 degrees) and
its points scatter 0.46 mm (robust sigma) off the table, so that at 0.48 mm the table's cells hold
points in 19 % of its outline, below the fifth an element needs (:data:`lvlgpu.planes.extract.HELD_SHARE`),
and no table top is found. So an object's qD is a default with a floor measured from the cloud
itself (:func:`measured_scale`, :func:`floored_settings`): no length in metres, and a cloud shrunk
by s has its floor shrunk by s.

Pure functions; the callers read the scan set or the cloud's summary (cli/run.py, cli/planes.py),
and the planes stage applies the floor to the points it is given (extract_planes, and the
streamed path's frame sample).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lvlgpu.config import ROOM_QD_M

ROOM_MIN_AREA_M2 = 1.0
OBJECT_CELLS = 250.0  # a working volume's diameter, in cells of qD
OBJECT_AREA_SIDE = 25.0  # the least area's side, as a share of the diameter (1 / this)
# the most an object's plane may bend across it, degrees (half the 10 degrees its normal may lean
# off its axis): its curved surfaces' patches bend more (elements.bending_deg)
OBJECT_MAX_BEND_DEG = 5.0


def object_defaults(*, radius_m: float) -> tuple[float, float]:
    """(qD metres, least area m^2) of an object in a working volume of radius ``radius_m``:
    (2 r / 250, (2 r / 25)^2): 1 mm and 1 cm^2 for a 25 cm table."""
    diameter = 2.0 * float(radius_m)
    return diameter / OBJECT_CELLS, (diameter / OBJECT_AREA_SIDE) ** 2


def level_settings(*, radius_m: float | None = None, options: dict | None = None):
    """The planes' :class:`lvlgpu.config.LevelSettings` at a scan's default scale, ``options`` over it.

    ``radius_m``: a turntable's working volume radius (its cloud is in the table frame): qD and
    the least area are :func:`object_defaults`' where ``options`` gives none, up is z (not
    searched), and a default qD has the cloud's own floor under it (``qd_floor``); None: a
    room's (5 cm, 1 m^2, the frame searched). An object's elements bending more than
    OBJECT_MAX_BEND_DEG across are curved patches, not planes. ``options``: LevelSettings keyword
    arguments (a None value is not given: the lengths not given derive from qD). What ``lvlgpu run``,
    ``planes`` and ``batch`` and :func:`lvlgpu.engine.job.run_scanset` take."""
    from lvlgpu.config import LevelSettings

    given = {k: v for k, v in (options or {}).items() if v is not None}
    if radius_m is not None:
        qd, area = object_defaults(radius_m=radius_m)
        given.setdefault("min_area_m2", area)
        if "qd_m" not in given:
            given.update(qd_m=qd, qd_floor=True)
        given.setdefault("up", (0.0, 0.0, 1.0))  # the table frame: z up the axis (CONVENTIONS.md)
        given.setdefault("max_bend_deg", OBJECT_MAX_BEND_DEG)  # an object's curved patches are no planes
    return LevelSettings(**given)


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


# --- the cloud's own floor under an object's qD ---------------------------------------------

FLOOR_HELD = 0.25  # the share of the footprint's cells of qD that hold points (elements need 0.2)
FOOTPRINT_CELLS = 4  # the footprint: the area the layer covers in cells this many times qD
NOISE_CELLS = 2.0  # qD at least this many times the layer's noise (robust sigma)
LAYER_BINS = 256  # the histogram along up that finds the dominant layer, over its 0.1-99.9 % range
LADDER_STEPS = 4  # cell sizes tried per halving
MIN_LAYER_POINTS = 100


@dataclass(frozen=True)
class CloudScale:
    """The scale a cloud's own points support, measured on its dominant surface across ``up``.

    Attributes:
        floor_m: the least qD they support: max(spacing_m, NOISE_CELLS x noise_m), metres.
        spacing_m: the cell size at which the layer's occupied cells are FLOOR_HELD of its
            footprint (the area it covers in cells FOOTPRINT_CELLS times larger), metres.
        noise_m: the layer's robust sigma along up (1.4826 MAD), metres.
        level_m: the layer's median height along up, metres.
        layer_points: the points in the layer (within 3 sigma of its level).
        measured_points: the points measured (the cloud, or the streamed path's frame sample).
    """

    floor_m: float
    spacing_m: float
    noise_m: float
    level_m: float
    layer_points: int
    measured_points: int

    def to_json(self) -> dict:
        return {"floor_m": self.floor_m, "spacing_m": self.spacing_m, "noise_m": self.noise_m,
                "level_m": self.level_m, "layer_points": self.layer_points,
                "measured_points": self.measured_points}


def _dominant_layer(h: np.ndarray) -> tuple[float, float, np.ndarray] | None:
    """(level, robust sigma, mask) of the densest layer of the heights ``h`` (N,): the peak bin of
    a LAYER_BINS histogram over their 0.1-99.9 % range, then the median and MAD of the heights
    within 3 sigma of it, iterated (at least a bin either side: an exact plane has sigma 0)."""
    lo, hi = np.quantile(h, [0.001, 0.999])
    if not hi > lo:
        return None
    width = float(hi - lo) / LAYER_BINS
    counts, edges = np.histogram(h, bins=LAYER_BINS, range=(float(lo), float(hi)))
    peak = int(np.argmax(counts))
    level, half, sigma = 0.5 * float(edges[peak] + edges[peak + 1]), 2.0 * width, 0.0
    for _ in range(16):
        near = h[np.abs(h - level) <= half]
        if near.size < MIN_LAYER_POINTS:
            return None
        level = float(np.median(near))
        sigma = 1.4826 * float(np.median(np.abs(near - level)))
        new = max(3.0 * sigma, width)
        if abs(new - half) <= 1e-6 * half:
            break
        half = new
    return level, sigma, np.abs(h - level) <= half


def _covered_m2(uv: np.ndarray, origin: np.ndarray, cell_m: float) -> float:
    """The area of the cells of size ``cell_m`` (grid at ``origin``) that hold any of ``uv`` (M, 2)."""
    ij = np.floor((uv - origin) / cell_m).astype(np.int64)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    return float(np.unique(key).size) * cell_m * cell_m


def measured_scale(points, *, up) -> CloudScale | None:
    """The least qD a cloud's points support, from its dominant surface across ``up``.

    The surface is the densest layer of the points' heights along ``up`` (a turntable's table
    top; :func:`_dominant_layer`), its points within 3 sigma of it. Its noise is their robust
    sigma. Its spacing is found on a ladder of cell sizes (its extent / 8, shrinking by
    2^(1/LADDER_STEPS)): the share of its footprint (the area its points cover in cells
    FOOTPRINT_CELLS times larger, which span the gaps between a scanner's lines as the gap
    closing, 5 qD, does) that cells of that size hold points in falls as the cells shrink below
    the lines' spacing; the spacing is where it crosses FLOOR_HELD (log-interpolated). Every
    length is the cloud's (its heights' range, the layer's extent), so a cloud shrunk by s has
    its scale shrunk by s.

    Args:
        points: (N, 3) finite points, metres.
        up: (3,) the direction across the surface (a turntable's axis).

    Returns:
        The :class:`CloudScale`, or None where no layer of MIN_LAYER_POINTS points stands out.
    """
    p = np.asarray(points, np.float64)
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    if len(p) < MIN_LAYER_POINTS:
        return None
    h = p @ u
    layer = _dominant_layer(h)
    if layer is None:
        return None
    level, sigma, mask = layer
    a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    uv = p[mask] @ np.stack([a, np.cross(u, a)], axis=1)
    origin = uv.min(axis=0)
    extent = float(np.max(uv.max(axis=0) - origin))
    if not extent > 0:
        return None
    step = 2.0 ** (1.0 / LADDER_STEPS)
    far = round(math.log2(FOOTPRINT_CELLS) * LADDER_STEPS)  # ladder steps to the footprint's cells
    cells = [extent / 8.0 / step ** k for k in range(far + 64 * LADDER_STEPS // 4 + 1)]
    covered: dict[int, float] = {}

    def share(k: int) -> float:
        for j in (k, k - far):
            if j not in covered:
                covered[j] = _covered_m2(uv, origin, cells[j])
        return covered[k] / covered[k - far]

    previous = share(far)
    if previous < FLOOR_HELD:
        return None  # no scale at which the layer fills its footprint: not a surface
    spacing = None
    for k in range(far + 1, len(cells)):
        now = share(k)
        if now < FLOOR_HELD:
            t = (previous - FLOOR_HELD) / (previous - now) if previous > now else 0.0
            spacing = cells[k - 1] / step ** t
            break
        previous = now
    if spacing is None:
        return None
    return CloudScale(floor_m=max(spacing, NOISE_CELLS * sigma), spacing_m=spacing, noise_m=sigma, level_m=level,
                      layer_points=int(np.count_nonzero(mask)), measured_points=len(p))


def floored_settings(settings, points):
    """(settings, why): ``settings`` with qD raised to the cloud's :func:`measured_scale` floor
    where it asks for a floor (``settings.qd_floor``: an object's default qD; ``settings.up``
    the direction to measure across) and the floor is above qD, the lengths derived from qD
    derived again (:meth:`LevelSettings.with_qd`); else ``settings`` itself. ``why``: None where
    no floor was asked for, else summary.json's record: the default qD, the measured scale
    (:meth:`CloudScale.to_json`, or None), whether qD was raised, and the qD taken."""
    if not settings.qd_floor or settings.up is None:
        return settings, None
    scale = measured_scale(points, up=settings.up)
    raised = scale is not None and scale.floor_m > settings.qd_m
    out = settings.with_qd(scale.floor_m) if raised else settings
    why = {"default_qd_m": settings.qd_m, "qd_m": out.qd_m, "raised": raised,
           "measured": None if scale is None else scale.to_json(),
           "rule": (f"qD >= the cell size whose cells hold points in {FLOOR_HELD:g} of the dominant surface's "
                    f"footprint (cells {FOOTPRINT_CELLS} x larger), and >= {NOISE_CELLS:g} x its noise")}
    return out, why


def floor_note(why: dict | None) -> str | None:
    """One line on the qD :func:`floored_settings` took and why (for the log), or None."""
    if why is None:
        return None
    m = why["measured"]
    if m is None:
        return f"qD {why['qd_m'] * 1e3:.3g} mm (the default: no dominant surface to measure a floor on)"
    what = (f"its dominant surface (level {m['level_m'] * 1e3:.3g} mm, {m['layer_points']} points): lines fill "
            f"cells of {m['spacing_m'] * 1e3:.3g} mm, noise {m['noise_m'] * 1e3:.3g} mm")
    if why["raised"]:
        return (f"qD {why['qd_m'] * 1e3:.3g} mm: the default {why['default_qd_m'] * 1e3:.3g} mm raised to the "
                f"floor of {what}")
    return f"qD {why['qd_m'] * 1e3:.3g} mm (the default; the floor of {what}, is {m['floor_m'] * 1e3:.3g} mm)"
