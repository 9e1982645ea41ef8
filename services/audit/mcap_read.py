"""Reading posd's MCAP logs for the audit tools, tolerant of files cut short by a crash.

The file is walked front to back with mcap's :class:`~mcap.stream_reader.StreamReader`
(``emit_chunks=True``: the real reader frames every record and checks the magic; message
index records are skipped unparsed), so a
file without a summary section (``kill -9``) reads up to its last complete record. Chunks
are decompressed here and their message records scanned with ``struct`` directly (the
per-record dataclass of the stock reader costs ~8 us, about as much as the filter step
itself on a 10-minute log); the chunk's CRC is checked (``zlib.crc32``) and its schema
and channel records are parsed with mcap's own record classes.

A closed file read for a few of its topics (``posd replay``: 7 of ~19 messages a tick) is
read through its index instead (:class:`_IndexPlan`): the summary's chunk indexes give
each chunk and its message index records, whose offsets lead straight to the wanted
messages, so the others are never touched. Every chunk is still decompressed and its CRC
checked; the results (messages, :class:`ReadReport`) are the full walk's, and a file whose
index does not check out against its records gets the full walk.

Times: ``log_time`` / ``publish_time`` are integer ns since the Unix epoch (posd writes the
acquisition time mapped to wall time); message ``t_ns`` fields are monotonic ns.
"""

from __future__ import annotations

import json
import os
import struct
import sys
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Message,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader
from mcap.summary import Summary

from services.audit.errors import AuditError, NotMcapError

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x03, 0x04, 0x05
_RECORD_HEAD = struct.Struct("<BQ")
_SCAN_HEAD = struct.Struct("<BQH")
"""a record's opcode and length and, for a message, its channel id"""
_MESSAGE_TIMES = struct.Struct("<QQ")
"""a message's log_time and publish_time (after channel id and sequence)"""

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
"""a message record's opcode, length, channel id, sequence, log_time, publish_time"""
_CHUNK_HEAD = struct.Struct("<BQQQQII")
"""a chunk record's opcode, length, start and end time, uncompressed size and CRC, and
the length of its compression name"""
_INDEX_HEAD = struct.Struct("<BQHI")
"""a message index record's opcode, length, channel id and length of its entries"""
_U64 = struct.Struct("<Q")
_FOOTER = struct.Struct("<BQQQI")
"""the footer record: opcode, length, summary_start, summary_offset_start, summary_crc"""
_OP_HEADER, _OP_CHUNK, _OP_MESSAGE_INDEX, _OP_DATA_END = 0x01, 0x06, 0x07, 0x0F
_OP_ATTACHMENT, _OP_METADATA = 0x09, 0x0C
INDEX_SHARE = 0.5
"""the index path is taken when the wanted topics hold less than this share of the
file's messages (above it, walking every record costs less than following offsets)"""

RawMessage = tuple[str, int, int, bytes]
"""(topic, log_time_ns, publish_time_ns, payload bytes)"""

ProgressFn = Callable[[int, int], None]
"""progress(bytes_done, bytes_total)"""


class _StreamReader(StreamReader):
    """mcap's stream reader, skipping the per-chunk message index records unparsed (the
    scan reads every message anyway; parsing the index costs a third of the pass)."""

    def _read_record(self, opcode: int, length: int) -> Any:
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


@dataclass
class ReadReport:
    """What a pass over the file found (filled as the pass goes)."""

    path: str
    file_size: int
    complete: bool = False
    """the footer was reached: the file was closed cleanly"""
    has_statistics: bool = False
    """a summary section with a Statistics record was found"""
    error: str = ""
    """why reading stopped before the footer ('' if it did not)"""
    bytes_recovered: int = 0
    """offset just past the last record that read back whole"""
    messages: int = 0
    chunks: int = 0


