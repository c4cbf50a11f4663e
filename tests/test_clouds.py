"""Cloud I/O: round trips, property order, the real PCL/Ciclop clouds, and the bad-input table."""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from lvlgpu.errors import InputError
from lvlgpu.io import clouds as clouds_mod
from lvlgpu.io.clouds import read_cloud, write_cloud
from lvlgpu.io.pcd import CorruptLZF, lzf_compress, lzf_decompress

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
N = 500


def _open3d():
    try:
        import open3d
    except Exception:  # noqa: BLE001 - open3d fails to import in many ways (libusb, GL)
        pytest.skip("open3d does not import here")
    return open3d


def _laspy_or_skip():
    pytest.importorskip("laspy")


@pytest.fixture(scope="module")
def sample():
    rng = np.random.default_rng(3)
    points = (rng.normal(size=(N, 3)) * 4).astype(np.float32)
    # LAS stores integers times 2**-13 m: multiples of 2**-10 survive exactly.
    las_points = np.round(points * 1024) / 1024
    colors = rng.integers(0, 256, (N, 3), dtype=np.uint8)
    extra = {"frame": rng.integers(0, 180, N).astype(np.int32),
             "row": rng.integers(0, 486, N).astype(np.int32),
             "ppx": rng.random(N).astype(np.float32) * 300,
             "reliable": (rng.random(N) > 0.3).astype(np.uint8)}
    return points, las_points, colors, extra


ROUND_TRIPS = [  # (suffix, write kwargs, keeps extra, points dtype read back)
    (".ply", {}, True, np.float32),
    (".ply", {"binary": False}, True, np.float32),
    (".pcd", {}, True, np.float32),
    (".pcd", {"binary": False}, True, np.float32),
    (".pcd", {"compressed": True}, True, np.float32),
    (".xyz", {}, False, np.float64),
    (".txt", {}, False, np.float64),
    (".npy", {}, True, np.float32),
    (".las", {}, True, np.float64),
    (".laz", {}, True, np.float64),
]


@pytest.mark.parametrize("suffix,kwargs,keeps_extra,dtype", ROUND_TRIPS,
                         ids=[f"{s}{''.join(k)}" for s, k, _, _ in ROUND_TRIPS])
def test_round_trip_keeps_points_colours_extra(tmp_path, sample, suffix, kwargs, keeps_extra,
                                               dtype):
    points, las_points, colors, extra = sample
    if suffix in (".las", ".laz"):
        _laspy_or_skip()
        points = las_points
    path = tmp_path / f"cloud{suffix}"
    write_cloud(path, points, colors, extra=extra if keeps_extra else None, **kwargs)
    cloud = read_cloud(path)
    assert cloud.points.dtype == dtype
    assert cloud.skipped_nonfinite == 0
    # Text keeps float32 values to 9 digits: they come back exactly after the cast to float32.
    np.testing.assert_array_equal(cloud.points.astype(np.float32), points)
    np.testing.assert_array_equal(cloud.colors, colors)
    if keeps_extra:
        assert list(cloud.extra) == list(extra)
        for name, arr in extra.items():
            assert cloud.extra[name].dtype == arr.dtype, name
            np.testing.assert_array_equal(cloud.extra[name], arr)
    assert not list(tmp_path.glob(".*.tmp")), "temporary file left behind"


@pytest.mark.parametrize("suffix", [".npy", ".xyz", ".pcd"])
def test_float64_round_trip_is_exact(tmp_path, suffix):
    pts = np.random.default_rng(1).normal(size=(50, 3)) * 1e3
    write_cloud(tmp_path / f"c{suffix}", pts)
    cloud = read_cloud(tmp_path / f"c{suffix}")
    assert cloud.points.dtype == np.float64 and cloud.colors is None
    np.testing.assert_array_equal(cloud.points, pts)


