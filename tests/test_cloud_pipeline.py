"""scan_to_cloud end to end on the simulator: accuracy against truth, streaming, the CLI."""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.config import CloudSettings
from lvlgpu.rangefinder import scan_to_cloud
from lvlgpu.rangefinder.triangulate import triangulate


def _surface_distance(points, surface_id, room):
    axis = np.array([s.axis for s in room.surfaces])
    offset = np.array([s.offset_m for s in room.surfaces])
    ok = surface_id >= 0
    d = np.full(len(points), np.nan)
    d[ok] = np.abs(points[ok, axis[surface_id[ok]]] - offset[surface_id[ok]])
    return d


@pytest.fixture(scope="module")
def default_cloud(default_scan):
    return scan_to_cloud(default_scan.scanset(), CloudSettings())


@pytest.fixture(scope="module")
def matched(default_cloud, default_scan):
    t = default_scan.truth
    f, r = default_cloud.extra["frame"], default_cloud.extra["row"]
    u = default_cloud.extra["ppx"] + float(t["cx"])
    true_point = np.abs(u - t["laser_u"][f, r]) <= 2
    return t, f, r, u, true_point


def test_cloud_shape_and_extra(default_cloud):
    n = len(default_cloud.points)
    assert default_cloud.points.dtype == np.float32 and default_cloud.points.shape == (n, 3)
    assert default_cloud.colors.dtype == np.uint8 and default_cloud.colors.shape == (n, 3)
    assert set(default_cloud.extra) == {"frame", "row", "ppx", "reliable", "colour_source"}
    assert np.isfinite(default_cloud.points).all()
    assert (default_cloud.extra["ppx"] > 0).all()
    assert set(default_cloud.stats["timings"]) >= {"laser", "shift", "triangulate", "colour", "total"}


def test_recall_and_false_points(matched):
    t, f, r, u, true_point = matched
    found = np.zeros_like(t["visible"])
    found[f[true_point], r[true_point]] = True
    assert found[t["visible"]].mean() >= 0.95
    assert (~true_point).mean() <= 0.005


def test_exact_geometry_point_to_surface(default_cloud, default_scan, matched):
    t, f, r, u, true_point = matched
    d = _surface_distance(default_cloud.points.astype(np.float64), t["surface_id"][f, r], default_scan.room)
    d = d[true_point & np.isfinite(d)]
    assert np.median(d) <= 0.005
    assert np.percentile(d, 95) <= 0.02


def test_paper_geometry_is_clearly_worse(default_cloud, default_scan, matched):
    t, f, r, u, true_point = matched
    # the same detected columns placed by eq. 5 as published
    pts = _place_rows(u, f, r, t, geometry="paper")
    exact = _place_rows(u, f, r, t, geometry="exact")
    np.testing.assert_allclose(exact, default_cloud.points, atol=1e-4)
    sid = t["surface_id"][f, r]
    d_paper = _surface_distance(pts, sid, default_scan.room)[true_point]
    d_exact = _surface_distance(exact, sid, default_scan.room)[true_point]
    assert np.nanmedian(d_paper) > 5 * np.nanmedian(d_exact)


def _place_rows(u, f, r, t, *, geometry):
    """Place points one row each: triangulate with B = N frames of one column, v = their rows."""
    out = np.empty((len(u), 3))
    for row in np.unique(r):
        m = r == row
        out[m] = triangulate(u[m][:, None].astype(np.float64), angles_rad=t["angles_rad"][f[m]],
                             v=np.array([float(row)]), f_px=float(t["f_px"]), cx=float(t["cx"]),
                             cy=float(t["cy"]), baseline_m=float(t["baseline_m"]),
                             position_m=t["position_m"], geometry=geometry)[:, 0]
    return out


def test_colour_error(default_cloud, matched):
    t, f, r, u, true_point = matched
    err = np.abs(default_cloud.colors.astype(int) - t["colors"][f, r].astype(int))
    assert np.median(err) <= 6
    assert (err.max(axis=1) > 40).mean() <= 0.05


def test_plain_wall_falls_back_to_standard_shift(default_cloud, default_scan):
    sh = default_cloud.shifts
    plain = default_scan.truth["plain_wall_pair"]
    assert len(sh) == len(plain) and plain.any()
    assert not sh.reliable[plain].any()
    np.testing.assert_allclose(sh.dx[plain], default_cloud.stats["standard_shift_px"])
    reliable = sh.reliable
    assert reliable.sum() >= 0.5 * (~plain).sum()
    assert np.median(np.abs(sh.dx - default_scan.truth["shift_px"])[reliable]) <= 0.2


