"""VRChat OSC avatar parameters.

VRChat receives OSC on UDP 9000 (and sends on 9001). An avatar parameter is
set by a message to ``/avatar/parameters/<Name>`` with one int, float or
bool argument. Lip-sync drives custom float parameters; the common
community form is the VRCFaceTracking v2 one, ``FT/v2/JawOpen``, so names
get a configurable *prefix* (default :data:`DEFAULT_PARAMETER_PREFIX`).
The built-in parameters (``Viseme``, ``Voice``, ...) are VRChat's own and
are refused as targets.

VRChat takes one parameter per message, so a frame is a list of
datagrams, one per parameter.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import ConfigError, ProtocolError
from .osc import as_float32, encode_message, osc_string, validate_address

__all__ = [
    "PARAMETER_ADDRESS_PREFIX",
    "DEFAULT_PARAMETER_PREFIX",
    "VRCHAT_RECEIVE_PORT",
    "VRCHAT_SEND_PORT",
    "BUILTIN_PARAMETERS",
    "parameter_address",
    "encode_parameter",
    "VRChatParameterEncoder",
]

PARAMETER_ADDRESS_PREFIX = "/avatar/parameters/"
#: VRCFaceTracking v2 ("Unified Expressions") parameter prefix.
DEFAULT_PARAMETER_PREFIX = "FT/v2/"
#: VRChat listens for OSC here.
VRCHAT_RECEIVE_PORT = 9000
#: VRChat sends OSC (avatar changes, parameter echoes) here.
VRCHAT_SEND_PORT = 9001

#: VRChat's built-in avatar parameters, driven by VRChat itself: never targets.
BUILTIN_PARAMETERS = frozenset(
    {
        "IsLocal", "PreviewMode", "Viseme", "Voice", "GestureLeft", "GestureRight",
        "GestureLeftWeight", "GestureRightWeight", "AngularY", "VelocityX", "VelocityY",
        "VelocityZ", "VelocityMagnitude", "Upright", "Grounded", "Seated", "AFK",
        "TrackingType", "VRMode", "MuteSelf", "InStation", "Earmuffs", "IsOnFriendsList",
        "AvatarVersion", "ScaleModified", "ScaleFactor", "ScaleFactorInverse",
        "EyeHeightAsMeters", "EyeHeightAsPercent",
    }
)  # fmt: skip


def parameter_address(name: str, *, prefix: str = DEFAULT_PARAMETER_PREFIX) -> str:
    """The OSC address of avatar parameter *prefix* + *name*.

    Raises
    ------
    ConfigError
        If the parameter is a VRChat built-in or the address is not valid OSC.
    """
    if not isinstance(name, str) or not name:
        raise ConfigError(f"VRChat parameter name must be a non-empty string, got {name!r}")
    full = f"{prefix}{name}"
    if full in BUILTIN_PARAMETERS:
        raise ConfigError(
            f"VRChat parameter {full!r} is a built-in driven by VRChat itself; "
            f"drive lips through custom float parameters (e.g. prefix 'FT/v2/')"
        )
    address = PARAMETER_ADDRESS_PREFIX + full
    try:
        return validate_address(address)
    except ProtocolError as error:
        raise ConfigError(f"bad VRChat parameter {full!r}: {error}") from None


def encode_parameter(
    name: str, value: float | int | bool, *, prefix: str = DEFAULT_PARAMETER_PREFIX
) -> bytes:
    """One parameter message; bool -> T/F, int -> int32, float -> float32."""
    address = parameter_address(name, prefix=prefix)
    if isinstance(value, (bool, np.bool_)):
        return encode_message(address, (bool(value),))
    if isinstance(value, (int, np.integer)):
        return encode_message(address, (int(value),), types="i")
    return encode_message(address, (float(value),), types="f")


class VRChatParameterEncoder:
    """Encodes float parameter frames for a fixed list of parameter names.

    Parameters
    ----------
    names : sequence of str
        Parameter names without prefix (e.g. ``Retargeter.targets`` of the
        ``vrchat`` preset: ``"JawOpen"``, ``"LipFunnel"``, ...).
    prefix : str, default "FT/v2/"
        Put before every name; ``""`` for bare names.
    """

    def __init__(self, names: Sequence[str], *, prefix: str = DEFAULT_PARAMETER_PREFIX) -> None:
        self.names: tuple[str, ...] = tuple(names)
        self.prefix = prefix
        self.addresses: tuple[str, ...] = tuple(
            parameter_address(name, prefix=prefix) for name in self.names
        )
        # Address and ",f" type tags, everything but the 4 value bytes.
        self._heads = [osc_string(address) + osc_string(",f") for address in self.addresses]

    def encode(self, values: np.ndarray | Sequence[float]) -> list[bytes]:
        """One datagram per parameter.

        Parameters
        ----------
        values : array-like [shape=(len(names),)]
            Float parameter values (usually 0-1), sent as float32.

        Raises
        ------
        ProtocolError
            If *values* has the wrong length or a value is not finite.
        """
        raw = as_float32(values, len(self.names), self.names, what="VRChat frame").tobytes()
        return [head + raw[4 * i : 4 * i + 4] for i, head in enumerate(self._heads)]
