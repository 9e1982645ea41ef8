"""Trajectory accuracy metrics of a planar estimate against a ground-truth track.

Both tracks are in the same navigation frame (metres, heading CCW from +x in radians) and
timestamped in integer nanoseconds. The estimate starts at the truth's start pose, so no
SE(2) alignment is fitted: "absolute trajectory error" here is the raw position error.

Time alignment: the estimate is linearly interpolated (heading unwrapped first) at every
truth sample inside the estimate's time span; the last such sample is the end point.

As a command, the same metrics between two trajectory files:

    python -m bench.trajectory_metrics ESTIMATE [TRUTH] [--topic T] [--truth-topic T]
                                       [--json PATH]

Each file is a posd MCAP log (a pose topic: ``--topic``, default ``/estimate/pose``;
``--truth-topic``, default ``/truth/pose``), a TUM file (``posd export --format tum``:
``timestamp tx ty tz qx qy qz qw``, seconds) or posd's CSV of a pose topic (``posd export
--format csv``). Times are the poses' own stamps; the heading is the yaw of the planar
quaternion. Without TRUTH the estimate's MCAP log is its own truth (its ``/truth/pose``:
the virtual robot's, or a ``[truth]`` file's). A file that cannot be read or compared is
one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fusion.types import Pose2D

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class TrajectoryError(ValueError):
    """The tracks cannot be compared (too short, not increasing, no overlap)."""


@dataclass(frozen=True)
class Track:
    """A planar track: times (ns, strictly increasing), positions (m), heading (rad)."""

    t_ns: IntArray
    x_m: FloatArray
    y_m: FloatArray
    theta_rad: FloatArray

    def __post_init__(self) -> None:
        n = len(self.t_ns)
        if not (len(self.x_m) == len(self.y_m) == len(self.theta_rad) == n):
            raise TrajectoryError("Track: t_ns, x_m, y_m and theta_rad differ in length")
        if n < 1:
            raise TrajectoryError("Track: empty")
        if np.any(np.diff(self.t_ns) <= 0):
            bad = int(np.argmax(np.diff(self.t_ns) <= 0)) + 1
            raise TrajectoryError(f"Track: t_ns not strictly increasing at index {bad}")
        for name in ("x_m", "y_m", "theta_rad"):
            values = getattr(self, name)
            if not np.all(np.isfinite(values)):
                bad = int(np.argmax(~np.isfinite(values)))
                raise TrajectoryError(f"Track: {name}[{bad}] is not finite")

    @classmethod
    def from_poses(cls, poses: Sequence[Pose2D]) -> Track:
        return cls(
            t_ns=np.array([p.t_ns for p in poses], dtype=np.int64),
            x_m=np.array([p.x_m for p in poses], dtype=np.float64),
            y_m=np.array([p.y_m for p in poses], dtype=np.float64),
            theta_rad=np.array([p.theta_rad for p in poses], dtype=np.float64),
        )

    def at(self, t_ns: IntArray) -> Track:
        """Linear interpolation at times inside the span (heading unwrapped first)."""
        if len(t_ns) and (t_ns[0] < self.t_ns[0] or t_ns[-1] > self.t_ns[-1]):
            raise TrajectoryError("Track.at: query times outside the track's span")
        rel = (self.t_ns - self.t_ns[0]).astype(np.float64)
        query = (np.asarray(t_ns, dtype=np.int64) - self.t_ns[0]).astype(np.float64)
        return Track(
            t_ns=np.asarray(t_ns, dtype=np.int64),
            x_m=np.interp(query, rel, self.x_m),
            y_m=np.interp(query, rel, self.y_m),
            theta_rad=np.interp(query, rel, np.unwrap(self.theta_rad)),
        )


def path_length_m(track: Track) -> float:
    """Sum of the straight segments between consecutive samples, metres."""
    return float(np.sum(np.hypot(np.diff(track.x_m), np.diff(track.y_m))))


def wrap_deg(angle_rad: float) -> float:
    """Angle wrapped to [-180, 180) degrees."""
    return math.degrees((angle_rad + math.pi) % (2.0 * math.pi) - math.pi)


@dataclass(frozen=True)
class TrajectoryMetrics:
    """distance_m: truth path length over the compared span; end_error_m: position error at
    the last compared truth sample (and as % of distance_m); heading_error_deg: estimate
    minus truth heading there, wrapped; ate_rms_m: RMS position error over all compared
    samples; n_compared: how many truth samples were compared; span_s: their time span."""

    distance_m: float
    end_error_m: float
    end_error_pct: float
    heading_error_deg: float
    ate_rms_m: float
    n_compared: int
    span_s: float

    def as_dict(self) -> dict[str, float | int]:
        return {
            "distance_m": self.distance_m,
            "end_error_m": self.end_error_m,
            "end_error_pct": self.end_error_pct,
            "heading_error_deg": self.heading_error_deg,
            "ate_rms_m": self.ate_rms_m,
            "n_compared": self.n_compared,
            "span_s": self.span_s,
        }


def compare(estimate: Track, truth: Track) -> TrajectoryMetrics:
    """Score ``estimate`` against ``truth`` on the truth samples inside the estimate's span."""
    inside = (truth.t_ns >= estimate.t_ns[0]) & (truth.t_ns <= estimate.t_ns[-1])
    if np.count_nonzero(inside) < 2:
        raise TrajectoryError("compare: fewer than two truth samples inside the estimate's span")
    reference = Track(
        truth.t_ns[inside], truth.x_m[inside], truth.y_m[inside], truth.theta_rad[inside]
    )
    aligned = estimate.at(reference.t_ns)
    error = np.hypot(aligned.x_m - reference.x_m, aligned.y_m - reference.y_m)
    distance = path_length_m(reference)
    end_error = float(error[-1])
    return TrajectoryMetrics(
        distance_m=distance,
        end_error_m=end_error,
        end_error_pct=100.0 * end_error / distance if distance > 0.0 else math.inf,
        heading_error_deg=wrap_deg(float(aligned.theta_rad[-1] - reference.theta_rad[-1])),
        ate_rms_m=float(np.sqrt(np.mean(error * error))),
        n_compared=len(error),
        span_s=float(reference.t_ns[-1] - reference.t_ns[0]) * 1e-9,
    )


