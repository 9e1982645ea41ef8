"""The counter channel's spike test (:mod:`hal.counter`): a one-sample counter glitch
inside the speed limit is a ``counter_jump`` and its counts never enter the travel, while
real wheel motion (a hard brake, a count dithering at rest, bus counters read between
frames with jittered stamps, wheel transients up to the acceleration bound) never trips it.

The robot's figures: 2 000 counts per turn of a 33 mm wheel (9 646 counts/m), 10 ms
reads, the HAL's wheel acceleration bound of 10 g and stamps good to 1 ms:
``A * T^2 * counts_per_metre + 4 + |v| * 4 ms * counts_per_metre`` = 94.6 + 4 + 38.4
counts off the recent speed's prediction at 1 m/s is still motion, 138 is a spike.
"""

from __future__ import annotations

import math
import random
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.base import CounterChannel, RawReading
from hal.calibration import CounterCalibration
from hal.config import CounterChannelConfig, HalConfig
from hal.counter import MAX_WHEEL_ACCEL_MPS2, CounterUnwrapper
from hal.registry import open_backend
from hal.types import Reason, Role

T_NS = 10_000_000
COUNTS_PER_METRE = 2000 / (2 * math.pi * 0.033)
MPC = 1.0 / COUNTS_PER_METRE
MODULUS = 1 << 16
G = 9.80665


def unwrapper(**kw: Any) -> CounterUnwrapper:
    return CounterUnwrapper(
        16,
        max_speed_mps=5.0,
        max_accel_mps2=MAX_WHEEL_ACCEL_MPS2,
        metres_per_count=MPC,
        **kw,
    )


def feed(unw: CounterUnwrapper, counts: list[int], times: list[int]) -> list[Any]:
    return [unw.update(c % MODULUS, t) for c, t in zip(counts, times, strict=True)]


def test_threshold_is_the_docstrings_physics() -> None:
    # A * T^2 * counts/m + 2 * (1 + 1) counts of read error + 96 counts per 10 ms x 4 ms
    bound = MAX_WHEEL_ACCEL_MPS2 * 0.01**2 * COUNTS_PER_METRE + 4 + 96 * 0.4
    assert 136 < bound < 137.1
    for off, refused in ((136, False), (-136, False), (138, True), (-138, True)):
        unw = unwrapper()
        counts = [0, 96, 192, 288 + off, 384]
        results = feed(unw, counts, [k * T_NS for k in range(5)])
        assert results[3].ok is not refused, (off, results[3])


@pytest.mark.parametrize("jump", [140, -140, 316, -192, 483 - 96, -483])
def test_one_sample_glitch_inside_the_speed_limit_is_refused_and_costs_no_count(
    jump: int,
) -> None:
    unw = unwrapper()
    speed = 96  # counts per read: 1 m/s
    true = [k * speed for k in range(20)]
    raw = list(true)
    raw[10] += jump
    results = feed(unw, raw, [k * T_NS for k in range(20)])
    bad = [k for k, r in enumerate(results) if not r.ok]
    assert bad == [10]
    assert "spike" in results[10].detail and f"{true[10] - true[9] + jump:+d} counts" in (
        results[10].detail
    )
    assert results[10].count == true[9]  # held: the glitch never entered the count
    assert [r.count for k, r in enumerate(results) if k != 10] == [
        t for k, t in enumerate(true) if k != 10
    ]


@pytest.mark.parametrize("jump", [160, -160, 380, -300])
def test_an_offset_that_stays_is_refused_once_and_re_based_without_the_jump(jump: int) -> None:
    unw = unwrapper()
    true = [k * 96 for k in range(20)]
    raw = [c + (jump if k >= 10 else 0) for k, c in enumerate(true)]
    results = feed(unw, raw, [k * T_NS for k in range(20)])
    assert [k for k, r in enumerate(results) if not r.ok] == [10]
    assert results[-1].count == true[-1] - true[10] + true[9]  # one read's travel lost


