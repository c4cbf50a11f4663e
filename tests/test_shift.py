"""Inter-frame shift: OpenCV reference, real photographs with known shifts, textureless pairs."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from lvlgpu.errors import InputError
from lvlgpu.rangefinder.shift import (estimate_shifts, match_geometry, match_surfaces, shift_grey,
                                      standard_shift)


@pytest.fixture(scope="module")
def photo(real_data):
    from lvlgpu.io.images import read_image_rgb

    return shift_grey(read_image_rgb(real_data / "openpano" / "apartment-03.jpg"))[0]


def _crops(grey, xs, *, y=40, h=300, w=400):
    return np.stack([grey[y:y + h, x:x + w] for x in xs])


def test_ncc_surface_equals_opencv(photo):
    frames = _crops(photo, [150, 128])
    g = match_geometry(frames.shape[1:], expected_dx=20.0)
    wy, wx, wh, ww = g.window
    t = frames[0, g.ty:g.ty + g.th, g.tx:g.tx + g.tw]
    s = frames[1, wy:wy + wh, wx:wx + ww]
    ref = cv2.matchTemplate(s, t, cv2.TM_CCOEFF_NORMED)
    got = match_surfaces(t[None], s[None], method="ncc")[0]
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_sad_and_corr_surfaces_against_direct_sums(photo):
    frames = _crops(photo, [150, 140], h=60, w=80)
    t = frames[0, 10:40, 20:50]
    s = frames[1, 6:44, 12:58]
    sad = match_surfaces(t[None], s[None], method="sad")[0]
    corr = match_surfaces(t[None], s[None], method="corr")[0]
    for oy, ox in [(0, 0), (4, 8), (8, 16)]:
        win = s[oy:oy + 30, ox:ox + 30]
        assert sad[oy, ox] == pytest.approx(-np.mean(np.abs(win - t)), rel=1e-5)
        assert corr[oy, ox] == pytest.approx(np.mean(win * t), rel=1e-4)


@pytest.mark.parametrize("method", ["ncc", "sad", "corr"])
def test_known_integer_shifts_on_real_photo(photo, method):
    shifts = [20, 23, 17, 25, 21]
    xs = [180]
    for s in shifts:
        xs.append(xs[-1] - s)  # the scene moves towards +u from one frame to the next
    res = estimate_shifts(_crops(photo, xs), expected_dx=21.0, method=method, cyclic=False)
    assert res.reliable.all()
    np.testing.assert_allclose(res.dx, shifts, atol=0.5 if method == "corr" else 0.1)
    np.testing.assert_allclose(res.dy, 0.0, atol=0.1)


def test_subpixel_shift_on_real_photo(photo):
    h, w = photo.shape
    for true in (20.3, 21.7, 19.5):
        moved = cv2.warpAffine(photo, np.float32([[1, 0, true], [0, 1, 0]]), (w, h),
                               flags=cv2.INTER_CUBIC)
        frames = np.stack([photo[40:340, 100:500], moved[40:340, 100:500]])
        res = estimate_shifts(frames, expected_dx=21.0, cyclic=False)
        assert res.reliable[0]
        assert abs(res.dx[0] - true) <= 0.5


@settings(max_examples=15, deadline=None)
@given(dx=st.integers(min_value=12, max_value=30), dy=st.integers(min_value=-3, max_value=3))
def test_injected_shift_is_recovered(photo, dx, dy):
    frames = np.stack([photo[50:350, 150:550], photo[50 - dy:350 - dy, 150 - dx:550 - dx]])
    res = estimate_shifts(frames, expected_dx=21.0, cyclic=False, search_y=5)
    assert res.reliable[0]
    assert abs(res.dx[0] - dx) < 0.1 and abs(res.dy[0] - dy) < 0.1


def test_textureless_pair_is_unreliable():
    rng = np.random.default_rng(0)
    flat = 128 + rng.normal(0, 1.5, (2, 300, 400)).astype(np.float32)
    res = estimate_shifts(flat, expected_dx=20.0, cyclic=False)
    assert not res.reliable[0]
    assert res.dx[0] == 20.0 and res.dy[0] == 0.0


def test_cyclic_pairs_last_with_first(photo):
    xs = [160, 140, 120]
    frames = _crops(photo, xs)
    res = estimate_shifts(frames, expected_dx=20.0, cyclic=True, search_x=50)
    assert len(res) == 3
    np.testing.assert_allclose(res.dx[:2], 20.0, atol=0.1)
    # the wrap pair (crop at 120 back to 160) is 40 px the other way, outside the +-50 px window
    # around +20 only at its far edge: it must not be trusted, and falls back to the standard shift
    assert not res.reliable[2]
    assert res.dx[2] == pytest.approx(20.0)


def test_standard_shift():
    assert standard_shift(909.0909, 180) == pytest.approx(31.746, abs=1e-3)


def test_bad_arguments():
    with pytest.raises(InputError, match="--shift"):
        estimate_shifts(np.zeros((2, 50, 50), np.float32), expected_dx=5.0, method="fft")
    with pytest.raises(InputError, match="frames"):
        estimate_shifts(np.zeros((1, 50, 50), np.float32), expected_dx=5.0)
    with pytest.raises(InputError, match="expected_dx"):
        estimate_shifts(np.zeros((2, 20, 20), np.float32), expected_dx=40.0)


@pytest.mark.parametrize("name", ["torch", "jax"])
def test_backend_parity(photo, name):
    from lvlgpu.backend import available_backends, get_backend

    if name not in available_backends():
        pytest.skip(f"{name} not installed")
    be = get_backend(name)
    frames = _crops(photo, [180, 160, 137])
    ref = estimate_shifts(frames, expected_dx=21.0, cyclic=False)
    got = estimate_shifts(be.asarray(frames), expected_dx=21.0, cyclic=False, to_numpy=be.to_numpy)
    np.testing.assert_allclose(got.dx, ref.dx, atol=1e-3)
    np.testing.assert_array_equal(got.reliable, ref.reliable)


def test_simulator_shifts_and_plain_wall(small_scan):
    from lvlgpu.io.scanset import ScanSet

    scan = ScanSet(small_scan.root)
    t = small_scan.truth
    grey = shift_grey(np.stack(list(scan.frames())), laser_color="green")
    expected = standard_shift(scan.config.camera.f_px, len(scan))
    res = estimate_shifts(grey, expected_dx=expected, f_px=scan.config.camera.f_px)
    plain = t["plain_wall_pair"]
    assert plain.any()
    assert not res.reliable[plain].any()  # the plain wall falls back to the standard shift
    np.testing.assert_allclose(res.dx[plain], expected)
    assert res.reliable[~plain].mean() > 0.5
    assert np.median(np.abs(res.dx - t["shift_px"])[res.reliable]) < 0.2


def test_cli_shift_json(small_scan, capsys):
    from lvlgpu.cli.main import main

    assert main(["shift", str(small_scan.root), "--json"]) == 0
    records = json.loads(capsys.readouterr().out)
    assert len(records) == len(small_scan.truth["angles_rad"])
    assert records[-1]["pair"] == [len(records) - 1, 0]
    assert set(records[0]) == {"pair", "dx", "dy", "score", "reliable"}


# -- coarse-to-fine ------------------------------------------------------------------------------

def test_coarse_factor_follows_the_template_width():
    from lvlgpu.rangefinder.shift import coarse_factor

    assert coarse_factor(match_geometry((486, 648), expected_dx=31.7)) == 2  # the test scanner
    assert coarse_factor(match_geometry((1942, 2590), expected_dx=34.0)) == 8  # the paper's
    assert coarse_factor(match_geometry((300, 400), expected_dx=21.0)) == 1  # 200 px template
    # a search too narrow for the coarse surface to have an interior peak keeps a lower factor
    assert coarse_factor(match_geometry((1942, 2590), expected_dx=34.0, search_x=8)) == 4
    # no vertical search: a single full-resolution level (the refinement searches +-2 rows)
    assert coarse_factor(match_geometry((1942, 2590), expected_dx=34.0, search_y=0)) == 1


@pytest.mark.parametrize("coarse", [2, 3])
def test_coarse_to_fine_recovers_known_shifts(photo, coarse):
    shifts = [20, 23, 17, 25, 21]
    xs = [180]
    for s in shifts:
        xs.append(xs[-1] - s)
    frames = _crops(photo, xs)
    res = estimate_shifts(frames, expected_dx=21.0, cyclic=False, coarse=coarse)
    single = estimate_shifts(frames, expected_dx=21.0, cyclic=False, coarse=1)
    assert res.reliable.all()
    np.testing.assert_allclose(res.dx, shifts, atol=0.1)
    np.testing.assert_allclose(res.dy, 0.0, atol=0.1)
    np.testing.assert_allclose(res.dx, single.dx, atol=0.1)


@pytest.mark.parametrize("coarse", [2, 3])
def test_coarse_to_fine_subpixel(photo, coarse):
    h, w = photo.shape
    for true in (20.3, 21.7, 19.5):
        moved = cv2.warpAffine(photo, np.float32([[1, 0, true], [0, 1, 0]]), (w, h), flags=cv2.INTER_CUBIC)
        frames = np.stack([photo[40:340, 100:500], moved[40:340, 100:500]])
        res = estimate_shifts(frames, expected_dx=21.0, cyclic=False, coarse=coarse)
        assert res.reliable[0]
        assert abs(res.dx[0] - true) <= 0.15  # the refinement is at full resolution


def test_coarse_to_fine_textureless_pair_is_unreliable():
    rng = np.random.default_rng(0)
    flat = 128 + rng.normal(0, 1.5, (2, 300, 400)).astype(np.float32)
    res = estimate_shifts(flat, expected_dx=20.0, cyclic=False, coarse=2)
    assert not res.reliable[0]
    assert res.dx[0] == 20.0 and res.dy[0] == 0.0


def test_refinement_searches_again_around_an_edge_peak(photo, monkeypatch):
    """A coarse estimate more than 2 px off puts the fine peak on the 5 x 5 surface's edge: a
    second search centred there still finds the full-resolution shift."""
    from lvlgpu.rangefinder import shift as S

    frames = _crops(photo, [180, 157])  # true shift 23 px
    ref = estimate_shifts(frames, expected_dx=21.0, cyclic=False, coarse=2)
    real = S._refine

    def off_by_three(*a, coarse_ox, **kw):
        return real(*a, coarse_ox=coarse_ox + 3.0, **kw)

    monkeypatch.setattr(S, "_refine", off_by_three)
    got = estimate_shifts(frames, expected_dx=21.0, cyclic=False, coarse=2)
    assert ref.reliable[0] and got.reliable[0]
    assert abs(ref.dx[0] - 23.0) <= 0.1
    assert got.dx[0] == pytest.approx(ref.dx[0], abs=1e-9)


def test_plain_fine_block_keeps_the_coarse_estimate(photo):
    from lvlgpu.rangefinder.shift import fine_block

    frames = _crops(photo, [40, 18], y=10, h=380, w=560).copy()  # true shift 22 px
    g = match_geometry(frames.shape[1:], expected_dx=21.0)
    by, bx, bh, bw = fine_block(g)
    # flatten the template's central block in frame a and the same scene part in frame b
    frames[0, g.ty + by:g.ty + by + bh, g.tx + bx:g.tx + bx + bw] = 128.0
    frames[1, g.ty + by:g.ty + by + bh, g.tx + bx + 22:g.tx + bx + bw + 22] = 128.0
    res = estimate_shifts(frames, expected_dx=21.0, cyclic=False, coarse=2)
    assert res.reliable[0]
    assert abs(res.dx[0] - 22.0) <= 0.5  # the coarse level's estimate (2 x its parabola peak)


def test_coarse_factor_must_fit():
    frames = np.zeros((2, 300, 400), np.float32)
    with pytest.raises(InputError, match="coarse"):
        estimate_shifts(frames, expected_dx=21.0, coarse=0)
    with pytest.raises(InputError, match="coarse"):
        estimate_shifts(frames, expected_dx=21.0, coarse=20)
    with pytest.raises(InputError, match="coarse"):
        estimate_shifts(frames, expected_dx=21.0, coarse=2, search_y=0)


def test_block_mean_is_the_mean_of_blocks():
    from lvlgpu.rangefinder.shift import block_mean

    a = np.arange(2 * 7 * 9, dtype=np.float32).reshape(2, 7, 9)
    got = block_mean(a, 3)
    ref = a[:, :6, :9].reshape(2, 2, 3, 3, 3).mean(axis=(2, 4))
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    np.testing.assert_allclose(block_mean(a, 3, only=[1, 0]), ref[[1, 0]], rtol=1e-6)


@pytest.mark.parametrize("name", ["torch", "jax"])
def test_coarse_to_fine_backend_parity(photo, name):
    from lvlgpu.backend import available_backends, get_backend

    if name not in available_backends():
        pytest.skip(f"{name} not installed")
    be = get_backend(name)
    frames = _crops(photo, [180, 160, 137, 115])
    kw = dict(expected_dx=21.0, cyclic=True, search_x=30, coarse=2, f_px=500.0)
    ref = estimate_shifts(frames, **kw)
    got = estimate_shifts(be.asarray(frames), to_numpy=be.to_numpy, **kw)
    np.testing.assert_array_equal(got.reliable, ref.reliable)
    np.testing.assert_allclose(got.dx, ref.dx, atol=1e-3)
    np.testing.assert_allclose(got.psr, ref.psr, rtol=1e-3)
    np.testing.assert_allclose(block_mean_of(be, frames), block_mean_of(None, frames), rtol=1e-5)


def block_mean_of(be, frames):
    from lvlgpu.rangefinder.shift import block_mean

    if be is None:
        return block_mean(frames, 4)
    return be.to_numpy(block_mean(be.asarray(frames), 4))


def test_cli_shift_coarse_flag(real_data, capsys, tmp_path):
    """`lvlgpu shift --coarse 1` is the paper's single full-resolution search; both agree on a
    real photograph cut into frames 22 px apart, and a factor that does not fit exits 2."""
    from lvlgpu.cli.main import main
    from lvlgpu.io.images import encode_image, read_image_rgb

    rgb = read_image_rgb(real_data / "openpano" / "apartment-03.jpg")
    paths = []
    for i, x in enumerate((180, 158)):
        p = tmp_path / f"{i}.png"
        p.write_bytes(encode_image(np.ascontiguousarray(rgb[10:390, x:x + 400])))
        paths.append(str(p))
    got = {}
    for c in ("1", "2"):
        assert main(["shift", *paths, "--json", "--expected", "21", "--coarse", c]) == 0
        got[c] = json.loads(capsys.readouterr().out)[0]
    assert got["1"]["reliable"] and got["2"]["reliable"]
    assert abs(got["1"]["dx"] - 22.0) <= 0.1 and abs(got["2"]["dx"] - 22.0) <= 0.1
    assert main(["shift", *paths, "--expected", "21", "--coarse", "40"]) == 2
    assert "coarse" in capsys.readouterr().err


def _crop_walk(rgb, rng, *, n=25, width=330):
    """Crops of one photo, each ``width`` px wide, at columns moving 5-48 px either way between
    crops: a point at column c of crop i is at c + (x_i - x_{i+1}) in crop i + 1."""
    xs = [int(rng.integers(0, rgb.shape[1] - width + 1))]
    while len(xs) < n:
        d = int(rng.integers(5, 49)) * int(rng.choice([-1, 1]))
        if 0 <= xs[-1] - d <= rgb.shape[1] - width:
            xs.append(xs[-1] - d)
    return [np.ascontiguousarray(rgb[10:390, x:x + width]) for x in xs], -np.diff(xs)


def test_cli_shift_of_images_needs_no_expected_shift(real_data, tmp_path, capsys):
    """Crops of the three openpano photos (MIT, ppwwyyxx/OpenPano; see the data README), 330 px
    wide, moved 5-48 px either way: `lvlgpu shift IMAGE...` with no flags searches every shift
    up to W/2 both ways and finds them (the old default, 5 % of the width +- half, found none)."""
    from lvlgpu.cli.main import main
    from lvlgpu.io.images import encode_image, read_image_rgb

    rng = np.random.default_rng(15)
    good = total = 0
    for i in (1, 2, 3):
        crops, truth = _crop_walk(read_image_rgb(real_data / "openpano" / f"apartment-0{i}.jpg"), rng)
        paths = []
        for k, crop in enumerate(crops):
            paths.append(tmp_path / f"{i}-{k:02d}.png")
            paths[-1].write_bytes(encode_image(crop))
        assert main(["shift", *map(str, paths), "--json"]) == 0
        records = json.loads(capsys.readouterr().out)
        assert [r["pair"] for r in records] == [[k, k + 1] for k in range(len(truth))]
        got = np.array([r["dx"] for r in records])
        reliable = np.array([r["reliable"] for r in records])
        good += int(np.count_nonzero(reliable & (np.abs(got - truth) <= 0.5)))
        total += len(truth)
    assert (truth < 0).any() and (truth > 0).any()  # both directions
    assert good >= 0.95 * total, f"{good} of {total} pairs within 0.5 px and reliable"


def test_wide_search_of_a_flat_sequence_is_unreliable():
    rng = np.random.default_rng(0)
    flat = 128 + rng.normal(0, 1.5, (4, 380, 330)).astype(np.float32)
    res = estimate_shifts(flat, expected_dx=None, cyclic=False)
    assert not res.reliable.any()
    assert (res.dx == 0.0).all() and (res.dy == 0.0).all()


@pytest.mark.parametrize("dx", [-160, -37, 0, 3, 41, 160])
def test_wide_search_covers_half_the_width_both_ways(photo, dx):
    x0 = max(0, dx) + (photo.shape[1] - 330 - abs(dx)) // 2
    frames = _crops(photo, [x0, x0 - dx], y=40, h=300, w=330)
    res = estimate_shifts(frames, expected_dx=None, cyclic=False)
    assert res.reliable[0] and abs(res.dx[0] - dx) <= 0.2


def test_wide_search_refuses_what_it_cannot_take():
    frames = np.zeros((2, 100, 30), np.float32)
    with pytest.raises(InputError, match="too small"):
        estimate_shifts(frames, expected_dx=None, cyclic=False)
    with pytest.raises(InputError, match="expected_dx"):
        estimate_shifts(np.zeros((2, 100, 300), np.float32), expected_dx=None, search_x=20)
