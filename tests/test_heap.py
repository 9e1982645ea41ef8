"""services.heap: freed C-heap pages go back to the system (issue 16, the soak's RSS)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.heap import HeapTrimmer, trim_function


def _rss_kib() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError("no VmRSS in /proc/self/status")


glibc_only = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="malloc_trim is glibc's")


@glibc_only
def test_a_trim_gives_back_the_free_pages_between_live_blocks() -> None:
    # 12 000-byte blocks come from malloc (not Python's small-object arenas, and below
    # its 128 KiB mmap threshold); freeing every other one leaves holes of at least two
    # whole 4 KiB pages below the heap's top, which glibc keeps resident by itself (it
    # trims only the top)
    blocks = [bytearray(12_000) for _ in range(10_000)]
    del blocks[::2]
    trimmer = HeapTrimmer()
    before = _rss_kib()
    assert trimmer.trim_now()
    after = _rss_kib()
    # 5000 holes of two whole pages or more: >= 39 MiB
    assert before - after >= 20_000, (before, after)
    assert trimmer.stats.trims == 1 and trimmer.stats.released == 1
    assert len(blocks) == 5000 and all(len(b) == 12_000 for b in blocks)  # live: untouched


@glibc_only
def test_the_trimmer_thread_trims_on_its_interval_and_stops() -> None:
    trimmer = HeapTrimmer(interval_s=0.01)
    assert trimmer.start()
    deadline_trims = 3
    end = time.monotonic() + 30.0
    while trimmer.stats.trims < deadline_trims and time.monotonic() < end:
        time.sleep(0.01)
    trimmer.stop()
    assert trimmer.stats.trims >= deadline_trims
    assert trimmer._thread is not None and not trimmer._thread.is_alive()


def test_without_malloc_trim_nothing_starts(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("services.heap.trim_function", lambda: None)
    trimmer = HeapTrimmer()
    assert not trimmer.start()
    assert not trimmer.trim_now()
    trimmer.stop()


def test_a_nonpositive_interval_is_refused() -> None:
    with pytest.raises(ValueError, match="heap trim interval must be > 0 s"):
        HeapTrimmer(interval_s=0.0)


@glibc_only
def test_glibc_has_malloc_trim() -> None:
    assert trim_function() is not None


_MMAPPED_AFTER_A_LARGE_FREE = """
import ctypes, sys
from services.heap import fix_mmap_threshold

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks "
                "keepcost".split()]

libc = ctypes.CDLL(None)
libc.mallinfo2.restype = MallInfo2
if sys.argv[1] == "fixed":
    assert fix_mmap_threshold()
big = bytearray(4 << 20)
del big  # a freed mapping: glibc's dynamic threshold would now rise to 4 MiB
before = libc.mallinfo2().hblks
block = bytearray(200 << 10)
print(libc.mallinfo2().hblks - before)
"""


@glibc_only
@pytest.mark.parametrize(("mode", "mapped"), [("fixed", 1), ("default", 0)])
def test_a_fixed_mmap_threshold_keeps_large_buffers_out_of_the_arenas(
    mode: str, mapped: int
) -> None:
    # in a fresh interpreter: mallopt changes the whole process. Without glibc's MALLOC_*
    # variables: any of them turns the dynamic threshold off (and Dask's nanny puts
    # MALLOC_TRIM_THRESHOLD_ into os.environ of the process that starts a LocalCluster,
    # as the fleet tests do in this one)
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run(
        [sys.executable, "-c", _MMAPPED_AFTER_A_LARGE_FREE, mode],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
        env=env,
    )
    # a 200 KiB buffer after a 4 MiB one was freed: its own mapping only when fixed
    assert int(out.stdout.strip()) == mapped, out