def test_binary_ply_layout_is_the_convention(tmp_path, sample):
    points, _, colors, extra = sample
    write_cloud(tmp_path / "c.ply", points, colors, extra={"frame": extra["frame"]})
    raw = (tmp_path / "c.ply").read_bytes()
    head, body = raw.split(b"end_header\n")
    assert head.decode().splitlines()[1] == "format binary_little_endian 1.0"
    props = [ln.split()[1:] for ln in head.decode().splitlines() if ln.startswith("property")]
    assert props == [["float", "x"], ["float", "y"], ["float", "z"], ["uchar", "red"],
                     ["uchar", "green"], ["uchar", "blue"], ["int", "frame"]]
    assert len(body) == N * (12 + 3 + 4)
    x0, y0, z0, r0, g0, b0, f0 = struct.unpack("<fffBBBi", body[:19])
    assert (x0, y0, z0) == tuple(points[0].tolist())
    assert (r0, g0, b0, f0) == (*colors[0].tolist(), int(extra["frame"][0]))


def _handmade_ply(fmt: str) -> bytes:
    """Vertices with properties out of order, a double, float colours, a face element first."""
    header = (f"ply\nformat {fmt} 1.0\ncomment hand-made\nelement face 2\n"
              "property list uchar int vertex_indices\nelement vertex 3\nproperty float blue\n"
              "property double z\nproperty uchar red\nproperty float x\nproperty float green\n"
              "property short y\nproperty float nx\nend_header\n")
    rows = [(0.0, 1.5, 255, -2.0, 1.0, 7, 0.25), (1.0, -3.25, 0, 0.5, 0.5, -8, 0.5),
            (0.5, 1e-3, 128, 4.0, 0.0, 0, 1.0)]
    faces = [[0, 1, 2], [2, 1, 0, 1]]
    if fmt == "ascii":
        body = "".join(f"{len(f)} " + " ".join(map(str, f)) + "\n" for f in faces)
        body += "".join(" ".join(repr(v) for v in r) + "\n" for r in rows)
        return (header + body).encode()
    o = "<" if fmt == "binary_little_endian" else ">"
    body = b"".join(struct.pack(f"{o}B{len(f)}i", len(f), *f) for f in faces)
    body += b"".join(struct.pack(f"{o}fdBffhf", *r) for r in rows)
    return header.encode() + body


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_properties_in_any_order(tmp_path, fmt):
    path = tmp_path / "hand.ply"
    path.write_bytes(_handmade_ply(fmt))
    cloud = read_cloud(path)
    assert cloud.points.dtype == np.float64  # z is double, y short
    np.testing.assert_array_equal(cloud.points, [[-2.0, 7, 1.5], [0.5, -8, -3.25], [4.0, 0, 1e-3]])
    # red is uchar with float green/blue: green/blue 0..1 scale by 255, red stays as is.
    np.testing.assert_array_equal(cloud.colors[:, 0], [255, 0, 128])
    np.testing.assert_array_equal(cloud.colors[:, 1:], [[255, 0], [128, 255], [0, 128]])
    assert list(cloud.extra) == ["nx"] and cloud.extra["nx"].dtype == np.float32
    np.testing.assert_array_equal(cloud.extra["nx"], [0.25, 0.5, 1.0])


def test_ply_diffuse_colour_names_and_ushort(tmp_path):
    path = tmp_path / "d.ply"
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\n"
              "property float y\nproperty float z\nproperty ushort diffuse_red\n"
              "property ushort diffuse_green\nproperty ushort diffuse_blue\nend_header\n")
    body = struct.pack("<fffHHHfffHHH", 1, 2, 3, 65535, 0, 32768, 4, 5, 6, 257, 514, 1000)
    path.write_bytes(header.encode() + body)
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.colors, [[255, 0, 128], [1, 2, 4]])


def test_nonfinite_points_are_skipped_and_counted(tmp_path, sample):
    points, _, colors, extra = sample
    bad = points.copy()
    bad[[3, 10, 11], [0, 1, 2]] = [np.nan, np.inf, -np.inf]
    write_cloud(tmp_path / "n.ply", bad, colors, extra=extra)
    cloud = read_cloud(tmp_path / "n.ply")
    keep = np.setdiff1d(np.arange(N), [3, 10, 11])
    assert cloud.skipped_nonfinite == 3 and len(cloud) == N - 3
    np.testing.assert_array_equal(cloud.points, points[keep])
    np.testing.assert_array_equal(cloud.colors, colors[keep])
    np.testing.assert_array_equal(cloud.extra["frame"], extra["frame"][keep])
    whole = read_cloud(tmp_path / "n.ply", skip_nonfinite=False)
    assert whole.skipped_nonfinite == 0 and len(whole) == N


