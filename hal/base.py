"""Abstract bases of :mod:`hal`: one per channel role kind, and the device backend.

The model is python-can's ``can/bus.py``: the public method validates and handles
timeouts, a backend implements one small raw read.

- :class:`CounterChannel` / :class:`CodeChannel`: :meth:`Channel.read` calls the
  backend's ``_read_raw(timeout_s)``, turns driver failures into invalid samples with a
  reason, checks staleness, unwraps counters (:mod:`hal.counter`: roll-over, jumps beyond
  the speed limit, one-sample spikes beyond the wheel acceleration limit), checks code
  rails and the physical range, and returns a frozen :class:`hal.types.Sample`.
- :class:`Backend`: opens/closes the device, owns one channel per configured role and
  offers :meth:`Backend.read_all` (one :class:`hal.types.Snapshot` per 10 ms tick).

Error policy: a failing raw read yields an invalid sample with its reason, never an
exception out of ``read_all``; only :class:`hal.errors.DeviceLostError` (the device is
gone) and :class:`hal.errors.BackendClosedError` (use after close) escape. Blocking
work stays in the backend; the daemon calls ``read_all`` from a worker thread.

A backend subclass provides ``name`` (its registry name), ``Options`` (a pydantic model of
``[hal.options]``), ``_open()`` / ``_close()`` and ``_raw_reader(config)`` (the raw read of
one channel; or ``_create_channel`` for a channel class of its own), and optionally
``_begin_read(t_ns)`` (once per tick before the channel reads: latch all counters at once,
advance a simulator), ``_truth()`` and ``_nominal_calibration()``.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict

from hal.calibration import CounterCalibration, LinearCalibration
from hal.clock import monotonic_ns
from hal.config import CodeChannelConfig, CounterChannelConfig, HalConfig, validate_options
from hal.counter import MAX_WHEEL_ACCEL_MPS2, CounterUnwrapper
from hal.errors import (
    BackendClosedError,
    ConfigError,
    DecodeError,
    DeviceError,
    DeviceLostError,
    HalError,
    ReadTimeoutError,
    SequenceGapError,
)
from hal.types import ChannelKind, Reason, Role, Sample, Snapshot, Truth

ChannelConfig = CounterChannelConfig | CodeChannelConfig
Calibration = CounterCalibration | LinearCalibration

_OK = Reason.OK
_COUNTER, _CODE = ChannelKind.COUNTER, ChannelKind.CODE
"""the members every read uses, looked up once: on Python 3.11 ``Reason.OK`` is an
attribute lookup through the enum's class, ~0.15 us, and a tick made 15 of them"""


@dataclass(frozen=True, slots=True)
class RawReading:
    """What a backend's ``_read_raw`` returns: the raw integer (a count of the channel's
    bits, or a code), when it was taken (monotonic ns; a held bus signal: when received),
    and a problem the backend found with an otherwise usable value (e.g.
    :attr:`Reason.SEQUENCE_GAP`: the sample is invalid with it, but a counter value is still
    unwrapped, being a real count) with its ``detail``."""

    value: int
    t_ns: int
    reason: Reason = Reason.OK
    detail: str = ""


RawReader = Callable[[float], RawReading | None]
"""a channel's raw read: ``read(timeout_s)``, as :meth:`Channel._read_raw`"""


def _reason_for(exc: BaseException) -> Reason:
    if isinstance(exc, ReadTimeoutError | TimeoutError):
        return Reason.TIMEOUT
    if isinstance(exc, DecodeError):
        return Reason.DECODE_ERROR
    if isinstance(exc, SequenceGapError):
        return Reason.SEQUENCE_GAP
    return Reason.DEVICE_ERROR


