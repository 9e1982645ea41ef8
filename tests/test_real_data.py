"""bench.real: drives as data, run through the daemon and scored (issue 13).

- drive.toml validation: every bad drive folder is a one-line error naming the file and
  the field, never a traceback;
- one ``python -m bench.real`` run over the comma2k19 drive, a bad drive.toml, a drive
  whose config is missing and a drive whose truth ends before its run (shared by the
  tests below: the lockstep daemon run of the minute-long drive takes some seconds): the
  JSON's shape, the printed table and misses, the overlap rule, the per-drive errors;
- the pure pieces on synthetic data: trajectory metrics, the sensor-only observability
  fit, the truth-implied gyro bias, the filter's sigma from a state, the targets.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench import real
from bench.trajectory_metrics import Track, TrajectoryError, compare, path_length_m
from fusion.types import SensorFrame

COMMA_DRIVE = real.DRIVES_DIR / "comma2k19" / real.DRIVE_FILE
COMMA_TRUTH = real.ROOT.parent / "shared" / "data" / "comma2k19" / "ground_truth_ecef.csv"
needs_comma = pytest.mark.skipif(not COMMA_TRUTH.is_file(), reason=f"no {COMMA_TRUTH}")

ESTIMATOR_KEYS = {
    "end_error_m",
    "end_error_pct",
    "heading_error_deg",
    "ate_rms_m",
    "final_sigma",
    "gyro_bias_deg_s",
}
TARGET_KEYS = {
    "end_error_at_most_best_baseline",
    "end_error_pct",
    "heading_error_inside_2_sigma",
    "heading_sigma_at_most_twice_data",
    "gyro_bias_after_every_stop",
    "start_heading_error_zero",
}


def _drive_text(**replace: str) -> str:
    """A valid drive.toml on the comma2k19 config; ``replace``: top-level lines by key."""
    lines = {
        "name": 'name = "test drive"',
        "source": 'source = "a test"',
        "licence": 'licence = "MIT"',
        "config": f"config = {json.dumps(str(real.ROOT / 'configs' / 'comma2k19.toml'))}",
    }
    lines.update(replace)
    channel = f"c2k19-{uuid.uuid4().hex[:8]}"
    return (
        "\n".join(v for v in lines.values() if v)
        + '\n[start_heading]\nrule = "orientation"\nconvention = "the truth\'s orientation"\n'
        + "[run]\nduration_s = 15.0\nenvironment = { "
        + 'POSD_HAL__OPTIONS__REPLAY__LOCKSTEP = "true", '
        + 'POSD_HAL__OPTIONS__TIME_SOURCE = "frame", '
        + f'POSD_HAL__OPTIONS__CHANNEL = "{channel}" }}\n'
        + "[targets]\nend_error_pct_max = 1.5\n"
    )


def _write_drive(folder: Path, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / real.DRIVE_FILE).write_text(text)
    return folder


# --- drive.toml ----------------------------------------------------------------------------


def test_shipped_drives_are_valid() -> None:
    drives = real.default_drives()
    names = {path.parent.name for path in drives}
    assert {"comma2k19", "husky-rl-test1"} <= names
    for path in drives:
        spec = real.load_drive(path)
        assert spec.truth == "config" and spec.targets.end_error_pct_max == 1.5
        assert (path.parent / spec.config).resolve().parent == real.ROOT / "configs"
    husky = real.load_drive(real.DRIVES_DIR / "husky-rl-test1")
    assert husky.start_heading.rule == "track_chord" and husky.reference is not None
    assert [f.end_error_pct for f in husky.reference.figures][:3] == [4.9, 2.4, 1.8]
    # the GPS fixes' scatter is not travel: the % is of the path over >= 1.3 m steps
    assert husky.path is not None and husky.path.min_step_m == pytest.approx(1.3)
    assert real.load_drive(real.DRIVES_DIR / "comma2k19").path is None  # a smooth truth


def test_truth_path_length_leaves_out_the_scatter_of_the_fixes() -> None:
    """A robot standing 60 s under fixes that scatter by 0.3 m, then driving 100 m
    straight: the polyline counts the scatter as ~100 m of travel; the path over steps of
    at least 4.3 sigma (two fixes of a robot at rest lie that far apart with 1 %
    probability) leaves the rest's scatter out."""
    rng = np.random.default_rng(5)
    n_rest, n_drive = 150, 250  # 2.5 Hz: 60 s at rest, 100 s at 1 m/s
    x = np.concatenate([np.zeros(n_rest), np.linspace(0.0, 100.0, n_drive)])
    x = x + rng.normal(0.0, 0.3, x.size)
    y = rng.normal(0.0, 0.3, x.size)
    t = [0.4 * i for i in range(x.size)]
    track = _track(t, list(x), list(y), [0.0] * x.size)
    assert path_length_m(track) > 150.0  # the scatter counted as travel
    assert real.truth_path_length_m(track, 0.0) == pytest.approx(path_length_m(track))
    # white noise on every fix is the worst case (a receiver's is correlated): what is
    # left is the noise along the counted steps, under 10 % of them
    assert 100.0 <= real.truth_path_length_m(track, 1.3) <= 110.0
    smooth = _track([0.0, 1.0, 2.0, 3.0], [0.0, 0.5, 1.0, 10.0], [0.0] * 4, [0.0] * 4)
    assert real.truth_path_length_m(smooth, 0.9) == pytest.approx(10.0)  # the last counts


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("name = \n", "not TOML: "),
        (_drive_text(name=""), "name: Field required"),
        (_drive_text(licence='licence = ""'), "licence: String should have at least 1 char"),
        (_drive_text() + "colour = 'red'\n", "colour: Extra inputs are not permitted"),
        (
            _drive_text().replace("end_error_pct_max = 1.5", "end_error_pct_max = -1"),
            "targets.end_error_pct_max: Input should be greater than 0",
        ),
        (
            _drive_text().replace("POSD_HAL__OPTIONS__CHANNEL", "HAL_CHANNEL"),
            "run.environment: Value error, 'HAL_CHANNEL' is not a POSD_* variable",
        ),
        (
            _drive_text().replace('rule = "orientation"', 'rule = "compass"'),
            "start_heading.rule: Input should be 'orientation', 'velocity' or 'track_chord'",
        ),
        (
            _drive_text(config='config = "no/such.toml"'),
            "config: 'no/such.toml': no such file",
        ),
    ],
)
def test_bad_drive_toml_is_one_line_naming_the_file_and_field(
    tmp_path: Path, text: str, expected: str
) -> None:
    folder = _write_drive(tmp_path / "bad", text)
    result = real.evaluate_drive(folder)
    error = result["error"]
    assert error is not None and "\n" not in error, error
    assert error.startswith(str(folder / real.DRIVE_FILE) + ": "), error
    assert expected in error, error


