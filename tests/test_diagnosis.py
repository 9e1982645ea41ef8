"""The alarm tests of fusion.change_detection have the false-alarm rate they state, and
the simulator's injected events are caught and named (issue 18; bench.diagnosis measures
it at scale)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.change_detection import (
    AlarmStatistics,
    alarm_step,
    alarm_threshold,
    cusum_threshold_for_run_length,
    siegmund_run_length,
    step_or_ramp,
)
from fusion.error_model import AlarmEvidence, VotePeriod, _gyro_misbehaved


def _alarms(innovations: np.ndarray, alpha: float, arm: int = 100) -> tuple[int, int, int]:
    """(transient alarms, sustained alarms, armed updates) over unit-S innovations."""
    stats = AlarmStatistics()
    transient = sustained = armed = 0
    for nu in innovations.tolist():
        if stats.updates >= arm:
            armed += 1
        stats, verdict = alarm_step(
            stats, nu * nu, nu, 1.0, alpha, learn=True, arm_updates=arm, memory_updates=3000
        )
        transient += verdict.transient
        sustained += verdict.sustained
    return transient, sustained, armed


def test_prior_threshold_is_the_chi_square_quantile_at_the_stated_rate() -> None:
    alpha = 0.02 * 0.1 / 60.0  # 0.02 alarms/min at 10 Hz updates
    assert alarm_threshold(AlarmStatistics(), alpha) == pytest.approx(chi2.isf(alpha, 1))
    assert alarm_threshold(AlarmStatistics(), alpha) == pytest.approx(17.2, abs=0.05)


@pytest.mark.parametrize(("k", "low", "high"), [(0.5, 8.0, 10.0), (0.75, 5.5, 7.0)])
def test_cusum_threshold_gives_the_stated_run_length(k: float, low: float, high: float) -> None:
    h = cusum_threshold_for_run_length(30000.0, k)
    assert siegmund_run_length(h, k) == pytest.approx(30000.0, rel=1e-6)
    assert low < h < high


@pytest.mark.parametrize("sigma", [1.0, 0.25])
def test_false_alarm_rate_on_white_innovations(sigma: float) -> None:
    # a consistent filter (sigma 1) and one whose noise model is 16x too cautious in
    # variance (sigma 0.25, like the virtual robot's heading aid): the same rate
    alpha = 2e-3
    nu = np.random.default_rng(7).standard_normal(60_000) * sigma
    transient, sustained, armed = _alarms(nu, alpha)
    expected = alpha * armed
    assert 0.5 * expected <= transient <= 1.6 * expected, (transient, expected)
    assert sustained <= 3.0 * expected  # Siegmund's ARL holds within its approximation


def test_heavy_tailed_innovations_do_not_cry_wolf() -> None:
    # Student-t with 3 degrees of freedom (a skid-steer's scrub, a road joint): a fixed
    # chi-square threshold at alpha fires ~25x too often; the learnt tail keeps it near
    alpha = 2e-3
    nu = np.random.default_rng(3).standard_t(3, 60_000) / math.sqrt(3.0)
    fixed = int(np.sum(nu[100:] ** 2 > chi2.isf(alpha, 1)))
    transient, _sustained, armed = _alarms(nu, alpha)
    assert fixed > 5 * alpha * armed
    assert transient <= 2.5 * alpha * armed, (transient, alpha * armed, fixed)


def test_a_step_is_caught_at_once_after_a_clean_start() -> None:
    alpha = 0.02 * 0.1 / 60.0
    nu = np.random.default_rng(1).standard_normal(400) * 0.25
    nu[300] += 3.0  # a 12-sigma jump of the learnt scale (a slip burst on the robot)
    stats = AlarmStatistics()
    fired = []
    for i, v in enumerate(nu.tolist()):
        stats, verdict = alarm_step(
            stats, v * v, v, 1.0, alpha, learn=True, arm_updates=100, memory_updates=3000
        )
        if verdict.transient:
            fired.append(i)
    assert fired == [300]


def _turning_drive(rng: np.random.Generator, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """(innovations, regressor x): 20 s straights and 10 s turns at 10 Hz, x = 0.05 in the
    turns (v^2 omega T at 1 m/s, 0.5 rad/s), innovations offset * x there, noise 0.25."""
    x = np.tile(np.r_[np.zeros(200), np.full(100, 0.05)], 40)
    return rng.standard_normal(x.size) * 0.25 + offset * x, x


def _run_with(nu: np.ndarray, x: np.ndarray, alpha: float, *, regressor: bool) -> list[int]:
    stats = AlarmStatistics()
    fired = []
    for i, (v, r) in enumerate(zip(nu.tolist(), x.tolist(), strict=True)):
        stats, verdict = alarm_step(
            stats,
            v * v,
            v,
            1.0,
            alpha,
            learn=True,
            arm_updates=400,  # after the first turn (bench.diagnosis learns from one)
            memory_updates=3000,
            regressor=r if regressor else 0.0,
        )
        if verdict.transient or verdict.sustained:
            fired.append(i)
    return fired


def test_a_turns_normal_offset_is_learnt_and_a_step_in_a_turn_is_caught_sooner() -> None:
    # a turn offsets the innovation by 0.6 (2.4 sigma of its noise) for as long as it lasts
    alpha = 0.02 * 0.1 / 60.0
    nu, x = _turning_drive(np.random.default_rng(5), offset=12.0)
    # no alarm on the normal drive (12 000 updates, 20 min) with the model; without it
    # the CUSUM takes every turn's offset for a change (and its scale learns it as noise)
    assert _run_with(nu, x, alpha, regressor=True) == []
    assert len(_run_with(nu, x, alpha, regressor=False)) > 10
    # a step of -0.6 (against the offset) 2 s into the 20th turn
    onset = 19 * 300 + 200 + 20
    stepped = nu.copy()
    stepped[onset:] -= 0.6
    with_model = [i for i in _run_with(stepped, x, alpha, regressor=True) if i >= onset]
    without = [i for i in _run_with(stepped, x, alpha, regressor=False) if i >= onset]
    assert with_model and with_model[0] - onset <= 20  # within 2 s (measured: 0.5 s)
    assert not without or without[0] - onset > 2 * (with_model[0] - onset)  # (9.4 s)


def test_an_offset_learnt_from_noise_is_not_applied() -> None:
    from fusion.change_detection import offset_gain

    # a regressor that is noise (the dither of a robot's turn rate as it starts): the fit
    # is not significant, so nothing is taken off the innovations
    rng = np.random.default_rng(2)
    stats = AlarmStatistics()
    for _ in range(300):
        v, r = float(rng.standard_normal()), float(rng.normal(0.0, 0.001))
        stats, _verdict = alarm_step(
            stats,
            v * v,
            v,
            1.0,
            1e-4,
            learn=True,
            arm_updates=10,
            memory_updates=3000,
            regressor=r,
        )
    assert stats.offset_xx > 0.0
    assert offset_gain(stats, 3000) == 0.0


def test_the_offset_the_votes_read_is_the_one_the_test_takes_off() -> None:
    from fusion.change_detection import applied_offset_gain, offset_gain

    # a regressor that explains the innovations (c = 0.5, significant within a few
    # updates): alarm_step takes c x off only once armed, and applied_offset_gain, which
    # the naming votes read, says exactly that (before: the votes read the fit before the
    # test was armed too)
    rng = np.random.default_rng(4)
    stats = AlarmStatistics()
    arm = 50
    seen_before = seen_after = False
    for _ in range(120):
        x = float(rng.normal(0.0, 2.0))
        nu = 0.5 * x + float(rng.normal(0.0, 0.3))
        gain = applied_offset_gain(stats, arm_updates=arm, memory_updates=3000)
        fitted = offset_gain(stats, 3000)
        stats, verdict = alarm_step(
            stats,
            nu * nu,
            nu,
            1.0,
            1e-4,
            learn=False,
            arm_updates=arm,
            memory_updates=3000,
            regressor=x,
        )
        # the residual alarm_step tested is (nu - gain x) / sqrt(m S)
        assert verdict.residual == pytest.approx((nu - gain * x) / math.sqrt(stats.scale))
        if stats.updates < arm:
            assert gain == 0.0
            seen_before = seen_before or fitted != 0.0
        else:
            assert gain == fitted != 0.0
            seen_after = True
        stats, _ = alarm_step(
            stats,
            nu * nu,
            nu,
            1.0,
            1e-4,
            learn=True,
            arm_updates=arm,
            memory_updates=3000,
            regressor=x,
        )
    assert seen_before and seen_after  # a significant fit existed before arming too


@pytest.fixture(scope="module")
def simulate():
    from bench import diagnosis

    def run(kind: str, seed: int) -> dict:
        return diagnosis.simulate_case(kind, seed, np.random.default_rng([seed, 99]))

    return run


def test_clean_simulated_run_raises_no_alarm(simulate) -> None:
    case = simulate("clean", 3)
    assert case["alarms"] == []


def test_slip_burst_is_caught_fast_and_the_wheel_named(simulate) -> None:
    case = simulate("wheel_slip", 5)
    event = case["event"]
    assert case["latency_s"] is not None and case["latency_s"] <= 0.2
    first = case["first_alarm"]
    assert first["cause"] == "wheel_slip"
    assert first["component"] == event["component"]
    assert event["component"].replace("_", " ") in first["text"]
    assert "% of its" in first["text"] and "NIS" in first["text"]
    assert case["false_alarms"] == 0


def test_encoder_stop_is_named_as_that_encoder(simulate) -> None:
    case = simulate("encoder_stop", 2)
    first = case["first_alarm"]
    assert first is not None and first["cause"] == "encoder_stopped"
    assert first["component"] == case["event"]["component"]
    assert case["latency_s"] <= 0.2


def test_dead_accelerometer_is_named(simulate) -> None:
    # its codes read 0 g for good: the plausibility monitor's stuck test (a prefiltered
    # constant settles only to a few ulps: fusion.plausibility.SAME_VALUE_TOLERANCE)
    case = simulate("accel_dead", 1)
    first = case["first_alarm"]
    assert first is not None and first["cause"] == "accelerometer_stuck"
    assert first["component"] == "accelerometer"


def test_a_gyro_that_dies_in_a_turn_is_named_as_the_gyro(simulate) -> None:
    # the gyro reads its zero-rate code from one tick to the next in a turn: Eq. 11's
    # gate fails within a tick or two, before any monitor has a window; the jump of the
    # gyro value, beyond anything it did while the alarms learnt, names it (this seed's
    # first alarm blamed the left wheel before)
    case = simulate("gyro_dead", 6)
    first = case["first_alarm"]
    assert first is not None and case["latency_s"] <= 0.2
    assert (first["cause"], first["component"]) == ("gyro_bias_change", "gyro")
    assert "jumped" in first["text"] and "normal operation" in first["text"]


def _bench_draw(kind: str, run: int) -> dict[str, Any]:
    """bench.diagnosis's own case ``run`` of class ``kind`` (its seeds: the same event)."""
    from bench import diagnosis

    return diagnosis.simulate_case(kind, run, diagnosis.case_rng(kind, run))


