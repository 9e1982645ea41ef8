"""``posd plot``: one PNG of a run.

Top: the trajectory in the navigation frame (the estimate, each baseline, the truth when
the log has it), its axes fitted to the estimate and the truth (a baseline that wanders
off, like the accelerometer-only one, is clipped and says so), with the change-detection
events numbered where the estimate was when they were detected and listed in the legend
(no two labels overlap). Below it, over time (s from the first estimate): the heading
(estimate and truth, unwrapped); with a truth, the position (x, y) and heading error
against it with the filter's own +-3 sigma; each sensor-error estimate (gyro and
accelerometer biases, wheel scales, track correction) with its 3-sigma band (the filter's
residual variance of each error state); and the innovations of every aid normalised by
their predicted standard deviation (``innovation / sqrt(S)``, so aids in different units
share a linear axis of +-8; points beyond sit on its edge as triangles; rejected ones
crossed). Change-detection episodes are shaded in the time plots.

matplotlib is the optional ``plot`` extra (``pip install 'posd[plot]'``).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.audit.errors import AuditError, OutputError
from services.audit.inspect import sigma_key
from services.audit.mcap_read import McapLog, ProgressFn, decode
from services.progress import ProgressBar

BIASES = (
    ("gyro_bias_rps", "gyro bias [rad/s]"),
    ("accel_bias_x_mps2", "accel bias x [m/s²]"),
    ("accel_bias_y_mps2", "accel bias y [m/s²]"),
    ("wheel_scale_left", "wheel scale left [1]"),
    ("wheel_scale_right", "wheel scale right [1]"),
    ("track_correction_m", "track correction [m]"),
)
"""the sensor-error estimates plotted, one panel each, with their 3-sigma band"""
INNOVATION_CLIP = 8.0
"""the innovation panel is linear within +-this many sigma; points beyond sit on its edge"""


_PLOTTED = ("/estimate/state", "/truth/pose", "/diagnostics")


@dataclass
class _Track:
    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)
    cov: list[tuple[float, float, float]] = field(default_factory=list)
    """the estimate's (var x, var y, var heading), m^2 and rad^2"""


@dataclass
class PlotData:
    estimate: _Track = field(default_factory=_Track)
    truth: _Track = field(default_factory=_Track)
    baselines: dict[str, _Track] = field(default_factory=dict)
    biases: dict[str, tuple[list[float], list[float]]] = field(default_factory=dict)
    """name -> (values, sigmas)"""
    innovations: dict[str, tuple[list[float], list[float], list[bool]]] = field(
        default_factory=dict
    )
    """source -> (t, normalised innovation, rejected)"""
    events: list[tuple[float, float | None, str]] = field(default_factory=list)
    """(start s, end s or None, label) of change-detection episodes"""


def _pose_xy_theta(msg: dict[str, Any]) -> tuple[float, float, float]:
    p, q = msg["pose"]["position"], msg["pose"]["orientation"]
    x, y, z, w = (float(q[k]) for k in "xyzw")
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return float(p["x"]), float(p["y"]), yaw


def collect(log: McapLog, progress: ProgressFn | None = None) -> PlotData:
    data = PlotData()
    topics = [
        t
        for t in log.topics()
        if t in _PLOTTED
        or t.startswith("/fusion/status/")
        or re.fullmatch("/baseline/[^/]+/pose", t)
    ]
    t0: int | None = None
    open_events: dict[str, int] = {}
    raw_events: list[tuple[int, int | None, str]] = []
    for topic, log_time, _pub, payload in log.messages(topics, progress=progress):
        t0 = log_time if t0 is None else t0
        try:
            msg = decode(payload)
            text = str(msg.get("message", "")) if topic == "/diagnostics" else ""
            if text.startswith("change detected: "):
                label = text[len("change detected: ") :].split(":", 1)[0]
                open_events[label] = len(raw_events)
                raw_events.append((log_time, None, label))
            elif text.startswith("change ended: "):
                idx = open_events.pop(text[len("change ended: ") :].rsplit(" after ", 1)[0], -1)
                if idx >= 0:
                    raw_events[idx] = (raw_events[idx][0], log_time, raw_events[idx][2])
            elif topic != "/diagnostics":
                _take(data, topic, (log_time - t0) / 1e9, msg)
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            log.bad_message(topic, exc)
    # times from the first estimate (a log's first messages, e.g. the daemon's start
    # diagnostics, may be on another clock than a replayed recording's ticks)
    shift = data.estimate.t[0] if data.estimate.t else 0.0
    for track in (data.estimate, data.truth, *data.baselines.values()):
        track.t[:] = [t - shift for t in track.t]
    for ts, _values, _rejected in data.innovations.values():
        ts[:] = [t - shift for t in ts]
    base = t0 or 0
    data.events = [
        ((s - base) / 1e9 - shift, None if e is None else (e - base) / 1e9 - shift, label)
        for s, e, label in raw_events
    ]
    return data


