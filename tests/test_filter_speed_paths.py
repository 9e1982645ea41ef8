"""The cheap paths of the filter core and the error-model step give the textbook results.

kalman.update takes shortcuts for speed (a scalar aid without 1 x 1 matrices, products by
ndarray.dot, consider rows zeroed in place); error_model.step caches what
depends only on the settings and dt (constant Q, zero-velocity H and R, Eq. 12's R).
These tests hold each shortcut against a plain implementation, and the caches against
changed settings and tick lengths. (No timings here: those are in bench.step_cost.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from synthetic_motion import DT, DT_NS, GEOMETRY, Motion, generate

from fusion import error_model, kalman
from fusion.error_model import ErrorModelFilter, ErrorModelParams, effective_densities
from fusion.errors import NumericalError
from fusion.models import StateIndex as S
from fusion.types import SensorFrame


def _reference_update(
    x: np.ndarray,
    P: np.ndarray,
    z: np.ndarray,
    H: np.ndarray,
    R: np.ndarray,
    consider: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Joseph-form update written out with np.linalg (no shortcuts)."""
    nu = z - H @ x
    S_ = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S_)
    if consider is not None:
        K[consider, :] = 0.0
    A = np.eye(len(x)) - K @ H
    P1 = A @ P @ A.T + K @ R @ K.T
    return x + K @ nu, 0.5 * (P1 + P1.T), nu, S_, float(nu @ np.linalg.solve(S_, nu))


