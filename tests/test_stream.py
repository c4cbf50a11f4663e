"""Out-of-core planes and levels (issue 25): chunk readers, bit-identity with the in-memory path,
a Dask LocalCluster giving the same planes.json, bounded memory, truncated files."""

from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest

from lvlgpu.config import LevelSettings
from lvlgpu.errors import InputError
from lvlgpu.io.chunks import ArrayCloud, iter_cloud_chunks, open_cloud
from lvlgpu.io.clouds import read_cloud, write_cloud
from lvlgpu.planes.extract import extract_planes
from lvlgpu.planes.stream import extract_planes_file, level_image_file


@pytest.fixture(scope="module")
def moved_room(tmp_path_factory):
    """The simulator's box room, turned and moved far from the origin, with a few NaN rows, as a
    binary PLY (float32 x y z, uchar colours)."""
    from lvlgpu.sim import sample_room_cloud
    from lvlgpu.sim.atlanta import rigid_move

    move = rigid_move((0.3, -0.5, 0.8), 37.0, (12.0, -3.0, 1.5))
    pts, cols, truth = sample_room_cloud(240_000, noise_m=0.003, seed=11, move=move)
    pts = pts.astype(np.float32)
    pts[::7919] = np.nan
    path = tmp_path_factory.mktemp("stream") / "room.ply"
    write_cloud(path, pts, cols)
    return path, truth


def _chunks_concat(path, **kw):
    chunks = list(iter_cloud_chunks(path, **kw))
    pts = np.concatenate([c.points for c in chunks])
    cols = None if chunks[0].colors is None else np.concatenate([c.colors for c in chunks])
    return chunks, pts, cols


@pytest.mark.parametrize("suffix,kw", [(".ply", {}), (".ply", {"binary": False}), (".pcd", {}),
                                       (".pcd", {"compressed": True}), (".npy", {}), (".xyz", {})])
def test_chunks_concatenate_to_read_cloud(tmp_path, suffix, kw):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(5000, 3)).astype(np.float32)
    pts[[3, 1999, 4321]] = np.nan
    cols = rng.integers(0, 256, (5000, 3), dtype=np.uint8)
    path = tmp_path / f"c{suffix}"
    write_cloud(path, pts, cols, **kw)
    want = read_cloud(path)
    chunks, got_p, got_c = _chunks_concat(path, chunk_points=777)
    assert got_p.dtype == want.points.dtype
    np.testing.assert_array_equal(got_p, want.points)
    np.testing.assert_array_equal(got_c, want.colors)
    assert sum(c.skipped_nonfinite for c in chunks) == want.skipped_nonfinite
    if suffix in (".ply", ".pcd") and not kw:
        assert open_cloud(path).layout == "records"  # read through the memory map
        assert sum(c.rows for c in chunks) == 5000 and chunks[1].start == 777


