"""Bus faults on the CAN bridge (configs/can-mcu-virtual.toml: python-can's real
``virtual`` interface, the MCU emulator inside the backend), with the daemon run in this
process (the same :class:`services.daemon.Daemon` as ``posd run``) so a test can put
frames on the same virtual bus. Each case runs 5 s and checks, from the MCAP read back:
the daemon ran to the end (never exited early, no traceback), ticked at 100 Hz all along,
reported the fault in /diagnostics, marked the affected samples (never passed them as
valid) and kept the estimate finite.

Measured on this machine (5 s runs, seed 0), asserted with margin:

- 10 % random frame loss: ~10 % of the gyro samples marked ``sequence_gap`` (bound 4-20 %);
- garbage bursts (20 % of cycles, 5 frames of random IDs/lengths/data): counted as
  unknown IDs / wrong DLC / decode errors; every good frame still decodes (>= 97 % of
  gyro samples valid);
- the MCU silent for 2 s: the samples of those 2 s are marked ``stale`` (200 +- 30), the
  channels are named invalid and recovered in /diagnostics;
- bus-off (an error frame with CAN_ERR_BUSOFF from another node): ``bus_off`` counted and
  named, the backend reconnects (``reconnects``); the frames lost meanwhile (~11) mark
  their samples ``sequence_gap``/``stale`` and samples are valid again within 1 s;
- garbage after the tick loop's last look (a 2 s run): reported at shutdown all the same.
"""

from __future__ import annotations

import asyncio
import io
import re
import threading
import time
from pathlib import Path

import can
import pytest

from hal.can.backend import CAN_ERR_BUSOFF
from services.config import load_config
from services.daemon import Daemon, RunSummary
from services.sd_notify import Notifier
from tests.daemon_helpers import ROOT, check_finite_estimates, load, only_mcap
from tests.mcap_helpers import ReadBack

pytestmark = pytest.mark.slow  # 5 s of daemon per case

CONFIG = ROOT / "configs" / "can-mcu-virtual.toml"
SECONDS = 5.0


def _run(
    tmp_path: Path, env: dict[str, str], during=None, seconds: float = SECONDS
) -> tuple[RunSummary, ReadBack, list[str]]:
    out = tmp_path / "logs"
    config = load_config(
        CONFIG, environ=env, cli={"daq.duration_s": seconds, "mcap.out_dir": str(out)}
    )
    daemon = Daemon(config, config_source=str(CONFIG), notifier=Notifier({}), out=io.StringIO())
    injector = None
    if during is not None:
        injector = threading.Thread(target=during, daemon=True)
        injector.start()
    summary = daemon.run()
    if injector is not None:
        injector.join(10)
    assert summary.stopped_by == "duration"  # ran to the end
    back = load(only_mcap(out))
    assert back.complete
    timing = back.decoded("/daq/timing")
    slots = len(timing) + sum(len(t["missed_slots"]) for t in timing)
    assert slots >= seconds * 100 - 5  # every slot of the run accounted for
    check_finite_estimates(back)
    messages = [d["message"] for d in back.decoded("/diagnostics")]
    return summary, back, messages


def _reasons(back: ReadBack, topic: str = "/raw/code/gyro_z") -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in back.decoded(topic):
        counts[r["reason"]] = counts.get(r["reason"], 0) + 1
    return counts


def _bus_reports(messages: list[str]) -> str:
    return "\n".join(m for m in messages if m.startswith("bus faults in the last second"))


def test_ten_percent_frame_loss(tmp_path: Path) -> None:
    summary, back, messages = _run(
        tmp_path, {"POSD_HAL__OPTIONS__MCU_EMULATOR__FAULTS": "{loss_probability = 0.1}"}
    )
    reasons = _reasons(back)
    total = sum(reasons.values())
    gap_fraction = reasons.get("sequence_gap", 0) / total
    print(f"10 % loss: gyro sample reasons {reasons} ({100 * gap_fraction:.1f} % gaps)")
    assert 0.04 <= gap_fraction <= 0.20
    assert "sequence_gaps" in _bus_reports(messages)
    assert summary.bus_faults > 0


