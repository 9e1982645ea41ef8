"""The virtual robot: the paper's car-like robot producing what its hardware would.

Outputs per 10 ms sample k (taken at ``t_ns = k * 10_000_000``): the two rear-wheel
up/down counters (latched at that instant, wrapped unsigned), the gyro and the two
accelerometer ADC codes (sampled at that instant), and the truth.

Internals (all at the internal rate, 1 kHz by default = 10 substeps per sample):

- Truth: kinematic car (Ackermann / bicycle model about the rear-axle centre):
  omega = v tan(phi) / L, heading CCW from +x, integrated per substep along the chord at
  the mid-point heading (exact for an arc) with v and phi taken at the substep
  mid-point (the command ramps are linear, so this is exact between ramp corners).
- Encoders: each rear wheel's contact point moves at v -+ omega W_true / 2; the wheel
  turns travel (1 + slip) + bump travel over its TRUE radius; counts = turns x 500 P/R x
  gear x edges, accumulated as a real number and latched as floor() (the fractional part
  carries over), plus a random initial disc phase per run; counters wrap at 2**bits.
  Optionally (``EncoderParams.rest_dither_rate_hz``) a wheel that does not turn during a
  sample reads floor() + d, d a 0/1 random telegraph signal (a wheel standing on a code
  edge); it never changes the wheel's position or the truth.
- Slip and bumps: see :class:`hal.virtual.params.SlipParams` / ``BumpParams``. Slip
  bursts and bumps are Poisson events (integrated hazard crossing an exponential
  threshold); each is recorded as a :class:`SlipEvent`.
- Gyro / accelerometer: physical signal + turn-on bias (per run: a fixed part, 0 by
  default, plus a random draw) + bias random walk +
  white noise (density N in the IEEE Std 952 / 1293 sense - its integral is a random
  walk of variance N^2 t - gives a per-substep std N sqrt(f_int)), to volts, clipped to
  the sensor's swing, then the ANALOG Butterworth anti-alias filter: the analog
  prototype (-3 dB at 30 Hz, pre-warped) discretised at the internal rate by the
  bilinear transform, i.e. trapezoidal integration of its state-space (sosfilt), then
  the amplifier, then the 10-bit 0-5 V ADC (round to nearest, clipped to 0..1023).
  The accelerometer at lever arm l on body x measures the specific force
  a_x = dv/dt - l omega^2, a_y = v omega + l domega/dt (flat floor; tilt optional).

A scenario's sensor options (:class:`hal.virtual.scenario.SensorOptions`) are applied to
the parameters first (:meth:`~hal.virtual.scenario.Scenario.simulator_params`).

Reproducibility: a seed fixes every random stream (one ``numpy`` Generator per source,
spawned from ``SeedSequence(seed)`` by a fixed index, so adding a source later does not
change the others). Every operation is causal and chunk-invariant (cumulative sums
carry their previous value as the first addend, filters carry their state, random
streams are read sequentially), so generating a run in one vectorised block
(:func:`simulate`) or sample by sample (:class:`VirtualRobot`) gives identical bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from fusion.types import SensorFrame
from hal.errors import ConfigError
from hal.virtual.params import SimulatorParams
from hal.virtual.scenario import CommandProfile, Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

Wheel = Literal["left", "right"]
EventCause = Literal["slip", "bump"]

# Fixed spawn index of every random stream. Append new sources; never renumber.
_STREAMS: tuple[str, ...] = (
    "encoder_constants",
    "slip_noise_left",
    "slip_noise_right",
    "bump_left",
    "bump_right",
    "burst_left",
    "burst_right",
    "gyro_constants",
    "gyro_noise",
    "gyro_bias_walk",
    "accel_constants",
    "accel_x_noise",
    "accel_y_noise",
    "accel_x_bias_walk",
    "accel_y_bias_walk",
    "dither_left",
    "dither_right",
)


@dataclass(frozen=True, slots=True)
class TruthSample:
    """Truth at a sample instant. Pose of the rear-axle centre in the navigation frame
    (theta CCW from +x, NOT wrapped: it accumulates over turns); biases are what the
    nominal calibration reads at zero input (gyro: rad/s; accel: m/s^2, including any
    gravity projection from a mounting tilt)."""

    x_m: float
    y_m: float
    theta_rad: float
    speed_mps: float
    yaw_rate_rps: float
    gyro_bias_rps: float
    accel_bias_x_mps2: float
    accel_bias_y_mps2: float
    wheel_radius_left_m: float
    wheel_radius_right_m: float


@dataclass(frozen=True, slots=True)
class RawReading:
    """One 10 ms sample as the hardware would deliver it, plus the truth."""

    index: int
    t_ns: int
    counts_left: int
    counts_right: int
    gyro_code: int
    accel_x_code: int
    accel_y_code: int
    truth: TruthSample


@dataclass(frozen=True, slots=True)
class SlipEvent:
    """A non-systematic wheel event: ``start_ns`` .. ``end_ns`` (the substeps it
    affects), which rear wheel, and its cause (``"slip"``: a slip burst; ``"bump"``: a
    bump or crack). ``magnitude`` is the extra slip ratio (slip) or the extra wheel
    travel in metres (bump, signed)."""

    start_ns: int
    end_ns: int
    wheel: Wheel
    cause: EventCause
    magnitude: float = 0.0


@dataclass(frozen=True, slots=True)
class TruthArrays:
    """The :class:`TruthSample` fields as arrays over the samples of a run."""

    x_m: FloatArray
    y_m: FloatArray
    theta_rad: FloatArray
    speed_mps: FloatArray
    yaw_rate_rps: FloatArray
    gyro_bias_rps: FloatArray
    accel_bias_x_mps2: FloatArray
    accel_bias_y_mps2: FloatArray
    wheel_radius_left_m: FloatArray
    wheel_radius_right_m: FloatArray


_TRUTH_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(TruthSample))
_RAW_FIELDS: tuple[str, ...] = (
    "index",
    "t_ns",
    "counts_left",
    "counts_right",
    "gyro_code",
    "accel_x_code",
    "accel_y_code",
)


@dataclass(frozen=True, slots=True)
class SimulationRun:
    """A whole run at 100 Hz: the :class:`RawReading` fields as int64 arrays, the truth
    as :class:`TruthArrays`, and every :class:`SlipEvent` that started within the run."""

    index: IntArray
    t_ns: IntArray
    counts_left: IntArray
    counts_right: IntArray
    gyro_code: IntArray
    accel_x_code: IntArray
    accel_y_code: IntArray
    truth: TruthArrays
    events: tuple[SlipEvent, ...] = field(default=())
    seed: int = 0
    scenario_name: str = ""

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def reading(self, k: int) -> RawReading:
        """Sample ``k`` as a :class:`RawReading` (equal to what the streaming robot gave)."""
        truth = TruthSample(**{name: float(getattr(self.truth, name)[k]) for name in _TRUTH_FIELDS})
        return RawReading(
            **{name: int(getattr(self, name)[k]) for name in _RAW_FIELDS}, truth=truth
        )


def butterworth_sos(order: int, cutoff_hz: float, rate_hz: float) -> FloatArray:
    """Second-order sections of the analog Butterworth low pass (``order``, -3 dB at
    ``cutoff_hz``) discretised at ``rate_hz`` by the bilinear transform, with the analog
    cutoff pre-warped so the discrete response is -3 dB exactly at ``cutoff_hz``."""
    if not 0.0 < cutoff_hz < rate_hz / 2.0:
        raise ConfigError(
            f"anti-alias cutoff {cutoff_hz} Hz must lie below half the internal rate {rate_hz} Hz"
        )
    warped_rad_s = 2.0 * rate_hz * math.tan(math.pi * cutoff_hz / rate_hz)
    z, p, k = signal.butter(order, warped_rad_s, btype="low", analog=True, output="zpk")
    zd, pd, kd = signal.bilinear_zpk(z, p, k, fs=rate_hz)
    sos: FloatArray = signal.zpk2sos(zd, pd, kd)
    return sos


def _cumsum_from(start: float, increments: FloatArray) -> FloatArray:
    """start + cumulative sum, computed as one sequential sum starting from ``start`` so
    that splitting the increments into blocks gives bit-identical results."""
    out: FloatArray = np.cumsum(np.concatenate(([start], increments)))[1:]
    return out


@dataclass(slots=True)
class _EventProcess:
    """A Poisson event source on one wheel: an event starts when the integrated hazard
    crosses an Exp(1) threshold."""

    wheel: Wheel
    cause: EventCause
    rng: np.random.Generator
    hazard: float = 0.0
    threshold: float = 0.0

    def __post_init__(self) -> None:
        self.threshold = float(self.rng.exponential())


@dataclass(slots=True)
class _ActiveEvent:
    wheel_index: int
    cause: EventCause
    first_n: int  # first substep affected
    end_n: int  # one past the last substep affected
    magnitude: float


class _Engine:
    """Generates blocks of samples; all state is carried between blocks."""

    def __init__(self, params: SimulatorParams, scenario: Scenario, seed: int) -> None:
        if seed < 0:
            raise ConfigError(f"seed must be >= 0, got {seed}")
        params = scenario.simulator_params(params)  # the scenario's sensor options
        self.params = params
        self.scenario = scenario
        self.seed = seed
        self.profile: CommandProfile = scenario.profile()
        timing = params.timing
        self.substeps = timing.substeps_per_sample
        self.h_s = timing.substep_s
        self.h_ns = timing.substep_ns
        self.rate_hz = 1.0 / self.h_s
        ss = np.random.SeedSequence(seed)
        self.rng = {
            name: np.random.Generator(
                np.random.PCG64(np.random.SeedSequence(ss.entropy, spawn_key=(i,)))
            )
            for i, name in enumerate(_STREAMS)
        }
        geo, enc = params.geometry, params.encoder
        self.radii = (enc.wheel_radius_left_m, enc.wheel_radius_right_m)
        self.counts_per_metre = tuple(
            enc.counts_per_wheel_rev / (2.0 * math.pi * r) for r in self.radii
        )
        self.counter_modulus = 1 << enc.counter_bits
        self.half_track = 0.5 * geo.track_true_m
        # count dither at rest: per wheel, the telegraph state d (0/1) at the last sample
        # and the probability that it differs between two samples
        self.dither_state = [0, 0]
        self.dither_flip_p = 0.5 * -math.expm1(-2.0 * enc.rest_dither_rate_hz * params.timing.dt_s)

        # per-run constants, each from its own stream in a fixed order
        enc_rng = self.rng["encoder_constants"]
        self.count_acc = [float(enc_rng.random()), float(enc_rng.random())]
        gyro, accel = params.gyro, params.accel
        g_rng = self.rng["gyro_constants"]
        self.gyro_scale_error = float(g_rng.normal()) * gyro.scale_factor_residual_sigma
        bias_dps = float(g_rng.normal()) * gyro.turn_on_bias_sigma_dps
        if gyro.turn_on_bias_dps != 0.0:
            bias_dps += gyro.turn_on_bias_dps
        self.gyro_bias = math.radians(bias_dps)
        a_rng = self.rng["accel_constants"]
        g = params.gravity_mps2
        self.accel_bias = [
            float(a_rng.normal()) * accel.turn_on_bias_sigma_g * g,
            float(a_rng.normal()) * accel.turn_on_bias_sigma_g * g,
        ]
        self.accel_tilt = (
            g * math.sin(accel.mount_pitch_rad),
            g * math.sin(accel.mount_roll_rad) * math.cos(accel.mount_pitch_rad),
        )
        slip = params.slip
        self.ou_decay = math.exp(-self.h_s / slip.noise_tau_s)
        self.ou_gain = slip.noise_sigma * math.sqrt(1.0 - self.ou_decay**2)
        self.ou_state = [
            float(self.rng["slip_noise_left"].normal()) * slip.noise_sigma,
            float(self.rng["slip_noise_right"].normal()) * slip.noise_sigma,
        ]
        self.bump_proc = (
            _EventProcess("left", "bump", self.rng["bump_left"]),
            _EventProcess("right", "bump", self.rng["bump_right"]),
        )
        self.burst_proc = (
            _EventProcess("left", "slip", self.rng["burst_left"]),
            _EventProcess("right", "slip", self.rng["burst_right"]),
        )
        self.active: list[_ActiveEvent] = []
        self.events: list[SlipEvent] = []  # sorted by (start_ns, wheel, cause)
        self._new_events: list[SlipEvent] = []

        # pose
        self.x = scenario.start_x_m
        self.y = scenario.start_y_m
        self.theta = scenario.start_heading_rad

        # analog chains
        self.gyro_volts_per_rps = gyro.scale_factor_v_per_dps * 180.0 / math.pi
        self.accel_volts_per_mps2 = accel.sensitivity_v_per_g / g
        self.gyro_sos = butterworth_sos(gyro.filter_order, gyro.filter_cutoff_hz, self.rate_hz)
        self.accel_sos = butterworth_sos(accel.filter_order, accel.filter_cutoff_hz, self.rate_hz)
        self.gyro_v0 = gyro.zero_rate_v + self.gyro_volts_per_rps * self.gyro_bias
        self.accel_v0 = [
            accel.zero_g_v + self.accel_volts_per_mps2 * (self.accel_bias[i] + self.accel_tilt[i])
            for i in range(2)
        ]
        self.gyro_zi: FloatArray = signal.sosfilt_zi(self.gyro_sos) * self.gyro_v0
        accel_zi = signal.sosfilt_zi(self.accel_sos)
        self.accel_zi: list[FloatArray] = [accel_zi * self.accel_v0[0], accel_zi * self.accel_v0[1]]
        # White noise of density N (IEEE Std 952 / 1293: the integral of the rate is a
        # random walk of variance N^2 t, Allan deviation N / sqrt(tau)) drawn once per
        # substep h: per-draw std N / sqrt(h) = N sqrt(f_int). (This was N sqrt(f_int / 2),
        # the rms of a ONE-sided spectral density N over the Nyquist band, which gave half
        # the variance the density defines: a units-convention bug, not a tuning.)
        self.gyro_noise_std = (
            gyro.noise_density_dps_per_sqrt_hz * math.radians(1.0) * math.sqrt(self.rate_hz)
        )
        self.gyro_walk_std = math.radians(gyro.bias_random_walk_dps_per_sqrt_s) * math.sqrt(
            self.h_s
        )
        self.accel_noise_std = accel.noise_density_g_per_sqrt_hz * g * math.sqrt(self.rate_hz)
        self.accel_walk_std = accel.bias_random_walk_g_per_sqrt_s * g * math.sqrt(self.h_s)

        self.next_sample = 0  # index of the next sample to produce

    # -- helpers -------------------------------------------------------------------

    def _adc(self, volts: FloatArray, amp_gain: float, centre: float, zero: float) -> IntArray:
        adc = self.params.adc
        pin = centre + amp_gain * (volts - zero)
        lsb = adc.v_ref / (1 << adc.bits)
        codes: IntArray = np.clip(np.floor(pin / lsb + 0.5), 0, adc.full_scale_code).astype(
            np.int64
        )
        return codes

    def _counter(self, acc: FloatArray, dither: IntArray | None = None) -> IntArray:
        raw = np.floor(acc).astype(np.int64) + self.params.encoder.initial_count
        if dither is not None:
            raw += dither
        wrapped: IntArray = np.mod(raw, self.counter_modulus)
        return wrapped

    def _truth_constants(self, n: int) -> dict[str, FloatArray]:
        return {
            "wheel_radius_left_m": np.full(n, self.radii[0]),
            "wheel_radius_right_m": np.full(n, self.radii[1]),
        }

    # -- sample 0 --------------------------------------------------------------------

    def initial(self) -> dict[str, NDArray[np.generic]]:
        """Sample 0 at t = 0: at rest at the start pose, filters settled."""
        if self.next_sample != 0:
            raise RuntimeError("initial() must be the first call")
        self.next_sample = 1
        p = self.params
        t0 = np.zeros(1)
        v0 = self.profile.speed(t0)
        phi0 = self.profile.steering(t0)
        omega0 = v0 * np.tan(phi0) / p.geometry.wheelbase_m
        out: dict[str, NDArray[np.generic]] = {
            "index": np.zeros(1, dtype=np.int64),
            "t_ns": np.zeros(1, dtype=np.int64),
            "counts_left": self._counter(np.array([self.count_acc[0]])),
            "counts_right": self._counter(np.array([self.count_acc[1]])),
            "gyro_code": self._gyro_codes(np.array([self.gyro_v0])),
            "accel_x_code": self._accel_codes(np.array([self.accel_v0[0]]), 0),
            "accel_y_code": self._accel_codes(np.array([self.accel_v0[1]]), 1),
            "x_m": np.array([self.x]),
            "y_m": np.array([self.y]),
            "theta_rad": np.array([self.theta]),
            "speed_mps": v0,
            "yaw_rate_rps": omega0,
            "gyro_bias_rps": np.array([self.gyro_bias]),
            "accel_bias_x_mps2": np.array([self.accel_bias[0] + self.accel_tilt[0]]),
            "accel_bias_y_mps2": np.array([self.accel_bias[1] + self.accel_tilt[1]]),
            **self._truth_constants(1),
        }
        return out

    def _gyro_codes(self, volts: FloatArray) -> IntArray:
        amp = self.params.gyro_amplifier
        return self._adc(volts, amp.gain, amp.centre_v, amp.input_zero_v)

    def _accel_codes(self, volts: FloatArray, axis: int) -> IntArray:
        amp = self.params.accel_x_amplifier if axis == 0 else self.params.accel_y_amplifier
        return self._adc(volts, amp.gain, amp.centre_v, amp.input_zero_v)

    def _dither(self, wheel_index: int, still: NDArray[np.bool_]) -> IntArray:
        """The 0/1 count offset of one wheel over a block: a random telegraph signal while
        the wheel does not turn during a sample (``still``), reset to 0 whenever it does;
        one uniform draw per sample, so the result does not depend on the blocks."""
        stream = "dither_left" if wheel_index == 0 else "dither_right"
        flips = (self.rng[stream].random(still.shape[0]) < self.dither_flip_p) & still
        c = np.cumsum(flips, dtype=np.int64)
        # the cumulative flip count at the last sample the wheel turned (a reset), or
        # minus the carried state before the first one
        idx = np.maximum.accumulate(np.where(still, -1, np.arange(still.shape[0])))
        base = np.where(idx >= 0, c[np.maximum(idx, 0)], -self.dither_state[wheel_index])
        d: IntArray = np.where(still, np.mod(c - base, 2), 0)
        self.dither_state[wheel_index] = int(d[-1])
        return d

    # -- events ----------------------------------------------------------------------

    def _draw_events(
        self, proc: _EventProcess, wheel_index: int, hazard: FloatArray, first_n: int
    ) -> None:
        cumulative = _cumsum_from(proc.hazard, hazard)
        proc.hazard = float(cumulative[-1])
        p = self.params
        while True:
            idx = int(np.searchsorted(cumulative, proc.threshold, side="left"))
            if idx >= cumulative.shape[0]:
                return
            start_n = first_n + idx
            if proc.cause == "bump":
                duration = proc.rng.uniform(p.bumps.duration_min_s, p.bumps.duration_max_s)
                sign = 1.0 if proc.rng.random() < 0.5 else -1.0
                magnitude = sign * float(
                    proc.rng.uniform(p.bumps.extra_travel_min_m, p.bumps.extra_travel_max_m)
                )
            else:
                duration = proc.rng.uniform(
                    p.slip.burst_duration_min_s, p.slip.burst_duration_max_s
                )
                magnitude = float(proc.rng.uniform(p.slip.burst_slip_min, p.slip.burst_slip_max))
            n_sub = max(1, round(float(duration) / self.h_s))
            event = _ActiveEvent(wheel_index, proc.cause, start_n, start_n + n_sub, magnitude)
            self.active.append(event)
            self._new_events.append(
                SlipEvent(
                    start_ns=(start_n - 1) * self.h_ns,
                    end_ns=(start_n + n_sub - 1) * self.h_ns,
                    wheel=proc.wheel,
                    cause=proc.cause,
                    magnitude=magnitude,
                )
            )
            proc.threshold += float(proc.rng.exponential())

    # -- a block of samples ------------------------------------------------------------

    def block(self, n_samples: int) -> dict[str, NDArray[np.generic]]:
        """Samples ``next_sample .. next_sample + n_samples - 1`` (after :meth:`initial`)."""
        if self.next_sample == 0:
            raise RuntimeError("initial() must be called first")
        if n_samples < 1:
            raise ValueError("n_samples must be >= 1")
        p = self.params
        geo = p.geometry
        s = self.substeps
        h = self.h_s
        k0 = self.next_sample
        m = n_samples * s
        first_n = (k0 - 1) * s + 1
        n = np.arange(first_n, first_n + m, dtype=np.float64)
        t_end = n * h
        t_mid = (n - 0.5) * h
        prof = self.profile

        # truth kinematics (substep mid-points for the motion)
        v_mid = prof.speed(t_mid)
        phi_mid = prof.steering(t_mid)
        omega_mid = v_mid * np.tan(phi_mid) / geo.wheelbase_m
        dtheta = omega_mid * h
        theta_end = _cumsum_from(self.theta, dtheta)
        theta_start = np.concatenate(([self.theta], theta_end[:-1]))
        dist = v_mid * h
        mid_heading = theta_start + 0.5 * dtheta
        x_end = _cumsum_from(self.x, dist * np.cos(mid_heading))
        y_end = _cumsum_from(self.y, dist * np.sin(mid_heading))
        self.theta = float(theta_end[-1])
        self.x = float(x_end[-1])
        self.y = float(y_end[-1])

        # wheels: ground travel, slip, events
        slip_p = p.slip
        a_long = prof.acceleration(t_mid)
        a_lat = v_mid * omega_mid
        common = slip_p.traction_per_mps2 * a_long + slip_p.speed_per_mps * np.abs(v_mid)
        diff = 0.5 * (
            slip_p.lateral_per_mps2 * a_lat
            + slip_p.lateral_quadratic_per_mps2_sq * a_lat * np.abs(a_lat)
        )
        if slip_p.burst_rate_per_s > 0.0:
            burst_hazard = (
                slip_p.burst_rate_per_s
                * (np.abs(a_lat) / slip_p.burst_lat_accel_ref_mps2) ** slip_p.burst_exponent
                * h
            )
            burst_hazard = np.where(np.abs(v_mid) >= slip_p.burst_min_speed_mps, burst_hazard, 0.0)
        else:
            burst_hazard = np.zeros(m)
        travel: list[FloatArray] = []
        ground: list[FloatArray] = []
        for i, (sign, noise_name) in enumerate(
            ((-1.0, "slip_noise_left"), (1.0, "slip_noise_right"))
        ):
            ground_i = (v_mid + sign * omega_mid * self.half_track) * h
            ground.append(ground_i)
            xi = self.rng[noise_name].standard_normal(m)
            ou, _zf = signal.lfilter(
                [self.ou_gain], [1.0, -self.ou_decay], xi, zi=[self.ou_decay * self.ou_state[i]]
            )
            self.ou_state[i] = float(ou[-1])
            # inner wheel of a left turn (a_lat > 0) is the left one: it gets +diff
            slip_i = common - sign * diff + ou
            travel.append(ground_i * (1.0 + slip_i))
            self._draw_events(self.bump_proc[i], i, np.abs(ground_i) * p.bumps.rate_per_m, first_n)
            self._draw_events(self.burst_proc[i], i, burst_hazard, first_n)
        self._new_events.sort(key=lambda ev: (ev.start_ns, ev.wheel, ev.cause))
        self.events.extend(self._new_events)
        self._new_events.clear()
        last_n = first_n + m  # one past the block
        still_active: list[_ActiveEvent] = []
        # a canonical order, so overlapping events add up identically whatever the blocks
        self.active.sort(key=lambda ev: (ev.first_n, ev.wheel_index, ev.cause))
        for ev in self.active:
            lo = max(ev.first_n, first_n) - first_n
            hi = min(ev.end_n, last_n) - first_n
            if hi > lo:
                if ev.cause == "bump":
                    travel[ev.wheel_index][lo:hi] += ev.magnitude / (ev.end_n - ev.first_n)
                else:
                    travel[ev.wheel_index][lo:hi] += ev.magnitude * ground[ev.wheel_index][lo:hi]
            if ev.end_n > last_n:
                still_active.append(ev)
        self.active = still_active
        latch = np.arange(s - 1, m, s)
        counts: list[IntArray] = []
        for i in range(2):
            acc = _cumsum_from(self.count_acc[i], travel[i] * self.counts_per_metre[i])
            self.count_acc[i] = float(acc[-1])
            dither = None
            if self.dither_flip_p > 0.0:
                still = ~np.any(travel[i].reshape(n_samples, s) != 0.0, axis=1)
                dither = self._dither(i, still)
            counts.append(self._counter(acc[latch], dither))

        # gyro (point values at the substep ends)
        v_end = prof.speed(t_end)
        phi_end = prof.steering(t_end)
        tan_end = np.tan(phi_end)
        omega_end = v_end * tan_end / geo.wheelbase_m
        gyro = p.gyro
        bias = _cumsum_from(
            self.gyro_bias, self.rng["gyro_bias_walk"].standard_normal(m) * self.gyro_walk_std
        )
        self.gyro_bias = float(bias[-1])
        rate = (
            omega_end * (1.0 + self.gyro_scale_error)
            + bias
            + self.rng["gyro_noise"].standard_normal(m) * self.gyro_noise_std
        )
        swing = gyro.scale_factor_v_per_dps * gyro.range_dps
        volts = np.clip(
            gyro.zero_rate_v + self.gyro_volts_per_rps * rate,
            gyro.zero_rate_v - swing,
            gyro.zero_rate_v + swing,
        )
        filtered, self.gyro_zi = signal.sosfilt(self.gyro_sos, volts, zi=self.gyro_zi)
        gyro_codes = self._gyro_codes(filtered[latch])

        # accelerometer at the lever arm (specific force, body axes)
        accel = p.accel
        lever = geo.accel_lever_arm_m
        dv = prof.acceleration(t_end)
        dphi = prof.steering_rate(t_end)
        domega = (dv * tan_end + v_end * dphi / np.cos(phi_end) ** 2) / geo.wheelbase_m
        specific = (dv - lever * omega_end**2, v_end * omega_end + lever * domega)
        accel_codes: list[IntArray] = []
        accel_bias_truth: list[FloatArray] = []
        swing_a = accel.sensitivity_v_per_g * accel.range_g
        for axis, (noise_name, walk_name) in enumerate(
            (("accel_x_noise", "accel_x_bias_walk"), ("accel_y_noise", "accel_y_bias_walk"))
        ):
            b = _cumsum_from(
                self.accel_bias[axis], self.rng[walk_name].standard_normal(m) * self.accel_walk_std
            )
            self.accel_bias[axis] = float(b[-1])
            f = (
                specific[axis]
                + self.accel_tilt[axis]
                + b
                + self.rng[noise_name].standard_normal(m) * self.accel_noise_std
            )
            va = np.clip(
                accel.zero_g_v + self.accel_volts_per_mps2 * f,
                accel.zero_g_v - swing_a,
                accel.zero_g_v + swing_a,
            )
            fa, self.accel_zi[axis] = signal.sosfilt(self.accel_sos, va, zi=self.accel_zi[axis])
            accel_codes.append(self._accel_codes(fa[latch], axis))
            accel_bias_truth.append(b[latch] + self.accel_tilt[axis])

        index = np.arange(k0, k0 + n_samples, dtype=np.int64)
        self.next_sample = k0 + n_samples
        out: dict[str, NDArray[np.generic]] = {
            "index": index,
            "t_ns": index * p.timing.sample_period_ns,
            "counts_left": counts[0],
            "counts_right": counts[1],
            "gyro_code": gyro_codes,
            "accel_x_code": accel_codes[0],
            "accel_y_code": accel_codes[1],
            "x_m": x_end[latch],
            "y_m": y_end[latch],
            "theta_rad": theta_end[latch],
            "speed_mps": v_end[latch],
            "yaw_rate_rps": omega_end[latch],
            "gyro_bias_rps": bias[latch],
            "accel_bias_x_mps2": accel_bias_truth[0],
            "accel_bias_y_mps2": accel_bias_truth[1],
            **self._truth_constants(n_samples),
        }
        return out


def _run_from_arrays(
    arrays: dict[str, NDArray[np.generic]], events: tuple[SlipEvent, ...], seed: int, name: str
) -> SimulationRun:
    truth = TruthArrays(**{k: np.asarray(arrays[k], dtype=np.float64) for k in _TRUTH_FIELDS})
    raw = {k: np.asarray(arrays[k], dtype=np.int64) for k in _RAW_FIELDS}
    return SimulationRun(**raw, truth=truth, events=events, seed=seed, scenario_name=name)


def _sample_rows(
    block: dict[str, NDArray[np.generic]],
) -> tuple[list[tuple[int, ...]], list[tuple[float, ...]]]:
    """A block's samples as rows of Python numbers: the :class:`RawReading` fields
    (``_RAW_FIELDS``, ints) and the :class:`TruthSample` fields (floats), in field order.
    Converted once per block (``tolist``, the values ``int()``/``float()`` give element by
    element): indexing the arrays per sample and field cost ~6 us a sample, more than
    building the sample's objects."""
    raw = (np.asarray(block[name], dtype=np.int64).tolist() for name in _RAW_FIELDS)
    truth = (np.asarray(block[name], dtype=np.float64).tolist() for name in _TRUTH_FIELDS)
    return list(zip(*raw, strict=True)), list(zip(*truth, strict=True))


