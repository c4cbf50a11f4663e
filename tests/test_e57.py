"""E57 in and out (io/e57.py): the real pumpA scan against pye57's own reader and a PLY of the same
points, a two-station file whose second station is stored in its own frame, spherical scans with
16-bit colour and invalid points, libE57Format's malformed fixtures (one crashes pye57), and
merged.e57 of ``lvlgpu register`` read back by pye57 with its poses.

pumpA.e57 and bad/*.e57 come from ../shared/data/real/e57 (licences in its README.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pye57 = pytest.importorskip("pye57")
libe57 = pye57.libe57

from lvlgpu.cli.main import main  # noqa: E402
from lvlgpu.errors import InputError  # noqa: E402
from lvlgpu.io.clouds import read_cloud, write_cloud  # noqa: E402
from lvlgpu.io.e57 import (E57Scan, colours_to_uint8, e57_count, iter_e57_chunks,  # noqa: E402
                           matrix_quaternion, quaternion_matrix, read_e57_scans, write_e57)

# min-area 0.3 m^2 gives pumpA eight planes (floor, plinth top, panels, walls); the default 1 m^2 one.
PLANE_ARGS = ["--min-area", "0.3", "--no-report", "--no-preview"]


@pytest.fixture(scope="module")
def pump(real_data) -> Path:
    return real_data / "e57" / "pumpA.e57"


@pytest.fixture(scope="module")
def pump_oracle(pump):
    """pumpA as pye57 reads it in-process (its own reader is the oracle): xyz, rgb, intensity."""
    d = pye57.E57(str(pump)).read_scan(0, intensity=True, colors=True)
    xyz = np.stack([d["cartesianX"], d["cartesianY"], d["cartesianZ"]], axis=1)
    rgb = np.stack([d["colorRed"], d["colorGreen"], d["colorBlue"]], axis=1)
    return xyz, rgb, d["intensity"]


def rotation(yaw_deg: float, tilt_deg: float) -> np.ndarray:
    """R_z(yaw) R_x(tilt)."""
    a, b = np.radians(yaw_deg), np.radians(tilt_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return rz @ rx


STATION_POSE = np.eye(4)
STATION_POSE[:3, :3] = rotation(30.0, 2.0)
STATION_POSE[:3, 3] = [1.5, 0.0, 0.0]


def planes_of(cloud: Path, out: Path) -> list[dict]:
    assert main(["-q", "planes", str(cloud), "-o", str(out), *PLANE_ARGS]) == 0
    return json.loads((out / "planes.json").read_text())["planes"]


def assert_same_planes(got: list[dict], want: list[dict]) -> None:
    """Same count; each plane's normal within 0.05 deg, offset within 2 mm, area within 1 %."""
    assert len(got) == len(want) >= 5
    for p in want:
        n = np.asarray(p["normal"])
        best = min(got, key=lambda q: np.degrees(np.arccos(np.clip(abs(np.dot(q["normal"], n)), -1, 1)))
                   + abs(q["offset_m"] * np.sign(np.dot(q["normal"], n)) - p["offset_m"]) * 1e3)
        sign = np.sign(np.dot(best["normal"], n))
        angle = np.degrees(np.arccos(np.clip(np.dot(best["normal"], n) * sign, -1, 1)))
        assert angle <= 0.05, (p, best)
        assert abs(best["offset_m"] * sign - p["offset_m"]) <= 2e-3, (p, best)
        assert abs(best["area_m2"] - p["area_m2"]) <= 0.01 * p["area_m2"], (p, best)


def test_read_matches_pye57(pump, pump_oracle):
    xyz, rgb, intensity = pump_oracle
    cloud = read_cloud(pump)
    assert cloud.points.dtype == np.float64 and len(cloud) == 155_201
    np.testing.assert_array_equal(cloud.points, xyz)
    np.testing.assert_array_equal(cloud.colors, rgb)
    np.testing.assert_array_equal(cloud.extra["intensity"], intensity.astype(np.float32))
    assert cloud.skipped_invalid == 0


def test_chunks_are_the_cloud(pump, pump_oracle):
    chunks = list(iter_e57_chunks(pump, chunk_points=40_000))
    assert [len(c) for c in chunks] == [40_000, 40_000, 40_000, 35_201]
    assert [c.start for c in chunks] == [0, 40_000, 80_000, 120_000]
    assert all(c.points.dtype == np.float64 and c.colors.dtype == np.uint8 for c in chunks)
    np.testing.assert_array_equal(np.concatenate([c.points for c in chunks]), pump_oracle[0])
    np.testing.assert_array_equal(np.concatenate([c.colors for c in chunks]), pump_oracle[1])
    assert e57_count(pump) == 155_201
    with pytest.raises(InputError, match="chunk_points"):
        next(iter_e57_chunks(pump, chunk_points=0))


