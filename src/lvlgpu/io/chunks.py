"""Point clouds read chunk by chunk: the out-of-core front door.

``open_cloud(path)`` reads a cloud file's header only and returns a :class:`CloudFile`, a small
picklable description (a Dask worker gets it and reads its own rows); ``CloudFile.chunks(start,
stop)`` yields the rows ``[start, stop)`` of the file as :class:`CloudChunk` objects:

- PLY binary (little or big endian) and PCD binary: the vertex block through a read-only memory
  map, one chunk of records at a time; the pages of a chunk are released (``madvise``) once it is
  copied out, so the process's resident memory stays a few chunks, whatever the file's size;
- LAS/LAZ: laspy's chunk iterator (from a ``seek`` to ``start``);
- E57: :mod:`lvlgpu.io.e57`'s ``iter_e57_chunks`` where that module exists (issue 25, part A);
- every other layout (ascii PLY and PCD, binary_compressed PCD, XYZ/TXT, NPY, a PLY whose x, y, z
  or colours are not stored as plain float/uchar): the file is read whole by
  :func:`lvlgpu.io.clouds.read_cloud` and sliced (those formats are small in practice).

Concatenating the chunks' points gives exactly ``read_cloud(path).points`` (same float policy:
float32 where the file stores float32; same order; non-finite rows dropped and counted), and their
colours ``read_cloud(path).colors``: an out-of-core run sees the points an in-memory one does.
"""

from __future__ import annotations

import logging
import mmap
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.io.cloud_types import CloudChunk  # noqa: F401  (also this module's name for it)
from lvlgpu.io.files import reading_file

log = logging.getLogger(__name__)

CHUNK_POINTS = 1 << 20  # rows per chunk: 1 M points of a PLY's 15-byte records are 15 MB


@dataclass(frozen=True)
class CloudFile:
    """What :func:`open_cloud` learnt from a cloud file's header: enough to read any of its rows.

    Attributes:
        path: the file.
        count: rows in the file (finite or not).
        layout: "records" (a binary PLY/PCD vertex block read through a memory map), "las", "e57"
            or "whole" (read whole, then sliced).
        offset: byte offset of the first record ("records").
        descr: the records' numpy dtype description ("records").
        xyz: the fields of x, y, z ("records").
        rgb: the three uint8 colour fields, "packed" for a PCD's packed rgb/rgba, or None.
        packed: (field, is_float) of a PCD's packed colour, or None.
        size: the file's size in bytes when it was opened.
    """

    path: Path
    count: int
    layout: str
    offset: int = 0
    descr: list = field(default_factory=list)
    xyz: tuple = ("x", "y", "z")
    rgb: tuple | None = None
    packed: tuple | None = None
    size: int = 0

    @property
    def dtype(self) -> np.dtype:
        return np.dtype([tuple(d) for d in self.descr])

    def chunks(self, start: int = 0, stop: int | None = None, *,
               chunk_points: int = CHUNK_POINTS, colors: bool = True) -> Iterator[CloudChunk]:
        """The rows [start, stop) of the file in order, ``chunk_points`` rows a chunk (``colors``
        False: a binary file's colours are not copied out, for a pass that needs none).

        Raises:
            InputError: the file changed or cannot be read (naming it and, for a body that ends
                inside a chunk, the byte offset).
        """
        start = max(0, int(start))
        chunk_points = max(1, int(chunk_points))
        if self.layout == "whole":
            return _whole_chunks(self, start, stop, chunk_points)
        stop = self.count if stop is None else min(int(stop), self.count)
        if start >= stop:
            return iter(())
        if self.layout == "records":
            return _record_chunks(self, start, stop, chunk_points, colors)
        if self.layout == "las":
            return _las_chunks(self, start, stop, chunk_points)
        if self.layout == "e57":
            from lvlgpu.io import e57  # part A's module (issue 25)

            return e57.iter_e57_chunks(self.path, chunk_points=chunk_points, start=start, stop=stop)
        raise InputError(f"unknown chunk layout {self.layout!r}", path=self.path)


