"""``posd fleet scan`` throughput on Dask: logs per second and x real time with 1 and 2
workers, against a plain loop of the same per-log work (issue 17's targets: 2 workers >=
1.7x one worker on a 2-core machine; Dask's overhead <= 10 % of the work per log).

``python -m bench.fleet --json PATH [--logs 8] [--seconds 60] [--no-replay]``

The logs: ``--logs`` runs of ``posd run --offline --duration <seconds>`` (the virtual
robot, each its own ``mcap.robot_id`` and simulator seed). Then, on the same logs:

- ``loop``: :func:`services.fleet.scan.scan_log` for each log in turn in this process (the
  work a scan does per log, without Dask: inspect, and unless ``--no-replay`` the replay
  with ``configs/virtual.toml`` into a temporary MCAP), after importing the audit stack
  (:func:`services.fleet.scan.import_audit`, what each worker does when the cluster
  starts);
- ``dask_1`` / ``dask_2``: :func:`services.fleet.scan.scan` on an embedded
  ``LocalCluster`` of 1 / 2 worker processes, wall time from the call to the merged table
  (cluster start, the workers' imports and stop included, reported apart as
  ``cluster_s``).

Printed and written: logs/s, x real time (the logs' seconds / wall seconds), the 2-worker
scaling, and the per-log overhead of Dask (``(dask_1 - cluster_s - loop) / logs``, also
as a fraction of the loop's work per log). The machine's load average is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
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


def _figures(wall: float, logs: int, log_seconds: float) -> dict[str, float]:
    return {
        "wall_s": wall,
        "logs_per_s": logs / wall,
        "x_real_time": log_seconds / wall,
    }


def cluster_seconds(workers: int) -> float:
    """Start and stop an embedded cluster of ``workers`` processes, nothing else."""
    from services.fleet.scan import Cluster

    started = time.perf_counter()
    cluster = Cluster(None, workers, processes=True)
    cluster.client.wait_for_workers(workers)
    cluster.close()
    return time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.fleet",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    parser.add_argument("--logs", type=int, default=8, help="logs (robots) to generate")
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each log")
    parser.add_argument("--no-replay", action="store_true", help="inspect only (no --config)")
    args = parser.parse_args(argv)

    from services.fleet.scan import (
        LogTask,
        group_runs,
        import_audit,
        probe_file,
        scan,
        scan_log,
    )

    config = None if args.no_replay else str(ROOT / "configs" / "virtual.toml")
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        logs_dir = Path(tmp) / "logs"
        gen_s = generate(args.logs, args.seconds, logs_dir)
        files = sorted(str(p) for p in logs_dir.rglob("*.mcap"))
        tasks: list[LogTask] = group_runs([probe_file(f) for f in files])

        import_audit()  # as the cluster's workers do at its start (in cluster_s)
        started = time.perf_counter()
        rows = [scan_log(t, config) for t in tasks]
        loop_s = time.perf_counter() - started
        bad = [r["error"] or r.get("replay_error") for r in rows if not r["ok"]]
        if bad or any(r.get("replay_error") for r in rows):
            raise SystemExit(f"bench.fleet: a log did not scan: {bad}")
        log_seconds = sum(r["duration_s"] for r in rows)

        result: dict[str, Any] = {
            "logs": len(tasks),
            "log_seconds_each": args.seconds,
            "log_seconds_total": log_seconds,
            "replay": config is not None,
            "generate_s": gen_s,
            "loadavg_before": os.getloadavg(),
            "loop": _figures(loop_s, len(tasks), log_seconds),
        }
        for workers in (1, 2):
            cluster_s = cluster_seconds(workers)
            table = Path(tmp) / f"fleet-{workers}.parquet"
            started = time.perf_counter()
            out = scan([str(logs_dir)], table, config=config, workers=workers)
            wall = time.perf_counter() - started
            if out.errors or out.rows != len(tasks):
                raise SystemExit(f"bench.fleet: the {workers}-worker scan failed:\n{out.text()}")
            figures = _figures(wall, len(tasks), log_seconds)
            figures["cluster_s"] = cluster_s
            figures["work_s"] = max(wall - cluster_s, 1e-9)
            figures["logs_per_s_without_cluster"] = len(tasks) / figures["work_s"]
            result[f"dask_{workers}"] = figures
        result["loadavg_after"] = os.getloadavg()

    d1, d2 = result["dask_1"], result["dask_2"]
    result["scaling_2_vs_1"] = d2["logs_per_s"] / d1["logs_per_s"]
    result["scaling_2_vs_1_without_cluster"] = (
        d2["logs_per_s_without_cluster"] / d1["logs_per_s_without_cluster"]
    )
    per_log = loop_s / len(tasks)
    overhead = (d1["work_s"] - loop_s) / len(tasks)
    result["work_per_log_s"] = per_log
    result["dask_overhead_per_log_s"] = overhead
    result["dask_overhead_fraction"] = overhead / per_log
    result["targets"] = {
        "scaling_2_vs_1 >= 1.7": result["scaling_2_vs_1_without_cluster"] >= TARGET_SCALING,
        "overhead <= 10 %": result["dask_overhead_fraction"] <= TARGET_OVERHEAD,
    }

    print(
        f"bench.fleet: {len(tasks)} logs x {args.seconds:g} s "
        f"({'inspect + replay' if config else 'inspect'}), load {result['loadavg_before'][0]:.1f}"
    )
    print(f"  {'':<10} {'wall s':>8} {'logs/s':>8} {'x real time':>12} {'cluster s':>10}")
    for name in ("loop", "dask_1", "dask_2"):
        f = result[name]
        cl = f"{f['cluster_s']:10.1f}" if "cluster_s" in f else f"{'-':>10}"
        print(
            f"  {name:<10} {f['wall_s']:8.2f} {f['logs_per_s']:8.3f} {f['x_real_time']:12.1f} {cl}"
        )
    print(
        f"  2 vs 1 worker  {result['scaling_2_vs_1']:.2f}x (cluster start and stop excluded: "
        f"{result['scaling_2_vs_1_without_cluster']:.2f}x; target >= {TARGET_SCALING})"
    )
    print(
        f"  Dask overhead  {overhead * 1e3:.0f} ms per log = "
        f"{100 * result['dask_overhead_fraction']:.1f} % of the work per log "
        f"({per_log:.2f} s; target <= {100 * TARGET_OVERHEAD:.0f} %)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
