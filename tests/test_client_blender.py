"""The Blender add-on's bpy-free parts (clients/blender/dam_live_blender).

wire.py is checked against bytes made by dam_live's own encoders
(dam_live.wire.vmc, dam_live.wire.frames, dam_live.wire.osc) and the
protocols.md test vectors; transport.py against real dam_live senders on
loopback (dam_live.wire.vmc frames through dam_live.live.udp.UdpSender, dam_live.live.websocket.FrameServer).
The bpy part (addon.py) is not run here: there is no Blender on this machine.
"""

from __future__ import annotations

import asyncio
import importlib
import json
import socket
import struct
import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "clients" / "blender"))

import dam_live_blender  # noqa: E402
from dam_live_blender import transport, wire  # noqa: E402

from dam_live.retarget import ARKIT_NAMES, VRM0_NAMES, arkit_name  # noqa: E402
from dam_live.wire import osc, vmc  # noqa: E402
from dam_live.wire.frames import encode_binary_frame, encode_channels_message, encode_json_frame  # noqa: E402

WAIT = 5.0


def f32(values):
    return np.asarray(values, dtype=np.float32).astype(np.float64).tolist()


# -- the package ------------------------------------------------------------------


def test_package_imports_without_bpy_and_has_bl_info():
    info = dam_live_blender.bl_info
    assert info["name"] and info["category"] == "Animation"
    assert isinstance(info["blender"], tuple) and info["blender"] >= (2, 80, 0)
    assert "bpy" not in sys.modules
    forget_addon()
    with pytest.raises(ImportError):
        dam_live_blender.register()  # needs Blender


def forget_addon() -> None:
    """Drop an addon module imported with a stand-in bpy (from sys.modules and the package)."""
    sys.modules.pop("dam_live_blender.addon", None)
    if hasattr(dam_live_blender, "addon"):
        delattr(dam_live_blender, "addon")


@pytest.fixture
def bpy(monkeypatch):
    forget_addon()
    module = stand_in_bpy()
    monkeypatch.setitem(sys.modules, "bpy", module)
    yield module
    forget_addon()


class _Block:
    """A stand-in for a bpy ShapeKey."""

    def __init__(self, name: str) -> None:
        self.name, self.value, self.slider_min, self.slider_max = name, 0.0, 0.0, 1.0
        self.keyframes: list[int] = []

    def keyframe_insert(self, path: str, frame: int) -> None:
        assert path == "value"
        self.keyframes.append(frame)


class _KeyBlocks(dict):
    def keys(self):
        return list(super().keys())


def stand_in_bpy() -> types.ModuleType:
    """The few bpy names addon.py uses (a unit-test stand-in: there is no Blender here)."""
    bpy = types.ModuleType("bpy")

    class Base:
        def report(self, kinds, message):
            self.reported = (kinds, message)

    def prop(kind):
        return lambda **options: (kind, options)

    bpy.types = types.SimpleNamespace(PropertyGroup=Base, Operator=Base, Panel=Base, Object=object, Scene=type("Scene", (), {}))
    bpy.props = types.SimpleNamespace(**{name: prop(name) for name in (
        "EnumProperty", "StringProperty", "IntProperty", "PointerProperty", "FloatProperty", "BoolProperty")})  # fmt: skip
    bpy.registered = []
    bpy.utils = types.SimpleNamespace(register_class=bpy.registered.append, unregister_class=bpy.registered.remove)
    bpy.timers = []
    bpy.app = types.SimpleNamespace(timers=types.SimpleNamespace(
        register=lambda fn, first_interval=0.0: bpy.timers.append(fn),
        is_registered=lambda fn: fn in bpy.timers,
        unregister=bpy.timers.remove,
    ))  # fmt: skip
    return bpy


