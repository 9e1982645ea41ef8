"""``posd fleet``'s errors: user mistakes get a one-line message naming what and where,
exit status 2, never a traceback. A bad *log* is no error: it is a row of the table with
its ``error`` (:mod:`services.fleet.scan`)."""

from __future__ import annotations


class FleetError(Exception):
    """Base of the fleet tools' errors; the message names the input, option or file."""


class FleetInputError(FleetError):
    """A scan's inputs: no such file or directory, a glob that matches nothing, a bad
    ``--config``."""


class FleetTableError(FleetError):
    """A table that cannot be read (``--resume``, ``report``) or lacks the columns posd
    writes."""


class FleetOutputError(FleetError):
    """An output file or directory cannot be written."""


class FleetClusterError(FleetError):
    """The Dask scheduler cannot be reached, or the cluster cannot be started."""
