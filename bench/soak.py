"""Soak benchmark: the daemon for N minutes at 100 Hz on the virtual robot with faults
injected at random.

    python -m bench.soak --minutes N --json PATH [--seed S] [--keep DIR] [--no-disk-faults]
        [--tracemalloc DIR]

Runs ``posd run`` as its own process (exactly what systemd starts), with a real AF_UNIX
datagram socket standing in for systemd (``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` = 2 s as in
systemd/posd.service), and injects, at random times drawn from ``--seed``:

- sensor faults in the simulator (``[[hal.options.faults]]``): an encoder that stops
  counting, a counter glitch jump, an ADC stuck at a random code or at a rail, a gyro
  bias step (each 0.5-20 s long, one every 15-45 s of simulated time);
- "disk full" windows (3-8 s, one every 3-6 minutes): the daemon's file-size limit is
  lowered to 1 byte from outside with ``prlimit(2)`` (RLIMIT_FSIZE; CPython ignores
  SIGXFSZ, so writes fail with EFBIG exactly like a full disk fails them with ENOSPC) and
  then restored; the daemon must keep fusing, report, and resume logging in a new file.

The robot drives a looping programme (ramps, turns both ways, stops) for the whole run;
the MCAP files rotate every ``max(1, N/6)`` minutes. At the end it sends SIGTERM and
reports what it measured:

- ticks, missed ticks (slots skipped) and late ticks, lateness p50/p99/max, from the
  daemon's own summary (``--json``);
- resident memory (VmRSS of the daemon process, MiB) at READY=1, one minute later (after
  warm-up: imports, first chunk buffers, zstd contexts), and at the end; growth from the
  one-minute mark to the end (target <= 1 MiB, issue 16), sampled every second (max
  reported too);
- watchdog: the longest gap between WATCHDOG=1 pings (must stay well below 2 s);
- file integrity: every file read back with the ``mcap`` stream reader (CRCs checked):
  complete (footer reached), cut short (a disk-full window broke it: records up to the
  failure read back) or empty (a retry during a disk-full window that could not write
  its header); for complete files the summary's message count equals the messages read;
  ``/daq/timing`` over all files: every slot index 0..last is either a tick record or a
  recorded missed slot, except the ticks that fell into disk-full windows (counted by the
  daemon as lost); ticks unaccounted for outside those windows must be 0;
- faults reported in ``/diagnostics`` by kind;
- who missed the missed ticks: one :mod:`bench.stall_witness` per CPU runs beside the
  daemon, a priority above it; a missed-slot burst during which every CPU's witness was
  silent too is a machine-wide stall (nothing at the daemon's priority could run), the
  rest as :func:`bench.stall_witness.attribute` sorts them (``stalls``: ``missed_own``,
  ``missed_in_machine_stalls``, ``missed_in_one_cpu_stalls``, and ``missed_unseen``: in
  the records a disk-full window lost).

``--tracemalloc DIR`` runs the daemon under :mod:`bench.memtrace` (tracemalloc from one
minute in, ``--trace-frames`` frames, a snapshot every minute into ``DIR``, with RSS, the
traced total and glibc's heap figures; ``--trace-frames 0``: the figures only) and adds
``tracemalloc``: the growth from the first snapshot (one minute in) to the last,
the tracebacks that grew most, and RSS against the traced total (growth outside Python's
allocations). Snapshots hold the GIL: a traced soak's timing figures are not the
daemon's.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.stall_witness import Witnesses, attribute
from services.config import PosdConfig, default_document, to_toml

WATCHDOG_USEC = 2_000_000
MEMORY_GROWTH_TARGET_MIB = 1.0
"""issue 16: RSS growth from the one-minute mark to the end of a 30-minute soak"""

SOAK_SCENARIO = {
    "name": "soak_loop",
    "description": "soak: turns both ways, a stop, speeds up to 1.5 m/s, looping",
    "rest_s": 2.0,
    "drive_s": 15.0,
    "speed_mps": 1.0,
    "steering_deg": 8.0,
    "segments": [
        {"duration_s": 10.0, "speed_mps": 1.5, "steering_deg": -12.0},
        {"duration_s": 5.0, "speed_mps": 0.0, "steering_deg": 0.0},
        {"duration_s": 10.0, "speed_mps": 0.6, "steering_deg": 20.0},
    ],
    "after_end": "loop",
}


def random_sensor_faults(rng: random.Random, seconds: float) -> list[dict[str, Any]]:
    """Faults in simulated time (s), one every 15-45 s, kinds and parameters at random."""
    faults: list[dict[str, Any]] = []
    t = rng.uniform(10.0, 30.0)
    while t < seconds - 5.0:
        kind = rng.choice(["encoder_stop", "counter_jump", "adc_stuck", "gyro_bias_step"])
        wheel = rng.choice(["left_wheel", "right_wheel"])
        fault: dict[str, Any]
        if kind == "encoder_stop":
            fault = {"kind": kind, "role": wheel, "end_s": t + rng.uniform(0.5, 3.0)}
        elif kind == "counter_jump":
            counts = rng.choice([-1, 1]) * rng.randint(50, 2000)
            fault = {"kind": kind, "role": wheel, "counts": counts}
        elif kind == "adc_stuck":
            codes: list[int | str] = ["low", "high", rng.randint(100, 900)]
            code = rng.choice(codes)
            role = rng.choice(["yaw_rate", "accel_x", "accel_y"])
            fault = {"kind": kind, "role": role, "code": code, "end_s": t + rng.uniform(0.5, 2.0)}
        else:
            bias = rng.choice([-1, 1]) * rng.uniform(0.01, 0.05)
            fault = {"kind": kind, "bias_rps": bias, "end_s": t + rng.uniform(5.0, 20.0)}
        fault["start_s"] = round(t, 3)
        if "end_s" in fault:
            fault["end_s"] = round(min(fault["end_s"], seconds), 3)
            if fault["end_s"] <= fault["start_s"]:
                break
        faults.append(fault)
        t += rng.uniform(15.0, 45.0)
    return faults


def disk_full_windows(rng: random.Random, seconds: float) -> list[tuple[float, float]]:
    """(start, end) s after READY: the first at 20-40 % of the run (or of 10 minutes),
    then one every 3-6 minutes, each 3-8 s long."""
    windows = []
    t = rng.uniform(0.2, 0.4) * min(seconds, 600.0)
    while t < seconds - min(20.0, seconds / 3.0):
        length = rng.uniform(3.0, 8.0)
        windows.append((round(t, 2), round(t + length, 2)))
        t += rng.uniform(180.0, 360.0)
    return windows


def soak_config(seconds: float, rng: random.Random, out_dir: Path) -> dict[str, Any]:
    doc = default_document()
    doc["hal"]["options"] = {
        "scenario": SOAK_SCENARIO,
        "seed": rng.randint(0, 2**31 - 1),
        "faults": random_sensor_faults(rng, seconds),
    }
    doc["mcap"]["out_dir"] = str(out_dir)
    doc["mcap"]["rotate_minutes"] = max(1.0, seconds / 60.0 / 6.0)
    return doc


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class Notifications:
    """The bound AF_UNIX datagram socket standing in for systemd."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setblocking(False)
        self.ready_at: float | None = None
        self.last_ping: float | None = None
        self.max_ping_gap_s = 0.0
        self.pings = 0
        self.last_status = ""

    def drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return
            now = time.monotonic()
            for line in data.decode(errors="replace").splitlines():
                if line == "READY=1" and self.ready_at is None:
                    self.ready_at = now
                elif line == "WATCHDOG=1":
                    if self.last_ping is not None:
                        self.max_ping_gap_s = max(self.max_ping_gap_s, now - self.last_ping)
                    self.last_ping = now
                    self.pings += 1
                elif line.startswith("STATUS="):
                    self.last_status = line


