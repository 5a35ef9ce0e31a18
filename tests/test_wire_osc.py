"""OSC codec: byte-identical to python-osc, strict decoder."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message import OscMessage as PyOscMessage
from pythonosc.osc_message_builder import OscMessageBuilder

from dam_live.errors import ProtocolError
from dam_live.wire.osc import (
    BUNDLE_TAG,
    OscMessage,
    check_finite,
    decode_message,
    decode_packet,
    encode_bundle,
    encode_message,
    is_bundle,
    osc_string,
    validate_address,
)

VAL_A_HALF = bytes.fromhex("2f564d432f4578742f426c656e642f56616c00002c736600410000003f000000")
APPLY = bytes.fromhex("2f564d432f4578742f426c656e642f4170706c79000000002c000000")


def python_osc_message(address, args):
    builder = OscMessageBuilder(address=address)
    for value in args:
        builder.add_arg(value)
    return builder.build().dgram


def python_osc_bundle(messages):
    builder = OscBundleBuilder(IMMEDIATELY)
    for dgram in messages:
        builder.add_content(PyOscMessage(dgram))
    return builder.build().dgram


@pytest.mark.parametrize(
    "text, expected",
    [
        ("", b"\x00\x00\x00\x00"),
        ("abc", b"abc\x00"),
        ("abcd", b"abcd\x00\x00\x00\x00"),
        ("A", b"A\x00\x00\x00"),
        ("é", "é".encode() + b"\x00\x00"),
    ],
)
def test_osc_string_is_nul_terminated_and_padded(text, expected):
    assert osc_string(text) == expected


def test_protocol_test_vectors():
    assert encode_message("/VMC/Ext/Blend/Val", ("A", 0.5)) == VAL_A_HALF
    assert len(VAL_A_HALF) == 32
    assert encode_message("/VMC/Ext/Blend/Apply") == APPLY
    assert len(APPLY) == 28


def test_message_matches_python_osc_for_every_guessed_type():
    args = ["name", 3, -7, 2**40, 0.25, True, False, None, b"\x01\x02\x03"]
    assert encode_message("/a/b", args) == python_osc_message("/a/b", args)


def test_numpy_scalars_encode_like_python_scalars():
    numpy_args = [np.float64(0.25), np.float32(0.5), np.int64(3), np.bool_(True)]
    assert encode_message("/x", numpy_args) == encode_message("/x", [0.25, 0.5, 3, True])


def test_explicit_types_double_and_int64():
    dgram = encode_message("/x", (1.5, 5), types="dh")
    assert dgram == osc_string("/x") + osc_string(",dh") + struct.pack(">d", 1.5) + struct.pack(">q", 5)
    assert decode_message(dgram) == OscMessage("/x", "dh", (1.5, 5))


_address = st.lists(
    st.text(alphabet="abcXYZ019_-.", min_size=1, max_size=12), min_size=1, max_size=4
).map(lambda parts: "/" + "/".join(parts))
_arg = st.one_of(
    st.text(alphabet=st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)), max_size=20),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(width=32, allow_nan=False, allow_infinity=False),
    st.booleans(),
    st.none(),
    st.binary(min_size=1, max_size=17),
)


@settings(max_examples=150, deadline=None)
@given(address=_address, args=st.lists(_arg, max_size=6))
def test_message_matches_python_osc_property(address, args):
    ours = encode_message(address, args)
    assert ours == python_osc_message(address, args)
    assert len(ours) % 4 == 0
    decoded = decode_message(ours)
    parsed = PyOscMessage(ours)
    assert decoded.address == parsed.address == address
    assert list(decoded.args) == list(parsed.params)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(_address, st.lists(_arg, max_size=3)), min_size=1, max_size=5))
def test_bundle_matches_python_osc_property(items):
    messages = [encode_message(a, args) for a, args in items]
    ours = encode_bundle(messages)
    assert ours == python_osc_bundle(messages)
    assert [m.address for m in decode_packet(ours)] == [a for a, _ in items]


def test_bundle_layout_and_timetag():
    message = encode_message("/a", (1,))
    bundle = encode_bundle([message])
    assert bundle[:8] == BUNDLE_TAG
    assert struct.unpack(">Q", bundle[8:16])[0] == 1
    assert struct.unpack(">i", bundle[16:20])[0] == len(message)
    assert bundle[20:] == message
    timed = encode_bundle([message], timetag=0x0123456789ABCDEF)
    assert timed[8:16] == bytes.fromhex("0123456789abcdef")
    assert is_bundle(bundle) and not is_bundle(message)


def test_decode_bundle_matches_python_osc_parse():
    messages = [encode_message("/VMC/Ext/Blend/Val", (n, v)) for n, v in (("A", 0.5), ("O", 1.0))]
    bundle = encode_bundle(messages + [APPLY])
    parsed = OscBundle(bundle)
    ours = decode_packet(bundle)
    assert [(m.address, list(m.args)) for m in ours] == [
        (content.address, list(content.params)) for content in parsed
    ]
    assert ours[0] == OscMessage("/VMC/Ext/Blend/Val", "sf", ("A", 0.5))
    assert ours[2] == OscMessage("/VMC/Ext/Blend/Apply", "", ())


def test_nested_bundles_are_flattened():
    inner = encode_bundle([encode_message("/in", (1,))])
    outer = encode_bundle([encode_message("/out", (2,)), inner])
    assert [(m.address, m.args) for m in decode_packet(outer)] == [("/out", (2,)), ("/in", (1,))]


@pytest.mark.parametrize(
    "address", ["", "noslash", "/with space", "/star*", "/a,b", "/q?", "/[x]", "/{x}", "/nul\x00"]
)
def test_bad_addresses_are_refused(address):
    with pytest.raises(ProtocolError):
        validate_address(address)
    with pytest.raises(ProtocolError):
        encode_message(address)


def test_unencodable_values_raise_protocol_error():
    with pytest.raises(ProtocolError):
        encode_message("/x", (object(),))
    with pytest.raises(ProtocolError):
        encode_message("/x", (1e39,), types="f")  # beyond float32
    with pytest.raises(ProtocolError):
        encode_message("/x", (1, 2), types="i")
    with pytest.raises(ProtocolError):
        encode_message("/x", (1,), types="q")


@pytest.mark.parametrize(
    "dgram",
    [
        b"",
        b"/abc",  # no NUL
        b"/ab\x00,f\x00\x00",  # float missing
        osc_string("/a") + osc_string(",s") + b"abcd",  # string without NUL
        osc_string("/a") + osc_string(",x"),  # unknown tag
        osc_string("/a") + osc_string("f"),  # tag string without comma
        osc_string("/a") + osc_string(",i") + b"\x00\x00\x00\x01" + b"\x00" * 4,  # trailing
        osc_string("noslash") + osc_string(","),
        BUNDLE_TAG + b"\x00" * 4,  # short header
        BUNDLE_TAG + b"\x00" * 8 + struct.pack(">i", 64) + APPLY,  # element size past end
        BUNDLE_TAG + b"\x00" * 8 + struct.pack(">i", -4),
        BUNDLE_TAG + b"\x00" * 8 + struct.pack(">i", 6) + b"/a\x00\x00,\x00",
        b"\xff\xfe\x00\x00,\x00\x00\x00",  # bad UTF-8 address
    ],
)
def test_malformed_packets_raise_protocol_error(dgram):
    with pytest.raises(ProtocolError):
        decode_packet(dgram)


def test_deep_nesting_is_refused_not_recursed():
    packet = encode_message("/x")
    for _ in range(50):
        packet = encode_bundle([packet])
    with pytest.raises(ProtocolError, match="nested"):
        decode_packet(packet)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_decoder_only_ever_raises_protocol_error(data):
    try:
        decode_packet(data)
    except ProtocolError:
        pass


def test_check_finite_names_the_bad_value():
    check_finite(np.array([0.0, 1.0]), ("a", "b"))
    with pytest.raises(ProtocolError, match="'b'"):
        check_finite(np.array([0.0, np.nan]), ("a", "b"))