# -- the command ---------------------------------------------------------------------------


def _planar_yaw(qz: float, qw: float) -> float:
    """The yaw of a rotation about z (posd's poses: x = y = 0)."""
    return 2.0 * math.atan2(qz, qw)


def _seconds_to_ns(text: str) -> int:
    """A decimal number of seconds as integer ns, exactly (a float would round the ns of
    a wall-clock stamp)."""
    whole, _, frac = text.strip().partition(".")
    if not (whole.lstrip("-").isdigit() and (frac.isdigit() or not frac)):
        raise ValueError(f"not a time in seconds: {text!r}")
    ns = int(whole) * 1_000_000_000
    fraction = int(frac[:9].ljust(9, "0")) if frac else 0
    return ns - fraction if whole.startswith("-") else ns + fraction


def _track(t_ns: list[int], x: list[float], y: list[float], theta: list[float]) -> Track:
    return Track(
        np.array(t_ns, dtype=np.int64),
        np.array(x, dtype=np.float64),
        np.array(y, dtype=np.float64),
        np.array(theta, dtype=np.float64),
    )


def read_tum(path: Path) -> Track:
    t, x, y, theta = [], [], [], []
    with path.open() as fh:
        for number, line in enumerate(fh, 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            fields = line.split()
            if len(fields) != 8:
                raise TrajectoryError(
                    f"{path}: line {number}: expected 8 columns (timestamp tx ty tz qx qy qz "
                    f"qw), got {len(fields)}"
                )
            try:
                t.append(_seconds_to_ns(fields[0]))
                px, py, _pz, _qx, _qy, qz, qw = map(float, fields[1:])
            except ValueError as exc:
                raise TrajectoryError(f"{path}: line {number}: {exc}") from None
            x.append(px)
            y.append(py)
            theta.append(_planar_yaw(qz, qw))
    return _track(t, x, y, theta)


_CSV_COLUMNS = (
    "timestamp.sec",
    "timestamp.nsec",
    "pose.position.x",
    "pose.position.y",
    "pose.orientation.z",
    "pose.orientation.w",
)


def read_csv(path: Path) -> Track:
    """posd's CSV of a pose topic (the header names carry units: ``pose.position.x [m]``)."""
    with path.open(newline="") as fh:
        rows = csv.reader(fh)
        header = [name.split(" [")[0] for name in next(rows, [])]
        missing = [c for c in _CSV_COLUMNS if c not in header]
        if missing:
            raise TrajectoryError(
                f"{path}: not a pose topic's CSV from posd export (no column {', '.join(missing)})"
            )
        at = [header.index(c) for c in _CSV_COLUMNS]
        t, x, y, theta = [], [], [], []
        for number, row in enumerate(rows, 2):
            try:
                sec, nsec, px, py, qz, qw = (row[k] for k in at)
                t.append(int(sec) * 1_000_000_000 + int(nsec))
                x.append(float(px))
                y.append(float(py))
                theta.append(_planar_yaw(float(qz), float(qw)))
            except (ValueError, IndexError) as exc:
                raise TrajectoryError(f"{path}: line {number}: {exc}") from None
    return _track(t, x, y, theta)


def read_mcap(path: Path, topic: str) -> Track:
    """A pose topic (``foxglove.PoseInFrame``) of a posd MCAP log."""
    from orjson import loads

    from services.audit.errors import AuditError
    from services.audit.mcap_read import McapLog

    try:
        log = McapLog.open(path, full_pass=False)
        log.check_topics([topic])
        t, x, y, theta = [], [], [], []
        for _topic, _log_time, _publish, payload in log.messages([topic]):
            msg = loads(payload)
            stamp, pose = msg["timestamp"], msg["pose"]
            t.append(int(stamp["sec"]) * 1_000_000_000 + int(stamp["nsec"]))
            x.append(float(pose["position"]["x"]))
            y.append(float(pose["position"]["y"]))
            q = pose["orientation"]
            theta.append(_planar_yaw(float(q["z"]), float(q["w"])))
    except AuditError as exc:
        raise TrajectoryError(str(exc)) from None
    except (ValueError, KeyError, TypeError) as exc:
        raise TrajectoryError(
            f"{path}: byte {log.at}: a message on {topic} is not a pose "
            f"({type(exc).__name__}: {exc})"
        ) from None
    if log.report.damage:
        raise TrajectoryError(f"{path}: {log.report.damage[0]}")
    return _track(t, x, y, theta)


def read_track(path: str | Path, topic: str) -> Track:
    """The trajectory in ``path`` (MCAP: its ``topic``; TUM; posd's CSV), by suffix."""
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"{path}: no such file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".mcap":
            return read_mcap(path, topic)
        if suffix == ".csv":
            return read_csv(path)
        if suffix in (".tum", ".txt"):
            return read_tum(path)
    except TrajectoryError as exc:
        text = str(exc)
        raise TrajectoryError(text if text.startswith(str(path)) else f"{path}: {text}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryError(f"{path}: cannot read it: {exc}") from None
    raise TrajectoryError(f"{path}: expected a .mcap, .tum (or .txt) or .csv file")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m bench.trajectory_metrics",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("estimate", metavar="ESTIMATE", help="MCAP log, TUM file or posd's pose CSV")
    p.add_argument(
        "truth", metavar="TRUTH", nargs="?", help="the same kinds (default: ESTIMATE's log)"
    )
    p.add_argument("--topic", default="/estimate/pose", help="ESTIMATE's pose topic (MCAP)")
    p.add_argument("--truth-topic", default="/truth/pose", help="TRUTH's pose topic (MCAP)")
    p.add_argument("--json", metavar="PATH", help="also write the metrics as JSON")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    truth_path = args.estimate if args.truth is None else args.truth
    try:
        if args.truth is None and Path(args.estimate).suffix.lower() != ".mcap":
            raise TrajectoryError(
                f"{args.estimate}: a TUM or CSV estimate needs a TRUTH file (only an MCAP log "
                "carries its own /truth/pose)"
            )
        estimate = read_track(args.estimate, args.topic)
        truth = read_track(truth_path, args.truth_topic)
        metrics = compare(estimate, truth)
    except TrajectoryError as exc:
        print(f"bench.trajectory_metrics: error: {exc}", file=sys.stderr)
        return 2
    doc: dict[str, Any] = {
        "estimate": str(args.estimate),
        "estimate_topic": args.topic if args.estimate.lower().endswith(".mcap") else None,
        "truth": str(truth_path),
        "truth_topic": args.truth_topic if str(truth_path).lower().endswith(".mcap") else None,
        **metrics.as_dict(),
    }
    print(f"{args.estimate} against {truth_path}:")
    print(f"  compared       {metrics.n_compared} truth samples over {metrics.span_s:.2f} s")
    print(f"  distance       {metrics.distance_m:.3f} m (the truth's path)")
    print(f"  end error      {metrics.end_error_m:.4f} m ({metrics.end_error_pct:.3f} % of it)")
    print(f"  heading error  {metrics.heading_error_deg:+.3f} deg at the end")
    print(f"  ATE RMS        {metrics.ate_rms_m:.4f} m")
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
        except OSError as exc:
            print(f"bench.trajectory_metrics: error: --json {args.json}: {exc}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
