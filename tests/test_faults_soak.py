"""``python -m bench.soak`` end to end, shortened to 20 s (the 30-minute figures are in
the issue note): random sensor faults and one disk-full window, then the checks of the
files the benchmark makes (every file read back, slots accounted for outside the
window, no traceback) must pass and the JSON must carry the interface's figures."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from bench.stall_witness import Witnesses, attribute
from tests.daemon_helpers import ROOT, posd_env


@pytest.mark.slow  # 20 s of daemon
def test_short_soak_passes_its_own_checks(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    proc = subprocess.run(
        [sys.executable, "-m", "bench.soak", "--minutes", "0.34", "--json", str(out)],
        cwd=ROOT,
        env=posd_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads(out.read_text())
    for key in ("missed_ticks", "rss_mib_at_ready", "rss_mib_at_end", "integrity_ok"):
        assert key in result, key
    assert result["integrity_ok"] and result["exit_status"] == 0
    assert len(result["disk_full_windows_s"]) == 1  # the window was applied and lifted
    assert result["write_errors"] >= 1
    assert result["files"]["complete"] >= 1 and not result["files"]["unreadable"]
    assert result["ticks_unaccounted_outside_disk_full_windows"] == 0
    assert result["ticks"] >= 0.34 * 60 * 100 * 0.8
    assert "verdict" in proc.stdout
    stalls = result["stalls"]  # every missed slot is either the machine's or the daemon's
    kinds = ("missed_own", "missed_in_machine_stalls", "missed_in_one_cpu_stalls")
    assert sum(stalls[k] for k in kinds) + stalls["missed_unseen"] == result["missed_ticks"]
    assert stalls["missed_unseen"] >= 0
    assert len(stalls["witness_policies"]) == len(os.sched_getaffinity(0))


def test_a_stopped_witness_records_its_gap_and_bursts_are_sorted_by_who_was_silent(
    tmp_path: Path,
) -> None:
    """A witness held (SIGSTOP) for 0.3 s records a gap covering the hold; a missed burst
    inside it is a one-CPU stall, machine-wide only if every CPU's witness was silent
    then, and the daemon's own where no witness was silent over half of it."""
    witnesses = Witnesses.start(tmp_path)
    time.sleep(1.0)  # the interpreters are up and watching
    proc = witnesses.processes[0][1]
    held_from = time.monotonic_ns()
    proc.send_signal(signal.SIGSTOP)
    time.sleep(0.3)
    proc.send_signal(signal.SIGCONT)
    held_to = time.monotonic_ns()
    time.sleep(0.2)
    docs = witnesses.stop()
    assert len(docs) == len(os.sched_getaffinity(0))
    assert any(
        a <= held_from + 10_000_000 and b >= held_to - 10_000_000 for a, b in docs[0]["gaps_ns"]
    )
    burst = (5, held_from + 50_000_000, held_from + 100_000_000)
    verdict = attribute([burst], docs)
    assert verdict["missed_own"] == 0  # the held witness covers it
    if len(docs) == 1:
        assert verdict["missed_in_machine_stalls"] == 5
    else:  # the other witnesses ran through the hold (unless the machine stalled too)
        kind = (
            "missed_in_machine_stalls" if verdict["machine_stalls"] else "missed_in_one_cpu_stalls"
        )
        assert verdict[kind] == 5
    both = [{"gaps_ns": [[0, 100]], "policy": "x"}, {"gaps_ns": [[50, 150]], "policy": "x"}]
    sorted_out = attribute([(3, 60, 90), (2, 120, 140), (4, 200, 220), (1, 140, 260)], both)
    assert sorted_out["machine_stalls"] == 1
    assert sorted_out["missed_in_machine_stalls"] == 3  # both silent over all of it
    assert sorted_out["missed_in_one_cpu_stalls"] == 2  # only the second
    assert sorted_out["missed_own"] == 4 + 1  # nobody silent; silent over under half of it


def test_closed_change_events_are_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    """The daemon's filter keeps only the newest MAX_CLOSED_EVENTS ended events (it
    reports each one in /diagnostics as it happens): before, every ended event of the run
    stayed in a list, part of bench.soak's memory growth."""
    from fusion import error_model
    from fusion.change_detection import ChangeEvent
    from fusion.types import VehicleGeometry

    ended = iter(range(10**9))

    def fake_step(state: object, frame: object, geometry: object, params: object) -> object:
        k = next(ended)
        event = ChangeEvent("wheel_slip", "odometry", k, k + 1, f"event {k}")
        return state, SimpleNamespace(events=[event])

    monkeypatch.setattr(error_model, "step", fake_step)
    em = error_model.ErrorModelFilter(
        VehicleGeometry(wheelbase_m=0.5, track_m=0.4, accel_lever_arm_m=0.5)
    )
    limit = error_model.MAX_CLOSED_EVENTS
    for _ in range(limit + 250):
        em.step(None)  # type: ignore[arg-type]
    assert len(em.closed_events) == limit
    assert em.closed_events_dropped == 250
    # the newest are kept, oldest first, and all_events() still lists them
    assert em.closed_events[0].start_ns == 250
    assert em.closed_events[-1].start_ns == limit + 249
    assert [e.start_ns for e in em.all_events()][-1] == limit + 249


def test_memtrace_finds_what_grows(tmp_path: Path) -> None:
    """bench.memtrace (the soak's --tracemalloc): snapshots taken while a list grows put
    that list's allocation site at the top of the growth, with RSS and heap figures."""
    import tracemalloc

    from bench.memtrace import Tracer, compare

    tracer = Tracer(tmp_path, interval_s=3600.0, frames=5, start_after_s=0.0)
    tracemalloc.start(5)
    try:
        tracer.snapshot()
        grown = [bytes(2048) for _ in range(500)]  # ~1 MiB, on this line
        tracer.snapshot()
    finally:
        tracemalloc.stop()
    report = compare(tmp_path)
    top = report["top"][0]
    assert top["count_diff"] >= 500 and top["kib"] >= 1000
    assert top["frames"][0].endswith(f"{Path(__file__).name}:{_line_of('bytes(2048)')}")
    assert report["traced_growth_mib"] is not None and report["traced_growth_mib"] >= 0.9
    assert report["rss_growth_mib"] is not None
    assert len(grown) == 500


def _line_of(text: str) -> int:
    """The line number of ``text`` in this file (its first occurrence in code)."""
    lines = Path(__file__).read_text().splitlines()
    return next(i for i, line in enumerate(lines, 1) if text in line and "_line_of" not in line)
