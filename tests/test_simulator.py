"""Tests of the virtual robot (hal/virtual): reproducibility, streaming == batch, the
physics (Ackermann truth, lever-arm specific force, analog filters), counters, ADC and
scenario loading."""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from fusion.kinematics import odometry_step
from hal.errors import ConfigError
from hal.virtual.params import AdcParams, EncoderParams, SimulatorParams
from hal.virtual.scenario import (
    Scenario,
    Segment,
    SensorOptions,
    Stop,
    default_scenarios_path,
    load_scenarios,
    paper_scenarios,
)
from hal.virtual.simulator import (
    SimulationRun,
    TruthArrays,
    VirtualRobot,
    butterworth_sos,
    frames_from_run,
    simulate,
    unwrap_count_delta,
)

PAPER = paper_scenarios()
PHI10_V15 = PAPER["paper_phi10_v1.5"]
SHORT = Scenario(name="short", rest_s=0.5, drive_s=2.5, speed_mps=1.5, steering_deg=10.0)

RAW = ("index", "t_ns", "counts_left", "counts_right", "gyro_code", "accel_x_code", "accel_y_code")


def assert_runs_identical(a: SimulationRun, b: SimulationRun) -> None:
    for name in RAW:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for f in fields(TruthArrays):
        np.testing.assert_array_equal(
            getattr(a.truth, f.name), getattr(b.truth, f.name), err_msg=f.name
        )
    assert a.events == b.events


def odometry_end(
    run: SimulationRun, params: SimulatorParams, scenario: Scenario
) -> tuple[float, float, float]:
    x, y, th = scenario.start_x_m, scenario.start_y_m, scenario.start_heading_rad
    for fr in frames_from_run(run, params):
        x, y, th = odometry_step(
            x, y, th, fr.d_left_m, fr.d_right_m, params.geometry.track_nominal_m
        )
    return x, y, th


# -- reproducibility -----------------------------------------------------------------


def test_same_seed_same_bits_and_different_seed_differs() -> None:
    params = SimulatorParams()
    a = simulate(params, PHI10_V15, 3)
    b = simulate(params, PHI10_V15, 3)
    assert_runs_identical(a, b)
    c = simulate(params, PHI10_V15, 4)
    assert not np.array_equal(a.gyro_code, c.gyro_code)
    assert not np.array_equal(a.counts_left, c.counts_left)


@pytest.mark.parametrize("block", [1, 7, 100, 1000])
def test_streaming_equals_batch_bit_for_bit(block: int) -> None:
    params = SimulatorParams()
    run = simulate(params, SHORT, 11)
    robot = VirtualRobot(params, SHORT, 11, block_samples=block)
    for k in range(len(run)):
        assert robot.sample() == run.reading(k), f"sample {k}"
    assert tuple(robot.events) == run.events


def test_streaming_equals_batch_with_events_spanning_blocks() -> None:
    # frequent bumps and bursts so that events straddle block boundaries
    base = SimulatorParams()
    params = base.model_copy(
        update={
            "bumps": base.bumps.model_copy(update={"rate_per_m": 3.0, "duration_max_s": 0.2}),
            "slip": base.slip.model_copy(update={"burst_rate_per_s": 5.0}),
        }
    )
    run = simulate(params, SHORT, 5)
    assert len(run.events) > 10
    assert {ev.cause for ev in run.events} == {"bump", "slip"}
    robot = VirtualRobot(params, SHORT, 5, block_samples=3)
    for k in range(len(run)):
        assert robot.sample() == run.reading(k)
    assert tuple(robot.events) == run.events


def test_events_so_far_only() -> None:
    base = SimulatorParams()
    params = base.model_copy(update={"bumps": base.bumps.model_copy(update={"rate_per_m": 3.0})})
    robot = VirtualRobot(params, SHORT, 2)
    assert robot.events == []
    for _ in range(150):
        reading = robot.sample()
    assert all(ev.start_ns <= reading.t_ns for ev in robot.events)
    assert all(ev.end_ns > ev.start_ns for ev in robot.events)


def test_sample_times_and_indices() -> None:
    run = simulate(SimulatorParams(), SHORT, 0)
    assert len(run) == round(SHORT.duration_s / 0.01) + 1
    np.testing.assert_array_equal(run.index, np.arange(len(run)))
    np.testing.assert_array_equal(run.t_ns, np.arange(len(run)) * 10_000_000)


# -- ideal robot: odometry matches truth to quantisation level --------------------------


