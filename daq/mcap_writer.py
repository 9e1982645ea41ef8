"""The MCAP logging core: rotating files, periodic chunk flushes, a writer thread.

It knows no schemas: a channel is a topic plus an *encoder* passed in (any object with
``schema_name``, ``schema_encoding``, ``schema_data``, ``message_encoding`` and
``encode(message) -> bytes``, see :class:`Encoder`). Timestamps are integer nanoseconds:
``log_time`` is given by the caller (acquisition time); ``publish_time`` is the same (the
SDK's rule; posd's readers use ``log_time`` only).

The MCAP records are written by foxglove-sdk's MCAP sink (Rust, through its public Python
API: ``foxglove.open_mcap`` on a file object of ours, ``foxglove.Channel.log``), not by
``mcap.writer.Writer``: on the daemon's own records (``bench.writer_cost``, 19 messages a
tick) mcap's pure-Python writer costs 77 us of CPU per tick before posd does anything;
posd's whole writer on the SDK, encoding and compression included, 42 us. The same SDK
serves the live view. The files are plain MCAP, read back by the ``mcap`` reader like
any other.

Durability: chunks are zstd-compressed and closed (the SDK writer's ``flush()`` ends the
chunk in progress and flushes the stream) at least every ``flush_interval_s``, so after a
``kill -9`` everything up to the last flush reads back with mcap's stream reader. A clean
:meth:`McapLogWriter.close` writes the summary section and indexes.

Rotation: a new file starts when the current one reaches ``rotate_bytes`` or has been open
``rotate_seconds``; every file holds the metadata and, before a topic's first message in
it, that topic's schema and channel, so each one is self-contained (a topic with no
message in a file has no channel in it: the SDK writes channels as they are used). File
names never collide with an existing file (nothing is overwritten).

Files are created with mode 0640 and the directories the writer makes with 0750, whatever
the process umask (:data:`FILE_MODE`, :data:`DIR_MODE`).

A file removed or replaced while open (``rm -rf`` of the log directory, another file
renamed onto its path): every flush compares ``os.fstat`` of the open file with
``os.stat`` of its path (device and inode). On a mismatch the writer reports it (like an
I/O error: ``stats.last_error``, the error log, ``on_error``), finishes the old file where
it is, recreates the directory and starts a new file at once; if the old file was
unlinked (no name left, its data unreachable), the messages written since the last
flush that found it in place are written again into the new file, so nothing logged
after the removal is lost. They are read back from the unlinked file itself (it stays
readable through the open descriptor: files are opened read-write), from the position of
the last good check on, with mcap's stream reader; no copy of them is kept meanwhile
(keeping every message's bytes for 0.5 s cost the writer ~15 % of its time). Their channel
ids are the file's own: the SDK numbers a file's channels 1, 2, ... in the order of their
first message in it, which the writer notes per file; every Channel record read back is
checked against that, and on any mismatch nothing is rewritten and the loss is reported
(never a message under the wrong topic). If no new file can be made, the usual retry
every ``retry_interval_s`` applies.
"""

from __future__ import annotations

import collections
import contextlib
import io
import logging
import os
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol, cast

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions, MCAPWriter

log = logging.getLogger(__name__)

FILE_MODE = 0o640
"""mode of every MCAP file (owner read/write, group read), independent of the umask"""
DIR_MODE = 0o750
"""mode of every directory the writer (or :func:`make_log_dir`) creates"""

_OPEN_FLAGS = (
    os.O_RDWR  # read back by the removed-file check (McapLogWriter._read_back)
    | os.O_CREAT
    | os.O_EXCL
    | getattr(os, "O_CLOEXEC", 0)
    | getattr(os, "O_NOFOLLOW", 0)
)

_REWRITE_LIMIT_BYTES = 16 << 20
"""most file bytes read back for rewriting after a removal (a writer that is never
flushed gets past this; the daemon's 0.5 s are ~50 kB)"""