def test_lzf_hand_checked_stream():
    # literal run "abc" (ctrl 2), then a back reference: length 6 (ctrl (6-2)<<5), offset 3.
    stream = bytes([2]) + b"abc" + bytes([4 << 5, 2])
    assert lzf_decompress(stream, 9) == b"abcabcabc"
    # long back reference: ctrl 7<<5, extra length byte 20 -> 7 + 20 + 2 = 29 bytes, offset 1.
    assert lzf_decompress(bytes([0]) + b"z" + bytes([7 << 5, 20, 0]), 30) == b"z" * 30
    with pytest.raises(CorruptLZF):
        lzf_decompress(bytes([4 << 5, 2]), 6)  # refers before the start
    with pytest.raises(CorruptLZF):
        lzf_decompress(bytes([5]) + b"ab", 6)  # literal past the end


def test_lzf_compress_round_trip_and_compresses_runs():
    rng = np.random.default_rng(0)
    nan_rows = np.full(10_000, np.nan, np.float32).tobytes()
    for data in (b"", b"x", rng.bytes(1000), nan_rows, rng.bytes(77) + nan_rows + b"\0" * 301,
                 np.repeat(rng.integers(0, 3, 2000, dtype=np.uint8), 5).tobytes()):
        comp = lzf_compress(data)
        assert lzf_decompress(comp, len(data)) == data
        assert len(comp) <= len(data) + len(data) // 32 + 1
    assert len(lzf_compress(nan_rows)) < len(nan_rows) / 50


# --- the real clouds -------------------------------------------------------------------------

def _real(rel: str) -> Path:
    path = REAL / rel
    if not path.is_file():
        pytest.skip(f"{path} is not present")
    return path


@pytest.fixture(scope="module")
def office():
    return read_cloud(_real("pcl/office1.pcd"))


def test_office1_pcd_hand_checked(office):
    assert office.points.dtype == np.float32
    assert len(office) == 254_456 and office.skipped_nonfinite == 307_200 - 254_456
    np.testing.assert_allclose(office.points[0], [-2.240013, -1.681871, 3.907], atol=1e-6)
    np.testing.assert_array_equal(office.colors[0], [166, 157, 147])
    np.testing.assert_allclose(office.points.mean(axis=0, dtype=np.float64),
                               [-0.18206014, -0.12016793, 4.01020457], atol=1e-7)
    np.testing.assert_allclose(office.colors.mean(axis=0), [164.78842315, 152.44433615,
                                                            151.29387792], atol=1e-7)
    assert office.extra == {}


def test_room_scan1_pcd_hand_checked():
    room = read_cloud(_real("pcl/room_scan1.pcd"))
    assert len(room) == 112_586 and room.skipped_nonfinite == 0 and room.colors is None
    np.testing.assert_allclose(room.points[0], [0.1071819, 0.05294582, 1.685766], atol=1e-6)


def test_ciclop_ply_reads():
    cloud = read_cloud(_real("ciclop/horus-laser-pc.ply"))
    assert len(cloud) == 5975 and cloud.points.dtype == np.float32
    np.testing.assert_allclose(cloud.points[0], [35.072002, 0.17136051, 245.90233], rtol=1e-7)
    np.testing.assert_array_equal(cloud.colors[0], [255, 0, 0])


@pytest.mark.parametrize("rel", ["pcl/office1.pcd", "pcl/room_scan1.pcd",
                                 "ciclop/horus-laser-pc.ply"])
def test_real_clouds_match_open3d(rel):
    path = _real(rel)
    o3d = _open3d()
    ref = o3d.io.read_point_cloud(str(path), remove_nan_points=True, remove_infinite_points=True)
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, np.asarray(ref.points))
    if cloud.colors is not None:
        np.testing.assert_array_equal(cloud.colors, np.round(np.asarray(ref.colors) * 255))


