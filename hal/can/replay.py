"""Replay a CAN log (candump ``.log``, or anything :class:`can.LogReader` reads) onto
python-can buses, at its recorded timing (times a speed factor) or as fast as possible.

A log can hold several buses (comma2k19: ``can0`` powertrain, ``can1`` radar); each
recorded channel is sent to the bus mapped to it, and unmapped channels are skipped, so a
backend listening on the powertrain bus sees only ``can0`` frames, as on the car.

Frames keep their recorded ``timestamp``; a receiver sees it only when the sending bus
preserves timestamps (python-can ``virtual``: ``preserve_timestamps=True``), which the
backend's ``time_source = "frame"`` uses for offline runs.

From a shell::

    python -m hal.can.replay ../shared/data/comma2k19/can.log --map can0=comma2k19-can0 \\
        --interface virtual --speed 1.0          # --speed 0: as fast as possible
"""

from __future__ import annotations

import argparse
import contextlib
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import can


@dataclass
class ReplayStats:
    frames_read: int = 0
    frames_sent: int = 0
    frames_skipped: int = 0
    """frames of channels with no bus mapped (or outside the time window)"""
    send_errors: int = 0
    max_lag_s: float = 0.0
    """worst lateness of a send against its scheduled time (real-time replay)"""
    log_span_s: float = 0.0
    wall_s: float = 0.0


class LogReplayer:
    """Replays ``path`` onto ``buses`` (recorded channel name -> bus; a single bus takes
    every channel in ``channels``, or all) at ``speed`` times the recorded timing (None or
    0: as fast as possible), over a window ``start_s`` / ``duration_s`` of the log."""

    def __init__(
        self,
        path: str | Path,
        buses: Mapping[str, can.BusABC] | can.BusABC,
        *,
        channels: Sequence[str] | None = None,
        speed: float | None = 1.0,
        start_s: float = 0.0,
        duration_s: float | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"CAN log {self.path} not found")
        if isinstance(buses, can.BusABC):
            self._single: can.BusABC | None = buses
            self._buses: dict[str, can.BusABC] = {}
            self._channels = None if channels is None else set(channels)
        else:
            self._single = None
            self._buses = dict(buses)
            self._channels = set(self._buses)
        if speed is not None and speed < 0:
            raise ValueError(f"speed must be >= 0 (0 or None: as fast as possible), got {speed}")
        self.speed = speed if speed else None
        self.start_s = start_s
        self.duration_s = duration_s
        self.stats = ReplayStats()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.log_first_s: float | None = None
        """timestamp of the log's first frame (its own clock, s), once read"""
        self.started_monotonic_ns: int | None = None
        """``time.monotonic_ns()`` when a timed :meth:`run` started (its rel = 0)"""
        self.finished = False
        """True once the log's (window's) last frame was handed out to be sent: the
        replay has nothing more (a :meth:`stop` before the end leaves it False)"""
        self.finished_monotonic_ns: int | None = None
        """``time.monotonic_ns()`` when :attr:`finished` became True"""

    def _bus_for(self, channel: object) -> can.BusABC | None:
        name = None if channel is None else str(channel)
        if self._single is not None:
            if self._channels is None or name in self._channels:
                return self._single
            return None
        return self._buses.get(name or "")

    def frames(self) -> Iterator[tuple[float, can.BusABC, can.Message]]:
        """(seconds from the log start, bus, frame) of every frame to send. Asked for the
        item after the last (its caller has sent the last frame), it sets
        :attr:`finished`; a caller that stops iterating earlier leaves it False."""
        first: float | None = None
        end = None if self.duration_s is None else self.start_s + self.duration_s
        reader = can.LogReader(str(self.path))
        try:
            for msg in reader:
                self.stats.frames_read += 1
                if first is None:
                    first = msg.timestamp
                    self.log_first_s = first
                rel = msg.timestamp - first
                bus = self._bus_for(msg.channel)
                if bus is None or rel < self.start_s:
                    self.stats.frames_skipped += 1
                    continue
                if end is not None and rel > end:
                    break
                yield rel - self.start_s, bus, msg
            self.finished_monotonic_ns = time.monotonic_ns()
            self.finished = True
        finally:
            stop = getattr(reader, "stop", None)
            if callable(stop):
                stop()

    def send(self, bus: can.BusABC, msg: can.Message) -> None:
        """Send one frame (counted; a send error is counted, not raised)."""
        try:
            bus.send(msg)
        except can.CanError:
            self.stats.send_errors += 1
        else:
            self.stats.frames_sent += 1

    def log_time_ns(self, monotonic_t_ns: int) -> int | None:
        """The log-clock time (ns) a timed replay (:meth:`run`, speed > 0) is at when
        ``time.monotonic_ns()`` reads ``monotonic_t_ns``: frames recorded at that log time
        are being sent then. None before the first frame, or as fast as possible."""
        if self.speed is None or self.started_monotonic_ns is None or self.log_first_s is None:
            return None
        origin_ns = round((self.log_first_s + self.start_s) * 1e9)
        return origin_ns + round((monotonic_t_ns - self.started_monotonic_ns) * self.speed)

    def run(self) -> ReplayStats:
        """Replay (blocking) until the log ends or :meth:`stop`."""
        wall0 = time.perf_counter()
        # perf_counter and monotonic are both CLOCK_MONOTONIC on Linux; the pair is read
        # together so log_time_ns maps the daemon's monotonic ticks onto the log clock
        self.started_monotonic_ns = time.monotonic_ns() + round((wall0 - time.perf_counter()) * 1e9)
        last_rel = 0.0
        for rel, bus, msg in self.frames():
            if self._stop.is_set():
                break
            if self.speed is not None:
                due = wall0 + rel / self.speed
                delay = due - time.perf_counter()
                if delay > 0.0005:
                    if self._stop.wait(delay):
                        break
                else:
                    self.stats.max_lag_s = max(self.stats.max_lag_s, -delay)
            self.send(bus, msg)
            last_rel = rel
        self.stats.log_span_s = last_rel
        self.stats.wall_s = time.perf_counter() - wall0
        return self.stats

    def start(self) -> None:
        """Replay in a background thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="can-replay", daemon=True)
        self._thread.start()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for a background replay; True when it has finished."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def stop(self) -> None:
        self._stop.set()
        self.join(5.0)


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m hal.can.replay", description=__doc__.split("\n")[0])
    p.add_argument("log", help="CAN log file (candump .log, .asc, .blf, ...)")
    p.add_argument("--interface", default="virtual", help="python-can interface")
    p.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="LOGCHAN=BUSCHAN",
        help="send the log's channel LOGCHAN to bus channel BUSCHAN (repeatable)",
    )
    p.add_argument("--speed", type=float, default=1.0, help="time factor; 0: as fast as possible")
    p.add_argument("--start", type=float, default=0.0, help="seconds into the log")
    p.add_argument("--duration", type=float, default=None)
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    mapping = dict(item.split("=", 1) for item in args.map) or {"can0": "can0"}
    buses = {
        log_ch: can.Bus(interface=args.interface, channel=bus_ch, preserve_timestamps=True)
        if args.interface == "virtual"
        else can.Bus(interface=args.interface, channel=bus_ch)
        for log_ch, bus_ch in mapping.items()
    }
    replayer = LogReplayer(
        args.log, buses, speed=args.speed, start_s=args.start, duration_s=args.duration
    )
    try:
        stats = replayer.run()
    except KeyboardInterrupt:
        stats = replayer.stats
    finally:
        for bus in buses.values():
            with contextlib.suppress(Exception):
                bus.shutdown()
    print(f"replay: {stats}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
