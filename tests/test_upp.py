"""The upp backend, its register I/O and the card emulator: bad input and faults.

Every fault yields a named error or an invalid sample with its reason, and the backend
keeps working."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from hal.config import HalConfig, load_hal_config
from hal.errors import (
    AlignmentError,
    ConfigError,
    DeviceError,
    DeviceIdentityError,
    DeviceLostError,
    HalError,
    WindowTooSmallError,
)
from hal.registry import create_backend, open_backend
from hal.types import Reason, Role
from hal.upp import emulator as emulator_module
from hal.upp.emulator import EmulatorError, EmulatorProcess, emulator_file_size
from hal.upp.registerio import MmapRegisterIO, PortRegisterIO, RegisterIO
from hal.upp.regmap import UppRegisterMap
from hal.virtual.params import SimulatorParams

DATA = Path(__file__).parent / "data"
SCENARIOS = DATA / "hal-test-scenarios.toml"


def shm_path() -> Path:
    return Path("/dev/shm") / f"posd-upp-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def upp_config(path: Path, **options: Any) -> HalConfig:
    base = load_hal_config(DATA / "hal-upp-emulator.toml")
    data = base.model_dump(mode="json")
    data["options"] = {**base.options, "path": str(path), **options}
    return HalConfig.model_validate(data)


@pytest.fixture
def register_file() -> Iterator[Path]:
    path = shm_path()
    path.write_bytes(bytes(0x40))
    yield path
    path.unlink()


def emulator(*args: str, **kw: Any) -> EmulatorProcess:
    return EmulatorProcess(
        shm_path(),
        mode="stepped",
        scenario="hal_contract_drive",
        scenarios_file=SCENARIOS,
        extra_args=args,
        **kw,
    )


# -- register I/O ------------------------------------------------------------------------


def roundtrip(io: RegisterIO) -> None:
    io.write8(0x00, 0xAB)
    io.write16(0x02, 0xBEEF)
    io.write32(0x04, 0xDEADBEEF)
    assert io.read8(0x00) == 0xAB
    assert io.read16(0x02) == 0xBEEF
    assert io.read32(0x04) == 0xDEADBEEF
    assert [io.read8(0x04 + i) for i in range(4)] == [0xEF, 0xBE, 0xAD, 0xDE]  # little-endian
    assert io.read16(0x04) == 0xBEEF and io.read16(0x06) == 0xDEAD


def test_mmap_register_io_roundtrip_and_errors(register_file: Path) -> None:
    io = MmapRegisterIO(register_file)
    roundtrip(io)
    assert io.size == 0x40
    with pytest.raises(AlignmentError, match="16-bit access at 0x3 is not 2-byte aligned"):
        io.read16(0x03)
    with pytest.raises(AlignmentError, match="32-bit access at 0x6"):
        io.write32(0x06, 1)
    with pytest.raises(DeviceError, match="outside the 0x40-byte window"):
        io.read8(0x40)
    with pytest.raises(DeviceError, match="outside"):
        io.read32(0x3E)
    with pytest.raises(DeviceError, match="outside"):
        io.read8(-1)
    with pytest.raises(ValueError, match="does not fit 16 bits"):
        io.write16(0x00, 0x1_0000)
    with pytest.raises(ValueError, match="does not fit 8 bits"):
        io.write8(0x00, 256)
    assert isinstance(io, RegisterIO)
    io.close()
    io.close()


def test_mmap_accesses_are_single_element_views(register_file: Path) -> None:
    """The accessors index cast memoryviews (one aligned load/store of the width); no
    slice of the map is taken per access."""
    io = MmapRegisterIO(register_file)
    assert io._u16.format == "H" and io._u16.itemsize == 2
    assert io._u32.format == "I" and io._u32.itemsize == 4
    io.close()


def test_mmap_window_too_small(register_file: Path) -> None:
    with pytest.raises(WindowTooSmallError, match="smaller than the 256 bytes"):
        MmapRegisterIO(register_file, min_size=256)
    with pytest.raises(WindowTooSmallError, match="file holds 64 bytes"):
        MmapRegisterIO(register_file, size=128)
    with pytest.raises(AlignmentError, match="not a multiple of the page size"):
        MmapRegisterIO(register_file, offset=8)
    with pytest.raises(DeviceError, match="cannot open register window"):
        MmapRegisterIO(register_file.with_name(register_file.name + "-missing"))
    with pytest.raises(DeviceError, match="not a regular file"):
        MmapRegisterIO("/dev/null")


def test_port_register_io_error_paths(tmp_path: Path, register_file: Path) -> None:
    with pytest.raises(DeviceError, match="cannot open for port I/O"):
        PortRegisterIO(0x300, 0x20, path=tmp_path / "no-port")
    if not Path("/dev/port").exists():
        with pytest.raises(DeviceError, match="/dev/port"):
            PortRegisterIO(0x300, 0x20)
    with pytest.raises(DeviceError, match=r"outside 0\.\.0xffff"):
        PortRegisterIO(0x1_0000, 0x20, path=register_file)
    with pytest.raises(WindowTooSmallError, match="smaller than the 32"):
        PortRegisterIO(0x300, 0x10, path=register_file, min_size=0x20)
    # the pread/pwrite path, over a file standing in for /dev/port (base 0x10)
    io = PortRegisterIO(0x10, 0x20, path=register_file)
    roundtrip(io)
    assert register_file.read_bytes()[0x10] == 0xAB
    with pytest.raises(AlignmentError):
        io.read32(0x02)
    with pytest.raises(DeviceError, match="outside the 0x20-byte window"):
        io.write8(0x20, 0)
    io.close()
    io.close()
    # a read past the end of the file is a short read, named
    short = PortRegisterIO(0x3E, 0x10, path=register_file)
    with pytest.raises(DeviceError, match="returned 0 of 4 bytes"):
        short.read32(0x04)
    short.close()


# -- register map ------------------------------------------------------------------------


def test_default_register_map_layout() -> None:
    regmap = UppRegisterMap()
    regs = regmap.registers()
    assert regs["ID"] == (0x00, 2) and regs["CNT_CSR"] == (0x04, 1)
    assert regs["CNT3_B2"] == (0x1E, 1)
    assert regmap.window_size == 0x1F
    assert UppRegisterMap(counter_bits=16).window_size == 0x1E


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"adc_csr_offset": 0x04}, "ADC_CSR at 0x4 overlaps CNT_CSR"),
        ({"counter_stride": 2}, "counter_stride=2 is smaller than a 24-bit counter"),
        ({"id_offset": 0x01}, "id_offset=0x1 is not 16-bit aligned"),
        ({"expected_id": 0x1_0000}, "does not fit 16 bits"),
        ({"counter_bits": 20}, "Input should be 16 or 24"),
    ],
)
def test_register_map_rejections(fields: dict[str, Any], message: str, tmp_path: Path) -> None:
    config = upp_config(tmp_path / "x", regmap=fields)
    with pytest.raises(ConfigError, match=r"hal\.options\.regmap") as info:
        create_backend(config)
    assert message in str(info.value)


@pytest.mark.parametrize(
    ("channel", "change", "message"),
    [
        (0, {"bits": 16}, "hal.channels[0] (enc_rear_left).bits = 16: the card's counters are 24"),
        (1, {"address": 4}, "counter must be 0..3"),
        (1, {"address": 0}, "counter 0 is already 'enc_rear_left'"),
        (2, {"address": 8}, "A/D input must be 0..7"),
        (3, {"address": 0}, "A/D input 0 is already 'gyro_z'"),
        (2, {"bits": 12}, "unsigned 10-bit"),
        (2, {"address": "gyro"}, "needs an integer"),
    ],
)
def test_channel_config_against_the_card(
    channel: int, change: dict[str, Any], message: str, tmp_path: Path
) -> None:
    data = upp_config(tmp_path / "x").model_dump(mode="json")
    data["channels"][channel].update(change)
    with pytest.raises(ConfigError) as info:
        create_backend(HalConfig.model_validate(data))
    assert message in str(info.value)


def test_the_test_config_states_the_simulator_nominal_calibration(tmp_path: Path) -> None:
    """The upp test config is the virtual robot's config file: keep its numbers equal to
    the simulator's nominal calibrations."""
    params = SimulatorParams()
    config = upp_config(tmp_path / "x")
    expected = {
        Role.LEFT_WHEEL: params.nominal_counter_calibration(),
        Role.RIGHT_WHEEL: params.nominal_counter_calibration(),
        Role.YAW_RATE: params.nominal_gyro_calibration(),
        Role.ACCEL_X: params.nominal_accel_x_calibration(),
        Role.ACCEL_Y: params.nominal_accel_y_calibration(),
    }
    for ch in config.channels:
        assert ch.calibration is not None
        cal = (
            ch.calibration.to_calibration()  # type: ignore[call-arg]
            if ch.kind == "counter"
            else ch.calibration.to_calibration(ch.bits)  # type: ignore[call-arg]
        )
        for field, value in expected[ch.role].model_dump().items():
            got = getattr(cal, field)
            assert (
                got == pytest.approx(value, rel=1e-9) if isinstance(value, float) else got == value
            )


