"""Errors of the rosbag backend: both are :class:`hal.errors.ConfigError`, since a missing
bag, topic or field is a mistake in the config, refused in one line before the first tick.
Bad single messages are never raised: they invalidate samples and are counted in
``RosbagBackend.stats``."""

from __future__ import annotations

from hal.errors import ConfigError


class RosbagConfigError(ConfigError):
    """A channel's address, a topic option or the bag itself does not fit the config."""


class BagFileError(RosbagConfigError):
    """The bag cannot be found or read (missing, not a bag, corrupt index or header)."""
