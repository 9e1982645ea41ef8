"""Benchmark of the acquisition daemon on the virtual backend.

    python -m bench.daemon --seconds 60 --json PATH [--config FILE]
        [--live-client none|reading|stalled|off|all] [--repeats N]

Runs the real daemon (:class:`services.daemon.Daemon`, same code as ``posd run``) in this
process for ``--seconds`` of real time and reports what it measured:

- tick lateness p50 / p99 / max (ms): wake-up time minus the deadline of the first slot
  that was due (so a stall that skipped slots counts in full), from the daemon's own
  constant-memory histogram (10 us bins);
- missed ticks (slots skipped) and late ticks (> ``daq.late_tolerance_ms``), overruns;
- CPU % of one core: process CPU time (all threads: sampling loop, HAL worker, MCAP
  writer) over wall time;
- MCAP bytes per second of run;
- the foxglove-sdk's own threads' CPU (the live view's sending; ``live_sdk_cpu_percent``);
- the per-tick cost split from ``/daq/timing`` (HAL read and pipeline, medians).

Targets: lateness p99 <= 2 ms, max <= 10 ms, no missed tick in a 10-minute run (issue 4);
CPU <= 4 % of one core and the MCAP writer thread <= 60 us of CPU per tick (issue 14).

``--live-client``: the live view (``[live]``, on a free port) with no client (``none``,
the default), a Foxglove WebSocket client in another process that subscribes to every
channel and reads everything (``reading``: also its first message's latency after
subscribing) or stops reading after subscribing (``stalled``), or the live view off
(``off``); ``all`` runs none, reading and stalled one after the other and compares them:
with a client, 0 missed ticks and at most +1.5 points of CPU (issue 15). The CPU is the
daemon process's (the client's own is not counted). ``--repeats N`` (with ``all``) runs N
rounds of none, reading and stalled, interleaved so that the machine's load drifts over
all three alike, and judges the medians: of the missed ticks, and of each round's CPU
points over that round's run without a client.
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

LIVE_MODES = ("none", "reading", "stalled", "off")
LIVE_CPU_POINTS_MAX = 1.5
"""issue 15: a live client may cost at most this many points of CPU % over none"""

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


def _thread_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) of each thread of this process, by ``tid:name``."""
    ticks = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            name = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
            fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended
            continue
        out[f"{tid}:{name}"] = (int(fields[11]) + int(fields[12])) / ticks
    return out


