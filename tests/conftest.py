"""Shared fixtures: simulated scans and clouds made once per test session, and the real data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """../shared/data/real (see its README.md for sources and licences); skip where absent."""
    if not REAL_DATA.is_dir():
        pytest.skip("real data folder ../shared/data/real is not present")
    return REAL_DATA


@pytest.fixture(scope="session")
def default_scan(tmp_path_factory):
    """The simulator's default scan (648x486, 180 steps, seed 0) with its truth."""
    from lvlgpu.sim import simulate_scanset

    return simulate_scanset(tmp_path_factory.mktemp("sim") / "default", seed=0)


@pytest.fixture(scope="session")
def small_scan(tmp_path_factory):
    """A small scan (216x162, 60 steps) for tests that need frames, not accuracy figures."""
    from lvlgpu.sim import simulate_scanset

    return simulate_scanset(tmp_path_factory.mktemp("sim") / "small", steps=60, width=216, height=162,
                            seed=1)


@pytest.fixture(scope="session")
def realistic_scan(tmp_path_factory):
    """The realistic device (configs/realistic-scanner.toml) at full size: 648x486, 90 steps
    (lines 4 deg apart), seed 0; scan.toml nominal, the true calibration in its truth folder."""
    from lvlgpu.sim.scan import realistic_config, simulate_scanset

    return simulate_scanset(tmp_path_factory.mktemp("real") / "full", seed=0,
                            config=realistic_config(steps=90))


CALIBRATION_BOARD = "chessboard:9x6:0.025"


@pytest.fixture(scope="session")
def realistic_captures(tmp_path_factory):
    """The realistic device's calibration captures, taken through `lvlgpu acquire --port sim://
    --camera sim: --calibrate camera|laser|axis`, and `lvlgpu calibrate` on them: (CAPTURES, OUT)
    with OUT/calibration.toml, .json and .png."""
    from lvlgpu.cli.main import main
    from lvlgpu.config import preset_path

    root = tmp_path_factory.mktemp("cal")
    caps = root / "captures"
    for mode in ("camera", "laser", "axis"):
        assert main(["-q", "acquire", "--port", "sim://", "--camera", "sim:", "--calibrate", mode,
                     "--config", str(preset_path("realistic-scanner")), "--settle", "0",
                     "-o", str(caps)]) == 0
    out = root / "out" / "calibration.toml"
    assert main(["-q", "calibrate", str(caps), "--board", CALIBRATION_BOARD, "-o", str(out)]) == 0
    return caps, root / "out"


def calibrated_accuracy(cloud, truth, room, cx):
    """Point-to-surface distances (m) of a cloud's true laser points, the share of visible rows
    giving one, and the colour errors, against the simulator's truth. ``cloud`` has points,
    colors and extra frame, row, ppx (a CloudResult, or a `cloud --extra` file read back);
    ``cx`` is the principal point the cloud was made with (ppx = u - cx)."""
    from lvlgpu.sim.scan import cloud_error

    return cloud_error(cloud, truth, room, cx)


def walls_found(planes, truth_planes):
    """Each true wall -> the planes.json records that match it (normal within 1e-3, offset
    within 2 cm)."""
    import numpy as np

    out = {}
    for wall in (p for p in truth_planes if p["kind"] == "wall"):
        n = np.asarray(wall["normal"])
        out[wall["name"]] = [p for p in planes if abs(abs(np.dot(p["normal"], n)) - 1) < 1e-3
                             and abs(np.sign(np.dot(p["normal"], n)) * p["offset_m"] - wall["offset_m"]) < 0.02]
    return out


@pytest.fixture(scope="session")
def rotated_room_cloud():
    """The simulator's room as a 1 M-point cloud, yaw 23.5 deg, tilt 3.2 deg, 3 mm noise."""
    from lvlgpu.sim import sample_room_cloud

    return sample_room_cloud(1_000_000, yaw_deg=23.5, tilt_deg=3.2, noise_m=0.003, seed=7)


def installed_backends() -> list[str]:
    from lvlgpu.backend import available_backends

    return available_backends()


def has_cuda() -> bool:
    if os.environ.get("LVLGPU_NO_GPU"):
        return False
    try:
        import torch
    except ImportError:
        return False
    return torch.cuda.is_available()
