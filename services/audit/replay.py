"""``posd replay``: the prefilters and the filter run again from a log's raw topics.

Each recorded tick is rebuilt from ``/raw/counter/*`` and ``/raw/adc|code/*`` alone (the
same reconstruction as :func:`daq.pipeline.snapshots_from_mcap`, on the faster chunk scan
of :mod:`services.audit.mcap_read`; a test checks the two agree) and pushed through a
:class:`daq.pipeline.Pipeline` built the way the daemon builds it, from the recorded
config (the ``posd`` metadata record) or from ``--config FILE``:

- channels and tick rate: always the recorded ones (the raw topics fix them);
- prefilter, fusion, ``[start]``, ``[vehicle]``, ``daq.stale_after_ms``,
  ``daq.baselines``: from the replay config;
- the start pose: the recorded ``/estimate/start`` (the pose the daemon started its
  estimators from) when the replay's ``[start]`` table is the recorded one; otherwise
  ``[start]``, with ``from_truth`` the first ``/truth/pose`` (headings recovered exactly
  from the quaternions);
- a ``backend reopened`` diagnostic resets the counters' last travel, as the daemon did.

The replayed ``/estimate/state`` of every tick is compared with the recorded one: the
same keys and the same values of the same types, every float with the same bits, count
as bit-identical (checked on :mod:`orjson`'s normal form of both, which is exact and a
tenth of the cost of writing posd's own JSON text; :func:`normal_form`); otherwise the
position and heading deviation enter the max and RMS.

Two cores: by default the log is read, and the states compared, in a forked reader
process (:func:`replay_ticks`, :class:`_ProcessTicks`), while this process runs the
pipeline; without an output file the reader process also runs the pipeline's sensor
stage (:meth:`Pipeline.sensor_frame`) and this one only the estimate stage, which evens
out the two processes' work. ``replay_log(..., reader_process=False)`` does all of it
here, with the same result (tested). ``python -m bench.replay`` measures both.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Generator, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from operator import attrgetter
from pathlib import Path
from typing import Any, TypeVar

from orjson import dumps as _orjson_dumps
from orjson import loads as _orjson_loads

from daq import messages as m
from daq.pipeline import (
    RECORDS_ALL,
    RECORDS_STATE,
    ChannelInfo,
    Pipeline,
    encoder_for_topic,
    is_raw_sample_topic,
)
from daq.sampler import Tick
from fusion.types import Pose2D, SensorFrame, VehicleGeometry
from hal.clock import WallClock
from hal.types import ChannelKind, Reason, Role, Sample, Snapshot
from services.audit.errors import AuditError, OutputError
from services.audit.mcap_read import McapLog, ProgressFn, RawMessage, decode, scan_json

T = TypeVar("T")

STATE_TOPIC = "/estimate/state"
PASS_THROUGH = ("/truth/pose", "/raw/can")
"""topics copied verbatim into the replayed log (not produced by the pipeline)"""
DIAGNOSTICS = "/diagnostics"
PIPELINE_DIAGNOSTICS = frozenset({"posd.sensor", "posd.fusion"})
"""/diagnostics sources the replayed pipeline writes anew; the others (daemon, HAL, bus,
sampler, MCAP writer) are copied from the recorded log"""


# -- config -------------------------------------------------------------------------------


def recorded_config(log: McapLog) -> Any:
    """The effective config the daemon recorded (``posd`` metadata ``config_json``)."""
    import json

    from pydantic import ValidationError

    from services.config import PosdConfig, format_errors

    md = log.posd_metadata()
    text = md.get("config_json")
    if not text:
        raise AuditError(f"{log.path}: the posd metadata record has no config_json")
    try:
        return PosdConfig.model_validate(json.loads(text))
    except ValueError as exc:
        if isinstance(exc, ValidationError):
            detail = format_errors(exc, source="recorded config").splitlines()[0]
        else:
            detail = str(exc)
        raise AuditError(f"{log.path}: the recorded config does not validate: {detail}") from None


def load_replay_config(path: str) -> Any:
    from services.config import ConfigFileError, load_config

    try:
        return load_config(path, environ={})
    except ConfigFileError as exc:
        lines = str(exc).splitlines()
        more = f" (and {len(lines) - 1} more problems)" if len(lines) > 1 else ""
        raise AuditError(f"--config {lines[0]}{more}") from None


def wall_clock(log: McapLog) -> WallClock:
    md = log.posd_metadata()
    try:
        return WallClock(int(md["monotonic_at_start_ns"]), int(md["wall_at_start_ns"]))
    except (KeyError, ValueError) as exc:
        raise AuditError(f"{log.path}: posd metadata lacks the clock mapping ({exc})") from None


def vehicle_geometry(config: Any, recorded: Any) -> VehicleGeometry:
    """``[vehicle]`` of the replay config, else of the recorded one, else the recorded
    backend's nominal geometry (as :meth:`services.daemon.Daemon._geometry`)."""
    from hal.errors import HalError
    from hal.registry import create_backend
    from services.config import nominal_geometry

    for cfg in (config, recorded):
        if cfg.vehicle is not None:
            return cfg.vehicle.geometry()
    try:
        backend = create_backend(recorded.hal)  # validates options, opens nothing
    except HalError as exc:
        raise AuditError(
            f"cannot get the vehicle geometry of the recorded backend: {exc}"
        ) from None
    geometry = nominal_geometry(backend)
    if geometry is not None:
        return geometry
    raise AuditError(
        f"no [vehicle] table in the config and backend {recorded.hal.backend!r} has no "
        "nominal geometry"
    )


def _channels(recorded: Any) -> list[ChannelInfo]:
    return [
        ChannelInfo(
            c.name, c.role, ChannelKind.COUNTER if c.kind == "counter" else ChannelKind.CODE
        )
        for c in recorded.hal.channels
    ]


def yaw_from_planar_quaternion(z: float, w: float) -> float:
    """theta with ``sin(theta/2) == z`` and ``cos(theta/2) == w`` bit for bit when one
    exists within a few ulps of ``2 atan2(z, w)`` (posd's :func:`daq.messages.pose_in_frame`
    writes exactly that quaternion), so a start pose taken from the log is the daemon's."""
    base = 2.0 * math.atan2(z, w)
    for turns in (0, 1, -1, 2, -2, 3, -3):  # a heading beyond +-2 pi: the same quaternion
        theta = base + 4.0 * math.pi * turns
        up = down = theta
        if math.sin(0.5 * theta) == z and math.cos(0.5 * theta) == w:
            return theta
        for _ in range(16):
            up, down = math.nextafter(up, math.inf), math.nextafter(down, -math.inf)
            for cand in (up, down):
                if math.sin(0.5 * cand) == z and math.cos(0.5 * cand) == w:
                    return cand
    return base


# -- raw topics -> snapshots ---------------------------------------------------------------


