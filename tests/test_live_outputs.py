"""Outputs: frames in, payloads out, byte for byte what the wire codecs make (no sockets)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from dam_live.errors import ConfigError, ProtocolError
from dam_live.events import PhonemeEvent
from dam_live.live.outputs import (
    ConsoleOutput,
    Datagrams,
    LiveLinkOutput,
    TextLine,
    VmcOutput,
    VRChatOutput,
    WebSocketOutput,
    WsChannels,
    WsFrame,
    WsMessage,
)
from dam_live.retarget import ARKIT_NAMES
from dam_live.wire.frames import (
    decode_audio_message,
    decode_binary_frame,
    encode_audio_stop,
    encode_channels_message,
)
from dam_live.wire.livelink import decode_livelink
from dam_live.wire.vmc import DEFAULT_MAX_DATAGRAM, LOOPBACK_MAX_DATAGRAM, encode_blend_frame
from dam_live.wire.vrchat import VRChatParameterEncoder


def frames_of(payloads) -> list:
    return [p for p in payloads if isinstance(p, WsFrame)]


def test_ws_output_sends_only_the_streams_it_got():
    ws = WebSocketOutput()
    published = []
    for name in ("a", "b", "c"):
        ws.bind(name, ["JawOpen", "MouthClose"])
    ws.send("c", 0.5, 7, np.array([0.25, 0.0]))
    ws.send("a", 0.5, 7, np.array([0.5, 1.0]))
    published += frames_of(ws.flush())
    message = json.loads(published[-1].json_text)
    assert [f["stream"] for f in message["frames"]] == ["a", "c"]
    assert message["frames"][1]["weights"] == {"JawOpen": 0.25, "MouthClose": 0.0}
    published += frames_of(ws.flush())  # nothing new: nothing published
    assert len(published) == 1
    assert ws.stats() == {"published": 1, "audio_messages": 0, "audio_stops": 0}


def test_ws_channels_message_once_and_only_for_one_stream():
    ws = WebSocketOutput()
    ws.bind("main", ["JawOpen", "MouthClose"])
    assert ws.channels_message == encode_channels_message(["JawOpen", "MouthClose"], stream="main")
    assert ws.control() == [WsChannels(ws.channels_message)]
    assert ws.control() == []  # once
    ws.send("main", 0.0, 0, np.zeros(2))
    assert [type(p) for p in ws.flush()] == [WsFrame]
    several = WebSocketOutput()
    several.bind("a", ["JawOpen"])
    several.bind("b", ["JawOpen"])
    assert several.channels_message is None and several.control() == []


def test_ws_encodes_only_the_formats_read(caplog):
    ws = WebSocketOutput()
    ws.bind("main", ["JawOpen", "MouthClose"])
    ws.control()
    ws.formats = set()
    ws.send("main", 0.25, 3, np.array([0.5, 0.0]))
    assert ws.flush() == [] and ws.published == 0
    ws.formats = {"binary"}
    ws.send("main", 0.25, 4, np.array([0.5, 0.0]))
    ((json_text, binary),) = frames_of(ws.flush())
    assert json_text is None and decode_binary_frame(binary).seq == 4
    several = WebSocketOutput()
    several.formats = {"json", "binary"}
    several.bind("a", ["JawOpen"])
    several.bind("b", ["JawOpen"])
    with caplog.at_level(logging.WARNING):
        for seq in range(3):
            several.send_block(["a", "b"], np.array([0.0, 0.0]), seq, np.array([[0.1], [0.2]]))
            ((json_text, binary),) = frames_of(several.flush())
            assert json.loads(json_text)["type"] == "frames" and binary is None
    assert sum("binary WebSocket frames" in r.getMessage() for r in caplog.records) == 1


def test_ws_audio_and_its_stop_after_a_barge_in():
    ws = WebSocketOutput()
    ws.bind("main", ["JawOpen"])
    first = ws.send_audio("main", np.zeros(100, dtype=np.int16), t=1.0, rate=8000)
    assert [type(p) for p in first] == [WsChannels, WsMessage]  # the channels message comes first
    assert decode_audio_message(first[1].text).t == 1.0
    ws.interrupt("main", 0.5)
    ws.interrupt("nobody", 0.5)  # not bound here: ignored
    # Frames before the interrupt time: no stop yet; at it: the stop, before the frame.
    ws.send("main", 0.4, 1, np.zeros(1))
    assert [type(p) for p in ws.flush()] == [WsFrame]
    ws.send("main", 0.5, 2, np.zeros(1))
    stop, frame = ws.flush()
    assert stop == WsMessage(encode_audio_stop(stream="main")) and isinstance(frame, WsFrame)
    # A later barge-in with new audio right away: the stop goes before the new audio.
    ws.interrupt("main", 3.0)
    payloads = ws.send_audio("main", np.zeros(100, dtype=np.int16), t=3.0, rate=8000)
    assert [json.loads(p.text)["type"] for p in payloads] == ["audio_stop", "audio"]
    assert ws.stats() == {"published": 2, "audio_messages": 2, "audio_stops": 2}
    with pytest.raises(ProtocolError):
        ws.send_audio("main", np.full(10, np.nan), t=0.0, rate=8000)


@pytest.mark.parametrize("bundled", [True, False])
def test_vmc_send_group_equals_the_per_stream_send(rng, bundled):
    outputs = [VmcOutput(port=9, bundled=bundled), VmcOutput(port=10, bundled=not bundled), VmcOutput(port=9)]
    outputs[0].bind("a", ARKIT_NAMES)
    outputs[0].bind("b", ARKIT_NAMES)
    outputs[1].bind("c", ARKIT_NAMES)
    outputs[2].bind("d", ("A", "I", "U", "E", "O"))
    assert outputs[0].streams == ["a", "b"] and (outputs[0].host, outputs[0].port) == ("127.0.0.1", 9)
    entries = [(outputs[0], 0, "a"), (outputs[0], 1, "b"), (outputs[1], 2, "c")]
    values = rng.random((3, len(ARKIT_NAMES)))
    pairs = VmcOutput.send_group(entries, np.zeros(3), 5, values)
    expected = {(id(o), s): o.send(s, 0.0, 5, values[k]) for o, k, s in entries}
    assert sorted((id(o), p.stream) for o, p in pairs) == sorted(expected)
    for output, payload in pairs:
        assert payload == expected[id(output), payload.stream]
    # to a loopback host, a frame is one bundle, as the VMC reference sender makes it
    assert outputs[0].max_datagram == LOOPBACK_MAX_DATAGRAM
    assert expected[id(outputs[0]), "a"].datagrams == encode_blend_frame(
        ARKIT_NAMES, values[0], bundled=bundled, max_datagram=LOOPBACK_MAX_DATAGRAM
    )
    assert len(expected[id(outputs[0]), "a"].datagrams) == (1 if bundled else len(ARKIT_NAMES) + 1)
    with pytest.raises(KeyError):  # an unbound stream: raises before returning anything
        VmcOutput.send_group([(outputs[2], 0, "zzz")], np.zeros(1), 0, values[:1])


def test_vmc_send_group_plans_once_and_again_after_a_bind(rng):
    output = VmcOutput(port=9)
    output.bind("a", ARKIT_NAMES)
    output.bind("b", ARKIT_NAMES)
    entries = [(output, 0, "a"), (output, 1, "b")]
    values = rng.random((2, len(ARKIT_NAMES)))
    first = VmcOutput.send_group(entries, np.zeros(2), 0, values)
    assert VmcOutput.send_group(entries, np.zeros(2), 0, values) == first  # the cached plan
    output.bind("b", tuple(reversed(ARKIT_NAMES)))  # other names for b: the plan is made again
    pairs = VmcOutput.send_group(entries, np.zeros(2), 0, values)
    assert pairs[0] == first[0]
    assert pairs[1][1] == output.send("b", 0.0, 0, values[1]) != first[1][1]
    # another list with the same streams gets its own (equal) plan
    assert VmcOutput.send_group(list(entries), np.zeros(2), 0, values) == pairs


def test_vrchat_and_livelink_payloads(rng):
    names = ("JawOpen", "LipFunnel")
    vrchat = VRChatOutput(port=9000, prefix="")
    vrchat.bind("main", names)
    assert vrchat.send("main", 0.0, 0, np.array([0.5, 0.25])) == Datagrams(
        "main", VRChatParameterEncoder(names, prefix="").encode([0.5, 0.25])
    )
    livelink = LiveLinkOutput(port=11111, fps=30)
    livelink.bind("face", ARKIT_NAMES)
    values = rng.random(52)
    (packet,) = livelink.send("face", 2.0, 0, values).datagrams
    frame = decode_livelink(packet)
    assert (frame.subject, frame.frame_number) == ("face", 60)
    np.testing.assert_array_equal(frame.arkit, values.astype(np.float32))
    # a stream's clock that starts below 0 (the lookahead) is shifted by whole seconds, so
    # each frame keeps its own number (clamping to 0 made every early frame "frame 0")
    early = LiveLinkOutput(port=11111, fps=60)
    early.bind("face", ARKIT_NAMES)
    numbers = [decode_livelink(early.send("face", -0.5 + k / 60, k, values).datagrams[0]).frame_number
               for k in range(120)]
    assert numbers[0] == 30 and np.all(np.diff(numbers) == 1)
    with pytest.raises(ConfigError, match="52 ARKit"):
        LiveLinkOutput().bind("face", ("JawOpen",))


def test_console_output_shows_bars_every_few_frames():
    events = [PhonemeEvent("M", 0.0, 0.1), PhonemeEvent("AE", 0.1, 0.3)]
    console = ConsoleOutput(events, every=2)
    console.bind("say", ["MouthClose", "Other", "JawOpen"])
    console.start = 10.0
    assert console.send("say", 10.0, 0, np.array([1.0, 0.0, 0.0])) is None
    line = console.send("say", 10.15, 1, np.array([0.0, 0.0, 0.5]))
    assert isinstance(line, TextLine)
    assert line.text.startswith("t=  0.15s  AE  JawOpen ##########           0.50  MouthClose ")
    assert console.stats() == {"frames": 2}


def test_vmc_to_another_host_splits_frames_to_fit_an_ethernet_datagram():
    lan = VmcOutput(host="192.168.1.20", port=39539)
    lan.bind("a", ARKIT_NAMES)
    datagrams = lan.send("a", 0.0, 0, np.full(len(ARKIT_NAMES), 0.5)).datagrams
    assert lan.max_datagram == DEFAULT_MAX_DATAGRAM and len(datagrams) == 2
    assert all(len(d) <= DEFAULT_MAX_DATAGRAM for d in datagrams)
