"""Calibration check of the virtual robot against the paper's odometry-only column.

``python -m bench.calibrate_sim --runs 20 [--json PATH]`` simulates every paper scenario
with seeds 0..runs-1 on the default :class:`hal.virtual.params.SimulatorParams`, dead-
reckons each run with raw Eq. 1 (:func:`fusion.kinematics.odometry_step`) on the NOMINAL
counter calibration and nominal track from the true start pose (no other estimator is
involved, by design: the simulator's error magnitudes are frozen before any filter is
tuned), and prints the mean and 95th-percentile end-point error beside Table 2's
odometry-only figure and their ratio (target: within +-25 %).

Result with the frozen defaults (20 runs, seeds 0..19; 2 shared cores):

=================  ==========  ===========  ==========  ======  ============  ==========
scenario           paper (cm)  mean (cm)    p95 (cm)    ratio   heading (deg)  events/run
=================  ==========  ===========  ==========  ======  ============  ==========
paper_phi5_v1.0    8.2         8.77         18.78       1.07    1.20          1.30
paper_phi10_v1.0   14.1        14.26        22.39       1.01    5.41          1.40
paper_phi10_v1.5   67.4        64.42        86.53       0.96    25.19         3.40
=================  ==========  ===========  ==========  ======  ============  ==========

With 100 seeds the ratios are 0.91, 1.04 and 1.01: the match is not an accident of the
20 seeds. One ``simulate()`` of a 12 s run takes ~6 ms (median).

How the magnitudes were chosen: each source's end-error vector was measured alone on
the ideal robot (they are nearly collinear per scenario, because heading errors
dominate), the lateral-slip coefficient was fixed at its physical estimate (0.002 per
m/s^2), and the radius pair, the track error and the quadratic slip term were solved for
so that the three systematic errors plus the random ones (slip noise, bursts, bumps)
land on Table 2; then the defaults were frozen (see ``hal.virtual.params``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from fusion.kinematics import odometry_step
from hal.virtual.params import SimulatorParams
from hal.virtual.scenario import Scenario, paper_scenarios
from hal.virtual.simulator import SimulationRun, frames_from_run, simulate

PAPER_ODOMETRY_CM: dict[str, float] = {
    "paper_phi5_v1.0": 8.2,
    "paper_phi10_v1.0": 14.1,
    "paper_phi10_v1.5": 67.4,
}
"""Table 2, 'Odometry only' column (cm)."""

TOLERANCE = 0.25


def odometry_end_error(
    run: SimulationRun, params: SimulatorParams, scenario: Scenario
) -> tuple[float, float]:
    """(end-point error m, end heading error rad) of raw Eq. 1 odometry on the nominal
    calibration, started from the true start pose."""
    track = params.nominal_geometry().track_m
    x, y, theta = scenario.start_x_m, scenario.start_y_m, scenario.start_heading_rad
    for frame in frames_from_run(run, params):
        x, y, theta = odometry_step(x, y, theta, frame.d_left_m, frame.d_right_m, track)
    err = math.hypot(x - float(run.truth.x_m[-1]), y - float(run.truth.y_m[-1]))
    dtheta = theta - float(run.truth.theta_rad[-1])
    return err, (dtheta + math.pi) % (2.0 * math.pi) - math.pi


def evaluate(runs: int, params: SimulatorParams | None = None) -> dict[str, dict[str, float]]:
    params = SimulatorParams() if params is None else params
    out: dict[str, dict[str, float]] = {}
    for name, scenario in paper_scenarios().items():
        errors, headings, times, events = [], [], [], 0
        for seed in range(runs):
            t0 = time.perf_counter()
            run = simulate(params, scenario, seed)
            times.append(time.perf_counter() - t0)
            err, dth = odometry_end_error(run, params, scenario)
            errors.append(err)
            headings.append(abs(dth))
            events += len(run.events)
        arr = np.asarray(errors)
        mean_cm = float(arr.mean() * 100.0)
        paper = PAPER_ODOMETRY_CM[name]
        out[name] = {
            "paper_cm": paper,
            "mean_end_error_cm": mean_cm,
            "p95_end_error_cm": float(np.percentile(arr, 95) * 100.0),
            "ratio": mean_cm / paper,
            "within_tolerance": bool(abs(mean_cm / paper - 1.0) <= TOLERANCE),
            "mean_heading_error_deg": float(np.degrees(np.mean(headings))),
            "events_per_run": events / runs,
            "median_simulate_s": float(np.median(times)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.calibrate_sim",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--runs", type=int, default=20, help="Monte-Carlo runs per scenario (seeds 0..N-1)"
    )
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be >= 1")
    params = SimulatorParams()
    result = evaluate(args.runs, params)
    print(
        f"odometry-only end-point error, {args.runs} runs per scenario (seeds 0..{args.runs - 1})"
    )
    header = (
        f"{'scenario':<18} {'paper cm':>9} {'mean cm':>9} {'p95 cm':>9} {'ratio':>7} "
        f"{'ok':>4} {'hdg deg':>8} {'events':>7} {'sim s':>8}"
    )
    print(header)
    print("-" * len(header))
    for name, row in result.items():
        print(
            f"{name:<18} {row['paper_cm']:>9.1f} {row['mean_end_error_cm']:>9.2f} "
            f"{row['p95_end_error_cm']:>9.2f} {row['ratio']:>7.3f} "
            f"{'yes' if row['within_tolerance'] else 'MISS':>4} "
            f"{row['mean_heading_error_deg']:>8.2f} "
            f"{row['events_per_run']:>7.2f} {row['median_simulate_s']:>8.4f}"
        )
    if args.json is not None:
        payload = {
            "runs": args.runs,
            "tolerance": TOLERANCE,
            "scenarios": result,
            "simulator": json.loads(params.model_dump_json()),
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {args.json}")
    return 0 if all(row["within_tolerance"] for row in result.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
