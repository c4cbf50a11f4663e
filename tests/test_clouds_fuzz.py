"""Fuzzing the cloud readers: mutated PLY/PCD files give a Cloud or InputError, nothing else.

LVLGPU_FUZZ_EXAMPLES raises the number of cases per test (scripts/fuzz.sh).
"""

from __future__ import annotations

import os
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lvlgpu.errors import InputError
from lvlgpu.io.clouds import read_cloud, write_cloud
from lvlgpu.io.pcd import CorruptLZF, lzf_compress, lzf_decompress

EXAMPLES = int(os.environ.get("LVLGPU_FUZZ_EXAMPLES", "150"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize="LVLGPU_FUZZ_EXAMPLES" not in
                os.environ, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                   HealthCheck.too_slow])
VARIANTS = [(".ply", {}), (".ply", {"binary": False}), (".pcd", {}), (".pcd", {"binary": False}),
            (".pcd", {"compressed": True})]


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    """Small valid files of each variant: name -> bytes."""
    rng = np.random.default_rng(11)
    points = rng.normal(size=(40, 3)).astype(np.float32)
    points[5:9] = np.nan  # a run of NaN rows, as organised clouds have (back references in LZF)
    colors = rng.integers(0, 256, (40, 3), dtype=np.uint8)
    extra = {"frame": np.arange(40, dtype=np.int32), "ppx": rng.random(40).astype(np.float32)}
    root = tmp_path_factory.mktemp("fuzz")
    out = {}
    for i, (suffix, kwargs) in enumerate(VARIANTS):
        path = root / f"v{i}{suffix}"
        write_cloud(path, points, colors, extra=extra, **kwargs)
        out[f"v{i}{suffix}"] = path.read_bytes()
    return out


NAMES = [f"v{i}{s}" for i, (s, _) in enumerate(VARIANTS)]


def _check(tmp_path, name: str, data: bytes) -> None:
    path = tmp_path / ("m" + name[name.index("."):])
    path.write_bytes(data)
    try:
        cloud = read_cloud(path)
    except InputError as exc:
        assert str(exc).startswith(str(path))
        return
    n = len(cloud.points)
    assert n > 0 and cloud.points.shape == (n, 3) and np.isfinite(cloud.points).all()
    assert cloud.colors is None or (cloud.colors.shape == (n, 3) and cloud.colors.dtype == np.uint8)
    assert all(len(v) == n for v in cloud.extra.values())


@FUZZ
@given(name=st.sampled_from(NAMES), cut=st.floats(0, 1, exclude_max=True))
def test_truncated_files(tmp_path, originals, name, cut):
    data = originals[name]
    _check(tmp_path, name, data[:int(len(data) * cut)])


@FUZZ
@given(name=st.sampled_from(NAMES),
       flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)),
                      min_size=1, max_size=8))
def test_flipped_bytes(tmp_path, originals, name, flips):
    data = bytearray(originals[name])
    for where, value in flips:
        data[int(len(data) * where)] = value
    _check(tmp_path, name, bytes(data))


@FUZZ
@given(name=st.sampled_from(NAMES), which=st.integers(0, 1000),
       value=st.one_of(st.integers(0, 100), st.integers(0, 2**64), st.sampled_from(
           ["-1", "0", "1e9", "nan", "", "x", "4294967297", "18446744073709551616"])))
def test_edited_header_numbers(tmp_path, originals, name, which, value):
    data = originals[name]
    end = data.index(b"end_header\n") if name.endswith(".ply") else data.index(b"DATA")
    head = data[:end]
    numbers = list(re.finditer(rb"\d+", head))
    m = numbers[which % len(numbers)]
    edited = head[:m.start()] + str(value).encode() + head[m.end():]
    _check(tmp_path, name, edited + data[end:])


@FUZZ
@given(name=st.sampled_from(NAMES), line=st.integers(0, 100), action=st.sampled_from(
    ["drop", "duplicate", "swap"]))
def test_edited_header_lines(tmp_path, originals, name, line, action):
    data = originals[name]
    marker = b"end_header\n" if name.endswith(".ply") else b"\n"
    end = data.index(marker) + len(marker) if name.endswith(".ply") else \
        data.index(b"\n", data.index(b"DATA")) + 1
    lines = data[:end].split(b"\n")[:-1]
    i = line % len(lines)
    if action == "drop":
        del lines[i]
    elif action == "duplicate":
        lines.insert(i, lines[i])
    else:
        j = (i + 1) % len(lines)
        lines[i], lines[j] = lines[j], lines[i]
    _check(tmp_path, name, b"\n".join(lines) + b"\n" + data[end:])


@FUZZ
@given(data=st.binary(max_size=400), expected=st.integers(0, 5000))
def test_lzf_decoder_on_garbage(data, expected):
    try:
        out = lzf_decompress(data, expected)
    except CorruptLZF:
        return
    assert len(out) == expected


@FUZZ
@given(data=st.one_of(st.binary(max_size=3000), st.lists(st.sampled_from(
    [b"\0\0\xc0\x7f", b"abcd", b"\xff"]), max_size=400).map(b"".join)))
def test_lzf_round_trip(data):
    assert lzf_decompress(lzf_compress(data), len(data)) == data
