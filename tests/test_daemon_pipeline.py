"""The sampler's clock and the per-tick pipeline, without subprocesses: absolute deadlines,
missed slots recorded by index, the offline mode, replay of a recorded log through the
same pipeline (bit-identical estimates), the daemon's stale marking."""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import replace
from pathlib import Path

import pytest

from daq.mcap_writer import McapLogWriter
from daq.pipeline import Pipeline, backend_ticks, encoder_for_topic, run_offline
from daq.sampler import LatenessHistogram, RealtimeTicker, ReplayTicker, uniform_times
from fusion.types import Pose2D
from hal.clock import WallClock
from hal.registry import create_backend
from hal.types import Reason, Role
from services.assembly import build_pipeline
from services.audit.replay import recorded_snapshots
from services.config import load_config
from tests.mcap_helpers import read_tolerant, validate_all

PERIOD = 10_000_000


def test_deadlines_are_absolute_and_missed_slots_are_recorded() -> None:
    async def main() -> list:
        ticker = RealtimeTicker(PERIOD, late_tolerance_ns=2_000_000)
        ticks = []
        for k in range(30):
            tick = await ticker.next_tick()
            ticks.append(tick)
            if k == 10:
                time.sleep(0.035)  # a stall on the sampling path: slots 11..13 pass
            else:
                time.sleep(0.004)  # work well inside the period
        return ticks

    ticks = asyncio.run(main())
    t0 = ticks[0].deadline_ns
    for tick in ticks:
        assert tick.deadline_ns == t0 + tick.index * PERIOD  # no drift, ever
        assert tick.wake_ns >= tick.deadline_ns
    stalled = ticks[11]  # woke ~35 ms after slot 10's deadline
    assert len(stalled.missed_slots) >= 2
    assert stalled.missed_slots == tuple(range(11, stalled.index))
    assert stalled.stall_ns >= 20_000_000 and stalled.lateness_ns < PERIOD
    indices = [t.index for t in ticks]
    missed = [i for t in ticks for i in t.missed_slots]
    assert sorted(indices + missed) == list(range(indices[-1] + 1))


def test_a_ticker_behind_on_every_tick_still_lets_the_loop_run() -> None:
    """Each tick's work takes longer than the period, so every next_tick() is already
    due: a SIGTERM handler (here a callback the loop was asked to run, as
    loop.add_signal_handler does) must still run at the next tick, or the daemon cannot
    be stopped while it is overloaded."""

    async def main() -> tuple[int, int]:
        ticker = RealtimeTicker(PERIOD, late_tolerance_ns=2_000_000)
        stopped = asyncio.Event()
        asked_at = -1
        for k in range(40):
            tick = await ticker.next_tick()
            if stopped.is_set():
                return asked_at, k
            assert k < 5 or tick.missed_slots or tick.lateness_ns > 0
            time.sleep(0.015)  # 15 ms of work per 10 ms slot: always behind
            if k == 5:
                asked_at = k
                asyncio.get_running_loop().call_soon(stopped.set)
        return asked_at, -1

    asked, seen = asyncio.run(main())
    assert seen == asked + 1  # at the very next tick


def test_replay_ticker_gaps_become_missed_slots() -> None:
    times = [0, PERIOD, 2 * PERIOD, 5 * PERIOD, 6 * PERIOD]
    ticker = ReplayTicker(times, PERIOD)
    ticks = [ticker.next_tick_sync() for _ in times]
    assert [t.index for t in ticks] == [0, 1, 2, 5, 6]
    assert ticks[3].missed_slots == (3, 4)
    with pytest.raises(StopIteration):
        ticker.next_tick_sync()


def test_lateness_histogram_percentiles() -> None:
    h = LatenessHistogram(bin_ns=10_000)
    for v in range(1000):
        h.add(v * 1000)  # 0 .. 999 us
    assert h.percentile_ns(50) == pytest.approx(500_000, abs=10_000)
    assert h.percentile_ns(99) == pytest.approx(990_000, abs=10_000)
    assert h.max_ns == 999_000
    h.add(10**12)  # far beyond the range: overflow bin, max still exact
    assert h.max_ns == 10**12


def _virtual_pipeline(cfg, backend, first_truth) -> Pipeline:
    return build_pipeline(
        cfg,
        start=Pose2D(0, first_truth.x_m, first_truth.y_m, first_truth.theta_rad),
        wall=WallClock(0, 1_700_000_000_000_000_000),
        geometry=backend.params.nominal_geometry(),
        has_truth=True,
    )


