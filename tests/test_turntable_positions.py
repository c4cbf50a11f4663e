"""Turntable scans across object placements (issue 21's sweep, for the turntable mount): every
face of a box on the table that the stripe covers is found with its area, and nothing large lies
off the table's surfaces.

The clouds come from the laser's truth (:func:`lvlgpu.sim.turntable.turntable_lines`: the
turntable preset's 320 steps, one point per camera row, table frame, depth noise of a 0.1 px
stripe error), a box of random size standing at a random place and yaw on the table, the table
starting at a random angle: 20 draws.

In metres, at the defaults ``lvlgpu run`` takes for a turntable (:func:`lvlgpu.planes.scale.object_defaults`
of the rig's working volume, radius 12.5 cm: qD 1 mm, min area 1 cm^2; every other length derives from
qD; an object's planes bend at most 5 degrees across them):

- every box face the stripe covers by >= 2 cm^2 is found, its area within 30 % of its covered band
  (between neighbouring frames' lines at most the closing's cap, 4 x the gap limit, + two cells
  apart, as for a room's walls);
- the table top is one plane within 0.2 degrees of the axis, its area within 5 % of the visible
  disc (the table's disc less the box's footprint);
- at most 3 cm^2 in all lies off a true surface in planes >= 1 cm^2 (the table's top and the box's
  faces: normal within 2 degrees, the centre within 2 qD of the plane). Measured: none at any of
  the 20 placements (the table top within -0.05..+0.74 % of the visible disc). The table's rim is a cylinder 1.2 cm deep: the
  level frames' slabs cut strips of 2-3 cm^2 off it where it is tangent to them (its normals make
  no family, :func:`lvlgpu.levels.frame._spread_mode`, but the box's families' slabs touch it). Those
  lie on the rim and are counted apart: none (their surface bends 10-15 deg across them, over the
  elements' 5 deg, :func:`lvlgpu.planes.elements.bending_deg`; 4-6 a placement before that test).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lvlgpu.config import LevelSettings
from lvlgpu.planes.elements import scan_max_gap_m
from lvlgpu.planes.extract import LINE_CAP, extract_planes
from lvlgpu.planes.scale import OBJECT_MAX_BEND_DEG, object_defaults
from lvlgpu.sim.turntable import BOX_FACES, SURFACE_NAMES, TABLE, TurntableScene, turntable_config, turntable_lines

QD_M, MIN_AREA_M2 = object_defaults(radius_m=turntable_config().scan.working_radius_m
                                    or turntable_config().calibration.working_radius_m)
MIN_COVERED_M2 = 2.0 * MIN_AREA_M2
AREA_TOLERANCE = 0.30
OFF_SURFACE_M2 = MIN_AREA_M2
ON_PLANE_M = 2.0 * QD_M
TABLE_TILT_DEG = 0.2
TABLE_AREA_TOLERANCE = 0.05
MAX_RIM_STRIPS = 0
OFF_SURFACE_BUDGET_M2 = 3.0 * MIN_AREA_M2
# the sheet holds the table's axis, so a side whose plane passes d from the axis is met at
# sin(angle) = d / (distance along the face): its lines' spacing grows as 1 / sin^2 along it and
# the far part is past the gap closing's reach (4 mm from the axis: a 7.6 cm side found at 15 of
# 22-27 cm^2); this margin is the turntable's WALL_MARGIN_M
AXIS_MARGIN_M = 0.01
COS_2_DEG = math.cos(math.radians(2.0))  # a plane's normal within 2 degrees of its surface's
LINE_CELLS_M = 2.0 * QD_M  # a noisy line takes up to two cells (as tests/test_scan_positions.py)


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


def _on_rim(record, scene) -> bool:
    """The record is a strip of the table's rim (the cylinder r = R, z in [-depth, 0]): a
    horizontal normal, the plane tangent to the cylinder (|offset| = R) and its outline's centre on
    the cylinder, within ON_PLANE_M."""
    centre = np.asarray(record["boundary_m"][0]).mean(axis=0)
    return bool(abs(record["normal"][2]) < math.sin(math.radians(2.0))
                and abs(abs(record["offset_m"]) - scene.table_radius_m) <= ON_PLANE_M
                and abs(math.hypot(centre[0], centre[1]) - scene.table_radius_m) <= ON_PLANE_M
                and -scene.rim_depth_m - ON_PLANE_M <= centre[2] <= ON_PLANE_M)


def _visible_disc_m2(scene) -> float:
    """The table top the camera can see: its disc less the box's footprint."""
    return math.pi * scene.table_radius_m ** 2 - scene.box_size_m[0] * scene.box_size_m[1]