def recorded_snapshots(
    log: McapLog | Sequence[McapLog],
    extra_topics: tuple[str, ...] = (),
    *,
    progress: ProgressFn | None = None,
) -> Generator[tuple[Tick, Snapshot, list[tuple[str, int, bytes]]], None, None]:
    """``(Tick, Snapshot, other)`` per recorded tick from the raw topics, as
    :func:`daq.pipeline.snapshots_from_mcap`; ``other`` holds the messages of
    ``extra_topics`` seen since the previous tick (``(topic, log_time, payload)``).
    Several logs (the rotated files of one run, in order) are read as one.

    The hot loop of ``posd replay``'s reading (about 7 messages per tick): messages come a
    chunk at a time, payloads are decoded as :func:`~services.audit.mcap_read.decode`
    does, roles and reasons are looked up by value (:func:`_recorded_rows`), and samples,
    snapshots and ticks are built by :func:`_slots_builder` (the same objects as their
    constructors build; :func:`_built_tick`)."""
    built = _built_tick
    for row in _recorded_rows(log, extra_topics, progress):
        yield built(row)


TickRow = tuple[int, int, dict[Role, tuple[Any, ...]], bool, list[tuple[str, int, bytes]]]
"""one recorded tick before its objects are built: ``(index, t_tick_ns, {role: Sample
fields in order}, any sample invalid, other)`` (plain values: cheap to pickle)"""


def _built_tick(row: TickRow) -> tuple[Tick, Snapshot, list[tuple[str, int, bytes]]]:
    index, t_tick, fields_by_role, faulty, other = row
    new_sample = _new_sample
    samples = {role: new_sample(*values) for role, values in fields_by_role.items()}
    faults = tuple(s for s in samples.values() if not s.valid) if faulty else ()
    return (
        _new_tick(index, t_tick, t_tick, 0, 0, (), False),
        _new_snapshot(t_tick, samples, None, 0, faults),
        other,
    )


def _recorded_rows(
    log: McapLog | Sequence[McapLog],
    extra_topics: tuple[str, ...],
    progress: ProgressFn | None,
) -> Generator[TickRow, None, None]:
    """:func:`recorded_snapshots` before the objects are built."""
    logs = [log] if isinstance(log, McapLog) else list(log)
    for one in logs:
        if not any(map(is_raw_sample_topic, one.topics())):
            raise AuditError(f"{one.path}: no /raw/* topics to replay from")
    seen = False
    current: int | None = None
    samples: dict[Role, tuple[Any, ...]] = {}
    faulty = False
    t_tick = 0
    other: list[tuple[str, int, bytes]] = []
    extras = set(extra_topics)
    counter_topic: dict[str, bool] = {}
    layout_values = _raw_layouts(logs)
    scan, text_of, slow_decode = scan_json, bytes.decode, decode
    roles, reasons = _ROLE_BY_VALUE, _REASON_BY_VALUE
    counter_kind, code_kind, nan = ChannelKind.COUNTER, ChannelKind.CODE, math.nan
    for batch in _chained(logs, extra_topics, progress):
        for topic, log_time, _publish_time, payload in batch:
            if topic in extras:
                other.append((topic, log_time, payload))
                continue
            seen = True
            is_counter = counter_topic.get(topic)
            if is_counter is None:
                is_counter = counter_topic[topic] = topic.startswith("/raw/counter/")
            values_of = layout_values.get(topic)
            fields = None if values_of is None else values_of(payload)
            if fields is not None:  # posd's own layout: the fields in key order, exact
                tick_index = fields[1]
            else:
                # decode(payload), inlined: the scanner directly when it takes the whole
                # payload
                try:
                    text = text_of(payload, "utf-8", "surrogatepass")
                    msg, end = scan(text, 0)
                    if end != len(text):
                        msg = slow_decode(payload)
                except Exception:  # decode raises the exact error json.loads would
                    msg = slow_decode(payload)
                tick_index = msg["tick"]
            if tick_index != current and current is not None:
                yield current, t_tick, samples, faulty, other
                samples = {}
                faulty = False
                other = []
            current = tick_index
            if fields is not None:
                if is_counter:  # _COUNTER_KEYS + _TAIL_KEYS, in order
                    (t_ns, _tick, channel, role_value, raw, count, value, valid,
                     reason_value, detail) = fields  # fmt: skip
                    t_tick = t_ns
                else:  # _CODE_KEYS + _TAIL_KEYS
                    (t_ns, _tick, channel, role_value, raw, value, age_ns, valid,
                     reason_value, detail) = fields  # fmt: skip
                    t_tick = t_ns + age_ns
                    count = None
            else:
                t_ns = msg["t_ns"]
                if is_counter:
                    value = msg["travel_m"]
                    t_tick = t_ns
                else:
                    value = msg["value"]
                    t_tick = t_ns + msg.get("age_ns", 0)
                channel = msg["channel"]
                role_value = msg["role"]
                raw = msg["raw"]
                valid = msg["valid"]
                reason_value = msg["reason"]
                count = msg.get("count") if is_counter else None
                detail = msg.get("detail", "")
            try:
                role = roles[role_value]
            except (KeyError, TypeError):
                role = Role(role_value)
            try:
                reason = reasons[reason_value]
            except (KeyError, TypeError):
                reason = Reason(reason_value)
            if not valid:
                faulty = True
            samples[role] = (  # the fields of Sample, in order
                channel,
                role,
                counter_kind if is_counter else code_kind,
                raw,
                nan if value is None else float(value),
                t_ns,
                valid,
                reason,
                count,
                detail,
            )
    if current is not None and samples:
        yield current, t_tick, samples, faulty, other
    if not seen:
        raise AuditError(
            f"{logs[0].path}: the /raw/* topics hold no samples (the backend delivered no data): "
            "nothing to replay"
        )


_COUNTER_KEYS = ("t_ns", "tick", "channel", "role", "raw", "count", "travel_m", "valid")
_CODE_KEYS = ("t_ns", "tick", "channel", "role", "raw", "value", "age_ns", "valid")
_TAIL_KEYS = ("reason", "detail")


def _raw_layouts(logs: Sequence[McapLog]) -> dict[str, Callable[[bytes], Any]]:
    """Per raw topic, the exact decoder of posd's own layout of its samples
    (:class:`~services.audit.mcap_read.FlatLayout` of ``posd.RawCounter`` on
    ``/raw/counter/*``, of ``posd.RawCode`` on the others), when its schema is that one
    and the layout's keys are the ones :func:`_recorded_rows` unpacks; a payload it
    does not match (None) is decoded as JSON. A topic without one is always JSON."""
    from services.audit.mcap_read import raw_sample_layouts

    layouts = raw_sample_layouts()
    counter, code = m.RawCounterMessage.schema_name, m.RawCodeMessage.schema_name
    wanted = {counter: _COUNTER_KEYS + _TAIL_KEYS, code: _CODE_KEYS + _TAIL_KEYS}
    found: dict[str, Callable[[bytes], Any]] = {}
    for one in logs:
        for topic in one.topics():
            if not is_raw_sample_topic(topic) or topic in found:
                continue
            schema = one.schema_name(topic)
            kind = counter if topic.startswith("/raw/counter/") else code
            layout = layouts.get(schema)
            if schema == kind and layout is not None and layout.keys == wanted[kind]:
                found[topic] = layout.values
    return found


