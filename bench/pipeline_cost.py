"""Per-tick cost of :meth:`daq.pipeline.Pipeline.process` and of encoding its records.

``python -m bench.pipeline_cost --json PATH [--seconds 60] [--repeats 3]``

Input: ``--seconds`` of the virtual robot on the paper's first scenario (the daemon's
default config), read from the backend once before timing (so the simulator is not
timed). Then, ``--repeats`` times, interleaved so that machine load hits every figure
alike:

- ``process``: ``Pipeline.process(tick, snapshot)`` per tick, everything included (the
  daemon's sampling-path cost, without the HAL read);
- ``process_no_estimators``: the same on a fresh pipeline whose ``estimators.step``
  returns the results recorded in the first pass (same outputs, no filter or baseline
  work): the pipeline's own cost (prefilters, the SensorFrame, record building);
- ``process_state``: ``process`` (estimators included) with the pipeline built the
  way ``posd replay`` builds it when it writes no file (``records="state"``: the
  baselines are not stepped, only ``/estimate/state`` and ``/diagnostics`` are built);
- ``process_replay``: as ``process_no_estimators`` with ``records="state"`` (only
  ``/estimate/state`` and ``/diagnostics``), when the pipeline has that option;
- ``encode``: every record of a tick encoded with :func:`daq.messages.encode` (what the
  MCAP writer thread does before the mcap record), per message schema too;
- ``write``: :meth:`daq.mcap_writer.McapLogWriter.write_many` of each tick's records
  (encoding, mcap records, zstd chunks, the flush every 0.5 s) into a temporary
  directory: the writer thread's CPU per tick.

``--classes`` instead compares the message classes and codecs :mod:`daq.messages` chose
between (:func:`measure_classes`).

It prints the median and mean microseconds per tick of each, the ratios, and the target
for the pipeline's own cost (<= 20 us median per tick); the load average is recorded at
start and end (the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

TARGET_OWN_US = 20.0
PERIOD_NS = 10_000_000


def _inputs(seconds: float) -> tuple[Any, Any, list[tuple[Any, Any]]]:
    """(config, backend params, [(tick, snapshot)]) of the virtual robot."""
    from daq.pipeline import backend_ticks
    from daq.sampler import uniform_times
    from hal.registry import create_backend
    from hal.virtual.backend import VirtualBackend
    from services.config import load_config

    cfg = load_config(None, environ={})
    backend = create_backend(cfg.hal)
    assert isinstance(backend, VirtualBackend)  # the default config's backend
    backend.open()
    try:
        n = round(seconds * 1e9 / PERIOD_NS)
        ticks = list(backend_ticks(backend, uniform_times(PERIOD_NS, PERIOD_NS, n), PERIOD_NS))
    finally:
        backend.close()
    return cfg, backend.params, ticks


def _pipeline(cfg: Any, params: Any, first: Any, **options: Any) -> Any:
    from daq.pipeline import ChannelInfo, Pipeline
    from fusion.types import Pose2D
    from hal.clock import WallClock
    from hal.types import ChannelKind

    truth = first.truth
    return Pipeline(
        channels=[ChannelInfo(c.name, c.role, ChannelKind(c.kind)) for c in cfg.hal.channels],
        code_label="adc",
        geometry=params.nominal_geometry(),
        start=Pose2D(first.t_ns, truth.x_m, truth.y_m, truth.theta_rad),
        fusion_doc=cfg.fusion,
        prefilter=cfg.prefilter.settings(),
        wall=WallClock(0, 1_700_000_000_000_000_000),
        period_ns=PERIOD_NS,
        stale_after_ns=cfg.daq.stale_after_ns,
        has_truth=True,
        baselines=cfg.daq.baselines,
        **options,
    )


def _time_process(
    pipeline: Any, ticks: list[tuple[Any, Any]], keep: list[Any] | None = None
) -> list[int]:
    clock = time.perf_counter_ns
    process = pipeline.process
    out = []
    for tick, snapshot in ticks:
        t0 = clock()
        records = process(tick, snapshot)
        out.append(clock() - t0)
        if keep is not None:
            keep.append(records)
    return out


def _canned(results: list[Any]) -> Callable[[Any], Any]:
    it = iter(results)

    def step(_frame: Any) -> Any:
        return next(it)

    return step


def _recording(step: Callable[[Any], Any], into: list[Any]) -> Callable[[Any], Any]:
    def wrapped(frame: Any) -> Any:
        result = step(frame)
        into.append(result)
        return result

    return wrapped


def _time_encode(batches: list[list[Any]], per_schema: dict[str, list[int]]) -> list[int]:
    from daq.messages import encode

    clock = time.perf_counter_ns
    out = []
    for batch in batches:
        t0 = clock()
        for _topic, _t, msg in batch:
            encode(msg)
        out.append(clock() - t0)
    # per message, by schema (a second pass, so the per-tick figure has no extra clocks);
    # the median over every message of a schema leaves the odd preemption out
    for batch in batches:
        for topic, _t, msg in batch:
            t0 = clock()
            encode(msg)
            per_schema.setdefault(topic, []).append(clock() - t0)
    return out


def _time_write(batches: list[list[Any]], out_dir: Path) -> tuple[list[int], int]:
    from daq.mcap_writer import McapLogWriter
    from daq.pipeline import encoder_for_topic

    writer = McapLogWriter(out_dir, encoder_for_topic=encoder_for_topic)
    clock = time.thread_time_ns
    out = []
    for batch in batches:
        t0 = clock()
        writer.write_many(batch)
        writer.maybe_flush()
        out.append(clock() - t0)
    writer.close()
    size = sum(p.stat().st_size for p in writer.files)
    for p in writer.files:
        p.unlink()
    return out, size


def _stats(ns: list[int]) -> dict[str, float]:
    return {
        "median_us": statistics.median(ns) / 1e3,
        "mean_us": statistics.fmean(ns) / 1e3,
        "p99_us": sorted(ns)[max(0, int(0.99 * len(ns)) - 1)] / 1e3,
    }


def _schema_topic(topic: str) -> str:
    for prefix in ("/raw/counter/", "/raw/adc/", "/sensor/", "/baseline/", "/fusion/status/"):
        if topic.startswith(prefix):
            return prefix + "*"
    return topic


def measure(seconds: float, repeats: int) -> dict[str, Any]:
    import inspect

    from daq.pipeline import Pipeline

    load_start = os.getloadavg()
    cfg, params, ticks = _inputs(seconds)
    first = ticks[0][1]
    has_replay_option = "records" in inspect.signature(Pipeline).parameters
    full: list[int] = []
    own: list[int] = []
    replay: list[int] = []
    state_full: list[int] = []
    enc_ns: list[int] = []
    write_ns: list[int] = []
    per_schema: dict[str, list[int]] = {}
    mcap_bytes = 0
    records_per_tick = 0.0
    with tempfile.TemporaryDirectory(prefix="bench-pipeline-") as tmp:
        for _ in range(repeats):
            pipeline = _pipeline(cfg, params, first)
            results: list[Any] = []
            pipeline.estimators.step = _recording(pipeline.estimators.step, results)
            batches: list[list[Any]] = []
            full += _time_process(pipeline, ticks, batches)
            canned = _pipeline(cfg, params, first)
            canned.estimators.step = _canned(results)
            own += _time_process(canned, ticks)
            if has_replay_option:
                state_full += _time_process(_pipeline(cfg, params, first, records="state"), ticks)
                lean = _pipeline(cfg, params, first, records="state")
                lean.estimators.step = _canned(results)
                replay += _time_process(lean, ticks)
            enc_ns += _time_encode(batches, per_schema)
            w, mcap_bytes = _time_write(batches, Path(tmp))
            write_ns += w
            records_per_tick = sum(len(b) for b in batches) / len(batches)
    full_s, own_s, enc_s = _stats(full), _stats(own), _stats(enc_ns)
    grouped: dict[str, list[int]] = {}
    for topic, ns in per_schema.items():
        grouped.setdefault(_schema_topic(topic), []).extend(ns)
    schemas = {k: {"median_us": statistics.median(v) / 1e3} for k, v in sorted(grouped.items())}
    result: dict[str, Any] = {
        "seconds": seconds,
        "ticks": len(ticks),
        "repeats": repeats,
        "records_per_tick": records_per_tick,
        "process": full_s,
        "process_no_estimators": own_s,
        "process_replay": _stats(replay) if replay else None,
        "process_state": _stats(state_full) if state_full else None,
        "estimators_share_median_us": full_s["median_us"] - own_s["median_us"],
        "encode": enc_s,
        "encode_per_schema": schemas,
        "write": _stats(write_ns),
        "mcap_bytes_per_s": mcap_bytes / seconds,
        "target_own_median_us": TARGET_OWN_US,
        "meets_target": own_s["median_us"] <= TARGET_OWN_US,
        "loadavg_start": load_start,
        "loadavg_end": os.getloadavg(),
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
    }
    return result


def _field_type(value: Any) -> Any:
    if isinstance(value, dict):
        return dict[str, float]
    return Any if value is None else type(value)


def _builder(cls: Any) -> Callable[[dict[str, Any]], Any]:
    return lambda fields: cls(**fields)


def measure_classes(seconds: float = 5.0, repeats: int = 7) -> dict[str, dict[str, float]]:
    """us per message to build and to encode real ``/estimate/state``, ``/daq/timing``
    and ``/raw/counter/*`` messages as each candidate class (dict of a TypedDict,
    msgspec Struct, dataclass, pydantic model) with each codec: the median over the
    messages, then the median of ``repeats`` passes (how daq.messages chose). Needs
    msgspec, which is not a posd dependency (``pip install msgspec``)."""
    import dataclasses
    import json as stdlib_json

    import msgspec
    import orjson
    import pydantic

    cfg, params, ticks = _inputs(seconds)
    pipeline = _pipeline(cfg, params, ticks[0][1])
    groups: dict[str, list[dict[str, Any]]] = {}
    for tick, snapshot in ticks:
        for topic, _t, msg in pipeline.process(tick, snapshot):
            key = "/raw/counter/*" if topic.startswith("/raw/counter/") else topic
            if key in ("/estimate/state", "/daq/timing", "/raw/counter/*"):
                groups.setdefault(key, []).append(dict(msg))
    enc = msgspec.json.Encoder().encode
    stdlib = stdlib_json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode

    def per_message(fn: Callable[[Any], Any], items: list[Any]) -> float:
        clock = time.perf_counter_ns
        medians = []
        for _ in range(repeats):
            ns = []
            for item in items:
                t0 = clock()
                fn(item)
                ns.append(clock() - t0)
            medians.append(statistics.median(ns))
        return statistics.median(medians) / 1e3

    out: dict[str, dict[str, float]] = {}
    for key, items in groups.items():
        kinds = {k: _field_type(v) for k, v in items[0].items()}
        dc = dataclasses.make_dataclass("DC", list(kinds.items()), slots=True)
        st = msgspec.defstruct("ST", list(kinds.items()))
        pm = pydantic.create_model("PM", **{k: (t, ...) for k, t in kinds.items()})  # type: ignore[call-overload]
        built = {c: [c(**d) for d in items] for c in (dc, st, pm)}
        out[key] = {
            "dict_stdlib_json_encode": per_message(lambda d: stdlib(d).encode(), items),
            "dict_build": per_message(dict, items),
            "dict_msgspec_encode": per_message(enc, items),
            "dict_orjson_encode": per_message(orjson.dumps, items),
            "struct_build": per_message(_builder(st), items),
            "struct_msgspec_encode": per_message(enc, built[st]),
            "dataclass_build": per_message(_builder(dc), items),
            "dataclass_msgspec_encode": per_message(enc, built[dc]),
            "dataclass_orjson_encode": per_message(orjson.dumps, built[dc]),
            "pydantic_build": per_message(_builder(pm), items),
            "pydantic_dump_json": per_message(lambda x: x.model_dump_json(), built[pm]),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.pipeline_cost",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", type=Path, help="write the figures as JSON here")
    parser.add_argument("--seconds", type=float, default=60.0, help="virtual robot run, s")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--classes", action="store_true", help="only the message class / codec comparison"
    )
    args = parser.parse_args(argv)
    if args.classes:
        classes = measure_classes()
        for key, row in classes.items():
            print(f"{key}, us per message:")
            print("\n".join(f"  {name:<28} {us:6.2f}" for name, us in row.items()))
        if args.json:
            args.json.write_text(json.dumps(classes, indent=2) + "\n", encoding="utf-8")
        return 0
    r = measure(args.seconds, max(1, args.repeats))

    def line(label: str, s: dict[str, float]) -> str:
        return (
            f"  {label:<26} median {s['median_us']:7.1f} us  mean {s['mean_us']:7.1f}  "
            f"p99 {s['p99_us']:7.1f}"
        )

    own = r["process_no_estimators"]
    lines = [
        f"bench.pipeline_cost: {r['ticks']} ticks x {r['repeats']} (virtual robot, "
        f"{r['records_per_tick']:.1f} records per tick), per tick:",
        line("process (all)", r["process"]),
        line("process w/o estimators", own),
    ]
    if r["process_replay"] is not None:
        lines.append(line("  records='state'", r["process_replay"]))
        lines.insert(2, line("  records='state'", r["process_state"]))
    lines += [
        line("encode (orjson)", r["encode"]),
        line("write_many (thread CPU)", r["write"]),
        "  encode per message (median over the run's messages in order, us):",
    ]
    for key, s in r["encode_per_schema"].items():
        lines.append(f"    {key:<28} {s['median_us']:6.2f}")
    verdict = "PASS" if r["meets_target"] else "MISS"
    lines.append(
        f"  pipeline's own cost {own['median_us']:.1f} us median "
        f"(target <= {r['target_own_median_us']:.0f} us): {verdict}; "
        f"load {r['loadavg_start'][0]:.2f} -> {r['loadavg_end'][0]:.2f}"
    )
    print("\n".join(lines))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