def assert_rows(path: Path, cloud, start: int, stop: int | None) -> None:
    """Rows [start, stop) by chunks: contiguous, and (no invalid points here) the cloud's rows."""
    chunks = list(iter_e57_chunks(path, chunk_points=30_000, start=start, stop=stop))
    stop = e57_count(path) if stop is None else stop
    assert chunks[0].start == start and sum(c.rows for c in chunks) == stop - start
    assert all(a.start + a.rows == b.start for a, b in zip(chunks, chunks[1:]))
    np.testing.assert_array_equal(np.concatenate([c.points for c in chunks]), cloud.points[start:stop])


@pytest.mark.slow
def test_planes_same_as_ply_and_two_stations(pump, pump_oracle, tmp_path):
    xyz, rgb, intensity = pump_oracle
    ply = tmp_path / "pump.ply"
    write_cloud(ply, xyz, rgb)
    want = planes_of(ply, tmp_path / "ply")
    assert_same_planes(planes_of(pump, tmp_path / "e57"), want)

    # Two stations: the second half stored in its own frame, placed by its pose.
    half = len(xyz) // 2
    two = tmp_path / "two.e57"
    write_e57(two, [E57Scan(xyz[:half], rgb[:half], intensity[:half], None, "a"),
                    E57Scan(xyz[half:], rgb[half:], intensity[half:], STATION_POSE, "b")])
    raw = pye57.E57(str(two))
    local = raw.read_scan_raw(1)
    stored = np.stack([local["cartesianX"], local["cartesianY"], local["cartesianZ"]], axis=1)
    expect_local = (xyz[half:] - STATION_POSE[:3, 3]) @ STATION_POSE[:3, :3]
    np.testing.assert_allclose(stored, expect_local, atol=1e-9)  # truly in its own frame
    assert np.abs(stored - xyz[half:]).max() > 1.0
    np.testing.assert_allclose(raw.get_header(1).rotation_matrix, STATION_POSE[:3, :3], atol=1e-12)
    cloud = read_cloud(two)
    np.testing.assert_array_equal(cloud.extra["scan"], np.repeat([0, 1], [half, len(xyz) - half]))
    for start, stop in ((0, None), (50_000, 120_000), (half - 5, half + 5), (half + 1, None)):
        assert_rows(two, cloud, start, stop)
    assert_same_planes(planes_of(two, tmp_path / "two"), want)


def _write_spherical(path: Path, rae: np.ndarray, rgb16: np.ndarray, state: np.ndarray, pose) -> None:
    """A spherical scan with 16-bit colour and invalid states, written with libE57 directly."""
    imf = libe57.ImageFile(str(path), "w")
    root = imf.root()
    imf.extensionsAdd("", libe57.E57_V1_0_URI)
    root.set("formatName", libe57.StringNode(imf, "ASTM E57 3D Imaging Data File"))
    root.set("guid", libe57.StringNode(imf, "{00000000-0000-0000-0000-000000000001}"))
    root.set("versionMajor", libe57.IntegerNode(imf, 1))
    root.set("versionMinor", libe57.IntegerNode(imf, 0))
    data3d = libe57.VectorNode(imf, True)
    root.set("data3D", data3d)
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, "{00000000-0000-0000-0000-000000000002}"))
    q, t = matrix_quaternion(pose[:3, :3]), pose[:3, 3]
    p, rot, tr = libe57.StructureNode(imf), libe57.StructureNode(imf), libe57.StructureNode(imf)
    for k, v in zip("wxyz", q):
        rot.set(k, libe57.FloatNode(imf, float(v)))
    for k, v in zip("xyz", t):
        tr.set(k, libe57.FloatNode(imf, float(v)))
    p.set("rotation", rot)
    p.set("translation", tr)
    scan.set("pose", p)
    limits = libe57.StructureNode(imf)
    proto = libe57.StructureNode(imf)
    for name in ("sphericalRange", "sphericalAzimuth", "sphericalElevation"):
        proto.set(name, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -1e9, 1e9))
    for c in ("Red", "Green", "Blue"):
        proto.set(f"color{c}", libe57.IntegerNode(imf, 0, 0, 65535))
        limits.set(f"color{c}Minimum", libe57.IntegerNode(imf, 0))
        limits.set(f"color{c}Maximum", libe57.IntegerNode(imf, 65535))
    proto.set("sphericalInvalidState", libe57.IntegerNode(imf, 0, 0, 2))
    scan.set("colorLimits", limits)
    points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
    scan.set("points", points)
    data3d.append(scan)
    cols = {"sphericalRange": rae[:, 0].copy(), "sphericalAzimuth": rae[:, 1].copy(),
            "sphericalElevation": rae[:, 2].copy(), "colorRed": rgb16[:, 0].astype(np.uint16),
            "colorGreen": rgb16[:, 1].astype(np.uint16), "colorBlue": rgb16[:, 2].astype(np.uint16),
            "sphericalInvalidState": state.astype(np.int8)}
    bufs = libe57.VectorSourceDestBuffer()
    for name, a in cols.items():
        bufs.append(libe57.SourceDestBuffer(imf, name, a, len(a), True, True))
    w = points.writer(bufs)
    w.write(len(rae))
    w.close()
    imf.close()


