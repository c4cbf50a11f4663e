"""Floor plans of the simulated building, against its truth: walls (offset, angle, thickness), rooms
(areas), doors (widths), nothing that is not there; the files; the CLI; bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("shapely")
pytest.importorskip("ezdxf")

from lvlgpu.cli.main import main  # noqa: E402
from lvlgpu.errors import InputError  # noqa: E402
from lvlgpu.planes import extract_planes  # noqa: E402
from lvlgpu.planes.floorplan import FloorPlanSettings, floor_plan  # noqa: E402
from lvlgpu.sim.atlanta import rigid_move  # noqa: E402
from lvlgpu.sim.building import merged_true_cloud, simulate_campaign  # noqa: E402

WALL_OFFSET_M, WALL_ANGLE_DEG, AREA_REL, DOOR_WIDTH_M, STRAY_M = 0.02, 0.5, 0.015, 0.05, 0.05


@pytest.fixture(scope="module")
def campaign():
    return simulate_campaign(16, seed=1, steps=480, rows=40)


@pytest.fixture(scope="module")
def merged(campaign):
    pts, cols = merged_true_cloud(campaign)
    return pts, cols, extract_planes(pts, cols)


@pytest.fixture(scope="module")
def plan(campaign, merged):
    pts, _, planes = merged
    return floor_plan(pts, planes, positions=[p.true_position_m for p in campaign.positions])


def _seg_distance(p, a, b) -> float:
    a, b, p = np.asarray(a), np.asarray(b), np.asarray(p)
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * (b - a))))


def _line_distance(p, a, b) -> float:
    a, b, p = np.asarray(a), np.asarray(b), np.asarray(p)
    d = (b - a) / np.linalg.norm(b - a)
    r = p - a
    return float(abs(r[0] * d[1] - r[1] * d[0]))


def _angle_deg(a0, a1, b0, b1) -> float:
    da = np.subtract(a1, a0)
    db = np.subtract(b1, b0)
    c = abs(da @ db) / np.linalg.norm(da) / np.linalg.norm(db)
    return math.degrees(math.acos(min(1.0, c)))


def _transform_truth(truth: dict, m: np.ndarray | None) -> dict:
    """The building's truth moved by a 4x4 rigid transform about z (plan coordinates)."""
    if m is None:
        return truth
    r, t = m[:2, :2], m[:2, 3]

    def f(p):
        return list(r @ np.asarray(p) + t)

    out = json.loads(json.dumps(truth))
    for w in out["plan_walls"]:
        w["p0"], w["p1"] = f(w["p0"]), f(w["p1"])
    for d in out["doors"]:
        d["p0"], d["p1"] = f(d["p0"]), f(d["p1"])
    for room in out["rooms"]:
        room["polygon"] = [f(p) for p in room["polygon"]]
    return out


def check_plan_against_truth(doc: dict, truth: dict) -> None:
    """The issue's four floor-plan assertions (doc: floor-plan.json; truth: truth.json's building)."""
    from shapely.geometry import Polygon

    walls = doc["walls"]
    # every true wall: a found wall of as many faces, within 2 cm (offset at both true ends) and 0.5 deg
    for tw in truth["plan_walls"]:
        match = [w for w in walls if w["faces"] == tw["faces"]
                 and _angle_deg(w["p0"], w["p1"], tw["p0"], tw["p1"]) <= WALL_ANGLE_DEG
                 and max(_line_distance(tw["p0"], w["p0"], w["p1"]),
                         _line_distance(tw["p1"], w["p0"], w["p1"])) <= WALL_OFFSET_M]
        assert match, f"no wall found for {tw['name']}"
        w = max(match, key=lambda w: math.dist(w["p0"], w["p1"]))
        # it spans the true wall (its ends are joined onto the walls it meets, a few cm further)
        true_len = math.dist(tw["p0"], tw["p1"])
        assert math.dist(w["p0"], w["p1"]) >= 0.95 * true_len, tw["name"]
        if tw["faces"] == 2:
            assert abs(w["thickness_m"] - tw["thickness_m"]) <= WALL_OFFSET_M, tw["name"]
    # nothing that is not there: every point of every found wall within 5 cm of a true wall
    for w in walls:
        for f in np.linspace(0.0, 1.0, 41):
            p = (1 - f) * np.asarray(w["p0"]) + f * np.asarray(w["p1"])
            d = min(_seg_distance(p, tw["p0"], tw["p1"]) for tw in truth["plan_walls"])
            assert d <= STRAY_M, f"wall {w} strays {d:.3f} m from every true wall"
    check_openings(doc, truth)
    check_rooms(doc, truth)
    for room in doc["rooms"]:
        assert Polygon(room["polygon"]).exterior.is_ccw, room


