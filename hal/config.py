"""HAL configuration (pydantic v2): backend, backend options, channels, calibration.

A new robot needs a config file, not code: ``[hal]`` names the backend (a registry name,
:mod:`hal.registry`), its ``[hal.options]`` (validated by the backend's Options model) and
one ``[[hal.channels]]`` table per role, with its ``[hal.channels.calibration]``
(``configs/upp-emulator.toml`` has both calibration forms).

Every model forbids unknown keys. :func:`parse_hal_config` turns pydantic's errors into a
:class:`hal.errors.ConfigError` whose lines name the field path, the value and what was
expected (``hal.channels[1].bits = 99: Input should be less than or equal to 32``).
"""

from __future__ import annotations

import difflib
import math
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from hal.calibration import CounterCalibration, LinearCalibration
from hal.errors import ConfigError
from hal.types import REQUIRED_ROLES, WHEEL_ROLES, Role

_STRICT = ConfigDict(extra="forbid", frozen=True)


def _finite_nonzero(value: float) -> float:
    if not math.isfinite(value) or value == 0.0:
        raise ValueError("must be finite and non-zero")
    return value


UnitScale = Annotated[float, AfterValidator(_finite_nonzero)]
"""a channel option's ``unit_scale`` (physical value = source value * unit_scale)"""
_Model = TypeVar("_Model", bound=BaseModel)

MIN_METRES_PER_COUNT = 1e-9
MAX_METRES_PER_COUNT = 1.0

PHYSICAL_LIMITS: dict[Role, float] = {
    Role.LEFT_WHEEL: 1000.0,  # m/s (a wheel speed code): three times the speed of sound
    Role.RIGHT_WHEEL: 1000.0,
    Role.YAW_RATE: 100.0,  # rad/s: MEMS gyros span up to +-35 rad/s (2000 deg/s)
    Role.ACCEL_X: 2000.0,  # m/s^2: 200 g (vehicle accelerometers span 2-16 g)
    Role.ACCEL_Y: 2000.0,
    Role.STEERING: 2.0 * math.pi,  # rad: a steering angle beyond a turn either way
}
"""the largest magnitude a calibrated code channel may map its codes to, by role: a
calibration beyond it (v_ref = 1e30, zero_volts = 9.2e18) is a typo, not a sensor"""


class CounterCalibrationConfig(BaseModel):
    """Counts to metres: either ``metres_per_count`` or the encoder geometry."""

    model_config = _STRICT

    metres_per_count: float | None = Field(
        default=None,
        ge=MIN_METRES_PER_COUNT,
        le=MAX_METRES_PER_COUNT,
        allow_inf_nan=False,
        description="m per count; 1 nm..1 m (1 nm: a 1 m wheel at 2^32 counts per turn is "
        "1.5 nm; 1 m: a 16 cm wheel with one pulse per turn)",
    )
    wheel_radius_m: float | None = Field(
        default=None,
        ge=0.001,
        le=5.0,
        allow_inf_nan=False,
        description="nominal radius, m; 1 mm..5 m (a mining truck's tyre is under 2 m)",
    )
    pulses_per_rev: int | None = Field(
        default=None,
        gt=0,
        le=1 << 32,
        description="encoder lines per rev; at most 2^32 (a 32-bit absolute encoder)",
    )
    gear_ratio: float = Field(
        default=1.0,
        ge=1e-4,
        le=1e4,
        allow_inf_nan=False,
        description="encoder revs per wheel rev; 1e-4..1e4",
    )
    edges_per_pulse: Literal[1, 2, 4] = Field(default=1, description="quadrature decoding x1/x2/x4")

    @model_validator(mode="after")
    def _one_way(self) -> CounterCalibrationConfig:
        geometry = self.wheel_radius_m is not None or self.pulses_per_rev is not None
        if self.metres_per_count is not None and geometry:
            raise ValueError(
                "give either metres_per_count or wheel_radius_m + pulses_per_rev, not both"
            )
        if self.metres_per_count is None and (
            self.wheel_radius_m is None or self.pulses_per_rev is None
        ):
            raise ValueError("needs metres_per_count, or both wheel_radius_m and pulses_per_rev")
        if self.metres_per_count is None:
            derived = self.to_calibration().metres_per_count
            if not MIN_METRES_PER_COUNT <= derived <= MAX_METRES_PER_COUNT:
                raise ValueError(
                    f"wheel_radius_m, pulses_per_rev, gear_ratio and edges_per_pulse give "
                    f"{derived:g} m per count, outside {MIN_METRES_PER_COUNT:g}.."
                    f"{MAX_METRES_PER_COUNT:g} m"
                )
        return self

    def to_calibration(self) -> CounterCalibration:
        if self.metres_per_count is not None:
            return CounterCalibration(metres_per_count=self.metres_per_count)
        assert self.wheel_radius_m is not None and self.pulses_per_rev is not None
        return CounterCalibration.encoder(
            wheel_radius_m=self.wheel_radius_m,
            pulses_per_rev=self.pulses_per_rev,
            gear_ratio=self.gear_ratio,
            edges_per_pulse=self.edges_per_pulse,
        )


