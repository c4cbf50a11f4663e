"""A coarse scan (12 steps at 320x240: standard shift 259 px) gives its cloud; colours from frame
k + 1, else k - 1, else the one uncoloured colour, counted and droppable."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lvlgpu.cli.main import main
from lvlgpu.config import CloudSettings, dumps_scanset_config
from lvlgpu.io.clouds import read_cloud
from lvlgpu.rangefinder import scan_to_cloud
from lvlgpu.rangefinder.colour import SOURCE_NEXT, SOURCE_NONE, SOURCE_PREVIOUS, UNCOLOURED_RGB
from lvlgpu.sim import sim_config, simulate_scanset

W, H, K, SEED = 320, 240, 12, 3
WARNING = "too small to search for the standard shift"


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    """`lvlgpu acquire --port sim:// --camera sim: --steps 12` at 320x240, and the simulator's truth."""
    root = tmp_path_factory.mktemp("coarse")
    config = sim_config(steps=24, width=W, height=H)  # --steps 12 overrides the file's 24
    (root / "scan.toml").write_text(dumps_scanset_config(config))
    out = root / "acquired"
    assert main(["-q", "acquire", "--port", "sim://?move_time=0.01", "--camera", f"sim:seed={SEED}",
                 "-o", str(out), "--config", str(root / "scan.toml"), "--steps", str(K), "--settle", "0",
                 "--timeout", "1"]) == 0
    truth = simulate_scanset(root / "reference", config=sim_config(steps=K, width=W, height=H), seed=SEED,
                             workers=1).truth
    return root, out, truth


def _geometry_error(points, truth):
    from scipy.spatial import cKDTree

    t = truth["points"].reshape(-1, 3)
    dist, _ = cKDTree(t[np.isfinite(t).all(axis=1)]).query(points)
    return float(np.median(dist))


def test_lvlgpu_cloud_falls_back_to_the_standard_shift(coarse, capsys):
    root, scan, truth = coarse
    assert main(["cloud", str(scan), "-o", str(root / "fixed.ply"), "--shift", "fixed"]) == 0
    capsys.readouterr()
    assert main(["cloud", str(scan), "-o", str(root / "default.ply"), "--extra"]) == 0
    err = capsys.readouterr().err
    assert err.count(WARNING) == 1, err
    default, fixed = read_cloud(root / "default.ply"), read_cloud(root / "fixed.ply")
    assert len(default.points) > 500
    assert _geometry_error(default.points, truth) == _geometry_error(fixed.points, truth) < 0.02
    np.testing.assert_array_equal(default.points, fixed.points)

    counts = json.loads((root / "default.summary.json").read_text())["counts"]
    assert counts["unsearchable_pairs"] == counts["standard_shift_pairs"] == counts["pairs"] == K
    source = default.extra["colour_source"]
    assert counts["uncoloured_points"] == int(np.count_nonzero(source == SOURCE_NONE))
    # a 39.2 deg field of view turned 30 deg a step: a point at theta = atan(ppx / f) is in frame
    # k + 1 only if theta + 30 < 19.6 deg and in frame k - 1 only if theta - 30 > -19.6 deg
    f_px = sim_config(steps=K, width=W, height=H).camera.f_px
    half_fov, step = math.atan((W - 1) / 2 / f_px), 2 * math.pi / K
    theta = np.arctan(default.extra["ppx"] / f_px)
    unseen = (theta + step > half_fov) & (theta - step < -half_fov)
    assert counts["uncoloured_points"] >= int(unseen.sum()) > 0
    assert (default.colors[source == SOURCE_NONE] == UNCOLOURED_RGB).all()


