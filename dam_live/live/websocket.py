"""WebSocket frame server (asyncio, websockets >= 13 ``websockets.asyncio``).

:class:`FrameServer` broadcasts frames to any number of clients and hands
their inbound messages to a hook supplied by the driver. It only moves
messages: the outputs encode frames with :mod:`dam_live.wire.frames`, the
driver (:class:`~dam_live.live.server.LiveServer`) calls
:meth:`FrameServer.publish` with them, and the checks an inbound message
gets here (size, JSON, hello) are the pure
:func:`dam_live.wire.messages.check_transport_message`.

Slow clients
    Each client has a one-frame slot and a writer task. :meth:`publish`
    overwrites the slot (counting the frame it replaces as ``dropped``) and
    wakes the writer; the writer sends whatever is newest. A client that
    stops reading therefore costs at most one frame, the websockets write
    buffer (*write_limit*) and the kernel's socket buffer -- never a growing
    queue -- and does not delay anyone else; one that makes no progress
    for *stall_timeout* seconds is disconnected. Control messages (welcome,
    channels, replies, errors, audio and audio_stop) go through a short
    per-client queue sent before the next frame, in order and never
    replaced; when it is full, messages are dropped and counted. Because
    of the one-frame slot, a runner with several streams packs them into
    one ``frames`` message per tick (see clients/PROTOCOL.md).

Connecting
    ``ws://127.0.0.1:8765/?token=SECRET&format=binary``. With a *token*
    configured, a client authenticates either with ``?token=`` (a wrong one
    is refused with HTTP 401) or with its first message
    ``{"type": "hello", "token": "SECRET", "format": "json"}`` within
    *hello_timeout* seconds (else an error message and close code 1008).
    ``format`` is ``"json"`` (default) or ``"binary"`` and chooses which
    frame payload the client gets; a later hello may change it. On
    authentication the server sends ``{"type": "welcome", "client": id,
    "format": ...}`` and then the current channels message, if any.
    Beyond *max_clients*, handshakes get HTTP 503.
    ``?stream=NAME`` names the stream the client's messages without
    ``"stream"`` drive (and a load balancer can route by it).

Replicas
    ``GET /healthz`` and ``GET /readyz`` on the same port answer plain HTTP
    for load balancers; :meth:`FrameServer.drain` and
    :meth:`FrameServer.close_clients` end a replica gracefully.

Inbound messages
    Every text message must be a JSON object. ``hello`` is handled here;
    everything else goes to ``on_message(client_id, text)``, whose returned
    strings are sent back to that client. Bad JSON, non-objects, binary
    messages, messages over *max_message_size* bytes and hook exceptions are
    answered with ``{"type": "error", "code": ..., "message": ...}``;
    messages above the per-client *inbound_rate* (a
    :class:`~dam_live.live.ratelimit.TokenBucket`) are dropped and counted,
    with at most one ``rate_limited`` error per second;
    messages over the hard limit (4 x *max_message_size*) make websockets
    close the connection with code 1009. Nothing a client sends stops the
    server.

Counters (:meth:`FrameServer.stats`): ``sent``, ``dropped`` (outbound frames
replaced before sending, plus control messages that did not fit),
``clients``, ``errors`` (malformed inbound, hook failures), ``rejected``
(refused connections), ``inbound``, ``inbound_dropped`` and ``stalled``
(clients disconnected after *stall_timeout* seconds without reading).

All methods must be called from the event loop's thread, except
:meth:`FrameServer.publish_threadsafe`.
"""

from __future__ import annotations

import asyncio
import hmac
import inspect
import logging
from collections import OrderedDict, deque
from http import HTTPStatus
from typing import Any, Awaitable, Callable, Iterable
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed

from ..errors import ConfigError, ProtocolError
from ..wire.frames import encode_error, encode_welcome
from ..wire.messages import check_transport_message
from .clock import Clock, MonotonicClock
from .ratelimit import TokenBucket

__all__ = [
    "DEFAULT_PORT",
    "FORMATS",
    "CLOSE_POLICY_VIOLATION",
    "CLOSE_TRY_AGAIN_LATER",
    "CLOSE_SERVICE_RESTART",
    "MessageHook",
    "FrameServer",
]

logger = logging.getLogger(__name__)