@pytest.mark.parametrize("suffix,kwargs", [(".ply", {}), (".ply", {"binary": False}),
                                           (".pcd", {}), (".pcd", {"binary": False}),
                                           (".pcd", {"compressed": True})])
def test_open3d_reads_what_we_write(tmp_path, office, suffix, kwargs):
    o3d = _open3d()
    pts, cols = office.points[::7], office.colors[::7]
    path = tmp_path / f"o{suffix}"
    write_cloud(path, pts, cols, **kwargs)
    ref = o3d.io.read_point_cloud(str(path))
    # Open3D parses ascii as double: the 9-digit text gives the float32 values after a cast.
    np.testing.assert_array_equal(np.asarray(ref.points).astype(np.float32), pts)
    np.testing.assert_array_equal(np.round(np.asarray(ref.colors) * 255), cols)


def test_office1_rewritten_compressed_is_identical_and_smaller(tmp_path):
    whole = read_cloud(_real("pcl/office1.pcd"), skip_nonfinite=False)
    write_cloud(tmp_path / "c.pcd", whole.points, whole.colors, compressed=True)
    write_cloud(tmp_path / "b.pcd", whole.points, whole.colors)
    again = read_cloud(tmp_path / "c.pcd", skip_nonfinite=False)
    np.testing.assert_array_equal(again.points, whole.points)
    np.testing.assert_array_equal(again.colors, whole.colors)
    assert (tmp_path / "c.pcd").stat().st_size < 0.9 * (tmp_path / "b.pcd").stat().st_size


# --- the bad-input table (docs/formats.md lists the same rows) -----------------------------------

PLY_HEAD = ("ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n"
            "property float y\nproperty float z\nend_header\n")


def _ply(n_header: int, n_body: int) -> bytes:
    return PLY_HEAD.format(n=n_header).encode() + np.ones((n_body, 3), "<f4").tobytes()


def _pcd(data: str = "binary", *, fields="x y z", size="4 4 4", type_="F F F", count="1 1 1",
         width=4, height=1, points=None, body: bytes | None = None) -> bytes:
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\n"
            f"COUNT {count}\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {width * height if points is None else points}\n")
    if data is not None:
        head += f"DATA {data}\n"
    if body is None:
        body = np.arange(12, dtype="<f4").tobytes()
    return head.encode() + body


def _compressed(payload: bytes, usize: int | None = None) -> bytes:
    data = lzf_compress(payload)
    return struct.pack("<II", len(data), len(payload) if usize is None else usize) + data


_GOOD_SOA = np.arange(12, dtype="<f4").tobytes()
_NPY_HEADER = b"\x93NUMPY\x01\x00v\x00{'descr': '<f4', 'fortran_order': False, 'shape': (1000, 3), }"