def set_fsize_limit(pid: int, soft: int) -> None:
    resource.prlimit(pid, resource.RLIMIT_FSIZE, (soft, resource.RLIM_INFINITY))


def check_files(out_dir: Path, period_ns: int) -> dict[str, Any]:
    """Read every MCAP file back (see the module docstring); ``missed_bursts``: each tick's
    missed slots as (slots, first missed deadline, the tick's wake), monotonic ns."""
    from mcap.reader import make_reader
    from mcap.records import Channel, Footer, Message
    from mcap.stream_reader import StreamReader

    from bench.real_daemon import TORN_FILE_ERRORS

    files = sorted(out_dir.glob("*.mcap"))
    report: dict[str, Any] = {
        "files": len(files),
        "complete": 0,
        "cut_short": 0,
        "empty": 0,
        "unreadable": [],
        "summary_count_mismatch": [],
        "messages": 0,
        "bytes": sum(f.stat().st_size for f in files),
    }
    slots: set[int] = set()
    bursts: list[tuple[int, int, int]] = []
    diagnostics: collections.Counter[str] = collections.Counter()
    for path in files:
        if path.stat().st_size == 0:
            report["empty"] += 1
            continue
        topics: dict[int, str] = {}
        count = 0
        complete = False
        error = ""
        with path.open("rb") as fh:
            try:
                for record in StreamReader(fh, validate_crcs=True).records:
                    if isinstance(record, Channel):
                        topics[record.id] = record.topic
                    elif isinstance(record, Message):
                        count += 1
                        topic = topics[record.channel_id]
                        if topic == "/daq/timing":
                            doc = json.loads(record.data)
                            slots.add(doc["tick"])
                            slots.update(doc["missed_slots"])
                            if doc["missed_slots"]:
                                behind = doc["tick"] - doc["missed_slots"][0]
                                first_due = doc["deadline_ns"] - behind * period_ns
                                bursts.append((len(doc["missed_slots"]), first_due, doc["wake_ns"]))
                        elif topic == "/diagnostics":
                            doc = json.loads(record.data)
                            diagnostics[doc.get("name", "?")] += 1
                    elif isinstance(record, Footer):
                        complete = True
            except TORN_FILE_ERRORS as exc:
                error = f"{type(exc).__name__}: {exc}"
        report["messages"] += count
        if complete:
            report["complete"] += 1
            with path.open("rb") as fh:
                summary = make_reader(fh).get_summary()
            stated = summary.statistics.message_count if summary and summary.statistics else -1
            if stated != count:
                report["summary_count_mismatch"].append([path.name, stated, count])
        elif count or error:
            report["cut_short"] += 1
            if count == 0:
                report["unreadable"].append([path.name, error])
        else:
            report["empty"] += 1
    last = max(slots) if slots else -1
    report["last_slot"] = last
    report["slots_unaccounted"] = sorted(set(range(last + 1)) - slots)
    report["diagnostics_by_source"] = dict(diagnostics)
    report["missed_bursts"] = bursts
    return report


