"""Pure parsing for the dam_live Blender add-on (standard library only, no bpy).

Blender ships its own Python without dam_live, python-osc or websockets, so
the add-on carries the little it needs:

- OSC 1.0 packets (messages and bundles) and the VMC blend-shape protocol:
  ``/VMC/Ext/Blend/Val`` (string name, float value) per shape, then
  ``/VMC/Ext/Blend/Apply`` -- :func:`parse_osc_packet`, :class:`VmcFrameAssembler`.
- dam_live's WebSocket frame messages (JSON ``frame`` / ``frames`` /
  ``channels`` and the binary ``DAMF`` frame) -- :class:`FrameMessageReader`.
- A minimal WebSocket (RFC 6455) client codec: the opening handshake and
  frame encoding/decoding -- :func:`handshake_request`,
  :func:`check_handshake_response`, :func:`encode_frame`, :class:`FrameDecoder`.
- Matching incoming names to a mesh's shape keys -- :func:`normalize_arkit_name`,
  :func:`match_shape_keys`.

Nothing here does I/O; malformed input raises :class:`ParseError` (or is
counted by the stateful readers), never anything else.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import struct

__all__ = [
    "BLEND_VAL_ADDRESS",
    "BLEND_APPLY_ADDRESS",
    "ARKIT_NAMES",
    "ParseError",
    "parse_osc_packet",
    "VmcFrameAssembler",
    "decode_binary_frame",
    "FrameMessageReader",
    "normalize_arkit_name",
    "match_shape_keys",
    "handshake_request",
    "check_handshake_response",
    "encode_frame",
    "FrameDecoder",
    "OP_TEXT",
    "OP_BINARY",
    "OP_CLOSE",
    "OP_PING",
    "OP_PONG",
]

BLEND_VAL_ADDRESS = "/VMC/Ext/Blend/Val"
BLEND_APPLY_ADDRESS = "/VMC/Ext/Blend/Apply"
BUNDLE_TAG = b"#bundle\x00"
MAX_BUNDLE_DEPTH = 8
#: Most distinct names one VMC frame may hold before Apply (bounds memory).
MAX_FRAME_NAMES = 1024

ARKIT_NAMES = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft",
    "EyeSquintLeft", "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight",
    "EyeLookOutRight", "EyeLookUpRight", "EyeSquintRight", "EyeWideRight", "JawForward",
    "JawLeft", "JawRight", "JawOpen", "MouthClose", "MouthFunnel", "MouthPucker", "MouthLeft",
    "MouthRight", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft", "MouthFrownRight",
    "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft",
    "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft",
    "MouthUpperUpRight", "BrowDownLeft", "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft",
    "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft", "CheekSquintRight", "NoseSneerLeft",
    "NoseSneerRight", "TongueOut",
)  # fmt: skip
_ARKIT_BY_KEY = {name.lower(): name for name in ARKIT_NAMES}


def _finite_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


class ParseError(ValueError):
    """Malformed OSC, VMC, frame message or WebSocket data."""


# -- OSC / VMC -------------------------------------------------------------------


def _read_string(data: bytes, at: int) -> tuple[str, int]:
    end = data.find(b"\x00", at)
    if end < 0:
        raise ParseError(f"OSC string at byte {at} has no terminating NUL")
    try:
        text = data[at:end].decode("utf-8")
    except UnicodeDecodeError:
        raise ParseError(f"OSC string at byte {at} is not UTF-8") from None
    return text, (end + 4) & ~3  # NUL-terminated, padded to 4 bytes


def _parse_message(data: bytes) -> tuple[str, tuple]:
    address, at = _read_string(data, 0)
    if not address.startswith("/"):
        raise ParseError(f"OSC address {address[:40]!r} does not start with '/'")
    if at >= len(data):
        return address, ()  # no type tag string (old OSC): no arguments
    tags, at = _read_string(data, at)
    if not tags.startswith(","):
        raise ParseError(f"OSC type tags {tags[:20]!r} do not start with ','")
    args = []
    for tag in tags[1:]:
        if tag in "if":
            if at + 4 > len(data):
                raise ParseError("OSC message ends inside an argument")
            args.append(struct.unpack_from(">i" if tag == "i" else ">f", data, at)[0])
            at += 4
        elif tag in "hd":
            if at + 8 > len(data):
                raise ParseError("OSC message ends inside an argument")
            args.append(struct.unpack_from(">q" if tag == "h" else ">d", data, at)[0])
            at += 8
        elif tag == "s":
            text, at = _read_string(data, at)
            args.append(text)
        elif tag == "b":
            if at + 4 > len(data):
                raise ParseError("OSC message ends inside a blob size")
            size = struct.unpack_from(">i", data, at)[0]
            if size < 0 or at + 4 + size > len(data):
                raise ParseError("OSC blob size runs past the message")
            args.append(bytes(data[at + 4 : at + 4 + size]))
            at += 4 + ((size + 3) & ~3)
        elif tag in "TFN":
            args.append({"T": True, "F": False, "N": None}[tag])
        else:
            raise ParseError(f"unsupported OSC type tag {tag!r}")
        if at > len(data):
            raise ParseError("OSC message ends inside its padding")
    return address, tuple(args)


def parse_osc_packet(data: bytes, *, _depth: int = 0) -> list[tuple[str, tuple]]:
    """The messages of one OSC packet, bundles flattened in order.

    Parameters
    ----------
    data : bytes
        One UDP datagram.

    Returns
    -------
    list of (address, args)
        args are str, int, float (Python float of the float32), bytes, bool or None.

    Raises
    ------
    ParseError
        Truncated or malformed data, an unknown type tag, bundles nested
        deeper than 8.
    """
    data = bytes(data)
    if data.startswith(b"#"):
        if not data.startswith(BUNDLE_TAG) or len(data) < 16:
            raise ParseError("malformed OSC bundle header")
        if _depth >= MAX_BUNDLE_DEPTH:
            raise ParseError(f"OSC bundles nested deeper than {MAX_BUNDLE_DEPTH}")
        messages = []
        at = 16  # tag and time tag (ignored: VMC senders use "immediately")
        while at < len(data):
            if at + 4 > len(data):
                raise ParseError("OSC bundle ends inside an element size")
            size = struct.unpack_from(">i", data, at)[0]
            if size <= 0 or size % 4 or at + 4 + size > len(data):
                raise ParseError(f"OSC bundle element of {size} bytes does not fit")
            messages.extend(parse_osc_packet(data[at + 4 : at + 4 + size], _depth=_depth + 1))
            at += 4 + size
        return messages
    if len(data) % 4 or not data:
        raise ParseError(f"an OSC message is a multiple of 4 bytes, got {len(data)}")
    return [_parse_message(data)]


class VmcFrameAssembler:
    """Collects ``/VMC/Ext/Blend/Val`` values and returns a frame at each Apply.

    Feed every datagram to :meth:`feed`; it returns ``{name: value}`` when the
    datagram carried an Apply (values collected since the previous Apply,
    over any number of datagrams -- split bundles and unbundled senders
    alike), else None. Malformed datagrams and bad Val arguments are counted
    in :attr:`stats` and skipped; other OSC addresses are ignored.
    """

    def __init__(self, *, max_names: int = MAX_FRAME_NAMES) -> None:
        self.max_names = max_names
        self._pending: dict[str, float] = {}
        self.stats = {"datagrams": 0, "frames": 0, "malformed": 0, "bad_values": 0, "ignored": 0}

    def feed(self, datagram: bytes) -> dict[str, float] | None:
        self.stats["datagrams"] += 1
        try:
            messages = parse_osc_packet(datagram)
        except ParseError:
            self.stats["malformed"] += 1
            return None
        frame = None
        for address, args in messages:
            if address == BLEND_VAL_ADDRESS:
                if (
                    len(args) == 2 and isinstance(args[0], str) and _finite_number(args[1])
                    and (args[0] in self._pending or len(self._pending) < self.max_names)
                ):  # fmt: skip
                    self._pending[args[0]] = float(args[1])
                else:
                    self.stats["bad_values"] += 1
            elif address == BLEND_APPLY_ADDRESS:
                frame, self._pending = self._pending, {}
                self.stats["frames"] += 1
            else:
                self.stats["ignored"] += 1
        return frame


# -- dam_live WebSocket frame messages ----------------------------------------------

_BINARY_HEADER = struct.Struct("<4sBBHId")


def decode_binary_frame(data: bytes) -> tuple[int, float, tuple[float, ...]]:
    """(seq, t, values) of a binary ``DAMF`` frame (dam_live.wire.frames)."""
    data = bytes(data)
    if len(data) < _BINARY_HEADER.size:
        raise ParseError(f"binary frame is {len(data)} bytes, shorter than its header")
    magic, version, _flags, count, seq, t = _BINARY_HEADER.unpack_from(data)
    if magic != b"DAMF" or version != 1:
        raise ParseError(f"not a version-1 DAMF frame (magic {magic!r}, version {version})")
    if len(data) != _BINARY_HEADER.size + 4 * count:
        raise ParseError(f"binary frame is {len(data)} bytes, expected {_BINARY_HEADER.size + 4 * count}")
    return seq, t, struct.unpack_from(f"<{count}f", data, _BINARY_HEADER.size)


class FrameMessageReader:
    """Turns dam_live WebSocket messages into ``{name: value}`` frames.

    Parameters
    ----------
    stream : str, optional
        Only this stream's frames (default: any; for a ``frames`` message
        holding several streams, the first).

    :meth:`feed_text` and :meth:`feed_binary` return the frame's weights or
    None (not a frame, another stream, or malformed -- counted in :attr:`stats`).
    """

    def __init__(self, *, stream: str | None = None) -> None:
        self.stream = stream
        self.channels: tuple[str, ...] | None = None
        self.stats = {"frames": 0, "malformed": 0, "other": 0}
        self.last_error: str | None = None

    def _bad(self, why: str) -> None:
        self.stats["malformed"] += 1
        self.last_error = why

    def _weights(self, frame: object) -> dict[str, float] | None:
        if not isinstance(frame, dict):
            self._bad("a frame that is not an object")
            return None
        if self.stream is not None and frame.get("stream") != self.stream:
            return None
        weights = frame.get("weights")
        if not isinstance(weights, dict):
            self._bad("a frame without a weights object")
            return None
        self.stats["frames"] += 1
        return {str(k): float(v) for k, v in weights.items() if _finite_number(v)}

    def feed_text(self, text: str | bytes) -> dict[str, float] | None:
        try:
            message = json.loads(text)
        except (ValueError, UnicodeDecodeError):
            self._bad("a message that is not JSON")
            return None
        if not isinstance(message, dict):
            self._bad("a message that is not a JSON object")
            return None
        kind = message.get("type")
        if kind == "frame":
            return self._weights(message)
        if kind == "frames":
            frames = message.get("frames")
            if not isinstance(frames, list):
                self._bad("a frames message without a list")
                return None
            for frame in frames:
                if isinstance(frame, dict) and (self.stream is None or frame.get("stream") == self.stream):
                    return self._weights(frame)
            return None
        if kind == "channels":
            channels = message.get("channels")
            if isinstance(channels, list) and all(isinstance(c, str) for c in channels):
                stream = message.get("stream")
                if self.stream is None or stream is None or stream == self.stream:
                    self.channels = tuple(channels)
            else:
                self._bad("a channels message without a list of names")
            return None
        self.stats["other"] += 1
        return None

    def feed_binary(self, data: bytes) -> dict[str, float] | None:
        try:
            _seq, _t, values = decode_binary_frame(data)
        except ParseError as error:
            self._bad(str(error))
            return None
        if self.channels is None or len(self.channels) != len(values):
            self._bad("a binary frame before a matching channels message")
            return None
        self.stats["frames"] += 1
        return {n: v for n, v in zip(self.channels, values) if math.isfinite(v)}


# -- names ------------------------------------------------------------------------


def normalize_arkit_name(name: str) -> str | None:
    """The PascalCase ARKit name for a spelling of it, or None.

    Same rules as ``dam_live.retarget.normalize_arkit_name``: ``jawOpen``,
    ``JawOpen``, ``mouthSmile_L``, ``MouthSmile.R``, ``mouth_smile_left``
    and ``blendShape1.jawOpen`` are all ``JawOpen`` / ``MouthSmileLeft`` /
    ``MouthSmileRight``.
    """
    if not isinstance(name, str):
        return None
    text = name.strip()
    _head, dot, tail = text.rpartition(".")
    if dot and len(tail) > 1:
        text = tail
    key = text.lower().replace("-", "_").replace(" ", "_").replace(".", "_")
    if key.endswith("_l"):
        key = key[:-2] + "left"
    elif key.endswith("_r"):
        key = key[:-2] + "right"
    return _ARKIT_BY_KEY.get(key.replace("_", ""))


def match_shape_keys(shape_keys, incoming) -> dict[str, str]:
    """Which shape key each incoming weight name drives.

    Parameters
    ----------
    shape_keys : iterable of str
        The mesh's shape key names (the "Basis" key is never driven).
    incoming : iterable of str
        Names in the frames (ARKit, VRM, or the rig's own).

    Returns
    -------
    dict
        incoming name -> shape key name. An exact name match wins; otherwise
        ARKit names match in any spelling (``jawOpen`` drives ``JawOpen``,
        ``mouthSmile_L`` drives ``MouthSmileLeft``). Unmatched names are left out.
    """
    keys = [k for k in shape_keys if k != "Basis"]
    exact = set(keys)
    by_arkit: dict[str, str] = {}
    for key in keys:
        arkit = normalize_arkit_name(key)
        if arkit is not None:
            by_arkit.setdefault(arkit, key)
    mapping = {}
    for name in incoming:
        if name in exact:
            mapping[name] = name
        else:
            arkit = normalize_arkit_name(name)
            if arkit is not None and arkit in by_arkit:
                mapping[name] = by_arkit[arkit]
    return mapping


# -- WebSocket client codec (RFC 6455) ------------------------------------------------

OP_CONTINUATION, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
_ACCEPT_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
#: Largest handshake response accepted, bytes.
MAX_HANDSHAKE = 16384


def handshake_request(host: str, port: int, path: str = "/", *, key: str | None = None) -> tuple[bytes, str]:
    """(request bytes, Sec-WebSocket-Key) of the client's opening handshake."""
    key = key or base64.b64encode(os.urandom(16)).decode("ascii")
    request = (
        f"GET {path or '/'} HTTP/1.1\r\n"
        f"Host: {host}:{port}\r\n"
        "Upgrade: websocket\r\n"
        "Connection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\n"
        "Sec-WebSocket-Version: 13\r\n"
        "User-Agent: dam_live_blender\r\n"
        "\r\n"
    )
    return request.encode("ascii"), key


def check_handshake_response(head: bytes, key: str) -> None:
    """Check the server's handshake response (up to and including the blank line).

    Raises
    ------
    ParseError
        Not ``101 Switching Protocols``, or a wrong ``Sec-WebSocket-Accept``.
    """
    try:
        text = head.decode("latin-1")
    except Exception:  # pragma: no cover - latin-1 decodes anything
        raise ParseError("unreadable handshake response") from None
    lines = text.split("\r\n")
    status = lines[0].split(" ", 2)
    if len(status) < 2 or status[1] != "101":
        raise ParseError(f"the server refused the WebSocket: {lines[0][:80]!r}")
    headers = {}
    for line in lines[1:]:
        name, colon, value = line.partition(":")
        if colon:
            headers[name.strip().lower()] = value.strip()
    expected = base64.b64encode(hashlib.sha1(key.encode("ascii") + _ACCEPT_GUID).digest()).decode("ascii")
    if headers.get("sec-websocket-accept") != expected:
        raise ParseError("wrong Sec-WebSocket-Accept in the handshake response")


def encode_frame(payload: bytes, opcode: int = OP_TEXT, *, mask: bytes | None = None) -> bytes:
    """One final client frame; clients must mask (a random key unless *mask* is given)."""
    mask = os.urandom(4) if mask is None else mask
    if len(mask) != 4:
        raise ParseError("a WebSocket mask is 4 bytes")
    length = len(payload)
    head = bytes([0x80 | opcode])
    if length < 126:
        head += bytes([0x80 | length])
    elif length < 1 << 16:
        head += bytes([0x80 | 126]) + struct.pack(">H", length)
    else:
        head += bytes([0x80 | 127]) + struct.pack(">Q", length)
    masked = bytes(b ^ mask[i & 3] for i, b in enumerate(payload))
    return head + mask + masked


class FrameDecoder:
    """Incremental decoder of server-to-client WebSocket frames.

    :meth:`feed` takes whatever bytes arrived and returns complete messages
    as ``(opcode, payload)``: OP_TEXT / OP_BINARY (fragments joined), and
    control frames OP_PING / OP_PONG / OP_CLOSE as they come.

    Parameters
    ----------
    max_message : int, default 16 MiB
        A message (or a frame) above this raises ParseError: the caller
        should close the connection.
    """

    def __init__(self, *, max_message: int = 16 * 1024 * 1024) -> None:
        self.max_message = max_message
        self._buffer = bytearray()
        self._fragments: list[bytes] = []
        self._fragment_opcode: int | None = None
        self._fragment_size = 0

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buffer += data
        out = []
        while True:
            frame = self._next_frame()
            if frame is None:
                return out
            fin, opcode, payload = frame
            if opcode >= 0x8:
                if not fin or len(payload) > 125:
                    raise ParseError("a fragmented or oversized WebSocket control frame")
                out.append((opcode, payload))
            elif opcode == OP_CONTINUATION:
                if self._fragment_opcode is None:
                    raise ParseError("a continuation frame with nothing to continue")
                self._add_fragment(payload)
                if fin:
                    out.append((self._fragment_opcode, b"".join(self._fragments)))
                    self._fragments, self._fragment_opcode, self._fragment_size = [], None, 0
            elif opcode in (OP_TEXT, OP_BINARY):
                if self._fragment_opcode is not None:
                    raise ParseError("a new data frame inside a fragmented message")
                if fin:
                    out.append((opcode, payload))
                else:
                    self._fragment_opcode = opcode
                    self._add_fragment(payload)
            else:
                raise ParseError(f"unknown WebSocket opcode {opcode:#x}")

    def _add_fragment(self, payload: bytes) -> None:
        self._fragment_size += len(payload)
        if self._fragment_size > self.max_message:
            raise ParseError(f"a WebSocket message over {self.max_message} bytes")
        self._fragments.append(payload)

    def _next_frame(self) -> tuple[bool, int, bytes] | None:
        buffer = self._buffer
        if len(buffer) < 2:
            return None
        first, second = buffer[0], buffer[1]
        if first & 0x70:
            raise ParseError("WebSocket frame with reserved bits set (no extension was negotiated)")
        masked, length, at = second & 0x80, second & 0x7F, 2
        if length == 126:
            if len(buffer) < 4:
                return None
            length, at = struct.unpack_from(">H", buffer, 2)[0], 4
        elif length == 127:
            if len(buffer) < 10:
                return None
            length, at = struct.unpack_from(">Q", buffer, 2)[0], 10
        if length > self.max_message:
            raise ParseError(f"a WebSocket frame of {length} bytes, over {self.max_message}")
        mask = b""
        if masked:  # servers must not mask, but decoding costs nothing
            if len(buffer) < at + 4:
                return None
            mask, at = bytes(buffer[at : at + 4]), at + 4
        if len(buffer) < at + length:
            return None
        payload = bytes(buffer[at : at + length])
        if mask:
            payload = bytes(b ^ mask[i & 3] for i, b in enumerate(payload))
        del buffer[: at + length]
        return bool(first & 0x80), first & 0x0F, payload
