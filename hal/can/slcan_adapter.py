"""An emulated slcan (Lawicel ASCII) USB-CAN adapter on a pseudo-terminal.

The host side (python-can's real ``slcan`` interface, through pyserial) opens the pty's
slave end, as it would ``/dev/ttyACM0``; this adapter sits on the master end and speaks
the Lawicel protocol:

- commands (``\\r``-terminated, see :meth:`SlcanAdapter._reply`) are answered with
  ``\\r`` (``z``/``Z`` for a transmit) or ``\\a`` (unknown, open while open, bitrate
  while open, ...);
- frames from "the bus" (:meth:`SlcanAdapter.write_frame`, fed by the MCU emulator) go to
  the host as ``t<id:3><dlc><data>\\r`` (``T`` extended, ``r``/``R`` remote) while open;
- faults for the host's parser: :meth:`write_raw`, :meth:`write_truncated`,
  :meth:`write_oversized`, and :meth:`unplug` / :meth:`replug` (``link_path`` is a
  symlink to the current pty, like a udev rule).
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty
from dataclasses import dataclass
from pathlib import Path

import can

_OK = b"\r"
_ERR = b"\a"
_BITRATE_CODES = {f"S{i}" for i in range(10)}


@dataclass
class AdapterStats:
    commands: int = 0
    errors: int = 0
    frames_to_host: int = 0


class SlcanAdapter:
    """Lawicel slcan adapter emulator on the master side of a pty (see module doc)."""

    def __init__(
        self,
        *,
        link_path: str | Path | None = None,
        hardware_version: str = "V1013",
        serial_number: str = "NPOSD",
    ) -> None:
        self.link_path = None if link_path is None else Path(link_path)
        self.hardware_version = hardware_version
        self.serial_number = serial_number
        self.stats = AdapterStats()
        self.status_flags = 0
        self.is_open = False
        self.listen_only = False
        self.bitrate_code = "S6"
        self.host_frames: list[can.Message] = []
        """frames the host transmitted (``t``/``T`` commands)"""
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name = ""
        self._write_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._wake_r: int | None = None
        self._wake_w: int | None = None

    # -- lifecycle -------------------------------------------------------------------

    @property
    def port(self) -> str:
        """What the host opens: the symlink when one was asked for, else the pty slave."""
        return str(self.link_path) if self.link_path is not None else self._slave_name

    def start(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_name = os.ttyname(slave)
        if self.link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link_path.unlink()
            self.link_path.symlink_to(self._slave_name)
        self.is_open = False
        self._wake_r, self._wake_w = os.pipe()
        self._running.set()
        self._thread = threading.Thread(target=self._serve, name="slcan-adapter", daemon=True)
        self._thread.start()

    def unplug(self) -> None:
        """The USB device goes away: the host's reads fail, its port path vanishes."""
        self._running.clear()
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._write_lock:
            for fd in (self._master, self._slave, self._wake_r, self._wake_w):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = self._wake_r = self._wake_w = None
        self.is_open = False
        if self.link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link_path.unlink()

    def replug(self) -> None:
        """The device comes back (a new pty under the same ``link_path``)."""
        if self._master is not None:
            self.unplug()
        self.start()

    def stop(self) -> None:
        self.unplug()

    def __enter__(self) -> SlcanAdapter:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- to the host -----------------------------------------------------------------

    def write_raw(self, data: bytes) -> None:
        """Put bytes on the serial line as they are (garbage, partial lines)."""
        with self._write_lock:
            if self._master is None:
                return
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self._master, view)
                except (
                    OSError
                ):  # BlockingIOError: the host is not reading; drop, as an adapter does
                    return
                view = view[n:]

    @staticmethod
    def encode_frame(msg: can.Message) -> bytes:
        """The Lawicel line for a frame (without faults)."""
        if msg.is_extended_id:
            head = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}"
        else:
            head = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}"
        data = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
        return f"{head}{msg.dlc:d}{data}\r".encode("ascii")

    def write_frame(self, msg: can.Message) -> None:
        """A frame arrived from the CAN bus: forward it to the host if the channel is
        open (error frames have no slcan form and are dropped)."""
        if not self.is_open or msg.is_error_frame:
            return
        self.write_raw(self.encode_frame(msg))
        self.stats.frames_to_host += 1

    def write_truncated(self, msg: can.Message, data_bytes: int) -> None:
        """A line whose DLC digit says ``msg.dlc`` but which carries only ``data_bytes``."""
        line = self.encode_frame(msg)
        head = 5 if not msg.is_extended_id else 10
        self.write_raw(line[: head + 2 * data_bytes] + b"\r")

    def write_oversized(
        self, msg: can.Message, extra_bytes: int = 2, dlc_digit: int | None = None
    ) -> None:
        """A line with ``extra_bytes`` more data than its DLC, or with DLC digit
        ``dlc_digit`` (9..F) and as many data bytes as CAN FD would give it."""
        body = bytes(msg.data) + bytes(range(0xA0, 0xA0 + extra_bytes))
        dlc = msg.dlc if dlc_digit is None else dlc_digit
        if dlc_digit is not None:
            fd_lengths = {9: 12, 10: 16, 11: 20, 12: 24, 13: 32, 14: 48, 15: 64}
            body = (body + bytes(64))[: fd_lengths.get(dlc_digit, len(body))]
        line = f"t{msg.arbitration_id:03X}{dlc:X}{body.hex().upper()}\r".encode("ascii")
        self.write_raw(line)

    # -- from the host ---------------------------------------------------------------

    def _serve(self) -> None:
        buffer = bytearray()
        master, wake = self._master, self._wake_r
        assert master is not None and wake is not None
        while self._running.is_set():
            try:
                ready, _, _ = select.select([master, wake], [], [], 0.5)
            except (OSError, ValueError):
                return
            if wake in ready:
                return
            if master not in ready:
                continue
            try:
                chunk = os.read(master, 4096)
            except BlockingIOError:
                continue
            except OSError:
                continue  # no host attached yet (EIO): keep serving
            if not chunk:
                continue
            buffer.extend(chunk)
            while True:
                end = buffer.find(b"\r")
                if end < 0:
                    break
                line = bytes(buffer[:end])
                del buffer[: end + 1]
                self.write_raw(self._command(line.decode("ascii", errors="replace")))

    def _command(self, cmd: str) -> bytes:
        self.stats.commands += 1
        reply = self._reply(cmd)
        if reply == _ERR:
            self.stats.errors += 1
        return reply

    def _reply(self, cmd: str) -> bytes:
        if cmd == "":
            return _OK
        op = cmd[0]
        if op in "OL":
            if self.is_open:
                return _ERR
            self.is_open = True
            self.listen_only = op == "L"
            return _OK
        if op == "C":
            self.is_open = False
            return _OK
        if cmd in _BITRATE_CODES or (op == "s" and len(cmd) == 5):
            if self.is_open:
                return _ERR
            self.bitrate_code = cmd
            return _OK
        if op == "V":
            return f"{self.hardware_version}\r".encode()
        if op == "v":
            return b"vPOSD\r"
        if op == "N":
            return f"{self.serial_number}\r".encode()
        if op == "F":
            return f"F{self.status_flags:02X}\r".encode() if self.is_open else _ERR
        if op in "ZMmX":
            return _OK
        if op in "tTrR":
            return self._host_transmit(cmd)
        return _ERR

    def _host_transmit(self, cmd: str) -> bytes:
        if not self.is_open or self.listen_only:
            return _ERR
        extended = cmd[0] in "TR"
        id_len = 8 if extended else 3
        try:
            frame_id = int(cmd[1 : 1 + id_len], 16)
            dlc = int(cmd[1 + id_len], 16)
            remote = cmd[0] in "rR"
            data = b"" if remote else bytes.fromhex(cmd[2 + id_len : 2 + id_len + 2 * dlc])
        except (ValueError, IndexError):
            return _ERR
        self.host_frames.append(
            can.Message(
                arbitration_id=frame_id,
                is_extended_id=extended,
                is_remote_frame=remote,
                dlc=dlc,
                data=data,
            )
        )
        return b"Z\r" if extended else b"z\r"
