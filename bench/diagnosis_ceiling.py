"""The most any detector could make of a gyro bias step on the virtual robot (issue 18).

    python -m bench.diagnosis_ceiling --json PATH [--clean-runs N] [--draws M] [--seed S]
                                      [--runs R] [--search-draws K]

:mod:`bench.diagnosis` scores a bias step (+-(0.2-2) deg/s, onset uniform in 16-25 s of
its drive) as detected when an alarm starts within :data:`bench.diagnosis.GRACE_S` (5 s)
of the onset. Whether 95 % recall is *possible* there is a question of information, not
of posd's filter: this bench answers it with an oracle that knows far more than any
detector can.

**The oracle** knows the onset time, the sign of the step and, from the simulator's
truth, every calibration a detector would have to learn: the true wheel radii and track,
the gyro's bias path, the true speed and yaw acceleration (for the accelerometer's lever
arm), and, fitted per run on the whole run, the gyro's scale-factor error and the tyres'
load-transfer slip in turns. The accelerometer's bias it takes from the data, as a
detector must: its mean over the 1, 2, 4 or 8 s before the onset, whichever serves best
(that bias walks by ~1 mg in 12 s, 10 mrad/s of a_y / v at 1 m/s: given the true bias at
the onset the oracle would lean on the accelerometer as no detector can). What it cannot
remove is what no calibration can: the wheels' slip noise (the simulator's
Ornstein-Uhlenbeck slip, frozen since its calibration to the paper), encoder
quantisation, the gyro's white noise, the accelerometer's noise, rounding and bias walk.
It compares the gyro with the two other witnesses of the yaw rate, summed over the
window [onset, onset + T]:

- wheels: R_w = sum (omega_wheels - omega_gyro) dt, omega_wheels = (d_right - d_left) /
  track with the true radii;
- accelerometer (where v > :data:`MIN_SPEED_MPS`): R_a = sum ((a_y - L domega/dt) / v -
  omega_gyro) dt less its rate before the onset times the window's time in motion.

A step b moves both by -b T (the accelerometer's by b times its time in motion). The
2x2 covariance C(t0, T) of (R_w, R_a) over ``--clean-runs`` clean runs at the same onset
t0 (the drive is the same in every run, only the noise differs) gives the oracle's best
test, the matched filter, with signal-to-noise d = |b| sqrt(s' C^-1 s), s the signature
per unit step. Its detection probability within T is Phi(d - z), z the one-sided normal
quantile at alpha = ``rate`` x T / 60 s: the whole false-alarm budget of issue 18
(0.1/min) spent on windows of length T, the test of one known onset and sign (a detector
that must search onsets and signs needs a higher threshold). Every choice leans toward the
oracle, so its recall and latency bound any detector's: where even the oracle misses a
target, the target is out of reach with these sensors on this drive; where it holds, the
gap to posd's own figure is the detector's.

**The searching oracle.** A detector is not told the onset or the sign: it must test
every onset it might have missed, and a threshold that holds the false-alarm budget over
all of them is higher than the one-window z above. :class:`SearchingOracle` keeps every
piece of the oracle's knowledge of the calibrations but searches: at each 0.1 s it takes
the largest |matched statistic| over the onsets of the last ``grace`` seconds (only those
on the bench's onset grid: still generous), and fires above the level ``eta`` that
``--clean-runs`` held-out clean runs (seeds after the ensemble's) cross at the budget (of
100 runs over 23 min, 2 may cross). Its recall is measured, not computed: each of
``--search-draws`` bench events is added to one held-out run's residuals
(:func:`with_step`) and the statistic run over it. Measured here (three settings): eta
4.0-4.35 sigma against the known onset's 2.39, recall 0.92-0.95 (400-1000 draws), median
latency 0.2 s. So with these sensors on this drive a 95 % recall of issue 18's bias steps
(0.2-2 deg/s) within 5 s is at the edge of what even a detector that knew every
calibration could do; one that must learn them does worse. The latency target (1 s) is
not limited by information. The bench scores a cause over all draws (a missed step is
not named), so "named right" is at most the recall. The oracle also names the cause as
the accelerometer tells it (:meth:`SearchingOracle.names_gyro`: did R_a move with R_w,
as a gyro step moves both, or stay, as a wheel's fault leaves it, over at least
``NAME_AFTER_S`` after the known onset): 0.85-0.87 of all draws, the same when it waits
2 or 3 s (the accelerometer's bias walk grows as its noise averages down). That is not a
ceiling of naming (a step's shape, a change of speed and the next stop tell more), but
it says the lateral accelerometer alone cannot name 95 % of these steps.

**The learning oracle** (``searching_learnt``) is the searching oracle with the wheels'
witness as a detector must calibrate it (:class:`LearntWheels`): nominal radii and track,
the raw gyro, and the wheels-minus-gyro rate's deterministic part fitted on
:data:`LEARNT_REGRESSORS` by least squares over the drive's motion before each onset
only (the accelerometer as before). Its covariance, threshold and recall are measured as
the searching oracle's. Measured here: recall 0.83 (400 draws; 0.76 over 1000 at seed
3000), named right 0.78 (0.73), median latency 0.19-0.20 s; of bench.diagnosis's first
40 draws it detects 35 (34), as many as posd's own alarm (35), and names 34 (32; posd
29). It is no bound (posd's filter calibrates better than a least-squares fit of the
past: it also has the accelerometer and forgets), but it shows where the information
goes: a step the truth-calibrated oracle catches, one that must learn the calibration
from the drive before it confuses with that calibration (a turn's track and slip,
learnt in one turn, extrapolated to the next). Its latency, where it detects, is as
short as the oracle's: the latency target is the detector's.

**Printed:** the noise of each witness and their combination at T = 0.5-5 s, the step the
oracle detects with 50 % and 95 % probability at each T, and, over ``--draws`` events
from the bench's own distribution (and over the events :mod:`bench.diagnosis` draws for
its ``--runs``), the oracle's recall within the grace window and its median latency
(the T at which its detection probability reaches one half), against issue 18's targets;
then the searching and the learning oracles' thresholds, recall, naming and latency.

JSON::

    {"clean_runs", "seed", "draws", "alpha_per_min", "grace_s",
     "windows": [{"T_s", "sigma_wheels_mrad", "d_wheels_per_dps", "d_accel_per_dps",
                  "d_per_dps", "z", "b50_dps", "b95_dps"}],
     "ceiling": {"recall", "latency_median_s",
                 "bench_draws": {"runs", "expected_detected", "recall"}},
     "searching": {"held_out_runs", "test_minutes", "runs_allowed_to_cross", "eta",
                   "z_known_onset_at_grace", "draws", "recall", "cause_right",
                   "latency_median_s", "bench_draws": {"runs", "detected", "cause_right"}},
     "searching_learnt": {the same keys},
     "targets": [{"name", "measured", "limit", "status"}], "wall_s"}
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import norm

from bench import diagnosis

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]

MIN_SPEED_MPS = 0.5
"""below this the accelerometer's a_y / v carries no usable yaw rate; its samples leave R_a"""
ALARM_RATE_PER_MIN = diagnosis.FALSE_ALARM_TARGET_PER_MIN
WINDOWS_S = (0.5, 1.0, 2.0, 3.0, 5.0)
BASELINES_S = (1.0, 2.0, 4.0, 8.0)
"""how far back the oracle may take the accelerometer's bias from (it takes the best)"""
ONSET_STEP_S = 0.1
"""onsets on a 0.1 s grid over the bench's injection window"""
NAME_AFTER_S = 1.0
"""the searching oracle names the cause from at least this much data after the onset
(issue 18's latency target for a bias step: a detector may wait that long to name it)"""


