"""How much faster than real time ``posd replay`` runs (target: >= 200x).

``python -m bench.replay --json PATH [--minutes 10] [--repeats 3] [--log LOG.mcap]``

The log: without ``--log`` a fresh one is generated with the daemon's offline mode,
``posd run --offline --duration <minutes*60>`` (the virtual robot on the paper's first
scenario, ticks back to back, the same pipeline and MCAP writer as a live run). Then, in
this process, interleaved ``--repeats`` times:

- ``read``: the raw topics rebuilt into ticks only, in this process (:func:`services.
  audit.replay.recorded_snapshots`), the floor set by reading on one core;
- ``read_process``: the same ticks from the reader process (:func:`services.audit.
  replay.replay_ticks`), wall time and this process's CPU time (what reading costs the
  replay's main process when the second process has a core of its own);
- ``replay``: ``posd replay LOG`` (prefilters + filter + the bit-identity comparison with
  the recorded ``/estimate/state``), as it runs by default (reading and comparing in a
  second process where one can be forked), with the CPU time of each of its two
  processes;
- ``replay_inline``: the same in one process (``reader_process=False``);
- ``replay_out``: the default replay writing the replayed MCAP (``--out``).

It prints the log's length, the median wall time and speed-up (log seconds / wall
seconds) of each, the per-tick cost, whether the replay was bit-identical, and whether
the 200x target was met. Machine load is recorded (``os.getloadavg``) beside the figures:
the two-process figures depend on a second core being free.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGET_SPEEDUP = 200.0


def generate_log(minutes: float, out_dir: Path) -> tuple[Path, float]:
    """A fresh log from the daemon's offline mode; returns (path, generation seconds)."""
    started = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "run",
            "--offline",
            "--duration",
            repr(minutes * 60.0),
            "--out",
            str(out_dir),
        ],
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if not k.startswith("POSD_")},
    )
    if proc.returncode != 0:
        raise SystemExit(f"bench.replay: generating the log failed:\n{proc.stderr}")
    files = sorted(out_dir.glob("*.mcap"))
    if len(files) != 1:
        raise SystemExit(f"bench.replay: expected one MCAP file in {out_dir}, got {files}")
    return files[0], time.perf_counter() - started


def _time_read(path: Path) -> tuple[float, int]:
    from services.audit.mcap_read import McapLog
    from services.audit.replay import recorded_snapshots

    log = McapLog.open(path)
    started = time.perf_counter()
    ticks = sum(1 for _ in recorded_snapshots(log, ("/estimate/state", "/truth/pose")))
    return time.perf_counter() - started, ticks


def _time_read_process(path: Path) -> tuple[float, float, int]:
    """(wall s, this process's CPU s, ticks) of the ticks from the reader process."""
    from services.audit.mcap_read import McapLog
    from services.audit.replay import replay_ticks

    log = McapLog.open(path)
    started, cpu = time.perf_counter(), time.process_time()
    extra = ("/estimate/state", "/truth/pose")
    ticks = sum(1 for _ in replay_ticks([log], extra, process=True))
    return time.perf_counter() - started, time.process_time() - cpu, ticks


def _replay_with_cpu(path: Path) -> tuple[Any, float, float]:
    """``replay_log(path)`` and the CPU seconds of this (the main) process and of the
    reader process (reaped children, ``RUSAGE_CHILDREN``: the child is joined before
    ``replay_log`` returns) during it: the larger of the two bounds the replay's speed."""
    import resource

    from services.audit.replay import replay_log

    cpu = time.process_time()
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = replay_log(path)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    reader = (after.ru_utime + after.ru_stime) - (children.ru_utime + children.ru_stime)
    return res, time.process_time() - cpu, reader


