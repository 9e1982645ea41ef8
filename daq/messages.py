"""The messages posd writes: one typed class per topic, one codec.

Every topic's message is a :class:`~typing_extensions.TypedDict` below: the pipeline
builds it as a plain dict literal of that type and :func:`encode` (``orjson.dumps``, C)
writes it; ``orjson.loads`` reads it back (posd replay, the audit). posd's own schemas
(``posd.*``) are generated from their class (``pydantic.TypeAdapter(cls).json_schema()``:
pydantic is posd's config library already); the Foxglove well-known messages
(``foxglove.PoseInFrame``, ``foxglove.FrameTransform``, ``foxglove.Log``) use Foxglove's
official schema files from ``daq/schemas/`` verbatim, their classes only type the
builders.

Chosen by measurement (``python -m bench.pipeline_cost --classes``: the messages of a 5 s
virtual-robot run, us per message, median of 7 medians, this shared 2-core VM at load
4-7; build = making the object from its fields, encode = to JSON bytes):

=================================  ===============  ===========  ===============
class, codec                       /estimate/state  /daq/timing  /raw/counter/*
=================================  ===============  ===========  ===============
dict, stdlib json (the old one)    26.5             3.74         3.06
TypedDict (dict), orjson           0.15 + 1.22      0.14 + 0.47  0.11 + 0.23
TypedDict (dict), msgspec          0.15 + 1.91      0.14 + 0.43  0.11 + 0.28
msgspec Struct, msgspec            0.39 + 1.80      0.47 + 0.29  0.33 + 0.22
dataclass, msgspec                 0.54 + 2.02      0.53 + 0.47  0.44 + 0.43
dataclass, orjson                  0.54 + 1.99      0.53 + 1.02  0.44 + 0.85
pydantic model, model_dump_json    3.11 + 3.58      1.98 + 1.26  1.54 + 1.16
=================================  ===============  ===========  ===============

Built and encoded, a dict of a TypedDict is the cheapest (a Struct encodes a little
faster but costs more to build), and it stays what every reader of the records indexes
and compares (``msg["x_m"]``). A whole tick's records (19 messages): orjson 16-18 us,
msgspec 19-20 us; orjson is also the codec the readers already use, so one codec writes
and reads, with no new dependency.

Non-finite floats: JSON has none. The builders write a non-finite value of a nullable
field as null and of a pose or state number as 0.0 (as before); a NaN that reaches
:func:`encode` anyway is written as null (orjson's rule), never as invalid JSON.

Units: SI (metres, radians, seconds, m/s, rad/s, m/s^2); times are integer nanoseconds.
``t_ns`` fields are on the monotonic clock (what the HAL stamps); MCAP ``log_time`` is the
same instant mapped to wall time once at start (:class:`hal.clock.WallClock`).
"""

from __future__ import annotations

import json
import math
from functools import cache
from importlib import resources
from typing import Annotated, Any, NotRequired

import orjson
from pydantic import ConfigDict, Field, TypeAdapter
from typing_extensions import TypedDict  # pydantic's schemas need it before Python 3.12

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

# posd's own schema names (the classes below carry theirs as ``schema_name`` too)
RAW_COUNTER = "posd.RawCounter"
RAW_CODE = "posd.RawCode"
CAN_FRAME = "posd.CanFrame"
SENSOR = "posd.Sensor"
ESTIMATE_STATE = "posd.EstimateState"
FUSION_STATUS = "posd.FusionStatus"
DAQ_TIMING = "posd.DaqTiming"
POSE_IN_FRAME = "foxglove.PoseInFrame"
FRAME_TRANSFORM = "foxglove.FrameTransform"
LOG = "foxglove.Log"
_FOXGLOVE_FILES = {
    POSE_IN_FRAME: "PoseInFrame.json",
    FRAME_TRANSFORM: "FrameTransform.json",
    LOG: "Log.json",
}

# foxglove.LogLevel
LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = 1, 2, 3, 4, 5

encode = orjson.dumps
"""``message -> bytes``: the JSON of any message posd writes (compact, keys in the
dict's order, floats as their shortest round-trip text, NaN/inf as null). What the MCAP
writer writes is what this returns; :func:`orjson.loads` reads it back."""


def _doc(text: str) -> Any:
    return Field(description=text)


# -- posd's own messages (schemas generated from these classes) ---------------------------


def _schema_name(name: str) -> Any:
    """Names a posd message class: its schema's title, unknown fields refused."""

    def mark(cls: Any) -> Any:
        cls.schema_name = name
        cls.__pydantic_config__ = ConfigDict(title=name, extra="forbid")
        return cls

    return mark


