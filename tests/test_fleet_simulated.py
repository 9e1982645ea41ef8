"""Issue 17's CI test of the whole fleet chain on data with a known answer:
``posd fleet simulate`` writes 3 virtual robots x 7 days (20 s each, on 2 Dask worker
processes), one of them with its right tyre wearing; a ``LocalCluster`` of 2 worker
processes scans them; ``posd fleet report`` flags that robot's wheel and no other robot.
And the simulator's own pieces: robots, wear specs, the clock.
"""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from services import cli
from services.fleet import scan as fleet_scan
from services.fleet import simulate as fleet_sim
from tests.daemon_helpers import ROOT

ROBOTS, DAYS, SECONDS = 3, 7, 20.0
WORN = "sim-01"
WEAR_MM_PER_DAY = 0.2
NOMINAL_RADIUS_M = 0.033


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("simulated-fleet")
    logs = root / "logs"
    args = ["fleet", "simulate", "--robots", str(ROBOTS), "--days", str(DAYS), "--out",
            str(logs), "--duration", repr(SECONDS), "--seed", "0", "--workers", "2", "--wear",
            f"{WORN}:right_tyre_mm_per_day={WEAR_MM_PER_DAY}"]  # fmt: skip
    assert cli.main(args) == 0
    truth = json.loads((logs / fleet_sim.TRUTH_FILE).read_text())
    table = root / "fleet.parquet"
    result = fleet_scan.scan([str(logs)], table, workers=2)  # worker processes
    assert result.workers == 2 and result.errors == 0, result.text()
    return {"root": root, "logs": logs, "truth": truth, "table": table, "result": result}


def test_the_simulated_fleet_scans_with_its_known_answer(fleet: dict[str, Any]) -> None:
    """Every log is a row on its robot and its day, and what the filter estimated is what
    the simulator put in: the wheels' differential scale (what the gyro observes), the
    track and the gyro's turn-on bias, for the robots without wear."""
    truth = fleet["truth"]
    assert len(truth["logs"]) == ROBOTS * DAYS
    df = pd.read_parquet(fleet["table"])
    assert len(df) == ROBOTS * DAYS and df["ok"].all() and df["log_key"].is_unique
    assert sorted(set(df["robot_id"])) == ["sim-00", "sim-01", "sim-02"]
    by_start = {(log["robot_id"], log["start_utc"]): log for log in truth["logs"]}
    first_day = datetime(2026, 11, 2, tzinfo=UTC)
    for _, row in df.iterrows():
        start = row["start_utc"].to_pydatetime()
        log = by_start[(row["robot_id"], start.isoformat())]  # the recorded start
        assert start.date() == (first_day + timedelta(days=log["day"])).date()
        assert 8 <= start.hour < 16 and f"/{row['robot_id']}/{start.date()}/" in row["log_key"]
        # (the first tick follows the recorded start by the daemon's real start-up)
        assert row["end_utc"].to_pydatetime() - start == pytest.approx(
            timedelta(seconds=SECONDS), abs=timedelta(seconds=1)
        )
        assert abs(row["duration_s"] - SECONDS) < 0.1 and row["missed_ticks"] == 0
        t = log["truth"]
        bias_err = row["est_gyro_bias_rps"] - t["gyro_bias_rps"]
        assert abs(bias_err) < 3 * row["est_gyro_bias_rps_sigma"]
        if row["robot_id"] == WORN:
            continue
        diff = row["est_wheel_scale_right"] - row["est_wheel_scale_left"]
        assert abs(diff - (t["wheel_scale_right"] - t["wheel_scale_left"])) < 1.5e-3
        track_err = row["est_track_correction_m"] - t["track_correction_m"]
        assert abs(track_err) < 3 * row["est_track_correction_m_sigma"]
    # the worn tyre in the known answer: r_nominal / r - 1 grows as the radius shrinks
    worn = sorted((log for log in truth["logs"] if log["robot_id"] == WORN), key=lambda x: x["day"])
    radii = [log["params"]["encoder"]["wheel_radius_right_m"] for log in worn]
    assert radii[0] - radii[-1] == pytest.approx(WEAR_MM_PER_DAY * 1e-3 * (DAYS - 1))