# -- the backend on the emulator ---------------------------------------------------------


def test_open_fails_cleanly_on_a_window_too_small(register_file: Path) -> None:
    backend = create_backend(upp_config(register_file, window_size=0x10))
    with pytest.raises(WindowTooSmallError, match="smaller than the 31 bytes"):
        backend.open()
    small = register_file.with_name(register_file.name + "-small")
    small.write_bytes(bytes(0x10))
    try:
        with pytest.raises(WindowTooSmallError):
            open_backend(upp_config(small))
    finally:
        small.unlink()


def test_open_checks_the_card_id(register_file: Path) -> None:
    with pytest.raises(DeviceIdentityError, match="ID register reads 0x0, expected 0x5059"):
        open_backend(upp_config(register_file))
    with emulator("--card-id", "0x1234") as emu:
        with pytest.raises(DeviceIdentityError, match="reads 0x1234"):
            open_backend(upp_config(emu.path))
        # with the check off the same card opens
        backend = open_backend(upp_config(emu.path, check_id=False))
        emu.step()
        assert backend.read_all().all_valid
        backend.close()


def test_open_on_a_missing_device_is_a_device_error(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="cannot open register window"):
        open_backend(upp_config(tmp_path / "uio9"))
    with pytest.raises(DeviceError, match="port I/O"):
        open_backend(upp_config(tmp_path / "port", io="port"))


