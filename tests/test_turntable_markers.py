"""Issue 30, item 1: a turntable's axis from loose markers as real captures show them.

The real hobby table's markers are printed on paper, seen obliquely and a few pixels across, and
their IPPE poses flip. The simulated owner of sim/captures.py (real_diy_device, REAL_LOOK): the
webcam 0.45 m from the axis looking down 20 degrees, 20 mm markers (about 25 x 10 px), the
print blurred and grained, the optics blurred, sensor noise, a JPEG, and a table whose steps
are not all alike (0.05 deg). The clean kind (issue 22's captures) is tests/test_calibrate_diy.py.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from lvlgpu.calibrate.board import parse_board
from lvlgpu.calibrate.markers import MarkerSpec, detect_markers, marker_poses
from lvlgpu.calibrate.turntable import Track, fit_marker_circles, fit_rotation
from lvlgpu.cli.main import main
from lvlgpu.config import load_calibration
from lvlgpu.sim.captures import REAL_LOOK, diy_captures, real_diy_device, render_table_view

BOARD = "chessboard:8x6:0.02"
AXIS_EVERY = 4            # 80 views of 4.5 deg, a whole turn: as the real captures
VIEWS = 80
JITTER_DEG = 0.05


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)) / np.linalg.norm(a) / np.linalg.norm(b))))


@pytest.fixture(scope="module")
def real_like(tmp_path_factory):
    """The messy captures (camera/ and axis/) and `lvlgpu calibrate` on them: (device, table,
    captures, calibration.toml)."""
    device, table = real_diy_device()
    root = tmp_path_factory.mktemp("real_like")
    caps = diy_captures(root / "captures", device, table, parse_board(BOARD), margin_m=0.025,
                        camera_views=10, laser_views=0, axis_views=VIEWS, axis_every=AXIS_EVERY,
                        look=REAL_LOOK, angle_jitter_deg=JITTER_DEG)
    out = root / "out" / "calibration.toml"
    markers = f"DICT_4X4_50:{table.marker_side_m}"
    assert main(["-q", "calibrate", str(caps), "--board", BOARD, "--markers", markers,
                 "--baseline-m", "0.1", "-o", str(out)]) == 0  # no laser views: the ideal sheet
    return device, table, caps, out


def _tracks(device, caps, spec):
    tracks = {}
    k, d = device.camera_matrix, device.distortion
    for i, path in enumerate(sorted((caps / "axis").glob("*.png"))):
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        for mid, corners in detect_markers(grey, spec).items():
            tr = tracks.setdefault(mid, Track(f"marker {mid}", spec.object_points(), np.zeros((1, 3)),
                                              spec.object_points()))
            tr.image_points[i] = corners
            tr.poses[i] = [(r, t) for r, t, _ in marker_poses(corners, spec, k, d)]
    return [tracks[m] for m in sorted(tracks)]


@pytest.mark.slow
def test_captures_are_as_messy_as_real_ones(real_like):
    """Small oblique markers (their short sides 8-12 px), some IPPE first poses flipped (their
    normal far off the table's, against the truth), and views where a marker is not found."""
    device, table, caps, _ = real_like
    spec = MarkerSpec("DICT_4X4_50", table.marker_side_m)
    tracks = _tracks(device, caps, spec)
    short, flips, seen = [], 0, 0
    up = np.asarray(table.axis)
    for tr in tracks:
        for v, cands in tr.poses.items():
            c = tr.image_points[v]
            short.append(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).min())
            seen += 1
            flips += _angle_deg(cands[0][0][:, 2], up) > 10.0
    assert np.median(short) < 17 and np.percentile(short, 10) < 12
    assert flips >= 3
    assert seen < 0.9 * 4 * VIEWS  # far-side markers are lost in some views


