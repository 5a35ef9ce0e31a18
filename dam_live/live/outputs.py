"""Outputs of the live runner: frames in, payloads (what to send) out.

An output turns the retargeted frames of its streams into *payloads* with
the pure codecs of :mod:`dam_live.wire`; it holds no socket and sends
nothing. The runner (:meth:`~dam_live.live.runner.LiveRunner.emit`)
returns ``(output, payload)`` pairs, and the driver
(:class:`~dam_live.live.server.LiveServer`) hands each payload to the
transport it names:

================  =======================================================
payload           delivered by the driver as
================  =======================================================
:class:`Datagrams`   UDP datagrams of one stream's frame, to the output's
                     ``host:port`` (one :class:`~dam_live.live.udp.UdpSender`
                     per output and stream)
:class:`WsFrame`     one frame for every WebSocket client
                     (:meth:`FrameServer.publish
                     <dam_live.live.websocket.FrameServer.publish>`)
:class:`WsMessage`   a control message for every WebSocket client, in order
                     (``audio``, ``audio_stop``)
:class:`WsChannels`  the channels message, sent now and to each new client
:class:`TextLine`    a line on the local console (``dam-live say``)
================  =======================================================

The outputs:

- :class:`VmcOutput` -- VMC ``/VMC/Ext/Blend/Val`` + ``Apply`` bundles;
  many streams sharing a rig are encoded in one vectorised call
  (:meth:`VmcOutput.send_group`).
- :class:`VRChatOutput` -- ``/avatar/parameters/<prefix><name>`` floats.
- :class:`LiveLinkOutput` -- Unreal Live Link Face packets.
- :class:`WebSocketOutput` -- JSON (or binary) frames for the browser and
  game-engine clients, plus speech audio and ``audio_stop`` on barge-in.
- :class:`CollectingOutput` -- keeps frames in memory (tests, benchmarks).
- :class:`ConsoleOutput` -- a few channels as bars, one text line per
  few frames (``dam-live say`` with no other output).

Encoders raise :class:`~dam_live.errors.ProtocolError` only for bad values
(wrong length, non-finite), which the retargeter's output never has.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict, deque
from typing import Any, NamedTuple, Protocol, Sequence

import numpy as np

from ..errors import ConfigError
from ..retarget import ARKIT_NAMES
from ..wire.frames import (
    JsonFrameEncoder,
    encode_audio_messages,
    encode_audio_stop,
    encode_binary_frame,
    encode_channels_message,
)
from ..wire.livelink import LIVELINK_PORT, LiveLinkEncoder
from ..wire.vmc import DEFAULT_MAX_DATAGRAM, LOOPBACK_MAX_DATAGRAM, MARIONETTE_PORT, VmcBlendEncoder, shared_encoder
from ..wire.vrchat import DEFAULT_PARAMETER_PREFIX, VRCHAT_RECEIVE_PORT, VRChatParameterEncoder
from ..wire.vts import DEFAULT_PORT as VTS_PORT
from ..wire.vts import custom_parameters, mouth_parameters
from .config import is_loopback

__all__ = [
    "Datagrams",
    "WsFrame",
    "WsMessage",
    "WsChannels",
    "TextLine",
    "Output",
    "CollectingOutput",
    "UdpOutput",
    "VmcOutput",
    "VRChatOutput",
    "LiveLinkOutput",
    "VtsParams",
    "VtsOutput",
    "WebSocketOutput",
    "ConsoleOutput",
]

logger = logging.getLogger(__name__)

#: Most plans :meth:`VmcOutput.send_group` keeps (one per group of streams).
_MAX_PLANS = 64


# -- payloads ------------------------------------------------------------------
class Datagrams(NamedTuple):
    """The datagrams of one stream's frame, for the output's destination."""

    stream: str
    datagrams: Sequence[bytes]


class WsFrame(NamedTuple):
    """One frame for every WebSocket client: *json_text* for clients reading
    JSON, *binary* for those reading binary (None: that format gets nothing)."""

    json_text: str | None
    binary: bytes | None


class WsMessage(NamedTuple):
    """A control message (``audio``, ``audio_stop``) for every WebSocket client."""

    text: str


class WsChannels(NamedTuple):
    """The channels message: for every WebSocket client now and each new one."""

    text: str


class TextLine(NamedTuple):
    """A line of text for the local console."""

    text: str


# -- the protocol --------------------------------------------------------------
class Output(Protocol):
    """Where frames go; encodes, never sends.

    Call order (the runner's), per stream the output is attached to:
    ``bind(stream, names)`` once; every tick ``send(stream, t, seq,
    values)`` (values in ``names`` order, valid until the next tick),
    returning the payload to deliver or None; then ``flush()`` once per
    tick after all streams, returning payloads (possibly none);
    ``stats()`` when asked.

    Optional, for speed with many streams: an output with
    ``send_block(streams, times, seq, values)`` gets, instead of ``send``,
    the frames of several streams at once (``values`` [shape=(len(streams),
    len(names))], ``times`` their frame times) and returns nothing (it
    hands its payloads over in ``flush``); an output *class* with
    ``send_group(entries, times, seq, values)`` gets the frames of all its
    instances in a group of streams at once, ``entries`` being ``(output,
    row, stream)``, and returns ``(output, payload)`` pairs (it must raise,
    if at all, before returning: the runner then falls back to ``send`` per
    stream). An output with ``interrupt(stream, t)`` is told of every
    barge-in (explicit, or a new utterance over a pending one) at frame
    time ``t``.

    ``target`` (None: the stream's retarget) names the rig mapping it wants.
    """

    kind: str
    target: Any

    def bind(self, stream: str, names: Sequence[str]) -> None: ...
    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> Any: ...
    def flush(self) -> Sequence[Any]: ...
    def stats(self) -> dict: ...


class _OutputBase:
    kind = "output"
    target: Any = None

    def bind(self, stream: str, names: Sequence[str]) -> None:
        pass

    def flush(self) -> Sequence[Any]:
        return ()

    def stats(self) -> dict:
        return {}


class CollectingOutput(_OutputBase):
    """Keeps the last *maxlen* frames in memory: ``(stream, t, seq, {name: value})``.

    For tests and benchmarks; it produces no payloads.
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


# -- UDP outputs ---------------------------------------------------------------
class UdpOutput(_OutputBase):
    """Base of the outputs whose payloads are :class:`Datagrams` for one
    UDP destination.

    Attributes
    ----------
    host, port : the destination
    rate : float or None
        Maximum frames per second per stream (the driver's
        :class:`~dam_live.live.udp.UdpSender` skips the others); None: all.
    streams : list of str
        The streams bound to this output (one sender each).
    """

    def __init__(self, *, host: str, port: int, rate: float | None = None) -> None:
        self.host, self.port, self.rate = host, port, rate
        self.streams: list[str] = []

    def _bound(self, stream: str) -> None:
        if stream not in self.streams:
            self.streams.append(stream)


class VmcOutput(UdpOutput):
    """VMC blend shapes over UDP.

    Parameters
    ----------
    host, port : destination (default 127.0.0.1:39539)
        39539 for a Marionette (the renderer), 39540 for a Performer such as
        VSeeFace's VMC receiver.
    bundled : bool, default True
        False sends one datagram per message (VNyan's "don't bundle").
    target : retarget preset or mapping for this output (default: the stream's)
    max_datagram : int, optional
        Largest datagram. Default: to a loopback host (the avatar app on the
        same machine, the common case) 65,507, so a frame is one bundle, as
        the VMC reference sender makes it (loopback never fragments); to
        any other host 1,472, so bundles never fragment on an Ethernet LAN.
    rate : float, optional
        Maximum frames per second (the VMC "rate" option).
    """

    kind = "vmc"

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = MARIONETTE_PORT,
        bundled: bool = True,
        target: Any = None,
        max_datagram: int | None = None,
        rate: float | None = None,
    ) -> None:
        super().__init__(host=host, port=port, rate=rate)
        if max_datagram is None:
            max_datagram = LOOPBACK_MAX_DATAGRAM if is_loopback(host) else DEFAULT_MAX_DATAGRAM
        self.bundled, self.target, self.max_datagram = bundled, target, max_datagram
        self._encoders: dict[str, VmcBlendEncoder] = {}

    #: Bumped by every bind, so a cached plan of :meth:`send_group` is never stale.
    _binds = 0
    #: :meth:`send_group`'s plans, id(entries) -> (entries, binds, plan): the
    #: runner passes the same entries lists every tick, and grouping them by
    #: rig is per-stream work. Holding each list keeps its id from being reused.
    _plans: dict[int, tuple] = {}

    def bind(self, stream: str, names: Sequence[str]) -> None:
        self._encoders[stream] = VmcBlendEncoder(names, bundled=self.bundled, max_datagram=self.max_datagram)
        self._bound(stream)
        VmcOutput._binds += 1

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> Datagrams:
        return Datagrams(stream, self._encoders[stream].encode(values))

    @classmethod
    def send_group(
        cls, entries: Sequence[tuple[Any, int, str]], times: np.ndarray, seq: int, values: np.ndarray
    ) -> list[tuple[Any, Datagrams]]:
        """The frames of many streams (any VmcOutput objects): one vectorised
        encode (:meth:`~dam_live.wire.vmc.VmcBlendEncoder.encode_block`) per
        rig and mode, then each stream's datagrams as its own payload.
        Raises (bad values) before returning anything."""
        cached = VmcOutput._plans.get(id(entries))
        if cached is not None and cached[0] is entries and cached[1] == VmcOutput._binds:
            plans = cached[2]
        else:
            plans = {}
            for k, (output, _, stream) in enumerate(entries):
                encoder = output._encoders[stream]
                plans.setdefault((encoder.names, encoder.bundled, encoder.max_datagram), []).append(k)
            if len(VmcOutput._plans) >= _MAX_PLANS:  # runners come and go (tests, reloads)
                VmcOutput._plans.clear()
            VmcOutput._plans[id(entries)] = (entries, VmcOutput._binds, plans)
        pairs: list[tuple[Any, Datagrams]] = []
        append = pairs.append
        for (names, bundled, max_datagram), rows in plans.items():
            block = values if len(rows) == len(entries) else values[rows]
            frames = shared_encoder(names, bundled=bundled, max_datagram=max_datagram).encode_block(block)
            for k, datagrams in zip(rows, frames):
                output, _, stream = entries[k]
                append((output, Datagrams(stream, datagrams)))
        return pairs


class VRChatOutput(UdpOutput):
    """VRChat avatar parameters over OSC/UDP (default preset ``vrchat``, prefix ``FT/v2/``).

    Parameters
    ----------
    host, port : destination (default 127.0.0.1:9000)
    prefix : str, default "FT/v2/"
    target : retarget preset or mapping (default "vrchat")
    rate : float, optional
        Maximum frames per second.
    """

    kind = "vrchat"

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = VRCHAT_RECEIVE_PORT,
        prefix: str = DEFAULT_PARAMETER_PREFIX,
        target: Any = "vrchat",
        rate: float | None = None,
    ) -> None:
        super().__init__(host=host, port=port, rate=rate)
        self.prefix, self.target = prefix, target
        self._encoders: dict[str, VRChatParameterEncoder] = {}

    def bind(self, stream: str, names: Sequence[str]) -> None:
        self._encoders[stream] = VRChatParameterEncoder(names, prefix=self.prefix)
        self._bound(stream)

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> Datagrams:
        return Datagrams(stream, self._encoders[stream].encode(values))


