"""MCAP message models and their JSON encoders.

Every channel posd writes has a JSON Schema:
- posd's own messages are pydantic models below; their schema is generated with
  ``model_json_schema()`` and registered under the model's ``posd.*`` title.
- the Foxglove well-known messages (``foxglove.PoseInFrame``, ``foxglove.FrameTransform``,
  ``foxglove.Log``) use Foxglove's official schema files from ``daq/schemas/`` verbatim.

On the hot path the pipeline builds plain dicts with the builders in this module, and
the writer thread encodes each with its schema's encoder (:func:`encoder_for`: a
template compiled for the message's shape, or the C JSON encoder; the same bytes either
way; constructing a pydantic model per message per tick would cost more than the whole
filter step). The test suite checks
every recorded message against its channel's schema with ``jsonschema``, so the builders
and the models cannot drift apart.

Units: SI (metres, radians, seconds, m/s, rad/s, m/s^2); times are integer nanoseconds.
``t_ns`` fields are on the monotonic clock (what the HAL stamps); MCAP ``log_time`` is the
same instant mapped to wall time once at start (:class:`hal.clock.WallClock`).
"""

from __future__ import annotations

import json
import json.encoder
import math
import types
import typing
from functools import cache
from importlib import resources
from typing import Any, ClassVar

import msgspec
from pydantic import BaseModel, ConfigDict, Field

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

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


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    schema_name: ClassVar[str]
    floats_repeat: ClassVar[bool] = False
    """many of a message's floats are the previous message's (encoder_for memoises
    their text)"""


class RawCounterMessage(_Message):
    """``/raw/counter/<channel>``: one counter read as the HAL returned it."""

    model_config = ConfigDict(title="posd.RawCounter", extra="forbid", frozen=True)
    schema_name: ClassVar[str] = "posd.RawCounter"

    t_ns: int = Field(description="acquisition time, monotonic ns")
    tick: int = Field(description="sampler tick index")
    channel: str
    role: str
    raw: int | None = Field(description="raw count of the declared bit width, None if unread")
    count: int | None = Field(description="unwrapped signed 64-bit cumulative count")
    travel_m: float | None = Field(description="cumulative wheel travel, m")
    valid: bool
    reason: str = Field(description="hal.types.Reason value ('ok' when valid)")
    detail: str = ""


class RawCodeMessage(_Message):
    """``/raw/adc/<channel>`` (ADC codes) or ``/raw/code/<channel>`` (bus signals)."""

    model_config = ConfigDict(title="posd.RawCode", extra="forbid", frozen=True)
    schema_name: ClassVar[str] = "posd.RawCode"

    t_ns: int = Field(description="acquisition time of the raw value, monotonic ns")
    tick: int
    channel: str
    role: str
    raw: int | None = Field(description="raw integer code, None if unread")
    value: float | None = Field(description="calibrated physical value (role's SI unit)")
    age_ns: int = Field(description="tick time minus acquisition time, ns (CAN hold age)")
    valid: bool
    reason: str
    detail: str = ""


class CanFrameMessage(_Message):
    """``/raw/can``: every CAN frame the bridge received, as received."""

    model_config = ConfigDict(title="posd.CanFrame", extra="forbid", frozen=True)
    schema_name: ClassVar[str] = "posd.CanFrame"

    t_ns: int = Field(description="the tick that drained it from the bus, monotonic ns")
    timestamp_s: float = Field(description="the interface's receive timestamp, s (python-can)")
    arbitration_id: int
    is_extended_id: bool
    is_error_frame: bool = False
    is_remote_frame: bool = False
    dlc: int
    data: str = Field(description="payload bytes, hex")
    channel: str | None = None


class SensorMessage(_Message):
    """``/sensor/<role>``: the physical value before and after the prefilter."""

    model_config = ConfigDict(title="posd.Sensor", extra="forbid", frozen=True)
    schema_name: ClassVar[str] = "posd.Sensor"

    t_ns: int = Field(description="tick time, monotonic ns")
    tick: int
    role: str
    unit: str
    value: float | None = Field(
        description="physical value before the prefilter; wheels: travel increment over "
        "the tick, m (from a counter) or speed, m/s (from a bus signal)"
    )
    filtered: float | None = Field(description="after the prefilter (what fusion used)")
    valid: bool
    reason: str