def test_spherical_16bit_colour_and_invalid_points(pump_oracle, tmp_path):
    xyz, rgb, _ = pump_oracle
    local = xyz[:5000]
    r = np.linalg.norm(local, axis=1)
    rae = np.stack([r, np.arctan2(local[:, 1], local[:, 0]), np.arcsin(local[:, 2] / r)], axis=1)
    state = np.zeros(len(rae), np.int8)
    state[::7] = 2  # no return: range garbage
    state[3::11] = 1  # direction only
    rae[state != 0, 0] = 1e6
    f = tmp_path / "sph.e57"
    _write_spherical(f, rae, rgb[:5000].astype(np.uint16) * 257, state, STATION_POSE)
    cloud = read_cloud(f)
    keep = state == 0
    want = local[keep] @ STATION_POSE[:3, :3].T + STATION_POSE[:3, 3]
    np.testing.assert_allclose(cloud.points, want, atol=1e-9)
    np.testing.assert_array_equal(cloud.colors, rgb[:5000][keep])  # 16-bit scaled, not wrapped
    assert cloud.skipped_invalid == int((~keep).sum())
    chunks = list(iter_e57_chunks(f, chunk_points=999))
    assert sum(c.rows for c in chunks) == len(rae) and sum(c.skipped_nonfinite for c in chunks) == (~keep).sum()
    np.testing.assert_array_equal(np.concatenate([c.points for c in chunks]), cloud.points)


def test_colour_scaling():
    raw = np.array([[0, 255, 65535], [128, 1, 257]], np.float32)
    np.testing.assert_array_equal(colours_to_uint8(raw, [[0, 255], [0, 255], [0, 65535]]),
                                  [[0, 255, 255], [128, 1, 1]])
    np.testing.assert_array_equal(colours_to_uint8(np.array([[0.5, 1.0, 0.0]], np.float32),
                                                   [[0, 1], [0, 1], [0, 1]]), [[128, 255, 0]])


def test_quaternions_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        r = quaternion_matrix(q)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(quaternion_matrix(matrix_quaternion(r)), r, atol=1e-12)
    # pye57's own convention (pyquaternion) as the oracle
    from pyquaternion import Quaternion

    q = np.array([0.9, 0.1, -0.3, 0.2])
    np.testing.assert_allclose(quaternion_matrix(q), Quaternion(q / np.linalg.norm(q)).rotation_matrix,
                               atol=1e-12)


