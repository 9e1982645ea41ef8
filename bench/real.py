"""Real-vehicle accuracy on the comma2k19 RAV4 drive (issue 6), offline.

    python -m bench.real --json PATH [--data-dir DIR] [--no-daemon | --realtime | --mcap FILE]

Runs every estimator (``fusion.baselines.make_baselines`` and
``fusion.error_model.ErrorModelFilter``) over the 100 Hz stream of
:mod:`bench.comma2k19`, started from the first usable ground-truth pose, heading and
speed and using no later ground truth, and prints for each: end-point error (m and % of
distance), final heading error, RMS absolute trajectory error and the final estimated
sensor errors. Alongside, clearly labelled as references and not as estimators of ours:

- ``rear_wheels_only``: Eq. 1 dead reckoning of the rear wheel speeds;
- ``rear_wheels_raw_yaw_rate``: distance from the rear wheels, heading from the raw
  yaw-rate sensor;
- ``ground_truth_bias_cheat_floor``: as above with the yaw-rate bias the ground truth
  implies subtracted (a cheat: the practical floor);

plus the issue's reference figures and targets, and a sensor-only observability analysis
(how well a constant yaw-rate bias and a right-left wheel scale difference can be told
apart from the gyro-minus-wheels heading rate, which needs no ground truth).

Then the same drive end to end through the daemon (section ``daemon`` of the JSON;
:mod:`bench.real_daemon`): ``posd``'s Daemon on configs/comma2k19.toml with the log
replayed onto a python-can ``virtual`` bus as fast as possible (lockstep), its MCAP read
back and every estimator scored the same way; a replay of the MCAP's own sensor values
through fresh estimators from the daemon's start pose must give the MCAP's poses
(same frames -> same estimates), and the agreement with the direct offline decode above is
printed with the reasons for what differs (``DAEMON_VS_OFFLINE``). ``--realtime`` runs
the daemon at the recorded timing instead (about a minute; scored against its own
``/truth/pose``), ``--mcap FILE`` scores an existing run's file.

The implied yaw-rate bias is computed from the ground truth for the report only:
the constant b minimising the squared heading residual
sum_i (integral of (yaw_rate - b) dt - (h_i - h_0))^2 over the ground-truth samples
(velocity heading h), i.e. a least-squares line through the origin; the end-to-end value
and the quaternion-heading variants are reported alongside.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.comma2k19 import (
    ACCEL_RESOLUTION_MPS2,
    RAV4_GEOMETRY_SOURCES,
    TICK_NS,
    WHEEL_SPEED_RESOLUTION_MPS,
    YAW_RATE_RESOLUTION_RPS,
    Drive,
    load_drive,
)
from bench.trajectory_metrics import Track, TrajectoryMetrics, compare
from fusion.kinematics import arc_step, odometry_step
from fusion.types import Pose2D, SensorFrame

ISSUE_REFERENCES: dict[str, dict[str, float]] = {
    "rear_wheels_only": {"end_error_pct": 12.9, "heading_error_deg": -14.0},
    "rear_wheels_raw_yaw_rate": {"end_error_pct": 20.6, "heading_error_deg": -24.0},
    "ekf_no_bias_states_grid_tuned": {"end_error_pct": 16.7},
    "ground_truth_bias_cheat_floor": {"end_error_pct": 0.94},
}
TARGETS = {
    "error_model_end_error_pct_max": 1.5,
    "error_model_abs_heading_error_deg_max": 1.0,
    "yaw_rate_bias_tolerance_deg_s": 0.05,
}
BASELINE_ORDER = ("odometry", "odometry_gyro", "gyrodometry", "accelerometer_only")


# --- reference integrations (not estimators of ours) -------------------------------------


def integrate_rear_wheels(frames: Sequence[SensorFrame], start: Pose2D, track_m: float) -> Track:
    """Eq. 1 with the nominal track: heading and distance both from the rear wheels."""
    x, y, theta = start.x_m, start.y_m, start.theta_rad
    poses = [start]
    for frame in frames:
        x, y, theta = odometry_step(x, y, theta, frame.d_left_m, frame.d_right_m, track_m)
        poses.append(Pose2D(frame.t_ns, x, y, theta))
    return Track.from_poses(poses)


def integrate_wheels_yaw_rate(
    frames: Sequence[SensorFrame], start: Pose2D, yaw_rate_bias_rps: float = 0.0
) -> Track:
    """Distance from the rear wheels' mean, heading from (yaw rate - bias) * dt."""
    x, y, theta = start.x_m, start.y_m, start.theta_rad
    poses = [start]
    for frame in frames:
        distance = 0.5 * (frame.d_left_m + frame.d_right_m)
        dtheta = (frame.yaw_rate_rps - yaw_rate_bias_rps) * frame.dt_s
        x, y, theta = arc_step(x, y, theta, distance, dtheta)
        poses.append(Pose2D(frame.t_ns, x, y, theta))
    return Track.from_poses(poses)


# --- ground-truth implied yaw-rate bias (report only) ------------------------------------


def implied_yaw_rate_bias(drive: Drive) -> dict[str, float]:
    """Yaw-rate bias (deg/s) the ground truth implies, by four definitions (see module doc).

    ``least_squares_velocity_heading_deg_s`` is the primary figure.
    """
    frames = drive.frames
    start_ns = drive.start.t_ns
    truth = drive.truth
    t_frames = np.array([f.t_ns for f in frames], dtype=np.int64)
    integrated = np.concatenate([[0.0], np.cumsum([f.yaw_rate_rps * f.dt_s for f in frames])])
    t_int = np.concatenate([[start_ns], t_frames])
    inside = (truth.t_ns >= start_ns) & (truth.t_ns <= t_int[-1])
    t_rel = (truth.t_ns[inside] - start_ns).astype(np.float64) * 1e-9
    gyro_heading = np.interp(
        (truth.t_ns[inside] - start_ns).astype(np.float64),
        (t_int - start_ns).astype(np.float64),
        integrated,
    )
    result: dict[str, float] = {}
    for label, heading in (
        ("velocity_heading", truth.heading_rad[inside]),
        ("quaternion_heading", truth.heading_quat_rad[inside]),
    ):
        residual = gyro_heading - (heading - heading[0])
        least_squares = float(np.dot(residual, t_rel) / np.dot(t_rel, t_rel))
        end_to_end = float(residual[-1] / t_rel[-1])
        result[f"least_squares_{label}_deg_s"] = math.degrees(least_squares)
        result[f"end_to_end_{label}_deg_s"] = math.degrees(end_to_end)
    return result


# --- observability from the sensors alone ------------------------------------------------


