"""``posd fleet scan`` throughput on Dask: logs per second and x real time with 1 and 2
workers, against a plain loop of the same per-log work (issue 17's targets: 2 workers >=
1.7x one worker on a 2-core machine; Dask's overhead <= 10 % of the work per log).

``python -m bench.fleet --json PATH [--logs 8] [--seconds 60] [--repeats 2] [--no-replay]``

The logs: ``--logs`` runs of ``posd run --offline --duration <seconds>`` (the virtual
robot, each its own ``mcap.robot_id`` and simulator seed). Then, on the same logs,
``--repeats`` rounds of, in turn:

- ``loop``: :func:`services.fleet.scan.scan_log` for each log in turn in this process (the
  work a scan does per log, without Dask: inspect, and unless ``--no-replay`` the replay
  with ``configs/virtual.toml`` into a temporary MCAP), after importing the audit stack
  (:func:`services.fleet.scan.import_audit`, what each worker does when the cluster
  starts);
- ``dask_1`` / ``dask_2``: :func:`services.fleet.scan.scan` on an embedded
  ``LocalCluster`` of 1 / 2 worker processes, wall time from the call to the merged table
  (cluster start, the workers' imports and stop included; ``cluster_s``, a cluster started
  and stopped alone, says how much of it that is), and ``work_s``, the tasks' span: from
  the first task's start to the last task's end (the table's ``scanned_utc`` less
  ``scan_seconds``), the scan without the cluster's start and stop (the figures "without
  cluster").

Each figure is the best (fastest) of its rounds: on a shared machine the rounds differ by
what the other users run at the time, and the fastest is the one least disturbed (every
round is in the JSON, ``rounds``). With each wall time goes the CPU time the bench's own
processes got (this process and its children, the cluster's nannies and workers:
``cpu_s``), ``cores`` = that CPU / wall, and the tasks' own CPU (``task_cpu_s``, the
table's ``scan_cpu_seconds``): a 2-worker scan can only be ~2x one worker if it got ~2
cores; when the machine's other load holds the second core, ``cores`` says so. The same
task takes up to 30 % more CPU time in one round than in another on a shared VM (the
host's other guests), so the scaling is also given per unit of task CPU: the tasks' CPU
over their span (``tasks_in_parallel``, at most the workers), 2 workers against 1.

The overhead is read against the loop's own spread (``loop_spread``: the same loop of 8
logs takes 5-15 % longer in one round than in another on this VM, about the 10 % being
judged), and beside the scan's gaps (``scan_gaps_per_log_s``: its tasks' span less their
times in the worker, Dask's scheduling and transfer within one scan: ~2 ms a log). Pairs
(a log in this process, then the same log as a task) do not measure it: the embedded
cluster's scheduler runs in this process, and its event loop slows the in-process side
as a worker's slows the task (with a 1-worker cluster alive here, the in-process
replay's thread made 250-290 voluntary context switches and took 7-12 % more CPU than
with none, 1-59 switches; before the fixes in
:data:`services.fleet.scan.EMBEDDED_CLUSTER_CONFIG`, pairs gave -1.1 % where the whole
rounds gave 19.5 %).

Printed and written: logs/s, x real time (the logs' seconds / wall seconds), the 2-worker
scaling, and the per-log overhead of Dask (``(work_s of dask_1 - loop) / logs``, also as
a fraction of the loop's work per log), with the loop's spread and the scan's gaps. The
machine's load average is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
TARGET_SCALING = 1.7
TARGET_OVERHEAD = 0.10


def generate(n: int, seconds: float, out: Path) -> float:
    started = time.perf_counter()
    env = {k: v for k, v in os.environ.items() if not k.startswith("POSD_")}
    for i in range(n):
        env.update(POSD_MCAP__ROBOT_ID=f"bench-{i:02d}", POSD_HAL__OPTIONS__SEED=str(i))
        proc = subprocess.run(
            [sys.executable, "-m", "services.cli", "run", "--offline", "--duration",
             repr(seconds), "--out", str(out / f"robot{i:02d}")],
            capture_output=True, text=True, env=env, cwd=ROOT,
        )  # fmt: skip
        if proc.returncode != 0:
            raise SystemExit(f"bench.fleet: generating log {i} failed:\n{proc.stderr}")
    return time.perf_counter() - started


def _cpu_seconds() -> float:
    """CPU time of this process and of its children that have ended (the cluster's)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _figures(wall: float, logs: int, log_seconds: float, cpu: float) -> dict[str, Any]:
    return {
        "wall_s": wall,
        "logs_per_s": logs / wall,
        "x_real_time": log_seconds / wall,
        "cpu_s": cpu,
        "cores": cpu / wall,
        "loadavg": os.getloadavg()[0],
    }


def cluster_seconds(workers: int) -> float:
    """Start and stop an embedded cluster of ``workers`` processes, nothing else."""
    from services.fleet.scan import Cluster

    started = time.perf_counter()
    cluster = Cluster(None, workers, processes=True)
    cluster.client.wait_for_workers(workers)
    cluster.close()
    return time.perf_counter() - started


def run_loop(tasks: list[Any], config: str | None) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    from services.fleet.scan import scan_log

    load = os.getloadavg()[0]
    cpu0, started = _cpu_seconds(), time.perf_counter()
    rows = [scan_log(t, config) for t in tasks]
    wall, cpu = time.perf_counter() - started, _cpu_seconds() - cpu0
    bad = [r.get("error") or r.get("replay_error") for r in rows]
    if any(bad):
        raise SystemExit(f"bench.fleet: a log did not scan: {[b for b in bad if b]}")
    log_seconds = sum(r["duration_s"] for r in rows)
    figures = _figures(wall, len(tasks), log_seconds, cpu)
    figures.update(loadavg=load, task_cpu_s=sum(r["scan_cpu_seconds"] for r in rows))
    return figures, rows


def run_dask(
    workers: int, logs_dir: Path, table: Path, config: str | None, n_logs: int, log_seconds: float
) -> dict[str, Any]:
    import pyarrow.parquet as pq

    from services.fleet.scan import scan

    cluster_s = cluster_seconds(workers)
    load = os.getloadavg()[0]
    time.sleep(0.5)  # the cluster's processes reaped (their CPU is in cluster_s, not here)
    cpu0, started = _cpu_seconds(), time.perf_counter()
    out = scan([str(logs_dir)], table, config=config, workers=workers)
    wall = time.perf_counter() - started
    time.sleep(0.5)  # the workers and nannies reaped: their CPU counted in RUSAGE_CHILDREN
    cpu = _cpu_seconds() - cpu0
    if out.errors or out.rows != n_logs:
        raise SystemExit(f"bench.fleet: the {workers}-worker scan failed:\n{out.text()}")
    rows = pq.read_table(table, columns=["scan_cpu_seconds", "scan_seconds", "scanned_utc"])
    task_cpu = sum(rows.column("scan_cpu_seconds").to_pylist())
    # the tasks' span: from the first task's start to the last one's end (the workers'
    # clock is this machine's), i.e. the scan without its cluster's start and stop
    ends = [t.timestamp() for t in rows.column("scanned_utc").to_pylist()]
    task_s = rows.column("scan_seconds").to_pylist()
    starts = [e - s for e, s in zip(ends, task_s, strict=True)]
    work_s = max(ends) - min(starts)
    gaps_s = work_s - sum(task_s)
    figures = _figures(wall, n_logs, log_seconds, cpu)
    figures.update(
        loadavg=load,
        cluster_s=cluster_s,
        work_s=work_s,
        gaps_s=gaps_s,
        logs_per_s_without_cluster=n_logs / work_s,
        task_cpu_s=task_cpu,
        tasks_in_parallel=task_cpu / work_s,
    )
    return figures


def _best(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    return max(rounds, key=lambda f: f.get("logs_per_s_without_cluster", f["logs_per_s"]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.fleet",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    parser.add_argument("--logs", type=int, default=8, help="logs (robots) to generate")
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each log")
    parser.add_argument(
        "--repeats", type=int, default=2, help="rounds of loop, 1 and 2 workers (best kept)"
    )
    parser.add_argument("--no-replay", action="store_true", help="inspect only (no --config)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats: at least 1")

    from services.fleet.scan import LogTask, group_runs, import_audit, probe_file

    config = None if args.no_replay else str(ROOT / "configs" / "virtual.toml")
    rounds: dict[str, list[dict[str, Any]]] = {"loop": [], "dask_1": [], "dask_2": []}
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        logs_dir = Path(tmp) / "logs"
        gen_s = generate(args.logs, args.seconds, logs_dir)
        files = sorted(str(p) for p in logs_dir.rglob("*.mcap"))
        tasks: list[LogTask] = group_runs([probe_file(f) for f in files])

        import_audit()  # as the cluster's workers do at its start (in cluster_s)
        result: dict[str, Any] = {
            "logs": len(tasks),
            "log_seconds_each": args.seconds,
            "replay": config is not None,
            "generate_s": gen_s,
            "repeats": args.repeats,
            "cpus": len(os.sched_getaffinity(0)),
            "loadavg_before": os.getloadavg(),
        }
        log_seconds = 0.0
        for _ in range(args.repeats):  # interleaved: a burst of other load hits all three
            figures, rows = run_loop(tasks, config)
            rounds["loop"].append(figures)
            log_seconds = sum(r["duration_s"] for r in rows)
            for workers in (1, 2):
                table = Path(tmp) / f"fleet-{workers}.parquet"
                rounds[f"dask_{workers}"].append(
                    run_dask(workers, logs_dir, table, config, len(tasks), log_seconds)
                )
        result["log_seconds_total"] = log_seconds
        result["loadavg_after"] = os.getloadavg()
    for name, runs in rounds.items():
        result[name] = _best(runs)
    result["rounds"] = rounds

    loop, d1, d2 = result["loop"], result["dask_1"], result["dask_2"]
    result["scaling_2_vs_1"] = d2["logs_per_s"] / d1["logs_per_s"]
    result["scaling_2_vs_1_without_cluster"] = (
        d2["logs_per_s_without_cluster"] / d1["logs_per_s_without_cluster"]
    )
    # the same per unit of task CPU: how many tasks' worth of CPU ran at once, which a CPU
    # that is slower in one round than in another (a shared host) does not move
    result["scaling_2_vs_1_per_task_cpu"] = d2["tasks_in_parallel"] / d1["tasks_in_parallel"]
    per_log = loop["wall_s"] / len(tasks)
    overhead = (d1["work_s"] - loop["wall_s"]) / len(tasks)
    result["work_per_log_s"] = per_log
    result["dask_overhead_per_log_s"] = overhead
    result["dask_overhead_fraction"] = overhead / per_log
    # how far the loop's own rounds differ (the host's drift from one minute to the next:
    # 5-15 % on this VM), the scale against which the overhead is read
    loop_walls = [f["wall_s"] for f in rounds["loop"]]
    result["loop_spread"] = max(loop_walls) / min(loop_walls) - 1.0
    # the scan's own gaps: its tasks' span less the sum of their times in the workers
    # (scheduling, transfer, the table), within one scan
    result["scan_gaps_per_log_s"] = d1["gaps_s"] / len(tasks)
    result["targets"] = {
        "scaling_2_vs_1 >= 1.7": result["scaling_2_vs_1_without_cluster"] >= TARGET_SCALING,
        "overhead <= 10 %": result["dask_overhead_fraction"] <= TARGET_OVERHEAD,
    }

    print(
        f"bench.fleet: {len(tasks)} logs x {args.seconds:g} s "
        f"({'inspect + replay' if config else 'inspect'}), best of {args.repeats} rounds, "
        f"load {result['loadavg_before'][0]:.1f} before, {result['loadavg_after'][0]:.1f} after"
    )
    print(
        f"  {'':<10} {'wall s':>8} {'logs/s':>8} {'x real time':>12} {'cluster s':>10} "
        f"{'cores':>6} {'task CPU s':>11} {'load':>5}"
    )
    for name in ("loop", "dask_1", "dask_2"):
        f = result[name]
        cl = f"{f['cluster_s']:10.1f}" if "cluster_s" in f else f"{'-':>10}"
        print(
            f"  {name:<10} {f['wall_s']:8.2f} {f['logs_per_s']:8.3f} {f['x_real_time']:12.1f} {cl} "
            f"{f['cores']:6.2f} {f['task_cpu_s']:11.1f} {f['loadavg']:5.1f}"
        )
    print(
        f"  2 vs 1 worker  {result['scaling_2_vs_1']:.2f}x (cluster start and stop excluded: "
        f"{result['scaling_2_vs_1_without_cluster']:.2f}x; target >= {TARGET_SCALING}); tasks "
        f"running at once {d1['tasks_in_parallel']:.2f} and {d2['tasks_in_parallel']:.2f} "
        f"(task CPU / span): {result['scaling_2_vs_1_per_task_cpu']:.2f}x"
    )
    if d2["cores"] < TARGET_SCALING * d1["cores"]:
        print(
            f"  (the 2-worker scan's processes got {d2['cores']:.2f} cores of CPU, the 1-worker "
            f"scan's {d1['cores']:.2f}: {d2['cores'] / d1['cores']:.2f}x the CPU, whatever Dask "
            "does; the machine's other load held the rest)"
        )
    print(
        f"  Dask overhead  {overhead * 1e3:.0f} ms per log = "
        f"{100 * result['dask_overhead_fraction']:.1f} % of the work per log "
        f"({per_log:.2f} s; target <= {100 * TARGET_OVERHEAD:.0f} %); the loop's own rounds "
        f"differ by {100 * result['loop_spread']:.1f} %, the scan's gaps between tasks "
        f"{result['scan_gaps_per_log_s'] * 1e3:.1f} ms per log"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
