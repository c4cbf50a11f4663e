"""A rotary scan's cloud straight from the laser's truth: one line of points per frame, each
point's frame and row kept, without rendering or triangulating images.

The scan lines are where the laser sheet meets the room (:func:`lvlgpu.sim.render.laser_rows`), so
the cloud has exactly the structure the rangefinder gives (sparse vertical lines 360/K degrees
apart, dense along each line), and the depth noise a camera's sub-pixel error gives
(D = h f / u: a stripe found ``noise_px`` off moves the point along its ray by D^2 / (h f) per
pixel). Tests sweep head positions with it at a fraction of a rendered scan's cost; the rendered
path (:func:`lvlgpu.sim.simulate_scanset`, then ``lvlgpu cloud``) is tested at a few of them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from lvlgpu.config import ScanSetConfig
from lvlgpu.sim.raycast import cast
from lvlgpu.sim.room import PLANE_AXES, Room


@dataclass(frozen=True)
class ScanLines:
    """A scan-line cloud: (N, 3) points, (N,) frame and row, (N,) true surface id."""

    points: np.ndarray
    frame: np.ndarray
    row: np.ndarray
    surface_id: np.ndarray


def scan_lines(room: Room, config: ScanSetConfig, *, noise_px: float = 0.1, f_px: float | None = None,
               seed: int = 0) -> ScanLines:
    """The scan's laser points, frame by frame, with depth noise.

    Args:
        room: the scene.
        config: camera, laser, head position and start angle, steps (the nominal angles).
        noise_px: standard deviation of the stripe's sub-pixel position error.
        f_px: the focal length (px) the noise is scaled with (default the config's camera; give
            a full-size camera's to keep its depth precision with fewer rows).
        seed: seeds the noise.
    """
    rng = np.random.default_rng([seed, 0x11AE])
    cam = config.camera
    h = config.laser.baseline_m
    f = cam.f_px if f_px is None else float(f_px)
    pos = np.asarray(config.scan.position_m, np.float64)
    phi = np.radians(np.asarray(config.scan.angles_deg(), np.float64))
    k_n, rows_n = len(phi), cam.height_px
    # every frame's rows at once (laser_rows' geometry: the sheet through the laser at P + h r,
    # spanned by the view direction d and z; a row's ray is d + b z)
    d = np.stack([-np.cos(phi), -np.sin(phi), np.zeros(k_n)], 1)
    r = np.stack([-np.sin(phi), np.cos(phi), np.zeros(k_n)], 1)
    b = (cam.cy - np.arange(rows_n, dtype=np.float64)) / cam.f_px
    origin = np.repeat(pos + h * r, rows_n, axis=0)
    dirs = (d[:, None, :] + b[None, :, None] * np.array([0.0, 0.0, 1.0])).reshape(-1, 3)
    t, sid = cast(room, origin, dirs)
    returns = np.array([x.laser_return for x in room.surfaces] + [False])
    hit = np.isfinite(t) & returns[sid]
    with np.errstate(invalid="ignore", divide="ignore"):
        hit &= cam.cx + h * cam.f_px / t <= cam.width_px - 0.5  # the stripe inside the image
    idx = np.flatnonzero(hit)
    pts = origin[idx] + t[idx, None] * dirs[idx]
    t_cam, _ = cast(room, pos, pts - pos)  # the camera sees the point: nothing nearer on its ray
    seen = t_cam >= 1.0 - 1e-7
    idx, depth = idx[seen], t[idx[seen]]
    noisy = h * f / (h * f / depth + noise_px * rng.standard_normal(len(idx)))
    return ScanLines(origin[idx] + noisy[:, None] * dirs[idx], (idx // rows_n).astype(np.int32),
                     (idx % rows_n).astype(np.int32), sid[idx].astype(np.int32))


def covered_bands_m2(lines: ScanLines, room: Room, surface_id: int, *, max_gap_m: float = 0.35,
                     min_height_m: float = 0.1, line_cap_m: float = 0.0) -> list[float]:
    """The areas of a wall the scan lines cover, as the level images' gap closing reads them
    (:func:`lvlgpu.planes.elements.close_scan_gaps`): between each two neighbouring lines on the
    wall at most ``max_gap_m`` apart (the closing's limit of 0.25 m of empty cells and the two
    cells a noisy line can take, at the defaults), the band both lines span (a trapezoid of
    their heights). One area per band (lines farther apart, a door between them, or lines
    shorter than ``min_height_m`` on the wall -- slivers beside a window, which a level image
    removes as thin parts -- start another), largest first. Walls only (vertical surfaces).

    ``line_cap_m`` (a rotary scan's cloud, whose frames say which lines are neighbours: the
    closing's cap on the gap between adjacent frames, :func:`lvlgpu.planes.extract.line_cap_px`,
    plus the two cells): two lines of adjacent frames (k, k + 1) at most this far apart also
    join, whatever the gap (the surface between them was swept continuously); and the band
    reaches the room's corner from the wall's first or last line where that line is at most this
    far from it and at most twice the spacing of the last two lines (the next frame's line lies
    on the wall met there; a door between the last line and the corner is wider)."""
    s = room.surfaces[surface_id]
    along = [a for a in PLANE_AXES[s.axis] if a != 2][0]
    on = lines.surface_id == surface_id
    segs = []
    for k in np.unique(lines.frame[on]):
        sel = on & (lines.frame == k)
        p, row = lines.points[sel], lines.row[sel]
        if len(p) < 2:
            continue
        # the line's height on the wall: its runs of consecutive rows (a window splits it)
        cut = np.flatnonzero(np.diff(row) > 1) + 1
        height = sum(float(np.ptp(z)) for z in np.split(p[:, 2], cut))
        segs.append((float(np.median(p[:, along])), height, int(k)))
    segs.sort()
    bands, area, first, last = [], 0.0, False, False  # first/last: the bands hold the wall's end lines
    for i, ((s0, h0, k0), (s1, h1, k1)) in enumerate(zip(segs, segs[1:])):
        joined = s1 - s0 <= max_gap_m or (abs(k1 - k0) == 1 and s1 - s0 <= line_cap_m)
        if joined and min(h0, h1) >= min_height_m:
            area += (s1 - s0) * 0.5 * (h0 + h1)
            first |= i == 0
            last = i == len(segs) - 2
        elif area > 0.0:
            bands.append(area)
            area = 0.0
    if area > 0.0:
        bands.append(area)
    if line_cap_m > 0.0 and bands:
        lo, hi = room.extent_m[along]
        (s0, h0, _), (s1, h1, _) = segs[0], segs[-1]
        # as far as the closing reaches a corner: within the cap and twice the last lines' spacing
        reach0 = min(line_cap_m, 2.0 * (segs[1][0] - s0) + 0.05)
        reach1 = min(line_cap_m, 2.0 * (s1 - segs[-2][0]) + 0.05)
        if first and s0 - lo <= reach0:
            bands[0] += (s0 - lo) * h0
        if last and hi - s1 <= reach1:
            bands[-1] += (hi - s1) * h1
    return sorted(bands, reverse=True)


def random_heads(room: Room, n: int, *, seed: int, margin_m: float = 0.7,
                 height_m: tuple[float, float] = (1.0, 1.5)) -> list[tuple[tuple[float, float, float], float]]:
    """n random (head position, start angle in degrees): ``margin_m`` from the walls (a tripod's
    head), ``height_m`` high, outside the furniture. The draw the position sweeps share
    (tests/test_scan_positions.py, scripts/bench_jax_shapes.py)."""
    rng = np.random.default_rng(seed)
    (x0, x1), (y0, y1), _ = room.extent_m
    out = []
    while len(out) < n:
        pos = (float(rng.uniform(x0 + margin_m, x1 - margin_m)),
               float(rng.uniform(y0 + margin_m, y1 - margin_m)), float(rng.uniform(*height_m)))
        angle = float(rng.uniform(0.0, 360.0))
        try:
            room.check_inside(pos)
        except Exception:  # noqa: BLE001 - inside a piece of furniture: draw again
            continue
        out.append((pos, angle))
    return out


def at_head(config: ScanSetConfig, position_m, start_angle_deg: float = 0.0) -> ScanSetConfig:
    """``config`` with its head at ``position_m`` and its turn starting at ``start_angle_deg``."""
    return dataclasses.replace(config, scan=dataclasses.replace(
        config.scan, position_m=tuple(float(v) for v in position_m), start_angle_deg=float(start_angle_deg)))


def on_surface(record: dict, surface, max_m: float = 0.05) -> bool:
    """Whether a planes.json record lies on one of the room's axis-aligned surfaces: its normal
    along the surface's axis, its plane within ``max_m``."""
    n = np.zeros(3)
    n[surface.axis] = 1.0
    dot = float(np.dot(record["normal"], n))
    return abs(abs(dot) - 1.0) < 2e-3 and abs(math.copysign(1.0, dot) * record["offset_m"] - surface.offset_m) < max_m


def corner_band_m2(lines: ScanLines, room: Room, surface) -> float:
    """The band the scan lines span on a wall from corner to corner (the truth: each line's
    height, interpolated between lines and held to the corners), m^2; 0 with fewer than 2 lines."""
    along = 1 - surface.axis
    on = lines.surface_id == surface.id
    segs = sorted((float(np.median(lines.points[on & (lines.frame == k), along])),
                   float(np.ptp(lines.points[on & (lines.frame == k), 2]))) for k in np.unique(lines.frame[on]))
    if len(segs) < 2:
        return 0.0
    pos, height = np.array(segs).T
    lo, hi = room.extent_m[along]
    x = np.linspace(lo, hi, 4001)
    return float(np.trapezoid(np.interp(x, pos, height), x))
