"""The systemd unit (systemd/posd.service), its CAN-bridge drop-in and the udev rule,
checked with the real ``systemd-analyze`` (systemd 252 on the CI image).

How the unit is verified: ``systemd-analyze verify`` refuses a unit whose ExecStart binary
does not exist, and the unit names the installed console script ``/opt/posd/bin/posd``.
The test copies the unit into a temporary directory with only ExecStart's path replaced
by this venv's ``posd`` console script (which is what /opt/posd/bin/posd is on the robot),
and puts the drop-in beside it in ``posd.service.d/`` (systemd-analyze adds the unit's own
directory to the search path, so the drop-in is loaded too). ``verify`` exits 0 on
unknown keys and bad values ("Unknown key ..., ignoring"), so any line it prints fails
the test. ``security --offline=true --threshold=N`` exits non-zero when the exposure
(0.0-10.0, printed) times 10 exceeds N: ``--threshold=20`` is exposure <= 2.0.
Nothing is installed; without systemd-analyze the tests skip, saying so.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SYSTEMD_DIR = ROOT / "systemd"
UNIT = SYSTEMD_DIR / "posd.service"
DROP_IN = SYSTEMD_DIR / "posd.service.d" / "can-bridge.conf.example"
UDEV_RULE = SYSTEMD_DIR / "99-posd-uio.rules"
SYSUSERS = SYSTEMD_DIR / "posd.sysusers.conf"
INSTALLED_EXEC = "/opt/posd/bin/posd"
EXPOSURE_MAX = 2.0  # issue 15: with the live view's AF_INET/AF_INET6 (1.5 measured)

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze is not installed on this machine (systemd)"
)


def _venv_posd() -> Path:
    script = Path(sys.executable).with_name("posd")
    if not script.exists():
        pytest.fail(f"{script} missing: the project is not installed (pip install -e .)")
    return script


def _settings(path: Path) -> dict[str, list[str]]:
    """``Key=value`` lines of a unit file, by key (all values, in order)."""
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def _staged(tmp_path: Path, *, with_drop_in: bool) -> Path:
    text = UNIT.read_text()
    assert f"ExecStart={INSTALLED_EXEC} " in text
    unit = tmp_path / "posd.service"
    unit.write_text(text.replace(f"ExecStart={INSTALLED_EXEC} ", f"ExecStart={_venv_posd()} "))
    if with_drop_in:
        (tmp_path / "posd.service.d").mkdir()
        shutil.copy(DROP_IN, tmp_path / "posd.service.d" / "can-bridge.conf")
    return unit


def _analyze(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, *args], cwd=cwd, capture_output=True, text=True, timeout=120, check=False
    )


@needs_analyze
@pytest.mark.parametrize("with_drop_in", [False, True], ids=["unit", "unit+can-bridge"])
def test_verify_prints_nothing(tmp_path: Path, with_drop_in: bool) -> None:
    unit = _staged(tmp_path, with_drop_in=with_drop_in)
    proc = _analyze("verify", unit.name, cwd=tmp_path)
    printed = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 0 and printed == "", f"systemd-analyze verify:\n{printed}"


@needs_analyze
def test_verify_does_load_the_drop_in(tmp_path: Path) -> None:
    """The check above is only meaningful if the drop-in is read: a bad key in it must be
    reported (and systemd-analyze still exits 0, which is why output is what we test)."""
    unit = _staged(tmp_path, with_drop_in=True)
    conf = tmp_path / "posd.service.d" / "can-bridge.conf"
    conf.write_text(conf.read_text() + "\nNoSuchSetting=1\n")
    proc = _analyze("verify", unit.name, cwd=tmp_path)
    assert proc.returncode == 0
    assert "Unknown key 'NoSuchSetting'" in proc.stderr, proc.stderr


@needs_analyze
def test_security_exposure_at_most_2_0(tmp_path: Path) -> None:
    unit = _staged(tmp_path, with_drop_in=False)
    proc = _analyze(
        "security",
        "--offline=true",
        f"--threshold={round(EXPOSURE_MAX * 10)}",
        unit.name,
        cwd=tmp_path,
    )
    match = re.search(r"Overall exposure level for posd\.service: (\d+\.\d)", proc.stdout)
    assert match, proc.stdout[-2000:] + proc.stderr
    exposure = float(match.group(1))
    print(f"systemd-analyze security: exposure {exposure} (limit {EXPOSURE_MAX})")
    assert exposure <= EXPOSURE_MAX
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr


@needs_analyze
def test_threshold_flag_is_exposure_times_ten(tmp_path: Path) -> None:
    """Guards the meaning of --threshold on this systemd: one step below the measured
    exposure fails, the exposure itself passes."""
    unit = _staged(tmp_path, with_drop_in=False)
    proc = _analyze("security", "--offline=true", unit.name, cwd=tmp_path)
    match = re.search(r"Overall exposure level for posd\.service: (\d+\.\d)", proc.stdout)
    assert match, proc.stdout[-2000:]
    scaled = round(float(match.group(1)) * 10)
    at = _analyze("security", "--offline=true", f"--threshold={scaled}", unit.name, cwd=tmp_path)
    below = _analyze(
        "security", "--offline=true", f"--threshold={scaled - 1}", unit.name, cwd=tmp_path
    )
    assert at.returncode == 0 and below.returncode != 0


def test_unit_settings_the_issue_asks_for() -> None:
    s = _settings(UNIT)

    def one(key: str) -> str:
        assert key in s, f"{key}= missing from posd.service"
        return s[key][-1]

    assert one("Type") == "notify"
    assert one("Restart") == "on-failure"
    assert int(one("StartLimitBurst")) >= 1 and int(one("StartLimitIntervalSec")) > 0
    assert one("ExecStart") == f"{INSTALLED_EXEC} run --config /etc/posd/posd.toml"
    assert one("ConfigurationDirectory") == "posd"
    assert one("LogsDirectory") == "posd"
    assert "POSD_MCAP__OUT_DIR=/var/log/posd" in s["Environment"]
    assert one("User") == one("Group") == "posd"
    assert one("ProtectSystem") == "strict"
    for key in ("ProtectHome", "PrivateTmp", "NoNewPrivileges"):
        assert one(key) == "yes", key
    assert one("DevicePolicy") == "closed"
    assert s["DeviceAllow"] == ["char-uio rw"]
    # the live view ([live], services/live.py): IP sockets, on the loopback only
    assert one("RestrictAddressFamilies").split() == ["AF_UNIX", "AF_CAN", "AF_INET", "AF_INET6"]
    assert s["IPAddressAllow"] == ["localhost"] and s["IPAddressDeny"] == ["any"]
    from services.config import LiveConfig

    assert LiveConfig().host == "127.0.0.1"  # what IPAddressAllow=localhost lets through
    assert s["SystemCallFilter"][0] == "@system-service"
    assert one("CPUSchedulingPolicy") in ("fifo", "rr")
    assert 1 <= int(one("CPUSchedulingPriority")) <= 99
    # the daemon pings at half the watchdog period (services.sd_notify.Notifier); a 2 s
    # watchdog leaves 1 s between pings, 100 ticks
    watchdog_s = float(one("WatchdogSec"))
    assert 0.5 <= watchdog_s <= 10
    from services.sd_notify import Notifier

    notifier = Notifier({"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": str(int(watchdog_s * 1e6))})
    assert notifier.watchdog_interval_s == pytest.approx(watchdog_s / 2)


def test_drop_in_resets_the_card_allowance() -> None:
    s = _settings(DROP_IN)
    assert s["DeviceAllow"][0] == ""  # an empty assignment resets the unit's list
    assert "sys-subsystem-net-devices-can0.device" in s["BindsTo"]


_UDEV_PAIR = re.compile(r'\s*([A-Z]+(?:\{[^}]+\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*')


def test_udev_rule_gives_the_card_to_the_service_group() -> None:
    """systemd 252 has no ``udevadm verify``: parse each rule into KEY op "value" pairs
    (udev's syntax) and check the match and the assignments."""
    rules = [
        line
        for line in UDEV_RULE.read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    assert len(rules) == 1
    pairs = []
    for part in rules[0].split(","):
        match = _UDEV_PAIR.fullmatch(part)
        assert match, f'not a udev KEY op "value" pair: {part!r}'
        pairs.append(match.groups())
    known = {"SUBSYSTEM", "ATTR{name}", "GROUP", "MODE", "SYMLINK", "TAG"}
    assert {k for k, _, _ in pairs} <= known
    got = {(k, op): v for k, op, v in pairs}
    assert got[("SUBSYSTEM", "==")] == "uio"
    assert got[("GROUP", "=")] == _settings(UNIT)["Group"][-1]
    assert got[("MODE", "=")] == "0660"
    assert SYSUSERS.read_text().split("\n")[-2].split()[:2] == ["u", "posd"]
