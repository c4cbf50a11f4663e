"""Atomic outputs: write to a temporary name in the same folder, then rename.

A failing or interrupted write leaves no partial file and an earlier file at the same path
intact (CONVENTIONS.md, exit status 2).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from lvlgpu.errors import InputError


def _tmp_name(path: Path) -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(name)


def check_writable_dir(path: str | Path, *, flag: str | None = None) -> Path:
    """Create the parent folder of ``path`` if needed; InputError if it cannot be written."""
    path = Path(path)
    parent = path.parent if path.parent != Path("") else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except (PermissionError, FileExistsError, NotADirectoryError, OSError) as exc:
        raise InputError(f"cannot create folder ({exc.strerror or exc})", path=parent, key=flag) from None
    if not os.access(parent, os.W_OK):
        raise InputError("folder is not writable", path=parent, key=flag)
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` when the block succeeds.

    Example:
        with atomic_path("out/cloud.ply") as tmp:
            write_ply(tmp, ...)
    """
    path = check_writable_dir(path)
    try:
        tmp = _tmp_name(path)
    except OSError as exc:
        raise InputError(f"cannot write ({exc.strerror or exc})", path=path) from None
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it replaces ``path`` when the block succeeds.

    An earlier folder at ``path`` is kept until the new one is complete, then removed.
    """
    path = check_writable_dir(path)
    parent = path.parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent))
    try:
        yield tmp
        old = None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=parent))
            os.rmdir(old)
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