class CodeCalibrationConfig(BaseModel):
    """Code to physical: ``scale`` (+ ``offset``), or the ADC helper parameters
    (``v_ref``, ``volts_per_unit``, ``zero_volts``, ``gain``; the converter's bit count is
    the channel's ``bits``), see :meth:`hal.calibration.LinearCalibration.adc`."""

    model_config = _STRICT

    scale: float | None = Field(
        default=None,
        allow_inf_nan=False,
        description="physical units per code; non-zero, |scale| >= 1e-12, and the "
        "channel's calibrated range within its role's (PHYSICAL_LIMITS)",
    )
    offset: float = Field(
        default=0.0,
        allow_inf_nan=False,
        description="physical value at code 0; within the role's range (PHYSICAL_LIMITS)",
    )
    v_ref: float | None = Field(
        default=None,
        ge=0.1,
        le=100.0,
        allow_inf_nan=False,
        description="ADC full scale, V; 0.1..100 V (converters' references are 1-10 V; "
        "1e30 V gave poses of 4e17 m)",
    )
    volts_per_unit: float | None = Field(
        default=None,
        allow_inf_nan=False,
        description="sensor sensitivity, V/unit; non-zero, |volts_per_unit| 1e-9..1e3, and "
        "the channel's calibrated range within its role's (PHYSICAL_LIMITS)",
    )
    zero_volts: float | None = Field(
        default=None,
        ge=0.0,
        le=100.0,
        allow_inf_nan=False,
        description="pin voltage at zero input, V; on the converter's scale, 0..v_ref "
        "(9223372036854775808 V gave a pose of 2.3e8 m)",
    )
    gain: float = Field(
        default=1.0,
        allow_inf_nan=False,
        description="amplifier gain between sensor and pin; non-zero, |gain| 1e-3..1e6",
    )
    unit: str = Field(default="", description="physical unit, e.g. 'rad/s'")

    @field_validator("scale")
    @classmethod
    def _scale_magnitude(cls, value: float | None) -> float | None:
        if value is not None and value != 0.0 and abs(value) < 1e-12:
            raise ValueError("|scale| must be at least 1e-12 (or the codes read as 0)")
        return value

    @field_validator("volts_per_unit")
    @classmethod
    def _sensitivity_magnitude(cls, value: float | None) -> float | None:
        if value is not None and value != 0.0 and not 1e-9 <= abs(value) <= 1e3:
            raise ValueError("|volts_per_unit| must lie in 1e-9..1e3 V per unit")
        return value

    @field_validator("gain")
    @classmethod
    def _gain_magnitude(cls, value: float) -> float:
        if value != 0.0 and not 1e-3 <= abs(value) <= 1e6:
            raise ValueError("|gain| must lie in 1e-3..1e6")
        return value

    @model_validator(mode="after")
    def _one_way(self) -> CodeCalibrationConfig:
        adc_fields = {
            "v_ref": self.v_ref,
            "volts_per_unit": self.volts_per_unit,
            "zero_volts": self.zero_volts,
        }
        any_adc = any(v is not None for v in adc_fields.values())
        if self.scale is not None and any_adc:
            raise ValueError("give either scale/offset or the ADC parameters, not both")
        if self.scale is None:
            missing = [k for k, v in adc_fields.items() if v is None]
            if missing:
                raise ValueError(
                    "needs scale (and offset), or v_ref + volts_per_unit + zero_volts; "
                    f"missing {', '.join(missing)}"
                )
            if self.volts_per_unit == 0.0 or self.gain == 0.0:
                raise ValueError("volts_per_unit and gain must be non-zero")
            assert self.v_ref is not None and self.zero_volts is not None
            if self.zero_volts > self.v_ref:
                raise ValueError(
                    f"zero_volts={self.zero_volts} V must lie on the converter's scale "
                    f"0..v_ref={self.v_ref} V"
                )
        elif self.scale == 0.0:
            raise ValueError("scale must be non-zero")
        return self

    def to_calibration(self, bits: int) -> LinearCalibration:
        if self.scale is not None:
            return LinearCalibration(scale=self.scale, offset=self.offset, unit=self.unit)
        assert self.v_ref is not None and self.volts_per_unit is not None
        assert self.zero_volts is not None
        return LinearCalibration.adc(
            bits=bits,
            v_ref=self.v_ref,
            volts_per_unit=self.volts_per_unit,
            zero_volts=self.zero_volts,
            gain=self.gain,
            unit=self.unit,
        )


