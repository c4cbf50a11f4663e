"""lvlgpu batch --scheduler: the same scan sets on a Dask cluster of two worker processes on
loopback give outputs identical, byte for byte, to a local run."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")

from lvlgpu.cli.main import main  # noqa: E402
from lvlgpu.engine.batch import run_batch  # noqa: E402

SIZE = {"steps": 48, "width": 128, "height": 96}
FLAGS = ["--qd", "0.25"]  # coarse cells, so these small clouds give planes to compare
VARYING = {"summary.json", ".lvlgpu-done.json", "report.html"}  # hold timings


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """Three tiny simulated scan sets and a fourth with a truncated frame, in campaign/."""
    from lvlgpu.sim import simulate_scanset

    camp = tmp_path_factory.mktemp("dask") / "campaign"
    for seed, name in ((1, "hall"), (2, "office"), (3, "store"), (4, "broken")):
        simulate_scanset(camp / name, seed=seed, **SIZE)
    frame = camp / "broken" / "frames" / "000005.png"
    frame.write_bytes(frame.read_bytes()[:300])
    return camp


@pytest.fixture(scope="module")
def cluster():
    """A scheduler and two single-threaded worker processes, all on 127.0.0.1 only."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as c:
        yield c


def _good(scans: Path) -> list[str]:
    return [str(scans / n) for n in ("hall", "office", "store")]


def test_dask_run_is_identical_to_local_run(scans, cluster, tmp_path):
    local, remote = tmp_path / "local", tmp_path / "dask"
    assert main(["-q", "batch", *_good(scans), "-o", str(local), "--workers", "1", *FLAGS]) == 0
    assert main(["-q", "batch", *_good(scans), "-o", str(remote), *FLAGS,
                 "--scheduler", cluster.scheduler_address]) == 0
    summary = json.loads((remote / "batch.json").read_text())
    assert summary["mode"] == "dask" and summary["workers"] == 2
    assert [r["status"] for r in summary["scansets"]] == ["ok"] * 3
    workers = {r["worker"] for r in summary["scansets"]}
    assert all(not w.endswith(f":{os.getpid()}") for w in workers)  # computed on the workers
    assert all(r["planes"] > 0 for r in summary["scansets"])
    for name in ("hall", "office", "store"):
        a, b = local / name, remote / name
        files = sorted(p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file())
        assert files == sorted(p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file())
        assert "cloud.ply" in files and "planes.json" in files
        for f in files:
            if Path(f).name not in VARYING:
                assert (a / f).read_bytes() == (b / f).read_bytes(), f"{name}/{f} differs"
    # records written on the workers resume a local run
    from lvlgpu.config import LevelSettings

    again = run_batch(_good(scans), remote, workers=1, level_settings=LevelSettings(qd_m=0.25))
    assert [r["status"] for r in again["scansets"]] == ["skipped"] * 3


def test_dask_isolates_a_truncated_frame(scans, cluster, tmp_path, capsys):
    rc = main(["batch", str(scans), "-o", str(tmp_path / "r"), "--scheduler", cluster.scheduler_address])
    assert rc == 1
    err = capsys.readouterr().err
    assert "broken: FAILED" in err and "000005.png" in err
    by = {r["name"]: r for r in json.loads((tmp_path / "r" / "batch.json").read_text())["scansets"]}
    assert {n: r["status"] for n, r in by.items()} == {"broken": "failed", "hall": "ok",
                                                       "office": "ok", "store": "ok"}
    assert "truncated" in by["broken"]["error"]


def test_unreachable_scheduler_is_bad_input(scans, tmp_path, monkeypatch, capsys):
    import socket

    import lvlgpu.engine.batch as batch

    monkeypatch.setattr(batch, "DASK_CONNECT_TIMEOUT", "1s")
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = main(["batch", *_good(scans), "-o", str(tmp_path / "r"), "--scheduler", f"tcp://127.0.0.1:{port}"])
    assert rc == 2
    assert "--scheduler" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # bad input leaves nothing behind
