"""The MCAP logging core: read back with the real mcap readers, flush durability under
SIGKILL, rotation, the bounded writer queue."""

from __future__ import annotations

import json
import math
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from daq.mcap_writer import BackgroundLogWriter, McapLogWriter, UnknownTopicError
from daq.messages import POSE_IN_FRAME, JsonEncoder, encoder_for, pose_in_frame
from tests.mcap_helpers import read_tolerant, validate_all

ROOT = Path(__file__).resolve().parents[1]


class CountingEncoder(JsonEncoder):
    def __init__(self) -> None:
        super().__init__(
            "test.Count",
            {"type": "object", "properties": {"i": {"type": "integer"}}, "required": ["i"]},
        )


def test_clean_file_has_summary_indexes_and_exact_times(tmp_path: Path) -> None:
    w = McapLogWriter(tmp_path, metadata={"run": {"a": "1"}})
    w.add_channel("/count", CountingEncoder())
    w.add_channel("/pose", encoder_for(POSE_IN_FRAME))
    for i in range(500):
        t = 1_700_000_000_000_000_000 + i * 10_000_000
        w.write("/count", t, {"i": i})
        w.write("/pose", t, pose_in_frame(t, "odom", i * 0.01, 0.0, 0.1))
    w.close()
    [path] = w.files
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.message_count == 1000
        assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
        assert {c.topic for c in summary.channels.values()} == {"/count", "/pose"}
        assert summary.schemas[1].name == "test.Count"
        got = [
            (ch.topic, msg.log_time, msg.publish_time, json.loads(msg.data))
            for _s, ch, msg in reader.iter_messages(topics=["/count"])
        ]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert [g[3]["i"] for g in got] == list(range(500))
    assert got[1][1] - got[0][1] == 10_000_000  # integer ns preserved exactly
    assert all(g[2] == g[1] for g in got)  # publish_time is the log time (the SDK's rule)
    assert metadata == {"run": {"a": "1"}}
    back = read_tolerant(path)
    assert back.complete and validate_all(back) == 1000


def test_unknown_topic_resolution(tmp_path: Path) -> None:
    w = McapLogWriter(tmp_path)
    with pytest.raises(UnknownTopicError):
        w.write("/nope", 1, {"i": 1})
    w2 = McapLogWriter(
        tmp_path, encoder_for_topic=lambda t: CountingEncoder() if t == "/x" else None
    )
    assert w2.write("/x", 1, {"i": 1})
    w2.close()
    w.close()
    assert read_tolerant(w2.files[0]).topics() == {"/x"}


def test_unencodable_is_counted_not_raised_and_nan_is_null(tmp_path: Path) -> None:
    w = McapLogWriter(tmp_path)
    w.add_channel("/count", CountingEncoder())
    assert not w.write("/count", 1, {"i": object()})
    assert w.write("/count", 2, {"i": 2})
    assert w.write("/count", 3, {"i": math.nan})  # JSON has no NaN: null, as the builders
    w.close()
    assert w.stats.encode_errors == 1
    back = read_tolerant(w.files[0]).messages
    assert [(m.log_time, json.loads(m.data)["i"]) for _t, m in back] == [(2, 2), (3, None)]


def test_rotation_by_size_and_time_files_self_contained(tmp_path: Path) -> None:
    w = McapLogWriter(tmp_path, rotate_bytes=20_000, chunk_size=4096, metadata={"m": {"k": "v"}})
    w.add_channel("/count", CountingEncoder())
    for i in range(5000):
        w.write("/count", i, {"i": i, "pad": "x" * 20})
    w.close()
    assert len(w.files) > 2
    seen = []
    for path in w.files:
        back = read_tolerant(path)
        assert back.complete, path
        assert back.topics() == {"/count"} and back.metadata == {"m": {"k": "v"}}
        seen += [json.loads(m.data)["i"] for _t, m in back.messages]
    assert seen == list(range(5000))  # nothing lost or duplicated across files

    w = McapLogWriter(tmp_path / "t", rotate_seconds=0.05)
    w.add_channel("/count", CountingEncoder())
    for i in range(4):
        w.write("/count", i, {"i": i})
        time.sleep(0.06)
    w.close()
    assert len(w.files) == 4
    assert len({p.name for p in w.files}) == 4


