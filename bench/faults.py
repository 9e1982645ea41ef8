"""Faults and bad inputs, counted (issue 16): what posd was given, and what came of it.

    python -m bench.faults --json PATH [--seed S] [--configs N] [--kills N]
                           [--only CATEGORY ...]

Every case runs ``posd`` as a user would (``python -m services.cli`` in a subprocess,
the live view off, a timeout per command) and ends in one outcome:

- ``ok``: what should happen happened (a bad input refused with a one-line error and
  exit status 2; a fault survived, reported, and everything recorded readable);
- ``crashed``: a traceback, or an exit status other than the case's expected ones;
- ``hung``: the command did not end within its timeout (killed);
- ``lost_data``: a log that cannot be read back (``posd inspect`` fails), or a run that
  lost what it wrote;
- ``wrong_output``: it ran but said or wrote something wrong (a non-finite pose, a config
  that ``check-config`` accepted and ``run`` then refused, a log file with a mode the
  umask widened, a removal nobody reported).

Categories (each with issue 16's own cases among them):

=================  ===================================================================
config_values      a shipped config (``virtual.toml``: offline; ``can-mcu-virtual.toml``:
                   its MCU emulator in real time) with one value changed, issue 16 item
                   2's six values first, then ``--configs`` random numeric fields set to
                   hostile values (0, -1, 1e-320, +-1e308, +-inf, nan, 2^63, 1e30, a
                   string) or, every other case, the shipped value x10, /10, negated
                   or + 1 (values a check may let through): refused by
                   ``check-config`` in one line per problem, or run 2 s with a finite
                   pose and a readable log
environment        ``POSD_*`` variables without ``__``, unknown or misspelt (item 4):
                   ``check-config`` exit 2 naming the variable
sensor_faults      the virtual robot weaving (``slalom_loop``) with each
                   ``[[hal.options.faults]]`` kind (at 15 s of 25 s): the run ends
                   normally, the fault is counted in the summary, the pose is finite,
                   the log reads back
kill9              ``posd run`` killed with SIGKILL at a random time (``--kills``): the
                   file it was writing reads back (``posd inspect``), losing at most the
                   flush interval plus 1 s of what was sent before the kill
logdir_removed     the log directory removed mid-run (item 1): exit 0, the removal on
                   stderr, a new readable file holding the ticks after it
umask              ``umask 000`` (item 5): directories 0750, logs 0640
output_paths       a ``--json`` that is a directory or under a file, an ``--out`` under a
                   file (item 7): refused before the first tick (exit 2, no log written)
hostile_logs       a real log cut short, with bytes flipped, or replaced by garbage,
                   through ``inspect``, ``export`` and ``replay``: exit 0 or 2, one line
                   on stderr when 2, never a traceback or a hang
=================  ===================================================================

JSON (``--json PATH``)::

    {"seed": int, "wall_s": float, "all_zero": bool,
     "categories": {name: {"tried": int, "ok": int, "crashed": int, "hung": int,
                           "lost_data": int, "wrong_output": int,
                           "cases": [{"case": str, "outcome": str, "detail": str}]}}}

Exit status 0 when every category's crashed, hung, lost_data and wrong_output are 0, 1
otherwise, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"
OUTCOMES = ("ok", "crashed", "hung", "lost_data", "wrong_output")
TIMEOUT_S = 120.0
"""per command: the longest case runs ~10 s on a quiet machine"""
HOSTILE_VALUES: tuple[Any, ...] = (
    0, -1, 1e-320, 1e308, -1e308, math.inf, -math.inf, math.nan, 2**63, 1e30, "x",
)  # fmt: skip
ISSUE_CASES: tuple[tuple[str, tuple[str | int, ...], Any], ...] = (
    ("virtual.toml", ("prefilter", "gyro_cutoff_hz"), 1e-320),
    ("virtual.toml", ("start", "theta_rad"), math.inf),
    ("virtual.toml", ("fusion", "accel_resolution_mps2"), 1e308),
    ("virtual.toml", ("start", "x_m"), -math.inf),
    ("can-mcu-virtual.toml", ("hal", "channels", 2, "options", "zero_volts"), 2**63),
    ("can-mcu-virtual.toml", ("hal", "channels", 2, "options", "v_ref"), 1e30),
)
"""issue 16 item 2: each crashed or corrupted ``posd run`` once"""
RANDOM_CONFIGS = ("virtual.toml", "can-mcu-virtual.toml")
SENSOR_FAULTS: tuple[dict[str, Any], ...] = (
    {"kind": "encoder_stop", "role": "left_wheel", "start_s": 15.0, "end_s": 16.5},
    {"kind": "counter_jump", "role": "right_wheel", "start_s": 15.0, "counts": 5000},
    {"kind": "adc_stuck", "role": "yaw_rate", "start_s": 15.0, "end_s": 17.0, "code": "high"},
    {"kind": "adc_stuck", "role": "accel_x", "start_s": 15.0, "code": 0},
    {"kind": "gyro_bias_step", "role": "yaw_rate", "start_s": 15.0, "bias_rps": 0.02},
)
"""each at 15 s, after the alarms' 10 s of learning what is normal, in a 25 s run"""
ENVIRONMENTS: tuple[tuple[str, str], ...] = (
    ("POSD_MCAP_OUT_DIR", "/var/log/posd"),  # one underscore: issue 16 item 4
    ("POSD_BOGUS", "1"),
    ("POSD_DAQ", "1"),
    ("POSD_FUSION", "{a=1}"),
    ("POSD_FUSION__GYRO_BAIS_RW", "1e-5"),
    ("POSD_DAQ__DURATON_S", "5"),
    ("POSD_", "1"),
)


