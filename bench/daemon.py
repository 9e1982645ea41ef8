"""Benchmark of the acquisition daemon on the virtual backend.

    python -m bench.daemon --seconds 60 --json PATH [--config FILE]

Runs the real daemon (:class:`services.daemon.Daemon`, same code as ``posd run``) in this
process for ``--seconds`` of real time and reports what it measured:

- tick lateness p50 / p99 / max (ms): wake-up time minus the deadline of the first slot
  that was due (so a stall that skipped slots counts in full), from the daemon's own
  constant-memory histogram (10 us bins);
- missed ticks (slots skipped) and late ticks (> ``daq.late_tolerance_ms``), overruns;
- CPU % of one core: process CPU time (all threads: sampling loop, HAL worker, MCAP
  writer) over wall time;
- MCAP bytes per second of run;
- the per-tick cost split from ``/daq/timing`` (HAL read and pipeline, medians).

Targets: lateness p99 <= 2 ms, max <= 10 ms, no missed tick in a 10-minute run (issue 4);
CPU <= 4 % of one core and the MCAP writer thread <= 60 us of CPU per tick (issue 14).
The machine is shared; the figures are printed as measured, with the load average at
start and end.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGETS = {
    "lateness_p99_ms": 2.0,
    "lateness_max_ms": 10.0,
    "missed": 0,
    "cpu_percent": 4.0,
    "writer_cpu_us_per_tick": 60.0,
}


def _timing_medians(files: list[str]) -> dict[str, float]:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    hal, proc = [], []
    for path in files:
        with open(path, "rb") as fh:
            try:
                for _s, _c, msg in make_reader(fh).iter_messages(topics=["/daq/timing"]):
                    doc = json.loads(msg.data)
                    hal.append(doc["hal_read_ns"] / 1e3)
                    proc.append(doc["process_ns"] / 1e3)
            except McapError:
                pass
    if not hal:
        return {}
    return {
        "hal_read_us_median": statistics.median(hal),
        "process_us_median": statistics.median(proc),
        "process_us_p99": sorted(proc)[max(0, int(0.99 * len(proc)) - 1)],
    }


def run(
    seconds: float, config: str | None, out_dir: str, realtime_priority: int | None = None
) -> dict[str, Any]:
    from services.config import load_config
    from services.daemon import Daemon
    from services.sd_notify import Notifier

    cli: dict[str, Any] = {"daq.duration_s": seconds, "mcap.out_dir": out_dir}
    if realtime_priority is not None:
        cli["daq.realtime_priority"] = realtime_priority
    cfg = load_config(config, cli=cli)
    load_start = os.getloadavg()
    daemon = Daemon(cfg, config_source=config or "", notifier=Notifier({}))
    wall0 = time.monotonic()
    summary = daemon.run()
    wall = time.monotonic() - wall0
    result: dict[str, Any] = {
        "seconds": seconds,
        "wall_s": wall,
        "backend": cfg.hal.backend,
        "realtime_priority": cfg.daq.realtime_priority,
        "ticks": summary.ticks,
        "lateness_p50_ms": summary.lateness_p50_ms,
        "lateness_p99_ms": summary.lateness_p99_ms,
        "lateness_max_ms": summary.lateness_max_ms,
        "late": summary.late,
        "late_tolerance_ms": summary.late_tolerance_ms,
        "missed": summary.missed,
        "missed_first_indices": summary.missed_indices[:20],
        "overruns": summary.overruns,
        "cpu_s": summary.cpu_seconds,
        "cpu_percent": 100.0 * summary.cpu_seconds / summary.seconds,
        "mcap_bytes": summary.mcap_bytes,
        "mcap_bytes_per_s": summary.mcap_bytes / summary.seconds,
        "messages_written": summary.messages_written,
        "messages_dropped": summary.messages_dropped,
        "writer_cpu_us_per_tick": summary.writer_cpu_us_per_tick,
        "end_point_error_m": summary.end_point_error_m,
        "loadavg_start": load_start,
        "loadavg_end": os.getloadavg(),
        "cpus": os.cpu_count(),
    }
    result.update(_timing_medians(summary.files))
    result["targets"] = TARGETS
    result["meets"] = {key: result[key] <= target for key, target in TARGETS.items()}
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.daemon", description=__doc__)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--config", default=None, help="config (default: built-in virtual)")
    parser.add_argument("--json", metavar="PATH", default=None)
    parser.add_argument("--keep", metavar="DIR", default=None, help="keep the MCAP files here")
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=None,
        metavar="N",
        help="run the daemon under SCHED_FIFO priority N (needs CAP_SYS_NICE)",
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="posd-bench-") as tmp:
        result = run(args.seconds, args.config, args.keep or tmp, args.realtime_priority)
    prio = result["realtime_priority"]
    scheduler = f"SCHED_FIFO {prio}" if prio else "normal"
    lines = [
        f"bench.daemon: {result['backend']} backend, {result['seconds']:g} s, "
        f"{result['ticks']} ticks, {result['cpus']} CPUs, scheduler "
        f"{scheduler}, load {result['loadavg_start'][0]:.2f}"
        f" -> {result['loadavg_end'][0]:.2f}",
        f"  lateness  p50 {result['lateness_p50_ms']:.3f} ms  p99 "
        f"{result['lateness_p99_ms']:.3f} ms  max {result['lateness_max_ms']:.3f} ms  "
        f"(targets p99 <= 2, max <= 10)",
        f"  missed    {result['missed']} slots, late {result['late']} "
        f"(> {result['late_tolerance_ms']:g} ms), overruns {result['overruns']}",
        f"  CPU       {result['cpu_percent']:.1f} % of one core (target <= 4)",
        f"  MCAP      {result['mcap_bytes_per_s'] / 1e3:.1f} kB/s, "
        f"{result['messages_dropped']} messages dropped",
    ]
    if "process_us_median" in result:
        lines.append(
            f"  per tick  HAL read {result['hal_read_us_median']:.0f} us, pipeline "
            f"{result['process_us_median']:.0f} us (medians; pipeline p99 "
            f"{result['process_us_p99']:.0f} us), MCAP writer thread "
            f"{result['writer_cpu_us_per_tick']:.0f} us CPU (mean; target <= 60)"
        )
    lines.append(
        "  meets     "
        + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in result["meets"].items())
    )
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
