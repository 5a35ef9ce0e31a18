"""OSC 1.0 encoding and decoding as pure functions.

Only what the VMC and VRChat senders need, kept small and fast, and
byte-identical to python-osc's builders (``OscMessageBuilder`` with guessed
types, ``OscBundleBuilder(IMMEDIATELY)``); the tests check that.

Layout (OSC 1.0): strings are UTF-8, NUL-terminated and padded with NULs to
a multiple of 4 bytes (always at least one NUL); int32, float32, int64 and
float64 are big-endian; a blob is an int32 length, the bytes, then padding.
A message is address string, type-tag string (``","`` then one letter per
argument), then the arguments. A bundle is :data:`BUNDLE_TAG`, an 8-byte
time tag (:data:`TIMETAG_IMMEDIATELY` = 1 means "now") and elements, each an
int32 big-endian length followed by a message or a bundle.

Decoding (:func:`decode_packet`) flattens bundles into a list of
:class:`OscMessage`; malformed input raises
:class:`~dam_live.errors.ProtocolError`.
"""

from __future__ import annotations

import struct
from typing import Iterable, NamedTuple, Sequence, Union

import numpy as np

from ..errors import ProtocolError

__all__ = [
    "BUNDLE_TAG",
    "TIMETAG_IMMEDIATELY",
    "BUNDLE_HEADER_SIZE",
    "ELEMENT_SIZE_BYTES",
    "ADDRESS_FORBIDDEN_CHARS",
    "OscArg",
    "OscMessage",
    "osc_string",
    "validate_address",
    "encode_message",
    "encode_bundle",
    "bundle_element",
    "decode_message",
    "decode_packet",
    "is_bundle",
    "check_finite",
    "as_float32",
    "MAX_BUNDLE_DEPTH",
]

#: The 8 bytes that open every bundle.
BUNDLE_TAG = b"#bundle\x00"
#: The OSC time tag meaning "immediately" (NTP 0 s and fraction 1).
TIMETAG_IMMEDIATELY = 1
#: Bundle tag plus time tag.
BUNDLE_HEADER_SIZE = 16
#: Each bundle element is prefixed by its size as an int32.
ELEMENT_SIZE_BYTES = 4
#: Characters OSC 1.0 forbids inside an address part (``/`` separates parts).
ADDRESS_FORBIDDEN_CHARS = frozenset(" #*,?[]{}")
#: Nested bundles deeper than this are rejected when decoding (bounded recursion).
MAX_BUNDLE_DEPTH = 8

_TIMETAG_IMMEDIATELY_BYTES = struct.pack(">Q", TIMETAG_IMMEDIATELY)
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1

OscArg = Union[str, bytes, bool, int, float, None]


class OscMessage(NamedTuple):
    """A decoded OSC message.

    Attributes
    ----------
    address : str
        The OSC address, e.g. ``"/VMC/Ext/Blend/Val"``.
    types : str
        The type tags without the leading comma, e.g. ``"sf"``.
    args : tuple
        The decoded arguments (str, bytes, int, float, bool or None).
    """

    address: str
    types: str
    args: tuple


def osc_string(text: str) -> bytes:
    """Encode *text* as an OSC string: UTF-8, NUL-terminated, padded to 4 bytes."""
    data = text.encode("utf-8")
    return data + b"\x00" * (4 - len(data) % 4)


def validate_address(address: str) -> str:
    """Return *address* if it is a valid OSC address, else raise ProtocolError.

    A valid address starts with ``/`` and contains no NUL and none of
    :data:`ADDRESS_FORBIDDEN_CHARS`.
    """
    if not isinstance(address, str) or not address.startswith("/"):
        raise ProtocolError(f"OSC address must be a string starting with '/', got {address!r}")
    bad = set(address) & (ADDRESS_FORBIDDEN_CHARS | {"\x00"})
    if bad:
        raise ProtocolError(
            f"OSC address {address!r} contains forbidden character(s) {''.join(sorted(bad))!r}"
        )
    return address


def _guess_type(value: OscArg) -> str:
    # Same guesses as python-osc's OscMessageBuilder, plus numpy scalars.
    if isinstance(value, str):
        return "s"
    if isinstance(value, (bytes, bytearray)):
        return "b"
    if value is True or value is np.True_:
        return "T"
    if value is False or value is np.False_:
        return "F"
    if isinstance(value, (int, np.integer)):
        return "i" if _INT32_MIN <= int(value) <= _INT32_MAX else "h"
    if isinstance(value, (float, np.floating)):
        return "f"
    if value is None:
        return "N"
    raise ProtocolError(f"cannot encode {type(value).__name__} value {value!r} as an OSC argument")


