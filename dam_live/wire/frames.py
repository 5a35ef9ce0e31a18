"""WebSocket frame messages: JSON text and a compact binary form.

JSON text frame (one per output frame)::

    {"type": "frame", "stream": "main", "t": 1.2345, "seq": 74,
     "weights": {"JawOpen": 0.4321, "MouthClose": 0.0}}

``t`` is the frame time in seconds (rounded to microseconds), ``seq`` the
frame counter, weights are rounded to 4 decimals (:data:`JSON_DECIMALS`).

Binary frame ("DAMF", little-endian, for clients that want less parsing)::

    offset size
    0      4    magic b"DAMF"
    4      1    uint8   version (1)
    5      1    uint8   flags (reserved, 0; decoders ignore unknown bits)
    6      2    uint16  channel count n
    8      4    uint32  seq (wraps at 2**32)
    12     8    float64 t, seconds
    20     4*n  float32 values, in the order of the "channels" message

The 20-byte header keeps the values 4-byte aligned, so a browser reads them
with ``new Float32Array(buffer, 20, n)``. The channel names are not in the
binary frame: they come once, in a JSON channels message::

    {"type": "channels", "stream": "main", "channels": ["JawOpen", ...]}

sent when a client connects and whenever the channel set changes. Errors
sent to clients are ``{"type": "error", "code": "...", "message": "..."}``.

Audio for clients that play the speech (the browser client)::

    {"type": "audio", "stream": "main", "t": 12.34, "rate": 22050,
     "channels": 1, "encoding": "pcm_s16le", "data": "<base64>"}
    {"type": "audio_stop", "stream": "main"}

``t`` is the frame time (the ``t`` of frame messages) at which the first
sample must be heard; ``data`` is base64 of interleaved little-endian
samples, ``pcm_s16le`` or ``f32le``. A long sound is split into chunks
(:func:`encode_audio_messages`), each with its own ``t``. ``audio_stop``
stops whatever the client has scheduled (barge-in).

All functions are pure; decoders raise :class:`~dam_live.errors.ProtocolError`.
:class:`JsonFrameEncoder` is the fast path for servers: the message text
with the names baked in, one vectorised table look-up per frame, the same
text as :func:`encode_json_frame`.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

from ..errors import DamLiveError, ProtocolError
from .osc import as_float32, check_finite

__all__ = [
    "FRAME_TYPE",
    "CHANNELS_TYPE",
    "ERROR_TYPE",
    "HELLO_TYPE",
    "WELCOME_TYPE",
    "JSON_DECIMALS",
    "TIME_DECIMALS",
    "BINARY_MAGIC",
    "BINARY_VERSION",
    "BINARY_HEADER",
    "BINARY_HEADER_SIZE",
    "MAX_BINARY_CHANNELS",
    "AUDIO_TYPE",
    "AUDIO_STOP_TYPE",
    "AUDIO_ENCODINGS",
    "AUDIO_RATE_RANGE",
    "MAX_AUDIO_CHANNELS",
    "DEFAULT_AUDIO_CHUNK_BYTES",
    "JsonFrame",
    "BinaryFrame",
    "AudioChunk",
    "JsonFrameEncoder",
    "encode_json_frame",
    "decode_json_frame",
    "encode_channels_message",
    "decode_channels_message",
    "encode_error",
    "encode_welcome",
    "encode_binary_frame",
    "decode_binary_frame",
    "encode_audio_message",
    "encode_audio_messages",
    "encode_audio_stop",
    "decode_audio_message",
]

FRAME_TYPE = "frame"
CHANNELS_TYPE = "channels"
ERROR_TYPE = "error"
HELLO_TYPE = "hello"
WELCOME_TYPE = "welcome"
#: Weights in JSON frames are rounded to this many decimals.
JSON_DECIMALS = 4
#: Frame times in JSON frames are rounded to microseconds.
TIME_DECIMALS = 6

BINARY_MAGIC = b"DAMF"
BINARY_VERSION = 1
#: magic, version, flags, channel count, seq, t
BINARY_HEADER = struct.Struct("<4sBBHId")
BINARY_HEADER_SIZE = BINARY_HEADER.size  # 20
MAX_BINARY_CHANNELS = 0xFFFF
_SEQ_MODULUS = 2**32

AUDIO_TYPE = "audio"
AUDIO_STOP_TYPE = "audio_stop"
#: Sample encodings and their bytes per sample.
AUDIO_ENCODINGS = {"pcm_s16le": 2, "f32le": 4}
#: Sample rates a client accepts, Hz (inclusive).
AUDIO_RATE_RANGE = (3000, 384000)
MAX_AUDIO_CHANNELS = 8
#: Sample bytes per audio message (before base64): ~6 s of 22 050 Hz mono
#: int16, and well under the 1 MiB default message limit of WebSocket libraries.
DEFAULT_AUDIO_CHUNK_BYTES = 256 * 1024

_dumps = json.JSONEncoder(ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode


@dataclass(frozen=True)
class JsonFrame:
    """A decoded JSON frame message."""

    stream: str
    t: float
    seq: int
    weights: dict[str, float]


@dataclass(frozen=True)
class BinaryFrame:
    """A decoded binary frame.

    Attributes
    ----------
    seq : int
    t : float
        Seconds.
    values : np.ndarray [shape=(n,), float64]
        In the order of the channels message.
    flags : int
    version : int
    """

    seq: int
    t: float
    values: np.ndarray
    flags: int = 0
    version: int = BINARY_VERSION


def _check_time_seq(t: float, seq: int) -> None:
    if not isinstance(t, (int, float, np.floating)) or not math.isfinite(t):
        raise ProtocolError(f"frame time t must be a finite number of seconds, got {t!r}")
    if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or seq < 0:
        raise ProtocolError(f"frame seq must be a non-negative integer, got {seq!r}")


def _power_of_ten(decimals: int) -> float:
    # The factor np.round uses (numpy's power_of_ten): exact up to 1e8, then
    # repeated multiplication, so rint(v * f) / f is exactly np.round(v, decimals).
    n = abs(int(decimals))
    if n < 9:
        return float(10**n)
    value = 1e9
    for _ in range(n - 9):
        value *= 10.0
    return value


#: Rounded weights k / 10**decimals with |k| <= this many steps come from a
#: table of their texts; others are formatted one by one.
_TABLE_STEPS = {0: 10, 1: 100, 2: 1000, 3: 10_000, 4: 20_000}


@lru_cache(maxsize=8)
def _value_table(decimals: int) -> np.ndarray:
    """texts[k + K] = the JSON text of k / 10**decimals, for |k| <= K (object array)."""
    steps = _TABLE_STEPS[decimals]
    factor = _power_of_ten(decimals)
    ks = np.arange(-steps, steps + 1, dtype=np.float64)
    return np.array([float.__repr__(x) for x in (ks / factor + 0.0).tolist()], dtype=object)


@lru_cache(maxsize=8)
def _text_table(decimals: int):
    """:func:`_value_table` as the text kernel reads it."""
    from ..kernels.text import TextTable  # numba: imported when a many-stream encoder is made

    return TextTable(_value_table(decimals).tolist())


#: A frames message of at least this many values is filled in by the text
#: kernel (:mod:`dam_live.kernels.text`); fewer are joined in Python, which
#: is as fast for them and needs no numba.
_KERNEL_VALUES = 256


class JsonFrameEncoder:
    """JSON frame messages for a fixed list of streams and channel names.

    With one stream, :meth:`encode` returns the ``frame`` message that
    :func:`encode_json_frame` gives; with several, the ``frames`` message
    ``{"type":"frames","seq":..,"frames":[<frame>, ...]}`` holding one frame
    per stream, in order. The text is identical to building it with
    :mod:`json` (weights rounded like ``np.round(v, decimals)``, ``-0.0`` as
    ``0.0``, times rounded to microseconds, keys in the given order, a
    repeated name once with its last value), but each call costs a few
    vectorised NumPy operations and one ``str.join``: the constant text is
    computed here, and rounded weights within +-2 (4 decimals) are looked up
    in a table of their texts.

    Parameters
    ----------
    streams : sequence of (str, sequence of str)
        Each stream's name and channel names, in output order.
    decimals : int, default 4
        Weights are rounded to this many decimals.
    frames_message : bool, optional
        True: the ``frames`` message even for one stream; False: one stream
        only, as a ``frame`` message. Default: ``frame`` for one stream.

    Attributes
    ----------
    offsets : np.ndarray [shape=(n_streams + 1,), int]
        Stream *i*'s weights are ``values[offsets[i]:offsets[i + 1]]`` of
        the flat array :meth:`encode` takes.
    """

    def __init__(
        self,
        streams: Sequence[tuple[str, Sequence[str]]],
        *,
        decimals: int = JSON_DECIMALS,
        frames_message: bool | None = None,
    ) -> None:
        self.streams = tuple(str(name) for name, _ in streams)
        self.names = tuple(tuple(names) for _, names in streams)
        if not self.streams:
            raise ProtocolError("a JSON frame encoder needs at least one stream")
        several = len(self.streams) > 1 if frames_message is None else bool(frames_message)
        if len(self.streams) > 1 and not several:
            raise ProtocolError("several streams need the frames message (frames_message=True)")
        self.decimals = int(decimals)
        self._factor = _power_of_ten(self.decimals)
        sizes = [len(names) for names in self.names]
        self.offsets = np.concatenate(([0], np.cumsum(sizes))).astype(np.intp)
        self.size = int(self.offsets[-1])
        self._table = _value_table(self.decimals) if self.decimals in _TABLE_STEPS else None
        self._steps_limit = _TABLE_STEPS.get(self.decimals, 0)
        # The text alternates constant pieces and slots: (kind, index) with
        # kind 0 = seq, 1 = time of stream index, 2 = flat value index.
        consts: list[str] = []
        slots: list[tuple[int, int]] = []
        current: list[str] = []

        def text(piece: str) -> None:
            current.append(piece)

        def slot(kind: int, index: int) -> None:
            consts.append("".join(current))
            current.clear()
            slots.append((kind, index))

        take: list[int] = []
        if several:
            text('{"type":"frames","seq":')
            slot(0, 0)
            text(',"frames":[')
        for number, (stream, names) in enumerate(zip(self.streams, self.names)):
            if number:
                text(",")
            text('{"type":"frame","stream":%s,"t":' % _dumps(stream))
            slot(1, number)
            text(',"seq":')
            slot(0, 0)
            text(',"weights":{')
            # dict(zip(names, values)) semantics: first position, last value.
            last: dict = {}
            for index, name in enumerate(names):
                last[name] = index
            for position, (name, index) in enumerate(last.items()):
                key = _dumps({name: 0})[1:-3]  # the key exactly as json writes it
                text(("," if position else "") + key + ":")
                slot(2, len(take))
                take.append(int(self.offsets[number]) + index)
            text("}}")
        if several:
            text("]}")
        consts.append("".join(current))
        self._parts: list = [None] * (2 * len(consts) - 1)
        self._parts[0::2] = consts
        kinds = np.array([k for k, _ in slots], dtype=np.int8)
        self._n_slots = len(slots)
        self._seq_slots = np.flatnonzero(kinds == 0)
        self._time_slots = np.flatnonzero(kinds == 1)
        self._value_slots = np.flatnonzero(kinds == 2)
        self._single = not several  # slots: t, seq, values
        take_array = np.array(take, dtype=np.intp)
        identity = take_array.size == self.size and np.array_equal(take_array, np.arange(self.size))
        self._take = None if identity else take_array
        self._template = None
        if self._table is not None and len(take) >= _KERNEL_VALUES:
            from ..kernels.text import TextTemplate

            try:
                self._template = TextTemplate(consts, slots, _text_table(self.decimals))
            except DamLiveError:  # a name UTF-8 cannot hold (a lone surrogate): joined in Python
                self._template = None

    def encode(self, values: np.ndarray | Sequence[float], *, times: Sequence[float] | np.ndarray, seq: int) -> str:
        """The message for one tick.

        Parameters
        ----------
        values : array-like [shape=(offsets[-1],)]
            Every stream's weights, concatenated in stream order; finite.
        times : array-like [shape=(n_streams,)]
            Each stream's frame time, seconds; finite.
        seq : int
            Frame counter, >= 0.

        Raises
        ------
        ProtocolError
            Wrong shapes, a non-finite weight or time, a bad seq.
        """
        if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or seq < 0:
            raise ProtocolError(f"frame seq must be a non-negative integer, got {seq!r}")
        array = np.asarray(values, dtype=np.float64)
        if array.shape != (self.size,):
            raise ProtocolError(f"{self.size} channel values expected, got shape {array.shape}")
        try:
            time_list = np.asarray(times, dtype=np.float64).tolist()
        except (TypeError, ValueError):
            raise ProtocolError(f"frame times must be numbers of seconds, got {times!r}") from None
        if not isinstance(time_list, list) or len(time_list) != len(self.streams):
            raise ProtocolError(f"{len(self.streams)} frame times expected, got {times!r}")
        if self._take is not None:
            array = array[self._take]
        if self._template is not None:
            rows = self._table_rows(array)
            if rows is not None:  # every weight within the table: the kernel writes the text
                return self._template.fill(rows, self._time_texts(time_list), str(int(seq)))
        texts = self._value_texts(array)
        parts = self._parts.copy()  # the encoder stays reentrant
        if self._single:
            # One stream: the slots are t, seq, then the values, in order.
            parts[1::2] = [*self._time_texts(time_list), str(int(seq)),
                           *(texts.tolist() if isinstance(texts, np.ndarray) else texts)]
        else:
            fill = np.empty(self._n_slots, dtype=object)
            fill[self._value_slots] = texts
            fill[self._time_slots] = self._time_texts(time_list)
            fill[self._seq_slots] = str(int(seq))
            parts[1::2] = fill.tolist()
        return "".join(parts)

    def _steps(self, array: np.ndarray) -> tuple[np.ndarray, float, float]:
        """k = the rounded weight times 10**decimals, and its least and greatest
        (raises for a weight that is not finite or does not round)."""
        factor = self._factor
        steps = np.multiply(array, factor) if self.decimals >= 0 else np.divide(array, factor)
        np.rint(steps, out=steps)  # steps[i] = k: the value is k / factor (np.round's arithmetic)
        low, high = steps.min(), steps.max()  # NaN and inf fail both tests below
        if not (math.isfinite(low) and math.isfinite(high)):
            _, flat_names = self._flat_names()
            check_finite(array, flat_names)
            raise ProtocolError(
                f"a weight is too large to round to {self.decimals} decimals "
                f"(largest magnitude {float(np.abs(array).max())!r})"
            )
        return steps, low, high

    def _table_rows(self, array: np.ndarray) -> np.ndarray | None:
        """Each weight's row in the table of texts; None if there is no table
        for these decimals or a weight is outside it."""
        steps, low, high = self._steps(array)
        return self._rows(steps, low, high)

    def _rows(self, steps: np.ndarray, low: float, high: float) -> np.ndarray | None:
        limit = self._steps_limit
        if self._table is None or not (-limit <= low and high <= limit):
            return None
        return (steps + limit).astype(np.intp)

    def _value_texts(self, array: np.ndarray) -> np.ndarray | list[str]:
        if array.size == 0:
            return []
        steps, low, high = self._steps(array)
        rows = self._rows(steps, low, high)
        if rows is not None:
            return self._table[rows]
        # Outside the table (or no table for these decimals): format one by one.
        factor = self._factor
        rounded = (steps / factor if self.decimals >= 0 else steps * factor) + 0.0
        return [float.__repr__(v) for v in rounded.tolist()]

    def _flat_names(self) -> tuple[list[str], list[str]]:
        flat = [name for names in self.names for name in names]
        return flat, flat if self._take is None else [flat[i] for i in self._take]

    @staticmethod
    def _time_texts(times: list[float]) -> list[str]:
        texts: list[str] = []
        seen: dict[float, str] = {}
        for t in times:
            text = seen.get(t)
            if text is None:
                if not math.isfinite(t):
                    raise ProtocolError(f"frame time t must be a finite number of seconds, got {t!r}")
                text = seen[t] = float.__repr__(round(float(t), TIME_DECIMALS))
            texts.append(text)
        return texts


@lru_cache(maxsize=256)
def _cached_json_encoder(stream: str, names: tuple, decimals: int) -> JsonFrameEncoder:
    return JsonFrameEncoder([(stream, names)], decimals=decimals)


def encode_json_frame(
    names: Sequence[str],
    values: np.ndarray | Sequence[float],
    *,
    stream: str,
    t: float,
    seq: int,
    decimals: int = JSON_DECIMALS,
) -> str:
    """The JSON text frame for one frame of weights.

    Parameters
    ----------
    names : sequence of str
        Channel (target) names.
    values : array-like [shape=(len(names),)]
        Finite weights.
    stream : str
        Stream name.
    t : float
        Frame time, seconds.
    seq : int
        Frame counter, >= 0.
    decimals : int, default 4

    Servers sending many frames keep a :class:`JsonFrameEncoder`; this
    function caches one per (stream, names, decimals).
    """
    _check_time_seq(t, seq)
    encoder = _cached_json_encoder(str(stream), tuple(names), int(decimals))
    return encoder.encode(values, times=[float(t)], seq=int(seq))  # checks shape and finiteness


def _load_object(text: str | bytes, what: str) -> dict:
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ProtocolError(f"{what}: bad JSON: {error}") from None
    if not isinstance(data, dict):
        raise ProtocolError(f"{what}: expected a JSON object, got {type(data).__name__}")
    return data


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def decode_json_frame(text: str | bytes) -> JsonFrame:
    """Parse a JSON frame message (inverse of :func:`encode_json_frame`)."""
    data = _load_object(text, "frame message")
    if data.get("type") != FRAME_TYPE:
        raise ProtocolError(
            f"frame message: type must be {FRAME_TYPE!r}, got {data.get('type')!r}"
        )
    stream, t, seq, weights = (data.get(k) for k in ("stream", "t", "seq", "weights"))
    if not isinstance(stream, str):
        raise ProtocolError(f"frame message: stream must be a string, got {stream!r}")
    if not _is_number(t):
        raise ProtocolError(f"frame message: t must be a finite number, got {t!r}")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise ProtocolError(f"frame message: seq must be a non-negative integer, got {seq!r}")
    if not isinstance(weights, dict) or not all(_is_number(v) for v in weights.values()):
        raise ProtocolError("frame message: weights must be an object of finite numbers")
    return JsonFrame(stream, float(t), seq, {k: float(v) for k, v in weights.items()})


def encode_channels_message(names: Sequence[str], *, stream: str) -> str:
    """The JSON channels message naming the values of binary frames, in order."""
    names = list(names)
    if not all(isinstance(n, str) for n in names):
        raise ProtocolError("channel names must be strings")
    if len(names) > MAX_BINARY_CHANNELS:
        raise ProtocolError(f"{len(names)} channels; at most {MAX_BINARY_CHANNELS}")
    return _dumps({"type": CHANNELS_TYPE, "stream": str(stream), "channels": names})


def decode_channels_message(text: str | bytes) -> tuple[str, tuple[str, ...]]:
    """(stream, channel names) from a channels message."""
    data = _load_object(text, "channels message")
    if data.get("type") != CHANNELS_TYPE:
        raise ProtocolError(
            f"channels message: type must be {CHANNELS_TYPE!r}, got {data.get('type')!r}"
        )
    stream, channels = data.get("stream"), data.get("channels")
    if not isinstance(stream, str):
        raise ProtocolError(f"channels message: stream must be a string, got {stream!r}")
    if not isinstance(channels, list) or not all(isinstance(c, str) for c in channels):
        raise ProtocolError("channels message: channels must be a list of strings")
    return stream, tuple(channels)


def encode_error(code: str, message: str) -> str:
    """An error message for a client: ``{"type":"error","code":..,"message":..}``."""
    return _dumps({"type": ERROR_TYPE, "code": str(code), "message": str(message)})


def encode_welcome(client_id: int, *, format: str, server: str | None = None) -> str:
    """The reply to a successful hello: ``{"type":"welcome","client":id,"format":..}``,
    and ``"server"``: the replica's name, when it has one."""
    message = {"type": WELCOME_TYPE, "client": int(client_id), "format": str(format)}
    if server is not None:
        message["server"] = str(server)
    return _dumps(message)


