"""The paper's error-model ("indirect feedback") Kalman filter, Eqs. 10-12.

Three sensors keep dead-reckoning solutions of their own: the rear-wheel odometry
(x_e, y_e, theta_e; Eq. 1/2), the gyro heading (theta_g; Eq. 5) and the accelerometer
speed and position (v_a, x_a, y_a; Eq. 7). The filter's state (Eq. 10) is not the pose
but the *errors* of those solutions and of the sensors themselves (Eqs. 4, 6, 9; layout
in :mod:`fusion.models`). Measurements are differences between solutions, in which the
unknown true motion cancels:

- Eq. 11: y1 = theta_e - theta_g = d_theta_e - d_theta_g + v1
- Eq. 12: y2 = x_e - x_a = dx_e - dx_a + v2, y3 = y_e - y_a = dy_e - dy_a + v3
  (the paper's "dx_g" in y2 is a typo for the accelerometer's dx_a).

"Feedback": after each update the estimated errors are removed from the solutions and
added to the sensor calibrations (wheel scale factors, track width, biases), and the
error state is reset to zero, so the linearisation stays about the corrected solution.
The fused pose is the corrected odometry position with the corrected gyro heading.

Design choices where the paper is vague, each argued in its module:
- Eq. 4 signs and scale-factor wheel errors: :mod:`fusion.models.odometry`.
- Eq. 6's two indistinguishable random walks merged into one bias: :mod:`fusion.models.gyro`.
- Eq. 9's heading and units, the lever arm: :mod:`fusion.models.accelerometer`.
- Initial covariance: the three solutions start from the same known pose, so their
  initial errors are the *same* numbers; P0 carries that full correlation (otherwise the
  first Eq. 11 update would "learn" a heading difference that does not exist).
- Update rate: the Eq. 11/12 differences are cumulative quantities whose quantisation
  error is correlated from tick to tick; fusing them at 100 Hz would count the same
  quantisation error ten times. They are fused every ``update_period_s`` (0.1 s).
- Aids beyond Eqs. 11-12, documented as such:
  * zero-velocity update at rest: the speed is zero, the compensated gyro rate and the
    accelerometer's specific force are the biases (this is what makes the paper's
    "bias drift estimation" possible from a 2 s stop);
  * lateral aid in motion: a_y = v omega + L domega/dt at the front axle, which observes
    the accelerometer's lateral bias and, in turns, the common wheel scale factor
    (the only handle on eps_r + eps_l besides Eq. 12's double integration).
- Change detection (:mod:`fusion.change_detection`): a failed chi-square gate on Eq. 11
  is attributed to the wheels (a bump or slip moves one wheel's count; a gyro does not
  jump); the encoders are de-weighted (their noise inflated by ``deweight_factor``) until
  the innovations pass the gate again, and the odometry heading's variance is inflated
  by the innovation so that the update absorbs the jump into d_theta_e instead of into
  the biases. A CUSUM on the same innovations flags sustained slip the same way.

The filter core is pure: :func:`step` maps (FilterState, SensorFrame) to (FilterState,
FusionOutput) using :func:`fusion.kalman.predict` and :func:`fusion.kalman.update`;
:class:`ErrorModelFilter` is a thin stateful wrapper.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, TypedDict

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from fusion import kalman, plausibility
from fusion.change_detection import (
    BOUND_PRIOR_UPDATES,
    SHAPE_BEFORE_UPDATES,
    SHAPE_UPDATES,
    AlarmStatistics,
    ChangeEvent,
    CusumState,
    OpenEvents,
    alarm_step,
    applied_offset_gain,
    cusum_step,
    step_or_ramp,
)
from fusion.errors import InvalidInputError
from fusion.kalman import UpdateStatus
from fusion.models import STATE_NAMES
from fusion.models import StateIndex as S
from fusion.models import accelerometer as accel_model
from fusion.models import gyro as gyro_model
from fusion.models import odometry as odometry_model
from fusion.signal_delay import paper_chain_delay_s
from fusion.types import Pose2D, SensorFrame, VehicleGeometry

Array = NDArray[np.float64]

DEG = math.pi / 180.0


class ErrorModelParams(BaseModel):
    """Settings of the error-model filter (the ``[fusion]`` table of a config).

    Defaults are sensor and vehicle *specifications*, not fits to any run: the gyro and
    accelerometer noise from the ENV-05A / ADXL202 data sheets through a 10-bit ADC,
    wheel slip as a fraction of distance, tolerances of a hand-measured RC car. The same
    settings serve another vehicle with only geometry and resolution changed.

    Two defaults were changed after a first run on the comma2k19 drive, for reasons that
    the filter's own output shows without any ground truth (recorded here so that the
    choice can be audited):

    - the track's tolerance 3 % -> 1 %: with 3 % the track correction walked to +14 %
      of the RAV4's track (4.5 sigma, and physically impossible: the contact patches move
      by less than half a tyre width) on a nearly straight road, where the track only
      scales the tiny right-left wheel difference; the estimate then turned every curve
      wrong. A track from a spec sheet or measured between tyre centre lines is good to
      ~1 %. On the virtual robot the change makes no difference (4.2/2.7/5.0 cm). That
      tolerance is the vehicle's, not the filter's: it moved to ``[vehicle]
      track_sigma_fraction`` (:class:`fusion.types.VehicleGeometry`), where a skid-steer
      states the much wider tolerance of its effective track.
    - ``lateral_aid`` off: its gyro-bias row is -v, so at highway speed it ties the gyro
      bias to the lateral accelerometer, whose bias there includes the road's bank
      angle; the filter's bias then disagreed with a sensor-only least-squares fit of the
      gyro-minus-wheels heading rate (bench.real's observability section) by 0.3 deg/s.
      On the virtual robot it brought nothing measurable (4.1/2.7/5.1 cm with it vs
      4.2/2.7/5.0 without), since the 10-bit accelerometer's rounding bias swamps the
      wheel-scale signal it was meant to observe.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    # Bounds (every float also finite, allow_inf_nan=False): each upper bound lies far
    # beyond any real sensor or vehicle and well inside what the filter's arithmetic
    # (squares of sigmas, products in the covariance) can carry without overflow.
    update_period_s: float = Field(
        0.1,
        gt=0.0,
        le=10.0,
        allow_inf_nan=False,
        description="period of Eq. 11/12 updates, s; at most 10 s (longer, the doubly "
        "integrated accelerometer of Eq. 12 drifts by metres between updates)",
    )
    gate_probability: float = Field(
        0.999,
        gt=0.5,
        lt=1.0,
        allow_inf_nan=False,
        description="chi-square gate: 1 false rejection per 1000 clean updates (on the virtual "
        "robot no false alarm in 20 x 3 runs; one event in the 60 s comma2k19 drive)",
    )
    # initial uncertainty (1 sigma)
    initial_position_sigma_m: float = Field(
        0.001, gt=0.0, le=100.0, allow_inf_nan=False, description="m; at most 100 m"
    )
    initial_heading_sigma_rad: float = Field(
        0.001,
        gt=0.0,
        le=math.pi,
        allow_inf_nan=False,
        description="rad; at most pi (beyond it the heading is unknown and the linearised "
        "error model meaningless)",
    )
    wheel_scale_sigma: float = Field(
        0.004,
        gt=0.0,
        le=0.5,
        allow_inf_nan=False,
        description="wheel radius tolerance, 1: +-0.25 mm on a 66 mm tyre; at most 0.5",
    )
    gyro_bias_sigma_rps: float = Field(
        2.0 * DEG,
        gt=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="turn-on bias, rad/s; at most 1 rad/s (57 deg/s; MEMS parts: < 10 deg/s)",
    )
    accel_bias_sigma_mps2: float = Field(
        0.5,
        gt=0.0,
        le=10.0,
        allow_inf_nan=False,
        description="0 g offset, m/s^2; at most 10 m/s^2 (1 g)",
    )
    initial_speed_sigma_mps: float = Field(
        0.01, gt=0.0, le=100.0, allow_inf_nan=False, description="m/s; at most 100 m/s"
    )
    # process noise
    wheel_variance_per_m: float = Field(
        1e-6,
        gt=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="wheel distance error variance per metre, m^2/m; at most 1 (1 m rms per m)",
    )
    traction_slip_per_mps2: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="slip ratio per m/s^2 of forward acceleration; at most 1 (100 % per m/s^2)",
    )
    lateral_slip_per_mps2: float = Field(
        0.002,
        ge=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="inner-minus-outer slip ratio per m/s^2 of lateral acceleration; at most 1",
    )
    slip_correlation_m: float = Field(
        0.5,
        gt=0.0,
        le=1000.0,
        allow_inf_nan=False,
        description="distance a slip persists, m; at most 1 km",
    )
    wheel_scale_rw: float = Field(
        1e-5, ge=0.0, le=0.1, allow_inf_nan=False, description="scale random walk, 1/sqrt(s); <=0.1"
    )
    track_rw_m: float = Field(
        1e-5, ge=0.0, le=0.1, allow_inf_nan=False, description="track random walk, m/sqrt(s); <=0.1"
    )
    gyro_rate_noise_density: float = Field(
        0.05 * DEG,
        gt=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="white rate noise (ARW), rad/s/sqrt(Hz): ENV-05 class; at most 1 "
        "(57 deg/s/sqrt(Hz), 1000x the noisiest MEMS gyro)",
    )
    gyro_resolution_rps: float = Field(
        5.0 / 1024 / (0.0222 * 1.4) * DEG,
        gt=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="one ADC code, rad/s: 10 bit over 5 V, 22.2 mV/(deg/s), amplifier x1.4; "
        "at most 1 rad/s (57 deg/s per code: a gyro of a few codes)",
    )
    gyro_bias_rw: float = Field(
        1.75e-4,
        ge=0.0,
        le=0.1,
        allow_inf_nan=False,
        description="bias random walk, rad/s/sqrt(s): 0.01 (deg/s)/sqrt(s), the 5-15 deg/min "
        "drift Barshan & Durrant-Whyte (1995) measured on a Gyrostar; at most 0.1",
    )
    gyro_scale_sigma: float = Field(
        0.003,
        gt=0.0,
        le=0.5,
        allow_inf_nan=False,
        description="scale error left by a turntable calibration, 1; at most 0.5",
    )
    gyro_scale_rw: float = Field(
        1e-5, ge=0.0, le=0.1, allow_inf_nan=False, description="scale random walk, 1/sqrt(s); <=0.1"
    )
    accel_noise_density: float = Field(
        200e-6 * 9.80665,
        gt=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="white noise, m/s^2/sqrt(Hz): ADXL202 200 ug/sqrt(Hz); at most 1 "
        "(100 mg/sqrt(Hz), 500x the ADXL202)",
    )
    accel_resolution_mps2: float = Field(
        5.0 / 1024 / (0.312 * 4.0) * 9.80665,
        gt=0.0,
        le=10.0,
        allow_inf_nan=False,
        description="one ADC code, m/s^2: 10 bit over 5 V, 312 mV/g, amplifier x4; at most "
        "10 m/s^2 (1 g per code)",
    )
    accel_bias_rw: float = Field(
        3e-3,
        ge=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="bias drift, m/s^2/sqrt(s): ADXL202's 2 mg/degC over self-heating; at most 1",
    )
    anti_alias_bandwidth_hz: float = Field(
        30.0,
        gt=0.0,
        le=10000.0,
        allow_inf_nan=False,
        description="noise bandwidth ahead of the ADC (the paper's 30 Hz filters); at most "
        "10 kHz (a MEMS sensor's own bandwidth)",
    )
    # measurement noise
    wheel_resolution_m: float = Field(
        2 * math.pi * 0.033 / 2000,
        gt=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="distance per count, m: 66 mm wheel, 500 P/R counted x4 (or speed step x dt); "
        "at most 1 m",
    )
    heading_noise_floor_rad: float = Field(
        2e-4, gt=0.0, le=math.pi, allow_inf_nan=False, description="rad; at most pi"
    )
    position_noise_floor_m: float = Field(
        5e-4, gt=0.0, le=100.0, allow_inf_nan=False, description="m; at most 100 m"
    )
    accelerometer_corrects_odometry: bool = Field(
        False, description="let Eq. 12 update the odometry's states (see _CONSIDER_IN_EQ12_*)"
    )
    consider_gyro_scale: bool = Field(
        True,
        description="carry the gyro scale residual as a consider (Schmidt) state",
    )
    gyro_delay_s: float = Field(
        default_factory=lambda: paper_chain_delay_s(2),
        ge=0.0,
        lt=2.0,
        allow_inf_nan=False,
        description="group delay of the gyro's anti-alias filter and prefilter, s; below 2 s "
        "(as wheel_delay_s)",
    )
    accel_delay_s: float = Field(
        default_factory=lambda: paper_chain_delay_s(4),
        ge=0.0,
        lt=2.0,
        allow_inf_nan=False,
        description="group delay of the accelerometer's anti-alias filter and prefilter, s; "
        "below 2 s (as wheel_delay_s)",
    )
    lateral_aid: bool = Field(
        False, description="fuse a_y = v omega + L domega/dt (off by default: see docstring)"
    )
    lateral_sigma_mps2: float = Field(
        0.05,
        gt=0.0,
        le=100.0,
        allow_inf_nan=False,
        description="lateral aid model error (sideslip, roll), m/s^2; at most 100",
    )
    lateral_min_speed_mps: float = Field(
        0.2, ge=0.0, le=100.0, allow_inf_nan=False, description="m/s; at most 100 m/s"
    )
    wheel_delay_s: float = Field(
        0.0,
        ge=0.0,
        lt=2.0,
        allow_inf_nan=False,
        description="latency of the wheel distances behind the tick, s (a controller or bus "
        "that stamps its odometry late); Eq. 11 compares them with the gyro heading of then",
    )
    heading_noise_adaptation_updates: int = Field(
        100,
        ge=0,
        le=1_000_000,
        description="memory, in Eq. 11 updates, of the wheels' heading-noise scale learnt "
        "from Eq. 11's innovations (0: off); see adapt_heading_noise_scale; at most 10^6",
    )
    turn_heading_noise: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="the wheels' heading error per root radian turned, rad/sqrt(rad), before "
        "adaptation (rolling tyres; a skid-steer scrubs ~10x that); see adapt_heading_noise_scale; "
        "at most 1",
    )
    turn_min_rate_rps: float = Field(
        0.05,
        gt=0.0,
        le=10.0,
        allow_inf_nan=False,
        description="an update period turning faster than this on average is a turn; <= 10 rad/s",
    )
    heading_noise_scale_max: float = Field(
        1e4,
        ge=1.0,
        le=1e8,
        allow_inf_nan=False,
        description="largest factor on the wheels' modelled heading noise; at most 1e8",
    )
    # zero-velocity detection
    rest_min_s: float = Field(
        0.2,
        gt=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description="wheels quiet this long = at rest; at most 1 h",
    )
    stopped_encoder_min_speed_mps: float = Field(
        0.1,
        gt=0.0,
        le=100.0,
        allow_inf_nan=False,
        description="a wheel that reads no motion while the other wheel and the gyro say it "
        "rolls at least this fast has a stopped encoder and is left out (see "
        "_stopped_encoder; 0.1 m/s, ten times rest_speed_mps); a wheel-speed signal that "
        "reads 0 below a higher speed (a bus sensor's dead band) needs that speed here; at "
        "most 100 m/s",
    )
    rest_speed_mps: float = Field(
        0.01,
        gt=0.0,
        le=10.0,
        allow_inf_nan=False,
        description="a wheel slower than this (per tick, and on average over the quiet "
        "run) counts as standing: encoders that dither by a count, bus speeds that flicker "
        "by a code; see detect_rest; at most 10 m/s",
    )
    rest_max_rate_rps: float = Field(
        0.1,
        gt=0.0,
        le=10.0,
        allow_inf_nan=False,
        description="compensated gyro rate at rest; at most 10 rad/s",
    )
    rest_settle_s: float = Field(
        0.1,
        ge=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description="the first quiet ticks left out of the zero-velocity update: the last "
        "of the braking (below a count per tick) and the inertial sensors' filter delay; "
        "at most 1 h",
    )
    wheel_hold_s: float = Field(
        1.0,
        gt=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description="invalid wheel samples are bridged with the last speeds this long; "
        "after it the dead reckoning stops and the position uncertainty grows; at most 1 h",
    )
    # change detection
    deweight_factor: float = Field(
        100.0, ge=1.0, le=1e8, allow_inf_nan=False, description="at most 1e8"
    )
    event_clear_updates: int = Field(
        5, ge=1, le=1_000_000, description="passing updates to end an event; at most 10^6"
    )
    cusum_drift_k: float = Field(0.5, ge=0.0, le=1e3, allow_inf_nan=False, description="<= 1e3")
    cusum_threshold_h: float = Field(
        12.0, gt=0.0, le=1e6, allow_inf_nan=False, description="at most 1e6"
    )
    # alarms (what is reported; the gate and the CUSUM above only steer the fusion)
    alarm_rate_per_min: float = Field(
        0.02,
        gt=0.0,
        le=60.0,
        allow_inf_nan=False,
        description="false alarms per minute of each alarm test on normal data (issue 18: "
        "at most 0.1 per minute in all; the few tests of Eq. 11 at 0.02 each stay under it); "
        "per update alpha = rate x update_period_s / 60 s; see fusion.change_detection; at "
        "most 60 (one a second)",
    )
    alarm_arm_updates: int = Field(
        100,
        ge=0,
        le=1_000_000,
        description="Eq. 11 updates in motion the alarm statistics learn from before they "
        "may fire (100 = 10 s of motion, as heading_noise_adaptation_updates: the time to "
        "learn the innovations' scale and the first of their tail); at most 10^6",
    )
    alarm_memory_updates: int = Field(
        3000,
        ge=10,
        le=10_000_000,
        description="memory of the alarm statistics, in updates (3000 = 5 min of motion: "
        "long enough to hold a few tens of tail exceedances at 1 %); at most 10^7",
    )


