"""Turntable scans across object placements (issue 21's sweep, for the turntable mount): every
face of a box on the table that the stripe covers is found with its area, and nothing large lies
off the table's surfaces.

The clouds come from the laser's truth (:func:`lvlgpu.sim.turntable.turntable_lines`: the
turntable preset's 320 steps, one point per camera row, table frame, depth noise of a 0.1 px
stripe error), a box of random size standing at a random place and yaw on the table, the table
starting at a random angle: 20 draws.

Scaled thresholds. The box is 3-8 cm wide, a room's walls are metres: the scene is a room at
S = 1/30. The planes pipeline's lengths are a room's (qD 5 cm, level separation 0.1 m, the frame
search's 0.1-0.6 m voxels and 2 cm bins), so the table-frame cloud runs in units of S metres
(every length x 30, the default LevelSettings), which is every length threshold x S. In the
object's own metres:

- every box face the stripe covers by >= 2 S^2 m^2 = 22.2 cm^2 is found, its area within 30 % of
  its covered band (between neighbouring lines at most the gap closing's limit + two cells apart,
  as for a room's walls);
- nothing >= 1 S^2 m^2 = 11.1 cm^2 lies off a true surface (the table's top and the box's faces:
  normal within 2 degrees, the centre within 5 S cm = 1.7 mm of the plane).

At S = 1/40 (qD 1.25 mm) a box's top, seen 5-7 degrees from grazing by the camera 10 cm above
the table, holds under 0.5 points a cell (the rows lie 2-3 mm apart along its lines), and the
density rule drops it at 2 of 20 draws.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lvlgpu.config import LevelSettings
from lvlgpu.planes.elements import scan_max_gap_m
from lvlgpu.planes.extract import extract_planes
from lvlgpu.sim.turntable import BOX_FACES, SURFACE_NAMES, TABLE, TurntableScene, turntable_config, turntable_lines

S = 1.0 / 30.0  # the scene's scale against a room
MIN_COVERED_M2 = 2.0 * S * S
AREA_TOLERANCE = 0.30
OFF_SURFACE_M2 = 1.0 * S * S
ON_PLANE_M = 0.05 * S
# the sheet holds the table's axis, so a side whose plane passes d from the axis is met at
# sin(angle) = d / (distance along the face): its lines' spacing grows as 1 / sin^2 along it and
# the far part is past the gap closing's reach (4 mm from the axis: a 7.6 cm side found at 15 of
# 22-27 cm^2); this margin is the turntable's WALL_MARGIN_M
AXIS_MARGIN_M = 0.01
COS_2_DEG = math.cos(math.radians(2.0))  # a plane's normal within 2 degrees of its surface's
LINE_CELLS_M = 0.1 * S  # a noisy line takes up to two cells (as tests/test_scan_positions.py)


def _placements(n: int, seed: int, scene: TurntableScene = TurntableScene()):
    """n random boxes (3-8 cm by 3-8 cm, 3-6 cm high) standing wholly on the table, yaw and the
    table's start angle uniform, no side's plane within AXIS_MARGIN_M of the axis."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        size = (float(rng.uniform(0.03, 0.08)), float(rng.uniform(0.03, 0.08)), float(rng.uniform(0.03, 0.06)))
        r = float(rng.uniform(0.0, scene.table_radius_m - 0.5 * math.hypot(size[0], size[1]) - 0.005))
        if r < 0:
            continue
        a = float(rng.uniform(0.0, 2.0 * math.pi))
        box = dataclasses.replace(scene, objects=("box",), box_xy_m=(r * math.cos(a), r * math.sin(a)),
                                  box_size_m=size, box_yaw_deg=float(rng.uniform(0.0, 360.0)))
        start = float(rng.uniform(0.0, 360.0))
        if min(abs(off) for _, off in box.box_faces().values()) < AXIS_MARGIN_M:
            continue  # a side whose plane nearly holds the axis: the sheet sweeps it edge-on
        out.append((box, start))
    return out


def _config(start_deg: float):
    config = turntable_config()
    return dataclasses.replace(config, scan=dataclasses.replace(config.scan, start_angle_deg=start_deg))


def _face_frame(scene, code):
    """(normal, offset, (u, w) in-plane unit axes) of a box face."""
    n, off = scene.box_faces()[code]
    u = np.array([1.0, 0.0, 0.0]) if code == 7 else np.cross([0.0, 0.0, 1.0], n)
    return n, off, u / np.linalg.norm(u), np.cross(n, u / np.linalg.norm(u))


GRID_M = 1e-4  # the covered bands' raster, 0.1 mm


def covered_bands_m2(lines, scene, code: int, *, max_gap_m: float) -> list[float]:
    """The bands of a box face the stripe covers: between the lines of each two neighbouring
    frames (a face of a convex box holds one straight segment of a frame's line) at most
    ``max_gap_m`` apart, the quadrilateral of their end points. A turn sweeps a face in up to two
    passes (the sheet holds the axis: the box crosses it on the near and on the far side), so the
    quadrilaterals are joined on a 0.1 mm raster: one area per connected band, largest first."""
    import cv2

    n, off, u, w = _face_frame(scene, code)
    on = lines.surface_id == code
    segs = {}
    for k in np.unique(lines.frame[on]):
        sel = on & (lines.frame == k)
        if np.count_nonzero(sel) < 2:
            continue
        q = lines.points[sel][np.argsort(lines.row[sel])]
        segs[int(k)] = np.array([[q[0] @ u, q[0] @ w], [q[-1] @ u, q[-1] @ w]])
    if not segs:
        return []
    steps = int(lines.frame.max()) + 1
    every = np.concatenate(list(segs.values()))
    lo = every.min(axis=0) - 2 * GRID_M
    shape = tuple(int(v) for v in np.ceil((every.max(axis=0) + 2 * GRID_M - lo) / GRID_M)[::-1])
    raster = np.zeros(shape, np.uint8)
    for k, (a0, a1) in segs.items():
        nxt = segs.get((k + 1) % steps)
        if nxt is None or np.linalg.norm((a0 + a1) / 2 - nxt.mean(axis=0)) > max_gap_m:
            continue
        quad = np.rint((np.stack([a0, a1, nxt[1], nxt[0]]) - lo) / GRID_M).astype(np.int32)
        cv2.fillPoly(raster, [quad], 1)
    n_bands, labels = cv2.connectedComponents(raster, connectivity=8)
    areas = np.bincount(labels.ravel(), minlength=n_bands)[1:] * GRID_M ** 2
    return sorted((float(a) for a in areas), reverse=True)