@pytest.mark.parametrize("name", list(PAPER))
def test_ideal_odometry_matches_truth(name: str) -> None:
    params = SimulatorParams.ideal()
    scenario = PAPER[name]
    run = simulate(params, scenario, 0)
    assert run.events == ()
    x, y, th = odometry_end(run, params, scenario)
    metres_per_count = params.nominal_counter_calibration().metres_per_count
    # the latched counts lag the true travel by < 1 count per wheel: a heading error of
    # < metres_per_count / W and a position error of about that times the path radius
    assert (
        abs(th - run.truth.theta_rad[-1]) < 2 * metres_per_count / params.geometry.track_nominal_m
    )
    err = math.hypot(x - run.truth.x_m[-1], y - run.truth.y_m[-1])
    assert err < 0.005
    # at rest the gyro and accelerometer read their zero codes exactly
    gyro_cal = params.nominal_gyro_calibration()
    assert gyro_cal.to_physical(int(run.gyro_code[0])) == pytest.approx(0.0, abs=gyro_cal.scale)


def test_ideal_gyro_reads_truth_to_an_adc_step() -> None:
    params = SimulatorParams.ideal()
    run = simulate(params, PHI10_V15, 0)
    cal = params.nominal_gyro_calibration()
    steady = slice(400, len(run))  # after the ramp and the filter transient
    rate = run.gyro_code[steady] * cal.scale + cal.offset
    np.testing.assert_allclose(rate, run.truth.yaw_rate_rps[steady], atol=cal.scale)


# -- truth physics --------------------------------------------------------------------


def test_truth_yaw_rate_is_ackermann_in_steady_state() -> None:
    params = SimulatorParams()
    run = simulate(params, PHI10_V15, 0)
    L = params.geometry.wheelbase_m
    expected = 1.5 * math.tan(math.radians(10.0)) / L
    steady = slice(300, len(run))
    np.testing.assert_allclose(run.truth.yaw_rate_rps[steady], expected, rtol=1e-12)
    np.testing.assert_allclose(run.truth.speed_mps[steady], 1.5, rtol=1e-12)
    # heading integrates the yaw rate; the path is a circle of radius L / tan(phi)
    dtheta = np.diff(run.truth.theta_rad[steady])
    np.testing.assert_allclose(dtheta, expected * 0.01, rtol=1e-9)
    xs, ys = run.truth.x_m[steady], run.truth.y_m[steady]
    radius = L / math.tan(math.radians(10.0))
    cx = xs - radius * np.sin(run.truth.theta_rad[steady])
    cy = ys + radius * np.cos(run.truth.theta_rad[steady])
    assert np.ptp(cx) < 1e-6 and np.ptp(cy) < 1e-6  # float round-off over 900 steps


def test_at_rest_before_the_drive() -> None:
    run = simulate(SimulatorParams(), PHI10_V15, 0)
    rest = slice(0, 200)
    assert np.all(run.truth.speed_mps[rest] == 0.0)
    assert np.all(run.truth.x_m[rest] == 0.0) and np.all(run.truth.y_m[rest] == 0.0)
    assert np.ptp(run.counts_left[rest]) == 0 and np.ptp(run.counts_right[rest]) == 0


def test_accelerometer_sees_lever_arm_centripetal_term() -> None:
    params = SimulatorParams.ideal()
    run = simulate(params, PHI10_V15, 0)
    cal_x = params.nominal_accel_x_calibration()
    cal_y = params.nominal_accel_y_calibration()
    steady = slice(400, len(run))
    ax = run.accel_x_code[steady] * cal_x.scale + cal_x.offset
    ay = run.accel_y_code[steady] * cal_y.scale + cal_y.offset
    omega = run.truth.yaw_rate_rps[steady]
    lever = params.geometry.accel_lever_arm_m
    np.testing.assert_allclose(ax, -lever * omega**2, atol=cal_x.scale)
    np.testing.assert_allclose(ay, 1.5 * omega, atol=cal_y.scale)
    assert np.mean(ax) < -0.2  # -L omega^2 = -0.27 m/s^2, clearly not zero


def test_accelerometer_sees_the_speed_ramp() -> None:
    params = SimulatorParams.ideal()
    scenario = Scenario(name="straight", rest_s=1.0, drive_s=3.0, speed_mps=1.5, ramp_s=0.5)
    run = simulate(params, scenario, 0)
    cal_x = params.nominal_accel_x_calibration()
    ax = run.accel_x_code * cal_x.scale + cal_x.offset
    # 3 m/s^2 during the ramp (1.0-1.5 s), filtered by the 30 Hz Butterworth
    assert np.median(ax[110:145]) == pytest.approx(3.0, abs=2 * cal_x.scale)
    assert np.median(ax[200:]) == pytest.approx(0.0, abs=cal_x.scale)


