"""The audit subcommands of ``posd``: inspect, replay, export, plot.

:func:`register` adds them to :data:`services.cli.SUBCOMMANDS`. A user mistake (not an
MCAP file, an unknown topic, a bad config, an unwritable output) or a damaged log prints
one line, ``posd <command>: error: <message>`` naming the file and, for a damaged log,
the byte offset and what is wrong, and exits with status 2; never a traceback. A damaged
log (a chunk skipped, garbage where a record should be, payloads posd does not write) is
still read as far as it can be and the command's output written from the rest; a file
only cut short by a crash is no error (its output says it was not closed).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from services.audit.errors import AuditError
from services.audit.mcap_read import watching
from services.progress import wanted

_PROGRESS_HELP = "show the progress bar (rate, ETA) even when stderr is not a terminal"

EXIT_OK = 0
EXIT_FINDING = 1
EXIT_USAGE = 2


def _guarded(name: str, body: Callable[[argparse.Namespace], int]) -> Callable[..., int]:
    def run(args: argparse.Namespace) -> int:
        with watching() as logs:
            try:
                code, error = body(args), ""
            except AuditError as exc:
                code, error = EXIT_USAGE, str(exc) or type(exc).__name__
            except BrokenPipeError:  # e.g. `posd inspect LOG | head`
                return EXIT_OK
            except (KeyboardInterrupt, MemoryError):
                raise
            except Exception as exc:  # a bug or a file no check foresaw: still one line
                where = f"{logs[-1].path}: byte {logs[-1].at}: " if logs else ""
                code, error = EXIT_USAGE, f"{where}unexpected {type(exc).__name__}: {exc}"
                error = " ".join(error.split())
        for log in logs:  # a damaged log is the error (and the cause of any other)
            damage = log.report.damage
            if damage:
                more = f" (and {len(damage) - 1} more problems)" if len(damage) > 1 else ""
                code, error = EXIT_USAGE, f"{log.path}: {damage[0]}{more}"
                break
        for line in error.splitlines():
            print(f"posd {name}: error: {line}", file=sys.stderr)
        return code

    return run


def _add_inspect(sub: Any) -> None:
    p = sub.add_parser(
        "inspect",
        help="summarise an MCAP log (topics, rates, gaps, timing, events, estimates)",
        description="Topics with message counts, rates and gaps, time span, missed ticks and "
        "lateness percentiles (/daq/timing), change-detection and fault events "
        "(/diagnostics), distance travelled and the final estimated sensor errors "
        "(/estimate/state). Also reads a file cut short by a crash, and any MCAP (topics, "
        "counts, schemas, encodings).",
    )
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")


def _cmd_inspect(args: argparse.Namespace) -> int:
    import json

    from services.audit.inspect import inspect_log

    report = inspect_log(args.log)
    print(json.dumps(report.to_dict(), indent=2) if args.json else report.text())
    return EXIT_OK


def _add_replay(sub: Any) -> None:
    p = sub.add_parser(
        "replay",
        help="re-run the prefilters and the filter from a log's raw topics",
        description="Rebuild every tick from the /raw/* topics only and run the prefilters "
        "and the filter again. With the recorded config (the log's metadata) the estimates "
        "must be bit-identical to the recorded /estimate/state (exit 1 if not); with "
        "--config FILE a new MCAP is written and the differences are printed.",
    )
    p.add_argument("log", metavar="LOG.mcap")
    more = "the files a rotation continued LOG in, in order (replayed as one run)"
    p.add_argument("continued", nargs="*", metavar="NEXT.mcap", help=more)
    p.add_argument("--config", metavar="FILE", help="replay with this config instead")
    out = "write the replayed log here (default with --config: LOG-replay.mcap)"
    p.add_argument("--out", metavar="NEW.mcap", help=out)
    p.add_argument("--progress", action="store_true", help=_PROGRESS_HELP)
    p.add_argument("--json", metavar="PATH", help="also write the comparison as JSON")


def _cmd_replay(args: argparse.Namespace) -> int:
    from services.audit.export import write_json
    from services.audit.replay import replay_log

    result = replay_log(
        args.log,
        config_path=args.config,
        out=args.out,
        progress=wanted(args.progress),
        continued=args.continued,
    )
    print(result.text())
    if args.json:
        write_json(args.json, result.to_dict())
    return EXIT_OK if result.ok else EXIT_FINDING


def _add_export(sub: Any) -> None:
    p = sub.add_parser(
        "export",
        help="export topics as CSV, or trajectories as TUM files",
        description="csv: one file per topic (header row with units). tum: 'timestamp tx ty "
        "tz qx qy qz qw' per line for /estimate/pose, each /baseline/*/pose and /truth/pose. "
        "Only topics of JSON messages.",
    )
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--format", choices=("csv", "tum"), required=True)
    only = "only this topic (repeatable; default: all, or all pose topics for tum)"
    p.add_argument("--topic", action="append", metavar="TOPIC", help=only)
    p.add_argument("--out", metavar="DIR", required=True, help="output directory")
    p.add_argument("--progress", action="store_true", help=_PROGRESS_HELP)


def _cmd_export(args: argparse.Namespace) -> int:
    from services.audit.export import export_log

    for path, rows in export_log(
        args.log,
        fmt=args.format,
        topics=args.topic,
        out_dir=args.out,
        progress=wanted(args.progress),
    ):
        print(f"{path}  ({rows} rows)")
    return EXIT_OK


def _add_plot(sub: Any) -> None:
    p = sub.add_parser(
        "plot",
        help="plot trajectory, heading, biases (3-sigma) and innovations to a PNG",
        description="The trajectory (estimate, baselines, truth when present) with the "
        "change-detection events marked; below it the heading, the estimated biases with "
        "their 3-sigma band, and the innovations over time. Needs matplotlib "
        "(pip install 'posd[plot]').",
    )
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--out", metavar="FILE.png", required=True)
    p.add_argument("--progress", action="store_true", help=_PROGRESS_HELP)


def _cmd_plot(args: argparse.Namespace) -> int:
    from services.audit.plot import plot_log

    print(plot_log(args.log, args.out, progress=wanted(args.progress)))
    return EXIT_OK


def register(subcommands: dict[str, Any]) -> None:
    """Add the audit commands to ``services.cli.SUBCOMMANDS``."""
    for name, add, cmd in (
        ("inspect", _add_inspect, _cmd_inspect),
        ("replay", _add_replay, _cmd_replay),
        ("export", _add_export, _cmd_export),
        ("plot", _add_plot, _cmd_plot),
    ):
        subcommands[name] = (add, _guarded(name, cmd))
