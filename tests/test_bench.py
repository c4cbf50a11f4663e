"""lvlgpu bench at a tiny size: the report's structure, and every stage agreeing with its baseline.

No test here looks at a wall-clock figure: timings vary with the machine; only the structure of
the report and the results each timed call produced are checked.
"""

from __future__ import annotations

import json

import pytest

from lvlgpu.bench import BenchConfig, SizeSpec, bench_config, run_bench
from lvlgpu.bench.report import format_must_show, format_table
from lvlgpu.bench.stages import must_show
from lvlgpu.bench.timing import measure
from lvlgpu.cli.main import main
from lvlgpu.errors import InputError

from conftest import installed_backends

TINY = SizeSpec("tiny", 160, 120, frames=3, scan_steps=36)
BACKENDS = tuple(b for b in ("numpy", "torch") if b in installed_backends())  # jax: see the parity tests
FRAME_STAGES = ("decode", "laser", "shift", "triangulate", "colour", "cloud_compute", "cloud")


@pytest.fixture(scope="module")
def doc(tmp_path_factory):
    cfg = BenchConfig(sizes=(TINY,), backends=BACKENDS, repeat=1, scatter_points=20_000, plane_points=20_000,
                      batch_scansets=2, turntable=(24, 160, 120), workdir=tmp_path_factory.mktemp("bench"))
    return run_bench(cfg)


def test_turntable_beside_the_head_path(doc):
    """The turntable is timed against the head path on the same frames, from disk and in memory."""
    from lvlgpu.bench.turntable import format_turntable

    tt = doc["turntable"]
    assert tt["scan"] == {"steps": 24, "width_px": 160, "height_px": 120}
    for kind in ("disk", "compute"):
        assert tt[kind]["turntable_s"] > 0 and tt[kind]["head_s"] > 0
        assert tt[kind]["ratio"] == pytest.approx(tt[kind]["turntable_s"] / tt[kind]["head_s"])
    assert tt["points"]["turntable"] > 0 and tt["points"]["head"] > 0
    assert set(tt["targets"]) >= {"ratio_met", "time_met"}
    assert "turntable 160x120, 24 frames" in format_turntable(tt)


def test_batch_throughput_with_one_and_two_workers(doc):
    from lvlgpu.bench.report import format_batch

    batch = doc["batch"]
    assert batch["scansets"] == 2 and batch["frames"] == 2 * 36
    assert [r["workers"] for r in batch["runs"]] == [1, 2]
    for r in batch["runs"]:
        assert r["wall_s"] > 0
        assert r["frames_per_s"] == pytest.approx(72 / r["wall_s"], rel=1e-2)
    assert batch["runs"][0]["speedup"] == 1.0
    assert "workers 2:" in format_batch(batch)


def rows_of(doc, stage):
    return [r for r in doc["rows"] if r["stage"] == stage]


def test_report_structure(doc):
    assert doc["bench"] == "lvlgpu"
    assert {"cpu", "cores", "ram_bytes", "gpu"} <= set(doc["machine"])
    assert doc["machine"]["gpu"] is None and doc["machine"]["cores"] >= 1
    assert {"python", "numpy", "opencv", "torch", "jax"} <= set(doc["versions"])
    assert doc["date"][:2] == "20"
    assert doc["config"]["backends"] == list(BACKENDS)
    json.dumps(doc)  # JSON-ready as it stands
    for r in doc["rows"]:
        assert r["backend"] in BACKENDS and r["device"] == "cpu"
        assert r["unit"] in ("frames", "pairs", "points") and r["items"] > 0
        o = r["ours"]
        assert o["median_s"] > 0 and o["first_s"] > 0 and len(o["times_s"]) == 1
        assert o["rate_per_s"] == pytest.approx(r["items"] / o["median_s"])
        assert o["compile_s"] >= 0 and o["memory_method"]
        assert r["baseline"]["name"]
        if r["stage"] == "planes" and r["baseline"].get("skipped"):
            continue
        assert r["ratio"] == pytest.approx(r["baseline"]["median_s"] / o["median_s"])
    for stage in FRAME_STAGES:
        got = {r["backend"] for r in rows_of(doc, stage)}
        want = {"numpy"} if stage in ("decode", "laser") else set(BACKENDS)
        assert got == want, stage
        assert all(r["size"] == "tiny" and r["frame_px"] == [160, 120] for r in rows_of(doc, stage))
    for stage in ("scatter_mean", "planes"):
        assert {r["backend"] for r in rows_of(doc, stage)} == set(BACKENDS)
    assert doc["must_show"] == {}  # no paper-size rows in this run
    table = format_table(doc["rows"])
    for stage in FRAME_STAGES + ("scatter_mean", "planes"):
        assert stage in table


