"""Running ``posd`` as a subprocess in tests and checking what it wrote."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

from tests.mcap_helpers import ReadBack, read_tolerant

ROOT = Path(__file__).resolve().parents[1]
POSD = [sys.executable, "-m", "services.cli"]

PER_TICK_TOPICS = (
    "/daq/timing",
    "/estimate/pose",
    "/estimate/state",
    "/tf",
)


def posd_env(**extra: str) -> dict[str, str]:
    """The environment of a ``posd`` subprocess: none of the caller's ``POSD_*`` variables
    or systemd's, and the live view off (its port, 8765, is one per machine: two daemons
    of the suite, or a developer's own, would each warn of the other's), unless ``extra``
    turns it on (tests/test_live.py)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("POSD_")}
    env.pop("NOTIFY_SOCKET", None)
    env.pop("WATCHDOG_USEC", None)
    env["POSD_LIVE__ENABLED"] = "false"
    env.update(extra)
    return env


def run_posd(*args: str, timeout: float = 120.0, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*POSD, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=posd_env(**env),
    )


def softer_gyro_config(path: Path) -> Path:
    """``configs/virtual.toml`` with the gyro prefilter's cutoff at 3 Hz, written to
    ``path``: a config whose estimates differ from the recorded ones (for replay)."""
    text = (ROOT / "configs" / "virtual.toml").read_text()
    softer, n = re.subn(r"(?m)^gyro_cutoff_hz\s*=.*$", "gyro_cutoff_hz = 3.0", text)
    assert n == 1
    path.write_text(softer)
    return path


def only_mcap(out_dir: Path) -> Path:
    files = sorted(out_dir.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def rate_hz(back: ReadBack, topic: str) -> float:
    times = [m.log_time for m in back.by_topic(topic)]
    assert len(times) > 10, (topic, len(times))
    return (len(times) - 1) / ((times[-1] - times[0]) / 1e9)


def check_finite_estimates(back: ReadBack) -> None:
    states = back.decoded("/estimate/state")
    assert states
    for s in states:
        for key in ("x_m", "y_m", "theta_rad", "speed_mps", "yaw_rate_rps"):
            assert math.isfinite(s[key]), (key, s)
        assert all(math.isfinite(v) for v in s["sensor_errors"].values())
        assert all(math.isfinite(v) and v >= 0 for v in s["covariance_diagonal"].values())


def load(path: Path) -> ReadBack:
    return read_tolerant(path)
