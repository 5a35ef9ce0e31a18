"""Live Link Face packets: layout checked with an independent struct parse."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dam_live.errors import ConfigError, ProtocolError
from dam_live.retarget import ARKIT_NAMES
from dam_live.wire.livelink import (
    EXTRA_NAMES,
    LIVELINK_NAMES,
    LIVELINK_PORT,
    PACKET_VERSION,
    VALUE_COUNT,
    LiveLinkEncoder,
    decode_livelink,
    encode_livelink,
    frame_time,
)


def struct_parse(packet):
    """Independent parse straight from protocols.md."""
    index = 0
    (version,) = struct.unpack_from(">B", packet, index)
    index += 1
    (n,) = struct.unpack_from(">i", packet, index)
    device = packet[index + 4 : index + 4 + n].decode()
    index += 4 + n
    (n,) = struct.unpack_from(">i", packet, index)
    subject = packet[index + 4 : index + 4 + n].decode()
    index += 4 + n
    frame, sub, num, den = struct.unpack_from(">ifii", packet, index)
    index += 16
    (count,) = struct.unpack_from(">B", packet, index)
    index += 1
    values = struct.unpack_from(f">{count}f", packet, index)
    assert index + 4 * count == len(packet)
    return version, device, subject, frame, sub, num, den, count, values


def test_constants_and_names():
    assert (LIVELINK_PORT, PACKET_VERSION, VALUE_COUNT) == (11111, 6, 61)
    assert len(ARKIT_NAMES) == 52 and len(set(ARKIT_NAMES)) == 52
    assert ARKIT_NAMES[0] == "EyeBlinkLeft" and ARKIT_NAMES[17] == "JawOpen"
    assert ARKIT_NAMES[15:17] == ("JawLeft", "JawRight") and ARKIT_NAMES[51] == "TongueOut"
    assert LIVELINK_NAMES[52:] == EXTRA_NAMES and EXTRA_NAMES[0] == "HeadYaw"


def test_packet_layout_byte_for_byte():
    values = np.zeros(52)
    values[17] = 0.5  # JawOpen
    packet = encode_livelink(
        values, device_id="dev", subject="Face", frame_number=7, subframe=0.25,
        rate_numerator=60, rate_denominator=1,
    )  # fmt: skip
    expected = (
        b"\x06"
        + b"\x00\x00\x00\x03dev"
        + b"\x00\x00\x00\x04Face"
        + b"\x00\x00\x00\x07" + b"\x3e\x80\x00\x00" + b"\x00\x00\x00\x3c" + b"\x00\x00\x00\x01"
        + b"\x3d"
        + b"\x00" * (17 * 4) + b"\x3f\x00\x00\x00" + b"\x00" * ((61 - 18) * 4)
    )  # fmt: skip
    assert packet == expected
    assert len(packet) == 270 + 3 + 4


def test_struct_parse_agrees(rng):
    values = rng.random(52)
    packet = encode_livelink(values, device_id="iPhone-ÄÖ", subject="subj", frame_number=123)
    version, device, subject, frame, sub, num, den, count, parsed = struct_parse(packet)
    assert (version, device, subject, frame, sub, num, den, count) == (
        6, "iPhone-ÄÖ", "subj", 123, 0.0, 60, 1, 61,
    )  # fmt: skip
    np.testing.assert_array_equal(np.float32(parsed[:52]), values.astype(np.float32))
    assert parsed[52:] == (0.0,) * 9


def test_roundtrip_with_decoder(rng):
    values = rng.random(52)
    extras = rng.uniform(-1, 1, 9)
    packet = encode_livelink(values, extras=extras, frame_number=5, subframe=0.5, rate_numerator=30)
    frame = decode_livelink(packet)
    np.testing.assert_array_equal(frame.arkit, values.astype(np.float32))
    np.testing.assert_array_equal(frame.extras, extras.astype(np.float32))
    assert (frame.frame_number, frame.subframe, frame.rate_numerator) == (5, 0.5, 30)
    assert frame.time == pytest.approx(5.5 / 30)


def test_encoder_frame_time_from_seconds():
    encoder = LiveLinkEncoder(device_id="d", subject="s", fps=60)
    frame = decode_livelink(encoder.encode(np.zeros(52), t=2.5 + 0.25 / 60))
    assert frame.frame_number == 150
    assert frame.subframe == pytest.approx(0.25, abs=1e-4)
    assert (frame.rate_numerator, frame.rate_denominator) == (60, 1)
    assert decode_livelink(encoder.encode(np.zeros(52), frame_number=9)).frame_number == 9
    assert frame_time(1.0, 30) == (30, 0.0)


def test_every_tick_is_its_own_frame_and_the_sub_frame_stays_below_one():
    # 40 of 173 packets carried a sub-frame of exactly 1.0 (frame k-1 + 0.99999999
    # rounded to float32), so frame numbers repeated and then skipped.
    encoder = LiveLinkEncoder(device_id="d", subject="s", fps=60)
    start = 1797478689.434330 % 86400  # a wall-clock-sized time of day
    frames = [decode_livelink(encoder.encode(np.zeros(52), t=start + k / 60)) for k in range(2000)]
    numbers = np.array([f.frame_number for f in frames])
    subs = np.array([f.subframe for f in frames])
    assert np.all(np.diff(numbers) == 1) and np.all((subs >= 0) & (subs < 1))
    for k in range(0, 200000, 7):  # ticks at k / fps exactly, as a frame clock makes them
        number, sub = frame_time(k / 60, 60)
        assert number == k and sub == 0.0
    number, sub = frame_time((5 + 0.99999999) / 60, 60)
    assert (number, sub) == (6, 0.0)  # rounds to 1.0 in float32: the next frame


def test_frame_numbers_wrap_instead_of_overflowing():
    packet = encode_livelink(np.zeros(52), frame_number=2**31 + 5)
    assert decode_livelink(packet).frame_number == 5


def test_bad_inputs():
    with pytest.raises(ProtocolError, match="52"):
        encode_livelink(np.zeros(51))
    with pytest.raises(ProtocolError, match="JawOpen"):
        bad = np.zeros(52)
        bad[17] = np.nan
        encode_livelink(bad)
    with pytest.raises(ProtocolError):
        frame_time(float("nan"))
    with pytest.raises(ConfigError):
        LiveLinkEncoder(fps=0)


@pytest.mark.parametrize(
    "mutate",
    [
        lambda p: b"",
        lambda p: b"\x05" + p[1:],  # version
        lambda p: p[:-1],  # truncated
        lambda p: p + b"\x00",  # trailing
        lambda p: p[:1] + b"\x7f\xff\xff\xff" + p[5:],  # device id length too long
        lambda p: p[:1] + b"\xff\xff\xff\xff" + p[5:],  # negative length
        lambda p: p[:20],
    ],
)
def test_malformed_packets(mutate):
    packet = encode_livelink(np.zeros(52), device_id="d", subject="s")
    with pytest.raises(ProtocolError):
        decode_livelink(mutate(packet))


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_decoder_only_ever_raises_protocol_error(data):
    try:
        decode_livelink(b"\x06" + data)
    except ProtocolError:
        pass