@pytest.mark.parametrize("run", [5, 15])
def test_a_gyro_frozen_mid_drive_is_named_once_its_prefiltered_value_settles(run) -> None:
    # bench.diagnosis's own draws for these gyro_stuck runs: Eq. 11 fails ~0.1 s after the
    # freeze, when the prefiltered value of the frozen code has settled to a tenth of a
    # code but not yet to a hundredth (these runs named a wheel before)
    case = _bench_draw("gyro_stuck", run)
    first = case["first_alarm"]
    assert first is not None and case["latency_s"] <= 0.3
    assert (first["cause"], first["component"]) == ("gyro_bias_change", "gyro"), first["text"]
    assert "has not moved" in first["text"]


def _gyro_evidence(step: float, frozen: int = 0) -> AlarmEvidence:
    return AlarmEvidence(
        gyro_step_rps=abs(step), gyro_step_sign=math.copysign(1.0, step), gyro_frozen_ticks=frozen
    )


def test_the_gyro_is_suspected_only_for_what_it_never_did_normally() -> None:
    learnt = AlarmStatistics(gyro_step_normal_rps=0.02, gyro_frozen_normal_ticks=0)
    # a jump three times the largest normal one-tick change, pulling the gyro heading
    # away from the wheels' (the rate up: nu = theta_e - theta_g falls)
    size, words = _gyro_misbehaved(_gyro_evidence(+0.06), learnt, -0.01, 0.1) or (0, "")
    assert size == pytest.approx(math.degrees(0.06)) and "jumped" in words
    # the same jump with the innovation of the other sign is not what broke Eq. 11
    assert _gyro_misbehaved(_gyro_evidence(+0.06), learnt, +0.01, 0.1) is None
    # within twice the normal: a turn the vehicle can do
    assert _gyro_misbehaved(_gyro_evidence(+0.035), learnt, -0.01, 0.1) is None
    # the previous period's jump counts too (an alarm a tick after the period ended)
    carried = AlarmEvidence(previous_gyro_step_rps=0.06, previous_gyro_step_sign=-1.0)
    assert _gyro_misbehaved(carried, learnt, +0.01, 0.1) is not None
    # frozen: a noisy gyro that never held its value, now for 6 ticks
    size, words = _gyro_misbehaved(_gyro_evidence(0.0, frozen=6), learnt, -0.01, 0.1) or (0, "")
    assert "not moved for 6 ticks" in words and size == pytest.approx(math.degrees(0.1))
    # a bus signal that holds one code for 2 s in normal driving is not suspected
    bus = learnt._replace(gyro_frozen_normal_ticks=200)
    assert _gyro_misbehaved(_gyro_evidence(0.0, frozen=250), bus, -0.01, 0.1) is None
    # nothing before the gyro has been seen to move at all
    assert _gyro_misbehaved(_gyro_evidence(+1.0), AlarmStatistics(), -0.01, 0.1) is None


