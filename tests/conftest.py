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