def make_log_dir(path: str | os.PathLike[str], mode: int = DIR_MODE) -> None:
    """Create ``path`` and its missing parents with ``mode`` (``os.chmod`` after
    ``os.mkdir``, so the umask does not widen or narrow it); directories that exist keep
    their mode. Raises OSError (e.g. FileExistsError for a file in the way)."""
    target = Path(path)
    missing: list[Path] = []
    p = target
    while not p.is_dir():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    for d in reversed(missing):
        try:
            os.mkdir(d, mode)
        except FileExistsError:
            if d.is_dir():  # made by someone else meanwhile: not ours to chmod
                continue
            raise
        os.chmod(d, mode)


def create_exclusive(path: str | os.PathLike[str], mode: int = FILE_MODE) -> Any:
    """A new file opened for unbuffered binary writing (its descriptor reads too) with
    ``mode`` whatever the umask (``O_CREAT | O_EXCL | O_NOFOLLOW``, then ``fchmod``);
    FileExistsError if anything (a file, a symlink) is already at ``path``: nothing is
    ever overwritten. Unbuffered: the SDK writes whole chunks (a few writes a flush), and
    a seek then never has buffered bytes to write (and fail) first."""
    fd = os.open(path, _OPEN_FLAGS, mode)
    try:
        os.fchmod(fd, mode)
        return os.fdopen(fd, "wb", buffering=0)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(path)
        raise


Record = tuple[str, int, Any]
"""(topic, log_time_ns, message) as queued for the writer; message is what the topic's
encoder encodes (or ``bytes``, written as they are)."""


class LogWriterError(Exception):
    """Base of the MCAP writer's errors."""


class UnknownTopicError(LogWriterError, KeyError):
    """A record names a topic that was never added with :meth:`McapLogWriter.add_channel`."""


class Encoder(Protocol):
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str

    def encode(self, message: Any) -> bytes: ...


@dataclass
class WriterStats:
    messages_written: int = 0
    bytes_written: int = 0
    """bytes of finished or flushed MCAP data on disk, over all files"""
    current_file_bytes: int = 0
    """bytes of the file being written, as of its last flush"""
    flushes: int = 0
    files_opened: int = 0
    encode_errors: int = 0
    write_errors: int = 0
    messages_lost: int = 0
    """messages that could not be written (I/O error, no file open)"""
    files_lost: int = 0
    """open files found removed or replaced (their path no longer leads to them)"""
    messages_rewritten: int = 0
    """messages written again into a new file because the file holding them was
    unlinked (counted once in ``messages_written``)"""
    last_error: str = ""


@dataclass
class _Channel:
    topic: str
    encoder: Encoder
    metadata: dict[str, str]
    sdk: Any
    """its ``foxglove.Channel`` in the writer's SDK context (lives across files)"""
    log: Callable[[bytes, int], None]
    """``sdk.base.log(data, log_time_ns)``: the native channel's ``log``, what the Python
    wrapper calls after its type checks (19 messages: 9.5 us a tick, 16.8 through the
    wrapper)"""


class _TrackedFile:
    """An open file as the SDK's MCAP writer and the rotation check see it.

    The position is counted, not asked of the OS: the SDK asks it (``seek(0, 1)``) around
    every record it writes, and ``tell`` of a file is a system call that gives up the GIL.
    A write that fails is kept in :attr:`error` (the first OSError) and answered "0 bytes
    written", which the SDK turns into an error of its own (a flush raises it; inside
    ``Channel.log``, when a chunk fills, the SDK only prints it), so the writer looks here
    after every batch. Not raised through the SDK: it would print the Python traceback
    in its message, a traceback on the daemon's stderr for a full disk."""

    __slots__ = ("_position", "_raw", "end", "error")

    def __init__(self, raw: Any) -> None:
        self._raw = raw
        self._position = 0
        self.end = 0
        """bytes in the file (the largest position written)"""
        self.error: OSError | None = None

    def write(self, data: bytes) -> int:
        if self.error is not None:
            return 0
        try:
            n = int(self._raw.write(data))
        except OSError as exc:
            self.error = exc
            return 0
        self._position += n
        if self._position > self.end:
            self.end = self._position
        return n

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        if whence == os.SEEK_CUR and offset == 0:
            return self._position
        try:
            self._position = int(self._raw.seek(offset, whence))
        except OSError as exc:
            self.error = self.error or exc
            raise
        return self._position

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        try:
            self._raw.flush()
        except OSError as exc:
            self.error = self.error or exc
            raise

    def fileno(self) -> int:
        return int(self._raw.fileno())

    def close(self) -> None:
        self._raw.close()


