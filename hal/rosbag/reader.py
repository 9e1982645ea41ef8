"""Reading ROS bags for the rosbag backend: channel addresses, field paths resolved against
the bag's own message definitions, the mounting rotation, and a stream that delivers each
topic's messages in header-stamp order up to a requested time.

Everything here is pure Python on top of ``rosbags.highlevel.AnyReader`` (ROS 1 ``.bag``
files, ROS 2 bag directories with sqlite3 or MCAP storage); no ROS installation is needed.

Addresses
---------
A channel's ``address`` is ``TOPIC:FIELD``, e.g. ``/imu/data:angular_velocity``. FIELD is a
dotted path into the message (``twist.twist.linear.x``); a segment may select an array
element by index (``position[0]``) or, in a message with a ``name`` array beside it
(``sensor_msgs/JointState``), by name (``position[front_left_wheel]``). What the path
ends on decides what the channel gets:

- a number (any integer or float field): that value, in the field's unit;
- a ``geometry_msgs/Vector3`` (an IMU's ``angular_velocity`` or ``linear_acceleration``):
  the vector rotated from the sensor frame into the body frame (x forward, y left, z up)
  by the topic's mounting rotation, then the component the role needs (``yaw_rate``: z,
  ``accel_x``: x, ``accel_y``: y);
- a ``geometry_msgs/Twist`` (or ``TwistWithCovariance``, e.g. ``nav_msgs/Odometry``'s
  ``twist``) on a wheel role: that side's wheel speed from the body's forward speed v
  (``linear.x``, m/s) and yaw rate w (``angular.z``, rad/s) with the track T the config
  states: v_left = v - w T / 2, v_right = v + w T / 2 (m/s), so that
  (v_right - v_left) / T gives w back.

Time
----
Each message is stamped with its ``header.stamp`` (or, with ``time_source = "record"``,
the time the bag recorded it), plus the topic's ``stamp_offset_s``. A bag stores messages
in record order; within one topic the header stamps of a sensor driver increase with it,
so once a topic's stream has passed a time ``t`` no later message of it is stamped at or
before ``t``. :meth:`BagStream.advance` reads ahead until every topic has passed ``t`` (or
has delivered every message the bag's index counts for it) and then hands over, per
topic, the newest message stamped at or before ``t``. A message stamped before an earlier
one of its topic is counted (``out_of_order``) and dropped.
"""

from __future__ import annotations

import collections
import contextlib
import math
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_typestore

from hal.can.dbc import resolve_data_path
from hal.errors import ConfigError
from hal.rosbag.errors import BagFileError, RosbagConfigError
from hal.types import Role

VECTOR3 = "geometry_msgs/msg/Vector3"
TWIST = "geometry_msgs/msg/Twist"
TWIST_WITH_COVARIANCE = "geometry_msgs/msg/TwistWithCovariance"
HEADER = "std_msgs/msg/Header"

VECTOR_AXIS: Mapping[Role, int] = {Role.ACCEL_X: 0, Role.ACCEL_Y: 1, Role.YAW_RATE: 2}
"""the body-frame component a Vector3 field gives each role (x forward, y left, z up)"""

_NUMERIC = frozenset(
    {"bool", "byte", "char", "float32", "float64"}
    | {f"{sign}int{bits}" for sign in ("", "u") for bits in (8, 16, 32, 64)}
)
_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[([^\[\]]+)\])?$")


# -- paths -------------------------------------------------------------------------------


def resolve_bag_path(spec: str) -> Path:
    """The bag a config names: a ROS 1 ``.bag`` file, or a ROS 2 bag directory (the one
    holding ``metadata.yaml``, sqlite3 or MCAP storage). Relative paths are tried against
    the working directory and then the project root, as the CAN log's
    (:func:`hal.can.dbc.resolve_data_path`). Raises :class:`BagFileError`."""
    path = Path(spec).expanduser()
    if path.is_absolute():
        candidates = [path]
    else:
        project_root = Path(__file__).resolve().parents[2]
        candidates = [Path.cwd() / path, project_root / path]
    for candidate in candidates:
        if candidate.is_dir():
            if not (candidate / "metadata.yaml").is_file():
                raise BagFileError(
                    f"ROS bag {spec!r}: directory {candidate} has no metadata.yaml "
                    "(a ROS 2 bag directory needs one)"
                )
            return candidate.resolve()
    try:
        found = resolve_data_path(spec, "ROS bag")
    except ConfigError as exc:
        raise BagFileError(str(exc)) from None
    if found.suffix == ".mcap":
        raise BagFileError(
            f"ROS bag {spec!r}: a bare .mcap file; give its ROS 2 bag directory (the one "
            "with metadata.yaml)"
        )
    if found.suffix != ".bag":
        raise BagFileError(
            f"ROS bag {spec!r}: {found} is neither a ROS 1 .bag file nor a ROS 2 bag directory"
        )
    return found