@pytest.mark.network
def test_addon_drives_shape_keys_from_vmc_with_a_stand_in_bpy(bpy):
    from dam_live.live.udp import UdpSender

    dam_live_blender.register()
    addon = importlib.import_module("dam_live_blender.addon")
    assert bpy.registered == list(addon.CLASSES)
    # Annotations are property objects, not strings: Blender needs them evaluated.
    assert addon.DamLiveSettings.__annotations__["vmc_port"] == ("IntProperty", {"name": "Port", "default": 39539, "min": 1, "max": 65535})

    blocks = _KeyBlocks({name: _Block(name) for name in ("Basis", "jawOpen", "mouthSmile_L", "MouthClose")})
    face = types.SimpleNamespace(name="Face", type="MESH", data=types.SimpleNamespace(shape_keys=types.SimpleNamespace(key_blocks=blocks)))
    settings = types.SimpleNamespace(source="VMC", vmc_host="127.0.0.1", vmc_port=0, target=face, strength=1.0,
                                     record=True, status="", url="", token="", stream="")  # fmt: skip
    bpy.context = types.SimpleNamespace(scene=types.SimpleNamespace(frame_current=12, dam_live=settings))
    assert addon.DAMLIVE_OT_start().execute(bpy.context) == {"FINISHED"}
    assert bpy.timers == [addon._tick] and settings.status == "listening"
    port = addon._state["receiver"].port
    encoder = vmc.VmcBlendEncoder(("JawOpen", "MouthSmileLeft", "MouthClose", "Unknown"))
    sender = UdpSender(host="127.0.0.1", port=port, name="vmc")
    try:
        deadline = time.monotonic() + WAIT
        while blocks["jawOpen"].value == 0.0 and time.monotonic() < deadline:
            sender.send_frame(encoder.encode([0.5, 1.0, 0.25, 1.0]))
            time.sleep(0.02)
            assert addon._tick() == addon.POLL_INTERVAL
    finally:
        sender.close()
    assert (blocks["jawOpen"].value, blocks["mouthSmile_L"].value, blocks["MouthClose"].value) == (0.5, 1.0, 0.25)
    assert blocks["Basis"].value == 0.0 and blocks["jawOpen"].keyframes[0] == 12
    settings.strength, settings.record = 2.0, False
    addon._apply(settings, {"JawOpen": 0.75})
    assert blocks["jawOpen"].value == 1.0  # clamped to the slider range
    assert addon.DAMLIVE_OT_stop().execute(bpy.context) == {"FINISHED"}
    assert bpy.timers == [] and addon._tick() is None
    dam_live_blender.unregister()
    assert bpy.registered == []


def test_addon_start_reports_a_port_in_use(bpy):
    addon = importlib.import_module("dam_live_blender.addon")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        settings = types.SimpleNamespace(source="VMC", vmc_host="127.0.0.1", vmc_port=taken.getsockname()[1], status="")
        bpy.context = types.SimpleNamespace(scene=types.SimpleNamespace(dam_live=settings))
        operator = addon.DAMLIVE_OT_start()
        assert operator.execute(bpy.context) == {"CANCELLED"}
    assert operator.reported[0] == {"ERROR"} and "cannot listen" in settings.status
    assert bpy.timers == []


def test_wire_uses_dam_live_addresses_and_names():
    assert wire.BLEND_VAL_ADDRESS == vmc.BLEND_VAL_ADDRESS
    assert wire.BLEND_APPLY_ADDRESS == vmc.BLEND_APPLY_ADDRESS
    assert wire.ARKIT_NAMES == ARKIT_NAMES
    assert wire.BUNDLE_TAG == osc.BUNDLE_TAG


# -- OSC / VMC --------------------------------------------------------------------


def test_protocols_md_test_vectors():
    val = bytes.fromhex("2f564d432f4578742f426c656e642f56616c00002c736600410000003f000000")
    apply = bytes.fromhex("2f564d432f4578742f426c656e642f4170706c79000000002c000000")
    assert wire.parse_osc_packet(val) == [("/VMC/Ext/Blend/Val", ("A", 0.5))]
    assert wire.parse_osc_packet(apply) == [("/VMC/Ext/Blend/Apply", ())]


