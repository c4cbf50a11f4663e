"""Every installed backend against numpy, stage by stage, within ONE tolerance table.

Inputs are made once per module: frames of the small simulated scan (216x162, 60 steps), a
rotated noisy room cloud. Each test runs a stage on numpy (the reference) and on each other
installed backend and compares with the tolerance named here; nothing else sets a tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.backend import get_backend

from conftest import installed_backends

# The tolerance table: (rtol, atol) per compared quantity, every backend vs numpy.
TOL = {
    "ncc_surface": (0.0, 1e-4),         # NCC coefficient, float32 FFT on each backend
    "texture_fraction": (0.0, 1e-6),    # fraction of the template that is textured
    "shift_dx_px": (0.0, 1e-3),         # sub-pixel shift of a pair, pixels
    "points_m": (0.0, 1e-5),            # triangulated points, metres (float32 inputs)
    "colour_dn": (0.0, 1.0),            # sampled colours, 0-255 (rounding of float32 sums)
    "scatter_depth_m": (0.0, 1e-9),     # per-cell mean depth, float64 sums on every backend
    "scatter_color_dn": (0.0, 1e-9),    # per-cell mean colour, float64 sums
    "level_depth_m": (0.0, 1e-6),       # level image depth (float32 image of float64 means)
    "rotation_deg": (0.0, 0.05),        # levelling rotation h, v (the search's tolerance)
    "level_m": (0.0, 2e-3),             # level positions, metres
    "cloud_points_m": (0.0, 1e-4),      # scan_to_cloud points, metres
    "plane_normal": (0.0, 2e-3),        # plane normals (unit vectors)
    "plane_offset_m": (0.0, 5e-3),      # plane offsets, metres
    "plane_area_m2": (0.02, 0.0),       # plane areas, relative
}

OTHERS = [b for b in installed_backends() if b != "numpy"]
pytestmark = pytest.mark.skipif(not OTHERS, reason="only numpy is installed: nothing to compare")


def close(name, got, ref):
    rtol, atol = TOL[name]
    np.testing.assert_allclose(np.asarray(got, np.float64), np.asarray(ref, np.float64), rtol=rtol,
                               atol=atol, err_msg=f"tolerance {name!r} {TOL[name]}")


@pytest.fixture(scope="module")
def scan(small_scan):
    """(config, frames (9, H, W, 3) uint8, angles (9,)) of the small simulated scan."""
    ss = small_scan.scanset()
    frames = np.stack([ss.read_frame(k) for k in range(9)])
    return ss.config, frames, ss.angles_rad()[:9]


@pytest.fixture(scope="module")
def grey(scan):
    from lvlgpu.rangefinder.shift import shift_grey

    cfg, frames, _ = scan
    return shift_grey(frames, laser_color=cfg.laser.color)


@pytest.fixture(scope="module")
def laser_u(scan):
    from lvlgpu.rangefinder.laser import detect_laser

    cfg, frames, _ = scan
    return detect_laser(frames[:-1], color=cfg.laser.color).u


@pytest.fixture(scope="module")
def room_cloud():
    from lvlgpu.sim import sample_room_cloud

    return sample_room_cloud(120_000, yaw_deg=23.5, tilt_deg=3.2, noise_m=0.003, seed=7)


# -- rangefinder --------------------------------------------------------------------------------

@pytest.mark.parametrize("name", OTHERS)
def test_ncc_surfaces_and_texture(name, scan, grey):
    from lvlgpu.rangefinder.shift import match_geometry, match_surfaces, texture_fraction

    cfg, _, _ = scan
    be = get_backend(name)
    g = match_geometry(grey.shape[1:], expected_dx=cfg.standard_shift_px)
    wy, wx, wh, ww = g.window
    t = grey[:-1, g.ty:g.ty + g.th, g.tx:g.tx + g.tw]
    s = grey[1:, wy:wy + wh, wx:wx + ww]
    ref = match_surfaces(t, s, method="ncc")
    got = be.to_numpy(match_surfaces(be.asarray(t), be.asarray(s), method="ncc"))
    assert ref.shape == (8, 2 * g.sy + 1, 2 * g.sx + 1)
    assert np.max(ref) > 0.5  # the scan is textured: a real peak to compare
    close("ncc_surface", got, ref)
    close("texture_fraction", be.to_numpy(texture_fraction(be.asarray(t))), texture_fraction(t))


@pytest.mark.parametrize("name", OTHERS)
def test_estimate_shifts(name, scan, grey):
    from lvlgpu.rangefinder.shift import estimate_shifts

    cfg, _, _ = scan
    be = get_backend(name)
    kw = dict(expected_dx=cfg.standard_shift_px, cyclic=False, f_px=cfg.camera.f_px)
    ref = estimate_shifts(grey, **kw)
    got = estimate_shifts(be.asarray(grey), to_numpy=be.to_numpy, **kw)
    assert ref.reliable.sum() >= 4  # most pairs of the textured room are measured, not fallen back
    np.testing.assert_array_equal(got.reliable, ref.reliable)
    close("shift_dx_px", got.dx, ref.dx)
    close("shift_dx_px", got.dy, ref.dy)


@pytest.mark.parametrize("geometry", ["exact", "paper"])
@pytest.mark.parametrize("name", OTHERS)
def test_triangulate(name, geometry, scan, laser_u):
    from lvlgpu.rangefinder.triangulate import triangulate

    cfg, _, angles = scan
    be = get_backend(name)
    kw = dict(f_px=cfg.camera.f_px, cx=cfg.camera.cx, cy=cfg.camera.cy, baseline_m=cfg.laser.baseline_m,
              position_m=cfg.scan.position_m, geometry=geometry)
    ref = triangulate(laser_u, angles_rad=angles[:8].astype(np.float32), **kw)
    got = be.to_numpy(triangulate(be.asarray(laser_u), angles_rad=be.asarray(angles[:8], np.float32), **kw))
    ok = np.isfinite(ref[..., 0])
    assert ok.sum() > 100
    np.testing.assert_array_equal(np.isfinite(got[..., 0]), ok)
    close("points_m", got[ok], ref[ok])


@pytest.mark.parametrize("name", OTHERS)
def test_colour_both_modes(name, scan, laser_u):
    from lvlgpu.rangefinder.colour import colour_by_reprojection, colour_by_shift
    from lvlgpu.rangefinder.triangulate import triangulate

    cfg, frames, angles = scan
    cam = cfg.camera
    be = get_backend(name)
    pts = triangulate(laser_u, angles_rad=angles[:8], f_px=cam.f_px, cx=cam.cx, cy=cam.cy,
                      baseline_m=cfg.laser.baseline_m, position_m=cfg.scan.position_m)
    fi, ri = np.nonzero(np.isfinite(pts[..., 0]))
    p = pts[fi, ri].astype(np.float32)
    u = laser_u[fi, ri].astype(np.float32)
    dx = np.full(8, cfg.standard_shift_px, np.float32)
    nxt_angles = (angles[:8] + np.arctan(dx / cam.f_px)).astype(np.float32)
    nf = frames[1:]
    for gamma in (1.0, 1.8):
        ref = colour_by_shift(nf, fi.astype(np.int32), u, ri.astype(np.float32), dx=dx, gamma=gamma)
        got = colour_by_shift(be.asarray(nf), be.asarray(fi.astype(np.int32)), be.asarray(u),
                              be.asarray(ri.astype(np.float32)), dx=be.asarray(dx), gamma=gamma)
        close("colour_dn", be.to_numpy(got), ref)
        kw = dict(f_px=cam.f_px, cx=cam.cx, cy=cam.cy, position_m=cfg.scan.position_m, gamma=gamma)
        ref = colour_by_reprojection(nf, fi.astype(np.int32), p, next_angles_rad=nxt_angles, **kw)
        got = colour_by_reprojection(be.asarray(nf), be.asarray(fi.astype(np.int32)), be.asarray(p),
                                     next_angles_rad=be.asarray(nxt_angles), **kw)
        assert ref.dtype == np.uint8 and ref.std() > 5  # textured colours, not a constant
        close("colour_dn", be.to_numpy(got), ref)


@pytest.mark.parametrize("name", OTHERS)
def test_scan_to_cloud(name, small_scan):
    from lvlgpu.config import CloudSettings
    from lvlgpu.rangefinder.pipeline import scan_to_cloud

    ss = small_scan.scanset()
    ref = scan_to_cloud(ss, CloudSettings(chunk_frames=20))
    got = scan_to_cloud(ss, CloudSettings(backend=name, chunk_frames=20))
    assert len(ref.points) > 1000
    np.testing.assert_array_equal(got.extra["frame"], ref.extra["frame"])
    np.testing.assert_array_equal(got.extra["row"], ref.extra["row"])
    np.testing.assert_array_equal(got.shifts.reliable, ref.shifts.reliable)
    close("shift_dx_px", got.shifts.dx, ref.shifts.dx)
    close("cloud_points_m", got.points, ref.points)
    close("colour_dn", got.colors, ref.colors)


# -- level path ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", OTHERS)
def test_scatter_mean_against_numpy_and_bincount(name):
    from lvlgpu.levels import scatter_mean

    rng = np.random.default_rng(3)
    n, size = 200_000, 4_000
    idx = rng.integers(0, size - 7, n)  # the last cells stay empty
    depth = rng.normal(2.0, 0.5, n)
    cols = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    ref = scatter_mean(idx, depth, cols, size=size)
    cnt = np.bincount(idx, minlength=size)  # the plain reference of the reference
    np.testing.assert_array_equal(ref.count, cnt)
    got = scatter_mean(idx, depth, cols, size=size, backend=name)
    np.testing.assert_array_equal(got.count, ref.count)
    occ = cnt > 0
    assert np.isnan(got.depth[~occ]).all() and np.isnan(got.color[~occ]).all()
    close("scatter_depth_m", got.depth[occ], ref.depth[occ])
    close("scatter_color_dn", got.color[occ], ref.color[occ])


@pytest.mark.parametrize("name", OTHERS)
def test_level_histogram_and_image(name, room_cloud):
    from lvlgpu.levels import level_histogram, level_image

    pts, cols, truth = room_cloud
    rot = tuple(truth["rotation_deg"])
    c_ref, e_ref = level_histogram(pts, axis="z", step_m=0.02, rotation_deg=rot)
    c_got, e_got = level_histogram(pts, axis="z", step_m=0.02, rotation_deg=rot, backend=name)
    np.testing.assert_array_equal(c_got, c_ref)
    np.testing.assert_array_equal(e_got, e_ref)
    kw = dict(axis="z", level_m=0.0, thickness_m=0.06, qd_m=0.05, rotation_deg=rot)
    ref = level_image(pts, cols, **kw)
    got = level_image(pts, cols, backend=name, **kw)
    assert ref.points > 1000  # the floor
    assert got.to_json() == ref.to_json()
    np.testing.assert_array_equal(got.count, ref.count)
    np.testing.assert_array_equal(np.isnan(got.depth), np.isnan(ref.depth))
    occ = ref.count > 0
    close("level_depth_m", got.depth[occ], ref.depth[occ])
    close("colour_dn", got.color, ref.color)


@pytest.mark.parametrize("name", OTHERS)
def test_rotation_and_levels(name, room_cloud):
    from lvlgpu.levels import find_levels, find_rotation

    pts, _, truth = room_cloud
    ref = find_rotation(pts)
    got = find_rotation(pts, backend=name)
    close("rotation_deg", [got.h_deg, got.v_deg], [ref.h_deg, ref.v_deg])
    assert abs(ref.h_deg - truth["rotation_deg"][0]) < 0.5  # numpy found the room's rotation
    for axis in ("x", "z"):
        lr = find_levels(pts, axis=axis, rotation_deg=ref.rotation_deg)
        lg = find_levels(pts, axis=axis, rotation_deg=ref.rotation_deg, backend=name)
        assert len(lr) >= 2 and len(lg) == len(lr)
        close("level_m", [lv.level_m for lv in lg], [lv.level_m for lv in lr])


@pytest.mark.parametrize("name", OTHERS)
def test_extract_planes(name, room_cloud):
    from lvlgpu.config import LevelSettings
    from lvlgpu.planes import extract_planes

    pts, cols, truth = room_cloud
    ref = extract_planes(pts, cols)
    got = extract_planes(pts, cols, settings=LevelSettings(backend=name))
    assert len(ref.planes) >= 4  # the room's walls and floor at least
    assert len(got.planes) == len(ref.planes)
    for a, b in zip(got.records, ref.records):
        assert a["axis"] == b["axis"]
        close("plane_normal", a["normal"], b["normal"])
        close("plane_offset_m", a["offset_m"], b["offset_m"])
        close("plane_area_m2", a["area_m2"], b["area_m2"])