@dataclass(frozen=True)
class _IndexPlan:
    """How a closed file is read through its index: the chunks (file order) from the
    summary's chunk indexes, what lies between them (checked once: no message and no
    chunk outside the index), and the statistics' message counts to check against."""

    chunks: tuple[ChunkIndex, ...]
    message_count: int
    channel_message_counts: dict[int, int]
    gap_records: tuple[Schema | Channel | Metadata, ...]
    """the schema, channel and metadata records between the chunks, in file order"""


@dataclass
class McapLog:
    """One MCAP file: schemas, channels and metadata (from the file's head, so also on a
    truncated file), and message iteration by topic.

    Raises :class:`NotMcapError` if the file does not start with the MCAP magic and
    :class:`AuditError` if it cannot be read at all.
    """

    path: Path
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    report: ReadReport | None = None
    _plan: _IndexPlan | bool | None = field(default=False, repr=False, compare=False)
    """the index plan (False: not looked for yet; None: the file has none)"""

    @classmethod
    def open(cls, path: str | os.PathLike[str], *, full_pass: bool = True) -> McapLog:
        """Open ``path``: its schemas, channels and metadata.

        full_pass: learn them from one pass over every record (messages skipped
            unparsed), which also fills :attr:`report` (complete, torn records, counts);
            False: from the summary section through mcap's own seeking reader when the
            file was closed cleanly (milliseconds instead of a pass over the whole file,
            for a caller that reads the messages next, which fills :attr:`report`
            anew), and the full pass otherwise.
        """
        p = Path(path)
        check_is_mcap(p)
        log = cls(p)
        if not full_pass and log._read_summary():
            return log
        for _ in log.messages(topics=()):
            pass
        return log

    def _read_summary(self) -> bool:
        """Schemas, channels and metadata from the summary section; False (and nothing
        changed) if the file has none or it does not read back."""
        from mcap.reader import SeekingReader

        try:
            with open(self.path, "rb") as fh:
                reader = SeekingReader(fh, record_size_limit=None)
                summary = reader.get_summary()
                if summary is None or summary.statistics is None:
                    return False
                metadata = {md.name: dict(md.metadata) for md in reader.iter_metadata()}
                try:
                    plan = _index_plan(fh, summary, _file_size(self.path))
                except Exception:  # messages are read by the walk then
                    plan = None
        except Exception:  # a torn file's tail is arbitrary bytes (mcap's
            # reader raises McapError, EOFError, OverflowError, ... on them): the full pass
            # reads such a file record by record and reports where it ends
            return False
        self.schemas.update(summary.schemas)
        self.channels.update(summary.channels)
        self.metadata.update(metadata)
        self._plan = plan
        size = _file_size(self.path)
        self.report = ReadReport(
            str(self.path),
            size,
            complete=True,
            has_statistics=True,
            bytes_recovered=size - len(MCAP_MAGIC),  # as the pass: up to the closing magic
            messages=summary.statistics.message_count,
            chunks=summary.statistics.chunk_count,
        )
        return True

    # -- topics -------------------------------------------------------------------------

    def topics(self) -> list[str]:
        return sorted({c.topic for c in self.channels.values()})

    def schema_name(self, topic: str) -> str:
        for c in self.channels.values():
            if c.topic == topic:
                schema = self.schemas.get(c.schema_id)
                return schema.name if schema is not None else ""
        raise KeyError(topic)

    def posd_metadata(self) -> dict[str, str]:
        """The daemon's ``posd`` metadata record (config, version, host, clocks)."""
        md = self.metadata.get("posd")
        if md is None:
            raise AuditError(f"{self.path}: no 'posd' metadata record (not a posd log?)")
        return md

    def check_topics(self, wanted: Iterable[str]) -> None:
        """Raise :class:`AuditError` naming the topics the file does not have."""
        known = set(self.topics())
        missing = [t for t in wanted if t not in known]
        if missing:
            raise AuditError(
                f"{self.path}: no topic {', '.join(missing)} in this log "
                f"(it has {len(known)}: {', '.join(sorted(known)) or 'none'})"
            )

    # -- messages -----------------------------------------------------------------------

    def messages(
        self,
        topics: Iterable[str] | None = None,
        *,
        progress: ProgressFn | None = None,
    ) -> Iterator[RawMessage]:
        """Messages in file order (posd writes them in time order per tick), only of
        ``topics`` (None: all; a topic first seen in the file is matched by name). Stops
        quietly at the first torn record; :attr:`report` says how far it got."""
        for batch in self.message_batches(topics, progress=progress):
            yield from batch

    def message_batches(
        self,
        topics: Iterable[str] | None = None,
        *,
        progress: ProgressFn | None = None,
    ) -> Iterator[list[RawMessage]]:
        """:meth:`messages` a chunk at a time: one list per chunk (the wanted messages of
        one chunk in file order; a message outside any chunk is a list of one). Cheaper
        per message than :meth:`messages` for a caller that loops over all of them.

        A closed file whose wanted topics hold less than :data:`INDEX_SHARE` of its
        messages is read through its message index (the same batches and report)."""
        wanted = None if topics is None else set(topics)
        torn = self.report is not None and not self.report.complete  # by a pass before
        report = ReadReport(str(self.path), _file_size(self.path))
        self.report = report
        selected: dict[int, str] = {}

        def on_channel(ch: Channel) -> None:
            self.channels[ch.id] = ch
            if wanted is None or ch.topic in wanted:
                selected[ch.id] = ch.topic

        for ch in self.channels.values():
            on_channel(ch)
        plan = self._usable_plan(selected, torn) if wanted else None
        if plan is not None:
            yield from self._indexed_batches(plan, selected, on_channel, report, progress)
            return
        try:
            fh = open(self.path, "rb")  # noqa: SIM115 - closed in finally (generator)
        except OSError as exc:
            raise AuditError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        try:
            reader = _StreamReader(fh, emit_chunks=True, record_size_limit=None)
            records = reader.records
            next_progress = 0
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except (McapError, EOFError, ValueError, struct.error, zlib.error) as exc:
                    detail = str(exc).strip() or "the file ends inside a record"
                    report.error = (
                        f"{type(exc).__name__} after byte {report.bytes_recovered}: {detail}"
                    )
                    break
                batch: list[RawMessage] | None = None
                if isinstance(record, Chunk):
                    try:
                        data = _decompress(record)
                    except (McapError, ValueError, zlib.error, OSError) as exc:
                        report.error = f"chunk at byte {report.bytes_recovered}: {exc}"
                        break
                    report.chunks += 1
                    batch = self._scan_chunk(data, selected, on_channel, report)
                elif isinstance(record, Message):
                    report.messages += 1
                    topic = selected.get(record.channel_id)
                    if topic is not None:
                        batch = [(topic, record.log_time, record.publish_time, record.data)]
                elif isinstance(record, Channel):
                    on_channel(record)
                elif isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Metadata):
                    self.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Statistics):
                    report.has_statistics = True
                elif isinstance(record, Footer):
                    report.complete = True
                elif isinstance(record, DataEnd):
                    pass
                if batch:
                    yield batch
                report.bytes_recovered = fh.tell()
                if progress is not None and report.bytes_recovered >= next_progress:
                    progress(report.bytes_recovered, report.file_size)
                    next_progress = report.bytes_recovered + (1 << 20)
            if progress is not None:
                progress(report.bytes_recovered, report.file_size)
        finally:
            fh.close()

    # -- the index path ---------------------------------------------------------------

    def _usable_plan(self, selected: dict[int, str], torn: bool = False) -> _IndexPlan | None:
        """The index plan if it pays for these channels (:data:`INDEX_SHARE`), else None
        (also for a file without one). ``torn``: a pass before found the file torn (then
        no summary is looked for)."""
        if self._plan is False:
            self._plan = None if torn else _load_plan(self.path)
        plan = self._plan
        if not isinstance(plan, _IndexPlan) or not selected:
            return None
        share = sum(plan.channel_message_counts.get(c, 0) for c in selected)
        if share >= INDEX_SHARE * plan.message_count:
            return None
        return plan

    def _indexed_batches(
        self,
        plan: _IndexPlan,
        selected: dict[int, str],
        on_channel: Callable[[Channel], None],
        report: ReadReport,
        progress: ProgressFn | None,
    ) -> Iterator[list[RawMessage]]:
        """:meth:`message_batches` through the index: the same batches, the same report."""
        for record in plan.gap_records:
            if isinstance(record, Channel):
                on_channel(record)
            elif isinstance(record, Schema):
                self.schemas[record.id] = record
            else:
                self.metadata[record.name] = dict(record.metadata)
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError as exc:
            raise AuditError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        try:
            next_progress = 0
            wanted = 0
            broke = False
            for index in plan.chunks:
                report.bytes_recovered = index.chunk_start_offset
                try:
                    batch = self._indexed_chunk(fd, index, selected, on_channel, report)
                except (McapError, ValueError, zlib.error, OSError) as exc:
                    report.error = f"chunk at byte {report.bytes_recovered}: {exc}"
                    broke = True
                    break
                wanted += len(batch)
                if batch:
                    yield batch
                report.bytes_recovered = (
                    index.chunk_start_offset + index.chunk_length + index.message_index_length
                )
                if progress is not None and report.bytes_recovered >= next_progress:
                    progress(report.bytes_recovered, report.file_size)
                    next_progress = report.bytes_recovered + (1 << 20)
            if not broke:
                # what the walk reads after the last chunk: DataEnd, the summary, the footer
                report.bytes_recovered = report.file_size - len(MCAP_MAGIC)
                report.has_statistics = report.complete = True
                counted = sum(plan.channel_message_counts.get(c, 0) for c in selected)
                if report.messages != plan.message_count or wanted != counted:
                    report.error = (
                        f"the message index lists {report.messages} messages "
                        f"({wanted} of the topics read) where the statistics count "
                        f"{plan.message_count} ({counted}): the index is inconsistent"
                    )
            if progress is not None:
                progress(report.bytes_recovered, report.file_size)
        finally:
            os.close(fd)

    def _indexed_chunk(
        self,
        fd: int,
        index: ChunkIndex,
        selected: dict[int, str],
        on_channel: Callable[[Channel], None],
        report: ReadReport,
    ) -> list[RawMessage]:
        """The wanted messages of one chunk, found through its message index records
        (read with the chunk, in one ``pread``); its records walked by :meth:`_scan_chunk`
        instead if an index entry does not lead to a wanted message record."""
        start = index.chunk_start_offset
        size = index.chunk_length + index.message_index_length
        block = os.pread(fd, size, start)
        where = f"{self.path}: the chunk index points at byte {start}"
        if len(block) != size:
            raise AuditError(f"{where}, {size} bytes of which the file does not hold")
        opcode, length, _t0, _t1, usize, crc, name_len = _CHUNK_HEAD.unpack_from(block)
        at = _CHUNK_HEAD.size + name_len
        if opcode != _OP_CHUNK or 9 + length != index.chunk_length or at + 8 > length + 9:
            raise AuditError(f"{where}, which holds no chunk of length {index.chunk_length}")
        (data_length,) = _U64.unpack_from(block, at)
        if at + 8 + data_length != index.chunk_length:
            raise AuditError(f"{where}, whose records do not fill the chunk")
        compression = block[_CHUNK_HEAD.size : at].decode()
        report.chunks += 1
        data = _decompressed(
            compression, memoryview(block)[at + 8 : index.chunk_length], usize, crc
        )
        offsets, total = _indexed_offsets(block, index, selected)
        if offsets is None:
            return self._scan_chunk(data, selected, on_channel, report)
        out: list[RawMessage] = []
        append = out.append
        unpack = _MESSAGE_HEAD.unpack_from
        get = selected.get
        end = len(data)
        done = 0  # the end of the record before: the offsets are increasing
        try:
            for pos in offsets:
                opcode, length, channel_id, _seq, log_time, publish_time = unpack(data, pos)
                nxt = pos + 9 + length
                topic = get(channel_id)
                if opcode != _OP_MESSAGE or topic is None or pos < done or nxt > end:
                    break
                append((topic, log_time, publish_time, data[pos + 31 : nxt]))
                done = nxt
            else:
                report.messages += total
                return out
        except struct.error:
            pass
        return self._scan_chunk(data, selected, on_channel, report)

    def _scan_chunk(
        self,
        data: bytes,
        selected: dict[int, str],
        on_channel: Callable[[Channel], None],
        report: ReadReport,
    ) -> list[RawMessage]:
        """The wanted messages of one decompressed chunk. One ``struct`` call reads a
        record's opcode, length and (for a message) channel id; only a wanted message's
        times and payload are read further."""
        out: list[RawMessage] = []
        append = out.append
        end = len(data)
        head = _SCAN_HEAD.unpack_from
        times = _MESSAGE_TIMES.unpack_from
        get = selected.get
        count = 0
        pos = 0
        fast_end = end - _SCAN_HEAD.size  # a whole scan head fits up to here
        while pos + 9 <= end:
            if pos <= fast_end:
                opcode, length, channel_id = head(data, pos)
            else:  # the chunk's last few bytes: a record shorter than a scan head
                opcode, length = _RECORD_HEAD.unpack_from(data, pos)
                channel_id = -1
            nxt = pos + 9 + length
            if opcode == _OP_MESSAGE:
                count += 1
                topic = get(channel_id)
                if topic is not None:
                    if nxt > end:
                        break
                    log_time, publish_time = times(data, pos + 15)
                    append((topic, log_time, publish_time, data[pos + 31 : nxt]))
            elif opcode == _OP_CHANNEL:
                if nxt > end:
                    break
                on_channel(Channel.read(ReadDataStream(BytesIO(data[pos + 9 : nxt]))))
            elif opcode == _OP_SCHEMA:
                if nxt > end:
                    break
                schema = Schema.read(ReadDataStream(BytesIO(data[pos + 9 : nxt])))
                self.schemas[schema.id] = schema
            pos = nxt
        if pos > end or pos + 9 <= end:
            # a record runs past its chunk: find it (rare; the loop above does not track it)
            pos, count = _overrun(data)
            report.error = f"record at chunk offset {pos} runs past its chunk"
        report.messages += count
        return out


