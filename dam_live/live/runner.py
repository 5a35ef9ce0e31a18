"""The live runner: phoneme messages in, one frame per stream per tick out.

Two layers, as in the rest of dam_live:

:class:`LiveRunner` (sans-I/O)
    Holds the named streams (avatars), one :class:`~dam_live.stream.StreamBank`
    per model, the retargeting, the per-stream utterance clock and sync
    offset, and the input limits. It never reads a clock or touches a
    socket: :meth:`LiveRunner.handle_text` takes a message and "now" and
    returns reply strings; :meth:`LiveRunner.step` takes "now" and returns
    the frames of the tick due then (or None); :meth:`LiveRunner.emit`
    hands them to the outputs. Per tick the work is batched: one bank
    evaluation per model, one retargeting product per rig, one JSON text
    for all the streams of a WebSocket, one vectorised VMC encode for all
    the streams with the same rig; only the datagrams go out one by one.

:class:`LiveServer` (asyncio)
    Drives a runner on a :class:`~dam_live.live.clock.Clock` and owns the
    transports: the WebSocket :class:`~dam_live.live.websocket.FrameServer`
    (frames out, messages in), and optionally stdin and OSC input
    (:mod:`dam_live.live.inputs`).

Time
----
The **stream clock** is seconds since the runner's ``t0`` (the clock time
it was created with); frame tick *k* is at stream time ``k / fps``. The
frame of stream *s* at a tick is evaluated at::

    t_eval = k / fps - lookahead - offset[s]

so a phoneme must reach the server ``lookahead`` seconds before the mouth
shows it (the evaluator needs to know the next phonemes a little early to
anticipate them), and a positive ``offset`` delays that stream's mouth
(audio output latency). Event times in messages are stream-clock seconds,
or, after ``{"type": "utterance", "start": ...}``, seconds from that start.

Safety
------
Every inbound message is parsed by :func:`dam_live.wire.messages.parse_message`
and checked against the stream's state; whatever is wrong is answered with
an error message (or, over UDP, counted and logged) and the runner carries
on. Limits (keyword arguments): message size, events per message, events
per second per client (token bucket), how far ahead of now events may be.
Nothing a client sends can raise out of :meth:`LiveRunner.handle_text`.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections import Counter, OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any, Iterable, NamedTuple, Protocol, Sequence

import numpy as np

from ..errors import ConfigError, EventError
from ..events import PhonemeEvent
from ..model import DamModel
from ..retarget import Retargeter, RetargetPreset
from ..stream import StreamBank, StreamingEvaluator
from ..wire import messages as wire_messages
from ..wire.messages import (
    DEFAULT_MAX_EVENTS,
    DEFAULT_MAX_MESSAGE_BYTES,
    EndMessage,
    HelloMessage,
    InterruptMessage,
    Message,
    OffsetMessage,
    PhonemesMessage,
    PingMessage,
    StatsMessage,
    UtteranceMessage,
    encode_ack,
    error_code,
    error_reply,
    protocol_error,
)
from .clock import DEFAULT_FPS, Clock, FrameClock, MonotonicClock, Tick

__all__ = [
    "DEFAULT_LOOKAHEAD",
    "DEFAULT_EVENTS_PER_SECOND",
    "DEFAULT_EVENT_BURST",
    "DEFAULT_MAX_AHEAD",
    "DEFAULT_CAPACITY",
    "StreamSpec",
    "StreamFrame",
    "TickFrames",
    "Output",
    "CollectingOutput",
    "VmcOutput",
    "VRChatOutput",
    "LiveLinkOutput",
    "WebSocketOutput",
    "LiveRunner",
    "LiveServer",
]

logger = logging.getLogger(__name__)

#: Seconds a phoneme must reach the server before the mouth shows it.
DEFAULT_LOOKAHEAD = 0.1
#: Sustained phoneme events per second per client (a fast talker makes ~15).
DEFAULT_EVENTS_PER_SECOND = 200.0
#: Token-bucket size: events a client may send at once (a long sentence).
DEFAULT_EVENT_BURST = 2048.0
#: Events starting more than this many seconds after now are rejected.
DEFAULT_MAX_AHEAD = 300.0
#: Phoneme instances held per stream (see StreamBank); generous, so a whole
#: paragraph can be sent ahead at once.
DEFAULT_CAPACITY = 512
_MAX_CLIENT_BUCKETS = 1024
_RATE_ERROR_INTERVAL = 1.0
_ORDER_TOLERANCE = 1e-3


# -- configuration ---------------------------------------------------------------
@dataclass
class StreamSpec:
    """One named stream (an avatar).

    Parameters
    ----------
    name : str
    model : DamModel
        Streams sharing one model object are evaluated in one bank.
    retarget : str, path-like or RetargetPreset, default "arkit"
        Rig mapping for outputs that do not ask for their own.
    target_prefix : str, default ""
        Prepended to target names (e.g. "viseme_").
    outputs : list of Output
        Where this stream's frames go.
    offset : float, default 0.0
        Initial sync offset, seconds (positive delays the mouth).
    gain : float, default 1.0
        Multiplies the retargeted weights before the clamp (mouth
        sensitivity); outputs asking for raw model channels ignore it.
    """

    name: str
    model: DamModel
    retarget: str | os.PathLike | RetargetPreset = "arkit"
    target_prefix: str = ""
    outputs: list = field(default_factory=list)
    offset: float = 0.0
    gain: float = 1.0


class StreamFrame(NamedTuple):
    """One stream's frame at one tick.

    Attributes
    ----------
    stream : str
    t : float
        Evaluation time on the stream clock, seconds.
    seq : int
        Tick index.
    weights : np.ndarray [shape=(C,)]
        Model channels (a view, valid until the next tick).
    """

    stream: str
    t: float
    seq: int
    weights: np.ndarray


class TickFrames(NamedTuple):
    """What :meth:`LiveRunner.step` returns for a due tick."""

    tick: Tick
    stream_time: float
    frames: list[StreamFrame]


class Output(Protocol):
    """Where frames go. The runner calls, per stream it is attached to:
    ``bind(stream, names)`` once, ``send(stream, t, seq, values)`` every tick
    (values in ``names`` order, valid until the next tick), then ``flush()``
    once per tick after all streams; ``stats()`` and ``close()`` when asked.

    Optional, for speed with many streams: an output with
    ``send_block(streams, times, seq, values)`` gets, instead of ``send``,
    the frames of several streams at once (``values`` [shape=(len(streams),
    len(names))], ``times`` their frame times); an output *class* with
    ``send_group(entries, times, seq, values)`` gets the frames of all its
    instances in a group of streams at once, ``entries`` being
    ``(output, row, stream)`` (it must raise, if at all, before sending
    anything: the runner then falls back to ``send`` per stream). An output
    with ``interrupt(stream, t)`` is told of every barge-in (explicit, or a
    new utterance over a pending one) at frame time ``t``.

    ``target`` (None: the stream's retarget) names the rig mapping it wants.
    """

    kind: str
    target: Any

    def bind(self, stream: str, names: Sequence[str]) -> None: ...
    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> None: ...
    def flush(self) -> None: ...
    def stats(self) -> dict: ...
    def close(self) -> None: ...


class _OutputBase:
    kind = "output"
    target: Any = None

    def bind(self, stream: str, names: Sequence[str]) -> None:
        pass

    def flush(self) -> None:
        pass

    def stats(self) -> dict:
        return {}

    def close(self) -> None:
        pass


class CollectingOutput(_OutputBase):
    """Keeps the last *maxlen* frames in memory: ``(stream, t, seq, {name: value})``.

    For tests, the ``say`` command's progress display and benchmarks.
    """

    kind = "collect"

    def __init__(self, *, target: Any = None, maxlen: int = 100_000) -> None:
        self.target = target
        self.frames: deque = deque(maxlen=maxlen)
        self.names: dict[str, tuple[str, ...]] = {}

    def bind(self, stream: str, names: Sequence[str]) -> None:
        self.names[stream] = tuple(names)

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> None:
        self.frames.append((stream, t, seq, values.copy()))

    def weights(self, stream: str | None = None) -> list[dict[str, float]]:
        """Collected frames as ``{name: value}`` dicts (of one stream)."""
        out = []
        for name, _, _, values in self.frames:
            if stream is None or name == stream:
                out.append(dict(zip(self.names[name], values.tolist())))
        return out


class VmcOutput(_OutputBase):
    """VMC blend shapes over UDP (:class:`~dam_live.live.udp.VmcSender`).

    Parameters
    ----------
    host, port : destination (default 127.0.0.1:39539)
    bundled : bool, default True
    target : retarget preset or mapping for this output (default: the stream's)
    """

    kind = "vmc"

    def __init__(self, *, host: str = "127.0.0.1", port: int = 39539, bundled: bool = True, target: Any = None) -> None:
        self.host, self.port, self.bundled, self.target = host, port, bundled, target
        self._senders: dict[str, Any] = {}

    def bind(self, stream: str, names: Sequence[str]) -> None:
        from .udp import VmcSender

        self._senders[stream] = VmcSender(names, host=self.host, port=self.port, bundled=self.bundled)

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> None:
        self._senders[stream].send(values)

    @classmethod
    def send_group(cls, entries: Sequence[tuple[Any, int, str]], times: np.ndarray, seq: int, values: np.ndarray) -> None:
        """Send the frames of many streams (any VmcOutput objects): one
        vectorised encode (:meth:`~dam_live.wire.vmc.VmcBlendEncoder.encode_block`)
        per rig and mode, then each stream's datagrams to its own socket.
        Raises (bad values) before anything is sent."""
        from ..wire.vmc import shared_encoder

        senders = [output._senders[stream] for output, _, stream in entries]
        plans: dict[tuple, list[int]] = {}
        for k, sender in enumerate(senders):
            encoder = sender.encoder
            plans.setdefault((encoder.names, encoder.bundled, encoder.max_datagram), []).append(k)
        encoded = []
        for (names, bundled, max_datagram), rows in plans.items():
            block = values if len(rows) == len(senders) else values[rows]
            frames = shared_encoder(names, bundled=bundled, max_datagram=max_datagram).encode_block(block)
            encoded.append((rows, frames))
        for rows, frames in encoded:
            for k, datagrams in zip(rows, frames):
                senders[k].udp.send_frame(datagrams)

    def stats(self) -> dict:
        return _sum_stats(s.stats() for s in self._senders.values())

    def close(self) -> None:
        for sender in self._senders.values():
            sender.close()


class VRChatOutput(_OutputBase):
    """VRChat avatar parameters over OSC/UDP (default preset ``vrchat``, prefix ``FT/v2/``)."""

    kind = "vrchat"

    def __init__(self, *, host: str = "127.0.0.1", port: int = 9000, prefix: str = "FT/v2/", target: Any = "vrchat") -> None:
        self.host, self.port, self.prefix, self.target = host, port, prefix, target
        self._senders: dict[str, Any] = {}

    def bind(self, stream: str, names: Sequence[str]) -> None:
        from .udp import VRChatSender

        self._senders[stream] = VRChatSender(names, host=self.host, port=self.port, prefix=self.prefix)

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> None:
        self._senders[stream].send(values)

    def stats(self) -> dict:
        return _sum_stats(s.stats() for s in self._senders.values())

    def close(self) -> None:
        for sender in self._senders.values():
            sender.close()


class LiveLinkOutput(_OutputBase):
    """Unreal Live Link Face packets over UDP (always the 52 ARKit shapes).

    The subject name is the stream name unless *subject* is given.
    """

    kind = "livelink"
    target = "arkit"

    def __init__(self, *, host: str = "127.0.0.1", port: int = 11111, subject: str | None = None, fps: int = 60) -> None:
        self.host, self.port, self.subject, self.fps = host, port, subject, int(round(fps))
        self._senders: dict[str, Any] = {}

    def bind(self, stream: str, names: Sequence[str]) -> None:
        from ..retarget import ARKIT_NAMES
        from .udp import LiveLinkSender

        if tuple(names) != ARKIT_NAMES:
            raise ConfigError("Live Link output needs the 52 ARKit names in order (retarget 'arkit')")
        self._senders[stream] = LiveLinkSender(
            host=self.host, port=self.port, subject=self.subject or stream, fps=self.fps
        )

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> None:
        self._senders[stream].send(values, t=max(t, 0.0))

    def stats(self) -> dict:
        return _sum_stats(s.stats() for s in self._senders.values())

    def close(self) -> None:
        for sender in self._senders.values():
            sender.close()


class WebSocketOutput(_OutputBase):
    """Frames (and speech audio) to a :class:`~dam_live.live.websocket.FrameServer`.

    With one stream, each tick publishes one ``frame`` message (JSON) or
    binary frame, and the server's channels message names the binary
    values. With several streams on one server, each tick publishes one
    ``frames`` message holding every stream's frame, in stream order: the
    server keeps only the latest frame message per client, so per-stream
    messages would overwrite each other. Binary frames carry no stream name
    and are then not sent.

    The runner hands over whole retargeted blocks (:meth:`send_block`); the
    JSON text comes from one :class:`~dam_live.wire.frames.JsonFrameEncoder`
    for all streams, so a tick costs a few array operations and one
    ``str.join`` whatever the stream count.

    :meth:`send_audio` broadcasts ``audio`` messages; :meth:`interrupt` (the
    runner calls it on a barge-in) broadcasts ``audio_stop`` once the
    stream's frames reach the interrupt time, and before any later audio
    of that stream.

    The server is attached with :meth:`attach` (it is created by the
    asyncio driver); until then frames and audio are dropped.
    """

    kind = "ws"

    def __init__(self, *, target: Any = None, server: Any = None) -> None:
        self.target = target
        self.server = server
        self._names: dict[str, tuple[str, ...]] = {}
        self._encoder: Any = None  # JsonFrameEncoder of every bound stream; built on first use
        self._subset_encoders: OrderedDict[tuple[int, ...], Any] = OrderedDict()
        self._layout()
        self._stops: dict[str, float] = {}
        self.published = 0
        self.audio_messages = 0
        self.audio_stops = 0
        self._warned_binary = False

    def _layout(self) -> None:
        self._index = {name: i for i, name in enumerate(self._names)}
        sizes = [len(names) for names in self._names.values()]
        self._offsets = np.concatenate(([0], np.cumsum(sizes))).astype(np.intp)
        self._values = np.zeros(int(self._offsets[-1]))
        self._times = np.zeros(len(self._names))
        self._fresh = np.zeros(len(self._names), dtype=bool)
        self._seq = 0
        self._blocks: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray]] = {}
        self._encoder = None
        self._subset_encoders.clear()

    def attach(self, server: Any) -> None:
        self.server = server
        self._announce()

    def bind(self, stream: str, names: Sequence[str]) -> None:
        self._names[stream] = tuple(names)
        self._layout()
        self._announce()

    def _announce(self) -> None:
        if self.server is not None and len(self._names) == 1:
            from ..wire.frames import encode_channels_message

            (stream, names), = self._names.items()
            self.server.set_channels_message(encode_channels_message(names, stream=stream))

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> None:
        i = self._index[stream]
        self._values[self._offsets[i] : self._offsets[i + 1]] = values
        self._times[i] = t
        self._fresh[i] = True
        self._seq = seq

    def send_block(self, streams: Sequence[str], times: np.ndarray, seq: int, values: np.ndarray) -> None:
        """One tick of several streams: *values* [shape=(len(streams), n_names)]
        in *streams* order, *times* [shape=(len(streams),)] their frame times."""
        key = tuple(streams)
        layout = self._blocks.get(key)
        if layout is None:
            rows = np.array([self._index[s] for s in key], dtype=np.intp)
            width = {len(self._names[s]) for s in key}
            if len(width) != 1:
                raise ConfigError("send_block needs streams with the same number of names")
            layout = (rows, self._offsets[rows][:, None] + np.arange(width.pop(), dtype=np.intp))
            self._blocks[key] = layout
        rows, flat = layout
        self._values[flat] = values
        self._times[rows] = times
        self._fresh[rows] = True
        self._seq = seq

    def send_audio(self, stream: str, samples: np.ndarray, *, t: float, rate: int, encoding: str = "pcm_s16le") -> int:
        """Broadcast a sound as ``audio`` messages (chunks of
        :data:`~dam_live.wire.frames.DEFAULT_AUDIO_CHUNK_BYTES`).

        Parameters
        ----------
        stream : str
        samples : np.ndarray [shape=(N,) or (N, channels)]
            int16 scale or floats in [-1, 1].
        t : float
            Frame time (stream clock, seconds) at which the first sample
            must be heard: for speech whose phonemes were sent relative to
            an utterance start, that start.
        rate : int
            Hz.

        Returns
        -------
        int
            Messages broadcast (0 without a server).

        Raises
        ------
        ProtocolError
            Bad samples or format (see :func:`~dam_live.wire.frames.encode_audio_message`).
        """
        from ..wire.frames import encode_audio_messages

        messages = encode_audio_messages(samples, stream=stream, t=t, rate=rate, encoding=encoding)
        if self.server is None:
            return 0
        if stream in self._stops:  # the stop of earlier audio must not cut this one
            del self._stops[stream]
            self._broadcast_stop(stream)
        for message in messages:
            self.server.broadcast_message(message)
        self.audio_messages += len(messages)
        return len(messages)

    def interrupt(self, stream: str, t: float) -> None:
        """A barge-in on *stream* at frame time *t*: ``audio_stop`` follows."""
        if stream in self._index:
            self._stops[stream] = min(t, self._stops.get(stream, math.inf))

    def _broadcast_stop(self, stream: str) -> None:
        from ..wire.frames import encode_audio_stop

        if self.server is not None:
            self.server.broadcast_message(encode_audio_stop(stream=stream))
            self.audio_stops += 1

    def _encoder_for(self, fresh: np.ndarray) -> Any:
        from ..wire.frames import JsonFrameEncoder

        several = len(self._names) > 1
        if fresh.all():
            if self._encoder is None:
                self._encoder = JsonFrameEncoder(list(self._names.items()), frames_message=several)
            return self._encoder, None
        # Some streams sent nothing this tick (an output error upstream): rare.
        rows = tuple(np.flatnonzero(fresh).tolist())
        encoder = self._subset_encoders.get(rows)
        if encoder is None:
            items = list(self._names.items())
            encoder = JsonFrameEncoder([items[i] for i in rows], frames_message=several)
            self._subset_encoders[rows] = encoder
            if len(self._subset_encoders) > 8:
                self._subset_encoders.popitem(last=False)
        flat = np.concatenate([np.arange(self._offsets[i], self._offsets[i + 1]) for i in rows]).astype(np.intp)
        return encoder, (np.array(rows, dtype=np.intp), flat)

    def flush(self) -> None:
        fresh = self._fresh
        if not fresh.any():
            return
        server = self.server
        try:
            if server is None:
                return
            if self._stops:
                for stream, at in list(self._stops.items()):
                    i = self._index[stream]
                    if fresh[i] and self._times[i] >= at - 1e-9:
                        del self._stops[stream]
                        self._broadcast_stop(stream)
            formats = server.formats_in_use()
            if not formats:
                return
            from ..wire.frames import encode_binary_frame

            json_text = binary = None
            if "json" in formats:
                encoder, subset = self._encoder_for(fresh)
                if subset is None:
                    json_text = encoder.encode(self._values, times=self._times, seq=self._seq)
                else:
                    rows, flat = subset
                    json_text = encoder.encode(self._values[flat], times=self._times[rows], seq=self._seq)
            if "binary" in formats:
                if len(self._names) == 1:
                    binary = encode_binary_frame(self._values, t=float(self._times[0]), seq=self._seq)
                elif not self._warned_binary:
                    self._warned_binary = True
                    logger.warning("binary WebSocket frames are only sent when one stream uses the server")
            server.publish(json_text=json_text, binary=binary)
            self.published += 1
        finally:
            fresh[:] = False

    def stats(self) -> dict:
        out = dict(self.server.stats()) if self.server is not None else {}
        out["published"] = self.published
        out["audio_messages"] = self.audio_messages
        out["audio_stops"] = self.audio_stops
        return out


def _sum_stats(items: Iterable[dict]) -> dict:
    total: Counter = Counter()
    for item in items:
        total.update(item)
    return dict(total)


# -- the sans-I/O core -------------------------------------------------------------
class _Bucket:
    """Token bucket: *rate* events per second, *burst* at once."""

    __slots__ = ("tokens", "stamp", "error_at")

    def __init__(self, burst: float, now: float) -> None:
        self.tokens = burst
        self.stamp = now
        self.error_at = -math.inf


class _Target:
    """One retargeting of one stream: a retargeter and the outputs using it."""

    def __init__(self, retargeter: Retargeter | None, names: tuple[str, ...]) -> None:
        self.retargeter = retargeter
        self.names = names
        self.outputs: list = []


class _Group(NamedTuple):
    """Streams of one bank evaluated and retargeted together (see _build_groups)."""

    bank: int
    rows: np.ndarray  # the streams' rows in the bank
    retargeter: Retargeter | None  # None: model channels
    blocks: list  # (output, positions in the group or None for all, stream names)
    classes: list  # (output class with send_group, [(output, position, stream)], positions or None for all)
    sends: list  # (position in the group, stream name, output)


class _Stream:
    """Per-stream state of the runner."""

    def __init__(self, spec: StreamSpec, bank_index: int, row: int) -> None:
        self.spec = spec
        self.name = spec.name
        self.bank_index = bank_index
        self.row = row
        self.offset = float(spec.offset)
        self.base = 0.0  # utterance start on the stream clock
        self.last_time: float | None = None  # latest event end (or onset) pushed
        self.evaluator: StreamingEvaluator | None = None
        self.targets: list[_Target] = []
        self.utterances = 0


class LiveRunner:
    """Sans-I/O live core: messages and "now" in, frames and replies out.

    Parameters
    ----------
    streams : sequence of StreamSpec
        At least one; names must be unique. The first is the default stream
        for messages that name none.
    t0 : float
        Clock time (seconds) of stream time 0 and of tick 0.
    fps : float, default 60.0
    lookahead : float, default 0.1
        Seconds; frames are evaluated at ``stream time - lookahead - offset``.
    max_message_bytes : int, default 65536
    max_events : int, default 512
        Events per message.
    events_per_second : float, default 200
        Sustained phoneme events per second per client (token bucket).
    event_burst : float, default 2048
        Events a client may send at once.
    max_ahead : float, default 300
        Events starting more than this many seconds after the current stream
        time are rejected (``bad_time``).
    capacity : int, default 512
        Phoneme instances per stream (StreamBank capacity).
    fade_length : float, default 0.15
        Seconds an interrupt takes to return to the rest pose.

    Raises
    ------
    ConfigError
        For a bad stream list or setting.
    """

    def __init__(
        self,
        streams: Sequence[StreamSpec],
        *,
        t0: float,
        fps: float = DEFAULT_FPS,
        lookahead: float = DEFAULT_LOOKAHEAD,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        max_events: int = DEFAULT_MAX_EVENTS,
        events_per_second: float = DEFAULT_EVENTS_PER_SECOND,
        event_burst: float = DEFAULT_EVENT_BURST,
        max_ahead: float = DEFAULT_MAX_AHEAD,
        capacity: int = DEFAULT_CAPACITY,
        fade_length: float = 0.15,
    ) -> None:
        streams = list(streams)
        if not streams:
            raise ConfigError("the runner needs at least one stream")
        names = [s.name for s in streams]
        for name in names:
            if not isinstance(name, str) or not name or len(name) > wire_messages.MAX_STREAM_NAME:
                raise ConfigError(f"stream names must be 1-{wire_messages.MAX_STREAM_NAME} characters, got {name!r}")
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ConfigError(f"stream names must be unique; repeated: {', '.join(duplicates)}")
        for key, value in (("lookahead", lookahead), ("max_ahead", max_ahead), ("fade_length", fade_length)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{key} must be a number of seconds >= 0, got {value!r}")
        if not (events_per_second > 0 and event_burst >= 1):
            raise ConfigError("events_per_second must be > 0 and event_burst >= 1")
        self.clock = FrameClock(fps, t0=t0)
        self.t0 = float(t0)
        self.fps = self.clock.fps
        self.lookahead = float(lookahead)
        self.max_message_bytes = int(max_message_bytes)
        self.max_events = int(max_events)
        self.events_per_second = float(events_per_second)
        self.event_burst = float(event_burst)
        self.max_ahead = float(max_ahead)
        self._buckets: OrderedDict[Any, _Bucket] = OrderedDict()
        self.counters: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self._warned_codes: set[str] = set()

        # One bank per distinct model object, rows in stream order.
        models: list[DamModel] = []
        rows: list[list[int]] = []
        self.streams: list[_Stream] = []
        for spec in streams:
            index = next((i for i, m in enumerate(models) if m is spec.model), None)
            if index is None:
                models.append(spec.model)
                rows.append([])
                index = len(models) - 1
            self.streams.append(_Stream(spec, index, len(rows[index])))
            rows[index].append(len(self.streams) - 1)
        self.banks = [
            StreamBank(m, len(r), capacity=capacity, strict=False, on_unknown="fallback", fade_length=fade_length)
            for m, r in zip(models, rows)
        ]
        self._bank_streams = [np.array(r, dtype=np.int64) for r in rows]
        self._bank_members = [[(i, self.streams[i].name) for i in r] for r in rows]
        self._bank_times = [np.zeros(len(r)) for r in rows]
        self._bank_offsets = [np.zeros(len(r)) for r in rows]
        for stream in self.streams:
            stream.evaluator = self.banks[stream.bank_index][stream.row]
        self.by_name = {s.name: s for s in self.streams}
        self._build_targets()
        self._frames = [StreamFrame(s.name, 0.0, 0, np.zeros(0)) for s in self.streams]
        self._blocks: list[np.ndarray | None] = [None] * len(self.banks)
        self._build_groups()
        self._sync_offsets()

    # -- set-up ---------------------------------------------------------------
    def _build_targets(self) -> None:
        for stream in self.streams:
            spec = stream.spec
            channels = spec.model.channels
            by_key: dict[Any, _Target] = {}
            for output in spec.outputs:
                target = getattr(output, "target", None)
                target = spec.retarget if target is None else target
                key = target if isinstance(target, (str, RetargetPreset)) else os.fspath(target)
                if key not in by_key:
                    if isinstance(target, str) and target.lower() == "model":
                        by_key[key] = _Target(None, tuple(channels))
                    else:
                        prefix = spec.target_prefix if target is spec.retarget else ""
                        retargeter = Retargeter(channels, target, target_prefix=prefix, gain=spec.gain)
                        by_key[key] = _Target(retargeter, retargeter.targets)
                by_key[key].outputs.append(output)
            stream.targets = list(by_key.values())
            for target in stream.targets:
                for output in target.outputs:
                    output.bind(stream.name, target.names)

    def _build_groups(self) -> None:
        # Streams of one bank whose targets use the same matrix and clamp (or
        # none: model channels) form a group, handled together each tick: one
        # (n, C) @ (C, T) product, then one send_block call per output that
        # takes blocks (WebSocketOutput) and one send per stream for the others.
        members: dict[tuple, list[tuple[int, str, _Target]]] = {}
        for stream in self.streams:
            for target in stream.targets:
                r = target.retargeter
                key = (stream.bank_index, None) if r is None else (stream.bank_index, id(r.matrix), r.lo, r.hi)
                members.setdefault(key, []).append((stream.row, stream.name, target))
        self._groups: list[_Group] = []
        for key, items in members.items():
            rows = np.array([row for row, _, _ in items], dtype=np.int64)
            block_outputs: dict[int, tuple[Any, list[int]]] = {}
            by_class: dict[type, list[tuple[Any, int, str]]] = {}
            sends: list[tuple[int, str, Any]] = []
            for j, (_, name, target) in enumerate(items):
                for output in target.outputs:
                    if callable(getattr(output, "send_block", None)):
                        block_outputs.setdefault(id(output), (output, []))[1].append(j)
                    elif callable(getattr(type(output), "send_group", None)):
                        by_class.setdefault(type(output), []).append((output, j, name))
                    else:
                        sends.append((j, name, output))
            blocks = []
            for output, positions in block_outputs.values():
                names = tuple(items[j][1] for j in positions)
                whole = positions == list(range(len(items)))
                blocks.append((output, None if whole else np.array(positions, dtype=np.intp), names))
            classes = []
            for kind, entries in by_class.items():
                positions = [j for _, j, _ in entries]
                whole = positions == list(range(len(items)))
                classes.append((kind, entries, None if whole else np.array(positions, dtype=np.intp)))
            retargeter = items[0][2].retargeter
            self._groups.append(_Group(key[0], rows, retargeter, blocks, classes, sends))
        self._all_outputs = self.outputs()

    def outputs(self) -> list:
        """Every distinct output object, in stream order."""
        seen: dict[int, Any] = {}
        for stream in self.streams:
            for target in stream.targets:
                for output in target.outputs:
                    seen.setdefault(id(output), output)
        return list(seen.values())

    def _sync_offsets(self) -> None:
        for b, members in enumerate(self._bank_streams):
            for j, i in enumerate(members):
                self._bank_offsets[b][j] = self.lookahead + self.streams[i].offset

    # -- time ------------------------------------------------------------------
    def stream_time(self, now: float) -> float:
        """Stream-clock seconds at clock time *now*."""
        return now - self.t0

    def eval_time(self, stream: str | None, now: float) -> float:
        """The time a frame of *stream* shows at clock time *now*."""
        s = self._stream(stream)
        return self.stream_time(now) - self.lookahead - s.offset

    def next_due(self) -> float:
        """Clock time of the next tick (for the driver's sleep)."""
        return self.clock.next_due()

    # -- output ------------------------------------------------------------------
    def step(self, now: float) -> TickFrames | None:
        """Evaluate every stream for the tick due at *now* (None if none is due).

        The frames' weights are views that the next step overwrites; call
        :meth:`emit` before stepping again.
        """
        tick = self.clock.poll(now)
        if tick is None:
            return None
        stream_time = tick.index / self.fps
        frames = self._frames
        for b, bank in enumerate(self.banks):
            times = self._bank_times[b]
            np.subtract(stream_time, self._bank_offsets[b], out=times)
            block = bank.tick(times)
            self._blocks[b] = block
            for (i, name), t, row in zip(self._bank_members[b], times.tolist(), block):
                frames[i] = StreamFrame(name, t, tick.index, row)
        return TickFrames(tick, stream_time, frames)

    def emit(self, result: TickFrames) -> None:
        """Retarget the frames of a tick and hand them to the outputs.

        An output that fails is logged (once per kind of failure) and
        counted in ``stats()["output_errors"]``; the others still get the frame.
        """
        seq = result.tick.index
        for group in self._groups:
            block = self._blocks[group.bank]
            if block is None:
                continue
            values = block[group.rows]
            if group.retargeter is not None:
                values = group.retargeter.apply_block(values)
            times = self._bank_times[group.bank][group.rows]
            for output, positions, names in group.blocks:
                try:
                    if positions is None:
                        output.send_block(names, times, seq, values)
                    else:
                        output.send_block(names, times[positions], seq, values[positions])
                except Exception as error:  # an output bug must not stop the others
                    self._output_failed(output, error)
            for kind, entries, positions in group.classes:
                try:
                    if positions is None:
                        kind.send_group(entries, times, seq, values)
                    else:
                        kind.send_group(entries, times[positions], seq, values[positions])
                except Exception:
                    # Nothing was sent: now stream by stream, so one bad
                    # output or frame does not silence the others.
                    self._send_each(entries, times, seq, values)
            if group.sends:
                self._send_each([(output, j, name) for j, name, output in group.sends], times, seq, values)
        for output in self._all_outputs:
            try:
                output.flush()
            except Exception as error:
                self._output_failed(output, error)

    def _send_each(self, entries: Sequence[tuple[Any, int, str]], times: np.ndarray, seq: int, values: np.ndarray) -> None:
        time_list = times.tolist()
        for output, j, name in entries:
            try:
                output.send(name, time_list[j], seq, values[j])
            except Exception as error:  # an output bug must not stop the others
                self._output_failed(output, error)

    def _output_failed(self, output: Any, error: Exception) -> None:
        self.counters["output_errors"] += 1
        key = f"output:{getattr(output, 'kind', '?')}:{type(error).__name__}"
        if key not in self._warned_codes:
            self._warned_codes.add(key)
            logger.exception("%s output failed (further failures are only counted)", getattr(output, "kind", "?"))

    def rest_frame(self, stream: str | None = None) -> np.ndarray:
        """The model's rest pose [shape=(C,)] for *stream*."""
        return np.array(self._stream(stream).spec.model.rest_pose, dtype=np.float64)

    # -- input -------------------------------------------------------------------
    def handle_text(self, data: str | bytes, *, now: float, client: Any = "local") -> list[str]:
        """Handle one inbound message; returns the replies to send back.

        Never raises: every problem becomes an error reply (see
        :data:`~dam_live.wire.messages.ERROR_CODES`) or, for repeated
        rate-limit errors, a counted drop with no reply.
        """
        self.counters["messages"] += 1
        try:
            message = wire_messages.parse_message(
                data, max_bytes=self.max_message_bytes, max_events=self.max_events
            )
        except Exception as error:
            return self._error(error, client, wire_messages.message_id_of(data, max_bytes=self.max_message_bytes))
        return self.handle_message(message, now=now, client=client)

    def handle_message(self, message: Message, *, now: float, client: Any = "local") -> list[str]:
        """Handle an already parsed message (OSC input); never raises."""
        message_id = getattr(message, "id", None)
        try:
            return self._dispatch(message, now, client)
        except Exception as error:
            return self._error(error, client, message_id)

    def _error(self, error: BaseException, client: Any, message_id: Any) -> list[str]:
        code = error_code(error)
        self.errors[code] += 1
        self.counters["rejected"] += 1
        if code == "internal":
            logger.exception("internal error while handling a message from %s", client)
        elif code not in self._warned_codes:
            self._warned_codes.add(code)
            logger.warning("message from %s rejected (%s): %s; further %s errors are only counted",
                           client, code, error, code)
        if code == "rate_limited":
            bucket = self._buckets.get(client)
            now = bucket.stamp if bucket is not None else 0.0
            if bucket is not None and now - bucket.error_at < _RATE_ERROR_INTERVAL:
                self.counters["dropped_silently"] += 1
                return []
            if bucket is not None:
                bucket.error_at = now
        return [error_reply(error, id=message_id)]

    def _stream(self, name: str | None) -> _Stream:
        if name is None:
            return self.streams[0]
        stream = self.by_name.get(name)
        if stream is None:
            raise protocol_error(
                "unknown_stream", f"unknown stream {name!r}; this server has {', '.join(self.by_name)}"
            )
        return stream

    def _take_events(self, client: Any, count: int, now: float) -> None:
        bucket = self._buckets.get(client)
        if bucket is None:
            bucket = self._buckets[client] = _Bucket(self.event_burst, now)
            if len(self._buckets) > _MAX_CLIENT_BUCKETS:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(client)
            bucket.tokens = min(self.event_burst, bucket.tokens + (now - bucket.stamp) * self.events_per_second)
            bucket.stamp = max(bucket.stamp, now)
        if bucket.tokens < count:
            raise protocol_error(
                "rate_limited",
                f"more than {self.events_per_second:g} phoneme events/s (burst {self.event_burst:g}); message dropped",
            )
        bucket.tokens -= count

    def _dispatch(self, message: Message, now: float, client: Any) -> list[str]:
        s_now = self.stream_time(now)
        if isinstance(message, PhonemesMessage):
            return self._phonemes(message, now, s_now, client)
        if isinstance(message, PingMessage):
            return [encode_ack("ping", id=message.id, t=s_now, fps=self.fps, lookahead=self.lookahead,
                               streams=list(self.by_name))]
        if isinstance(message, StatsMessage):
            return [encode_ack("stats", id=message.id, t=s_now, stats=_jsonable(self.stats()))]
        if isinstance(message, HelloMessage):
            # WebSocket clients authenticate with the FrameServer; on stdin and
            # OSC the hello is only a greeting.
            return [encode_ack("hello", id=message.id, t=s_now, fps=self.fps, lookahead=self.lookahead,
                               streams=list(self.by_name))]
        stream = self._stream(message.stream)
        ev = stream.evaluator
        mouth_now = s_now - self.lookahead - stream.offset
        if isinstance(message, UtteranceMessage):
            start = s_now if message.start is None else message.start
            self._check_ahead(start, s_now, "start")
            if stream.last_time is not None and start < stream.last_time - _ORDER_TOLERANCE:
                # A new utterance over a pending one is a barge-in.
                ev.interrupt(start)
                stream.last_time = start
                self.counters["implicit_interrupts"] += 1
                self._notify_interrupt(stream, start)
            else:
                ev.end_utterance(start)
            stream.base = start
            stream.utterances += 1
            self.counters["utterances"] += 1
            return [encode_ack("utterance", id=message.id, stream=stream.name, start=start, t=s_now,
                               lookahead=self.lookahead, offset=stream.offset)]
        if isinstance(message, EndMessage):
            t = mouth_now if message.t is None else stream.base + message.t
            self._check_ahead(t, s_now, "end")
            ev.end_utterance(t)
            if stream.last_time is None or t > stream.last_time:
                stream.last_time = t
            return [encode_ack("end", id=message.id, stream=stream.name, at=t, t=s_now)]
        if isinstance(message, InterruptMessage):
            t = mouth_now if message.t is None else stream.base + message.t
            if not math.isfinite(t) or abs(t) > wire_messages.MAX_ABS_TIME:
                raise protocol_error("bad_time", f"interrupt time {t!r} is out of range")
            self._check_ahead(t, s_now, "interrupt")
            ev.interrupt(t)
            stream.last_time = t if stream.last_time is None else max(stream.last_time, t)
            self.counters["interrupts"] += 1
            self._notify_interrupt(stream, t)
            return [encode_ack("interrupt", id=message.id, stream=stream.name, at=t, t=s_now)]
        if isinstance(message, OffsetMessage):
            stream.offset = message.seconds
            self._sync_offsets()
            return [encode_ack("offset", id=message.id, stream=stream.name, seconds=stream.offset, t=s_now)]
        raise protocol_error("unknown_type", f"unhandled message {type(message).__name__}")

    def _notify_interrupt(self, stream: _Stream, t: float) -> None:
        # Outputs that play audio (WebSocketOutput) stop it at the barge-in.
        for target in stream.targets:
            for output in target.outputs:
                hook = getattr(output, "interrupt", None)
                if callable(hook):
                    try:
                        hook(stream.name, t)
                    except Exception as error:
                        self._output_failed(output, error)

    def _check_ahead(self, t: float, s_now: float, what: str) -> None:
        if t > s_now + self.max_ahead:
            raise protocol_error(
                "bad_time",
                f"{what} {t:.3f} s is more than {self.max_ahead:g} s after the stream clock's now ({s_now:.3f} s)",
            )

    def _phonemes(self, message: PhonemesMessage, now: float, s_now: float, client: Any) -> list[str]:
        stream = self._stream(message.stream)
        if not message.events:
            return [encode_ack("phonemes", id=message.id, stream=stream.name, accepted=0, t=s_now)] if message.id is not None else []
        base = stream.base
        first = base + message.events[0].start
        if stream.last_time is not None and first < stream.last_time - _ORDER_TOLERANCE:
            raise protocol_error(
                "time_backwards",
                f"event at {first:.4f} s (stream clock) starts before what stream {stream.name!r} already has "
                f"(up to {stream.last_time:.4f} s); send events in time order, or start a new utterance",
            )
        self._check_ahead(base + message.events[-1].start, s_now, "event start")
        # Shift every event before pushing any, so a batch is all or nothing
        # (rounding at huge times could still make an event empty).
        try:
            shifted = [
                PhonemeEvent(e.phoneme, base + e.start, None if e.end is None else base + e.end)
                for e in message.events
            ]
        except EventError as error:
            raise protocol_error("bad_time", f"after adding the utterance start: {error}") from None
        self._take_events(client, len(shifted), now)
        ev = stream.evaluator
        late_before = ev.stats["late"]
        accepted = 0
        last = stream.last_time
        for event in shifted:
            if ev.push(event):
                accepted += 1
            end = event.end if event.end is not None else event.start
            last = end if last is None else max(last, end)
        stream.last_time = last
        dropped = len(message.events) - accepted
        late = ev.stats["late"] - late_before
        self.counters["events"] += accepted
        self.counters["events_dropped"] += dropped
        self.counters["events_late"] += late
        if message.id is None:
            return []
        return [encode_ack("phonemes", id=message.id, stream=stream.name, accepted=accepted,
                           dropped=dropped or None, late=late or None, t=s_now)]

    # -- introspection ------------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Counters: clock (ticks, skipped, late), messages, errors by code,
        per-stream evaluator counters and output counters."""
        return {
            "clock": self.clock.stats(),
            "counters": dict(self.counters),
            "errors": dict(self.errors),
            "streams": {
                s.name: {**s.evaluator.stats, "active": s.evaluator.active, "offset": s.offset}
                for s in self.streams
            },
            "outputs": [{"kind": getattr(o, "kind", "?"), **o.stats()} for o in self.outputs()],
        }

    def close(self) -> None:
        """Close every output."""
        for output in self.outputs():
            try:
                output.close()
            except Exception:
                logger.exception("closing %s output failed", getattr(output, "kind", "?"))


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


# -- the asyncio driver --------------------------------------------------------------
class LiveServer:
    """Runs a :class:`LiveRunner` in real time and owns its transports.

    Parameters
    ----------
    runner : LiveRunner
    clock : Clock, default MonotonicClock()
        Must be the clock whose time ``runner.t0`` was taken from.
    ws : FrameServer, optional
        WebSocket server; its ``on_message`` hook is set to the runner, and
        every :class:`WebSocketOutput` of the runner is attached to it.
    sources : list, optional
        Input sources from :mod:`dam_live.live.inputs` (stdin, OSC); each
        has ``async start(handler)`` and ``async stop()``.
    on_tick : callable, optional
        ``on_tick(result: TickFrames)`` after each emitted tick (progress
        display, tests).

    Call order: ``await server.start()``, then ``await server.run(...)``
    (returns when stopped), or use ``async with`` around ``run``.
    """

    def __init__(
        self,
        runner: LiveRunner,
        *,
        clock: Clock | None = None,
        ws: Any = None,
        sources: Sequence[Any] = (),
        on_tick: Any = None,
    ) -> None:
        self.runner = runner
        self.clock = clock if clock is not None else MonotonicClock()
        self.ws = ws
        self.sources = list(sources)
        self.on_tick = on_tick
        self._stopping = False
        self._wake: Any = None
        #: Seconds of work (step, emit, on_tick) of the latest ticks: wall
        #: clock, and CPU time of the loop's thread (what other processes
        #: on the machine cannot inflate).
        self.tick_seconds: deque = deque(maxlen=4096)
        self.tick_cpu_seconds: deque = deque(maxlen=4096)

    def handle(self, data: str | bytes | Message, client: Any = "local") -> list[str]:
        """Inbound hook for every transport: a message in, replies out."""
        now = self.clock.now()
        if isinstance(data, (str, bytes, bytearray, memoryview)):
            return self.runner.handle_text(data, now=now, client=client)
        return self.runner.handle_message(data, now=now, client=client)

    async def start(self) -> None:
        """Start the WebSocket server and the sources (sockets open here)."""
        from .. import kernels

        kernels.warm_up()  # compile before the first tick, not during it
        if self.ws is not None:
            self.ws.on_message = lambda client_id, text: self.handle(text, f"ws:{client_id}")
            await self.ws.start()
            for output in self.runner.outputs():
                if isinstance(output, WebSocketOutput):
                    output.attach(self.ws)
        for source in self.sources:
            await source.start(self.handle)

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current tick (safe from signal handlers)."""
        self._stopping = True
        if self._wake is not None:
            self._wake.set()

    async def run(self, *, duration: float | None = None, until: Any = None) -> None:
        """Tick until :meth:`stop`, *duration* seconds of clock time, or
        ``until()`` returns True (checked every tick)."""
        import asyncio

        self._wake = asyncio.Event()
        end = None if duration is None else self.clock.now() + duration
        runner = self.runner
        try:
            while not self._stopping:
                now = self.clock.now()
                if end is not None and now >= end:
                    break
                started = time.perf_counter()
                cpu_started = time.thread_time()
                result = runner.step(now)
                if result is not None:
                    runner.emit(result)
                    if self.on_tick is not None:
                        try:
                            self.on_tick(result)
                        except Exception:
                            logger.exception("on_tick callback failed")
                    self.tick_seconds.append(time.perf_counter() - started)
                    self.tick_cpu_seconds.append(time.thread_time() - cpu_started)
                    if until is not None and until():
                        break
                deadline = runner.next_due()
                if end is not None:
                    deadline = min(deadline, end)
                sleeper = asyncio.ensure_future(self.clock.sleep_until(deadline))
                waker = asyncio.ensure_future(self._wake.wait())
                await asyncio.wait({sleeper, waker}, return_when=asyncio.FIRST_COMPLETED)
                for task in (sleeper, waker):
                    task.cancel()
        finally:
            self._wake = None

    async def close(self) -> None:
        """Stop sources, the WebSocket server and the outputs."""
        for source in self.sources:
            try:
                await source.stop()
            except Exception:
                logger.exception("stopping a source failed")
        if self.ws is not None:
            await self.ws.stop()
        self.runner.close()

    async def __aenter__(self) -> "LiveServer":
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
