"""The floor plan never raises on degenerate walls (issue 29): every function of planes/floorplan.py and
io/floorplan.py that takes walls, planes or positions is fed walls of zero length, non-finite ends,
near-duplicate ends, zero thickness, one face and no side, collinear overlapping copies; a degenerate
wall is dropped and counted (floor-plan.json "dropped_walls"), the good ones give what they give alone.

The oracles are geometry known by construction: a square room of four walls (its free floor is the
inner square, shapely's area of it), points laid on known lines.
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

pytest.importorskip("shapely")
pytest.importorskip("ezdxf")

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from lvlgpu.errors import InputError  # noqa: E402
from lvlgpu.io.floorplan import floor_plan_dxf, floor_plan_svg, wall_pieces, write_floor_plan  # noqa: E402
from lvlgpu.planes import floorplan as fp  # noqa: E402
from lvlgpu.planes.floorplan import (FloorPlan, FloorPlanSettings, Wall, degenerate_reason,  # noqa: E402
                                     drop_degenerate, floor_plan, floor_plan_summary, wall_bands)

NAN, INF = float("nan"), float("inf")
T = 0.12  # wall thickness of the square room
SIDE = 5.0  # centre-line square 5 x 5 m: the free floor inside is (5 - T) squared


def _square_walls() -> list[Wall]:
    """Four two-face walls on the square (0, 0)..(5, 5), ends on each other's centre lines, band
    corners filled by caps of half the thickness."""
    c = [np.array(p, float) for p in ((0, 0), (SIDE, 0), (SIDE, SIDE), (0, SIDE))]
    return [Wall(p0=c[k], p1=c[(k + 1) % 4], thickness_m=T, faces=2, caps=[T / 2, T / 2]) for k in range(4)]


INNER_AREA = (SIDE - T) ** 2


def _degenerate_walls() -> list[Wall]:
    """One of each kind of degenerate wall."""
    p = np.array([1.0, 1.0])
    return [
        Wall(p0=p, p1=p.copy(), thickness_m=T, faces=2),                       # zero length
        Wall(p0=p, p1=p + [1e-13, 0.0], thickness_m=T, faces=2),               # near-duplicate ends
        Wall(p0=np.array([NAN, 0.0]), p1=np.array([1.0, 0.0]), thickness_m=T, faces=2),   # NaN end
        Wall(p0=np.array([0.0, 0.0]), p1=np.array([INF, 0.0]), thickness_m=T, faces=2),   # infinite end
        Wall(p0=np.array([0.0, 2.0]), p1=np.array([3.0, 2.0]), thickness_m=0.0, faces=2),  # two faces, no thickness
        Wall(p0=np.array([0.0, 2.0]), p1=np.array([3.0, 2.0]), thickness_m=NAN, faces=2),  # thickness NaN
        Wall(p0=np.array([0.0, 2.0]), p1=np.array([3.0, 2.0]), thickness_m=-0.1, faces=2),  # negative
        Wall(p0=np.array([0.0, 3.0]), p1=np.array([3.0, 3.0]), thickness_m=0.0, faces=1),  # one face, no side
        Wall(p0=np.array([0.0, 3.0]), p1=np.array([3.0, 3.0]), thickness_m=0.0, faces=1,
             outward=np.array([1.0, 0.0])),                                    # outward along the line
        Wall(p0=np.array([0.0, 3.0]), p1=np.array([3.0, 3.0]), thickness_m=0.0, faces=1,
             outward=np.array([NAN, 1.0])),                                    # outward NaN
        Wall(p0=np.array([0.0, 3.0]), p1=np.array([3.0, 3.0]), thickness_m=T, faces=0),   # no face
        Wall(p0=np.array([0.0, 3.0, 1.0]), p1=np.array([3.0, 3.0, 1.0]), thickness_m=T, faces=2),  # not plan points
    ]


def _plan(walls, **kw) -> FloorPlan:
    return FloorPlan(up=np.array([0.0, 0.0, 1.0]), x_axis=np.array([1.0, 0.0, 0.0]), floor_m=0.0, cut_height_m=1.0,
                     walls=walls, rooms=kw.pop("rooms", []), room_areas_m2=kw.pop("areas", []),
                     positions=kw.pop("positions", [(0, np.array([2.5, 2.5]))]), **kw)


def test_each_kind_of_degenerate_wall_is_named_and_a_good_one_is_not():
    for w in _square_walls():
        assert degenerate_reason(w) is None
    one_face = Wall(p0=np.array([0.0, 3.0]), p1=np.array([3.0, 3.0]), thickness_m=0.0, faces=1,
                    outward=np.array([0.0, 1.0]))
    assert degenerate_reason(one_face) is None
    for w in _degenerate_walls():
        assert isinstance(degenerate_reason(w), str), w
    # near-duplicate: a length at or under the tolerance given
    short = Wall(p0=np.zeros(2), p1=np.array([0.005, 0.0]), thickness_m=T, faces=2)
    assert degenerate_reason(short) is None and degenerate_reason(short, min_length_m=0.01) is not None


def test_band_of_a_degenerate_wall_is_empty_and_never_raises():
    for w in _degenerate_walls():
        assert w.band().is_empty
        assert w.band(with_caps=False, one_face_m=0.01).is_empty
    w = _square_walls()[0]
    assert w.band(with_caps=False).area == pytest.approx(SIDE * T, rel=1e-12)
    w.caps = [NAN, -1.0]  # caps that are not lengths draw none
    assert w.band().area == pytest.approx(SIDE * T, rel=1e-12)


def test_drop_degenerate_counts_them_and_clips_openings():
    good = _square_walls()
    good[0].openings = [(1.0, 2.0), (NAN, 1.0), (4.5, 7.0), (3.0, 3.0), (-1.0, 0.2)]
    warnings: list[str] = []
    kept, dropped = drop_degenerate(good + _degenerate_walls(), warnings=warnings)
    assert dropped == len(_degenerate_walls()) and len(kept) == 4
    assert kept[0].openings == [(1.0, 2.0), (4.5, SIDE), (0.0, 0.2)]
    assert warnings and "degenerate" in warnings[0]


def test_rooms_and_bands_ignore_degenerate_walls():
    alone = fp._rooms(_square_walls())
    rooms, areas = fp._rooms(_square_walls() + _degenerate_walls())
    assert len(rooms) == 1 and areas == pytest.approx([INNER_AREA], rel=1e-9)
    assert areas == pytest.approx(alone[1], rel=1e-12)
    assert len(wall_bands(_square_walls() + _degenerate_walls())) == 4
    assert fp._rooms(_degenerate_walls()) == ([], [])
    assert fp._rooms([]) == ([], [])


def test_collinear_overlapping_and_duplicate_walls_make_one_band():
    walls = _square_walls()
    # a copy of the south wall, and a collinear piece overlapping it, and a wall of one face on it
    walls += [Wall(p0=np.array([0.0, 0.0]), p1=np.array([SIDE, 0.0]), thickness_m=T, faces=2),
              Wall(p0=np.array([2.0, 0.0]), p1=np.array([4.0, 0.0]), thickness_m=T, faces=2),
              Wall(p0=np.array([1.0, 0.0]), p1=np.array([3.0, 0.0]), thickness_m=0.0, faces=1,
                   outward=np.array([0.0, -1.0]))]
    rooms, areas = fp._rooms(walls)
    assert areas == pytest.approx([INNER_AREA], rel=1e-9)
    fp._join_ends(walls, FloorPlanSettings().resolved())
    assert all(degenerate_reason(w) is None for w in walls)


def test_join_ends_skips_degenerate_walls_and_never_turns_a_wall_end_for_end():
    s = FloorPlanSettings().resolved()
    ref = _square_walls()
    for w in ref:
        w.caps = [0.0, 0.0]
        w.p0, w.p1 = w.p0 + 0.2 * w.direction, w.p1 - 0.2 * w.direction  # each end 0.2 m short
    mixed = [Wall(p0=w.p0.copy(), p1=w.p1.copy(), thickness_m=w.thickness_m, faces=2) for w in ref]
    mixed += _degenerate_walls()
    fp._join_ends(ref, s)
    fp._join_ends(mixed, s)
    for a, b in zip(ref, mixed[:4]):  # the good walls join as they do alone: onto the corners
        np.testing.assert_array_equal(a.p0, b.p0)
        np.testing.assert_array_equal(a.p1, b.p1)
    corners = {(0.0, 0.0), (SIDE, 0.0), (SIDE, SIDE), (0.0, SIDE)}
    assert {tuple(np.round(w.p0, 9)) for w in ref} == corners
    # a short wall between two walls that would pull its ends past each other keeps its ends
    a = Wall(p0=np.array([0.0, -2.0]), p1=np.array([0.0, 2.0]), thickness_m=T, faces=2)
    b = Wall(p0=np.array([0.1, -2.0]), p1=np.array([0.1, 2.0]), thickness_m=T, faces=2)
    short = Wall(p0=np.array([0.15, 0.0]), p1=np.array([-0.05, 0.0]), thickness_m=T, faces=2)
    fp._join_ends([a, b, short], s, min_length_m=0.01)
    assert degenerate_reason(short, min_length_m=0.01) is None
    assert (short.p1 - short.p0) @ np.array([-1.0, 0.0]) > 0  # still from east to west


def test_name_planes_on_degenerate_walls_names_nothing_and_never_raises():
    u, ex, ey = fp.plan_axes((0.0, 0.0, 1.0))
    records = [{"id": 0, "normal": [0.0, 1.0, 0.0], "offset_m": T / 2}, {"id": 1, "normal": [0.0, 1.0, 0.0],
                                                                         "offset_m": -T / 2}]
    walls = _square_walls()[:1] + _degenerate_walls()
    fp._name_planes(walls, records, u, ex, ey, FloorPlanSettings().resolved())
    assert walls[0].plane_ids == [0, 1]
    assert all(w.plane_ids == [] for w in walls[1:])


def test_plan_json_summary_and_files_of_degenerate_walls(tmp_path):
    import ezdxf

    rooms = [np.array([[T / 2, T / 2], [SIDE - T / 2, T / 2], [SIDE - T / 2, SIDE - T / 2], [T / 2, SIDE - T / 2]]),
             np.array([[0.0, 0.0], [NAN, 1.0], [1.0, 1.0]]), np.zeros((2, 2))]
    walls = _square_walls() + _degenerate_walls()
    walls[0].openings = [(1.0, 2.0)]
    plan = _plan(walls, rooms=rooms, areas=[INNER_AREA, 1.0, 0.0],
                 positions=[(0, np.array([2.5, 2.5])), (1, np.array([NAN, 0.0]))])
    doc = plan.to_json()
    json.dumps(doc, allow_nan=False)  # a valid JSON document: nothing NaN in it
    assert doc["dropped_walls"] == len(_degenerate_walls()) and len(doc["walls"]) == 4
    assert len(doc["rooms"]) == 1 and len(doc["positions"]) == 1 and len(doc["openings"]) == 1
    assert floor_plan_summary(plan)["dropped_walls"] == len(_degenerate_walls())
    assert floor_plan_summary(plan)["walls"] == 4
    assert len(plan.walls) == len(walls)  # the plan itself is left as it is
    pieces = wall_pieces(plan)
    # the bands less the opening's 1 m gap in the south wall
    assert pieces.area == pytest.approx(wall_pieces(_plan(_square_walls())).area - 1.0 * T, rel=1e-9)
    paths = write_floor_plan(tmp_path, plan)
    written = json.loads(paths["json"].read_text())
    assert written["dropped_walls"] == len(_degenerate_walls())
    root = ET.fromstring(paths["svg"].read_text())
    assert "nan" not in paths["svg"].read_text().lower()
    assert len(root.findall(".//{http://www.w3.org/2000/svg}g[@class='rooms']/{http://www.w3.org/2000/svg}path")) == 1
    dxf = ezdxf.readfile(paths["dxf"])
    assert len([e for e in dxf.modelspace().query("LINE") if e.dxf.layer == "WALL_LINES"]) == 4


def test_a_plan_of_only_degenerate_walls_still_writes(tmp_path):
    plan = _plan(_degenerate_walls(), positions=[])
    assert wall_pieces(plan) is None
    ET.fromstring(floor_plan_svg(plan))
    assert "WALL_LINES" in floor_plan_dxf(plan)
    doc = json.loads(write_floor_plan(tmp_path, plan)["json"].read_text())
    assert doc["walls"] == [] and doc["dropped_walls"] == len(_degenerate_walls())


# --- floor_plan's own inputs: points, planes, positions -------------------------------------------


def _box_room_cloud(seed: int = 0):
    """A 6 x 4 m room, 2.5 m high, walls sampled densely (z up), with its 6 plane records."""
    rng = np.random.default_rng(seed)
    pts = []
    for axis, off, (lo, hi) in ((0, 0.0, (0, 4)), (0, 6.0, (0, 4)), (1, 0.0, (0, 6)), (1, 4.0, (0, 6))):
        along = rng.uniform(lo, hi, 6000)
        z = rng.uniform(0.0, 2.5, 6000)
        p = np.zeros((6000, 3))
        p[:, axis] = off + rng.normal(0, 0.002, 6000)
        p[:, 1 - axis] = along
        p[:, 2] = z
        pts.append(p)
    floor = np.column_stack([rng.uniform(0, 6, 8000), rng.uniform(0, 4, 8000), rng.normal(0, 0.002, 8000)])
    pts.append(floor)
    records = [{"id": 0, "normal": [1.0, 0.0, 0.0], "offset_m": 0.0, "points": 6000},
               {"id": 1, "normal": [1.0, 0.0, 0.0], "offset_m": 6.0, "points": 6000},
               {"id": 2, "normal": [0.0, 1.0, 0.0], "offset_m": 0.0, "points": 6000},
               {"id": 3, "normal": [0.0, 1.0, 0.0], "offset_m": 4.0, "points": 6000},
               {"id": 4, "normal": [0.0, 0.0, 1.0], "offset_m": 0.0, "area_m2": 24.0, "points": 8000}]
    return np.concatenate(pts), records


def test_floor_plan_of_a_room_is_unchanged_by_bad_records_points_and_strays():
    pts, records = _box_room_cloud()
    clean = floor_plan(pts, records, positions=[(3.0, 2.0, 1.2)]).to_json()
    assert len(clean["rooms"]) == 1 and clean["rooms"][0]["area_m2"] == pytest.approx(24.0, rel=0.015)
    bad_records = records + [{"id": 9, "normal": [NAN, 0.0, 0.0], "offset_m": 1.0},
                             {"id": 10, "normal": [0.0, 0.0, 0.0], "offset_m": 1.0},
                             {"id": 11, "normal": [1.0, 0.0, 0.0], "offset_m": INF},
                             {"id": 12, "offset_m": 1.0}, {"normal": [1.0, 0.0]}]
    rng = np.random.default_rng(1)
    bad_pts = np.concatenate([pts, [[NAN, 0.0, 1.0], [INF, 1.0, 1.0], [0.0, -INF, 0.0]]])
    bad_pts = bad_pts[rng.permutation(len(bad_pts))]
    dirty = floor_plan(bad_pts, bad_records, positions=[(3.0, 2.0, 1.2), None]).to_json()
    assert dirty["rooms"] == clean["rooms"] and dirty["walls"] == clean["walls"]
    assert any("plane record" in w for w in dirty["warnings"])
    # a stray point 1000 km off at the cut height does not make the face histograms that long
    far = np.concatenate([pts, [[1.0e6, 2.0, 1.0]]])
    assert floor_plan(far, records).to_json()["walls"] == floor_plan(pts, records).to_json()["walls"]


def test_floor_plan_bad_positions_and_points_are_input_errors():
    pts, records = _box_room_cloud()
    with pytest.raises(InputError) as exc:
        floor_plan(pts, records, positions=[(3.0, NAN, 1.2)])
    assert exc.value.key == "positions"
    with pytest.raises(InputError) as exc:
        floor_plan(np.full((30, 3), NAN), records)
    assert exc.value.key == "points"
    with pytest.raises(InputError):
        floor_plan(pts, [{"id": 0, "normal": [NAN, NAN, NAN], "offset_m": 0.0}])


def test_a_two_face_wall_seen_on_one_face_only_keeps_its_line():
    """The issue-29 crash: faces adopted onto a two-face wall's face line (its other face unseen there)
    formed a wall with no point on one side of its centre line; its fit was NaN and GEOS refused the
    ring. Now the line is the seen face's, the centre half the thickness behind it."""
    rng = np.random.default_rng(0)
    s = FloorPlanSettings().resolved()
    x = np.sort(rng.uniform(0.0, 3.0, 300))
    face = np.column_stack([x, 0.06 + rng.normal(0, 0.001, 300)])  # the +y face of a wall centred on y = 0
    t, n = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    piece = {"c": np.zeros(2), "t": t, "n": n, "s0": 0.0, "s1": 3.0, "thickness": 0.12, "faces": 2,
             "plane_ids": [], "occupied": x, "outward": None, "idx": np.arange(300)}
    wall = fp._wall_of([(0.0, 3.0, piece)], np.zeros(2), t, n, face, s)
    assert degenerate_reason(wall) is None and wall.faces == 2
    assert wall.thickness_m == pytest.approx(0.12)
    assert abs(wall.p0[1]) < 0.002 and abs(wall.p1[1]) < 0.002  # the centre line, 6 cm behind the face
    below = {**piece, "c": np.zeros(2)}
    wall = fp._wall_of([(0.0, 3.0, below)], np.zeros(2), t, n, face - [0.0, 0.12], s)  # the -y face
    assert abs(wall.p0[1]) < 0.002 and abs(wall.p1[1]) < 0.002