class LiveLinkOutput(UdpOutput):
    """Unreal Live Link Face packets over UDP (always the 52 ARKit shapes).

    Parameters
    ----------
    host, port : destination (default 127.0.0.1:11111)
    subject : str, optional
        The subject name; default the stream name.
    fps : int, default 60
        Written in the packet's frame rate and used for frame numbers.
    rate : float, optional
        Maximum frames per second.
    """

    kind = "livelink"
    target = "arkit"

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = LIVELINK_PORT,
        subject: str | None = None,
        fps: int = 60,
        rate: float | None = None,
    ) -> None:
        super().__init__(host=host, port=port, rate=rate)
        self.subject, self.fps = subject, int(round(fps))
        self._encoders: dict[str, LiveLinkEncoder] = {}
        # Per stream, whole seconds added to its times: a stream's clock starts
        # below 0 (the lookahead), and Live Link frame times must not (clamping
        # them made every early frame "frame 0"); a whole-second shift keeps
        # one frame number per frame.
        self._shift: dict[str, float] = {}

    def bind(self, stream: str, names: Sequence[str]) -> None:
        if tuple(names) != ARKIT_NAMES:
            raise ConfigError("Live Link output needs the 52 ARKit names in order (retarget 'arkit')")
        self._encoders[stream] = LiveLinkEncoder(subject=self.subject or stream, fps=self.fps)
        self._bound(stream)

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> Datagrams:
        shift = self._shift.get(stream)
        if shift is None:
            shift = self._shift[stream] = float(math.ceil(-t)) if t < 0 else 0.0
        return Datagrams(stream, [self._encoders[stream].encode(values, t=max(t + shift, 0.0))])


