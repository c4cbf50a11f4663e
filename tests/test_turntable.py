"""Issue 22: the turntable mount, against the simulated hobby turntable scanner's truth.

The scan of configs/turntable-scanner.toml (640x480, 320 steps of 1.125 deg, the object 0.3-0.5 m
from the camera): a cylinder and a sphere on a table with ArUco markers, a wall behind and the
floor below. The cloud, in the table's frame, is checked against the analytic surfaces.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from lvlgpu.config import CloudSettings, load_scanset_config
from lvlgpu.engine.cloud import scan_to_cloud
from lvlgpu.rangefinder.colour import SOURCE_CLEAR, SOURCE_GLOW
from lvlgpu.sim.turntable import (TABLE, nearest_surface_point, simulate_turntable,
                                  surface_distance, true_rgb, turntable_config, turntable_lines)

from lvlgpu.cli.main import main

ON_SURFACE_M = 0.005  # farther from every surface of the table and its objects: background


@pytest.fixture(scope="module")
def turntable_scan(tmp_path_factory):
    """The preset's scan at full size: 640x480, 320 steps."""
    return simulate_turntable(tmp_path_factory.mktemp("tt") / "table", seed=0)


@pytest.fixture(scope="module")
def turntable_cloud(turntable_scan):
    return scan_to_cloud(turntable_scan.scanset(), CloudSettings())


@pytest.fixture(scope="module")
def small_turntable(tmp_path_factory):
    """A small scan of the same rig (160x120, 80 steps) for the fast checks."""
    return simulate_turntable(tmp_path_factory.mktemp("tts") / "small",
                              config=turntable_config(steps=80, width=160, height=120), seed=1)


@pytest.mark.slow
def test_turntable_surface_and_background(turntable_scan, turntable_cloud):
    """Must show: surface error median <= 0.3 mm, p95 <= 1 mm; <= 0.5 % background left."""
    cloud, scene = turntable_cloud, turntable_scan.scene
    counts = cloud.stats["counts"]
    d, _ = surface_distance(scene, cloud.points.astype(np.float64))
    on = d <= ON_SURFACE_M
    assert np.median(d[on]) <= 0.3e-3
    assert np.percentile(d[on], 95) <= 1e-3
    assert (~on).mean() <= 0.005
    # the wall and the floor were in the frames (the check can fail): most of what was found
    assert counts["background_points_dropped"] >= 0.5 * len(cloud.points)
    # the object is really there: both objects and the table carry points
    _, sid = surface_distance(scene, cloud.points[on].astype(np.float64))
    for code in np.unique(sid):
        assert (sid == code).sum() >= 100


@pytest.mark.slow
def test_turntable_table_top_flat(turntable_scan, turntable_cloud):
    """Must show: the table top flat to <= 0.3 mm RMS, level in the table's frame (z = 0), and
    covered in >= 80 % of its free 5 mm cells."""
    p = turntable_cloud.points.astype(np.float64)
    d, sid = surface_distance(turntable_scan.scene, p)
    top = (sid == TABLE) & (d <= ON_SURFACE_M) & (np.hypot(p[:, 0], p[:, 1]) < 0.105)
    assert top.sum() >= 2000
    a = np.c_[p[top, :2], np.ones(top.sum())]
    coef, *_ = np.linalg.lstsq(a, p[top, 2], rcond=None)
    rms = np.sqrt(np.mean((p[top, 2] - a @ coef) ** 2))
    assert rms <= 0.3e-3
    assert rms <= 0.064e-3  # issue 30: the earlier figure stays (0.060 mm; 0.075 when jumps widened rows)
    assert np.degrees(np.arctan(np.hypot(*coef[:2]))) <= 0.05 and abs(coef[2]) <= 0.2e-3
    # the real target's coverage: >= 80 % of the table top's 5 mm cells that the objects leave free
    scene, q = turntable_scan.scene, 0.005
    centres = np.arange(-scene.table_radius_m, scene.table_radius_m, q) + q / 2
    cx, cy = np.meshgrid(centres, centres)
    cells = np.c_[cx.ravel(), cy.ravel()]
    free = (np.hypot(*cells.T) <= scene.table_radius_m - q) \
        & (np.hypot(*(cells - scene.cylinder_xy_m).T) > scene.cylinder_radius_m + q) \
        & (np.hypot(*(cells - scene.sphere_center_m[:2]).T) > 0.012 + q)  # the sphere's foot
    ij = np.floor((p[top, :2] + scene.table_radius_m) / q).astype(int)
    covered = np.zeros((len(centres), len(centres)), bool)
    covered[ij[:, 1], ij[:, 0]] = True
    assert covered.ravel()[free].mean() >= 0.8