def check_openings(doc: dict, truth: dict) -> None:
    """Every door: an opening of its wall, within 5 cm of its width; and no opening that is not a door."""
    openings = doc["openings"]
    assert len(openings) == len(truth["doors"])
    for door in truth["doors"]:
        mid = (np.asarray(door["p0"]) + np.asarray(door["p1"])) / 2
        near = [o for o in openings if math.dist(mid, (np.asarray(o["p0"]) + np.asarray(o["p1"])) / 2) < 0.2]
        assert len(near) == 1, door["name"]
        assert abs(near[0]["width_m"] - door["width_m"]) <= DOOR_WIDTH_M, (door["name"], near[0]["width_m"])


def check_rooms(doc: dict, truth: dict) -> None:
    """Every room: one found room holding its centre, its area within 1.5 %; and no other room."""
    from shapely.geometry import Point, Polygon

    found = [Polygon(r["polygon"]) for r in doc["rooms"]]
    assert len(found) == len(truth["rooms"])
    for room in truth["rooms"]:
        centre = Polygon(room["polygon"]).representative_point()
        hold = [k for k, f in enumerate(found) if f.contains(Point(centre))]
        assert len(hold) == 1, room["name"]
        area = doc["rooms"][hold[0]]["area_m2"]
        assert abs(area - room["area_m2"]) <= AREA_REL * room["area_m2"], (room["name"], area, room["area_m2"])


def test_floor_plan_of_the_building_matches_its_truth(plan, campaign, merged):
    doc = plan.to_json()
    assert doc["floor_m"] == pytest.approx(0.0, abs=0.01) and doc["cut_height_m"] == 1.0
    check_plan_against_truth(doc, campaign.building.to_json())
    assert len(doc["positions"]) == len(campaign.positions)
    # each wall names the vertical planes on its faces (planes.json ids)
    _, _, planes = merged
    vertical = {r["id"] for r in planes.records if abs(r["normal"][2]) < 0.1}
    assert all(w["plane_ids"] and set(w["plane_ids"]) <= vertical for w in doc["walls"])


def test_areas_are_what_the_polygons_enclose(plan):
    """The reported area is the room polygon's (shoelace, by hand) within simplification."""
    for ring, area in zip(plan.rooms, plan.room_areas_m2):
        r = np.asarray(ring)
        shoelace = 0.5 * float(np.sum(r[:, 0] * np.roll(r[:, 1], -1) - np.roll(r[:, 0], -1) * r[:, 1]))
        assert shoelace == pytest.approx(area, rel=1e-3)


@pytest.mark.slow
def test_floor_plan_moves_with_the_cloud(campaign):
    """Turned 23 deg about z and shifted: the same plan in the moved frame (no axis is assumed)."""
    m = rigid_move((0.0, 0.0, 1.0), 23.0, (3.0, -2.0, 0.4))
    pts, cols = merged_true_cloud(campaign)
    moved = pts @ m[:3, :3].T + m[:3, 3]
    planes = extract_planes(moved, cols)
    doc = floor_plan(moved, planes).to_json()
    assert doc["floor_m"] == pytest.approx(0.4, abs=0.01)
    check_plan_against_truth(doc, _transform_truth(campaign.building.to_json(), m))


