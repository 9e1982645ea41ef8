"""The robot's sensor microcontroller, emulated: ``posd_mcu.dbc`` frames from the simulator.

Every 10 ms cycle the MCU latches both rear-wheel counters and samples the three ADC
channels (the raw values :class:`hal.virtual.simulator.VirtualRobot` gives), then sends
``MCU_ENCODERS`` and ``MCU_IMU`` with the cycle number (``SEQ``, 8 bits) and its own
microsecond clock (``TIMESTAMP_US``, 24 bits), and every tenth cycle ``MCU_STATUS``
(heartbeat). Seeded fault injection: :class:`McuFaults`. In-process or from a shell::

    python -m hal.can.mcu_emulator --interface virtual --channel posd-mcu --duration 10
    python -m hal.can.mcu_emulator --slcan-pty /tmp/ttyPOSD --loss 0.1   # an slcan adapter
"""

from __future__ import annotations

import argparse
import contextlib
import random
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import can
from pydantic import BaseModel, ConfigDict, Field

from hal.can import POSD_MCU_DBC
from hal.can.dbc import load_dbc

ENCODERS_ID = 0x100
IMU_ID = 0x101
STATUS_ID = 0x1F0
STATUS_EVERY_CYCLES = 10
STATE_RUN = 1
STATE_FAULT = 2

FrameSink = Callable[[can.Message], None]

if TYPE_CHECKING:  # what the MCU reads each cycle, and from what
    from hal.virtual.simulator import RawReading as RawSample
    from hal.virtual.simulator import VirtualRobot as RawSource


class McuFaults(BaseModel):
    """Fault injection. Probabilities are per frame (loss, wrong length, unknown ID) or
    per cycle (garbage burst, error frame); silent periods are [start_s, end_s) of MCU time."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    loss_probability: float = Field(default=0.0, ge=0.0, le=1.0)
    wrong_length_probability: float = Field(default=0.0, ge=0.0, le=1.0)
    unknown_id_probability: float = Field(default=0.0, ge=0.0, le=1.0)
    garbage_burst_probability: float = Field(default=0.0, ge=0.0, le=1.0)
    garbage_burst_frames: int = Field(default=5, ge=1)
    error_frame_probability: float = Field(default=0.0, ge=0.0, le=1.0)
    silent_periods_s: tuple[tuple[float, float], ...] = ()
    fault_state_periods_s: tuple[tuple[float, float], ...] = ()
    """MCU_STATUS reports STATE FAULT (ADC fault flag) over these periods"""


@dataclass
class McuStats:
    cycles: int = 0
    frames_sent: int = 0
    frames_lost: int = 0
    wrong_length_sent: int = 0
    unknown_id_sent: int = 0
    garbage_sent: int = 0
    error_frames_sent: int = 0
    silent_cycles: int = 0
    send_errors: int = 0


def default_robot(seed: int = 0, scenario_name: str | None = None) -> RawSource:
    """The simulator on one of the paper's scenarios (the first by default)."""
    from hal.virtual.params import SimulatorParams
    from hal.virtual.scenario import find_scenario
    from hal.virtual.simulator import VirtualRobot

    scenario = find_scenario(scenario_name, None, "--scenario")
    return VirtualRobot(SimulatorParams(), scenario, seed)