@dataclass(frozen=True)
class Ran:
    """One finished (or killed) command."""

    returncode: int | None  # None: hung (killed after the timeout)
    stdout: str
    stderr: str


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("POSD_")}
    env.update(POSD_LIVE__ENABLED="false", PYTHONUNBUFFERED="1")
    env.update(extra)
    return env


def posd(*args: str, env: dict[str, str] | None = None, timeout: float = TIMEOUT_S) -> Ran:
    """``posd ARGS`` in a subprocess, from the checkout; None exit status on a hang."""
    try:
        done = subprocess.run(
            [sys.executable, "-m", "services.cli", *args],
            cwd=ROOT,
            env=env or _env(),
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else exc.stdout or ""
        err = exc.stderr.decode() if isinstance(exc.stderr, bytes) else exc.stderr or ""
        return Ran(None, out, err)
    return Ran(done.returncode, done.stdout, done.stderr)


def _case(name: str, outcome: str, detail: str = "") -> dict[str, str]:
    assert outcome in OUTCOMES, outcome
    return {"case": name, "outcome": outcome, "detail": detail[-400:]}


def _judge_command(name: str, ran: Ran, allowed: tuple[int, ...] = (0, 2)) -> dict[str, str] | None:
    """crashed / hung for a command, else None (the caller judges the rest)."""
    if ran.returncode is None:
        return _case(name, "hung", f"no end within {TIMEOUT_S:.0f} s")
    if "Traceback" in ran.stderr:
        return _case(name, "crashed", ran.stderr.strip().splitlines()[-1])
    if ran.returncode not in allowed:
        return _case(name, "crashed", f"exit status {ran.returncode}: {ran.stderr.strip()}")
    if ran.returncode == 2:
        lines = [line for line in ran.stderr.splitlines() if line.strip()]
        if not lines or not all(": error: " in line for line in lines):
            return _case(name, "wrong_output", f"exit 2 without one-line errors: {ran.stderr}")
    return None


def _readable(log: Path) -> str | None:
    """None if ``posd inspect`` reads ``log`` (a recovered file included), else why not."""
    ran = posd("inspect", str(log))
    if ran.returncode != 0 or "Traceback" in ran.stderr:
        return f"posd inspect {log.name}: exit {ran.returncode}: {ran.stderr.strip()[-200:]}"
    return None


def _logs(directory: Path) -> list[Path]:
    return sorted(directory.rglob("*.mcap")) if directory.exists() else []


# -- config_values ------------------------------------------------------------------------


def _effective(config: str) -> dict[str, Any]:
    from services.config import effective_document, load_config

    saved = {k: os.environ.pop(k) for k in list(os.environ) if k.startswith("POSD_")}
    try:
        return effective_document(load_config(str(CONFIGS / config)))
    finally:
        os.environ.update(saved)


def _leaves(doc: Any, path: tuple[str | int, ...] = ()) -> Iterator[tuple[str | int, ...]]:
    """Paths of the numeric leaves (not booleans) of a config document."""
    if isinstance(doc, dict):
        for key, value in doc.items():
            yield from _leaves(value, (*path, key))
    elif isinstance(doc, list):
        for i, value in enumerate(doc):
            yield from _leaves(value, (*path, i))
    elif isinstance(doc, int | float) and not isinstance(doc, bool):
        yield path


def _set(doc: Any, path: tuple[str | int, ...], value: Any) -> None:
    for part in path[:-1]:
        doc = doc[part]
    doc[path[-1]] = value


def _dotted(path: tuple[str | int, ...]) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path).lstrip(".")