class VirtualRobot:
    """The robot, streaming: each :meth:`sample` advances to the next 10 ms instant.

    Samples are generated in vectorised blocks of ``block_samples`` (1 s by default) and
    handed out one by one; the block size does not change a single bit of the output.
    The robot runs for ever: after the scenario's programme it stops (or loops, per
    ``scenario.after_end``).
    """

    def __init__(
        self,
        params: SimulatorParams,
        scenario: Scenario,
        seed: int,
        *,
        block_samples: int = 100,
    ) -> None:
        if block_samples < 1:
            raise ConfigError(f"block_samples must be >= 1, got {block_samples}")
        self.params = params
        self.scenario = scenario
        self.seed = seed
        self._engine = _Engine(params, scenario, seed)
        self._block_samples = block_samples
        self._raw_rows, self._truth_rows = _sample_rows(self._engine.initial())
        self._pos = 0
        self._last_t_ns: int | None = None

    @property
    def sample_period_ns(self) -> int:
        return self.params.timing.sample_period_ns

    @property
    def next_index(self) -> int:
        """Index of the sample the next :meth:`sample` call returns."""
        return 0 if self._last_t_ns is None else self._last_t_ns // self.sample_period_ns + 1

    def sample(self) -> RawReading:
        """Advance to the next sample instant and return what the hardware reads there."""
        k = self._pos
        if k >= len(self._raw_rows):
            self._raw_rows, self._truth_rows = _sample_rows(self._engine.block(self._block_samples))
            k = 0
        self._pos = k + 1
        index, t_ns, left, right, gyro, accel_x, accel_y = self._raw_rows[k]
        truth = TruthSample(*self._truth_rows[k])
        reading = RawReading(index, t_ns, left, right, gyro, accel_x, accel_y, truth)
        self._last_t_ns = reading.t_ns
        return reading

    @property
    def events(self) -> list[SlipEvent]:
        """Every slip/bump event that has started by the last returned sample."""
        if self._last_t_ns is None:
            return []
        last = self._last_t_ns
        return [ev for ev in self._engine.events if ev.start_ns <= last]