def test_streaming_chunks_agree(small_scan):
    scan = small_scan.scanset()
    a = scan_to_cloud(scan, CloudSettings(chunk_frames=7))
    b = scan_to_cloud(scan, CloudSettings(chunk_frames=60))
    key_a = a.extra["frame"].astype(np.int64) * 10000 + a.extra["row"]
    key_b = b.extra["frame"].astype(np.int64) * 10000 + b.extra["row"]
    common, ia, ib = np.intersect1d(key_a, key_b, return_indices=True)
    assert len(common) >= 0.99 * max(len(key_a), len(key_b))
    np.testing.assert_allclose(a.points[ia], b.points[ib], atol=1e-5)
    assert np.abs(a.colors[ia].astype(int) - b.colors[ib]).max() <= 1
    np.testing.assert_allclose(a.shifts.dx, b.shifts.dx, atol=1e-3)


def test_points_per_frame_and_gamma(small_scan):
    scan = small_scan.scanset()
    base = scan_to_cloud(scan, CloudSettings(points_per_frame=20))
    rows = np.unique(base.extra["row"])
    assert len(rows) <= 20
    bright = scan_to_cloud(scan, CloudSettings(points_per_frame=20, gamma=2.0))
    assert np.array_equal(base.extra["row"], bright.extra["row"])
    assert bright.colors.astype(int).mean() > base.colors.astype(int).mean() + 10


def test_shift_colour_mode_and_fixed_shift(small_scan):
    scan = small_scan.scanset()
    t = small_scan.truth
    errs = {}
    for mode in ("shift", "reproject"):
        res = scan_to_cloud(scan, CloudSettings(colour=mode, shift="fixed" if mode == "shift" else "ncc"))
        f, r = res.extra["frame"], res.extra["row"]
        errs[mode] = np.abs(res.colors.astype(int) - t["colors"][f, r]).mean()
        if mode == "shift":
            assert not res.extra["reliable"].any()
    assert errs["reproject"] <= errs["shift"] * 1.1


def test_cli_cloud_writes_ply_with_extra(small_scan, tmp_path):
    from lvlgpu.cli.main import main
    from lvlgpu.io.clouds import read_cloud

    out = tmp_path / "c.ply"
    assert main(["-q", "cloud", str(small_scan.root), "-o", str(out), "--extra",
                 "--points-per-frame", "40"]) == 0
    cloud = read_cloud(out)
    assert len(cloud) > 100 and cloud.colors is not None
    assert {"frame", "row", "ppx", "reliable"} <= set(cloud.extra)
    pcd = tmp_path / "c.pcd"
    assert main(["-q", "cloud", str(small_scan.root), "-o", str(pcd), "--shift", "sad",
                 "--colour", "shift", "--points-per-frame", "40"]) == 0
    assert len(read_cloud(pcd)) == len(cloud)


def test_cli_cloud_bad_input_leaves_nothing(small_scan, tmp_path, capsys):
    from lvlgpu.cli.main import main

    assert main(["cloud", str(small_scan.root), "-o", str(tmp_path / "c.obj")]) == 2
    assert main(["cloud", str(tmp_path / "nope"), "-o", str(tmp_path / "c.ply")]) == 2
    assert "nope" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", ["torch", "jax"])
def test_backend_parity(small_scan, name):
    from lvlgpu.backend import available_backends

    if name not in available_backends():
        pytest.skip(f"{name} not installed")
    scan = small_scan.scanset()
    ref = scan_to_cloud(scan, CloudSettings(points_per_frame=30, chunk_frames=30))
    got = scan_to_cloud(scan, CloudSettings(points_per_frame=30, chunk_frames=30, backend=name))
    assert np.array_equal(ref.extra["frame"], got.extra["frame"])
    np.testing.assert_allclose(got.points, ref.points, atol=1e-4)
    assert np.abs(got.colors.astype(int) - ref.colors).max() <= 1
    np.testing.assert_array_equal(got.shifts.reliable, ref.shifts.reliable)


def test_jax_second_scan_compiles_nothing(small_scan):
    """Fixed chunk shapes: the padded last chunk and a second run reuse the compiled programs."""
    from lvlgpu.backend import available_backends

    if "jax" not in available_backends():
        pytest.skip("jax not installed")
    import jax

    scan = small_scan.scanset()
    settings = CloudSettings(backend="jax", chunk_frames=16, points_per_frame=30)  # 60 = 3 x 16 + 12
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: compiles.append(event) if "backend_compile" in event else None)
    first = scan_to_cloud(scan, settings)
    n_first = len(compiles)
    assert n_first > 0  # the listener sees compilations (these settings are new to this session)
    again = scan_to_cloud(scan, settings)
    assert len(compiles) == n_first
    np.testing.assert_array_equal(again.points, first.points)
    assert 0.0 <= first.stats["timings"]["overlap"] <= 1.0 and first.stats["timings"]["decode"] > 0


