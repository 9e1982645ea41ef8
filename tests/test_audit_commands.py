"""``posd inspect | replay | export | plot`` end to end on logs the daemon writes here:
a 3 s real-time run (ends by --duration), a 15 s offline run (the robot drives; a gyro
stuck at its rail and a stopped encoder are injected) and a real-time run killed with
SIGKILL (no summary section). Every figure the tools print is checked against mcap's own
reader (tests.mcap_helpers)."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.daemon_helpers import (
    POSD,
    ROOT,
    only_mcap,
    posd_env,
    run_posd,
    softer_gyro_config,
)
from tests.mcap_helpers import read_tolerant, validate_all

REALTIME_S = 3
OFFLINE_S = 15
FAULTS = (
    '[{kind = "adc_stuck", role = "yaw_rate", start_s = 1.0, end_s = 1.8, code = "high"}, '
    '{kind = "encoder_stop", role = "left_wheel", start_s = 4.0, end_s = 4.5}]'
)
"""injected into the offline run: a gyro at its rail, then a stopped encoder"""


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("audit-logs")
    killed_dir = base / "killed"
    # the killed run starts first and runs while the others are written
    proc = subprocess.Popen(
        [*POSD, "run", "--out", str(killed_dir)],
        cwd=ROOT,
        env=posd_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        done = run_posd("run", "--duration", str(REALTIME_S), "--out", str(base / "rt"))
        assert done.returncode == 0, done.stderr
        offline = run_posd(
            "run",
            "--offline",
            "--duration",
            str(OFFLINE_S),
            "--out",
            str(base / "off"),
            POSD_HAL__OPTIONS__FAULTS=FAULTS,
        )
        assert offline.returncode == 0, offline.stderr
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # at least ~2 s of flushed chunks
            files = list(killed_dir.glob("*.mcap"))
            if files and files[0].stat().st_size > 150_000:
                break
            time.sleep(0.1)
        else:
            pytest.fail("the daemon to be killed wrote nothing")
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    return {
        "rt": only_mcap(base / "rt"),
        "off": only_mcap(base / "off"),
        "killed": only_mcap(killed_dir),
    }


def _one_line_error(proc: subprocess.CompletedProcess[str], command: str, *needles: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"posd {command}: error: "), lines
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


# -- inspect ------------------------------------------------------------------------------


def test_inspect_json_agrees_with_the_mcap_reader(logs: dict[str, Path]) -> None:
    proc = run_posd("inspect", str(logs["rt"]), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    back = read_tolerant(logs["rt"])
    assert back.complete and rep["closed"] is True and rep["read_error"] == ""
    counts = {t["topic"]: t["count"] for t in rep["topics"]}
    assert counts == {t: len(back.by_topic(t)) for t in back.topics()}
    assert rep["messages"] == len(back.messages)
    by_topic = {t["topic"]: t for t in rep["topics"]}
    for topic in ("/daq/timing", "/estimate/state", "/raw/counter/enc_rl", "/truth/pose"):
        # the rate over the topic's own span (a loaded machine misses slots, so it is
        # below 100 Hz by what was missed); the median interval is the tick period
        ts = sorted(m.log_time for m in back.by_topic(topic))
        expected = (len(ts) - 1) / ((ts[-1] - ts[0]) / 1e9)
        assert by_topic[topic]["rate_hz"] == pytest.approx(expected, rel=1e-9), topic
        assert 0.0 < by_topic[topic]["rate_hz"] <= 101.0, topic
        assert by_topic[topic]["median_interval_ms"] == pytest.approx(10.0, abs=0.5)
    times = [m.log_time for _t, m in back.messages]
    assert rep["duration_s"] == pytest.approx((max(times) - min(times)) / 1e9)
    timing = back.decoded("/daq/timing")
    assert rep["timing"]["ticks"] == len(timing)
    assert rep["timing"]["missed"] == sum(len(t["missed_slots"]) for t in timing)
    lat = sorted(t["lateness_ns"] for t in timing)
    assert rep["timing"]["lateness_max_ms"] == lat[-1] / 1e6
    assert lat[0] / 1e6 <= rep["timing"]["lateness_p50_ms"] <= rep["timing"]["lateness_p99_ms"]
    last = back.decoded("/estimate/state")[-1]
    assert rep["distance_m"] == last["distance_m"]
    assert rep["sensor_errors"] == last["sensor_errors"]
    assert set(rep["sensor_error_sigmas"]) == set(last["sensor_errors"])
    assert all(s > 0 for s in rep["sensor_error_sigmas"].values())
    assert rep["end_point_error_m"] is not None and rep["truth_distance_m"] is not None
    diags = back.decoded("/diagnostics")
    assert sum(rep["event_counts"].values()) == len(diags)


def test_inspect_text_lists_change_events(logs: dict[str, Path]) -> None:
    proc = run_posd("inspect", str(logs["off"]))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "closed cleanly" in out
    for needle in ("/estimate/state", "lateness", "missed", "distance", "gyro_bias_rps"):
        assert needle in out, needle
    changes = [
        d
        for d in read_tolerant(logs["off"]).decoded("/diagnostics")
        if d["message"].startswith("change detected")
    ]
    assert changes, "the offline drive should start and stop (zero-velocity changes)"
    for d in changes:
        assert d["message"] in out
    assert "fault      yaw_rate (gyro_z) invalid: saturated" in out
    assert any("gyro_invalid" in d["message"] for d in changes)
    # the stopped encoder is named as such, and which one
    assert any(
        "encoder_stopped" in d["message"] and "the left wheel" in d["message"] for d in changes
    )


def test_inspect_a_killed_log(logs: dict[str, Path]) -> None:
    back = read_tolerant(logs["killed"])
    assert not back.complete
    proc = run_posd("inspect", str(logs["killed"]), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep["closed"] is False and rep["summary_section"] is False
    assert rep["messages"] == len(back.messages) > 0
    assert 0 < rep["bytes_recovered"] <= rep["file_bytes"]
    assert rep["timing"]["ticks"] == len(back.by_topic("/daq/timing")) >= 150
    text = run_posd("inspect", str(logs["killed"])).stdout
    assert "NOT CLOSED" in text and f"recovered {len(back.messages)} messages" in text


# -- replay -------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["rt", "off", "killed"])
def test_replay_with_the_recorded_config_is_bit_identical(
    logs: dict[str, Path], which: str, tmp_path: Path
) -> None:
    out = tmp_path / "cmp.json"
    proc = run_posd("replay", str(logs[which]), "--json", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "bit-identical" in proc.stdout
    assert "%" not in proc.stderr  # no progress bar: stderr is not a terminal
    res = json.loads(out.read_text())
    states = read_tolerant(logs[which]).decoded("/estimate/state")
    dev = res["deviation"]
    assert res["identical"] is True
    assert dev["ticks_compared"] == dev["bit_identical"]
    assert dev["ticks_compared"] >= len(states) - 1 > 100
    assert dev["only_recorded"] == 0
    assert dev["max_position_m"] == 0.0 and dev["end_point_m"] == 0.0
    assert res["file_complete"] is (which != "killed")


def test_replay_with_another_config_writes_a_new_log_and_the_differences(
    logs: dict[str, Path], tmp_path: Path
) -> None:
    other = softer_gyro_config(tmp_path / "softer-gyro.toml")
    new = tmp_path / "replayed.mcap"
    res_path = tmp_path / "cmp.json"
    proc = run_posd(
        "replay",
        str(logs["off"]),
        "--config",
        str(other),
        "--out",
        str(new),
        "--json",
        str(res_path),
        "--progress",
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "100.0%" in proc.stderr and "[####" in proc.stderr  # --progress forces the bar
    res = json.loads(res_path.read_text())
    dev = res["deviation"]
    assert dev["bit_identical"] < dev["ticks_compared"]
    assert dev["max_position_m"] > 0 and dev["rms_position_m"] > 0
    assert dev["max_position_m"] >= dev["rms_position_m"]
    for needle in ("end point", "max", "RMS", str(new)):
        assert needle in proc.stdout
    old = read_tolerant(logs["off"])
    back = read_tolerant(new)
    assert back.complete and validate_all(back) == len(back.messages)
    assert len(back.by_topic("/estimate/state")) == len(old.by_topic("/estimate/state"))
    assert len(back.by_topic("/truth/pose")) == len(old.by_topic("/truth/pose"))
    ex, ey = back.decoded("/estimate/state")[-1]["x_m"], back.decoded("/estimate/state")[-1]["y_m"]
    rec = old.decoded("/estimate/state")[-1]
    assert math.hypot(ex - rec["x_m"], ey - rec["y_m"]) == pytest.approx(dev["end_point_m"])
    cfg = json.loads(back.metadata["posd"]["config_json"])
    assert cfg["prefilter"]["gyro_cutoff_hz"] == 3.0
    assert back.metadata["posd.replay"]["source"] == str(logs["off"])
    # the new log carries its own config: replaying it reproduces it exactly
    from services.audit.replay import replay_log

    again = replay_log(new)
    assert again.identical and again.recorded_config, again.text()


# -- export -------------------------------------------------------------------------------


def test_export_csv_has_units_and_every_message(logs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "csv"
    proc = run_posd("export", str(logs["rt"]), "--format", "csv", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    back = read_tolerant(logs["rt"])
    for topic in back.topics():
        path = out / (topic.strip("/").replace("/", "_") + ".csv")
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
        assert len(rows) - 1 == len(back.by_topic(topic)), topic
        assert rows[0][:2] == ["log_time_ns [ns]", "t_s [s]"]
    with (out / "estimate_state.csv").open(newline="") as fh:
        reader = csv.DictReader(fh)
        header = reader.fieldnames or []
        first = next(reader)
    for col in (
        "x_m [m]",
        "theta_rad [rad]",
        "speed_mps [m/s]",
        "sensor_errors.gyro_bias_rps [rad/s]",
    ):
        assert col in header, (col, header)
    msg = back.decoded("/estimate/state")[0]
    assert float(first["x_m [m]"]) == msg["x_m"]  # repr round trip: exact
    assert int(first["log_time_ns [ns]"]) == back.by_topic("/estimate/state")[0].log_time
    t0 = min(m.log_time for _t, m in back.messages)  # every tick logs all its topics
    assert float(first["t_s [s]"]) == pytest.approx((int(first["log_time_ns [ns]"]) - t0) / 1e9)
    with (out / "sensor_yaw_rate.csv").open(newline="") as fh:
        assert "filtered [rad/s]" in next(csv.reader(fh))


def test_export_tum_loads_in_evo(logs: dict[str, Path], tmp_path: Path) -> None:
    file_interface = pytest.importorskip("evo.tools.file_interface")
    out = tmp_path / "tum"
    proc = run_posd("export", str(logs["off"]), "--format", "tum", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    back = read_tolerant(logs["off"])
    pose_topics = sorted(t for t in back.topics() if t.endswith("/pose") and t != "/raw/can")
    assert "/estimate/pose" in pose_topics and "/truth/pose" in pose_topics
    assert any(t.startswith("/baseline/") for t in pose_topics)
    for topic in pose_topics:
        path = out / (topic.strip("/").replace("/", "_") + ".tum")
        traj = file_interface.read_tum_trajectory_file(str(path))
        msgs = back.decoded(topic)
        assert traj.num_poses == len(msgs)
        last = msgs[-1]["pose"]
        assert traj.positions_xyz[-1][0] == last["position"]["x"]
        assert traj.orientations_quat_wxyz[-1][3] == last["orientation"]["z"]
        stamp = msgs[-1]["timestamp"]
        assert traj.timestamps[-1] == pytest.approx(stamp["sec"] + stamp["nsec"] / 1e9, abs=1e-6)
        # strictly the TUM format: 8 space-separated numbers per line, comments with '#'
        for line in path.read_text().splitlines():
            if not line.startswith("#"):
                assert len([float(v) for v in line.split(" ")]) == 8


def test_export_one_topic(logs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "one"
    proc = run_posd(
        "export",
        str(logs["killed"]),
        "--format",
        "csv",
        "--topic",
        "/daq/timing",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert [p.name for p in out.iterdir()] == ["daq_timing.csv"]


# -- plot ---------------------------------------------------------------------------------


def test_plot_writes_a_png(logs: dict[str, Path], tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    png = tmp_path / "run.png"
    proc = run_posd("plot", str(logs["off"]), "--out", str(png))
    assert proc.returncode == 0, proc.stderr
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width >= 800 and height > width  # trajectory over four time panels


def test_plot_without_matplotlib_says_so(logs: dict[str, Path], tmp_path: Path) -> None:
    shadow = tmp_path / "shadow" / "matplotlib"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('matplotlib hidden by the test')\n")
    env = posd_env(PYTHONPATH=os.pathsep.join([str(shadow.parent), str(ROOT)]))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "plot",
            str(logs["rt"]),
            "--out",
            str(tmp_path / "x.png"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    _one_line_error(proc, "plot", "matplotlib is not installed", "posd[plot]")


# -- user mistakes ------------------------------------------------------------------------


def _in_process(capsys: pytest.CaptureFixture[str], *argv: str) -> subprocess.CompletedProcess[str]:
    """``posd ARGV`` through :func:`services.cli.main` in this process (the same code path
    as the console script, without the interpreter start-up)."""
    from services.cli import main

    capsys.readouterr()
    code = main(list(argv))
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(list(argv), code, out, err)


def test_not_mcap_from_the_console_script(tmp_path: Path) -> None:
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("this is not an MCAP file\n")
    _one_line_error(run_posd("inspect", str(not_mcap)), "inspect", "not an MCAP file")


def test_user_mistakes_get_one_line_and_status_2(
    logs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def posd(*argv: str) -> subprocess.CompletedProcess[str]:
        return _in_process(capsys, *argv)

    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("this is not an MCAP file\n")
    for command in ("inspect", "replay"):
        _one_line_error(posd(command, str(not_mcap)), command, "not an MCAP file", str(not_mcap))
    _one_line_error(
        posd("export", str(not_mcap), "--format", "csv", "--out", str(tmp_path / "o")),
        "export",
        "not an MCAP file",
    )
    _one_line_error(
        posd("plot", str(not_mcap), "--out", str(tmp_path / "o.png")), "plot", "not an MCAP file"
    )
    _one_line_error(posd("inspect", str(tmp_path / "nope.mcap")), "inspect", "no such file")
    rt = str(logs["rt"])
    _one_line_error(
        posd("export", rt, "--format", "csv", "--topic", "/no/such", "--out", str(tmp_path)),
        "export",
        "/no/such",
    )
    _one_line_error(
        posd("export", rt, "--format", "tum", "--topic", "/daq/timing", "--out", str(tmp_path)),
        "export",
        "not a pose topic",
    )
    bad = tmp_path / "bad.toml"
    bad.write_text(
        re.sub(
            r"(?m)^gyro_cutoff_hz\s*=.*$",
            'gyro_cutoff_hz = "fast"',
            (ROOT / "configs" / "virtual.toml").read_text(),
        )
    )
    _one_line_error(posd("replay", rt, "--config", str(bad)), "replay", "gyro_cutoff_hz")
    _one_line_error(
        posd("replay", rt, "--config", str(tmp_path / "none.toml")), "replay", "no such config"
    )
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    _one_line_error(
        posd("export", rt, "--format", "csv", "--out", str(blocker / "sub")), "export", "--out"
    )
    _one_line_error(
        posd("replay", rt, "--out", str(tmp_path / "no-dir" / "x.mcap")), "replay", "--out"
    )
    _one_line_error(posd("replay", rt, "--out", rt), "replay", "--out")  # the input itself
    _one_line_error(posd("plot", rt, "--out", str(tmp_path / "no-dir" / "x.png")), "plot", "--out")
    assert not (tmp_path / "no-dir").exists()
