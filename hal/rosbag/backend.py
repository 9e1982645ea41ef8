"""The ROS bag backend (registry name ``rosbag``): HAL channels replayed from a recorded ROS
1 bag, ROS 2 bag (sqlite3) or ROS 2 MCAP bag, as the CAN backend replays a candump log.

Options: :class:`RosbagOptions` (a working config: ``configs/husky-rl-test1.toml``); a
channel's ``address`` is ``TOPIC:FIELD`` and its options :class:`RosbagChannelOptions`.

Channels (address grammar: :mod:`hal.rosbag.reader`):

- A **code** channel holds a field's newest value with its age, as the CAN backend holds
  a bus signal: ``code = round(value / resolution)`` (``signed = true``: a float can be
  negative), so the base applies rails, valid range, ``stuck_after_s`` and
  ``stale_timeout_s`` as for any code; its calibration is ``resolution * unit_scale`` per
  code unless a ``[calibration]`` table gives one. Wheel *speed* channels (a Twist split,
  a JointState velocity times the radius) are code channels in m/s on the wheel roles;
  the daemon integrates them, the backend does not.
- A **counter** channel (wheel roles) counts a cumulative field, e.g. a JointState wheel
  ``position[joint]`` in rad: with ``wheel_radius_m`` + ``pulses_per_rev``, count =
  round(angle / 2 pi * pulses_per_rev * gear_ratio * edges_per_pulse) modulo 2**bits,
  so the base's ``count * metres_per_count`` is angle * radius; with ``metres_per_count``
  alone the field is travel in metres.

Time: in **lockstep** (offline) ticks are on the bag's header-stamp clock from
:attr:`RosbagBackend.replay_start_ns`, each ``read_all(t)`` first delivers every message
stamped at or before ``t``, and a sample's ``t_ns`` is its stamp. In the **timed** replay
the bag clock runs from :meth:`open` at ``speed`` times the monotonic clock, and stamps
are mapped onto it. :meth:`RosbagBackend.log_time_ns` gives the bag clock at a tick.

Bad input: a bag, topic or field that does not fit the config raises
:class:`hal.rosbag.errors.RosbagConfigError` in one line at construction or :meth:`open`.
A message that cannot be decoded, a NaN, a joint missing from one message make that
topic's samples 'decode_error' until its next good message; a message stamped before its
predecessor is dropped; all are counted in :meth:`stats` and never stop the replay.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from hal.base import Backend, Calibration, ChannelConfig, RawReader, RawReading
from hal.calibration import LinearCalibration
from hal.clock import monotonic_ns
from hal.config import (
    CodeChannelConfig,
    CounterChannelConfig,
    HalConfig,
    UnitScale,
    validate_options,
)
from hal.errors import DecodeError
from hal.rosbag.errors import RosbagConfigError
from hal.rosbag.reader import (
    FAULT_COUNTERS,
    IDENTITY,
    STAT_NAMES,
    VECTOR_AXIS,
    Address,
    BagStream,
    ChannelField,
    TopicSample,
    TopicState,
    open_bag,
    parse_address,
    resolve_bag_path,
    resolve_field,
    rotation_from_rpy,
)
from hal.types import WHEEL_ROLES, Role

log = logging.getLogger("hal.rosbag")


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be finite")
    return value


class RosbagMounting(BaseModel):
    """The sensor frame's orientation in the body frame (base_link -> sensor), as a ROS
    static transform states it: roll about x, pitch about y, yaw about z, rad (fixed axes;
    R = Rz(yaw) Ry(pitch) Rx(roll), v_body = R v_sensor)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    _check = field_validator("roll_rad", "pitch_rad", "yaw_rad")(_finite)