def run(log_path: Path | None, minutes: float, repeats: int) -> dict[str, Any]:
    from services.audit.replay import reader_process_available, replay_log

    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        tmp_dir = Path(tmp)
        generated_s = None
        if log_path is None:
            log_path, generated_s = generate_log(minutes, tmp_dir / "log")
        size = log_path.stat().st_size
        read_s: list[float] = []
        read_process_s: list[float] = []
        read_process_cpu_s: list[float] = []
        replay_s: list[float] = []
        replay_main_cpu_s: list[float] = []
        replay_reader_cpu_s: list[float] = []
        inline_s: list[float] = []
        out_s: list[float] = []
        identical: list[bool] = []
        ticks = 0
        log_seconds = 0.0
        for k in range(repeats):
            wall, ticks = _time_read(log_path)
            read_s.append(wall)
            wall, cpu, _ticks = _time_read_process(log_path)
            read_process_s.append(wall)
            read_process_cpu_s.append(cpu)
            res, main_cpu, reader_cpu = _replay_with_cpu(log_path)
            replay_s.append(res.wall_seconds)
            replay_main_cpu_s.append(main_cpu)
            replay_reader_cpu_s.append(reader_cpu)
            identical.append(res.identical)
            log_seconds = res.log_seconds
            res_inline = replay_log(log_path, reader_process=False)
            inline_s.append(res_inline.wall_seconds)
            identical.append(res_inline.identical)
            out = tmp_dir / f"replayed-{k}.mcap"
            res_out = replay_log(log_path, out=out)
            out_s.append(res_out.wall_seconds)
            identical.append(res_out.identical)
            out.unlink()
    med_read = statistics.median(read_s)
    med_read_process = statistics.median(read_process_s)
    med_read_process_cpu = statistics.median(read_process_cpu_s)
    med_replay = statistics.median(replay_s)
    med_inline = statistics.median(inline_s)
    med_out = statistics.median(out_s)
    speedup = log_seconds / med_replay
    per_tick = 1e6 / max(ticks, 1)
    return {
        "log": str(log_path) if generated_s is None else "generated (posd run --offline)",
        "log_generated_in_s": generated_s,
        "log_seconds": log_seconds,
        "log_bytes": size,
        "ticks": ticks,
        "repeats": repeats,
        "reader_process": reader_process_available(),
        "read_s": read_s,
        "read_process_s": read_process_s,
        "read_process_cpu_s": read_process_cpu_s,
        "replay_s": replay_s,
        "replay_main_cpu_s": replay_main_cpu_s,
        "replay_reader_cpu_s": replay_reader_cpu_s,
        "replay_main_cpu_us_per_tick": statistics.median(replay_main_cpu_s) * per_tick,
        "replay_reader_cpu_us_per_tick": statistics.median(replay_reader_cpu_s) * per_tick,
        "replay_inline_s": inline_s,
        "replay_out_s": out_s,
        "read_median_s": med_read,
        "read_process_median_s": med_read_process,
        "read_process_cpu_median_s": med_read_process_cpu,
        "replay_median_s": med_replay,
        "replay_inline_median_s": med_inline,
        "replay_out_median_s": med_out,
        "read_speedup": log_seconds / med_read,
        "read_process_speedup": log_seconds / med_read_process,
        "replay_speedup": speedup,
        "replay_inline_speedup": log_seconds / med_inline,
        "replay_out_speedup": log_seconds / med_out,
        "read_us_per_tick": med_read * per_tick,
        "read_process_us_per_tick": med_read_process * per_tick,
        "read_process_cpu_us_per_tick": med_read_process_cpu * per_tick,
        "replay_us_per_tick": med_replay * per_tick,
        "replay_inline_us_per_tick": med_inline * per_tick,
        "replay_out_us_per_tick": med_out * per_tick,
        "bit_identical": all(identical),
        "target_speedup": TARGET_SPEEDUP,
        "meets_target": speedup >= TARGET_SPEEDUP,
        "loadavg_start": load_start,
        "loadavg_end": os.getloadavg(),
        "cpu_count": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.replay", description=__doc__)
    parser.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    parser.add_argument("--minutes", type=float, default=10.0, help="generated log length")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--log", metavar="LOG.mcap", help="use this log instead of generating")
    args = parser.parse_args(argv)
    result = run(Path(args.log) if args.log else None, args.minutes, max(1, args.repeats))
    r = result
    gen = (
        f", generated in {r['log_generated_in_s']:.1f} s"
        if r["log_generated_in_s"] is not None
        else ""
    )
    lines = [
        "bench.replay",
        f"  log        {r['log_seconds']:.1f} s, {r['ticks']} ticks, "
        f"{r['log_bytes'] / 1e6:.1f} MB ({r['log']}{gen})",
        f"  read       median {r['read_median_s']:.2f} s: {r['read_speedup']:.0f}x real time "
        f"({r['read_us_per_tick']:.0f} us/tick; raw topics -> ticks only, one process)",
        f"  read/proc  median {r['read_process_median_s']:.2f} s: "
        f"{r['read_process_speedup']:.0f}x real time; main process CPU "
        f"{r['read_process_cpu_median_s']:.2f} s ({r['read_process_cpu_us_per_tick']:.0f} "
        "us/tick; ticks from the reader process)",
        f"  replay     median {r['replay_median_s']:.2f} s: {r['replay_speedup']:.1f}x real time "
        f"({r['replay_us_per_tick']:.0f} us/tick; prefilters + filter + comparison; reader "
        f"process {'on' if r['reader_process'] else 'off'})",
        f"  replay CPU main {r['replay_main_cpu_us_per_tick']:.0f} us/tick, reader process "
        f"{r['replay_reader_cpu_us_per_tick']:.0f} us/tick (medians; the larger bounds the "
        "speed on two cores)",
        f"  inline     median {r['replay_inline_median_s']:.2f} s: "
        f"{r['replay_inline_speedup']:.1f}x real time ({r['replay_inline_us_per_tick']:.0f} "
        "us/tick; the same in one process)",
        f"  replay+out median {r['replay_out_median_s']:.2f} s: {r['replay_out_speedup']:.1f}x "
        f"real time ({r['replay_out_us_per_tick']:.0f} us/tick; also writing the new MCAP)",
        f"  identical  {'yes' if r['bit_identical'] else 'NO'} (every replay vs the recorded "
        "/estimate/state)",
        f"  target     >= {TARGET_SPEEDUP:.0f}x: "
        + ("met" if r["meets_target"] else f"MISSED ({r['replay_speedup']:.1f}x)"),
        f"  load       {r['loadavg_start'][0]:.2f} -> {r['loadavg_end'][0]:.2f} "
        f"on {r['cpu_count']} CPUs",
    ]
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
