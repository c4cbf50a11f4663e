"""Reading input files: the checks and error translation every reader shares."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator

from lvlgpu.errors import InputError


@contextlib.contextmanager
def reading_file(path: Path, *, what: str = "cloud") -> Iterator[None]:
    """Check that ``path`` is a non-empty file, then read it in the block.

    OSError and MemoryError raised while reading become InputError naming the file, so a reader
    never lets an I/O failure out as anything but the library's own error.
    """
    try:
        if not path.exists():
            raise InputError("no such file", path=path)
        if not path.is_file():
            raise InputError("not a file", path=path)
        if path.stat().st_size == 0:
            raise InputError("empty file", path=path)
        yield
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror or exc})", path=path) from None
    except MemoryError:
        raise InputError(f"not enough memory to read this {what}", path=path) from None