class VtsParams(NamedTuple):
    """The lip inputs for one VTube Studio instance (``--vts``)."""

    stream: str
    values: dict


class VtsOutput(_OutputBase):
    """VTube Studio's lip inputs (``MouthOpen``, ``MouthSmile``) from the
    ARKit channels (:func:`dam_live.wire.vts.mouth_parameters`); the server
    hands them to a :class:`~dam_live.live.vts.VtsClient`.

    Parameters
    ----------
    host, port : VTube Studio's plugin API (default 127.0.0.1:8001; port
        None: from its UDP announcement)
    custom : bool, default False
        Also every ARKit channel as a custom parameter ``Dam<channel>``
        (0-1; :func:`dam_live.wire.vts.custom_parameters`), which the client
        creates in VTube Studio, for rigs with more mouth parameters.
    """

    kind = "vts"
    target = "arkit"

    def __init__(self, *, host: str = "127.0.0.1", port: int | None = VTS_PORT, custom: bool = False) -> None:
        self.host, self.port = host, None if port is None else int(port)
        self.custom = custom
        self._names: dict[str, tuple[str, ...]] = {}

    def bind(self, stream: str, names: Sequence[str]) -> None:
        self._names[stream] = tuple(names)

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> VtsParams:
        names = self._names[stream]
        params = mouth_parameters(names, values)
        if self.custom:
            params.update(custom_parameters(names, values))
        return VtsParams(stream, params)


