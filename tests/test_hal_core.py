"""HAL core: counter unwrapping, code validation, channel/backend error policy, config
errors, registry, clock."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from collections.abc import Callable
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal import registry
from hal.base import Backend, Channel, CodeChannel, CounterChannel, RawReading
from hal.calibration import CounterCalibration, LinearCalibration
from hal.clock import WallClock
from hal.config import (
    CodeChannelConfig,
    CounterChannelConfig,
    HalConfig,
    load_hal_config,
    parse_hal_config,
)
from hal.counter import MAX_WHEEL_ACCEL_MPS2, CounterUnwrapper
from hal.errors import (
    BackendClosedError,
    BackendNotFoundError,
    ConfigError,
    DecodeError,
    DeviceError,
    DeviceLostError,
    HalError,
    ReadTimeoutError,
    SequenceGapError,
)
from hal.types import ChannelKind, Reason, Role, Sample

# -- counter unwrapping ------------------------------------------------------------------


@st.composite
def counter_runs(draw: st.DrawFn) -> tuple[int, int, list[int], bool]:
    bits = draw(st.integers(min_value=2, max_value=64))
    half = 1 << (bits - 1)
    start = draw(st.integers(min_value=0, max_value=(1 << bits) - 1))
    steps = draw(
        st.lists(st.integers(min_value=-(half - 1), max_value=half - 1), min_size=1, max_size=60)
    )
    invert = draw(st.booleans())
    return bits, start, steps, invert


@settings(max_examples=300, deadline=None)
@given(counter_runs())
def test_unwrap_recovers_the_true_count_through_rollover_at_every_width(
    run: tuple[int, int, list[int], bool],
) -> None:
    bits, start, steps, invert = run
    unwrapper = CounterUnwrapper(bits, invert=invert)
    modulus = 1 << bits
    true_count = 0
    raw = start
    assert unwrapper.update(raw, 0).ok
    for k, step in enumerate(steps, start=1):
        raw = (raw + (-step if invert else step)) % modulus
        result = unwrapper.update(raw, k)
        if -(1 << 63) <= true_count + step < 1 << 63:
            true_count += step
            assert result.ok, result
            assert result.step == step
        else:  # only 64-bit counters get here: the signed 64-bit count is kept
            assert not result.ok and "overflow the signed 64-bit" in result.detail
            unwrapper.reset()  # (a real robot never gets here; start afresh)
            unwrapper.update(raw, k)
            true_count = 0
        assert result.count == true_count or not result.ok
        assert unwrapper.count == true_count
    assert -(1 << 63) <= unwrapper.count < 1 << 63


@pytest.mark.parametrize("bits", [2, 8, 16, 24, 32, 48, 64])
def test_unwrap_counts_across_many_rollovers(bits: int) -> None:
    unwrapper = CounterUnwrapper(bits)
    modulus = 1 << bits
    # the largest unambiguous step (capped so 39 of them fit the signed 64-bit count)
    step = max(1, min((modulus >> 1) - 1, 1 << 57))
    raw = modulus - 1
    unwrapper.update(raw, 0)
    for k in range(1, 40):
        raw = (raw + step) % modulus
        assert unwrapper.update(raw, k).ok
    assert unwrapper.count == 39 * step


@settings(max_examples=200, deadline=None)
@given(
    bits=st.integers(min_value=4, max_value=64),
    data=st.data(),
)
def test_jump_beyond_limit_is_refused_then_recovers(bits: int, data: st.DataObject) -> None:
    half = 1 << (bits - 1)
    limit = data.draw(st.integers(min_value=1, max_value=half - 1), label="limit")
    unwrapper = CounterUnwrapper(bits, max_jump_counts=limit)
    modulus = 1 << bits
    raw = data.draw(st.integers(min_value=0, max_value=modulus - 1), label="start")
    unwrapper.update(raw, 0)
    good = unwrapper.count
    # magnitudes beyond limit + 1, so that the read after the jump is implausible from the
    # last good value too (a value plausible from both is taken from the good one)
    if limit + 2 > half - 2:
        return  # no refusable, unambiguous jump exists at this width and limit
    magnitude = data.draw(st.integers(min_value=limit + 2, max_value=half - 2), label="jump")
    jump = magnitude * data.draw(st.sampled_from([-1, 1]), label="sign")
    glitched = (raw + jump) % modulus
    refused = unwrapper.update(glitched, 1)
    assert not refused.ok
    assert refused.count == good
    assert "exceeds the limit" in refused.detail
    persistent = data.draw(st.booleans(), label="persistent")
    if persistent:
        # the counter really moved to a new base: re-base after one refused sample
        nxt = (glitched + 1) % modulus
        result = unwrapper.update(nxt, 2)
        assert result.ok and result.count == good + 1
    else:
        # a one-off glitch: the next read continues from the last good value
        result = unwrapper.update((raw + 1) % modulus, 2)
        assert result.ok and result.count == good + 1


@settings(max_examples=100, deadline=None)
@given(
    bits=st.integers(min_value=8, max_value=32),
    garbage=st.lists(st.integers(min_value=0), min_size=1, max_size=10),
)
def test_unwrap_never_wedges(bits: int, garbage: list[int]) -> None:
    modulus = 1 << bits
    unwrapper = CounterUnwrapper(bits, max_jump_counts=10)
    unwrapper.update(0, 0)
    for k, value in enumerate(garbage, start=1):
        unwrapper.update(value % modulus, k)
    # after any garbage, two consecutive plausible reads are accepted again
    base = 12345 % modulus
    unwrapper.update(base, 100)
    assert unwrapper.update((base + 3) % modulus, 101).ok
    assert unwrapper.update((base + 6) % modulus, 102).ok


def test_speed_limit_scales_with_elapsed_time() -> None:
    # 1 mm per count, 2 m/s: 20 counts per 10 ms (+1 slack)
    unwrapper = CounterUnwrapper(16, max_speed_mps=2.0, metres_per_count=0.001)
    unwrapper.update(0, 0)
    assert unwrapper.update(21, 10_000_000).ok
    refused = unwrapper.update(21 + 30, 20_000_000)
    assert not refused.ok and "limit of 21 counts" in refused.detail
    # after a long gap (e.g. reads timed out) a larger step is plausible
    assert unwrapper.update(21 + 200, 120_000_000).ok


def test_unwrapper_rejects_bad_configuration_and_raw() -> None:
    with pytest.raises(ConfigError):
        CounterUnwrapper(1)
    with pytest.raises(ConfigError):
        CounterUnwrapper(65)
    with pytest.raises(ConfigError):
        CounterUnwrapper(16, max_jump_counts=0)
    with pytest.raises(ValueError, match="outside the 8-bit range"):
        CounterUnwrapper(8).update(256, 0)


# -- channels ----------------------------------------------------------------------------


class ScriptedCounter(CounterChannel):
    """A counter channel fed from a list: ints, RawReadings or exceptions to raise."""

    def __init__(self, config: CounterChannelConfig, script: list[Any]) -> None:
        super().__init__(config, CounterCalibration(metres_per_count=0.01))
        self.script = list(script)

    def _read_raw(self, timeout_s: float) -> RawReading | None:
        item = self.script.pop(0)
        if isinstance(item, BaseException):
            raise item
        if item is None or isinstance(item, RawReading):
            return item
        return RawReading(int(item), 0)


class ScriptedCode(CodeChannel):
    def __init__(self, config: CodeChannelConfig, script: list[Any]) -> None:
        super().__init__(config, LinearCalibration(scale=0.01, offset=-5.12, unit="V"))
        self.script = list(script)

    def _read_raw(self, timeout_s: float) -> RawReading | None:
        item = self.script.pop(0)
        if isinstance(item, BaseException):
            raise item
        if item is None or isinstance(item, RawReading):
            return item
        return RawReading(int(item), 0)


def counter_config(**kw: Any) -> CounterChannelConfig:
    return CounterChannelConfig(name="enc", role=Role.LEFT_WHEEL, bits=kw.pop("bits", 8), **kw)


def code_config(**kw: Any) -> CodeChannelConfig:
    return CodeChannelConfig(name="gyro", role=Role.YAW_RATE, bits=kw.pop("bits", 10), **kw)


def test_counter_channel_sample_fields_and_rollover() -> None:
    ch = ScriptedCounter(counter_config(bits=8), [250, 5, 10])
    first = ch.read(0)
    assert first == Sample(
        "enc", Role.LEFT_WHEEL, ChannelKind.COUNTER, 250, 0.0, 0, True, Reason.OK, 0
    )
    second = ch.read(10)
    assert second.count == 11 and second.value == pytest.approx(0.11) and second.raw == 5
    assert ch.read(20).count == 16
    with pytest.raises(dataclasses.FrozenInstanceError):
        second.value = 1.0  # type: ignore[misc]
    assert not hasattr(second, "__dict__")  # slots


def test_counter_jump_is_an_invalid_sample_and_the_count_holds() -> None:
    ch = ScriptedCounter(counter_config(bits=16, max_jump_counts=100), [0, 50, 30_000, 60])
    ch.read(0)
    assert ch.read(1).count == 50
    jump = ch.read(2)
    assert (jump.valid, jump.reason, jump.count, jump.raw) == (
        False,
        Reason.COUNTER_JUMP,
        50,
        30_000,
    )
    assert jump.value == pytest.approx(0.5)
    after = ch.read(3)
    assert after.valid and after.count == 60
    assert ch.faults == 1 and ch.reads == 4


def test_counter_channel_runs_the_spike_test_at_the_wheel_acceleration_bound() -> None:
    # (the test itself: tests/test_counter_glitch.py)
    ch = ScriptedCounter(counter_config(bits=16), [])
    assert ch.unwrapper.max_accel_mps2 == MAX_WHEEL_ACCEL_MPS2 == pytest.approx(98.0665)


def test_counter_raw_beyond_width_is_a_decode_error() -> None:
    ch = ScriptedCounter(counter_config(bits=8), [3, 256, -1, 4])
    ch.read(0)
    for _ in range(2):
        bad = ch.read(1)
        assert bad.reason is Reason.DECODE_ERROR and "outside the 8-bit range" in bad.detail
        assert bad.count == 0
    assert ch.read(2).count == 1


@pytest.mark.parametrize(
    ("code", "reason"),
    [
        (0, Reason.SATURATED),
        (1, Reason.SATURATED),
        (2, Reason.OK),
        (1021, Reason.OK),
        (1022, Reason.SATURATED),
        (1023, Reason.SATURATED),
        (1024, Reason.DECODE_ERROR),
        (-1, Reason.DECODE_ERROR),
        (5000, Reason.DECODE_ERROR),
    ],
)
def test_code_channel_rails(code: int, reason: Reason) -> None:
    ch = ScriptedCode(code_config(saturation_margin_codes=1), [code, 512])
    sample = ch.read(0)
    assert sample.reason is reason, sample
    assert sample.raw == code
    if reason is Reason.DECODE_ERROR:
        assert sample.value != sample.value  # NaN: no physical value for an impossible code
    else:
        assert sample.value == pytest.approx(code * 0.01 - 5.12)
    assert ch.read(1).valid  # the channel keeps working


def test_code_channel_out_of_range_and_no_rail_check() -> None:
    ch = ScriptedCode(code_config(valid_min=-1.0, valid_max=1.0), [512, 700, 300])
    assert ch.read(0).valid
    high = ch.read(1)
    assert (
        high.reason is Reason.OUT_OF_RANGE and "1.88 V outside the valid range -1..1" in high.detail
    )
    assert ch.read(2).reason is Reason.OUT_OF_RANGE
    no_rails = ScriptedCode(code_config(saturation_margin_codes=None), [0, 1023])
    assert no_rails.read(0).valid and no_rails.read(1).valid


def test_signed_code_channel_range() -> None:
    ch = ScriptedCode(code_config(bits=16, signed=True), [-32768, -32767, 32767, 32768, 0])
    assert [ch.read(k).reason for k in range(5)] == [
        Reason.SATURATED,
        Reason.OK,
        Reason.SATURATED,
        Reason.DECODE_ERROR,
        Reason.OK,
    ]


@pytest.mark.parametrize(
    ("error", "reason"),
    [
        (ReadTimeoutError("no EOC"), Reason.TIMEOUT),
        (TimeoutError("os timeout"), Reason.TIMEOUT),
        (DecodeError("bad frame"), Reason.DECODE_ERROR),
        (SequenceGapError("lost 3"), Reason.SEQUENCE_GAP),
        (DeviceError("EIO"), Reason.DEVICE_ERROR),
        (OSError(5, "Input/output error"), Reason.DEVICE_ERROR),
    ],
)
def test_raw_read_failures_become_invalid_samples(error: Exception, reason: Reason) -> None:
    for ch in (
        ScriptedCounter(counter_config(), [7, error, 9]),
        ScriptedCode(code_config(), [512, error, 513]),
    ):
        assert ch.read(0).valid
        bad = ch.read(1)
        assert bad.reason is reason and not bad.valid and bad.raw is None
        assert type(error).__name__ in bad.detail
        assert ch.read(2).valid


def test_device_lost_propagates_from_a_channel() -> None:
    ch = ScriptedCounter(counter_config(), [DeviceLostError("gone")])
    with pytest.raises(DeviceLostError):
        ch.read(0)


def test_stale_and_never_received() -> None:
    ch = ScriptedCode(
        code_config(stale_timeout_s=0.05),
        [None, RawReading(512, 1_000_000_000), RawReading(512, 1_000_000_000)],
    )
    never = ch.read(0)
    assert never.reason is Reason.STALE and "no value received yet" in never.detail
    assert ch.read(1_040_000_000).valid
    stale = ch.read(1_060_000_000)
    assert stale.reason is Reason.STALE and "60.0 ms old" in stale.detail
    assert stale.value == pytest.approx(0.0)  # the held value is kept for the log


def test_backend_reported_reason_marks_the_sample() -> None:
    ch = ScriptedCounter(
        counter_config(), [RawReading(1, 0), RawReading(5, 1, Reason.SEQUENCE_GAP, "lost 2 frames")]
    )
    ch.read(0)
    gap = ch.read(1)
    assert gap.reason is Reason.SEQUENCE_GAP and gap.detail == "lost 2 frames"
    assert gap.count == 4  # the count is real and is kept


# -- backend base ------------------------------------------------------------------------


def minimal_hal(backend: str = "scripted", **extra: Any) -> dict[str, Any]:
    return {
        "backend": backend,
        "channels": [
            {"kind": "counter", "name": "l", "role": "left_wheel", "bits": 16,
             "calibration": {"metres_per_count": 0.001}},
            {"kind": "counter", "name": "r", "role": "right_wheel", "bits": 16,
             "calibration": {"wheel_radius_m": 0.1, "pulses_per_rev": 500, "edges_per_pulse": 4}},
            {"kind": "code", "name": "g", "role": "yaw_rate", "bits": 10,
             "calibration": {"v_ref": 5.0, "volts_per_unit": 1.27, "zero_volts": 2.5, "gain": 1.4}},
            {"kind": "code", "name": "ax", "role": "accel_x", "bits": 10,
             "calibration": {"scale": 0.02, "offset": -10.24}},
            {"kind": "code", "name": "ay", "role": "accel_y", "bits": 10,
             "calibration": {"scale": 0.02, "offset": -10.24}},
        ],
        **extra,
    }  # fmt: skip


class ScriptedBackend(Backend):
    """A backend whose begin-read hook and channels follow a script (core tests only)."""

    name = "scripted"

    def __init__(self, config: HalConfig, begin: Callable[[int], None] | None = None) -> None:
        super().__init__(config)
        self.begin = begin
        self.opened = 0
        self.closed = 0

    def _open(self) -> None:
        self.opened += 1

    def _close(self) -> None:
        self.closed += 1

    def _create_channel(self, config: Any, calibration: Any) -> Channel:
        if isinstance(config, CounterChannelConfig):
            return ScriptedCounter(config, list(range(0, 10_000, 7)))
        return ScriptedCode(config, [512] * 1000)

    def _begin_read(self, t_ns: int) -> None:
        if self.begin is not None:
            self.begin(t_ns)


def test_backend_lifecycle_and_read_all() -> None:
    backend = ScriptedBackend(parse_hal_config(minimal_hal()))
    with pytest.raises(BackendClosedError, match="call open"):
        backend.read_all(0)
    with backend:
        backend.open()
        assert backend.opened == 1
        snap = backend.read_all(123)
        assert snap.t_ns == 123 and len(snap) == 5 and snap.all_valid
        assert snap[Role.YAW_RATE].value == pytest.approx(
            512 * (5 / 1024) / (1.27 * 1.4) - 2.5 / (1.27 * 1.4)
        )
        assert backend.truth() is None and snap.truth is None
    assert backend.closed == 1
    backend.close()
    assert backend.closed == 1
    with pytest.raises(BackendClosedError, match="closed"):
        backend.read_all(0)


def test_begin_read_failure_invalidates_the_tick_and_the_next_tick_works() -> None:
    failures = [ReadTimeoutError("latch timed out"), None]

    def begin(t_ns: int) -> None:
        err = failures.pop(0) if failures else None
        if err is not None:
            raise err

    backend = ScriptedBackend(parse_hal_config(minimal_hal()), begin)
    backend.open()
    bad = backend.read_all(0)
    assert len(bad.faults) == 5 and all(s.reason is Reason.TIMEOUT for s in bad)
    assert all("latch timed out" in s.detail for s in bad)
    assert backend.read_all(1).all_valid
    backend.close()


def test_device_lost_propagates_from_read_all() -> None:
    def begin(t_ns: int) -> None:
        raise DeviceLostError("card unplugged")

    backend = ScriptedBackend(parse_hal_config(minimal_hal()), begin)
    backend.open()
    with pytest.raises(DeviceLostError, match="unplugged"):
        backend.read_all(0)
    backend.close()


def test_missing_calibration_is_a_config_error_at_open() -> None:
    data = minimal_hal()
    del data["channels"][2]["calibration"]
    backend = ScriptedBackend(parse_hal_config(data))
    with pytest.raises(ConfigError, match=r"'g' \(yaw_rate\).*needs a \[calibration\]"):
        backend.open()


# -- config ------------------------------------------------------------------------------


def config_error(data: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as info:
        parse_hal_config(data)
    return str(info.value)


def test_config_errors_name_the_field_the_value_and_the_expectation() -> None:
    data = minimal_hal()
    data["channels"][0]["bits"] = 99
    data["channels"][1]["colour"] = "red"
    data["channels"][2]["role"] = "pitch"
    message = config_error(data)
    assert "hal.channels[0].bits = 99: Input should be less than or equal to 64" in message
    assert "hal.channels[1].colour = 'red': unknown field" in message
    assert "hal.channels[2].role = 'pitch': Input should be" in message


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda d: d["channels"].pop(), "missing channels for roles: accel_y"),
        (
            lambda d: d["channels"][1].update(role="left_wheel"),
            "role 'left_wheel' is given to both",
        ),
        (lambda d: d["channels"][1].update(name="l"), "channel name 'l' is used twice"),
        (
            lambda d: d["channels"][2].update(kind="counter", calibration={"metres_per_count": 1}),
            "role 'yaw_rate' needs kind 'code'",
        ),
        (lambda d: d["channels"][0].update(calibration={}), "needs metres_per_count"),
        (
            lambda d: d["channels"][0]["calibration"].update(wheel_radius_m=0.1, pulses_per_rev=5),
            "not both",
        ),
        (lambda d: d["channels"][3].update(calibration={"offset": 1.0}), "needs scale"),
        (lambda d: d["channels"][3]["calibration"].update(scale=0.0), "scale must be non-zero"),
        (lambda d: d["channels"][3].update(valid_min=2.0, valid_max=1.0), "must be below"),
        (lambda d: d["channels"][3].update(saturation_margin_codes=600), "leaves no unsaturated"),
        (lambda d: d["channels"][0].update(max_jump_counts=40_000), "exceeds half the 16-bit"),
        (lambda d: d["channels"][0].update(name="9bad"), "hal.channels[0].name = '9bad'"),
        (lambda d: d.update(backend="Bad Name"), "hal.backend = 'Bad Name'"),
    ],
)
def test_config_rejections(mutate: Callable[[dict[str, Any]], Any], expected: str) -> None:
    data = minimal_hal()
    mutate(data)
    assert expected in config_error(data)


def test_calibration_helpers_match_the_calibration_models() -> None:
    config = parse_hal_config(minimal_hal())
    right = config.channels[1]
    assert isinstance(right, CounterChannelConfig) and right.calibration is not None
    assert right.calibration.to_calibration() == CounterCalibration.encoder(
        wheel_radius_m=0.1, pulses_per_rev=500, gear_ratio=1.0, edges_per_pulse=4
    )
    gyro = config.channels[2]
    assert isinstance(gyro, CodeChannelConfig) and gyro.calibration is not None
    assert gyro.calibration.to_calibration(10) == LinearCalibration.adc(
        bits=10, v_ref=5.0, volts_per_unit=1.27, zero_volts=2.5, gain=1.4
    )
    assert config.channel_for(Role.STEERING) is None


def test_load_hal_config_errors_name_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read"):
        load_hal_config(missing)
    bad = tmp_path / "bad.toml"
    bad.write_text("[hal\nbackend=", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_hal_config(bad)
    no_table = tmp_path / "empty.toml"
    no_table.write_text("[daq]\nrate = 100\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"empty.toml: no \[hal\] table"):
        load_hal_config(no_table)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[hal]\nbackend = "virtual"\nchannels = []\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"wrong.toml: hal.channels = \[\]: List should have"):
        load_hal_config(wrong)


def test_shipped_test_configs_validate() -> None:
    data = Path(__file__).parent / "data"
    for name in ("hal-virtual.toml", "hal-upp-emulator.toml"):
        config = load_hal_config(data / name)
        registry.validate_backend_options(config)


def test_backend_options_are_validated_with_their_paths() -> None:
    config = parse_hal_config(minimal_hal("upp", options={"io": "pci", "latch_timeout_s": -1}))
    with pytest.raises(ConfigError) as info:
        registry.validate_backend_options(config)
    assert "hal.options.io = 'pci': Input should be 'mmap' or 'port'" in str(info.value)
    assert "hal.options.latch_timeout_s = -1" in str(info.value)


# -- registry ----------------------------------------------------------------------------


def test_unknown_backend_lists_the_known_ones() -> None:
    with pytest.raises(BackendNotFoundError) as info:
        registry.resolve_backend("warp-drive")
    assert "unknown HAL backend 'warp-drive'" in str(info.value)
    assert "upp" in str(info.value) and "virtual" in str(info.value)
    assert isinstance(info.value, HalError) and isinstance(info.value, LookupError)


def test_builtin_backends_resolve() -> None:
    from hal.upp.backend import UppBackend
    from hal.virtual.backend import VirtualBackend

    assert registry.resolve_backend("upp") is UppBackend
    assert registry.resolve_backend("virtual") is VirtualBackend
    assert {"upp", "virtual"} <= set(registry.known_backends())


def test_registry_imports_lazily() -> None:
    code = (
        "import sys, hal.registry as r\n"
        "assert 'hal.upp.backend' not in sys.modules and 'hal.virtual.backend' not in sys.modules\n"
        "r.known_backends()\n"
        "assert 'hal.upp.backend' not in sys.modules\n"
        "r.resolve_backend('upp')\n"
        "assert 'hal.upp.backend' in sys.modules and 'hal.virtual.backend' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_third_party_backend_through_the_entry_point_group(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    here = EntryPoint(
        name="scripted", value=f"{__name__}:ScriptedBackend", group=registry.ENTRY_POINT_GROUP
    )
    broken = EntryPoint(
        name="broken", value="no_such_module_xyz:Thing", group=registry.ENTRY_POINT_GROUP
    )
    not_backend = EntryPoint(
        name="notbackend", value=f"{__name__}:minimal_hal", group=registry.ENTRY_POINT_GROUP
    )
    shadow = EntryPoint(
        name="upp", value=f"{__name__}:ScriptedBackend", group=registry.ENTRY_POINT_GROUP
    )

    def fake_entry_points(*, group: str) -> list[EntryPoint]:
        assert group == "posd.hal.backends"
        return [here, broken, not_backend, shadow]

    monkeypatch.setattr(registry, "entry_points", fake_entry_points)
    assert registry.resolve_backend("scripted") is ScriptedBackend
    backend = registry.open_backend(parse_hal_config(minimal_hal("scripted")))
    assert backend.read_all(0).all_valid
    backend.close()
    with pytest.raises(ConfigError, match="cannot import 'no_such_module_xyz'"):
        registry.resolve_backend("broken")
    with pytest.raises(ConfigError, match=r"is not a hal\.base\.Backend"):
        registry.resolve_backend("notbackend")
    assert registry.resolve_backend("upp").__name__ == "UppBackend"  # built-in wins


# -- clock -------------------------------------------------------------------------------


def test_wall_clock_maps_once_with_a_fixed_offset() -> None:
    import time

    clock = WallClock.capture()
    now_mono = time.monotonic_ns()
    assert abs(clock.to_wall_ns(now_mono) - time.time_ns()) < 50_000_000
    assert clock.to_monotonic_ns(clock.to_wall_ns(now_mono)) == now_mono
    assert clock.to_wall_ns(now_mono + 10) - clock.to_wall_ns(now_mono) == 10
    fixed = WallClock(monotonic_at_start_ns=100, wall_at_start_ns=1_000)
    assert fixed.offset_ns == 900 and fixed.to_wall_ns(150) == 1_050


# -- bench -------------------------------------------------------------------------------


def test_bench_hal_read_json_shape(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from bench import hal_read

    out = tmp_path / "hal_read.json"
    assert hal_read.main(["--json", str(out), "--samples", "20", "--backends", "virtual"]) == 0
    figures = json.loads(out.read_text(encoding="utf-8"))
    assert list(figures) == ["backends"]
    virtual = figures["backends"]["virtual"]
    assert virtual["samples"] == 20
    assert 0 < virtual["median_us"] <= virtual["p99_us"] <= virtual["max_us"]
    assert "virtual" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        hal_read.main(["--json", str(out), "--backends", "nope"])
