"""Bad input across every command: one parametrised row per bad input (docs/bad-input.md).

Each row runs the CLI in-process through ``lvlgpu.cli.main.main`` and checks the contract of
CONVENTIONS.md: exit status 2, a message of at most a few lines that names the file, key or flag,
no traceback, and the working folder byte-for-byte as it was before the run (nothing left
behind, no temporaries, the inputs unchanged, an earlier output at the same path intact).
A few rows run again in a subprocess to show that no traceback reaches a user's terminal.
NaN and infinite points are not an error: they are skipped, counted in the log, exit 0.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from lvlgpu.cli.main import main
from lvlgpu.io.clouds import write_cloud

STEPS, WIDTH, HEIGHT = 36, 128, 96
EARLIER = b"an earlier output that a failing run must leave as it is\n"
PROC_OUT = "/proc/lvlgpu-cannot-write-here/out"  # root may write anywhere, but not here


# ----------------------------------------------------------------------------------------------
# Inputs made once per module


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A small simulated scan set and a small room cloud (PLY, PCD binary/compressed/ascii)."""
    from lvlgpu.sim import sample_room_cloud, simulate_scanset

    root = tmp_path_factory.mktemp("base")
    scan = simulate_scanset(root / "scan", steps=STEPS, width=WIDTH, height=HEIGHT, seed=1).root
    points, colors, _ = sample_room_cloud(20_000, seed=3)
    clouds = {}
    for name, kwargs in (("room.ply", {}), ("room-ascii.ply", {"binary": False}), ("room.pcd", {}),
                         ("room-ascii.pcd", {"binary": False}), ("roomc.pcd", {"compressed": True})):
        write_cloud(root / name, points, colors, **kwargs)
        clouds[name] = (root / name).read_bytes()
    return {"scan": Path(scan), "clouds": clouds, "points": points, "colors": colors}


@dataclass
class Workspace:
    """A fresh copy of the inputs in tmp_path; the argv placeholders name its paths."""

    tmp: Path
    scan: Path
    cloud: Path
    clouds: dict
    file: Path
    config: Path
    out: Path | None = None

    def subst(self, argv: list[str]) -> list[str]:
        names = {"tmp": self.tmp, "scan": self.scan, "cloud": self.cloud, "file": self.file,
                 "config": self.config, "out": self.out}
        return [a.format(**{k: str(v) for k, v in names.items()}) for a in argv]

    # helpers for the setups ------------------------------------------------------------------
    @property
    def toml(self) -> Path:
        return self.scan / "scan.toml"

    def edit_toml(self, old: str, new: str) -> None:
        text = self.toml.read_text()
        assert old in text, old
        self.toml.write_text(text.replace(old, new, 1))

    def set_line(self, prefix: str, line: str, *, path: Path | None = None) -> None:
        """Replace the line starting with ``prefix`` in scan.toml (or ``path``); '' drops it."""
        path = path or self.toml
        lines = path.read_text().splitlines(keepends=True)
        hits = [i for i, text in enumerate(lines) if text.startswith(prefix)]
        assert len(hits) == 1, prefix
        lines[hits[0]] = line + "\n" if line else ""
        path.write_text("".join(lines))

    def frame(self, k: int) -> Path:
        return self.scan / "frames" / f"{k:06d}.png"

    def bad_cloud(self, name: str, data: bytes) -> None:
        self.cloud = self.tmp / name
        self.cloud.write_bytes(data)

    def edit_config(self, old: str, new: str) -> None:
        text = self.config.read_text()
        assert old in text, old
        self.config.write_text(text.replace(old, new, 1))


@pytest.fixture
def ws(base, tmp_path) -> Workspace:
    shutil.copytree(base["scan"], tmp_path / "scan")
    (tmp_path / "room.ply").write_bytes(base["clouds"]["room.ply"])
    (tmp_path / "file.txt").write_text("a regular file, not a folder\n")
    shutil.copy(base["scan"] / "scan.toml", tmp_path / "config.toml")
    return Workspace(tmp=tmp_path, scan=tmp_path / "scan", cloud=tmp_path / "room.ply",
                     clouds=base["clouds"], file=tmp_path / "file.txt", config=tmp_path / "config.toml")


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under root -> its bytes (None for folders, the target for links)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = ("link:" + os.readlink(p)).encode()
            elif p.is_dir():
                out[rel] = None
            else:
                out[rel] = p.read_bytes()
    return out


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def assert_refused(rc: int, err: str, expect: tuple[str, ...]) -> None:
    assert rc == 2, f"exit {rc}, stderr: {err}"
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert 1 <= len(lines) <= 3, err
    for text in expect:
        assert text in err, f"{text!r} not in {err!r}"


# ----------------------------------------------------------------------------------------------
# The table


@dataclass(frozen=True)
class Case:
    id: str
    argv: tuple[str, ...]
    expect: tuple[str, ...]             # substrings of stderr: the file, key or flag, and why
    setup: Callable[[Workspace], None] | None = None
    out: str | None = None              # output path template: an earlier output is put there
    out_kind: str = "file"              # "file" or "dir"
    subprocess: bool = False            # also run it as a subprocess
    doc: str = ""                       # the table's "input" column (docs/bad-input.md)
    marks: tuple = field(default=())


def _png(w: int, h: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.full((h, w, 3), 90, np.uint8))
    return buf.tobytes()


