"""Fault injection: disk full or permission denied while writing, Ctrl-C inside a stage, a frame
that disappears during a run, a worker killed during a batch.

Every failing or interrupted run must leave the output folder as it was: no partial file, no
temporary, an earlier output at the same path byte-for-byte intact. See docs/bad-input.md.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

import lvlgpu.io.atomic as atomic_mod
from lvlgpu.cli.main import main
from lvlgpu.io.atomic import atomic_dir
from lvlgpu.io.clouds import write_cloud
from lvlgpu.io.scanset import ScanSet

STEPS, WIDTH, HEIGHT = 36, 128, 96
EARLIER = b"an earlier output that a failing run must leave as it is\n"
LEVELS_FLAGS = ["--axis", "z", "--at", "1.0", "--thickness", "0.1", "--qd", "0.05"]
PLANES_FLAGS = ["--min-area", "0.5", "--no-preview"]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    from lvlgpu.sim import sample_room_cloud, simulate_scanset

    root = tmp_path_factory.mktemp("faults")
    scan = Path(simulate_scanset(root / "scan", steps=STEPS, width=WIDTH, height=HEIGHT, seed=2).root)
    points, colors, _ = sample_room_cloud(20_000, seed=4)
    write_cloud(root / "room.ply", points, colors)
    return {"scan": scan, "cloud": root / "room.ply"}


@pytest.fixture
def ws(base, tmp_path):
    """Inputs copied into tmp_path/in, an earlier output of each command in tmp_path/out."""
    shutil.copytree(base["scan"], tmp_path / "in" / "scan")
    shutil.copy(base["cloud"], tmp_path / "in" / "room.ply")
    out = tmp_path / "out"
    out.mkdir()
    (out / "cloud.ply").write_bytes(EARLIER)
    for name in ("run", "level", "planes"):
        (out / name).mkdir()
        (out / name / "earlier.txt").write_bytes(EARLIER)
    (out / "planes" / "planes.json").write_bytes(EARLIER)  # each marked as an earlier lvlgpu output
    (out / "run" / "summary.json").write_bytes(EARLIER)
    (out / "level" / "level.json").write_bytes(EARLIER)
    return tmp_path


def argv_of(command: str, ws: Path) -> list[str]:
    scan, cloud, out = ws / "in" / "scan", ws / "in" / "room.ply", ws / "out"
    return {"cloud": ["cloud", str(scan), "-o", str(out / "cloud.ply")],
            "run": ["run", str(scan), "-o", str(out / "run")],
            "levels": ["levels", str(cloud), "-o", str(out / "level"), *LEVELS_FLAGS],
            "planes": ["planes", str(cloud), "-o", str(out / "planes"), *PLANES_FLAGS],
            "shift": ["shift", str(scan), "--json"]}[command]


OUTPUT_OF = {"cloud": "cloud.ply", "run": "run", "levels": "level", "planes": "planes"}


def snapshot(root: Path) -> dict[str, bytes | None]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            out[str(p.relative_to(root))] = None if p.is_dir() else p.read_bytes()
    return out


def run_cli(argv, capsys):
    rc = main(argv)
    _, err = capsys.readouterr()
    return rc, err


# ----------------------------------------------------------------------------------------------
# Disk full / permission denied while writing


def _fail_replace(code):
    real = os.replace

    def replace(src, dst, *a, **kw):
        if Path(src).name.endswith((".tmp", ".old")) or Path(dst).name.endswith((".tmp", ".old")):
            raise OSError(code, os.strerror(code))
        return real(src, dst, *a, **kw)
    return replace


def _fail_fsync(code):
    def fsync(fd):
        raise OSError(code, os.strerror(code))
    return fsync


FAULTS = [("replace-enospc", "replace", errno.ENOSPC), ("fsync-enospc", "fsync", errno.ENOSPC),
          ("replace-eacces", "replace", errno.EACCES)]


@pytest.mark.parametrize("command", ["cloud", "levels", "planes", "run"])
@pytest.mark.parametrize("fault,where,code", FAULTS, ids=[f[0] for f in FAULTS])
def test_write_error_keeps_the_earlier_output(command, fault, where, code, ws, capsys, monkeypatch):
    before = snapshot(ws)
    if where == "replace":
        monkeypatch.setattr(atomic_mod.os, "replace", _fail_replace(code))
    else:
        monkeypatch.setattr(os, "fsync", _fail_fsync(code))
    rc, err = run_cli(argv_of(command, ws), capsys)
    monkeypatch.undo()
    assert rc != 0
    assert "Traceback" not in err and "internal error" not in err, err
    assert os.strerror(code) in err and str(ws / "out") in err, err
    assert len(err.strip().splitlines()) <= 3, err
    assert snapshot(ws) == before, "a failed write changed the output folder"


# ----------------------------------------------------------------------------------------------
# Ctrl-C inside a stage


def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


def _write_then_interrupt(target_arg: int = 0):
    """A writer that leaves half a file at its (temporary) path, then Ctrl-C."""
    def writer(*args, **kwargs):
        Path(args[target_arg]).write_bytes(b"half a file")
        raise KeyboardInterrupt
    return writer


INTERRUPTS = [
    ("cloud-reading-frames", "cloud", "lvlgpu.io.scanset.ScanSet.read_frame", _interrupt),
    ("cloud-writing-ply", "cloud", "lvlgpu.io.clouds.write_ply", _write_then_interrupt()),
    ("run-planes-stage", "run", "lvlgpu.planes.extract_planes", _interrupt),
    ("run-writing-glb", "run", "lvlgpu.io.meshes.write_glb", _write_then_interrupt()),
    ("run-writing-summary", "run", "lvlgpu.engine.job.write_text_atomic", _write_then_interrupt()),
    ("levels-writing-png", "levels", "lvlgpu.io.images.write_image", _write_then_interrupt()),
    ("levels-stage", "levels", "lvlgpu.planes.stream.level_image_file", _interrupt),
    ("levels-streaming", "levels", "lvlgpu.planes.stream._pass_cells", _interrupt),
    ("planes-stage", "planes", "lvlgpu.planes.stream.extract_planes_file", _interrupt),
    ("planes-streaming", "planes", "lvlgpu.planes.stream._pass_histograms", _interrupt),
    ("planes-writing-glb", "planes", "lvlgpu.io.meshes.write_glb", _interrupt),
]


@pytest.mark.parametrize("case,command,target,fake", INTERRUPTS,
                         ids=[c[0] for c in INTERRUPTS])
def test_interrupt_leaves_no_partial_output(case, command, target, fake, ws, capsys, monkeypatch):
    before = snapshot(ws)
    monkeypatch.setattr(target, fake)
    rc, err = run_cli(argv_of(command, ws), capsys)
    monkeypatch.undo()
    assert rc == 130 and "interrupted" in err, err
    assert "Traceback" not in err
    assert snapshot(ws) == before, "an interrupted run changed the output folder"


def test_interrupted_run_then_a_good_run_replaces_the_earlier_output(ws, capsys, monkeypatch):
    """After the interrupt the next run completes and swaps its folder in, leaving no temporary."""
    monkeypatch.setattr("lvlgpu.io.meshes.write_glb", _write_then_interrupt())
    assert run_cli(argv_of("run", ws), capsys)[0] == 130
    monkeypatch.undo()
    rc, err = run_cli(argv_of("run", ws), capsys)
    assert rc == 0, err
    names = sorted(p.name for p in (ws / "out" / "run").iterdir())
    assert "earlier.txt" not in names and {"cloud.ply", "planes.json", "summary.json"} <= set(names)
    assert not [p for p in (ws / "out").iterdir() if p.name.endswith((".tmp", ".old"))]


# ----------------------------------------------------------------------------------------------
# A frame that disappears after ScanSet opened it


@pytest.mark.parametrize("command", ["cloud", "run", "shift"])
def test_frame_deleted_during_the_run(command, ws, capsys, monkeypatch):
    victim = ws / "in" / "scan" / "frames" / "000009.png"
    real_init = ScanSet.__init__

    def init_then_delete(self, *args, **kwargs):
        real_init(self, *args, **kwargs)  # checks that every frame is there
        if victim.exists():
            victim.unlink()

    monkeypatch.setattr(ScanSet, "__init__", init_then_delete)
    before = snapshot(ws / "out")
    rc, err = run_cli(argv_of(command, ws), capsys)
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) <= 3, err
    assert "000009.png" in err and "missing frame file" in err, err
    assert snapshot(ws / "out") == before


def test_frame_deleted_during_a_batch_fails_that_scanset_only(ws, capsys, monkeypatch):
    shutil.copytree(ws / "in" / "scan", ws / "in" / "campaign" / "a")
    shutil.copytree(ws / "in" / "scan", ws / "in" / "campaign" / "b")
    victim = ws / "in" / "campaign" / "b" / "frames" / "000009.png"
    real_init = ScanSet.__init__

    def init_then_delete(self, root, *args, **kwargs):
        real_init(self, root, *args, **kwargs)
        if Path(root).name == "b" and victim.exists():
            victim.unlink()

    monkeypatch.setattr(ScanSet, "__init__", init_then_delete)
    root = ws / "out" / "root"
    rc, err = run_cli(["batch", str(ws / "in" / "campaign"), "-o", str(root)], capsys)
    assert rc == 1, err
    summary = json.loads((root / "batch.json").read_text())
    status = {r["name"]: r["status"] for r in summary["scansets"]}
    assert status == {"a": "ok", "b": "failed"}
    error = summary["scansets"][1]["error"]
    assert "000009.png" in error and ("missing frame" in error or "No such file" in error), error
    assert not (root / "b").exists()
    assert not [p for p in root.iterdir() if p.name.startswith(".")]


# ----------------------------------------------------------------------------------------------
# A worker killed during a batch


def killing_work(scanset_dir, out_dir, *, cloud_settings=None, level_settings=None, progress=None):
    """A small real job (frame means -> OUT/means.npy); SIGKILLs its own process half way through
    writing scan set 'b' while ROOT/.kill-b exists (the marker is taken first, so once)."""
    out_dir = Path(out_dir)
    scan = ScanSet(scanset_dir)
    means = np.asarray([f.reshape(-1, 3).mean(axis=0) for f in scan.frames()])
    marker = out_dir.parent / f".kill-{out_dir.name}"
    with atomic_dir(out_dir) as tmp:
        np.save(tmp / "means.npy", means)
        if marker.exists():
            marker.unlink()
            (tmp / "summary.json").write_text('{"frames": ')  # half written
            os.kill(os.getpid(), signal.SIGKILL)
        (tmp / "summary.json").write_text(json.dumps({"frames": len(scan), "points": 0, "planes": 0}))
    return {"frames": len(scan), "points": 0, "planes": 0}


def test_worker_killed_during_a_batch_then_the_batch_resumes(ws):
    from lvlgpu.engine.batch import run_batch

    campaign = ws / "in" / "campaign"
    for name in "abc":
        shutil.copytree(ws / "in" / "scan", campaign / name)
    root = ws / "out" / "root"
    first = run_batch([campaign], root, work=killing_work, workers=2)
    assert [r["status"] for r in first["scansets"]] == ["ok"] * 3
    for name in "abc":  # mark each earlier output, to tell it from a rewrite
        (root / name / "earlier.txt").write_bytes(EARLIER)
    earlier = {name: snapshot(root / name) for name in "abc"}

    # Every input changes, so all three are redone on two workers; b's worker is killed half way
    # through writing.
    for name in "abc":
        os.utime(campaign / name / "frames" / "000000.png", (1, 1))
    (root / ".kill-b").touch()
    killed = run_batch([campaign], root, work=killing_work, workers=2)
    status = {r["name"]: r["status"] for r in killed["scansets"]}
    errors = {r["name"]: r["error"] for r in killed["scansets"]}
    assert status["b"] == "failed" and "worker process failed" in errors["b"]
    replaced = set()  # failed, but the work had swapped its new output in before the pool broke
    for name in "abc":  # the pool broke: each scan set either finished or kept its earlier output
        assert status[name] in ("ok", "failed")
        now = snapshot(root / name)
        if status[name] == "failed" and now != earlier[name]:
            # the worker was stopped after its folder was replaced (atomically: complete, as its
            # summary shows) but before it reported; a rerun redoes or, with a record, skips it
            assert "earlier.txt" not in now, f"{name}'s folder mixes earlier and new output"
            assert json.loads(now["summary.json"])["frames"] == STEPS
            replaced.add(name)
        elif status[name] == "ok":
            assert "earlier.txt" not in now
    assert json.loads((root / "batch.json").read_text())["interrupted"] is False
    assert [p for p in root.iterdir() if p.name.startswith(".b.")], "the killed worker left its temporary"

    # The rerun redoes what failed, skips what finished, and sweeps the dead worker's temporary.
    again = run_batch([campaign], root, work=killing_work, workers=2)
    final = {r["name"]: r["status"] for r in again["scansets"]}
    for n in "abc":
        allowed = {"skipped"} if status[n] == "ok" else {"ok", "skipped"} if n in replaced else {"ok"}
        assert final[n] in allowed, (n, final[n], status[n])
    for name in "abc":
        assert json.loads((root / name / "summary.json").read_text())["frames"] == STEPS
        assert not (root / name / "earlier.txt").exists()
    leftovers = [p.name for p in root.iterdir() if p.name.endswith((".tmp", ".old"))]
    assert leftovers == [], leftovers


def test_stale_temporaries_of_dead_processes_are_swept(tmp_path):
    """The sweep removes a dead process's temporaries beside NAME, and nothing else."""
    import subprocess
    import sys

    target = tmp_path / "out"
    code = ("import os, sys; from lvlgpu.io import atomic;"
            "p = atomic._tmp_dir(atomic.Path(sys.argv[1])); (p / 'half').write_text('x');"
            "f = atomic._tmp_name(atomic.Path(sys.argv[1] + '.json')); os._exit(0)")
    subprocess.run([sys.executable, "-c", code, str(target)], check=True, timeout=60)
    stale = sorted(p.name for p in tmp_path.iterdir())
    assert len(stale) == 2 and all(n.endswith(".tmp") for n in stale)
    mine = atomic_mod._tmp_dir(target)  # this live process's temporary stays
    other = tmp_path / ".other.tmp"
    other.write_text("not ours")
    swept = atomic_mod.sweep_stale(target)
    assert [p.name for p in swept] == [n for n in stale if n.startswith(".out.") and ".json." not in n]
    assert mine.exists() and other.exists()
    with atomic_dir(target) as tmp:
        (tmp / "x").write_text("new")
    atomic_mod.write_text_atomic(tmp_path / "out.json", "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([mine.name, ".other.tmp", "out", "out.json"])