def _config_case(
    config: str, path: tuple[str | int, ...], value: Any, work: Path
) -> dict[str, str]:
    from services.config import to_toml

    name = f"{config}: {_dotted(path)} = {value!r}"
    doc = _effective(config)
    _set(doc, path, value)
    folder = Path(tempfile.mkdtemp(dir=work))
    path_toml = folder / "config.toml"
    path_toml.write_text(to_toml(doc) + "\n")
    checked = posd("check-config", str(path_toml))
    verdict = _judge_command(name, checked)
    if verdict is not None:
        return verdict
    if checked.returncode == 2:
        return _case(name, "ok", "refused: " + checked.stderr.strip().splitlines()[0])
    offline = ("--offline",) if config == "virtual.toml" else ()
    summary = folder / "summary.json"
    ran = posd(
        "run", "--config", str(path_toml), *offline, "--duration", "2",
        "--out", str(folder / "logs"), "--json", str(summary),
    )  # fmt: skip
    verdict = _judge_command(name, ran)
    if verdict is not None:
        return verdict
    if ran.returncode != 0:
        return _case(name, "wrong_output", "check-config accepted it, run refused: " + ran.stderr)
    result = json.loads(summary.read_text())
    pose = result.get("final_pose") or []
    if not pose or not all(isinstance(v, float) and math.isfinite(v) for v in pose):
        return _case(name, "wrong_output", f"accepted; final pose {pose}")
    if abs(pose[0]) > 1e4 or abs(pose[1]) > 1e4:
        return _case(name, "wrong_output", f"accepted; final pose {pose} after 2 s")
    logs = _logs(folder / "logs")
    problem = "no log written" if not logs else _readable(logs[-1])
    if problem is not None:
        return _case(name, "lost_data", problem)
    return _case(name, "ok", f"accepted; ran 2 s to pose ({pose[0]:.3f}, {pose[1]:.3f}) m")


def config_values(rng: random.Random, work: Path, n_random: int) -> list[dict[str, str]]:
    cases = [_config_case(config, path, value, work) for config, path, value in ISSUE_CASES]
    docs = {config: _effective(config) for config in RANDOM_CONFIGS}
    leaves = {config: list(_leaves(doc)) for config, doc in docs.items()}
    for i in range(n_random):
        config = RANDOM_CONFIGS[i % len(RANDOM_CONFIGS)]
        path = rng.choice(leaves[config])
        shipped: Any = docs[config]
        for part in path:
            shipped = shipped[part]
        # half the cases a hostile value, half the shipped one scaled or negated (values
        # a check can let through, so that the runs are exercised as well as the checks)
        if i % 2 == 0:
            value = rng.choice(HOSTILE_VALUES)
        else:
            value = rng.choice((shipped * 10, shipped / 10, -shipped, shipped + 1))
            value = type(shipped)(value) if isinstance(shipped, int) else value
        cases.append(_config_case(config, path, value, work))
    return cases


# -- environment --------------------------------------------------------------------------


def environment(rng: random.Random, work: Path) -> list[dict[str, str]]:
    cases = []
    for variable, value in ENVIRONMENTS:
        name = f"{variable}={value}"
        ran = posd("check-config", str(CONFIGS / "virtual.toml"), env=_env(**{variable: value}))
        verdict = _judge_command(name, ran)
        if verdict is not None:
            cases.append(verdict)
        elif ran.returncode != 2:
            cases.append(_case(name, "wrong_output", "accepted (silently ignored)"))
        elif variable not in ran.stderr:
            cases.append(_case(name, "wrong_output", f"refused without naming it: {ran.stderr}"))
        else:
            cases.append(_case(name, "ok", ran.stderr.strip().splitlines()[0]))
    return cases


# -- sensor_faults ------------------------------------------------------------------------


