# PYTHON_ARGCOMPLETE_OK  (argcomplete: the posd command completes in bash and zsh)
"""The ``posd`` command line.

    posd run [--config FILE] [--duration SECONDS] [--out DIR] [--json PATH] [--offline]
    posd check-config FILE

More subcommands (inspect, replay, export, plot, fleet) register in :data:`SUBCOMMANDS`: a name
mapped to ``(add_parser(subparsers), run(args) -> exit status)``; raise
:class:`UsageError` (or ``services.config.ConfigFileError``) for a user mistake.
User mistakes (a bad config, an unreadable file) print a one-line-per-problem error and
exit with status 2; they never print a traceback. Exit status 0 means a clean run.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from services.config import ConfigFileError, effective_document, load_config, to_toml

EXIT_OK = 0
EXIT_RUNTIME_ERROR = 1
EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, as a shell reports a command killed by it

Command = Callable[[argparse.Namespace], int]
SUBCOMMANDS: dict[str, tuple[Callable[[argparse._SubParsersAction], None], Command]] = {}  # type: ignore[type-arg]
"""name -> (add_parser(subparsers), run(args)); other modules add theirs here."""


class UsageError(Exception):
    """A user mistake; printed as ``posd: error: <message>`` with exit status 2."""


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a duration > 0 s, got {text!r}")
    return value


def _add_run(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "run",
        help="run the acquisition daemon",
        description="Sample the HAL at the configured rate, prefilter, fuse and log to MCAP. "
        "Without --config: the virtual robot on the paper's first scenario.",
    )
    p.add_argument("--config", metavar="FILE", help="TOML config (default: built-in virtual)")
    p.add_argument(
        "--duration",
        metavar="SECONDS",
        type=_positive_seconds,
        help="stop after this long (default: run until SIGTERM/SIGINT)",
    )
    p.add_argument("--out", metavar="DIR", help="directory for the MCAP files (mcap.out_dir)")
    p.add_argument("--json", metavar="PATH", help="also write the exit summary as JSON")
    p.add_argument(
        "--offline",
        action="store_const",
        const=True,
        default=None,
        help="ticks back to back without sleeping (virtual robot, lockstep log replay); "
        "needs --duration (simulated seconds)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log INFO messages to stderr")


def _check_json_path(text: str) -> None:
    """``--json PATH`` must be writable before the run starts (not found out after it):
    an existing file writable, or else its nearest existing directory writable (the
    missing directories are made at the end, as ``--out`` makes its own). Creates
    nothing."""
    path = Path(text)
    if path.is_dir():
        raise UsageError(f"--json {text}: is a directory, not a file")
    if path.exists():
        if not os.access(path, os.W_OK):
            raise UsageError(f"--json {text}: the file is not writable")
        return
    ancestor = path.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise UsageError(f"--json {text}: {str(ancestor)!r} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise UsageError(f"--json {text}: cannot create a file in {str(ancestor)!r}")


def _cmd_run(args: argparse.Namespace) -> int:
    config = load_config(
        args.config,
        cli={
            "daq.duration_s": args.duration,
            "mcap.out_dir": args.out,
            "daq.offline": args.offline,
        },
    )
    if args.json:
        _check_json_path(args.json)
    from services.daemon import STOPPED_BY_START_ERROR, Daemon

    daemon = Daemon(config, config_source=args.config or "")
    summary = daemon.run()
    print(summary.text(), flush=True)
    if args.json:
        try:
            json_path = Path(args.json)
            json_path.parent.mkdir(parents=True, exist_ok=True)
            json_path.write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
        except OSError as exc:
            raise UsageError(f"cannot write {args.json}: {exc.strerror or exc}") from None
    if summary.stopped_by == STOPPED_BY_START_ERROR:
        # the run stopped before the estimators could start: a user mistake (the
        # summary above, the MCAP file and the JSON are complete)
        raise UsageError(summary.stop_reason)
    return EXIT_OK


def _add_check(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "check-config",
        help="validate a config and print the effective one",
        description="Validate FILE (with POSD_* environment overrides applied) and print the "
        "effective config as TOML. Exit status 2 and one line per problem when invalid.",
    )
    p.add_argument("file", metavar="FILE")


def _cmd_check(args: argparse.Namespace) -> int:
    config = load_config(args.file)
    print(f"# effective config of {args.file} (defaults < file < POSD_* environment)")
    print(to_toml(effective_document(config)))
    return EXIT_OK


SUBCOMMANDS["run"] = (_add_run, _cmd_run)
SUBCOMMANDS["check-config"] = (_add_check, _cmd_check)

from services.audit.commands import register as _register_audit  # noqa: E402

_register_audit(SUBCOMMANDS)  # inspect, replay, export, plot (services/audit/)

from services.fleet.commands import register as _register_fleet  # noqa: E402

_register_fleet(SUBCOMMANDS)  # fleet scan, fleet report (services/fleet/)


_COMMAND_PARSERS: dict[str, argparse.ArgumentParser] = {}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posd",
        description="Positioning daemon: encoders, gyro and accelerometer fused with an "
        "error-model Kalman filter, logged to MCAP.",
    )
    from services.daemon import software_version

    parser.add_argument("--version", action="version", version=f"posd {software_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add, _run in SUBCOMMANDS.values():
        add(sub)
    _COMMAND_PARSERS.update(sub.choices)  # name -> its own parser (its usage, its errors)
    return parser


def _suggest_command(argv: Sequence[str], parser: argparse.ArgumentParser) -> None:
    """An unknown subcommand: the usage error names the nearest one (``posd rn``: did you
    mean 'run'?) instead of listing every choice."""
    import difflib

    words = [a for a in argv if not a.startswith("-")]
    if not words or words[0] in SUBCOMMANDS:
        return
    nearest = difflib.get_close_matches(words[0], list(SUBCOMMANDS), n=1, cutoff=0.5)
    hint = f" (did you mean {nearest[0]!r}?)" if nearest else ""
    parser.error(f"unknown command {words[0]!r}{hint}; commands: {', '.join(SUBCOMMANDS)}")


def _parse(parser: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace:
    """Parse ``argv``; a flag the subcommand does not know is reported with the
    subcommand's own usage (``posd run --duraton 5``), not the top-level one."""
    _suggest_command(argv, parser)
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        _COMMAND_PARSERS[args.command].error(f"unrecognized arguments: {' '.join(unknown)}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        import argcomplete
    except ImportError:  # completion is optional; the command line works without it
        pass
    else:
        argcomplete.autocomplete(parser)
    args = _parse(parser, sys.argv[1:] if argv is None else argv)
    logging.basicConfig(
        level=logging.INFO if getattr(args, "verbose", False) else logging.WARNING,
        format="posd: %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    _add, command = SUBCOMMANDS[args.command]
    try:
        return command(args)
    except (ConfigFileError, UsageError) as exc:
        for line in str(exc).splitlines() or [type(exc).__name__]:
            print(f"posd {args.command}: error: {line}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # the reader of stdout went away (`posd check-config FILE | head`): nothing left
        # to say to it; stdout goes to /dev/null so that the interpreter's own flush at
        # exit does not fail a second time, and the status is a shell's for SIGPIPE
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