def test_stop_after_end_then_rest_forever() -> None:
    params = SimulatorParams()
    scenario = Scenario(name="s", rest_s=0.2, drive_s=1.0, speed_mps=1.0, ramp_s=0.3)
    run = simulate(params, scenario, 0, duration_s=5.0)
    at_end = round(scenario.duration_s / 0.01)
    assert run.truth.speed_mps[at_end] == pytest.approx(1.0)
    assert np.all(run.truth.speed_mps[at_end + 31 :] == 0.0)
    assert np.ptp(run.counts_left[at_end + 40 :]) == 0


def test_loop_repeats_the_programme() -> None:
    params = SimulatorParams()
    scenario = Scenario(
        name="l", rest_s=0.5, drive_s=1.0, speed_mps=1.0, ramp_s=0.3, after_end="loop"
    )
    run = simulate(params, scenario, 0, duration_s=6.0)
    period = round((scenario.duration_s + scenario.ramp_s) / 0.01)
    np.testing.assert_allclose(
        run.truth.speed_mps[period : 2 * period], run.truth.speed_mps[:period], atol=1e-12
    )


# -- analog filters ---------------------------------------------------------------------


@pytest.mark.parametrize("order", [2, 4])
def test_butterworth_is_minus_3db_at_30hz(order: int) -> None:
    sos = butterworth_sos(order, 30.0, 1000.0)
    freqs = np.array([1.0, 30.0, 100.0])
    _, h = signal.sosfreqz(sos, worN=freqs, fs=1000.0)
    db = 20.0 * np.log10(np.abs(h))
    assert db[0] == pytest.approx(0.0, abs=0.01)
    assert db[1] == pytest.approx(-3.0103, abs=0.01)
    # analog Butterworth: -10 log10(1 + (100/30)^(2n)) at 100 Hz; the bilinear map
    # compresses frequency, so the discrete one attenuates a little more (< 1.5 dB)
    analog = -10.0 * math.log10(1.0 + (100.0 / 30.0) ** (2 * order))
    assert analog - 1.5 < db[2] <= analog + 0.01


def test_butterworth_rejects_cutoff_above_nyquist() -> None:
    with pytest.raises(ConfigError, match="cutoff"):
        butterworth_sos(2, 600.0, 1000.0)


def test_noise_is_filtered_to_the_anti_alias_bandwidth() -> None:
    # white noise of density N (IEEE Std 1293: velocity random walk N^2 t, i.e. a two-sided
    # spectrum N^2 over -B..B) through a low pass of equivalent noise bandwidth B has an
    # rms of N sqrt(2 B): the default 200 ug/sqrt(Hz) through the 30 Hz 4th-order
    # Butterworth gives ~1.6 mg. (Until the noise-convention fix the simulator drew
    # N sqrt(f / 2) per draw, half that variance, and this test expected N sqrt(B).)
    base = SimulatorParams.ideal()
    params = base.model_copy(
        update={
            "accel": base.accel.model_copy(update={"noise_density_g_per_sqrt_hz": 2000e-6}),
            "accel_x_amplifier": base.accel_x_amplifier.model_copy(update={"gain": 8.0}),
        }
    )
    scenario = Scenario(name="rest", rest_s=20.0, drive_s=0.0)
    run = simulate(params, scenario, 1)
    cal = params.nominal_accel_x_calibration()
    ax = (run.accel_x_code * cal.scale + cal.offset) / params.gravity_mps2
    # equivalent noise bandwidth of an n-th order Butterworth: fc * (pi / 2n) / sin(pi / 2n)
    enbw = 30.0 * (math.pi / 8.0) / math.sin(math.pi / 8.0)
    expected = 2000e-6 * math.sqrt(2.0 * enbw)
    assert np.std(ax) == pytest.approx(expected, rel=0.15)