@pytest.mark.parametrize("bundled", [True, False])
def test_vmc_frames_from_dam_live_are_reassembled(bundled, rng):
    values = rng.uniform(0, 1, len(ARKIT_NAMES))
    # 52 names do not fit one 1,472-byte bundle: dam_live splits the frame.
    datagrams = vmc.encode_blend_frame(ARKIT_NAMES, values, bundled=bundled)
    assert len(datagrams) > 1
    assembler = wire.VmcFrameAssembler()
    frames = [assembler.feed(d) for d in datagrams]
    assert frames[:-1] == [None] * (len(datagrams) - 1)
    assert frames[-1] == dict(zip(ARKIT_NAMES, f32(values)))
    assert assembler.stats["frames"] == 1 and assembler.stats["malformed"] == 0


def test_vrm_names_and_consecutive_frames():
    assembler = wire.VmcFrameAssembler()
    first = assembler.feed(vmc.encode_blend_frame(VRM0_NAMES, [1, 0, 0, 0, 0.25])[0])
    second = assembler.feed(vmc.encode_blend_frame(VRM0_NAMES, [0, 0.5, 0, 0, 0])[0])
    assert first == {"A": 1.0, "I": 0.0, "U": 0.0, "E": 0.0, "O": 0.25}
    assert second == {"A": 0.0, "I": 0.5, "U": 0.0, "E": 0.0, "O": 0.0}


def test_osc_argument_types_and_nested_bundles():
    message = osc.encode_message("/x", ("text", 7, 2.5, b"\x01\x02\x03", True, None, 2**40))
    inner = osc.encode_bundle([message])
    outer = osc.encode_bundle([inner, osc.encode_message("/y", ())])
    assert wire.parse_osc_packet(outer) == [
        ("/x", ("text", 7, 2.5, b"\x01\x02\x03", True, None, 2**40)),
        ("/y", ()),
    ]


@pytest.mark.parametrize(
    "data, why",
    [
        (b"", "multiple of 4"),
        (b"/abc", "NUL"),
        (b"/a\x00\x00,ff\x00\x00\x00\x00\x00", "inside an argument"),
        (b"/a\x00\x00,q\x00\x00", "type tag"),
        (b"abc\x00", "start with '/'"),
        (b"#bundle\x00" + b"\x00" * 8 + struct.pack(">i", 100), "does not fit"),
        (b"#bundl", "bundle header"),
        (b"/a\x00\x00,b\x00\x00\x7f\xff\xff\xff", "blob size"),
    ],
)
def test_malformed_osc_raises_parse_error(data, why):
    with pytest.raises(wire.ParseError, match=why):
        wire.parse_osc_packet(data)


def test_deep_bundles_are_refused():
    packet = osc.encode_message("/a", ())
    for _ in range(wire.MAX_BUNDLE_DEPTH + 1):
        packet = b"#bundle\x00" + struct.pack(">Q", 1) + struct.pack(">i", len(packet)) + packet
    with pytest.raises(wire.ParseError, match="nested"):
        wire.parse_osc_packet(packet)


def test_assembler_counts_bad_input_and_bounds_memory():
    assembler = wire.VmcFrameAssembler(max_names=3)
    assert assembler.feed(b"garbage!") is None
    assert assembler.feed(osc.encode_message(vmc.BLEND_VAL_ADDRESS, ("A", float("nan")), types="sf")) is None
    assert assembler.feed(osc.encode_message(vmc.BLEND_VAL_ADDRESS, (1.0,))) is None
    assert assembler.feed(osc.encode_message("/VMC/Ext/Root/Pos", ("root", 0.0))) is None
    for k in range(10):
        assembler.feed(vmc.encode_blend_value(f"n{k}", 0.5))
    frame = assembler.feed(vmc.APPLY_MESSAGE)
    assert frame == {"n0": 0.5, "n1": 0.5, "n2": 0.5}
    assert assembler.stats == {"datagrams": 15, "frames": 1, "malformed": 1, "bad_values": 9, "ignored": 1}


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_parse_error(data):
    try:
        wire.parse_osc_packet(data)
    except wire.ParseError:
        pass
    decoder = wire.FrameDecoder(max_message=1000)
    try:
        decoder.feed(data)
    except wire.ParseError:
        pass
    reader = wire.FrameMessageReader()
    reader.feed_binary(data)
    reader.feed_text(data)