@dataclass(frozen=True)
class Residuals:
    """One clean run's yaw-rate residuals against the gyro, summed from the run's start
    (element k: over its first k 10 ms samples), as :func:`window_sums` reads them."""

    t_s: Array  # the samples' times, s
    wheels: Array  # sum of (omega_wheels - omega_gyro) dt (true radii and track), rad
    accel: Array  # sum of ((a_y - L domega) / v - omega_gyro) dt where v > MIN_SPEED_MPS, rad
    moving: Array  # time with v > MIN_SPEED_MPS (the samples the accelerometer's sum holds), s
    learnt: LearntWheels | None = None  # the wheels as a detector calibrates them, if asked


LEARNT_REGRESSORS = ("1", "omega", "v", "v^2 omega", "v^3 omega |omega|")
"""what a detector can calibrate the wheels-minus-gyro rate on, from its own sensors: the
gyro's bias, the track and gyro scale errors (x omega), the radii's difference (x v), the
load transfer's slip (x v a_y, v a_y |a_y|, a_y = v omega)"""


@dataclass(frozen=True)
class LearntWheels:
    """The wheels' witness as a detector must calibrate it: nominal radii and track, the
    raw gyro, and the deterministic part (:data:`LEARNT_REGRESSORS`) fitted by least
    squares on the run's motion *before* each onset only, as a detector that learns
    online has it then (the oracle's own fit uses the truth and the whole run). Prefix
    sums make each onset's fit and window a few array reads."""

    t_s: Array
    omega_wheels: Array  # (d_right - d_left) / (track dt), nominal radii and track, rad/s
    gyro: Array  # the raw gyro rate, rad/s
    speed: Array  # the wheels' mean speed, nominal radii, m/s
    fit: Mask  # the samples in motion, which the fits use
    dt: float
    _fits: dict[bytes, Array] = field(default_factory=dict, compare=False, repr=False)

    def with_step(self, onset_s: float, step_rps: float) -> LearntWheels:
        gyro = self.gyro + np.where(self.t_s > onset_s, step_rps, 0.0)
        return LearntWheels(self.t_s, self.omega_wheels, gyro, self.speed, self.fit, self.dt)

    @cached_property
    def _prefix(self) -> tuple[Array, Array, Array, Array]:
        """Prefix sums (element k: over the first k samples) of the fit's normal equations
        (phi phi', phi y over the samples in motion) and of y dt and phi dt."""
        y = self.omega_wheels - self.gyro
        v, w = self.speed, self.gyro
        phi = np.column_stack((np.ones_like(w), w, v, v * v * w, v**3 * w * np.abs(w)))
        m = self.fit[:, None]
        n = len(LEARNT_REGRESSORS)
        gram = np.concatenate(
            (np.zeros((1, n, n)), np.cumsum((phi * m)[:, :, None] * phi[:, None, :], axis=0))
        )
        cross = np.concatenate((np.zeros((1, n)), np.cumsum(phi * m * y[:, None], axis=0)))
        y_sum = np.concatenate(([0.0], np.cumsum(y) * self.dt))
        phi_sum = np.concatenate((np.zeros((1, n)), np.cumsum(phi, axis=0) * self.dt))
        return gram, cross, y_sum, phi_sum

    def window_sums(self, onsets_s: Array, window_s: float) -> Array:
        """R_w over [t0, t0 + T] for each onset t0 with the fit of the samples before t0."""
        gram, cross, y_sum, phi_sum = self._prefix
        i0 = np.searchsorted(self.t_s, onsets_s)
        i1 = np.searchsorted(self.t_s, onsets_s + window_s)
        key = onsets_s.tobytes()
        theta = self._fits.get(key)
        if theta is None:  # (each onset's fit serves every window and baseline)
            theta = np.einsum("kij,kj->ki", np.linalg.pinv(gram[i0], rcond=1e-10), cross[i0])
            self._fits[key] = theta
        out: Array = (y_sum[i1] - y_sum[i0]) - np.sum((phi_sum[i1] - phi_sum[i0]) * theta, axis=1)
        return out


