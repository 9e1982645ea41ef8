"""``posd fleet simulate``: a fleet of virtual robots, N robots x D days of logs, each robot
with its own tyres, track and gyro and, if asked, a wear; so that ``posd fleet scan`` and
``posd fleet report`` are tested on data whose answer is known.

Every log is a ``posd run --offline`` of the virtual robot (:mod:`hal.virtual`), run by
:class:`services.daemon.Daemon` in this process (``--workers N``: as Dask tasks on an
embedded ``LocalCluster`` of N processes, one run per task), with ``mcap.robot_id`` set
to the robot and the run's recorded start time (``wall_at_start_ns``, hence every
message's log time) on its day. Nothing of the simulator's defaults changes: a robot is
the default robot with four of its *existing* parameters set ([hal.options.params],
recorded in the log's config like any other option):

- ``encoder.wheel_radius_left_m`` / ``wheel_radius_right_m``: the tyres' true effective
  rolling radii (the config still states the nominal 33.0 mm);
- ``geometry.track_true_m``: the true effective track (the config states 160 mm);
- ``gyro.turn_on_bias_dps``: the fixed part of the gyro's zero-rate offset (each run
  still adds the simulator's per-run spread, ``turn_on_bias_sigma_dps``).

**Manufacturing tolerances** (assumptions, 1 sigma, drawn per robot around the calibrated
robot of :mod:`hal.virtual.params` with ``--seed``): :data:`TYRE_RADIUS_SIGMA_M` each
tyre (the calibrated pair differs by 0.06 mm: moulded rubber tyres), :data:`TRACK_SIGMA_M`
(where the rounded tyres' contact lines sit) and :data:`GYRO_BIAS_SIGMA_DPS` (a unit's
zero-rate offset left after the one-time trim).

**Wear** (``--wear 'ROBOT:FIELD=VALUE[,FIELD=VALUE...]'``, :class:`Wear`): per day since
the first, a tyre's radius shrinks (``left_tyre_mm_per_day``, ``right_tyre_mm_per_day``),
the effective track moves (``track_mm_per_day``), the gyro's fixed bias walks
(``gyro_bias_dps_per_day``). ``ROBOT`` is a robot id (``sim-02``) or its index (``2``).

**The clock.** A robot's log of day ``d`` starts at ``--start-date`` + ``d`` days, at a
seeded time between 08:00 and 16:00 UTC. The daemon takes its wall-clock origin from
:meth:`hal.clock.WallClock.capture` (every log time is monotonic time plus that one
offset); the run is given :func:`wall_clock_at`, which takes the chosen start instead, so
the recorded start, the message log times and their spacing are those of a run on that
day (the file *names* keep the real time of writing; the directories name the day).

**The scenario**: ``slalom_loop`` of the shipped scenario file by default (the whole
programme inlined into the log's config): left and right turns at 1.0-1.2 m/s with a
stop every 13.5 s, the shipped scenario in which the wheel scale factors are observable
in a short run (the turns' lateral acceleration observes their common mode, the gyro
their difference; the stops the gyro bias). The paper's runs drive once for 10 s and
stop: their wheel-scale estimates stay near their prior and scatter run to run with slip.
A scenario's own ``sensors`` settings win over the robot's (``stops_dither`` fixes the
gyro's bias for every robot).

Outputs in ``--out DIR``: ``<robot>/<YYYY-MM-DD>/<prefix>-*.mcap`` and
``simulated-fleet.json``, the known answer: each robot's parameters and wear and, per log,
its start, seed, files and the true sensor errors in the filter's convention
(``wheel_scale_X = r_nominal / r_true - 1``, ``track_correction_m = W_true - W_nominal``,
``gyro_bias_rps`` the run's turn-on bias). The environment's ``POSD_*`` variables are not
applied: a fleet depends only on the command's arguments (and ``--config``).
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from datetime import UTC, date, datetime, timedelta
from pathlib import Path
from typing import Any

from hal.clock import WallClock, monotonic_ns
from services.fleet.errors import FleetError, FleetInputError, FleetOutputError

TYRE_RADIUS_SIGMA_M = 0.05e-3
"""1-sigma spread of a tyre's effective rolling radius between robots, m (assumption)"""
TRACK_SIGMA_M = 1.0e-3
"""1-sigma spread of the effective track between robots, m (assumption)"""
GYRO_BIAS_SIGMA_DPS = 0.2
"""1-sigma spread of a gyro unit's fixed zero-rate offset, deg/s (assumption: 4.4 mV)"""
SCENARIO = "slalom_loop"
DURATION_S = 20.0
"""simulated seconds per log (default)"""
START_DATE = date(2026, 11, 2)
"""the first day of the fleet (default; a fixed date keeps a seed's fleet reproducible)"""
DAY_START_HOUR = 8
DAY_HOURS = 8.0
"""a day's log starts between DAY_START_HOUR and DAY_START_HOUR + DAY_HOURS, UTC"""
TRUTH_FILE = "simulated-fleet.json"
ROBOT_PREFIX = "sim-"