def test_never_eoc_times_out_every_conversion_and_the_backend_keeps_working() -> None:
    with emulator("--never-eoc") as emu:
        backend = open_backend(upp_config(emu.path))
        for _ in range(5):
            emu.step()
            start = time.perf_counter()
            snap = backend.read_all()
            elapsed = time.perf_counter() - start
            for role in (Role.YAW_RATE, Role.ACCEL_X, Role.ACCEL_Y):
                sample = snap[role]
                assert sample.reason is Reason.TIMEOUT and sample.raw is None
                assert "A/D conversion of input" in sample.detail
                assert "did not complete within 50.00 ms" in sample.detail
            assert snap[Role.LEFT_WHEEL].valid and snap[Role.RIGHT_WHEEL].valid
            assert elapsed < 1.0  # three bounded timeouts, not a hang
        backend.close()


def test_counter_glitch_one_sample_then_counting_continues() -> None:
    with emulator("--counter-glitch", "10:0:100000") as emu:
        backend = open_backend(upp_config(emu.path))
        counts = []
        reasons = []
        for _ in range(20):
            emu.step()
            sample = backend.read_all()[Role.LEFT_WHEEL]
            counts.append(sample.count)
            reasons.append(sample.reason)
        bad = [i for i, r in enumerate(reasons) if r is not Reason.OK]
        assert len(bad) == 1 and reasons[bad[0]] is Reason.COUNTER_JUMP
        i = bad[0]
        assert counts[i] == counts[i - 1]  # held
        assert counts[i + 1] >= counts[i - 1]  # and continues: the glitch is not counted
        assert counts[-1] - counts[0] < 2000
        backend.close()


def test_vanished_card_raises_device_lost() -> None:
    with emulator("--vanish-at", "5") as emu:
        # a latch timeout a loaded machine's emulator process can meet (2 ms missed it
        # under stress-ng --cpu 2); the vanished card is told by its ID register
        backend = open_backend(upp_config(emu.path, latch_timeout_s=0.25))
        emu.step()
        assert backend.read_all().all_valid
        emu.step(5)
        with pytest.raises(DeviceLostError, match=r"card gone .* ID register reads 0xffff"):
            backend.read_all()
        assert isinstance(DeviceLostError("x"), HalError)
        backend.close()


