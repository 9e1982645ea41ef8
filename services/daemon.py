"""The acquisition daemon (``posd run``): asyncio tick loop, HAL worker thread, pipeline,
MCAP writer thread, signals, sd_notify and the exit summary.

Threads:
- the asyncio loop (main thread) is the sampling path: it wakes at each absolute
  deadline (:class:`daq.sampler.RealtimeTicker`), hands the HAL read to the worker,
  runs the pipeline on the snapshot, queues the tick's records and pings the watchdog;
- ``posd-hal``: one worker thread for the blocking ``Backend.read_all`` (and CAN frame
  draining, device reopen); a read slower than ``daq.hal_timeout_ms`` is a fault and the
  slots it blocks are recorded, never waited for;
- ``posd-mcap``: :class:`daq.mcap_writer.BackgroundLogWriter` (encoding, compression,
  flushes, rotation) behind a bounded queue that never blocks the loop; it hands each
  encoded batch to the live view (:mod:`services.live`, ``[live]``), whose Foxglove
  WebSocket server runs on the SDK's own threads.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import gc
import itertools
import json
import logging
import math
import os
import platform
import signal
import socket
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, TextIO

from daq import messages as m
from daq.mcap_writer import BackgroundLogWriter, McapLogWriter, make_log_dir
from daq.pipeline import (
    NAV_FRAME,
    Pipeline,
    TickTiming,
    encoder_for_topic,
    raw_topic,
    timing_message,
)
from daq.sampler import LatenessHistogram, RealtimeTicker, ReplayTicker, Tick, uniform_times
from fusion.types import Pose2D, VehicleGeometry
from hal.base import Backend
from hal.clock import WallClock, monotonic_ns
from hal.errors import BackendClosedError, DeviceLostError, HalError
from hal.errors import ConfigError as HalConfigError
from hal.registry import create_backend
from hal.types import ChannelKind, Role, Snapshot
from services.assembly import build_pipeline, channel_infos, start_pose, vehicle_geometry
from services.config import (
    ConfigFileError,
    PosdConfig,
    effective_document,
    to_toml,
)
from services.emulators import Companion
from services.heap import HeapTrimmer, fix_mmap_threshold
from services.live import LiveServer
from services.sd_notify import Notifier
from services.truth import TruthFileError, TruthTrack, load_truth

log = logging.getLogger("posd")

INLINE_BACKENDS = frozenset({"virtual"})
"""backends that never block (a simulator: no device I/O); with ``daq.hal_thread =
"auto"`` their read runs on the sampling path itself, saving the thread hand-off"""


STOPPED_BY_DURATION = "duration"
STOPPED_BY_END_OF_DATA = "end_of_data"
"""the backend replays a recording and has delivered its last record
(:meth:`hal.base.Backend.exhausted`)"""
STOPPED_BY_START_ERROR = "start_error"
"""the start pose could not be made from the ``[truth]`` file (a
:class:`services.truth.TruthFileError` at start): a user mistake, exit status 2"""


def software_version() -> str:
    try:
        return version("posd")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "0+unknown"


@dataclass
class RunSummary:
    """What ``posd run`` prints on exit (and the bench reads)."""

    seconds: float = 0.0
    rate_hz: float = 100.0
    ticks: int = 0
    snapshots: int = 0
    channels: int = 0
    invalid_samples: int = 0
    late: int = 0
    late_tolerance_ms: float = 0.0
    missed: int = 0
    missed_indices: list[int] = field(default_factory=list)
    overruns: int = 0
    lateness_p50_ms: float = 0.0
    lateness_p99_ms: float = 0.0
    lateness_max_ms: float = 0.0
    faults_detected: int = 0
    sensor_faults: int = 0
    change_events: int = 0
    fusion_errors: int = 0
    hal_errors: int = 0
    bus_faults: int = 0
    distance_m: float = 0.0
    """path length of the fused estimate's motion, m (its speed x tick, summed: the
    compensated wheel travel, not the filter's position corrections)"""
    truth_distance_m: float | None = None
    """path length of the truth over the fused ticks it covers, m"""
    end_point_error_m: float | None = None
    """distance from the fused position to the truth at the last tick that had both, m"""
    truth_source: str | None = None
    """what the truth is: "simulated truth (...)" for a simulator's, "ground truth
    (<file>)" for a ``[truth]`` file; None without truth"""
    final_pose: tuple[float, float, float] | None = None
    sensor_errors: dict[str, float] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    mcap_bytes: int = 0
    messages_written: int = 0
    messages_dropped: int = 0
    write_errors: int = 0
    files_lost: int = 0
    """MCAP files removed or replaced while open (a new file took over)"""
    live_url: str = ""
    """the live view's address ("" when off or it could not listen)"""
    live_clients: int = 0
    """clients that connected to the live view"""
    live_lag_reports: int = 0
    """times the live view found a client's outbox full (that client lost its oldest
    messages; the SDK reports it at most every 30 s and does not count the messages)"""
    cpu_seconds: float = 0.0
    writer_cpu_us_per_tick: float = 0.0
    stopped_by: str = ""
    """"duration", "SIGTERM", "SIGINT", "end_of_data" (a replayed recording ran out) or
    "start_error" (no start pose from the truth; see ``stop_reason``)"""
    stop_reason: str = ""
    """the stop in words where the key alone does not say it, e.g. "end of recorded
    data at tick 6000", or the start error's one-line message"""

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        return asdict(self)

    def text(self) -> str:
        ms = self.late_tolerance_ms
        lines = [
            "posd run summary",
            f"  run            {self.seconds:.2f} s, {self.ticks} ticks at {self.rate_hz:g} Hz"
            f" (stopped by {self.stop_reason or self.stopped_by or 'end'})",
            f"  samples        {self.snapshots} snapshots x {self.channels} channels, "
            f"{self.invalid_samples} invalid",
            f"  ticks late     {self.late} (> {ms:g} ms), missed {self.missed}"
            + (f" (first slots {self.missed_indices[:10]})" if self.missed else "")
            + f", overruns {self.overruns}",
            f"  lateness       p50 {self.lateness_p50_ms:.2f} ms, p99 "
            f"{self.lateness_p99_ms:.2f} ms, max {self.lateness_max_ms:.2f} ms",
            f"  faults         {self.faults_detected} detected (sensor {self.sensor_faults}, "
            f"change events {self.change_events}, fusion errors {self.fusion_errors}, "
            f"device errors {self.hal_errors}, bus faults {self.bus_faults})",
            f"  distance       {self.distance_m:.3f} m estimated"
            + (
                f", {self.truth_distance_m:.3f} m true" if self.truth_distance_m is not None else ""
            ),
        ]
        if self.final_pose is not None:
            x, y, th = self.final_pose
            lines.append(f"  final pose     x {x:.3f} m, y {y:.3f} m, heading {th:.4f} rad")
        if self.end_point_error_m is not None:
            lines.append(f"  end-point error {self.end_point_error_m:.3f} m vs {self.truth_source}")
        elif self.truth_source is not None:
            lines.append(f"  end-point error n/a (no fused tick inside the {self.truth_source})")
        else:
            lines.append(
                "  end-point error n/a (no ground truth: none from the backend, no [truth])"
            )
        if self.sensor_errors:
            est = ", ".join(f"{k} {v:.4g}" for k, v in self.sensor_errors.items())
            lines.append(f"  sensor errors  {est}")
        lines.append(
            f"  MCAP           {len(self.files)} file(s), {self.mcap_bytes / 1e6:.2f} MB, "
            f"{self.messages_written} messages, {self.messages_dropped} dropped, "
            f"{self.write_errors} write errors"
            + (f", {self.files_lost} removed while open" if self.files_lost else "")
        )
        lines.extend(f"                 {p}" for p in self.files)
        if self.live_url:
            lines.append(
                f"  live view      {self.live_url}: {self.live_clients} client(s), "
                f"{self.live_lag_reports} lagging-client report(s)"
            )
        lines.append(
            f"  CPU            {self.cpu_seconds:.2f} s "
            f"({100 * self.cpu_seconds / max(self.seconds, 1e-9):.1f} % of one core; MCAP "
            f"writer thread {self.writer_cpu_us_per_tick:.0f} us per tick)"
        )
        return "\n".join(lines)


