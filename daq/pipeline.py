"""One tick of the daemon: HAL snapshot -> prefilters -> SensorFrame -> fusion and
baselines -> MCAP records.

:class:`Pipeline` is synchronous and clock-free, so the realtime daemon
(:mod:`services.daemon`) and the offline mode (:func:`run_offline`: a backend driven from
recorded or generated timestamps as fast as it can go) run exactly the same code.
:func:`services.audit.replay.recorded_snapshots` rebuilds the HAL snapshots of a recorded
log from its ``/raw/*`` topics, so a log can be pushed through the pipeline again.

Records are ``(topic, log_time_ns, message dict)``; ``log_time`` is the acquisition time
mapped to wall time (:class:`hal.clock.WallClock`), message ``t_ns`` fields stay monotonic.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from time import perf_counter_ns
from typing import Any

from daq import messages as m
from daq.estimators import Estimators, StepResult, covariance_lists
from daq.mcap_writer import Encoder, Record
from daq.prefilters import ButterworthPrefilter
from daq.sampler import ReplayTicker, Tick
from fusion.types import Pose2D, SensorFrame, VehicleGeometry
from hal.clock import WallClock
from hal.types import ChannelKind, Reason, Role, Sample, Snapshot

NON_FAULT_EVENTS = frozenset({"zero_velocity"})
"""change-detection causes that are states of the robot, not sensor faults"""

NAV_FRAME = "odom"
BODY_FRAME = "base_link"

RECORDS_ALL = "all"
"""Pipeline(records=...): every topic of a tick (the daemon, ``posd replay --out``)"""
RECORDS_STATE = "state"
"""Pipeline(records=...): only ``/estimate/state`` and ``/diagnostics`` (``posd replay``
comparing estimates without writing a file; the baselines are not stepped); the
estimates, the stats and the diagnostics are exactly those of RECORDS_ALL"""

_UNITS = {
    Role.YAW_RATE: "rad/s",
    Role.ACCEL_X: "m/s^2",
    Role.ACCEL_Y: "m/s^2",
    Role.STEERING: "rad",
}


@dataclass(frozen=True, slots=True)
class ChannelInfo:
    """What the pipeline needs to know about one configured channel."""

    name: str
    role: Role
    kind: ChannelKind


@dataclass(frozen=True, slots=True)
class PrefilterSettings:
    enabled: bool = True
    gyro_order: int = 2
    gyro_cutoff_hz: float = 30.0
    accel_order: int = 4
    accel_cutoff_hz: float = 30.0
    steering_order: int = 2
    steering_cutoff_hz: float = 30.0


@dataclass
class PipelineStats:
    ticks: int = 0
    fused: int = 0
    fusion_errors: int = 0
    sensor_faults: int = 0
    """fault episodes: a channel going from valid to invalid"""
    invalid_samples: int = 0
    change_events: int = 0
    fault_events: int = 0
    """change events that indicate a fault (not e.g. zero_velocity)"""
    distance_m: float = 0.0
    """path length of the fused estimate's motion, m: |speed| x dt of every fused tick,
    the speed being the filter's compensated wheel speed (what the vehicle moved). Not
    the sum of the pose's steps, which adds every position correction of the filter
    (on the comma2k19 drive 1182 m for 1001 m travelled)."""
    truth_distance_m: float = 0.0
    """path length of the truth (its position steps from tick to tick), m: a truth has
    no corrections to add"""
    diagnostics: int = 0
    last_pose: Pose2D | None = None
    last_truth: tuple[float, float, float] | None = None
    pose_at_last_truth: Pose2D | None = None
    """the fused pose at the tick of ``last_truth`` (a truth file may end before the data)"""
    last_speed_mps: float = 0.0
    sensor_errors: dict[str, float] = field(default_factory=dict)

    @property
    def end_point_error_m(self) -> float | None:
        """Distance from the fused position to the truth at the last tick with both, m."""
        pose, truth = self.pose_at_last_truth, self.last_truth
        if pose is None or truth is None:
            return None
        return math.hypot(pose.x_m - truth[0], pose.y_m - truth[1])

    @property
    def faults_detected(self) -> int:
        return self.sensor_faults + self.fault_events + self.fusion_errors


@dataclass(frozen=True, slots=True)
class TickTiming:
    """Sampler-side figures for ``/daq/timing`` (the pipeline adds its own)."""

    late_total: int = 0
    missed_total: int = 0
    overruns_total: int = 0
    hal_read_ns: int = 0
    queue_depth: int = 0
    dropped_total: int = 0
    live_lag_reports: int = 0
    """services.live.LiveStats.lag_reports: the live view's slow-client reports so far"""


