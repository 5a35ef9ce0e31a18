"""VRChat OSC parameters: addresses, prefixes, python-osc equality."""

from __future__ import annotations

import numpy as np
import pytest
from pythonosc.osc_message_builder import OscMessageBuilder

from dam_live.errors import ConfigError, ProtocolError
from dam_live.wire.osc import decode_packet
from dam_live.wire.vrchat import (
    DEFAULT_PARAMETER_PREFIX,
    VRCHAT_RECEIVE_PORT,
    VRCHAT_SEND_PORT,
    VRChatParameterEncoder,
    encode_parameter,
    parameter_address,
)


def python_osc(address, value):
    builder = OscMessageBuilder(address)
    builder.add_arg(value)
    return builder.build().dgram


def test_constants():
    assert (VRCHAT_RECEIVE_PORT, VRCHAT_SEND_PORT, DEFAULT_PARAMETER_PREFIX) == (9000, 9001, "FT/v2/")


def test_addresses_with_and_without_prefix():
    assert parameter_address("JawOpen") == "/avatar/parameters/FT/v2/JawOpen"
    assert parameter_address("JawOpen", prefix="") == "/avatar/parameters/JawOpen"
    assert parameter_address("MouthA", prefix="Lip/") == "/avatar/parameters/Lip/MouthA"


def test_float_message_bytes():
    dgram = encode_parameter("JawOpen", 0.5)
    assert dgram == python_osc("/avatar/parameters/FT/v2/JawOpen", 0.5)
    # address (36 bytes incl. padding) + ",f\0\0" + 0.5 as float32 BE
    assert dgram[-8:] == b",f\x00\x00\x3f\x00\x00\x00"


def test_int_and_bool_parameters():
    assert encode_parameter("Mode", 3, prefix="") == python_osc("/avatar/parameters/Mode", 3)
    assert encode_parameter("Talking", True, prefix="") == python_osc("/avatar/parameters/Talking", True)
    assert decode_packet(encode_parameter("Talking", False, prefix=""))[0].types == "F"


def test_encoder_one_datagram_per_parameter_equal_to_python_osc():
    names = ["JawOpen", "LipFunnel", "MouthClosed"]
    values = np.array([0.25, 0.0, 1.0])
    datagrams = VRChatParameterEncoder(names).encode(values)
    assert datagrams == [
        python_osc(f"/avatar/parameters/FT/v2/{n}", float(v)) for n, v in zip(names, values)
    ]


@pytest.mark.parametrize("name", ["Viseme", "Voice", "GestureLeft"])
def test_builtin_parameters_are_refused(name):
    with pytest.raises(ConfigError, match="built-in"):
        parameter_address(name, prefix="")
    # with a prefix it is a custom parameter
    assert parameter_address(name, prefix="FT/v2/").endswith(f"/FT/v2/{name}")


def test_bad_names():
    with pytest.raises(ConfigError):
        parameter_address("")
    with pytest.raises(ConfigError):
        parameter_address("Jaw Open")
    with pytest.raises(ConfigError):
        VRChatParameterEncoder(["ok", "bad*"])


def test_bad_values():
    encoder = VRChatParameterEncoder(["A", "B"])
    with pytest.raises(ProtocolError):
        encoder.encode([0.1])
    with pytest.raises(ProtocolError, match="'B'"):
        encoder.encode([0.1, np.inf])
