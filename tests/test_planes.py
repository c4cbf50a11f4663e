"""The planes pipeline on the simulator's rotated room (issue 5 "Must show") and on real clouds."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lvlgpu.config import LevelSettings
from lvlgpu.planes.extract import extract_planes
from lvlgpu.planes.trace import ring_area

QD = 0.05


@pytest.fixture(scope="module")
def room_planes(rotated_room_cloud):
    points, colors, truth = rotated_room_cloud
    return extract_planes(points, colors, settings=LevelSettings(qd_m=QD, min_area_m2=1.0)), truth


def _match(found, t):
    n_t = np.asarray(t["normal"])
    best = None
    for p in found:
        n = np.asarray(p["normal"])
        s = float(np.sign(n @ n_t))
        ang = math.degrees(math.acos(min(1.0, abs(float(n @ n_t)))))
        if ang <= 1.0 and abs(s * p["offset_m"] - t["offset_m"]) <= 0.02:
            best = p
    return best


def _ring_area_3d(ring):
    r = np.asarray(ring)
    return 0.5 * np.linalg.norm(np.cross(r, np.roll(r, -1, axis=0)).sum(axis=0))


def assert_true_planes_found(found, big, match):
    """Every true plane in ``big`` is the record ``match(t)`` (area within 5 % or the half-cell
    band round the outline, with its corner squares; holes right), and nothing else is reported."""
    matched = []
    for t in big:
        p = match(t)
        assert p is not None, f"{t['name']} not found"
        matched.append(p["id"])
        band = 0.5 * QD * p["perimeter_m"] + QD ** 2
        for key in ("area_m2", "total_area_m2"):
            assert abs(p[key] - t[key]) <= max(0.05 * t[key], band), (t["name"], key, p[key], t[key])
        assert p["holes"] == t["holes"], t["name"]
    assert sorted(matched) == list(range(len(found)))  # nothing else reported


def test_every_true_plane_found_and_nothing_else(room_planes):
    result, truth = room_planes
    found = result.records
    big = [t for t in truth["planes"] if t["area_m2"] > 1.0]
    assert len(big) == 7
    assert_true_planes_found(found, big, lambda t: _match(found, t))


def test_hole_counts_window_door_box(room_planes):
    result, truth = room_planes
    by_name = {t["name"]: _match(result.records, t) for t in truth["planes"] if t["area_m2"] > 1}
    assert by_name["wall_south"]["holes"] == 1   # the window
    assert by_name["wall_west"]["holes"] == 0    # the door is a notch
    assert by_name["floor"]["holes"] == 1        # under the box


def test_rings_on_their_plane_with_element_area(room_planes):
    result, _ = room_planes
    for p in result.records:
        n, d = np.asarray(p["normal"]), p["offset_m"]
        assert abs(np.linalg.norm(n) - 1) < 1e-9
        rings = p["boundary_m"]
        assert len(rings) >= 1 + p["holes"]
        for ring in rings:
            r = np.asarray(ring)
            assert np.abs(r @ n - d).max() < 1e-6
            assert not np.allclose(r[0], r[-1])  # closed, last vertex not repeated
        area = _ring_area_3d(rings[0]) - sum(_ring_area_3d(r) for r in rings[1:])
        assert area == pytest.approx(p["area_m2"], rel=0.02)
        assert p["points"] > 1000 and p["rms_m"] < 0.01


def test_result_json_contract(room_planes):
    result, _ = room_planes
    doc = json.loads(json.dumps(result.to_json()))
    assert doc["qd_m"] == QD and doc["min_area_m2"] == 1.0
    keys = {"id", "normal", "offset_m", "area_m2", "total_area_m2", "perimeter_m", "holes", "points",
            "rms_m", "color", "axis", "rotation_deg", "level_m", "family", "boundary_m", "level_image"}
    for i, p in enumerate(doc["planes"]):
        assert set(p) == keys and p["id"] == i
        assert p["level_image"] == f"levels/plane-{i:03d}/level.json"
    assert result.timings_s["total_s"] > 0


def _ransac(points, *, threshold, iterations, seed):
    rng = np.random.default_rng(seed)
    best, best_n = None, 0
    for _ in range(iterations):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        inl = np.abs((points - a) @ n) < threshold
        if inl.sum() > best_n:
            best, best_n = (n, float(n @ a), inl), int(inl.sum())
    return best


@pytest.mark.parametrize("name", ["room_scan1.pcd", "office1.pcd"])
def test_real_clouds_large_ransac_planes_are_reported(real_data, name):
    from lvlgpu.io.clouds import read_cloud

    cloud = read_cloud(real_data / "pcl" / name)
    pts = cloud.points.astype(np.float64)
    result = extract_planes(pts, cloud.colors, settings=LevelSettings(qd_m=0.05, min_area_m2=1.0))
    assert result.planes
    # every reported plane is backed by real points lying on it
    for p in result.records:
        n, d = np.asarray(p["normal"]), p["offset_m"]
        near = np.abs(pts @ n - d) < 0.05
        assert near.sum() >= p["points"] * 0.9 and p["points"] >= 200
    # the largest planes of a sequential RANSAC are among them
    rest = pts[np.random.default_rng(0).choice(len(pts), min(len(pts), 40_000), replace=False)]
    for _ in range(2):
        n, d, inl = _ransac(rest, threshold=0.03, iterations=300, seed=1)
        if inl.mean() < 0.15:
            break
        rest_in, rest = rest[inl], rest[~inl]
        if _surface_area(pts[np.abs(pts @ n - d) < 0.03], n) <= 1.0:
            continue  # scan lines, not a surface: no 2-D part of 1 m^2 (sparse ring scans)
        from lvlgpu.levels import rotation_matrix

        if np.abs(rotation_matrix(*result.rotation_deg) @ n).max() < math.cos(math.radians(10)):
            continue  # oblique to every levelled axis: outside what level images find (docs/planes.md)
        hit = [p for p in result.records
               if abs(float(np.asarray(p["normal"]) @ n)) > math.cos(math.radians(5))
               and abs(abs(p["offset_m"]) - abs(d)) < 0.1]
        assert hit, f"RANSAC plane n={n.round(3)} d={d:.3f} ({len(rest_in)} points) not reported"


def _surface_area(points, n, qd=0.05):
    """Area of the 2-D part (thin lines removed) of points on a plane with normal n, m^2."""
    from lvlgpu.planes.elements import label_elements, remove_thin_parts

    u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ij = np.floor(np.stack([points @ u, points @ v], 1) / qd).astype(np.int64)
    ij -= ij.min(axis=0)
    occ = np.zeros(ij.max(axis=0) + 1, bool)
    occ[ij[:, 0], ij[:, 1]] = True
    labels, k = label_elements(remove_thin_parts(occ))
    return float(np.bincount(labels.ravel())[1:].max()) * qd * qd if k else 0.0
