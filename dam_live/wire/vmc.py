"""VMC protocol blend-shape frames (VSeeFace, VNyan, Warudo, VMagicMirror, EVMC4U).

Spec: sh-akira/VirtualMotionCaptureProtocol. A frame is one
``/VMC/Ext/Blend/Val`` message (string name, float32 value) per blend shape,
then one ``/VMC/Ext/Blend/Apply`` (no arguments). The reference sender puts
them all in one bundle; :class:`VmcBlendEncoder` does too, but splits the
frame over several bundles when one would exceed *max_datagram* bytes (UDP
payloads above 1,472 bytes fragment on an Ethernet LAN). Every split bundle
is a complete, valid bundle, and Apply always goes in the last one, so the
receiver applies the frame once all values have arrived. Unbundled mode
(for receivers that cannot take bundles, e.g. VNyan's "don't bundle"
option) returns one datagram per message instead, Apply last.

Names are case-sensitive and sent as given: retarget to the rig's names
first (:mod:`dam_live.retarget`, presets ``vrm0``, ``vrm1``, ``arkit``).

Everything here is pure: values in, datagrams out.
"""

from __future__ import annotations

import struct
import threading
from functools import lru_cache
from typing import Sequence

import numpy as np

from ..errors import ConfigError, ProtocolError
from .osc import (
    BUNDLE_HEADER_SIZE,
    BUNDLE_TAG,
    TIMETAG_IMMEDIATELY,
    as_float32,
    encode_message,
    osc_string,
)

__all__ = [
    "BLEND_VAL_ADDRESS",
    "BLEND_APPLY_ADDRESS",
    "OK_ADDRESS",
    "TIME_ADDRESS",
    "MARIONETTE_PORT",
    "PERFORMER_PORT",
    "DEFAULT_MAX_DATAGRAM",
    "LOOPBACK_MAX_DATAGRAM",
    "APPLY_MESSAGE",
    "encode_blend_value",
    "encode_ok",
    "encode_time",
    "VmcBlendEncoder",
    "shared_encoder",
    "encode_blend_frame",
]

BLEND_VAL_ADDRESS = "/VMC/Ext/Blend/Val"
BLEND_APPLY_ADDRESS = "/VMC/Ext/Blend/Apply"
OK_ADDRESS = "/VMC/Ext/OK"
TIME_ADDRESS = "/VMC/Ext/T"
#: The rendering app ("Marionette", e.g. a VRM viewer) listens here.
MARIONETTE_PORT = 39539
#: The tracking app ("Performer", e.g. VSeeFace) listens here for helper apps.
PERFORMER_PORT = 39540
#: Largest UDP payload that does not fragment on a 1,500-byte MTU LAN.
DEFAULT_MAX_DATAGRAM = 1472
#: The largest UDP payload (IPv4): on loopback, which never fragments, a frame is one bundle.
LOOPBACK_MAX_DATAGRAM = 65507

#: The encoded ``/VMC/Ext/Blend/Apply`` message (28 bytes).
APPLY_MESSAGE = osc_string(BLEND_APPLY_ADDRESS) + osc_string(",")

_VAL_HEAD = osc_string(BLEND_VAL_ADDRESS) + osc_string(",sf")
_BUNDLE_HEAD = BUNDLE_TAG + struct.pack(">Q", TIMETAG_IMMEDIATELY)
_APPLY_ELEMENT = struct.pack(">i", len(APPLY_MESSAGE)) + APPLY_MESSAGE


def encode_blend_value(name: str, value: float) -> bytes:
    """One ``/VMC/Ext/Blend/Val`` message: *name* (str) and *value* (float32)."""
    return encode_message(BLEND_VAL_ADDRESS, (str(name), float(value)), types="sf")


def encode_ok(loaded: int = 1) -> bytes:
    """``/VMC/Ext/OK`` with the int "loaded" flag (1 = an avatar is loaded)."""
    return encode_message(OK_ADDRESS, (int(loaded),), types="i")


def encode_time(t: float) -> bytes:
    """``/VMC/Ext/T`` with the sender's time in seconds (float32)."""
    return encode_message(TIME_ADDRESS, (float(t),), types="f")


#: The largest float32, and its square (about 1.2e77).
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_SQUARE_LIMIT = _FLOAT32_MAX**2


