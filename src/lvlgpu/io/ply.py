"""PLY point clouds: ascii, binary_little_endian and binary_big_endian.

Reading takes the ``vertex`` element in any property order with any scalar type; the other
elements (faces, edges) are skipped. Binary bodies are read with one structured-dtype
``np.fromfile``; sizes are checked against the file before anything is allocated.
:func:`read_ply_views` gives x y z and colours of such a body as zero-copy views.

Writing gives ``x y z`` float32, then ``red green blue`` uchar, then the extra properties,
in that order (CONVENTIONS.md).
"""

from __future__ import annotations

import io
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.io.files import reading_file

# PLY type name -> numpy type code (both the classic and the sized names).
PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
# numpy type code -> the PLY name we write.
_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
              "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}

MAX_HEADER_BYTES = 1 << 20
# Colour property triplets we recognise, in order of preference.
COLOR_NAMES = (("red", "green", "blue"), ("diffuse_red", "diffuse_green", "diffuse_blue"),
               ("r", "g", "b"))
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class _Property:
    name: str
    dtype: str  # numpy type code of the value (of each item for lists)
    count_dtype: str | None = None  # numpy type code of a list's length; None for scalars


@dataclass(frozen=True)
class _Element:
    name: str
    count: int
    properties: tuple[_Property, ...]

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype is not None for p in self.properties)


def _parse_header(raw: bytes, path: Path) -> tuple[str, list[_Element], int]:
    """Return (format, elements, header length in bytes)."""
    if not raw.startswith(b"ply"):
        raise InputError("not a PLY file (no 'ply' magic)", path=path)
    m = re.search(rb"end_header[ \t]*\r?\n", raw)
    if m is None:
        if len(raw) >= MAX_HEADER_BYTES:
            raise InputError(f"PLY header longer than {MAX_HEADER_BYTES} bytes", path=path)
        raise InputError("truncated PLY header (no end_header line)", path=path)
    try:
        text = raw[:m.start()].decode("ascii")
    except UnicodeDecodeError:
        raise InputError("PLY header is not ASCII text", path=path) from None
    lines = text.splitlines()
    if not lines or lines[0].strip() != "ply":
        raise InputError("not a PLY file (first line is not 'ply')", path=path)
    fmt = None
    elements: list[_Element] = []
    props: list[_Property] = []
    current: tuple[str, int] | None = None

    def close():
        if current is not None:
            elements.append(_Element(current[0], current[1], tuple(props)))

    for lineno, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        bad = f"bad PLY header line {lineno}: {line.strip()[:60]!r}"
        if key == "format":
            if len(words) != 3 or words[1] not in _FORMATS or fmt is not None:
                raise InputError(bad, path=path)
            fmt = words[1]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(bad, path=path)
            close()
            current, props = (words[1], int(words[2])), []
        elif key == "property":
            if current is None:
                raise InputError(f"{bad} (property before any element)", path=path)
            if len(words) == 3 and words[1] in PLY_TYPES:
                prop = _Property(words[2], PLY_TYPES[words[1]])
            elif (len(words) == 5 and words[1] == "list" and words[2] in PLY_TYPES
                  and words[3] in PLY_TYPES and PLY_TYPES[words[2]][0] in "iu"):
                prop = _Property(words[4], PLY_TYPES[words[3]], PLY_TYPES[words[2]])
            else:
                raise InputError(bad, path=path)
            if any(p.name == prop.name for p in props):
                raise InputError(f"{bad} (duplicate property)", path=path)
            props.append(prop)
        else:
            raise InputError(bad, path=path)
    close()
    if fmt is None:
        raise InputError("PLY header has no format line", path=path)
    return fmt, elements, m.end()


def _scalar_dtype(element: _Element, order: str) -> np.dtype:
    return np.dtype([(p.name, order + p.dtype) for p in element.properties])


def _skip_binary_element(fh, element: _Element, order: str, offset: int, size: int,
                         path: Path) -> int:
    """Offset just past ``element`` in a binary body (lists are walked row by row)."""
    if not element.has_lists:
        end = offset + element.count * _scalar_dtype(element, order).itemsize
        if end > size:
            raise InputError(f"truncated binary body in element '{element.name}'", path=path)
        return end
    # Rows of variable length: each row takes at least one byte, so the loop is bounded by the
    # bytes left in the file.
    if element.count > size - offset:
        raise InputError(f"truncated binary body in element '{element.name}'", path=path)
    fh.seek(offset)
    data = fh.read()
    pos = 0
    for _ in range(element.count):
        for p in element.properties:
            if p.count_dtype is None:
                pos += np.dtype(p.dtype).itemsize
                continue
            csize = np.dtype(p.count_dtype).itemsize
            if pos + csize > len(data):
                raise InputError(f"truncated binary body in element '{element.name}'", path=path)
            n = int(np.frombuffer(data, order + p.count_dtype, 1, pos)[0])
            if n < 0:
                raise InputError(f"negative list length in element '{element.name}'", path=path)
            pos += csize + n * np.dtype(p.dtype).itemsize
        if pos > len(data):
            raise InputError(f"truncated binary body in element '{element.name}'", path=path)
    return offset + pos


