"""A real drive end to end through the daemon (bench.real_daemon): the comma2k19 drive's
config (bench/drives/comma2k19/drive.toml) with its CAN log replayed onto a python-can
``virtual`` bus by the CAN backend's LogReplayer, the MCAP read back with the real
``mcap`` reader.

- lockstep (as fast as possible) on a 10 s stretch: every topic, /truth/pose equal to the
  ENU truth (services.truth) at the ticks, the start from the latest truth row with the
  truth's orientation heading, finite estimates, and the MCAP's sensor values replayed
  through fresh estimators giving the MCAP's poses exactly;
- a real-time replay (2.5 s): /truth/pose follows the replayed log's clock;
- a missing truth file is refused before the run.
"""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import numpy as np
import pytest

from bench import real, real_daemon
from hal.can.dbc import load_dbc
from services.audit.mcap_read import McapLog, decode
from services.config import load_config
from services.truth import TruthTrack, load_truth

DRIVE = real.DRIVES_DIR / "comma2k19" / real.DRIVE_FILE
SPEC = real.load_drive(DRIVE)
CONFIG = real.config_path(DRIVE, SPEC)
TRUTH_CONFIG = load_config(CONFIG, environ={}).truth
assert TRUTH_CONFIG is not None
TRUTH_FILE = Path(TRUTH_CONFIG.file)
pytestmark = pytest.mark.skipif(
    not (real.ROOT / TRUTH_FILE).is_file() and not TRUTH_FILE.is_file(),
    reason=f"comma2k19 data not found ({TRUTH_FILE})",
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


def _environment(**more: str) -> dict[str, str]:
    """The drive's lockstep environment on a bus channel of this test's own."""
    return {
        **SPEC.run.environment,
        "POSD_HAL__OPTIONS__CHANNEL": f"c2k19-{uuid.uuid4().hex[:8]}",
        **more,
    }


@pytest.fixture(scope="module")
def track() -> TruthTrack:
    assert TRUTH_CONFIG is not None
    return load_truth(TRUTH_CONFIG)


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory) -> real_daemon.DaemonRun:
    out = tmp_path_factory.mktemp("c2k19-lockstep")
    summary, path = real_daemon.run_daemon(
        out, config=CONFIG, duration_s=10.0, environ=_environment()
    )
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
    assert len(run.states) == len(run.tick_t_ns) and run.final_state == run.states[-1]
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
    assert run.config["truth"]["start_heading"] == "orientation"


def test_truth_pose_is_the_enu_truth_at_the_ticks(
    lockstep_run: real_daemon.DaemonRun, track: TruthTrack
) -> None:
    """Lockstep: the tick clock is the log's, so /truth/pose is the track at the ticks."""
    run = lockstep_run
    assert len(run.truth) >= len(run.tick_t_ns)  # every tick inside the track
    t = np.array([p.t_ns for p in run.truth], dtype=np.int64)
    assert t[0] >= track.t_ns[0] and np.all(np.diff(t) == 10_000_000)
    for pose in run.truth[::50]:
        expected = track.at(pose.t_ns)
        assert expected is not None
        assert math.hypot(expected.x_m - pose.x_m, expected.y_m - pose.y_m) < 1e-6
        assert abs(math.remainder(expected.theta_rad - pose.theta_rad, 2 * math.pi)) < 1e-9
    # ENU at the first row: the track starts at the origin, up stays near zero
    assert (track.east_m[0], track.north_m[0]) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert np.max(np.abs(track.up_m[:200])) < 10.0


