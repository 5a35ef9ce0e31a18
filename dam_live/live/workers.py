"""``dam-live serve --workers N``: one replica's streams spread over N processes.

One Python process evaluates, encodes and sends its streams on one core.
With ``--workers N`` the command's process becomes a small parent that:

- splits the config's streams over N worker processes (stream *i* of the
  config to worker ``i % N``, so the split is the same on every start);
- binds the WebSocket port and, for each connection, reads (without
  consuming) its HTTP request line, then hands the connection itself to
  the worker that owns the stream its URL names (``?stream=NAME``; without
  one, or for a name no worker has, the first stream's worker, which
  answers as a single server would: the default stream, or 404): the file
  descriptor goes over a Unix socket (SCM_RIGHTS), so frames and messages
  never pass through the parent. At most 64 connections (8 from one
  address) may wait for their request line, each for 5 s; more are
  answered 503, a line over 4 kB 400;
- forwards SIGTERM (drain) and SIGINT (stop) to every worker and exits
  when they have: 0 when all did cleanly. A worker that dies stops the
  others, and the parent exits 1 (a supervisor restarts the replica).

Each worker is a whole server of its streams (:func:`~dam_live.live.server.build_server`):
its own clock, outputs (VMC, VRChat, Live Link, VTube Studio) and
WebSocket server, whose handshake, token and limits every passed
connection meets. Limits are per worker. A connection drives the streams of
its worker: name the stream in the URL (a message for another worker's
stream answers ``unknown_stream``). ``--stdin`` and ``--osc-in`` cannot
be split and are refused with ``--workers``.

The routing is a pure function (:func:`route`) and the split too
(:func:`split_streams`); :class:`WorkerPool` is the parent's driver and
:func:`worker_main` the worker's entry point.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import os
import pickle
import signal
import socket
import sys
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from ..errors import ConfigError, DamLiveError
from .config import ServeConfig

__all__ = ["WorkerJob", "WorkerPool", "route", "split_streams", "worker_main"]

logger = logging.getLogger(__name__)

#: The longest HTTP request line the parent reads to route a connection.
MAX_REQUEST_LINE = 4096
#: Seconds a new connection has to send its request line.
HEAD_TIMEOUT = 5.0
#: Connections at once whose request line the parent is still waiting for ...
MAX_PENDING = 64
#: ... and from one address (so one host cannot take them all).
MAX_PENDING_PER_ADDRESS = 8
#: Seconds a worker has to start (loading the model; numba's cache may be cold).
START_TIMEOUT = 300.0


@dataclasses.dataclass
class WorkerJob:
    """What one worker process runs: its share of the config and how to stop."""

    index: int
    config: ServeConfig
    instance: str
    drain_timeout: float
    duration: float | None = None
    #: The other workers' streams: name -> worker ("w1"), for unknown_stream's message.
    elsewhere: dict[str, str] = dataclasses.field(default_factory=dict)


def split_streams(config: ServeConfig, workers: int) -> list[ServeConfig]:
    """The config of each of *workers* workers: stream i of *config* goes to
    worker ``i % workers``; each keeps the fps, lookahead, token and limits,
    and has a WebSocket server on an ephemeral loopback port (which the
    parent's passed connections use; it is never advertised).

    Raises
    ------
    ConfigError
        Fewer streams than workers, an input that cannot be split (stdin,
        OSC), or no WebSocket server to route.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"--workers must be a positive whole number, got {workers!r}")
    if config.ws is None:
        raise ConfigError("--workers routes WebSocket connections: give --ws HOST:PORT (or a \"ws\" in the config)")
    if config.osc_in is not None:
        raise ConfigError("--workers cannot split OSC input (--osc-in) over processes: use the WebSocket, or one process")
    if workers > len(config.streams):
        raise ConfigError(
            f"--workers {workers} but the config has {len(config.streams)} stream(s): a worker serves whole streams, "
            f"so use at most {len(config.streams)} (streams are listed in --config)"
        )
    plans = []
    for index in range(workers):
        plan = dataclasses.replace(
            config, streams=list(config.streams[index::workers]), ws=("127.0.0.1", 0), osc_in=None,
            limits=dict(config.limits),
        )
        plans.append(plan)
    return plans


