"""Rotary scans across head positions (issue 21): every wall the scan lines cover is found, at
every position, with its area; nothing large lies off the room's surfaces.

The sweeps use the laser's truth as the cloud (:func:`lvlgpu.sim.lines.scan_lines`: the test
scanner's 648 x 486 rows, lines 2 degrees apart, each point's frame and row, depth noise of a
0.1 px stripe error), which has the structure the rangefinder gives at a fraction of a rendered
scan's cost; the rendered path (frames, ``lvlgpu cloud``, ``lvlgpu planes``) runs at the issue's
own failing position. Each sweep runs the default LevelSettings on every installed backend
(numpy, torch, jax) for the test scanner, and on numpy for the realistic device; the turntable's
sweep is tests/test_turntable_positions.py."""

from __future__ import annotations

import contextlib
import json
import math

import numpy as np
import pytest

from conftest import installed_backends
from lvlgpu.config import LevelSettings
from lvlgpu.planes.elements import scan_max_gap_m
from lvlgpu.planes.extract import LINE_CAP, extract_planes
from lvlgpu.sim.lines import at_head as _at
from lvlgpu.sim.lines import corner_band_m2 as _band_m2
from lvlgpu.sim.lines import covered_bands_m2, random_heads, scan_lines
from lvlgpu.sim.lines import on_surface as _on
from lvlgpu.sim.room import box_room, default_room
from lvlgpu.sim.scan import realistic_config, sim_config

WALL_MARGIN_M = 0.7  # a tripod's head stands at least this far from a wall
MIN_COVERED_M2 = 2.0
AREA_TOLERANCE = 0.30
OFF_SURFACE_M2 = 1.0
# the scanners a sweep runs for, with the default LevelSettings: the gap closing's limit follows
# each scan's own angular step (scan_max_gap_m: 0.25 m for the test scanner's lines 2 degrees
# apart, 0.5 m for the realistic device's 4 degrees, 0.3-0.35 m apart on a far wall). The
# turntable's sweep is tests/test_turntable_positions.py (its objects need scaled thresholds).
DEVICES = {"test": lambda: sim_config(), "realistic": lambda: realistic_config(steps=90)}
LINE_CELLS_M = 0.1  # a noisy line takes up to two cells: lines this much past the max gap still close
BACKENDS = [b for b in ("numpy", "torch", "jax") if b in installed_backends()]


def _problems(room, lines, records, max_gap_m: float = 0.25) -> list[str]:
    """What the issue's criteria find wrong with one position's planes (empty: none)."""
    bad = []
    for s in room.surfaces:
        if s.kind != "wall":
            continue
        # the bands that must be planes: those that exceed min_area (1 m^2) still at the
        # tolerance's low end (a door or window splits a wall into bands; one of 1.05 m^2 may
        # measure 0.98); and those that may be: they exceed it at the high end (a band of
        # 1.17 m^2 measured as 1.23 is a plane, rightly). Lines of adjacent frames join up to
        # the closing's cap and reach the room's corners (line_cap_px, bound_walls).
        bands = covered_bands_m2(lines, room, s.id, max_gap_m=max_gap_m + LINE_CELLS_M,
                                 line_cap_m=LINE_CAP * max_gap_m + LINE_CELLS_M)
        covered = sum(a for a in bands if a * (1.0 - AREA_TOLERANCE) > 1.0)
        may = sum(a for a in bands if a * (1.0 + AREA_TOLERANCE) > 1.0)
        found = [p for p in records if _on(p, s)]
        area = sum(p["area_m2"] for p in found)
        if covered >= MIN_COVERED_M2 and (not found or area < (1.0 - AREA_TOLERANCE) * covered
                                          or area > (1.0 + AREA_TOLERANCE) * may):
            bad.append(f"{s.name}: {covered:.2f} m^2 covered, found {[round(p['area_m2'], 2) for p in found]}")
    for p in records:
        if p["area_m2"] < OFF_SURFACE_M2:
            continue
        centre = np.asarray(p["boundary_m"][0]).mean(axis=0)
        if not any(abs(p["normal"][s.axis]) > math.cos(math.radians(2.0)) and abs(centre[s.axis] - s.offset_m) < 0.05
                   for s in room.surfaces):
            bad.append(f"{p['area_m2']:.2f} m^2 off every surface: normal {np.round(p['normal'], 3).tolist()}, "
                       f"offset {p['offset_m']:.2f}")
    return bad


