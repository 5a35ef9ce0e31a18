"""WebSocket frame codecs: JSON text frames and the DAMF binary form."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dam_live.errors import ProtocolError
from dam_live.wire.frames import (
    BINARY_HEADER_SIZE,
    BINARY_MAGIC,
    BINARY_VERSION,
    decode_binary_frame,
    decode_channels_message,
    decode_json_frame,
    encode_binary_frame,
    encode_channels_message,
    encode_error,
    encode_json_frame,
    encode_welcome,
)


def test_json_frame_exact_text():
    text = encode_json_frame(
        ["JawOpen", "MouthClose"], np.array([0.123456, 1.0]), stream="main", t=1.5, seq=7
    )
    assert text == (
        '{"type":"frame","stream":"main","t":1.5,"seq":7,'
        '"weights":{"JawOpen":0.1235,"MouthClose":1.0}}'
    )


def test_json_frame_rounds_and_roundtrips(rng):
    names = [f"c{i}" for i in range(20)]
    values = rng.random(20)
    text = encode_json_frame(names, values, stream="s", t=12.3456789, seq=3)
    frame = decode_json_frame(text)
    assert (frame.stream, frame.seq) == ("s", 3)
    assert frame.t == 12.345679
    assert list(frame.weights) == names
    np.testing.assert_allclose(list(frame.weights.values()), values, atol=5e-5)
    assert all(round(v, 4) == v for v in frame.weights.values())


def test_json_frame_has_no_negative_zero():
    text = encode_json_frame(["a"], [-0.0], stream="s", t=0.0, seq=0)
    assert '"a":0.0' in text


def test_json_frame_refuses_bad_input():
    with pytest.raises(ProtocolError, match="'b'"):
        encode_json_frame(["a", "b"], [0.0, np.nan], stream="s", t=0.0, seq=0)
    with pytest.raises(ProtocolError):
        encode_json_frame(["a"], [0.0, 1.0], stream="s", t=0.0, seq=0)
    with pytest.raises(ProtocolError):
        encode_json_frame(["a"], [0.0], stream="s", t=float("inf"), seq=0)
    with pytest.raises(ProtocolError):
        encode_json_frame(["a"], [0.0], stream="s", t=0.0, seq=-1)


@pytest.mark.parametrize(
    "text",
    [
        "not json",
        "[1]",
        '{"type":"other"}',
        '{"type":"frame","stream":1,"t":0,"seq":0,"weights":{}}',
        '{"type":"frame","stream":"s","t":"x","seq":0,"weights":{}}',
        '{"type":"frame","stream":"s","t":0,"seq":-2,"weights":{}}',
        '{"type":"frame","stream":"s","t":0,"seq":0,"weights":{"a":"x"}}',
        '{"type":"frame","stream":"s","t":0,"seq":0,"weights":{"a":NaN}}',
    ],
)
def test_json_frame_decoder_errors(text):
    with pytest.raises(ProtocolError):
        decode_json_frame(text)


def test_channels_message_roundtrip():
    text = encode_channels_message(["JawOpen", "あ"], stream="main")
    assert json.loads(text) == {"type": "channels", "stream": "main", "channels": ["JawOpen", "あ"]}
    assert decode_channels_message(text) == ("main", ("JawOpen", "あ"))
    with pytest.raises(ProtocolError):
        decode_channels_message('{"type":"channels","stream":"s","channels":[1]}')


def test_error_and_welcome_messages():
    assert json.loads(encode_error("bad_json", "nope")) == {
        "type": "error", "code": "bad_json", "message": "nope",
    }  # fmt: skip
    assert json.loads(encode_welcome(4, format="binary")) == {
        "type": "welcome", "client": 4, "format": "binary",
    }  # fmt: skip


def test_binary_frame_layout_byte_for_byte():
    data = encode_binary_frame([0.5, 1.0], t=2.0, seq=258)
    assert data == (
        b"DAMF" + b"\x01" + b"\x00" + b"\x02\x00" + b"\x02\x01\x00\x00"
        + struct.pack("<d", 2.0) + b"\x00\x00\x00\x3f" + b"\x00\x00\x80\x3f"
    )  # fmt: skip
    assert BINARY_HEADER_SIZE == 20
    # values are 4-byte aligned for Float32Array(buffer, 20, n)
    np.testing.assert_array_equal(np.frombuffer(data, "<f4", offset=20), [0.5, 1.0])


@settings(max_examples=100, deadline=None)
@given(
    values=st.lists(st.floats(0, 1, width=32), max_size=70),
    t=st.floats(0, 1e6),
    seq=st.integers(0, 2**40),
)
def test_binary_roundtrip_property(values, t, seq):
    frame = decode_binary_frame(encode_binary_frame(values, t=t, seq=seq))
    assert frame.t == t
    assert frame.seq == seq % 2**32
    assert frame.version == BINARY_VERSION and frame.flags == 0
    np.testing.assert_array_equal(frame.values, np.float32(values))


def test_binary_encoder_errors():
    with pytest.raises(ProtocolError):
        encode_binary_frame([np.nan], t=0.0, seq=0)
    with pytest.raises(ProtocolError):
        encode_binary_frame(np.zeros((2, 2)), t=0.0, seq=0)
    with pytest.raises(ProtocolError):
        encode_binary_frame(np.zeros(70000), t=0.0, seq=0)
    with pytest.raises(ProtocolError):
        encode_binary_frame([0.0], t=0.0, seq=0, flags=256)


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"DAMF",
        b"XXXX" + encode_binary_frame([0.5], t=0.0, seq=0)[4:],
        b"DAMF\x02" + encode_binary_frame([0.5], t=0.0, seq=0)[5:],
        encode_binary_frame([0.5], t=0.0, seq=0)[:-1],
        encode_binary_frame([0.5], t=0.0, seq=0) + b"\x00\x00\x00\x00",
    ],
)
def test_binary_decoder_errors(data):
    with pytest.raises(ProtocolError):
        decode_binary_frame(data)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=100))
def test_binary_decoder_only_raises_protocol_error(data):
    try:
        decode_binary_frame(BINARY_MAGIC + data)
    except ProtocolError:
        pass