def test_the_shape_of_a_sustained_change_tells_a_step_from_a_ramp() -> None:
    rng = np.random.default_rng(7)
    noise = rng.normal(0.0, 0.5, 20)
    step = np.where(np.arange(20) >= 12, -2.0, 0.0) + noise
    shape = step_or_ramp(step.tolist())
    assert shape.kind == "step" and shape.bic > 6.0 and shape.at == 12
    ramp = -0.2 * np.arange(20) + noise  # the same rise in total, steadily
    shape = step_or_ramp(ramp.tolist())
    assert shape.kind == "ramp" and shape.bic < 0.0 and shape.slope < 0.0
    # pure noise: no strong evidence of a step
    assert step_or_ramp(noise.tolist())[1] < 6.0
    assert step_or_ramp([0.0, 1.0, 0.0]) == ("ramp", 0.0, 0, 0.0)  # too few to tell
    # correlated noise (AR(1), rho 0.8) wanders: to a white-noise fit this draw is a
    # strong step; with the correlation stated, it is not
    e = np.random.default_rng(8).normal(0.0, 1.0, 20)
    wander = np.zeros(20)
    for k in range(1, 20):
        wander[k] = 0.8 * wander[k - 1] + e[k]
    assert step_or_ramp(wander.tolist())[1] > 6.0
    assert step_or_ramp(wander.tolist(), rho=0.8)[1] < 6.0
    # a real step stays a step when whitened
    assert step_or_ramp((step * 2.0).tolist(), rho=0.8)[0] == "step"