def test_start_is_the_latest_row_with_the_orientation_heading(
    lockstep_run: real_daemon.DaemonRun, track: TruthTrack
) -> None:
    run = lockstep_run
    begin = run.tick_t_ns[0] - run.period_ns
    row = track.latest_row(begin)
    assert row >= 0 and track.t_ns[row] <= begin < track.t_ns[row + 1]
    assert run.start_row == row, run.start_text
    logged = run.start
    assert logged is not None and logged.t_ns == begin
    # heading: the truth's own orientation at that row (less the stated mounting yaw)
    heading = float(track.heading_rad[row])
    assert logged.theta_rad == pytest.approx(math.remainder(heading, 2 * math.pi), abs=1e-12)
    assert track.velocity_heading_rad is not None
    assert abs(heading - float(track.velocity_heading_rad[row])) < math.radians(0.3)
    # position: the row moved on along that heading by the first wheel speed
    first = run.sensors[run.state_ticks[0]]
    speed = 0.5 * (first["left_wheel"]["value"] + first["right_wheel"]["value"])
    again = track.start_pose(begin, speed, begin)
    assert again is not None
    assert (logged.x_m, logged.y_m) == pytest.approx((again.pose.x_m, again.pose.y_m), abs=1e-9)
    # the first estimate is one tick of driving from it
    pose = run.poses["error_model"][0]
    assert math.hypot(pose.x_m - logged.x_m, pose.y_m - logged.y_m) == pytest.approx(
        speed * 0.01, rel=0.05
    )


def test_same_frames_same_estimates(lockstep_run: real_daemon.DaemonRun) -> None:
    """The MCAP holds everything the estimates came from: its /sensor values through
    fresh estimators (daq.estimators) from its /estimate/start give its poses."""
    run = lockstep_run
    check = real.replay_check(run, real_daemon.frames_from_sensors(run))
    assert check["error_model_sensor_errors_equal"]
    for name in ("error_model", "odometry", "odometry_gyro", "gyrodometry"):
        diff = check[name]
        assert diff["same_t"] and diff["position_m"] < 1e-9 and diff["heading_rad"] < 1e-9, name


def test_realtime_replay_logs_truth_on_the_log_clock(tmp_path: Path, track: TruthTrack) -> None:
    channel = {"POSD_HAL__OPTIONS__CHANNEL": f"c2k19-{uuid.uuid4().hex[:8]}"}
    summary, path = real_daemon.run_daemon(
        tmp_path, config=CONFIG, duration_s=2.5, environ=channel, offline=False
    )
    run = real_daemon.read_run(path)
    assert run.topics >= EXPECTED_TOPICS, EXPECTED_TOPICS - run.topics
    # 2.5 s at 100 Hz: 250 slots; on a loaded machine some are missed (counted, not
    # lost: how many is the daemon bench's business, not this test's)
    assert len(run.tick_t_ns) + summary.missed >= 240
    assert len(run.truth) >= len(run.tick_t_ns) - 5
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
    assert len(gaps) >= len(run.tick_t_ns) - 5 and max(gaps) < 2.0
    x = np.array([p.x_m for p in run.truth])
    y = np.array([p.y_m for p in run.truth])
    # each logged truth pose lies on the truth track (within its 20 Hz chords)
    d = np.hypot(x[:, None] - track.east_m[None, :60], y[:, None] - track.north_m[None, :60])
    assert np.max(np.min(d, axis=1)) < 0.5
    # a car's bus (shared_bus = true): the other ECUs' frames are logged, not faults
    dbc = run.config["hal"]["options"]["dbc"]
    known = {msg.frame_id for msg in load_dbc(dbc).messages}
    frames = McapLog.open(path).messages(["/raw/can"])
    ids = {decode(payload)["arbitration_id"] for _t, _lt, _pt, payload in frames}
    assert ids - known, "the log has frames of IDs outside the DBC"
    assert summary.bus_faults == 0


def test_daemon_refuses_a_missing_truth_file(tmp_path: Path) -> None:
    from services.config import ConfigFileError

    with pytest.raises(ConfigFileError, match=r"truth\.file"):
        real_daemon.run_daemon(
            tmp_path,
            config=CONFIG,
            duration_s=0.5,
            environ=_environment(POSD_TRUTH__FILE=str(tmp_path / "none.csv")),
        )
