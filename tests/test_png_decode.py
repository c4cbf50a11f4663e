"""Frames decoded by libspng (the `png` extra) are OpenCV's pixels, and every other PNG still goes
to OpenCV (issue 23: decoding is most of a scan's work on 2 cores)."""

from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest

from lvlgpu.errors import InputError
from lvlgpu.io import images

pytest.importorskip("imagecodecs")


def _variants(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (37, 53, 3), np.uint8)
    rgb[:, :20] = 40  # flat and noisy parts: every PNG row filter gets used
    out = {}
    for level in (0, 1, 9):
        out[f"rgb8-level{level}"] = cv2.imencode(".png", rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, level])[1]
    out["grey"] = cv2.imencode(".png", rgb[..., 0])[1]
    out["rgba"] = cv2.imencode(".png", np.dstack([rgb[..., ::-1], rgb[..., :1]]))[1]
    out["rgb16"] = cv2.imencode(".png", rgb[..., ::-1].astype(np.uint16) * 257)[1]
    paths = {}
    for name, buf in out.items():
        paths[name] = tmp_path / f"{name}.png"
        paths[name].write_bytes(buf.tobytes())
    return rgb, paths


def _read_both(path, monkeypatch):
    """read_image_rgb with libspng, then with OpenCV alone: (result or error text) of each."""
    def attempt():
        try:
            return images.read_image_rgb(path)
        except InputError as exc:
            return str(exc)

    with_spng = attempt()
    monkeypatch.setattr(images, "_SPNG", [None])
    opencv = attempt()
    monkeypatch.undo()
    return with_spng, opencv


def test_libspng_gives_opencvs_pixels(tmp_path, monkeypatch):
    rgb, paths = _variants(tmp_path)
    for name, path in paths.items():
        a, b = _read_both(path, monkeypatch)
        assert isinstance(a, np.ndarray) and a.shape == (37, 53, 3) and a.dtype == np.uint8, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    np.testing.assert_array_equal(images.read_image_rgb(paths["rgb8-level9"]), rgb)


def test_only_8_bit_rgb_takes_libspng(tmp_path, monkeypatch):
    _, paths = _variants(tmp_path)
    taken = {}
    real = images._decode_png_rgb
    monkeypatch.setattr(images, "_decode_png_rgb",
                        lambda data: taken.setdefault(len(taken), real(data)))
    for name, path in paths.items():
        taken.clear()
        images.read_image_rgb(path)
        assert (taken[0] is not None) == name.startswith("rgb8"), name


def test_a_png_libspng_refuses_gets_opencvs_verdict(tmp_path, monkeypatch):
    _, paths = _variants(tmp_path)
    data = bytearray(paths["rgb8-level1"].read_bytes())
    start = data.index(b"IDAT") + 4
    data[start:start + 40] = zlib.compress(b"\x00" * 100)[:40]  # a broken deflate stream, CRC kept wrong
    bad = tmp_path / "bad.png"
    bad.write_bytes(bytes(data))
    a, b = _read_both(bad, monkeypatch)
    if isinstance(b, str):
        assert a == b and "not a readable PNG/JPEG image" in a
    else:  # OpenCV read something: so do we, the same
        np.testing.assert_array_equal(a, b)