def _true_surfaces(scene):
    return [(TABLE, np.array([0.0, 0.0, 1.0]), 0.0)] + [(c, n, off) for c, (n, off) in scene.box_faces().items()]


def _on(record, n, off) -> bool:
    """The record's plane is the face n . p = off (its normal may point either way)."""
    dot = float(np.dot(record["normal"], n))
    return abs(dot) > COS_2_DEG and abs(math.copysign(1.0, dot) * record["offset_m"] - off) < ON_PLANE_M


def _problems(scene, lines, records, max_gap_m: float) -> list[str]:
    """What the criteria find wrong with one placement's planes (object metres; empty: none)."""
    bad = []
    for code in BOX_FACES:
        n, off, _, _ = _face_frame(scene, code)
        bands = covered_bands_m2(lines, scene, code, max_gap_m=max_gap_m + LINE_CELLS_M)
        # the bands that must be planes (over min_area at the tolerance's low end) and those that
        # may be (at its high end), as for a room's walls
        covered = sum(a for a in bands if a * (1.0 - AREA_TOLERANCE) > OFF_SURFACE_M2)
        may = sum(a for a in bands if a * (1.0 + AREA_TOLERANCE) > OFF_SURFACE_M2)
        found = [p for p in records if _on(p, n, off)]
        area = sum(p["area_m2"] for p in found)
        if covered >= MIN_COVERED_M2 and (not found or area < (1.0 - AREA_TOLERANCE) * covered
                                          or area > (1.0 + AREA_TOLERANCE) * may):
            bad.append(f"{SURFACE_NAMES[code]}: {covered * 1e4:.1f} cm^2 covered, found "
                       f"{[round(p['area_m2'] * 1e4, 1) for p in found]}")
    for p in records:
        if p["area_m2"] < OFF_SURFACE_M2:
            continue
        centre = np.asarray(p["boundary_m"][0]).mean(axis=0)
        if not any(abs(float(np.dot(p["normal"], n))) > COS_2_DEG and abs(centre @ n - off) < ON_PLANE_M
                   for _, n, off in _true_surfaces(scene)):
            bad.append(f"{p['area_m2'] * 1e4:.1f} cm^2 off every surface: normal {np.round(p['normal'], 3).tolist()}")
    return bad


def _in_object_metres(records) -> list[dict]:
    """planes.json records of the cloud in units of S metres, back in metres."""
    return [dict(r, area_m2=r["area_m2"] * S * S, offset_m=r["offset_m"] * S,
                 boundary_m=[(np.asarray(ring) * S).tolist() for ring in r["boundary_m"]]) for r in records]


def _sweep(placements) -> dict:
    settings = LevelSettings()
    failures = {}
    for k, (scene, start) in enumerate(placements):
        lines = turntable_lines(_config(start), scene, seed=k)
        result = extract_planes(lines.points / S, settings=settings, scan=(lines.frame, lines.row))
        gap = scan_max_gap_m(settings.max_gap_m, lines.frame) * S
        bad = _problems(scene, lines, _in_object_metres(result.records), gap)
        if bad:
            failures[f"box {np.round(scene.box_size_m, 3).tolist()} at {np.round(scene.box_xy_m, 3).tolist()} "
                     f"yaw {scene.box_yaw_deg:.0f} start {start:.0f}"] = bad
    return failures


def test_turntable_lines_lie_on_the_truth():
    """The lines path's points lie on the surfaces they are labelled with (the depth noise of a
    0.1 px stripe: a few tenths of a millimetre), each frame's line is one point per row, and the
    box's faces and the table's top all get lines."""
    from lvlgpu.sim.turntable import surface_distance

    scene, start = _placements(1, seed=3)[0]
    lines = turntable_lines(_config(start), scene)
    dist, code = surface_distance(scene, lines.points)
    assert np.quantile(dist, 0.99) < 5e-4 and np.mean(code == lines.surface_id) > 0.99
    key = lines.frame.astype(np.int64) * 1000 + lines.row
    assert len(np.unique(key)) == len(key)
    assert set(np.unique(lines.surface_id)) >= {TABLE, *BOX_FACES}
    assert int(lines.frame.max()) + 1 == 320


def test_covered_band_of_a_face_is_most_of_its_area():
    """A box's top, swept by a full turn in two passes, is covered by one band of 90-100 % of its
    area (the lines end within a row's step of its edges), counted once, not once a pass."""
    scene, start = _placements(1, seed=3)[0]
    lines = turntable_lines(_config(start), scene)
    bands = covered_bands_m2(lines, scene, 7, max_gap_m=0.01)
    area = scene.box_size_m[0] * scene.box_size_m[1]
    assert len(bands) == 1 and 0.9 * area <= bands[0] <= 1.001 * area, (bands, area)


@pytest.mark.slow
def test_every_covered_face_found_across_20_placements():
    failures = _sweep(_placements(20, seed=21))
    assert not failures, failures
