"""A UPP-style card emulator: a separate process that plays the card's logic on a
shared-memory register file, fed by the virtual robot.

Run ``python -m hal.upp.emulator --shm /dev/shm/posd-upp --mode wall`` and point the ``upp``
backend at the same file (``io = "mmap"``): the backend then takes exactly the code path it
takes on a real card. The emulator polls the command registers (every ``--poll-us`` when
idle, and without sleeping for ``--burst-us`` after a command or a step, since a driver
issues its commands in a burst) and reacts as the card would (:mod:`hal.upp.regmap`):
CNT_CSR LATCH copies every live counter into its latch bytes and CLEAR zeroes them, then
DONE is set; ADC_CSR SOC samples the input selected by ADC_MUX and after
``--conversion-us`` writes DATA_LO/DATA_HI and sets EOC.

Simulated time:

- ``wall`` (the daemon's mode): sample k of the simulator (10 ms grid) becomes current at
  ``t0 + k * 10 ms`` on the emulator's monotonic clock (falling behind, it catches up sample
  by sample, so no count is lost). The A/D inputs are held between samples, like the
  anti-alias filter outputs a card samples; the counters count continuously, as a card's
  count edges as they come: a latch between samples k and k+1 reads the count interpolated
  (floored) between the two, so the simulator is sampled one sample ahead. (With counts
  moving in whole 10 ms samples, reads 1.5 ms apart across a sample boundary stepped ~96
  counts at 1 m/s, over the 5 m/s limit of 73: ``counter_jump``.)
- ``stepped`` (tests, benchmarks): time advances only when the controller raises the
  emulator page's TICK_REQ; the emulator takes samples up to it and echoes the count in
  TICK_ACK. Deterministic.

Emulator page (not part of the card's map; the backend never touches it), at
:func:`emulator_page_offset` (0x100 for the default map), u32 little-endian unless noted::

    +0x00 MAGIC      'EMU1' (0x31554D45) once the emulator is ready
    +0x04 TICK_REQ   stepped mode: samples the controller wants taken (written by it)
    +0x08 TICK_ACK   samples taken so far (written by the emulator)
    +0x0C CONTROL    bit0 STOP: the emulator exits cleanly (written by the controller)
    +0x10 TRUTH_SEQ  seqlock of the truth block: odd while the emulator writes it
    +0x18 f64 x_m, +0x20 y_m, +0x28 theta_rad, +0x30 speed_mps, +0x38 yaw_rate_rps
          (simulated truth of the current sample, for tests and evaluation only)

Faults (for tests): ``--never-eoc``, ``--counter-glitch SAMPLE:COUNTER:DELTA[:persist]``
(that sample's latch reads DELTA counts off, or the live counter keeps the offset),
``--stuck-code INPUT:CODE``, ``--bad-high-byte INPUT`` (DATA_HI bits above the converter's
width set), ``--vanish-at SAMPLE`` (every register reads 0xFF, nothing answers).
:class:`EmulatorProcess` starts, steps and stops the emulator from a test or benchmark.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import stat
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hal.errors import DeviceError, HalError
from hal.upp.registerio import MmapRegisterIO
from hal.upp.regmap import (
    ADC_EOC,
    ADC_SOC,
    CNT_CLEAR,
    CNT_DONE,
    CNT_LATCH,
    REX5059_ID,
    UppRegisterMap,
)

EMU_MAGIC = 0x31554D45
EMU_PAGE_SIZE = 0x100
_MAGIC, _TICK_REQ, _TICK_ACK, _CONTROL, _TRUTH_SEQ, _TRUTH = 0x00, 0x04, 0x08, 0x0C, 0x10, 0x18
_STOP = 0x01
CARD_VERSION = 1


class EmulatorError(HalError):
    """The card emulator could not start, step or stop."""


def emulator_page_offset(regmap: UppRegisterMap) -> int:
    """Offset of the emulator page: the first 0x100 boundary after the card's map."""
    return max(0x100, (regmap.window_size + 0xFF) & ~0xFF)


def emulator_file_size(regmap: UppRegisterMap) -> int:
    return emulator_page_offset(regmap) + EMU_PAGE_SIZE


@dataclass(frozen=True, slots=True)
class EmulatedTruth:
    """The emulator's simulated truth (navigation frame, m, rad)."""

    samples_taken: int
    x_m: float
    y_m: float
    theta_rad: float
    speed_mps: float
    yaw_rate_rps: float


