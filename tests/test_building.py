"""The building simulator: its geometry and truth, the rays of a rotary head, occlusion by walls,
the campaign's pose errors, and ``lvlgpu simulate --building`` on disk."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lvlgpu.cli.main import main
from lvlgpu.config import load_scanset_config
from lvlgpu.errors import InputError
from lvlgpu.io.clouds import read_cloud
from lvlgpu.sim.building import (CEILING_ID, FLOOR_ID, default_building, merged_true_cloud, simulate_campaign,
                                 write_campaign)

NOISE = 0.002


@pytest.fixture(scope="module")
def building():
    return default_building()


@pytest.fixture(scope="module")
def campaign():
    return simulate_campaign(12, seed=3, steps=240, rows=30, noise_m=NOISE)


def test_building_has_what_the_issue_asks(building):
    truth = building.to_json()
    rooms = {r["name"]: r for r in truth["rooms"]}
    assert {"R1", "R2", "R3", "R4", "corridor"} <= set(rooms)
    # areas from the polygons' own coordinates (shoelace), against the rectangles' sides
    assert rooms["R1"]["area_m2"] == pytest.approx(4.94 * 3.88)
    assert rooms["corridor"]["area_m2"] == pytest.approx(12.0 * 1.6)
    # R3 + R4 + the slanted wall's footprint fill the strip north of the corridor
    slant = building.walls[7]
    strip = 12.0 * (9.6 - 5.72)
    footprint = slant.thickness_m * (9.6 - 5.72)  # a parallelogram: thickness x height over its slant
    assert rooms["R3"]["area_m2"] + rooms["R4"]["area_m2"] + footprint / math.sin(math.atan2(3.88, 1.0)) \
        == pytest.approx(strip, abs=1e-9)
    angles = {round(math.degrees(math.atan2(*(np.subtract(w.p1, w.p0)[::-1]))) % 180.0, 3) for w in building.walls}
    assert any(a % 90.0 > 1.0 for a in angles), "one wall not at 90 degrees"
    doors = truth["doors"]
    assert len(doors) == 6 and all(d["width_m"] >= 0.6 for d in doors)
    # the loop: corridor -> R1 -> R2 -> corridor through doors
    links = {frozenset(d["rooms"]) for d in doors}
    assert {frozenset(("R1", "corridor")), frozenset(("R1", "R2")), frozenset(("R2", "corridor"))} <= links


def _box_surface_distance(building, points, surface):
    """Distance of each point to the surface of its wall's solid (min over the wall's boxes)."""
    out = np.full(len(points), np.inf)
    for w in building.walls:
        m = surface == w.id
        rel = points[m, :2] - np.asarray(w.p0)
        s, n, z = rel @ w.direction, rel @ w.left, points[m, 2]
        h = w.thickness_m / 2
        best = np.full(m.sum(), np.inf)
        for s0, s1, z0, z1 in w.boxes(building.height_m):
            lo, hi = np.array([s0, -h, z0]), np.array([s1, h, z1])
            q = np.stack([s, n, z], 1)
            outside = np.linalg.norm(np.maximum(np.maximum(lo - q, q - hi), 0.0), axis=1)
            inside = np.min(np.minimum(q - lo, hi - q), axis=1)
            best = np.minimum(best, np.where(outside > 0, outside, np.abs(inside)))
        out[m] = best
    return out


def test_points_lie_on_the_surfaces_they_name(building, campaign):
    for p in campaign.positions[:4]:
        world = p.points @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3]
        floor, ceiling = p.surface == FLOOR_ID, p.surface == CEILING_ID
        # range noise along rays that meet the floor at a slant moves a point by at most a few sigma
        assert np.abs(world[floor, 2]).max() < 6 * NOISE
        assert np.abs(world[ceiling, 2] - building.height_m).max() < 6 * NOISE
        walls = (p.surface >= 0) & (p.surface < len(building.walls))
        assert walls.mean() > 0.3
        d = _box_surface_distance(building, world[walls], p.surface[walls])
        assert np.percentile(d, 99) < 4 * NOISE and d.max() < 8 * NOISE
        # the building is closed: every ray of the head (steps x rows) meets something
        assert len(p.points) == 240 * 30


def test_walls_occlude(building, campaign):
    """No point is seen through a wall: the plan segment from its ray's origin to it crosses no
    full-height wall piece (shapely as the oracle), and a wall's far face is never seen."""
    shapely = pytest.importorskip("shapely")
    from shapely.geometry import LineString, Polygon
    from shapely.prepared import prep

    from lvlgpu.sim.building import _box_corners, head_rays

    solid = shapely.union_all([Polygon(_box_corners(w, s0, s1)) for w in building.walls
                               for s0, s1, z0, z1 in w.boxes(building.height_m) if z0 == 0.0])
    inner = prep(solid.buffer(-0.003))  # a point on a face touches the solid, it must not enter it
    rng = np.random.default_rng(0)
    for p in campaign.positions[::3]:
        origins, _ = head_rays(p.true_position_m, p.true_start_angle_deg, steps=240, rows=30)
        world = p.points @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3]
        pick = rng.choice(len(world), 400, replace=False)
        for k in pick:
            a, b = origins[k, :2], world[k, :2]
            end = b - 0.01 * (b - a) / np.linalg.norm(b - a)
            assert not inner.intersects(LineString([a, end])), (p.name, k)
    # the far side: from R1 the corridor wall's corridor face (y 4.0) is seen only through D1 and D3-D2
    r1 = [p for p in campaign.positions if p.room == "R1"]
    assert r1
    for p in r1:
        world = p.points @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3]
        assert not ((p.surface == 4) & (np.abs(world[:, 1] - 4.0) < 0.01) & (world[:, 0] < 1.5)).any()