@contextlib.contextmanager
def _one_torch_thread(backend: str):
    """torch on one thread for the sweep (restored after). Its kernels here are small (80 k
    points): a second thread gains nothing, and where other jobs share the cores its waiting
    threads made a position 5x slower (3.1 s against 0.62 s, numpy 0.62 s)."""
    if backend != "torch":
        yield
        return
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _sweep(room, positions, *, device: str = "test", backend: str = "numpy") -> dict:
    config, settings = DEVICES[device](), LevelSettings(backend=backend)
    failures = {}
    with _one_torch_thread(backend):
        for k, (pos, angle) in enumerate(positions):
            lines = scan_lines(room, _at(config, pos, angle), seed=k)
            result = extract_planes(lines.points, settings=settings, scan=(lines.frame, lines.row))
            bad = _problems(room, lines, result.records, scan_max_gap_m(settings.max_gap_m, lines.frame))
            if bad:
                failures[f"head {np.round(pos, 2).tolist()} start {angle:.1f}"] = bad
    return failures


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["box", "furnished"])
def test_every_covered_wall_found_across_20_positions(name, backend):
    """On every installed backend (jax's level images run on bucketed shapes, so 20 scans of
    their own sizes compile a few programs, not some 300 each: see docs/levels.md)."""
    room = box_room() if name == "box" else default_room()
    failures = _sweep(room, random_heads(room, 20, seed=21, margin_m=WALL_MARGIN_M), backend=backend)
    assert not failures, failures


@pytest.mark.slow
@pytest.mark.parametrize("backend", [b for b in BACKENDS if b != "numpy"])
def test_positions_on_other_backends(backend):
    """The issue's failing position of the box room, and one of the furnished room."""
    cases = [(box_room(), [((3.0, 2.0, 1.2), 61.0)]), (default_room(), random_heads(default_room(), 1, seed=6, margin_m=WALL_MARGIN_M))]
    for room, positions in cases:
        failures = _sweep(room, positions, backend=backend)
        assert not failures, failures


@pytest.mark.slow
@pytest.mark.parametrize("name", ["box", "furnished"])
def test_realistic_device_across_20_positions(name):
    """The realistic device's scan, 90 steps (lines 4 degrees apart, 20-35 cm on a far wall), with
    the default settings: the gap closing's limit follows the scan's step (0.5 m here; with a
    fixed 0.25 m the far wall is cut into bands: 1 of the first 6 heads fails in each room)."""
    room = box_room() if name == "box" else default_room()
    failures = _sweep(room, random_heads(room, 20, seed=21, margin_m=WALL_MARGIN_M), device="realistic")
    assert not failures, failures


def test_realistic_gap_limit_follows_the_step():
    """scan_max_gap_m: 0.25 m at 180 steps, 0.5 m at 90, never below the setting; and the
    realistic device at a head where the fixed 0.25 m found 4.65 m^2 of the far wall's 8.2 (0.5 m: 8.36)."""
    frames = np.arange(180, dtype=np.int32)
    assert scan_max_gap_m(0.25, frames) == 0.25
    assert scan_max_gap_m(0.25, frames[:90]) == pytest.approx(0.5)
    assert scan_max_gap_m(0.25, np.arange(360, dtype=np.int32)) == 0.25
    assert scan_max_gap_m(0.0, frames[:90]) == 0.0
    room = box_room()
    lines = scan_lines(room, _at(DEVICES["realistic"](), (4.29, 2.28, 1.35), 32.1), seed=0)
    wall = room.surface("wall_west")
    covered = sum(covered_bands_m2(lines, room, wall.id, max_gap_m=0.5 + LINE_CELLS_M))
    scan = (lines.frame, lines.row)
    result = extract_planes(lines.points, scan=scan)
    assert result.settings.max_gap_m == pytest.approx(0.5)
    found = sum(p["area_m2"] for p in result.records if _on(p, wall))
    assert abs(found - covered) <= AREA_TOLERANCE * covered, (found, covered)


def test_one_wall_family_still_levels_its_perpendicular():
    """A z-up cloud whose normals show one wall family: the frame search keeps the paper's
    Manhattan pair (the perpendicular joins with 0 votes) and its walls are found."""
    from lvlgpu.levels.frame import find_frame

    room = box_room()
    lines = scan_lines(room, _at(sim_config(), (3.0, 2.0, 1.2), 61.0))
    frame = find_frame(lines.points)  # the voxels' normals alone: the x walls give no votes here
    walls = [f for f in frame.families if f.kind == "wall"]
    assert len(walls) == 2 and abs(float(np.dot(walls[0].normal, walls[1].normal))) < 1e-6
    assert set(frame.frames[0].axes) == {"x", "y", "z"}
    records = extract_planes(lines.points, settings=LevelSettings()).records
    for name in ("wall_west", "wall_east"):
        assert any(_on(p, room.surface(name)) for p in records), name


