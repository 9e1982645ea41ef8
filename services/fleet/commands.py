"""``posd fleet scan`` and ``posd fleet report`` (:func:`register` adds ``fleet`` to
:data:`services.cli.SUBCOMMANDS`). A user mistake (an input that names no file, a bad
``--config``, an unreachable scheduler, an unreadable table, an unwritable output) is one
line, ``posd fleet <command>: error: <message>``, exit status 2; a bad log is a row of the
table, not an error. Ctrl-C during a scan writes what was done to the table (exit 130)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from services.fleet.errors import FleetError

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {text!r}")
    return value


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability, got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected 0 < alpha < 1, got {text!r}")
    return value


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


def _run(args: argparse.Namespace) -> int:
    name = f"fleet {args.fleet_command}"
    try:
        return _scan(args) if args.fleet_command == "scan" else _report(args)
    except FleetError as exc:
        for line in str(exc).splitlines() or [type(exc).__name__]:
            print(f"posd {name}: error: {line}", file=sys.stderr)
        return EXIT_USAGE


def register(subcommands: dict[str, Any]) -> None:
    """Add ``fleet`` to ``services.cli.SUBCOMMANDS``."""
    subcommands["fleet"] = (_add_fleet, _run)