def test_the_cut_height_is_a_setting(merged):
    pts, _, planes = merged
    # low: the table (0.75 m high) in R2 stands in the cut, its sides seen from R2 are walls there
    doc = floor_plan(pts, planes, cut_height_m=0.5).to_json()
    assert doc["cut_height_m"] == 0.5
    table = [w for w in doc["walls"] if 9.4 < (w["p0"][0] + w["p1"][0]) / 2 < 11.1
             and 0.7 < (w["p0"][1] + w["p1"][1]) / 2 < 1.7]
    assert len(table) >= 2
    for w in table:  # on the table's sides x 9.5 .. 11.0, y 0.8 .. 1.6
        on_x = all(abs(p[0] - 9.5) < WALL_OFFSET_M or abs(p[0] - 11.0) < WALL_OFFSET_M for p in (w["p0"], w["p1"]))
        on_y = all(abs(p[1] - 0.8) < WALL_OFFSET_M or abs(p[1] - 1.6) < WALL_OFFSET_M for p in (w["p0"], w["p1"]))
        assert on_x or on_y, w
    # high, above every door and the passage (2.3 m): the walls stay, no opening is left
    doc = floor_plan(pts, planes, cut_height_m=2.35).to_json()
    assert len(doc["openings"]) == 0 and len(doc["walls"]) == 8
    with pytest.raises(InputError, match="floor-plan-height"):
        FloorPlanSettings(cut_height_m=-1.0)
    with pytest.raises(InputError, match="floor-plan-height"):
        floor_plan(pts, planes, cut_height_m=5.0)  # above the ceiling: nothing to cut


def test_floor_plan_files(tmp_path, plan):
    import ezdxf

    from lvlgpu.io.floorplan import write_floor_plan

    paths = write_floor_plan(tmp_path, plan)
    doc = json.loads(paths["json"].read_text())
    assert set(doc) >= {"up", "x_axis", "floor_m", "cut_height_m", "walls", "openings", "rooms", "positions"}
    svg = paths["svg"].read_text()
    import xml.etree.ElementTree as ET

    root = ET.fromstring(svg)
    ns = "{http://www.w3.org/2000/svg}"
    assert len(root.findall(f".//{ns}g[@class='rooms']/{ns}path")) == len(plan.rooms)
    assert len(root.findall(f".//{ns}g[@class='openings']/{ns}line")) == len(doc["openings"])
    assert len(root.findall(f".//{ns}g[@class='positions']/{ns}circle")) == len(plan.positions)
    assert root.find(f".//{ns}g[@class='scale-bar']") is not None
    dxf = ezdxf.readfile(paths["dxf"])
    assert dxf.units == ezdxf.units.M
    msp = dxf.modelspace()
    rooms = [e for e in msp.query("LWPOLYLINE") if e.dxf.layer == "ROOMS"]
    assert len(rooms) == len(plan.rooms)
    # the DXF's room outlines enclose the areas floor-plan.json states
    from shapely.geometry import Polygon

    got = sorted(Polygon([(x, y) for x, y, *_ in e.get_points()]).area for e in rooms)
    assert got == pytest.approx(sorted(r["area_m2"] for r in doc["rooms"]), rel=1e-3)
    assert len(msp.query("LINE[layer=='OPENINGS']")) == len(doc["openings"])
    assert len(msp.query("CIRCLE")) == len(plan.positions)


def test_planes_cli_writes_the_floor_plan(tmp_path, merged):
    from lvlgpu.io.clouds import write_cloud

    pts, cols, _ = merged
    cloud = tmp_path / "building.ply"
    write_cloud(cloud, pts.astype(np.float32), cols)
    out = tmp_path / "out"
    assert main(["-q", "planes", str(cloud), "-o", str(out), "--floor-plan"]) == 0
    for name in ("floor-plan.json", "floor-plan.svg", "floor-plan.dxf", "planes.json"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "floor-plan.json").read_text())
    assert len(doc["rooms"]) == 5
    html = (out / "report.html").read_text()
    assert 'id="floor-plan-section"' in html and "data:image/svg+xml;base64," in html


def test_planes_cli_floor_plan_bad_height(tmp_path, merged, capsys):
    from lvlgpu.io.clouds import write_cloud

    pts, cols, _ = merged
    cloud = tmp_path / "b.ply"
    write_cloud(cloud, pts[::4].astype(np.float32), cols[::4])
    out = tmp_path / "out"
    assert main(["-q", "planes", str(cloud), "-o", str(out), "--floor-plan", "--floor-plan-height-m", "-2"]) == 2
    err = capsys.readouterr().err
    assert "--floor-plan-height-m" in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.slow
