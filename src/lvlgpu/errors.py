"""The library's error types.

Readers, loaders and kernels raise these; the CLI turns them into exit status 2 (bad input or
usage) or 1 (work failed) with one short line. Nothing here prints or logs.
"""

from __future__ import annotations

from pathlib import Path


class LvlgpuError(Exception):
    """Base class of every error lvlgpu raises on purpose."""

    exit_code = 1


class InputError(LvlgpuError, ValueError):
    """Bad input: a file, a config key, a flag or an argument value.

    Args:
        message: what is wrong, in a few words.
        path: the file at fault, if any; it is named first in the message.
        key: the config key or flag at fault, if any.
    """

    exit_code = 2

    def __init__(self, message: str, *, path: str | Path | None = None, key: str | None = None):
        self.path = None if path is None else str(path)
        self.key = key
        self.reason = message
        parts = []
        if self.path is not None:
            parts.append(self.path)
        if key is not None:
            parts.append(key)
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class BackendUnavailable(LvlgpuError):
    """A backend or device was asked for that is not installed or not present."""

    exit_code = 2


class HardwareError(LvlgpuError):
    """The scanner head or camera failed (timeout, controller error, alarm)."""

    exit_code = 1
