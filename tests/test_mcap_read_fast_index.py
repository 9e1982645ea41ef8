"""The index path of :meth:`McapLog.message_batches` (messages found through each chunk's
message index records) against the full walk of every record: the same batches and the
same :class:`ReadReport`, on files written by mcap's own writer and by the daemon, and the
walk wherever the index cannot be trusted (no summary, no chunks, entries that do not
lead to a message record, counts that disagree with the statistics)."""

from __future__ import annotations

import dataclasses
import json
import struct
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, Writer

from services.audit import mcap_read
from services.audit.errors import AuditError
from services.audit.mcap_read import McapLog, _IndexPlan, raw_sample_layouts
from services.config import load_config
from services.daemon import Daemon
from services.sd_notify import Notifier

TOPICS = ("/raw/a", "/raw/b", "/other/c", "/other/d", "/other/e")


def write_log(
    path: Path,
    messages: list[tuple[int, bytes]],
    *,
    chunk_size: int = 600,
    compression: CompressionType = CompressionType.ZSTD,
    use_chunking: bool = True,
    metadata: bool = True,
) -> Path:
    """An MCAP file by mcap's writer: ``messages`` as (index into TOPICS, payload)."""
    with open(path, "wb") as fh:
        writer = Writer(
            fh, chunk_size=chunk_size, compression=compression, use_chunking=use_chunking
        )
        writer.start(profile="", library="test")
        schema = writer.register_schema("s", "jsonschema", b"{}")
        ids = [writer.register_channel(t, "json", schema) for t in TOPICS]
        if metadata:
            writer.add_metadata("posd", {"version": "test"})
        for k, (channel, payload) in enumerate(messages):
            writer.add_message(ids[channel], log_time=1000 + k, data=payload, publish_time=k)
        writer.finish()  # type: ignore[no-untyped-call]
    return path


def walk_and_index(
    path: Path, topics: list[str] | None, monkeypatch: pytest.MonkeyPatch
) -> tuple[tuple[list[Any], Any], tuple[list[Any], Any]]:
    """((batches, report) by the walk, the same by the index path); both report progress
    up to the same last call (at their own steps before it)."""
    out = []
    last = []
    for share in (0.0, 1.01):  # 0: never the index; 1.01: always when there is one
        monkeypatch.setattr(mcap_read, "INDEX_SHARE", share)
        log = McapLog.open(path, full_pass=False)
        seen: list[tuple[int, int]] = []

        def record(done: int, total: int, seen: list[tuple[int, int]] = seen) -> None:
            seen.append((done, total))

        batches = list(log.message_batches(topics, progress=record))
        out.append((batches, log.report))
        assert seen == sorted(seen) and seen[-1][1] == path.stat().st_size
        last.append(seen[-1])
    assert last[0] == last[1]
    return out[0], out[1]


def spy_on_index(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """A list that grows by one each time a read takes the index path."""
    calls: list[int] = []
    real = McapLog._indexed_batches

    def spy(self: McapLog, *args: Any) -> Any:
        calls.append(1)
        return real(self, *args)

    monkeypatch.setattr(McapLog, "_indexed_batches", spy)
    return calls


def uses_index(path: Path, topics: list[str], monkeypatch: pytest.MonkeyPatch) -> bool:
    """Whether reading ``topics`` takes the index path (with INDEX_SHARE above 1)."""
    monkeypatch.setattr(mcap_read, "INDEX_SHARE", 1.01)
    log = McapLog.open(path, full_pass=False)
    real = McapLog._indexed_batches
    calls = spy_on_index(monkeypatch)
    list(log.message_batches(topics))
    monkeypatch.setattr(McapLog, "_indexed_batches", real)
    return bool(calls)


messages_strategy = st.lists(
    st.tuples(st.integers(0, len(TOPICS) - 1), st.binary(min_size=0, max_size=40)),
    min_size=0,
    max_size=120,
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    messages=messages_strategy,
    chunk_size=st.sampled_from([64, 300, 4096]),
    compression=st.sampled_from([CompressionType.ZSTD, CompressionType.NONE]),
    wanted=st.sets(st.sampled_from(TOPICS), min_size=1),
)
def test_the_index_path_reads_what_the_walk_reads(
    tmp_path_factory: pytest.TempPathFactory,
    monkeypatch: pytest.MonkeyPatch,
    messages: list[tuple[int, bytes]],
    chunk_size: int,
    compression: CompressionType,
    wanted: set[str],
) -> None:
    path = write_log(
        tmp_path_factory.mktemp("idx") / "x.mcap",
        messages,
        chunk_size=chunk_size,
        compression=compression,
    )
    walk, index = walk_and_index(path, sorted(wanted), monkeypatch)
    assert index == walk
    if messages:  # then the file has chunks and their indexes: the index path was taken
        assert isinstance(McapLog.open(path, full_pass=False)._plan, _IndexPlan)
    flat = [m for batch in index[0] for m in batch]
    expected = [
        (TOPICS[c], 1000 + k, k, p) for k, (c, p) in enumerate(messages) if TOPICS[c] in wanted
    ]
    assert flat == expected
    assert index[1].complete and index[1].error == "" and index[1].messages == len(messages)


def test_the_index_path_is_taken_only_when_it_pays(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    messages = [(k % len(TOPICS), b"{}") for k in range(200)]
    path = write_log(tmp_path / "x.mcap", messages)
    assert uses_index(path, ["/raw/a"], monkeypatch)
    monkeypatch.setattr(mcap_read, "INDEX_SHARE", 0.5)
    log = McapLog.open(path, full_pass=False)
    assert isinstance(log._plan, _IndexPlan)
    assert log._usable_plan({1: "/raw/a"}) is not None  # a fifth of the messages
    assert log._usable_plan({1: "/raw/a", 2: "/raw/b", 3: "/other/c"}) is None  # 3/5
    assert log._usable_plan({}) is None
    # the full pass of open() and reading everything walk
    assert not uses_index(path, [], monkeypatch)


def test_files_the_index_cannot_serve_are_walked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    messages = [(k % len(TOPICS), b'{"k":%d}' % k) for k in range(300)]
    unchunked = write_log(tmp_path / "flat.mcap", messages, use_chunking=False)
    assert not uses_index(unchunked, ["/raw/a"], monkeypatch)
    walk, index = walk_and_index(unchunked, ["/raw/a"], monkeypatch)
    assert walk == index and len([m for b in index[0] for m in b]) == 60
    good = write_log(tmp_path / "good.mcap", messages)
    data = good.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) - 40])
    assert not uses_index(torn, ["/raw/a"], monkeypatch)
    log = McapLog.open(torn, full_pass=False)
    assert log._plan is None or log._plan is False
    assert log.report is not None and not log.report.complete