def test_garbage_bursts(tmp_path: Path) -> None:
    summary, back, messages = _run(
        tmp_path,
        {
            "POSD_HAL__OPTIONS__MCU_EMULATOR__FAULTS": "{garbage_burst_probability = 0.2, "
            "garbage_burst_frames = 5}"
        },
    )
    reasons = _reasons(back)
    valid = reasons.get("ok", 0) / sum(reasons.values())
    print(f"garbage bursts: gyro sample reasons {reasons}")
    assert valid >= 0.97
    report = _bus_reports(messages)
    assert any(k in report for k in ("unknown_id", "wrong_dlc", "decode_error", "unmapped"))
    mcu_ids = {0x100, 0x101, 0x1F0}  # MCU_ENCODERS, MCU_IMU, MCU_STATUS (posd_mcu.dbc)
    garbage = [f for f in back.decoded("/raw/can") if f["arbitration_id"] not in mcu_ids]
    assert garbage  # every received frame is logged, garbage included
    assert summary.bus_faults > 0


def test_silent_bus_for_two_seconds(tmp_path: Path) -> None:
    summary, back, messages = _run(
        tmp_path,
        {"POSD_HAL__OPTIONS__MCU_EMULATOR__FAULTS": "{silent_periods_s = [[1.5, 3.5]]}"},
    )
    reasons = _reasons(back)
    print(f"silent 2 s: gyro sample reasons {reasons}")
    assert reasons.get("stale", 0) == pytest.approx(200, abs=30)
    assert any(m.startswith("yaw_rate (gyro_z) invalid: stale") for m in messages)
    assert any(m == "yaw_rate (gyro_z) recovered" for m in messages)
    raw = back.decoded("/raw/code/gyro_z")
    assert raw[-1]["valid"]  # and it came back
    assert summary.invalid_samples > 0


def test_bus_off_and_recovery(tmp_path: Path) -> None:
    sent: list[float] = []

    def bus_off() -> None:
        time.sleep(2.0)
        with can.Bus(interface="virtual", channel="posd-mcu") as bus:
            bus.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
        sent.append(time.monotonic())

    summary, back, messages = _run(tmp_path, {}, during=bus_off)
    assert sent
    report = _bus_reports(messages)
    print(f"bus-off: {report}")
    assert "+1 bus_off" in report
    assert "reconnects" in report
    raw = back.decoded("/raw/code/gyro_z")
    # the frames lost while the bus reconnected mark their samples; valid again <= 1 s on
    bad = [i for i, r in enumerate(raw) if not r["valid"] and i > 100]
    print(f"bus-off: {len(bad)} gyro samples marked, reasons {_reasons(back)}")
    assert bad
    assert {raw[i]["reason"] for i in bad} <= {"sequence_gap", "stale"}
    # a stall of the sampler itself (the machine held the daemon past a value's 50 ms age)
    # marks the values stale too: right, and not the bus-off's doing (a clean CI run on a
    # loaded machine: 4 slots missed 1.9 s after the bus-off, 3 samples stale after them)
    missed = {s for t in back.decoded("/daq/timing") for s in t["missed_slots"]}

    def after_a_stall(i: int) -> bool:
        tick = raw[i]["tick"]
        return raw[i]["reason"] == "stale" and any(tick - k in missed for k in range(1, 11))

    episode = [i for i in bad if not after_a_stall(i)]
    assert episode and episode[-1] - episode[0] <= 100
    assert all(r["valid"] for r in raw[bad[-1] + 1 :])
    assert summary.bus_faults >= 2


def test_the_bus_faults_of_the_last_second_reach_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The tick loop reports the bus-fault counters once a second; what grew after its
    last look, in the run's last second, is reported at shutdown too (before the fix it
    was missing from /diagnostics and from the summary's bus_faults). The garbage is sent
    here right after the loop ends, and counted by the backend before the shutdown."""
    garbage = 7
    tick_loop = Daemon._tick_loop
    counted: list[int] = []

    async def loop_then_garbage(self: Daemon) -> None:
        await tick_loop(self)
        stats = self._backend.stats  # type: ignore[union-attr]
        before = stats()["unknown_id"]
        with can.Bus(interface="virtual", channel="posd-mcu") as bus:
            for k in range(garbage):
                bus.send(can.Message(arbitration_id=0x555, data=bytes([k] * 8)))
        deadline = time.monotonic() + 30  # generous: only a hung backend takes it
        while stats()["unknown_id"] < before + garbage and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        counted.append(stats()["unknown_id"] - before)

    monkeypatch.setattr(Daemon, "_tick_loop", loop_then_garbage)
    summary, _, messages = _run(tmp_path, {}, seconds=2.0)
    assert counted == [garbage]  # the backend saw them all, after the loop's last look
    reports = _bus_reports(messages)
    reported = sum(int(n) for n in re.findall(r"\+(\d+) unknown_id", reports))
    print(f"garbage after the loop: {reports!r}, bus_faults {summary.bus_faults}")
    assert reported == garbage
    assert summary.bus_faults >= garbage
