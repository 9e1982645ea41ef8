"""How much faster than real time ``posd replay`` runs, in one process (target: >= 200x).

``python -m bench.replay --json PATH [--minutes 10] [--repeats 3] [--log LOG.mcap]``

The log: without ``--log`` a fresh one is generated with the daemon's offline mode,
``posd run --offline --duration <minutes*60>`` (the virtual robot on the paper's first
scenario, ticks back to back, the same pipeline and MCAP writer as a live run). Then, in
this process, interleaved ``--repeats`` times:

- ``read``: the raw topics rebuilt into ticks only (:func:`services.audit.replay.
  raw_ticks`), the floor set by reading;
- ``replay``: ``posd replay LOG`` (prefilters + filter + the bit-identity comparison with
  the recorded ``/estimate/state``), wall time and CPU time;
- ``replay_out``: the same writing the replayed MCAP (``--out``).

It prints the log's length, the median wall time and speed-up (log seconds / wall
seconds) of each, the per-tick cost, the replay's CPU time per tick (what the speed is
on a quiet core), whether the replay was bit-identical, and whether the 200x target was
met. Machine load is recorded (``os.getloadavg``) beside the figures.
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
    from services.audit.replay import DIAGNOSTICS, STATE_TOPIC, raw_ticks

    log = McapLog.open(path, full_pass=False)
    started = time.perf_counter()
    ticks = sum(1 for _ in raw_ticks(log, (STATE_TOPIC, DIAGNOSTICS)))
    return time.perf_counter() - started, ticks


def run(log_path: Path | None, minutes: float, repeats: int) -> dict[str, Any]:
    from services.audit.replay import replay_log

    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        tmp_dir = Path(tmp)
        generated_s = None
        if log_path is None:
            log_path, generated_s = generate_log(minutes, tmp_dir / "log")
        size = log_path.stat().st_size
        read_s: list[float] = []
        replay_s: list[float] = []
        replay_cpu_s: list[float] = []
        out_s: list[float] = []
        identical: list[bool] = []
        ticks = 0
        log_seconds = 0.0
        for k in range(repeats):
            wall, ticks = _time_read(log_path)
            read_s.append(wall)
            cpu = time.process_time()
            res = replay_log(log_path)
            replay_cpu_s.append(time.process_time() - cpu)
            replay_s.append(res.wall_seconds)
            identical.append(res.identical)
            log_seconds = res.log_seconds
            out = tmp_dir / f"replayed-{k}.mcap"
            res_out = replay_log(log_path, out=out)
            out_s.append(res_out.wall_seconds)
            identical.append(res_out.identical)
            out.unlink()
    med_read = statistics.median(read_s)
    med_replay = statistics.median(replay_s)
    med_cpu = statistics.median(replay_cpu_s)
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
        "read_s": read_s,
        "replay_s": replay_s,
        "replay_cpu_s": replay_cpu_s,
        "replay_out_s": out_s,
        "read_median_s": med_read,
        "replay_median_s": med_replay,
        "replay_cpu_median_s": med_cpu,
        "replay_out_median_s": med_out,
        "read_speedup": log_seconds / med_read,
        "replay_speedup": speedup,
        "replay_cpu_speedup": log_seconds / med_cpu,
        "replay_out_speedup": log_seconds / med_out,
        "read_us_per_tick": med_read * per_tick,
        "replay_us_per_tick": med_replay * per_tick,
        "replay_cpu_us_per_tick": med_cpu * per_tick,
        "replay_out_us_per_tick": med_out * per_tick,
        "bit_identical": all(identical),
        "target_speedup": TARGET_SPEEDUP,
        "meets_target": speedup >= TARGET_SPEEDUP,
        "loadavg_start": load_start,
        "loadavg_end": os.getloadavg(),
        "cpu_count": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.replay",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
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
        f"({r['read_us_per_tick']:.0f} us/tick; raw topics -> ticks only)",
        f"  replay     median {r['replay_median_s']:.2f} s: {r['replay_speedup']:.1f}x real time "
        f"({r['replay_us_per_tick']:.0f} us/tick; prefilters + filter + comparison, one "
        "process)",
        f"  replay CPU median {r['replay_cpu_median_s']:.2f} s: {r['replay_cpu_speedup']:.1f}x "
        f"({r['replay_cpu_us_per_tick']:.0f} us/tick: the speed on a core of its own)",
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
