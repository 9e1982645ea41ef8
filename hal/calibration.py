"""Linear calibrations from raw integers to physical units.

A code channel maps a raw integer code to a physical value as
``physical = raw * scale + offset`` (an ADC code to volts to rad/s, or a bus signal's raw
value with its DBC factor and offset). A counter maps counts to metres.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, field_validator


class LinearCalibration(BaseModel):
    """physical = raw * scale + offset."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scale: float = Field(description="physical units per raw code")
    offset: float = Field(default=0.0, description="physical value at raw code 0")
    unit: str = Field(default="", description="physical unit, e.g. 'rad/s'")

    @field_validator("scale", "offset")
    @classmethod
    def _finite(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("must be finite")
        return value

    def to_physical(self, raw: int | float) -> float:
        return float(raw) * self.scale + self.offset

    @classmethod
    def adc(
        cls,
        *,
        bits: int,
        v_ref: float,
        volts_per_unit: float,
        zero_volts: float,
        gain: float = 1.0,
        unit: str = "",
    ) -> LinearCalibration:
        """ADC code -> physical for a sensor of ``volts_per_unit`` sensitivity whose output,
        amplified by ``gain`` about ``zero_volts`` at the ADC pin, is read by a ``bits``-bit
        converter spanning 0..``v_ref``. ``zero_volts`` is the pin voltage at zero input."""
        volts_per_code = v_ref / (1 << bits)
        scale = volts_per_code / (volts_per_unit * gain)
        return cls(scale=scale, offset=-zero_volts / (volts_per_unit * gain), unit=unit)


class CounterCalibration(BaseModel):
    """Encoder counts to wheel travel: metres per count = 2 pi r / (pulses/rev x gear x edges)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    metres_per_count: float = Field(gt=0.0, allow_inf_nan=False)

    @classmethod
    def encoder(
        cls,
        *,
        wheel_radius_m: float,
        pulses_per_rev: int,
        gear_ratio: float,
        edges_per_pulse: int = 1,
    ) -> CounterCalibration:
        """``gear_ratio`` is encoder revolutions per wheel revolution."""
        counts_per_wheel_rev = pulses_per_rev * gear_ratio * edges_per_pulse
        return cls(metres_per_count=2.0 * math.pi * wheel_radius_m / counts_per_wheel_rev)