_ROLE_BY_VALUE: dict[object, Role] = {r.value: r for r in Role}
_REASON_BY_VALUE: dict[object, Reason] = {r.value: r for r in Reason}


def _slots_builder(cls: type[T], name: str) -> Callable[..., T]:
    """A positional constructor for the frozen, slotted dataclass ``cls`` that sets its
    slots directly (what its generated ``__init__`` does through ``object.__setattr__``,
    a third of the cost). Every field is passed; ``cls`` itself when it has a
    ``__post_init__`` or is not a slotted dataclass (the builder would skip something).
    ``name``: the module-level name it is bound to (so that pickle finds it).
    """
    names = tuple(f.name for f in fields(cls))  # type: ignore[arg-type]
    slots = getattr(cls, "__slots__", ())
    if hasattr(cls, "__post_init__") or tuple(slots) != names:
        return cls
    setters = [getattr(cls, name).__set__ for name in names]
    new = object.__new__
    scope: dict[str, Any] = {"new": new, "cls": cls}
    scope.update({f"set_{k}": st for k, st in enumerate(setters)})
    args = ", ".join(names)
    body = "".join(f"    set_{k}(obj, {name})\n" for k, name in enumerate(names))
    exec(f"def build({args}):\n    obj = new(cls)\n{body}    return obj\n", scope)
    build: Callable[..., T] = scope["build"]
    build.__doc__ = f"{cls.__name__}({args}), built slot by slot"
    build.__module__ = __name__
    build.__name__ = build.__qualname__ = name
    return build


_new_sample = _slots_builder(Sample, "_new_sample")
_new_snapshot = _slots_builder(Snapshot, "_new_snapshot")
_new_tick = _slots_builder(Tick, "_new_tick")
_new_frame = _slots_builder(SensorFrame, "_new_frame")


def _chained(
    logs: list[McapLog], extra_topics: tuple[str, ...], progress: ProgressFn | None
) -> Iterator[list[RawMessage]]:
    """The raw topics and ``extra_topics`` of ``logs``, one after the other, a chunk's
    messages at a time; progress over the bytes of all of them."""
    total = sum(log_file_size(one) for one in logs)
    done = 0
    for one in logs:
        raw = [t for t in one.topics() if is_raw_sample_topic(t)]
        base = done

        def step(n: int, _total: int, base: int = base) -> None:
            if progress is not None:
                progress(base + n, total)

        yield from one.message_batches(
            [*raw, *extra_topics], progress=step if progress is not None else None
        )
        done += log_file_size(one)


# -- reading in a second process ---------------------------------------------------------

READER_BATCH_TICKS = 64
"""ticks per message from the reader process (about 20 kB pickled)"""


def reader_process_available() -> bool:
    """Whether :func:`replay_ticks` reads in a forked process here: two CPUs or more
    (on one, the second process only adds its own cost), POSIX ``fork``, and (Python >=
    3.12, which warns about forking a multi-threaded process) one thread."""
    import multiprocessing

    if (os.cpu_count() or 1) < 2 or "fork" not in multiprocessing.get_all_start_methods():
        return False
    return sys.version_info < (3, 12) or _os_threads() == 1


def _os_threads() -> int:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Threads:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    import threading

    return threading.active_count()


def replay_ticks(
    logs: Sequence[McapLog],
    extra_topics: tuple[str, ...] = (),
    *,
    progress: ProgressFn | None = None,
    process: bool | None = None,
) -> Iterator[tuple[Tick, Snapshot, list[tuple[str, int, bytes]]]]:
    """:func:`recorded_snapshots`, read in a second process (``process``: True; None:
    when :func:`reader_process_available`): a forked child scans, decompresses and
    decodes the file and sends the ticks here in batches, as plain :data:`TickRow` values
    (cheap to pickle), so this process only unpickles them and builds the objects (a
    third of the cost of reading) and the two run on two cores. The same
    ticks, the same errors (the child's exception is raised here, after the ticks read
    before it) and the same :attr:`McapLog.report` afterwards as in process."""
    source = _tick_source(logs, extra_topics, progress, process, compare_topic=None)
    try:
        yield from source.ticks()
    finally:
        source.close()


class _InlineTicks:
    """Ticks read here, and the replayed states compared here (no second process)."""

    runs_sensor_stage = False
    """the pipeline's sensor stage runs in the caller (see :class:`_ProcessTicks`)"""

    def __init__(
        self,
        logs: Sequence[McapLog],
        extra_topics: tuple[str, ...],
        progress: ProgressFn | None,
        compare_topic: str | None,
    ) -> None:
        self._items = recorded_snapshots(logs, extra_topics, progress=progress)
        self._topic = compare_topic
        self._comparison = _StateComparison()
        self._recorded: list[bytes] = []

    def ticks(self) -> Iterator[tuple[Tick, Snapshot, list[tuple[str, int, bytes]]]]:
        topic = self._topic
        for tick, snapshot, other in self._items:
            if topic is not None:
                self._recorded, other = _split_recorded(other, topic)
            yield tick, snapshot, other

    def frames(self) -> Iterator[tuple[int, SensorFrame]]:
        raise RuntimeError("the sensor stage runs in the caller: read ticks()")

    def compare(self, replayed: list[dict[str, Any]]) -> None:
        """The replayed states of the tick last yielded (usually one)."""
        self._comparison.tick(self._recorded, replayed)
        self._recorded = []

    def finish(self) -> _ComparisonResult:
        return self._comparison.result()

    def close(self) -> None:
        self._items.close()