def test_clear_counters_on_open() -> None:
    with emulator() as emu:
        emu.step(60)
        moved = open_backend(upp_config(emu.path))
        first = moved.read_all()[Role.LEFT_WHEEL].raw
        moved.close()
        assert first is not None and first > 0
        cleared = open_backend(upp_config(emu.path, clear_counters_on_open=True))
        raw = cleared.read_all()[Role.LEFT_WHEEL].raw
        assert raw is not None and raw < first
        cleared.close()


def test_wall_clock_mode_advances_with_real_time() -> None:
    with EmulatorProcess(
        shm_path(), mode="wall", scenario="hal_contract_drive", scenarios_file=SCENARIOS
    ) as emu:
        backend = open_backend(upp_config(emu.path))
        start_taken = emu.samples_taken
        started = time.monotonic()
        first = backend.read_all()
        for _ in range(25):  # ~0.5 s, read every 20 ms
            time.sleep(0.02)
            last = backend.read_all()
        taken = emu.samples_taken - start_taken
        elapsed = time.monotonic() - started
        # a sample per 10 ms of real time: never ahead of the clock (+2 for the grid's
        # phase at both ends); behind it only if the machine starves the emulator, so the
        # lower bound is loose (how far behind is timing, not behaviour)
        assert 0 < taken <= elapsed / 0.01 + 2, (taken, elapsed)
        assert last[Role.LEFT_WHEEL].count > first[Role.LEFT_WHEEL].count  # type: ignore[operator]
        assert last.all_valid
        with pytest.raises(HalError, match="step\\(\\) needs mode='stepped'"):
            emu.step()
        backend.close()


def test_emulator_cli_rejects_bad_arguments(tmp_path: Path) -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "hal.upp.emulator",
            "--shm",
            str(tmp_path / "x"),
            "--counter-glitch",
            "ten:0",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "--counter-glitch 'ten:0': expected SAMPLE:COUNTER:DELTA[:persist]" in result.stderr


def test_emulator_file_layout() -> None:
    assert emulator_file_size(UppRegisterMap()) == 0x200
    assert emulator_file_size(UppRegisterMap(counter_base_offset=0x100)) == 0x300


class AbsentCardIO:
    """What a PCI window of a removed card does: every read returns all ones, every write
    is dropped (a fake of the register window, the one part CI cannot have)."""

    size = 0x40

    def read8(self, offset: int) -> int:
        return 0xFF

    def read16(self, offset: int) -> int:
        return 0xFFFF

    def read32(self, offset: int) -> int:
        return 0xFFFF_FFFF

    def write8(self, offset: int, value: int) -> None:
        pass

    def write16(self, offset: int, value: int) -> None:
        pass

    def write32(self, offset: int, value: int) -> None:
        pass

    def close(self) -> None:
        pass


def test_absent_card_is_detected_without_waiting_for_a_timeout() -> None:
    from hal.upp.backend import _Card

    io = AbsentCardIO()
    assert isinstance(io, RegisterIO)
    card = _Card(io, UppRegisterMap(), "upp@absent")
    for action in (lambda: card.latch_counters(1.0), lambda: card.convert(0, 1.0)):
        start = time.perf_counter()
        with pytest.raises(DeviceLostError, match="card gone"):
            action()
        assert time.perf_counter() - start < 0.5  # not the 1 s timeout


# -- the emulator's register file: private, never written through a planted name ---------


def _victim(tmp_path: Path) -> Path:
    victim = tmp_path / "victim"
    victim.write_bytes(b"a root-owned file the emulator must never touch\n")
    return victim