# -- WebSocket -----------------------------------------------------------------
class WebSocketOutput(_OutputBase):
    """Frames (and speech audio) for the clients of the WebSocket server.

    With one stream, each tick gives one ``frame`` message (JSON) or binary
    frame, and the channels message names the binary values. With several
    streams, each tick gives one ``frames`` message holding every stream's
    frame, in stream order: the server keeps only the latest frame message
    per client, so per-stream messages would overwrite each other. Binary
    frames carry no stream name and are then not made.

    The runner hands over whole retargeted blocks (:meth:`send_block`); the
    JSON text comes from one :class:`~dam_live.wire.frames.JsonFrameEncoder`
    for all streams, so a tick costs a few array operations and one
    ``str.join`` whatever the stream count. :meth:`flush` returns the
    tick's payloads: the channels message once after binding
    (:class:`WsChannels`), due ``audio_stop`` messages (:class:`WsMessage`),
    then the frame (:class:`WsFrame`).

    :meth:`send_audio` returns ``audio`` messages; :meth:`interrupt` (the
    runner calls it on a barge-in) makes ``audio_stop`` follow once the
    stream's frames reach the interrupt time, and before any later audio
    of that stream.

    Attributes
    ----------
    formats : set of str
        The frame formats to encode (``"json"``, ``"binary"``): the driver
        sets it before every tick to what its clients read, so nothing is
        encoded that nobody reads. Default ``{"json"}``.
    """

    kind = "ws"

    def __init__(self, *, target: Any = None) -> None:
        self.target = target
        self.formats: set[str] | frozenset[str] = {"json"}
        self._names: dict[str, tuple[str, ...]] = {}
        self._encoder: Any = None  # JsonFrameEncoder of every bound stream; built on first use
        self._subset_encoders: OrderedDict[tuple[int, ...], Any] = OrderedDict()
        self._layout()
        self._announce = False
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

    def bind(self, stream: str, names: Sequence[str]) -> None:
        self._names[stream] = tuple(names)
        self._layout()
        self._announce = True

    @property
    def streams(self) -> tuple[str, ...]:
        """The bound streams, in order."""
        return tuple(self._names)

    @property
    def channels_message(self) -> str | None:
        """The channels message when one stream is bound (else None)."""
        if len(self._names) != 1:
            return None
        ((stream, names),) = self._names.items()
        return encode_channels_message(names, stream=stream)

    def control(self) -> list:
        """Pending control payloads: the channels message once after binding."""
        if not self._announce:
            return []
        self._announce = False
        message = self.channels_message
        return [] if message is None else [WsChannels(message)]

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

    def send_audio(
        self, stream: str, samples: np.ndarray, *, t: float, rate: int, encoding: str = "pcm_s16le"
    ) -> list:
        """A sound as ``audio`` messages (chunks of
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
        list of payloads
            Pending control (:meth:`control`), the ``audio_stop`` of earlier
            audio of *stream* if one is due, then the :class:`WsMessage`
            audio chunks.

        Raises
        ------
        ProtocolError
            Bad samples or format (see :func:`~dam_live.wire.frames.encode_audio_message`).
        """
        messages = encode_audio_messages(samples, stream=stream, t=t, rate=rate, encoding=encoding)
        out = self.control()
        if stream in self._stops:  # the stop of earlier audio must not cut this one
            del self._stops[stream]
            out.append(self._stop(stream))
        out.extend(WsMessage(message) for message in messages)
        self.audio_messages += len(messages)
        return out

    def interrupt(self, stream: str, t: float) -> None:
        """A barge-in on *stream* at frame time *t*: ``audio_stop`` follows."""
        if stream in self._index:
            self._stops[stream] = min(t, self._stops.get(stream, math.inf))

    def _stop(self, stream: str) -> WsMessage:
        self.audio_stops += 1
        return WsMessage(encode_audio_stop(stream=stream))

    def _encoder_for(self, fresh: np.ndarray) -> Any:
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

    def flush(self) -> list:
        """The tick's payloads: pending control, due ``audio_stop``, the frame."""
        out = self.control()
        fresh = self._fresh
        if not fresh.any():
            return out
        try:
            if self._stops:
                for stream, at in list(self._stops.items()):
                    i = self._index[stream]
                    if fresh[i] and self._times[i] >= at - 1e-9:
                        del self._stops[stream]
                        out.append(self._stop(stream))
            formats = self.formats
            if not formats:
                return out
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
            out.append(WsFrame(json_text, binary))
            self.published += 1
        finally:
            fresh[:] = False
        return out

    def stats(self) -> dict:
        return {"published": self.published, "audio_messages": self.audio_messages, "audio_stops": self.audio_stops}


