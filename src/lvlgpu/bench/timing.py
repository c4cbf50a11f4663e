"""Timing and peak memory of one benchmarked call.

The first call is the warm-up: it is timed on its own (jit compilation, caches) and it is the
call whose peak memory is taken; the median is over the ``repeat`` calls after it. The device is
synchronised inside the timed region (the measured function returns device arrays through
:meth:`Backend.block` or copies them to the host, and :func:`measure` synchronises after it).

Peak memory, by where the work runs:
- numpy and the baselines: ``tracemalloc``'s peak (numpy reports its buffers to it; OpenCV's own
  buffers are not seen).
- torch on CUDA: ``torch.cuda.max_memory_allocated`` after a reset of the peak.
- jax on a GPU: the device's ``peak_bytes_in_use`` (process-wide, not reset per call).
- torch and jax on the CPU: the growth of the process's maximum resident set (``ru_maxrss``);
  0 when the call stayed under an earlier peak.
"""

from __future__ import annotations

import resource
import statistics
import time
import tracemalloc
from dataclasses import dataclass, field
from typing import Any, Callable


@dataclass
class Timing:
    """One measured call.

    Attributes:
        median_s: median wall time of the repeats, seconds.
        first_s: wall time of the first (warm-up) call, seconds.
        times_s: every repeat, seconds.
        peak_bytes: peak memory of the first call (see the module doc), or None.
        memory_method: how ``peak_bytes`` was measured.
        result: what the last call returned.
    """

    median_s: float
    first_s: float
    times_s: list[float] = field(default_factory=list)
    peak_bytes: int | None = None
    memory_method: str = ""
    result: Any = None

    def summary(self) -> dict:
        """JSON-ready figures (no result)."""
        return {"median_s": self.median_s, "first_s": self.first_s, "times_s": self.times_s,
                "peak_bytes": self.peak_bytes, "memory_method": self.memory_method}


class _Memory:
    """Peak-memory probe for one call on one backend (None: the numpy / host path)."""

    def __init__(self, backend=None):
        self.be = backend
        name = "numpy" if backend is None else backend.name
        on_gpu = backend is not None and backend.device.startswith("cuda")
        if name == "numpy":
            self.method = "tracemalloc"
        elif name == "torch" and on_gpu:
            self.method = "torch.cuda.max_memory_allocated"
        elif name == "jax" and on_gpu:
            self.method = "jax peak_bytes_in_use (process)"
        else:
            self.method = "ru_maxrss delta"

    def __enter__(self):
        if self.method == "tracemalloc":
            tracemalloc.start()
            tracemalloc.reset_peak()
        elif self.method.startswith("torch"):
            import torch

            torch.cuda.reset_peak_memory_stats(self.be._native)
        elif self.method == "ru_maxrss delta":
            self.rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return self

    def __exit__(self, *exc):
        if self.method == "tracemalloc":
            self.peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        elif self.method.startswith("torch"):
            import torch

            self.peak = int(torch.cuda.max_memory_allocated(self.be._native))
        elif self.method.startswith("jax"):
            stats = self.be._native.memory_stats() or {}
            self.peak = stats.get("peak_bytes_in_use")
        else:
            self.peak = 1024 * (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - self.rss0)
        return False


def measure(fn: Callable[[], Any], *, repeat: int, backend=None) -> Timing:
    """Time ``fn()``: a warm-up call (timed, with its peak memory), then ``repeat`` timed calls.

    Args:
        fn: the work; it returns host results or device arrays passed through ``backend.block``.
        repeat: timed calls after the warm-up (>= 1).
        backend: the :class:`lvlgpu.backend.Backend` the work runs on (None: numpy / host).

    Returns:
        Timing with the median of the repeats.
    """
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    sync = backend.synchronize if backend is not None else (lambda: None)
    with _Memory(backend) as mem:
        t = time.perf_counter()
        out = fn()
        sync()
        first = time.perf_counter() - t
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        sync()
        times.append(time.perf_counter() - t)
    return Timing(statistics.median(times), first, times, mem.peak, mem.method, out)