def test_chunks_of_a_row_range_and_big_endian(tmp_path):
    """Rows [start, stop) of a big-endian PLY (what one Dask worker reads) are those rows of the cloud."""
    from lvlgpu.io.ply import write_ply

    rng = np.random.default_rng(2)
    rec = np.zeros(3000, [("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for c in "xyz":
        rec[c] = rng.normal(size=3000)
    path = tmp_path / "be.ply"
    # write_ply writes little-endian: build the big-endian file by hand from its header
    write_ply(path, rec)
    text = path.read_bytes()
    head, body = text.split(b"end_header\n", 1)
    path.write_bytes(head.replace(b"binary_little_endian", b"binary_big_endian") + b"end_header\n"
                     + rec.astype(rec.dtype.newbyteorder(">")).tobytes())
    want = read_cloud(path)
    _, got, _ = _chunks_concat(path, chunk_points=256, start=1000, stop=2100)
    np.testing.assert_array_equal(got, want.points[1000:2100])


def test_las_chunks_concatenate_to_read_cloud(tmp_path):
    pytest.importorskip("laspy")
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, (4000, 3))
    cols = rng.integers(0, 256, (4000, 3), dtype=np.uint8)
    path = tmp_path / "c.las"
    write_cloud(path, pts, cols)
    want = read_cloud(path)
    _, got_p, got_c = _chunks_concat(path, chunk_points=999)
    np.testing.assert_array_equal(got_p, want.points)
    np.testing.assert_array_equal(got_c, want.colors)
    _, part, _ = _chunks_concat(path, chunk_points=500, start=1500, stop=3001)
    np.testing.assert_array_equal(part, want.points[1500:3001])


def test_truncated_body_names_the_byte_offset(tmp_path, capsys):
    from lvlgpu.cli.main import main

    pts = np.random.default_rng(4).normal(size=(20_000, 3)).astype(np.float32)
    path = tmp_path / "t.ply"
    write_cloud(path, pts)
    raw = path.read_bytes()
    path.write_bytes(raw[:len(raw) - 12_345])  # ends inside a chunk of records
    with pytest.raises(InputError, match=rf"ends at byte {len(raw) - 12_345}"):
        list(iter_cloud_chunks(path, chunk_points=4096))
    out = tmp_path / "out"
    assert main(["planes", str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and f"byte {len(raw) - 12_345}" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def _same(a, b):
    assert json.dumps(a.to_json()) == json.dumps(b.to_json())
    for pa, pb in zip(a.planes, b.planes):
        np.testing.assert_array_equal(pa.level.depth, pb.level.depth)
        np.testing.assert_array_equal(pa.level.color, pb.level.color)
        np.testing.assert_array_equal(pa.level.count, pb.level.count)
        np.testing.assert_array_equal(pa.vertices_m, pb.vertices_m)


@pytest.fixture(scope="module")
def in_memory(moved_room):
    path, truth = moved_room
    cloud = read_cloud(path)
    return extract_planes(cloud.points, cloud.colors, settings=LevelSettings()), truth


def test_streamed_planes_are_bit_identical_to_in_memory(moved_room, in_memory):
    """Many chunks, images and cell moments accumulated in several passes:
    planes.json, every level image and every mesh vertex equal the in-memory run's bits."""
    path, _ = moved_room
    want, truth = in_memory
    got, sample = extract_planes_file(path, chunk_points=30_000, image_cells=20_000)
    _same(want, got)
    assert got.timings_s["passes"] > 6  # the small budgets did split the passes
    assert sample.skipped_nonfinite == 31 and len(sample.points) == 200_000
    # and both are right: every true plane over 1 m^2 found (the oracle is the simulator's truth)
    from test_planes import _match, assert_true_planes_found

    big = [t for t in truth["planes"] if t["area_m2"] > 1.0]
    assert len(big) == 7
    assert_true_planes_found(got.records, big, lambda t: _match(got.records, t))


def test_arrays_stream_like_a_file(in_memory, moved_room):
    path, _ = moved_room
    cloud = read_cloud(path)
    got, _ = extract_planes_file(ArrayCloud(cloud.points, cloud.colors), chunk_points=50_000)
    _same(in_memory[0], got)


@pytest.mark.parametrize("kw", [dict(axis="z", thickness_m=0.08, qd_m=0.05),
                                dict(axis="x", thickness_m=0.5, qd_m=0.1, rotation_deg=(-20.0, 1.5))])
def test_streamed_level_image_is_bit_identical(moved_room, kw):
    from lvlgpu.levels import level_image, rotation_matrix

    path, _ = moved_room
    cloud = read_cloud(path)
    q = cloud.points.astype(np.float64) @ rotation_matrix(*kw.get("rotation_deg", (0.0, 0.0))).T
    level = float(np.nanmedian(q[:, "xyz".index(kw["axis"])]))  # a slab through the middle of the room
    want = level_image(cloud.points, cloud.colors, level_m=level, **kw)
    got = level_image_file(path, chunk_points=12_345, level_m=level, **kw)
    assert got.points == want.points > 1000 and got.origin_m == want.origin_m
    np.testing.assert_array_equal(got.depth, want.depth)
    np.testing.assert_array_equal(got.color, want.color)
    np.testing.assert_array_equal(got.count, want.count)


@pytest.mark.slow
def test_streaming_memory_does_not_grow_with_the_cloud(tmp_path):
    """Python-level allocations (numpy's are traced) while streaming: the same room at 4x the points
    peaks at about the same memory (the frame search's fixed subsample, a chunk, the level images,
    the cell moments of the plane slabs), while the cloud's own arrays grow 4x."""
    from lvlgpu.sim import sample_room_cloud

    peaks = []
    for n in (250_000, 1_000_000):
        pts, cols, _ = sample_room_cloud(n, yaw_deg=12.0, tilt_deg=1.0, noise_m=0.003, seed=5)
        path = tmp_path / f"c{n}.ply"
        write_cloud(path, pts, cols)
        del pts, cols
        tracemalloc.start()
        try:
            result, _ = extract_planes_file(path, chunk_points=65_536)
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
        assert len(result.planes) >= 6
    assert peaks[1] < 1.2 * peaks[0] + 4e6, [p / 1e6 for p in peaks]


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_planes_json(moved_room, tmp_path):
    """`lvlgpu planes --scheduler` on a 2-worker LocalCluster writes the planes.json of the local run
    byte for byte (the row ranges' partial sums are exact, so the cluster's reduction order does
    not matter)."""
    distributed = pytest.importorskip("distributed")
    from lvlgpu.cli.main import main

    path, _ = moved_room
    assert main(["planes", str(path), "-o", str(tmp_path / "local"), "--no-report", "--no-preview",
                 "--chunk-points", "40000"]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        assert main(["planes", str(path), "-o", str(tmp_path / "dask"), "--no-report", "--no-preview",
                     "--chunk-points", "40000", "--scheduler", cluster.scheduler_address]) == 0
        assert main(["levels", str(path), "-o", str(tmp_path / "lv-dask"), "--axis", "z", "--at", "3.9",
                     "--thickness", "0.1", "--qd", "0.05", "--scheduler", cluster.scheduler_address]) == 0
    assert main(["levels", str(path), "-o", str(tmp_path / "lv"), "--axis", "z", "--at", "3.9",
                 "--thickness", "0.1", "--qd", "0.05"]) == 0
    local = (tmp_path / "local" / "planes.json").read_bytes()
    assert local == (tmp_path / "dask" / "planes.json").read_bytes()
    assert len(json.loads(local)["planes"]) >= 6
    for name in ("level.json", "level.tiff", "color.png"):
        assert (tmp_path / "lv" / name).read_bytes() == (tmp_path / "lv-dask" / name).read_bytes()


def test_streamed_on_torch_equals_numpy_in_memory(moved_room, in_memory):
    """The chunks' scatter-adds on torch (index_add_) give the numpy run's bits: every sum is exact."""
    pytest.importorskip("torch")
    path, _ = moved_room
    got, _ = extract_planes_file(path, chunk_points=100_000, settings=LevelSettings(backend="torch"))
    _same(in_memory[0], got)


def test_docs_streaming_example_runs_as_written(moved_room, tmp_path, monkeypatch, capsys):
    """docs/python.md's out-of-core example, on the moved room copied to room.ply."""
    import re
    import shutil
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "python.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "find_planes_file" in b)
    shutil.copy(moved_room[0], tmp_path / "room.ply")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "docs/python.md", "exec"), {"__name__": "__main__"})  # noqa: S102
    out = capsys.readouterr().out
    assert out.strip() == "239969 points, 7 planes", out  # 31 NaN rows dropped