def test_never_overwrites(tmp_path: Path) -> None:
    first = McapLogWriter(tmp_path)
    first.add_channel("/count", CountingEncoder())
    first.write("/count", 1, {"i": 1})
    first.close()
    second = McapLogWriter(tmp_path)
    second.add_channel("/count", CountingEncoder())
    second.write("/count", 1, {"i": 2})
    second.close()
    assert first.files[0] != second.files[0]
    assert read_tolerant(first.files[0]).complete


_KILLED_WRITER = textwrap.dedent(
    """
    import os, signal, sys
    from daq.mcap_writer import McapLogWriter
    from daq.messages import JsonEncoder
    w = McapLogWriter(sys.argv[1], chunk_size=1 << 30)
    w.add_channel("/count", JsonEncoder("test.Count", {"type": "object"}))
    for i in range(3000):
        w.write("/count", i, {"i": i})
        if i % 1000 == 999:
            w.flush()
    for i in range(3000, 3500):  # after the last flush: may be lost
        w.write("/count", i, {"i": i})
    print("flushed", flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def _run_script(script: str, out: Path) -> subprocess.CompletedProcess[str]:
    """Run a writer script (``sys.argv[1]`` = ``out``) in its own Python process."""
    return subprocess.run(
        [sys.executable, "-c", script, str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


def _writer_stats(script: str, out: Path) -> tuple[dict[str, Any], str]:
    """A writer script that must exit 0: the JSON its last stdout line holds, and its
    stderr."""
    proc = _run_script(script, out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def test_sigkill_loses_at_most_what_followed_the_last_flush(tmp_path: Path) -> None:
    proc = _run_script(_KILLED_WRITER, tmp_path)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    [path] = list(tmp_path.glob("*.mcap"))
    back = read_tolerant(path)
    assert not back.complete
    got = [json.loads(m.data)["i"] for _t, m in back.messages]
    assert got[:3000] == list(range(3000))
    assert back.topics() == {"/count"} and back.schemas


def test_background_writer_never_blocks_and_counts_drops(tmp_path: Path) -> None:
    w = McapLogWriter(tmp_path)
    w.add_channel("/count", CountingEncoder())
    sink = BackgroundLogWriter(w, max_batches=10)
    # not started: the queue fills and further batches are dropped immediately
    t0 = time.perf_counter()
    results = [sink.submit([("/count", i, {"i": i}), ("/count", i, {"i": i})]) for i in range(15)]
    assert time.perf_counter() - t0 < 0.5
    assert results == [True] * 10 + [False] * 5
    assert sink.queue_stats.batches_dropped == 5 and sink.queue_stats.messages_dropped == 10
    sink.start()
    sink.stop()
    back = read_tolerant(w.files[0])
    assert back.complete and len(back.messages) == 20


def test_background_writer_flushes_periodically(tmp_path: Path) -> None:
    w = McapLogWriter(tmp_path, flush_interval_s=0.1, chunk_size=1 << 30)
    w.add_channel("/count", CountingEncoder())
    sink = BackgroundLogWriter(w)
    sink.start()
    for i in range(50):
        sink.submit([("/count", i, {"i": i})])
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        if len(read_tolerant(w.files[0]).messages) == 50 if w.files else False:
            break
        time.sleep(0.05)
    else:
        pytest.fail("messages were not flushed to disk within 3 s")
    assert not read_tolerant(w.files[0]).complete  # still open, already readable
    sink.stop()
    assert read_tolerant(w.files[0]).complete


_SIZE_CAPPED_WRITER = textwrap.dedent(
    """
    import json, resource, signal, sys, time
    from daq.mcap_writer import McapLogWriter
    from daq.messages import JsonEncoder
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG as an OSError instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, 60_000))
    w = McapLogWriter(sys.argv[1], chunk_size=1 << 30, retry_interval_s=0.05)
    w.add_channel("/count", JsonEncoder("test.Count", {"type": "object"}))
    for i in range(4000):
        w.write_many([("/count", i, {"i": i, "pad": "y" * 40})])
        if i % 100 == 99:
            w.flush()
            time.sleep(0.01)
    w.close()
    s = w.stats
    print(json.dumps({"errors": s.write_errors, "lost": s.messages_lost,
                      "written": s.messages_written, "files": len(w.files)}))
    """
)


def test_size_capped_file_errors_are_counted_and_logging_resumes(tmp_path: Path) -> None:
    stats, stderr = _writer_stats(_SIZE_CAPPED_WRITER, tmp_path)
    assert stats["errors"] >= 1 and stats["files"] >= 2  # failed, then a new file
    assert stats["written"] + stats["lost"] >= 4000
    assert "MCAP write failed" in stderr and "retrying in 0.05 s" in stderr
    files = sorted(tmp_path.glob("*.mcap"))
    seen: list[int] = []
    for path in files:
        back = read_tolerant(path)  # each file reads back up to its last good flush
        assert back.schemas and back.topics() == {"/count"}
        seen += [json.loads(m.data)["i"] for _t, m in back.messages]
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    assert seen[-1] > 3000  # logging resumed after the failures


_FAILED_OPEN_WRITER = textwrap.dedent(
    """
    import json, resource, signal, sys, time
    from daq.mcap_writer import McapLogWriter
    from daq.messages import JsonEncoder
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG as an OSError instead
    big = {"config_toml": "x" * 20_000}  # more than the file buffer: written at open
    w = McapLogWriter(sys.argv[1], retry_interval_s=0.02, metadata={"posd": big})
    w.add_channel("/count", JsonEncoder("test.Count", {"type": "object"}))
    resource.setrlimit(resource.RLIMIT_FSIZE, (1, resource.RLIM_INFINITY))
    for i in range(300):  # every open fails at its metadata: the disk is full
        w.write_many([("/count", i, {"i": i})] * 19)
        time.sleep(0.001)
    resource.setrlimit(resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY,) * 2)
    time.sleep(0.05)
    for i in range(300, 400):
        w.write_many([("/count", i, {"i": i})])
    w.close()
    s = w.stats
    print(json.dumps({"errors": s.write_errors, "files": [str(f) for f in w.files]}))
    """
)


def test_an_open_that_fails_leaves_no_writer_behind(tmp_path: Path) -> None:
    """A full disk fails the new file's metadata write: that SDK writer is closed at once.
    (Left on the writer's context it got every later message, refused each and printed
    the refusal: 900 lines in a 3 s outage filled a daemon's stderr pipe and stalled it.)
    Once the disk has room, the next file holds everything written from then on."""
    stats, stderr = _writer_stats(_FAILED_OPEN_WRITER, tmp_path)
    assert "AttemptedWriteAfterFailure" not in stderr
    assert stats["errors"] >= 2  # the open failed and was retried, failing again
    [path] = [Path(f) for f in stats["files"]]  # failed opens leave no file behind
    assert [json.loads(m.data)["i"] for _t, m in read_tolerant(path).messages] == list(
        range(300, 400)
    )


_FULL_CHUNK_WRITER = textwrap.dedent(
    """
    import json, resource, signal, sys
    from daq.mcap_writer import McapLogWriter
    from daq.messages import JsonEncoder
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    w = McapLogWriter(sys.argv[1], chunk_size=2000, retry_interval_s=60)
    w.add_channel("/count", JsonEncoder("test.Count", {"type": "object"}))
    w.write_many([("/count", i, {"i": i}) for i in range(50)])
    w.flush()
    resource.setrlimit(resource.RLIMIT_FSIZE, (1, resource.RLIM_INFINITY))
    written = [w.write_many([("/count", i, {"i": i, "pad": "p" * 200})]) for i in range(50, 80)]
    s = w.stats
    print(json.dumps({"written": written, "errors": s.write_errors, "lost": s.messages_lost,
                      "total_written": s.messages_written, "last_error": s.last_error}))
    """
)


def test_a_chunk_that_fills_on_a_full_disk_is_reported_without_a_traceback(
    tmp_path: Path,
) -> None:
    """A chunk that fills inside the SDK's ``Channel.log`` on a full disk: the SDK only
    prints that failure (it cannot raise there). An OSError raised through the SDK (as a
    buffered file's seek did, flushing its buffer first) is printed with its Python
    traceback: a traceback on the daemon's stderr for a full disk, seen in a stressed CI
    run of the daemon's disk-full test. posd's file is unbuffered and answers a failed
    write with "0 bytes written"; the writer reports the real error itself, once, and
    counts the chunk as lost. (With the buffered, raising file this test fails.)"""
    stats, stderr = _writer_stats(_FULL_CHUNK_WRITER, tmp_path)
    assert "Traceback" not in stderr
    assert stats["errors"] == 1 and "File too large" in stats["last_error"]
    assert 0 in stats["written"]  # the batch whose chunk could not be written
    assert stats["total_written"] == 50 and stats["lost"] == 30  # every message once
    assert "MCAP write failed" in stderr


# -- the removed-file check reads an unlinked file back instead of keeping copies -----


def _count_writer(out: Path, **kw: object) -> McapLogWriter:
    w = McapLogWriter(out, **kw)  # type: ignore[arg-type]
    w.add_channel("/count", CountingEncoder())
    w.add_channel("/raw", CountingEncoder())
    return w


def _write_counts(w: McapLogWriter, first: int, last: int) -> None:
    w.write_many(("/count", 1_700_000_000_000_000_000 + i, {"i": i}) for i in range(first, last))


def _counts_in(path: Path) -> list[int]:
    back = read_tolerant(path)
    assert not back.error, (path, back.error)
    return [json.loads(m.data)["i"] for m in back.by_topic("/count")]


def test_writer_holds_no_reference_to_written_messages(tmp_path: Path) -> None:
    """Between flushes the writer keeps nothing of what it wrote (the bytes are in mcap's
    chunk, and on disk after the flush): before, every message's bytes were kept until
    the next flush for the removed-file rewrite, ~1000 objects a flush that cost the
    writer thread ~15 % of its time."""
    w = _count_writer(tmp_path)
    payload = json.dumps({"i": 7}).encode() + b" " * 600  # not interned, not shared
    before = sys.getrefcount(payload)
    for _ in range(20):
        assert w.write("/raw", 1_700_000_000_000_000_000, payload)
    assert sys.getrefcount(payload) == before
    w.close()


def test_removed_before_the_first_flush_gets_everything_from_the_start(tmp_path: Path) -> None:
    """Nothing of the file was verified yet (no flush): the whole unlinked file is read
    back, header included, and every message goes into the new file."""
    out = tmp_path / "logs"
    w = _count_writer(out)
    _write_counts(w, 0, 40)
    [old] = w.files
    shutil.rmtree(out)
    _write_counts(w, 40, 60)
    w.flush()
    assert w.stats.files_lost == 1 and w.stats.messages_rewritten == 60
    [new] = w.files
    assert new != old
    w.close()
    assert _counts_in(new) == list(range(60))
    assert w.stats.messages_lost == 0


def test_removed_then_rotated_keeps_the_unflushed_messages(tmp_path: Path) -> None:
    """The rotation finds the file removed while messages are still in mcap's open chunk
    (never flushed): they are flushed into the unlinked file, read back and rewritten."""
    out = tmp_path / "logs"
    w = _count_writer(out, rotate_bytes=1 << 30)
    _write_counts(w, 0, 30)
    w.flush()
    shutil.rmtree(out)
    _write_counts(w, 30, 50)  # in the open chunk only
    w.rotate_bytes = 1  # the next batch rotates first
    _write_counts(w, 50, 51)
    w.close()
    assert w.stats.files_lost == 1 and w.stats.messages_rewritten == 20
    counts = sorted(i for f in w.files for i in _counts_in(f))
    assert counts == list(range(30, 51))
    assert w.stats.messages_lost == 0