def run(
    minutes: float,
    *,
    seed: int,
    keep: str | None,
    disk_faults: bool,
    out: Any = sys.stdout,
    trace_dir: str | None = None,
    trace_frames: int = 10,
) -> dict[str, Any]:
    seconds = minutes * 60.0
    rng = random.Random(seed)
    with tempfile.TemporaryDirectory(prefix="posd-soak-") as tmp:
        work = Path(tmp)
        out_dir = Path(keep) if keep else work / "logs"
        out_dir.mkdir(parents=True, exist_ok=True)
        doc = soak_config(seconds, rng, out_dir)
        windows = disk_full_windows(rng, seconds) if disk_faults else []
        config = work / "soak.toml"
        config.write_text(to_toml(doc) + "\n")
        summary_path = work / "summary.json"
        notify = Notifications(work / "notify.sock")
        env = {k: v for k, v in os.environ.items() if not k.startswith("POSD_")}
        env.update(NOTIFY_SOCKET=str(work / "notify.sock"), WATCHDOG_USEC=str(WATCHDOG_USEC))
        cmd = [sys.executable, "-m", "services.cli"]
        if trace_dir is not None:
            cmd = [sys.executable, "-m", "bench.memtrace", "--out", trace_dir]
            cmd += ["--frames", str(trace_frames), "--start-after", "60", "--"]
        cmd += ["run", "--config", str(config)]
        cmd += ["--json", str(summary_path)]
        stderr_path = work / "stderr.txt"
        with stderr_path.open("w") as stderr:
            proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=stderr, text=True)
            witnesses = Witnesses(work, [])  # (started in the try: stopped whatever happens)
            rss: list[tuple[float, float]] = []
            applied: list[list[float]] = []
            limited = False
            pending = list(windows)
            deadline: float | None = None
            launched = time.monotonic()
            try:
                witnesses = Witnesses.start(work)
                while proc.poll() is None:
                    time.sleep(0.2)
                    notify.drain()
                    now = time.monotonic()
                    if notify.ready_at is None:
                        if now - launched > 60.0:
                            break  # never became ready: reported by the exit status
                        continue
                    if deadline is None:
                        deadline = notify.ready_at + seconds
                    t = now - notify.ready_at
                    value = rss_mib(proc.pid)
                    if value is not None and (not rss or t - rss[-1][0] >= 1.0):
                        rss.append((t, value))
                    if pending and not limited and t >= pending[0][0]:
                        set_fsize_limit(proc.pid, 1)
                        limited = True
                        applied.append([round(t, 2), 0.0])
                    if limited and t >= pending[0][1]:
                        set_fsize_limit(proc.pid, resource.RLIM_INFINITY)
                        limited = False
                        applied[-1][1] = round(t, 2)
                        pending.pop(0)
                    if now >= deadline:
                        break
            finally:
                if proc.poll() is None:
                    if limited:
                        set_fsize_limit(proc.pid, resource.RLIM_INFINITY)
                    proc.send_signal(signal.SIGTERM)
                try:
                    proc.communicate(timeout=120)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.communicate()
                notify.drain()
                witnessed = witnesses.stop()
        err_text = stderr_path.read_text()
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        files = check_files(out_dir, PosdConfig.model_validate(doc).daq.period_ns)
    stalls = attribute(files.pop("missed_bursts"), witnessed)
    # the /daq/timing records of ticks lost in a disk-full window carry their missed slots
    stalls["missed_unseen"] = (summary.get("missed") or 0) - sum(
        stalls[k] for k in ("missed_in_machine_stalls", "missed_in_one_cpu_stalls", "missed_own")
    )
    at_ready = rss[0][1] if rss else float("nan")
    after_warmup = next((v for t, v in rss if t >= 60.0), at_ready)
    at_end = rss[-1][1] if rss else float("nan")
    result: dict[str, Any] = {
        "minutes": minutes,
        "seed": seed,
        "exit_status": proc.returncode,
        "ticks": summary.get("ticks"),
        "missed_ticks": summary.get("missed"),
        "missed_indices_first": summary.get("missed_indices", [])[:20],
        "stalls": stalls,
        "late_ticks": summary.get("late"),
        "overruns": summary.get("overruns"),
        "lateness_p50_ms": summary.get("lateness_p50_ms"),
        "lateness_p99_ms": summary.get("lateness_p99_ms"),
        "lateness_max_ms": summary.get("lateness_max_ms"),
        "cpu_percent": 100.0
        * summary.get("cpu_seconds", 0.0)
        / max(summary.get("seconds", 1.0), 1e-9),
        "rss_mib_at_ready": round(at_ready, 2),
        "rss_mib_after_1_min": round(after_warmup, 2),
        "rss_mib_at_end": round(at_end, 2),
        "rss_mib_max": round(max((v for _t, v in rss), default=float("nan")), 2),
        "rss_growth_mib": round(at_end - after_warmup, 2),
        "rss_growth_from_ready_mib": round(at_end - at_ready, 2),
        "rss_growth_target_mib": MEMORY_GROWTH_TARGET_MIB,
        "rss_mib_per_minute": [
            round(next(v for t, v in rss if t >= 60 * k), 2)
            for k in range(int(rss[-1][0] // 60) + 1 if rss else 0)
        ],
        "watchdog_pings": notify.pings,
        "watchdog_max_gap_s": round(notify.max_ping_gap_s, 3),
        "sensor_faults_injected": len(doc["hal"]["options"]["faults"]),
        "sensor_faults_by_kind": dict(
            collections.Counter(f["kind"] for f in doc["hal"]["options"]["faults"])
        ),
        "disk_full_windows_s": applied,
        "faults_detected": summary.get("faults_detected"),
        "sensor_faults_reported": summary.get("sensor_faults"),
        "change_events": summary.get("change_events"),
        "write_errors": summary.get("write_errors"),
        "messages_written": summary.get("messages_written"),
        "messages_dropped_or_lost": summary.get("messages_dropped"),
        "end_point_error_m": summary.get("end_point_error_m"),
        "distance_m": summary.get("distance_m"),
        "files": files,
        "tracebacks_on_stderr": err_text.count("Traceback"),
        "stderr_tail": err_text.splitlines()[-5:],
    }
    if trace_dir is not None:
        from bench.memtrace import compare

        result["tracemalloc"] = compare(Path(trace_dir))
    unaccounted = files.pop("slots_unaccounted")
    # a window [a, b] s after READY (the first fused tick, slot ~0) may cost the slots
    # from the last flush before it (<= 0.5 s) to the first flush of the retry after it
    # (retry every 1 s, then <= 0.5 s to the flush), plus the 0.2 s polling of this loop
    excused = [(round(a * 100) - 100, round(b * 100) + 200) for a, b in applied]
    outside = [i for i in unaccounted if not any(lo <= i <= hi for lo, hi in excused)]
    result["ticks_unaccounted"] = len(unaccounted)
    result["ticks_unaccounted_outside_disk_full_windows"] = len(outside)
    result["ticks_unaccounted_outside_first"] = outside[:20]
    result["integrity_ok"] = bool(
        proc.returncode == 0
        and not files["unreadable"]
        and not files["summary_count_mismatch"]
        and files["complete"] >= 1
        and not outside
        and result["tracebacks_on_stderr"] == 0
    )
    _print(result, out)
    return result


def _ms(value: float | None) -> str:
    """A lateness figure, or n/a when the daemon left no summary."""
    return "n/a" if value is None else f"{value:.3f} ms"


def _print(r: dict[str, Any], out: Any) -> None:
    f = r["files"]
    lines = [
        f"soak: {r['minutes']:g} min, seed {r['seed']}, exit status {r['exit_status']}",
        f"  ticks            {r['ticks']}, missed {r['missed_ticks']}, late {r['late_ticks']}, "
        f"overruns {r['overruns']}",
        f"  missed ticks     {r['stalls']['missed_own']} the daemon's own, "
        f"{r['stalls']['missed_in_machine_stalls']} in machine-wide stalls (every CPU's "
        f"witness silent: {r['stalls']['machine_stalls']} stalls, longest "
        f"{r['stalls']['machine_stall_longest_ms']} ms), "
        f"{r['stalls']['missed_in_one_cpu_stalls']} in one-CPU stalls, "
        f"{r['stalls']['missed_unseen']} in records a disk-full window lost (witnesses "
        f"{', '.join(r['stalls']['witness_policies'])})",
        f"  lateness         p50 {_ms(r['lateness_p50_ms'])}, p99 {_ms(r['lateness_p99_ms'])}, "
        f"max {_ms(r['lateness_max_ms'])}",
        f"  CPU              {r['cpu_percent']:.1f} % of one core",
        f"  RSS              {r['rss_mib_at_ready']:.1f} MiB at READY, "
        f"{r['rss_mib_after_1_min']:.1f} after 1 min, {r['rss_mib_at_end']:.1f} at end "
        f"(max {r['rss_mib_max']:.1f}); growth {r['rss_growth_mib']:+.2f} MiB after warm-up "
        f"(target <= {r['rss_growth_target_mib']:g}), {r['rss_growth_from_ready_mib']:+.2f} "
        "from READY",
        f"  watchdog         {r['watchdog_pings']} pings, longest gap {r['watchdog_max_gap_s']} s",
        f"  faults injected  {r['sensor_faults_injected']} sensor {r['sensor_faults_by_kind']}, "
        f"{len(r['disk_full_windows_s'])} disk-full windows {r['disk_full_windows_s']}",
        f"  faults reported  {r['faults_detected']} (sensor {r['sensor_faults_reported']}, "
        f"change events {r['change_events']}, write errors {r['write_errors']}); "
        f"/diagnostics by source {f['diagnostics_by_source']}",
        f"  files            {f['files']} ({f['complete']} complete, {f['cut_short']} cut short "
        f"by a disk-full window, {f['empty']} empty), {f['messages']} messages, "
        f"{f['bytes'] / 1e6:.1f} MB",
        f"  integrity        slots 0..{f['last_slot']}: {r['ticks_unaccounted']} unaccounted, "
        f"{r['ticks_unaccounted_outside_disk_full_windows']} of them outside the disk-full "
        f"windows; unreadable {f['unreadable']}, summary mismatches "
        f"{f['summary_count_mismatch']}; messages lost {r['messages_dropped_or_lost']}",
        f"  tracebacks       {r['tracebacks_on_stderr']}",
        f"  verdict          integrity {'OK' if r['integrity_ok'] else 'FAILED'}, memory "
        + ("OK" if r["rss_growth_mib"] <= r["rss_growth_target_mib"] else "OVER TARGET"),
    ]
    trace = r.get("tracemalloc")
    if trace:
        lines.append(
            f"  tracemalloc      snapshots {trace['from_snapshot']}..{trace['to_snapshot']} "
            f"({trace['from_t_s']}-{trace['to_t_s']} s): RSS {trace['rss_growth_mib']:+.3f} MiB, "
            f"traced {trace['traced_growth_mib']:+.3f} MiB, malloc in use "
            f"{trace['malloc_in_use_growth_mib']}, free held {trace['malloc_free_held_growth_mib']}"
            f", mmapped {trace['malloc_mmapped_growth_mib']} MiB"
        )
        for st in trace["top"][:8]:
            own = [f for f in st["frames"][2:] if "/site-packages/" not in f][:2]
            lines.append(
                f"    {st['kib']:+9.1f} KiB {st['count_diff']:+7d} blocks  "
                + " <- ".join(st["frames"][:2] + (["...", *own] if own else []))
            )
    print("\n".join(lines), file=out, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.soak",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--json", metavar="PATH", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", metavar="DIR", default=None, help="keep the MCAP files here")
    parser.add_argument("--no-disk-faults", action="store_true", help="sensor faults only")
    parser.add_argument(
        "--tracemalloc",
        metavar="DIR",
        default=None,
        help="run the daemon under tracemalloc, a snapshot a minute into DIR (bench.memtrace)",
    )
    parser.add_argument(
        "--trace-frames",
        type=int,
        default=10,
        metavar="N",
        help="with --tracemalloc: frames per traceback (0: RSS and heap figures only)",
    )
    args = parser.parse_args(argv)
    result = run(
        args.minutes,
        seed=args.seed,
        keep=args.keep,
        disk_faults=not args.no_disk_faults,
        trace_dir=args.tracemalloc,
        trace_frames=args.trace_frames,
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result["integrity_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