def run_samples(
    scenario: Scenario, params: SimulatorParams, duration_s: float | None = None
) -> int:
    """Number of samples of a run: k = 0 .. round(duration / dt), both ends included."""
    duration = scenario.duration_s if duration_s is None else duration_s
    if not (math.isfinite(duration) and duration >= 0.0):
        raise ConfigError(f"duration_s must be a finite number >= 0, got {duration!r}")
    return round(duration / params.timing.dt_s) + 1


def simulate(
    params: SimulatorParams,
    scenario: Scenario,
    seed: int,
    *,
    duration_s: float | None = None,
) -> SimulationRun:
    """A whole run (default: the scenario's programmed duration, samples k = 0 .. N with
    the last one at ``duration_s``), generated in one vectorised block. Bit-identical to
    stepping :class:`VirtualRobot` with the same arguments."""
    n = run_samples(scenario, params, duration_s)
    engine = _Engine(params, scenario, seed)
    parts = [engine.initial()]
    if n > 1:
        parts.append(engine.block(n - 1))
    arrays = {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}
    last_t = int(arrays["t_ns"][-1])
    events = tuple(ev for ev in engine.events if ev.start_ns <= last_t)
    return _run_from_arrays(arrays, events, seed, scenario.name)


def unwrap_count_delta(current: int | IntArray, previous: int | IntArray, bits: int) -> IntArray:
    """Signed difference of two wrapped unsigned counter values (modulo 2**bits, in
    [-2**(bits-1), 2**(bits-1)))."""
    modulus = 1 << bits
    half = modulus >> 1
    delta: IntArray = np.mod(np.asarray(current, dtype=np.int64) - previous + half, modulus) - half
    return delta