_TOPIC_SCHEMAS = (  # (topic or prefix + "*", schema name); first match wins
    ("/raw/counter/*", m.RAW_COUNTER),
    ("/raw/adc/*", m.RAW_CODE),
    ("/raw/code/*", m.RAW_CODE),
    ("/raw/can", m.CAN_FRAME),
    ("/sensor/*", m.SENSOR),
    ("/estimate/pose", m.POSE_IN_FRAME),
    ("/estimate/start", m.POSE_IN_FRAME),
    ("/truth/pose", m.POSE_IN_FRAME),
    ("/tf", m.FRAME_TRANSFORM),
    ("/estimate/state", m.ESTIMATE_STATE),
    ("/fusion/status/*", m.FUSION_STATUS),
    ("/diagnostics", m.LOG),
    ("/daq/timing", m.DAQ_TIMING),
)


def encoder_for_topic(topic: str) -> Encoder | None:
    """The encoder of any topic posd writes, by name (the writer registers channels that
    appear at run time, e.g. a new ``/fusion/status/<source>``, through this)."""
    if topic.startswith("/baseline/") and topic.endswith("/pose"):
        return m.encoder_for(m.POSE_IN_FRAME)
    for pattern, schema in _TOPIC_SCHEMAS:
        if topic == pattern or (pattern[-1] == "*" and topic.startswith(pattern[:-1])):
            return m.encoder_for(schema)
    return None


def raw_topic(channel: ChannelInfo, code_label: str) -> str:
    if channel.kind is ChannelKind.COUNTER:
        return f"/raw/counter/{channel.name}"
    return f"/raw/{code_label}/{channel.name}"


def is_raw_sample_topic(topic: str) -> bool:
    """A ``/raw/*`` topic of samples (:func:`raw_topic`; ``/raw/can`` holds bus frames)."""
    return topic.startswith("/raw/") and topic != "/raw/can"