@pytest.mark.parametrize("run", [5])
def test_a_gyro_bias_step_the_accelerometer_cannot_attribute_is_named_by_its_shape(
    run: int,
) -> None:
    # bench.diagnosis's own draw for this gyro_bias_step run (-1.4 deg/s in the right
    # turn): the lateral accelerometer's votes abstain or point at the wheels, and the
    # run blamed a wheel before; Eq. 11's innovation stepped and stayed (a tyre losing
    # radius makes a ramp). Detected within the bench's 5 s grace.
    case = _bench_draw("gyro_bias_step", run)
    first = case["first_alarm"]
    assert first is not None and case["latency_s"] <= 5.0
    assert (first["cause"], first["component"]) == ("gyro_bias_change", "gyro"), first["text"]
    assert "a step, not a ramp" in first["text"]


def test_a_bias_step_after_a_turn_is_named_by_the_gyro_moving_against_the_accelerometer() -> None:
    # bench.diagnosis's draw 8 (+1.4 deg/s, 19.4 s, in the right turn): against a_y / v
    # the gyro moved and the wheels did not, from the 2 s before the change (it used to
    # be named by the step's shape alone)
    case = _bench_draw("gyro_bias_step", 8)
    first = case["first_alarm"]
    assert first is not None and case["latency_s"] <= 5.0
    assert (first["cause"], first["component"]) == ("gyro_bias_change", "gyro"), first["text"]
    assert "2 ln LR gyro:wheels +" in first["text"]


