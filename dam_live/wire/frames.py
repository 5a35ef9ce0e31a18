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

All functions are pure; decoders raise :class:`~dam_live.errors.ProtocolError`.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import ProtocolError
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
    "JsonFrame",
    "BinaryFrame",
    "encode_json_frame",
    "decode_json_frame",
    "encode_channels_message",
    "decode_channels_message",
    "encode_error",
    "encode_welcome",
    "encode_binary_frame",
    "decode_binary_frame",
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


def _values(names: Sequence[str], values: np.ndarray | Sequence[float]) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (len(names),):
        raise ProtocolError(f"{len(names)} channel names but values of shape {array.shape}")
    check_finite(array, names)
    return array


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
    """
    _check_time_seq(t, seq)
    array = _values(names, values)
    # Vectorised rounding (k / 10**decimals prints with <= decimals digits);
    # "+ 0.0" turns -0.0 into 0.0.
    rounded = (np.round(array, decimals) + 0.0).tolist()
    return _dumps(
        {
            "type": FRAME_TYPE,
            "stream": str(stream),
            "t": round(float(t), TIME_DECIMALS),
            "seq": int(seq),
            "weights": dict(zip(names, rounded)),
        }
    )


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


def encode_welcome(client_id: int, *, format: str) -> str:
    """The reply to a successful hello: ``{"type":"welcome","client":id,"format":..}``."""
    return _dumps({"type": WELCOME_TYPE, "client": int(client_id), "format": str(format)})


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