def _overrun(data: bytes) -> tuple[int, int]:
    """(offset of the first record of ``data`` that runs past its end, message records
    before it)."""
    pos = 0
    end = len(data)
    messages = 0
    while pos + 9 <= end:
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        nxt = pos + 9 + length
        if nxt > end:
            break
        messages += opcode == _OP_MESSAGE
        pos = nxt
    return pos, messages


def check_is_mcap(path: Path) -> None:
    """Refuse a missing, unreadable or non-MCAP file with a message naming it."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise AuditError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise AuditError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as exc:
        raise AuditError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if head != MCAP_MAGIC:
        what = "empty file" if not head else f"starts with {head[:8]!r}"
        raise NotMcapError(f"{path}: not an MCAP file ({what}, no MCAP magic)")


def _file_size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _decompress(chunk: Chunk) -> bytes:
    return _decompressed(
        chunk.compression, chunk.data, chunk.uncompressed_size, chunk.uncompressed_crc
    )


def _decompressed(
    compression: str, records: bytes | memoryview, uncompressed_size: int, crc: int
) -> bytes:
    """A chunk's records, decompressed, their CRC checked (unless the writer left it 0)."""
    if compression == "zstd":
        import zstandard

        data: bytes = zstandard.decompress(records, uncompressed_size)
    elif compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise AuditError("an lz4-compressed chunk needs the 'lz4' package") from None
        data = lz4.frame.decompress(records)
    elif compression == "":
        data = bytes(records)
    else:
        raise AuditError(f"unknown chunk compression {compression!r}")
    if crc != 0 and zlib.crc32(data) != crc:
        raise AuditError("chunk CRC mismatch (corrupt data)")
    return data