def test_a_bias_step_just_after_a_turn_is_named_against_the_compensated_wheels() -> None:
    # bench.diagnosis's draw 16 (+0.73 deg/s at 22.6 s, 0.6 s after the right turn's
    # end): the raw wheels' level against a_y / v moves with the turn rate (track error,
    # load transfer), and compared raw across the turn's end the vote blamed a wheel
    case = _bench_draw("gyro_bias_step", 16)
    first = case["first_alarm"]
    assert first is not None and case["latency_s"] <= 5.0  # (measured 1.48 s)
    assert (first["cause"], first["component"]) == ("gyro_bias_change", "gyro"), first["text"]


@pytest.mark.parametrize("run", [22, 33])
def test_a_tyre_at_a_turns_entry_is_not_named_against_a_raw_20_s_level(run: int) -> None:
    # bench.diagnosis's draws: a left tyre losing 2.6 % from 16.49 s / 16.06 s, just
    # after the right turn's entry. The baseline vote abstains, and the raw vote since
    # the change began, against the raw 20 s average of mostly straight driving, named
    # the gyro; the compensated one abstains too
    case = _bench_draw("tyre_deflation", run)
    first = case["first_alarm"]
    assert first is not None and case["latency_s"] <= 5.0  # (measured 1.60 s, 1.53 s)
    assert first["component"] == "left_wheel", first["text"]
    assert "ticks of steady motion the gyro moved" not in first["text"]


def test_a_vote_whose_move_contradicts_the_innovation_names_nothing() -> None:
    from fusion.error_model import _explains

    # nu = theta_e - theta_g < 0: the gyro heading ran ahead. A gyro that turned faster,
    # or wheels that turned slower, explain it; the opposite moves do not
    assert _explains("gyro", +0.01, nu=-1e-3)
    assert _explains("wheels", -0.01, nu=-1e-3)
    assert not _explains("gyro", -0.01, nu=-1e-3)
    assert not _explains("wheels", +0.01, nu=-1e-3)
    assert _explains(None, 0.0, nu=-1e-3)
    # bench.diagnosis's tyre draw 21 (left tyre losing 2.3 % from 16.51 s): the
    # monitor's 1 s vote read "the gyro moved -1.12 deg/s", which would have raised nu,
    # not lowered it, and named the gyro
    case = _bench_draw("tyre_deflation", 21)
    first = case["first_alarm"]
    assert first is not None and case["latency_s"] <= 5.0  # (measured 1.48 s)
    assert first["component"] == "left_wheel", first["text"]


def _votes(
    gyro_rps: float,
    wheels_rps: float,
    *,
    updates: int = 30,
    run: int = 10,
    odd: int = 0,
    turn_rps: float = 0.0,
    gyro_scale_after: float = 0.0,
    speed_mps: float = math.inf,
) -> Any:
    """Evidence whose last ``run`` of ``updates`` periods (10 steady ticks each) moved the
    gyro's and the wheels' raw rate against a_y / v by the given amounts, on a noise of
    0.01 rad/s per tick, in a turn at ``turn_rps`` (a_y / v = the turn rate); ``odd``
    periods at the start of the baseline are off by 0.1 rad/s in both (a turn's end that
    passed as steady); the filter's gyro scale is 0 until the change and then
    ``gyro_scale_after``. The calibration is otherwise neutral (unit track, no wheel
    scale or bias): the wheels' witness is the right wheel's speed less the turn. The
    speed sets how far the accelerometer's bias walk moves a_y / v (not at all at inf)."""
    rng = np.random.default_rng(7)
    votes = []
    for k in range(updates):
        after = k >= updates - run
        off = 0.1 if updates - run - 20 <= k < updates - run - 20 + odd else 0.0
        g = rng.normal(0.0, 0.01, 10) + (gyro_rps if after else off) + turn_rps
        w = rng.normal(0.0, 0.01, 10) + (wheels_rps if after else off) + turn_rps
        scale = gyro_scale_after if after else 0.0
        votes.append(
            VotePeriod(
                10,
                float(g.sum()),
                0.0,
                float(w.sum()),
                10 * turn_rps,
                10 / speed_mps,
                gyro_scale=scale,
            )
        )
    return AlarmEvidence(recent_votes=tuple(votes))


