"""A stop after the accelerometer died moves the accelerometer's states only (issue 18,
found by bench.diagnosis' accel_dead draw 5): the zero-velocity update is applied even
when it fails its gate, and through the covariance it used to put the dead
accelerometer's integrated speed into the wheel scales and the gyro bias."""

from __future__ import annotations

import math

import numpy as np
from synthetic_motion import DT, DT_NS, GEOMETRY

from bench import diagnosis
from fusion.error_model import ErrorModelFilter
from fusion.types import SensorFrame

CRUISE_MPS = 1.0
BRAKE_MPS2 = 1.0


def _drive_with_a_dead_accelerometer(seed: int) -> list[SensorFrame]:
    """Rest 3 s, 0.5 s up to 1 m/s, 12 s straight, 1 s of braking, rest 3 s; the wheels
    and the gyro (bias 0.2 deg/s, white noise) are right, the accelerometer reads right
    until 2 s before the braking and 0 m/s^2 from then on (dead)."""
    rng = np.random.default_rng(seed)
    phases = [(3.0, 0.0), (0.5, 2.0), (12.0, 0.0), (1.0, -BRAKE_MPS2), (3.0, 0.0)]
    dies_at = 3.0 + 0.5 + 12.0 - 2.0
    frames, t, speed = [], 0.0, 0.0
    for duration, accel in phases:
        for _ in range(round(duration / DT)):
            t += DT
            before = speed
            speed = max(0.0, speed + accel * DT)
            d = 0.5 * (before + speed) * DT
            reads = 0.0 if t >= dies_at else accel + float(rng.normal(0.0, 0.01))
            frames.append(
                SensorFrame(
                    t_ns=round(t / DT) * DT_NS,
                    dt_s=DT,
                    d_left_m=d,
                    d_right_m=d,
                    yaw_rate_rps=math.radians(0.2) + float(rng.normal(0.0, 0.002)),
                    accel_x_mps2=reads,
                    accel_y_mps2=0.0 if t >= dies_at else float(rng.normal(0.0, 0.01)),
                )
            )
    return frames


def test_a_stop_after_the_accelerometer_died_leaves_the_wheels_and_the_gyro_alone() -> None:
    f = ErrorModelFilter(GEOMETRY)
    frames = _drive_with_a_dead_accelerometer(seed=3)
    stop_begins = round((3.0 + 0.5 + 12.0 + 1.0) / DT)
    for frame in frames[:stop_begins]:
        f.step(frame)
    before = f.calibration
    rejected = []
    for frame in frames[stop_begins:]:
        out = f.step(frame)
        rejected += [st for st in out.statuses if st.source == "zero_velocity" and st.rejected]
    after = f.calibration
    # the stop's first update found the accelerometer's speed ~1 m/s off and failed its
    # gate (as it must: the test is about what it then moves)
    assert rejected and rejected[0].innovation[0] > 0.9  # m/s: its speed, not 0
    # the stop says nothing about the wheels' scales: before the fix it moved them by
    # 8e-4 here (a straight, where they hardly correlate with the accelerometer's speed)
    # and by 28 % on bench.diagnosis' draw (after turns); now by what the gyro row's
    # small innovation carries (0 to 1e-5)
    assert abs(after.wheel_scale_left - before.wheel_scale_left) < 1e-4
    assert abs(after.wheel_scale_right - before.wheel_scale_right) < 1e-4
    assert abs(math.degrees(after.gyro_bias_rps - before.gyro_bias_rps)) < 0.05
    # ... and the accelerometer's speed is 0 at the stop, its bias what it reads there
    assert abs(f.state.solutions.v_a) < 0.01
    assert abs(after.accel_bias_x_mps2) < 0.01


def test_a_dead_accelerometer_before_a_stop_is_named_and_the_gyro_is_not() -> None:
    # bench.diagnosis' draw 5 of accel_dead: the accelerometer dies 2.6 s before the
    # stop; at the stop the corrupted gyro bias raised a gyro_bias_change (the first
    # alarm, naming a healthy gyro)
    case = diagnosis.simulate_case("accel_dead", 5, diagnosis.case_rng("accel_dead", 5))
    first = case["first_alarm"]
    assert first is not None
    assert (first["cause"], first["component"]) == ("accelerometer_stuck", "accelerometer")
    assert not [a for a in case["alarms"] if a["component"] == "gyro"], case["alarms"]