class Calibration(NamedTuple):
    """Sensor calibrations learnt by feedback (added to the nominal ones).

    wheel_scale_*: measured distance = (1 + scale) x true distance.
    track_correction_m: W_est = W_nominal + track_correction_m.
    gyro_bias_rps, accel_bias_*: subtracted from the measurements.
    gyro_scale: measured rate = (1 + gyro_scale) x true rate + bias.
    """

    wheel_scale_left: float = 0.0
    wheel_scale_right: float = 0.0
    track_correction_m: float = 0.0
    gyro_bias_rps: float = 0.0
    accel_bias_x_mps2: float = 0.0
    accel_bias_y_mps2: float = 0.0
    gyro_scale: float = 0.0


class Solutions(NamedTuple):
    """Each sensor's own dead-reckoning solution (navigation frame, m, rad, m/s)."""

    x_e: float
    y_e: float
    theta_e: float
    theta_g: float
    v_a: float
    x_a: float
    y_a: float


class PeriodAccumulator(NamedTuple):
    """Sums over the current update period (for the averaged aids)."""

    ticks: int = 0
    rest_ticks: int = 0  # ticks of this period with the wheels quiet (at rest or about to be)
    sum_lateral_residual: float = 0.0  # a_y - b_ay - (v omega + L domega/dt)
    sum_speed: float = 0.0
    sum_yaw_rate: float = 0.0
    sum_right_speed: float = 0.0
    sum_left_speed: float = 0.0
    sum_gyro_rate: float = 0.0  # compensated gyro rate
    sum_accel_x: float = 0.0  # compensated specific force x (no lever arm)
    sum_accel_y: float = 0.0
    lateral_ticks: int = 0
    accel_ticks: int = 0
    gyro_ticks: int = 0


class VotePeriod(NamedTuple):
    """One update period's raw sums over its steady ticks (:func:`_alarm_evidence`) and
    the calibration in force over them, which :func:`_witness_sums` applies, or another
    period's."""

    ticks: int = 0
    yaw_rps: float = 0.0  # sum of the raw gyro rate, rad/s
    left_mps: float = 0.0  # sums of the raw wheel speeds, m/s
    right_mps: float = 0.0
    accel_rps: float = 0.0  # sum of a_y / v, rad/s
    inv_speed: float = 0.0  # sum of 1 / v, s/m
    transfer: float = 0.0  # sum of v^2 omega, m^2/s^3
    gyro_scale: float = 0.0  # the calibration: s_g
    scale_left: float = 0.0  # eps_l, eps_r
    scale_right: float = 0.0
    track_m: float = 1.0  # the compensated track, m
    accel_bias_y_mps2: float = 0.0  # the accelerometer's learnt lateral bias, m/s^2
    transfer_gain: float = 0.0  # the load-transfer factor c that Eq. 11's alarm applied


def _witness_sums(period: VotePeriod, held: VotePeriod) -> tuple[float, float]:
    """A period's sums of (gyro - a_y / v) and (wheels - a_y / v), rad/s, compensated with
    ``held``'s calibration: the gyro through its scale, the wheels through their scales
    and the track less the load transfer c v^2 omega, a_y less its lateral bias (a bias
    over v changes with the speed; the level before a change must not)."""
    unbias = held.accel_bias_y_mps2 * period.inv_speed
    gyro = period.yaw_rps / (1.0 + held.gyro_scale) - period.accel_rps + unbias
    turn = (
        period.right_mps / (1.0 + held.scale_right) - period.left_mps / (1.0 + held.scale_left)
    ) / held.track_m
    wheels = turn - period.accel_rps + unbias - held.transfer_gain * period.transfer
    return gyro, wheels


class AlarmEvidence(NamedTuple):
    """What the alarms need beyond Eq. 11's innovation, summed per tick over the update
    period (the three run counters carry over periods), see :func:`_heading_alarm`."""

    travel_left_m: float = 0.0  # |raw wheel increments|, m
    travel_right_m: float = 0.0
    along_m: float = 0.0  # the wheels' mean travel less the accelerometer speed's, m
    along_ticks: int = 0
    vote_ticks: int = 0  # steady ticks in motion with every sensor valid
    vote_gyro_rps: float = 0.0  # sum of (gyro - a_y / v), rad/s
    vote_wheels_rps: float = 0.0  # sum of (wheels' turn rate - a_y / v), rad/s
    left_still_ticks: int = 0  # ticks in a row the left wheel read no motion, the right did
    right_still_ticks: int = 0
    gyro_frozen_ticks: int = 0  # ticks in a row the gyro value did not move
    last_yaw_rate: float = math.nan  # the last valid frame's (prefiltered) yaw rate, rad/s
    gyro_step_rps: float = 0.0  # the largest one-tick change of the gyro value this period
    gyro_step_sign: float = 0.0  # its sign
    previous_gyro_step_rps: float = 0.0  # ... and the previous period's, with its sign
    previous_gyro_step_sign: float = 0.0
    previous_along_m: float = math.nan  # the previous period's along_m, if it had every tick
    previous_along_ticks: int = 0
    recent_innovations: tuple[float, ...] = ()  # Eq. 11's last SHAPE_UPDATES in motion, rad
    recent_votes: tuple[VotePeriod, ...] = ()  # the same periods' raw vote sums, each with
    # the calibration it was compensated with (see _baseline_vote)
    vote_inv_speed: float = 0.0  # sum of 1 / v over the vote's ticks, s/m
    vote_yaw_rps: float = 0.0  # sum of the raw gyro rate, rad/s
    vote_left_mps: float = 0.0  # sums of the raw wheel speeds (increment / dt), m/s
    vote_right_mps: float = 0.0
    vote_accel_rps: float = 0.0  # sum of a_y / v (raw a_y), rad/s
    vote_transfer: float = 0.0  # sum of v^2 omega (the load-transfer input), m^2/s^3
    slow_votes: tuple[float, float] = (math.nan, math.nan)  # recent_votes' per-tick means,
    # averaged over plausibility.VOTE_SLOW_TAU_S (see _excursion_vote)

    def next_period(self) -> AlarmEvidence:
        """The run counters and the recent periods only (a new update period)."""
        return AlarmEvidence(
            left_still_ticks=self.left_still_ticks,
            right_still_ticks=self.right_still_ticks,
            gyro_frozen_ticks=self.gyro_frozen_ticks,
            last_yaw_rate=self.last_yaw_rate,
            previous_gyro_step_rps=self.gyro_step_rps,
            previous_gyro_step_sign=self.gyro_step_sign,
            previous_along_m=self.along_m,
            previous_along_ticks=self.along_ticks,
            recent_innovations=self.recent_innovations,
            recent_votes=self.recent_votes,
            slow_votes=self.slow_votes,
        )


class RestAccumulator(NamedTuple):
    """Raw sensor sums over the quiet ticks not yet fused by a zero-velocity update
    (from ``rest_settle_s`` into a quiet run, so that most of the detection window
    counts too: a 1 s stop gives ~0.8 s of data rather than 0.6 s). Raw: the
    calibration may change at an update inside the run; the update subtracts the
    calibration of its own time."""

    ticks: int = 0
    gyro_ticks: int = 0
    accel_ticks: int = 0
    sum_yaw_rate: float = 0.0  # rad/s
    sum_accel_x: float = 0.0  # m/s^2
    sum_accel_y: float = 0.0
    confirmed: bool = False  # the run became a stop (at_rest)


_NO_REST = RestAccumulator()


_NO_SIGNATURE = np.zeros(S.SIZE)
_NO_SIGNATURE.flags.writeable = False


class FilterState(NamedTuple):
    """Everything the filter carries from one tick to the next (immutable; named tuples
    rather than frozen dataclasses here because they are rebuilt every tick and a tuple
    is built five times faster)."""

    t_ns: int
    solutions: Solutions
    calibration: Calibration
    P: Array
    still_s: float = 0.0  # how long both wheels have shown no motion
    at_rest: bool = False
    last_yaw_rate: float = 0.0
    last_left_speed: float = 0.0
    last_right_speed: float = 0.0
    last_accel_x: float = 0.0
    last_accel_y: float = 0.0
    period: PeriodAccumulator = PeriodAccumulator()
    cusum: CusumState = CusumState()
    open_events: OpenEvents = OpenEvents()
    clear_streak: int = 0
    ticks: int = 0
    sensors_ok: tuple[bool, bool, bool] = (True, True, True)  # wheels, gyro, accelerometer
    wheel_event_open: bool = False  # a wheel_slip / sustained_wheel_slip event is open
    heading_delay_s: float = 0.0  # how far the gyro heading trails the wheels, s
    heading_noise_scale: float = 1.0  # factor on the wheels' modelled heading noise
    turn_noise_scale: float = 1.0  # factor on their heading noise per radian turned
    heading_noise_updates: int = 0  # Eq. 11 updates the straight scale has learnt from
    turn_noise_updates: int = 0  # ... and the turn scale
    rest_net_left_m: float = 0.0  # net wheel travel over the current quiet run, m
    rest_net_right_m: float = 0.0
    wheels_invalid_s: float = 0.0  # how long the wheel samples have been invalid, s
    blind_speed_mps: float = 0.0  # the speed when the dead reckoning stopped, m/s
    plausibility: plausibility.PlausibilityState = plausibility.PlausibilityState()
    rest: RestAccumulator = _NO_REST  # quiet ticks awaiting the zero-velocity update
    held_left_m: float = 0.0  # the last tick at rest's wheel travel, held back, m
    held_right_m: float = 0.0
    # the gate's verdicts (wheel_slip, sustained_wheel_slip, gyro_bias_change): internal,
    # they steer the de-weighting; what is reported is the alarm's (open_events)
    suspicion: OpenEvents = OpenEvents()
    heading_alarm: AlarmStatistics = AlarmStatistics()
    alarm_clear: int = 0  # Eq. 11 updates in a row without an alarm
    alarm_evidence: AlarmEvidence = AlarmEvidence()
    rest_alarm: AlarmStatistics = AlarmStatistics()  # the zero-velocity update's gyro row
    rest_alarm_clear: int = 0
    # what a turn's load transfer does to the estimation error, per unit of its factor
    # (see _turn_signature): Eq. 11's regressor for the alarm tests
    turn_signature: Array = _NO_SIGNATURE
    # a wheel whose encoder stopped while it rolled (see _stopped_encoder): the ticks in a
    # row each wheel read no motion that the other wheel and the gyro contradict
    still_against_gyro: tuple[int, int] = (0, 0)
    # the gyro left out because Eq. 11's gate failed as it misbehaved (_gyro_suspended),
    # and the ticks in a row it has since lived and agreed with the wheels
    gyro_suspended: bool = False
    gyro_agreeing_ticks: int = 0
    gyro_lived_ticks: int = 0  # ... and of those, the ticks its value moved
    gyro_raw_rps: float = math.nan  # the last frame's yaw rate, as read


class FusionOutput(NamedTuple):
    """What one tick of the error-model filter produces (logged to MCAP).

    pose: fused pose (corrected odometry position, corrected gyro heading).
    statuses: one record per measurement update made this tick.
    events: change events that started (end_ns None) or ended this tick.
    The tuples below are derived on access from the tick's calibration and covariance
    (P is never modified in place after a tick), so that formatting them for the log
    happens in the writer, not on the sampling path:
    pose_covariance: 3x3 covariance of (x, y, theta) of the pose, row-major, m and rad.
    error_names / error_estimates: the sensor calibrations learnt so far.
    state_names / covariance_diagonal: the 14 error states' variances.
    (A named tuple, like FilterState: built every tick.)
    """

    pose: Pose2D
    speed_mps: float
    yaw_rate_rps: float
    calibration: Calibration
    covariance: Array
    statuses: tuple[UpdateStatus, ...]
    events: tuple[ChangeEvent, ...]
    at_rest: bool

    @property
    def pose_covariance(self) -> tuple[float, ...]:
        P = self.covariance
        return tuple(float(P[i, j]) for i in POSE_INDICES for j in POSE_INDICES)

    @property
    def error_names(self) -> tuple[str, ...]:
        return ERROR_NAMES

    @property
    def error_estimates(self) -> tuple[float, ...]:
        cal = self.calibration
        return (
            cal.wheel_scale_left,
            cal.wheel_scale_right,
            cal.track_correction_m,
            cal.gyro_bias_rps,
            cal.accel_bias_x_mps2,
            cal.accel_bias_y_mps2,
            cal.gyro_scale,
        )

    @property
    def state_names(self) -> tuple[str, ...]:
        return STATE_NAMES

    @property
    def covariance_diagonal(self) -> tuple[float, ...]:
        return tuple(float(v) for v in np.diag(self.covariance))

    def to_dict(self) -> dict[str, Any]:
        return {
            "t_ns": self.pose.t_ns,
            "x_m": self.pose.x_m,
            "y_m": self.pose.y_m,
            "theta_rad": self.pose.theta_rad,
            "speed_mps": self.speed_mps,
            "yaw_rate_rps": self.yaw_rate_rps,
            "pose_covariance": list(self.pose_covariance),
            "errors": dict(zip(self.error_names, self.error_estimates, strict=True)),
            "covariance_diagonal": dict(
                zip(self.state_names, self.covariance_diagonal, strict=True)
            ),
            "at_rest": self.at_rest,
        }


_INVALID_CAUSES = ("wheels_invalid", "gyro_invalid", "accelerometer_invalid")

ERROR_NAMES: tuple[str, ...] = (
    "wheel_scale_left",
    "wheel_scale_right",
    "track_correction_m",
    "gyro_bias_rps",
    "accel_bias_x_mps2",
    "accel_bias_y_mps2",
    "gyro_scale",
)

POSE_INDICES = (S.X_E, S.Y_E, S.TH_G)


def initial_state(
    geometry: VehicleGeometry, params: ErrorModelParams, start: Pose2D | None = None
) -> FilterState:
    """The filter's state at a known start pose, at rest, with nominal calibrations."""
    start = start or Pose2D(0, 0.0, 0.0, 0.0)
    P = np.zeros((S.SIZE, S.SIZE))
    pos_var = params.initial_position_sigma_m**2
    head_var = params.initial_heading_sigma_rad**2
    # All solutions start from the same pose: their initial errors are the same numbers.
    for i in (S.X_E, S.X_A):
        for j in (S.X_E, S.X_A):
            P[i, j] = pos_var
    for i in (S.Y_E, S.Y_A):
        for j in (S.Y_E, S.Y_A):
            P[i, j] = pos_var
    for i in (S.TH_E, S.TH_G):
        for j in (S.TH_E, S.TH_G):
            P[i, j] = head_var
    # ... up to a 1 % independent part, which keeps P0 positive definite (a Cholesky
    # factor exists) without letting the first updates see a difference of any size.
    for i, var in ((S.X_A, pos_var), (S.Y_A, pos_var), (S.TH_G, head_var)):
        P[i, i] += 0.01 * var
    P[S.EPS_R, S.EPS_R] = params.wheel_scale_sigma**2
    P[S.EPS_L, S.EPS_L] = params.wheel_scale_sigma**2
    P[S.TRACK, S.TRACK] = (geometry.track_sigma_fraction * geometry.track_m) ** 2
    P[S.B_G, S.B_G] = params.gyro_bias_sigma_rps**2
    P[S.S_G, S.S_G] = params.gyro_scale_sigma**2
    P[S.V_A, S.V_A] = params.initial_speed_sigma_mps**2
    P[S.B_AX, S.B_AX] = params.accel_bias_sigma_mps2**2
    P[S.B_AY, S.B_AY] = params.accel_bias_sigma_mps2**2
    solutions = Solutions(
        start.x_m, start.y_m, start.theta_rad, start.theta_rad, 0.0, start.x_m, start.y_m
    )
    return FilterState(start.t_ns, solutions, Calibration(), P)


def effective_densities(params: ErrorModelParams, dt: float) -> tuple[float, float]:
    """(gyro, accelerometer) white-noise densities including ADC quantisation: a code of
    q units, uniform rounding error, sampled every dt: q^2 dt / 12 per Hz."""
    gyro = math.sqrt(params.gyro_rate_noise_density**2 + params.gyro_resolution_rps**2 * dt / 12)
    accel = math.sqrt(params.accel_noise_density**2 + params.accel_resolution_mps2**2 * dt / 12)
    return gyro, accel


def quantisation_bias_sigma(resolution: float, noise_density: float, bandwidth_hz: float) -> float:
    """1-sigma of the bias that rounding leaves in a slowly varying signal, same units.

    Averaging a rounded signal removes the rounding error only as far as the noise in
    front of the ADC dithers it: the residual's first harmonic is attenuated by
    exp(-2 pi^2 (sigma_n / q)^2) for Gaussian noise of rms sigma_n (Widrow & Kollar,
    *Quantization Noise*, 2008). With the ADXL202's 200 ug/sqrt(Hz) over 30 Hz against
    a 3.9 mg code this leaves ~2 mg: a bias that changes whenever the signal level does
    (leaving rest, entering a turn), which a zero-velocity update cannot see.
    """
    sigma_n = noise_density * math.sqrt(bandwidth_hz)
    ratio = sigma_n / resolution
    return resolution / math.sqrt(12.0) * math.exp(-2.0 * math.pi**2 * ratio * ratio)