def test_floor_plan_of_a_cloud_registered_a_few_mm_off(campaign):
    """Each position off its true pose by 5 mm and 0.05 deg (1 sigma, about its head; a good
    registration's error): a face is then seen as several lines a few mm apart, and the plan holds."""
    rng = np.random.default_rng(7)
    pts = []
    for p in campaign.positions:
        m = np.eye(4) if p.name == "pos-00" else rigid_move((0.0, 0.0, 1.0), rng.normal(0.0, 0.05),
                                                             rng.normal(0.0, 0.005, 3))
        world = p.points @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3]
        head = np.asarray(p.true_position_m)
        pts.append((world - head) @ m[:3, :3].T + head + m[:3, 3])
    pts = np.concatenate(pts)
    cols = np.concatenate([p.colors for p in campaign.positions])
    doc = floor_plan(pts, extract_planes(pts, cols), positions=[p.true_position_m for p in campaign.positions]).to_json()
    check_plan_against_truth(doc, campaign.building.to_json())


def test_a_cloud_without_walls_is_bad_input():
    rng = np.random.default_rng(0)
    floor = np.column_stack([rng.uniform(0, 5, 20000), rng.uniform(0, 4, 20000), rng.normal(0, 0.002, 20000)])
    records = [{"id": 0, "normal": [0.0, 0.0, 1.0], "offset_m": 0.0, "area_m2": 20.0, "points": 20000}]
    with pytest.raises(InputError, match="floor-plan-height"):
        floor_plan(floor, records)  # nothing at 1 m
    box = np.concatenate([floor, floor + [0.0, 0.0, 1.0]])  # a second floor at the cut height, no wall
    with pytest.raises(InputError) as exc:
        floor_plan(box, records)
    assert exc.value.key == "planes"


def test_floor_plan_of_the_non_orthogonal_room():
    """The Atlanta room (walls at 90, 135, 101.5 deg, a wing at 30 deg; two of them meet at 18.5 deg):
    every wall of its 8-sided plan, joined at the corners, and its area."""
    from shapely.geometry import Polygon

    from lvlgpu.sim.atlanta import FLOOR_PLAN, _west_corner
    from lvlgpu.sim.cloud import sample_room_cloud

    pts, cols, _ = sample_room_cloud(300_000, room="atlanta", noise_m=0.002, seed=2)
    doc = floor_plan(pts, extract_planes(pts, cols)).to_json()
    plan = FLOOR_PLAN + (_west_corner(),)
    for a, b in zip(plan, plan[1:] + plan[:1]):
        match = [w for w in doc["walls"] if _angle_deg(w["p0"], w["p1"], a, b) <= WALL_ANGLE_DEG
                 and max(_line_distance(a, w["p0"], w["p1"]), _line_distance(b, w["p0"], w["p1"])) <= WALL_OFFSET_M]
        assert match, (a, b)
        # joined at the corners: its ends at the plan's vertices
        w = match[0]
        assert min(math.dist(w["p0"], a) + math.dist(w["p1"], b), math.dist(w["p0"], b) + math.dist(w["p1"], a)) < 0.05
    assert len(doc["rooms"]) == 1
    # the 2 x 1.5 m panel (30 deg from vertical) crosses the cut and stands in the room as thin walls
    assert doc["rooms"][0]["area_m2"] == pytest.approx(Polygon(plan).area, rel=AREA_REL)


