"""``posd inspect``: what a log holds and what happened during the run.

One pass over the file (:mod:`services.audit.mcap_read`): per topic the message count,
rate, median interval and gaps (an interval above 1.5x the topic's median); the time span;
from ``/daq/timing`` the missed ticks and the lateness percentiles; from ``/diagnostics``
the change-detection and fault events with their times; from ``/estimate/state`` the
distance travelled and the final sensor-error estimates with their 1-sigma (the filter's
residual variance); from ``/truth/pose`` (virtual backend) the true distance and the
end-point error. A file without a footer (the daemon was killed) is read up to its last
complete record and reported as not closed.

Times in the report are seconds from the first message (``t_s``) and UTC wall time.
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from daq import messages as m
from services.audit.mcap_read import McapLog, decode

_DECODED = frozenset({"/daq/timing", "/diagnostics", "/estimate/state", "/truth/pose"})
"""the posd topics inspect decodes (when their messages are JSON); others are counted"""
GAP_FACTOR = 1.5
"""an interval longer than this many median intervals is a gap"""
MAX_LISTED = 50
"""events (per kind) and missed-tick indices listed in full (the counts stay complete)"""

_SIGMA_ALIASES = {"track_correction_m": "track_width_residual_m"}
_UNIT_SUFFIXES = ("_rps", "_mps2", "_mps", "_rad", "_m")


def sigma_key(error_name: str, covariance_names: list[str] | dict[str, float]) -> str | None:
    """The covariance-diagonal entry (the error state's residual) of a sensor-error
    estimate, e.g. ``gyro_bias_rps`` -> ``gyro_bias_residual_rps``."""
    names = set(covariance_names)
    suffix = next((s for s in _UNIT_SUFFIXES if error_name.endswith(s)), "")
    base = error_name[: len(error_name) - len(suffix)]
    alias = _SIGMA_ALIASES.get(error_name)
    candidates = (alias, f"{base}_residual{suffix}", f"{base}_residual", f"{error_name}_residual")
    return next((c for c in candidates if c in names), None)


@dataclass
class TopicStats:
    topic: str
    schema: str
    count: int = 0
    first_s: float = 0.0
    last_s: float = 0.0
    rate_hz: float = 0.0
    median_interval_ms: float = 0.0
    max_gap_ms: float = 0.0
    max_gap_at_s: float = 0.0
    gaps: int = 0
    """intervals longer than GAP_FACTOR x the median interval"""
    schema_encoding: str = ""
    message_encoding: str = ""


@dataclass
class TimingStats:
    ticks: int = 0
    first_tick: int | None = None
    last_tick: int | None = None
    missed: int = 0
    missed_slots: list[int] = field(default_factory=list)
    late: int = 0
    lateness_p50_ms: float = 0.0
    lateness_p90_ms: float = 0.0
    lateness_p99_ms: float = 0.0
    lateness_max_ms: float = 0.0
    overruns_total: int = 0
    dropped_total: int = 0
    queue_depth_max: int = 0
    process_p50_us: float = 0.0
    process_p99_us: float = 0.0


@dataclass
class Event:
    t_s: float
    utc: str
    level: str
    kind: str
    """change (a change detected), change_end, fault (a warning or error), info"""
    source: str
    message: str


@dataclass
class InspectReport:
    path: str
    file_bytes: int
    closed: bool
    """the file has its footer (the daemon finished it)"""
    summary_section: bool
    read_error: str
    bytes_recovered: int
    messages: int
    chunks: int
    software: str = ""
    host: str = ""
    backend: str = ""
    config_source: str = ""
    start_utc: str = ""
    end_utc: str = ""
    duration_s: float = 0.0
    topics: list[TopicStats] = field(default_factory=list)
    timing: TimingStats = field(default_factory=TimingStats)
    events: list[Event] = field(default_factory=list)
    event_counts: dict[str, int] = field(default_factory=dict)
    estimate_ticks: int = 0
    distance_m: float | None = None
    truth_distance_m: float | None = None
    final_pose: dict[str, float] | None = None
    final_truth: dict[str, float] | None = None
    end_point_error_m: float | None = None
    sensor_errors: dict[str, float] = field(default_factory=dict)
    sensor_error_sigmas: dict[str, float] = field(default_factory=dict)
    library: str = ""
    """the writer named in the MCAP header (any MCAP is inspected, not only posd's)"""
    profile: str = ""
    damage: list[str] = field(default_factory=list)
    """what is wrong with the file (skipped chunks, garbage, unusable payloads), with byte
    offsets (services.audit.mcap_read.ReadReport.damage)"""
    messages_lost: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def text(self) -> str:
        lines = [f"posd inspect {self.path}"]
        size = f"{self.file_bytes / 1e6:.2f} MB"
        if self.closed:
            summary = "summary section and indexes" if self.summary_section else "no summary"
            lines.append(f"  file          {size}, closed cleanly ({summary})")
        else:
            pct = 100.0 * self.bytes_recovered / self.file_bytes if self.file_bytes else 0.0
            lines.append(
                f"  file          {size}, NOT CLOSED (no footer: the writer was killed or "
                f"crashed); recovered {self.messages} messages in {self.chunks} chunks, "
                f"{self.bytes_recovered} of {self.file_bytes} bytes ({pct:.1f} %)"
                + (f"; stopped at: {self.read_error}" if self.read_error else "")
            )
        if self.software:
            lines.append(
                f"  recorded by   {self.software} on {self.host or '?'}, backend "
                f"{self.backend or '?'}, config {self.config_source or '?'}"
            )
        else:
            lines.append(
                f"  written by    {self.library or '?'} (profile {self.profile or 'none'}): "
                "not a posd log, inspected generically"
            )
        for what in self.damage:
            lines.append(f"  DAMAGED       {what}")
        if self.messages_lost:
            lines.append(f"  lost          {self.messages_lost} messages in skipped chunks")
        lines.append(
            f"  time span     {self.duration_s:.3f} s, {self.start_utc or '?'} .. "
            f"{self.end_utc or '?'} (UTC)"
        )
        lines.append(f"  topics        {len(self.topics)}, {self.messages} messages")
        lines.append(
            f"    {'topic':<46} {'count':>7} {'rate Hz':>8} {'median ms':>9} {'max gap ms':>10}"
            f" {'gaps':>5}  schema (encoding)"
        )
        for t in self.topics:
            gap = f"{t.max_gap_ms:10.1f}" if t.count > 1 else f"{'-':>10}"
            lines.append(
                f"    {t.topic:<46} {t.count:>7} {t.rate_hz:>8.2f} {t.median_interval_ms:>9.2f} "
                f"{gap} {t.gaps:>5}  {t.schema or '-'} ({t.schema_encoding or 'none'}, "
                f"{t.message_encoding or '?'})"
                + (f", gap at {t.max_gap_at_s:.2f} s" if t.gaps else "")
            )
        tm = self.timing
        if tm.ticks:
            lines.append(
                f"  ticks         {tm.ticks} (slots {tm.first_tick}..{tm.last_tick}), missed "
                f"{tm.missed}"
                + (f" (slots {_short(tm.missed_slots)})" if tm.missed else "")
                + f", late {tm.late}, overruns {tm.overruns_total}, dropped messages "
                f"{tm.dropped_total}, max queue depth {tm.queue_depth_max}"
            )
            lines.append(
                f"  lateness      p50 {tm.lateness_p50_ms:.3f} ms, p90 {tm.lateness_p90_ms:.3f} "
                f"ms, p99 {tm.lateness_p99_ms:.3f} ms, max {tm.lateness_max_ms:.3f} ms "
                f"(pipeline p50 {tm.process_p50_us:.0f} us, p99 {tm.process_p99_us:.0f} us)"
            )
        else:
            lines.append("  ticks         no /daq/timing messages")
        counts = ", ".join(f"{k} {v}" for k, v in sorted(self.event_counts.items())) or "none"
        lines.append(f"  events        {counts}")
        for e in self.events:
            lines.append(f"    {e.t_s:9.3f} s  {e.level:<7} {e.kind:<10} {e.message}")
        if self.distance_m is not None:
            true = "" if self.truth_distance_m is None else f", {self.truth_distance_m:.3f} m true"
            lines.append(f"  distance      {self.distance_m:.3f} m estimated{true}")
        if self.final_pose is not None:
            p = self.final_pose
            lines.append(
                f"  final pose    x {p['x_m']:.3f} m, y {p['y_m']:.3f} m, heading "
                f"{p['theta_rad']:.4f} rad ({self.estimate_ticks} estimates)"
            )
        if self.end_point_error_m is not None:
            lines.append(
                f"  end point     {self.end_point_error_m:.3f} m from the last /truth/pose "
                "(a simulator's truth, or a [truth] file's)"
            )
        if self.sensor_errors:
            lines.append("  sensor errors (final estimate, 1-sigma of its residual)")
            for name, value in self.sensor_errors.items():
                sigma = self.sensor_error_sigmas.get(name)
                s = f" +/- {sigma:.3g}" if sigma is not None else ""
                lines.append(f"    {name:<22} {value: .6g}{s}")
        elif self.estimate_ticks == 0:
            lines.append("  estimates     no /estimate/state messages")
        return "\n".join(lines)


def _short(values: list[int]) -> str:
    shown = ", ".join(map(str, values[:10]))
    return shown + (", ..." if len(values) > 10 else "")


def _utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).isoformat(timespec="milliseconds")


_LEVELS = dict(
    zip(
        (m.LOG_DEBUG, m.LOG_INFO, m.LOG_WARNING, m.LOG_ERROR, m.LOG_FATAL),
        ("debug", "info", "warning", "error", "fatal"),
        strict=True,
    )
)


def classify(level: int, text: str) -> str:
    if text.startswith("change detected"):
        return "change"
    if text.startswith("change ended"):
        return "change_end"
    if level >= m.LOG_WARNING:
        return "fault"
    return "info"


def inspect_log(path: str | os.PathLike[str]) -> InspectReport:
    log = McapLog.open(path, full_pass=False)
    times: dict[str, list[int]] = {}
    lateness: list[int] = []
    process: list[int] = []
    timing = TimingStats()
    events: list[tuple[int, int, str, str]] = []
    state: dict[str, Any] = {}
    truth: list[tuple[float, float, float]] = []  # the first and the last pose
    truth_distance = 0.0
    decoded: dict[str, bool] = {}  # topic -> decoded here (a posd topic of JSON messages)
    for topic, log_time, _pub, payload in log.messages():
        lst = times.get(topic)
        if lst is None:
            lst = times[topic] = []
            decoded[topic] = topic in _DECODED and log.is_json(topic)
        lst.append(log_time)
        if not decoded[topic]:
            continue
        try:
            msg = decode(payload)
            if topic == "/daq/timing":
                tick, late_ns = msg["tick"], int(msg["lateness_ns"])
                slots = list(msg.get("missed_slots") or [])
                lateness.append(late_ns)
                process.append(int(msg.get("process_ns", 0)))
                if timing.first_tick is None:
                    timing.first_tick = tick
                timing.ticks += 1
                timing.last_tick = tick
                timing.missed += len(slots)
                timing.missed_slots.extend(slots[: max(MAX_LISTED - len(timing.missed_slots), 0)])
                timing.late += bool(msg.get("late"))
                timing.overruns_total = max(timing.overruns_total, msg.get("overruns_total", 0))
                timing.dropped_total = max(timing.dropped_total, msg.get("dropped_total", 0))
                timing.queue_depth_max = max(timing.queue_depth_max, msg.get("queue_depth", 0))
            elif topic == "/diagnostics":
                text = str(msg["message"])
                events.append((log_time, int(msg.get("level", 0)), str(msg.get("name", "")), text))
            elif topic == "/estimate/state":
                pose = {k: float(msg[k]) for k in ("x_m", "y_m", "theta_rad")}
                state = {"msg": msg, "pose": pose, "ticks": state.get("ticks", 0) + 1}
            else:  # /truth/pose
                pos, q = msg["pose"]["position"], msg["pose"]["orientation"]
                x, y = float(pos["x"]), float(pos["y"])
                if truth:
                    truth_distance += math.hypot(x - truth[-1][0], y - truth[-1][1])
                truth[1:] = [(x, y, 2.0 * math.atan2(q["z"], q["w"]))]
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            log.bad_message(topic, exc)
    rep = log.report
    md = log.metadata.get("posd", {})
    head = log.header
    out = InspectReport(
        path=str(log.path),
        file_bytes=rep.file_size,
        closed=rep.complete,
        summary_section=rep.has_statistics,
        read_error=rep.error,
        bytes_recovered=rep.file_size if rep.complete else rep.bytes_recovered,
        messages=sum(len(v) for v in times.values()),
        chunks=rep.chunks,
        software=(f"{md.get('software', '')} {md.get('version', '')}".strip()),
        host=md.get("host", ""),
        backend=md.get("backend", ""),
        config_source=md.get("config_source", ""),
        library=head.library if head else "",
        profile=head.profile if head else "",
        damage=rep.damage,  # the same list: a bad payload found below still shows
        messages_lost=rep.messages_lost,
    )
    starts = [v[0] for v in times.values()]
    t0 = min(starts, default=0)
    if starts:
        t1 = max(v[-1] for v in times.values())
        out.start_utc, out.end_utc, out.duration_s = _utc(t0), _utc(t1), (t1 - t0) / 1e9
    for topic in log.topics():
        out.topics.append(_topic_stats(log, topic, times.get(topic, []), t0))
    if lateness:
        lat = np.percentile(lateness, [50, 90, 99, 100]) / 1e6  # linear between ranks
        pro = np.percentile(process, [50, 99]) / 1e3
        timing.lateness_p50_ms, timing.lateness_p90_ms, timing.lateness_p99_ms = lat[:3].tolist()
        timing.lateness_max_ms = max(lateness) / 1e6
        timing.process_p50_us, timing.process_p99_us = pro.tolist()
    out.timing = timing
    for log_time, level, name, text in events:
        kind = classify(level, text)
        out.event_counts[kind] = out.event_counts.get(kind, 0) + 1
        if out.event_counts[kind] <= MAX_LISTED:  # counts complete, list capped per kind
            level_name = _LEVELS.get(level, str(level))
            out.events.append(
                Event((log_time - t0) / 1e9, _utc(log_time), level_name, kind, name, text)
            )
    if state:
        _final_state(out, log, state)
    if truth:
        out.truth_distance_m = truth_distance
        out.final_truth = dict(zip(("x_m", "y_m", "theta_rad"), truth[-1], strict=True))
        if out.final_pose is not None:
            out.end_point_error_m = math.hypot(
                out.final_pose["x_m"] - truth[-1][0], out.final_pose["y_m"] - truth[-1][1]
            )
    return out


def _topic_stats(log: McapLog, topic: str, ts: list[int], t0: int) -> TopicStats:
    channel = log.channel(topic)
    schema = log.schemas.get(channel.schema_id)
    st = TopicStats(
        topic,
        schema.name if schema else "",
        count=len(ts),
        schema_encoding=schema.encoding if schema else "",
        message_encoding=channel.message_encoding,
    )
    if ts:
        st.first_s, st.last_s = (ts[0] - t0) / 1e9, (ts[-1] - t0) / 1e9
    if len(ts) > 1:
        ts = sorted(ts)
        intervals = [b - a for a, b in itertools.pairwise(ts)]
        span = ts[-1] - ts[0]
        st.rate_hz = (len(ts) - 1) / (span / 1e9) if span > 0 else 0.0
        med = sorted(intervals)[len(intervals) // 2]
        st.median_interval_ms = med / 1e6
        worst = max(range(len(intervals)), key=intervals.__getitem__)
        st.max_gap_ms = intervals[worst] / 1e6
        st.max_gap_at_s = (ts[worst] - t0) / 1e9
        if med > 0:
            st.gaps = sum(1 for iv in intervals if iv > GAP_FACTOR * med)
    return st


def _final_state(out: InspectReport, log: McapLog, state: dict[str, Any]) -> None:
    """The last /estimate/state: distance, pose, sensor errors and their 1-sigma."""
    msg = state["msg"]
    out.estimate_ticks = state["ticks"]
    out.final_pose = state["pose"]
    try:
        out.distance_m = msg.get("distance_m")
        out.sensor_errors = {k: float(v) for k, v in dict(msg.get("sensor_errors", {})).items()}
        cov = dict(msg.get("covariance_diagonal", {}))
        for name in out.sensor_errors:
            key = sigma_key(name, cov)
            if key is not None:
                out.sensor_error_sigmas[name] = math.sqrt(max(float(cov[key]), 0.0))
    except (ValueError, TypeError) as exc:
        log.bad_message("/estimate/state", exc)
