"""Point-cloud files, the front door: ``read_cloud`` and ``write_cloud``, format by suffix.

Formats: PLY (ascii, binary little/big endian; io/ply.py), PCD (ascii, binary,
binary_compressed; io/pcd.py), XYZ/TXT (text columns), NPY, LAS/LAZ (laspy, the ``las`` extra),
E57 (pye57, the ``e57`` extra; io/e57.py: every scan with its pose, parsed in a child process).
See docs/formats.md for what each reader accepts and what each writer produces.

Float policy: ``Cloud.points`` is float32 when the file stores x, y, z as float32 (PLY
``float``, PCD ``F 4``, a float32 NPY) and float64 otherwise (double or integer coordinates,
XYZ text, LAS, E57). Every malformed file raises InputError naming the file.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.io.atomic import atomic_path
from lvlgpu.io.cloud_types import Cloud  # noqa: F401  (also this module's name for it)
from lvlgpu.io.files import reading_file
from lvlgpu.io.pcd import read_pcd, write_pcd
from lvlgpu.io.ply import COLOR_NAMES, loadtxt_quiet, read_ply, valid_property_name, write_ply

log = logging.getLogger(__name__)

SUFFIXES = (".ply", ".pcd", ".xyz", ".txt", ".npy", ".las", ".laz", ".e57")
LAS_EXTRA_HINT = "reading or writing LAS/LAZ needs laspy: pip install 'lvlgpu[las]'"
_RESERVED = {"x", "y", "z", "red", "green", "blue", "rgb", "rgba"}
# LAS stores integers times a scale: a power of two keeps the scaling exact in float64.
LAS_SCALE = 2.0 ** -13  # about 0.12 mm


def _suffix(path: Path, *, key: str | None = None) -> str:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(f"unknown cloud format {path.suffix or '(no suffix)'!r} (expected one of "
                         f"{', '.join(SUFFIXES)})", path=path, key=key)
    return suffix


def read_cloud(path: str | os.PathLike, *, skip_nonfinite: bool = True) -> Cloud:
    """Read a point cloud; the format comes from the suffix.

    Args:
        path: a .ply, .pcd, .xyz, .txt, .npy, .las, .laz or .e57 file.
        skip_nonfinite: drop points with a NaN or infinite coordinate (counted in
            ``skipped_nonfinite``); False keeps them. E57 points flagged invalid or not finite
            are always dropped (counted in ``skipped_invalid``).

    Returns:
        The Cloud.

    Raises:
        InputError: unknown suffix, unreadable path, empty file, malformed header or body,
            no points (or no finite points); the message names the file.
    """
    path = Path(path)
    suffix = _suffix(path)
    if suffix == ".e57":  # its own reader: a child process parses it (io/e57.py)
        from lvlgpu.io.e57 import read_e57

        return read_e57(path)
    with reading_file(path):
        columns = _READERS[suffix](path)
    return _make_cloud(columns, path, skip_nonfinite)


def _make_cloud(columns: Mapping[str, np.ndarray], path: Path, skip_nonfinite: bool) -> Cloud:
    """Split named columns into points, colours and extras, and drop non-finite points."""
    for c in "xyz":
        col = columns.get(c)
        if col is None or col.ndim != 1 or col.dtype.kind not in "fiu":
            raise InputError(f"no numeric '{c}' coordinate", path=path)
    n = len(columns["x"])
    if n == 0:
        raise InputError("no points", path=path)
    ftype = np.float32 if all(columns[c].dtype == np.float32 for c in "xyz") else np.float64
    points = _gather([columns[c] for c in "xyz"], ftype)
    colors = None
    used = {"x", "y", "z"}
    for names in COLOR_NAMES:
        if all(nm in columns and columns[nm].ndim == 1 for nm in names):
            colors = _colors_of([columns[nm] for nm in names], path, names)
            used.update(names)
            break
    extra = {k: np.ascontiguousarray(v) for k, v in columns.items() if k not in used}
    skipped = 0
    if skip_nonfinite:
        finite = np.isfinite(points)
        if not finite.all():  # the flat check is fast; rows only when something is not finite
            ok = finite[:, 0] & finite[:, 1] & finite[:, 2]
            skipped = int(n - np.count_nonzero(ok))
            if skipped == n:
                raise InputError(f"no points (all {n} are NaN or infinite)", path=path)
            points = points[ok]
            colors = None if colors is None else colors[ok]
            extra = {k: v[ok] for k, v in extra.items()}
            log.info("%s: skipped %d non-finite points of %d", path, skipped, n)
    return Cloud(points, colors, extra, skipped, path)


def _gather(cols: list[np.ndarray], dtype) -> np.ndarray:
    """Stack (N,) columns into a contiguous (N, k) array of ``dtype``.

    Fields that sit side by side in one record array (x y z float32 of a binary PLY, say) are
    copied in one strided pass; others column by column.
    """
    first = cols[0]
    size = first.dtype.itemsize
    adjacent = all(c.dtype == dtype and c.dtype.isnative and c.strides == first.strides
                   and c.base is not None and c.base is first.base
                   and c.ctypes.data == first.ctypes.data + i * size for i, c in enumerate(cols))
    if adjacent and first.ndim == 1:
        view = np.lib.stride_tricks.as_strided(first, shape=(len(first), len(cols)),
                                               strides=(first.strides[0], size), writeable=False)
        return np.ascontiguousarray(view)
    out = np.empty((len(first), len(cols)), dtype)
    for i, c in enumerate(cols):
        out[:, i] = c
    return out


def _colors_of(channels: list[np.ndarray], path: Path, names) -> np.ndarray:
    """Three colour channels -> (N, 3) uint8; the channels that are not uint8 are scaled
    together (so a dark channel of a 0..255 file is not mistaken for 0..1)."""
    other = [i for i, ch in enumerate(channels) if ch.dtype != np.uint8]
    if not other:
        return _gather(channels, np.uint8)
    out = np.empty((len(channels[0]), 3), np.uint8)
    for i, ch in enumerate(channels):
        if i not in other:
            out[:, i] = ch
    if other:
        out[:, other] = _to_uint8(np.stack([channels[i] for i in other], axis=1), path,
                                  names[other[0]])
    return out


def _to_uint8(rgb: np.ndarray, path: Path, what: str) -> np.ndarray:
    """(N, 3) colour of any numeric type -> uint8.

    uint8 is taken as is; floats in 0..1 are scaled by 255 (floats above 1 are taken as 0..255);
    integers in 0..255 are taken as is and 16-bit ones (up to 65535) are scaled down.
    """
    if rgb.dtype == np.uint8:
        return np.ascontiguousarray(rgb)
    if rgb.dtype.kind not in "fiub":
        raise InputError(f"colour '{what}' is not numeric", path=path)
    v = rgb.astype(np.float64)
    if not np.isfinite(v).all() or (v < 0).any():
        raise InputError(f"colour '{what}' has negative or non-finite values", path=path)
    top = v.max(initial=0.0)
    if rgb.dtype.kind == "f" and top <= 1.0:
        v = v * 255.0
    elif top > 65535:
        raise InputError(f"colour '{what}' has values above 65535", path=path)
    elif top > 255:
        v = v * (255.0 / 65535.0)
    elif rgb.dtype.kind == "f" and (v != np.round(v)).any():
        raise InputError(f"colour '{what}' mixes 0..1 and 0..255 values", path=path)
    return np.round(v).astype(np.uint8)


# --- readers: each returns named columns --------------------------------------------------

def _columns_of(records: np.ndarray) -> dict[str, np.ndarray]:
    return {name: records[name] for name in records.dtype.names}


def _read_ply(path: Path) -> dict[str, np.ndarray]:
    return _columns_of(read_ply(path)[0])


def _read_pcd(path: Path) -> dict[str, np.ndarray]:
    return read_pcd(path)[0]


def _read_xyz(path: Path) -> dict[str, np.ndarray]:
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError("text cloud is not UTF-8 text", path=path) from None
    text = text.replace(",", " ").replace(";", " ")
    lines = text.splitlines()
    skip = 0
    # One header line of column names (as CloudCompare and spreadsheets write) is allowed.
    for i, line in enumerate(lines[:1000]):
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("//"):
            continue
        try:
            [float(w) for w in s.split()]
        except ValueError:
            skip = i + 1
        break
    if not any(s.strip() and not s.lstrip().startswith(("#", "//")) for s in lines[skip:]):
        raise InputError("no points (no data lines)", path=path)
    try:
        values = loadtxt_quiet(text, comments=("#", "//"), skiprows=skip)
    except ValueError as exc:
        raise InputError(f"bad text cloud ({str(exc).splitlines()[0][:80]})", path=path) from None
    if values.shape[0] == 0:
        raise InputError("no points", path=path)
    if values.shape[1] < 3:
        raise InputError(f"text cloud has {values.shape[1]} columns; need x y z [r g b]",
                         path=path)
    columns = {c: values[:, i] for i, c in enumerate("xyz")}
    start = 3
    if values.shape[1] >= 6:
        for i, c in enumerate(("red", "green", "blue")):
            columns[c] = values[:, 3 + i]
        start = 6
    for j in range(start, values.shape[1]):
        columns[f"col{j}"] = values[:, j]
    return columns


def _read_npy(path: Path) -> dict[str, np.ndarray]:
    fmt = np.lib.format
    with open(path, "rb") as fh:
        try:
            version = fmt.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, fortran, dtype = fmt.read_array_header_2_0(fh)
            else:
                raise InputError(f"unsupported .npy version {version}", path=path)
        except ValueError as exc:
            raise InputError(f"not a .npy file ({str(exc)[:80]})", path=path) from None
        if dtype.hasobject:
            raise InputError("array holds Python objects (not allowed)", path=path)
        count = int(np.prod(shape, dtype=object))
        need = count * dtype.itemsize
        have = os.fstat(fh.fileno()).st_size - fh.tell()
        if have < need:
            raise InputError(f"truncated .npy data: {have} of {need} bytes", path=path)
        arr = np.fromfile(fh, dtype=dtype, count=count)
    arr = arr.reshape(shape, order="F" if fortran else "C")
    if dtype.names is not None:
        if arr.ndim != 1:
            raise InputError(f"structured array must be 1-D, not {arr.shape}", path=path)
        cols = _columns_of(arr)
        return {k: (v.astype(v.dtype.newbyteorder("=")) if not v.dtype.isnative else v)
                for k, v in cols.items()}
    if arr.ndim != 2 or arr.shape[1] not in (3, 6) or dtype.kind not in "fiu":
        raise InputError(f"array must be (N, 3) or (N, 6) numbers or structured with x, y, z; "
                         f"got {arr.shape} {dtype}", path=path)
    arr = arr.astype(arr.dtype.newbyteorder("="), copy=False)
    names = ("x", "y", "z", "red", "green", "blue")[:arr.shape[1]]
    return {c: arr[:, i] for i, c in enumerate(names)}


def _laspy():
    try:
        import laspy
    except ImportError:
        raise InputError(LAS_EXTRA_HINT) from None
    return laspy


def _read_las(path: Path) -> dict[str, np.ndarray]:
    laspy = _laspy()
    try:
        las = laspy.read(path)
        columns = {"x": np.asarray(las.x, np.float64), "y": np.asarray(las.y, np.float64),
                   "z": np.asarray(las.z, np.float64)}
        dims = set(las.point_format.dimension_names)
        if {"red", "green", "blue"} <= dims:
            rgb = np.stack([np.asarray(las[c]) for c in ("red", "green", "blue")], axis=1)
            # LAS colour is 16-bit; 8-bit values stored as c * 256 or c * 257 both give c >> 8.
            rgb = rgb >> 8 if rgb.max(initial=0) > 255 else rgb
            for i, c in enumerate(("red", "green", "blue")):
                columns[c] = rgb[:, i].astype(np.uint8)
        intensity = np.asarray(las.intensity)
        if intensity.any():
            columns["intensity"] = intensity
        for name in las.point_format.extra_dimension_names:
            columns[name] = np.asarray(las[name])
    except InputError:
        raise
    except Exception as exc:  # laspy's errors are many and undocumented: each is bad input here
        raise InputError(f"cannot read LAS/LAZ ({type(exc).__name__}: {str(exc)[:80]})",
                         path=path) from None
    return columns


_READERS = {".ply": _read_ply, ".pcd": _read_pcd, ".xyz": _read_xyz, ".txt": _read_xyz,
            ".npy": _read_npy, ".las": _read_las, ".laz": _read_las}


# --- writing ------------------------------------------------------------------------------

def write_cloud(path: str | os.PathLike, points, colors=None, *,
                extra: Mapping[str, np.ndarray] | None = None, binary: bool = True,
                compressed: bool = False) -> None:
    """Write a point cloud atomically (temporary name, then rename); format by suffix.

    Args:
        path: a .ply, .pcd, .xyz, .txt, .npy, .las, .laz or .e57 file.
        points: (N, 3) x, y, z in metres, N >= 1. PLY and PCD store float32 (PCD float64 when
            given float64); NPY keeps float32/float64; XYZ writes 9 (float32) or 17 significant
            digits; LAS stores integers of 2**-13 m (coarser only for clouds over 262 km); E57
            stores doubles, one scan with an identity pose (io/e57.py writes several), and
            of ``extra`` only ``intensity``.
        colors: (N, 3) RGB, uint8 or integers in 0..255, or None.
        extra: name -> (N,) array of further per-point properties (e.g. frame int32, row int32,
            ppx float32, reliable uchar), written after the colour, in the given order.
        binary: PLY and PCD: binary (default) or ascii.
        compressed: PCD only: DATA binary_compressed (LZF) instead of binary.

    Raises:
        InputError: unknown suffix, bad shapes or dtypes (naming the argument), or an output
            that cannot be written; no partial file is left and an earlier file stays intact.
    """
    path = Path(path)
    suffix = _suffix(path, key=None)
    points, colors, extra = _check_write_args(points, colors, extra)
    if suffix in (".las", ".laz"):
        _laspy()
    if suffix == ".e57":
        from lvlgpu.io.e57 import _pye57

        _pye57()
    try:
        with atomic_path(path) as tmp:
            if suffix == ".ply":
                write_ply(tmp, _records(points.astype(np.float32, copy=False), colors, extra),
                          binary=binary)
            elif suffix == ".pcd":
                pts = points if points.dtype == np.float64 else points.astype(np.float32)
                data = ("binary_compressed" if compressed else "binary") if binary else "ascii"
                write_pcd(tmp, pts, colors, extra, data=data)
            elif suffix in (".xyz", ".txt"):
                _write_xyz(tmp, points, colors, extra)
            elif suffix == ".npy":
                _write_npy(tmp, points, colors, extra)
            elif suffix == ".e57":
                _write_e57(tmp, points, colors, extra)
            else:
                _write_las(tmp, points, colors, extra, compress=suffix == ".laz")
    except OSError as exc:
        raise InputError(f"cannot write ({exc.strerror or exc})", path=path) from None


def _check_write_args(points, colors, extra):
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind not in "fiu":
        raise InputError(f"must be an (N, 3) numeric array, got {points.shape} {points.dtype}",
                         key="points")
    n = len(points)
    if n == 0:
        raise InputError("no points to write", key="points")
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float64)
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (n, 3):
            raise InputError(f"must be (N, 3) = ({n}, 3), got {colors.shape}", key="colors")
        if colors.dtype != np.uint8:
            if colors.dtype.kind not in "iu" or colors.min() < 0 or colors.max() > 255:
                raise InputError(f"must be uint8 or integers in 0..255, got {colors.dtype}",
                                 key="colors")
            colors = colors.astype(np.uint8)
    checked: dict[str, np.ndarray] = {}
    for name, arr in (extra or {}).items():
        key = f"extra[{name!r}]"
        if not isinstance(name, str) or not valid_property_name(name) or name in _RESERVED:
            raise InputError("not a usable property name", key=key)
        arr = np.asarray(arr)
        if arr.shape != (n,):
            raise InputError(f"must be (N,) = ({n},), got {arr.shape}", key=key)
        if arr.dtype == np.bool_:
            arr = arr.astype(np.uint8)
        elif arr.dtype.kind in "iu" and arr.dtype.itemsize == 8:
            small = np.int32 if arr.dtype.kind == "i" else np.uint32
            info = np.iinfo(small)
            if arr.size and (arr.min() < info.min or arr.max() > info.max):
                raise InputError(f"{arr.dtype} values do not fit {np.dtype(small)}", key=key)
            arr = arr.astype(small)
        elif arr.dtype.kind not in "fiu" or arr.dtype.itemsize > 8:
            raise InputError(f"dtype {arr.dtype} cannot be written", key=key)
        checked[name] = arr
    return points, colors, checked


def _records(points: np.ndarray, colors, extra) -> np.ndarray:
    fields = [(c, points.dtype) for c in "xyz"]
    if colors is not None:
        fields += [(c, np.uint8) for c in ("red", "green", "blue")]
    fields += [(name, arr.dtype) for name, arr in extra.items()]
    out = np.empty(len(points), fields)
    for i, c in enumerate("xyz"):
        out[c] = points[:, i]
    if colors is not None:
        for i, c in enumerate(("red", "green", "blue")):
            out[c] = colors[:, i]
    for name, arr in extra.items():
        out[name] = arr
    return out


def _write_xyz(tmp: Path, points, colors, extra) -> None:
    pfmt = "%.9g" if points.dtype == np.float32 else "%.17g"
    records = _records(points, colors, extra)
    fmt = [pfmt] * 3 + (["%d"] * 3 if colors is not None else [])
    fmt += [("%.9g" if a.dtype.itemsize <= 4 else "%.17g") if a.dtype.kind == "f" else "%d"
            for a in extra.values()]
    with open(tmp, "wb") as fh:
        np.savetxt(fh, records, fmt=fmt, delimiter=" ")
        fh.flush()
        os.fsync(fh.fileno())


def _write_npy(tmp: Path, points, colors, extra) -> None:
    arr = points if colors is None and not extra else _records(points, colors, extra)
    with open(tmp, "wb") as fh:
        np.save(fh, arr, allow_pickle=False)
        fh.flush()
        os.fsync(fh.fileno())


def _write_las(tmp: Path, points, colors, extra, *, compress: bool) -> None:
    laspy = _laspy()
    pts = points.astype(np.float64)
    if not np.isfinite(pts).all():
        raise InputError("LAS cannot store NaN or infinite coordinates", key="points")
    header = laspy.LasHeader(point_format=2 if colors is not None else 0, version="1.2")
    offset = np.floor(pts.min(axis=0))
    span = float((pts.max(axis=0) - offset).max())
    scale = LAS_SCALE
    while span / scale >= 2 ** 31 - 1:
        scale *= 2.0
    header.offsets = offset
    header.scales = np.full(3, scale)
    for name, arr in extra.items():
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=arr.dtype))
    las = laspy.LasData(header)
    ints = np.round((pts - offset) / scale).astype(np.int32)
    las.X, las.Y, las.Z = ints[:, 0], ints[:, 1], ints[:, 2]
    if colors is not None:
        c16 = colors.astype(np.uint16) * 257
        las.red, las.green, las.blue = c16[:, 0], c16[:, 1], c16[:, 2]
    for name, arr in extra.items():
        las[name] = arr
    las.write(str(tmp), do_compress=compress)


def _write_e57(tmp: Path, points, colors, extra) -> None:
    """One scan, identity pose; an ``intensity`` extra becomes the scan's intensity."""
    from lvlgpu.io.e57 import E57Scan, write_e57_file

    intensity = extra.get("intensity")
    write_e57_file(tmp, [E57Scan(points, colors, intensity)])
