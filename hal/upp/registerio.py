"""Register access for the UPP backend: a small :class:`RegisterIO` protocol and two
implementations, both refusing misaligned (:class:`hal.errors.AlignmentError`) and
out-of-window accesses. Registers are little-endian (byte-swapped on a big-endian host).

- :class:`MmapRegisterIO`: a memory-mapped window of ``/dev/uioN`` (map N at ``N * page
  size``), a PCI ``resourceN`` file or the card emulator's file. Each access is exactly one
  aligned 8-, 16- or 32-bit load or store: one element of a ``memoryview.cast`` array,
  never a slice (a memcpy of unspecified access width, which registers do not tolerate).
- :class:`PortRegisterIO`: x86 port I/O through ``/dev/port`` (``pread``/``pwrite``; needs
  CAP_SYS_RAWIO). The kernel issues one ``inb``/``outb`` per byte, so a 16/32-bit access
  is a sequence of byte accesses; the UPP map keeps every data register byte-wide.
"""

from __future__ import annotations

import mmap
import os
import stat
import sys
from functools import partialmethod
from pathlib import Path
from typing import Protocol, runtime_checkable

from hal.errors import AlignmentError, DeviceError, WindowTooSmallError

_BIG_ENDIAN_HOST = sys.byteorder == "big"


def _swap16(value: int) -> int:
    return ((value & 0xFF) << 8) | (value >> 8)


def _swap32(value: int) -> int:
    return int.from_bytes(value.to_bytes(4, "little"), "big")


@runtime_checkable
class RegisterIO(Protocol):
    """Byte-addressed register window of ``size`` bytes."""

    @property
    def size(self) -> int: ...
    def read8(self, offset: int) -> int: ...
    def read16(self, offset: int) -> int: ...
    def read32(self, offset: int) -> int: ...
    def write8(self, offset: int, value: int) -> None: ...
    def write16(self, offset: int, value: int) -> None: ...
    def write32(self, offset: int, value: int) -> None: ...
    def close(self) -> None: ...


class _Checked:
    """Bounds and alignment checks shared by the implementations."""

    name: str
    _size: int

    @property
    def size(self) -> int:
        return self._size

    def _check(self, offset: int, width: int) -> None:
        if offset < 0 or offset + width > self._size:
            raise DeviceError(
                f"{self.name}: {width * 8}-bit access at 0x{offset:x} is outside the "
                f"0x{self._size:x}-byte window"
            )
        if offset % width:
            raise AlignmentError(
                f"{self.name}: {width * 8}-bit access at 0x{offset:x} is not {width}-byte aligned"
            )

    @staticmethod
    def _check_value(value: int, width: int) -> None:
        if not 0 <= value < 1 << (8 * width):
            raise ValueError(f"value {value:#x} does not fit {width * 8} bits")


