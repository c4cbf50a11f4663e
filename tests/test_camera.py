"""Cameras: replay folders, the OpenCV path (on a video file), the simulated camera, specs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lvlgpu.errors import HardwareError, InputError
from lvlgpu.hardware.camera import OpenCVCamera, ReplayCamera, open_camera
from lvlgpu.io.images import write_image
from lvlgpu.sim import sim_config

W, H = 160, 120


@pytest.fixture(scope="module")
def config():
    return sim_config(steps=24, width=W, height=H)


@pytest.fixture(scope="module")
def replay_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(3)]
    # written out of order, names sort as b < c < d: capture k gives the k-th in sorted order
    for name, img in zip(("d.png", "b.png", "c.png"), images):
        write_image(d / name, img)
    (d / "notes.txt").write_text("not an image")
    return d, {"b.png": images[1], "c.png": images[2], "d.png": images[0]}


def test_replay_returns_images_in_sorted_order_as_rgb(replay_dir, config):
    d, by_name = replay_dir
    with open_camera(f"replay:{d}", config=config) as cam:
        assert isinstance(cam, ReplayCamera) and len(cam) == 3
        for k, name in enumerate(("b.png", "c.png", "d.png")):
            np.testing.assert_array_equal(cam.capture(k, 15.0 * k), by_name[name])
        with pytest.raises(HardwareError, match="has 3 images, frame 3"):
            cam.capture(3, 45.0)


def test_replay_checks_folder_and_size(tmp_path, replay_dir, config):
    with pytest.raises(InputError, match="no such folder"):
        open_camera(f"replay:{tmp_path / 'nope'}", config=config)
    with pytest.raises(InputError, match="no images"):
        open_camera(f"replay:{tmp_path}", config=config)
    d, _ = replay_dir
    small = sim_config(steps=24, width=80, height=60)
    with pytest.raises(InputError, match="160x120 px, scan.toml says 80x60"):
        open_camera(f"replay:{d}", config=small).capture(0, 0.0)


def test_specs_are_checked(config):
    with pytest.raises(InputError, match="--camera"):
        open_camera("webcam", config=config)
    with pytest.raises(InputError, match="sim:seed=N"):
        open_camera("sim:colour=red", config=config)
    with pytest.raises(HardwareError, match="cannot open camera"):
        OpenCVCamera("/dev/lvlgpu-no-such-video", width_px=W, height_px=H)


def test_opencv_camera_drops_buffered_frames(tmp_path):
    """A video file stands in for a device: each capture grabs `discard` frames, then reads one."""
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    levels = [20 * i for i in range(12)]
    for g in levels:
        writer.write(np.full((H, W, 3), (g, g // 2, 255 - g), np.uint8))  # BGR
    writer.release()
    cam = OpenCVCamera(str(path), width_px=W, height_px=H, discard=2)
    try:
        first = cam.capture(0, 0.0)   # frames 0, 1 dropped, frame 2 read
        second = cam.capture(1, 15.0)  # frames 3, 4 dropped, frame 5 read
    finally:
        cam.close()
    assert first.shape == (H, W, 3) and first.dtype == np.uint8
    # RGB order: red channel holds 255 - g, blue holds g (MJPG is lossy: a few DN tolerance)
    assert abs(float(first[..., 2].mean()) - levels[2]) < 4
    assert abs(float(first[..., 0].mean()) - (255 - levels[2])) < 4
    assert abs(float(second[..., 2].mean()) - levels[5]) < 4


def test_sim_camera_renders_the_simulators_frame(config):
    from lvlgpu.sim import default_room, render_frame

    cam = open_camera("sim:seed=5", config=config)
    phi = config.scan.angles_deg()[7]
    got = cam.capture(7, phi)
    want = render_frame(default_room(), config, np.deg2rad(phi), rng=np.random.default_rng([5, 7]), laser=True)
    np.testing.assert_array_equal(got, want)
    assert got.shape == (H, W, 3) and got.dtype == np.uint8
    # the same frame index renders the same noise (a resumed scan matches an unbroken one)
    np.testing.assert_array_equal(cam.capture(7, phi), got)
    assert not np.array_equal(cam.capture(8, phi), got)
