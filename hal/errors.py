"""Exception tree of :mod:`hal`, rooted in :class:`HalError`; driver errors (OSError,
can.CanError, ...) are wrapped with ``raise ... from exc``."""


class HalError(Exception):
    """Base of every error raised by :mod:`hal`."""


class ConfigError(HalError, ValueError):
    """A channel, role or backend configuration is invalid."""


class BackendNotFoundError(HalError, LookupError):
    """No backend is registered under the requested name."""


class DeviceError(HalError, OSError):
    """The device (register window, port, bus) cannot be opened or accessed."""


class ReadTimeoutError(HalError, TimeoutError):
    """A raw read did not complete within its timeout."""


class DeviceLostError(DeviceError):
    """The device went away while open (unplugged card, bus gone for good).

    The only error that :meth:`hal.base.Backend.read_all` lets through: every other
    failing raw read becomes an invalid sample with its reason."""


class BackendClosedError(HalError):
    """A backend or channel was used before :meth:`open` or after :meth:`close`."""


class DecodeError(HalError, ValueError):
    """A raw value could not be decoded (bad frame, impossible code, torn register read)."""


class SequenceGapError(HalError):
    """A sequence counter skipped values: frames were lost between two reads."""


class AlignmentError(DeviceError):
    """A register access is not naturally aligned for its width."""


class WindowTooSmallError(DeviceError):
    """The mapped register window is smaller than the register map needs."""


class DeviceIdentityError(DeviceError):
    """The ID/version register did not read what the configuration expects."""