class MmapRegisterIO(_Checked):
    """A shared, memory-mapped register window of ``size`` bytes (default: the file's size;
    character devices report none) at the page-aligned ``offset`` of ``path``, refused as
    :class:`WindowTooSmallError` below ``min_size``. ``fd``: an open descriptor of ``path``
    to map (duplicated) instead of opening it by name again, for a file just created."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        size: int | None = None,
        offset: int = 0,
        min_size: int = 1,
        writable: bool = True,
        fd: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.name = str(self.path)
        if offset % mmap.ALLOCATIONGRANULARITY:
            raise AlignmentError(
                f"{self.name}: window offset 0x{offset:x} is not a multiple of the page size "
                f"({mmap.ALLOCATIONGRANULARITY})"
            )
        flags = os.O_RDWR if writable else os.O_RDONLY
        try:
            if fd is None:
                fd = os.open(self.path, flags | getattr(os, "O_CLOEXEC", 0))
            else:
                fd = os.dup(fd)
        except OSError as exc:
            raise DeviceError(
                f"{self.name}: cannot open register window: {exc.strerror or exc}"
            ) from exc
        try:
            st = os.fstat(fd)
            if size is None:
                if not stat.S_ISREG(st.st_mode):
                    raise DeviceError(
                        f"{self.name}: not a regular file, so its window size is unknown; "
                        "give size (see /sys/class/uio/uioN/maps/mapM/size)"
                    )
                size = st.st_size - offset
            if size < min_size:
                raise WindowTooSmallError(
                    f"{self.name}: register window of {max(size, 0)} bytes at offset "
                    f"0x{offset:x} is smaller than the {min_size} bytes the register map needs"
                )
            if stat.S_ISREG(st.st_mode) and st.st_size < offset + size:
                raise WindowTooSmallError(
                    f"{self.name}: file holds {st.st_size} bytes, window needs "
                    f"{offset + size} (offset 0x{offset:x} + {size})"
                )
            prot = mmap.PROT_READ | (mmap.PROT_WRITE if writable else 0)
            self._mmap = mmap.mmap(fd, size, flags=mmap.MAP_SHARED, prot=prot, offset=offset)
        except (DeviceError, ValueError):
            os.close(fd)
            raise
        except OSError as exc:
            os.close(fd)
            raise DeviceError(f"{self.name}: cannot map register window: {exc}") from exc
        self._fd = fd
        self._size = size
        self._closed = False
        view = memoryview(self._mmap)
        self._view = view
        self._u8 = view.cast("B")
        # Aligned accesses inside the window stay inside these truncated views.
        self._even = view[: len(view) & ~1]
        self._quad = view[: len(view) & ~3]
        self._u16 = self._even.cast("H")
        self._u32 = self._quad.cast("I")

    def read8(self, offset: int) -> int:
        if offset < 0 or offset >= self._size:
            self._check(offset, 1)
        return self._u8[offset]

    def read16(self, offset: int) -> int:
        if offset & 1 or offset < 0 or offset + 2 > self._size:
            self._check(offset, 2)
        value: int = self._u16[offset >> 1]
        return _swap16(value) if _BIG_ENDIAN_HOST else value

    def read32(self, offset: int) -> int:
        if offset & 3 or offset < 0 or offset + 4 > self._size:
            self._check(offset, 4)
        value: int = self._u32[offset >> 2]
        return _swap32(value) if _BIG_ENDIAN_HOST else value

    def write8(self, offset: int, value: int) -> None:
        if offset < 0 or offset >= self._size:
            self._check(offset, 1)
        if not 0 <= value <= 0xFF:
            self._check_value(value, 1)
        self._u8[offset] = value

    def write16(self, offset: int, value: int) -> None:
        if offset & 1 or offset < 0 or offset + 2 > self._size:
            self._check(offset, 2)
        self._check_value(value, 2)
        self._u16[offset >> 1] = _swap16(value) if _BIG_ENDIAN_HOST else value

    def write32(self, offset: int, value: int) -> None:
        if offset & 3 or offset < 0 or offset + 4 > self._size:
            self._check(offset, 4)
        self._check_value(value, 4)
        self._u32[offset >> 2] = _swap32(value) if _BIG_ENDIAN_HOST else value

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for view in (self._u32, self._u16, self._quad, self._even, self._u8, self._view):
            view.release()
        self._mmap.close()
        os.close(self._fd)


class PortRegisterIO(_Checked):
    """x86 I/O ports through ``/dev/port`` (or any seekable file standing in for it).

    base: the card's first I/O port. size: ports in its window. min_size: refuse a window
    smaller than the register map with :class:`WindowTooSmallError`.
    """

    def __init__(
        self,
        base: int,
        size: int,
        *,
        path: str | os.PathLike[str] = "/dev/port",
        min_size: int = 1,
    ) -> None:
        self.path = Path(path)
        self.name = f"{self.path}@0x{base:x}"
        if not 0 <= base <= 0xFFFF:
            raise DeviceError(f"{self.name}: I/O port base 0x{base:x} is outside 0..0xffff")
        if size < min_size:
            raise WindowTooSmallError(
                f"{self.name}: I/O window of {size} ports is smaller than the {min_size} "
                "the register map needs"
            )
        try:
            self._fd = os.open(self.path, os.O_RDWR | getattr(os, "O_CLOEXEC", 0))
        except PermissionError as exc:
            raise DeviceError(
                f"{self.path}: permission denied opening for port I/O (needs root or CAP_SYS_RAWIO)"
            ) from exc
        except OSError as exc:
            raise DeviceError(
                f"{self.path}: cannot open for port I/O: {exc.strerror or exc}"
            ) from exc
        self.base = base
        self._size = size
        self._closed = False

    def _read(self, offset: int, width: int) -> int:
        self._check(offset, width)
        try:
            data = os.pread(self._fd, width, self.base + offset)
        except OSError as exc:
            raise DeviceError(f"{self.name}: port read at +0x{offset:x} failed: {exc}") from exc
        if len(data) != width:
            raise DeviceError(
                f"{self.name}: port read at +0x{offset:x} returned {len(data)} of {width} bytes"
            )
        return int.from_bytes(data, "little")

    def _write(self, offset: int, value: int, width: int) -> None:
        self._check(offset, width)
        self._check_value(value, width)
        try:
            written = os.pwrite(self._fd, value.to_bytes(width, "little"), self.base + offset)
        except OSError as exc:
            raise DeviceError(f"{self.name}: port write at +0x{offset:x} failed: {exc}") from exc
        if written != width:
            raise DeviceError(
                f"{self.name}: port write at +0x{offset:x} wrote {written} of {width} bytes"
            )

    read8 = partialmethod(_read, width=1)
    read16 = partialmethod(_read, width=2)
    read32 = partialmethod(_read, width=4)
    write8 = partialmethod(_write, width=1)
    write16 = partialmethod(_write, width=2)
    write32 = partialmethod(_write, width=4)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            os.close(self._fd)
