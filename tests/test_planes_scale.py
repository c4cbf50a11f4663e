"""Issue 31: the planes stage is scale-free. Every length derives from qD (LevelSettings.unit_m =
qD / 5 cm: the frame search's voxels and bins, the level step and separation, gap closing and its
cap, the corner reach, the off-plane tolerance, the dedupe distance, the smallest hole), so a
cloud shrunk by s with qD and min_area shrunk by s and s^2 gives the full-size planes shrunk by s:
the same count, normals within 0.01 degrees, offsets and areas scaled to float rounding.

The full-size planes are checked against the simulator's truth too, so the comparison is not of
an empty result with an empty result."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lvlgpu.config import ROOM_QD_M, LevelSettings
from lvlgpu.planes.extract import extract_planes
from lvlgpu.sim import sample_room_cloud
from lvlgpu.sim.atlanta import rigid_move

SCALES = (1.0 / 40.0, 1.0 / 10.0, 10.0)
MOVE = rigid_move((0.3, -0.5, 0.8), 37.0, (12.0, -3.0, 1.5))
NORMAL_DEG = 0.01
# float rounding: the fixed-point sums (levels, cells, moments) quantise at a power of two of the
# cell, which a scale that is not a power of two moves by up to 2^-21 of a level step; measured
# 1.3e-7 relative on offsets 12 m from the origin, and nanometres on a plane through the origin
OFFSET_REL = 1e-6
AREA_REL = 1e-12


def _scaled(points, s: float, *, qd_m: float = ROOM_QD_M, min_area_m2: float = 1.0, **kw):
    settings = LevelSettings(qd_m=qd_m * s, min_area_m2=min_area_m2 * s * s)
    return extract_planes(points * s, settings=settings, **kw).records


def _assert_scaled(full, small, s: float):
    assert len(small) == len(full), (len(full), len(small), s)
    for p, q in zip(full, small):
        angle = math.degrees(math.acos(min(1.0, abs(float(np.dot(p["normal"], q["normal"]))))))
        assert angle <= NORMAL_DEG, (s, angle)
        assert q["offset_m"] == pytest.approx(p["offset_m"] * s, rel=OFFSET_REL, abs=1e-6 * s)  # 1 um at full size
        assert q["area_m2"] == pytest.approx(p["area_m2"] * s * s, rel=AREA_REL)
        assert q["points"] == p["points"]
        ring_p, ring_q = np.asarray(p["boundary_m"][0]), np.asarray(q["boundary_m"][0])
        assert ring_q.shape == ring_p.shape
        np.testing.assert_allclose(ring_q, ring_p * s, rtol=0, atol=1e-6 * s * max(1.0, np.abs(ring_p).max()))


def _true_planes_found(records, truth, *, min_area_m2: float = 1.0, cos_tol=math.cos(math.radians(1.0))):
    """How many of the truth's planes larger than min_area some record lies on (normal within a
    degree, offset within 2 cm)."""
    hits = 0
    for t in truth["planes"]:
        n, off = np.asarray(t["normal"]), float(t["offset_m"])
        if any(abs(float(np.dot(r["normal"], n))) >= cos_tol
               and abs(math.copysign(1.0, float(np.dot(r["normal"], n))) * r["offset_m"] - off) < 0.02
               for r in records):
            hits += 1
    return hits


@pytest.fixture(scope="module")
def box_room():
    """The box room turned 23 degrees, tilted 4 and moved (``lvlgpu simulate --cloud`` as the
    issue's 1 M-point cloud, at 150 k points)."""
    pts, _, truth = sample_room_cloud(150_000, yaw_deg=23.0, tilt_deg=4.0, seed=0, move=MOVE)
    return pts, truth


@pytest.fixture(scope="module")
def box_room_planes(box_room):
    return _scaled(box_room[0], 1.0)


def test_box_room_full_size_finds_its_seven_planes(box_room, box_room_planes):
    assert len(box_room_planes) == 7
    assert _true_planes_found(box_room_planes, box_room[1]) >= 6


@pytest.mark.parametrize("s", SCALES)
def test_box_room_at_every_scale(box_room, box_room_planes, s):
    _assert_scaled(box_room_planes, _scaled(box_room[0], s), s)


def test_non_orthogonal_room_at_every_scale():
    pts, _, truth = sample_room_cloud(100_000, room="atlanta", noise_m=0.003, seed=3, move=MOVE)
    full = _scaled(pts, 1.0)
    assert len(full) >= 9 and _true_planes_found(full, truth) >= 8
    for s in SCALES:
        _assert_scaled(full, _scaled(pts, s), s)


def test_rotary_scan_cloud_at_every_scale():
    """A rotary scan's lines (frame, row: the scan normals, gap closing by frames, the lines' cap,
    the walls bounded at the corners) at every scale."""
    from lvlgpu.sim.lines import at_head, scan_lines
    from lvlgpu.sim.room import box_room as room_of
    from lvlgpu.sim.scan import sim_config

    room = room_of()
    lines = scan_lines(room, at_head(sim_config(), (2.3, 1.7, 1.4), 17.0), seed=2)
    scan = (lines.frame, lines.row)
    full = _scaled(lines.points, 1.0, scan=scan)
    walls = [r for r in full if abs(r["normal"][2]) < 0.1]
    assert len(walls) >= 4
    for s in SCALES:
        _assert_scaled(full, _scaled(lines.points, s, scan=scan), s)


def test_defaults_at_5_cm_are_the_papers():
    """At qD 5 cm every derived default is today's value exactly (room results unchanged)."""
    from lvlgpu.planes.extract import DEDUPE_M, ON_PLANE_TOL_M

    s = LevelSettings()
    assert (s.qd_m, s.min_area_m2, s.level_step_m, s.max_gap_m, s.min_hole_m2) == (0.05, 1.0, 0.02, 0.25, 0.05)
    assert s.unit_m == 1.0 and DEDUPE_M * s.unit_m == 0.15 and ON_PLANE_TOL_M * s.unit_m == 0.01
    small = LevelSettings(qd_m=0.001)
    assert small.level_step_m == pytest.approx(0.0004) and small.max_gap_m == pytest.approx(0.005)
    assert small.min_hole_m2 == pytest.approx(2e-5)
    # given lengths are kept
    assert LevelSettings(qd_m=0.001, level_step_m=0.01).level_step_m == 0.01


def test_find_frame_is_scale_free(box_room):
    from lvlgpu.levels.frame import find_frame

    pts = box_room[0]
    full = find_frame(pts)
    for s in SCALES:
        got = find_frame(pts * s, min_area_m2=s * s, unit_m=s)
        assert len(got.families) == len(full.families)
        for a, b in zip(full.families, got.families):
            assert abs(float(np.dot(a.normal, b.normal))) >= math.cos(math.radians(1e-4))


def test_shrunk_room_with_room_lengths_is_not_found(box_room):
    """The check can fail: the same shrunk cloud with the lengths kept at a room's (as before this
    issue) loses planes (the frame search's voxels and the level step are as large as the cloud)."""
    s = 1.0 / 40.0
    settings = LevelSettings(qd_m=ROOM_QD_M * s, min_area_m2=s * s, level_step_m=0.02, max_gap_m=0.25,
                             min_hole_m2=0.05)
    from lvlgpu.levels.frame import find_frame

    frame = find_frame(box_room[0] * s, min_area_m2=s * s)  # a room's voxels: 0.1-0.6 m on a 25 cm cloud
    got = extract_planes(box_room[0] * s, settings=settings, frame=frame).records
    assert len(got) < 7


def test_find_rotation_is_scale_free():
    """The paper's R(h, v) search, in units of qD / 5 cm, likewise (the box room turned 23 degrees
    and tilted 4, not moved: R(h, v) takes tilts under 10 degrees)."""
    from lvlgpu.levels.rotation import find_rotation

    pts, _, truth = sample_room_cloud(60_000, yaw_deg=23.0, tilt_deg=4.0, noise_m=0.002, seed=5)
    full = find_rotation(pts)
    assert (full.h_deg, full.v_deg) == pytest.approx(tuple(truth["rotation_deg"]), abs=0.1)
    for s in SCALES:
        got = find_rotation(pts * s, unit_m=s)
        assert (got.h_deg, got.v_deg) == pytest.approx((full.h_deg, full.v_deg), abs=1e-6)
