"""Diagnosis, measured (issue 18): which events posd catches, how fast, how often it cries wolf.

    python -m bench.diagnosis --json PATH [--runs N] [--seed S] [--no-real]

**Simulated part.** The virtual robot (:mod:`hal.virtual`) drives one programme
(:data:`SCENARIO`: 2 s at rest, 14 s of motion in which the alarm statistics learn what
is normal, then the test part: a right turn, a straight, a stop and a slow turn; 35.5 s),
with its random slip bursts and bumps switched off so that the injected event is the only
one (every other error source of the simulator stays on: slip noise,
load-transfer slip, radii, track, gyro and accelerometer bias, drift and noise, ADC
rounding). Per event class, ``--runs`` runs (seeds ``S``, ``S + 1``, ...), each with one
event at a random time (uniform in :data:`INJECT_WINDOW_S`, while driving) and a random
size from the issue's ranges:

=================  ==================================================================
class              injection
=================  ==================================================================
wheel_slip         one wheel (random) turns (1 + s) x its ground travel, s 2-20 %, 0.1-1 s
bump               one wheel gets +-(1-5) mm of extra travel over 20-60 ms
encoder_stop       one wheel's counter stops for 1-3 s (the backend's ``encoder_stop``)
counter_jump       one wheel's counter jumps by +-(50-2000) counts, once or for good
gyro_bias_step     the gyro's bias steps by +-(0.2-2) deg/s for good (``gyro_bias_step``)
gyro_stuck         the gyro code freezes at its last value for 1-3 s
gyro_dead          the gyro reads its zero-rate code (no signal) for 1-3 s
accel_stuck        both accelerometer codes freeze at their last values for good
accel_dead         both accelerometer codes read their 0 g code for good
adc_rail           one of the three ADC channels (random) sits at a rail (random) 0.5-3 s
tyre_deflation     one wheel's rolling radius falls by 1-3 % over 5-15 s (a slow puncture)
clean              no event
=================  ==================================================================

The wheel injections that the backend's own ``[[hal.options.faults]]`` cannot express
(slip, bump, freeze, tyre) are applied here to the raw counts and codes of the
backend's sample (:class:`_InjectingBackend`, a subclass of the virtual backend in this
file: extra counts = extra wheel travel of the simulator's truth over the tick x counts
per metre). Everything after the raw reading is the daemon's own code path: the HAL
channels (unwrapping, rails, stuck codes, counter jumps), the pipeline's prefilters and
SensorFrame, the error-model filter and its change detection
(:func:`daq.pipeline.run_offline`, records ``state``: no baselines, no MCAP).

An *alarm* is what an operator would be paged for: a change event with a fault cause
(every cause but ``zero_velocity``) or a HAL sensor-fault episode (``X invalid: reason``).
Per class: **recall** (an alarm starts between 0.05 s before the event and its end plus
:data:`GRACE_S`), **latency** (that alarm's start less the event's start; median and
95th percentile), **cause right** (that first alarm names the injected component: the
wheel, the gyro, the accelerometer, the ADC channel's sensor) and the alarms outside the
window (false alarms of that run). On the clean runs: false alarms per minute.

**Real drives.** Every drive posd ships (``bench/drives/*/drive.toml``) runs through the
daemon exactly as :mod:`bench.real` runs it (:mod:`bench.real_daemon`: offline, lockstep,
its MCAP read back), and every alarm in its ``/diagnostics`` is listed: none of these
drives has a known slip or fault, so each is a false alarm, per minute of drive.

**Targets** (issue 18), each ``held`` or ``missed``, never hidden: recall >= 95 % for
every injected class, median latency <= 0.1 s for slip, bump and counter jumps, <= 1 s for
the bias step, the cause named right in >= 95 %, false alarms <= 0.1 per minute on the
clean runs and on every real drive.

JSON (``--json PATH``)::

    {"runs": N, "seed": S, "scenario": str, "duration_s": float,
     "classes": {name: {"runs", "detected", "recall", "latency_median_s",
                        "latency_p95_s", "cause_right", "cause_right_fraction",
                        "false_alarms", "cases": [{"seed", "event", "first_alarm",
                        "latency_s", "cause_right", "alarms"}]}},
     "clean": {"runs", "minutes", "false_alarms", "per_minute", "alarms": [...]},
     "real": [{"name", "minutes", "false_alarms", "per_minute", "alarms": [...],
               "error"}],
     "targets": [{"name", "measured", "limit", "status"}],
     "wall_s": float}
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hal.types import Role
from hal.virtual.backend import VirtualBackend
from hal.virtual.scenario import Scenario

PERIOD_NS = 10_000_000
SCENARIO = Scenario.model_validate(
    {
        "name": "diagnosis_drive",
        "description": "14 s of motion to learn what is normal (straight, a left turn, a "
        "speed change), then the test part: a right turn, a straight, a stop, a slow turn",
        "rest_s": 2.0,
        "drive_s": 5.0,
        "speed_mps": 1.0,
        "steering_deg": 0.0,
        "segments": [
            {"duration_s": 5.0, "speed_mps": 1.0, "steering_deg": 10.0},
            {"duration_s": 4.0, "speed_mps": 1.3, "steering_deg": 0.0},
            {"duration_s": 6.0, "speed_mps": 1.0, "steering_deg": -8.0},
            {"duration_s": 5.0, "speed_mps": 1.0, "steering_deg": 0.0},
            {"stop_s": 2.0},
            {"duration_s": 5.0, "speed_mps": 0.8, "steering_deg": 5.0},
        ],
        "final_rest_s": 1.0,
        "start_heading_deg": 90.0,
    }
)
INJECT_WINDOW_S = (16.0, 25.0)
"""events start while driving in the test part: after the 14 s of motion the alarm
statistics learn from before they are armed (``alarm_arm_updates``: 10 s of motion), and
at least 2 s before the stop's ramp"""
GRACE_S = {
    "default": 2.0,
    "gyro_bias_step": 5.0,
    "tyre_deflation": 5.0,
    "accel_stuck": 6.0,
    "accel_dead": 6.0,
}
"""how long after an event's end an alarm still counts as its detection, s"""
LATENCY_TARGET_S = {
    "wheel_slip": 0.1,
    "bump": 0.1,
    "counter_jump": 0.1,
    "gyro_bias_step": 1.0,
}
CLASSES: tuple[str, ...] = (
    "wheel_slip",
    "bump",
    "encoder_stop",
    "counter_jump",
    "gyro_bias_step",
    "gyro_stuck",
    "gyro_dead",
    "accel_stuck",
    "accel_dead",
    "adc_rail",
    "tyre_deflation",
)
RECALL_TARGET = 0.95
CAUSE_TARGET = 0.95
FALSE_ALARM_TARGET_PER_MIN = 0.1
WHEELS = ("left_wheel", "right_wheel")
NO_EVENT_PARAMS = {"slip": {"burst_rate_per_s": 0.0}, "bumps": {"rate_per_m": 0.0}}