_IDENTITY = np.eye(S.SIZE)
_CONSIDER_GYRO_SCALE = np.zeros(S.SIZE, dtype=bool)
_CONSIDER_GYRO_SCALE[S.S_G] = True
# Eq. 12 compares two positions that both move along the gyro's heading (the
# accelerometer has none of its own, Eq. 9), so it carries no information on the common
# heading or on the gyro's rate errors. And with the paper's sensor it carries little on
# the odometry either: a 10-bit ADC over +-2 g rounds to 3.9 mg, the ADXL202's noise
# dithers that only partly (see quantisation_bias_sigma: ~2.4 mg remain) and its bias
# walks ~0.3 mg/sqrt(s), so after 10 s the accelerometer's speed is uncertain by several
# cm/s and its position by ~10 cm, against ~3 cm for the odometry. Fused as a full
# measurement, such biased, slowly drifting information walks the weakly observable
# directions (common wheel scale, heading) further than its covariance admits: on the
# virtual robot, 9-11 cm end errors on the phi = 5 deg run against 4.1 cm without. posd
# therefore treats the odometry's states as "consider" states in Eq. 12 by default
# (Schmidt-Kalman): Eq. 12 calibrates the accelerometer (speed, position, bias) against
# the odometry, its innovations feed change detection, and it corrects the odometry only
# when ``accelerometer_corrects_odometry`` is set (for a better accelerometer).
_CONSIDER_IN_EQ12_HEADING = np.zeros(S.SIZE, dtype=bool)
_CONSIDER_IN_EQ12_HEADING[[S.TH_E, S.TH_G, S.B_G, S.S_G]] = True
_CONSIDER_IN_EQ12_ODOMETRY = _CONSIDER_IN_EQ12_HEADING.copy()
_CONSIDER_IN_EQ12_ODOMETRY[[S.X_E, S.Y_E, S.EPS_R, S.EPS_L, S.TRACK]] = True

# Measurement matrices of the two position/heading aids (constant; read-only).
_H_EQ11 = np.zeros((1, S.SIZE))  # Eq. 11: d_theta_e - d_theta_g
_H_EQ11[0, S.TH_E], _H_EQ11[0, S.TH_G] = 1.0, -1.0
_H_EQ12 = np.zeros((2, S.SIZE))  # Eq. 12: (dx_e - dx_a, dy_e - dy_a)
_H_EQ12[0, S.X_E], _H_EQ12[0, S.X_A] = 1.0, -1.0
_H_EQ12[1, S.Y_E], _H_EQ12[1, S.Y_A] = 1.0, -1.0
_EYE2 = np.eye(2)
for _constant in (_H_EQ11, _H_EQ12, _EYE2):
    _constant.flags.writeable = False

_F_INDEX = (
    odometry_model.TRANSITION_INDEX + gyro_model.TRANSITION_INDEX + accel_model.TRANSITION_INDEX
)
_F_FLAT = np.array([i * S.SIZE + j for i, j in _F_INDEX])  # ravel() indices: fastest fill


_Q_CONSTANT_INDEX = (
    odometry_model.CALIBRATION_NOISE_INDEX + gyro_model.NOISE_INDEX + accel_model.NOISE_INDEX
)
_Q_INDEX = odometry_model.NOISE_INDEX + _Q_CONSTANT_INDEX
assert len(set(_Q_INDEX)) == len(_Q_INDEX), "Q entries of the models must not overlap"
_Q_SLIP_FLAT = np.array([i * S.SIZE + j for i, j in odometry_model.NOISE_INDEX])
_Q_CONSTANT_FLAT = np.array([i * S.SIZE + j for i, j in _Q_CONSTANT_INDEX])


class _ZeroVelocityRows(NamedTuple):
    """The constant part of one zero-velocity update: which states it observes (V_A,
    then B_G if the gyro was valid all period, then B_AX, B_AY if the accelerometer was),
    its H (rows of the identity) and its diagonal R (read-only)."""

    states: tuple[int, ...]
    H: Array
    R: Array


class _TickConstants(NamedTuple):
    """What a tick needs that depends only on the settings and dt (cached per
    (settings, dt): the tick rate is fixed, so this is computed once)."""

    params: ErrorModelParams
    dt: float
    noise: Array  # the constant part of Q (read-only)
    densities: tuple[float, float]  # effective_densities(params, dt)
    period_ticks: int  # ticks per update period
    gyro_lead_s: float  # the gyro heading's delay less half a tick, s
    accel_lead_s: float  # the accelerometer solution's delay less half a tick, s
    eq12_R: Array  # R of Eq. 12 (read-only)
    consider: NDArray[np.bool_] | None  # consider states of Eq. 11, the lateral aid, ZUPT
    eq12_consider: NDArray[np.bool_]  # consider states of Eq. 12
    zero_velocity: dict[tuple[bool, bool], _ZeroVelocityRows]  # (gyro, accel) rows


_tick_constants_cache: dict[tuple[int, float], _TickConstants] = {}
_last_tick_constants: list[_TickConstants] = []  # the last one used: no key to build


def _tick_constants(params: ErrorModelParams, dt: float) -> _TickConstants:
    """The cached :class:`_TickConstants` of these settings and dt."""
    if _last_tick_constants:
        last = _last_tick_constants[0]
        if last.params is params and last.dt == dt:
            return last
    key = (id(params), dt)
    hit = _tick_constants_cache.get(key)
    if hit is None or hit.params is not params:
        hit = _make_tick_constants(params, dt)
        if len(_tick_constants_cache) > 64:
            _tick_constants_cache.clear()
        _tick_constants_cache[key] = hit
    _last_tick_constants[:] = [hit]
    return hit


def _read_only(a: Array) -> Array:
    a.flags.writeable = False
    return a


def _make_tick_constants(params: ErrorModelParams, dt: float) -> _TickConstants:
    densities = effective_densities(params, dt)
    gyro_density, accel_density = densities
    Q = np.zeros((S.SIZE, S.SIZE))
    Q.ravel()[_Q_CONSTANT_FLAT] = (
        odometry_model.calibration_noise_entries(dt, params.wheel_scale_rw, params.track_rw_m)
        + gyro_model.noise_entries(dt, gyro_density, params.gyro_bias_rw, params.gyro_scale_rw)
        + accel_model.noise_entries(dt, accel_density, params.accel_bias_rw)
    )
    period_ticks = max(1, round(params.update_period_s / dt))
    r_eq12 = params.position_noise_floor_m**2 + params.wheel_resolution_m**2 / 6.0
    zero_velocity = {
        (gyro_rows, accel_rows): _zero_velocity_rows(
            params, densities, period_ticks * dt, gyro_rows, accel_rows
        )
        for gyro_rows in (True, False)
        for accel_rows in (True, False)
    }
    return _TickConstants(
        params,
        dt,
        _read_only(Q),
        densities,
        period_ticks,
        params.gyro_delay_s - 0.5 * dt,
        params.accel_delay_s - 0.5 * dt,
        _read_only(_EYE2 * r_eq12),
        _CONSIDER_GYRO_SCALE if params.consider_gyro_scale else None,
        _CONSIDER_IN_EQ12_HEADING
        if params.accelerometer_corrects_odometry
        else _CONSIDER_IN_EQ12_ODOMETRY,
        zero_velocity,
    )


def _zero_velocity_rows(
    params: ErrorModelParams,
    densities: tuple[float, float],
    period_s: float,
    gyro_rows: bool,
    accel_rows: bool,
    *,
    speed_row: bool = True,
) -> _ZeroVelocityRows:
    """H and R of the zero-velocity update over a period of ``period_s`` seconds: the
    speed is zero (to 1 mm/s), the mean compensated gyro rate is the gyro bias and the
    mean specific force is the accelerometer bias, each to its white noise averaged over
    the period (plus a small floor). Cached per settings and dt by :func:`_tick_constants`
    for periods of the nominal length."""
    rows: list[tuple[int, float]] = [(S.V_A, 1e-6)] if speed_row else []
    if gyro_rows:
        rows.append((S.B_G, densities[0] ** 2 / period_s + 1e-10))
    if accel_rows:
        r_a = densities[1] ** 2 / period_s + 1e-8
        rows.append((S.B_AX, r_a))
        rows.append((S.B_AY, r_a))
    H = np.zeros((len(rows), S.SIZE))
    for i, (state_index, _r) in enumerate(rows):
        H[i, state_index] = 1.0
    R = np.diag([r for _i, r in rows])
    return _ZeroVelocityRows(tuple(i for i, _r in rows), _read_only(H), _read_only(R))


def _transition_and_noise(
    state: FilterState,
    geometry: VehicleGeometry,
    params: ErrorModelParams,
    dt: float,
    d_left: float,
    d_right: float,
    track: float,
    theta_mid: float,
    yaw_rate: float,
    accel_x: float,
    slip_variances: tuple[float, float],
    gyro_deweight: float = 1.0,
    accel_deweight: float = 1.0,
) -> tuple[Array, Array]:
    """F (Eq. 10, from Eqs. 4, 6, 9) and Q for one step; the *_deweight factors scale the
    gyro's and the accelerometer's white noise (for invalid samples)."""
    sol = state.solutions
    lever = geometry.accel_lever_arm_m
    v_mid = sol.v_a + 0.5 * (accel_x + lever * yaw_rate * yaw_rate) * dt
    theta_g_mid = sol.theta_g + 0.5 * yaw_rate * dt
    c = math.cos(theta_mid)
    s = math.sin(theta_mid)
    F = _IDENTITY.copy()
    F.ravel()[_F_FLAT] = (
        odometry_model.transition_entries(c, s, d_left, d_right, track)
        + gyro_model.transition_entries(dt, yaw_rate)
        + accel_model.transition_entries(dt, theta_g_mid, v_mid, yaw_rate, lever)
    )
    Q = _tick_constants(params, dt).noise.copy()
    Q.ravel()[_Q_SLIP_FLAT] = odometry_model.noise_entries(
        c, s, track, slip_variances[0], slip_variances[1]
    )
    if gyro_deweight != 1.0:
        Q[S.TH_G, S.TH_G] *= gyro_deweight * gyro_deweight
        # (the gyro heading is then the wheels' turn or a held rate, not the gyro's: its
        # error no longer integrates the gyro's bias and scale errors)
        F[S.TH_G, S.B_G] = 0.0
        F[S.TH_G, S.S_G] = 0.0
    if accel_deweight != 1.0:
        Q[S.V_A, S.V_A] *= accel_deweight * accel_deweight
    return F, Q


def propagate_solutions(
    sol: Solutions,
    geometry: VehicleGeometry,
    dt: float,
    d_left: float,
    d_right: float,
    track: float,
    yaw_rate: float,
    accel_x: float,
) -> Solutions:
    """Advance every sensor's own solution by one tick with compensated inputs.

    d_left/d_right: compensated wheel increments, m; track: W_est, m; yaw_rate:
    compensated gyro rate, rad/s; accel_x: compensated specific force x, m/s^2.
    """
    distance = 0.5 * (d_left + d_right)
    dtheta = (d_right - d_left) / track
    mid = sol.theta_e + 0.5 * dtheta
    x_e = sol.x_e + distance * math.cos(mid)
    y_e = sol.y_e + distance * math.sin(mid)
    theta_e = sol.theta_e + dtheta
    # Eq. 7, integrated with the trapezoid rule for the speed and the mid-step gyro
    # heading (exact for constant acceleration and turn rate over the 10 ms step).
    v_a = sol.v_a + (accel_x + geometry.accel_lever_arm_m * yaw_rate * yaw_rate) * dt
    theta_g = sol.theta_g + yaw_rate * dt
    v_mid = 0.5 * (sol.v_a + v_a)
    theta_g_mid = sol.theta_g + 0.5 * yaw_rate * dt
    x_a = sol.x_a + v_mid * math.cos(theta_g_mid) * dt
    y_a = sol.y_a + v_mid * math.sin(theta_g_mid) * dt
    return Solutions(x_e, y_e, theta_e, theta_g, v_a, x_a, y_a)