@dataclass(frozen=True, slots=True)
class Address:
    """A channel's ``TOPIC:FIELD`` split and its field path parsed into segments
    ``(name, selector)``; the selector is None, an int index or a name (str)."""

    topic: str
    field_path: str
    segments: tuple[tuple[str, int | str | None], ...]

    @property
    def text(self) -> str:
        return f"{self.topic}:{self.field_path}"


def parse_address(text: object, where: str) -> Address:
    """Parse ``TOPIC:FIELD``; ``where`` names the channel in the error."""
    example = "expected 'TOPIC:FIELD', e.g. '/imu/data:angular_velocity'"
    if not isinstance(text, str) or text.count(":") != 1:
        raise RosbagConfigError(f"{where}.address = {text!r}: {example}")
    topic, field_path = text.split(":")
    if not topic.startswith("/") or not field_path:
        raise RosbagConfigError(f"{where}.address = {text!r}: {example}")
    segments: list[tuple[str, int | str | None]] = []
    for part in field_path.split("."):
        match = _SEGMENT.match(part)
        if match is None:
            raise RosbagConfigError(
                f"{where}.address = {text!r}: field segment {part!r} is not NAME or "
                "NAME[INDEX] / NAME[JOINT]"
            )
        name, selector = match.group(1), match.group(2)
        if selector is None:
            segments.append((name, None))
        elif selector.lstrip("-").isdigit():
            segments.append((name, int(selector)))
        else:
            segments.append((name, selector.strip("'\"")))
    return Address(topic, field_path, tuple(segments))


# -- field resolution against the message definitions ------------------------------------


@dataclass(frozen=True, slots=True)
class ResolvedField:
    """What a field path leads to: ``kind`` is 'number', 'vector3' or 'twist'; ``getter``
    takes a deserialized message and returns the value (a number, a Vector3 or a Twist),
    raising :class:`FieldValueError` when this message lacks it (an index past the end,
    a joint not named in this message)."""

    kind: str
    type_name: str
    getter: Callable[[Any], Any]


class FieldValueError(Exception):
    """This message has no value at the channel's field (detail in the message)."""


def _fields_of(fielddefs: Mapping[str, Any], msgtype: str) -> dict[str, Any]:
    return dict(fielddefs[msgtype][1])


def _type_label(desc: Any) -> str:
    node, inner = desc
    if node == Nodetype.BASE:
        return str(inner[0])
    if node == Nodetype.NAME:
        return str(inner)
    sub, count = inner
    return f"{_type_label(sub)}[{count or ''}]"