def _backend_params() -> Any:
    from hal.virtual.backend import VirtualBackend

    _cfg, hal_cfg = diagnosis.simulator_config(0)
    backend = VirtualBackend(hal_cfg)
    return backend.params, backend.scenario


def _fit_out(y: Array, regressors: Sequence[Array], mask: Mask) -> Array:
    """y less its least-squares fit on ``regressors`` over the ``mask`` samples (the
    oracle's per-run calibration of what is deterministic)."""
    design = np.column_stack(list(regressors))
    coef, *_ = np.linalg.lstsq(design[mask], y[mask], rcond=None)
    out: Array = y - design @ coef
    return out


def clean_residuals(params: Any, scenario: Any, seed: int, learnt: bool = False) -> Residuals:
    """One clean run of the bench's drive and its residuals (truth-calibrated; with
    ``learnt`` the wheels' as a detector calibrates them, :class:`LearntWheels`)."""
    from hal.virtual.simulator import frames_from_run, simulate

    run = simulate(params, scenario, seed)
    frames = frames_from_run(run, params)
    truth = run.truth
    dt = params.timing.dt_s
    r_nom = params.encoder.wheel_radius_nominal_m
    track = params.geometry.track_true_m
    lever = params.geometry.accel_lever_arm_m
    # frame j is sample j + 1
    raw_left = np.array([f.d_left_m for f in frames])  # nominal radii
    raw_right = np.array([f.d_right_m for f in frames])
    raw_gyro = np.array([f.yaw_rate_rps for f in frames])
    d_left = raw_left * truth.wheel_radius_left_m[1:] / r_nom
    d_right = raw_right * truth.wheel_radius_right_m[1:] / r_nom
    gyro = raw_gyro - truth.gyro_bias_rps[1:]
    a_y = np.array([f.accel_y_mps2 for f in frames])
    omega = truth.yaw_rate_rps[1:]
    speed = truth.speed_mps[1:]
    domega = np.gradient(truth.yaw_rate_rps, dt)[1:]
    a_lat = speed * omega
    moving_any = np.abs(speed) > 0.05
    omega_wheels = (d_right - d_left) / track / dt
    # the per-run deterministic parts: gyro scale factor (x omega), load-transfer slip
    # (x v a_y, v a_y |a_y|); the oracle knows them
    wheels = _fit_out(
        omega_wheels - gyro,
        (omega, speed * a_lat, speed * a_lat * np.abs(a_lat)),
        moving_any,
    )
    moving = speed > MIN_SPEED_MPS
    bias_y = truth.accel_bias_y_mps2[1:]
    safe_v = np.where(moving, speed, 1.0)
    # with the true bias path removed for the fit (of the gyro's scale factor)
    accel_less_bias = np.where(moving, (a_y - lever * domega - bias_y) / safe_v - gyro, 0.0)
    # the fit's residual with the bias path put back: the oracle knows the gyro's bias
    # but not the accelerometer's (it takes that from the data before the onset)
    accel = (_fit_out(accel_less_bias, (omega,), moving) + bias_y / safe_v) * moving
    t_s = run.t_ns[1:].astype(np.float64) * 1e-9

    def summed(x: Array) -> Array:
        out: Array = np.concatenate(([0.0], np.cumsum(x) * dt))
        return out

    learnt_wheels = None
    if learnt:
        nominal_track = params.geometry.track_nominal_m
        wheel_speed = 0.5 * (raw_left + raw_right) / dt
        learnt_wheels = LearntWheels(
            t_s,
            (raw_right - raw_left) / (nominal_track * dt),
            raw_gyro,
            wheel_speed,
            np.abs(wheel_speed) > 0.05,
            dt,
        )
    return Residuals(
        t_s, summed(wheels), summed(accel), summed(moving.astype(np.float64)), learnt_wheels
    )