def test_drop_uncoloured_of_a_scan_with_no_colour_is_bad_input(coarse, capsys):
    root, scan, _ = coarse
    out = root / "none.ply"
    assert main(["-q", "cloud", str(scan), "-o", str(out), "--drop-uncoloured"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "--drop-uncoloured" in err[-1] and "Traceback" not in "".join(err)
    assert not out.exists() and not (root / "none.summary.json").exists()


@pytest.fixture(scope="module")
def twenty_steps(tmp_path_factory):
    """20 steps at 160x120: 18 deg a step, so most points leave frame k + 1 but stay in k - 1."""
    return simulate_scanset(tmp_path_factory.mktemp("sim20") / "s", steps=20, width=160, height=120, seed=1,
                            workers=1)


@pytest.mark.parametrize("chunk", [20, 3])
def test_colour_from_the_previous_frame_matches_the_truth(twenty_steps, chunk):
    """Points that leave frame k + 1 take frame k - 1's colour (also across chunks, where frame
    k - 1 is read again), as accurate as next-frame colours."""
    t = twenty_steps.truth
    res = scan_to_cloud(twenty_steps.scanset(), CloudSettings(chunk_frames=chunk))
    f, r, source = res.extra["frame"], res.extra["row"], res.extra["colour_source"]
    err = np.abs(res.colors.astype(int) - t["colors"][f, r].astype(int)).max(axis=1)
    prev = source == SOURCE_PREVIOUS
    assert prev.sum() > 0.5 * len(source)
    assert res.stats["counts"]["colour_from_previous_points"] == int(prev.sum())
    assert np.median(err[prev]) <= 6
    if (source == SOURCE_NEXT).any():
        assert np.median(err[source == SOURCE_NEXT]) <= 6


def test_chunking_does_not_change_colours(twenty_steps):
    one = scan_to_cloud(twenty_steps.scanset(), CloudSettings(chunk_frames=20))
    many = scan_to_cloud(twenty_steps.scanset(), CloudSettings(chunk_frames=3))
    np.testing.assert_array_equal(one.extra["colour_source"], many.extra["colour_source"])
    np.testing.assert_array_equal(one.colors, many.colors)


def test_drop_uncoloured(twenty_steps, tmp_path):
    scan = str(twenty_steps.root)
    assert main(["-q", "cloud", scan, "-o", str(tmp_path / "kept.ply"), "--extra"]) == 0
    assert main(["-q", "cloud", scan, "-o", str(tmp_path / "dropped.ply"), "--drop-uncoloured"]) == 0
    kept = json.loads((tmp_path / "kept.summary.json").read_text())
    dropped = json.loads((tmp_path / "dropped.summary.json").read_text())
    n_unc = kept["counts"]["uncoloured_points"]
    assert n_unc == int(np.count_nonzero(read_cloud(tmp_path / "kept.ply").extra["colour_source"] == SOURCE_NONE))
    assert dropped["counts"]["dropped_uncoloured_points"] == dropped["counts"]["uncoloured_points"] == n_unc > 0
    assert dropped["settings"]["drop_uncoloured"] is True
    assert len(read_cloud(tmp_path / "dropped.ply").points) == dropped["points"] == kept["points"] - n_unc


def test_lvlgpu_shift_of_a_coarse_scan_reports_the_standard_shift(coarse, capsys):
    _, scan, _ = coarse
    assert main(["shift", str(scan), "--json"]) == 0
    captured = capsys.readouterr()
    records = json.loads(captured.out)
    expected = 449.0 * math.tan(math.radians(30.0))
    assert len(records) == K and not any(r["reliable"] for r in records)
    assert all(abs(r["dx"] - expected) < 1.0 for r in records)
    assert captured.err.count(WARNING) == 1


class _Recording:
    """A scan set that tells ``on_read(k)`` of every frame it decodes."""

    def __init__(self, scan, on_read):
        self.scan, self.on_read = scan, on_read
        self.config, self.shape = scan.config, scan.shape

    def __len__(self):
        return len(self.scan)

    def angles_rad(self):
        return self.scan.angles_rad()

    def read_frame(self, k):
        self.on_read(k)
        return self.scan.read_frame(k)


def test_part_of_a_turn_reads_no_frame_before_it(twenty_steps):
    """frames=(first, stop) reads frames first..stop only (the bench holds no others)."""
    read = []
    part = scan_to_cloud(_Recording(twenty_steps.scanset(), lambda k: read.append(k)),
                         CloudSettings(chunk_frames=3), frames=(5, 12))
    assert min(read) == 5 and max(read) == 12
    first = part.extra["frame"] == 5
    assert (part.extra["colour_source"][first] != SOURCE_PREVIOUS).all()
    assert (part.extra["colour_source"][~first] == SOURCE_PREVIOUS).any()


@pytest.mark.parametrize("chunk, frames", [(3, None), (20, None), (4, (5, 12))])
def test_every_frame_is_decoded_once_and_none_on_the_main_thread(twenty_steps, chunk, frames):
    """The colour fallback of a piece's first frame takes frame k - 1 from the reader (kept from
    its one decoding), never reading it again after the decode threads are done."""
    import threading

    scan = twenty_steps.scanset()
    read = []
    recording = _Recording(scan, lambda k: read.append((k, threading.current_thread() is threading.main_thread())))
    res = scan_to_cloud(recording, CloudSettings(chunk_frames=chunk), frames=frames)
    first, stop = frames or (0, len(scan))
    assert sorted(k for k, _ in read) == sorted(set(range(first, stop + 1)) if frames else range(len(scan)))
    assert not any(main for _, main in read)
    ref = scan_to_cloud(scan, CloudSettings(chunk_frames=20 if frames is None else chunk), frames=frames)
    np.testing.assert_array_equal(res.colors, ref.colors)
    assert res.stats["counts"]["colour_from_previous_points"] > 0


def test_lvlgpu_run_summary_counts_the_fallback(coarse, capsys):
    root, scan, _ = coarse
    assert main(["run", str(scan), "-o", str(root / "run")]) == 0
    assert capsys.readouterr().err.count(WARNING) == 1
    counts = json.loads((root / "run" / "summary.json").read_text())["cloud_stats"]["counts"]
    assert counts["unsearchable_pairs"] == K and counts["uncoloured_points"] == counts["points"] > 0