_LITTLE_ENDIAN = sys.byteorder == "little"


def _indexed_offsets(
    block: bytes, index: ChunkIndex, selected: dict[int, str]
) -> tuple[list[int] | None, int]:
    """(the record offsets of the chunk's messages of ``selected`` channels, increasing;
    how many messages its index lists in all) from the message index records after the
    chunk in ``block``; (None, 0) if one of them does not frame as it should."""
    start = index.chunk_start_offset
    limit = len(block)
    view = memoryview(block)
    offsets: list[int] = []
    total = 0
    runs = 0
    head = _INDEX_HEAD.unpack_from
    for channel_id, at in index.message_index_offsets.items():
        pos = at - start
        if pos < index.chunk_length or pos + _INDEX_HEAD.size > limit:
            return None, 0
        opcode, length, index_channel, entries_length = head(block, pos)
        first = pos + _INDEX_HEAD.size
        if (
            opcode != _OP_MESSAGE_INDEX
            or index_channel != channel_id
            or length != 6 + entries_length
            or entries_length & 15
            or first + entries_length > limit
        ):
            return None, 0
        total += entries_length >> 4
        if channel_id in selected and entries_length:
            entries = view[first : first + entries_length]
            if _LITTLE_ENDIAN:  # (log_time, offset) pairs of little-endian u64
                offsets += entries.cast("Q")[1::2].tolist()
            else:  # pragma: no cover - no big-endian machine here
                offsets += struct.unpack(f"<{entries_length >> 3}Q", entries)[1::2]
            runs += 1
    if runs > 1:
        offsets.sort()  # runs of increasing offsets, one per channel: file order
    return offsets, total