def read_ply(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read the vertex element of a PLY file.

    Args:
        path: the file.

    Returns:
        (vertices, info): a 1-D structured array with one field per vertex property (native
        byte order), and {"format": the PLY format name}.

    Raises:
        InputError: malformed header or body, naming the file.
    """
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        raw = fh.read(MAX_HEADER_BYTES)
        fmt, elements, offset = _parse_header(raw, path)
        vertex = next((e for e in elements if e.name == "vertex"), None)
        if vertex is None:
            raise InputError("PLY file has no vertex element", path=path)
        if vertex.has_lists:
            raise InputError("list properties in the vertex element are not supported", path=path)
        names = {p.name for p in vertex.properties}
        missing = [c for c in "xyz" if c not in names]
        if missing:
            raise InputError(f"vertex element has no '{missing[0]}' property", path=path)
        if vertex.count == 0:
            raise InputError("no points (element vertex 0)", path=path)
        before = elements[:elements.index(vertex)]
        order = _FORMATS[fmt]
        if order is None:
            return _read_ascii_vertices(fh, vertex, before, offset, path), {"format": fmt}
        for element in before:
            offset = _skip_binary_element(fh, element, order, offset, size, path)
        dtype = _scalar_dtype(vertex, order)
        have = (size - offset) // dtype.itemsize
        if have < vertex.count:
            raise InputError(f"truncated binary body: {have} of {vertex.count} vertices", path=path)
        fh.seek(offset)
        arr = np.fromfile(fh, dtype=dtype, count=vertex.count)
    if len(arr) < vertex.count:
        raise InputError(f"truncated binary body: {len(arr)} of {vertex.count} vertices", path=path)
    if not dtype.isnative:
        arr = arr.astype(_scalar_dtype(vertex, "="))
    return arr, {"format": fmt}


@dataclass(frozen=True, eq=False)
class VertexViews:
    """A binary PLY's vertex block read once, its coordinates and colours as zero-copy views.

    Attributes:
        points: (N, 3) float32 x, y, z, a strided view of the records (not contiguous).
        colors: (N, 3) uint8 RGB view, or None when the file has no colour.
        nonfinite: points with a NaN or infinite coordinate (left in place; a slab never
            holds them).
    """

    points: np.ndarray
    colors: np.ndarray | None
    nonfinite: int


def _adjacent_fields(dtype: np.dtype, names, code: str) -> int | None:
    """Offset of ``names`` when they are consecutive native fields of type ``code``, else None."""
    fields = dtype.fields
    if not all(n in fields for n in names):
        return None
    first = fields[names[0]][1]
    size = np.dtype(code).itemsize
    for i, n in enumerate(names):
        ft, off = fields[n][:2]
        if ft != np.dtype(code) or not ft.isnative or off != first + i * size:
            return None
    return first


def read_ply_views(path: str | os.PathLike) -> VertexViews | None:
    """x y z and colours of a binary PLY as views of one read of its vertex block.

    The fast path for commands that need only part of a cloud (``lvlgpu levels`` rasterises one
    slab): no contiguous copy of all points, no float64 conversion. It applies when x, y, z are
    adjacent float32 properties and the colours (if any) adjacent uint8 ones (ascii bodies are
    parsed into such records too); anything else returns None and the caller reads the file with
    :func:`lvlgpu.io.clouds.read_cloud`, which accepts every layout. Malformed files raise
    exactly as ``read_cloud`` does.

    Args:
        path: a .ply file.

    Returns:
        :class:`VertexViews`, or None (another layout).

    Raises:
        InputError: unreadable, empty or malformed file, or every point non-finite; the message
            names the file.
    """
    path = Path(path)
    with reading_file(path):
        records, _ = read_ply(path)
    xyz = _adjacent_fields(records.dtype, ("x", "y", "z"), "f4")
    if xyz is None:
        return None
    stride = records.dtype.itemsize
    colors = None
    names = set(records.dtype.names)
    for triple in COLOR_NAMES:
        if all(n in names for n in triple):
            at = _adjacent_fields(records.dtype, triple, "u1")
            if at is None:
                return None  # colours read_cloud converts (16-bit, float, scattered)
            colors = np.lib.stride_tricks.as_strided(records[triple[0]], shape=(len(records), 3),
                                                     strides=(stride, 1), writeable=False)
            break
    points = np.lib.stride_tricks.as_strided(records["x"], shape=(len(records), 3), strides=(stride, 4),
                                             writeable=False)
    nonfinite = 0
    with np.errstate(over="ignore", invalid="ignore"):
        check = points[:, 0].sum() + points[:, 1].sum() + points[:, 2].sum()  # finite unless a point is not (or overflow)
    if not np.isfinite(check):
        finite = np.isfinite(points)
        nonfinite = int(len(points) - np.count_nonzero(finite[:, 0] & finite[:, 1] & finite[:, 2]))
        if nonfinite == len(points):
            raise InputError(f"no points (all {nonfinite} are NaN or infinite)", path=path)
    return VertexViews(points, colors, nonfinite)


def _read_ascii_vertices(fh, vertex: _Element, before: list[_Element], offset: int,
                         path: Path) -> np.ndarray:
    fh.seek(offset)
    try:
        text = fh.read().decode("ascii")
    except UnicodeDecodeError:
        raise InputError("ascii PLY body has non-ASCII bytes", path=path) from None
    skip = sum(e.count for e in before)
    if skip > text.count("\n") + 1:
        raise InputError("truncated ascii body (elements before vertex)", path=path)
    ncol = len(vertex.properties)
    try:
        values = loadtxt_quiet(text, skiprows=skip, max_rows=vertex.count)
    except ValueError as exc:
        raise InputError(f"bad ascii vertex data ({str(exc).splitlines()[0][:80]})",
                         path=path) from None
    if values.shape[0] < vertex.count:
        raise InputError(f"truncated ascii body: {values.shape[0]} of {vertex.count} vertices",
                         path=path)
    if values.shape[1] != ncol:
        raise InputError(f"ascii vertex rows have {values.shape[1]} values, the header declares "
                         f"{ncol}", path=path)
    out = np.empty(vertex.count, dtype=_scalar_dtype(vertex, "="))
    for i, p in enumerate(vertex.properties):
        col = values[:, i]
        if p.dtype[0] in "iu":
            info = np.iinfo(p.dtype)
            ok = np.isfinite(col) & (col == np.round(col)) & (col >= info.min) & (col <= info.max)
            if not ok.all():
                raise InputError(f"property '{p.name}' has a value that is not a {p.dtype} "
                                 "integer", path=path)
        out[p.name] = col
    return out


def _ply_type(dtype: np.dtype, name: str) -> str:
    code = dtype.kind + str(dtype.itemsize)
    if code not in _PLY_NAMES:
        raise InputError(f"dtype {dtype} has no PLY type", key=f"extra[{name!r}]")
    return _PLY_NAMES[code]


def write_ply(path: Path, vertices: np.ndarray, *, binary: bool = True) -> None:
    """Write a 1-D structured array as the vertex element of a PLY file.

    Args:
        path: the file to write (the caller makes it atomic).
        vertices: (N,) structured array; each field becomes one property, in field order.
        binary: binary_little_endian (default) or ascii.
    """
    dtype = np.dtype([(n, vertices.dtype[n].newbyteorder("<")) for n in vertices.dtype.names])
    lines = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
             "comment lvlgpu", f"element vertex {len(vertices)}"]
    lines += [f"property {_ply_type(dtype[n], n)} {n}" for n in dtype.names]
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    with open(path, "wb") as fh:
        fh.write(header)
        if binary:
            vertices.astype(dtype, copy=False).tofile(fh)
        else:
            fmt = [("%.9g" if dtype[n] == np.float32 else "%.17g") if dtype[n].kind == "f"
                   else "%d" for n in dtype.names]
            np.savetxt(fh, vertices, fmt=fmt, delimiter=" ")
        fh.flush()
        os.fsync(fh.fileno())


def loadtxt_quiet(text: str, *, skiprows: int = 0, max_rows: int | None = None,
                  comments=None) -> np.ndarray:
    """np.loadtxt of whitespace-separated numbers to (rows, cols) float64, without its warning
    about empty input (an empty result is the caller's error to report)."""
    if max_rows is not None:  # a header may claim more rows than the text holds (or int64 can)
        max_rows = min(max_rows, text.count("\n") + 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return np.loadtxt(io.StringIO(text), dtype=np.float64, comments=comments,
                              skiprows=skiprows, max_rows=max_rows, ndmin=2)
        except ValueError as exc:  # numpy's wording names its own arguments (usecols, float64)
            raise ValueError(_loadtxt_reason(str(exc))) from None


_COLUMNS_CHANGED = re.compile(r"the number of columns changed from (\d+) to (\d+) at row (\d+)")
_NOT_A_NUMBER = re.compile(r"could not convert string (.{0,40}?) to float64 at row (\d+), column (\d+)")


def _loadtxt_reason(message: str) -> str:
    """np.loadtxt's ValueError message in the file's terms (row numbers count data rows from 1)."""
    m = _COLUMNS_CHANGED.search(message)
    if m:
        return f"row {m.group(3)} has {m.group(2)} values, the rows before it {m.group(1)}"
    m = _NOT_A_NUMBER.search(message)
    if m:
        return f"{m.group(1)} is not a number (row {int(m.group(2)) + 1}, column {m.group(3)})"
    return message.splitlines()[0][:80] if message else "unreadable numbers"


def valid_property_name(name: str) -> bool:
    """Whether ``name`` can be a PLY/PCD property name (a C identifier)."""
    return bool(_NAME_RE.match(name))