def test_a_missing_drive_folder_is_one_line(tmp_path: Path) -> None:
    result = real.evaluate_drive(tmp_path / "nowhere")
    assert result["error"] == f"{tmp_path / 'nowhere' / real.DRIVE_FILE}: no such file"


def test_a_drive_truth_table_becomes_the_configs_truth(tmp_path: Path) -> None:
    from services.config import load_config

    text = _drive_text() + (
        '[truth]\nfile = "gt.csv"\nformat = "ecef_csv"\nmounting_yaw_deg = 0.9\n'
        'start_heading = "velocity"\nstart_min_speed_mps = 2.5\n'
    )
    folder = _write_drive(tmp_path / "own-truth", text)
    spec = real.load_drive(folder)
    environment = real.run_environment(folder / real.DRIVE_FILE, spec)
    assert environment["POSD_TRUTH__FILE"] == json.dumps(str(folder / "gt.csv"))
    cfg = load_config(real.ROOT / "configs" / "comma2k19.toml", environ=environment)
    assert cfg.truth is not None
    assert cfg.truth.file == str(folder / "gt.csv") and cfg.truth.start_heading == "velocity"
    assert cfg.truth.start_min_speed_mps == 2.5 and cfg.truth.mounting_yaw_deg == 0.9


def test_a_drive_that_states_another_start_rule_is_refused(tmp_path: Path) -> None:
    text = _drive_text().replace('rule = "orientation"', 'rule = "track_chord"')
    folder = _write_drive(tmp_path / "rule", text)
    error = real.evaluate_drive(folder)["error"]
    assert error is not None and "\n" not in error
    assert "start_heading.rule = 'track_chord', but the config's [truth] start_heading " in error


