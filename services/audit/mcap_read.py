"""Reading MCAP logs for the audit tools with mcap's public reader, on any file.

The file is walked front to back with mcap's :class:`~mcap.stream_reader.StreamReader`
(``emit_chunks=True``), so a file without a summary section (``kill -9``) reads up to its
last complete record. Each chunk is decompressed here, never past the uncompressed size
it declares, which must not exceed :data:`MAX_CHUNK_BYTES`; its CRC is checked and its
records are read by a second ``StreamReader`` over the decompressed bytes. No read
allocates more than :data:`MAX_RECORD_BYTES`, whatever a length field says.

Hostile or damaged files (:class:`ReadReport`):

- a chunk that does not decompress, inflates to another size than it declares, declares
  more than the limit or fails its CRC is skipped and reported (its byte offset and the
  messages its message index records list); the rest of the file is read;
- the walk stops at the first record that does not frame: at the end of a file cut short
  (a crash, :attr:`ReadReport.torn`: not damage) or at garbage (damage);
- a payload the caller cannot use is reported with :meth:`McapLog.bad_message`;
- no readable header, or no MCAP magic, is an :class:`AuditError` naming the offset.

Payloads are JSON, decoded by :func:`decode` (``orjson.loads``). Times: ``log_time`` /
``publish_time`` are integer ns since the Unix epoch; message ``t_ns`` fields are
monotonic ns.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, cast

import orjson
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Channel,
    Chunk,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader

from services.audit.errors import AuditError, NotMcapError

MCAP_MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 64 << 20
"""the largest uncompressed chunk read (64 MiB; posd's are ~20 kB, mcap's writers default
to 1-4 MiB): a chunk declaring more is skipped unread, so that no file makes a command
hold more than about twice this (peak RSS on every crafted file: tests/test_hostile_files.py)"""
MAX_RECORD_BYTES = MAX_CHUNK_BYTES + (1 << 20)
"""the largest record read outside a chunk (a chunk's compressed data included)"""

RawMessage = tuple[str, int, int, bytes]
"""(topic, log_time_ns, publish_time_ns, payload bytes)"""

ProgressFn = Callable[[int, int], None]
"""progress(bytes_done, bytes_total)"""

decode: Callable[[bytes], Any] = orjson.loads
"""a message payload (JSON) -> its value; raises ValueError (``orjson.JSONDecodeError``)"""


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
    torn: bool = False
    """it stopped because the file ends inside a record (a crash, or a copy cut short)"""
    bytes_recovered: int = len(MCAP_MAGIC)
    """offset just past the last record that read back whole"""
    messages: int = 0
    chunks: int = 0
    damage: list[str] = field(default_factory=list)
    """what is wrong, one line each with its byte offset: skipped chunks, garbage where
    a record should be, unusable payloads (the first of each topic)"""
    messages_lost: int = 0
    """messages of skipped chunks (as their message index records list them)"""
    bad_messages: dict[str, int] = field(default_factory=dict)
    """per topic, payloads a caller could not use (:meth:`McapLog.bad_message`)"""


class _BoundedReads:
    """The file as mcap's reader sees it: no ``read`` asks for more than
    :data:`MAX_RECORD_BYTES` (a length field of 2**63 reads what is there)."""

    def __init__(self, fh: io.BufferedReader) -> None:
        self._read = fh.read

    def read(self, n: int = -1) -> bytes:
        return self._read(n if 0 <= n <= MAX_RECORD_BYTES else MAX_RECORD_BYTES)


_WATCHED: ContextVar[list[McapLog] | None] = ContextVar("_WATCHED", default=None)


@contextmanager
def watching() -> Iterator[list[McapLog]]:
    """The logs opened inside the ``with`` block (for a command to report their damage)."""
    logs: list[McapLog] = []
    token = _WATCHED.set(logs)
    try:
        yield logs
    finally:
        _WATCHED.reset(token)


@dataclass
class McapLog:
    """One MCAP file: schemas, channels and metadata, and message iteration by topic.

    Raises :class:`NotMcapError` if the file does not start with the MCAP magic and
    :class:`AuditError` if it cannot be read at all.
    """

    path: Path
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    report: ReadReport = field(init=False)
    """what the last pass found (or the summary says: :meth:`open`)"""
    header: Header | None = None
    at: int = 0
    """byte offset of the record (chunk) the messages last yielded came from"""

    def __post_init__(self) -> None:
        self.report = ReadReport(str(self.path), 0)

    @classmethod
    def open(cls, path: str | os.PathLike[str], *, full_pass: bool = True) -> McapLog:
        """Open ``path``: its schemas, channels and metadata.

        full_pass: learn them from one pass over every record (messages skipped), which
            also fills :attr:`report`; False: from the summary section when the file has
            one that reads back (milliseconds, for a caller that reads the messages next,
            which fills :attr:`report`), and the full pass otherwise.
        """
        log = cls(Path(path))
        log._check_magic()
        watched = _WATCHED.get()
        if watched is not None:
            watched.append(log)
        if full_pass or not log._read_summary():
            for _ in log.message_batches(()):
                pass
        return log

    def _check_magic(self) -> None:
        try:
            with open(self.path, "rb") as fh:
                head = fh.read(len(MCAP_MAGIC))
        except FileNotFoundError:
            raise AuditError(f"{self.path}: no such file") from None
        except IsADirectoryError:
            raise AuditError(f"{self.path}: is a directory, not an MCAP file") from None
        except OSError as exc:
            raise AuditError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        if head != MCAP_MAGIC:
            what = "empty file" if not head else f"starts with {head[:8]!r}"
            raise NotMcapError(f"{self.path}: byte 0: not an MCAP file ({what}, no MCAP magic)")

    def _read_summary(self) -> bool:
        """Header, schemas, channels and metadata from the summary section; False (and
        nothing changed) if the file has none or any of it does not read back."""
        try:
            with open(self.path, "rb") as fh:
                reader = SeekingReader(fh, record_size_limit=MAX_RECORD_BYTES)
                summary = reader.get_summary()
                if summary is None or summary.statistics is None:
                    return False
                header = reader.get_header()
                metadata = {md.name: dict(md.metadata) for md in reader.iter_metadata()}
        except Exception:  # anything but a sound summary: the walk reads the file then
            return False
        self.header = header
        self.schemas.update(summary.schemas)
        self.channels.update(summary.channels)
        self.metadata.update(metadata)
        size = _file_size(self.path)
        stats = summary.statistics
        self.report = ReadReport(str(self.path), size, True, True, bytes_recovered=size - 8)
        self.report.messages, self.report.chunks = stats.message_count, stats.chunk_count
        return True

    # -- topics -------------------------------------------------------------------------

    def topics(self) -> list[str]:
        return sorted({c.topic for c in self.channels.values()})

    def channel(self, topic: str) -> Channel:
        for c in self.channels.values():
            if c.topic == topic:
                return c
        raise KeyError(topic)

    def schema_name(self, topic: str) -> str:
        schema = self.schemas.get(self.channel(topic).schema_id)
        return schema.name if schema is not None else ""

    def is_json(self, topic: str) -> bool:
        """The topic's messages are JSON (posd's own are all)."""
        return self.channel(topic).message_encoding == "json"

    def posd_metadata(self) -> dict[str, str]:
        """The daemon's ``posd`` metadata record (config, version, host, clocks)."""
        md = self.metadata.get("posd")
        if md is None:
            writer = f"written by {self.header.library!r}" if self.header else "a foreign log"
            raise AuditError(
                f"{self.path}: not a posd log ({writer}, no 'posd' metadata record): it "
                "has no recorded config and no posd topics to replay"
            )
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

    def bad_message(self, topic: str, exc: BaseException) -> None:
        """Report a payload of ``topic`` (from the chunk at :attr:`at`) that the caller
        could not use (``exc``: why); the first of each topic is listed in the damage."""
        report = self.report
        count = report.bad_messages.get(topic, 0)
        report.bad_messages[topic] = count + 1
        if count == 0:
            if isinstance(exc, orjson.JSONDecodeError):
                why = f"not JSON ({exc})"
            elif isinstance(exc, KeyError):
                why = f"no field {exc} (not the schema posd writes)"
            else:
                why = f"not the schema posd writes ({type(exc).__name__}: {exc})"
            report.damage.append(f"byte {self.at}: a message on {topic}: {why}")

    # -- messages -----------------------------------------------------------------------

    def messages(
        self, topics: Iterable[str] | None = None, *, progress: ProgressFn | None = None
    ) -> Iterator[RawMessage]:
        """Messages in file order, only of ``topics`` (None: all). Stops quietly at the
        first record that does not frame; :attr:`report` says how far it got and what it
        skipped."""
        for batch in self.message_batches(topics, progress=progress):
            yield from batch

    def message_batches(
        self, topics: Iterable[str] | None = None, *, progress: ProgressFn | None = None
    ) -> Iterator[list[RawMessage]]:
        """:meth:`messages` a chunk at a time (a message outside any chunk is a list of
        one)."""
        wanted = None if topics is None else set(topics)
        report = self.report = ReadReport(str(self.path), _file_size(self.path))
        selected: dict[int, str] = {}

        def on_channel(ch: Channel) -> None:
            self.channels[ch.id] = ch
            if wanted is None or ch.topic in wanted:
                selected[ch.id] = ch.topic

        for ch in list(self.channels.values()):
            on_channel(ch)
        try:
            fh = open(self.path, "rb")  # noqa: SIM115 - closed in finally (generator)
        except OSError as exc:
            raise AuditError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        skipped: list[Any] | None = None  # [offset, why, messages lost] of a skipped chunk
        try:
            records = StreamReader(
                cast(IO[bytes], _BoundedReads(fh)),
                emit_chunks=True,
                record_size_limit=MAX_RECORD_BYTES,
            ).records
            next_progress = 0
            while True:
                start = report.bytes_recovered
                try:
                    record = next(records)
                except StopIteration:
                    break
                except Exception as exc:
                    if skipped is not None:
                        self._skipped(*skipped)
                        skipped = None
                    self._stopped(fh, start, exc)
                    break
                if isinstance(record, MessageIndex):
                    if skipped is not None:
                        skipped[2] += len(record.records)
                elif skipped is not None:
                    self._skipped(*skipped)
                    skipped = None
                batch: list[RawMessage] | None = None
                if isinstance(record, Chunk):
                    report.chunks += 1
                    try:
                        data = _decompressed(record)
                    except _BadChunk as exc:
                        skipped = [start, str(exc), 0]
                    else:
                        self.at = start
                        batch = self._chunk_messages(data, start, selected, on_channel)
                elif isinstance(record, Message):
                    report.messages += 1
                    topic = selected.get(record.channel_id)
                    if topic is not None:
                        self.at = start
                        batch = [(topic, record.log_time, record.publish_time, record.data)]
                elif isinstance(record, Channel):
                    on_channel(record)
                elif isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Metadata):
                    self.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Header):
                    self.header = record
                elif isinstance(record, Statistics):
                    report.has_statistics = True
                elif isinstance(record, Footer):
                    report.complete = True
                if self.header is None:
                    raise AuditError(
                        f"{self.path}: byte {start}: the first record is "
                        f"{type(record).__name__}, not the MCAP header"
                    )
                report.bytes_recovered = fh.tell()
                if batch:
                    yield batch
                if progress is not None and report.bytes_recovered >= next_progress:
                    progress(report.bytes_recovered, report.file_size)
                    next_progress = report.bytes_recovered + (1 << 20)
            if skipped is not None:
                self._skipped(*skipped)
            if progress is not None:
                progress(report.bytes_recovered, report.file_size)
        finally:
            fh.close()

    def _skipped(self, offset: int, why: str, lost: int) -> None:
        report = self.report
        report.messages_lost += lost
        report.damage.append(
            f"byte {offset}: chunk skipped: {why} "
            + (f"({lost} messages lost)" if lost else "(no message index: messages lost unknown)")
        )

    def _stopped(self, fh: io.BufferedReader, start: int, exc: Exception) -> None:
        """The walk stopped at the record at ``start`` (``exc``: mcap's reader's
        exception): say why in :attr:`report`; no header read is an :class:`AuditError`."""
        report = self.report
        fh.seek(start)
        head = fh.read(9)
        fh.seek(max(report.file_size - len(MCAP_MAGIC), start))
        ends_closed = fh.read() == MCAP_MAGIC  # the file was finished: not a crash
        if report.complete:
            why = "the closing magic is missing or wrong after the footer"
        elif len(head) < 9 or isinstance(exc, EndOfFile | struct.error):
            why = "the file ends inside this record"
            report.torn = not ends_closed
        else:
            opcode, length = struct.unpack("<BQ", head)
            name = next((op.name for op in Opcode if op == opcode), f"opcode 0x{opcode:02x}")
            if length > report.file_size - start - 9:
                why = f"{name} record of {length} bytes runs past the end of the file"
                report.torn = not ends_closed
            elif length > MAX_RECORD_BYTES:
                why = f"{name} record of {length} bytes, above the limit of {MAX_RECORD_BYTES}"
            else:
                why = f"{name} record does not read ({type(exc).__name__}: {exc})"
        if self.header is None:
            raise AuditError(f"{self.path}: byte {start}: no readable MCAP header: {why}")
        report.error = f"byte {start}: {why}"
        if not report.torn:
            report.damage.append(f"{report.error}; the rest of the file is not read")

    def _chunk_messages(
        self,
        data: bytes,
        offset: int,
        selected: dict[int, str],
        on_channel: Callable[[Channel], None],
    ) -> list[RawMessage]:
        """The messages of ``selected`` channels in a chunk's decompressed records (read
        by mcap's stream reader); its channels and schemas are taken in on the way."""
        report = self.report
        out: list[RawMessage] = []
        append, get = out.append, selected.get
        stream = io.BytesIO(data)
        end = 0
        count = 0
        try:
            for record in StreamReader(
                stream, skip_magic=True, record_size_limit=len(data)
            ).records:
                end = stream.tell()
                if type(record) is Message:
                    count += 1
                    topic = get(record.channel_id)
                    if topic is not None:
                        append((topic, record.log_time, record.publish_time, record.data))
                elif type(record) is Channel:
                    on_channel(record)
                elif type(record) is Schema:
                    self.schemas[record.id] = record
        except EndOfFile:
            if end != len(data):
                report.damage.append(
                    f"byte {offset}: chunk record at chunk offset {end} runs past its chunk"
                )
        except Exception as exc:
            report.damage.append(
                f"byte {offset}: chunk record at chunk offset {end} does not read "
                f"({type(exc).__name__}: {exc}); the rest of the chunk is lost"
            )
        report.messages += count
        return out