class StateMessage(_Message):
    """``/estimate/state``: the error-model filter's full output for one tick."""

    model_config = ConfigDict(title="posd.EstimateState", extra="forbid", frozen=True)
    schema_name: ClassVar[str] = "posd.EstimateState"
    floats_repeat: ClassVar[bool] = True  # the calibration between updates, and more

    t_ns: int
    tick: int
    x_m: float
    y_m: float
    theta_rad: float
    speed_mps: float
    yaw_rate_rps: float
    sensor_errors: dict[str, float] = Field(
        description="estimated sensor errors by name (gyro bias rad/s, accel biases m/s^2, "
        "wheel scale errors, track error, ...)"
    )
    covariance_diagonal: dict[str, float] = Field(description="variance per state name")
    distance_m: float = Field(description="estimated distance travelled since start, m")
    pose_covariance: list[float] = Field(
        description="3x3 covariance of (x, y, theta), row-major, m and rad"
    )
    at_rest: bool = Field(description="zero-velocity detected")


class FusionStatusMessage(_Message):
    """``/fusion/status/<source>``: the per-update status record."""

    model_config = ConfigDict(title="posd.FusionStatus", extra="forbid", frozen=True)
    schema_name: ClassVar[str] = "posd.FusionStatus"

    t_ns: int
    tick: int
    source: str
    observation: list[float | None]
    innovation: list[float | None]
    innovation_variance: list[float | None]
    nis: float | None = Field(description="normalised innovation squared")
    test_ratio: float | None
    rejected: bool
    fused: bool


class TimingMessage(_Message):
    """``/daq/timing``: one record per tick of the sampler."""

    model_config = ConfigDict(title="posd.DaqTiming", extra="forbid", frozen=True)
    schema_name: ClassVar[str] = "posd.DaqTiming"

    tick: int = Field(description="slot index k of the deadline t0 + k * period")
    deadline_ns: int = Field(description="t0 + k * period, monotonic ns")
    wake_ns: int = Field(description="when the sampler woke for it, monotonic ns")
    lateness_ns: int = Field(description="wake - deadline, ns")
    late: bool = Field(description="lateness above the configured tolerance")
    missed_slots: list[int] = Field(description="slot indices skipped just before this tick")
    late_total: int
    missed_total: int
    overruns_total: int = Field(description="ticks whose processing ran past the next deadline")
    hal_read_ns: int = Field(description="backend read time, ns")
    process_ns: int = Field(description="prefilter + fusion + message build time, ns")
    queue_depth: int = Field(description="batches waiting for the MCAP writer thread")
    dropped_total: int = Field(description="messages dropped because the queue was full")


POSD_MESSAGES: tuple[type[_Message], ...] = (
    RawCounterMessage,
    RawCodeMessage,
    CanFrameMessage,
    SensorMessage,
    StateMessage,
    FusionStatusMessage,
    TimingMessage,
)


class JsonEncoder:
    """Encodes dicts as compact JSON for one schema (the MCAP writer's encoder protocol).

    schema_name, schema_encoding, schema_data: what the writer registers.
    message_encoding: the channel's message encoding.
    fields: the message's shape as the builders make it (:data:`FieldSpec`, keys in
        order); with it, :meth:`encode` runs a specialised encoder compiled for that
        shape, which returns exactly the bytes of the generic encoder (any message of
        another shape, key order or value type goes to the generic one). None: generic.
    learn: ``fields`` has maps or lists of floats; compile per shape seen, with the
        floats' text memoised (:func:`learning_encoder`).
    """

    __slots__ = (
        "_encode",
        "fields",
        "message_encoding",
        "schema_data",
        "schema_encoding",
        "schema_name",
    )

    def __init__(
        self,
        schema_name: str,
        schema: dict[str, Any],
        fields: FieldSpec | None = None,
        *,
        learn: bool = False,
    ) -> None:
        self.schema_name = schema_name
        self.schema_encoding = SCHEMA_ENCODING
        self.message_encoding = MESSAGE_ENCODING
        self.schema_data = json.dumps(schema, separators=(",", ":")).encode()
        self.fields = fields
        self._encode = encode

    def encode(self, message: Any) -> bytes:
        """dict -> UTF-8 JSON; raises ValueError on NaN/inf (builders map them to None)
        and TypeError on a value JSON has no type for."""
        return self._encode(message)

    @property
    def schema(self) -> dict[str, Any]:
        schema: dict[str, Any] = json.loads(self.schema_data)
        return schema


