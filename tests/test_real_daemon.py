"""The comma2k19 RAV4 drive end to end through the daemon (issue 6): configs/comma2k19.toml,
the log replayed onto a python-can ``virtual`` bus by the CAN backend's LogReplayer, the
MCAP read back with the real ``mcap`` reader.

- lockstep (as fast as possible) on a 10 s stretch: every topic, /truth/pose equal to the
  ENU ground truth (bench.comma2k19's own loader) at the ticks, the start from the
  latest ground-truth row only, finite estimates, and the MCAP's sensor values replayed
  through fresh estimators giving the MCAP's poses exactly;
- a real-time replay (2.5 s): /truth/pose follows the replayed log's clock;
- bench.real's daemon path against its offline path on a 20 s stretch, within
  bench.real.DAEMON_TOLERANCE (the baselines; the error model's spread is reported, see
  bench.real.DAEMON_VS_OFFLINE);
- services.truth: the WGS-84 ENU conversion, the interpolation, the start rule, and
  clear errors for a bad file.
"""

from __future__ import annotations

import dataclasses
import math
import uuid
from pathlib import Path

import numpy as np
import pytest

from bench import real, real_daemon
from bench.comma2k19 import data_dir, load_drive, load_ground_truth
from bench.trajectory_metrics import Track
from hal.can.dbc import load_dbc
from services.audit.mcap_read import McapLog, decode
from services.truth import TruthFileError, TruthTrack, load_ecef_csv

DATA = data_dir()
GT = DATA / "ground_truth_ecef.csv"
pytestmark = pytest.mark.skipif(
    not (DATA / "can.log").is_file(), reason=f"comma2k19 data not found in {DATA}"
)

EXPECTED_TOPICS = {
    "/raw/can",
    "/raw/code/wheel_speed_rl",
    "/raw/code/wheel_speed_rr",
    "/raw/code/yaw_rate",
    "/raw/code/accel_x",
    "/raw/code/accel_y",
    "/raw/code/steer_angle",
    "/sensor/left_wheel",
    "/sensor/right_wheel",
    "/sensor/yaw_rate",
    "/sensor/accel_x",
    "/sensor/accel_y",
    "/sensor/steering",
    "/estimate/pose",
    "/estimate/state",
    "/estimate/start",
    "/tf",
    "/truth/pose",
    "/diagnostics",
    "/daq/timing",
    "/baseline/odometry/pose",
    "/baseline/odometry_gyro/pose",
    "/baseline/gyrodometry/pose",
    "/baseline/accelerometer_only/pose",
}


def _channel() -> dict[str, str]:
    return {"POSD_HAL__OPTIONS__CHANNEL": f"c2k19-{uuid.uuid4().hex[:8]}"}


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> real_daemon.DaemonRun:
    out = tmp_path_factory.mktemp("c2k19-lockstep")
    summary, path = real_daemon.run_daemon(out, duration_s=10.0, overrides=_channel())
    assert summary.ticks == 1000 and summary.missed == 0
    assert summary.messages_dropped == 0 and summary.fusion_errors == 0
    return real_daemon.read_run(path)


def test_lockstep_mcap_has_every_topic_and_finite_estimates(
    lockstep_run: real_daemon.DaemonRun,
) -> None:
    run = lockstep_run
    assert run.complete
    assert run.topics >= EXPECTED_TOPICS, EXPECTED_TOPICS - run.topics
    assert any(t.startswith("/fusion/status/") for t in run.topics)
    # one pose per fused tick on every estimator; the start waits at most a couple of
    # ticks for the first wheel speed
    assert 995 <= len(run.tick_t_ns) <= 1000
    for name, poses in run.poses.items():
        assert len(poses) == len(run.tick_t_ns), name
        assert all(
            math.isfinite(p.x_m) and math.isfinite(p.y_m) and math.isfinite(p.theta_rad)
            for p in poses
        ), name
    assert all(math.isfinite(v) for v in run.sensor_errors.values())
    assert {"gyro_bias_rps", "wheel_scale_left", "wheel_scale_right"} <= set(run.sensor_errors)
    # 10 s at 8-20 m/s: the error model stays within a few metres of the truth
    last = run.poses["error_model"][-1]
    truth_last = run.truth[-1]
    assert truth_last.t_ns == last.t_ns
    assert math.hypot(last.x_m - truth_last.x_m, last.y_m - truth_last.y_m) < 5.0


