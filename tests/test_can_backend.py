"""CAN bridge backend on python-can's real `virtual` interface, fed by the MCU emulator.

Lockstep: the emulator sends one 10 ms cycle, the test waits until the backend's listener
has seen those frames, then reads a tick; the raw values must be the simulator's.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import random
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal.can import POSD_MCU_DBC
from hal.can.backend import CAN_ERR_BUSOFF, STAT_NAMES, CanBackend
from hal.can.dbc import load_dbc, signal_spec
from hal.can.errors import CanConfigError
from hal.can.mcu_emulator import ENCODERS_ID, IMU_ID, McuEmulator, McuFaults
from hal.config import parse_hal_config
from hal.errors import BackendClosedError, ConfigError
from hal.registry import resolve_backend
from hal.types import Reason, Role

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
_counter = itertools.count()


def mcu_hal_table(**options: Any) -> dict[str, Any]:
    """configs/can-mcu-virtual.toml's [hal] on a fresh virtual channel, for lockstep runs:
    receive-clock stamps (the emulator runs faster than real time) and no speed limit."""
    with (CONFIGS / "can-mcu-virtual.toml").open("rb") as fh:
        hal = tomllib.load(fh)["hal"]
    for feeder in ("mcu_emulator", "replay"):  # the tests bring their own
        hal["options"].pop(feeder, None)
    hal["options"]["channel"] = f"test-can-{next(_counter)}"
    hal["options"]["time_source"] = "receive"
    hal["options"].update(options)
    for ch in hal["channels"]:
        ch.pop("max_speed_mps", None)
    return hal


def wait_until(cond: Callable[[], bool], timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting for the CAN listener")
        time.sleep(0.0005)


class Rig:
    """Backend + emulator on one virtual channel."""

    def __init__(self, hal: dict[str, Any], *, faults: McuFaults | None = None, seed: int = 3):
        self.backend = CanBackend(parse_hal_config(hal))
        self.tx = can.Bus(interface="virtual", channel=hal["options"]["channel"])
        self.sent = 0
        self.emulator = McuEmulator(self._send, seed=seed, faults=faults)

    def _send(self, msg: can.Message) -> None:
        self.tx.send(msg)
        self.sent += 1

    def send(self, msg: can.Message) -> None:
        self._send(msg)

    def settle(self) -> None:
        wait_until(lambda: self.backend.stats()["frames_received"] >= self.sent)

    def step(self) -> Any:
        self.emulator.step()
        self.settle()
        return self.emulator.last_sample

    def close(self) -> None:
        self.backend.close()
        self.tx.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig(mcu_hal_table())
    r.backend.open()
    yield r
    r.close()


def expected_raw(sample: Any) -> dict[Role, int]:
    return {
        Role.LEFT_WHEEL: sample.counts_left & 0xFFFF,
        Role.RIGHT_WHEEL: sample.counts_right & 0xFFFF,
        Role.YAW_RATE: sample.gyro_code,
        Role.ACCEL_X: sample.accel_x_code,
        Role.ACCEL_Y: sample.accel_y_code,
    }


# -- DBC ------------------------------------------------------------------------------


def test_posd_mcu_dbc_layout_and_calibration_match_cantools() -> None:
    db = load_dbc("package:posd_mcu.dbc")
    assert {m.frame_id: m.length for m in db.messages} == {0x100: 8, 0x101: 8, 0x1F0: 4}
    for m in db.messages:
        assert m.cycle_time in (10, 100)
    raw = {
        "GYRO_CODE": 1023,
        "ACCEL_X_CODE": 0,
        "ACCEL_Y_CODE": 517,
        "SEQ": 255,
        "TIMESTAMP_US": (1 << 24) - 1,
    }
    data = db.encode_message("MCU_IMU", raw)
    assert db.decode_message("MCU_IMU", data, scaling=False) == raw
    toyota = load_dbc("../shared/data/comma2k19/toyota_2017.dbc")
    for address in ("WHEEL_SPEEDS.WHEEL_SPEED_RL", "KINEMATICS.YAW_RATE", "KINEMATICS.ACCEL_Y"):
        spec = signal_spec(toyota, address)
        signal = toyota.get_message_by_frame_id(spec.frame_id).get_signal_by_name(spec.signal)
        for code in (0, 1, 517, spec.raw_max):
            assert spec.calibration.to_physical(code) == signal.conversion.raw_to_scaled(code)


def test_bad_mapping_names_the_channel_and_the_dbc() -> None:
    hal = mcu_hal_table()
    hal["channels"][2]["address"] = "MCU_IMU.NO_SUCH"
    with pytest.raises(CanConfigError, match="NO_SUCH"):
        CanBackend(parse_hal_config(hal))
    hal = mcu_hal_table()
    hal["channels"][2]["bits"] = 12
    with pytest.raises(CanConfigError, match=r"hal.channels\[2\].*10 bits"):
        CanBackend(parse_hal_config(hal))
    hal = mcu_hal_table(dbc="no/such/file.dbc")
    with pytest.raises(CanConfigError, match="not found"):
        CanBackend(parse_hal_config(hal))
    hal = mcu_hal_table(interface="no-such-interface")
    with pytest.raises(ConfigError, match=r"hal\.options\.interface"):
        CanBackend(parse_hal_config(hal))


def test_registry_resolves_can() -> None:
    assert resolve_backend("can") is CanBackend


# -- contract-style behaviour ---------------------------------------------------------


def test_lifecycle() -> None:
    r = Rig(mcu_hal_table())
    with pytest.raises(BackendClosedError):
        r.backend.read_all()
    r.backend.open()
    r.backend.open()  # idempotent
    snap = r.backend.read_all()
    assert set(snap.samples) == {
        Role.LEFT_WHEEL,
        Role.RIGHT_WHEEL,
        Role.YAW_RATE,
        Role.ACCEL_X,
        Role.ACCEL_Y,
    }
    assert all(s.reason is Reason.STALE and "no value" in s.detail for s in snap)
    r.close()
    r.backend.close()
    with pytest.raises(BackendClosedError):
        r.backend.read_all()


def test_lockstep_raw_values_are_the_simulators(rig: Rig) -> None:
    cal = {role: rig.backend.channel(role) for role in Role if role is not Role.STEERING}
    for _ in range(60):
        sample = rig.step()
        snap = rig.backend.read_all()
        assert snap.all_valid, snap.faults
        for role, raw in expected_raw(sample).items():
            assert snap[role].raw == raw
        gyro = snap[Role.YAW_RATE]
        assert gyro.value == cal[Role.YAW_RATE].to_physical(gyro.raw)  # type: ignore[attr-defined]
    stats = rig.backend.stats()
    assert set(STAT_NAMES) <= set(stats)
    assert stats["frames_decoded"] == 120 and stats["heartbeats"] == 6
    bad = ("unknown_id", "wrong_dlc", "sequence_gaps", "decode_error", "bus_exceptions")
    assert all(stats[k] == 0 for k in bad)
    # the counters are cumulative: metres = count x metres_per_count
    left = rig.backend.read_all()[Role.LEFT_WHEEL]
    assert left.count is not None and left.value == pytest.approx(
        left.count * rig.backend.channel(Role.LEFT_WHEEL).metres_per_count  # type: ignore[attr-defined]
    )


def test_counter_roll_over_is_unwrapped() -> None:
    class Wrapping:
        index = -1
        t_ns = 0

        def sample(self) -> Any:
            self.index += 1
            self.t_ns = self.index * 10_000_000
            self.counts_left = 65_000 + 300 * self.index  # wraps the 16-bit field
            self.counts_right = (5 - 7 * self.index) % (1 << 16)  # counts down through 0
            self.gyro_code = self.accel_x_code = self.accel_y_code = 512
            return self

    r = Rig(mcu_hal_table())
    r.emulator.source = Wrapping()
    r.backend.open()
    try:
        for _ in range(20):
            r.step()
            snap = r.backend.read_all()
        assert snap.all_valid
        assert snap[Role.LEFT_WHEEL].count == 300 * 19
        assert snap[Role.RIGHT_WHEEL].count == -7 * 19
    finally:
        r.close()


def test_tick_alignment_and_stale(rig: Rig) -> None:
    rig.step()
    t_first = time.monotonic_ns()
    snap = rig.backend.read_all(t_first)
    assert snap.all_valid
    # a tick before the frame arrived does not consume it: held value from nothing
    rig.step()
    early = rig.backend.read_all(t_first - 1)
    assert all(s.t_ns <= t_first for s in early)
    # no more frames: after the 50 ms stale timeout every rate signal and counter is stale
    later = rig.backend.read_all(time.monotonic_ns() + 60_000_000)
    assert {s.reason for s in later} == {Reason.STALE}
    assert all("old" in s.detail for s in later)
    # held values keep their raw value and age
    assert later[Role.YAW_RATE].raw == rig.emulator.last_sample.gyro_code


def test_event_loop_dispatch() -> None:
    async def main() -> None:
        r = Rig(mcu_hal_table())
        r.backend.open()  # inside a running loop: the Notifier dispatches into it
        assert r.backend.dispatch_mode == "event-loop"
        try:
            for _ in range(20):
                r.emulator.step()
                deadline = time.monotonic() + 3
                while r.backend.stats()["frames_received"] < r.sent:
                    assert time.monotonic() < deadline
                    await asyncio.sleep(0.0005)
                snap = r.backend.read_all()
                assert snap.all_valid
                assert snap[Role.YAW_RATE].raw == r.emulator.last_sample.gyro_code
        finally:
            r.close()

    asyncio.run(main())
    r = Rig(mcu_hal_table())
    r.backend.open()
    assert r.backend.dispatch_mode == "thread"
    r.close()


# -- faults ---------------------------------------------------------------------------


def test_sequence_gap_marks_the_affected_samples(rig: Rig) -> None:
    for _ in range(5):
        rig.step()
        assert rig.backend.read_all().all_valid
    sink = rig.emulator._send
    rig.emulator._send = lambda m: None if m.arbitration_id == IMU_ID else sink(m)
    rig.step()  # cycle 5: its IMU frame is lost
    rig.emulator._send = sink
    assert rig.backend.read_all().all_valid  # encoders fresh, IMU held (not yet stale)
    rig.step()
    snap = rig.backend.read_all()
    for role in (Role.YAW_RATE, Role.ACCEL_X, Role.ACCEL_Y):
        assert snap[role].reason is Reason.SEQUENCE_GAP
        assert "1 frame(s) lost" in snap[role].detail
    assert snap[Role.LEFT_WHEEL].valid and snap[Role.RIGHT_WHEEL].valid
    rig.step()
    assert rig.backend.read_all().all_valid  # reported once, then clean
    stats = rig.backend.stats()
    assert stats["sequence_gaps"] == 1 and stats["frames_lost"] == 1


def test_bad_frames_are_counted_and_never_fatal(rig: Rig) -> None:
    rig.step()
    rig.send(can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False))
    rig.send(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True))
    rig.send(can.Message(arbitration_id=IMU_ID, data=bytes(5), is_extended_id=False))
    rig.send(
        can.Message(
            arbitration_id=IMU_ID, data=bytes(8), dlc=8, is_extended_id=False, is_remote_frame=True
        )
    )
    rig.send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes(8)))
    rig.settle()
    stats = rig.backend.stats()
    assert stats["unknown_id"] == 2
    assert stats["wrong_dlc"] == 1
    assert stats["remote_frame"] == 1
    assert stats["error_frames"] == 1 and stats["bus_off"] == 0
    assert rig.backend.last_fault
    rig.step()
    snap = rig.backend.read_all()
    assert snap.all_valid
    assert snap[Role.YAW_RATE].raw == rig.emulator.last_sample.gyro_code


def test_emulator_fault_injection_is_fully_accounted() -> None:
    faults = McuFaults(
        loss_probability=0.1,
        garbage_burst_probability=0.05,
        wrong_length_probability=0.05,
        unknown_id_probability=0.05,
        error_frame_probability=0.02,
        silent_periods_s=((0.5, 0.8),),
    )
    r = Rig(mcu_hal_table(), faults=faults, seed=11)
    r.backend.open()
    try:
        for _ in range(150):
            r.step()
            r.backend.read_all()
        s = r.backend.stats()
        e = r.emulator.stats
        assert s["frames_received"] == e.frames_sent
        accounted = (
            s["frames_decoded"]
            + s["heartbeats"]
            + s["unknown_id"]
            + s["unmapped"]
            + s["wrong_dlc"]
            + s["decode_error"]
            + s["remote_frame"]
            + s["error_frames"]
        )
        assert accounted == s["frames_received"]
        assert e.silent_cycles == 30 and e.frames_lost > 0 and s["sequence_gaps"] > 0
        assert s["wrong_dlc"] >= e.wrong_length_sent  # garbage may add more
        assert s["error_frames"] == e.error_frames_sent
        # after the faults the backend still delivers the simulator's values
        sink = r.emulator
        sink.faults = McuFaults()
        r.step()
        r.step()
        snap = r.backend.read_all()
        assert snap.all_valid
        assert snap[Role.ACCEL_Y].raw == sink.last_sample.accel_y_code
    finally:
        r.close()


frames_strategy = st.lists(
    st.builds(
        lambda ext, ident, data, dlc_extra: (ext, ident, data, dlc_extra),
        st.booleans(),
        st.integers(min_value=0, max_value=0x1FFFFFFF),
        st.binary(min_size=0, max_size=8),
        st.booleans(),
    ),
    max_size=30,
)


@pytest.fixture(scope="module")
def fuzz_rig() -> Iterator[Rig]:
    r = Rig(mcu_hal_table())
    r.backend.open()
    yield r
    r.close()


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(frames=frames_strategy)
def test_hypothesis_random_frames(
    fuzz_rig: Rig, frames: list[tuple[bool, int, bytes, bool]]
) -> None:
    r = fuzz_rig
    before = r.backend.stats()
    sent_before = r.sent
    for ext, ident, data, dlc_extra in frames:
        ident = ident if ext else ident & 0x7FF
        dlc = min(8, len(data) + 1) if dlc_extra else len(data)
        r.send(
            can.Message(arbitration_id=ident, is_extended_id=ext, data=data, dlc=dlc, check=False)
        )
    r.step()
    after = r.backend.stats()
    delta = {k: after[k] - before[k] for k in after}
    assert delta["frames_received"] == r.sent - sent_before >= len(frames) + 2
    accounted = sum(
        delta[k]
        for k in (
            "frames_decoded",
            "heartbeats",
            "unknown_id",
            "unmapped",
            "wrong_dlc",
            "decode_error",
            "remote_frame",
            "error_frames",
        )
    )
    assert accounted == delta["frames_received"]
    assert delta["listener_errors"] == 0 and delta["bus_exceptions"] == 0
    # still working: the next clean cycle reads the simulator's values (a random frame
    # that happened to hit 0x100/0x101 is decoded as data; the next cycle overrides it)
    sample = r.step()
    snap = r.backend.read_all()
    assert snap[Role.YAW_RATE].raw == sample.gyro_code
    assert snap[Role.LEFT_WHEEL].raw == sample.counts_left & 0xFFFF


def test_bus_off_error_frame_reconnects(rig: Rig) -> None:
    rig.step()
    rig.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
    wait_until(lambda: rig.backend.stats()["reconnects"] >= 1)
    assert rig.backend.stats()["bus_off"] == 1
    wait_until(lambda: rig.backend.bus_connected)
    rig.sent = rig.backend.stats()["frames_received"]
    sample = rig.step()
    assert rig.backend.read_all()[Role.ACCEL_X].raw == sample.accel_x_code


def test_bus_exception_reconnects_with_backoff(rig: Rig) -> None:
    rig.step()
    inner = rig.backend.bus
    assert inner is not None
    inner.shutdown()  # the driver dies under the reader: recv raises CanOperationError
    wait_until(lambda: rig.backend.stats()["reconnects"] >= 1)
    stats = rig.backend.stats()
    assert stats["bus_exceptions"] >= 1 and stats["listener_errors"] == 0
    wait_until(lambda: rig.backend.bus_connected and rig.backend.bus is not inner)
    rig.sent = rig.backend.stats()["frames_received"]
    sample = rig.step()
    snap = rig.backend.read_all()
    assert snap[Role.YAW_RATE].raw == sample.gyro_code


def test_silent_bus_reconnect_option() -> None:
    r = Rig(mcu_hal_table(reconnect_after_silence_s=0.1))
    r.backend.open()
    try:
        wait_until(lambda: r.backend.stats()["reconnects"] >= 1, timeout=3)
        assert "no frame" in r.backend.last_fault
    finally:
        r.close()


def test_drain_frames_is_bounded_and_counts_overflow() -> None:
    r = Rig(mcu_hal_table(frame_buffer=10))
    r.backend.open()
    try:
        for _ in range(12):
            r.step()  # 2 frames a cycle, + 2 heartbeats
        frames = r.backend.drain_frames()
        assert len(frames) == 10
        assert r.backend.stats()["frames_dropped"] == 26 - 10
        assert all(isinstance(f, can.Message) for f in frames)
        assert frames[-1].arbitration_id == IMU_ID
        assert r.backend.drain_frames() == []
    finally:
        r.close()


def test_mcu_clock_wraps_and_maps_onto_the_receive_clock() -> None:
    """Real-time emulator whose 24-bit microsecond clock wraps 0.1 s into the run: the
    sample stamps stay 10 ms apart (to within the host's jitter floor) across the wrap."""
    hal = mcu_hal_table(time_source="mcu")
    r = Rig(hal)
    r.emulator._clock_start_us = (1 << 24) - 100_000
    r.backend.open()
    try:
        r.emulator.start(realtime=True, duration_s=0.3)
        stamps: list[int] = []
        deadline = time.monotonic() + 3
        while len(stamps) < 25 and time.monotonic() < deadline:
            time.sleep(0.004)
            s = r.backend.read_all()[Role.YAW_RATE]
            if s.raw is not None and (not stamps or s.t_ns != stamps[-1]):
                stamps.append(s.t_ns)
        r.emulator.stop()
        assert len(stamps) >= 10
        steps = [b - a for a, b in itertools.pairwise(stamps)]
        for step in steps:
            cycles = round(step / 10_000_000)
            assert cycles >= 1
            # on the MCU's 10 ms grid (to within half a period: a loaded host's receive
            # jitter reaches the mapping; a wrap mistaken for time would be 16.7 s off)
            assert abs(step - cycles * 10_000_000) < 5_000_000
        assert r.backend.stats()["mcu_clock_rebase"] == 0
        assert stamps[-1] <= time.monotonic_ns()
    finally:
        r.close()


def test_updates_keep_raw_and_dbc_value() -> None:
    r = Rig(mcu_hal_table(update_buffer=100))
    r.backend.open()
    try:
        sample = r.step()
        updates = {u.role: u for u in r.backend.drain_updates()}
        assert updates["yaw_rate"].raw == sample.gyro_code
        assert updates["yaw_rate"].dbc_value == float(sample.gyro_code)
        gyro = r.backend.channel(Role.YAW_RATE)
        assert math.isclose(updates["yaw_rate"].value, gyro.to_physical(sample.gyro_code))  # type: ignore[attr-defined]
    finally:
        r.close()


def test_dbc_of_the_emulator_is_the_shipped_one() -> None:
    db = cantools.database.load_file(str(POSD_MCU_DBC))
    assert db.get_message_by_frame_id(ENCODERS_ID).name == "MCU_ENCODERS"


def test_duplicate_frames_are_dropped_and_counted(rig: Rig) -> None:
    rig.emulator.sent_log = []
    rig.step()
    rig.backend.read_all()
    for frame in list(rig.emulator.sent_log):
        rig.send(frame)  # the same cycle again (a retransmission, a looped-back bus)
    rig.settle()
    stats = rig.backend.stats()
    assert stats["duplicate_seq"] == 2 and stats["sequence_gaps"] == 0
    sample = rig.step()
    snap = rig.backend.read_all()
    assert snap.all_valid and snap[Role.YAW_RATE].raw == sample.gyro_code


def test_interface_time_source_maps_driver_stamps_to_monotonic() -> None:
    r = Rig(mcu_hal_table(time_source="interface"))
    r.backend.open()
    try:
        before = time.monotonic_ns()
        r.step()
        after = time.monotonic_ns()
        snap = r.backend.read_all()
        assert snap.all_valid
        # virtual stamps frames with time.time() at send; mapped once at open
        assert before - 5_000_000 <= snap[Role.YAW_RATE].t_ns <= after + 5_000_000
    finally:
        r.close()


def test_malformed_dbc_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ zz X: 8 N\n SG_ A : 0|8@1+ (1,0) [0|1] "" N\n')
    with pytest.raises(CanConfigError, match=r"bad\.dbc: cannot parse.*line 2"):
        CanBackend(parse_hal_config(mcu_hal_table(dbc=str(bad))))


def test_command_line_tools(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    emu = subprocess.run(
        [
            sys.executable,
            "-m",
            "hal.can.mcu_emulator",
            "--interface",
            "virtual",
            "--channel",
            "cli-test",
            "--duration",
            "0.2",
            "--fast",
            "--loss",
            "0.1",
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert emu.returncode == 0, emu.stderr
    assert "cycles=20" in emu.stdout and "frames_lost=" in emu.stdout
    log = root.parent / "shared" / "data" / "comma2k19" / "can.log"
    if log.is_file():
        rep = subprocess.run(
            [
                sys.executable,
                "-m",
                "hal.can.replay",
                str(log),
                "--map",
                "can0=cli-replay",
                "--speed",
                "0",
                "--duration",
                "0.5",
            ],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert rep.returncode == 0, rep.stderr
        assert "frames_sent=" in rep.stdout and "frames_sent=0" not in rep.stdout


def test_mcu_fault_state_in_the_heartbeat_invalidates_samples() -> None:
    faults = McuFaults(fault_state_periods_s=((0.2, 0.4),))
    r = Rig(mcu_hal_table(), faults=faults)
    r.backend.open()
    try:
        reasons = []
        for _ in range(60):
            r.step()
            snap = r.backend.read_all()
            reasons.append(snap[Role.YAW_RATE].reason)
            if snap[Role.YAW_RATE].reason is Reason.DEVICE_ERROR:
                assert "MCU_STATUS reports STATE FAULT" in snap[Role.YAW_RATE].detail
                assert "FAULT_FLAGS=1" in snap[Role.YAW_RATE].detail
                assert not snap[Role.LEFT_WHEEL].valid
        # heartbeats every 10 cycles: FAULT reported at 0.2 s and 0.3 s, RUN again at 0.4 s
        assert reasons[:20] == [Reason.OK] * 20
        assert reasons[20:40] == [Reason.DEVICE_ERROR] * 20
        assert reasons[40:] == [Reason.OK] * 20
    finally:
        r.close()


def test_heartbeat_timeout_option() -> None:
    r = Rig(mcu_hal_table(heartbeat_timeout_s=0.05))
    r.backend.open()
    try:
        r.step()  # cycle 0 carries a heartbeat
        assert r.backend.read_all().all_valid
        time.sleep(0.08)
        r.step()  # cycle 1: data, no heartbeat
        snap = r.backend.read_all()
        assert {s.reason for s in snap} == {Reason.DEVICE_ERROR}
        assert "no MCU_STATUS heartbeat" in snap[Role.ACCEL_X].detail
    finally:
        r.close()


def test_other_nodes_frames_are_traffic_only_on_a_shared_bus() -> None:
    """On a bus of posd's own an unknown ID is a fault; on a vehicle's shared bus it and
    an unconfigured DBC message are normal traffic (counted, not bus faults)."""
    own = CanBackend(parse_hal_config(mcu_hal_table()))
    shared = CanBackend(parse_hal_config(mcu_hal_table(shared_bus=True)))
    assert {"unknown_id", "unmapped", "wrong_dlc"} <= set(own.fault_counters)
    assert set(own.fault_counters) - set(shared.fault_counters) == {"unknown_id", "unmapped"}
    assert "wrong_dlc" in shared.fault_counters


def test_spoofed_frame_times_stay_near_their_receive_time() -> None:
    """time_source = "mcu" with random payloads on the encoder ID between genuine cycles
    (genuine TIMESTAMP_US follows the host clock): every stamp stays within
    frame_time_window_s of its receive time (before: seconds off, up to 12.7 s), the
    implausible ones are counted as time faults (a bus fault counter), and the genuine
    frames keep their own MCU times mapped onto the receive clock."""
    window_s = 0.1
    hal = mcu_hal_table(time_source="mcu", update_buffer=10_000, frame_time_window_s=window_s)
    r = Rig(hal)
    db = load_dbc("package:posd_mcu.dbc")
    enc = db.get_message_by_frame_id(ENCODERS_ID)
    imu = db.get_message_by_frame_id(IMU_ID)
    rng = random.Random(7)
    window_ns = round(window_s * 1e9)
    spoofed = 0
    r.backend.open()
    try:
        bounds: list[tuple[int, int, int]] = []  # (first frame index, sent after, received by)
        for cycle in range(120):
            before = time.monotonic_ns()
            ts = (before // 1000) % (1 << 24)
            seq = cycle % 256
            first = r.backend.stats()["frames_received"] + 1
            r.send(
                can.Message(
                    arbitration_id=ENCODERS_ID,
                    is_extended_id=False,
                    data=enc.encode(
                        {"ENC_LEFT": cycle, "ENC_RIGHT": cycle, "SEQ": seq, "TIMESTAMP_US": ts}
                    ),
                )
            )
            # a garbled / spoofed encoder frame, before the IMU's
            if cycle >= 20 and cycle % 3 == 0:
                r.send(
                    can.Message(
                        arbitration_id=ENCODERS_ID,
                        is_extended_id=False,
                        data=bytes(rng.randrange(256) for _ in range(8)),
                    )
                )
                spoofed += 1
            r.send(
                can.Message(
                    arbitration_id=IMU_ID,
                    is_extended_id=False,
                    data=imu.encode(
                        {
                            "GYRO_CODE": 512,
                            "ACCEL_X_CODE": 512,
                            "ACCEL_Y_CODE": 512,
                            "SEQ": seq,
                            "TIMESTAMP_US": ts,
                        }
                    ),
                )
            )
            r.settle()
            bounds.append((first, before, time.monotonic_ns()))
            r.backend.read_all()
            time.sleep(0.002)
        updates = r.backend.drain_updates()
        assert updates
        sent_after = {}
        for first, before, after in bounds:
            for index in range(first, first + 3):  # ENC, (spoof,) IMU
                sent_after[index] = (before, after)
        for update in updates:
            before, after = sent_after[update.frame_index]
            assert before - window_ns <= update.t_ns <= after + window_ns, (
                update,
                (update.t_ns - before) / 1e9,
            )
        stats = r.backend.stats()
        assert "time_faults" in r.backend.fault_counters
        # a genuine frame is a time fault too when this test was held longer than the
        # window between stamping it and its receipt (a loaded machine): allowed for
        held = sum(1 for _first, before, after in bounds if after - before > window_ns)
        assert 0 < stats["time_faults"] <= spoofed + 2 * held, (stats["time_faults"], held)
        genuine = [u for u in updates if u.role == "yaw_rate"]
        assert len(genuine) == 120
        # the genuine frames' stamps are their MCU times on the receive clock: 1 us
        # resolution, each before its cycle's settle and within the window of its send
        for update in genuine[-10:]:
            before, after = sent_after[update.frame_index]
            assert update.t_ns <= after
    finally:
        r.close()