@pytest.mark.parametrize("m", [1, 2, 3, 4])
@pytest.mark.parametrize("with_consider", [False, True])
def test_update_equals_the_written_out_joseph_form(m: int, with_consider: bool) -> None:
    n = 8
    for seed in range(25):
        rng = np.random.default_rng(seed)
        A = rng.normal(size=(n, n))
        P = A @ A.T + 0.5 * np.eye(n)
        x = rng.normal(size=n)
        H = rng.normal(size=(m, n))
        B = rng.normal(size=(m, m))
        R = B @ B.T + 0.1 * np.eye(m)
        z = rng.normal(size=m)
        consider = rng.random(n) < 0.3 if with_consider else None
        x1, P1, st = kalman.update(x, P, z, H, R, consider=consider)
        rx, rP, nu, S_, nis = _reference_update(x, P, z, H, R, consider)
        np.testing.assert_allclose(x1, rx, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(P1, rP, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(P1, P1.T)  # exactly symmetric
        assert st.nis == pytest.approx(nis, rel=1e-10)
        np.testing.assert_allclose(st.innovation, nu, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(st.innovation_variance, np.diag(S_), rtol=1e-12)
        assert st.observation == tuple(z.tolist())
        if consider is not None:  # consider states are never corrected
            np.testing.assert_array_equal(x1[consider], x[consider])
            block = np.ix_(consider, consider)
            np.testing.assert_allclose(P1[block], P[block], rtol=1e-12, atol=1e-15)


def test_update_does_not_write_into_its_inputs() -> None:
    rng = np.random.default_rng(3)
    for m in (1, 2, 4):
        P = np.eye(6) + 0.1 * np.ones((6, 6))
        x, z = rng.normal(size=6), rng.normal(size=m)
        H, R = rng.normal(size=(m, 6)), np.eye(m)
        consider = np.zeros(6, dtype=bool)
        consider[2] = True
        arrays = (x, P, z, H, R, consider)
        copies = [a.copy() for a in arrays]
        for a in arrays:
            a.flags.writeable = False  # a write would raise
        kalman.update(x, P, z, H, R, consider=consider, gate_probability=0.999)
        for a, c in zip(arrays, copies, strict=True):
            np.testing.assert_array_equal(a, c)


@pytest.mark.parametrize("m", [3, 4])
def test_update_names_an_innovation_covariance_that_is_not_positive_definite(m: int) -> None:
    n = 5
    x, P = np.zeros(n), np.eye(n) * 1e-3
    H = np.zeros((m, n))
    H[range(m), range(m)] = 1.0
    R = -np.eye(m)  # S = H P H^T + R is negative definite
    with pytest.raises(NumericalError, match=r"zero_velocity.*not positive definite"):
        kalman.update(x, P, np.zeros(m), H, R, source="zero_velocity")
    P_nan = P.copy()
    P_nan[0, 0] = math.nan
    with pytest.raises(NumericalError, match="zero_velocity"):
        kalman.update(x, P_nan, np.zeros(m), H, np.eye(m), source="zero_velocity")


def test_scalar_update_names_a_variance_that_is_not_positive() -> None:
    H = np.array([[1.0, 0.0]])
    with pytest.raises(NumericalError, match=r"heading.*not > 0"):
        kalman.update(
            np.zeros(2), np.zeros((2, 2)), np.zeros(1), H, np.zeros((1, 1)), source="heading"
        )


def test_cached_zero_velocity_rows_are_the_documented_h_and_r() -> None:
    params = ErrorModelParams()
    consts = error_model._tick_constants(params, DT)
    period_s = consts.period_ticks * DT
    gyro_density, accel_density = effective_densities(params, DT)
    r_gyro = gyro_density**2 / period_s + 1e-10
    r_accel = accel_density**2 / period_s + 1e-8
    expected = {
        (True, True): ((S.V_A, S.B_G, S.B_AX, S.B_AY), [1e-6, r_gyro, r_accel, r_accel]),
        (True, False): ((S.V_A, S.B_G), [1e-6, r_gyro]),
        (False, True): ((S.V_A, S.B_AX, S.B_AY), [1e-6, r_accel, r_accel]),
        (False, False): ((S.V_A,), [1e-6]),
    }
    for key, (states, r_diag) in expected.items():
        rows = consts.zero_velocity[key]
        assert rows.states == states
        np.testing.assert_array_equal(rows.H, np.eye(S.SIZE)[list(states)])
        np.testing.assert_array_equal(rows.R, np.diag(r_diag))
        assert not rows.H.flags.writeable and not rows.R.flags.writeable
    assert not consts.noise.flags.writeable and not consts.eq12_R.flags.writeable


def test_tick_constants_follow_the_settings_object_and_the_tick_length() -> None:
    fast = ErrorModelParams(update_period_s=0.05)
    slow = ErrorModelParams(update_period_s=0.2, consider_gyro_scale=False)
    for _ in range(2):  # alternating: the one-entry shortcut must not serve the other
        assert error_model._tick_constants(fast, DT).period_ticks == 5
        assert error_model._tick_constants(slow, DT).period_ticks == 20
        assert error_model._tick_constants(slow, DT).consider is None
        assert error_model._tick_constants(fast, DT).consider is not None
        assert error_model._tick_constants(fast, 3 * DT).period_ticks == 2  # round(1.67)
        # an equal but distinct settings object gets its own (equal) constants
        again = ErrorModelParams(update_period_s=0.05)
        assert error_model._tick_constants(again, DT).params is again


def test_update_periods_are_kept_when_the_tick_length_changes_at_rest() -> None:
    """A tick length change inside a period (a late tick) makes the period's tick count
    differ from the cached one: the zero-velocity R is then computed for that period."""
    params = ErrorModelParams()
    f = ErrorModelFilter(GEOMETRY, params)
    t_ns = 0
    zero_velocity = []
    for k in range(200):
        dt_ns = DT_NS if k % 37 else 3 * DT_NS  # every 37th tick is three ticks long
        t_ns += dt_ns
        out = f.step(SensorFrame(t_ns, dt_ns / 1e9, 0.0, 0.0, 0.001, 0.02, -0.01))
        zero_velocity += [s for s in out.statuses if s.source == "zero_velocity"]
    assert len(zero_velocity) > 15
    assert all(s.fused and math.isfinite(s.nis) for s in zero_velocity)
    assert f.calibration.gyro_bias_rps == pytest.approx(0.001, rel=0.05)
    assert kalman.is_symmetric_positive_definite(f.state.P)


def test_deweighted_heading_status_keeps_the_gate_verdict() -> None:
    """The de-weighted Eq. 11 record is rebuilt field by field: it keeps every field of
    the gated update and says rejected, fused and de-weighted."""
    frames, _truth = generate(Motion(rest_s=1.0, drive_s=3.0))
    f = ErrorModelFilter(GEOMETRY, ErrorModelParams(gyro_delay_s=0.005, accel_delay_s=0.005))
    bumped = None
    for k, frame in enumerate(frames):
        if k == 250:  # a 2 cm jump of the right wheel: the gate must refuse it
            frame = SensorFrame(
                frame.t_ns,
                frame.dt_s,
                frame.d_left_m,
                frame.d_right_m + 0.02,
                frame.yaw_rate_rps,
                frame.accel_x_mps2,
                frame.accel_y_mps2,
            )
        out = f.step(frame)
        for st in out.statuses:
            if st.source == "odometry_gyro_heading" and st.rejected and bumped is None:
                bumped = st
    assert bumped is not None
    assert bumped.fused and bumped.deweighted and bumped.test_ratio > 1.0
    assert len(bumped.innovation) == len(bumped.observation) == 1
    assert bumped.nis == pytest.approx(bumped.innovation[0] ** 2 / bumped.innovation_variance[0])
