"""The asyncio driver of the live runner, and the one way to build a server.

Layers, from the wire up:

- :mod:`dam_live.wire` -- pure codecs (bytes and text, no state).
- :mod:`dam_live.live.outputs` -- outputs: frames in, payloads out (no sockets).
- :mod:`dam_live.live.runner` -- :class:`~dam_live.live.runner.LiveRunner`,
  the sans-I/O core: messages and "now" in, replies and
  ``(output, payload)`` pairs out.
- transports that only move bytes: :class:`~dam_live.live.udp.UdpSender`,
  the WebSocket :class:`~dam_live.live.websocket.FrameServer`, and the
  inputs of :mod:`dam_live.live.inputs` (stdin, OSC).
- this module: :class:`LiveServer` owns the clock and the transports, and
  delivers what the runner emits; :func:`build_server` assembles a server
  from a :class:`~dam_live.live.config.ServeConfig` (``dam-live serve``,
  ``dam-live say`` and the live benchmark all use it).

Call order::

    server = build_server(config, clock=MonotonicClock())  # nothing is open yet
    await server.start()   # warm-up, UDP sockets, WebSocket server, inputs
    await server.run()     # every tick: step, emit, deliver; until stop()
    await server.close()

Every tick, :meth:`LiveServer.tick` steps the runner, tells the WebSocket
outputs which frame formats the clients read, and hands each payload of
:meth:`~dam_live.live.runner.LiveRunner.emit` to its transport
(:meth:`LiveServer.deliver`): :class:`~dam_live.live.outputs.Datagrams` to
the :class:`~dam_live.live.udp.UdpSender` of that output and stream (UDP
errors are counted by the sender, never raised), WebSocket payloads to the
FrameServer, text lines to the console. A delivery that raises is reported
to the runner (:meth:`~dam_live.live.runner.LiveRunner.output_failed`:
logged once, counted) and the other payloads still go out. The
transports' counters appear, per output, in the runner's ``stats()``.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import math
import os
import sys
import time
from collections import Counter, deque
from typing import IO, Any, Iterable, Mapping, Sequence

import numpy as np

from .. import kernels
from ..errors import ConfigError
from ..model import load_default_model, load_model
from ..wire.messages import Message
from .clock import DEFAULT_FPS, PRECISE_TAIL, Clock, MonotonicClock
from .config import DEFAULT_DRAIN_TIMEOUT, OutputConfig, ServeConfig, is_loopback
from .inputs import OscInSource, StdinSource
from .outputs import (
    Datagrams,
    LiveLinkOutput,
    TextLine,
    UdpOutput,
    VmcOutput,
    VRChatOutput,
    VtsOutput,
    VtsParams,
    WebSocketOutput,
    WsChannels,
    WsFrame,
    WsMessage,
)
from .runner import DEFAULT_LOOKAHEAD, LiveRunner, StreamSpec, TickFrames
from .udp import UdpSender
from .vts import TokenStore, VtsClient
from .websocket import FrameServer

__all__ = ["LiveServer", "build_server", "build_stream_specs", "build_output", "make_frame_server", "freeze_heap"]


def freeze_heap() -> None:
    """Put every object made so far out of the garbage collector's reach
    (``gc.collect()`` then ``gc.freeze()``), for a process that is about to
    serve for a long time: the modules, numba's compiled code, the models
    and the server's own structures are never garbage, and a full
    collection walked them all each time (tens of milliseconds without a
    frame, every few seconds under load). The commands that run a server
    (``serve``, its workers, ``listen``) call it once the server has
    started; a program that embeds a server may, since objects frozen here
    are never freed even if they become garbage later.
    """
    gc.collect()
    gc.freeze()


#: Seconds before a tick is due from which inbound WebSocket messages wait for it.
TICK_MARGIN = 0.002

#: Seconds added to the recent ticks' longest preparation (times
#: :data:`PREPARE_FACTOR`) to get how early a tick's frames are prepared.
PREPARE_SLACK = 0.0003
PREPARE_FACTOR = 1.25
#: Ticks whose preparation time sets how early the next is prepared.
PREPARE_WINDOW = 64

logger = logging.getLogger(__name__)

#: Config limits that are the runner's (the others are the WebSocket server's).
_RUNNER_LIMITS = ("max_message_bytes", "events_per_second", "max_events", "max_audio_streams", "audio_rate")


class _Unreachable:
    """Stands for a UDP sender that could not be opened: every frame fails."""

    def __init__(self, error: Exception) -> None:
        self.message = str(error)

    def send_frame(self, datagrams: Sequence[bytes]) -> bool:
        raise ConfigError(self.message)

    def stats(self) -> dict:
        return {}

    def close(self) -> None:
        pass


def _sum_stats(items: Iterable[dict]) -> dict:
    total: Counter = Counter()
    for item in items:
        total.update(item)
    return dict(total)


class LiveServer:
    """Runs a :class:`~dam_live.live.runner.LiveRunner` in real time and owns its transports.

    Parameters
    ----------
    runner : LiveRunner
    clock : Clock, default MonotonicClock()
        Must be the clock whose time ``runner.t0`` was taken from.
    ws : FrameServer, optional
        WebSocket server; its ``on_message`` hook is set to the runner, and
        the payloads of the runner's :class:`~dam_live.live.outputs.WebSocketOutput`
        go to it (without it they are dropped).
    sources : list, optional
        Input sources from :mod:`dam_live.live.inputs` (stdin, OSC); each
        has ``async start(handler)`` and ``async stop()``.
    on_tick : callable, optional
        ``on_tick(result: TickFrames)`` after each delivered tick (progress
        display, feeding phonemes, tests).
    text_out : text file, optional
        Where :class:`~dam_live.live.outputs.TextLine` payloads go (default
        sys.stdout).
    prepare_ahead : bool, optional
        Under :meth:`run`, compute and encode each tick's frames shortly
        before it is due and hand them to the transports at the due time, so
        that they leave on time however long the tick's work takes (up to
        half a frame period). How early is learnt from the latest
        :data:`PREPARE_WINDOW` ticks: their longest preparation times
        :data:`PREPARE_FACTOR`, plus :data:`PREPARE_SLACK` (about 1 ms with
        one stream). A message that arrives in between counts toward the
        next tick, as if it had come that much later. Default: on with a
        clock that can wait without yielding (``block_until``, as
        :class:`~dam_live.live.clock.MonotonicClock`), off otherwise (a
        ManualClock in tests: each tick is computed when it is due).

    Call order: ``await server.start()``, then ``await server.run(...)``
    (returns when stopped), then ``await server.close()``; or ``async with``
    around ``run``. :meth:`tick` and :meth:`deliver` also work without
    :meth:`start` (UDP senders then open on first use): tests drive a
    server that way on a ManualClock.
    """

    def __init__(
        self,
        runner: LiveRunner,
        *,
        clock: Clock | None = None,
        ws: Any = None,
        sources: Sequence[Any] = (),
        on_tick: Any = None,
        text_out: IO[str] | None = None,
        prepare_ahead: bool | None = None,
    ) -> None:
        self.runner = runner
        self.clock = clock if clock is not None else MonotonicClock()
        can_block = callable(getattr(self.clock, "block_until", None))
        if prepare_ahead and not can_block:
            raise ConfigError(f"prepare_ahead needs a clock with block_until (MonotonicClock), not {type(self.clock).__name__}")
        self.prepare_ahead = can_block if prepare_ahead is None else bool(prepare_ahead)
        #: Seconds before its due time that the next tick is prepared (0: when due).
        self.ahead = min(0.5 / runner.fps, PREPARE_SLACK + 0.001) if self.prepare_ahead else 0.0
        self._prepare_seconds: deque = deque(maxlen=PREPARE_WINDOW)
        self._holding = False  # a prepared tick waits for its due time
        self.ws = ws
        self.sources = list(sources)
        self.on_tick = on_tick
        self.text_out = text_out
        outputs = runner.outputs()
        #: The runner's WebSocket outputs (their payloads go to *ws*).
        self.ws_outputs = [o for o in outputs if isinstance(o, WebSocketOutput)]
        self._udp_outputs = [o for o in outputs if isinstance(o, UdpOutput)]
        self._udp: dict[tuple[Any, str], Any] = {}
        #: One VTube Studio connection per VtsOutput, opened at its first frame.
        self._vts: dict[Any, VtsClient] = {}
        self.vts_tokens: TokenStore | None = None  # default: the per-user file
        self._senders_of: dict[Any, list] = {}
        runner.transport_stats = self.transport_stats
        self._stopping = False
        self._drain_deadline: float | None = None
        self._wake: asyncio.Event | None = None
        self._next_tick: asyncio.Future | None = None  # done when the next tick has run (while run() runs)
        #: Seconds of work (step, emit, delivery, on_tick) of the latest
        #: ticks: wall clock, and CPU time of the loop's thread (what other
        #: processes on the machine cannot inflate).
        self.tick_seconds: deque = deque(maxlen=4096)
        self.tick_cpu_seconds: deque = deque(maxlen=4096)
        #: Seconds from each of the latest ticks being due to its payloads
        #: handed to the transports (UDP datagrams sent; WebSocket messages queued).
        self.wire_seconds: deque = deque(maxlen=4096)
        #: CPU seconds of each of the latest ticks' stages, as (step, emit,
        #: deliver): the model (evaluate, speed limit, retarget), the codecs,
        #: the transports (UDP sends, WebSocket writes). Where a tick's work goes.
        self.stage_cpu_seconds: deque = deque(maxlen=4096)

    # -- inbound ------------------------------------------------------------------
    def handle(self, data: str | bytes | Message, client: Any = "local", stream: str | None = None) -> list[str]:
        """Inbound hook for every transport: a message in, replies out
        (*stream*: where text messages without ``"stream"`` go)."""
        now = self.clock.now()
        if isinstance(data, (str, bytes, bytearray, memoryview)):
            return self.runner.handle_text(data, now=now, client=client, stream=stream)
        return self.runner.handle_message(data, now=now, client=client)

    def _inbound_gate(self) -> Any:
        """What an inbound WebSocket message waits for before it is handled:
        the next tick, when one is due (within :data:`TICK_MARGIN`), so that
        a burst of messages, all ready at once, cannot hold a frame back;
        None (go ahead) otherwise, or when :meth:`run` is not running."""
        if self._next_tick is None or self._next_tick.done():
            return None
        if not self._holding and self.clock.now() < self.runner.next_due() - self.ahead - TICK_MARGIN:
            return None
        return self._next_tick

    # -- outbound -----------------------------------------------------------------
    def tick(self, now: float | None = None) -> TickFrames | None:
        """Step the runner at *now* (default: the clock's) and deliver the
        tick's payloads; None if no tick was due."""
        runner = self.runner
        cpu_started = time.thread_time()
        result = runner.step(self.clock.now() if now is None else now)
        if result is None:
            return None
        stepped = time.thread_time()
        self._use_formats()
        pairs = runner.emit(result)
        emitted = time.thread_time()
        self.deliver(pairs)
        self.stage_cpu_seconds.append((stepped - cpu_started, emitted - stepped, time.thread_time() - emitted))
        return result

    def _use_formats(self) -> None:
        # Only the frame formats some WebSocket client asked for are encoded.
        if self.ws_outputs:
            formats = self.ws.formats_in_use() if self.ws is not None else frozenset()
            for output in self.ws_outputs:
                output.formats = formats

    async def _tick_ahead(self, now: float) -> tuple[TickFrames | None, float]:
        """Under ``prepare_ahead``: once within :attr:`ahead` of the next
        tick, step and encode it, wait for its due time, deliver it. Returns
        the tick (None if not yet) and the seconds spent waiting."""
        runner = self.runner
        due = runner.next_due()
        if now < due - self.ahead:
            return None, 0.0
        started, cpu_started = time.perf_counter(), time.thread_time()
        result = runner.step(max(now, due))
        if result is None:
            return None, 0.0
        stepped = time.thread_time()
        self._use_formats()
        pairs = runner.emit(result)
        emitted = time.thread_time()
        self._prepare_seconds.append(time.perf_counter() - started)
        self.ahead = min(0.5 / runner.fps, PREPARE_SLACK + PREPARE_FACTOR * max(self._prepare_seconds))
        waited = 0.0
        due = result.tick.time
        rest = due - self.clock.now()
        if rest > 0:
            began = time.perf_counter()
            self._holding = True
            try:
                if rest <= PRECISE_TAIL:  # nothing else may run: it would make the frames late
                    self.clock.block_until(due)
                else:
                    await self.clock.sleep_until(due)
            finally:
                self._holding = False
            waited = time.perf_counter() - began
        delivering = time.thread_time()
        self.deliver(pairs)
        self.wire_seconds.append(max(0.0, self.clock.now() - due))
        self.stage_cpu_seconds.append((stepped - cpu_started, emitted - stepped, time.thread_time() - delivering))
        return result, waited

    def deliver(self, pairs: Iterable[tuple[Any, Any]]) -> None:
        """Hand each ``(output, payload)`` to its transport (see the module
        docstring); a delivery that raises is reported to the runner."""
        ws = self.ws
        udp = self._udp
        wrote = False
        for output, payload in pairs:
            try:
                kind = payload.__class__
                if kind is Datagrams:
                    sender = udp.get((output, payload.stream))
                    if sender is None:
                        sender = self._open_udp(output, payload.stream, lazily=True)
                    sender.send_frame(payload.datagrams)
                elif kind is WsFrame:
                    if ws is not None:
                        ws.publish(json_text=payload.json_text, binary=payload.binary)
                elif kind is WsMessage:
                    if ws is not None:
                        ws.broadcast_message(payload.text)
                elif kind is WsChannels:
                    if ws is not None:
                        ws.set_channels_message(payload.text)
                elif kind is TextLine:
                    (self.text_out or sys.stdout).write(payload.text + "\n")
                    wrote = True
                elif kind is VtsParams:
                    client = self._vts.get(output)
                    if client is None:
                        client = self._vts[output] = VtsClient(host=output.host, port=output.port,
                                                               tokens=self.vts_tokens)
                    client.update(payload.values)
                else:
                    raise TypeError(f"no transport for {kind.__name__} payloads")
            except Exception as error:  # one failing output must not stop the others
                self.runner.output_failed(output, error)
        if wrote:
            try:
                (self.text_out or sys.stdout).flush()
            except (OSError, ValueError):
                pass

    def send_audio(
        self, stream: str, samples: np.ndarray, *, t: float, rate: int, encoding: str = "pcm_s16le"
    ) -> int:
        """Send a sound to the WebSocket clients as ``audio`` messages, heard
        from frame time *t* (see :meth:`WebSocketOutput.send_audio
        <dam_live.live.outputs.WebSocketOutput.send_audio>`; chunks of at most
        :data:`~dam_live.wire.frames.DEFAULT_AUDIO_CHUNK_BYTES` sample bytes).

        Returns
        -------
        int
            Audio messages handed to the WebSocket server (0 without one).

        Raises
        ------
        ProtocolError
            Bad samples or format.
        """
        if self.ws is None:
            return 0
        count = 0
        for output in self.ws_outputs:
            if stream not in output.streams:
                continue
            before = output.audio_messages
            payloads = output.send_audio(stream, samples, t=t, rate=rate, encoding=encoding)
            count += output.audio_messages - before
            self.deliver([(output, payload) for payload in payloads])
        return count

    def _open_udp(self, output: UdpOutput, stream: str, *, lazily: bool = False) -> Any:
        try:
            sender: Any = UdpSender(host=output.host, port=output.port, rate=output.rate, clock=self.clock,
                                    name=output.kind)
        except ConfigError as error:
            if not lazily:
                raise
            sender = _Unreachable(error)  # counted as a failure at every frame, resolved once
        self._udp[(output, stream)] = sender
        self._senders_of.setdefault(output, []).append(sender)
        return sender

    def transport_stats(self, output: Any) -> dict:
        """Counters of the transports *output*'s payloads go through: its
        UDP senders' (summed) or the WebSocket server's."""
        if isinstance(output, WebSocketOutput):
            return dict(self.ws.stats()) if self.ws is not None else {}
        if isinstance(output, VtsOutput):
            return self._vts[output].snapshot() if output in self._vts else {}
        senders = self._senders_of.get(output)
        return _sum_stats(s.stats() for s in senders) if senders else {}

    # -- life cycle ---------------------------------------------------------------
    async def start(self) -> None:
        """Open the transports: UDP senders, the WebSocket server, the sources.

        Raises
        ------
        ConfigError
            A UDP destination that does not resolve.
        OSError
            A socket that cannot be bound.
        """
        kernels.warm_up()  # compile before the first tick, not during it
        for output in self._udp_outputs:
            for stream in output.streams:
                if (output, stream) not in self._udp:
                    self._open_udp(output, stream)
        if self.ws is not None:
            # The runner's event budget is per address, like the transport's:
            # a reconnect, or a second connection, gets no fresh burst.
            self.ws.on_message = lambda client_id, text: self.handle(
                text, f"ws:{self.ws.client_address(client_id)}", self.ws.client_stream(client_id)
            )
            if self.ws.streams is None:
                self.ws.streams = tuple(self.runner.by_name)  # ?stream= must name one of them
            self.ws.hook_parses = True  # the runner parses each message once, after its budget
            self.ws.inbound_gate = self._inbound_gate
            await self.ws.start()
            self.deliver([(output, payload) for output in self.ws_outputs for payload in output.control()])
        for source in self.sources:
            await source.start(self.handle)

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current tick (safe from signal handlers)."""
        self._stopping = True
        if self._wake is not None:
            self._wake.set()

    def drain(self, timeout: float = DEFAULT_DRAIN_TIMEOUT) -> None:
        """End gracefully, as a replica behind a load balancer should (safe
        from signal handlers; ``serve`` calls it on SIGTERM).

        New WebSocket connections are refused (HTTP 503; ``/readyz`` answers
        503, so the balancer stops sending any) while :meth:`run` goes on
        ticking until every stream has shown the speech it was given
        (:meth:`LiveRunner.speaking`), or *timeout* seconds; then the
        WebSocket clients are closed with code 1012 (reconnect: to another
        replica) and :meth:`run` returns. A second call stops at once.
        """
        if self._drain_deadline is not None:
            self.stop()
            return
        if not (math.isfinite(timeout) and timeout >= 0):
            raise ConfigError(f"drain timeout must be >= 0 seconds, got {timeout!r}")
        self._drain_deadline = self.clock.now() + timeout
        if self.ws is not None:
            self.ws.drain()
        logger.info("draining: no new connections; finishing what the streams have to say (at most %g s)", timeout)
        if self._wake is not None:
            self._wake.set()

    @property
    def draining(self) -> bool:
        """:meth:`drain` was called."""
        return self._drain_deadline is not None

    async def _drained(self, now: float) -> bool:
        """While draining: True once the streams are done (or the time is up)
        and the WebSocket clients were told to reconnect elsewhere."""
        speaking = self.runner.speaking(now)
        if speaking and now < self._drain_deadline:
            return False
        if speaking:
            logger.warning("drain timeout: streams %s were still speaking", ", ".join(speaking))
        if self.ws is not None:
            await self.ws.close_clients()
        return True

    async def run(self, *, duration: float | None = None, until: Any = None) -> None:
        """Tick until :meth:`stop`, *duration* seconds of clock time,
        ``until()`` returns True (checked every tick), or a :meth:`drain` ends."""
        self._wake = asyncio.Event()
        loop = asyncio.get_running_loop()
        self._next_tick = loop.create_future()
        end = None if duration is None else self.clock.now() + duration
        runner = self.runner
        try:
            while not self._stopping:
                now = self.clock.now()
                if end is not None and now >= end:
                    break
                started = time.perf_counter()
                cpu_started = time.thread_time()
                if self.prepare_ahead:
                    result, waited = await self._tick_ahead(now)
                else:
                    result, waited = self.tick(now), 0.0
                    if result is not None:
                        self.wire_seconds.append(result.tick.late + (time.perf_counter() - started))
                if result is not None:
                    ticked, self._next_tick = self._next_tick, loop.create_future()
                    ticked.set_result(None)  # the inbound messages that waited for this tick go on
                    if self.on_tick is not None:
                        try:
                            self.on_tick(result)
                        except Exception:
                            logger.exception("on_tick callback failed")
                    self.tick_seconds.append(time.perf_counter() - started - waited)
                    self.tick_cpu_seconds.append(time.thread_time() - cpu_started)
                    if until is not None and until():
                        break
                if self._drain_deadline is not None and await self._drained(now):
                    break
                deadline = runner.next_due() - self.ahead
                if end is not None:
                    deadline = min(deadline, end)
                sleeper = asyncio.ensure_future(self.clock.sleep_until(deadline))
                waker = asyncio.ensure_future(self._wake.wait())
                await asyncio.wait({sleeper, waker}, return_when=asyncio.FIRST_COMPLETED)
                for task in (sleeper, waker):
                    task.cancel()
        finally:
            self._wake = None
            waiting, self._next_tick = self._next_tick, None
            if waiting is not None and not waiting.done():
                waiting.set_result(None)

    async def close(self) -> None:
        """Stop the sources and the WebSocket server, close the UDP senders
        (their counters stay readable)."""
        for source in self.sources:
            try:
                await source.stop()
            except Exception:
                logger.exception("stopping a source failed")
        if self.ws is not None:
            await self.ws.stop()
        for sender in self._udp.values():
            sender.close()
        for client in self._vts.values():
            await client.close()

    def summary(self) -> dict:
        """The one-line account ``serve`` prints when it ends: ticks, skipped
        ticks, messages, events, rejected messages and errors."""
        stats = self.runner.stats()
        return {
            "ticks": stats["clock"]["ticks"],
            "skipped": stats["clock"]["skipped"],
            "messages": stats["counters"].get("messages", 0),
            "events": stats["counters"].get("events", 0),
            "rejected": stats["counters"].get("rejected", 0),
            "errors": stats["errors"],
        }

    async def __aenter__(self) -> "LiveServer":
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


# -- building a server from a config ---------------------------------------------------
def make_frame_server(
    host: str,
    port: int,
    *,
    token: str | None = None,
    limits: Mapping[str, float] | None = None,
    clock: Clock | None = None,
) -> FrameServer:
    """The WebSocket :class:`~dam_live.live.websocket.FrameServer` of a config.

    *limits* keys: ``max_message_bytes`` (65536), ``max_clients`` (8),
    ``messages_per_second`` (100). Warns when binding beyond loopback
    without a token. Nothing is bound until its ``start()``.
    """
    limits = limits or {}
    if not is_loopback(host) and token is None:
        logger.warning(
            "WebSocket server on %s without a token: anyone who can reach it can drive the avatar "
            "(use --token or bind 127.0.0.1)", host,
        )
    rate = float(limits.get("messages_per_second", 100.0))
    return FrameServer(
        host=host,
        port=port,
        token=token,
        max_message_size=int(limits.get("max_message_bytes", 65536)),
        max_clients=int(limits.get("max_clients", 8)),
        inbound_rate=rate,
        inbound_burst=max(rate, 1.0),
        clock=clock,
    )


def build_output(config: OutputConfig, *, fps: float = DEFAULT_FPS) -> Any:
    """The output object for one output config."""
    options = config.options
    if config.type == "vmc":
        return VmcOutput(host=config.host, port=config.port, bundled=options.get("bundled", True),
                         max_datagram=options.get("max_datagram"),
                         target=options.get("retarget"))
    if config.type == "vrchat":
        return VRChatOutput(host=config.host, port=config.port, prefix=options.get("prefix", "FT/v2/"),
                            target=options.get("retarget", "vrchat"))
    if config.type == "livelink":
        return LiveLinkOutput(host=config.host, port=config.port, subject=options.get("subject"), fps=int(round(fps)))
    if config.type == "vts":
        return VtsOutput(host=config.host, port=None if options.get("discover") else config.port,
                         custom=options.get("custom", False))
    return WebSocketOutput()


def build_stream_specs(config: ServeConfig, *, fps: float = DEFAULT_FPS, ws_output: Any = None) -> list[StreamSpec]:
    """StreamSpecs with loaded models and built outputs.

    Streams naming the same model file get the same model object (one
    bank). Every ``ws`` output of every stream is the single *ws_output*
    object when given (one WebSocket server per process).

    Raises
    ------
    ModelError
        A model file that cannot be read.
    """
    models: dict[str, Any] = {}
    specs = []
    for stream in config.streams:
        key = stream.model if stream.model in ("default", "audio") else os.path.realpath(stream.model)
        if key not in models:
            if key == "audio":  # the embedded model for audio input (trained on recognised phones)
                from ..model import load_audio_model

                models[key] = load_audio_model()
            else:
                models[key] = load_default_model() if key == "default" else load_model(stream.model)
        outputs = []
        for out in stream.outputs:
            if out.type == "ws" and ws_output is not None:
                outputs.append(ws_output)
            else:
                outputs.append(build_output(out, fps=fps))
        specs.append(
            StreamSpec(stream.name, models[key], retarget=stream.retarget, target_prefix=stream.target_prefix,
                       outputs=outputs, offset=stream.offset, gain=stream.gain, token=stream.token)
        )
    return specs


def build_server(
    config: ServeConfig,
    *,
    clock: Clock,
    stdin: bool = False,
    outputs: Mapping[str, Sequence[Any]] | None = None,
    on_tick: Any = None,
    text_out: IO[str] | None = None,
) -> LiveServer:
    """The live server of a config: models, outputs, runner, WebSocket server, inputs.

    Opens nothing (that is :meth:`LiveServer.start`); warms the kernels up
    before taking the runner's ``t0`` from *clock*, so the first ticks are
    not late.

    Parameters
    ----------
    config : ServeConfig
        From :func:`~dam_live.live.config.load_config` or
        :func:`~dam_live.live.config.config_from_flags`.
    clock : Clock
        The clock of the runner, the server, the WebSocket rate limit and
        the UDP rate limits.
    stdin : bool, default False
        Also read JSON Lines messages from stdin (replies to stdout).
    outputs : mapping of stream name to outputs, optional
        More outputs for those streams, after the configured ones
        (``dam-live say``'s console and barge-in hook).
    on_tick, text_out
        See :class:`LiveServer`.

    Raises
    ------
    ConfigError
        A ``ws`` output without a WebSocket server, an unknown stream in
        *outputs*, a bad setting.
    ModelError
        A model file that cannot be read.
    """
    fps = config.fps or DEFAULT_FPS
    ws_output = WebSocketOutput() if config.ws is not None else None
    if ws_output is None and any(o.type == "ws" for s in config.streams for o in s.outputs):
        raise ConfigError("a stream has a ws output but no WebSocket server is configured (--ws or \"ws\")")
    specs = build_stream_specs(config, fps=fps, ws_output=ws_output)
    extra = dict(outputs or {})
    unknown = set(extra) - {spec.name for spec in specs}
    if unknown:
        raise ConfigError(f"outputs for unknown stream(s): {', '.join(sorted(unknown))}")
    for spec in specs:
        spec.outputs.extend(extra.get(spec.name, ()))
    kernels.warm_up()  # before t0, so the first ticks are not late
    runner = LiveRunner(
        specs,
        t0=clock.now(),
        fps=fps,
        lookahead=DEFAULT_LOOKAHEAD if config.lookahead is None else config.lookahead,
        **{key: config.limits[key] for key in _RUNNER_LIMITS if key in config.limits},
    )
    ws = None
    if config.ws is not None:
        ws = make_frame_server(*config.ws, token=config.token, limits=config.limits, clock=clock)
    sources: list[Any] = []
    if stdin:
        sources.append(StdinSource())
    if config.osc_in is not None:
        host, port = config.osc_in
        if not is_loopback(host):
            logger.warning("OSC input on %s: UDP has no token, anyone who can reach it can drive the avatar", host)
        sources.append(OscInSource(host=host, port=port))
    return LiveServer(runner, clock=clock, ws=ws, sources=sources, on_tick=on_tick, text_out=text_out)