class _ProcessTicks:
    """Ticks read by a forked child (see :func:`replay_ticks`), which also compares the
    replayed states with the recorded ones: they are sent to it pickled, and a thread of
    the child compares them while its main thread reads on. The child keeps the
    recorded states of each tick and pairs them with that tick's replayed ones, in
    order, exactly as :class:`_InlineTicks` does.

    Each replayed state goes as its normal form (:func:`normal_form`, made here: ~1.5
    us, and a few bytes to pickle, where the message's dicts cost more to pickle and
    unpickle), or as the message itself where it has none (:attr:`send_normal_forms`).

    ``sensor_stage`` (a replay that writes no file): a factory of the replay's
    :class:`~daq.pipeline.Pipeline` from the first tick's time. The child builds one
    and runs its sensor stage on every tick (:meth:`Pipeline.sensor_frame`, with the
    counter resets of the recorded ``backend reopened`` diagnostics), and sends the
    :class:`~fusion.types.SensorFrame` of each tick (:meth:`frames`) instead of its
    samples: this process then runs only the estimate stage
    (:meth:`Pipeline.process_frame`). The frames are the ones the inline replay builds,
    bit for bit (their fields are pickled exactly), so the states are too (tested); the
    sensor stage's other records (faults, raw and ``/sensor/*`` messages) are the
    child's and not used, as a replay that writes no file does not use them."""

    send_normal_forms = True
    """False: send every replayed state as its message (the comparison is the same; the
    tests pin both)"""

    def __init__(
        self,
        logs: Sequence[McapLog],
        extra_topics: tuple[str, ...],
        progress: ProgressFn | None,
        compare_topic: str | None,
        sensor_stage: Callable[[int], Pipeline] | None = None,
    ) -> None:
        import multiprocessing
        import pickle

        self._logs = list(logs)
        self._progress = progress
        self._dumps = pickle.dumps
        self._loads = pickle.loads
        self._pending: list[list[dict[str, Any] | bytes]] = []
        self.runs_sensor_stage = sensor_stage is not None
        """the child runs the sensor stage: read :meth:`frames`, not :meth:`ticks`"""
        ctx = multiprocessing.get_context("fork")
        self._conn, child_conn = ctx.Pipe(duplex=True)
        self._child = ctx.Process(
            target=_reader_main,
            args=(
                child_conn,
                self._conn,
                self._logs,
                extra_topics,
                progress is not None,
                compare_topic,
                sensor_stage,
            ),
            name="posd-replay-reader",
            daemon=True,
        )
        self._child.start()
        child_conn.close()

    def _died(self) -> AuditError:
        self._child.join(5.0)
        return AuditError(
            f"{self._logs[0].path}: the replay's reader process ended without a result "
            f"(exit code {self._child.exitcode})"
        )

    def _send(self, message: tuple[str, Any]) -> None:
        try:
            self._conn.send_bytes(self._dumps(message, -1))
        except OSError:  # the child is gone (EPIPE, ECONNRESET)
            raise self._died() from None

    def _receive(self) -> tuple[str, Any]:
        try:
            kind, body, done = self._loads(self._conn.recv_bytes())
        except (EOFError, OSError):
            raise self._died() from None
        if done is not None and self._progress is not None:
            self._progress(*done)
        if kind == "error":
            raise body
        return kind, body

    def ticks(self) -> Iterator[tuple[Tick, Snapshot, list[tuple[str, int, bytes]]]]:
        if self.runs_sensor_stage:
            raise RuntimeError("the reader process runs the sensor stage: read frames()")
        built = _built_tick  # the child sends rows: the objects are built here
        for body in self._batches():
            yield from map(built, body)

    def frames(self) -> Iterator[tuple[int, SensorFrame]]:
        """``(tick index, SensorFrame)`` per tick, when the child runs the sensor stage."""
        if not self.runs_sensor_stage:
            raise RuntimeError("the reader process sends ticks: read ticks()")
        new_frame = _new_frame
        for body in self._batches():
            for index, fields_ in body:
                yield index, new_frame(*fields_)

    def _batches(self) -> Iterator[list[Any]]:
        """The child's batches, in order."""
        while True:
            kind, body = self._receive()
            if kind == "ticks":
                yield body
            elif kind == "end":
                for one, report in zip(self._logs, body, strict=True):
                    one.report = report
                return

    def compare(self, replayed: list[dict[str, Any]]) -> None:
        # sent a batch of ticks at a time (one pickle of 64 ticks' states shares what
        # they share; a message's dicts are kept: the pipeline does not touch them again)
        if self.send_normal_forms:
            normal = normal_form
            self._pending.append([normal(msg) or msg for msg in replayed])
        else:
            self._pending.append(list(replayed))
        if len(self._pending) >= READER_BATCH_TICKS:
            self._send_pending()

    def _send_pending(self) -> None:
        self._send(("states", self._pending))
        self._pending = []

    def finish(self) -> _ComparisonResult:
        self._send_pending()
        self._send(("done", None))
        kind, body = self._receive()
        if kind != "compared":  # pragma: no cover - the protocol has no other answer
            raise AuditError(f"the replay's reader process answered {kind!r}")
        result: _ComparisonResult = body
        return result

    def close(self) -> None:
        self._conn.close()
        self._child.join(5.0)
        if self._child.is_alive():  # stopped early: the child may block on a send
            self._child.terminate()
            self._child.join(5.0)


def _keep_recorded(
    rows: Iterator[TickRow], topic: str, keep: Callable[[list[bytes]], None]
) -> Iterator[TickRow]:
    """``rows`` with each tick's payloads on ``topic`` taken out and passed to ``keep``."""
    for index, t_tick, fields_by_role, faulty, other in rows:
        states, other = _split_recorded(other, topic)
        keep(states)
        yield index, t_tick, fields_by_role, faulty, other


def _frames(
    rows: Iterator[TickRow], sensor_stage: Callable[[int], Pipeline]
) -> Iterator[tuple[int, tuple[Any, ...]]]:
    """The sensor stage of the replay on ``rows`` (in the reader process; see
    :class:`_ProcessTicks`): ``(tick index, the SensorFrame's fields in order)`` per
    tick, with the counters reset where the daemon reset them (:class:`_Reopenings`)."""
    pipeline: Pipeline | None = None
    reopenings: _Reopenings | None = None
    frame_fields = attrgetter(*(f.name for f in fields(SensorFrame)))  # a tuple, in order
    for row in rows:
        tick, snapshot, other = _built_tick(row)
        if pipeline is None:
            pipeline = sensor_stage(snapshot.t_ns)
            reopenings = _Reopenings(pipeline.wall_offset_ns)
        assert reopenings is not None
        for topic, log_time, payload in other:
            if topic == DIAGNOSTICS:
                reopenings.note(log_time, decode(payload))
        if reopenings.due(snapshot.t_ns):
            pipeline.reset_counters()
        yield tick.index, frame_fields(pipeline.sensor_frame(tick, snapshot)[0])


class _Reopenings:
    """The recorded ``backend reopened`` diagnostics (``posd.hal``): the daemon forgot
    the counters' last travel when the device came back, so the replay resets them
    (:meth:`Pipeline.reset_counters`) at the first tick at or after each one's time.
    ``offset_ns``: monotonic -> wall (the diagnostics' log times are wall times)."""

    def __init__(self, offset_ns: int) -> None:
        self.offset_ns = offset_ns
        self._times: list[int] = []

    def note(self, log_time: int, diagnostic: dict[str, Any]) -> None:
        """One recorded ``/diagnostics`` message (decoded) and its log time, ns."""
        if diagnostic.get("name", "") == "posd.hal" and "reopened" in diagnostic.get("message", ""):
            self._times.append(log_time)

    def due(self, t_ns: int) -> bool:
        """Whether a reset falls due at the tick at monotonic ``t_ns`` (taken once)."""
        times, wall_t = self._times, t_ns + self.offset_ns
        due = False
        while times and times[0] <= wall_t:
            times.pop(0)
            due = True
        return due


def _split_recorded(
    other: list[tuple[str, int, bytes]], topic: str
) -> tuple[list[bytes], list[tuple[str, int, bytes]]]:
    """A tick's other messages split into the payloads on ``topic`` (the recorded states
    the comparison keeps) and the rest (what the replay passes on)."""
    return [p for t, _lt, p in other if t == topic], [o for o in other if o[0] != topic]