class Pipeline:
    """Per-tick processing, from a snapshot to records.

    channels: the backend's configured channels.
    code_label: 'adc' or 'code' (``/raw/<code_label>/<name>``).
    geometry, start, fusion_doc: for the estimators.
    wall: monotonic -> wall mapping used for MCAP log_time.
    period_ns: nominal tick period (dt of the first tick).
    stale_after_ns: a sample older than this at its tick is invalid ('stale'); None: off.
    has_truth: write ``/truth/pose``.
    on_diagnostic: also called with (level, text) for each ``/diagnostics`` record.
    records: RECORDS_ALL (every topic) or RECORDS_STATE (only ``/estimate/state`` and
        ``/diagnostics``: what a replay that writes no file compares; left out are
        building the other records and stepping the baselines, which feed only their
        ``/baseline/*/pose`` records, nothing the filter, its stats or diagnostics use).
    """

    def __init__(
        self,
        *,
        channels: Iterable[ChannelInfo],
        code_label: str,
        geometry: VehicleGeometry,
        start: Pose2D,
        fusion_doc: dict[str, Any],
        prefilter: PrefilterSettings,
        wall: WallClock,
        period_ns: int,
        stale_after_ns: int | None = None,
        has_truth: bool = False,
        has_can: bool = False,
        baselines: bool = True,
        on_diagnostic: Callable[[int, str], None] | None = None,
        records: str = RECORDS_ALL,
    ) -> None:
        if records not in (RECORDS_ALL, RECORDS_STATE):
            raise ValueError(
                f"Pipeline records must be {RECORDS_ALL!r} or {RECORDS_STATE!r}, got {records!r}"
            )
        self.records = records
        self._all_records = records == RECORDS_ALL
        self.channels = {c.role: c for c in channels}
        self.code_label = code_label
        self.geometry = geometry
        self.wall_offset_ns = wall.offset_ns
        self.period_ns = period_ns
        self.stale_after_ns = stale_after_ns
        self.has_truth = has_truth
        self.has_can = has_can
        self.on_diagnostic = on_diagnostic
        # the baselines feed only their /baseline/<name>/pose records: RECORDS_STATE
        # leaves them out (the filter, its stats and diagnostics do not depend on them)
        self.estimators = Estimators(
            geometry, fusion_doc, start, baselines=baselines and self._all_records
        )
        self.stats = PipelineStats()
        rate = 1e9 / period_ns
        self.prefilters: dict[Role, ButterworthPrefilter] = {}
        if prefilter.enabled:
            self.prefilters[Role.YAW_RATE] = ButterworthPrefilter(
                prefilter.gyro_order, prefilter.gyro_cutoff_hz, rate
            )
            for role in (Role.ACCEL_X, Role.ACCEL_Y):
                self.prefilters[role] = ButterworthPrefilter(
                    prefilter.accel_order, prefilter.accel_cutoff_hz, rate
                )
            if Role.STEERING in self.channels:
                self.prefilters[Role.STEERING] = ButterworthPrefilter(
                    prefilter.steering_order, prefilter.steering_cutoff_hz, rate
                )
        self._baseline_topics = {
            name: f"/baseline/{name}/pose" for name in self.estimators.baselines
        }
        self._prev_t_ns: int | None = None
        self._period_s = period_ns / 1e9
        self._slots: dict[Role, _RoleSlot] = {}
        for role in self.channels:
            self._slot(role)
        self._left_is_speed = self._is_speed(Role.LEFT_WHEEL)
        self._right_is_speed = self._is_speed(Role.RIGHT_WHEEL)
        self._status_topics: dict[str, str] = {}
        self._held_speed: dict[Role, tuple[float, int]] = {}
        """bus wheel speeds: (m/s, sample t_ns) of the last valid sample, per wheel"""
        self._speed_distance: dict[Role, float] = {}
        self._filtered: dict[Role, float] = {}
        self._open_events: dict[tuple[str, str, int], Any] = {}
        self._prev_truth: tuple[float, float] | None = None
        self._first_fused_tick: int | None = None
        self._pending_diagnostics: list[Record] = []

    # -- state -----------------------------------------------------------------------

    @property
    def first_fused_tick(self) -> int | None:
        return self._first_fused_tick

    def reset_counters(self) -> None:
        """Forget the counters' last cumulative travel (after a backend reopen the new
        device's counts start afresh; the first tick after it contributes no travel)."""
        for slot in self._slots.values():
            slot.travel = None

    def _is_speed(self, role: Role) -> bool:
        """A wheel configured as a bus speed (a code channel), not a counter."""
        channel = self.channels.get(role)
        return channel is not None and channel.kind is ChannelKind.CODE

    # -- diagnostics -----------------------------------------------------------------

    def diagnostic(
        self, t_ns: int, level: int, text: str, name: str = "posd", *, echo: bool = True
    ) -> Record:
        """A ``/diagnostics`` record (also passed to ``on_diagnostic`` when ``echo``)."""
        self.stats.diagnostics += 1
        if echo and self.on_diagnostic is not None:
            self.on_diagnostic(level, text)
        wall = t_ns + self.wall_offset_ns
        return ("/diagnostics", wall, m.log_record(wall, level, text, name))

    def queue_diagnostic(self, t_ns: int, level: int, text: str, name: str = "posd") -> None:
        """A diagnostic from outside the tick (writer errors, HAL errors; the caller has
        logged it already): written with the next tick's records."""
        self._pending_diagnostics.append(self.diagnostic(t_ns, level, text, name, echo=False))

    # -- the tick --------------------------------------------------------------------

    def process(
        self, tick: Tick, snapshot: Snapshot | None, timing: TickTiming = TickTiming()
    ) -> list[Record]:
        """Records for one tick. ``snapshot`` None: the read failed (no sensor data this
        tick; the timing record and diagnostics are still written)."""
        started = perf_counter_ns()
        records: list[Record] = self._pending_diagnostics
        self._pending_diagnostics = []
        off = self.wall_offset_ns
        t_ns = snapshot.t_ns if snapshot is not None else tick.deadline_ns
        self.stats.ticks += 1
        if tick.missed_slots:
            first, last = tick.missed_slots[0], tick.missed_slots[-1]
            span = f"slot {first}" if first == last else f"slots {first}..{last}"
            records.append(
                self.diagnostic(
                    t_ns,
                    m.LOG_WARNING,
                    f"sampler overrun: missed {len(tick.missed_slots)} {span} "
                    f"(woke {tick.stall_ns / 1e6:.1f} ms after the first missed deadline)",
                    "posd.sampler",
                )
            )
        if snapshot is not None:
            self._process_snapshot(tick, snapshot, t_ns, t_ns + off, records)
        if self._all_records:
            process_ns = perf_counter_ns() - started
            message = timing_message(tick, timing, process_ns)
            records.append(("/daq/timing", tick.wake_ns + off, message))
        return records

    def _slot(self, role: Role) -> _RoleSlot:
        """The per-role constants and state (made on first sight of an unconfigured role)."""
        slot = self._slots.get(role)
        if slot is None:
            channel = self.channels.get(role)
            slot = _RoleSlot(
                role,
                None if channel is None else raw_topic(channel, self.code_label),
                self.prefilters.get(role),
            )
            self._slots[role] = slot
        return slot

    def process_frame(self, index: int, frame: SensorFrame) -> list[Record]:
        """The estimate stage of :meth:`process` alone, for tick ``index``: ``frame``
        (from the sensor stage run in bulk, :mod:`daq.bulk`) through the estimators into
        the estimate records, with any diagnostics queued since the last tick. No truth,
        no ``/daq/timing``."""
        records: list[Record] = self._pending_diagnostics
        self._pending_diagnostics = []
        self.stats.ticks += 1
        self._estimate_stage(index, frame, frame.t_ns + self.wall_offset_ns, records)
        return records

    def _process_snapshot(
        self, tick: Tick, snapshot: Snapshot, t_ns: int, wall_t: int, records: list[Record]
    ) -> None:
        frame = self._sensor_stage(tick.index, snapshot, t_ns, wall_t, records)
        self._estimate_stage(tick.index, frame, wall_t, records)
        truth = snapshot.truth
        if truth is not None and self.has_truth:
            tx, ty = truth.x_m, truth.y_m
            if self._all_records:
                records.append(
                    (
                        "/truth/pose",
                        wall_t,
                        m.pose_in_frame(wall_t, NAV_FRAME, tx, ty, truth.theta_rad),
                    )
                )
            stats = self.stats
            if self._prev_truth is not None:
                stats.truth_distance_m += math.hypot(
                    tx - self._prev_truth[0], ty - self._prev_truth[1]
                )
            self._prev_truth = (tx, ty)
            stats.last_truth = (tx, ty, truth.theta_rad)
            stats.pose_at_last_truth = stats.last_pose

    def _sensor_stage(
        self, index: int, snapshot: Snapshot, t_ns: int, wall_t: int, records: list[Record]
    ) -> SensorFrame:
        # The hot path (100 Hz, and every tick of a replay): locals, no per-sample calls
        # on the common path, finiteness as ``v - v == 0.0`` (False for NaN and inf).
        append = records.append
        full = self._all_records
        off = self.wall_offset_ns
        prev_t = self._prev_t_ns
        dt_s = self._period_s if prev_t is None else (t_ns - prev_t) / 1e9
        if dt_s <= 0.0:
            dt_s = self._period_s
        self._prev_t_ns = t_ns
        values: dict[Role, float] = {}
        valid: dict[Role, bool] = {}
        stale_after = self.stale_after_ns
        slots = self._slots
        for role, sample in snapshot.samples.items():
            slot = slots.get(role) or self._slot(role)
            v = sample.value
            if type(v) is not float:
                v = math.nan if v is None else float(v)
            finite = v - v == 0.0
            sample_t = sample.t_ns
            if not sample.valid:
                ok = False
                reason = sample.reason
                detail = sample.detail
            elif stale_after is not None and t_ns - sample_t > stale_after:
                ok = False
                reason = _STALE
                detail = f"{(t_ns - sample_t) / 1e6:.1f} ms old at its tick (daemon stale limit)"
            else:
                ok = True
                reason = _OK
                detail = ""
            counter = sample.kind is _COUNTER
            if full and slot.raw_topic is not None:
                raw_msg: m.RawCounterMessage | m.RawCodeMessage
                if counter:
                    raw_msg = {
                        "t_ns": sample_t,
                        "tick": index,
                        "channel": sample.channel,
                        "role": slot.name,
                        "raw": sample.raw,
                        "count": sample.count,
                        "travel_m": v if finite else None,
                        "valid": sample.valid,
                        "reason": sample.reason._value_,
                        "detail": sample.detail,
                    }
                else:
                    raw_msg = {
                        "t_ns": sample_t,
                        "tick": index,
                        "channel": sample.channel,
                        "role": slot.name,
                        "raw": sample.raw,
                        "value": v if finite else None,
                        "age_ns": t_ns - sample_t,
                        "valid": sample.valid,
                        "reason": sample.reason._value_,
                        "detail": sample.detail,
                    }
                append((slot.raw_topic, sample_t + off, raw_msg))
            # fault episodes
            if not ok:
                self.stats.invalid_samples += 1
            if reason is not slot.reason:
                append(self._episode(slot, sample, reason, ok, detail, t_ns))
            # physical value before the prefilter
            if slot.wheel:
                if counter:
                    prev = slot.travel
                    if ok and finite:
                        slot.travel = v
                        value = 0.0 if prev is None else v - prev
                    else:
                        value = _NAN
                    unit = "m"
                else:  # a wheel speed from a bus
                    value = v if ok else _NAN
                    unit = "m/s"
                    self._speed_distance[role] = self._held_speed_distance(
                        role, sample, ok, t_ns, dt_s
                    )
                filtered = value
            else:
                value = v
                unit = slot.unit
                if ok and finite:
                    pf = slot.prefilter
                    filtered = pf.step(v) if pf is not None else v
                    self._filtered[role] = filtered
                else:
                    filtered = _NAN
            filtered_finite = filtered - filtered == 0.0
            ok = ok and filtered_finite
            values[role] = filtered
            valid[role] = ok
            if full:
                sensor_msg: m.SensorMessage = {
                    "t_ns": t_ns,
                    "tick": index,
                    "role": slot.name,
                    "unit": unit,
                    "value": value if value - value == 0.0 else None,
                    "filtered": filtered if filtered_finite else None,
                    "valid": ok,
                    "reason": reason._value_ if reason is not _OK or ok else "not_finite",
                }
                append((slot.sensor_topic, wall_t, sensor_msg))
        return self._frame(t_ns, dt_s, values, valid)

    def _estimate_stage(
        self, index: int, frame: SensorFrame, wall_t: int, records: list[Record]
    ) -> None:
        result = self.estimators.step(frame)
        self._estimate_records(index, frame.t_ns, frame.dt_s, wall_t, result, records)

    def _episode(
        self, slot: _RoleSlot, sample: Sample, reason: Reason, ok: bool, detail: str, t_ns: int
    ) -> Record:
        """A channel's reason changed: the ``/diagnostics`` record of the episode."""
        previous = slot.reason
        slot.reason = reason
        if not ok and previous is _OK:
            self.stats.sensor_faults += 1
        if ok:
            text = f"{slot.name} ({sample.channel}) recovered"
            level = m.LOG_INFO
        else:
            text = f"{slot.name} ({sample.channel}) invalid: {reason.value}"
            text += f": {detail}" if detail else ""
            level = m.LOG_WARNING
        return self.diagnostic(t_ns, level, text, "posd.sensor")

    def _held_speed_distance(
        self, role: Role, sample: Sample, ok: bool, t_ns: int, dt_s: float
    ) -> float:
        """Distance (m) over the tick (t_ns - dt, t_ns] of a bus wheel speed held from
        frame to frame, as the sender means it: the previous frame's speed until this
        sample's own time, this one's after it. Exact when at most one new frame arrived
        in the tick (an 83 Hz bus on a 100 Hz tick); speed x dt when there is no earlier
        valid sample. (The latest speed x dt alone skips or repeats frames whenever the
        two rates beat: on the comma2k19 drive that walk costs ~0.8 deg of wheel heading
        in a minute.)"""
        previous = self._held_speed.get(role)
        if not ok or not math.isfinite(sample.value):
            self._held_speed.pop(role, None)
            return math.nan
        self._held_speed[role] = (sample.value, sample.t_ns)
        begin = t_ns - round(dt_s * 1e9)
        if previous is None or sample.t_ns == previous[1] or not begin < sample.t_ns <= t_ns:
            return sample.value * dt_s
        return (previous[0] * (sample.t_ns - begin) + sample.value * (t_ns - sample.t_ns)) / 1e9

    def _frame(
        self, t_ns: int, dt_s: float, values: dict[Role, float], valid: dict[Role, bool]
    ) -> SensorFrame:
        # wheel increments: a counter's travel difference, or a bus speed's held
        # integral over the tick (_held_speed_distance) when the speed is finite
        d_left = values.get(_LEFT, _NAN)
        if self._left_is_speed:
            d_left = self._speed_distance.get(_LEFT, _NAN) if d_left - d_left == 0.0 else _NAN
        d_right = values.get(_RIGHT, _NAN)
        if self._right_is_speed:
            d_right = self._speed_distance.get(_RIGHT, _NAN) if d_right - d_right == 0.0 else _NAN
        wheels_valid = (
            valid.get(_LEFT, False)
            and valid.get(_RIGHT, False)
            and d_left - d_left == 0.0
            and d_right - d_right == 0.0
        )
        gyro_valid = valid.get(_YAW, False)
        accel_valid = valid.get(_ACCEL_X, False) and valid.get(_ACCEL_Y, False)
        # a channel that is not valid this tick holds its last filtered value
        last = self._filtered
        yaw = values.get(_YAW, _NAN)
        if not (gyro_valid and yaw - yaw == 0.0):
            yaw = last.get(_YAW, 0.0)
        ax = values.get(_ACCEL_X, _NAN)
        if not (accel_valid and ax - ax == 0.0):
            ax = last.get(_ACCEL_X, 0.0)
        ay = values.get(_ACCEL_Y, _NAN)
        if not (accel_valid and ay - ay == 0.0):
            ay = last.get(_ACCEL_Y, 0.0)
        return SensorFrame(
            t_ns=t_ns,
            dt_s=dt_s,
            d_left_m=d_left if wheels_valid else 0.0,
            d_right_m=d_right if wheels_valid else 0.0,
            yaw_rate_rps=yaw,
            accel_x_mps2=ax,
            accel_y_mps2=ay,
            wheels_valid=wheels_valid,
            gyro_valid=gyro_valid,
            accel_valid=accel_valid,
        )

    def _estimate_records(
        self,
        index: int,
        t_ns: int,
        dt_s: float,
        wall_t: int,
        result: StepResult,
        records: list[Record],
    ) -> None:
        append = records.append
        full = self._all_records
        stats = self.stats
        if full:
            for name, bpose in result.baselines.items():
                append(
                    (
                        self._baseline_topics[name],
                        wall_t,
                        m.pose_in_frame(wall_t, NAV_FRAME, bpose.x_m, bpose.y_m, bpose.theta_rad),
                    )
                )
        out = result.output
        if out is None:
            stats.fusion_errors += 1
            append(
                self.diagnostic(
                    t_ns, m.LOG_ERROR, f"fusion step failed: {result.error}", "posd.fusion"
                )
            )
            return
        stats.fused += 1
        if self._first_fused_tick is None:
            self._first_fused_tick = index
        pose = out.pose
        stats.last_pose = pose
        speed = out.speed_mps
        # the estimate's motion over the tick (its compensated wheel travel), not the
        # step of the pose, which holds the filter's position corrections too
        step = abs(speed) * dt_s
        if math.isfinite(step):
            stats.distance_m += step
        stats.last_speed_mps = speed
        names, estimates = out.error_names, out.error_estimates
        if math.isfinite(sum(estimates)):  # every estimate finite: one check, the usual tick
            errors = dict(zip(names, map(float, estimates), strict=False))
            stats.sensor_errors = errors.copy()
        else:  # the message has 0.0 for a non-finite one, the stats leave it out
            errors = dict(zip(names, map(m.finite, estimates), strict=False))
            stats.sensor_errors = {
                name: float(value)
                for name, value in zip(names, estimates, strict=False)
                if math.isfinite(value)
            }
        x, y, theta = m.finite(pose.x_m), m.finite(pose.y_m), m.finite(pose.theta_rad)
        if full:
            append(("/estimate/pose", wall_t, m.pose_in_frame(wall_t, NAV_FRAME, x, y, theta)))
            append(("/tf", wall_t, m.frame_transform(wall_t, NAV_FRAME, BODY_FRAME, x, y, theta)))
        pose_covariance, diagonal = covariance_lists(out)
        state: m.StateMessage = {
            "t_ns": t_ns,
            "tick": index,
            "x_m": x,
            "y_m": y,
            "theta_rad": theta,
            "speed_mps": m.finite(speed),
            "yaw_rate_rps": m.finite(out.yaw_rate_rps),
            "sensor_errors": errors,
            "covariance_diagonal": dict(zip(out.state_names, diagonal, strict=False)),
            "distance_m": stats.distance_m,
            "pose_covariance": pose_covariance,
            "at_rest": bool(out.at_rest),
        }
        append(("/estimate/state", wall_t, state))
        for status in out.statuses:
            source = status.source
            topic = self._status_topics.get(source)
            if topic is None:
                topic = self._status_topics[source] = f"/fusion/status/{source}"
            if full:
                message: m.FusionStatusMessage = {
                    "t_ns": status.t_ns,
                    "tick": index,
                    "source": source,
                    "observation": m.finite_list(status.observation),
                    "innovation": m.finite_list(status.innovation),
                    "innovation_variance": m.finite_list(status.innovation_variance),
                    "nis": m.finite_or_none(status.nis),
                    "test_ratio": m.finite_or_none(status.test_ratio),
                    "rejected": bool(status.rejected),
                    "fused": bool(status.fused),
                }
                append((topic, status.t_ns + self.wall_offset_ns, message))
        if out.events:
            self._event_records(out.events, t_ns, append)

    def _event_records(self, events: Iterable[Any], t_ns: int, append: Any) -> None:
        stats = self.stats
        for event in events:
            key = (event.cause, event.source, event.start_ns)
            known = self._open_events.get(key)
            if known is None:
                stats.change_events += 1
                if event.cause not in NON_FAULT_EVENTS:
                    stats.fault_events += 1
                self._open_events[key] = event
                append(
                    self.diagnostic(
                        t_ns,
                        m.LOG_INFO if event.cause in NON_FAULT_EVENTS else m.LOG_WARNING,
                        f"change detected: {event.cause} on {event.source}"
                        + (f": {event.detail}" if event.detail else ""),
                        "posd.fusion",
                    )
                )
            if event.end_ns is not None and key in self._open_events:
                del self._open_events[key]
                append(
                    self.diagnostic(
                        t_ns,
                        m.LOG_INFO,
                        f"change ended: {event.cause} on {event.source} after "
                        f"{(event.end_ns - event.start_ns) / 1e9:.2f} s",
                        "posd.fusion",
                    )
                )


