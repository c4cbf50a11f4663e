"""Keep freed memory in the process for the next chunk instead of handing it back to the kernel.

A scan's frames stream through buffers of the same few sizes: a decoded frame (0.9 MB at
648x486), a chunk's channels and top-hats (2-6 MB). glibc serves each allocation of 128 KiB or
more with a fresh ``mmap`` and returns it with ``munmap`` on free. Its dynamic threshold only
rises past sizes already freed, so the next buffer of the *same* size is mapped again. Every
page of every such buffer is then faulted in anew and zeroed by the kernel. On the 180-frame
648x486 scan that was 25 k page faults and 0.1 s of system time, 5 % of `lvlgpu cloud`'s CPU on 2
cores (issue 23). A three-channel split of a chunk cost 8 ms where the same copy into warm
memory costs 2.5 ms.

:func:`keep_freed_memory` raises glibc's mmap and trim thresholds once per process, so such
buffers come from the heap and their pages are reused. Freed memory stays with the process, up to
``TRIM_BYTES`` beyond what is live. ``lvlgpu planes`` takes it too (its chunks' columns and images
are the same few sizes): at 1 M points its page faults fall from 54 k to 40 k and its system time
by a quarter, for the same peak RSS (166 MB against 168 MB). Thresholds of 64 MB / 256 MB took the
faults to 22 k but the peak RSS to 214 MB; the scan's faults are 22 k with either. Elsewhere
(macOS, Windows, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import logging
import sys

__all__ = ["keep_freed_memory", "MMAP_BYTES", "TRIM_BYTES"]

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h
MMAP_BYTES = 32 << 20  # below this from the heap (a chunk's frames: 11 MB; glibc's own dynamic cap)
TRIM_BYTES = 64 << 20  # free heap kept at its top before it is returned to the kernel

_done: list = []


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds (once per process; later calls return the first
    call's answer). True where they were set, False where there is no glibc."""
    if _done:
        return _done[0]
    _done.append(_set_thresholds())
    return _done[0]


def _set_thresholds() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)  # the process's own symbols: ctypes.util costs 24 ms of imports
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # glibc only: musl's mallopt ignores these options
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    ok = bool(mallopt(M_MMAP_THRESHOLD, MMAP_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_BYTES))
    log.debug("malloc thresholds: mmap %d MiB, trim %d MiB (%s)", MMAP_BYTES >> 20, TRIM_BYTES >> 20,
              "set" if ok else "refused")
    return ok