def _tick_source(
    logs: Sequence[McapLog],
    extra_topics: tuple[str, ...],
    progress: ProgressFn | None,
    process: bool | None,
    compare_topic: str | None,
    sensor_stage: Callable[[int], Pipeline] | None = None,
) -> _InlineTicks | _ProcessTicks:
    """The reader process when ``process`` (None: :func:`reader_process_available`, and
    reading here if no process can be started), else reading here. ``sensor_stage``: see
    :class:`_ProcessTicks` (not used when reading here)."""
    if process is False or (process is None and not reader_process_available()):
        return _InlineTicks(logs, extra_topics, progress, compare_topic)
    try:
        return _ProcessTicks(logs, extra_topics, progress, compare_topic, sensor_stage)
    except OSError:  # no process to be had (limits)
        if process:
            raise
        return _InlineTicks(logs, extra_topics, progress, compare_topic)


def _reader_main(
    conn: Any,
    parent_end: Any,
    logs: list[McapLog],
    extra_topics: tuple[str, ...],
    with_progress: bool,
    compare_topic: str | None,
    sensor_stage: Callable[[int], Pipeline] | None = None,
) -> None:
    """The reader process: :func:`recorded_snapshots` into ``conn`` in batches of
    :data:`READER_BATCH_TICKS`, ``("ticks", [...], progress)`` (rows; with
    ``sensor_stage``, ``(tick index, SensorFrame fields)`` pairs from :func:`_frames`),
    then ``("end", reports, progress)`` or ``("error", exception, progress)``; meanwhile
    a thread compares the replayed states the parent sends (``("states", [states of a
    tick, ...])``, then ``("done", None)``) and the answer is ``("compared", result,
    None)``.
    ``parent_end``: the parent's end of the connection, inherited by the fork and closed
    here at once (else the child would never see the parent close it)."""
    import collections
    import gc
    import io
    import pickle
    import threading

    parent_end.close()
    gc.freeze()  # the inherited heap: not scanned (nor its pages copied) by collections here

    last: list[tuple[int, int] | None] = [None]

    def on_progress(done: int, total: int) -> None:
        last[0] = (done, total)

    buffer = io.BytesIO()
    pickler = pickle.Pickler(buffer, protocol=pickle.HIGHEST_PROTOCOL)
    send_lock = threading.Lock()

    def send(message: tuple[str, Any, Any]) -> None:
        with send_lock:
            buffer.seek(0)
            buffer.truncate()
            pickler.clear_memo()
            try:
                pickler.dump(message)
            except Exception as exc:  # an exception that does not pickle: its text
                if message[0] != "error":
                    raise
                buffer.seek(0)
                buffer.truncate()
                pickler.dump(("error", AuditError(f"{type(exc).__name__}: {exc}"), None))
            with buffer.getbuffer() as view:
                conn.send_bytes(view)

    recorded: collections.deque[list[bytes]] = collections.deque()
    compared: list[_ComparisonResult] = []

    def compare() -> None:
        comparison = _StateComparison()
        loads = pickle.loads
        try:
            while True:
                kind, body = loads(conn.recv_bytes())
                if kind == "done":
                    compared.append(comparison.result())
                    return
                for replayed in body:
                    comparison.tick(recorded.popleft(), replayed)
        except (EOFError, OSError):
            return  # the parent went away
        except Exception as exc:  # a bug: said to the parent, which stops
            send(("error", exc, None))

    comparer = threading.Thread(target=compare, name="compare", daemon=True)
    comparer.start()
    batch: list[Any] = []
    try:
        try:
            rows: Iterator[TickRow] = _recorded_rows(
                logs, extra_topics, on_progress if with_progress else None
            )
            if compare_topic is not None:
                rows = _keep_recorded(rows, compare_topic, recorded.append)
            items: Iterator[Any] = rows if sensor_stage is None else _frames(rows, sensor_stage)
            for row in items:
                batch.append(row)
                if len(batch) >= READER_BATCH_TICKS:
                    send(("ticks", batch, last[0]))
                    batch = []
                    last[0] = None
        except (BrokenPipeError, ConnectionResetError):
            raise  # the parent went away: below
        except Exception as exc:  # raised in the parent after the ticks before it
            send(("ticks", batch, last[0]))
            send(("error", exc, None))
            return
        send(("ticks", batch, None))
        send(("end", [one.report for one in logs], last[0]))
        comparer.join()
        if compared:
            send(("compared", compared[0], None))
    except (BrokenPipeError, ConnectionResetError, KeyboardInterrupt):
        pass  # the parent stopped reading (or was interrupted): nothing to say
    finally:
        conn.close()


@dataclass
class _ComparisonResult:
    deviation: Deviation
    sum_sq_position: float
    sum_sq_heading: float
    recorded_last: bytes | None


def normal_form(message: Any) -> bytes | None:
    """A decoded JSON message's normal form: its text as :mod:`orjson` writes it
    (compact, keys in their order, each float as the shortest text that reads back as
    the same double, ``-0.0`` kept), so two messages have the same normal form exactly
    when they hold the same keys in the same order and the same values of the same
    types, bit for bit. None where there is none: a NaN or infinity (orjson writes
    ``null`` for them, so any ``null`` is refused), an int beyond 64 bits, a type
    orjson does not take as it is (a numpy float, a dict with other keys).

    Why not posd's own JSON text: ``repr`` of 36 floats is ~20 us a state, which was
    the largest cost of comparing a replay; orjson writes the same values in ~1.5 us
    and reads a recorded state in ~2.5."""
    try:
        text: bytes = _orjson_dumps(message)
    except TypeError:
        return None
    return None if b"null" in text else text


def _recorded_normal_form(payload: bytes) -> bytes | None:
    """:func:`normal_form` of a recorded payload's decoded value (None: orjson does not
    read it, e.g. a NaN literal, or it has none)."""
    try:
        return _orjson_dumps(_orjson_loads(payload))
    except (ValueError, TypeError):  # orjson.JSONDecodeError is a ValueError
        return None


def same_values(a: Any, b: Any) -> bool:
    """Two decoded JSON values hold the same data bit for bit: the same types, floats
    with the same bits (``-0.0`` is not ``0.0``; NaN is NaN), dicts with the same keys
    (in any order: a log written by another encoder version may order them otherwise)
    and lists element by element. (``==`` would take ``-0.0`` for ``0.0`` and ``1``
    for ``1.0``.)"""
    if type(a) is not type(b):
        return False
    if type(a) is float:
        if a != a:
            return bool(b != b)
        return bool(a == b) and math.copysign(1.0, a) == math.copysign(1.0, b)
    if type(a) is dict:
        return a.keys() == b.keys() and all(same_values(v, b[k]) for k, v in a.items())
    if type(a) is list:
        return len(a) == len(b) and all(map(same_values, a, b))
    return bool(a == b)