def window_sums(
    res: Residuals, onsets_s: Array, window_s: float, baseline_s: float, dt: float
) -> tuple[Array, Array, Array]:
    """(R_w, R_a, time in motion) over [t0, t0 + T] for each onset t0, rad and s.

    R_a is the accelerometer's residual over the window less its mean rate over the
    ``baseline_s`` before the onset times the window's time in motion: the oracle's
    estimate of the accelerometer's bias at the onset, from the data (its bias walks by
    ~1 mg in 12 s: 10 mrad/s of a_y / v at 1 m/s, as much as a 0.6 deg/s step).
    """
    cw, ca, cm = res.wheels, res.accel, res.moving
    i0 = np.searchsorted(res.t_s, onsets_s)
    i1 = np.searchsorted(res.t_s, onsets_s + window_s)
    ib = np.searchsorted(res.t_s, onsets_s - baseline_s)
    r_w = cw[i1] - cw[i0] if res.learnt is None else res.learnt.window_sums(onsets_s, window_s)
    moving = cm[i1] - cm[i0]
    before = np.maximum(cm[i0] - cm[ib], dt)
    r_a = (ca[i1] - ca[i0]) - (ca[i0] - ca[ib]) / before * moving
    return r_w, r_a, moving


def ensemble(
    clean_runs: int,
    seed: int,
    onsets_s: Array,
    windows_s: Sequence[float],
    learnt: bool = False,
) -> dict[tuple[float, float], tuple[Array, Array]]:
    """Per window T and baseline: (C, m) with C[t0] the 2x2 covariance of (R_w, R_a)
    over the clean runs at each onset (zero mean: a clean run has no step) and m[t0] the
    mean time in motion."""
    params, scenario = _backend_params()
    dt = params.timing.dt_s
    keys = [(w, b) for w in windows_s for b in BASELINES_S]
    sums: dict[tuple[float, float], list[tuple[Array, Array, Array]]] = {k: [] for k in keys}
    for r in range(clean_runs):
        res = clean_residuals(params, scenario, seed + r, learnt)
        for w, b in keys:
            sums[(w, b)].append(window_sums(res, onsets_s, w, b, dt))
    out: dict[tuple[float, float], tuple[Array, Array]] = {}
    for key, parts in sums.items():
        r_w = np.array([p[0] for p in parts])  # runs x onsets
        r_a = np.array([p[1] for p in parts])
        moving = np.mean([p[2] for p in parts], axis=0)
        cov = np.empty((len(onsets_s), 2, 2))
        cov[:, 0, 0] = np.mean(r_w * r_w, axis=0)
        cov[:, 1, 1] = np.mean(r_a * r_a, axis=0)
        cov[:, 0, 1] = cov[:, 1, 0] = np.mean(r_w * r_a, axis=0)
        out[key] = (cov, moving)
    return out