@pytest.mark.slow
def test_axis_from_real_like_markers(real_like):
    """Must show: the axis within 0.1 deg and its point within 0.5 mm; the step measured within
    0.05 %; the circles' check reported (centres within a millimetre of each other, one plane to
    0.3 mm, the flips resolved, the irregular steps seen)."""
    _, table, _, out = real_like
    got = load_calibration(out)
    assert _angle_deg(got.head_axis, table.axis) < 0.1
    assert np.linalg.norm(np.subtract(got.head_center_m, table.center_m)) < 0.0005
    ax = json.loads(out.with_suffix(".json").read_text())["axis"]
    assert abs(ax["step_measured_deg"] / (AXIS_EVERY * table.step_deg) - 1) < 0.0005
    circles = ax["circles"]
    assert sorted(c["object"] for c in circles["circles"]) == sorted(f"marker {m[0]}" for m in table.markers)
    assert circles["centre_spread_mm"] < 1.0 and circles["plane_spread_mm"] < 0.3
    assert circles["ippe_flips_resolved"] >= 3
    # the table's steps were 0.05 deg irregular: the free angles see it (noise adds to it)
    assert JITTER_DEG * 0.8 < circles["step_irregularity_deg"] < 0.25
    radii = sorted(c["radius_mm"] for c in circles["circles"])
    truth = sorted(math.hypot(x, y) * 1e3 for _, x, y, _ in table.markers)
    assert np.allclose(radii, truth, atol=0.5)


@pytest.mark.slow
def test_flips_resolved_whatever_ippe_puts_first(real_like):
    """Each observation's two IPPE poses in either order: the same fit (the flip is resolved by
    the table plane, not by which pose IPPE calls best)."""
    device, table, caps, _ = real_like
    spec = MarkerSpec("DICT_4X4_50", table.marker_side_m)
    tracks = _tracks(device, caps, spec)
    step = AXIS_EVERY * table.step_deg
    a, _ = fit_marker_circles(tracks, step, device.camera_matrix, device.distortion)
    for tr in tracks:
        tr.poses = {v: c[::-1] for v, c in tr.poses.items()}
    b, rep = fit_marker_circles(tracks, step, device.camera_matrix, device.distortion)
    assert _angle_deg(a.axis, b.axis) < 1e-6 and np.linalg.norm(a.center_m - b.center_m) < 1e-8
    # taking IPPE's first pose as it comes (no resolution) is what the resolution prevents
    flipped = sum(_angle_deg(c[0][0][:, 2], table.axis) > 10.0 for tr in tracks for c in tr.poses.values())
    assert flipped > 0.5 * sum(len(tr.poses) for tr in tracks)


@pytest.mark.slow
def test_a_misread_marker_is_left_out(real_like):
    """One observation misread (another marker's corners taken for this one's, 12 px away: off
    its circle): left out, and the axis stays within the targets."""
    device, table, caps, _ = real_like
    spec = MarkerSpec("DICT_4X4_50", table.marker_side_m)
    tracks = _tracks(device, caps, spec)
    k, d = device.camera_matrix, device.distortion
    tr = tracks[0]
    v = sorted(tr.poses)[3]
    c = tr.image_points[v].copy()
    c = c + np.array([12.0, 0.0])
    tr.image_points[v] = c
    tr.poses[v] = [(r, t) for r, t, _ in marker_poses(c, spec, k, d)]
    fit = fit_rotation(tracks, AXIS_EVERY * table.step_deg, k, d, mount="turntable")
    left = fit.circles["misread_left_out"] + fit.circles["outliers_left_out"]
    assert left >= 1
    assert any(n == tr.name and vv == v and not used for n, vv, _, used in fit.observations)
    assert _angle_deg(fit.axis, table.axis) < 0.1
    assert np.linalg.norm(fit.center_m - np.asarray(table.center_m)) < 0.0005


def test_real_look_markers_are_found_enlarged():
    """The detector finds the small oblique markers that OpenCV's default parameters miss: on
    eight views of the real-like table, at least twice as many."""
    device, table = real_diy_device()
    spec = MarkerSpec("DICT_4X4_50", table.marker_side_m)
    plain = cv2.aruco.ArucoDetector(spec.aruco_dictionary(), cv2.aruco.DetectorParameters())
    ours = theirs = 0
    for i in range(8):
        rgb = render_table_view(device, table, math.radians(45.0 * i), rng=np.random.default_rng(i),
                                look=REAL_LOOK)
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        found = detect_markers(grey, spec)
        assert set(found) <= {m[0] for m in table.markers}
        ours += len(found)
        _, ids, _ = plain.detectMarkers(grey)
        theirs += 0 if ids is None else len(ids)
    assert ours >= 2 * max(theirs, 1) and ours >= 12
