"""The engine's frame feed for the rangefinder kernels: frames decoded ahead on a thread pool,
straight into reused chunk buffers, and the thread budget shared with the compute threads.

:func:`lvlgpu.engine.cloud.scan_to_cloud` takes chunks of frames from a
:class:`FrameReader` and hands them, as arrays, to the kernels in :mod:`lvlgpu.rangefinder`
(laser line, shift, triangulation through the camera model, colour).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import threading
import time

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.io.scanset import ScanSet


def check_threads(n, key: str) -> None:
    """InputError unless ``n`` is a whole number >= 1 (a thread count)."""
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 1):
        raise InputError(f"must be a whole number >= 1, got {n!r}", key=key)


_THREAD_BUDGET: list = [None]  # set_thread_budget's cap on the default thread counts


def set_thread_budget(n: int | None) -> None:
    """Cap the default decode and compute threads of this process at ``n`` CPUs (None: no cap).

    A batch worker process gets its share of the cores (``lvlgpu batch --workers``), so the
    workers' threads together do not oversubscribe the machine.
    """
    if n is not None:
        check_threads(n, "threads")
    _THREAD_BUDGET[0] = n


def usable_cpus() -> int:
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return n if _THREAD_BUDGET[0] is None else min(n, _THREAD_BUDGET[0])


_CV_LOCK = threading.Lock()
_cv_state = {"users": 0, "threads": None}


@contextlib.contextmanager
def opencv_single_threaded():
    """OpenCV's own thread pool off while the decode threads keep the cores busy.

    With it on, each top-hat and matchTemplate of the main thread fans out over every core,
    on top of the decode threads, and its workers spin-wait between calls: about 0.1 s of the
    two cores' time lost per 648x486 scan of 180 frames. The previous setting comes back when
    the last concurrent ``scan_to_cloud`` ends.
    """
    import cv2

    with _CV_LOCK:
        if _cv_state["users"] == 0:
            _cv_state["threads"] = cv2.getNumThreads()
            cv2.setNumThreads(1)
        _cv_state["users"] += 1
    try:
        yield
    finally:
        with _CV_LOCK:
            _cv_state["users"] -= 1
            if _cv_state["users"] == 0:
                cv2.setNumThreads(_cv_state["threads"])


class FrameReader:
    """Decodes frames ahead in a thread pool, straight into reused chunk buffers.

    Positions p = 0..n-1 are frames first..stop-1. Chunk c (positions ``c * chunk`` ..
    ``c * chunk + m - 1``) lives in buffer ``c % buffers``: slots 0..m-1 hold its frames, slot m
    its next frame (the next chunk's first, or frame ``stop`` mod K for the last chunk: frame 0
    of a whole turn, kept from the start). A decode thread copies each frame into its slot(s)
    itself, so the main thread neither stacks frames nor touches freshly allocated memory. A
    buffer takes chunk c + buffers only once chunk c is :meth:`release`-d, so memory is bounded
    by the buffers, not by K.

    The last frame of every chunk (and of a whole turn) is also kept as decoded until
    :meth:`frame_before` hands it on: the colours of the next chunk's first frame fall back on it,
    and decoding it once more on the main thread cost a scan of 180 frames 15 decodes after
    the decode threads had finished.
    """

    def __init__(self, scanset: ScanSet, *, threads: int, chunk: int, first: int = 0,
                 stop: int | None = None, buffers: int = 3):
        self.scanset = scanset
        self.k_total = len(scanset)
        self.first = first
        self.n = (self.k_total if stop is None else stop) - first
        self.tail = (first + self.n) % self.k_total  # the frame after the last
        self.tail_is_first = self.tail == first
        self.chunk = chunk
        self.n_chunks = -(-self.n // chunk)
        self.buffers = [np.empty((chunk + 1,) + tuple(scanset.shape) + (3,), np.uint8)
                        for _ in range(min(buffers, self.n_chunks))]
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, threads),
                                                          thread_name_prefix="lvlgpu-decode")
        self.pending: dict[int, concurrent.futures.Future] = {}  # position -> its decoding
        self.next_chunk = 0  # the first chunk not yet queued
        self.released = 0  # chunks done with
        self.first_frame = None  # position 0, kept for the last chunk's pair
        self._kept: dict[int, np.ndarray] = {}  # position -> a chunk's last frame (frame_before)
        self.busy_s = 0.0  # seconds spent decoding, summed over the threads
        self._lock = threading.Lock()

    def __enter__(self):
        for _ in range(len(self.buffers)):
            self._submit_next()
        return self

    def __exit__(self, *exc):
        for fut in self.pending.values():
            fut.cancel()
        self.pool.shutdown(wait=True, cancel_futures=True)

    def submitted(self, c: int) -> bool:
        """Chunk c's frames are queued (or decoded)."""
        return c < self.next_chunk

    def waiting(self, k0: int, k1: int) -> list:
        """The decodings of positions k0..k1 (k1: the next frame) not finished yet."""
        return [f for p in range(k0, k1 + 1) if (f := self.pending.get(p)) is not None and not f.done()]

    def release(self, c: int) -> None:
        """Chunk c is done with: its buffer takes the next chunk not yet queued. Chunks are
        released in order (the next chunk goes into the buffer of the oldest one)."""
        if c != self.released:
            raise RuntimeError(f"chunk {c} released out of order (expected {self.released})")
        self.released += 1
        self._submit_next()

    def _submit_next(self):
        """Queue the next chunk's frames; its first also goes to the previous chunk's last slot."""
        c = self.next_chunk
        if c >= self.n_chunks:
            return
        self.next_chunk += 1
        p0 = c * self.chunk
        p1 = min(p0 + self.chunk, self.n)
        buf = self.buffers[c % len(self.buffers)]
        for p in range(p0, p1):
            dest = [buf[p - p0]]
            if p == p0 and c > 0:
                dest.append(self.buffers[(c - 1) % len(self.buffers)][self.chunk])
            self.pending[p] = self.pool.submit(self._read, self.first + p, dest, p)
        if p1 == self.n and not self.tail_is_first:
            self.pending[self.n] = self.pool.submit(self._read, self.tail, [buf[p1 - p0]], None)

    def _kept_for_next(self, p: int) -> bool:
        """Position p is the frame before a chunk's first: a chunk's last, or the turn's last
        (the frame before position 0 of a whole turn)."""
        return ((p + 1) % self.chunk == 0 and p + 1 < self.n) or (p == self.n - 1 and self.tail_is_first)

    def _read(self, k: int, dest: list, p: int | None) -> None:
        t0 = time.perf_counter()
        frame = self.scanset.read_frame(k)
        for slot in dest:
            np.copyto(slot, frame)
        if p == 0:
            self.first_frame = frame
        if p is not None and self._kept_for_next(p):
            self._kept[p] = frame  # dict assignment is atomic; frame_before pops it
        dt = time.perf_counter() - t0
        with self._lock:
            self.busy_s += dt

    def frame_before(self, p: int) -> np.ndarray | None:
        """The frame before position p as (1, H, W, 3), for the colours of position p's points
        that leave their next frame. Call it once per processed piece starting at p, before p's
        chunk is released: a frame kept for it is handed on once and then let go.

        Returns None where that frame is not read: the frame before a part of a turn, or (for
        p = 0 of a whole turn) the turn's last frame before it is decoded.
        """
        c = p // self.chunk
        if p % self.chunk:  # inside p's chunk: its buffer holds it
            return self.buffers[c % len(self.buffers)][p - 1 - c * self.chunk][None]
        before = (p - 1) % self.n
        if p == 0 and not self.tail_is_first:
            return None
        frame = self._kept.pop(before, None)
        return None if frame is None else frame[None]

    def get(self, k0: int, k1: int) -> np.ndarray:
        """Positions k0..k1-1 and the next frame as (k1 - k0 + 1, H, W, 3), a view of a buffer
        valid until its chunk is released. The positions lie within one queued chunk."""
        c = k0 // self.chunk
        if (k1 - 1) // self.chunk != c or not self.submitted(min(k1, self.n - 1) // self.chunk):
            raise InputError(f"frames {k0}..{k1 - 1} were requested out of order", key="frames")
        for p in range(k0, k1 + 1):
            fut = self.pending.pop(p, None)
            if fut is not None:
                fut.result()
        buf = self.buffers[c % len(self.buffers)]
        if k1 == self.n and self.tail_is_first:
            buf[k1 - c * self.chunk] = self.first_frame
        return buf[k0 - c * self.chunk:k1 - c * self.chunk + 1]