def encode_binary_frame(
    values: np.ndarray | Sequence[float], *, t: float, seq: int, flags: int = 0
) -> bytes:
    """The binary (DAMF) frame for one frame of weights.

    Parameters
    ----------
    values : array-like [shape=(n,)], n <= 65535
        Finite weights, in the order of the channels message.
    t : float
        Frame time, seconds (float64).
    seq : int
        Frame counter >= 0; stored modulo 2**32.
    flags : int, default 0
        Reserved; 0-255.
    """
    _check_time_seq(t, seq)
    count = int(np.shape(values)[0]) if np.ndim(values) == 1 else -1
    if not 0 <= count <= MAX_BINARY_CHANNELS:
        raise ProtocolError(
            f"binary frame values must be 1-D with at most {MAX_BINARY_CHANNELS} entries, "
            f"got shape {np.shape(values)}"
        )
    array = as_float32(values, count, (), what="binary frame", dtype="<f4")
    if not 0 <= int(flags) <= 0xFF:
        raise ProtocolError(f"binary frame flags must fit a byte, got {flags!r}")
    header = BINARY_HEADER.pack(
        BINARY_MAGIC, BINARY_VERSION, int(flags), array.size, int(seq) % _SEQ_MODULUS, float(t)
    )
    return header + array.tobytes()