class _StateComparison:
    """The replayed ``/estimate/state`` of each tick against the recorded one: the same
    normal form (:func:`normal_form`), else the same decoded values
    (:func:`same_values`), both bit-identical; otherwise the position and heading
    deviation."""

    def __init__(self) -> None:
        self.dev = Deviation()
        self.sum_sq_pos = self.sum_sq_head = 0.0
        self.recorded: dict[int, bytes] = {}
        self.recorded_last: bytes | None = None

    def tick(self, recorded: list[bytes], replayed: Sequence[dict[str, Any] | bytes]) -> None:
        """``recorded``: the states recorded since the previous tick; ``replayed``: the
        states the pipeline produced for this tick (each a message, or its normal form
        when the replay's other process made it)."""
        for payload in recorded:
            # the state record carries its tick index after a fixed prefix
            self.recorded[_tick_of(payload)] = payload
            self.recorded_last = payload
        dev = self.dev
        for item in replayed:
            mine: bytes | None
            if isinstance(item, bytes):
                mine = item
                tick = _tick_of(item)
            else:
                mine = normal_form(item)
                tick = item["tick"]
            rec = self.recorded.pop(tick, None)
            if rec is None:
                dev.only_replayed += 1
                continue
            dev.ticks_compared += 1
            if mine is not None and mine == _recorded_normal_form(rec):
                dev.bit_identical += 1
                continue
            # the message (from its normal form exactly: the floats read back as they were)
            msg: dict[str, Any] = decode(item) if isinstance(item, bytes) else item
            old = decode(rec)
            if same_values(old, msg):
                dev.bit_identical += 1
                continue
            err = math.hypot(msg["x_m"] - old["x_m"], msg["y_m"] - old["y_m"])
            head = abs(_wrap(msg["theta_rad"] - old["theta_rad"]))
            self.sum_sq_pos += err * err
            self.sum_sq_head += head * head
            if err > dev.max_position_m:
                dev.max_position_m = err
                dev.max_position_tick = msg["tick"]
            dev.max_heading_rad = max(dev.max_heading_rad, head)

    def result(self) -> _ComparisonResult:
        # a state recorded for a tick the replay never reached (its raw topics were cut off)
        self.dev.only_recorded = len(self.recorded)
        return _ComparisonResult(self.dev, self.sum_sq_pos, self.sum_sq_head, self.recorded_last)


def log_file_size(log: McapLog) -> int:
    try:
        return log.path.stat().st_size
    except OSError:
        return 0


# -- output --------------------------------------------------------------------------------


class _ReplayWriter:
    """The replayed log: mcap's Writer with posd's encoders (zstd chunks)."""

    def __init__(self, path: Path, source: McapLog, config: Any, config_source: str) -> None:
        from mcap.writer import CompressionType, Writer

        from daq.mcap_writer import chunk_appender
        from services.config import effective_document, to_toml

        try:
            self._fh = open(path, "xb")  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise OutputError(f"--out {path}: exists already (not overwritten)") from None
        except OSError as exc:
            raise OutputError(f"--out {path}: cannot write: {exc.strerror or exc}") from None
        self.path = path
        chunk_size = 1 << 20
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD, chunk_size=chunk_size)
        self._writer.start(profile="", library="posd replay")
        # the daemon's one-call add_message (the same bytes as the writer's own)
        self._add_message = chunk_appender(self._writer, chunk_size)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._encoders: dict[str, Any] = {}
        self._routes: dict[str, tuple[int, Callable[[Any], bytes]]] = {}
        md = dict(source.posd_metadata())
        import json

        doc = effective_document(config)
        md["config_json"] = json.dumps(doc, sort_keys=True)
        md["config_toml"] = to_toml(doc)
        md["config_source"] = config_source
        self._writer.add_metadata("posd", md)
        self._writer.add_metadata(
            "posd.replay",
            {"source": str(source.path), "config_source": config_source, "argv": repr(sys.argv)},
        )
        self.messages = 0

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            enc = encoder_for_topic(topic)
            if enc is None and topic == "/estimate/start":
                enc = m.encoder_for(m.POSE_IN_FRAME)
            if enc is None:
                raise AuditError(f"no encoder for topic {topic}")
            sid = self._schemas.get(enc.schema_name)
            if sid is None:
                sid = self._writer.register_schema(
                    enc.schema_name, enc.schema_encoding, enc.schema_data
                )
                self._schemas[enc.schema_name] = sid
            cid = self._writer.register_channel(topic, enc.message_encoding, sid)
            self._channels[topic] = cid
            self._encoders[topic] = enc
        return cid

    def write(self, topic: str, log_time: int, message: Any) -> None:
        cid = self._channel(topic)
        data = message if isinstance(message, bytes) else self._encoders[topic].encode(message)
        self._add_message(cid, log_time, data, log_time)
        self.messages += 1

    def write_all(self, records: list[tuple[str, int, Any]]) -> None:
        """:meth:`write` of each record (the pipeline's records of one tick)."""
        routes = self._routes
        add = self._add_message
        for topic, log_time, message in records:
            route = routes.get(topic)
            if route is None:
                route = routes[topic] = (self._channel(topic), self._encoders[topic].encode)
            cid, encode = route
            add(cid, log_time, message if type(message) is bytes else encode(message), log_time)
        self.messages += len(records)

    def close(self) -> None:
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._fh.close()


def default_out(log_path: Path) -> Path:
    base = log_path.with_name(f"{log_path.stem}-replay.mcap")
    k = 2
    out = base
    while out.exists():
        out = log_path.with_name(f"{log_path.stem}-replay-{k}.mcap")
        k += 1
    return out


# -- the replay ----------------------------------------------------------------------------


@dataclass
class Deviation:
    ticks_compared: int = 0
    bit_identical: int = 0
    """ticks whose replayed state holds the recorded one's values bit for bit (the same
    normal form, or the same values: :class:`_StateComparison`)"""
    only_recorded: int = 0
    """ticks with a recorded estimate but none replayed"""
    only_replayed: int = 0
    max_position_m: float = 0.0
    max_position_tick: int | None = None
    rms_position_m: float = 0.0
    max_heading_rad: float = 0.0
    rms_heading_rad: float = 0.0
    end_point_m: float | None = None
    recorded_end: tuple[float, float, float] | None = None
    replayed_end: tuple[float, float, float] | None = None
    recorded_errors: dict[str, float] = field(default_factory=dict)
    replayed_errors: dict[str, float] = field(default_factory=dict)