def route(request_line: bytes, owners: dict[str, int], default: int = 0) -> int:
    """The worker of a connection from its HTTP request line
    (``GET /?stream=NAME HTTP/1.1``): the owner of the stream it names,
    else *default* (a missing or unknown name, a health check, a line that
    does not parse: that worker answers it as a single server would)."""
    parts = request_line.decode("latin-1").split()
    if len(parts) < 2:
        return default
    streams = parse_qs(urlsplit(parts[1]).query).get("stream")
    if not streams:
        return default
    return owners.get(streams[0], default)


_BAD_REQUEST = b"HTTP/1.1 400 Bad Request\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"
_BUSY = b"HTTP/1.1 503 Service Unavailable\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"


class WorkerPool:
    """The parent of ``serve --workers``: the listening socket, the routing
    and the worker processes (see the module docstring).

    Parameters
    ----------
    config : ServeConfig
        The whole config (all streams; ``ws`` is the address to bind).
    workers : int
        Worker processes (at most one per stream).
    instance : str
        The replica's name; worker i's welcomes say ``"{instance}/w{i}"``.
    drain_timeout : float
        Each worker's drain limit on SIGTERM (seconds).
    duration : float, optional
        Each worker stops after this many seconds.
    head_timeout : float, default HEAD_TIMEOUT
        Seconds a connection has to send its request line.
    max_pending : int, default MAX_PENDING
        Connections waiting for their request line at once; more are
        answered 503 (they cannot hold the others out for long: see
        *head_timeout*).
    max_pending_per_address : int, default MAX_PENDING_PER_ADDRESS
        The same, from one address: one host cannot take every place.
    """

    def __init__(
        self,
        config: ServeConfig,
        *,
        workers: int,
        instance: str,
        drain_timeout: float,
        duration: float | None = None,
        head_timeout: float = HEAD_TIMEOUT,
        max_pending: int = MAX_PENDING,
        max_pending_per_address: int = MAX_PENDING_PER_ADDRESS,
    ) -> None:
        if not hasattr(socket, "send_fds") or not hasattr(socket, "AF_UNIX"):
            raise ConfigError("--workers passes connections over Unix sockets: not available on this platform")
        self.plans = split_streams(config, workers)
        self.address = config.ws
        self.instance = instance
        self.drain_timeout = drain_timeout
        self.duration = duration
        self.head_timeout = head_timeout
        self.max_pending = max_pending
        self.max_pending_per_address = max_pending_per_address
        self._pending_of: dict[Any, int] = {}  # address -> connections waiting for their line
        self._address_of: dict[socket.socket, Any] = {}
        self.owners = {s.name: i for i, plan in enumerate(self.plans) for s in plan.streams}
        self.processes: list[Any] = []
        self.exit_codes: list[int | None] = []
        self.routed = [0] * workers
        self.dropped = 0
        self.stopping = False
        self.draining = False
        self._controls: list[socket.socket] = []
        self._listen: socket.socket | None = None
        self._pending: dict[socket.socket, asyncio.TimerHandle] = {}
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def port(self) -> int:
        return self._listen.getsockname()[1] if self._listen is not None else 0

    @property
    def url(self) -> str:
        host = self.address[0]
        return f"ws://{f'[{host}]' if ':' in host else host}:{self.port}/"

    # -- life cycle -----------------------------------------------------------------
    async def start(self) -> None:
        """Bind, start the workers and wait until each is serving.

        Raises
        ------
        OSError
            The port cannot be bound.
        ConfigError
            A worker did not start (its own error is on stderr above).
        """
        self._loop = asyncio.get_running_loop()
        host, port = self.address
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._listen = socket.create_server((host, port), family=family, backlog=1024)
        self._listen.setblocking(False)
        root = str(Path(__file__).resolve().parents[2])  # the folder holding dam_live
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))
        for index, plan in enumerate(self.plans):
            ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            elsewhere = {name: f"w{w}" for name, w in self.owners.items() if w != index}
            job = WorkerJob(index, plan, f"{self.instance}/w{index}", self.drain_timeout, self.duration, elsewhere)
            process = await asyncio.create_subprocess_exec(
                sys.executable, "-c", "from dam_live.live.workers import worker_main; worker_main()",
                str(theirs.fileno()), stdin=asyncio.subprocess.PIPE, pass_fds=(theirs.fileno(),), env=env,
            )  # fmt: skip
            theirs.close()
            process.stdin.write(pickle.dumps(job))
            await process.stdin.drain()
            process.stdin.close()
            ours.setblocking(False)
            self.processes.append(process)
            self._controls.append(ours)
        for index, control in enumerate(self._controls):
            try:
                ready = await asyncio.wait_for(self._loop.sock_recv(control, 16), START_TIMEOUT)
            except asyncio.TimeoutError:
                ready = b""
            if ready != b"ready":
                self.stop()
                code = await self.processes[index].wait()
                raise ConfigError(f"worker {index} did not start (exit code {code}): its error is above")
        self._loop.add_reader(self._listen, self._accept)

    async def run(self) -> int:
        """Wait for the workers to end; 0 when every one ended cleanly. A
        worker that ends while the others run stops them (status 1)."""
        waits = {asyncio.ensure_future(p.wait()): i for i, p in enumerate(self.processes)}
        self.exit_codes = [None] * len(self.processes)
        pending = set(waits)
        failed = False
        while pending:
            done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                index = waits[task]
                self.exit_codes[index] = task.result()
                if not self.stopping and not self.draining and self.duration is None:
                    logger.error("worker %d ended (exit code %s): stopping the others", index, task.result())
                    failed = True
                    self.stop()
                elif task.result() != 0:
                    failed = True
        return 1 if failed else 0

    def stop(self) -> None:
        """SIGINT to every worker: stop at once (safe from a signal handler)."""
        self.stopping = True
        self._signal(signal.SIGINT)

    def drain(self) -> None:
        """SIGTERM to every worker: each drains (see :meth:`LiveServer.drain`);
        a second call stops at once. Connections are still routed (the
        workers answer them 503, and ``/readyz`` 503)."""
        if self.draining:
            self.stop()
            return
        self.draining = True
        self._signal(signal.SIGTERM)

    def _signal(self, number: int) -> None:
        for process in self.processes:
            if process.returncode is None:
                try:
                    process.send_signal(number)
                except ProcessLookupError:
                    pass

    async def close(self) -> None:
        """Stop accepting, close what is pending, and wait for the workers."""
        if self._listen is not None and self._loop is not None:
            self._loop.remove_reader(self._listen)
            self._listen.close()
        for conn in list(self._pending):
            self._drop(conn)
        for control in self._controls:
            control.close()
        for process in self.processes:
            if process.returncode is None:
                try:
                    await asyncio.wait_for(process.wait(), self.drain_timeout + 10.0)
                except asyncio.TimeoutError:
                    process.kill()
                    await process.wait()

    def stats(self) -> dict:
        return {"routed": list(self.routed), "dropped": self.dropped, "exit_codes": list(self.exit_codes)}

    # -- routing ----------------------------------------------------------------------
    def _accept(self) -> None:
        for _ in range(64):  # a burst at a time: the loop stays responsive
            try:
                conn, peer = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as error:  # out of file descriptors, ...
                logger.warning("accept failed: %s", error)
                return
            address = peer[0] if isinstance(peer, tuple) else peer
            if (len(self._pending) >= self.max_pending
                    or self._pending_of.get(address, 0) >= self.max_pending_per_address):
                self.dropped += 1
                self._answer(conn, _BUSY)
                continue
            conn.setblocking(False)
            self._address_of[conn] = address
            self._pending_of[address] = self._pending_of.get(address, 0) + 1
            self._pending[conn] = self._loop.call_later(self.head_timeout, self._expire, conn)
            self._loop.add_reader(conn, self._peek, conn)

    def _peek(self, conn: socket.socket) -> None:
        self._loop.remove_reader(conn)
        try:
            head = conn.recv(MAX_REQUEST_LINE, socket.MSG_PEEK)
        except (BlockingIOError, InterruptedError):
            self._loop.add_reader(conn, self._peek, conn)
            return
        except OSError:
            self._drop(conn)
            return
        if not head:  # closed before a request
            self._drop(conn)
            return
        end = head.find(b"\n")
        if end < 0:
            if len(head) >= MAX_REQUEST_LINE:
                self._drop(conn, _BAD_REQUEST)
                return
            # Part of a line: the data stays unread, so a level-triggered
            # reader would fire at once again. Look again shortly.
            self._loop.call_later(0.02, self._rewatch, conn)
            return
        worker = route(head[:end], self.owners)
        self._forget(conn)
        try:
            socket.send_fds(self._controls[worker], [b"c"], [conn.fileno()])
            self.routed[worker] += 1
        except OSError as error:  # the worker's queue is full, or it has gone
            self.dropped += 1
            logger.warning("worker %d did not take a connection: %s", worker, error)
            self._answer(conn, _BUSY)
            return
        conn.close()

    def _rewatch(self, conn: socket.socket) -> None:
        if conn in self._pending:
            self._loop.add_reader(conn, self._peek, conn)

    def _expire(self, conn: socket.socket) -> None:
        if conn in self._pending:
            self.dropped += 1
            self._drop(conn)

    def _forget(self, conn: socket.socket) -> None:
        """conn no longer waits for its request line."""
        handle = self._pending.pop(conn, None)
        if handle is not None:
            handle.cancel()
        address = self._address_of.pop(conn, None)
        if address is not None:
            left = self._pending_of.pop(address, 1) - 1
            if left > 0:
                self._pending_of[address] = left

    def _drop(self, conn: socket.socket, answer: bytes | None = None) -> None:
        self._forget(conn)
        if self._loop is not None:
            self._loop.remove_reader(conn)
        if answer is not None:
            self._answer(conn, answer)
        else:
            conn.close()

    @staticmethod
    def _answer(conn: socket.socket, answer: bytes) -> None:
        try:
            conn.setblocking(False)
            conn.send(answer)
        except OSError:
            pass
        conn.close()


