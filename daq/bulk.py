"""The pipeline's sensor stage on a block of ticks at once: recorded samples as numpy
arrays per channel -> the :class:`~fusion.types.SensorFrame` of every tick, as
:meth:`daq.pipeline.Pipeline.process` builds them one tick at a time, bit for bit.

``posd replay`` (without an output file) steps the estimators on these frames
(:meth:`Pipeline.process_frame`); a tick's sensor stage is arithmetic on that tick's
samples but for three carried values, which are carried here too: the prefilters (one
:func:`scipy.signal.sosfilt` per block and channel, :meth:`ButterworthPrefilter.
filter_block`, the same operations in the same order as its per-sample step), the
counters' last travel, and a bus wheel speed held from frame to frame. The rules are the
pipeline's: a sample counts when valid, not older than ``stale_after_ns`` at its tick
and finite; a counter's distance is its travel's increment (0 after a reset); a bus
speed is integrated over the tick from the previous frame's speed; the gyro and the
accelerometer hold their last filtered value while invalid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from daq.pipeline import Pipeline
from fusion.types import SensorFrame
from hal.types import ChannelKind, Role

_WHEELS = (Role.LEFT_WHEEL, Role.RIGHT_WHEEL)
_FILTERED = (Role.YAW_RATE, Role.ACCEL_X, Role.ACCEL_Y)
_ROLES: dict[object, Role] = {r.value: r for r in Role}
_COUNTER = ChannelKind.COUNTER
"""looked up once: on Python 3.11 an enum member is an attribute lookup through its
class (~0.15 us), and :meth:`TickBlock.add` runs for every recorded sample"""


@dataclass
class RoleColumns:
    """One role's samples in a block: the block's tick position of each, and its fields."""

    kind: ChannelKind
    pos: list[int] = field(default_factory=list)
    value: list[float | None] = field(default_factory=list)
    t_ns: list[int] = field(default_factory=list)
    valid: list[bool] = field(default_factory=list)


@dataclass
class TickBlock:
    """Consecutive ticks: their times (ns, monotonic), whether the counters are reset
    before each (a recorded device reopen), and the samples per role."""

    t_ns: list[int] = field(default_factory=list)
    reset: list[bool] = field(default_factory=list)
    roles: dict[Role, RoleColumns] = field(default_factory=dict)

    def add(self, pos: int, counter: bool, message: dict[str, Any]) -> None:
        """A recorded ``/raw/counter/*`` (``counter``) or ``/raw/adc|code/*`` message
        of the block's tick ``pos`` (raises KeyError or ValueError for another)."""
        role = _ROLES.get(message["role"]) or Role(message["role"])
        cols = self.roles.get(role)
        if cols is None:
            kind = ChannelKind.COUNTER if counter else ChannelKind.CODE
            cols = self.roles[role] = RoleColumns(kind)
        cols.value.append(message["travel_m" if cols.kind is _COUNTER else "value"])
        cols.t_ns.append(message["t_ns"])
        cols.valid.append(message["valid"])
        cols.pos.append(pos)


class BulkSensorStage:
    """The sensor stage of ``pipeline`` (its prefilters, tick period and stale limit)
    over :class:`TickBlock` after block, carrying its state from one to the next."""

    def __init__(self, pipeline: Pipeline) -> None:
        self._prefilters = pipeline.prefilters
        self._period_s = pipeline.period_ns / 1e9
        self._stale_after_ns = pipeline.stale_after_ns
        self._prev_t_ns: int | None = None
        self._travel: dict[Role, float] = {}
        self._held: dict[Role, tuple[float, int]] = {}
        self._last: dict[Role, float] = {}

    def frames(self, block: TickBlock) -> list[SensorFrame]:
        n = len(block.t_ns)
        if n == 0:
            return []
        t = np.array(block.t_ns, dtype=np.int64)
        prev = np.empty(n, dtype=np.int64)
        prev[1:] = t[:-1]
        prev[0] = t[0] if self._prev_t_ns is None else self._prev_t_ns
        dt = (t - prev) / 1e9
        if self._prev_t_ns is None:
            dt[0] = self._period_s
        dt[dt <= 0.0] = self._period_s
        self._prev_t_ns = block.t_ns[-1]
        segment = np.cumsum(np.array(block.reset, dtype=bool))
        nan = np.full(n, np.nan)
        out: dict[Role, tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]] = {}
        for role, cols in block.roles.items():
            if role not in _WHEELS and role not in _FILTERED:
                continue  # feeds nothing in the frame
            pos = np.array(cols.pos, dtype=np.intp)
            v = nan.copy()
            v[pos] = np.array(cols.value, dtype=np.float64)
            sample_t = np.zeros(n, dtype=np.int64)
            sample_t[pos] = np.array(cols.t_ns, dtype=np.int64)
            ok = np.zeros(n, dtype=bool)
            ok[pos] = np.array(cols.valid, dtype=bool)
            if self._stale_after_ns is not None:
                ok &= ~(t - sample_t > self._stale_after_ns)
            use = ok & np.isfinite(v)
            if role in _WHEELS and cols.kind is ChannelKind.COUNTER:
                value = self._increments(role, v, use, segment)
                distance = value
            elif role in _WHEELS:
                value = np.where(ok, v, np.nan)
                distance = self._held_speed(role, v, sample_t, use, pos, t, dt)
            else:
                value = self._filtered(role, v, use)
                distance = value
            out[role] = (distance, np.isfinite(value), use)
        return self._assemble(block.t_ns, dt, out, nan)

    def _increments(
        self,
        role: Role,
        v: NDArray[np.float64],
        use: NDArray[np.bool_],
        segment: NDArray[np.intp],
    ) -> NDArray[np.float64]:
        """A counter's travel increments at its usable ticks (0 after a reset or at the
        first), NaN elsewhere."""
        idx = np.flatnonzero(use)
        value = np.full(len(v), np.nan)
        carried = self._travel.get(role)
        if len(idx):
            travel = v[idx]
            before = np.empty_like(travel)
            before[1:] = travel[:-1]
            before[0] = np.nan if carried is None else carried
            same = np.empty(len(idx), dtype=bool)
            same[1:] = segment[idx[1:]] == segment[idx[:-1]]
            same[0] = carried is not None and segment[idx[0]] == 0
            value[idx] = np.where(same, travel - before, 0.0)
            self._travel[role] = float(travel[-1])
            if segment[-1] != segment[idx[-1]]:  # reset after its last sample
                del self._travel[role]
        elif segment[-1] and carried is not None:
            del self._travel[role]
        return value

    def _held_speed(
        self,
        role: Role,
        v: NDArray[np.float64],
        sample_t: NDArray[np.int64],
        use: NDArray[np.bool_],
        pos: NDArray[np.intp],
        t: NDArray[np.int64],
        dt: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """A bus wheel speed's distance over each tick (t - dt, t]: the previous
        sample's speed until this one's time, this one's after it, where the previous
        sample (of this role, at an earlier tick) was usable; speed x dt otherwise."""
        pos = np.unique(pos)
        prev_v = np.full(len(v), np.nan)
        prev_t = np.zeros(len(v), dtype=np.int64)
        has_prev = np.zeros(len(v), dtype=bool)
        if len(pos):
            prev_v[pos[1:]] = v[pos[:-1]]
            prev_t[pos[1:]] = sample_t[pos[:-1]]
            has_prev[pos[1:]] = use[pos[:-1]]
            held = self._held.get(role)
            if held is not None:
                prev_v[pos[0]], prev_t[pos[0]], has_prev[pos[0]] = held[0], held[1], True
            last = pos[-1]
            if use[last]:
                self._held[role] = (float(v[last]), int(sample_t[last]))
            else:
                self._held.pop(role, None)
        begin = t - np.rint(dt * 1e9).astype(np.int64)
        between = has_prev & (sample_t != prev_t) & (begin < sample_t) & (sample_t <= t)
        blended = (prev_v * (sample_t - begin) + v * (t - sample_t)) / 1e9
        return np.where(use, np.where(between, blended, v * dt), np.nan)

    def _filtered(
        self, role: Role, v: NDArray[np.float64], use: NDArray[np.bool_]
    ) -> NDArray[np.float64]:
        """The prefiltered values at the usable ticks, NaN elsewhere; the frame's
        held value is kept in ``_last``."""
        value = np.full(len(v), np.nan)
        idx = np.flatnonzero(use)
        if len(idx):
            pf = self._prefilters.get(role)
            value[idx] = v[idx] if pf is None else pf.filter_block(v[idx])
        return value

    def _held_last(
        self, role: Role, value: NDArray[np.float64], set_at: NDArray[np.bool_]
    ) -> NDArray[np.float64]:
        """At each tick the last value set at or before it (0.0 before the first)."""
        n = len(value)
        source = np.where(set_at, np.arange(n), -1)
        np.maximum.accumulate(source, out=source)
        held = np.where(source >= 0, value[np.maximum(source, 0)], self._last.get(role, 0.0))
        if source[-1] >= 0:
            self._last[role] = float(value[source[-1]])
        return held

    def _assemble(
        self,
        t_ns: list[int],
        dt: NDArray[np.float64],
        out: dict[Role, tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]],
        nan: NDArray[np.float64],
    ) -> list[SensorFrame]:
        invalid = np.zeros(len(t_ns), dtype=bool)

        def get(role: Role) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
            return out.get(role, (nan, invalid, invalid))

        (d_left, left_ok, _), (d_right, right_ok, _) = get(Role.LEFT_WHEEL), get(Role.RIGHT_WHEEL)
        wheels = left_ok & right_ok & np.isfinite(d_left) & np.isfinite(d_right)
        (yaw, gyro, yaw_set), (ax, ax_ok, ax_set), (ay, ay_ok, ay_set) = map(get, _FILTERED)
        accel = ax_ok & ay_ok
        # an invalid tick holds the last value the prefilter gave (finite or not)
        yaw = np.where(gyro, yaw, self._held_last(Role.YAW_RATE, yaw, yaw_set))
        ax = np.where(accel, ax, self._held_last(Role.ACCEL_X, ax, ax_set))
        ay = np.where(accel, ay, self._held_last(Role.ACCEL_Y, ay, ay_set))
        return list(
            map(
                SensorFrame,
                t_ns,
                dt.tolist(),
                np.where(wheels, d_left, 0.0).tolist(),
                np.where(wheels, d_right, 0.0).tolist(),
                yaw.tolist(),
                ax.tolist(),
                ay.tolist(),
                wheels.tolist(),
                gyro.tolist(),
                accel.tolist(),
            )
        )