# --- one bench.real run over several drives ------------------------------------------------


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """``bench.real`` over comma2k19, a bad drive.toml, a drive with a missing config and
    comma2k19 with a 10 s truth under a 15 s run."""
    base = tmp_path_factory.mktemp("drives")
    bad = _write_drive(base / "bad", _drive_text(source='source = ""'))
    missing = _write_drive(base / "missing", _drive_text(config='config = "../nope.toml"'))
    short = base / "short"
    lines = COMMA_TRUTH.read_text().splitlines()
    short.mkdir()
    (short / "truth-10s.csv").write_text("\n".join(lines[:201]) + "\n")  # 200 rows, 10 s
    _write_drive(
        short,
        _drive_text(name='name = "short truth"')
        + '[truth]\nfile = "truth-10s.csv"\nmounting_yaw_deg = 0.9\n',
    )
    too_slow = _write_drive(
        base / "too-slow",
        _drive_text(name='name = "velocity start above the drive\'s speeds"').replace(
            'rule = "orientation"', 'rule = "velocity"'
        )
        + f'[truth]\nfile = {json.dumps(str(COMMA_TRUTH))}\nstart_heading = "velocity"\n'
        + "start_min_speed_mps = 50.0\n",
    )
    out = base / "real.json"
    printed = io.StringIO()  # a module-scoped fixture cannot take capsys
    with contextlib.redirect_stdout(printed):
        status = real.main(
            [
                "--drive",
                str(COMMA_DRIVE.parent),
                "--drive",
                str(bad),
                "--drive",
                str(missing / real.DRIVE_FILE),
                "--drive",
                str(short),
                "--drive",
                str(too_slow),
                "--json",
                str(out),
            ]
        )
    return {
        "status": status,
        "report": json.loads(out.read_text()),
        "stdout": printed.getvalue(),
        "paths": {"bad": bad, "missing": missing, "short": short, "too_slow": too_slow},
    }


def _drive(bench_run: dict[str, Any], index: int) -> dict[str, Any]:
    drive: dict[str, Any] = bench_run["report"]["drives"][index]
    return drive


@needs_comma
def test_json_shape_on_comma2k19(bench_run: dict[str, Any]) -> None:
    report = bench_run["report"]
    assert set(report) == {"drives", "targets_missed", "drive_errors"}
    assert len(report["drives"]) == 5
    drive = _drive(bench_run, 0)
    assert drive["error"] is None and drive["name"] == "comma2k19"
    assert drive["licence"].startswith("MIT") and drive["config"].endswith("comma2k19.toml")
    estimators = drive["estimators"]
    assert next(iter(estimators)) == "error_model"
    assert set(estimators) == {"error_model", *real.BASELINE_ORDER}
    for name, row in estimators.items():
        assert set(row) == ESTIMATOR_KEYS, name
        assert all(math.isfinite(row[k]) for k in ("end_error_m", "end_error_pct", "ate_rms_m"))
        assert math.isfinite(row["heading_error_deg"])  # the truth has an orientation
        if name != "error_model":
            assert row["final_sigma"] is None and row["gyro_bias_deg_s"] is None
    model = estimators["error_model"]
    assert set(model["final_sigma"]) == {"position_m", "heading_deg", "gyro_bias_deg_s"}
    assert all(v > 0 for v in model["final_sigma"].values())
    assert math.isfinite(model["gyro_bias_deg_s"])
    # the truth: ~1011 m (README), its heading the orientation; scored to its end
    truth = drive["truth"]
    assert truth["format"] == "ecef_csv" and truth["heading_source"] == "orientation"
    assert truth["has_heading"] and truth["path_length_m"] == pytest.approx(1011.0, abs=5.0)
    assert drive["overlap"]["scored_s"] == pytest.approx(59.9, abs=0.2)
    # the yaw-rate bias the truth's orientation implies (the velocity heading gave -0.40)
    assert -0.5 < drive["truth_implied_gyro_bias_deg_s"] < -0.3
    # start heading error 0 by construction, at the row the daemon names
    start = drive["start_heading"]
    assert start["rule"] == "orientation" and start["truth_row"] == 0
    assert start["error_deg"] == 0.0 and "row 0" in start["daemon"]
    obs = drive["observability"]
    assert obs["n_windows"] >= 55 and obs["heading_sigma_data_allow_deg"] > 0
    assert drive["replay_check"]["error_model_sensor_errors_equal"]
    assert drive["replay_check"]["error_model"]["position_m"] < 1e-9
    assert drive["run"]["fused_ticks"] >= 5990 and drive["run"]["missed"] == 0
    assert len(drive["reference_figures"]["figures"]) == 4
    targets = drive["targets"]
    assert set(targets) == TARGET_KEYS
    stop = targets.pop("gyro_bias_after_every_stop")
    assert stop["status"] == "n/a" and drive["stops"] == []  # no stop in this minute
    assert all(t["status"] in ("held", "missed") for t in targets.values())
    assert targets["start_heading_error_zero"]["status"] == "held"
    for key, target in targets.items():
        if target["status"] == "missed":
            assert any(line.startswith(f"comma2k19: {key} ") for line in report["targets_missed"])


