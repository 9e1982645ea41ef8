"""Read cost of the HAL: microseconds per 100 Hz sample (one ``Backend.read_all``).

``python -m bench.hal_read --json PATH [--samples N] [--backends virtual,upp]``

Each backend is read at 100 Hz on absolute deadlines (``t0 + k * 10 ms``, as the daemon
does), and the wall time of every ``read_all`` call is recorded (``time.perf_counter_ns``
around the call), together with the reading thread's CPU time. Printed and written as::

    {"backends": {NAME: {"median_us": ..., "p99_us": ..., "samples": N,
                         "max_us": ..., "cpu_median_us": ..., "invalid_samples": ...,
                         "invalid_reasons": {REASON: n}, "setup": "..."}}}

Backends measured: ``virtual`` (the simulator in-process) and ``upp`` (the register
driver on the card emulator, a separate process in wall-clock mode: the figure includes
the emulator's command latency, i.e. what the daemon would wait on this machine; a real
card answers in microseconds), and the CAN bridge: ``can-virtual``, ``can-slcan`` (the
MCU emulator behind python-can's virtual bus / an emulated slcan adapter on a pty) and
``can-comma2k19`` (the RAV4 log replayed in real time). A CAN read only takes the frames
already decoded by the Notifier's thread, so its figure is the tick-path cost; the frame
path runs concurrently in that thread. A backend that cannot run here is reported as
skipped.

Adding a backend (the hook): write a runner ``def run_x(samples: int) -> list[Reading]``
that opens the backend, calls :func:`paced_reads` and closes it, and add it to
:data:`RUNNERS` (e.g. ``RUNNERS["can-virtual"] = run_can_virtual``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hal.base import Backend
from hal.config import HalConfig, load_hal_config
from hal.errors import HalError
from hal.registry import open_backend

TICK_NS = 10_000_000
ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"


@dataclass(frozen=True, slots=True)
class Reading:
    """One timed ``read_all``: wall ns, thread CPU ns, the reasons of its invalid samples."""

    wall_ns: int
    cpu_ns: int
    invalid: tuple[str, ...]


def paced_reads(
    backend: Backend, samples: int, *, before: Callable[[], object] | None = None
) -> list[Reading]:
    """Read ``samples`` snapshots at 100 Hz on absolute deadlines; time each call."""
    out: list[Reading] = []
    t0 = time.monotonic_ns() + TICK_NS
    for k in range(samples):
        deadline = t0 + k * TICK_NS
        now = time.monotonic_ns()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
        if before is not None:
            before()
        cpu = time.thread_time_ns()
        start = time.perf_counter_ns()
        snap = backend.read_all(deadline)  # the tick's slot time, as the daemon passes
        wall = time.perf_counter_ns() - start
        out.append(
            Reading(wall, time.thread_time_ns() - cpu, tuple(f.reason.value for f in snap.faults))
        )
    return out


def _with_options(config: HalConfig, **options: Any) -> HalConfig:
    data = config.model_dump(mode="json")
    data["options"] = {**config.options, **options}
    return HalConfig.model_validate(data)


def run_virtual(samples: int) -> list[Reading]:
    config = _with_options(
        load_hal_config(DATA / "hal-virtual.toml"),
        scenario="hal_contract_drive",
        scenarios_file=str(DATA / "hal-test-scenarios.toml"),
    )
    backend = open_backend(config)
    try:
        return paced_reads(backend, samples)
    finally:
        backend.close()


def run_upp(samples: int) -> list[Reading]:
    from hal.upp.emulator import EmulatorProcess

    shm = Path("/dev/shm") / f"posd-bench-upp-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    with EmulatorProcess(
        shm,
        mode="wall",
        scenario="hal_contract_drive",
        scenarios_file=DATA / "hal-test-scenarios.toml",
    ) as emu:
        backend = open_backend(
            _with_options(load_hal_config(DATA / "hal-upp-emulator.toml"), path=str(emu.path))
        )
        try:
            return paced_reads(backend, samples)
        finally:
            backend.close()


def run_upp_stepped(samples: int) -> list[Reading]:
    """The same driver on the emulator in stepped mode: each read follows an (untimed)
    step, which leaves the emulator polling its registers, so the figure is the driver's
    register traffic plus the emulator's loop without its idle-sleep wake-up."""
    from hal.upp.emulator import EmulatorProcess

    shm = Path("/dev/shm") / f"posd-bench-upp-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    with EmulatorProcess(
        shm,
        mode="stepped",
        scenario="hal_contract_drive",
        scenarios_file=DATA / "hal-test-scenarios.toml",
    ) as emu:
        backend = open_backend(
            _with_options(load_hal_config(DATA / "hal-upp-emulator.toml"), path=str(emu.path))
        )
        try:
            return paced_reads(backend, samples, before=emu.step)
        finally:
            backend.close()


def _run_can(config_name: str, samples: int, **options: Any) -> list[Reading]:
    """The CAN bridge on a shipped config; its feeder (the MCU emulator, or the log
    replay) runs inside the backend in real time, as in the daemon."""
    config = _with_options(load_hal_config(ROOT / "configs" / config_name), **options)
    backend = open_backend(config)
    try:
        time.sleep(0.2)  # let the first frames arrive
        return paced_reads(backend, samples)
    finally:
        backend.close()