def test_a_ring_campaign_that_crashed_gives_a_plan():
    """tests/building_clouds.py's ring of six 4 x 4 m rooms (no floor in view, +-15 deg), merged at its
    true poses: before the fix the cut at 1.0 m raised GEOSException (a NaN wall)."""
    from building_clouds import campaign

    from lvlgpu.planes import extract_planes
    from lvlgpu.register.geometry import apply_pose

    clouds, priors, truth, room = campaign(seed=0, azimuth=360, elevation=60)
    pts = np.concatenate([apply_pose(t, c) for t, c in zip(truth, clouds)])
    heads = [apply_pose(t, np.asarray(p.position_m)[None])[0] for t, p in zip(truth, priors)]
    plan = floor_plan(pts, extract_planes(pts, None), positions=heads, cut_height_m=1.0)
    doc = plan.to_json()
    json.dumps(doc, allow_nan=False)
    assert all(degenerate_reason(w) is None for w in plan.walls)
    # no wall where there is none: each found wall's ends within 5 cm of a vertical surface of the ring
    # (its walls and the furniture's sides)
    vertical = [s.plane_truth() for s in room.surfaces]
    vertical = [(np.asarray(p["normal"])[:2], p["offset_m"]) for p in vertical if abs(p["normal"][2]) < 0.1]
    for w in doc["walls"]:
        for end in (w["p0"], w["p1"]):
            assert min(abs(n @ np.asarray(end) - d) for n, d in vertical) <= 0.05, w
    assert len(doc["rooms"]) >= 4  # six rooms, two of them may merge where a door's jambs go unseen