def step(
    state: FilterState,
    frame: SensorFrame,
    geometry: VehicleGeometry,
    params: ErrorModelParams,
) -> tuple[FilterState, FusionOutput]:
    """One 100 Hz tick: mechanise, predict, and every ``update_period_s`` update and feed back."""
    dt = frame.dt_s
    if not (dt > 0.0 and math.isfinite(dt)):
        raise InvalidInputError(f"SensorFrame(t_ns={frame.t_ns}).dt_s must be > 0, got {dt!r}")
    cal = state.calibration
    events: list[ChangeEvent] = []
    open_events = state.open_events

    # --- compensate the sensors (feedback of the learnt calibration) -------------------
    track = geometry.track_m + cal.track_correction_m
    wheels_ok = frame.wheels_valid and math.isfinite(frame.d_left_m + frame.d_right_m)
    wheels_invalid_s = 0.0 if wheels_ok else state.wheels_invalid_s + dt
    blind = wheels_invalid_s > params.wheel_hold_s
    blind_speed = state.blind_speed_mps
    if wheels_ok:
        d_left = frame.d_left_m / (1.0 + cal.wheel_scale_left)
        d_right = frame.d_right_m / (1.0 + cal.wheel_scale_right)
    elif not blind:  # bridge a short gap with the last speeds (de-weighted below)
        d_left = state.last_left_speed * dt
        d_right = state.last_right_speed * dt
    else:  # no motion data for longer: stop, and let the position uncertainty grow
        d_left = d_right = 0.0
    # dead or implausible inertial sensors are left out (fusion.plausibility)
    watch, verdicts = plausibility.monitor(
        state.plausibility, frame, geometry.track_m, state.wheel_event_open
    )
    for verdict in verdicts:
        if verdict.opened:
            open_events, ev = open_events.open(
                verdict.cause, "plausibility", frame.t_ns, verdict.detail
            )
        else:
            open_events, ev = open_events.close(verdict.cause, frame.t_ns)
        if ev is not None:
            events.append(ev)
    gyro_rate = (frame.yaw_rate_rps - cal.gyro_bias_rps) / (1.0 + cal.gyro_scale)
    gyro_suspended, gyro_agreeing, gyro_lived = _gyro_suspended(
        state, frame, gyro_rate, wheels_ok and not blind, watch, params
    )
    if state.gyro_suspended and not gyro_suspended:  # readmitted
        open_events, ev = open_events.close(_GYRO_SUSPENDED, frame.t_ns)
        if ev is not None:
            events.append(ev)
    gyro_ok = (
        frame.gyro_valid
        and math.isfinite(frame.yaw_rate_rps)
        and not watch.gyro_excluded
        and not gyro_suspended
    )
    if gyro_ok:
        yaw_rate = gyro_rate
    elif wheels_ok:
        # The gyro is out (marked invalid, or left out as dead or implausible): its heading
        # follows the wheels' turn, the other witness of the yaw rate, with its variance
        # growing as the de-weighted gyro's (_transition_and_noise). Holding the last rate
        # instead turned the heading on as the robot went straight, or not at all as it
        # turned: bench.diagnosis' gyro that reads its zero-rate code for 1-3 s in a turn
        # (flagged stuck by the HAL 0.5 s after it died) ended 3.5-3.9 m from the truth;
        # 2.6-3.3 m with this bridge alone, 0.27-0.55 m once such a gyro is also left out
        # as it dies (_gyro_suspended).
        yaw_rate = (d_right - d_left) / (track * dt)
    else:
        yaw_rate = state.last_yaw_rate
    accel_ok = (
        frame.accel_valid
        and math.isfinite(frame.accel_x_mps2 + frame.accel_y_mps2)
        and not watch.accel_excluded
    )
    if accel_ok:
        accel_x = frame.accel_x_mps2 - cal.accel_bias_x_mps2
        accel_y = frame.accel_y_mps2 - cal.accel_bias_y_mps2
    else:
        accel_x, accel_y = state.last_accel_x, state.last_accel_y

    # a stopped encoder is left out: its travel from the other wheel and the gyro
    stopped, still_against_gyro = _stopped_encoder(
        state.still_against_gyro, frame, wheels_ok and not blind, gyro_ok, yaw_rate, track, params
    )
    if stopped == "left_wheel":
        d_left = d_right - yaw_rate * track * dt
    elif stopped == "right_wheel":
        d_right = d_left + yaw_rate * track * dt
    if stopped:
        other = "right wheel" if stopped == "left_wheel" else "left wheel"
        should = abs(d_left if stopped == "left_wheel" else d_right) / dt
        open_events, ev = open_events.open(
            "encoder_stopped",
            "wheels",
            frame.t_ns,
            f"the {stopped.replace('_', ' ')}: its encoder has read no motion for "
            f"{max(still_against_gyro) * dt:.2f} s while the {other} and the gyro say it "
            f"rolls at {should:.2f} m/s; its travel is taken from them (the {other}'s less "
            "the gyro's turn, the wheels de-weighted) until it counts again",
            stopped,
            should,
            "m/s",
        )
        if ev is not None:
            events.append(ev)

    # (the HAL's verdicts; the plausibility monitor's have events of their own)
    sensors_ok = (
        wheels_ok,
        gyro_ok or ((watch.gyro_excluded or gyro_suspended) and frame.gyro_valid),
        accel_ok or (watch.accel_excluded and frame.accel_valid),
    )
    if sensors_ok != state.sensors_ok:  # a sensor turned invalid or came back
        for cause, ok, was_ok in zip(_INVALID_CAUSES, sensors_ok, state.sensors_ok, strict=True):
            if ok == was_ok:
                continue
            if not ok:
                open_events, ev = open_events.open(
                    cause, "hal", frame.t_ns, "samples marked invalid by the HAL"
                )
            else:
                open_events, ev = open_events.close(cause, frame.t_ns)
            if ev is not None:
                events.append(ev)

    if blind != (state.wheels_invalid_s > params.wheel_hold_s):
        if blind:
            blind_speed = abs(0.5 * (state.last_left_speed + state.last_right_speed))
            open_events, ev = open_events.open(
                "dead_reckoning_stopped",
                "wheels",
                frame.t_ns,
                f"no valid wheel sample for {wheels_invalid_s:.2f} s: the position is held, "
                f"its uncertainty grows at the last speed {blind_speed:.2f} m/s",
            )
        else:
            open_events, ev = open_events.close("dead_reckoning_stopped", frame.t_ns)
        if ev is not None:
            events.append(ev)

    speed = 0.5 * (d_left + d_right) / dt
    # --- zero-velocity detection ----------------------------------------------------------
    still_s, net_left, net_right, wheels_still = detect_rest(state, frame, wheels_ok, params, dt)
    at_rest = wheels_still and abs(yaw_rate) < params.rest_max_rate_rps
    held_left = held_right = 0.0
    if at_rest:
        # Standing (both wheels within a count and the crawl allowance, the gyro quiet):
        # the vehicle does not move, so what the encoders show is their dither. The
        # wheels' dead reckoning holds still, and the distance with it (issue 16:
        # integrating the dither crept the position by centimetres and the distance by
        # 0.45 mm/s over a 9-minute stop). Only the tick just before a start is real
        # motion (the detector sees a start one tick late): each standing tick's travel
        # is held back one tick and dropped when the next tick still stands.
        # The gyro heading still integrates (its noise and residual bias are errors the
        # covariance carries and the stop's bias update corrects); holding it too, with
        # the covariance to match, left bench.accuracy's phi 5 NEES at 1.95, below its
        # band [2.02, 4.16] (2.08 as here), and the Husky 1.1 m further off (7.45 m).
        held_left, held_right = d_left, d_right
        d_left = d_right = speed = 0.0
    elif state.at_rest:
        # Leaving rest: the last standing tick's travel goes back in.
        d_left += state.held_left_m
        d_right += state.held_right_m
        speed = 0.5 * (d_left + d_right) / dt
    rest = state.rest
    quiet = still_s > 0.0 and abs(yaw_rate) < params.rest_max_rate_rps
    if quiet and still_s <= params.rest_settle_s:
        if not rest.confirmed:  # a new quiet run (or a crawl restarted it)
            rest = _NO_REST
    elif quiet:
        rest = RestAccumulator(
            rest.ticks + 1,
            rest.gyro_ticks + (1 if gyro_ok else 0),
            rest.accel_ticks + (1 if accel_ok else 0),
            rest.sum_yaw_rate + (frame.yaw_rate_rps if gyro_ok else 0.0),
            rest.sum_accel_x + (frame.accel_x_mps2 if accel_ok else 0.0),
            rest.sum_accel_y + (frame.accel_y_mps2 if accel_ok else 0.0),
            rest.confirmed or at_rest,
        )
    else:
        # Moving: the ticks since the last update are dropped, not fused: the first
        # ticks of a start move less than a count yet the accelerometer already shows
        # the start's acceleration (2 m/s^2 in one tick of fifty is a 0.04 m/s^2 bias).
        rest = _NO_REST
    fuse_rest = rest.confirmed and at_rest
    if at_rest != state.at_rest:
        if at_rest:
            open_events, ev = open_events.open("zero_velocity", "wheels", frame.t_ns, "")
        else:
            open_events, ev = open_events.close("zero_velocity", frame.t_ns)
            # Leaving rest: the biases the zero-velocity update measured hold at the rest
            # signal level; rounding leaves a different bias at the moving level.
            P = state.P.copy()
            band = params.anti_alias_bandwidth_hz
            q_gyro = quantisation_bias_sigma(
                params.gyro_resolution_rps, params.gyro_rate_noise_density, band
            )
            q_accel = quantisation_bias_sigma(
                params.accel_resolution_mps2, params.accel_noise_density, band
            )
            for i, q in ((S.B_G, q_gyro), (S.B_AX, q_accel), (S.B_AY, q_accel)):
                P[i, i] += q * q
            state = state._replace(P=P)
        if ev is not None:
            events.append(ev)

    # --- predict (Eq. 10) --------------------------------------------------------------------
    consts = _tick_constants(params, dt)
    deweighted = not wheels_ok or state.wheel_event_open or bool(stopped)
    lever = geometry.accel_lever_arm_m
    common_var, diff_var = odometry_model.slip_variances(
        d_left,
        d_right,
        params.wheel_variance_per_m,
        accel_x + lever * yaw_rate * yaw_rate if accel_ok else 0.0,
        speed * yaw_rate,
        params.traction_slip_per_mps2,
        params.lateral_slip_per_mps2,
        params.slip_correlation_m,
    )
    # the wheels' heading noise: per metre (the slip model), scaled by what Eq. 11's
    # innovations showed in straight driving, plus per radian turned beyond
    # turn_min_rate_rps (scrub: a skid-steer's wheels slide sideways in a turn; a car's
    # lane keeping, or a right-left wheel offset, is no turn), scaled by what they showed
    # in turns (adapt_heading_noise_scale). The turn is the gyro's when it is valid.
    turn_rate = yaw_rate if gyro_ok else (d_right - d_left) / (track * dt)
    turn_angle = max(0.0, abs(turn_rate) - params.turn_min_rate_rps) * dt
    turn_var = params.turn_heading_noise**2 * turn_angle * track * track
    diff_var = diff_var * state.heading_noise_scale + turn_var * state.turn_noise_scale
    if deweighted and gyro_ok:  # (with the gyro gone, the wheels are all there is)
        common_var *= params.deweight_factor
        diff_var *= params.deweight_factor
    solutions = state.solutions
    dtheta_e = (d_right - d_left) / track
    theta_mid = solutions.theta_e + 0.5 * dtheta_e
    F, Q = _transition_and_noise(
        state,
        geometry,
        params,
        dt,
        d_left,
        d_right,
        track,
        theta_mid,
        yaw_rate,
        accel_x,
        (common_var, diff_var),
        1.0 if gyro_ok else params.deweight_factor,
        1.0 if accel_ok else params.deweight_factor,
    )
    P = kalman.predict_covariance(state.P, F, Q)
    signature = _turn_signature(state.turn_signature, F, speed, yaw_rate, dt, wheels_ok and gyro_ok)
    if blind:
        # Held still while it may be moving at up to the speed it had: the position's
        # 1-sigma grows as that speed times the time without wheel data.
        t_blind = wheels_invalid_s - params.wheel_hold_s
        growth = blind_speed * blind_speed * (t_blind * t_blind - (t_blind - dt) ** 2)
        P[S.X_E, S.X_E] += max(growth, 0.0)
        P[S.Y_E, S.Y_E] += max(growth, 0.0)
    ticks = state.ticks
    if ticks == 0 and wheels_ok:
        # A filter started on a moving vehicle: the accelerometer's speed starts from the
        # first tick's wheel speed (0 for a robot that starts at rest), not from zero.
        solutions = solutions._replace(v_a=speed)
    v_a_before = solutions.v_a
    solutions = propagate_solutions(
        solutions, geometry, dt, d_left, d_right, track, yaw_rate, accel_x
    )
    v_a_mid = 0.5 * (v_a_before + solutions.v_a)

    # --- accumulate the averaged aids ---------------------------------------------------
    acc = state.period
    left_speed = d_left / dt
    right_speed = d_right / dt
    lateral_ok = (
        params.lateral_aid
        and accel_ok
        and gyro_ok
        and wheels_ok
        and not at_rest
        and abs(speed) >= params.lateral_min_speed_mps
    )
    if lateral_ok:
        yaw_accel = (yaw_rate - state.last_yaw_rate) / dt if ticks > 0 else 0.0
        # a_y = v omega + L domega/dt, with the prediction moved back to the
        # accelerometer's sample time: v by its delay (dv/dt from the forward channel),
        # omega by the difference of the two sensors' delays.
        forward_accel = accel_x + lever * yaw_rate * yaw_rate
        lateral_prediction = (
            speed * yaw_rate
            + lever * yaw_accel
            - params.accel_delay_s * forward_accel * yaw_rate
            - (params.accel_delay_s - params.gyro_delay_s) * speed * yaw_accel
        )
        acc = PeriodAccumulator(
            acc.ticks + 1,
            acc.rest_ticks + (1 if quiet else 0),
            acc.sum_lateral_residual + (accel_y - lateral_prediction),
            acc.sum_speed + speed,
            acc.sum_yaw_rate + yaw_rate,
            acc.sum_right_speed + right_speed,
            acc.sum_left_speed + left_speed,
            acc.sum_gyro_rate + yaw_rate,
            acc.sum_accel_x + accel_x,
            acc.sum_accel_y + accel_y,
            acc.lateral_ticks + 1,
            acc.accel_ticks + 1,
            acc.gyro_ticks + 1,
        )
    else:  # (the lateral sums are left as they are: adding 0.0 to a sum changes nothing)
        acc = PeriodAccumulator(
            acc.ticks + 1,
            acc.rest_ticks + (1 if quiet else 0),
            acc.sum_lateral_residual,
            acc.sum_speed,
            acc.sum_yaw_rate,
            acc.sum_right_speed,
            acc.sum_left_speed,
            acc.sum_gyro_rate + (yaw_rate if gyro_ok else 0.0),
            acc.sum_accel_x + (accel_x if accel_ok else 0.0),
            acc.sum_accel_y + (accel_y if accel_ok else 0.0),
            acc.lateral_ticks,
            acc.accel_ticks + (1 if accel_ok else 0),
            acc.gyro_ticks + (1 if gyro_ok else 0),
        )

    cusum = state.cusum
    clear_streak = state.clear_streak
    suspicion = state.suspicion
    heading_alarm = state.heading_alarm
    alarm_clear = state.alarm_clear
    rest_alarm = state.rest_alarm
    rest_alarm_clear = state.rest_alarm_clear
    evidence = _alarm_evidence(
        state.alarm_evidence,
        frame,
        params,
        wheels_ok,
        gyro_ok,
        accel_ok,
        d_left,
        d_right,
        track,
        v_a_mid,
        watch,
        state.plausibility,
        speed,
        yaw_rate,
    )
    heading_noise_scale = state.heading_noise_scale
    turn_noise_scale = state.turn_noise_scale
    heading_noise_updates = state.heading_noise_updates
    turn_noise_updates = state.turn_noise_updates
    if acc.ticks < consts.period_ticks:
        new_cal = cal
        statuses: tuple[UpdateStatus, ...] = ()
        wheel_event_open = state.wheel_event_open
    else:
        # the gyro, if Eq. 11's gate fails: did it do what it never does (a jump to a value,
        # a frozen value) in the direction that parted the headings?
        period_s = consts.period_ticks * dt
        alarm_now, evidence_now = heading_alarm, evidence

        def gyro_suspect(nu: float) -> bool:
            return _gyro_misbehaved(evidence_now, alarm_now, nu, period_s) is not None

        # Eq. 11's innovation offset per unit of the load-transfer factor (H sigma before
        # the period's updates, the first of which is Eq. 11)
        turn_regressor = float(signature[S.TH_E] - signature[S.TH_G])
        (
            solutions,
            new_cal,
            P,
            statuses,
            suspicion,
            cusum,
            clear_streak,
            signature,
        ) = _update_and_feed_back(
            consts,
            solutions,
            cal,
            P,
            acc,
            frame.t_ns,
            dt,
            track,
            yaw_rate,
            wheels_ok,
            gyro_ok,
            accel_ok,
            at_rest,
            deweighted,
            suspicion,
            cusum,
            clear_streak,
            [],  # the gate's own verdicts are not reported
            rest if fuse_rest else None,
            watch,
            signature,
            gyro_suspect,
        )
        suspended_by: UpdateStatus | None = None
        for st in statuses:
            if (
                st.source == "odometry_gyro_heading"
                and st.rejected
                and wheels_ok
                and gyro_suspect(st.innovation[0])
            ):
                # (Eq. 11 put the jump into its heading)
                if not gyro_suspended:
                    suspended_by = st
                gyro_suspended, gyro_agreeing, gyro_lived = True, 0, 0
            if st.source == "odometry_gyro_heading":
                learn = (
                    wheels_ok
                    and gyro_ok
                    and not at_rest
                    and acc.rest_ticks == 0
                    and abs(speed) > params.rest_speed_mps
                )
                # the innovations' shape over the last updates in motion (a stop, or a
                # sensor out, begins a new window)
                recent = (
                    (*evidence.recent_innovations, st.innovation[0])[-SHAPE_UPDATES:]
                    if learn
                    else ()
                )
                # the period's raw vote sums and the calibration they are compensated
                # with (_witness_sums: the accelerometer's learnt lateral bias, the
                # sensors' learnt scales and track, and the turn's load transfer c v^2
                # omega with c as Eq. 11's alarm learnt it): see _baseline_vote
                period = VotePeriod(
                    evidence.vote_ticks,
                    evidence.vote_yaw_rps,
                    evidence.vote_left_mps,
                    evidence.vote_right_mps,
                    evidence.vote_accel_rps,
                    evidence.vote_inv_speed,
                    evidence.vote_transfer,
                    cal.gyro_scale,
                    cal.wheel_scale_left,
                    cal.wheel_scale_right,
                    track,
                    cal.accel_bias_y_mps2,
                    applied_offset_gain(heading_alarm, **_heading_alarm_settings(params)),
                )
                votes = (*evidence.recent_votes, period)[-SHAPE_UPDATES:] if learn else ()
                slow_votes = evidence.slow_votes
                if learn and period.ticks > 0:
                    gyro_sum, wheels_sum = _witness_sums(period, period)
                    gyro_mean, wheels_mean = gyro_sum / period.ticks, wheels_sum / period.ticks
                    if math.isnan(slow_votes[0]):
                        slow_votes = (gyro_mean, wheels_mean)
                    else:
                        w = consts.period_ticks * dt / plausibility.VOTE_SLOW_TAU_S
                        slow_votes = (
                            slow_votes[0] + w * (gyro_mean - slow_votes[0]),
                            slow_votes[1] + w * (wheels_mean - slow_votes[1]),
                        )
                evidence = evidence._replace(
                    recent_innovations=recent, recent_votes=votes, slow_votes=slow_votes
                )
                reported = len(events)
                open_events, heading_alarm, alarm_clear = _heading_alarm(
                    consts,
                    st,
                    heading_alarm,
                    alarm_clear,
                    open_events,
                    events,
                    acc,
                    track,
                    learn,
                    evidence,
                    watch,
                    turn_regressor,
                )
                reported_now = events[reported:]
                if reported_now and not gyro_suspect(st.innovation[0]):
                    P = _accommodated_change(P, reported_now, params)
            elif st.source == "zero_velocity":
                open_events, rest_alarm, rest_alarm_clear = _rest_gyro_alarm(
                    consts, st, at_rest, rest_alarm, rest_alarm_clear, open_events, events
                )
        if suspended_by is not None:
            # (after the alarm that says what the gyro did: this says what posd did)
            open_events, ev = open_events.open(
                _GYRO_SUSPENDED,
                "gyro",
                suspended_by.t_ns,
                "the gyro is left out of the fusion: Eq. 11's gate rejected the update (NIS "
                f"{suspended_by.nis:.1f}) as the gyro did what it never did in normal "
                "operation; its heading follows the wheels' turn until it has agreed with "
                f"them for {_GYRO_READMIT_TICKS * dt:.1f} s with its value moving",
                "gyro",
            )
            if ev is not None:
                events.append(ev)
        evidence = evidence.next_period()
        if fuse_rest:
            rest = _NO_REST
        if (
            params.heading_noise_adaptation_updates > 0
            and wheels_ok
            and gyro_ok
            and not deweighted
            and not at_rest
            and acc.rest_ticks == 0
            and abs(speed) > params.rest_speed_mps
        ):
            turning = abs(acc.sum_gyro_rate) > params.turn_min_rate_rps * max(acc.gyro_ticks, 1)
            for st in statuses:
                if st.source != "odometry_gyro_heading":
                    continue
                if turning:
                    turn_noise_scale = adapt_heading_noise_scale(
                        turn_noise_scale, st.nis, turn_noise_updates, params
                    )
                    turn_noise_updates += 1
                else:
                    heading_noise_scale = adapt_heading_noise_scale(
                        heading_noise_scale, st.nis, heading_noise_updates, params
                    )
                    heading_noise_updates += 1
        acc = _EMPTY_PERIOD
        wheel_event_open = _wheel_event_open(suspicion) if statuses else state.wheel_event_open

    heading_delay_s = consts.gyro_lead_s
    new_state = FilterState(
        frame.t_ns,
        solutions,
        new_cal,
        P,
        still_s,
        at_rest,
        yaw_rate,
        left_speed,
        right_speed,
        accel_x,
        accel_y,
        acc,
        cusum,
        open_events,
        clear_streak,
        ticks + 1,
        sensors_ok,
        wheel_event_open,
        heading_delay_s,
        heading_noise_scale,
        turn_noise_scale,
        heading_noise_updates,
        turn_noise_updates,
        net_left,
        net_right,
        wheels_invalid_s,
        blind_speed,
        watch,
        rest,
        held_left,
        held_right,
        suspicion,
        heading_alarm,
        alarm_clear,
        evidence,
        rest_alarm,
        rest_alarm_clear,
        signature,
        still_against_gyro,
        gyro_suspended,
        gyro_agreeing,
        gyro_lived,
        frame.yaw_rate_rps,
    )
    pose = Pose2D(
        frame.t_ns, solutions.x_e, solutions.y_e, solutions.theta_g + yaw_rate * heading_delay_s
    )
    output = FusionOutput(
        pose, speed, yaw_rate, new_cal, P, statuses, tuple(events) if events else (), at_rest
    )
    return new_state, output


_EMPTY_PERIOD = PeriodAccumulator()