def _fault_config(fault: dict[str, Any], folder: Path) -> Path:
    from services.config import to_toml

    doc = _effective("virtual.toml")
    options = doc["hal"].setdefault("options", {})
    options["faults"] = [fault]
    # driving at 15 s (the paper's runs stop at 12 s): the shipped file's weave
    options["scenario"] = "slalom_loop"
    from hal.virtual.scenario import default_scenarios_path

    options["scenarios_file"] = str(default_scenarios_path())
    path = folder / "config.toml"
    path.write_text(to_toml(doc) + "\n")
    return path


def sensor_faults(rng: random.Random, work: Path) -> list[dict[str, str]]:
    cases = []
    for fault in SENSOR_FAULTS:
        name = f"{fault['kind']} on {fault['role']}"
        folder = Path(tempfile.mkdtemp(dir=work))
        summary = folder / "summary.json"
        ran = posd(
            "run", "--config", str(_fault_config(fault, folder)), "--offline",
            "--duration", "25", "--out", str(folder / "logs"), "--json", str(summary),
        )  # fmt: skip
        verdict = _judge_command(name, ran, allowed=(0,))
        if verdict is not None:
            cases.append(verdict)
            continue
        result = json.loads(summary.read_text())
        pose = result.get("final_pose") or [math.nan]
        logs = _logs(folder / "logs")
        problem = "no log written" if not logs else _readable(logs[-1])
        if problem is not None:
            cases.append(_case(name, "lost_data", problem))
        elif result["faults_detected"] < 1:
            cases.append(_case(name, "wrong_output", "ran, but no fault reported"))
        elif not all(math.isfinite(v) for v in pose):
            cases.append(_case(name, "wrong_output", f"final pose {pose}"))
        else:
            cases.append(
                _case(name, "ok", f"{result['faults_detected']} fault(s) reported, ran to the end")
            )
    return cases


# -- kill9, logdir_removed: real-time runs ------------------------------------------------


