"""`lvlgpu acquire` end to end: a GRBL look-alike on a pseudo-terminal and a replayed camera,
faults mid-scan (silence, error:9, ALARM:1) with --resume, and the simulated head and camera."""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from grbl_lookalike import PtyGrbl  # noqa: E402

from lvlgpu.cli.main import main
from lvlgpu.config import dumps_scanset_config
from lvlgpu.hardware.acquire import LOG_NAME, acquire, read_log, resolve_config, start_scanset
from lvlgpu.hardware.camera import open_camera
from lvlgpu.hardware.grbl import GrblHead
from lvlgpu.io.images import write_image
from lvlgpu.io.scanset import ScanSet
from lvlgpu.sim import sim_config

W, H, K = 160, 120, 8


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """scan.toml for K frames of 160x120 and a folder of K random images to replay."""
    root = tmp_path_factory.mktemp("acq")
    config = sim_config(steps=K, width=W, height=H)
    toml = root / "scan.toml"
    toml.write_text(dumps_scanset_config(config))
    rng = np.random.default_rng(11)
    images = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(K)]
    replay = root / "replay"
    for k, img in enumerate(images):
        write_image(replay / f"img{k:03d}.png", img)
    return config, toml, replay, images


def _acquire(port, out, toml, replay, *extra):
    argv = ["acquire", "--port", port, "--camera", f"replay:{replay}", "-o", str(out),
            "--settle", "0", "--timeout", "0.5"]
    if toml is not None:
        argv += ["--config", str(toml)]
    return main(argv + list(extra))


def _moves(lines):
    return [float(ln.split("X")[1].split()[0]) for ln in lines if ln.startswith("G90 G1 X")]


def test_pty_scan_equal_steps_laser_and_identical_frames(setup, tmp_path, capsys):
    config, toml, replay, images = setup
    out = tmp_path / "scan"
    with PtyGrbl() as g:
        assert _acquire(g.path, out, toml, replay) == 0
        assert g.wait_for(lambda s: s.lines[-1] == "M5", 1.0)
        lines = list(g.lines)
    # K equal steps of 360/K degrees, absolute, from start_angle_deg
    assert _moves(lines) == pytest.approx([360.0 * k / K for k in range(K)])
    # laser on once, after the first move and before the second; off at the very end
    assert lines.count("M3 S1000") == 1
    assert lines.index("G90 G1 X0.0000 F1800") < lines.index("M3 S1000") < lines.index("G90 G1 X45.0000 F1800")
    assert lines[-1] == "M5"
    scanset = ScanSet(out)
    assert len(scanset) == K and scanset.config == config
    for k in range(K):
        np.testing.assert_array_equal(scanset.read_frame(k), images[k])
    records = read_log(out)
    assert [r["k"] for r in records] == list(range(K))
    assert [r["reported_deg"] for r in records] == pytest.approx([r["commanded_deg"] for r in records])
    assert records[3]["commanded_deg"] == pytest.approx(135.0) and records[3]["frame"] == "frames/000003.png"
    assert "error" not in capsys.readouterr().err


def test_laser_is_on_at_every_capture(setup, tmp_path):
    config, toml, replay, _ = setup
    seen = []
    with PtyGrbl() as g:
        class Watching:
            def __init__(self, cam):
                self.cam = cam

            def capture(self, k, angle_deg):
                seen.append((k, g.laser, g.x))
                return self.cam.capture(k, angle_deg)

        cfg = resolve_config(tmp_path / "s", config, resume=False)
        start_scanset(tmp_path / "s", cfg)
        with GrblHead(g.path, timeout=0.5, poll_s=0) as head:
            result = acquire(head, Watching(open_camera(f"replay:{replay}", config=cfg)), tmp_path / "s",
                             cfg, feed=900.0)
            assert not g.laser  # acquire itself switched it off at the end
    assert result.captured == tuple(range(K)) and result.skipped == 0
    assert seen == [(k, True, pytest.approx(360.0 * k / K)) for k in range(K)]