# --- property: random wall sets never raise ---------------------------------------------------------

_coord = st.one_of(st.floats(-20, 20, allow_nan=False), st.sampled_from([NAN, INF, -INF, 0.0, 1e-12, 1e12]))
_point = st.tuples(_coord, _coord)


@st.composite
def _walls(draw):
    walls = []
    for _ in range(draw(st.integers(0, 8))):
        p0 = np.array(draw(_point), float)
        # often near or on p0, or on a line with an earlier wall
        how = draw(st.sampled_from(["free", "same", "near", "collinear"]))
        p1 = (np.array(draw(_point), float) if how == "free" else p0.copy() if how == "same"
              else p0 + draw(st.floats(-1e-9, 1e-9)) if how == "near" else p0 + [draw(st.floats(-5, 5)), 0.0])
        faces = draw(st.sampled_from([1, 2, 2, 0, 3]))
        thickness = draw(st.sampled_from([0.12, 0.0, -0.1, NAN, INF, 0.3]))
        outward = draw(st.sampled_from([None, (0.0, 1.0), (0.0, -1.0), (1.0, 0.0), (NAN, 1.0)]))
        end = st.one_of(st.floats(-2, 8), st.just(NAN))
        openings = draw(st.lists(st.tuples(end, end), max_size=2))
        caps = [draw(st.sampled_from([0.0, 0.05, NAN, -1.0])) for _ in range(2)]
        walls.append(Wall(p0=p0, p1=p1, thickness_m=thickness, faces=faces, openings=openings,
                          outward=None if outward is None else np.array(outward, float), caps=caps))
    return walls


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_walls(), st.sampled_from([1.0, 0.025, 10.0]))
def test_random_wall_sets_never_raise(walls, unit):
    s = FloorPlanSettings(qd_m=0.05 * unit).resolved()
    fp._join_ends(walls, s, min_length_m=0.01 * unit)
    fp._name_planes(walls, [{"id": 0, "normal": [0.0, 1.0, 0.0], "offset_m": 0.0}], *fp.plan_axes((0, 0, 1)), s)
    rooms, areas = fp._rooms(walls, unit=unit)
    assert all(math.isfinite(a) and a > 0 for a in areas)
    plan = _plan(walls, rooms=rooms, areas=areas, unit=unit)
    doc = plan.to_json()
    json.dumps(doc, allow_nan=False)
    assert doc["dropped_walls"] + len(doc["walls"]) == len(walls)
    for w in doc["walls"]:
        assert all(math.isfinite(v) for v in w["p0"] + w["p1"])
    floor_plan_summary(plan)
    ET.fromstring(floor_plan_svg(plan))
    floor_plan_dxf(plan)
    wall_pieces(plan)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(0, 180), st.floats(0.0, 4.0),
                          st.sampled_from([0.0, 0.12])), min_size=1, max_size=6),
       st.integers(0, 2 ** 16))