class _BadChunk(Exception):
    pass


def _decompressed(chunk: Chunk) -> bytes:
    """A chunk's records: decompressed to at most the size it declares (which must be
    at most :data:`MAX_CHUNK_BYTES`), the size and the CRC (unless 0) checked."""
    size, name = chunk.uncompressed_size, chunk.compression
    if size > MAX_CHUNK_BYTES:
        raise _BadChunk(f"declares {size} bytes uncompressed, above the limit of {MAX_CHUNK_BYTES}")
    if name not in ("zstd", "lz4", ""):
        raise _BadChunk(f"unknown compression {name!r}")
    try:
        if name == "zstd":
            import zstandard

            dctx = zstandard.ZstdDecompressor(max_window_size=1 << 27)
            with dctx.stream_reader(chunk.data, read_across_frames=True) as reader:
                data = reader.read(size + 1)
        elif name == "lz4":
            import lz4.frame

            data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
        else:
            data = chunk.data
    except Exception as exc:  # zstandard.ZstdError, lz4's RuntimeError, an ImportError
        raise _BadChunk(f"bad {name} data ({type(exc).__name__}: {exc})") from None
    if len(data) != size:
        more = "more" if len(data) > size else f"{len(data)}"
        raise _BadChunk(f"inflates to {more} bytes, not the {size} it declares")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _BadChunk("CRC mismatch (corrupt data)")
    return data


def _file_size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0