def _load_plan(path: Path) -> _IndexPlan | None:
    """The index plan of a closed file (None if it has no usable summary)."""
    from mcap.reader import SeekingReader

    try:
        with open(path, "rb") as fh:
            summary = SeekingReader(fh, record_size_limit=None).get_summary()
            if summary is None:
                return None
            return _index_plan(fh, summary, _file_size(path))
    except Exception:  # as _read_summary: a torn tail is arbitrary bytes
        return None


def _index_plan(fh: BinaryIO, summary: Summary, size: int) -> _IndexPlan | None:
    """How to read the file of ``summary`` through its index, or None if it cannot be:
    no statistics or chunk indexes, a chunk without a message index, a channel the
    summary does not know, or anything but schema, channel, metadata and attachment
    records between the chunks (a message or a chunk there is found only by the walk)."""
    stats = summary.statistics
    chunks = tuple(sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset))
    if stats is None or not chunks:
        return None
    known = set(summary.channels)
    for index in chunks:
        if not index.message_index_length or not known.issuperset(index.message_index_offsets):
            return None
    fh.seek(size - len(MCAP_MAGIC) - _FOOTER.size)
    footer = fh.read(_FOOTER.size)
    if len(footer) != _FOOTER.size:
        return None
    opcode, length, summary_start, _offsets, _crc = _FOOTER.unpack(footer)
    if opcode != Opcode.FOOTER or length != _FOOTER.size - 9 or not summary_start:
        return None
    records: list[Schema | Channel | Metadata] = []
    pos = len(MCAP_MAGIC)
    spans = [
        (i.chunk_start_offset, i.chunk_start_offset + i.chunk_length + i.message_index_length)
        for i in chunks
    ]
    for start, end in [*spans, (summary_start, summary_start)]:
        if start < pos:
            return None
        fh.seek(pos)
        gap = fh.read(start - pos)
        if len(gap) != start - pos:
            return None
        at = 0
        while at < len(gap):
            if at + 9 > len(gap):
                return None
            opcode, length = _RECORD_HEAD.unpack_from(gap, at)
            nxt = at + 9 + length
            if nxt > len(gap):
                return None
            body = gap[at + 9 : nxt]
            if opcode == _OP_SCHEMA:
                records.append(Schema.read(ReadDataStream(BytesIO(body))))
            elif opcode == _OP_CHANNEL:
                channel = Channel.read(ReadDataStream(BytesIO(body)))
                if channel.id not in known:
                    return None
                records.append(channel)
            elif opcode == _OP_METADATA:
                records.append(Metadata.read(ReadDataStream(BytesIO(body))))
            elif not (
                opcode == _OP_ATTACHMENT
                or (opcode == _OP_HEADER and pos + at == len(MCAP_MAGIC))
                or (opcode == _OP_DATA_END and start == summary_start and nxt == len(gap))
            ):
                return None
            at = nxt
        pos = end
    return _IndexPlan(
        chunks, stats.message_count, dict(stats.channel_message_counts), tuple(records)
    )


