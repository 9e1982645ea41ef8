"""Hot-path value types of :mod:`hal`: roles, reasons, samples and snapshots.

Time is integer nanoseconds on the monotonic clock (``time.monotonic_ns``) everywhere;
:class:`hal.clock.WallClock` maps it to wall time once at start.
"""

from __future__ import annotations

import enum
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable


class Role(enum.StrEnum):
    """What a channel measures on the robot (body frame: x forward, y left, z up)."""

    LEFT_WHEEL = "left_wheel"
    """rear-left wheel travel (counter, metres) or speed (code, m/s)"""
    RIGHT_WHEEL = "right_wheel"
    """rear-right wheel travel (counter, metres) or speed (code, m/s)"""
    YAW_RATE = "yaw_rate"
    """gyro rate about body z, rad/s, counter-clockwise positive"""
    ACCEL_X = "accel_x"
    """specific force along body x, m/s^2"""
    ACCEL_Y = "accel_y"
    """specific force along body y, m/s^2"""
    STEERING = "steering"
    """front steering angle, rad, left positive (optional)"""


REQUIRED_ROLES: tuple[Role, ...] = (
    Role.LEFT_WHEEL,
    Role.RIGHT_WHEEL,
    Role.YAW_RATE,
    Role.ACCEL_X,
    Role.ACCEL_Y,
)
"""Roles every configuration must provide; :attr:`Role.STEERING` is optional."""

WHEEL_ROLES: frozenset[Role] = frozenset({Role.LEFT_WHEEL, Role.RIGHT_WHEEL})


class ChannelKind(enum.StrEnum):
    COUNTER = "counter"
    """raw unsigned count of a declared bit width, unwrapped to a 64-bit cumulative count"""
    CODE = "code"
    """raw integer code (ADC code, bus signal raw value) with a linear calibration"""


class Reason(enum.StrEnum):
    """Why a sample is (in)valid. Only :attr:`OK` samples are valid."""

    OK = "ok"
    STALE = "stale"
    """the newest raw value is older than the channel's stale timeout (or none yet)"""
    SATURATED = "saturated"
    """the code is at (or within the configured margin of) a rail of its range"""
    OUT_OF_RANGE = "out_of_range"
    """the physical value is outside the channel's configured valid range"""
    DECODE_ERROR = "decode_error"
    """the raw value could not be decoded, or is impossible for its bit width"""
    SEQUENCE_GAP = "sequence_gap"
    """frames were lost between this value and the previous one"""
    COUNTER_JUMP = "counter_jump"
    """the counter moved further than physically possible since the last good read"""
    TIMEOUT = "timeout"
    """the raw read did not complete within its timeout (e.g. no end-of-conversion)"""
    DEVICE_ERROR = "device_error"
    """the device reported an error or an I/O operation failed for this read"""
    STUCK = "stuck"
    """the code has not changed for longer than the channel's ``stuck_after_s``: a frozen
    converter or sensor (a live analog signal carries enough noise to move its code)"""


@dataclass(frozen=True, slots=True)
class Sample:
    """One reading of one channel.

    raw: the raw integer as read (count of ``bits`` width, or code); None when none was
        obtained (timeout, device error, nothing received yet).
    value: metres of cumulative wheel travel for a counter (``count * metres_per_count``;
        the last good travel when invalid), the calibrated unit for a code (rad/s, m/s^2,
        m/s, rad; a saturated or out-of-range code keeps it, for the log), NaN without a
        usable raw value.
    t_ns: when the raw value was taken, monotonic ns. valid: ``reason is Reason.OK``.
    count: counters only: the unwrapped, signed 64-bit cumulative count (the last good
        one when invalid). detail: why it is invalid ("" when valid).
    """

    channel: str
    role: Role
    kind: ChannelKind
    raw: int | None
    value: float
    t_ns: int
    valid: bool
    reason: Reason
    count: int | None = None
    detail: str = ""

    def age_ns(self, now_ns: int) -> int:
        """How old this sample is at ``now_ns`` (monotonic ns)."""
        return now_ns - self.t_ns


@runtime_checkable
class Truth(Protocol):
    """Ground truth a simulated backend knows (navigation frame, metres, radians).

    For logging and evaluation only: nothing in the estimation path may read it."""

    @property
    def x_m(self) -> float: ...
    @property
    def y_m(self) -> float: ...
    @property
    def theta_rad(self) -> float: ...
    @property
    def speed_mps(self) -> float: ...
    @property
    def yaw_rate_rps(self) -> float: ...


@dataclass(frozen=True, slots=True)
class Snapshot:
    """All configured channels read for one tick: ``t_ns`` the tick time asked for
    (monotonic ns), one sample per role, the simulated truth at ``t_ns`` (else None), and
    how long :meth:`hal.base.Backend.read_all` took (``read_ns``)."""

    t_ns: int
    samples: Mapping[Role, Sample]
    truth: Truth | None = None
    read_ns: int = 0
    faults: tuple[Sample, ...] = field(default=())
    """the invalid samples of this snapshot, in role order (empty when all are valid)"""

    def __getitem__(self, role: Role) -> Sample:
        return self.samples[role]

    def __iter__(self) -> Iterator[Sample]:
        return iter(self.samples.values())

    def __len__(self) -> int:
        return len(self.samples)

    def get(self, role: Role) -> Sample | None:
        return self.samples.get(role)

    @property
    def all_valid(self) -> bool:
        return not self.faults
