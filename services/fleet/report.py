"""``posd fleet report``: per robot, the sensor-error estimates over time, and which
robots' wheel scale, track or gyro bias drifts.

The trend test, per robot and parameter (:data:`DRIFT_PARAMETERS`), over the robot's
audited logs (``ok``, not a ``posd replay`` output, with the estimate and its 1 sigma): a
weighted least-squares line ``value = a + b * t`` (``t`` in days since the robot's first
log, weights ``1 / sigma^2``),
the slope's standard error ``1 / sqrt(sum w (t - t_w)^2)`` scaled by the Birge ratio
``sqrt(chi^2 / (n - 2))`` when that exceeds 1 (the run-to-run scatter is larger than the
filter's own sigma says: a gyro's turn-on bias differs every run), and a two-sided test of
``b = 0``: a z-test when the scatter is within the sigmas, else Student's t with ``n - 2``
degrees of freedom. A drift is flagged when its p-value is below ``alpha / m``
(Bonferroni over the ``m`` tests the report makes; ``alpha`` = :data:`ALPHA` unless
``--alpha``). At least :data:`MIN_LOGS` logs spread over time are needed for a test.

Outputs in ``--out DIR``: ``<robot>.png`` (each parameter over time with its 1-sigma bar
and the fitted line), ``drift.csv`` (every test) and, on stdout, the table of the
flagged drifts with the drift per day.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from services.fleet.errors import FleetError, FleetOutputError
from services.fleet.table import read_table

DRIFT_PARAMETERS: tuple[str, ...] = (
    "wheel_scale_difference",
    "wheel_scale_mean",
    "track_correction_m",
    "gyro_bias_rps",
)
"""the sensor errors a trend is tested for: columns ``est_NAME`` and ``est_NAME_sigma``,
or for the wheels :data:`WHEEL_PAIR` of them.

