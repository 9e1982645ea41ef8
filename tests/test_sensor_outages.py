"""Sensors that stop or die while the robot drives, and a gyro bias that steps: what the
error-model filter does with them (issue 18's fault classes, measured by where the run
ends in bench.diagnosis).

- A wheel whose encoder stops while it rolls is left out, its travel taken from the
  other wheel and the gyro (``fusion.error_model._stopped_encoder``); a wheel that truly
  stands in a pivot about it is not.
- While the gyro is out, its heading follows the wheels' turn.
- A gyro that dies in a turn (a jump to its zero-rate code) is suspended until it lives
  and agrees with the wheels again (``_gyro_suspended``), a ``gyro_suspended`` event
  lasting as long.
- A bias step or a drifting wheel the alarm names is accommodated
  (``_accommodated_change``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from synthetic_motion import DT, DT_NS, GEOMETRY

from fusion.error_model import ErrorModelFilter, FusionOutput
from fusion.types import SensorFrame

TRACK = GEOMETRY.track_m


_RNG = np.random.default_rng(7)


def _frame(k: int, d_left: float, d_right: float, yaw_rate: float) -> SensorFrame:
    """A tick of exact wheel travel and a gyro with white noise (0.1 deg/s: a live gyro
    never holds its value; one that does is a stuck gyro, fusion.plausibility)."""
    noise = float(_RNG.normal(0.0, math.radians(0.1)))
    return SensorFrame(k * DT_NS, DT, d_left, d_right, yaw_rate + noise, 0.0, 0.0)


def _run(frames: list[SensorFrame]) -> list[FusionOutput]:
    f = ErrorModelFilter(GEOMETRY)
    return [f.step(frame) for frame in frames]


def _opened(outputs: list[FusionOutput], cause: str) -> list[tuple[int, str]]:
    return [
        (k, ev.component)
        for k, out in enumerate(outputs)
        for ev in out.events
        if ev.cause == cause and ev.end_ns is None
    ]


def test_a_stopped_encoder_is_left_out_and_the_speed_holds() -> None:
    # 2 s at rest, 6 s straight at 1 m/s; from 4 s the left encoder reads nothing for 2 s
    v = 1.0
    frames = []
    for k in range(1, 801):
        moving = k > 200
        d = v * DT if moving else 0.0
        left = 0.0 if 400 < k <= 600 else d
        frames.append(_frame(k, left, d, 0.0))
    out = _run(frames)
    opened = _opened(out, "encoder_stopped")
    assert opened and opened[0][1] == "left_wheel"
    assert 401 <= opened[0][0] <= 403  # two ticks of evidence
    # its travel came from the right wheel and the gyro: the speed held at 1 m/s, not 0.5
    assert all(abs(o.speed_mps - v) < 0.02 for o in out[410:600])
    # the wheels' heading followed the gyro: no turn was dead-reckoned
    assert abs(out[-1].pose.theta_rad) < 0.01
    assert abs(out[-1].pose.x_m - v * 6.0) < 0.05  # where a run without the fault ends
    closed = [ev for o in out for ev in o.events if ev.cause == "encoder_stopped" and ev.end_ns]
    assert closed and closed[0].end_ns <= 7.0e9  # ended within 1 s of counting again


def test_a_wheel_standing_in_a_pivot_about_it_is_no_stopped_encoder() -> None:
    # a skid-steer pivoting about its left track: the left wheel stands, the right rolls
    # at 0.5 m/s and the gyro turns at 0.5 / track: the wheels and the gyro agree
    v = 0.5
    frames = [_frame(k, 0.0, 0.0, 0.0) for k in range(1, 201)]
    frames += [_frame(k, 0.0, v * DT, v / TRACK) for k in range(201, 501)]
    out = _run(frames)
    assert _opened(out, "encoder_stopped") == []
    # ... and the left wheel's zero is fused as read: the centre moves at v / 2
    assert all(abs(o.speed_mps - 0.5 * v) < 0.01 for o in out[220:500])
    assert math.isfinite(out[-1].pose.x_m)


def test_while_the_gyro_is_out_its_heading_follows_the_wheels() -> None:
    # 2 s at rest, then 1 m/s: straight, a 1 s turn at 0.3 rad/s, straight again; the
    # gyro is marked invalid from 3 s to 5.5 s, over the whole turn. Holding its last
    # rate (0) missed the 0.3 rad turn; the wheels saw it.
    v, omega = 1.0, 0.3
    frames = []
    for k in range(1, 801):
        t = k * DT
        moving = t > 2.0
        w = omega if 3.5 < t <= 4.5 else 0.0
        d_left = (v - 0.5 * w * TRACK) * DT if moving else 0.0
        d_right = (v + 0.5 * w * TRACK) * DT if moving else 0.0
        frame = _frame(k, d_left, d_right, w)
        if 3.0 < t <= 5.5:
            frame = SensorFrame(
                frame.t_ns, DT, d_left, d_right, math.nan, 0.0, 0.0, gyro_valid=False
            )
        frames.append(frame)
    out = _run(frames)
    # during the outage, after the turn (t = 5.2 s): the heading has turned with the robot
    assert abs(out[519].pose.theta_rad - omega * 1.0) < 0.01
    # ... and the gyro, back, is fused again without a jump of the heading
    assert abs(out[-1].pose.theta_rad - out[519].pose.theta_rad) < 0.01


def _turning_drive_with_a_dead_gyro(
    dies: tuple[float, float],
) -> tuple[list[SensorFrame], list[float]]:
    """1 m/s from 2 s; a turn eased in over 8-9 s to 0.5 rad/s and held to 14 s; the gyro
    reads 0 rad/s, flat (dead, still marked valid), from ``dies[0]`` to ``dies[1]``.
    Frames and the true heading after each."""
    v, omega_max = 1.0, 0.5
    frames, headings, heading = [], [], 0.0
    for k in range(1, 1401):
        t = k * DT
        moving = t > 2.0
        omega = omega_max * min(max(t - 8.0, 0.0), 1.0)
        d_left = (v - 0.5 * omega * TRACK) * DT if moving else 0.0
        d_right = (v + 0.5 * omega * TRACK) * DT if moving else 0.0
        heading += omega * DT if moving else 0.0
        frame = _frame(k, d_left, d_right, omega)
        if dies[0] < t <= dies[1]:
            frame = SensorFrame(frame.t_ns, DT, d_left, d_right, 0.0, 0.0, 0.0)
        frames.append(frame)
        headings.append(heading)
    return frames, headings


def test_a_gyro_that_dies_in_a_turn_is_left_out_until_it_lives_again() -> None:
    frames, truth = _turning_drive_with_a_dead_gyro((11.0, 12.5))
    out = _run(frames)
    # Eq. 11's gate failed as its value jumped to 0: the gyro heading took the jump and,
    # left out, followed the wheels (before: the gate blamed the wheels, whose heading
    # was pulled onto the dead gyro's, 0.5 rad/s for as long as it was dead)
    k = round(12.4 / DT) - 1
    assert abs(out[k].pose.theta_rad - truth[k]) < 0.03
    # alive again, it is fused again (Eq. 11 resumes) and the heading holds
    assert any(st.source == "odometry_gyro_heading" for o in out[1300:] for st in o.statuses)
    assert abs(out[-1].pose.theta_rad - truth[-1]) < 0.03
    # /diagnostics says so: the suspension opens as the gyro dies and ends once it has
    # lived and agreed with the wheels again (after 12.5 s, within about a second)
    (opened,) = _opened(out, "gyro_suspended")
    assert opened[1] == "gyro" and 11.0 <= (opened[0] + 1) * DT <= 11.2
    ended = [
        (k + 1) * DT
        for k, o in enumerate(out)
        for ev in o.events
        if ev.cause == "gyro_suspended" and ev.end_ns is not None
    ]
    assert len(ended) == 1 and 12.5 < ended[0] <= 13.5, ended


def test_a_change_named_by_the_alarm_is_accommodated_within_the_specs() -> None:
    from dataclasses import replace

    from fusion.change_detection import ChangeEvent
    from fusion.error_model import ErrorModelParams, _accommodated_change
    from fusion.models import StateIndex as S

    params = ErrorModelParams()
    P = np.eye(S.SIZE) * 1e-6

    def step(size: float, source: str = "odometry_gyro_heading") -> ChangeEvent:
        return ChangeEvent("gyro_bias_change", source, 0, None, "", "gyro", size, "deg/s")

    def wheel(cause: str, component: str = "left_wheel") -> ChangeEvent:
        return ChangeEvent(cause, "odometry_gyro_heading", 0, None, "", component, 2.0, "%")

    grown = _accommodated_change(P, [step(1.2)], params)
    assert grown[S.B_G, S.B_G] == pytest.approx(1e-6 + math.radians(1.2) ** 2)
    assert grown[S.TH_G, S.TH_G] == P[S.TH_G, S.TH_G]  # nothing else
    # beyond 3 x the turn-on bias spec (2 deg/s) it is no bias step; a stop's gyro row
    # is its own update; an event that ended is no news
    assert _accommodated_change(P, [step(55.3)], params) is P
    assert _accommodated_change(P, [step(1.2, "zero_velocity")], params) is P
    assert _accommodated_change(P, [replace(step(1.2), end_ns=5)], params) is P
    # a wheel named for a sustained drift: its scale, by its tolerance; a slip burst is
    # a transient, not a change of the wheel
    grown = _accommodated_change(P, [wheel("sustained_wheel_slip", "right_wheel")], params)
    assert grown[S.EPS_R, S.EPS_R] == pytest.approx(1e-6 + params.wheel_scale_sigma**2)
    assert grown[S.EPS_L, S.EPS_L] == P[S.EPS_L, S.EPS_L]
    assert _accommodated_change(P, [wheel("wheel_slip")], params) is P
