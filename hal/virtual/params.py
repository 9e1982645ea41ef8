"""Parameters of the virtual robot (pydantic v2, frozen, ``extra="forbid"``).

Every figure is labelled with where it comes from:

- **paper**: Zunaidi et al. (seed paper): Table 1 (encoder 500 P/R, 600 rpm max), the
  30 Hz 2nd/4th-order Butterworth anti-alias filters, the 0-5 V 10-bit A/D converter, the
  100 Hz sampling (dt = 0.01 s), the gyro at the rear-axle centre and the accelerometer
  at the front-axle centre, a TAMIYA 4-wheel RC car carrying a PC.
- **datasheet**: the part's typical figure (Murata Gyrostar ENV-05 family, Analog
  Devices ADXL202E). ADXL202E: +-2 g range and 200 ug/sqrt(Hz) typical noise floor are
  confirmed in the stored datasheet text; 312 mV/g at 5 V (12.5 % duty cycle per g of
  the 5 V swing) and the 2 mg/degC 0 g drift are the datasheet's typicals as quoted in the
  project brief. ENV-05: 22.2 mV/(deg/s), 2.5 V zero-rate output, +-80 deg/s range are the
  Gyrostar family's published typicals (not retrievable from the stored corpus: treated
  as recalled datasheet values); the 5-15 deg/min uncompensated drift is Barshan &
  Durrant-Whyte (1995) measuring a Gyrostar (stored corpus).
- **assumption**: a documented engineering choice where neither gives a figure.
- **calibrated**: an error magnitude chosen inside a documented physical range so that
  the odometry-only end error over 20 runs matches the paper's Table 2 (see
  ``bench/calibrate_sim.py`` for the run and the table).

Robot geometry (assumption): a TAMIYA 1/10 chassis of the TT-01 class (wheelbase 257 mm,
66 mm tyres) with a notebook PC strapped on, the most common TAMIYA platform of the time
that can carry ~2 kg; rear track between tyre centre lines 160 mm (185 mm body width less
one 25 mm tyre width). Encoders sit directly on the rear axles (gear ratio 1): at the
paper's top speed 1.5 m/s a 33 mm wheel turns 434 rpm, inside Table 1's 600 rpm.

Calibrated defaults: raw Eq. 1 odometry (``fusion.kinematics.odometry_step``) on the
nominal calibration, end-point error over 20 runs (seeds 0..19), from
``python -m bench.calibrate_sim --runs 20`` (no other estimator was involved):

=================  ==========  ============  ===========  ======  ===============
scenario           paper (cm)  sim mean cm   sim p95 cm   ratio   end heading deg
=================  ==========  ============  ===========  ======  ===============
phi 5, v 1.0       8.2         8.77          18.78        1.07    1.20
phi 10, v 1.0      14.1        14.26         22.39        1.01    5.41
phi 10, v 1.5      67.4        64.42         86.53        0.96    25.19
=================  ==========  ============  ===========  ======  ===============

Error budget behind it (all systematic terms turn the odometry the same way, under-
reading left turns, except the radius pair, which over-reads them): wheel radii +0.39 %
/ +0.21 % (left / right), effective track -1.3 %, load-transfer differential slip
0.002 per m/s^2 of lateral acceleration (a physical estimate) plus 0.00085 per
(m/s^2)^2 (calibrated), slip noise 0.05 %, slip bursts and bumps as events. The
gyro and accelerometer figures are datasheet typicals or stated assumptions and were
NOT calibrated against Table 2.
"""

from __future__ import annotations

import math
from typing import Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from fusion.types import VehicleGeometry
from hal.calibration import CounterCalibration, LinearCalibration