# --- events ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Event:
    """One injected event: class, component at fault, start and end (simulated s), size."""

    kind: str
    component: str  # left_wheel, right_wheel, gyro, accelerometer
    start_s: float
    end_s: float
    size: float = 0.0
    unit: str = ""
    faults: tuple[dict[str, Any], ...] = ()  # the backend's own [[hal.options.faults]]
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "component": self.component,
            "start_s": round(self.start_s, 3),
            "end_s": round(self.end_s, 3),
            "size": self.size,
            "unit": self.unit,
        }


def draw_event(kind: str, rng: np.random.Generator) -> Event | None:
    """A random event of ``kind`` (None for ``clean``), sizes from the issue's ranges."""
    if kind == "clean":
        return None
    t0 = float(rng.uniform(*INJECT_WINDOW_S))
    wheel = WHEELS[int(rng.integers(2))]
    sign = 1.0 if rng.random() < 0.5 else -1.0
    if kind == "wheel_slip":
        slip = float(rng.uniform(0.02, 0.20))
        return Event(kind, wheel, t0, t0 + float(rng.uniform(0.1, 1.0)), 100 * slip, "%")
    if kind == "bump":
        size = sign * float(rng.uniform(0.001, 0.005))
        return Event(kind, wheel, t0, t0 + float(rng.uniform(0.02, 0.06)), 1000 * size, "mm")
    if kind == "encoder_stop":
        t1 = t0 + float(rng.uniform(1.0, 3.0))
        fault = {"kind": "encoder_stop", "role": wheel, "start_s": t0, "end_s": t1}
        return Event(kind, wheel, t0, t1, t1 - t0, "s", (fault,))
    if kind == "counter_jump":
        counts = int(sign * rng.integers(50, 2001))
        persistent = bool(rng.random() < 0.5)
        fault = {
            "kind": "counter_jump",
            "role": wheel,
            "start_s": t0,
            "counts": counts,
            "persistent": persistent,
        }
        return Event(
            kind, wheel, t0, t0 + 0.01, counts, "counts", (fault,), {"persistent": persistent}
        )
    if kind == "gyro_bias_step":
        dps = sign * float(rng.uniform(0.2, 2.0))
        fault = {"kind": "gyro_bias_step", "start_s": t0, "bias_rps": math.radians(dps)}
        return Event(kind, "gyro", t0, t0, dps, "deg/s", (fault,))
    if kind in ("gyro_stuck", "gyro_dead"):
        return Event(kind, "gyro", t0, t0 + float(rng.uniform(1.0, 3.0)))
    if kind in ("accel_stuck", "accel_dead"):
        return Event(kind, "accelerometer", t0, SCENARIO.duration_s)
    if kind == "adc_rail":
        role = ("yaw_rate", "accel_x", "accel_y")[int(rng.integers(3))]
        code = "high" if rng.random() < 0.5 else "low"
        t1 = t0 + float(rng.uniform(0.5, 3.0))
        fault = {"kind": "adc_stuck", "role": role, "start_s": t0, "end_s": t1, "code": code}
        component = "gyro" if role == "yaw_rate" else "accelerometer"
        return Event(kind, component, t0, t1, 0.0, code, (fault,), {"role": role})
    if kind == "tyre_deflation":
        loss = float(rng.uniform(0.01, 0.03))
        t0 = float(rng.uniform(INJECT_WINDOW_S[0], INJECT_WINDOW_S[0] + 3.0))
        return Event(kind, wheel, t0, t0 + float(rng.uniform(5.0, 15.0)), 100 * loss, "%")
    raise ValueError(f"unknown event class {kind!r}")