def _take(data: PlotData, topic: str, ts: float, msg: Any) -> None:
    """One message of a plotted topic into ``data`` (raises ValueError, KeyError,
    TypeError or AttributeError for one posd does not write, leaving ``data`` as it was)."""
    if topic == "/estimate/state":
        point = [float(msg[k]) for k in ("x_m", "y_m", "theta_rad")]
        errors, cov = dict(msg.get("sensor_errors", {})), dict(msg.get("covariance_diagonal", {}))
        biases = []
        for name, _label in BIASES:
            if name in errors:
                key = sigma_key(name, cov)
                sigma = math.sqrt(max(float(cov[key]), 0.0)) if key else math.nan
                biases.append((name, float(errors[name]), sigma))
        track = data.estimate
        pose_cov = msg.get("pose_covariance")
        if isinstance(pose_cov, list) and len(pose_cov) == 9:
            track.cov.append((float(pose_cov[0]), float(pose_cov[4]), float(pose_cov[8])))
        for name, value, sigma in biases:
            vals, sig = data.biases.setdefault(name, ([], []))
            vals.append(value)
            sig.append(sigma)
    elif topic.startswith("/fusion/status/"):
        source = str(msg.get("source") or topic.rsplit("/", 1)[-1])
        pairs = zip(msg["innovation"], msg["innovation_variance"], strict=False)
        normalised = [nu / math.sqrt(s) for nu, s in pairs if nu is not None and s and s > 0]
        ts_list, values, rejected = data.innovations.setdefault(source, ([], [], []))
        ts_list.extend([ts] * len(normalised))
        values.extend(normalised)
        rejected.extend([bool(msg.get("rejected"))] * len(normalised))
        return
    else:  # /truth/pose, /baseline/<name>/pose
        point = list(_pose_xy_theta(msg))
        truth = topic == "/truth/pose"
        track = data.truth if truth else data.baselines.setdefault(topic.split("/")[2], _Track())
    for column, value in zip((track.t, track.x, track.y, track.theta), [ts, *point], strict=True):
        column.append(value)


def _errors_against_truth(data: PlotData) -> tuple[list[float], ...] | None:
    """(t, x error, y error, heading error deg, sigma x, sigma y, sigma heading deg) at the
    ticks that have a truth pose at the same log time; None without truth or covariance."""
    est, truth = data.estimate, data.truth
    if not truth.t or len(est.cov) != len(est.t):
        return None
    at = {t: i for i, t in enumerate(truth.t)}
    cols: tuple[list[float], ...] = ([], [], [], [], [], [], [])
    for i, t in enumerate(est.t):
        j = at.get(t)
        if j is None:
            continue
        vx, vy, vth = est.cov[i]
        dth = math.remainder(est.theta[i] - truth.theta[j], math.tau)
        for col, value in zip(
            cols,
            (
                t,
                est.x[i] - truth.x[j],
                est.y[i] - truth.y[j],
                math.degrees(dth),
                math.sqrt(max(vx, 0.0)),
                math.sqrt(max(vy, 0.0)),
                math.degrees(math.sqrt(max(vth, 0.0))),
            ),
            strict=True,
        ):
            col.append(value)
    return cols if cols[0] else None


def _fit_to_error(ax: Any, *errors: Any) -> None:
    """y limits on the errors themselves: a 3-sigma band wider than them fills the panel
    (the error is inside it) instead of shrinking them to a line."""
    import numpy as np

    peak = max(float(np.max(np.abs(e))) for e in errors)
    if peak > 0.0:
        ax.set_ylim(-1.3 * peak, 1.3 * peak)