BAD_INPUTS = [  # (id, file name, content or None for "do not create", expected message part)
    ("empty-ply", "c.ply", b"", "empty file"),
    ("missing", "nope.ply", None, "no such file"),
    ("unknown-suffix", "c.abc", b"1 2 3\n", "unknown cloud format '.abc'"),
    ("no-suffix", "cloud", b"1 2 3\n", "unknown cloud format '(no suffix)'"),
    ("ply-no-magic", "c.ply", b"plx\nformat ascii 1.0\nend_header\n", "not a PLY file"),
    ("ply-truncated-header", "c.ply", PLY_HEAD.format(n=3).encode()[:60],
     "truncated PLY header"),
    ("ply-bad-format", "c.ply", PLY_HEAD.format(n=3).replace("binary_little_endian",
                                                              "binary_middle").encode(),
     "bad PLY header line 2"),
    ("ply-bad-type", "c.ply", PLY_HEAD.format(n=3).replace("float z", "float128 z").encode(),
     "bad PLY header line 6"),
    ("ply-bad-count", "c.ply", PLY_HEAD.format(n="-5").encode(), "bad PLY header line 3"),
    ("ply-no-format", "c.ply", b"ply\nelement vertex 1\nproperty float x\nend_header\n",
     "no format line"),
    ("ply-no-vertex", "c.ply", b"ply\nformat ascii 1.0\nelement face 0\n"
     b"property list uchar int vertex_indices\nend_header\n", "no vertex element"),
    ("ply-no-z", "c.ply", PLY_HEAD.format(n=1).replace("property float z\n", "").encode()
     + b"\0" * 8, "no 'z' property"),
    ("ply-zero-vertices", "c.ply", _ply(0, 0), "no points (element vertex 0)"),
    ("ply-truncated-body", "c.ply", _ply(1200, 1000), "truncated binary body: 1000 of 1200 "
     "vertices"),
    ("ply-huge-count", "c.ply", _ply(10**12, 10), "truncated binary body: 10 of 1000000000000"),
    ("ply-ascii-truncated", "c.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
     b"property float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n",
     "truncated ascii body: 2 of 3 vertices"),
    ("ply-ascii-words", "c.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
     b"property float y\nproperty float z\nend_header\n1 two 3\n", "bad ascii vertex data"),
    ("ply-ascii-columns", "c.ply", b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
     b"property float y\nproperty float z\nend_header\n1 2 3 4\n1 2 3 4\n",
     "ascii vertex rows have 4 values, the header declares 3"),
    ("ply-ascii-uchar-range", "c.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n"
     b"property float x\nproperty float y\nproperty float z\nproperty uchar red\nend_header\n"
     b"1 2 3 300\n", "property 'red' has a value that is not a u1 integer"),
    ("ply-all-nan", "c.ply", PLY_HEAD.format(n=2).encode()
     + np.full((2, 3), np.nan, "<f4").tobytes(), "no points (all 2 are NaN or infinite)"),
    ("pcd-no-data", "c.pcd", _pcd(None, body=b""), "PCD header has no DATA line"),
    ("pcd-bad-data", "c.pcd", _pcd("binary_zipped"), "unknown DATA 'binary_zipped'"),
    ("pcd-unknown-key", "c.pcd", b"FIELDZ x y z\n" + _pcd(), "unknown PCD header key 'FIELDZ'"),
    ("pcd-lengths", "c.pcd", _pcd(size="4 4"), "FIELDS, SIZE, TYPE and COUNT differ in length"),
    ("pcd-bad-type", "c.pcd", _pcd(type_="F F Q"), "unsupported TYPE Q SIZE 4"),
    ("pcd-bad-size", "c.pcd", _pcd(size="4 4 3"), "unsupported TYPE F SIZE 3"),
    ("pcd-points-mismatch", "c.pcd", _pcd(points=5), "POINTS 5 is not WIDTH x HEIGHT = 4 x 1"),
    ("pcd-bad-width", "c.pcd", _pcd(width="four"), "bad WIDTH 'four'"),
    ("pcd-no-x", "c.pcd", _pcd(fields="a y z"), "no 'x' field"),
    ("pcd-zero-points", "c.pcd", _pcd(width=0, body=b""), "no points (POINTS 0)"),
    ("pcd-truncated-binary", "c.pcd", _pcd(width=10), "truncated binary body: 4 of 10 points"),
    ("pcd-huge-binary", "c.pcd", _pcd(width=10**6, height=10**6),
     "truncated binary body: 4 of 1000000000000 points"),
    ("pcd-ascii-truncated", "c.pcd", _pcd("ascii", body=b"1 2 3\n4 5 6\n"),
     "truncated ascii body: 2 of 4 points"),
    ("pcd-ascii-words", "c.pcd", _pcd("ascii", body=b"1 2 x\n" * 4), "bad ascii point data"),
    ("pcd-compressed-no-sizes", "c.pcd", _pcd("binary_compressed", body=b"\1\0"),
     "truncated binary_compressed data (no size words)"),
    ("pcd-compressed-wrong-size", "c.pcd", _pcd("binary_compressed",
                                                body=_compressed(_GOOD_SOA, 40)),
     "corrupt binary_compressed data (uncompressed size 40, the header implies 48)"),
    ("pcd-compressed-truncated", "c.pcd", _pcd("binary_compressed",
                                               body=_compressed(_GOOD_SOA)[:30]),
     "truncated binary_compressed data: 22 of"),
    ("pcd-compressed-corrupt", "c.pcd", _pcd("binary_compressed", body=struct.pack("<II", 4, 48)
                                             + bytes([0xE0, 200, 0, 0])),
     "corrupt binary_compressed data (back reference before the start"),
    ("pcd-compressed-short", "c.pcd", _pcd("binary_compressed", body=struct.pack("<II", 3, 48)
                                           + bytes([1, 7, 7])),
     "corrupt binary_compressed data (decodes to 2 of the 48 bytes"),
    ("pcd-compressed-ratio", "c.pcd", _pcd("binary_compressed", width=10**6,
                                           body=struct.pack("<II", 4, 12 * 10**6) + b"\0" * 4),
     "cannot decode to 12000000"),
    ("xyz-two-columns", "c.xyz", b"1 2\n3 4\n", "text cloud has 2 columns"),
    ("xyz-ragged", "c.xyz", b"1 2 3\n4 5\n", "bad text cloud"),
    ("xyz-only-comments", "c.xyz", b"# nothing\n\n", "no points (no data lines)"),
    ("xyz-not-utf8", "c.xyz", b"1 2 3\n\xff\xfe\n", "not UTF-8"),
    ("xyz-colour-range", "c.txt", b"1 2 3 10 20 300000\n", "values above 65535"),
    ("npy-not-npy", "c.npy", b"hello world, not an array", "not a .npy file"),
    ("npy-truncated", "c.npy", _NPY_HEADER + b" " * (127 - len(_NPY_HEADER)) + b"\n"
     + b"\0" * 100, "truncated .npy data: 100 of 12000 bytes"),
    ("npy-bad-shape", "c.npy", None, "must be (N, 3) or (N, 6)"),
    ("las-garbage", "c.las", b"LASF" + b"\0" * 50, "cannot read LAS/LAZ"),
]