STANDARD_GRAVITY_MPS2 = 9.80665
"""g_n, m/s^2 (the ADXL202's 'g')."""


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class GeometryParams(_Frozen):
    """Body geometry. Body frame: origin at the rear-axle centre, x forward, y left."""

    wheelbase_m: float = Field(
        default=0.257, gt=0.0, description="L, rear to front axle (assumption: TT-01 class)"
    )
    track_nominal_m: float = Field(
        default=0.160,
        gt=0.0,
        description="W the robot's config states (tyre centre lines), m (assumption)",
    )
    track_true_m: float = Field(
        default=0.1579,
        gt=0.0,
        description=(
            "effective W of the real robot, m (calibrated): 2.1 mm (1.3 %) narrower than "
            "the tyre centre lines - the contact pressure of a rounded 25 mm RC tyre sits "
            "inboard of its centre line; the contact point is uncertain by +-12 mm (half "
            "the patch), and UMBmark studies (Borenstein & Feng) find effective-wheelbase "
            "errors of this order"
        ),
    )
    accel_lever_arm_m: float = Field(
        default=0.257,
        description="accelerometer x in the body frame, m (paper: front-axle centre, = L)",
    )


class EncoderParams(_Frozen):
    """Rear-wheel encoders and the up/down counters they drive."""

    pulses_per_rev: int = Field(default=500, gt=0, description="Table 1 (paper)")
    gear_ratio: float = Field(
        default=1.0, gt=0.0, description="encoder revs per wheel rev (assumption: on the axle)"
    )
    edges_per_pulse: int = Field(
        default=4, ge=1, le=4, description="quadrature decoding x4 (assumption)"
    )
    counter_bits: int = Field(default=16, ge=2, le=63, description="counter width (assumption)")
    initial_count: int = Field(default=0, ge=0, description="counter value at power-up")
    wheel_radius_nominal_m: float = Field(
        default=0.033, gt=0.0, description="radius the config states (66 mm tyre, assumption)"
    )
    wheel_radius_left_m: float = Field(
        default=0.033128,
        gt=0.0,
        description=(
            "true rear-left effective rolling radius, m (calibrated): +0.39 % of nominal. "
            "The pair is +0.30 % on average (the nominal 33.0 mm is a caliper reading off "
            "by 0.1 mm) and differs by 0.18 % (0.06 mm: moulded rubber tyres glued on "
            "rims), a few tenths of a percent as for any unmatched pair of tyres"
        ),
    )
    wheel_radius_right_m: float = Field(
        default=0.033070,
        gt=0.0,
        description="true rear-right effective rolling radius, m (calibrated): +0.21 %",
    )
    rest_dither_rate_hz: float = Field(
        default=0.0,
        ge=0.0,
        description=(
            "count dither at rest, flips per second per wheel (0: off, a clean count at "
            "rest). A wheel standing on a code edge reads n or n + 1 as the chassis "
            "vibrates: while a wheel does not turn during a sample, its latched count is "
            "floor(position) + d, d in {0, 1} a random telegraph signal flipping at this "
            "mean rate (at 100 Hz sampling, the reading changes between two samples with "
            "probability (1 - exp(-2 rate dt)) / 2: ~0.5, i.e. random, for rates >> 50 Hz). "
            "The model stands every stop on an edge (the worst case); d is 0 whenever the "
            "wheel turns, and it never moves the wheel or the truth"
        ),
    )

    @property
    def counts_per_wheel_rev(self) -> float:
        return self.pulses_per_rev * self.gear_ratio * self.edges_per_pulse

    @model_validator(mode="after")
    def _initial_count_fits(self) -> Self:
        if self.initial_count >= 1 << self.counter_bits:
            raise ValueError(
                f"initial_count {self.initial_count} does not fit in {self.counter_bits} bits"
            )
        return self