def iter_cloud_chunks(path: str | os.PathLike, *, chunk_points: int = CHUNK_POINTS, start: int = 0,
                      stop: int | None = None) -> Iterator[CloudChunk]:
    """Rows [start, stop) of a cloud file, chunk by chunk (:meth:`CloudFile.chunks`).

    Args:
        path: a cloud file (the formats of :func:`lvlgpu.io.clouds.read_cloud`).
        chunk_points: rows per chunk.
        start, stop: file rows to read (default: all).

    Raises:
        InputError: unknown suffix, unreadable, empty, malformed or truncated file (naming it).
    """
    return open_cloud(path).chunks(start, stop, chunk_points=chunk_points)


def cloud_count(path: str | os.PathLike) -> int:
    """Rows in a cloud file (its header's count; finite or not), without reading its body."""
    return open_cloud(path).count


def open_cloud(path: str | os.PathLike) -> CloudFile:
    """Read a cloud file's header (the body only where the format must be read whole).

    Raises:
        InputError: unknown suffix, unreadable, empty or malformed header, no points, a binary
            body shorter than the header declares (naming the byte offset where it ends).
    """
    from lvlgpu.io.clouds import _suffix

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".e57":
        try:
            from lvlgpu.io import e57
        except ImportError:
            e57 = None
        if e57 is not None and hasattr(e57, "iter_e57_chunks"):
            return CloudFile(path, int(e57.e57_count(path)), "e57")
    suffix = _suffix(path)
    with reading_file(path):
        size = path.stat().st_size
        if suffix == ".ply":
            found = _ply_records(path, size)
        elif suffix == ".pcd":
            found = _pcd_records(path, size)
        elif suffix in (".las", ".laz"):
            found = _las_file(path, size)
        else:
            found = None
    if found is not None:
        return found
    return CloudFile(path, -1, "whole", size=size)


# --- binary records through a memory map ---------------------------------------------------

def _truncated(path: Path, offset: int, itemsize: int, count: int, size: int, what: str) -> InputError:
    have = max(0, size - offset) // itemsize
    return InputError(f"truncated binary body: the file ends at byte {size}, inside {what} {have} of "
                      f"{count} (the body needs {offset + count * itemsize} bytes)", path=path)


def _ply_records(path: Path, size: int) -> CloudFile | None:
    from lvlgpu.io.ply import COLOR_NAMES, MAX_HEADER_BYTES, _FORMATS, _parse_header, _scalar_dtype, _skip_binary_element

    with open(path, "rb") as fh:
        fmt, elements, offset = _parse_header(fh.read(MAX_HEADER_BYTES), path)
        order = _FORMATS[fmt]
        vertex = next((e for e in elements if e.name == "vertex"), None)
        if order is None or vertex is None or vertex.has_lists or vertex.count == 0:
            return None  # ascii, or an error read_cloud words
        names = {p.name for p in vertex.properties}
        if not {"x", "y", "z"} <= names:
            return None
        for element in elements[:elements.index(vertex)]:
            offset = _skip_binary_element(fh, element, order, offset, size, path)
    dtype = _scalar_dtype(vertex, order)
    if offset + vertex.count * dtype.itemsize > size:
        raise _truncated(path, offset, dtype.itemsize, vertex.count, size, "vertex")
    xyz_kinds = {dtype[c].kind for c in "xyz"}
    if not xyz_kinds <= {"f"}:
        return None  # integer coordinates: read_cloud's float64 conversion
    rgb = None
    for triple in COLOR_NAMES:
        if all(n in names for n in triple):
            if any(dtype[n] != np.uint8 for n in triple):
                return None  # 16-bit or float colours are scaled over the whole file: read whole
            rgb = triple
            break
    return CloudFile(path, vertex.count, "records", offset, _descr(dtype), ("x", "y", "z"), rgb, None, size)


def _pcd_records(path: Path, size: int) -> CloudFile | None:
    from lvlgpu.io.pcd import MAX_HEADER_BYTES, _parse_header

    with open(path, "rb") as fh:
        header = _parse_header(fh.read(MAX_HEADER_BYTES), path)
    if header.data != "binary" or header.points == 0:
        return None
    fields = {f.name: f for f in header.fields}
    if not {"x", "y", "z"} <= set(fields) or any(fields[c].type != "F" or fields[c].count != 1 for c in "xyz"):
        return None
    dtype = header.record_dtype()
    if header.length + header.points * dtype.itemsize > size:
        raise _truncated(path, header.length, dtype.itemsize, header.points, size, "point")
    rgb, packed = None, None
    for name in ("rgb", "rgba"):
        f = fields.get(name)
        if f is not None and f.size == 4 and f.count == 1:
            packed = (name, f.type == "F")
            break
    if packed is None and {"red", "green", "blue"} <= set(fields):
        if any(fields[c].dtype != np.uint8 or fields[c].count != 1 for c in ("red", "green", "blue")):
            return None
        rgb = ("red", "green", "blue")
    return CloudFile(path, header.points, "records", header.length, _descr(dtype), ("x", "y", "z"), rgb, packed, size)