def test_hard_brake_at_one_g_from_the_speed_limit_never_trips() -> None:
    # 5 m/s to rest at 1 g (a tyre's friction limit), reads 0-2 ms late (stamped when
    # latched), the position rounded down to whole counts
    rng = random.Random(1)
    unw = unwrapper()
    t = 0.0
    x = 0.0
    v = 5.0
    stamp = 0
    for k in range(200):
        target = k * T_NS + rng.randrange(0, 2_000_000)
        dt = (target - stamp) * 1e-9
        stamp = target
        if k > 20:
            dv = min(v, G * dt)
            x += (v - 0.5 * dv) * dt
            v -= dv
        else:
            x += v * dt
        t += dt
        result = unw.update(math.floor(x * COUNTS_PER_METRE) % MODULUS, stamp)
        assert result.ok, (k, result)
    assert v == 0.0


def test_a_count_dithering_at_rest_never_trips() -> None:
    rng = random.Random(2)
    unw = unwrapper()
    for k in range(2000):
        assert unw.update((5000 + rng.randrange(2)) % MODULUS, k * T_NS).ok
    assert unw.count in (0, 1)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(min_value=0, max_value=2**32 - 1),
    accel_fraction=st.floats(min_value=0.0, max_value=1.0),
    late_ms=st.floats(min_value=0.0, max_value=3.0),
)
def test_any_motion_within_the_acceleration_bound_never_trips(
    seed: int, accel_fraction: float, late_ms: float
) -> None:
    """Random speed profiles whose acceleration jumps anywhere in +-A every read (the
    harshest real motion the bound allows: a bump, a slip onset, a lock-up), reads late by
    up to ``late_ms`` (stamped when latched), positions rounded and flickering by a count."""
    rng = random.Random(seed)
    a_max = accel_fraction * MAX_WHEEL_ACCEL_MPS2
    unw = unwrapper()
    x = 0.0
    v = rng.uniform(-4.0, 4.0)
    stamp = 0
    for k in range(300):
        target = k * T_NS + round(rng.uniform(0.0, late_ms) * 1e6)
        dt = (target - stamp) * 1e-9
        stamp = target
        a = rng.uniform(-a_max, a_max)
        if abs(v + a * dt) > 4.9:
            a = -a
        x += v * dt + 0.5 * a * dt * dt
        v += a * dt
        read = math.floor(x * COUNTS_PER_METRE) - rng.randrange(2)  # an edge's flicker
        result = unw.update(read % MODULUS, stamp)
        assert result.ok, (k, v, a, result)


