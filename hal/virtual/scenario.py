"""Driving scenarios of the virtual robot, as data (pydantic models loaded from TOML).

A scenario is: ``rest_s`` at rest, then ``drive_s`` at ``speed_mps`` / ``steering_deg``,
then any extra ``segments`` (each a speed and steering held for a duration, or a stop:
``{stop_s = ...}``, the ramp to rest and then exactly ``stop_s`` standing still), then
``final_rest_s`` at rest. Every change of command is a linear ramp of ``ramp_s`` (a real
car cannot step its speed and a steering servo takes ~0.1-0.2 s per 60 deg): 0.5 s by
default, i.e. 2-3 m/s^2 for the paper's 1.0-1.5 m/s, traction-limited for an RC car
carrying a notebook PC (assumption). The ramp starts at the command change, so the
paper's scenarios are 2 s at rest, 0.5 s accelerating and 9.5 s at constant speed.

The programmed part lasts :attr:`Scenario.duration_s`; its last sample (the paper's end
point) is taken at that instant, still at speed. What follows (for a daemon that runs
for any duration) is chosen by ``after_end``:

- ``"stop"`` (default): the robot ramps to rest over ``ramp_s`` and stays at rest forever.
- ``"loop"``: the same, then the whole programme repeats from the current pose, with a
  period of ``duration_s + ramp_s``.

A scenario may also set how the sensors behave (``sensors``, :class:`SensorOptions`):
encoders that dither by a count at rest, a known gyro turn-on bias. These act on the
hardware side only (what the robot's sensors do), never on what the robot's config
states (the nominal calibrations), and leave every unset field to the
:class:`~hal.virtual.params.SimulatorParams` the simulator is given.

Frames: the navigation frame of the start pose; ``start_heading_deg`` is counter-clockwise
from +x. The paper's runs head along +y (Fig. 6: gaps measured per metre of Y).
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Literal, Self

import numpy as np
from numpy.typing import NDArray
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    model_validator,
)

from hal.errors import ConfigError
from hal.virtual.params import SimulatorParams

PAPER_SCENARIO_NAMES: tuple[str, ...] = ("paper_phi5_v1.0", "paper_phi10_v1.0", "paper_phi10_v1.5")


class Segment(BaseModel):
    """A speed and steering command held for ``duration_s`` (after its ramp starts)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    duration_s: float = Field(gt=0.0)
    speed_mps: float = Field(ge=-5.0, le=5.0)
    steering_deg: float = Field(ge=-35.0, le=35.0)


class Stop(BaseModel):
    """A stop: ramp to rest over the scenario's ``ramp_s``, then stand still for exactly
    ``stop_s`` (the truth does not move; the wheel angle is kept). Its whole length is
    ``ramp_s + stop_s``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    stop_s: float = Field(gt=0.0)


def _segment_kind(value: object) -> str:
    if isinstance(value, Stop) or (isinstance(value, Mapping) and "stop_s" in value):
        return "stop"
    return "drive"


AnySegment = Annotated[
    Annotated[Segment, Tag("drive")] | Annotated[Stop, Tag("stop")],
    Discriminator(_segment_kind),
]
"""A ``segments`` entry: a :class:`Stop` when it has ``stop_s``, else a :class:`Segment`."""


class SensorOptions(BaseModel):
    """Sensor behaviour a scenario asks for; ``None`` leaves the simulator's parameter."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    encoder_rest_dither_rate_hz: float | None = Field(
        default=None, ge=0.0, description="EncoderParams.rest_dither_rate_hz (both wheels)"
    )
    gyro_turn_on_bias_dps: float | None = Field(
        default=None, description="GyroParams.turn_on_bias_dps (the fixed part of the bias)"
    )
    gyro_turn_on_bias_sigma_dps: float | None = Field(
        default=None, ge=0.0, description="GyroParams.turn_on_bias_sigma_dps (per-run spread)"
    )

    def apply(self, params: SimulatorParams) -> SimulatorParams:
        """``params`` with the fields this scenario sets (the same object if none)."""
        encoder: dict[str, float] = {}
        gyro: dict[str, float] = {}
        if self.encoder_rest_dither_rate_hz is not None:
            encoder["rest_dither_rate_hz"] = self.encoder_rest_dither_rate_hz
        if self.gyro_turn_on_bias_dps is not None:
            gyro["turn_on_bias_dps"] = self.gyro_turn_on_bias_dps
        if self.gyro_turn_on_bias_sigma_dps is not None:
            gyro["turn_on_bias_sigma_dps"] = self.gyro_turn_on_bias_sigma_dps
        if not (encoder or gyro):
            return params
        return params.model_copy(
            update={
                "encoder": params.encoder.model_copy(update=encoder),
                "gyro": params.gyro.model_copy(update=gyro),
            }
        )


