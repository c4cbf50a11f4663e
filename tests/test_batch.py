"""lvlgpu batch: planning, isolation, resume, summaries, local workers, throughput.

The unit of work is injectable; most tests use ``frame_stats_work`` below, a small real job (it
reads scan.toml and every frame through ScanSet and writes per-frame statistics), so the batch
logic is tested in a second or two. The end-to-end tests at the bottom use the real run_scanset
on tiny simulated scans.
"""

from __future__ import annotations

import csv
import json
import os
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lvlgpu.config import CloudSettings, scanset_config_from_dict
from lvlgpu.engine.batch import (batch_throughput, find_scansets, plan_batch, run_batch,
                                 unique_names)
from lvlgpu.engine.records import RECORD_NAME, read_record
from lvlgpu.errors import InputError
from lvlgpu.io.atomic import atomic_dir
from lvlgpu.io.scanset import ScanSet, write_scanset

STEPS, W, H = 6, 40, 30


# ----------------------------------------------------------------------------------------------
# A small real unit of work, and scan sets for it


def frame_stats_work(scanset_dir, out_dir, *, cloud_settings=None, level_settings=None,
                     progress=None):
    """Per-frame channel means and bright-pixel counts -> OUT/stats.npy + OUT/summary.json.

    Every call leaves a marker in ROOT/.calls/ (ROOT = out_dir's parent), so tests can count calls
    made in any process.
    """
    out_dir = Path(out_dir)
    calls = out_dir.parent / ".calls"
    calls.mkdir(exist_ok=True)
    (calls / f"{out_dir.name}.{uuid.uuid4().hex}").write_text(str(os.getpid()))
    scan = ScanSet(scanset_dir)
    gamma = (cloud_settings or CloudSettings()).gamma
    rows = []
    bright = 0
    for rgb in scan.frames():
        f = (rgb.astype(np.float64) / 255.0) ** gamma
        rows.append(f.reshape(-1, 3).mean(axis=0))
        bright += int((f.max(axis=2) > 0.5).sum())
    stats = np.asarray(rows)
    with atomic_dir(out_dir) as tmp:
        np.save(tmp / "stats.npy", stats)
        summary = {"frames": len(scan), "points": bright, "planes": 0,
                   "timings": {"cloud_s": 0.001, "planes_s": 0.0}}
        (tmp / "summary.json").write_text(json.dumps(summary))
    return summary


def exploding_work(scanset_dir, out_dir, **kw):
    """A bug in the work for one scan set (its name contains 'boom')."""
    if "boom" in Path(scanset_dir).name:
        raise ZeroDivisionError("division by zero in the stage")
    return frame_stats_work(scanset_dir, out_dir, **kw)


def _config():
    return scanset_config_from_dict({
        "camera": {"width_px": W, "height_px": H, "focal_length_mm": 4.0, "pixel_size_mm": 0.01},
        "laser": {"baseline_m": 0.1},
        "scan": {"steps": STEPS},
    })


def make_scanset(path: Path, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    frames = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(STEPS)]
    write_scanset(path, _config(), frames)
    return path


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:150])


def calls(root: Path) -> list[str]:
    d = root / ".calls"
    return sorted(p.name.split(".")[0] for p in d.iterdir()) if d.is_dir() else []


@pytest.fixture
def campaign(tmp_path):
    """tmp/campaign/{a,b,c} good and tmp/campaign/bad with frame 3 truncated."""
    camp = tmp_path / "campaign"
    for seed, name in enumerate(("a", "b", "c", "bad")):
        make_scanset(camp / name, seed)
    truncate(camp / "bad" / "frames" / "000003.png")
    return camp


# ----------------------------------------------------------------------------------------------
# Planning


def test_find_scansets_expands_folders_globs_and_files(tmp_path, campaign):
    want = [campaign / n for n in ("a", "b", "bad", "c")]
    assert find_scansets([campaign]) == want  # a folder of scan sets, sorted
    assert find_scansets([str(campaign / "*")]) == want  # a glob
    assert find_scansets([campaign / "c" / "scan.toml", campaign / "a"]) == [campaign / "c", campaign / "a"]
    # the same scan set named twice (directly and through the folder) is kept once, first place
    assert find_scansets([campaign / "c", campaign]) == [campaign / "c", *want[:3]]
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty.*neither a scan set nor a folder"):
        find_scansets([tmp_path / "empty"])
    with pytest.raises(InputError, match="nope.*no such scan set"):
        find_scansets([tmp_path / "nope"])
    with pytest.raises(InputError, match=r"zz\*.*matches no scan set"):
        find_scansets([str(tmp_path / "zz*")])
    with pytest.raises(InputError, match="no scan sets given"):
        find_scansets([])