def resolve_field(fielddefs: Mapping[str, Any], msgtype: str, address: Address) -> ResolvedField:
    """Walk ``address``'s path through ``msgtype``'s definition (the bag's typestore).
    Raises :class:`RosbagConfigError` naming the topic, the type and the missing part."""
    steps: list[_Step] = []
    current = msgtype
    walked: list[str] = []
    desc: Any = (Nodetype.NAME, msgtype)
    for name, selector in address.segments:
        if desc[0] != Nodetype.NAME:
            raise RosbagConfigError(
                f"{address.text}: {'.'.join(walked)} of {msgtype} is a {_type_label(desc)}, "
                f"it has no field {name!r}"
            )
        fields = _fields_of(fielddefs, current)
        if name not in fields:
            raise RosbagConfigError(
                f"{address.text}: {current} has no field {name!r} (fields: {', '.join(fields)})"
            )
        parent_fields = fields
        desc = fields[name]
        walked.append(name)
        steps.append(_attr_step(name))
        if selector is not None:
            if desc[0] not in (Nodetype.ARRAY, Nodetype.SEQUENCE):
                raise RosbagConfigError(
                    f"{address.text}: {'.'.join(walked)} of {msgtype} is a "
                    f"{_type_label(desc)}, not an array to index with [{selector}]"
                )
            if isinstance(selector, int):
                steps.append(_index_step(selector, ".".join(walked)))
            else:
                names = parent_fields.get("name")
                if names is None or not _type_label(names).startswith("string["):
                    raise RosbagConfigError(
                        f"{address.text}: [{selector}] selects by name, but {current} has no "
                        "'name' array of strings beside it (as sensor_msgs/JointState has)"
                    )
                steps.append(_named_step(selector, ".".join(walked)))
            desc = desc[1][0]
        if desc[0] == Nodetype.NAME:
            current = str(desc[1])
        if selector is not None:
            walked[-1] = f"{name}[{selector}]"
    node, inner = desc
    if node == Nodetype.BASE and inner[0] in _NUMERIC:
        kind, type_name = "number", str(inner[0])
    elif node == Nodetype.NAME and inner == VECTOR3:
        kind, type_name = "vector3", VECTOR3
    elif node == Nodetype.NAME and inner in (TWIST, TWIST_WITH_COVARIANCE):
        kind, type_name = "twist", TWIST
        if inner == TWIST_WITH_COVARIANCE:
            steps.append(_attr_step("twist"))
    else:
        raise RosbagConfigError(
            f"{address.text}: {address.field_path} of {msgtype} is a {_type_label(desc)}; a "
            "channel needs a number, a geometry_msgs/Vector3 or a geometry_msgs/Twist"
        )
    return ResolvedField(kind, type_name, _field_getter(steps))


_Step = Callable[[Any, Any], tuple[Any, Any]]
"""one step of a field path: (object, the message it was read from) -> the same pair one
step further; ``label`` in the factories below is the path so far, for errors"""


def _attr_step(name: str) -> _Step:
    return lambda obj, parent: (obj, getattr(obj, name))


def _index_step(index: int, label: str) -> _Step:
    def step(obj: Any, parent: Any) -> tuple[Any, Any]:
        try:
            return parent, obj[index]
        except IndexError:
            raise FieldValueError(f"{label} has {len(obj)} elements, no [{index}]") from None

    return step


def _named_step(joint: str, label: str) -> _Step:
    """The element whose entry in the ``name`` array beside the array is ``joint``."""

    def step(obj: Any, parent: Any) -> tuple[Any, Any]:
        names: list[str] = [] if parent is None else list(parent.name)
        try:
            position = names.index(joint)
        except ValueError:
            raise FieldValueError(f"joint {joint!r} not in this message's names {names}") from None
        if position >= len(obj):
            raise FieldValueError(
                f"{label} has {len(obj)} elements, none for joint {joint!r} (name index {position})"
            )
        return parent, obj[position]

    return step


def _field_getter(steps: Sequence[_Step]) -> Callable[[Any], Any]:
    """A compiled field path: ``getter(msg)`` returns the value at the path (raises
    :class:`FieldValueError` when this message has none there)."""
    steps = tuple(steps)

    def get(msg: Any) -> Any:
        parent, obj = None, msg
        for step in steps:
            parent, obj = step(obj, parent)
        return obj

    return get


# -- the mounting rotation ---------------------------------------------------------------

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def rotation_from_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Matrix3:
    """R = Rz(yaw) Ry(pitch) Rx(roll): the orientation of a sensor frame in the body frame
    as ROS states a static transform base_link -> sensor (tf2's ``setRPY``, fixed axes
    x, y, z). ``R @ v_sensor`` is the vector in the body frame."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )


IDENTITY: Matrix3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


# -- extraction: one message -> the values of every channel on its topic -----------------


@dataclass(frozen=True, slots=True)
class ChannelField:
    """How one channel gets its value from a message of its topic.

    kind: 'number' (the field), 'vector3' (row ``axis`` of the mounting rotation applied
    to the vector: the body-frame component), 'twist' (that side's wheel speed,
    ``side`` -1 left / +1 right, with ``half_track_m``).
    """

    channel: str
    getter: Callable[[Any], Any]
    kind: str
    axis_row: tuple[float, float, float] = (0.0, 0.0, 0.0)
    side: float = 0.0
    half_track_m: float = 0.0

    def value(self, msg: Any) -> float:
        """The channel's physical value from ``msg`` (raises FieldValueError)."""
        obj = self.getter(msg)
        if self.kind == "number":
            return float(obj)
        if self.kind == "vector3":
            r = self.axis_row
            return float(r[0] * obj.x + r[1] * obj.y + r[2] * obj.z)
        return float(obj.linear.x) + self.side * float(obj.angular.z) * self.half_track_m