# -- dam_live frame messages ---------------------------------------------------------


def test_json_frames_from_dam_live():
    reader = wire.FrameMessageReader()
    text = encode_json_frame(["JawOpen", "MouthClose"], [0.42, 0.1], stream="main", t=1.5, seq=3)
    assert reader.feed_text(text) == {"JawOpen": 0.42, "MouthClose": 0.1}
    assert reader.feed_text(text.encode("utf-8")) == {"JawOpen": 0.42, "MouthClose": 0.1}
    frames = json.dumps({"type": "frames", "seq": 1, "frames": [
        json.loads(encode_json_frame(["JawOpen"], [0.2], stream="a", t=1, seq=1)),
        json.loads(encode_json_frame(["JawOpen"], [0.7], stream="b", t=1, seq=1)),
    ]})  # fmt: skip
    assert reader.feed_text(frames) == {"JawOpen": 0.2}
    assert wire.FrameMessageReader(stream="b").feed_text(frames) == {"JawOpen": 0.7}
    assert wire.FrameMessageReader(stream="b").feed_text(text) is None
    assert reader.feed_text('{"type":"welcome","client":1,"format":"json"}') is None
    assert reader.stats == {"frames": 3, "malformed": 0, "other": 1}


def test_binary_frames_need_the_channels_message_first():
    names = ["JawOpen", "MouthFunnel", "TongueOut"]
    reader = wire.FrameMessageReader()
    frame = encode_binary_frame([0.5, 0.25, 1.0], t=2.0, seq=9)
    assert reader.feed_binary(frame) is None
    assert reader.stats["malformed"] == 1
    reader.feed_text(encode_channels_message(names, stream="main"))
    assert reader.feed_binary(frame) == {"JawOpen": 0.5, "MouthFunnel": 0.25, "TongueOut": 1.0}
    assert wire.decode_binary_frame(frame)[:2] == (9, 2.0)
    with pytest.raises(wire.ParseError):
        wire.decode_binary_frame(frame[:-1])
    with pytest.raises(wire.ParseError):
        wire.decode_binary_frame(b"XXXX" + frame[4:])


def test_malformed_frame_messages_are_counted():
    reader = wire.FrameMessageReader()
    for text in ("nope", "[]", '{"type":"frame","weights":[1]}', '{"type":"frames","frames":3}',
                 '{"type":"channels","channels":"JawOpen"}'):  # fmt: skip
        assert reader.feed_text(text) is None
    assert reader.stats["malformed"] == 5
    weights = reader.feed_text('{"type":"frame","weights":{"JawOpen":0.3,"Bad":"x","Flag":true}}')
    assert weights == {"JawOpen": 0.3}


# -- names -----------------------------------------------------------------------------


SPELLINGS = [
    "jawOpen", "JawOpen", "mouthSmile_L", "MouthSmile.R", "mouth_smile_left", "blendShape1.jawOpen",
    "eyeBlink_R", "A", "aa", "nonsense", " tongueOut ", "MOUTHCLOSE", "mouth-funnel", "Basis", "",
]  # fmt: skip


def test_normalize_matches_dam_live():
    for name in SPELLINGS + list(ARKIT_NAMES):
        assert wire.normalize_arkit_name(name) == arkit_name(name), name


def test_match_shape_keys():
    keys = ["Basis", "jawOpen", "mouthSmile_L", "mouthSmile_R", "A", "Custom"]
    incoming = ["JawOpen", "MouthSmileLeft", "MouthSmileRight", "A", "MouthClose", "Custom"]
    assert wire.match_shape_keys(keys, incoming) == {
        "JawOpen": "jawOpen",
        "MouthSmileLeft": "mouthSmile_L",
        "MouthSmileRight": "mouthSmile_R",
        "A": "A",
        "Custom": "Custom",
    }
    assert wire.match_shape_keys(["Basis"], ["Basis"]) == {}