def _encode_arg(tag: str, value: OscArg) -> bytes:
    try:
        if tag == "f":
            return struct.pack(">f", value)
        if tag == "i":
            return struct.pack(">i", value)
        if tag == "s":
            return osc_string(value)
        if tag == "d":
            return struct.pack(">d", value)
        if tag == "h":
            return struct.pack(">q", value)
        if tag == "b":
            blob = bytes(value)
            return struct.pack(">i", len(blob)) + blob + b"\x00" * (-len(blob) % 4)
        if tag in "TFN":
            return b""
    except (struct.error, TypeError, AttributeError, OverflowError) as error:
        raise ProtocolError(f"cannot encode {value!r} as OSC type {tag!r}: {error}") from None
    raise ProtocolError(f"unsupported OSC type tag {tag!r} (use f i s d h b T F N)")


def encode_message(
    address: str, args: Sequence[OscArg] = (), *, types: str | None = None
) -> bytes:
    """Encode one OSC message.

    Parameters
    ----------
    address : str
        OSC address starting with ``/``.
    args : sequence
        Argument values. Types are guessed like python-osc does (str -> s,
        bytes -> b, bool -> T/F, int -> i or h beyond 32 bits, float -> f,
        None -> N) unless *types* is given.
    types : str, optional
        Explicit type tags without the comma, one per argument (``"sf"``);
        allows ``"d"`` (float64) and ``"h"`` (int64).

    Returns
    -------
    bytes
        The message datagram, a multiple of 4 bytes long.
    """
    validate_address(address)
    if types is None:
        tags = "".join(_guess_type(value) for value in args)
    else:
        tags = types
        if len(tags) != len(args):
            raise ProtocolError(f"{len(tags)} OSC type tags {tags!r} for {len(args)} arguments")
    parts = [osc_string(address), osc_string("," + tags)]
    parts.extend(_encode_arg(tag, value) for tag, value in zip(tags, args))
    return b"".join(parts)


def bundle_element(content: bytes) -> bytes:
    """One bundle element: the int32 size of *content*, then *content*."""
    return struct.pack(">i", len(content)) + content


def encode_bundle(contents: Iterable[bytes], *, timetag: int = TIMETAG_IMMEDIATELY) -> bytes:
    """Encode an OSC bundle of already encoded messages (or bundles).

    Parameters
    ----------
    contents : iterable of bytes
        Encoded messages or bundles, in order.
    timetag : int, default TIMETAG_IMMEDIATELY
        The raw 64-bit NTP time tag; 1 means "immediately".
    """
    if timetag == TIMETAG_IMMEDIATELY:
        head = BUNDLE_TAG + _TIMETAG_IMMEDIATELY_BYTES
    else:
        if not 0 <= int(timetag) < 2**64:
            raise ProtocolError(f"OSC time tag must be a 64-bit unsigned integer, got {timetag!r}")
        head = BUNDLE_TAG + struct.pack(">Q", int(timetag))
    return head + b"".join(bundle_element(content) for content in contents)


def is_bundle(dgram: bytes) -> bool:
    """True if *dgram* starts with the bundle tag."""
    return dgram[:8] == BUNDLE_TAG


def _read_string(data: bytes, index: int, what: str) -> tuple[str, int]:
    end = data.find(b"\x00", index)
    if end < 0:
        raise ProtocolError(f"OSC {what} string is not NUL-terminated")
    try:
        text = data[index:end].decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(f"OSC {what} string is not valid UTF-8") from None
    after = end + 1 + (-(end + 1 - index) % 4)
    if after > len(data):
        raise ProtocolError(f"OSC {what} string padding runs past the end of the packet")
    return text, after


def _need(data: bytes, index: int, size: int, what: str) -> None:
    if index + size > len(data):
        raise ProtocolError(f"OSC packet too short for {what} at byte {index}")