def test_silent_controller_mid_scan_then_resume(setup, tmp_path, capsys):
    config, toml, replay, images = setup
    out = tmp_path / "scan"
    with PtyGrbl(silent_after_moves=4) as g:
        t0 = time.monotonic()
        rc = _acquire(g.path, out, toml, replay)
        elapsed = time.monotonic() - t0
    err = capsys.readouterr().err
    assert rc == 1 and elapsed < 60.0
    assert "no answer from the controller" in err and "within 0.5 s" in err and "Traceback" not in err
    assert "M5" in g.lines[-1]  # it tried to switch the laser off, even with nobody answering
    # frames 0..2 were taken before the 4th move, whole and identical; nothing else
    frames = sorted(p.name for p in (out / "frames").iterdir())
    assert frames == ["000000.png", "000001.png", "000002.png"]
    for k in range(3):
        np.testing.assert_array_equal(ScanSet(out, check_frames=False).read_frame(k), images[k])
    assert [r["k"] for r in read_log(out)] == [0, 1, 2]
    # a scan set with missing frames is refused by ScanSet, naming the first missing one
    from lvlgpu.errors import InputError

    with pytest.raises(InputError, match="missing frame 3 of 8"):
        ScanSet(out)
    # a new run into the same folder without --resume is refused (exit 2), nothing touched
    assert _acquire("sim://", out, toml, replay) == 2
    assert "--resume" in capsys.readouterr().err
    with PtyGrbl() as g2:
        assert _acquire(g2.path, out, None, replay, "--resume") == 0
        assert g2.wait_for(lambda s: s.lines[-1] == "M5", 1.0)
    assert _moves(g2.lines) == pytest.approx([360.0 * k / K for k in range(3, K)])
    scanset = ScanSet(out)
    for k in range(K):
        np.testing.assert_array_equal(scanset.read_frame(k), images[k])
    assert [r["k"] for r in read_log(out)] == list(range(K))


@pytest.mark.parametrize("fault, message", [
    (dict(error_at_move=3), "error:9 (G-code locked out during alarm or jog state)"),
    (dict(alarm_at_move=3), "ALARM:1 (hard limit triggered"),
])
def test_error_and_alarm_exit_nonzero_with_message_and_m5(setup, tmp_path, capsys, fault, message):
    config, toml, replay, images = setup
    out = tmp_path / "scan"
    with PtyGrbl(**fault) as g:
        rc = _acquire(g.path, out, toml, replay)
        assert g.wait_for(lambda s: "M5" in s.lines, 1.0)
        assert not g.laser
    err = capsys.readouterr().err
    assert rc == 1
    assert message in err and "Traceback" not in err
    assert len([ln for ln in err.splitlines() if ln.startswith("lvlgpu acquire: error:")]) == 1
    # M5 came after the failing move (the third); the two frames before it are kept
    assert g.lines.index("M5") > g.lines.index("G90 G1 X90.0000 F1800")
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["000000.png", "000001.png"]


def test_ctrl_c_mid_scan_switches_the_laser_off(setup, tmp_path, capsys, monkeypatch):
    config, toml, replay, _ = setup
    from lvlgpu.hardware.camera import ReplayCamera

    real = ReplayCamera.capture

    def capture(self, k, angle_deg):
        if k == 2:
            raise KeyboardInterrupt
        return real(self, k, angle_deg)

    monkeypatch.setattr(ReplayCamera, "capture", capture)
    with PtyGrbl() as g:
        assert _acquire(g.path, tmp_path / "scan", toml, replay) == 130
        assert g.wait_for(lambda s: s.lines[-1] == "M5" and not s.laser, 1.0)
    assert "interrupted" in capsys.readouterr().err
    assert len(list((tmp_path / "scan" / "frames").iterdir())) == 2


def test_bad_input_exits_2_and_writes_nothing(setup, tmp_path, capsys):
    config, toml, replay, _ = setup
    out = tmp_path / "scan"
    assert _acquire("sim://", out, None, replay) == 2                  # no --config
    assert "--config" in capsys.readouterr().err
    assert _acquire("sim://", out, None, replay, "--resume") == 2      # nothing to resume
    assert "nothing to resume" in capsys.readouterr().err
    assert _acquire("sim://", out, toml, replay, "--steps", "1") == 2
    assert "--steps" in capsys.readouterr().err
    assert _acquire("sim://", out, toml, tmp_path / "none") == 2       # no replay folder
    assert "--camera" in capsys.readouterr().err
    assert not out.exists()
    # a port that does not exist: a hardware failure (exit 1), still nothing written
    assert _acquire("/dev/lvlgpu-no-such-port", out, toml, replay) == 1
    assert "cannot open serial port" in capsys.readouterr().err
    assert not out.exists()


def test_resume_refuses_other_settings(setup, tmp_path, capsys):
    config, toml, replay, _ = setup
    out = tmp_path / "scan"
    assert _acquire("sim://?silent_after=2", out, toml, replay) == 1
    capsys.readouterr()
    assert _acquire("sim://", out, None, replay, "--resume", "--steps", "12") == 2
    assert "scan.steps" in capsys.readouterr().err
    assert _acquire("sim://", out, toml, replay, "--resume") == 0  # the same --config is fine
    assert len(ScanSet(out)) == K