scan_json: Callable[[str, int], tuple[Any, int]] = json.JSONDecoder().scan_once  # type: ignore[attr-defined]
"""the C scanner ``json.loads`` ends in, with ``json.loads``' default settings"""


def decode(payload: bytes) -> Any:
    """A posd message payload (JSON): exactly ``json.loads(payload)`` (same value, same
    errors), without its per-call detours for the common case, a UTF-8 JSON object with
    nothing around it (the scanner is called directly); anything else goes through
    ``json.loads``."""
    if payload[:1] == b"{" and payload[1:2] != b"\x00":  # json.detect_encoding: UTF-8
        try:
            text = payload.decode("utf-8", "surrogatepass")
            value, end = scan_json(text, 0)
        except Exception:  # json.loads below raises the exact error
            pass
        else:
            if end == len(text):
                return value
    return json.loads(payload)


def quaternion_yaw(q: dict[str, float]) -> float:
    """Heading (rad) of a rotation about z given as a quaternion dict (x, y, z, w)."""
    import math

    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# -- flat JSON objects of a known layout ------------------------------------------------
#
# posd's raw samples are flat objects written by compiled encoders (daq.messages): compact,
# keys in one order, every value a JSON scalar of the field's type. One regular
# expression per layout takes such a payload apart; a value comes out as the C scanner
# would make it (int() of an integer token, float() of a number token with a fraction or
# an exponent, the characters of a string without escapes); anything else (other keys or
# order, whitespace, escapes, non-ASCII, an integer in a float field, NaN, ...) does not
# match and goes to the scanner.