class SlipParams(_Frozen):
    """Longitudinal slip of the rear wheels: wheel travel = ground travel x (1 + s).

    s = traction_per_mps2 * dv/dt + speed_per_mps * |v|                 (both wheels)
        +- 0.5 * (lateral_per_mps2 * a_y + lateral_quadratic_per_mps2_sq * a_y |a_y|)
        + Ornstein-Uhlenbeck noise (per wheel) + slip bursts (events)

    where a_y = v * omega is the lateral acceleration of the rear axle and the + sign
    goes to the inner (unloaded) wheel, so odometry under-reads every turn. The robot
    assumed for the figures: 4 kg (chassis, battery and a notebook PC), half of it on
    the rear axle, centre of gravity 80 mm high, W = 160 mm. Physics behind each term:

    - traction (assumption): drive force m dv/dt over a longitudinal slip stiffness of
      ~10 per unit load (rubber on a smooth floor): ~1 % slip per m/s^2.
    - speed (assumption, small): rolling resistance and drag grow with speed.
    - lateral (physical estimate, not tuned): load transfer m_r a_y h / W = 1.0 N per
      m/s^2 on each rear wheel's 9.8 N; a rubber tyre with a foam insert (~10 N/mm)
      deflects 0.1 mm more (outer) or less (inner) per m/s^2, and the effective rolling
      radius moves by ~1/3 of the deflection: +-0.1 % per m/s^2, i.e. an inner-minus-
      outer difference of 0.002 per m/s^2.
    - lateral quadratic (calibrated): the unloaded inner wheel's drive slip, which grows
      with the falling load and with the cornering drag (itself ~a_y^2); modelled as
      a_y |a_y|. At the paper's 1.53 m/s^2 (phi 10 deg, 1.5 m/s) it is 0.20 %, about
      65 % of the linear term; at 0.34 m/s^2 (phi 5, 1.0 m/s) 0.01 %.
    - noise (assumption): floor texture and dust, per wheel, std 0.05 %, 0.5 s.
    - bursts (assumption): a wheel briefly breaking traction (dust patch, a polished
      tile) while cornering: Poisson with a rate per wheel of ``burst_rate_per_s`` x
      (|a_y| / 1.5 m/s^2)^2 (friction demand), 2-6 % extra slip for 0.1-0.3 s, i.e.
      0.3-2.7 cm of extra travel on one wheel at 1.5 m/s. Each is a :class:`SlipEvent`.
    """

    traction_per_mps2: float = Field(default=0.01, description="slip ratio per m/s^2")
    speed_per_mps: float = Field(default=0.0005, description="slip ratio per m/s")
    lateral_per_mps2: float = Field(
        default=0.002, description="inner-minus-outer slip ratio per m/s^2 of a_y"
    )
    lateral_quadratic_per_mps2_sq: float = Field(
        default=0.00085, description="inner-minus-outer slip ratio per (m/s^2)^2 of a_y"
    )
    noise_sigma: float = Field(default=0.0005, ge=0.0, description="stationary std of s")
    noise_tau_s: float = Field(default=0.5, gt=0.0, description="correlation time, s")
    burst_rate_per_s: float = Field(
        default=0.05,
        ge=0.0,
        description="slip-burst rate per wheel at burst_lat_accel_ref_mps2, 1/s",
    )
    burst_lat_accel_ref_mps2: float = Field(default=1.5, gt=0.0)
    burst_exponent: float = Field(
        default=2.0, ge=0.0, description="burst rate grows as (|a_y| / ref)^exponent"
    )
    burst_min_speed_mps: float = Field(default=0.2, ge=0.0, description="no bursts below")
    burst_slip_min: float = Field(default=0.02, ge=0.0, description="extra slip ratio, min")
    burst_slip_max: float = Field(default=0.06, ge=0.0, description="extra slip ratio, max")
    burst_duration_min_s: float = Field(default=0.1, gt=0.0)
    burst_duration_max_s: float = Field(default=0.3, gt=0.0)

    @model_validator(mode="after")
    def _ranges(self) -> Self:
        _check_range(self, "burst_slip_min", "burst_slip_max")
        _check_range(self, "burst_duration_min_s", "burst_duration_max_s")
        return self


class BumpParams(_Frozen):
    """Bumps and cracks (tile joints, cable covers, grit): a short burst of extra or
    missing wheel travel on one wheel (climbing a joint lengthens the path, a wheel hop
    spins or skids), triggered per metre travelled (Poisson). Magnitude: a random sign
    times U(extra_travel_min_m, extra_travel_max_m), spread over U(duration) (assumption:
    1-3 mm on a tiled lobby floor, one joint every ~20 m of travel per wheel)."""

    rate_per_m: float = Field(default=0.05, ge=0.0, description="bumps per metre per wheel")
    extra_travel_min_m: float = Field(default=0.001, ge=0.0)
    extra_travel_max_m: float = Field(default=0.003, ge=0.0)
    duration_min_s: float = Field(default=0.02, gt=0.0)
    duration_max_s: float = Field(default=0.06, gt=0.0)

    @model_validator(mode="after")
    def _ranges(self) -> Self:
        _check_range(self, "extra_travel_min_m", "extra_travel_max_m")
        _check_range(self, "duration_min_s", "duration_max_s")
        return self