@dataclass
class _OpenFile:
    path: Path
    stream: _TrackedFile
    sink: MCAPWriter
    opened_monotonic: float
    channel_ids: dict[str, int] = field(default_factory=dict)
    """topic -> its channel id in this file (the SDK's: 1, 2, ... by first message)"""
    flushed: bool = False
    """a flush succeeded: the file holds records that read back"""
    identity: tuple[int, int] = (0, 0)
    """(st_dev, st_ino) of the open file, from ``os.fstat`` at open"""
    since_flush: int = 0
    """messages logged into the chunk in progress (lost with it on an I/O error)"""


class McapLogWriter:
    """Writes records to rotating, self-contained MCAP files in ``out_dir``.

    Not thread-safe: one thread owns it (:class:`BackgroundLogWriter` in the daemon).

    out_dir: directory for the files (created if needed).
    prefix: file names are ``<prefix>-<UTC start>-<seq>.mcap``.
    file_name: instead, write one file of this name (``posd replay --out``): never rotated,
        and no second file after an error (:meth:`open` raises FileExistsError).
    rotate_bytes / rotate_seconds: start a new file past this size / age (None: never).
    flush_interval_s: close the chunk in progress and flush at least this often.
    chunk_size: also close a chunk when it grows past this many bytes.
    fsync: ``os.fsync`` after each flush (survives power loss, not only process death).
    metadata: MCAP metadata records (name -> str map) written into every file.
    profile: the MCAP header's profile (its ``library`` is the SDK's own name; posd's
        version is in the ``posd`` metadata).
    encoder_for_topic: resolves a topic first seen in :meth:`write` to its encoder
        (None: such a topic raises :class:`UnknownTopicError`).
    retry_interval_s: after an I/O error, how long to wait before opening a new file.
    on_encoded: called (on the writing thread) with each batch's records as written,
        ``(topic, log_time_ns, encoded data, publish_time_ns)`` (publish = log time):
        the one encoding shared with another sink (the daemon's live view); it must not
        block.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        *,
        prefix: str = "posd",
        file_name: str | None = None,
        rotate_bytes: int | None = None,
        rotate_seconds: float | None = None,
        flush_interval_s: float = 0.5,
        chunk_size: int = 1 << 20,
        compression: str = "zstd",
        fsync: bool = False,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        profile: str = "",
        encoder_for_topic: Callable[[str], Encoder | None] | None = None,
        retry_interval_s: float = 1.0,
        on_encoded: Callable[[list[tuple[str, int, bytes, int]]], None] | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.on_encoded = on_encoded
        self.prefix = prefix
        self.file_name = file_name
        self.rotate_bytes = rotate_bytes
        self.rotate_seconds = rotate_seconds
        self.flush_interval_s = flush_interval_s
        self.chunk_size = chunk_size
        try:
            self._compression: MCAPCompression | None = {
                "zstd": MCAPCompression.Zstd,
                "lz4": MCAPCompression.Lz4,
                "none": None,
            }[compression]
        except KeyError:
            raise LogWriterError(f"unknown MCAP compression {compression!r}") from None
        self.fsync = fsync
        self.metadata: dict[str, dict[str, str]] = {k: dict(v) for k, v in (metadata or {}).items()}
        self.profile = profile
        self._context = foxglove.Context()
        """the SDK context of this writer's channels and its one MCAP sink at a time"""
        self.encoder_for_topic = encoder_for_topic
        self.stats = WriterStats()
        self.files: list[Path] = []
        self._channels: dict[str, _Channel] = {}
        self._file: _OpenFile | None = None
        self._last_flush = time.monotonic()
        self._seq = 0
        self._closed = False
        self.retry_interval_s = retry_interval_s
        self._retry_at = 0.0
        self.reports: collections.deque[str] = collections.deque(maxlen=100)
        """error texts each to be reported on their own (a file found removed), drained
        by :class:`BackgroundLogWriter`; the count-based ``last_error`` may hide them"""
        self._verified_at = 0
        """position in the current file up to which a flush found it still at its path;
        what follows is what an ``rm`` would take"""

    # -- channels ----------------------------------------------------------------------

    def add_channel(
        self, topic: str, encoder: Encoder, metadata: Mapping[str, str] | None = None
    ) -> None:
        """Declare a topic (idempotent for the same encoder); registered in every file."""
        existing = self._channels.get(topic)
        if existing is not None:
            if existing.encoder.schema_name != encoder.schema_name:
                raise LogWriterError(
                    f"topic {topic!r} already has schema {existing.encoder.schema_name!r}, "
                    f"not {encoder.schema_name!r}"
                )
            return
        schema = foxglove.Schema(
            name=encoder.schema_name, encoding=encoder.schema_encoding, data=encoder.schema_data
        )
        sdk = foxglove.Channel(
            topic,
            schema=schema,
            message_encoding=encoder.message_encoding,
            context=self._context,
            metadata=dict(metadata or {}),
        )
        self._channels[topic] = _Channel(topic, encoder, dict(metadata or {}), sdk, sdk.base.log)

    @property
    def context(self) -> Any:
        """The ``foxglove.Context`` of this writer's channels: another sink on it (the
        live view's server) gets every message the writer logs, the same bytes."""
        return self._context

    # -- files -------------------------------------------------------------------------

    @property
    def current_path(self) -> Path | None:
        return self._file.path if self._file is not None else None

    def open(self) -> Path:
        """Start a new file (called lazily by :meth:`write`)."""
        if self._closed:
            raise LogWriterError("writer is closed")
        make_log_dir(self.out_dir)
        start = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        while True:
            self._seq += 1
            name = self.file_name or f"{self.prefix}-{start}-{self._seq:03d}.mcap"
            path = self.out_dir / name
            try:
                stream = _TrackedFile(create_exclusive(path))  # never overwrites
                break
            except FileExistsError:
                if self.file_name is not None:
                    raise
                continue
        try:
            st = os.fstat(stream.fileno())
            options = MCAPWriteOptions(
                compression=self._compression,
                profile=self.profile,
                chunk_size=self.chunk_size,
                compression_threads=0,  # compress on this thread: no extra threads
            )
            try:
                sink = foxglove.open_mcap(
                    cast(IO[bytes], stream), context=self._context, writer_options=options
                )
            except RuntimeError as exc:  # the SDK's error for a failed write
                raise stream.error or OSError(str(exc)) from None
            try:
                for name, data in self.metadata.items():
                    sink.write_metadata(name, data)
            except RuntimeError as exc:
                with contextlib.suppress(RuntimeError):
                    sink.close()  # off the context, or every message would go to it
                raise stream.error or OSError(str(exc)) from None
            opened = _OpenFile(path, stream, sink, time.monotonic())
            opened.identity = (st.st_dev, st.st_ino)
        except OSError:
            # the disk is full (or gone) before the header is out: no torn file is left
            with contextlib.suppress(OSError):
                stream.close()
            with contextlib.suppress(OSError):
                path.unlink()
            raise
        self._file = opened
        self._verified_at = 0
        self.files.append(path)
        self.stats.files_opened += 1
        self._last_flush = time.monotonic()
        log.info("MCAP: writing %s", path)
        return path

    # -- writing -----------------------------------------------------------------------

    def write(self, topic: str, log_time_ns: int, message: Any) -> bool:
        """Encode and write one message; True if written. An encoding error or an I/O
        error is counted (and the file closed on I/O errors) instead of raised."""
        return self.write_many([(topic, log_time_ns, message)]) == 1

    def write_many(self, records: Iterable[Record]) -> int:
        """Write a batch (one tick's records): one rotation check for the batch, so the
        per-message cost is encoding and the SDK's ``log``. After an I/O error (disk
        full, directory gone) a new file is tried every ``retry_interval_s``; what
        arrives meanwhile is counted as lost, and so are the messages of the chunk the
        error broke. Returns the number of messages written."""
        records = records if isinstance(records, list) else list(records)
        stats = self.stats
        if self._file is None and time.monotonic() < self._retry_at:
            stats.messages_lost += len(records)
            return 0
        if self._file is None or self._rotation_due(self._file):
            try:
                self._rotate_or_open()
            except OSError as exc:
                self._io_failed(exc)
                stats.messages_lost += len(records)
                return 0
        opened = self._file
        if opened is None:  # pragma: no cover - the rotation found it removed, no new file
            stats.messages_lost += len(records)
            return 0
        channels = self._channels
        ids = opened.channel_ids
        stream = opened.stream
        done: list[tuple[str, int, bytes, int]] = []
        left = 0
        for k, (topic, log_time_ns, message) in enumerate(records):
            channel = channels.get(topic) or self._resolve(topic)
            if type(message) is bytes:
                data = message
            else:
                try:
                    data = channel.encoder.encode(message)
                except (ValueError, TypeError) as exc:
                    stats.encode_errors += 1
                    stats.last_error = f"cannot encode a message on {topic}: {exc}"
                    log.warning(stats.last_error)
                    continue
            if topic not in ids:
                ids[topic] = len(ids) + 1
            channel.log(data, log_time_ns)
            done.append((topic, log_time_ns, data, log_time_ns))
            if stream.error is not None:
                left = len(records) - k - 1
                break  # the rest would only be refused (and each refusal printed)
        opened.since_flush += len(done)
        stats.messages_written += len(done)
        if stream.error is not None:  # a chunk filled and could not be written
            stats.messages_lost += left
            self._chunk_failed(opened)
            return 0
        if self.on_encoded is not None and done:
            self.on_encoded(done)
        return len(done)

    def _chunk_failed(self, opened: _OpenFile) -> None:
        """An I/O error broke the chunk in progress: its messages are lost."""
        lost = opened.since_flush
        self.stats.messages_written -= lost
        self.stats.messages_lost += lost
        self._io_failed(opened.stream.error or OSError("MCAP write failed"))

    def _resolve(self, topic: str) -> _Channel:
        encoder = self.encoder_for_topic(topic) if self.encoder_for_topic else None
        if encoder is None:
            raise UnknownTopicError(topic)
        self.add_channel(topic, encoder)
        return self._channels[topic]

    def _rotate_or_open(self) -> None:
        if self._file is not None:
            if not self._verify_file():
                return  # removed: already replaced by a new file (or retrying)
            self._finish_current()
        self.open()

    def _rotation_due(self, opened: _OpenFile) -> bool:
        if self.file_name is not None:
            return False
        if self.rotate_bytes is not None and opened.stream.tell() >= self.rotate_bytes:
            return True
        return (
            self.rotate_seconds is not None
            and time.monotonic() - opened.opened_monotonic >= self.rotate_seconds
        )

    @staticmethod
    def _whereabouts(opened: _OpenFile) -> str | None:
        """None while ``opened.path`` still leads to the open file, else what happened
        to it (one of "removed", "replaced by another file", "unreachable (...)")."""
        try:
            st = os.stat(opened.path, follow_symlinks=False)
        except FileNotFoundError:
            return "removed"
        except OSError as exc:
            return f"unreachable ({exc.strerror or exc})"
        if (st.st_dev, st.st_ino) != opened.identity:
            return "replaced by another file"
        return None

    def _verify_file(self) -> bool:
        """True if the open file is still at its path (what was written since the last
        check is then safe from an ``rm``); else handle the loss (:meth:`_file_lost`)."""
        opened = self._file
        if opened is None:
            return False
        what = self._whereabouts(opened)
        if what is None:
            self._verified_at = opened.stream.tell()
            return True
        self._file_lost(opened, what)
        return False

    def _file_lost(self, opened: _OpenFile, what: str) -> None:
        """The open file is no longer at its path: report it, finish it where it is if it
        still has a name, start a new file at once and, if it was unlinked, write into
        the new file again what it held since the last check (:meth:`_read_back`)."""
        try:
            links = os.fstat(opened.stream.fileno()).st_nlink
        except (OSError, ValueError):
            links = 0
        topics = {channel_id: topic for topic, channel_id in opened.channel_ids.items()}
        self._drop_file()
        with contextlib.suppress(ValueError):
            self.files.remove(opened.path)
        self.stats.files_lost += 1
        self.stats.write_errors += 1
        self.stats.current_file_bytes = 0
        pending: list[tuple[str, int, bytes, int]] = []
        if links == 0:
            pending, problem = self._read_back(opened, self._verified_at, topics)
            fate = (
                f"unlinked: its last {len(pending)} messages go into a new file"
                if not problem
                else f"unlinked: what it got since its last flush is lost ({problem})"
            )
            with contextlib.suppress(RuntimeError):
                opened.sink.close()  # off the context (its summary goes nowhere)
            with contextlib.suppress(OSError, ValueError):
                opened.stream.close()
        else:
            fate = "it still has a name elsewhere and is finished there"
            try:
                self._finish(opened)
            except (OSError, ValueError) as exc:
                fate += f" (finishing it failed: {exc})"
        self.stats.last_error = (
            f"MCAP file {opened.path} was {what} while open ({fate}); "
            f"starting a new file in {self.out_dir}"
        )
        log.error(self.stats.last_error)
        self.reports.append(self.stats.last_error)
        try:
            self.open()
        except OSError as exc:
            self._io_failed(exc)
            self.stats.messages_lost += len(pending)
            return
        fresh = self._file
        if fresh is None:  # pragma: no cover - open() either sets it or raises
            return
        ids = fresh.channel_ids
        for topic, log_time_ns, data, _publish_ns in pending:
            if topic not in ids:
                ids[topic] = len(ids) + 1
            self._channels[topic].log(data, log_time_ns)
        fresh.since_flush += len(pending)
        if fresh.stream.error is not None:
            self.stats.messages_written += len(pending)  # taken back with the chunk
            self._chunk_failed(fresh)
            return
        self.stats.messages_rewritten += len(pending)

    @staticmethod
    def _read_back(
        opened: _OpenFile, start: int, topics: Mapping[int, str]
    ) -> tuple[list[tuple[str, int, bytes, int]], str]:
        """The messages an unlinked file got from position ``start`` (the last good check)
        on, as ``(topic, log_time, data, publish_time)``, read through its descriptor
        after closing the chunk in progress; and "" or what made that impossible."""
        from mcap.exceptions import McapError
        from mcap.records import Channel, Message
        from mcap.stream_reader import StreamReader

        try:
            _sink_call(opened, opened.sink.flush)
            end = opened.stream.end
            if end - start > _REWRITE_LIMIT_BYTES:
                return [], f"{end - start} bytes, more than the rewrite limit"
            fd = opened.stream.fileno()
            parts: list[bytes] = []
            at = start
            while at < end:
                part = os.pread(fd, end - at, at)
                if not part:
                    return [], f"it ends at byte {at}, not {end}"
                parts.append(part)
                at += len(part)
        except (OSError, ValueError) as exc:
            return [], f"cannot read it back: {exc}"
        out: list[tuple[str, int, bytes, int]] = []
        reader = StreamReader(io.BytesIO(b"".join(parts)), skip_magic=start > 0)
        try:
            for record in reader.records:
                if isinstance(record, Message) and record.channel_id in topics:
                    topic = topics[record.channel_id]
                    out.append((topic, record.log_time, record.data, record.publish_time))
                elif isinstance(record, Channel) and topics.get(record.id) != record.topic:
                    return [], (
                        f"its channel {record.id} is {record.topic!r}, where the writer "
                        f"counted {topics.get(record.id)!r}: nothing rewritten"
                    )
        except (McapError, EOFError, ValueError, struct.error) as exc:
            return out, f"read back {len(out)} messages, then: {exc}"
        return out, ""

    def flush(self) -> None:
        """Close the chunk in progress and push everything to the OS (and disk if fsync)."""
        self._last_flush = time.monotonic()
        if self._file is None:
            return
        opened = self._file
        try:
            _sink_call(opened, opened.sink.flush)
            if self.fsync:
                os.fsync(opened.stream.fileno())
            self.stats.current_file_bytes = opened.stream.end
        except OSError:
            self._chunk_failed(opened)
            return
        opened.since_flush = 0
        opened.flushed = True
        self.stats.flushes += 1
        self._verify_file()

    def maybe_flush(self) -> bool:
        """Flush if ``flush_interval_s`` has passed since the last flush."""
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()
            return True
        return False

    def seconds_since_flush(self) -> float:
        return time.monotonic() - self._last_flush

    def _drop_file(self) -> _OpenFile | None:
        """Forget the open file (the caller finishes or closes it); the channels are
        registered again in the next one."""
        opened, self._file = self._file, None
        return opened

    def _finish(self, opened: _OpenFile) -> None:
        """Summary section, indexes and footer, then close."""
        try:
            _sink_call(opened, opened.sink.close)
            opened.stream.flush()
            if self.fsync:
                os.fsync(opened.stream.fileno())
            self.stats.bytes_written += opened.stream.end
        finally:
            with contextlib.suppress(OSError, ValueError):
                opened.stream.close()

    def _finish_current(self) -> None:
        opened = self._drop_file()
        if opened is not None:
            self._finish(opened)
            self.stats.current_file_bytes = 0

    def _io_failed(self, exc: OSError) -> None:
        """Count the error and drop the broken file; the next write opens a new one."""
        self.stats.write_errors += 1
        self._retry_at = time.monotonic() + self.retry_interval_s
        self.stats.last_error = (
            f"MCAP write failed on {self.current_path or self.out_dir}: {exc}; "
            f"retrying in {self.retry_interval_s:g} s"
        )
        log.error(self.stats.last_error)
        opened = self._drop_file()
        if opened is not None:
            with contextlib.suppress(RuntimeError):
                opened.sink.close()  # detaches it from the context; fails when broken
            with contextlib.suppress(OSError):
                opened.stream.close()
            if not opened.flushed:
                # a retry that failed before its first flush (disk still full): at most a
                # torn header, no record that reads back; do not leave it for the reader
                with contextlib.suppress(OSError, ValueError):
                    opened.path.unlink()
                    self.files.remove(opened.path)

    def close(self) -> None:
        """Finish the current file (summary section, indexes, footer). Idempotent."""
        if self._closed:
            return
        if self._file is not None:
            self._verify_file()  # removed since the last flush: finish a new file instead
        try:
            self._finish_current()
        except OSError as exc:
            self._io_failed(exc)
        for channel in self._channels.values():
            channel.sdk.close()
        self._closed = True


