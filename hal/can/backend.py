"""The CAN bridge backend (registry name ``can``): HAL channels from a python-can bus.

Options: :class:`CanOptions` (``[hal.options]``; working configs in ``configs/can-*.toml``
and ``configs/comma2k19.toml``). A channel's ``address`` is ``"MESSAGE.SIGNAL"`` of the DBC
and its ``bits`` (and ``signed``) must equal the signal's. A code channel without a
``[calibration]`` table is calibrated with the DBC's factor/offset times the channel option
``unit_scale`` (km/h -> m/s: 1/3.6, deg/s -> rad/s: pi/180, a sign flip: -1); a table
replaces it and maps the raw integer (the MCU's ADC codes, whose DBC scaling is 1). Wheel
*speed* channels (comma2k19's WHEEL_SPEEDS) are code channels on the wheel roles in m/s; the
daemon integrates them to distance per tick, the backend does not.

Threading: a :class:`can.Notifier` hands each frame to a listener that checks and decodes
it and appends it to a per-message pending queue under a lock. With an asyncio loop
(``loop=`` given, or :meth:`CanBackend.open` called inside a running loop) the Notifier
dispatches into that loop (its reader thread blocks in ``recv`` and uses
``call_soon_threadsafe``); without one its own thread runs the listener. Either way
:meth:`read_all` may be called from the loop or from the daemon's worker thread. Close the
backend before closing its loop.

Time: ``read_all(t_ns)`` consumes every pending frame stamped at or before ``t_ns`` and
holds the newest (sample-and-hold: counters are cumulative, rate signals keep their value
and age, and the base marks a value older than ``stale_timeout_s`` 'stale'); later frames
wait for the next tick. The stamp (``time_source``): ``receive`` = ``monotonic_ns()`` when
the listener sees the frame; ``interface`` = the driver's ``msg.timestamp`` (wall clock)
mapped to monotonic once at open; ``frame`` = ``msg.timestamp`` as is (a replay with
preserved timestamps, offline); ``mcu`` = the MCU's own clock signal, unwrapped and mapped
onto the receive clock by a minimum-latency offset.

A frame's own time (``interface``, ``mcu``) is used only from ``frame_time_window_s`` before
its receive time (0.1 s: ten frame periods, twice the shipped configs' stale timeout) to a
tenth of that after it: a frame is sampled before it is received, and a spoofed time
accepted ahead would pull the minimum-latency offset, and every later stamp, down by as
much. Outside it the frame is stamped with its receive time, counted in ``time_faults`` and
leaves the clock mapping alone, so a garbled TIMESTAMP cannot move the acquisition time
(before: up to 12.7 s). A real jump of the MCU's clock (a restart) is taken after three
consecutive implausible frames of one message (``mcu_clock_rebase``).

Faults (counted in :meth:`CanBackend.stats`, logged, never fatal): unknown IDs, known but
unmapped IDs, wrong DLC/length, undecodable data, remote frames, malformed serial lines
(slcan), error frames and bus-off, sequence gaps (the affected samples are
'sequence_gap'), duplicates, buffer overflows, bus exceptions. A bus exception or a bus-off
closes the bus; a supervisor thread reconnects with exponential backoff while the samples
go stale. Every received frame is kept for the daemon's ``/raw/can`` topic in a bounded
buffer (:meth:`CanBackend.drain_frames`, overflow counted).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import can
from cantools.database.can import Database
from pydantic import BaseModel, ConfigDict, Field, field_validator

from hal.base import (
    Backend,
    Calibration,
    Channel,
    ChannelConfig,
    RawReader,
    RawReading,
)
from hal.calibration import LinearCalibration
from hal.can.dbc import (
    SignalSpec,
    find_message,
    find_signal,
    load_dbc,
    resolve_data_path,
    signal_spec,
)
from hal.can.decoder import DecodedFrame, FrameDecoder
from hal.can.errors import BusError, CanConfigError, FrameError
from hal.can.mcu_emulator import McuEmulator, McuFaults
from hal.can.replay import LogReplayer
from hal.clock import WallClock, monotonic_ns
from hal.config import CounterChannelConfig, HalConfig, UnitScale, validate_options
from hal.types import Reason, Truth

log = logging.getLogger("hal.can")

# SocketCAN error-frame classes (linux/can/error.h), carried in an error frame's ID.
CAN_ERR_BUSOFF = 0x040

REPLAY_DELIVERY_GRACE_NS = 1_000_000_000
"""timed replay: a read this long (ns, monotonic) after the replayer sent its last frame
ends the replay even if some sent frames never arrived (lost in a bus reconnect)"""

STAT_NAMES: tuple[str, ...] = (
    "frames_received",
    "frames_decoded",
    "unknown_id",
    "unmapped",
    "wrong_dlc",
    "decode_error",
    "remote_frame",
    "malformed_line",
    "error_frames",
    "bus_off",
    "sequence_gaps",
    "frames_lost",
    "duplicate_seq",
    "mcu_clock_rebase",
    "time_faults",
    "heartbeats",
    "frames_dropped",
    "pending_overflow",
    "updates_dropped",
    "listener_errors",
    "bus_exceptions",
    "reconnects",
    "reconnect_failures",
)
"""The names :meth:`CanBackend.stats` always reports (all start at 0)."""
_NOT_FAULTS = (
    "frames_received",
    "frames_decoded",
    "mcu_clock_rebase",
    "heartbeats",
    "updates_dropped",  # the drain_updates() buffer of a test or tool, not the bus
)
FAULT_COUNTERS: tuple[str, ...] = tuple(name for name in STAT_NAMES if name not in _NOT_FAULTS)
"""the :data:`STAT_NAMES` that mean a bus fault on a bus of posd's own"""
_SHARED_BUS_TRAFFIC: frozenset[str] = frozenset({"unmapped", "unknown_id"})
"""the fault counters that count other nodes' normal traffic on a shared bus"""


