"""The live view (services/live.py): a Foxglove WebSocket server in ``posd run``.

A real ``websockets`` client speaks the Foxglove protocol to a running daemon (a
subprocess on a free port): it is advertised the MCAP file's channels with the same
schemas, receives ``/estimate/pose`` soon after subscribing, with the very bytes the MCAP
file holds; a client that subscribes to everything and stops reading changes nothing in
the run (every tick, the same estimates as a run without a client) and is reported as
lagging. ``posd replay --live`` serves a recorded log the same way, paced at
``--speed``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import struct
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from daq import messages as m
from services.config import LiveConfig, load_config
from tests.daemon_helpers import POSD, ROOT, only_mcap, posd_env, run_posd
from tests.mcap_helpers import read_tolerant

websockets = pytest.importorskip("websockets")

SUBPROTOCOL = "foxglove.sdk.v1"  # the SDK's; Lichtblick asks for it (its PR #819)
MESSAGE_DATA = 0x01  # the protocol's binary opcode of a data message


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _config(tmp_path: Path, port: int, extra: str = "") -> Path:
    path = tmp_path / "live.toml"
    text = (ROOT / "configs" / "virtual.toml").read_text()
    path.write_text(f"{text}\n[live]\nport = {port}\n{extra}")
    return path


def _start(
    tmp_path: Path, name: str, *args: str, port: int | None, extra: str = ""
) -> subprocess.Popen[str]:
    out = tmp_path / name
    config = (
        _config(tmp_path, port, extra) if port is not None else ROOT / "configs" / "virtual.toml"
    )
    cmd = [*POSD, "run", "--config", str(config), "--out", str(out), "--json"]
    cmd += [str(tmp_path / f"{name}.json"), *args]
    env = posd_env(POSD_LIVE__ENABLED="false" if port is None else "true")
    with (tmp_path / f"{name}.stderr").open("w") as stderr:
        return subprocess.Popen(
            cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=stderr, text=True
        )


def _summary(tmp_path: Path, name: str) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((tmp_path / f"{name}.json").read_text())
    return data


async def _connect(port: int, rcvbuf: int | None = None) -> Any:
    """A client connection once the daemon listens (it starts within a few seconds)."""
    deadline = time.monotonic() + 20.0
    while True:
        sock = socket.socket()
        if rcvbuf is not None:  # a small window: the stall shows at the server at once
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        try:
            sock.connect(("127.0.0.1", port))
            return await websockets.connect(
                f"ws://127.0.0.1:{port}", sock=sock, subprotocols=[SUBPROTOCOL]
            )
        except OSError:
            sock.close()
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)


async def _advertised(ws: Any, want: set[str]) -> dict[str, dict[str, Any]]:
    """serverInfo, then advertise messages until ``want`` are all advertised."""
    info = json.loads(await asyncio.wait_for(ws.recv(), 10))
    assert info["op"] == "serverInfo"
    channels: dict[str, dict[str, Any]] = {}
    while not want <= set(channels):
        msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if msg["op"] == "advertise":
            channels.update({c["topic"]: c for c in msg["channels"]})
    return channels


def _data(frame: bytes) -> tuple[int, int, bytes]:
    """(subscription id, log time ns, payload) of a binary message-data frame."""
    assert frame[0] == MESSAGE_DATA
    sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
    return sub_id, log_time, frame[13:]


STATIC_TOPICS = {
    "/estimate/pose",
    "/tf",
    "/estimate/state",
    "/truth/pose",
    "/diagnostics",
    "/daq/timing",
    "/baseline/odometry/pose",
    "/baseline/gyrodometry/pose",
    "/sensor/yaw_rate",
    "/sensor/left_wheel",
}


def test_subscriber_gets_the_mcap_channels_and_bytes(tmp_path: Path) -> None:
    port = _free_port()
    proc = _start(tmp_path, "run", "--duration", "6", port=port)
    received: list[tuple[int, bytes]] = []

    async def client() -> tuple[dict[str, dict[str, Any]], float]:
        ws = await _connect(port)
        assert ws.subprotocol == SUBPROTOCOL
        try:
            channels = await _advertised(ws, STATIC_TOPICS)
            pose = channels["/estimate/pose"]
            await ws.send(
                json.dumps(
                    {"op": "subscribe", "subscriptions": [{"id": 5, "channelId": pose["id"]}]}
                )
            )
            subscribed = time.monotonic()
            latency = None
            while len(received) < 100:
                frame = await asyncio.wait_for(ws.recv(), 5)
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":  # a topic that appeared (/fusion/status/*)
                        channels.update({c["topic"]: c for c in msg["channels"]})
                    continue
                if frame[0] != MESSAGE_DATA:
                    continue  # the server's time (0x02)
                sub_id, log_time, payload = _data(frame)
                assert sub_id == 5
                if latency is None:
                    latency = time.monotonic() - subscribed
                received.append((log_time, payload))
            assert latency is not None
            with contextlib.suppress(websockets.ConnectionClosed):
                while True:  # to the end of the run: the topics that appear later
                    frame = await asyncio.wait_for(ws.recv(), 20)
                    if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
                        channels.update({c["topic"]: c for c in json.loads(frame)["channels"]})
            return channels, latency
        finally:
            await ws.close()

    try:
        channels, latency = asyncio.run(client())
    finally:
        assert proc.wait(60) == 0, (tmp_path / "run.stderr").read_text()
    assert latency < 0.5, latency  # at 100 Hz: the next tick's pose, not a buffer's worth

    pose = json.loads(received[-1][1])
    assert pose["frame_id"] == "odom"
    assert set(pose["pose"]) == {"position", "orientation"}
    stamps = [t for t, _ in received]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)

    back = read_tolerant(only_mcap(tmp_path / "run"))
    # every MCAP channel is served, with the MCAP channel's schema
    assert back.topics() <= set(channels)
    assert any(t.startswith("/fusion/status/") for t in channels)
    for topic in back.topics():
        schema = back.schema_of(topic)
        served = channels[topic]
        assert served["encoding"] == next(
            c.message_encoding for c in back.channels.values() if c.topic == topic
        )
        assert served["schemaName"] == schema.name
        assert served["schemaEncoding"] == schema.encoding
        assert served["schema"] == schema.data.decode()
    # the same encoding: what the client got is byte for byte the MCAP file's message
    recorded = {msg.log_time: msg.data for msg in back.by_topic("/estimate/pose")}
    for log_time, payload in received:
        assert recorded[log_time] == payload

    summary = _summary(tmp_path, "run")
    assert summary["live_url"] == f"ws://127.0.0.1:{port}"
    assert summary["live_clients"] == 1
    diagnostics = [d["message"] for d in back.decoded("/diagnostics")]
    assert any("Foxglove WebSocket server on ws://127.0.0.1" in d for d in diagnostics)


def test_stalled_client_costs_no_tick(tmp_path: Path) -> None:
    """An offline run (ticks as fast as the pipeline goes: a blocked publisher would hold
    the run up) with a client that subscribes to every channel and stops reading: the
    same ticks and bit-identical estimates as the same run without a client, the MCAP
    file complete, and the lagging client reported."""
    seconds = "40"  # ~3 s of offline ticks: the stall fills the buffers in well under 1 s
    base = _start(tmp_path, "base", "--offline", "--duration", seconds, port=None)
    port = _free_port()
    proc = _start(
        tmp_path,
        "stalled",
        *("--offline", "--duration", seconds),
        port=port,
        extra="backlog_messages = 16\n",
    )

    async def stalled_client() -> None:
        ws = await _connect(port, rcvbuf=4096)
        channels = await _advertised(ws, STATIC_TOPICS)
        subs = [{"id": k, "channelId": c["id"]} for k, c in enumerate(channels.values())]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        ws.transport.pause_reading()  # and never read again
        while proc.poll() is None:
            await asyncio.sleep(0.05)
        ws.transport.abort()

    try:
        asyncio.run(stalled_client())
    finally:
        assert proc.wait(120) == 0, (tmp_path / "stalled.stderr").read_text()
        assert base.wait(120) == 0, (tmp_path / "base.stderr").read_text()
    stalled, alone = _summary(tmp_path, "stalled"), _summary(tmp_path, "base")
    assert stalled["ticks"] == alone["ticks"] == 4000
    assert stalled["missed"] == alone["missed"] == 0
    assert stalled["messages_dropped"] == alone["messages_dropped"] == 0
    assert stalled["live_clients"] == 1
    assert stalled["live_lag_reports"] >= 1  # the stalled client lost messages, reported
    a = read_tolerant(only_mcap(tmp_path / "stalled"))
    b = read_tolerant(only_mcap(tmp_path / "base"))
    assert a.complete and b.complete
    assert len(a.by_topic("/daq/timing")) == len(b.by_topic("/daq/timing")) == 4000
    # the reports counted in /daq/timing as they came (the SDK counts no messages)
    lag_counts = [t["live_lag_reports"] for t in a.decoded("/daq/timing")]
    assert lag_counts[0] == 0 and lag_counts == sorted(lag_counts)
    assert 1 <= lag_counts[-1] <= stalled["live_lag_reports"]
    assert {t["live_lag_reports"] for t in b.decoded("/daq/timing")} == {0}

    def states(back: Any) -> list[dict[str, Any]]:  # t_ns: the run's own monotonic clock
        return [
            {k: v for k, v in d.items() if k != "t_ns"} for d in back.decoded("/estimate/state")
        ]

    assert states(a) == states(b)
    lag = [
        d["message"] for d in a.decoded("/diagnostics") if "not reading fast enough" in d["message"]
    ]
    assert lag and all(d.startswith("live view: outbox for client 127.0.0.1:") for d in lag)


def test_a_port_in_use_is_a_warning_not_a_crash(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = _start(tmp_path, "busy", "--duration", "1", port=port)
        assert proc.wait(60) == 0
    stderr = (tmp_path / "busy.stderr").read_text()
    assert f"live view: cannot listen on 127.0.0.1:{port}" in stderr
    assert "Traceback" not in stderr
    back = read_tolerant(only_mcap(tmp_path / "busy"))
    warnings = [d for d in back.decoded("/diagnostics") if "cannot listen" in d["message"]]
    assert warnings and warnings[0]["level"] == m.LOG_WARNING
    summary = _summary(tmp_path, "busy")
    assert summary["live_url"] == "" and summary["ticks"] > 0


@pytest.mark.parametrize("host", ["127.0.0.1", "::1", "0.0.0.0", "localhost"])
def test_live_host_accepts_addresses(host: str) -> None:
    assert LiveConfig(host=host).host == host


@pytest.mark.parametrize("host", ["robot.local", "127.0.0.256", "", "http://127.0.0.1"])
def test_live_host_refuses_names(host: str) -> None:
    with pytest.raises(ValueError, match="IP address"):
        LiveConfig(host=host)


def test_live_defaults_are_loopback_8765() -> None:
    cfg = LiveConfig()
    assert (cfg.enabled, cfg.host, cfg.port) == (True, "127.0.0.1", 8765)
    with pytest.raises(ValueError):
        LiveConfig(port=65536)


def test_only_subscribed_channels_are_served_in_process() -> None:
    """LiveServer alone: what a client subscribes to it gets, byte for byte, with the
    record's log time; nothing else, and nothing once it unsubscribed."""
    from services.live import LiveServer

    live = LiveServer("127.0.0.1", 0)
    live.start(
        [
            ("/estimate/pose", m.encoder_for(m.POSE_IN_FRAME)),
            ("/tf", m.encoder_for(m.FRAME_TRANSFORM)),
        ]
    )
    assert live.port > 0 and live.url == f"ws://127.0.0.1:{live.port}"

    async def until(condition: Any) -> None:
        deadline = time.monotonic() + 5.0
        while not condition():
            assert time.monotonic() < deadline
            await asyncio.sleep(0.01)

    async def client() -> list[tuple[int, int, bytes]]:
        ws = await _connect(live.port)
        try:
            channels = await _advertised(ws, {"/estimate/pose", "/tf", "/fusion/status/gyro"})
            sub = {"id": 9, "channelId": channels["/tf"]["id"]}
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
            await until(lambda: live.stats.subscriptions == 1)
            live.publish([("/estimate/pose", 1, b'{"a":1}', 0), ("/tf", 2, b'{"b":2}', 0)])
            got: list[tuple[int, int, bytes]] = []
            while not got:
                frame = await asyncio.wait_for(ws.recv(), 5)
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    got.append(_data(frame))
            await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [9]}))
            await until(lambda: live.stats.subscriptions == 0)
            live.publish([("/tf", 3, b'{"b":3}', 0)])
            with contextlib.suppress(TimeoutError):
                while True:
                    frame = await asyncio.wait_for(ws.recv(), 0.3)
                    if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                        got.append(_data(frame))
            return got
        finally:
            await ws.close()

    try:
        # a topic first seen in a batch is advertised on the spot (before the client)
        live.publish([("/fusion/status/gyro", 0, b"{}", 0)])
        assert asyncio.run(client()) == [(9, 2, b'{"b":2}')]
        assert live.stats.messages_published == 1
    finally:
        assert live.stop()