@dataclass
class ReplayResult:
    log: str
    config_source: str
    recorded_config: bool
    ticks: int
    log_seconds: float
    """span of the replayed ticks, s"""
    wall_seconds: float
    speedup: float
    deviation: Deviation
    out: str | None
    file_complete: bool
    continuation: bool = False
    """the log starts mid-run (a rotated file after the first): the filter state at its
    start was not recorded, so the replay starts afresh and cannot match"""
    messages_written: int = 0

    @property
    def identical(self) -> bool:
        d = self.deviation
        return (
            d.ticks_compared > 0
            and d.bit_identical == d.ticks_compared
            and d.only_recorded == 0
            and d.only_replayed <= (0 if self.file_complete else 1)
        )

    @property
    def ok(self) -> bool:
        """With the recorded config: bit-identical; with another: it ran."""
        return self.identical if self.recorded_config else self.ticks > 0

    def to_dict(self) -> dict[str, Any]:
        doc = asdict(self)
        doc["identical"] = self.identical
        return doc

    def text(self) -> str:
        d = self.deviation
        lines = [
            f"posd replay {self.log}",
            f"  config        {self.config_source}",
            f"  replayed      {self.ticks} ticks ({self.log_seconds:.2f} s of log) from the raw "
            f"topics in {self.wall_seconds:.2f} s: {self.speedup:.1f}x real time",
        ]
        if not self.recorded_config:
            lines.append(
                "  note          channels and tick rate are the recorded ones ([hal] and "
                "daq.rate_hz of the config are not used)"
            )
        if self.continuation:
            lines.append(
                "  note          this file continues a rotated log (no /estimate/start, first "
                "tick > 0): the filter starts afresh here, so it cannot match the recording"
            )
        if not self.file_complete:
            lines.append("  note          the log was not closed (crash?): replayed what it holds")
        if self.out is None:
            lines.append(
                "  note          no output file: the baselines were not re-run (they feed only "
                "/baseline/*/pose; --out writes them)"
            )
        verdict = (
            "bit-identical"
            if self.identical
            else f"{d.ticks_compared - d.bit_identical} of {d.ticks_compared} ticks differ"
        )
        lines.append(
            f"  estimates     {d.bit_identical} of {d.ticks_compared} ticks bit-identical to the "
            f"recorded {STATE_TOPIC} ({verdict})"
            + (f"; {d.only_recorded} recorded only" if d.only_recorded else "")
            + (f"; {d.only_replayed} replayed only" if d.only_replayed else "")
        )
        if d.recorded_end is not None and d.replayed_end is not None:
            rx, ry, rt = d.recorded_end
            px, py, pt = d.replayed_end
            lines.append(
                f"  end point     recorded ({rx:.4f}, {ry:.4f}) m, {rt:.4f} rad; replayed "
                f"({px:.4f}, {py:.4f}) m, {pt:.4f} rad: {d.end_point_m:.4g} m apart"
            )
        lines.append(
            f"  deviation     position max {d.max_position_m:.4g} m"
            + (f" (tick {d.max_position_tick})" if d.max_position_tick is not None else "")
            + f", RMS {d.rms_position_m:.4g} m; heading max {d.max_heading_rad:.4g} rad, "
            f"RMS {d.rms_heading_rad:.4g} rad"
        )
        names = [n for n in d.recorded_errors if n in d.replayed_errors]
        if names and not self.identical:
            lines.append("  sensor errors (final, recorded -> replayed)")
            for n in names:
                lines.append(
                    f"    {n:<22} {d.recorded_errors[n]: .5g} -> {d.replayed_errors[n]: .5g}"
                )
        if self.out:
            lines.append(f"  wrote         {self.out} ({self.messages_written} messages)")
        return "\n".join(lines)


class _Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, label: str) -> None:
        self.label = label
        self._last = 0.0
        self._total = 0
        self._started = time.monotonic()

    def __call__(self, done: int, total: int) -> None:
        self._total = total
        now = time.monotonic()
        if now - self._last < 0.1 and done < total:
            return
        self._last = now
        frac = done / total if total else 1.0
        width = 30
        bar = "#" * int(width * frac) + "." * (width - int(width * frac))
        rate = done / max(now - self._started, 1e-9) / 1e6
        sys.stderr.write(
            f"\r{self.label} [{bar}] {100 * frac:5.1f}% {done / 1e6:.1f}/{total / 1e6:.1f} MB "
            f"({rate:.1f} MB/s)"
        )
        sys.stderr.flush()

    def finish(self, completed: bool) -> None:
        """End the line; a completed pass is shown at 100 % (the file's last bytes are its
        footer and magic, not messages)."""
        if completed:
            self._last = 0.0
            self(self._total, self._total)
        sys.stderr.write("\n")
        sys.stderr.flush()