def test_pose_errors_are_bounded_and_seeded(campaign):
    ps = campaign.positions
    assert ps[0].position_m == ps[0].true_position_m and np.allclose(ps[0].matrix, np.eye(4))
    dxy = [math.dist(p.position_m[:2], p.true_position_m[:2]) for p in ps[1:]]
    dz = [abs(p.position_m[2] - p.true_position_m[2]) for p in ps[1:]]
    da = [abs(p.start_angle_deg - p.true_start_angle_deg) for p in ps[1:]]
    assert max(dxy) <= 0.15 and max(dz) <= 0.05 and max(da) <= 8.0
    assert max(dxy) > 0.08 and max(da) > 4.0  # the errors are real, not all tiny
    # the cloud as scan.toml places it: the head's point of view moved from the true pose to the nominal
    p = ps[5]
    world = p.points @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3]
    a = math.radians(p.true_start_angle_deg - p.start_angle_deg)
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    expected = (p.points - p.position_m) @ rz.T + p.true_position_m
    assert np.allclose(world, expected, atol=1e-9)
    again = simulate_campaign(12, seed=3, steps=240, rows=30, noise_m=NOISE)
    assert np.array_equal(again.positions[5].points, p.points)
    other = simulate_campaign(12, seed=4, steps=240, rows=30, noise_m=NOISE)
    assert other.positions[5].position_m != p.position_m


def test_the_route_closes_a_loop_through_every_room(campaign):
    rooms = [p.room for p in campaign.positions]
    assert {"R1", "R2", "R3", "R4", "corridor"} <= set(rooms)
    # walking order: the last position is back near the first (the loop closes)
    first, last = campaign.positions[0].true_position_m, campaign.positions[-1].true_position_m
    steps = [math.dist(a.true_position_m[:2], b.true_position_m[:2])
             for a, b in zip(campaign.positions, campaign.positions[1:])]
    assert math.dist(first[:2], last[:2]) < 1.5 * max(steps)


def test_merged_true_cloud(campaign):
    pts, cols = merged_true_cloud(campaign)
    assert len(pts) == sum(len(p.points) for p in campaign.positions) == len(cols)
    assert pts[:, 0].min() > -0.05 and pts[:, 0].max() < 12.05 and pts[:, 1].max() < 9.65


