"""Keeping the C heap's freed memory from staying resident (issue 16): a fixed mmap
threshold at start, and the free pages given back once a minute.

Why: 30-minute soaks of the daemon (``bench.soak``) grew its resident memory by 2.1-2.3
MiB after the first minute while tracemalloc saw no Python allocation grow; the growth
is anonymous memory in glibc's arenas (``/proc/PID/smaps``: RssFile flat after 2
minutes), in two parts: a creep of ~0.9 MiB over the first 20 minutes, then flat, and a
single +1.1 MiB step at a disk-full window, where the SDK writer is dropped with its
chunk buffer and a new one is made. Two measures, each a documented glibc call
(mallopt(3), malloc_trim(3)):

- **A fixed mmap threshold** (:func:`fix_mmap_threshold`, at the daemon's start). glibc
  serves a request of at least ``M_MMAP_THRESHOLD`` (128 KiB) with a mapping of its own
  and unmaps it on ``free``; but by default the threshold is *dynamic*: each freed
  mmapped block raises it to that block's size, so later large buffers (the writer's
  chunk buffers and compressed chunks, hundreds of KiB) come from the arenas instead,
  where the holes they leave stay resident. That was the step. Fixed at glibc's own
  default, every such buffer stays a mapping of its own.
- **A trim once a minute** (:class:`HeapTrimmer`): ``malloc_trim(0)`` (glibc >= 2.8)
  also ``madvise(MADV_DONTNEED)``s whole free pages inside every arena, which glibc gives
  back by itself only from the top of a heap (``M_TRIM_THRESHOLD``). It runs on a thread
  of its own, never on the sampling path: a trim takes the arenas' locks one at a time
  (2-5 ms for a 170 MB heap on this machine), so a tick thread that allocates meanwhile
  waits at most that long inside its 10 ms slot.

Measured (bench.soak --minutes 30, seed 0, under ``chrt -f 40``), RSS growth after the
first minute: default +2.11, +2.15, +2.29 MiB; trim alone +2.30, +2.50 (it only lowers
the level: +1.3-1.7 MiB from READY against +3.9); trim and the fixed threshold +1.03,
no step; CPU unchanged (13.5 % against 13.3-15.3 %). The creep that remains levels off
after ~20 minutes. Without glibc (musl, macOS) both are no-ops.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("posd.heap")

MMAP_THRESHOLD_BYTES = 128 * 1024
"""glibc's default M_MMAP_THRESHOLD, fixed (no longer raised by each freed mmapped block)"""
_M_MMAP_THRESHOLD = -3  # mallopt's parameter number (glibc malloc.h)

TRIM_INTERVAL_S = 60.0
"""how often the daemon trims: the soak's growth built up over minutes, and a trim's
cost (above) is negligible at this rate"""


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c"))
    except (OSError, TypeError):
        return None


def fix_mmap_threshold(threshold_bytes: int = MMAP_THRESHOLD_BYTES) -> bool:
    """``mallopt(M_MMAP_THRESHOLD, threshold_bytes)``: requests of at least that size get
    a mapping of their own, returned to the system when freed, for the rest of the
    process. False (nothing changed) without glibc's ``mallopt``."""
    libc = _libc()
    mallopt = getattr(libc, "mallopt", None) if libc is not None else None
    if mallopt is None:
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, threshold_bytes))


def trim_function() -> Callable[[], int] | None:
    """glibc's ``malloc_trim(0)`` as a callable returning 1 if memory was released, or
    ``None`` where the C library has none."""
    libc = _libc()
    trim = getattr(libc, "malloc_trim", None) if libc is not None else None
    if trim is None:
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return lambda: int(trim(0))


@dataclass
class TrimStats:
    trims: int = 0
    released: int = 0
    """trims that gave memory back"""
    longest_ms: float = 0.0


class HeapTrimmer:
    """A daemon thread calling ``malloc_trim(0)`` every ``interval_s`` until
    :meth:`stop`. ``start`` returns False (and starts nothing) without glibc."""

    def __init__(self, interval_s: float = TRIM_INTERVAL_S) -> None:
        if not interval_s > 0:
            raise ValueError(f"heap trim interval must be > 0 s, got {interval_s!r}")
        self.interval_s = interval_s
        self.stats = TrimStats()
        self._trim = trim_function()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> bool:
        if self._trim is None:
            log.debug("no malloc_trim in this C library: freed heap stays with the process")
            return False
        self._thread = threading.Thread(target=self._run, name="posd-heap", daemon=True)
        self._thread.start()
        return True

    def trim_now(self) -> bool:
        """One trim on the calling thread; True if memory was released."""
        if self._trim is None:
            return False
        began = time.perf_counter()
        released = self._trim() == 1
        elapsed_ms = (time.perf_counter() - began) * 1e3
        self.stats.trims += 1
        self.stats.released += released
        self.stats.longest_ms = max(self.stats.longest_ms, elapsed_ms)
        return released

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.trim_now()

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            s = self.stats
            log.debug(
                "heap trims: %d (%d gave memory back), the longest %.2f ms",
                s.trims,
                s.released,
                s.longest_ms,
            )
