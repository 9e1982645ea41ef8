"""Accuracy of every estimator on the virtual robot: the paper's Table 2, reproduced.

``python -m bench.accuracy --runs 20 --json PATH`` simulates each scenario ``runs`` times
(seeds 0..runs-1, as the paper's 20 runs), feeds the raw counts and codes through the
nominal calibration and the daemon's prefilters (2nd-order gyro, 4th-order accelerometer
Butterworth at 30 Hz), runs every estimator from the known start pose, and prints a
Table-2-style table beside the paper's numbers.

Figures:
- end-point error: distance between the estimated and the true rear-axle centre at the
  last sample, mean and 95th percentile over the runs, m (printed in cm).
- heading error: mean of |estimated - true| heading at the end, deg.
- NEES of the error model's pose (x, y, theta; 3 dof) against the truth, using the
  filter's own pose covariance, at every whole second of driving and at the end; the
  average over runs and epochs is compared with the 95 % band of the average of
  ``runs`` independent chi-square(3) values, chi2(3 runs)/runs (Bar-Shalom's
  per-epoch band; averaging over epochs as well only narrows the true band).
- gyro / accelerometer bias error: |estimated - true| at the end of the run.
- slip-event detection: a true slip or bump event counts as recalled when a detection
  (``wheel_slip`` or ``sustained_wheel_slip``) starts between 0.1 s before it and 0.5 s
  after it ends; a detection matching no true event is a false alarm (per minute of run).

The simulator's defaults are those of ``hal.virtual.params`` (calibrated once against the
odometry-only column, then frozen); nothing here adjusts them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from daq.prefilters import ButterworthPrefilter
from fusion import kalman
from fusion.baselines import BASELINE_NAMES, make_baselines
from fusion.error_model import ErrorModelFilter, ErrorModelParams
from fusion.types import Pose2D, SensorFrame, wrap_angle
from hal.virtual.params import SimulatorParams
from hal.virtual.scenario import Scenario, paper_scenarios
from hal.virtual.simulator import SimulationRun, frames_from_run, simulate

PAPER_TABLE2_CM: dict[str, dict[str, float]] = {
    "paper_phi5_v1.0": {"odometry": 8.2, "odometry_gyro": 5.6, "error_model": 4.6},
    "paper_phi10_v1.0": {"odometry": 14.1, "odometry_gyro": 5.0, "error_model": 4.4},
    "paper_phi10_v1.5": {"odometry": 67.4, "odometry_gyro": 49.4, "error_model": 47.8},
}
ESTIMATORS: tuple[str, ...] = (*BASELINE_NAMES, "error_model")
DETECTION_CAUSES = ("wheel_slip", "sustained_wheel_slip")


def prefiltered_frames(run: SimulationRun, params: SimulatorParams) -> list[SensorFrame]:
    """The run's frames through the daemon's default prefilters."""
    frames = frames_from_run(run, params)
    rate = 1.0 / params.timing.dt_s
    gyro = ButterworthPrefilter(2, 30.0, rate)
    ax = ButterworthPrefilter(4, 30.0, rate)
    ay = ButterworthPrefilter(4, 30.0, rate)
    g = gyro.filter_block(np.array([f.yaw_rate_rps for f in frames]))
    x = ax.filter_block(np.array([f.accel_x_mps2 for f in frames]))
    y = ay.filter_block(np.array([f.accel_y_mps2 for f in frames]))
    return [
        SensorFrame(f.t_ns, f.dt_s, f.d_left_m, f.d_right_m, float(g[i]), float(x[i]), float(y[i]))
        for i, f in enumerate(frames)
    ]


@dataclass
class RunResult:
    end_error_m: dict[str, float] = field(default_factory=dict)
    heading_error_deg: dict[str, float] = field(default_factory=dict)
    nees: list[float] = field(default_factory=list)
    nees_end: float = 0.0
    gyro_bias_error_dps: float = 0.0
    accel_bias_error_x_mps2: float = 0.0
    accel_bias_error_y_mps2: float = 0.0
    true_events: int = 0
    recalled_events: int = 0
    detections: int = 0
    false_alarms: int = 0
    duration_s: float = 0.0


def _nees(pose: Pose2D, cov: tuple[float, ...], x: float, y: float, th: float) -> float:
    e = np.array([pose.x_m - x, pose.y_m - y, wrap_angle(pose.theta_rad - th)])
    return kalman.nees(e, np.array(cov).reshape(3, 3))


def run_once(
    scenario: Scenario, sim_params: SimulatorParams, filter_params: ErrorModelParams, seed: int
) -> RunResult:
    run = simulate(sim_params, scenario, seed)
    frames = prefiltered_frames(run, sim_params)
    truth = run.truth
    start = Pose2D(
        int(run.t_ns[0]), float(truth.x_m[0]), float(truth.y_m[0]), float(truth.theta_rad[0])
    )
    geometry = sim_params.nominal_geometry()
    baselines = make_baselines(geometry, start)
    em = ErrorModelFilter(geometry, filter_params, start)
    result = RunResult()
    poses: dict[str, Pose2D] = {}
    eval_every = round(1.0 / sim_params.timing.dt_s)
    rest_ticks = round(scenario.rest_s / sim_params.timing.dt_s)
    out = None
    for j, frame in enumerate(frames):
        for name, est in baselines.items():
            poses[name] = est.step(frame)
        out = em.step(frame)
        k = j + 1  # sample index of this frame
        if k > rest_ticks and (k - rest_ticks) % eval_every == 0:
            result.nees.append(
                _nees(
                    out.pose,
                    out.pose_covariance,
                    float(truth.x_m[k]),
                    float(truth.y_m[k]),
                    float(truth.theta_rad[k]),
                )
            )
    assert out is not None
    poses["error_model"] = out.pose
    last = len(run) - 1
    tx, ty, tth = float(truth.x_m[last]), float(truth.y_m[last]), float(truth.theta_rad[last])
    result.nees_end = _nees(out.pose, out.pose_covariance, tx, ty, tth)
    for name, pose in poses.items():
        result.end_error_m[name] = math.hypot(pose.x_m - tx, pose.y_m - ty)
        result.heading_error_deg[name] = math.degrees(wrap_angle(pose.theta_rad - tth))
    cal = em.calibration
    result.gyro_bias_error_dps = math.degrees(cal.gyro_bias_rps - float(truth.gyro_bias_rps[last]))
    result.accel_bias_error_x_mps2 = cal.accel_bias_x_mps2 - float(truth.accel_bias_x_mps2[last])
    result.accel_bias_error_y_mps2 = cal.accel_bias_y_mps2 - float(truth.accel_bias_y_mps2[last])
    detected = [e for e in em.all_events() if e.cause in DETECTION_CAUSES]
    true_events = list(run.events)
    pre, post = 100_000_000, 500_000_000
    matched: set[int] = set()
    for ev in true_events:
        for i, d in enumerate(detected):
            if ev.start_ns - pre <= d.start_ns <= ev.end_ns + post:
                matched.add(i)
                result.recalled_events += 1
                break
    result.true_events = len(true_events)
    result.detections = len(detected)
    result.false_alarms = sum(
        1
        for i, d in enumerate(detected)
        if i not in matched
        and not any(ev.start_ns - pre <= d.start_ns <= ev.end_ns + post for ev in true_events)
    )
    result.duration_s = (int(run.t_ns[last]) - int(run.t_ns[0])) * 1e-9
    return result


def summarise(results: list[RunResult], runs: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in ESTIMATORS:
        errs = np.array([r.end_error_m[name] for r in results])
        heads = np.array([abs(r.heading_error_deg[name]) for r in results])
        out[name] = {
            "mean_end_error_m": float(errs.mean()),
            "p95_end_error_m": float(np.percentile(errs, 95)),
            "mean_heading_error_deg": float(heads.mean()),
        }
    nees_all = [v for r in results for v in r.nees]
    lo, hi = kalman.chi2_band(3, runs)
    total_minutes = sum(r.duration_s for r in results) / 60.0
    true_events = sum(r.true_events for r in results)
    em = out["error_model"]
    em.update(
        {
            "nees_mean": float(np.mean(nees_all)) if nees_all else math.nan,
            "nees_end_mean": float(np.mean([r.nees_end for r in results])),
            "nees_band": [lo, hi],
            "gyro_bias_error_deg_s_mean_abs": float(
                np.mean([abs(r.gyro_bias_error_dps) for r in results])
            ),
            "gyro_bias_error_deg_s_max_abs": float(
                np.max([abs(r.gyro_bias_error_dps) for r in results])
            ),
            "accel_bias_error_x_mps2_mean_abs": float(
                np.mean([abs(r.accel_bias_error_x_mps2) for r in results])
            ),
            "accel_bias_error_y_mps2_mean_abs": float(
                np.mean([abs(r.accel_bias_error_y_mps2) for r in results])
            ),
            "slip_events_true": true_events,
            "slip_events_recalled": sum(r.recalled_events for r in results),
            "slip_recall": (
                sum(r.recalled_events for r in results) / true_events if true_events else None
            ),
            "detections": sum(r.detections for r in results),
            "false_alarms_per_min": sum(r.false_alarms for r in results) / total_minutes,
        }
    )
    return out


def evaluate(
    runs: int,
    scenarios: dict[str, Scenario] | None = None,
    sim_params: SimulatorParams | None = None,
    filter_params: ErrorModelParams | None = None,
) -> dict[str, Any]:
    scenarios = scenarios or paper_scenarios()
    sim_params = sim_params or SimulatorParams()
    filter_params = filter_params or ErrorModelParams()
    table: dict[str, Any] = {}
    for name, scenario in scenarios.items():
        results = [run_once(scenario, sim_params, filter_params, seed) for seed in range(runs)]
        table[name] = summarise(results, runs)
    return {
        "runs": runs,
        "scenarios": table,
        "paper_table2_cm": PAPER_TABLE2_CM,
        "simulator": sim_params.model_dump(mode="json"),
        "filter": filter_params.model_dump(mode="json"),
    }


def targets(report: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """The issue's targets, each with pass/fail and the figure."""
    rows: list[tuple[str, bool, str]] = []
    for name, sc in report["scenarios"].items():
        em = sc["error_model"]
        ratio = em["mean_end_error_m"] / sc["odometry"]["mean_end_error_m"]
        rows.append((f"{name}: error_model <= 0.25 x odometry", ratio <= 0.25, f"{ratio:.2f}"))
        for other in ("odometry_gyro", "gyrodometry"):
            mine, theirs = em["mean_end_error_m"], sc[other]["mean_end_error_m"]
            figure = f"{100 * mine:.1f} vs {100 * theirs:.1f} cm"
            rows.append((f"{name}: error_model < {other}", mine < theirs, figure))
        lo, hi = em["nees_band"]
        rows.append(
            (
                f"{name}: NEES in 95% band",
                lo <= em["nees_mean"] <= hi,
                f"{em['nees_mean']:.2f} in [{lo:.2f}, {hi:.2f}]",
            )
        )
        rows.append(
            (
                f"{name}: gyro bias within 0.05 deg/s (every run)",
                em["gyro_bias_error_deg_s_max_abs"] <= 0.05,
                f"max {em['gyro_bias_error_deg_s_max_abs']:.3f} deg/s",
            )
        )
    return rows