class CanMessageOptions(BaseModel):
    """Per-message options, ``[hal.options.messages.<MESSAGE>]``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sequence_signal: str | None = Field(
        default=None, description="a wrapping sequence counter signal; a skip is a 'sequence_gap'"
    )
    timestamp_signal: str | None = Field(
        default=None, description="the sender's own wrapping clock (time_source = 'mcu')"
    )
    timestamp_scale_s: float = Field(
        default=1e-6, gt=0.0, description="seconds per raw unit of timestamp_signal"
    )


class CanReplayOptions(BaseModel):
    """``[hal.options.replay]``: a LogReplayer sends a recorded log's ``log_channel`` frames
    onto the backend's ``virtual`` channel, through python-can like any sender.

    speed: 1.0 = the recorded timing (a thread started at open); 0 = as fast as possible.
    lockstep: offline, no thread: each ``read_all(t_ns)`` first sends every frame recorded
    at or before ``t_ns`` (log clock) and waits for the listener to have them (needs
    ``time_source = "frame"``; tick from :attr:`CanBackend.replay_start_ns`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    log: str = Field(description="CAN log (candump .log, ...); relative: cwd, then project")
    log_channel: str = Field(default="can0", description="the recorded bus to connect")
    speed: float = Field(default=1.0, ge=0.0)
    lockstep: bool = False
    start_s: float = Field(default=0.0, ge=0.0, description="seconds into the log")
    duration_s: float | None = Field(default=None, gt=0.0)


class CanMcuEmulatorOptions(BaseModel):
    """``[hal.options.mcu_emulator]``: run the MCU emulator (:mod:`hal.can.mcu_emulator`)
    inside the backend in real time, so a config is self-contained for CI: on the
    ``virtual`` channel, or behind an emulated slcan adapter on a pty symlinked at
    ``channel``. Its simulator's truth is the backend's truth."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scenario: str | None = Field(default=None, description="scenario name (default: paper's first)")
    scenarios_file: str | None = Field(default=None, description="TOML with [[scenario]]")
    seed: int = 0
    faults: McuFaults = Field(default_factory=McuFaults)


class CanOptions(BaseModel):
    """``[hal.options]`` of the ``can`` backend."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    interface: str = Field(description="python-can interface name: virtual, slcan, socketcan, ...")
    channel: str | None = Field(default=None, description="the interface's channel")
    bitrate: int | None = Field(default=None, gt=0, description="bit/s; None: as configured")
    bus_kwargs: dict[str, Any] = Field(
        default_factory=dict, description="extra keyword arguments for can.Bus(...)"
    )
    dbc: str = Field(description="DBC file: package:posd_mcu.dbc, or a path")
    messages: dict[str, CanMessageOptions] = Field(default_factory=dict)
    time_source: Literal["receive", "interface", "frame", "mcu"] = "receive"
    frame_time_window_s: float = Field(
        default=0.1,
        gt=0.0,
        le=10.0,
        description="s; interface/mcu: a frame whose own time is more than this before its "
        "receive time, or a tenth of it after, is stamped with the receive time and "
        "counted in time_faults",
    )
    heartbeat_message: str | None = Field(
        default=None, description="the sender's status message (counted as 'heartbeats')"
    )
    heartbeat_state_signal: str | None = Field(
        default=None,
        description="its state signal: a state outside heartbeat_ok_states makes every "
        "sample 'device_error' until a heartbeat reports an OK state again",
    )
    heartbeat_ok_states: list[int] = Field(default_factory=lambda: [1])
    heartbeat_timeout_s: float | None = Field(
        default=None, gt=0.0, description="no heartbeat for this long: 'device_error'"
    )
    frame_buffer: int = Field(
        default=16384, ge=1, description="frames kept for drain_frames() (/raw/can)"
    )
    update_buffer: int = Field(
        default=0, ge=0, description="decoded signal updates kept for drain_updates() (0: off)"
    )
    pending_per_message: int = Field(
        default=256, ge=1, description="frames per message waiting for their tick"
    )
    reconnect_initial_s: float = Field(default=0.05, gt=0.0)
    reconnect_max_s: float = Field(default=2.0, gt=0.0)
    reconnect_after_silence_s: float | None = Field(
        default=None, gt=0.0, description="reconnect when no frame arrived for this long"
    )
    notifier_timeout_s: float = Field(default=0.05, gt=0.0, le=1.0)
    use_event_loop: bool = Field(
        default=True, description="dispatch into the running asyncio loop when open() has one"
    )
    mcu_emulator: CanMcuEmulatorOptions | None = Field(
        default=None, description="run the MCU emulator in-process (see CanMcuEmulatorOptions)"
    )
    replay: CanReplayOptions | None = Field(
        default=None, description="feed the bus from a recorded log (see CanReplayOptions)"
    )
    log_interval_s: float = Field(
        default=10.0, ge=0.0, description="repeat warnings at most this often"
    )
    shared_bus: bool = Field(
        default=False,
        description="the bus also carries other nodes' traffic (a vehicle's bus): frames "
        "not in the DBC or not configured are counted (unknown_id, unmapped) but are "
        "normal traffic, not bus faults; False: a bus of posd's own (the robot's MCU), "
        "where such a frame means a wrong DBC, a wrong ID or a bad node",
    )

    @field_validator("interface")
    @classmethod
    def _known_interface(cls, value: str) -> str:
        from can.interfaces import VALID_INTERFACES

        if value not in VALID_INTERFACES:
            raise ValueError(
                f"unknown python-can interface; known: {', '.join(sorted(VALID_INTERFACES))}"
            )
        return value


class CanChannelOptions(BaseModel):
    """Per-channel ``options`` of a CAN channel."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    unit_scale: UnitScale = Field(default=1.0, description="SI value = DBC value * unit_scale")
    unit: str | None = Field(default=None, description="unit after unit_scale (default: DBC's)")


@dataclass(frozen=True, slots=True)
class SignalUpdate:
    """One decoded signal of one received frame (``drain_updates``; off by default):
    ``frame_index`` counts frames from 1, ``dbc_value`` is ``raw * factor + offset``
    (cantools' scaled decode), ``value`` is in the channel's unit, ``gap``: the frame
    followed a sequence gap."""

    frame_index: int
    t_ns: int
    channel: str
    role: str
    raw: int
    dbc_value: float
    value: float
    gap: bool


@dataclass(slots=True)
class _Entry:
    t_ns: int
    values: dict[str, int]
    gap: bool
    detail: str


@dataclass(slots=True)
class _Binding:
    channel: str
    role: str
    spec: SignalSpec
    calibration: LinearCalibration | None


@dataclass(slots=True)
class _MessageState:
    """Per-message decode state and the latest-value table entry."""

    name: str
    bindings: list[_Binding]
    seq_signal: str | None
    seq_modulus: int
    ts_signal: str | None
    ts_modulus: int
    ts_scale_ns: float
    pending: collections.deque[_Entry]
    current: _Entry | None = None
    gap_detail: str = ""
    """the sequence gap among this tick's frames ("" if none)"""
    last_seq: int | None = None
    ts_last_raw: int | None = None
    ts_unwrapped: int = 0
    ts_last_recv_ns: int = 0
    ts_implausible: int = 0
    """consecutive frames whose MCU time was outside the window (3: a clock restart)"""


class _GuardedBus(can.BusABC):
    """Wraps the real bus so that nothing a driver raises kills python-can's reader thread:
    a malformed line (python-can's slcan parser raises ValueError/IndexError on garbage, a
    CanOperationError from a UnicodeDecodeError on non-ASCII bytes) is counted and skipped;
    any other exception marks the bus failed and wakes the supervisor. No ``fileno``, so the
    Notifier always uses its reader thread (and dispatches into the loop when it has one).
    """

    def __init__(
        self,
        inner: can.BusABC,
        *,
        on_malformed: Callable[[BaseException], None],
        on_failure: Callable[[BaseException], None],
    ) -> None:
        self.inner = inner
        self._on_malformed = on_malformed
        self._on_failure = on_failure
        self.failed = False
        super().__init__(channel=inner.channel_info)
        self.channel_info = f"guarded {inner.channel_info}"

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.failed:
            time.sleep(min(timeout or 0.0, 0.05))
            return None, True
        try:
            msg = self.inner.recv(timeout)
        except can.CanOperationError as exc:
            if isinstance(exc.__cause__, UnicodeDecodeError):
                self._on_malformed(exc)
                self._drop_undecodable_line()
                return None, True
            self._fail(exc)
            return None, True
        except (ValueError, IndexError, KeyError, UnicodeDecodeError) as exc:
            self._on_malformed(exc)
            return None, True
        except Exception as exc:
            self._fail(exc)
            return None, True
        return msg, True

    def _drop_undecodable_line(self) -> None:
        """python-can's slcan reader keeps a line it cannot decode as UTF-8 in its buffer
        and fails on every later line too; drop that line (only), else flush."""
        buffer = getattr(self.inner, "_buffer", None)
        if isinstance(buffer, bytearray):
            buffer.clear()
            return
        flush = getattr(self.inner, "flush", None)
        if callable(flush):
            with contextlib.suppress(Exception):
                flush()

    def _fail(self, exc: BaseException) -> None:
        self.failed = True
        self._on_failure(exc)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def fileno(self) -> int:
        raise NotImplementedError("the guarded bus is read by the Notifier's thread")

    def shutdown(self) -> None:
        super().shutdown()
        with contextlib.suppress(Exception):
            self.inner.shutdown()


class _Listener(can.Listener):
    def __init__(self, backend: CanBackend) -> None:
        self._backend = backend

    def on_message_received(self, msg: can.Message) -> None:
        self._backend._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self._backend._on_bus_failure(exc)


class CanBackend(Backend):
    """HAL backend over a python-can bus with signals decoded from a DBC (see module doc)."""

    name: ClassVar[str] = "can"
    Options: ClassVar[type[BaseModel]] = CanOptions
    code_label: ClassVar[str] = "code"

    def __init__(self, config: HalConfig, *, loop: asyncio.AbstractEventLoop | None = None) -> None:
        super().__init__(config)
        self.options: CanOptions
        self._loop_given = loop
        self.loop: asyncio.AbstractEventLoop | None = None
        self.db: Database = load_dbc(self.options.dbc)
        self._table_lock = threading.Lock()
        self._stats: dict[str, int] = dict.fromkeys(STAT_NAMES, 0)
        self._frames: collections.deque[can.Message] = collections.deque(
            maxlen=self.options.frame_buffer
        )
        self._updates: collections.deque[SignalUpdate] = collections.deque(
            maxlen=max(1, self.options.update_buffer)
        )
        self._channel_options: dict[str, CanChannelOptions] = {}
        self._states: dict[int, _MessageState] = {}
        self._channel_state: dict[str, tuple[_MessageState, _Binding]] = {}
        self._build_states()
        options = self.options
        heartbeat = options.heartbeat_message
        message = None if heartbeat is None else find_message(self.db, heartbeat)
        self._heartbeat_id = None if message is None else int(message.frame_id)
        decoded_ids = [*self._states] if message is None else [*self._states, message.frame_id]
        self._decoder = FrameDecoder(self.db, decoded_ids)
        self._heartbeat: dict[str, int] = {}
        self._heartbeat_ns: int | None = None
        self._state_names: dict[int, str] = {}
        if options.heartbeat_state_signal is not None:
            if message is None:
                raise CanConfigError(
                    "hal.options.heartbeat_state_signal needs hal.options.heartbeat_message"
                )
            choices: dict[Any, Any] = dict(
                find_signal(message, options.heartbeat_state_signal).choices or {}
            )
            self._state_names = {int(k): str(v) for k, v in choices.items()}
        self._device_fault = ""
        self._opened_ns = 0
        self._wall = WallClock.capture()
        self._mcu_offset_ns: int | None = None
        self._time_window_ns = round(self.options.frame_time_window_s * 1e9)
        """a frame's own time may be this much before its receive time"""
        self._time_ahead_ns = self._time_window_ns // 10
        """and this much after it"""
        self._bus: _GuardedBus | None = None
        self._notifier: can.Notifier | None = None
        self._fault = threading.Event()
        self._stop = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._last_frame_ns = 0
        self._last_warned: dict[str, float] = {}
        self._replayer: LogReplayer | None = None
        self._replay_bus: can.BusABC | None = None
        self._replay_iter: Iterator[tuple[float, can.BusABC, can.Message]] | None = None
        self._replay_next: can.Message | None = None
        self._replay_done = False
        self._emulator: McuEmulator | None = None
        self._emulator_closers: list[Callable[[], object]] = []
        self._replayed_base = 0
        self._frames_handled = 0
        """frames whose handling (decode, pending entry) is complete; written only by the
        listener (one thread), read by the replay's end checks"""
        self._replay_exhausted = False
        self.replay_start_ns: int | None = None
        """log time (ns) of the replay's first frame (lockstep: tick from here)"""
        self.last_fault: str = ""
        """the last bus failure or bad frame, for the daemon's diagnostics"""

    # -- configuration ---------------------------------------------------------------

    def _build_states(self) -> None:
        for name in self.options.messages:
            find_message(self.db, name)  # a typo names itself here
        for index, cfg in enumerate(self.config.channels):
            where = f"hal.channels[{index}] ({cfg.name})"
            if not isinstance(cfg.address, str):
                raise CanConfigError(
                    f"{where}.address = {cfg.address!r}: expected 'MESSAGE.SIGNAL' of the DBC"
                )
            ch_options = validate_options(
                CanChannelOptions,
                cfg.options,
                root=f"hal.channels[{index}].options",
                what="CAN channel options",
                error=CanConfigError,
            )
            spec = signal_spec(self.db, cfg.address)
            self._check_width(where, cfg, spec)
            self._channel_options[cfg.name] = ch_options
            state = self._states.get(spec.frame_id)
            if state is None:
                state = self._new_state(spec)
                self._states[spec.frame_id] = state
            binding = _Binding(cfg.name, cfg.role.value, spec, None)
            state.bindings.append(binding)
            self._channel_state[cfg.name] = (state, binding)
        emulated = self.options.mcu_emulator
        if emulated is not None:
            if self.options.interface not in ("virtual", "slcan") or not self.options.channel:
                raise CanConfigError(
                    "hal.options.mcu_emulator needs interface 'virtual' or 'slcan' and a channel"
                )
            if self.options.replay is not None:
                raise CanConfigError(
                    "give hal.options.mcu_emulator or hal.options.replay, not both"
                )
            self.has_truth = True  # type: ignore[misc]
            self.truth_label = "simulated truth (MCU emulator)"  # type: ignore[misc]
        replay = self.options.replay
        if replay is not None:
            if self.options.interface != "virtual":
                raise CanConfigError(
                    "hal.options.replay needs hal.options.interface = 'virtual' "
                    f"(got {self.options.interface!r})"
                )
            if replay.lockstep and self.options.time_source != "frame":
                raise CanConfigError(
                    "hal.options.replay.lockstep needs hal.options.time_source = 'frame'"
                )
            resolve_data_path(replay.log, "CAN log")
        if self.options.time_source == "mcu":
            for state in self._states.values():
                if state.ts_signal is None:
                    raise CanConfigError(
                        f"hal.options.time_source = 'mcu' needs "
                        f"hal.options.messages.{state.name}.timestamp_signal"
                    )

    @staticmethod
    def _check_width(where: str, cfg: ChannelConfig, spec: SignalSpec) -> None:
        signed = getattr(cfg, "signed", False)
        if cfg.bits != spec.bits or signed != spec.signed:
            raise CanConfigError(
                f"{where}: bits = {cfg.bits}, signed = {signed} but DBC signal {spec.address} "
                f"is {spec.bits} bits, {'signed' if spec.signed else 'unsigned'}"
            )
        if isinstance(cfg, CounterChannelConfig) and spec.signed:
            raise CanConfigError(
                f"{where}: a counter needs an unsigned signal, {spec.address} is signed"
            )

    def _new_state(self, spec: SignalSpec) -> _MessageState:
        message = find_message(self.db, spec.message)
        msg_options = self.options.messages.get(spec.message, CanMessageOptions())
        seq_modulus = ts_modulus = 0
        if msg_options.sequence_signal is not None:
            seq = find_signal(message, msg_options.sequence_signal)
            seq_modulus = 1 << int(seq.length)
        if msg_options.timestamp_signal is not None:
            ts = find_signal(message, msg_options.timestamp_signal)
            ts_modulus = 1 << int(ts.length)
        return _MessageState(
            name=spec.message,
            bindings=[],
            seq_signal=msg_options.sequence_signal,
            seq_modulus=seq_modulus,
            ts_signal=msg_options.timestamp_signal,
            ts_modulus=ts_modulus,
            ts_scale_ns=msg_options.timestamp_scale_s * 1e9,
            pending=collections.deque(),
        )

    def _nominal_calibration(self, config: ChannelConfig) -> Calibration | None:
        if isinstance(config, CounterChannelConfig):
            return None
        _, binding = self._channel_state[config.name]
        ch_options = self._channel_options[config.name]
        k = ch_options.unit_scale
        spec = binding.spec
        return LinearCalibration(
            scale=spec.factor * k,
            offset=spec.offset * k,
            unit=ch_options.unit if ch_options.unit is not None else spec.unit,
        )

    def _create_channel(self, config: ChannelConfig, calibration: Calibration) -> Channel:
        if isinstance(calibration, LinearCalibration):
            _, binding = self._channel_state[config.name]
            with self._table_lock:
                binding.calibration = calibration  # drain_updates() values
        return super()._create_channel(config, calibration)

    def _raw_reader(self, config: ChannelConfig) -> RawReader:
        state, binding = self._channel_state[config.name]
        signal = binding.spec.signal
        return lambda timeout_s: self._held(state, signal)

    # -- lifecycle -------------------------------------------------------------------

    @property
    def dispatch_mode(self) -> str:
        """'event-loop' (Notifier dispatches into an asyncio loop) or 'thread'."""
        return "event-loop" if self.loop is not None else "thread"

    def _open(self) -> None:
        loop = self._loop_given
        if loop is None and self.options.use_event_loop:
            with contextlib.suppress(RuntimeError):  # no loop running in this thread
                loop = asyncio.get_running_loop()
        self.loop = loop
        self._wall = WallClock.capture()
        self._opened_ns = monotonic_ns()
        if self.options.mcu_emulator is not None:
            self._prepare_emulator(self.options.mcu_emulator)
        try:
            self._connect()
        except BusError:
            self._stop_emulator()
            raise
        if self._emulator is not None:
            self._emulator.start(realtime=True)
        if self.options.replay is not None:
            self._start_replay(self.options.replay)
        self._stop.clear()
        self._supervisor = threading.Thread(
            target=self._supervise, name=f"hal.can supervisor {self.options.channel}", daemon=True
        )
        self._supervisor.start()

    def _prepare_emulator(self, options: CanMcuEmulatorOptions) -> None:
        from hal.virtual.params import SimulatorParams
        from hal.virtual.scenario import find_scenario
        from hal.virtual.simulator import VirtualRobot

        path = options.scenarios_file
        scenario = find_scenario(
            options.scenario,
            None if path is None else resolve_data_path(path, "scenarios"),
            "hal.options.mcu_emulator.scenario",
        )
        source = VirtualRobot(SimulatorParams(), scenario, options.seed)
        channel = str(self.options.channel)
        sink: Callable[[can.Message], None]
        if self.options.interface == "slcan":
            from hal.can.slcan_adapter import SlcanAdapter

            adapter = SlcanAdapter(link_path=channel)
            adapter.start()
            self._emulator_closers.append(adapter.stop)
            sink = adapter.write_frame
        else:
            tx = can.Bus(interface="virtual", channel=channel)
            self._emulator_closers.append(tx.shutdown)
            sink = tx.send
        self._emulator = McuEmulator(sink, source=source, seed=options.seed, faults=options.faults)

    def _stop_emulator(self) -> None:
        if self._emulator is not None:
            self._emulator.stop()
        for close in reversed(self._emulator_closers):
            with contextlib.suppress(Exception):
                close()
        self._emulator_closers.clear()

    def _truth(self) -> Truth | None:
        sample = None if self._emulator is None else self._emulator.last_sample
        return None if sample is None else sample.truth

    def _start_replay(self, replay: CanReplayOptions) -> None:
        path = resolve_data_path(replay.log, "CAN log")
        self._replay_bus = can.Bus(
            interface="virtual", channel=self.options.channel, preserve_timestamps=True
        )
        self._replayer = LogReplayer(
            path,
            {replay.log_channel: self._replay_bus},
            speed=replay.speed or None,
            start_s=replay.start_s,
            duration_s=replay.duration_s,
        )
        self._replayed_base = self._frames_handled
        self._replay_exhausted = False
        if replay.lockstep:
            self._replay_iter = self._replayer.frames()
            first = next(self._replay_iter, None)
            if first is None:
                raise CanConfigError(f"CAN log {path}: no {replay.log_channel} frames to replay")
            self._replay_next = first[2]
            self.replay_start_ns = round(first[2].timestamp * 1e9)
        else:
            self._replayer.start()

    def _pump_replay(self, t_ns: int) -> None:
        """Lockstep: send the log's frames up to ``t_ns`` and wait until they arrived."""
        replayer, bus = self._replayer, self._replay_bus
        assert replayer is not None and bus is not None and self._replay_iter is not None
        while self._replay_next is not None and round(self._replay_next.timestamp * 1e9) <= t_ns:
            replayer.send(bus, self._replay_next)
            item = next(self._replay_iter, None)
            self._replay_next = None if item is None else item[2]
        self._replay_done = self._replay_next is None
        deadline = time.monotonic() + 2.0
        while not self._replay_delivered():
            if time.monotonic() > deadline or not self.bus_connected:
                break
            time.sleep(0.0001)

    def _replay_delivered(self) -> bool:
        """Has every frame the replayer sent been received *and* handled (its pending
        entry made)? A frame counted in ``frames_received`` may still be decoding."""
        replayer = self._replayer
        return replayer is None or (
            self._frames_handled - self._replayed_base >= replayer.stats.frames_sent
        )

    def _update_replay_end(self, t_ns: int) -> None:
        """After a read at tick time ``t_ns`` took its frames: note whether the replay is
        now exhausted (see :meth:`exhausted`). Called with the table lock held."""
        replayer = self._replayer
        if replayer is None or self._replay_exhausted or not replayer.finished:
            return
        if self._replay_iter is not None:
            # lockstep: this read sent the last frame and waited for it (_pump_replay)
            self._replay_exhausted = True
            return
        consumed = self._replay_delivered() and not any(
            state.pending for state in self._states.values()
        )
        finished_ns = replayer.finished_monotonic_ns or 0
        lost = t_ns >= finished_ns + REPLAY_DELIVERY_GRACE_NS
        self._replay_exhausted = consumed or lost

    def replay_mode(self) -> Literal["lockstep", "timed"] | None:
        """``[hal.options.replay]``: lockstep or timed; None on a live bus."""
        replay = self.options.replay
        if replay is None:
            return None
        return "lockstep" if replay.lockstep else "timed"

    def exhausted(self) -> bool:
        """True once the replay has sent the last frame of its log (window) and a read took
        it in: in lockstep from the read that sent it; timed, from the first read that found
        every sent frame received and none pending, or (frames lost on the bus) the first
        read ``REPLAY_DELIVERY_GRACE_NS`` after the last send. False on a live bus."""
        return self._replay_exhausted

    def log_time_ns(self, t_ns: int) -> int | None:
        """The replayed log's clock (ns) at tick time ``t_ns`` (lockstep: ``t_ns`` itself;
        timed: the replay thread's mapping; else None), for ground truth keyed on the log's
        clock (services.truth), never for sensor data."""
        replayer = self._replayer
        if replayer is None:
            return None
        if self._replay_iter is not None:
            return t_ns
        return replayer.log_time_ns(t_ns)

    @property
    def replay_finished(self) -> bool:
        """True when a configured replay has sent its whole log (window)."""
        if self._replayer is None:
            return False
        if self._replay_iter is not None:
            return self._replay_done
        return self._replayer.join(0)

    def _close(self) -> None:
        if self._replayer is not None:
            self._replayer.stop()
        if self._replay_bus is not None:
            with contextlib.suppress(Exception):
                self._replay_bus.shutdown()
        if self._emulator is not None:
            self._emulator.stop()
        self._stop.set()
        self._fault.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=5.0)
            self._supervisor = None
        self._disconnect()
        self._stop_emulator()

    def _connect(self) -> None:
        options = self.options
        kwargs: dict[str, Any] = {"interface": options.interface}
        if options.channel is not None:
            kwargs["channel"] = options.channel
        if options.bitrate is not None:
            kwargs["bitrate"] = options.bitrate
        kwargs.update(options.bus_kwargs)
        try:
            inner = can.Bus(**kwargs)
        except Exception as exc:  # CanError, OSError, serial errors, ValueError ...
            raise BusError(
                f"cannot open CAN bus {self.options.interface}:{self.options.channel}: "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        bus = _GuardedBus(inner, on_malformed=self._on_malformed, on_failure=self._on_bus_failure)
        try:
            notifier = can.Notifier(
                bus, [_Listener(self)], timeout=self.options.notifier_timeout_s, loop=self.loop
            )
        except Exception as exc:
            bus.shutdown()
            raise BusError(f"cannot start the CAN notifier: {exc}") from exc
        self._fault.clear()
        self._bus = bus
        self._notifier = notifier
        self._last_frame_ns = monotonic_ns()

    def _disconnect(self) -> None:
        notifier, bus = self._notifier, self._bus
        self._notifier = self._bus = None
        if notifier is not None:
            with contextlib.suppress(Exception):
                notifier.stop(timeout=max(1.0, 4 * self.options.notifier_timeout_s))
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()

    def _supervise(self) -> None:
        silence = self.options.reconnect_after_silence_s
        poll_s = 0.1 if silence is None else min(0.1, silence / 4)
        while not self._stop.is_set():
            if not self._fault.wait(poll_s):
                if silence is not None and self._bus is not None:
                    quiet_s = (monotonic_ns() - self._last_frame_ns) / 1e9
                    if quiet_s > silence:
                        self._note_fault(f"no frame for {quiet_s:.2f} s; reconnecting")
                        self._fault.set()
                continue
            if self._stop.is_set():
                return
            self._disconnect()
            delay = self.options.reconnect_initial_s
            while not self._stop.is_set():
                if self._stop.wait(delay):
                    return
                try:
                    self._connect()
                except BusError as exc:
                    self._bump("reconnect_failures")
                    self._note_fault(f"reconnect failed (next try in {delay:.2f} s): {exc}")
                    delay = min(delay * 2.0, self.options.reconnect_max_s)
                    continue
                self._bump("reconnects")
                log.warning("CAN bus %s reconnected", self.options.channel)
                break

    # -- frame path (Notifier's thread or the event loop) ----------------------------

    def _bump(self, name: str, n: int = 1) -> None:
        with self._table_lock:
            self._stats[name] = self._stats.get(name, 0) + n

    def _note_fault(self, text: str, condition: str = "bus") -> None:
        self.last_fault = text
        now = time.monotonic()
        last = self._last_warned.get(condition)
        if last is None or now - last >= self.options.log_interval_s:
            self._last_warned[condition] = now
            log.warning("CAN %s: %s", condition, text)
        else:
            log.debug("CAN %s: %s", condition, text)

    def _on_malformed(self, exc: BaseException) -> None:
        self._bump("malformed_line")
        self._note_fault(f"malformed frame line from the adapter: {exc!r}", "malformed_line")

    def _on_bus_failure(self, exc: BaseException) -> None:
        self._bump("bus_exceptions")
        self._note_fault(f"bus failed: {type(exc).__name__}: {exc}; reconnecting")
        self._fault.set()

    def _on_frame(self, msg: can.Message) -> None:
        recv_ns = monotonic_ns()
        try:
            self._handle_frame(msg, recv_ns)
        except Exception as exc:  # never let a bug in one frame kill the reader
            self._bump("listener_errors")
            log.exception("CAN listener failed on %r", msg)
            self.last_fault = f"listener error: {exc!r}"
        finally:
            self._frames_handled += 1

    def _handle_frame(self, msg: can.Message, recv_ns: int) -> None:
        self._last_frame_ns = recv_ns
        with self._table_lock:
            stats = self._stats
            stats["frames_received"] += 1
            index = stats["frames_received"]
            frames = self._frames
            if len(frames) == frames.maxlen:
                stats["frames_dropped"] += 1
            frames.append(msg)
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return
        try:
            decoded = self._decoder.decode(msg)
        except FrameError as exc:
            self._bump(exc.condition)
            # an unmapped frame is logged in /raw/can and counted, never warned about
            if exc.condition != "unmapped" and exc.condition in self.fault_counters:
                self._note_fault(str(exc), exc.condition)
            return
        if decoded.frame_id == self._heartbeat_id:
            with self._table_lock:
                self._stats["heartbeats"] += 1
                self._heartbeat = decoded.raw
                self._heartbeat_ns = recv_ns
            return
        state = self._states[decoded.frame_id]
        t_ns = self._stamp(msg, recv_ns, state, decoded)
        if t_ns is None:
            t_ns = recv_ns
            self._note_fault(
                f"{state.name}: frame time implausible (over "
                f"{self.options.frame_time_window_s:g} s from its receive time); "
                "stamped with the receive time",
                "time_fault",
            )
        with self._table_lock:
            self._stats["frames_decoded"] += 1
            gap, detail = self._check_sequence(state, decoded)
            if gap is None:  # duplicate: drop it
                return
            entry = _Entry(t_ns, decoded.raw, gap, detail)
            if len(state.pending) >= self.options.pending_per_message:
                state.pending.popleft()
                self._stats["pending_overflow"] += 1
            state.pending.append(entry)
            if self.options.update_buffer:
                self._record_updates(index, state, entry)
        if gap:
            self._note_fault(detail, "sequence_gap")

    def _on_error_frame(self, msg: can.Message) -> None:
        error_class = msg.arbitration_id
        self._bump("error_frames")
        if error_class & CAN_ERR_BUSOFF:
            self._bump("bus_off")
            self._note_fault("controller reports bus-off; reconnecting", "bus_off")
            self._fault.set()
        else:
            self._note_fault(
                f"error frame class 0x{error_class:X} data {bytes(msg.data).hex()}", "error_frame"
            )

    def _check_sequence(
        self, state: _MessageState, decoded: DecodedFrame
    ) -> tuple[bool | None, str]:
        """(gap, detail); gap None for a duplicate. Called under the table lock."""
        if state.seq_signal is None:
            return False, ""
        seq = decoded.raw[state.seq_signal]
        last = state.last_seq
        state.last_seq = seq
        if last is None:
            return False, ""
        missing = (seq - last - 1) % state.seq_modulus
        if missing == 0:
            return False, ""
        if missing == state.seq_modulus - 1:
            self._stats["duplicate_seq"] += 1
            return None, ""
        self._stats["sequence_gaps"] += 1
        self._stats["frames_lost"] += missing
        return True, (f"{state.name}: sequence {last} -> {seq}, {missing} frame(s) lost")

    def _stamp(
        self, msg: can.Message, recv_ns: int, state: _MessageState, decoded: DecodedFrame
    ) -> int | None:
        """The frame's acquisition time (monotonic ns; ``frame``: the log's clock), or None
        for a time fault: its own time is outside the window around ``recv_ns`` (counted
        here; the caller stamps it with ``recv_ns``)."""
        source = self.options.time_source
        if source == "receive":
            return recv_ns
        if source == "frame":
            return round(msg.timestamp * 1e9)
        if source == "interface":
            t_ns = self._wall.to_monotonic_ns(round(msg.timestamp * 1e9))
            if not -self._time_window_ns <= t_ns - recv_ns <= self._time_ahead_ns:
                self._bump("time_faults")
                return None
            return t_ns
        return self._mcu_stamp(state, decoded.raw[state.ts_signal or ""], recv_ns)

    def _mcu_stamp(self, state: _MessageState, raw_ts: int, recv_ns: int) -> int | None:
        """Unwrap the MCU clock (host elapsed time resolves multiple wraps) and map it onto
        the receive clock: offset = min(receive - mcu), relaxing slowly upward for drift.

        The frame is taken only when its step agrees with the host's elapsed time (within
        1 s) and its mapped time lies within the window around ``recv_ns``; otherwise it is a
        time fault (None) and changes nothing, until the third such frame in a row of this
        message re-bases the mapping on it (the MCU restarted or its clock jumped)."""
        with self._table_lock:
            modulus = state.ts_modulus
            scale = state.ts_scale_ns
            if state.ts_last_raw is None:
                unwrapped = raw_ts
                consistent = True
            else:
                step = (raw_ts - state.ts_last_raw) % modulus
                host_units = (recv_ns - state.ts_last_recv_ns) / scale
                wraps = round((host_units - step) / modulus)
                unwrapped_step = step + max(wraps, 0) * modulus
                consistent = abs(unwrapped_step - host_units) * scale <= 1e9
                unwrapped = state.ts_unwrapped + unwrapped_step
            mcu_ns = round(unwrapped * scale)
            offset = self._mcu_offset_ns
            if consistent and (
                offset is None
                or -self._time_window_ns <= mcu_ns + offset - recv_ns <= self._time_ahead_ns
            ):
                state.ts_implausible = 0
            else:
                self._stats["time_faults"] += 1
                state.ts_implausible += 1
                if state.ts_implausible < 3:
                    return None
                # three in a row: the MCU's clock really moved; map it afresh
                self._stats["mcu_clock_rebase"] += 1
                state.ts_implausible = 0
                unwrapped = raw_ts
                mcu_ns = round(unwrapped * scale)
                offset = None
            state.ts_unwrapped = unwrapped
            state.ts_last_raw = raw_ts
            state.ts_last_recv_ns = recv_ns
            diff = recv_ns - mcu_ns
            if offset is None or diff < offset:
                offset = diff
            else:
                offset += (diff - offset) >> 10
            self._mcu_offset_ns = offset
            return mcu_ns + offset

    def _record_updates(self, index: int, state: _MessageState, entry: _Entry) -> None:
        updates = self._updates
        for binding in state.bindings:
            raw = entry.values[binding.spec.signal]
            dbc_value = binding.spec.calibration.to_physical(raw)
            cal = binding.calibration
            value = cal.to_physical(raw) if cal is not None else math.nan
            if len(updates) == updates.maxlen:
                self._stats["updates_dropped"] += 1
            updates.append(
                SignalUpdate(
                    index,
                    entry.t_ns,
                    binding.channel,
                    binding.role,
                    raw,
                    dbc_value,
                    value,
                    entry.gap,
                )
            )

    # -- tick path -------------------------------------------------------------------

    def _heartbeat_fault(self) -> str:
        """Why the sender's own status makes this tick's samples invalid ("" if none).
        Called under the table lock."""
        options = self.options
        if options.heartbeat_message is None:
            return ""
        if options.heartbeat_timeout_s is not None:
            since = self._heartbeat_ns if self._heartbeat_ns is not None else self._opened_ns
            age_s = (monotonic_ns() - since) / 1e9
            if age_s > options.heartbeat_timeout_s:
                return (
                    f"no {options.heartbeat_message} heartbeat for {age_s * 1e3:.0f} ms "
                    f"(timeout {options.heartbeat_timeout_s * 1e3:.0f} ms)"
                )
        signal = options.heartbeat_state_signal
        if signal is not None and signal in self._heartbeat:
            state = self._heartbeat[signal]
            if state not in options.heartbeat_ok_states:
                name = self._state_names.get(state, str(state))
                others = ", ".join(f"{k}={v}" for k, v in self._heartbeat.items() if k != signal)
                return f"{options.heartbeat_message} reports {signal} {name} ({others})"
        return ""

    def _begin_read(self, t_ns: int) -> None:
        if self._replay_iter is not None:
            self._pump_replay(t_ns)
        with self._table_lock:
            self._device_fault = self._heartbeat_fault()
            for state in self._states.values():
                pending = state.pending
                detail = ""  # the last sequence gap among the frames taken
                newest: _Entry | None = None
                while pending and pending[0].t_ns <= t_ns:
                    newest = pending.popleft()
                    detail = newest.detail or detail
                if newest is not None:
                    state.current = newest
                state.gap_detail = detail
            self._update_replay_end(t_ns)

    def _held(self, state: _MessageState, signal: str) -> RawReading | None:
        with self._table_lock:
            entry = state.current
            if entry is None:
                return None
            value = entry.values[signal]
            if self._device_fault:
                return RawReading(value, entry.t_ns, Reason.DEVICE_ERROR, self._device_fault)
            if state.gap_detail:
                return RawReading(value, entry.t_ns, Reason.SEQUENCE_GAP, state.gap_detail)
            return RawReading(value, entry.t_ns)

    # -- daemon API ------------------------------------------------------------------

    @functools.cached_property
    def fault_counters(self) -> tuple[str, ...]:
        """The :meth:`stats` counters that mean a bus fault (the daemon reports their
        increase): :data:`FAULT_COUNTERS`, less ``unknown_id`` and ``unmapped`` on a shared
        bus, where such frames are other ECUs' normal traffic. Cached: every undecodable
        frame asks."""
        if not self.options.shared_bus:
            return FAULT_COUNTERS
        return tuple(name for name in FAULT_COUNTERS if name not in _SHARED_BUS_TRAFFIC)

    def stats(self) -> dict[str, int]:
        """Counters of every frame-level and bus event since construction (see
        :data:`STAT_NAMES`), plus ``pending_frames``. Thread-safe, never blocks long."""
        with self._table_lock:
            out = dict(self._stats)
            out["pending_frames"] = sum(len(s.pending) for s in self._states.values())
        return out

    def drain_frames(self) -> list[can.Message]:
        """Every frame received since the last call (oldest first), for ``/raw/can``.
        Never blocks; frames beyond ``frame_buffer`` were dropped and counted."""
        with self._table_lock:
            frames = list(self._frames)
            self._frames.clear()
        return frames

    def drain_updates(self) -> list[SignalUpdate]:
        """Every decoded signal update since the last call (``update_buffer`` > 0)."""
        with self._table_lock:
            updates = list(self._updates)
            self._updates.clear()
        return updates

    @property
    def bus_connected(self) -> bool:
        bus = self._bus
        return bus is not None and not bus.failed

    @property
    def bus(self) -> can.BusABC | None:
        """The underlying python-can bus while connected (for tests and tools)."""
        bus = self._bus
        return None if bus is None else bus.inner

    def describe(self) -> dict[str, Any]:
        out = super().describe()
        out["dispatch"] = self.dispatch_mode
        out["dbc_messages"] = sorted(s.name for s in self._states.values())
        return out
