"""Sensor faults injected in the virtual robot (``[[hal.options.faults]]``, applied to the
raw readings as a broken sensor would), each run of ``posd run --offline`` reading its
MCAP back: when the fault is named in /diagnostics, and how much the fused end point
degrades against the simulated truth.

Figures of fusion as of 2026-12-18 16:20 UTC (they move a little with the filter).
The robot: the paper's first scenario (2 s rest, 10 s driving a 5 deg turn at 1 m/s,
then a stop; 14 s simulated), seeded, so every figure below is reproducible. Faults
start at simulated t = 6.0 s, mid-turn (the gyro shows ~0.34 rad/s). Without a fault the
fused end point is 0.022 m from the truth.

Measured (and asserted, with the bound in parentheses):

=====================  ==========================================  =========  ===========
fault                  named in /diagnostics                       latency    end point
=====================  ==========================================  =========  ===========
encoder_stop left,     change "encoder_stopped on wheels: the      0.02 s     0.020 m
  6-8 s                left wheel: its encoder has read no         (<= 0.05)  (<= 0.1)
                       motion ... the right wheel and the gyro
                       say it rolls at ..." (ends after 2.1 s)
counter_jump right     "right_wheel (enc_rr) invalid: counter_jump" 0.00 s    0.019 m
  +400 counts                                                      (<= 0.02)  (no worse +2 cm)
adc_stuck gyro at the  "yaw_rate (gyro_z) invalid: saturated"       0.00 s    0.020 m
  high rail, 6-8 s                                                 (<= 0.02)  (+2 cm)
adc_stuck accel_x at   "accel_x (accel_x) invalid: saturated"       0.00 s    0.021 m
  the low rail, 6-8 s                                              (<= 0.02)  (+2 cm)
adc_stuck gyro at      "yaw_rate (gyro_z) invalid: stuck" (the      0.51 s    0.31 m
  code 600, 6-8 s      channel's stuck_after_s = 0.5 s); no wheel   (<= 0.6)  (<= 0.5)
                       event before it
gyro_bias_step         change "gyro_bias_change on                   1.5 s    0.34 m
  +0.05 rad/s from 6 s odometry_gyro_heading: the gyro: its rate     (<= 2.0)  (<= 0.5)
                       moved ..." (Eq. 11's alarm CUSUM, the lateral
                       accelerometer's vote; fusion.plausibility.
                       heading_drift_culprit)
=====================  ==========================================  =========  ===========

"Gracefully": the daemon never stops, every estimate stays finite, the samples of a
detected sensor fault are marked invalid in /raw and /sensor, and the error is at worst
that of the dead-reckoning baselines run on the same faulty data (odometry 1.42 m for the
stopped encoder, gyrodometry 0.86 m for the bias step). An encoder that stops for 2 s at
1 m/s is missing 2 m on one wheel: the filter takes that wheel's travel from the other
wheel and the gyro meanwhile (fusion.error_model._stopped_encoder; before, half of the
2 m showed up along the track, 1.04 m), and a bias step the alarm names is accommodated
(the bias's variance grows by its size squared: 0.41 -> 0.34 m).
"""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from tests.daemon_helpers import check_finite_estimates, load, only_mcap, run_posd
from tests.mcap_helpers import ReadBack

FAULT_START_S = 6.0
NO_FAULT_EPE_M = 0.022

CASES: dict[str, str] = {
    "none": "[]",
    "encoder_stop": '[{kind = "encoder_stop", role = "left_wheel", start_s = 6.0, end_s = 8.0}]',
    "counter_jump": '[{kind = "counter_jump", role = "right_wheel", start_s = 6.0, counts = 400}]',
    "gyro_stuck_rail": '[{kind = "adc_stuck", role = "yaw_rate", start_s = 6.0, end_s = 8.0, '
    'code = "high"}]',
    "accel_stuck_rail": '[{kind = "adc_stuck", role = "accel_x", start_s = 6.0, end_s = 8.0, '
    'code = "low"}]',
    "gyro_stuck_code": '[{kind = "adc_stuck", role = "yaw_rate", start_s = 6.0, end_s = 8.0, '
    "code = 600}]",
    "gyro_bias_step": '[{kind = "gyro_bias_step", start_s = 6.0, bias_rps = 0.05}]',
}