@pytest.mark.slow
def test_turntable_true_colours(turntable_scan, turntable_cloud):
    """Must show: colour median |dRGB| <= 6 against the surfaces' true colours; the sources are
    counted, most points take a farther frame, and the paper's next frame alone would be far off
    here (1.125 deg later the point still lies under the stripe's glow)."""
    from lvlgpu.rangefinder.camera_model import CameraModel, world_to_pixels
    from lvlgpu.rangefinder.colour import bilinear_sample

    cloud, scene = turntable_cloud, turntable_scan.scene
    p = cloud.points.astype(np.float64)
    d, sid = surface_distance(scene, p)
    on = d <= ON_SURFACE_M
    truth = true_rgb(scene, sid[on], nearest_surface_point(scene, p[on], sid[on]))
    err = np.abs(cloud.colors[on].astype(float) - truth)
    assert np.median(err) <= 6
    counts = cloud.stats["counts"]
    sources = counts["colour_sources"]
    assert sum(sources.values()) == len(cloud.points)
    assert sources["nearest_clear"] >= 0.5 * len(cloud.points)
    src = cloud.extra["colour_source"][on]
    # under the glow stay only the points no frame of the turn shows clear (issue 30's second
    # pass; test_turntable_no_glow_where_the_turn_shows_it_clear): fewer than 1 %
    assert np.median(err[src == SOURCE_CLEAR]) <= 3 and (src == SOURCE_GLOW).mean() < 0.01
    assert counts["stripe_clearance_px"] >= 3
    # the next frame's colour of every point, through the true model: the laser's, not the surface's
    scan = turntable_scan.scanset()
    cal = scan.config.calibration
    model, k_total = CameraModel.from_calibration(cal), len(scan)
    frame = cloud.extra["frame"][on].astype(np.int64)
    nxt = np.zeros_like(truth)
    for k in range(0, k_total, 40):  # every 40th frame: enough points, few frames read
        sel = np.flatnonzero(frame == k)
        if not sel.size:
            continue
        phi = -np.radians(scan.config.scan.angles_deg()[(k + 1) % k_total]) * np.ones(sel.size)
        x, y = world_to_pixels(p[on][sel], phi, model, (0.0, 0.0, 0.0))
        img = scan.read_frame((k + 1) % k_total)[None]
        nxt[sel] = bilinear_sample(img, np.zeros(sel.size, np.int32), x, y)
    sampled = np.isin(frame, np.arange(0, k_total, 40))
    next_err = np.abs(nxt[sampled] - truth[sampled])
    assert np.median(next_err) >= 3 * max(np.median(err[sampled]), 1.0)


@pytest.fixture(scope="module")
def turntable_truth(turntable_scan):
    """The laser's truth of the full scan (sim.turntable.turntable_lines): every lit point the
    camera sees, per frame and row, table frame."""
    return turntable_lines(turntable_scan.config, turntable_scan.scene)


def _foot_distance(scene, xy: np.ndarray) -> np.ndarray:
    """Distance across the table top from the objects' feet (the cylinder's side, the sphere's
    12 mm ring of contact... its foot), metres."""
    cyl = np.hypot(*(xy - scene.cylinder_xy_m).T) - scene.cylinder_radius_m
    sph = np.hypot(*(xy - np.asarray(scene.sphere_center_m[:2])).T) - 0.012
    return np.minimum(cyl, sph)