def _trajectory(ax: Any, data: PlotData, log: McapLog) -> None:
    """The trajectory panel: axes fitted to the estimate and the truth (a baseline that
    wanders off is clipped, and says so), the change-detection events numbered on the
    track and listed in the legend, so that no two labels overlap."""
    est = data.estimate
    xs, ys = list(est.x) + list(data.truth.x), list(est.y) + list(data.truth.y)
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    margin = 0.08 * max(x1 - x0, y1 - y0, 1.0)
    box = (x0 - margin, x1 + margin, y0 - margin, y1 + margin)
    ax.plot(est.x, est.y, color="C0", lw=2.0, label="estimate (error-model filter)")
    styles = ["--", "-.", ":", (0, (5, 1, 1, 1))]
    for k, (name, b) in enumerate(sorted(data.baselines.items())):
        style: dict[str, Any] = {"ls": styles[k % len(styles)], "lw": 1.1, "color": f"C{k + 2}"}
        leaves = any(
            not (box[0] <= x <= box[1] and box[2] <= y <= box[3])
            for x, y in zip(b.x, b.y, strict=True)
        )
        note = " (leaves the frame: clipped)" if leaves else ""
        ax.plot(b.x, b.y, **style, label=f"baseline: {name}{note}")
    if data.truth.t:
        ax.plot(data.truth.x, data.truth.y, color="k", lw=1.0, alpha=0.8, label="truth")
    ax.plot(est.x[0], est.y[0], "o", color="C0", ms=7, label="start")
    ax.plot(est.x[-1], est.y[-1], "s", color="C0", ms=7, label="end (estimate)")
    # events at (nearly) the same place (e.g. detected while standing) share one number
    span = max(x1 - x0, y1 - y0, 1e-6)
    groups: list[tuple[float, float, list[str]]] = []
    for start, _end, label in data.events:
        i = min(range(len(est.t)), key=lambda i: abs(est.t[i] - start))  # nearest
        x, y = est.x[i], est.y[i]
        for gx, gy, labels in groups:
            if math.hypot(x - gx, y - gy) < 0.03 * span:
                labels.append(f"{start:.1f} s {label}")
                break
        else:
            groups.append((x, y, [f"{start:.1f} s {label}"]))
    for k, (x, y, labels) in enumerate(groups, start=1):
        text = "; ".join(labels)
        if len(text) > 70:
            text = text[:67] + "..."
        ax.plot(x, y, marker="*", color="C3", ms=13, mec="k", ls="none", label=f"{k}: {text}")
        ax.annotate(
            str(k),
            (x, y),
            textcoords="offset points",
            xytext=(6, 4),
            fontsize=8,
            color="C3",
            weight="bold",
        )
    ax.set_aspect("equal", adjustable="box")  # the limits stay; the panel's box fits them
    ax.set_xlim(box[0], box[1])
    ax.set_ylim(box[2], box[3])
    ax.set_xlabel("x [m] (navigation frame)")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7.5, borderaxespad=0.0)
    torn = not log.report.complete
    ax.set_title(f"{log.path.name}: trajectory" + (" (file not closed: recovered part)" * torn))


