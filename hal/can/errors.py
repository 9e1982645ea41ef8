"""Errors of the CAN bridge (:mod:`hal.can`). Frame-level problems are never raised out of
the backend (they are counted in ``CanBackend.stats`` and turn samples invalid); these
classes name them where a caller wants an exception (the decoder)."""

from __future__ import annotations

from hal.errors import ConfigError, DecodeError, DeviceError


class CanConfigError(ConfigError):
    """A DBC file or a channel's signal mapping is unusable (missing file, unknown
    message or signal, a channel's bits/sign disagreeing with the DBC)."""


class FrameError(DecodeError):
    """A received frame cannot be decoded. ``condition`` is the counted stat name."""

    condition = "decode_error"

    def __init__(self, message: str, *, frame_id: int | None = None) -> None:
        super().__init__(message)
        self.frame_id = frame_id


class UnknownFrameError(FrameError):
    """The frame's ID is not in the DBC."""

    condition = "unknown_id"


class WrongLengthError(FrameError):
    """The frame's data length (or DLC) differs from the DBC message length."""

    condition = "wrong_dlc"


class BusError(DeviceError):
    """The CAN bus or its adapter failed (driver exception, bus-off); the backend closes
    the bus and reconnects with backoff."""