def _sink_call(opened: _OpenFile, call: Callable[[], None]) -> None:
    """Run an SDK writer call (flush, close); its failure as the OSError behind it."""
    try:
        call()
    except RuntimeError as exc:  # the SDK's FoxgloveError
        raise opened.stream.error or OSError(f"MCAP writer: {exc}") from None


@dataclass
class QueueStats:
    batches_submitted: int = 0
    batches_dropped: int = 0
    messages_dropped: int = 0
    max_depth: int = 0
    batches_written: int = 0
    write_ns: int = 0
    """thread time spent encoding and writing batches (and flushing), ns"""


class BackgroundLogWriter:
    """Runs a :class:`McapLogWriter` on its own thread behind a bounded queue.

    :meth:`submit` never blocks: when the queue is full the batch is dropped, counted in
    :attr:`queue_stats` and logged (once per burst), so an MCAP flush or a slow disk can
    never delay a tick. The thread wakes every ``interval_s`` (sooner when the queue is
    half full or a flush is due) and writes every batch queued by then: a burst of a few
    ticks costs less CPU than a wake-up per tick (fewer thread switches, warm caches). It
    flushes at least every ``writer.flush_interval_s``.

    on_error: called on the writer thread with a message when a write fails (the daemon
        forwards it to ``/diagnostics``).
    """

    _STOP = object()

    def __init__(
        self,
        writer: McapLogWriter,
        *,
        max_batches: int = 1000,
        on_error: Callable[[str], None] | None = None,
        name: str = "posd-mcap",
        interval_s: float = 0.05,
    ) -> None:
        self.writer = writer
        self.interval_s = interval_s
        self.queue_stats = QueueStats()
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=max_batches)
        self._wake = threading.Event()
        self._on_error = on_error
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._dropping = False
        self._failure: BaseException | None = None
        self._last_error_count = 0
        self._outage_from = 0
        """write_errors when logging last worked (a resume is reported once)"""

    def start(self) -> None:
        self._thread.start()

    @property
    def depth(self) -> int:
        return self._queue.qsize()

    def submit(self, batch: list[Record], *, block: bool = False) -> bool:
        """Queue a batch of records for writing; False (and counted) if the queue is full.
        ``block``: wait for room instead (offline runs, where no deadline is at stake)."""
        try:
            if block and self._queue.full():
                self._wake.set()
                self._queue.put(batch)
            else:
                self._queue.put_nowait(batch)
        except queue.Full:
            self.queue_stats.batches_dropped += 1
            self.queue_stats.messages_dropped += len(batch)
            if not self._dropping:
                self._dropping = True
                log.warning(
                    "MCAP queue full (%d batches): dropping records until it drains",
                    self._queue.maxsize,
                )
            return False
        self.queue_stats.batches_submitted += 1
        depth = self._queue.qsize()
        if depth > self.queue_stats.max_depth:
            self.queue_stats.max_depth = depth
        if depth >= self._queue.maxsize // 2:
            self._wake.set()
        if self._dropping and depth < self._queue.maxsize // 2:
            self._dropping = False
            log.warning(
                "MCAP queue drained; %d messages dropped so far",
                self.queue_stats.messages_dropped,
            )
        return True

    def _run(self) -> None:
        writer = self.writer
        try:
            stop = False
            while not stop:
                due = writer.flush_interval_s - writer.seconds_since_flush()
                self._wake.wait(max(0.0, min(self.interval_s, due)))
                self._wake.clear()
                started = time.thread_time_ns()
                written = 0
                while True:
                    try:
                        batch = self._queue.get_nowait()
                    except queue.Empty:
                        break
                    if batch is self._STOP:
                        stop = True  # and write whatever was queued with it
                    else:
                        writer.write_many(batch)
                        written += 1
                writer.maybe_flush()
                if written:
                    self.queue_stats.write_ns += time.thread_time_ns() - started
                    self.queue_stats.batches_written += written
                self._report_errors()
            writer.close()
            self._report_errors()
        except BaseException as exc:  # pragma: no cover - reported by stop()
            self._failure = exc
            log.exception("MCAP writer thread failed")

    def _report_errors(self) -> None:
        stats = self.writer.stats
        reports = self.writer.reports
        reported = ""
        while reports:
            reported = reports.popleft()
            if self._on_error is not None:
                self._on_error(reported)
        count = stats.write_errors + stats.encode_errors
        if count != self._last_error_count:
            self._last_error_count = count
            if self._on_error is not None and stats.last_error != reported:
                self._on_error(stats.last_error)
        if stats.write_errors != self._outage_from:
            opened = self.writer._file
            if opened is not None and opened.flushed:
                # logging resumed after I/O errors: say so in the new file (the reports
                # made during the outage were lost with it)
                text = (
                    f"MCAP logging resumed in {opened.path.name} after "
                    f"{stats.write_errors - self._outage_from} write error(s); "
                    f"{stats.messages_lost} messages lost so far (last error: "
                    f"{stats.last_error})"
                )
                self._outage_from = stats.write_errors
                log.warning(text)
                if self._on_error is not None:
                    self._on_error(text)

    def stop(self, timeout: float | None = 30.0) -> None:
        """Write everything queued, finish the file cleanly and join the thread."""
        if self._thread.is_alive():
            while True:
                self._wake.set()
                try:
                    self._queue.put(self._STOP, timeout=0.1)
                    self._wake.set()
                    break
                except queue.Full:
                    if not self._thread.is_alive():
                        break
            self._thread.join(timeout)
        else:
            self.writer.close()
        if self._failure is not None:
            raise LogWriterError(f"MCAP writer thread failed: {self._failure}") from (self._failure)