def _accommodated_change(
    P: Array, new_events: Sequence[ChangeEvent], params: ErrorModelParams
) -> Array:
    """P with the variance of what a sustained change that Eq. 11's alarm has just named
    moved, grown (fault accommodation), or P itself:

    - a ``gyro_bias_change`` (its size in deg/s, at most three times the gyro's turn-on
      bias specification ``gyro_bias_sigma_rps``): the gyro bias's, by the size squared;
    - a ``sustained_wheel_slip`` of one wheel (a tyre losing radius, a wheel slipping for
      seconds): that wheel's scale's, by its tolerance ``wheel_scale_sigma`` squared (the
      event's own size is the part of the drift the filter has not yet absorbed, not
      what the scale moved by).

    Why: the filter's model says the bias walks by 0.01 deg/s a second root and the
    scales by 1e-5, so a 1 deg/s step or a 2 % tyre are thousands of years of walk; left to
    that model the filter explains the headings parting by whatever is cheapest (at a
    constant speed, and in a steady turn, Eq. 11 cannot tell the bias, the scales and the
    track apart): the bias estimate hardly moves after a step (bench.diagnosis, a +0.61
    deg/s step: -0.228 deg/s before and 6 s after), and the wrong calibration costs the
    run its end point. Once the alarm has named the component (its votes against the
    lateral accelerometer, or the step's shape), the next updates learn it. Measured on
    bench.diagnosis' draws, end-point error: bias steps (seeds 0-11) 0.78 -> 0.19 m on
    average, tyres (seeds 0-7) 0.39 -> 0.16 m (0.13 and 0.16 m without the fault).

    Not accommodated (the caller's check and this one): a gyro that misbehaved
    (:func:`_gyro_misbehaved`: a jump to a value, a frozen value; its "step" is its death,
    and it may be left out), a "step" beyond three times the bias specification, which is
    no bias step (a slip burst inside the shape test's window once read as +55 deg/s;
    accommodated, the filter's bias followed it into a cascade of alarms: slip draw 8),
    a transient (a slip burst, a bump: ``wheel_slip``), and a stop's gyro row (the
    zero-velocity update applies it anyway)."""
    bound = 3.0 * params.gyro_bias_sigma_rps
    for event in new_events:
        if event.source != _HEADING_SOURCE or event.end_ns is not None:
            continue
        step = math.radians(event.size)
        if event.cause == "gyro_bias_change" and event.unit == "deg/s" and abs(step) <= bound:
            P = P.copy()
            P[S.B_G, S.B_G] += step * step
        elif event.cause == "sustained_wheel_slip" and event.component in (
            "left_wheel",
            "right_wheel",
        ):
            index = S.EPS_L if event.component == "left_wheel" else S.EPS_R
            P = P.copy()
            P[index, index] += params.wheel_scale_sigma**2
    return P


_GYRO_READMIT_TICKS = 50
"""ticks (0.5 s) a suspended gyro must live and agree with the wheels to be fused again"""
_GYRO_SUSPENDED = "gyro_suspended"
"""the change event that lasts while the gyro is suspended (:func:`_gyro_suspended`)"""


def _gyro_suspended(
    state: FilterState,
    frame: SensorFrame,
    gyro_rate: float,
    wheels_ok: bool,
    watch: plausibility.PlausibilityState,
    params: ErrorModelParams,
) -> tuple[bool, int, int]:
    """(whether the gyro stays left out, the ticks in a row it has agreed with the
    wheels, how many of them its value moved); ``gyro_rate``: this frame's compensated
    rate, rad/s.

    A gyro is suspended when Eq. 11's gate fails as it does what it never does in normal
    operation (:func:`_gyro_misbehaved`: its value jumped beyond twice the largest
    one-tick change learnt, towards parting the headings, or froze): a gyro that died to
    its zero-rate code in a turn, or stuck. The update then put the jump into the gyro
    heading (:func:`_heading_update`) and, left out, it follows the wheels' turn
    (:func:`step`). Before, the gate blamed the wheels: their heading was pulled onto the
    dead gyro's for the 0.5 s until the HAL flagged the code stuck, and bench.diagnosis'
    gyro that dies in a turn ended ~3 m from the truth. It is fused again once it has
    agreed with the wheels' turn rate (low-passed over 0.5 s, within the plausibility
    monitor's bound, 5 deg/s) for ``_GYRO_READMIT_TICKS`` in a row and *lived* on at
    least half of them (its value moved by a tenth of a code from the tick before: a
    dead or frozen gyro does not, a live one's noise does on most ticks)."""
    if not state.gyro_suspended:
        return False, 0, 0
    if not (frame.gyro_valid and math.isfinite(frame.yaw_rate_rps) and wheels_ok):
        return True, 0, 0
    if abs(gyro_rate - watch.turn_rate_lp_rps) >= plausibility.GYRO_BOUND_RPS:
        return True, 0, 0
    moved = (
        abs(frame.yaw_rate_rps - state.gyro_raw_rps) > _FROZEN_CODES * params.gyro_resolution_rps
    )
    agreeing = state.gyro_agreeing_ticks + 1
    lived = state.gyro_lived_ticks + (1 if moved else 0)
    readmit = agreeing >= _GYRO_READMIT_TICKS and 2 * lived >= agreeing
    if readmit:
        return False, 0, 0
    return True, agreeing, lived


_STOPPED_ENCODER_TICKS = 2
"""ticks in a row a wheel must read no motion against the other wheel and the gyro before
its encoder counts as stopped (one tick is a count's flicker or a late sample)"""


def _stopped_encoder(
    still: tuple[int, int],
    frame: SensorFrame,
    wheels_ok: bool,
    gyro_ok: bool,
    yaw_rate: float,
    track: float,
    params: ErrorModelParams,
) -> tuple[str, tuple[int, int]]:
    """Which wheel's encoder has stopped while the wheel rolls ("left_wheel",
    "right_wheel" or ""), and the ticks in a row each wheel read no motion against the
    other wheel and the gyro.

    A wheel rolls as far as the other one less the turn: d_left = d_right - omega track dt
    (and the other way round). A wheel that read at most 1.5 counts in a tick while the
    other wheel and the gyro say it rolled more than 5 counts, more than half the other
    wheel's travel and at least ``stopped_encoder_min_speed_mps`` (0.1 m/s), for
    ``_STOPPED_ENCODER_TICKS`` ticks in a row, has lost its pulses (a broken wire, a
    dirty disk, a counter that froze): nothing else reads 0 then. Not
    such a case: a wheel standing in a pivot about it (its predicted travel is ~0, within
    the track's tolerance times the other's: the half), and a stop, where each side
    reaches 0 at its own time (the Husky's wheel speeds: one side at 0, the other at
    0.01 m/s for a few ticks, 1000 of its 0.01 mm counts a second; with the 5 counts alone
    that raised two false encoder_stopped alarms on its drive).

    The filter then takes that wheel's travel from the other wheel and the gyro and
    de-weights the wheels (their heading follows the gyro, so Eq. 11 learns nothing from
    it), as it leaves a dead gyro or accelerometer out (:mod:`fusion.plausibility`).
    Before, it fused the zero: the speed fell to half, bench.diagnosis' encoder stops of
    1.3-2.6 s at 1 m/s cost 0.5-1.35 m of end-point error (0.06-0.27 m without the
    fault), and the wheel scales that the stop had moved raised alarms for seconds after
    it. Raw distances are compared (the calibration is what a bad sensor corrupts); the
    gyro rate is compensated (its bias is 10^-3 of the bound)."""
    if not (wheels_ok and gyro_ok):
        return "", (0, 0)
    dt = frame.dt_s
    resolution = params.wheel_resolution_m
    quiet = 1.5 * resolution
    moving = max(5.0 * resolution, params.stopped_encoder_min_speed_mps * dt)
    turn = yaw_rate * track * dt
    d_left, d_right = frame.d_left_m, frame.d_right_m
    left_should, right_should = d_right - turn, d_left + turn
    left = (
        still[0] + 1
        if abs(d_left) <= quiet and abs(left_should) > max(moving, 0.5 * abs(d_right))
        else 0
    )
    right = (
        still[1] + 1
        if abs(d_right) <= quiet and abs(right_should) > max(moving, 0.5 * abs(d_left))
        else 0
    )
    if left >= _STOPPED_ENCODER_TICKS and left >= right:
        return "left_wheel", (left, right)
    if right >= _STOPPED_ENCODER_TICKS:
        return "right_wheel", (left, right)
    return "", (left, right)


def detect_rest(
    state: FilterState, frame: SensorFrame, wheels_ok: bool, params: ErrorModelParams, dt: float
) -> tuple[float, float, float, bool]:
    """Zero-velocity detection from the wheels: (quiet run s, net left m, net right m,
    wheels standing).

    Real encoders at rest do not read exactly zero: a wheel standing on a code edge
    toggles by a count, a bus wheel speed flickers by one code (0.01 km/h) or reads 0
    below a crawl. A tick is *quiet* when each wheel moved at most
    ``max(rest_speed_mps * dt, 1.5 counts)``; the wheels are *standing* after
    ``rest_min_s`` of quiet ticks whose net travel, per wheel, is below
    ``rest_speed_mps`` on average (a count back and forth nets zero; a steady crawl does
    not). The compensated gyro rate must also be small (checked by the caller): a robot
    turning on the spot keeps its wheels' mean near zero only if it turns both ways.
    A crawl slower than ``rest_speed_mps`` (1 cm/s) is taken as rest: the zero-velocity
    update then errs by less than that speed, far below what it corrects.
    """
    if not wheels_ok:
        return 0.0, 0.0, 0.0, False
    tick_limit = max(params.rest_speed_mps * dt, 1.5 * params.wheel_resolution_m)
    d_left = frame.d_left_m
    d_right = frame.d_right_m
    if abs(d_left) > tick_limit or abs(d_right) > tick_limit:
        return 0.0, 0.0, 0.0, False
    still_s = state.still_s + dt
    net_left = state.rest_net_left_m + d_left
    net_right = state.rest_net_right_m + d_right
    # the net travel may include one count of dither on top of the mean speed
    allowed = params.rest_speed_mps * still_s + params.wheel_resolution_m
    standing = (
        still_s >= params.rest_min_s and abs(net_left) <= allowed and abs(net_right) <= allowed
    )
    if still_s >= params.rest_min_s and not standing:
        # a slow steady crawl (net travel above allowed): start a new quiet run here
        return dt, d_left, d_right, False
    return still_s, net_left, net_right, standing


_ADAPTATION_START = 10  # the memory of the first update, in updates


def adapt_heading_noise_scale(
    scale: float, nis: float, updates: int, params: ErrorModelParams
) -> float:
    """The factor on the wheels' modelled heading noise, after one Eq. 11 update in motion.

    The wheels' heading noise is a property of the vehicle, not of its sensors: a car's
    rear wheels roll (a few mm of slip per metre), a skid-steer robot's wheels scrub
    sideways in every turn, so the same right-minus-left distance is a much worse heading
    on it. One setting serves both only if the filter measures it. posd does so by
    covariance matching on Eq. 11's innovations (Mehra, "Approaches to adaptive
    filtering", IEEE TAC 1972; the innovation-based adaptive filter of Mohamed & Schwarz,
    J. Geodesy 1999): a consistent filter has E[nu^2 / S] = 1, so the scale moves in
    log space by (NIS - 1) / N per update, N = ``heading_noise_adaptation_updates``
    (100 updates = 10 s of motion), until the innovations' spread matches what the model
    predicts. NIS is clipped at the gate's threshold (a slip burst moves it by at most
    that much per update, and is handled by the change detection), and the scale stays in
    [1, ``heading_noise_scale_max``]: never *more* trust in the wheels than their
    specification gives. Updates made while the wheels are de-weighted, at rest or
    invalid are not used (their S is not the model's).
    """
    n = min(params.heading_noise_adaptation_updates, _ADAPTATION_START + updates)
    gate = kalman.chi2_quantile(params.gate_probability, 1)
    step_log = (min(nis, gate) - 1.0) / n
    log_scale = math.log(scale) + step_log
    return min(max(math.exp(log_scale), 1.0), params.heading_noise_scale_max)


_WHEEL_CAUSES = ("wheel_slip", "sustained_wheel_slip")


def _wheel_event_open(open_events: OpenEvents) -> bool:
    """A wheel_slip or sustained_wheel_slip event is open."""
    return any(event.cause in _WHEEL_CAUSES for event in open_events.events)


_ALARM_CAUSES = (
    "wheel_slip",
    "encoder_stopped",
    "sustained_wheel_slip",
    "gyro_bias_change",
)
_HEADING_SOURCE = "odometry_gyro_heading"
_FROZEN_TICKS = 5  # ticks in a row: a frozen code, the prefilter settled on it
_FROZEN_CODES = 0.1
"""a gyro value that moved by less than a tenth of a code in a tick has not moved"""
_PERIOD_VOTE_MIN_RPS = 0.03
"""a period's vote (the mean of a_y / v over 0.1 s against the gyro and the wheels) names
a sensor only beyond 0.03 rad/s: three times the noise of that mean at 1 m/s (the 10-bit
accelerometer's 3.9 mg code, 1 mg of noise, ~0.01 m/s^2 over ten ticks)"""
_SHAPE_STRONG_BIC = 6.0
"""|BIC| of step against ramp beyond which the shape names the sensor: "strong" evidence
on Kass & Raftery's scale (2 ln of the Bayes factor, 1995), not a value of ours"""
_ALONG_SIGMAS = 3.0  # the wheels' travel against the accelerometer's names ahead/behind


def _rest_gyro_alarm(
    consts: _TickConstants,
    st: UpdateStatus,
    at_rest: bool,
    stats: AlarmStatistics,
    clear: int,
    open_events: OpenEvents,
    events: list[ChangeEvent],
) -> tuple[OpenEvents, AlarmStatistics, int]:
    """At rest only the gyro turns: the zero-velocity update's gyro row (the mean rate
    less the bias estimate, against its variance R + P_bg) through the same alarm tests
    (:func:`fusion.change_detection.alarm_step`, its own statistics, armed at once: the
    gyro noise at rest is the sensor's, which the filter models), a ``gyro_bias_change``
    named with its size when one fires."""
    params = consts.params
    n = len(st.innovation)
    # the rows: the speed (at rest) first, then the gyro if it was valid all along, then
    # the accelerometer's two (see _update_and_feed_back)
    if at_rest and n in (2, 4):
        row = 1
    elif not at_rest and n in (1, 3):
        row = 0
    else:
        return open_events, stats, clear
    nu = st.innovation[row]
    s_g = st.innovation_variance[row]
    alpha = params.alarm_rate_per_min * consts.period_ticks * consts.dt / 60.0
    stats, verdict = alarm_step(
        stats,
        nu * nu / s_g,
        nu,
        s_g,
        alpha,
        learn=True,
        arm_updates=0,
        memory_updates=params.alarm_memory_updates,
    )
    if not (verdict.transient or verdict.sustained):
        clear += 1
        if clear >= params.event_clear_updates:
            open_events, ev = open_events.close("gyro_bias_change", st.t_ns)
            if ev is not None:
                events.append(ev)
        return open_events, stats, clear
    test = (
        f"NIS {nu * nu / s_g:.1f} above the alarm threshold {verdict.threshold:.1f}"
        if verdict.transient
        else f"CUSUM +{verdict.cusum_positive:.1f}/-{verdict.cusum_negative:.1f} sigma crossed "
        "its threshold"
    )
    size = math.degrees(nu)
    open_events, ev = open_events.open(
        "gyro_bias_change",
        "zero_velocity",
        st.t_ns,
        f"the gyro: standing still it reads {size:+.3f} deg/s beyond its bias estimate "
        f"(sigma {math.degrees(math.sqrt(s_g)):.3f}); zero-velocity update, {test} "
        f"({params.alarm_rate_per_min:g} false alarms/min on normal data)",
        "gyro",
        size,
        "deg/s",
    )
    if ev is not None:
        events.append(ev)
    return open_events, stats, 0


def _alarm_evidence(
    ev: AlarmEvidence,
    frame: SensorFrame,
    params: ErrorModelParams,
    wheels_ok: bool,
    gyro_ok: bool,
    accel_ok: bool,
    d_left: float,
    d_right: float,
    track: float,
    v_a_mid: float,
    watch: plausibility.PlausibilityState,
    previous: plausibility.PlausibilityState,
    speed: float,
    yaw_rate: float,
) -> AlarmEvidence:
    """One tick's evidence for :func:`_heading_alarm` (raw values where the plausibility
    monitor's averages are raw, so that they compare; for :func:`_baseline_vote` raw
    sums and the load transfer's input, compensated per period, :class:`VotePeriod`)."""
    dt = frame.dt_s
    resolution = params.wheel_resolution_m
    travel_left, travel_right = ev.travel_left_m, ev.travel_right_m
    along, along_ticks = ev.along_m, ev.along_ticks
    left_still = right_still = 0
    if wheels_ok:
        raw_left, raw_right = abs(frame.d_left_m), abs(frame.d_right_m)
        travel_left += raw_left
        travel_right += raw_right
        quiet, moving = 1.5 * resolution, 5.0 * resolution
        left_still = ev.left_still_ticks + 1 if raw_left <= quiet and raw_right > moving else 0
        right_still = ev.right_still_ticks + 1 if raw_right <= quiet and raw_left > moving else 0
        if accel_ok:
            along += 0.5 * (d_left + d_right) - v_a_mid * dt
            along_ticks += 1
    frozen = 0
    step, step_sign = ev.gyro_step_rps, ev.gyro_step_sign
    if gyro_ok:
        signed = frame.yaw_rate_rps - ev.last_yaw_rate
        change = abs(signed)
        still = change < _FROZEN_CODES * params.gyro_resolution_rps
        frozen = ev.gyro_frozen_ticks + 1 if still else 0
        if change > step:  # (NaN before the first valid value: never)
            step, step_sign = change, math.copysign(1.0, signed)
    vote_ticks, vote_gyro, vote_wheels = ev.vote_ticks, ev.vote_gyro_rps, ev.vote_wheels_rps
    vote_inv_speed, vote_transfer = ev.vote_inv_speed, ev.vote_transfer
    vote_yaw, vote_left, vote_right, vote_accel = (
        ev.vote_yaw_rps,
        ev.vote_left_mps,
        ev.vote_right_mps,
        ev.vote_accel_rps,
    )
    speed_lp = watch.speed_lp_mps
    if (
        wheels_ok
        and gyro_ok
        and accel_ok
        and math.isfinite(previous.speed_lp_mps)
        and abs(speed_lp) >= plausibility.VOTE_MIN_SPEED_MPS
        and abs(speed_lp - previous.speed_lp_mps) < plausibility.VOTE_STEADY_ACCEL_MPS2 * dt
        and abs(watch.turn_rate_lp_rps - previous.turn_rate_lp_rps)
        < plausibility.VOTE_STEADY_TURN_RPS2 * dt
    ):
        accel_rate = frame.accel_y_mps2 / speed_lp
        g = frame.yaw_rate_rps - accel_rate
        wh = (frame.d_right_m - frame.d_left_m) / (track * dt) - accel_rate
        vote_ticks += 1
        vote_gyro += g
        vote_wheels += wh
        vote_inv_speed += 1.0 / speed_lp
        vote_yaw += frame.yaw_rate_rps
        vote_left += frame.d_left_m / dt
        vote_right += frame.d_right_m / dt
        vote_accel += accel_rate
        vote_transfer += speed * speed * yaw_rate
    return AlarmEvidence(
        travel_left,
        travel_right,
        along,
        along_ticks,
        vote_ticks,
        vote_gyro,
        vote_wheels,
        left_still,
        right_still,
        frozen,
        frame.yaw_rate_rps if gyro_ok else ev.last_yaw_rate,
        step,
        step_sign,
        ev.previous_gyro_step_rps,
        ev.previous_gyro_step_sign,
        ev.previous_along_m,
        ev.previous_along_ticks,
        ev.recent_innovations,
        ev.recent_votes,
        vote_inv_speed,
        vote_yaw,
        vote_left,
        vote_right,
        vote_accel,
        vote_transfer,
    )