# -- WebSocket codec ---------------------------------------------------------------------


def server_frame(payload: bytes, opcode: int, *, fin: bool = True) -> bytes:
    head = bytes([(0x80 if fin else 0) | opcode])
    if len(payload) < 126:
        return head + bytes([len(payload)]) + payload
    if len(payload) < 65536:
        return head + bytes([126]) + struct.pack(">H", len(payload)) + payload
    return head + bytes([127]) + struct.pack(">Q", len(payload)) + payload


def test_handshake_accept_key_from_rfc6455():
    # RFC 6455 section 1.3's example key and accept value.
    request, key = wire.handshake_request("example.com", 80, "/chat", key="dGhlIHNhbXBsZSBub25jZQ==")
    assert b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n" in request
    assert request.startswith(b"GET /chat HTTP/1.1\r\n") and request.endswith(b"\r\n\r\n")
    ok = b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nSec-WebSocket-Accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo="
    wire.check_handshake_response(ok, key)
    with pytest.raises(wire.ParseError, match="Accept"):
        wire.check_handshake_response(ok.replace(b"s3pP", b"XXXX"), key)
    with pytest.raises(wire.ParseError, match="refused"):
        wire.check_handshake_response(b"HTTP/1.1 401 Unauthorized\r\n", key)


def test_client_frames_are_masked():
    encoded = wire.encode_frame(b"hello", wire.OP_TEXT, mask=b"\x01\x02\x03\x04")
    assert encoded[:2] == b"\x81\x85" and encoded[2:6] == b"\x01\x02\x03\x04"
    assert bytes(b ^ b"\x01\x02\x03\x04"[i % 4] for i, b in enumerate(encoded[6:])) == b"hello"
    long = wire.encode_frame(b"x" * 70000, wire.OP_BINARY)
    assert long[1] == 0x80 | 127 and struct.unpack(">Q", long[2:10])[0] == 70000


def test_frame_decoder_handles_split_input_fragments_and_control_frames():
    text = encode_json_frame(["JawOpen"], [0.5], stream="main", t=1.0, seq=1).encode()
    stream = (
        server_frame(text, wire.OP_TEXT)
        + server_frame(b"ping!", wire.OP_PING)
        + server_frame(b"ab", wire.OP_TEXT, fin=False)
        + server_frame(b"x" * 300, 0x0, fin=False)
        + server_frame(b"cd", 0x0)
        + server_frame(b"\x01" * 70000, wire.OP_BINARY)
    )
    decoder = wire.FrameDecoder()
    out = []
    for at in range(0, len(stream), 7):  # arbitrary TCP segmentation
        out.extend(decoder.feed(stream[at : at + 7]))
    assert out == [
        (wire.OP_TEXT, text),
        (wire.OP_PING, b"ping!"),
        (wire.OP_TEXT, b"ab" + b"x" * 300 + b"cd"),
        (wire.OP_BINARY, b"\x01" * 70000),
    ]


def test_frame_decoder_limits():
    with pytest.raises(wire.ParseError, match="over"):
        wire.FrameDecoder(max_message=100).feed(server_frame(b"x" * 200, wire.OP_TEXT))
    with pytest.raises(wire.ParseError, match="over"):
        decoder = wire.FrameDecoder(max_message=100)
        decoder.feed(server_frame(b"x" * 60, wire.OP_TEXT, fin=False) + server_frame(b"x" * 60, 0x0))
    with pytest.raises(wire.ParseError, match="reserved"):
        wire.FrameDecoder().feed(b"\xc1\x00")
    with pytest.raises(wire.ParseError, match="control"):
        wire.FrameDecoder().feed(server_frame(b"x" * 126, wire.OP_PING))


# -- transports against real dam_live senders on loopback ------------------------------------