class _InjectingBackend(VirtualBackend):
    """The virtual backend with the injections its faults table has no kind for, applied
    to each tick's raw counts and codes after the simulator's sample (the hook
    ``_begin_read``)."""

    event: Event | None = None

    def _open(self) -> None:
        super()._open()
        self._extra_counts = {Role.LEFT_WHEEL: 0.0, Role.RIGHT_WHEEL: 0.0}
        self._frozen: dict[Role, int] = {}
        enc = self.params.encoder
        self._counts_per_metre = enc.counts_per_wheel_rev / (
            2.0 * math.pi * enc.wheel_radius_nominal_m
        )
        self._half_track = 0.5 * self.params.geometry.track_true_m
        self._dt = self.params.timing.dt_s
        self._zero_code = {
            Role.YAW_RATE: self._code_of(self.params.nominal_gyro_calibration(), 0.0),
            Role.ACCEL_X: self._code_of(self.params.nominal_accel_x_calibration(), 0.0),
            Role.ACCEL_Y: self._code_of(self.params.nominal_accel_y_calibration(), 0.0),
        }

    @staticmethod
    def _code_of(calibration: Any, value: float) -> int:
        code: float = (value - calibration.offset) / calibration.scale
        return round(code)

    def _begin_read(self, t_ns: int) -> None:
        super()._begin_read(t_ns)
        event = self.event
        reading = self.reading
        if event is None or reading is None:
            return
        t_s = reading.t_ns * 1e-9
        kind = event.kind
        if kind in ("wheel_slip", "bump", "tyre_deflation"):
            role = Role(event.component)
            truth = reading.truth
            side = -1.0 if role is Role.LEFT_WHEEL else 1.0
            ground = (truth.speed_mps + side * truth.yaw_rate_rps * self._half_track) * self._dt
            extra = 0.0
            if kind == "wheel_slip" and event.start_s <= t_s < event.end_s:
                extra = event.size / 100.0 * ground
            elif kind == "bump" and event.start_s <= t_s < event.end_s:
                ticks = max(1, round((event.end_s - event.start_s) / self._dt))
                extra = event.size / 1000.0 / ticks
            elif kind == "tyre_deflation" and t_s >= event.start_s:
                ramp = min(1.0, (t_s - event.start_s) / (event.end_s - event.start_s))
                loss = event.size / 100.0 * ramp
                extra = loss / (1.0 - loss) * ground
            self._extra_counts[role] += extra * self._counts_per_metre
            offset = math.floor(self._extra_counts[role])
            modulus = 1 << self.params.encoder.counter_bits
            self.raw[role] = (self.raw[role] + offset) % modulus
        elif kind in ("gyro_stuck", "gyro_dead", "accel_stuck", "accel_dead"):
            roles = (Role.YAW_RATE,) if kind.startswith("gyro") else (Role.ACCEL_X, Role.ACCEL_Y)
            if event.start_s <= t_s < event.end_s:
                for role in roles:
                    if kind.endswith("dead"):
                        self.raw[role] = self._zero_code[role]
                    else:
                        self.raw[role] = self._frozen.setdefault(role, self.raw[role])


