"""The tick clock: absolute deadlines ``t0 + k * period`` on the monotonic clock.

:class:`RealtimeTicker` sleeps (asyncio) until each deadline and reports how late it woke.
Deadlines never drift: slot ``k`` is always ``t0 + k * period``, whatever the previous tick
cost. When the loop wakes after one or more later deadlines have already passed, the
slots in between are *missed*: the next tick is the newest slot whose deadline has passed,
and the skipped indices travel with it (:attr:`Tick.missed_slots`) so the daemon records
them; nothing is skipped silently.

:class:`ReplayTicker` produces the same :class:`Tick` stream from given timestamps without
sleeping (the offline mode: a recorded log as fast as it can go).

Note on precision: asyncio's epoll timeout has 1 ms granularity (rounded up), so the
last stretch before each deadline is slept with ``time.sleep`` (nanosleep, no spinning).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

from hal.clock import monotonic_ns

MAX_RECORDED_MISSED = 1000
"""missed slot indices kept in :attr:`TickStats.missed_indices`, the first ones (all are
counted; each missed slot is also in its tick's /daq/timing ``missed_slots``): the summary
shows 1000 at most, and 100 000 kept up to 3.6 MiB on an overloaded robot"""


@dataclass(frozen=True, slots=True)
class Tick:
    """One sampling slot.

    index: slot k, deadline ``t0 + k * period_ns``.
    deadline_ns: the slot's deadline, monotonic ns (the time the HAL is asked for).
    wake_ns: when the sampler actually woke, monotonic ns.
    lateness_ns: ``wake_ns - deadline_ns`` (>= 0).
    stall_ns: lateness against the first slot that was due (equals ``lateness_ns`` unless
        slots were missed): how long the sampling path was really held up.
    missed_slots: slot indices skipped since the previous tick (usually empty).
    late: lateness above the configured tolerance.
    """

    index: int
    deadline_ns: int
    wake_ns: int
    lateness_ns: int
    stall_ns: int
    missed_slots: tuple[int, ...]
    late: bool


@dataclass
class TickStats:
    ticks: int = 0
    late: int = 0
    missed: int = 0
    missed_indices: list[int] = field(default_factory=list)
    max_lateness_ns: int = 0
    max_stall_ns: int = 0

    def record(self, tick: Tick) -> None:
        self.ticks += 1
        if tick.late:
            self.late += 1
        self.record_missed(tick.missed_slots)
        if tick.lateness_ns > self.max_lateness_ns:
            self.max_lateness_ns = tick.lateness_ns
        if tick.stall_ns > self.max_stall_ns:
            self.max_stall_ns = tick.stall_ns

    def record_missed(self, slots: tuple[int, ...]) -> None:
        """Slots that passed without a tick (counted; the first ones kept)."""
        if slots:
            self.missed += len(slots)
            room = MAX_RECORDED_MISSED - len(self.missed_indices)
            if room > 0:
                self.missed_indices.extend(slots[:room])


class RealtimeTicker:
    """Absolute-deadline ticks at ``period_ns`` on the monotonic clock.

    period_ns: 10 ms at 100 Hz.
    late_tolerance_ns: a tick woken later than this is counted late.
    t0_ns: deadline of slot 0 (default: one period after the first :meth:`next_tick`).
    fine_margin_ns: the last stretch before a deadline is slept with ``time.sleep``
        (nanosleep) rather than asyncio, whose timer has 1 ms granularity.
    end_index: the run's slots are 0 .. end_index - 1 (a ``--duration``); a wake after
        the last one returns a Tick with index ``end_index`` that is not counted as a
        tick (its missed slots up to the end are).
    """

    def __init__(
        self,
        period_ns: int,
        late_tolerance_ns: int,
        t0_ns: int | None = None,
        fine_margin_ns: int = 1_500_000,
        end_index: int | None = None,
    ) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.end_index = end_index
        """the run's slots are 0 .. end_index - 1 (None: no end); see :meth:`next_tick`"""
        self.period_ns = period_ns
        self.late_tolerance_ns = late_tolerance_ns
        self.t0_ns = t0_ns
        self.fine_margin_ns = min(fine_margin_ns, period_ns // 2)
        self.stats = TickStats()
        self._next_index = 0

    @property
    def next_index(self) -> int:
        """The slot the next :meth:`next_tick` waits for (at the earliest)."""
        return self._next_index

    def deadline(self, index: int) -> int:
        assert self.t0_ns is not None
        return self.t0_ns + index * self.period_ns

    async def next_tick(self) -> Tick:
        if self.t0_ns is None:
            self.t0_ns = monotonic_ns() + self.period_ns
        due = self._next_index
        deadline = self.deadline(due)
        now = monotonic_ns()
        # Coarse: asyncio (its epoll timeout rounds up to whole ms), stopping short of
        # the deadline; fine: one nanosleep for the rest (blocks the loop < margin, which
        # has nothing else to do then). No spinning.
        if deadline - now > self.fine_margin_ns:
            await asyncio.sleep((deadline - now - self.fine_margin_ns) / 1e9)
        else:
            # behind (or due within the margin): still yield to the loop once, or a daemon
            # late on every tick would never run its signal handlers (SIGTERM ignored
            # until systemd's SIGKILL) nor its other tasks
            await asyncio.sleep(0)
        now = monotonic_ns()
        while now < deadline:
            time.sleep((deadline - now) / 1e9)
            now = monotonic_ns()
        # the newest slot whose deadline has passed
        index = max(due, (now - self.t0_ns) // self.period_ns)
        end = self.end_index
        if end is not None and index >= end:
            # woke after the run's last slot: the slots up to the end were missed, and
            # this wake is no tick (nothing is sampled: the summary and /daq/timing agree)
            missed = tuple(range(due, end))
            self._next_index = end
            self.stats.record_missed(missed)
            return Tick(end, self.deadline(end), now, now - self.deadline(end),
                        now - self.deadline(due), missed, True)  # fmt: skip
        missed = tuple(range(due, index))
        deadline = self.deadline(index)
        lateness = now - deadline
        tick = Tick(
            index=index,
            deadline_ns=deadline,
            wake_ns=now,
            lateness_ns=lateness,
            stall_ns=now - self.deadline(due),
            missed_slots=missed,
            late=lateness > self.late_tolerance_ns,
        )
        self._next_index = index + 1
        self.stats.record(tick)
        return tick

    def slots_due(self, now_ns: int | None = None) -> int:
        """How many slots are due but not yet ticked (0 while on time)."""
        if self.t0_ns is None:
            return 0
        now = monotonic_ns() if now_ns is None else now_ns
        return max(0, (now - self.t0_ns) // self.period_ns + 1 - self._next_index)


class ReplayTicker:
    """Ticks at given monotonic timestamps, without sleeping (offline mode).

    Slot indices are ``round((t - t0) / period)``; a gap in the timestamps larger than one
    period shows up as missed slots, exactly as a stall would live.
    """

    def __init__(self, times_ns: Iterable[int], period_ns: int, late_tolerance_ns: int = 0):
        self.period_ns = period_ns
        self.late_tolerance_ns = late_tolerance_ns
        self.stats = TickStats()
        self._times: Iterator[int] = iter(times_ns)
        self.t0_ns: int | None = None
        self._next_index = 0

    @property
    def next_index(self) -> int:
        return self._next_index

    async def next_tick(self) -> Tick:
        tick = self.next_tick_sync()
        await asyncio.sleep(0)  # let signal handlers and other tasks run
        return tick

    def next_tick_sync(self) -> Tick:
        """The next tick; raises StopIteration at the end of the timestamps."""
        t_ns = next(self._times)
        if self.t0_ns is None:
            self.t0_ns = t_ns
        index = max(self._next_index, round((t_ns - self.t0_ns) / self.period_ns))
        missed = tuple(range(self._next_index, index))
        tick = Tick(index, t_ns, t_ns, 0, 0, missed, False)
        self._next_index = index + 1
        self.stats.record(tick)
        return tick


def uniform_times(t0_ns: int, period_ns: int, count: int) -> Iterator[int]:
    """``count`` timestamps ``t0 + k * period`` (offline runs of a simulated backend)."""
    for k in range(count):
        yield t0_ns + k * period_ns


def cpu_seconds() -> float:
    """Process CPU time (user + system), s."""
    return time.process_time()


class LatenessHistogram:
    """Constant-memory histogram of tick lateness: ``bin_ns`` bins up to ``max_ns`` (and
    one overflow bin), so a week-long run costs the same memory as a minute."""

    def __init__(self, bin_ns: int = 10_000, max_ns: int = 200_000_000) -> None:
        self.bin_ns = bin_ns
        self.bins = [0] * (max_ns // bin_ns + 1)
        self.count = 0
        self.max_ns = 0
        self.sum_ns = 0

    def add(self, lateness_ns: int) -> None:
        index = min(lateness_ns // self.bin_ns, len(self.bins) - 1)
        self.bins[max(index, 0)] += 1
        self.count += 1
        self.sum_ns += lateness_ns
        if lateness_ns > self.max_ns:
            self.max_ns = lateness_ns

    def percentile_ns(self, q: float) -> int:
        """Upper edge of the bin holding the q-th percentile (0 <= q <= 100)."""
        if self.count == 0:
            return 0
        target = q / 100.0 * self.count
        running = 0
        for index, n in enumerate(self.bins):
            running += n
            if running >= target and n:
                return min((index + 1) * self.bin_ns, self.max_ns)
        return self.max_ns
