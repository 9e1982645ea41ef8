"""Real drives through the daemon (issue 13): every estimator scored against the truth.

    python -m bench.real [--drive PATH ...] --json PATH

A *drive* is a folder with a ``drive.toml`` (:class:`DriveSpec`; the shipped ones are
``bench/drives/*/drive.toml``, the default): its name, source and licence, the posd config
it runs with, its truth (the config's ``[truth]``, or a ``[truth]`` table of its own,
applied to the config as ``POSD_TRUTH__*``), the start-heading convention it states, how
to run the config offline (``[run]``: duration and the ``POSD_*`` environment that makes
the backend a lockstep replay), its targets and optional reference figures (printed,
never computed here). No vehicle is named in this module: geometry, DBC and channel map
are the config's.

Each drive runs through the daemon's own code path (:mod:`bench.real_daemon`: the Daemon
in-process, offline, lockstep), its MCAP read back with the real ``mcap`` reader, and
each estimator (the error model's ``/estimate/state`` and every ``/baseline/<name>/pose``)
is scored from the run's ``/estimate/start`` against the run's own ``/truth/pose`` (the
truth at each tick's log time, stamped with the tick): end error (m and % of the truth's
path length over the scored span), final heading error (only where the truth has a
heading: an orientation or a velocity, not bare GPS fixes), ATE RMS. A truth shorter than
the run (or starting later) is scored over the overlap, and the drive says so.

Also per drive, all from the MCAP:

- the filter's own 1 sigma at the end of the scored span (position: the larger axis of
  the x/y ellipse; heading; gyro bias) from ``/estimate/state``'s covariance, and its gyro
  bias estimate there;
- the gyro bias the truth implies (where it has a heading): the constant b minimising
  sum_i (integral of (yaw_rate - b) dt - (h_i - h_0))^2 over the scored ticks, h the
  truth's heading (its orientation), the yaw rate the one the filter was fed
  (``/sensor/yaw_rate``): a least-squares line through the origin;
- the start: the rule the daemon used, its heading and the start heading error against
  the truth's heading at the row the daemon names (0 by construction for an orientation);
- how well the data allow the heading (:func:`observability`, sensors only, no truth):
  the gyro-minus-wheels heading rate fitted as a bias plus a right-left wheel scale
  difference, from the daemon's recorded ``/sensor/*`` values;
- same frames -> same estimates: the MCAP's sensor values through fresh estimators from
  the same start give the MCAP's poses (:func:`bench.real_daemon.replay_estimators`).

Targets (issue 13), each ``held``, ``missed`` or ``n/a`` (with why), misses printed:
``end_error_at_most_best_baseline`` (the error model's end error in m at or below every
baseline's), ``end_error_pct`` (at or below the drive's ``targets.end_error_pct_max``),
``heading_error_inside_2_sigma`` (|final heading error| <= 2 x the filter's own heading
sigma), ``heading_sigma_at_most_twice_data`` (that sigma <= 2 x what the data allow: the
smaller of the observability fit's two end-heading sigmas), ``start_heading_error_zero``
(|start heading error| <= 1e-9 deg, where the truth has an orientation),
``gyro_bias_after_every_stop`` (after every stop of 1 s or more, found from the wheels,
the gyro bias estimate within 0.03 deg/s of the stop's mean rate: :func:`stop_biases`).

JSON (``--json PATH``; written even when drives fail)::

    {
      "drives": [                       # one per drive, in the order given
        {
          "drive_toml": str, "name": str, "source": str, "licence": str,
          "config": str,                # the posd config's path
          "error": str | null,          # one line: why the drive could not be scored
          "start_heading": {"rule": str, "convention": str, "daemon": str,
                            "heading_deg": float, "truth_heading_deg": float | null,
                            "error_deg": float | null, "truth_row": int | null},
          "truth": {"file": str, "format": str, "heading_source": str,
                    "has_heading": bool, "path_length_m": float,  # the % denominator
                    "polyline_length_m": float, "path_min_step_m": float,
                    "path_convention": str | null},       # [path], PathSpec
          "overlap": {"run_s": float, "scored_s": float, "truth_starts_late_s": float,
                      "truth_ends_early_s": float, "note": str | null},
          "estimators": {               # "error_model" first, then each baseline
            name: {"end_error_m": float, "end_error_pct": float,
                   "heading_error_deg": float | null, "ate_rms_m": float,
                   "final_sigma": {"position_m": float, "heading_deg": float,
                                   "gyro_bias_deg_s": float} | null,
                   "gyro_bias_deg_s": float | null}},       # the final estimate
          "truth_implied_gyro_bias_deg_s": float | null,
          "observability": {...} | null,                   # see observability()
          "stops": [{"start_s", "duration_s", "mean_rate_deg_s", "gyro_bias_deg_s",
                     "error_deg_s"}],   # stop_biases(): every stop of 1 s or more
          "replay_check": {name: {"position_m", "heading_rad", "n", "same_t"},
                           "error_model_sensor_errors_equal": bool},
          "targets": {key: {"description": str, "measured": float | null,
                            "limit": float | null, "status": "held" | "missed" | "n/a",
                            "why": str | null}},
          "reference_figures": {"source": str, "figures": [{"method": str,
                                "end_error_m": float | null, "end_error_pct": float | null,
                                "heading_error_deg": float | null, "note": str}]} | null,
          "run": {"ticks", "fused_ticks", "missed", "messages_written", "messages_dropped",
                  "bus_faults", "sensor_faults", "fusion_errors", "stop_reason",
                  "wall_time_s"}
        }
      ],
      "targets_missed": [str],          # "drive: target (measured vs limit)"
      "drive_errors": [str]             # "drive.toml: why"
    }

Keys of a failed drive other than ``drive_toml``, ``name`` and ``error`` may be absent; a
non-finite number is written as null.
Exit status 0 when every drive was scored (misses included), 1 when a drive failed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from bench.trajectory_metrics import Track, TrajectoryError, compare, path_length_m
from fusion.types import Pose2D, SensorFrame
from services.truth import TruthConfig

ROOT = Path(__file__).resolve().parents[1]
DRIVES_DIR = Path(__file__).resolve().parent / "drives"
DRIVE_FILE = "drive.toml"
BASELINE_ORDER = ("odometry", "odometry_gyro", "gyrodometry", "accelerometer_only")
START_HEADING_TOLERANCE_DEG = 1e-9
"""'start heading error 0': the start heading is the truth's own, to rounding"""