# --- one simulated run ----------------------------------------------------------------------


@dataclass
class Alarm:
    t_s: float
    cause: str
    component: str | None
    text: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "t_s": round(self.t_s, 3),
            "cause": self.cause,
            "component": self.component,
            "text": self.text,
        }


_ROLE_COMPONENT = {
    "left_wheel": "left_wheel",
    "right_wheel": "right_wheel",
    "yaw_rate": "gyro",
    "accel_x": "accelerometer",
    "accel_y": "accelerometer",
}
_SENSOR_TEXT = re.compile(r"^(\w+) \([^)]*\) invalid: (\w+)")


def component_of_event(event: Any) -> str | None:
    """The component a change event names (its ``component`` field when it has one; the
    cause's own sensor otherwise; None when it names none)."""
    component = getattr(event, "component", None)
    if component:
        return str(component)
    cause = str(event.cause)
    if cause.startswith("gyro"):
        return "gyro"
    if cause.startswith("accelerometer"):
        return "accelerometer"
    if cause.startswith("wheels") or cause == "dead_reckoning_stopped":
        return "wheels"
    return None


def alarm_from_text(t_s: float, text: str) -> Alarm | None:
    """An alarm from a ``/diagnostics`` text, or None (an end, a recovery, a non-fault)."""
    found = _SENSOR_TEXT.match(text)
    if found:
        role, reason = found.groups()
        return Alarm(t_s, f"sensor_{reason}", _ROLE_COMPONENT.get(role), text)
    if text.startswith("change detected: "):
        cause = text[len("change detected: ") :].split(" ", 1)[0]
        if cause == "zero_velocity":
            return None
        return Alarm(t_s, cause, None, text)
    return None


def case_rng(kind: str, run_seed: int) -> np.random.Generator:
    """The draws of run ``run_seed`` of ``kind``, seeded by the class's place among all
    classes (CLASSES, then clean), not in ``--classes``: a run of some classes draws the
    events a run of all of them does."""
    return np.random.default_rng([run_seed, (*CLASSES, "clean").index(kind)])


