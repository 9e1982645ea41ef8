"""The audit tools' parts, in process, on a log the daemon writes here (offline mode):
the reader against mcap's own, on whole and truncated files; the raw-topic
reader; the replay's comparison and its counter resets; the exact start heading; the CSV
flattening."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daq import messages as m
from hal.types import ChannelKind, Reason, Role, Sample
from services.audit.errors import AuditError, NotMcapError
from services.audit.export import EXTRA_COLUMN, _CsvTopic
from services.audit.inspect import inspect_log, sigma_key
from services.audit.mcap_read import McapLog
from services.audit.replay import (
    _tick_of,
    raw_ticks,
    recorded_snapshots,
    replay_log,
    tick_and_snapshot,
    yaw_from_planar_quaternion,
)
from services.config import load_config
from services.daemon import Daemon
from services.sd_notify import Notifier
from tests.mcap_helpers import read_tolerant


@pytest.fixture(scope="module")
def daemon_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("audit-units")
    cfg = load_config(
        None,
        environ={},
        cli={"daq.offline": True, "daq.duration_s": 6.0, "mcap.out_dir": str(out)},
    )
    summary = Daemon(cfg, notifier=Notifier(None)).run()
    assert summary.ticks == 600
    (path,) = out.glob("*.mcap")
    return path


def test_the_reader_matches_the_mcap_reader(daemon_log: Path) -> None:
    back = read_tolerant(daemon_log)
    log = McapLog.open(daemon_log)
    got = list(log.messages())
    assert [(t, lt, pt, d) for t, lt, pt, d in got] == [
        (t, msg.log_time, msg.publish_time, msg.data) for t, msg in back.messages
    ]
    assert log.report is not None and log.report.complete and log.report.has_statistics
    assert set(log.topics()) == back.topics()
    assert log.metadata == back.metadata
    only = list(log.messages(["/daq/timing"]))
    assert len(only) == len(back.by_topic("/daq/timing")) == 600


def test_truncated_copies_read_back_like_the_mcap_reader(daemon_log: Path, tmp_path: Path) -> None:
    data = daemon_log.read_bytes()
    for frac in (0.07, 0.31, 0.5, 0.77, 0.999):
        cut = tmp_path / f"cut-{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        back = read_tolerant(cut)
        log = McapLog.open(cut)
        msgs = list(log.messages())
        assert len(msgs) == len(back.messages), frac
        assert log.report is not None and not log.report.complete and log.report.error
        rep = inspect_log(cut)
        assert not rep.closed and rep.messages == len(back.messages)
        assert rep.bytes_recovered <= len(data) * frac
        if back.by_topic("/estimate/state"):
            res = replay_log(cut)
            assert res.identical, res.text()


def test_opening_from_the_summary_equals_the_full_pass(daemon_log: Path, tmp_path: Path) -> None:
    full = McapLog.open(daemon_log)
    quick = McapLog.open(daemon_log, full_pass=False)
    assert quick.channels == full.channels and quick.schemas == full.schemas
    assert quick.metadata == full.metadata
    assert quick.report is not None and full.report is not None
    assert quick.report.complete and quick.report.has_statistics
    assert quick.report.messages == full.report.messages
    assert quick.report.chunks == full.report.chunks
    assert quick.report.bytes_recovered == full.report.bytes_recovered
    # a file cut short has no summary: the full pass, which reports where it ends
    data = daemon_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 100])
    torn = McapLog.open(cut, full_pass=False)
    assert torn.report is not None and not torn.report.complete and torn.report.error
    assert torn.channels == full.channels and torn.metadata == full.metadata


def test_not_mcap_and_missing(tmp_path: Path) -> None:
    text = tmp_path / "x.mcap"
    text.write_text("hello")
    with pytest.raises(NotMcapError, match="not an MCAP file"):
        McapLog.open(text)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(NotMcapError, match="empty file"):
        McapLog.open(empty)
    with pytest.raises(AuditError, match="no such file"):
        McapLog.open(tmp_path / "missing.mcap")
    with pytest.raises(AuditError, match="directory"):
        McapLog.open(tmp_path)


def test_raw_ticks_rebuild_the_recorded_samples(daemon_log: Path) -> None:
    ticks = list(recorded_snapshots(daemon_log))
    assert len(ticks) == 600 and [t.index for t, _s in ticks] == list(range(600))
    raw = read_tolerant(daemon_log)
    yaw = raw.decoded("/raw/adc/gyro_z")
    assert len(yaw) == 600
    for (tick, snap), msg in zip(ticks, yaw, strict=True):
        sample = snap.samples[Role.YAW_RATE]
        assert (sample.raw, sample.value, sample.t_ns, sample.valid) == (
            msg["raw"],
            msg["value"],
            msg["t_ns"],
            msg["valid"],
        )
        assert tick.deadline_ns == snap.t_ns == msg["t_ns"] + msg["age_ns"]


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-20.0, max_value=20.0, allow_nan=False))
def test_start_heading_is_recovered_exactly(theta: float) -> None:
    q = m.pose_in_frame(0, "odom", 0.0, 0.0, theta)["pose"]["orientation"]
    got = yaw_from_planar_quaternion(q["z"], q["w"])
    assert math.sin(0.5 * got) == q["z"] and math.cos(0.5 * got) == q["w"]
    assert abs(math.remainder(got - theta, 2 * math.pi)) < 1e-12


def test_tick_field_without_decoding() -> None:
    enc = m.encoder_for(m.StateMessage.schema_name)
    for tick in (0, 7, 123456789):
        payload = enc.encode({"t_ns": 5, "tick": tick, "x_m": 1.0})
        assert _tick_of(payload) == tick


def test_sigma_keys_of_the_recorded_errors(daemon_log: Path) -> None:
    state = read_tolerant(daemon_log).decoded("/estimate/state")[-1]
    for name in state["sensor_errors"]:
        key = sigma_key(name, state["covariance_diagonal"])
        assert key is not None and "residual" in key, name
    assert sigma_key("gyro_bias_rps", ["gyro_bias_residual_rps"]) == "gyro_bias_residual_rps"
    assert sigma_key("nothing_like_it", ["gyro_bias_residual_rps"]) is None


def test_csv_keeps_fields_a_later_message_adds(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    first = {"tick": 1, "missed_slots": [], "innovation": [0.5, 0.25], "a": {"b_m": 2.0}}
    f = _CsvTopic(path, "/fusion/status/x", first)
    f.write(10, 0.0, first)
    second = {"tick": 2, "missed_slots": [3, 4], "innovation": [1.0, 2.0], "a": {"b_m": None}}
    f.write(20, 1e-8, second)
    third = {"tick": 3, "missed_slots": [], "innovation": [1.0, 2.0, 3.0], "a": {"b_m": 1.0}}
    f.write(30, 2e-8, third)
    f.close()
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[:2] == ["log_time_ns [ns]", "t_s [s]"] and header[-1] == EXTRA_COLUMN
    assert "a.b_m [m]" in header and "innovation[1]" in header
    by = [dict(zip(header, r, strict=True)) for r in rows[1:]]
    assert by[0]["innovation[0]"] == "0.5" and by[0][EXTRA_COLUMN] == ""
    assert by[1]["missed_slots"] == "3 4" and by[1]["a.b_m [m]"] == ""
    assert '"innovation":[1.0,2.0,3.0]' in by[2][EXTRA_COLUMN]  # nothing dropped
    assert [r["t_s [s]"] for r in by] == ["0.0", "1e-08", "2e-08"]


def test_csv_booleans_are_spelt_as_in_json(tmp_path: Path) -> None:
    path = tmp_path / "b.csv"
    f = _CsvTopic(path, "/estimate/state", {"at_rest": True, "fused": False, "n": 1})
    f.write(5, 0.0, {"at_rest": True, "fused": False, "n": 1})
    f.write(6, 0.01, {"at_rest": False, "fused": True, "n": 0})
    f.close()
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["at_rest"], r["fused"], r["n"]) for r in rows] == [
        ("true", "false", "1"),
        ("false", "true", "0"),
    ]


def test_replay_refuses_to_overwrite(daemon_log: Path, tmp_path: Path) -> None:
    copy = tmp_path / "log.mcap"
    shutil.copy(daemon_log, copy)
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"keep me")
    with pytest.raises(AuditError, match="exists already"):
        replay_log(copy, out=existing)
    assert existing.read_bytes() == b"keep me"


def test_bench_replay_figures(daemon_log: Path) -> None:
    from bench.replay import run

    r = run(daemon_log, minutes=0.0, repeats=1)
    assert r["ticks"] == 600 and r["log_seconds"] == pytest.approx(6.0)
    assert r["bit_identical"] is True
    assert r["replay_speedup"] == pytest.approx(r["log_seconds"] / r["replay_median_s"])
    assert r["meets_target"] is (r["replay_speedup"] >= r["target_speedup"])
    assert r["read_speedup"] > r["replay_speedup"] > 0
    assert r["replay_cpu_us_per_tick"] > 0 and r["replay_out_speedup"] > 0


def test_a_rotated_continuation_file_is_named_as_such(tmp_path: Path) -> None:
    cfg = load_config(
        None,
        environ={},
        cli={
            "daq.offline": True,
            "daq.duration_s": 12.0,
            "mcap.out_dir": str(tmp_path),
            "mcap.rotate_mb": 0.4,
        },
    )
    Daemon(cfg, notifier=Notifier(None)).run()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) >= 2
    first = replay_log(files[0])
    assert first.identical and not first.continuation
    second = replay_log(files[1])
    assert second.continuation and not second.ok
    assert "continues a rotated log" in second.text()
    whole = replay_log(files[0], continued=files[1:])
    assert whole.identical and whole.ticks == 1200, whole.text()
    with pytest.raises(AuditError, match="not from the same run"):
        replay_log(files[1], continued=[files[0], daemon_log_other_run(tmp_path)])


def daemon_log_other_run(tmp_path: Path) -> Path:
    out = tmp_path / "other"
    cfg = load_config(
        None, environ={}, cli={"daq.offline": True, "daq.duration_s": 1.0, "mcap.out_dir": str(out)}
    )
    Daemon(cfg, notifier=Notifier(None)).run()
    (path,) = out.glob("*.mcap")
    return path


# -- the raw-topic reader ------------------------------------------------------------------


def _raw_log(path: Path, payloads: list[bytes]) -> Path:
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("posd.RawCode", "jsonschema", b"{}")
        cid = w.register_channel("/raw/adc/gyro_z", "json", sid)
        for k, payload in enumerate(payloads):
            w.add_message(cid, k, payload, k)
        w.finish()
    return path


def _code(tick: int, **over: object) -> bytes:
    msg = {
        "t_ns": 1000 + tick,
        "tick": tick,
        "channel": "gyro_z",
        "role": "yaw_rate",
        "raw": 512,
        "value": 0.25,
        "age_ns": 3,
        "valid": True,
        "reason": "ok",
        "detail": "",
    }
    msg.update(over)
    return json.dumps(msg).encode()


@pytest.mark.parametrize(
    ("bad", "why"),
    [
        (b'{"tick": 2, "role": ', "not JSON"),
        (b"[1, 2]", "TypeError"),
        (b'{"tick": 2}', "no field 't_ns'"),
    ],
)
def test_a_bad_raw_payload_is_one_line_naming_the_file(
    tmp_path: Path, bad: bytes, why: str
) -> None:
    path = _raw_log(tmp_path / "bad.mcap", [_code(0), _code(1), bad])
    got = []
    with pytest.raises(AuditError) as info:
        for tick in raw_ticks(McapLog.open(path)):
            got.append(tick)
    text = str(info.value)
    assert len(text.splitlines()) == 1 and str(path) in text and why in text, text
    assert "/raw/adc/gyro_z" in text and [t.index for t in got] == [0]


def test_a_raw_log_without_samples_says_so(tmp_path: Path) -> None:
    path = _raw_log(tmp_path / "empty.mcap", [])
    with pytest.raises(AuditError, match="hold no samples"):
        list(raw_ticks(McapLog.open(path)))


def test_faults_and_kinds_of_rebuilt_samples(tmp_path: Path) -> None:
    path = _raw_log(
        tmp_path / "f.mcap",
        [_code(0), _code(1, valid=False, reason="stale", value=None, detail="old"), _code(2)],
    )
    (_, s0), (t1, s1), (_, s2) = map(tick_and_snapshot, raw_ticks(McapLog.open(path)))
    assert s0.faults == () and s2.faults == ()
    (fault,) = s1.faults
    assert fault is s1.samples[Role.YAW_RATE] and fault.reason is Reason.STALE
    assert math.isnan(fault.value) and fault.detail == "old" and fault.count is None
    assert fault.kind is ChannelKind.CODE and s1.t_ns == 1001 + 3 and t1.index == 1
    expected = Sample(
        "gyro_z",
        Role.YAW_RATE,
        ChannelKind.CODE,
        512,
        math.nan,
        1001,
        False,
        Reason.STALE,
        None,
        "old",
    )
    assert repr(fault) == repr(expected)


def test_a_record_running_past_its_chunk_is_reported(tmp_path: Path) -> None:
    from tests.test_hostile_files import build, channel, chunk, header, message

    good = message(1, 11, b"{}") + message(2, 12, b"[]")
    channels = channel(1, 0, "/a") + channel(2, 0, "/b")
    for name, records, damage in (
        ("cut", good + message(1, 13, b"xyz")[:-1], "runs past its chunk"),
        ("cut-2", good + message(2, 13, b"xyzw")[:-2] + b"\x05", "runs past its chunk"),
        ("head", good + b"\x05\x00", "does not read (error: unpack requires"),
    ):
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(build(channels, chunk(records), chunk(message(1, 14, b"{}"))))
        log = McapLog.open(path)
        assert list(log.messages(["/a"])) == [("/a", 11, 11, b"{}"), ("/a", 14, 14, b"{}")]
        assert log.report is not None and log.report.complete and log.report.messages == 3
        (what,) = log.report.damage
        assert what.startswith(f"byte {8 + len(header()) + len(channels)}: "), what
        assert f"chunk record at chunk offset {len(good)} {damage}" in what, what


def _with_diagnostic(src: Path, dst: Path, after_tick: int, text: str) -> Path:
    """``src`` rewritten with one more ``posd.hal`` /diagnostics message, ``text``, just
    after the raw samples of tick ``after_tick``."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with src.open("rb") as fin, dst.open("wb") as fout:
        reader = make_reader(fin)
        writer = Writer(fout)
        writer.start()
        for md in reader.iter_metadata():
            writer.add_metadata(md.name, md.metadata)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        injected = False
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schemas.get(channel.schema_id, 0),
                    dict(channel.metadata),
                )
            if channel.topic == "/diagnostics":
                diag_channel, template = channels[channel.id], json.loads(msg.data)
            writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time)
            if (
                not injected
                and channel.topic.startswith("/raw/")
                and json.loads(msg.data).get("tick") == after_tick
            ):
                injected = True
                writer.add_message(
                    diag_channel,
                    msg.log_time,
                    json.dumps({**template, "name": "posd.hal", "message": text}).encode(),
                    msg.log_time,
                )
        writer.finish()
    assert injected
    return dst