def _no_default(value: Any) -> Any:
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def _compact_dumps() -> Any:
    """Compact, NaN-refusing JSON. With CPython's C accelerator the encoder is built once
    (``json.dumps`` builds it per call, ~30 % of the cost of a small message)."""
    c_make_encoder = getattr(json.encoder, "c_make_encoder", None)
    if c_make_encoder is None:  # pragma: no cover - no C accelerator
        return json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
    iterencode = c_make_encoder(
        None,
        _no_default,
        json.encoder.encode_basestring_ascii,
        None,
        ":",
        ",",
        False,
        False,
        False,
    )

    def dumps(value: Any) -> str:
        return "".join(iterencode(value, 0))

    return dumps


_dumps = _compact_dumps()


def generic_encode(message: Any) -> bytes:
    """The generic compact JSON of any value (``separators=(",", ":")``, ASCII with
    escapes, insertion order, NaN/inf refused with ValueError): the reference every
    specialised encoder's bytes equal."""
    data: bytes = _dumps(message).encode()
    return data


_msgspec_encode = msgspec.json.Encoder().encode


def encode(message: Any) -> bytes:
    """The JSON bytes of any message posd writes (the one codec: msgspec's C encoder).
    Stable entry point: what the MCAP writer writes is what this returns."""
    return _msgspec_encode(message)


# -- specialised encoders ---------------------------------------------------------------
#
# A message's shape is a FieldSpec: ("obj", ((key, spec), ...)) with leaves "int",
# "float", "str", "bool", "int?", "float?", "str?" (None allowed), "any" (encoded
# generically), ("list", leaf), ("map", "float") (dict[str, float]) and, in the shapes
# a learning encoder derives from a message, ("items", n, leaf) (a list of n). The compiled
# encoder checks the shape in one pass (exact dict types and key order of the objects,
# exact int / float / str / bool leaves, finite floats) and formats the whole message
# with one %-format of a template whose keys are pre-encoded; floats use float.__repr__
# (what the C encoder uses), ints int.__repr__, strings the C encoder's own escaper,
# lists and maps the C encoder itself. A message that does not match falls back to the
# generic encoder, so the bytes (and the ValueError / TypeError for NaN, inf or a foreign
# type) are always the generic ones. What it saves is the C encoder's per-object work
# (item lists, key encoding, chunk joins): 10-25 % of a small message; a float's repr
# (~0.3-0.8 us for 17 digits) is the same work either way, so /fusion/status/* keeps the
# generic encoder (encoder_for); /estimate/state (36 floats, ~40 % of them the previous
# tick's) has a learning encoder that memoises the floats' text (learning_encoder).

FieldSpec = Any
"""("obj", ((key, spec), ...)) | leaf | ("list", leaf) | ("map", "float") |
("items", n, leaf)"""

_escape = json.encoder.encode_basestring_ascii