@_schema_name(RAW_COUNTER)
class RawCounterMessage(TypedDict):
    """``/raw/counter/<channel>``: one counter read as the HAL returned it."""

    t_ns: Annotated[int, _doc("acquisition time, monotonic ns")]
    tick: Annotated[int, _doc("sampler tick index")]
    channel: str
    role: str
    raw: Annotated[int | None, _doc("raw count of the declared bit width, None if unread")]
    count: Annotated[int | None, _doc("unwrapped signed 64-bit cumulative count")]
    travel_m: Annotated[float | None, _doc("cumulative wheel travel, m")]
    valid: bool
    reason: Annotated[str, _doc("hal.types.Reason value ('ok' when valid)")]
    detail: NotRequired[str]


@_schema_name(RAW_CODE)
class RawCodeMessage(TypedDict):
    """``/raw/adc/<channel>`` (ADC codes) or ``/raw/code/<channel>`` (bus signals)."""

    t_ns: Annotated[int, _doc("acquisition time of the raw value, monotonic ns")]
    tick: int
    channel: str
    role: str
    raw: Annotated[int | None, _doc("raw integer code, None if unread")]
    value: Annotated[float | None, _doc("calibrated physical value (role's SI unit)")]
    age_ns: Annotated[int, _doc("tick time minus acquisition time, ns (CAN hold age)")]
    valid: bool
    reason: str
    detail: NotRequired[str]


@_schema_name(CAN_FRAME)
class CanFrameMessage(TypedDict):
    """``/raw/can``: every CAN frame the bridge received, as received."""

    t_ns: Annotated[int, _doc("the tick that drained it from the bus, monotonic ns")]
    timestamp_s: Annotated[float, _doc("the interface's receive timestamp, s (python-can)")]
    arbitration_id: int
    is_extended_id: bool
    is_error_frame: NotRequired[bool]
    is_remote_frame: NotRequired[bool]
    dlc: int
    data: Annotated[str, _doc("payload bytes, hex")]
    channel: NotRequired[str | None]


@_schema_name(SENSOR)
class SensorMessage(TypedDict):
    """``/sensor/<role>``: the physical value before and after the prefilter."""

    t_ns: Annotated[int, _doc("tick time, monotonic ns")]
    tick: int
    role: str
    unit: str
    value: Annotated[
        float | None,
        _doc(
            "physical value before the prefilter; wheels: travel increment over the tick, "
            "m (from a counter) or speed, m/s (from a bus signal)"
        ),
    ]
    filtered: Annotated[float | None, _doc("after the prefilter (what fusion used)")]
    valid: bool
    reason: str


@_schema_name(ESTIMATE_STATE)
class StateMessage(TypedDict):
    """``/estimate/state``: the error-model filter's full output for one tick."""

    t_ns: int
    tick: int
    x_m: float
    y_m: float
    theta_rad: float
    speed_mps: float
    yaw_rate_rps: float
    sensor_errors: Annotated[
        dict[str, float],
        _doc(
            "estimated sensor errors by name (gyro bias rad/s, accel biases m/s^2, wheel "
            "scale errors, track error, ...)"
        ),
    ]
    covariance_diagonal: Annotated[dict[str, float], _doc("variance per state name")]
    distance_m: Annotated[float, _doc("estimated distance travelled since start, m")]
    pose_covariance: Annotated[
        list[float], _doc("3x3 covariance of (x, y, theta), row-major, m and rad")
    ]
    at_rest: Annotated[bool, _doc("zero-velocity detected")]


@_schema_name(FUSION_STATUS)
class FusionStatusMessage(TypedDict):
    """``/fusion/status/<source>``: the per-update status record."""

    t_ns: int
    tick: int
    source: str
    observation: list[float | None]
    innovation: list[float | None]
    innovation_variance: list[float | None]
    nis: Annotated[float | None, _doc("normalised innovation squared")]
    test_ratio: float | None
    rejected: bool
    fused: bool


@_schema_name(DAQ_TIMING)
class TimingMessage(TypedDict):
    """``/daq/timing``: one record per tick of the sampler."""

    tick: Annotated[int, _doc("slot index k of the deadline t0 + k * period")]
    deadline_ns: Annotated[int, _doc("t0 + k * period, monotonic ns")]
    wake_ns: Annotated[int, _doc("when the sampler woke for it, monotonic ns")]
    lateness_ns: Annotated[int, _doc("wake - deadline, ns")]
    late: Annotated[bool, _doc("lateness above the configured tolerance")]
    missed_slots: Annotated[list[int], _doc("slot indices skipped just before this tick")]
    late_total: int
    missed_total: int
    overruns_total: Annotated[int, _doc("ticks whose processing ran past the next deadline")]
    hal_read_ns: Annotated[int, _doc("backend read time, ns")]
    process_ns: Annotated[int, _doc("prefilter + fusion + message build time, ns")]
    queue_depth: Annotated[int, _doc("batches waiting for the MCAP writer thread")]
    dropped_total: Annotated[int, _doc("messages dropped because the queue was full")]
    live_lag_reports: Annotated[
        int,
        _doc(
            "live view: foxglove-sdk's 'outbox for client ... full' reports so far, each at "
            "least one message a slow client lost (the SDK counts no messages and logs at most "
            "one report per 30 s)"
        ),
    ]


