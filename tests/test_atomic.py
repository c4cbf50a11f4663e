"""Atomic outputs: whole-folder replacement is refused where it would destroy other files."""

from __future__ import annotations

import os

import pytest

from lvlgpu.errors import InputError
from lvlgpu.io.atomic import atomic_dir, atomic_path, check_output_dir


def test_atomic_dir_replaces_an_earlier_output_only_when_done(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_dir(out) as tmp:
            (tmp / "summary.json").write_text("new")
            raise RuntimeError("stage failed")
    assert (out / "summary.json").read_text() == "old"
    with atomic_dir(out) as tmp:
        (tmp / "summary.json").write_text("new")
    assert (out / "summary.json").read_text() == "new"
    assert sorted(os.listdir(tmp_path)) == ["out"]  # no temporaries left


def test_a_folder_of_other_files_is_never_replaced(tmp_path):
    precious = tmp_path / "photos"
    precious.mkdir()
    (precious / "holiday.jpg").write_bytes(b"\xff\xd8 keep me")
    with pytest.raises(InputError, match="not an lvlgpu output"):
        check_output_dir(precious, flag="-o")
    with pytest.raises(InputError, match="not an lvlgpu output"):
        with atomic_dir(precious):
            pass
    assert (precious / "holiday.jpg").read_bytes() == b"\xff\xd8 keep me"


def test_current_folder_file_and_empty_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "summary.json").write_text("{}")
    with pytest.raises(InputError, match="current folder"):
        check_output_dir(".", flag="-o")
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        check_output_dir(tmp_path / "f.txt")
    (tmp_path / "empty").mkdir()
    assert check_output_dir(tmp_path / "empty") == tmp_path / "empty"
    assert not (tmp_path / "new").exists() and check_output_dir(tmp_path / "new/sub")
    assert not (tmp_path / "new").exists()  # checking creates nothing


def test_atomic_path_keeps_the_earlier_file(tmp_path):
    p = tmp_path / "cloud.ply"
    p.write_bytes(b"earlier")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(p) as tmp:
            tmp.write_bytes(b"half")
            raise KeyboardInterrupt
    assert p.read_bytes() == b"earlier" and sorted(os.listdir(tmp_path)) == ["cloud.ply"]


def test_interrupted_simulation_leaves_no_partial_scanset(tmp_path, monkeypatch):
    import lvlgpu.sim.scan as scan_module
    from lvlgpu.sim import simulate_scanset

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(scan_module, "write_scan_toml", interrupted)
    with pytest.raises(KeyboardInterrupt):
        simulate_scanset(tmp_path / "s", steps=4, width=64, height=48)
    assert os.listdir(tmp_path) == []