class DriveError(Exception):
    """A drive cannot be loaded, run or scored; the one-line message names the file and
    field (or what failed)."""


# --- drive.toml ----------------------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StartHeadingSpec(_Strict):
    """``[start_heading]``: the start-heading convention the drive is scored with; ``rule``
    must be what the config's ``[truth] start_heading`` resolves to (checked)."""

    rule: Literal["orientation", "velocity", "track_chord"]
    convention: str = Field(min_length=1, description="the convention in words, for the report")


class RunSpec(_Strict):
    """``[run]``: how the config runs offline."""

    duration_s: float = Field(
        gt=0.0,
        description="daq.duration_s of the run, s: an upper bound (a replay that runs out "
        "ends the run)",
    )
    environment: dict[str, str] = Field(
        default_factory=dict,
        description="POSD_* overrides of the run (e.g. a lockstep log replay)",
    )

    @field_validator("environment")
    @classmethod
    def _posd_only(cls, value: dict[str, str]) -> dict[str, str]:
        for key in value:
            if not key.startswith("POSD_"):
                raise ValueError(f"{key!r} is not a POSD_* variable")
        return value


class TargetsSpec(_Strict):
    """``[targets]``: the drive's own figures (the rest are issue 13's, the same for all)."""

    end_error_pct_max: float = Field(gt=0.0, description="error model end error, % of path")


class ReferenceFigure(_Strict):
    """One published figure for the drive (not computed by posd)."""

    method: str = Field(min_length=1)
    end_error_m: float | None = None
    end_error_pct: float | None = None
    heading_error_deg: float | None = None
    note: str = ""


class ReferenceSpec(_Strict):
    """``[reference]``: where the figures come from, and the figures."""

    source: str = Field(min_length=1)
    figures: list[ReferenceFigure] = Field(min_length=1)


class PathSpec(_Strict):
    """``[path]``: how the truth's path length (the denominator of every end error in %)
    is measured. The truth's polyline summed step by step counts a noisy fix's scatter as
    travel: a robot standing still under GPS fixes that scatter by 0.3 m "travels" a metre
    every few fixes, and a 395 s Husky drive of about 360 m has a fix polyline of 395 m, so
    every % would be 10 % too small. ``min_step_m``: the polyline is walked from its first
    sample, a sample counting only once it lies at least this far from the last counted
    one (and the last sample always); 0 (the default) is the plain polyline, right for a
    smooth truth (an INS/GNSS fusion such as comma2k19's, where 0.5-10 m all give the
    same length). A step beyond the fixes' scatter (for fixes that scatter by sigma per
    axis, two of a robot at rest lie more than 4.3 sigma apart with 1 % probability) and
    well below the track's radius of curvature drops the scatter and keeps the turns."""

    min_step_m: float = Field(
        0.0, ge=0.0, le=100.0, allow_inf_nan=False, description="m; at most 100 m"
    )
    convention: str = Field(min_length=1, description="why this step, for the report")


def truth_path_length_m(track: Track, min_step_m: float = 0.0) -> float:
    """The truth's path length (m): its polyline over steps of at least ``min_step_m``
    (:class:`PathSpec`); 0 is :func:`bench.trajectory_metrics.path_length_m`."""
    if min_step_m <= 0.0 or len(track.t_ns) < 2:
        return path_length_m(track)
    x, y = track.x_m, track.y_m
    total = 0.0
    last_x, last_y = float(x[0]), float(y[0])
    for i in range(1, len(x)):
        step = math.hypot(float(x[i]) - last_x, float(y[i]) - last_y)
        if step >= min_step_m or i == len(x) - 1:
            total += step
            last_x, last_y = float(x[i]), float(y[i])
    return total


