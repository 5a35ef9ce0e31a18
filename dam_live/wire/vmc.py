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
from functools import lru_cache
from typing import Sequence

import numpy as np

from ..errors import ConfigError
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
    "APPLY_MESSAGE",
    "encode_blend_value",
    "encode_ok",
    "encode_time",
    "VmcBlendEncoder",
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


class VmcBlendEncoder:
    """Encodes blend-shape frames for a fixed list of names.

    The address, type tags and padded name of every Val message, and the
    split of the frame into bundles, are computed once here; :meth:`encode`
    only packs the float32 values.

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
        else:
            largest = max([len(h) + 4 for h in self._val_heads] + [len(APPLY_MESSAGE)])
            if largest > self.max_datagram:
                raise ConfigError(
                    f"max_datagram={self.max_datagram} is smaller than a "
                    f"{largest}-byte VMC message"
                )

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
        return len(self._plan) if self.bundled else len(self.names) + 1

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
        raw = as_float32(values, len(self.names), self.names, what="VMC frame").tobytes()
        if not self.bundled:
            out = [head + raw[4 * i : 4 * i + 4] for i, head in enumerate(self._val_heads)]
            out.append(APPLY_MESSAGE)
            return out
        heads = self._element_heads
        out = []
        last = len(self._plan) - 1
        for number, indices in enumerate(self._plan):
            parts = [_BUNDLE_HEAD]
            parts.extend(heads[i] + raw[4 * i : 4 * i + 4] for i in indices)
            if number == last:
                parts.append(_APPLY_ELEMENT)
            out.append(b"".join(parts))
        return out


@lru_cache(maxsize=32)
def _cached_encoder(names: tuple[str, ...], bundled: bool, max_datagram: int) -> VmcBlendEncoder:
    return VmcBlendEncoder(names, bundled=bundled, max_datagram=max_datagram)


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