The wheels are tested as their difference (right - left) and their mean, not one by one:
the filter observes the difference well (it turns the wheels' heading against the gyro's)
and the mean (the common scale) only weakly, so when one tyre wears it splits the
difference between the two wheels, and the other wheel's scale drifts the other way
(tests/test_fleet_simulated.py: the right picks up ~55 % of the drift, the left the rest
with the opposite sign). Which tyre it is follows from the difference's sign and what a
tyre does: it loses radius, it does not grow, and a wheel scale (its reading less the
ground's, ``r_nominal / r - 1``) rises as it does. So a rising difference is the right
tyre wearing, a falling one the left (:func:`reading`). Without the two estimates'
covariance in the table, each log's sigma of the difference is
``sqrt(sigma_l^2 + sigma_r^2)`` and of the mean half that: the bound for uncorrelated
estimates. Where the logs scatter more than that, the Birge ratio widens the slope's
error to their scatter (a t-test); where less, the test is conservative."""
WHEEL_PAIR = ("wheel_scale_left", "wheel_scale_right")
ALPHA = 0.01
"""the family-wise significance of the drift table"""
MIN_LOGS = 3
SECONDS_PER_DAY = 86_400.0


@dataclass
class Trend:
    robot_id: str
    parameter: str
    n_logs: int
    days: float
    """time spanned by the logs"""
    slope_per_day: float
    slope_se_per_day: float
    statistic: float
    """slope / its standard error"""
    test: str
    """'z' (scatter within the sigmas) or 't(n-2)'"""
    p_value: float
    birge_ratio: float
    first_value: float
    last_value: float
    flagged: bool = False
    reading: str = ""
    """what a flagged drift means (:func:`reading`), empty when not flagged"""


def weighted_trend(
    t_days: Sequence[float], values: Sequence[float], sigmas: Sequence[float]
) -> tuple[float, float, float, str, float, float]:
    """(slope, its standard error, slope / se, test name, two-sided p-value, Birge ratio)
    of the weighted least-squares line through ``values`` (weights ``1 / sigma^2``)."""
    from scipy import stats

    n = len(values)
    w = [1.0 / (s * s) for s in sigmas]
    sw = sum(w)
    tw = sum(wi * ti for wi, ti in zip(w, t_days, strict=True)) / sw
    yw = sum(wi * yi for wi, yi in zip(w, values, strict=True)) / sw
    sxx = sum(wi * (ti - tw) ** 2 for wi, ti in zip(w, t_days, strict=True))
    if not sxx > 0:
        raise ValueError("the logs are all at one time")
    sxy = sum(wi * (ti - tw) * (yi - yw) for wi, ti, yi in zip(w, t_days, values, strict=True))
    slope = sxy / sxx
    chi2 = sum(
        wi * (yi - yw - slope * (ti - tw)) ** 2
        for wi, ti, yi in zip(w, t_days, values, strict=True)
    )
    dof = n - 2
    birge = math.sqrt(chi2 / dof) if dof > 0 else 1.0
    se = max(birge, 1.0) / math.sqrt(sxx)
    statistic = slope / se
    if birge > 1.0:
        test, p = f"t({dof})", float(2.0 * stats.t.sf(abs(statistic), dof))
    else:
        test, p = "z", float(2.0 * stats.norm.sf(abs(statistic)))
    return slope, se, statistic, test, p, birge


@dataclass
class Series:
    robot_id: str
    parameter: str
    times: list[Any] = field(default_factory=list)
    """datetimes (UTC)"""
    values: list[float] = field(default_factory=list)
    sigmas: list[float] = field(default_factory=list)


def audited(row: dict[str, Any]) -> bool:
    """A row the report uses: audited, with robot and start, not a replay's output."""
    has_place = row.get("robot_id") is not None and row.get("start_utc") is not None
    return bool(row.get("ok")) and has_place and not row.get("replay_of")


def series_of(table: Any, parameters: Sequence[str]) -> dict[str, dict[str, Series]]:
    """robot -> parameter -> its audited logs' estimates, in time order."""
    cols = set(table.column_names)
    rows = table.to_pylist()
    rows.sort(
        key=lambda r: (str(r.get("robot_id")), r.get("start_utc") is None, r.get("start_utc"))
    )
    out: dict[str, dict[str, Series]] = {}
    for r in filter(audited, rows):
        robot, start = r["robot_id"], r["start_utc"]
        per = out.setdefault(robot, {})
        for p in parameters:
            estimate = _estimate(r, p, cols)
            if estimate is None:
                continue
            s = per.setdefault(p, Series(robot, p))
            s.times.append(start)
            s.values.append(estimate[0])
            s.sigmas.append(estimate[1])
    return out


def _estimate(row: dict[str, Any], parameter: str, cols: set[str]) -> tuple[float, float] | None:
    """(value, 1 sigma) of ``parameter`` in one row, None if missing or not finite; the
    wheels' difference and mean from :data:`WHEEL_PAIR`."""
    if parameter in ("wheel_scale_difference", "wheel_scale_mean"):
        left, right = (_estimate(row, name, cols) for name in WHEEL_PAIR)
        if left is None or right is None:
            return None
        spread = math.hypot(left[1], right[1])
        if parameter == "wheel_scale_difference":
            return right[0] - left[0], spread
        return 0.5 * (right[0] + left[0]), 0.5 * spread
    value_col, sigma_col = f"est_{parameter}", f"est_{parameter}_sigma"
    if value_col not in cols or sigma_col not in cols:
        return None
    value, sigma = row.get(value_col), row.get(sigma_col)
    if value is None or sigma is None or not math.isfinite(value):
        return None
    if not (math.isfinite(sigma) and sigma > 0):
        return None
    return float(value), float(sigma)


def reading(parameter: str, slope_per_day: float) -> str:
    """What a flagged drift means on the robot, in words (see :data:`DRIFT_PARAMETERS`)."""
    rising = slope_per_day > 0
    if parameter == "wheel_scale_difference":
        side = "right" if rising else "left"
        return f"{side} tyre losing radius (its wheel reads ever more than the other)"
    if parameter == "wheel_scale_mean":
        return (
            "the wheels read ever more on average: tyres losing radius (one or both)"
            if rising
            else "the wheels read ever less on average: tyres gaining radius (pressure?)"
        )
    if parameter == "track_correction_m":
        return "effective track " + ("widening" if rising else "narrowing")
    if parameter == "gyro_bias_rps":
        return "gyro bias walking " + ("up" if rising else "down")
    return ""


def trends(series: dict[str, dict[str, Series]], alpha: float = ALPHA) -> list[Trend]:
    """Every test that can be made, flagged against ``alpha`` / their number."""
    found: list[Trend] = []
    for robot in sorted(series):
        for p, s in series[robot].items():
            if len(s.values) < MIN_LOGS:
                continue
            t0 = s.times[0]
            t_days = [(t - t0).total_seconds() / SECONDS_PER_DAY for t in s.times]
            try:
                slope, se, stat, test, pv, birge = weighted_trend(t_days, s.values, s.sigmas)
            except ValueError:
                continue
            found.append(
                Trend(
                    robot,
                    p,
                    len(s.values),
                    t_days[-1],
                    slope,
                    se,
                    stat,
                    test,
                    pv,
                    birge,
                    s.values[0],
                    s.values[-1],
                )
            )
    for tr in found:
        tr.flagged = tr.p_value < alpha / len(found)
        tr.reading = reading(tr.parameter, tr.slope_per_day) if tr.flagged else ""
    return found


def _safe_name(robot: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", robot) or "robot"


def plot_robot(robot: str, per: dict[str, Series], found: list[Trend], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise FleetError(
            "matplotlib is not installed: pip install 'posd[plot]' (or matplotlib)"
        ) from None
    names = [p for p in DRIFT_PARAMETERS if p in per] or list(per)
    fig, axes = plt.subplots(
        len(names), 1, figsize=(9, 2.4 * len(names) + 0.6), sharex=True, squeeze=False
    )
    by_param = {t.parameter: t for t in found if t.robot_id == robot}
    for ax, p in zip(axes[:, 0], names, strict=True):
        s = per[p]
        ax.errorbar(
            s.times, s.values, yerr=s.sigmas, fmt="o", ms=3, capsize=2, label="estimate +- 1 sigma"
        )
        tr = by_param.get(p)
        if tr is not None:
            t0 = s.times[0]
            days = [(t - t0).total_seconds() / SECONDS_PER_DAY for t in s.times]
            w = [1 / (x * x) for x in s.sigmas]
            tw = sum(a * b for a, b in zip(w, days, strict=True)) / sum(w)
            yw = sum(a * b for a, b in zip(w, s.values, strict=True)) / sum(w)
            fit = [yw + tr.slope_per_day * (d - tw) for d in days]
            style = "r-" if tr.flagged else "k--"
            ax.plot(
                s.times,
                fit,
                style,
                lw=1,
                label=f"{tr.slope_per_day:.3g}/day +- {tr.slope_se_per_day:.2g}, "
                f"p {tr.p_value:.2g}" + (" DRIFT" if tr.flagged else ""),
            )
        ax.set_ylabel(p)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[0, 0].set_title(f"robot {robot}: sensor-error estimates per log")
    axes[-1, 0].set_xlabel("log start (UTC)")
    fig.autofmt_xdate()
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=90)
    except OSError as exc:
        raise FleetOutputError(f"{path}: cannot write: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


@dataclass
class ReportResult:
    out_dir: str
    robots: int
    logs: int
    alpha: float
    trends: list[Trend]
    plots: list[str]
    csv: str

    @property
    def flagged(self) -> list[Trend]:
        return [t for t in self.trends if t.flagged]

    def text(self) -> str:
        m = len(self.trends)
        lines = [
            f"posd fleet report: {self.robots} robots, {self.logs} audited logs, {m} trend "
            f"tests (weighted least squares, 1/sigma^2; flagged at p < {self.alpha:g}/{m}, "
            "Bonferroni)",
        ]
        if self.flagged:
            lines.append(
                f"  {'robot':<20} {'parameter':<22} {'logs':>5} {'days':>6} "
                f"{'drift per day':>14} {'+- 1 se':>10} {'test':>6} {'p':>9}  reading"
            )
            for t in self.flagged:
                lines.append(
                    f"  {t.robot_id:<20} {t.parameter:<22} {t.n_logs:>5} {t.days:>6.1f} "
                    f"{t.slope_per_day:>14.4g} {t.slope_se_per_day:>10.2g} {t.test:>6} "
                    f"{t.p_value:>9.2g}  {t.reading}"
                )
        else:
            lines.append("  no drift beyond the significance")
        lines.append(f"  tests         {self.csv}")
        lines.append(f"  plots         {len(self.plots)} in {self.out_dir}")
        return "\n".join(lines)


def report(
    table_path: str | Path, out_dir: str | Path, *, alpha: float = ALPHA, plots: bool = True
) -> ReportResult:
    if not 0 < alpha < 1:
        raise FleetError(f"--alpha {alpha}: expected a probability between 0 and 1")
    table = read_table(Path(table_path))
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FleetOutputError(f"--out {out}: cannot create: {exc.strerror or exc}") from None
    series = series_of(table, DRIFT_PARAMETERS)
    found = trends(series, alpha)
    csv_path = out / "drift.csv"
    try:
        with csv_path.open("w", newline="") as fh:
            names = list(Trend.__dataclass_fields__)
            writer = csv.DictWriter(fh, fieldnames=names)
            writer.writeheader()
            for t in found:
                writer.writerow(asdict(t))
    except OSError as exc:
        raise FleetOutputError(f"{csv_path}: cannot write: {exc.strerror or exc}") from None
    written = []
    if plots:
        for robot, per in sorted(series.items()):
            path = out / f"{_safe_name(robot)}.png"
            plot_robot(robot, per, found, path)
            written.append(str(path))
    logs = sum(1 for r in table.to_pylist() if audited(r))
    return ReportResult(str(out), len(series), logs, alpha, found, written, str(csv_path))
