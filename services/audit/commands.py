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
    live = p.add_argument_group(
        "live view",
        "serve the replay on a Foxglove WebSocket server as posd run serves a run: the same "
        "topics, schemas and bytes, each tick when its time comes",
    )
    live.add_argument("--live", action="store_true", help="serve the replay live")
    live.add_argument(
        "--speed",
        metavar="FACTOR",
        type=_speed,
        help="with --live: log seconds per second (default 1: real time; 10: ten times "
        "faster; a factor beyond the replay's own rate runs it as fast as it goes)",
    )
    live.add_argument(
        "--live-host",
        metavar="ADDRESS",
        help="with --live: an IP address or 'localhost' (default 127.0.0.1; not the "
        "recorded [live] table, which is the robot's)",
    )
    live.add_argument(
        "--live-port", metavar="PORT", type=int, help="with --live: TCP port (default 8765; 0: any)"
    )
    live.add_argument(
        "--wait-for-client",
        action="store_true",
        help="with --live: start the replay once a client has subscribed to a topic",
    )


def _speed(text: str) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a factor > 0, got {text!r}")
    return value


def _live_options(args: argparse.Namespace) -> Any:
    """``--live`` and its flags as :class:`services.audit.replay.LiveOptions` (None
    without ``--live``; a live flag without it is a mistake)."""
    from pydantic import ValidationError

    from services.audit.replay import LiveOptions
    from services.config import LiveConfig

    flags = {
        "--speed": args.speed,
        "--live-host": args.live_host,
        "--live-port": args.live_port,
        "--wait-for-client": args.wait_for_client or None,
    }
    if not args.live:
        given = [name for name, value in flags.items() if value is not None]
        if given:
            raise AuditError(f"{given[0]} needs --live")
        return None
    defaults = LiveConfig()
    host = defaults.host if args.live_host is None else args.live_host
    port = defaults.port if args.live_port is None else args.live_port
    try:
        checked = LiveConfig(host=host, port=port)
    except ValidationError as exc:
        error = exc.errors()[0]
        flag = "--live-host" if error["loc"] and error["loc"][0] == "host" else "--live-port"
        value = host if flag == "--live-host" else port
        why = str(error["msg"]).removeprefix("Value error, ")
        raise AuditError(f"{flag} {value}: {why}") from None
    return LiveOptions(
        host=checked.host,
        port=checked.port,
        speed=1.0 if args.speed is None else args.speed,
        wait_for_client=args.wait_for_client,
        backlog_messages=checked.backlog_messages,
    )


def _cmd_replay(args: argparse.Namespace) -> int:
    from services.audit.export import write_json
    from services.audit.replay import replay_log

    result = replay_log(
        args.log,
        config_path=args.config,
        out=args.out,
        progress=wanted(args.progress),
        continued=args.continued,
        live=_live_options(args),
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
