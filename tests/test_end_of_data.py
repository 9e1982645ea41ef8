"""The end of the data (issue 13 item 5): a replayed recording that runs out ends the run,
and the summary says so, names its truth and gives the distance travelled.

- the comma2k19 drive in lockstep (``posd run --offline``, a ``--duration`` ten times the
  log's) stops by itself at the log's last frame: the tick count is the log's span, every
  can0 frame of the log is in ``/raw/can``, no tick after the data, the MCAP finished
  (summary section, read back with the real ``mcap`` reader), the reason in the text and
  the ``--json`` summary;
- the summary's distance is the wheels' distance (within 1 %), not the sum of the
  corrected pose's steps (1182 m for 1003 m), and the truth's distance is the truth
  track's own path length;
- the same ends without any duration (in-process: the config still asks for one
  offline), and a timed replay (the shipped config, real time) of a 3 s cut of the log;
- "ground truth (<file>)" for a ``[truth]`` file, "simulated truth (...)" only for a
  simulator's;
- a truth that cannot give the start pose (at rest, heading from the velocity) is a
  one-line error with exit status 2 and a finished MCAP; ``--json``/``--out`` that
  cannot be written are refused before the run.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn, cast

import can
import pytest
from mcap.reader import make_reader

from hal.can.dbc import load_dbc
from hal.registry import create_backend
from services.config import load_config
from services.daemon import (
    STOPPED_BY_END_OF_DATA,
    STOPPED_BY_START_ERROR,
    Daemon,
    RunSummary,
)
from services.sd_notify import Notifier
from services.truth import ECEF_CSV_COLUMNS, TruthFileError, TruthTrack, load_ecef_csv
from tests.daemon_helpers import ROOT, only_mcap, run_posd

DATA = ROOT.parent / "shared" / "data" / "comma2k19"
CAN_LOG = DATA / "can.log"
TRUTH = DATA / "ground_truth_ecef.csv"
CONFIG = ROOT / "configs" / "comma2k19.toml"
PERIOD_NS = 10_000_000
LOCKSTEP = {
    "POSD_HAL__OPTIONS__REPLAY__LOCKSTEP": "true",
    "POSD_HAL__OPTIONS__TIME_SOURCE": "frame",
}

pytestmark = pytest.mark.skipif(not CAN_LOG.is_file(), reason=f"comma2k19 data not found in {DATA}")


def _channel() -> dict[str, str]:
    """A python-can virtual channel of the test's own (runs in parallel never meet)."""
    return {"POSD_HAL__OPTIONS__CHANNEL": f"eod-{uuid.uuid4().hex[:8]}"}