@dataclass(frozen=True, slots=True)
class TopicSample:
    """One message of a topic, decoded once: its stamp (bag clock, ns) and each channel's
    value (physical, the field's unit) or, where the message has none, why not."""

    stamp_ns: int
    values: Mapping[str, float]
    errors: Mapping[str, str]
    index: int
    """1-based position of the message in its topic"""


@dataclass(slots=True)
class TopicState:
    """Per-topic replay state: the messages read ahead, the newest delivered one."""

    topic: str
    msgtype: str
    fields: list[ChannelField]
    stamp_offset_ns: int
    expected: int
    """messages the bag's index counts for this topic"""
    pending: collections.deque[TopicSample] = field(default_factory=collections.deque)
    current: TopicSample | None = None
    read: int = 0
    last_stamp_ns: int | None = None
    record_to_stamp_ns: int = 0
    """header stamp minus record time of the last good message (to place a bad one)"""

    @property
    def finished_reading(self) -> bool:
        return self.read >= self.expected


STAT_NAMES: tuple[str, ...] = (
    "messages_read",
    "messages_delivered",
    "decode_errors",
    "field_errors",
    "out_of_order",
    "read_errors",
)
"""The counters :meth:`BagStream.stats` reports (all start at 0)."""
FAULT_COUNTERS: tuple[str, ...] = ("decode_errors", "field_errors", "out_of_order", "read_errors")
"""the counters that mean bad data in the bag"""