def test_the_baseline_vote_names_the_sensor_that_moved_alone() -> None:
    from fusion.error_model import _baseline_vote

    # nu = theta_e - theta_g: a gyro turning faster lowers it, wheels turning faster raise it
    assert (
        _baseline_vote(_votes(0.02, 0.0), 10, nu=-1e-3, accel_bias_rw=3e-3, period_s=0.1)[0]
        == "gyro"
    )
    assert (
        _baseline_vote(_votes(0.0, 0.02), 10, nu=+1e-3, accel_bias_rw=3e-3, period_s=0.1)[0]
        == "wheels"
    )
    # a move that does not explain the innovation's sign names nothing
    assert (
        _baseline_vote(_votes(0.02, 0.0), 10, nu=+1e-3, accel_bias_rw=3e-3, period_s=0.1)[0] is None
    )
    # both moved alike: the accelerometer's own level changed (a turn's rounding), no one
    assert (
        _baseline_vote(_votes(0.02, 0.02), 10, nu=-1e-3, accel_bias_rw=3e-3, period_s=0.1)[0]
        is None
    )
    # too few periods before the change to take a level from
    assert _baseline_vote(
        _votes(0.02, 0.0, updates=15), 10, nu=-1e-3, accel_bias_rw=3e-3, period_s=0.1
    ) == (None, 0.0, "")
    # two odd periods in the baseline set neither its level nor its spread
    assert (
        _baseline_vote(_votes(0.01, 0.0, odd=2), 10, nu=-1e-3, accel_bias_rw=3e-3, period_s=0.1)[0]
        == "gyro"
    )


def test_the_baseline_vote_allows_for_the_accelerometers_bias_walk() -> None:
    from fusion.error_model import _baseline_vote

    def vote(gyro_rps: float, walk: float) -> str | None:
        evidence = _votes(gyro_rps, 0.0, speed_mps=1.0)
        return _baseline_vote(evidence, 10, nu=-1e-3, accel_bias_rw=walk, period_s=0.1)[0]

    # gyro - a_y/v moved 0.57 deg/s, the wheels not: at z ~8 on the windows' own spread,
    # but the accelerometer's bias walks 0.2 deg/s of a_y/v at 1 m/s in the 1.5 s between
    # the windows (3e-3 m/s^2/sqrt(s), the filter's model), and that moves both alike: no
    # strong verdict. Three times the move still names the gyro
    assert vote(0.01, walk=0.0) == "gyro"
    assert vote(0.01, walk=3e-3) is None
    assert vote(0.03, walk=3e-3) == "gyro"


def test_the_baseline_vote_holds_the_calibration_of_the_changes_onset() -> None:
    from fusion.error_model import _baseline_vote

    # a wheel's drift in a 0.5 rad/s turn, which the filter began to take into the gyro's
    # scale (-4 %: the compensated gyro rate rises by 0.02 rad/s, as the wheels' did).
    # Compensated period by period, both witnesses moved alike and the vote abstained (or
    # named the gyro); with the onset's calibration for both windows the wheels moved alone
    evidence = _votes(0.0, 0.02, turn_rps=0.5, gyro_scale_after=-0.04)
    vote, moved, words = _baseline_vote(evidence, 10, nu=+1e-3, accel_bias_rw=3e-3, period_s=0.1)
    assert vote == "wheels", words
    assert moved == pytest.approx(0.02, abs=0.005)


def test_a_run_of_some_classes_draws_the_events_of_a_run_of_all() -> None:
    """bench.diagnosis --classes: each class's events are drawn from its place among all
    classes, so a run of one class reproduces that class's cases of the full run."""
    from bench import diagnosis

    alone = diagnosis.run(1, 3, False, ["bump"])
    with_another = diagnosis.run(1, 3, False, ["wheel_slip", "bump"])
    (case,) = alone["classes"]["bump"]["cases"]
    (same,) = with_another["classes"]["bump"]["cases"]
    assert case["event"] == same["event"]
    assert case["first_alarm"] == same["first_alarm"]
    assert alone["clean"] == with_another["clean"]