# -- the worker ---------------------------------------------------------------------------
def worker_main() -> None:
    """A worker process: its :class:`WorkerJob` pickled on stdin (from its
    parent only), the control socket's descriptor as the argument."""
    control = socket.socket(fileno=int(sys.argv[1]))
    job = pickle.load(sys.stdin.buffer)
    logging.basicConfig(level=logging.WARNING, format=f"dam-live serve [w{job.index}] %(levelname)s %(message)s")
    try:
        code = asyncio.run(_worker(job, control))
    except DamLiveError as error:  # a model file that does not load, a port that does not open, ...
        print(f"dam-live serve [w{job.index}]: error: {error}", file=sys.stderr, flush=True)
        code = 2
    sys.exit(code)


async def _worker(job: WorkerJob, control: socket.socket) -> int:
    import json

    from .clock import MonotonicClock
    from .server import build_server, freeze_heap

    server = build_server(job.config, clock=MonotonicClock())
    server.ws.instance = job.instance
    server.runner.elsewhere = dict(job.elsewhere)
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGINT, server.stop)
    loop.add_signal_handler(signal.SIGTERM, lambda: server.drain(job.drain_timeout))
    try:
        await server.start()
    except OSError as error:
        await server.close()
        raise ConfigError(f"cannot open a socket: {error.strerror or error}") from None
    adopting: set[asyncio.Task] = set()

    def adopted(task: asyncio.Task) -> None:
        adopting.discard(task)
        if not task.cancelled() and task.exception() is not None:
            logger.error("could not take a connection: %s", task.exception())

    def on_control() -> None:
        try:
            message, fds, _, _ = socket.recv_fds(control, 64, 16)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            message, fds = b"", []
        for fd in fds:
            task = loop.create_task(server.ws.adopt(socket.socket(fileno=fd)))
            adopting.add(task)
            task.add_done_callback(adopted)
        if not message and not fds:  # the parent has gone: so does the worker
            loop.remove_reader(control)
            server.stop()

    freeze_heap()  # as serve does: full garbage collections skip what start-up made
    control.sendall(b"ready")
    control.setblocking(False)
    loop.add_reader(control, on_control)
    try:
        await server.run(duration=job.duration)
    finally:
        loop.remove_reader(control)
        await server.close()
        how = "drained" if server.draining else "stopped"
        print(f"dam-live serve [w{job.index}]: {how} {json.dumps(server.summary())}", file=sys.stderr, flush=True)
    return 0