@pytest.mark.parametrize("name,content,expected", [r[1:] for r in BAD_INPUTS],
                         ids=[r[0] for r in BAD_INPUTS])
def test_bad_input_table(tmp_path, name, content, expected):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    elif name == "c.npy":
        np.save(path, np.zeros((5, 4)))
    if name.endswith(".las"):
        _laspy_or_skip()
    with pytest.raises(InputError) as info:
        read_cloud(path)
    message = str(info.value)
    assert expected in message
    assert message.startswith(str(path)), "the message must name the file first"
    assert "\n" not in message


def test_directory_is_not_a_cloud(tmp_path):
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(InputError, match="not a file"):
        read_cloud(tmp_path / "d.ply")


def test_unreadable_file(tmp_path):
    import os

    path = tmp_path / "locked.ply"
    path.write_bytes(_ply(3, 3))
    path.chmod(0)
    try:
        if os.access(path, os.R_OK):
            pytest.skip("running as root: permissions are not enforced")
        with pytest.raises(InputError, match="cannot read"):
            read_cloud(path)
    finally:
        path.chmod(0o644)


BAD_WRITES = [  # (id, suffix, points, colors, extra, expected)
    ("points-shape", ".ply", np.zeros((4, 2)), None, None, "points: must be an (N, 3)"),
    ("points-empty", ".ply", np.zeros((0, 3)), None, None, "points: no points to write"),
    ("colors-float", ".ply", np.zeros((4, 3)), np.zeros((4, 3)), None, "colors: must be uint8"),
    ("colors-range", ".ply", np.zeros((4, 3)), np.full((4, 3), 256), None, "colors: must be uint8"),
    ("colors-shape", ".ply", np.zeros((4, 3)), np.zeros((3, 3), np.uint8), None,
     "colors: must be (N, 3)"),
    ("extra-length", ".ply", np.zeros((4, 3)), None, {"frame": np.zeros(3, np.int32)},
     "extra['frame']: must be (N,)"),
    ("extra-name", ".pcd", np.zeros((4, 3)), None, {"bad name": np.zeros(4)},
     "extra['bad name']: not a usable property name"),
    ("extra-reserved", ".ply", np.zeros((4, 3)), None, {"red": np.zeros(4)},
     "extra['red']: not a usable property name"),
    ("extra-int64-range", ".ply", np.zeros((4, 3)), None, {"big": np.full(4, 2**40)},
     "extra['big']: int64 values do not fit int32"),
    ("extra-complex", ".npy", np.zeros((4, 3)), None, {"c": np.zeros(4, complex)},
     "extra['c']: dtype complex128 cannot be written"),
    ("unknown-suffix", ".obj", np.zeros((4, 3)), None, None, "unknown cloud format '.obj'"),
    ("las-nan", ".las", np.full((4, 3), np.nan), None, None,
     "points: LAS cannot store NaN or infinite coordinates"),
]


