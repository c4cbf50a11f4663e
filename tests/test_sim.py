"""The scanner simulator: scan-set format, self-consistent truth, stripes, textures, room cloud."""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lvlgpu.cli.main import main
from lvlgpu.errors import InputError
from lvlgpu.io.scanset import ScanSet
from lvlgpu.sim import (default_room, frame_axes, laser_rows, load_truth, render_frame, sample_room_cloud,
                        sim_config, simulate_scanset)
from lvlgpu.sim.cloud import rotation_matrix
from lvlgpu.sim.render import LASER_CHANNEL, ambient_frame
from lvlgpu.sim.room import PLANE_AXES

K, W, H = 36, 160, 120


@pytest.fixture(scope="module")
def room():
    return default_room()


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate_scanset(tmp_path_factory.mktemp("sim") / "scan", steps=K, width=W, height=H, seed=3)


@pytest.fixture(scope="module")
def jittered(tmp_path_factory):
    return simulate_scanset(tmp_path_factory.mktemp("sim") / "jit", steps=12, width=96, height=72, seed=5,
                            jitter_deg=0.5)


def test_scanset_matches_conventions(sim):
    ss = ScanSet(sim.root)
    assert len(ss) == K and ss.shape == (H, W)
    frame = ss.read_frame(K - 1)
    assert frame.shape == (H, W, 3) and frame.dtype == np.uint8
    # truth beside the scan set, not inside it
    assert sim.truth_dir == sim.root.with_name("scan.truth") and sim.truth_dir.is_dir()
    assert not any(p.name.startswith("truth") or p.suffix == ".npz" for p in sim.root.rglob("*"))
    cam = ss.config.camera
    assert cam.f_px == pytest.approx(909.0909 * W / 648, rel=1e-6)  # field of view of the 648-px preset
    assert ss.config.scan.position_m == (2.5, 1.8, 1.2)


def test_truth_arrays_and_load_truth(sim):
    t = load_truth(sim.root)
    shapes = {"laser_u": (K, H), "depth": (K, H), "points": (K, H, 3), "colors": (K, H, 3),
              "surface_id": (K, H), "saturated": (K, H), "laser_object": (K, H), "reflection_u": (K, H),
              "angles_rad": (K,), "shift_px": (K,), "plain_wall_pair": (K,), "visible": (K, H)}
    for key, shape in shapes.items():
        assert t[key].shape == shape, key
        np.testing.assert_array_equal(t[key], sim.truth[key])
    assert t["laser_u"].dtype == np.float64 and t["colors"].dtype == np.uint8
    assert t["saturated"].dtype == bool and np.issubdtype(t["surface_id"].dtype, np.integer)
    vis = t["visible"]
    np.testing.assert_array_equal(vis, np.isfinite(t["laser_u"]))
    np.testing.assert_array_equal(t["surface_id"] == -1, ~vis)
    assert 0.6 < vis.mean() < 0.99  # the window rows have no laser
    assert {p["name"] for p in t["planes"]} >= {"floor", "ceiling", "wall_west", "wall_east", "wall_south",
                                                 "wall_north", "table_top", "box_top"}
    with pytest.raises(InputError, match="truth"):
        load_truth(sim.root.parent / "nothing")


def test_points_rederived_from_laser_column_exact_geometry(sim):
    """Eq. 1-9, exact geometry: D = h f / (u - cx), p = P + D d + D (cy - v)/f z + h r, to 1e-9."""
    t = sim.truth
    cam, h = sim.config.camera, sim.config.laser.baseline_m
    P = np.asarray(sim.config.scan.position_m)
    v = np.arange(H, dtype=np.float64)
    n = 0
    for k in range(K):
        u = t["laser_u"][k]
        ok = np.isfinite(u)
        d, r, z = frame_axes(float(t["angles_rad"][k]))
        D = h * cam.f_px / (u[ok] - cam.cx)
        p = P + D[:, None] * d + (D * (cam.cy - v[ok]) / cam.f_px)[:, None] * z + h * r
        np.testing.assert_allclose(p, t["points"][k][ok], rtol=0, atol=1e-9)
        np.testing.assert_allclose(D, t["depth"][k][ok], rtol=1e-12)
        n += ok.sum()
    assert n > 0.6 * K * H


