"""clients/PROTOCOL.md: every ```json example is read verbatim and checked against the code."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from dam_live.live.config import config_from_dict
from dam_live.live.outputs import CollectingOutput, WebSocketOutput
from dam_live.live.runner import LiveRunner, StreamSpec
from dam_live.live.server import LiveServer
from dam_live.model import load_default_model
from dam_live.wire.frames import (
    decode_audio_message,
    decode_channels_message,
    decode_json_frame,
    encode_audio_message,
    encode_audio_stop,
    encode_json_frame,
)
from dam_live.wire.messages import ERROR_CODES, MESSAGE_TYPES, parse_message

DOC = Path(__file__).resolve().parents[1] / "clients" / "PROTOCOL.md"
OUTBOUND = {"frame", "frames", "channels", "welcome", "ack", "error", "audio", "audio_stop"}


def json_blocks() -> list[dict]:
    text = DOC.read_text(encoding="utf-8")
    blocks = re.findall(r"^```json\n(.*?)^```", text, flags=re.S | re.M)
    return [json.loads(block) for block in blocks]


def kind(block: dict) -> str:
    if "streams" in block and "type" not in block:
        return "config"
    if block.get("type") in OUTBOUND:
        return "outbound"
    return "inbound"


BLOCKS = json_blocks()
INBOUND = [b for b in BLOCKS if kind(b) == "inbound"]
REPLIES = [b for b in BLOCKS if kind(b) == "outbound"]


def test_the_document_has_examples_of_everything():
    assert len(BLOCKS) >= 25
    inbound_types = {b.get("type", "phoneme") for b in INBOUND}
    assert inbound_types == set(MESSAGE_TYPES)
    assert {b["type"] for b in REPLIES} == OUTBOUND
    assert {b["of"] for b in REPLIES if b["type"] == "ack"} == set(MESSAGE_TYPES) - {"phoneme"}
    assert sum(kind(b) == "config" for b in BLOCKS) == 1
    text = DOC.read_text(encoding="utf-8")
    for code in ERROR_CODES:
        assert f"`{code}`" in text, f"error code {code} is not documented"


@pytest.mark.parametrize("block", INBOUND, ids=lambda b: b.get("type", "phoneme"))
def test_inbound_examples_parse(block):
    message = parse_message(json.dumps(block, ensure_ascii=False))
    assert message.type == ("phonemes" if block.get("type", "phoneme") == "phoneme" else block["type"])


def test_inbound_examples_in_order_are_a_valid_session():
    """Sent in the order of the document, no example is rejected."""
    runner = LiveRunner([StreamSpec("main", load_default_model(), outputs=[CollectingOutput()])], t0=0.0)
    for block in INBOUND:
        for reply in runner.handle_text(json.dumps(block, ensure_ascii=False), now=0.5):
            assert json.loads(reply)["type"] == "ack", (block, reply)


def test_replies_have_the_documented_shape():
    """The runner's reply to each documented message has the keys its documented example has."""
    documented = {b["of"]: b for b in REPLIES if b["type"] == "ack"}
    runner = LiveRunner([StreamSpec("main", load_default_model(), outputs=[CollectingOutput()])], t0=0.0)
    replies = {}
    for block in INBOUND:
        for reply in runner.handle_text(json.dumps(block, ensure_ascii=False), now=0.5):
            body = json.loads(reply)
            replies.setdefault(body["of"], body)
    for of, example in documented.items():
        assert set(replies[of]) == set(example), of
        assert {k: type(v) for k, v in replies[of].items()} == {k: type(v) for k, v in example.items()}, of
    errors = [b for b in REPLIES if b["type"] == "error"]
    for example in errors:
        assert example["code"] in ERROR_CODES
        assert set(example) <= {"type", "code", "message", "id"}
    actual = json.loads(runner.handle_text('{"phoneme":"QQ","start":9}', now=1.0)[0])
    assert set(actual) == {"type", "code", "message"}


