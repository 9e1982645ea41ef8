"""Hostile files (issue 14 item 5): every audit command on crafted MCAP files, through the
real command line (``services.cli.main``), each command in a forked child of a driver
process with a timeout, its peak RSS read with ``getrusage(RUSAGE_CHILDREN)``.

Every crafted file is generated here (small) from a real log the daemon writes in
offline mode, rebuilt record by record (:func:`build`) into ten zstd chunks with message
indexes. Expected: exit status 2 and one line on stderr naming the file and the byte
offset (or, for a file only cut short and for a foreign log that can be inspected, a
normal run); never a traceback, never an "unexpected" error, no hang, peak RSS <= 300 MB.
Plus a hypothesis fuzz test over byte mutations of the real log."""

from __future__ import annotations

import io
import json
import os
import random
import re
import resource
import signal
import struct
import subprocess
import sys
import time
import zlib
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Any

import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.daemon_helpers import POSD, ROOT, posd_env
from tests.mcap_helpers import read_tolerant

MAGIC = b"\x89MCAP0\r\n"
PEAK_RSS_MB = 300
TIMEOUT_S = 60.0
"""per command (a hang is a failure; the worst case here takes ~2 s)"""
COMMANDS = ("inspect", "export", "plot", "replay")
UNEXPECTED = re.compile(r"\bunexpected [A-Z]\w*:")
"""the audit commands' last resort for an exception no check foresaw (a bug)"""
NO_OFFSET = ("not a posd log", "no /estimate/state", "only JSON topics", "no samples")
"""errors about what a readable log holds, not about a place in the file"""


# -- building MCAP files record by record (the format's spec, for crafted files) ----------


def _s(x: str | bytes) -> bytes:
    b = x.encode() if isinstance(x, str) else x
    return struct.pack("<I", len(b)) + b


def _map(d: dict[str, str]) -> bytes:
    entries = b"".join(_s(k) + _s(v) for k, v in d.items())
    return struct.pack("<I", len(entries)) + entries