class VmcBlendEncoder:
    """Encodes blend-shape frames for a fixed list of names.

    Every datagram of a frame is built once here, with its address, type
    tags, padded names and element sizes, into one buffer; the value slots
    are 4-byte aligned (OSC pads everything to 4 bytes), so :meth:`encode`
    writes all values with one vectorised assignment through a big-endian
    float32 view of the buffer and copies the datagrams out.

    Parameters
    ----------
    names : sequence of str
        Blend-shape names in the order of the values passed to
        :meth:`encode` (e.g. ``Retargeter.targets``).
    bundled : bool, default True
        True: bundles (Val messages then Apply), split to fit *max_datagram*.
        False: one datagram per message, Apply last.
    max_datagram : int, default 1472
        Largest datagram in bytes.

    Raises
    ------
    ConfigError
        If a single message cannot fit in *max_datagram* bytes, or a name is
        empty or not a string.
    """

    def __init__(
        self,
        names: Sequence[str],
        *,
        bundled: bool = True,
        max_datagram: int = DEFAULT_MAX_DATAGRAM,
    ) -> None:
        self.names: tuple[str, ...] = tuple(names)
        for name in self.names:
            if not isinstance(name, str) or not name or "\x00" in name:
                raise ConfigError(f"VMC blend-shape name must be a non-empty string, got {name!r}")
        self.bundled = bool(bundled)
        self.max_datagram = int(max_datagram)
        # Val message without its 4 value bytes, one per name.
        self._val_heads = [_VAL_HEAD + osc_string(name) for name in self.names]
        if self.bundled:
            self._element_heads = [
                struct.pack(">i", len(head) + 4) + head for head in self._val_heads
            ]
            self._plan = self._split_plan()
            datagrams = []
            for number, indices in enumerate(self._plan):
                parts = [(_BUNDLE_HEAD, None)]
                parts.extend((self._element_heads[i], i) for i in indices)
                if number == len(self._plan) - 1:
                    parts.append((_APPLY_ELEMENT, None))
                datagrams.append(parts)
        else:
            largest = max([len(h) + 4 for h in self._val_heads] + [len(APPLY_MESSAGE)])
            if largest > self.max_datagram:
                raise ConfigError(
                    f"max_datagram={self.max_datagram} is smaller than a "
                    f"{largest}-byte VMC message"
                )
            datagrams = [[(head, i)] for i, head in enumerate(self._val_heads)]
            datagrams.append([(APPLY_MESSAGE, None)])
        self._build_template(datagrams)

    def _build_template(self, datagrams: list[list[tuple[bytes, int | None]]]) -> None:
        # datagrams: per datagram, (constant bytes, index of the value that
        # follows them or None). Everything is a multiple of 4 bytes long.
        buffer = bytearray()
        slots = np.zeros(len(self.names), dtype=np.intp)
        bounds = []
        for parts in datagrams:
            begin = len(buffer)
            for constant, index in parts:
                buffer += constant
                if index is not None:
                    slots[index] = len(buffer) // 4
                    buffer += b"\x00\x00\x00\x00"
            bounds.append((begin, len(buffer)))
        assert len(buffer) % 4 == 0
        self._buffer = buffer
        self._view = np.frombuffer(buffer, dtype=">f4")  # writes go into the buffer
        self._memory = memoryview(buffer)
        self._slots = slots
        self._bounds = bounds
        self._lock = threading.Lock()  # the buffer is shared: encode stays thread-safe
        self._block_rows = 0  # encode_block's buffer: that many copies of the template

    def _split_plan(self) -> list[list[int]]:
        # Greedy in name order; Apply joins the last bundle if it fits.
        budget = self.max_datagram - BUNDLE_HEADER_SIZE
        if budget < len(_APPLY_ELEMENT):
            raise ConfigError(
                f"max_datagram={self.max_datagram} cannot hold even a bundle with Apply "
                f"({BUNDLE_HEADER_SIZE + len(_APPLY_ELEMENT)} bytes)"
            )
        plan: list[list[int]] = []
        current: list[int] = []
        used = 0
        for index, head in enumerate(self._element_heads):
            cost = len(head) + 4
            if cost > budget:
                raise ConfigError(
                    f"VMC blend-shape name {self.names[index]!r} makes a {cost}-byte bundle "
                    f"element, more than max_datagram={self.max_datagram} allows"
                )
            if used + cost > budget:
                plan.append(current)
                current, used = [], 0
            current.append(index)
            used += cost
        plan.append(current)
        if used + len(_APPLY_ELEMENT) > budget:
            plan.append([])  # a bundle holding only Apply
        return plan

    @property
    def datagram_count(self) -> int:
        """Number of datagrams each :meth:`encode` call returns."""
        return len(self._bounds)

    def encode(self, values: np.ndarray | Sequence[float]) -> list[bytes]:
        """Encode one frame.

        Parameters
        ----------
        values : array-like [shape=(len(names),)]
            Weights, usually in [0, 1]; sent as float32.

        Returns
        -------
        list of bytes
            The datagrams to send, in order.

        Raises
        ------
        ProtocolError
            If *values* has the wrong length or a value is not finite (as
            float32).
        """
        array = np.asarray(values, dtype=np.float64)
        # One dot product checks every value: NaN and inf make it fail, and
        # a sum of squares within float32 range bounds each value, so the
        # float32 assignment below cannot overflow. Otherwise the exact check
        # (as the old per-value packing did) decides, and raises if needed.
        if array.shape != self._slots.shape or not np.dot(array, array) <= _SQUARE_LIMIT:
            array = as_float32(values, len(self.names), self.names, what="VMC frame")
        memory = self._memory
        with self._lock:
            self._view[self._slots] = array
            return [bytes(memory[begin:end]) for begin, end in self._bounds]

    def encode_block(self, values: np.ndarray) -> list[list[bytes]]:
        """Encode several frames at once (several streams with these names).

        Parameters
        ----------
        values : np.ndarray [shape=(n_frames, len(names))]

        Returns
        -------
        list of list of bytes
            Per frame, the datagrams :meth:`encode` would return.

        Raises
        ------
        ProtocolError
            As :meth:`encode`, for the first bad frame.
        """
        array = np.asarray(values, dtype=np.float64)
        if array.ndim != 2 or array.shape[1] != len(self.names):
            raise ProtocolError(f"VMC frames need shape (n, {len(self.names)}), got {array.shape}")
        # Within float32 range (NaN fails the test); else the exact check row
        # by row. Not a dot product: BLAS would thread it, slowly, on a busy machine.
        if array.size and not np.abs(array).max() <= _FLOAT32_MAX:
            return [self.encode(row) for row in array]
        count = array.shape[0]
        with self._lock:
            if self._block_rows != count:
                # count copies of the template, one after the other
                self._block = bytearray(bytes(self._buffer) * count)
                self._block_view = np.frombuffer(self._block, dtype=">f4").reshape(count, -1)
                self._block_memory = memoryview(self._block)
                self._block_rows = count
            self._block_view[:, self._slots] = array
            memory, size, bounds = self._block_memory, len(self._buffer), self._bounds
            if len(bounds) == 1:  # one bundle a frame (the usual case): no inner loop
                begin, end = bounds[0]
                return [[bytes(memory[r : r + end - begin])] for r in range(begin, count * size, size)]
            return [[bytes(memory[r + begin : r + end]) for begin, end in bounds] for r in range(0, count * size, size)]


@lru_cache(maxsize=32)
def _cached_encoder(names: tuple[str, ...], bundled: bool, max_datagram: int) -> VmcBlendEncoder:
    return VmcBlendEncoder(names, bundled=bundled, max_datagram=max_datagram)


def shared_encoder(
    names: Sequence[str], *, bundled: bool = True, max_datagram: int = DEFAULT_MAX_DATAGRAM
) -> VmcBlendEncoder:
    """One :class:`VmcBlendEncoder` per (names, bundled, max_datagram) for the
    whole process (cached), e.g. for :meth:`VmcBlendEncoder.encode_block`
    over many streams with the same rig."""
    return _cached_encoder(tuple(names), bool(bundled), int(max_datagram))


def encode_blend_frame(
    names: Sequence[str],
    values: np.ndarray | Sequence[float],
    *,
    bundled: bool = True,
    max_datagram: int = DEFAULT_MAX_DATAGRAM,
) -> list[bytes]:
    """Encode one blend-shape frame; see :class:`VmcBlendEncoder`.

    Convenience wrapper that caches an encoder per (names, bundled,
    max_datagram); senders keep their own :class:`VmcBlendEncoder`.
    """
    return _cached_encoder(tuple(names), bool(bundled), int(max_datagram)).encode(values)