@pytest.fixture(scope="module")
def sim_acquired(tmp_path_factory):
    """`lvlgpu acquire --port sim:// --camera sim:` (160x120, 24 steps) and the simulator's own scan."""
    from lvlgpu.sim import simulate_scanset

    root = tmp_path_factory.mktemp("simacq")
    config = sim_config(steps=24, width=W, height=H)
    toml = root / "scan.toml"
    toml.write_text(dumps_scanset_config(config))
    out = root / "acquired"
    rc = main(["-q", "acquire", "--port", "sim://?move_time=0.02", "--camera", "sim:seed=4", "-o", str(out),
               "--config", str(toml), "--settle", "0", "--timeout", "1"])
    reference = simulate_scanset(root / "reference", config=config, seed=4, workers=1)
    return rc, out, reference


def test_sim_head_and_camera_reproduce_the_simulators_scan(sim_acquired):
    rc, out, reference = sim_acquired
    assert rc == 0
    got, want = ScanSet(out), reference.scanset()
    assert got.config == want.config
    for k in range(len(want)):
        np.testing.assert_array_equal(got.read_frame(k), want.read_frame(k))
    log_lines = (out / LOG_NAME).read_text().splitlines()
    assert len(log_lines) == 24 and json.loads(log_lines[-1])["k"] == 23


def _has_cloud_command() -> bool:
    return importlib.util.find_spec("lvlgpu.cli.cloud") is not None


@pytest.mark.skipif(not _has_cloud_command(), reason="lvlgpu cloud is not written yet")
def test_lvlgpu_cloud_accepts_acquired_scansets(sim_acquired, tmp_path):
    """Both the sim:// scan and the simulator's frames replayed through the pty head become the room."""
    from scipy.spatial import cKDTree

    from lvlgpu.io.clouds import read_cloud

    rc, out, reference = sim_acquired
    over_pty = tmp_path / "pty"
    with PtyGrbl() as g:
        assert _acquire(g.path, over_pty, reference.root / "scan.toml", reference.root / "frames") == 0
    truth = reference.truth["points"].reshape(-1, 3)
    tree = cKDTree(truth[np.isfinite(truth).all(axis=1)])
    for scanset in (out, over_pty):
        ply = tmp_path / f"{scanset.name}.ply"
        assert main(["-q", "cloud", str(scanset), "-o", str(ply)]) == 0
        points = read_cloud(ply).points
        dist, _ = tree.query(points)
        assert len(points) > 500 and np.median(dist) < 0.05


def test_sim_camera_renders_the_calibrated_head_of_the_config(tmp_path):
    """A --config with a [calibration] table is a real head: `acquire --camera sim:` renders it
    through its camera model, frame for frame the simulator's realistic scan (whose renderer is
    checked against OpenCV's projection in tests/test_calibrated_scan.py), not the ideal head."""
    import dataclasses

    from lvlgpu.sim import default_room, simulate_scanset
    from lvlgpu.sim.render import laser_rows
    from lvlgpu.sim.scan import realistic_config

    config = realistic_config(steps=6, width=216, height=162)
    assert config.calibration is not None
    toml = tmp_path / "real.toml"
    toml.write_text(dumps_scanset_config(config))
    out = tmp_path / "acquired"
    assert main(["-q", "acquire", "--port", "sim://?move_time=0.01", "--camera", "sim:seed=3", "-o", str(out),
                 "--config", str(toml), "--settle", "0", "--timeout", "1"]) == 0
    got = ScanSet(out)
    assert got.config.calibration == config.calibration  # scan.toml keeps the device's table
    reference = simulate_scanset(tmp_path / "reference", config=config, seed=3, workers=1)
    for k in range(len(reference.scanset())):
        np.testing.assert_array_equal(got.read_frame(k), reference.scanset().read_frame(k))
    # and that is not the ideal head: its stripe lies pixels away from the ideal head's
    ideal = dataclasses.replace(config, calibration=None)
    for k, angle in enumerate(config.scan.angles_deg()):
        u_ideal = laser_rows(default_room(), ideal, np.deg2rad(angle))["laser_u"]
        both = np.isfinite(u_ideal) & np.isfinite(reference.truth["laser_u"][k])
        assert both.sum() > 50 and np.median(np.abs(u_ideal - reference.truth["laser_u"][k])[both]) > 1