class Run:
    def __init__(self, back: ReadBack, summary: dict[str, Any], stdout: str) -> None:
        self.back = back
        self.summary = summary
        self.stdout = stdout
        self.t0 = back.by_topic("/daq/timing")[0].log_time  # the first tick: simulated 0

    def diagnostics(self) -> list[tuple[float, str]]:
        """(simulated s, message) of /diagnostics."""
        return [
            ((msg.log_time - self.t0) / 1e9, json.loads(msg.data)["message"])
            for msg in self.back.by_topic("/diagnostics")
        ]

    def first(self, predicate) -> float:
        """Latency (s) of the first diagnostic matching predicate, after the fault start."""
        for t, text in self.diagnostics():
            if t >= FAULT_START_S - 0.011 and predicate(text):
                return t - FAULT_START_S
        raise AssertionError(f"not reported: {self.diagnostics()}")

    def end_point_error(self, topic: str = "/estimate/pose") -> float:
        truth = self.back.decoded("/truth/pose")[-1]["pose"]["position"]
        pose = self.back.decoded(topic)[-1]["pose"]["position"]
        return math.hypot(pose["x"] - truth["x"], pose["y"] - truth["y"])


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory):
    cache: dict[str, Run] = {}

    def get(name: str) -> Run:
        if name not in cache:
            out = tmp_path_factory.mktemp(name)
            proc = run_posd(
                "run",
                "--offline",
                "--duration",
                "14",
                "--out",
                str(out / "logs"),
                "--json",
                str(out / "summary.json"),
                POSD_HAL__OPTIONS__FAULTS=CASES[name],
            )
            assert proc.returncode == 0, proc.stderr[-3000:]
            assert "Traceback" not in proc.stderr
            summary = json.loads((out / "summary.json").read_text())
            back = load(only_mcap(out / "logs"))
            assert back.complete
            check_finite_estimates(back)
            cache[name] = Run(back, summary, proc.stdout)
        return cache[name]

    return get


def test_no_fault_reference(runs) -> None:
    run = runs("none")
    assert run.end_point_error() == pytest.approx(NO_FAULT_EPE_M, abs=0.01)
    assert not [m for _t, m in run.diagnostics() if "invalid" in m or "wheel_slip" in m]


def test_encoder_stops_while_the_gyro_shows_motion(runs) -> None:
    run = runs("encoder_stop")
    # told from the other wheel and the gyro within two ticks (fusion.error_model.
    # _stopped_encoder; before, from Eq. 11's next alarm, 0.06 s)
    latency = run.first(lambda m: m.startswith("change detected: encoder_stopped on wheels"))
    assert latency <= 0.05
    stop = next(m for _t, m in run.diagnostics() if "encoder_stopped on" in m)
    assert "the left wheel: its encoder has read no motion" in stop  # the stopped one
    assert "the right wheel and the gyro say it rolls at" in stop  # the evidence
    # no wheel-slip alarm besides it: the stop is one event, ended when the wheel turns
    assert not [m for _t, m in run.diagnostics() if "wheel_slip on" in m]
    ended = run.first(lambda m: m.startswith("change ended: encoder_stopped"))
    assert 2.0 <= ended <= 2.0 + 0.6
    # the gyro showed motion all along: rate ~ v tan(phi) / L at 5 deg
    yaw = [s["yaw_rate_rps"] for s in run.back.decoded("/estimate/state")[600:800]]
    assert min(abs(r) for r in yaw) > 0.2
    # its travel came from the right wheel and the gyro meanwhile: the end point is where
    # a run without the fault ends (0.02 m; the bound was 1.3 m while the stopped wheel's
    # zeros were fused and the speed fell to half for 2 s)
    epe = run.end_point_error()
    assert epe <= 0.1, epe
    assert epe <= run.end_point_error("/baseline/odometry/pose")