class Daemon:
    """One run of the acquisition daemon.

    config: the validated effective config.
    config_source: the file it came from ('' for the built-in default), for metadata.
    notifier: sd_notify (default: from the environment).
    """

    def __init__(
        self,
        config: PosdConfig,
        *,
        config_source: str = "",
        notifier: Notifier | None = None,
        out: TextIO | None = None,
        wall_clock: Callable[[], WallClock] = WallClock.capture,
    ) -> None:
        """``wall_clock``: how the run's wall-clock origin is taken at its start (every log
        time is monotonic time plus that one offset): the system's, or a chosen day's for
        a simulated fleet (:mod:`services.fleet.simulate`)."""
        self.config = config
        self._capture_wall = wall_clock
        self.config_source = config_source
        self.notifier = notifier or Notifier()
        self.out = out or sys.stdout
        self.period_ns = config.daq.period_ns
        self.stop_reason = ""
        """the stop's key (RunSummary.stopped_by): "duration", a signal's name, ..."""
        self.stop_detail = ""
        """the stop in words (RunSummary.stop_reason), where the key alone does not say it"""
        self._backend_exhausted = False
        """the last read's Backend.exhausted(): a replayed recording has no more records"""
        self.summary = RunSummary()
        self.histogram = LatenessHistogram()
        self.hal_errors = 0
        self._stop_requested = False
        self._diag_inbox: collections.deque[tuple[int, str, str]] = collections.deque()
        self._backend: Backend | None = None
        self._backend_ok = False
        self._hal_future: asyncio.Future[Any] | None = None
        self._reopen_future: Future[Any] | None = None
        self._next_reopen_ns = 0
        self._hal_busy_reported = False
        self.pipeline: Pipeline | None = None
        self.ticker: RealtimeTicker | ReplayTicker | None = None
        self.sink: BackgroundLogWriter | None = None
        self.live: LiveServer | None = None
        self._companion: Companion | None = None
        self._bus_stats: dict[str, int] = {}
        self.truth_track: TruthTrack | None = None
        """the ``[truth]`` file's track (services.truth): /truth/pose and the start only"""
        self._file_start: Pose2D | None = None
        self._start_used: Pose2D | None = None
        """the pose the estimators were started from (written once to /estimate/start)"""
        self.bus_faults = 0
        self._last_dropped = 0
        """the MCAP queue's drops already reported to /diagnostics"""
        self._stall_at_read, self._stall_s = _test_stall_from_env()
        self._reads = 0
        self._heap_trimmer = HeapTrimmer()
        """started at READY: returns the run's freed C-heap pages (services.heap)"""

    # -- setup -------------------------------------------------------------------------

    def _geometry(self, backend: Backend) -> VehicleGeometry:
        geometry = vehicle_geometry((self.config,), backend)
        if geometry is not None:
            return geometry
        raise ConfigFileError(
            f"vehicle: missing [vehicle] table (wheelbase_m, track_m): backend "
            f"{self.config.hal.backend!r} has no nominal geometry"
        )

    def _metadata(self, backend: Backend, wall: WallClock) -> dict[str, dict[str, str]]:
        doc = effective_document(self.config)
        return {
            "posd": {
                "software": "posd",
                "version": software_version(),
                "host": socket.gethostname(),
                "platform": platform.platform(),
                "python": platform.python_version(),
                "argv": json.dumps(sys.argv),
                "pid": str(os.getpid()),
                "config_source": self.config_source or "built-in virtual config",
                "config_toml": to_toml(doc),
                "config_json": json.dumps(doc, sort_keys=True),
                "backend": self.config.hal.backend,
                "rate_hz": repr(self.config.daq.rate_hz),
                "monotonic_at_start_ns": str(wall.monotonic_at_start_ns),
                "wall_at_start_ns": str(wall.wall_at_start_ns),
                "log_time": "acquisition time: monotonic ns + (wall_at_start_ns - "
                "monotonic_at_start_ns); message t_ns fields are monotonic ns",
            },
        }

    # -- the run -------------------------------------------------------------------------

    def run(self) -> RunSummary:
        """Run until the configured duration, SIGTERM or SIGINT, the end of a replayed
        recording (``Backend.exhausted``) or a start error; returns the summary."""
        return asyncio.run(self._main())

    def request_stop(self, reason: str, detail: str = "") -> None:
        """End the run after the current tick (the first request wins). ``reason``: the
        summary's ``stopped_by`` key; ``detail``: its ``stop_reason`` sentence."""
        if not self._stop_requested:
            self._stop_requested = True
            self.stop_reason = reason
            self.stop_detail = detail

    async def _main(self) -> RunSummary:
        cfg = self.config
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(signum, self.request_stop, signal.Signals(signum).name)
        sys.setswitchinterval(cfg.daq.gil_switch_interval_ms / 1000.0)
        fix_mmap_threshold()  # large buffers stay mappings of their own (services.heap)
        if cfg.daq.realtime_priority is not None:
            # before any thread starts: they inherit the policy
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.daq.realtime_priority))
            except (OSError, AttributeError) as exc:
                log.warning(
                    "cannot set SCHED_FIFO priority %d: %s; running on the normal scheduler",
                    cfg.daq.realtime_priority,
                    exc,
                )
        cpu0 = time.process_time()
        started = time.monotonic()
        wall = self._capture_wall()
        self._check_out_dir()
        backend = create_backend(cfg.hal)  # validates options; opens nothing
        if cfg.truth is not None:
            try:
                self.truth_track = load_truth(cfg.truth)
            except TruthFileError as exc:
                raise ConfigFileError(str(exc)) from None
        geometry = self._geometry(backend)
        self._backend = backend
        writer = McapLogWriter(
            cfg.mcap.out_dir,
            prefix=cfg.mcap.prefix,
            rotate_bytes=None if cfg.mcap.rotate_mb is None else int(cfg.mcap.rotate_mb * 2**20),
            rotate_seconds=None
            if cfg.mcap.rotate_minutes is None
            else cfg.mcap.rotate_minutes * 60,
            flush_interval_s=cfg.mcap.flush_interval_s,
            chunk_size=cfg.mcap.chunk_size_kb * 1024,
            compression=cfg.mcap.compression,
            fsync=cfg.mcap.fsync,
            metadata=self._metadata(backend, wall),
            encoder_for_topic=encoder_for_topic,
        )
        code_label = getattr(backend, "code_label", "adc")
        has_can = callable(getattr(backend, "drain_frames", None))
        for info in channel_infos(cfg.hal):
            topic = raw_topic(info, code_label)
            writer.add_channel(topic, encoder_for_topic(topic))  # type: ignore[arg-type]
            sensor = f"/sensor/{info.role.value}"
            writer.add_channel(sensor, encoder_for_topic(sensor))  # type: ignore[arg-type]
        static = [
            "/estimate/pose",
            "/estimate/start",
            "/tf",
            "/estimate/state",
            "/diagnostics",
            "/daq/timing",
        ]
        if backend.has_truth or self.truth_track is not None:
            static.append("/truth/pose")
        if has_can:
            static.append("/raw/can")
        if cfg.daq.baselines:
            from fusion.baselines import make_baselines

            static += [f"/baseline/{name}/pose" for name in make_baselines(geometry)]
        for topic in static:
            writer.add_channel(topic, encoder_for_topic(topic))  # type: ignore[arg-type]
        self._start_live(writer)
        self.sink = BackgroundLogWriter(
            writer, max_batches=cfg.daq.queue_batches, on_error=self._writer_error
        )
        self.sink.start()
        self._wall = wall
        self._geometry_value = geometry
        self._code_label = code_label
        self._has_can = has_can
        self._hal_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="posd-hal")
        mode = cfg.daq.hal_thread
        self._hal_in_thread = not cfg.daq.offline and (
            mode == "always" or (mode == "auto" and cfg.hal.backend not in INLINE_BACKENDS)
        )
        self._startup_diag(
            f"posd {software_version()} starting: backend {cfg.hal.backend!r}, "
            f"{cfg.daq.rate_hz:g} Hz, config {self.config_source or 'built-in'}"
        )
        try:
            if cfg.emulator is not None:
                self._companion = Companion(cfg.emulator, cfg.hal)
                try:
                    await loop.run_in_executor(self._hal_pool, self._companion.start)
                except HalError as exc:
                    raise ConfigFileError(f"emulator: cannot start it: {exc}") from None
                self._startup_diag(f"started the {cfg.emulator.kind} emulator")
            await self._open_backend(initial=True)
            await self._tick_loop()
        finally:
            self.notifier.notify("STOPPING=1", f"STATUS=stopping ({self.stop_reason or 'end'})")
            await self._shutdown()
        self._fill_summary(time.monotonic() - started, time.process_time() - cpu0)
        return self.summary

    def _start_live(self, writer: McapLogWriter) -> None:
        """Start the live view (``[live]``) on the writer's channels and give it every
        batch the writer encodes; a port in use (or any other failure to listen) is a
        warning and the run goes on without it."""
        cfg = self.config.live
        if not cfg.enabled:
            return
        live = LiveServer(cfg.host, cfg.port, backlog_messages=cfg.backlog_messages)
        try:
            live.start(context=writer.context)
        except (RuntimeError, OSError) as exc:
            live.stop()
            self._report(
                m.LOG_WARNING,
                f"live view: cannot listen on {cfg.host}:{cfg.port} ({exc}); running "
                "without it (set [live] port, or enabled = false)",
                "posd.live",
            )
            return
        self.live = live
        writer.on_encoded = live.publish
        self._startup_diag(f"live view: Foxglove WebSocket server on {live.url}")

    def _live_reports(self) -> None:
        """The live view's news (clients, lagging clients) into /diagnostics."""
        if self.live is None:
            return
        for level, text in self.live.take_reports():
            if level >= logging.WARNING:
                self._report(m.LOG_WARNING, text, "posd.live")
            else:
                self._startup_diag(text)

    def _check_out_dir(self) -> None:
        """A log directory that cannot be made or written is a user mistake: refuse it
        before any device is opened (a disk filling up later is handled by the writer)."""
        out = Path(self.config.mcap.out_dir)
        try:
            make_log_dir(out)  # 0750 whatever the umask
        except OSError as exc:
            raise ConfigFileError(
                f"mcap.out_dir = {str(out)!r}: cannot create the log directory: "
                f"{exc.strerror or exc}"
            ) from None
        if not out.is_dir() or not os.access(out, os.W_OK | os.X_OK):
            raise ConfigFileError(f"mcap.out_dir = {str(out)!r}: not a writable directory")

    def _report(self, level: int, text: str, name: str) -> None:
        """Log to stderr and queue for /diagnostics (safe from any thread)."""
        log.log(logging.ERROR if level >= m.LOG_ERROR else logging.WARNING, text)
        self._diag_inbox.append((level, text, name))

    def _startup_diag(self, text: str) -> None:
        self._diag_inbox.append((m.LOG_INFO, text, "posd"))
        log.info(text)

    def _writer_error(self, text: str) -> None:
        # called on the writer thread
        self._diag_inbox.append((m.LOG_ERROR, text, "posd.mcap"))

    async def _open_backend(self, *, initial: bool) -> None:
        loop = asyncio.get_running_loop()
        backend = self._backend
        assert backend is not None
        try:
            await loop.run_in_executor(self._hal_pool, backend.open)
        except HalConfigError as exc:
            # a channel the backend cannot build from this config: a user mistake
            raise ConfigFileError(f"{self.config_source or 'config'}: hal: {exc}") from None
        except HalError as exc:
            self.hal_errors += 1
            text = (
                f"cannot open backend {self.config.hal.backend!r}: {exc}; retrying in "
                f"{self.config.daq.hal_retry_s:g} s"
            )
            log.error(text)
            self._diag_inbox.append((m.LOG_ERROR, text, "posd.hal"))
            self._backend_ok = False
            self._next_reopen_ns = monotonic_ns() + round(self.config.daq.hal_retry_s * 1e9)
            return
        self._backend_ok = True
        if not initial:
            text = f"backend {self.config.hal.backend!r} reopened"
            log.warning(text)
            self._diag_inbox.append((m.LOG_INFO, text, "posd.hal"))
            if self.pipeline is not None:
                self.pipeline.reset_counters()

    def _device_failed(self, exc: BaseException) -> None:
        self.hal_errors += 1
        self._backend_ok = False
        text = (
            f"backend {self.config.hal.backend!r} failed: {type(exc).__name__}: {exc}; "
            f"reopening in {self.config.daq.hal_retry_s:g} s"
        )
        log.error(text)
        self._diag_inbox.append((m.LOG_ERROR, text, "posd.hal"))
        self._next_reopen_ns = monotonic_ns() + round(self.config.daq.hal_retry_s * 1e9)

    def _blocking_read(self, t_ns: int) -> tuple[Snapshot, list[Any], bool]:
        """(snapshot, CAN frames, exhausted): one read, then whether the backend's
        recording has delivered its last record (asked right after the read that took
        it, on the same thread)."""
        backend = self._backend
        assert backend is not None
        self._reads += 1
        if self._reads == self._stall_at_read:
            time.sleep(self._stall_s)  # the test-only stall (POSD_TEST_STALL_HAL_READ)
        snapshot = backend.read_all(t_ns)
        frames: list[Any] = []
        if self._has_can:
            frames = list(backend.drain_frames())  # type: ignore[attr-defined]
        return snapshot, frames, backend.exhausted()

    def _reopen_blocking(self) -> Backend:
        old = self._backend
        if old is not None:
            with contextlib.suppress(HalError, OSError):
                old.close()
        backend = create_backend(self.config.hal)
        backend.open()
        return backend

    async def _acquire(self, tick: Tick) -> tuple[Snapshot | None, list[Any], int]:
        """(snapshot or None, CAN frames, read ns) for the tick; never raises for a device
        problem."""
        loop = asyncio.get_running_loop()
        if not self._backend_ok:
            fut = self._reopen_future
            if fut is not None and fut.done():
                self._reopen_future = None
                try:
                    self._backend = fut.result()
                except (HalError, OSError) as exc:
                    self._device_failed(exc)
                else:
                    self._backend_ok = True
                    self._diag_inbox.append((m.LOG_INFO, "backend reopened", "posd.hal"))
                    log.warning("backend %r reopened", self.config.hal.backend)
                    if self.pipeline is not None:
                        self.pipeline.reset_counters()
            elif (
                fut is None
                and monotonic_ns() >= self._next_reopen_ns
                and (self._hal_future is None or self._hal_future.done())
            ):
                self._reopen_future = self._hal_pool.submit(self._reopen_blocking)
            if not self._backend_ok:
                return None, [], 0
        if self._hal_future is not None and not self._hal_future.done():
            if not self._hal_busy_reported:
                self._hal_busy_reported = True
                self._report(
                    m.LOG_ERROR,
                    f"HAL read still running at tick {tick.index}: skipping the read for this tick",
                    "posd.hal",
                )
            return None, [], 0
        self._hal_busy_reported = False
        started = time.perf_counter_ns()
        if not self._hal_in_thread:
            try:
                snapshot, frames, self._backend_exhausted = self._blocking_read(tick.deadline_ns)
            except (DeviceLostError, BackendClosedError) as exc:
                self._device_failed(exc)
                return None, [], time.perf_counter_ns() - started
            except (HalError, OSError) as exc:
                self.hal_errors += 1
                self._report(
                    m.LOG_ERROR,
                    f"HAL read failed at tick {tick.index}: {type(exc).__name__}: {exc}",
                    "posd.hal",
                )
                return None, [], time.perf_counter_ns() - started
            return snapshot, frames, time.perf_counter_ns() - started
        read = loop.run_in_executor(self._hal_pool, self._blocking_read, tick.deadline_ns)
        self._hal_future = read
        timeout = self.config.daq.hal_timeout_ms / 1000.0
        # asyncio.wait: no task, no cancellation of the read on timeout (it cannot be
        # interrupted; the next ticks see it busy and skip their reads)
        done, _pending = await asyncio.wait((read,), timeout=timeout)
        try:
            if not done:
                raise TimeoutError
            snapshot, frames, self._backend_exhausted = read.result()
        except TimeoutError:
            self.hal_errors += 1
            self._report(
                m.LOG_ERROR,
                f"HAL read timed out after {timeout * 1e3:g} ms at tick {tick.index}",
                "posd.hal",
            )
            return None, [], time.perf_counter_ns() - started
        except (DeviceLostError, BackendClosedError) as exc:
            self._device_failed(exc)
            return None, [], time.perf_counter_ns() - started
        except (HalError, OSError) as exc:
            self.hal_errors += 1
            self._report(
                m.LOG_ERROR,
                f"HAL read failed at tick {tick.index}: {type(exc).__name__}: {exc}",
                "posd.hal",
            )
            return None, [], time.perf_counter_ns() - started
        return snapshot, frames, time.perf_counter_ns() - started

    def _log_time_ns(self, t_ns: int) -> int | None:
        """The ``[truth]`` track's clock at tick time ``t_ns`` (the replayed log's, from the
        backend; the tick time when the backend has no such clock)."""
        log_time = getattr(self._backend, "log_time_ns", None)
        return log_time(t_ns) if callable(log_time) else t_ns

    def _with_file_truth(self, snapshot: Snapshot) -> Snapshot:
        """``snapshot`` with the ``[truth]`` track at its log time (for /truth/pose)."""
        track = self.truth_track
        if track is None or snapshot.truth is not None:
            return snapshot
        log_t = self._log_time_ns(snapshot.t_ns)
        truth = None if log_t is None else track.at(log_t)
        return snapshot if truth is None else replace(snapshot, truth=truth)

    def _start_from_file_truth(self, snapshot: Snapshot) -> Pose2D | None:
        """The start pose from the ``[truth]`` track (services.truth.TruthTrack.start_pose)
        at the start of this tick's interval, moved on by the wheels' speed; None while
        it cannot be made yet (no row so far, no valid wheel speed, no log clock)."""
        track = self.truth_track
        if track is None:
            return None
        speeds = []
        for role in (Role.LEFT_WHEEL, Role.RIGHT_WHEEL):
            sample = snapshot.samples.get(role)
            if sample is None or not sample.valid or not math.isfinite(sample.value):
                return None
            speeds.append(sample.value if sample.kind is ChannelKind.CODE else 0.0)
        log_t = self._log_time_ns(snapshot.t_ns - self.period_ns)
        if log_t is None:
            return None
        begin_ns = snapshot.t_ns - self.period_ns
        start = track.start_pose(log_t, 0.5 * (speeds[0] + speeds[1]), begin_ns)
        if start is None:
            return None
        pose = start.pose
        self._startup_diag(
            f"start from ground truth {track.path.name} row {start.row} (log t "
            f"{start.row_t_ns / 1e9:.6f} s): moved {start.extrapolated_s * 1e3:.1f} ms at the "
            f"first wheel speed {start.speed_mps:.3f} m/s to x {pose.x_m:.3f} m, y "
            f"{pose.y_m:.3f} m, heading {math.degrees(pose.theta_rad):.3f} deg"
            + (f" ({start.heading_rule})" if start.heading_rule else "")
        )
        return pose

    def _ready_to_start(self, snapshot: Snapshot) -> bool:
        """Start the pipeline on this snapshot? With a ``[truth]`` start, only once the
        start pose can be made (the ticks before it keep their /raw/can frames). A truth
        that cannot give one (``TruthFileError``, e.g. no start heading at rest) stops
        the run: :meth:`_start_failed`."""
        if self.truth_track is None or not self.config.start.from_truth:
            return True
        try:
            self._file_start = self._start_from_file_truth(snapshot)
        except TruthFileError as exc:
            self._start_failed(str(exc))
            return False
        return self._file_start is not None

    def _start_failed(self, message: str) -> None:
        """The ``[truth]`` file cannot give the start pose: a user mistake known only
        once the data flows. The run stops cleanly (the MCAP file is finished, with the
        error in /diagnostics); the summary's ``stop_reason`` holds the one-line message,
        which ``posd run`` prints as its error (exit status 2). Not logged here, so that
        stderr carries it once."""
        line = " ".join(message.split()) or "the ground truth gives no start pose"
        self._diag_inbox.append((m.LOG_ERROR, f"no start pose: {line}", "posd.truth"))
        self.request_stop(STOPPED_BY_START_ERROR, line)

    def _end_of_data(self, tick_index: int) -> None:
        """The backend's recording has delivered its last record (``Backend.exhausted``)
        at tick ``tick_index``: stop after this tick, as on SIGTERM."""
        detail = f"end of recorded data at tick {tick_index}"
        if self.pipeline is None:
            detail += ", before the estimators started"
            if self.truth_track is not None and self.config.start.from_truth:
                detail += (
                    f" (no start pose from the ground truth {self.truth_track.path.name} "
                    "within the recording)"
                )
        self._startup_diag(detail)
        self.request_stop(STOPPED_BY_END_OF_DATA, detail)

    def _truth_source(self) -> str | None:
        """What the run's truth is, in words, for the summary (None without truth)."""
        backend = self._backend
        if backend is not None and backend.has_truth:
            return backend.truth_label
        if self.truth_track is not None:
            return f"ground truth ({self.truth_track.path.name})"
        return None

    def _make_pipeline(self, snapshot: Snapshot) -> Pipeline:
        cfg = self.config
        start = start_pose(cfg, snapshot.t_ns, snapshot.truth)
        if cfg.start.from_truth and self._file_start is not None:
            start = self._file_start
        ignored = sorted(cfg.start.model_fields_set & {"x_m", "y_m", "theta_rad"})
        truth_pose = snapshot.truth is not None or self._file_start is not None
        if cfg.start.from_truth and ignored and truth_pose:
            self._report(
                m.LOG_WARNING,
                "start: [start] " + ", ".join(ignored) + " ignored: from_truth = true (the "
                "default) starts from the ground truth's pose; set [start] from_truth = false "
                "to start from them",
                "posd",
            )
        self._start_used = start
        return build_pipeline(
            cfg,
            start=start,
            wall=self._wall,
            geometry=self._geometry_value,
            code_label=self._code_label,
            has_truth=snapshot.truth is not None or self.truth_track is not None,
            has_can=self._has_can,
            on_diagnostic=self._echo_diagnostic,
        )

    def _echo_diagnostic(self, level: int, text: str) -> None:
        if level >= m.LOG_WARNING:
            log.warning(text) if level == m.LOG_WARNING else log.error(text)

    def _can_records(
        self, frames: list[Any], tick_t_ns: int
    ) -> list[tuple[str, int, dict[str, Any]]]:
        """``/raw/can`` records; log_time is the tick that drained them (the acquisition
        time), the interface's own timestamp is kept in the message."""
        wall_t = tick_t_ns + self._wall.offset_ns
        out = []
        for frame in frames:
            data = bytes(frame.data)
            channel = getattr(frame, "channel", None)
            out.append(
                (
                    "/raw/can",
                    wall_t,
                    {
                        "t_ns": tick_t_ns,
                        "timestamp_s": float(getattr(frame, "timestamp", 0.0) or 0.0),
                        "arbitration_id": int(frame.arbitration_id),
                        "is_extended_id": bool(frame.is_extended_id),
                        "is_error_frame": bool(getattr(frame, "is_error_frame", False)),
                        "is_remote_frame": bool(getattr(frame, "is_remote_frame", False)),
                        "dlc": int(getattr(frame, "dlc", len(data))),
                        "data": data.hex(),
                        "channel": None if channel is None else str(channel),
                    },
                )
            )
        return out

    async def _tick_loop(self) -> None:
        cfg = self.config
        ticker: RealtimeTicker | ReplayTicker
        offline = cfg.daq.offline
        n_ticks = (
            None if cfg.daq.duration_s is None else round(cfg.daq.duration_s * cfg.daq.rate_hz)
        )
        if offline:
            backend = self._backend
            t0 = int(getattr(backend, "replay_start_ns", None) or monotonic_ns())
            times: Iterator[int]
            if n_ticks is None:
                # a recording replayed in lockstep: until it is exhausted
                times = (t0 + k * self.period_ns for k in itertools.count())
            else:
                times = uniform_times(t0, self.period_ns, n_ticks)
            ticker = ReplayTicker(times, self.period_ns)
        else:
            ticker = RealtimeTicker(
                self.period_ns, round(cfg.daq.late_tolerance_ms * 1e6), end_index=n_ticks
            )
        self.ticker = ticker
        sink = self.sink
        assert sink is not None
        notifier = self.notifier
        wd_interval_ns = (
            None
            if notifier.watchdog_interval_s is None
            else round(notifier.watchdog_interval_s * 1e9)
        )
        last_ping = 0
        last_status = 0
        last_bus_check = monotonic_ns()
        last_fused_ns = 0
        ready = False
        overruns = 0
        pending_records: list[tuple[str, int, Any]] = []
        histogram = self.histogram
        live_stats = None if self.live is None else self.live.stats
        while not self._stop_requested:
            if n_ticks is not None and ticker.next_index >= n_ticks:
                self.request_stop(STOPPED_BY_DURATION)
                break
            tick = await ticker.next_tick()
            if n_ticks is not None and tick.index >= n_ticks:
                # woke after the end: the slots up to it were missed, nothing to sample
                self.request_stop(STOPPED_BY_DURATION)
                break
            histogram.add(tick.stall_ns)
            snapshot, frames, read_ns = await self._acquire(tick)
            if snapshot is not None:
                snapshot = self._with_file_truth(snapshot)
            pipeline = self.pipeline
            if pipeline is None and snapshot is not None and self._ready_to_start(snapshot):
                pipeline = self.pipeline = self._make_pipeline(snapshot)
            stats = ticker.stats
            timing = TickTiming(
                late_total=stats.late,
                missed_total=stats.missed,
                overruns_total=overruns,
                hal_read_ns=read_ns,
                queue_depth=sink.depth,
                dropped_total=sink.queue_stats.messages_dropped,
                live_lag_reports=0 if live_stats is None else live_stats.lag_reports,
            )
            if pipeline is None:
                # no data yet (backend not open): keep the timing record and diagnostics
                records = pending_records
                pending_records = []
                off = self._wall.offset_ns
                while self._diag_inbox:
                    level, text, name = self._diag_inbox.popleft()
                    wall_t = monotonic_ns() + off
                    records.append(
                        ("/diagnostics", wall_t, m.log_record(wall_t, level, text, name))
                    )
                records.append(("/daq/timing", tick.wake_ns + off, timing_message(tick, timing, 0)))
            else:
                while self._diag_inbox:
                    level, text, name = self._diag_inbox.popleft()
                    pipeline.queue_diagnostic(tick.deadline_ns, level, text, name)
                records = pipeline.process(tick, snapshot, timing)
                if self._start_used is not None:
                    # once: the start pose, stamped with the start of the first interval
                    start, self._start_used = self._start_used, None
                    wall_t = start.t_ns + self._wall.offset_ns
                    records.append(
                        (
                            "/estimate/start",
                            wall_t,
                            m.pose_in_frame(
                                wall_t, NAV_FRAME, start.x_m, start.y_m, start.theta_rad
                            ),
                        )
                    )
                if pipeline.first_fused_tick is not None and snapshot is not None:
                    last_fused_ns = monotonic_ns()
            if frames:
                records.extend(self._can_records(frames, tick.deadline_ns))
            sink.submit(records, block=offline)
            if self._backend_exhausted:
                self._end_of_data(tick.index)
            now = monotonic_ns()
            if now > tick.deadline_ns + self.period_ns:
                overruns += 1
            if not ready and pipeline is not None and pipeline.first_fused_tick is not None:
                ready = True
                notifier.notify("READY=1", f"STATUS=running: first tick fused ({tick.index})")
                # Everything the run keeps from here on (modules, config, pipeline,
                # writer) exists now: the cyclic collector need not walk it again. A full
                # collection of those ~90 000 objects took 31 ms on the virtual robot
                # (three 10 ms slots); frozen, it walks only what the run allocates later
                # (gc.freeze, CPython's documented way to exempt long-lived objects).
                gc.freeze()
                # and from here on, the heap pages the run frees go back to the system
                self._heap_trimmer.start()
            if wd_interval_ns is not None and now - last_ping >= wd_interval_ns:
                fresh = last_fused_ns and now - last_fused_ns < wd_interval_ns
                if fresh:
                    notifier.notify("WATCHDOG=1")
                    last_ping = now
            if now - last_bus_check >= 1_000_000_000:
                last_bus_check = now
                self._once_a_second_reports()
            if notifier.enabled and now - last_status >= 1_000_000_000:
                last_status = now
                faults = (pipeline.stats.faults_detected if pipeline else 0) + self.hal_errors
                notifier.notify(
                    f"STATUS=tick {tick.index}, late {stats.late}, missed {stats.missed}, "
                    f"faults {faults}, dropped {sink.queue_stats.messages_dropped}"
                )
        self.summary.overruns = overruns

    def _once_a_second_reports(self) -> None:
        """The tick loop's once-a-second news into /diagnostics. The shutdown takes the
        run's last second of it in two steps: the bus faults need the open backend."""
        self._check_bus_faults()
        self._writer_side_reports()

    def _writer_side_reports(self) -> None:
        """The live view's news and the MCAP queue's drops since the last look."""
        self._live_reports()
        sink = self.sink
        if sink is None:
            return
        dropped = sink.queue_stats.messages_dropped
        if dropped > self._last_dropped:
            self._report(
                m.LOG_ERROR,
                f"MCAP queue full: {dropped - self._last_dropped} messages dropped in the "
                f"last second ({dropped} in all); sampling went on",
                "posd.mcap",
            )
            self._last_dropped = dropped

    def _check_bus_faults(self) -> None:
        """Report the bus-fault counters that grew since the last check (CAN backend)."""
        stats_fn = getattr(self._backend, "stats", None)
        if not callable(stats_fn) or not self._backend_ok:
            return
        try:
            stats = stats_fn()
        except (HalError, OSError, RuntimeError) as exc:
            log.warning("cannot read the backend's counters: %s", exc)
            return
        previous, self._bus_stats = self._bus_stats, dict(stats)
        grown = {
            k: stats[k] - previous.get(k, 0)
            for k in getattr(self._backend, "fault_counters", ())
            if k in stats and stats[k] > previous.get(k, 0)
        }
        if grown:
            self.bus_faults += sum(grown.values())
            detail = ", ".join(f"+{n} {k}" for k, n in grown.items())
            last = getattr(self._backend, "last_fault", "") or ""
            self._report(
                m.LOG_WARNING,
                f"bus faults in the last second: {detail}" + (f" (last: {last})" if last else ""),
                "posd.bus",
            )

    async def _shutdown(self) -> None:
        loop = asyncio.get_running_loop()
        if self._hal_future is not None:
            with contextlib.suppress(BaseException):
                await asyncio.wait_for(asyncio.shield(self._hal_future), 1.0)
        # the run's last second of the once-a-second news: the bus faults before the close
        self._check_bus_faults()
        backend = self._backend
        if backend is not None:
            try:
                await loop.run_in_executor(self._hal_pool, backend.close)
            except (HalError, OSError) as exc:
                log.error("closing the backend: %s", exc)
        if self._companion is not None:
            try:
                await loop.run_in_executor(self._hal_pool, self._companion.stop)
            except (HalError, OSError) as exc:
                log.error("stopping the emulator: %s", exc)
        self._hal_pool.shutdown(wait=False, cancel_futures=True)
        self._heap_trimmer.stop()
        # and the rest as late as can be, before the inbox is written: a client that
        # lagged or left, or messages dropped, just before the end are in the file too
        self._writer_side_reports()
        if self.sink is not None and self._diag_inbox:
            records = []
            off = self._wall.offset_ns
            while self._diag_inbox:
                level, text, name = self._diag_inbox.popleft()
                if self.pipeline is not None:
                    records.append(
                        self.pipeline.diagnostic(monotonic_ns(), level, text, name, echo=False)
                    )
                else:
                    wall_t = monotonic_ns() + off
                    records.append(
                        ("/diagnostics", wall_t, m.log_record(wall_t, level, text, name))
                    )
            self.sink.submit(records)
        if self.sink is not None:
            await loop.run_in_executor(None, self.sink.stop)
        if self.live is not None and not self.live.stop():  # after its publisher, the writer
            log.warning("live view: a client that stopped reading held up the close for 1 s")
        self.notifier.close()

    def _fill_summary(self, seconds: float, cpu: float) -> None:
        s = self.summary
        cfg = self.config
        s.seconds = seconds
        s.cpu_seconds = cpu
        s.rate_hz = cfg.daq.rate_hz
        s.late_tolerance_ms = cfg.daq.late_tolerance_ms
        s.stopped_by = self.stop_reason
        s.stop_reason = self.stop_detail
        s.truth_source = self._truth_source()
        s.channels = len(cfg.hal.channels)
        s.hal_errors = self.hal_errors
        s.bus_faults = self.bus_faults
        if self.ticker is not None:
            st = self.ticker.stats
            s.ticks, s.late, s.missed = st.ticks, st.late, st.missed
            s.missed_indices = list(st.missed_indices)
        h = self.histogram
        s.lateness_p50_ms = h.percentile_ns(50) / 1e6
        s.lateness_p99_ms = h.percentile_ns(99) / 1e6
        s.lateness_max_ms = h.max_ns / 1e6
        p = self.pipeline
        if p is not None:
            ps = p.stats
            s.snapshots = ps.fused + ps.fusion_errors
            s.invalid_samples = ps.invalid_samples
            s.sensor_faults = ps.sensor_faults
            s.change_events = ps.change_events
            s.fusion_errors = ps.fusion_errors
            s.faults_detected = ps.faults_detected + self.hal_errors + self.bus_faults
            s.distance_m = ps.distance_m
            if ps.last_truth is not None:
                s.truth_distance_m = ps.truth_distance_m
            s.end_point_error_m = ps.end_point_error_m
            if ps.last_pose is not None:
                s.final_pose = (ps.last_pose.x_m, ps.last_pose.y_m, ps.last_pose.theta_rad)
            s.sensor_errors = dict(ps.sensor_errors)
        else:
            s.faults_detected = self.hal_errors + self.bus_faults
        if self.sink is not None:
            w = self.sink.writer
            sizes: dict[str, int] = {}
            for f in w.files:  # only the files that are there (one may have been removed)
                with contextlib.suppress(OSError):
                    sizes[str(f)] = f.stat().st_size
            s.files = list(sizes)
            s.mcap_bytes = sum(sizes.values())
            s.files_lost = w.stats.files_lost
            s.messages_written = w.stats.messages_written
            s.messages_dropped = self.sink.queue_stats.messages_dropped + w.stats.messages_lost
            s.write_errors = w.stats.write_errors
            qs = self.sink.queue_stats
            if self.live is not None:
                s.live_url = self.live.url
                s.live_clients = self.live.stats.clients_seen
                s.live_lag_reports = self.live.stats.lag_reports
            if qs.batches_written:
                s.writer_cpu_us_per_tick = qs.write_ns / qs.batches_written / 1e3


TEST_STALL_ENV = "POSD_TEST_STALL_HAL_READ"
"""test-only fault hook, ``READ:SECONDS``: the READ-th HAL read (1-based) sleeps SECONDS
first, standing in for a hung device driver (on the HAL thread) or a stuck sampling path
(virtual backend, read inline); tests/test_faults_process.py checks that the watchdog
pings stop"""


def _test_stall_from_env() -> tuple[int, float]:
    text = os.environ.get(TEST_STALL_ENV, "")
    if not text:
        return 0, 0.0
    read, _, seconds = text.partition(":")
    try:
        return int(read), float(seconds)
    except ValueError:
        raise ConfigFileError(f"{TEST_STALL_ENV}={text!r}: expected READ:SECONDS") from None