def simulator_config(seed: int, faults: Sequence[dict[str, Any]] = ()) -> tuple[Any, Any]:
    """(the default PosdConfig, its HalConfig for the virtual robot driving
    :data:`SCENARIO` with seed ``seed``, no random slip bursts or bumps, and ``faults``)."""
    from services.config import load_config

    options = {
        "scenario": SCENARIO.model_dump(mode="json"),
        "seed": seed,
        "params": NO_EVENT_PARAMS,
        "faults": list(faults),
    }
    cfg = load_config(None, environ={})
    return cfg, cfg.hal.model_copy(update={"options": options})


def simulate_case(kind: str, seed: int, rng: np.random.Generator) -> dict[str, Any]:
    """One run of ``kind`` (an event class or ``clean``): the event and the alarms."""
    from daq.pipeline import RECORDS_STATE, ChannelInfo, Pipeline, backend_ticks, run_offline
    from daq.sampler import uniform_times
    from fusion.types import Pose2D
    from hal.clock import WallClock
    from hal.types import ChannelKind

    event = draw_event(kind, rng)
    cfg, hal_cfg = simulator_config(seed, event.faults if event else ())
    backend = _InjectingBackend(hal_cfg)
    backend.event = event
    backend.open()
    n = round(SCENARIO.duration_s * 1e9 / PERIOD_NS)
    ticks = backend_ticks(backend, uniform_times(PERIOD_NS, PERIOD_NS, n), PERIOD_NS)
    first_tick = next(ticks)
    truth = first_tick[1].truth
    assert truth is not None
    wall = WallClock(0, 0)
    pipeline = Pipeline(
        channels=[ChannelInfo(c.name, c.role, ChannelKind(c.kind)) for c in hal_cfg.channels],
        code_label="adc",
        geometry=backend.params.nominal_geometry(),
        start=Pose2D(first_tick[1].t_ns, truth.x_m, truth.y_m, truth.theta_rad),
        fusion_doc=cfg.fusion,
        prefilter=cfg.prefilter.settings(),
        wall=wall,
        period_ns=PERIOD_NS,
        stale_after_ns=cfg.daq.stale_after_ns,
        has_truth=False,
        baselines=False,
        records=RECORDS_STATE,
    )
    alarms: list[Alarm] = []
    structured: dict[tuple[str, int], Any] = {}
    step = pipeline.estimators.step

    def recording_step(frame: Any) -> Any:
        result = step(frame)
        if result.output is not None:
            for ev in result.output.events:
                if ev.end_ns is None:
                    structured[(ev.cause, ev.start_ns)] = ev
        return result

    pipeline.estimators.step = recording_step  # type: ignore[method-assign]

    def sink(batch: list[Any]) -> None:
        for topic, wall_t, message in batch:
            if topic != "/diagnostics":
                continue
            text = message["message"] if isinstance(message, dict) else str(message)
            alarm = alarm_from_text((wall_t - PERIOD_NS) * 1e-9, text)  # sample k at tick k+1
            if alarm is not None:
                alarms.append(alarm)

    def all_ticks() -> Any:
        yield first_tick
        yield from ticks

    run_offline(pipeline, all_ticks(), sink)
    backend.close()
    # the change events' own component (the text alone does not carry it)
    by_cause: dict[str, list[Any]] = {}
    for (cause, _start), ev in sorted(structured.items(), key=lambda kv: kv[0][1]):
        by_cause.setdefault(cause, []).append(ev)
    for alarm in alarms:
        if alarm.component is None and alarm.cause in by_cause:
            candidates = by_cause[alarm.cause]
            ev = min(candidates, key=lambda e: abs(e.start_ns * 1e-9 - alarm.t_s))
            alarm.component = component_of_event(ev)
    return score_case(kind, seed, event, alarms)


def score_case(kind: str, seed: int, event: Event | None, alarms: list[Alarm]) -> dict[str, Any]:
    case: dict[str, Any] = {
        "seed": seed,
        "event": None if event is None else event.to_dict(),
        "alarms": [a.to_dict() for a in alarms],
    }
    if event is None:
        case["false_alarms"] = len(alarms)
        return case
    grace = GRACE_S.get(kind, GRACE_S["default"])
    lo, hi = event.start_s - 0.05, event.end_s + grace
    inside = [a for a in alarms if lo <= a.t_s <= hi]
    case["false_alarms"] = len(alarms) - len(inside)
    if not inside:
        case.update(first_alarm=None, latency_s=None, cause_right=False)
        return case
    first = inside[0]
    case.update(
        first_alarm=first.to_dict(),
        latency_s=max(0.0, first.t_s - event.start_s),
        cause_right=first.component == event.component,
    )
    return case