def snr_per_unit_step(cov: Array, moving: Array, window_s: float) -> Array:
    """The matched filter's d per rad/s of step, at each onset: sqrt(s' C^-1 s),
    s = (T, time in motion); the accelerometer drops out where it saw no motion."""
    d2 = np.empty(len(moving))
    for i in range(len(moving)):
        if moving[i] > 0.0 and cov[i, 1, 1] > 0.0:
            s = np.array([window_s, moving[i]])
            d2[i] = float(s @ np.linalg.solve(cov[i], s))
        else:
            d2[i] = window_s**2 / cov[i, 0, 0]
    out: Array = np.sqrt(d2)
    return out


def with_step(res: Residuals, onset_s: float, step_rps: float) -> Residuals:
    """A clean run's residuals with a gyro bias step of ``step_rps`` from ``onset_s``
    added: the gyro turns faster, so both witnesses less the gyro fall by the step per
    second (the accelerometer's per second in motion)."""
    i0 = int(np.searchsorted(res.t_s, onset_s))
    after_s = np.concatenate(([0.0], res.t_s)) - onset_s
    moved = res.moving - res.moving[i0]
    return Residuals(
        res.t_s,
        res.wheels - step_rps * np.maximum(after_s, 0.0),
        res.accel - step_rps * np.where(after_s > 0.0, moved, 0.0),
        res.moving,
        None if res.learnt is None else res.learnt.with_step(onset_s, step_rps),
    )


@dataclass(frozen=True)
class SearchingOracle:
    """The oracle of the module doc made to search for the onset and the sign, as every
    detector must: at each 0.1 s it takes the largest |matched statistic| over the onsets
    of the last ``grace`` seconds on the onset grid (each onset's window ending now, the
    accelerometer with the baseline that serves it best), and fires above ``eta``, the
    level that the held-out clean runs cross at the alarm budget. It still knows every
    calibration from the truth, so what it misses is out of reach for any detector."""

    windows_s: tuple[float, ...]  # T on the latency grid, 0.1 .. grace
    onsets_s: Array
    baseline_index: NDArray[np.int64]  # [T, onset]: the accelerometer's best baseline
    weights: Array  # [T, onset, 2]: C^-1 s / sqrt(s' C^-1 s), the unit-variance filter
    dt: float

    @classmethod
    def build(
        cls,
        stats: dict[tuple[float, float], tuple[Array, Array]],
        windows_s: Sequence[float],
        onsets_s: Array,
        dt: float,
    ) -> SearchingOracle:
        n_t, n_o = len(windows_s), len(onsets_s)
        best = np.zeros((n_t, n_o), dtype=np.int64)
        weights = np.zeros((n_t, n_o, 2))
        for j, w in enumerate(windows_s):
            d = np.array([snr_per_unit_step(*stats[(w, b)], w) for b in BASELINES_S])
            best[j] = np.argmax(d, axis=0)
            for i in range(n_o):
                cov, moving = stats[(w, BASELINES_S[best[j, i]])]
                if moving[i] > 0.0 and cov[i, 1, 1] > 0.0:
                    s = np.array([w, moving[i]])
                    u = np.linalg.solve(cov[i], s)
                    weights[j, i] = u / math.sqrt(float(s @ u))
                else:
                    weights[j, i, 0] = 1.0 / math.sqrt(cov[i, 0, 0])
        return cls(tuple(windows_s), onsets_s, best, weights, dt)

    def names_gyro(self, res: Residuals, onset_s: float, window_s: float) -> bool:
        """Whether the accelerometer names the gyro over [onset, onset + window]: a gyro
        step moves R_a as it moves R_w (by the step times the time in motion), a wheel's
        fault leaves R_a where it was; the step is read off R_w (the wheels' residual is
        the more precise), and the nearer hypothesis wins."""
        i = int(np.clip(np.searchsorted(self.onsets_s, onset_s), 0, len(self.onsets_s) - 1))
        j = int(np.clip(round(window_s / ONSET_STEP_S) - 1, 0, len(self.windows_s) - 1))
        baseline = BASELINES_S[int(self.baseline_index[j, i])]
        r_w, r_a, moving = window_sums(
            res, np.array([onset_s]), self.windows_s[j], baseline, self.dt
        )
        step_rps = -float(r_w[0]) / self.windows_s[j]
        gyro_shift = -step_rps * float(moving[0])
        return abs(float(r_a[0]) - gyro_shift) < abs(float(r_a[0]))

    def statistic(self, res: Residuals) -> Array:
        """The largest |matched statistic| at each time k x 0.1 s after the first onset
        (k = 1 .. onsets + windows - 1), over the onsets whose window ends then."""
        n_t, n_o = len(self.windows_s), len(self.onsets_s)
        out = np.zeros(n_o + n_t)
        rows = np.arange(n_o)
        for j, w in enumerate(self.windows_s):
            sums = [window_sums(res, self.onsets_s, w, b, self.dt) for b in BASELINES_S]
            r_w = sums[0][0]
            r_a = np.array([part[1] for part in sums])[self.baseline_index[j], rows]
            lam = np.abs(self.weights[j, :, 0] * r_w + self.weights[j, :, 1] * r_a)
            ends = rows + j + 1  # the window [t0, t0 + (j + 1) x 0.1 s] ends at k
            np.maximum.at(out, ends, lam)
        return out