def decode_binary_frame(data: bytes) -> BinaryFrame:
    """Parse a binary (DAMF) frame.

    Raises
    ------
    ProtocolError
        Wrong magic or version, or a length that does not match the channel
        count.
    """
    data = bytes(data)
    if len(data) < BINARY_HEADER_SIZE:
        raise ProtocolError(f"binary frame is {len(data)} bytes, shorter than its header")
    magic, version, flags, count, seq, t = BINARY_HEADER.unpack_from(data)
    if magic != BINARY_MAGIC:
        raise ProtocolError(f"binary frame magic is {magic!r}, expected {BINARY_MAGIC!r}")
    if version != BINARY_VERSION:
        raise ProtocolError(f"binary frame version {version} is not supported")
    if len(data) != BINARY_HEADER_SIZE + 4 * count:
        raise ProtocolError(
            f"binary frame is {len(data)} bytes, expected {BINARY_HEADER_SIZE + 4 * count} "
            f"for {count} channels"
        )
    values = np.frombuffer(data, dtype="<f4", count=count, offset=BINARY_HEADER_SIZE)
    return BinaryFrame(seq, t, values.astype(np.float64), flags, version)


# -- audio -------------------------------------------------------------------------
@dataclass(frozen=True)
class AudioChunk:
    """A decoded ``audio`` message.

    Attributes
    ----------
    stream : str or None
    t : float or None
        Frame time of the first sample, seconds (None: "play now").
    rate : int
        Hz.
    encoding : str
        ``"pcm_s16le"`` or ``"f32le"``.
    samples : np.ndarray [shape=(N, channels)]
        int16 for ``pcm_s16le``, float32 for ``f32le``.
    """

    stream: str | None
    t: float | None
    rate: int
    encoding: str
    samples: np.ndarray

    @property
    def channels(self) -> int:
        return int(self.samples.shape[1])

    @property
    def duration(self) -> float:
        """Seconds."""
        return self.samples.shape[0] / self.rate


