"""The runner core (sans-I/O): phoneme messages in, payloads to send out.

:class:`LiveRunner` holds the named streams (avatars), one
:class:`~dam_live.stream.StreamBank` per model, the retargeting, the
per-stream utterance clock and sync offset, and the input limits. It never
reads a clock, sleeps or touches a socket:

1. :meth:`LiveRunner.handle_text` (or :meth:`~LiveRunner.handle_message`)
   takes a message and "now" and returns the reply strings;
2. :meth:`LiveRunner.step` takes "now" and returns the frames of the tick
   due then (or None);
3. :meth:`LiveRunner.emit` retargets those frames and returns what to send,
   as ``(output, payload)`` pairs (as h11's ``send()`` returns bytes): the
   outputs (:mod:`dam_live.live.outputs`) encode, and the driver
   (:class:`~dam_live.live.server.LiveServer`) delivers each payload to its
   transport. Call :meth:`~LiveRunner.emit` before stepping again.

Per tick the work is batched: one bank evaluation per model, one
retargeting product per rig, one JSON text for all the streams of a
WebSocket, one vectorised VMC encode for all the streams with the same rig.
An output that raises is logged once per kind of failure and counted
(``stats()["counters"]["output_errors"]``); the others still get the frame.
The driver reports failed deliveries the same way
(:meth:`LiveRunner.output_failed`).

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
per second per client (a :class:`~dam_live.live.ratelimit.TokenBucket`),
how far ahead of now events may be. Nothing a client sends can raise out
of :meth:`LiveRunner.handle_text`.
"""

from __future__ import annotations

