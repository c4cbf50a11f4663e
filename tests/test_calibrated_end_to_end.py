"""Issue 13's must-show, end to end through the CLI: the realistic device (configs/
realistic-scanner.toml) calibrated from its own simulated captures (`lvlgpu acquire --port sim://
--camera sim: --calibrate camera|laser|axis`, then `lvlgpu calibrate`), and that calibration used
on the same device's simulated scan (`lvlgpu cloud SCANSET --calibration calibration.toml`).

The cloud is measured against the simulator's truth as tests/test_calibrated_scan.py measures the
cloud made with the true calibration (conftest.calibrated_accuracy); nothing of the truth reaches
the processing: scan.toml is the nominal one, the calibration is what `lvlgpu calibrate` found.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from lvlgpu.cli.main import main
from lvlgpu.config import load_calibration
from lvlgpu.io.clouds import read_cloud

from conftest import calibrated_accuracy, walls_found

pytestmark = pytest.mark.slow  # the full-size scan and the captures, shared with two other modules


@pytest.fixture(scope="module")
def calibrated(realistic_scan, realistic_captures, tmp_path_factory):
    """`lvlgpu cloud --extra --calibration` with the captured calibration, then `lvlgpu planes`."""
    _, cal_dir = realistic_captures
    cal_file = cal_dir / "calibration.toml"
    out = tmp_path_factory.mktemp("e2e")
    cloud = out / "cloud.ply"
    assert main(["-q", "cloud", str(realistic_scan.root), "-o", str(cloud), "--extra",
                 "--calibration", str(cal_file)]) == 0
    assert main(["-q", "planes", str(cloud), "-o", str(out / "planes")]) == 0
    return cal_file, cloud, out


def test_cloud_of_the_captured_calibration_is_accurate(realistic_scan, calibrated):
    cal_file, cloud_path, _ = calibrated
    cal = load_calibration(cal_file)
    assert cal != realistic_scan.calibration  # recovered, not the truth copied
    cloud = read_cloud(cloud_path)
    dist, rows, colour = calibrated_accuracy(cloud, realistic_scan.truth, realistic_scan.room, cal.cx)
    assert len(dist) > 20000
    assert np.median(dist) <= 0.004
    assert np.percentile(dist, 95) <= 0.012
    assert rows >= 0.95
    assert np.median(colour) <= 6


def test_summary_records_the_calibration_digest(calibrated):
    cal_file, cloud_path, _ = calibrated
    summary = json.loads(cloud_path.with_suffix(".summary.json").read_text())
    cal = load_calibration(cal_file)
    assert summary["calibration"] == {"source": str(cal_file), "digest": cal.digest(),
                                      "values": json.loads(json.dumps(cal.to_dict()))}
    assert summary["counts"]["undistort_failed"] == 0


def test_planes_finds_every_wall_flat(realistic_scan, calibrated):
    _, _, out = calibrated
    found = json.loads((out / "planes" / "planes.json").read_text())["planes"]
    walls = walls_found(found, realistic_scan.truth["planes"])
    assert len(walls) == 4
    for name, match in walls.items():
        assert len(match) == 1, name
        assert match[0]["rms_m"] <= 0.005, (name, match[0]["rms_m"])