def _check_audio_format(rate: object, channels: object, encoding: object, what: str) -> None:
    low, high = AUDIO_RATE_RANGE
    if isinstance(rate, bool) or not isinstance(rate, (int, np.integer)) or not low <= rate <= high:
        raise ProtocolError(f"{what}: rate must be an integer {low}-{high} Hz, got {rate!r}")
    if isinstance(channels, bool) or not isinstance(channels, (int, np.integer)) or not 1 <= channels <= MAX_AUDIO_CHANNELS:
        raise ProtocolError(f"{what}: channels must be an integer 1-{MAX_AUDIO_CHANNELS}, got {channels!r}")
    if encoding not in AUDIO_ENCODINGS:
        raise ProtocolError(f"{what}: encoding must be one of {', '.join(AUDIO_ENCODINGS)}, got {encoding!r}")


def _audio_samples(samples: np.ndarray | Sequence[float], encoding: str) -> np.ndarray:
    """*samples* as a C-ordered (N, channels) array of the wire dtype."""
    array = np.asarray(samples)
    if array.ndim == 1:
        array = array[:, None]
    if array.ndim != 2:
        raise ProtocolError(f"audio samples must have shape (N,) or (N, channels), got {array.shape}")
    if array.dtype.kind in "iu":
        if array.size and (array.min() < -32768 or array.max() > 32767):
            raise ProtocolError("integer audio samples must fit int16 (-32768..32767)")
        if encoding == "pcm_s16le":
            return np.ascontiguousarray(array, dtype="<i2")
        return np.ascontiguousarray(array / 32768.0, dtype="<f4")
    if array.dtype.kind != "f":
        raise ProtocolError(f"audio samples must be integers (int16 scale) or floats (-1..1), got {array.dtype}")
    if not np.isfinite(array).all():
        raise ProtocolError("audio samples must be finite")
    if encoding == "f32le":
        return np.ascontiguousarray(array, dtype="<f4")
    # Full scale 1.0 = 32768, as the client decodes (v / 32768); clipped.
    return np.ascontiguousarray(np.clip(np.rint(array * 32768.0), -32768, 32767), dtype="<i2")