@pytest.mark.network
def test_vmc_receiver_gets_frames_from_dam_live_vmc_sender():
    from dam_live.live.udp import UdpSender

    receiver = transport.VmcReceiver(host="127.0.0.1", port=0)
    receiver.open()
    encoder = vmc.VmcBlendEncoder(ARKIT_NAMES)
    sender = UdpSender(host="127.0.0.1", port=receiver.port, name="vmc")
    try:
        values = np.linspace(0, 1, len(ARKIT_NAMES))
        frame = None
        deadline = time.monotonic() + WAIT
        while frame is None and time.monotonic() < deadline:
            sender.send_frame(encoder.encode(values))
            time.sleep(0.02)
            frame = receiver.poll()
        assert frame == dict(zip(ARKIT_NAMES, f32(values)))
        assert receiver.stats["malformed"] == 0
    finally:
        sender.close()
        receiver.close()


class FrameServerThread:
    def __init__(self, **kwargs) -> None:
        from dam_live.live.websocket import FrameServer

        self.loop = asyncio.new_event_loop()
        self.server = FrameServer(port=0, **kwargs)
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.call(self.server.start())

    def call(self, coroutine):
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(WAIT)

    def run(self, fn, *args, **kwargs):
        async def inner():
            return fn(*args, **kwargs)

        return self.call(inner())

    def close(self) -> None:
        self.call(self.server.stop())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(WAIT)
        self.loop.close()


def poll_until(receiver, predicate, publish=None):
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        if publish is not None:
            publish()
        frame = receiver.poll()
        if frame is not None and predicate(frame):
            return frame
        time.sleep(0.02)
    raise AssertionError(f"no matching frame within {WAIT} s; stats {receiver.stats}, {receiver.close_reason}")


@pytest.mark.network
@pytest.mark.parametrize("fmt", ["json", "binary"])
def test_websocket_receiver_against_frame_server(fmt):
    server = FrameServerThread(token="t0ken")
    names = ["JawOpen", "MouthClose"]
    server.run(server.server.set_channels_message, encode_channels_message(names, stream="main"))
    receiver = transport.WebSocketReceiver(server.server.url, token="t0ken", format=fmt)
    try:
        receiver.open()

        def publish():
            server.run(
                server.server.publish,
                json_text=encode_json_frame(names, [0.75, 0.0], stream="main", t=1.0, seq=1),
                binary=encode_binary_frame([0.75, 0.0], t=1.0, seq=1),
            )

        frame = poll_until(receiver, lambda f: True, publish)
        assert frame == {"JawOpen": 0.75, "MouthClose": 0.0}
        assert any(m.get("type") == "welcome" and m.get("format") == fmt for m in receiver.messages)
        # The server's protocol-level ping is answered (websockets would close otherwise).
        (client,) = server.server._clients.values()
        pong = server.call(client.ws.ping(b"are you there"))
        deadline = time.monotonic() + WAIT
        while not pong.done() and time.monotonic() < deadline:
            receiver.poll()
            time.sleep(0.02)
        assert pong.done() and receiver.connected
    finally:
        receiver.close()
        server.close()


@pytest.mark.network
def test_websocket_receiver_reports_a_refused_token_and_a_closed_port():
    server = FrameServerThread(token="right", hello_timeout=1.0)
    receiver = transport.WebSocketReceiver(server.server.url, token="wrong")
    try:
        receiver.open()
        deadline = time.monotonic() + WAIT
        while receiver.connected and time.monotonic() < deadline:
            receiver.poll()
            time.sleep(0.02)
        assert not receiver.connected
        assert "1008" in receiver.close_reason
        assert any(m.get("code") == "unauthorized" for m in receiver.messages)
    finally:
        receiver.close()
        server.close()
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(transport.TransportError, match="cannot connect"):
        transport.WebSocketReceiver(f"ws://127.0.0.1:{port}/", connect_timeout=1.0).open()
    with pytest.raises(transport.TransportError, match="URL"):
        transport.WebSocketReceiver("http://127.0.0.1/")
