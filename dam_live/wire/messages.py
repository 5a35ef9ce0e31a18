"""Inbound messages of the live server (JSON Lines / WebSocket text), as pure functions.

A client (a TTS bridge, a game, a test script) sends one JSON object per
message: on a WebSocket text frame, a line of ``dam-live serve --stdin``, or
the string argument of an OSC ``/dam/json`` message. Times are **seconds on
the stream clock** (see ``clients/PROTOCOL.md``); inside an utterance they are
relative to the utterance's start.

Accepted messages (:func:`parse_message`)::

    {"phoneme": "AA", "start": 0.12, "end": 0.20}               one event ("end" optional)
    {"type": "phonemes", "stream": "main", "phonemes": [...]}  a batch of events
    {"type": "utterance", "stream": "main", "start": "now"}    start an utterance (or a time)
    {"type": "end", "stream": "main", "t": 1.5}                the utterance ended ("t" optional)
    {"type": "interrupt", "stream": "main", "t": 1.2}          barge-in ("t" optional: now)
    {"type": "offset", "stream": "main", "seconds": 0.05}      sync offset
    {"type": "hello", "token": "..."}                          authenticate
    {"type": "ping"}                                           clock query
    {"type": "stats"}                                          the server's counters
    {"type": "pcm", "stream": "main", "rate": 16000, "data": "<base64>"}
                                                               audio the server recognises into phonemes

Every message may carry ``"id"`` (a string of at most 64 characters or an
integer), echoed in its reply. Phoneme messages may carry ``"alphabet"``:
``"arpabet"`` (default), ``"ipa"``, ``"oculus"``, ``"azure"`` or ``"polly"``.

Replies (:func:`encode_ack`, :func:`encode_error`)::

    {"type": "ack", "of": "utterance", "stream": "main", "t": 12.3456}
    {"type": "error", "code": "bad_time", "message": "..."}

Anything malformed raises :class:`~dam_live.errors.ProtocolError` whose
``code`` attribute is one of :data:`ERROR_CODES`; :func:`error_code` reads
it from any exception. Nothing here does I/O or keeps state: checks that
need the stream's history (time going backwards, unknown stream, rate
limits) are made by :mod:`dam_live.live.runner` with the same codes.

A WebSocket transport first screens each message with
:func:`check_transport_message` (text, size, a JSON object, ``hello``)
and hands everything but hello on, as text, to the runner.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Sequence, Union

from ..errors import EventError, PhonemeError, ProtocolError
from ..events import PhonemeEvent
from ..phonemes import canonical, ipa_to_phonemes, viseme_to_phoneme

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "DEFAULT_MAX_EVENTS",
    "MAX_ABS_TIME",
    "MAX_ID_LENGTH",
    "MAX_STREAM_NAME",
    "ALPHABETS",
    "MESSAGE_TYPES",
    "ERROR_CODES",
    "AUDIO_FORMATS",
    "AUDIO_RATES",
    "PcmMessage",
    "PhonemesMessage",
    "UtteranceMessage",
    "EndMessage",
    "InterruptMessage",
    "OffsetMessage",
    "HelloMessage",
    "PingMessage",
    "StatsMessage",
    "Message",
    "protocol_error",
    "error_code",
    "parse_message",
    "parse_object",
    "check_transport_message",
    "message_id_of",
    "message_from_osc",
    "encode_ack",
    "encode_error",
    "error_reply",
]

#: Largest accepted message, in bytes of UTF-8.
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024
#: Most phoneme events in one message.
DEFAULT_MAX_EVENTS = 512
#: Times beyond +-this many seconds (about 115 days) are rejected as bad_time.
MAX_ABS_TIME = 1e7
#: Longest offset accepted (seconds, either sign).
MAX_OFFSET = 10.0
MAX_ID_LENGTH = 64
MAX_STREAM_NAME = 64

ALPHABETS = ("arpabet", "ipa", "oculus", "azure", "polly")
MESSAGE_TYPES = ("phoneme", "phonemes", "utterance", "end", "interrupt", "offset", "hello", "ping", "stats", "pcm")
#: Raw sample formats of inbound audio (little-endian 16-bit integers, 32-bit floats).
AUDIO_FORMATS = ("s16le", "f32le")
#: Longest ``text`` of a pcm message, characters.
MAX_PCM_TEXT = 4000
#: Sample rates inbound audio may have, Hz.
AUDIO_RATES = (8000, 11025, 16000, 22050, 24000, 32000, 44100, 48000)

#: Error codes, and what each means (clients/PROTOCOL.md lists them too).
ERROR_CODES: dict[str, str] = {
    "too_large": "the message is over the size limit",
    "bad_encoding": "a binary message, or text that is not UTF-8",
    "bad_json": "not valid JSON (or nested too deeply)",
    "not_object": "the JSON is not an object",
    "unknown_type": "the type field names no known message",
    "missing_field": "a required field is missing",
    "bad_field": "a field has the wrong type or an invalid value",
    "bad_time": "a time is NaN, infinite, out of range, or an end is not after its start",
    "out_of_order": "events inside one message are not in time order",
    "unknown_phoneme": "a phoneme (or IPA / viseme symbol) is not known",
    "too_many_events": "more events in one message than allowed",
    "time_backwards": "an event starts before what the stream already has",
    "unknown_stream": "the stream name is not configured",
    "rate_limited": "too many events per second from this client",
    "unauthorized": "a token is required (send hello first) or the token is wrong",
    "internal": "the server failed to handle the message (a bug; it keeps running)",
    "bad_audio": "audio samples are NaN or infinite, or not whole frames",
    "audio_unavailable": "this server cannot recognise audio (pocketsphinx is not installed)",
    "busy": "the server already recognises as many audio streams as it allows",
    # Sent by the WebSocket transport (dam_live.live.websocket, through
    # check_transport_message) before a message reaches the runner:
    "binary_not_accepted": "a binary WebSocket message (send JSON text)",
    "bad_message": "the JSON is not an object (WebSocket transport)",
    "bad_format": "hello asked for a frame format other than json or binary",
    "unsupported": "this server takes no messages",
    "unavailable": "the server has as many clients as it takes (try again later)",
    "forbidden": "the stream has a token of its own and the message does not carry it",
}

#: Brackets opened in a row (JSON whitespace between allowed) that no message
#: of this protocol has (none nests deeper than 4): refused before json
#: recurses through them.
_DEEP_NESTING = 32
_OPENING = bytes.maketrans(b"{", b"[")
_JSON_WHITESPACE = b" \t\n\r"


def _nested_too_deeply(text: str) -> bool:
    """Whether *text* opens :data:`_DEEP_NESTING` brackets in a row.

    Linear and in C throughout (a regular expression took 1.5 ms on a 30 kB
    batch, which let floods of batches starve the frame clock): brackets
    become one kind, whitespace goes, and a run of them is a substring."""
    if text.count("[") + text.count("{") < _DEEP_NESTING:
        return False
    squeezed = text.encode("utf-8", "surrogatepass").translate(_OPENING, _JSON_WHITESPACE)
    return b"[" * _DEEP_NESTING in squeezed

_dumps = json.JSONEncoder(ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode


# -- messages -----------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class PhonemesMessage:
    """Events for one stream (a single-event message gives one event).

    ``events`` are in time order, times as sent (relative to the current
    utterance's start if one was started).
    """

    stream: str | None
    events: tuple[PhonemeEvent, ...]
    id: str | int | None = None
    single: bool = False
    token: str | None = None

    type = "phonemes"


@dataclass(frozen=True, slots=True)
class UtteranceMessage:
    """Start an utterance: later event times are relative to *start*
    (stream-clock seconds; ``None`` = the moment the server handles it)."""

    stream: str | None
    start: float | None
    id: str | int | None = None
    token: str | None = None

    type = "utterance"


@dataclass(frozen=True, slots=True)
class EndMessage:
    """The utterance ended at *t* (relative like events; ``None`` = now):
    an open onset-only event is closed there."""

    stream: str | None
    t: float | None
    id: str | int | None = None
    token: str | None = None

    type = "end"


@dataclass(frozen=True, slots=True)
class InterruptMessage:
    """Barge-in at *t* (relative like events; ``None`` = now): fade to rest."""

    stream: str | None
    t: float | None
    id: str | int | None = None
    token: str | None = None

    type = "interrupt"


@dataclass(frozen=True, slots=True)
class OffsetMessage:
    """Set the stream's sync offset: positive delays the mouth (seconds)."""

    stream: str | None
    seconds: float
    id: str | int | None = None
    token: str | None = None

    type = "offset"


@dataclass(frozen=True, slots=True)
class PcmMessage:
    """A chunk of a stream's audio for the server to recognise (``listen`` over
    the wire). ``pcm`` is the raw bytes (base64-decoded), whole frames of
    *channels* samples in *format*; the chunks of one audio stream follow
    one another without gaps; ``t`` places the first chunk's first sample
    (utterance-relative seconds; default: the chunk ends now); ``end``
    closes the audio stream (its last phone ends). With ``text`` (the words
    of the audio up to the next ``end``: a TTS service's chunk), the audio
    is buffered and force-aligned to the words at ``end`` instead of
    recognised as it comes."""

    stream: str | None
    pcm: bytes
    rate: int
    format: str = "s16le"
    channels: int = 1
    t: float | None = None
    end: bool = False
    text: str | None = None
    id: str | int | None = None
    token: str | None = None

    type = "pcm"


@dataclass(frozen=True, slots=True)
class HelloMessage:
    """Authenticate (and optionally ask for a frame format, passed through)."""

    token: str | None
    format: str | None = None
    id: str | int | None = None

    type = "hello"


@dataclass(frozen=True, slots=True)
class PingMessage:
    """Ask for the server's stream clock (the ack carries ``t``)."""

    id: str | int | None = None

    type = "ping"


@dataclass(frozen=True, slots=True)
class StatsMessage:
    """Ask for the server's counters (the ack carries ``stats``)."""

    id: str | int | None = None

    type = "stats"


Message = Union[
    PhonemesMessage, UtteranceMessage, EndMessage, InterruptMessage, OffsetMessage, HelloMessage,
    PingMessage, StatsMessage, PcmMessage,
]


# -- errors -------------------------------------------------------------------
def protocol_error(code: str, message: str) -> ProtocolError:
    """A ProtocolError carrying ``code`` (one of :data:`ERROR_CODES`)."""
    return ProtocolError(message, code=code if code in ERROR_CODES else "bad_field")


def error_code(error: BaseException) -> str:
    """The protocol code of *error*: its ``code``, else a code by exception kind."""
    code = getattr(error, "code", None)
    if isinstance(code, str) and code in ERROR_CODES:
        return code
    if isinstance(error, PhonemeError):
        return "unknown_phoneme"
    if isinstance(error, EventError):
        return "bad_time"
    if isinstance(error, ProtocolError):
        return "bad_field"
    return "internal"


# -- parsing ------------------------------------------------------------------
def _reject_constant(name: str) -> float:
    # json.loads accepts NaN / Infinity by default: keep them as floats so the
    # field checks answer with bad_time instead of a confusing bad_json.
    return float(name.replace("Infinity", "inf"))


_decoder = json.JSONDecoder(parse_constant=_reject_constant)


def parse_message(
    data: str | bytes | bytearray | memoryview,
    *,
    max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    max_events: int = DEFAULT_MAX_EVENTS,
) -> Message:
    """Parse one inbound message.

    Parameters
    ----------
    data : str or bytes
        The JSON text (bytes must be UTF-8; a binary WebSocket frame is
        passed as bytes and is accepted only if it is UTF-8 JSON).
    max_bytes : int, default 65536
        Messages longer than this (in UTF-8 bytes) are rejected unparsed.
    max_events : int, default 512
        Most phoneme events in one message.

    Returns
    -------
    Message
        One of the message dataclasses of this module.

    Raises
    ------
    ProtocolError
        With ``code`` set (see :data:`ERROR_CODES`).
    """
    if isinstance(data, (bytes, bytearray, memoryview)):
        raw = bytes(data)
        if len(raw) > max_bytes:
            raise protocol_error("too_large", f"message is {len(raw)} bytes; the limit is {max_bytes}")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise protocol_error(
                "bad_encoding", "binary data is not accepted: send JSON text (UTF-8)"
            ) from None
    elif isinstance(data, str):
        text = data
        # A str of n characters is at least n bytes; only measure when it could be over.
        if len(text) > max_bytes // 4 and len(text.encode("utf-8", "surrogatepass")) > max_bytes:
            raise protocol_error("too_large", f"message is over the {max_bytes}-byte limit")
    else:
        raise protocol_error("bad_encoding", f"expected text, got {type(data).__name__}")
    if _nested_too_deeply(text):
        raise protocol_error("bad_json", "not valid JSON: nested too deeply")
    try:
        value = _decoder.decode(text.strip())
    except json.JSONDecodeError as error:
        raise protocol_error("bad_json", f"not valid JSON: {error.msg} at character {error.pos}") from None
    except (RecursionError, ValueError) as error:  # absurd nesting, a 5000-digit integer
        raise protocol_error("bad_json", f"not valid JSON: {type(error).__name__}") from None
    return parse_object(value, max_events=max_events)


def parse_object(value: Any, *, max_events: int = DEFAULT_MAX_EVENTS) -> Message:
    """Like :func:`parse_message`, for an already decoded JSON value."""
    if not isinstance(value, dict):
        raise protocol_error("not_object", f"expected a JSON object, got {_json_type(value)}")
    kind = value.get("type")
    message_id = _id(value)
    if kind is None:
        if "phoneme" in value:
            kind = "phoneme"
        else:
            raise protocol_error(
                "missing_field", "missing 'type' (or 'phoneme' for a single event)"
            )
    if not isinstance(kind, str):
        raise protocol_error("bad_field", f"type must be a string, got {_json_type(kind)}")
    if kind == "phoneme":
        alphabet = _alphabet(value)
        events = _events([value], alphabet, max_events, single=True)
        return PhonemesMessage(_stream(value), tuple(events), message_id, single=True, token=_stream_token(value))
    if kind == "phonemes":
        items = value.get("phonemes")
        if items is None:
            raise protocol_error("missing_field", "phonemes message without a 'phonemes' list")
        if not isinstance(items, list):
            raise protocol_error("bad_field", f"phonemes must be a list, got {_json_type(items)}")
        if len(items) > max_events:
            raise protocol_error(
                "too_many_events", f"{len(items)} events in one message; the limit is {max_events}"
            )
        events = _events(items, _alphabet(value), max_events)
        return PhonemesMessage(_stream(value), tuple(events), message_id, token=_stream_token(value))
    if kind == "utterance":
        start = value.get("start", "now")
        return UtteranceMessage(_stream(value), None if start == "now" else _time(start, "start"), message_id,
                                token=_stream_token(value))
    if kind == "end":
        return EndMessage(_stream(value), _optional_time(value, "t"), message_id, token=_stream_token(value))
    if kind == "interrupt":
        return InterruptMessage(_stream(value), _optional_time(value, "t"), message_id, token=_stream_token(value))
    if kind == "offset":
        if "seconds" not in value:
            raise protocol_error("missing_field", "offset message without 'seconds'")
        seconds = _number(value["seconds"], "seconds")
        if not abs(seconds) <= MAX_OFFSET:
            raise protocol_error("bad_time", f"offset must be within +-{MAX_OFFSET} s, got {seconds!r}")
        return OffsetMessage(_stream(value), seconds, message_id, token=_stream_token(value))
    if kind == "hello":
        token = value.get("token")
        if token is not None and not isinstance(token, str):
            raise protocol_error("bad_field", f"token must be a string, got {_json_type(token)}")
        fmt = value.get("format")
        if fmt is not None and not isinstance(fmt, str):
            raise protocol_error("bad_field", f"format must be a string, got {_json_type(fmt)}")
        return HelloMessage(token, fmt, message_id)
    if kind == "pcm":
        return _pcm(value, message_id)
    if kind == "ping":
        return PingMessage(message_id)
    if kind == "stats":
        return StatsMessage(message_id)
    raise protocol_error(
        "unknown_type",
        f"unknown message type {kind[:40]!r}; expected one of {', '.join(MESSAGE_TYPES)}",
    )


def _pcm(value: dict, message_id: str | int | None) -> PcmMessage:
    import base64
    import binascii

    rate = value.get("rate")
    if rate is None:
        raise protocol_error("missing_field", "pcm message without 'rate' (Hz)")
    if isinstance(rate, bool) or rate not in AUDIO_RATES:
        raise protocol_error("bad_field", f"rate must be one of {', '.join(map(str, AUDIO_RATES))} Hz, got {str(rate)[:20]}")
    fmt = value.get("format", "s16le")
    if fmt not in AUDIO_FORMATS:
        raise protocol_error("bad_field", f"format must be one of {', '.join(AUDIO_FORMATS)}, got {str(fmt)[:20]!r}")
    channels = value.get("channels", 1)
    if isinstance(channels, bool) or not isinstance(channels, int) or not 1 <= channels <= 8:
        raise protocol_error("bad_field", f"channels must be an integer 1-8, got {str(channels)[:20]}")
    end = value.get("end", False)
    if not isinstance(end, bool):
        raise protocol_error("bad_field", f"end must be true or false, got {_json_type(end)}")
    data = value.get("data", "")
    if not isinstance(data, str):
        raise protocol_error("bad_field", f"data must be a base64 string, got {_json_type(data)}")
    if not data and not end:
        raise protocol_error("missing_field", "pcm message without 'data' (base64 PCM); send end: true to close")
    try:
        pcm = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        raise protocol_error("bad_field", "data is not valid base64") from None
    text = value.get("text")
    if text is not None and (not isinstance(text, str) or len(text) > MAX_PCM_TEXT):
        raise protocol_error("bad_field", f"text must be a string of at most {MAX_PCM_TEXT} characters")
    frame = (2 if fmt == "s16le" else 4) * channels
    if len(pcm) % frame:
        raise protocol_error("bad_audio", f"{len(pcm)} bytes is not a whole number of {frame}-byte {fmt} frames")
    return PcmMessage(_stream(value), pcm, int(rate), fmt, channels, _optional_time(value, "t"), end, text, message_id,
                      token=_stream_token(value))


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    return "an object"


def _id(value: dict) -> str | int | None:
    message_id = value.get("id")
    if message_id is None:
        return None
    if isinstance(message_id, bool) or not isinstance(message_id, (str, int)):
        raise protocol_error("bad_field", f"id must be a string or an integer, got {_json_type(message_id)}")
    if isinstance(message_id, str) and len(message_id) > MAX_ID_LENGTH:
        raise protocol_error("bad_field", f"id is longer than {MAX_ID_LENGTH} characters")
    if isinstance(message_id, int) and abs(message_id) >= 2**53:
        raise protocol_error("bad_field", "id integer is out of range")
    return message_id


def _stream_token(value: dict) -> str | None:
    """The ``token`` a message for a stream with its own token carries."""
    token = value.get("token")
    if token is None:
        return None
    if not isinstance(token, str) or not 0 < len(token) <= 256:
        raise protocol_error("bad_field", "token must be a string of 1-256 characters")
    return token


def _stream(value: dict) -> str | None:
    stream = value.get("stream")
    if stream is None:
        return None
    if not isinstance(stream, str) or not stream:
        raise protocol_error("bad_field", f"stream must be a non-empty string, got {_json_type(stream)}")
    if len(stream) > MAX_STREAM_NAME:
        raise protocol_error("bad_field", f"stream name is longer than {MAX_STREAM_NAME} characters")
    return stream


def _alphabet(value: dict) -> str:
    alphabet = value.get("alphabet", "arpabet")
    if alphabet not in ALPHABETS:
        raise protocol_error(
            "bad_field", f"alphabet must be one of {', '.join(ALPHABETS)}, got {str(alphabet)[:40]!r}"
        )
    return alphabet


def _number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise protocol_error("bad_field", f"{field} must be a number, got {_json_type(value)}")
    number = float(value)
    if not math.isfinite(number):
        raise protocol_error("bad_time", f"{field} must be finite, got {value!r}")
    return number


def _time(value: Any, field: str) -> float:
    seconds = _number(value, field)
    if not abs(seconds) <= MAX_ABS_TIME:
        raise protocol_error("bad_time", f"{field} = {seconds!r} s is out of range (|t| <= {MAX_ABS_TIME:g})")
    return seconds


def _optional_time(value: dict, field: str) -> float | None:
    t = value.get(field)
    return None if t is None or t == "now" else _time(t, field)


def _symbols(symbol: Any, alphabet: str) -> list[str]:
    """Canonical phonemes for one symbol of *alphabet* (IPA may give several)."""
    if alphabet == "azure":
        if isinstance(symbol, bool) or not isinstance(symbol, (int, str)):
            raise protocol_error("bad_field", f"azure viseme must be an id, got {_json_type(symbol)}")
    elif alphabet == "oculus":
        if isinstance(symbol, bool) or not isinstance(symbol, (int, str)):
            raise protocol_error("bad_field", f"oculus viseme must be a name or index, got {_json_type(symbol)}")
    elif not isinstance(symbol, str):
        raise protocol_error("bad_field", f"phoneme must be a string, got {_json_type(symbol)}")
    try:
        if alphabet == "arpabet":
            return [canonical(symbol)]
        if alphabet == "ipa":
            phones = ipa_to_phonemes(symbol)
            return phones or ["sil"]
        return [viseme_to_phoneme(symbol, alphabet)]  # type: ignore[arg-type]
    except PhonemeError as error:
        shown = str(symbol)[:40]
        raise protocol_error("unknown_phoneme", f"unknown {alphabet} symbol {shown!r}: {error}") from None


def _events(items: Sequence[Any], alphabet: str, max_events: int, *, single: bool = False) -> list[PhonemeEvent]:
    events: list[PhonemeEvent] = []
    previous: float | None = None
    for index, item in enumerate(items):
        where = f"phonemes[{index}]" if single is False else "event"
        if not isinstance(item, dict):
            raise protocol_error("bad_field", f"{where} must be an object, got {_json_type(item)}")
        if "phoneme" not in item:
            raise protocol_error("missing_field", f"{where} has no 'phoneme'")
        if "start" not in item:
            raise protocol_error("missing_field", f"{where} has no 'start'")
        start = _time(item["start"], f"{where}.start")
        end = None if item.get("end") is None else _time(item["end"], f"{where}.end")
        if end is not None and not end > start:
            raise protocol_error("bad_time", f"{where}: end ({end!r}) must be after start ({start!r})")
        if previous is not None and start < previous - 1e-3:
            raise protocol_error(
                "out_of_order", f"{where} starts at {start!r} s, before the previous event ends ({previous!r} s)"
            )
        phones = _symbols(item["phoneme"], alphabet)
        if end is None or len(phones) == 1:
            # An onset-only IPA token that expands to several phonemes keeps
            # only the first: the others have no time of their own.
            events.append(PhonemeEvent(phones[0], start, end))
        else:
            step = (end - start) / len(phones)
            for k, phone in enumerate(phones):
                events.append(
                    PhonemeEvent(phone, start + k * step, end if k == len(phones) - 1 else start + (k + 1) * step)
                )
        if len(events) > max_events:
            raise protocol_error("too_many_events", f"more than {max_events} events in one message")
        previous = end if end is not None else start + 1e-6
    return events


def check_transport_message(
    data: Any, *, max_bytes: int | None = DEFAULT_MAX_MESSAGE_BYTES, parse_all: bool = True
) -> HelloMessage | None:
    """The WebSocket transport's checks of one inbound message.

    Parameters
    ----------
    data : str or bytes
        The message as received (a binary WebSocket message is bytes).
    max_bytes : int or None, default 65536
        Longest accepted message in UTF-8 bytes; None: no limit.
    parse_all : bool, default True
        False when what the transport hands on is parsed anyway (the
        runner's :func:`parse_message`, which answers ``bad_json`` and
        ``not_object`` itself): only a text that may be a hello is parsed
        here, so a message is decoded once, after the runner's budget.

    Returns
    -------
    HelloMessage or None
        The hello, for the transport to handle (its token and frame format
        are taken as sent: a token that is not a string is a wrong one, a
        format that is not one the transport offers is answered
        ``bad_format`` by it); None for any other JSON object, which the
        transport hands on, as the text it got, to the runner.

    Raises
    ------
    ProtocolError
        ``binary_not_accepted`` (bytes), ``too_large``, ``bad_json`` or
        ``bad_message`` (not an object): the transport sends
        :func:`~dam_live.wire.frames.encode_error` of the code and message.
    """
    if not isinstance(data, str):
        raise protocol_error("binary_not_accepted", "send JSON text messages")
    if max_bytes is not None and (
        len(data) > max_bytes or (4 * len(data) > max_bytes and len(data.encode("utf-8")) > max_bytes)
    ):
        raise protocol_error("too_large", f"messages are limited to {max_bytes} bytes")
    if _nested_too_deeply(data):  # refused before json recurses through it (a CPU attack)
        raise protocol_error("bad_json", "not JSON: nested too deeply")
    if not parse_all and HelloMessage.type not in data and "\\u" not in data:
        # Not a hello (one spelt with escapes is parsed below): the runner parses it,
        # once, after its event budget has been charged, and answers what is wrong.
        return None
    try:
        value = json.loads(data)
    except RecursionError:  # "[" * 30000 fits the size limit; json recurses per level
        raise protocol_error("bad_json", "not JSON: nested too deeply") from None
    except ValueError as error:
        raise protocol_error("bad_json", f"not JSON: {error}") from None
    if not isinstance(value, dict):
        raise protocol_error("bad_message", "a message must be a JSON object")
    if value.get("type") != HelloMessage.type:
        return None
    return HelloMessage(value.get("token"), value.get("format"))


def message_id_of(data: Any, *, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> str | int | None:
    """The valid ``id`` of a message that failed to parse, if it has one
    (so its error reply can echo it); never raises."""
    try:
        if isinstance(data, (bytes, bytearray, memoryview)):
            data = bytes(data).decode("utf-8")
        if not isinstance(data, str) or len(data) > max_bytes:
            return None
        value = _decoder.decode(data.strip())
        return _id(value) if isinstance(value, dict) else None
    except (ValueError, RecursionError, ProtocolError, UnicodeDecodeError):
        return None


# -- OSC in -------------------------------------------------------------------
def message_from_osc(
    address: str, args: Sequence[Any], *, max_events: int = DEFAULT_MAX_EVENTS
) -> Message:
    """The message an OSC datagram carries (``dam-live serve --osc-in``).

    Addresses (``<stream>`` is optional; without it the default stream)::

        /dam/json s                         any JSON message of this module
        /dam/phoneme[/<stream>] s f [f]     phoneme (ARPAbet), start, end
        /dam/utterance[/<stream>] [f]       start an utterance at t (default now)
        /dam/end[/<stream>] [f]             the utterance ended
        /dam/interrupt[/<stream>] [f]       barge-in
        /dam/offset[/<stream>] f            sync offset, seconds
        /dam/ping

    Raises
    ------
    ProtocolError
        With ``code`` set, as :func:`parse_message`.
    """
    if not isinstance(address, str) or not address.startswith("/dam/"):
        raise protocol_error("unknown_type", f"OSC address {str(address)[:60]!r} is not under /dam/")
    parts = address.split("/")[2:]
    kind, rest = parts[0], parts[1:]
    if len(rest) > 1:
        raise protocol_error("unknown_type", f"OSC address {address[:60]!r}: use /dam/<kind>[/<stream>]")
    stream = rest[0] if rest else None
    if stream is not None and not stream:
        raise protocol_error("bad_field", "empty stream name in the OSC address")
    args = list(args)
    if kind == "json":
        if len(args) != 1 or not isinstance(args[0], str):
            raise protocol_error("bad_field", "/dam/json takes one string argument")
        return parse_message(args[0], max_events=max_events)
    body: dict[str, Any] = {} if stream is None else {"stream": stream}
    if kind == "phoneme":
        if len(args) not in (2, 3):
            raise protocol_error("bad_field", "/dam/phoneme takes phoneme, start [, end]")
        body.update(type="phoneme", phoneme=args[0], start=args[1])
        if len(args) == 3:
            body["end"] = args[2]
    elif kind in ("utterance", "end", "interrupt"):
        if len(args) > 1:
            raise protocol_error("bad_field", f"/dam/{kind} takes at most one time")
        body["type"] = kind
        if args:
            body["start" if kind == "utterance" else "t"] = args[0]
    elif kind == "offset":
        if len(args) != 1:
            raise protocol_error("bad_field", "/dam/offset takes one number of seconds")
        body.update(type="offset", seconds=args[0])
    elif kind == "ping":
        body = {"type": "ping"}
    else:
        raise protocol_error("unknown_type", f"unknown OSC address {address[:60]!r}")
    return parse_object(body, max_events=max_events)


# -- replies ------------------------------------------------------------------
def encode_ack(of: str, *, id: str | int | None = None, **fields: Any) -> str:
    """``{"type":"ack","of":<message type>, ...fields}``; *id* echoed when given.

    Float fields are rounded to microseconds; ``None`` fields are left out.
    """
    body: dict[str, Any] = {"type": "ack", "of": str(of)}
    if id is not None:
        body["id"] = id
    for key, value in fields.items():
        if value is None:
            continue
        if isinstance(value, float):
            value = round(value, 6) if math.isfinite(value) else None
        body[key] = value
    return _dumps(body)


def encode_error(code: str, message: str, *, id: str | int | None = None) -> str:
    """``{"type":"error","code":..,"message":..}`` (plus ``id`` when given)."""
    body: dict[str, Any] = {"type": "error", "code": str(code), "message": str(message)[:500]}
    if id is not None:
        body["id"] = id
    return _dumps(body)


def error_reply(error: BaseException, *, id: str | int | None = None) -> str:
    """The error message answering *error* (its code via :func:`error_code`)."""
    code = error_code(error)
    message = str(error) if code != "internal" else f"{type(error).__name__} while handling the message"
    return encode_error(code, message, id=id)