class RosbagTopicOptions(BaseModel):
    """``[hal.options.topics."<topic>"]``: per-topic settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mounting: RosbagMounting | None = Field(
        default=None,
        description="rotation applied to the topic's Vector3 fields (None: the sensor frame "
        "is the body frame)",
    )
    stamp_offset_s: float = Field(
        default=0.0,
        description="added to every stamp of the topic, s (a known latency: negative when "
        "the stamps are late)",
    )

    _check = field_validator("stamp_offset_s")(_finite)


class RosbagOptions(BaseModel):
    """``[hal.options]`` of the ``rosbag`` backend."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    bag: str = Field(
        description="ROS 1 .bag file or ROS 2 bag directory (sqlite3 or MCAP storage); "
        "relative: cwd, then the project root"
    )
    lockstep: bool = Field(
        default=False,
        description="offline: each read_all(t) delivers the bag up to t (bag clock); tick "
        "from RosbagBackend.replay_start_ns",
    )
    speed: float = Field(
        default=1.0, gt=0.0, description="timed replay: bag seconds per monotonic second"
    )
    time_source: Literal["header", "record"] = Field(
        default="header",
        description="'header': the messages' header stamps; 'record': the bag's record times",
    )
    track_m: float | None = Field(
        default=None,
        gt=0.0,
        description="track that splits a Twist into wheel speeds, v -/+ w * track / 2, m "
        "(the velocity controller's effective wheel separation)",
    )
    topics: dict[str, RosbagTopicOptions] = Field(default_factory=dict)
    log_interval_s: float = Field(
        default=10.0, ge=0.0, description="repeat a bad-data warning at most this often"
    )


class RosbagChannelOptions(BaseModel):
    """Per-channel ``options`` of a rosbag channel."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    resolution: float = Field(
        default=1e-6, gt=0.0, description="code channels: field units per code"
    )
    unit_scale: UnitScale = Field(
        default=1.0, description="physical value = field value * unit_scale"
    )
    unit: str = Field(default="", description="unit after unit_scale (rad/s, m/s^2, m/s)")


class _Binding:
    """A configured channel's address, its options and (after open) its topic state."""

    __slots__ = ("address", "config", "options", "topic", "where")

    def __init__(
        self,
        where: str,
        config: CounterChannelConfig | CodeChannelConfig,
        address: Address,
        options: RosbagChannelOptions,
    ) -> None:
        self.where = where
        self.config = config
        self.address = address
        self.options = options
        self.topic: TopicState | None = None