POSD_MESSAGES: tuple[Any, ...] = (
    RawCounterMessage,
    RawCodeMessage,
    CanFrameMessage,
    SensorMessage,
    StateMessage,
    FusionStatusMessage,
    TimingMessage,
)


# -- Foxglove's messages (schemas: the official files) ------------------------------------


class Time(TypedDict):
    sec: int
    nsec: int


class Vector3(TypedDict):
    x: float
    y: float
    z: float


class Quaternion(TypedDict):
    x: float
    y: float
    z: float
    w: float


class Pose(TypedDict):
    position: Vector3
    orientation: Quaternion


class PoseInFrame(TypedDict):
    timestamp: Time
    frame_id: str
    pose: Pose


class FrameTransform(TypedDict):
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


class Log(TypedDict):
    timestamp: Time
    level: int
    message: str
    name: str
    file: str
    line: int


# -- schemas and channels ------------------------------------------------------------------


def posd_schema(cls: Any) -> dict[str, Any]:
    """The JSON Schema of a posd message class (pydantic's, of the TypedDict)."""
    schema: dict[str, Any] = TypeAdapter(cls).json_schema()
    return schema


@cache
def foxglove_schema(name: str) -> dict[str, Any]:
    """The official Foxglove JSON Schema for ``name`` (e.g. ``foxglove.PoseInFrame``)."""
    text = resources.files("daq.schemas").joinpath(_FOXGLOVE_FILES[name]).read_text()
    schema: dict[str, Any] = json.loads(text)
    return schema


class JsonEncoder:
    """A channel's schema and its encoding (the MCAP writer's encoder protocol):
    ``schema_name``, ``schema_data`` (the schema as compact JSON), ``schema_encoding``,
    ``message_encoding`` and ``encode`` (:func:`encode`, for every schema)."""

    schema_encoding = SCHEMA_ENCODING
    message_encoding = MESSAGE_ENCODING
    encode = staticmethod(encode)

    def __init__(self, schema_name: str, schema: dict[str, Any]) -> None:
        self.schema_name = schema_name
        self.schema_data = encode(schema)

    @property
    def schema(self) -> dict[str, Any]:
        schema: dict[str, Any] = json.loads(self.schema_data)
        return schema


@cache
def encoder_for(schema_name: str) -> JsonEncoder:
    """The shared encoder of a posd or Foxglove schema name."""
    if schema_name in _FOXGLOVE_FILES:
        return JsonEncoder(schema_name, foxglove_schema(schema_name))
    for cls in POSD_MESSAGES:
        if cls.schema_name == schema_name:
            return JsonEncoder(schema_name, posd_schema(cls))
    raise KeyError(f"unknown message schema {schema_name!r}")


# -- builders --------------------------------------------------------------------------------


def finite_or_none(value: float | None) -> float | None:
    """JSON has no NaN/inf: map them to null."""
    if value is None or not math.isfinite(value):
        return None
    return float(value)


def finite_list(values: Any) -> list[float | None]:
    """Python floats, non-finite ones None (one check when all are finite)."""
    floats = list(map(float, values))
    if math.isfinite(sum(floats)):
        return floats  # type: ignore[return-value]
    return [v if math.isfinite(v) else None for v in floats]


def finite_floats(values: Any) -> list[float]:
    """Python floats, non-finite ones 0.0 (:func:`finite`; one check when all are
    finite)."""
    floats = list(map(float, values))
    if math.isfinite(sum(floats)):
        return floats
    return [finite(v) for v in floats]


def finite(value: float) -> float:
    """A number a Foxglove pose or a state must have: non-finite becomes 0.0 (reported
    elsewhere, not written as null)."""
    return float(value) if math.isfinite(value) else 0.0


def stamp(wall_ns: int) -> Time:
    """Foxglove ``time`` from integer ns."""
    sec, nsec = divmod(wall_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def pose_in_frame(
    wall_ns: int, frame_id: str, x_m: float, y_m: float, theta_rad: float
) -> PoseInFrame:
    """``foxglove.PoseInFrame`` of a planar pose (z = 0, rotation about z by theta)."""
    half = 0.5 * finite(theta_rad)
    return {
        "timestamp": stamp(wall_ns),
        "frame_id": frame_id,
        "pose": {
            "position": {"x": finite(x_m), "y": finite(y_m), "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
        },
    }


def frame_transform(
    wall_ns: int, parent: str, child: str, x_m: float, y_m: float, theta_rad: float
) -> FrameTransform:
    """``foxglove.FrameTransform`` placing ``child`` in ``parent``."""
    half = 0.5 * finite(theta_rad)
    return {
        "timestamp": stamp(wall_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": finite(x_m), "y": finite(y_m), "z": 0.0},
        "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
    }


def log_record(
    wall_ns: int, level: int, message: str, name: str, file: str = "", line: int = 0
) -> Log:
    """``foxglove.Log``."""
    return {
        "timestamp": stamp(wall_ns),
        "level": level,
        "message": message,
        "name": name,
        "file": file,
        "line": line,
    }