@pytest.fixture(scope="module")
def bad_files(real_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    files = sorted((real_data / "e57" / "bad").glob("*.e57"))
    assert {f.stem for f in files} >= {"NoPrototype", "InvalidCVHeader", "InvalidFileLength", "ZeroPoints"}
    data = (real_data / "e57" / "pumpA.e57").read_bytes()
    for name, blob in (("truncated", data[:len(data) // 3]), ("zero-bytes", b""),
                       ("header-only", data[:48]), ("not-e57", b"ply\nformat ascii 1.0\n" * 200)):
        (root / f"{name}.e57").write_bytes(blob)
        files.append(root / f"{name}.e57")
    return files


def test_bad_files_exit_2_naming_the_file(bad_files, tmp_path):
    """As a user runs it: a subprocess, so a crash of pye57 would show here."""
    for f in bad_files:
        out = tmp_path / f.stem
        proc = subprocess.run([sys.executable, "-m", "lvlgpu.cli.main", "planes", str(f), "-o", str(out)],
                              capture_output=True, text=True, timeout=120)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, (f, proc.stderr)
        assert len(lines) == 1 and str(f) in lines[0] and "Traceback" not in proc.stderr, proc.stderr
        assert not out.exists()


def test_bad_files_in_process(bad_files):
    for f in bad_files:
        with pytest.raises(InputError) as info:
            read_e57_scans(f)
        assert info.value.path == str(f)
    crashed = [f for f in bad_files if f.stem == "NoPrototype"][0]
    with pytest.raises(InputError, match="crashed"):
        read_cloud(crashed)


def test_write_cloud_e57_round_trip(pump_oracle, tmp_path):
    xyz, rgb, intensity = pump_oracle
    f = tmp_path / "one.e57"
    write_cloud(f, xyz[:1000], rgb[:1000], extra={"intensity": intensity[:1000]})
    back = read_cloud(f)
    np.testing.assert_array_equal(back.points, xyz[:1000])
    np.testing.assert_array_equal(back.colors, rgb[:1000])
    with pytest.raises(InputError, match=r"scans\[0\]"):
        write_e57(tmp_path / "bad.e57", [E57Scan(np.zeros((3, 2)))])
    assert not (tmp_path / "bad.e57").exists()


def test_register_e57_scans_and_merged_e57(pump_oracle, tmp_path):
    """Each scan of an E57 is one position, its pose the prior; merged.e57 holds one scan per
    position, in its own frame with its pose, and pye57 reads it back in the reference frame."""
    xyz, rgb, _ = pump_oracle
    two = tmp_path / "stations.e57"
    a, b = slice(0, None, 2), slice(1, None, 2)  # interleaved: the two stations overlap fully
    write_e57(two, [E57Scan(xyz[a], rgb[a], None, None, "a"), E57Scan(xyz[b], rgb[b], None, STATION_POSE, "b")])
    out = tmp_path / "reg"
    assert main(["-q", "register", str(two), "-o", str(out)]) == 0
    doc = json.loads((out / "registration.json").read_text())
    assert [i["path"] for i in doc["inputs"]] == [f"{two}#0", f"{two}#1"]
    m = np.asarray(doc["inputs"][1]["matrix"])  # the prior was right: the correction is tiny
    assert np.degrees(np.arccos(np.clip((np.trace(m[:3, :3]) - 1) / 2, -1, 1))) < 0.1
    assert np.linalg.norm(m[:3, 3]) < 5e-3

    merged = pye57.E57(str(out / "merged.e57"))
    assert merged.scan_count == 2
    header = merged.get_header(1)
    own = m @ STATION_POSE  # the scan keeps its own frame; its pose now goes to the reference
    np.testing.assert_allclose(header.rotation_matrix, own[:3, :3], atol=1e-9)
    np.testing.assert_allclose(header.translation, own[:3, 3], atol=1e-9)
    raw = merged.read_scan_raw(1)
    stored = np.stack([raw["cartesianX"], raw["cartesianY"], raw["cartesianZ"]], axis=1)
    np.testing.assert_allclose(stored, (xyz[b] - STATION_POSE[:3, 3]) @ STATION_POSE[:3, :3], atol=1e-9)
    placed = merged.read_scan(1, colors=True)  # pye57 applies the pose itself
    got = np.stack([placed["cartesianX"], placed["cartesianY"], placed["cartesianZ"]], axis=1)
    np.testing.assert_allclose(got, xyz[b] @ m[:3, :3].T + m[:3, 3], atol=1e-9)
    np.testing.assert_array_equal(placed["colorGreen"], rgb[b][:, 1])
    assert np.abs(got - xyz[b]).max() < 1e-2


def test_damaged_files_never_escape_as_anything_but_input_error(pump, tmp_path):
    """Flipped bytes, a zeroed page, a damaged XML section: the read succeeds (the damage hit the
    embedded JPEG, which is not read) or raises InputError naming the file; never a crash or a hang."""
    data = pump.read_bytes()
    rng = np.random.default_rng(7)
    refused = 0
    for i in range(6):
        d = bytearray(data)
        if i % 3 == 0:
            for p in rng.integers(0, len(d), 20):
                d[p] ^= 0xFF
        elif i % 3 == 1:
            p = int(rng.integers(0, len(d) - 4096))
            d[p:p + 4096] = bytes(4096)
        else:
            d[len(d) - int(rng.integers(1, 60_000))] ^= 0x55
        f = tmp_path / f"damaged-{i}.e57"
        f.write_bytes(bytes(d))
        try:
            assert len(read_cloud(f)) == 155_201
        except InputError as exc:
            assert exc.path == str(f)
            refused += 1
    assert refused >= 1


def test_without_pye57_the_extra_is_named(pump, tmp_path, monkeypatch):
    import os

    fake = tmp_path / "site" / "pye57"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('pye57 is not installed here')\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(fake.parent), os.environ.get("PYTHONPATH", "")]))
    with pytest.raises(InputError, match=r"lvlgpu\[e57\]") as info:
        read_cloud(pump)  # the child cannot import pye57
    assert info.value.path == str(pump)
    monkeypatch.setitem(sys.modules, "pye57", None)
    with pytest.raises(InputError, match=r"lvlgpu\[e57\]"):
        write_cloud(tmp_path / "x.e57", np.zeros((3, 3)))
    assert not (tmp_path / "x.e57").exists()