class RosbagBackend(Backend):
    """HAL backend replaying topics of a ROS bag (see the module docstring)."""

    name: ClassVar[str] = "rosbag"
    Options: ClassVar[type[BaseModel]] = RosbagOptions
    code_label: ClassVar[str] = "code"

    def __init__(self, config: HalConfig) -> None:
        super().__init__(config)
        self.options: RosbagOptions
        self.bag_path = resolve_bag_path(self.options.bag)
        self._bindings: dict[str, _Binding] = {}
        for index, cfg in enumerate(config.channels):
            where = f"hal.channels[{index}] ({cfg.name})"
            ch_options = validate_options(
                RosbagChannelOptions,
                cfg.options,
                root=f"hal.channels[{index}].options",
                what="rosbag channel options",
                error=RosbagConfigError,
            )
            if isinstance(cfg, CodeChannelConfig) and not cfg.signed:
                raise RosbagConfigError(
                    f"{where}: a bag field is a signed number; set signed = true"
                )
            self._bindings[cfg.name] = _Binding(
                where, cfg, parse_address(cfg.address, where), ch_options
            )
        used = {b.address.topic for b in self._bindings.values()}
        for topic in self.options.topics:
            if topic not in used:
                raise RosbagConfigError(
                    f"hal.options.topics.{topic!r}: no channel reads this topic "
                    f"(channels read {', '.join(sorted(used))})"
                )
        self._stream: BagStream | None = None
        self._stats_lock = threading.Lock()
        self._origin_mono_ns = 0
        self._first_stamp_ns = 0
        self._last_warned = 0.0
        self.replay_start_ns: int | None = None
        """lockstep: the bag clock's first stamp of the configured topics (tick from here)"""
        self.last_fault: str = ""
        """the last bad message, for the daemon's diagnostics"""

    # -- open / close ----------------------------------------------------------------

    def _open(self) -> None:
        options = self.options
        stream = open_bag(self.bag_path, use_header=options.time_source == "header")
        try:
            self._attach(stream)
            first = stream.start()
        except BaseException:
            stream.close()
            raise
        if first is None:
            topics = ", ".join(sorted(stream.topics))
            stream.close()
            raise RosbagConfigError(f"ROS bag {self.bag_path}: no messages on {topics}")
        self._stream = stream
        self._first_stamp_ns = first
        self._origin_mono_ns = monotonic_ns()
        self.replay_start_ns = first if options.lockstep else None

    def _attach(self, stream: BagStream) -> None:
        by_topic: dict[str, list[ChannelField]] = {}
        for binding in self._bindings.values():
            topic = binding.address.topic
            msgtype = stream.msgtype_of(topic)
            resolved = resolve_field(stream.fielddefs, msgtype, binding.address)
            by_topic.setdefault(topic, []).append(self._channel_field(binding, resolved, msgtype))
        for topic, fields in by_topic.items():
            topic_options = self.options.topics.get(topic)
            offset = 0.0 if topic_options is None else topic_options.stamp_offset_s
            stream.attach(topic, fields, offset)
        for binding in self._bindings.values():
            binding.topic = stream.topics[binding.address.topic]

    def _channel_field(self, binding: _Binding, resolved: Any, msgtype: str) -> ChannelField:
        cfg, address = binding.config, binding.address
        role = cfg.role
        prefix = f"{binding.where}.address = {address.text!r}"
        if resolved.kind == "number":
            return ChannelField(cfg.name, resolved.getter, "number")
        if isinstance(cfg, CounterChannelConfig):
            raise RosbagConfigError(
                f"{prefix}: a counter needs a number (a wheel position), {address.field_path} "
                f"of {msgtype} is a {resolved.type_name}"
            )
        if resolved.kind == "vector3":
            axis = VECTOR_AXIS.get(role)
            if axis is None:
                raise RosbagConfigError(
                    f"{prefix}: a geometry_msgs/Vector3 fits the roles yaw_rate (body z), "
                    f"accel_x (x) and accel_y (y), not {role.value!r}; address a component "
                    f"({address.field_path}.x) for the raw value"
                )
            topic_options = self.options.topics.get(address.topic)
            mounting = None if topic_options is None else topic_options.mounting
            rotation = (
                IDENTITY
                if mounting is None
                else rotation_from_rpy(mounting.roll_rad, mounting.pitch_rad, mounting.yaw_rad)
            )
            return ChannelField(cfg.name, resolved.getter, "vector3", axis_row=rotation[axis])
        # a Twist
        if role not in WHEEL_ROLES:
            raise RosbagConfigError(
                f"{prefix}: a geometry_msgs/Twist gives wheel speeds (roles left_wheel, "
                f"right_wheel), not {role.value!r}; address a component "
                f"({address.field_path}.angular.z) for the raw value"
            )
        track = self.options.track_m
        if track is None:
            raise RosbagConfigError(
                f"{prefix}: splitting a Twist into wheel speeds needs hal.options.track_m"
            )
        side = -1.0 if role is Role.LEFT_WHEEL else 1.0
        return ChannelField(cfg.name, resolved.getter, "twist", side=side, half_track_m=track / 2)

    def _nominal_calibration(self, config: ChannelConfig) -> Calibration | None:
        binding = self._bindings[config.name]
        if isinstance(config, CounterChannelConfig):
            raise RosbagConfigError(
                f"{binding.where}: a counter needs [calibration]: wheel_radius_m + "
                "pulses_per_rev (a wheel angle in rad), or metres_per_count (travel in m)"
            )
        options = binding.options
        return LinearCalibration(
            scale=options.resolution * options.unit_scale, offset=0.0, unit=options.unit
        )

    def _raw_reader(self, config: ChannelConfig) -> RawReader:
        """The held value of the channel's topic as an integer: a code of ``resolution``
        field units, or a count modulo ``2**bits``."""
        binding = self._bindings[config.name]
        topic = binding.topic
        assert topic is not None
        name = config.name
        if isinstance(config, CounterChannelConfig):
            per_unit, modulus = self._counts_per_unit(binding), 1 << config.bits
        else:
            per_unit, modulus = 1.0 / binding.options.resolution, None

        def read(timeout_s: float) -> RawReading | None:
            sample = topic.current
            if sample is None:
                return None
            raw = round(self._value(sample, name) * per_unit)
            if modulus is not None:
                raw %= modulus
            return RawReading(raw, self.tick_ns(sample.stamp_ns))

        return read

    @staticmethod
    def _counts_per_unit(binding: _Binding) -> float:
        """Counts per field unit: per rad of a wheel angle (wheel geometry given), or per
        metre of travel (``metres_per_count`` given)."""
        cfg = binding.config
        assert isinstance(cfg, CounterChannelConfig)
        cal = cfg.calibration
        assert cal is not None  # else _nominal_calibration refused the channel
        if cal.metres_per_count is not None:
            return 1.0 / cal.metres_per_count
        assert cal.pulses_per_rev is not None
        counts_per_rev = cal.pulses_per_rev * cal.gear_ratio * cal.edges_per_pulse
        return counts_per_rev / (2.0 * math.pi)

    def _close(self) -> None:
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.close()

    # -- ticks -----------------------------------------------------------------------

    def tick_ns(self, stamp_ns: int) -> int:
        """A bag-clock stamp on the tick clock: itself in lockstep, else mapped onto the
        monotonic clock of the timed replay."""
        if self.options.lockstep:
            return stamp_ns
        return self._origin_mono_ns + round((stamp_ns - self._first_stamp_ns) / self.options.speed)

    def log_time_ns(self, t_ns: int) -> int | None:
        """The bag's clock (header stamps, ns) at tick time ``t_ns``: ``t_ns`` itself in
        lockstep (ticks are bag times), the timed replay's mapping otherwise; None before
        :meth:`open`. For ground truth keyed on the bag's clock (services.truth); never
        used for sensor data."""
        if self._stream is None:
            return None
        if self.options.lockstep:
            return t_ns
        return self._first_stamp_ns + round((t_ns - self._origin_mono_ns) * self.options.speed)

    def _begin_read(self, t_ns: int) -> None:
        stream = self._stream
        assert stream is not None
        bag_ns = self.log_time_ns(t_ns)
        assert bag_ns is not None
        before = stream.stats.copy()
        with self._stats_lock:
            stream.advance(bag_ns)
        if stream.last_fault and stream.stats != before:
            grown = [k for k in FAULT_COUNTERS if stream.stats[k] > before[k]]
            if grown:
                self.last_fault = stream.last_fault
                self._warn(stream.last_fault)

    def _warn(self, text: str) -> None:
        now = monotonic_ns() / 1e9
        if now - self._last_warned >= self.options.log_interval_s:
            self._last_warned = now
            log.warning("rosbag: %s", text)
        else:
            log.debug("rosbag: %s", text)

    def _value(self, sample: TopicSample, channel: str) -> float:
        value = sample.values.get(channel)
        if value is None:
            raise DecodeError(sample.errors.get(channel, "no value in this message"))
        return value

    def replay_mode(self) -> Literal["lockstep", "timed"]:
        """A bag is always a recording: lockstep or timed."""
        return "lockstep" if self.options.lockstep else "timed"

    def exhausted(self) -> bool:
        """True once the bag's last message on the configured topics has been delivered
        (lockstep or timed replay); False before :meth:`open`."""
        stream = self._stream
        return stream is not None and stream.exhausted

    # -- daemon API ------------------------------------------------------------------

    fault_counters: ClassVar[tuple[str, ...]] = FAULT_COUNTERS
    """the :meth:`stats` counters that mean bad data in the bag (reported when they grow)"""

    def stats(self) -> dict[str, int]:
        """Counters since open (:data:`hal.rosbag.reader.STAT_NAMES`) plus
        ``pending_messages`` (read ahead, not yet delivered)."""
        stream = self._stream
        if stream is None:
            return dict.fromkeys((*STAT_NAMES, "pending_messages"), 0)
        with self._stats_lock:
            out = dict(stream.stats)
            out["pending_messages"] = sum(len(t.pending) for t in stream.topics.values())
        return out

    def describe(self) -> dict[str, Any]:
        out = super().describe()
        out["bag"] = str(self.bag_path)
        stream = self._stream
        if stream is not None:
            out["topics"] = {
                t.topic: {"type": t.msgtype, "messages": t.expected} for t in stream.topics.values()
            }
        return out
