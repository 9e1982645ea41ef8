"""Monotonic time and its mapping to wall time.

Every sample is stamped with ``time.monotonic_ns()`` (integer ns): it never jumps, so
intervals and deadlines are exact. Wall time only labels logs: :class:`WallClock` reads
both clocks once (the daemon at start) and maps every later stamp with that fixed offset,
so an NTP step after start does not bend the recorded time axis.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


def monotonic_ns() -> int:
    """The monotonic clock every sample is stamped with, ns."""
    return time.monotonic_ns()


@dataclass(frozen=True, slots=True)
class WallClock:
    """A fixed monotonic -> wall-time mapping: the two clocks read back to back (the pair
    with the smallest bracket of three tries, so the offset is good to a few us)."""

    monotonic_at_start_ns: int
    wall_at_start_ns: int

    @classmethod
    def capture(cls) -> WallClock:
        best: tuple[int, int, int] | None = None
        for _ in range(3):
            before = time.monotonic_ns()
            wall = time.time_ns()
            after = time.monotonic_ns()
            bracket = after - before
            if best is None or bracket < best[0]:
                best = (bracket, (before + after) // 2, wall)
        assert best is not None
        return cls(monotonic_at_start_ns=best[1], wall_at_start_ns=best[2])

    @property
    def offset_ns(self) -> int:
        """wall_ns - monotonic_ns."""
        return self.wall_at_start_ns - self.monotonic_at_start_ns

    def to_wall_ns(self, t_ns: int) -> int:
        """Map a monotonic stamp (ns) to wall time (ns since the Unix epoch)."""
        return t_ns + self.offset_ns

    def to_monotonic_ns(self, wall_ns: int) -> int:
        """Inverse of :meth:`to_wall_ns`."""
        return wall_ns - self.offset_ns