def test_truth_pose_is_the_enu_ground_truth_at_the_ticks(
    lockstep_run: real_daemon.DaemonRun,
) -> None:
    run = lockstep_run
    truth = load_ground_truth(GT)  # bench.comma2k19's own reader, not services.truth
    rows = Track.from_poses(truth.poses())
    assert len(run.truth) >= len(run.tick_t_ns)  # every tick inside the track
    t = np.array([p.t_ns for p in run.truth], dtype=np.int64)
    assert t[0] >= rows.t_ns[0] and np.all(np.diff(t) == 10_000_000)
    at = rows.at(t)
    x = np.array([p.x_m for p in run.truth])
    y = np.array([p.y_m for p in run.truth])
    th = np.array([p.theta_rad for p in run.truth])
    assert np.max(np.hypot(at.x_m - x, at.y_m - y)) < 1e-6
    assert np.max(np.abs(np.remainder(at.theta_rad - th + math.pi, 2 * math.pi) - math.pi)) < 1e-9
    # ENU at the first row: the track starts at the origin, up stays near zero
    assert truth.east_m[0] == pytest.approx(0.0, abs=1e-6)
    assert truth.north_m[0] == pytest.approx(0.0, abs=1e-6)
    assert np.max(np.abs(truth.up_m[: 20 * 10])) < 10.0


def test_start_uses_only_the_latest_row_and_the_first_wheel_speed(
    lockstep_run: real_daemon.DaemonRun,
) -> None:
    run = lockstep_run
    track = load_ecef_csv(GT)
    begin = run.tick_t_ns[0] - run.period_ns
    row = int(np.searchsorted(track.t_ns, begin, side="right")) - 1
    assert row >= 0 and track.t_ns[row] <= begin < track.t_ns[row + 1]
    assert f"row {row} " in run.start_text, run.start_text
    start = real_daemon.daemon_start_pose(run, GT)
    # the same start from a track cut after that row: no later row was needed
    cut = TruthTrack(
        path=track.path,
        t_ns=track.t_ns[: row + 1],
        east_m=track.east_m[: row + 1],
        north_m=track.north_m[: row + 1],
        up_m=track.up_m[: row + 1],
        heading_rad=track.heading_rad[: row + 1],
        speed_mps=track.speed_mps[: row + 1],
        enu=track.enu,
    )
    first = run.sensors[run.state_ticks[0]]
    speed = 0.5 * (first["left_wheel"]["value"] + first["right_wheel"]["value"])
    again = cut.start_pose(begin, speed, begin)
    assert again is not None and again.pose == start
    # and it is what the daemon logged on /estimate/start (heading via its quaternion)
    logged = run.start
    assert logged is not None and logged.t_ns == start.t_ns
    assert (logged.x_m, logged.y_m) == (start.x_m, start.y_m)
    assert logged.theta_rad == pytest.approx(start.theta_rad, abs=1e-12)
    # the first estimate is one tick of driving from it
    pose = run.poses["error_model"][0]
    assert math.hypot(pose.x_m - start.x_m, pose.y_m - start.y_m) == pytest.approx(
        speed * 0.01, rel=0.05
    )


def test_same_frames_same_estimates(lockstep_run: real_daemon.DaemonRun) -> None:
    """The MCAP holds everything the estimates came from: its /sensor values through
    fresh estimators (daq.estimators) from the recomputed start give its poses."""
    import tomllib

    from fusion.types import VehicleGeometry

    run = lockstep_run
    with real_daemon.CONFIG.open("rb") as fh:
        doc = tomllib.load(fh)
    frames = real_daemon.frames_from_sensors(run)
    start = real_daemon.daemon_start_pose(run, GT)
    poses, errors = real_daemon.replay_estimators(
        frames, start, VehicleGeometry(**doc["vehicle"]), doc["fusion"]
    )
    for name, replayed in poses.items():
        diff = real_daemon.max_pose_difference(replayed, run.poses[name])
        assert diff["same_t"] and diff["position_m"] < 1e-9 and diff["heading_rad"] < 1e-9, name
    assert errors == run.sensor_errors


def test_realtime_replay_logs_truth_on_the_log_clock(tmp_path: Path) -> None:
    summary, path = real_daemon.run_daemon(
        tmp_path, duration_s=2.5, realtime=True, overrides=_channel()
    )
    run = real_daemon.read_run(path)
    assert run.topics >= EXPECTED_TOPICS, EXPECTED_TOPICS - run.topics
    assert len(run.truth) >= 200 and len(run.tick_t_ns) >= 200
    # the start is the first row moved on by the wheel speed: near the origin, and every
    # logged truth pose is on the ENU track near where the estimate is
    first = run.poses["error_model"][0]
    assert math.hypot(first.x_m, first.y_m) < 3.0
    by_t = {p.t_ns: p for p in run.truth}
    gaps = [
        math.hypot(p.x_m - by_t[p.t_ns].x_m, p.y_m - by_t[p.t_ns].y_m)
        for p in run.poses["error_model"]
        if p.t_ns in by_t
    ]
    assert len(gaps) >= 200 and max(gaps) < 2.0
    truth = load_ground_truth(GT)
    x = np.array([p.x_m for p in run.truth])
    y = np.array([p.y_m for p in run.truth])
    # each logged truth pose lies on the ground-truth track (within its 20 Hz chords)
    d = np.hypot(x[:, None] - truth.east_m[None, :60], y[:, None] - truth.north_m[None, :60])
    assert np.max(np.min(d, axis=1)) < 0.5
    assert summary.missed <= 5
    # a car's bus (shared_bus = true): the other ECUs' frames are logged, not faults
    known = {msg.frame_id for msg in load_dbc(str(DATA / "toyota_2017.dbc")).messages}
    frames = McapLog.open(path).messages(["/raw/can"])
    ids = {decode(payload)["arbitration_id"] for _t, _lt, _pt, payload in frames}
    assert ids - known, "the log has frames of IDs outside the DBC"
    assert summary.bus_faults == 0


