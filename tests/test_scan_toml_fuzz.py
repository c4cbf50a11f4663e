"""Fuzzing scan.toml: mutated texts and random TOML documents give a ScanSetConfig or InputError.

Never another exception, never a hang. LVLGPU_FUZZ_EXAMPLES raises the number of cases per test
(random instead of derandomised), e.g. ``LVLGPU_FUZZ_EXAMPLES=20000 pytest tests/test_scan_toml_fuzz.py``.
"""

from __future__ import annotations

import math
import os
import string

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lvlgpu.config import ScanSetConfig, load_scanset_config, scanset_config_from_dict
from lvlgpu.errors import InputError

EXAMPLES = int(os.environ.get("LVLGPU_FUZZ_EXAMPLES", "200"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize="LVLGPU_FUZZ_EXAMPLES" not in os.environ,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

VALID = """\
[camera]
width_px = 648
height_px = 486
focal_length_mm = 8.0
pixel_size_mm = 0.0088
principal_point_px = [323.5, 242.5]

[laser]
baseline_m = 0.2
color = "green"

[scan]
steps = 180
start_angle_deg = 0.0
position_m = [2.5, 1.8, 1.2]
frames = "frames/{k:06d}.png"
"""
LINES = VALID.splitlines(keepends=True)
KEYS = ["width_px", "height_px", "focal_length_mm", "pixel_size_mm", "principal_point_px",
        "baseline_m", "color", "steps", "start_angle_deg", "position_m", "frames"]


def _check_valid(config: ScanSetConfig) -> None:
    """What a config that loads must satisfy (the contract of CONVENTIONS.md)."""
    cam, scan = config.camera, config.scan
    assert isinstance(cam.width_px, int) and 8 <= cam.width_px and 8 <= cam.height_px
    assert cam.focal_length_mm > 0 and cam.pixel_size_mm > 0 and math.isfinite(cam.f_px)
    assert config.laser.baseline_m > 0 and config.laser.color in ("green", "red")
    assert isinstance(scan.steps, int) and scan.steps >= 2
    assert len(scan.position_m) == 3 and all(math.isfinite(v) for v in scan.position_m)
    a, b = scan.frames.format(k=0), scan.frames.format(k=1)
    assert a != b and not a.startswith("/") and ".." not in a.split("/")


def _load(tmp_path, data: bytes) -> None:
    path = tmp_path / "scan.toml"
    path.write_bytes(data)
    try:
        config = load_scanset_config(path)
    except InputError as exc:
        assert str(exc).startswith(str(path)), str(exc)
        assert len(str(exc)) < 2000
        return
    _check_valid(config)


def test_the_valid_text_loads(tmp_path):
    (tmp_path / "scan.toml").write_text(VALID)
    config = load_scanset_config(tmp_path / "scan.toml")
    assert config.camera.f_px == pytest.approx(8.0 / 0.0088) and config.scan.steps == 180


@FUZZ
@given(cut=st.integers(0, len(VALID.encode())))
def test_truncated_texts(tmp_path, cut):
    _load(tmp_path, VALID.encode()[:cut])


@FUZZ
@given(flips=st.lists(st.tuples(st.integers(0, len(VALID.encode()) - 1), st.integers(0, 255)),
                      min_size=1, max_size=6))
def test_flipped_bytes(tmp_path, flips):
    data = bytearray(VALID.encode())
    for where, value in flips:
        data[where] = value
    _load(tmp_path, bytes(data))


@FUZZ
@given(ops=st.lists(st.tuples(st.sampled_from(["drop", "dup", "swap"]), st.integers(0, len(LINES) - 1),
                              st.integers(0, len(LINES) - 1)), min_size=1, max_size=4))
def test_dropped_duplicated_and_swapped_lines(tmp_path, ops):
    lines = list(LINES)
    for op, i, j in ops:
        i, j = i % len(lines), j % len(lines)
        if op == "drop" and len(lines) > 1:
            del lines[i]
        elif op == "dup":
            lines.insert(j, lines[i])
        else:
            lines[i], lines[j] = lines[j], lines[i]
    _load(tmp_path, "".join(lines).encode())


# Values a user (or an editor) might type, in TOML syntax.
TOML_VALUES = st.one_of(
    st.integers(-10**20, 10**20).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(lambda f: "nan" if math.isnan(f) else
                                                         ("inf" if f == math.inf else
                                                          ("-inf" if f == -math.inf else repr(f)))),
    st.sampled_from(["true", "false", "[]", "[1, 2]", "[1, 2, 3]", "[1, 2, 3, 4]", '["a", "b"]',
                     "{}", "{a = 1}", "1979-05-27", "07:32:00", "1979-05-27T07:32:00Z", '""', "''",
                     '"red"', '"green"', '"blue"', '"frames/{k}.png"', '"../{k}.png"',
                     '"/abs/{k:06d}.png"', '"{k.real}.png"', '"{k.foo}.png"', '"{k:>999999999}.png"', '"{k[0]}.png"',
                     '"{}.png"', '"{j}.png"', '"{k!r}.png"', '"{k:06d}.bmp"', '"{{k}}.png"',
                     '"f/{k:06d}.jpg"', '"{k:x}.png"', '"{k:%}.png"', '"{"', '"}"', '"{k"', '"a\\u0000{k}.png"',
                     "[" * 50 + "]" * 50, "[" * 3000, "1e400", "-0.0", "0x10", "0o7", "1_000", "5e-324"]),
    st.text(alphabet=string.printable, max_size=30).map(lambda t: tomli_w.dumps({"v": t})[4:].strip()),
)


@FUZZ
@given(key=st.sampled_from(KEYS), value=TOML_VALUES)
def test_replaced_values(tmp_path, key, value):
    lines = [f"{key} = {value}\n" if line.startswith(f"{key} =") else line for line in LINES]
    _load(tmp_path, "".join(lines).encode("utf-8", "surrogatepass"))


@FUZZ
@given(line=st.integers(0, len(LINES)),
       key=st.one_of(st.sampled_from(KEYS + ["camera", "laser", "scan", "lens", "focal_lenght_mm"]),
                     st.text(alphabet=string.ascii_letters + "_-.", min_size=1, max_size=12)),
       value=TOML_VALUES)
def test_inserted_keys(tmp_path, line, key, value):
    lines = list(LINES)
    lines.insert(line, f"{key} = {value}\n")
    _load(tmp_path, "".join(lines).encode("utf-8", "surrogatepass"))


@FUZZ
@given(text=st.text(max_size=300))
def test_arbitrary_text(tmp_path, text):
    _load(tmp_path, text.encode("utf-8", "surrogatepass"))


# Random TOML documents, straight into the validator (no parser in between).
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30), st.floats(),
                    st.text(max_size=20), st.sampled_from(["green", "red", "frames/{k:06d}.png"]))
TREES = st.recursive(SCALARS, lambda children: st.one_of(
    st.lists(children, max_size=4), st.dictionaries(st.sampled_from(KEYS + ["x"]), children, max_size=4)),
    max_leaves=12)


@FUZZ
@given(doc=st.fixed_dictionaries({}, optional={
    "camera": st.one_of(TREES, st.fixed_dictionaries(
        {"width_px": SCALARS, "height_px": SCALARS, "focal_length_mm": SCALARS, "pixel_size_mm": SCALARS},
        optional={"principal_point_px": TREES})),
    "laser": st.one_of(TREES, st.fixed_dictionaries({"baseline_m": SCALARS}, optional={"color": SCALARS})),
    "scan": st.one_of(TREES, st.fixed_dictionaries({"steps": SCALARS}, optional={
        "start_angle_deg": SCALARS, "position_m": TREES, "frames": SCALARS})),
    "extra": TREES}))
def test_random_documents_into_the_validator(doc):
    try:
        config = scanset_config_from_dict(doc, path="scan.toml")
    except InputError as exc:
        assert str(exc).startswith("scan.toml")
        return
    _check_valid(config)