def test_counter_glitch_jump_is_named_and_costs_nothing(runs) -> None:
    run = runs("counter_jump")
    latency = run.first(lambda m: m.startswith("right_wheel (enc_rr) invalid: counter_jump"))
    assert latency <= 0.02
    assert run.first(lambda m: m == "right_wheel (enc_rr) recovered") <= 0.05
    bad = [r for r in run.back.decoded("/raw/counter/enc_rr") if not r["valid"]]
    assert bad and all(r["reason"] == "counter_jump" for r in bad)
    assert run.end_point_error() <= NO_FAULT_EPE_M + 0.02
    assert run.summary["sensor_faults"] >= 1


@pytest.mark.parametrize(
    ("case", "channel", "topic"),
    [
        ("gyro_stuck_rail", "yaw_rate (gyro_z)", "/raw/adc/gyro_z"),
        ("accel_stuck_rail", "accel_x (accel_x)", "/raw/adc/accel_x"),
    ],
)
def test_adc_stuck_at_a_rail_is_named_and_costs_nothing(runs, case, channel, topic) -> None:
    run = runs(case)
    assert run.first(lambda m: m.startswith(f"{channel} invalid: saturated")) <= 0.02
    assert run.first(lambda m: m == f"{channel} recovered") == pytest.approx(2.0, abs=0.02)
    bad = [r for r in run.back.decoded(topic) if not r["valid"]]
    assert len(bad) == pytest.approx(200, abs=2)  # 2 s at 100 Hz, every sample marked
    assert all(r["reason"] == "saturated" for r in bad)
    assert run.end_point_error() <= NO_FAULT_EPE_M + 0.02


def test_adc_stuck_at_a_code_is_not_blamed_on_the_wheels(runs) -> None:
    # Mid-turn the wheels' heading is not trusted enough for Eq. 11 to outvote a gyro
    # frozen at a plausible code within 0.5 s (a turn's scrub noise), so nothing blames
    # the wheels before the HAL names the gyro (test below).
    run = runs("gyro_stuck_code")
    named = run.first(lambda m: m.startswith("yaw_rate (gyro_z) invalid: stuck"))
    blamed = [
        t
        for t, m in run.diagnostics()
        if m.startswith("change detected: wheel_slip") and FAULT_START_S <= t < named
    ]
    assert not blamed
    assert run.end_point_error() <= 0.5


def test_adc_stuck_at_a_code_is_named_as_the_gyro(runs) -> None:
    run = runs("gyro_stuck_code")
    latency = run.first(lambda m: m.startswith("yaw_rate (gyro_z) invalid: stuck"))
    assert 0.5 <= latency <= 0.6  # the channel's stuck_after_s, plus a tick
    bad = [r for r in run.back.decoded("/raw/adc/gyro_z") if not r["valid"]]
    assert bad and all(r["reason"] == "stuck" for r in bad)
    assert len(bad) == pytest.approx(150, abs=3)  # 6.5 .. 8 s at 100 Hz


def test_gyro_bias_step_is_named_as_the_gyro_and_estimated(runs) -> None:
    run = runs("gyro_bias_step")
    latency = run.first(lambda m: m.startswith("change detected: gyro_bias_change"))
    assert latency <= 2.0
    named = [m for _t, m in run.diagnostics() if m.startswith("change detected: gyro_bias_c")]
    assert "gyro_bias_change on odometry_gyro_heading: the gyro: " in named[0]
    # named by the innovations' shape (a step that stayed) or by the lateral accelerometer
    assert "a step, not a ramp" in named[0] or "its rate moved" in named[0], named[0]
    assert "against the lateral accelerometer" in named[0] and "CUSUM" in named[0]
    assert not [m for _t, m in run.diagnostics() if "wheel_slip" in m]
    before = run.back.decoded("/estimate/state")[590]["sensor_errors"]["gyro_bias_rps"]
    after = run.back.decoded("/estimate/state")[-1]["sensor_errors"]["gyro_bias_rps"]
    assert after - before >= 0.01  # the filter moves its gyro bias toward the +0.05 step
    epe = run.end_point_error()
    assert epe <= 0.5
    assert epe < run.end_point_error("/baseline/gyrodometry/pose")