def test_unique_names_are_deterministic():
    # hand-checked: the unique name keeps itself; duplicates count up, skipping taken names
    assert unique_names(["x/scan", "y/scan", "z/other"]) == ["scan", "scan-2", "other"]
    assert unique_names(["a/s", "b/s-2", "c/s", "d/s"]) == ["s", "s-2", "s-3", "s-4"]
    assert unique_names(["a/Scan", "b/scan"]) == ["Scan", "scan-2"]  # case-insensitive disks
    assert unique_names(["a/batch.json"]) == ["batch.json-2"]  # never the batch's own files
    names = unique_names([f"d{i}/s" for i in range(5)])
    assert len(set(names)) == 5 and names == unique_names([f"d{i}/s" for i in range(5)])


def test_plan_maps_duplicates_to_distinct_folders(tmp_path):
    a = make_scanset(tmp_path / "one" / "scan", 0)
    b = make_scanset(tmp_path / "two" / "scan", 1)
    items = plan_batch([a, b], tmp_path / "root")
    assert [i.name for i in items] == ["scan", "scan-2"]
    assert [i.out_dir for i in items] == [(tmp_path / "root" / n).resolve() for n in ("scan", "scan-2")]


# ----------------------------------------------------------------------------------------------
# Isolation and resume


def test_bad_frame_is_isolated_then_rerun_skips_finished(tmp_path, campaign):
    root = tmp_path / "root"
    seen = []
    summary = run_batch([campaign], root, work=frame_stats_work, on_result=seen.append)
    status = {r["name"]: r["status"] for r in summary["scansets"]}
    assert status == {"a": "ok", "b": "ok", "bad": "failed", "c": "ok"}
    bad = next(r for r in summary["scansets"] if r["name"] == "bad")
    assert "000003.png" in bad["error"] and "truncated" in bad["error"]  # the frame at fault
    assert sorted(r["name"] for r in seen) == ["a", "b", "bad", "c"]
    for n in "abc":
        assert (root / n / "stats.npy").is_file() and read_record(root / n) is not None
    assert not (root / "bad").exists()  # no partial output for the failed one
    assert calls(root) == ["a", "b", "bad", "c"]
    t = summary["totals"]
    assert (t["scansets"], t["ok"], t["failed"], t["skipped"]) == (4, 3, 1, 0)
    assert t["frames"] == 3 * STEPS and t["frames_per_s"] > 0 and t["scansets_per_hour"] > 0

    shutil_calls = root / ".calls"
    for p in shutil_calls.iterdir():
        p.unlink()
    again = run_batch([campaign], root, work=frame_stats_work)
    status = {r["name"]: r["status"] for r in again["scansets"]}
    assert status == {"a": "skipped", "b": "skipped", "bad": "failed", "c": "skipped"}
    assert calls(root) == ["bad"]  # the work ran only for the one not finished
    a = next(r for r in again["scansets"] if r["name"] == "a")
    first_a = next(r for r in summary["scansets"] if r["name"] == "a")
    assert a["points"] == first_a["points"] and a["frames"] == STEPS  # carried from the record
    assert again["totals"]["skipped"] == 3 and again["totals"]["ok"] == 0


