"""The ``upp`` backend: a register-level driver for a UPP-style counter/ADC card.

Register map and driver sequence: :mod:`hal.upp.regmap`. Register access: a
:class:`hal.upp.registerio.RegisterIO` (mmap'd window or ``/dev/port``). With the card
emulator (:mod:`hal.upp.emulator`) on a shared-memory file the code path is the one a
real card takes: nothing here knows about the emulator.

Options (``[hal.options]``, :class:`UppOptions`)::

    io = "mmap"                  # or "port"
    path = "/dev/uio0"           # mmap: /dev/uioN, a PCI resourceN, or /dev/shm/...;
                                 # port: /dev/port
    window_offset = 0            # mmap: byte offset of the window (uio map N: N * 4096)
    window_size = 4096           # bytes (mmap: default the file size; port: default
                                 # the register map's size)
    port_base = 0x300            # port: first I/O port
    latch_timeout_s = 0.002      # CNT_CSR.DONE poll timeout
    poll_interval_s = 0.0        # sleep between status polls after 64 spins (0: yield)
    check_id = true              # check ID and VERSION at open
    clear_counters_on_open = false
    [hal.options.regmap]         # offsets and widths, see hal.upp.regmap
    counter_bits = 24

Channels: a counter channel's ``address`` is its counter number (0..counters-1) and its
``bits`` must equal ``regmap.counter_bits``; a code channel's ``address`` is its A/D
multiplexer input and its ``bits`` must equal ``regmap.adc_bits``. The A/D
end-of-conversion poll times out after the channel's ``read_timeout_s``.

Faults: a latch or conversion that does not complete in time is a ``timeout`` sample
(the next tick tries again). A card that is gone reads all ones (what a PCI read of an
absent device returns; its writes are dropped): when a wait times out, or a status
register reads 0xFF (its reserved bits read 0 on a live card), the ID register is read,
and all ones there raises :class:`hal.errors.DeviceLostError`.
"""

from __future__ import annotations

import os
import time
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

from hal.base import Backend, ChannelConfig, RawReader, RawReading
from hal.clock import monotonic_ns
from hal.config import CounterChannelConfig, HalConfig
from hal.errors import (
    ConfigError,
    DecodeError,
    DeviceError,
    DeviceIdentityError,
    DeviceLostError,
    ReadTimeoutError,
)
from hal.upp.registerio import MmapRegisterIO, PortRegisterIO, RegisterIO
from hal.upp.regmap import ADC_EOC, ADC_SOC, CNT_CLEAR, CNT_DONE, CNT_LATCH, UppRegisterMap

_SPIN_POLLS = 64
"""status polls before the wait loop starts yielding the CPU between polls"""


class UppOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    io: Literal["mmap", "port"] = "mmap"
    path: str = Field(default="/dev/uio0", min_length=1)
    window_offset: int = Field(default=0, ge=0)
    window_size: int | None = Field(default=None, gt=0)
    port_base: int = Field(default=0x300, ge=0, le=0xFFFF)
    latch_timeout_s: float = Field(default=0.002, gt=0.0, le=1.0)
    poll_interval_s: float = Field(
        default=0.0,
        ge=0.0,
        le=0.001,
        description="sleep between status polls after the first spins (0: just yield)",
    )
    check_id: bool = True
    clear_counters_on_open: bool = False
    regmap: UppRegisterMap = UppRegisterMap()


