"""``posd fleet scan``: every log of every robot audited on Dask, one Parquet row per log.

The inputs (files, directories searched recursively for ``*.mcap``, glob patterns) go
through two rounds of Dask tasks:

1. :func:`probe_file`, one task per file: the ``posd`` metadata record (robot id, host,
   process, the run's ``wall_at_start_ns``). The daemon rotates a run into
   ``<prefix>-<UTC start of the file>-<seq>.mcap`` files that all repeat that record, so
   the files of one run share it; they are grouped (:func:`group_runs`, ordered by their
   sequence number) into one *log*. A file without the record (a foreign MCAP, a corrupt
   file) is a log of its own. A ``posd replay`` output carries the record of its source
   and a ``posd.replay`` record: a log of its own, with ``replay_of`` (the report leaves
   it out).
2. :func:`scan_log`, one task per log: :func:`services.audit.inspect.inspect_log` on each
   file (integrity, timing, events, distance, the final sensor-error estimates with their
   1 sigma) and, with ``--config``, :func:`services.audit.replay.replay_log` over the
   run's files into a temporary MCAP (deleted after), whose ``/diagnostics`` and last
   ``/estimate/state`` give the replay's change events and sensor errors with their 1
   sigma (``replay_log`` writes a file whenever it is given a config). A log that cannot
   be read is a row with its ``error``, a failed replay one with its ``replay_error``,
   never a failed scan.

Dask does the scheduling and the retries: the tasks are submitted with ``retries``
(an exception a task raises: e.g. a file system's transient error) and the scheduler
re-runs the task of a worker that died on another worker (up to
``distributed.scheduler.allowed-failures``, set for the embedded ``LocalCluster``; a
real cluster's scheduler has its own). A task that killed its workers that many times is
a row with ``error_kind = "scan"``. The client writes the rows as they complete, one
Parquet part per batch (``TABLE.parquet.parts/part-*.parquet``, each written to a
temporary name and renamed), and at the end (or on Ctrl-C) merges the parts into
``TABLE.parquet`` (temporary name, rename), one row per ``log_key`` (the run's first file,
absolute). ``--resume`` skips every file already in the table or its parts, except the
logs whose row is a scan failure (``error_kind = "scan"``), which are done again.

Columns (every run writes the same fixed ones; ``est_*`` / ``replay_est_*`` follow the
filter's sensor-error names): see :data:`BASE_COLUMNS`, and per sensor error ``NAME``
(``wheel_scale_left``, ``wheel_scale_right``, ``track_correction_m``, ``gyro_bias_rps``,
...) ``est_NAME``, ``est_NAME_sigma`` and with ``--config`` ``replay_est_NAME``,
``replay_est_NAME_sigma``.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import logging
import math
import os
import re
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from services.fleet import table as fleet_table
from services.fleet.errors import FleetClusterError, FleetInputError, FleetOutputError

ALLOWED_FAILURES = 3
"""workers a task may kill before Dask gives up on it (the embedded cluster's setting)"""
EMBEDDED_CLUSTER_CONFIG: dict[str, Any] = {
    "distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
    # the worker's statistical profiler samples the running task's stack every 10 ms in a
    # thread of its own, for the dashboard's profile page, which the embedded cluster does
    # not serve: a GIL hand-over 100 times a second and ~5 % of a replay task's CPU on top
    # of it (a worker's CPU beside its 4.5-5 s replay task's own: 0.40-0.65 s with it,
    # 0.17-0.41 s without)
    "distributed.worker.profile.enabled": False,
    # the event loop's own wake-ups, each a GIL hand-over by the task's thread (its
    # voluntary context switches: ~760-850 in a 3.5 s replay task at Dask's defaults,
    # against 5 in a plain loop): the health tick every 20 ms (a warning when the loop
    # stalls beyond admin.tick.limit, 3 s, which a 1 s tick still catches), the memory
    # monitor every 100 ms (spill/pause; the nanny's own limit stays) and the system
    # monitor every 0.5 s (psutil samples for the dashboard's plots). At 1 s / 1 s / 2 s:
    # 86-137 switches, and a 1-worker scan's task CPU 3.51 / 3.37 s a log against 3.75 /
    # 4.11 s at the defaults and 3.42 / 3.31 s in a plain loop between them (8 logs each)
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "2s",
    # Dask's nanny starts its workers with MALLOC_TRIM_THRESHOLD_=65536 (to give freed
    # memory back between the tasks of a data workload); glibc then trims the heap's top
    # whenever 64 KiB lie free there, and any MALLOC_* variable also fixes the mmap
    # threshold, so a replay task re-faults the pages it frees: 39 000 minor page faults a
    # 3.5 s task, against 2 700-2 900 with glibc's defaults (2 000-3 500 in a plain loop).
    # None: Dask sets no such variable; the workers get the scan's own environment
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
}
"""the embedded ``LocalCluster``'s Dask settings (a real cluster's are its own)"""
EMBEDDED_HTTP = "127.0.0.1:0"
"""where the embedded scheduler's HTTP server listens: any free loopback port"""
RETRIES = 2
"""Dask re-runs a task that raised this many times"""
BATCH_ROWS = 32
BATCH_SECONDS = 5.0
"""a Parquet part is written every BATCH_ROWS rows or BATCH_SECONDS, whichever is first"""

ERROR_LOG = "log"
"""error_kind of a row whose log could not be audited (corrupt, foreign): final"""
ERROR_SCAN = "scan"
"""error_kind of a row whose task never finished (its workers died): --resume redoes it"""

_SEQ = re.compile(r"-(\d+)\.mcap$")
_CHANGE = re.compile(r"^change detected: (\S+)")
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
_PARENS = re.compile(r"\s*\([^)]*\)")


# -- inputs ---------------------------------------------------------------------------------


def discover(inputs: Sequence[str]) -> list[str]:
    """Every file the inputs name: a file as it is, a directory's ``*.mcap`` (recursive), a
    glob's matches; absolute, sorted, once each. An input that names nothing is a
    :class:`FleetInputError`."""
    found: set[str] = set()
    for text in inputs:
        path = Path(text)
        if path.is_dir():
            matches = [str(p) for p in path.rglob("*.mcap") if p.is_file()]
            if not matches:
                raise FleetInputError(f"{text}: no *.mcap files in this directory")
        elif path.exists():
            matches = [text]
        elif glob.has_magic(text):
            matches = [p for p in glob.glob(text, recursive=True) if Path(p).is_file()]
            if not matches:
                raise FleetInputError(f"{text}: the pattern matches no file")
        else:
            raise FleetInputError(f"{text}: no such file or directory")
        found.update(os.path.abspath(p) for p in matches)
    if not found:
        raise FleetInputError("no input logs given")
    return sorted(found)


@dataclass(frozen=True)
class Probe:
    """What one file's metadata says (the result of :func:`probe_file`)."""

    path: str
    run: str
    """files with the same ``run`` are one run's rotated files ('' : a log of its own)"""
    seq: int
    robot_id: str = ""
    host: str = ""
    wall_at_start_ns: int | None = None
    replay_of: str = ""
    """a ``posd replay`` output: the log it replayed"""


def probe_file(path: str) -> Probe:
    """The file's ``posd`` metadata (a Dask task). Never raises for a bad file: a file
    without the record is its own log (:func:`scan_log` says what is wrong)."""
    from services.audit.mcap_read import McapLog

    match = _SEQ.search(path)
    seq = int(match.group(1)) if match else 0
    try:
        log = McapLog.open(path, full_pass=False)
        md = log.posd_metadata()
    except Exception:  # AuditError, or a file no check foresaw: scan_log says what
        return Probe(path, "", seq)
    robot = robot_of(md)
    wall = _int(md.get("wall_at_start_ns"))
    replayed = log.metadata.get("posd.replay")
    if replayed is not None:  # a replay's output: not one of the run's files
        source = replayed.get("source") or "?"
        # its config is the replay's: the robot is the source's (if it is still there)
        with contextlib.suppress(Exception):
            robot = robot_of(McapLog.open(source, full_pass=False).posd_metadata())
        return Probe(path, "", seq, robot, md.get("host", ""), wall, replay_of=source)
    parts = (os.path.dirname(path), md.get("host", ""), md.get("pid", ""), str(wall), robot)
    return Probe(path, "\0".join(parts) if wall is not None else "", seq, robot, parts[1], wall)


def robot_of(md: dict[str, str]) -> str:
    """The robot id of a ``posd`` metadata record: the recorded config's
    ``mcap.robot_id``, else (a log from before it existed) the recording host."""
    try:
        robot = json.loads(md.get("config_json") or "{}").get("mcap", {}).get("robot_id")
    except (ValueError, AttributeError):
        robot = None
    return str(robot) if robot else md.get("host", "") or "unknown"


def _int(text: str | None) -> int | None:
    try:
        return int(text) if text is not None else None
    except ValueError:
        return None


@dataclass(frozen=True)
class LogTask:
    """One log: a file, or one run's rotated files in order."""

    files: tuple[str, ...]
    robot_id: str = ""
    host: str = ""
    wall_at_start_ns: int | None = None
    replay_of: str = ""

    @property
    def key(self) -> str:
        return self.files[0]

    @property
    def dask_key(self) -> str:
        digest = hashlib.sha1("\0".join(self.files).encode()).hexdigest()[:16]
        return f"posd-fleet-scan-{digest}"


def group_runs(probes: Iterable[Probe]) -> list[LogTask]:
    """The logs: the files of one run together (ordered by sequence number, then name),
    every other file alone; sorted by first file."""
    runs: dict[str, list[Probe]] = {}
    alone: list[Probe] = []
    for p in probes:
        (runs.setdefault(p.run, []) if p.run else alone).append(p)
    tasks = [LogTask((p.path,), p.robot_id, p.host, p.wall_at_start_ns, p.replay_of) for p in alone]
    for members in runs.values():
        members.sort(key=lambda p: (p.seq, p.path))
        first = members[0]
        tasks.append(
            LogTask(
                tuple(p.path for p in members), first.robot_id, first.host, first.wall_at_start_ns
            )
        )
    return sorted(tasks, key=lambda t: t.key)


# -- one log --------------------------------------------------------------------------------


def fault_cause(source: str, text: str) -> str:
    """A fault event's cause: its source and the message's first two ``:`` parts, with
    the numbers and parenthesised details out, e.g. ``posd.sensor: yaw_rate invalid:
    saturated``."""
    head = ":".join(text.split(":")[:2])
    head = _NUMBER.sub("#", _PARENS.sub("", head))
    head = " ".join(head.split())[:80]
    return f"{source}: {head}" if source else head


def change_cause(text: str) -> str:
    match = _CHANGE.match(text)
    return match.group(1) if match else "other"


def _event_causes(reports: Sequence[Any], paths: Sequence[str]) -> tuple[dict[str, int], ...]:
    """(fault causes, change causes) over the files: from the reports' events, or, where a
    report lists only the first of many, from a pass over the file's ``/diagnostics``."""
    from services.audit import inspect as audit_inspect
    from services.audit.mcap_read import McapLog, decode

    faults: dict[str, int] = {}
    changes: dict[str, int] = {}

    def count(kind: str, source: str, text: str) -> None:
        if kind == "fault":
            cause = fault_cause(source, text)
            faults[cause] = faults.get(cause, 0) + 1
        elif kind == "change":
            cause = change_cause(text)
            changes[cause] = changes.get(cause, 0) + 1

    for report, path in zip(reports, paths, strict=True):
        listed: dict[str, int] = {}
        for e in report.events:
            listed[e.kind] = listed.get(e.kind, 0) + 1
        if all(listed.get(k, 0) == report.event_counts.get(k, 0) for k in ("fault", "change")):
            for e in report.events:
                count(e.kind, e.source, e.message)
            continue
        log = McapLog.open(path, full_pass=False)  # the report's list was capped
        for _topic, _t, _pub, payload in log.messages(["/diagnostics"]):
            try:
                msg = decode(payload)
                text = str(msg["message"])
                kind = audit_inspect.classify(int(msg.get("level", 0)), text)
                count(kind, str(msg.get("name", "")), text)
            except (ValueError, KeyError, TypeError, AttributeError):
                continue
    return faults, changes


def _utc(text: str) -> datetime | None:
    return datetime.fromisoformat(text) if text else None


def _finite(value: Any) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _estimates(prefix: str, errors: dict[str, float], sigmas: dict[str, float]) -> dict[str, Any]:
    row: dict[str, Any] = {}
    for name, value in errors.items():
        row[f"{prefix}{name}"] = _finite(value)
        row[f"{prefix}{name}_sigma"] = _finite(sigmas.get(name))
    return row


def _one_line(exc: BaseException) -> str:
    what = " ".join(str(exc).split())
    return what or type(exc).__name__


def _worker_name() -> str:
    """The Dask worker running this task (its address), else the host."""
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return socket.gethostname()


def scan_log(task: LogTask, config: str | None = None) -> dict[str, Any]:
    """One row for ``task`` (a Dask task). A log that cannot be read or audited is a row
    with ``error`` (``error_kind = "log"``), a replay that fails one with ``replay_error``;
    it raises only if the worker itself fails (Dask retries it then)."""
    from services.audit.errors import AuditError
    from services.audit.inspect import inspect_log

    started, cpu_started = time.perf_counter(), time.thread_time()
    row: dict[str, Any] = {
        "log_key": task.key,
        "files": list(task.files),
        "n_files": len(task.files),
        "robot_id": task.robot_id or None,
        "host": task.host or None,
        "replay_of": task.replay_of or None,
        "worker": _worker_name(),
        "ok": False,
    }
    reports = []
    error = None
    try:
        for path in task.files:
            reports.append(inspect_log(path))
    except AuditError as exc:
        error = _one_line(exc)
    except Exception as exc:  # a file no check foresaw (or a bug): still a row
        error = f"{task.files[len(reports)]}: unexpected {type(exc).__name__}: {_one_line(exc)}"
    if reports:
        _fill_from_reports(row, task, reports)
    if error is not None:  # what the files before it held stays in the row
        row.update(error=error, error_kind=ERROR_LOG, integrity="unreadable", ok=False)
    if config is not None and row.get("error") is None:
        _fill_from_replay(row, task, config)
    row["scan_seconds"] = time.perf_counter() - started
    row["scan_cpu_seconds"] = time.thread_time() - cpu_started
    row["scanned_utc"] = datetime.now(UTC)
    return row


def _fill_from_reports(row: dict[str, Any], task: LogTask, reports: Sequence[Any]) -> None:
    first, last = reports[0], reports[-1]
    starts = [_utc(r.start_utc) for r in reports if r.start_utc]
    ends = [_utc(r.end_utc) for r in reports if r.end_utc]
    closed = all(r.closed for r in reports)
    damage = [f"{r.path}: {d}" for r in reports for d in r.damage]
    lost = sum(r.messages_lost for r in reports)
    start: datetime | None
    if task.wall_at_start_ns is not None:
        start = datetime.fromtimestamp(task.wall_at_start_ns / 1e9, tz=UTC)
    else:
        start = min((s for s in starts if s is not None), default=None)
    end = max((e for e in ends if e is not None), default=None)
    first_msg = min((s for s in starts if s is not None), default=None)
    faults, changes = _event_causes(reports, task.files)
    timed = [r for r in reports if r.timing.ticks]
    row.update(
        software=first.software or None,
        backend=first.backend or None,
        start_utc=start,
        end_utc=end,
        duration_s=(end - first_msg).total_seconds() if end and first_msg else 0.0,
        bytes=sum(r.file_bytes for r in reports),
        messages=sum(r.messages for r in reports),
        integrity="damaged" if damage or lost else ("closed" if closed else "recovered"),
        closed=closed,
        messages_lost=lost,
        damage="; ".join(damage) or None,
        distance_m=_finite(last.distance_m),
        truth_distance_m=_finite(last.truth_distance_m),
        end_point_error_m=_finite(last.end_point_error_m),
        ticks=sum(r.timing.ticks for r in reports),
        missed_ticks=sum(r.timing.missed for r in reports),
        late_ticks=sum(r.timing.late for r in reports),
        lateness_p99_ms=max((r.timing.lateness_p99_ms for r in timed), default=None),
        dropped_messages=sum(r.timing.dropped_total for r in reports),
        faults=sum(faults.values()),
        fault_causes=sorted(faults.items()),
        changes=sum(changes.values()),
        change_causes=sorted(changes.items()),
    )
    row.update(_estimates("est_", last.sensor_errors, last.sensor_error_sigmas))
    if not first.software:
        writer = f"written by {first.library!r}" if first.library else "no posd metadata"
        row.update(
            error=f"{first.path}: not a posd log ({writer}): no recorded robot, config or "
            "estimates",
            error_kind=ERROR_LOG,
        )
    else:
        row["ok"] = True


def _fill_from_replay(row: dict[str, Any], task: LogTask, config: str) -> None:
    from services.audit.errors import AuditError
    from services.audit.replay import replay_log

    row["replay_config"] = config
    with tempfile.TemporaryDirectory(prefix="posd-fleet-") as tmp:
        out = Path(tmp) / "replay.mcap"
        try:
            result = replay_log(
                task.files[0], config_path=config, out=out, continued=task.files[1:]
            )
            changes, sigmas = _replayed_summary(out)
        except AuditError as exc:
            row["replay_error"] = _one_line(exc)
            return
        except Exception as exc:  # the row keeps what inspect found
            row["replay_error"] = f"unexpected {type(exc).__name__}: {_one_line(exc)}"
            return
    d = result.deviation
    row.update(
        replay_ticks=result.ticks,
        replay_end_point_m=_finite(d.end_point_m),
        replay_max_position_m=_finite(d.max_position_m),
        replay_max_heading_rad=_finite(d.max_heading_rad),
        replay_rms_position_m=_finite(d.rms_position_m),
        replay_changes=sum(changes.values()),
        replay_change_causes=sorted(changes.items()),
    )
    row.update(_estimates("replay_est_", d.replayed_errors, sigmas))


def _replayed_summary(path: Path) -> tuple[dict[str, int], dict[str, float]]:
    """The replayed log's change events by cause and its final sensor-error sigmas (from
    its ``/diagnostics`` and last ``/estimate/state``; cheaper than a whole inspect)."""
    from services.audit import inspect as audit_inspect
    from services.audit.mcap_read import McapLog, decode

    changes: dict[str, int] = {}
    last_state = None
    log = McapLog.open(path, full_pass=False)
    for topic, _t, _pub, payload in log.messages(["/diagnostics", "/estimate/state"]):
        if topic == "/estimate/state":
            last_state = payload
            continue
        msg = decode(payload)
        text = str(msg["message"])
        if audit_inspect.classify(int(msg.get("level", 0)), text) == "change":
            cause = change_cause(text)
            changes[cause] = changes.get(cause, 0) + 1
    sigmas: dict[str, float] = {}
    if last_state is not None:
        state = decode(last_state)
        cov = dict(state.get("covariance_diagonal", {}))
        for name in state.get("sensor_errors", {}):
            key = audit_inspect.sigma_key(name, cov)
            if key is not None and cov[key] is not None:
                sigmas[name] = math.sqrt(max(float(cov[key]), 0.0))
    return changes, sigmas


# -- the scan -------------------------------------------------------------------------------


def failed_row(task: LogTask, exc: BaseException) -> dict[str, Any]:
    """The row of a log whose task never returned (its workers died, or it raised after
    Dask's retries): ``error_kind = "scan"``, done again by ``--resume``."""
    return {
        "log_key": task.key,
        "files": list(task.files),
        "n_files": len(task.files),
        "robot_id": task.robot_id or None,
        "host": task.host or None,
        "ok": False,
        "error": f"{task.key}: the scan task failed: {type(exc).__name__}: {_one_line(exc)}",
        "error_kind": ERROR_SCAN,
        "scanned_utc": datetime.now(UTC),
    }


@dataclass
class ScanResult:
    table: str
    rows: int
    """rows in the table now"""
    scanned: int
    """logs scanned by this run"""
    skipped_files: int
    """files already in the table (``--resume``)"""
    files: int
    errors: int
    """rows of this run with an error"""
    wall_seconds: float
    log_seconds: float
    """the scanned logs' total duration"""
    workers: int
    interrupted: bool = False
    error_lines: list[str] = field(default_factory=list)

    @property
    def logs_per_second(self) -> float:
        return self.scanned / self.wall_seconds if self.wall_seconds > 0 else 0.0

    @property
    def x_real_time(self) -> float:
        return self.log_seconds / self.wall_seconds if self.wall_seconds > 0 else 0.0

    def text(self) -> str:
        head = "posd fleet scan" + (" (INTERRUPTED)" if self.interrupted else "")
        lines = [
            f"{head}: {self.scanned} logs ({self.files} files) in {self.wall_seconds:.1f} s on "
            f"{self.workers} workers: {self.logs_per_second:.2f} logs/s, "
            f"{self.x_real_time:.0f}x real time",
        ]
        if self.skipped_files:
            lines.append(f"  skipped       {self.skipped_files} files already in the table")
        if self.errors:
            lines.append(f"  errors        {self.errors} logs (their rows say why)")
            lines += [f"    {e}" for e in self.error_lines[:10]]
        lines.append(f"  table         {self.table} ({self.rows} rows)")
        if self.interrupted:
            lines.append("  resume        run the same command with --resume to scan the rest")
        return "\n".join(lines)


class _Progress:
    """``logs done/total, logs/s, ETA`` on one stderr line."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled = total, enabled
        self.started = self._last = time.monotonic()
        self.done = self.errors = 0

    def step(self, error: bool) -> None:
        self.done += 1
        self.errors += error
        now = time.monotonic()
        if self.enabled and (now - self._last >= 0.2 or self.done == self.total):
            self._last = now
            rate = self.done / max(now - self.started, 1e-9)
            eta = (self.total - self.done) / rate if rate > 0 else math.inf
            sys.stderr.write(
                f"\rfleet scan: {self.done}/{self.total} logs, {self.errors} errors, "
                f"{rate:.2f} logs/s, ETA {eta:.0f} s   "
            )
            sys.stderr.flush()

    def finish(self) -> None:
        if self.enabled and self.done:
            sys.stderr.write("\n")
            sys.stderr.flush()


def import_audit() -> None:
    """Import what the tasks run (a worker's warm-up; bench.fleet's loop too)."""
    import services.audit.inspect
    import services.audit.replay  # noqa: F401


class Cluster:
    """A Dask client: to ``scheduler``, or to an embedded ``LocalCluster``."""

    def __init__(self, scheduler: str | None, workers: int | None, processes: bool) -> None:
        import dask
        from dask.distributed import Client, LocalCluster

        logging.getLogger("distributed").setLevel(logging.WARNING)  # not its INFO chatter
        self.cluster: Any = None
        if scheduler is not None:
            try:
                self.client = Client(scheduler, timeout="10s")  # type: ignore[no-untyped-call]
            except (OSError, TimeoutError, ValueError) as exc:
                raise FleetClusterError(
                    f"--scheduler {scheduler}: cannot connect: {_one_line(exc)}"
                ) from None
            self._warm_up(f"the workers of {scheduler}")
            return
        n = workers or len(os.sched_getaffinity(0))
        # the worker processes start with SIGINT ignored: Ctrl-C reaches the whole process
        # group, and the client, not each worker, is to stop the scan (and then the cluster)
        restore = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
        try:
            with dask.config.set(EMBEDDED_CLUSTER_CONFIG):  # the nannies pass it on
                self.cluster = LocalCluster(  # type: ignore[no-untyped-call]
                    n_workers=n,
                    threads_per_worker=1,
                    processes=processes,
                    dashboard_address=None,
                    # with no dashboard the scheduler still serves its HTTP routes
                    # (health, metrics), on 8787 unless told: a second scan on the same
                    # machine then warned "Port 8787 is already in use" (fatal under
                    # warnings-as-errors). Any free port, on the loopback only
                    scheduler_kwargs={"dashboard": False, "dashboard_address": EMBEDDED_HTTP},
                )
        except (RuntimeError, OSError, TimeoutError) as exc:
            raise FleetClusterError(
                f"cannot start the embedded Dask cluster ({n} workers): {_one_line(exc)}"
            ) from None
        finally:
            if restore is not None:
                signal.signal(signal.SIGINT, restore)
        self.client = Client(self.cluster)  # type: ignore[no-untyped-call]
        self._warm_up("the embedded cluster's workers")

    def _warm_up(self, whose: str) -> None:
        """Every worker imports the audit stack now (as its first task would), so that a
        worker without posd is one line here rather than a row of errors."""
        try:
            self.client.run(import_audit)
        except Exception as exc:
            self.close()
            raise FleetClusterError(
                f"{whose} cannot import posd's audit ({type(exc).__name__}: "
                f"{_one_line(exc)}): install posd[fleet] on every worker"
            ) from None

    @property
    def workers(self) -> int:
        return len(self.client.scheduler_info().get("workers", {}))

    def close(self) -> None:
        self.client.close()  # type: ignore[no-untyped-call]
        if self.cluster is not None:
            self.cluster.close()


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _completed(
    client: Any, futures: dict[Any, Any]
) -> Iterable[tuple[Any, Any, BaseException | None]]:
    """(what the future was for, its result, its exception) as each future finishes."""
    from dask.distributed import as_completed

    for future in as_completed(list(futures)):  # type: ignore[no-untyped-call]
        item = futures.pop(future)
        try:
            result, error = future.result(), None
        except Exception as exc:
            result, error = None, exc
        future.release()
        yield item, result, error


def check_out(out: Path) -> None:
    """The table can be written: not a directory, its directory exists and is writable."""
    if out.is_dir():
        raise FleetOutputError(f"--out {out}: is a directory, not a table file")
    parent = out.absolute().parent
    if not parent.is_dir():
        raise FleetOutputError(f"--out {out}: no such directory {str(parent)!r}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise FleetOutputError(f"--out {out}: cannot create a file in {str(parent)!r}")


def check_config(config: str) -> str:
    """``--config FILE`` validated here, before any task (one line if bad); absolute."""
    from services.config import ConfigFileError, load_config

    try:
        load_config(config, environ={})
    except ConfigFileError as exc:
        lines = str(exc).splitlines()
        more = f" (and {len(lines) - 1} more problems)" if len(lines) > 1 else ""
        raise FleetInputError(f"--config {lines[0]}{more}") from None
    return os.path.abspath(config)


def scan(
    inputs: Sequence[str],
    out: str | os.PathLike[str],
    *,
    config: str | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    resume: bool = False,
    progress: bool = False,
    processes: bool = True,
    retries: int = RETRIES,
    task: Callable[[LogTask, str | None], dict[str, Any]] = scan_log,
    batch_rows: int = BATCH_ROWS,
    batch_seconds: float = BATCH_SECONDS,
) -> ScanResult:
    """Scan ``inputs`` into the table ``out``; see the module docstring. ``task``: the
    per-log function (:func:`scan_log`; tests wrap it)."""
    out_path = Path(out)
    check_out(out_path)
    if scheduler is not None and workers is not None:
        raise FleetInputError("--workers: only for the embedded cluster (not with --scheduler)")
    replay_config = check_config(config) if config is not None else None
    paths = discover(inputs)
    done: set[str] = set()
    if resume:
        earlier = fleet_table.merge(fleet_table.pieces(out_path, with_table=True))
        kinds = earlier.column("error_kind").to_pylist()
        for files, kind in zip(earlier.column("files").to_pylist(), kinds, strict=True):
            if kind != ERROR_SCAN:
                done.update(files or [])
    else:
        shutil.rmtree(fleet_table.parts_dir(out_path), ignore_errors=True)
    todo = [p for p in paths if p not in done]
    started = time.perf_counter()
    scanned = errors = 0
    log_seconds = 0.0
    error_lines: list[str] = []
    interrupted = False
    pending: list[dict[str, Any]] = []
    n_workers = 0
    if todo:  # (nothing left to scan: no cluster)
        cluster = Cluster(scheduler, workers, processes)
        try:
            probe_futures = {
                cluster.client.submit(probe_file, p, retries=retries, pure=False): p for p in todo
            }
            probes = [
                result if error is None else Probe(path, "", 0)
                for path, result, error in _completed(cluster.client, probe_futures)
            ]
            tasks = group_runs(probes)
            bar = _Progress(len(tasks), progress)
            futures = {
                cluster.client.submit(
                    task, t, replay_config, key=t.dask_key, retries=retries, pure=False
                ): t
                for t in tasks
            }
            flushed = time.monotonic()
            try:
                for t, row, error in _completed(cluster.client, futures):
                    if error is not None:
                        row = failed_row(t, error)
                    pending.append(row)
                    scanned += 1
                    log_seconds += row.get("duration_s") or 0.0
                    if row.get("error"):
                        errors += 1
                        error_lines.append(str(row["error"]))
                    bar.step(bool(row.get("error")))
                    if len(pending) >= batch_rows or time.monotonic() - flushed >= batch_seconds:
                        fleet_table.write_part(out_path, pending)
                        pending, flushed = [], time.monotonic()
            finally:
                bar.finish()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if pending:
                fleet_table.write_part(out_path, pending)
            n_workers = cluster.workers
            cluster.close()
    merged = fleet_table.finish(out_path, with_table=resume)
    return ScanResult(
        table=str(out_path),
        rows=merged.num_rows,
        scanned=scanned,
        skipped_files=len(paths) - len(todo),
        files=len(todo),
        errors=errors,
        wall_seconds=time.perf_counter() - started,
        log_seconds=log_seconds,
        workers=n_workers,
        interrupted=interrupted,
        error_lines=error_lines,
    )