def test_scan_normals_give_every_wall_family_votes():
    """At the issue's failing position the voxels hold one scan line on the x walls (10 cm
    apart at 3 m) and gave that family no votes; the scan's neighbours give it most of its own."""
    from lvlgpu.levels.frame import find_frame, scan_normals

    lines = scan_lines(box_room(), _at(sim_config(), (3.0, 2.0, 1.2), 61.0))
    normals = scan_normals(lines.points, lines.frame, lines.row)
    ok = np.isfinite(normals[:, 0])
    assert ok.mean() > 0.7
    on_x = lines.surface_id[ok] == box_room().surface("wall_west").id
    assert np.mean(np.abs(normals[ok][on_x, 0]) > math.cos(math.radians(8.0))) > 0.9  # 3 deg median
    frame = find_frame(lines.points, scan=(lines.frame, lines.row))
    votes = {int(np.argmax(np.abs(f.normal))): f.votes for f in frame.families if f.kind == "wall"}
    assert set(votes) == {0, 1} and min(votes.values()) > 0.3 * max(votes.values())


def _wall_areas(room, pos, angle):
    lines = scan_lines(room, _at(sim_config(), pos, angle), seed=0)
    result = extract_planes(lines.points, settings=LevelSettings(), scan=(lines.frame, lines.row))
    return {s.name: sum(r["area_m2"] for r in result.records if _on(r, s)) for s in room.surfaces if s.kind == "wall"}


@pytest.mark.slow
@pytest.mark.parametrize("pos", [(2.5, 1.8, 1.2), (3.0, 2.0, 1.2)])
def test_areas_follow_the_lines_not_the_grid(pos):
    """The head moved 1 cm or turned 0.5 degrees: each wall's area moves by at most the issue's
    2 % (measured: 0.1-1.0 % per wall; 0.8-6.6 % at be07553, before the walls were bounded by the
    walls they meet and the off-plane rule's dropped rows were refilled; 20-21 % with the
    measured-gap closing). The band the lines span between the room's corners moves by 0.3 %."""
    room = box_room()
    ref = _wall_areas(room, pos, 0.0)
    for dx, dy, turn in ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.5), (0.0, 0.0, -0.5)):
        got = _wall_areas(room, (pos[0] + dx, pos[1] + dy, pos[2]), turn)
        for name, area in ref.items():
            assert area > 2.0 and abs(got[name] - area) <= 0.02 * area, (name, dx, dy, turn, area, got[name])


@pytest.mark.parametrize("pos, angle", [((3.0, 2.0, 1.2), 61.0), ((2.5, 1.8, 1.2), 0.0)])
def test_walls_end_at_the_room_corners(pos, angle):
    """Each wall of the box room ends where it meets its neighbours (the true corners, to half a
    cell), not at whichever scan line came last (at be07553: up to 10 cm short of a corner, or
    4 cm past it where the gap closing joined the neighbour's strip, at these positions)."""
    room = box_room()
    lines = scan_lines(room, _at(sim_config(), pos, angle), seed=0)
    result = extract_planes(lines.points, settings=LevelSettings(), scan=(lines.frame, lines.row))
    qd = result.settings.qd_m
    for s in room.surfaces:
        if s.kind != "wall":
            continue
        found = [p for p in result.planes if _on(p.record, s)]
        assert len(found) == 1, s.name
        p = found[0]
        rows, cols = np.nonzero(p.element.mask)
        cells = p.level.cell_to_space(cols + p.element.bbox[1], rows + p.element.bbox[0], use_depth=False)
        along = 1 - s.axis  # a wall x = c runs along y, a wall y = c along x
        lo, hi = room.extent_m[along]
        assert abs(cells[:, along].min() - 0.5 * qd - lo) <= 0.5 * qd + 1e-9, (s.name, cells[:, along].min())
        assert abs(cells[:, along].max() + 0.5 * qd - hi) <= 0.5 * qd + 1e-9, (s.name, cells[:, along].max())


@pytest.mark.slow
def test_rendered_scan_at_the_issues_position_gives_all_four_walls(tmp_path):
    """The issue's case end to end: the box room rendered from (3.0, 2.0, 1.2), start 61 deg, at
    the test scanner's full size, then `lvlgpu cloud` and `lvlgpu planes` (frame and row travel
    in the cloud's PLY). Before: the two y walls only, one wall family with 151 votes."""
    from lvlgpu.cli.main import main
    from lvlgpu.sim.scan import simulate_scanset

    room = box_room()
    sim = simulate_scanset(tmp_path / "scan", config=_at(sim_config(), (3.0, 2.0, 1.2), 61.0), room=room)
    assert main(["-q", "cloud", str(sim.root), "-o", str(tmp_path / "c.ply")]) == 0
    assert main(["-q", "planes", str(tmp_path / "c.ply"), "-o", str(tmp_path / "pl"), "--no-report",
                 "--no-preview"]) == 0
    doc = json.loads((tmp_path / "pl" / "planes.json").read_text())
    walls = [f for f in doc["frame"]["families"] if f["kind"] == "wall"]
    assert len(walls) == 2 and min(f["votes"] for f in walls) > 100
    for s in room.surfaces:
        if s.kind == "wall":
            found = [p for p in doc["planes"] if _on(p, s)]
            assert found and sum(p["area_m2"] for p in found) > 5.0, s.name


