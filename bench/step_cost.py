"""Cost of one 100 Hz step of the error-model filter, beside FilterPy's KalmanFilter.

``python -m bench.step_cost --json PATH`` times, in the same process and interleaved
(so that machine load hits both alike):

- posd: ``ErrorModelFilter.step`` on a simulated run of the paper's second scenario
  (mechanisation, predict, and every update that falls due: Eq. 11, Eq. 12, the lateral
  aid and the zero-velocity update, with the change detectors);
- FilterPy: ``KalmanFilter.predict()`` + ``update(z)`` for the same state size (14) and
  the largest measurement size posd fuses in one tick (4, the zero-velocity update).

It prints the median microseconds per step of each over every step of ``--repeats``
passes, the median of posd's update ticks alone, and the ratio posd / FilterPy
(target <= 0.75). FilterPy is a bench extra (``pip install .[bench]``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.accuracy import prefiltered_frames
from fusion.error_model import ErrorModelFilter
from fusion.models import StateIndex
from hal.virtual.params import SimulatorParams
from hal.virtual.scenario import paper_scenarios
from hal.virtual.simulator import simulate


def _filterpy_steps(n: int, dim_z: int) -> list[int]:
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(0)
    kf = KalmanFilter(dim_x=StateIndex.SIZE, dim_z=dim_z)
    kf.F = np.eye(StateIndex.SIZE) + 0.01 * rng.random((StateIndex.SIZE, StateIndex.SIZE))
    kf.H = rng.random((dim_z, StateIndex.SIZE))
    kf.R = np.eye(dim_z) * 0.1
    kf.Q = np.eye(StateIndex.SIZE) * 1e-4
    z = np.zeros(dim_z)
    out = []
    clock = time.perf_counter_ns
    for _ in range(n):
        t0 = clock()
        kf.predict()
        kf.update(z)
        out.append(clock() - t0)
    return out


def measure(repeats: int = 5, scenario: str = "paper_phi10_v1.0") -> dict[str, Any]:
    params = SimulatorParams()
    frames = prefiltered_frames(simulate(params, paper_scenarios()[scenario], 0), params)
    geometry = params.nominal_geometry()
    posd_ns: list[int] = []
    posd_update_ns: list[int] = []
    filterpy_ns: list[int] = []
    clock = time.perf_counter_ns
    for _ in range(repeats):
        f = ErrorModelFilter(geometry)
        for frame in frames:
            t0 = clock()
            out = f.step(frame)
            dt = clock() - t0
            posd_ns.append(dt)
            if out.statuses:
                posd_update_ns.append(dt)
        filterpy_ns += _filterpy_steps(len(frames), 4)
    posd_med = statistics.median(posd_ns) / 1e3
    fp_med = statistics.median(filterpy_ns) / 1e3
    return {
        "scenario": scenario,
        "steps": len(posd_ns),
        "posd_median_us": posd_med,
        "posd_mean_us": statistics.fmean(posd_ns) / 1e3,
        "posd_update_tick_median_us": statistics.median(posd_update_ns) / 1e3,
        "filterpy_median_us": fp_med,
        "filterpy_mean_us": statistics.fmean(filterpy_ns) / 1e3,
        "ratio_median": posd_med / fp_med,
        "ratio_mean": (statistics.fmean(posd_ns) / statistics.fmean(filterpy_ns)),
        "target_ratio": 0.75,
        "state_size": StateIndex.SIZE,
        "filterpy_dim_z": 4,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.step_cost",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", type=Path, help="write the figures as JSON here")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    try:
        result = measure(args.repeats)
    except ImportError as exc:
        print(f"bench.step_cost needs FilterPy (pip install '.[bench]'): {exc}", file=sys.stderr)
        return 2
    verdict = "PASS" if result["ratio_median"] <= result["target_ratio"] else "MISS"
    print(
        f"error-model step: median {result['posd_median_us']:.1f} us "
        f"(mean {result['posd_mean_us']:.1f}, "
        f"update ticks {result['posd_update_tick_median_us']:.1f})"
        f" | FilterPy predict+update (14 x 4): median {result['filterpy_median_us']:.1f} us "
        f"(mean {result['filterpy_mean_us']:.1f})\n"
        f"ratio median {result['ratio_median']:.2f}, mean {result['ratio_mean']:.2f} "
        f"(target <= {result['target_ratio']}): {verdict}"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