class _Card:
    """The register-level operations of the card (shared by the channels)."""

    def __init__(
        self, io: RegisterIO, regmap: UppRegisterMap, name: str, poll_interval_s: float = 0.0
    ) -> None:
        self.io = io
        self.poll_interval_s = poll_interval_s
        self.map = regmap
        self.name = name
        self._id_all_ones = (1 << regmap.id_width) - 1
        self._adc_hi_mask = (1 << (regmap.adc_bits - 8)) - 1

    def read_id(self) -> int:
        width = self.map.id_width
        if width == 8:
            return self.io.read8(self.map.id_offset)
        if width == 16:
            return self.io.read16(self.map.id_offset)
        return self.io.read32(self.map.id_offset)

    def check_present(self, what: str) -> None:
        """After a timeout: raise DeviceLostError when the card reads as absent."""
        if self.read_id() == self._id_all_ones:
            raise DeviceLostError(
                f"{self.name}: card gone ({what} timed out and the ID register reads "
                f"0x{self._id_all_ones:x})"
            )

    def _done(self, offset: int, mask: int, what: str) -> bool:
        value = self.io.read8(offset)
        if not value & mask:
            return False
        if value == 0xFF:
            # the status registers' reserved bits read 0: all ones is what a read of an
            # absent PCI device returns (its writes are dropped, so no timeout would come)
            self.check_present(what)
        return True

    def wait_bit(self, offset: int, mask: int, timeout_s: float, what: str) -> None:
        """Poll register ``offset`` until ``mask`` is set, for at most ``timeout_s``."""
        io = self.io
        if self._done(offset, mask, what):
            return
        deadline = time.perf_counter() + timeout_s
        polls = 0
        while True:
            if self._done(offset, mask, what):
                return
            polls += 1
            if time.perf_counter() > deadline:
                # one last look: the deadline may have passed while we were descheduled
                if self._done(offset, mask, what):
                    return
                self.check_present(what)
                raise ReadTimeoutError(
                    f"{self.name}: {what} did not complete within {timeout_s * 1e3:.2f} ms "
                    f"(register 0x{offset:02x} = 0x{io.read8(offset):02x}, waiting for bit "
                    f"0x{mask:02x})"
                )
            if polls > _SPIN_POLLS:
                if self.poll_interval_s > 0.0:
                    time.sleep(self.poll_interval_s)
                else:
                    os.sched_yield()  # time.sleep(0) costs a timer-slack sleep (~60 us)

    def latch_counters(self, timeout_s: float) -> None:
        self.io.write8(self.map.counter_csr_offset, CNT_LATCH)
        self.wait_bit(self.map.counter_csr_offset, CNT_DONE, timeout_s, "counter latch")

    def clear_counters(self, timeout_s: float) -> None:
        self.io.write8(self.map.counter_csr_offset, CNT_CLEAR)
        self.wait_bit(self.map.counter_csr_offset, CNT_DONE, timeout_s, "counter clear")

    def read_counter(self, counter: int) -> int:
        value = 0
        io = self.io
        base = self.map.counter_base_offset + counter * self.map.counter_stride
        for byte in range(self.map.counter_bytes):  # low byte first
            value |= io.read8(base + byte) << (8 * byte)
        return value

    def convert(self, mux: int, timeout_s: float) -> int:
        io = self.io
        regmap = self.map
        io.write8(regmap.adc_mux_offset, mux)
        io.write8(regmap.adc_csr_offset, ADC_SOC)
        self.wait_bit(regmap.adc_csr_offset, ADC_EOC, timeout_s, f"A/D conversion of input {mux}")
        low = io.read8(regmap.adc_data_lo_offset)
        high = io.read8(regmap.adc_data_hi_offset)
        if high & ~self._adc_hi_mask:
            raise DecodeError(
                f"{self.name}: A/D input {mux}: ADC_DATA_HI=0x{high:02x} has bits above "
                f"bit {regmap.adc_bits - 1} set"
            )
        return low | (high << 8)