class _ChannelCommon(BaseModel):
    model_config = _STRICT

    name: str = Field(
        pattern=r"^[A-Za-z][A-Za-z0-9_]*$",
        max_length=64,
        description="channel name, used in topic names (/raw/counter/<name>)",
    )
    role: Role
    address: int | str | None = Field(
        default=None,
        description="backend-specific: UPP counter number or A/D mux channel, CAN signal, ...",
    )
    stale_timeout_s: float | None = Field(
        default=None,
        gt=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description="a raw value older than this at the requested time is 'stale' (None: "
        "never); at most 1 h",
    )
    read_timeout_s: float = Field(
        default=0.005,
        gt=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="raw read timeout, s ('timeout' when hit); at most 1 s",
    )
    options: dict[str, Any] = Field(
        default_factory=dict, description="backend-specific per-channel options"
    )


class CounterChannelConfig(_ChannelCommon):
    """An up/down counter of ``bits`` width (encoder pulses)."""

    kind: Literal["counter"] = "counter"
    bits: int = Field(ge=2, le=64, description="width of the raw unsigned count")
    calibration: CounterCalibrationConfig | None = Field(
        default=None, description="None: the backend's nominal calibration (virtual only)"
    )
    invert: bool = Field(default=False, description="the encoder counts down when driving forward")
    max_speed_mps: float | None = Field(
        default=None,
        gt=0.0,
        le=1000.0,
        allow_inf_nan=False,
        description="an apparent speed above this between two reads is a counter_jump; "
        "at most 1000 m/s (three times the speed of sound)",
    )
    max_jump_counts: int | None = Field(
        default=None,
        gt=0,
        description="a step larger than this between two reads is a counter_jump "
        "(default and cap: half the range, 2**(bits-1) - 1)",
    )

    @model_validator(mode="after")
    def _jump_within_range(self) -> CounterChannelConfig:
        half = (1 << (self.bits - 1)) - 1
        if self.max_jump_counts is not None and self.max_jump_counts > half:
            raise ValueError(
                f"max_jump_counts={self.max_jump_counts} exceeds half the {self.bits}-bit "
                f"range ({half}): a larger step cannot be told from a roll-over"
            )
        return self


