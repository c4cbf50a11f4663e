"""Scan sets on disk: lazy frames, paths that stay inside, size and count checks."""

from __future__ import annotations

import numpy as np
import pytest

from lvlgpu.config import scanset_config_from_dict
from lvlgpu.errors import InputError
from lvlgpu.io.images import read_image_rgb
from lvlgpu.io.scanset import ScanSet, write_scanset


def _config(steps=4, w=32, h=24, frames="frames/{k:06d}.png"):
    return scanset_config_from_dict({
        "camera": {"width_px": w, "height_px": h, "focal_length_mm": 4.0, "pixel_size_mm": 0.01},
        "laser": {"baseline_m": 0.1, "color": "red"},
        "scan": {"steps": steps, "frames": frames},
    })


def _frames(cfg, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (cfg.camera.height_px, cfg.camera.width_px, 3), dtype=np.uint8)
            for _ in range(cfg.scan.steps)]


def test_write_then_read_is_lossless(tmp_path):
    cfg = _config()
    frames = _frames(cfg)
    scan = write_scanset(tmp_path / "s", cfg, frames)
    assert len(scan) == 4 and scan.shape == (24, 32)
    assert scan.config == cfg
    for k, got in enumerate(scan.frames()):
        np.testing.assert_array_equal(got, frames[k])
    np.testing.assert_allclose(np.rad2deg(scan.angles_rad()), [0, 90, 180, 270])
    assert not list(tmp_path.rglob("*.tmp"))  # atomic writes leave no temporaries


def test_rgb_order_is_kept(tmp_path):
    cfg = _config(steps=2)
    red = np.zeros((24, 32, 3), np.uint8)
    red[..., 0] = 200
    scan = write_scanset(tmp_path / "s", cfg, [red, red])
    assert scan.read_frame(0)[0, 0].tolist() == [200, 0, 0]


def test_missing_frame_names_it(tmp_path):
    cfg = _config()
    write_scanset(tmp_path / "s", cfg, _frames(cfg))
    (tmp_path / "s/frames/000002.png").unlink()
    with pytest.raises(InputError, match=r"000002\.png.*missing frame 2"):
        ScanSet(tmp_path / "s")


def test_truncated_and_wrong_size_frames(tmp_path):
    cfg = _config()
    write_scanset(tmp_path / "s", cfg, _frames(cfg))
    p = tmp_path / "s/frames/000001.png"
    p.write_bytes(p.read_bytes()[:200])
    scan = ScanSet(tmp_path / "s")
    with pytest.raises(InputError, match=r"000001\.png.*truncated"):
        scan.read_frame(1)
    big = _config(w=40)
    write_scanset(tmp_path / "t", big, _frames(big))
    (tmp_path / "t/scan.toml").write_text((tmp_path / "s/scan.toml").read_text())
    with pytest.raises(InputError, match=r"40x24 px, scan.toml says 32x24"):
        ScanSet(tmp_path / "t").read_frame(0)


def test_truncated_jpeg_is_refused(tmp_path):
    cfg = _config(frames="frames/{k:03d}.jpg")
    scan = write_scanset(tmp_path / "s", cfg, _frames(cfg))
    p = scan.frame_path(0)
    p.write_bytes(p.read_bytes()[:-300])
    with pytest.raises(InputError, match="truncated JPEG"):
        read_image_rgb(p)


def test_a_frame_that_is_a_link_is_followed(tmp_path):
    """A link the owner made is followed (issue 30), to a file outside the scan set too."""
    cfg = _config()
    write_scanset(tmp_path / "s", cfg, _frames(cfg))
    outside = tmp_path / "outside.png"
    (tmp_path / "s/frames/000003.png").rename(outside)
    (tmp_path / "s/frames/000003.png").symlink_to(outside)
    scan = ScanSet(tmp_path / "s")
    assert np.array_equal(scan.read_frame(3), read_image_rgb(outside))


def test_a_frame_link_to_nowhere_is_named(tmp_path):
    cfg = _config()
    write_scanset(tmp_path / "s", cfg, _frames(cfg))
    (tmp_path / "s/frames/000003.png").unlink()
    (tmp_path / "s/frames/000003.png").symlink_to(tmp_path / "gone.png")
    with pytest.raises(InputError, match=r"000003\.png.*frame 3 is a link to nowhere"):
        ScanSet(tmp_path / "s")


def test_not_a_scanset(tmp_path):
    with pytest.raises(InputError, match="no such scan set"):
        ScanSet(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no scan.toml"):
        ScanSet(tmp_path / "empty")


def test_frame_count_must_match_steps(tmp_path):
    cfg = _config()
    with pytest.raises(InputError, match="got 3 frames"):
        write_scanset(tmp_path / "s", cfg, _frames(cfg)[:3])


def test_frames_folder_that_is_a_link_is_followed(tmp_path):
    """The frames folder a link to a folder elsewhere (a data disk, ../shared): followed; a link
    to nowhere is named; a pattern climbing out (../) stays refused by scan.toml's check."""
    cfg = _config()
    write_scanset(tmp_path / "s", cfg, _frames(cfg))
    (tmp_path / "s/frames").rename(tmp_path / "elsewhere")
    (tmp_path / "s/frames").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    scan = ScanSet(tmp_path / "s")
    assert scan.frame_path(2) == tmp_path / "s/frames/000002.png"
    assert scan.read_frame(2).shape == (24, 32, 3)
    (tmp_path / "s/frames").unlink()
    (tmp_path / "s/frames").symlink_to(tmp_path / "nowhere", target_is_directory=True)
    with pytest.raises(InputError, match=r"frames.*link to nowhere.*nowhere") as exc:
        ScanSet(tmp_path / "s")
    assert exc.value.key == "scan.frames"
    with pytest.raises(InputError, match="must stay inside the scan set"):
        _config(frames="frames/../../elsewhere/{k:06d}.png")
