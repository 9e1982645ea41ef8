"""``posd replay``: the prefilters and the filter run again from a log's raw topics.

Each recorded tick is rebuilt from ``/raw/counter/*`` and ``/raw/adc|code/*`` alone
(:func:`raw_ticks`, the one reader of the raw topics) and pushed through the pipeline
:func:`services.assembly.build_pipeline` builds, the daemon's, from the recorded config
(the ``posd`` metadata record) or from ``--config FILE``:

- channels and tick rate: always the recorded ones (the raw topics fix them);
- prefilter, fusion, ``[start]``, ``[vehicle]``, ``daq.stale_after_ms``,
  ``daq.baselines``: from the replay config;
- the start pose: the recorded ``/estimate/start`` (the pose the daemon started its
  estimators from) when the replay's ``[start]`` table is the recorded one; otherwise
  ``[start]``, with ``from_truth`` the first ``/truth/pose`` (headings recovered exactly
  from the quaternions);
- a ``backend reopened`` diagnostic resets the counters' last travel, as the daemon did.

One process. Without an output file the sensor stage runs a block of ticks at a time
(:class:`daq.bulk.BulkSensorStage`: numpy per channel, ``sosfilt`` for the prefilters)
and the estimate stage tick by tick (:meth:`Pipeline.process_frame`; the baselines, which
feed only ``/baseline/*/pose``, are not stepped); with one (``--out``), every tick goes
through :meth:`Pipeline.process`, which builds every record the daemon writes.

``--live`` (:class:`LiveOptions`) serves the replay as the daemon serves a run: the
daemon's :class:`services.live.LiveServer` (Foxglove WebSocket), the log's topics with
their MCAP schemas, every record of every tick (as with ``--out``: the pass-through
topics too) encoded once for the file and the view, each tick published when its time
comes at ``--speed`` times real time.

What is compared: the replayed ``/estimate/state`` of every tick with the recorded one
of the same ``tick``. Bit-identical means the replayed message's bytes
(:func:`daq.messages.encode`, the codec the daemon writes with) equal the recorded
payload; or, for a log another encoder wrote, that the recorded payload decoded
(``orjson``) and encoded again gives those bytes, or else that both decode to the same
keys with the same values of the same types, every float with the same bits
(:func:`same_values`: ``-0.0`` is not ``0.0``, ``1`` is not ``1.0``). Otherwise the
position and heading deviation enter the max and RMS.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

from orjson import loads

from daq import messages as m
from daq.bulk import BulkSensorStage, TickBlock
from daq.pipeline import (
    RECORDS_ALL,
    RECORDS_STATE,
    Pipeline,
    encoder_for_topic,
    is_raw_sample_topic,
)
from daq.sampler import Tick
from fusion.types import Pose2D, VehicleGeometry
from hal.clock import WallClock
from hal.types import ChannelKind, Reason, Role, Sample, Snapshot
from services.assembly import build_pipeline, start_pose, vehicle_geometry
from services.audit.errors import AuditError, OutputError
from services.audit.mcap_read import McapLog, ProgressFn
from services.progress import ProgressBar

STATE_TOPIC = "/estimate/state"
START_TOPIC = "/estimate/start"
PASS_THROUGH = ("/truth/pose", "/raw/can")
"""topics copied verbatim into the replayed log (not produced by the pipeline)"""
DIAGNOSTICS = "/diagnostics"
PIPELINE_DIAGNOSTICS = frozenset({"posd.sensor", "posd.fusion"})
"""/diagnostics sources the replayed pipeline writes anew; the others (daemon, HAL, bus,
sampler, MCAP writer) are copied from the recorded log"""
BLOCK_TICKS = 256
"""ticks per block of the bulk sensor stage (memory stays bounded on any log length)"""


# -- config -------------------------------------------------------------------------------


def recorded_config(log: McapLog) -> Any:
    """The effective config the daemon recorded (``posd`` metadata ``config_json``)."""
    from pydantic import ValidationError

    from services.config import PosdConfig, format_errors

    text = log.posd_metadata().get("config_json")
    if not text:
        raise AuditError(f"{log.path}: the posd metadata record has no config_json")
    try:
        return PosdConfig.model_validate(_upgraded(loads(text), log.path))
    except ValueError as exc:
        if isinstance(exc, ValidationError):
            detail = format_errors(exc, source="recorded config").splitlines()[0]
        else:
            detail = str(exc)
        raise AuditError(f"{log.path}: the recorded config does not validate: {detail}") from None


def _upgraded(doc: Any, path: Path) -> Any:
    """A config recorded by an older posd, in today's shape. The track's tolerance moved
    from ``[fusion] track_sigma_fraction`` to ``[vehicle]`` (it is geometry); a log
    recorded before keeps its value there, or, without a ``[vehicle]`` table (the virtual
    robot's nominal geometry), must have the nominal geometry's 0.01, the only value posd
    ever shipped."""
    fusion = doc.get("fusion") if isinstance(doc, dict) else None
    if not isinstance(fusion, dict) or "track_sigma_fraction" not in fusion:
        return doc
    value = fusion.pop("track_sigma_fraction")
    vehicle = doc.get("vehicle")
    if isinstance(vehicle, dict):
        vehicle.setdefault("track_sigma_fraction", value)
    elif value != 0.01:
        raise AuditError(
            f"{path}: the recorded config has fusion.track_sigma_fraction = {value!r} and no "
            "[vehicle] table to carry it (today a [vehicle] setting): replay it with --config"
        )
    return doc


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


def replay_geometry(config: Any, recorded: Any) -> VehicleGeometry:
    """``[vehicle]`` of the replay config, else of the recorded one, else the recorded
    backend's nominal geometry (as the daemon's)."""
    from hal.errors import HalError
    from hal.registry import create_backend

    try:  # validates the options, opens nothing
        backend = None if config.vehicle or recorded.vehicle else create_backend(recorded.hal)
    except HalError as exc:
        why = f"cannot get the vehicle geometry of the recorded backend: {exc}"
        raise AuditError(why) from None
    geometry = vehicle_geometry((config, recorded), backend)
    if geometry is None:
        raise AuditError(
            f"no [vehicle] table in the config and backend {recorded.hal.backend!r} has no "
            "nominal geometry"
        )
    return geometry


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


def _first_pose(log: McapLog, topic: str, wall: WallClock) -> Pose2D | None:
    """The first pose on a ``foxglove.PoseInFrame`` topic (heading recovered exactly from
    its quaternion), stamped on the monotonic clock; None if the topic has none."""
    if topic not in log.topics():
        return None
    for _topic, log_time, _pt, payload in log.messages([topic]):
        try:
            pose = loads(payload)["pose"]
            q, p = pose["orientation"], pose["position"]
            theta = yaw_from_planar_quaternion(q["z"], q["w"])
            return Pose2D(wall.to_monotonic_ns(log_time), p["x"], p["y"], theta)
        except (ValueError, KeyError, TypeError) as exc:
            raise _bad_payload(log, topic, exc) from None
    return None


def _bad_payload(log: McapLog, topic: str, exc: BaseException) -> AuditError:
    """The one-line error for a payload on ``topic`` that is not what posd writes."""
    if isinstance(exc, KeyError):
        why = f"no field {exc}"
    elif type(exc).__name__ == "JSONDecodeError":
        why = f"not JSON ({exc})"
    else:
        why = f"{type(exc).__name__}: {exc}"
    where = f"{log.path}: byte {log.at}: a message on {topic}"
    return AuditError(f"{where} is not one posd writes: {why}")


# -- the raw topics: the one reader -------------------------------------------------------


@dataclass(slots=True)
class RawTick:
    """One recorded tick: its index and time (monotonic ns: the last sample's time plus
    its age at the tick), its raw samples ``(topic, decoded message)`` in file order, and
    the messages of the extra topics seen since the previous tick
    ``(topic, log_time, payload)``."""

    index: int
    t_ns: int
    samples: list[tuple[str, dict[str, Any]]]
    other: list[tuple[str, int, bytes]]


def raw_ticks(
    logs: McapLog | Sequence[McapLog],
    extra_topics: Sequence[str] = (),
    *,
    progress: ProgressFn | None = None,
) -> Iterator[RawTick]:
    """Every recorded tick of ``logs`` (the rotated files of one run, in order, read as
    one) from its raw topics; a file cut short by a crash is read up to its last whole
    record. Raises :class:`AuditError` for a log without raw samples or with a raw
    payload posd does not write."""
    logs = [logs] if isinstance(logs, McapLog) else list(logs)
    for one in logs:
        if not any(map(is_raw_sample_topic, one.topics())):
            raise AuditError(f"{one.path}: no /raw/* topics to replay from")
    tick: RawTick | None = None
    other: list[tuple[str, int, bytes]] = []
    total = sum(_size(one) for one in logs)
    done = 0
    for one in logs:
        # per topic: an extra topic (None), a counter (True) or a code (False)
        kinds: dict[str, bool | None] = {
            t: t.startswith("/raw/counter/") for t in one.topics() if is_raw_sample_topic(t)
        }
        kinds.update(dict.fromkeys(extra_topics))

        def step(n: int, _total: int, base: int = done) -> None:
            assert progress is not None
            progress(base + n, total)

        for batch in one.message_batches(kinds, progress=None if progress is None else step):
            for topic, log_time, _publish_time, payload in batch:
                counter = kinds[topic]
                if counter is None:
                    other.append((topic, log_time, payload))
                    continue
                try:
                    msg = loads(payload)
                    index = msg["tick"]
                    t_ns = msg["t_ns"] if counter else msg["t_ns"] + msg.get("age_ns", 0)
                except (ValueError, KeyError, TypeError) as exc:
                    raise _bad_payload(one, topic, exc) from None
                if tick is None or index != tick.index:
                    if tick is not None:  # the messages since its samples are its own
                        tick.other += other
                        yield tick
                        other = []
                    tick = RawTick(index, t_ns, [], other)
                    other = []
                tick.t_ns = t_ns
                tick.samples.append((topic, msg))
        done += _size(one)
    if tick is None:
        raise AuditError(
            f"{logs[0].path}: the /raw/* topics hold no samples (the backend delivered no data): "
            "nothing to replay"
        )
    tick.other += other
    yield tick


def _size(log: McapLog) -> int:
    try:
        return log.path.stat().st_size
    except OSError:
        return 0


def tick_and_snapshot(tick: RawTick) -> tuple[Tick, Snapshot]:
    """The :class:`~daq.sampler.Tick` and HAL :class:`~hal.types.Snapshot` the daemon
    processed at a recorded tick (raises ValueError, KeyError or TypeError for a sample
    that is not one posd writes)."""
    samples: dict[Role, Sample] = {}
    for topic, msg in tick.samples:
        counter = topic.startswith("/raw/counter/")
        value = msg["travel_m"] if counter else msg["value"]
        role = Role(msg["role"])
        samples[role] = Sample(
            channel=msg["channel"],
            role=role,
            kind=ChannelKind.COUNTER if counter else ChannelKind.CODE,
            raw=msg["raw"],
            value=math.nan if value is None else float(value),
            t_ns=msg["t_ns"],
            valid=msg["valid"],
            reason=Reason(msg["reason"]),
            count=msg.get("count") if counter else None,
            detail=msg.get("detail", ""),
        )
    faults = tuple(s for s in samples.values() if not s.valid)
    t = tick.t_ns
    return Tick(tick.index, t, t, 0, 0, (), False), Snapshot(t, samples, None, 0, faults)


def recorded_snapshots(path: str | Path) -> Iterator[tuple[Tick, Snapshot]]:
    """``(Tick, Snapshot)`` per recorded tick of the log at ``path``, from its raw topics
    (to push a log through a :class:`~daq.pipeline.Pipeline` again)."""
    for tick in raw_ticks(McapLog.open(path, full_pass=False)):
        yield tick_and_snapshot(tick)


# -- stepping -----------------------------------------------------------------------------


class _Replay:
    """The replay's loop: the recorded ticks through the pipeline (made at the first
    tick), the recorded states kept for the comparison, the recorded diagnostics noted
    (and, with ``writer``, the replayed log and/or the live view, copied there with the
    pass-through topics).

    A recorded ``backend reopened`` diagnostic (``posd.hal``): the daemon forgot the
    counters' last travel when the device came back, so the replay resets them at the
    first tick at or after its (wall) time."""

    def __init__(self, log: McapLog, make: Any, wall: WallClock, writer: _Outputs | None) -> None:
        self.log = log
        self.make = make
        self.writer = writer
        self.offset_ns = wall.offset_ns
        self.reopened: list[int] = []
        self.comparison = _StateComparison(log)
        self.pipeline: Pipeline | None = None

    def _recorded(self, tick: RawTick) -> bool:
        """The tick's other messages taken in; whether the counters reset before it."""
        writer = self.writer
        for topic, log_time, payload in tick.other:
            if topic == STATE_TOPIC:
                self.comparison.recorded(payload)
            elif topic == DIAGNOSTICS:
                try:
                    diag = loads(payload)
                    name, text = diag.get("name", ""), diag.get("message", "")
                    if name == "posd.hal" and "reopened" in text:
                        self.reopened.append(log_time)
                except (ValueError, AttributeError, TypeError) as exc:
                    raise _bad_payload(self.log, topic, exc) from None
                if writer is not None and name not in PIPELINE_DIAGNOSTICS:
                    writer.write(topic, log_time, payload)
            elif writer is not None:
                writer.write(topic, log_time, payload)
        times, limit, due = self.reopened, tick.t_ns + self.offset_ns, 0
        while due < len(times) and times[due] <= limit:
            due += 1
        del times[:due]
        return due > 0

    def steps(self, ticks: Iterator[RawTick]) -> Iterator[tuple[int, int, list[Any]]]:
        """``(tick index, tick time ns, the pipeline's records)`` per replayed tick."""
        if self.writer is None:
            while block := list(islice(ticks, BLOCK_TICKS)):
                yield from self._block(block)
            return
        for tick in ticks:
            reset = self._recorded(tick)
            if self.pipeline is None:
                self.pipeline = self.make(tick.t_ns)
            if reset:
                self.pipeline.reset_counters()
            try:
                snapshot = tick_and_snapshot(tick)
            except (ValueError, KeyError, TypeError) as exc:
                raise _bad_payload(self.log, "/raw/*", exc) from None
            yield tick.index, tick.t_ns, self.pipeline.process(*snapshot)

    def _block(self, ticks: list[RawTick]) -> Iterator[tuple[int, int, list[Any]]]:
        block = TickBlock()
        for k, tick in enumerate(ticks):
            block.reset.append(self._recorded(tick))
            block.t_ns.append(tick.t_ns)
            for topic, msg in tick.samples:
                try:
                    block.add(k, topic.startswith("/raw/counter/"), msg)
                except (ValueError, KeyError, TypeError) as exc:
                    raise _bad_payload(self.log, topic, exc) from None
        if self.pipeline is None:
            self.pipeline = self.make(block.t_ns[0])
            self._bulk = BulkSensorStage(self.pipeline)
        try:
            frames = self._bulk.frames(block)
        except (ValueError, TypeError, OverflowError) as exc:
            raise _bad_payload(self.log, "/raw/*", exc) from None
        process_frame = self.pipeline.process_frame
        for tick, frame in zip(ticks, frames, strict=True):
            yield tick.index, tick.t_ns, process_frame(tick.index, frame)