def rec(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def header(library: str = "posd") -> bytes:
    return rec(0x01, _s("") + _s(library))


def schema(sid: int, name: str, encoding: str, data: bytes) -> bytes:
    return rec(0x03, struct.pack("<H", sid) + _s(name) + _s(encoding) + _s(data))


def channel(cid: int, sid: int, topic: str, encoding: str = "json") -> bytes:
    return rec(0x04, struct.pack("<HH", cid, sid) + _s(topic) + _s(encoding) + _map({}))


def message(cid: int, t: int, data: bytes) -> bytes:
    return rec(0x05, struct.pack("<HIQQ", cid, 0, t, t) + data)


def metadata(name: str, d: dict[str, str]) -> bytes:
    return rec(0x0C, _s(name) + _map(d))


def chunk(
    records: bytes,
    *,
    compressed: bytes | None = None,
    declared: int | None = None,
    crc: int | None = None,
    compression: str = "zstd",
) -> bytes:
    data = zstandard.compress(records) if compressed is None else compressed
    size = len(records) if declared is None else declared
    head = struct.pack("<QQQI", 0, 0, size, zlib.crc32(records) if crc is None else crc)
    return rec(0x06, head + _s(compression) + struct.pack("<Q", len(data)) + data)


def message_index(cid: int, entries: list[tuple[int, int]]) -> bytes:
    body = b"".join(struct.pack("<QQ", t, off) for t, off in entries)
    return rec(0x07, struct.pack("<HI", cid, len(body)) + body)


def build(*parts: bytes, library: str = "posd", closed: bool = True) -> bytes:
    tail = rec(0x0F, struct.pack("<I", 0)) + rec(0x02, struct.pack("<QQI", 0, 0, 0)) + MAGIC
    return MAGIC + header(library) + b"".join(parts) + (tail if closed else b"")


class Posd:
    """The real log's schemas, channels, metadata and messages, to rebuild variants of."""

    def __init__(self, path: Path) -> None:
        back = read_tolerant(path)
        assert back.complete
        self.head = b"".join(
            schema(s.id, s.name, s.encoding, s.data) for s in back.schemas.values()
        ) + b"".join(
            channel(c.id, c.schema_id, c.topic, c.message_encoding) for c in back.channels.values()
        )
        self.head += b"".join(metadata(k, v) for k, v in back.metadata.items())
        self.ids = {c.topic: c.id for c in back.channels.values()}
        self.messages = [
            (back.channels[m.channel_id].id, m.log_time, m.data) for _t, m in back.messages
        ]

    def chunks(self, n: int = 10, payload: Any = None) -> list[tuple[bytes, list[bytes]]]:
        """``n`` chunks of the messages: (records, their message index records), with
        ``payload(cid, data)`` replacing each payload when given."""
        out = []
        per = -(-len(self.messages) // n)
        for k in range(n):
            records, index = b"", {}
            for cid, t, data in self.messages[k * per : (k + 1) * per]:
                index.setdefault(cid, []).append((t, len(records)))
                records += message(cid, t, data if payload is None else payload(cid, data))
            out.append((records, [message_index(c, e) for c, e in index.items()]))
        return out

    def file(self, chunks: list[tuple[bytes, list[bytes]]] | None = None, **kw: Any) -> bytes:
        parts = [chunk(r) + b"".join(ix) for r, ix in chunks or self.chunks()]
        return build(self.head, *parts, **kw)

    def offsets(self, data: bytes) -> list[int]:
        """Byte offsets of the chunk records of a file :meth:`file` built."""
        out, pos = [], len(MAGIC)
        while pos + 9 <= len(data):
            opcode, length = struct.unpack_from("<BQ", data, pos)
            if opcode == 0x06:
                out.append(pos)
            pos += 9 + length
        return out


def _bomb(total: int) -> bytes:
    """zstd data of ``total`` zero bytes (64 KiB for 2 GiB), compressed in pieces."""
    cobj = zstandard.ZstdCompressor(level=3).compressobj()
    zeros = bytes(1 << 22)
    parts = [cobj.compress(zeros) for _ in range(total // len(zeros))]
    return b"".join(parts) + cobj.flush()


@pytest.fixture(scope="module")
def real_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from services.config import load_config
    from services.daemon import Daemon
    from services.sd_notify import Notifier

    out = tmp_path_factory.mktemp("hostile-real")
    cfg = load_config(
        None, environ={}, cli={"daq.offline": True, "daq.duration_s": 2.0, "mcap.out_dir": str(out)}
    )
    assert Daemon(cfg, notifier=Notifier(None)).run().ticks == 200
    (path,) = out.glob("*.mcap")
    return path


@pytest.fixture(scope="module")
def crafted(real_log: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """name -> (path, {command: expected needle (exit 2) or None (a normal run)})."""
    base_dir = tmp_path_factory.mktemp("hostile")
    posd = Posd(real_log)
    good = posd.file()
    offs = posd.offsets(good)
    assert len(offs) == 10
    rng = random.Random(14)
    cases: dict[str, tuple[bytes, Any]] = {}

    def case(name: str, data: bytes, expect: Any) -> None:
        cases[name] = (
            data,
            expect if isinstance(expect, dict) else dict.fromkeys(COMMANDS, expect),
        )

    case("header_length_2_63", MAGIC + struct.pack("<BQ", 1, 1 << 63) + bytes(40) + MAGIC, "byte 8")
    case("random_magic", rng.randbytes(8) + good[8:], "byte 0")
    case("empty", b"", "byte 0")
    case("cut_in_the_magic", MAGIC[:5], "byte 0")
    case("cut_in_the_header", good[:14], "byte 8")
    case("header_not_first", MAGIC + posd.head + good[8:], "byte 8")
    at = len(MAGIC) + len(header()) + len(posd.head)
    case(
        "record_length_2_62",
        build(posd.head, struct.pack("<BQ", 6, 1 << 62), bytes(64)),
        f"byte {at}",
    )
    case(
        "records_length_2_63",
        build(
            posd.head,
            rec(
                6,
                struct.pack("<QQQI", 0, 0, 10, 0)
                + _s("zstd")
                + struct.pack("<Q", 1 << 63)
                + bytes(32),
            ),
        ),
        f"byte {at}",
    )
    chunks = posd.chunks()
    records, index = chunks[3]
    zdata = bytearray(zstandard.compress(records))
    zdata[len(zdata) // 2 : len(zdata) // 2 + 16] = rng.randbytes(16)
    parts = [chunk(r) + b"".join(ix) for r, ix in chunks]
    parts[3] = chunk(records, compressed=bytes(zdata)) + b"".join(index)
    case("corrupted_zstd", build(posd.head, *parts), f"byte {offs[3]}: chunk skipped")
    bomb = _bomb(2 << 30)
    assert len(bomb) < 100_000
    parts = [chunk(r) + b"".join(ix) for r, ix in chunks]
    for name, declared, why in (
        ("zip_bomb_declaring_1_kib", 1024, "inflates to more bytes"),
        ("zip_bomb_declaring_2_gib", 2 << 30, f"declares {2 << 30} bytes"),
    ):
        bombed = chunk(bytes(16), compressed=bomb, declared=declared, crc=0)
        case(
            name,
            build(posd.head, *parts[:5], bombed, *parts[5:]),
            f"byte {offs[5]}: chunk skipped: {why}",
        )
    flipped = bytearray(good)
    flipped[offs[5] + 200] ^= 0x10
    case("one_flipped_bit_in_one_of_ten_chunks", bytes(flipped), f"byte {offs[5]}: chunk skipped")
    case(
        "unknown_compression",
        build(
            posd.head,
            *parts[:2],
            chunk(chunks[2][0], compressed=chunks[2][0], compression="brotli"),
            *parts[3:],
        ),
        "unknown compression",
    )
    case(
        "non_json_payloads",
        posd.file(posd.chunks(payload=lambda cid, data: b"\x00\x01not json" + data[:5])),
        "not JSON",
    )
    case(
        "posd_topics_with_other_fields",  # the CSV export takes any JSON object
        posd.file(posd.chunks(payload=lambda cid, data: b'{"something": "else", "n": [1, 2]}')),
        {**dict.fromkeys(COMMANDS, "no field"), "export": None},
    )
    case(
        "garbage_between_chunks",
        good[: offs[6]] + rng.randbytes(3000) + good[offs[6] :],
        f"byte {offs[6]}",
    )
    case("closing_magic_wrong", good[:-8] + rng.randbytes(8), "closing magic")
    cut = dict.fromkeys(COMMANDS, None)
    case("cut_short_by_a_crash", good[: int(len(good) * 0.6)], cut)
    # foxglove-sdk writes a chunk's record length as u64 max until the chunk ends: a kill
    # while it writes one leaves that placeholder before the chunk's first bytes
    placeholder = good[: offs[6]] + struct.pack("<BQ", 0x06, (1 << 64) - 1)
    case("killed_while_a_chunk_was_written", placeholder + good[offs[6] + 9 : offs[6] + 2009], cut)
    case(
        "cut_inside_the_first_chunk",
        good[: offs[0] + 100],
        {**cut, "plot": "no /estimate/state", "replay": "no samples"},
    )
    foreign = build(
        schema(1, "sensor_msgs/msg/Imu", "ros2msg", b"float64 x"),
        schema(2, "pb.Thing", "protobuf", b"\x0a\x03abc"),
        channel(1, 1, "/imu", "cdr"),
        channel(2, 2, "/thing", "protobuf"),
        channel(3, 0, "/daq/timing", "cdr"),  # a posd topic name, not posd's messages
        chunk(
            b"".join(message(c, 1000 + k, rng.randbytes(40)) for k in range(30) for c in (1, 2, 3))
        ),
        metadata("robot", {"name": "other"}),
        library="someone else's writer",
    )
    case(
        "foreign_mcap",
        foreign,
        {
            "inspect": None,
            "export": "only JSON topics",
            "plot": "no /estimate/state",
            "replay": "not a posd log",
        },
    )
    out = {}
    for name, (data, expect) in cases.items():
        path = base_dir / f"{name}.mcap"
        path.write_bytes(data)
        assert len(data) < 1_000_000, name  # small
        out[name] = (path, expect)
    out["_dir"] = base_dir
    return out


# -- the driver: each command in a forked child, timed, its RSS measured ----------------------


def drive(spec: str) -> None:  # pragma: no cover - runs in the driver subprocess
    """Run each ``argv`` of ``spec`` (JSON list) through ``services.cli.main`` in a
    forked child; print one JSON object: per command the exit status, stdout (head),
    stderr, seconds, and the peak RSS (MB) of every child so far."""
    import matplotlib

    matplotlib.use("Agg")
    import importlib

    import matplotlib.pyplot  # loaded once, before the children fork

    for module in ("daemon", "audit.inspect", "audit.export", "audit.plot", "audit.replay"):
        importlib.import_module(f"services.{module}")  # before the children fork
    from services.cli import main

    results = []
    for argv in json.loads(spec):
        r, w = os.pipe()
        started = time.monotonic()
        pid = os.fork()
        if pid == 0:
            os.close(r)
            out, err = io.StringIO(), io.StringIO()
            with redirect_stdout(out), redirect_stderr(err):
                try:
                    code = main(argv)
                except SystemExit as exc:
                    code = exc.code if isinstance(exc.code, int) else 2
                except BaseException:
                    import traceback

                    traceback.print_exc()
                    code = -1
            doc = {"code": code, "stdout": out.getvalue()[:4000], "stderr": err.getvalue()[:8000]}
            os.write(w, json.dumps(doc).encode())
            os._exit(0)
        os.close(w)
        chunks = []
        status = None
        os.set_blocking(r, False)
        while status is None:
            try:
                piece = os.read(r, 1 << 16)
                if piece:
                    chunks.append(piece)
            except BlockingIOError:
                pass
            done, st_ = os.waitpid(pid, os.WNOHANG)
            if done:
                status = st_
            elif time.monotonic() - started > TIMEOUT_S:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                status = "timeout"
            else:
                time.sleep(0.01)
        os.set_blocking(r, True)
        while piece := os.read(r, 1 << 16):
            chunks.append(piece)
        os.close(r)
        doc = json.loads(b"".join(chunks)) if status != "timeout" and chunks else {"code": status}
        doc["seconds"] = time.monotonic() - started
        doc["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        results.append(doc)
    print(json.dumps(results))


def _argv(command: str, path: Path, out: Path) -> list[str]:
    if command == "export":
        return ["export", str(path), "--format", "csv", "--out", str(out / "csv")]
    if command == "plot":
        return ["plot", str(path), "--out", str(out / "plot.png")]
    return [command, str(path)]


def _run_driver(argvs: list[list[str]]) -> list[dict[str, Any]]:
    code = "import sys; from tests.test_hostile_files import drive; drive(sys.argv[1])"
    proc = subprocess.run(
        [sys.executable, "-c", code, json.dumps(argvs)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=posd_env(),
        timeout=TIMEOUT_S * len(argvs) + 60,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


@pytest.fixture(scope="module")
def results(crafted: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """(case, command) -> the driver's result, every case and command in one driver."""
    out = tmp_path_factory.mktemp("hostile-out")
    keys = [(name, command) for name in CASES for command in COMMANDS]
    runs = _run_driver([_argv(command, crafted[name][0], out) for name, command in keys])
    before = 0.0
    for res in runs:  # RUSAGE_CHILDREN's peak is the largest so far: who raised it
        res["raised_peak"] = res["peak_rss_mb"] > before
        before = max(before, res["peak_rss_mb"])
    return dict(zip(keys, runs, strict=True))


CASES = (
    "header_length_2_63",
    "random_magic",
    "empty",
    "cut_in_the_magic",
    "cut_in_the_header",
    "header_not_first",
    "record_length_2_62",
    "records_length_2_63",
    "corrupted_zstd",
    "zip_bomb_declaring_1_kib",
    "zip_bomb_declaring_2_gib",
    "one_flipped_bit_in_one_of_ten_chunks",
    "unknown_compression",
    "non_json_payloads",
    "posd_topics_with_other_fields",
    "garbage_between_chunks",
    "closing_magic_wrong",
    "cut_short_by_a_crash",
    "cut_inside_the_first_chunk",
    "foreign_mcap",
)


@pytest.mark.timeout(900)
@pytest.mark.parametrize("name", CASES)
def test_every_command_on_a_crafted_file(
    name: str, crafted: dict[str, Any], results: dict[str, Any]
) -> None:
    path, expect = crafted[name]
    problems = []
    for command in COMMANDS:
        res = results[name, command]
        err = res.get("stderr", "")
        lines = err.strip().splitlines()
        needle = expect[command]
        what = f"{command}: {res.get('code')} {err.strip()!r}"
        if res["code"] == "timeout" or "Traceback" in err or UNEXPECTED.search(err):
            problems.append(what)
        elif res["raised_peak"] and res["peak_rss_mb"] > PEAK_RSS_MB:
            problems.append(f"{command}: peak RSS {res['peak_rss_mb']:.0f} MB")
        elif needle is None:
            if res["code"] not in (0, 1):
                problems.append(what)
        elif not (
            res["code"] == 2
            and len(lines) == 1
            and lines[0].startswith(f"posd {command}: error: {path}")
            and needle in lines[0]
            and ("byte " in lines[0] or needle in NO_OFFSET)
        ):
            problems.append(what + f" (expected exit 2, one line with {needle!r})")
    assert not problems, "\n".join(problems)


def test_no_command_went_above_the_memory_and_time_bounds(results: dict[str, Any]) -> None:
    peak = max(res["peak_rss_mb"] for res in results.values())
    slowest = max(res["seconds"] for res in results.values())
    assert peak <= PEAK_RSS_MB and slowest < TIMEOUT_S, (peak, slowest)


def test_a_skipped_chunk_is_reported_and_the_rest_read(
    crafted: dict[str, Any], real_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.cli import main

    total = len(Posd(real_log).messages)
    for name in ("corrupted_zstd", "one_flipped_bit_in_one_of_ten_chunks"):
        path, _ = crafted[name]
        capsys.readouterr()
        assert main(["inspect", str(path), "--json"]) == 2
        out, err = capsys.readouterr()
        rep = json.loads(out)
        assert len(rep["damage"]) == 1, rep["damage"]
        assert f"({rep['messages_lost']} messages lost)" in err
        assert rep["closed"] is True  # the chunks after it were read, up to the footer
        assert rep["messages"] + rep["messages_lost"] == total
        assert total / 11 < rep["messages_lost"] < total / 9  # one chunk of ten


def test_the_console_script_on_a_hostile_file(crafted: dict[str, Any]) -> None:
    path, _ = crafted["header_length_2_63"]
    proc = subprocess.run(
        [*POSD, "inspect", str(path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=posd_env(),
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == (
        f"posd inspect: error: {path}: byte 8: no readable MCAP header: HEADER record of "
        f"{1 << 63} bytes runs past the end of the file"
    )


def test_a_foreign_mcap_is_inspected_generically(
    crafted: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    from services.cli import main

    path, _ = crafted["foreign_mcap"]
    assert main(["inspect", str(path), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    topics = {t["topic"]: t for t in rep["topics"]}
    assert {
        k: (v["count"], v["schema"], v["schema_encoding"], v["message_encoding"])
        for k, v in topics.items()
    } == {
        "/imu": (30, "sensor_msgs/msg/Imu", "ros2msg", "cdr"),
        "/thing": (30, "pb.Thing", "protobuf", "protobuf"),
        "/daq/timing": (30, "", "", "cdr"),
    }
    assert rep["library"] == "someone else's writer" and rep["damage"] == []
    assert main(["inspect", str(path)]) == 0
    text = capsys.readouterr().out
    assert (
        "not a posd log, inspected generically" in text and "pb.Thing (protobuf, protobuf)" in text
    )


# -- fuzzing mutated real logs -------------------------------------------------------------


@st.composite
def mutations(draw: Any, size: int) -> list[tuple[str, int, int]]:
    """1-4 edits: a kind, a position anywhere in the file (uniform: hypothesis' own
    integers crowd towards 0, the magic) and a value."""
    kinds = st.sampled_from(["flip", "byte", "u64", "cut", "insert", "delete"])
    edits = draw(st.lists(st.tuples(kinds, st.integers(0, 255)), min_size=1, max_size=4))
    rng = random.Random(draw(st.integers(0, 2**32)))
    return [(kind, rng.randrange(size), value) for kind, value in edits]


def _mutated(data: bytes, edits: list[tuple[str, int, int]]) -> bytes:
    b = bytearray(data)
    for kind, pos, value in edits:
        pos %= max(len(b), 1)
        if kind == "flip":
            b[pos] ^= 1 << (value % 8)
        elif kind == "byte":
            b[pos] = value
        elif kind == "u64":
            b[pos : pos + 8] = struct.pack("<Q", (1 << 63) + value)
        elif kind == "cut":
            del b[pos:]
        elif kind == "insert":
            b[pos:pos] = random.Random(value).randbytes(value + 1)
        else:
            del b[pos : pos + value + 1]
    return bytes(b)


@pytest.mark.timeout(300)
def test_fuzz_mutated_real_logs(real_log: Path, tmp_path: Path) -> None:
    from services.cli import main

    data = real_log.read_bytes()
    target = tmp_path / "mutated.mcap"

    @settings(
        max_examples=25, deadline=None, suppress_health_check=list(HealthCheck), database=None
    )
    @given(mutations(len(data)))
    def check(edits: list[tuple[str, int, int]]) -> None:
        target.write_bytes(_mutated(data, edits))
        for command in ("inspect", "export", "replay"):
            out, err = io.StringIO(), io.StringIO()
            started = time.monotonic()
            with redirect_stdout(out), redirect_stderr(err):
                code = main(_argv(command, target, tmp_path))
            took = time.monotonic() - started
            text = err.getvalue()
            assert took < 20, (command, edits, took)
            assert "Traceback" not in text and not UNEXPECTED.search(text), (command, edits, text)
            assert code in (0, 1, 2), (command, edits, code)
            if code == 2:
                lines = text.strip().splitlines()
                assert len(lines) == 1 and str(target) in lines[0], (command, edits, text)

    check()