def _cells_covered(p: np.ndarray, radius: float, q: float) -> np.ndarray:
    n = int(round(2 * radius / q))
    p = p[np.hypot(p[:, 0], p[:, 1]) < radius - 0.005]
    ij = np.floor((p[:, :2] + radius) / q).astype(int)
    covered = np.zeros((n, n), bool)
    covered[ij[:, 1], ij[:, 0]] = True
    return covered.ravel()


@pytest.mark.slow
def test_turntable_no_ring_lost_at_the_foot(turntable_scan, turntable_cloud, turntable_truth):
    """Must show (issue 30): the table top's 5 mm cells next to the objects' feet (0.5-2 cm out)
    are covered as the rest are (>= 3 cm out), of the cells the laser's truth lights and the
    camera sees; all free cells >= 90 % (82.8 % before: the slanted table-top stripe's rows were
    dropped as too wide)."""
    scene, q = turntable_scan.scene, 0.005
    r = scene.table_radius_m
    centres = np.arange(-r, r, q) + q / 2
    cx, cy = np.meshgrid(centres, centres)
    cells = np.c_[cx.ravel(), cy.ravel()]
    foot = _foot_distance(scene, cells)
    free = (np.hypot(*cells.T) <= r - q) & (foot > q)
    p = turntable_cloud.points.astype(np.float64)
    d, sid = surface_distance(scene, p)
    got = _cells_covered(p[(sid == TABLE) & (d <= ON_SURFACE_M)], r, q)
    truth = turntable_truth
    seen = _cells_covered(truth.points[truth.surface_id == TABLE], r, q)
    ring = free & seen & (foot > q) & (foot <= 0.02)
    rest = free & seen & (foot >= 0.03)
    assert ring.sum() >= 150 and rest.sum() >= 500
    assert got[ring].mean() >= 0.95 and got[ring].mean() >= got[rest].mean() - 0.03
    assert got[free].mean() >= 0.9
    # the table's rows the truth lights are found, near the feet as elsewhere
    tp = truth.points[truth.surface_id == TABLE]
    near = (_foot_distance(scene, tp[:, :2]) <= 0.02) & (np.hypot(tp[:, 0], tp[:, 1]) < 0.1)
    keys = set(zip(turntable_cloud.extra["frame"].tolist(), turntable_cloud.extra["row"].tolist()))
    frame_row = np.c_[truth.frame, truth.row][truth.surface_id == TABLE]
    found = np.array([(f, rr) in keys for f, rr in frame_row.tolist()])
    far = (_foot_distance(scene, tp[:, :2]) >= 0.03) & (np.hypot(tp[:, 0], tp[:, 1]) < 0.1)
    assert found[near].mean() >= 0.85 and found[far].mean() >= 0.85


