"""A one-line progress bar with rate and ETA on stderr, for the long commands (``posd
replay``, ``export``, ``plot``): shown on a terminal by default, elsewhere with
``--progress``. Called as ``bar(done, total)`` in any unit (bytes of a log read, ticks),
redrawn at most ten times a second."""

from __future__ import annotations

import sys
import time
from typing import TextIO

WIDTH = 30


def wanted(flag: bool, stream: TextIO | None = None) -> bool:
    """Show the bar: asked for (``--progress``), or stderr is a terminal."""
    return flag or (stream or sys.stderr).isatty()


class ProgressBar:
    """``label [#####.....]  42.0% 12.3/29.3 MB  8.1 MB/s  ETA 0:02``."""

    def __init__(self, label: str, unit: str = "MB", scale: float = 1e6) -> None:
        self.label = label
        self.unit = unit
        self.scale = scale
        self._started = time.monotonic()
        self._drawn = 0.0
        self._total = 0

    def __call__(self, done: int, total: int) -> None:
        self._total = total
        now = time.monotonic()
        if now - self._drawn < 0.1 and done < total:
            return
        self._drawn = now
        frac = min(done / total, 1.0) if total else 1.0
        filled = int(WIDTH * frac)
        elapsed = max(now - self._started, 1e-9)
        rate = done / elapsed
        eta = (total - done) / rate if rate > 0 and done < total else 0.0
        minutes, seconds = divmod(round(eta), 60)
        sys.stderr.write(
            f"\r{self.label} [{'#' * filled}{'.' * (WIDTH - filled)}] {100 * frac:5.1f}% "
            f"{done / self.scale:.1f}/{total / self.scale:.1f} {self.unit}  "
            f"{rate / self.scale:.1f} {self.unit}/s  ETA {minutes}:{seconds:02d}"
        )
        sys.stderr.flush()

    def finish(self, completed: bool = True) -> None:
        """End the line (at 100 % when ``completed``: a log's last bytes are its footer,
        not messages, so the reader stops short of the total)."""
        if completed:
            self._drawn = 0.0
            self(self._total, self._total)
        sys.stderr.write("\n")
        sys.stderr.flush()