def _check_range(model: BaseModel, low: str, high: str) -> None:
    if getattr(model, low) > getattr(model, high):
        raise ValueError(f"{low} ({getattr(model, low)}) exceeds {high} ({getattr(model, high)})")


class GyroParams(_Frozen):
    """Yaw-rate gyro like the Murata ENV-05A (analog output), mounted at the rear-axle
    centre (paper), sensitive axis body z.

    Output volts = zero_rate_v + scale_factor_v_per_dps * (omega (1 + k) + bias + noise),
    omega in deg/s, then clipped to the sensor's +-range_dps swing.
    """

    scale_factor_v_per_dps: float = Field(
        default=0.0222, gt=0.0, description="22.2 mV/(deg/s) (datasheet typical)"
    )
    zero_rate_v: float = Field(default=2.5, description="nominal zero-rate output, V (datasheet)")
    range_dps: float = Field(default=80.0, gt=0.0, description="+-80 deg/s (datasheet)")
    scale_factor_residual_sigma: float = Field(
        default=0.003,
        ge=0.0,
        description=(
            "per-run scale-factor error std (assumption: residual after a turntable "
            "calibration of the nominal 22.2 mV/(deg/s))"
        ),
    )
    turn_on_bias_dps: float = Field(
        default=0.0,
        description=(
            "fixed part of the zero-rate offset, deg/s, added to the per-run draw below "
            "(0 by default: a zero-mean spread over runs; a scenario sets e.g. 0.35 with "
            "the spread 0 to test a known bias)"
        ),
    )
    turn_on_bias_sigma_dps: float = Field(
        default=0.5,
        ge=0.0,
        description=(
            "per-run zero-rate offset relative to the nominal 2.5 V, deg/s (assumption: "
            "11 mV; the datasheet zero-rate voltage tolerance is far wider, posd takes the "
            "bias at rest)"
        ),
    )
    bias_random_walk_dps_per_sqrt_s: float = Field(
        default=0.01,
        ge=0.0,
        description=(
            "bias random walk, (deg/s)/sqrt(s) (assumption, consistent with Barshan & "
            "Durrant-Whyte's 5-15 deg/min drift over minutes)"
        ),
    )
    noise_density_dps_per_sqrt_hz: float = Field(
        default=0.05,
        ge=0.0,
        description=(
            "white rate noise, (deg/s)/sqrt(Hz) (assumption), as IEEE Std 952 defines it: "
            "the integrated angle is a random walk of variance N^2 t (ARW 60 x 0.05 = "
            "3 deg/sqrt(h)), Allan deviation N / sqrt(tau)"
        ),
    )
    filter_order: int = Field(default=2, ge=1, description="Butterworth order (paper)")
    filter_cutoff_hz: float = Field(default=30.0, gt=0.0, description="-3 dB (paper)")


