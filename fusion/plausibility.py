"""Dead and implausible inertial sensors, told from the wheels (issue 13, item 4).

The HAL marks a sample invalid when it can tell from the sample alone (stale, at a rail,
out of range). A sensor can also fail in ways no single sample shows: an accelerometer
whose bus signal reads a constant 0.0 for the whole drive, a gyro frozen at its last
value, a channel wired with the wrong sign or to the wrong signal. Fusing such a sensor
corrupts the calibrations it touches (Eq. 12 would "learn" the accelerometer bias of a
dead channel, Eq. 11 would pull the heading to a frozen gyro), so the error-model filter
asks this monitor each tick whether to leave the gyro or the accelerometer out. The
wheels are the reference: they are the one sensor the filter cannot run without.

Two tests per sensor, each with a stated physical bound rather than a tuned threshold:

- **stuck**: the value has not changed (beyond a few ulps of the prefilter's rounding,
  ``SAME_VALUE_TOLERANCE``) for ``STUCK_S`` (3 s) while the
  motion the sensor must see, as the wheels give it (low-passed over 0.5 s, and after
  ``SETTLE_S`` of the run, so that the low pass's own lag does not count), *changed* by
  more than a live
  sensor could hide under one constant code: the wheels' turn rate spanned more than
  ``TURN_RATE_RPS`` (0.1 rad/s, 5.7 deg/s, 23 codes of a car's 0.244 deg/s yaw-rate
  signal) for the gyro; the wheels' forward acceleration or v * omega spanned more than
  ``ACCELERATION_MPS2`` (0.5 m/s^2, 14 codes of 0.036 m/s^2) for the accelerometer. A
  constant reading in a steady turn, at a standstill or while cruising is not a fault
  (a bus signal can hold one code for seconds there).
- **implausible**: the sensor disagrees with the wheels' kinematics, averaged over
  ``contradiction_tau_s`` (5 s) of motion above 0.5 m/s (each tick's difference clipped
  at twice the bound; held while a wheel-slip event is open), by more than any working
  sensor can: the gyro minus the wheels' turn rate beyond ``gyro_bound_rps`` (5 deg/s,
  ten times a MEMS gyro's turn-on bias, and beyond a skid-steer's track error at its
  turn rates); the forward specific force minus the wheels' dv/dt, or the lateral one
  minus v * omega, beyond ``accel_bound_mps2`` (2.5 m/s^2: gravity on a 15 deg slope or
  a bias of a quarter g).

**Which sensor moved** (:func:`heading_drift_culprit`): when Eq. 11 sees the wheels' and
the gyro's headings part, either may be at fault (a tyre slipping or losing radius, a
gyro whose bias stepped). A third yaw rate settles it in motion: the lateral
accelerometer's a_y / v. The monitor keeps, for gyro - a_y/v and for wheels - a_y/v, a
fast (1 s) and a slow (20 s) average over steady motion (above 0.5 m/s, below
0.2 m/s^2 and 0.1 rad/s^2); their difference is how far each has moved
lately (the sensors' constant biases cancel in it). The one that moved at least twice as
far as the other, and by more than ``VOTE_MIN_RPS``, is the culprit; otherwise (too
slow, no plausible accelerometer, a common-mode transient) there is none and the change
detection keeps its default, the wheels.

A flagged sensor is re-admitted as soon as its value changes again (stuck) or the
average contradiction falls below half its bound (implausible; the hysteresis stops a
sensor near the bound from toggling). Everything here uses the *raw* wheel distances:
the filter's own calibration is what a bad sensor would corrupt.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from fusion.types import SensorFrame

STUCK_S = 3.0
SETTLE_S = 1.5  # the first part of a run, while the low-passed references settle
TURN_RATE_RPS = 0.1
ACCELERATION_MPS2 = 0.5
CONTRADICTION_TAU_S = 5.0
CONTRADICTION_MIN_SPEED_MPS = 0.5
GYRO_BOUND_RPS = math.radians(5.0)
ACCEL_BOUND_MPS2 = 2.5
VOTE_FAST_TAU_S = 1.0
VOTE_SLOW_TAU_S = 20.0
VOTE_MIN_SPEED_MPS = 0.5
VOTE_READY_S = 3.0  # motion needed before the slow average means anything
# steady motion only: in a speed or turn-rate change the accelerometer (ahead of the rear
# axle, behind its own filter) sees L domega/dt and a lag that the others do not
VOTE_STEADY_ACCEL_MPS2 = 0.2
VOTE_STEADY_TURN_RPS2 = 0.1
VOTE_MIN_RPS = 0.01  # 0.6 deg/s: below it the accelerometer's rounding decides
SAME_VALUE_TOLERANCE = 1e-9
"""relative: a prefiltered constant code settles on its value only to a few ulps (the
IIR's rounding can cycle in the last bits for ever), so "unchanged" allows 1e-9 of it
(nine orders below any sensor's resolution: a 10-bit accelerometer's code is 0.4 %)"""
SPEED_TAU_S = 0.5  # low pass of the wheels' speed and turn rate (a count of dither per
# tick is a large instantaneous rate on a narrow track)


class ChannelWatch(NamedTuple):
    """Per-channel run of identical values: the value, how long (s), and the range the
    wheels' reference for this channel spanned meanwhile (its units)."""

    value: float = math.nan
    unchanged_s: float = 0.0
    reference_min: float = math.inf
    reference_max: float = -math.inf

    @property
    def reference_span(self) -> float:
        return self.reference_max - self.reference_min


class PlausibilityState(NamedTuple):
    """What the monitor carries between ticks."""

    yaw_rate: ChannelWatch = ChannelWatch()
    accel_x: ChannelWatch = ChannelWatch()
    accel_y: ChannelWatch = ChannelWatch()
    speed_lp_mps: float = math.nan  # low-passed wheel speed, m/s
    turn_rate_lp_rps: float = 0.0  # low-passed wheel turn rate, rad/s
    gyro_contradiction_rps: float = 0.0  # averaged gyro - wheel turn rate, rad/s
    accel_x_contradiction_mps2: float = 0.0  # averaged a_x - dv/dt, m/s^2
    accel_y_contradiction_mps2: float = 0.0  # averaged a_y - v omega, m/s^2
    gyro_vote_fast_rps: float = 0.0  # averages of gyro - a_y / v (fast, slow), rad/s
    gyro_vote_slow_rps: float = 0.0
    wheels_vote_fast_rps: float = 0.0  # ... of the wheels' turn rate - a_y / v
    wheels_vote_slow_rps: float = 0.0
    vote_motion_s: float = 0.0  # time the averages have been fed
    gyro_stuck: bool = False
    accel_stuck: bool = False
    gyro_implausible: bool = False
    accel_implausible: bool = False

    @property
    def gyro_excluded(self) -> bool:
        return self.gyro_stuck or self.gyro_implausible

    @property
    def accel_excluded(self) -> bool:
        return self.accel_stuck or self.accel_implausible


class Verdict(NamedTuple):
    """A change of a flag this tick: (cause, True = opened / False = cleared, detail)."""

    cause: str
    opened: bool
    detail: str


def _watch(
    watch: ChannelWatch, value: float, valid: bool, reference: float, dt: float
) -> ChannelWatch:
    if not valid or not math.isfinite(value):
        return ChannelWatch()
    if not abs(value - watch.value) <= SAME_VALUE_TOLERANCE * max(1.0, abs(value)):
        return ChannelWatch(value, 0.0)  # (also the first value: watch.value is NaN)
    unchanged_s = watch.unchanged_s + dt
    if unchanged_s < SETTLE_S:
        return ChannelWatch(value, unchanged_s)
    return ChannelWatch(
        value,
        unchanged_s,
        min(watch.reference_min, reference),
        max(watch.reference_max, reference),
    )


def _is_stuck(watch: ChannelWatch, span: float) -> bool:
    return watch.unchanged_s >= STUCK_S and watch.reference_span > span


def monitor(
    state: PlausibilityState, frame: SensorFrame, track_m: float, wheels_suspect: bool = False
) -> tuple[PlausibilityState, tuple[Verdict, ...]]:
    """One tick: the new state and the flags that changed (see the module doc).

    ``wheels_suspect``: the filter's change detection holds the wheels at fault (a slip
    event is open): the contradiction averages are then held, since the wheels are no
    reference (a stopped encoder at 1 m/s is a turn rate of v / track, which must not be
    blamed on the gyro)."""
    dt = frame.dt_s
    wheels = frame.wheels_valid and math.isfinite(frame.d_left_m + frame.d_right_m)
    if not wheels:  # no reference: hold every flag and average as it is
        return state, ()
    speed = 0.5 * (frame.d_left_m + frame.d_right_m) / dt
    turn_rate = (frame.d_right_m - frame.d_left_m) / (track_m * dt)
    previous = state.speed_lp_mps
    alpha = min(dt / SPEED_TAU_S, 1.0)
    if math.isfinite(previous):
        speed_lp = previous + alpha * (speed - previous)
        wheel_accel = (speed_lp - previous) / dt
        turn_lp = state.turn_rate_lp_rps + alpha * (turn_rate - state.turn_rate_lp_rps)
    else:
        speed_lp, wheel_accel, turn_lp = speed, 0.0, turn_rate
    lateral = speed_lp * turn_lp
    yaw_watch = _watch(state.yaw_rate, frame.yaw_rate_rps, frame.gyro_valid, turn_lp, dt)
    ax_watch = _watch(state.accel_x, frame.accel_x_mps2, frame.accel_valid, wheel_accel, dt)
    ay_watch = _watch(state.accel_y, frame.accel_y_mps2, frame.accel_valid, lateral, dt)

    gyro_c = state.gyro_contradiction_rps
    ax_c = state.accel_x_contradiction_mps2
    ay_c = state.accel_y_contradiction_mps2
    if abs(speed) >= CONTRADICTION_MIN_SPEED_MPS and not wheels_suspect:
        # each tick's difference clipped at twice the bound: a short spike (a bump, a
        # slip the gate has not caught yet) moves the 5 s average by at most 2 x bound x
        # its length / 5 s, so only a sustained contradiction reaches the bound
        w = min(dt / CONTRADICTION_TAU_S, 1.0)
        if frame.gyro_valid and math.isfinite(frame.yaw_rate_rps):
            gyro_c += w * (_clip(frame.yaw_rate_rps - turn_rate, 2 * GYRO_BOUND_RPS) - gyro_c)
        if frame.accel_valid and math.isfinite(frame.accel_x_mps2 + frame.accel_y_mps2):
            ax_c += w * (_clip(frame.accel_x_mps2 - wheel_accel, 2 * ACCEL_BOUND_MPS2) - ax_c)
            ay_c += w * (_clip(frame.accel_y_mps2 - lateral, 2 * ACCEL_BOUND_MPS2) - ay_c)

    votes = (
        state.gyro_vote_fast_rps,
        state.gyro_vote_slow_rps,
        state.wheels_vote_fast_rps,
        state.wheels_vote_slow_rps,
        state.vote_motion_s,
    )
    accel_usable = not (state.accel_stuck or state.accel_implausible)
    if (
        abs(speed_lp) >= VOTE_MIN_SPEED_MPS
        and abs(wheel_accel) < VOTE_STEADY_ACCEL_MPS2
        and abs(turn_lp - state.turn_rate_lp_rps) < VOTE_STEADY_TURN_RPS2 * dt
        and accel_usable
        and frame.gyro_valid
        and frame.accel_valid
        and math.isfinite(frame.yaw_rate_rps + frame.accel_y_mps2)
    ):
        accel_rate = frame.accel_y_mps2 / speed_lp
        g = frame.yaw_rate_rps - accel_rate
        wh = turn_lp - accel_rate
        # growing memory at first (a plain mean over the motion so far), so that the slow
        # average means something before VOTE_SLOW_TAU_S of motion
        fed = votes[4] + dt
        fast = max(dt / VOTE_FAST_TAU_S, dt / fed)
        slow = max(dt / VOTE_SLOW_TAU_S, dt / fed)
        votes = (
            votes[0] + fast * (g - votes[0]),
            votes[1] + slow * (g - votes[1]),
            votes[2] + fast * (wh - votes[2]),
            votes[3] + slow * (wh - votes[3]),
            votes[4] + dt,
        )

    # (each event's text is written only on the tick its flag changes)
    verdicts: list[Verdict] = []
    gyro_stuck = _flag(
        state.gyro_stuck,
        _is_stuck(yaw_watch, TURN_RATE_RPS),
        yaw_watch.unchanged_s >= STUCK_S,
    )
    if gyro_stuck != state.gyro_stuck:
        verdicts.append(
            Verdict(
                "gyro_stuck",
                gyro_stuck,
                f"yaw rate unchanged at {yaw_watch.value:+.5f} rad/s for "
                f"{yaw_watch.unchanged_s:.1f} s while the wheels' turn rate spanned "
                f"{yaw_watch.reference_min:+.3f} .. {yaw_watch.reference_max:+.3f} rad/s"
                if gyro_stuck
                else "",
            )
        )
    x_stuck = _is_stuck(ax_watch, ACCELERATION_MPS2)
    accel_stuck = _flag(
        state.accel_stuck,
        x_stuck or _is_stuck(ay_watch, ACCELERATION_MPS2),
        ax_watch.unchanged_s >= STUCK_S or ay_watch.unchanged_s >= STUCK_S,
    )
    if accel_stuck != state.accel_stuck:
        stuck = ax_watch if x_stuck else ay_watch
        channel, reference = ("accel_x", "forward acceleration") if x_stuck else (
            "accel_y",
            "v * omega",
        )
        verdicts.append(
            Verdict(
                "accelerometer_stuck",
                accel_stuck,
                f"{channel} unchanged at {stuck.value:+.4f} m/s^2 for {stuck.unchanged_s:.1f} s "
                f"while the wheels' {reference} spanned {stuck.reference_min:+.2f} .. "
                f"{stuck.reference_max:+.2f} m/s^2"
                if accel_stuck
                else "",
            )
        )
    gyro_implausible = _flag(
        state.gyro_implausible,
        abs(gyro_c) > GYRO_BOUND_RPS,
        abs(gyro_c) > 0.5 * GYRO_BOUND_RPS,
    )
    if gyro_implausible != state.gyro_implausible:
        verdicts.append(
            Verdict(
                "gyro_implausible",
                gyro_implausible,
                f"yaw rate disagrees with the wheels' turn rate by {math.degrees(gyro_c):+.1f} "
                f"deg/s on average over {CONTRADICTION_TAU_S:.0f} s (bound "
                f"{math.degrees(GYRO_BOUND_RPS):.0f})"
                if gyro_implausible
                else "",
            )
        )
    accel_off = max(abs(ax_c), abs(ay_c))
    accel_implausible = _flag(
        state.accel_implausible,
        accel_off > ACCEL_BOUND_MPS2,
        accel_off > 0.5 * ACCEL_BOUND_MPS2,
    )
    if accel_implausible != state.accel_implausible:
        verdicts.append(
            Verdict(
                "accelerometer_implausible",
                accel_implausible,
                f"specific force disagrees with the wheels' kinematics by {ax_c:+.2f} m/s^2 "
                f"forward, {ay_c:+.2f} m/s^2 lateral on average over "
                f"{CONTRADICTION_TAU_S:.0f} s (bound {ACCEL_BOUND_MPS2})"
                if accel_implausible
                else "",
            )
        )
    new_state = PlausibilityState(
        yaw_watch,
        ax_watch,
        ay_watch,
        speed_lp,
        turn_lp,
        gyro_c,
        ax_c,
        ay_c,
        *votes,
        gyro_stuck,
        accel_stuck,
        gyro_implausible,
        accel_implausible,
    )
    return new_state, tuple(verdicts)


def _clip(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)


def _flag(was: bool, raise_now: bool, keep: bool) -> bool:
    """A flag with hysteresis: raised when ``raise_now``, kept while ``keep``."""
    return raise_now or (was and keep)


def heading_drift_culprit(state: PlausibilityState) -> tuple[str | None, float, str]:
    """Which of the gyro and the wheels moved lately against the lateral accelerometer
    (see the module doc): ("gyro" | "wheels" | None, how far it moved in rad/s, the
    evidence in words)."""
    if state.vote_motion_s < VOTE_READY_S:
        return None, 0.0, "no accelerometer vote yet"
    moved_gyro = state.gyro_vote_fast_rps - state.gyro_vote_slow_rps
    moved_wheels = state.wheels_vote_fast_rps - state.wheels_vote_slow_rps
    evidence = (
        f"against the lateral accelerometer's a_y/v, the gyro moved "
        f"{math.degrees(moved_gyro):+.2f} deg/s and the wheels {math.degrees(moved_wheels):+.2f} "
        f"deg/s over the last {VOTE_FAST_TAU_S:.0f} s"
    )
    if abs(moved_gyro) > VOTE_MIN_RPS and abs(moved_gyro) > 2.0 * abs(moved_wheels):
        return "gyro", moved_gyro, evidence
    if abs(moved_wheels) > VOTE_MIN_RPS and abs(moved_wheels) > 2.0 * abs(moved_gyro):
        return "wheels", moved_wheels, evidence
    return None, 0.0, evidence