def _descr(dtype: np.dtype) -> list:
    out = []
    for name in dtype.names:
        sub = dtype.fields[name][0]
        out.append((name, sub.base.str, sub.shape) if sub.shape else (name, sub.str))
    return out


def _record_chunks(cf: CloudFile, start: int, stop: int, chunk_points: int,
                   colors: bool = True) -> Iterator[CloudChunk]:
    dtype = cf.dtype
    item = dtype.itemsize
    with reading_file(cf.path):
        with open(cf.path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if cf.offset + cf.count * item > size:  # shortened since it was opened
                raise _truncated(cf.path, cf.offset, item, cf.count, size, "record")
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        for i in range(start, stop, chunk_points):
            j = min(stop, i + chunk_points)
            lo = cf.offset + i * item
            recs = np.frombuffer(mm, dtype=dtype, count=j - i, offset=lo)
            chunk = _chunk_of_records(cf, recs, i, colors)
            del recs
            _release(mm, lo, (j - i) * item)
            yield chunk
    finally:
        try:
            mm.close()
        except BufferError:  # a consumer kept a view (never ours: every chunk is a copy)
            pass


_PAGE = mmap.PAGESIZE


def _release(mm: mmap.mmap, lo: int, length: int) -> None:
    """Drop the mapped pages of a chunk from this process's resident memory (they stay in the page
    cache): without it a memory map of the whole file counts every page read towards the RSS."""
    if not hasattr(mm, "madvise") or not hasattr(mmap, "MADV_DONTNEED"):
        return
    first = lo // _PAGE * _PAGE
    end = lo + length
    try:
        mm.madvise(mmap.MADV_DONTNEED, first, min(end, len(mm)) - first)
    except (OSError, ValueError):
        pass


def _chunk_of_records(cf: CloudFile, recs: np.ndarray, start: int, want_colors: bool = True) -> CloudChunk:
    from lvlgpu.io.clouds import _gather

    native = recs.dtype.isnative
    cols = [recs[c] for c in cf.xyz]
    ftype = np.float32 if all(c.dtype == np.float32 for c in cols) else np.float64
    if not native or any(not c.dtype.isnative for c in cols):
        cols = [c.astype(c.dtype.newbyteorder("=")) for c in cols]
        ftype = np.float32 if all(c.dtype == np.float32 for c in cols) else np.float64
    points = _gather(cols, ftype)
    colors = None
    if not want_colors:
        pass
    elif cf.packed is not None:
        name, is_float = cf.packed
        col = recs[name]
        packed = (col.astype(col.dtype.newbyteorder("=")).view(np.uint32) if is_float
                  else col.astype(np.uint32))
        colors = np.empty((len(recs), 3), np.uint8)
        colors[:, 0] = (packed >> 16) & 255
        colors[:, 1] = (packed >> 8) & 255
        colors[:, 2] = packed & 255
    elif cf.rgb is not None:
        colors = _gather([recs[c] for c in cf.rgb], np.uint8)
    return _finite_chunk(points, colors, start, len(recs))


def _finite_chunk(points: np.ndarray, colors, start: int, rows: int) -> CloudChunk:
    """The chunk with its non-finite rows dropped (counted), as read_cloud drops them."""
    finite = np.isfinite(points)
    if finite.all():
        return CloudChunk(points, colors, start, rows, 0)
    ok = finite[:, 0] & finite[:, 1] & finite[:, 2]
    return CloudChunk(np.ascontiguousarray(points[ok]), None if colors is None else colors[ok], start, rows,
                      int(rows - np.count_nonzero(ok)))


# --- LAS / LAZ: laspy's chunk iterator -------------------------------------------------------

def _las_file(path: Path, size: int) -> CloudFile:
    from lvlgpu.io.clouds import _laspy

    laspy = _laspy()
    try:
        with laspy.open(path) as reader:
            count = int(reader.header.point_count)
            dims = set(reader.header.point_format.dimension_names)
            has_rgb = {"red", "green", "blue"} <= dims
            wide = False
            if has_rgb:  # read_cloud's rule, over the whole file: 8-bit values stored as c * 256
                for pts in reader.chunk_iterator(CHUNK_POINTS):
                    if max(int(np.max(pts[c], initial=0)) for c in ("red", "green", "blue")) > 255:
                        wide = True
                        break
    except InputError:
        raise
    except Exception as exc:  # laspy's errors are many and undocumented: each is bad input here
        raise InputError(f"cannot read LAS/LAZ ({type(exc).__name__}: {str(exc)[:80]})", path=path) from None
    if count == 0:
        raise InputError("no points", path=path)
    rgb = None if not has_rgb else (("red", "green", "blue") if not wide else ("wide",))
    return CloudFile(path, count, "las", rgb=rgb, size=size)


def _las_chunks(cf: CloudFile, start: int, stop: int, chunk_points: int) -> Iterator[CloudChunk]:
    from lvlgpu.io.clouds import _laspy

    laspy = _laspy()
    try:
        with laspy.open(cf.path) as reader:
            if start:
                reader.seek(start)
            at = start
            while at < stop:
                recs = reader.read_points(min(chunk_points, stop - at))
                n = len(recs)
                if n == 0:
                    raise InputError(f"truncated LAS/LAZ body: {at} of {cf.count} points", path=cf.path)
                points = np.empty((n, 3), np.float64)
                points[:, 0], points[:, 1], points[:, 2] = recs.x, recs.y, recs.z
                colors = None
                if cf.rgb is not None:
                    rgb = np.stack([np.asarray(recs[c]) for c in ("red", "green", "blue")], axis=1)
                    colors = (rgb >> 8 if cf.rgb == ("wide",) else rgb).astype(np.uint8)
                yield _finite_chunk(points, colors, at, n)
                at += n
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"cannot read LAS/LAZ ({type(exc).__name__}: {str(exc)[:80]})", path=cf.path) from None