# -- counters and ADC --------------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(bits=st.integers(min_value=10, max_value=24), initial=st.integers(min_value=0))
def test_counter_wraps_at_any_width(bits: int, initial: int) -> None:
    base = SimulatorParams.ideal()
    initial %= 1 << bits
    params = base.model_copy(
        update={
            "encoder": base.encoder.model_copy(
                update={"counter_bits": bits, "initial_count": initial}
            )
        }
    )
    scenario = Scenario(name="w", rest_s=0.1, drive_s=2.0, speed_mps=1.5, steering_deg=5.0)
    run = simulate(params, scenario, 0)
    for counts in (run.counts_left, run.counts_right):
        assert counts.min() >= 0 and counts.max() < 1 << bits
    # unwrapped deltas reconstruct the travel of a 64-bit counter
    ref = simulate(
        base.model_copy(update={"encoder": base.encoder.model_copy(update={"counter_bits": 62})}),
        scenario,
        0,
    )
    delta = unwrap_count_delta(run.counts_left[1:], run.counts_left[:-1], bits)
    np.testing.assert_array_equal(delta, np.diff(ref.counts_left))
    if bits <= 12:  # ~1 count per 0.1 mm: 10-12 bit counters wrap within the run
        assert np.any(np.diff(run.counts_left) < 0)


def test_count_scale_matches_nominal_calibration_with_true_radius() -> None:
    params = SimulatorParams()
    enc: EncoderParams = params.encoder
    assert enc.counts_per_wheel_rev == 500 * 1.0 * 4
    cal = params.nominal_counter_calibration()
    assert cal.metres_per_count == pytest.approx(2 * math.pi * 0.033 / 2000)


def test_adc_clips_at_both_rails() -> None:
    base = SimulatorParams.ideal()
    # a huge gain drives the pin past the rails in the turn
    params = base.model_copy(
        update={"gyro_amplifier": base.gyro_amplifier.model_copy(update={"gain": 60.0})}
    )
    left = simulate(params, PHI10_V15, 0)
    assert left.gyro_code.max() == 1023
    right = simulate(params, PHI10_V15.model_copy(update={"steering_deg": -10.0}), 0)
    assert right.gyro_code.min() == 0
    assert left.gyro_code.min() >= 0 and right.gyro_code.max() <= 1023


def test_adc_code_at_nominal_zero_is_mid_scale() -> None:
    run = simulate(SimulatorParams.ideal(), SHORT, 0)
    assert run.gyro_code[0] == 512
    assert run.accel_x_code[0] == 512 and run.accel_y_code[0] == 512
    assert AdcParams().full_scale_code == 1023


# -- nominal calibrations and frames ----------------------------------------------------


def test_nominal_calibrations_use_the_nominal_zero() -> None:
    params = SimulatorParams()
    gyro = params.nominal_gyro_calibration()
    assert gyro.to_physical(512) == pytest.approx(0.0)
    assert gyro.unit == "rad/s"
    # one code = 5 V / 1024 / (1.4 x 22.2 mV/(deg/s)) = 0.157 deg/s
    assert math.degrees(gyro.scale) == pytest.approx(5.0 / 1024 / (1.4 * 0.0222))
    ax = params.nominal_accel_x_calibration()
    assert ax.to_physical(512) == pytest.approx(0.0)
    assert ax.scale == pytest.approx(5.0 / 1024 / (4.0 * 0.312) * 9.80665)
    geo = params.nominal_geometry()
    assert geo.track_m == params.geometry.track_nominal_m
    assert geo.accel_lever_arm_m == geo.wheelbase_m


def test_frames_from_run() -> None:
    params = SimulatorParams()
    run = simulate(params, SHORT, 0)
    frames = frames_from_run(run, params)
    assert len(frames) == len(run) - 1
    assert frames[0].t_ns == 10_000_000
    assert all(f.dt_s == 0.01 for f in frames)
    for f in frames:
        f.check()
    mpc = params.nominal_counter_calibration().metres_per_count
    assert frames[-1].d_left_m == pytest.approx(
        int(unwrap_count_delta(run.counts_left[-1], run.counts_left[-2], 16)) * mpc
    )


# -- scenarios -------------------------------------------------------------------------


def test_paper_scenarios() -> None:
    assert list(PAPER) == ["paper_phi5_v1.0", "paper_phi10_v1.0", "paper_phi10_v1.5"]
    for name, (phi, v) in zip(PAPER, [(5.0, 1.0), (10.0, 1.0), (10.0, 1.5)], strict=True):
        sc = PAPER[name]
        assert (sc.steering_deg, sc.speed_mps, sc.rest_s, sc.drive_s) == (phi, v, 2.0, 10.0)
        assert (sc.start_x_m, sc.start_y_m) == (0.0, 0.0)
        assert sc.duration_s == 12.0