def _period_vote(
    evidence: AlarmEvidence,
    watch: plausibility.PlausibilityState | None,
    period_ticks: int,
) -> tuple[str | None, float, str]:
    """Which of the gyro and the wheels moved this period against the lateral
    accelerometer's a_y / v (the period's raw mean less the monitor's raw 20 s average,
    in which the sensors' constant biases cancel): ("gyro" | "wheels" | None, how far it
    moved in rad/s, the evidence in words); see :func:`_moved_alone`."""
    n = evidence.vote_ticks
    if watch is None or not _vote_ready(watch, n, period_ticks):
        return None, 0.0, ""
    moved_gyro = evidence.vote_gyro_rps / n - watch.gyro_vote_slow_rps
    moved_wheels = evidence.vote_wheels_rps / n - watch.wheels_vote_slow_rps
    return _moved_alone(moved_gyro, moved_wheels, n, period_ticks, "this period")


def _excursion_vote(
    evidence: AlarmEvidence,
    watch: plausibility.PlausibilityState | None,
    period_ticks: int,
    run_updates: int,
    nu: float,
) -> tuple[str | None, float, str]:
    """The same as :func:`_period_vote` for a sustained change, over the updates since it
    began (Page's estimate: the firing CUSUM's last zero, ``run_updates`` ago), on the
    compensated witnesses of :func:`_baseline_vote` against their own 20 s average
    (``AlarmEvidence.slow_votes``), and only with a move that explains Eq. 11's
    innovation nu (as the baseline vote). It is asked when the baseline vote abstains: too
    few steady periods just before the change (a turn's entry or end), or no strong
    evidence. Raw, against the monitor's raw 20 s average, it compared a window in a turn
    with a level from mostly straight driving, and that difference moves with the turn
    rate (track error, load transfer; see :func:`_baseline_vote`). bench.diagnosis, 40
    runs: bias steps named right 29 -> 30, the tyres 36 -> 37 (three draws where the raw
    vote named the wrong sensor now abstain, and a later vote or the default names the
    right one; one tyre draw goes the other way). With the sign check on the monitor's
    vote too (:func:`_explains`): the bias steps 29, the tyres 38 (a bias draw that the
    monitor had named the gyro with a move of the wrong sign goes to the default)."""
    votes = evidence.recent_votes[-max(1, run_updates) :]
    n = sum(v.ticks for v in votes)
    slow_gyro, slow_wheels = evidence.slow_votes
    if watch is None or not _vote_ready(watch, n, period_ticks) or math.isnan(slow_gyro):
        return None, 0.0, ""
    sums = [_witness_sums(v, v) for v in votes]
    moved_gyro = sum(g for g, _ in sums) / n - slow_gyro
    moved_wheels = sum(w for _, w in sums) / n - slow_wheels
    window = f"its last {n} ticks of steady motion (compensated)"
    culprit, moved, words = _moved_alone(moved_gyro, moved_wheels, n, period_ticks, window)
    if not _explains(culprit, moved, nu):
        return None, 0.0, words
    return culprit, moved, words


