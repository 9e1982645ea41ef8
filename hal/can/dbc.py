"""DBC files (cantools) and the signal specs the CAN backend decodes.

A channel's ``address`` names a signal as ``"MESSAGE.SIGNAL"`` (message by name, or by
frame ID in hex/decimal: ``"0xAA.WHEEL_SPEED_RL"``). The DBC gives the raw integer's bit
field and its scaling ``physical = raw * factor + offset``; :meth:`SignalSpec.calibration`
is that scaling as a :class:`hal.calibration.LinearCalibration` (the same float operations
as cantools' scaled decode, so the two agree exactly).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cantools
import cantools.database
from cantools.database.can import Database, Message, Signal
from cantools.database.errors import UnsupportedDatabaseFormatError

from hal.calibration import LinearCalibration
from hal.can import POSD_MCU_DBC
from hal.can.errors import CanConfigError

PACKAGE_PREFIX = "package:"
"""``dbc = "package:posd_mcu.dbc"`` names a DBC shipped inside :mod:`hal.can`."""

_PROJECT_ROOT = Path(__file__).resolve().parents[2]


def resolve_data_path(spec: str | Path, what: str = "file") -> Path:
    """An absolute path, or a relative one tried against the working directory and then
    the project root. Raises :class:`CanConfigError` naming both tries."""
    path = Path(str(spec)).expanduser()
    candidates = [path] if path.is_absolute() else [Path.cwd() / path, _PROJECT_ROOT / path]
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
    tried = ", ".join(str(c) for c in candidates)
    raise CanConfigError(f"{what} {str(spec)!r}: file not found (tried {tried})")


def resolve_dbc_path(spec: str | Path) -> Path:
    """Find a DBC: ``package:NAME`` (shipped in hal/can), an absolute path, or a relative
    path tried against the working directory and then the project root (so
    ``../shared/data/comma2k19/toyota_2017.dbc`` works from a checkout)."""
    text = str(spec)
    if text.startswith(PACKAGE_PREFIX):
        path = POSD_MCU_DBC.with_name(text[len(PACKAGE_PREFIX) :])
        if not path.is_file():
            raise CanConfigError(f"DBC {text!r}: no such file shipped in hal/can ({path})")
        return path
    return resolve_data_path(text, "DBC")


def load_dbc(spec: str | Path) -> Database:
    """Load a DBC with cantools (``strict=False``: real-world DBCs such as opendbc's have
    overlapping multiplexed signals). Raises :class:`CanConfigError` naming the file."""
    path = resolve_dbc_path(spec)
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=False)
    except (OSError, UnsupportedDatabaseFormatError, ValueError) as exc:
        raise CanConfigError(f"DBC {path}: cannot parse: {exc}") from exc
    if not isinstance(db, Database):
        raise CanConfigError(f"DBC {path}: not a CAN database")
    return db


def find_message(db: Database, name_or_id: str) -> Message:
    """A message by name, or by frame ID (``0xAA`` or ``170``)."""
    with contextlib.suppress(KeyError):
        return db.get_message_by_name(name_or_id)
    with contextlib.suppress(KeyError, ValueError):  # not a frame ID, or not in the DBC
        return db.get_message_by_frame_id(int(name_or_id, 0))
    known = ", ".join(sorted(m.name for m in db.messages)[:20])
    raise CanConfigError(f"message {name_or_id!r} is not in the DBC (known: {known}, ...)")


def find_signal(message: Message, name: str) -> Signal:
    try:
        return message.get_signal_by_name(name)
    except KeyError:
        known = ", ".join(s.name for s in message.signals)
        raise CanConfigError(
            f"signal {name!r} is not in message {message.name} (signals: {known})"
        ) from None


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One DBC signal as the backend uses it.

    frame_id / message / signal: where it is. bits / signed: the raw integer's width and
    sign. factor / offset / unit: the DBC scaling.
    """

    frame_id: int
    message: str
    signal: str
    bits: int
    signed: bool
    factor: float
    offset: float
    unit: str
    raw_min: int
    raw_max: int

    @property
    def address(self) -> str:
        return f"{self.message}.{self.signal}"

    @property
    def calibration(self) -> LinearCalibration:
        """The DBC scaling, raw -> DBC unit (``raw * factor + offset``)."""
        return LinearCalibration(scale=self.factor, offset=self.offset, unit=self.unit)


def signal_spec(db: Database, address: str) -> SignalSpec:
    """Resolve ``"MESSAGE.SIGNAL"`` against a DBC."""
    message_part, sep, signal_part = address.rpartition(".")
    if not sep or not message_part or not signal_part:
        raise CanConfigError(f"signal address {address!r} must be 'MESSAGE.SIGNAL'")
    message = find_message(db, message_part)
    signal = find_signal(message, signal_part)
    return spec_of(message, signal)


def spec_of(message: Message, signal: Signal) -> SignalSpec:
    bits = int(signal.length)
    signed = bool(signal.is_signed)
    raw_min = -(1 << (bits - 1)) if signed else 0
    raw_max = (1 << (bits - 1)) - 1 if signed else (1 << bits) - 1
    factor: Any = signal.scale
    offset: Any = signal.offset
    return SignalSpec(
        frame_id=int(message.frame_id),
        message=str(message.name),
        signal=str(signal.name),
        bits=bits,
        signed=signed,
        factor=float(factor),
        offset=float(offset),
        unit=str(signal.unit or ""),
        raw_min=raw_min,
        raw_max=raw_max,
    )