def _sdk_cpu_percent(before: dict[str, float], after: dict[str, float], wall: float) -> float:
    """The foxglove-sdk's own threads (its tokio runtime: ``tokio-rt-worker``) over a run,
    % of one core: the live view's sending, beside the MCAP writer thread's publishing."""
    used = sum(
        cpu - before.get(key, 0.0) for key, cpu in after.items() if key.endswith(":tokio-rt-worker")
    )
    return 100.0 * used / wall if wall > 0 else 0.0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _client_main(mode: str, port: int, report: str) -> int:
    """The live client process (``--serve-client``): connect, subscribe to every channel
    advertised within 1 s, then read everything (``reading``) or nothing (``stalled``)
    until the daemon closes the connection; writes what it got to ``report`` (JSON)."""
    import asyncio
    import socket

    import websockets
    from websockets.typing import Subprotocol

    stats: dict[str, Any] = {"mode": mode, "messages": 0, "bytes": 0, "channels": 0}

    async def session() -> None:
        deadline = time.monotonic() + 60.0
        while True:
            try:
                ws = await websockets.connect(
                    f"ws://127.0.0.1:{port}",
                    subprotocols=[Subprotocol("foxglove.sdk.v1")],
                    max_size=None,
                )
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.05)
        channels: dict[int, str] = {}
        until = time.monotonic() + 1.0
        while time.monotonic() < until:
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.01, until - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    channels.update({c["id"]: c["topic"] for c in msg["channels"]})
        subs = [{"id": k, "channelId": cid} for k, cid in enumerate(channels)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        subscribed = time.monotonic()
        stats["channels"] = len(subs)
        if mode == "stalled":
            sock = ws.transport.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            ws.transport.pause_reading()
        try:
            async for frame in ws:
                if isinstance(frame, bytes) and frame[:1] == b"\x01":
                    if not stats["messages"]:
                        stats["first_message_s"] = time.monotonic() - subscribed
                    stats["messages"] += 1
                    stats["bytes"] += len(frame)
        except websockets.ConnectionClosed:
            pass

    asyncio.run(session())
    Path(report).write_text(json.dumps(stats))
    return 0


def run(
    seconds: float,
    config: str | None,
    out_dir: str,
    realtime_priority: int | None = None,
    live_client: str = "none",
) -> dict[str, Any]:
    import subprocess

    from services.config import load_config
    from services.daemon import Daemon
    from services.sd_notify import Notifier

    cli: dict[str, Any] = {"daq.duration_s": seconds, "mcap.out_dir": out_dir}
    if realtime_priority is not None:
        cli["daq.realtime_priority"] = realtime_priority
    port = _free_port()
    cli["live.port"] = port
    cli["live.enabled"] = live_client != "off"
    cfg = load_config(config, cli=cli)
    client = None
    report = Path(out_dir) / f"live-client-{live_client}.json"
    if live_client in ("reading", "stalled"):
        client = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "bench.daemon",
                "--serve-client",
                live_client,
                *("--port", str(port)),
                *("--json", str(report)),
            ]
        )
    load_start = os.getloadavg()
    daemon = Daemon(cfg, config_source=config or "", notifier=Notifier({}))
    threads0 = _thread_cpu_s()
    wall0 = time.monotonic()
    summary = daemon.run()
    wall = time.monotonic() - wall0
    sdk_cpu_percent = _sdk_cpu_percent(threads0, _thread_cpu_s(), wall)
    client_stats: dict[str, Any] = {}
    if client is not None:
        try:
            client.wait(30)
            client_stats = json.loads(report.read_text())
        except (subprocess.TimeoutExpired, OSError, ValueError):
            client.kill()
            client.wait()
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
        "live_sdk_cpu_percent": sdk_cpu_percent,
        "end_point_error_m": summary.end_point_error_m,
        "loadavg_start": load_start,
        "loadavg_end": os.getloadavg(),
        "cpus": os.cpu_count(),
        "live_client": live_client,
        "live_url": summary.live_url,
        "live_clients": summary.live_clients,
        "live_lag_reports": summary.live_lag_reports,
        "live_client_messages": client_stats.get("messages"),
        "live_client_channels": client_stats.get("channels"),
        "live_first_message_s": client_stats.get("first_message_s"),
    }
    result.update(_timing_medians(summary.files))
    result["targets"] = TARGETS
    result["meets"] = {key: result[key] <= target for key, target in TARGETS.items()}
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.daemon",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--config", default=None, help="config (default: built-in virtual)")
    parser.add_argument("--json", metavar="PATH", default=None)
    parser.add_argument("--keep", metavar="DIR", default=None, help="keep the MCAP files here")
    parser.add_argument(
        "--live-client",
        choices=(*LIVE_MODES, "all"),
        default="none",
        help="the live view with no client (none), a client reading everything (reading), "
        "a client that stopped reading (stalled), the live view off (off), or none, "
        "reading and stalled in turn (all)",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=1,
        metavar="N",
        help="with --live-client all: N interleaved rounds, judged on their medians",
    )
    parser.add_argument("--serve-client", choices=("reading", "stalled"), help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument(
        "--realtime-priority",
        type=int,
        default=None,
        metavar="N",
        help="run the daemon under SCHED_FIFO priority N (needs CAP_SYS_NICE)",
    )
    args = parser.parse_args(argv)
    if args.serve_client:
        return _client_main(args.serve_client, args.port, args.json)
    modes = ["none", "reading", "stalled"] if args.live_client == "all" else [args.live_client]
    if args.repeats < 1 or (args.repeats > 1 and len(modes) == 1):
        parser.error("--repeats N: N >= 1, and more than 1 only with --live-client all")
    rounds: list[dict[str, dict[str, Any]]] = []
    for k in range(args.repeats):
        runs: dict[str, dict[str, Any]] = {}
        for mode in modes:
            with tempfile.TemporaryDirectory(prefix="posd-bench-") as tmp:
                runs[mode] = run(
                    args.seconds, args.config, args.keep or tmp, args.realtime_priority, mode
                )
            if len(modes) > 1:
                print(f"round {k + 1}/{args.repeats}: " + _report(runs[mode]) + "\n")
        rounds.append(runs)
    runs = rounds[-1]
    result = dict(rounds[0][modes[0]])
    if len(modes) > 1:
        # the medians over the rounds: missed ticks, CPU, and each round's CPU points
        # over its own run without a client (the load drifts between rounds)
        points = {
            m: statistics.median(r[m]["cpu_percent"] - r["none"]["cpu_percent"] for r in rounds)
            for m in modes
        }
        runs = {
            m: {
                **rounds[0][m],
                "missed": statistics.median(r[m]["missed"] for r in rounds),
                "cpu_percent": statistics.median(r[m]["cpu_percent"] for r in rounds),
                "writer_cpu_us_per_tick": statistics.median(
                    r[m]["writer_cpu_us_per_tick"] for r in rounds
                ),
                "live_lag_reports": statistics.median(r[m]["live_lag_reports"] for r in rounds),
                "live_sdk_cpu_percent": statistics.median(
                    r[m]["live_sdk_cpu_percent"] for r in rounds
                ),
            }
            for m in modes
        }
        result["live_runs"] = runs
        result["live_rounds"] = rounds
        result["live_cpu_points"] = points
        result["live_cpu_points_rounds"] = {
            m: [r[m]["cpu_percent"] - r["none"]["cpu_percent"] for r in rounds] for m in modes
        }
        result["live_meets"] = {
            m: runs[m]["missed"] == 0 and points[m] <= LIVE_CPU_POINTS_MAX
            for m in modes
            if m != "none"
        }
        print(
            "bench.daemon live view: "
            + (f"medians of {args.repeats} rounds: " if args.repeats > 1 else "")
            + "; ".join(
                f"{m}: missed {r['missed']:g}, CPU {r['cpu_percent']:.2f} % "
                f"({result['live_cpu_points'][m]:+.2f} points; MCAP writer thread, which "
                f"publishes, {r['writer_cpu_us_per_tick']:.0f} us per tick; foxglove-sdk "
                f"threads {r['live_sdk_cpu_percent']:.2f} %)"
                + (
                    f", first message {1e3 * r['live_first_message_s']:.0f} ms"
                    if r.get("live_first_message_s") is not None
                    else ""
                )
                + (f", lag reports {r['live_lag_reports']}" if m == "stalled" else "")
                for m, r in runs.items()
            )
            + f" (target with a client: 0 missed, <= +{LIVE_CPU_POINTS_MAX} points): "
            + ", ".join(f"{m} {'yes' if v else 'NO'}" for m, v in result["live_meets"].items())
        )
    else:
        print(_report(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def _report(result: dict[str, Any]) -> str:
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
        f"  live view {result['live_client']}"
        + (f" client at {result['live_url']}" if result["live_url"] else " (off)")
        + (
            f": got {result['live_client_messages']} messages on "
            f"{result['live_client_channels']} channels"
            if result["live_client_messages"] is not None
            else ""
        )
        + (
            f", first {1e3 * result['live_first_message_s']:.1f} ms after subscribing"
            if result["live_first_message_s"] is not None
            else ""
        )
        + f", lagging-client reports {result['live_lag_reports']}",
        f"  live CPU  foxglove-sdk threads {result['live_sdk_cpu_percent']:.2f} % of one core",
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
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