def summarise(kind: str, cases: list[dict[str, Any]]) -> dict[str, Any]:
    detected = [c for c in cases if c.get("latency_s") is not None]
    latencies = sorted(c["latency_s"] for c in detected)
    right = sum(1 for c in detected if c["cause_right"])
    return {
        "runs": len(cases),
        "detected": len(detected),
        "recall": len(detected) / len(cases) if cases else math.nan,
        "latency_median_s": statistics.median(latencies) if latencies else None,
        "latency_p95_s": float(np.percentile(latencies, 95)) if latencies else None,
        "cause_right": right,
        "cause_right_fraction": right / len(cases) if cases else math.nan,
        "false_alarms": sum(c["false_alarms"] for c in cases),
        "cases": cases,
    }


# --- real drives ----------------------------------------------------------------------------


def real_drive_alarms(drive_toml: Path) -> dict[str, Any]:
    """Run one shipped drive as bench.real does; list the alarms of its /diagnostics."""
    from bench import real, real_daemon

    result: dict[str, Any] = {
        "drive_toml": str(drive_toml),
        "name": drive_toml.parent.name,
        "error": None,
    }
    try:
        spec = real.load_drive(drive_toml)
        result["name"] = spec.name
        config = real.config_path(drive_toml, spec)
        environment = real.run_environment(drive_toml, spec)
        with real_daemon.temporary_out_dir() as out:
            summary, mcap = real_daemon.run_daemon(
                out, config=config, duration_s=spec.run.duration_s, environ=environment
            )
            del summary
            alarms, minutes = _mcap_alarms(mcap)
    except Exception as exc:  # one line per drive, never a traceback
        result["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
        return result
    result.update(
        minutes=minutes,
        false_alarms=len(alarms),
        per_minute=len(alarms) / minutes if minutes > 0 else math.nan,
        alarms=[a.to_dict() for a in alarms],
    )
    return result


def _mcap_alarms(path: Path) -> tuple[list[Alarm], float]:
    from mcap.reader import make_reader

    alarms: list[Alarm] = []
    first = last = None
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _schema, channel, message in reader.iter_messages(
            topics=["/diagnostics", "/estimate/state"]
        ):
            t = message.log_time
            if channel.topic == "/estimate/state":
                first = t if first is None else first
                last = t
                continue
            text = json.loads(message.data).get("message", "")
            alarm = alarm_from_text(t * 1e-9, text)
            if alarm is not None:
                alarms.append(alarm)
    t0 = (first or 0) * 1e-9
    for alarm in alarms:
        alarm.t_s -= t0
    minutes = ((last or 0) - (first or 0)) * 1e-9 / 60.0
    return alarms, minutes


# --- report ---------------------------------------------------------------------------------


def targets(report: dict[str, Any]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []

    def add(name: str, measured: float | None, limit: float, at_least: bool) -> None:
        ok = measured is not None and (measured >= limit if at_least else measured <= limit)
        out.append(
            {
                "name": name,
                "measured": measured,
                "limit": limit,
                "status": "held" if ok else "missed",
            }
        )

    for kind, s in report["classes"].items():
        add(f"{kind}: recall", s["recall"], RECALL_TARGET, True)
        add(f"{kind}: cause right", s["cause_right_fraction"], CAUSE_TARGET, True)
        if kind in LATENCY_TARGET_S:
            add(f"{kind}: median latency s", s["latency_median_s"], LATENCY_TARGET_S[kind], False)
    clean = report["clean"]
    add(
        "clean simulated runs: false alarms/min",
        clean["per_minute"],
        FALSE_ALARM_TARGET_PER_MIN,
        False,
    )
    for drive in report["real"]:
        add(
            f"{drive['name']}: false alarms/min",
            drive.get("per_minute"),
            FALSE_ALARM_TARGET_PER_MIN,
            False,
        )
    return out


def _f(value: float | None, spec: str) -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, spec)


def print_report(report: dict[str, Any], out: Any = None) -> None:
    out = out or sys.stdout
    print(
        f"posd diagnosis on the virtual robot: {report['runs']} runs per class, scenario "
        f"{report['scenario']} ({report['duration_s']:.1f} s)",
        file=out,
    )
    print(
        f"{'class':16s} {'recall':>7s} {'lat med s':>9s} {'lat p95 s':>9s} "
        f"{'cause ok':>8s} {'other alarms':>12s}",
        file=out,
    )
    for kind, s in report["classes"].items():
        print(
            f"{kind:16s} {s['detected']:3d}/{s['runs']:<3d} {_f(s['latency_median_s'], '9.3f')} "
            f"{_f(s['latency_p95_s'], '9.3f')} {s['cause_right']:4d}/{s['runs']:<3d} "
            f"{s['false_alarms']:12d}",
            file=out,
        )
    clean = report["clean"]
    print(
        f"clean runs: {clean['runs']} x {report['duration_s']:.1f} s: {clean['false_alarms']} "
        f"alarms, {clean['per_minute']:.3f} per minute",
        file=out,
    )
    for alarm in clean["alarms"][:10]:
        print(f"    {alarm}", file=out)
    for drive in report["real"]:
        if drive.get("error"):
            print(f"real drive {drive['name']}: ERROR {drive['error']}", file=out)
            continue
        print(
            f"real drive {drive['name']}: {drive['minutes']:.2f} min, {drive['false_alarms']} "
            f"alarms, {drive['per_minute']:.2f} per minute",
            file=out,
        )
        for alarm in drive["alarms"]:
            print(f"    {alarm['t_s']:8.2f} s  {alarm['text'][:160]}", file=out)
    print("targets:", file=out)
    for t in report["targets"]:
        print(
            f"  [{t['status'].upper():6s}] {t['name']}: {_f(t['measured'], '.3f')} "
            f"(limit {t['limit']})",
            file=out,
        )


def run(
    runs: int, seed: int, real_drives: bool, classes: Sequence[str] = CLASSES
) -> dict[str, Any]:
    started = time.perf_counter()
    report: dict[str, Any] = {
        "runs": runs,
        "seed": seed,
        "scenario": SCENARIO.name,
        "duration_s": SCENARIO.duration_s,
        "classes": {},
    }
    for kind in (*classes, "clean"):
        cases = [simulate_case(kind, seed + r, case_rng(kind, seed + r)) for r in range(runs)]
        if kind == "clean":
            minutes = runs * SCENARIO.duration_s / 60.0
            alarms = [dict(a, seed=c["seed"]) for c in cases for a in c["alarms"]]
            report["clean"] = {
                "runs": runs,
                "minutes": minutes,
                "false_alarms": len(alarms),
                "per_minute": len(alarms) / minutes,
                "alarms": alarms,
            }
        else:
            report["classes"][kind] = summarise(kind, cases)
    report["real"] = []
    if real_drives:
        from bench.real import default_drives

        report["real"] = [real_drive_alarms(p) for p in default_drives()]
    report["targets"] = targets(report)
    report["wall_s"] = time.perf_counter() - started
    return report


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.diagnosis",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", required=True, help="write the report here")
    parser.add_argument("--runs", type=int, default=10, help="runs per event class (10)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (0)")
    parser.add_argument("--no-real", action="store_true", help="skip the real drives")
    parser.add_argument("--classes", nargs="*", default=list(CLASSES), choices=CLASSES)
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be >= 1")
    report = run(args.runs, args.seed, not args.no_real, args.classes)
    print_report(report)
    Path(args.json).write_text(json.dumps(report, indent=1, default=str) + "\n")
    print(f"wrote {args.json} ({report['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