class CodeChannelConfig(_ChannelCommon):
    """A raw integer code of ``bits`` resolution with a linear calibration."""

    kind: Literal["code"] = "code"
    bits: int = Field(ge=1, le=64, description="resolution of the raw code")
    signed: bool = Field(default=False, description="two's complement code (bus signals)")
    calibration: CodeCalibrationConfig | None = Field(
        default=None, description="None: the backend's nominal calibration (virtual only)"
    )
    valid_min: float | None = Field(
        default=None, allow_inf_nan=False, description="lowest valid physical value; finite"
    )
    valid_max: float | None = Field(
        default=None, allow_inf_nan=False, description="highest valid physical value; finite"
    )
    saturation_margin_codes: int | None = Field(
        default=0,
        ge=0,
        description="codes within this of either rail are 'saturated' (None: no rail check)",
    )
    stuck_after_s: float | None = Field(
        default=None,
        gt=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description="the same code for longer than this is 'stuck' (None: no check); only for "
        "a signal whose noise moves its code every few samples, such as an ADC behind an "
        "analog sensor, never for a quantised bus signal that may rest on one value; at "
        "most 1 h",
    )

    @property
    def code_min(self) -> int:
        return -(1 << (self.bits - 1)) if self.signed else 0

    @property
    def code_max(self) -> int:
        return (1 << (self.bits - 1)) - 1 if self.signed else (1 << self.bits) - 1

    @model_validator(mode="after")
    def _ranges(self) -> CodeChannelConfig:
        if (
            self.valid_min is not None
            and self.valid_max is not None
            and not self.valid_min < self.valid_max
        ):
            raise ValueError(
                f"valid_min ({self.valid_min}) must be below valid_max ({self.valid_max})"
            )
        margin = self.saturation_margin_codes
        if margin is not None and 2 * margin >= self.code_max - self.code_min:
            raise ValueError(
                f"saturation_margin_codes={margin} leaves no unsaturated code in "
                f"{self.code_min}..{self.code_max}"
            )
        if self.calibration is not None:
            cal = self.calibration.to_calibration(self.bits)
            limit = PHYSICAL_LIMITS[self.role]
            low, high = sorted((cal.to_physical(self.code_min), cal.to_physical(self.code_max)))
            if not (-limit <= low and high <= limit):
                raise ValueError(
                    f"calibration maps codes {self.code_min}..{self.code_max} to "
                    f"{low:.6g}..{high:.6g} {cal.unit or 'units'}, beyond the +-{limit:g} a "
                    f"{self.role.value} sensor can measure (check scale/offset or v_ref, "
                    "volts_per_unit, zero_volts, gain)"
                )
        return self


ChannelConfig = Annotated[CounterChannelConfig | CodeChannelConfig, Field(discriminator="kind")]


class HalConfig(BaseModel):
    """The ``[hal]`` table: which backend, its options, and the channels by role."""

    model_config = _STRICT

    backend: str = Field(
        pattern=r"^[a-z][a-z0-9_\-]*$", description="registry name: virtual, upp, can, ..."
    )
    options: dict[str, Any] = Field(
        default_factory=dict, description="backend options (validated by the backend)"
    )
    channels: list[ChannelConfig] = Field(min_length=1)

    @model_validator(mode="after")
    def _roles(self) -> HalConfig:
        seen_names: set[str] = set()
        seen_roles: dict[Role, str] = {}
        for ch in self.channels:
            if ch.name in seen_names:
                raise ValueError(f"channel name {ch.name!r} is used twice")
            seen_names.add(ch.name)
            if ch.role in seen_roles:
                raise ValueError(
                    f"role {ch.role.value!r} is given to both {seen_roles[ch.role]!r} "
                    f"and {ch.name!r}"
                )
            seen_roles[ch.role] = ch.name
            if ch.role not in WHEEL_ROLES and ch.kind != "code":
                raise ValueError(
                    f"channel {ch.name!r}: role {ch.role.value!r} needs kind 'code', "
                    f"got {ch.kind!r} (only wheels may be counters)"
                )
        missing = [r.value for r in REQUIRED_ROLES if r not in seen_roles]
        if missing:
            raise ValueError(f"missing channels for roles: {', '.join(missing)}")
        return self

    def channel_for(self, role: Role) -> CounterChannelConfig | CodeChannelConfig | None:
        for ch in self.channels:
            if ch.role == role:
                return ch
        return None