def test_results_equal_the_baselines(doc):
    (dec,) = rows_of(doc, "decode")
    assert dec["agreement"]["identical"]
    (las,) = rows_of(doc, "laser")
    assert las["agreement"]["rows_found"] >= 0.9 * 3 * 120
    assert las["agreement"]["fraction_within_1px"] >= 0.95
    for r in rows_of(doc, "shift"):
        assert r["agreement"]["pairs_reliable"] == 3
        # both against the true shift at the image centre, both corrected for perspective
        assert r["agreement"]["max_abs_err_px"] <= 0.3
        assert r["agreement"]["baseline_max_abs_err_px"] <= 0.5
        assert r["agreement"]["max_abs_dx_diff_px"] <= 0.5
    for r in rows_of(doc, "triangulate"):
        assert r["agreement"]["same_valid"] and r["agreement"]["max_abs_diff_m"] <= 1e-5
    for r in rows_of(doc, "colour"):
        assert r["agreement"]["shift_mode_max_abs_diff"] <= 1  # eq. 10 = cv2.remap up to rounding
        assert r["agreement"]["median_abs_diff"] <= 8  # reprojection: near the shifted pixel
    for r in rows_of(doc, "cloud_compute") + rows_of(doc, "cloud"):
        assert 0.9 <= r["agreement"]["points_ratio"] <= 1.1
    for r in rows_of(doc, "cloud"):
        assert r["items"] == 36 and r["decode_only"]["median_s"] > 0
        assert {"laser", "shift", "triangulate", "colour"} <= set(r["stage_timings_s"])
    for r in rows_of(doc, "scatter_mean"):
        a = r["agreement"]
        assert a["same_counts"] and a["max_abs_depth_diff_m"] <= 1e-9 and a["max_abs_color_diff"] <= 1e-9
    for r in rows_of(doc, "planes"):
        assert r["agreement"]["truth_planes"] >= 6


def _row(stage, ms, base_ms, backend="numpy"):
    return {"stage": stage, "size": "paper", "backend": backend, "device": "cpu",
            "ours": {"per_item_ms": ms}, "baseline": {"per_item_ms": base_ms}}


def test_must_show_hand_checked():
    ms = must_show([_row("shift", 80.0, 88.0), _row("cloud_compute", 35.0, 900.0),
                    _row("cloud_compute", 20.0, 900.0, backend="torch"), _row("shift", 5.0, 1.0) | {"size": "test"}])
    assert ms["shift_per_pair_ms"] == {"ours": 80.0, "opencv_matchtemplate": 88.0, "pass": True}
    assert ms["compute_per_frame_ms"] == {"ours": 35.0, "target": 30.0, "pass": False}
    assert ms["fastest_backend"]["cloud_compute"]["backend"] == "torch"
    text = format_must_show(ms)
    assert "PASS" in text and "MISS" in text


def test_measure_excludes_the_warm_up():
    calls = []
    t = measure(lambda: calls.append(len(calls)) or len(calls), repeat=3)
    assert len(calls) == 4 and len(t.times_s) == 3
    assert t.result == 4 and t.median_s == sorted(t.times_s)[1]
    assert t.memory_method == "tracemalloc" and t.peak_bytes is not None
    with pytest.raises(ValueError, match="repeat"):
        measure(lambda: None, repeat=0)


def test_bench_config_flags():
    full = bench_config()
    assert [s.name for s in full.sizes] == ["test", "paper"] and full.repeat == 3
    quick = bench_config(size="test", quick=True)
    assert [s.name for s in quick.sizes] == ["test"] and quick.repeat == 2
    assert quick.sizes[0].frames < full.sizes[0].frames
    assert bench_config(backends="numpy, jax").backends == ("numpy", "jax")
    with pytest.raises(InputError, match="--backends"):
        bench_config(backends="numpy,cupy")
    with pytest.raises(InputError, match="--size"):
        bench_config(size="huge")
    with pytest.raises(InputError, match="--repeat"):
        BenchConfig(repeat=0)


def test_cli_writes_table_and_json(doc, tmp_path, monkeypatch, capsys):
    import lvlgpu.bench

    seen = {}

    def fake_run(config):
        seen["config"] = config
        return doc

    monkeypatch.setattr(lvlgpu.bench, "run_bench", fake_run)
    out = tmp_path / "res" / "bench.json"
    assert main(["bench", "--quick", "--backends", "numpy", "--json", str(out)]) == 0
    assert seen["config"].backends == ("numpy",) and [s.name for s in seen["config"].sizes] == ["test"]
    assert json.loads(out.read_text()) == json.loads(json.dumps(doc))
    printed = capsys.readouterr().out
    assert "cloud_compute" in printed and "x base" in printed


@pytest.mark.parametrize("argv, flag", [(["--repeat", "0"], "--repeat"), (["--backends", "cupy"], "--backends"),
                                        (["--size", "huge"], "--size")])
def test_cli_bad_flags_exit_2(argv, flag, capsys):
    try:
        code = main(["bench", *argv])
    except SystemExit as exc:  # argparse's own choices check exits from parse_args
        code = exc.code
    assert code == 2
    assert flag in capsys.readouterr().err


def test_cli_unwritable_json_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["bench", "--quick", "--json", str(blocker / "sub" / "b.json")]) == 2
    assert "--json" in capsys.readouterr().err
    assert blocker.read_text() == "x"