@dataclass(frozen=True)
class LogFacts:
    """What the recorded log itself says (read with python-can and the DBC, not posd)."""

    can0_frames: int
    first_ns: int
    last_ns: int
    wheel_distance_m: float
    """the rear wheels' mean speed held from frame to frame, integrated, m"""

    @property
    def lockstep_ticks(self) -> int:
        """Ticks of a lockstep replay from the first frame through the one that sends the
        last: tick k is at first + k x 10 ms."""
        return -(-(self.last_ns - self.first_ns) // PERIOD_NS) + 1


def _log_facts(path: Path) -> LogFacts:
    wheel_speeds = load_dbc(DATA / "toyota_2017.dbc").get_message_by_name("WHEEL_SPEEDS")
    count = 0
    first = last = 0
    distance = 0.0
    held: tuple[float, float] | None = None
    for msg in can.LogReader(str(path)):
        if str(msg.channel) != "can0":
            continue
        stamp = round(msg.timestamp * 1e9)
        first = first or stamp
        last = stamp
        count += 1
        if msg.arbitration_id == wheel_speeds.frame_id:
            signals = cast(
                "dict[str, float]", wheel_speeds.decode(bytes(msg.data), decode_choices=False)
            )
            speed = 0.5 * (signals["WHEEL_SPEED_RL"] + signals["WHEEL_SPEED_RR"]) / 3.6  # m/s
            if held is not None:
                distance += held[1] * (msg.timestamp - held[0])
            held = (msg.timestamp, speed)
    return LogFacts(count, first, last, distance)


def _cut_log(path: Path, seconds: float) -> Path:
    """The first ``seconds`` of the comma2k19 log (candump lines ``(t) can0 ID#DATA``)."""
    lines: list[str] = []
    first: float | None = None
    with CAN_LOG.open() as log:
        for line in log:
            stamp = float(line[1 : line.index(")")])
            first = stamp if first is None else first
            if stamp - first > seconds:
                break
            lines.append(line)
    path.write_text("".join(lines))
    return path


@dataclass
class McapFacts:
    finished: bool
    """the file has its summary section (written only when the writer finished it)"""
    counts: dict[str, int]
    last_state: dict[str, Any]
    diagnostics: list[str]
    first_tick_frames_until_ns: int | None
    """the log time (the interface's timestamp, preserved from the recording) of the last
    /raw/can frame the first tick drained: a timed replay plays from the backend's open, so
    what was played before the first tick arrives with it"""


def _read_mcap(path: Path) -> McapFacts:
    with path.open("rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {cid: ch.topic for cid, ch in summary.channels.items()}
        counts = {topics[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}
        states = [
            json.loads(msg.data) for _s, _c, msg in reader.iter_messages(topics=["/estimate/state"])
        ]
        diagnostics = [
            json.loads(msg.data)["message"]
            for _s, _c, msg in reader.iter_messages(topics=["/diagnostics"])
        ]
        first_tick: int | None = None
        until_ns: int | None = None
        for _s, _c, msg in reader.iter_messages(topics=["/raw/can"]):
            frame = json.loads(msg.data)
            if first_tick is None:
                first_tick = frame["t_ns"]
            if frame["t_ns"] != first_tick:
                break
            until_ns = max(until_ns or 0, round(frame["timestamp_s"] * 1e9))
    return McapFacts(True, counts, states[-1] if states else {}, diagnostics, until_ns)


def _in_process(out: Path, environ: dict[str, str], *, offline: bool) -> RunSummary:
    """``posd run --config configs/comma2k19.toml`` in-process with no duration at all
    (offline: a 1 s duration is validated, then taken out of the config, so the run ends
    by the recording alone; a lockstep config needs none at all, test_config checks)."""
    cfg = load_config(
        CONFIG,
        environ=environ,
        cli={
            "mcap.out_dir": str(out),
            "daq.offline": True if offline else None,
            "daq.duration_s": 1.0 if offline else None,
        },
    )
    cfg = cfg.model_copy(update={"daq": cfg.daq.model_copy(update={"duration_s": None})})
    logger = logging.getLogger("posd")
    level = logger.level
    logger.setLevel(logging.ERROR)  # the run's own info lines
    try:
        daemon = Daemon(
            cfg, config_source=str(CONFIG), notifier=Notifier(environ={}), out=io.StringIO()
        )
        return daemon.run()
    finally:
        logger.setLevel(level)


# -- the whole drive in lockstep ------------------------------------------------------------


@dataclass
class LockstepRun:
    summary: dict[str, Any]
    stdout: str
    stderr: str
    mcap: McapFacts
    log: LogFacts


@pytest.fixture(scope="module")
def full_log() -> LogFacts:
    return _log_facts(CAN_LOG)


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory: pytest.TempPathFactory, full_log: LogFacts) -> LockstepRun:
    out = tmp_path_factory.mktemp("eod-lockstep")
    summary_path = out / "summary.json"
    proc = run_posd(
        "run",
        "--config",
        str(CONFIG),
        "--offline",
        "--duration",
        "600",  # ten times the log: the end of the data ends the run
        "--out",
        str(out),
        "--json",
        str(summary_path),
        **LOCKSTEP,
        **_channel(),
        timeout=300.0,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(summary_path.read_text())
    return LockstepRun(summary, proc.stdout, proc.stderr, _read_mcap(only_mcap(out)), full_log)


def test_lockstep_replay_stops_at_the_logs_last_frame(lockstep_run: LockstepRun) -> None:
    run, log = lockstep_run, lockstep_run.log
    s = run.summary
    assert s["stopped_by"] == STOPPED_BY_END_OF_DATA
    last_tick = log.lockstep_ticks - 1
    assert s["stop_reason"] == f"end of recorded data at tick {last_tick}"
    assert f"(stopped by end of recorded data at tick {last_tick})" in run.stdout
    # the log's span (59.99 s) in ticks, and not one tick past it: no invalid sample
    assert s["ticks"] == log.lockstep_ticks == 6001
    assert s["missed"] == 0 and s["invalid_samples"] == 0
    assert "Traceback" not in run.stderr
    # everything was delivered, up to the last frame, and the last tick was fused
    assert run.mcap.finished
    assert run.mcap.counts["/raw/can"] == log.can0_frames
    assert run.mcap.counts["/daq/timing"] == log.lockstep_ticks
    assert run.mcap.last_state["tick"] == last_tick
    assert run.mcap.last_state["t_ns"] == log.first_ns + last_tick * PERIOD_NS
    assert any(f"end of recorded data at tick {last_tick}" in d for d in run.mcap.diagnostics)


def test_lockstep_distance_is_the_distance_travelled(lockstep_run: LockstepRun) -> None:
    s = lockstep_run.summary
    wheels = lockstep_run.log.wheel_distance_m  # 1002.8 m
    # the wheel-scale estimates are +0.2 %: the compensated travel is the wheels' within 1 %
    assert s["sensor_errors"]["wheel_scale_left"] == pytest.approx(0.0, abs=0.01)
    assert s["distance_m"] == pytest.approx(wheels, rel=0.01)
    assert lockstep_run.mcap.last_state["distance_m"] == s["distance_m"]
    # the truth's distance is its own path length over the ticks (it has no corrections)
    track = load_ecef_csv(TRUTH)
    log = lockstep_run.log
    inside = (track.t_ns >= log.first_ns) & (track.t_ns <= log.last_ns)
    path = sum(
        math.hypot(float(dx), float(dy))
        for dx, dy in zip(
            track.east_m[inside][1:] - track.east_m[inside][:-1],
            track.north_m[inside][1:] - track.north_m[inside][:-1],
            strict=True,
        )
    )
    assert s["truth_distance_m"] == pytest.approx(path, rel=0.002)


def test_lockstep_summary_names_the_ground_truth_file(lockstep_run: LockstepRun) -> None:
    s = lockstep_run.summary
    assert s["truth_source"] == "ground truth (ground_truth_ecef.csv)"
    assert s["end_point_error_m"] is not None
    assert "vs ground truth (ground_truth_ecef.csv)" in lockstep_run.stdout
    assert "simulated" not in lockstep_run.stdout


# -- shorter logs ---------------------------------------------------------------------------


def test_lockstep_replay_without_any_duration_ends_by_itself(tmp_path: Path) -> None:
    cut = _cut_log(tmp_path / "cut.log", 4.0)
    facts = _log_facts(cut)
    summary = _in_process(
        tmp_path / "out",
        {**LOCKSTEP, **_channel(), "POSD_HAL__OPTIONS__REPLAY__LOG": str(cut)},
        offline=True,
    )
    assert summary.stopped_by == STOPPED_BY_END_OF_DATA
    assert summary.ticks == facts.lockstep_ticks
    assert summary.stop_reason == f"end of recorded data at tick {facts.lockstep_ticks - 1}"
    mcap = _read_mcap(Path(summary.files[0]))
    assert mcap.counts["/raw/can"] == facts.can0_frames
    assert summary.distance_m == pytest.approx(facts.wheel_distance_m, rel=0.01)


def test_timed_replay_of_a_short_log_ends_after_its_last_frame(tmp_path: Path) -> None:
    cut = _cut_log(tmp_path / "cut.log", 3.0)
    facts = _log_facts(cut)
    out = tmp_path / "out"
    summary_path = tmp_path / "summary.json"
    # the shipped config as is (a replay thread at the recorded timing, the real-time
    # ticker), no --duration
    proc = run_posd(
        "run",
        "--config",
        str(CONFIG),
        "--out",
        str(out),
        "--json",
        str(summary_path),
        POSD_HAL__OPTIONS__REPLAY__LOG=str(cut),
        **_channel(),
    )
    assert proc.returncode == 0, proc.stderr
    s = json.loads(summary_path.read_text())
    assert s["stopped_by"] == STOPPED_BY_END_OF_DATA
    assert s["stop_reason"].startswith("end of recorded data at tick ")
    # it ran through the log: every slot of its span from the first tick on came (sampled
    # or missed), and every can0 frame of it reached /raw/can before the run ended. The
    # replay plays from the backend's open, which comes before the first tick by however
    # long the start took (more on a loaded machine): the frames played until then come
    # with the first tick, and the slots are counted from the last of them.
    mcap = _read_mcap(only_mcap(out))
    assert mcap.first_tick_frames_until_ns is not None
    span_slots = (facts.last_ns - mcap.first_tick_frames_until_ns) // PERIOD_NS
    assert s["ticks"] + s["missed"] >= span_slots
    assert mcap.finished
    assert mcap.counts["/raw/can"] == facts.can0_frames
    assert mcap.last_state["tick"] == int(s["stop_reason"].rsplit(" ", 1)[1])


# -- the truth's name -----------------------------------------------------------------------


def _truth_source_of(config: Path | None, environ: dict[str, str] | None = None) -> str | None:
    """The summary's truth label for a config (backend constructed, nothing opened)."""
    cfg = load_config(config, environ=environ or {})
    daemon = Daemon(cfg, notifier=Notifier(environ={}))
    daemon._backend = create_backend(cfg.hal)
    if cfg.truth is not None:
        from services.truth import load_truth

        daemon.truth_track = load_truth(cfg.truth)
    return daemon._truth_source()


def test_simulated_truth_only_for_a_simulator() -> None:
    assert _truth_source_of(None) == "simulated truth (virtual robot)"
    assert (
        _truth_source_of(ROOT / "configs" / "can-mcu-virtual.toml")
        == "simulated truth (MCU emulator)"
    )
    assert _truth_source_of(CONFIG) == "ground truth (ground_truth_ecef.csv)"
    no_truth = RunSummary(end_point_error_m=None, truth_source=None).text()
    assert "end-point error n/a (no ground truth" in no_truth
    file_truth = RunSummary(end_point_error_m=1.5, truth_source="ground truth (gt.csv)").text()
    assert "end-point error 1.500 m vs ground truth (gt.csv)" in file_truth


def test_virtual_run_reports_simulated_truth(tmp_path: Path) -> None:
    out = tmp_path / "logs"
    summary_path = out / "summary.json"  # in the log directory the run makes
    proc = run_posd(
        "run", "--offline", "--duration", "1", "--out", str(out), "--json", str(summary_path)
    )
    assert proc.returncode == 0, proc.stderr
    s = json.loads(summary_path.read_text())
    assert s["truth_source"] == "simulated truth (virtual robot)"
    assert s["stopped_by"] == "duration" and s["ticks"] == 100
    assert "vs simulated truth (virtual robot)" in proc.stdout
    # at rest and moving: the distance is the motion's (the scenario's first second)
    assert s["distance_m"] == pytest.approx(s["truth_distance_m"], rel=0.05, abs=0.005)


# -- start errors and unwritable outputs ------------------------------------------------------


def _truth_at_rest(path: Path) -> Path:
    """comma2k19's truth with every velocity zeroed: a vehicle at rest by its truth."""
    with TRUTH.open() as src, path.open("w", newline="") as dst:
        rows = csv.DictReader(src)
        writer = csv.DictWriter(dst, fieldnames=list(ECEF_CSV_COLUMNS))
        writer.writeheader()
        for row in rows:
            row.update(vel_ecef_x_mps="0.0", vel_ecef_y_mps="0.0", vel_ecef_z_mps="0.0")
            writer.writerow(row)
    return path


def test_start_heading_error_is_one_line_exit_2_and_a_finished_mcap(tmp_path: Path) -> None:
    cut = _cut_log(tmp_path / "cut.log", 2.0)
    truth = _truth_at_rest(tmp_path / "truth-at-rest.csv")
    out = tmp_path / "out"
    summary_path = tmp_path / "summary.json"
    proc = run_posd(
        "run",
        "--config",
        str(CONFIG),
        "--offline",
        "--duration",
        "30",
        "--out",
        str(out),
        "--json",
        str(summary_path),
        POSD_HAL__OPTIONS__REPLAY__LOG=str(cut),
        POSD_TRUTH__FILE=str(truth),
        POSD_TRUTH__START_HEADING="velocity",
        **LOCKSTEP,
        **_channel(),
    )
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    errors = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(errors) == 1, errors
    assert errors[0].startswith("posd run: error: truth-at-rest.csv: no start heading")
    assert "start_min_speed_mps" in errors[0]
    s = json.loads(summary_path.read_text())
    assert s["stopped_by"] == STOPPED_BY_START_ERROR
    assert errors[0] == f"posd run: error: {s['stop_reason']}"
    assert s["snapshots"] == 0 and s["ticks"] <= 5  # stopped at the first wheel speed
    mcap = _read_mcap(only_mcap(out))
    assert mcap.finished and "/estimate/state" not in mcap.counts
    assert any(d.startswith("no start pose: truth-at-rest.csv") for d in mcap.diagnostics)


class _NoStart(TruthFileError):
    """Any TruthFileError a truth may raise at the start."""


def test_any_truth_file_error_at_start_stops_the_run_cleanly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(self: TruthTrack, *_args: object) -> NoReturn:
        raise _NoStart(f"{self.path.name}: row 0: no start pose\n(second line)")

    monkeypatch.setattr(TruthTrack, "start_pose", refuse)
    cut = _cut_log(tmp_path / "cut.log", 1.0)
    summary = _in_process(
        tmp_path / "out",
        {**LOCKSTEP, **_channel(), "POSD_HAL__OPTIONS__REPLAY__LOG": str(cut)},
        offline=True,
    )
    assert summary.stopped_by == STOPPED_BY_START_ERROR
    assert summary.stop_reason == "ground_truth_ecef.csv: row 0: no start pose (second line)"
    assert _read_mcap(Path(summary.files[0])).finished


def test_a_log_over_before_the_truth_starts_says_so(tmp_path: Path) -> None:
    """A truth that begins after the recording ends never gives a start pose: the run
    ends at the end of the data, saying the estimators never started."""
    cut = _cut_log(tmp_path / "cut.log", 1.0)
    late = tmp_path / "late-truth.csv"
    with TRUTH.open() as src:
        header, *rows = src.read().splitlines()
    shifted = [f"{float(r.split(',', 1)[0]) + 3600.0:.6f},{r.split(',', 1)[1]}" for r in rows]
    late.write_text("\n".join([header, *shifted]) + "\n")
    summary = _in_process(
        tmp_path / "out",
        {
            **LOCKSTEP,
            **_channel(),
            "POSD_HAL__OPTIONS__REPLAY__LOG": str(cut),
            "POSD_TRUTH__FILE": str(late),
        },
        offline=True,
    )
    assert summary.stopped_by == STOPPED_BY_END_OF_DATA
    assert "before the estimators started" in summary.stop_reason
    assert "late-truth.csv" in summary.stop_reason
    assert summary.snapshots == 0 and summary.end_point_error_m is None


def test_unwritable_json_or_out_is_refused_before_the_run(tmp_path: Path) -> None:
    out = tmp_path / "out"
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    under_a_file = a_file / "runs" / "summary.json"
    proc = run_posd("run", "--duration", "5", "--out", str(out), "--json", str(under_a_file))
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"posd run: error: --json {under_a_file}: {str(a_file)!r} is not a directory"
    ]
    assert not out.exists()  # refused before the log directory was made
    proc = run_posd("run", "--duration", "5", "--out", str(a_file / "logs"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("posd run: error: mcap.out_dir = "), lines


def test_a_bad_truth_file_is_one_line_before_any_file_is_written(tmp_path: Path) -> None:
    bad = tmp_path / "bad-truth.csv"
    bad.write_text("t_boot_s\n1\n")
    out = tmp_path / "out"
    proc = run_posd(
        "run",
        "--config",
        str(CONFIG),
        "--duration",
        "2",
        "--out",
        str(out),
        POSD_TRUTH__FILE=str(bad),
        **_channel(),
    )
    assert proc.returncode == 2
    [line] = proc.stderr.strip().splitlines()
    assert line.startswith(f"posd run: error: {bad}: line 1: expected the columns"), line
    assert not list(out.glob("*.mcap"))