@pytest.mark.parametrize("suffix,points,colors,extra,expected", [r[1:] for r in BAD_WRITES],
                         ids=[r[0] for r in BAD_WRITES])
def test_bad_write_table(tmp_path, suffix, points, colors, extra, expected):
    if suffix == ".las":
        _laspy_or_skip()
    path = tmp_path / f"out{suffix}"
    with pytest.raises(InputError) as info:
        write_cloud(path, points, colors, extra=extra)
    assert expected in str(info.value)
    assert list(tmp_path.iterdir()) == [], "nothing may be left behind"


def test_unwritable_output_folder(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(InputError, match="cannot create folder"):
        write_cloud(tmp_path / "file" / "c.ply", np.zeros((2, 3)))


def test_failed_write_keeps_earlier_file(tmp_path, monkeypatch, sample):
    points, _, colors, _ = sample
    path = tmp_path / "c.ply"
    write_cloud(path, points, colors)
    before = path.read_bytes()

    def disk_full(tmp, *args, **kwargs):
        Path(tmp).write_bytes(b"ply\nhalf")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(clouds_mod, "write_ply", disk_full)
    with pytest.raises(InputError, match="cannot write .No space left on device"):
        write_cloud(path, points[:3])
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.ply"]


def test_missing_laspy_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "laspy", None)  # makes `import laspy` raise ImportError
    (tmp_path / "c.las").write_bytes(b"LASF" + b"\0" * 300)
    with pytest.raises(InputError, match=r"lvlgpu\[las\]"):
        read_cloud(tmp_path / "c.las")
    with pytest.raises(InputError, match=r"lvlgpu\[las\]"):
        write_cloud(tmp_path / "d.laz", np.zeros((2, 3)))
    assert not (tmp_path / "d.laz").exists()


def test_npy_forms(tmp_path):
    six = np.array([[1.0, 2.0, 3.0, 10, 20, 30], [4.0, 5.0, 6.0, 255, 0, 1]])
    np.save(tmp_path / "six.npy", six)
    cloud = read_cloud(tmp_path / "six.npy")
    np.testing.assert_array_equal(cloud.points, six[:, :3])
    np.testing.assert_array_equal(cloud.colors, [[10, 20, 30], [255, 0, 1]])
    rec = np.zeros(2, [("z", ">f8"), ("x", ">f8"), ("y", ">f8"), ("intensity", ">u2")])
    rec["x"], rec["y"], rec["z"], rec["intensity"] = [1, 2], [3, 4], [5, 6], [7, 8]
    np.save(tmp_path / "rec.npy", rec)
    cloud = read_cloud(tmp_path / "rec.npy")
    np.testing.assert_array_equal(cloud.points, [[1, 3, 5], [2, 4, 6]])
    assert cloud.colors is None and cloud.extra["intensity"].tolist() == [7, 8]


def test_xyz_header_commas_and_float_colours(tmp_path):
    path = tmp_path / "c.txt"
    path.write_text("//X,Y,Z,R,G,B\n1.5,2,3,0.0,0.5,1.0\n# a comment\n-1,-2,-3,1,0.25,0\n")
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, [[1.5, 2, 3], [-1, -2, -3]])
    np.testing.assert_array_equal(cloud.colors, [[0, 128, 255], [255, 64, 0]])
