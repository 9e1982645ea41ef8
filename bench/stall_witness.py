"""Machine-stall witnesses: was a missed tick the daemon's fault, or was nothing running?

A missed slot means the daemon's tick thread woke more than a period late. Under
``chrt -f 40`` nothing at normal priority can delay it, yet on a shared VM it still
misses slots: the host stops the whole guest now and then (measured here: every CPU
silent for 20-60 ms at once, every 2-4 minutes, with no steal time shown in
``/proc/stat``). To tell those stalls from the daemon's own (a GC pause, the writer, a
slow read), one witness per CPU runs beside it:

- a process pinned to that CPU, at SCHED_FIFO priority one above the caller's (so the
  daemon, at the caller's priority, never delays it; without real-time rights it keeps
  the caller's policy and says so), that sleeps :data:`SLEEP_S` and records every wake
  later than :data:`GAP_THRESHOLD_NS` as a gap [start, end] on CLOCK_MONOTONIC, the
  clock of the daemon's ``/daq/timing`` deadlines;
- its cost: :data:`SLEEP_S` = 2 ms is 500 wakes a second, well under 1 % of a core.

:func:`attribute` then sorts the daemon's missed-slot bursts by the witnesses' gaps
covering at least half of each:

- *machine-wide*: covered on every CPU: no thread at the daemon's priority could run
  anywhere;
- *one CPU*: covered on one CPU only: the host held that virtual CPU (nothing in the
  guest below priority 41 can hold a real-time thread off it: the stress-ng load is
  SCHED_OTHER). It stalls the daemon wherever its tick thread runs: if the tick thread
  was on that CPU it could not run, and if a daemon thread holding the GIL (the MCAP
  writer, the HAL worker) was, the tick thread waits for it on the other CPU;
- *own*: no witness silent: the daemon's own doing (a GC pause, the writer, a slow read).

The soak's target of 0 missed ticks is judged on the daemon's own; the others are
reported beside it.

``python -m bench.stall_witness --cpu N --out PATH`` is one witness (until SIGTERM; it
writes its gaps as JSON at the end).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SLEEP_S = 0.002
GAP_THRESHOLD_NS = 8_000_000
"""a wake this late (8 ms, against a 2 ms sleep) is a gap: shorter than the daemon's 10 ms
period, so every stall that can cost a slot is seen"""


def watch(cpu: int, out: Path) -> int:
    """Record this process's late wakes on ``cpu`` until SIGTERM; write them to ``out``."""
    stopped = False

    def _stop(_signum: int, _frame: object) -> None:
        nonlocal stopped
        stopped = True

    signal.signal(signal.SIGTERM, _stop)
    os.sched_setaffinity(0, {cpu})
    policy = "inherited"
    priority = min(os.sched_getparam(0).sched_priority + 1, 99)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        policy = f"SCHED_FIFO {priority}"
    except PermissionError:
        policy = "inherited (no real-time rights)"
    gaps: list[list[int]] = []
    last = time.monotonic_ns()
    started = last
    while not stopped:
        time.sleep(SLEEP_S)
        now = time.monotonic_ns()
        if now - last > GAP_THRESHOLD_NS:
            gaps.append([last, now])
        last = now
    doc = {"cpu": cpu, "policy": policy, "from_ns": started, "to_ns": last, "gaps_ns": gaps}
    out.write_text(json.dumps(doc) + "\n")
    return 0


@dataclass
class Witnesses:
    """One witness process per CPU this process may run on."""

    work_dir: Path
    processes: list[tuple[int, subprocess.Popen[bytes], Path]]

    @classmethod
    def start(cls, work_dir: Path) -> Witnesses:
        witnesses = cls(work_dir, [])
        try:
            for cpu in sorted(os.sched_getaffinity(0)):
                out = work_dir / f"witness-cpu{cpu}.json"
                cmd = [sys.executable, "-m", "bench.stall_witness", "--cpu", str(cpu)]
                proc = subprocess.Popen([*cmd, "--out", str(out)], stdin=subprocess.DEVNULL)
                witnesses.processes.append((cpu, proc, out))
        except BaseException:
            witnesses.stop()  # none left running
            raise
        return witnesses

    def stop(self) -> list[dict[str, Any]]:
        """Stop every witness and return what each recorded (an empty gap list and its
        exit status for one that died)."""
        docs = []
        for cpu, proc, out in self.processes:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            if out.exists():
                docs.append(json.loads(out.read_text()))
            else:
                docs.append({"cpu": cpu, "policy": f"died ({proc.returncode})", "gaps_ns": []})
        return docs


def attribute(
    bursts: list[tuple[int, int, int]], witnesses: list[dict[str, Any]]
) -> dict[str, Any]:
    """Sort missed-slot bursts ``(slots, from_ns, to_ns)`` by what the witnesses saw: a
    witness *covers* a burst when its gaps overlap at least half of it; covered on every
    CPU, a machine-wide stall; on some CPU, a one-CPU stall; on none, the daemon's own."""

    def covered(gaps: list[list[int]], lo: int, hi: int) -> bool:
        overlap = sum(max(0, min(b, hi) - max(a, lo)) for a, b in gaps)
        return 2 * overlap >= hi - lo

    def overlaps(gaps: list[list[int]], lo: int, hi: int) -> bool:
        return any(a < hi and b > lo for a, b in gaps)

    kinds: dict[str, list[tuple[int, int, int]]] = {"machine": [], "one_cpu": [], "own": []}
    for burst in bursts:
        seen = [covered(w["gaps_ns"], burst[1], burst[2]) for w in witnesses]
        kind = "machine" if seen and all(seen) else "one_cpu" if any(seen) else "own"
        kinds[kind].append(burst)
    every_cpu = [
        g
        for g in (witnesses[0]["gaps_ns"] if witnesses else [])
        if all(overlaps(w["gaps_ns"], g[0], g[1]) for w in witnesses[1:])
    ]
    return {
        "witness_policies": [w["policy"] for w in witnesses],
        "witness_gaps_per_cpu": [len(w["gaps_ns"]) for w in witnesses],
        "witness_gaps_ns": [w["gaps_ns"] for w in witnesses],
        "machine_stalls": len(every_cpu),
        "machine_stall_longest_ms": round(max((b - a for a, b in every_cpu), default=0) / 1e6, 1),
        "missed_bursts": len(bursts),
        "missed_in_machine_stalls": sum(b[0] for b in kinds["machine"]),
        "missed_in_one_cpu_stalls": sum(b[0] for b in kinds["one_cpu"]),
        "missed_own": sum(b[0] for b in kinds["own"]),
        "bursts_ns": {k: [list(b) for b in v] for k, v in kinds.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.stall_witness",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--cpu", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    return watch(args.cpu, args.out)


if __name__ == "__main__":
    sys.exit(main())