def test_random_clouds_of_walls_give_a_plan_or_an_input_error(segments, seed):
    """Vertical walls of random place, direction, length (zero too) and thickness (one or two faces
    seen), sampled as a rotary head would (points at the cut), with their plane records: floor_plan
    returns a plan whose walls all have a footprint, or raises InputError, nothing else."""
    rng = np.random.default_rng(seed)
    pts, records = [np.column_stack([rng.uniform(-6, 6, 500), rng.uniform(-6, 6, 500), rng.normal(0, 0.002, 500)])], []
    records.append({"id": 0, "normal": [0.0, 0.0, 1.0], "offset_m": 0.0, "area_m2": 100.0, "points": 500})
    for k, (x, y, deg, length, thick) in enumerate(segments):
        t = np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
        n = np.array([-t[1], t[0]])
        for side in ((-0.5, 0.5) if thick else (0.0,)):
            m = 400
            s = rng.uniform(0, length, m)
            xy = np.array([x, y]) + s[:, None] * t + side * thick * n + rng.normal(0, 0.002, (m, 2))
            pts.append(np.column_stack([xy, rng.uniform(0.0, 2.5, m)]))
            records.append({"id": len(records), "normal": [n[0], n[1], 0.0],
                            "offset_m": float(n @ (np.array([x, y]) + side * thick * n)), "points": m})
    pts = np.concatenate(pts)
    try:
        plan = floor_plan(pts, records, positions=[(0.0, 0.0, 1.2)])
    except InputError:
        return
    assert all(degenerate_reason(w) is None for w in plan.walls)
    json.dumps(plan.to_json(), allow_nan=False)
    ET.fromstring(floor_plan_svg(plan))


