"""Issue 31: every backend on every path of the planes stage gives numpy's planes.json.

The matrix: numpy, torch and jax (those installed) on the in-memory path (``extract_planes`` on
arrays), the streamed file path (``lvlgpu planes`` on a binary PLY: chunks and scatter-adds on
the backend), a rotary scan's cloud file with frame/row (read whole, scan normals) and
``--scheduler`` (a Dask LocalCluster). Each planes.json is compared with numpy's byte for byte
(every sum is exact, so any backend's order of additions gives the same bits); numpy's own is
checked against the simulator's truth, so equal outputs are not equal empty outputs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import installed_backends
from lvlgpu.cli.main import main
from lvlgpu.config import LevelSettings
from lvlgpu.io.clouds import write_cloud
from lvlgpu.planes.extract import extract_planes

BACKENDS = [b for b in ("torch", "jax") if b in installed_backends()]


@pytest.fixture(scope="module")
def clouds(tmp_path_factory):
    """(room arrays, room.ply, scan.ply with frame/row): the moved box room and a rotary scan."""
    from lvlgpu.sim import sample_room_cloud
    from lvlgpu.sim.atlanta import rigid_move
    from lvlgpu.sim.lines import at_head, scan_lines
    from lvlgpu.sim.room import box_room
    from lvlgpu.sim.scan import sim_config

    root = tmp_path_factory.mktemp("backends")
    move = rigid_move((0.3, -0.5, 0.8), 37.0, (12.0, -3.0, 1.5))
    pts, cols, truth = sample_room_cloud(80_000, yaw_deg=23.0, tilt_deg=4.0, noise_m=0.002, seed=4, move=move)
    pts = pts.astype(np.float32)
    write_cloud(root / "room.ply", pts, cols)
    lines = scan_lines(box_room(), at_head(sim_config(), (2.3, 1.7, 1.4), 17.0), seed=2)
    write_cloud(root / "scan.ply", lines.points.astype(np.float32), extra={"frame": lines.frame, "row": lines.row})
    return (pts, cols, truth), root / "room.ply", root / "scan.ply"


def _planes_json(cloud, out, *args) -> bytes:
    assert main(["-q", "planes", str(cloud), "-o", str(out), "--no-report", "--no-preview",
                 "--chunk-points", "30000", *args]) == 0
    return (out / "planes.json").read_bytes()


@pytest.fixture(scope="module")
def numpy_outputs(clouds, tmp_path_factory):
    (pts, cols, truth), room, scan = clouds
    root = tmp_path_factory.mktemp("numpy")
    memory = extract_planes(pts, cols).to_json()
    found = 0
    for t in truth["planes"]:
        n = np.asarray(t["normal"])
        found += any(abs(float(np.dot(r["normal"], n))) > math.cos(math.radians(1.0)) for r in memory["planes"])
    assert len(memory["planes"]) == 7 and found >= 6
    files = {"room": _planes_json(room, root / "room"), "scan": _planes_json(scan, root / "scan")}
    assert len(json.loads(files["scan"])["planes"]) >= 4
    return memory, files


@pytest.mark.parametrize("backend", BACKENDS)
def test_in_memory(clouds, numpy_outputs, backend):
    (pts, cols, _), _, _ = clouds
    got = extract_planes(pts, cols, settings=LevelSettings(backend=backend)).to_json()
    assert json.dumps(got) == json.dumps(numpy_outputs[0])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("path", ["room", "scan"])
def test_cloud_files(clouds, numpy_outputs, tmp_path, backend, path):
    """The streamed file (room.ply: chunks) and the scan's cloud (scan.ply, frame/row: read whole)."""
    cloud = clouds[1] if path == "room" else clouds[2]
    assert _planes_json(cloud, tmp_path / "out", "--backend", backend) == numpy_outputs[1][path]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["numpy"] + BACKENDS)
def test_scheduler(clouds, numpy_outputs, tmp_path, backend):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        got = _planes_json(clouds[1], tmp_path / "out", "--backend", backend, "--scheduler",
                           cluster.scheduler_address)
    assert got == numpy_outputs[1]["room"]