def test_points_lie_on_their_surfaces_and_the_sheet(sim, room):
    """Independent of the camera formula: every point is on its rectangle and on the laser sheet."""
    t = sim.truth
    P = np.asarray(sim.config.scan.position_m)
    h = sim.config.laser.baseline_m
    for k in range(0, K, 5):
        d, r, _ = frame_axes(float(t["angles_rad"][k]))
        for row in np.flatnonzero(t["visible"][k]):
            p = t["points"][k, row]
            s = room.surfaces[t["surface_id"][k, row]]
            assert abs(p[s.axis] - s.offset_m) < 1e-9
            ia, ib = PLANE_AXES[s.axis]
            (a0, a1), (b0, b1) = s.bounds
            assert a0 - 1e-9 <= p[ia] <= a1 + 1e-9 and b0 - 1e-9 <= p[ib] <= b1 + 1e-9
            assert abs((p - P) @ r - h) < 1e-9  # on the sheet, h to the right of the axis
            assert (p - P) @ d > 0


def test_stripe_peak_is_at_the_true_column(sim, room):
    """Unsaturated rows: argmax of the laser channel (minus the noise-free ambient) within 1 px."""
    t = sim.truth
    ch = LASER_CHANNEL[sim.config.laser.color]
    checked, saturated_ok = 0, 0
    ss = ScanSet(sim.root)
    for k in range(0, K, 3):
        frame = ss.read_frame(k).astype(np.float64)
        ambient = ambient_frame(room, sim.config, float(t["angles_rad"][k])).astype(np.float64)
        diff = frame[:, :, ch] - ambient[:, :, ch]
        u = t["laser_u"][k]
        rows = np.flatnonzero(np.isfinite(u) & ~t["saturated"][k] & np.isnan(t["reflection_u"][k])
                              & (t["amplitude"][k] > 20))
        peak = np.argmax(diff[rows], axis=1)
        assert np.all(np.abs(peak - u[rows]) <= 1.0), (k, np.max(np.abs(peak - u[rows])))
        checked += len(rows)
        sat = np.flatnonzero(t["saturated"][k])
        uc = np.rint(u[sat]).astype(int)
        # a plateau: the peak pixel is clipped (noise only pulls it down a few DN)
        assert np.all(frame[sat, uc, ch] >= 245)
        saturated_ok += len(sat)
    assert checked > 500 and saturated_ok > 50


def test_reflection_and_laser_object(sim, room):
    t = sim.truth
    refl = np.isfinite(t["reflection_u"])
    assert refl.any() and t["laser_object"].any() and t["saturated"].any() and t["occluded"].any()
    assert np.all(refl <= t["visible"])
    glossy = room.surface("table_top").id
    assert np.all(t["surface_id"][refl] == glossy)
    # the second line is weaker and elsewhere in the row
    k = int(np.flatnonzero(refl.any(axis=1))[0])
    rows = np.flatnonzero(refl[k])
    frame = ScanSet(sim.root).read_frame(k).astype(float)
    ambient = ambient_frame(room, sim.config, float(t["angles_rad"][k])).astype(float)
    diff = (frame - ambient)[:, :, 1]
    main_peak = diff[rows, np.rint(t["laser_u"][k, rows]).astype(int)]
    second = diff[rows, np.rint(t["reflection_u"][k, rows]).astype(int)]
    assert np.all(np.abs(t["reflection_u"][k, rows] - t["laser_u"][k, rows]) > 5)
    assert np.median(second) > 15 and np.median(second) < 0.6 * np.median(main_peak)
    # the laser-coloured object looks like the laser under ambient light
    poster = room.surface("wall_east")
    on = t["laser_object"]
    assert np.all(t["surface_id"][on] == poster.id)
    c = t["colors"][on].astype(int)
    assert np.all(c[:, 1] > 180) and np.all(c[:, 0] < 80) and np.all(c[:, 2] < 90)
    assert t["laser_object_in_row"][on].all()


def test_occluded_rows_are_blocked_from_the_camera(sim, room):
    from lvlgpu.sim.raycast import cast

    t = sim.truth
    P = np.asarray(sim.config.scan.position_m)
    h, f, cx, cy = sim.config.laser.baseline_m, sim.config.camera.f_px, sim.config.camera.cx, sim.config.camera.cy
    ks, rows = np.nonzero(t["occluded"])
    for k, row in list(zip(ks, rows))[:20]:
        d, r, z = frame_axes(float(t["angles_rad"][k]))
        b = (cy - row) / f
        tt, sid = cast(room, P + h * r, (d + b * z)[None, :])
        p = P + h * r + tt[0] * (d + b * z)
        t_cam, _ = cast(room, P, (p - P)[None, :])
        assert t_cam[0] < 1 - 1e-6 and cx + h * f / tt[0] < W