class DriveSpec(_Strict):
    """A ``drive.toml`` (see the module doc and bench/drives/*/drive.toml)."""

    name: str = Field(min_length=1)
    source: str = Field(min_length=1)
    licence: str = Field(min_length=1)
    config: str = Field(min_length=1, description="posd config; relative: the drive folder")
    truth: Literal["config"] | TruthConfig = Field(
        default="config",
        description='"config": the config\'s [truth]; a table: this truth instead (its '
        "file relative to the drive folder)",
    )
    start_heading: StartHeadingSpec
    run: RunSpec
    targets: TargetsSpec
    path: PathSpec | None = None
    reference: ReferenceSpec | None = None


def _validation_line(exc: ValidationError) -> str:
    problems = []
    for error in exc.errors():
        where = ".".join(str(part) for part in error["loc"]) or "(top level)"
        problems.append(f"{where}: {error['msg']}")
    return "; ".join(problems)


def drive_file(path: str | Path) -> Path:
    """``path`` itself if it is a file, else ``path/drive.toml``."""
    path = Path(path)
    return path if path.is_file() or path.suffix == ".toml" else path / DRIVE_FILE


def load_drive(path: str | Path) -> DriveSpec:
    """Read and validate a drive (folder or ``drive.toml``); :class:`DriveError` (one
    line naming the file and field) if it is missing or malformed."""
    file = drive_file(path)
    if not file.is_file():
        raise DriveError(f"{file}: no such file")
    try:
        document = tomllib.loads(file.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise DriveError(f"{file}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise DriveError(f"{file}: not TOML: {exc}") from None
    try:
        return DriveSpec.model_validate(document)
    except ValidationError as exc:
        raise DriveError(f"{file}: {_validation_line(exc)}") from None


def _relative_to(folder: Path, spec: str) -> Path:
    path = Path(spec).expanduser()
    return path if path.is_absolute() else (folder / path).resolve()


def config_path(file: Path, spec: DriveSpec) -> Path:
    """The drive's posd config, checked to exist."""
    path = _relative_to(file.parent, spec.config)
    if not path.is_file():
        raise DriveError(f"{file}: config: {spec.config!r}: no such file ({path})")
    return path


def run_environment(file: Path, spec: DriveSpec) -> dict[str, str]:
    """The run's ``POSD_*`` environment: ``[run] environment`` plus, for a drive's own
    ``[truth]`` table, ``POSD_TRUTH__<FIELD>`` for each of its fields."""
    environment = dict(spec.run.environment)
    if isinstance(spec.truth, TruthConfig):
        truth = spec.truth.model_copy(
            update={"file": str(_relative_to(file.parent, spec.truth.file))}
        )
        for key, value in truth.model_dump(exclude_none=True).items():
            # read back as TOML (services.config): a quoted string, a number
            text = json.dumps(value) if isinstance(value, str) else repr(value)
            environment[f"POSD_TRUTH__{key.upper()}"] = text
    return environment


# --- observability from the sensors alone --------------------------------------------------


def _fit(design: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares with standard errors from the residual scatter."""
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    residual = target - design @ coef
    dof = max(len(target) - design.shape[1], 1)
    sigma2 = float(residual @ residual) / dof
    cov = sigma2 * np.linalg.pinv(design.T @ design)
    return coef, np.sqrt(np.abs(np.diag(cov))), math.sqrt(sigma2)


def observability(
    frames: Sequence[SensorFrame], track_m: float, window_s: float = 1.0
) -> dict[str, Any] | None:
    """How well the data allow the heading: can a constant gyro bias be told apart from
    the wheels' right-left scale difference? (Sensors only, no truth; None for fewer
    than 4 windows of valid wheels and gyro.)

    The gyro sees r + b; the wheels see r + (k_R - k_L) v / W when their errors are scale
    factors. Their difference d = yaw_rate - (v_R - v_L)/W cancels the true yaw rate r and
    leaves b - (k_R - k_L) v / W: a line in the speed v whose intercept is the bias,
    fitted on ``window_s`` means (windows with any invalid wheel or gyro frame left out).
    What the fit leaves of the heading at the end (1 sigma): the fitted bias's standard
    error times the duration (by the gyro), or the scale difference's times the distance
    (by the wheels); they are the same error seen twice, so together they know no better
    than the smaller. ``track_m``: the config's track width, m."""
    if not frames:
        return None
    dt = frames[0].dt_s
    per_window = max(round(window_s / dt), 1)
    m = len(frames) // per_window
    if m < 4:
        return None
    used = frames[: m * per_window]
    valid = np.array([f.wheels_valid and f.gyro_valid for f in used]).reshape(m, per_window)
    yaw = np.array([f.yaw_rate_rps for f in used])
    dl = np.array([f.d_left_m for f in used])
    dr = np.array([f.d_right_m for f in used])
    dts = np.array([f.dt_s for f in used])
    diff_all = (yaw - (dr - dl) / (track_m * dts)).reshape(m, per_window).mean(axis=1)
    speed_all = (0.5 * (dl + dr) / dts).reshape(m, per_window).mean(axis=1)
    keep = valid.all(axis=1)
    diff, speed = diff_all[keep], speed_all[keep]
    if len(diff) < 4:
        return None
    design = np.column_stack([np.ones(len(diff)), speed])
    coef, se, sigma = _fit(design, diff)
    duration_s = len(diff) * window_s
    distance_m = float(np.sum(0.5 * (dl + dr)))
    from_gyro = math.degrees(se[0]) * duration_s
    from_wheels = math.degrees(se[1] * abs(distance_m))
    return {
        "window_s": window_s,
        "n_windows": len(diff),
        "n_windows_left_out": int(m - len(diff)),
        "speed_mean_mps": float(speed.mean()),
        "speed_std_mps": float(speed.std()),
        "speed_range_mps": [float(speed.min()), float(speed.max())],
        "residual_std_deg_s": math.degrees(sigma),
        "correlation_intercept_slope": float(
            -speed.mean() / max(math.sqrt(float(np.mean(speed * speed))), 1e-12)
        ),
        "bias_deg_s": math.degrees(coef[0]),
        "bias_se_deg_s": math.degrees(se[0]),
        "right_minus_left_scale": float(-coef[1] * track_m),
        "right_minus_left_scale_se": float(se[1] * track_m),
        "heading_sigma_at_end_from_gyro_deg": from_gyro,
        "heading_sigma_at_end_from_wheels_deg": from_wheels,
        "heading_sigma_data_allow_deg": min(from_gyro, from_wheels),
    }


# --- scoring -------------------------------------------------------------------------------


def state_sigma(state: dict[str, Any] | None) -> dict[str, float] | None:
    """The filter's own 1 sigma from a decoded ``/estimate/state`` (its
    ``pose_covariance``: x, y, heading, row-major; ``covariance_diagonal``): position (m,
    the larger axis of the x/y ellipse), heading (deg), gyro bias (deg/s)."""
    if not state:
        return None
    pose = state.get("pose_covariance") or []
    if len(pose) != 9:
        return None
    block = np.array([[pose[0], pose[1]], [pose[3], pose[4]]], dtype=np.float64)
    out = {
        "position_m": math.sqrt(max(float(np.linalg.eigvalsh(block).max()), 0.0)),
        "heading_deg": math.degrees(math.sqrt(max(float(pose[8]), 0.0))),
    }
    diagonal = state.get("covariance_diagonal") or {}
    gyro = [v for k, v in diagonal.items() if k.startswith("gyro_bias")]
    if gyro:
        out["gyro_bias_deg_s"] = math.degrees(math.sqrt(max(float(gyro[0]), 0.0)))
    return out


def _gyro_bias_deg_s(state: dict[str, Any] | None) -> float | None:
    errors = (state or {}).get("sensor_errors") or {}
    value = errors.get("gyro_bias_rps")
    return None if value is None else math.degrees(float(value))


def truth_implied_gyro_bias(
    frames: Sequence[SensorFrame], truth: Track, t_from_ns: int, t_to_ns: int
) -> float | None:
    """The gyro bias (deg/s) the truth's heading implies over [t_from, t_to] (module doc):
    the least-squares slope through the origin of (integrated yaw rate - truth heading
    change) against time, at the truth's samples. None with fewer than 3 samples."""
    t = np.array([f.t_ns for f in frames], dtype=np.int64)
    integrated = np.cumsum([f.yaw_rate_rps * f.dt_s for f in frames])
    inside = (truth.t_ns >= max(t_from_ns, int(t[0]))) & (truth.t_ns <= min(t_to_ns, int(t[-1])))
    if np.count_nonzero(inside) < 3:
        return None
    t_truth = truth.t_ns[inside]
    gyro = np.interp((t_truth - t[0]).astype(np.float64), (t - t[0]).astype(np.float64), integrated)
    heading = np.unwrap(truth.theta_rad[inside])
    elapsed = (t_truth - t_truth[0]).astype(np.float64) * 1e-9
    residual = (gyro - gyro[0]) - (heading - heading[0])
    return math.degrees(float(np.dot(residual, elapsed) / np.dot(elapsed, elapsed)))


def _state_at(states: Sequence[dict[str, Any]], t_ns: int) -> dict[str, Any] | None:
    """The last ``/estimate/state`` at or before ``t_ns``."""
    times = [int(s["t_ns"]) for s in states]
    index = int(np.searchsorted(times, t_ns, side="right")) - 1
    return states[index] if index >= 0 else None


def _target(
    description: str,
    measured: float | None,
    limit: float | None,
    held: bool | None,
    why: str | None = None,
) -> dict[str, Any]:
    status = "n/a" if held is None else "held" if held else "missed"
    return {
        "description": description,
        "measured": measured,
        "limit": limit,
        "status": status,
        "why": why,
    }


def check_targets(result: dict[str, Any], spec: DriveSpec) -> dict[str, Any]:
    """Issue 13's targets on one scored drive (module doc)."""
    estimators = result["estimators"]
    model = estimators.get("error_model")
    baselines = {k: v for k, v in estimators.items() if k != "error_model"}
    targets: dict[str, Any] = {}
    if model is None:
        why = "no /estimate/state"
        for key in ("end_error_at_most_best_baseline", "end_error_pct"):
            targets[key] = _target(key, None, None, None, why)
        return targets
    best = min(baselines.items(), key=lambda item: item[1]["end_error_m"], default=None)
    if best is None:
        targets["end_error_at_most_best_baseline"] = _target(
            "error model end error <= best baseline's, m",
            model["end_error_m"],
            None,
            None,
            "no baseline in the run",
        )
    else:
        targets["end_error_at_most_best_baseline"] = _target(
            f"error model end error <= best baseline's ({best[0]}), m",
            model["end_error_m"],
            best[1]["end_error_m"],
            model["end_error_m"] <= best[1]["end_error_m"],
        )
    limit = spec.targets.end_error_pct_max
    targets["end_error_pct"] = _target(
        "error model end error, % of the truth's path",
        model["end_error_pct"],
        limit,
        model["end_error_pct"] <= limit,
    )
    sigma = model.get("final_sigma") or {}
    heading_sigma = sigma.get("heading_deg")
    heading_error = model.get("heading_error_deg")
    if heading_error is None or heading_sigma is None:
        targets["heading_error_inside_2_sigma"] = _target(
            "|final heading error| <= 2 x the filter's heading sigma, deg",
            heading_error,
            None if heading_sigma is None else 2.0 * heading_sigma,
            None,
            "the truth has no heading" if heading_error is None else "no covariance",
        )
    else:
        targets["heading_error_inside_2_sigma"] = _target(
            "|final heading error| <= 2 x the filter's heading sigma, deg",
            abs(heading_error),
            2.0 * heading_sigma,
            abs(heading_error) <= 2.0 * heading_sigma,
        )
    allow = (result.get("observability") or {}).get("heading_sigma_data_allow_deg")
    targets["heading_sigma_at_most_twice_data"] = _target(
        "filter's heading sigma <= 2 x what the data allow (observability), deg",
        heading_sigma,
        None if allow is None else 2.0 * allow,
        None if heading_sigma is None or allow is None else heading_sigma <= 2.0 * allow,
        None if allow is not None else "no observability fit",
    )
    stops = result.get("stops") or []
    errors = [abs(stop["error_deg_s"]) for stop in stops if stop["error_deg_s"] is not None]
    targets["gyro_bias_after_every_stop"] = _target(
        f"after every stop of {STOP_MIN_S:.0f} s or more, |gyro bias - the stop's mean rate|, "
        "deg/s (the worst)",
        max(errors) if errors else None,
        STOP_BIAS_TOLERANCE_DEG_S,
        max(errors) <= STOP_BIAS_TOLERANCE_DEG_S if errors else None,
        None if errors else f"no stop of {STOP_MIN_S:.0f} s or more",
    )
    start = result["start_heading"]
    if result["truth"]["heading_source"] != "orientation" or start.get("error_deg") is None:
        targets["start_heading_error_zero"] = _target(
            "|start heading error| = 0 where the truth has an orientation, deg",
            start.get("error_deg"),
            START_HEADING_TOLERANCE_DEG,
            None,
            "the truth has no orientation"
            if result["truth"]["heading_source"] != "orientation"
            else "the daemon named no truth row",
        )
    else:
        targets["start_heading_error_zero"] = _target(
            "|start heading error| = 0 where the truth has an orientation, deg",
            abs(start["error_deg"]),
            START_HEADING_TOLERANCE_DEG,
            abs(start["error_deg"]) <= START_HEADING_TOLERANCE_DEG,
        )
    return targets


STOP_MIN_S = 1.0
STOP_SPEED_MPS = 0.01
STOP_BIAS_TOLERANCE_DEG_S = 0.03


def stop_biases(
    frames: Sequence[SensorFrame], states: Sequence[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Every stop of ``STOP_MIN_S`` or more (both wheels slower than ``STOP_SPEED_MPS``
    each tick, from the fused frames: no truth), with the stop's mean gyro rate as fed to
    the filter and the filter's gyro bias estimate at the stop's last tick (issue 13:
    "after every stop of 1 s or more, the gyro bias estimate within 0.03 deg/s of the
    stop's mean rate"). ``states``: the /estimate/state of each frame, in order."""

    def still(frame: SensorFrame) -> bool:
        limit = STOP_SPEED_MPS * frame.dt_s
        return (
            frame.wheels_valid and abs(frame.d_left_m) < limit and abs(frame.d_right_m) < limit
        )

    stops: list[dict[str, Any]] = []
    t0 = frames[0].t_ns if frames else 0
    i = 0
    while i < len(frames):
        if not still(frames[i]):
            i += 1
            continue
        j = i
        while j < len(frames) and still(frames[j]):
            j += 1
        run = frames[i:j]
        duration = sum(f.dt_s for f in run)
        rates = [f.yaw_rate_rps for f in run if f.gyro_valid]
        if duration >= STOP_MIN_S and rates and j - 1 < len(states):
            bias = _gyro_bias_deg_s(states[j - 1])
            mean = math.degrees(float(np.mean(rates)))
            stops.append(
                {
                    "start_s": (run[0].t_ns - t0) * 1e-9,
                    "duration_s": duration,
                    "mean_rate_deg_s": mean,
                    "gyro_bias_deg_s": bias,
                    "error_deg_s": None if bias is None else bias - mean,
                }
            )
        i = j
    return stops


def _wrap_deg(angle_rad: float) -> float:
    return math.degrees(math.remainder(angle_rad, 2.0 * math.pi))


def score_run(
    run: Any,
    track: Any,
    spec: DriveSpec,
    vehicle_track_m: float,
    frames: Sequence[SensorFrame] | None = None,
) -> dict[str, Any]:
    """Score a read-back daemon run (:class:`bench.real_daemon.DaemonRun`) against its
    ``/truth/pose``; ``track``: the truth file's :class:`services.truth.TruthTrack` (for its
    heading source and the start row's heading); ``frames``: the run's
    :func:`bench.real_daemon.frames_from_sensors`, rebuilt here if not given. Raises
    :class:`DriveError`."""
    from bench import real_daemon

    if run.start is None:
        raise DriveError(f"{run.path.name}: no /estimate/start (the estimators never started)")
    if len(run.truth) < 2:
        raise DriveError(
            f"{run.path.name}: fewer than two /truth/pose messages: the truth and the run do "
            "not overlap in time"
        )
    start: Pose2D = run.start
    truth = Track.from_poses(run.truth)
    has_heading = track.heading_source in ("orientation", "velocity")
    period_s = run.period_ns * 1e-9
    run_end_ns = run.tick_t_ns[-1]
    scored_from = max(start.t_ns, int(truth.t_ns[0]))
    scored_to = min(run_end_ns, int(truth.t_ns[-1]))
    late_s = max(0.0, (int(truth.t_ns[0]) - start.t_ns) * 1e-9 - period_s)
    early_s = max(0.0, (run_end_ns - int(truth.t_ns[-1])) * 1e-9)
    notes = []
    if early_s > period_s:
        notes.append(f"the truth ends {early_s:.2f} s before the run")
    if late_s > period_s:
        notes.append(f"the truth starts {late_s:.2f} s after the run")
    run_s = (run_end_ns - start.t_ns) * 1e-9
    scored_s = (scored_to - scored_from) * 1e-9
    overlap = {
        "run_s": run_s,
        "scored_s": scored_s,
        "truth_starts_late_s": late_s,
        "truth_ends_early_s": early_s,
        "note": None
        if not notes
        else "; ".join(notes) + f": scored over the overlap, {scored_s:.1f} s of {run_s:.1f} s",
    }
    final_state = _state_at(run.states, scored_to)
    scored = (truth.t_ns >= scored_from) & (truth.t_ns <= scored_to)
    scored_truth = Track(
        truth.t_ns[scored], truth.x_m[scored], truth.y_m[scored], truth.theta_rad[scored]
    )
    min_step_m = 0.0 if spec.path is None else spec.path.min_step_m
    path_m = truth_path_length_m(scored_truth, min_step_m)
    estimators: dict[str, Any] = {}
    for name in ("error_model", *BASELINE_ORDER, *sorted(set(run.poses) - set(BASELINE_ORDER))):
        poses = run.poses.get(name)
        if not poses or name in estimators:
            continue
        try:
            metrics = compare(Track.from_poses([start, *poses]), truth)
        except TrajectoryError as exc:
            raise DriveError(f"{run.path.name}: {name}: {exc}") from None
        is_model = name == "error_model"
        estimators[name] = {
            "end_error_m": metrics.end_error_m,
            "end_error_pct": 100.0 * metrics.end_error_m / path_m if path_m > 0 else math.inf,
            "heading_error_deg": metrics.heading_error_deg if has_heading else None,
            "ate_rms_m": metrics.ate_rms_m,
            "final_sigma": state_sigma(final_state) if is_model else None,
            "gyro_bias_deg_s": _gyro_bias_deg_s(final_state) if is_model else None,
        }
    if frames is None:
        frames = real_daemon.frames_from_sensors(run)
    row = run.start_row
    truth_heading = None if row is None or row >= len(track) else float(track.heading_rad[row])
    result: dict[str, Any] = {
        "start_heading": {
            "rule": spec.start_heading.rule,
            "convention": spec.start_heading.convention,
            "daemon": run.start_text,
            "heading_deg": math.degrees(start.theta_rad),
            "truth_row": row,
            "truth_heading_deg": None if truth_heading is None else _wrap_deg(truth_heading),
            "error_deg": None
            if truth_heading is None
            else _wrap_deg(start.theta_rad - truth_heading),
        },
        "truth": {
            "file": str(track.path),
            "heading_source": track.heading_source,
            "has_heading": has_heading,
            "path_length_m": path_m,
            "polyline_length_m": path_length_m(scored_truth),
            "path_min_step_m": min_step_m,
            "path_convention": None if spec.path is None else spec.path.convention,
        },
        "overlap": overlap,
        "estimators": estimators,
        "truth_implied_gyro_bias_deg_s": truth_implied_gyro_bias(
            frames, truth, scored_from, scored_to
        )
        if has_heading
        else None,
        "observability": observability(frames, vehicle_track_m),
        "stops": stop_biases(frames, run.states),
    }
    result["targets"] = check_targets(result, spec)
    return result


def replay_check(run: Any, frames: Sequence[SensorFrame]) -> dict[str, Any]:
    """Same frames -> same estimates: the MCAP's ``/sensor`` values through fresh
    estimators from the run's start, against the MCAP's poses."""
    from bench import real_daemon
    from fusion.types import VehicleGeometry

    config = run.config
    vehicle = config.get("vehicle") or {}
    if not vehicle or run.start is None:
        return {}
    geometry = VehicleGeometry(
        wheelbase_m=vehicle["wheelbase_m"],
        track_m=vehicle["track_m"],
        accel_lever_arm_m=vehicle["accel_lever_arm_m"],
        track_sigma_fraction=vehicle.get("track_sigma_fraction", 0.01),
    )
    poses, errors = real_daemon.replay_estimators(
        frames, run.start, geometry, config.get("fusion") or {}
    )
    check: dict[str, Any] = {
        name: real_daemon.max_pose_difference(replayed, run.poses.get(name, []))
        for name, replayed in poses.items()
    }
    check["error_model_sensor_errors_equal"] = errors == run.sensor_errors
    return check


def evaluate_drive(path: str | Path) -> dict[str, Any]:
    """Load, run and score one drive; never raises: a failure is the result's one-line
    ``error`` (see the module doc for the shape)."""
    file = drive_file(path)
    result: dict[str, Any] = {"drive_toml": str(file), "name": file.parent.name, "error": None}
    try:
        result.update(_evaluate(file, result))
    except DriveError as exc:
        result["error"] = str(exc)
    except Exception as exc:  # one line per drive, never a traceback (module doc)
        text = " ".join(str(exc).split()) or "(no message)"
        result["error"] = f"{file}: {type(exc).__name__}: {text}"
    return result


def _evaluate(file: Path, result: dict[str, Any]) -> dict[str, Any]:
    from bench import real_daemon
    from services.config import ConfigFileError, load_config
    from services.truth import TruthFileError, load_truth

    spec = load_drive(file)
    result.update(
        name=spec.name,
        source=spec.source,
        licence=spec.licence,
        reference_figures=None if spec.reference is None else spec.reference.model_dump(),
    )
    config = config_path(file, spec)
    result["config"] = str(config)
    environment = run_environment(file, spec)
    try:
        cfg = load_config(config, environ=environment, cli={"daq.duration_s": spec.run.duration_s})
    except ConfigFileError as exc:
        raise DriveError(f"{config}: " + " ".join(str(exc).split())) from None
    if cfg.truth is None:
        raise DriveError(f"{file}: truth: the config {config.name} has no [truth] table")
    if cfg.vehicle is None:
        raise DriveError(f"{config}: vehicle: no [vehicle] table (the track width is needed)")
    try:
        track = load_truth(cfg.truth)
    except TruthFileError as exc:
        raise DriveError(f"{file}: truth: {exc}") from None
    if track.start_heading != spec.start_heading.rule:
        raise DriveError(
            f"{file}: start_heading.rule = {spec.start_heading.rule!r}, but the config's "
            f"[truth] start_heading gives {track.start_heading!r}"
        )
    began = time.perf_counter()
    with real_daemon.temporary_out_dir() as out:
        summary, mcap = real_daemon.run_daemon(
            out, config=config, duration_s=spec.run.duration_s, environ=environment
        )
        if getattr(summary, "stopped_by", "") == "start_error":
            raise DriveError(f"{file}: the daemon could not start: {summary.stop_reason}")
        run = real_daemon.read_run(mcap)
    wall_s = time.perf_counter() - began
    frames = real_daemon.frames_from_sensors(run)  # once: the scoring and the replay check
    scored = score_run(run, track, spec, float(cfg.vehicle.track_m), frames)
    scored["truth"]["format"] = cfg.truth.format
    scored["replay_check"] = replay_check(run, frames)
    scored["run"] = {
        "ticks": summary.ticks,
        "fused_ticks": len(run.tick_t_ns),
        "missed": summary.missed,
        "messages_written": summary.messages_written,
        "messages_dropped": summary.messages_dropped,
        "bus_faults": summary.bus_faults,
        "sensor_faults": summary.sensor_faults,
        "fusion_errors": summary.fusion_errors,
        "stop_reason": getattr(summary, "stop_reason", None),
        "wall_time_s": wall_s,
    }
    return scored


# --- report --------------------------------------------------------------------------------


def default_drives() -> list[Path]:
    """Every ``bench/drives/*/drive.toml``."""
    return sorted(DRIVES_DIR.glob(f"*/{DRIVE_FILE}"))


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, spec)


def missed_targets(report: dict[str, Any]) -> list[str]:
    """ "drive: target (measured vs limit)" for every missed target."""
    missed = []
    for drive in report["drives"]:
        for key, target in (drive.get("targets") or {}).items():
            if target["status"] == "missed":
                missed.append(
                    f"{drive['name']}: {key} (measured {_fmt(target['measured'], '.4g')} vs "
                    f"limit {_fmt(target['limit'], '.4g')})"
                )
    return missed


def print_report(report: dict[str, Any], out: Any = None) -> None:
    def say(text: str = "") -> None:
        print(text, file=out if out is not None else sys.stdout)

    say(
        f"{'drive':<16s} {'estimator':<19s} {'end m':>8s} {'end %':>7s} {'head deg':>9s} "
        f"{'ATE m':>8s} {'1s pos m':>8s} {'1s hd deg':>9s} {'1s b d/s':>8s} "
        f"{'bias d/s':>9s} {'truth b':>8s}"
    )
    for drive in report["drives"]:
        if drive.get("error"):
            say(f"{drive['name']:<16s} FAILED: {drive['error']}")
            continue
        implied = drive.get("truth_implied_gyro_bias_deg_s")
        for name, row in drive["estimators"].items():
            sigma = row["final_sigma"] or {}
            say(
                f"{drive['name']:<16s} {name:<19s} {row['end_error_m']:8.2f} "
                f"{row['end_error_pct']:7.2f} {_fmt(row['heading_error_deg'], '9.2f'):>9s} "
                f"{row['ate_rms_m']:8.2f} {_fmt(sigma.get('position_m'), '8.2f'):>8s} "
                f"{_fmt(sigma.get('heading_deg'), '9.2f'):>9s} "
                f"{_fmt(sigma.get('gyro_bias_deg_s'), '8.3f'):>8s} "
                f"{_fmt(row['gyro_bias_deg_s'], '+9.3f'):>9s} "
                f"{_fmt(implied if name == 'error_model' else None, '+8.3f'):>8s}"
            )
    for drive in report["drives"]:
        if drive.get("error"):
            continue
        say(
            f"\n{drive['name']}: {drive['truth']['path_length_m']:.1f} m of truth "
            f"({drive['truth']['heading_source']} heading), "
            f"{drive['run']['fused_ticks']} fused ticks in {drive['run']['wall_time_s']:.1f} s"
        )
        if drive["overlap"]["note"]:
            say(f"  {drive['overlap']['note']}")
        if drive["truth"].get("path_convention"):
            say(
                f"  path: {drive['truth']['path_length_m']:.1f} m over steps of at least "
                f"{drive['truth']['path_min_step_m']:g} m (the fix polyline: "
                f"{drive['truth']['polyline_length_m']:.1f} m): {drive['truth']['path_convention']}"
            )
        start = drive["start_heading"]
        say(
            f"  start: {start['rule']} ({start['convention']}); heading "
            f"{start['heading_deg']:.3f} deg, truth {_fmt(start['truth_heading_deg'], '.3f')} "
            f"deg at row {start['truth_row']}, error {_fmt(start['error_deg'], '.2g')} deg"
        )
        obs = drive.get("observability")
        if obs:
            say(
                f"  the data allow (sensors only, {obs['n_windows']} x {obs['window_s']} s): "
                f"gyro bias {obs['bias_deg_s']:+.4f} +- {obs['bias_se_deg_s']:.4f} deg/s, "
                f"right-left wheel scale {obs['right_minus_left_scale']:+.5f} +- "
                f"{obs['right_minus_left_scale_se']:.5f}; heading at the end to "
                f"{obs['heading_sigma_at_end_from_gyro_deg']:.2f} deg (gyro) / "
                f"{obs['heading_sigma_at_end_from_wheels_deg']:.2f} deg (wheels)"
            )
        check = drive.get("replay_check") or {}
        worst = max((v["position_m"] for v in check.values() if isinstance(v, dict)), default=None)
        if worst is not None:
            say(
                f"  same frames -> same estimates: max |d position| {worst:.3g} m, sensor "
                f"errors equal: {check['error_model_sensor_errors_equal']}"
            )
        for stop in drive.get("stops") or []:
            say(
                f"  stop at {stop['start_s']:.1f} s for {stop['duration_s']:.1f} s: mean gyro "
                f"rate {_fmt(stop['mean_rate_deg_s'], '+.4f')} deg/s, bias estimate at its "
                f"end {_fmt(stop['gyro_bias_deg_s'], '+.4f')} deg/s"
            )
        for key, target in drive["targets"].items():
            verdict = target["status"].upper()
            extra = f" ({target['why']})" if target["why"] else ""
            say(
                f"  target {key:<34s} {_fmt(target['measured'], '.4g'):>10s} vs "
                f"{_fmt(target['limit'], '.4g'):<10s} {verdict}{extra}"
            )
        reference = drive.get("reference_figures")
        if reference:
            say(f"  reference figures ({reference['source']}; not computed here):")
            for figure in reference["figures"]:
                say(
                    f"    {figure['method']}: {_fmt(figure['end_error_m'], '.1f')} m, "
                    f"{_fmt(figure['end_error_pct'], '.2f')} %"
                    + (f" ({figure['note']})" if figure["note"] else "")
                )
    missed = report["targets_missed"]
    say("\ntargets missed: " + ("none" if not missed else ""))
    for line in missed:
        say(f"  MISSED {line}")
    for line in report["drive_errors"]:
        say(f"  DRIVE FAILED {line}")


def finite_or_null(value: Any) -> Any:
    """``value`` with every non-finite float (an end error in % of a zero path, say) as
    None, so that the JSON is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: finite_or_null(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_null(item) for item in value]
    return value


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.real",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--drive",
        type=Path,
        action="append",
        default=None,
        help="a drive folder or drive.toml (repeatable; default: bench/drives/*/drive.toml)",
    )
    parser.add_argument("--json", type=Path, required=True, help="write the report here")
    args = parser.parse_args(argv)
    drives = args.drive if args.drive else default_drives()
    report: dict[str, Any] = {"drives": [evaluate_drive(path) for path in drives]}
    report["targets_missed"] = missed_targets(report)
    report["drive_errors"] = [d["error"] for d in report["drives"] if d.get("error")]
    print_report(report)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(finite_or_null(report), indent=2, allow_nan=False) + "\n")
    print(f"\nwrote {args.json}")
    return 1 if report["drive_errors"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