def threshold(window_s: float, rate_per_min: float = ALARM_RATE_PER_MIN) -> float:
    """One-sided z at alpha = rate x T / 60 s (the whole budget on windows of T)."""
    return float(norm.isf(rate_per_min * window_s / 60.0))


def detection_probability(step_rps: float, d_per_step: float, z: float) -> float:
    return float(norm.cdf(abs(step_rps) * d_per_step - z))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.diagnosis_ceiling",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", required=True, help="write the report here")
    parser.add_argument("--clean-runs", type=int, default=100, help="clean runs (100)")
    parser.add_argument("--draws", type=int, default=4000, help="events drawn (4000)")
    parser.add_argument("--runs", type=int, default=20, help="bench.diagnosis's --runs (20)")
    parser.add_argument(
        "--search-draws", type=int, default=400, help="events for the searching oracle (400)"
    )
    parser.add_argument("--seed", type=int, default=1000, help="first clean seed (1000)")
    args = parser.parse_args(argv)
    if args.clean_runs < 10 or args.draws < 1 or args.runs < 1 or args.search_draws < 1:
        parser.error("--clean-runs must be >= 10, --draws, --runs and --search-draws >= 1")
    started = time.perf_counter()
    grace = diagnosis.GRACE_S["gyro_bias_step"]
    lo, hi = diagnosis.INJECT_WINDOW_S
    onsets = np.arange(lo, hi + 1e-9, ONSET_STEP_S)
    latency_grid = np.round(np.arange(0.1, grace + 1e-9, 0.1), 1)
    windows = sorted({*WINDOWS_S, *latency_grid.tolist()})
    stats = ensemble(args.clean_runs, args.seed, onsets, windows)
    d_unit = {
        w: np.max([snr_per_unit_step(*stats[(w, b)], w) for b in BASELINES_S], axis=0)
        for w in windows
    }
    z = {w: threshold(w) for w in windows}

    def oracle(step_dps: float, t0: float) -> tuple[float, float | None]:
        """(detection probability within the grace window, median latency or None)."""
        i = int(np.clip(round((t0 - lo) / ONSET_STEP_S), 0, len(onsets) - 1))
        b = math.radians(step_dps)
        p_grace = detection_probability(b, d_unit[grace][i], z[grace])
        latency = next(
            (w for w in latency_grid if detection_probability(b, d_unit[w][i], z[w]) >= 0.5),
            None,
        )
        return p_grace, latency

    per_dps = math.radians(1.0)
    rows = []
    for w in WINDOWS_S:
        # the printed figures: the matched filter's d for a 1 deg/s step (median over the
        # onsets) from the wheels alone, the accelerometer alone (its best baseline) and both
        cov_1s = stats[(w, BASELINES_S[0])][0]
        d_wheels = w / np.sqrt(cov_1s[:, 0, 0])
        d_accel = np.max(
            [stats[(w, b)][1] / np.sqrt(stats[(w, b)][0][:, 1, 1]) for b in BASELINES_S], axis=0
        )
        d_med = float(np.median(d_unit[w]))
        rows.append(
            {
                "T_s": w,
                "sigma_wheels_mrad": 1e3 * float(np.sqrt(np.median(cov_1s[:, 0, 0]))),
                "d_wheels_per_dps": per_dps * float(np.median(d_wheels)),
                "d_accel_per_dps": per_dps * float(np.median(d_accel)),
                "d_per_dps": per_dps * d_med,
                "z": z[w],
                "b50_dps": math.degrees(z[w] / d_med),
                "b95_dps": math.degrees((z[w] + norm.isf(0.05)) / d_med),
            }
        )
    rng = np.random.default_rng(args.seed)
    p_all, latencies = [], []
    for _ in range(args.draws):
        event = diagnosis.draw_event("gyro_bias_step", rng)
        assert event is not None
        p, lat = oracle(event.size, event.start_s)
        p_all.append(p)
        latencies.append(math.inf if lat is None else lat)
    bench_p = []
    for r in range(args.runs):
        event = diagnosis.draw_event("gyro_bias_step", diagnosis.case_rng("gyro_bias_step", r))
        assert event is not None
        bench_p.append(oracle(event.size, event.start_s)[0])
    recall = float(np.mean(p_all))
    latency_median = float(np.median(latencies))
    searching = search_ceiling(args, stats, latency_grid, onsets, grace)
    learnt_stats = ensemble(args.clean_runs, args.seed, onsets, latency_grid.tolist(), True)
    learning = search_ceiling(args, learnt_stats, latency_grid, onsets, grace, True)
    report: dict[str, Any] = {
        "clean_runs": args.clean_runs,
        "seed": args.seed,
        "draws": args.draws,
        "alpha_per_min": ALARM_RATE_PER_MIN,
        "grace_s": grace,
        "windows": rows,
        "ceiling": {
            "recall": recall,
            "latency_median_s": latency_median,
            "bench_draws": {
                "runs": args.runs,
                "expected_detected": float(np.sum(bench_p)),
                "recall": float(np.mean(bench_p)),
            },
        },
        "searching": searching,
        "searching_learnt": learning,
    }
    recall_limit = diagnosis.RECALL_TARGET
    latency_limit = diagnosis.LATENCY_TARGET_S["gyro_bias_step"]
    checks: list[tuple[str, float, float, bool]] = [  # (name, measured, limit, at least)
        ("oracle recall within the grace window", recall, recall_limit, True),
        ("oracle median latency s", latency_median, latency_limit, False),
    ]
    for name, found in (("searching oracle", searching), ("learning oracle", learning)):
        checks += [
            (f"{name} recall within the grace window", found["recall"], recall_limit, True),
            (f"{name} cause named right", found["cause_right"], recall_limit, True),
            (f"{name} median latency s", found["latency_median_s"], latency_limit, False),
        ]
    report["targets"] = [
        {
            "name": name,
            "measured": value,
            "limit": limit,
            "status": "held" if (value >= limit if at_least else value <= limit) else "missed",
        }
        for name, value, limit, at_least in checks
    ]
    report["wall_s"] = time.perf_counter() - started
    print_report(report)
    Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.json} ({report['wall_s']:.0f} s)")
    return 0