class Channel(abc.ABC):
    """One configured channel. Subclass :class:`CounterChannel` or :class:`CodeChannel`."""

    kind: ClassVar[ChannelKind]

    def __init__(self, config: ChannelConfig) -> None:
        self.config = config
        self.name = config.name
        self.role = config.role
        self._stale_ns: int | None = (
            None if config.stale_timeout_s is None else round(config.stale_timeout_s * 1e9)
        )
        self._timeout_s = config.read_timeout_s
        self._is_open = True
        self.reads = 0
        """number of :meth:`read` calls"""
        self.faults = 0
        """number of invalid samples returned"""

    @abc.abstractmethod
    def _read_raw(self, timeout_s: float) -> RawReading | None:
        """Read one raw value within ``timeout_s`` seconds.

        Return None when no value exists yet (a bus signal never received: 'stale').
        Raise :class:`ReadTimeoutError` ('timeout'), :class:`DecodeError`
        ('decode_error'), :class:`SequenceGapError` ('sequence_gap') or another
        :class:`HalError`/``OSError`` ('device_error'); :class:`DeviceLostError`
        propagates to the caller.
        """

    def read(self, t_ns: int | None = None) -> Sample:
        """Read, validate and convert one sample. ``t_ns``: the time asked for (monotonic
        ns, default now); staleness is judged against it."""
        if not self._is_open:
            raise BackendClosedError(f"channel {self.name!r} ({self.role.value}) is closed")
        now = monotonic_ns() if t_ns is None else t_ns
        self.reads += 1
        try:
            raw = self._read_raw(self._timeout_s)
        except DeviceLostError:
            raise
        except (HalError, OSError, TimeoutError) as exc:
            return self._invalid(now, _reason_for(exc), f"{type(exc).__name__}: {exc}")
        if raw is None:
            return self._invalid(now, Reason.STALE, "no value received yet")
        sample = self._convert(raw)
        if sample.valid and self._stale_ns is not None and now - raw.t_ns > self._stale_ns:
            sample = self._refuse(
                sample,
                Reason.STALE,
                f"value is {(now - raw.t_ns) / 1e6:.1f} ms old "
                f"(stale after {self._stale_ns / 1e6:.1f} ms)",
            )
        if sample.valid and raw.reason is not _OK:
            sample = self._refuse(sample, raw.reason, raw.detail or raw.reason.value)
        if not sample.valid:
            self.faults += 1
        return sample

    @abc.abstractmethod
    def _convert(self, raw: RawReading) -> Sample: ...

    @abc.abstractmethod
    def _invalid(self, t_ns: int, reason: Reason, detail: str) -> Sample:
        """An invalid sample without a raw value."""

    @staticmethod
    def _refuse(sample: Sample, reason: Reason, detail: str) -> Sample:
        return dataclasses.replace(sample, valid=False, reason=reason, detail=detail)

    def invalid_sample(self, t_ns: int, reason: Reason, detail: str) -> Sample:
        """An invalid sample for this channel without reading it (used by backends when
        a whole tick failed, e.g. the counter latch)."""
        self.reads += 1
        self.faults += 1
        return self._invalid(t_ns, reason, detail)

    def _mark_closed(self) -> None:
        self._is_open = False


class CounterChannel(Channel):
    """An up/down counter: raw unsigned count of ``bits`` width, unwrapped to a signed
    64-bit cumulative count; ``value`` is cumulative travel in metres."""

    kind = ChannelKind.COUNTER

    def __init__(self, config: CounterChannelConfig, calibration: CounterCalibration) -> None:
        super().__init__(config)
        self.counter_config = config
        self.calibration = calibration
        self.metres_per_count = calibration.metres_per_count
        self._modulus = 1 << config.bits
        self.unwrapper = CounterUnwrapper(
            config.bits,
            max_jump_counts=config.max_jump_counts,
            max_speed_mps=config.max_speed_mps,
            max_accel_mps2=MAX_WHEEL_ACCEL_MPS2,
            metres_per_count=calibration.metres_per_count,
            invert=config.invert,
        )

    def _sample(
        self, raw: int | None, t_ns: int, reason: Reason, count: int, detail: str = ""
    ) -> Sample:
        return Sample(
            self.name,
            self.role,
            _COUNTER,
            raw,
            count * self.metres_per_count,
            t_ns,
            reason is _OK,
            reason,
            count,
            detail,
        )

    def _convert(self, raw: RawReading) -> Sample:
        value = raw.value
        if not 0 <= value < self._modulus:
            return self._sample(
                value,
                raw.t_ns,
                Reason.DECODE_ERROR,
                self.unwrapper.count,
                f"raw count {value} outside the {self.config.bits}-bit range "
                f"0..{self._modulus - 1}",
            )
        result = self.unwrapper.update(value, raw.t_ns)
        reason = _OK if result.ok else Reason.COUNTER_JUMP
        return self._sample(value, raw.t_ns, reason, result.count, result.detail)

    def _invalid(self, t_ns: int, reason: Reason, detail: str) -> Sample:
        return self._sample(None, t_ns, reason, self.unwrapper.count, detail)