def _fit(design: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares with standard errors from the residual scatter."""
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    residual = target - design @ coef
    dof = max(len(target) - design.shape[1], 1)
    sigma2 = float(residual @ residual) / dof
    cov = sigma2 * np.linalg.inv(design.T @ design)
    return coef, np.sqrt(np.diag(cov)), math.sqrt(sigma2)


def observability(drive: Drive, window_s: float = 1.0) -> dict[str, Any]:
    """Can a constant gyro bias be told apart from the wheels' right-left scale difference?

    The gyro sees r + b; the rear wheels see r + (k_R - k_L) v / W when their errors are
    scale factors (radius errors). Their difference d = yaw_rate - (v_R - v_L)/W cancels
    the true yaw rate r and leaves b - (k_R - k_L) v / W: a line in the speed v whose
    intercept is the bias. Fitting it on ``window_s`` means over the whole drive and over
    growing prefixes shows how much speed variation the separation needs. Sensor data
    only; the ground truth is not used. If the wheels' error were an additive speed offset
    instead of a scale, it would be indistinguishable from b without the ground truth.
    """
    track = drive.geometry.track_m
    frames = drive.frames
    per_window = max(round(window_s / frames[0].dt_s), 1)
    m = len(frames) // per_window
    yaw = np.array([f.yaw_rate_rps for f in frames[: m * per_window]])
    dl = np.array([f.d_left_m for f in frames[: m * per_window]])
    dr = np.array([f.d_right_m for f in frames[: m * per_window]])
    dt = np.array([f.dt_s for f in frames[: m * per_window]])
    diff = (yaw - (dr - dl) / (track * dt)).reshape(m, per_window).mean(axis=1)
    speed = (0.5 * (dl + dr) / dt).reshape(m, per_window).mean(axis=1)
    prefixes = []
    for seconds in (10, 15, 20, 30, 45, 60):
        count = min(int(seconds / window_s), m)
        if count < 4:
            continue
        design = np.column_stack([np.ones(count), speed[:count]])
        coef, se, _ = _fit(design, diff[:count])
        prefixes.append(
            {
                "first_s": count * window_s,
                "speed_range_mps": [float(speed[:count].min()), float(speed[:count].max())],
                "bias_deg_s": math.degrees(coef[0]),
                "bias_se_deg_s": math.degrees(se[0]),
                "right_minus_left_scale": float(-coef[1] * track),
                "right_minus_left_scale_se": float(se[1] * track),
            }
        )
    design = np.column_stack([np.ones(m), speed])
    coef, se, sigma = _fit(design, diff)
    duration_s = m * window_s
    distance_m = float(np.sum(0.5 * (dl + dr)))
    bias_only = float(np.mean(diff))
    scale_only = float(np.dot(diff, speed) / np.dot(speed, speed))
    return {
        "window_s": window_s,
        "n_windows": m,
        "speed_mean_mps": float(speed.mean()),
        "speed_std_mps": float(speed.std()),
        "speed_range_mps": [float(speed.min()), float(speed.max())],
        "residual_std_deg_s": math.degrees(sigma),
        # correlation of the b and dk estimates: -mean(v) / rms(v) for the design [1, v]
        "correlation_intercept_slope": float(
            -speed.mean() / math.sqrt(float(np.mean(speed * speed)))
        ),
        "fit_bias_plus_scale": {
            "bias_deg_s": math.degrees(coef[0]),
            "bias_se_deg_s": math.degrees(se[0]),
            "right_minus_left_scale": float(-coef[1] * track),
            "right_minus_left_scale_se": float(se[1] * track),
        },
        # What the fit leaves of the heading at the end (1 sigma), by either sensor: the
        # gyro integrated with the fitted bias over the drive, or the wheels with the
        # fitted right-left scale over its distance. The two errors are the same error
        # seen twice (correlation above), so together they know no better than either.
        "heading_sigma_at_end_from_gyro_deg": math.degrees(se[0]) * duration_s,
        "heading_sigma_at_end_from_wheels_deg": math.degrees(se[1] * distance_m),
        "fit_bias_only_deg_s": math.degrees(bias_only),
        "fit_scale_only_right_minus_left": float(-scale_only * track),
        "growing_prefixes": prefixes,
    }


# --- estimators --------------------------------------------------------------------------


def _construct(factory: Callable[..., Any], *args: Any, start: Pose2D, speed: float) -> Any:
    """Call ``factory(*args, start=..., start_speed_mps=...)`` with whichever of those
    keywords it accepts."""
    import inspect

    try:
        parameters = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        parameters = {}  # type: ignore[assignment]
    kwargs: dict[str, Any] = {}
    if "start" in parameters:
        kwargs["start"] = start
    for name in ("start_speed_mps", "speed_mps", "initial_speed_mps"):
        if name in parameters:
            kwargs[name] = speed
    return factory(*args, **kwargs)


def _sensor_errors(output: Any) -> dict[str, float]:
    names = getattr(output, "error_names", None)
    values = getattr(output, "error_estimates", None)
    if names is None or values is None:
        return {}
    errors = {str(n): float(v) for n, v in zip(names, np.asarray(values).ravel(), strict=True)}
    for name, value in list(errors.items()):
        if name.endswith("_rps"):  # rates also in deg/s, the unit of the issue's figures
            errors[name[: -len("_rps")] + "_deg_s"] = math.degrees(value)
    return errors


def _yaw_rate_bias_deg_s(errors: dict[str, float]) -> float | None:
    """The estimated gyro (yaw-rate) bias in deg/s, whatever the estimator calls it."""
    for name, value in errors.items():
        if name.endswith("_deg_s") and "bias" in name and ("gyro" in name or "yaw" in name):
            return value
    return None


def self_reported_sigma(output: Any) -> dict[str, float]:
    """The filter's own final 1-sigma (:func:`state_sigma` of its covariance): heading
    (deg), position (m, the larger axis of the x/y ellipse) and yaw-rate bias (deg/s);
    {} for an estimator without a covariance."""
    names = getattr(output, "state_names", None)
    if getattr(output, "covariance", None) is None or names is None:
        return {}
    return state_sigma(
        {
            "pose_covariance": list(output.pose_covariance),
            "covariance_diagonal": dict(zip(names, output.covariance_diagonal, strict=True)),
        }
    )


def check_targets(model: dict[str, Any] | None, implied_bias: float) -> dict[str, Any]:
    """The issue's targets (:data:`TARGETS`) with the error model's ``measured`` values
    and whether each was ``met`` (both None without an error model)."""
    check: dict[str, Any] = dict(TARGETS)
    if model is None:
        check["measured"] = check["met"] = None
        return check
    bias = _yaw_rate_bias_deg_s(model["sensor_errors"])
    bias_error = None if bias is None else bias - implied_bias
    check["measured"] = {
        "end_error_pct": model["end_error_pct"],
        "heading_error_deg": model["heading_error_deg"],
        "yaw_rate_bias_error_deg_s": bias_error,
    }
    check["met"] = {
        "end_error_pct": model["end_error_pct"] <= TARGETS["error_model_end_error_pct_max"],
        "heading_error_deg": abs(model["heading_error_deg"])
        <= TARGETS["error_model_abs_heading_error_deg_max"],
        "yaw_rate_bias_error_deg_s": bias_error is not None
        and abs(bias_error) <= TARGETS["yaw_rate_bias_tolerance_deg_s"],
    }
    return check


def state_sigma(state: dict[str, Any] | None) -> dict[str, float]:
    """:func:`self_reported_sigma` from a decoded ``/estimate/state`` (its
    ``pose_covariance``: x, y, heading, row-major; ``covariance_diagonal``)."""
    if not state:
        return {}
    out: dict[str, float] = {}
    pose = state.get("pose_covariance") or []
    if len(pose) == 9:
        block = np.array([[pose[0], pose[1]], [pose[3], pose[4]]], dtype=np.float64)
        out["heading_deg"] = math.degrees(math.sqrt(max(float(pose[8]), 0.0)))
        out["position_m"] = math.sqrt(max(float(np.linalg.eigvalsh(block).max()), 0.0))
    variance = (state.get("covariance_diagonal") or {}).get("gyro_bias_residual_rps")
    if variance is not None:
        out["yaw_rate_bias_deg_s"] = math.degrees(math.sqrt(max(float(variance), 0.0)))
    return out


def run_estimator(
    estimator: Any, drive: Drive
) -> tuple[Track, dict[str, float], float, dict[str, float]]:
    """Step ``estimator`` through the drive; returns its track, final sensor errors,
    wall time (s) and its own final 1-sigma (:func:`self_reported_sigma`). A step returns
    a Pose2D or an object with a ``.pose``."""
    poses = [drive.start]
    output: Any = None
    began = time.perf_counter()
    for frame in drive.frames:
        output = estimator.step(frame)
        pose = getattr(output, "pose", output)
        poses.append(pose)
    elapsed = time.perf_counter() - began
    return Track.from_poses(poses), _sensor_errors(output), elapsed, self_reported_sigma(output)


def error_model_params(overrides: dict[str, Any] | None = None) -> Any:
    """The error model's settings for this car: its defaults with only the sensor
    resolution changed (issue 6), plus ``overrides`` (diagnostics only)."""
    error_model = importlib.import_module("fusion.error_model")
    settings: dict[str, Any] = dict(VEHICLE_PARAMS)
    settings.update(overrides or {})
    return error_model.ErrorModelParams(**settings)


VEHICLE_PARAMS: dict[str, float] = {
    # Sensor resolutions (the only settings issue 6 lets change besides geometry), from
    # the DBC: a reported speed step times the 10 ms tick is this car's distance
    # resolution; YAW_RATE steps 0.244 deg/s, ACCEL_X/Y 0.03589 m/s^2.
    "wheel_resolution_m": WHEEL_SPEED_RESOLUTION_MPS * TICK_NS * 1e-9,
    "gyro_resolution_rps": math.radians(0.244),
    "accel_resolution_mps2": 0.03589,
    # No anti-alias filter or prefilter of ours in front: the only lag is the half
    # period (~6 ms) by which an 83 Hz frame, held to the 100 Hz tick, is old on average.
    "gyro_delay_s": 0.006,
    "accel_delay_s": 0.006,
}


def make_estimators(drive: Drive) -> tuple[dict[str, Any], dict[str, str]]:
    """The lead's estimators, started from the drive's start; and why any is missing."""
    estimators: dict[str, Any] = {}
    missing: dict[str, str] = {}
    speed = drive.start_speed_mps
    try:
        baselines = importlib.import_module("fusion.baselines")
        made = _construct(baselines.make_baselines, drive.geometry, start=drive.start, speed=speed)
        for name in BASELINE_ORDER:
            if name in made:
                estimators[name] = made[name]
        for name, estimator in made.items():
            estimators.setdefault(name, estimator)
    except ImportError as exc:
        for name in BASELINE_ORDER:
            missing[name] = f"fusion.baselines not importable: {exc}"
    try:
        error_model = importlib.import_module("fusion.error_model")
        estimators["error_model"] = _construct(
            error_model.ErrorModelFilter,
            drive.geometry,
            error_model_params(),
            start=drive.start,
            speed=speed,
        )
    except ImportError as exc:
        missing["error_model"] = f"fusion.error_model not importable: {exc}"
    return estimators, missing


def _set_start_speed(estimator: Any, speed_mps: float) -> bool:
    """Diagnostic only: start the filter's accelerometer speed solution at the known start
    speed (the issue allows the start speed; ErrorModelFilter has no argument for it)."""
    state = getattr(estimator, "state", None)
    solutions = getattr(state, "solutions", None)
    if state is None or solutions is None or not hasattr(solutions, "v_a"):
        return False
    estimator.state = state._replace(solutions=solutions._replace(v_a=speed_mps))
    return True


DIAGNOSTICS: dict[str, tuple[str, dict[str, Any], bool]] = {
    "library_defaults": (
        "ErrorModelParams() untouched (the robot's wheel resolution)",
        {"wheel_resolution_m": None},
        False,
    ),
    "start_speed": (
        "as error_model, with the accelerometer speed solution started at the ground-truth "
        "start speed by the harness (the filter now starts it from the first wheel speed "
        "itself, so this should equal error_model)",
        {},
        True,
    ),
    "start_speed_road_accelerometer": (
        "start_speed, plus accelerometer error levels of a road vehicle chosen from road "
        "design figures, not from this run: lateral_sigma 0.25 m/s^2 = g x 2.5% cross-slope "
        "(normal crown 1.5-2.5%), accel_bias_rw 0.05 m/s^2/sqrt(s) = g x a 2% grade change "
        "over ~15 s",
        {"lateral_sigma_mps2": 0.25, "accel_bias_rw": 0.05},
        True,
    ),
    "start_speed_eq11_only": (
        "start_speed with the accelerometer aids made uninformative (lateral aid off, "
        "accelerometer noise density 10 m/s^2/sqrt(Hz)): what Eq. 11 alone gives",
        {"lateral_aid": False, "accel_noise_density": 10.0, "accel_bias_rw": 1.0},
        True,
    ),
}


def run_diagnostics(drive: Drive, truth: Track, implied_bias: float) -> dict[str, Any]:
    """Error-model variants that explain its result; not results of ours (see DIAGNOSTICS)."""
    try:
        error_model = importlib.import_module("fusion.error_model")
    except ImportError as exc:
        return {"unavailable": str(exc)}
    results: dict[str, Any] = {}
    for name, (description, overrides, start_speed) in DIAGNOSTICS.items():
        settings = {k: v for k, v in overrides.items() if v is not None}
        if any(v is None for v in overrides.values()):
            params = error_model.ErrorModelParams(**settings)
        else:
            params = error_model_params(settings)
        estimator = error_model.ErrorModelFilter(drive.geometry, params, start=drive.start)
        if start_speed and not _set_start_speed(estimator, drive.start_speed_mps):
            results[name] = {"description": description, "unavailable": "no v_a to set"}
            continue
        counts: dict[str, list[int]] = {}
        poses = [drive.start]
        output: Any = None
        for frame in drive.frames:
            output = estimator.step(frame)
            poses.append(output.pose)
            for status in getattr(output, "statuses", ()):
                tally = counts.setdefault(status.source, [0, 0])
                tally[0] += 1
                tally[1] += int(bool(status.rejected))
        metrics = compare(Track.from_poses(poses), truth)
        errors = _sensor_errors(output)
        bias = _yaw_rate_bias_deg_s(errors)
        results[name] = {
            "description": description,
            **_metrics_dict(metrics),
            "sensor_errors": errors,
            "yaw_rate_bias_error_deg_s": None if bias is None else bias - implied_bias,
            "updates_made_rejected": counts,
        }
    return results


# --- report ------------------------------------------------------------------------------


def _metrics_dict(metrics: TrajectoryMetrics) -> dict[str, float]:
    return {
        "end_error_m": metrics.end_error_m,
        "end_error_pct": metrics.end_error_pct,
        "heading_error_deg": metrics.heading_error_deg,
        "ate_rms_m": metrics.ate_rms_m,
    }


def evaluate(drive: Drive, diagnostics: bool = True, sensitivity: bool = True) -> dict[str, Any]:
    truth = Track.from_poses(drive.truth.poses())
    implied = implied_yaw_rate_bias(drive)
    implied_bias = implied["least_squares_velocity_heading_deg_s"]

    references: dict[str, Any] = {}
    reference_tracks = {
        "rear_wheels_only": integrate_rear_wheels(
            drive.frames, drive.start, drive.geometry.track_m
        ),
        "rear_wheels_raw_yaw_rate": integrate_wheels_yaw_rate(drive.frames, drive.start),
        "ground_truth_bias_cheat_floor": integrate_wheels_yaw_rate(
            drive.frames, drive.start, math.radians(implied_bias)
        ),
    }
    distance = None
    for name, track in reference_tracks.items():
        metrics = compare(track, truth)
        distance = metrics.distance_m
        references[name] = {"measured": _metrics_dict(metrics), "issue": ISSUE_REFERENCES[name]}
    references["ekf_no_bias_states_grid_tuned"] = {
        "measured": None,
        "issue": ISSUE_REFERENCES["ekf_no_bias_states_grid_tuned"],
        "note": "not re-run here (it was tuned over a grid against the ground truth)",
    }

    estimators, missing = make_estimators(drive)
    results: dict[str, Any] = {}
    for name, estimator in estimators.items():
        track, errors, elapsed, sigma = run_estimator(estimator, drive)
        metrics = compare(track, truth)
        results[name] = {
            **_metrics_dict(metrics),
            "sensor_errors": errors,
            "wall_time_s": elapsed,
        }
        if sigma:
            results[name]["self_reported_sigma"] = sigma

    target_check = check_targets(results.get("error_model"), implied_bias)

    return {
        "distance_m": distance,
        "implied_yaw_rate_bias_deg_s": implied_bias,
        "estimators": results,
        "references": references,
        "targets": target_check,
        "unavailable": missing,
        "implied_yaw_rate_bias_detail": implied,
        "observability": observability(drive),
        "error_model_params_changed": VEHICLE_PARAMS,
        "diagnostics": run_diagnostics(drive, truth, implied_bias) if diagnostics else {},
        "start_row_sensitivity": start_row_sensitivity(drive) if sensitivity else {},
        "start": {
            "t_ns": drive.start.t_ns,
            "x_m": drive.start.x_m,
            "y_m": drive.start.y_m,
            "heading_deg": math.degrees(drive.start.theta_rad),
            "speed_mps": drive.start_speed_mps,
            "ground_truth_row": drive.start_index,
        },
        "frames": len(drive.frames),
        "geometry": {
            "wheelbase_m": drive.geometry.wheelbase_m,
            "track_m": drive.geometry.track_m,
            "accel_lever_arm_m": drive.geometry.accel_lever_arm_m,
            "sources": RAV4_GEOMETRY_SOURCES,
        },
        "sensor_resolution": {
            "wheel_speed_mps": WHEEL_SPEED_RESOLUTION_MPS,
            "yaw_rate_rps": YAW_RATE_RESOLUTION_RPS,
            "accel_mps2": ACCEL_RESOLUTION_MPS2,
        },
    }


def _sigma_line(sigma: dict[str, float], source: str) -> str:
    """The report line of a :func:`state_sigma` result."""
    return (
        f"  the filter's own 1-sigma at the end{source}: heading "
        f"{sigma.get('heading_deg', math.nan):.2f} deg, position "
        f"{sigma.get('position_m', math.nan):.2f} m, yaw-rate bias "
        f"{sigma.get('yaw_rate_bias_deg_s', math.nan):.3f} deg/s"
    )


def _row(name: str, m: dict[str, Any], extra: str = "") -> str:
    return (
        f"  {name:<34s} {m['end_error_m']:9.2f} {m['end_error_pct']:8.2f} "
        f"{m['heading_error_deg']:9.2f} {m['ate_rms_m']:9.2f}  {extra}"
    )


def print_report(report: dict[str, Any], out: Any = None) -> None:
    def say(text: str = "") -> None:
        print(text, file=out if out is not None else sys.stdout)

    say(
        f"comma2k19 RAV4 drive: {report['frames']} frames at 100 Hz, "
        f"{report['distance_m']:.1f} m (ground truth), start speed "
        f"{report['start']['speed_mps']:.2f} m/s"
    )
    say(
        f"implied yaw-rate bias (ground truth, report only): "
        f"{report['implied_yaw_rate_bias_deg_s']:+.4f} deg/s "
        + ", ".join(f"{k}={v:+.4f}" for k, v in report["implied_yaw_rate_bias_detail"].items())
    )
    header = f"  {'':<34s} {'end m':>9s} {'end %':>8s} {'head deg':>9s} {'ATE m':>9s}"
    say("\nReferences (not estimators of ours; issue figures in brackets):")
    say(header)
    for name, ref in report["references"].items():
        issue = ref["issue"]
        bracket = "[issue " + ", ".join(f"{k}={v}" for k, v in issue.items()) + "]"
        if ref["measured"] is None:
            say(f"  {name:<34s} {'-':>9s} {'-':>8s} {'-':>9s} {'-':>9s}  {bracket} {ref['note']}")
        else:
            say(_row(name, ref["measured"], bracket))
    say("\nEstimators:")
    say(header + "  final sensor errors")
    for name, result in report["estimators"].items():
        errors = ", ".join(f"{k}={v:+.5g}" for k, v in result["sensor_errors"].items())
        say(_row(name, result, errors or "(none estimated)"))
    for name, reason in report["unavailable"].items():
        say(f"  {name:<34s} NOT RUN: {reason}")
    targets = report["targets"]
    say(
        f"\nTargets (error model): end <= {targets['error_model_end_error_pct_max']}% of "
        f"distance, |heading| <= {targets['error_model_abs_heading_error_deg_max']} deg, "
        f"bias within {targets['yaw_rate_bias_tolerance_deg_s']} deg/s of implied"
    )
    if targets["measured"] is None:
        say("  not evaluated: no error model")
    else:
        for key, met in targets["met"].items():
            verdict = "MET" if met else "MISSED"
            say(f"  {key:<20s} measured {targets['measured'][key]!s:<24s} {verdict}")
        sigma = report["estimators"].get("error_model", {}).get("self_reported_sigma")
        if sigma:
            say(
                _sigma_line(sigma, "")
                + f" (the targets ask for {targets['error_model_abs_heading_error_deg_max']} "
                f"deg and {targets['yaw_rate_bias_tolerance_deg_s']} deg/s)"
            )
    diagnostics = report.get("diagnostics") or {}
    if diagnostics:
        say("\nError-model diagnostics (variants that explain the result; not results):")
        say(header + "  bias err deg/s  Eq.12 rejected/made")
        for name, result in diagnostics.items():
            if "end_error_m" not in result:
                say(f"  {name:<34s} NOT RUN: {result.get('unavailable')}")
                continue
            bias_error = result["yaw_rate_bias_error_deg_s"]
            position = result["updates_made_rejected"].get("odometry_accelerometer_position")
            extra = f"{bias_error:+.3f}" if bias_error is not None else "-"
            if position:
                extra += f"  {position[1]}/{position[0]}"
            say(_row(name, result, extra))
            say(f"      {result['description']}")
    sensitivity = report.get("start_row_sensitivity") or {}
    if sensitivity.get("rows"):
        say(
            "\nStart-row sensitivity (each start uses only its own ground-truth row; "
            "tick phase vs the first wheel frame):"
        )
        say(
            f"  {'row':>4s} {'phase ms':>8s}  error model: {header.strip()}  bias deg/s"
            "  | odometry end %, head deg"
        )
        for item in sensitivity["rows"]:
            em, odo = item["error_model"], item["odometry"]
            bias = em["yaw_rate_bias_deg_s"]
            say(
                f"  {item['row']:>4d} {item['tick_phase_ms']:8.2f}  {em['end_error_m']:9.2f} "
                f"{em['end_error_pct']:8.2f} {em['heading_error_deg']:9.2f} {em['ate_rms_m']:9.2f}"
                f"  {bias if bias is None else f'{bias:+.3f}'}  | {odo['end_error_pct']:.2f}, "
                f"{odo['heading_error_deg']:+.2f}"
            )
        say(
            f"  error model range: end {sensitivity['error_model_end_error_pct_range']} %, "
            f"heading {sensitivity['error_model_heading_error_deg_range']} deg"
        )
    obs = report["observability"]
    fit = obs["fit_bias_plus_scale"]
    say(
        "\nObservability (sensors only): gyro - wheel heading rate = b - dk v / W over "
        f"{obs['n_windows']} x {obs['window_s']} s, speed {obs['speed_range_mps'][0]:.1f}-"
        f"{obs['speed_range_mps'][1]:.1f} m/s (std {obs['speed_std_mps']:.2f}), residual std "
        f"{obs['residual_std_deg_s']:.3f} deg/s"
    )
    say(
        f"  b = {fit['bias_deg_s']:+.4f} +- {fit['bias_se_deg_s']:.4f} deg/s, "
        f"dk (right-left scale) = {fit['right_minus_left_scale']:+.5f} +- "
        f"{fit['right_minus_left_scale_se']:.5f}; if the wheels were perfect b = "
        f"{obs['fit_bias_only_deg_s']:+.4f} deg/s; correlation of the b and dk estimates "
        f"{obs['correlation_intercept_slope']:+.3f}"
    )
    say(
        "  what this fit leaves of the heading at the end (1 sigma): "
        f"{obs['heading_sigma_at_end_from_gyro_deg']:.2f} deg by the gyro with its fitted bias, "
        f"{obs['heading_sigma_at_end_from_wheels_deg']:.2f} deg by the wheels with their fitted "
        "scale difference"
    )
    for prefix in obs["growing_prefixes"]:
        say(
            f"  first {prefix['first_s']:4.0f} s (v {prefix['speed_range_mps'][0]:.1f}-"
            f"{prefix['speed_range_mps'][1]:.1f}): b = {prefix['bias_deg_s']:+.4f} +- "
            f"{prefix['bias_se_deg_s']:.4f} deg/s, dk = {prefix['right_minus_left_scale']:+.5f}"
            f" +- {prefix['right_minus_left_scale_se']:.5f}"
        )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.real", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--json", type=Path, required=True, help="write the report here")
    parser.add_argument("--data-dir", type=Path, default=None, help="comma2k19 directory")
    parser.add_argument(
        "--no-diagnostics", action="store_true", help="skip the error-model diagnostic variants"
    )
    daemon = parser.add_mutually_exclusive_group()
    daemon.add_argument(
        "--no-daemon", action="store_true", help="offline decode only (skip the daemon run)"
    )
    daemon.add_argument(
        "--realtime",
        action="store_true",
        help="run the daemon at the recorded timing (about a minute) instead of lockstep",
    )
    daemon.add_argument(
        "--mcap", type=Path, default=None, help="score this daemon MCAP instead of running one"
    )
    args = parser.parse_args(argv)
    drive = load_drive(args.data_dir)
    report = evaluate(drive, diagnostics=not args.no_diagnostics)
    print_report(report)
    if not args.no_daemon:
        report["daemon"] = evaluate_daemon(
            drive, report, realtime=args.realtime, mcap=args.mcap, data_dir=args.data_dir
        )
        print_daemon_report(report["daemon"])
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2, sort_keys=False) + "\n")
    print(f"\nwrote {args.json}")
    return 0


# --- the daemon path (issue 6: the same code path as on a robot) ---------------------------

DAEMON_VS_OFFLINE = (
    "Both paths hold each CAN frame to the 100 Hz tick and integrate the held wheel speeds "
    "over the tick ([prefilter] is off for this car, see the config), but their frames are "
    "not identical: (1) tick grid: the lockstep daemon ticks from the log's first can0 "
    "frame, the offline stream from ground-truth row 1, 2.6 ms out of phase, so a frame "
    "that lands between the two grids is held one tick longer on one path than on the "
    "other; (2) the daemon sees one sample per tick: when jitter puts two frames of a "
    "message into one tick the first is skipped, the offline decode integrates every "
    "frame; (3) start: the daemon starts from ground-truth row 0 moved on by the first "
    "wheel speed to its first tick (services.truth), the offline stream exactly at row 1; "
    "(4) the daemon's stream starts 1-2 ticks earlier and ends past the last ground-truth "
    "row (scored only up to it, as offline). The inputs then differ by millimetres of "
    "wheel distance and < 0.1 deg of integrated yaw rate (input_difference); the "
    "baselines follow them smoothly, the error model amplifies them: started one to seven "
    "ticks later on the daemon's own frames (start_tick_sensitivity) or from another "
    "ground-truth row offline (start_row_sensitivity) it spreads as widely, so its "
    "daemon-vs-offline difference is that of two draws from the same wide spread."
)
DAEMON_TOLERANCE = {
    "end_error_pct_abs": 0.5,
    "heading_error_deg_abs": 0.5,
    "ate_rms_m_abs": 3.0,
    "yaw_rate_bias_deg_s_abs": 0.05,
}
"""how closely the daemon path must reproduce the offline one (absolute differences of
each metric, per estimator; the bias for the error model): stated before comparing, from
the input differences above (a few ms of a 60 s drive at 8-20 m/s), and checked by
tests/test_real_daemon.py"""


def start_row_sensitivity(
    drive: Drive, rows: Sequence[int] = tuple(range(1, 13))
) -> dict[str, Any]:
    """The error model (and rear-wheel odometry, for scale) started from each of the
    ground-truth ``rows`` instead of the first usable one: how much of a result is the
    start (its pose and the tick grid's phase against the CAN frames). Each start uses
    only its own row; scoring as everywhere else."""
    from bench.comma2k19 import build_frames

    error_model = importlib.import_module("fusion.error_model")
    baselines = importlib.import_module("fusion.baselines")
    truth = Track.from_poses(drive.truth.poses())
    gt = drive.truth
    first_can_ns = round(float(drive.signals.wheel_t_s[0]) * 1e9)
    out: dict[str, Any] = {"rows": []}
    for row in rows:
        if row >= len(gt.t_ns) - 2 or gt.t_s[row] < drive.truth.t_s[drive.start_index]:
            continue
        start_ns = int(gt.t_ns[row])
        n_ticks = len(drive.frames) - round((start_ns - drive.start.t_ns) / TICK_NS)
        frames = build_frames(drive.signals, start_ns, n_ticks)
        start = Pose2D(
            start_ns, float(gt.east_m[row]), float(gt.north_m[row]), float(gt.heading_rad[row])
        )
        model = error_model.ErrorModelFilter(drive.geometry, error_model_params(), start=start)
        odometry = baselines.make_baselines(drive.geometry, start=start)["odometry"]
        poses, odo = [start], [start]
        output: Any = None
        for frame in frames:
            output = model.step(frame)
            poses.append(output.pose)
            odo.append(odometry.step(frame))
        metrics = compare(Track.from_poses(poses), truth)
        odo_metrics = compare(Track.from_poses(odo), truth)
        errors = _sensor_errors(output)
        out["rows"].append(
            {
                "row": row,
                "tick_phase_ms": ((start_ns - first_can_ns) % TICK_NS) / 1e6,
                "error_model": {
                    **_metrics_dict(metrics),
                    "yaw_rate_bias_deg_s": _yaw_rate_bias_deg_s(errors),
                },
                "odometry": _metrics_dict(odo_metrics),
            }
        )
    for key in ("end_error_pct", "heading_error_deg"):
        values = [r["error_model"][key] for r in out["rows"]]
        out[f"error_model_{key}_range"] = [min(values), max(values)] if values else None
        values = [r["odometry"][key] for r in out["rows"]]
        out[f"odometry_{key}_range"] = [min(values), max(values)] if values else None
    return out


def input_difference(drive: Drive, daemon_frames: Sequence[SensorFrame]) -> dict[str, float]:
    """How far the daemon's frames are from the offline decode's: the largest difference
    of cumulative left/right wheel distance (m), of wheel heading (right - left) / track
    (deg) and of integrated yaw rate (deg), on the offline ticks both streams cover."""

    def cumulative(frames: Sequence[SensorFrame]) -> tuple[np.ndarray, ...]:
        t = np.array([f.t_ns for f in frames], dtype=np.float64)
        left = np.cumsum([f.d_left_m for f in frames])
        right = np.cumsum([f.d_right_m for f in frames])
        yaw = np.cumsum([f.yaw_rate_rps * f.dt_s for f in frames])
        return t, left, right, yaw

    ta, la, ra, ya = cumulative(daemon_frames)
    tb, lb, rb, yb = cumulative(drive.frames)
    grid = tb[(tb >= max(ta[0], tb[0])) & (tb <= min(ta[-1], tb[-1]))]

    def rel(t: np.ndarray, x: np.ndarray) -> np.ndarray:
        values: np.ndarray = np.interp(grid, t, x) - np.interp(grid[0], t, x)
        return values

    track = drive.geometry.track_m
    left = rel(ta, la) - rel(tb, lb)
    right = rel(ta, ra) - rel(tb, rb)
    yaw = rel(ta, ya) - rel(tb, yb)
    return {
        "left_distance_m_max": float(np.max(np.abs(left))),
        "right_distance_m_max": float(np.max(np.abs(right))),
        "wheel_heading_deg_max": math.degrees(float(np.max(np.abs(right - left))) / track),
        "wheel_heading_deg_end": math.degrees(float(right[-1] - left[-1]) / track),
        "yaw_rate_heading_deg_max": math.degrees(float(np.max(np.abs(yaw)))),
        "yaw_rate_heading_deg_end": math.degrees(float(yaw[-1])),
        "ticks_compared": float(len(grid)),
    }


AGREEMENT_CHECKED = ("odometry", "odometry_gyro", "gyrodometry", "error_model")
"""estimators whose daemon result is held to DAEMON_TOLERANCE (accelerometer_only is
reported only: started at 0 m/s on a moving car it diverges, and its heading a_y / v
amplifies any input difference)"""


def daemon_start_tick_sensitivity(
    drive: Drive,
    run: Any,
    frames: Sequence[SensorFrame],
    truth_file: Path,
    geometry: Any,
    fusion_doc: dict[str, Any],
    ticks: Sequence[int] = tuple(range(8)),
) -> dict[str, Any]:
    """The error model on the daemon's own frames, started at its k-th fused tick with
    the daemon's start rule (services.truth: the latest row at or before it, moved on by
    that tick's wheel speed) for each k in ``ticks``: k = 0 is the daemon's run."""
    from bench import real_daemon

    error_model = importlib.import_module("fusion.error_model")
    params = error_model.ErrorModelParams(**fusion_doc)
    truth = Track.from_poses(drive.truth.poses())
    rows: list[dict[str, Any]] = []
    for k in ticks:
        start = real_daemon.daemon_start_pose(run, truth_file, k)
        model = error_model.ErrorModelFilter(geometry, params, start=start)
        poses = [start]
        output: Any = None
        for frame in frames[k:]:
            output = model.step(frame)
            poses.append(output.pose)
        metrics = compare(Track.from_poses(poses), truth)
        rows.append(
            {
                "tick": k,
                **_metrics_dict(metrics),
                "yaw_rate_bias_deg_s": _yaw_rate_bias_deg_s(_sensor_errors(output)),
            }
        )
    out: dict[str, Any] = {"rows": rows}
    for key in ("end_error_pct", "heading_error_deg"):
        values = [r[key] for r in rows]
        out[f"{key}_range"] = [min(values), max(values)]
    return out


def _fusion_table() -> dict[str, Any]:
    import tomllib

    from bench.real_daemon import CONFIG

    with CONFIG.open("rb") as fh:
        return dict(tomllib.load(fh).get("fusion", {}))


def _daemon_track(start: Pose2D, poses: Sequence[Pose2D]) -> Track:
    return Track.from_poses([start, *poses])


def evaluate_daemon(
    drive: Drive,
    offline: dict[str, Any] | None,
    *,
    realtime: bool = False,
    mcap: Path | None = None,
    data_dir: Path | None = None,
    duration_s: float = 60.0,
    overrides: dict[str, str] | None = None,
    sensitivity: bool = True,
) -> dict[str, Any]:
    """Run (or read) the daemon on the drive and score it; see the module doc.
    ``duration_s``/``overrides``: a shorter run or other ``POSD_*`` settings (tests)."""
    from bench import real_daemon
    from bench.comma2k19 import data_dir as comma_dir
    from fusion.types import VehicleGeometry

    truth_file = comma_dir(data_dir) / "ground_truth_ecef.csv"
    summary = None
    began = time.perf_counter()
    with real_daemon.temporary_out_dir() as out:
        if mcap is None:
            summary, path = real_daemon.run_daemon(
                out, realtime=realtime, duration_s=duration_s, overrides=overrides
            )
        else:
            path = mcap
        run_s = time.perf_counter() - began
        run = real_daemon.read_run(path)
    lockstep = run.metadata.get("posd", {}).get("config_json", "")
    lockstep_run = '"lockstep": true' in lockstep or '"lockstep":true' in lockstep
    config_doc = json.loads(lockstep) if lockstep else {}
    fusion_doc = dict(config_doc.get("fusion") or _fusion_table())
    vehicle = config_doc.get("vehicle") or {}
    geometry = (
        VehicleGeometry(
            wheelbase_m=vehicle["wheelbase_m"],
            track_m=vehicle["track_m"],
            accel_lever_arm_m=vehicle["accel_lever_arm_m"],
        )
        if vehicle
        else drive.geometry
    )
    if lockstep_run:
        start = real_daemon.daemon_start_pose(run, truth_file)
        truth = Track.from_poses(drive.truth.poses())
        scored_against = "ground-truth rows (the log's clock = the lockstep ticks)"
    else:
        # a real-time run's ticks are the daemon's monotonic clock: score against the
        # /truth/pose it logged at each tick (the ground truth at the tick's log time)
        if len(run.truth) < 2:
            raise real_daemon.DaemonRunError(f"{path}: no /truth/pose to score against")
        if run.start is None:
            raise real_daemon.DaemonRunError(f"{path}: no /estimate/start")
        start = run.start
        truth = Track.from_poses(run.truth)
        scored_against = "/truth/pose of the run (the ground truth at each tick's log time)"
    implied_bias = implied_yaw_rate_bias(drive)["least_squares_velocity_heading_deg_s"]
    results: dict[str, Any] = {}
    for name in (*BASELINE_ORDER, "error_model"):
        poses = run.poses.get(name)
        if not poses:
            continue
        metrics = compare(_daemon_track(start, poses), truth)
        errors: dict[str, float] = {}
        if name == "error_model":
            errors = dict(run.sensor_errors)
            for key, value in list(errors.items()):
                if key.endswith("_rps"):
                    errors[key[: -len("_rps")] + "_deg_s"] = math.degrees(value)
        results[name] = {**_metrics_dict(metrics), "sensor_errors": errors}
    # same frames -> same estimates: the MCAP's sensor values through fresh estimators
    replay_check: dict[str, Any] = {}
    inputs: dict[str, float] = {}
    start_ticks: dict[str, Any] = {}
    if lockstep_run:
        frames = real_daemon.frames_from_sensors(run)
        replayed, replayed_errors = real_daemon.replay_estimators(
            frames, start, geometry, fusion_doc
        )
        for name, poses in replayed.items():
            replay_check[name] = real_daemon.max_pose_difference(poses, run.poses.get(name, []))
        replay_check["error_model_sensor_errors_equal"] = replayed_errors == run.sensor_errors
        inputs = input_difference(drive, frames)
        if sensitivity:
            start_ticks = daemon_start_tick_sensitivity(
                drive, run, frames, truth_file, geometry, fusion_doc
            )
    # /truth/pose against the ENU ground truth (lockstep: interpolated rows at tick times)
    truth_check: dict[str, Any] = {"n": len(run.truth)}
    if lockstep_run and run.truth:
        rows = Track.from_poses(drive.truth.poses())
        inside = [p for p in run.truth if rows.t_ns[0] <= p.t_ns <= rows.t_ns[-1]]
        at = rows.at(np.array([p.t_ns for p in inside], dtype=np.int64))
        truth_check["max_position_difference_m"] = float(
            np.max(np.hypot(at.x_m - [p.x_m for p in inside], at.y_m - [p.y_m for p in inside]))
        )
        truth_check["max_heading_difference_rad"] = float(
            np.max(
                np.abs(
                    np.remainder(
                        at.theta_rad - [p.theta_rad for p in inside] + math.pi, 2 * math.pi
                    )
                    - math.pi
                )
            )
        )
    agreement: dict[str, Any] = {}
    if offline is not None and lockstep_run:
        for name, result in results.items():
            reference = offline["estimators"].get(name)
            if reference is None:
                continue
            delta = {
                key: result[key] - reference[key]
                for key in ("end_error_m", "end_error_pct", "heading_error_deg", "ate_rms_m")
            }
            within = {
                "end_error_pct": abs(delta["end_error_pct"])
                <= DAEMON_TOLERANCE["end_error_pct_abs"],
                "heading_error_deg": abs(delta["heading_error_deg"])
                <= DAEMON_TOLERANCE["heading_error_deg_abs"],
                "ate_rms_m": abs(delta["ate_rms_m"]) <= DAEMON_TOLERANCE["ate_rms_m_abs"],
            }
            if name == "error_model":
                ours = _yaw_rate_bias_deg_s(result["sensor_errors"])
                theirs = _yaw_rate_bias_deg_s(reference["sensor_errors"])
                if ours is not None and theirs is not None:
                    delta["yaw_rate_bias_deg_s"] = ours - theirs
                    within["yaw_rate_bias_deg_s"] = (
                        abs(ours - theirs) <= DAEMON_TOLERANCE["yaw_rate_bias_deg_s_abs"]
                    )
            item: dict[str, Any] = {"delta": delta, "within_tolerance": within}
            spread = offline.get("start_row_sensitivity") or {}
            if name == "error_model" and spread.get("error_model_end_error_pct_range"):
                # the offline result's own spread over start rows (pose + tick phase)
                in_spread = {}
                for key, tol in (
                    ("end_error_pct", DAEMON_TOLERANCE["end_error_pct_abs"]),
                    ("heading_error_deg", DAEMON_TOLERANCE["heading_error_deg_abs"]),
                ):
                    low, high = spread[f"error_model_{key}_range"]
                    in_spread[key] = low - tol <= result[key] <= high + tol
                item["within_start_row_spread"] = in_spread
            item["checked"] = name in AGREEMENT_CHECKED
            agreement[name] = item
    model = results.get("error_model")
    target_check = check_targets(model, implied_bias)
    sigma = state_sigma(run.final_state)
    if model is not None and sigma:
        model["self_reported_sigma"] = sigma
    return {
        "mode": "lockstep (as fast as possible)" if lockstep_run else "real time",
        "mcap": None if mcap is None else str(mcap),
        "scored_against": scored_against,
        "estimators": results,
        "targets": target_check,
        "replay_check": replay_check,
        "truth_pose_check": truth_check,
        "agreement_with_offline": agreement,
        "input_difference": inputs,
        "start_tick_sensitivity": start_ticks,
        "tolerance": DAEMON_TOLERANCE,
        "differences": DAEMON_VS_OFFLINE,
        # the daemon's effective [fusion] settings are the offline error model's
        "config_fusion_equals_offline_params": importlib.import_module(
            "fusion.error_model"
        ).ErrorModelParams(**fusion_doc)
        == error_model_params(),
        "fused_ticks": len(run.tick_t_ns),
        "start": {
            "t_ns": start.t_ns,
            "x_m": start.x_m,
            "y_m": start.y_m,
            "heading_deg": math.degrees(start.theta_rad),
            "diagnostic": run.start_text,
        },
        "topics": sorted(run.topics),
        "mcap_complete": run.complete,
        "run": None
        if summary is None
        else {
            "seconds": summary.seconds,
            "ticks": summary.ticks,
            "late": summary.late,
            "missed": summary.missed,
            "messages_written": summary.messages_written,
            "messages_dropped": summary.messages_dropped,
            "bus_faults": summary.bus_faults,
            "sensor_faults": summary.sensor_faults,
            "fusion_errors": summary.fusion_errors,
        },
        "wall_time_s": run_s,
    }


def print_daemon_report(report: dict[str, Any], out: Any = None) -> None:
    def say(text: str = "") -> None:
        print(text, file=out if out is not None else sys.stdout)

    run = report["run"] or {}
    say(
        f"\nThrough the daemon ({report['mode']}; configs/comma2k19.toml, log replayed on a "
        f"python-can virtual bus): {report['fused_ticks']} fused ticks"
        + (
            f", {run['ticks']} ticks in {run['seconds']:.1f} s, late {run['late']}, missed "
            f"{run['missed']}, {run['messages_written']} MCAP messages, "
            f"{run['messages_dropped']} dropped"
            if run
            else ""
        )
    )
    say(f"  scored against {report['scored_against']}; start: {report['start']['diagnostic']}")
    header = f"  {'':<34s} {'end m':>9s} {'end %':>8s} {'head deg':>9s} {'ATE m':>9s}"
    say(header + "  vs offline (d end %, d head deg, d ATE m)  final sensor errors")
    agreement = report["agreement_with_offline"]
    for name, result in report["estimators"].items():
        delta = agreement.get(name, {}).get("delta")
        extra = (
            f"{delta['end_error_pct']:+.3f} {delta['heading_error_deg']:+.3f} "
            f"{delta['ate_rms_m']:+.3f}"
            if delta
            else "-"
        )
        errors = ", ".join(f"{k}={v:+.5g}" for k, v in result["sensor_errors"].items())
        say(_row(name, result, f"{extra:<40s} {errors}"))
    targets = report["targets"]
    if targets.get("measured"):
        for key, met in targets["met"].items():
            verdict = "MET" if met else "MISSED"
            say(f"  target {key:<26s} measured {targets['measured'][key]!s:<24s} {verdict}")
        sigma = report["estimators"].get("error_model", {}).get("self_reported_sigma")
        if sigma:
            say(_sigma_line(sigma, " (its last /estimate/state)"))
    check = report["replay_check"]
    if check:
        worst = max(
            (v["position_m"] for v in check.values() if isinstance(v, dict)), default=math.nan
        )
        worst_h = max(
            (v["heading_rad"] for v in check.values() if isinstance(v, dict)), default=math.nan
        )
        say(
            f"  same frames -> same estimates: the MCAP's /sensor values through fresh "
            f"estimators: max |d position| {worst:.3g} m, max |d heading| {worst_h:.3g} rad "
            f"over {len(check) - 1} estimators; sensor errors equal: "
            f"{check['error_model_sensor_errors_equal']}"
        )
    truth = report["truth_pose_check"]
    if "max_position_difference_m" in truth:
        say(
            f"  /truth/pose ({truth['n']} messages) vs the ENU ground truth interpolated at the "
            f"ticks: max {truth['max_position_difference_m']:.3g} m, "
            f"{truth['max_heading_difference_rad']:.3g} rad"
        )
    if agreement:
        misses = [
            f"{name}.{key}"
            for name, item in agreement.items()
            if item["checked"]
            for key, ok in item["within_tolerance"].items()
            if not ok
        ]
        say(
            f"  daemon vs offline, tolerance {report['tolerance']} (on "
            f"{', '.join(AGREEMENT_CHECKED)}): "
            + ("all within" if not misses else "OUTSIDE: " + ", ".join(misses))
        )
        spread = agreement.get("error_model", {}).get("within_start_row_spread")
        if spread is not None:
            say(
                "  error model inside the offline start-row spread (+- tolerance): "
                + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in spread.items())
            )
    ticks = report.get("start_tick_sensitivity") or {}
    if ticks.get("rows"):
        say(
            "  error model on the daemon's frames started at its k-th tick (same start rule): "
            + ", ".join(
                f"k={r['tick']}: {r['end_error_pct']:.2f} % {r['heading_error_deg']:+.2f} deg"
                for r in ticks["rows"]
            )
        )
    inputs = report.get("input_difference") or {}
    if inputs:
        say(
            f"  input difference daemon - offline frames over {inputs['ticks_compared']:.0f} "
            f"ticks: wheel distance <= {inputs['left_distance_m_max'] * 1e3:.1f} / "
            f"{inputs['right_distance_m_max'] * 1e3:.1f} mm (left/right), wheel heading <= "
            f"{inputs['wheel_heading_deg_max']:.3f} deg "
            f"(end {inputs['wheel_heading_deg_end']:+.3f}),"
            f" integrated yaw rate <= {inputs['yaw_rate_heading_deg_max']:.3f} deg (end "
            f"{inputs['yaw_rate_heading_deg_end']:+.3f})"
        )
    say(f"  why the two paths differ: {report['differences']}")


if __name__ == "__main__":
    raise SystemExit(main())