def test_report_flags_the_worn_tyre_and_no_other_robot(
    fleet: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """The wear: the right tyre of sim-01 loses 0.2 mm of radius a day (1.2 mm over the
    week, 3.6 % of its 33 mm; the issue's example is 0.5 mm a day). Why that size: a
    wheel scale's 1 sigma after one 20 s log is ~2.2e-3, so the slope of 7 daily logs has
    a 1 sigma of ~2.2e-3 / sqrt(28) = 4.2e-4 a day, and the Bonferroni threshold of 12
    tests at alpha 0.01 is |z| > 3.34: a drift below ~1.4e-3 a day of the *estimate* is
    invisible. The filter puts only about half of one tyre's error into that wheel (below),
    so the smallest visible wear is ~0.09 mm a day; 0.2 mm a day (6.1e-3 a day of true
    scale) is plainly above it (z ~ 7) without being a toy.

    What the filter sees, and the report therefore tests: the wheels' *difference* is
    observed by the gyro and follows the truth; their common mode only weakly (the turns'
    lateral acceleration). Once the tyres differ by more than ~1 % (day 2 here) the
    filter splits the difference between the wheels (the right picks up ~55 % of the
    drift, the left the rest the other way), which is why the report tests the
    difference and the mean, and names the tyre from the difference's sign (a tyre loses
    radius; services.fleet.report.DRIFT_PARAMETERS).
    """
    out = fleet["root"] / "report"
    assert cli.main(["fleet", "report", str(fleet["table"]), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"{ROBOTS} robots, {ROBOTS * DAYS} audited logs, 12 trend tests" in text
    tests = pd.read_csv(out / "drift.csv")
    flagged = tests[tests["flagged"]]
    assert list(zip(flagged["robot_id"], flagged["parameter"], strict=True)) == [
        (WORN, "wheel_scale_difference")
    ], flagged
    (found,) = flagged.to_dict("records")
    radius0 = fleet["truth"]["robots"][1]["wheel_radius_right_m"]
    true_slope = NOMINAL_RADIUS_M * WEAR_MM_PER_DAY * 1e-3 / radius0**2  # d(r_nom / r)/day
    assert 0.8 * true_slope < found["slope_per_day"] < 1.25 * true_slope, found
    assert found["reading"].startswith("right tyre losing radius")
    assert WORN in text and "right tyre losing radius" in text
    for robot in ("sim-00", "sim-01", "sim-02"):
        assert (out / f"{robot}.png").stat().st_size > 10_000

    # the difference of the two wheels' estimates follows the true wear
    df = pd.read_parquet(fleet["table"])
    worn = df[df["robot_id"] == WORN].sort_values("start_utc")
    days = [(t - worn["start_utc"].iloc[0]).total_seconds() / 86_400 for t in worn["start_utc"]]
    diff = (worn["est_wheel_scale_right"] - worn["est_wheel_scale_left"]).tolist()
    mean_d, mean_y = sum(days) / len(days), sum(diff) / len(diff)
    slope = sum((d - mean_d) * (y - mean_y) for d, y in zip(days, diff, strict=True)) / sum(
        (d - mean_d) ** 2 for d in days
    )
    assert math.isclose(slope, true_slope, rel_tol=0.2), (slope, true_slope)


# -- the simulator's pieces -----------------------------------------------------------------


def test_robots_are_seeded_and_their_wear_is_per_day() -> None:
    three = fleet_sim.make_robots(3, seed=4, wear={"1": fleet_sim.Wear(right_tyre_mm_per_day=0.5)})
    again = fleet_sim.make_robots(5, seed=4)
    assert [r.robot_id for r in three] == ["sim-00", "sim-01", "sim-02"]
    for a, b in zip(three, again, strict=False):  # robot i does not depend on the fleet size
        assert (a.wheel_radius_left_m, a.track_true_m) == (b.wheel_radius_left_m, b.track_true_m)
    assert three[0] != fleet_sim.make_robots(3, seed=5)[0]
    worn = three[1]
    day0, day4 = worn.on_day(0), worn.on_day(4)
    assert day0["encoder"]["wheel_radius_right_m"] == worn.wheel_radius_right_m
    assert day0["encoder"]["wheel_radius_right_m"] - day4["encoder"]["wheel_radius_right_m"] == (
        pytest.approx(2.0e-3)
    )
    assert day4["encoder"]["wheel_radius_left_m"] == worn.wheel_radius_left_m
    assert three[0].on_day(4) == three[0].on_day(0)  # no wear
    for r in again:  # the tolerances: a few sigma around the calibrated robot
        assert abs(r.wheel_radius_left_m - 0.033128) < 4 * fleet_sim.TYRE_RADIUS_SIGMA_M
        assert abs(r.track_true_m - 0.1579) < 4 * fleet_sim.TRACK_SIGMA_M


def test_wear_specs() -> None:
    robot, wear = fleet_sim.parse_wear(
        "sim-02:right_tyre_mm_per_day=0.5,gyro_bias_dps_per_day=-0.1"
    )
    assert robot == "sim-02"
    assert wear == fleet_sim.Wear(right_tyre_mm_per_day=0.5, gyro_bias_dps_per_day=-0.1)
    for bad, message in (
        ("sim-02", "expected ROBOT:FIELD=VALUE"),
        ("sim-02:right_tyre=1", "did you mean 'right_tyre_mm_per_day'"),
        ("sim-02:track_mm_per_day=x", "expected a number"),
        ("sim-02:track_mm_per_day=nan", "expected a number"),
    ):
        with pytest.raises(fleet_sim.FleetInputError, match=message):
            fleet_sim.parse_wear(bad)
    with pytest.raises(fleet_sim.FleetInputError, match="no robot 'sim-07'"):
        fleet_sim.make_robots(3, wear={"sim-07": wear})


def test_a_run_is_given_its_day_on_the_wall_clock() -> None:
    from hal.clock import WallClock

    day = int(datetime(2026, 11, 5, 9, 30, tzinfo=UTC).timestamp()) * 10**9
    clock = fleet_sim.wall_clock_at(day)()
    assert clock.wall_at_start_ns == day
    assert clock.to_wall_ns(clock.monotonic_at_start_ns + 10**9) - day - 10**9 == 0
    assert abs(WallClock.capture().wall_at_start_ns - day) > 86_400 * 10**9  # the system's


def test_simulate_mistakes_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "old.mcap").write_bytes(b"")
    for args, message in (
        (["--wear", "sim-09:right_tyre_mm_per_day=1"], "no robot 'sim-09'"),
        (["--wear", "1:left_tyre_mm_per_day=20"], "worn to nothing"),
        (["--scenario", "nope"], "--scenario 'nope'"),
        (["--config", str(ROOT / "configs" / "comma2k19.toml")], "the 'virtual' backend"),
    ):
        out = tmp_path / "fleet"
        code = cli.main(["fleet", "simulate", "--robots", "2", "--days", "3", "--out", str(out),
                         *args])  # fmt: skip
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and message in err[0], err
        assert err[0].startswith("posd fleet simulate: error: ")
        assert not out.exists()  # nothing written
    code = cli.main(["fleet", "simulate", "--robots", "1", "--days", "1", "--out",
                     str(tmp_path / "full")])  # fmt: skip
    assert code == 2 and "already holds MCAP files" in capsys.readouterr().err