class BagStream:
    """An open bag, its configured topics, read ahead in record order and delivered in
    header-stamp order (see the module docstring).

    topics: topic -> the channel fields on it (built by the backend from
    :func:`resolve_field`); ``open_bag`` + :meth:`attach` do the checking.
    """

    def __init__(self, reader: AnyReader, path: Path, use_header: bool) -> None:
        self.reader = reader
        self.path = path
        self.use_header = use_header
        self.topics: dict[str, TopicState] = {}
        self._iter: Iterator[tuple[Any, int, bytes]] | None = None
        self._stream_done = False
        self.stats: dict[str, int] = dict.fromkeys(STAT_NAMES, 0)
        self.last_fault = ""

    # -- setup -----------------------------------------------------------------------

    @property
    def fielddefs(self) -> Mapping[str, Any]:
        return self.reader.typestore.fielddefs

    def msgtype_of(self, topic: str) -> str:
        """The message type of ``topic``; :class:`RosbagConfigError` when the bag has no
        such topic (the message lists the ones it has)."""
        types = {c.msgtype for c in self.reader.connections if c.topic == topic}
        if not types:
            every = {c.topic: c.msgtype for c in self.reader.connections}
            have = ", ".join(f"{t} ({m})" for t, m in sorted(every.items()))
            raise RosbagConfigError(f"ROS bag {self.path}: no topic {topic!r} (topics: {have})")
        if len(types) > 1:
            raise RosbagConfigError(
                f"ROS bag {self.path}: topic {topic!r} has several types {sorted(types)}"
            )
        return types.pop()

    def attach(self, topic: str, fields: list[ChannelField], stamp_offset_s: float) -> None:
        """Replay ``topic`` for ``fields``. Checks that its type has a header when the
        header stamps are the clock."""
        msgtype = self.msgtype_of(topic)
        if self.use_header:
            header = _fields_of(self.fielddefs, msgtype).get("header")
            if header is None or header != (Nodetype.NAME, HEADER):
                raise RosbagConfigError(
                    f"ROS bag {self.path}: topic {topic!r} ({msgtype}) has no std_msgs/Header "
                    "to take its stamps from; set hal.options.time_source = 'record'"
                )
        expected = sum(c.msgcount for c in self.reader.connections if c.topic == topic)
        self.topics[topic] = TopicState(
            topic, msgtype, fields, round(stamp_offset_s * 1e9), expected
        )

    def start(self) -> int | None:
        """Start reading; the first stamp over the attached topics (bag clock, ns), or
        None when none of them has a message."""
        connections = [c for c in self.reader.connections if c.topic in self.topics]
        self._iter = self.reader.messages(connections=connections)
        self._stream_done = False
        while any(not t.pending and not t.finished_reading for t in self.topics.values()):
            if not self._pull():
                break
        firsts = [t.pending[0].stamp_ns for t in self.topics.values() if t.pending]
        return min(firsts) if firsts else None

    # -- reading ---------------------------------------------------------------------

    def _pull(self) -> bool:
        """Read the next message of any attached topic; False at the end of the bag."""
        if self._stream_done or self._iter is None:
            return False
        try:
            item = next(self._iter, None)
        except Exception as exc:  # a damaged chunk: the rest of the bag is unreadable
            self.stats["read_errors"] += 1
            self.last_fault = f"ROS bag {self.path}: read failed, replay ends here: {exc}"
            item = None
        if item is None:
            self._stream_done = True
            return False
        connection, record_ns, raw = item
        state = self.topics[connection.topic]
        state.read += 1
        self.stats["messages_read"] += 1
        index = state.read
        try:
            msg = self.reader.deserialize(raw, connection.msgtype)
        except Exception as exc:
            self.stats["decode_errors"] += 1
            detail = f"{state.topic} message {index} cannot be decoded: {exc}"
            self.last_fault = detail
            stamp = record_ns + state.record_to_stamp_ns + state.stamp_offset_ns
            self._queue(
                state, TopicSample(stamp, {}, {f.channel: detail for f in state.fields}, index)
            )
            return True
        if self.use_header:
            stamp_obj = msg.header.stamp  # type: ignore[attr-defined]
            stamp = int(stamp_obj.sec) * 1_000_000_000 + int(stamp_obj.nanosec)
            state.record_to_stamp_ns = stamp - record_ns
        else:
            stamp = record_ns
        stamp += state.stamp_offset_ns
        values: dict[str, float] = {}
        errors: dict[str, str] = {}
        for f in state.fields:
            try:
                value = f.value(msg)
            except FieldValueError as exc:
                errors[f.channel] = f"{state.topic} message {index}: {exc}"
                continue
            except (AttributeError, TypeError, ValueError) as exc:
                errors[f.channel] = f"{state.topic} message {index}: {type(exc).__name__}: {exc}"
                continue
            if not math.isfinite(value):
                errors[f.channel] = f"{state.topic} message {index}: value is {value}"
                continue
            values[f.channel] = value
        if errors:
            self.stats["field_errors"] += 1
            self.last_fault = next(iter(errors.values()))
        self._queue(state, TopicSample(stamp, values, errors, index))
        return True

    def _queue(self, state: TopicState, sample: TopicSample) -> None:
        if state.last_stamp_ns is not None and sample.stamp_ns < state.last_stamp_ns:
            self.stats["out_of_order"] += 1
            self.last_fault = (
                f"{state.topic} message {sample.index} stamped "
                f"{(state.last_stamp_ns - sample.stamp_ns) / 1e6:.3f} ms before the one "
                "before it; dropped"
            )
            return
        state.last_stamp_ns = sample.stamp_ns
        state.pending.append(sample)

    def advance(self, stamp_ns: int) -> None:
        """Deliver, per topic, the newest message stamped at or before ``stamp_ns``
        (bag clock): afterwards :attr:`TopicState.current` is it (or the one before)."""
        topics = self.topics.values()
        while not self._stream_done and any(
            not t.finished_reading and (not t.pending or t.pending[-1].stamp_ns <= stamp_ns)
            for t in topics
        ):
            self._pull()
        delivered = 0
        for t in topics:
            pending = t.pending
            newest = None
            while pending and pending[0].stamp_ns <= stamp_ns:
                newest = pending.popleft()
                delivered += 1
            if newest is not None:
                t.current = newest
        self.stats["messages_delivered"] += delivered

    @property
    def exhausted(self) -> bool:
        """True once every message of the attached topics has been delivered."""
        return (self._stream_done or all(t.finished_reading for t in self.topics.values())) and all(
            not t.pending for t in self.topics.values()
        )

    def close(self) -> None:
        iterator, self._iter = self._iter, None
        if iterator is not None:
            with contextlib.suppress(Exception):
                iterator.close()  # type: ignore[attr-defined]
        with contextlib.suppress(Exception):
            self.reader.close()


def open_bag(path: Path, *, use_header: bool) -> BagStream:
    """Open a bag with AnyReader (embedded message definitions; ROS 2 bags without them
    fall back to the standard ROS 2 types). Raises :class:`BagFileError` in one line."""
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as exc:
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise BagFileError(f"ROS bag {path}: cannot read it: {text}") from None
    return BagStream(reader, path, use_header)