def encode_audio_message(
    samples: np.ndarray | Sequence[float],
    *,
    stream: str,
    t: float,
    rate: int,
    encoding: str = "pcm_s16le",
) -> str:
    """One ``audio`` message holding all of *samples*.

    Parameters
    ----------
    samples : array-like [shape=(N,) or (N, channels)]
        Integers on the int16 scale (full scale 32768) or floats with full
        scale 1.0 (clipped for ``pcm_s16le``); channels interleaved on the wire.
    stream : str
    t : float
        Frame time (the ``t`` of frame messages, seconds) at which the first
        sample must be heard.
    rate : int
        Hz, 3000-384000.
    encoding : {"pcm_s16le", "f32le"}, default "pcm_s16le"

    Raises
    ------
    ProtocolError
        A bad shape, rate, channel count or encoding, non-finite samples or
        time.
    """
    if not isinstance(t, (int, float, np.floating)) or isinstance(t, bool) or not math.isfinite(t):
        raise ProtocolError(f"audio t must be a finite number of seconds, got {t!r}")
    _check_audio_format(rate, 1, encoding, "audio")
    array = _audio_samples(samples, encoding)
    _check_audio_format(rate, array.shape[1], encoding, "audio")
    return _dumps(
        {
            "type": AUDIO_TYPE,
            "stream": str(stream),
            "t": round(float(t), TIME_DECIMALS),
            "rate": int(rate),
            "channels": int(array.shape[1]),
            "encoding": encoding,
            "data": base64.b64encode(array.tobytes()).decode("ascii"),
        }
    )