@pytest.mark.slow
def test_turntable_no_glow_where_the_turn_shows_it_clear(turntable_scan, turntable_cloud,
                                                         turntable_truth):
    """Must show (issue 30): no point is coloured under the glow where a frame within a quarter
    turn of its own shows it clear of the true stripe (the laser's truth, projected; 2 px spare
    for the detection); under 1 % of the points stay under the glow (19 % when the search saw
    only its chunk's frames); the points the second pass coloured take their true colour."""
    from lvlgpu.rangefinder.camera_model import CameraModel, world_to_pixels
    from lvlgpu.rangefinder.clear import FILL_ROWS, fill_rows
    from lvlgpu.rangefinder.colour import inside_image

    cloud, scene = turntable_cloud, turntable_scan.scene
    scan = turntable_scan.scanset()
    k_total, (h, w) = len(scan), scan.shape
    model = CameraModel.from_calibration(scan.config.calibration)
    phi = -np.radians(scan.config.scan.angles_deg()).astype(np.float32)
    truth = turntable_truth
    u_true, _ = world_to_pixels(truth.points.astype(np.float32), phi[truth.frame], model, (0.0, 0.0, 0.0))
    stripes = np.full((k_total, h), np.nan, np.float32)
    stripes[truth.frame, truth.row] = u_true
    stripes = fill_rows(stripes, FILL_ROWS)
    src = cloud.extra["colour_source"]
    counts = cloud.stats["counts"]
    assert (src == SOURCE_GLOW).mean() < 0.01
    assert counts["colour_second_pass"]["under_glow_before"] >= 0.1 * len(src)
    glow = np.flatnonzero(src == SOURCE_GLOW)
    clearance = counts["stripe_clearance_px"] + 2.0
    shown_clear = np.zeros(glow.size, bool)
    pts, own = cloud.points[glow], cloud.extra["frame"][glow].astype(np.int64)
    for off in range(-k_total // 4, k_total // 4 + 1):
        j = (own + off) % k_total
        x, y = world_to_pixels(pts, phi[j], model, (0.0, 0.0, 0.0))
        row = np.clip(np.round(np.nan_to_num(y)), 0, h - 1).astype(np.int64)
        s = stripes[j, row]
        shown_clear |= inside_image(x, y, width=w, height=h) & (np.isnan(s) | (np.abs(x - s) > clearance))
    assert not shown_clear.any()
    # the colours the second pass found, against the surfaces' true colours
    p = cloud.points.astype(np.float64)
    d, sid = surface_distance(scene, p)
    on = d <= ON_SURFACE_M
    err = np.abs(cloud.colors[on].astype(float)
                 - true_rgb(scene, sid[on], nearest_surface_point(scene, p[on], sid[on])))
    assert np.median(err[src[on] == SOURCE_CLEAR]) <= 3 and np.median(err) <= 1.4


def test_turntable_config_keys(tmp_path):
    cfg = turntable_config()
    assert cfg.scan.mount == "turntable" and cfg.calibration.mount == "turntable"
    assert cfg.calibration.working_radius_m == pytest.approx(0.125)
    # the table-top point stays as typed (not moved to the axis point nearest the camera)
    assert cfg.calibration.head_center_m == pytest.approx((0.0, 0.044536, 0.390406))


def test_small_turntable_in_table_frame(small_turntable):
    """A coarse scan still lands on the objects, in the table's frame (no shift search)."""
    cloud = scan_to_cloud(small_turntable.scanset(), CloudSettings())
    d, _ = surface_distance(small_turntable.scene, cloud.points.astype(np.float64))
    assert len(cloud.points) >= 1000
    assert np.median(d) <= 1e-3
    assert cloud.stats["mount"] == "turntable"
    assert cloud.stats["counts"]["reliable_pairs"] == 0  # the turn is the stepper's, never measured


def _cli(capsys, *argv):
    """(exit status, stderr) of ``lvlgpu ARGV`` run in this process."""
    try:
        rc = main(list(argv))
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


def _refused(rc, err, key):
    assert rc == 2 and key in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err


def _copy(scan, tmp_path, edit):
    """The scan set copied, its scan.toml edited as a dict by ``edit``."""
    import tomllib

    import tomli_w

    root = tmp_path / "scan"
    shutil.copytree(scan.root, root)
    path = root / "scan.toml"
    data = tomllib.loads(path.read_text())
    edit(data)
    path.write_text(tomli_w.dumps(data))
    return root


@pytest.mark.parametrize("key", ["head_axis", "head_center_m"])
def test_turntable_without_axis_is_bad_input(small_turntable, tmp_path, capsys, key):
    root = _copy(small_turntable, tmp_path, lambda d: d["calibration"].pop(key))
    out = tmp_path / "c.ply"
    _refused(*_cli(capsys, "cloud", str(root), "-o", str(out)), f"calibration.{key}")
    assert not out.exists()


def test_turntable_without_calibration_is_bad_input(small_turntable, tmp_path, capsys):
    root = _copy(small_turntable, tmp_path, lambda d: d.pop("calibration"))
    _refused(*_cli(capsys, "cloud", str(root), "-o", str(tmp_path / "c.ply")), "calibration.head_axis")


def test_empty_working_volume_is_bad_input(small_turntable, tmp_path, capsys):
    root = _copy(small_turntable, tmp_path, lambda d: d["scan"].update(working_radius_m=0.0001))
    assert load_scanset_config(root / "scan.toml").scan.working_radius_m == 0.0001
    out = tmp_path / "c.ply"
    _refused(*_cli(capsys, "cloud", str(root), "-o", str(out)), "scan.working_radius_m")
    assert not out.exists()


def test_unknown_mount_is_bad_input(small_turntable, tmp_path, capsys):
    root = _copy(small_turntable, tmp_path, lambda d: d["scan"].update(mount="gantry"))
    _refused(*_cli(capsys, "cloud", str(root), "-o", str(tmp_path / "c.ply")), "scan.mount")


def test_working_volume_keys_narrow_the_cloud(small_turntable, tmp_path):
    """A lower working height drops the tops of the objects and counts them."""
    wide = scan_to_cloud(small_turntable.scanset(), CloudSettings())
    root = _copy(small_turntable, tmp_path, lambda d: d["scan"].update(working_height_m=0.04))
    from lvlgpu.io.scanset import ScanSet

    low = scan_to_cloud(ScanSet(root), CloudSettings())
    assert low.points[:, 2].max() <= 0.04
    assert wide.points[:, 2].max() > 0.06
    assert low.stats["counts"]["background_points_dropped"] > wide.stats["counts"]["background_points_dropped"]
    assert low.stats["counts"]["working_volume"]["height_m"] == 0.04


def test_acquire_turns_a_turntable_on_grbl(tmp_path):
    """`lvlgpu acquire` turns the table through GRBL's X axis as it turns a head: the simulated
    controller and camera give the simulator's own turntable scan, frame for frame."""
    from lvlgpu.config import dumps_scanset_config
    from lvlgpu.hardware.acquire import LOG_NAME
    from lvlgpu.io.scanset import ScanSet

    config = turntable_config(steps=12, width=96, height=72)
    toml = tmp_path / "scan.toml"
    toml.write_text(dumps_scanset_config(config))
    out = tmp_path / "acquired"
    rc = main(["-q", "acquire", "--port", "sim://?move_time=0.01", "--camera", "sim:seed=3", "-o", str(out),
               "--config", str(toml), "--settle", "0", "--timeout", "1"])
    assert rc == 0
    reference = simulate_turntable(tmp_path / "reference", config=config, seed=3, workers=1)
    got, want = ScanSet(out), reference.scanset()
    assert got.config == want.config and got.config.scan.mount == "turntable"
    for k in range(len(want)):
        np.testing.assert_array_equal(got.read_frame(k), want.read_frame(k))
    log = [json.loads(line) for line in (out / LOG_NAME).read_text().splitlines()]
    assert [round(r["commanded_deg"], 6) for r in log] == [round(30.0 * k, 6) for k in range(12)]


@pytest.mark.slow
def test_planes_of_a_turntable_cloud(turntable_scan, turntable_cloud):
    """The planes stage on a turntable's cloud (issue 21's planes check, for the turntable): the table
    top is found level in the table's frame at its true height, and nothing off the true surfaces
    (the cylinder's cap, seen nearly edge-on from 1 cm above it, may or may not make the area)."""
    from lvlgpu.config import LevelSettings
    from lvlgpu.planes.extract import extract_planes

    scene = turntable_scan.scene
    settings = LevelSettings(qd_m=0.004, min_area_m2=0.003, level_step_m=0.002, max_gap_m=0.02,
                             min_hole_m2=0.0005)
    res = extract_planes(turntable_cloud.points, turntable_cloud.colors, settings=settings)
    records = [p.record for p in res.planes]
    heights = [r["offset_m"] * np.sign(r["normal"][2]) for r in records]
    assert records, "no plane found"
    for rec, z in zip(records, heights):
        assert abs(rec["normal"][2]) >= np.cos(np.radians(0.1))
        assert min(abs(z), abs(z - scene.cylinder_height_m)) <= 0.3e-3, heights
    table = [r for r, z in zip(records, heights) if abs(z) <= 0.3e-3]
    assert len(table) == 1
    top_area = np.pi * scene.table_radius_m ** 2
    assert 0.6 * top_area <= table[0]["area_m2"] <= top_area


@pytest.mark.slow
def test_stripe_on_the_still_wall_repeats(turntable_scan):
    """The stripe on the still wall behind the table (saturated cores with bloom, 2 DN noise) repeats
    within 0.05 px across the 320 frames (the real webcam's figure), in rows it crosses in every frame."""
    from lvlgpu.rangefinder.laser import detect_laser

    scan = turntable_scan.scanset()
    rows = slice(0, 170)  # above the objects: the wall alone
    u = np.concatenate([np.asarray(detect_laser(np.stack([scan.read_frame(k)[rows] for k in range(k0, k0 + 32)])).u)
                        for k0 in range(0, len(scan), 32)])
    always = np.isfinite(u).all(axis=0)
    assert always.sum() >= 100
    assert np.median(np.std(u[:, always], axis=0)) <= 0.05


def test_run_on_a_turntable_reports_the_mount(small_turntable, tmp_path, capsys):
    """`lvlgpu run` follows the mount: summary.json counts the background dropped and the colour
    sources, and report.html says so."""
    out = tmp_path / "out"
    rc, err = _cli(capsys, "-q", "run", str(small_turntable.root), "-o", str(out))
    assert rc == 0, err
    counts = json.loads((out / "summary.json").read_text())["cloud_stats"]["counts"]
    assert counts["background_points_dropped"] > 0
    assert sum(counts["colour_sources"].values()) == counts["points"]
    html = (out / "report.html").read_text()
    assert "Mount: turntable" in html and "background points outside the working volume" in html


def test_shift_colours_on_a_turntable_are_bad_input(small_turntable, tmp_path, capsys):
    out = tmp_path / "c.ply"
    _refused(*_cli(capsys, "cloud", str(small_turntable.root), "-o", str(out), "--colour", "shift"), "--colour")
    assert not out.exists()


def test_calibration_file_without_mount_on_a_turntable(small_turntable, tmp_path):
    """A hand-written --calibration table without `mount`, used on a turntable scan, keeps its
    table-top point (it is read as a turntable's): the same cloud as the scan.toml's own table."""
    import tomllib

    import tomli_w

    from lvlgpu.config import load_calibration
    from lvlgpu.io.scanset import ScanSet

    table = tomllib.loads((small_turntable.root / "scan.toml").read_text())["calibration"]
    table.pop("mount")
    cal_file = tmp_path / "calibration.toml"
    cal_file.write_text(tomli_w.dumps({"calibration": table}))
    root = _copy(small_turntable, tmp_path, lambda d: d.pop("calibration"))
    ref = scan_to_cloud(small_turntable.scanset(), CloudSettings())
    got = scan_to_cloud(ScanSet(root), CloudSettings(calibration=load_calibration(cal_file),
                                                     calibration_source=str(cal_file)))
    assert load_calibration(cal_file).head_center_m != pytest.approx(table["head_center_m"])  # as a head's
    np.testing.assert_allclose(got.points, ref.points, atol=1e-6)


def test_turntable_scan_registers_without_a_prior(small_turntable):
    """register follows the mount: a turntable's cloud is in the table's frame, and where the
    object stood on the table in another scan is a pose nothing measured, so its scan set enters
    registration as a cloud file does (no prior, the coarse search), not placed by scan.toml."""
    from lvlgpu.engine.place import load_input

    (tt,) = load_input(str(small_turntable.root))
    assert tt.kind == "scanset" and not tt.has_pose and tt.prior is None
    assert tt.scan is not None and len(tt.scan[0]) == len(tt.points)


# -- issue 31: the planes stage at an object's scale -------------------------------------------

def _visible_disc_m2(scene) -> float:
    """The table top the camera can see: its disc less the cylinder's footprint (the sphere
    touches it at a point)."""
    return np.pi * (scene.table_radius_m ** 2 - scene.cylinder_radius_m ** 2)


def _visible_top_m2(config, scene, *, step_m: float = 0.0005) -> float:
    """The table top the scan can see, from the simulator's geometry alone: the cells of a
    ``step_m`` grid on the disc (outside the cylinder's foot) that, at a turn where the laser's
    sheet crosses them, both the emitter lights and the camera sees inside its image (the sim's
    own ray caster, as its renderer and ``turntable_lines`` use), less the markers' black cells
    (the stripe all but vanishes on them: no point, by the renderer's design). m^2."""
    import cv2

    from lvlgpu.rangefinder.device import head_rotation
    from lvlgpu.sim import turntable as sim

    cal, cam = config.calibration, config.camera
    m = head_rotation(cal)  # camera -> rest
    centre = m @ -np.asarray(cal.head_center_m, np.float64)
    n = m @ np.asarray(cal.laser_plane[:3], np.float64)
    emitter = sim._emitter(centre, n)
    k_mat, dist = np.asarray(cal.camera_matrix, np.float64), np.asarray(cal.distortion, np.float64)
    r = scene.table_radius_m
    g = np.arange(-r + step_m / 2, r, step_m)
    x, y = np.meshgrid(g, g)
    q = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    cx, cy = scene.cylinder_xy_m
    q = q[(q[:, 0] ** 2 + q[:, 1] ** 2 <= r ** 2) & ((q[:, 0] - cx) ** 2 + (q[:, 1] - cy) ** 2 > scene.cylinder_radius_m ** 2)]
    # the turns phi at which R_z(phi) q lies in the sheet n . (p - emitter) = 0: a cos + b sin = c
    a, b, c = n[0] * q[:, 0] + n[1] * q[:, 1], n[1] * q[:, 0] - n[0] * q[:, 1], float(n @ emitter)
    rho = np.hypot(a, b)
    crossed = np.abs(c) <= rho
    seen = np.zeros(len(q), bool)
    for sign in (1.0, -1.0):
        phi = np.arctan2(b, a) + sign * np.arccos(np.clip(c / np.maximum(rho, 1e-12), -1.0, 1.0))
        e_t = sim._rotate_each(np.broadcast_to(emitter, q.shape), -phi)
        o_t = sim._rotate_each(np.broadcast_to(centre, q.shape), -phi)
        lit = sim._hit_objects(scene, e_t, q - e_t)[0] >= 1.0 - 1e-7
        unhidden = sim._hit_objects(scene, o_t, q - o_t)[0] >= 1.0 - 1e-7
        p_cam = (sim._rotate_each(q, phi) - centre) @ m
        uv = cv2.projectPoints(p_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k_mat, dist)[0][:, 0]
        in_image = (p_cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width_px - 1) & (uv[:, 1] >= -0.5) \
            & (uv[:, 1] < cam.height_px - 0.5)
        seen |= crossed & lit & unhidden & in_image
    return float(np.count_nonzero(seen & (sim.marker_value(scene, q) != 0)) * step_m ** 2)


@pytest.mark.slow
def test_run_with_no_options_finds_the_table_top(turntable_scan, tmp_path, capsys):
    """`lvlgpu run` on the turntable's scan set, no options: qD and min area from the working
    volume (1 mm, 1 cm^2, printed and in summary.json), the table top level within 0.2 degrees of
    the axis at its height, as one plane whose area is within the issue's 5 % of the visible top.

    The visible top, from the simulator's geometry (``_visible_top_m2``): the disc less the
    cylinder's foot is 341.6 cm^2; 9.9 cm^2 of it the laser never lights and 7.9 the camera never
    sees (around the sphere's and the cylinder's feet), 0.8 more is lit and seen only at different
    turns, and 12.6 are the markers' black cells (no stripe): 314.9 cm^2 visible. Measured: one
    plane of 304.1 cm^2 (96.6 %; 312.4 cm^2 before the table frame's up of 466dd0c).

    The cloud's floor under qD is measured and recorded, and below the default here (its lines
    fill cells of 0.89 mm), so qD stays 1 mm. Every plane is level and at the table's or the
    cylinder cap's height: the 1.5 cm^2 plane tilted 2.2 deg at the cap's edge (one line on the cap,
    the cylinder's side below it) bends 13.7 deg across it and is no plane (docs/planes.md)."""
    import logging

    out = tmp_path / "out"
    logging.getLogger("lvlgpu").setLevel(logging.INFO)
    rc, err = _cli(capsys, "run", str(turntable_scan.root), "-o", str(out), "--no-report")
    assert rc == 0, err
    assert "qD 1 mm, min area 1 cm^2" in err
    summary = json.loads((out / "summary.json").read_text())
    levels = summary["settings"]["levels"]
    assert levels["qd_m"] == pytest.approx(0.001) and levels["min_area_m2"] == pytest.approx(1e-4)
    assert levels["max_gap_m"] == pytest.approx(0.005) and levels["level_step_m"] == pytest.approx(0.0004)
    floor = summary["settings"]["scale"]
    assert floor["raised"] is False and floor["default_qd_m"] == floor["qd_m"] == pytest.approx(0.001)
    assert 0.0005 <= floor["measured"]["floor_m"] <= 0.001
    planes = json.loads((out / "planes.json").read_text())["planes"]
    cap_z = turntable_scan.scene.cylinder_height_m
    for p in planes:
        z = p["offset_m"] * np.sign(p["normal"][2])
        assert abs(p["normal"][2]) >= np.cos(np.radians(0.2)) and min(abs(z), abs(z - cap_z)) <= 1e-3, p["normal"]
    top = [p for p in planes if abs(p["normal"][2]) >= np.cos(np.radians(0.2)) and abs(p["offset_m"]) <= 1e-3]
    assert top, [(p["normal"], p["offset_m"]) for p in planes]
    assert len(top) == 1, [(p["normal"], p["offset_m"], p["area_m2"]) for p in top]
    visible = _visible_top_m2(turntable_scan.config, turntable_scan.scene)
    disc = _visible_disc_m2(turntable_scan.scene)
    assert 0.88 * disc <= visible <= 0.95 * disc, (visible, disc)  # the shadows and markers: 8 %
    assert abs(top[0]["area_m2"] - visible) <= 0.05 * visible, (top[0]["area_m2"], visible)
    assert summary["timings"]["planes_s"] <= 5.0  # a loose bound: the benchmark is scripts/bench_planes.py --turntable


def test_planes_of_a_turntable_cloud_take_the_object_scale(small_turntable, tmp_path, capsys):
    """`lvlgpu planes` on the cloud `lvlgpu cloud` wrote from a turntable's scan set reads its
    working volume from CLOUD.summary.json (qD 1 mm, 1 cm^2), qD raised to the cloud's own floor
    (this small scan's 80 steps of 4.5 degrees and 120 camera rows fill no cells of 1 mm: its
    floor is some 4 mm, recorded with why); --qd wins; a cloud without such a summary keeps a
    room's 5 cm and 1 m^2."""
    cloud = tmp_path / "t.ply"
    rc, err = _cli(capsys, "-q", "cloud", str(small_turntable.root), "-o", str(cloud))
    assert rc == 0, err
    rc, err = _cli(capsys, "-q", "planes", str(cloud), "-o", str(tmp_path / "p"), "--no-report", "--no-preview")
    assert rc == 0, err
    settings = json.loads((tmp_path / "p" / "summary.json").read_text())["settings"]
    floor = settings["scale"]["qd_floor"]
    assert floor["default_qd_m"] == pytest.approx(0.001) and settings["min_area_m2"] == pytest.approx(1e-4)
    assert floor["raised"] and settings["qd_m"] == floor["qd_m"] == floor["measured"]["floor_m"]
    assert 0.002 < settings["qd_m"] < 0.008 and settings["level_step_m"] == pytest.approx(0.4 * settings["qd_m"])
    assert settings["scale"]["working_radius_m"] == pytest.approx(0.125)
    rc, err = _cli(capsys, "-q", "planes", str(cloud), "-o", str(tmp_path / "q"), "--no-report", "--no-preview",
                   "--qd", "0.002")
    settings = json.loads((tmp_path / "q" / "summary.json").read_text())["settings"]
    assert settings["qd_m"] == 0.002 and settings["min_area_m2"] == pytest.approx(1e-4)
    assert settings["level_step_m"] == pytest.approx(0.0008)
    bare = tmp_path / "bare.ply"
    shutil.copy(cloud, bare)
    rc, err = _cli(capsys, "-q", "planes", str(bare), "-o", str(tmp_path / "r"), "--no-report", "--no-preview")
    settings = json.loads((tmp_path / "r" / "summary.json").read_text())["settings"]
    assert (settings["qd_m"], settings["min_area_m2"], settings["scale"]) == (0.05, 1.0, "room")
