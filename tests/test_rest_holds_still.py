"""At rest nothing moves (issue 16 item 9): encoders that dither by a count must not creep
the position or the distance while the error-model filter says the robot stands; a start
after a stop loses no travel."""

from __future__ import annotations

import math

import numpy as np
import pytest
from synthetic_motion import DT, DT_NS, GEOMETRY

from fusion.error_model import ErrorModelFilter, ErrorModelParams
from fusion.types import SensorFrame

PARAMS = ErrorModelParams()
COUNT = PARAMS.wheel_resolution_m


def _standing_frames(seconds: float, seed: int) -> list[SensorFrame]:
    """A robot standing on code edges: each wheel toggles by one count now and then (net
    zero), the gyro reads 0.3 deg/s of bias plus white noise, the accelerometer gravity-free
    noise."""
    rng = np.random.default_rng(seed)
    frames = []
    position = {"left": 0, "right": 0}  # counts: 0 or 1 (on an edge)
    for k in range(1, round(seconds / DT) + 1):
        d = {}
        for wheel in ("left", "right"):
            new = position[wheel] ^ (1 if rng.random() < 0.2 else 0)
            d[wheel] = (new - position[wheel]) * COUNT
            position[wheel] = new
        frames.append(
            SensorFrame(
                k * DT_NS,
                DT,
                d["left"],
                d["right"],
                math.radians(0.3) + rng.normal(0.0, 2e-3),
                rng.normal(0.0, 0.01),
                rng.normal(0.0, 0.01),
            )
        )
    return frames


def test_position_and_speed_hold_still_at_rest() -> None:
    f = ErrorModelFilter(GEOMETRY, PARAMS)
    frames = _standing_frames(120.0, seed=3)
    poses = []
    for frame in frames:
        out = f.step(frame)
        if out.at_rest:
            assert out.speed_mps == 0.0
            poses.append(out.pose)
    assert len(poses) > 0.95 * len(frames)  # the dither is recognised as rest
    # no dead reckoning at rest: what remains is the updates' feedback through the
    # covariance, 1e-7 m here (integrating the dither moved the position by centimetres)
    first = poses[0]
    assert max(math.hypot(p.x_m - first.x_m, p.y_m - first.y_m) for p in poses) < 1e-5
    # the zero-velocity updates pinned the gyro bias meanwhile
    assert math.degrees(f.calibration.gyro_bias_rps) == pytest.approx(0.3, abs=0.03)


def test_a_start_after_a_stop_keeps_its_first_travel() -> None:
    f = ErrorModelFilter(GEOMETRY, PARAMS)
    for frame in _standing_frames(5.0, seed=4):
        f.step(frame)
    assert f.state.at_rest
    x0 = f.pose.x_m
    t0 = 5.0
    travelled = 0.0
    # a start at 1 m/s^2 from standing: its first tick moves less than a count
    for k in range(1, 101):
        v0, v1 = (k - 1) * DT, k * DT
        d = 0.5 * (v0 + v1) * DT
        travelled += d
        f.step(SensorFrame(round((t0 + k * DT) * 1e9), DT, d, d, math.radians(0.3), 1.0, 0.0))
    assert f.pose.x_m - x0 == pytest.approx(travelled, abs=2 * COUNT)
