"""PCD point clouds (PCL's format, v0.7): ascii, binary and binary_compressed.

binary_compressed stores each field as one block (structure of arrays) compressed with LZF;
the LZF codec here is pure Python/numpy. Packed colour (``rgb`` as float or uint32, ``rgba``)
is unpacked to red, green, blue (and alpha). Organised clouds (WIDTH x HEIGHT) keep their NaN
points here; the front door (clouds.py) drops them.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.io.ply import loadtxt_quiet

MAX_HEADER_BYTES = 1 << 16
MAX_COUNT = 1 << 16  # COUNT per field: PCL's widest features are a few hundred values
_TYPE_SIZES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}
_KIND = {"F": "f", "I": "i", "U": "u"}
_KEYS = ("VERSION", "FIELDS", "COLUMNS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT",
         "POINTS", "DATA")
DATA_KINDS = ("ascii", "binary", "binary_compressed")


class CorruptLZF(ValueError):
    """LZF data that cannot be decoded; the reader turns it into InputError."""


def lzf_decompress(data: bytes | memoryview, expected: int) -> bytes:
    """Decode an LZF stream (liblzf's format, as PCL writes it).

    Args:
        data: the compressed bytes.
        expected: the decoded length the stream must give, in bytes.

    Returns:
        The decoded bytes, exactly ``expected`` long.

    Raises:
        CorruptLZF: a token runs past the input, refers before the output's start, or the
            output is not ``expected`` bytes long.
    """
    data = bytes(data)
    n = len(data)
    out = bytearray()
    ip = 0
    # Every token consumes at least one input byte, so the loop ends within n iterations.
    while ip < n:
        ctrl = data[ip]
        ip += 1
        if ctrl < 32:
            end = ip + ctrl + 1
            if end > n:
                raise CorruptLZF(f"literal run past the end of the data at byte {ip - 1}")
            out += data[ip:end]
            ip = end
        else:
            length = ctrl >> 5
            if length == 7:
                if ip >= n:
                    raise CorruptLZF("back reference past the end of the data")
                length += data[ip]
                ip += 1
            if ip >= n:
                raise CorruptLZF("back reference past the end of the data")
            off = ((ctrl & 31) << 8) + data[ip] + 1
            ip += 1
            length += 2
            ref = len(out) - off
            if ref < 0:
                raise CorruptLZF(f"back reference before the start of the output at byte {ip - 2}")
            if off >= length:
                out += out[ref:ref + length]
            else:  # overlapping copy: the last `off` bytes repeat
                out += (out[ref:] * (length // off + 1))[:length]
        if len(out) > expected:
            raise CorruptLZF(f"decodes to more than the {expected} bytes declared")
    if len(out) != expected:
        raise CorruptLZF(f"decodes to {len(out)} of the {expected} bytes declared")
    return bytes(out)


def _lzf_literals(seg: np.ndarray) -> np.ndarray:
    """Literal tokens (1 control byte + up to 32 bytes) for a uint8 segment."""
    n = len(seg)
    full, rem = divmod(n, 32)
    out = np.empty(full * 33 + (rem + 1 if rem else 0), np.uint8)
    head = out[:full * 33].reshape(full, 33)
    head[:, 0] = 31
    head[:, 1:] = seg[:full * 32].reshape(full, 32)
    if rem:
        out[full * 33] = rem - 1
        out[full * 33 + 1:] = seg[full * 32:]
    return out


def lzf_compress(data: bytes, *, min_run: int = 16) -> bytes:
    """Encode bytes as an LZF stream that any LZF decoder (PCL, Open3D) reads.

    A simple, vectorised encoder: runs where the data repeats itself at a distance of 4 bytes
    (repeated float32/uint32 values, such as the NaN rows of organised clouds, or repeated
    bytes) become back references; everything else is stored as literal runs. It compresses
    less than liblzf on general data, never more than 1/32 larger than the input.

    Args:
        data: the bytes to encode.
        min_run: shortest repeat (bytes) worth a back reference.

    Returns:
        The LZF stream.
    """
    a = np.frombuffer(data, np.uint8)
    n = len(a)
    if n < 8:
        return _lzf_literals(a).tobytes()
    same = np.concatenate(([False], a[4:] == a[:-4], [False]))
    edges = np.flatnonzero(same[1:] != same[:-1])
    starts, ends = edges[0::2] + 4, edges[1::2] + 4  # byte positions of each repeat run
    keep = ends - starts >= max(min_run, 3)
    parts = []
    prev = 0
    for p, e in zip(starts[keep].tolist(), ends[keep].tolist()):
        length = e - p
        full, rem = divmod(length, 264)
        if 0 < rem < 3:  # a back reference copies at least 3 bytes; leave the rest literal
            length -= rem
            rem = 0
        parts.append(_lzf_literals(a[prev:p]))
        tokens = [264] * full + ([rem] if rem else [])
        enc = bytearray()
        for t in tokens:
            if t - 2 < 7:
                enc += bytes(((t - 2) << 5, 3))
            else:
                enc += bytes((7 << 5, t - 9, 3))
        parts.append(np.frombuffer(bytes(enc), np.uint8))
        prev = p + length
    parts.append(_lzf_literals(a[prev:]))
    return np.concatenate(parts).tobytes()


@dataclass(frozen=True)
class _Field:
    name: str
    type: str  # F, I or U
    size: int
    count: int

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(f"<{_KIND[self.type]}{self.size}")


@dataclass(frozen=True)
class _Header:
    fields: tuple[_Field, ...]
    width: int
    height: int
    points: int
    data: str
    length: int  # bytes up to and including the DATA line

    def record_dtype(self) -> np.dtype:
        return np.dtype([(f"_pad{i}" if f.name == "_" else f.name, f.dtype, (f.count,))
                         if f.count > 1 else (f"_pad{i}" if f.name == "_" else f.name, f.dtype)
                         for i, f in enumerate(self.fields)])


def _parse_header(raw: bytes, path: Path) -> _Header:
    values: dict[str, list[str]] = {}
    pos = 0
    lineno = 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            if len(raw) >= MAX_HEADER_BYTES:
                raise InputError(f"PCD header longer than {MAX_HEADER_BYTES} bytes", path=path)
            raise InputError("PCD header has no DATA line", path=path)
        lineno += 1
        try:
            line = raw[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError:
            raise InputError(f"PCD header line {lineno} is not ASCII text", path=path) from None
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *words = line.split()
        if key not in _KEYS:
            raise InputError(f"unknown PCD header key {key[:30]!r} on line {lineno}", path=path)
        key = "FIELDS" if key == "COLUMNS" else key
        if key in values:
            raise InputError(f"PCD header repeats {key} on line {lineno}", path=path)
        values[key] = words
        if key == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH"):
        if key not in values:
            raise InputError(f"PCD header has no {key} line", path=path)
    names, sizes, types = values["FIELDS"], values["SIZE"], values["TYPE"]
    counts = values.get("COUNT", ["1"] * len(names))
    if not names:
        raise InputError("PCD header has no fields", path=path)
    if not (len(sizes) == len(types) == len(counts) == len(names)):
        raise InputError(f"PCD header: FIELDS, SIZE, TYPE and COUNT differ in length "
                         f"({len(names)}, {len(sizes)}, {len(types)}, {len(counts)})", path=path)
    fields = []
    for name, size, typ, count in zip(names, sizes, types, counts):
        if not (size.isdigit() and count.isdigit()):
            raise InputError(f"PCD header: bad SIZE or COUNT for field {name!r}", path=path)
        size, count = int(size), int(count)
        if typ not in _TYPE_SIZES or size not in _TYPE_SIZES[typ]:
            raise InputError(f"PCD header: field {name!r} has unsupported TYPE {typ} SIZE {size}",
                             path=path)
        if not 1 <= count <= MAX_COUNT:
            raise InputError(f"PCD header: field {name!r} has COUNT {count}", path=path)
        if name != "_" and any(f.name == name for f in fields):
            raise InputError(f"PCD header: duplicate field {name!r}", path=path)
        fields.append(_Field(name, typ, size, count))

    def number(key: str, default: int | None = None) -> int:
        words = values.get(key)
        if words is None and default is not None:
            return default
        if not words or len(words) != 1 or not words[0].isdigit():
            raise InputError(f"PCD header: bad {key} {' '.join(words or [])[:30]!r}", path=path)
        return int(words[0])

    width = number("WIDTH")
    height = number("HEIGHT", 1)
    points = number("POINTS", width * height)
    if points != width * height:
        raise InputError(f"PCD header: POINTS {points} is not WIDTH x HEIGHT = {width} x {height}",
                         path=path)
    data = values["DATA"]
    if len(data) != 1 or data[0] not in DATA_KINDS:
        raise InputError(f"PCD header: unknown DATA {' '.join(data)[:30]!r} (expected ascii, "
                         "binary or binary_compressed)", path=path)
    return _Header(tuple(fields), width, height, points, data[0], pos)


def read_pcd(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """Read a PCD file's fields.

    Args:
        path: the file.

    Returns:
        (columns, info): columns maps each field name to its (N,) array, or (N, COUNT) for
        COUNT > 1, native byte order; ``rgb``/``rgba`` become ``red``, ``green``, ``blue`` uint8
        (and ``alpha``); padding fields ``_`` are dropped. info has "data", "width", "height".

    Raises:
        InputError: malformed header or body, corrupt compressed data, naming the file.
    """
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        raw = fh.read(MAX_HEADER_BYTES)
        header = _parse_header(raw, path)
        names = {f.name for f in header.fields}
        for c in "xyz":
            if c not in names:
                raise InputError(f"PCD file has no '{c}' field", path=path)
        n = header.points
        if n == 0:
            raise InputError("no points (POINTS 0)", path=path)
        dtype = header.record_dtype()
        if header.data == "ascii":
            fh.seek(header.length)
            records = _read_ascii(fh.read(), header, dtype, path)
        elif header.data == "binary":
            have = (size - header.length) // dtype.itemsize
            if have < n:
                raise InputError(f"truncated binary body: {have} of {n} points", path=path)
            fh.seek(header.length)
            records = np.fromfile(fh, dtype=dtype, count=n)
            if len(records) < n:
                raise InputError(f"truncated binary body: {len(records)} of {n} points", path=path)
        else:
            fh.seek(header.length)
            records = _read_compressed(fh, size - header.length, header, dtype, path)
    columns: dict[str, np.ndarray] = {}
    for i, f in enumerate(header.fields):
        if f.name == "_":
            continue
        col = records[f.name]
        if f.name in ("rgb", "rgba") and f.size == 4 and f.count == 1:
            packed = col.view(np.uint32) if f.type == "F" else col.astype(np.uint32)
            columns["red"] = ((packed >> 16) & 255).astype(np.uint8)
            columns["green"] = ((packed >> 8) & 255).astype(np.uint8)
            columns["blue"] = (packed & 255).astype(np.uint8)
            if f.name == "rgba":
                columns["alpha"] = (packed >> 24).astype(np.uint8)
            continue
        columns[f.name] = col
    return columns, {"data": header.data, "width": header.width, "height": header.height}


def _read_ascii(body: bytes, header: _Header, dtype: np.dtype, path: Path) -> np.ndarray:
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise InputError("ascii PCD body has non-ASCII bytes", path=path) from None
    n = header.points
    ncol = sum(f.count for f in header.fields)
    try:
        values = loadtxt_quiet(text, max_rows=n)
    except ValueError as exc:
        raise InputError(f"bad ascii point data ({str(exc).splitlines()[0][:80]})",
                         path=path) from None
    if values.shape[0] < n:
        raise InputError(f"truncated ascii body: {values.shape[0]} of {n} points", path=path)
    if values.shape[1] != ncol:
        raise InputError(f"ascii rows have {values.shape[1]} values, the header declares {ncol}",
                         path=path)
    out = np.empty(n, dtype)
    col = 0
    for name, f in zip(dtype.names, header.fields):
        v = values[:, col:col + f.count]
        col += f.count
        v = v[:, 0] if f.count == 1 else v
        if f.type == "F":
            out[name] = v  # float64 -> float32 rounds to the nearest, as PCL's parser does
        else:
            info = np.iinfo(f.dtype)
            ok = np.isfinite(v) & (v == np.round(v)) & (v >= info.min) & (v <= info.max)
            if not ok.all():
                raise InputError(f"field '{f.name}' has a value that is not a {f.type}{f.size} "
                                 "integer", path=path)
            out[name] = v
    return out


def _read_compressed(fh, available: int, header: _Header, dtype: np.dtype,
                     path: Path) -> np.ndarray:
    n = header.points
    if available < 8:
        raise InputError("truncated binary_compressed data (no size words)", path=path)
    csize, usize = struct.unpack("<II", fh.read(8))
    expected = n * dtype.itemsize
    if usize != expected:
        raise InputError(f"corrupt binary_compressed data (uncompressed size {usize}, the header "
                         f"implies {expected})", path=path)
    if csize > available - 8:
        raise InputError(f"truncated binary_compressed data: {available - 8} of {csize} bytes",
                         path=path)
    # An LZF token of 3 bytes expands to at most 264 bytes: a larger claim is corrupt.
    if usize > 88 * csize + 8:
        raise InputError(f"corrupt binary_compressed data ({csize} bytes cannot decode to "
                         f"{usize})", path=path)
    try:
        raw = lzf_decompress(fh.read(csize), usize)
    except CorruptLZF as exc:
        raise InputError(f"corrupt binary_compressed data ({exc})", path=path) from None
    out = np.empty(n, dtype)
    pos = 0
    for name, f in zip(dtype.names, header.fields):
        block = np.frombuffer(raw, f.dtype, n * f.count, pos)
        pos += block.nbytes
        out[name] = block.reshape(n, f.count) if f.count > 1 else block
    return out


def _pcd_field(dtype: np.dtype, key: str) -> tuple[str, int]:
    kind = {"f": "F", "i": "I", "u": "U", "b": "U"}.get(dtype.kind)
    if kind is None or dtype.itemsize not in _TYPE_SIZES[kind]:
        raise InputError(f"dtype {dtype} has no PCD type", key=key)
    return kind, dtype.itemsize


def write_pcd(path: Path, points: np.ndarray, colors: np.ndarray | None,
              extra: dict[str, np.ndarray], *, data: str = "binary") -> None:
    """Write an unorganised PCD v0.7 cloud (WIDTH N, HEIGHT 1).

    Args:
        path: the file to write (the caller makes it atomic).
        points: (N, 3) float32 or float64, metres; written as F4 (F8 for float64).
        colors: (N, 3) uint8 RGB or None; packed into an ``rgb`` F4 field as PCL does.
        extra: name -> (N,) array of further fields.
        data: "binary" (default), "ascii" or "binary_compressed".
    """
    if data not in DATA_KINDS:
        raise InputError(f"unknown PCD data kind {data!r}", key="data")
    n = len(points)
    cols: list[tuple[str, np.ndarray]] = [(c, points[:, i]) for i, c in enumerate("xyz")]
    if colors is not None:
        c = colors.astype(np.uint32)
        packed = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
        cols.append(("rgb", packed.view(np.float32)))
    cols += list(extra.items())
    dtype = np.dtype([(name, arr.dtype.newbyteorder("<")) for name, arr in cols])
    spec = [_pcd_field(dtype[name], f"extra[{name!r}]") for name, _ in cols]
    header = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format (lvlgpu)",
        "VERSION 0.7",
        "FIELDS " + " ".join(name for name, _ in cols),
        "SIZE " + " ".join(str(s) for _, s in spec),
        "TYPE " + " ".join(t for t, _ in spec),
        "COUNT " + " ".join("1" for _ in cols),
        f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}", f"DATA {data}", ""])
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        if data == "binary":
            records = np.empty(n, dtype)
            for name, arr in cols:
                records[name] = arr
            records.tofile(fh)
        elif data == "binary_compressed":
            soa = b"".join(np.ascontiguousarray(arr, dtype[name]).tobytes() for name, arr in cols)
            comp = lzf_compress(soa)
            fh.write(struct.pack("<II", len(comp), len(soa)))
            fh.write(comp)
        else:
            records = np.empty(n, dtype)
            for name, arr in cols:
                records[name] = arr
            fmt = [("%.9g" if dtype[name].itemsize == 4 else "%.17g") if dtype[name].kind == "f"
                   else "%d" for name, _ in cols]
            np.savetxt(fh, records, fmt=fmt, delimiter=" ")
        fh.flush()
        os.fsync(fh.fileno())
