"""Level images (eq. 1-6): an independent plain-Python recomputation, the CLI's files, shuffling,
backends, cell <-> space mapping and bad input."""

from __future__ import annotations

import json
import math
from collections import defaultdict

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lvlgpu.errors import InputError
from lvlgpu.levels import LevelImage, level_image, scatter_mean
from lvlgpu.levels.image import level_frame
from lvlgpu.levels.rotation import rotation_matrix

MAP = {"z": (1, 0), "x": (2, 1), "y": (2, 0)}  # image x, image y per scanning axis
AX = {"x": 0, "y": 1, "z": 2}
KEYS = {"axis", "image_axes", "level_m", "thickness_m", "qd_m", "origin_m", "width_px", "height_px",
        "rotation_deg", "points"}


def box_room(n, *, size=(6.0, 4.0, 3.0), yaw=0.0, tilt=0.0, noise=0.003, seed=0):
    """Points uniform on the six faces of a box, p' = c + R_z(yaw) R_x(tilt) (p - c), noisy."""
    rng = np.random.default_rng(seed)
    size = np.asarray(size, float)
    areas = np.array([size[1] * size[2]] * 2 + [size[0] * size[2]] * 2 + [size[0] * size[1]] * 2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    u = rng.random((n, 3)) * size
    for f in range(6):
        u[face == f, f // 2] = 0.0 if f % 2 == 0 else size[f // 2]
    u += rng.normal(0.0, noise, u.shape)
    colors = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    r = rotation_matrix(yaw, 0.0) @ rotation_matrix(0.0, tilt)  # R_z(yaw) R_x(tilt)
    c = size / 2
    return ((u - c) @ r.T + c).astype(np.float32), colors


def reference(points, colors, axis, level, thickness, qd):
    """Eq. 1-6 in plain Python: a dict group-by over the slab's points."""
    ia, ib = MAP[axis]
    ic = AX[axis]
    slab = [(p[ia], p[ib], p[ic], col) for p, col in zip(points.tolist(), colors.tolist())
            if level - thickness / 2 <= p[ic] < level + thickness / 2]
    ox, oy = min(s[0] for s in slab), min(s[1] for s in slab)
    width = math.floor((max(s[0] for s in slab) - ox) / qd) + 1
    height = math.floor((max(s[1] for s in slab) - oy) / qd) + 1
    cells = defaultdict(list)
    for a, b, c, col in slab:
        cells[(math.floor((b - oy) / qd), math.floor((a - ox) / qd))].append((c, col))
    depth = {k: sum(c for c, _ in v) / len(v) for k, v in cells.items()}
    color = {k: [sum(col[i] for _, col in v) / len(v) for i in range(3)] for k, v in cells.items()}
    return {"origin": (ox, oy), "width": width, "height": height, "depth": depth, "color": color,
            "points": len(slab)}


def assert_matches_reference(depth, color, meta, ref):
    assert (meta["width_px"], meta["height_px"]) == (ref["width"], ref["height"])
    assert meta["points"] == ref["points"]
    assert tuple(meta["origin_m"]) == pytest.approx(ref["origin"], abs=1e-9)
    occ = np.zeros((ref["height"], ref["width"]), bool)
    for (j, i), d in ref["depth"].items():
        occ[j, i] = True
        assert abs(float(depth[j, i]) - d) <= 1e-4
        assert np.all(np.abs(color[j, i, :3].astype(int) - np.array(ref["color"][(j, i)])) <= 1)
    np.testing.assert_array_equal(np.isfinite(depth), occ)
    np.testing.assert_array_equal(color[..., 3] == 255, occ)
    assert np.all(color[~occ] == 0)


@pytest.fixture(scope="module")
def room():
    return box_room(30_000, yaw=12.0, tilt=2.0, seed=3)


@pytest.fixture(scope="module")
def room_ply(room, tmp_path_factory):
    from lvlgpu.io.clouds import write_cloud

    path = tmp_path_factory.mktemp("cloud") / "room.ply"
    write_cloud(path, *room)
    return path


@pytest.mark.parametrize("axis,level", [("z", 1.3), ("x", 3.0), ("y", 2.0)])
def test_cli_files_equal_plain_python_reference(room, room_ply, tmp_path, axis, level):
    from lvlgpu.cli.main import main
    from lvlgpu.io.images import read_float_tiff
    import cv2

    out = tmp_path / "lv"
    assert main(["levels", str(room_ply), "-o", str(out), "--axis", axis, "--at", str(level),
                 "--thickness", "0.6", "--qd", "0.1"]) == 0
    meta = json.loads((out / "level.json").read_text())
    assert set(meta) == KEYS
    assert meta["axis"] == axis and meta["rotation_deg"] == [0.0, 0.0]
    assert meta["image_axes"] == [["y", "x"], ["z", "y"], ["z", "x"]][["z", "x", "y"].index(axis)]
    depth = read_float_tiff(out / "level.tiff")
    assert depth.dtype == np.float32
    color = cv2.cvtColor(cv2.imread(str(out / "color.png"), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGRA2RGBA)
    ref = reference(*room, axis, level, 0.6, 0.1)
    assert ref["points"] > 500
    assert_matches_reference(depth, color, meta, ref)


def test_hand_checked_tiny_cloud():
    pts = np.array([[0.0, 0.0, 1.0], [0.05, 0.0, 1.1], [0.26, 0.11, 1.2], [0.0, 0.0, 5.0]])
    cols = np.array([[10, 20, 30], [20, 30, 40], [200, 0, 0], [1, 1, 1]], np.uint8)
    im = level_image(pts, cols, axis="z", level_m=1.1, thickness_m=0.4, qd_m=0.1)
    # image x = y coordinate: 0..0.11 -> 2 columns; image y = x coordinate: 0..0.26 -> 3 rows
    assert (im.height_px, im.width_px) == (3, 2) and im.points == 3
    assert im.depth[0, 0] == pytest.approx(1.05) and im.count[0, 0] == 2
    assert im.depth[2, 1] == pytest.approx(1.2)
    assert tuple(im.color[0, 0]) == (15, 25, 35, 255)
    assert np.isnan(im.depth[1, 0]) and im.color[1, 0, 3] == 0


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), axis=st.sampled_from(["x", "y", "z"]))
def test_shuffling_points_changes_nothing(room, seed, axis):
    pts, cols = room[0][:5000], room[1][:5000]
    level = {"x": 3.0, "y": 2.0, "z": 1.5}[axis]
    a = level_image(pts, cols, axis=axis, level_m=level, thickness_m=0.8, qd_m=0.07)
    perm = np.random.default_rng(seed).permutation(len(pts))
    b = level_image(pts[perm], cols[perm], axis=axis, level_m=level, thickness_m=0.8, qd_m=0.07)
    assert a.origin_m == b.origin_m and a.points == b.points
    np.testing.assert_array_equal(a.count, b.count)
    np.testing.assert_array_equal(a.color, b.color)
    np.testing.assert_allclose(a.depth, b.depth, atol=1e-6, equal_nan=True)


@pytest.mark.parametrize("backend", ["torch", "jax"])
def test_backends_give_the_numpy_level_image(room, backend):
    pytest.importorskip(backend)
    for axis, level in (("z", 1.0), ("x", 3.0)):
        a = level_image(*room, axis=axis, level_m=level, thickness_m=0.5, qd_m=0.05, rotation_deg=(-12.0, -2.0))
        b = level_image(*room, axis=axis, level_m=level, thickness_m=0.5, qd_m=0.05, rotation_deg=(-12.0, -2.0),
                        backend=backend)
        assert a.origin_m == pytest.approx(b.origin_m, abs=1e-9) and a.points == b.points
        np.testing.assert_array_equal(a.count, b.count)
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_allclose(a.depth, b.depth, rtol=1e-6, atol=1e-6, equal_nan=True)


def test_scatter_mean_equals_bincount_one_liners_and_packs_exactly():
    rng = np.random.default_rng(0)
    n, size = 200_000, 50  # about 4000 points per cell: the colour packing must use 2+ passes
    idx = rng.integers(0, size, n)
    d = rng.random(n)
    cols = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    got = scatter_mean(idx, d, cols, size=size)
    cnt = np.bincount(idx, minlength=size)
    np.testing.assert_array_equal(got.count, cnt)
    np.testing.assert_allclose(got.depth, np.bincount(idx, d, size) / cnt, rtol=1e-12)
    for c in range(3):
        np.testing.assert_array_equal(np.rint(got.color[:, c] * cnt),
                                      np.bincount(idx, cols[:, c].astype(np.int64), size))
    few = scatter_mean(idx[:400], d[:400], cols[:400], size=size)  # one packed pass
    ok = few.count > 0
    np.testing.assert_allclose((few.color[:, 1] * few.count)[ok], np.bincount(idx[:400], cols[:400, 1], size)[ok])


def test_cells_map_to_space_and_back(room):
    rot = (-12.0, -2.0)
    im = level_image(*room, axis="y", level_m=2.0, thickness_m=0.5, qd_m=0.05, rotation_deg=rot)
    rows, cols = np.nonzero(im.occupancy)
    centres = im.cell_to_space(cols, rows)
    back_c, back_r = im.space_to_cell(centres)
    np.testing.assert_array_equal(back_c, cols)
    np.testing.assert_array_equal(back_r, rows)
    q = centres @ rotation_matrix(*rot).T  # levelled: scanning coordinate is the cell's depth
    np.testing.assert_allclose(q[:, 1], im.depth[rows, cols], atol=1e-6)
    corner = im.cell_corner_to_space([0.0], [0.0])[0] @ rotation_matrix(*rot).T
    # scanning axis y: image x is z, image y is x
    assert corner == pytest.approx([im.origin_m[1], im.level_m, im.origin_m[0]], abs=1e-9)


def test_save_and_load_round_trip(room, tmp_path):
    im = level_image(*room, axis="z", level_m=1.5, thickness_m=0.5, qd_m=0.1, rotation_deg=(3.0, 1.0))
    from lvlgpu.io.level_images import read_level_image, write_level_image

    write_level_image(tmp_path / "lv", im)
    back = read_level_image(tmp_path / "lv")
    assert back.to_json() == im.to_json()
    np.testing.assert_array_equal(back.color, im.color)
    np.testing.assert_array_equal(back.occupancy, im.occupancy)
    np.testing.assert_allclose(back.depth, im.depth, equal_nan=True)


@pytest.mark.parametrize("kwargs,key", [({"axis": "w"}, "axis"), ({"qd_m": 0.0}, "qd_m"),
                                         ({"thickness_m": -1}, "thickness_m"),
                                         ({"rotation_deg": (1.0,)}, "rotation_deg")])
def test_bad_arguments_name_the_argument(room, kwargs, key):
    args = dict(axis="z", level_m=1.0, thickness_m=0.5, qd_m=0.1) | kwargs
    with pytest.raises(InputError) as err:
        level_image(*room, **args)
    assert err.value.key == key


def test_cli_bad_input_exits_2_and_keeps_earlier_output(room_ply, tmp_path, capsys):
    from lvlgpu.cli.main import main

    out = tmp_path / "lv"
    assert main(["levels", str(room_ply), "-o", str(out), "--axis", "z", "--at", "1", "--thickness", "0.5",
                 "--qd", "0.1"]) == 0
    before = (out / "level.json").read_text()
    capsys.readouterr()
    for argv, word in ((["--at", "99"], "--at"), (["--qd", "-1"], "--qd")):
        base = {"--at": "1", "--qd": "0.1"} | dict([argv])
        assert main(["levels", str(room_ply), "-o", str(out), "--axis", "z", "--thickness", "0.5",
                     "--at", base["--at"], "--qd", base["--qd"]]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0]
        assert (out / "level.json").read_text() == before
    assert main(["levels", str(tmp_path / "missing.ply"), "-o", str(tmp_path / "x"), "--axis", "z",
                 "--at", "1", "--thickness", "0.5", "--qd", "0.1"]) == 2
    assert not (tmp_path / "x").exists()


def bincount_oracle(points, colors, axis, level, thickness, qd):
    """The plain script a user would write: whole-slab float64 columns, one np.bincount each."""
    ia, ib = MAP[axis]
    c = points[:, AX[axis]].astype(np.float64)
    sel = (c >= level - thickness / 2) & (c < level + thickness / 2)
    a, b, c = points[sel, ia].astype(np.float64), points[sel, ib].astype(np.float64), c[sel]
    ok = np.isfinite(a) & np.isfinite(b)
    a, b, c, cols = a[ok], b[ok], c[ok], colors[sel][ok]
    ox, oy = a.min(), b.min()
    w, h = int(np.floor((a.max() - ox) / qd)) + 1, int(np.floor((b.max() - oy) / qd)) + 1
    idx = np.floor((b - oy) / qd).astype(np.int64) * w + np.floor((a - ox) / qd).astype(np.int64)
    cnt = np.bincount(idx, minlength=w * h)
    # the contract's exact depth sums: fixed point, 2**-bits = 2**-21 of the half thickness
    bits = 21 - int(np.ceil(np.log2(thickness / 2)))
    q = np.round((c - level) * 2.0 ** bits)
    assert np.abs(q).max() <= 2 ** 21
    with np.errstate(invalid="ignore", divide="ignore"):
        plain = np.bincount(idx, c, w * h) / cnt
        exact = level + (np.bincount(idx, q, w * h) / cnt) * 2.0 ** -bits
        # the fixed point is a rounding of each point's depth far below a float32 depth's step
        np.testing.assert_allclose(exact, plain, rtol=0, atol=thickness * 2.0 ** -21)
        depth = exact.astype(np.float32).reshape(h, w)
        rgb = np.stack([np.rint(np.bincount(idx, cols[:, k], w * h) / cnt) for k in range(3)], axis=1)
    color = np.zeros((h, w, 4), np.uint8)
    color[..., :3] = np.nan_to_num(rgb).reshape(h, w, 3)
    color[..., 3] = np.where(cnt.reshape(h, w) > 0, 255, 0)
    return depth, color, (ox, oy), len(c)


@pytest.mark.parametrize("axis,level,thickness", [("z", 1.5, 3.4), ("z", 0.0, 0.1), ("x", 3.0, 6.2),
                                                  ("y", 4.0, 0.3)])
def test_chunked_level_image_is_bit_identical_to_one_bincount(tmp_path, monkeypatch, axis, level, thickness):
    """A binary PLY read as strided views, cut in many small chunks on three threads: the images
    equal the whole-slab np.bincount oracle bit for bit (exact fixed-point depth sums)."""
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.ply import read_ply_views
    from lvlgpu.levels import chunked

    points, colors = box_room(60_000, seed=3)
    points[::997, 1] = np.nan  # non-finite points are in no cell
    write_cloud(tmp_path / "c.ply", points, colors)
    views = read_ply_views(tmp_path / "c.ply")
    assert not views.points.flags.c_contiguous
    monkeypatch.setattr(chunked, "CHUNK_POINTS", 4096)
    depth, color, origin, n = bincount_oracle(points, colors, axis, level, thickness, 0.05)
    for threads in (1, 3):
        img = chunked.level_image_chunked(views.points, views.colors, axis=axis, level_m=level,
                                          thickness_m=thickness, qd_m=0.05, frame=level_frame(),
                                          threads=threads)
        assert img.points == n and img.origin_m == origin
        np.testing.assert_array_equal(img.depth, depth)
        np.testing.assert_array_equal(img.color, color)


def test_chunked_rotated_level_equals_the_whole_array_path(monkeypatch):
    """With R(h, v), chunks give the images of the whole-array path (LevelledCloud, one scatter-mean)."""
    from lvlgpu.levels import LevelledCloud, chunked

    points, colors = box_room(40_000, yaw=7.0, tilt=2.0, seed=5)
    monkeypatch.setattr(chunked, "CHUNK_POINTS", 3000)
    kw = dict(axis="x", level_m=6.0, thickness_m=0.2, qd_m=0.05)
    got = level_image(points, colors, rotation_deg=(-7.0, -2.0), **kw)
    want = LevelledCloud(points, colors, rotation_deg=(-7.0, -2.0)).image(**kw)
    assert got.points == want.points > 1000 and got.origin_m == want.origin_m
    np.testing.assert_array_equal(got.depth, want.depth)
    np.testing.assert_array_equal(got.color, want.color)
    np.testing.assert_array_equal(got.count, want.count)
