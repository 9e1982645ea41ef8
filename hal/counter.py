"""Counter roll-over unwrapping with jump detection and recovery.

Between two reads the step of a ``bits``-wide counter is taken modulo ``2**bits`` as a
signed value and added to a signed 64-bit cumulative count (0 at the first read): exact
while the true step stays below half the range. A step is refused as a ``counter_jump``
(the count holds its last good value) when its magnitude exceeds ``max_jump_counts``
(default and cap ``2**(bits-1) - 1``: a larger step cannot be told from a roll-over the
other way), when it implies a speed above ``max_speed_mps`` since the last good read
(``ceil(max_speed_mps * dt / metres_per_count) + 1`` counts), or when it would overflow
the 64-bit count (only with very wide counters).

Recovery (the state never wedges): a refused value is kept as a *suspect*. If the next
step is plausible from the last good value, the jump was a glitch (a torn read, a noise
pulse) and counting goes on; if it is plausible only from the suspect, the counter really
moved to a new base (a reset, a re-powered card) and the count re-bases on the suspect
without the jump itself. Either way exactly one sample is lost per glitch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.errors import ConfigError

INT64_MIN = -(1 << 63)
INT64_MAX = (1 << 63) - 1


@dataclass(frozen=True, slots=True)
class UnwrapResult:
    """count: cumulative count after this read (held at the last good value on a jump).
    ok: False when the step was refused. step: the signed step taken (0 when refused).
    detail: why it was refused ("" when ok)."""

    count: int
    ok: bool
    step: int
    detail: str = ""


class CounterUnwrapper:
    """Unwraps a ``bits``-wide up/down counter into a signed cumulative count."""

    __slots__ = (
        "_good_raw",
        "_good_t_ns",
        "_half",
        "_jump_limit",
        "_max_counts_per_ns",
        "_modulus",
        "_sign",
        "_suspect_raw",
        "_suspect_t_ns",
        "bits",
        "count",
    )

    def __init__(
        self,
        bits: int,
        *,
        max_jump_counts: int | None = None,
        max_speed_mps: float | None = None,
        metres_per_count: float = 1.0,
        invert: bool = False,
    ) -> None:
        if not 2 <= bits <= 64:
            raise ConfigError(f"counter bits must be 2..64, got {bits}")
        self.bits = bits
        self._modulus = 1 << bits
        self._half = 1 << (bits - 1)
        limit = self._half - 1
        if max_jump_counts is not None:
            if max_jump_counts <= 0:
                raise ConfigError(f"max_jump_counts must be > 0, got {max_jump_counts}")
            limit = min(limit, max_jump_counts)
        self._jump_limit = limit
        if max_speed_mps is not None:
            if not (max_speed_mps > 0.0 and metres_per_count > 0.0):
                raise ConfigError("max_speed_mps and metres_per_count must be > 0")
            self._max_counts_per_ns: float | None = max_speed_mps / metres_per_count * 1e-9
        else:
            self._max_counts_per_ns = None
        self._sign = -1 if invert else 1
        self.count = 0
        self._good_raw: int | None = None
        self._good_t_ns = 0
        self._suspect_raw: int | None = None
        self._suspect_t_ns = 0

    def reset(self) -> None:
        """Forget everything: the next read starts a new count at 0."""
        self.count = 0
        self._good_raw = None
        self._suspect_raw = None

    def _step(self, raw: int, ref: int) -> int:
        step = (raw - ref) % self._modulus
        if step >= self._half:
            step -= self._modulus
        return step * self._sign

    def _limit(self, dt_ns: int) -> int:
        if self._max_counts_per_ns is None:
            return self._jump_limit
        by_speed = math.ceil(self._max_counts_per_ns * max(dt_ns, 0) - 1e-6) + 1
        return min(self._jump_limit, by_speed)

    def update(self, raw: int, t_ns: int) -> UnwrapResult:
        """Take one raw value (``0 <= raw < 2**bits``) read at ``t_ns``."""
        if not 0 <= raw < self._modulus:
            raise ValueError(f"raw count {raw} is outside the {self.bits}-bit range")
        if self._good_raw is None:
            self._good_raw = raw
            self._good_t_ns = t_ns
            return UnwrapResult(self.count, True, 0)
        step = self._step(raw, self._good_raw)
        limit = self._limit(t_ns - self._good_t_ns)
        if abs(step) <= limit:
            return self._accept(raw, t_ns, step)
        if self._suspect_raw is not None:
            from_suspect = self._step(raw, self._suspect_raw)
            if abs(from_suspect) <= self._limit(t_ns - self._suspect_t_ns):
                # The counter stayed at its new base: re-base without the jump itself.
                return self._accept(raw, t_ns, from_suspect)
        self._suspect_raw = raw
        self._suspect_t_ns = t_ns
        return UnwrapResult(
            self.count,
            False,
            0,
            f"step of {step:+d} counts (raw {self._good_raw} -> {raw}) exceeds the limit "
            f"of {limit} counts",
        )

    def _accept(self, raw: int, t_ns: int, step: int) -> UnwrapResult:
        if not INT64_MIN <= self.count + step <= INT64_MAX:
            return UnwrapResult(
                self.count,
                False,
                0,
                f"step of {step:+d} counts would overflow the signed 64-bit cumulative count",
            )
        self.count += step
        self._good_raw = raw
        self._good_t_ns = t_ns
        self._suspect_raw = None
        return UnwrapResult(self.count, True, step)