class AccelParams(_Frozen):
    """2-axis accelerometer like the ADXL202 at the front-axle centre (paper); axes body x/y.

    Output volts = zero_g_v + sensitivity_v_per_g * (f / g + bias + noise), f the specific
    force at the lever arm, then clipped to the +-range_g swing.
    """

    sensitivity_v_per_g: float = Field(default=0.312, gt=0.0, description="at 5 V (datasheet)")
    zero_g_v: float = Field(default=2.5, description="nominal 0 g output, Vs/2 (datasheet)")
    range_g: float = Field(default=2.0, gt=0.0, description="+-2 g (datasheet)")
    turn_on_bias_sigma_g: float = Field(
        default=0.02,
        ge=0.0,
        description=(
            "per-run 0 g offset relative to 2.5 V, g (assumption: 20 mg std - the "
            "datasheet's initial 0 g spread is wider; an installed unit is trimmed once)"
        ),
    )
    bias_random_walk_g_per_sqrt_s: float = Field(
        default=0.0003,
        ge=0.0,
        description=(
            "bias random walk, g/sqrt(s) (assumption: ~1 mg in 12 s, the 2 mg/degC "
            "datasheet drift over a fraction of a degree of self-heating)"
        ),
    )
    noise_density_g_per_sqrt_hz: float = Field(
        default=200e-6,
        ge=0.0,
        description=(
            "200 ug/sqrt(Hz) (datasheet typical), as IEEE Std 1293 defines a density: the "
            "integrated specific force is a velocity random walk of variance N^2 t"
        ),
    )
    mount_pitch_rad: float = Field(
        default=0.0, description="nose-up tilt of the sensor: f_x += g sin(pitch)"
    )
    mount_roll_rad: float = Field(
        default=0.0, description="left-side-up tilt: f_y += g sin(roll) cos(pitch)"
    )
    filter_order: int = Field(default=4, ge=1, description="Butterworth order (paper)")
    filter_cutoff_hz: float = Field(default=30.0, gt=0.0, description="-3 dB (paper)")


class AmplifierParams(_Frozen):
    """Signal-range adaptation before the ADC (paper):
    v_pin = centre_v + gain (v - input_zero_v)."""

    gain: float = Field(gt=0.0)
    centre_v: float = Field(default=2.5, description="pin voltage at zero input, V")
    input_zero_v: float = Field(default=2.5, description="sensor voltage mapped to centre_v")


class AdcParams(_Frozen):
    """The UPP card's A/D converter (paper): 0-5 V, 10 bit, round to nearest, clipped."""

    bits: int = Field(default=10, ge=1, le=24)
    v_ref: float = Field(default=5.0, gt=0.0)

    @property
    def full_scale_code(self) -> int:
        return (1 << self.bits) - 1


class TimingParams(_Frozen):
    """Sampling: sample k is taken at t_ns = k * sample_period_ns (paper: 10 ms)."""

    sample_period_ns: int = Field(default=10_000_000, gt=0)
    substeps_per_sample: int = Field(
        default=10, ge=1, description="internal truth / analog rate = 1 kHz by default"
    )

    @model_validator(mode="after")
    def _divisible(self) -> Self:
        if self.sample_period_ns % self.substeps_per_sample:
            raise ValueError(
                f"sample_period_ns {self.sample_period_ns} is not a multiple of "
                f"substeps_per_sample {self.substeps_per_sample}"
            )
        return self

    @property
    def dt_s(self) -> float:
        return self.sample_period_ns * 1e-9

    @property
    def substep_ns(self) -> int:
        return self.sample_period_ns // self.substeps_per_sample

    @property
    def substep_s(self) -> float:
        return self.substep_ns * 1e-9