def test_replay_live_serves_the_log_at_its_speed(tmp_path: Path) -> None:
    """``posd replay --live``: a client subscribed to /estimate/pose gets every replayed
    pose, byte for byte the recorded file's (the recorded config replays bit-identically),
    at ``--speed`` times real time; every topic of the log is served with the MCAP
    channel's schema."""
    made = run_posd("run", "--offline", "--duration", "6", "--out", str(tmp_path / "log"))
    assert made.returncode == 0, made.stderr
    log = only_mcap(tmp_path / "log")
    back = read_tolerant(log)
    port, speed = _free_port(), 3.0
    cmd = [*POSD, "replay", str(log), "--live", "--live-port", str(port), "--speed", str(speed)]
    cmd += ["--wait-for-client", "--json", str(tmp_path / "replay.json")]
    with (tmp_path / "replay.stderr").open("w") as stderr:
        proc = subprocess.Popen(
            cmd, cwd=ROOT, env=posd_env(), stdout=subprocess.DEVNULL, stderr=stderr, text=True
        )
    received: list[tuple[int, bytes, float]] = []

    async def client() -> dict[str, dict[str, Any]]:
        ws = await _connect(port)
        try:
            channels = await _advertised(ws, back.topics())
            sub = {"id": 1, "channelId": channels["/estimate/pose"]["id"]}
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
            with contextlib.suppress(websockets.ConnectionClosed):
                while True:  # until the replay ends and the server closes
                    frame = await asyncio.wait_for(ws.recv(), 20)
                    if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                        sub_id, log_time, payload = _data(frame)
                        assert sub_id == 1
                        received.append((log_time, payload, time.monotonic()))
            return channels
        finally:
            await ws.close()

    try:
        channels = asyncio.run(client())
    finally:
        assert proc.wait(60) == 0, (tmp_path / "replay.stderr").read_text()

    recorded = [(msg.log_time, msg.data) for msg in back.by_topic("/estimate/pose")]
    assert [(t, data) for t, data, _ in received] == recorded  # every pose, the file's bytes
    pose = json.loads(received[-1][1])
    assert pose["frame_id"] == "odom" and set(pose["pose"]) == {"position", "orientation"}
    log_span = (recorded[-1][0] - recorded[0][0]) / 1e9
    wall_span = received[-1][2] - received[0][2]
    assert wall_span >= 0.95 * log_span / speed, (wall_span, log_span)  # paced, not rushed
    for topic in back.topics():  # the same channels as the file, as posd run serves them
        schema = back.schema_of(topic)
        assert channels[topic]["schemaName"] == schema.name
        assert channels[topic]["schema"] == schema.data.decode()
    result = json.loads((tmp_path / "replay.json").read_text())
    assert result["identical"] and result["live_clients"] == 1
    assert result["live_url"] == f"ws://127.0.0.1:{port}" and result["live_speed"] == speed
    assert result["live_messages"] == len(recorded)