def _vote_ready(watch: plausibility.PlausibilityState, n: int, period_ticks: int) -> bool:
    """Whether a vote over ``n`` steady ticks may speak: the monitor has seen
    ``VOTE_READY_S`` of motion, and the window holds at least half a period's ticks."""
    return watch.vote_motion_s >= plausibility.VOTE_READY_S and n >= max(1, period_ticks // 2)


def _explains(culprit: str | None, moved: float, nu: float) -> bool:
    """Whether a vote's move (rad/s) explains Eq. 11's innovation nu = theta_e - theta_g:
    a gyro that turns faster lowers it, wheels that do raise it. A vote for a sensor
    whose move has the other sign is no evidence against it (no vote is: True)."""
    if culprit == "gyro":
        return moved * nu < 0.0
    if culprit == "wheels":
        return moved * nu > 0.0
    return True


def _moved_alone(
    moved_gyro: float, moved_wheels: float, n: int, period_ticks: int, window: str
) -> tuple[str | None, float, str]:
    """The verdict of a window's moves against a_y / v (rad/s, over ``n`` steady ticks):
    the sensor that moved beyond the bound and twice as far as the other. The bound is
    ``_PERIOD_VOTE_MIN_RPS`` for one period, shrinking as 1 / sqrt(periods) over a longer
    window, to the monitor's own ``VOTE_MIN_RPS``."""
    words = (
        f"against the lateral accelerometer's a_y/v over {window} the gyro moved "
        f"{math.degrees(moved_gyro):+.2f} deg/s, the wheels {math.degrees(moved_wheels):+.2f} deg/s"
    )
    bound = max(
        plausibility.VOTE_MIN_RPS, _PERIOD_VOTE_MIN_RPS / math.sqrt(n / max(1, period_ticks))
    )
    if abs(moved_gyro) > bound and abs(moved_gyro) > 2.0 * abs(moved_wheels):
        return "gyro", moved_gyro, words
    if abs(moved_wheels) > bound and abs(moved_wheels) > 2.0 * abs(moved_gyro):
        return "wheels", moved_wheels, words
    return None, 0.0, words


_BASELINE_VOTE_UPDATES = 20
"""updates (2 s) before a sustained change began from which :func:`_baseline_vote` takes
each sensor's level against the accelerometer"""
_MAD_TO_SIGMA = 1.4826  # the normal distribution's sigma per median absolute deviation
_BASELINE_VOTE_STRONG = 6.0
"""2 ln of the likelihood ratio by which one sensor's "it moved" must beat each of the two
other hypotheses for the vote to name it: "strong" on Kass & Raftery's scale, as
:data:`_SHAPE_STRONG_BIC`"""


def _baseline_vote(
    evidence: AlarmEvidence,
    run_updates: int,
    nu: float,
    *,
    accel_bias_rw: float,
    period_s: float,
) -> tuple[str | None, float, str]:
    """Which of the gyro and the wheels moved when a sustained change began, against the
    lateral accelerometer's a_y / v: ("gyro" | "wheels" | None, how far it moved in
    rad/s, the evidence in words).

    Three witnesses of the yaw rate: a gyro fault moves (gyro - a_y / v) and leaves
    (wheels - a_y / v) where it was; a wheel fault the other way round (parity). Each
    difference's level is taken from the ``_BASELINE_VOTE_UPDATES`` updates before the
    change began (Page's estimate: the firing CUSUM's last zero, ``run_updates`` ago), not
    from a long average: the accelerometer's bias walks (~1 mg in 12 s on the paper's
    robot, 0.6 deg/s of a_y / v at 1 m/s), and bench.diagnosis_ceiling measured what the
    baseline's length costs: a 1 deg/s step seen in 1 s with d = 4.2 from the 1-2 s before
    it, 2.7 from 4 s, 0.7 from 8 s. The moves are scored by the spread of the baseline's
    own period means (z; median and MAD, robust to a period of a turn's end that passed as
    steady), and three hypotheses, each with its one move fitted: the gyro moved
    (-2 ln L = z_wheels^2), the wheels moved (z_gyro^2), the accelerometer's own level
    moved (both alike: their weighted spread about a common move). A sensor is named only
    when its hypothesis beats both others by 2 ln LR > ``_BASELINE_VOTE_STRONG`` and its
    move explains Eq. 11's innovation nu = theta_e - theta_g (a gyro that turns faster
    lowers it, wheels that do raise it). None when the windows hold too few steady
    ticks.

    The witnesses compared are the sensors as the filter uses them, not raw: the gyro
    through its learnt scale, the wheels through their learnt scales and track, less the
    turn's load transfer c v^2 omega with the factor c that Eq. 11's alarm learnt for its
    turn signature (:func:`_turn_signature`; 0 until it is significant). A raw witness's
    normal level moves with the turn rate (the virtual robot: raw gyro - wheels +0.35
    deg/s in a straight, -1.4 deg/s in its -30 deg/s turn: a 1.3 % track error and the
    load transfer), so a change that began near a turn's entry or end compared levels
    across it and blamed the wheels for a gyro bias step. Compensated, the difference
    holds within ~0.3 deg/s from the turn to the straight after it on 7 of 8 clean draws,
    and bench.diagnosis' bias steps are named right 29/40 (26/40 raw), the tyres 36/40
    either way. The vote since the change began (:func:`_excursion_vote`) uses them too;
    this period's vote and the monitor's compare raw values against the plausibility
    monitor's raw 20 s averages.

    Both windows are compensated with one calibration, the one in force as the change
    began (each period keeps its raw sums and its calibration, :class:`VotePeriod`):
    after the onset the filter takes the change into the calibration (a tyre's drift into
    the gyro's scale and the track in a turn), and a witness compensated with that
    calibration moves for a sensor that did not. bench.diagnosis, 40 runs of bias steps
    and tyres at seeds 0 and 100: the tyres named right 38 -> 38 and 33 -> 35 (two
    draws the gyro had been blamed for now go to the wheels' vote), the bias steps 28 ->
    28 and 25 -> 25; 20 runs of every class and both real drives: the same figures.

    The two moves are not independent: both differences hold -a_y / v, and the
    accelerometer's bias walks between the windows (``accel_bias_rw``, the filter's own
    model: 3e-3 m/s^2/sqrt(s), 0.2 deg/s of a_y / v at 1 m/s over 1.5 s) by as much as a
    small step. That walk is a common term of the moves' covariance, and each
    hypothesis's -2 ln L is its generalised least-squares fit (its one move fitted out;
    with no walk these are the z^2 above). Before, a walk of the
    accelerometer's level by a few tenths of a deg/s during a tyre's slow drift read as
    "the gyro moved" at z 7. bench.diagnosis, 40 runs at seeds 0 and 100: the tyres
    named 38 -> 40 and 35 -> 36, the bias steps 28 -> 28 and 25 -> 25 (with twice the
    walk: bias 26, tyres 40 at seed 0)."""
    recent = evidence.recent_votes
    run = max(1, run_updates)
    if len(recent) < run:
        return None, 0.0, ""
    held = recent[-run]  # the calibration in force as the change began
    window = recent[-run - _BASELINE_VOTE_UPDATES :]
    votes = [(v.ticks, *_witness_sums(v, held)) for v in window]
    after, before = votes[-run:], votes[:-run]
    n_after = sum(v[0] for v in after)
    periods = [v for v in before if v[0] > 0]
    n_before = sum(v[0] for v in periods)
    if len(periods) < _BASELINE_VOTE_UPDATES // 2 or n_after < 5:
        return None, 0.0, ""
    ticks_per_period = n_before / len(periods)
    moved, z, se_of = [], [], []
    for i in (1, 2):
        # robust (median, MAD): a period or two of a turn's end that passed as steady
        # would set both the level and its spread
        period_means = np.array([v[i] / v[0] for v in periods])
        level = float(np.median(period_means))
        mad = float(np.median(np.abs(period_means - level)))
        sigma_tick = _MAD_TO_SIGMA * mad * math.sqrt(ticks_per_period)
        move = sum(v[i] for v in after) / n_after - level
        se = sigma_tick * math.sqrt(1.0 / n_after + 1.0 / n_before)
        moved.append(move)
        se_of.append(se)
        z.append(move / se if se > 0.0 else 0.0)
    # the accelerometer's bias walks between the windows (their centres gap_s apart) and
    # moves both differences alike: a common term of their covariance
    inv_speed = sum(v.inv_speed for v in window) / max(1, sum(v.ticks for v in window))
    gap_s = 0.5 * (len(before) + run) * period_s
    walk = accel_bias_rw * math.sqrt(gap_s) * inv_speed  # rad/s of a_y / v
    if min(se_of) > 0.0 and math.isfinite(walk):
        # C = diag(a, b) + c 11'. Each hypothesis's move fitted out leaves one marginal:
        # the gyro's (its move free) leaves the wheels' difference, m_w^2 / (b + c); the
        # wheels' leaves m_g^2 / (a + c); a common move leaves m_g - m_w, whose variance
        # holds no walk, (m_g - m_w)^2 / (a + b). (Closed forms: a walk far above the
        # windows' spread would cancel an inverted C to nothing.)
        a, b, c = se_of[0] ** 2, se_of[1] ** 2, walk**2
        l_gyro = moved[1] ** 2 / (b + c)
        l_wheels = moved[0] ** 2 / (a + c)
        accel_fit = (moved[0] - moved[1]) ** 2 / (a + b)
    else:
        l_gyro, l_wheels, accel_fit = z[1] ** 2, z[0] ** 2, 0.0
    llr = l_wheels - l_gyro
    words = (
        f"against the lateral accelerometer's a_y/v, from the {len(periods)} updates before "
        f"the change to its {n_after} steady ticks, the gyro moved "
        f"{math.degrees(moved[0]):+.2f} deg/s (z {z[0]:+.1f}), the wheels "
        f"{math.degrees(moved[1]):+.2f} deg/s (z {z[1]:+.1f}): 2 ln LR gyro:wheels {llr:+.1f}"
    )
    strong = _BASELINE_VOTE_STRONG
    if llr > strong and accel_fit - l_gyro > strong and _explains("gyro", moved[0], nu):
        return "gyro", moved[0], words
    if -llr > strong and accel_fit - l_wheels > strong and _explains("wheels", moved[1], nu):
        return "wheels", moved[1], words
    return None, 0.0, words


_GYRO_JUMP_FACTOR = 2.0
"""a one-tick change of the gyro value beyond twice the largest of normal operation"""
_GYRO_FROZEN_FACTOR = 2


def _gyro_misbehaved(
    evidence: AlarmEvidence, stats: AlarmStatistics, nu: float, period_s: float
) -> tuple[float, str] | None:
    """The gyro did, around this alarm, what it never did while the alarm statistics
    learnt what is normal, in the direction that explains Eq. 11's innovation: (size in
    deg/s, what it did in words), else None.

    Two sensors that disagree cannot say which of them is wrong; a sensor that behaves
    as it never behaves when working can. What is normal is learnt on the vehicle, not
    assumed: a car's CAN yaw signal holds one code for seconds and changes by one code
    per tick, a skid-steer's IMU on grass jumps by 0.16 rad/s in a tick, the paper's
    gyro through its prefilter changes by at most 0.03 rad/s. So:

    - **a jump**: the gyro value changed in one tick (this period or the last) by more
      than ``_GYRO_JUMP_FACTOR`` times the largest one-tick change seen in normal
      operation, and in the direction that moves the gyro heading away from the wheels'
      (nu = theta_e - theta_g falls when the gyro rate jumps up): a gyro that died to its
      zero-rate code in a turn, or a bias step. A real yaw motion that fast would have
      jolted the gyro as hard in normal operation too.
    - **frozen**: the gyro value has not moved (by a tenth of a code: a frozen code through
      the prefilter settles to that within a few ticks) for more than
      ``_GYRO_FROZEN_FACTOR`` times the longest such run of normal operation and at least
      ``_FROZEN_TICKS`` ticks: a live, noisy gyro never holds its value; one whose bus
      signal holds codes for seconds learns so and is not suspected.

    Nothing is suspected before the statistics have seen the gyro move at all."""
    if stats.gyro_step_normal_rps <= 0.0:
        return None
    step, sign = evidence.gyro_step_rps, evidence.gyro_step_sign
    if evidence.previous_gyro_step_rps > step:
        step, sign = evidence.previous_gyro_step_rps, evidence.previous_gyro_step_sign
    normal = stats.gyro_step_normal_rps
    if step > _GYRO_JUMP_FACTOR * normal and sign * nu < 0.0:
        return math.degrees(sign * step), (
            f"its value jumped {math.degrees(sign * step):+.2f} deg/s in one tick, beyond "
            f"{_GYRO_JUMP_FACTOR:g} x the largest one-tick change of normal operation "
            f"({math.degrees(normal):.3f} deg/s), away from the wheels' turn"
        )
    frozen, normal_frozen = evidence.gyro_frozen_ticks, stats.gyro_frozen_normal_ticks
    if frozen >= max(_FROZEN_TICKS, _GYRO_FROZEN_FACTOR * normal_frozen + 1):
        # the size: how fast the headings parted over the update period
        return math.degrees(-nu / period_s), (
            f"its value has not moved for {frozen} ticks (frozen?; the longest such run "
            f"of normal operation: {normal_frozen} ticks) while the wheels' heading "
            "parted from it"
        )
    return None


def _learnt_variance(variance: float, value: float, n: float) -> float:
    """An exponentially weighted mean of ``value**2`` over about ``n`` updates (the first
    value itself when nothing is learnt yet, ``variance`` NaN)."""
    square = value * value
    return square if not math.isfinite(variance) else variance + (square - variance) / n


class _AlarmSettings(TypedDict):
    arm_updates: int
    memory_updates: int
    prior_updates: float


def _heading_alarm_settings(params: ErrorModelParams) -> _AlarmSettings:
    """The arguments of Eq. 11's alarm tests (:func:`alarm_step`), in one place: the
    load-transfer factor c that the naming votes take off the wheels is read with these
    same arguments (:func:`applied_offset_gain`), so that the votes and the test always
    use one c (0 before the tests are armed). The prior is worth
    ``BOUND_PRIOR_UPDATES``: the wheels' heading noise is a bound, not a measurement."""
    return {
        "arm_updates": params.alarm_arm_updates,
        "memory_updates": params.alarm_memory_updates,
        "prior_updates": BOUND_PRIOR_UPDATES,
    }


def _heading_alarm(
    consts: _TickConstants,
    st: UpdateStatus,
    stats: AlarmStatistics,
    clear: int,
    open_events: OpenEvents,
    events: list[ChangeEvent],
    acc: PeriodAccumulator,
    track: float,
    learn: bool,
    evidence: AlarmEvidence,
    watch: plausibility.PlausibilityState | None,
    turn_regressor: float = 0.0,
) -> tuple[OpenEvents, AlarmStatistics, int]:
    """The reported events of Eq. 11 (issue 18): the alarm tests of
    :func:`fusion.change_detection.alarm_step` on this update's innovation, and, when one
    fires, what is at fault, how much, and the evidence. Appends to ``events``.

    Which component, in this order: a wheel that read no motion on its last ticks while the
    other moved (``encoder_stopped``); a gyro that did what it never does in normal
    operation (:func:`_gyro_misbehaved`); for a sustained change, the sensor that moved
    alone against the lateral accelerometer since the change began, with strong evidence
    (:func:`_baseline_vote`: the wheels, or the gyro); for a sustained change (the
    CUSUM's alarm, not the NIS's) on which that vote abstains and whose innovations from
    ``SHAPE_BEFORE_UPDATES`` updates before the change began (Page's estimate: the firing
    CUSUM's last zero) *stepped* and stayed, with strong
    evidence (:func:`fusion.change_detection.step_or_ramp`, BIC > ``_SHAPE_STRONG_BIC``),
    the gyro; the sensor that the vote against the lateral accelerometer names, over this
    period (:func:`_period_vote`) or, for a sustained change, since it began
    (:func:`_excursion_vote`), then, for a sustained change, the monitor's 1 s vote
    (:func:`fusion.plausibility.heading_drift_culprit`; for a sustained change every vote
    counts only with a move that explains the innovation's sign, :func:`_explains`): the
    gyro is a
    ``gyro_bias_change`` (its text says when the gyro's value has not moved for
    ``_FROZEN_TICKS`` ticks: frozen, or dead), unless the change is strongly a *ramp*
    that grows (a discrepancy the filter is absorbing shrinks instead);
    else the wheels (``wheel_slip``, or ``sustained_wheel_slip`` from the CUSUM).

    Why the shape names a sensor: a wheel's reading changes in bursts (slip, a bump: the
    transient alarms) or steadily (a tyre losing pressure, wear, load: a ramp in the
    heading rate), while a gyro's bias jumps (a shock, a power or temperature transient)
    and stays. At the robot's 1 m/s the lateral accelerometer's a_y / v is off in common
    mode by up to +-0.6 deg/s (bench.diagnosis: a +1.0 deg/s bias step read as "gyro
    +0.36, wheels -0.82"), so its vote is the weaker witness and yields to a strong shape
    either way (bench.diagnosis, 20 draws each: bias steps named right 6 -> 10, tyres
    17 -> 19). A heading disagreement says that one wheel ran
    ahead *or* the other behind; the wheels' *mean* travel tells which (the wheel that read
    e more moves it by +e/2, the other reading e less by -e/2):

    - a transient alarm (a slip burst or bump, at most a period or two): the change of the
      wheels' mean travel less the accelerometer speed's from the period before to this
      one. The accelerometer's speed error between two Eq. 12 updates changes slowly, so
      the difference cancels it: on the clean simulated drive the period's own figure
      spreads by 1.3 mm, its change by 0.7 mm, against +-(0.5-2.5) mm of a 1-5 mm bump.
      The two hypotheses (+e/2 and -e/2, equally likely: a crack reads less, a bump more)
      are told apart by its sign, the maximum-likelihood choice under any symmetric noise
      (bench.diagnosis, 96 bumps: 94 named right against 46 by the period's own figure and
      its 3 sigma test; 100 slip bursts: 100 right);
    - a sustained alarm (the CUSUM: slip or a tyre losing radius over seconds, which moves
      that change by nothing measurable in one period): the period's own figure when it is
      beyond 3 sigma of its learnt normal spread (ahead: the wheels read more);
    - else the wheel ahead is named (a wheel spinning on its drive or a tyre losing radius
      reads more than it rolls), with the other reading in the text.

    An event ends after ``event_clear_updates`` updates in motion without an alarm (an
    encoder_stopped event only once both wheels read motion again)."""
    params = consts.params
    period_s = consts.period_ticks * consts.dt
    alpha = params.alarm_rate_per_min * period_s / 60.0
    nu = st.innovation[0]
    # what a turn's load transfer offsets the innovation by: the filter's own response to
    # it per unit of its factor (_turn_signature; alarm_step learns the factor)
    stats, verdict = alarm_step(
        stats,
        st.nis,
        nu,
        st.innovation_variance[0],
        alpha,
        learn=learn,
        regressor=turn_regressor,
        **_heading_alarm_settings(params),
    )
    t_ns = st.t_ns
    left_still = evidence.left_still_ticks > 0
    right_still = evidence.right_still_ticks > 0
    full = consts.period_ticks
    along = evidence.along_m if evidence.along_ticks == full else math.nan
    before = evidence.previous_along_m if evidence.previous_along_ticks == full else math.nan
    along_change = along - before  # (NaN unless both periods had every tick)
    alarm = verdict.transient or verdict.sustained
    if learn and not alarm:
        n = min(float(params.alarm_memory_updates), 10.0 + stats.updates)
        if math.isfinite(along):
            stats = stats._replace(along_variance=_learnt_variance(stats.along_variance, along, n))
        if math.isfinite(along_change):
            stats = stats._replace(
                along_change_variance=_learnt_variance(stats.along_change_variance, along_change, n)
            )
        stats = stats._replace(
            gyro_step_normal_rps=max(stats.gyro_step_normal_rps, evidence.gyro_step_rps),
            gyro_frozen_normal_ticks=max(
                stats.gyro_frozen_normal_ticks, evidence.gyro_frozen_ticks
            ),
        )
    if not alarm:
        if not learn:
            return open_events, stats, clear
        clear += 1
        if clear >= params.event_clear_updates:
            for cause in _ALARM_CAUSES:
                if cause == "encoder_stopped" and (left_still or right_still):
                    continue
                open_events, ev = open_events.close(cause, t_ns)
                if ev is not None:
                    events.append(ev)
        return open_events, stats, clear
    clear = 0
    if verdict.transient:
        test = f"NIS {st.nis:.1f} above the alarm threshold {verdict.threshold:.1f}"
    else:
        test = (
            f"CUSUM +{verdict.cusum_positive:.1f}/-{verdict.cusum_negative:.1f} sigma of "
            "the innovations' learnt scale crossed its threshold"
        )
    proof = (
        f"Eq. 11 heading innovation {nu:+.4f} rad, {test} ({params.alarm_rate_per_min:g} "
        f"false alarms/min on normal data; learnt: mean NIS {stats.scale:.3g}, "
        f"{100 * stats.exceed_rate:.1f} % beyond the 0.99 level)"
    )
    ahead, behind = ("right_wheel", "left_wheel") if nu > 0 else ("left_wheel", "right_wheel")
    travel = {"left_wheel": evidence.travel_left_m, "right_wheel": evidence.travel_right_m}
    resolution = params.wheel_resolution_m
    extra_m = abs(nu) * track
    parity: str | None = None  # the baseline vote's verdict (sustained changes only)
    if verdict.sustained:
        vote, moved, vote_words = _baseline_vote(
            evidence,
            verdict.cusum_run,
            nu,
            accel_bias_rw=params.accel_bias_rw,
            period_s=period_s,
        )
        parity = vote
        if vote is None:
            vote, moved, vote_words = _excursion_vote(
                evidence, watch, consts.period_ticks, verdict.cusum_run, nu
            )
        if vote is None and watch is not None:
            vote, moved, vote_words = plausibility.heading_drift_culprit(watch)
            if not _explains(vote, moved, nu):
                vote, moved = None, 0.0
    else:
        vote, moved, vote_words = _period_vote(evidence, watch, consts.period_ticks)
    # a sustained change's shape: a step or a ramp (None when the update's NIS alone
    # raised the alarm too: a jump of the heading itself, a bump, steps the innovation
    # as well); the innovations' learnt lag-1 correlation whitens the fit (step_or_ramp)
    recent = evidence.recent_innovations
    if verdict.sustained and not verdict.transient:
        recent = recent[-(verdict.cusum_run + SHAPE_BEFORE_UPDATES) :]
        shape = step_or_ramp(recent, stats.residual_lag1 / stats.residual_power)
    else:
        shape = None
    if (left_still and nu > 0) or (right_still and nu < 0):
        component = "left_wheel" if left_still else "right_wheel"
        other = "right_wheel" if left_still else "left_wheel"
        cause, size, unit = "encoder_stopped", travel[other], "m"
        ticks = evidence.left_still_ticks if left_still else evidence.right_still_ticks
        what = (
            f"the {component.replace('_', ' ')}: its encoder has read no motion for "
            f"{ticks * consts.dt:.2f} s while the {other.replace('_', ' ')} travelled "
            f"{size:.3f} m over the last {period_s:.2f} s and the gyro turned as if both rolled"
        )
    elif (misbehaved := _gyro_misbehaved(evidence, stats, nu, period_s)) is not None:
        cause, component = "gyro_bias_change", "gyro"
        size, unit = misbehaved
        what = f"the gyro: {unit}"
        unit = "deg/s"
    elif parity == "gyro":
        cause, component = "gyro_bias_change", "gyro"
        size, unit = math.degrees(moved), "deg/s"
        what = f"the gyro: its rate moved {size:+.2f} deg/s ({vote_words})"
    elif parity is None and shape is not None and shape.bic > _SHAPE_STRONG_BIC:
        # a strong step names the gyro before the lateral accelerometer's 20 s vote does
        # (the weaker witness at the robot's speeds, see the docstring)
        cause, component = "gyro_bias_change", "gyro"
        jump = float(np.mean(recent[shape.at :]) - np.mean(recent[: shape.at]))
        size, unit = math.degrees(-jump / period_s), "deg/s"
        what = (
            f"the gyro: Eq. 11's innovation stepped by {1000 * jump:+.2f} mrad "
            f"{(len(recent) - shape.at) * period_s:.1f} s ago and stayed (a step, not a "
            f"ramp: BIC {shape.bic:+.1f} over the last {len(recent)} updates), a bias "
            f"step of about {size:+.2f} deg/s; a wheel's reading drifts (tyre, load) or "
            "slips in bursts" + (f"; {vote_words}" if vote_words else "")
        )
    elif vote == "gyro" and not (
        shape is not None and shape.bic < -_SHAPE_STRONG_BIC and shape.slope * nu > 0.0
    ):
        cause, component = "gyro_bias_change", "gyro"
        size, unit = math.degrees(moved), "deg/s"
        what = f"the gyro: its rate moved {size:+.2f} deg/s ({vote_words})"
        if evidence.gyro_frozen_ticks >= _FROZEN_TICKS:
            what += (
                f"; its value has not moved for {evidence.gyro_frozen_ticks * consts.dt:.2f} s"
                " (frozen?)"
            )
    else:
        cause = "wheel_slip" if verdict.transient else "sustained_wheel_slip"
        sigma = math.sqrt(stats.along_variance) if math.isfinite(stats.along_variance) else 0.0
        change_var = stats.along_change_variance
        if verdict.transient and math.isfinite(along_change) and math.isfinite(change_var):
            # a jump of one wheel: which one, from the change of the wheels' mean travel
            # against the accelerometer's since the period before (see _heading_alarm)
            component = ahead if along_change >= 0.0 else behind
            side = (
                f"the wheels' mean travel against the accelerometer's changed "
                f"{1000 * along_change:+.1f} mm from the period before (normal spread "
                f"{1000 * math.sqrt(change_var):.1f} mm): the wheel that read "
                + ("more" if along_change >= 0.0 else "less")
            )
        elif math.isfinite(along) and sigma > 0.0 and abs(along) > _ALONG_SIGMAS * sigma:
            component = ahead if along > 0.0 else behind
            side = (
                f"the wheels' mean travel {1000 * along:+.1f} mm against the accelerometer's "
                f"(normal spread {1000 * sigma:.1f} mm) says "
                + ("ahead" if along > 0.0 else "behind")
            )
        else:
            component = ahead
            side = f"or the {behind.replace('_', ' ')} as far behind"
        size = 100.0 * extra_m / max(travel[component], resolution)
        unit = "%"
        kind = "slip or bump" if verdict.transient else "sustained slip or a tyre losing radius"
        direction = "ahead of" if component == ahead else "behind"
        what = (
            f"the {component.replace('_', ' ')} ran {1000 * extra_m:.1f} mm ({size:.1f} % of "
            f"its {100 * travel[component]:.1f} cm) {direction} the gyro's turn over the last "
            f"{period_s:.2f} s ({kind}; {side})" + (f"; {vote_words}" if vote_words else "")
        )
    open_events, ev = open_events.open(
        cause, _HEADING_SOURCE, t_ns, f"{what}; {proof}", component, size, unit
    )
    if ev is not None:
        events.append(ev)
    return open_events, stats, clear


def _turn_signature(
    signature: Array, F: Array, speed: float, yaw_rate: float, dt: float, sensed: bool
) -> Array:
    """One tick of the *signature* of a turn's load transfer (issue 18): what it does to
    the filter's estimation error, per unit of its unknown factor c.

    In a turn a car's load moves to its outer wheels, and the inner wheel slips more (on
    the robot's foam tyres; on radial car tyres much less): the wheels' heading gains c
    v a_y per second (a_y = v omega), an input the filter does not model. Its effect on
    the innovations is not c v a_y T alone: the filter absorbs part of it into the wheel
    scales while the turn lasts (the offset decays) and gives that back after it (the
    offset changes sign in the straight that follows; bench.diagnosis' clean runs: -1 mrad
    in the turn, then +1 mrad for 2 s). Those are the innovations' *failure signature* of
    an additive input (Willsky & Jones 1976, the GLR detector): the estimation error the
    input causes follows e(k+1) = F (I - K H) e(k) + G u(k), linear in c, so with
    sigma(k) its value for c = 1, Eq. 11's innovation carries c H sigma (k). This propagates
    sigma through this tick's F and adds the input u = v^2 omega dt to the odometry
    heading's error (only while the wheels and the gyro are valid: the turn rate is the
    gyro's); :func:`_through_update` applies each fused update's (I - K H). Only the
    alarm tests use it (as their regressor, c learnt there: no vehicle's factor is
    assumed); the filter's estimates do not depend on it."""
    moved: Array = F.dot(signature)
    if sensed:
        moved[S.TH_E] += speed * speed * yaw_rate * dt
    return moved


def _through_update(
    signature: Array, P: Array, H: Array, consider: NDArray[np.bool_] | None, R: Array
) -> Array:
    """``signature`` after an update from covariance P: (I - K H) sigma with the update's
    gain K = P H^T (H P H^T + R)^-1, its consider rows zero (:func:`kalman.update`'s)."""
    PHt = P.dot(H.T)
    seen = H.dot(signature)
    if seen.shape[0] == 1:  # (a scalar aid: S^-1 H sigma without a factorisation)
        weights = seen / (H.dot(PHt).item() + R.item())
    else:
        weights = np.linalg.solve(H.dot(PHt) + R, seen)
    correction: Array = PHt.dot(weights)  # K H sigma = P H^T (S^-1 H sigma)
    if consider is not None:
        correction[consider] = 0.0
    out: Array = signature - correction
    return out


def _update_and_feed_back(
    consts: _TickConstants,
    solutions: Solutions,
    cal: Calibration,
    P: Array,
    acc: PeriodAccumulator,
    t_ns: int,
    dt: float,
    track: float,
    yaw_rate: float,
    wheels_ok: bool,
    gyro_ok: bool,
    accel_ok: bool,
    at_rest: bool,
    deweighted: bool,
    open_events: OpenEvents,
    cusum: CusumState,
    clear_streak: int,
    events: list[ChangeEvent],
    rest: RestAccumulator | None = None,
    watch: plausibility.PlausibilityState | None = None,
    signature: Array = _NO_SIGNATURE,
    gyro_suspect: Callable[[float], bool] | None = None,
) -> tuple[
    Solutions,
    Calibration,
    Array,
    tuple[UpdateStatus, ...],
    OpenEvents,
    CusumState,
    int,
    Array,
]:
    """The updates of one period (Eqs. 11 and 12, the lateral aid, the zero-velocity
    update over ``rest``'s ticks) and the feedback; appends the change events to
    ``events``. ``signature`` (see :func:`_turn_signature`) goes through every fused
    update's (I - K H) and is returned with the rest."""
    params = consts.params
    consider = consts.consider
    statuses: list[UpdateStatus] = []
    x: Array = np.zeros(S.SIZE)
    # --- Eq. 11: odometry heading vs gyro heading ------------------------------------
    # Not while the wheels are quiet all period: the zero-velocity update takes the same
    # gyro samples as the bias (counting them twice would make the bias overconfident);
    # Eq. 11 is cumulative, so the heading difference of a skipped period is fused by the
    # next update in motion.
    if gyro_ok and acc.rest_ticks < acc.ticks:
        x, P, st, open_events, cusum, clear_streak, evs, fused_from = _heading_update(
            x,
            P,
            solutions,
            track,
            params,
            t_ns,
            open_events,
            cusum,
            clear_streak,
            wheels_ok,
            deweighted,
            yaw_rate,
            consts.gyro_lead_s - params.wheel_delay_s,
            consider,
            watch,
            gyro_suspect,
        )
        statuses.append(st)
        if st.fused:
            signature = _through_update(signature, fused_from[0], _H_EQ11, consider, fused_from[1])
        if evs:
            events.extend(evs)
    # --- Eq. 12: odometry position vs accelerometer position -----------------------
    if accel_ok and gyro_ok:
        # the accelerometer's solution trails by its filters' delay (less half a
        # tick, as for the gyro): advance it along its own velocity
        lead = solutions.v_a * (consts.accel_lead_s - params.wheel_delay_s)
        z = np.array(
            [
                solutions.x_e - (solutions.x_a + lead * math.cos(solutions.theta_g)),
                solutions.y_e - (solutions.y_a + lead * math.sin(solutions.theta_g)),
            ]
        )
        H = _H_EQ12
        R = consts.eq12_R
        P_prior = P
        x, P, st = kalman.update(
            x,
            P,
            z,
            H,
            R,
            source="odometry_accelerometer_position",
            t_ns=t_ns,
            consider=consts.eq12_consider,
            gate_probability=params.gate_probability,
        )
        statuses.append(st)
        if st.fused:
            signature = _through_update(signature, P_prior, H, consts.eq12_consider, R=R)
        if st.rejected:  # the accelerometer solution has diverged: re-seed it
            P[S.X_A, :] = P[S.X_E, :]
            P[:, S.X_A] = P[:, S.X_E]
            P[S.Y_A, :] = P[S.Y_E, :]
            P[:, S.Y_A] = P[:, S.Y_E]
            P[S.X_A, S.X_A] += 1.0
            P[S.Y_A, S.Y_A] += 1.0
            signature = _through_update(signature, P, H, consts.eq12_consider, R=R)
            x, P, st2 = kalman.update(
                x,
                P,
                z,
                H,
                R,
                source="odometry_accelerometer_position",
                t_ns=t_ns,
                consider=consts.eq12_consider,
            )
            statuses.append(_flagged(st2, rejected=True, fused=st2.fused, deweighted=True))
    # --- lateral aid: a_y = v omega + L domega/dt -------------------------------------
    period_ticks = consts.period_ticks
    if acc.lateral_ticks >= max(1, period_ticks // 2):
        n = acc.lateral_ticks
        v_mean = acc.sum_speed / n
        w_mean = acc.sum_yaw_rate / n
        z = np.array([acc.sum_lateral_residual / n])
        H = np.zeros((1, S.SIZE))
        H[0, S.B_AY] = 1.0
        H[0, S.B_G] = -v_mean
        H[0, S.S_G] = -v_mean * w_mean
        H[0, S.EPS_R] = -0.5 * w_mean * acc.sum_right_speed / n
        H[0, S.EPS_L] = -0.5 * w_mean * acc.sum_left_speed / n
        r = params.lateral_sigma_mps2**2 + consts.densities[1] ** 2 / (n * dt)
        P_prior = P
        x, P, st = kalman.update(
            x,
            P,
            z,
            H,
            np.array([[r]]),
            source="lateral_acceleration",
            t_ns=t_ns,
            consider=consider,
            gate_probability=params.gate_probability,
        )
        statuses.append(st)
        if st.fused:
            signature = _through_update(signature, P_prior, H, consider, R=np.array([[r]]))
    # --- zero-velocity update over the stop's ticks not yet fused ----------------------
    # The speed is zero; the mean raw gyro rate and specific force of the quiet ticks
    # since the last update are the biases (less the calibration already fed back). The
    # first update of a stop also takes the detection window's ticks (after
    # rest_settle_s), so that a 1 s stop gives ~0.8 s of data; Eq. 11 is not fused over
    # those ticks (it would count the same gyro samples twice).
    if rest is not None and rest.ticks:
        n = rest.ticks
        gyro_rows = rest.gyro_ticks == n
        accel_rows = rest.accel_ticks == n
        if n == consts.period_ticks and at_rest:
            rows = consts.zero_velocity[gyro_rows, accel_rows]
        else:
            rows = _zero_velocity_rows(
                params, consts.densities, n * dt, gyro_rows, accel_rows, speed_row=at_rest
            )
        values = [solutions.v_a] if at_rest else []
        if gyro_rows:
            values.append(rest.sum_yaw_rate / n - cal.gyro_bias_rps)
        if accel_rows:
            values.append(rest.sum_accel_x / n - cal.accel_bias_x_mps2)
            values.append(rest.sum_accel_y / n - cal.accel_bias_y_mps2)
        if values:
            z = np.array(values)
            gated_x, gated_P, st = kalman.update(
                x,
                P,
                z,
                rows.H,
                rows.R,
                source="zero_velocity",
                t_ns=t_ns,
                consider=consider,
                gate_probability=params.gate_probability,
            )
            if not st.rejected:
                signature = _through_update(signature, P, rows.H, consider, R=rows.R)
                x, P = gated_x, gated_P
            else:
                # the robot stands still whatever the innovation says: applied anyway,
                # after the accelerometer's states that diverged are re-seeded
                P = _reseeded_accelerometer(P, x, z, rows, params.gate_probability)
                signature = _through_update(signature, P, rows.H, consider, R=rows.R)
                x, P, _ = kalman.update(
                    x, P, z, rows.H, rows.R, source="zero_velocity", t_ns=t_ns, consider=consider
                )
                st = _flagged(st, rejected=True, fused=True, deweighted=False)
            statuses.append(st)
    # --- feedback: solutions minus their errors, calibrations plus residuals ----------
    dx = x.tolist()
    solutions = Solutions(
        solutions.x_e - dx[S.X_E],
        solutions.y_e - dx[S.Y_E],
        solutions.theta_e - dx[S.TH_E],
        solutions.theta_g - dx[S.TH_G],
        solutions.v_a - dx[S.V_A],
        solutions.x_a - dx[S.X_A],
        solutions.y_a - dx[S.Y_A],
    )
    new_cal = Calibration(
        cal.wheel_scale_left + dx[S.EPS_L] * (1.0 + cal.wheel_scale_left),
        cal.wheel_scale_right + dx[S.EPS_R] * (1.0 + cal.wheel_scale_right),
        cal.track_correction_m + dx[S.TRACK],
        cal.gyro_bias_rps + dx[S.B_G],
        cal.accel_bias_x_mps2 + dx[S.B_AX],
        cal.accel_bias_y_mps2 + dx[S.B_AY],
        cal.gyro_scale + dx[S.S_G] * (1.0 + cal.gyro_scale),
    )
    return solutions, new_cal, P, tuple(statuses), open_events, cusum, clear_streak, signature


_ACCELEROMETER_STATES = frozenset((S.V_A, S.B_AX, S.B_AY))
"""the zero-velocity update's rows that :func:`_reseeded_accelerometer` may re-seed"""


def _reseeded_accelerometer(
    P: Array, x: Array, z: Array, rows: _ZeroVelocityRows, gate_probability: float
) -> Array:
    """P with the accelerometer's states whose own row of a zero-velocity update fails
    the gate (chi-square, 1 degree of freedom) re-seeded: uncorrelated with every other
    state, their variance grown by the innovation squared. A copy when any is; P itself
    otherwise.

    Why: a stop is certain (both wheels and the gyro say so), so the update is applied
    even when its innovations fail the gate; but an accelerometer that died, froze or
    jumped while driving leaves its integrated speed far off (bench.diagnosis, a dead
    accelerometer before a stop: v_a 0.99 m/s at rest, NIS 36 700) and its bias rows
    off by the jump. Applied through the covariance the update then "explained" that by
    every state correlated with the accelerometer's (through Eq. 12): the wheel scales
    went from -0.3 % to +28 % and the gyro bias by +0.55 deg/s, so the odometry read
    0.58 m/s for 0.80 after the stop and the next stop's gyro row raised a
    gyro_bias_change for a healthy gyro. A row that fails on its own says that the
    accelerometer's solution is what diverged (as Eq. 12's re-seed of x_a, y_a says):
    re-seeded, the stop sets its speed to 0 and its biases to what it reads at rest, and
    moves nothing else. Rows within the gate (a healthy accelerometer; every stop of
    bench.diagnosis' clean runs) keep their correlations, and a gyro row that fails
    (a bias that moved while driving) is applied as before."""
    gate = kalman.chi2_quantile(gate_probability, 1)
    out = P
    for row, state in enumerate(rows.states):
        if state not in _ACCELEROMETER_STATES:
            continue
        nu = float(z[row] - x[state])
        if nu * nu <= gate * (P[state, state] + rows.R[row, row]):
            continue
        if out is P:
            out = P.copy()
        variance = out[state, state] + nu * nu
        out[state, :] = 0.0
        out[:, state] = 0.0
        out[state, state] = variance
    return out


def _flagged(st: UpdateStatus, *, rejected: bool, fused: bool, deweighted: bool) -> UpdateStatus:
    """``st`` with other flags (a new record: the fields in order, no dataclass replace)."""
    return UpdateStatus(
        st.source,
        st.t_ns,
        st.observation,
        st.innovation,
        st.innovation_variance,
        st.nis,
        st.test_ratio,
        rejected,
        fused,
        deweighted,
    )


def _deweighted_heading(
    P: Array, heading: int, nu: float, innovation_variance: float, params: ErrorModelParams
) -> Array:
    """A copy of P with the variance of ``heading`` (the wheels' TH_E or the gyro's TH_G)
    grown just enough that Eq. 11's innovation nu sits on the gate: continuous in nu, so
    that a barely-failing innovation is treated almost like a barely-passing one, and the
    update then puts the jump into that heading."""
    out = P.copy()
    gate = kalman.chi2_quantile(params.gate_probability, 1)
    out[heading, heading] += max(0.0, nu * nu / gate - innovation_variance)
    return out


def _heading_update(
    x: Array,
    P: Array,
    sol: Solutions,
    track: float,
    params: ErrorModelParams,
    t_ns: int,
    open_events: OpenEvents,
    cusum: CusumState,
    clear_streak: int,
    wheels_ok: bool,
    deweighted: bool,
    yaw_rate: float,
    heading_delay_s: float,
    consider: NDArray[np.bool_] | None,
    watch: plausibility.PlausibilityState | None = None,
    gyro_suspect: Callable[[float], bool] | None = None,
) -> tuple[
    Array, Array, UpdateStatus, OpenEvents, CusumState, int, list[ChangeEvent], tuple[Array, Array]
]:
    """Eq. 11 with change detection (gate, CUSUM, de-weighting of the encoders); the last
    of what it returns is the (P, R) the fused update started from.

    A failed gate or a CUSUM alarm is blamed on the wheels (a bump or a slip moves one
    wheel's count) unless the lateral accelerometer's vote names the gyro
    (:func:`fusion.plausibility.heading_drift_culprit`): then it is a ``gyro_bias_change``
    event, any open wheel event is closed as re-attributed, the encoders keep their
    weight and the gyro bias's variance grows by the change's size squared, so that the
    update moves the bias rather than the wheels' heading. When the gate fails and
    ``gyro_suspect(nu)`` (the gyro jumped to a value or froze, :func:`_gyro_misbehaved`),
    the gyro's heading is de-weighted instead of the wheels', so that the update puts
    what parted the headings into the gyro heading; the caller then leaves the gyro out
    (:func:`_gyro_suspended`)."""
    events: list[ChangeEvent] = []
    # The gyro heading is the heading of gyro_delay_s ago (its filters) less half a tick
    # (each rate sample is integrated over the tick that ends at it): advance it.
    z = np.array([sol.theta_e - (sol.theta_g + yaw_rate * heading_delay_s)])
    H = _H_EQ11
    r = params.heading_noise_floor_rad**2 + odometry_model.heading_quantisation_variance(
        params.wheel_resolution_m, track
    )
    R = np.array([[r]])
    gated_x, gated_P, st = kalman.update(
        x,
        P,
        z,
        H,
        R,
        source="odometry_gyro_heading",
        t_ns=t_ns,
        consider=consider,
        gate_probability=params.gate_probability,
    )
    nu = st.innovation[0]
    rejected = st.rejected
    if rejected and wheels_ok and gyro_suspect is not None and gyro_suspect(nu):
        P = _deweighted_heading(P, S.TH_G, nu, st.innovation_variance[0], params)
        x, P_new, _ = kalman.update(
            x, P, z, H, R, source="odometry_gyro_heading", t_ns=t_ns, consider=consider
        )
        st = _flagged(st, rejected=True, fused=True, deweighted=False)
        return x, P_new, st, open_events, cusum, clear_streak, events, (P, R)
    normalised = nu / math.sqrt(st.innovation_variance[0])
    cusum, alarm = cusum_step(cusum, normalised, params.cusum_drift_k, params.cusum_threshold_h)
    if (rejected or alarm) and watch is not None:
        culprit, moved, evidence = plausibility.heading_drift_culprit(watch)
    else:
        culprit, moved, evidence = None, 0.0, ""
    if culprit == "gyro" and (rejected or alarm) and wheels_ok:
        for cause in _WHEEL_CAUSES:
            open_events, ev = open_events.close(cause, t_ns)
            if ev is not None:
                events.append(ev)
        open_events, ev = open_events.open(
            "gyro_bias_change",
            "odometry_gyro_heading",
            t_ns,
            f"heading innovation {nu:+.4f} rad (NIS {st.nis:.1f}, CUSUM "
            f"+{cusum.positive:.1f}/-{cusum.negative:.1f} sigma): the gyro, {evidence}",
        )
        if ev is not None:
            events.append(ev)
        if alarm:
            cusum = CusumState()
        P = P.copy()
        P[S.B_G, S.B_G] += moved * moved
        x, P_new, st2 = kalman.update(
            x, P, z, H, R, source="odometry_gyro_heading", t_ns=t_ns, consider=consider
        )
        st = _flagged(st, rejected=rejected, fused=st2.fused, deweighted=False)
        return x, P_new, st, open_events, cusum, 0, events, (P, R)
    if rejected and wheels_ok:
        side = "right wheel ahead or left behind" if nu > 0 else "left ahead or right behind"
        open_events, ev = open_events.open(
            "wheel_slip",
            "odometry_gyro_heading",
            t_ns,
            f"heading innovation {nu:+.4f} rad (NIS {st.nis:.1f}): {side}",
        )
        if ev is not None:
            events.append(ev)
    if alarm and wheels_ok:
        open_events, ev = open_events.open(
            "sustained_wheel_slip",
            "odometry_gyro_heading",
            t_ns,
            f"CUSUM +{cusum.positive:.1f}/-{cusum.negative:.1f} sigma",
        )
        if ev is not None:
            events.append(ev)
        cusum = CusumState()
    if rejected or not wheels_ok:
        # De-weight the encoders: what the gate refused is the odometry's own error, so
        # its heading becomes as uncertain as the jump, and the update then puts the jump
        # into d_theta_e instead of into the biases.
        clear_streak = 0
        P = _deweighted_heading(P, S.TH_E, nu, st.innovation_variance[0], params)
        fused_from = (P, R)
        x, P, _ = kalman.update(
            x, P, z, H, R, source="odometry_gyro_heading", t_ns=t_ns, consider=consider
        )
        st = _flagged(st, rejected=rejected, fused=True, deweighted=True)
    else:
        fused_from = (P, R)
        x, P = gated_x, gated_P
        clear_streak += 1
        if clear_streak >= params.event_clear_updates:
            for cause in (*_WHEEL_CAUSES, "gyro_bias_change"):
                if open_events.get(cause) is not None:
                    open_events, ev = open_events.close(cause, t_ns)
                    if ev is not None:
                        events.append(ev)
        if deweighted:
            st = _flagged(st, rejected=rejected, fused=st.fused, deweighted=True)
    return x, P, st, open_events, cusum, clear_streak, events, fused_from


def _fused_pose(state: FilterState, params: ErrorModelParams) -> Pose2D:
    """Corrected odometry position, corrected gyro heading advanced by the gyro's delay."""
    sol = state.solutions
    theta = sol.theta_g + state.last_yaw_rate * state.heading_delay_s
    return Pose2D(state.t_ns, sol.x_e, sol.y_e, theta)


MAX_CLOSED_EVENTS = 1000
"""closed change events an :class:`ErrorModelFilter` keeps (the newest; older ones are
counted in ``closed_events_dropped``): the daemon reports each event in ``/diagnostics``
as it happens and never reads them back, so a list of them all grew for as long as it ran
(~0.5 KiB an event, a dozen a minute in ``bench.soak``); a benchmark's run has far fewer."""


class ErrorModelFilter:
    """Stateful wrapper around :func:`step` (the daemon's and benchmarks' entry point).

    ``closed_events``: the newest :data:`MAX_CLOSED_EVENTS` events that ended, oldest
    first; ``closed_events_dropped`` counts the older ones it no longer holds.
    """

    def __init__(
        self,
        geometry: VehicleGeometry,
        params: ErrorModelParams | None = None,
        start: Pose2D | None = None,
    ) -> None:
        self.geometry = geometry
        self.params = params or ErrorModelParams()
        self.state = initial_state(geometry, self.params, start)
        self.closed_events: deque[ChangeEvent] = deque(maxlen=MAX_CLOSED_EVENTS)
        self.closed_events_dropped = 0

    def step(self, frame: SensorFrame) -> FusionOutput:
        self.state, out = step(self.state, frame, self.geometry, self.params)
        for event in out.events:
            if event.end_ns is not None:
                if len(self.closed_events) == MAX_CLOSED_EVENTS:
                    self.closed_events_dropped += 1
                self.closed_events.append(event)
        return out

    @property
    def pose(self) -> Pose2D:
        return _fused_pose(self.state, self.params)

    @property
    def calibration(self) -> Calibration:
        return self.state.calibration

    def all_events(self) -> list[ChangeEvent]:
        """Closed events (the newest :data:`MAX_CLOSED_EVENTS`) plus the ones still open
        (end_ns None)."""
        return [*self.closed_events, *self.state.open_events.events]