def search_ceiling(
    args: argparse.Namespace,
    stats: dict[tuple[float, float], tuple[Array, Array]],
    latency_grid: Array,
    onsets: Array,
    grace: float,
    learnt: bool = False,
) -> dict[str, Any]:
    """The :class:`SearchingOracle`'s threshold from ``--clean-runs`` held-out clean runs
    (seeds after the ensemble's) and its recall and median latency over ``--search-draws``
    of the bench's events, each added to one of those runs (in turn), and over the
    bench's own first ``--runs`` draws."""
    params, scenario = _backend_params()
    dt = params.timing.dt_s
    oracle = SearchingOracle.build(stats, latency_grid.tolist(), onsets, dt)
    held_out = [
        clean_residuals(params, scenario, args.seed + args.clean_runs + r, learnt)
        for r in range(args.clean_runs)
    ]
    maxima = np.sort([float(np.max(oracle.statistic(res))) for res in held_out])[::-1]
    minutes = args.clean_runs * (onsets[-1] + grace - onsets[0]) / 60.0
    allowed = int(ALARM_RATE_PER_MIN * minutes)  # runs that may cross: the budget
    eta = float(maxima[allowed])
    times = onsets[0] + ONSET_STEP_S * np.arange(len(onsets) + len(latency_grid))

    def first_alarm(onset_s: float, step_dps: float, k: int) -> tuple[float | None, bool]:
        """(latency or None, whether the cause is named the gyro: at the alarm, or at
        NAME_AFTER_S after the onset if the alarm came sooner)."""
        res = with_step(held_out[k % len(held_out)], onset_s, math.radians(step_dps))
        stat = oracle.statistic(res)
        after = (times > onset_s + 1e-9) & (times <= onset_s + grace + 1e-9)
        hits = np.flatnonzero(after & (stat > eta))
        if not hits.size:
            return None, False
        latency = float(times[hits[0]] - onset_s)
        return latency, oracle.names_gyro(res, onset_s, max(latency, NAME_AFTER_S))

    rng = np.random.default_rng(args.seed + 1)
    found = []
    for k in range(args.search_draws):
        event = diagnosis.draw_event("gyro_bias_step", rng)
        assert event is not None
        found.append(first_alarm(event.start_s, event.size, k))
    bench_found = []
    for r in range(args.runs):
        event = diagnosis.draw_event("gyro_bias_step", diagnosis.case_rng("gyro_bias_step", r))
        assert event is not None
        bench_found.append(first_alarm(event.start_s, event.size, r))
    latencies = [x for x, _ in found if x is not None]
    return {
        "held_out_runs": args.clean_runs,
        "test_minutes": minutes,
        "runs_allowed_to_cross": allowed,
        "eta": eta,
        "z_known_onset_at_grace": threshold(grace),
        "draws": args.search_draws,
        "recall": len(latencies) / max(1, len(found)),
        "cause_right": sum(named for _, named in found) / max(1, len(found)),
        "latency_median_s": float(np.median(latencies)) if latencies else math.inf,
        "bench_draws": {
            "runs": args.runs,
            "detected": sum(x is not None for x, _ in bench_found),
            "cause_right": sum(named for _, named in bench_found),
        },
    }


