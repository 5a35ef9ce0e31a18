"""Live Link Face UDP packets (Unreal Engine's Live Link Face app format).

One UDP datagram per frame, default port 11111, all big-endian::

    uint8    version              (6)
    int32    len, bytes           device id, UTF-8
    int32    len, bytes           subject name, UTF-8
    int32    frame number         \\
    float32  sub-frame             | frame time: frame number + sub-frame
    int32    rate numerator       |  at numerator / denominator fps
    int32    rate denominator     /
    uint8    count                (61)
    float32 x count               the 52 ARKit shapes in ARKIT_NAMES order,
                                  then HeadYaw, HeadPitch, HeadRoll,
                                  LeftEyeYaw, LeftEyePitch, LeftEyeRoll,
                                  RightEyeYaw, RightEyePitch, RightEyeRoll

dam_live sends zeros for the nine head and eye values. The 52 values come
from a :class:`~dam_live.retarget.Retargeter` with the ``arkit`` preset,
whose targets are exactly :data:`~dam_live.retarget.ARKIT_NAMES`.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import ConfigError, ProtocolError
from ..retarget import ARKIT_NAMES
from .osc import as_float32

__all__ = [
    "LIVELINK_PORT",
    "PACKET_VERSION",
    "ARKIT_COUNT",
    "VALUE_COUNT",
    "EXTRA_NAMES",
    "LIVELINK_NAMES",
    "DEFAULT_DEVICE_ID",
    "DEFAULT_SUBJECT",
    "DEFAULT_FPS",
    "LiveLinkFrame",
    "frame_time",
    "encode_livelink",
    "decode_livelink",
    "LiveLinkEncoder",
]

LIVELINK_PORT = 11111
PACKET_VERSION = 6
ARKIT_COUNT = 52
VALUE_COUNT = 61
#: The nine head and eye rotations after the 52 ARKit shapes.
EXTRA_NAMES: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)  # fmt: skip
#: All 61 value names in packet order.
LIVELINK_NAMES: tuple[str, ...] = ARKIT_NAMES + EXTRA_NAMES
DEFAULT_DEVICE_ID = "dam_live"
DEFAULT_SUBJECT = "dam_live"
DEFAULT_FPS = 60

_FRAME_TIME = struct.Struct(">ifii")
_FRAME_NUMBER_MODULUS = 2**31  # int32 frame numbers wrap instead of overflowing
_ZERO_EXTRAS = np.zeros(VALUE_COUNT - ARKIT_COUNT, dtype=">f4")
assert len(LIVELINK_NAMES) == VALUE_COUNT


@dataclass(frozen=True)
class LiveLinkFrame:
    """A decoded Live Link Face packet.

    Attributes
    ----------
    device_id, subject : str
    frame_number : int
    subframe : float
        Fraction of a frame, in [0, 1).
    rate_numerator, rate_denominator : int
        Frame rate as a fraction (fps = numerator / denominator).
    values : np.ndarray [shape=(count,), float64]
        All values in packet order (:data:`LIVELINK_NAMES` for count 61).
    """

    device_id: str
    subject: str
    frame_number: int
    subframe: float
    rate_numerator: int
    rate_denominator: int
    values: np.ndarray

    @property
    def arkit(self) -> np.ndarray:
        """The 52 ARKit values [shape=(52,)], in :data:`ARKIT_NAMES` order."""
        return self.values[:ARKIT_COUNT]

    @property
    def extras(self) -> np.ndarray:
        """The head and eye values after the ARKit shapes."""
        return self.values[ARKIT_COUNT:]

    @property
    def time(self) -> float:
        """Frame time in seconds (frame number plus sub-frame, over the rate)."""
        if self.rate_numerator <= 0 or self.rate_denominator <= 0:
            return math.nan
        return (self.frame_number + self.subframe) * self.rate_denominator / self.rate_numerator


def frame_time(t: float, fps: int = DEFAULT_FPS) -> tuple[int, float]:
    """Split time *t* (seconds) into (frame number, sub-frame) at *fps*.

    The sub-frame is in [0, 1) *as the float32 the packet carries*: a time a
    hair before a frame boundary (k / fps computed in floating point) is
    frame k with sub-frame 0, not frame k - 1 with a sub-frame that rounds
    to 1.0 (which repeated frame k - 1 and then skipped k).
    """
    if not math.isfinite(t) or t < 0:
        raise ProtocolError(f"Live Link frame time must be finite and >= 0, got {t!r}")
    position = t * fps
    frame = math.floor(position + _BOUNDARY_SLACK)
    sub = position - frame
    if sub < _BOUNDARY_SLACK:  # within rounding of the boundary: on it
        sub = 0.0
    if np.float32(sub) >= 1.0:
        frame, sub = frame + 1, 0.0
    return frame % _FRAME_NUMBER_MODULUS, sub


#: Frames: a position this close below a whole frame is that frame.
_BOUNDARY_SLACK = 1e-6


def _length_prefixed(text: str, what: str) -> bytes:
    if not isinstance(text, str):
        raise ConfigError(f"Live Link {what} must be a string, got {text!r}")
    data = text.encode("utf-8")
    return struct.pack(">i", len(data)) + data


def _values_be(values: np.ndarray | Sequence[float], extras: np.ndarray | None) -> bytes:
    arkit = as_float32(
        values, ARKIT_COUNT, ARKIT_NAMES,
        what="Live Link (the ARKit shapes in ARKIT_NAMES order: retarget with 'arkit')",
    )  # fmt: skip
    if extras is None:
        tail = _ZERO_EXTRAS
    else:
        tail = as_float32(extras, len(EXTRA_NAMES), EXTRA_NAMES, what="Live Link extras")
    return bytes((VALUE_COUNT,)) + arkit.tobytes() + tail.tobytes()


def encode_livelink(
    values: np.ndarray | Sequence[float],
    *,
    device_id: str = DEFAULT_DEVICE_ID,
    subject: str = DEFAULT_SUBJECT,
    frame_number: int = 0,
    subframe: float = 0.0,
    rate_numerator: int = DEFAULT_FPS,
    rate_denominator: int = 1,
    extras: np.ndarray | Sequence[float] | None = None,
) -> bytes:
    """Encode one Live Link Face packet.

    Parameters
    ----------
    values : array-like [shape=(52,)]
        ARKit weights in :data:`~dam_live.retarget.ARKIT_NAMES` order.
    device_id, subject : str
        Sender identification; Unreal lists the subject by name.
    frame_number, subframe, rate_numerator, rate_denominator
        Frame time (see :func:`frame_time`).
    extras : array-like [shape=(9,)], optional
        Head and eye rotations; zeros by default.

    Returns
    -------
    bytes
        The packet (270 bytes plus the two names' UTF-8 lengths).
    """
    return (
        bytes((PACKET_VERSION,))
        + _length_prefixed(device_id, "device id")
        + _length_prefixed(subject, "subject")
        + _FRAME_TIME.pack(
            int(frame_number) % _FRAME_NUMBER_MODULUS,
            float(subframe),
            int(rate_numerator),
            int(rate_denominator),
        )
        + _values_be(values, None if extras is None else np.asarray(extras))
    )


def _read_string(data: bytes, index: int, what: str) -> tuple[str, int]:
    if index + 4 > len(data):
        raise ProtocolError(f"Live Link packet too short for the {what} length")
    (size,) = struct.unpack_from(">i", data, index)
    index += 4
    if size < 0 or index + size > len(data):
        raise ProtocolError(f"Live Link {what} length {size} does not fit the packet")
    try:
        return data[index : index + size].decode("utf-8"), index + size
    except UnicodeDecodeError:
        raise ProtocolError(f"Live Link {what} is not valid UTF-8") from None


def decode_livelink(packet: bytes) -> LiveLinkFrame:
    """Decode a Live Link Face packet.

    Raises
    ------
    ProtocolError
        Wrong version, truncated or overlong packet, bad UTF-8, fewer than
        52 values.
    """
    data = bytes(packet)
    if not data:
        raise ProtocolError("empty Live Link packet")
    if data[0] != PACKET_VERSION:
        raise ProtocolError(
            f"Live Link packet version {data[0]} is not supported (expected {PACKET_VERSION})"
        )
    device_id, index = _read_string(data, 1, "device id")
    subject, index = _read_string(data, index, "subject")
    if index + _FRAME_TIME.size + 1 > len(data):
        raise ProtocolError("Live Link packet too short for the frame time and value count")
    frame_number, subframe, numerator, denominator = _FRAME_TIME.unpack_from(data, index)
    index += _FRAME_TIME.size
    count = data[index]
    index += 1
    if count < ARKIT_COUNT:
        raise ProtocolError(f"Live Link packet has {count} values, fewer than {ARKIT_COUNT}")
    if len(data) != index + 4 * count:
        raise ProtocolError(
            f"Live Link packet is {len(data)} bytes, expected {index + 4 * count} "
            f"for {count} values"
        )
    values = np.frombuffer(data, dtype=">f4", count=count, offset=index).astype(np.float64)
    return LiveLinkFrame(
        device_id, subject, frame_number, subframe, numerator, denominator, values
    )


class LiveLinkEncoder:
    """Encodes frames for one device and subject at a fixed frame rate.

    The version, names and count are packed once; :meth:`encode` packs the
    frame time and values.

    Parameters
    ----------
    device_id : str, default "dam_live"
    subject : str, default "dam_live"
    fps : int, default 60
        Frame rate written as numerator/1 and used to turn seconds into
        frame numbers.
    """

    def __init__(
        self,
        *,
        device_id: str = DEFAULT_DEVICE_ID,
        subject: str = DEFAULT_SUBJECT,
        fps: int = DEFAULT_FPS,
    ) -> None:
        if not isinstance(fps, int) or isinstance(fps, bool) or fps <= 0:
            raise ConfigError(f"Live Link fps must be a positive integer, got {fps!r}")
        self.device_id = device_id
        self.subject = subject
        self.fps = fps
        self._head = (
            bytes((PACKET_VERSION,))
            + _length_prefixed(device_id, "device id")
            + _length_prefixed(subject, "subject")
        )

    def encode(
        self,
        values: np.ndarray | Sequence[float],
        *,
        t: float | None = None,
        frame_number: int | None = None,
    ) -> bytes:
        """One packet.

        Parameters
        ----------
        values : array-like [shape=(52,)]
            ARKit weights in ARKIT_NAMES order.
        t : float, optional
            Frame time in seconds; gives frame number and sub-frame.
        frame_number : int, optional
            Used when *t* is not given (sub-frame 0); 0 if neither is.
        """
        if t is not None:
            number, sub = frame_time(t, self.fps)
        else:
            number, sub = int(frame_number or 0) % _FRAME_NUMBER_MODULUS, 0.0
        return (
            self._head
            + _FRAME_TIME.pack(number, sub, self.fps, 1)
            + _values_be(values, None)
        )