def test_emulator_register_file_is_private_and_removed_at_stop() -> None:
    """The register file is made exclusively (mode 0600) in a fresh directory only this
    user can enter (mode 0700); the name asked for is a link to it; stop removes all."""
    name = shm_path()
    with EmulatorProcess(
        name, mode="stepped", scenario="hal_contract_drive", scenarios_file=SCENARIOS
    ) as emu:
        real = emu.register_file
        assert real is not None
        file_st = os.lstat(real)
        assert stat.S_ISREG(file_st.st_mode)
        assert stat.S_IMODE(file_st.st_mode) == 0o600
        assert file_st.st_uid == os.geteuid()
        dir_st = os.lstat(real.parent)
        assert stat.S_ISDIR(dir_st.st_mode) and stat.S_IMODE(dir_st.st_mode) == 0o700
        assert dir_st.st_uid == os.geteuid()
        assert real.parent.parent == name.parent  # a fresh directory beside the name
        assert os.path.samefile(emu.path, real)
        backend = open_backend(upp_config(emu.path))
        emu.step(3)
        assert backend.read_all().all_valid
        backend.close()
    assert not os.path.lexists(real) and not os.path.lexists(real.parent)
    assert not os.path.lexists(name)


def test_emulator_without_a_name_uses_only_its_private_file() -> None:
    with EmulatorProcess(
        None, mode="stepped", scenario="hal_contract_drive", scenarios_file=SCENARIOS
    ) as emu:
        assert emu.register_file is not None and emu.path == emu.register_file
        assert stat.S_IMODE(os.lstat(emu.register_file.parent).st_mode) == 0o700
        backend = open_backend(upp_config(emu.path))
        emu.step()
        assert backend.read_all().all_valid
        backend.close()
        private = emu.register_file.parent
    assert not os.path.lexists(private)