_INT = r"-?(?:0|[1-9][0-9]*+)"
_FLOAT = r"-?(?:0|[1-9][0-9]*+)(?:\.[0-9]++(?:[eE][-+]?[0-9]++)?|[eE][-+]?[0-9]++)"
_STR = r'"([ !#-\[\]-~]*+)"'
"""printable ASCII but the quote and the backslash: a string with no escape"""
_LEAF_PATTERN = {
    "int": (f"({_INT})", "int({v})"),
    "int?": (f"(?:null|({_INT}))", "(None if {v} is None else int({v}))"),
    "float": (f"({_FLOAT})", "float({v})"),
    "float?": (f"(?:null|({_FLOAT}))", "(None if {v} is None else float({v}))"),
    "str": (_STR, "{v}"),
    "str?": (f"(?:null|{_STR})", "{v}"),
    "bool": ("(?:(t)rue|false)", "({v} is not None)"),
}
"""leaf spec (daq.messages' FieldSpec) -> (pattern with one group, its value from it)"""
FLOAT_MEMO_SIZE = 1 << 14
"""number tokens whose float a layout keeps (per layout): a sensor's values repeat (an ADC
has a few hundred codes, a wheel's travel is a whole number of counts) and ``float()``
of 17 digits costs as much as the rest of the field; the same token is the same float"""