@pytest.mark.parametrize(
    ("flags", "error"),
    [
        (["--speed", "2"], "--speed needs --live"),
        (["--live", "--live-host", "robot.local"], "--live-host robot.local: expected an IP"),
        (["--live", "--live-port", "65536"], "--live-port 65536: "),
    ],
)
def test_replay_live_flags_are_checked(tmp_path: Path, flags: list[str], error: str) -> None:
    made = run_posd("run", "--offline", "--duration", "0.5", "--out", str(tmp_path / "log"))
    assert made.returncode == 0, made.stderr
    done = run_posd("replay", str(only_mcap(tmp_path / "log")), *flags)
    assert done.returncode == 2
    assert done.stderr.startswith(f"posd replay: error: {error}"), done.stderr
    assert len(done.stderr.splitlines()) == 1 and "Traceback" not in done.stderr


def test_replay_live_on_a_port_in_use_is_one_line(tmp_path: Path) -> None:
    made = run_posd("run", "--offline", "--duration", "0.5", "--out", str(tmp_path / "log"))
    assert made.returncode == 0, made.stderr
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = run_posd(
            "replay", str(only_mcap(tmp_path / "log")), "--live", "--live-port", str(port)
        )
    assert done.returncode == 2
    assert done.stderr.startswith(f"posd replay: error: --live: cannot listen on 127.0.0.1:{port}")
    assert len(done.stderr.splitlines()) == 1


