"""End to end: ``posd run`` on every config in configs/ for a few seconds, the MCAP read
back with the mcap reader: every topic with a schema, 100 Hz where it should be, finite
estimates, every message valid against its channel's JSON Schema."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from services.config import default_document
from tests.daemon_helpers import (
    PER_TICK_TOPICS,
    ROOT,
    check_finite_estimates,
    load,
    only_mcap,
    rate_hz,
    run_posd,
)
from tests.mcap_helpers import validate_all

CONFIGS = sorted(p.name for p in (ROOT / "configs").glob("*.toml"))
DURATION_S = "2.5"


def test_every_backend_has_a_config() -> None:
    assert set(CONFIGS) >= {
        "virtual.toml",
        "upp-emulator.toml",
        "can-mcu-virtual.toml",
        "can-mcu-slcan.toml",
        "comma2k19.toml",
    }


def test_built_in_default_is_configs_virtual() -> None:
    with open(ROOT / "configs" / "virtual.toml", "rb") as fh:
        assert tomllib.load(fh) == default_document()


@pytest.mark.parametrize("name", CONFIGS)
def test_run_config_end_to_end(name: str, tmp_path: Path) -> None:
    config = ROOT / "configs" / name
    with open(config, "rb") as fh:
        doc = tomllib.load(fh)
    out = tmp_path / "logs"
    summary_json = tmp_path / "summary.json"
    proc = run_posd(
        "run",
        "--config",
        str(config),
        "--duration",
        DURATION_S,
        "--out",
        str(out),
        "--json",
        str(summary_json),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert "posd run summary" in proc.stdout and "ticks late" in proc.stdout
    summary = json.loads(summary_json.read_text())
    back = load(only_mcap(out))
    assert back.complete, back.error  # --duration ends cleanly: summary and indexes

    channels = doc["hal"]["channels"]
    backend = doc["hal"]["backend"]
    code_label = "code" if backend in ("can", "rosbag") else "adc"
    expected = set(PER_TICK_TOPICS) | {"/diagnostics"}
    expected |= {
        f"/baseline/{n}/pose"
        for n in ("odometry", "odometry_gyro", "gyrodometry", "accelerometer_only")
    }
    for ch in channels:
        kind = ch.get("kind", "counter")
        expected.add(
            f"/raw/counter/{ch['name']}" if kind == "counter" else f"/raw/{code_label}/{ch['name']}"
        )
        expected.add(f"/sensor/{ch['role']}")
    if backend == "virtual" or "mcu_emulator" in doc["hal"].get("options", {}):
        expected.add("/truth/pose")  # simulated truth
    if backend == "can":
        expected.add("/raw/can")
    topics = back.topics()
    assert expected <= topics, expected - topics
    assert any(t.startswith("/fusion/status/") for t in topics), [
        d["message"] for d in back.decoded("/diagnostics")
    ][:20]
    for topic in topics:
        schema = back.schema_of(topic)
        assert schema.encoding == "jsonschema" and schema.data, topic
    for topic in ("/estimate/pose", "/baseline/odometry/pose"):
        assert back.schema_of(topic).name == "foxglove.PoseInFrame"
    assert back.schema_of("/tf").name == "foxglove.FrameTransform"
    assert back.schema_of("/diagnostics").name == "foxglove.Log"

    # 100 Hz: every tick's deadline is its slot's, t0 + index x 10 ms, and the per-tick
    # topics come at most once a slot (a loaded machine misses slots, which lowers the
    # rate: each missed slot is recorded, checked just below, and counted by
    # bench.daemon; how often slots are missed is timing, not tested here)
    timing = back.decoded("/daq/timing")
    t0 = timing[0]["deadline_ns"] - timing[0]["tick"] * 10_000_000
    assert all(t["deadline_ns"] == t0 + t["tick"] * 10_000_000 for t in timing)
    for topic in (*PER_TICK_TOPICS, f"/sensor/{channels[0]['role']}"):
        if topic in topics:
            assert 0.0 < rate_hz(back, topic) <= 101.0, topic
            assert len(back.by_topic(topic)) <= len(timing), topic
    ticks = [t["tick"] for t in timing]
    missed = [i for t in back.decoded("/daq/timing") for i in t["missed_slots"]]
    assert sorted(ticks + missed) == list(range(len(ticks) + len(missed)))  # no silent gap
    # every tick has its timing record, but for what a real-time run's writer queue
    # dropped when it could not keep up (a loaded machine; counted, never silent)
    assert 0 <= summary["ticks"] - len(ticks) <= summary["messages_dropped"]
    check_finite_estimates(back)
    assert validate_all(back) == len(back.messages)

    meta = back.metadata["posd"]
    assert meta["version"] and meta["host"] and meta["backend"] == backend
    assert tomllib.loads(meta["config_toml"])["hal"]["backend"] == backend
    # log_time is the acquisition time, publish_time when it was written (>= it)
    for msg in back.by_topic("/estimate/pose")[:50]:
        assert msg.publish_time >= msg.log_time
    if "/truth/pose" in topics:
        assert summary["end_point_error_m"] is not None
        assert summary["truth_distance_m"] > 0
    if backend == "can":
        frames = back.decoded("/raw/can")
        assert len(frames) > 100 and all(
            len(f["data"]) == 2 * f["dlc"] or f["is_remote_frame"] for f in frames[:200]
        )


def test_a_start_pose_that_the_truth_overrides_is_warned_about(tmp_path: Path) -> None:
    # [start] x_m with from_truth left at its default on a backend with truth: the truth
    # wins, and the run says so instead of silently dropping the value
    proc = run_posd(
        "run", "--offline", "--duration", "0.5", "--out", str(tmp_path), POSD_START__X_M="1"
    )
    assert proc.returncode == 0, proc.stderr
    assert "[start] x_m ignored: from_truth = true" in proc.stderr
    diagnostics = [d["message"] for d in load(only_mcap(tmp_path)).decoded("/diagnostics")]
    assert any("[start] x_m ignored" in text for text in diagnostics)
    # from_truth = false: x_m is the start, no warning
    quiet = run_posd(
        "run",
        "--offline",
        "--duration",
        "0.5",
        "--out",
        str(tmp_path / "own"),
        POSD_START__X_M="1",
        POSD_START__FROM_TRUTH="false",
    )
    assert quiet.returncode == 0, quiet.stderr
    assert "ignored" not in quiet.stderr