def print_report(report: dict[str, Any], out: Any = sys.stdout) -> None:
    print(
        f"gyro bias step, oracle on {report['clean_runs']} clean runs of "
        f"{diagnosis.SCENARIO.name} (alarm budget {report['alpha_per_min']}/min, "
        f"grace {report['grace_s']} s)",
        file=out,
    )
    print(
        f"{'T s':>5s} {'wheels mrad':>11s} {'d/(deg/s): wheels':>17s} {'accel':>6s} "
        f"{'both':>6s} {'z':>5s} {'b 50% deg/s':>11s} {'b 95% deg/s':>11s}",
        file=out,
    )
    for r in report["windows"]:
        print(
            f"{r['T_s']:5.1f} {r['sigma_wheels_mrad']:11.2f} {r['d_wheels_per_dps']:17.2f} "
            f"{r['d_accel_per_dps']:6.2f} {r['d_per_dps']:6.2f} {r['z']:5.2f} "
            f"{r['b50_dps']:11.3f} {r['b95_dps']:11.3f}",
            file=out,
        )
    c = report["ceiling"]
    b = c["bench_draws"]
    print(
        f"oracle recall {c['recall']:.3f} over {report['draws']} draws "
        f"({b['expected_detected']:.1f} of bench.diagnosis's {b['runs']} draws), "
        f"median latency {c['latency_median_s']:.1f} s",
        file=out,
    )
    for key, which in (
        ("searching", "searching oracle (onset and sign unknown"),
        ("searching_learnt", "learning oracle (the same, the wheels calibrated before the onset"),
    ):
        q = report[key]
        print(
            f"{which}, the last {report['grace_s']:g} s of onsets): threshold {q['eta']:.2f} "
            f"sigma from {q['held_out_runs']} held-out clean runs "
            f"({q['runs_allowed_to_cross']} of them may cross in {q['test_minutes']:.1f} min; "
            f"known onset: {q['z_known_onset_at_grace']:.2f}); recall {q['recall']:.3f} over "
            f"{q['draws']} draws ({q['bench_draws']['detected']} of bench.diagnosis's "
            f"{q['bench_draws']['runs']}), median latency {q['latency_median_s']:.1f} s; "
            f"named the gyro (by the accelerometer, over at least {NAME_AFTER_S:g} s): "
            f"{q['cause_right']:.3f} of all draws ({q['bench_draws']['cause_right']} of "
            f"{q['bench_draws']['runs']})",
            file=out,
        )
    for t in report["targets"]:
        print(
            f"  [{t['status'].upper():6s}] {t['name']}: {t['measured']:.3f} (limit {t['limit']})",
            file=out,
        )


if __name__ == "__main__":
    raise SystemExit(main())