def frames_from_run(run: SimulationRun, params: SimulatorParams) -> list[SensorFrame]:
    """The run as :class:`fusion.types.SensorFrame` ticks via the NOMINAL calibrations
    (counter differences unwrapped modulo 2**bits, codes to rad/s and m/s^2), no
    prefilter. Frame j is sample j + 1 (sample 0 has no previous count); dt = 0.01 s."""
    if len(run) < 2:
        return []
    metres = params.nominal_counter_calibration().metres_per_count
    bits = params.encoder.counter_bits
    d_left = unwrap_count_delta(run.counts_left[1:], run.counts_left[:-1], bits) * metres
    d_right = unwrap_count_delta(run.counts_right[1:], run.counts_right[:-1], bits) * metres
    gyro_cal = params.nominal_gyro_calibration()
    ax_cal = params.nominal_accel_x_calibration()
    ay_cal = params.nominal_accel_y_calibration()
    yaw = run.gyro_code[1:] * gyro_cal.scale + gyro_cal.offset
    ax = run.accel_x_code[1:] * ax_cal.scale + ax_cal.offset
    ay = run.accel_y_code[1:] * ay_cal.scale + ay_cal.offset
    dt = params.timing.dt_s
    t_ns = run.t_ns[1:]
    return [
        SensorFrame(
            t_ns=int(t_ns[j]),
            dt_s=dt,
            d_left_m=float(d_left[j]),
            d_right_m=float(d_right[j]),
            yaw_rate_rps=float(yaw[j]),
            accel_x_mps2=float(ax[j]),
            accel_y_mps2=float(ay[j]),
        )
        for j in range(t_ns.shape[0])
    ]
