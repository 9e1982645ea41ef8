"""``posd fleet scan`` / ``posd fleet report`` (issue 17) on logs the daemon writes.

The logs: ``posd run --offline`` on the virtual robot, three robots by ``mcap.robot_id``
(``alpha`` twice, ``beta``, ``gamma`` rotated into six files), a copy of beta's log cut
short (recovered), a corrupt file and a foreign MCAP. The scans run on a ``LocalCluster``
in threads where only the table matters, and on real worker processes for the command
line and for the worker killed mid-task.
"""

from __future__ import annotations

import functools
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import duckdb
import pandas as pd
import pytest

from services import cli
from services.audit.replay import replay_log
from services.fleet import report as fleet_report
from services.fleet import scan as fleet_scan
from services.fleet import table as fleet_table
from tests.daemon_helpers import ROOT, posd_env, softer_gyro_config


@contextmanager
def _env(**values: str) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@dataclass
class Fleet:
    root: Path
    logs: Path
    corrupt: Path
    foreign: Path
    torn: Path
    replayed: Path
    files: int
    logs_expected: int


def _foreign_mcap(path: Path) -> None:
    from mcap.writer import Writer

    with path.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="someone else's recorder")
        schema = w.register_schema("x.Y", "jsonschema", b"{}")
        channel = w.register_channel("/other", "json", schema)
        for i in range(10):
            w.add_message(channel, i * 10_000_000, b'{"a": 1}', i * 10_000_000)
        w.finish()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Fleet:
    root = tmp_path_factory.mktemp("fleet")
    logs = root / "logs"
    rotate = {"POSD_MCAP__ROTATE_MB": "0.08"}
    for robot, extra in (("alpha", {}), ("alpha", {}), ("beta", {}), ("gamma", rotate)):
        with _env(POSD_MCAP__ROBOT_ID=robot, POSD_MCAP__CHUNK_SIZE_KB="16", **extra):
            run = ["run", "--offline", "--duration", "3", "--out", str(logs / robot)]
            assert cli.main(run) == 0
    assert len(list((logs / "gamma").glob("*.mcap"))) > 2  # rotated
    (beta,) = (logs / "beta").glob("*.mcap")
    torn = logs / "copies" / beta.name
    torn.parent.mkdir()
    data = beta.read_bytes()
    torn.write_bytes(data[: len(data) // 2])  # a copy cut short: no footer
    corrupt = logs / "corrupt.mcap"
    corrupt.write_bytes(random.Random(17).randbytes(4096))
    foreign = logs / "foreign.mcap"
    _foreign_mcap(foreign)
    replayed = logs / "replays" / "alpha-replay.mcap"
    replayed.parent.mkdir()
    first_alpha = sorted((logs / "alpha").glob("*.mcap"))[0]
    soft = softer_gyro_config(root / "soft.toml")
    replay_log(first_alpha, config_path=str(soft), out=replayed)  # a replay's output
    files = len(list(logs.rglob("*.mcap")))
    return Fleet(root, logs, corrupt, foreign, torn, replayed, files, logs_expected=8)


# -- the scan -------------------------------------------------------------------------------


def test_scan_one_row_per_log(fleet: Fleet, tmp_path: Path) -> None:
    out = tmp_path / "fleet.parquet"
    result = fleet_scan.scan([str(fleet.logs)], out, workers=2, processes=False)
    assert (result.scanned, result.files, result.rows) == (8, fleet.files, 8)
    assert not fleet_table.parts_dir(out).exists()  # merged and removed

    df = pd.read_parquet(out)
    assert len(df) == 8 and df["log_key"].is_unique
    replayed = df[df["log_key"] == str(fleet.replayed)].iloc[0]
    assert replayed["ok"] and replayed["replay_of"] == str(sorted(fleet.logs.glob("alpha/*"))[0])
    good = df[df["ok"] & df["replay_of"].isna()]
    assert sorted(good["robot_id"]) == ["alpha", "alpha", "beta", "beta", "gamma"]
    assert good["start_utc"].dt.tz is not None
    gamma = good[good["robot_id"] == "gamma"].iloc[0]
    assert gamma["n_files"] > 2 and gamma["ticks"] == 300 and gamma["missed_ticks"] == 0
    assert list(gamma["files"]) == sorted(gamma["files"])  # the run's files in order
    for _, row in good.iterrows():
        full = row["log_key"] != str(fleet.torn)
        assert 2.9 < row["duration_s"] < 3.1 or not full, row["log_key"]
        for name in (
            "wheel_scale_left",
            "wheel_scale_right",
            "track_correction_m",
            "gyro_bias_rps",
        ):
            assert math.isfinite(row[f"est_{name}"]) and row[f"est_{name}_sigma"] > 0
        assert row["lateness_p99_ms"] >= 0 and (row["distance_m"] > 0.1 or not full)
        assert dict(row["change_causes"]).get("zero_velocity", 0) >= 1  # it starts at rest
        assert row["changes"] == sum(dict(row["change_causes"]).values())
    closed = good[good["integrity"] == "closed"]
    assert len(closed) == 4 and closed["closed"].all()
    torn = df[df["log_key"] == str(fleet.torn)].iloc[0]
    assert torn["ok"] and torn["integrity"] == "recovered" and not torn["closed"]
    assert 0 < torn["ticks"] < 300 and torn["robot_id"] == "beta"
    corrupt = df[df["log_key"] == str(fleet.corrupt)].iloc[0]
    assert not corrupt["ok"] and corrupt["error_kind"] == "log"
    assert "not an MCAP file" in corrupt["error"] and str(fleet.corrupt) in corrupt["error"]
    foreign = df[df["log_key"] == str(fleet.foreign)].iloc[0]
    assert not foreign["ok"] and "not a posd log" in foreign["error"]
    assert "someone else's recorder" in foreign["error"]

    con = duckdb.connect()
    rows = con.execute(
        "SELECT robot_id, count(*) AS logs, sum(ticks) AS ticks, max(lateness_p99_ms) "
        f"FROM '{out}' WHERE ok GROUP BY robot_id ORDER BY robot_id"
    ).fetchall()
    assert [(r[0], r[1]) for r in rows] == [("alpha", 3), ("beta", 2), ("gamma", 1)]
    assert rows[2][2] == 300
    (errors,) = con.execute(f"SELECT count(*) FROM '{out}' WHERE error IS NOT NULL").fetchone()
    assert errors == 2
    (zv,) = con.execute(
        f"SELECT sum(change_causes['zero_velocity']) FROM '{out}' WHERE robot_id = 'alpha'"
    ).fetchone()
    assert zv >= 3

    report = fleet_report.report(out, tmp_path / "report", plots=False)
    assert (report.robots, report.logs) == (3, 5)  # no replay output, no bad file
    assert {t.robot_id for t in report.trends} == set()  # fewer than 3 logs a robot


def _dies_once(marker: Path, task: fleet_scan.LogTask, config: str | None) -> dict[str, Any]:
    """scan_log, except that beta's first attempt kills its worker process outright."""
    if task.robot_id == "beta" and not marker.exists():
        marker.touch()
        os._exit(3)
    return fleet_scan.scan_log(task, config)


def test_scan_with_config_replays_every_log(fleet: Fleet, tmp_path: Path) -> None:
    out = tmp_path / "replayed.parquet"
    config = softer_gyro_config(tmp_path / "soft.toml")
    logs = [str(fleet.logs / "beta"), str(fleet.logs / "gamma"), str(fleet.corrupt)]
    result = fleet_scan.scan(logs, out, config=str(config), workers=2, processes=False)
    assert result.rows == 3 and result.errors == 1  # the corrupt file
    df = duckdb.sql(f"SELECT * FROM '{out}' WHERE ok ORDER BY robot_id").df()
    assert df["robot_id"].tolist() == ["beta", "gamma"]
    for _, row in df.iterrows():
        assert pd.isna(row["replay_error"]), row["replay_error"]
        assert row["replay_config"] == str(config)
        assert row["replay_ticks"] == row["ticks"] == 300  # gamma: its files as one run
        assert row["replay_max_position_m"] >= row["replay_end_point_m"] >= 0
        assert row["replay_max_heading_rad"] > 0  # a 3 Hz gyro prefilter moves the heading
        assert math.isfinite(row["replay_est_gyro_bias_rps"])
        assert row["replay_est_gyro_bias_rps_sigma"] > 0 and row["replay_changes"] >= 0
    for d in ("beta", "gamma"):
        assert not list((fleet.logs / d).glob("*replay*"))  # nothing written beside the logs


def test_cli_scan_on_the_embedded_cluster_of_processes(
    fleet: Fleet, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``posd fleet scan`` as a user runs it: a ``LocalCluster`` of worker processes."""
    out = tmp_path / "gamma.parquet"
    args = ["fleet", "scan", str(fleet.logs / "gamma"), "--out", str(out), "--workers", "1"]
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    assert "1 logs (" in printed and "on 1 workers" in printed, printed
    (row,) = pd.read_parquet(out).to_dict("records")
    assert row["ok"] and row["robot_id"] == "gamma" and row["n_files"] > 2
    assert cli.main([*args, "--resume"]) == 0  # all done: no cluster started
    printed = capsys.readouterr().out
    assert "0 logs (0 files)" in printed and "skipped" in printed and "(1 rows)" in printed


def _interrupts(parts: Path, task: fleet_scan.LogTask, config: str | None) -> Any:
    """scan_log, slowed down; once two rows are in the table's parts, a SIGINT to the scan
    (Ctrl-C). (Files, not a list: Dask pickles the task, so a list would be a copy.)"""
    if len(list(parts.glob("part-*.parquet"))) >= 2:
        os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.3)
    return fleet_scan.scan_log(task, config)


def test_interrupted_scan_resumes(fleet: Fleet, tmp_path: Path) -> None:
    out = tmp_path / "fleet.parquet"
    slow = functools.partial(_interrupts, fleet_table.parts_dir(out))

    first = fleet_scan.scan(
        [str(fleet.logs)], out, workers=1, processes=False, task=slow, batch_rows=1
    )
    assert first.interrupted and 2 <= first.rows < 8
    done = set(pd.read_parquet(out)["log_key"])
    assert len(done) == first.rows

    second = fleet_scan.scan([str(fleet.logs)], out, workers=2, processes=False, resume=True)
    assert second.skipped_files > 0 and second.scanned == 8 - len(done)
    df = pd.read_parquet(out)
    assert len(df) == 8 and df["log_key"].is_unique  # each log exactly once
    assert done <= set(df["log_key"])
    again = fleet_scan.scan([str(fleet.logs)], out, workers=1, processes=False, resume=True)
    assert again.scanned == 0 and again.rows == 8


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["scan", "{missing}", "--out", "{out}"], "no such file or directory"),
        (["scan", "{root}/nothing-*.mcap", "--out", "{out}"], "the pattern matches no file"),
        (["scan", "{logs}", "--out", "{root}"], "is a directory, not a table file"),
        (["scan", "{logs}", "--out", "{out}", "--config", "{missing}"], "no such config file"),
        (
            ["scan", "{logs}", "--out", "{out}", "--scheduler", "tcp://x:1", "--workers", "2"],
            "--workers: only for the embedded cluster",
        ),
        (["report", "{corrupt}", "--out", "{root}/r"], "not a Parquet table"),
        (["report", "{missing}", "--out", "{root}/r"], "no such table"),
    ],
)
def test_user_mistakes_are_one_line(
    fleet: Fleet, tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    values = {
        "missing": str(tmp_path / "missing"),
        "out": str(tmp_path / "t.parquet"),
        "root": str(tmp_path),
        "logs": str(fleet.logs),
        "corrupt": str(fleet.corrupt),
    }
    assert cli.main(["fleet", *(a.format(**values) for a in args)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"posd fleet {args[0]}: error: "), err
    assert message in err[0]


def test_event_causes_are_counted_past_inspects_listing(tmp_path: Path) -> None:
    """More events than ``posd inspect`` lists (50 a kind): the causes are still counted
    in full, from the file's /diagnostics."""
    from mcap.writer import Writer

    from daq import messages as m
    from services.audit.inspect import MAX_LISTED, inspect_log

    path = tmp_path / "many-events.mcap"
    texts = ["change detected: wheel_slip on wheels"] * (MAX_LISTED + 10)
    texts += ["yaw_rate (gyro_z) invalid: saturated: code 1023 at a rail"] * (MAX_LISTED + 5)
    texts += ["change detected: gyro_invalid on hal: samples marked invalid by the HAL"] * 3
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        channel = w.register_channel("/diagnostics", "json", w.register_schema("x", "", b""))
        for i, text in enumerate(texts):
            level = m.LOG_WARNING if "invalid" in text else m.LOG_INFO
            name = "posd.sensor" if text.startswith("yaw_rate") else "posd.fusion"
            payload = json.dumps({"level": level, "name": name, "message": text}).encode()
            w.add_message(channel, i * 1000, payload, i * 1000)
        w.finish()
    report = inspect_log(path)
    assert len(report.events) < len(texts)  # inspect's list is capped
    faults, changes = fleet_scan._event_causes([report], [str(path)])
    assert changes == {"wheel_slip": MAX_LISTED + 10, "gyro_invalid": 3}
    assert faults == {"posd.sensor: yaw_rate invalid: saturated": MAX_LISTED + 5}


def test_robot_id_defaults_to_the_host(tmp_path: Path) -> None:
    from services.config import load_config

    config = load_config(ROOT / "configs" / "virtual.toml", environ={})
    assert config.mcap.robot_id  # the host name, made valid
    named = load_config(
        ROOT / "configs" / "virtual.toml", environ={"POSD_MCAP__ROBOT_ID": "rover-7"}
    )
    assert named.mcap.robot_id == "rover-7"


# -- the report -----------------------------------------------------------------------------


def _synthetic_table(path: Path, *, wear_per_day: float) -> Path:
    """Three robots x 14 daily logs: each estimate the truth plus noise at its sigma;
    ``wear``'s right tyre loses radius, its wheel scale (reading error) rising by
    ``wear_per_day`` a day (each wheel's estimate independent here, unlike the filter's
    split: tests/test_fleet_simulated.py); ``shaky``'s gyro bias
    scatters at 5x its sigma run to run (a turn-on bias), with no trend."""
    rng = random.Random(5)
    t0 = datetime(2026, 11, 1, 8, 0, tzinfo=UTC)
    rows = []
    for robot in ("steady", "wear", "shaky"):
        for day in range(14):
            row: dict[str, Any] = {
                "log_key": f"/logs/{robot}/{day}.mcap",
                "robot_id": robot,
                "start_utc": t0 + timedelta(days=day, minutes=rng.uniform(0, 300)),
                "ok": True,
            }
            for name, sigma in (
                ("wheel_scale_left", 2e-4),
                ("wheel_scale_right", 2e-4),
                ("track_correction_m", 1e-4),
                ("gyro_bias_rps", 1e-4),
            ):
                value = rng.gauss(0.0, sigma)
                if robot == "wear" and name == "wheel_scale_right":
                    value += wear_per_day * day
                if robot == "shaky" and name == "gyro_bias_rps":
                    value = rng.gauss(0.0, 5 * sigma)
                row[f"est_{name}"] = value
                row[f"est_{name}_sigma"] = sigma * rng.uniform(0.8, 1.2)
            rows.append(row)
    fleet_table.write_atomic(fleet_table.to_arrow(rows), path)
    return path


def test_report_flags_the_worn_wheel_and_nothing_else(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    table = _synthetic_table(tmp_path / "synthetic.parquet", wear_per_day=2e-4)
    out = tmp_path / "report"
    assert cli.main(["fleet", "report", str(table), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "3 robots, 42 audited logs, 12 trend tests" in text
    tests = pd.read_csv(out / "drift.csv")
    assert len(tests) == 12
    flagged = tests[tests["flagged"]]
    # one tyre wearing moves the wheels' difference by its drift and their mean by half
    assert list(zip(flagged["robot_id"], flagged["parameter"], strict=True)) == [
        ("wear", "wheel_scale_difference"),
        ("wear", "wheel_scale_mean"),
    ]
    diff, mean = flagged.to_dict("records")
    assert abs(diff["slope_per_day"] - 2e-4) < 4 * diff["slope_se_per_day"] < 1e-4
    assert abs(mean["slope_per_day"] - 1e-4) < 4 * mean["slope_se_per_day"] < 5e-5
    assert diff["reading"].startswith("right tyre losing radius")
    assert "wear" in text and "right tyre losing radius" in text
    shaky = tests[(tests["robot_id"] == "shaky") & (tests["parameter"] == "gyro_bias_rps")]
    assert shaky["birge_ratio"].iloc[0] > 2 and shaky["test"].iloc[0] == "t(12)"
    for robot in ("steady", "wear", "shaky"):
        assert (out / f"{robot}.png").stat().st_size > 10_000


def test_report_without_drift_flags_nothing(tmp_path: Path) -> None:
    table = _synthetic_table(tmp_path / "synthetic.parquet", wear_per_day=0.0)
    result = fleet_report.report(table, tmp_path / "report", plots=False)
    assert len(result.trends) == 12 and result.flagged == []
    assert "no drift beyond the significance" in result.text()


def test_weighted_trend_recovers_a_slope() -> None:
    days = [0.0, 1.0, 2.0, 3.0, 4.0]
    sigmas = [1.0, 2.0, 1.0, 2.0, 1.0]
    values = [1.0 + 0.5 * d for d in days]  # exactly on a line: chi^2 = 0
    slope, se, stat, test, p, birge = fleet_report.weighted_trend(days, values, sigmas)
    w = [1 / s**2 for s in sigmas]
    tw = sum(a * b for a, b in zip(w, days, strict=True)) / sum(w)
    expected_se = 1 / math.sqrt(sum(a * (d - tw) ** 2 for a, d in zip(w, days, strict=True)))
    assert slope == pytest.approx(0.5) and se == pytest.approx(expected_se)
    assert test == "z" and birge == pytest.approx(0.0, abs=1e-9)
    assert stat == pytest.approx(0.5 / expected_se)
    assert p == pytest.approx(math.erfc(stat / math.sqrt(2)))  # two-sided normal


def test_the_embedded_cluster_leaves_dasks_default_port_alone() -> None:
    """A second scan on one machine (two CI runs, two operators) must not collide on
    8787: the embedded scheduler's HTTP server, served even without a dashboard, takes a
    free loopback port, so no "Port 8787 is already in use" warning (an error here)."""
    holder = socket.socket()
    try:
        holder.bind(("127.0.0.1", 8787))
        holder.listen()
    except OSError:
        pass  # 8787 is taken already: the very case
    try:
        cluster = fleet_scan.Cluster(None, workers=1, processes=False)
        try:
            port = cluster.cluster.scheduler.http_server.port
            assert port != 8787
            assert cluster.cluster.scheduler.http_server.address == "127.0.0.1"
            assert cluster.workers == 1
        finally:
            cluster.close()
    finally:
        holder.close()


def _callback_periods_ms(dask_worker: Any) -> dict[str, float]:
    return {k: float(v.callback_time) for k, v in dask_worker.periodic_callbacks.items()}


def _trim_threshold() -> str | None:
    return os.environ.get("MALLOC_TRIM_THRESHOLD_")


def test_the_embedded_workers_run_with_the_quiet_event_loop() -> None:
    """The embedded cluster's settings reach its worker processes through the nannies:
    the event loop's health tick, memory monitor and system monitor at 1 s / 1 s / 2 s
    (each wake-up is a GIL hand-over by the task's thread), no statistical profiler, and
    glibc's heap as the scan's own environment has it (Dask's nanny would set
    MALLOC_TRIM_THRESHOLD_=65536: a replay task then re-faults the pages it frees)."""
    ours = _trim_threshold()
    cluster = fleet_scan.Cluster(None, workers=1, processes=True)
    try:
        (periods,) = cluster.client.run(_callback_periods_ms).values()
        (workers_trim,) = cluster.client.run(_trim_threshold).values()
        scheduler = _callback_periods_ms(cluster.cluster.scheduler)
    finally:
        cluster.close()
    assert workers_trim == ours
    assert periods["tick"] == 1000.0 and scheduler["tick"] == 1000.0
    assert periods["memory_monitor"] == 1000.0
    assert periods["monitor"] == 2000.0
    assert "profile" not in periods and "profile-cycle" not in periods


# -- a real cluster: scheduler and worker as their own processes ---------------------------


@pytest.mark.slow
def test_separate_scheduler_and_worker_processes(
    fleet: Fleet, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``dask scheduler`` and ``dask worker`` (with its nanny) started here as their own
    processes, the code path of a real cluster: a worker process killed mid-task is
    retried by Dask and the table holds every log once; then ``posd fleet scan
    --scheduler`` from the command line."""
    dask = str(Path(sys.executable).with_name("dask"))
    info = tmp_path / "scheduler.json"
    quiet: dict[str, Any] = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    # the scheduler and the worker unpickle _dies_once from this module
    env = posd_env(PYTHONPATH=f"{ROOT / 'tests'}{os.pathsep}{ROOT}")
    started = [
        subprocess.Popen(
            [dask, "scheduler", "--port", "0", "--no-dashboard", "--dashboard-address",
             fleet_scan.EMBEDDED_HTTP, "--scheduler-file", str(info)],
            cwd=ROOT, env=env, **quiet,
        ),
        subprocess.Popen(
            [dask, "worker", "--scheduler-file", str(info), "--nworkers", "1", "--nthreads",
             "1", "--no-dashboard"],
            cwd=ROOT, env=env, **quiet,
        ),
    ]  # fmt: skip
    marker = tmp_path / "killed-once"
    killed_out = tmp_path / "killed.parquet"
    out = tmp_path / "beta.parquet"
    try:
        deadline = time.monotonic() + 60
        while not info.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        killed = fleet_scan.scan(
            [str(fleet.logs / "alpha"), str(fleet.logs / "beta")],
            killed_out,
            scheduler=address,
            task=functools.partial(_dies_once, marker),
        )
        code = cli.main([
            "fleet", "scan", str(fleet.logs / "beta"), str(fleet.torn), "--out", str(out),
            "--scheduler", address, "--progress",
        ])  # fmt: skip
        printed = capsys.readouterr()
    finally:
        for p in reversed(started):  # the worker first: it would wait for the scheduler
            p.terminate()
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    assert marker.exists(), killed.error_lines  # the worker process was killed mid-task
    df = pd.read_parquet(killed_out)
    assert killed.scanned == 3 and len(df) == 3 and df["log_key"].is_unique
    assert df["ok"].all(), df["error"].tolist()
    assert sorted(df["robot_id"]) == ["alpha", "alpha", "beta"]

    assert code == 0, printed.err
    assert "2 logs (2 files)" in printed.out and "on 1 workers" in printed.out
    assert "2/2 logs" in printed.err and "logs/s" in printed.err and "ETA" in printed.err
    df = duckdb.sql(f"SELECT * FROM '{out}' ORDER BY integrity").df()
    assert df["ok"].all() and df["robot_id"].tolist() == ["beta", "beta"]
    assert df["integrity"].tolist() == ["closed", "recovered"]