DEFAULT_PORT = 8765
#: Frame payload formats a client may choose.
FORMATS = ("json", "binary")
CLOSE_POLICY_VIOLATION = 1008
CLOSE_TRY_AGAIN_LATER = 1013
#: The server drains (a replica going away): reconnect, to another replica.
CLOSE_SERVICE_RESTART = 1012
#: Frames larger than this multiple of max_message_size close the connection.
_HARD_LIMIT_FACTOR = 4
#: Refusals of messages that are not even read: counted as inbound_dropped.
_UNREAD_CODES = ("binary_not_accepted", "too_large")

MessageHook = Callable[[int, str], "Iterable[str] | Awaitable[Iterable[str]] | None"]


class _Client:
    """Per-connection state: the latest-frame slot and the control queue."""

    __slots__ = ("id", "ws", "format", "authenticated", "frame", "control", "wake", "bucket", "address", "gone",
                 "stream")

    def __init__(self, client_id: int, ws: Any, fmt: str, bucket: TokenBucket | None) -> None:
        self.id = client_id
        self.ws = ws
        self.format = fmt
        self.authenticated = False
        self.frame: str | bytes | None = None
        self.control: deque[str] = deque()
        self.wake = asyncio.Event()
        self.bucket = bucket  # inbound messages; None: no limit
        self.address: Any = None  # the peer's IP address
        self.gone = False  # the connection ended: the writer stops
        self.stream: str | None = None  # ?stream=NAME: where its messages without "stream" go


def _address(connection: Any) -> Any:
    """The peer's IP address (None if the transport does not tell)."""
    try:
        remote = connection.remote_address
    except Exception:  # a closed transport
        return None
    return remote[0] if isinstance(remote, tuple) and remote else remote


