"""Change detection from sensor diagnosis (the abstract's promise; the paper never
evaluated it).

Three detectors, all fed by the error-model filter's own innovations:

- A chi-square gate per update: the normalised innovation squared (NIS) of an aid with
  m components is chi-square with m degrees of freedom when the model holds; an NIS
  above its ``gate_probability`` quantile is a *transient* fault (a bump, a wheel spin).
- A two-sided CUSUM on the normalised innovation nu / sqrt(S) of the odometry-gyro
  heading aid (Eq. 11), for *sustained* faults whose single innovations stay inside the
  gate: slip in a long turn, a wheel losing traction, a sensor drifting.
  g+ = max(0, g+ + r - k), g- = max(0, g- - r - k); alarm when either exceeds h.
- A zero-velocity detector: both wheels report no motion for ``min_rest_s`` and the
  compensated gyro rate is small.

Every detection is a :class:`ChangeEvent` with a start, an end and a cause.

**The gate is not the alarm** (issue 18). The gate decides which updates are fused and
when the encoders are de-weighted: it must react to anything unusual, and at
``gate_probability`` 0.999 it rejects about 0.6 clean updates a minute at 10 Hz even for a
perfectly consistent filter. That is the filter's robustness, not something to page an
operator for, so it stays internal. What is *reported* is decided by
:func:`alarm_step`, a separate test with a stated false-alarm rate on the same
innovations:

- The rate: ``alarm_rate_per_min`` false alarms per minute per test on normal data, so
  per update a probability alpha = rate x update period / 60 s (0.02/min at 10 Hz:
  alpha = 3.3e-5; the tests below together stay under issue 18's 0.1/min).
- What is normal is the vehicle's, learnt online from its own updates in motion
  (:class:`AlarmStatistics`), not the filter's noise model: on the virtual robot the
  filter's heading model is ~15x too cautious (mean NIS 0.07), on the Husky and the RAV4
  the innovations are heavy-tailed (a skid-steer's scrub, a road joint shaking both
  wheel-speed signals: 2-5 % of updates beyond the 0.99 chi-square quantile instead of
  1 %, reaching NIS 150-570). The statistics: the mean NIS of normal updates ``m`` (1 for a
  consistent Gaussian filter; learnt from the values winsorised at ``u m``, so that a
  spike cannot inflate it), the rate ``lam`` at which NIS exceeds ``u m`` (``u`` the
  chi-square(1) 0.99 quantile), and the tail index ``xi`` of those exceedances (their mean
  log excess ln(NIS / (u m)), the Hill estimator of a Pareto tail; alarms enter censored
  at the threshold, the maximum-likelihood form). The alarm threshold on NIS is the level
  that tail crosses at alpha: ``t = u m (lam / alpha)^xi``. The priors are the consistent
  filter's chi-square (m = 1, lam = 0.01, and xi such that t is the chi-square(1)
  quantile at 1 - alpha: 17.2 at 10 Hz), so with no evidence the test is the NIS
  against its chi-square at the stated probability.
- Sustained changes: a two-sided CUSUM on the normalised innovation nu / sqrt(m S),
  clipped at +-3 (a Huber residual: one heavy-tailed update cannot fire it), drift
  ``k`` = 0.75 (``CUSUM_DRIFT_K``), and the threshold ``h`` whose two-sided average run
  length (Siegmund's approximation for unit-variance residuals) is 1 / alpha updates
  (:func:`cusum_threshold_for_run_length`). A suboptimal filter's innovations are not
  white (the robot's, ~15x over-modelled, have a lag-1 correlation rho of ~0.5), and a
  CUSUM on correlated residuals drifts: each residual is divided by the square root of
  its long-run variance factor (1 + rho) / (1 - rho) (AR(1)), rho learnt online.
- Normal need not be zero-mean: a car in a turn offsets Eq. 11's innovation by its load
  transfer's slip, c v a_y per second of unknown factor c, and the filter absorbs part of
  it into the wheel scales and gives it back in the straight after the turn. The caller
  passes the filter's own response to that input per unit of c (its innovation
  signature: ``fusion.error_model._turn_signature``) as a regressor; c is learnt by
  weighted least squares on the normal updates and the offset taken off before every
  test once armed and significant (:func:`alarm_step`, :func:`offset_gain`).
- Until the statistics have learnt from ``alarm_arm_updates`` updates in motion (the
  time to learn the tail's first exceedances) the transient test assumes the heaviest
  tail posd has met on a real vehicle, ``WARM_UP_TAIL_INDEX`` (Hill estimates of whole
  drives: the Husky 0.73, the RAV4 0.79): t = u m (0.01 / alpha)^0.8, 636 m at 10 Hz
  (``m`` learnt from the first update, robust to spikes). Early changes beyond any
  vehicle's normal (an encoder that stops, a wheel spinning 20 %) are still reported;
  the CUSUM runs on the filter's own innovation variance (or the learnt one where
  larger).
- At rest only the gyro turns: the zero-velocity update's gyro row goes through the
  same tests (its own statistics, armed at once), a bias that moved while driving is
  named at the next stop (``error_model._rest_gyro_alarm``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
from scipy.stats import chi2


@dataclass(frozen=True, slots=True)
class ChangeEvent:
    """A detected change: ``end_ns`` is None while it lasts.

    cause: ``wheel_slip`` (one wheel's travel jumped against the gyro: a slip burst, a
        bump, a small counter jump), ``encoder_stopped`` (a wheel reads no motion while
        the other and the gyro move), ``sustained_wheel_slip`` (CUSUM: a tyre losing
        radius, a wheel slipping for long), ``gyro_bias_change``, ``gyro_frozen``,
        ``gyro_suspended`` (the gyro left out of the fusion after it misbehaved),
        ``zero_velocity`` (the robot stands still), ``wheels_invalid``, ...
    source: the aid whose innovations showed it.
    detail: what happened in words: the component, the size, the evidence (which
        innovations, which test and its threshold).
    component: what is at fault: ``left_wheel``, ``right_wheel``, ``gyro``,
        ``accelerometer``, ``wheels``, or "" when the event names none.
    size, unit: how large (e.g. 7.5 "%" of the wheel's travel; 0.012 "rad"); 0 and ""
        when not measured.
    """

    cause: str
    source: str
    start_ns: int
    end_ns: int | None
    detail: str
    component: str = ""
    size: float = 0.0
    unit: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "cause": self.cause,
            "source": self.source,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "detail": self.detail,
            "component": self.component,
            "size": self.size,
            "unit": self.unit,
        }


@dataclass(frozen=True, slots=True)
class CusumState:
    """Two-sided CUSUM statistics (dimensionless, in units of innovation sigma)."""

    positive: float = 0.0
    negative: float = 0.0


def cusum_step(
    state: CusumState, normalised_residual: float, drift_k: float, threshold_h: float
) -> tuple[CusumState, bool]:
    """Advance the CUSUM by one normalised residual; return (state, alarm).

    drift_k: allowance per sample, in sigma (half the shift to detect, classically).
    threshold_h: decision threshold, in sigma.
    """
    pos = max(0.0, state.positive + normalised_residual - drift_k)
    neg = max(0.0, state.negative - normalised_residual - drift_k)
    return CusumState(pos, neg), (pos > threshold_h or neg > threshold_h)


@dataclass(frozen=True, slots=True)
class OpenEvents:
    """The events that are currently open, by cause (immutable)."""

    events: tuple[ChangeEvent, ...] = ()

    def get(self, cause: str) -> ChangeEvent | None:
        for event in self.events:
            if event.cause == cause:
                return event
        return None

    def open(
        self,
        cause: str,
        source: str,
        t_ns: int,
        detail: str,
        component: str = "",
        size: float = 0.0,
        unit: str = "",
    ) -> tuple[OpenEvents, ChangeEvent | None]:
        """Open an event of ``cause`` unless one is open; return it when new."""
        if self.get(cause) is not None:
            return self, None
        event = ChangeEvent(cause, source, t_ns, None, detail, component, size, unit)
        return OpenEvents((*self.events, event)), event

    def close(self, cause: str, t_ns: int) -> tuple[OpenEvents, ChangeEvent | None]:
        """Close the open event of ``cause``; return it with its end time."""
        event = self.get(cause)
        if event is None:
            return self, None
        remaining = tuple(e for e in self.events if e.cause != cause)
        return OpenEvents(remaining), replace(event, end_ns=t_ns)


# --- the alarm tests (see the module doc) ----------------------------------------------------

EXCEEDANCE_PROBABILITY = 0.01
"""the level u of the tail model: the chi-square(1) quantile at 0.99 (times m)"""
CUSUM_DRIFT_K = 0.75
"""CUSUM allowance, sigma: half the shift the test is tuned for (Page: k = delta / 2 is
optimal for a shift delta), here delta = 1.5 sigma. The sustained changes issue 18 names
move the whitened residual by about 0.5-2 sigma an update (a 1.23 deg/s bias step: 1.2
sigma, traced; a 0.4 deg/s step: ~0.5, below what any detector finds in 5 s,
bench.diagnosis_ceiling). The classical k = 0.5 (delta = 1) spent the budget on shifts
smaller than those; the threshold h follows k for the same run length (9.14 -> 6.25).
bench.diagnosis, 40 runs of bias steps, tyres and clean runs at two seeds (0, 100),
k = 0.5 -> 0.75: bias steps caught 35 -> 35 and 34 -> 33, median latency 1.008 -> 0.883
and 0.735 -> 0.655 s, named right 29 -> 28 and 24 -> 25; tyres 40 -> 40 both, named
38 -> 38 and 33 -> 33; clean false alarms 1 -> 0 and 4 -> 2 (over 40 x 35.5 s). Tried
too: k 0.25, 0.35 (slower, more false alarms), 0.6 (seed 0: latency 0.958 s, named 26),
1.0 (33 caught, named 26)."""
CUSUM_CLIP = 3.0
"""each normalised residual is clipped at +-3 sigma before it enters the CUSUM"""
WARM_UP_TAIL_INDEX = 0.8
"""xi of the warm-up threshold (see the module doc)"""
SENSOR_PRIOR_UPDATES = 20.0
"""weight of the prior m = 1, in updates, where the filter's noise model is a sensor's
specified noise (the gyro at rest): a chi-square prior worth n0 updates claims m to a
relative sigma of sqrt(2 / n0), here +-32 %"""
BOUND_PRIOR_UPDATES = 5.0
"""... and where it is a bound rather than a measurement (Eq. 11: the wheels' heading
noise, never below its specification): +-63 %. That model is off by factors, not by a
third (the virtual robot's mean NIS is 0.07, a real car's innovations heavy-tailed), and
20 updates of a prior m = 1 still held the learnt m at ~0.2 when the alarms armed (100
updates), so a 1.1 deg/s gyro bias step shifted the innovation by 1.2 learnt sigma
instead of ~4 (bench.diagnosis, issue 18). Worth 5 updates, the prior is 5 % of the
evidence at arming."""
_PRIOR_TAIL_UPDATES = 100.0  # ... in updates (lam: one prior exceedance at 0.01) ...
_PRIOR_EXCEEDANCES = 5.0  # ... and in exceedances (xi)


@lru_cache(maxsize=16)
def exceedance_level() -> float:
    """u: the chi-square(1) quantile at 1 - EXCEEDANCE_PROBABILITY (6.63)."""
    return float(chi2.ppf(1.0 - EXCEEDANCE_PROBABILITY, 1))


@lru_cache(maxsize=1)
def winsorised_mean() -> float:
    """E[min(X, u)] of X chi-square(1): the mean NIS of a consistent filter with every
    value above the 0.99 level counted at that level (0.977); ``m`` is learnt from such
    winsorised values divided by it, so one spike moves it by at most ~u / n."""
    u = exceedance_level()
    return float(chi2.cdf(u, 3) + u * chi2.sf(u, 1))


@lru_cache(maxsize=16)
def prior_tail_index(alpha: float) -> float:
    """xi of the prior: the Pareto tail through (u, 0.01) that crosses alpha at the
    chi-square(1) quantile at 1 - alpha, so that the prior threshold is exactly that
    quantile."""
    u = exceedance_level()
    return math.log(chi2_level(alpha) / u) / math.log(EXCEEDANCE_PROBABILITY / alpha)


@lru_cache(maxsize=16)
def chi2_level(alpha: float) -> float:
    """The chi-square(1) quantile at 1 - alpha (17.2 for alpha = 3.3e-5)."""
    return float(chi2.isf(alpha, 1))


def siegmund_run_length(h: float, k: float) -> float:
    """Average run length of a two-sided CUSUM (g+ and g- with allowance k, threshold h)
    on unit-variance Gaussian residuals without change: Siegmund's approximation for one
    side, ARL1 = (exp(2 k b) - 2 k b - 1) / (2 k^2) with b = h + 1.166, and 1 / ARL =
    2 / ARL1 for the two sides."""
    b = h + 1.166
    one_side = (math.exp(2.0 * k * b) - 2.0 * k * b - 1.0) / (2.0 * k * k)
    return 0.5 * one_side


@lru_cache(maxsize=16)
def cusum_threshold_for_run_length(run_length: float, k: float = CUSUM_DRIFT_K) -> float:
    """The CUSUM threshold h (sigma) whose two-sided average run length is
    ``run_length`` updates (:func:`siegmund_run_length` solved by bisection)."""
    lo, hi = 0.0, 200.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if siegmund_run_length(mid, k) < run_length:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class AlarmStatistics(NamedTuple):
    """What the alarm tests of one source have learnt (see the module doc); immutable."""

    updates: int = 0  # updates in motion learnt from
    exceedances: float = 0.0  # exceedances of u m learnt from (their count)
    scale: float = 1.0  # m: mean NIS of normal updates (winsorised at the threshold)
    exceed_rate: float = EXCEEDANCE_PROBABILITY  # lam: P(NIS > u m)
    log_excess: float = 0.0  # EW mean of min(ln(NIS / u m), ln(t / u m)) over exceedances
    uncensored: float = 1.0  # EW fraction of exceedances below the threshold
    positive: float = 0.0  # CUSUM g+ / g-, sigma
    negative: float = 0.0
    primed: bool = False  # log_excess holds the prior
    along_variance: float = math.nan  # the caller's own evidence: its learnt spread
    last_residual: float = 0.0  # the previous clipped residual (for the lag-1 correlation)
    residual_power: float = 1.0  # EW mean of clipped r^2 ...
    residual_lag1: float = 0.0  # ... and of r_t r_(t-1)
    gyro_step_normal_rps: float = 0.0  # the caller's: the largest one-tick gyro change
    gyro_frozen_normal_ticks: int = 0  # ... and longest run of an unchanged gyro value
    along_change_variance: float = math.nan  # the caller's: spread of its period-to-period change
    positive_run: int = 0  # updates in motion since g+ was last zero (Page's change time)
    negative_run: int = 0  # ... and g-
    offset_xx: float = 0.0  # EW means of x^2 / S and x nu / S: the innovations' normal
    offset_xy: float = 0.0  # offset c x for the caller's regressor x (see alarm_step)


class AlarmVerdict(NamedTuple):
    """One update's result: ``transient`` (NIS beyond the threshold), ``sustained`` (the
    CUSUM crossed h; it restarts), the threshold used and the normalised residual."""

    transient: bool
    sustained: bool
    threshold: float
    residual: float
    cusum_positive: float
    cusum_negative: float
    cusum_run: int = 0
    """updates since the larger CUSUM side last left zero, this one included: Page's
    estimate of how long ago a change began"""


def alarm_threshold(stats: AlarmStatistics, alpha: float) -> float:
    """t = u m (lam / alpha)^xi, at least the scaled chi-square(1) quantile at 1 - alpha
    (never a threshold below a consistent filter's)."""
    u = exceedance_level()
    xi = stats.log_excess / stats.uncensored if stats.primed else prior_tail_index(alpha)
    ratio = max(stats.exceed_rate / alpha, 1.0)
    level = u * stats.scale
    tail: float = level * ratio**xi
    return max(tail, stats.scale * chi2_level(alpha))


OFFSET_SIGNIFICANCE = 3.0
"""the learnt offset factor c is applied once it is this many standard errors from 0"""


def offset_gain(
    stats: AlarmStatistics, memory_updates: int, prior_updates: float = SENSOR_PRIOR_UPDATES
) -> float:
    """The learnt offset factor c of :func:`alarm_step`'s regressor, or 0 while it is not
    significant: its standard error is sqrt(m / (n x2)), n the statistics' effective
    number of updates and x2 the mean of x^2 / S (a weighted least-squares fit on few or
    weak turns, e.g. the dither of the wheels' turn rate as a robot starts, is noise)."""
    if stats.offset_xx <= 0.0:
        return 0.0
    gain = stats.offset_xy / stats.offset_xx
    n = min(float(memory_updates), prior_updates + stats.updates)
    se = math.sqrt(stats.scale / (n * stats.offset_xx))
    return gain if abs(gain) > OFFSET_SIGNIFICANCE * se else 0.0


def applied_offset_gain(
    stats: AlarmStatistics,
    *,
    arm_updates: int,
    memory_updates: int,
    prior_updates: float = SENSOR_PRIOR_UPDATES,
) -> float:
    """The offset factor c as :func:`alarm_step` takes it off: :func:`offset_gain` once the
    tests are armed, 0 before (a fit from the first turns of a drive is the warm-up's, as
    the scale is). A caller that uses the same c elsewhere (the naming votes of
    ``fusion.error_model``) calls this with :func:`alarm_step`'s own arguments, so that
    the two never differ."""
    if stats.updates < arm_updates:
        return 0.0
    return offset_gain(stats, memory_updates, prior_updates)


def alarm_step(
    stats: AlarmStatistics,
    nis: float,
    innovation: float,
    innovation_variance: float,
    alpha: float,
    *,
    learn: bool,
    arm_updates: int,
    memory_updates: int,
    regressor: float = 0.0,
    prior_updates: float = SENSOR_PRIOR_UPDATES,
) -> tuple[AlarmStatistics, AlarmVerdict]:
    """One update through the alarm tests of a source; ``learn``: the update is in
    motion with valid sensors (the statistics learn from it, and the tests may fire).

    alpha: the per-update false-alarm probability of each test. memory_updates: the
    statistics' memory (a plain mean until then). arm_updates: updates learnt from before
    the tests may fire. prior_updates: the weight of the prior m = 1
    (:data:`SENSOR_PRIOR_UPDATES` or :data:`BOUND_PRIOR_UPDATES`).

    regressor: x, what the innovation's *normal* mean is proportional to (a scalar
    source; 0: none). Normal is not always zero-mean: in a turn a car's inner wheel
    slips more than its outer one (load transfer; tyre slip angles), so Eq. 11's
    innovation sits at an offset while the turn lasts (the virtual robot, 1 m/s in a
    -8 deg turn: -1 mrad against a spread of 0.5 mrad around it), and at one of the other
    sign for ~2 s after it, as the filter gives back what it put into the wheel scales.
    Learnt as a spread, that offset inflated the scale and hid a bias step in a turn for
    5 s (bench.diagnosis); the caller passes the filter's response to the turn per unit
    of c (``fusion.error_model._turn_signature``). So the tests see nu - c x, with c the weighted
    least-squares fit of nu on x over the normal updates (weights 1 / S, the same memory
    and the same pause while a CUSUM climbs as the scale), applied once it is significant
    (:func:`offset_gain`)."""
    threshold = alarm_threshold(stats, alpha)
    # the offset once the tests are armed; none to take off where the regressor is 0
    # (straights)
    gain = (
        applied_offset_gain(
            stats,
            arm_updates=arm_updates,
            memory_updates=memory_updates,
            prior_updates=prior_updates,
        )
        if regressor != 0.0
        else 0.0
    )
    if gain != 0.0:
        innovation -= gain * regressor
        nis = innovation * innovation / innovation_variance
    residual = innovation / math.sqrt(stats.scale * innovation_variance)
    if not learn:
        return stats, AlarmVerdict(
            False, False, threshold, residual, stats.positive, stats.negative
        )
    armed = stats.updates >= arm_updates
    cusum_residual = residual
    if not armed:
        ratio = EXCEEDANCE_PROBABILITY / alpha
        warm_up = exceedance_level() * stats.scale * ratio**WARM_UP_TAIL_INDEX
        threshold = max(threshold, warm_up)
        # the CUSUM against the filter's own innovation variance, or the learnt one
        # when that is larger (never more sensitive than a consistent filter's)
        cusum_residual = innovation / math.sqrt(max(stats.scale, 1.0) * innovation_variance)
    transient = nis > threshold
    clipped = min(max(cusum_residual, -CUSUM_CLIP), CUSUM_CLIP)
    rho = min(max(stats.residual_lag1 / stats.residual_power, 0.0), 0.95)
    white = clipped / math.sqrt((1.0 + rho) / (1.0 - rho))
    h = cusum_threshold_for_run_length(1.0 / alpha)
    pos = max(0.0, stats.positive + white - CUSUM_DRIFT_K)
    neg = max(0.0, stats.negative - white - CUSUM_DRIFT_K)
    sustained = pos > h or neg > h
    shown = (pos, neg)
    positive_run = stats.positive_run + 1 if pos > 0.0 else 0
    negative_run = stats.negative_run + 1 if neg > 0.0 else 0
    run = positive_run if pos >= neg else negative_run
    if sustained:
        pos = neg = 0.0
        positive_run = negative_run = 0
    # learn what is normal (an alarm enters censored at the threshold); not while the
    # CUSUM is climbing (beyond a quarter of h): a drift being tested is no sample of the
    # normal scale or correlation (learnt from, it would hide itself)
    n = stats.updates + 1
    climbing = max(stats.positive, stats.negative) > h / 4.0
    w = 0.0 if climbing else 1.0 / min(float(memory_updates), prior_updates + n)
    w_rho = 0.0 if climbing else 1.0 / min(float(memory_updates), _PRIOR_TAIL_UPDATES + n)
    w_rate = 1.0 / min(float(memory_updates), _PRIOR_TAIL_UPDATES + n)
    u_level = exceedance_level() * stats.scale
    scale = stats.scale + w * (min(nis, u_level) / winsorised_mean() - stats.scale)
    exceeded = nis > u_level
    rate = stats.exceed_rate + w_rate * ((1.0 if exceeded else 0.0) - stats.exceed_rate)
    log_excess, uncensored, primed = stats.log_excess, stats.uncensored, stats.primed
    exceedances = stats.exceedances
    if not primed:
        log_excess, uncensored, primed = prior_tail_index(alpha), 1.0, True
    if exceeded:
        exceedances += 1.0
        w_tail = 1.0 / min(float(memory_updates), _PRIOR_EXCEEDANCES + exceedances)
        excess = math.log(min(nis, threshold) / u_level)
        log_excess += w_tail * (excess - log_excess)
        uncensored += w_tail * ((0.0 if nis > threshold else 1.0) - uncensored)
        uncensored = max(uncensored, 1.0 / (_PRIOR_EXCEEDANCES + exceedances))
    power, lag1 = stats.residual_power, stats.residual_lag1
    offset_xx, offset_xy = stats.offset_xx, stats.offset_xy
    if not transient:  # (an alarm's residual is no sample of the normal correlation)
        power += w_rho * (clipped * clipped - power)
        lag1 += w_rho * (clipped * stats.last_residual - lag1)
        if regressor != 0.0 or offset_xx > 0.0:
            raw = innovation + gain * regressor  # (the innovation before the offset)
            offset_xx += w * (regressor * regressor / innovation_variance - offset_xx)
            offset_xy += w * (regressor * raw / innovation_variance - offset_xy)
    new = AlarmStatistics(
        n,
        exceedances,
        scale,
        rate,
        log_excess,
        uncensored,
        pos,
        neg,
        primed,
        stats.along_variance,
        clipped,
        power,
        lag1,
        stats.gyro_step_normal_rps,
        stats.gyro_frozen_normal_ticks,
        stats.along_change_variance,
        positive_run,
        negative_run,
        offset_xx,
        offset_xy,
    )
    return new, AlarmVerdict(transient, sustained, threshold, residual, *shown, run)


SHAPE_UPDATES = 60
"""updates (6 s at 10 Hz) of innovations kept for :func:`step_or_ramp`: the sustained
alarms of Eq. 11 fire 0.5-4.5 s after a change began"""
SHAPE_BEFORE_UPDATES = 10
"""the window judged: from this many updates (1 s) before the CUSUM that fired last left
zero, Page's estimate of when the change began, to the alarm: the change's onset and
what came before it"""


def _prais_winsten(columns: np.ndarray, rho: float) -> np.ndarray:
    """Rows of ``columns`` (n x m) transformed so that AR(1) errors of lag-1 correlation
    ``rho`` become white: row 0 times sqrt(1 - rho^2), row k minus rho times row k - 1."""
    out = np.empty_like(columns)
    out[0] = columns[0] * math.sqrt(1.0 - rho * rho)
    out[1:] = columns[1:] - rho * columns[:-1]
    return out


def _sse(design: np.ndarray, target: np.ndarray) -> float:
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    return float(np.sum((target - design @ coef) ** 2))


class Shape(NamedTuple):
    """What :func:`step_or_ramp` found."""

    kind: str  # "step" or "ramp"
    bic: float  # BIC of the line less the step's: > 0 favours the step
    at: int  # the step's first value in the window
    slope: float  # the line's slope, units of the values per update


def step_or_ramp(values: Sequence[float], rho: float = 0.0) -> Shape:
    """Whether a sustained change in ``values`` (one source's innovations, oldest first,
    their errors AR(1) with lag-1 correlation ``rho``) is a *step* (the mean jumped once
    and stayed) or a *ramp* (it grew steadily): ("step" | "ramp", the BIC difference, the
    step's index in ``values``, the line's slope per update), a :class:`Shape`.

    The two models are fitted by generalised least squares (Prais-Winsten: data and
    regressors transformed so that the AR(1) errors are white): a step, two levels either
    side of the best change point (three parameters), against a straight line (two). The
    Bayesian information criterion prefers the step when n ln(SSE_line / SSE_step) >
    ln n, the extra parameter's price; beyond +-6 the evidence counts as strong (Kass &
    Raftery 1995). The whitening matters: Eq. 11's innovations are correlated (the alarm
    statistics learn rho 0.1-0.2 on the simulator's drives; more where the model errs
    longer), and to a white-noise fit a slow wander looks like a step (an AR(1) of rho
    0.7: BIC > 6 on 21 % of pure-noise windows of 20 unwhitened, 2.7 % whitened). Fewer
    than six values give ("ramp", 0, 0, 0): too few to tell."""
    n = len(values)
    if n < 6:
        return Shape("ramp", 0.0, 0, 0.0)
    rho = min(max(rho, 0.0), 0.95)
    y = _prais_winsten(np.asarray(values, dtype=float)[:, None], rho)[:, 0]
    k = np.arange(n, dtype=float)
    line = _prais_winsten(np.column_stack([np.ones(n), k]), rho)
    coef, *_ = np.linalg.lstsq(line, y, rcond=None)
    sse_line = float(np.sum((y - line @ coef) ** 2))
    best_sse, best_index = math.inf, 0
    for index in range(2, n - 1):  # at least two values either side
        after = (k >= index).astype(float)
        sse = _sse(_prais_winsten(np.column_stack([1.0 - after, after]), rho), y)
        if sse < best_sse:
            best_sse, best_index = sse, index
    bic = n * math.log(max(sse_line, 1e-30) / max(best_sse, 1e-30)) - math.log(n)
    return Shape("step" if bic > 0.0 else "ramp", bic, best_index, float(coef[1]))