@needs_comma
def test_the_table_and_the_misses_are_printed(bench_run: dict[str, Any]) -> None:
    out = bench_run["stdout"]
    assert "estimator" in out and "truth b" in out
    for name in ("error_model", *real.BASELINE_ORDER):
        assert f"comma2k19        {name}" in out
    for line in bench_run["report"]["targets_missed"]:
        assert f"MISSED {line}" in out
    assert out.count("DRIVE FAILED") == 3 and "Traceback" not in out
    assert "the data allow (sensors only" in out


@needs_comma
def test_failed_drives_are_recorded_and_the_json_written(bench_run: dict[str, Any]) -> None:
    assert bench_run["status"] == 1
    bad, missing = _drive(bench_run, 1), _drive(bench_run, 2)
    bad_file = bench_run["paths"]["bad"] / real.DRIVE_FILE
    assert bad["error"] == f"{bad_file}: source: String should have at least 1 character"
    assert "config: '../nope.toml': no such file" in missing["error"]
    assert missing["error"].startswith(str(bench_run["paths"]["missing"] / real.DRIVE_FILE))
    # the start rule gives no heading: the daemon stops at its start, the drive says why
    too_slow = _drive(bench_run, 4)
    assert too_slow["error"].startswith(
        f"{bench_run['paths']['too_slow'] / real.DRIVE_FILE}: the daemon could not start: "
    )
    assert "below [truth] start_min_speed_mps = 50 m/s" in too_slow["error"]
    assert "\n" not in too_slow["error"]
    assert bench_run["report"]["drive_errors"] == [
        bad["error"],
        missing["error"],
        too_slow["error"],
    ]


@needs_comma
def test_a_truth_shorter_than_the_run_is_scored_over_the_overlap(
    bench_run: dict[str, Any],
) -> None:
    drive = _drive(bench_run, 3)
    assert drive["error"] is None, drive["error"]
    overlap = drive["overlap"]
    assert overlap["run_s"] == pytest.approx(15.0, abs=0.1)
    assert overlap["scored_s"] == pytest.approx(10.0, abs=0.15)
    assert overlap["truth_ends_early_s"] == pytest.approx(5.0, abs=0.15)
    assert overlap["note"].startswith("the truth ends 5.")
    assert "scored over the overlap, 9.9 s of 15.0 s" in overlap["note"]
    assert drive["truth"]["path_length_m"] == pytest.approx(140.0, abs=30.0)
    assert math.isfinite(drive["estimators"]["error_model"]["end_error_m"])
    assert overlap["note"] in bench_run["stdout"]


# --- pure pieces ---------------------------------------------------------------------------


def _track(times_s: list[float], xs: list[float], ys: list[float], ths: list[float]) -> Track:
    return Track(
        np.array([round(t * 1e9) for t in times_s], dtype=np.int64),
        np.array(xs, dtype=float),
        np.array(ys, dtype=float),
        np.array(ths, dtype=float),
    )


def test_metrics_on_a_known_offset() -> None:
    truth = _track([0, 1, 2, 3], [0, 10, 20, 30], [0, 0, 0, 0], [0, 0, 0, 0])
    # Estimate at 10 Hz drifting north by 1 m/s, heading ending at +2 deg.
    t = np.linspace(0.0, 3.0, 31)
    estimate = _track(list(t), list(10 * t), list(1.0 * t), list(np.radians(2.0) * t / 3.0))
    metrics = compare(estimate, truth)
    assert metrics.distance_m == pytest.approx(30.0)
    assert metrics.end_error_m == pytest.approx(3.0)
    assert metrics.end_error_pct == pytest.approx(10.0)
    assert metrics.heading_error_deg == pytest.approx(2.0)
    assert metrics.ate_rms_m == pytest.approx(math.sqrt((0 + 1 + 4 + 9) / 4))
    assert metrics.n_compared == 4


