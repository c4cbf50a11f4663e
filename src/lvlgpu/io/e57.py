"""E57 files (ASTM E2807, terrestrial laser scanners): every scan with its pose, read and written.

Reading: every scan of the ``data3D`` list, cartesian or spherical, with its pose applied, in the
file's common frame; intensity (float32, as stored); colour scaled from the file's colorLimits
(8-bit, 16-bit or float colour) to uint8. Points flagged invalid (``cartesianInvalidState`` /
``sphericalInvalidState`` != 0) are dropped and counted, as are non-finite ones.

Untrusted files: libE57 (through pye57) can crash its process on a malformed file, so the parsing
runs in a child process (:mod:`lvlgpu.io.e57_child`, started per read); a crash, an exception or
a broken stream there becomes :class:`~lvlgpu.errors.InputError` naming the file. Writing runs
here: the data are ours.

Float policy: coordinates and poses in float64 (E57 stores doubles and scaled integers; a
pose is applied in float64 so a building-sized frame keeps its millimetres).

Needs the ``e57`` extra (pye57).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from lvlgpu.errors import InputError

log = logging.getLogger(__name__)

E57_EXTRA_HINT = "reading or writing E57 needs pye57: pip install 'lvlgpu[e57]'"
DEFAULT_CHUNK_POINTS = 1 << 20
_CHILD = Path(__file__).with_name("e57_child.py")
_HEADER_LIMIT = 1 << 26  # a metadata message larger than 64 MiB is not one the child sends


from lvlgpu.io.cloud_types import Cloud, CloudChunk  # the readers' types (io/chunks.py, io/clouds.py)


@dataclass(frozen=True, eq=False)
class _Block:
    """One block of one scan, in the common frame (the reader's unit)."""

    scan: int
    start: int
    rows: int
    points: np.ndarray
    colors: np.ndarray | None
    intensity: np.ndarray | None


@dataclass(frozen=True, eq=False)
class E57Scan:
    """One scan (one scanner position) of an E57 file.

    Attributes:
        points: (N, 3) float64, metres, in the file's common frame (the pose applied).
        colors: (N, 3) uint8 RGB, or None.
        intensity: (N,) float32 as stored, or None.
        pose: (4, 4) float64, the scan's own frame -> the common frame; None when the file gives
            the scan no pose (its points are then in the common frame as stored).
        name: the scan's name.
        skipped: points dropped (flagged invalid or non-finite).
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    intensity: np.ndarray | None = None
    pose: np.ndarray | None = None
    name: str = ""
    skipped: int = 0

    def __len__(self) -> int:
        return len(self.points)


# --- pure kernels -------------------------------------------------------------------------

def quaternion_matrix(q) -> np.ndarray:
    """(w, x, y, z) -> the (3, 3) rotation matrix (the quaternion is normalised first).

    Raises:
        InputError: a zero or non-finite quaternion (key ``rotation``).
    """
    q = np.asarray(q, np.float64)
    norm = float(np.linalg.norm(q))
    if q.shape != (4,) or not np.isfinite(norm) or norm == 0.0:
        raise InputError(f"not a rotation quaternion: {q.tolist()}", key="rotation")
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_quaternion(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    r = np.asarray(r, np.float64)
    t = np.trace(r)
    cands = [t, r[0, 0], r[1, 1], r[2, 2]]
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i, j, m = [(0, 1, 2), (1, 2, 0), (2, 0, 1)][k - 1]
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[m, m])
        v = np.empty(3)
        v[i] = s / 4
        v[j] = (r[j, i] + r[i, j]) / s
        v[m] = (r[m, i] + r[i, m]) / s
        q = [(r[m, j] - r[j, m]) / s, *v]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def pose_matrix(rotation=None, translation=None) -> np.ndarray:
    """E57 pose (quaternion w, x, y, z; translation x, y, z; either may be None) -> (4, 4)."""
    m = np.eye(4)
    if rotation is not None:
        m[:3, :3] = quaternion_matrix(rotation)
    if translation is not None:
        t = np.asarray(translation, np.float64)
        if t.shape != (3,) or not np.isfinite(t).all():
            raise InputError(f"not a translation: {t.tolist()}", key="translation")
        m[:3, 3] = t
    return m


def spherical_to_cartesian(r: np.ndarray, azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """E57 spherical (range m, azimuth and elevation rad; (n,) each) -> (n, 3) float64 x, y, z.

    x = r cos(el) cos(az), y = r cos(el) sin(az), z = r sin(el) (the standard's definition).
    """
    rc = r * np.cos(elevation)
    return np.stack([rc * np.cos(azimuth), rc * np.sin(azimuth), r * np.sin(elevation)], axis=1)


def apply_pose(points: np.ndarray, pose: np.ndarray | None) -> np.ndarray:
    """(n, 3) points, (4, 4) pose or None -> (n, 3) float64 pose applied (R p + t).

    Element by element, in a fixed order, not through a matrix product: BLAS may round a row
    differently with the block it falls in, and a chunked read must give the bits of a whole one.
    """
    points = np.asarray(points, np.float64)
    if pose is None or np.array_equal(pose, np.eye(4)):
        return points
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    out = np.empty_like(points)
    for i in range(3):
        r = pose[i]
        out[:, i] = ((r[0] * x + r[1] * y) + r[2] * z) + r[3]
    return out


def colours_to_uint8(raw: np.ndarray, limits) -> np.ndarray:
    """(n, 3) colour as stored (uint16, or float32 of integer or float values) -> (n, 3) uint8.

    Each channel is mapped from its [minimum, maximum] (the file's colorLimits, else the field's
    declared range) onto 0..255 and rounded: 0..255 stays as it is, 0..65535 is divided by 257,
    0..1 floats are multiplied by 255. Values outside the limits are clipped.
    """
    out = np.empty(raw.shape, np.uint8)
    for c in range(3):
        lo, hi = limits[c] if limits is not None else (None, None)
        if lo == 0.0 and hi == 255.0 and raw.dtype.kind in "iu":  # 8-bit colour: as it is
            out[:, c] = np.minimum(raw[:, c], 255)
            continue
        v = raw[:, c].astype(np.float64)
        if lo is None or hi is None or not hi > lo:  # no usable limits: guess from the values
            top = float(v.max(initial=0.0))
            lo, hi = 0.0, (1.0 if top <= 1.0 else 255.0 if top <= 255.0 else 65535.0)
        if lo == 0.0 and hi == 255.0:
            scaled = v
        else:
            scaled = (v - lo) * (255.0 / (hi - lo))
        out[:, c] = np.clip(np.round(scaled), 0, 255)
    return out


# --- the child process --------------------------------------------------------------------

def _child_env() -> dict:
    # No faulthandler dump: a crash is reported by its signal, in one line.
    return dict(os.environ, PYTHONFAULTHANDLER="")


class _Child:
    """The parsing child of one E57 file and its message stream."""

    def __init__(self, path: Path, chunk_points: int, start: int, stop: int):
        self.path = path
        self.max_count = chunk_points
        self.stderr = tempfile.TemporaryFile()  # a file, not a pipe: a chatty child cannot block
        # -P: the script's folder (io/) must not shadow modules numpy imports.
        self.proc = subprocess.Popen([sys.executable, "-P", str(_CHILD), str(path), str(chunk_points),
                                      str(start), str(stop)],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=self.stderr, env=_child_env())
        self.stream = self.proc.stdout

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.stream.close()
        self.proc.wait()
        self.stderr.close()

    def _exact(self, n: int) -> bytes:
        data = self.stream.read(n)
        if data is None or len(data) < n:
            raise self._broken()
        return data

    def _broken(self) -> InputError:
        """The stream ended early: say why (a crash, or an unexpected exit)."""
        code = self.proc.wait()
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            return InputError(f"the E57 library crashed reading the file ({name}); the file is "
                              "malformed or not supported", path=self.path)
        self.stderr.seek(0)
        tail = self.stderr.read()[-2000:].decode("utf-8", "replace").strip().splitlines()
        why = tail[-1][:160] if tail else f"exit status {code}"
        return InputError(f"cannot read E57 (the reader stopped: {why})", path=self.path)

    def messages(self) -> Iterator[tuple[dict, dict[str, np.ndarray]]]:
        while True:
            size = int.from_bytes(self._exact(8), "little")
            if size > _HEADER_LIMIT:
                raise InputError("cannot read E57 (the reader sent garbage)", path=self.path)
            header = json.loads(self._exact(size).decode("utf-8"))
            arrays = {}
            for name, dtype, count in header.get("arrays", ()):
                if np.dtype(dtype).kind not in "fiu" or not 0 <= int(count) <= self.max_count:
                    # a broken child must not choose our buffers
                    raise InputError("cannot read E57 (the reader sent garbage)", path=self.path)
                a = np.empty(int(count), np.dtype(dtype))
                view = memoryview(a).cast("B")
                got = 0
                while got < len(view):
                    n = self.stream.readinto(view[got:])
                    if not n:
                        raise self._broken()
                    got += n
                arrays[name] = a
            kind = header.get("kind")
            if kind == "error":
                if header.get("message") == "no-pye57":
                    raise InputError(E57_EXTRA_HINT, path=self.path)
                raise InputError(f"not a readable E57 file ({header.get('message')})", path=self.path)
            yield header, arrays
            if kind == "end":
                return


@contextlib.contextmanager
def _open_child(path: Path, chunk_points: int, start: int, stop: int):
    child = _Child(path, chunk_points, start, stop)
    try:
        yield child
    finally:
        child.close()


def _check_path(path: Path) -> None:
    if not path.exists():
        raise InputError("no such file", path=path)
    if not path.is_file():
        raise InputError("is not a file", path=path)
    if not os.access(path, os.R_OK):
        raise InputError("cannot read (permission denied)", path=path)
    if path.stat().st_size == 0:
        raise InputError("empty file (0 bytes)", path=path)


def _block(scan: dict, pose, arrays: dict[str, np.ndarray], index: int, start: int) -> _Block:
    """One block as sent by the child -> the block in the common frame, invalid points dropped."""
    if scan["coords"] == "cartesian":
        xyz = np.stack([arrays["cartesianX"], arrays["cartesianY"], arrays["cartesianZ"]], axis=1)
        state = arrays.get("cartesianInvalidState")
    else:
        xyz = spherical_to_cartesian(arrays["sphericalRange"], arrays["sphericalAzimuth"],
                                     arrays["sphericalElevation"])
        state = arrays.get("sphericalInvalidState")
    n = len(xyz)
    # State 1 (direction only) and 2 (no return) carry no usable position.
    keep = np.ones(n, bool) if state is None else state == 0
    xyz = apply_pose(xyz, pose)
    keep &= np.isfinite(xyz).all(axis=1)
    all_kept = bool(keep.all())

    def pick(a):
        return a if all_kept else a[keep]

    colors = None
    if all(c in arrays for c in ("colorRed", "colorGreen", "colorBlue")):
        raw = np.stack([arrays["colorRed"], arrays["colorGreen"], arrays["colorBlue"]], axis=1)
        colors = colours_to_uint8(pick(raw), scan["colour_limits"])
    intensity = np.ascontiguousarray(pick(arrays["intensity"])) if "intensity" in arrays else None
    return _Block(index, start, n, np.ascontiguousarray(pick(xyz)), colors, intensity)


def _scan_pose(scan: dict, path: Path) -> np.ndarray | None:
    pose = scan.get("pose")
    if pose is None:
        return None
    rotation, translation = pose.get("rotation"), pose.get("translation")
    try:
        if None in (rotation or ()) or None in (translation or ()):
            raise InputError("a component is missing or not a number")
        return pose_matrix(rotation, translation)
    except InputError as exc:
        raise InputError(f"scan {scan['name']!r}: bad pose ({exc.reason})", path=path) from None


def _check_range(chunk_points, start, stop) -> None:
    if not isinstance(chunk_points, (int, np.integer)) or chunk_points < 1:
        raise InputError(f"must be an integer >= 1, got {chunk_points!r}", key="chunk_points")
    if not isinstance(start, (int, np.integer)) or start < 0:
        raise InputError(f"must be an integer >= 0, got {start!r}", key="start")
    if stop is not None and (not isinstance(stop, (int, np.integer)) or stop < start):
        raise InputError(f"must be an integer >= start, got {stop!r}", key="stop")


def _stream(path: Path, chunk_points: int, start: int = 0, stop: int | None = None
            ) -> Iterator[tuple[list[dict], _Block | None]]:
    """(scans metadata, block) pairs: first (scans, None), then one per block of rows in range."""
    _check_range(chunk_points, start, stop)
    _check_path(path)
    with _open_child(path, int(chunk_points), int(start), -1 if stop is None else int(stop)) as child:
        scans = poses = None
        for header, arrays in child.messages():
            kind = header.get("kind")
            if kind == "file":
                scans = header["scans"]
                poses = [_scan_pose(s, path) for s in scans]
                for s in scans:
                    if s["coords"] is None and s["points"] > 0:
                        raise InputError(f"scan {s['name']!r} has neither cartesian nor spherical "
                                         "coordinates", path=path)
                if not sum(s["points"] for s in scans):
                    plural = "" if len(scans) == 1 else "s"
                    raise InputError(f"no points ({len(scans)} scan{plural}, 0 points)", path=path)
                yield scans, None
            elif kind == "block" and scans is not None:
                i = int(header["scan"])
                yield scans, _block(scans[i], poses[i], arrays, i, int(header["row"]))
            elif kind == "end":
                return
            else:
                raise InputError("cannot read E57 (the reader sent an unexpected message)", path=path)
        raise InputError("cannot read E57 (the reader ended without finishing)", path=path)


def iter_e57_chunks(path: str | os.PathLike, *, chunk_points: int = DEFAULT_CHUNK_POINTS,
                    start: int = 0, stop: int | None = None) -> Iterator[CloudChunk]:
    """Stream an E57 file scan by scan, block by block, in the file's common frame.

    Rows count every scan's points in file order (as :func:`e57_count` does); a chunk never spans
    two scans. Memory stays bounded by ``chunk_points`` (a block of every field in the child,
    one in flight in the pipe, one here), not by the file. libE57 cannot seek, so rows before
    ``start`` are decoded and dropped (whole scans before it are skipped unread).

    Args:
        path: the .e57 file.
        chunk_points: the most rows per chunk (libE57 reads blocks of this many).
        start, stop: the rows [start, stop) of the file (stop None: to the end).

    Yields:
        CloudChunk (io/chunks.py's protocol): points float64, colours uint8 or None,
        ``skipped_nonfinite`` the rows flagged invalid or not finite (a chunk may hold 0 points).
        Concatenated, the chunks' points are ``read_cloud(path).points``.

    Raises:
        InputError: unreadable, malformed or empty file, or a crash of the library; the
            message names the file.
    """
    path = Path(path)
    has_colour = None
    for scans, block in _stream(path, chunk_points, start, stop):
        if block is None:
            # read_cloud keeps colour only when every scan has it; so do the chunks
            has_colour = all(s["colour_limits"] is not None for s in scans if s["points"])
            continue
        yield CloudChunk(points=block.points, colors=block.colors if has_colour else None,
                         start=block.start, rows=block.rows,
                         skipped_nonfinite=block.rows - len(block.points))


def e57_count(path: str | os.PathLike) -> int:
    """Rows (points, valid or not) of every scan of an E57 file, from its metadata alone."""
    path = Path(path)
    for scans, _ in _stream(path, 1, 0, 0):
        return int(sum(s["points"] for s in scans))
    raise InputError("cannot read E57 (no metadata)", path=path)


def _collect(path: Path, chunk_points: int) -> tuple[list[dict], list, dict[int, list[_Block]]]:
    """Every block of the file: (scans metadata, poses, scan index -> its blocks in order)."""
    parts: dict[int, list[_Block]] = {}
    scans: list[dict] = []
    poses: list = []
    for scans, block in _stream(path, chunk_points):
        if block is None:
            poses = [_scan_pose(s, path) for s in scans]
        else:
            parts.setdefault(block.scan, []).append(block)
    for i, meta in enumerate(scans):
        skipped = sum(b.rows - len(b.points) for b in parts.get(i, ()))
        if skipped:
            log.info("%s: scan %r: skipped %d invalid or non-finite points of %d", path, meta["name"],
                     skipped, meta["points"])
    if not any(len(b.points) for blocks in parts.values() for b in blocks):
        total = sum(s["points"] for s in scans)
        raise InputError(f"no points (all {total} are flagged invalid or are not finite)", path=path)
    return scans, poses, parts


def _joined(arrays: list):
    """One array of the blocks' arrays (None when a block has none)."""
    if any(a is None for a in arrays):
        return None
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


def read_e57_scans(path: str | os.PathLike, *, chunk_points: int = DEFAULT_CHUNK_POINTS) -> list[E57Scan]:
    """Read every scan of an E57 file, each on its own (the positions of ``lvlgpu register``).

    Returns:
        One :class:`E57Scan` per scan with points, in file order (scans without points are
        left out).

    Raises:
        InputError: as :func:`iter_e57_chunks`, and when no scan has a valid point.
    """
    path = Path(path)
    scans, poses, parts = _collect(path, chunk_points)
    out = []
    for i, meta in enumerate(scans):
        blocks = [b for b in parts.get(i, ()) if len(b.points)]
        if blocks:
            out.append(E57Scan(_joined([b.points for b in blocks]), _joined([b.colors for b in blocks]),
                               _joined([b.intensity for b in blocks]), poses[i], meta["name"],
                               sum(b.rows - len(b.points) for b in parts[i])))
    return out


def read_e57(path: str | os.PathLike):
    """Every scan of an E57 file as one :class:`~lvlgpu.io.clouds.Cloud` in the common frame.

    ``extra`` holds ``intensity`` (float32, where every scan has it) and ``scan`` (uint16, the
    index of each point's scan in the file) when the file has several scans.
    ``skipped_invalid`` counts the points dropped (flagged invalid or non-finite).
    """
    path = Path(path)
    scans, _, parts = _collect(path, DEFAULT_CHUNK_POINTS)
    blocks = [b for i in sorted(parts) for b in parts[i] if len(b.points)]
    colors = _joined([b.colors for b in blocks])
    if colors is None and any(b.colors is not None for b in blocks):
        log.warning("%s: some scans have no colour; the cloud is read without colour", path)
    extra = {}
    intensity = _joined([b.intensity for b in blocks])
    if intensity is not None:
        extra["intensity"] = intensity
    if len(scans) > 1:
        extra["scan"] = np.concatenate([np.full(len(b.points), b.scan, np.uint16) for b in blocks])
    skipped = sum(b.rows - len(b.points) for bl in parts.values() for b in bl)
    return Cloud(_joined([b.points for b in blocks]), colors, extra, 0, path, skipped_invalid=skipped)


# --- writing ------------------------------------------------------------------------------

def have_pye57() -> bool:
    """Whether pye57 (the ``e57`` extra) is installed, without importing it."""
    import importlib.util

    return importlib.util.find_spec("pye57") is not None


def _pye57():
    try:
        from pye57 import libe57
    except ImportError:
        raise InputError(E57_EXTRA_HINT) from None
    return libe57


def _check_scan(k: int, scan: E57Scan) -> E57Scan:
    key = f"scans[{k}]"
    pts = np.asarray(scan.points)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.dtype.kind not in "fiu" or len(pts) == 0:
        raise InputError(f"points must be a non-empty (N, 3) numeric array, got {pts.shape} {pts.dtype}",
                         key=key)
    if not np.isfinite(pts).all():
        raise InputError("points must be finite", key=key)
    n = len(pts)
    colors = scan.colors
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (n, 3) or colors.dtype != np.uint8:
            raise InputError(f"colors must be (N, 3) uint8, got {colors.shape} {colors.dtype}", key=key)
    intensity = scan.intensity
    if intensity is not None:
        intensity = np.asarray(intensity, np.float64)
        if intensity.shape != (n,) or not np.isfinite(intensity).all():
            raise InputError(f"intensity must be (N,) finite, got {intensity.shape}", key=key)
    pose = None if scan.pose is None else np.asarray(scan.pose, np.float64)
    if pose is not None:
        r = pose[:3, :3] if pose.shape == (4, 4) else None
        if (r is None or not np.isfinite(pose).all() or not np.allclose(pose[3], [0, 0, 0, 1])
                or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0):
            raise InputError("pose must be a (4, 4) rigid transform", key=key)
    return E57Scan(np.asarray(pts, np.float64), colors, intensity, pose, scan.name or f"scan {k}")


def _write_file(path: Path, scans: list[E57Scan]) -> None:
    """Write ``scans`` (already checked) to ``path`` with libE57."""
    e = _pye57()
    imf = e.ImageFile(str(path), "w")
    try:
        root = imf.root()
        imf.extensionsAdd("", e.E57_V1_0_URI)
        root.set("formatName", e.StringNode(imf, "ASTM E57 3D Imaging Data File"))
        root.set("guid", e.StringNode(imf, "{%s}" % uuid.uuid4()))
        root.set("versionMajor", e.IntegerNode(imf, e.E57_FORMAT_MAJOR))
        root.set("versionMinor", e.IntegerNode(imf, e.E57_FORMAT_MINOR))
        root.set("e57LibraryVersion", e.StringNode(imf, e.E57_LIBRARY_ID))
        root.set("coordinateMetadata", e.StringNode(imf, ""))
        created = e.StructureNode(imf)
        created.set("dateTimeValue", e.FloatNode(imf, 0.0))
        created.set("isAtomicClockReferenced", e.IntegerNode(imf, 0))
        root.set("creationDateTime", created)
        data3d = e.VectorNode(imf, True)
        root.set("data3D", data3d)
        root.set("images2D", e.VectorNode(imf, True))
        for scan in scans:
            _write_scan(e, imf, data3d, scan)
    finally:
        imf.close()


def _write_scan(e, imf, data3d, scan: E57Scan) -> None:
    pose = np.eye(4) if scan.pose is None else scan.pose
    # Points are stored in the scan's own frame: the inverse pose applied (R^T (p - t)).
    local = (scan.points - pose[:3, 3]) @ pose[:3, :3]
    node = e.StructureNode(imf)
    node.set("guid", e.StringNode(imf, "{%s}" % uuid.uuid4()))
    node.set("name", e.StringNode(imf, scan.name))
    node.set("description", e.StringNode(imf, "lvlgpu"))
    q = matrix_quaternion(pose[:3, :3])
    pose_node = e.StructureNode(imf)
    rot = e.StructureNode(imf)
    for k, v in zip("wxyz", q):
        rot.set(k, e.FloatNode(imf, float(v)))
    tr = e.StructureNode(imf)
    for k, v in zip("xyz", pose[:3, 3]):
        tr.set(k, e.FloatNode(imf, float(v)))
    pose_node.set("rotation", rot)
    pose_node.set("translation", tr)
    node.set("pose", pose_node)
    lo, hi = local.min(axis=0), local.max(axis=0)
    bounds = e.StructureNode(imf)
    for i, axis in enumerate("xyz"):
        bounds.set(f"{axis}Minimum", e.FloatNode(imf, float(lo[i])))
        bounds.set(f"{axis}Maximum", e.FloatNode(imf, float(hi[i])))
    node.set("cartesianBounds", bounds)
    proto = e.StructureNode(imf)
    columns = {}
    for i, axis in enumerate("XYZ"):
        # Doubles: the points round-trip exactly.
        proto.set(f"cartesian{axis}", e.FloatNode(imf, float(lo[i]), e.E57_DOUBLE, float(lo[i]), float(hi[i])))
        columns[f"cartesian{axis}"] = np.ascontiguousarray(local[:, i])
    # Every point valid; the field is there because readers (pye57's read_scan) expect it.
    proto.set("cartesianInvalidState", e.IntegerNode(imf, 0, 0, 2))
    columns["cartesianInvalidState"] = np.zeros(len(local), np.int8)
    if scan.colors is not None:
        limits = e.StructureNode(imf)
        for i, c in enumerate(("Red", "Green", "Blue")):
            proto.set(f"color{c}", e.IntegerNode(imf, 0, 0, 255))
            limits.set(f"color{c}Minimum", e.IntegerNode(imf, 0))
            limits.set(f"color{c}Maximum", e.IntegerNode(imf, 255))
            columns[f"color{c}"] = np.ascontiguousarray(scan.colors[:, i])
        node.set("colorLimits", limits)
    if scan.intensity is not None:
        stored = scan.intensity.astype(np.float32)  # bounds of the stored (rounded) values
        ilo, ihi = float(stored.min()), float(stored.max())
        proto.set("intensity", e.FloatNode(imf, ilo, e.E57_SINGLE, ilo, ihi))
        limits = e.StructureNode(imf)
        limits.set("intensityMinimum", e.FloatNode(imf, ilo))
        limits.set("intensityMaximum", e.FloatNode(imf, ihi))
        node.set("intensityLimits", limits)
        columns["intensity"] = stored
    points = e.CompressedVectorNode(imf, proto, e.VectorNode(imf, True))
    node.set("points", points)
    data3d.append(node)
    n = len(local)
    block = min(n, DEFAULT_CHUNK_POINTS)
    buffers = e.VectorSourceDestBuffer()
    staging = {}
    for name, col in columns.items():
        staging[name] = np.empty(block, col.dtype)
        buffers.append(e.SourceDestBuffer(imf, name, staging[name], block, True, True))
    writer = points.writer(buffers)
    try:
        for start in range(0, n, block):
            k = min(block, n - start)
            for name, col in columns.items():
                staging[name][:k] = col[start:start + k]
            writer.write(k)
    finally:
        writer.close()


def write_e57(path: str | os.PathLike, scans: Sequence[E57Scan]) -> None:
    """Write scans to an E57 file atomically (temporary name, then rename).

    Each scan becomes one ``data3D`` entry: its points stored as doubles in the scan's own frame
    (``pose``'s inverse applied to the common-frame ``points``), its pose (identity when None),
    colour (8-bit) and intensity when given. Reading the file back gives ``points`` in the common
    frame again.

    Raises:
        InputError: no scans, bad arrays (naming ``scans[k]``), pye57 missing, or an output that
            cannot be written (nothing is left behind).
    """
    from lvlgpu.io.atomic import atomic_path

    path = Path(path)
    scans = [_check_scan(k, s) for k, s in enumerate(scans)]
    if not scans:
        raise InputError("no scans to write", key="scans")
    _pye57()
    with atomic_path(path) as tmp:
        _write_checked(tmp, scans)


def write_e57_file(path: Path, scans: Sequence[E57Scan]) -> None:
    """Write scans to ``path`` as it is (the caller makes the write atomic)."""
    _write_checked(path, [_check_scan(k, s) for k, s in enumerate(scans)])


def _write_checked(path: Path, scans: list[E57Scan]) -> None:
    try:
        _write_file(path, scans)
    except InputError:
        raise
    except Exception as exc:  # libE57's E57Exception: a disk full or a file it cannot write
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise OSError(f"E57 write failed ({first[:120]})") from None