def test_the_live_views_news_of_the_last_second_reaches_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The tick loop takes the live view's news (clients, lagging clients) once a second;
    what came after its last look, in the run's last second, is written at shutdown too
    (CI once lost a stalled client's lag report this way: counted in /daq/timing, missing
    from /diagnostics). The news is made here right after the loop ends."""
    import io

    from services.daemon import Daemon
    from services.heap import HeapTrimmer
    from services.sd_notify import Notifier

    late = "live view: unregistered client 127.0.0.1:9 (after the last tick)"
    out = tmp_path / "out"
    cfg = load_config(
        _config(tmp_path, _free_port()),
        environ={},
        cli={"daq.offline": True, "daq.duration_s": 2.0, "mcap.out_dir": str(out)},
    )
    daemon = Daemon(cfg, notifier=Notifier(environ={}), out=io.StringIO())
    stop = HeapTrimmer.stop

    def stop_then_news(self: HeapTrimmer, timeout: float = 1.0) -> None:
        stop(self, timeout)  # the first step of the shutdown, after the tick loop
        assert daemon.live is not None
        daemon.live._reports.append((logging.INFO, late))

    monkeypatch.setattr(HeapTrimmer, "stop", stop_then_news)
    summary = daemon.run()
    assert summary.ticks == 200
    texts = [d["message"] for d in read_tolerant(only_mcap(out)).decoded("/diagnostics")]
    assert late in texts