def test_the_bias_step_oracle_sees_noise_grow_with_the_window(
    tmp_path: Any,
) -> None:
    """bench.diagnosis_ceiling: on clean runs the wheels-minus-gyro heading residual spreads
    more over longer windows (slip noise accumulates), yet the step the oracle detects
    shrinks with the window; at 95 % it is larger than at 50 %; both witnesses together
    see at least what either does alone."""
    import json

    from bench import diagnosis_ceiling

    out = tmp_path / "ceiling.json"
    assert (
        diagnosis_ceiling.main(
            [
                "--json",
                str(out),
                "--clean-runs",
                "12",
                "--draws",
                "200",
                "--runs",
                "3",
                "--search-draws",
                "30",
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    rows = report["windows"]
    sigmas = [r["sigma_wheels_mrad"] for r in rows]
    assert sigmas == sorted(sigmas) and sigmas[0] > 0.0
    for r in rows:
        assert 0.0 < r["b50_dps"] < r["b95_dps"]
        assert r["d_per_dps"] >= max(r["d_wheels_per_dps"], r["d_accel_per_dps"]) * 0.99
    assert rows[-1]["b50_dps"] < rows[0]["b50_dps"]
    ceiling = report["ceiling"]
    assert 0.0 <= ceiling["recall"] <= 1.0
    assert ceiling["bench_draws"]["runs"] == 3
    draws = ceiling["bench_draws"]
    assert math.isclose(draws["recall"], draws["expected_detected"] / 3)
    # the oracle that must search for the onset and the sign needs a higher threshold than
    # the one told the onset, and its recall is a fraction of the draws it was given
    searching = report["searching"]
    assert searching["eta"] > searching["z_known_onset_at_grace"]
    assert searching["draws"] == 30 and 0.0 <= searching["recall"] <= 1.0
    assert 0.0 <= searching["cause_right"] <= searching["recall"]  # a missed step is unnamed
    assert 0 <= searching["bench_draws"]["detected"] <= 3
    assert searching["latency_median_s"] >= 0.1
    # the same oracle with the wheels calibrated as a detector must: from the drive
    # before each onset
    learning = report["searching_learnt"]
    assert learning["eta"] > learning["z_known_onset_at_grace"]
    assert 0.0 <= learning["cause_right"] <= learning["recall"] <= 1.0
    assert {t["name"] for t in report["targets"]} >= {
        "learning oracle recall within the grace window",
        "learning oracle median latency s",
    }


@pytest.mark.parametrize("rows", [1, 2])
def test_the_turn_signature_goes_through_an_update_as_the_filter_state_does(rows: int) -> None:
    # (I - K H) sigma is what kalman.update makes of a state sigma with z = 0, consider
    # rows and all
    from fusion import kalman
    from fusion.error_model import _through_update
    from fusion.models import StateIndex as S

    rng = np.random.default_rng(rows)
    A = rng.standard_normal((S.SIZE, S.SIZE))
    P = A @ A.T + np.eye(S.SIZE)
    H = rng.standard_normal((rows, S.SIZE))
    R = np.diag(rng.uniform(0.5, 2.0, rows))
    consider = np.zeros(S.SIZE, dtype=bool)
    consider[[S.TH_G, S.B_G]] = True
    sigma = rng.standard_normal(S.SIZE)
    expected, _P, _status = kalman.update(sigma, P, np.zeros(rows), H, R, consider=consider)
    got = _through_update(sigma, P, H, consider, R)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    assert got[S.TH_G] == sigma[S.TH_G] and got[S.B_G] == sigma[S.B_G]


def test_a_bias_step_in_a_turn_is_caught_and_the_straight_after_a_turn_raises_nothing() -> None:
    # bench.diagnosis's draw 7: +1.13 deg/s at 17.8 s in the -8 deg turn, never caught
    # while a turn's offset was modelled as c v a_y T and the learnt scale's prior held
    # it 3x above the data's. The clean draws raised a sustained_wheel_slip 13.6-15.1 s
    # into the drive with the lighter prior alone: the straight after the first turn,
    # where the filter gives back the turn's slip it put into the wheel scales (the
    # signature of the turn models that)
    case = _bench_draw("gyro_bias_step", 7)
    first = case["first_alarm"]
    assert first is not None and case["latency_s"] <= 2.0  # (measured 1.35 s)
    assert (first["cause"], first["component"]) == ("gyro_bias_change", "gyro"), first["text"]
    for run in (4, 5, 7, 17):
        assert _bench_draw("clean", run)["alarms"] == [], run