def test_frame_examples_match_the_frame_codec():
    frames = [b for b in REPLIES if b["type"] == "frame"]
    for example in frames:
        text = json.dumps(example)
        decoded = decode_json_frame(text)
        again = encode_json_frame(list(decoded.weights), list(decoded.weights.values()),
                                  stream=decoded.stream, t=decoded.t, seq=decoded.seq)
        assert json.loads(again) == example
    (channels,) = [b for b in REPLIES if b["type"] == "channels"]
    assert decode_channels_message(json.dumps(channels))[0] == "main"
    (multi,) = [b for b in REPLIES if b["type"] == "frames"]
    for frame in multi["frames"]:
        decode_json_frame(json.dumps(frame))


class Server:
    """Stands in for the FrameServer: records what the driver hands it from the WebSocket output."""

    def __init__(self):
        self.published: list = []
        self.messages: list = []

    def formats_in_use(self):
        return {"json"}

    def publish(self, *, json_text=None, binary=None):
        self.published.append(json_text)

    def set_channels_message(self, text):
        pass

    def broadcast_message(self, text):
        self.messages.append(text)
        return 1

    def stats(self):
        return {}


def test_audio_examples_match_the_audio_codec():
    audio = [b for b in REPLIES if b["type"] == "audio"]
    assert {b["encoding"] for b in audio} == {"pcm_s16le", "f32le"}
    for example in audio:
        chunk = decode_audio_message(json.dumps(example))
        assert chunk.samples.shape[1] == example["channels"] and chunk.samples.shape[0] > 0
        again = encode_audio_message(chunk.samples, stream=chunk.stream, t=chunk.t, rate=chunk.rate,
                                     encoding=chunk.encoding)
        assert json.loads(again) == example
    (stop,) = [b for b in REPLIES if b["type"] == "audio_stop"]
    assert json.loads(encode_audio_stop(stream=stop["stream"])) == stop


def test_the_runner_sends_the_documented_audio_messages():
    (stop,) = [b for b in REPLIES if b["type"] == "audio_stop"]
    server = Server()
    runner = LiveRunner([StreamSpec("main", load_default_model(), outputs=[WebSocketOutput()])], t0=0.0)
    live = LiveServer(runner, ws=server)
    runner.handle_text('{"type":"utterance","start":1.0}', now=0.5)
    live.send_audio("main", np.zeros(4410, dtype=np.int16), t=1.0, rate=22050)
    (audio,) = [json.loads(m) for m in server.messages]
    example = next(b for b in REPLIES if b["type"] == "audio")
    assert set(audio) == set(example) and audio["t"] == 1.0
    runner.handle_text('{"type":"interrupt","stream":"main"}', now=1.2)
    live.tick(1.25)
    assert json.loads(server.messages[-1]) == stop


def test_the_runner_produces_the_documented_frames_message():
    model = load_default_model()
    (multi,) = [b for b in REPLIES if b["type"] == "frames"]
    server = Server()
    ws = WebSocketOutput()
    runner = LiveRunner([StreamSpec(f["stream"], model, outputs=[ws]) for f in multi["frames"]], t0=0.0)
    LiveServer(runner, ws=server).tick(1.0)
    produced = json.loads(server.published[-1])
    assert set(produced) == set(multi)
    assert [f["stream"] for f in produced["frames"]] == [f["stream"] for f in multi["frames"]]
    assert set(produced["frames"][0]) == set(multi["frames"][0])
    assert np.isclose(produced["frames"][0]["t"], 1.0 - runner.lookahead)


def test_config_example_is_valid():
    (block,) = [b for b in BLOCKS if kind(b) == "config"]
    config = config_from_dict(block)
    assert [s.name for s in config.streams] == ["alice", "bob"]
    assert [o.type for o in config.streams[1].outputs] == ["vmc", "vrchat", "livelink", "ws"]
    assert config.streams[1].outputs[0].options["bundled"] is False