# --- everything else: read whole, then sliced -------------------------------------------------

def _whole_chunks(cf: CloudFile, start: int, stop: int, chunk_points: int) -> Iterator[CloudChunk]:
    """A cloud read_cloud reads whole, in chunks. Its rows are the finite points (the file's other
    rows are gone once read), so ``count`` is -1 until read: ``stop`` None reads them all."""
    from lvlgpu.io.clouds import read_cloud

    cloud = read_cloud(cf.path)
    n = len(cloud.points)
    stop = n if stop is None or stop < 0 else min(stop, n)
    for i in range(start, stop, chunk_points):
        j = min(stop, i + chunk_points)
        cols = None if cloud.colors is None else cloud.colors[i:j]
        # the rows read_cloud dropped are counted once, with the first chunk
        skipped = cloud.skipped_nonfinite if i == 0 else 0
        yield CloudChunk(np.ascontiguousarray(cloud.points[i:j]), cols, i, j - i + skipped, skipped)


@dataclass(frozen=True, eq=False)
class ArrayCloud:
    """Arrays already in memory, read like a :class:`CloudFile` (chunks are views' copies of
    rows): the in-memory and the out-of-core runs share one code path.

    Attributes:
        points: (N, 3) float array (non-finite rows are dropped chunk by chunk, and counted).
        colors: (N, 3) uint8 or None.
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    path: Path | None = None
    layout: str = "arrays"

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    def chunks(self, start: int = 0, stop: int | None = None, *,
               chunk_points: int = CHUNK_POINTS, colors: bool = True) -> Iterator[CloudChunk]:
        stop = self.count if stop is None else min(int(stop), self.count)
        for i in range(max(0, int(start)), stop, max(1, int(chunk_points))):
            j = min(stop, i + chunk_points)
            pts = np.ascontiguousarray(self.points[i:j])
            if pts.dtype not in (np.float32, np.float64):
                pts = pts.astype(np.float64)
            cols = None if self.colors is None else np.ascontiguousarray(self.colors[i:j])
            yield _finite_chunk(pts, cols, i, j - i)