def test_bus_counter_held_between_frames_with_jittered_stamps_never_trips() -> None:
    """An MCU latching the counter every 20 ms, read every 10 ms (each frame is held for
    two reads, the same stamp), the stamp its arrival time (0-4 ms after the latch), the
    speed stepping up and down at 1 g between rest and 3 m/s (nearer the 5 m/s limit a
    stamp 4 ms late is the speed limit's business, not the spike test's)."""
    rng = random.Random(3)
    unw = unwrapper()
    x = 0.0
    v = 0.0
    frames: list[tuple[int, int]] = []
    for n in range(400):
        a = G if (n // 50) % 2 == 0 else -G
        dt = 0.02
        if not 0.0 <= v + a * dt <= 3.0:
            a = 0.0
        x += v * dt + 0.5 * a * dt * dt
        v += a * dt
        frames.append((math.floor(x * COUNTS_PER_METRE), n * 2 * T_NS + rng.randrange(4_000_000)))
    for k in range(2, 798):
        # the newest frame received by the read at k * 10 ms + 5 ms
        now = k * T_NS + 5_000_000
        count, stamp = max((f for f in frames if f[1] <= now), key=lambda f: f[1])
        result = unw.update(count % MODULUS, stamp)
        assert result.ok, (k, result)


def test_a_glitch_in_a_bus_frame_held_for_two_reads_is_one_episode() -> None:
    # at a 20 ms frame period (192 counts) the bound is 4 x 95 + 4 + 192 / 20 x 4 counts
    unw = unwrapper()
    reads = [(k // 2 * 192 + (600 if k // 2 == 10 else 0), k // 2 * 2 * T_NS) for k in range(40)]
    results = [unw.update(c % MODULUS, t) for c, t in reads]
    assert [k for k, r in enumerate(results) if not r.ok] == [20, 21]
    assert results[20].detail == results[21].detail and "spike" in results[20].detail
    assert results[-1].count == 19 * 192


def test_an_encoder_resuming_at_speed_is_not_a_spike() -> None:
    # stopped (pulses lost) while the wheel turned at 1.5 m/s, then counting again: after
    # a step of 0 counts the counter cannot tell that from a start, so it is not tested
    unw = unwrapper()
    counts = [0] * 10 + [144 * k for k in range(1, 20)]
    results = feed(unw, counts, [k * T_NS for k in range(len(counts))])
    assert all(r.ok for r in results)
    assert results[-1].count == counts[-1]


def test_a_speed_change_beyond_the_bound_is_refused_once_and_loses_no_count() -> None:
    # 0.5 m/s to 2 m/s within one read (no wheel does that: e.g. a counter that skipped
    # pulses, or a bound too tight for a robot): one read refused, none of its travel lost
    unw = unwrapper()
    counts = [48 * k for k in range(10)] + [432 + 192 * k for k in range(1, 20)]
    results = feed(unw, counts, [k * T_NS for k in range(len(counts))])
    assert [k for k, r in enumerate(results) if not r.ok] == [10]
    assert all(r.ok for r in results[11:])
    assert results[-1].count == counts[-1]


def test_after_garbage_two_consistent_steps_are_accepted() -> None:
    rng = random.Random(4)
    unw = unwrapper()
    feed(unw, [0, 96, 192], [0, T_NS, 2 * T_NS])
    t = 3 * T_NS
    for _ in range(20):
        unw.update(rng.randrange(MODULUS), t)
        t += T_NS
    base = 40_000
    assert unw.update(base, t) is not None
    unw.update(base + 50, t + T_NS)
    assert unw.update(base + 100, t + 2 * T_NS).ok
    assert unw.update(base + 150, t + 3 * T_NS).ok


@pytest.mark.parametrize("jump", [50, -60, 98, 130])
def test_a_spike_too_small_to_refuse_is_taken_and_its_return_is_not_blamed(jump: int) -> None:
    unw = unwrapper()
    true = [k * 96 for k in range(20)]
    raw = [c + (jump if k == 10 else 0) for k, c in enumerate(true)]
    results = feed(unw, raw, [k * T_NS for k in range(20)])
    assert all(r.ok for r in results)
    assert [r.count for k, r in enumerate(results) if k != 10] == [
        c for k, c in enumerate(true) if k != 10
    ]


def test_without_a_time_base_nothing_is_tested() -> None:
    # reads with the same stamp (a held value, or a test's script): no recent speed
    unw = CounterUnwrapper(16, max_accel_mps2=MAX_WHEEL_ACCEL_MPS2, metres_per_count=MPC)
    for c in (0, 50, 10, 400, 3):
        assert unw.update(c, 0).ok


# -- the channel and the virtual robot --------------------------------------------------


class TimedCounter(CounterChannel):
    def __init__(self, script: list[tuple[int, int]]) -> None:
        config = CounterChannelConfig(name="enc", role=Role.LEFT_WHEEL, bits=16, max_speed_mps=5)
        super().__init__(config, CounterCalibration(metres_per_count=MPC))
        self.script = list(script)

    def _read_raw(self, timeout_s: float) -> RawReading | None:
        value, t_ns = self.script.pop(0)
        return RawReading(value, t_ns)


def test_channel_names_the_spike_and_holds_the_travel() -> None:
    script = [(96 * k + (250 if k == 5 else 0), k * T_NS) for k in range(8)]
    ch = TimedCounter(script)
    samples = [ch.read(t) for _, t in script]
    spike = samples[5]
    assert (spike.valid, spike.reason, spike.count) == (False, Reason.COUNTER_JUMP, 4 * 96)
    assert spike.detail.startswith("step of +346 counts (raw 384 -> 730) in 10.0 ms")
    assert spike.value == pytest.approx(4 * 96 * MPC)
    assert all(s.valid for k, s in enumerate(samples) if k != 5)
    assert samples[6].count == 6 * 96 and ch.faults == 1


def virtual(scenario: dict[str, Any], faults: list[dict[str, Any]]) -> HalConfig:
    channel = {"kind": "counter", "bits": 16, "max_speed_mps": 5.0}
    codes = {"kind": "code", "bits": 10}
    return HalConfig.model_validate(
        {
            "backend": "virtual",
            "options": {"scenario": scenario, "seed": 5, "faults": faults},
            "channels": [
                {**channel, "name": "enc_rl", "role": "left_wheel"},
                {**channel, "name": "enc_rr", "role": "right_wheel"},
                {**codes, "name": "gyro_z", "role": "yaw_rate"},
                {**codes, "name": "accel_x", "role": "accel_x"},
                {**codes, "name": "accel_y", "role": "accel_y"},
            ],
        }
    )


def run(config: HalConfig, seconds: float) -> list[Any]:
    backend = open_backend(config)
    try:
        return [backend.read_all((k + 1) * T_NS) for k in range(round(seconds * 100))]
    finally:
        backend.close()


DRIVE = {
    "name": "brake",
    "rest_s": 1.0,
    "drive_s": 3.0,
    "speed_mps": 1.3,
    "steering_deg": 8.0,
    "ramp_s": 0.1,  # 13 m/s^2: harder than the robot can brake (0.5 g)
    "segments": [{"stop_s": 1.0}, {"duration_s": 2.0, "speed_mps": 1.3, "steering_deg": 0.0}],
    "final_rest_s": 1.0,
}


def test_virtual_robot_hard_brakes_and_bumps_never_trip() -> None:
    # its slip bursts and bumps at ten times their normal rate
    config = virtual(DRIVE, [])
    data = config.model_dump(mode="json")
    data["options"]["params"] = {
        "slip": {"burst_rate_per_s": 5.0},
        "bumps": {"rate_per_m": 2.0, "extra_travel_max_m": 0.005, "duration_min_s": 0.02},
    }
    snapshots = run(HalConfig.model_validate(data), 9.0)
    faults = [
        s
        for snap in snapshots
        for s in snap.faults
        if s.role in (Role.LEFT_WHEEL, Role.RIGHT_WHEEL)
    ]
    assert faults == []


@pytest.mark.parametrize(("counts", "persistent"), [(200, False), (-300, False), (200, True)])
def test_virtual_counter_jump_below_the_speed_limit_is_named_and_costs_no_travel(
    counts: int, persistent: bool
) -> None:
    fault = {
        "kind": "counter_jump",
        "role": "right_wheel",
        "start_s": 2.5,
        "counts": counts,
        "persistent": persistent,
    }
    clean = run(virtual(DRIVE, []), 4.0)
    glitched = run(virtual(DRIVE, [fault]), 4.0)
    bad = [k for k, snap in enumerate(glitched) if not snap[Role.RIGHT_WHEEL].valid]
    assert len(bad) == 1 and glitched[bad[0]][Role.RIGHT_WHEEL].reason is Reason.COUNTER_JUMP
    assert abs(bad[0] * 0.01 + 0.01 - 2.5) <= 0.011
    after = [k for k in range(len(clean)) if k > bad[0]]
    lost = 0 if not persistent else 1
    for k in after:
        c, g = clean[k][Role.RIGHT_WHEEL].count, glitched[k][Role.RIGHT_WHEEL].count
        assert c is not None and g is not None
        if lost:
            step = clean[bad[0]][Role.RIGHT_WHEEL].count - clean[bad[0] - 1][Role.RIGHT_WHEEL].count
            assert g == c - step  # re-based: the jump and that one read's travel left out
        else:
            assert g == c  # continuous: the glitch never entered the travel
