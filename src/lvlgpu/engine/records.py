"""Done records: what a finished scan set was made from, so a rerun can skip it.

A record is ROOT/<name>/.lvlgpu-done.json, written atomically after the scan set's output folder is
complete. It holds a key, the SHA-256 of a canonical JSON of

- the input fingerprint: the SHA-256 of ``scan.toml`` and, per frame file, its size and mtime (or
  its SHA-256 when content hashing is asked for);
- the settings: lvlgpu's version, the cloud and level settings, and the unit of work's name;

plus the size of every output file. A scan set is done when its record's key matches the key of
its current inputs and settings, and every output file it lists is still there with its size.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from lvlgpu.errors import InputError
from lvlgpu.io.atomic import write_text_atomic

RECORD_NAME = ".lvlgpu-done.json"
RECORD_FORMAT = 1
_CHUNK = 1 << 20


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(_CHUNK):
            h.update(block)
    return h.hexdigest()


def input_fingerprint(scanset_dir: str | Path, *, content: bool = False) -> dict:
    """Fingerprint a scan set's inputs without decoding any frame.

    Args:
        scanset_dir: the scan set folder (scan.toml + frames).
        content: hash every frame's bytes (slower, survives a copy that resets mtimes) instead of
            taking its size and modification time.

    Returns:
        ``{"scan_toml_sha256": str, "frames": [[relpath, size, mtime_ns] | [relpath, sha256], ...]}``.

    Raises:
        InputError: no scan set there, a bad scan.toml, or a missing frame (the message names it).
    """
    from lvlgpu.io.scanset import SCAN_TOML, ScanSet

    scan = ScanSet(scanset_dir, check_frames=True)
    frames = []
    for k in range(len(scan)):
        path = scan.frame_path(k)
        rel = path.relative_to(scan.root).as_posix()
        try:
            if content:
                frames.append([rel, _sha256_file(path)])
            else:
                st = path.stat()
                frames.append([rel, st.st_size, st.st_mtime_ns])
        except OSError as exc:
            raise InputError(f"cannot read frame {k} ({exc.strerror or exc})", path=path) from None
    return {"scan_toml_sha256": _sha256_file(scan.root / SCAN_TOML), "frames": frames}


def record_key(fingerprint: dict, settings: dict) -> str:
    """SHA-256 of the canonical JSON of a fingerprint and the settings (both JSON-able)."""
    text = json.dumps({"inputs": fingerprint, "settings": settings}, sort_keys=True,
                      separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def output_manifest(out_dir: str | Path) -> dict[str, int]:
    """{relative path: size in bytes} of every file under ``out_dir`` except the record."""
    out_dir = Path(out_dir)
    return {p.relative_to(out_dir).as_posix(): p.stat().st_size
            for p in sorted(out_dir.rglob("*")) if p.is_file() and p.name != RECORD_NAME}


def read_record(out_dir: str | Path) -> dict | None:
    """The record in ``out_dir``, or None when there is none or it cannot be read."""
    path = Path(out_dir) / RECORD_NAME
    try:
        record = json.loads(path.read_text("utf-8"))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("format") == RECORD_FORMAT else None


def finished_record(out_dir: str | Path, key: str) -> dict | None:
    """The record of ``out_dir`` if it matches ``key`` and its outputs are intact, else None."""
    record = read_record(out_dir)
    if record is None or record.get("key") != key:
        return None
    outputs = record.get("outputs")
    if not isinstance(outputs, dict) or not outputs:
        return None
    out_dir = Path(out_dir)
    for rel, size in outputs.items():
        try:
            if (out_dir / rel).stat().st_size != size:
                return None
        except OSError:
            return None
    return record


def write_record(out_dir: str | Path, *, key: str, scanset: str, fingerprint: dict, settings: dict,
                 result: dict) -> dict:
    """Write ``out_dir``/.lvlgpu-done.json (atomically) after the outputs are complete.

    Args:
        out_dir: the scan set's finished output folder.
        key: :func:`record_key` of ``fingerprint`` and ``settings``.
        scanset: the input folder, for the reader's information (not part of the key).
        fingerprint: :func:`input_fingerprint` taken before the work started.
        settings: the settings the key was made from.
        result: what the work reported (frames, points, planes, timings).

    Returns:
        The record written.
    """
    record = {"format": RECORD_FORMAT, "key": key, "scanset": str(scanset), "settings": settings,
              "inputs": fingerprint, "result": result, "outputs": output_manifest(out_dir)}
    write_text_atomic(Path(out_dir) / RECORD_NAME, json.dumps(record, indent=1, sort_keys=True))
    return record
