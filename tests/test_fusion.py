"""Tests of the fusion core: Kalman algebra, Eq. 4/6/9 Jacobians, the error-model filter,
change detection and the baselines."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from synthetic_motion import DT, DT_NS, GEOMETRY, Motion, generate

from fusion import kalman
from fusion.baselines import BASELINE_NAMES, Gyrodometry, make_baselines
from fusion.change_detection import CusumState, OpenEvents, cusum_step
from fusion.error_model import (
    Calibration,
    ErrorModelFilter,
    ErrorModelParams,
    Solutions,
    _transition_and_noise,
    initial_state,
    propagate_solutions,
    step,
)
from fusion.errors import InvalidInputError, NumericalError
from fusion.kinematics import ackermann_yaw_rate, odometry_step, rear_wheel_speeds
from fusion.models import STATE_NAMES
from fusion.models import StateIndex as S
from fusion.types import Pose2D, SensorFrame, VehicleGeometry, wrap_angle

# The synthetic frames carry mid-tick rates with no anti-alias filter in front: the only
# "delay" is the half tick the filter's integration already accounts for.
SYNTHETIC = ErrorModelParams(gyro_delay_s=0.005, accel_delay_s=0.005)

# --------------------------------------------------------------------------- kalman core


def _random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


@given(st.integers(0, 10_000), st.integers(1, 4))
@settings(max_examples=40, deadline=None)
def test_joseph_update_equals_textbook_form_for_optimal_gain(seed: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    n = 6
    P = _random_spd(rng, n)
    x = rng.normal(size=n)
    H = rng.normal(size=(m, n))
    R = _random_spd(rng, m) * 0.1
    z = rng.normal(size=m)
    x1, P1, status = kalman.update(x, P, z, H, R)
    S_ = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S_)
    np.testing.assert_allclose(x1, x + K @ (z - H @ x), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(P1, (np.eye(n) - K @ H) @ P, rtol=1e-7, atol=1e-9)
    nu = z - H @ x
    assert status.nis == pytest.approx(float(nu @ np.linalg.solve(S_, nu)), rel=1e-9)
    assert status.fused and not status.rejected
    assert kalman.is_symmetric_positive_definite(P1)


def test_gate_rejects_outlier_and_leaves_state_unchanged() -> None:
    x = np.zeros(2)
    P = np.eye(2) * 0.01
    H = np.array([[1.0, 0.0]])
    R = np.array([[1e-4]])
    x1, P1, status = kalman.update(x, P, np.array([10.0]), H, R, source="t", gate_probability=0.999)
    assert status.rejected and not status.fused
    assert status.test_ratio > 1.0
    np.testing.assert_array_equal(x1, x)
    np.testing.assert_array_equal(P1, P)
    d = status.to_dict()
    assert d["source"] == "t" and d["rejected"] is True


def test_update_names_bad_shapes_and_values() -> None:
    x = np.zeros(3)
    P = np.eye(3)
    with pytest.raises(InvalidInputError, match="do not fit"):
        kalman.update(x, P, np.zeros(2), np.zeros((1, 3)), np.eye(1), source="aid")
    with pytest.raises(InvalidInputError, match="not finite"):
        kalman.update(x, P, np.array([math.nan]), np.ones((1, 3)), np.eye(1), source="aid")
    with pytest.raises(NumericalError):
        kalman.normalised_innovation_squared(np.ones(2), -np.eye(2))


def test_chi2_band_brackets_the_dof() -> None:
    lo, hi = kalman.chi2_band(3, 20)
    assert lo < 3.0 < hi
    assert lo == pytest.approx(2.024, abs=0.01) and hi == pytest.approx(4.165, abs=0.01)


# ------------------------------------------------------------------ Jacobians (Eq. 4/6/9)


def _perturbed_propagation(
    base: Solutions, delta: np.ndarray, inputs: dict[str, float], geometry: VehicleGeometry
) -> np.ndarray:
    """Solution errors after one step when the initial solutions carry the solution
    errors of ``delta`` and the compensated sensors carry its residuals."""
    sol = Solutions(
        base.x_e + delta[S.X_E],
        base.y_e + delta[S.Y_E],
        base.theta_e + delta[S.TH_E],
        base.theta_g + delta[S.TH_G],
        base.v_a + delta[S.V_A],
        base.x_a + delta[S.X_A],
        base.y_a + delta[S.Y_A],
    )
    d_left = inputs["d_left"] * (1.0 + delta[S.EPS_L])
    d_right = inputs["d_right"] * (1.0 + delta[S.EPS_R])
    track = inputs["track"] - delta[S.TRACK]  # residual = W_true - W_est
    yaw = inputs["yaw"] * (1.0 + delta[S.S_G]) + delta[S.B_G]
    ax = inputs["ax"] + delta[S.B_AX]
    true = propagate_solutions(
        base,
        geometry,
        DT,
        inputs["d_left"],
        inputs["d_right"],
        inputs["track"],
        inputs["yaw"],
        inputs["ax"],
    )
    est = propagate_solutions(sol, geometry, DT, d_left, d_right, track, yaw, ax)
    out = np.zeros(S.SIZE)
    out[S.X_E] = est.x_e - true.x_e
    out[S.Y_E] = est.y_e - true.y_e
    out[S.TH_E] = est.theta_e - true.theta_e
    out[S.TH_G] = est.theta_g - true.theta_g
    out[S.V_A] = est.v_a - true.v_a
    out[S.X_A] = est.x_a - true.x_a
    out[S.Y_A] = est.y_a - true.y_a
    for i in (S.EPS_R, S.EPS_L, S.TRACK, S.B_G, S.B_AX, S.B_AY, S.S_G):
        out[i] = delta[i]
    return out


@given(
    theta=st.floats(-math.pi, math.pi),
    speed=st.floats(-2.0, 3.0),
    yaw=st.floats(-1.5, 1.5),
    ax=st.floats(-3.0, 3.0),
    v_a=st.floats(-2.0, 3.0),
)
@settings(max_examples=60, deadline=None)
def test_transition_matches_finite_differences(
    theta: float, speed: float, yaw: float, ax: float, v_a: float
) -> None:
    geometry = GEOMETRY
    d_left, d_right = (v * DT for v in rear_wheel_speeds(speed, yaw, geometry.track_m))
    inputs = {"d_left": d_left, "d_right": d_right, "track": geometry.track_m, "yaw": yaw, "ax": ax}
    base = Solutions(1.0, -2.0, theta, theta + 0.01, v_a, 0.5, 0.3)
    state = initial_state(geometry, ErrorModelParams())._replace(solutions=base)
    theta_mid = theta + 0.5 * (d_right - d_left) / geometry.track_m
    F, Q = _transition_and_noise(
        state,
        geometry,
        ErrorModelParams(),
        DT,
        d_left,
        d_right,
        geometry.track_m,
        theta_mid,
        yaw,
        ax,
        (1e-6, 1e-6),
    )
    h = 1e-6
    for j in range(S.SIZE):
        e = np.zeros(S.SIZE)
        e[j] = h
        col = (
            _perturbed_propagation(base, e, inputs, geometry)
            - _perturbed_propagation(base, -e, inputs, geometry)
        ) / (2 * h)
        np.testing.assert_allclose(
            F[:, j], col, rtol=1e-4, atol=1e-7, err_msg=f"column {STATE_NAMES[j]}"
        )
    assert kalman.is_symmetric_positive_definite(Q + np.eye(S.SIZE) * 1e-12)


# ------------------------------------------------------------------------ the filter


def test_noise_free_run_has_zero_error() -> None:
    frames, truth = generate(Motion())
    f = ErrorModelFilter(GEOMETRY, SYNTHETIC)
    worst = 0.0
    for frame, true in zip(frames, truth[1:], strict=True):
        out = f.step(frame)
        worst = max(worst, math.hypot(out.pose.x_m - true.x_m, out.pose.y_m - true.y_m))
        assert abs(wrap_angle(out.pose.theta_rad - true.theta_rad)) < 1e-3
    assert worst < 1e-3
    cal = f.calibration
    assert abs(cal.gyro_bias_rps) < 1e-5
    assert abs(cal.wheel_scale_left) < 1e-3 and abs(cal.wheel_scale_right) < 1e-3
    # nothing is flagged on clean data but the initial rest
    assert {e.cause for e in f.all_events()} == {"zero_velocity"}


def test_noise_free_run_without_lateral_aid_is_exact() -> None:
    frames, truth = generate(Motion())
    f = ErrorModelFilter(GEOMETRY, SYNTHETIC.model_copy(update={"lateral_aid": False}))
    for frame in frames:
        out = f.step(frame)
    end = truth[-1]
    assert math.hypot(out.pose.x_m - end.x_m, out.pose.y_m - end.y_m) < 1e-4


def _biased(frames: list[SensorFrame], gyro_bias: float, scale_r: float) -> list[SensorFrame]:
    return [
        replace(f, yaw_rate_rps=f.yaw_rate_rps + gyro_bias, d_right_m=f.d_right_m * (1 + scale_r))
        for f in frames
    ]


def test_estimates_gyro_bias_at_rest_and_wheel_scale_difference_in_motion() -> None:
    frames, truth = generate(Motion(drive_s=15.0))
    bias = math.radians(1.5)
    f = ErrorModelFilter(GEOMETRY, SYNTHETIC)
    odo = make_baselines(GEOMETRY)["odometry"]
    for frame in _biased(frames, bias, 0.004):
        out = f.step(frame)
        odo.step(frame)
    end = truth[-1]
    assert f.calibration.gyro_bias_rps == pytest.approx(bias, abs=math.radians(0.01))
    assert f.calibration.wheel_scale_right - f.calibration.wheel_scale_left == pytest.approx(
        0.004, abs=0.0012
    )
    err = math.hypot(out.pose.x_m - end.x_m, out.pose.y_m - end.y_m)
    odo_err = math.hypot(odo.pose.x_m - end.x_m, odo.pose.y_m - end.y_m)
    assert err < 0.1 * odo_err


def test_bump_is_detected_as_an_event_and_rejected() -> None:
    # the alarms are armed after alarm_arm_updates (10 s) of motion: the bump comes later
    frames, truth = generate(Motion(drive_s=14.0))
    bump_at = 1400  # 14 s: 11.5 s of motion
    frames = list(frames)
    for k in range(bump_at, bump_at + 5):  # 5 mm extra on the left wheel over 50 ms
        frames[k] = replace(frames[k], d_left_m=frames[k].d_left_m + 0.001)
    f = ErrorModelFilter(GEOMETRY, SYNTHETIC)
    rejected = []
    for frame in frames:
        out = f.step(frame)
        rejected += [s for s in out.statuses if s.rejected]
    slips = [e for e in f.all_events() if e.cause == "wheel_slip"]
    assert len(slips) == 1
    assert bump_at * DT_NS <= slips[0].start_ns <= (bump_at + 20) * DT_NS
    assert slips[0].component == "left_wheel" and slips[0].unit == "%"
    assert "left wheel ran" in slips[0].detail and "NIS" in slips[0].detail
    assert slips[0].end_ns is not None and slips[0].end_ns > slips[0].start_ns
    assert rejected and rejected[0].source == "odometry_gyro_heading"
    end = truth[-1]
    # the bump's heading jump does not survive into the estimate
    assert abs(wrap_angle(out.pose.theta_rad - end.theta_rad)) < 0.003
    assert abs(f.calibration.gyro_bias_rps) < math.radians(0.05)


def test_a_wheel_that_reads_less_is_named_not_the_other_one_ahead() -> None:
    # a crack: the right wheel reads 5 mm *less* over 50 ms. Eq. 11 alone cannot tell it
    # from the left wheel reading 5 mm more; the wheels' mean travel against the
    # accelerometer's, changed from the period before, can (it falls by 2.5 mm)
    frames, _truth = generate(Motion(drive_s=14.0))
    crack_at = 1400
    frames = list(frames)
    for k in range(crack_at, crack_at + 5):
        frames[k] = replace(frames[k], d_right_m=frames[k].d_right_m - 0.001)
    f = ErrorModelFilter(GEOMETRY, SYNTHETIC)
    for frame in frames:
        f.step(frame)
    slips = [e for e in f.all_events() if e.cause == "wheel_slip"]
    assert len(slips) == 1
    assert slips[0].component == "right_wheel", slips[0].detail
    assert "right wheel ran" in slips[0].detail and "behind" in slips[0].detail
    assert "the wheel that read less" in slips[0].detail


def test_invalid_wheels_are_bridged_and_reported() -> None:
    frames, truth = generate(Motion())
    frames = [
        replace(fr, wheels_valid=False, d_left_m=math.nan, d_right_m=math.nan)
        if 400 <= i < 450
        else fr
        for i, fr in enumerate(frames)
    ]
    f = ErrorModelFilter(GEOMETRY)
    for frame in frames:
        out = f.step(frame)
    causes = [e.cause for e in f.all_events()]
    assert "wheels_invalid" in causes
    assert all(math.isfinite(v) for v in (out.pose.x_m, out.pose.y_m, out.pose.theta_rad))
    end = truth[-1]
    assert math.hypot(out.pose.x_m - end.x_m, out.pose.y_m - end.y_m) < 0.05


@given(
    st.lists(
        st.tuples(
            st.floats(0.0, 0.03),
            st.floats(0.0, 0.03),
            st.floats(-2.0, 2.0),
            st.floats(-5.0, 5.0),
            st.floats(-5.0, 5.0),
            st.booleans(),
        ),
        min_size=5,
        max_size=60,
    )
)
@settings(max_examples=40, deadline=None)
def test_covariance_stays_symmetric_positive_definite(
    rows: list[tuple[float, float, float, float, float, bool]],
) -> None:
    params = ErrorModelParams(update_period_s=0.02)
    state = initial_state(GEOMETRY, params)
    for k, (dl, dr, w, ax, ay, still) in enumerate(rows, start=1):
        frame = SensorFrame(k * DT_NS, DT, 0.0 if still else dl, 0.0 if still else dr, w, ax, ay)
        state, out = step(state, frame, GEOMETRY, params)
        assert kalman.is_symmetric_positive_definite(state.P, tol=1e-8), k
        assert all(math.isfinite(v) for v in out.covariance_diagonal)


def test_stateful_wrapper_equals_pure_functions() -> None:
    frames, _ = generate(Motion(drive_s=2.0))
    frames = _biased(frames, 0.01, 0.003)
    params = ErrorModelParams()
    wrapper = ErrorModelFilter(GEOMETRY, params)
    state = initial_state(GEOMETRY, params)
    for frame in frames:
        out_w = wrapper.step(frame)
        state, out_p = step(state, frame, GEOMETRY, params)
        assert out_w.pose == out_p.pose
        assert out_w.statuses == out_p.statuses
        np.testing.assert_array_equal(wrapper.state.P, state.P)
    assert wrapper.calibration == state.calibration


def test_filter_rejects_bad_dt_with_a_named_error() -> None:
    f = ErrorModelFilter(GEOMETRY)
    with pytest.raises(InvalidInputError, match="dt_s"):
        f.step(SensorFrame(1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(InvalidInputError, match="track_m"):
        VehicleGeometry(0.26, -0.1, 0.26)


def test_output_record_serialises() -> None:
    frames, _ = generate(Motion(drive_s=0.5))
    f = ErrorModelFilter(GEOMETRY, start=Pose2D(0, 1.0, 2.0, 0.5))
    for frame in frames:
        out = f.step(frame)
    d = out.to_dict()
    assert set(d["errors"]) == set(out.error_names)
    assert len(d["covariance_diagonal"]) == S.SIZE
    assert out.pose.x_m != 1.0
    assert Calibration() == Calibration()


# ------------------------------------------------------------------- change detection


def test_cusum_detects_a_sustained_shift_but_not_noise() -> None:
    rng = np.random.default_rng(1)
    state = CusumState()
    alarms = 0
    for r in rng.normal(size=2000):
        state, alarm = cusum_step(state, float(r), 0.5, 12.0)
        alarms += alarm
    assert alarms == 0
    state = CusumState()
    steps_to_alarm = None
    for k in range(100):
        state, alarm = cusum_step(state, 1.5, 0.5, 12.0)
        if alarm:
            steps_to_alarm = k + 1
            break
    assert steps_to_alarm is not None and steps_to_alarm <= 14


def test_open_events_open_once_and_close_with_end_time() -> None:
    ev = OpenEvents()
    ev, first = ev.open("wheel_slip", "aid", 10, "x")
    ev, again = ev.open("wheel_slip", "aid", 20, "y")
    assert first is not None and again is None
    ev, closed = ev.close("wheel_slip", 30)
    assert closed is not None and (closed.start_ns, closed.end_ns) == (10, 30)
    assert ev.get("wheel_slip") is None
    assert closed.to_dict()["cause"] == "wheel_slip"


# ------------------------------------------------------------------------- baselines


def test_baselines_on_noise_free_data() -> None:
    frames, truth = generate(Motion())
    estimators = make_baselines(GEOMETRY)
    assert tuple(estimators) == BASELINE_NAMES
    for frame in frames:
        for est in estimators.values():
            est.step(frame)
    end = truth[-1]
    for name in ("odometry", "odometry_gyro", "gyrodometry"):
        p = estimators[name].step(
            replace(
                frames[-1],
                d_left_m=0.0,
                d_right_m=0.0,
                yaw_rate_rps=0.0,
                t_ns=frames[-1].t_ns + DT_NS,
            )
        )
        assert math.hypot(p.x_m - end.x_m, p.y_m - end.y_m) < 1e-3, name
    acc = estimators["accelerometer_only"].step(frames[-1])
    assert math.isfinite(acc.x_m)


def test_gyrodometry_takes_the_gyro_only_while_rates_disagree() -> None:
    frames, truth = generate(Motion())
    bumped = list(frames)
    for k in range(500, 505):
        bumped[k] = replace(bumped[k], d_left_m=bumped[k].d_left_m + 0.002)
    g = Gyrodometry(GEOMETRY)
    o = make_baselines(GEOMETRY)["odometry"]
    for frame in bumped:
        g.step(frame)
        o.step(frame)
    end = truth[-1]
    assert abs(wrap_angle(g.pose.theta_rad - end.theta_rad)) < 0.25 * abs(
        wrap_angle(o.pose.theta_rad - end.theta_rad)
    )


def test_kinematics_helpers() -> None:
    w = ackermann_yaw_rate(1.0, math.radians(10.0), 0.26)
    left, right = rear_wheel_speeds(1.0, w, 0.17)
    assert right > left and (right - left) / 0.17 == pytest.approx(w)
    x, y, th = odometry_step(0.0, 0.0, 0.0, 0.0, 0.0, 0.17)
    assert (x, y, th) == (0.0, 0.0, 0.0)
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)


def test_rest_bias_ignores_invalid_wheels_and_freezes_at_first_motion() -> None:
    from fusion.baselines import OdometryGyro

    moving = SensorFrame(DT_NS, DT, 0.01, 0.01, 0.02, 0.0, 0.0)
    stale = replace(moving, t_ns=2 * DT_NS, wheels_valid=False, d_left_m=0.0, d_right_m=0.0)
    est = OdometryGyro(GEOMETRY)
    est.step(moving)  # a start in motion: no rest, no bias
    est.step(stale)  # a stale wheel sample is not "standing still"
    est.step(replace(moving, t_ns=3 * DT_NS, d_left_m=0.0, d_right_m=0.0, yaw_rate_rps=0.5))
    assert est.bias.value == 0.0