def encode_audio_messages(
    samples: np.ndarray | Sequence[float],
    *,
    stream: str,
    t: float,
    rate: int,
    encoding: str = "pcm_s16le",
    max_chunk_bytes: int = DEFAULT_AUDIO_CHUNK_BYTES,
) -> list[str]:
    """*samples* as consecutive ``audio`` messages of at most *max_chunk_bytes*
    sample bytes each; chunk *i* starting at sample *s_i* has
    ``t + s_i / rate``. Parameters as :func:`encode_audio_message`; no
    samples give no messages."""
    _check_audio_format(rate, 1, encoding, "audio")
    array = _audio_samples(samples, encoding)
    frame_bytes = array.shape[1] * AUDIO_ENCODINGS[encoding]
    if isinstance(max_chunk_bytes, bool) or not isinstance(max_chunk_bytes, int) or max_chunk_bytes < frame_bytes:
        raise ProtocolError(f"max_chunk_bytes must be an integer >= {frame_bytes}, got {max_chunk_bytes!r}")
    step = max_chunk_bytes // frame_bytes
    return [
        encode_audio_message(array[begin : begin + step], stream=stream, t=t + begin / rate, rate=rate, encoding=encoding)
        for begin in range(0, array.shape[0], step)
    ]


def encode_audio_stop(*, stream: str | None = None) -> str:
    """``{"type":"audio_stop","stream":..}``: stop the audio a client has scheduled."""
    body: dict = {"type": AUDIO_STOP_TYPE}
    if stream is not None:
        body["stream"] = str(stream)
    return _dumps(body)


