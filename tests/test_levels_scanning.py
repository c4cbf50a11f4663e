"""3D level scanning: histograms against np.histogram, peaks on synthetic and real clouds."""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.errors import InputError
from lvlgpu.levels import find_levels, find_rotation, level_histogram, scan_levels
from test_level_image import box_room


@pytest.fixture(scope="module")
def room():
    return box_room(100_000, size=(6.0, 4.0, 3.0), seed=4)[0]


@pytest.mark.parametrize("backend", ["numpy", "torch", "jax"])
def test_histogram_equals_numpy_histogram(room, backend):
    pytest.importorskip(backend)
    counts, edges = level_histogram(room, axis="y", step_m=0.05, backend=backend)
    assert counts.sum() == len(room)
    assert edges[0] <= room[:, 1].min() < edges[1] and edges[-2] <= room[:, 1].max() < edges[-1]
    np.testing.assert_allclose(edges / 0.05, np.round(edges / 0.05), atol=1e-9)  # multiples of the step
    ref = np.floor(room[:, 1].astype(np.float64) / 0.05).astype(int)
    np.testing.assert_array_equal(counts, np.bincount(ref - ref.min(), minlength=len(counts)))


def test_levels_of_a_box_room(room):
    found = scan_levels(room, step_m=0.02)
    for axis, size in zip("xyz", (6.0, 4.0, 3.0)):
        got = [lv.level_m for lv in found[axis]]
        assert got == pytest.approx([0.0, size], abs=0.005), axis
        for lv in found[axis]:
            assert lv.thickness_m >= 0.02 and lv.points > 5000


def test_small_plane_on_a_bin_edge_is_found():
    rng = np.random.default_rng(1)
    pts = rng.random((20_000, 3)) * [4, 4, 3]  # clutter
    shelf = np.column_stack([rng.random(3000), rng.random(3000), np.full(3000, 1.2)])  # on an edge of 0.02
    shelf[:, 2] += rng.normal(0, 0.002, 3000)
    levels = find_levels(np.concatenate([pts, shelf]), axis="z", step_m=0.02)
    assert [round(lv.level_m, 2) for lv in levels] == [1.2]
    assert levels[0].points >= 3000


def test_nonfinite_points_are_skipped(room):
    bad = room.copy()
    bad[:10] = np.nan
    counts, _ = level_histogram(bad, axis="z", step_m=0.1)
    assert counts.sum() == len(room) - 10
    with pytest.raises(InputError) as err:
        level_histogram(room, axis="q", step_m=0.1)
    assert err.value.key == "axis"
    with pytest.raises(InputError) as err:
        find_levels(room, axis="z", step_m=0)
    assert err.value.key == "step_m"


def _near(levels, value, tol):
    return any(abs(lv.level_m - value) <= tol for lv in levels)


def test_real_laser_scan_room_scan1(real_data):
    from lvlgpu.io.clouds import read_cloud

    pts = read_cloud(real_data / "pcl" / "room_scan1.pcd").points
    res = find_rotation(pts)
    # the scan is already levelled: walls run along x and y (the top view shows it)
    assert abs(res.h_deg) < 1.0 and abs(res.v_deg) < 0.5
    found = scan_levels(pts, rotation_deg=res.rotation_deg)
    # hand-checked in the level histograms and top/side views: floor -1.27 m, ceiling 1.67 m,
    # the main room's walls at x = -2.59 m, y = -1.47 m and y = 3.09 m
    assert _near(found["z"], -1.27, 0.03) and _near(found["z"], 1.67, 0.03)
    assert _near(found["x"], -2.59, 0.03)
    assert _near(found["y"], -1.47, 0.03) and _near(found["y"], 3.09, 0.03)


def test_real_kinect_office1(real_data):
    from lvlgpu.io.clouds import read_cloud

    pts = read_cloud(real_data / "pcl" / "office1.pcd").points  # camera frame: z forward, y down
    res = find_rotation(pts, max_tilt_deg=5.0)
    found = scan_levels(pts, rotation_deg=res.rotation_deg)
    # hand-checked: floor y = 1.37 m below the camera, back wall z = 5.05 m, side walls x = -2.37, 1.14 m
    assert _near(found["y"], 1.37, 0.03)
    assert _near(found["z"], 5.05, 0.03)
    assert _near(found["x"], -2.37, 0.05) and _near(found["x"], 1.14, 0.05)