_LEAF_CHECK = {
    "int": "type({v}) is int",
    "float": "(type({v}) is float and {v} - {v} == 0.0)",
    "str": "type({v}) is str",
    "bool": "({v} is True or {v} is False)",
    "int?": "({v} is None or type({v}) is int)",
    "float?": "({v} is None or (type({v}) is float and {v} - {v} == 0.0))",
    "str?": "({v} is None or type({v}) is str)",
}
_LEAF_FORMAT = {
    "int": ("%d", "{v}"),
    "float": ("%r", "{v}"),
    "str": ("%s", "_escape({v})"),
    "bool": ("%s", '("true" if {v} else "false")'),
    "int?": ("%s", '("null" if {v} is None else {v})'),
    "float?": ("%s", '("null" if {v} is None else _repr({v}))'),
    "str?": ("%s", '("null" if {v} is None else _escape({v}))'),
}


_CONTAINERS = frozenset({("list", "float?"), ("list", "float"), ("list", "int"), ("map", "float")})
"""container shapes: encoded by the C encoder itself (its per-element cost is below any
check made in Python; the float reprs dominate)"""


def compile_encoder(
    spec: FieldSpec,
    *,
    float_memo: dict[float, str] | None = None,
    on_mismatch: Any = None,
) -> Any:
    """``message -> bytes`` specialised for messages of shape ``spec`` (see above);
    byte for byte the generic encoder's output for every input.

    float_memo: the text of float leaves is looked up here first, and stored (see
        :func:`learning_encoder`); exact: only nonzero finite floats are kept, and two
        of them are ``==`` (the dict's test) only when they are the same double.
    on_mismatch: called with a message that does not have the shape (default: the
        generic encoder).
    """
    if not (isinstance(spec, tuple) and spec[0] == "obj"):
        raise ValueError(f"a message spec must be an ('obj', fields) tuple, got {spec!r}")
    namespace: dict[str, Any] = {
        "_escape": _escape,
        "_repr": float.__repr__,
        "_dumps": _dumps,
        "_generic": generic_encode if on_mismatch is None else on_mismatch,
        "_memo": float_memo,
        "_memo_get": None if float_memo is None else float_memo.get,
        "_MEMO_SIZE": FLOAT_MEMO_SIZE,
    }
    lines = ["def encode(m):"]
    checks: list[str] = []
    template: list[str] = []
    args: list[str] = []
    memo_lines: list[str] = []
    counter = 0
    depth = 1

    def walk(node: FieldSpec, var: str) -> None:
        nonlocal counter, depth
        if isinstance(node, tuple) and node[0] == "obj":
            keys = tuple(k for k, _ in node[1])
            name = f"_K{len(namespace)}"
            namespace[name] = keys
            lines.append("    " * depth + f"if type({var}) is dict and tuple({var}) == {name}:")
            depth += 1
            template.append("{")
            for i, (key, sub) in enumerate(node[1]):
                counter += 1
                child = f"v{counter}"
                lines.append("    " * depth + f"{child} = {var}[{key!r}]")
                template.append(("," if i else "") + _escape(key).replace("%", "%%") + ":")
                walk(sub, child)
            template.append("}")
            return
        if isinstance(node, tuple) and node[0] == "items":  # a list of n leaves
            _kind, n, leaf = node
            lines.append("    " * depth + f"if type({var}) is list and len({var}) == {n}:")
            depth += 1
            template.append("[")
            for i in range(n):
                counter += 1
                child = f"v{counter}"
                lines.append("    " * depth + f"{child} = {var}[{i}]")
                template.append("," if i else "")
                walk(leaf, child)
            template.append("]")
            return
        if node == "float" and float_memo is not None:
            checks.append(_LEAF_CHECK[node].format(v=var))
            text = f"t{var[1:]}"
            memo_lines.extend(
                [
                    f"{text} = _memo_get({var})",
                    f"if {text} is None:",
                    f"    {text} = _repr({var})",
                    f"    if {var}:  # +0.0 and -0.0 are == : never kept",
                    f"        _memo[{var}] = {text}",
                ]
            )
            template.append("%s")
            args.append(text)
            return
        if node in _LEAF_CHECK:
            checks.append(_LEAF_CHECK[node].format(v=var))
            fmt, expr = _LEAF_FORMAT[node]
        elif node == "any" or (isinstance(node, tuple) and node in _CONTAINERS):
            fmt, expr = "%s", "_dumps({v})"
        else:
            raise ValueError(f"unknown field spec {node!r}")
        template.append(fmt)
        args.append(expr.format(v=var))

    walk(spec, "m")
    namespace["_TEMPLATE"] = "".join(template)
    condition = " and ".join(checks) or "True"
    lines.append("    " * depth + f"if {condition}:")
    if memo_lines:
        indent = "    " * (depth + 1)
        lines.append(indent + "if len(_memo) > _MEMO_SIZE:")
        lines.append(indent + "    _memo.clear()")
        lines.extend(indent + line for line in memo_lines)
    arg_tuple = ", ".join(args) + ("," if len(args) == 1 else "")
    lines.append("    " * (depth + 1) + f"return (_TEMPLATE % ({arg_tuple})).encode()")
    lines.append("    return _generic(m)")
    source = "\n".join(lines) + "\n"
    exec(compile(source, "<posd specialised encoder>", "exec"), namespace)
    encode: Any = namespace["encode"]
    encode.__doc__ = "specialised compact-JSON encoder (generated)\n\n" + source
    return encode