def replay_log(
    log_path: str | os.PathLike[str],
    *,
    config_path: str | None = None,
    out: str | os.PathLike[str] | None = None,
    progress: bool = False,
    continued: Sequence[str | os.PathLike[str]] = (),
    reader_process: bool | None = None,
) -> ReplayResult:
    """Replay ``log_path`` (and ``continued``: the files a rotation continued it in, in
    order); see the module docstring. ``reader_process``: read the log in a second
    process (None: where one can be forked; see :func:`replay_ticks`). Raises
    :class:`AuditError` for a user mistake."""
    opened = time.perf_counter()  # the replay's time includes opening the files
    log = McapLog.open(log_path, full_pass=False)
    more = [McapLog.open(p, full_pass=False) for p in continued]
    recorded = recorded_config(log)
    for other_log in more:
        md = other_log.posd_metadata()
        if md.get("wall_at_start_ns") != log.posd_metadata().get("wall_at_start_ns"):
            raise AuditError(
                f"{other_log.path}: not from the same run as {log.path} (another start time)"
            )
    logs = [log, *more]
    if config_path is None:
        config = recorded
        source = "recorded (the log's posd metadata)"
    else:
        config = load_replay_config(config_path)
        source = str(config_path)
    out_path: Path | None = None
    if out is not None:
        out_path = Path(out)
    elif config_path is not None:
        out_path = default_out(log.path)
    if out_path is not None and any(out_path.resolve() == x.path.resolve() for x in logs):
        raise OutputError(f"--out {out_path}: is an input log (not overwritten)")
    wall = wall_clock(log)
    geometry = vehicle_geometry(config, recorded)
    code_label = "code" if any(t.startswith("/raw/code/") for t in log.topics()) else "adc"
    recorded_start = _first_pose(log, "/estimate/start", wall)
    same_start = config.start == recorded.start
    first_truth = _first_pose(log, "/truth/pose", wall) if config.start.from_truth else None
    pf = config.prefilter
    used_start: list[Pose2D] = []

    def make_pipeline(first_t_ns: int) -> Pipeline:
        start = config.start
        pose = Pose2D(first_t_ns, start.x_m, start.y_m, start.theta_rad)
        if recorded_start is not None and same_start:
            pose = recorded_start  # exactly the pose the daemon started from
        elif first_truth is not None:
            pose = Pose2D(first_t_ns, first_truth.x_m, first_truth.y_m, first_truth.theta_rad)
        used_start.append(pose)
        return Pipeline(
            channels=_channels(recorded),
            code_label=code_label,
            geometry=geometry,
            start=pose,
            fusion_doc=config.fusion,
            prefilter=pf.settings(),
            wall=wall,
            period_ns=recorded.daq.period_ns,
            stale_after_ns=config.daq.stale_after_ns,
            has_truth=False,  # no truth in the raw topics: /truth/pose is copied through
            has_can=False,
            baselines=config.daq.baselines,
            # no output file: only /estimate/state (compared) and /diagnostics are built
            # and the baselines are not stepped; the estimates are the same either way
            records=RECORDS_ALL if out_path is not None else RECORDS_STATE,
        )

    writer = None
    if out_path is not None:
        writer = _ReplayWriter(out_path, log, config, source)
    bar = _Progress(f"replay {log.path.name}") if progress else None
    # copied into the replayed log only: not read without one
    passthrough = tuple(t for t in PASS_THROUGH if t in log.topics() and writer is not None)
    extra = (STATE_TOPIC, DIAGNOSTICS, *passthrough)
    reopenings = _Reopenings(wall.offset_ns)
    replayed_last: dict[str, Any] | None = None
    ticks = 0
    first_tick = 0
    first_t = last_t = None
    completed = False
    # the recorded states stay with the tick source, which compares them; without an
    # output file, a reader process also runs the pipeline's sensor stage
    tick_source = _tick_source(
        logs,
        extra,
        bar,
        reader_process,
        compare_topic=STATE_TOPIC,
        sensor_stage=make_pipeline if writer is None else None,
    )
    thaw = _freeze_heap()
    try:
        compare = tick_source.compare
        for index, t_ns, records in _stepped(tick_source, make_pipeline, reopenings, writer):
            ticks += 1
            if ticks == 1:
                first_t, first_tick = t_ns, index
                if writer is not None:
                    start = used_start[0]
                    wall_t = start.t_ns + wall.offset_ns
                    records.append(
                        (
                            "/estimate/start",
                            wall_t,
                            m.pose_in_frame(wall_t, "odom", start.x_m, start.y_m, start.theta_rad),
                        )
                    )
            last_t = t_ns
            states = [msg for topic, _log_time, msg in records if topic == STATE_TOPIC]
            if states:
                replayed_last = states[-1]
            compare(states)
            if writer is not None:
                writer.write_all(records)
        compared = tick_source.finish()
        completed = True
    finally:
        tick_source.close()
        thaw()
        if bar is not None:
            bar.finish(completed)
        if writer is not None:
            writer.close()
    wall_seconds = time.perf_counter() - opened
    dev = compared.deviation
    if dev.ticks_compared:
        dev.rms_position_m = math.sqrt(compared.sum_sq_position / dev.ticks_compared)
        dev.rms_heading_rad = math.sqrt(compared.sum_sq_heading / dev.ticks_compared)
    if compared.recorded_last is not None and replayed_last is not None:
        old = decode(compared.recorded_last)
        dev.recorded_end = (old["x_m"], old["y_m"], old["theta_rad"])
        dev.replayed_end = (replayed_last["x_m"], replayed_last["y_m"], replayed_last["theta_rad"])
        dev.end_point_m = math.hypot(
            replayed_last["x_m"] - old["x_m"], replayed_last["y_m"] - old["y_m"]
        )
        dev.recorded_errors = dict(old["sensor_errors"])
        dev.replayed_errors = dict(replayed_last["sensor_errors"])
    span = 0.0 if first_t is None or last_t is None else (last_t - first_t) / 1e9
    span += recorded.daq.period_ns / 1e9 if ticks else 0.0
    assert log.report is not None
    return ReplayResult(
        log=str(log.path) + (f" (+ {len(more)} continued files)" if more else ""),
        config_source=source,
        recorded_config=config_path is None,
        ticks=ticks,
        log_seconds=span,
        wall_seconds=wall_seconds,
        speedup=span / wall_seconds if wall_seconds > 0 else math.inf,
        deviation=dev,
        out=None if writer is None else str(writer.path),
        file_complete=all(x.report is not None and x.report.complete for x in logs),
        continuation=(
            "/estimate/start" in log.topics() and recorded_start is None and first_tick > 0
        ),
        messages_written=0 if writer is None else writer.messages,
    )


def _stepped(
    source: _InlineTicks | _ProcessTicks,
    make_pipeline: Callable[[int], Pipeline],
    reopenings: _Reopenings,
    writer: _ReplayWriter | None,
) -> Iterator[tuple[int, int, list[tuple[str, int, Any]]]]:
    """``(tick index, tick time ns, the pipeline's records)`` per replayed tick: the
    estimate stage on the frames of a reader process that runs the sensor stage, else
    the whole pipeline on the ticks (the recorded diagnostics, and the pass-through
    topics, copied to ``writer``). The pipeline is made on the first tick."""
    pipeline: Pipeline | None = None
    if source.runs_sensor_stage:
        for index, frame in source.frames():
            if pipeline is None:
                pipeline = make_pipeline(frame.t_ns)
            yield index, frame.t_ns, pipeline.process_frame(index, frame)
        return
    for tick, snapshot, other in source.ticks():
        for topic, log_time, payload in other:
            if topic == DIAGNOSTICS:
                diag = decode(payload)
                reopenings.note(log_time, diag)
                if writer is not None and diag.get("name", "") not in PIPELINE_DIAGNOSTICS:
                    writer.write(topic, log_time, payload)
            elif writer is not None:
                writer.write(topic, log_time, payload)
        if pipeline is None:
            pipeline = make_pipeline(snapshot.t_ns)
        if reopenings.due(snapshot.t_ns):
            pipeline.reset_counters()
        yield tick.index, snapshot.t_ns, pipeline.process(tick, snapshot)


def _freeze_heap() -> Callable[[], None]:
    """Move the objects alive now (modules, config, the pipeline's constants) out of the
    cyclic collector's way for the replay's loop, which allocates a few dozen containers
    per tick and so triggers a collection every few ticks; each would otherwise traverse
    the whole heap's young and old generations again (callgrind: about 4 % of an
    in-process replay's instructions). Returns the undo, which thaws them again; a no-op
    pair when the caller froze the heap itself (its freeze is left alone)."""
    import gc

    if gc.get_freeze_count():
        return lambda: None
    gc.freeze()
    return gc.unfreeze


def _tick_of(payload: bytes) -> int:
    """The ``tick`` field of a posd JSON message without decoding the rest: the digits
    between ``"tick":`` and the next ``,`` (posd's encoders write it as an integer
    followed by more fields); the whole message is decoded when they are not exactly
    an integer's digits."""
    at = payload.find(b'"tick":')
    if at >= 0:
        at += 7
        end = payload.find(b",", at)
        digits = payload[at:end]
        if end > at and (digits.isdigit() or (digits[:1] == b"-" and digits[1:].isdigit())):
            return int(digits)
    return int(decode(payload)["tick"])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _first_pose(log: McapLog, topic: str, wall: WallClock) -> Pose2D | None:
    """The first pose on a ``foxglove.PoseInFrame`` topic (heading recovered exactly from
    its quaternion), stamped on the monotonic clock; None if the topic has none."""
    if topic not in log.topics():
        return None
    for _topic, log_time, _pt, payload in log.messages([topic]):
        pose = decode(payload)["pose"]
        q = pose["orientation"]
        theta = yaw_from_planar_quaternion(q["z"], q["w"])
        return Pose2D(
            wall.to_monotonic_ns(log_time), pose["position"]["x"], pose["position"]["y"], theta
        )
    return None