def test_the_replay_resets_the_counters_where_the_daemon_did(
    daemon_log: Path, tmp_path: Path
) -> None:
    """A recorded "backend reopened" makes the replay forget the counters' last travel
    at that tick, with and without an output file; a diagnostic that says something
    else changes nothing."""
    reopened = _with_diagnostic(daemon_log, tmp_path / "re.mcap", 300, "backend 'x' reopened")
    other = _with_diagnostic(daemon_log, tmp_path / "other.mcap", 300, "backend 'x' failed")
    for out in (None, tmp_path / "re-replayed.mcap"):
        res = replay_log(reopened, out=out)
        # the daemon did not reset them: the travel after the reset differs from the record
        assert not res.identical and res.deviation.max_position_m > 0
        assert res.deviation.max_position_tick is not None
        assert res.deviation.max_position_tick >= 300
    assert replay_log(other).identical
    assert replay_log(other, out=tmp_path / "other-replayed.mcap").identical


def test_same_values_is_bit_for_bit() -> None:
    from services.audit.replay import same_values

    assert same_values({"a": [0.0, 1]}, {"a": [0.0, 1]})
    assert same_values({"a": 1, "b": 2.0}, {"b": 2.0, "a": 1})  # key order aside
    assert not same_values({"a": -0.0}, {"a": 0.0})
    assert not same_values({"a": 1}, {"a": 1.0})
    assert not same_values({"a": True}, {"a": 1})
    assert not same_values({"x": 0.1}, {"x": 0.1 + 2**-56})
    assert same_values([math.nan], [math.nan]) and not same_values([math.nan], [1.0])
    assert not same_values([1.0], [1.0, 2.0]) and not same_values({"a": 1}, {"b": 1})