# -- the console -----------------------------------------------------------------
class ConsoleOutput(_OutputBase):
    """A few channels as bars, one :class:`TextLine` every *every* frames
    (``dam-live say`` with no avatar to drive).

    Parameters
    ----------
    events : sequence of PhonemeEvent
        The utterance's phonemes (times from its start), to show the current one.
    every : int, default 3
    shown : sequence of str
        Channels shown, those of them the stream has.

    Attributes
    ----------
    start : float
        The utterance's start on the stream clock (set when it starts).
    """

    kind = "print"
    SHOWN = ("JawOpen", "MouthClose", "MouthFunnel", "MouthPucker")

    def __init__(self, events: Sequence[Any], *, every: int = 3, shown: Sequence[str] = SHOWN) -> None:
        self.events = list(events)
        self.every = every
        self.shown = tuple(shown)
        self.index: list[int] = []
        self.names: list[str] = []
        self.count = 0
        self.start = 0.0

    def bind(self, stream: str, names: Sequence[str]) -> None:
        names = list(names)
        self.index = [names.index(n) for n in self.shown if n in names]
        self.names = [names[i] for i in self.index]

    def _phoneme(self, t: float) -> str:
        for event in self.events:
            if event.start <= t < (event.end if event.end is not None else event.start + 0.1):
                return event.phoneme
        return "-"

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> TextLine | None:
        self.count += 1
        if self.count % self.every:
            return None
        bars = "  ".join(
            f"{n} {'#' * int(round(values[i] * 20)):<20s} {values[i]:.2f}" for n, i in zip(self.names, self.index)
        )
        t -= self.start
        return TextLine(f"t={t:6.2f}s {self._phoneme(t):>3s}  {bars}")

    def stats(self) -> dict:
        return {"frames": self.count}
