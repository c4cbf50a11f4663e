"""JPEG frames decoded by libjpeg-turbo (imagecodecs, the `png` extra) are OpenCV's pixels; what
it cannot decode as OpenCV would (EXIF orientation, grey, a broken file) still goes to OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lvlgpu.errors import InputError
from lvlgpu.io import images

pytest.importorskip("imagecodecs")


def _opencv(path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _jpeg(tmp_path, name, img, quality=90):
    p = tmp_path / name
    p.write_bytes(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes())
    return p


def test_libjpeg_gives_opencvs_pixels(tmp_path):
    rng = np.random.default_rng(4)
    bgr = rng.integers(0, 256, (61, 83, 3), np.uint8)
    bgr[:, :30] = (10, 200, 40)
    for q in (50, 95):
        p = _jpeg(tmp_path, f"q{q}.jpg", bgr, q)
        assert images._decode_jpeg_rgb(p.read_bytes()) is not None   # this path, not OpenCV's
        assert np.array_equal(images.read_image_rgb(p), _opencv(p))


def test_real_frames_too(real_data):
    frame = real_data / "fabscan" / "1_1"
    paths = sorted(frame.glob("*.jpg"))[:2] + sorted((real_data / "fabscan" / "calibration_8x10").glob("*.jpg"))[20:21]
    if not paths:
        pytest.skip("no FabScan frames")
    for p in paths:
        assert np.array_equal(images.read_image_rgb(p), _opencv(p))


def test_what_libjpeg_leaves_to_opencv(tmp_path):
    grey = _jpeg(tmp_path, "grey.jpg", np.full((20, 30), 128, np.uint8))
    assert images._decode_jpeg_rgb(grey.read_bytes()) is None
    assert images.read_image_rgb(grey).shape == (20, 30, 3)
    data = _jpeg(tmp_path, "x.jpg", np.zeros((20, 30, 3), np.uint8)).read_bytes()
    exif = data[:2] + b"\xff\xe1\x00\x08Exif\x00\x00" + data[2:]   # an (empty) EXIF segment
    assert images._decode_jpeg_rgb(exif) is None
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8" + b"\x12" * 200 + b"\xff\xd9")   # no image in it: OpenCV's verdict
    with pytest.raises(InputError, match="not a readable PNG/JPEG"):
        images.read_image_rgb(broken)