def test_plain_wall_is_nearly_uniform(sim, room):
    t = sim.truth
    ss = ScanSet(sim.root)
    pairs = np.flatnonzero(t["plain_wall_pair"])
    assert 0 < len(pairs) < K / 2
    k = int(pairs[np.argmax(t["plain_fraction"][pairs])])
    img = ss.read_frame(k).astype(float)
    cols = np.ones(W, bool)
    for uu in t["laser_u"][k][np.isfinite(t["laser_u"][k])]:
        cols[max(0, int(uu) - 6): int(uu) + 7] = False
    win = img[H // 4: H - H // 4][:, cols[:]][:, W // 4: W // 2]
    assert win.std(axis=(0, 1)).max() < 3.5  # sensor noise (2 DN) and +-1 DN of texture
    textured = [k2 for k2 in range(K) if t["plain_fraction"][k2] == 0 and not t["laser_object_in_row"][k2].any()]
    stds = [ss.read_frame(k2)[H // 4: H - H // 4, W // 4: W // 2].astype(float).std() for k2 in textured[:5]]
    assert min(stds) > 8


def test_shift_truth_matches_image_motion(sim, room):
    t = sim.truth
    cfg = sim.config
    np.testing.assert_allclose(t["shift_px"], cfg.standard_shift_px, rtol=1e-12)
    np.testing.assert_allclose(np.diff(t["angles_rad"]), 2 * math.pi / K, rtol=1e-12)
    # an independent reference: cv2.matchTemplate (TM_CCOEFF_NORMED) on a textured pair
    k = next(k for k in range(K) if not t["plain_wall_pair"][k] and t["plain_fraction"][k] == 0)
    a = cv2.cvtColor(ambient_frame(room, cfg, float(t["angles_rad"][k])), cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(ambient_frame(room, cfg, float(t["angles_rad"][(k + 1) % K])), cv2.COLOR_RGB2GRAY)
    tpl = a[H // 2 - 20: H // 2 + 20, W // 2 - 15: W // 2 + 15]
    res = cv2.matchTemplate(b, tpl, cv2.TM_CCOEFF_NORMED)
    _, score, _, loc = cv2.minMaxLoc(res)
    dx = loc[0] - (W // 2 - 15)
    assert score > 0.9 and abs(dx - t["shift_px"][k]) <= 1.0


def test_jitter_recorded_in_angles_and_shifts(jittered):
    t = jittered.truth
    f = jittered.config.camera.f_px
    nominal = np.deg2rad(jittered.config.scan.angles_deg())
    err = t["angles_rad"] - nominal
    assert 0 < np.abs(err).max() < np.deg2rad(3.0)
    nxt = np.roll(t["angles_rad"], -1)
    nxt[-1] += 2 * math.pi
    np.testing.assert_allclose(t["shift_px"], f * np.tan(nxt - t["angles_rad"]), rtol=1e-12)
    # the frames follow the actual angles: laser truth rendered at the actual angle
    rows = laser_rows(jittered.room, jittered.config, float(t["angles_rad"][4]))
    np.testing.assert_array_equal(rows["laser_u"], t["laser_u"][4])


def test_planes_json_hand_checked(sim):
    doc = json.loads((sim.truth_dir / "planes.json").read_text())
    by = {p["name"]: p for p in doc["planes"]}
    fl, ww, ws, tb = by["floor"], by["wall_west"], by["wall_south"], by["table_top"]
    # floor 5 x 4 with the 0.5 x 0.5 box footprint as an interior hole
    assert (fl["area_m2"], fl["total_area_m2"], fl["holes"]) == pytest.approx((19.75, 20.0, 1))
    assert fl["perimeter_m"] == pytest.approx(18.0 + 2.0)
    # west wall 4 x 2.6 with a 0.9 x 2.05 door notch: not a hole, adds its two flanks
    assert (ww["area_m2"], ww["total_area_m2"], ww["holes"]) == pytest.approx((10.4 - 1.845, 10.4 - 1.845, 0))
    assert ww["perimeter_m"] == pytest.approx(13.2 + 4.1)
    # south wall 5 x 2.6 with a 1.6 x 1.0 window
    assert (ws["area_m2"], ws["total_area_m2"], ws["holes"]) == pytest.approx((11.4, 13.0, 1))
    assert ws["perimeter_m"] == pytest.approx(15.2 + 5.2)
    assert tb["normal"] == [0.0, 0.0, 1.0] and tb["offset_m"] == 0.75 and tb["area_m2"] == pytest.approx(1.44)
    assert by["wall_east"]["axis"] == "x" and by["wall_east"]["offset_m"] == 5.0


def test_render_frame_api(room):
    cfg = sim_config(steps=36, width=W, height=H)
    a = render_frame(room, cfg, 0.3)
    b = render_frame(room, cfg, 0.3)
    np.testing.assert_array_equal(a, b)  # no rng: no noise, deterministic
    assert a.shape == (H, W, 3) and a.dtype == np.uint8
    dark = render_frame(room, cfg, 0.3, laser=False)
    noisy = render_frame(room, cfg, 0.3, rng=np.random.default_rng(1), laser=False)
    assert 1.5 < (noisy.astype(float) - dark).std() < 2.5
    rows = laser_rows(room, cfg, 0.3)
    v = np.flatnonzero(rows["visible"])[0]
    uc = int(np.rint(rows["laser_u"][v]))
    assert int(a[v, uc, 1]) - int(dark[v, uc, 1]) > 20 and int(a[v, uc, 0]) - int(dark[v, uc, 0]) < 0.4 * (
        int(a[v, uc, 1]) - int(dark[v, uc, 1])) + 2
    red = dataclasses.replace(cfg, laser=dataclasses.replace(cfg.laser, color="red"))
    ar = render_frame(room, red, 0.3).astype(int) - render_frame(room, red, 0.3, laser=False)
    assert ar[v, uc, 0] > 20 and ar[v, uc, 1] < ar[v, uc, 0]
    bad = dataclasses.replace(cfg, scan=dataclasses.replace(cfg.scan, position_m=(9.0, 1.0, 1.0)))
    with pytest.raises(InputError, match="position_m"):
        render_frame(room, bad, 0.0)


@pytest.fixture(scope="module")
def cloud():
    return sample_room_cloud(200_000, yaw_deg=23.5, tilt_deg=3.2, noise_m=0.0, seed=7)


def test_cloud_rotation_round_trip(cloud, room):
    pts, colors, truth = cloud
    assert pts.shape == (200_000, 3) and colors.shape == (200_000, 3) and colors.dtype == np.uint8
    h, v = truth["rotation_deg"]
    assert (h, v) == (-23.5, -3.2)
    # levelling q = R_x(v) R_z(h) p' gives back the room (R_z, R_x right-handed)
    rz = rotation_matrix(h, 0.0)
    rx = rotation_matrix(0.0, v)
    q = pts @ (rx @ rz).T
    sid = truth["surface_id"]
    for plane in truth["planes"]:
        on = sid == plane["id"]
        s = room.surfaces[plane["id"]]
        assert np.abs(q[on, s.axis] - s.offset_m).max() < 1e-9
        # the rotated plane holds the rotated points: n' . p' = offset
        assert np.abs(pts[on] @ np.asarray(plane["normal"]) - plane["offset_m"]).max() < 1e-9
    # hand check of R: yaw 90 deg maps x to y
    np.testing.assert_allclose(rotation_matrix(90.0, 0.0) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rotation_matrix(0.0, 90.0) @ [0, 1, 0], [0, 0, 1], atol=1e-15)


def test_cloud_is_area_uniform_and_avoids_holes(cloud, room):
    pts, _, truth = cloud
    planes = truth["planes"]
    areas = np.array([p["area_m2"] for p in planes])
    counts = np.array([p["points"] for p in planes])
    expect = len(pts) * areas / areas.sum()
    assert np.all(np.abs(counts - expect) < 5 * np.sqrt(expect) + 1)
    q = pts @ rotation_matrix(23.5, 3.2)  # = R^T p': back to room coordinates
    west = room.surface("wall_west")
    on = truth["surface_id"] == west.id
    in_door = (q[on, 1] > 2.6) & (q[on, 1] < 3.5) & (q[on, 2] < 2.05)
    assert not in_door.any()


def test_cloud_noise_and_validation():
    pts0, _, _ = sample_room_cloud(5000, seed=1)
    pts1, _, _ = sample_room_cloud(5000, seed=1, noise_m=0.01)
    assert 0.008 < (pts1 - pts0).std() < 0.012
    with pytest.raises(InputError, match="--points"):
        sample_room_cloud(0)
    with pytest.raises(InputError, match="--noise"):
        sample_room_cloud(10, noise_m=-1.0)


def test_cli_simulate(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["-q", "simulate", str(out), "--steps", "6", "--width", "64", "--height", "48"]) == 0
    ss = ScanSet(out)
    assert len(ss) == 6 and ss.shape == (48, 64)
    assert (tmp_path / "s.truth" / "truth.npz").is_file()
    assert main(["-q", "simulate", str(tmp_path / "c"), "--config", str(out / "scan.toml")]) == 0
    assert ScanSet(tmp_path / "c").shape == (48, 64)
    ply = tmp_path / "room.ply"
    assert main(["-q", "simulate", "--cloud", str(ply), "--points", "2000", "--yaw", "5", "--tilt", "1"]) == 0
    head = ply.read_bytes()[:300]
    assert b"binary_little_endian" in head and b"property float x" in head and b"property uchar red" in head
    truth = json.loads((tmp_path / "room.truth.json").read_text())
    assert truth["rotation_deg"] == [-5.0, -1.0] and len(truth["planes"]) >= 8
    capsys.readouterr()
    assert main(["simulate", str(tmp_path / "bad"), "--steps", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--steps" in err[0]
    assert not (tmp_path / "bad").exists()
    assert main(["simulate", str(tmp_path / "bad"), "--config", str(tmp_path / "none.toml")]) == 2
    assert "none.toml" in capsys.readouterr().err


@settings(max_examples=15, deadline=None)
@given(phi=st.floats(-10.0, 10.0), px=st.floats(0.5, 4.5), py=st.floats(0.5, 3.5), pz=st.floats(0.5, 2.2))
def test_laser_rows_geometry_property(phi, px, py, pz):
    """Any head pose and angle: visible points re-derive from their column and lie on their surface."""
    room = default_room()
    cfg = sim_config(steps=36, width=64, height=48)
    cfg = dataclasses.replace(cfg, scan=dataclasses.replace(cfg.scan, position_m=(px, py, pz)))
    try:
        room.check_inside(cfg.scan.position_m)
    except InputError:
        return  # inside the box
    rows = laser_rows(room, cfg, phi)
    cam, h = cfg.camera, cfg.laser.baseline_m
    P = np.asarray(cfg.scan.position_m)
    d, r, z = frame_axes(phi)
    ok = rows["visible"]
    v = np.arange(48.0)[ok]
    D = h * cam.f_px / (rows["laser_u"][ok] - cam.cx)
    p = P + D[:, None] * d + (D * (cam.cy - v) / cam.f_px)[:, None] * z + h * r
    np.testing.assert_allclose(p, rows["points"][ok], atol=1e-9, rtol=0)
    for sid, q in zip(rows["surface_id"][ok], p):
        assert abs(q[room.surfaces[sid].axis] - room.surfaces[sid].offset_m) < 1e-9
    assert np.all(rows["laser_u"][ok] <= 63.5) and np.all(rows["depth"][ok] > 0)


def test_cli_config_outside_room_names_file(tmp_path, capsys):
    cfg = tmp_path / "scan.toml"
    cfg.write_text('[camera]\nwidth_px = 64\nheight_px = 48\nfocal_length_mm = 0.8\npixel_size_mm = 0.0088\n'
                   '[laser]\nbaseline_m = 0.2\n[scan]\nsteps = 4\nposition_m = [7.0, 1.0, 1.0]\n')
    assert main(["simulate", str(tmp_path / "o"), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "scan.toml" in err and "scan.position_m" in err and len(err.strip().splitlines()) == 1


def test_true_colours_are_what_the_next_frame_shows(sim, room):
    """The truth colour of a point equals the ambient frame k+1 at the point's projection there."""
    t = sim.truth
    cam = sim.config.camera
    P = np.asarray(sim.config.scan.position_m)
    diffs = []
    for k in range(0, K, 4):
        k1 = (k + 1) % K
        ok = t["visible"][k]
        p = t["points"][k][ok] - P
        d, r, z = frame_axes(float(t["angles_rad"][k1]))
        depth = p @ d
        u = cam.cx + cam.f_px * (p @ r) / depth
        v = cam.cy - cam.f_px * (p @ z) / depth
        inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1) & (depth > 0)
        amb = ambient_frame(room, sim.config, float(t["angles_rad"][k1])).astype(float)
        ui, vi = np.rint(u[inside]).astype(int), np.rint(v[inside]).astype(int)
        diffs.append(np.abs(amb[vi, ui] - t["colors"][k][ok][inside]).max(axis=1))
    diffs = np.concatenate(diffs)
    assert len(diffs) > 300 and np.median(diffs) <= 3  # 1 DN measured; the wrong frame gives ~30