def test_scenario_toml_bad_field_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[[scenario]]\nname = "x"\nspeed_mps = 1.0\nsteerin_deg = 5.0\n')
    with pytest.raises(ConfigError, match=r"bad\.toml.*scenario\[0\] \('x'\).*steerin_deg"):
        load_scenarios(path)
    path.write_text('[[scenario]]\nname = "y"\nspeed_mps = "fast"\n')
    with pytest.raises(ConfigError, match=r"scenario\[0\] \('y'\)\.speed_mps"):
        load_scenarios(path)
    path.write_text('[[scenario]]\nname = "z"\ndrive_s = 0.1\nramp_s = 0.5\n')
    with pytest.raises(ConfigError, match="shorter than ramp_s"):
        load_scenarios(path)
    path.write_text("[[scenario]\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenarios(path)
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenarios(tmp_path / "missing.toml")


def test_scenario_toml_loads_extra_scenarios(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(
        '[[scenario]]\nname = "weave"\nspeed_mps = 1.0\nsteering_deg = 5.0\n'
        "segments = [{duration_s = 2.0, speed_mps = 0.5, steering_deg = -5.0}]\n"
        'after_end = "loop"\n'
    )
    sc = load_scenarios(path)["weave"]
    assert sc.duration_s == pytest.approx(14.0)
    run = simulate(SimulatorParams(), sc, 0)
    assert run.truth.speed_mps[-1] == pytest.approx(0.5)


def test_params_are_frozen_and_strict() -> None:
    params = SimulatorParams()
    with pytest.raises(Exception, match="frozen"):
        params.adc = AdcParams(bits=12)  # type: ignore[misc]
    with pytest.raises(Exception, match="extra"):
        SimulatorParams.model_validate({"adc": {"bits": 10, "vref": 5.0}})


# -- events, streams and truth biases ---------------------------------------------------


def _with(params: SimulatorParams, **subs: dict[str, object]) -> SimulatorParams:
    return params.model_copy(
        update={name: getattr(params, name).model_copy(update=upd) for name, upd in subs.items()}
    )


def test_a_bump_changes_only_its_wheel_from_its_start() -> None:
    ideal = SimulatorParams.ideal()
    bumpy = _with(
        ideal,
        bumps={"rate_per_m": 0.3, "extra_travel_min_m": 0.002, "extra_travel_max_m": 0.003},
    )
    scenario = Scenario(name="b", rest_s=0.5, drive_s=6.0, speed_mps=1.0, steering_deg=5.0)
    clean = simulate(ideal, scenario, 9)
    run = simulate(bumpy, scenario, 9)
    assert run.events and all(ev.cause == "bump" for ev in run.events)
    first = run.events[0]
    before = run.t_ns <= first.start_ns
    for side in ("left", "right"):
        counts = getattr(run, f"counts_{side}")
        ref = getattr(clean, f"counts_{side}")
        np.testing.assert_array_equal(counts[before], ref[before])
    # the first bump's wheel differs by ~its extra travel once the bump is over
    side = first.wheel
    other = "right" if side == "left" else "left"
    k_after = int(np.searchsorted(run.t_ns, first.end_ns)) + 1
    mpc = ideal.nominal_counter_calibration().metres_per_count
    diff = unwrap_count_delta(
        getattr(run, f"counts_{side}")[k_after], getattr(clean, f"counts_{side}")[k_after], 16
    )
    assert float(diff) * mpc == pytest.approx(first.magnitude, abs=2 * mpc)
    later = [ev for ev in run.events[1:] if ev.wheel == other]
    if not later or later[0].start_ns > run.t_ns[k_after]:
        assert (
            getattr(run, f"counts_{other}")[k_after] == getattr(clean, f"counts_{other}")[k_after]
        )
    # the gyro and the truth do not see the wheels' events
    np.testing.assert_array_equal(run.gyro_code, clean.gyro_code)
    np.testing.assert_array_equal(run.truth.x_m, clean.truth.x_m)


def test_noise_sources_use_independent_streams() -> None:
    base = SimulatorParams()
    run = simulate(base, SHORT, 21)
    changed = simulate(
        _with(base, bumps={"rate_per_m": 1.0}, slip={"noise_sigma": 0.01}), SHORT, 21
    )
    np.testing.assert_array_equal(run.gyro_code, changed.gyro_code)
    np.testing.assert_array_equal(run.accel_x_code, changed.accel_x_code)
    np.testing.assert_array_equal(run.truth.gyro_bias_rps, changed.truth.gyro_bias_rps)
    assert not np.array_equal(run.counts_left, changed.counts_left)


def test_slip_bursts_grow_with_lateral_acceleration() -> None:
    params = _with(SimulatorParams(), slip={"burst_rate_per_s": 1.0})
    slow = Scenario(name="slow", rest_s=0.0, drive_s=20.0, speed_mps=1.0, steering_deg=5.0)
    fast = Scenario(name="fast", rest_s=0.0, drive_s=20.0, speed_mps=1.5, steering_deg=10.0)
    n_slow = sum(
        ev.cause == "slip" for seed in range(3) for ev in simulate(params, slow, seed).events
    )
    n_fast = sum(
        ev.cause == "slip" for seed in range(3) for ev in simulate(params, fast, seed).events
    )
    # rate ~ (a_y / 1.5)^2: 0.05 vs 1.04 per second per wheel
    assert n_fast > 10 * max(n_slow, 1)


def test_truth_biases_are_what_the_nominal_calibration_reads_at_rest() -> None:
    params = SimulatorParams()
    scenario = Scenario(name="rest", rest_s=5.0, drive_s=0.0)
    for seed in range(3):
        run = simulate(params, scenario, seed)
        gyro = params.nominal_gyro_calibration()
        rate = run.gyro_code * gyro.scale + gyro.offset
        assert np.mean(rate) == pytest.approx(
            np.mean(run.truth.gyro_bias_rps), abs=math.radians(0.05)
        )
        for axis, cal in (
            ("x", params.nominal_accel_x_calibration()),
            ("y", params.nominal_accel_y_calibration()),
        ):
            acc = getattr(run, f"accel_{axis}_code") * cal.scale + cal.offset
            bias = getattr(run.truth, f"accel_bias_{axis}_mps2")
            assert np.mean(acc) == pytest.approx(np.mean(bias), abs=0.01)
    # the per-run turn-on bias differs between runs
    b = {simulate(params, scenario, seed).truth.gyro_bias_rps[0] for seed in range(3)}
    assert len(b) == 3


def test_mounting_tilt_projects_gravity() -> None:
    params = _with(SimulatorParams.ideal(), accel={"mount_pitch_rad": math.radians(2.0)})
    run = simulate(params, Scenario(name="rest", rest_s=1.0, drive_s=0.0), 0)
    cal = params.nominal_accel_x_calibration()
    expected = params.gravity_mps2 * math.sin(math.radians(2.0))
    assert run.truth.accel_bias_x_mps2[0] == pytest.approx(expected)
    assert run.accel_x_code[-1] * cal.scale + cal.offset == pytest.approx(expected, abs=cal.scale)


# -- parameter validation and serialisation -----------------------------------------------


def test_params_round_trip_through_json() -> None:
    params = SimulatorParams()
    assert SimulatorParams.model_validate_json(params.model_dump_json()) == params
    assert SimulatorParams.ideal() != params


def test_params_reject_inconsistent_values() -> None:
    with pytest.raises(ValueError, match="not a multiple"):
        SimulatorParams.model_validate(
            {"timing": {"sample_period_ns": 10_000_000, "substeps_per_sample": 3}}
        )
    with pytest.raises(ValueError, match="does not fit"):
        EncoderParams(counter_bits=8, initial_count=256)
    with pytest.raises(ValueError, match="burst_slip_min"):
        SimulatorParams.model_validate({"slip": {"burst_slip_min": 0.5, "burst_slip_max": 0.1}})
    with pytest.raises(ConfigError, match="seed"):
        simulate(SimulatorParams(), SHORT, -1)


def test_every_shipped_scenario_runs() -> None:
    scenarios = load_scenarios(default_scenarios_path())
    assert set(PAPER) <= set(scenarios)
    params = SimulatorParams()
    for scenario in scenarios.values():
        run = simulate(params, scenario, 0, duration_s=min(scenario.duration_s, 8.0))
        assert np.all(np.isfinite(run.truth.x_m))
        assert run.gyro_code.min() > 0 and run.gyro_code.max() < 1023


# -- rest behaviour: stops, count dither at rest, a known gyro bias -----------------------

SHIPPED = load_scenarios(default_scenarios_path())
STOPS = Scenario(
    name="stops",
    rest_s=1.0,
    drive_s=2.0,
    speed_mps=1.0,
    steering_deg=5.0,
    segments=(Stop(stop_s=2.0), Segment(duration_s=2.0, speed_mps=1.2, steering_deg=-8.0)),
    final_rest_s=1.5,
)
DT_NS = 10_000_000


def _still_samples(run: SimulationRun, scenario: Scenario) -> list[np.ndarray]:
    """Per still interval of the scenario, the indices of the samples that close a 10 ms
    interval lying inside it (the wheel cannot have turned during those samples)."""
    out = []
    for begin, end in scenario.still_intervals():
        k = np.arange(len(run))
        t = k * DT_NS
        out.append(k[(t - DT_NS >= round(begin * 1e9)) & (t <= round(end * 1e9))])
    return out


def test_stop_segments_hold_the_truth_still() -> None:
    scenario = SHIPPED["stops_dither"]
    stops = scenario.still_intervals()
    # the initial rest, then three stops of 1.5, 3 and 5 s standing still after the ramp
    assert stops[0] == (0.0, 2.0)
    assert [end - begin for begin, end in stops[1:]] == pytest.approx([1.5, 3.0, 5.0])
    run = simulate(SimulatorParams(), scenario, 4)
    truth = run.truth
    for (begin, end), k in zip(stops, _still_samples(run, scenario), strict=True):
        assert len(k) >= round((end - begin) / 0.01)
        for name in ("x_m", "y_m", "theta_rad"):
            values = getattr(truth, name)[k]
            assert np.all(values == values[0]), (begin, name)
        assert np.all(truth.speed_mps[k] == 0.0)
        assert np.all(truth.yaw_rate_rps[k] == 0.0)
        # it moved into the stop and moves out of it (no stop is just a slow part)
        if begin > 0.0:
            assert truth.speed_mps[k[0] - 30] > 0.2
        if end < scenario.duration_s:
            assert truth.speed_mps[k[-1] + 30] > 0.2
    # the stops' length is the ramp plus stop_s; a stop keeps the wheel angle
    assert STOPS.duration_s == pytest.approx(1.0 + 2.0 + 2.5 + 2.0 + 1.5)
    assert STOPS.still_intervals() == [(0.0, 1.0), (3.5, 5.5), (8.0, 9.0)]
    phi = STOPS.profile().steering(np.array([4.0, 5.0]))
    np.testing.assert_allclose(phi, math.radians(5.0))


def test_dither_toggles_the_count_at_rest_by_one_and_never_moves_the_truth() -> None:
    clean_params = SimulatorParams()
    dither_params = _with(clean_params, encoder={"rest_dither_rate_hz": 10.0})
    for scenario in (
        STOPS,
        SHIPPED["stops_dither"].model_copy(update={"sensors": SensorOptions()}),
    ):
        clean = simulate(clean_params, scenario, 8)
        run = simulate(dither_params, scenario, 8)
        # the truth, the events and the other sensors do not see the dither
        for f in fields(TruthArrays):
            np.testing.assert_array_equal(getattr(run.truth, f.name), getattr(clean.truth, f.name))
        assert run.events == clean.events
        for name in ("gyro_code", "accel_x_code", "accel_y_code"):
            np.testing.assert_array_equal(getattr(run, name), getattr(clean, name))
        still = np.zeros(len(run), dtype=bool)
        for k in _still_samples(run, scenario):
            still[k] = True
        for wheel in ("left", "right"):
            counts = getattr(run, f"counts_{wheel}")
            offset = unwrap_count_delta(counts, getattr(clean, f"counts_{wheel}"), 16)
            assert set(np.unique(offset)) <= {0, 1}
            # while the wheels turn the count is the clean one
            moving = run.truth.speed_mps != 0.0
            moving[1:] |= run.truth.speed_mps[:-1] != 0.0
            assert np.all(offset[moving] == 0)
            assert np.all(offset[~still] == 0)
            for k in _still_samples(run, scenario):
                n = getattr(clean, f"counts_{wheel}")[k]
                assert np.all(n == n[0])  # the clean count stands still
                # n or n + 1, changing by exactly one count, and it does toggle
                assert set(np.unique(counts[k] - n[0])) == {0, 1}
                assert set(np.unique(np.abs(np.diff(counts[k])))) == {0, 1}


def test_dither_flip_rate_and_streaming() -> None:
    rest = Scenario(name="rest", rest_s=100.0, drive_s=0.0)
    for rate_hz in (10.0, 2000.0):
        params = _with(SimulatorParams.ideal(), encoder={"rest_dither_rate_hz": rate_hz})
        run = simulate(params, rest, 3)
        changed = np.diff(run.counts_left[1:]) != 0
        # P(a change between two samples) = (1 - exp(-2 rate dt)) / 2: 0.091 at 10 Hz,
        # 0.5 (a random reading) at 2 kHz; 9999 pairs, standard error <= 0.005
        expected = 0.5 * (1.0 - math.exp(-2.0 * rate_hz * 0.01))
        assert float(np.mean(changed)) == pytest.approx(expected, abs=0.02)
        assert not np.array_equal(run.counts_left, run.counts_right)  # independent wheels
    # streaming == batch with the dither (its state carries over the blocks)
    params = _with(SimulatorParams(), encoder={"rest_dither_rate_hz": 20.0})
    run = simulate(params, STOPS, 6)
    robot = VirtualRobot(params, STOPS, 6, block_samples=7)
    for k in range(len(run)):
        assert robot.sample() == run.reading(k), f"sample {k}"


def test_gyro_turn_on_bias_shows_in_the_rest_mean() -> None:
    params = _with(SimulatorParams(), gyro={"bias_random_walk_dps_per_sqrt_s": 0.0})
    sensors = SensorOptions(gyro_turn_on_bias_dps=0.35, gyro_turn_on_bias_sigma_dps=0.0)
    rest = Scenario(name="rest", rest_s=20.0, drive_s=0.0, sensors=sensors)
    cal = params.nominal_gyro_calibration()
    for seed in range(3):
        run = simulate(params, rest, seed)
        assert np.all(run.truth.gyro_bias_rps == math.radians(0.35))
        rate = run.gyro_code * cal.scale + cal.offset
        # white noise 0.05 deg/s/sqrt(Hz) over 20 s: the mean's standard error is
        # 0.011 deg/s (the 0.157 deg/s ADC step is dithered by ~0.4 deg/s rms of noise)
        assert math.degrees(float(np.mean(rate))) == pytest.approx(0.35, abs=0.035)
    # the fixed part adds to the per-run draw, which by default is zero-mean
    drawn = simulate(SimulatorParams(), rest.model_copy(update={"sensors": SensorOptions()}), 0)
    shifted = simulate(
        _with(SimulatorParams(), gyro={"turn_on_bias_dps": 0.35}),
        rest.model_copy(update={"sensors": SensorOptions()}),
        0,
    )
    assert shifted.truth.gyro_bias_rps[0] == pytest.approx(
        drawn.truth.gyro_bias_rps[0] + math.radians(0.35), abs=1e-15
    )
    # the shipped scenario: the known bias, no spread
    run = simulate(SimulatorParams(), SHIPPED["stops_dither"], 0, duration_s=1.0)
    assert run.truth.gyro_bias_rps[0] == math.radians(0.35)


def test_sensor_options_touch_the_hardware_side_only() -> None:
    params = SimulatorParams()
    assert Scenario(name="plain").simulator_params(params) is params
    scenario = SHIPPED["stops_dither"]
    applied = scenario.simulator_params(params)
    assert applied.encoder.rest_dither_rate_hz == 25.0
    assert (applied.gyro.turn_on_bias_dps, applied.gyro.turn_on_bias_sigma_dps) == (0.35, 0.0)
    # what the robot's config states is unchanged
    assert applied.nominal_counter_calibration() == params.nominal_counter_calibration()
    assert applied.nominal_gyro_calibration() == params.nominal_gyro_calibration()
    assert applied.nominal_geometry() == params.nominal_geometry()
    # every other field is the simulator's own
    assert applied.model_copy(update={"encoder": params.encoder, "gyro": params.gyro}) == params
    # the defaults are off: a dither rate or a fixed bias of 0 is the plain robot
    explicit = _with(params, encoder={"rest_dither_rate_hz": 0.0}, gyro={"turn_on_bias_dps": 0.0})
    assert_runs_identical(simulate(explicit, STOPS, 2), simulate(params, STOPS, 2))


def test_scenario_toml_stops_and_sensors(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(
        '[[scenario]]\nname = "s"\nspeed_mps = 1.0\ndrive_s = 2.0\n'
        "segments = [{stop_s = 1.0}, {duration_s = 1.0, speed_mps = 0.5, steering_deg = 0.0}]\n"
        "sensors = {encoder_rest_dither_rate_hz = 5.0}\n"
    )
    sc = load_scenarios(path)["s"]
    assert sc.segments[0] == Stop(stop_s=1.0)
    assert sc.duration_s == pytest.approx(2.0 + 2.0 + 1.5 + 1.0)
    assert sc.sensors.encoder_rest_dither_rate_hz == 5.0
    path.write_text('[[scenario]]\nname = "b"\nsegments = [{stop_s = 0.0}]\n')
    with pytest.raises(ConfigError, match=r"scenario\[0\] \('b'\)\.segments\.0\.stop\.stop_s"):
        load_scenarios(path)
    path.write_text('[[scenario]]\nname = "c"\nsensors = {gyro_bias = 0.3}\n')
    with pytest.raises(ConfigError, match=r"sensors\.gyro_bias"):
        load_scenarios(path)