def decode_audio_message(text: str | bytes) -> AudioChunk:
    """Parse an ``audio`` message (inverse of :func:`encode_audio_message`).

    ``channels`` defaults to 1 and ``encoding`` to ``"pcm_s16le"``, as
    clients read them.

    Raises
    ------
    ProtocolError
        Not an audio message, a bad format field, data that is not base64
        or not a whole number of sample frames.
    """
    data = _load_object(text, "audio message")
    if data.get("type") != AUDIO_TYPE:
        raise ProtocolError(f"audio message: type must be {AUDIO_TYPE!r}, got {data.get('type')!r}")
    stream, t = data.get("stream"), data.get("t")
    rate, channels = data.get("rate"), data.get("channels", 1)
    encoding = data.get("encoding", "pcm_s16le")
    if stream is not None and not isinstance(stream, str):
        raise ProtocolError(f"audio message: stream must be a string, got {stream!r}")
    if t is not None and not _is_number(t):
        raise ProtocolError(f"audio message: t must be a finite number, got {t!r}")
    _check_audio_format(rate, channels, encoding, "audio message")
    payload = data.get("data")
    if not isinstance(payload, str):
        raise ProtocolError("audio message: data must be a base64 string")
    try:
        raw = base64.b64decode(payload, validate=True)
    except (binascii.Error, ValueError):
        raise ProtocolError("audio message: data is not base64") from None
    frame_bytes = channels * AUDIO_ENCODINGS[encoding]
    if len(raw) % frame_bytes:
        raise ProtocolError(
            f"audio message: {len(raw)} bytes is not a whole number of {channels}-channel {encoding} frames"
        )
    dtype = "<i2" if encoding == "pcm_s16le" else "<f4"
    samples = np.frombuffer(raw, dtype=dtype).reshape(-1, channels)
    return AudioChunk(stream, None if t is None else float(t), int(rate), encoding, samples)