def test_gap_closing_by_run_length():
    """Lines whose spacing grows (a wall's grazing end): the measured gap (90th percentile) fills
    the common runs only; by run length every run up to max_gap_px fills, longer ones never."""
    from lvlgpu.planes.elements import close_scan_gaps

    m = np.zeros((60, 12), bool)
    rows = [2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30, 33, 37, 42, 50]  # runs 1 .. 7
    m[rows, 2:10] = True
    by_gap = close_scan_gaps(m, max_gap_px=5)
    by_run = close_scan_gaps(m, max_gap_px=5, every_run=True)
    assert not by_gap[39:42, 2:10].all()  # a run of 4 > the measured gap (3): left open
    assert by_run[2:43, 2:10].all() and not by_run[43:50, 2:10].any()  # runs <= 5 filled, 7 not
    assert not by_run[:, :2].any() and not by_run[:, 10:].any() and not by_run[51:].any()  # no growth


@pytest.mark.slow
def test_rendered_realistic_scan_gives_every_wall_with_the_defaults(tmp_path):
    """The realistic device's scan rendered (648 x 486, 90 steps, the furnished room), `lvlgpu
    cloud` with its true calibration (scan.toml is nominal), `lvlgpu planes` with no options:
    every wall the lines cover by >= 2 m^2 is found within 30 % of its band (the gap limit read
    off the PLY's frames: 0.5 m). The scaling's end to end path; at this head a fixed 0.25 m
    passes too (wall_south 3.56 of 4.13 m^2, against 4.05): the sweep's heads are where it fails."""
    from lvlgpu.cli.main import main
    from lvlgpu.sim.scan import simulate_scanset

    config = DEVICES["realistic"]()
    sim = simulate_scanset(tmp_path / "scan", seed=0, config=config)
    truth_cal = sim.truth_dir / "calibration.toml"
    assert main(["-q", "cloud", str(sim.root), "-o", str(tmp_path / "c.ply"), "--calibration", str(truth_cal)]) == 0
    assert main(["-q", "planes", str(tmp_path / "c.ply"), "-o", str(tmp_path / "pl"), "--no-report",
                 "--no-preview"]) == 0
    records = json.loads((tmp_path / "pl" / "planes.json").read_text())["planes"]
    lines = scan_lines(sim.room, config, seed=0)
    bad = _problems(sim.room, lines, records, scan_max_gap_m(LevelSettings().max_gap_m, lines.frame))
    assert not bad, bad


@pytest.mark.slow
def test_areas_follow_the_lines_at_grazing_ends():
    """Eight random heads in the box room (scripts/scan_area_moves.py --seed 2, the first eight),
    three of them 1.3-1.7 m from a 6 m wall whose far end the lines graze (spacing 0.3-0.7 m,
    past max_gap_m): each wall's area moves by at most 2 % under a 1 cm move or a 0.5 degree
    turn, and lies within 3 % of the corner-to-corner band. Measured 0.5-1.0 % and -0.6..+1.4 %;
    at 2f076da (gaps closed by run length alone) 10.1 %, 12.7 % and 3.3 % at the grazing heads,
    and down to -27 % against the band: the band past the last line within max_gap_m came and
    went with the move. Lines of adjacent frames now close whatever their spacing, up to the
    cap (close_scan_gaps(frames=...)), and a wall reaches a corner within twice its last lines'
    spacing (bound_by_line(held=...))."""
    room = box_room()
    rng = np.random.default_rng(2)
    heads = [(float(rng.uniform(1.5, 4.5)), float(rng.uniform(1.2, 2.8)), 1.2) for _ in range(8)]
    for pos in heads:
        ref = _wall_areas(room, pos, 0.0)
        lines = scan_lines(room, _at(sim_config(), pos, 0.0), seed=0)
        for s in room.surfaces:
            if s.kind == "wall":
                band = _band_m2(lines, room, s)
                assert abs(ref[s.name] - band) <= 0.03 * band, (pos, s.name, ref[s.name], band)
        for dx, dy, turn in ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.5), (0.0, 0.0, -0.5)):
            got = _wall_areas(room, (pos[0] + dx, pos[1] + dy, pos[2]), turn)
            for name, area in ref.items():
                assert abs(got[name] - area) <= 0.02 * area, (pos, name, dx, dy, turn, area, got[name])