def test_metrics_interpolate_and_wrap_heading() -> None:
    truth = _track([0.0, 0.5, 1.0], [0, 1, 2], [0, 0, 0], [math.pi - 0.01] * 3)
    estimate = _track([0.0, 1.0], [0, 2], [0, 0], [math.pi - 0.01, math.pi + 0.03])
    metrics = compare(estimate, truth)
    assert metrics.heading_error_deg == pytest.approx(math.degrees(0.04))
    assert metrics.end_error_m == pytest.approx(0.0)
    # Only truth samples inside the estimate's span count.
    short = _track([0.0, 0.6], [0, 1.2], [0, 0], [math.pi - 0.01] * 2)
    assert compare(short, truth).n_compared == 2
    assert path_length_m(truth) == pytest.approx(2.0)


def test_tracks_reject_bad_input() -> None:
    with pytest.raises(TrajectoryError, match="not strictly increasing"):
        _track([0.0, 0.0], [0, 1], [0, 0], [0, 0])
    with pytest.raises(TrajectoryError, match=r"x_m\[1\] is not finite"):
        _track([0.0, 1.0], [0, math.nan], [0, 0], [0, 0])
    truth = _track([5.0, 6.0], [0, 1], [0, 0], [0, 0])
    with pytest.raises(TrajectoryError, match="fewer than two truth samples"):
        compare(_track([0.0, 1.0], [0, 1], [0, 0], [0, 0]), truth)


def _synthetic_frames(
    bias_rps: float, right_minus_left: float, seconds: float = 60.0, seed: int = 7
) -> tuple[list[SensorFrame], np.ndarray]:
    """A 100 Hz drive at 8-20 m/s turning gently; the gyro reads the true rate plus
    ``bias_rps``, the right wheel is ``right_minus_left`` longer than the left; white
    noise on both. Returns the frames and the true heading at each frame (rad)."""
    rng = np.random.default_rng(seed)
    track_m = 1.5
    n = round(seconds * 100)
    t = np.arange(1, n + 1) * 0.01
    speed = 14.0 + 6.0 * np.sin(2 * np.pi * t / 40.0)
    rate = 0.02 * np.sin(2 * np.pi * t / 25.0)
    frames = []
    for k in range(n):
        distance = speed[k] * 0.01
        half_turn = 0.5 * rate[k] * 0.01 * track_m
        frames.append(
            SensorFrame(
                t_ns=round(t[k] * 1e9),
                dt_s=0.01,
                d_left_m=(distance - half_turn) * (1.0 - 0.5 * right_minus_left)
                + rng.normal(0.0, 1e-5),
                d_right_m=(distance + half_turn) * (1.0 + 0.5 * right_minus_left)
                + rng.normal(0.0, 1e-5),
                yaw_rate_rps=rate[k] + bias_rps + rng.normal(0.0, 2e-3),
                accel_x_mps2=0.0,
                accel_y_mps2=0.0,
            )
        )
    return frames, np.cumsum(rate * 0.01)


def test_observability_recovers_a_known_bias_and_scale_difference() -> None:
    frames, _heading = _synthetic_frames(math.radians(-0.4), 5e-4)
    fit = real.observability(frames, 1.5)
    assert fit is not None and fit["n_windows"] == 60 and fit["n_windows_left_out"] == 0
    assert fit["bias_deg_s"] == pytest.approx(-0.4, abs=4 * fit["bias_se_deg_s"])
    assert fit["bias_se_deg_s"] < 0.05
    assert fit["right_minus_left_scale"] == pytest.approx(
        5e-4, abs=4 * fit["right_minus_left_scale_se"]
    )
    assert fit["heading_sigma_data_allow_deg"] == min(
        fit["heading_sigma_at_end_from_gyro_deg"], fit["heading_sigma_at_end_from_wheels_deg"]
    )
    # windows with an invalid frame are left out; too few windows: no fit
    frames[150] = dataclasses.replace(frames[150], gyro_valid=False)
    assert real.observability(frames, 1.5)["n_windows_left_out"] == 1  # type: ignore[index]
    assert real.observability(frames[:300], 1.5) is None