def plot_log(
    log_path: str | os.PathLike[str], out: str | os.PathLike[str], progress: bool = False
) -> Path:
    """Write the PNG; returns its path. Raises :class:`AuditError` for a user mistake
    (and when matplotlib is missing)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np
    except ImportError:
        raise AuditError(
            "matplotlib is not installed: pip install 'posd[plot]' (or matplotlib)"
        ) from None
    out_path = Path(out)
    parent = out_path.parent if str(out_path.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"--out {out_path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (
        out_path.exists() and not os.access(out_path, os.W_OK)
    ):
        raise OutputError(f"--out {out_path}: not writable")
    log = McapLog.open(log_path, full_pass=False)
    bar = ProgressBar(f"plot {log.path.name}") if progress else None
    data = collect(log, bar)
    if bar is not None:
        bar.finish()
    if not data.estimate.t:
        raise AuditError(f"{log.path}: no /estimate/state messages to plot")
    have_biases = [b for b in BIASES if b[0] in data.biases]
    est = data.estimate
    errors = _errors_against_truth(data)
    rows = 2 + (2 if errors else 0) + len(have_biases) + (1 if data.innovations else 0)
    ratios = [4.0] + [1.0] * (rows - 1)
    fig = plt.figure(figsize=(11, 4.5 + 2.0 * rows), layout="constrained")
    grid = fig.add_gridspec(rows, 1, height_ratios=ratios)
    ax_traj = fig.add_subplot(grid[0])
    _trajectory(ax_traj, data, log)
    time_axes = []
    ax_head = fig.add_subplot(grid[1])
    ax_head.plot(est.t, np.unwrap(est.theta), color="C0", label="estimate")
    if data.truth.t:
        ax_head.plot(data.truth.t, np.unwrap(data.truth.theta), color="k", lw=0.8, label="truth")
    ax_head.set_ylabel("heading [rad]")
    ax_head.legend(loc="best", fontsize=8)
    time_axes.append(ax_head)
    row = 2
    if errors:
        t, ex, ey, eth, sx, sy, sth = (np.array(c) for c in errors)
        ax = fig.add_subplot(grid[row], sharex=ax_head)
        ax.fill_between(t, -3 * sx, 3 * sx, color="C0", alpha=0.15, lw=0, label="±3σ x")
        ax.fill_between(t, -3 * sy, 3 * sy, color="C2", alpha=0.15, lw=0, label="±3σ y")
        ax.plot(t, ex, color="C0", lw=1.0, label="x error")
        ax.plot(t, ey, color="C2", lw=1.0, label="y error")
        ax.set_ylabel("position error\nvs truth [m]")
        _fit_to_error(ax, ex, ey)
        ax.legend(loc="upper left", fontsize=8, ncol=4)
        time_axes.append(ax)
        ax = fig.add_subplot(grid[row + 1], sharex=ax_head)
        ax.fill_between(t, -3 * sth, 3 * sth, color="C0", alpha=0.15, lw=0, label="±3σ")
        ax.plot(t, eth, color="C0", lw=1.0, label="heading error")
        ax.set_ylabel("heading error\nvs truth [deg]")
        _fit_to_error(ax, eth)
        ax.legend(loc="upper left", fontsize=8, ncol=2)
        time_axes.append(ax)
        row += 2
    for name, label in have_biases:
        ax = fig.add_subplot(grid[row], sharex=ax_head)
        row += 1
        vals, sig = data.biases[name]
        lo = [v - 3 * s for v, s in zip(vals, sig, strict=True)]
        hi = [v + 3 * s for v, s in zip(vals, sig, strict=True)]
        ax.fill_between(est.t[: len(vals)], lo, hi, color="C1", alpha=0.25, lw=0, label="±3σ")
        ax.plot(est.t[: len(vals)], vals, color="C1", label="estimate")
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize=8)
        # the early sigma is the prior's: keep the axis on the settled part
        settled = [s for s in sig[len(sig) // 10 :] if math.isfinite(s)]
        if settled:
            tail_vals = vals[len(vals) // 10 :]
            span = 3 * max(settled)
            ax.set_ylim(min(tail_vals) - 1.5 * span, max(tail_vals) + 1.5 * span)
        time_axes.append(ax)
    if data.innovations:
        ax = fig.add_subplot(grid[rows - 1], sharex=ax_head)
        clip = INNOVATION_CLIP
        for k, (source, (ts, vals, rej)) in enumerate(sorted(data.innovations.items())):
            t_arr, v_arr, r_arr = np.array(ts), np.array(vals), np.array(rej, dtype=bool)
            inside = np.abs(v_arr) <= clip
            ax.plot(
                t_arr[inside & ~r_arr],
                v_arr[inside & ~r_arr],
                ".",
                ms=2.5,
                color=f"C{k}",
                label=source,
            )
            if np.any(inside & r_arr):
                ax.plot(
                    t_arr[inside & r_arr],
                    v_arr[inside & r_arr],
                    "x",
                    ms=5,
                    color=f"C{k}",
                    label=f"{source} (rejected)",
                )
            beyond = ~inside
            if np.any(beyond):
                edge = np.sign(v_arr[beyond]) * clip
                ax.plot(
                    t_arr[beyond],
                    edge,
                    "^",
                    ms=4,
                    color=f"C{k}",
                    alpha=0.7,
                    label=f"{source} beyond ±{clip:g} (on the edge)",
                )
        ax.axhline(3, color="k", lw=0.6, ls=":")
        ax.axhline(-3, color="k", lw=0.6, ls=":")
        ax.set_ylim(-1.05 * clip, 1.05 * clip)
        ax.set_ylabel("innovation / √S\n(dotted: ±3)")
        ax.legend(loc="upper right", fontsize=7, ncol=2, markerscale=2)
        time_axes.append(ax)
    end_t = est.t[-1]
    for ax in time_axes:
        ax.grid(True, alpha=0.3)
        for start, end, _label in data.events:
            ax.axvspan(start, end if end is not None else end_t, color="C3", alpha=0.08)
            ax.axvline(start, color="C3", lw=0.8)
    time_axes[-1].set_xlabel("time [s] from the first estimate")
    try:
        fig.savefig(out_path, dpi=110)
    except OSError as exc:
        raise OutputError(f"--out {out_path}: cannot write: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return out_path