class McuEmulator:
    """Turns simulator samples into posd_mcu frames and hands them to ``sink`` (a bus's
    ``send`` or an slcan adapter's ``write_frame``)."""

    def __init__(
        self,
        sink: FrameSink | can.BusABC,
        *,
        source: RawSource | None = None,
        seed: int = 0,
        faults: McuFaults | None = None,
        clock_start_us: int = 12_345_678,
        counter_bits: int = 16,
    ) -> None:
        self._send: FrameSink = sink.send if isinstance(sink, can.BusABC) else sink
        self.source: RawSource = source if source is not None else default_robot(seed)
        self.faults = faults or McuFaults()
        self.rng = random.Random(seed ^ 0x5EED)
        self.db = load_dbc(POSD_MCU_DBC)
        self._encoders = self.db.get_message_by_frame_id(ENCODERS_ID)
        self._imu = self.db.get_message_by_frame_id(IMU_ID)
        self._status = self.db.get_message_by_frame_id(STATUS_ID)
        known = {int(m.frame_id) for m in self.db.messages}
        self._unknown_ids = [i for i in range(0x700, 0x7F0) if i not in known]
        self._clock_start_us = clock_start_us
        self._counter_mask = (1 << counter_bits) - 1
        self.stats = McuStats()
        self.last_sample: RawSample | None = None
        self._heartbeat = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.sent_log: list[can.Message] | None = None
        """when a list, every frame sent is appended (tests)"""

    # -- one cycle -------------------------------------------------------------------

    def frames_for(self, sample: RawSample) -> list[can.Message]:
        """The cycle's correct frames (no faults applied)."""
        seq = sample.index & 0xFF
        ts = (self._clock_start_us + sample.t_ns // 1000) & 0xFFFFFF
        enc = self._encoders.encode(
            {
                "ENC_LEFT": sample.counts_left & self._counter_mask,
                "ENC_RIGHT": sample.counts_right & self._counter_mask,
                "SEQ": seq,
                "TIMESTAMP_US": ts,
            }
        )
        imu = self._imu.encode(
            {
                "GYRO_CODE": sample.gyro_code,
                "ACCEL_X_CODE": sample.accel_x_code,
                "ACCEL_Y_CODE": sample.accel_y_code,
                "SEQ": seq,
                "TIMESTAMP_US": ts,
            }
        )
        stamp = sample.t_ns / 1e9  # kept only by a bus that preserves timestamps
        frames = [
            can.Message(
                timestamp=stamp, arbitration_id=ENCODERS_ID, data=enc, is_extended_id=False
            ),
            can.Message(timestamp=stamp, arbitration_id=IMU_ID, data=imu, is_extended_id=False),
        ]
        if sample.index % STATUS_EVERY_CYCLES == 0:
            self._heartbeat = (self._heartbeat + 1) & 0xFF
            t_s = sample.t_ns / 1e9
            faulty = any(a <= t_s < b for a, b in self.faults.fault_state_periods_s)
            status = self._status.encode(
                {
                    "STATE": STATE_FAULT if faulty else STATE_RUN,
                    "FAULT_FLAGS": 0x01 if faulty else 0,
                    "HEARTBEAT": self._heartbeat,
                    "FW_VERSION": 1,
                }
            )
            frames.append(
                can.Message(
                    timestamp=stamp, arbitration_id=STATUS_ID, data=status, is_extended_id=False
                )
            )
        return frames

    def _silent(self, t_s: float) -> bool:
        return any(start <= t_s < end for start, end in self.faults.silent_periods_s)

    def _random_frame(self) -> can.Message:
        length = self.rng.randint(0, 8)
        return can.Message(
            arbitration_id=self.rng.randint(0, 0x7FF),
            data=bytes(self.rng.getrandbits(8) for _ in range(length)),
            is_extended_id=False,
        )

    def step(self) -> list[can.Message]:
        """Run one cycle: sample, encode, apply faults, send. Returns what was sent."""
        sample = self.source.sample()
        self.last_sample = sample
        self.stats.cycles += 1
        faults, rng = self.faults, self.rng
        if self._silent(sample.t_ns / 1e9):
            self.stats.silent_cycles += 1
            return []
        out: list[can.Message] = []
        for frame in self.frames_for(sample):
            if rng.random() < faults.loss_probability:
                self.stats.frames_lost += 1
                continue
            if rng.random() < faults.wrong_length_probability:
                keep = rng.choice([n for n in range(9) if n != len(frame.data)])
                data = (bytes(frame.data) + bytes(8))[:keep]
                frame = can.Message(
                    timestamp=frame.timestamp,
                    arbitration_id=frame.arbitration_id,
                    data=data,
                    is_extended_id=False,
                )
                self.stats.wrong_length_sent += 1
            out.append(frame)
        if rng.random() < faults.unknown_id_probability:
            out.append(
                can.Message(
                    arbitration_id=rng.choice(self._unknown_ids),
                    data=bytes(rng.getrandbits(8) for _ in range(8)),
                    is_extended_id=False,
                )
            )
            self.stats.unknown_id_sent += 1
        if rng.random() < faults.garbage_burst_probability:
            for _ in range(faults.garbage_burst_frames):
                out.append(self._random_frame())
                self.stats.garbage_sent += 1
        if rng.random() < faults.error_frame_probability:
            out.append(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)))
            self.stats.error_frames_sent += 1
        for frame in out:
            try:
                self._send(frame)
            except (can.CanError, OSError) as exc:
                self.stats.send_errors += 1
                if self.stats.send_errors == 1:
                    print(f"mcu_emulator: send failed: {exc}")
                continue
            self.stats.frames_sent += 1
            if self.sent_log is not None:
                self.sent_log.append(frame)
        return out

    # -- running ---------------------------------------------------------------------

    def run(self, duration_s: float | None = None, *, realtime: bool = True) -> None:
        """Send cycles until ``duration_s`` of MCU time (None: until :meth:`stop`), at
        10 ms absolute deadlines when ``realtime``, else as fast as possible."""
        period_s = 0.01
        start = time.monotonic()
        k = 0
        while not self._stop.is_set():
            if duration_s is not None and k * period_s >= duration_s:
                break
            self.step()
            k += 1
            if realtime:
                delay = start + k * period_s - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    break

    def start(self, *, realtime: bool = True, duration_s: float | None = None) -> None:
        """Run in a background thread."""
        self._stop.clear()
        self._thread = threading.Thread(
            target=self.run,
            kwargs={"duration_s": duration_s, "realtime": realtime},
            name="mcu-emulator",
            daemon=True,
        )
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m hal.can.mcu_emulator", description=__doc__.split("\n")[0]
    )
    p.add_argument("--interface", default="virtual", help="python-can interface (default virtual)")
    p.add_argument("--channel", default="posd-mcu", help="python-can channel")
    p.add_argument("--bitrate", type=int, default=None)
    p.add_argument(
        "--slcan-pty",
        metavar="LINK",
        default=None,
        help="instead of a bus: emulate an slcan adapter on a pty, symlinked at LINK",
    )
    p.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
    p.add_argument("--fast", action="store_true", help="as fast as possible, not every 10 ms")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenario", default=None, help="simulator scenario name")
    p.add_argument("--loss", type=float, default=0.0, help="frame loss probability")
    p.add_argument("--garbage", type=float, default=0.0, help="garbage burst probability/cycle")
    p.add_argument("--wrong-length", type=float, default=0.0)
    p.add_argument("--unknown-id", type=float, default=0.0)
    p.add_argument(
        "--silent",
        action="append",
        default=[],
        metavar="START:END",
        help="a silent period in seconds (repeatable)",
    )
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    silent = tuple((float(a), float(b)) for a, b in (s.split(":", 1) for s in args.silent))
    faults = McuFaults(
        loss_probability=args.loss,
        garbage_burst_probability=args.garbage,
        wrong_length_probability=args.wrong_length,
        unknown_id_probability=args.unknown_id,
        silent_periods_s=silent,
    )
    source = default_robot(args.seed, args.scenario)
    closers: list[Callable[[], Any]] = []
    if args.slcan_pty:
        from hal.can.slcan_adapter import SlcanAdapter

        adapter = SlcanAdapter(link_path=args.slcan_pty)
        adapter.start()
        closers.append(adapter.stop)
        sink: FrameSink = adapter.write_frame
        print(
            f"slcan adapter on {adapter.port} "
            f"(python-can: interface='slcan', channel={adapter.port!r})"
        )
    else:
        kwargs: dict[str, Any] = {"interface": args.interface, "channel": args.channel}
        if args.bitrate:
            kwargs["bitrate"] = args.bitrate
        bus = can.Bus(**kwargs)
        closers.append(bus.shutdown)
        sink = bus.send
        print(f"MCU emulator on {args.interface}:{args.channel}")
    emulator = McuEmulator(sink, source=source, seed=args.seed, faults=faults)
    try:
        emulator.run(args.duration, realtime=not args.fast)
    except KeyboardInterrupt:
        pass
    finally:
        for close in closers:
            with contextlib.suppress(Exception):
                close()
    print(f"mcu_emulator: {emulator.stats}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