def _format_loc(root: str, loc: tuple[int | str, ...]) -> str:
    path = root
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
        elif part in ("counter", "code") and path.endswith("]"):
            continue  # the discriminated-union tag pydantic inserts
        else:
            path += f".{part}" if path else str(part)
    return path


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation holds (through Optional, list, Annotated, unions)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in typing.get_args(annotation) for m in _models_in(arg)]


def sibling_fields(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str]:
    """The field names of the (sub)model holding ``loc``'s last part, for "did you mean"
    (a discriminated union is followed by its tag, e.g. ``channels, 0, 'counter'``); []
    where the path cannot be followed."""
    current = [model]
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        tagged = [
            m for m in current if getattr(m.model_fields.get("kind"), "default", None) == part
        ]
        if len(current) > 1 and tagged:
            current = tagged
            continue
        fields = [m.model_fields[part] for m in current if part in m.model_fields]
        if len(fields) != 1:
            return []
        current = _models_in(fields[0].annotation)
    return list(current[0].model_fields) if len(current) == 1 else []


def format_validation_error(
    exc: ValidationError,
    *,
    root: str = "hal",
    source: str = "",
    model: type[BaseModel] | None = None,
) -> str:
    """One line per error: ``<source>: <field path> = <value>: <what was expected>``; an
    unknown field gets the nearest known one when ``model`` is given."""
    lines = []
    for err in exc.errors(include_url=False):
        loc = tuple(err["loc"])
        where = _format_loc(root, loc)
        value = err.get("input")
        shown = "" if isinstance(value, dict) else f" = {value!r}"
        prefix = f"{source}: " if source else ""
        msg = err["msg"]
        if err["type"] == "extra_forbidden" and model is not None:
            near = difflib.get_close_matches(str(loc[-1]), sibling_fields(model, loc), n=1)
            msg = f"unknown field; did you mean {near[0]}?" if near else "unknown field"
        lines.append(f"{prefix}{where}{shown}: {msg}")
    return "\n".join(lines)


def parse_hal_config(data: Mapping[str, Any], *, root: str = "hal", source: str = "") -> HalConfig:
    """Validate a mapping (the ``[hal]`` table) or raise :class:`ConfigError`."""
    return validate_options(HalConfig, data, root=root, what="HAL configuration", source=source)


def load_hal_config(path: str | Path, *, table: str | None = "hal") -> HalConfig:
    """Read a TOML file and validate its ``[table]`` (the whole file when ``table`` is None)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            document = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read HAL config: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    data: Any = document
    if table is not None:
        if table not in document:
            raise ConfigError(f"{path}: no [{table}] table")
        data = document[table]
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: [{table}] must be a table, got {type(data).__name__}")
    return parse_hal_config(data, root=table or "", source=str(path))


def validate_options(
    model: type[_Model],
    options: Mapping[str, Any],
    *,
    root: str = "hal.options",
    what: str = "backend options",
    error: type[ConfigError] = ConfigError,
    source: str = "",
) -> _Model:
    """Validate an options mapping (a backend's ``[hal.options]``, a channel's
    ``options``) with its pydantic model, or raise ``error`` ("invalid <what>:" and one
    line per problem, each named from ``root``)."""
    try:
        return model.model_validate(dict(options))
    except ValidationError as exc:
        lines = format_validation_error(exc, root=root, source=source, model=model)
        raise error(f"invalid {what}:\n{lines}") from exc