# -- the comparison -----------------------------------------------------------------------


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


def _tick_of(payload: bytes) -> Any:
    """The ``tick`` field of a posd JSON message: the digits after ``"tick":`` up to the
    next ``,`` (how posd writes it), else from the decoded message."""
    at = payload.find(b'"tick":') + 7
    digits = payload[at : payload.find(b",", at)]
    return int(digits) if at > 6 and digits.isdigit() else loads(payload)["tick"]


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class _StateComparison:
    """The replayed ``/estimate/state`` of each tick against the recorded one (see the
    module docstring)."""

    def __init__(self, log: McapLog) -> None:
        self.log = log
        self.dev = Deviation()
        self.sum_sq_pos = self.sum_sq_head = 0.0
        self._recorded: dict[int, bytes] = {}
        self.recorded_last: bytes | None = None
        self.replayed_last: bytes | None = None

    def recorded(self, payload: bytes) -> None:
        try:
            self._recorded[_tick_of(payload)] = payload
        except (ValueError, KeyError, TypeError) as exc:
            raise _bad_payload(self.log, STATE_TOPIC, exc) from None
        self.recorded_last = payload

    def replayed(self, tick: int, message: Any) -> bytes:
        """Compare tick ``tick``'s replayed state; returns its bytes."""
        mine = self.replayed_last = m.encode(message)
        rec = self._recorded.pop(tick, None)
        dev = self.dev
        if rec is None:
            dev.only_replayed += 1
            return mine
        dev.ticks_compared += 1
        if mine == rec:
            dev.bit_identical += 1
            return mine
        new = loads(mine)
        try:
            old = loads(rec)  # a log of another encoder: its values written anew, or else
            if m.encode(old) == mine or same_values(old, new):  # each value compared
                dev.bit_identical += 1
                return mine
            err = math.hypot(new["x_m"] - old["x_m"], new["y_m"] - old["y_m"])
            head = abs(_wrap(new["theta_rad"] - old["theta_rad"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise _bad_payload(self.log, STATE_TOPIC, exc) from None
        self.sum_sq_pos += err * err
        self.sum_sq_head += head * head
        if err > dev.max_position_m:
            dev.max_position_m = err
            dev.max_position_tick = tick
        dev.max_heading_rad = max(dev.max_heading_rad, head)
        return mine

    def result(self) -> Deviation:
        dev = self.dev
        # a state recorded for a tick the replay never reached (its raw topics were cut off)
        dev.only_recorded = len(self._recorded)
        if dev.ticks_compared:
            dev.rms_position_m = math.sqrt(self.sum_sq_pos / dev.ticks_compared)
            dev.rms_heading_rad = math.sqrt(self.sum_sq_head / dev.ticks_compared)
        if self.recorded_last is not None and self.replayed_last is not None:
            new = loads(self.replayed_last)
            try:
                old = loads(self.recorded_last)
                dev.recorded_end = (old["x_m"], old["y_m"], old["theta_rad"])
                dev.recorded_errors = dict(old.get("sensor_errors", {}))
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise _bad_payload(self.log, STATE_TOPIC, exc) from None
            dev.replayed_end = (new["x_m"], new["y_m"], new["theta_rad"])
            dev.replayed_errors = dict(new.get("sensor_errors", {}))
            dev.end_point_m = math.hypot(new["x_m"] - old["x_m"], new["y_m"] - old["y_m"])
        return dev


# -- output --------------------------------------------------------------------------------


class _ReplayWriter:
    """The replayed log: posd's MCAP writer (:class:`daq.mcap_writer.McapLogWriter`, the
    daemon's, zstd chunks) on exactly ``path``, one file, each tick's records as one
    batch; an I/O or encoding error ends the replay (:class:`OutputError`) at the next
    tick instead of being counted as the daemon does."""

    def __init__(self, path: Path, source: McapLog, config: Any, config_source: str) -> None:
        import json

        from daq.mcap_writer import McapLogWriter
        from services.config import effective_document, to_toml

        md = dict(source.posd_metadata())
        doc = effective_document(config)
        md["config_json"] = json.dumps(doc, sort_keys=True)
        md["config_toml"] = to_toml(doc)
        md["config_source"] = config_source
        replay_md = {"source": str(source.path), "config_source": config_source}
        replay_md["argv"] = repr(sys.argv)
        self.path = path
        if not path.parent.is_dir():  # the writer would make it: a mistyped path is an error
            raise OutputError(f"--out {path}: cannot write: no directory {path.parent}")
        self._writer = McapLogWriter(
            path.parent,
            file_name=path.name,
            metadata={"posd": md, "posd.replay": replay_md},
            encoder_for_topic=encoder_for_topic,
        )
        try:
            self._writer.open()
        except FileExistsError:
            raise OutputError(f"--out {path}: exists already (not overwritten)") from None
        except OSError as exc:
            raise OutputError(f"--out {path}: cannot write: {exc.strerror or exc}") from None
        self._tick: list[tuple[str, int, Any]] = []

    @property
    def messages(self) -> int:
        return self._writer.stats.messages_written

    def write(self, topic: str, log_time: int, data: bytes) -> None:
        self._tick.append((topic, log_time, data))

    def end_tick(self) -> None:
        batch, self._tick = self._tick, []
        self._writer.write_many(batch)
        self._check()

    def _check(self) -> None:
        stats = self._writer.stats
        if stats.write_errors or stats.encode_errors:
            raise OutputError(f"--out {self.path}: {stats.last_error}")

    def close(self) -> None:
        if self._tick:
            self.end_tick()
        self._writer.close()
        self._check()


@dataclass(frozen=True)
class LiveOptions:
    """``posd replay --live``: where to serve the replay and how fast.

    host, port: the Foxglove WebSocket server's address (``--live-host``,
        ``--live-port``; 0: any free port). Not the recorded ``[live]`` table: that one is
        the robot's, and the replay runs on whatever machine holds the log.
    speed: log seconds per wall-clock second (``--speed``; 1.0: real time). There is no
        unpaced mode: a live view at the replay's own rate (tens of times real time)
        would be over before a viewer saw it, and a client that cannot keep up loses
        messages (the SDK drops the oldest of its outbox); a large factor runs the
        replay as fast as it goes.
    wait_for_client: start the replay only once a client has subscribed to a topic
        (``--wait-for-client``), so that it sees it from the first tick.
    """

    host: str = "127.0.0.1"
    port: int = 8765
    speed: float = 1.0
    wait_for_client: bool = False
    backlog_messages: int = 1024


LIVE_LINGER_S = 1.0
"""how long a completed ``--live`` replay keeps serving before it stops, s: foxglove-sdk's
stop drops what is still queued for each client (its poller sends a Close and ends), so
the last ticks reach a subscribed client only if the SDK's sending thread ran before the
stop; on a machine under ``stress-ng --cpu 2`` that took longer than the time from the
last publish to the stop, and a client lost the last pose"""


class _LivePacer:
    """Publishes each replayed tick's records to the live view when its time comes:
    tick time ``t`` at ``wall0 + (t - t0) / speed`` (the first tick at once); a replay
    slower than that publishes as soon as each tick is done (``behind_s``: how far
    behind it fell at most)."""

    def __init__(self, live: Any, speed: float) -> None:
        self.live = live
        self.speed = speed
        self._t0: int | None = None
        self._wall0 = 0.0
        self.behind_s = 0.0

    def publish(self, t_ns: int, records: list[tuple[str, int, bytes, int]]) -> None:
        if self._t0 is None:
            self._t0, self._wall0 = t_ns, time.monotonic()
        delay = self._wall0 + (t_ns - self._t0) / 1e9 / self.speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self.behind_s = max(self.behind_s, -delay)
        self.live.publish(records)


class _Outputs:
    """Where the replayed records go: the replayed log (``--out``) and/or the live view
    (``--live``), each message encoded once for both (as the daemon's writer shares its
    encoding with its live view)."""

    def __init__(self, writer: _ReplayWriter | None, pacer: _LivePacer | None) -> None:
        self.writer = writer
        self.pacer = pacer
        self._tick: list[tuple[str, int, bytes, int]] = []

    def write(self, topic: str, log_time: int, message: Any) -> None:
        data = message if type(message) is bytes else m.encode(message)
        if self.writer is not None:
            self.writer.write(topic, log_time, data)
        if self.pacer is not None:
            self._tick.append((topic, log_time, data, log_time))

    def end_tick(self, t_ns: int) -> None:
        """The tick at ``t_ns`` (monotonic) is complete: to the file as one batch, and to
        the live view on time."""
        if self.writer is not None:
            self.writer.end_tick()
        if self.pacer is not None:
            batch, self._tick = self._tick, []
            self.pacer.publish(t_ns, batch)


def default_out(log_path: Path) -> Path:
    out, k = log_path.with_name(f"{log_path.stem}-replay.mcap"), 2
    while out.exists():
        out, k = log_path.with_name(f"{log_path.stem}-replay-{k}.mcap"), k + 1
    return out


# -- the replay ----------------------------------------------------------------------------


@dataclass
class Deviation:
    ticks_compared: int = 0
    bit_identical: int = 0
    """ticks whose replayed state holds the recorded one's values bit for bit (the same
    bytes, or the same values: :class:`_StateComparison`)"""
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
    live_url: str = ""
    """``--live``: the Foxglove WebSocket server's address ("" without it)"""
    live_speed: float = 0.0
    live_clients: int = 0
    live_messages: int = 0
    """messages handed to the SDK for at least one subscribed client"""
    live_lag_reports: int = 0
    """the SDK's "outbox full" reports (services.live: a client lost messages)"""
    live_behind_s: float = 0.0
    """how far the replay fell behind its pace at most (it was slower than --speed)"""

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
        notes = [
            (
                not self.recorded_config,
                "channels and tick rate are the recorded ones ([hal] and daq.rate_hz of the "
                "config are not used)",
            ),
            (
                self.continuation,
                "this file continues a rotated log (no /estimate/start, first tick > 0): the "
                "filter starts afresh here, so it cannot match the recording",
            ),
            (not self.file_complete, "the log was not closed (crash?): replayed what it holds"),
            (
                self.out is None and not self.live_url,
                "no output file: the baselines were not re-run (they feed only "
                "/baseline/*/pose; --out writes them)",
            ),
        ]
        lines += [f"  note          {text}" for shown, text in notes if shown]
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
        if self.live_url:
            behind = (
                f"; fell up to {self.live_behind_s:.2f} s behind that pace"
                if self.live_behind_s > 0.05
                else ""
            )
            lines.append(
                f"  live view     {self.live_url} at {self.live_speed:g}x real time{behind}: "
                f"{self.live_clients} client(s), {self.live_messages} messages served, "
                f"{self.live_lag_reports} lagging-client report(s)"
            )
        return "\n".join(lines)


def replay_log(
    log_path: str | Path,
    *,
    config_path: str | None = None,
    out: str | Path | None = None,
    progress: bool = False,
    continued: Sequence[str | Path] = (),
    live: LiveOptions | None = None,
) -> ReplayResult:
    """Replay ``log_path`` (and ``continued``: the files a rotation continued it in, in
    order); see the module docstring. With ``live``, every tick's records (all the topics
    the daemon writes, as with ``--out``) are also served on a Foxglove WebSocket server
    (:class:`services.live.LiveServer`, the daemon's) at ``live.speed`` times real time.
    Raises :class:`AuditError` for a user mistake."""
    opened = time.perf_counter()  # the replay's time includes opening the files
    log = McapLog.open(log_path, full_pass=False)
    more = [McapLog.open(p, full_pass=False) for p in continued]
    recorded = recorded_config(log)
    started = log.posd_metadata().get("wall_at_start_ns")
    for other_log in more:
        if other_log.posd_metadata().get("wall_at_start_ns") != started:
            raise AuditError(
                f"{other_log.path}: not from the same run as {log.path} (another start time)"
            )
    logs = [log, *more]
    if config_path is None:
        config, source = recorded, "recorded (the log's posd metadata)"
    else:
        config, source = load_replay_config(config_path), str(config_path)
    out_path = Path(out) if out is not None else None
    if out_path is None and config_path is not None:
        out_path = default_out(log.path)
    if out_path is not None and any(out_path.resolve() == x.path.resolve() for x in logs):
        raise OutputError(f"--out {out_path}: is an input log (not overwritten)")
    wall = wall_clock(log)
    geometry = replay_geometry(config, recorded)
    code_label = "code" if any(t.startswith("/raw/code/") for t in log.topics()) else "adc"
    recorded_start = _first_pose(log, START_TOPIC, wall)
    first_truth = _first_pose(log, "/truth/pose", wall) if config.start.from_truth else None
    used_start: list[Pose2D] = []

    def make_pipeline(first_t_ns: int) -> Pipeline:
        start = start_pose(config, first_t_ns, first_truth)
        if recorded_start is not None and config.start == recorded.start:
            start = recorded_start  # exactly the pose the daemon started from
        used_start.append(start)
        return build_pipeline(
            config,
            recorded=recorded,
            start=start,
            wall=wall,
            geometry=geometry,
            code_label=code_label,
            records=RECORDS_ALL if out_path is not None or live is not None else RECORDS_STATE,
        )

    server = None if live is None else _start_live(live, log)
    try:
        writer = None if out_path is None else _ReplayWriter(out_path, log, config, source)
    except BaseException:
        if server is not None:
            server.stop()
        raise
    pacer = None if server is None or live is None else _LivePacer(server, live.speed)
    outputs = None if writer is None and pacer is None else _Outputs(writer, pacer)
    # copied into the replayed log and the live view only: not read without them
    passthrough = tuple(t for t in PASS_THROUGH if t in log.topics() and outputs is not None)
    replay = _Replay(log, make_pipeline, wall, outputs)
    ticks = first_tick = 0
    first_t = last_t = None
    completed = False
    bar = None
    waited = 0.0
    try:
        if server is not None and live is not None and live.wait_for_client:
            waiting_line = f"posd replay: waiting for a client to subscribe on {server.url}"
            print(waiting_line, file=sys.stderr)
            waiting = time.perf_counter()
            while not server.wait_for_subscriber(0.2):  # a short wait: Ctrl-C gets through
                pass  # (the SDK's threads may take the SIGINT, which wakes no other thread)
            waited = time.perf_counter() - waiting  # not the replay's time
        bar = ProgressBar(f"replay {log.path.name}") if progress else None
        recorded_ticks = raw_ticks(logs, (STATE_TOPIC, DIAGNOSTICS, *passthrough), progress=bar)
        for index, t_ns, records in replay.steps(recorded_ticks):
            ticks += 1
            if ticks == 1:
                first_t, first_tick = t_ns, index
                if outputs is not None:
                    start = used_start[0]
                    wall_t = start.t_ns + wall.offset_ns
                    pose = m.pose_in_frame(wall_t, "odom", start.x_m, start.y_m, start.theta_rad)
                    records.append((START_TOPIC, wall_t, pose))
            last_t = t_ns
            for topic, log_time, message in records:
                if topic == STATE_TOPIC:
                    message = replay.comparison.replayed(index, message)
                if outputs is not None:
                    outputs.write(topic, log_time, message)
            if outputs is not None:
                outputs.end_tick(t_ns)
        completed = True
    finally:
        if bar is not None:
            bar.finish(completed)
        if writer is not None:
            writer.close()
        if server is not None:
            # a replay that ran to its end lets its subscribed clients take its last
            # messages before the stop drops them (LIVE_LINGER_S)
            if completed and server.stats.subscriptions > 0:
                time.sleep(LIVE_LINGER_S)
                waited += LIVE_LINGER_S  # not the replay's time either
            server.stop()
    wall_seconds = time.perf_counter() - opened - waited
    span = 0.0 if first_t is None or last_t is None else (last_t - first_t) / 1e9
    span += recorded.daq.period_ns / 1e9 if ticks else 0.0
    return ReplayResult(
        log=str(log.path) + (f" (+ {len(more)} continued files)" if more else ""),
        config_source=source,
        recorded_config=config_path is None,
        ticks=ticks,
        log_seconds=span,
        wall_seconds=wall_seconds,
        speedup=span / wall_seconds if wall_seconds > 0 else math.inf,
        deviation=replay.comparison.result(),
        out=None if writer is None else str(writer.path),
        file_complete=all(x.report is not None and x.report.complete for x in logs),
        continuation=(recorded_start is None and first_tick > 0),
        messages_written=0 if writer is None else writer.messages,
        **({} if server is None or live is None else _live_figures(server, live, pacer)),
    )


def _start_live(live: LiveOptions, log: McapLog) -> Any:
    """The daemon's live server, listening, with the log's topics advertised (a topic
    the replay adds later is advertised when it first appears)."""
    from services.live import LiveServer

    server = LiveServer(live.host, live.port, backlog_messages=live.backlog_messages)
    topics = []
    for topic in sorted(log.topics()):
        encoder = encoder_for_topic(topic)
        if encoder is not None:
            topics.append((topic, encoder))
    try:
        server.start(topics)
    except (RuntimeError, OSError) as exc:
        server.stop()
        detail = " ".join(str(exc).split()) or type(exc).__name__
        raise OutputError(f"--live: cannot listen on {live.host}:{live.port}: {detail}") from None
    print(
        f"posd replay: live view on {server.url} (Foxglove WebSocket), {live.speed:g}x real time",
        file=sys.stderr,
    )
    return server


def _live_figures(server: Any, live: LiveOptions, pacer: _LivePacer | None) -> dict[str, Any]:
    stats = server.stats
    return {
        "live_url": server.url,
        "live_speed": live.speed,
        "live_clients": stats.clients_seen,
        "live_messages": stats.messages_published,
        "live_lag_reports": stats.lag_reports,
        "live_behind_s": 0.0 if pacer is None else pacer.behind_s,
    }