_NEVER_NS = 1 << 62


class CodeChannel(Channel):
    """A raw integer code with a linear calibration (ADC code, bus signal raw value)."""

    kind = ChannelKind.CODE

    def __init__(self, config: CodeChannelConfig, calibration: LinearCalibration) -> None:
        super().__init__(config)
        self.code_config = config
        self.calibration = calibration
        self._scale = calibration.scale
        self._offset = calibration.offset
        self.code_min = config.code_min
        self.code_max = config.code_max
        margin = config.saturation_margin_codes
        self._rail_low: int | None = None if margin is None else self.code_min + margin
        self._rail_high: int | None = None if margin is None else self.code_max - margin
        self._valid_min = -math.inf if config.valid_min is None else config.valid_min
        self._valid_max = math.inf if config.valid_max is None else config.valid_max
        self._unit = f" {calibration.unit}" if calibration.unit else ""
        self._stuck_after_ns = (
            _NEVER_NS if config.stuck_after_s is None else round(config.stuck_after_s * 1e9)
        )
        self._last_code: int | None = None
        self._last_change_ns = 0
        self._stuck_for_ns = 0

    def to_physical(self, code: int) -> float:
        return code * self._scale + self._offset

    def _sample(
        self, code: int | None, value: float, t_ns: int, reason: Reason, detail: str = ""
    ) -> Sample:
        return Sample(
            self.name,
            self.role,
            _CODE,
            code,
            value,
            t_ns,
            reason is _OK,
            reason,
            None,
            detail,
        )

    def _convert(self, raw: RawReading) -> Sample:
        code, t_ns = raw.value, raw.t_ns
        if not self.code_min <= code <= self.code_max:
            return self._sample(
                code,
                math.nan,
                t_ns,
                Reason.DECODE_ERROR,
                f"code {code} outside the {self.config.bits}-bit range "
                f"{self.code_min}..{self.code_max}",
            )
        value = code * self._scale + self._offset
        # how long this code has been read without change (every read counts, so a code
        # seen again after a saturated stretch is not taken for a frozen one)
        if code != self._last_code:
            self._last_code = code
            self._last_change_ns = t_ns
        self._stuck_for_ns = t_ns - self._last_change_ns
        low, high = self._rail_low, self._rail_high
        if low is not None and high is not None and (code <= low or code >= high):
            return self._sample(
                code,
                value,
                t_ns,
                Reason.SATURATED,
                f"code {code} at a rail (unsaturated {low + 1}..{high - 1})",
            )
        if not self._valid_min <= value <= self._valid_max:
            return self._sample(
                code,
                value,
                t_ns,
                Reason.OUT_OF_RANGE,
                f"{value:.6g}{self._unit} outside the valid range "
                f"{self._valid_min:.6g}..{self._valid_max:.6g}",
            )
        if self._stuck_for_ns > self._stuck_after_ns:
            return self._sample(
                code,
                value,
                t_ns,
                Reason.STUCK,
                f"code {code} unchanged for {self._stuck_for_ns * 1e-9:.2f} s",
            )
        return self._sample(code, value, t_ns, _OK)

    def _invalid(self, t_ns: int, reason: Reason, detail: str) -> Sample:
        return self._sample(None, math.nan, t_ns, reason, detail)