def test_bench_daemon_path_reproduces_offline_within_tolerance() -> None:
    drive = load_drive()
    short = dataclasses.replace(drive, frames=drive.frames[:2000])  # the first 20 s
    offline = real.evaluate(short, diagnostics=False, sensitivity=False)
    report = real.evaluate_daemon(
        short, offline, duration_s=20.2, overrides=_channel(), sensitivity=False
    )
    assert report["mode"].startswith("lockstep")
    check = report["replay_check"]
    assert check["error_model_sensor_errors_equal"]
    for name in real.AGREEMENT_CHECKED:
        assert check[name]["position_m"] < 1e-9, name
    assert report["truth_pose_check"]["max_position_difference_m"] < 1e-6
    assert report["config_fusion_equals_offline_params"]
    inputs = report["input_difference"]
    assert inputs["left_distance_m_max"] < 0.02 and inputs["right_distance_m_max"] < 0.02
    assert inputs["wheel_heading_deg_max"] < 0.3 and inputs["yaw_rate_heading_deg_max"] < 0.1
    for name in ("odometry", "odometry_gyro", "gyrodometry"):
        within = report["agreement_with_offline"][name]["within_tolerance"]
        assert all(within.values()), (name, report["agreement_with_offline"][name])
    model = report["estimators"]["error_model"]
    assert all(math.isfinite(model[k]) for k in ("end_error_m", "heading_error_deg"))
    assert "yaw_rate_bias_deg_s" in report["agreement_with_offline"]["error_model"]["delta"]


# --- services.truth -----------------------------------------------------------------------


def test_truth_track_matches_bench_loader_and_interpolates() -> None:
    track = load_ecef_csv(GT)
    bench_truth = load_ground_truth(GT)
    assert np.array_equal(track.t_ns, bench_truth.t_ns)
    assert np.max(np.abs(track.east_m - bench_truth.east_m)) < 1e-9
    assert np.max(np.abs(track.heading_rad - bench_truth.heading_rad)) < 1e-12
    t0, t1 = int(track.t_ns[3]), int(track.t_ns[4])
    mid = track.at((t0 + t1) // 2)
    assert mid is not None
    assert mid.x_m == pytest.approx(0.5 * (track.east_m[3] + track.east_m[4]), abs=1e-6)
    assert track.at(int(track.t_ns[0]) - 1) is None and track.at(int(track.t_ns[-1]) + 1) is None
    # a start between rows uses the earlier row only
    start = track.start_pose(t0 + 20_000_000, 10.0, 0)
    assert start is not None and start.row == 3
    heading = track.heading_rad[3]
    assert start.pose.x_m == pytest.approx(track.east_m[3] + 0.2 * math.cos(heading))
    assert start.pose.y_m == pytest.approx(track.north_m[3] + 0.2 * math.sin(heading))
    assert track.start_pose(int(track.t_ns[0]) - 1, 10.0, 0) is None


def test_truth_file_errors_name_the_file_and_line(tmp_path: Path) -> None:
    lines = GT.read_text().splitlines()
    bad = tmp_path / "gt.csv"
    bad.write_text("\n".join([lines[0], lines[1], lines[2].replace(",", ",x", 1)]) + "\n")
    with pytest.raises(TruthFileError, match=r"gt\.csv: line 3"):
        load_ecef_csv(bad)
    bad.write_text("t,a,b\n1,2,3\n")
    with pytest.raises(TruthFileError, match="line 1: expected the columns"):
        load_ecef_csv(bad)
    bad.write_text("\n".join([lines[0], lines[2], lines[1]]) + "\n")
    with pytest.raises(TruthFileError, match="line 3: t_boot_s not increasing"):
        load_ecef_csv(bad)
    with pytest.raises(TruthFileError, match="no such ground-truth file"):
        load_ecef_csv(tmp_path / "missing.csv")


def test_daemon_refuses_a_missing_truth_file(tmp_path: Path) -> None:
    from services.config import ConfigFileError

    with pytest.raises(ConfigFileError, match=r"truth\.file"):
        real_daemon.run_daemon(
            tmp_path,
            duration_s=0.5,
            overrides={**_channel(), "POSD_TRUTH__FILE": str(tmp_path / "none.csv")},
        )