class _RoleSlot:
    """One role's constants (names, topics, unit, prefilter) and per-channel state."""

    __slots__ = (
        "name",
        "prefilter",
        "raw_topic",
        "reason",
        "sensor_topic",
        "travel",
        "unit",
        "wheel",
    )

    def __init__(
        self, role: Role, raw_topic: str | None, prefilter: ButterworthPrefilter | None
    ) -> None:
        self.name: str = role.value
        self.raw_topic = raw_topic
        self.sensor_topic = f"/sensor/{role.value}"
        self.unit = _UNITS.get(role, "")
        self.wheel = role in (Role.LEFT_WHEEL, Role.RIGHT_WHEEL)
        self.prefilter = prefilter
        self.reason: Reason = Reason.OK
        """the channel's reason at the last tick (a change is a fault episode)"""
        self.travel: float | None = None
        """counters: the last valid cumulative travel, m"""


_NAN = math.nan
_OK = Reason.OK
_STALE = Reason.STALE
_COUNTER = ChannelKind.COUNTER
_LEFT, _RIGHT, _YAW = Role.LEFT_WHEEL, Role.RIGHT_WHEEL, Role.YAW_RATE
_ACCEL_X, _ACCEL_Y = Role.ACCEL_X, Role.ACCEL_Y


def timing_message(tick: Tick, timing: TickTiming, process_ns: int) -> m.TimingMessage:
    """The ``/daq/timing`` message of a tick (``process_ns``: the pipeline's own time on
    it, 0 when no pipeline ran)."""
    return {
        "tick": tick.index,
        "deadline_ns": tick.deadline_ns,
        "wake_ns": tick.wake_ns,
        "lateness_ns": tick.lateness_ns,
        "late": tick.late,
        "missed_slots": list(tick.missed_slots),
        "late_total": timing.late_total,
        "missed_total": timing.missed_total,
        "overruns_total": timing.overruns_total,
        "hal_read_ns": timing.hal_read_ns,
        "process_ns": process_ns,
        "queue_depth": timing.queue_depth,
        "dropped_total": timing.dropped_total,
        "live_lag_reports": timing.live_lag_reports,
    }