def test_offline_run_and_replay_from_the_log_are_bit_identical(tmp_path: Path) -> None:
    cfg = load_config(None, environ={})
    backend = create_backend(cfg.hal)
    backend.open()
    probe = create_backend(cfg.hal)
    probe.open()
    first_truth = probe.read_all(PERIOD).truth
    probe.close()
    pipeline = _virtual_pipeline(cfg, backend, first_truth)
    writer = McapLogWriter(tmp_path, encoder_for_topic=encoder_for_topic)
    n = 700  # 7 s: 2 s at rest, then 5 s of the paper's drive
    result = run_offline(
        pipeline,
        backend_ticks(backend, uniform_times(PERIOD, PERIOD, n), PERIOD),
        writer.write_many,
    )
    writer.close()
    backend.close()
    assert result.ticks == n and result.missed == 0
    assert result.seconds < n * 0.01  # faster than real time
    assert pipeline.stats.end_point_error_m is not None
    assert pipeline.stats.end_point_error_m < 1.0
    back = read_tolerant(writer.files[0])
    assert validate_all(back) == len(back.messages)
    recorded = back.decoded("/estimate/state")
    assert len(recorded) == n

    # the same pipeline fed from the log's raw topics only
    replayed = _virtual_pipeline(cfg, backend, first_truth)
    states = []
    for tick, snapshot in recorded_snapshots(writer.files[0]):
        for topic, _t, msg in replayed.process(tick, snapshot):
            if topic == "/estimate/state":
                states.append(msg)
    assert len(states) == n
    keys = ("x_m", "y_m", "theta_rad", "speed_mps", "sensor_errors", "covariance_diagonal")
    for a, b in zip(recorded, states, strict=True):
        assert {k: a[k] for k in keys} == {k: b[k] for k in keys}  # bit-identical


def test_invalid_and_stale_samples_reach_fusion_as_invalid() -> None:
    cfg = load_config(None, environ={})
    backend = create_backend(cfg.hal)
    backend.open()
    snapshots = [backend.read_all((k + 1) * PERIOD) for k in range(50)]
    backend.close()
    pipeline = _virtual_pipeline(cfg, backend, snapshots[0].truth)
    pipeline.stale_after_ns = 50_000_000
    ticker = ReplayTicker([s.t_ns for s in snapshots], PERIOD)
    diagnostics = []
    for k, snap in enumerate(snapshots):
        tick = ticker.next_tick_sync()
        if 20 <= k < 25:  # the gyro sample is 80 ms old: stale by the daemon's limit
            samples = dict(snap.samples)
            samples[Role.YAW_RATE] = replace(samples[Role.YAW_RATE], t_ns=snap.t_ns - 80_000_000)
            snap = replace(snap, samples=samples)
        records = pipeline.process(tick, snap)
        sensor = next(m for t, _l, m in records if t == "/sensor/yaw_rate")
        assert sensor["valid"] is not (20 <= k < 25)
        if 20 <= k < 25:
            assert sensor["reason"] == Reason.STALE.value and sensor["filtered"] is None
        diagnostics += [m["message"] for t, _l, m in records if t == "/diagnostics"]
        for t, _l, m in records:
            if t == "/estimate/state":
                assert math.isfinite(m["x_m"]) and math.isfinite(m["theta_rad"])
    assert any("yaw_rate (gyro_z) invalid: stale" in d for d in diagnostics)
    assert any("yaw_rate (gyro_z) recovered" in d for d in diagnostics)
    assert pipeline.stats.sensor_faults == 1


def test_missed_slot_indices_kept_are_bounded_and_every_one_counted() -> None:
    from daq.sampler import MAX_RECORDED_MISSED, Tick, TickStats

    stats = TickStats()
    for k in range(3):  # three stalls of 600 slots each
        missed = tuple(range(k * 1000, k * 1000 + 600))
        stats.record(Tick(k * 1000 + 600, 0, 0, 0, 0, missed, True))
    assert stats.missed == 1800  # counted, every one
    assert len(stats.missed_indices) == MAX_RECORDED_MISSED == 1000  # kept: the first
    assert stats.missed_indices[:600] == list(range(600))


def test_a_wake_after_the_last_slot_is_no_tick() -> None:
    """A run of 5 slots whose sampler sleeps through the end (a loaded machine): the late
    wake is not counted as a tick, the slots it slept through are missed, and ticks plus
    missed slots are the run's slots, as the summary and /daq/timing must agree."""

    async def main() -> tuple[list[int], RealtimeTicker]:
        ticker = RealtimeTicker(PERIOD, late_tolerance_ns=2_000_000, end_index=5)
        indices = []
        while True:
            tick = await ticker.next_tick()
            if tick.index >= 5:
                return indices, ticker
            indices.append(tick.index)
            if tick.index == 2:
                time.sleep(0.05)  # stalled past slots 3, 4 and beyond the end

    indices, ticker = asyncio.run(main())
    assert indices == [0, 1, 2] and ticker.stats.ticks == 3
    assert ticker.stats.missed == 2 and ticker.stats.missed_indices == [3, 4]
    assert ticker.next_index == 5