def test_changed_input_setting_or_output_is_redone(tmp_path, campaign):
    root = tmp_path / "root"
    inputs = [campaign / n for n in "abc"]
    run_batch(inputs, root, work=frame_stats_work)
    before = (root / "b" / "stats.npy").read_bytes()

    # a frame rewritten with other content: that scan set only is redone
    frame = campaign / "b" / "frames" / "000002.png"
    other = make_scanset(tmp_path / "other", 99)
    frame.write_bytes((other / "frames" / "000002.png").read_bytes())
    os.utime(frame, ns=(time.time_ns(), time.time_ns() + 10**9))
    (root / ".calls").rename(tmp_path / "calls-1")
    s = run_batch(inputs, root, work=frame_stats_work)
    assert [r["status"] for r in s["scansets"]] == ["skipped", "ok", "skipped"]
    assert calls(root) == ["b"] and (root / "b" / "stats.npy").read_bytes() != before

    # a changed setting redoes everything
    (root / ".calls").rename(tmp_path / "calls-2")
    s = run_batch(inputs, root, work=frame_stats_work, cloud_settings=CloudSettings(gamma=2.0))
    assert [r["status"] for r in s["scansets"]] == ["ok", "ok", "ok"]

    # an output deleted after the run: redone; scan.toml edited: redone
    (root / ".calls").rename(tmp_path / "calls-3")
    (root / "a" / "stats.npy").unlink()
    toml = campaign / "c" / "scan.toml"
    toml.write_text(toml.read_text().replace("start_angle_deg = 0.0", "start_angle_deg = 5.0"))
    s = run_batch(inputs, root, work=frame_stats_work, cloud_settings=CloudSettings(gamma=2.0))
    assert [r["status"] for r in s["scansets"]] == ["ok", "skipped", "ok"]
    assert calls(root) == ["a", "c"]

    # --force redoes finished ones
    s = run_batch(inputs, root, work=frame_stats_work, cloud_settings=CloudSettings(gamma=2.0),
                  force=True)
    assert [r["status"] for r in s["scansets"]] == ["ok", "ok", "ok"]


def test_hash_frames_sees_content_not_mtime(tmp_path, campaign):
    root = tmp_path / "root"
    inputs = [campaign / "a"]
    run_batch(inputs, root, work=frame_stats_work, hash_frames=True)
    frame = campaign / "a" / "frames" / "000000.png"
    os.utime(frame, ns=(1, 1))  # same bytes, new mtime: still finished under content hashing
    assert run_batch(inputs, root, work=frame_stats_work, hash_frames=True)["scansets"][0]["status"] == "skipped"
    # ...but redone under the default size + mtime check (a different record key anyway)
    assert run_batch(inputs, root, work=frame_stats_work)["scansets"][0]["status"] == "ok"


def test_bug_in_one_scanset_and_bad_config_do_not_stop_the_others(tmp_path):
    camp = tmp_path / "camp"
    for i, n in enumerate(("a", "boom", "typo")):
        make_scanset(camp / n, i)
    toml = camp / "typo" / "scan.toml"
    toml.write_text(toml.read_text().replace("[laser]", "[laser]\nbasline_m = 0.1"))
    s = run_batch([camp], tmp_path / "root", work=exploding_work)
    by = {r["name"]: r for r in s["scansets"]}
    assert by["a"]["status"] == "ok"
    assert by["boom"]["status"] == "failed" and "ZeroDivisionError" in by["boom"]["error"]
    assert "Traceback" in by["boom"]["traceback"]
    assert by["typo"]["status"] == "failed" and "laser.basline_m" in by["typo"]["error"]
    assert calls(tmp_path / "root") == ["a"]  # a bad scan.toml is refused before any work


def test_interrupt_loses_only_the_scanset_in_flight(tmp_path, campaign):
    root = tmp_path / "root"
    inputs = [campaign / n for n in "abc"]

    def ctrl_c_after_first(res):  # Ctrl-C arrives while the second scan set is about to start
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_batch(inputs, root, work=frame_stats_work, on_result=ctrl_c_after_first)
    s = json.loads((root / "batch.json").read_text())
    assert s["interrupted"] is True
    assert [r["status"] for r in s["scansets"]] == ["ok", "interrupted", "interrupted"]
    s = run_batch(inputs, root, work=frame_stats_work)
    assert [r["status"] for r in s["scansets"]] == ["skipped", "ok", "ok"] and not s["interrupted"]


# ----------------------------------------------------------------------------------------------
# Summary files, local workers, throughput