def test_compute_threads_give_the_same_cloud(small_scan):
    scan = small_scan.scanset()
    one = scan_to_cloud(scan, CloudSettings(chunk_frames=8), compute_threads=1)
    three = scan_to_cloud(scan, CloudSettings(chunk_frames=8), compute_threads=3, decode_threads=1)
    np.testing.assert_array_equal(one.points, three.points)
    np.testing.assert_array_equal(one.colors, three.colors)
    for key in one.extra:
        np.testing.assert_array_equal(one.extra[key], three.extra[key])
    np.testing.assert_array_equal(one.shifts.dx, three.shifts.dx)
    assert three.stats["counts"]["compute_threads"] == 3


def test_head_clearance_measured_in_the_first_chunk(small_scan, monkeypatch):
    """A head's clearance comes from the first chunk's own stripe (no detection of its own); the
    other chunks wait for it, so a first chunk that fails must end the run, not hang it."""
    import threading

    from lvlgpu.rangefinder import chunk as chunk_mod

    scan = small_scan.scanset()
    res = scan_to_cloud(scan, CloudSettings(chunk_frames=4), compute_threads=3)
    assert res.stats["counts"]["stripe_clearance_px"] >= 1
    work_calls = []
    real = chunk_mod.ChunkWork._work

    def failing(self, frames, k0, k1):
        work_calls.append(k0)
        if k0 == 0:
            raise RuntimeError("chunk 0 failed")
        return real(self, frames, k0, k1)

    monkeypatch.setattr(chunk_mod.ChunkWork, "_work", failing)
    outcome = []
    t = threading.Thread(target=lambda: outcome.append(_raises(scan)), daemon=True)
    t.start()
    t.join(60)
    assert not t.is_alive(), "a failed first chunk left the others waiting"
    assert outcome == ["chunk 0 failed"] and 0 in work_calls


def _raises(scan):
    try:
        scan_to_cloud(scan, CloudSettings(chunk_frames=4), compute_threads=3)
    except RuntimeError as exc:
        return str(exc)
    return None


def test_part_of_a_turn(small_scan):
    scan = small_scan.scanset()
    full = scan_to_cloud(scan, CloudSettings(chunk_frames=8))
    part = scan_to_cloud(scan, CloudSettings(chunk_frames=8), frames=(10, 27))
    assert part.stats["counts"]["frames"] == 17 and len(part.shifts) == 17
    assert part.extra["frame"].min() >= 10 and part.extra["frame"].max() <= 26
    np.testing.assert_allclose(part.shifts.dx, full.shifts.dx[10:27], atol=1e-3)  # 26 pairs with 27
    sel = (full.extra["frame"] >= 10) & (full.extra["frame"] < 27)
    key_f = full.extra["frame"][sel].astype(np.int64) * 10000 + full.extra["row"][sel]
    key_p = part.extra["frame"].astype(np.int64) * 10000 + part.extra["row"]
    common, i_f, i_p = np.intersect1d(key_f, key_p, return_indices=True)
    assert len(common) >= 0.99 * max(len(key_f), len(key_p))  # stripe-width limits are per chunk
    np.testing.assert_allclose(part.points[i_p], full.points[sel][i_f], atol=1e-5)
    # the end of the turn: the last frame pairs with frame 0, as in the whole run
    tail = scan_to_cloud(scan, CloudSettings(chunk_frames=8), frames=(50, len(scan)))
    np.testing.assert_allclose(tail.shifts.dx, full.shifts.dx[50:], atol=1e-3)


@pytest.mark.parametrize("kw, key", [({"frames": (5, 5)}, "frames"), ({"frames": (0, 999)}, "frames"),
                                     ({"frames": "ab"}, "frames"), ({"frames": (0.5, 3)}, "frames"),
                                     ({"compute_threads": 0}, "compute_threads"),
                                     ({"decode_threads": 1.5}, "decode_threads")])
def test_bad_streaming_arguments(small_scan, kw, key):
    from lvlgpu.errors import InputError

    with pytest.raises(InputError, match=key):
        scan_to_cloud(small_scan.scanset(), CloudSettings(), **kw)


def test_thread_budget_caps_the_defaults(small_scan):
    from lvlgpu.rangefinder.pipeline import set_thread_budget

    set_thread_budget(1)
    try:
        res = scan_to_cloud(small_scan.scanset(), CloudSettings(points_per_frame=10))
    finally:
        set_thread_budget(None)
    assert res.stats["counts"]["compute_threads"] == 1
    assert res.stats["counts"]["decode_threads"] == 2  # decoding keeps two threads ahead
