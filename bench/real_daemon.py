"""A drive through the daemon's own code path (issue 13): ``posd``'s Daemon in-process on
a drive's config, offline (lockstep), its MCAP read back with the real ``mcap`` reader.

:func:`run_daemon` runs :class:`services.daemon.Daemon` exactly as ``posd run --config
CONFIG --offline --duration S`` does with the drive's ``POSD_*`` environment (e.g. for a
candump replay ``POSD_HAL__OPTIONS__REPLAY__LOCKSTEP=true
POSD_HAL__OPTIONS__TIME_SOURCE=frame``: each tick sends the log up to its time, the
sampler ticks back to back). With ``offline=False`` it is the config as is (a replay
thread at the recorded timing and the real-time ticker).

:func:`read_run` reads the MCAP back: the error model's ``/estimate/state`` (pose, sensor
errors, covariance per tick, exact floats), every ``/baseline/<name>/pose``,
``/truth/pose``, ``/estimate/start`` and the ``/sensor/*`` values the filter was fed, from
which :func:`frames_from_sensors` rebuilds the very :class:`SensorFrame` s of the run (the
pipeline's own rule). :func:`replay_estimators` steps fresh estimators through those
frames from the same start pose: equal poses show that the MCAP holds everything the
estimates came from.

Times: every pose of a run is on the daemon's tick clock (``t_ns`` fields; the MCAP's
log times less the recorded wall-monotonic offset); ``/truth/pose`` is the truth at each
tick's log time, stamped with the tick, so a run is scored against it whatever the
backend's clock.

As a command, that check on a log (or on a run it makes first):

    python -m bench.real_daemon LOG.mcap [--json PATH]
    python -m bench.real_daemon --config FILE --duration S [--env NAME=VALUE ...]
                                [--keep DIR] [--json PATH]

reads the MCAP back, prints its ticks, start pose and each estimator's final pose, and
steps fresh estimators through the ``/sensor/*`` values it holds from its
``/estimate/start`` (the geometry: the recorded ``[vehicle]``, else the recorded
backend's nominal one, as ``posd replay``): exit status 0 when every estimator's poses
and the error model's final sensor errors come out the same (within 1e-9 m and rad, at
the same times), 1 when not, 2 for a file or config that cannot be read. With
``--config`` the daemon runs offline (as ``posd run --offline``) on the config first,
with only the ``--env`` ``POSD_*`` variables, into a temporary directory (``--keep
DIR``: there instead).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import struct
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError

from fusion.types import Pose2D, SensorFrame, VehicleGeometry

WHEEL_ROLES = ("left_wheel", "right_wheel")

TORN_FILE_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    EOFError,
    ValueError,
    struct.error,
    OverflowError,
)
"""what mcap's stream reader raises at the torn end of a file cut short (``kill -9``, a
full disk): its own errors and EOF, a short or malformed field, and ``OverflowError``
for a chunk the writer was killed in the middle of (foxglove-sdk writes a chunk's record
length as u64 max until the chunk ends). The tolerant read-backs of the benches and the
tests stop there and keep what came before."""


class DaemonRunError(RuntimeError):
    """The daemon run or its MCAP cannot be evaluated; the message says why."""


@dataclass
class DaemonRun:
    """What the MCAP of one run holds, decoded.

    tick_t_ns: the fused ticks' times (``t_ns`` of /estimate/state); poses[name]: one
    Pose2D per fused tick for "error_model" and each baseline; truth: /truth/pose per tick
    (t_ns, x, y, theta), only ticks inside the track; sensor_errors: the last
    /estimate/state's; sensors: tick -> role -> /sensor message; sample_t_ns: tick -> role
    -> the HAL sample's own time (/raw/*); start_text: the
    daemon's "start from ground truth" diagnostic.
    """

    path: Path
    metadata: dict[str, dict[str, str]]
    tick_t_ns: list[int]
    poses: dict[str, list[Pose2D]]
    truth: list[Pose2D]
    sensor_errors: dict[str, float]
    sensors: dict[int, dict[str, dict[str, Any]]]
    sample_t_ns: dict[int, dict[str, int]]
    state_ticks: list[int]
    topics: set[str]
    start_text: str = ""
    start: Pose2D | None = None
    """/estimate/start: the pose the estimators started from (heading via the quaternion)"""
    final_state: dict[str, Any] | None = None
    """the last /estimate/state, decoded"""
    states: list[dict[str, Any]] = field(default_factory=list)
    """every /estimate/state, decoded, in tick order"""
    message_counts: dict[str, int] = field(default_factory=dict)
    complete: bool = False

    @property
    def period_ns(self) -> int:
        return round(1e9 / float(self.metadata["posd"]["rate_hz"]))

    @property
    def start_row(self) -> int | None:
        """The truth row the daemon says it started from ("... row N (log t ...")."""
        found = re.search(r" row (\d+) \(log t ", self.start_text)
        return None if found is None else int(found.group(1))

    @property
    def config(self) -> dict[str, Any]:
        """The effective config the run recorded (metadata ``posd.config_json``)."""
        text = self.metadata.get("posd", {}).get("config_json", "")
        return dict(json.loads(text)) if text else {}


def run_daemon(
    out_dir: str | Path,
    *,
    config: str | Path,
    duration_s: float,
    environ: Mapping[str, str] | None = None,
    offline: bool = True,
) -> tuple[Any, Path]:
    """Run the daemon on ``config``; returns (RunSummary, MCAP path).

    ``environ``: the ``POSD_*`` variables of the run (the drive's, e.g. the ones that make
    a log replay lockstep); the caller's own environment is not used, so the run is the
    config's, with the live view off unless ``environ`` sets ``POSD_LIVE__ENABLED``.
    ``offline``: ticks back to back (``--offline``); False: the real-time ticker. Raises
    :class:`services.config.ConfigFileError` for a bad config and :class:`DaemonRunError`
    when the run wrote no single MCAP file."""
    import io
    import logging

    from services.config import load_config
    from services.daemon import Daemon
    from services.sd_notify import Notifier

    environment = dict(environ or {})
    # no live view unless asked for: a bench run serves no one, and port 8765 is one per
    # machine (a daemon running beside it would get a "cannot listen" warning)
    environment.setdefault("POSD_LIVE__ENABLED", "false")
    cfg = load_config(
        config,
        environ=environment,
        cli={
            "daq.duration_s": duration_s,
            "mcap.out_dir": str(out_dir),
            "daq.offline": True if offline else None,
        },
    )
    # a vehicle's bus carries many IDs the DBC's subset leaves out: warned every second
    loggers = [logging.getLogger(name) for name in ("posd", "hal")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        daemon = Daemon(
            cfg, config_source=str(config), notifier=Notifier(environ={}), out=io.StringIO()
        )
        summary = daemon.run()
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)
    files = [Path(f) for f in summary.files]
    if len(files) != 1:
        raise DaemonRunError(f"expected one MCAP file in {out_dir}, the daemon wrote {files}")
    return summary, files[0]


def _theta_from_quaternion(q: Mapping[str, float]) -> float:
    return 2.0 * math.atan2(float(q["z"]), float(q["w"]))


def read_run(path: str | Path) -> DaemonRun:
    """Decode the MCAP of a daemon run (see :class:`DaemonRun`)."""
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    path = Path(path)
    channels: dict[int, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    counts: dict[str, int] = {}
    states: list[dict[str, Any]] = []
    baseline: dict[str, list[tuple[int, float, float, float]]] = {}
    truth_raw: list[tuple[int, float, float, float]] = []
    sensors: dict[int, dict[str, dict[str, Any]]] = {}
    sample_t: dict[int, dict[str, int]] = {}
    start_raw: list[tuple[int, float, float, float]] = []
    start_text = ""
    complete = False
    with path.open("rb") as fh:
        reader = StreamReader(fh, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    complete = True
                elif isinstance(record, Message):
                    topic = channels[record.channel_id]
                    counts[topic] = counts.get(topic, 0) + 1
                    if topic == "/estimate/state":
                        states.append(json.loads(record.data))
                    elif topic.startswith("/sensor/"):
                        msg = json.loads(record.data)
                        sensors.setdefault(int(msg["tick"]), {})[msg["role"]] = msg
                    elif topic.startswith("/raw/") and topic != "/raw/can":
                        msg = json.loads(record.data)
                        sample_t.setdefault(int(msg["tick"]), {})[msg["role"]] = int(msg["t_ns"])
                    elif topic in ("/truth/pose", "/estimate/start") or (
                        topic.startswith("/baseline/") and topic.endswith("/pose")
                    ):
                        msg = json.loads(record.data)
                        stamp = msg["timestamp"]
                        pose = msg["pose"]
                        row = (
                            int(stamp["sec"]) * 1_000_000_000 + int(stamp["nsec"]),
                            float(pose["position"]["x"]),
                            float(pose["position"]["y"]),
                            _theta_from_quaternion(pose["orientation"]),
                        )
                        if topic == "/truth/pose":
                            truth_raw.append(row)
                        elif topic == "/estimate/start":
                            start_raw.append(row)
                        else:
                            baseline.setdefault(topic.split("/")[2], []).append(row)
                    elif topic == "/diagnostics" and not start_text:
                        text = json.loads(record.data).get("message", "")
                        if text.startswith("start from ground truth"):
                            start_text = text
        except TORN_FILE_ERRORS as exc:
            raise DaemonRunError(f"{path}: unreadable MCAP: {type(exc).__name__}: {exc}") from exc
    if not states:
        raise DaemonRunError(f"{path}: no /estimate/state messages (nothing was fused)")
    meta = metadata.get("posd", {})
    try:
        offset = int(meta["wall_at_start_ns"]) - int(meta["monotonic_at_start_ns"])
    except (KeyError, ValueError) as exc:
        raise DaemonRunError(f"{path}: posd metadata without the clock pair: {exc}") from exc
    ticks = [int(s["t_ns"]) for s in states]
    poses: dict[str, list[Pose2D]] = {
        "error_model": [
            Pose2D(int(s["t_ns"]), float(s["x_m"]), float(s["y_m"]), float(s["theta_rad"]))
            for s in states
        ]
    }
    for name, rows in baseline.items():
        poses[name] = [Pose2D(t - offset, x, y, th) for t, x, y, th in rows]
    truth = [Pose2D(t - offset, x, y, th) for t, x, y, th in truth_raw]
    return DaemonRun(
        path=path,
        metadata=metadata,
        tick_t_ns=ticks,
        poses=poses,
        truth=truth,
        sensor_errors={k: float(v) for k, v in states[-1]["sensor_errors"].items()},
        sensors=sensors,
        sample_t_ns=sample_t,
        state_ticks=[int(s["tick"]) for s in states],
        topics=set(channels.values()),
        start_text=start_text,
        start=None if not start_raw else Pose2D(start_raw[0][0] - offset, *start_raw[0][1:]),
        final_state=states[-1],
        states=states,
        message_counts=counts,
        complete=complete,
    )


def frames_from_sensors(run: DaemonRun) -> list[SensorFrame]:
    """The SensorFrames the pipeline built for the fused ticks, from ``/sensor/*``
    (daq.pipeline.Pipeline's rules: a counter's distance is its increment (unit "m"), a
    bus wheel speed's distance is its held integral
    over the tick, the previous sample's speed until this sample's own time, this one's
    after it (speed x dt without an earlier valid sample); an invalid gyro or
    accelerometer value is replaced by its last valid filtered value, 0 before the
    first)."""
    frames: list[SensorFrame] = []
    last: dict[str, float] = {}
    held_speed: dict[str, tuple[float, int]] = {}
    prev_t: int | None = None
    for tick in run.state_ticks:
        msgs = run.sensors.get(tick)
        if msgs is None:
            raise DaemonRunError(f"{run.path}: no /sensor messages for fused tick {tick}")
        t_ns = int(next(iter(msgs.values()))["t_ns"])
        dt_s = run.period_ns / 1e9 if prev_t is None else (t_ns - prev_t) / 1e9
        if dt_s <= 0.0:
            dt_s = run.period_ns / 1e9
        prev_t = t_ns
        values: dict[str, float] = {}
        valid: dict[str, bool] = {}
        for role, msg in msgs.items():
            filtered = msg["filtered"]
            values[role] = math.nan if filtered is None else float(filtered)
            valid[role] = bool(msg["valid"])
            if role not in WHEEL_ROLES and valid[role] and math.isfinite(values[role]):
                last[role] = values[role]
        distance: dict[str, float] = {}
        for role in WHEEL_ROLES:
            if role in msgs and msgs[role].get("unit") == "m":  # a counter's increment
                increment = values[role]
                ok = valid.get(role, False) and math.isfinite(increment)
                distance[role] = increment if ok else math.nan
                continue
            speed = values.get(role, math.nan)
            previous = held_speed.get(role)
            if not valid.get(role, False) or not math.isfinite(speed):
                held_speed.pop(role, None)
                distance[role] = math.nan
                continue
            sample_t = run.sample_t_ns[tick][role]
            held_speed[role] = (speed, sample_t)
            begin = t_ns - round(dt_s * 1e9)
            if previous is None or sample_t == previous[1] or not begin < sample_t <= t_ns:
                distance[role] = speed * dt_s
            else:
                distance[role] = (
                    previous[0] * (sample_t - begin) + speed * (t_ns - sample_t)
                ) / 1e9
        d_left = distance["left_wheel"]
        d_right = distance["right_wheel"]
        wheels_ok = (
            valid.get("left_wheel", False)
            and valid.get("right_wheel", False)
            and math.isfinite(d_left)
            and math.isfinite(d_right)
        )
        gyro_ok = valid.get("yaw_rate", False)
        accel_ok = valid.get("accel_x", False) and valid.get("accel_y", False)

        def held(role: str, ok: bool, values: dict[str, float] = values) -> float:
            value = values.get(role, math.nan)
            if ok and math.isfinite(value):
                return value
            return last.get(role, 0.0)

        frames.append(
            SensorFrame(
                t_ns=t_ns,
                dt_s=dt_s,
                d_left_m=d_left if wheels_ok else 0.0,
                d_right_m=d_right if wheels_ok else 0.0,
                yaw_rate_rps=held("yaw_rate", gyro_ok),
                accel_x_mps2=held("accel_x", accel_ok),
                accel_y_mps2=held("accel_y", accel_ok),
                wheels_valid=wheels_ok,
                gyro_valid=gyro_ok,
                accel_valid=accel_ok,
            )
        )
    return frames


def replay_estimators(
    frames: Sequence[SensorFrame],
    start: Pose2D,
    geometry: VehicleGeometry,
    fusion_doc: Mapping[str, Any],
) -> tuple[dict[str, list[Pose2D]], dict[str, float]]:
    """Fresh estimators (the daemon's adapter, daq.estimators.Estimators) stepped through
    ``frames`` from ``start``: poses per estimator, the error model's final errors."""
    from daq.estimators import Estimators

    estimators = Estimators(geometry, dict(fusion_doc), start)
    poses: dict[str, list[Pose2D]] = {"error_model": []}
    errors: dict[str, float] = {}
    for frame in frames:
        result = estimators.step(frame)
        for name, pose in result.baselines.items():
            poses.setdefault(name, []).append(pose)
        if result.output is None:
            raise DaemonRunError(f"replayed fusion step failed at {frame.t_ns}: {result.error}")
        poses["error_model"].append(result.output.pose)
        errors = {
            str(n): float(v)
            for n, v in zip(result.output.error_names, result.output.error_estimates, strict=False)
        }
    return poses, errors


def max_pose_difference(a: Sequence[Pose2D], b: Sequence[Pose2D]) -> dict[str, float]:
    """Largest |difference| of position (m) and heading (rad) over paired poses; the
    count must match (a missing pose is an infinite difference)."""
    if len(a) != len(b) or not a:
        return {"position_m": math.inf, "heading_rad": math.inf, "n": float(min(len(a), len(b)))}
    position = max(math.hypot(p.x_m - q.x_m, p.y_m - q.y_m) for p, q in zip(a, b, strict=True))
    heading = max(
        abs(math.remainder(p.theta_rad - q.theta_rad, 2.0 * math.pi))
        for p, q in zip(a, b, strict=True)
    )
    time_ok = all(p.t_ns == q.t_ns for p, q in zip(a, b, strict=True))
    return {"position_m": position, "heading_rad": heading, "n": float(len(a)), "same_t": time_ok}


def temporary_out_dir() -> tempfile.TemporaryDirectory[str]:
    return tempfile.TemporaryDirectory(prefix="posd-real-")


# -- the command ---------------------------------------------------------------------------

SAME_WITHIN = 1e-9
"""m and rad: the replayed estimators' poses against the MCAP's"""


def check_log(path: str | Path) -> dict[str, Any]:
    """The command's check of one MCAP (see the module docstring); raises
    :class:`DaemonRunError` or ``services.audit.errors.AuditError``."""
    from services.audit.mcap_read import McapLog
    from services.audit.replay import recorded_config, replay_geometry

    run = read_run(path)
    if run.start is None:
        raise DaemonRunError(f"{path}: no /estimate/start (a rotated file after the first?)")
    recorded = recorded_config(McapLog.open(path, full_pass=False))
    geometry = replay_geometry(recorded, recorded)
    poses, errors = replay_estimators(
        frames_from_sensors(run), run.start, geometry, run.config.get("fusion") or {}
    )
    estimators: dict[str, Any] = {}
    for name, replayed in poses.items():
        diff = max_pose_difference(replayed, run.poses.get(name, []))
        last = run.poses[name][-1] if run.poses.get(name) else None
        estimators[name] = {
            **diff,
            "final": None if last is None else [last.x_m, last.y_m, last.theta_rad],
            "same": bool(
                diff.get("same_t")
                and diff["position_m"] <= SAME_WITHIN
                and diff["heading_rad"] <= SAME_WITHIN
            ),
        }
    return {
        "path": str(path),
        "complete": run.complete,
        "ticks": len(run.tick_t_ns),
        "start": [run.start.x_m, run.start.y_m, run.start.theta_rad],
        "estimators": estimators,
        "sensor_errors": run.sensor_errors,
        "sensor_errors_same": errors == run.sensor_errors,
        "same": errors == run.sensor_errors and all(e["same"] for e in estimators.values()),
    }


def _text(check: dict[str, Any]) -> str:
    x, y, theta = check["start"]
    lines = [
        f"{check['path']}{'' if check['complete'] else ' (not closed: read to its end)'}",
        f"  ticks          {check['ticks']} fused, started at ({x:.3f}, {y:.3f}) m, "
        f"{theta:.4f} rad",
        f"  {'estimator':<18} {'final x, y (m), heading (rad)':<32} replayed from /sensor/*",
    ]
    for name, e in check["estimators"].items():
        final = "-" if e["final"] is None else "({:.3f}, {:.3f}), {:.4f}".format(*e["final"])
        verdict = (
            "same"
            if e["same"]
            else f"differs: {e['position_m']:.3g} m, {e['heading_rad']:.3g} rad "
            f"over {int(e['n'])} poses"
        )
        lines.append(f"  {name:<18} {final:<32} {verdict}")
    same = "same" if check["sensor_errors_same"] else "differ"
    lines.append(f"  sensor errors  {len(check['sensor_errors'])} final estimates: {same}")
    verdict = "holds" if check["same"] else "does NOT hold"
    lines.append(f"  the MCAP {verdict} everything its estimates came from")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m bench.real_daemon",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("log", metavar="LOG.mcap", nargs="?", help="a posd MCAP log to check")
    p.add_argument("--config", metavar="FILE", help="run the daemon offline on FILE first")
    p.add_argument("--duration", metavar="S", type=float, help="with --config: seconds")
    p.add_argument(
        "--env",
        metavar="NAME=VALUE",
        action="append",
        default=[],
        help="with --config: a POSD_* variable of the run (repeatable)",
    )
    p.add_argument("--keep", metavar="DIR", help="with --config: write the MCAP here")
    p.add_argument("--json", metavar="PATH", help="also write the check as JSON")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from services.audit.errors import AuditError
    from services.config import ConfigFileError

    parser = _parser()
    args = parser.parse_args(argv)
    if (args.log is None) == (args.config is None):
        parser.error("give LOG.mcap or --config FILE --duration S")
    if args.config is not None and (args.duration is None or not args.duration > 0):
        parser.error("--config needs --duration S (seconds > 0)")
    environ: dict[str, str] = {}
    for item in args.env:
        name, sep, value = item.partition("=")
        if not sep or not name.startswith("POSD_"):
            parser.error(f"--env {item!r}: expected POSD_NAME=VALUE")
        environ[name] = value
    try:
        if args.config is None:
            check = check_log(args.log)
        else:
            with contextlib.ExitStack() as stack:
                out = args.keep or stack.enter_context(temporary_out_dir())
                _summary, path = run_daemon(
                    out, config=args.config, duration_s=args.duration, environ=environ
                )
                check = check_log(path)
                if args.keep is None:
                    check["path"] = f"{path.name} (a run of {args.config}, not kept)"
    except (DaemonRunError, AuditError, ConfigFileError) as exc:
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        print(f"bench.real_daemon: error: {first}", file=sys.stderr)
        return 2
    with contextlib.suppress(BrokenPipeError):  # e.g. `| head`
        print(_text(check))
    if args.json:
        Path(args.json).write_text(json.dumps(check, indent=2) + "\n")
    return 0 if check["same"] else 1


if __name__ == "__main__":
    sys.exit(main())
