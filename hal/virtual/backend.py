"""The ``virtual`` backend: the simulated robot (:class:`hal.virtual.simulator.VirtualRobot`)
behind the HAL's channel interface.

Each :meth:`~hal.base.Backend.read_all` advances simulated time by one sample (10 ms) and
returns that sample's raw counts and codes, stamped with the time the caller asked for
(the daemon's tick time), plus the simulated truth (:meth:`~hal.base.Backend.truth`, for
logging and evaluation only). Counters wrap at the channels' ``bits``; A/D codes have the
code channels' ``bits``; the simulator is configured to match.

Options (``[hal.options]``, :class:`VirtualOptions`)::

    scenario = "paper_phi5_v1.0"   # a name from scenarios_file (default: the paper's runs)
    scenarios_file = "my-scenarios.toml"   # default: hal/virtual/scenarios.toml
    seed = 0
    ideal = false                  # SimulatorParams.ideal(): no error sources
    [hal.options.params]           # SimulatorParams overrides (hal.virtual.params)
    [[hal.options.faults]]         # fault injection, applied to the raw reading:
    kind = "encoder_stop"          #   the encoder stops counting (pulses are lost)
    role = "left_wheel"
    start_s = 5.0                  #   simulated time, s
    end_s = 6.0                    #   None: for ever

Fault kinds: ``encoder_stop`` (role: a wheel), ``counter_jump`` (role: a wheel;
``counts`` added at ``start_s`` for one sample, or from then on when ``persistent``),
``adc_stuck`` (role: yaw_rate/accel_x/accel_y; ``code`` an integer, ``"low"`` or
``"high"`` for the rails), ``gyro_bias_step`` (``bias_rps`` added from ``start_s``,
converted to whole codes with the nominal gyro scale).

Calibrations: a channel without a ``[calibration]`` table gets the simulator's nominal
one (what the robot's configuration would state, not the truth).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from hal.base import Backend, Calibration, ChannelConfig, RawReader, RawReading
from hal.config import CodeChannelConfig, CounterChannelConfig, HalConfig, validate_options
from hal.errors import ConfigError
from hal.types import WHEEL_ROLES, Role, Truth
from hal.virtual.params import SimulatorParams
from hal.virtual.scenario import Scenario, find_scenario
from hal.virtual.simulator import RawReading as SimReading
from hal.virtual.simulator import VirtualRobot

_CODE_FIELDS: dict[Role, str] = {
    Role.YAW_RATE: "gyro_code",
    Role.ACCEL_X: "accel_x_code",
    Role.ACCEL_Y: "accel_y_code",
}
_COUNT_FIELDS: dict[Role, str] = {Role.LEFT_WHEEL: "counts_left", Role.RIGHT_WHEEL: "counts_right"}


class VirtualFault(BaseModel):
    """One injected fault, active over simulated time ``start_s`` .. ``end_s``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["encoder_stop", "counter_jump", "adc_stuck", "gyro_bias_step"]
    role: Role = Role.LEFT_WHEEL
    start_s: float = Field(ge=0.0)
    end_s: float | None = Field(default=None, description="None: for ever")
    counts: int = Field(default=0, description="counter_jump: counts added")
    persistent: bool = Field(default=False, description="counter_jump: keep the offset")
    code: int | Literal["low", "high"] | None = Field(default=None, description="adc_stuck")
    bias_rps: float = Field(default=0.0, description="gyro_bias_step: added rate, rad/s")

    @model_validator(mode="after")
    def _fits(self) -> VirtualFault:
        if self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"end_s ({self.end_s}) must be after start_s ({self.start_s})")
        if self.kind in ("encoder_stop", "counter_jump") and self.role not in WHEEL_ROLES:
            raise ValueError(f"{self.kind} needs a wheel role, got {self.role.value!r}")
        if self.kind == "adc_stuck":
            if self.role not in _CODE_FIELDS:
                raise ValueError(
                    f"adc_stuck needs yaw_rate/accel_x/accel_y, got {self.role.value!r}"
                )
            if self.code is None:
                raise ValueError("adc_stuck needs code (an integer, 'low' or 'high')")
        if self.kind == "counter_jump" and self.counts == 0:
            raise ValueError("counter_jump needs non-zero counts")
        return self

    def active(self, t_s: float) -> bool:
        return t_s >= self.start_s and (self.end_s is None or t_s < self.end_s)


class VirtualOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    scenario: str | Scenario | None = Field(
        default=None, description="a scenario name, or an inline [hal.options.scenario] table"
    )
    scenarios_file: str | None = Field(default=None, description="TOML with [[scenario]]")
    seed: int = 0
    ideal: bool = Field(default=False, description="start from SimulatorParams.ideal()")
    params: dict[str, object] = Field(
        default_factory=dict, description="SimulatorParams overrides, by section"
    )
    faults: list[VirtualFault] = Field(default_factory=list)


class VirtualBackend(Backend):
    """The simulated robot, one 10 ms sample per :meth:`read_all`."""

    name: ClassVar[str] = "virtual"
    Options: ClassVar[type[BaseModel]] = VirtualOptions
    code_label: ClassVar[str] = "adc"
    has_truth: ClassVar[bool] = True
    truth_label: ClassVar[str] = "simulated truth (virtual robot)"
    options: VirtualOptions

    def __init__(self, config: HalConfig) -> None:
        super().__init__(config)
        self.params = self._build_params()
        scenario = self.options.scenario  # a name, or an inline table
        self.scenario = (
            scenario
            if isinstance(scenario, Scenario)
            else find_scenario(scenario, self.options.scenarios_file, "hal.options.scenario")
        )
        self.robot: VirtualRobot | None = None
        self.reading: SimReading | None = None
        self.raw: dict[Role, int] = {}
        self.t_ns = 0
        self._stop_offset: dict[Role, int] = {}
        self._stopped_at: dict[Role, int] = {}
        self._jump_offset: dict[Role, int] = {}
        self._jumps_applied: set[int] = set()
        self._gyro_scale = self.params.nominal_gyro_calibration().scale
        self._counter_modulus = 1 << self.params.encoder.counter_bits
        channels = {c.role: c for c in self.config.channels}  # one channel per role
        self._inverted = frozenset(
            role for role, c in channels.items() if isinstance(c, CounterChannelConfig) and c.invert
        )
        """the wheels whose channel counts the other way (the simulated counter does too)"""
        faults = list(enumerate(self.options.faults))
        self._faults_by_wheel: dict[Role, tuple[tuple[int, VirtualFault], ...]] = {
            role: tuple(
                (index, f)
                for index, f in faults
                if f.role is role and f.kind in ("encoder_stop", "counter_jump")
            )
            for role in _COUNT_FIELDS
        }
        """each wheel's faults with their index in the options, in order"""
        self._faults_by_code: dict[Role, tuple[VirtualFault, ...]] = {
            role: tuple(
                f
                for _, f in faults
                if (f.kind == "adc_stuck" and f.role is role)
                or (f.kind == "gyro_bias_step" and role is Role.YAW_RATE)
            )
            for role in _CODE_FIELDS
        }
        """each A/D channel's faults, in order"""

    # -- configuration -------------------------------------------------------------------

    def _build_params(self) -> SimulatorParams:
        opts = self.options
        base = SimulatorParams.ideal() if opts.ideal else SimulatorParams()
        data = base.model_dump()
        for section, values in opts.params.items():
            if section not in data:
                raise ConfigError(f"hal.options.params.{section}: no such SimulatorParams section")
            if isinstance(values, dict) and isinstance(data[section], dict):
                data[section] = {**data[section], **values}
            else:
                data[section] = values
        counter_bits = {c.bits for c in self.config.channels if c.role in WHEEL_ROLES}
        adc_bits = {c.bits for c in self.config.channels if c.role in _CODE_FIELDS}
        for index, ch in enumerate(self.config.channels):
            where = f"hal.channels[{index}] ({ch.name})"
            if ch.role in WHEEL_ROLES and not isinstance(ch, CounterChannelConfig):
                raise ConfigError(f"{where}: the virtual robot's wheels are counters")
            if ch.role not in WHEEL_ROLES and ch.role not in _CODE_FIELDS:
                raise ConfigError(f"{where}: the virtual robot has no {ch.role.value!r} sensor")
            if isinstance(ch, CodeChannelConfig) and ch.signed:
                raise ConfigError(f"{where}: the virtual robot's A/D codes are unsigned")
        if len(counter_bits) != 1 or len(adc_bits) != 1:
            raise ConfigError(
                "hal.channels: the virtual robot needs one counter width for both wheels and "
                f"one A/D resolution (got counters {sorted(counter_bits)}, A/D {sorted(adc_bits)})"
            )
        data["encoder"]["counter_bits"] = counter_bits.pop()
        data["adc"]["bits"] = adc_bits.pop()
        return validate_options(
            SimulatorParams, data, root="hal.options.params", what="simulator parameters"
        )

    # -- lifecycle -----------------------------------------------------------------------

    def _open(self) -> None:
        self.robot = VirtualRobot(self.params, self.scenario, self.options.seed)
        self._stop_offset = {role: 0 for role in _COUNT_FIELDS}
        self._stopped_at = {}
        self._jump_offset = {role: 0 for role in _COUNT_FIELDS}
        self._jumps_applied = set()

    def _close(self) -> None:
        self.robot = None

    def _nominal_calibration(self, config: ChannelConfig) -> Calibration | None:
        if isinstance(config, CounterChannelConfig):
            return self.params.nominal_counter_calibration()
        if config.role is Role.YAW_RATE:
            return self.params.nominal_gyro_calibration()
        if config.role is Role.ACCEL_X:
            return self.params.nominal_accel_x_calibration()
        if config.role is Role.ACCEL_Y:
            return self.params.nominal_accel_y_calibration()
        return None

    def _raw_reader(self, config: ChannelConfig) -> RawReader:
        role = config.role
        return lambda timeout_s: RawReading(self.raw[role], self.t_ns)

    # -- reading ------------------------------------------------------------------------

    def _begin_read(self, t_ns: int) -> None:
        robot = self.robot
        assert robot is not None
        reading = robot.sample()
        self.reading = reading
        self.t_ns = t_ns
        t_s = reading.t_ns * 1e-9
        modulus = self._counter_modulus
        raw: dict[Role, int] = {}
        for role, attr in _COUNT_FIELDS.items():
            count: int = getattr(reading, attr)
            glitch = self._wheel_faults(role, count, t_s) if self._faults_by_wheel[role] else 0
            value = count + self._stop_offset[role] + self._jump_offset[role] + glitch
            raw[role] = (-value if role in self._inverted else value) % modulus
        for role, attr in _CODE_FIELDS.items():
            code: int = getattr(reading, attr)
            raw[role] = self._code_faults(role, code, t_s) if self._faults_by_code[role] else code
        self.raw = raw

    def _wheel_faults(self, role: Role, count: int, t_s: float) -> int:
        """Apply the wheel's ``encoder_stop`` and ``counter_jump`` faults at ``t_s`` to its
        stop and jump offsets; returns this sample's one-off glitch, counts."""
        glitch = 0
        stopped = False
        for index, fault in self._faults_by_wheel[role]:
            if not fault.active(t_s):
                continue
            if fault.kind == "encoder_stop":
                stopped = True
            elif index not in self._jumps_applied:  # counter_jump
                # once, at the first sample at or after start_s
                self._jumps_applied.add(index)
                if fault.persistent:
                    self._jump_offset[role] += fault.counts
                else:
                    glitch += fault.counts
        if stopped:
            if role not in self._stopped_at:
                self._stopped_at[role] = (count + self._stop_offset[role]) % self._counter_modulus
            self._stop_offset[role] = self._stopped_at[role] - count
        else:
            self._stopped_at.pop(role, None)
        return glitch

    def _code_faults(self, role: Role, code: int, t_s: float) -> int:
        """The A/D code of ``role`` after its ``adc_stuck`` and ``gyro_bias_step`` faults
        active at ``t_s``, applied in their configured order."""
        adc_max = (1 << self.params.adc.bits) - 1
        for fault in self._faults_by_code[role]:
            if not fault.active(t_s):
                continue
            if fault.kind == "adc_stuck":
                if fault.code == "low":
                    code = 0
                elif fault.code == "high":
                    code = adc_max
                else:
                    assert isinstance(fault.code, int)
                    code = fault.code
            else:  # gyro_bias_step
                step = round(fault.bias_rps / self._gyro_scale)
                code = min(adc_max, max(0, code + step))
        return code

    def _truth(self) -> Truth | None:
        return None if self.reading is None else self.reading.truth