class SimulatorParams(_Frozen):
    """Everything the virtual robot needs besides a scenario and a seed."""

    geometry: GeometryParams = GeometryParams()
    encoder: EncoderParams = EncoderParams()
    slip: SlipParams = SlipParams()
    bumps: BumpParams = BumpParams()
    gyro: GyroParams = GyroParams()
    accel: AccelParams = AccelParams()
    gyro_amplifier: AmplifierParams = Field(
        default=AmplifierParams(gain=1.4),
        description=(
            "the gyro's whole +-80 deg/s (+-1.78 V) -> +-2.49 V at the pin, 0.157 deg/s "
            "per code (assumption)"
        ),
    )
    accel_x_amplifier: AmplifierParams = Field(
        default=AmplifierParams(gain=4.0),
        description=(
            "the sensor's whole +-2 g (+-0.624 V) -> +-2.50 V at the pin, 3.9 mg per code "
            "(assumption; the robot's own accelerations stay inside +-0.5 g)"
        ),
    )
    accel_y_amplifier: AmplifierParams = Field(
        default=AmplifierParams(gain=4.0), description="as accel_x_amplifier"
    )
    adc: AdcParams = AdcParams()
    timing: TimingParams = TimingParams()
    gravity_mps2: float = Field(default=STANDARD_GRAVITY_MPS2, gt=0.0)

    @classmethod
    def ideal(cls) -> SimulatorParams:
        """Every error and noise source zeroed: true radii and track equal the nominal
        ones, no slip, no bumps, no sensor bias, drift, noise or scale error. Only the
        quantisation of counters and ADC remains."""
        base = cls()
        return cls(
            geometry=base.geometry.model_copy(
                update={"track_true_m": base.geometry.track_nominal_m}
            ),
            encoder=base.encoder.model_copy(
                update={
                    "wheel_radius_left_m": base.encoder.wheel_radius_nominal_m,
                    "wheel_radius_right_m": base.encoder.wheel_radius_nominal_m,
                }
            ),
            slip=SlipParams(
                traction_per_mps2=0.0,
                speed_per_mps=0.0,
                lateral_per_mps2=0.0,
                lateral_quadratic_per_mps2_sq=0.0,
                noise_sigma=0.0,
                burst_rate_per_s=0.0,
            ),
            bumps=BumpParams(rate_per_m=0.0, extra_travel_min_m=0.0, extra_travel_max_m=0.0),
            gyro=GyroParams(
                scale_factor_residual_sigma=0.0,
                turn_on_bias_sigma_dps=0.0,
                bias_random_walk_dps_per_sqrt_s=0.0,
                noise_density_dps_per_sqrt_hz=0.0,
            ),
            accel=AccelParams(
                turn_on_bias_sigma_g=0.0,
                bias_random_walk_g_per_sqrt_s=0.0,
                noise_density_g_per_sqrt_hz=0.0,
            ),
        )

    # -- what the robot's configuration says (nominal), not the truth ------------------

    def nominal_counter_calibration(self) -> CounterCalibration:
        """Counts -> metres from the NOMINAL wheel radius."""
        enc = self.encoder
        return CounterCalibration.encoder(
            wheel_radius_m=enc.wheel_radius_nominal_m,
            pulses_per_rev=enc.pulses_per_rev,
            gear_ratio=enc.gear_ratio,
            edges_per_pulse=enc.edges_per_pulse,
        )

    def nominal_gyro_calibration(self) -> LinearCalibration:
        """ADC code -> rad/s with the nominal scale factor and the nominal zero (2.5 V)."""
        volts_per_rps = self.gyro.scale_factor_v_per_dps * 180.0 / math.pi
        return self._adc_calibration(
            self.gyro_amplifier, volts_per_rps, self.gyro.zero_rate_v, "rad/s"
        )

    def _accel_calibration(self, amp: AmplifierParams) -> LinearCalibration:
        volts_per_mps2 = self.accel.sensitivity_v_per_g / self.gravity_mps2
        return self._adc_calibration(amp, volts_per_mps2, self.accel.zero_g_v, "m/s^2")

    def _adc_calibration(
        self, amp: AmplifierParams, volts_per_unit: float, zero_v: float, unit: str
    ) -> LinearCalibration:
        """The sensor's zero output ``zero_v`` through the amplifier is the pin's zero."""
        zero_pin_v = amp.centre_v + amp.gain * (zero_v - amp.input_zero_v)
        return LinearCalibration.adc(
            bits=self.adc.bits,
            v_ref=self.adc.v_ref,
            volts_per_unit=volts_per_unit,
            zero_volts=zero_pin_v,
            gain=amp.gain,
            unit=unit,
        )

    def nominal_accel_x_calibration(self) -> LinearCalibration:
        """ADC code -> m/s^2 (body x) with the nominal 312 mV/g and 2.5 V zero."""
        return self._accel_calibration(self.accel_x_amplifier)

    def nominal_accel_y_calibration(self) -> LinearCalibration:
        """ADC code -> m/s^2 (body y) with the nominal 312 mV/g and 2.5 V zero."""
        return self._accel_calibration(self.accel_y_amplifier)

    def nominal_geometry(self) -> VehicleGeometry:
        """Nominal wheelbase, nominal track and the accelerometer lever arm."""
        geo = self.geometry
        return VehicleGeometry(
            wheelbase_m=geo.wheelbase_m,
            track_m=geo.track_nominal_m,
            accel_lever_arm_m=geo.accel_lever_arm_m,
        )
