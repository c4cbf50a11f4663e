"""scan.toml loading: the contract of CONVENTIONS.md, with errors that name the key."""

from __future__ import annotations

import math

import pytest

from lvlgpu.config import (CloudSettings, LevelSettings, dumps_scanset_config, load_scanset_config,
                           preset_path, scanset_config_from_dict)
from lvlgpu.errors import InputError

GOOD = """
[camera]
width_px = 648
height_px = 486
focal_length_mm = 8.0          # f
pixel_size_mm = 0.0088         # Hr
# principal_point_px = [323.5, 242.5]   optional

[laser]
baseline_m = 0.2               # h
color = "green"                # or "red"

[scan]
steps = 180                    # K
start_angle_deg = 0.0
position_m = [2.5, 1.8, 1.2]   # P
frames = "frames/{k:06d}.png"  # relative to the scan set; must stay inside it
"""


def _write(tmp_path, text):
    p = tmp_path / "scan.toml"
    p.write_text(text)
    return p


def test_conventions_example_loads(tmp_path):
    cfg = load_scanset_config(_write(tmp_path, GOOD))
    assert cfg.camera.width_px == 648 and cfg.scan.steps == 180
    assert cfg.camera.f_px == pytest.approx(8.0 / 0.0088)
    assert (cfg.camera.cx, cfg.camera.cy) == (323.5, 242.5)  # ((W-1)/2, (H-1)/2)
    assert cfg.scan.position_m == (2.5, 1.8, 1.2)
    # hand-checked: 909.09 px * tan(2 deg) = 31.746 px
    assert cfg.standard_shift_px == pytest.approx(31.746154, abs=1e-5)
    angles = cfg.scan.angles_deg()
    assert angles[0] == 0.0 and angles[1] == pytest.approx(2.0) and len(angles) == 180


def test_round_trip(tmp_path):
    cfg = load_scanset_config(_write(tmp_path, GOOD))
    again = load_scanset_config(_write(tmp_path, dumps_scanset_config(cfg)))
    assert again == cfg


def test_principal_point(tmp_path):
    cfg = load_scanset_config(_write(tmp_path, GOOD.replace(
        "# principal_point_px = [323.5, 242.5]   optional", "principal_point_px = [323.5, 242.5]")))
    assert (cfg.camera.cx, cfg.camera.cy) == (323.5, 242.5)
    cfg2 = load_scanset_config(_write(tmp_path, GOOD.replace(
        "# principal_point_px = [323.5, 242.5]   optional", "principal_point_px = [300, 200.5]")))
    assert (cfg2.camera.cx, cfg2.camera.cy) == (300.0, 200.5)


BAD = [
    ("focal_length_mm = 8.0", "focal_length_mm = -8.0", "camera.focal_length_mm"),
    ("focal_length_mm = 8.0", "", "camera.focal_length_mm"),  # missing
    ("steps = 180", "steps = 0", "scan.steps"),
    ("steps = 180", "steps = 12.5", "scan.steps"),
    ("steps = 180", 'steps = "many"', "scan.steps"),
    ("width_px = 648", "width_px = 648\nwidht_px = 1", "camera.widht_px"),  # typo: unknown key
    ('color = "green"', 'color = "blue"', "laser.color"),
    ("baseline_m = 0.2", "baseline_m = 0", "laser.baseline_m"),
    ("position_m = [2.5, 1.8, 1.2]", "position_m = [2.5, 1.8]", "scan.position_m"),
    ('frames = "frames/{k:06d}.png"', 'frames = "../elsewhere/{k:06d}.png"', "scan.frames"),
    ('frames = "frames/{k:06d}.png"', 'frames = "/tmp/{k:06d}.png"', "scan.frames"),
    ('frames = "frames/{k:06d}.png"', 'frames = "frames/same.png"', "scan.frames"),
    ('frames = "frames/{k:06d}.png"', 'frames = "frames/{j}.png"', "scan.frames"),
    ("pixel_size_mm = 0.0088", "pixel_size_mm = nan", "camera.pixel_size_mm"),
    ("[laser]", "[lazer]", "lazer"),
]


@pytest.mark.parametrize("old,new,key", BAD, ids=[b[2] + ":" + b[1][:20] for b in BAD])
def test_bad_values_name_the_key(tmp_path, old, new, key):
    assert old in GOOD
    path = _write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(InputError) as err:
        load_scanset_config(path)
    assert key in str(err.value)
    assert str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_bad_toml_and_missing_file(tmp_path):
    with pytest.raises(InputError, match="bad TOML"):
        load_scanset_config(_write(tmp_path, "[camera\nwidth_px = 1"))
    with pytest.raises(InputError, match="no such file"):
        load_scanset_config(tmp_path / "nope.toml")


def test_missing_section():
    with pytest.raises(InputError, match=r"\[scan\]"):
        scanset_config_from_dict({"camera": {"width_px": 64, "height_px": 48, "focal_length_mm": 4,
                                             "pixel_size_mm": 0.01}, "laser": {"baseline_m": 0.1}})


def test_presets_load():
    paper = load_scanset_config(preset_path("paper-scanner"))
    assert (paper.camera.width_px, paper.camera.height_px) == (2590, 1942)
    assert paper.standard_shift_px == pytest.approx(34.0, abs=0.1)  # "about 34 px per step"
    small = load_scanset_config(preset_path("test-scanner"))
    assert math.isclose(small.standard_shift_px, 31.746, abs_tol=1e-3)


def test_settings_validate():
    with pytest.raises(InputError, match="--shift"):
        CloudSettings(shift="fft")
    with pytest.raises(InputError, match="--gamma"):
        CloudSettings(gamma=0)
    with pytest.raises(InputError, match="--qd"):
        LevelSettings(qd_m=0)
    with pytest.raises(InputError, match="--qd"):
        LevelSettings(qd_m=-0.05)
    assert LevelSettings().qd_m == 0.05 and LevelSettings().min_area_m2 == 1.0


def test_level_settings_up_is_a_direction():
    """LevelSettings.up (a turntable's table frame: z up) is normalised; anything that is not a
    direction names the key."""
    from lvlgpu.config import LevelSettings
    from lvlgpu.errors import InputError

    assert LevelSettings().up is None
    assert LevelSettings(up=(0, 0, 2)).up == (0.0, 0.0, 1.0)
    for bad in [(0, 0, 0), (0, 0, float("nan")), (1, 2), "z"]:
        with pytest.raises(InputError) as err:
            LevelSettings(up=bad)
        assert err.value.key == "up"


def test_scan_height_sigma_is_read_checked_and_written_only_when_set(tmp_path):
    from lvlgpu.config import ScanConfig

    assert ScanConfig(steps=10).height_sigma_m is None
    assert ScanConfig(steps=10, height_sigma_m=0.003).height_sigma_m == 0.003
    with pytest.raises(InputError, match="scan.height_sigma_m"):
        ScanConfig(steps=10, height_sigma_m=-0.01)
    import dataclasses
    import tomllib

    from lvlgpu.config import scanset_config_from_dict
    from lvlgpu.sim.scan import sim_config

    base = sim_config(steps=12)
    assert "height_sigma_m" not in dumps_scanset_config(base)   # older scan.toml files stay as they were
    taped = dataclasses.replace(base, scan=dataclasses.replace(base.scan, height_sigma_m=0.003))
    text = dumps_scanset_config(taped)
    assert "height_sigma_m = 0.003" in text
    assert scanset_config_from_dict(tomllib.loads(text)).scan.height_sigma_m == 0.003