def format_report(report: dict[str, Any]) -> str:
    lines = [f"posd accuracy on the virtual robot: {report['runs']} runs per scenario", ""]
    head = (
        f"{'scenario':18s} {'estimator':19s} {'mean cm':>8s} {'p95 cm':>7s} "
        f"{'head deg':>8s} {'paper cm':>8s}"
    )
    lines += [head, "-" * len(head)]
    for name, sc in report["scenarios"].items():
        for est in ESTIMATORS:
            r = sc[est]
            paper = PAPER_TABLE2_CM.get(name, {}).get(est)
            lines.append(
                f"{name:18s} {est:19s} {100 * r['mean_end_error_m']:8.1f} "
                f"{100 * r['p95_end_error_m']:7.1f} {r['mean_heading_error_deg']:8.2f} "
                f"{'' if paper is None else f'{paper:8.1f}'}"
            )
        em = sc["error_model"]
        lo, hi = em["nees_band"]
        recall = em["slip_recall"]
        lines.append(
            f"{'':18s} error_model: NEES {em['nees_mean']:.2f} (end {em['nees_end_mean']:.2f}; "
            f"95% band [{lo:.2f}, {hi:.2f}]), gyro bias err mean "
            f"{em['gyro_bias_error_deg_s_mean_abs']:.4f} "
            f"max {em['gyro_bias_error_deg_s_max_abs']:.4f} deg/s, "
            f"accel bias err x {em['accel_bias_error_x_mps2_mean_abs']:.4f} y "
            f"{em['accel_bias_error_y_mps2_mean_abs']:.4f} m/s^2"
        )
        lines.append(
            f"{'':18s} slip events: {em['slip_events_recalled']}/{em['slip_events_true']} recalled"
            f" ({'n/a' if recall is None else f'{100 * recall:.0f}%'}), "
            f"{em['false_alarms_per_min']:.2f} false alarms/min"
        )
        lines.append("")
    lines.append("targets:")
    for label, ok, figure in targets(report):
        lines.append(f"  [{'PASS' if ok else 'MISS'}] {label}: {figure}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.accuracy",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--runs", type=int, default=20, help="Monte-Carlo runs per scenario")
    parser.add_argument("--json", type=Path, help="write the report as JSON here")
    parser.add_argument(
        "--scenario", action="append", help="only this scenario (repeatable; default: the paper's)"
    )
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be >= 1")
    scenarios = paper_scenarios()
    if args.scenario:
        unknown = [s for s in args.scenario if s not in scenarios]
        if unknown:
            parser.error(f"unknown scenario(s) {unknown}; known: {sorted(scenarios)}")
        scenarios = {s: scenarios[s] for s in args.scenario}
    t0 = time.perf_counter()
    report = evaluate(args.runs, scenarios)
    report["wall_time_s"] = time.perf_counter() - t0
    print(format_report(report))
    print(f"\n({report['wall_time_s']:.1f} s)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
