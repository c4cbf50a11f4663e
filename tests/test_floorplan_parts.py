"""`lvlgpu run A B ... -o DIR --floor-plan` on a campaign that falls apart (issue 29): the registration and
the plans are still written, the exit status is 1 with the inputs named, and each part gets its own plan.

Four scan sets of the simulated room (5 x 4 m, `lvlgpu simulate`), two pairs at the same true places;
the second pair's scan.toml says 10 m further along x, so no link can join the pairs: the campaign is
in two parts, the second placed by its scan.toml alone, a copy of the room 10 m east. Truth: each
part's plan is the room (20 m^2), its positions where they were rendered (shifted 10 m for the second).
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

pytest.importorskip("shapely")
pytest.importorskip("ezdxf")

from lvlgpu.cli.main import main  # noqa: E402

SIZE = ["--steps", "90", "--width", "400", "--height", "300"]
HEADS = [(2.5, 1.8, 1.2), (3.2, 2.4, 1.3), (2.5, 1.8, 1.2), (3.2, 2.4, 1.3)]
SHIFT_M = 10.0  # the second pair's scan.toml is this far east of the truth
ROOM_M2 = 5.0 * 4.0


class _ScanSets:
    """The four scan sets, each simulated the first time a test asks for it."""

    def __init__(self, root):
        self.root, self.made = root, {}

    def __getitem__(self, k: int):
        if k not in self.made:
            out = self.root / "abcd"[k]
            head = ",".join(map(str, HEADS[k]))
            assert main(["-q", "simulate", str(out), *SIZE, "--seed", str(k), "--position", head]) == 0
            if k >= 2:  # scan.toml says the head stood SHIFT_M further east
                toml = re.sub(r"position_m = \[\s*([-0-9.e]+),",
                              lambda m: f"position_m = [\n    {float(m.group(1)) + SHIFT_M},",
                              (out / "scan.toml").read_text(), count=1)
                (out / "scan.toml").write_text(toml)
            self.made[k] = out
        return self.made[k]


@pytest.fixture(scope="module")
def scansets(tmp_path_factory):
    return _ScanSets(tmp_path_factory.mktemp("parts"))


def test_two_positions_sharing_nothing_still_write_registration_and_plan(scansets, tmp_path, capsys):
    """A and C share nothing (C's scan.toml is 10 m off): C is left out and named, exit 1, and the
    registration, the merged cloud and A's floor plan are written."""
    a, c = scansets[0], scansets[2]
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["-q", "run", str(a), str(c), "-o", str(out), "--floor-plan"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "internal error" not in err
    assert any(str(c) in line for line in err.splitlines()), err  # C is named
    for name in ("registration.json", "merged.ply", "planes.json", "floor-plan.json", "floor-plan.svg",
                 "floor-plan.dxf", "summary.json"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "floor-plan.json").read_text())
    assert [p["input"] for p in doc["positions"]] == [0]  # C is not placed, so not drawn
    assert "parts" not in doc and not list(out.glob("floor-plan-part-*"))


@pytest.mark.slow
def test_a_campaign_in_parts_gets_a_plan_per_part(scansets, tmp_path, capsys):
    from shapely.geometry import Polygon

    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["-q", "run", *(str(scansets[k]) for k in range(4)), "-o", str(out), "--floor-plan"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "internal error" not in err
    assert str(scansets[2]) in err  # the parts are named (the registration's own words)
    reg = json.loads((out / "registration.json").read_text())
    assert reg["parts"] == [[0, 1], [2, 3]]
    assert (out / "merged.ply").is_file()
    whole = json.loads((out / "floor-plan.json").read_text())
    assert [p["part"] for p in whole["positions"]] == [1, 1, 2, 2]
    assert [(p["part"], p["inputs"], p["file"]) for p in whole["parts"]] == [
        (1, [0, 1], "floor-plan-part-1.json"), (2, [2, 3], "floor-plan-part-2.json")]
    assert any("2 parts" in w for w in whole["warnings"])
    summary = json.loads((out / "summary.json").read_text())
    assert [p["part"] for p in summary["floor_plan"]["parts"]] == [1, 2]
    for n, east in ((1, 0.0), (2, SHIFT_M)):
        for ext in ("json", "svg", "dxf"):
            assert (out / f"floor-plan-part-{n}.{ext}").is_file()
        doc = json.loads((out / f"floor-plan-part-{n}.json").read_text())
        assert doc["dropped_walls"] == 0
        ks = [2 * n - 2, 2 * n - 1]
        assert [p["input"] for p in doc["positions"]] == ks
        for p, k in zip(doc["positions"], ks):  # where it was rendered, as its part is placed
            assert np.hypot(p["xy"][0] - HEADS[k][0] - east, p["xy"][1] - HEADS[k][1]) <= 0.03
        # the room: one room of 5 x 4 m, within the 1.5 %, where the part stands
        assert len(doc["rooms"]) == 1
        assert doc["rooms"][0]["area_m2"] == pytest.approx(ROOM_M2, rel=0.015)
        ring = Polygon(doc["rooms"][0]["polygon"])
        truth = Polygon([(east, 0.0), (east + 5.0, 0.0), (east + 5.0, 4.0), (east, 4.0)])
        assert ring.symmetric_difference(truth).area <= 0.015 * ROOM_M2
        planes = json.loads((out / "planes.json").read_text())["planes"]
        ids = {p["id"] for p in planes}
        assert all(set(w["plane_ids"]) <= ids for w in doc["walls"])  # they name the run's planes.json


def test_a_part_whose_cut_has_no_wall_is_named_and_the_others_are_written(tmp_path, caplog):
    """engine.place._floor_plans on a registration in three parts: a room seen from two positions, a
    floor alone (nothing to cut) and a third position left out: the room's part gets its plan, the
    floor's part an error naming it, and floor-plan.json marks both."""
    from types import SimpleNamespace

    from lvlgpu.config import LevelSettings
    from lvlgpu.engine.place import PlaceInput, _floor_plans
    from lvlgpu.planes import extract_planes
    from lvlgpu.planes.floorplan import FloorPlanSettings
    from lvlgpu.register import merge_clouds
    from test_floorplan_degenerate import _box_room_cloud

    room, _ = _box_room_cloud(5)
    half = len(room) // 2
    rng = np.random.default_rng(2)
    floor = np.column_stack([rng.uniform(20, 26, 5000), rng.uniform(0, 4, 5000), rng.normal(0, 0.002, 5000)])
    clouds = [room[:half], room[half:], floor, floor + [0.0, 10.0, 0.0]]
    inputs = [PlaceInput(f"p{k}", "cloud", c, None) for k, c in enumerate(clouds)]
    poses = [np.eye(4), np.eye(4), np.eye(4), None]
    reg = SimpleNamespace(poses=poses, parts=[[0, 1], [2], [3]])
    pts, cols, _ = merge_clouds(clouds, poses)
    planes = extract_planes(pts, cols)
    with caplog.at_level("WARNING"):
        plan = _floor_plans(tmp_path, inputs, reg, pts, planes, settings=FloorPlanSettings(),
                            level_settings=LevelSettings())
    assert [p["part"] for p in plan.parts] == [1, 2]  # part 3 has no placed position
    assert plan.parts[0]["file"] == "floor-plan-part-1.json" and plan.parts[0]["rooms"] == 1
    assert plan.parts[1]["file"] is None and plan.parts[1]["error"]
    assert any("part 2 (p2)" in r.getMessage() for r in caplog.records)
    doc = json.loads((tmp_path / "floor-plan-part-1.json").read_text())
    assert doc["rooms"][0]["area_m2"] == pytest.approx(24.0, rel=0.015)
    assert [p["input"] for p in doc["positions"]] == [0, 1]
    assert not (tmp_path / "floor-plan-part-2.json").exists()
    whole = json.loads((tmp_path / "floor-plan.json").read_text())
    assert [p["part"] for p in whole["positions"]] == [1, 1, 2] and len(whole["parts"]) == 2