class UppBackend(Backend):
    """UPP-style counter/ADC card over a register window (see the module docstring)."""

    name: ClassVar[str] = "upp"
    Options: ClassVar[type[BaseModel]] = UppOptions
    code_label: ClassVar[str] = "adc"

    options: UppOptions

    def __init__(self, config: HalConfig) -> None:
        super().__init__(config)
        self.card: _Card | None = None
        self.latch_error: ReadTimeoutError | None = None
        self.latch_t_ns = 0
        self._check_channels()

    def _check_channels(self) -> None:
        regmap = self.options.regmap
        counters: dict[int, str] = {}
        muxes: dict[int, str] = {}
        for index, ch in enumerate(self.config.channels):
            where = f"hal.channels[{index}] ({ch.name})"
            if not isinstance(ch.address, int):
                raise ConfigError(
                    f"{where}.address = {ch.address!r}: the upp backend needs an integer "
                    "(counter number or A/D multiplexer input)"
                )
            if isinstance(ch, CounterChannelConfig):
                what, count, used = "counter", regmap.counters, counters
                fits = ch.bits == regmap.counter_bits
                width = f"counters are {regmap.counter_bits}-bit (regmap.counter_bits)"
            else:
                what, count, used = "A/D input", regmap.adc_channels, muxes
                fits = ch.bits == regmap.adc_bits and not ch.signed
                width = f"A/D codes are unsigned {regmap.adc_bits}-bit (regmap.adc_bits)"
            if not 0 <= ch.address < count:
                raise ConfigError(f"{where}.address = {ch.address}: {what} must be 0..{count - 1}")
            if not fits:
                raise ConfigError(f"{where}.bits = {ch.bits}: the card's {width}")
            if ch.address in used:
                raise ConfigError(
                    f"{where}.address: {what} {ch.address} is already {used[ch.address]!r}"
                )
            used[ch.address] = ch.name

    def _open(self) -> None:
        opts = self.options
        regmap = opts.regmap
        io: RegisterIO
        if opts.io == "mmap":
            io = MmapRegisterIO(
                opts.path,
                size=opts.window_size,
                offset=opts.window_offset,
                min_size=regmap.window_size,
            )
            name = f"upp@{opts.path}"
        else:
            io = PortRegisterIO(
                opts.port_base,
                opts.window_size or regmap.window_size,
                path=opts.path,
                min_size=regmap.window_size,
            )
            name = f"upp@{opts.path}:0x{opts.port_base:x}"
        card = _Card(io, regmap, name, opts.poll_interval_s)
        try:
            if opts.check_id:
                card_id = card.read_id()
                if card_id != regmap.expected_id:
                    raise DeviceIdentityError(
                        f"{name}: ID register reads 0x{card_id:x}, expected "
                        f"0x{regmap.expected_id:x} (regmap.expected_id)"
                    )
                version = io.read8(regmap.version_offset)
                if version < regmap.min_version:
                    raise DeviceIdentityError(
                        f"{name}: logic version {version} is older than regmap.min_version "
                        f"{regmap.min_version}"
                    )
            if opts.clear_counters_on_open:
                card.clear_counters(opts.latch_timeout_s)
        except (DeviceError, ReadTimeoutError):
            io.close()
            raise
        self.card = card

    def _close(self) -> None:
        if self.card is not None:
            self.card.io.close()
            self.card = None

    def _begin_read(self, t_ns: int) -> None:
        card = self.card
        assert card is not None
        try:
            card.latch_counters(self.options.latch_timeout_s)
        except ReadTimeoutError as exc:
            self.latch_error = exc  # the counters report it; the A/D inputs still read
            return
        self.latch_error = None
        self.latch_t_ns = monotonic_ns()

    def _raw_reader(self, config: ChannelConfig) -> RawReader:
        address = config.address
        assert isinstance(address, int)

        def read_latched_counter(timeout_s: float) -> RawReading:
            if self.latch_error is not None:
                raise self.latch_error
            assert self.card is not None
            return RawReading(self.card.read_counter(address), self.latch_t_ns)

        def convert(timeout_s: float) -> RawReading:
            """Select the A/D input, start, poll end-of-conversion, read two bytes."""
            assert self.card is not None
            t_ns = monotonic_ns()
            return RawReading(self.card.convert(address, timeout_s), t_ns)

        return read_latched_counter if isinstance(config, CounterChannelConfig) else convert
