"""Where the MCAP writer thread's time goes, per tick, on the daemon's own records.

    python -m bench.writer_cost [--seconds S] [--reps N] [--json PATH]

Builds ``--seconds`` of the virtual robot's tick batches with the daemon's pipeline (the
records ``BackgroundLogWriter`` gets, 19 messages a tick), then writes them, on this one
thread, ``--reps`` times each way, flushing every 50 ticks (``mcap.flush_interval_s`` =
0.5 s at 100 Hz), and reports CPU time per tick (``time.thread_time_ns``; min and median
over the repetitions, the machine is shared):

- ``encode``: ``orjson`` of every record, nothing else;
- ``mcap_floor_<c>``: mcap's public ``Writer.add_message`` of the pre-encoded records and
  ``Writer.flush`` (chunk close, message indexes, compression ``c``): what the library
  costs whoever calls it;
- ``posd_<c>``: :class:`daq.mcap_writer.McapLogWriter` ``write_many`` and ``flush`` (encoding,
  foxglove-sdk's MCAP sink, the ``fstat``/``stat`` check at each flush), with
  ``posd_<c>_flush`` its flushes alone (the SDK compresses as messages arrive, so the
  flush is cheap and the compression is in the per-message part);
- ``zstd_chunk_us`` / ``lz4_chunk_us``: compressing one 50-tick chunk's bytes, and the file
  bytes per second each compression gives.

The daemon's own figure (``bench.daemon``: the writer thread's CPU per batch) is higher than
``posd_zstd``: it adds the thread's wake-ups and runs beside the sampling thread (GIL,
caches) on a shared VM.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any

FLUSH_EVERY = 50
"""ticks per flush: ``mcap.flush_interval_s`` 0.5 s at 100 Hz"""


def tick_batches(seconds: float) -> list[list[tuple[str, int, Any]]]:
    """The daemon pipeline's record batches for ``seconds`` of the virtual robot."""
    from bench.pipeline_cost import _inputs, _pipeline

    cfg, params, ticks = _inputs(seconds)
    pipeline = _pipeline(cfg, params, ticks[0][1])
    return [list(pipeline.process(tick, snapshot)) for tick, snapshot in ticks]


def _per_tick(ns: int, ticks: int) -> float:
    return ns / ticks / 1e3


def time_encode(batches: list[list[tuple[str, int, Any]]]) -> float:
    import orjson

    dumps = orjson.dumps
    t0 = time.thread_time_ns()
    for batch in batches:
        for _topic, _t, message in batch:
            dumps(message)
    return _per_tick(time.thread_time_ns() - t0, len(batches))


def time_mcap_floor(encoded: list[list[tuple[str, int, bytes]]], compression: str) -> float:
    from mcap.writer import CompressionType, Writer

    kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}[compression]
    with tempfile.TemporaryFile() as fh:
        writer = Writer(fh, compression=kind)
        writer.start()
        schema = writer.register_schema("posd.Any", "jsonschema", b"{}")
        ids: dict[str, int] = {}
        for batch in encoded:
            for topic, _t, _d in batch:
                if topic not in ids:
                    ids[topic] = writer.register_channel(topic, "json", schema)
        add = writer.add_message
        t0 = time.thread_time_ns()
        for k, batch in enumerate(encoded):
            for topic, log_time, data in batch:
                add(ids[topic], log_time, data, log_time)
            if k % FLUSH_EVERY == FLUSH_EVERY - 1:
                writer.flush()  # type: ignore[no-untyped-call]
        elapsed = time.thread_time_ns() - t0
        writer.finish()  # type: ignore[no-untyped-call]
    return _per_tick(elapsed, len(encoded))