def _start_run(
    folder: Path, *extra: str, env: dict[str, str] | None = None
) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "run", "--duration", "30",
         "--out", str(folder / "logs"), *extra],
        cwd=ROOT, env=env or _env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _wait_for_log(folder: Path, proc: subprocess.Popen[str], timeout_s: float = 60.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        logs = _logs(folder / "logs")
        if logs and logs[-1].stat().st_size > 0:
            return True
        time.sleep(0.05)
    return False


def _last_log_time_s(log: Path) -> float:
    """The newest message's log time in the file (what survived), s since the epoch."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    from bench.real_daemon import TORN_FILE_ERRORS

    newest = 0
    with log.open("rb") as fh:
        try:
            for record in StreamReader(fh, validate_crcs=True).records:
                if isinstance(record, Message) and record.log_time > newest:
                    newest = record.log_time
        except TORN_FILE_ERRORS:
            pass  # a file cut short by the kill: what came before counts
    return newest * 1e-9


def kill9(rng: random.Random, work: Path, n_kills: int) -> list[dict[str, str]]:
    cases = []
    for i in range(n_kills):
        folder = Path(tempfile.mkdtemp(dir=work))
        proc = _start_run(folder)
        delay = rng.uniform(1.0, 5.0)
        name = f"SIGKILL {delay:.2f} s after the log appeared (#{i + 1})"
        if not _wait_for_log(folder, proc):
            proc.kill()
            _, err = proc.communicate()
            cases.append(_case(name, "crashed", f"no log before the kill: {err.strip()}"))
            continue
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        killed_at = time.time()
        proc.communicate()
        logs = _logs(folder / "logs")
        problem = _readable(logs[-1]) if logs else "no log"
        if problem is not None:
            cases.append(_case(name, "lost_data", problem))
            continue
        lost = killed_at - _last_log_time_s(logs[-1])
        if lost > 0.5 + 1.0:  # the writer's flush interval, plus 1 s of scheduling
            cases.append(_case(name, "lost_data", f"{lost:.2f} s before the kill lost"))
        else:
            cases.append(_case(name, "ok", f"readable; {max(lost, 0.0):.2f} s lost"))
    return cases


def logdir_removed(rng: random.Random, work: Path) -> list[dict[str, str]]:
    folder = Path(tempfile.mkdtemp(dir=work))
    name = "rm -rf of the log directory 2 s into an 8 s run"
    proc = _start_run(folder, "--json", str(folder / "summary.json"))
    if not _wait_for_log(folder, proc):
        proc.kill()
        return [_case(name, "crashed", "no log appeared")]
    time.sleep(2.0)
    shutil.rmtree(folder / "logs")
    removed_at = time.time()
    time.sleep(6.0)
    proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        return [_case(name, "hung", "no end within the timeout after SIGTERM")]
    ran = Ran(proc.returncode, out, err)
    verdict = _judge_command(name, ran, allowed=(0,))
    if verdict is not None:
        return [verdict]
    logs = _logs(folder / "logs")
    if not logs:
        return [_case(name, "lost_data", "nothing written after the removal")]
    problem = _readable(logs[-1])
    if problem is not None:
        return [_case(name, "lost_data", problem)]
    if "removed" not in err and "unlinked" not in err and "gone" not in err:
        return [_case(name, "wrong_output", f"the removal was not reported: {err[-300:]}")]
    after = _last_log_time_s(logs[-1]) - removed_at
    if after < 3.0:
        return [_case(name, "lost_data", f"only {after:.1f} s written after the removal")]
    return [_case(name, "ok", f"reported; a new file holds {after:.1f} s after it")]


# -- umask, output_paths ------------------------------------------------------------------


def umask(rng: random.Random, work: Path) -> list[dict[str, str]]:
    folder = Path(tempfile.mkdtemp(dir=work))
    name = "umask 000"
    old = os.umask(0)
    try:
        ran = posd("run", "--offline", "--duration", "1", "--out", str(folder / "logs" / "a"))
    finally:
        os.umask(old)
    verdict = _judge_command(name, ran, allowed=(0,))
    if verdict is not None:
        return [verdict]
    modes = {p: stat.S_IMODE(p.stat().st_mode) for p in (folder / "logs").rglob("*")}
    modes[folder / "logs"] = stat.S_IMODE((folder / "logs").stat().st_mode)
    wrong = {
        str(p.relative_to(folder)): oct(m)
        for p, m in modes.items()
        if m != (0o750 if p.is_dir() else 0o640)
    }
    if wrong:
        return [_case(name, "wrong_output", f"modes {wrong}")]
    return [_case(name, "ok", f"{len(modes)} paths: directories 0750, files 0640")]


def output_paths(rng: random.Random, work: Path) -> list[dict[str, str]]:
    folder = Path(tempfile.mkdtemp(dir=work))
    blocker = folder / "a-file"
    blocker.write_text("")
    cases = []
    for i, (label, flags) in enumerate(
        (
            ("--json that is a directory", ("--json", str(folder))),
            ("--json under a file", ("--json", str(blocker / "s.json"))),
            ("--out under a file", ("--out", str(blocker / "logs"))),
        )
    ):
        out = folder / f"logs-{i}"
        given_out = ("--out", str(out)) if flags[0] == "--json" else ()
        started = time.monotonic()
        ran = posd("run", "--duration", "2", *given_out, *flags)
        seconds = time.monotonic() - started
        verdict = _judge_command(label, ran)
        if verdict is not None:
            cases.append(verdict)
        elif ran.returncode != 2:
            cases.append(_case(label, "wrong_output", f"exit {ran.returncode}: not refused"))
        elif _logs(out):
            cases.append(_case(label, "wrong_output", "refused only after a log was written"))
        else:
            cases.append(_case(label, "ok", f"refused in {seconds:.1f} s, before the first tick"))
    return cases


# -- hostile_logs -------------------------------------------------------------------------


def hostile_logs(rng: random.Random, work: Path) -> list[dict[str, str]]:
    folder = Path(tempfile.mkdtemp(dir=work))
    ran = posd("run", "--offline", "--duration", "3", "--out", str(folder / "real"))
    logs = _logs(folder / "real")
    if ran.returncode != 0 or not logs:
        return [_case("a real log to damage", "crashed", ran.stderr.strip())]
    data = logs[0].read_bytes()
    variants: list[tuple[str, bytes]] = [
        ("empty file", b""),
        ("4 KiB of random bytes", rng.randbytes(4096)),
        ("cut at 1/3", data[: len(data) // 3]),
        ("cut inside the magic", data[:5]),
    ]
    for k in range(4):
        flipped = bytearray(data)
        for _ in range(8):
            at = rng.randrange(8, len(data) - 8)
            flipped[at] ^= 1 << rng.randrange(8)
        variants.append((f"8 bits flipped (#{k + 1})", bytes(flipped)))
    cases = []
    for label, content in variants:
        path = folder / f"{label.replace(' ', '_').replace('/', '-')}.mcap"
        path.write_bytes(content)
        for command in ("inspect", "export", "replay"):
            name = f"{command} on {label}"
            out = folder / "out" / f"{path.stem}-{command}"
            argv = {
                "inspect": ("inspect", str(path)),
                "export": ("export", "--format", "csv", "--out", str(out), str(path)),
                "replay": ("replay", str(path), "--out", str(out)),
            }[command]
            ran = posd(*argv)
            verdict = _judge_command(name, ran)
            if verdict is not None:
                cases.append(verdict)
            elif ran.returncode == 2 and len(ran.stderr.strip().splitlines()) != 1:
                cases.append(_case(name, "wrong_output", f"not one line: {ran.stderr}"))
            else:
                first = (ran.stderr.strip() or "read").splitlines()[0]
                cases.append(_case(name, "ok", f"exit {ran.returncode}: {first}"))
    return cases


# -- the command --------------------------------------------------------------------------

CATEGORIES: dict[str, Callable[..., list[dict[str, str]]]] = {
    "config_values": config_values,
    "environment": environment,
    "sensor_faults": sensor_faults,
    "kill9": kill9,
    "logdir_removed": logdir_removed,
    "umask": umask,
    "output_paths": output_paths,
    "hostile_logs": hostile_logs,
}


def run(seed: int, n_configs: int, n_kills: int, only: list[str] | None) -> dict[str, Any]:
    rng = random.Random(seed)
    started = time.monotonic()
    report: dict[str, Any] = {"seed": seed, "categories": {}}
    with tempfile.TemporaryDirectory(prefix="posd-bench-faults-") as tmp:
        work = Path(tmp)
        for name, fn in CATEGORIES.items():
            if only and name not in only:
                continue
            if name == "config_values":
                cases = fn(rng, work, n_configs)
            elif name == "kill9":
                cases = fn(rng, work, n_kills)
            else:
                cases = fn(rng, work)
            counts = {o: sum(1 for c in cases if c["outcome"] == o) for o in OUTCOMES}
            report["categories"][name] = {"tried": len(cases), **counts, "cases": cases}
    report["wall_s"] = time.monotonic() - started
    report["all_zero"] = all(
        cat[o] == 0 for cat in report["categories"].values() for o in OUTCOMES[1:]
    )
    return report


def _print(report: dict[str, Any]) -> None:
    print(f"posd faults and bad inputs (seed {report['seed']}, {report['wall_s']:.0f} s)")
    print(f"{'category':<16s} {'tried':>5s} {'ok':>5s} {'crashed':>7s} {'hung':>5s} "
          f"{'lost':>5s} {'wrong':>5s}")  # fmt: skip
    for name, cat in report["categories"].items():
        print(
            f"{name:<16s} {cat['tried']:5d} {cat['ok']:5d} {cat['crashed']:7d} {cat['hung']:5d} "
            f"{cat['lost_data']:5d} {cat['wrong_output']:5d}"
        )
    for name, cat in report["categories"].items():
        for case in cat["cases"]:
            if case["outcome"] != "ok":
                print(f"  [{case['outcome'].upper()}] {name}: {case['case']}: {case['detail']}")
    print("all zero" if report["all_zero"] else "NOT all zero: see the cases above")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.faults",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", required=True, help="write the report here")
    parser.add_argument("--seed", type=int, default=16)
    parser.add_argument("--configs", type=int, default=30, help="random config cases")
    parser.add_argument("--kills", type=int, default=5, help="SIGKILL cases")
    parser.add_argument("--only", nargs="+", choices=list(CATEGORIES), help="these only")
    args = parser.parse_args(argv)
    if args.configs < 0 or args.kills < 0:
        parser.error("--configs and --kills must be >= 0")
    out = Path(args.json)
    if not out.parent.is_dir():
        parser.error(f"--json {out}: no such directory {out.parent}")
    report = run(args.seed, args.configs, args.kills, args.only)
    out.write_text(json.dumps(report, indent=1) + "\n")
    _print(report)
    print(f"wrote {out}")
    return 0 if report["all_zero"] else 1


if __name__ == "__main__":
    sys.exit(main())
