"""The E57 parsing child: ``python -P e57_child.py PATH CHUNK_POINTS START STOP``.

libE57 (through pye57) can crash its process on a malformed file (a segmentation fault on
libE57Format's NoPrototype fixture), so lvlgpu never parses an untrusted E57 in its own process:
:mod:`lvlgpu.io.e57` starts this script and reads what it sends. It needs only numpy and pye57
(it is run by path, not as part of the package), reads each scan's points block by block with
libE57's CompressedVectorReader and sends the raw fields; the parent applies poses, validity and
colour scaling. Only the file's rows [START, STOP) are sent (rows count every scan's points in
file order; STOP -1: to the end; STOP 0: the metadata alone).

Protocol (this process's stdout, binary): messages, each an 8-byte little-endian length, a UTF-8
JSON header of that length, then the raw bytes of the arrays the header lists
(``"arrays": [[name, dtype, count], ...]``, in order). Kinds: ``file`` (the scans' metadata),
``block`` (one block of one scan), ``end``, and ``error`` (``"message"``: one line). Anything the
library prints goes to stderr, never into the protocol.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
COLOURS = ("colorRed", "colorGreen", "colorBlue")
# Buffer dtype per field: coordinates as doubles (libE57 converts scaled integers and floats),
# colour as float32 (exact for every integer colour up to 16 bits and for float colour),
# intensity as float32, the validity flags as int8.
DTYPES = {**{f: "<f8" for f in CARTESIAN + SPHERICAL}, **{f: "<f4" for f in COLOURS},
          "intensity": "<f4", "cartesianInvalidState": "i1", "sphericalInvalidState": "i1",
          "isColorInvalid": "i1", "isIntensityInvalid": "i1"}


class _Out:
    def __init__(self, fd: int):
        self.fd = fd

    def _write(self, data) -> None:
        view = memoryview(data).cast("B")
        while view:
            n = os.write(self.fd, view)
            view = view[n:]

    def send(self, header: dict, arrays=()) -> None:
        header = dict(header, arrays=[[name, a.dtype.str, int(len(a))] for name, a in arrays])
        raw = json.dumps(header).encode("utf-8")
        self._write(len(raw).to_bytes(8, "little"))
        self._write(raw)
        for _, a in arrays:
            self._write(np.ascontiguousarray(a))


def _number(libe57, node):
    """The value of an integer, scaled-integer or float node (None for other nodes)."""
    t = node.type()
    if t == libe57.NodeType.E57_INTEGER:
        return float(libe57.IntegerNode(node).value())
    if t == libe57.NodeType.E57_SCALED_INTEGER:
        return float(libe57.ScaledIntegerNode(node).scaledValue())
    if t == libe57.NodeType.E57_FLOAT:
        return float(libe57.FloatNode(node).value())
    return None


def _bounds(libe57, node):
    """(minimum, maximum) a prototype field declares."""
    t = node.type()
    if t == libe57.NodeType.E57_INTEGER:
        n = libe57.IntegerNode(node)
        return float(n.minimum()), float(n.maximum())
    if t == libe57.NodeType.E57_SCALED_INTEGER:
        n = libe57.ScaledIntegerNode(node)
        return float(n.scaledMinimum()), float(n.scaledMaximum())
    if t == libe57.NodeType.E57_FLOAT:
        n = libe57.FloatNode(node)
        return float(n.minimum()), float(n.maximum())
    return None


def _child(libe57, struct, name):
    return struct.get(name) if struct.isDefined(name) else None


def _pose(libe57, scan):
    pose = _child(libe57, scan, "pose")
    if pose is None:
        return None
    pose = libe57.StructureNode(pose)
    out = {}
    rot = _child(libe57, pose, "rotation")
    if rot is not None:
        rot = libe57.StructureNode(rot)
        out["rotation"] = [_number(libe57, rot.get(k)) if rot.isDefined(k) else None for k in "wxyz"]
    tr = _child(libe57, pose, "translation")
    if tr is not None:
        tr = libe57.StructureNode(tr)
        out["translation"] = [_number(libe57, tr.get(k)) if tr.isDefined(k) else None for k in "xyz"]
    return out


def _colour_limits(libe57, scan, proto):
    limits = _child(libe57, scan, "colorLimits")
    out = []
    for c, short in zip(COLOURS, ("Red", "Green", "Blue")):
        lo = hi = None
        if limits is not None:
            s = libe57.StructureNode(limits)
            if s.isDefined(f"color{short}Minimum") and s.isDefined(f"color{short}Maximum"):
                lo = _number(libe57, s.get(f"color{short}Minimum"))
                hi = _number(libe57, s.get(f"color{short}Maximum"))
        if lo is None or hi is None or not hi > lo:
            lo, hi = _bounds(libe57, proto.get(c)) or (None, None)
        out.append([lo, hi])
    return out


def _describe(libe57, imf):
    root = imf.root()
    if not root.isDefined("data3D"):
        return []
    data3d = libe57.VectorNode(root.get("data3D"))
    scans = []
    for i in range(data3d.childCount()):
        scan = libe57.StructureNode(data3d.get(i))
        points = libe57.CompressedVectorNode(scan.get("points"))
        proto = libe57.StructureNode(points.prototype())
        names = [proto.get(k).elementName() for k in range(proto.childCount())]
        if all(f in names for f in CARTESIAN):
            coords, invalid = "cartesian", "cartesianInvalidState"
        elif all(f in names for f in SPHERICAL):
            coords, invalid = "spherical", "sphericalInvalidState"
        else:
            coords, invalid = None, None
        fields = list(CARTESIAN if coords == "cartesian" else SPHERICAL if coords else ())
        fields += [f for f in (invalid, "intensity", "isIntensityInvalid", "isColorInvalid")
                   if f in names]
        colour = all(c in names for c in COLOURS)
        if colour:
            fields += list(COLOURS)
        name = _child(libe57, scan, "name")
        scans.append({
            "name": libe57.StringNode(name).value() if name is not None
            and name.type() == libe57.NodeType.E57_STRING else f"scan {i}",
            "points": int(points.childCount()), "coords": coords, "fields": fields,
            "pose": _pose(libe57, scan),
            "colour_limits": _colour_limits(libe57, scan, proto) if colour else None,
        })
    return scans


def _read_blocks(libe57, imf, out, index, scan, chunk_points, first, start, stop):
    """Send scan ``index``'s rows that fall in [start, stop) of the file (the scan's first row is
    row ``first`` of the file) in blocks; blocks before ``start`` are read and dropped (libE57's
    reader cannot seek)."""
    data3d = libe57.VectorNode(imf.root().get("data3D"))
    points = libe57.CompressedVectorNode(libe57.StructureNode(data3d.get(index)).get("points"))
    arrays = {f: np.empty(chunk_points, DTYPES[f]) for f in scan["fields"]}
    buffers = libe57.VectorSourceDestBuffer()
    for f, a in arrays.items():
        buffers.append(libe57.SourceDestBuffer(imf, f, a, chunk_points, True, True))
    reader = points.reader(buffers)
    row = first
    try:
        while row < stop:
            k = reader.read()
            if k == 0:
                break
            lo, hi = max(start - row, 0), min(stop - row, k)
            if hi > lo:
                out.send({"kind": "block", "scan": index, "row": row + lo, "n": int(hi - lo)},
                         [(f, a[lo:hi]) for f, a in arrays.items()])
            row += k
    finally:
        reader.close()


def main(argv) -> int:
    # Keep the protocol on a private descriptor; whatever the C++ library prints goes to stderr.
    out = _Out(os.dup(1))
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    path, chunk_points, start, stop = argv[1], int(argv[2]), int(argv[3]), int(argv[4])
    try:
        from pye57 import libe57
    except ImportError:
        out.send({"kind": "error", "message": "no-pye57"})
        return 3
    try:
        imf = libe57.ImageFile(path, "r")
        try:
            scans = _describe(libe57, imf)
            out.send({"kind": "file", "scans": scans})
            first = 0
            stop = sum(s["points"] for s in scans) if stop < 0 else stop
            for i, scan in enumerate(scans):
                n = scan["points"]
                if scan["coords"] is not None and n > 0 and first < stop and first + n > start:
                    _read_blocks(libe57, imf, out, i, scan, chunk_points, first, start, stop)
                first += n
        finally:
            imf.close()
    except Exception as exc:  # libE57's E57Exception and anything else: a bad file
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        out.send({"kind": "error", "message": first[:200]})
        return 2
    out.send({"kind": "end"})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