def decode_message(dgram: bytes) -> OscMessage:
    """Decode one OSC message (not a bundle).

    Raises
    ------
    ProtocolError
        If the datagram is not a well-formed OSC message.
    """
    data = bytes(dgram)
    if len(data) % 4:
        raise ProtocolError(f"OSC message length {len(data)} is not a multiple of 4")
    address, index = _read_string(data, 0, "address")
    if not address.startswith("/"):
        raise ProtocolError(f"OSC address must start with '/', got {address!r}")
    if index >= len(data):
        # OSC 1.0 allows a missing type-tag string from old senders.
        return OscMessage(address, "", ())
    tags, index = _read_string(data, index, "type tag")
    if not tags.startswith(","):
        raise ProtocolError(f"OSC type tag string must start with ',', got {tags!r}")
    tags = tags[1:]
    args: list[OscArg] = []
    for tag in tags:
        if tag in "fi":
            _need(data, index, 4, f"argument {tag!r}")
            args.append(struct.unpack_from(">f" if tag == "f" else ">i", data, index)[0])
            index += 4
        elif tag in "dht":
            _need(data, index, 8, f"argument {tag!r}")
            fmt = {"d": ">d", "h": ">q", "t": ">Q"}[tag]
            args.append(struct.unpack_from(fmt, data, index)[0])
            index += 8
        elif tag == "s" or tag == "S":
            text, index = _read_string(data, index, "argument")
            args.append(text)
        elif tag == "b":
            _need(data, index, 4, "blob size")
            (size,) = struct.unpack_from(">i", data, index)
            index += 4
            if size < 0:
                raise ProtocolError(f"OSC blob has negative size {size}")
            _need(data, index, size, "blob")
            args.append(data[index : index + size])
            index += size + (-size % 4)
        elif tag == "T":
            args.append(True)
        elif tag == "F":
            args.append(False)
        elif tag in "NI":
            args.append(None)
        else:
            raise ProtocolError(f"unsupported OSC type tag {tag!r} in message {address!r}")
    if index != len(data):
        raise ProtocolError(
            f"OSC message {address!r} has {len(data) - index} trailing bytes after its arguments"
        )
    return OscMessage(address, tags, tuple(args))


def _decode_into(data: bytes, out: list[OscMessage], depth: int) -> None:
    if not is_bundle(data):
        out.append(decode_message(data))
        return
    if depth >= MAX_BUNDLE_DEPTH:
        raise ProtocolError(f"OSC bundles nested deeper than {MAX_BUNDLE_DEPTH}")
    if len(data) < BUNDLE_HEADER_SIZE:
        raise ProtocolError("OSC bundle shorter than its 16-byte header")
    index = BUNDLE_HEADER_SIZE
    while index < len(data):
        _need(data, index, ELEMENT_SIZE_BYTES, "bundle element size")
        (size,) = struct.unpack_from(">i", data, index)
        index += ELEMENT_SIZE_BYTES
        if size <= 0 or size % 4:
            raise ProtocolError(f"OSC bundle element size {size} is not a positive multiple of 4")
        _need(data, index, size, "bundle element")
        _decode_into(data[index : index + size], out, depth + 1)
        index += size


def decode_packet(dgram: bytes) -> list[OscMessage]:
    """Decode a datagram (a message or a bundle) into its messages, in order.

    Nested bundles are flattened; time tags are ignored.

    Raises
    ------
    ProtocolError
        If the datagram is malformed.
    """
    out: list[OscMessage] = []
    _decode_into(bytes(dgram), out, 0)
    return out


def check_finite(values: np.ndarray, names: Sequence[str]) -> None:
    """Raise ProtocolError naming the first non-finite value, if any.

    Codecs call this so a NaN never reaches a receiver as a float32 NaN.
    """
    if not np.isfinite(values).all():
        index = int(np.flatnonzero(~np.isfinite(values))[0])
        name = names[index] if index < len(names) else f"#{index}"
        value = float(values[index])
        raise ProtocolError(
            f"weight {name!r} is {value!r}; wire formats only carry finite values "
            f"(retarget first: Retargeter replaces non-finite values by 0)"
        )



def as_float32(
    values: np.ndarray | Sequence[float],
    count: int,
    names: Sequence[str],
    *,
    what: str,
    dtype: str = ">f4",
) -> np.ndarray:
    """*values* as a float32 array of shape (count,), checked finite.

    Parameters
    ----------
    values : array-like [shape=(count,)]
    count : int
        Expected length.
    names : sequence of str
        Names for the error message.
    what : str
        The frame kind for the error message ("VMC frame").
    dtype : str, default ">f4"
        Big-endian (OSC, Live Link) or ``"<f4"`` (little-endian).

    Raises
    ------
    ProtocolError
        Wrong shape, or a value that is not finite as float32.
    """
    with np.errstate(over="ignore", invalid="ignore"):  # overflow -> inf, reported below
        packed = np.asarray(values, dtype=dtype)
    if packed.shape != (count,):
        raise ProtocolError(f"{what} needs {count} values, got shape {packed.shape}")
    check_finite(packed, names)
    return packed
