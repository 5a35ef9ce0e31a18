"""The UDP transport: moves already encoded datagrams, nothing else.

:class:`UdpSender` owns one non-blocking, connected UDP socket. A send error
(``ECONNREFUSED`` when nobody listens, ``ENOBUFS``/``EAGAIN`` when the
socket buffer is full, an unreachable network) never raises: it is counted
in :attr:`UdpSender.errors` and logged once per errno. An optional *rate*
limit skips whole frames that come sooner than ``1 / rate`` seconds after
the previous one (counted in :attr:`UdpSender.skipped`), on an injected
:class:`~dam_live.live.clock.Clock`.

The datagrams come from the outputs of :mod:`dam_live.live.outputs` (VMC,
VRChat, Live Link), which encode with the pure codecs of
:mod:`dam_live.wire`; the driver (:class:`~dam_live.live.server.LiveServer`)
keeps one sender per output and stream and hands each sender its frames.
"""

from __future__ import annotations

import errno
import logging
import socket
from collections import Counter
from typing import Sequence

from ..errors import ConfigError
from .clock import Clock, MonotonicClock

__all__ = ["UdpSender"]

logger = logging.getLogger(__name__)

# A frame arriving this fraction of a period early still counts as on time,
# so 60 fps input limited to 30 Hz sends every second frame despite jitter.
_RATE_TOLERANCE = 0.1


class UdpSender:
    """Sends datagrams to one UDP destination; never raises on send errors.

    Parameters
    ----------
    port : int
        Destination port.
    host : str, default "127.0.0.1"
        Destination host name or address (IPv4 or IPv6), resolved once.
    rate : float, optional
        Maximum frames per second; frames sent through :meth:`send_frame`
        sooner than ``1 / rate`` after the previous one are skipped. None
        (default) sends every frame.
    clock : Clock, default MonotonicClock()
        For the rate limit (a ManualClock in tests).
    name : str, default "udp"
        Used in log messages.

    Raises
    ------
    ConfigError
        Bad port or rate, or a host that does not resolve.

    Attributes
    ----------
    sent : int
        Datagrams handed to the kernel.
    bytes_sent : int
    frames : int
        Frames (calls of :meth:`send_frame` not skipped).
    skipped : int
        Frames skipped by the rate limit.
    errors : int
        Datagrams that failed to send; by errno name in :attr:`error_counts`.
    """

    def __init__(
        self,
        *,
        port: int,
        host: str = "127.0.0.1",
        rate: float | None = None,
        clock: Clock | None = None,
        name: str = "udp",
    ) -> None:
        if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
            raise ConfigError(f"{name}: port must be an integer 1-65535, got {port!r}")
        if rate is not None and not (isinstance(rate, (int, float)) and rate > 0):
            raise ConfigError(f"{name}: rate must be a positive number of frames/s, got {rate!r}")
        self.name = name
        self.host = host
        self.port = port
        self.rate = None if rate is None else float(rate)
        self._period = 0.0 if rate is None else 1.0 / float(rate)
        self._clock = clock if clock is not None else MonotonicClock()
        self._next_due: float | None = None
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as error:
            raise ConfigError(f"{name}: cannot resolve host {host!r}: {error}") from None
        family, kind, proto, _, address = infos[0]
        self.address = address
        self._sock = socket.socket(family, kind, proto)
        self._sock.setblocking(False)
        try:
            # Connected: faster sends, and ICMP "port unreachable" comes back
            # as ECONNREFUSED instead of vanishing.
            self._sock.connect(address)
        except OSError as error:
            self._sock.close()
            raise ConfigError(f"{name}: cannot use destination {host}:{port}: {error}") from None
        self.sent = 0
        self.bytes_sent = 0
        self.frames = 0
        self.skipped = 0
        self.errors = 0
        self.error_counts: Counter[str] = Counter()
        self.closed = False

    def _due(self) -> bool:
        if self._period == 0.0:
            return True
        now = self._clock.now()
        if self._next_due is None or now >= self._next_due - _RATE_TOLERANCE * self._period:
            # Keep the long-run rate exact; after a gap, restart from now.
            base = self._next_due if self._next_due is not None else now
            late = now - base >= self._period
            self._next_due = (now if late else base) + self._period
            return True
        return False

    def send(self, datagram: bytes) -> bool:
        """Send one datagram (not rate limited); False if it failed."""
        if self.closed:
            self._count_error("EBADF", "sender is closed")
            return False
        try:
            self._sock.send(datagram)
        except OSError as error:
            code = errno.errorcode.get(error.errno or 0, type(error).__name__)
            self._count_error(code, str(error))
            return False
        self.sent += 1
        self.bytes_sent += len(datagram)
        return True

    def send_frame(self, datagrams: Sequence[bytes]) -> bool:
        """Send the datagrams of one frame, unless the rate limit skips it.

        Returns
        -------
        bool
            True if the frame was due and every datagram went out.
        """
        if self._period and not self._due():
            self.skipped += 1
            return False
        self.frames += 1
        if self.closed:
            for _ in datagrams:
                self._count_error("EBADF", "sender is closed")
            return False
        # send() inlined: this runs for every stream at every tick.
        sock = self._sock
        ok = True
        for datagram in datagrams:
            try:
                sock.send(datagram)
            except OSError as error:
                self._count_error(errno.errorcode.get(error.errno or 0, type(error).__name__), str(error))
                ok = False
                continue
            self.sent += 1
            self.bytes_sent += len(datagram)
        return ok

    def _count_error(self, code: str, detail: str) -> None:
        self.errors += 1
        self.error_counts[code] += 1
        if self.error_counts[code] == 1:
            logger.warning(
                "%s -> %s:%s: send failed (%s: %s); further %s errors are only counted",
                self.name, self.host, self.port, code, detail, code,
            )

    def stats(self) -> dict[str, int]:
        """Counters: sent, bytes, frames, skipped, errors."""
        return {
            "sent": self.sent,
            "bytes": self.bytes_sent,
            "frames": self.frames,
            "skipped": self.skipped,
            "errors": self.errors,
        }

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if not self.closed:
            self.closed = True
            self._sock.close()

    def __enter__(self) -> "UdpSender":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"UdpSender({self.name!r}, {self.host}:{self.port}, rate={self.rate})"