def test_truth_implied_gyro_bias_on_a_known_bias() -> None:
    frames, heading = _synthetic_frames(math.radians(0.3), 0.0)
    t_ns = np.array([f.t_ns for f in frames], dtype=np.int64)
    truth = Track(t_ns[::5], np.zeros(len(t_ns[::5])), np.zeros(len(t_ns[::5])), heading[::5])
    implied = real.truth_implied_gyro_bias(frames, truth, int(t_ns[0]), int(t_ns[-1]))
    assert implied == pytest.approx(0.3, abs=0.01)
    assert real.truth_implied_gyro_bias(frames, truth, int(t_ns[0]), int(t_ns[0])) is None


def test_state_sigma_and_targets() -> None:
    state = {
        "pose_covariance": [4.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, math.radians(2.0) ** 2],
        "covariance_diagonal": {"gyro_bias_residual_rps": math.radians(0.1) ** 2},
    }
    sigma = real.state_sigma(state)
    assert sigma == pytest.approx({"position_m": 2.0, "heading_deg": 2.0, "gyro_bias_deg_s": 0.1})
    assert real.state_sigma(None) is None
    spec = real.load_drive(COMMA_DRIVE)

    def row(end_m: float, heading: float | None, with_sigma: bool) -> dict[str, Any]:
        return {
            "end_error_m": end_m,
            "end_error_pct": end_m / 10.0,
            "heading_error_deg": heading,
            "final_sigma": sigma if with_sigma else None,
        }

    result: dict[str, Any] = {
        "estimators": {"error_model": row(12.0, 3.0, True), "odometry": row(15.0, 1.0, False)},
        "observability": {"heading_sigma_data_allow_deg": 0.9},
        "start_heading": {"error_deg": 0.0},
        "truth": {"heading_source": "orientation"},
    }
    targets = real.check_targets(result, spec)
    assert {k: v["status"] for k, v in targets.items()} == {
        "end_error_at_most_best_baseline": "held",
        "end_error_pct": "held",
        "heading_error_inside_2_sigma": "held",
        "heading_sigma_at_most_twice_data": "missed",
        "gyro_bias_after_every_stop": "n/a",
        "start_heading_error_zero": "held",
    }
    result["truth"] = {"heading_source": "track_chord"}
    result["estimators"]["error_model"]["heading_error_deg"] = None
    targets = real.check_targets(result, spec)
    assert targets["heading_error_inside_2_sigma"]["status"] == "n/a"
    assert targets["heading_error_inside_2_sigma"]["why"] == "the truth has no heading"
    assert targets["start_heading_error_zero"]["status"] == "n/a"
    result["stops"] = [
        {"error_deg_s": 0.01, "start_s": 1.0, "duration_s": 2.0},
        {"error_deg_s": -0.02, "start_s": 9.0, "duration_s": 1.5},
    ]
    assert real.check_targets(result, spec)["gyro_bias_after_every_stop"]["status"] == "held"
    result["stops"][1]["error_deg_s"] = -0.04
    stop_target = real.check_targets(result, spec)["gyro_bias_after_every_stop"]
    assert stop_target["status"] == "missed" and stop_target["measured"] == 0.04


def test_stops_are_found_from_the_wheels_and_scored_against_their_mean_rate() -> None:
    dt = 0.01
    frames = []
    for k in range(600):  # 1 s moving, 2.5 s stopped (flickering by a code), 2.5 s moving
        still = 100 <= k < 350
        d = (2.7e-5 if k % 2 else 0.0) if still else 0.01
        frames.append(SensorFrame(k * 10_000_000, dt, d, d, 0.001 if still else 0.2, 0.0, 0.0))
    states = [{"sensor_errors": {"gyro_bias_rps": 0.0011}} for _ in frames]
    stops = real.stop_biases(frames, states)
    assert len(stops) == 1
    stop = stops[0]
    assert stop["start_s"] == pytest.approx(1.0) and stop["duration_s"] == pytest.approx(2.5)
    assert stop["mean_rate_deg_s"] == pytest.approx(math.degrees(0.001))
    assert stop["error_deg_s"] == pytest.approx(math.degrees(0.0001))
    assert real.stop_biases(frames[:150], states) == []  # 0.5 s: not a stop


def test_the_json_is_strict() -> None:
    report = {"drives": [{"end_error_pct": math.inf, "figures": [1.0, math.nan], "name": "x"}]}
    assert real.finite_or_null(report) == {
        "drives": [{"end_error_pct": None, "figures": [1.0, None], "name": "x"}]
    }
    json.dumps(real.finite_or_null(report), allow_nan=False)