class _BoundRead:
    """The raw read of a channel is a function its backend gave (:meth:`Backend._raw_reader`)."""

    _reader: RawReader

    def _read_raw(self, timeout_s: float) -> RawReading | None:
        return self._reader(timeout_s)


class _BoundCounterChannel(_BoundRead, CounterChannel):
    pass


class _BoundCodeChannel(_BoundRead, CodeChannel):
    pass


class NoOptions(BaseModel):
    """A backend without options."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Backend(abc.ABC):
    """A device that owns one channel per configured role.

    Lifecycle: construct (validates options, opens nothing) -> :meth:`open` ->
    :meth:`read_all` every tick -> :meth:`close` (idempotent). A closed backend cannot
    be reopened; make a new one. Also a context manager.
    """

    name: ClassVar[str] = ""
    """registry name"""
    Options: ClassVar[type[BaseModel]] = NoOptions
    """pydantic model of ``[hal.options]``"""
    code_label: ClassVar[str] = "adc"
    """what its code channels are: 'adc' (A/D codes) or 'code' (bus signal raw values);
    the daemon logs them under /raw/<code_label>/<name>"""
    has_truth: ClassVar[bool] = False
    """True when :meth:`truth` can return simulated ground truth"""
    truth_label: ClassVar[str] = "simulated truth"
    """what that truth is, in words, for the run's summary (with ``has_truth``)"""

    def __init__(self, config: HalConfig) -> None:
        self.config = config
        self.options: Any = validate_options(self.Options, config.options)
        self._channels: dict[Role, Channel] = {}
        self._state = "created"
        self._lock = threading.Lock()
        self._last_truth: Truth | None = None
        self.ticks = 0
        """number of :meth:`read_all` calls"""

    # -- lifecycle -------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._state == "open"

    def open(self) -> None:
        """Open the device and create the channels. Idempotent while open."""
        with self._lock:
            if self._state == "open":
                return
            if self._state == "closed":
                raise BackendClosedError(f"backend {self.name!r} was closed; create a new one")
            try:
                self._open()
            except HalError:
                self._safe_close()
                raise
            except OSError as exc:
                self._safe_close()
                raise DeviceError(f"backend {self.name!r}: cannot open device: {exc}") from exc
            try:
                channels = {
                    cfg.role: self._create_channel(cfg, self._calibration_for(cfg))
                    for cfg in self.config.channels
                }
            except BaseException:
                self._safe_close()
                raise
            self._channels = channels
            self._state = "open"

    def _safe_close(self) -> None:
        with contextlib.suppress(HalError, OSError):
            self._close()

    def close(self) -> None:
        """Close the device. Idempotent; reading afterwards raises BackendClosedError."""
        with self._lock:
            if self._state == "closed":
                return
            was_open = self._state == "open"
            self._state = "closed"
            for ch in self._channels.values():
                ch._mark_closed()
            if not was_open:
                return
            try:
                self._close()
            except HalError:
                raise
            except OSError as exc:
                raise DeviceError(f"backend {self.name!r}: error while closing: {exc}") from exc

    def __enter__(self) -> Backend:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reading ---------------------------------------------------------------------

    @property
    def channels(self) -> dict[Role, Channel]:
        """The open channels by role (empty before :meth:`open`)."""
        return dict(self._channels)

    def channel(self, role: Role) -> Channel:
        try:
            return self._channels[role]
        except KeyError:
            raise ConfigError(f"backend {self.name!r} has no channel for {role.value!r}") from None

    def read_all(self, t_ns: int | None = None) -> Snapshot:
        """Read every configured channel for the tick at ``t_ns`` (monotonic ns, default
        now). Never raises for a sensor fault; raises BackendClosedError when not open and
        DeviceLostError when the device is gone."""
        with self._lock:
            if self._state != "open":
                raise BackendClosedError(
                    f"backend {self.name!r} is {self._state}; call open() first"
                    if self._state == "created"
                    else f"backend {self.name!r} is closed"
                )
            start = time.perf_counter_ns()
            now = monotonic_ns() if t_ns is None else t_ns
            self.ticks += 1
            try:
                self._begin_read(now)
            except DeviceLostError:
                raise
            except (HalError, OSError, TimeoutError) as exc:
                reason, detail = _reason_for(exc), f"{type(exc).__name__}: {exc}"
                samples = {
                    role: ch.invalid_sample(now, reason, detail)
                    for role, ch in self._channels.items()
                }
            else:
                samples = {role: ch.read(now) for role, ch in self._channels.items()}
            truth = self._truth() if self.has_truth else None
            self._last_truth = truth
            faults = tuple(s for s in samples.values() if not s.valid)
            return Snapshot(now, samples, truth, time.perf_counter_ns() - start, faults)

    def truth(self) -> Truth | None:
        """Simulated ground truth of the last :meth:`read_all` (virtual backends), else
        None. For logging and evaluation only."""
        return self._last_truth

    def replay_mode(self) -> Literal["lockstep", "timed"] | None:
        """From the options alone: ``"lockstep"`` (each read delivers the recording up to
        the tick: an offline run, ended by the recording's end), ``"timed"`` (at the
        recorded pace on the monotonic clock: real time only), or None (a live device or a
        simulator)."""
        return None

    def exhausted(self) -> bool:
        """True once a *recorded* source (a replayed CAN log, a ROS bag) has delivered
        its last record: the daemon ends the run and says so. A live device is never
        exhausted (its silence is a fault, reported as such)."""
        return False

    def describe(self) -> dict[str, Any]:
        """A JSON-able description for log metadata."""
        return {
            "backend": self.name,
            "options": self.options.model_dump(mode="json"),
            "channels": {
                ch.name: {"role": ch.role.value, "kind": ch.kind.value}
                for ch in self._channels.values()
            },
        }

    # -- backend hooks -----------------------------------------------------------------

    @abc.abstractmethod
    def _open(self) -> None:
        """Open the device (may block). Raise DeviceError (or OSError) on failure."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release the device. Called once."""

    def _create_channel(self, config: ChannelConfig, calibration: Calibration) -> Channel:
        """Build the channel for one configured role (after :meth:`_open`): a counter or
        code channel whose raw read is :meth:`_raw_reader`'s."""
        channel: _BoundCounterChannel | _BoundCodeChannel
        if isinstance(config, CounterChannelConfig):
            assert isinstance(calibration, CounterCalibration)
            channel = _BoundCounterChannel(config, calibration)
        else:
            assert isinstance(calibration, LinearCalibration)
            channel = _BoundCodeChannel(config, calibration)
        channel._reader = self._raw_reader(config)
        return channel

    def _raw_reader(self, config: ChannelConfig) -> RawReader:
        """The raw read of the channel of ``config`` (see :meth:`Channel._read_raw`)."""
        raise NotImplementedError(f"backend {self.name!r} implements no channel reads")

    def _begin_read(self, t_ns: int) -> None:  # noqa: B027 - optional hook
        """Called once per tick before the channels are read (latch counters, advance a
        simulator). An exception here makes every sample of the tick invalid."""

    def _truth(self) -> Truth | None:
        """Ground truth at the current tick (only called when ``has_truth``)."""
        return None

    def _nominal_calibration(self, config: ChannelConfig) -> Calibration | None:
        """A calibration for a channel whose config gives none (virtual: the simulator's
        nominal one). Default: none, so the config must give it."""
        return None

    def _calibration_for(self, config: ChannelConfig) -> Calibration:
        if isinstance(config, CounterChannelConfig):
            if config.calibration is not None:
                return config.calibration.to_calibration()
        elif config.calibration is not None:
            return config.calibration.to_calibration(config.bits)
        nominal = self._nominal_calibration(config)
        if nominal is None:
            raise ConfigError(
                f"channel {config.name!r} ({config.role.value}): backend {self.name!r} needs "
                "a [calibration] table for it"
            )
        return nominal
