"""Sockets for the dam_live Blender add-on (standard library only, no bpy).

Both receivers are polled from Blender's main thread (a ``bpy.app.timers``
callback): :meth:`poll` never blocks, reads what has arrived and returns the
newest complete frame (``{name: value}``) or None. Only :meth:`open` of the
WebSocket receiver blocks, for at most *connect_timeout* seconds.
"""

from __future__ import annotations

import errno
import json
import socket
import ssl
from urllib.parse import urlsplit

from .wire import (
    OP_BINARY,
    OP_CLOSE,
    OP_PING,
    OP_PONG,
    OP_TEXT,
    MAX_HANDSHAKE,
    FrameDecoder,
    FrameMessageReader,
    ParseError,
    VmcFrameAssembler,
    check_handshake_response,
    encode_frame,
    handshake_request,
)

__all__ = ["VmcReceiver", "WebSocketReceiver", "TransportError"]

#: Datagrams / bytes read in one poll at most, so one poll stays short.
MAX_DATAGRAMS_PER_POLL = 4096
MAX_BYTES_PER_POLL = 4 * 1024 * 1024


class TransportError(OSError):
    """Cannot open or keep a connection (the message says why)."""


class VmcReceiver:
    """Receives VMC blend shapes on a UDP port.

    Parameters
    ----------
    host : str, default "127.0.0.1"
        Interface to bind ("0.0.0.0" to take packets from the LAN).
    port : int, default 39539
        The VMC "Marionette" port; dam_live sends there with ``--vmc HOST:39539``.
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 39539) -> None:
        self.host, self.port = host, port
        self.assembler = VmcFrameAssembler()
        self._socket: socket.socket | None = None

    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
        except OSError as error:
            sock.close()
            raise TransportError(f"cannot listen on udp {self.host}:{self.port}: {error.strerror}") from None
        sock.setblocking(False)
        self._socket = sock
        self.port = sock.getsockname()[1]

    @property
    def connected(self) -> bool:
        return self._socket is not None

    def poll(self) -> dict[str, float] | None:
        if self._socket is None:
            return None
        latest = None
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                datagram = self._socket.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED reported on some platforms: keep listening
                break
            frame = self.assembler.feed(datagram)
            if frame is not None:
                latest = frame
        return latest

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None

    @property
    def stats(self) -> dict:
        return dict(self.assembler.stats)


class WebSocketReceiver:
    """Receives dam_live frames from ``dam-live serve --ws``.

    Parameters
    ----------
    url : str
        ``ws://HOST:PORT/`` (or ``wss://``).
    token : str, optional
        Sent in the hello message.
    stream : str, optional
        Only this stream's frames.
    format : {"json", "binary"}, default "json"
    connect_timeout : float, default 3.0
        Seconds :meth:`open` may block.
    """

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        stream: str | None = None,
        format: str = "json",
        connect_timeout: float = 3.0,
    ) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("ws", "wss") or not parts.hostname:
            raise TransportError(f"not a ws:// or wss:// URL: {url!r}")
        self.url = url
        self.secure = parts.scheme == "wss"
        self.host = parts.hostname
        self.port = parts.port or (443 if self.secure else 80)
        self.path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
        self.token = token
        self.format = format
        self.connect_timeout = connect_timeout
        self.reader = FrameMessageReader(stream=stream)
        self.decoder = FrameDecoder()
        self.messages: list[dict] = []  # non-frame messages (welcome, errors), the last 32
        self.close_reason: str | None = None
        self._socket: socket.socket | None = None
        self._outbox = b""

    @property
    def connected(self) -> bool:
        return self._socket is not None

    def open(self) -> None:
        """Connect, handshake and send hello (blocks up to *connect_timeout*)."""
        self.close()
        self.decoder = FrameDecoder()
        self.close_reason = None
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout)
        except OSError as error:
            raise TransportError(f"cannot connect to {self.url}: {error.strerror or error}") from None
        try:
            if self.secure:
                sock = ssl.create_default_context().wrap_socket(sock, server_hostname=self.host)
            request, key = handshake_request(self.host, self.port, self.path)
            sock.sendall(request)
            head = b""
            while b"\r\n\r\n" not in head:
                chunk = sock.recv(4096)
                if not chunk:
                    raise TransportError(f"{self.url} closed the connection during the handshake")
                head += chunk
                if len(head) > MAX_HANDSHAKE:
                    raise TransportError(f"{self.url} sent an oversized handshake response")
            head, _, rest = head.partition(b"\r\n\r\n")
            check_handshake_response(head, key)
        except (OSError, ParseError) as error:
            sock.close()
            if isinstance(error, TransportError):
                raise
            raise TransportError(f"WebSocket handshake with {self.url} failed: {error}") from None
        sock.setblocking(False)
        self._socket = sock
        hello = {"type": "hello", "format": self.format}
        if self.token:
            hello["token"] = self.token
        self.send_text(json.dumps(hello))
        if rest:
            self._handle(rest)

    def send_text(self, text: str) -> None:
        self._send(encode_frame(text.encode("utf-8"), OP_TEXT))

    def _send(self, data: bytes) -> None:
        if self._socket is None:
            return
        self._outbox += data
        try:
            sent = self._socket.send(self._outbox)
            self._outbox = self._outbox[sent:]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as error:
            self._lost(f"send failed: {error.strerror or error}")

    def _lost(self, reason: str) -> None:
        self.close_reason = reason
        if self._socket is not None:
            self._socket.close()
            self._socket = None

    def _handle(self, data: bytes) -> dict[str, float] | None:
        latest = None
        try:
            messages = self.decoder.feed(data)
        except ParseError as error:
            self._lost(f"bad WebSocket data: {error}")
            return None
        for opcode, payload in messages:
            if opcode == OP_TEXT:
                weights = self.reader.feed_text(payload)
                if weights is not None:
                    latest = weights
                else:
                    self._remember(payload)
            elif opcode == OP_BINARY:
                weights = self.reader.feed_binary(payload)
                if weights is not None:
                    latest = weights
            elif opcode == OP_PING:
                self._send(encode_frame(payload, OP_PONG))
            elif opcode == OP_CLOSE:
                code = int.from_bytes(payload[:2], "big") if len(payload) >= 2 else 1005
                reason = payload[2:].decode("utf-8", "replace")
                self._send(encode_frame(payload[:2], OP_CLOSE))
                self._lost(f"closed by the server ({code} {reason})".strip())
                break
        return latest

    def _remember(self, payload: bytes) -> None:
        try:
            message = json.loads(payload)
        except ValueError:
            return
        if isinstance(message, dict) and message.get("type") not in ("frame", "frames", "channels"):
            self.messages.append(message)
            del self.messages[:-32]

    def poll(self) -> dict[str, float] | None:
        """The newest frame that arrived since the last poll, or None."""
        if self._socket is None:
            return None
        if self._outbox:
            self._send(b"")
        latest = None
        received = 0
        while self._socket is not None and received < MAX_BYTES_PER_POLL:
            try:
                chunk = self._socket.recv(65536)
            except (BlockingIOError, InterruptedError, ssl.SSLWantReadError):
                break
            except OSError as error:
                if error.errno == errno.EAGAIN:
                    break
                self._lost(f"connection lost: {error.strerror or error}")
                break
            if not chunk:
                self._lost("the server closed the connection")
                break
            received += len(chunk)
            weights = self._handle(chunk)
            if weights is not None:
                latest = weights
        return latest

    def close(self) -> None:
        if self._socket is not None:
            try:
                self._socket.send(encode_frame(b"\x03\xe8", OP_CLOSE))
            except OSError:
                pass
            self._socket.close()
            self._socket = None

    @property
    def stats(self) -> dict:
        return dict(self.reader.stats)