# Scan-set defects, each applied to a fresh copy; (id, setup, expected substrings, doc).
SCANSET_DEFECTS = [
    ("no-folder", lambda w: shutil.rmtree(w.scan), ("scan", "no such scan set folder"),
     "scan set folder missing"),
    ("no-scan-toml", lambda w: w.toml.unlink(), ("scan", "not a scan set (no scan.toml)"),
     "no scan.toml"),
    ("empty-scan-toml", lambda w: w.toml.write_bytes(b""), ("scan.toml", "[camera]", "missing"),
     "empty scan.toml"),
    ("malformed-toml", lambda w: w.toml.write_text("[camera\nwidth_px = 128\n"),
     ("scan.toml", "bad TOML"), "malformed TOML"),
    ("truncated-toml", lambda w: w.toml.write_bytes(w.toml.read_bytes()[:40]),
     ("scan.toml",), "scan.toml cut after 40 bytes"),
    ("not-utf8-toml", lambda w: w.toml.write_bytes(b"\xff\xfe[camera]\n"),
     ("scan.toml", "not UTF-8"), "scan.toml not UTF-8"),
    ("nested-toml", lambda w: w.toml.write_text("x = " + "[" * 5000),
     ("scan.toml", "nested too deeply"), "TOML nested 5000 deep"),
    ("unknown-key", lambda w: w.edit_toml("[camera]\n", "[camera]\nfocal_lenght_mm = 8.0\n"),
     ("scan.toml", "camera.focal_lenght_mm", "unknown key"), "unknown key (a typo)"),
    ("unknown-section", lambda w: w.toml.write_text(w.toml.read_text() + "[lens]\nf = 1\n"),
     ("scan.toml", "lens", "unknown section"), "unknown section"),
    ("missing-key", lambda w: w.set_line("focal_length_mm", ""),
     ("scan.toml", "camera.focal_length_mm", "missing required key"), "missing required key"),
    ("negative-focal", lambda w: w.set_line("focal_length_mm", "focal_length_mm = -1.18"),
     ("scan.toml", "camera.focal_length_mm", "must be > 0"), "negative focal length"),
    ("zero-steps", lambda w: w.edit_toml("steps = 36", "steps = 0"),
     ("scan.toml", "scan.steps", "must be > 0"), "zero steps"),
    ("text-steps", lambda w: w.edit_toml("steps = 36", 'steps = "36"'),
     ("scan.toml", "scan.steps", "must be a number"), "steps as text"),
    ("zero-baseline", lambda w: w.edit_toml("baseline_m = 0.2", "baseline_m = 0.0"),
     ("scan.toml", "laser.baseline_m", "must be > 0"), "zero baseline"),
    ("laser-blue", lambda w: w.edit_toml('color = "green"', 'color = "blue"'),
     ("scan.toml", "laser.color", "green, red"), "unknown laser colour"),
    ("rotate-45", lambda w: w.edit_toml("[camera]\n", "[camera]\nrotate = 45\n"),
     ("scan.toml", "camera.rotate", "0, 90, 180 or 270"), "a camera rotate that is not a right angle"),
    ("turn-left", lambda w: w.edit_toml("[scan]\n", '[scan]\nturn = "left"\n'),
     ("scan.toml", "scan.turn", '"ccw"'), "an unknown turning direction"),
    ("frames-leave", lambda w: w.edit_toml('frames = "frames/', 'frames = "../frames/'),
     ("scan.toml", "scan.frames", "must stay inside the scan set"), "frame pattern `../frames/...`"),
    ("frames-absolute", lambda w: w.edit_toml('frames = "frames/', 'frames = "/tmp/frames/'),
     ("scan.toml", "scan.frames", "must stay inside the scan set"), "absolute frame pattern"),
    ("frames-no-k", lambda w: w.edit_toml('frames = "frames/{k:06d}.png"', 'frames = "frames/a.png"'),
     ("scan.toml", "scan.frames", "must contain {k}"), "frame pattern without {k}"),
    ("frames-attr", lambda w: w.edit_toml("{k:06d}", "{k.real}"),
     ("scan.toml", "scan.frames", "may only hold {k}"), "frame pattern `{k.real}`"),
    ("frames-link-nowhere", lambda w: (shutil.rmtree(w.scan / "frames"),
                                       (w.scan / "frames").symlink_to(w.tmp / "gone", target_is_directory=True)),
     ("frames", "scan.frames", "link to nowhere"), "a frames folder that is a link to nowhere"),
    ("missing-frame", lambda w: w.frame(5).unlink(), ("000005.png", "missing frame 5 of 36"),
     "a missing frame"),
    ("frame-is-folder", lambda w: (w.frame(5).unlink(), w.frame(5).mkdir()),
     ("000005.png", "missing frame 5"), "a frame that is a folder"),
    ("more-steps-than-frames", lambda w: w.edit_toml("steps = 36", "steps = 40"),
     ("000036.png", "missing frame 36 of 40"), "scan.steps larger than the frames"),
    ("truncated-frame", lambda w: w.frame(7).write_bytes(w.frame(7).read_bytes()[:300]),
     ("000007.png", "truncated PNG"), "a truncated frame"),
    ("empty-frame", lambda w: w.frame(7).write_bytes(b""), ("000007.png", "empty image file"),
     "an empty frame"),
    ("garbage-frame", lambda w: w.frame(7).write_bytes(b"not an image at all" * 10),
     ("000007.png", "not a readable PNG/JPEG"), "a frame that is not an image"),
    ("wrong-size-frame", lambda w: w.frame(7).write_bytes(_png(64, 48)),
     ("000007.png", "64x48 px", "128x96"), "a wrong-sized frame"),
    ("width-mismatch", lambda w: w.edit_toml("width_px = 128", "width_px = 100"),
     ("000000.png", "128x96 px", "100x96"), "scan.toml width differs from the frames"),
]