@dataclass(frozen=True, slots=True)
class CounterGlitch:
    sample: int
    counter: int
    delta: int
    persistent: bool = False

    @classmethod
    def parse(cls, text: str) -> CounterGlitch:
        parts = text.split(":")
        try:
            if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] != "persist"):
                raise ValueError
            return cls(int(parts[0]), int(parts[1]), int(parts[2]), len(parts) == 4)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--counter-glitch {text!r}: expected SAMPLE:COUNTER:DELTA[:persist]"
            ) from None


def _pair(text: str) -> tuple[int, int]:
    try:
        a, b = text.split(":")
        return int(a, 0), int(b, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected INPUT:CODE") from None


@dataclass
class EmulatorFaults:
    never_eoc: bool = False
    counter_glitches: list[CounterGlitch] = field(default_factory=list)
    stuck_codes: dict[int, int] = field(default_factory=dict)
    bad_high_byte: set[int] = field(default_factory=set)
    vanish_at: int | None = None


class CardEmulator:
    """The card's logic over a register window (runs in the emulator process)."""

    def __init__(
        self,
        io: MmapRegisterIO,
        regmap: UppRegisterMap,
        robot: Any,
        *,
        stepped: bool,
        conversion_ns: int = 20_000,
        sample_period_ns: int = 10_000_000,
        counter_inputs: dict[str, int] | None = None,
        adc_inputs: dict[str, int] | None = None,
        faults: EmulatorFaults | None = None,
        card_id: int = REX5059_ID,
    ) -> None:
        self.io = io
        self.map = regmap
        self.robot = robot
        self.stepped = stepped
        self.conversion_ns = conversion_ns
        self.period_ns = sample_period_ns
        self.counter_inputs = counter_inputs or {"counts_left": 0, "counts_right": 1}
        self.adc_inputs = adc_inputs or {"gyro_code": 0, "accel_x_code": 1, "accel_y_code": 2}
        self.faults = faults or EmulatorFaults()
        self.page = emulator_page_offset(regmap)
        self._modulus = 1 << regmap.counter_bits
        self._adc_max = (1 << regmap.adc_bits) - 1
        self.live = [0] * regmap.counters
        """the counters at the current sample (before CLEAR offsets and latch glitches)"""
        self._live_next = [0] * regmap.counters
        """wall mode: the counters at the next sample, for the interpolation"""
        self._ahead: Any = None
        """wall mode: the simulator's next sample, taken one sample early"""
        self._clear_offset = [0] * regmap.counters
        self.codes = [0] * regmap.adc_channels
        self.samples_taken = 0
        self._converting_until: int | None = None
        self._converting_code = 0
        self._converting_input = 0
        self.vanished = False
        self.commands = 0
        """commands served (latch, clear, start of conversion)"""
        self._t0_ns = 0
        self._init_registers(card_id)

    def _init_registers(self, card_id: int) -> None:
        regmap = self.map
        for offset in range(emulator_page_offset(regmap)):
            self.io.write8(offset, 0)
        if regmap.id_width == 8:
            self.io.write8(regmap.id_offset, card_id & 0xFF)
        elif regmap.id_width == 16:
            self.io.write16(regmap.id_offset, card_id & 0xFFFF)
        else:
            self.io.write32(regmap.id_offset, card_id)
        self.io.write8(regmap.version_offset, CARD_VERSION)
        for offset in range(EMU_PAGE_SIZE):
            self.io.write8(self.page + offset, 0)

    # -- the simulator side --------------------------------------------------------------

    def _counts(self, reading: Any, index: int) -> list[int]:
        """The live counters of sample ``index`` (with the persistent glitches so far)."""
        live = [0] * self.map.counters
        for attr, counter in self.counter_inputs.items():
            live[counter] = int(getattr(reading, attr)) + sum(
                glitch.delta
                for glitch in self.faults.counter_glitches
                if glitch.persistent and glitch.sample <= index and glitch.counter == counter
            )
        return live

    def take_sample(self) -> None:
        reading = self._ahead if self._ahead is not None else self.robot.sample()
        index = self.samples_taken
        self.live = self._counts(reading, index)
        if not self.stepped:
            self._ahead = self.robot.sample()
            # the motion only: a persistent glitch of the next sample jumps in at it
            self._live_next = self._counts(self._ahead, index)
        for attr, mux in self.adc_inputs.items():
            self.codes[mux] = int(getattr(reading, attr))
        for mux, code in self.faults.stuck_codes.items():
            self.codes[mux] = code
        self.samples_taken += 1
        truth = reading.truth
        self._write_truth(
            (truth.x_m, truth.y_m, truth.theta_rad, truth.speed_mps, truth.yaw_rate_rps)
        )
        self.io.write32(self.page + _TICK_ACK, self.samples_taken & 0xFFFFFFFF)
        if self.faults.vanish_at is not None and index >= self.faults.vanish_at:
            self._vanish()

    def _write_truth(self, values: tuple[float, ...]) -> None:
        seq_off = self.page + _TRUTH_SEQ
        seq = self.io.read32(seq_off)
        self.io.write32(seq_off, (seq + 1) & 0xFFFFFFFF)  # odd: writing
        base = self.page + _TRUTH
        for i, value in enumerate(values):
            bits = struct.unpack("<Q", struct.pack("<d", float(value)))[0]
            self.io.write32(base + 8 * i, bits & 0xFFFFFFFF)
            self.io.write32(base + 8 * i + 4, bits >> 32)
        self.io.write32(seq_off, (seq + 2) & 0xFFFFFFFF)

    def _vanish(self) -> None:
        io = self.io
        for offset in range(self.map.window_size):
            if io.read8(offset) != 0xFF:
                io.write8(offset, 0xFF)
        self.vanished = True

    # -- the card side ----------------------------------------------------------------

    def _live_at(self, now_ns: int) -> list[int]:
        """The counters at ``now_ns``: stepped mode the current sample's; wall mode
        interpolated (floored) between the current and the next sample."""
        if self.stepped or self.samples_taken == 0:
            return list(self.live)
        since = now_ns - (self._t0_ns + (self.samples_taken - 1) * self.period_ns)
        frac = min(max(since / self.period_ns, 0.0), 1.0)
        return [
            math.floor(now + (nxt - now) * frac)
            for now, nxt in zip(self.live, self._live_next, strict=True)
        ]

    def _latch(self, now_ns: int) -> None:
        regmap = self.map
        index = self.samples_taken - 1
        live = self._live_at(now_ns)
        for counter in range(regmap.counters):
            value = live[counter] - self._clear_offset[counter]
            for glitch in self.faults.counter_glitches:
                if not glitch.persistent and glitch.sample == index and glitch.counter == counter:
                    value += glitch.delta
            value %= self._modulus
            for byte in range(regmap.counter_bytes):
                offset = regmap.counter_byte_offset(counter, byte)
                self.io.write8(offset, (value >> 8 * byte) & 0xFF)

    def service(self, now_ns: int) -> None:
        """React to the command registers once."""
        if self.vanished:
            self._vanish()  # an absent device drops the host's writes: keep reading 0xFF
            return
        io = self.io
        regmap = self.map
        cmd = io.read8(regmap.counter_csr_offset)
        if cmd & (CNT_LATCH | CNT_CLEAR):
            if cmd & CNT_CLEAR:
                self._clear_offset = self._live_at(now_ns)
            if cmd & CNT_LATCH:
                self._latch(now_ns)
            io.write8(regmap.counter_csr_offset, CNT_DONE)
            self.commands += 1
        if self._converting_until is None:
            csr = io.read8(regmap.adc_csr_offset)
            if csr & ADC_SOC:
                mux = io.read8(regmap.adc_mux_offset)
                code = self.codes[mux] if mux < len(self.codes) else 0
                self._converting_code = max(0, min(self._adc_max, code))
                self._converting_input = mux
                self._converting_until = now_ns + self.conversion_ns
                self.commands += 1
        if self._converting_until is not None and now_ns >= self._converting_until:
            if self.faults.never_eoc:
                return  # the conversion never ends; SOC stays set
            code = self._converting_code
            high = code >> 8
            if self._converting_input in self.faults.bad_high_byte:
                high |= 0xF0
            io.write8(regmap.adc_data_lo_offset, code & 0xFF)
            io.write8(regmap.adc_data_hi_offset, high & 0xFF)
            io.write8(regmap.adc_csr_offset, ADC_EOC)
            self._converting_until = None

    def _advance_time(self, now_ns: int) -> None:
        if self.stepped:
            wanted = self.io.read32(self.page + _TICK_REQ)
            while self.samples_taken < wanted:
                self.take_sample()
        else:
            while now_ns >= self._t0_ns + self.samples_taken * self.period_ns:
                self.take_sample()

    def run(
        self,
        *,
        poll_s: float,
        duration_s: float | None,
        parent_pid: int | None,
        burst_s: float = 0.0005,
    ) -> None:
        """Serve the registers until STOP, ``duration_s`` or the parent's death. Polls
        every ``poll_s`` when idle, and without sleeping for ``burst_s`` after a command."""
        burst_ns = round(burst_s * 1e9)
        burst_until = 0
        commands_seen = 0
        self._t0_ns = time.monotonic_ns()
        self.take_sample()  # sample 0: the inputs exist before the first command
        self.io.write32(self.page + _MAGIC, EMU_MAGIC)
        end_ns = None if duration_s is None else self._t0_ns + round(duration_s * 1e9)
        next_parent_check = 0
        while True:
            now = time.monotonic_ns()
            self._advance_time(now)
            self.service(now)
            if self.io.read32(self.page + _CONTROL) & _STOP:
                return
            if end_ns is not None and now >= end_ns:
                return
            if parent_pid is not None and now >= next_parent_check:
                next_parent_check = now + 500_000_000
                if os.getppid() != parent_pid:
                    return  # the controller died: do not linger
            # A driver issues its commands in a burst (latch, then one conversion per
            # input): keep polling without sleeping for burst_ns after a command. In
            # stepped mode a step announces the next tick's burst too.
            activity = self.commands + (self.samples_taken if self.stepped else 0)
            if activity != commands_seen:
                commands_seen = activity
                burst_until = now + burst_ns
            if now < burst_until:
                os.sched_yield()  # time.sleep(0) costs a timer-slack sleep (~60 us)
            else:
                time.sleep(poll_s)


def create_register_file(path: str | os.PathLike[str], size: int) -> int:
    """Create the register file ``path`` of ``size`` bytes, mode 0600, and return its open
    descriptor (the caller closes it).

    ``O_CREAT | O_EXCL | O_NOFOLLOW``: whatever already exists at ``path`` (a stale file, a
    planted symlink, dangling or not) is refused, never opened, truncated or written
    through. Raises :class:`EmulatorError` (one line)."""
    flags = os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise EmulatorError(
            f"register file {os.fspath(path)} already exists (a stale file or a planted "
            "link); it is never reused: remove it or give another --shm"
        ) from None
    except OSError as exc:
        raise EmulatorError(
            f"cannot create register file {os.fspath(path)}: {exc.strerror or exc}"
        ) from None
    try:
        os.fchmod(fd, 0o600)  # exactly 0600 whatever the umask
        os.ftruncate(fd, size)
    except OSError as exc:
        os.close(fd)
        raise EmulatorError(
            f"cannot size register file {os.fspath(path)}: {exc.strerror or exc}"
        ) from None
    return fd


def _build_robot(args: argparse.Namespace, regmap: UppRegisterMap) -> Any:
    from hal.virtual.params import SimulatorParams
    from hal.virtual.scenario import find_scenario
    from hal.virtual.simulator import VirtualRobot

    scenario = find_scenario(args.scenario, args.scenarios_file, "--scenario")
    params = SimulatorParams.ideal() if args.ideal else SimulatorParams()
    encoder = params.encoder.model_copy(update={"counter_bits": regmap.counter_bits})
    adc = params.adc.model_copy(update={"bits": regmap.adc_bits})
    params = params.model_copy(update={"encoder": encoder, "adc": adc})
    return VirtualRobot(params, scenario, seed=args.seed)


def build_arg_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m hal.upp.emulator",
        description="UPP-style card emulator on a shared-memory register file, fed by the "
        "virtual robot.",
    )
    parser.add_argument("--shm", required=True, type=Path, help="register file (e.g. /dev/shm/x)")
    parser.add_argument("--mode", choices=("wall", "stepped"), default="wall")
    parser.add_argument("--scenario", default=None, help="scenario name (default: the first)")
    parser.add_argument("--scenarios-file", type=Path, default=None, help="scenario TOML")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ideal", action="store_true", help="error-free simulator params")
    parser.add_argument("--poll-us", type=float, default=100.0, help="idle register poll period")
    parser.add_argument(
        "--burst-us",
        type=float,
        default=500.0,
        help="poll without sleeping this long after a command",
    )
    parser.add_argument("--conversion-us", type=float, default=20.0, help="A/D conversion time")
    parser.add_argument("--regmap-json", default=None, help="UppRegisterMap as JSON")
    parser.add_argument("--card-id", type=lambda s: int(s, 0), default=REX5059_ID)
    parser.add_argument("--duration", type=float, default=None, help="exit after SECONDS")
    parser.add_argument("--parent-pid", type=int, default=None, help="exit when it dies")
    parser.add_argument(
        "--private-dir",
        action="store_true",
        help="the --shm file's directory is the emulator's own: remove both at exit "
        "(also when the parent died without stopping it)",
    )
    parser.add_argument("--never-eoc", action="store_true")
    parser.add_argument("--counter-glitch", type=CounterGlitch.parse, action="append", default=[])
    parser.add_argument("--stuck-code", type=_pair, action="append", default=[])
    parser.add_argument("--bad-high-byte", type=int, action="append", default=[])
    parser.add_argument("--vanish-at", type=int, default=None)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_arg_parser().parse_args(argv)
    regmap = (
        UppRegisterMap.model_validate_json(args.regmap_json)
        if args.regmap_json
        else UppRegisterMap()
    )
    size = emulator_file_size(regmap)
    try:
        fd = create_register_file(args.shm, size)
    except EmulatorError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def _on_signal(signum: int, frame: object) -> None:
        raise SystemExit(0)  # unwinds through the finally below: the mapping is released

    signal.signal(signal.SIGTERM, _on_signal)
    try:
        io = MmapRegisterIO(args.shm, size=size, fd=fd)  # the file made above, not the name
    finally:
        os.close(fd)
    try:
        robot = _build_robot(args, regmap)
        faults = EmulatorFaults(
            never_eoc=args.never_eoc,
            counter_glitches=list(args.counter_glitch),
            stuck_codes=dict(args.stuck_code),
            bad_high_byte=set(args.bad_high_byte),
            vanish_at=args.vanish_at,
        )
        emulator = CardEmulator(
            io,
            regmap,
            robot,
            stepped=args.mode == "stepped",
            conversion_ns=round(args.conversion_us * 1e3),
            sample_period_ns=robot.params.timing.sample_period_ns,
            faults=faults,
            card_id=args.card_id,
        )
        with contextlib.suppress(KeyboardInterrupt):
            emulator.run(
                poll_s=args.poll_us * 1e-6,
                duration_s=args.duration,
                parent_pid=args.parent_pid,
                burst_s=args.burst_us * 1e-6,
            )
    finally:
        io.close()
        if args.private_dir:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(args.shm)
            with contextlib.suppress(OSError):
                os.rmdir(Path(args.shm).parent)
    return 0


