"""Atomic outputs: write to a temporary name in the same folder, then rename.

A failing or interrupted write leaves no partial file and an earlier file at the same path
intact (CONVENTIONS.md, exit status 2). Temporary names are ``.NAME.<host>-<pid>-<random>.tmp``
beside NAME; one left by a process that was killed (SIGKILL, power loss) is removed by the next
atomic write of the same NAME on the same machine, once that process is gone.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import re
import secrets
import shutil
import socket
from pathlib import Path
from typing import Iterator

from lvlgpu.errors import InputError

_HOST = hashlib.sha1(socket.gethostname().encode("utf-8", "replace")).hexdigest()[:6]


def _tmp_stem(path: Path) -> str:
    return f".{path.name}.{_HOST}-{os.getpid()}-{secrets.token_hex(4)}"


def _tmp_name(path: Path) -> Path:
    """Create an empty temporary file beside ``path``, with the umask's permissions (not 0600)."""
    for _ in range(100):
        name = path.parent / (_tmp_stem(path) + ".tmp")
        try:
            os.close(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return name
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(path))


def _tmp_dir(path: Path, suffix: str = ".tmp") -> Path:
    for _ in range(100):
        name = path.parent / (_tmp_stem(path) + suffix)
        try:
            os.mkdir(name, 0o777)
        except FileExistsError:
            continue
        return name
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(path))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: alive, someone else's
        return True
    return True


def sweep_stale(path: str | Path) -> list[Path]:
    """Remove the temporaries of ``path`` left by dead processes of this machine.

    A stale ``.old`` folder (a process killed between moving the earlier output aside and
    renaming the new one in) is put back at ``path`` when nothing is there, else removed.

    Returns:
        The temporaries removed or restored.
    """
    path = Path(path)
    pattern = re.compile(re.escape(f".{path.name}.{_HOST}-") + r"(\d+)-[0-9a-f]+\.(tmp|old)")
    swept = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return swept
    for entry in entries:
        m = pattern.fullmatch(entry.name)
        if m is None or int(m.group(1)) == os.getpid() or _pid_alive(int(m.group(1))):
            continue
        with contextlib.suppress(OSError):
            if m.group(2) == "old" and not os.path.lexists(path):
                os.replace(entry, path)
            elif entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            swept.append(entry)
    return swept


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


def check_output_path(path: str | Path, *, flag: str | None = None) -> Path:
    """Check that ``path`` can be written, creating nothing; InputError if not.

    The nearest existing folder above ``path`` must be a folder this process can create entries
    in (tried with a temporary folder, removed again). The missing folders between are made by
    the atomic writers when the output is written, so a run that fails first leaves nothing.
    Use it to refuse an unwritable output before a long computation.

    Returns:
        ``path`` as a Path.
    """
    path = Path(path)
    parent = path.parent if path.parent != Path("") else Path(".")
    ancestor = parent
    while not os.path.lexists(ancestor) and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"cannot create folder ({ancestor} is not a folder)", path=parent, key=flag)
    try:
        os.rmdir(_tmp_dir(ancestor / ".lvlgpu-write-check"))
    except OSError as exc:
        what = "folder is not writable" if ancestor == parent else "cannot create folder"
        raise InputError(f"{what} ({exc.strerror or exc})", path=parent, key=flag) from None
    return path


def _begin(path: Path, make_tmp) -> Path:
    """Make ``path``'s folders, clear stale temporaries of it, and create its temporary twin."""
    _make_parent(path)
    sweep_stale(path)
    try:
        return make_tmp(path)
    except OSError as exc:
        raise InputError(f"cannot write ({exc.strerror or exc})", path=path) from None


def _make_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create folder ({exc.strerror or exc})", path=path.parent) from None


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` when the block succeeds.

    Raises:
        InputError: the folder cannot be created or written, or the write failed (disk full,
            permission denied: any OSError in the block); ``path`` is then left as it was.

    Example:
        with atomic_path("out/cloud.ply") as tmp:
            write_ply(tmp, ...)
    """
    path = Path(path)
    tmp = _begin(path, _tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):
            raise InputError(f"cannot write ({exc.strerror or exc})", path=path) from None
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


def write_text_atomic(path: str | Path, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


# Names that mark a folder as an earlier lvlgpu output, which a new output may replace whole.
OUTPUT_MARKERS = ("summary.json", "planes.json", "level.json", "batch.json", ".lvlgpu-done.json",
                  "scan.toml", "truth.npz", "registration.json", "truth.json")


def check_output_dir(path: str | Path, *, flag: str | None = None) -> Path:
    """Check that the folder ``path`` may be written (and replaced whole), creating nothing.

    An output folder is replaced as a unit, so it must be new, empty, or an earlier lvlgpu output
    (holding one of :data:`OUTPUT_MARKERS`); never the current folder or one above it, and never
    a regular file.

    Raises:
        InputError: naming the folder and ``flag``.
    """
    path = Path(path)
    if os.path.lexists(path):
        if not path.is_dir() or path.is_symlink():
            raise InputError("exists and is not a folder", path=path, key=flag)
        resolved, cwd = path.resolve(), Path.cwd().resolve()
        if resolved == cwd or resolved in cwd.parents:
            raise InputError("is the current folder or above it; give a new output folder",
                             path=path, key=flag)
        entries = os.listdir(path)
        if entries and not any(m in entries for m in OUTPUT_MARKERS):
            raise InputError("holds files that are not an lvlgpu output (it would be replaced "
                             "whole); give a new or empty folder", path=path, key=flag)
    check_output_path(path / "x", flag=flag)
    return path


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it replaces ``path`` when the block succeeds.

    An earlier folder at ``path`` is kept until the new one is complete, then removed.

    Raises:
        InputError: as :func:`atomic_path`; the earlier folder is then left as it was.
    """
    path = check_output_dir(path)
    tmp = _begin(path, _tmp_dir)
    try:
        yield tmp
        old = None
        if os.path.lexists(path):
            old = _tmp_dir(path, ".old")
            os.rmdir(old)
            os.replace(path, old)
        try:
            os.replace(tmp, path)
        except BaseException:
            if old is not None:
                os.replace(old, path)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise InputError(f"cannot write ({exc.strerror or exc})", path=path) from None
        if isinstance(exc, InputError) and exc.path is not None and exc.path.startswith(str(tmp)):
            # name the file the user asked for, not its temporary folder
            raise InputError(exc.reason, path=str(path) + exc.path[len(str(tmp)):], key=exc.key) from None
        raise
