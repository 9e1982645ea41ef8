"""The per-tick fast paths of daq: the prefilter on Python floats and the pipeline's
``records="state"`` mode give exactly what the straightforward code gives."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from scipy import signal

from daq import messages as m
from daq.pipeline import RECORDS_STATE, TickTiming
from daq.prefilters import ButterworthPrefilter
from hal.types import Reason, Role


class _NumpyPrefilter:
    """The prefilter as it was (numpy state indexed per element): the reference."""

    def __init__(self, order: int, cutoff_hz: float, rate_hz: float) -> None:
        self.sos = signal.butter(order, cutoff_hz, btype="low", fs=rate_hz, output="sos")
        self.zi_unit = signal.sosfilt_zi(self.sos)
        self.zi: Any = None

    def step(self, value: float) -> float:
        if self.zi is None:
            self.zi = self.zi_unit * value
        x = value
        zi = self.zi
        for s in range(self.sos.shape[0]):
            b0, b1, b2, _a0, a1, a2 = self.sos[s]
            y = b0 * x + zi[s, 0]
            zi[s, 0] = b1 * x - a1 * y + zi[s, 1]
            zi[s, 1] = b2 * x - a2 * y
            x = y
        return float(x)


@pytest.mark.parametrize("order", [1, 2, 3, 4, 6])
def test_prefilter_step_is_bit_identical_to_the_numpy_version_and_to_filter_block(
    order: int,
) -> None:
    rng = np.random.default_rng(order)
    x = 2.5 + rng.normal(size=3000) * np.concatenate([np.full(1500, 0.01), np.full(1500, 3.0)])
    ref = _NumpyPrefilter(order, 30.0, 100.0)
    fast = ButterworthPrefilter(order, 30.0, 100.0)
    block = ButterworthPrefilter(order, 30.0, 100.0)
    expected = np.array([ref.step(float(v)) for v in x])
    got = np.array([fast.step(float(v)) for v in x])
    assert got.tobytes() == expected.tobytes()
    # blocks and steps interleaved: the state carries over both ways, bit for bit
    parts = [
        block.filter_block(x[:700]),
        np.array([block.step(float(v)) for v in x[700:1100]]),
        block.filter_block(x[1100:1101]),
        block.filter_block(x[1101:1101]),
        block.filter_block(x[1101:]),
    ]
    assert np.concatenate(parts).tobytes() == expected.tobytes()
    assert fast.sections == (order + 1) // 2


def test_prefilter_primes_at_steady_state_and_resets() -> None:
    pf = ButterworthPrefilter(4, 30.0, 100.0)
    assert pf.step(2.5) == pytest.approx(2.5, abs=1e-12)  # no ringing from a DC offset
    for _ in range(20):
        assert pf.step(2.5) == pytest.approx(2.5, abs=1e-12)
    pf.reset()
    assert pf.step(-1.0) == pytest.approx(-1.0, abs=1e-12)


def _faulty_run(seconds: float) -> tuple[Any, Any, list[tuple[Any, Any]]]:
    """The virtual robot with stale, invalid, non-finite samples and missed slots mixed in."""
    from bench.pipeline_cost import _inputs

    cfg, params, ticks = _inputs(seconds)
    out = []
    for k, (tick, snap) in enumerate(ticks):
        s = dict(snap.samples)
        if 50 <= k < 60:
            s[Role.YAW_RATE] = replace(s[Role.YAW_RATE], t_ns=snap.t_ns - 80_000_000)
        if 100 <= k < 104:
            s[Role.LEFT_WHEEL] = replace(
                s[Role.LEFT_WHEEL], valid=False, reason=Reason.DEVICE_ERROR, value=math.nan
            )
        if k == 150:
            s[Role.ACCEL_Y] = replace(s[Role.ACCEL_Y], value=math.inf)
        if k == 160:
            tick = replace(tick, missed_slots=(k - 1,), stall_ns=12_000_000)
        out.append((tick, None if k == 170 else replace(snap, samples=s)))
    return cfg, params, out


def test_state_records_mode_gives_the_same_estimates_stats_and_diagnostics() -> None:
    from bench.pipeline_cost import _pipeline

    cfg, params, ticks = _faulty_run(4.0)
    first = ticks[0][1]
    full = _pipeline(cfg, params, first)
    lean = _pipeline(cfg, params, first, records=RECORDS_STATE)
    full.stale_after_ns = lean.stale_after_ns = 50_000_000
    kept = ("/estimate/state", "/diagnostics")
    topics: tuple[set[str], set[str]] = (set(), set())
    for tick, snapshot in ticks:
        a = full.process(tick, snapshot, TickTiming(late_total=1))
        b = lean.process(tick, snapshot, TickTiming(late_total=1))
        assert [(t, lt, m.encode(msg)) for t, lt, msg in a if t in kept] == [
            (t, lt, m.encode(msg)) for t, lt, msg in b
        ]
        topics[0].update(t for t, _lt, _m in a)
        topics[1].update(t for t, _lt, _m in b)
    assert full.stats == lean.stats
    assert full.estimators.baselines and not lean.estimators.baselines  # not stepped
    assert full.stats.sensor_faults >= 2 and full.stats.diagnostics > 0
    assert topics[1] == set(kept) and topics[0] > set(kept)


def test_records_mode_is_checked() -> None:
    from bench.pipeline_cost import _inputs, _pipeline

    cfg, params, ticks = _inputs(0.05)
    with pytest.raises(ValueError, match="records must be"):
        _pipeline(cfg, params, ticks[0][1], records="some")