SCANSET_COMMANDS = {
    "cloud": (("cloud", "{scan}", "-o", "{out}"), "{tmp}/out/cloud.ply", "file"),
    "shift": (("shift", "{scan}", "--json"), None, "file"),
    "run": (("run", "{scan}", "-o", "{out}"), "{tmp}/out/run", "dir"),
}
SUBPROCESS_ROWS = {("cloud", "negative-focal"), ("run", "truncated-frame"), ("shift", "missing-frame")}

CASES: list[Case] = []
for command, (argv, out, kind) in SCANSET_COMMANDS.items():
    for cid, setup, expect, doc in SCANSET_DEFECTS:
        marks = ()
        CASES.append(Case(f"{command}-{cid}", argv, expect, setup, out, kind,
                          subprocess=(command, cid) in SUBPROCESS_ROWS, doc=doc, marks=marks))


def _replace_in(data: bytes, old: bytes, new: bytes) -> bytes:
    assert old in data, old
    return data.replace(old, new, 1)


def _line_replaced(data: bytes, row: int, line: bytes) -> bytes:
    """Replace body row ``row`` (from 1) of an ascii PLY/PCD."""
    end = data.index(b"end_header\n") + 11 if data.startswith(b"ply") else data.index(b"DATA ascii\n") + 11
    rows = data[end:].split(b"\n")
    rows[row - 1] = line
    return data[:end] + b"\n".join(rows)


def _cut_at_line(data: bytes, nbytes: int) -> bytes:
    return data[: data.rindex(b"\n", 0, len(data) - nbytes) + 1]


def _pcd_split(data: bytes) -> tuple[bytes, bytes]:
    i = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    return data[:i], data[i:]


def _pcd_wrong_size(w):
    head, body = _pcd_split(w.clouds["roomc.pcd"])
    size = int.from_bytes(body[4:8], "little")
    w.bad_cloud("c.pcd", head + body[:4] + (size + 12).to_bytes(4, "little") + body[8:])