def test_the_state_comparison_falls_back_to_the_values(daemon_log: Path) -> None:
    from services.audit.replay import _StateComparison

    state = {"t_ns": 1, "tick": 7, "x_m": 1.0, "y_m": 2.0, "theta_rad": 0.5, "z": -0.0}
    reordered = b'{"tick":7,"t_ns":1,"x_m":1.0,"y_m":2.0,"theta_rad":0.5,"z":-0.0}'
    cases = [
        (m.encode(state), True),  # the same bytes
        (json.dumps(state).encode(), True),  # spaces: other bytes, the same values
        (reordered, True),  # another key order: the same values
        (reordered.replace(b"-0.0", b"0.0"), False),  # the sign of a zero differs
        (reordered.replace(b"1.0", b"1"), False),  # an int for a float
        (reordered.replace(b"2.0", b"2.5"), False),  # another value
    ]
    for recorded, identical in cases:
        comparison = _StateComparison(McapLog(daemon_log))
        comparison.recorded(recorded)
        comparison.replayed(7, dict(state))
        dev = comparison.result()
        assert dev.ticks_compared == 1
        assert dev.bit_identical == int(identical), recorded


def test_a_drive_with_bus_wheel_speeds_replays_bit_identically(tmp_path: Path) -> None:
    """The comma2k19 drive (10 s lockstep): wheel speeds from the bus, integrated over
    each tick from frame to frame, and a start from the [truth] file."""
    import uuid

    from bench import real, real_daemon

    drive = real.DRIVES_DIR / "comma2k19" / real.DRIVE_FILE
    spec = real.load_drive(drive)
    config = real.config_path(drive, spec)
    truth = load_config(config, environ={}).truth
    if truth is None or not ((real.ROOT / truth.file).is_file() or Path(truth.file).is_file()):
        pytest.skip("comma2k19 data not found")
    env = {**spec.run.environment, "POSD_HAL__OPTIONS__CHANNEL": f"c2k-{uuid.uuid4().hex[:8]}"}
    _summary, path = real_daemon.run_daemon(tmp_path, config=config, duration_s=10.0, environ=env)
    res = replay_log(path)
    assert res.identical and res.ticks >= 995, res.text()