FLOAT_MEMO_SIZE = 4096
"""floats whose text a learning encoder keeps (then it starts again)"""
LEARNED_SHAPES = 4
"""shapes a learning encoder compiles at most (then the others go to the generic one)"""


def specialised_spec(spec: FieldSpec, message: Any) -> FieldSpec | None:
    """``spec`` with its maps and lists of floats replaced by the keys and the length
    ``message`` has (``("map", "float")`` -> an ``("obj", ...)`` of float leaves,
    ``("list", "float")`` -> ``("items", n, "float")``), so that all of it compiles into
    one template; None when ``message`` does not fit ``spec`` that far (not a dict, a
    key missing, a non-string map key)."""
    if isinstance(spec, tuple) and spec[0] == "obj":
        if type(message) is not dict or tuple(message) != tuple(k for k, _ in spec[1]):
            return None
        fields = []
        for key, sub in spec[1]:
            one = specialised_spec(sub, message[key])
            if one is None:
                return None
            fields.append((key, one))
        return ("obj", tuple(fields))
    if spec == ("map", "float"):
        if type(message) is not dict or not all(type(k) is str for k in message):
            return None
        return ("obj", tuple((k, "float") for k in message))
    if spec == ("list", "float"):
        return ("items", len(message), "float") if type(message) is list else None
    return spec


def learning_encoder(spec: FieldSpec) -> Any:
    """``message -> bytes``, the generic encoder's bytes, for a shape with maps and
    lists of floats (``/estimate/state``): the first message of each shape (its map keys
    and list lengths; at most :data:`LEARNED_SHAPES`) compiles a template for exactly
    that shape (:func:`specialised_spec`), whose floats' text is memoised across
    messages (:func:`compile_encoder`'s float_memo).

    Why: a float's repr (17 digits, ~0.5 us) is nearly all of such a message's cost, and
    about 40 % of a state's floats are the previous tick's (the calibration between
    updates, the variances of states with no process noise, a pose at rest); the memo
    turns those into a dict lookup (measured on a 10-minute log: 22.3 -> 18.0 us per
    /estimate/state). The memo is exact: see :func:`compile_encoder`. Any message that
    fits no learned shape (another key, a NaN, a numpy float) gets the generic encoder,
    so the bytes and the errors are always the generic ones."""
    memo: dict[float, str] = {}
    learned: dict[FieldSpec, Any] = {}
    last: list[Any] = [None]

    def miss(_message: Any) -> None:
        return None

    def encode(message: Any) -> bytes:
        current = last[0]
        if current is not None:
            out: bytes | None = current(message)
            if out is not None:
                return out
        shape = specialised_spec(spec, message)
        if shape is not None:
            compiled = learned.get(shape)
            if compiled is None and len(learned) < LEARNED_SHAPES:
                compiled = learned[shape] = compile_encoder(
                    shape, float_memo=memo, on_mismatch=miss
                )
            if compiled is not None:
                out = compiled(message)
                if out is not None:
                    last[0] = compiled
                    return out
        return generic_encode(message)

    encode.learned = learned  # type: ignore[attr-defined]
    encode.memo = memo  # type: ignore[attr-defined]
    return encode