def test_simulate_building_cli(tmp_path):
    out = tmp_path / "site"
    assert main(["-q", "simulate", "--building", str(out), "--positions", "12", "--steps", "90", "--rows", "12",
                 "--seed", "2"]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["n_positions"] == 12 and len(truth["positions"]) == 12 and truth["loop"]
    assert {"walls", "plan_walls", "rooms", "doors"} <= set(truth["building"])
    p = truth["positions"][4]
    cfg = load_scanset_config(out / p["path"] / "scan.toml")
    assert cfg.scan.position_m == pytest.approx(p["position_m"])
    assert cfg.scan.start_angle_deg == pytest.approx(p["start_angle_deg"])
    cloud = read_cloud(out / p["path"] / "cloud.ply")
    assert len(cloud.points) == p["points"]
    world = cloud.points @ np.asarray(p["world_from_scan"])[:3, :3].T + np.asarray(p["world_from_scan"])[:3, 3]
    assert world[:, 2].min() > -0.02 and world[:, 2].max() < 2.62
    # an earlier output is replaced whole
    assert main(["-q", "simulate", "--building", str(out), "--positions", "13", "--steps", "90", "--rows", "12"]) == 0
    assert json.loads((out / "truth.json").read_text())["n_positions"] == 13


@pytest.mark.parametrize("argv, key", [(["--positions", "5"], "--positions"), (["--positions", "41"], "--positions"),
                                       (["--rows", "1"], "--rows"), (["--noise", "-1"], "--noise")])
def test_simulate_building_bad_input(tmp_path, capsys, argv, key):
    out = tmp_path / "site"
    assert main(["-q", "simulate", "--building", str(out), "--steps", "90", *argv]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_campaign_arguments_checked():
    with pytest.raises(InputError, match="positions"):
        simulate_campaign(11)


def test_write_campaign_refuses_a_foreign_folder(tmp_path, campaign):
    (tmp_path / "mine.txt").write_text("keep")
    with pytest.raises(InputError):
        write_campaign(campaign, tmp_path)
    assert (tmp_path / "mine.txt").read_text() == "keep"


def test_frames_of_a_position_make_a_cloud_on_the_building(tmp_path, building, campaign):
    """A position's rendered frames (the test scanner, 96 x 72 px) through the rangefinder pipeline give
    a cloud on the building's surfaces once moved by the truth's world_from_scan."""
    import dataclasses

    from lvlgpu.config import CloudSettings, ScanSetConfig
    from lvlgpu.io.scanset import write_scanset
    from lvlgpu.rangefinder import scan_to_cloud
    from lvlgpu.sim.building import render_building_frame
    from lvlgpu.sim.scan import sim_config

    p = campaign.positions[2]
    base = sim_config(steps=24, width=96, height=72)
    true = dataclasses.replace(base, scan=dataclasses.replace(base.scan, position_m=p.true_position_m,
                                                               start_angle_deg=p.true_start_angle_deg))
    nominal = dataclasses.replace(base, scan=dataclasses.replace(base.scan, position_m=p.position_m,
                                                                  start_angle_deg=p.start_angle_deg))
    frames = [render_building_frame(building, true, float(phi), rng=np.random.default_rng(k))
              for k, phi in enumerate(np.deg2rad(true.scan.angles_deg()))]
    scan = write_scanset(tmp_path / "pos", ScanSetConfig(camera=nominal.camera, laser=nominal.laser,
                                                         scan=nominal.scan), frames)
    cloud = scan_to_cloud(scan, CloudSettings())
    world = np.asarray(cloud.points, np.float64) @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3]
    assert len(world) > 500
    dist = np.minimum(np.abs(world[:, 2]), np.abs(world[:, 2] - building.height_m))
    for w in building.walls:
        dist = np.minimum(dist, _box_surface_distance(building, world, np.full(len(world), w.id)))
    # 96 px wide: a pixel of laser column is ~0.9 m of depth at 5 m, so far points scatter
    assert np.median(dist) < 0.02 and np.mean(dist < 0.1) > 0.8


def test_simulate_building_cli_frames(tmp_path):
    from lvlgpu.io.scanset import ScanSet

    out = tmp_path / "site"
    assert main(["-q", "simulate", "--building", str(out), "--positions", "12", "--steps", "60", "--rows", "8",
                 "--frames", "3,16,12"]) == 0
    scan = ScanSet(out / "pos-05")
    assert len(scan) == 3 and (out / "pos-05" / "frames" / "000002.png").is_file()
    assert main(["-q", "simulate", "--building", str(tmp_path / "x"), "--frames", "1,16,12"]) == 2
