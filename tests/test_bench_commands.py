"""The benches as commands: every ``python -m bench.<name> --help`` is readable (the
module docstring's paragraphs kept, not run into one), and the two library modules that
printed nothing (issue 15 item 6) do their job as commands: ``bench.trajectory_metrics``
scores an estimate against a truth from an MCAP log, a TUM file or posd's CSV alike, and
``bench.real_daemon`` checks that a log holds everything its estimates came from.
"""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import bench
from tests.daemon_helpers import ROOT, only_mcap, posd_env, run_posd

MODULES = sorted(info.name for info in pkgutil.iter_modules(bench.__path__))

_HELP_ALL = """
import contextlib, io, json, runpy, sys
out = {}
for name in sys.argv[1:]:
    sys.argv = [name, "--help"]
    buf = io.StringIO()
    code = None
    with contextlib.redirect_stdout(buf):
        try:
            runpy.run_module(f"bench.{name}", run_name="__main__", alter_sys=True)
        except SystemExit as exc:
            code = exc.code
    out[name] = [code, buf.getvalue()]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def helps() -> dict[str, tuple[int | None, str]]:
    """Every bench module's ``--help`` (one interpreter for all: their imports are slow)."""
    done = subprocess.run(
        [sys.executable, "-c", _HELP_ALL, *MODULES],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
        env={**posd_env(), "COLUMNS": "100"},
    )
    assert done.returncode == 0, done.stderr
    return {k: (v[0], v[1]) for k, v in json.loads(done.stdout.splitlines()[-1]).items()}


@pytest.mark.parametrize("name", MODULES)
def test_every_bench_has_a_readable_help(
    helps: dict[str, tuple[int | None, str]], name: str
) -> None:
    code, text = helps[name]
    assert code == 0, (name, text)
    assert text.startswith(f"usage: python -m bench.{name}"), text[:200]
    description = text.split("\n\noptions:")[0].split("\n\n", 1)[1]
    paragraphs = [p for p in description.split("\n\n") if p.strip()]
    assert len(paragraphs) >= 2, f"bench.{name}: its docstring ran into one paragraph"
    assert max(len(line) for line in description.splitlines()) <= 100


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench-log")
    made = run_posd("run", "--offline", "--duration", "4", "--out", str(out / "log"))
    assert made.returncode == 0, made.stderr
    exported = run_posd("export", str(only_mcap(out / "log")), "--format", "tum", "--out", str(out))
    assert exported.returncode == 0, exported.stderr
    exported = run_posd(
        "export", str(only_mcap(out / "log")), "--format", "csv", "--topic", "/estimate/pose",
        "--out", str(out),
    )  # fmt: skip
    assert exported.returncode == 0, exported.stderr
    return only_mcap(out / "log")


def _bench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=120,
        env=posd_env(),
    )  # fmt: skip


def test_trajectory_metrics_the_same_from_mcap_tum_and_csv(log: Path, tmp_path: Path) -> None:
    tum, csv = log.parent.parent / "estimate_pose.tum", log.parent.parent / "estimate_pose.csv"
    truth_tum = log.parent.parent / "truth_pose.tum"
    figures = []
    for k, (estimate, truth) in enumerate(
        [(log, None), (tum, truth_tum), (csv, log), (log, truth_tum)]
    ):
        out = tmp_path / f"m{k}.json"
        args = [str(estimate)] + ([] if truth is None else [str(truth)])
        done = _bench("bench.trajectory_metrics", *args, "--json", str(out))
        assert done.returncode == 0, done.stderr
        assert "end error" in done.stdout and "ATE RMS" in done.stdout
        doc = json.loads(out.read_text())
        figures.append({k: v for k, v in doc.items() if k not in ("estimate", "truth")})
        figures[-1].pop("estimate_topic")
        figures[-1].pop("truth_topic")
    first = figures[0]
    assert first["n_compared"] == 400 and 0 < first["end_error_m"] < 0.5
    assert first["distance_m"] > 1.0  # the virtual robot moved
    for other in figures[1:]:  # the same poses in three formats: the same figures
        assert other == pytest.approx(first, rel=1e-12, abs=1e-12)
    baseline = _bench("bench.trajectory_metrics", str(log), "--topic", "/baseline/odometry/pose")
    assert baseline.returncode == 0 and baseline.stdout != ""


@pytest.mark.parametrize(
    ("args", "error"),
    [
        (["{tum}"], "a TUM or CSV estimate needs a TRUTH file"),
        (["{log}", "--topic", "/nope"], "no topic /nope in this log"),
        (["{log}", "{readme}"], "expected a .mcap, .tum (or .txt) or .csv file"),
        (["{missing}"], "no such file"),
    ],
)
def test_trajectory_metrics_bad_input_is_one_line(log: Path, args: list[str], error: str) -> None:
    paths = {
        "log": str(log),
        "tum": str(log.parent.parent / "estimate_pose.tum"),
        "readme": str(ROOT / "README.md"),
        "missing": str(log.parent / "missing.mcap"),
    }
    done = _bench("bench.trajectory_metrics", *(a.format(**paths) for a in args))
    assert done.returncode == 2
    assert done.stderr.startswith("bench.trajectory_metrics: error: ") and error in done.stderr
    assert len(done.stderr.splitlines()) == 1


def test_real_daemon_checks_a_log(log: Path, tmp_path: Path) -> None:
    out = tmp_path / "check.json"
    done = _bench("bench.real_daemon", str(log), "--json", str(out))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "the MCAP holds everything its estimates came from" in done.stdout
    check = json.loads(out.read_text())
    assert check["ticks"] == 400 and check["same"] and check["sensor_errors_same"]
    assert set(check["estimators"]) >= {"error_model", "odometry", "gyrodometry"}
    assert all(e["same"] and e["n"] == 400 for e in check["estimators"].values())

    bad = _bench("bench.real_daemon", str(log.parent.parent / "estimate_pose.tum"))
    assert bad.returncode == 2 and bad.stderr.startswith("bench.real_daemon: error: ")
    assert len(bad.stderr.splitlines()) == 1