def test_pairing_faces_with_positions_that_are_not_finite_is_pairing_them_without_positions():
    """_walls / _pair_faces / _one_face_piece take the positions: ones that are not finite tell no side,
    so the walls are those found with no positions at all (the side from the slab's points)."""
    pts, records = _box_room_cloud(3)
    pts = pts[:-8000]  # the walls only: each is seen from one side (one face)
    s = FloorPlanSettings().resolved()
    u, ex, ey = fp.plan_axes((0.0, 0.0, 1.0))
    slab = np.abs(pts[:, 2] - 1.0) <= s.slab_m / 2
    xy = np.stack([pts[slab] @ ex, pts[slab] @ ey], 1)
    runs = fp._face_runs(xy, fp._wall_directions(records, u, ex, ey, s), s)
    alone = fp._walls(runs, xy, s, None)
    bad = fp._walls(runs, xy, s, np.array([[NAN, 1.0], [INF, -INF]]))
    assert len(alone) == 4 and all(w.faces == 1 for w in alone)
    for a, b in zip(alone, bad):
        np.testing.assert_array_equal(a.p0, b.p0)
        np.testing.assert_array_equal(a.outward, b.outward)
    # the seen side is the room's inside (the slab's other points), each outward normal points away
    for w in alone:
        mid = (w.p0 + w.p1) / 2
        assert (np.array([3.0, 2.0]) - mid) @ w.outward < 0