def _containers(spec: FieldSpec) -> int:
    if isinstance(spec, tuple) and spec[0] == "obj":
        return sum(_containers(sub) for _key, sub in spec[1])
    return 1 if isinstance(spec, tuple) else 0


def model_fields_spec(model: type[BaseModel]) -> FieldSpec:
    """The FieldSpec of a posd pydantic model (its fields in declaration order, which is
    the builders' key order)."""
    fields = []
    for name, info in model.model_fields.items():
        fields.append((name, _annotation_spec(info.annotation)))
    return ("obj", tuple(fields))


def _annotation_spec(annotation: Any) -> FieldSpec:
    leaf = {int: "int", float: "float", str: "str", bool: "bool"}
    if annotation in leaf:
        return leaf[annotation]
    args = typing.get_args(annotation)
    origin = typing.get_origin(annotation)
    if origin in (types.UnionType, typing.Union) and len(args) == 2 and type(None) in args:
        other = args[0] if args[1] is type(None) else args[1]
        if other in leaf and other is not bool:
            return leaf[other] + "?"
    if origin is list and len(args) == 1:
        inner = _annotation_spec(args[0])
        if ("list", inner) in _CONTAINERS:
            return ("list", inner)
    if origin is dict and args == (str, float):
        return ("map", "float")
    return "any"


_STAMP = ("obj", (("sec", "int"), ("nsec", "int")))
_VECTOR3 = ("obj", (("x", "float"), ("y", "float"), ("z", "float")))
_QUATERNION = ("obj", (("x", "float"), ("y", "float"), ("z", "float"), ("w", "float")))
FOXGLOVE_FIELDS: dict[str, FieldSpec] = {
    POSE_IN_FRAME: (
        "obj",
        (
            ("timestamp", _STAMP),
            ("frame_id", "str"),
            ("pose", ("obj", (("position", _VECTOR3), ("orientation", _QUATERNION)))),
        ),
    ),
    FRAME_TRANSFORM: (
        "obj",
        (
            ("timestamp", _STAMP),
            ("parent_frame_id", "str"),
            ("child_frame_id", "str"),
            ("translation", _VECTOR3),
            ("rotation", _QUATERNION),
        ),
    ),
    LOG: (
        "obj",
        (
            ("timestamp", _STAMP),
            ("level", "int"),
            ("message", "str"),
            ("name", "str"),
            ("file", "str"),
            ("line", "int"),
        ),
    ),
}
"""the shapes :func:`pose_in_frame`, :func:`frame_transform` and :func:`log_record` build"""


@cache
def foxglove_schema(name: str) -> dict[str, Any]:
    """The official Foxglove JSON Schema for ``name`` (e.g. ``foxglove.PoseInFrame``)."""
    text = resources.files("daq.schemas").joinpath(_FOXGLOVE_FILES[name]).read_text()
    schema: dict[str, Any] = json.loads(text)
    return schema


@cache
def encoder_for(schema_name: str) -> JsonEncoder:
    """The shared encoder of a posd or Foxglove schema name."""
    if schema_name in _FOXGLOVE_FILES:
        return JsonEncoder(schema_name, foxglove_schema(schema_name), FOXGLOVE_FIELDS[schema_name])
    for model in POSD_MESSAGES:
        if model.schema_name == schema_name:
            spec = model_fields_spec(model)
            learn = False
            if _containers(spec) > 1:
                # mostly floats in lists and maps (/estimate/state, /fusion/status/*): the
                # C encoder's own walk is as fast as a template; what pays is not
                # formatting a float again (learning_encoder), where floats repeat
                learn = model.floats_repeat
                spec = spec if learn else None
            return JsonEncoder(schema_name, model.model_json_schema(), spec, learn=learn)
    raise KeyError(f"unknown message schema {schema_name!r}")


