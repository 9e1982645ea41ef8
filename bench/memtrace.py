"""Memory tracing for a soak: ``posd`` under tracemalloc, a snapshot every interval.

    python -m bench.memtrace --out DIR [--interval S] [--frames N] [--start-after S]
        -- <posd arguments>

Runs the ``posd`` command line (``services.cli.main``) in this process and, from
``--start-after`` seconds on, traces it with :mod:`tracemalloc` (``--frames`` frames per
traceback; 0: no tracing, the memory figures only). Tracing from the end of the warm-up
on keeps only what is allocated after it, which is what a soak's growth is made of: the
snapshots stay small (tracing the whole process from the start made each one take ~30 s
and the daemon miss thousands of ticks). Every ``--interval`` seconds (and at exit) a
thread takes a snapshot while tracing and pickles it to ``DIR/snapshot-NNN.pickle``;
``DIR/memory.jsonl`` gets one line each time: seconds since start, VmRSS, the traced
total, and glibc's ``mallinfo2`` (heap in use, free but held, mmapped) so that growth
outside Python's allocations (a fragmented arena under zstd or numpy buffers) shows as
RSS growing while the traced total does not.

Tracing costs CPU (every allocation records its traceback: the daemon went from ~10 % to
~50 % of a core here) and a snapshot holds the GIL for a moment, so a traced daemon
misses ticks an untraced one does not: it finds where memory goes, it does not measure
timing (``bench.soak --tracemalloc DIR`` uses it and reports both, compared by
:func:`compare`). A daemon that is behind on every tick never yields to its event loop,
so it does not act on SIGTERM; the soak then kills it after 120 s and has no summary.
Allocations that end in CPython's free lists (small tuples, dicts, floats) stay traced
at the site that made them: a few hundred blocks at an odd site are that, not a leak.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import ctypes
import ctypes.util
import json
import pickle
import sys
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

_IGNORED = (tracemalloc.__file__, pickle.__file__, __file__)


class _Mallinfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
            "fsmblks", "uordblks", "fordblks", "keepcost",
        )
    ]  # fmt: skip


def _libc() -> Any:
    name = ctypes.util.find_library("c")
    try:
        lib = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    if lib is None or not hasattr(lib, "mallinfo2"):
        return None
    lib.mallinfo2.restype = _Mallinfo2
    return lib


def mallinfo() -> dict[str, int]:
    """glibc's heap figures in bytes ({} elsewhere): ``arena`` (main heap from sbrk),
    ``in_use`` (allocated by malloc, all arenas), ``free_held`` (freed, not returned to
    the OS), ``mmapped`` (large blocks mapped on their own)."""
    lib = _libc()
    if lib is None:
        return {}
    info = lib.mallinfo2()
    return {
        "arena": int(info.arena),
        "in_use": int(info.uordblks),
        "free_held": int(info.fordblks),
        "mmapped": int(info.hblkhd),
    }


def rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def _say(text: str) -> None:
    """A line on stderr, if stderr can take it (in a disk-full window it cannot)."""
    with contextlib.suppress(OSError):
        print(text, file=sys.stderr)


class Tracer:
    """Starts tracing after ``start_after_s``, then snapshots to ``out`` at once and every
    ``interval_s`` on a daemon thread, and one at exit."""

    def __init__(self, out: Path, interval_s: float, frames: int, start_after_s: float) -> None:
        self.out = out
        self.interval_s = interval_s
        self.frames = frames
        self.start_after_s = start_after_s
        self.started = time.monotonic()
        self._count = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="memtrace", daemon=True)

    def start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self._thread.start()

    def _run(self) -> None:
        k = 1
        while not self._stop.wait(self.interval_s * k - self.elapsed()):
            due = self.elapsed() >= self.start_after_s - 0.001
            if self.frames and due and not tracemalloc.is_tracing():
                tracemalloc.start(self.frames)
            self.snapshot()
            k += 1

    def elapsed(self) -> float:
        return time.monotonic() - self.started

    def snapshot(self) -> None:
        """Take and store one snapshot; one that cannot be stored (the soak's disk-full
        windows limit this process's file size too) is skipped with a line on stderr."""
        with self._lock:
            if tracemalloc.is_tracing():
                snap = tracemalloc.take_snapshot().filter_traces(
                    [tracemalloc.Filter(False, f) for f in _IGNORED]
                )
                path = self.out / f"snapshot-{self._count:03d}.pickle"
                try:
                    snap.dump(str(path))
                except OSError as exc:
                    path.unlink(missing_ok=True)
                    _say(f"memtrace: snapshot {path} skipped: {exc}")
                    return
                finally:
                    del snap
            line = {
                "index": self._count,
                "t_s": round(self.elapsed(), 2),
                "rss": rss_bytes(),
                "traced": tracemalloc.get_traced_memory()[0] if tracemalloc.is_tracing() else None,
                **mallinfo(),
            }
            try:
                with (self.out / "memory.jsonl").open("a") as fh:
                    fh.write(json.dumps(line) + "\n")
            except OSError as exc:
                _say(f"memtrace: memory line {self._count} skipped: {exc}")
            self._count += 1

    def stop(self) -> None:
        self._stop.set()
        self.snapshot()


def compare(
    out: Path, first: int | None = None, last: int | None = None, top: int = 15
) -> dict[str, Any]:
    """Growth from snapshot ``first`` to ``last`` (default: the first and the last one), by
    traceback:
    the ``top`` tracebacks that grew most (KiB, allocation count, the frames from
    innermost to outermost, posd's own frames marked), and the RSS / traced / malloc
    figures at both ends (from ``memory.jsonl``)."""
    snaps = sorted(out.glob("snapshot-*.pickle"))
    if not snaps:
        return {}
    index = {int(p.stem.split("-")[1]): p for p in snaps}
    last = max(index) if last is None else last
    first = min(index) if first is None else min(first, last)
    old = tracemalloc.Snapshot.load(str(index[first]))
    new = tracemalloc.Snapshot.load(str(index[last]))
    stats = new.compare_to(old, "traceback")
    lines = [json.loads(x) for x in (out / "memory.jsonl").read_text().splitlines()]
    at = {d["index"]: d for d in lines}
    growth = []
    for st in stats[:top]:
        frames = [f"{fr.filename}:{fr.lineno}" for fr in st.traceback]
        growth.append(
            {
                "kib": round(st.size_diff / 1024, 1),
                "count_diff": st.count_diff,
                "kib_total": round(st.size / 1024, 1),
                "frames": frames[::-1],
            }
        )
    a, b = at.get(first, {}), at.get(last, {})

    def mib(key: str) -> float | None:
        if a.get(key) is None or b.get(key) is None:
            return None
        return round(float(b[key] - a[key]) / 2**20, 3)

    return {
        "from_snapshot": first,
        "to_snapshot": last,
        "from_t_s": a.get("t_s"),
        "to_t_s": b.get("t_s"),
        "rss_growth_mib": mib("rss"),
        "traced_growth_mib": mib("traced"),
        "malloc_in_use_growth_mib": mib("in_use"),
        "malloc_free_held_growth_mib": mib("free_held"),
        "malloc_mmapped_growth_mib": mib("mmapped"),
        "traced_diff_sum_mib": round(sum(s.size_diff for s in stats) / 2**20, 3),
        "top": growth,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.memtrace", description=__doc__)
    parser.add_argument("--out", required=True, type=Path, help="directory for the snapshots")
    parser.add_argument("--interval", type=float, default=60.0, help="seconds between snapshots")
    parser.add_argument(
        "--frames", type=int, default=10, help="frames kept per traceback (0: never trace)"
    )
    parser.add_argument(
        "--start-after", type=float, default=0.0, help="seconds before tracing starts"
    )
    parser.add_argument("posd", nargs=argparse.REMAINDER, help="-- then the posd arguments")
    args = parser.parse_args(argv)
    posd_args = args.posd[1:] if args.posd[:1] == ["--"] else args.posd
    if args.interval <= 0:
        parser.error(f"--interval must be above 0 s, not {args.interval:g}")
    if args.frames < 0 or args.start_after < 0:
        parser.error("--frames and --start-after must be at least 0")
    tracer = Tracer(args.out, args.interval, args.frames, args.start_after)
    tracer.start()
    atexit.register(tracer.stop)
    from services.cli import main as posd_main

    return posd_main(posd_args)


if __name__ == "__main__":
    sys.exit(main())