def _pcd_cut(w):
    head, body = _pcd_split(w.clouds["roomc.pcd"])
    w.bad_cloud("c.pcd", head + body[: len(body) // 2])


def _pcd_bad_stream(w):
    head, body = _pcd_split(w.clouds["roomc.pcd"])
    w.bad_cloud("c.pcd", head + body[:8] + b"\x20\x00" + body[10:])  # back reference at offset 0


def _ply_header(w) -> bytes:
    data = w.clouds["room.ply"]
    return data[: data.index(b"end_header\n") + len(b"end_header\n")]


def _all_nan(w):
    w.cloud = w.tmp / "nan.ply"
    write_cloud(w.cloud, np.full((5, 3), np.nan, np.float32))


ASCII_EMPTY_PLY = (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                   b"property float z\nend_header\n")
ASCII_EMPTY_PCD = (b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                   b"WIDTH 0\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\nDATA ascii\n")

# Cloud-file defects; (id, setup, expected substrings, doc).
CLOUD_DEFECTS = [
    ("missing-file", lambda w: w.cloud.unlink(), ("room.ply", "no such file"), "cloud file missing"),
    ("folder", lambda w: (w.cloud.unlink(), w.cloud.mkdir()), ("room.ply", "not a file"),
     "cloud path is a folder"),
    ("unknown-suffix", lambda w: w.bad_cloud("room.abc", b"1 2 3\n"),
     ("room.abc", "unknown cloud format '.abc'"), "unknown suffix"),
    ("empty-ply", lambda w: w.bad_cloud("e.ply", b""), ("e.ply", "empty file"), "empty PLY"),
    ("empty-pcd", lambda w: w.bad_cloud("e.pcd", b""), ("e.pcd", "empty file"), "empty PCD"),
    ("ply-no-magic", lambda w: w.bad_cloud("c.ply", b"PLY?\n" + w.clouds["room.ply"][4:]),
     ("c.ply", "not a PLY file"), "PLY without magic"),
    ("ply-truncated-header", lambda w: w.bad_cloud("c.ply", _ply_header(w)[:60]),
     ("c.ply", "truncated PLY header"), "PLY header cut short"),
    ("ply-bad-type", lambda w: w.bad_cloud("c.ply", _replace_in(w.clouds["room.ply"],
                                                                b"property float y", b"property flot y")),
     ("c.ply", "bad PLY header line"), "PLY header with an unknown type"),
    ("ply-no-z", lambda w: w.bad_cloud("c.ply", _replace_in(w.clouds["room-ascii.ply"],
                                                            b"property float z", b"property float w")),
     ("c.ply", "no 'z' property"), "PLY vertex without z"),
    ("ply-truncated-body", lambda w: w.bad_cloud("c.ply", w.clouds["room.ply"][:-1000]),
     ("c.ply", "truncated binary body"), "PLY binary body cut short"),
    ("ply-huge-count", lambda w: w.bad_cloud("c.ply", _replace_in(
        w.clouds["room.ply"], b"element vertex 20000", b"element vertex 1000000000000")),
     ("c.ply", "truncated binary body"), "PLY claiming 10^12 vertices"),
    ("ply-ascii-truncated", lambda w: w.bad_cloud("c.ply", w.clouds["room-ascii.ply"][:-5000]),
     ("c.ply", "ascii"), "PLY ascii body cut short"),
    ("ply-ascii-words", lambda w: w.bad_cloud("c.ply", _line_replaced(w.clouds["room-ascii.ply"], 500,
                                                                      b"1 2 abc 4 5 6")),
     ("c.ply", "bad ascii vertex data ('abc' is not a number (row 500, column 3))"),
     "PLY ascii body with a word"),
    ("ply-ascii-short-row", lambda w: w.bad_cloud("c.ply", _line_replaced(w.clouds["room-ascii.ply"],
                                                                          500, b"1 2 3")),
     ("c.ply", "row 500 has 3 values, the rows before it 6"), "PLY ascii row with too few values"),
    ("ply-no-points", lambda w: w.bad_cloud("c.ply", ASCII_EMPTY_PLY),
     ("c.ply", "no points (element vertex 0)"), "PLY with no points"),
    ("ply-all-nan", _all_nan, ("nan.ply", "no points (all 5 are NaN or infinite)"),
     "every point NaN"),
    ("pcd-no-data", lambda w: w.bad_cloud("c.pcd", w.clouds["room.pcd"].split(b"DATA")[0]),
     ("c.pcd", "no DATA line"), "PCD header cut before DATA"),
    ("pcd-points-mismatch", lambda w: w.bad_cloud("c.pcd", _replace_in(
        w.clouds["room.pcd"], b"POINTS 20000", b"POINTS 20001")),
     ("c.pcd", "POINTS 20001 is not WIDTH x HEIGHT"), "PCD POINTS != WIDTH x HEIGHT"),
    ("pcd-unknown-key", lambda w: w.bad_cloud("c.pcd", _replace_in(w.clouds["room.pcd"], b"FIELDS",
                                                                   b"FIELDZ")),
     ("c.pcd", "FIELDZ"), "PCD unknown header key"),
    ("pcd-truncated-body", lambda w: w.bad_cloud("c.pcd", w.clouds["room.pcd"][:-999]),
     ("c.pcd", "truncated binary body"), "PCD binary body cut short"),
    ("pcd-ascii-truncated", lambda w: w.bad_cloud("c.pcd", _cut_at_line(w.clouds["room-ascii.pcd"], 3000)),
     ("c.pcd", "truncated ascii body: 19"), "PCD ascii body cut short (at a line end)"),
    ("pcd-ascii-cut-mid-line", lambda w: w.bad_cloud("c.pcd", w.clouds["room-ascii.pcd"][:-3000]),
     ("c.pcd", "bad ascii point data (row", "values, the rows before it 4"),
     "PCD ascii body cut in the middle of a line"),
    ("pcd-no-points", lambda w: w.bad_cloud("c.pcd", ASCII_EMPTY_PCD),
     ("c.pcd", "no points (POINTS 0)"), "PCD with no points"),
    ("pcdc-wrong-size", _pcd_wrong_size, ("c.pcd", "corrupt binary_compressed data"),
     "binary_compressed: wrong uncompressed size"),
    ("pcdc-truncated", _pcd_cut, ("c.pcd", "truncated binary_compressed data"),
     "binary_compressed: data cut short"),
    ("pcdc-bad-stream", _pcd_bad_stream, ("c.pcd", "corrupt binary_compressed data"),
     "binary_compressed: corrupt LZF stream"),
    ("npy-garbage", lambda w: w.bad_cloud("c.npy", b"\x93NUMPY garbage"), ("c.npy",), "NPY garbage"),
    ("xyz-two-columns", lambda w: w.bad_cloud("c.xyz", b"1 2\n3 4\n"), ("c.xyz", "2 columns"),
     "XYZ with two columns"),
]

CLOUD_COMMANDS = {
    "levels": (("levels", "{cloud}", "-o", "{out}", "--axis", "z", "--at", "1.0", "--thickness",
                "0.1", "--qd", "0.05"), "{tmp}/out/level"),
    "planes": (("planes", "{cloud}", "-o", "{out}", "--min-area", "0.5", "--no-preview"),
               "{tmp}/out/planes"),
}
SUBPROCESS_ROWS |= {("levels", "ply-truncated-header"), ("planes", "pcdc-bad-stream")}
for command, (argv, out) in CLOUD_COMMANDS.items():
    for cid, setup, expect, doc in CLOUD_DEFECTS:
        CASES.append(Case(f"{command}-{cid}", argv, expect, setup, out, "dir",
                          subprocess=(command, cid) in SUBPROCESS_ROWS, doc=doc))


def _flag_rows(command: str, base_argv: tuple[str, ...], out: str | None, kind: str, rows) -> None:
    """rows: (id, argv that replaces base flags: (drop, add), expected, doc)."""
    for cid, (drop, add), expect, doc, *sub in rows:
        argv = list(base_argv)
        for flag in drop:
            i = argv.index(flag)
            del argv[i:i + 2]
        CASES.append(Case(f"{command}-{cid}", tuple(argv + list(add)), expect, None,
                          out, kind, subprocess=bool(sub), doc=doc))


LEVELS = CLOUD_COMMANDS["levels"][0]
_flag_rows("levels", LEVELS, "{tmp}/out/level", "dir", [
    ("qd-zero", (["--qd"], ["--qd", "0"]), ("--qd", "must be positive"), "`--qd 0`"),
    ("qd-negative", (["--qd"], ["--qd", "-0.05"]), ("--qd", "must be positive"), "`--qd -0.05`"),
    ("qd-nan", (["--qd"], ["--qd", "nan"]), ("--qd", "must be finite"), "`--qd nan`"),
    ("thickness-zero", (["--thickness"], ["--thickness", "0"]), ("--thickness", "must be positive"),
     "`--thickness 0`"),
    ("thickness-negative", (["--thickness"], ["--thickness", "-1"]),
     ("--thickness", "must be positive"), "`--thickness -1`"),
    ("axis-unknown", (["--axis"], ["--axis", "w"]), ("--axis", "invalid choice: 'w'"), "`--axis w`",
     "subprocess"),
    ("axis-missing", (["--axis"], []), ("--axis",), "no `--axis`"),
    ("qd-text", (["--qd"], ["--qd", "five"]), ("--qd", "invalid float value"), "`--qd five`"),
    ("empty-level", (["--at"], ["--at", "50"]), ("--at", "no points in the level"),
     "a level with no points"),
    ("rotation-inf", ([], ["--rotation", "inf", "0"]), ("--rotation", "finite"), "`--rotation inf 0`"),
    ("normal-two", (["--axis"], ["--normal", "1,2"]), ("--normal", "three numbers"), "`--normal 1,2`"),
    ("normal-zero", (["--axis"], ["--normal", "0,0,0"]), ("--normal", "zero vector"), "`--normal 0,0,0`"),
    ("normal-and-rotation", (["--axis"], ["--normal", "0,0,1", "--rotation", "5", "0"]), ("--normal", "not both"),
     "`--normal` with `--rotation`"),
    ("backend-unknown", ([], ["--backend", "cupy"]), ("--backend", "invalid choice"),
     "`--backend cupy`"),
])
for command, out in (("levels", "{tmp}/out/level"), ("planes", "{tmp}/out/planes")):
    argv = list(CLOUD_COMMANDS[command][0])
    i = argv.index("-o")
    _flag_rows(command, tuple(argv[:i] + argv[i + 2:]), None, "dir", [
        ("out-under-file", ([], ["-o", "{file}/sub"]), ("file.txt", "cannot create folder"),
         "`-o` below a regular file"),
        ("out-in-proc", ([], ["-o", PROC_OUT]), ("/proc/lvlgpu-cannot-write-here",), "`-o /proc/...`"),
    ])
PLANES = CLOUD_COMMANDS["planes"][0]
_flag_rows("planes", PLANES, "{tmp}/out/planes", "dir", [
    ("qd-zero", ([], ["--qd", "0"]), ("--qd", "must be > 0"), "`--qd 0`"),
    ("qd-negative", ([], ["--qd", "-1"]), ("--qd", "must be > 0"), "`--qd -1`"),
    ("thickness-zero", ([], ["--thickness", "0"]), ("--thickness", "must be > 0"), "`--thickness 0`"),
    ("thickness-negative", ([], ["--thickness", "-0.1"]), ("--thickness", "must be > 0"),
     "`--thickness -0.1`"),
    ("min-area-negative", (["--min-area"], ["--min-area", "-1"]), ("--min-area", "must be >= 0"),
     "`--min-area -1`"),
    ("level-step-zero", ([], ["--level-step", "0"]), ("--level-step", "must be > 0"),
     "`--level-step 0`"),
    ("strip-zero", ([], ["--strip", "0"]), ("--strip", "must be >= 1"), "`--strip 0`"),
])

RUN = SCANSET_COMMANDS["run"][0]
CLOUD = SCANSET_COMMANDS["cloud"][0]
for command, argv, out, kind in (("run", RUN, "{tmp}/out/run", "dir"),
                                 ("cloud", CLOUD, "{tmp}/out/cloud.ply", "file")):
    _flag_rows(command, argv, out, kind, [
        ("gamma-zero", ([], ["--gamma", "0"]), ("--gamma", "must be > 0"), "`--gamma 0`"),
        ("points-per-frame-zero", ([], ["--points-per-frame", "0"]),
         ("--points-per-frame", "must be > 0"), "`--points-per-frame 0`"),
        ("chunk-zero", ([], ["--chunk", "0"]), ("--chunk", "must be > 0"), "`--chunk 0`"),
        ("geometry-unknown", ([], ["--geometry", "fisheye"]), ("--geometry", "invalid choice"),
         "`--geometry fisheye`"),
    ])
    i = argv.index("-o")
    target = "{file}/sub" + ("/cloud.ply" if command == "cloud" else "")
    _flag_rows(command, argv[:i], None, kind, [
        ("out-under-file", ([], ["-o", target]), ("file.txt", "cannot create folder"),
         "`-o` below a regular file"),
        ("out-in-proc", ([], ["-o", PROC_OUT + ("/c.ply" if command == "cloud" else "")]),
         ("/proc/lvlgpu-cannot-write-here",), "`-o /proc/...`"),
    ])
_flag_rows("run", RUN, "{tmp}/out/run", "dir", [
    ("qd-zero", ([], ["--qd", "0"]), ("--qd", "must be > 0"), "`--qd 0`"),
    ("qd-negative", ([], ["--qd", "-0.05"]), ("--qd", "must be > 0"), "`--qd -0.05`"),
    ("min-area-negative", ([], ["--min-area", "-2"]), ("--min-area", "must be >= 0"), "`--min-area -2`"),
])
_flag_rows("run", RUN[:2], None, "dir", [
    ("out-is-file", ([], ["-o", "{file}"]), ("file.txt", "exists and is not a folder"),
     "`-o` names a regular file"),
])
_flag_rows("cloud", CLOUD, "{tmp}/out/cloud.ply", "file", [
    ("out-suffix", (["-o"], ["-o", "{tmp}/out/cloud.xyz"]), ("-o", "must end in .ply or .pcd"),
     "`-o cloud.xyz`"),
])
# --calibration FILE with a bad [calibration] table (the frames are 128x96)
_K = "camera_matrix = [[150.0, 0.0, 64.0], [0.0, 150.0, 48.0], [0.0, 0.0, 1.0]]\n"
CALIBRATION_DEFECTS = [
    ("calibration-normal-not-unit", _K + "laser_plane = [0.9, 0.0, 0.0, 0.2]\n", "calibration.laser_plane",
     "`--calibration` file: a laser-plane normal of length 0.9"),
    ("calibration-matrix-3x2", "camera_matrix = [[150.0, 0.0, 64.0], [0.0, 150.0, 48.0]]\n",
     "calibration.camera_matrix", "`--calibration` file: a 3x2 camera matrix"),
    ("calibration-distortion-6", _K + "distortion = [0.1, 0.0, 0.0, 0.0, 0.0, 0.0]\n",
     "calibration.distortion", "`--calibration` file: 6 distortion values"),
]
for cid, table, key, doc in CALIBRATION_DEFECTS:
    CASES.append(Case(f"cloud-{cid}", CLOUD + ("--calibration", "{tmp}/bad.toml"), ("bad.toml", key),
                      lambda w, t=table: (w.tmp / "bad.toml").write_text("[calibration]\n" + t),
                      "{tmp}/out/cloud.ply", "file", subprocess=cid == "calibration-matrix-3x2", doc=doc))
_flag_rows("shift", ("shift",), None, "file", [
    ("one-image", ([], ["{scan}/frames/000000.png"]), ("give two or more images",), "a single image"),
    ("missing-image", ([], ["{scan}/frames/000000.png", "{tmp}/nope.png"]), ("nope.png", "missing"),
     "a missing image"),
    ("image-sizes-differ", ([], ["{scan}/frames/000000.png", "{file}"]), ("file.txt",),
     "a file that is not an image"),
])

BATCH = ("batch", "{scan}", "-o", "{out}")
_flag_rows("batch", BATCH, "{tmp}/out/root", "dir", [
    ("workers-zero", ([], ["--workers", "0"]), ("--workers", ">= 1"), "`--workers 0`"),
    ("qd-zero", ([], ["--qd", "0"]), ("--qd", "must be > 0"), "`--qd 0`"),
    ("gamma-negative", ([], ["--gamma", "-1"]), ("--gamma", "must be > 0"), "`--gamma -1`"),
])
CASES += [
    Case("batch-no-such-scanset", ("batch", "{tmp}/nope", "-o", "{out}"), ("nope", "no such scan set folder"),
         out="{tmp}/out/root", out_kind="dir", doc="a scan set that does not exist"),
    Case("batch-no-scansets-in-folder", ("batch", "{scan}/frames", "-o", "{out}"),
         ("frames", "neither a scan set"), out="{tmp}/out/root", out_kind="dir",
         doc="a folder without scan sets"),
]
_flag_rows("batch", BATCH[:3], None, "dir", [
    ("out-under-file", ([], ["{file}/root"]), ("file.txt", "cannot create folder"),
     "`-o` below a regular file"),
])

# Config files read by simulate --config and acquire --config; (id, setup, expected, doc).
CONFIG_DEFECTS = [
    ("config-missing", lambda w: w.config.unlink(), ("config.toml", "no such file"), "no such file"),
    ("config-folder", lambda w: (w.config.unlink(), w.config.mkdir()), ("config.toml", "folder"),
     "a folder"),
    ("config-malformed", lambda w: w.config.write_text("[scan]\nsteps = = 3\n"),
     ("config.toml", "bad TOML"), "malformed TOML"),
    ("config-unknown-key", lambda w: w.edit_config("[laser]\n", "[laser]\npower_mw = 5\n"),
     ("config.toml", "laser.power_mw", "unknown key"), "unknown key"),
    ("config-missing-key", lambda w: w.edit_config("baseline_m = 0.2\n", ""),
     ("config.toml", "laser.baseline_m", "missing required key"), "missing key"),
    ("config-negative-focal", lambda w: w.set_line("focal_length_mm", "focal_length_mm = -1.18", path=w.config),
     ("config.toml", "camera.focal_length_mm", "must be > 0"), "negative focal length"),
    ("config-zero-steps", lambda w: w.edit_config("steps = 36", "steps = 0"),
     ("config.toml", "scan.steps"), "zero steps"),
    ("config-frames-leave", lambda w: w.edit_config('frames = "frames/', 'frames = "../../'),
     ("config.toml", "scan.frames", "inside the scan set"), "frame pattern leaving the scan set"),
    ("config-huge-width", lambda w: w.edit_config("width_px = 128", "width_px = 1000000000"),
     ("config.toml", "camera.width_px", "<= 65536"), "width 10^9 px"),
]
for command, argv, out in (
        ("simulate", ("simulate", "{out}", "--config", "{config}"), "{tmp}/out/sim"),
        ("acquire", ("acquire", "--port", "sim://", "--camera", "sim:", "-o", "{out}", "--config",
                     "{config}", "--settle", "0"), "{tmp}/out/acq")):
    for cid, setup, expect, doc in CONFIG_DEFECTS:
        CASES.append(Case(f"{command}-{cid}", argv, expect, setup, out, "dir", doc=doc))
_flag_rows("simulate", ("simulate", "{out}"), "{tmp}/out/sim", "dir", [
    ("steps-one", ([], ["--steps", "1"]), ("--steps", ">= 2"), "`--steps 1`"),
    ("width-small", ([], ["--width", "4"]), ("--width", ">= 8"), "`--width 4`"),
    ("out-and-cloud", ([], ["--cloud", "{tmp}/c.ply"]), ("--cloud", "not both"), "OUT and --cloud"),
])
_flag_rows("simulate", ("simulate",), None, "file", [
    ("cloud-under-file", ([], ["--cloud", "{file}/c.ply", "--points", "100"]),
     ("file.txt", "cannot create folder"), "`--cloud` below a regular file"),
    ("cloud-suffix", ([], ["--cloud", "{tmp}/c.xyz", "--points", "100"]), ("c.xyz", "--cloud", ".ply"),
     "`--cloud c.xyz`"),
    ("no-output", ([], []), ("OUT",), "neither OUT nor --cloud"),
    ("move-short", ([], ["--cloud", "{tmp}/c.ply", "--points", "100", "--move", "1,2,3"]),
     ("--move", "seven numbers"), "`--move 1,2,3`"),
    ("move-zero-axis", ([], ["--cloud", "{tmp}/c.ply", "--points", "100", "--move", "0,0,0,30,1,2,3"]),
     ("--move", "axis must not be zero"), "`--move` about a zero axis"),
])
ACQ = ("acquire", "--port", "sim://", "--camera", "sim:", "-o", "{out}", "--config", "{config}")
_flag_rows("acquire", ACQ, "{tmp}/out/acq", "dir", [
    ("steps-one", ([], ["--steps", "1"]), ("--steps", ">= 2"), "`--steps 1`"),
    ("feed-zero", ([], ["--feed", "0"]), ("--feed", "> 0"), "`--feed 0`"),
    ("timeout-negative", ([], ["--timeout", "-1"]), ("--timeout", "> 0"), "`--timeout -1`"),
    ("no-config", (["--config"], []), ("--config", "needs --config"), "a new scan without --config"),
])
_flag_rows("acquire", ACQ[:5] + ACQ[7:], None, "dir", [
    ("out-is-file", ([], ["-o", "{file}"]), ("file.txt", "-o", "not a folder"),
     "`-o` names a regular file"),
])

# A failing run must not leave the output's missing parent folders behind either.
CASES += [
    Case("cloud-bad-scan-new-out-folder", ("cloud", "{scan}", "-o", "{tmp}/new/sub/cloud.ply"),
         ("scan.toml", "scan.steps"), lambda w: w.edit_toml("steps = 36", "steps = 0"),
         doc="bad scan set, -o in folders that do not exist yet"),
    Case("run-bad-scan-new-out-folder", ("run", "{scan}", "-o", "{tmp}/new/sub/run"),
         ("000007.png", "truncated PNG"), lambda w: w.frame(7).write_bytes(w.frame(7).read_bytes()[:300]),
         doc="bad frame, -o in folders that do not exist yet"),
    Case("levels-bad-cloud-new-out-folder", CLOUD_COMMANDS["levels"][0], ("e.ply", "empty file"),
         lambda w: (w.bad_cloud("e.ply", b""), setattr(w, "out", w.tmp / "new" / "sub" / "level")),
         doc="empty cloud, -o in folders that do not exist yet"),
    Case("planes-bad-cloud-new-out-folder", CLOUD_COMMANDS["planes"][0], ("e.ply", "empty file"),
         lambda w: (w.bad_cloud("e.ply", b""), setattr(w, "out", w.tmp / "new" / "sub" / "planes")),
         doc="empty cloud, -o in folders that do not exist yet"),
]

IDS = [c.id for c in CASES]
assert len(IDS) == len(set(IDS)), "duplicate case ids"


def _prepare(ws: Workspace, case: Case) -> list[str]:
    if case.out is not None:
        ws.out = Path(case.out.format(tmp=ws.tmp))
        if case.out_kind == "dir":
            ws.out.mkdir(parents=True)
            (ws.out / "earlier.txt").write_bytes(EARLIER)
            (ws.out / "summary.json").write_bytes(EARLIER)  # marks it as an earlier lvlgpu output
        else:
            ws.out.parent.mkdir(parents=True, exist_ok=True)
            ws.out.write_bytes(EARLIER)
    if case.setup is not None:
        case.setup(ws)
    return ws.subst(list(case.argv))


@pytest.mark.parametrize("case", [pytest.param(c, marks=c.marks, id=c.id) for c in CASES])
def test_bad_input_is_refused(case: Case, ws, capsys):
    argv = _prepare(ws, case)
    before = snapshot(ws.tmp)
    rc, out, err = run_cli(argv, capsys)
    assert_refused(rc, err, case.expect)
    assert snapshot(ws.tmp) == before, "the run left something behind or changed a file"
    if case.out is not None:  # spelled out, though the snapshot covers it
        earlier = ws.out / "earlier.txt" if case.out_kind == "dir" else ws.out
        assert earlier.read_bytes() == EARLIER


SUBPROCESS_CASES = [c for c in CASES if c.subprocess]


@pytest.mark.parametrize("case", SUBPROCESS_CASES, ids=[c.id for c in SUBPROCESS_CASES])
def test_no_traceback_reaches_the_terminal(case: Case, ws):
    argv = _prepare(ws, case)
    before = snapshot(ws.tmp)
    proc = subprocess.run([sys.executable, "-m", "lvlgpu.cli.main", *argv], capture_output=True,
                          text=True, timeout=120, cwd=ws.tmp)
    assert_refused(proc.returncode, proc.stderr, case.expect)
    assert proc.stderr.startswith("lvlgpu ")
    assert snapshot(ws.tmp) == before


def test_every_reading_command_has_rows():
    commands = {c.id.split("-")[0] for c in CASES}
    assert {"cloud", "shift", "levels", "planes", "run", "batch", "simulate", "acquire"} <= commands


# ----------------------------------------------------------------------------------------------
# batch: a bad scan set fails alone (exit 1, "some scan sets failed"), named in the log


BATCH_DEFECTS = [d for d in SCANSET_DEFECTS if d[0] not in ("no-folder", "no-scan-toml")]


@pytest.mark.parametrize("defect", BATCH_DEFECTS, ids=[d[0] for d in BATCH_DEFECTS])
def test_batch_reports_a_bad_scanset_and_keeps_its_earlier_output(defect, ws, capsys):
    import json

    cid, setup, expect, _ = defect
    root = ws.tmp / "out" / "root"
    (root / "scan").mkdir(parents=True)
    (root / "scan" / "earlier.txt").write_bytes(EARLIER)
    (root / "scan" / "summary.json").write_bytes(EARLIER)  # an earlier lvlgpu output
    setup(ws)
    before = snapshot(ws.tmp)
    rc, _, err = run_cli(["batch", str(ws.scan), "-o", str(root)], capsys)
    assert rc == 1, err
    assert "Traceback" not in err
    failed = [line for line in err.splitlines() if "FAILED" in line]
    assert len(failed) == 1 and all(text in failed[0] for text in expect), err
    after = snapshot(ws.tmp)
    new = set(after) - set(before)
    assert new == {"out/root/batch.json", "out/root/batch.csv", "out/root/report.html"}, new
    assert {k: v for k, v in after.items() if k not in new} == before
    summary = json.loads((root / "batch.json").read_text())
    assert [r["status"] for r in summary["scansets"]] == ["failed"]
    assert all(text in summary["scansets"][0]["error"] for text in expect)


# ----------------------------------------------------------------------------------------------
# NaN and infinite points: skipped, counted in the log, exit 0, the same outputs as without them


@pytest.fixture(scope="module")
def nan_clouds(base, tmp_path_factory):
    root = tmp_path_factory.mktemp("nan")
    points = base["points"].astype(np.float32)
    colors = base["colors"]
    bad = points.copy()
    rng = np.random.default_rng(5)
    idx = rng.choice(len(points), 47, replace=False)
    bad[idx[:30], rng.integers(0, 3, 30)] = np.nan
    bad[idx[30:40], 0] = np.inf
    bad[idx[40:], 2] = -np.inf
    keep = np.ones(len(points), bool)
    keep[idx] = False
    write_cloud(root / "clean.ply", points[keep], colors[keep])
    out = {"clean": root / "clean.ply", "skipped": 47}
    for suffix, kwargs in ((".ply", {}), (".pcd", {"compressed": True})):
        write_cloud(root / f"nan{suffix}", bad, colors, **kwargs)
        out[suffix] = root / f"nan{suffix}"
    return out


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_nonfinite_points_are_skipped_and_counted_levels(nan_clouds, suffix, tmp_path, capsys):
    flags = ["--axis", "z", "--at", "1.0", "--thickness", "0.1", "--qd", "0.05"]
    rc, _, err = run_cli(["levels", str(nan_clouds[suffix]), "-o", str(tmp_path / "nan"), *flags], capsys)
    assert rc == 0, err
    assert f"skipped {nan_clouds['skipped']} non-finite points" in err
    rc, _, err = run_cli(["levels", str(nan_clouds["clean"]), "-o", str(tmp_path / "clean"), *flags], capsys)
    assert rc == 0 and "non-finite" not in err
    assert snapshot(tmp_path / "nan") == snapshot(tmp_path / "clean")


def test_nonfinite_points_are_skipped_and_counted_planes(nan_clouds, tmp_path, capsys):
    import json

    flags = ["--min-area", "0.5", "--no-preview"]
    rc, _, err = run_cli(["planes", str(nan_clouds[".ply"]), "-o", str(tmp_path / "nan"), *flags], capsys)
    assert rc == 0, err
    assert f"skipped {nan_clouds['skipped']} non-finite points" in err
    summary = json.loads((tmp_path / "nan" / "summary.json").read_text())
    assert summary["skipped_nonfinite"] == nan_clouds["skipped"]
    assert summary["points"] == 20_000 - nan_clouds["skipped"]
    rc, _, err = run_cli(["planes", str(nan_clouds["clean"]), "-o", str(tmp_path / "clean"), *flags], capsys)
    assert rc == 0, err
    nan_out, clean_out = snapshot(tmp_path / "nan"), snapshot(tmp_path / "clean")
    for name in ("summary.json", "report.html"):  # paths and timings differ
        del nan_out[name], clean_out[name]
    assert nan_out == clean_out