# -- builders (hot path) ---------------------------------------------------------------


def finite_or_none(value: float | None) -> float | None:
    """JSON has no NaN/inf: map them to null."""
    if value is None or not math.isfinite(value):
        return None
    return float(value)


def finite_list(values: Any) -> list[float | None]:
    return [finite_or_none(float(v)) for v in values]


def stamp(wall_ns: int) -> dict[str, int]:
    """Foxglove ``time`` from integer ns."""
    sec, nsec = divmod(wall_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _quaternion_z(theta_rad: float) -> dict[str, float]:
    half = 0.5 * theta_rad
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def pose_in_frame(
    wall_ns: int, frame_id: str, x_m: float, y_m: float, theta_rad: float
) -> dict[str, Any]:
    """``foxglove.PoseInFrame`` of a planar pose (z = 0, rotation about z by theta)."""
    sec, nsec = divmod(wall_ns, 1_000_000_000)
    return stamped_pose_in_frame(sec, nsec, frame_id, x_m, y_m, theta_rad)


def finite_planar(x_m: float, y_m: float, theta_rad: float) -> tuple[float, float, float]:
    """A planar pose as finite Python floats (a non-finite value becomes 0.0, as
    :func:`_num`): a float that is finite already passes with a type and an arithmetic
    check, no call (the hot path: ~8 poses a tick)."""
    if not (type(x_m) is float and x_m - x_m == 0.0):
        x_m = _num(x_m)
    if not (type(y_m) is float and y_m - y_m == 0.0):
        y_m = _num(y_m)
    if not (type(theta_rad) is float and theta_rad - theta_rad == 0.0):
        theta_rad = _num(theta_rad)
    return x_m, y_m, theta_rad


def stamped_pose_in_frame(
    sec: int, nsec: int, frame_id: str, x_m: float, y_m: float, theta_rad: float
) -> dict[str, Any]:
    """:func:`pose_in_frame` with the stamp split already (``divmod(wall_ns, 10**9)``;
    one split serves all of a tick's poses)."""
    x_m, y_m, theta_rad = finite_planar(x_m, y_m, theta_rad)
    half = 0.5 * theta_rad
    return {
        "timestamp": {"sec": sec, "nsec": nsec},
        "frame_id": frame_id,
        "pose": {
            "position": {"x": x_m, "y": y_m, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": _sin(half), "w": _cos(half)},
        },
    }


def frame_transform(
    wall_ns: int, parent: str, child: str, x_m: float, y_m: float, theta_rad: float
) -> dict[str, Any]:
    """``foxglove.FrameTransform`` placing ``child`` in ``parent``."""
    sec, nsec = divmod(wall_ns, 1_000_000_000)
    return stamped_frame_transform(sec, nsec, parent, child, x_m, y_m, theta_rad)


def stamped_frame_transform(
    sec: int, nsec: int, parent: str, child: str, x_m: float, y_m: float, theta_rad: float
) -> dict[str, Any]:
    """:func:`frame_transform` with the stamp split already."""
    x_m, y_m, theta_rad = finite_planar(x_m, y_m, theta_rad)
    half = 0.5 * theta_rad
    return {
        "timestamp": {"sec": sec, "nsec": nsec},
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": x_m, "y": y_m, "z": 0.0},
        "rotation": {"x": 0.0, "y": 0.0, "z": _sin(half), "w": _cos(half)},
    }


_sin, _cos = math.sin, math.cos


def log_record(
    wall_ns: int, level: int, message: str, name: str, file: str = "", line: int = 0
) -> dict[str, Any]:
    """``foxglove.Log``."""
    return {
        "timestamp": stamp(wall_ns),
        "level": level,
        "message": message,
        "name": name,
        "file": file,
        "line": line,
    }


def _num(value: float) -> float:
    # Foxglove's schemas want numbers; a non-finite pose is reported, not written as null.
    return float(value) if math.isfinite(value) else 0.0