def test_run_of_one_scan_set_refuses_a_floor_plan(tmp_path, capsys):
    """A floor plan is drawn from the merged cloud of several positions (`run A B --floor-plan`); with
    one scan set the flag is refused up front (exit 2, naming it), nothing written."""
    from lvlgpu.cli.main import main

    scan = tmp_path / "one"
    assert main(["-q", "simulate", str(scan), "--steps", "12", "--width", "160", "--height", "120"]) == 0
    capsys.readouterr()
    assert main(["run", str(scan), "-o", str(tmp_path / "out"), "--floor-plan"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--floor-plan" in err[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("s", [1 / 40, 1 / 10, 10.0])
def test_floor_plan_is_scale_free(merged, campaign, plan, s):
    """Issue 31: the building shrunk (or grown) by s with its qD gives the same plan, scaled by s: every
    length of the plan (cut, slab, bands, openings, joins, histogram bins, the least room) follows qD.
    The planes are the full-size ones scaled (offsets by s, areas by s^2), so this tests the plan alone;
    its qD comes from the planes' settings as a PlanesResult carries it."""
    from types import SimpleNamespace

    pts, _, planes = merged
    records = [{**r, "offset_m": r["offset_m"] * s, "area_m2": r["area_m2"] * s * s} for r in planes.records]
    small = SimpleNamespace(records=records, up=planes.up, settings=SimpleNamespace(qd_m=planes.settings.qd_m * s))
    got = floor_plan(pts * s, small, positions=[np.asarray(p.true_position_m) * s for p in campaign.positions])
    assert got.unit == pytest.approx(s, rel=1e-12) and got.cut_height_m == pytest.approx(1.0 * s, rel=1e-12)
    assert got.to_json()["qd_m"] == pytest.approx(0.05 * s, rel=1e-12)
    assert got.floor_m == pytest.approx(plan.floor_m * s, rel=1e-9, abs=1e-12)
    assert len(got.walls) == len(plan.walls) and got.dropped_walls == plan.dropped_walls
    tol = 1e-9 * 20.0 * s  # float rounding on coordinates up to 20 m
    for a, b in zip(got.walls, plan.walls):
        assert a.faces == b.faces
        np.testing.assert_allclose(a.p0, b.p0 * s, atol=tol)
        np.testing.assert_allclose(a.p1, b.p1 * s, atol=tol)
        assert a.thickness_m == pytest.approx(b.thickness_m * s, abs=tol)
        assert len(a.openings) == len(b.openings)
        np.testing.assert_allclose(np.reshape(a.openings, (-1, 2)), np.reshape(b.openings, (-1, 2)) * s, atol=tol)
        assert sorted(a.plane_ids) == sorted(b.plane_ids)
    assert got.room_areas_m2 == pytest.approx([a * s * s for a in plan.room_areas_m2], rel=1e-9)
    # the drawing follows: the SVG of the scaled plan is the full-size one's, pixel for pixel
    from lvlgpu.io.floorplan import floor_plan_svg

    assert floor_plan_svg(got).count("<path") == floor_plan_svg(plan).count("<path")


def test_the_building_plan_at_5_cm_is_the_plan_of_the_building_lengths(merged, plan):
    """At qD 5 cm every resolved length is the building's value exactly (so the plans at 5 cm are
    today's), and a length given is taken as it is at any qD."""
    from lvlgpu.planes.floorplan import FloorPlanSettings

    s = FloorPlanSettings().resolved(0.05)
    assert (s.cut_height_m, s.slab_m, s.face_band_m, s.min_opening_m, s.max_opening_m, s.min_thickness_m,
            s.max_thickness_m, s.min_wall_m, s.min_density, s.join_m) == (1.0, 0.30, 0.04, 0.6, 3.0, 0.04, 0.45,
                                                                          0.3, 8.0, 0.35)
    assert FloorPlanSettings(cut_height_m=1.2).resolved(0.00125).cut_height_m == 1.2
    assert FloorPlanSettings().resolved(0.00125).face_band_m == pytest.approx(0.001)
    pts, _, planes = merged
    assert planes.settings.qd_m == 0.05
    explicit = floor_plan(pts, planes.records, settings=FloorPlanSettings(qd_m=0.05))
    default = floor_plan(pts, planes.records)
    assert explicit.to_json() == default.to_json()


def test_floor_plan_at_the_test_scanner_s_elevations(campaign):
    """Issue 29: the test scanner sees within +-15 deg of the horizon, no floor close by (the floor is
    found from the lowest points seen far off, a warning says so). The building's positions, each kept
    to the points within 15 deg of its head's horizon, at their true poses: the issue's figures hold."""
    pts, cols = [], []
    for p in campaign.positions:
        world = p.points @ p.world_from_scan[:3, :3].T + p.world_from_scan[:3, 3]
        d = world - np.asarray(p.true_position_m)
        keep = np.degrees(np.abs(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))) <= 15.0
        pts.append(world[keep])
        cols.append(p.colors[keep])
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    plan = floor_plan(pts, extract_planes(pts, cols), positions=[p.true_position_m for p in campaign.positions])
    doc = plan.to_json()
    assert doc["dropped_walls"] == 0 and abs(doc["floor_m"]) <= 0.02
    check_plan_against_truth(doc, campaign.building.to_json())
