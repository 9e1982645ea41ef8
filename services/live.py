"""The live view: a Foxglove WebSocket server (``foxglove-sdk``) in the daemon.

It serves the topics of the MCAP file with the same schemas and the same bytes. In the
daemon the server runs on the MCAP writer's own SDK context (``start(context=
writer.context)``): the writer's ``foxglove.Channel`` objects are the served channels, and
each message, encoded once and logged once by the writer thread, goes to the file and to
the subscribed clients inside the SDK; the writer then hands the batch to
:meth:`LiveServer.publish` only to count it and broadcast the log time. (Served from a
context of its own, as ``posd replay --live`` does, :meth:`publish` logs the bytes to the
server's own channels.) Nothing runs on the sampling path.

Publishing never blocks: the SDK queues each client's messages in its own bounded outbox
(``live.backlog_messages``) and, when a client stops reading, drops that client's oldest
messages (other clients and the daemon go on). :class:`LiveServer` counts what the SDK
lets it see of those losses and no more:

What foxglove-sdk 0.30.3 (the newest on PyPI when this was written) offers for a slow
client, from its Python API (``foxglove.start_server``, ``foxglove.websocket``'s
``ServerListener`` and ``WebSocketServer``, their ``.pyi`` stubs) and its Rust source
(``websocket/connected_client/send_lossy.rs``): the one setting is ``start_server(...,
message_backlog_size=N)``, the per-client outbox (its control-plane queue has the same
size and a client that fills it is disconnected). There is no drop counter, no callback
(``ServerListener`` has ``on_subscribe``, ``on_unsubscribe``, client advertise/publish,
parameters, services, connection graph and playback control, nothing about delivery),
and no per-client statistics: ``send_lossy`` knows how many messages it dropped
(``SentLossy(dropped)``) but discards the number, and logs ``outbox for client ADDR
full`` through ``tracing`` at INFO, throttled by one process-wide 30 s throttler (one
line per 30 s whatever the number of clients and messages). So posd counts those lines
(``stats.lag_reports``; ``/daq/timing.live_lag_reports`` of every tick, the summary's
``live_lag_reports``): each is at least one message a client lost, the number of
messages is not known and is not estimated. They, and client connections, also become
``/diagnostics`` lines (:meth:`take_reports`).

Only channels with a subscriber are logged to, so with no client the live view costs one
dictionary look-up per message.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import foxglove
from foxglove.websocket import Capability, ServerListener

from daq.mcap_writer import Encoder

log = logging.getLogger("posd.live")

_SDK_LOGGER = "foxglove"
_LAG_TEXT = "outbox for client"


@dataclass
class LiveStats:
    messages_published: int = 0
    """messages handed to the SDK for at least one subscribed client"""
    lag_reports: int = 0
    """the SDK's "outbox full" reports: a client fell behind and lost its oldest messages
    (at least one message each; at most one report per 30 s, see the module docstring)"""
    clients_seen: int = 0
    subscriptions: int = 0
    """subscriptions open now (over all clients)"""


class _SdkLogTap(logging.Handler):
    """Receives the SDK's log records (forwarded by ``foxglove.set_log_level``): counts
    the outbox-full reports and keeps the lines worth a ``/diagnostics`` entry."""

    def __init__(self, server: LiveServer) -> None:
        super().__init__(logging.INFO)
        self._server = server

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
        except (TypeError, ValueError):  # pragma: no cover - a malformed SDK record
            return
        self._server._sdk_log(record.levelno, text)


class LiveServer:
    """The daemon's Foxglove WebSocket server.

    host, port: where to listen (port 0: any free port; :attr:`port` is the bound one).
    backlog_messages: the SDK's outbox per client (its ``message_backlog_size``).
    name: the server name clients show.
    """

    def __init__(
        self, host: str, port: int, *, backlog_messages: int = 1024, name: str = "posd"
    ) -> None:
        self.host = host
        self.requested_port = port
        self.backlog_messages = backlog_messages
        self.name = name
        self.stats = LiveStats()
        self._foxglove: Any = None
        self._context: Any = None
        self._server: Any = None
        self._channels: dict[str, Any] = {}
        """topic -> SDK channel"""
        self._subscribed: dict[str, int] = {}
        """topic -> number of clients subscribed to its channel (one channel a topic)"""
        self._live: dict[str, Any] = {}
        """topic -> the SDK channel's ``log``, only channels with a subscriber (read by
        the writer thread without a lock: replaced, never mutated)"""
        self._lock = threading.Lock()
        self._reports: collections.deque[tuple[int, str]] = collections.deque(maxlen=100)
        self._tap: _SdkLogTap | None = None
        self._port = 0
        self._subscribed_event = threading.Event()
        """set once any client subscribed to any channel (:meth:`wait_for_subscriber`)"""
        self._shared = False
        """serving another owner's context (the MCAP writer's): its channels, its logging"""
        self._served_topics: frozenset[str] = frozenset()
        """topics with a subscriber (shared context: what :meth:`publish` counts; read
        without a lock: replaced, never mutated)"""

    @property
    def port(self) -> int:
        """the port listened on (0 before :meth:`start`)"""
        return self._port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def start(self, topics: Iterable[tuple[str, Encoder]] = (), *, context: Any = None) -> None:
        """Listen and advertise ``topics`` (own channels), or every channel of ``context``
        (a ``foxglove.Context`` whose owner logs to it: the MCAP writer's); raises
        OSError-like ``RuntimeError`` from the SDK (e.g. the port is in use), which the
        caller reports."""
        self._foxglove = foxglove
        sdk_log = logging.getLogger(_SDK_LOGGER)
        self._tap = _SdkLogTap(self)
        sdk_log.addHandler(self._tap)
        sdk_log.propagate = False  # its connection chatter goes to /diagnostics, not stderr
        sdk_log.setLevel(logging.INFO)
        # forward the SDK's logs (the first call only); it would also call
        # logging.basicConfig on a process that has no root handler: a placeholder
        # handler keeps the process's logging as it was
        root = logging.getLogger()
        placeholder = None if root.handlers else logging.NullHandler()
        if placeholder is not None:
            root.addHandler(placeholder)
        try:
            foxglove.set_log_level(logging.INFO)
        finally:
            if placeholder is not None:
                root.removeHandler(placeholder)
        self._shared = context is not None
        self._context = foxglove.Context() if context is None else context
        for topic, encoder in topics:
            self.add_channel(topic, encoder)
        self._server = foxglove.start_server(
            name=self.name,
            host=self.host,
            port=self.requested_port,
            context=self._context,
            server_listener=_Listener(self),
            capabilities=[Capability.Time],
            message_backlog_size=self.backlog_messages,
        )
        self._port = int(self._server.port)

    def add_channel(self, topic: str, encoder: Encoder) -> None:
        """Advertise a topic (idempotent) with the MCAP channel's schema (own context
        only: a shared context's owner makes its channels)."""
        if topic in self._channels or self._foxglove is None or self._shared:
            return
        fg = self._foxglove
        schema = fg.Schema(
            name=encoder.schema_name,
            encoding=encoder.schema_encoding,
            data=encoder.schema_data,
        )
        self._channels[topic] = fg.Channel(
            topic,
            schema=schema,
            message_encoding=encoder.message_encoding,
            context=self._context,
        )

    def publish(self, records: list[tuple[str, int, bytes, int]]) -> None:
        """Hand encoded records ``(topic, log_time_ns, data, publish_time_ns)`` to the
        clients subscribed to their topics (the MCAP writer thread calls this with each
        batch it wrote). Never blocks. On a shared context the SDK has sent them already:
        they are only counted."""
        if self._shared:
            served = self._served_topics
            if served:
                n = sum(1 for record in records if record[0] in served)
                if n and self._server is not None:
                    self.stats.messages_published += n
                    self._server.broadcast_time(records[-1][1])
            return
        channels = self._channels
        n = 0
        last = 0
        for topic, log_time_ns, data, _publish in records:
            if topic not in channels:
                self._advertise(topic)
            log_message = self._live.get(topic)
            if log_message is not None:
                log_message(data, log_time_ns)
                n += 1
                last = log_time_ns
        server = self._server
        if n and server is not None:
            self.stats.messages_published += n
            server.broadcast_time(last)

    def _advertise(self, topic: str) -> None:
        """A topic first seen at run time (e.g. ``/fusion/status/<source>``)."""
        from daq.pipeline import encoder_for_topic

        encoder = encoder_for_topic(topic)
        with self._lock:
            if encoder is None:
                self._channels[topic] = None  # not a posd topic: never served
            else:
                self.add_channel(topic, encoder)

    def wait_for_subscriber(self, timeout_s: float | None = None) -> bool:
        """Block until a client has subscribed to a channel (at any time since
        :meth:`start`); False when ``timeout_s`` passed first. ``posd replay --live
        --wait-for-client`` starts its replay then, so that the client sees it from its
        first tick."""
        return self._subscribed_event.wait(timeout_s)

    def take_reports(self) -> list[tuple[int, str]]:
        """(logging level, text) of what happened since the last call: client
        connections, subscriptions, lagging clients."""
        out = []
        while self._reports:
            out.append(self._reports.popleft())
        return out

    def stop(self, timeout_s: float = 1.0) -> bool:
        """Stop listening and close the clients. True if the SDK was done within
        ``timeout_s``: it drops what is still queued for each client and waits for the
        Close it sends each, which a client that stopped reading never takes, so the wait
        is bounded (the SDK's threads are left to the process exit). A caller whose
        clients should get its last messages gives them time first (``posd replay
        --live``: ``services.audit.replay.LIVE_LINGER_S``)."""
        self._live = {}
        server, self._server = self._server, None
        done = True
        if server is not None:
            stopper = threading.Thread(target=server.stop, name="posd-live-stop", daemon=True)
            stopper.start()
            stopper.join(timeout_s)
            done = not stopper.is_alive()
        if self._tap is not None:
            logging.getLogger(_SDK_LOGGER).removeHandler(self._tap)
            self._tap = None
        return done

    # -- SDK callbacks (its threads) --------------------------------------------------------

    def _subscription(self, topic: str, delta: int) -> None:
        with self._lock:
            count = self._subscribed.get(topic, 0) + delta
            if count > 0:
                self._subscribed[topic] = count
            else:
                self._subscribed.pop(topic, None)
            self.stats.subscriptions = max(0, self.stats.subscriptions + delta)
            self._served_topics = frozenset(self._subscribed)
            self._live = {  # the native channel's log: the Python wrapper costs ~1 us
                t: ch.base.log
                for t, ch in self._channels.items()
                if ch is not None and t in self._subscribed
            }
            if delta > 0:  # after _live: a publish once the waiter wakes reaches the client
                self._subscribed_event.set()

    def _sdk_log(self, level: int, text: str) -> None:
        if _LAG_TEXT in text:
            self.stats.lag_reports += 1
            self._reports.append(
                (
                    logging.WARNING,
                    f"live view: {text}: that client is not reading fast enough and loses "
                    "its oldest messages (sampling and the MCAP file are unaffected)",
                )
            )
        elif text.startswith("Registered client"):
            self.stats.clients_seen += 1
            self._reports.append((logging.INFO, f"live view: {text.lower()}"))
        elif text.startswith(("Unregistered client", "Disconnecting client", "Dropping client")):
            self._reports.append((logging.INFO, f"live view: {text.lower()}"))
        elif level >= logging.WARNING:
            self._reports.append((level, f"foxglove-sdk (MCAP writer, live view): {text}"))


class _Listener(ServerListener):
    """The SDK's ServerListener: keeps :class:`LiveServer`'s set of subscribed channels."""

    def __init__(self, server: LiveServer) -> None:
        self._server = server

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._server._subscription(channel.topic, +1)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self._server._subscription(channel.topic, -1)