class FlatLayout:
    """Decoder for the JSON objects of one flat layout (``spec``: daq.messages'
    ``("obj", ((key, leaf), ...))`` with leaves int, float, str, bool, int?, float?,
    str?), exact: :meth:`values` gives a payload's values in key order or None, and
    whenever it gives them ``json.loads(payload)`` is the object of :attr:`keys` and
    those values (same types, same floats bit for bit)."""

    __slots__ = ("keys", "spec", "values")

    def __init__(self, spec: Any) -> None:
        import re

        if not (isinstance(spec, tuple) and len(spec) == 2 and spec[0] == "obj"):
            raise ValueError(f"a flat layout is an ('obj', fields) tuple, got {spec!r}")
        self.spec = spec
        self.keys: tuple[str, ...] = tuple(key for key, _leaf in spec[1])
        parts, exprs = [], []
        for k, (key, leaf) in enumerate(spec[1]):
            if leaf not in _LEAF_PATTERN:
                raise ValueError(f"field {key!r}: {leaf!r} is not a scalar leaf of a flat layout")
            pattern, expr = _LEAF_PATTERN[leaf]
            parts.append(re.escape(json.dumps(key) + ":") + pattern)
            exprs.append(expr.format(v=f"g{k}"))
        if len(set(self.keys)) != len(self.keys):
            raise ValueError(f"a flat layout's keys are distinct, got {self.keys!r}")
        match = re.compile(r"\{" + ",".join(parts) + r"\}").fullmatch
        names = ", ".join(f"g{k}" for k in range(len(exprs))) + ","
        lines = [
            "def values(payload):",
            "    try:",
            "        m = match(payload.decode('ascii'))",
            "        if m is None:",
            "            return None",
            f"        {names} = m.groups()",
        ]
        for k, (_key, leaf) in enumerate(spec[1]):
            if leaf in ("float", "float?"):  # memoised float(): see FLOAT_MEMO_SIZE
                lines += [
                    f"        f{k} = floats_get(g{k})",
                    f"        if f{k} is None"
                    + (f" and g{k} is not None:" if leaf == "float?" else ":"),
                    f"            f{k} = float(g{k})",
                    "            if len(floats) < limit:",
                    f"                floats[g{k}] = f{k}",
                ]
                exprs[k] = f"f{k}"
        lines += [
            f"        return ({', '.join(exprs)},)",
            "    except ValueError:  # not ASCII, or an int() beyond Python's digit limit",
            "        return None",
        ]
        source = "\n".join(lines) + "\n"
        floats: dict[str, float] = {}
        scope: dict[str, Any] = {
            "match": match,
            "floats": floats,
            "floats_get": floats.get,
            "limit": FLOAT_MEMO_SIZE,
        }
        exec(compile(source, f"<flat layout {self.keys[:3]}...>", "exec"), scope)
        self.values: Callable[[bytes], tuple[Any, ...] | None] = scope["values"]

    def decode(self, payload: bytes) -> Any:
        """Exactly ``json.loads(payload)``: from :meth:`values` when the payload has this
        layout, else from :func:`decode`."""
        values = self.values(payload)
        if values is None:
            return decode(payload)
        return dict(zip(self.keys, values, strict=True))


def raw_sample_layouts() -> dict[str, FlatLayout]:
    """The layouts of posd's raw samples by schema name (``posd.RawCounter``,
    ``posd.RawCode``), from the same field specs as their encoders."""
    from daq import messages

    return {
        model.schema_name: FlatLayout(messages.model_fields_spec(model))
        for model in (messages.RawCounterMessage, messages.RawCodeMessage)
    }