REGISTER_FILE_NAME = "registers"
"""the register file's name inside the emulator's private directory"""


def _default_register_parent() -> Path | None:
    """Where the private directory goes without a name to publish: ``/dev/shm`` (tmpfs,
    like the old files) when it exists, else the system temporary directory."""
    shm = Path("/dev/shm")
    return shm if shm.is_dir() else None


class EmulatorProcess:
    """Start the emulator as a separate process, step it, read its truth, stop it:
    ``with EmulatorProcess("/dev/shm/posd-test", mode="stepped") as emu: emu.step()``.

    The register file is :data:`REGISTER_FILE_NAME` in a fresh 0700 directory
    (``tempfile.mkdtemp``, beside ``shm_path`` or in ``/dev/shm``), created by the emulator
    with ``O_CREAT | O_EXCL | O_NOFOLLOW`` and mode 0600 (:func:`create_register_file`).
    ``shm_path`` (optional) is the name the backend is configured with: once the emulator is
    ready it becomes a symlink to that file, by an atomic rename of a link made in the
    private directory, so a name in a shared directory is never opened, truncated or
    written through. Something already at ``shm_path`` is refused with
    :class:`EmulatorError`, unless it is what a crashed run leaves (a dangling symlink, or a
    register file of this user of the emulator's size) or another emulator's link of this
    user (a second run on the same config: the first keeps its open file, and its
    :meth:`stop` leaves the new link alone). :meth:`stop` removes link, file and directory.

    Why not an anonymous memfd handed to the child: the backend keeps the code path of a
    real card (a named file it maps like ``/dev/uioN``), and the file works across
    processes of this user with nothing but file permissions.
    """

    def __init__(
        self,
        shm_path: str | os.PathLike[str] | None = None,
        *,
        mode: str = "stepped",
        scenario: str | None = None,
        scenarios_file: str | os.PathLike[str] | None = None,
        seed: int = 0,
        ideal: bool = False,
        regmap: UppRegisterMap | None = None,
        poll_us: float = 100.0,
        extra_args: Sequence[str] = (),
    ) -> None:
        self.published: Path | None = None if shm_path is None else Path(shm_path)
        self.register_dir: Path | None = None
        self.register_file: Path | None = None
        self._linked = False
        self.mode = mode
        self.regmap = regmap or UppRegisterMap()
        self.page = emulator_page_offset(self.regmap)
        argv = [
            sys.executable,
            "-m",
            "hal.upp.emulator",
            "--mode",
            mode,
            "--seed",
            str(seed),
            "--poll-us",
            str(poll_us),
            "--parent-pid",
            str(os.getpid()),
        ]
        if scenario is not None:
            argv += ["--scenario", scenario]
        if scenarios_file is not None:
            argv += ["--scenarios-file", str(scenarios_file)]
        if ideal:
            argv.append("--ideal")
        if regmap is not None:
            argv += ["--regmap-json", regmap.model_dump_json()]
        argv += list(extra_args)
        self.argv = argv
        self.proc: subprocess.Popen[bytes] | None = None
        self._io: MmapRegisterIO | None = None
        self._requested = 1

    @property
    def path(self) -> Path:
        """The register window a backend opens: the published name, or without one the
        private register file (known once started)."""
        if self.published is not None:
            return self.published
        if self.register_file is None:
            raise EmulatorError("emulator not started: its register file does not exist yet")
        return self.register_file

    def _check_name(self) -> None:
        """Refuse a published name that is taken by something a crashed run cannot have
        left (one line, raises EmulatorError)."""
        name = self.published
        assert name is not None
        try:
            st = os.lstat(name)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise EmulatorError(f"cannot check {name}: {exc.strerror or exc}") from None
        if stat.S_ISLNK(st.st_mode):
            if not os.path.exists(name):
                return  # dangling: a crashed run's link into its removed directory
            if st.st_uid == os.geteuid() and self._is_emulator_file(Path(os.readlink(name))):
                return  # another emulator's of this user: it keeps its open file
            raise EmulatorError(
                f"{name} exists (a symlink to {os.readlink(name)}: another emulator's, or "
                "planted); remove it or choose another path"
            )
        if (
            stat.S_ISREG(st.st_mode)
            and st.st_uid == os.geteuid()
            and st.st_size == emulator_file_size(self.regmap)
        ):
            return  # a register file an earlier posd left at the name itself
        raise EmulatorError(
            f"{name} exists and is not a register file this user left; remove it or "
            "choose another path"
        )

    def _is_emulator_file(self, target: Path) -> bool:
        """Is ``target`` the register file of an emulator of this user, beside the name
        (``<dir of the name>/posd-upp-*/registers`` in a 0700 directory of this user)?"""
        name = self.published
        assert name is not None
        private = target.parent
        if target.name != REGISTER_FILE_NAME or not private.name.startswith("posd-upp-"):
            return False
        if private.parent != name.parent:
            return False
        try:
            st = os.lstat(private)
        except OSError:
            return False
        return (
            stat.S_ISDIR(st.st_mode)
            and st.st_uid == os.geteuid()
            and stat.S_IMODE(st.st_mode) == 0o700
        )

    def _publish(self) -> None:
        """Make the published name a symlink to the register file: link in the private
        directory, then rename over the name (atomic; replaces the leftover checked by
        :meth:`_check_name` without following it)."""
        name, target, private = self.published, self.register_file, self.register_dir
        assert name is not None and target is not None and private is not None
        self._check_name()
        staged = private / "link"
        try:
            os.symlink(target, staged)
            os.rename(staged, name)
        except OSError as exc:
            with contextlib.suppress(FileNotFoundError):
                staged.unlink()
            raise EmulatorError(f"cannot publish {name}: {exc.strerror or exc}") from None
        self._linked = True

    def start(self, timeout_s: float = 30.0) -> EmulatorProcess:
        if self.published is not None:
            self._check_name()
            parent: Path | None = self.published.parent
        else:
            parent = _default_register_parent()
        try:
            self.register_dir = Path(tempfile.mkdtemp(prefix="posd-upp-", dir=parent))
        except OSError as exc:
            raise EmulatorError(
                f"cannot make the emulator's directory in {parent}: {exc.strerror or exc}"
            ) from None
        self.register_file = self.register_dir / REGISTER_FILE_NAME
        try:
            return self._start(timeout_s)
        except BaseException:
            self.stop()
            raise

    def _start(self, timeout_s: float) -> EmulatorProcess:
        assert self.register_file is not None
        regs = self.register_file
        argv = [*self.argv[:3], "--shm", str(regs), "--private-dir", *self.argv[3:]]
        self.proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
                raise EmulatorError(
                    f"emulator exited with {self.proc.returncode}: {err.strip()[-2000:]}"
                )
            if self._io is None and regs.exists():
                with contextlib.suppress(DeviceError):
                    if regs.stat().st_size >= emulator_file_size(self.regmap):
                        self._io = MmapRegisterIO(regs)
            if self._io is not None and self._io.read32(self.page + _MAGIC) == EMU_MAGIC:
                self._requested = max(1, self.samples_taken)
                if self.published is not None:
                    self._publish()
                return self
            time.sleep(0.01)
        raise EmulatorError(f"emulator did not become ready within {timeout_s} s")

    @property
    def io(self) -> MmapRegisterIO:
        if self._io is None:
            raise EmulatorError("emulator not started")
        return self._io

    @property
    def samples_taken(self) -> int:
        return self.io.read32(self.page + _TICK_ACK)

    def step(self, n: int = 1, timeout_s: float = 5.0) -> int:
        """Stepped mode: advance simulated time by ``n`` samples; returns samples taken."""
        if self.mode != "stepped":
            raise EmulatorError("step() needs mode='stepped'")
        self._requested += n
        self.io.write32(self.page + _TICK_REQ, self._requested)
        deadline = time.monotonic() + timeout_s
        while True:
            taken = self.samples_taken
            if taken >= self._requested:
                return taken
            if self.proc is not None and self.proc.poll() is not None:
                raise EmulatorError(f"emulator exited with {self.proc.returncode}")
            if time.monotonic() > deadline:
                raise EmulatorError(
                    f"emulator took {taken} of {self._requested} samples within {timeout_s} s"
                )
            time.sleep(0.0001)

    def truth(self) -> EmulatedTruth:
        """The simulated truth of the emulator's current sample (seqlock-consistent)."""
        io = self.io
        for _ in range(1000):
            seq = io.read32(self.page + _TRUTH_SEQ)
            if seq & 1:
                continue
            taken = io.read32(self.page + _TICK_ACK)
            values = []
            for i in range(5):
                low = io.read32(self.page + _TRUTH + 8 * i)
                high = io.read32(self.page + _TRUTH + 8 * i + 4)
                values.append(struct.unpack("<d", struct.pack("<Q", low | high << 32))[0])
            if io.read32(self.page + _TRUTH_SEQ) == seq:
                return EmulatedTruth(taken, *values)
        raise EmulatorError("could not read a consistent truth block")

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._io is not None:
            with contextlib.suppress(HalError, ValueError):
                self._io.write32(self.page + _CONTROL, _STOP)
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=timeout_s)
        if self.proc is not None and self.proc.stderr is not None:
            self.proc.stderr.close()
        if self._io is not None:
            self._io.close()
            self._io = None
        self._remove_files()

    def _remove_files(self) -> None:
        """Remove the published link (only if it is still ours), the register file and
        the private directory."""
        name, regs, private = self.published, self.register_file, self.register_dir
        if self._linked and name is not None and regs is not None:
            self._linked = False
            with contextlib.suppress(OSError):
                if os.readlink(name) == str(regs):
                    name.unlink()
        if private is not None:
            for leftover in (private / REGISTER_FILE_NAME, private / "link"):
                with contextlib.suppress(FileNotFoundError):
                    leftover.unlink()
            with contextlib.suppress(OSError):
                private.rmdir()
            self.register_dir = None

    def __enter__(self) -> EmulatorProcess:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()


if __name__ == "__main__":
    raise SystemExit(main())