class FrameServer:
    """Broadcasts frames over WebSocket and relays inbound messages.

    Parameters
    ----------
    host : str, default "127.0.0.1"
        Interface to bind; loopback only unless changed.
    port : int, default 8765
        0 picks a free port (read :attr:`port` after :meth:`start`).
    token : str, optional
        Shared secret clients must present (``?token=`` or hello).
    on_message : callable, optional
        ``on_message(client_id, text) -> list[str]`` for inbound JSON object
        messages other than hello; may be a coroutine function. Its replies
        are sent to that client. Without it, such messages get an
        ``unsupported`` error.
    max_message_size : int, default 65536
        Inbound messages above this many bytes get a ``too_large`` error.
    max_clients : int, default 8
    inbound_rate : float or None, default 20.0
        Inbound messages per second per client (token bucket); None: no limit.
    inbound_burst : float, optional
        Bucket size; defaults to ``max(1, inbound_rate)``.
    hello_timeout : float, default 2.0
        Seconds a client has to authenticate by hello when a token is set.
    max_unauthenticated, max_unauthenticated_per_address : int, default 4, 2
        Connections still owing a hello, in all and from one IP address;
        they do not take *max_clients* places (a client beyond gets HTTP
        503, or close code 1013 when it lost the race).
    max_pending_messages : int, default 64
        Control messages queued per client before new ones are dropped.
    default_format : {"json", "binary"}, default "json"
    write_limit : int, default 32768
        websockets' write-buffer high-water mark per client, bytes.
    compression : str or None, default None
        ``"deflate"`` to enable permessage-deflate (costs CPU per frame).
    ping_interval : float or None, default 20.0
    close_timeout : float, default 2.0
        Seconds to wait for a closing handshake before aborting.
    stall_timeout : float or None, default 10.0
        A client on which one send makes no progress for this long (it has
        stopped reading and its buffers are full) is disconnected, so dead
        clients do not hold a *max_clients* place forever (websockets'
        keepalive cannot detect them: its pings wait behind the full
        buffer). None: never.
    clock : Clock, default MonotonicClock()
        For the inbound rate limit (a ManualClock in tests).
    streams : sequence of str, optional
        The stream names a ``?stream=NAME`` in the URL may give (another
        name gets HTTP 404 at the handshake); None: any.
    instance : str, optional
        This server's name among replicas, sent in every ``welcome`` as
        ``"server"`` (which replica a load balancer chose).
    inbound_gate : callable, optional
        Called before each inbound message is handled; when it returns an
        awaitable, the message waits for it. The driver returns one while a
        frame tick is due, so that inbound work, however much arrives at
        once, runs between ticks and never in front of one.
    hook_parses : bool, default False
        *on_message* parses every message and answers bad JSON and
        non-objects itself (the runner does, after charging its budget):
        then only a message that may be a hello is parsed here, so a flood
        of big messages costs one decode each, and none when the hook's
        budget refuses them.

    Beside the WebSocket, the port answers plain HTTP ``GET /healthz``
    (200 while the server runs: liveness) and ``GET /readyz`` (200 while it
    takes connections, 503 while it drains: readiness), without a token,
    for load balancers and orchestrators. :meth:`drain` refuses new
    connections; :meth:`close_clients` ends the ones left with a code that
    tells them to reconnect (1012).
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        token: str | None = None,
        on_message: MessageHook | None = None,
        max_message_size: int = 65536,
        max_clients: int = 8,
        inbound_rate: float | None = 20.0,
        inbound_burst: float | None = None,
        hello_timeout: float = 2.0,
        max_unauthenticated: int = 4,
        max_unauthenticated_per_address: int = 2,
        max_pending_messages: int = 64,
        default_format: str = "json",
        write_limit: int = 32768,
        compression: str | None = None,
        ping_interval: float | None = 20.0,
        close_timeout: float = 2.0,
        stall_timeout: float | None = 10.0,
        clock: Clock | None = None,
        streams: Iterable[str] | None = None,
        instance: str | None = None,
        hook_parses: bool = False,
        inbound_gate: Callable[[], Awaitable[None] | None] | None = None,
    ) -> None:
        if default_format not in FORMATS:
            raise ConfigError(f"default_format must be one of {FORMATS}, got {default_format!r}")
        for name, value in (
            ("max_message_size", max_message_size),
            ("max_clients", max_clients),
            ("max_unauthenticated", max_unauthenticated),
            ("max_unauthenticated_per_address", max_unauthenticated_per_address),
            ("max_pending_messages", max_pending_messages),
            ("write_limit", write_limit),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        if inbound_rate is not None and not inbound_rate > 0:
            raise ConfigError(f"inbound_rate must be positive or None, got {inbound_rate!r}")
        if token is not None and (not isinstance(token, str) or not token):
            raise ConfigError("token must be a non-empty string or None")
        self.host = host
        self.requested_port = port
        self.token = token
        self.on_message = on_message
        self.max_message_size = max_message_size
        self.max_clients = max_clients
        self.inbound_rate = inbound_rate
        self.inbound_burst = (
            float(inbound_burst) if inbound_burst is not None
            else max(1.0, float(inbound_rate or 1.0))
        )  # fmt: skip
        self.hello_timeout = hello_timeout
        self.max_unauthenticated = max_unauthenticated
        self.max_unauthenticated_per_address = max_unauthenticated_per_address
        self.max_pending_messages = max_pending_messages
        self.default_format = default_format
        self.write_limit = write_limit
        self.compression = compression
        self.ping_interval = ping_interval
        self.close_timeout = close_timeout
        self.stall_timeout = stall_timeout
        self.streams = None if streams is None else tuple(streams)
        self.instance = instance
        self.hook_parses = hook_parses
        self.inbound_gate = inbound_gate
        self.draining = False
        self._clock = clock if clock is not None else MonotonicClock()
        self._clients: dict[int, _Client] = {}
        self._buckets: OrderedDict[Any, TokenBucket] = OrderedDict()  # inbound budget per address
        self._next_id = 1
        self._server: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._channels_message: str | None = None
        self._tasks: set[asyncio.Task] = set()
        self.sent = 0
        self.dropped = 0
        self.errors = 0
        self.rejected = 0
        self.inbound = 0
        self.inbound_dropped = 0
        self.stalled = 0

    # --- life cycle ---------------------------------------------------------

    async def start(self) -> None:
        """Bind and start accepting connections."""
        self._loop = asyncio.get_running_loop()
        self._server = await serve(
            self._handle,
            self.host,
            self.requested_port,
            process_request=self._process_request,
            max_size=self.max_message_size * _HARD_LIMIT_FACTOR,
            write_limit=self.write_limit,
            compression=self.compression,
            ping_interval=self.ping_interval,
            close_timeout=self.close_timeout,
        )
        logger.info("WebSocket frame server on ws://%s:%d/", self.host, self.port)

    async def adopt(self, sock: Any) -> None:
        """Serve a connection that another process accepted and passed here
        (``serve --workers``: the parent routes each connection to the worker
        that owns its stream), exactly as if it had come to this server's
        port: the same handshake, token, limits and streams. Closes *sock* if
        the server cannot take it.

        Raises
        ------
        ConfigError
            The event loop is not CPython's asyncio (its servers keep the
            protocol factory this needs).
        """
        factory = getattr(getattr(self._server, "server", None), "_protocol_factory", None)
        if factory is None:
            sock.close()
            raise ConfigError("serve --workers needs CPython's asyncio event loop (not uvloop or another)")
        try:
            sock.setblocking(False)
            await self._loop.connect_accepted_socket(factory, sock)
        except OSError:  # the client went away while the connection was passed
            self.errors += 1
            sock.close()

    async def stop(self) -> None:
        """Close all connections and the listening socket.

        Clients that stopped reading cannot take part in a closing handshake
        (the close frame waits behind their full buffer): they are aborted,
        so this returns within about *close_timeout* seconds.
        """
        server, self._server = self._server, None
        if server is not None:
            self._abort_stalled()
            server.close()
            try:
                await asyncio.wait_for(server.wait_closed(), self.close_timeout + 1.0)
            except asyncio.TimeoutError:
                for client in list(self._clients.values()):
                    self._abort(client)
                try:
                    await asyncio.wait_for(server.wait_closed(), self.close_timeout + 1.0)
                except asyncio.TimeoutError:
                    logger.error("WebSocket server did not close in time; giving up on it")
        for task in list(self._tasks):
            task.cancel()

    async def __aenter__(self) -> "FrameServer":
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def port(self) -> int:
        """The bound port (the requested one until :meth:`start`)."""
        if self._server is None or not self._server.sockets:
            return self.requested_port
        return self._server.sockets[0].getsockname()[1]

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}/"

    # --- outbound -----------------------------------------------------------

    def publish(self, *, json_text: str | None = None, binary: bytes | None = None) -> int:
        """Offer one frame to every authenticated client.

        Each client gets the payload of its format (*json_text* or *binary*);
        a client whose format has no payload here gets nothing. A frame still
        waiting in a client's slot is replaced and counted as dropped.

        Returns
        -------
        int
            Number of clients the frame was queued for.
        """
        queued = 0
        for client in self._clients.values():
            if not client.authenticated:
                continue
            payload = binary if client.format == "binary" else json_text
            if payload is None:
                continue
            if client.frame is not None:
                self.dropped += 1
            client.frame = payload
            client.wake.set()
            queued += 1
        return queued

    def publish_threadsafe(
        self, *, json_text: str | None = None, binary: bytes | None = None
    ) -> None:
        """:meth:`publish` from another thread (scheduled on the server's loop)."""
        if self._loop is None:
            return
        self._loop.call_soon_threadsafe(lambda: self.publish(json_text=json_text, binary=binary))

    def formats_in_use(self) -> set[str]:
        """Formats of authenticated clients: encode only what someone reads."""
        return {c.format for c in self._clients.values() if c.authenticated}

    def set_channels_message(self, text: str) -> None:
        """Set the channels message: sent now to every client and to each new one."""
        self._channels_message = text
        self.broadcast_message(text)

    def send_to(self, client_id: int, text: str) -> bool:
        """Queue a control message for one client; False if unknown or queue full."""
        client = self._clients.get(client_id)
        return client is not None and self._queue(client, text)

    def broadcast_message(self, text: str) -> int:
        """Queue a control message for every authenticated client."""
        return sum(self._queue(c, text) for c in list(self._clients.values()) if c.authenticated)

    def _queue(self, client: _Client, text: str) -> bool:
        if len(client.control) >= self.max_pending_messages:
            self.dropped += 1
            return False
        client.control.append(text)
        client.wake.set()
        return True

    async def _writer(self, client: _Client) -> None:
        try:
            while not client.gone:
                await client.wake.wait()
                client.wake.clear()
                if client.gone:
                    return
                while client.control:
                    await self._send(client, client.control.popleft())
                frame, client.frame = client.frame, None
                if frame is not None:
                    await self._send(client, frame)
        except ConnectionClosed:
            pass
        except asyncio.TimeoutError:
            self.stalled += 1
            logger.warning(
                "client %d read nothing for %g s; disconnecting it", client.id, self.stall_timeout
            )
            self._abort(client)
        except Exception:  # a bug, but must not kill the server
            self.errors += 1
            logger.exception("writer for client %d failed", client.id)

    async def _send(self, client: _Client, message: str | bytes) -> None:
        if self.stall_timeout is None:
            await client.ws.send(message)
        else:
            # Cancelling only interrupts the drain: the frame is already in
            # the transport buffer, and the connection is aborted next.
            await asyncio.wait_for(client.ws.send(message), self.stall_timeout)
        self.sent += 1

    @staticmethod
    def _buffered(client: _Client) -> int:
        transport = getattr(client.ws, "transport", None)
        return transport.get_write_buffer_size() if transport is not None else 0

    def _abort_stalled(self) -> None:
        """Abort the clients whose buffers are full: they stopped reading, so a
        closing handshake would wait behind their frames."""
        for client in list(self._clients.values()):
            if self._buffered(client) >= self.write_limit:
                self._abort(client)

    @staticmethod
    def _abort(client: _Client) -> None:
        transport = getattr(client.ws, "transport", None)
        if transport is not None:
            transport.abort()

    # --- connections --------------------------------------------------------

    def _token_ok(self, offered: object) -> bool:
        return (
            self.token is not None
            and isinstance(offered, str)
            and hmac.compare_digest(offered.encode("utf-8"), self.token.encode("utf-8"))
        )

    @staticmethod
    def _query(path: str) -> dict[str, str]:
        return {k: v[-1] for k, v in parse_qs(urlsplit(path).query).items()}

    def _bucket_of(self, address: Any) -> TokenBucket | None:
        """The inbound message budget of an address: shared by its
        connections, and kept across reconnects (a new connection gets no
        fresh burst)."""
        if self.inbound_rate is None:
            return None
        bucket = self._buckets.get(address)
        if bucket is None:
            bucket = self._buckets[address] = TokenBucket(rate=self.inbound_rate, burst=self.inbound_burst,
                                                          now=self._clock.now())  # fmt: skip
            if len(self._buckets) > 1024:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(address)
        return bucket

    def client_stream(self, client_id: int) -> str | None:
        """The stream a client named in its URL (``?stream=NAME``), or None."""
        client = self._clients.get(client_id)
        return None if client is None else client.stream

    def client_address(self, client_id: int) -> Any:
        """The IP address of a connected client (None when unknown or gone)."""
        client = self._clients.get(client_id)
        return None if client is None else client.address

    def _authenticated_count(self) -> int:
        return sum(1 for c in self._clients.values() if c.authenticated)

    def _no_room(self, query: dict, address: Any) -> str | None:
        """Why a new connection cannot be taken (None: it can).

        Authenticated clients (a token in the URL, or no token needed) take
        the *max_clients* places; connections that still owe a hello have a
        budget of their own (*max_unauthenticated*, at most
        *max_unauthenticated_per_address* from one address, *hello_timeout*
        each), so sockets that never authenticate cannot keep a token holder
        out."""
        if self.token is None or self._token_ok(query.get("token")):
            return "too many clients" if self._authenticated_count() >= self.max_clients else None
        pending = [c for c in self._clients.values() if not c.authenticated]
        if len(pending) >= self.max_unauthenticated:
            return "too many connections waiting to authenticate"
        if sum(1 for c in pending if c.address == address) >= self.max_unauthenticated_per_address:
            return "too many connections waiting to authenticate from this address"
        return None

    def drain(self) -> None:
        """Take no new connections (HTTP 503, and ``/readyz`` says 503) while
        the ones open go on; :meth:`close_clients` ends them."""
        self.draining = True

    async def close_clients(self, code: int = CLOSE_SERVICE_RESTART, reason: str = "draining: reconnect") -> None:
        """Close every connection with *code* (default 1012, service restart:
        clients reconnect, through a load balancer to another replica)."""
        self._abort_stalled()
        closing = [asyncio.ensure_future(c.ws.close(code, reason)) for c in self._clients.values() if not c.gone]
        if closing:
            await asyncio.wait(closing, timeout=self.close_timeout + 1.0)

    def _health(self, connection: Any, path: str) -> Any:
        """The answer to ``GET /healthz`` or ``/readyz``; None for any other path."""
        if path == "/healthz":
            return connection.respond(HTTPStatus.OK, "ok\n")
        if path == "/readyz":
            if self.draining:
                return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "draining\n")
            return connection.respond(HTTPStatus.OK, "ready\n")
        return None

    def _process_request(self, connection: Any, request: Any) -> Any:
        health = self._health(connection, urlsplit(request.path).path)
        if health is not None:
            return health
        if self.draining:
            self.rejected += 1
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "draining: connect to another replica\n")
        query = self._query(request.path)
        stream = query.get("stream")
        if stream is not None and self.streams is not None and stream not in self.streams:
            self.rejected += 1
            return connection.respond(
                HTTPStatus.NOT_FOUND, f"unknown stream {stream[:64]!r}; this server has {', '.join(self.streams)}\n"
            )
        if self.token is not None and "token" in query and not self._token_ok(query["token"]):
            self.rejected += 1
            return connection.respond(HTTPStatus.UNAUTHORIZED, "bad token\n")
        why = self._no_room(query, _address(connection))
        if why is not None:
            self.rejected += 1
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, why + "\n")
        return None

    async def _handle(self, ws: Any) -> None:
        query = self._query(ws.request.path)
        why = self._no_room(query, _address(ws))
        if why is not None:  # lost a handshake race
            self.rejected += 1
            await ws.close(CLOSE_TRY_AGAIN_LATER, why)
            return
        fmt = query.get("format", self.default_format)
        address = _address(ws)
        client = _Client(self._next_id, ws, fmt if fmt in FORMATS else self.default_format, self._bucket_of(address))
        client.address = address
        client.stream = query.get("stream")
        self._next_id += 1
        self._clients[client.id] = client
        writer = asyncio.create_task(self._writer(client))
        try:
            if fmt not in FORMATS:
                self._queue(client, encode_error("bad_format", f"format must be one of {FORMATS}"))
            if self.token is None or self._token_ok(query.get("token")):
                self._authenticate(client)
            elif not await self._await_hello(client):
                return
            async for message in ws:
                if self.inbound_gate is not None:
                    waiter = self.inbound_gate()
                    if waiter is not None:  # a frame is due: it goes first
                        await waiter
                try:
                    self._on_inbound(client, message)
                except Exception:  # a bug in our handling must not end the connection
                    self.errors += 1
                    logger.exception("handling a message from client %d failed", client.id)
        except ConnectionClosed:
            pass
        finally:
            self._clients.pop(client.id, None)
            await self._end_writer(client, writer)

    async def _end_writer(self, client: _Client, writer: asyncio.Task) -> None:
        """Stop a connection's writer and wait for it to end.

        A writer cancelled in the middle of a send to a connection that was
        reset can stay "cancelling" on a future nothing completes any more;
        dropped unawaited, it was garbage-collected as "Task was destroyed
        but it is pending" (about 5 % of abrupt disconnects). So: wait for
        it a moment, abort the transport (which fails what it waits on) if
        it is still there, and keep it referenced until it is done. (Python
        3.11's ``asyncio.wait_for`` can swallow the cancellation when the
        send completes at the same moment: *gone* and the wake-up end the
        writer then.)"""
        client.gone = True
        client.wake.set()
        writer.cancel()
        done, _ = await asyncio.wait({writer}, timeout=0.5)
        if not done:
            self._abort(client)
            self._tasks.add(writer)
            writer.add_done_callback(self._tasks.discard)

    def _authenticate(self, client: _Client) -> None:
        client.authenticated = True
        self._queue(client, encode_welcome(client.id, format=client.format, server=self.instance))
        if self._channels_message is not None:
            self._queue(client, self._channels_message)

    async def _refuse(self, client: _Client, code: str, message: str) -> None:
        self.rejected += 1
        await client.ws.send(encode_error(code, message))
        await client.ws.close(CLOSE_POLICY_VIOLATION, code)

    async def _await_hello(self, client: _Client) -> bool:
        try:
            first = await asyncio.wait_for(client.ws.recv(), self.hello_timeout)
        except asyncio.TimeoutError:
            await self._refuse(client, "unauthorized", "no hello with a token in time")
            return False
        self.inbound += 1
        try:
            hello = check_transport_message(first, max_bytes=None)
        except ProtocolError:
            hello = None
        if hello is None or not self._token_ok(hello.token):
            await self._refuse(
                client,
                "unauthorized",
                'send {"type":"hello","token":...} with the right token first',
            )
            return False
        if self._authenticated_count() >= self.max_clients:
            self.rejected += 1
            await client.ws.send(encode_error("unavailable", "the server has as many clients as it takes; try later"))
            await client.ws.close(CLOSE_TRY_AGAIN_LATER, "too many clients")
            return False
        self._apply_hello_format(client, hello.format)
        self._authenticate(client)
        return True

    # --- inbound ------------------------------------------------------------

    def _allow(self, client: _Client) -> bool:
        bucket = client.bucket
        if bucket is None:
            return True
        now = self._clock.now()
        if bucket.take(1.0, now=now):
            return True
        if bucket.should_report(now=now):
            self._queue(
                client,
                encode_error(
                    "rate_limited", f"more than {self.inbound_rate:g} messages/s; dropped"
                ),
            )
        return False

    def _reply_error(self, client: _Client, code: str, message: str) -> None:
        self.errors += 1
        self._queue(client, encode_error(code, message))

    def _apply_hello_format(self, client: _Client, fmt: Any) -> None:
        if fmt is None:
            return
        if fmt in FORMATS:
            client.format = fmt
        else:
            self._reply_error(client, "bad_format", f"format must be one of {FORMATS}")

    def _on_inbound(self, client: _Client, message: str | bytes) -> None:
        self.inbound += 1
        if not self._allow(client):
            self.inbound_dropped += 1
            return
        try:
            hello = check_transport_message(
                message, max_bytes=self.max_message_size, parse_all=not (self.hook_parses and self.on_message)
            )
        except ProtocolError as error:
            if error.code in _UNREAD_CODES:
                self.inbound_dropped += 1
            self._reply_error(client, error.code, str(error))
            return
        if hello is not None:
            self._apply_hello_format(client, hello.format)
            self._queue(client, encode_welcome(client.id, format=client.format))
            return
        if self.on_message is None:
            self._reply_error(client, "unsupported", "this server takes no messages")
            return
        try:
            result = self.on_message(client.id, message)
        except Exception as error:
            self._hook_failed(client, error)
            return
        if inspect.isawaitable(result):
            task = asyncio.ensure_future(self._await_replies(client, result))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        else:
            self._send_replies(client, result)

    async def _await_replies(self, client: _Client, pending: Awaitable) -> None:
        try:
            result = await pending
        except Exception as error:
            self._hook_failed(client, error)
            return
        self._send_replies(client, result)

    def _hook_failed(self, client: _Client, error: Exception) -> None:
        logger.error("on_message hook failed for client %d", client.id, exc_info=error)
        self._reply_error(client, "internal", f"message handler failed: {type(error).__name__}")

    def _send_replies(self, client: _Client, replies: Iterable[str] | None) -> None:
        for reply in replies or ():
            if isinstance(reply, str):
                self._queue(client, reply)
            else:
                self.errors += 1
                logger.error("on_message returned a non-string reply %r; not sent", reply)

    # --- introspection ------------------------------------------------------

    def client_ids(self) -> list[int]:
        """Ids of connected clients (authenticated or not)."""
        return list(self._clients)

    def pending_bytes(self, client_id: int) -> int:
        """Bytes held for one client: write buffer, frame slot and queue."""
        client = self._clients.get(client_id)
        if client is None:
            return 0
        slot = len(client.frame) if client.frame is not None else 0
        return self._buffered(client) + slot + sum(len(m) for m in client.control)

    def stats(self) -> dict[str, int]:
        """Counters for the runner (see the module docstring)."""
        return {
            "sent": self.sent,
            "dropped": self.dropped,
            "clients": len(self._clients),
            "errors": self.errors,
            "rejected": self.rejected,
            "inbound": self.inbound,
            "inbound_dropped": self.inbound_dropped,
            "stalled": self.stalled,
        }