def _message_index_entries(path: Path, channel_topic: str) -> list[int]:
    """File offsets of the (log_time, offset) entries of ``channel_topic``'s message
    index records."""
    from mcap.reader import SeekingReader

    with open(path, "rb") as fh:
        summary = SeekingReader(fh).get_summary()
    assert summary is not None
    (channel_id,) = [c.id for c in summary.channels.values() if c.topic == channel_topic]
    data = path.read_bytes()
    out: list[int] = []
    for index in summary.chunk_indexes:
        at = index.message_index_offsets[channel_id]
        _op, _length, _cid, entries_length = struct.unpack_from("<BQHI", data, at)
        out += range(at + 15, at + 15 + entries_length, 16)
    return out


@pytest.mark.parametrize(
    "damage",
    ["offset into the middle of a record", "offset of another topic", "offset past the end"],
)
def test_an_index_entry_that_leads_nowhere_gets_the_walk_of_its_chunk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, damage: str
) -> None:
    messages = [(k % len(TOPICS), b'{"k":%d}' % k) for k in range(300)]
    path = write_log(tmp_path / "x.mcap", messages, chunk_size=2000)
    entries = _message_index_entries(path, "/raw/a")
    data = bytearray(path.read_bytes())
    entry = entries[len(entries) // 2]
    (offset,) = struct.unpack_from("<Q", data, entry + 8)
    if damage == "offset into the middle of a record":
        new = offset + 3
    elif damage == "offset past the end":
        new = 1 << 40
    else:  # the next message of /raw/b (the topics alternate): a real message record
        others = [
            struct.unpack_from("<Q", data, e + 8)[0] for e in _message_index_entries(path, "/raw/b")
        ]
        new = min(o for o in others if o > offset)
    struct.pack_into("<Q", data, entry + 8, new)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    assert uses_index(damaged, ["/raw/a", "/other/c"], monkeypatch)
    walk, index = walk_and_index(damaged, ["/raw/a", "/other/c"], monkeypatch)
    assert index == walk and walk[1].error == ""


def _indexed_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> McapLog:
    """A closed log of 100 messages over TOPICS, opened to be read through its index
    (INDEX_SHARE above 1): the tests then spoil the plan it loaded."""
    path = write_log(tmp_path / "x.mcap", [(k % len(TOPICS), b"{}") for k in range(100)])
    monkeypatch.setattr(mcap_read, "INDEX_SHARE", 1.01)
    return McapLog.open(path, full_pass=False)


def test_counts_that_disagree_with_the_statistics_are_reported(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = _indexed_log(tmp_path, monkeypatch)
    assert isinstance(log._plan, _IndexPlan)
    log._plan = dataclasses.replace(log._plan, message_count=log._plan.message_count + 1)
    got = [m for b in log.message_batches(["/raw/a"]) for m in b]
    assert len(got) == 20
    assert log.report is not None
    assert log.report.error == (
        "the message index lists 100 messages (20 of the topics read) where the "
        "statistics count 101 (20): the index is inconsistent"
    )


def test_a_chunk_with_a_bad_crc_is_refused_on_both_paths(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mcap.reader import SeekingReader

    messages = [(k % len(TOPICS), b'{"k":%d}' % k) for k in range(300)]
    path = write_log(tmp_path / "x.mcap", messages, compression=CompressionType.NONE)
    with open(path, "rb") as fh:
        summary = SeekingReader(fh).get_summary()
    assert summary is not None
    index = summary.chunk_indexes[1]
    data = bytearray(path.read_bytes())
    data[index.chunk_start_offset + index.chunk_length - 3] ^= 0x01  # a payload byte
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    for share in (0.0, 1.01):
        monkeypatch.setattr(mcap_read, "INDEX_SHARE", share)
        log = McapLog.open(bad, full_pass=False)
        with pytest.raises(AuditError, match="chunk CRC mismatch"):
            list(log.message_batches(["/raw/a"]))


def test_a_chunk_index_pointing_at_no_chunk_is_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = _indexed_log(tmp_path, monkeypatch)
    assert isinstance(log._plan, _IndexPlan)
    first = log._plan.chunks[0]
    moved = dataclasses.replace(first, chunk_start_offset=first.chunk_start_offset + 1)
    log._plan = dataclasses.replace(log._plan, chunks=(moved, *log._plan.chunks[1:]))
    with pytest.raises(AuditError, match=f"chunk index points at byte {moved.chunk_start_offset}"):
        list(log.message_batches(["/raw/a"]))


@pytest.fixture(scope="module")
def daemon_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fast-index")
    cfg = load_config(
        None,
        environ={},
        cli={"daq.offline": True, "daq.duration_s": 4.0, "mcap.out_dir": str(out)},
    )
    Daemon(cfg, notifier=Notifier(None)).run()
    (path,) = out.glob("*.mcap")
    return path


def test_the_daemons_log_reads_the_same_through_its_index(
    daemon_log: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = McapLog.open(daemon_log, full_pass=False)
    raw = [t for t in log.topics() if t.startswith("/raw/") and t != "/raw/can"]
    for topics in ([*raw, "/estimate/state", "/diagnostics"], ["/diagnostics"], raw[:1]):
        monkeypatch.setattr(mcap_read, "INDEX_SHARE", 0.5)
        assert uses_index(daemon_log, topics, monkeypatch)
        walk, index = walk_and_index(daemon_log, topics, monkeypatch)
        assert index == walk
        assert index[1].complete and index[1].error == ""


def test_a_message_outside_the_chunks_sends_the_file_to_the_walk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "x.mcap"
    with open(path, "wb") as fh:
        writer = Writer(fh, chunk_size=64)  # every message closes its chunk
        writer.start(profile="", library="test")
        schema = writer.register_schema("s", "jsonschema", b"{}")
        ids = [writer.register_channel(t, "json", schema) for t in TOPICS]
        for k in range(20):
            writer.add_message(ids[k % 2], log_time=k, data=b'{"k":%d}' % k, publish_time=k)
            if k == 9:  # a message record written between two chunks
                body = struct.pack("<HIQQ", ids[0], 0, 99, 99) + b'{"loose":1}'
                fh.write(struct.pack("<BQ", 0x05, len(body)) + body)
        writer.finish()  # type: ignore[no-untyped-call]
    log = McapLog.open(path, full_pass=False)
    assert log._plan is None
    assert not uses_index(path, ["/raw/a"], monkeypatch)
    got = [m for b in log.message_batches(["/raw/a"]) for m in b]
    assert len(got) == 11 and got[5] == ("/raw/a", 99, 99, b'{"loose":1}')


def test_the_daemons_raw_samples_take_their_layouts(daemon_log: Path) -> None:
    """Every raw sample the daemon writes is decoded by its schema's layout (the fast
    path is the path), to exactly what ``json.loads`` gives."""
    log = McapLog.open(daemon_log, full_pass=False)
    layouts = raw_sample_layouts()
    raw = [t for t in log.topics() if t.startswith(("/raw/counter/", "/raw/adc/"))]
    assert raw
    n = 0
    for topic, _lt, _pt, payload in log.messages(raw):
        layout = layouts[log.schema_name(topic)]
        values = layout.values(payload)
        assert values is not None, payload
        assert dict(zip(layout.keys, values, strict=True)) == json.loads(payload)
        n += 1
    assert n == 400 * len(raw)


def test_a_log_opened_with_the_full_pass_is_read_through_its_index_too(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    messages = [(k % len(TOPICS), b'{"k":%d}' % k) for k in range(300)]
    path = write_log(tmp_path / "x.mcap", messages)
    monkeypatch.setattr(mcap_read, "INDEX_SHARE", 0.5)
    log = McapLog.open(path)  # the full pass: no summary read yet
    assert log._plan is False and log.report is not None and log.report.complete
    calls = spy_on_index(monkeypatch)
    got = [m for b in log.message_batches(["/raw/a"]) for m in b]
    assert calls and isinstance(log._plan, _IndexPlan) and len(got) == 60
    # a file the full pass found torn is not asked for a summary
    data = path.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) - 40])
    torn_log = McapLog.open(torn)
    monkeypatch.setattr(mcap_read, "_load_plan", lambda p: pytest.fail("summary looked for"))
    assert len([m for b in torn_log.message_batches(["/raw/a"]) for m in b]) == 60
    assert torn_log._plan is None and len(calls) == 1
