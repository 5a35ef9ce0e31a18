"""VMC blend frames: test vectors, python-osc equality, valid split bundles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from dam_live.errors import ConfigError, ProtocolError
from dam_live.retarget import ARKIT_NAMES
from dam_live.wire.osc import decode_packet, is_bundle
from dam_live.wire.vmc import (
    APPLY_MESSAGE,
    BLEND_APPLY_ADDRESS,
    BLEND_VAL_ADDRESS,
    DEFAULT_MAX_DATAGRAM,
    MARIONETTE_PORT,
    PERFORMER_PORT,
    VmcBlendEncoder,
    encode_blend_frame,
    encode_blend_value,
    encode_ok,
    encode_time,
)

VAL_A_HALF = bytes.fromhex("2f564d432f4578742f426c656e642f56616c00002c736600410000003f000000")
APPLY = bytes.fromhex("2f564d432f4578742f426c656e642f4170706c79000000002c000000")


def python_osc_frame(names, values):
    bundle = OscBundleBuilder(IMMEDIATELY)
    for name, value in zip(names, values):
        message = OscMessageBuilder(BLEND_VAL_ADDRESS)
        message.add_arg(name, "s")
        message.add_arg(float(value), "f")
        bundle.add_content(message.build())
    bundle.add_content(OscMessageBuilder(BLEND_APPLY_ADDRESS).build())
    return bundle.build().dgram


def frame_contents(datagrams):
    """(names, values, apply positions) over all datagrams, in order."""
    names, values, applies = [], [], []
    for number, dgram in enumerate(datagrams):
        for message in decode_packet(dgram):
            if message.address == BLEND_VAL_ADDRESS:
                assert message.types == "sf"
                names.append(message.args[0])
                values.append(message.args[1])
            else:
                assert message.address == BLEND_APPLY_ADDRESS and message.args == ()
                applies.append(number)
    return names, values, applies


def test_constants():
    assert (MARIONETTE_PORT, PERFORMER_PORT, DEFAULT_MAX_DATAGRAM) == (39539, 39540, 1472)


def test_protocol_test_vectors():
    assert encode_blend_value("A", 0.5) == VAL_A_HALF
    assert APPLY_MESSAGE == APPLY


def test_small_frame_is_one_bundle_equal_to_python_osc():
    names, values = ["A", "I", "U", "E", "O"], [0.5, 0.0, 1.0, 0.125, 0.75]
    (bundle,) = encode_blend_frame(names, values)
    assert bundle == python_osc_frame(names, values)
    assert bundle[-len(APPLY) :] == APPLY


def test_arkit_frame_splits_into_valid_bundles_with_apply_last(rng):
    values = rng.random(52)
    datagrams = VmcBlendEncoder(ARKIT_NAMES).encode(values)
    assert len(datagrams) == 2
    assert all(len(d) <= DEFAULT_MAX_DATAGRAM for d in datagrams)
    for dgram in datagrams:
        assert is_bundle(dgram)
        assert len(list(OscBundle(dgram))) >= 1  # python-osc accepts every part
    names, got, applies = frame_contents(datagrams)
    assert names == list(ARKIT_NAMES)
    np.testing.assert_array_equal(np.float32(got), values.astype(np.float32))
    assert applies == [len(datagrams) - 1]


def test_apply_gets_its_own_bundle_when_the_last_is_full():
    # One Val element is 36 bytes: 16 + 36 = 52 fits 60, adding Apply (32) does not.
    datagrams = encode_blend_frame(["A"], [0.5], max_datagram=60)
    assert len(datagrams) == 2
    assert decode_packet(datagrams[1])[0].address == BLEND_APPLY_ADDRESS
    assert [m.address for m in decode_packet(datagrams[0])] == [BLEND_VAL_ADDRESS]


def test_empty_frame_is_apply_only():
    (bundle,) = encode_blend_frame([], [])
    assert [m.address for m in decode_packet(bundle)] == [BLEND_APPLY_ADDRESS]


@settings(max_examples=80, deadline=None)
@given(
    names=st.lists(st.text(alphabet="AEIOUaeiouJawOpenSmileLeft_", min_size=1, max_size=40),
                   min_size=0, max_size=60),
    max_datagram=st.integers(min_value=120, max_value=3000),
    bundled=st.booleans(),
)
def test_split_property(names, max_datagram, bundled):
    values = np.linspace(0.0, 1.0, len(names))
    datagrams = encode_blend_frame(names, values, bundled=bundled, max_datagram=max_datagram)
    assert all(len(d) <= max_datagram for d in datagrams)
    assert all(is_bundle(d) == bundled for d in datagrams)
    got_names, got_values, applies = frame_contents(datagrams)
    assert got_names == names
    np.testing.assert_array_equal(np.float32(got_values), values.astype(np.float32))
    assert applies == [len(datagrams) - 1]


def test_unbundled_mode_is_one_message_per_datagram():
    datagrams = encode_blend_frame(["A", "O"], [0.5, 0.25], bundled=False)
    assert datagrams[0] == VAL_A_HALF
    assert datagrams[-1] == APPLY
    assert len(datagrams) == 3
    assert VmcBlendEncoder(["A", "O"], bundled=False).datagram_count == 3


def test_datagram_count_matches_encode():
    encoder = VmcBlendEncoder(ARKIT_NAMES, max_datagram=500)
    assert encoder.datagram_count == len(encoder.encode(np.zeros(52)))


def test_configuration_errors():
    with pytest.raises(ConfigError):
        VmcBlendEncoder(["A"], max_datagram=40)  # cannot hold a bundle with Apply
    with pytest.raises(ConfigError, match="name"):
        VmcBlendEncoder(["x" * 200], max_datagram=100)
    with pytest.raises(ConfigError):
        VmcBlendEncoder(["x" * 200], bundled=False, max_datagram=100)
    with pytest.raises(ConfigError):
        VmcBlendEncoder([""])
    with pytest.raises(ConfigError):
        VmcBlendEncoder([3])


def test_bad_values_raise_protocol_error():
    encoder = VmcBlendEncoder(["A", "I"])
    with pytest.raises(ProtocolError, match="2 values"):
        encoder.encode([0.5])
    with pytest.raises(ProtocolError, match="'I'"):
        encoder.encode([0.5, np.nan])
    with pytest.raises(ProtocolError):
        encoder.encode([0.5, 1e39])  # overflows float32


def test_names_are_case_sensitive_and_unicode():
    (bundle,) = encode_blend_frame(["a", "A", "あ"], [0.1, 0.2, 0.3])
    names, _, _ = frame_contents([bundle])
    assert names == ["a", "A", "あ"]


def test_ok_and_time_messages_match_python_osc():
    ok = OscMessageBuilder("/VMC/Ext/OK")
    ok.add_arg(1)
    assert encode_ok() == ok.build().dgram
    t = OscMessageBuilder("/VMC/Ext/T")
    t.add_arg(12.5)
    assert encode_time(12.5) == t.build().dgram


def reference_frame(names, values, *, bundled=True, max_datagram=DEFAULT_MAX_DATAGRAM):
    """The datagrams as the first implementation built them (message by message), the oracle."""
    from dam_live.wire.osc import BUNDLE_HEADER_SIZE, bundle_element, encode_bundle

    messages = [encode_blend_value(n, float(np.float32(v))) for n, v in zip(names, values)]
    if not bundled:
        return messages + [APPLY_MESSAGE]
    out, current, used = [], [], BUNDLE_HEADER_SIZE
    for message in messages:
        if used + len(bundle_element(message)) > max_datagram:
            out.append(current)
            current, used = [], BUNDLE_HEADER_SIZE
        current.append(message)
        used += len(bundle_element(message))
    if used + len(bundle_element(APPLY_MESSAGE)) > max_datagram:
        out.append(current)
        current = []
    out.append(current + [APPLY_MESSAGE])
    return [encode_bundle(contents) for contents in out]


@settings(max_examples=150, deadline=None)
@given(
    values=st.lists(
        st.one_of(st.floats(-2, 2), st.floats(-3.4e38, 3.4e38), st.sampled_from([0.0, -0.0, 1e-45, 3.4028234e38])),
        min_size=0, max_size=70,
    ),
    bundled=st.booleans(),
    max_datagram=st.sampled_from([200, 600, DEFAULT_MAX_DATAGRAM, 9000]),
)
def test_template_encoder_is_byte_identical_to_packing_each_message(values, bundled, max_datagram):
    names = [ARKIT_NAMES[i % 52] + ("x" * (i // 52)) for i in range(len(values))]
    got = VmcBlendEncoder(names, bundled=bundled, max_datagram=max_datagram).encode(np.array(values))
    assert got == reference_frame(names, values, bundled=bundled, max_datagram=max_datagram)


def test_datagrams_are_copies_that_later_frames_do_not_change(rng):
    encoder = VmcBlendEncoder(ARKIT_NAMES)
    first_values, second_values = rng.random(52), rng.random(52)
    first = encoder.encode(first_values)
    encoder.encode(second_values)
    assert first == reference_frame(ARKIT_NAMES, first_values)
    assert all(isinstance(d, bytes) for d in first)


def test_values_at_the_float32_limit_and_lists():
    encoder = VmcBlendEncoder(["A", "B"])
    top = float(np.finfo(np.float32).max)
    assert encoder.encode([top, -top]) == reference_frame(["A", "B"], [top, -top])  # the exact path
    assert encoder.encode([0.25, 1]) == reference_frame(["A", "B"], [0.25, 1.0])
    with pytest.raises(ProtocolError):
        encoder.encode(np.zeros((1, 2)))


@pytest.mark.parametrize(
    "bundled, max_datagram", [(True, 65507), (True, 1472), (True, 300), (False, 1472)]
)
def test_encode_block_equals_encode_frame_by_frame(rng, bundled, max_datagram):
    # one bundle a frame, bundles split to fit a LAN datagram or a tiny one, one message a datagram
    encoder = VmcBlendEncoder(ARKIT_NAMES, bundled=bundled, max_datagram=max_datagram)
    for count in (1, 3, 7, 3):  # the block buffer is remade when the count changes, reused when not
        values = rng.uniform(-1, 2, (count, len(ARKIT_NAMES)))
        block = encoder.encode_block(values)
        assert block == [encoder.encode(row) for row in values]
        assert all(len(frame) == encoder.datagram_count for frame in block)
    values[1, 4] = np.nan
    with pytest.raises(ProtocolError):  # the bad frame is refused as encode refuses it
        encoder.encode_block(values)