class Scenario(BaseModel):
    """One run of the virtual robot (see the module docstring)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(min_length=1)
    description: str = ""
    rest_s: float = Field(default=2.0, ge=0.0)
    drive_s: float = Field(default=10.0, ge=0.0)
    speed_mps: float = Field(default=0.0, ge=-5.0, le=5.0)
    steering_deg: float = Field(default=0.0, ge=-35.0, le=35.0)
    segments: tuple[AnySegment, ...] = ()
    final_rest_s: float = Field(default=0.0, ge=0.0)
    ramp_s: float = Field(default=0.5, gt=0.0, le=5.0)
    start_x_m: float = 0.0
    start_y_m: float = 0.0
    start_heading_deg: float = 0.0
    after_end: Literal["stop", "loop"] = "stop"
    sensors: SensorOptions = SensorOptions()

    @model_validator(mode="after")
    def _ramps_fit(self) -> Self:
        phases = [("drive_s", self.drive_s)] + [
            (f"segments[{i}].duration_s", seg.duration_s)
            for i, seg in enumerate(self.segments)
            if isinstance(seg, Segment)
        ]
        for label, duration in phases:
            if 0.0 < duration < self.ramp_s:
                raise ValueError(f"{label} = {duration} s is shorter than ramp_s = {self.ramp_s} s")
        if self.duration_s <= 0.0:
            raise ValueError("the scenario has zero duration")
        return self

    @property
    def duration_s(self) -> float:
        """Length of the programmed part, s (the paper's end point is at this instant)."""
        return (
            self.rest_s + self.drive_s + sum(map(self._length, self.segments)) + self.final_rest_s
        )

    def _length(self, seg: Segment | Stop) -> float:
        return seg.duration_s if isinstance(seg, Segment) else self.ramp_s + seg.stop_s

    @property
    def start_heading_rad(self) -> float:
        return math.radians(self.start_heading_deg)

    def commands(self) -> list[tuple[float, float, float]]:
        """The programme as (start time s, speed m/s, steering rad) commands, starting at
        rest at t = 0 and ending with the ramp to rest after :attr:`duration_s`."""
        cmds: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
        t = self.rest_s
        steer = 0.0
        if self.drive_s > 0.0:
            steer = math.radians(self.steering_deg)
            cmds.append((t, self.speed_mps, steer))
            t += self.drive_s
        for seg in self.segments:
            if isinstance(seg, Segment):
                steer = math.radians(seg.steering_deg)
                cmds.append((t, seg.speed_mps, steer))
            else:  # a stop keeps the wheel angle
                cmds.append((t, 0.0, steer))
            t += self._length(seg)
        if self.final_rest_s > 0.0:
            cmds.append((t, 0.0, steer))
            t += self.final_rest_s
        cmds.append((t, 0.0, steer))  # after the end: stop, keep the wheel angle
        return cmds

    def profile(self) -> CommandProfile:
        return CommandProfile.from_scenario(self)

    def still_intervals(self) -> list[tuple[float, float]]:
        """The intervals (start s, end s) of the programmed part in which the robot stands
        still (commanded speed 0 throughout, so the truth does not move), in time order:
        the initial rest, every stop after its ramp (and any zero-speed segment), the
        final rest. The end of the programme closes the last one."""
        knots = self.profile().knots()
        out: list[tuple[float, float]] = []
        for (t0, v0), (t1, v1) in itertools.pairwise(knots):
            if v0 != 0.0 or v1 != 0.0 or t1 <= t0:
                continue
            begin, end = t0, min(t1, self.duration_s)
            if end <= begin:
                continue
            if out and out[-1][1] == begin:
                begin = out.pop()[0]
            out.append((begin, end))
        return out

    def simulator_params(self, params: SimulatorParams) -> SimulatorParams:
        """``params`` with this scenario's :class:`SensorOptions` applied."""
        return self.sensors.apply(params)


class CommandProfile:
    """Speed v(t) and steering phi(t) as piecewise-linear functions (ramps between held
    commands), evaluated vectorised. For ``after_end = "loop"`` the time is folded with
    the period ``duration_s + ramp_s``."""

    __slots__ = ("_knot_phi", "_knot_t", "_knot_v", "period_s")

    def __init__(
        self,
        knot_t: NDArray[np.float64],
        knot_v: NDArray[np.float64],
        knot_phi: NDArray[np.float64],
        period_s: float | None,
    ) -> None:
        self._knot_t = knot_t
        self._knot_v = knot_v
        self._knot_phi = knot_phi
        self.period_s = period_s

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> CommandProfile:
        ts: list[float] = [0.0]
        vs: list[float] = [0.0]
        phis: list[float] = [0.0]
        for start, speed, steer in scenario.commands()[1:]:
            ts.extend((start, start + scenario.ramp_s))
            vs.extend((vs[-1], speed))
            phis.extend((phis[-1], steer))
        period = scenario.duration_s + scenario.ramp_s if scenario.after_end == "loop" else None
        return cls(np.asarray(ts), np.asarray(vs), np.asarray(phis), period)

    def knots(self) -> list[tuple[float, float]]:
        """The speed profile's corners (t s, v m/s) over one programme, in time order."""
        return [(float(t), float(v)) for t, v in zip(self._knot_t, self._knot_v, strict=True)]

    def _fold(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.period_s is None:
            return t_s
        return np.mod(t_s, self.period_s)

    def speed(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.interp(self._fold(t_s), self._knot_t, self._knot_v)

    def steering(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.interp(self._fold(t_s), self._knot_t, self._knot_phi)

    def _slope(self, values: NDArray[np.float64], t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        dt = np.diff(self._knot_t)
        with np.errstate(divide="ignore", invalid="ignore"):
            slopes = np.where(dt > 0.0, np.diff(values) / np.where(dt > 0.0, dt, 1.0), 0.0)
        slopes = np.concatenate(([0.0], slopes, [0.0]))
        idx = np.searchsorted(self._knot_t, self._fold(t_s), side="right")
        return slopes[idx]

    def acceleration(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """dv/dt, m/s^2 (right-continuous at the ramp ends)."""
        return self._slope(self._knot_v, t_s)

    def steering_rate(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """dphi/dt, rad/s (right-continuous at the ramp ends)."""
        return self._slope(self._knot_phi, t_s)


def _format_validation_error(exc: ValidationError, where: str) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<scenario>"
        parts.append(f"{where}.{loc}: {err['msg']}")
    return "; ".join(parts)


def scenarios_from_mapping(data: Mapping[str, object], source: str) -> dict[str, Scenario]:
    """Build scenarios from a parsed TOML document ``{"scenario": [{...}, ...]}``."""
    unknown = set(data) - {"scenario"}
    if unknown:
        raise ConfigError(
            f"{source}: unknown top-level key(s) {sorted(unknown)}; expected [[scenario]]"
        )
    tables = data.get("scenario", [])
    if not isinstance(tables, list):
        raise ConfigError(f"{source}: 'scenario' must be an array of tables ([[scenario]])")
    out: dict[str, Scenario] = {}
    for i, table in enumerate(tables):
        name = table.get("name", f"#{i}") if isinstance(table, dict) else f"#{i}"
        where = f"{source}: scenario[{i}] ({name!r})"
        try:
            scenario = Scenario.model_validate(table)
        except ValidationError as exc:
            raise ConfigError(_format_validation_error(exc, where)) from exc
        if scenario.name in out:
            raise ConfigError(f"{where}: duplicate scenario name {scenario.name!r}")
        out[scenario.name] = scenario
    return out


def load_scenarios(path: str | Path) -> dict[str, Scenario]:
    """Load ``[[scenario]]`` tables from a TOML file; a bad field raises
    :class:`hal.errors.ConfigError` naming the file, the scenario and the field."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read scenario file {path}: {exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    return scenarios_from_mapping(data, str(path))


def default_scenarios_path() -> Path:
    """``hal/virtual/scenarios.toml``, the shipped scenario file (package data: installed
    with the package, and not among ``configs/``, where it would pass for a runnable config)."""
    return Path(__file__).with_name("scenarios.toml")


def paper_scenarios() -> dict[str, Scenario]:
    """The paper's three runs (Table 2), from the shipped scenario file."""
    path = default_scenarios_path()
    loaded = load_scenarios(path)
    missing = [name for name in PAPER_SCENARIO_NAMES if name not in loaded]
    if missing:
        raise ConfigError(f"{path}: missing the paper's scenario(s) {missing}")
    return {name: loaded[name] for name in PAPER_SCENARIO_NAMES}


def find_scenario(name: str | None, scenarios_file: str | Path | None, where: str) -> Scenario:
    """Scenario ``name`` (None: the first) of ``scenarios_file`` (None: the paper's runs);
    an unknown name raises :class:`ConfigError` naming ``where``, the option that gave it."""
    scenarios = load_scenarios(scenarios_file) if scenarios_file else paper_scenarios()
    if name is None:
        return next(iter(scenarios.values()))
    if name not in scenarios:
        raise ConfigError(f"{where} = {name!r}: unknown; known: {', '.join(scenarios)}")
    return scenarios[name]