def test_a_config_recorded_before_the_track_tolerance_moved_still_replays() -> None:
    from services.audit.replay import _upgraded

    old = {"fusion": {"track_sigma_fraction": 0.01, "gate_probability": 0.999}}
    assert _upgraded(old, Path("x.mcap")) == {"fusion": {"gate_probability": 0.999}}
    with_vehicle = {"fusion": {"track_sigma_fraction": 0.02}, "vehicle": {"track_m": 1.5}}
    assert _upgraded(with_vehicle, Path("x.mcap")) == {
        "fusion": {},
        "vehicle": {"track_m": 1.5, "track_sigma_fraction": 0.02},
    }
    with pytest.raises(AuditError, match=r"x\.mcap: .*fusion\.track_sigma_fraction = 0\.05"):
        _upgraded({"fusion": {"track_sigma_fraction": 0.05}}, Path("x.mcap"))


def test_export_and_plot_show_a_progress_bar_with_an_eta(
    daemon_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.audit.export import export_log

    export_log(daemon_log, fmt="tum", topics=None, out_dir=tmp_path / "tum", progress=True)
    err = capsys.readouterr().err
    last = err.rstrip("\n").split("\r")[-1]
    assert last.startswith(f"export {daemon_log.name} [{'#' * 30}] 100.0% ")
    assert "MB/s  ETA 0:00" in last and err.endswith("\n")
    export_log(daemon_log, fmt="tum", topics=None, out_dir=tmp_path / "quiet")
    assert capsys.readouterr().err == ""  # no bar unless asked (or on a terminal)
