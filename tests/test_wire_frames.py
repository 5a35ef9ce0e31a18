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
    AUDIO_ENCODINGS,
    BINARY_HEADER_SIZE,
    BINARY_MAGIC,
    BINARY_VERSION,
    DEFAULT_AUDIO_CHUNK_BYTES,
    JsonFrameEncoder,
    decode_audio_message,
    decode_binary_frame,
    decode_channels_message,
    decode_json_frame,
    encode_audio_message,
    encode_audio_messages,
    encode_audio_stop,
    encode_binary_frame,
    encode_channels_message,
    encode_error,
    encode_json_frame,
    encode_welcome,
)

_reference_dumps = json.JSONEncoder(ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode


def reference_json_frame(names, values, *, stream, t, seq, decimals=4):
    """The JSON frame as the first implementation built it (json module), the oracle."""
    rounded = (np.round(np.asarray(values, dtype=np.float64), decimals) + 0.0).tolist()
    return _reference_dumps({
        "type": "frame", "stream": str(stream), "t": round(float(t), 6), "seq": int(seq),
        "weights": dict(zip(names, rounded)),
    })  # fmt: skip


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


# -- the fast JSON encoder: the same text as the json module ---------------------------

weights = st.one_of(
    st.floats(-1.5, 1.5),
    st.floats(allow_nan=False, allow_infinity=False, min_value=-1e300, max_value=1e300),
    st.sampled_from([0.0, -0.0, 1.0, -1.0, 0.00005, -0.00005, 0.00015, 2.00005, 1e-300, 12345.678901]),
)


@settings(max_examples=300, deadline=None)
@given(
    values=st.lists(weights, max_size=60),
    t=st.floats(-1e6, 1e6),
    seq=st.integers(0, 2**40),
    decimals=st.sampled_from([4, 4, 4, 0, 2, 6, -1]),
)
def test_json_frame_text_equals_the_json_module(values, t, seq, decimals):
    names = [f"n{i}" for i in range(len(values))]
    expected = reference_json_frame(names, values, stream="main", t=t, seq=seq, decimals=decimals)
    assert encode_json_frame(names, values, stream="main", t=t, seq=seq, decimals=decimals) == expected
    assert json.loads(expected) == json.loads(
        encode_json_frame(names, values, stream="main", t=t, seq=seq, decimals=decimals)
    )


def test_json_frame_text_with_awkward_names_and_streams(rng):
    names = ['quote"d', "back\\slash", "percent%s", "あ", "tab\t", "a", "a"]  # "a" twice: last value wins
    values = rng.normal(0, 2, len(names))
    for stream in ("main", 'we"ird', "%d", "ストリーム"):
        assert encode_json_frame(names, values, stream=stream, t=0.5, seq=3) == reference_json_frame(
            names, values, stream=stream, t=0.5, seq=3
        )


def test_json_frame_encoder_for_several_streams_is_the_frames_message(rng):
    streams = [("alice", ["JawOpen", "MouthClose"]), ("bob", ["A", "I", "U"]), ("carol", [])]
    encoder = JsonFrameEncoder(streams)
    np.testing.assert_array_equal(encoder.offsets, [0, 2, 5, 5])
    values = rng.random(5)
    times = [1.1345, 1.0845, 1.2]
    text = encoder.encode(values, times=np.array(times), seq=74)
    parts = [
        reference_json_frame(names, values[a:b], stream=name, t=t, seq=74)
        for (name, names), a, b, t in zip(streams, encoder.offsets[:-1], encoder.offsets[1:], times)
    ]
    assert text == '{"type":"frames","seq":74,"frames":[%s]}' % ",".join(parts)
    single = JsonFrameEncoder(streams[:1], frames_message=True).encode(values[:2], times=[1.0], seq=1)
    assert json.loads(single)["type"] == "frames" and len(json.loads(single)["frames"]) == 1
    with pytest.raises(ProtocolError):
        JsonFrameEncoder(streams, frames_message=False)


def test_json_frame_encoder_block_of_many_streams_is_exact(rng):
    names = [f"c{i}" for i in range(52)]
    encoder = JsonFrameEncoder([(f"s{i}", names) for i in range(300)])
    block = rng.random((300, 52))
    block[0, :3] = [-0.0, -0.00004, 7.5]  # -0.0, rounds to -0.0, outside the text table
    times = 2.0 - rng.integers(0, 3, 300) * 0.04
    text = encoder.encode(block.ravel(), times=times, seq=9)
    decoded = json.loads(text)
    assert [f["stream"] for f in decoded["frames"]] == [f"s{i}" for i in range(300)]
    for i in (0, 1, 299):
        assert json.dumps(decoded["frames"][i], separators=(",", ":"), ensure_ascii=False) == reference_json_frame(
            names, block[i], stream=f"s{i}", t=times[i], seq=9
        )


@pytest.mark.parametrize("outside", [False, True])
def test_json_frame_encoder_many_streams_text_is_exact_on_both_paths(rng, outside):
    # Many values: the text kernel writes the message (one weight outside the
    # table of texts: joined in Python instead); both exactly the json module's.
    names = ['quote"d', "back\\slash", "あ", "tab\t", "a", "a"] + [f"c{i}" for i in range(40)]
    streams = [(name, names) for name in ["main", 'we"ird', "ストリーム"] + [f"s{i}" for i in range(7)]]
    encoder = JsonFrameEncoder(streams)
    assert (encoder._template is not None) and len(names) * len(streams) >= 256
    block = rng.uniform(-2, 2, (len(streams), len(names)))
    block[0, :3] = [-0.0, -0.00004, 1.99996]  # -0.0, a rounded -0.0, the table's last text
    if outside:
        block[4, 7] = 7.5
    times = 2.0 - rng.integers(0, 3, len(streams)) * 0.04 + 1e-7
    text = encoder.encode(block.ravel(), times=times, seq=12345)
    parts = [reference_json_frame(n, row, stream=name, t=t, seq=12345) for (name, n), row, t in zip(streams, block, times)]
    assert text == '{"type":"frames","seq":12345,"frames":[%s]}' % ",".join(parts)


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_json_frame_encoder_errors():
    encoder = JsonFrameEncoder([("a", ["x", "y"])])
    with pytest.raises(ProtocolError, match="'y'"):
        encoder.encode([0.0, np.nan], times=[0.0], seq=0)
    with pytest.raises(ProtocolError):
        encoder.encode([0.0, 1e306], times=[0.0], seq=0)  # rounding overflows
    with pytest.raises(ProtocolError):
        encoder.encode([0.0], times=[0.0], seq=0)
    with pytest.raises(ProtocolError):
        encoder.encode([0.0, 0.0], times=[np.inf], seq=0)
    with pytest.raises(ProtocolError):
        encoder.encode([0.0, 0.0], times=[0.0, 1.0], seq=0)
    with pytest.raises(ProtocolError):
        encoder.encode([0.0, 0.0], times=[0.0], seq=-1)
    with pytest.raises(ProtocolError):
        JsonFrameEncoder([])


# -- audio -------------------------------------------------------------------------------


def test_audio_message_exact_text():
    text = encode_audio_message(np.array([0, 16384, -32768], dtype=np.int16), stream="main", t=12.3456789, rate=22050)
    assert text == (
        '{"type":"audio","stream":"main","t":12.345679,"rate":22050,"channels":1,'
        '"encoding":"pcm_s16le","data":"AAAAQACA"}'
    )
    assert encode_audio_stop(stream="main") == '{"type":"audio_stop","stream":"main"}'
    assert encode_audio_stop() == '{"type":"audio_stop"}'


@pytest.mark.parametrize("encoding", sorted(AUDIO_ENCODINGS))
@pytest.mark.parametrize("channels", [1, 2])
def test_audio_roundtrip(rng, encoding, channels):
    floats = rng.uniform(-1, 1, (1000, channels))
    chunk = decode_audio_message(encode_audio_message(floats, stream="s", t=1.5, rate=16000, encoding=encoding))
    assert (chunk.stream, chunk.t, chunk.rate, chunk.encoding, chunk.channels) == ("s", 1.5, 16000, encoding, channels)
    assert chunk.samples.shape == (1000, channels) and chunk.duration == 1000 / 16000
    if encoding == "f32le":
        np.testing.assert_array_equal(chunk.samples, floats.astype(np.float32))
    else:
        np.testing.assert_allclose(chunk.samples / 32768, floats, atol=1 / 32768)
    ints = rng.integers(-32768, 32768, 500).astype(np.int16)
    back = decode_audio_message(encode_audio_message(ints, stream="s", t=0.0, rate=8000, encoding=encoding)).samples[:, 0]
    np.testing.assert_array_equal(back if encoding == "pcm_s16le" else back * 32768, ints)


def test_audio_float_samples_clip_at_full_scale():
    chunk = decode_audio_message(encode_audio_message([2.0, -2.0, 1.0, -1.0], stream="s", t=0.0, rate=8000))
    np.testing.assert_array_equal(chunk.samples[:, 0], [32767, -32768, 32767, -32768])


def test_audio_chunks_cover_the_sound_with_their_own_times():
    pcm = np.arange(50_000, dtype=np.int16)
    messages = encode_audio_messages(pcm, stream="say", t=2.0, rate=22050, max_chunk_bytes=40_000)
    chunks = [decode_audio_message(m) for m in messages]
    assert [c.samples.shape[0] for c in chunks] == [20_000, 20_000, 10_000]
    np.testing.assert_array_equal(np.concatenate([c.samples[:, 0] for c in chunks]), pcm)
    for chunk, first in zip(chunks, (0, 20_000, 40_000)):
        assert chunk.t == pytest.approx(2.0 + first / 22050, abs=1e-6)
    assert encode_audio_messages(np.zeros(0, np.int16), stream="s", t=0.0, rate=8000) == []
    # The default chunk: ~6 s of 22 050 Hz mono int16 in one message.
    assert len(encode_audio_messages(np.zeros(22050 * 5, np.int16), stream="s", t=0.0, rate=22050)) == 1
    assert DEFAULT_AUDIO_CHUNK_BYTES // 2 > 22050 * 5


@pytest.mark.parametrize(
    "kwargs",
    [
        {"samples": [0.0, np.nan]},
        {"samples": np.zeros((2, 2, 2))},
        {"samples": np.zeros((4, 9))},  # 9 channels
        {"samples": np.array([40000])},  # not int16
        {"samples": np.array(["a"])},
        {"rate": 100},
        {"rate": 22050.0},
        {"encoding": "mp3"},
        {"t": float("nan")},
    ],
)
def test_audio_encoder_errors(kwargs):
    args = {"samples": [0.0, 0.1], "stream": "s", "t": 0.0, "rate": 8000, **kwargs}
    with pytest.raises(ProtocolError):
        encode_audio_message(args.pop("samples"), **args)


@pytest.mark.parametrize(
    "message",
    [
        "not json",
        {"type": "frame"},
        {"type": "audio", "rate": 8000, "data": "AAAA", "stream": 3},
        {"type": "audio", "rate": 8000, "data": "AAAA", "t": "soon"},
        {"type": "audio", "rate": 1, "data": "AAAA"},
        {"type": "audio", "rate": 8000, "channels": 0, "data": "AAAA"},
        {"type": "audio", "rate": 8000, "encoding": "pcm_u8", "data": "AAAA"},
        {"type": "audio", "rate": 8000, "data": 7},
        {"type": "audio", "rate": 8000, "data": "@@not base64@@"},
        {"type": "audio", "rate": 8000, "data": "AAA="},  # 2 bytes: fine for s16, not for 2 channels
    ],
)
def test_audio_decoder_errors(message):
    text = message if isinstance(message, str) else json.dumps(message)
    if isinstance(message, dict) and message.get("data") == "AAA=":
        assert decode_audio_message(text).samples.shape == (1, 1)
        text = json.dumps({**message, "channels": 2})
    with pytest.raises(ProtocolError):
        decode_audio_message(text)