def time_posd(
    batches: list[list[tuple[str, int, Any]]], compression: str
) -> tuple[float, float, int]:
    """(CPU us per tick in all, of it in flushes, file bytes)."""
    from daq.mcap_writer import McapLogWriter
    from daq.pipeline import encoder_for_topic

    with tempfile.TemporaryDirectory() as tmp:
        writer = McapLogWriter(tmp, encoder_for_topic=encoder_for_topic, compression=compression)
        copies = [list(batch) for batch in batches]  # write_many may keep its list
        flush_ns = 0
        t0 = time.thread_time_ns()
        for k, batch in enumerate(copies):
            writer.write_many(batch)
            if k % FLUSH_EVERY == FLUSH_EVERY - 1:
                f0 = time.thread_time_ns()
                writer.flush()
                flush_ns += time.thread_time_ns() - f0
        elapsed = time.thread_time_ns() - t0
        writer.close()
        size = sum(p.stat().st_size for p in writer.files)
    return _per_tick(elapsed, len(batches)), _per_tick(flush_ns, len(batches)), size


def time_chunk(encoded: list[list[tuple[str, int, bytes]]], compression: str) -> float:
    import lz4.frame
    import zstandard

    compress = {"zstd": zstandard.compress, "lz4": lz4.frame.compress}[compression]
    chunk = b"".join(d for batch in encoded[:FLUSH_EVERY] for _t, _l, d in batch)
    runs = []
    for _ in range(20):
        t0 = time.thread_time_ns()
        compress(chunk)
        zlib.crc32(chunk)  # mcap's uncompressed CRC, per chunk either way
        runs.append(time.thread_time_ns() - t0)
    return statistics.median(runs) / 1e3


def run(seconds: float, reps: int) -> dict[str, Any]:
    import orjson

    batches = tick_batches(seconds)[100:]  # past the filter's start
    encoded = [[(t, lt, orjson.dumps(m)) for t, lt, m in batch] for batch in batches]
    samples: dict[str, list[float]] = {}
    sizes: dict[str, int] = {}
    for _ in range(reps):
        samples.setdefault("encode", []).append(time_encode(batches))
        for c in ("zstd", "lz4"):
            samples.setdefault(f"mcap_floor_{c}", []).append(time_mcap_floor(encoded, c))
            total, flush, size = time_posd(batches, c)
            samples.setdefault(f"posd_{c}", []).append(total)
            samples.setdefault(f"posd_{c}_flush", []).append(flush)
            sizes[c] = size
    ticks = len(batches)
    result: dict[str, Any] = {
        "ticks": ticks,
        "messages_per_tick": sum(len(b) for b in batches) / ticks,
        "reps": reps,
        "us_per_tick": {
            k: {"min": round(min(v), 1), "median": round(statistics.median(v), 1)}
            for k, v in samples.items()
        },
        "zstd_chunk_us": round(time_chunk(encoded, "zstd"), 1),
        "lz4_chunk_us": round(time_chunk(encoded, "lz4"), 1),
        "file_bytes_per_s": {c: round(n / (ticks / 100.0)) for c, n in sizes.items()},
    }
    return result


def _report(r: dict[str, Any]) -> str:
    lines = [
        f"bench.writer_cost: {r['ticks']} ticks, {r['messages_per_tick']:.1f} messages a tick, "
        f"{r['reps']} repetitions, us of CPU per tick (min / median)"
    ]
    for key, v in r["us_per_tick"].items():
        lines.append(f"  {key:18s} {v['min']:7.1f} / {v['median']:7.1f}")
    lines.append(
        f"  one 50-tick chunk: zstd {r['zstd_chunk_us']:.0f} us, lz4 {r['lz4_chunk_us']:.0f} us "
        f"(with its CRC); file {r['file_bytes_per_s']['zstd'] / 1e3:.1f} kB/s zstd, "
        f"{r['file_bytes_per_s']['lz4'] / 1e3:.1f} kB/s lz4"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.writer_cost",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--seconds", type=float, default=30.0, help="simulated seconds of ticks")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--json", metavar="PATH", default=None)
    args = parser.parse_args(argv)
    if args.seconds < 2 or args.reps < 1:
        parser.error("--seconds must be at least 2 and --reps at least 1")
    result = run(args.seconds, args.reps)
    print(_report(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