def test_summary_files(tmp_path, campaign):
    root = tmp_path / "root"
    s = run_batch([campaign], root, work=frame_stats_work)
    on_disk = json.loads((root / "batch.json").read_text())
    assert on_disk["totals"] == s["totals"] and on_disk["settings"]["work"].endswith(":frame_stats_work")
    with open(root / "batch.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["name"] for r in rows] == ["a", "b", "bad", "c"]
    assert [r["status"] for r in rows] == ["ok", "ok", "failed", "ok"]
    assert "000003.png" in rows[2]["error"] and rows[0]["error"] == ""
    assert rows[0]["frames"] == str(STEPS) and rows[0]["backend"] == "numpy"
    assert rows[0]["time.cloud_s"] == "0.001" and rows[2]["time.cloud_s"] == ""
    assert not list(root.glob(".*.tmp"))  # written atomically


def test_process_pool_matches_in_process_byte_for_byte(tmp_path, campaign):
    inputs = [campaign / n for n in "abc"]
    local = run_batch(inputs, tmp_path / "one", work=frame_stats_work, workers=1)
    pool = run_batch(inputs, tmp_path / "two", work=frame_stats_work, workers=2)
    assert local["mode"] == "in-process" and pool["mode"] == "process" and pool["workers"] == 2
    assert [r["status"] for r in pool["scansets"]] == ["ok"] * 3
    assert len({r["worker"] for r in pool["scansets"]} - {local["scansets"][0]["worker"]}) >= 1
    for n in "abc":
        assert (tmp_path / "one" / n / "stats.npy").read_bytes() == (tmp_path / "two" / n / "stats.npy").read_bytes()
    # the pool's records resume in-process too
    again = run_batch(inputs, tmp_path / "two", work=frame_stats_work, workers=1)
    assert [r["status"] for r in again["scansets"]] == ["skipped"] * 3


def test_process_pool_isolates_failures(tmp_path, campaign):
    s = run_batch([campaign], tmp_path / "root", work=frame_stats_work, workers=2)
    assert {r["name"]: r["status"] for r in s["scansets"]} == {"a": "ok", "b": "ok", "bad": "failed",
                                                              "c": "ok"}


def test_bad_arguments(tmp_path, campaign):
    with pytest.raises(InputError, match="--workers"):
        run_batch([campaign], tmp_path / "r", workers=0, work=frame_stats_work)
    with pytest.raises(InputError, match="no such scan set"):
        run_batch([tmp_path / "missing"], tmp_path / "r", work=frame_stats_work)
    assert not (tmp_path / "r" / "batch.json").exists()  # bad input leaves nothing behind


def test_batch_throughput_reports_each_worker_count(tmp_path, campaign):
    res = batch_throughput([campaign / n for n in "abc"], workers=(1, 2), work=frame_stats_work,
                           root=tmp_path / "bench")
    assert res["scansets"] == 3 and res["frames"] == 3 * STEPS
    assert [r["workers"] for r in res["runs"]] == [1, 2]
    assert res["runs"][0]["speedup"] == 1.0
    for r in res["runs"]:
        assert r["wall_s"] > 0 and r["frames_per_s"] == pytest.approx(3 * STEPS / r["wall_s"], rel=1e-2)
    json.dumps(res)
    with pytest.raises(ValueError, match="repeats"):
        batch_throughput([campaign / "a"], repeats=0, work=frame_stats_work)


def test_settings_changes_are_part_of_the_record(tmp_path, campaign):
    root = tmp_path / "root"
    cs = CloudSettings()
    run_batch([campaign / "a"], root, work=frame_stats_work, cloud_settings=cs)
    rec = read_record(root / "a")
    assert rec["settings"]["cloud"]["gamma"] == 1.0 and rec["outputs"]["stats.npy"] > 0
    assert RECORD_NAME not in rec["outputs"]
    s = run_batch([campaign / "a"], root, work=frame_stats_work,
                  cloud_settings=replace(cs, points_per_frame=80))
    assert s["scansets"][0]["status"] == "ok"


# ----------------------------------------------------------------------------------------------
# End to end: the real run_scanset on tiny simulated scans, through the command line


@pytest.fixture(scope="module")
def sim_campaign(tmp_path_factory):
    """Three simulated scan sets (128x96, 24 steps) and a fourth whose frame 7 is truncated."""
    from lvlgpu.sim import simulate_scanset

    camp = tmp_path_factory.mktemp("batch-sim") / "campaign"
    for seed, name in ((1, "north"), (2, "south"), (3, "west"), (4, "cut")):
        simulate_scanset(camp / name, steps=24, width=128, height=96, seed=seed)
    truncate(camp / "cut" / "frames" / "000007.png")
    return camp


def test_cli_batch_isolates_bad_frame_and_resumes(sim_campaign, tmp_path, capsys, monkeypatch):
    import functools

    import lvlgpu.engine.job as job
    from lvlgpu.cli.main import main

    root = tmp_path / "root"
    assert main(["batch", str(sim_campaign), "-o", str(root), "--workers", "2"]) == 1
    err = capsys.readouterr().err
    assert "cut: FAILED" in err and "000007.png" in err and "truncated" in err
    summary = json.loads((root / "batch.json").read_text())
    by = {r["name"]: r for r in summary["scansets"]}
    assert {n: r["status"] for n, r in by.items()} == {"cut": "failed", "north": "ok", "south": "ok",
                                                       "west": "ok"}
    for n in ("north", "south", "west"):
        for f in ("cloud.ply", "planes.json", "summary.json", RECORD_NAME):
            assert (root / n / f).is_file()
        assert by[n]["points"] > 500 and by[n]["frames"] == 24 and by[n]["backend"] == "numpy"
        assert {"cloud_s", "planes_s", "write_s", "total_s"} <= set(by[n]["timings"])
        run_summary = json.loads((root / n / "summary.json").read_text())
        assert by[n]["points"] == run_summary["points"] and by[n]["planes"] == run_summary["planes"]
    assert summary["totals"]["frames"] == 72 and summary["mode"] == "process"
    mtimes = {n: (root / n / "cloud.ply").stat().st_mtime_ns for n in ("north", "south", "west")}

    called = []
    real = job.run_scanset

    @functools.wraps(real)  # same name, so the same settings record
    def counting(scanset_dir, out_dir, **kw):
        called.append(Path(scanset_dir).name)
        return real(scanset_dir, out_dir, **kw)

    monkeypatch.setattr(job, "run_scanset", counting)
    assert main(["batch", str(sim_campaign), "-o", str(root)]) == 1
    assert called == ["cut"]  # the finished three were not run again
    again = {r["name"]: r["status"] for r in json.loads((root / "batch.json").read_text())["scansets"]}
    assert again == {"cut": "failed", "north": "skipped", "south": "skipped", "west": "skipped"}
    assert mtimes == {n: (root / n / "cloud.ply").stat().st_mtime_ns for n in mtimes}

    # a changed setting (--qd) redoes them; only the good ones given: exit 0
    called.clear()
    good = [str(sim_campaign / n) for n in ("north", "south", "west")]
    assert main(["-q", "batch", *good, "-o", str(root), "--qd", "0.1"]) == 0
    assert called == ["north", "south", "west"]


def test_cli_batch_bad_input_exits_2(tmp_path, capsys):
    from lvlgpu.cli.main import main

    assert main(["batch", str(tmp_path / "nowhere"), "-o", str(tmp_path / "r")]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert main(["batch", str(tmp_path), "-o", str(tmp_path / "r"), "--workers", "0"]) == 2
    assert not (tmp_path / "r").exists()


# ----------------------------------------------------------------------------------------------
# Each scan set's own planes scale (issue 31)


def settings_work(scanset_dir, out_dir, *, cloud_settings=None, level_settings=None, progress=None,
                  report=True):
    """Writes the planes settings the batch handed it (OUT/summary.json: qd_m, min_area_m2, up,
    qd_floor, level_step_m, backend)."""
    from dataclasses import asdict

    with atomic_dir(Path(out_dir)) as tmp:
        keep = {k: v for k, v in asdict(level_settings).items()
                if k in ("qd_m", "min_area_m2", "up", "qd_floor", "level_step_m", "backend", "max_bend_deg")}
        summary = {"frames": 0, "points": 0, "planes": 0, "levels": keep}
        (tmp / "summary.json").write_text(json.dumps(summary))
    return summary


def test_batch_takes_each_scan_sets_own_scale(tmp_path):
    """A batch of a turntable's scan set and a room's, no planes flags: the turntable's gets the
    object-scale defaults `lvlgpu run` takes (lvlgpu.engine.job.scanset_level_settings: qD 1 mm,
    1 cm^2 for the rig's 12.5 cm working volume, up z, the cloud's floor under qD), the room's
    5 cm and 1 m^2; options given (a level step, a qD) go over each; settings given whole are
    every scan set's."""
    from lvlgpu.config import LevelSettings
    from lvlgpu.engine.job import scanset_level_settings
    from lvlgpu.sim.turntable import turntable_config

    camp = tmp_path / "campaign"
    make_scanset(camp / "room", 0)
    config = turntable_config(steps=STEPS, width=W, height=H)
    write_scanset(camp / "table", config, [np.zeros((H, W, 3), np.uint8)] * STEPS)

    def levels(root, name):
        return json.loads((root / name / "summary.json").read_text())["levels"]

    root = tmp_path / "out"
    run_batch([camp], root, work=settings_work, report=False)
    table, room = levels(root, "table"), levels(root, "room")
    assert table["qd_m"] == pytest.approx(0.001) and table["min_area_m2"] == pytest.approx(1e-4)
    assert table["up"] == [0.0, 0.0, 1.0] and table["qd_floor"] is True and table["max_bend_deg"] == 5.0
    assert (room["qd_m"], room["min_area_m2"], room["up"], room["qd_floor"], room["max_bend_deg"]) == (
        0.05, 1.0, None, False, None)
    # the same function `lvlgpu run` and run_scanset(level_settings=None) take
    got = scanset_level_settings(camp / "table")
    assert (got.qd_m, got.min_area_m2, got.up, got.qd_floor) == (table["qd_m"], table["min_area_m2"], (0.0, 0.0, 1.0),
                                                                 True)
    root = tmp_path / "opts"
    run_batch([camp], root, work=settings_work, report=False, level_options={"level_step_m": 0.0003, "qd_m": None})
    assert levels(root, "table")["level_step_m"] == 0.0003 and levels(root, "table")["qd_floor"] is True
    assert levels(root, "room")["level_step_m"] == 0.0003 and levels(root, "room")["qd_m"] == 0.05
    root = tmp_path / "qd"
    run_batch([camp], root, work=settings_work, report=False, level_options={"qd_m": 0.002})
    assert levels(root, "table")["qd_m"] == 0.002 and levels(root, "table")["qd_floor"] is False
    assert levels(root, "table")["min_area_m2"] == pytest.approx(1e-4)
    root = tmp_path / "whole"
    run_batch([camp], root, work=settings_work, report=False, level_settings=LevelSettings(qd_m=0.01))
    assert levels(root, "table")["qd_m"] == levels(root, "room")["qd_m"] == 0.01


def test_run_scanset_without_settings_takes_the_scan_sets_own(tmp_path, monkeypatch):
    """run_scanset(level_settings=None) hands the planes stage the scan set's own settings
    (scanset_level_settings): a turntable's object scale, a room's 5 cm. The cloud and the planes
    are stand-ins here (the wiring is what is tested; the stages have their own tests)."""
    import lvlgpu.engine.cloud
    import lvlgpu.planes
    from lvlgpu.engine.job import run_scanset
    from lvlgpu.sim.turntable import turntable_config

    got = []

    class Taken(Exception):
        pass

    def fake_planes(points, colors=None, *, settings=None, **kw):
        got.append(settings)
        raise Taken

    monkeypatch.setattr(lvlgpu.engine.cloud, "scan_to_cloud", lambda scan, settings, progress=None: type(
        "C", (), {"points": np.zeros((10, 3), np.float32), "colors": None, "extra": {}, "stats": {}})())
    monkeypatch.setattr(lvlgpu.planes, "extract_planes", fake_planes)
    write_scanset(tmp_path / "table", turntable_config(steps=STEPS, width=W, height=H),
                  [np.zeros((H, W, 3), np.uint8)] * STEPS)
    make_scanset(tmp_path / "room", 0)
    for name in ("table", "room"):
        with pytest.raises(Taken):
            run_scanset(tmp_path / name, tmp_path / f"out-{name}")
    table, room = got
    assert (table.qd_m, table.min_area_m2, table.up, table.qd_floor) == (pytest.approx(0.001), pytest.approx(1e-4),
                                                                         (0.0, 0.0, 1.0), True)
    assert (room.qd_m, room.min_area_m2, room.up, room.qd_floor) == (0.05, 1.0, None, False)