# -- robots and their wear ------------------------------------------------------------------


@dataclass(frozen=True)
class Wear:
    """What changes per day since the robot's first log (0: nothing)."""

    left_tyre_mm_per_day: float = 0.0
    """radius the left tyre loses a day, mm"""
    right_tyre_mm_per_day: float = 0.0
    """radius the right tyre loses a day, mm"""
    track_mm_per_day: float = 0.0
    """change of the effective track a day, mm"""
    gyro_bias_dps_per_day: float = 0.0
    """change of the gyro's fixed zero-rate offset a day, deg/s"""

    def __bool__(self) -> bool:
        return any(getattr(self, f.name) != 0.0 for f in fields(self))


WEAR_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(Wear))


def parse_wear(text: str) -> tuple[str, Wear]:
    """``'ROBOT:FIELD=VALUE[,FIELD=VALUE...]'`` -> (robot, wear); a bad spec is a
    :class:`FleetInputError` naming what is wrong."""
    robot, sep, rest = text.partition(":")
    robot = robot.strip()
    if not sep or not robot or not rest.strip():
        raise FleetInputError(
            f"--wear {text!r}: expected ROBOT:FIELD=VALUE[,FIELD=VALUE...], e.g. "
            f"'{ROBOT_PREFIX}01:right_tyre_mm_per_day=0.1'"
        )
    values: dict[str, float] = {}
    for item in rest.split(","):
        name, eq, value = item.partition("=")
        name = name.strip()
        if not eq:
            raise FleetInputError(f"--wear {text!r}: {item.strip()!r} is not FIELD=VALUE")
        if name not in WEAR_FIELDS:
            import difflib

            near = difflib.get_close_matches(name, WEAR_FIELDS, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise FleetInputError(
                f"--wear {text!r}: unknown field {name!r}{hint}; fields: {', '.join(WEAR_FIELDS)}"
            )
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            raise FleetInputError(f"--wear {text!r}: {name}: expected a number, got {value!r}")
        values[name] = number
    return robot, Wear(**values)


@dataclass(frozen=True)
class Robot:
    """One virtual robot of the fleet: its true parts on its first day, and its wear."""

    robot_id: str
    index: int
    wheel_radius_left_m: float
    wheel_radius_right_m: float
    track_true_m: float
    gyro_turn_on_bias_dps: float
    wear: Wear = field(default_factory=Wear)

    def on_day(self, day: float) -> dict[str, dict[str, float]]:
        """The simulator parameters ([hal.options.params]) of a run on ``day`` (days
        since the first)."""
        w, mm = self.wear, 1e-3 * day
        return {
            "encoder": {
                "wheel_radius_left_m": self.wheel_radius_left_m - w.left_tyre_mm_per_day * mm,
                "wheel_radius_right_m": self.wheel_radius_right_m - w.right_tyre_mm_per_day * mm,
            },
            "geometry": {"track_true_m": self.track_true_m + w.track_mm_per_day * mm},
            "gyro": {
                "turn_on_bias_dps": self.gyro_turn_on_bias_dps + w.gyro_bias_dps_per_day * day
            },
        }


def robot_id(index: int) -> str:
    return f"{ROBOT_PREFIX}{index:02d}"


def make_robots(n: int, seed: int = 0, wear: Mapping[str, Wear] | None = None) -> list[Robot]:
    """``n`` robots drawn around the calibrated robot's true parts with the tolerances
    above (seeded: the same ``seed`` and ``n`` give the same robots, and robot ``i`` does
    not depend on ``n``); ``wear`` by robot id or index."""
    import numpy as np

    from hal.virtual.params import SimulatorParams

    base = SimulatorParams()
    by_id: dict[str, Wear] = {}
    for key, value in (wear or {}).items():  # an index stands for its robot's id
        rid = robot_id(int(key)) if key.isdigit() and int(key) < n else key
        if rid in by_id:
            raise FleetInputError(f"--wear {key}: robot {rid!r} has a --wear already")
        by_id[rid] = value
    robots: list[Robot] = []
    for i in range(n):
        rng = np.random.default_rng([seed, i, 0x5EED])
        dl, dr, dw, db = rng.standard_normal(4)
        rid = robot_id(i)
        robots.append(
            Robot(
                robot_id=rid,
                index=i,
                wheel_radius_left_m=base.encoder.wheel_radius_left_m + dl * TYRE_RADIUS_SIGMA_M,
                wheel_radius_right_m=base.encoder.wheel_radius_right_m + dr * TYRE_RADIUS_SIGMA_M,
                track_true_m=base.geometry.track_true_m + dw * TRACK_SIGMA_M,
                gyro_turn_on_bias_dps=base.gyro.turn_on_bias_dps + db * GYRO_BIAS_SIGMA_DPS,
                wear=by_id.pop(rid, Wear()),
            )
        )
    if by_id:
        known = f"{robot_id(0)}..{robot_id(n - 1)} or 0..{n - 1}" if n else "none"
        raise FleetInputError(f"--wear: no robot {sorted(by_id)[0]!r} in the fleet ({known})")
    return robots


# -- the clock ------------------------------------------------------------------------------


def wall_clock_at(wall_at_start_ns: int) -> Callable[[], WallClock]:
    """A :class:`services.daemon.Daemon` ``wall_clock`` whose origin reads
    ``wall_at_start_ns`` at the moment the run takes it (instead of the system's): the run
    records that start and stamps every message with it plus the elapsed monotonic time."""

    def capture() -> WallClock:
        return WallClock(monotonic_at_start_ns=monotonic_ns(), wall_at_start_ns=wall_at_start_ns)

    return capture


# -- the runs -------------------------------------------------------------------------------


def _run_seed(seed: int, robot: int, day: int) -> int:
    """The simulator seed of one run (its slip, noise and per-run sensor draws)."""
    import numpy as np

    return int(np.random.SeedSequence([seed, robot, day]).generate_state(1)[0])


def _start_of(seed: int, robot: int, day: int, first: date) -> datetime:
    import numpy as np

    rng = np.random.default_rng([seed, robot, day, 0x57A7])
    minutes = int(rng.integers(0, round(DAY_HOURS * 60)))
    midnight = datetime(first.year, first.month, first.day, tzinfo=UTC) + timedelta(days=day)
    return midnight + timedelta(hours=DAY_START_HOUR, minutes=minutes)


def _flat(prefix: str, tree: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(_flat(f"{prefix}{key}.", value))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _scenario_table(name: str) -> dict[str, Any]:
    from hal.errors import ConfigError
    from hal.virtual.scenario import default_scenarios_path, load_scenarios

    try:
        scenarios = load_scenarios(default_scenarios_path())
    except ConfigError as exc:  # pragma: no cover - the shipped file
        raise FleetError(str(exc)) from None
    if name not in scenarios:
        raise FleetInputError(
            f"--scenario {name!r}: not in {default_scenarios_path()}; known: {', '.join(scenarios)}"
        )
    return scenarios[name].model_dump(mode="json", exclude_defaults=True)


@dataclass
class SimulatedLog:
    robot_id: str
    day: int
    start_utc: str
    seed: int
    files: list[str]
    params: dict[str, dict[str, float]]
    """the run's [hal.options.params]"""
    truth: dict[str, float]
    """the true sensor errors, in the filter's convention"""


@dataclass
class SimulateResult:
    out_dir: str
    truth_file: str
    robots: list[Robot]
    logs: list[SimulatedLog]
    days: int
    duration_s: float
    scenario: str
    wall_seconds: float

    def text(self) -> str:
        lines = [
            f"posd fleet simulate: {len(self.robots)} robots x {self.days} days = "
            f"{len(self.logs)} logs of {self.duration_s:g} s ({self.scenario}) in "
            f"{self.wall_seconds:.1f} s",
            f"  {'robot':<10} {'r_left mm':>10} {'r_right mm':>10} {'track mm':>9} "
            f"{'gyro dps':>9}  wear",
        ]
        for r in self.robots:
            wear = ", ".join(f"{k}={v:g}" for k, v in asdict(r.wear).items() if v) or "-"
            lines.append(
                f"  {r.robot_id:<10} {r.wheel_radius_left_m * 1e3:10.3f} "
                f"{r.wheel_radius_right_m * 1e3:10.3f} {r.track_true_m * 1e3:9.2f} "
                f"{r.gyro_turn_on_bias_dps:9.3f}  {wear}"
            )
        lines.append(f"  logs          {self.out_dir}/<robot>/<YYYY-MM-DD>/")
        lines.append(f"  known answer  {self.truth_file}")
        return "\n".join(lines)


def _truth(config: Any, seed: int) -> dict[str, float]:
    """The run's true sensor errors (filter convention); the gyro bias is the one of the
    run's first sample (the simulator's own draw for this seed: the robot is built and
    sampled once, as the run itself will)."""
    from hal.registry import create_backend
    from hal.virtual.simulator import VirtualRobot

    backend: Any = create_backend(config.hal)
    sim = backend.params
    enc, geo = sim.encoder, sim.geometry
    first = VirtualRobot(sim, backend.scenario, seed).sample().truth
    return {
        "wheel_scale_left": enc.wheel_radius_nominal_m / enc.wheel_radius_left_m - 1,
        "wheel_scale_right": enc.wheel_radius_nominal_m / enc.wheel_radius_right_m - 1,
        "track_correction_m": geo.track_true_m - geo.track_nominal_m,
        "gyro_bias_rps": first.gyro_bias_rps,
    }


def _check_parts(robots: Sequence[Robot], days: int) -> None:
    last = max(days - 1, 0)
    for r in robots:
        p = r.on_day(last)
        worn = [
            f"{name} {value * 1e3:.3f} mm"
            for name, value in (*p["encoder"].items(), *p["geometry"].items())
            if not value > 0
        ]
        if worn:
            raise FleetInputError(f"--wear {r.robot_id}: by day {last} {worn[0]}: worn to nothing")


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise FleetOutputError(f"--out {out}: not a directory")
    if out.is_dir() and next(out.rglob("*.mcap"), None) is not None:
        raise FleetOutputError(
            f"--out {out}: already holds MCAP files (a fleet goes into a new or empty directory)"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FleetOutputError(f"--out {out}: cannot create: {exc.strerror or exc}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise FleetOutputError(f"--out {out}: cannot create files in it")


@dataclass(frozen=True)
class _Job:
    """One run to simulate (what a Dask task needs: plain data)."""

    robot_id: str
    day: int
    start_utc: str
    seed: int
    where: str
    config: str | None
    overrides: dict[str, Any]
    params: dict[str, dict[str, float]]


def run_job(job: _Job) -> SimulatedLog:
    """Run the virtual robot once (in this process, or as a Dask task on a worker)."""
    from services.config import ConfigFileError, load_config
    from services.daemon import STOPPED_BY_DURATION, Daemon

    try:
        cfg = load_config(job.config, environ={}, cli=job.overrides)
    except ConfigFileError as exc:
        raise FleetInputError(f"{job.robot_id} day {job.day}: {exc}") from None
    truth = _truth(cfg, job.seed)
    where = Path(job.where)
    where.mkdir(parents=True, exist_ok=True)
    before = set(where.glob("*.mcap"))
    start = datetime.fromisoformat(job.start_utc)
    # the runs' warnings (a wheel slip, ...) are in their logs' /diagnostics; on stderr
    # they would be a fleet's worth of noise
    daemon_log = logging.getLogger("posd")
    level = daemon_log.level
    daemon_log.setLevel(logging.ERROR)
    try:
        summary = Daemon(
            cfg,
            config_source=job.config or "",
            out=io.StringIO(),
            wall_clock=wall_clock_at(int(start.timestamp()) * 1_000_000_000),
        ).run()
    finally:
        daemon_log.setLevel(level)
    files = sorted(str(p) for p in set(where.glob("*.mcap")) - before)
    if summary.stopped_by in ("SIGINT", "SIGTERM"):  # Ctrl-C stopped the run, not its end
        raise KeyboardInterrupt
    if summary.stopped_by != STOPPED_BY_DURATION or not files:
        raise FleetError(
            f"{job.robot_id} day {job.day}: the virtual robot's run failed "
            f"({summary.stopped_by}: {summary.stop_reason})"
        )
    return SimulatedLog(job.robot_id, job.day, job.start_utc, job.seed, files, job.params, truth)


def _run_jobs(
    jobs: Sequence[_Job], workers: int, progress: Callable[[str], None] | None
) -> list[SimulatedLog]:
    """Each job in this process (``workers`` 1), or as a Dask task on an embedded
    ``LocalCluster`` of ``workers`` processes; in the jobs' order."""

    def done(log: SimulatedLog) -> None:
        if progress is not None:
            progress(
                f"{log.robot_id} day {log.day} ({log.start_utc[:16]} UTC): "
                f"{len(log.files)} file(s) in {Path(log.files[0]).parent}"
            )

    if workers <= 1 or len(jobs) <= 1:
        logs = []
        for job in jobs:
            logs.append(run_job(job))
            done(logs[-1])
        return logs
    from services.fleet.scan import Cluster, _completed

    cluster = Cluster(None, min(workers, len(jobs)), processes=True)
    try:
        futures = {
            cluster.client.submit(run_job, job, pure=False, retries=0): i
            for i, job in enumerate(jobs)
        }
        out: list[SimulatedLog | None] = [None] * len(jobs)
        for i, log, error in _completed(cluster.client, futures):
            if isinstance(error, FleetError):
                raise error
            if error is not None:  # a worker that died (KilledWorker), a bug
                raise FleetError(
                    f"{jobs[i].robot_id} day {jobs[i].day}: the simulation task failed: "
                    f"{type(error).__name__}: {' '.join(str(error).split())}"
                )
            out[i] = log
            done(log)
    finally:
        cluster.close()
    return [log for log in out if log is not None]


def simulate(
    out: str | os.PathLike[str],
    *,
    robots: int,
    days: int,
    wear: Sequence[str] | Mapping[str, Wear] = (),
    duration_s: float = DURATION_S,
    seed: int = 0,
    start_date: date = START_DATE,
    scenario: str = SCENARIO,
    config: str | None = None,
    workers: int = 1,
    progress: Callable[[str], None] | None = None,
) -> SimulateResult:
    """Write the fleet's logs into ``out`` (see the module docstring). ``wear``: specs
    (``'ROBOT:FIELD=VALUE,...'``) or robot -> :class:`Wear`. ``workers`` > 1: the runs as
    Dask tasks on an embedded ``LocalCluster`` of that many processes (the same runs: each
    has its own seed and start; only the daemon's real start-up, a few tens of ms between
    the recorded start and the first tick, differs from run to run either way).
    ``progress``: called with a line per log written."""
    import time

    from services.config import ConfigFileError, load_config

    if robots < 1 or days < 1:
        raise FleetInputError("--robots and --days: at least 1 each")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise FleetInputError(f"--duration {duration_s}: expected simulated seconds > 0")
    if isinstance(wear, Mapping):
        wear_by_robot = dict(wear)
    else:
        wear_by_robot = {}
        for spec in wear:
            rid, w = parse_wear(spec)
            if rid in wear_by_robot:
                raise FleetInputError(f"--wear {spec!r}: robot {rid!r} has a --wear already")
            wear_by_robot[rid] = w
    fleet = make_robots(robots, seed, wear_by_robot)
    _check_parts(fleet, days)
    scenario_table = _scenario_table(scenario)
    out_dir = Path(out)
    if config is not None:  # checked before anything is written
        try:
            base = load_config(config, environ={})
        except ConfigFileError as exc:
            raise FleetInputError(f"--config {str(exc).splitlines()[0]}") from None
        if base.hal.backend != "virtual":
            raise FleetInputError(
                f"--config {config}: hal.backend is {base.hal.backend!r}; the fleet is "
                "simulated on the 'virtual' backend"
            )
        config = os.path.abspath(config)  # (a worker's working directory may differ)
    _check_out(out_dir)
    started = time.perf_counter()
    jobs: list[_Job] = []
    for robot in fleet:
        for day in range(days):
            params = robot.on_day(day)
            run_seed = _run_seed(seed, robot.index, day)
            start = _start_of(seed, robot.index, day, start_date)
            where = out_dir.absolute() / robot.robot_id / start.date().isoformat()
            overrides = {
                "daq.duration_s": duration_s,
                "daq.offline": True,
                "mcap.out_dir": str(where),
                "mcap.robot_id": robot.robot_id,
                "live.enabled": False,
                "hal.options.seed": run_seed,
                "hal.options.scenario": scenario_table,
                **_flat("hal.options.params.", params),
            }
            jobs.append(
                _Job(
                    robot.robot_id,
                    day,
                    start.isoformat(),
                    run_seed,
                    str(where),
                    config,
                    overrides,
                    params,
                )
            )
    logs = _run_jobs(jobs, workers, progress)
    truth_path = out_dir / TRUTH_FILE
    doc = {
        "software": "posd fleet simulate",
        "robots": [{**asdict(r), "wear": asdict(r.wear)} for r in fleet],
        "days": days,
        "duration_s": duration_s,
        "seed": seed,
        "start_date": start_date.isoformat(),
        "scenario": scenario,
        "tolerances_1sigma": {
            "tyre_radius_m": TYRE_RADIUS_SIGMA_M,
            "track_m": TRACK_SIGMA_M,
            "gyro_bias_dps": GYRO_BIAS_SIGMA_DPS,
        },
        "logs": [asdict(log) for log in logs],
    }
    try:
        truth_path.write_text(json.dumps(doc, indent=2) + "\n")
    except OSError as exc:
        raise FleetOutputError(f"{truth_path}: cannot write: {exc.strerror or exc}") from None
    return SimulateResult(
        str(out_dir),
        str(truth_path),
        fleet,
        logs,
        days,
        duration_s,
        scenario,
        time.perf_counter() - started,
    )


def parse_date(text: str) -> date:
    if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", text):
        raise ValueError(text)
    return date.fromisoformat(text)
