"""``posd plot``: one PNG of a run.

Top: the trajectory in the navigation frame (the estimate, each baseline, the simulated
truth when the log has it) with the change-detection events marked where the estimate
was when they were detected. Below it, over time (s from the first estimate): the heading
(estimate and truth, unwrapped), the estimated gyro bias and accelerometer biases with
their 3-sigma band (the filter's residual variance of each error state), and the
innovations of every aid normalised by their predicted standard deviation
(``innovation / sqrt(S)``, so aids in different units share an axis; rejected ones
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
)


_PLOTTED = ("/estimate/state", "/truth/pose", "/diagnostics")


@dataclass
class _Track:
    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    theta: list[float] = field(default_factory=list)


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
    base = t0 or 0
    data.events = [
        ((s - base) / 1e9, None if e is None else (e - base) / 1e9, label)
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
    rows = 2 + len(have_biases) + (1 if data.innovations else 0)
    ratios = [4.0] + [1.0] * (rows - 1)
    fig = plt.figure(figsize=(11, 4.5 + 2.0 * rows), layout="constrained")
    grid = fig.add_gridspec(rows, 1, height_ratios=ratios)
    ax_traj = fig.add_subplot(grid[0])
    est = data.estimate
    ax_traj.plot(est.x, est.y, color="C0", lw=2.0, label="estimate (error-model filter)")
    styles = ["--", "-.", ":", (0, (5, 1, 1, 1))]
    for k, (name, b) in enumerate(sorted(data.baselines.items())):
        style: dict[str, Any] = {"ls": styles[k % len(styles)], "lw": 1.1, "color": f"C{k + 2}"}
        ax_traj.plot(b.x, b.y, **style, label=f"baseline: {name}")
    if data.truth.t:
        ax_traj.plot(data.truth.x, data.truth.y, color="k", lw=1.0, alpha=0.8, label="truth")
    ax_traj.plot(est.x[0], est.y[0], "o", color="C0", ms=7, label="start")
    ax_traj.plot(est.x[-1], est.y[-1], "s", color="C0", ms=7, label="end (estimate)")
    # events at (nearly) the same place (e.g. detected while standing) share one label
    span = max(max(est.x) - min(est.x), max(est.y) - min(est.y), 1e-6)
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
    for k, (x, y, labels) in enumerate(groups):
        legend = "change detected" if k == 0 else None
        ax_traj.plot(x, y, marker="*", color="C3", ms=14, mec="k", ls="none", label=legend)
        box = {"boxstyle": "round,pad=0.2", "fc": "white", "ec": "C3", "alpha": 0.8}
        text = "\n".join(labels)
        ax_traj.annotate(
            text,
            (x, y),
            textcoords="offset points",
            xytext=(8, -8),
            va="top",
            fontsize=7.5,
            color="C3",
            bbox=box,
        )
    ax_traj.set_aspect("equal", adjustable="datalim")
    ax_traj.set_xlabel("x [m] (navigation frame)")
    ax_traj.set_ylabel("y [m]")
    ax_traj.grid(True, alpha=0.3)
    ax_traj.legend(loc="best", fontsize=8)
    torn = not log.report.complete
    ax_traj.set_title(
        f"{log.path.name}: trajectory" + (" (file not closed: recovered part)" * torn)
    )
    time_axes = []
    ax_head = fig.add_subplot(grid[1])
    ax_head.plot(est.t, np.unwrap(est.theta), color="C0", label="estimate")
    if data.truth.t:
        ax_head.plot(data.truth.t, np.unwrap(data.truth.theta), color="k", lw=0.8, label="truth")
    ax_head.set_ylabel("heading [rad]")
    ax_head.legend(loc="best", fontsize=8)
    time_axes.append(ax_head)
    for k, (name, label) in enumerate(have_biases):
        ax = fig.add_subplot(grid[2 + k], sharex=ax_head)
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
        for k, (source, (ts, vals, rej)) in enumerate(sorted(data.innovations.items())):
            for rejected, marker, ms, label in (
                (False, ".", 2.5, ""),
                (True, "x", 5, " (rejected)"),
            ):
                pts = [(t, v) for t, v, r in zip(ts, vals, rej, strict=True) if r == rejected]
                if pts or not rejected:
                    xs, ys = zip(*pts, strict=True) if pts else ((), ())
                    ax.plot(xs, ys, marker, ms=ms, color=f"C{k}", label=source + label)
        ax.axhline(3, color="k", lw=0.6, ls=":")
        ax.axhline(-3, color="k", lw=0.6, ls=":")
        ax.set_yscale("symlog", linthresh=3.0)  # linear within the +-3 sigma gate
        ax.set_ylabel("innovation / √S\n(symlog beyond ±3)")
        ax.legend(loc="upper right", fontsize=7, ncol=2, markerscale=2)
        time_axes.append(ax)
    end_t = est.t[-1]
    for ax in time_axes:
        ax.grid(True, alpha=0.3)
        for start, end, _label in data.events:
            ax.axvspan(start, end if end is not None else end_t, color="C3", alpha=0.08)
            ax.axvline(start, color="C3", lw=0.8)
    time_axes[-1].set_xlabel("time [s] from the first message")
    try:
        fig.savefig(out_path, dpi=110)
    except OSError as exc:
        raise OutputError(f"--out {out_path}: cannot write: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return out_path