def run_can_virtual(samples: int) -> list[Reading]:
    return _run_can("can-mcu-virtual.toml", samples, channel=f"bench-{uuid.uuid4().hex[:8]}")


def run_can_slcan(samples: int) -> list[Reading]:
    link = Path("/tmp") / f"posd-bench-slcan-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    return _run_can("can-mcu-slcan.toml", samples, channel=str(link))


def run_can_comma2k19(samples: int) -> list[Reading]:
    return _run_can(
        "comma2k19.toml",
        samples,
        channel=f"bench-{uuid.uuid4().hex[:8]}",
        replay={"log": "../shared/data/comma2k19/can.log", "speed": 1.0},
    )


RUNNERS: dict[str, Callable[[int], list[Reading]]] = {
    "virtual": run_virtual,
    "upp": run_upp,
    "upp-stepped": run_upp_stepped,
    "can-virtual": run_can_virtual,
    "can-slcan": run_can_slcan,
    "can-comma2k19": run_can_comma2k19,
}
"""name -> runner; the CAN bridge adds its own (see the module docstring)."""

SETUPS: dict[str, str] = {
    "virtual": "simulator in-process, one 10 ms sample per read",
    "upp": "register driver on the card emulator (separate process, wall-clock mode, "
    "polls every 100 us when idle)",
    "upp-stepped": "register driver on the card emulator in stepped mode (each read after "
    "an untimed step: no idle-sleep wake-up in the figure)",
    "can-virtual": "CAN bridge on python-can virtual, MCU emulator thread in-process "
    "(3 frames per 10 ms cycle), Notifier thread; read = pending queue -> held values",
    "can-slcan": "CAN bridge on python-can slcan through a pty, emulated Lawicel adapter "
    "and MCU emulator threads in-process; the slcan reader parses byte by byte",
    "can-comma2k19": "CAN bridge on python-can virtual, the RAV4 log's can0 replayed in real "
    "time (~900 frames/s, 3 of 40 IDs decoded)",
}


def _percentile(sorted_values: list[int], q: float) -> int:
    index = min(len(sorted_values) - 1, max(0, round(q * (len(sorted_values) - 1))))
    return sorted_values[index]


def summarise(name: str, readings: list[Reading]) -> dict[str, Any]:
    walls = sorted(r.wall_ns for r in readings)
    cpus = sorted(r.cpu_ns for r in readings)
    return {
        "median_us": round(statistics.median(walls) / 1e3, 2),
        "p99_us": round(_percentile(walls, 0.99) / 1e3, 2),
        "samples": len(readings),
        "max_us": round(walls[-1] / 1e3, 2),
        "cpu_median_us": round(statistics.median(cpus) / 1e3, 2),
        "invalid_samples": sum(len(r.invalid) for r in readings),
        "invalid_reasons": dict(Counter(reason for r in readings for reason in r.invalid)),
        "setup": SETUPS.get(name, ""),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.hal_read",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", type=Path, required=True, help="write the figures here")
    parser.add_argument("--samples", type=int, default=1000, help="100 Hz reads per backend")
    parser.add_argument(
        "--backends", default=",".join(RUNNERS), help=f"comma list of {', '.join(RUNNERS)}"
    )
    args = parser.parse_args(argv)
    wanted = [name.strip() for name in args.backends.split(",") if name.strip()]
    unknown = [name for name in wanted if name not in RUNNERS]
    if unknown:
        parser.error(f"unknown backend(s) {unknown}; known: {', '.join(RUNNERS)}")
    if args.samples < 10:
        parser.error("--samples must be >= 10")
    results: dict[str, dict[str, Any]] = {}
    skipped: dict[str, str] = {}
    for name in wanted:
        print(f"measuring {name} ...", flush=True)
        try:
            readings = RUNNERS[name](args.samples)
        except (HalError, OSError) as exc:
            skipped[name] = f"{type(exc).__name__}: {exc}"
            continue
        results[name] = summarise(name, readings)
    print(f"HAL read cost per 100 Hz sample ({args.samples} paced reads per backend)")
    header = f"{'backend':<14}{'median us':>11}{'p99 us':>10}{'max us':>10}{'cpu med us':>12}"
    print(header + f"{'invalid':>9}")
    for name, figures in results.items():
        print(
            f"{name:<14}{figures['median_us']:>11.1f}{figures['p99_us']:>10.1f}"
            f"{figures['max_us']:>10.1f}{figures['cpu_median_us']:>12.1f}"
            f"{figures['invalid_samples']:>9d}"
        )
        if figures["invalid_reasons"]:
            print(f"{'':<14}invalid: {figures['invalid_reasons']}")
    for name, why in skipped.items():
        print(f"{name:<14}skipped: {why}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"backends": results}, indent=2) + "\n", encoding="utf-8")
    return 0 if results else 1


if __name__ == "__main__":
    sys.exit(main())