import hmac
import logging
import math
import os
from collections import Counter, OrderedDict
from dataclasses import dataclass, field, replace
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from ..errors import ConfigError, EventError
from ..events import PhonemeEvent
from ..model import DamModel
from ..retarget import Retargeter, RetargetPreset
from ..stream import StreamBank, StreamingEvaluator
from ..wire import messages as wire_messages
from ..wire.messages import (
    PcmMessage,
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
from .clock import DEFAULT_FPS, FrameClock, Tick
from .outputs import Output
from .ratelimit import TokenBucket

__all__ = [
    "DEFAULT_LOOKAHEAD",
    "DEFAULT_EVENTS_PER_SECOND",
    "DEFAULT_EVENT_BURST",
    "DEFAULT_MAX_AHEAD",
    "DEFAULT_CAPACITY",
    "DEFAULT_MAX_AUDIO_STREAMS",
    "StreamSpec",
    "StreamFrame",
    "TickFrames",
    "LiveRunner",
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
#: Seconds after its last phoneme a stream's mouth takes to settle (the default
#: model's silences settle over 0.4 s): a draining server waits for it.
SETTLE_SECONDS = 0.5
#: Phoneme instances held per stream (see StreamBank); generous, so a whole
#: paragraph can be sent ahead at once.
DEFAULT_CAPACITY = 512
_MAX_CLIENT_BUCKETS = 1024
_ORDER_TOLERANCE = 1e-3
#: Audio streams recognised at once (each costs about a tenth of a core).
DEFAULT_MAX_AUDIO_STREAMS = 4
#: Seconds of audio per second a client may send (a little faster than real
#: time, so a client catching up after a stall is not cut off), and at once.
DEFAULT_AUDIO_RATE = 2.0
DEFAULT_AUDIO_BURST = 10.0
#: An audio stream that sent nothing for this long gives its recogniser back.
_AUDIO_IDLE = 10.0


class _AudioIn:
    """One stream's inbound audio: its recogniser (or, with words, its buffer
    to align) and where its samples sit on the stream clock."""

    __slots__ = ("recognizer", "rate", "format", "channels", "last_seen", "start", "words", "buffer", "buffered")

    def __init__(self, recognizer: Any, rate: int, fmt: str, channels: int, now: float, start: float,
                 words: list | None) -> None:  # fmt: skip
        self.recognizer, self.rate, self.format, self.channels = recognizer, rate, fmt, channels
        self.last_seen = now
        self.start = start
        self.words = words  # None: recognise as it comes; a list: buffer, align at the end
        self.buffer: list = []
        self.buffered = 0


#: Longest audio with words buffered for one alignment, seconds: aligning runs
#: in the runner, between ticks, and grows faster than the length (3 s of GRID
#: audio take about 0.07 s, 9 s about 1 s): a sentence at a time.
_MAX_ALIGNED_SECONDS = 6.0


def _default_chunk_aligner() -> Any:
    from ..errors import AlignError, AudioError
    from ..sources.align import ChunkAligner  # pocketsphinx: only when audio with words arrives

    try:
        return ChunkAligner()
    except AlignError as error:
        raise AudioError(str(error)) from None


def _default_recognizer(rate: int, t0: float) -> Any:
    from ..sources.recognize import PhoneRecognizer  # pocketsphinx: only when audio arrives

    return PhoneRecognizer(sample_rate=rate, t0=t0)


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
        Where this stream's frames go (:mod:`dam_live.live.outputs`).
    offset : float, default 0.0
        Initial sync offset, seconds (positive delays the mouth).
    gain : float, default 1.0
        Multiplies the retargeted weights before the clamp (mouth
        sensitivity); outputs asking for raw model channels ignore it.
    token : str, optional
        The stream's own secret: messages that drive it (phonemes,
        utterance, end, interrupt, offset, pcm) must carry it as ``token``,
        else ``forbidden``, so one client cannot drive or interrupt another
        client's avatar.
    """

    name: str
    model: DamModel
    retarget: str | os.PathLike | RetargetPreset = "arkit"
    target_prefix: str = ""
    outputs: list = field(default_factory=list)
    offset: float = 0.0
    gain: float = 1.0
    token: str | None = None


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


def _no_transport(output: Any) -> dict:
    return {}


# -- the sans-I/O core -------------------------------------------------------------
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
    """Sans-I/O live core: messages and "now" in, replies and payloads out.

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
    max_audio_streams : int, default 4
        Streams whose ``pcm`` messages (audio) are recognised at once (``busy`` beyond).
    audio_rate, audio_burst : float, default 2.0, 10.0
        Seconds of audio per second, and at once, a client may send.
    recognizer_factory : callable, optional
        ``factory(sample_rate, t0) -> recogniser`` with ``feed(samples)`` and
        ``finish()`` returning PhonemeEvents (default:
        :class:`~dam_live.sources.recognize.PhoneRecognizer`).
    aligner_factory : callable, optional
        ``factory() -> aligner`` with ``align_chunk(samples, rate, text, start=)``
        returning ``(events, how)``, for ``pcm`` messages with ``text``
        (default: :class:`~dam_live.sources.align.ChunkAligner`, made once).

    Raises
    ------
    ConfigError
        For a bad stream list or setting.

    Attributes
    ----------
    transport_stats : callable
        ``transport_stats(output) -> dict``: the counters of the transports
        that output's payloads go through, merged into ``stats()["outputs"]``.
        The driver sets it (:class:`~dam_live.live.server.LiveServer`); by
        default there are none.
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
        max_audio_streams: int = DEFAULT_MAX_AUDIO_STREAMS,
        audio_rate: float = DEFAULT_AUDIO_RATE,
        audio_burst: float = DEFAULT_AUDIO_BURST,
        recognizer_factory: Callable[[int, float], Any] | None = None,
        aligner_factory: Callable[[], Any] | None = None,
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
        self._buckets: OrderedDict[Any, TokenBucket] = OrderedDict()
        if not (isinstance(max_audio_streams, int) and max_audio_streams >= 0):
            raise ConfigError(f"max_audio_streams must be an integer >= 0, got {max_audio_streams!r}")
        if not (audio_rate > 0 and audio_burst > 0):
            raise ConfigError("audio_rate and audio_burst must be > 0 seconds")
        self.max_audio_streams = max_audio_streams
        self.audio_rate, self.audio_burst = float(audio_rate), float(audio_burst)
        self._recognizer_factory = recognizer_factory or _default_recognizer
        self._aligner_factory = aligner_factory or _default_chunk_aligner
        self._chunk_aligner: Any = None
        self._audio_in: dict[str, _AudioIn] = {}
        self._precharged = 0  # events handle_text charged before parsing the message in hand
        self._audio_buckets: OrderedDict[Any, TokenBucket] = OrderedDict()
        self.transport_stats: Callable[[Any], dict] = _no_transport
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
        #: Streams another process of the same server has (``serve --workers``):
        #: name -> that process, for an error that says where to connect.
        self.elsewhere: dict[str, str] = {}
        self._build_targets()
        self._frames = [StreamFrame(s.name, 0.0, 0, np.zeros(0)) for s in self.streams]
        self._blocks: list[np.ndarray | None] = [None] * len(self.banks)
        self._frame_sources: list[dict[int, Callable[[float], np.ndarray]]] = [{} for _ in self.banks]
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
            for row, source in self._frame_sources[b].items():
                block[row] = source(float(times[row]))
            self._blocks[b] = block
            for (i, name), t, row in zip(self._bank_members[b], times.tolist(), block):
                frames[i] = StreamFrame(name, t, tick.index, row)
        return TickFrames(tick, stream_time, frames)

    def emit(self, result: TickFrames) -> list[tuple[Output, Any]]:
        """Retarget the frames of a tick and return what the outputs make of them.

        Returns
        -------
        list of (output, payload)
            In order; the driver delivers each payload to that output's
            transport (see :mod:`dam_live.live.outputs`). Nothing is sent here.

        An output that raises is logged (once per kind of failure) and
        counted in ``stats()["counters"]["output_errors"]``; the others
        still get the frame.
        """
        seq = result.tick.index
        pairs: list[tuple[Output, Any]] = []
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
                    self.output_failed(output, error)
            for kind, entries, positions in group.classes:
                try:
                    if positions is None:
                        pairs.extend(kind.send_group(entries, times, seq, values))
                    else:
                        pairs.extend(kind.send_group(entries, times[positions], seq, values[positions]))
                except Exception:
                    # Nothing was returned: now stream by stream, so one bad
                    # output or frame does not silence the others.
                    self._send_each(entries, times, seq, values, pairs)
            if group.sends:
                self._send_each([(output, j, name) for j, name, output in group.sends], times, seq, values, pairs)
        for output in self._all_outputs:
            try:
                payloads = output.flush()
            except Exception as error:
                self.output_failed(output, error)
                continue
            for payload in payloads:
                pairs.append((output, payload))
        return pairs

    def _send_each(
        self,
        entries: Sequence[tuple[Any, int, str]],
        times: np.ndarray,
        seq: int,
        values: np.ndarray,
        pairs: list,
    ) -> None:
        time_list = times.tolist()
        for output, j, name in entries:
            try:
                payload = output.send(name, time_list[j], seq, values[j])
            except Exception as error:  # an output bug must not stop the others
                self.output_failed(output, error)
                continue
            if payload is not None:
                pairs.append((output, payload))

    def output_failed(self, output: Any, error: BaseException) -> None:
        """Count a failure of *output* (encoding here, or a delivery the
        driver reports) in ``stats()["counters"]["output_errors"]``; logged
        once per output kind and exception type."""
        self.counters["output_errors"] += 1
        key = f"output:{getattr(output, 'kind', '?')}:{type(error).__name__}"
        if key not in self._warned_codes:
            self._warned_codes.add(key)
            logger.error(
                "%s output failed (further failures are only counted)", getattr(output, "kind", "?"), exc_info=error
            )

    def set_frame_source(self, stream: str | None, source: Callable[[float], np.ndarray] | None) -> None:
        """Take *stream*'s frames from ``source(t_eval)`` (model-channel
        weights, shape (C,)) instead of its evaluator; None gives them back.

        For inputs that make frames rather than phonemes (the volume lip
        flap of ``dam-live listen --mode flap``); retargeting, gain and every
        output apply as usual.
        """
        target = self._stream(stream)
        sources = self._frame_sources[target.bank_index]
        if source is None:
            sources.pop(target.row, None)
        else:
            sources[target.row] = source

    def speaking(self, now: float) -> list[str]:
        """The streams with speech still to show at clock time *now*: an
        event that ends less than :data:`SETTLE_SECONDS` before the frame
        they show now (the mouth is still closing), an onset-only event
        still open, or audio being recognised (a draining server waits for
        these to finish)."""
        s_now = self.stream_time(now)
        busy = []
        for stream in self.streams:
            mouth_now = s_now - self.lookahead - stream.offset
            if ((stream.last_time is not None and stream.last_time + SETTLE_SECONDS > mouth_now)
                    or stream.evaluator.has_open_event or stream.name in self._audio_in):
                busy.append(stream.name)
        return busy

    def rest_frame(self, stream: str | None = None) -> np.ndarray:
        """The model's rest pose [shape=(C,)] for *stream*."""
        return np.array(self._stream(stream).spec.model.rest_pose, dtype=np.float64)

    # -- input -------------------------------------------------------------------
    def handle_text(
        self, data: str | bytes, *, now: float, client: Any = "local", stream: str | None = None
    ) -> list[str]:
        """Handle one inbound message; returns the replies to send back.

        *stream* is where a message without ``"stream"`` goes (the client's
        ``?stream=NAME``); default the first stream.

        Never raises: every problem becomes an error reply (see
        :data:`~dam_live.wire.messages.ERROR_CODES`) or, for repeated
        rate-limit errors, a counted drop with no reply.
        """
        self.counters["messages"] += 1
        # Charge the events a text can hold before parsing it: a flood of big
        # batches is refused for the price of counting a substring.
        try:
            estimate = _estimate_events(data)
            if estimate > self.max_events:
                estimate = 0  # refused as too_many_events by the parser, charged nothing
            if estimate:
                self._take_events(client, estimate, now)
        except Exception as error:
            return self._error(error, client, None, now)
        try:
            message = wire_messages.parse_message(
                data, max_bytes=self.max_message_bytes, max_events=self.max_events
            )
        except Exception as error:
            return self._error(
                error, client, wire_messages.message_id_of(data, max_bytes=self.max_message_bytes), now
            )
        self._precharged = estimate
        if stream is not None and getattr(message, "stream", stream) is None:
            message = replace(message, stream=stream)
        try:
            return self.handle_message(message, now=now, client=client)
        finally:
            self._precharged = 0

    def handle_message(self, message: Message, *, now: float, client: Any = "local") -> list[str]:
        """Handle an already parsed message (OSC input); never raises."""
        message_id = getattr(message, "id", None)
        try:
            return self._dispatch(message, now, client)
        except Exception as error:
            return self._error(error, client, message_id, now)

    def _error(self, error: BaseException, client: Any, message_id: Any, now: float) -> list[str]:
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
            if bucket is not None and not bucket.should_report(now=now):
                self.counters["dropped_silently"] += 1
                return []
        return [error_reply(error, id=message_id)]

    def _stream(self, name: str | None) -> _Stream:
        if name is None:
            return self.streams[0]
        stream = self.by_name.get(name)
        if stream is None and name in self.elsewhere:
            raise protocol_error(
                "unknown_stream", f"stream {name!r} is served by another process of this server "
                f"({self.elsewhere[name]}): connect with ?stream={name} to drive it"
            )
        if stream is None:
            raise protocol_error(
                "unknown_stream", f"unknown stream {name!r}; this server has {', '.join(self.by_name)}"
            )
        return stream

    def _driven(self, message: Any) -> _Stream:
        """The stream a message drives, once the message has shown its token (if the stream has one)."""
        stream = self._stream(message.stream)
        expected = stream.spec.token
        if expected is not None:
            given = getattr(message, "token", None)
            if given is None or not hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8")):
                raise protocol_error(
                    "forbidden", f"stream {stream.name!r} has a token of its own: send it as \"token\" in the message"
                )
        return stream

    def _take_events(self, client: Any, count: int, now: float) -> None:
        bucket = self._buckets.get(client)
        if bucket is None:
            bucket = self._buckets[client] = TokenBucket(rate=self.events_per_second, burst=self.event_burst, now=now)
            if len(self._buckets) > _MAX_CLIENT_BUCKETS:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(client)
        if not bucket.take(count, now=now):
            raise protocol_error(
                "rate_limited",
                f"more than {self.events_per_second:g} phoneme events/s (burst {self.event_burst:g}); message dropped",
            )

    def _dispatch(self, message: Message, now: float, client: Any) -> list[str]:
        s_now = self.stream_time(now)
        if isinstance(message, PhonemesMessage):
            return self._phonemes(message, now, s_now, client)
        if isinstance(message, PcmMessage):
            return self._pcm(message, now, s_now, client)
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
        stream = self._driven(message)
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
            self._audio_in.pop(stream.name, None)  # barge-in: the audio that follows starts afresh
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
                        self.output_failed(output, error)

    def _check_ahead(self, t: float, s_now: float, what: str) -> None:
        if t > s_now + self.max_ahead:
            raise protocol_error(
                "bad_time",
                f"{what} {t:.3f} s is more than {self.max_ahead:g} s after the stream clock's now ({s_now:.3f} s)",
            )

    def _phonemes(self, message: PhonemesMessage, now: float, s_now: float, client: Any) -> list[str]:
        stream = self._driven(message)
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
        self._take_events(client, max(0, len(shifted) - self._precharged), now)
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

    def _pcm(self, message: PcmMessage, now: float, s_now: float, client: Any) -> list[str]:
        """Recognise a chunk of the stream's audio; push the phones that became stable."""
        from ..errors import AudioError
        from ..sources.pcm import check_samples, decode_pcm

        stream = self._driven(message)
        seconds = len(message.pcm) / ((2 if message.format == "s16le" else 4) * message.channels * message.rate)
        bucket = self._audio_buckets.get(client)
        if bucket is None:
            bucket = self._audio_buckets[client] = TokenBucket(rate=self.audio_rate, burst=self.audio_burst, now=now)
            if len(self._audio_buckets) > _MAX_CLIENT_BUCKETS:
                self._audio_buckets.popitem(last=False)
        if not bucket.take(seconds, now=now):  # charged before any decoding
            raise protocol_error(
                "rate_limited", f"more than {self.audio_rate:g} s of audio per second (burst {self.audio_burst:g} s); dropped"
            )
        state = self._audio_in.get(stream.name)
        if state is not None and (state.rate, state.format, state.channels) != (message.rate, message.format, message.channels):
            self._finish_audio(stream, state)  # a new format: a new audio stream
            state = None
        if state is None:
            if message.end and not message.pcm:
                return [encode_ack("pcm", id=message.id, stream=stream.name, events=0, t=s_now)] if message.id is not None else []
            for name, other in list(self._audio_in.items()):  # give back idle recognisers
                if now - other.last_seen > _AUDIO_IDLE:
                    del self._audio_in[name]
            if len(self._audio_in) >= self.max_audio_streams:
                raise protocol_error(
                    "busy", f"already recognising {len(self._audio_in)} audio streams (the limit); end one first"
                )
            start = (s_now - seconds) if message.t is None else stream.base + message.t
            self._check_ahead(start, s_now, "audio start")
            if stream.last_time is not None and start < stream.last_time - _ORDER_TOLERANCE:
                raise protocol_error(
                    "time_backwards", f"audio starting at {start:.4f} s goes back before what stream "
                    f"{stream.name!r} already has (up to {stream.last_time:.4f} s); interrupt first"
                )  # fmt: skip
            words = [] if message.text is not None else None
            try:
                recognizer = self._recognizer_factory(message.rate, start) if words is None else None
                if words is not None and self._chunk_aligner is None:
                    self._chunk_aligner = self._aligner_factory()
            except AudioError as error:
                raise protocol_error("audio_unavailable", str(error)) from None
            state = _AudioIn(recognizer, message.rate, message.format, message.channels, now, start, words)
            self._audio_in[stream.name] = state
            self.counters["audio_streams"] += 1
        state.last_seen = now
        try:
            samples = check_samples(decode_pcm(message.pcm, fmt=message.format, channels=message.channels),
                                    where="the audio")  # fmt: skip
        except AudioError as error:
            raise protocol_error("bad_audio", str(error)) from None
        self.counters["audio_seconds"] += seconds
        if state.words is not None:
            return self._pcm_with_words(message, stream, state, samples, s_now)
        events = list(state.recognizer.feed(samples)) if samples.size else []
        if message.end:
            events += state.recognizer.finish()
            del self._audio_in[stream.name]
        accepted = self._push_recognized(stream, events)
        if message.id is None:
            return []
        return [encode_ack("pcm", id=message.id, stream=stream.name, events=accepted, t=s_now)]

    def _pcm_with_words(self, message: PcmMessage, stream: _Stream, state: _AudioIn, samples: np.ndarray,
                        s_now: float) -> list[str]:  # fmt: skip
        """Buffer audio that comes with its words; align it all at ``end``."""
        if message.text:
            state.words.append(message.text)
        if state.buffered + samples.size > _MAX_ALIGNED_SECONDS * state.rate:
            del self._audio_in[stream.name]
            raise protocol_error(
                "bad_audio", f"more than {_MAX_ALIGNED_SECONDS:g} s of audio for one text; send end sooner "
                "(one sentence per text); the buffered audio was dropped"
            )  # fmt: skip
        if samples.size:
            state.buffer.append(samples)
            state.buffered += samples.size
        accepted = 0
        if message.end:
            del self._audio_in[stream.name]
            if state.buffered:
                audio = np.concatenate(state.buffer)
                events, how = self._chunk_aligner.align_chunk(audio, state.rate, " ".join(state.words), start=state.start)
                self.counters[f"audio_{how}"] += 1
                accepted = self._push_recognized(stream, events)
        if message.id is None:
            return []
        return [encode_ack("pcm", id=message.id, stream=stream.name, events=accepted, t=s_now)]

    def _finish_audio(self, stream: _Stream, state: _AudioIn) -> None:
        if state.recognizer is not None:
            self._push_recognized(stream, list(state.recognizer.finish()))
        self._audio_in.pop(stream.name, None)

    def _push_recognized(self, stream: _Stream, events: list) -> int:
        # Recognised onsets are in stream-clock seconds; the recogniser's own
        # order rules hold, so they go straight to the evaluator.
        ev = stream.evaluator
        accepted = 0
        for event in events:
            if ev.push(event):
                accepted += 1
                stream.last_time = event.start if stream.last_time is None else max(stream.last_time, event.start)
        self.counters["events"] += accepted
        self.counters["events_dropped"] += len(events) - accepted
        return accepted

    # -- introspection ------------------------------------------------------------
    @property
    def specs(self) -> list[StreamSpec]:
        """The stream specs, in stream order."""
        return [s.spec for s in self.streams]

    def stats(self) -> dict[str, Any]:
        """Counters: clock (ticks, skipped, late), messages, errors by code,
        per-stream evaluator counters, and per output its own counters and
        those of its transports (:attr:`transport_stats`)."""
        return {
            "clock": self.clock.stats(),
            "counters": dict(self.counters),
            "errors": dict(self.errors),
            "streams": {
                s.name: {**s.evaluator.stats, "active": s.evaluator.active, "offset": s.offset}
                for s in self.streams
            },
            "outputs": [
                {"kind": getattr(o, "kind", "?"), **self.transport_stats(o), **o.stats()} for o in self.outputs()
            ],
        }


def _estimate_events(data: Any) -> int:
    """How many phoneme events a message text can hold, without parsing it:
    every event object has a ``"phoneme"`` key (over-counts a single-event
    message by its type, never under-counts an ARPAbet or IPA batch)."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        return bytes(data).count(b'"phoneme"')
    if isinstance(data, str):
        return data.count('"phoneme"')
    return 0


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


