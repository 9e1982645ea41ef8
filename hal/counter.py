"""Counter roll-over unwrapping with jump and spike detection and recovery.

Between two reads the step of a ``bits``-wide counter is taken modulo ``2**bits`` as a
signed value and added to a signed 64-bit cumulative count (0 at the first read): exact
while the true step stays below half the range. A step is refused as a ``counter_jump``
(the count holds its last good value) when its magnitude exceeds ``max_jump_counts``
(default and cap ``2**(bits-1) - 1``: a larger step cannot be told from a roll-over the
other way), when it implies a speed above ``max_speed_mps`` since the last good read
(``ceil(max_speed_mps * dt / metres_per_count) + 1`` counts), or when it would overflow
the 64-bit count (only with very wide counters).

**Spike test** (``max_accel_mps2``; the HAL's counter channels use
:data:`MAX_WHEEL_ACCEL_MPS2`): a step inside those limits is still refused as a
``counter_jump`` when it is implausible *relative to its neighbours*: it departs from
what the wheel's recent speed predicts by more than any real wheel motion can. With the
recent speed v taken from the last accepted step (``n`` counts over ``dt_ref``, i.e.
the speed at that step's midpoint ``t_mid``) and the new step spanning ``t_a .. t_b``,
a wheel whose tread accelerates at most ``A`` m/s^2 travels

    v * (t_b - t_a)  +-  A / 2 * ((t_b - t_mid)^2 - (t_a - t_mid)^2) * counts_per_metre

counts. Every read is within 1 count of the true position (rounding, or an encoder
sitting on an edge and flickering by one count), so each count difference carries +-2
counts: ``2 * (1 + (t_b - t_a) / dt_ref)`` counts more; and every stamp is within 1 ms
of its count's latch (:data:`STAMP_ERROR_NS`: a frame stamped on arrival, a latch
stamped after a scheduling delay), which moves the prediction by up to
``|v| * 2 ms * (1 + (t_b - t_a) / dt_ref)``. For equal sample periods T the bound is

    A * T^2 * counts_per_metre + 4 + |v| * 4 ms * counts_per_metre   counts:

with the HAL's A = 10 g (:data:`MAX_WHEEL_ACCEL_MPS2`), T = 10 ms and the virtual
robot's 9 646 counts/m (2 000 counts per turn of a 33 mm wheel), 95 + 4 = 99 counts
(10 mm off within one sample: about 1 m/s gained and lost again) plus 39 per m/s of the
recent speed (137 at 1 m/s), against 484 for the 5 m/s speed limit. A step is refused only
when it breaks the bound both as timed (the reads' stamps ``t_ns``: reads at irregular
times) and per read (the same period for every read: a counter latched on a regular
clock but stamped irregularly). Not tested: a read with the same ``t_ns`` as the last
good one (a bus value held between frames), the first step after the first read or
:meth:`CounterUnwrapper.reset` (no recent speed yet), and a step after one of 0 counts
(the wheel stood, or its encoder stopped counting while it turned, which the counter
cannot tell: when such an encoder resumes, its first step is the wheel's speed). A spike
too small to refuse is taken; the read after it, back on the speed before it, is then
not blamed for it.

The decision is made on the sample itself, from the recent speed, with no delay: a step
beyond the bound cannot be real motion, so the sample is invalid at once and its counts
do not enter the count. The next read tells what it was (below).

Recovery (the state never wedges): a refused value is kept as a *suspect*. Without the
spike test: if the next step is plausible from the last good value, the jump was a glitch
(a torn read, a noise pulse) and counting goes on; if it is plausible only from the
suspect, the counter really moved to a new base (a reset, a re-powered card) and the
count re-bases on the suspect without the jump itself. With it, the same two hypotheses
are judged by the recent speed: *glitch* (the read is back where the speed predicts from
the last good value: the spike reversed) or *re-base* (the read continues from the
suspect at the recent speed: an offset that stays), whichever fits closer within its
bound; if neither fits but the counter now runs on steadily from the suspect (a speed
change beyond A, e.g. an encoder that resumes counting after it stopped), the travel is
taken from the last good value, so no count is lost; otherwise the read is refused too
and becomes the suspect. Either way one sample is invalid per glitch, and the count stays
continuous: a glitch's counts never enter it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from hal.errors import ConfigError

INT64_MIN = -(1 << 63)
INT64_MAX = (1 << 63) - 1

_BACK = "back"
"""what the spike test says of a read back on the speed before a spike it took"""

MAX_WHEEL_ACCEL_MPS2 = 10.0 * 9.80665
"""The fastest a wheel's tread speed can change, m/s^2, for the spike test of the HAL's
counter channels: 10 g. A tyre on the ground is held to about 1 g by friction (a
vehicle's hardest brake or launch); a wheel that loses grip (spin-up, lock-up) or rolls
over a bump changes its speed faster for a moment (the virtual robot's sharpest wheel
transient, a 5 mm bump within 20 ms or a 20 % slip burst at 1.3 m/s, is about 25 m/s^2
for one sample). Ten times the friction limit leaves all of these real motions well
inside the bound."""

READ_ERROR_COUNTS = 1
"""How far one read may be from the true position, counts: rounding to whole counts, or
an encoder on an edge flickering by one count."""

STAMP_ERROR_NS = 1_000_000
"""How far a read's ``t_ns`` may be from the instant its count was latched, ns: 1 ms (a
bus frame stamped on arrival, a latch stamped after an OS scheduling delay)."""


@dataclass(frozen=True, slots=True)
class UnwrapResult:
    """count: cumulative count after this read (held at the last good value on a jump).
    ok: False when the step was refused. step: the signed step taken (0 when refused).
    detail: why it was refused ("" when ok)."""

    count: int
    ok: bool
    step: int
    detail: str = ""


class _Step(NamedTuple):
    """An accepted (or suspect) step: ``counts`` over ``t0_ns .. t1_ns`` and ``reads``
    reads. (A named tuple: one is built per accepted read, every tick per counter, and a
    frozen dataclass costs ~1.0 us to build against ~0.3 us.)"""

    counts: int
    t0_ns: int
    t1_ns: int
    reads: int = 1


class CounterUnwrapper:
    """Unwraps a ``bits``-wide up/down counter into a signed cumulative count."""

    __slots__ = (
        "_accel",
        "_good_raw",
        "_good_t_ns",
        "_half",
        "_jump_limit",
        "_max_counts_per_ns",
        "_modulus",
        "_prev_ref",
        "_ref",
        "_sign",
        "_suspect_detail",
        "_suspect_raw",
        "_suspect_step",
        "_suspect_t_ns",
        "bits",
        "count",
        "max_accel_mps2",
    )

    def __init__(
        self,
        bits: int,
        *,
        max_jump_counts: int | None = None,
        max_speed_mps: float | None = None,
        max_accel_mps2: float | None = None,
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
        self.max_accel_mps2 = max_accel_mps2
        if max_accel_mps2 is not None:
            if not (max_accel_mps2 > 0.0 and math.isfinite(max_accel_mps2)):
                raise ConfigError(f"max_accel_mps2 must be finite and > 0, got {max_accel_mps2}")
            if not (metres_per_count > 0.0 and math.isfinite(metres_per_count)):
                raise ConfigError("metres_per_count must be finite and > 0")
            # counts per ns^2
            self._accel: float | None = max_accel_mps2 / metres_per_count * 1e-18
        else:
            self._accel = None
        self._sign = -1 if invert else 1
        self.count = 0
        self._good_raw: int | None = None
        self._good_t_ns = 0
        self._suspect_raw: int | None = None
        self._suspect_t_ns = 0
        self._suspect_step: _Step | None = None
        self._suspect_detail = ""
        self._ref: _Step | None = None
        self._prev_ref: _Step | None = None

    def reset(self) -> None:
        """Forget everything: the next read starts a new count at 0."""
        self.count = 0
        self._good_raw = None
        self._suspect_raw = None
        self._suspect_step = None
        self._ref = None
        self._prev_ref = None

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

    # -- spike test ---------------------------------------------------------------------

    def _timed(self, ref: _Step, t_a: int, t_b: int) -> tuple[float, float]:
        """(predicted step, bound) over ``t_a .. t_b`` from the speed of ``ref``."""
        assert self._accel is not None
        ref_dt = ref.t1_ns - ref.t0_ns
        span = t_b - t_a
        mid = 0.5 * (ref.t0_ns + ref.t1_ns)
        accel = 0.5 * self._accel * ((t_b - mid) ** 2 - (t_a - mid) ** 2)
        ratio = span / ref_dt
        read = 2 * READ_ERROR_COUNTS * (1.0 + ratio)
        stamps = abs(ref.counts) / ref_dt * 2 * STAMP_ERROR_NS * (1.0 + ratio)
        return ref.counts * ratio, accel + read + stamps

    def _per_read(self, ref: _Step, span_ns: int) -> tuple[float, float]:
        """(predicted step, bound) for one read, as if every read were one period apart
        (the period: the longer of the new span and the reference's per read)."""
        assert self._accel is not None
        period = max(span_ns, (ref.t1_ns - ref.t0_ns) / ref.reads)
        accel = self._accel * period * period
        read = 2 * READ_ERROR_COUNTS * (1.0 + 1.0 / ref.reads)
        return ref.counts / ref.reads, accel + read

    def _fits(self, ref: _Step | None, step: int, t_a: int, t_b: int) -> float | None:
        """How far (counts) ``step`` over ``t_a .. t_b`` is from the speed of ``ref`` when
        within the bound, else None (also None without a usable reference)."""
        if ref is None or t_b <= t_a:
            return None
        pred, bound = self._timed(ref, t_a, t_b)
        off = abs(step - pred)
        return off if off <= bound else None

    def _spike(self, step: int, raw: int, t_ns: int) -> str:
        """Why ``step`` (in the limits) is a spike, or "" when real motion can make it."""
        ref = self._ref
        t_a = self._good_t_ns
        if self._accel is None or ref is None or ref.counts == 0 or t_ns <= t_a:
            # (a counter that read no motion may be an encoder that stopped counting
            # while its wheel turned: when it resumes, its step is the wheel's speed)
            return ""
        pred, bound = self._timed(ref, t_a, t_ns)
        if abs(step - pred) <= bound:
            return ""
        pred_read, bound_read = self._per_read(ref, t_ns - t_a)
        if abs(step - pred_read) <= bound_read:
            return ""
        prev = self._prev_ref
        if prev is not None:
            # the last accepted read may itself have been a spike too small to refuse:
            # then this read is back on the speed before it, and that read is the outlier
            back = self._fits(prev, ref.counts + step, ref.t0_ns, t_ns)
            pred_last, _ = self._timed(prev, ref.t0_ns, ref.t1_ns)
            if back is not None and back < abs(ref.counts - pred_last):
                return _BACK
        return (
            f"step of {step:+d} counts (raw {self._good_raw} -> {raw}) in "
            f"{(t_ns - t_a) / 1e6:.1f} ms is {step - pred:+.0f} counts off the {pred:+.0f} "
            f"its recent speed predicts; a wheel accelerating at "
            f"{self.max_accel_mps2:.0f} m/s^2 ends at most {bound:.0f} counts off (spike)"
        )

    # -- reading ------------------------------------------------------------------------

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
        detail = ""
        if self._suspect_raw is not None:
            result = self._resolve(raw, t_ns, step, limit)
            if result is not None:
                return result
        elif abs(step) <= limit:
            detail = self._spike(step, raw, t_ns)
            if detail is _BACK:
                # the recent speed is the one before the outlier, across it
                ref = self._ref
                prev = self._prev_ref
                assert ref is not None
                result = self._accept(raw, t_ns, step, self._good_t_ns)
                if result.ok:
                    self._ref = _Step(ref.counts + step, ref.t0_ns, t_ns, 2)
                    self._prev_ref = prev
                return result
            if not detail:
                return self._accept(raw, t_ns, step, self._good_t_ns)
        return self._refuse(raw, t_ns, step, limit, detail)

    def _resolve(self, raw: int, t_ns: int, step: int, limit: int) -> UnwrapResult | None:
        """A read after a refused one: the accepted result, or None to refuse it too."""
        suspect_raw = self._suspect_raw
        assert suspect_raw is not None
        suspect_t = self._suspect_t_ns
        from_suspect = self._step(raw, suspect_raw)
        good_ok = abs(step) <= limit
        suspect_ok = abs(from_suspect) <= self._limit(t_ns - suspect_t)
        if self._accel is None or self._ref is None:
            if good_ok:
                return self._accept(raw, t_ns, step, self._good_t_ns)
            if suspect_ok:
                # The counter stayed at its new base: re-base without the jump itself.
                return self._accept(raw, t_ns, from_suspect, suspect_t)
            return None
        ref = self._ref
        inf = math.inf
        glitch = self._fits(ref, step, self._good_t_ns, t_ns) if good_ok else None
        rebase = self._fits(ref, from_suspect, suspect_t, t_ns) if suspect_ok else None
        steady = self._fits(self._suspect_step, from_suspect, suspect_t, t_ns)
        if steady is not None and not (good_ok or suspect_ok):
            steady = None
        best = min(
            (glitch if glitch is not None else inf, 0),
            (rebase if rebase is not None else inf, 1),
            (steady if steady is not None else inf, 2),
        )
        if best[0] == inf:
            return None
        if best[1] == 0:
            # back where the recent speed predicts from the last good value: a spike
            # that reversed; its counts never entered the count
            return self._accept(raw, t_ns, step, self._good_t_ns)
        if best[1] == 2 and good_ok:
            # running on from the suspect at its own, new speed: real travel (a speed
            # change beyond the bound, e.g. an encoder that resumes counting), all kept
            return self._accept(raw, t_ns, step, self._good_t_ns, from_suspect, suspect_t)
        # on from the suspect at the recent speed: an offset that stays, re-based without
        # the jump itself
        return self._accept(raw, t_ns, from_suspect, suspect_t)

    def _refuse(self, raw: int, t_ns: int, step: int, limit: int, detail: str) -> UnwrapResult:
        previous_raw = self._suspect_raw if self._suspect_raw is not None else self._good_raw
        previous_t = self._suspect_t_ns if self._suspect_raw is not None else self._good_t_ns
        assert previous_raw is not None
        if t_ns > previous_t:
            self._suspect_step = _Step(self._step(raw, previous_raw), previous_t, t_ns)
        elif raw != previous_raw:
            self._suspect_step = None
        self._suspect_raw = raw
        self._suspect_t_ns = t_ns
        if not detail:
            if abs(step) > limit:
                detail = (
                    f"step of {step:+d} counts (raw {self._good_raw} -> {raw}) exceeds the "
                    f"limit of {limit} counts"
                )
            elif raw == previous_raw and t_ns == previous_t:
                detail = self._suspect_detail  # the refused value, held (a bus frame)
            else:
                detail = (
                    f"step of {step:+d} counts (raw {self._good_raw} -> {raw}) after a refused "
                    f"read: neither back on its recent speed nor running on from the refused "
                    f"read (spike)"
                )
        self._suspect_detail = detail
        return UnwrapResult(self.count, False, 0, detail)

    def _accept(
        self,
        raw: int,
        t_ns: int,
        step: int,
        t0_ns: int,
        ref_counts: int | None = None,
        ref_t0_ns: int | None = None,
    ) -> UnwrapResult:
        """Take ``step`` (from the read at ``t0_ns``); the recent speed becomes that step's
        (or ``ref_counts`` from ``ref_t0_ns``, when given)."""
        if not INT64_MIN <= self.count + step <= INT64_MAX:
            return UnwrapResult(
                self.count,
                False,
                0,
                f"step of {step:+d} counts would overflow the signed 64-bit cumulative count",
            )
        self.count += step
        if ref_counts is None or ref_t0_ns is None:
            ref_counts, ref_t0_ns = step, t0_ns
        if t_ns > ref_t0_ns:
            reads = 2 if ref_t0_ns == self._good_t_ns and self._suspect_raw is not None else 1
            old = self._ref
            self._prev_ref = old if old is not None and old.t1_ns == ref_t0_ns else None
            self._ref = _Step(ref_counts, ref_t0_ns, t_ns, reads)
        self._good_raw = raw
        self._good_t_ns = t_ns
        self._suspect_raw = None
        self._suspect_step = None
        return UnwrapResult(self.count, True, step)
