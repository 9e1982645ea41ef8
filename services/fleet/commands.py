"""``posd fleet scan``, ``posd fleet report`` and ``posd fleet simulate`` (:func:`register`
adds ``fleet`` to :data:`services.cli.SUBCOMMANDS`). A user mistake (an input that names
no file, a bad ``--config``, an unreachable scheduler, an unreadable table, an unwritable
output) is one line, ``posd fleet <command>: error: <message>``, exit status 2; a bad log
is a row of the table, not an error. Ctrl-C during a scan writes what was done to the
table (exit 130)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from services.fleet.errors import FleetError

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def _whole_number(minimum: int) -> Callable[[str], int]:
    """An argparse type: a whole number of at least ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected at least {minimum}, got {text!r}")
        return value

    return parse


_positive_int = _whole_number(1)
_non_negative_int = _whole_number(0)


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability, got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected 0 < alpha < 1, got {text!r}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not 0.0 < value < 86_400.0:
        raise argparse.ArgumentTypeError(f"expected 0 < seconds < 86400, got {text!r}")
    return value


def _date(text: str) -> Any:
    from services.fleet.simulate import parse_date

    try:
        return parse_date(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a date YYYY-MM-DD, got {text!r}") from None


def _add_fleet(sub: Any) -> None:
    p = sub.add_parser(
        "fleet",
        help="audit every robot's logs at once on Dask (scan to Parquet, drift report)",
        description="Fleet audit on Dask distributed (needs pip install 'posd[fleet]').",
    )
    fleet = p.add_subparsers(dest="fleet_command", metavar="COMMAND", required=True)
    s = fleet.add_parser(
        "scan",
        help="one Parquet row per log (a file or one run's rotated files)",
        description="Inspect every log (and with --config replay it with that config) as "
        "Dask tasks, one per log, into one Parquet table: robot, start, duration, distance, "
        "ticks, lateness, faults and change events by cause, the final sensor-error "
        "estimates with their 1 sigma, file integrity, and the replay's differences. A bad "
        "log is a row with its error. Without --scheduler: an embedded LocalCluster.",
    )
    s.add_argument("inputs", nargs="+", metavar="DIR|GLOB|FILE")
    s.add_argument("--out", metavar="TABLE.parquet", required=True)
    s.add_argument("--config", metavar="FILE", help="also replay every log with this config")
    s.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler (e.g. tcp://host:8786)")
    s.add_argument(
        "--workers",
        metavar="N",
        type=_positive_int,
        help="worker processes of the embedded cluster (default: the CPUs available)",
    )
    s.add_argument(
        "--resume", action="store_true", help="skip the logs already in the table (or its parts)"
    )
    s.add_argument(
        "--progress",
        action="store_true",
        help="show the progress line even when stderr is not a terminal",
    )
    r = fleet.add_parser(
        "report",
        help="sensor-error estimates over time per robot (PNG) and the drifting robots",
        description="Per robot a PNG of wheel scales, track correction and gyro bias over "
        "time with their 1 sigma; drift.csv with a weighted least-squares trend test per "
        "robot and parameter; the flagged drifts (per day) on stdout.",
    )
    r.add_argument("table", metavar="TABLE.parquet")
    r.add_argument("--out", metavar="DIR", required=True)
    r.add_argument(
        "--alpha",
        type=_probability,
        default=None,
        help="family-wise significance of the drift table (default 0.01, Bonferroni)",
    )
    m = fleet.add_parser(
        "simulate",
        help="write N virtual robots x D days of logs with a known answer (and wear)",
        description="Run the virtual robot offline once a day per robot, each robot with its "
        "own tyre radii, track and gyro bias (drawn from stated tolerances with --seed) and "
        "an optional wear; each log carries its robot's mcap.robot_id and starts on its "
        "day. Writes DIR/<robot>/<YYYY-MM-DD>/*.mcap and DIR/simulated-fleet.json (the "
        "true parameters and sensor errors of every log).",
    )
    m.add_argument("--robots", metavar="N", type=_positive_int, required=True)
    m.add_argument("--days", metavar="D", type=_positive_int, required=True)
    m.add_argument("--out", metavar="DIR", required=True, help="a new or empty directory")
    m.add_argument(
        "--wear",
        metavar="ROBOT:FIELD=VALUE[,...]",
        action="append",
        default=[],
        help="a robot's wear per day (repeatable), e.g. 'sim-01:right_tyre_mm_per_day=0.1'; "
        "fields: left_tyre_mm_per_day, right_tyre_mm_per_day, track_mm_per_day, "
        "gyro_bias_dps_per_day; ROBOT: its id or index",
    )
    m.add_argument(
        "--duration",
        metavar="S",
        type=_seconds,
        default=None,
        help="simulated seconds per log (default 20)",
    )
    m.add_argument("--seed", metavar="K", type=_non_negative_int, default=0)
    m.add_argument(
        "--start-date",
        metavar="YYYY-MM-DD",
        type=_date,
        default=None,
        help="the fleet's first day (default 2026-11-02); each log starts 08:00-16:00 UTC",
    )
    m.add_argument(
        "--scenario",
        metavar="NAME",
        default=None,
        help="a scenario of hal/virtual/scenarios.toml (default slalom_loop)",
    )
    m.add_argument(
        "--config", metavar="FILE", help="a virtual-robot config to start from (default built-in)"
    )
    m.add_argument(
        "--workers",
        metavar="N",
        type=_positive_int,
        default=1,
        help="run the logs as Dask tasks on an embedded cluster of N processes (default 1: "
        "one after the other in this process; the same runs either way)",
    )


def _scan(args: argparse.Namespace) -> int:
    from services.fleet.scan import scan

    result = scan(
        args.inputs,
        args.out,
        config=args.config,
        scheduler=args.scheduler,
        workers=args.workers,
        resume=args.resume,
        progress=args.progress or sys.stderr.isatty(),
    )
    print(result.text())
    return EXIT_INTERRUPTED if result.interrupted else EXIT_OK


def _report(args: argparse.Namespace) -> int:
    from services.fleet.report import ALPHA, report

    result = report(args.table, args.out, alpha=args.alpha if args.alpha is not None else ALPHA)
    print(result.text())
    return EXIT_OK


def _simulate(args: argparse.Namespace) -> int:
    from services.fleet import simulate as sim

    result = sim.simulate(
        args.out,
        robots=args.robots,
        days=args.days,
        wear=args.wear,
        duration_s=args.duration if args.duration is not None else sim.DURATION_S,
        seed=args.seed,
        start_date=args.start_date or sim.START_DATE,
        scenario=args.scenario or sim.SCENARIO,
        config=args.config,
        workers=args.workers,
        progress=(lambda line: print(line, file=sys.stderr)) if sys.stderr.isatty() else None,
    )
    print(result.text())
    return EXIT_OK


_COMMANDS = {"scan": _scan, "report": _report, "simulate": _simulate}


def _run(args: argparse.Namespace) -> int:
    name = f"fleet {args.fleet_command}"
    try:
        return _COMMANDS[args.fleet_command](args)
    except FleetError as exc:
        for line in str(exc).splitlines() or [type(exc).__name__]:
            print(f"posd {name}: error: {line}", file=sys.stderr)
        return EXIT_USAGE


def register(subcommands: dict[str, Any]) -> None:
    """Add ``fleet`` to ``services.cli.SUBCOMMANDS``."""
    subcommands["fleet"] = (_add_fleet, _run)