def _problems(scene, lines, records, max_gap_m: float) -> list[str]:
    """What the criteria find wrong with one placement's planes (metres; empty: none)."""
    bad = []
    for code in BOX_FACES:
        n, off, _, _ = _face_frame(scene, code)
        # neighbouring frames' lines join up to the closing's cap (line_cap_px), as for a room's
        # walls (tests/test_scan_positions.py); the bands here are of neighbouring frames only
        bands = covered_bands_m2(lines, scene, code, max_gap_m=LINE_CAP * max_gap_m + LINE_CELLS_M)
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
    top = [p for p in records if abs(p["normal"][2]) >= math.cos(math.radians(TABLE_TILT_DEG))
           and abs(p["offset_m"]) <= ON_PLANE_M]
    disc = _visible_disc_m2(scene)
    if len(top) != 1 or abs(top[0]["area_m2"] - disc) > TABLE_AREA_TOLERANCE * disc:
        bad.append(f"table top: {[round(p['area_m2'] * 1e4, 1) for p in top]} cm^2 within {TABLE_TILT_DEG} deg, "
                   f"visible disc {disc * 1e4:.1f}")
    rim, off_m2, off = 0, 0.0, []
    for p in records:
        if p["area_m2"] < OFF_SURFACE_M2:
            continue
        centre = np.asarray(p["boundary_m"][0]).mean(axis=0)
        if any(abs(float(np.dot(p["normal"], n))) > COS_2_DEG and abs(centre @ n - off) < ON_PLANE_M
               for _, n, off in _true_surfaces(scene)):
            continue
        if _on_rim(p, scene):
            rim += 1
            continue
        off_m2 += p["area_m2"]
        off.append(f"{p['area_m2'] * 1e4:.1f} cm^2 off every surface: normal {np.round(p['normal'], 3).tolist()}")
    if off_m2 >= OFF_SURFACE_BUDGET_M2:
        bad += off
    if rim > MAX_RIM_STRIPS:
        bad.append(f"{rim} strips of the rim")
    return bad


def _sweep(placements) -> dict:
    settings = LevelSettings(qd_m=QD_M, min_area_m2=MIN_AREA_M2, max_bend_deg=OBJECT_MAX_BEND_DEG)
    failures = {}
    for k, (scene, start) in enumerate(placements):
        lines = turntable_lines(_config(start), scene, seed=k)
        result = extract_planes(lines.points, settings=settings, scan=(lines.frame, lines.row))
        gap = scan_max_gap_m(settings.max_gap_m, lines.frame)
        bad = _problems(scene, lines, result.records, gap)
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


def test_defaults_are_an_objects():
    """The rig's working volume (radius 12.5 cm) gives qD 1 mm and 1 cm^2 (issue 31)."""
    assert QD_M == pytest.approx(0.001) and MIN_AREA_M2 == pytest.approx(1e-4)


def test_one_placement_in_metres():
    """One box, at the defaults, in metres: its top and every face it turns to the camera, and the
    table top level within 0.2 degrees, its area within 5 % of the visible disc."""
    failures = _sweep(_placements(1, seed=3))
    assert not failures, failures


@pytest.mark.slow
def test_every_covered_face_found_across_20_placements():
    failures = _sweep(_placements(20, seed=21))
    assert not failures, failures