# -- offline mode -------------------------------------------------------------------


@dataclass
class OfflineResult:
    ticks: int
    missed: int
    records: int
    seconds: float
    """wall-clock time the run took, s"""
    stats: PipelineStats


def run_offline(
    pipeline: Pipeline,
    ticks_and_snapshots: Iterable[tuple[Tick, Snapshot | None]],
    sink: Callable[[list[Record]], Any],
) -> OfflineResult:
    """Drive the pipeline from recorded (or generated) ticks as fast as it can go; each
    tick's records go to ``sink`` (e.g. :meth:`daq.mcap_writer.McapLogWriter.write_many`)."""
    started = time.perf_counter()
    ticks = records = missed = 0
    for tick, snapshot in ticks_and_snapshots:
        missed += len(tick.missed_slots)
        batch = pipeline.process(tick, snapshot, TickTiming(missed_total=missed))
        sink(batch)
        ticks += 1
        records += len(batch)
    return OfflineResult(ticks, missed, records, time.perf_counter() - started, pipeline.stats)


def backend_ticks(
    backend: Any, times_ns: Iterable[int], period_ns: int
) -> Iterator[tuple[Tick, Snapshot]]:
    """Ticks at ``times_ns`` (monotonic) with ``backend.read_all(t)`` for each: a backend
    (virtual robot, a replayed bus) run offline, without sleeping."""
    ticker = ReplayTicker(times_ns, period_ns)
    while True:
        try:
            tick = ticker.next_tick_sync()
        except StopIteration:
            return
        yield tick, backend.read_all(tick.deadline_ns)