def test_emulator_cli_refuses_a_planted_symlink_and_leaves_its_target(tmp_path: Path) -> None:
    """``--shm`` is created with O_CREAT | O_EXCL | O_NOFOLLOW: a symlink planted at the
    predictable name is refused in one line, and the file it points at is untouched."""
    victim = _victim(tmp_path)
    before = victim.read_bytes()
    link = shm_path()
    link.symlink_to(victim)
    try:
        result = subprocess.run(
            [sys.executable, "-m", "hal.upp.emulator", "--shm", str(link), "--duration", "0.2"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "already exists" in lines[0], result.stderr
        assert victim.read_bytes() == before
        assert os.path.islink(link)
    finally:
        link.unlink()


def test_emulator_refuses_a_symlink_planted_in_its_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Even inside its own directory the emulator process creates the file exclusively:
    a symlink already there (planted here by handing it a prepared directory) is refused
    and never written through."""
    victim = _victim(tmp_path)
    before = victim.read_bytes()
    prepared = tmp_path / "prepared"
    prepared.mkdir(mode=0o700)
    (prepared / emulator_module.REGISTER_FILE_NAME).symlink_to(victim)
    monkeypatch.setattr("hal.upp.emulator.tempfile.mkdtemp", lambda **kw: str(prepared))
    emu = EmulatorProcess(
        None, mode="stepped", scenario="hal_contract_drive", scenarios_file=SCENARIOS
    )
    with pytest.raises(EmulatorError, match="already exists"):
        emu.start(timeout_s=30.0)
    assert victim.read_bytes() == before


def test_emulator_refuses_to_replace_a_live_symlink_at_its_name(tmp_path: Path) -> None:
    """A symlink at the requested name that points at an existing file (planted, or
    another emulator's) is refused before the emulator starts; both stay as they were."""
    victim = _victim(tmp_path)
    before = victim.read_bytes()
    shared = tmp_path / "shared"  # a directory of its own: nothing else runs in it
    shared.mkdir()
    name = shared / "posd-upp-emulator"
    name.symlink_to(victim)
    try:
        emu = EmulatorProcess(
            name, mode="stepped", scenario="hal_contract_drive", scenarios_file=SCENARIOS
        )
        with pytest.raises(EmulatorError, match="exists"):
            emu.start(timeout_s=30.0)
        assert os.readlink(name) == str(victim)
        assert victim.read_bytes() == before
        assert list(shared.iterdir()) == [name]  # no directory or file left behind
    finally:
        name.unlink()


def test_emulator_replaces_a_dangling_symlink_left_by_a_crashed_run(tmp_path: Path) -> None:
    name = shm_path()
    name.symlink_to(tmp_path / "gone" / "registers")
    with EmulatorProcess(
        name, mode="stepped", scenario="hal_contract_drive", scenarios_file=SCENARIOS
    ) as emu:
        assert emu.register_file is not None
        assert os.path.samefile(name, emu.register_file)
        assert not (tmp_path / "gone").exists()
    assert not os.path.lexists(name)


# -- the counters of the emulator in wall mode move with real time -------------------------


def _driving_upp_config(path: Path) -> HalConfig:
    """configs/upp-emulator.toml's [hal] (counters limited to 5 m/s) on ``path``."""
    import tomllib

    with (Path(__file__).resolve().parents[1] / "configs" / "upp-emulator.toml").open("rb") as fh:
        hal = tomllib.load(fh)["hal"]
    hal["options"]["path"] = str(path)
    return HalConfig.model_validate(hal)


def test_wall_mode_counters_pass_the_speed_limit_on_reads_after_a_gap() -> None:
    """The daemon after missed slots: no read for 6 ticks, then reads in quick succession
    (catch-up ticks, 1.5 ms apart). The card's counters count continuously, so the step
    between two close reads is the motion between them and stays under the 5 m/s limit
    (the robot drives at 1 m/s). With counters that moved in whole 10 ms samples a read
    pair across a sample boundary stepped ~96 counts in 1.5 ms (limit ~73): counter_jump."""
    with EmulatorProcess(
        shm_path(), mode="wall", scenario="hal_contract_drive", scenarios_file=SCENARIOS
    ) as emu:
        backend = open_backend(_driving_upp_config(emu.path))
        try:
            while emu.truth().speed_mps < 0.9:  # past the rest and the ramp (0.4 s)
                time.sleep(0.02)
                backend.read_all()
            first = backend.read_all()
            reads = 0
            for _gap in range(8):
                time.sleep(0.06)  # 6 missed slots
                for _ in range(20):  # 20 catch-up reads, ~30 ms: 3 sample boundaries
                    snap = backend.read_all()
                    reads += 1
                    for role in (Role.LEFT_WHEEL, Role.RIGHT_WHEEL):
                        assert snap[role].reason is not Reason.COUNTER_JUMP, snap[role].detail
                    time.sleep(0.0015)
            last = backend.read_all()
            assert reads == 160
            assert last[Role.LEFT_WHEEL].count > first[Role.LEFT_WHEEL].count  # type: ignore[operator]
        finally:
            backend.close()


def test_a_second_emulator_on_the_same_name_takes_it_over() -> None:
    """Two runs of one config (the same path): the second's link replaces the first's,
    the first keeps working on the file it has open, and stopping it leaves the
    second's link in place."""
    name = shm_path()
    kw: dict[str, Any] = {
        "mode": "stepped",
        "scenario": "hal_contract_drive",
        "scenarios_file": SCENARIOS,
    }
    with EmulatorProcess(name, **kw) as first:
        backend = open_backend(upp_config(first.path))
        with EmulatorProcess(name, **kw) as second:
            assert second.register_file is not None
            assert os.path.samefile(name, second.register_file)
            first.step(2)
            assert backend.read_all().all_valid  # on the file it opened before
            assert first.register_file is not None
            first_dir = first.register_file.parent
            backend.close()
            first.stop()
            assert not os.path.lexists(first_dir)
            assert os.path.samefile(name, second.register_file)
    assert not os.path.lexists(name)


def test_emulator_removes_its_directory_when_its_parent_dies(tmp_path: Path) -> None:
    """A controller killed with SIGKILL cannot stop the emulator: the emulator notices its
    parent is gone (--parent-pid), exits and removes its file and private directory."""
    script = tmp_path / "controller.py"
    script.write_text(
        "import sys, time\n"
        "from hal.upp.emulator import EmulatorProcess\n"
        f"emu = EmulatorProcess(None, mode='stepped', scenario='hal_contract_drive', "
        f"scenarios_file={str(SCENARIOS)!r}).start()\n"
        "print(emu.register_file, flush=True)\n"
        "time.sleep(600)\n"
    )
    controller = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=Path.cwd()
    )
    try:
        assert controller.stdout is not None
        regs = Path(controller.stdout.readline().strip())
        assert regs.exists()
    finally:
        controller.kill()
        controller.wait(timeout=30)
        if controller.stdout is not None:
            controller.stdout.close()
    deadline = time.monotonic() + 30  # the emulator looks at its parent every 0.5 s
    while os.path.lexists(regs.parent) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not os.path.lexists(regs) and not os.path.lexists(regs.parent)
