"""The daemon keeps running through device and sensor faults and reports them in
/diagnostics (and on stderr); the file stays clean."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.daemon_helpers import ROOT, check_finite_estimates, load, only_mcap, run_posd


def _diagnostics(back) -> list[str]:
    return [d["message"] for d in back.decoded("/diagnostics")]


@pytest.mark.slow
def test_card_vanishes_reported_and_retried(tmp_path: Path) -> None:
    out = tmp_path / "logs"
    proc = run_posd(
        "run",
        "--config",
        str(ROOT / "configs" / "upp-emulator.toml"),
        "--duration",
        "3",
        "--out",
        str(out),
        POSD_EMULATOR__EXTRA_ARGS='["--vanish-at", "120"]',
        POSD_DAQ__HAL_RETRY_S="0.5",
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert "DeviceLostError" in proc.stderr and "reopening in 0.5 s" in proc.stderr
    back = load(only_mcap(out))
    assert back.complete
    messages = _diagnostics(back)
    assert any("card gone" in m and "reopening" in m for m in messages)
    retries = [m for m in messages if "failed" in m and "reopening" in m]
    assert len(retries) >= 2  # it keeps trying
    # ticking went on without the card, to the end of the 3 s (300 slots), every slot
    # ticked or recorded as missed (a loaded machine misses some: counted, never silent)
    timing = back.decoded("/daq/timing")
    ticks = [t["tick"] for t in timing]
    missed = [i for t in timing for i in t["missed_slots"]]
    assert sorted(ticks + missed) == list(range(len(ticks) + len(missed)))
    assert max(ticks) >= 290 and sum(1 for k in ticks if k > 120) >= 20
    check_finite_estimates(back)


def test_gyro_stuck_at_the_rail_is_named(tmp_path: Path) -> None:
    out = tmp_path / "logs"
    proc = run_posd(
        "run",
        "--duration",
        "3",
        "--out",
        str(out),
        POSD_HAL__OPTIONS__FAULTS='[{kind = "adc_stuck", role = "yaw_rate", start_s = 2.5, '
        'end_s = 2.8, code = "high"}]',
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "yaw_rate (gyro_z) invalid: saturated" in proc.stderr
    back = load(only_mcap(out))
    messages = _diagnostics(back)
    assert any(m.startswith("yaw_rate (gyro_z) invalid: saturated") for m in messages)
    assert any(m == "yaw_rate (gyro_z) recovered" for m in messages)
    raw = back.decoded("/raw/adc/gyro_z")
    bad = [r for r in raw if not r["valid"]]
    assert bad and all(r["reason"] == "saturated" and r["raw"] == 1023 for r in bad)
    sensor = [s for s in back.decoded("/sensor/yaw_rate") if not s["valid"]]
    assert len(sensor) == len(bad)
    check_finite_estimates(back)
    assert re.search(r"faults +[1-9]\d* detected \(sensor 1,", proc.stdout), proc.stdout


def test_bus_faults_are_reported_and_samples_marked(tmp_path: Path) -> None:
    out = tmp_path / "logs"
    proc = run_posd(
        "run",
        "--config",
        str(ROOT / "configs" / "can-mcu-virtual.toml"),
        "--duration",
        "3",
        "--out",
        str(out),
        POSD_HAL__OPTIONS__MCU_EMULATOR__FAULTS="{loss_probability = 0.1, "
        "garbage_burst_probability = 0.05}",
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    back = load(only_mcap(out))
    assert back.complete
    bus = [m for m in _diagnostics(back) if m.startswith("bus faults in the last second")]
    assert bus and any("sequence_gaps" in m for m in bus)
    raw = back.decoded("/raw/code/gyro_z")
    assert any(r["reason"] == "sequence_gap" for r in raw)  # the affected samples are marked
    check_finite_estimates(back)
    assert re.search(r"bus faults [1-9]", proc.stdout), proc.stdout
