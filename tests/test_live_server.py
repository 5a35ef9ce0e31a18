"""The asyncio driver (LiveServer) and build_server: payloads delivered to stand-in and
real transports, and the whole server against real peers on loopback."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import io
import json
import time

import numpy as np
import pytest
from pythonosc.udp_client import SimpleUDPClient
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from dam_live.errors import ConfigError, ModelError
from dam_live.live.clock import ManualClock
from dam_live.live.config import config_from_dict, load_config
from dam_live.live.inputs import OscInSource, StdinSource
from dam_live.live.outputs import (
    CollectingOutput,
    ConsoleOutput,
    LiveLinkOutput,
    VmcOutput,
    VRChatOutput,
    WebSocketOutput,
)
from dam_live.live.runner import SETTLE_SECONDS, LiveRunner, StreamSpec
from dam_live.live.server import LiveServer, build_server, build_stream_specs, make_frame_server
from dam_live.live.websocket import FrameServer
from dam_live.retarget import ARKIT_NAMES
from dam_live.train.handset import handset_model
from dam_live.wire.frames import decode_audio_message, decode_binary_frame
from dam_live.wire.livelink import decode_livelink
from dam_live.wire.osc import decode_packet
from dam_live.wire.vmc import LOOPBACK_MAX_DATAGRAM, encode_blend_frame
from peers import UdpReceiver, VmcReceiver
from live_doubles import FPS, RecordingServer, batch, forbid_sockets, wait_until, write_two_stream_config



@pytest.fixture(scope="module")
def model():
    """The hand-set model (rest pose zero, full ARKit range), as in test_live_runner.py."""
    return handset_model()


def run_ticks(server: LiveServer, first: int, last: int, t0: float = 0.0) -> None:
    """Tick the server (step, emit, deliver) at the due times of ticks first..last-1."""
    for k in range(first, last):
        result = server.tick(t0 + k / FPS)
        assert result is not None and result.tick.index == k


def jaw(output: CollectingOutput, stream: str | None = None) -> np.ndarray:
    return np.array([w["JawOpen"] for w in output.weights(stream)])


@pytest.fixture
def no_sockets(monkeypatch):
    forbid_sockets(monkeypatch, "the driver")


# -- delivery to stand-in transports (no sockets) ---------------------------------------------------
def test_ws_binary_frame_for_one_stream(model, no_sockets):
    server = RecordingServer(formats=("json", "binary"))
    runner = LiveRunner([StreamSpec("main", model, outputs=[WebSocketOutput()])], t0=0.0)
    run_ticks(LiveServer(runner, ws=server), 0, 3)
    text, binary = server.published[-1]
    frame = decode_binary_frame(binary)
    assert frame.seq == 2 and frame.t == pytest.approx(2 / FPS - 0.1)
    assert json.loads(text)["weights"]["JawOpen"] == pytest.approx(frame.values[ARKIT_NAMES.index("JawOpen")], abs=1e-4)


def test_audio_stop_follows_an_interrupt_when_the_frames_reach_it(model, no_sockets):
    server = RecordingServer()
    ws = WebSocketOutput()
    runner = LiveRunner([StreamSpec("main", model, outputs=[ws])], t0=0.0, lookahead=0.1)
    live = LiveServer(runner, ws=server)
    runner.handle_text('{"type":"utterance","start":0.2}', now=0.0)
    runner.handle_text(batch(), now=0.0)
    assert live.send_audio("main", np.zeros(30_000, dtype=np.int16), t=0.2, rate=22050) == 1
    chunk = decode_audio_message(server.messages[-1])
    assert chunk.t == 0.2 and chunk.samples.shape == (30_000, 1)
    run_ticks(live, 0, 30)
    # An interrupt at utterance time 0.3 (frame time 0.5): audio_stop once the frames get there.
    runner.handle_text('{"type":"interrupt","t":0.3}', now=0.5)
    stops = []
    for k in range(30, 50):
        live.tick(k / FPS)
        if server.messages[-1] == '{"type":"audio_stop","stream":"main"}' and not stops:
            stops.append(json.loads(server.published[-1][0])["t"])
    assert stops and stops[0] == pytest.approx(0.5, abs=1 / FPS + 1e-9) and stops[0] >= 0.5 - 1e-9
    assert server.messages.count('{"type":"audio_stop","stream":"main"}') == 1
    assert ws.stats()["audio_stops"] == 1 and ws.stats()["audio_messages"] == 1


def test_a_new_utterance_stops_earlier_audio_before_its_own(model, no_sockets):
    server = RecordingServer()
    ws = WebSocketOutput()
    runner = LiveRunner([StreamSpec("main", model, outputs=[ws])], t0=0.0)
    live = LiveServer(runner, ws=server)
    runner.handle_text('{"type":"utterance","start":1.0}', now=0.0)
    runner.handle_text(batch(), now=0.0)
    live.send_audio("main", np.zeros(100, dtype=np.int16), t=1.0, rate=8000)
    # Barge-in: a new utterance over the pending one, with its own audio right away.
    runner.handle_text('{"type":"utterance","start":0.5}', now=0.2)
    live.send_audio("main", np.zeros(100, dtype=np.int16), t=0.5, rate=8000)
    kinds = [json.loads(m)["type"] for m in server.messages]
    assert kinds == ["channels", "audio", "audio_stop", "audio"]
    run_ticks(live, 0, 60)
    assert [json.loads(m)["type"] for m in server.messages].count("audio_stop") == 1

def test_without_a_websocket_server_audio_is_not_sent(model, no_sockets):
    runner = LiveRunner([StreamSpec("main", model, outputs=[WebSocketOutput()])], t0=0.0)
    assert LiveServer(runner).send_audio("main", np.zeros(100, dtype=np.int16), t=0.0, rate=8000) == 0


def test_a_failing_delivery_is_counted_and_logged_once_and_the_others_still_get_the_frame(model, no_sockets, caplog):
    class BrokenConsole(io.StringIO):
        def write(self, text):
            raise OSError("stdout is gone")

    server = RecordingServer()
    runner = LiveRunner([StreamSpec("main", model, outputs=[ConsoleOutput([], every=1), WebSocketOutput()])], t0=0.0)
    live = LiveServer(runner, ws=server, text_out=BrokenConsole())
    with caplog.at_level("ERROR"):
        run_ticks(live, 0, 5)
    assert len(server.published) == 5  # delivered after the console's line failed
    assert runner.stats()["counters"]["output_errors"] == 5
    assert sum("print output failed" in r.getMessage() for r in caplog.records) == 1


def test_console_lines_go_to_the_text_stream(model, no_sockets):
    text = io.StringIO()
    runner = LiveRunner([StreamSpec("main", model, outputs=[ConsoleOutput([], every=2)])], t0=0.0)
    run_ticks(LiveServer(runner, text_out=text), 0, 6)
    lines = text.getvalue().splitlines()
    assert len(lines) == 3 and all("JawOpen" in line for line in lines)


def test_the_transport_counters_appear_in_the_runner_stats(model, no_sockets):
    server = RecordingServer()
    runner = LiveRunner([StreamSpec("main", model, outputs=[WebSocketOutput()])], t0=0.0)
    server.stats = lambda: {"sent": 3, "clients": 1}
    live = LiveServer(runner, ws=server)
    run_ticks(live, 0, 2)
    (ws_stats,) = runner.stats()["outputs"]
    assert ws_stats == {"kind": "ws", "sent": 3, "clients": 1, "published": 2, "audio_messages": 0, "audio_stops": 0}
    assert live.transport_stats(CollectingOutput()) == {}


# -- building a server from a config -----------------------------------------------------------------
def test_config_file_streams_become_specs(tmp_path):
    config = load_config(write_two_stream_config(tmp_path))
    ws = WebSocketOutput()
    specs = build_stream_specs(config, ws_output=ws)
    assert specs[0].model is specs[1].model  # both "default": one bank
    assert [type(o) for o in specs[0].outputs] == [VmcOutput, WebSocketOutput]
    assert specs[0].outputs[0].bundled is False and specs[0].outputs[1] is ws
    assert [type(o) for o in specs[1].outputs] == [VRChatOutput, LiveLinkOutput]
    assert specs[1].outputs[0].prefix == "" and specs[1].outputs[1].subject == "bee"
    assert specs[1].offset == -0.02


def test_missing_model_file_is_a_model_error(tmp_path):
    config = config_from_dict({"streams": [{"model": "nope.json"}]}, base=tmp_path)
    with pytest.raises(ModelError):
        build_stream_specs(config)


def test_build_server_assembles_everything_and_opens_nothing(no_sockets):
    config = config_from_dict({
        "fps": 30, "lookahead": 0.2, "ws": "127.0.0.1:0", "token": "t", "osc_in": "127.0.0.1:0",
        "limits": {"max_clients": 3, "events_per_second": 50, "max_message_bytes": 2048, "max_events": 9,
                   "messages_per_second": 7},
        "streams": [{"name": "a", "outputs": ["ws", {"type": "vmc", "address": "127.0.0.1:39540"}]},
                    {"name": "b", "outputs": ["ws"]}],
    })  # fmt: skip
    extra = CollectingOutput()
    server = build_server(config, clock=ManualClock(5.0), stdin=True, outputs={"b": [extra]})
    runner = server.runner
    assert (runner.t0, runner.fps, runner.lookahead) == (5.0, 30.0, 0.2)
    assert (runner.events_per_second, runner.max_message_bytes, runner.max_events) == (50.0, 2048, 9)
    (ws_output,) = server.ws_outputs
    a, b = runner.specs
    assert a.outputs[0] is ws_output and b.outputs[0] is ws_output and b.outputs[-1] is extra
    ws = server.ws
    assert isinstance(ws, FrameServer) and ws.port == 0  # not started: nothing bound
    assert (ws.token, ws.max_clients, ws.inbound_rate, ws.max_message_size) == ("t", 3, 7.0, 2048)
    assert [type(s) for s in server.sources] == [StdinSource, OscInSource]
    assert server.clock.now() == 5.0


def test_build_server_refuses_what_it_cannot_assemble():
    with pytest.raises(ConfigError, match="no WebSocket server"):
        build_server(config_from_dict({"streams": [{"outputs": ["ws"]}]}), clock=ManualClock())
    with pytest.raises(ConfigError, match="unknown stream"):
        build_server(config_from_dict({"streams": [{"name": "a"}]}), clock=ManualClock(), outputs={"b": []})


# -- real peers on loopback ----------------------------------------------------------------------------
async def next_frame(client, timeout: float = 3.0) -> dict:
    while True:
        message = json.loads(await asyncio.wait_for(client.recv(), timeout))
        if message["type"] == "frame":
            return message


async def recv_type(client, kind: str, timeout: float = 3.0) -> dict:
    while True:
        message = json.loads(await asyncio.wait_for(client.recv(), timeout))
        if message["type"] == kind:
            return message


@pytest.mark.network
def test_manual_clock_server_drives_ws_vmc_vrchat_livelink_peers(model):
    vmc = VmcReceiver()
    vrchat = UdpReceiver()
    livelink = UdpReceiver()

    async def scenario() -> list[dict]:
        clock = ManualClock(50.0)
        outputs = [WebSocketOutput(), VmcOutput(port=vmc.port), VRChatOutput(port=vrchat.port), LiveLinkOutput(port=livelink.port)]
        runner = LiveRunner([StreamSpec("main", model, outputs=outputs)], t0=clock.now())
        ws = make_frame_server("127.0.0.1", 0, clock=clock)
        server = LiveServer(runner, clock=clock, ws=ws)
        await server.start()
        task = asyncio.create_task(server.run())
        frames = []
        try:
            async with connect(ws.url) as client:
                assert (await recv_type(client, "welcome"))["format"] == "json"
                channels = await recv_type(client, "channels")
                assert tuple(channels["channels"]) == ARKIT_NAMES
                await client.send('{"type":"utterance","start":"now","id":"u"}')
                ack = await recv_type(client, "ack")
                assert ack["of"] == "utterance" and ack["start"] == 0.0
                await client.send(batch(id=2))
                assert (await recv_type(client, "ack"))["accepted"] == 3
                for k in range(1, 46):  # tick 0 went out before the client connected
                    clock.set(50.0 + k / FPS)
                    frames.append(await next_frame(client))
                await wait_until(lambda: vmc.applies >= 45 and len(vrchat.datagrams) >= 45 * 5 and len(livelink.datagrams) >= 45)
        finally:
            server.stop()
            await task
            await server.close()
        return frames

    try:
        frames = asyncio.run(scenario())
    finally:
        vmc.close(), vrchat.close(), livelink.close()
    assert [f["seq"] for f in frames] == list(range(1, 46))
    assert frames[1]["t"] - frames[0]["t"] == pytest.approx(1 / FPS, abs=1e-6)
    jaws = [f["weights"]["JawOpen"] for f in frames]
    assert jaws[0] == 0.0 and max(jaws) > 0.3
    # VMC (decoded by python-osc): every ARKit name, JawOpen moving, one Apply per frame.
    assert set(vmc.values) == set(ARKIT_NAMES)
    assert max(vmc.values["JawOpen"]) == pytest.approx(max(jaws), abs=1e-3)
    # VRChat: FT/v2 float parameters.
    addresses = {m.address for d in vrchat.datagrams for m in decode_packet(d)}
    assert "/avatar/parameters/FT/v2/JawOpen" in addresses
    # Live Link: 61 values, ARKit order, subject = stream name.
    packets = [decode_livelink(d) for d in livelink.datagrams]
    assert packets[0].subject == "main" and len(packets[0].values) == 61
    assert max(p.arkit[ARKIT_NAMES.index("JawOpen")] for p in packets) == pytest.approx(max(jaws), abs=1e-3)


@pytest.mark.network
def test_every_kind_of_bad_input_is_answered_and_frames_keep_coming(model):
    async def scenario() -> dict:
        clock = ManualClock(0.0)
        runner = LiveRunner(
            [StreamSpec("main", model, outputs=[WebSocketOutput()])], t0=clock.now(),
            events_per_second=50, event_burst=20, max_message_bytes=4096, max_events=20,
        )
        ws = make_frame_server(
            "127.0.0.1", 0, token="s3cret", clock=clock,
            limits={"max_clients": 2, "max_message_bytes": 4096, "messages_per_second": 40},
        )
        server = LiveServer(runner, clock=clock, ws=ws)
        await server.start()
        task = asyncio.create_task(server.run())
        codes: dict[str, str] = {}
        try:
            # Bad token in the URL: refused at the handshake.
            with pytest.raises(InvalidStatus) as refused:
                async with connect(ws.url + "?token=wrong"):
                    pass
            codes["url_token"] = refused.value.response.status_code
            # Bad token in hello: an error, then the connection closes.
            async with connect(ws.url) as intruder:
                await intruder.send('{"type":"hello","token":"nope"}')
                codes["hello_token"] = (await recv_type(intruder, "error"))["code"]
                with pytest.raises(ConnectionClosed):
                    await asyncio.wait_for(intruder.recv(), 3)
            async with connect(ws.url + "?token=s3cret") as client:
                await recv_type(client, "welcome")
                await client.send('{"type":"hello","token":"s3cret"}')
                await recv_type(client, "welcome")
                # Too many clients: this one fills the limit of 2, a third is refused.
                async with connect(ws.url + "?token=s3cret"):
                    with pytest.raises(InvalidStatus) as full:
                        async with connect(ws.url + "?token=s3cret"):
                            pass
                    codes["too_many_clients"] = full.value.response.status_code
                bad = {
                    "bad_json": "{this is not json",
                    "not_object": "[1,2,3]",
                    "unknown_type": '{"type":"teleport"}',
                    "wrong_type": '{"phoneme":"AA","start":"soon"}',
                    "nan": '{"phoneme":"AA","start":NaN}',
                    "unknown_phoneme": '{"phoneme":"XYZ","start":0.5}',
                    "out_of_order": batch([("AA", 0.5, 0.6), ("B", 0.1, 0.2)]),
                    "too_large": json.dumps({"phoneme": "AA", "start": 0, "pad": "x" * 5000}),
                    "unknown_stream": batch(stream="ghost"),
                    "too_many_events": json.dumps({"type": "phonemes", "phonemes": [
                        {"phoneme": "AA", "start": i, "end": i + 0.5} for i in range(30)]}),
                }
                for name, text in bad.items():
                    await client.send(text)
                    codes[name] = (await recv_type(client, "error"))["code"]
                await client.send(b"\x00\x01\x02binary garbage\xff")
                codes["binary"] = (await recv_type(client, "error"))["code"]
                await client.send(batch())
                await client.send(batch())  # the same again: time going backwards
                codes["backwards"] = (await recv_type(client, "error"))["code"]
                # Event flood beyond the runner's rate limit (20 events at once).
                flood = [(p, 1.0 + 0.1 * i, 1.05 + 0.1 * i) for i, p in enumerate(["AA"] * 15)]
                await client.send(batch(flood))
                await client.send(batch(flood, offset=2.0))
                codes["event_flood"] = (await recv_type(client, "error"))["code"]
                # Message flood beyond the transport's rate limit (40 messages at once).
                for _ in range(60):
                    await client.send('{"type":"ping"}')
                codes["message_flood"] = (await recv_type(client, "error", timeout=5))["code"]
                # Far over the size limit: websockets closes that connection only.
                async with connect(ws.url + "?token=s3cret") as reckless:
                    await recv_type(reckless, "welcome")
                    await reckless.send("x" * 100_000)
                    with pytest.raises(ConnectionClosed) as closed:
                        while True:
                            await asyncio.wait_for(reckless.recv(), 3)
                    codes["huge"] = closed.value.rcvd.code if closed.value.rcvd else None
                # After all that, frames still come and the good events are in them.
                frames = []
                for k in range(1, 41):
                    clock.set(k / FPS)
                    frames.append(await next_frame(client))
                codes["max_jaw"] = max(f["weights"]["JawOpen"] for f in frames)
                codes["seqs"] = [f["seq"] for f in frames][-3:]
        finally:
            server.stop()
            await task
            await server.close()
        codes["stats"] = runner.stats()
        return codes

    codes = asyncio.run(scenario())
    assert codes["url_token"] == 401
    assert codes["hello_token"] == "unauthorized"
    assert codes["too_many_clients"] == 503
    expected = {
        # not an object: the runner's own answer (the transport parses only what may be a hello)
        "bad_json": "bad_json", "not_object": "not_object", "unknown_type": "unknown_type",
        "wrong_type": "bad_field", "nan": "bad_time", "unknown_phoneme": "unknown_phoneme",
        "out_of_order": "out_of_order", "too_large": "too_large", "unknown_stream": "unknown_stream",
        "too_many_events": "too_many_events", "binary": "binary_not_accepted", "backwards": "time_backwards",
        "event_flood": "rate_limited", "message_flood": "rate_limited",
    }
    assert {k: codes[k] for k in expected} == expected
    assert codes["huge"] == 1009
    assert codes["max_jaw"] > 0.3
    assert codes["seqs"] == [38, 39, 40]
    assert codes["stats"]["errors"]["time_backwards"] == 1


@pytest.mark.network
def test_osc_and_stdin_sources_feed_the_runner(model):
    async def scenario():
        clock = ManualClock(0.0)
        out = CollectingOutput()
        runner = LiveRunner([StreamSpec("main", model, outputs=[out]), StreamSpec("side", model, outputs=[])], t0=0.0)
        lines = "\n".join([
            '{"type":"ping","id":1}',
            batch(stream="side"),
            "{broken",
            json.dumps({"phoneme": "AA", "start": 5, "pad": "x" * 70000}),  # over the line limit
            "",
            '{"phoneme":"AA","start":1.0,"end":1.2,"stream":"side","id":"last"}',
        ]) + "\n"
        replies = io.StringIO()
        eof = asyncio.Event()
        stdin = StdinSource(stream=io.BytesIO(lines.encode()), replies=replies, on_eof=eof.set)
        osc = OscInSource(port=0)
        server = LiveServer(runner, clock=clock, sources=[stdin, osc])
        await server.start()
        client = SimpleUDPClient("127.0.0.1", osc.port)
        client.send_message("/dam/utterance", [])
        client.send_message("/dam/phoneme", ["M", 0.1, 0.18])
        client.send_message("/dam/json", [json.dumps({"type": "phonemes", "phonemes": [
            {"phoneme": "AA", "start": 0.18, "end": 0.38}, {"phoneme": "P", "start": 0.38, "end": 0.46}]})])
        client.send_message("/dam/phoneme", ["NOPE", 0.5])
        client.send_message("/dam/teleport", [1])
        client._sock.sendto(b"\x01\x02 not osc", ("127.0.0.1", osc.port))
        await asyncio.wait_for(eof.wait(), 5)
        await wait_until(lambda: osc.datagrams >= 6)
        task = asyncio.create_task(server.run())
        for k in range(40):
            clock.set(k / FPS)
            await wait_until(lambda k=k: runner.clock.last_index >= k)
        server.stop()
        await task
        await server.close()
        return runner, replies.getvalue().splitlines(), osc, stdin, out

    runner, replies, osc, stdin, out = asyncio.run(scenario())
    kinds = [(json.loads(r)["type"], json.loads(r).get("code") or json.loads(r).get("of")) for r in replies]
    assert kinds == [("ack", "ping"), ("error", "bad_json"), ("error", "too_large"), ("ack", "phonemes")]
    assert stdin.oversized == 1 and stdin.lines == 5
    assert osc.errors == {"unknown_phoneme": 1, "unknown_type": 1, "bad_osc": 1}
    assert runner.stats()["streams"]["main"]["events"] == 3
    assert runner.stats()["streams"]["side"]["events"] == 4
    assert jaw(out).max() > 0.3


@pytest.mark.network
def test_vmc_outputs_of_many_streams_are_encoded_together_and_a_broken_one_is_isolated(model):
    class BrokenVmc(VmcOutput):
        def send(self, stream, t, seq, values):
            raise RuntimeError("boom")

    receiver = UdpReceiver()
    live = None
    try:
        good = [VmcOutput(port=receiver.port) for _ in range(3)]
        broken = BrokenVmc(port=receiver.port)
        collect = CollectingOutput()
        specs = [StreamSpec(f"s{i}", model, outputs=[out, collect]) for i, out in enumerate(good)]
        specs.append(StreamSpec("bad", model, outputs=[broken]))
        runner = LiveRunner(specs, t0=0.0)
        live = LiveServer(runner)  # not started: the UDP senders open on first use
        broken._encoders.clear()  # its send_group fails before returning; then send() per stream fails too
        for i in range(3):
            runner.handle_text(batch(stream=f"s{i}"), now=0.0)
        run_ticks(live, 0, 20)
        # 52 ARKit names: one bundle per frame to loopback, each stream from its own socket.
        assert [live.transport_stats(o)["sent"] for o in good] == [20, 20, 20] and live.transport_stats(broken) == {}
        assert [o.get("sent") for o in runner.stats()["outputs"] if o["kind"] == "vmc"] == [20, 20, 20, None]
        for _ in range(100):  # loopback delivery is quick; bounded wait
            if len(receiver.datagrams) >= 3 * 20:
                break
            time.sleep(0.02)
        # Byte for byte what the per-frame encoder makes (loopback UDP may drop
        # a datagram when the receiving thread falls behind: not asserted).
        expected = {d for stream, _, _, values in collect.frames
                    for d in encode_blend_frame(ARKIT_NAMES, values, max_datagram=LOOPBACK_MAX_DATAGRAM)}
        assert len(receiver.datagrams) > 30 and set(receiver.datagrams) <= expected
        assert runner.stats()["counters"]["output_errors"] == 20
        assert any(m.address == "/VMC/Ext/Blend/Apply" for d in receiver.datagrams for m in decode_packet(d))
    finally:
        if live is not None:
            asyncio.run(live.close())
        receiver.close()


def test_a_stream_token_in_the_config_reaches_the_runner():
    config = config_from_dict({"streams": [{"name": "alice", "token": "alice-secret"}, {"name": "bob"}]})
    server = build_server(config, clock=ManualClock(0.0))
    runner = server.runner
    assert runner.by_name["alice"].spec.token == "alice-secret" and runner.by_name["bob"].spec.token is None
    (reply,) = runner.handle_text('{"type": "interrupt", "stream": "alice"}', now=0.0)
    assert json.loads(reply)["code"] == "forbidden"
    (ack,) = runner.handle_text('{"type": "interrupt", "stream": "alice", "token": "alice-secret"}', now=0.0)
    assert json.loads(ack)["of"] == "interrupt"


async def _http_status(port: int, path: str) -> int:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".encode())
    await writer.drain()
    status = int((await asyncio.wait_for(reader.read(), 3.0)).split()[1])
    writer.close()
    return status


@pytest.mark.network
@pytest.mark.parametrize("timeout, speech_end, closes_at", [(5.0, 0.46, 0.56 + SETTLE_SECONDS), (0.2, 3.0, 0.2)])
def test_a_drain_finishes_the_speech_then_tells_clients_to_reconnect(model, timeout, speech_end, closes_at):
    # SIGTERM in serve: readiness fails at once, new clients are refused, the word being said is
    # shown to its end and the lips settle (the frame at tick time T shows T - lookahead), then
    # the clients get 1012; or the drain's time runs out first.
    async def scenario():
        clock = ManualClock(50.0)
        runner = LiveRunner([StreamSpec("main", model, outputs=[WebSocketOutput()])], t0=clock.now())
        ws = make_frame_server("127.0.0.1", 0, clock=clock)
        server = LiveServer(runner, clock=clock, ws=ws)
        await server.start()
        task = asyncio.create_task(server.run())
        times, k = [], 0
        try:
            async with connect(ws.url) as client:
                await recv_type(client, "welcome")
                await client.send('{"type":"utterance","start":"now"}')
                await client.send(batch([("M", 0.1, 0.18), ("AA", 0.18, speech_end)], id=2))
                await recv_type(client, "ack")
                await recv_type(client, "ack")
                server.drain(timeout)
                assert await _http_status(ws.port, "/readyz") == 503
                assert await _http_status(ws.port, "/healthz") == 200
                with pytest.raises(InvalidStatus):
                    async with connect(ws.url):
                        pass
                try:
                    while k < 6 * FPS:
                        k += 1
                        clock.set(50.0 + k / FPS)
                        times.append((await next_frame(client))["t"])
                except ConnectionClosed:
                    pass
                code = client.close_code
            await asyncio.wait_for(task, 3.0)
        finally:
            server.stop()
            await server.close()
        return code, k / FPS, times

    code, closed_at, times = asyncio.run(scenario())
    assert code == 1012
    assert closed_at == pytest.approx(closes_at, abs=1.5 / FPS)
    if timeout > speech_end:
        assert times[-1] >= speech_end - 1 / FPS  # the whole word was shown before the close


def test_a_vmc_output_s_datagram_size_comes_from_its_config():
    config = config_from_dict({"streams": [{"outputs": [{"type": "vmc", "max_datagram": 1472}, {"type": "vmc", "port": 39540}]}]})
    lan_sized, loopback = build_server(config, clock=ManualClock(0.0)).runner.outputs()
    assert (lan_sized.max_datagram, loopback.max_datagram) == (1472, 65507)


# -- ticks prepared ahead of their due time ---------------------------------------------------------
class SteppingClock:
    """A virtual clock that can wait without yielding, as the real one: every
    wait jumps to its deadline (after a yield, for the asynchronous one)."""

    def __init__(self, start: float = 0.0) -> None:
        self.t = start
        self.blocked: list[float] = []
        self.on_block = None  # called at the start of each blocking wait

    def now(self) -> float:
        return self.t

    async def sleep_until(self, deadline: float) -> None:
        await asyncio.sleep(0)
        self.t = max(self.t, deadline)

    def block_until(self, deadline: float) -> None:
        self.blocked.append(deadline)
        if self.on_block is not None:
            self.on_block()
        self.t = max(self.t, deadline)


def _recorded_server(model, clock, **options):
    """A server on *clock* that records when each tick was stepped, delivered and due."""
    runner = LiveRunner([StreamSpec("main", model, outputs=[CollectingOutput()])], t0=clock.now())
    server = LiveServer(runner, clock=clock, **options)
    log = {"stepped": [], "delivered": [], "due": [], "gate": []}
    step, deliver = runner.step, server.deliver

    def recording_step(now):
        result = step(now)
        if result is not None:
            log["stepped"].append(clock.now())
        return result

    def recording_deliver(pairs):
        log["delivered"].append(clock.now())
        deliver(pairs)

    runner.step, server.deliver = recording_step, recording_deliver
    server.on_tick = lambda result: log["due"].append(result.tick.time)
    if isinstance(clock, SteppingClock):
        clock.on_block = lambda: log["gate"].append(server._inbound_gate())
    return server, log


def test_a_tick_is_prepared_before_it_is_due_and_delivered_at_its_due_time(model):
    clock = SteppingClock(10.0)
    server, log = _recorded_server(model, clock)
    assert server.prepare_ahead  # the clock can block: on by default
    asyncio.run(server.run(duration=30 / FPS))
    stepped, delivered, due = (np.array(log[k]) for k in ("stepped", "delivered", "due"))
    assert len(due) >= 29
    np.testing.assert_allclose(delivered, due, atol=1e-9)  # at the due time, never before
    # earlier (but the first, due as the run starts), by at most half a frame
    assert np.all(stepped[1:] < due[1:]) and np.all(stepped <= due) and np.all(stepped >= due - 0.5 / FPS)
    assert 0 < server.ahead <= 0.5 / FPS
    assert clock.blocked  # the last moment before delivery is a wait that lets nothing else run
    # Messages that arrive while a prepared tick waits are held for it (they would make it late).
    assert server._inbound_gate() is None
    assert log["gate"] and all(gate is not None for gate in log["gate"])


def test_without_prepare_ahead_a_tick_is_computed_when_it_is_due(model):
    clock = SteppingClock(10.0)
    server, log = _recorded_server(model, clock, prepare_ahead=False)
    asyncio.run(server.run(duration=10 / FPS))
    assert server.ahead == 0.0 and log["due"]
    np.testing.assert_allclose(log["stepped"], log["due"], atol=1e-9)


@pytest.mark.parametrize("prepare_ahead", [True, False])
def test_each_tick_records_the_cpu_time_of_its_stages(model, prepare_ahead):
    clock = SteppingClock(10.0)
    server, log = _recorded_server(model, clock, prepare_ahead=prepare_ahead)
    step = server.runner.step

    def busy_step(now):  # a model that costs 2 ms of CPU a tick
        result = step(now)
        if result is not None:
            began = time.thread_time()
            while time.thread_time() - began < 0.002:
                pass
        return result

    server.runner.step = busy_step
    asyncio.run(server.run(duration=10 / FPS))
    stages = np.array(server.stage_cpu_seconds)
    assert len(stages) == len(log["due"]) >= 9 and stages.shape[1] == 3
    assert np.all(stages >= 0)
    assert np.all(stages[:, 0] >= 0.002)  # the step's CPU is the step's ...
    assert np.all(stages[:, 1:].sum(axis=1) < stages[:, 0])  # ... not the encoding's or the sending's
    # the stages are within the tick's own CPU time
    assert np.all(stages.sum(axis=1) <= np.array(server.tick_cpu_seconds) + 1e-6)


def test_prepare_ahead_is_off_on_a_clock_that_cannot_block_and_refused_there(model):
    runner = LiveRunner([StreamSpec("main", model, outputs=[CollectingOutput()])], t0=0.0)
    assert LiveServer(runner).prepare_ahead  # the real clock
    assert not LiveServer(runner, clock=ManualClock()).prepare_ahead
    with pytest.raises(ConfigError, match="block_until"):
        LiveServer(runner, clock=ManualClock(), prepare_ahead=True)


def test_on_the_real_clock_no_frame_leaves_before_it_is_due(model):
    from dam_live.live.clock import MonotonicClock

    clock = MonotonicClock()
    server, log = _recorded_server(model, clock)
    asyncio.run(server.run(duration=0.25))
    assert log["due"]
    assert all(d >= due for d, due in zip(log["delivered"], log["due"]))
    assert all(s <= d for s, d in zip(log["stepped"], log["delivered"]))


def test_freeze_heap_collects_the_garbage_then_freezes_the_rest():
    # In a child process: freezing is for the whole process.
    code = """
import gc, weakref
from dam_live.live.server import freeze_heap
gc.disable()  # no automatic collection before the call
class Node: pass
garbage = Node(); garbage.me = garbage; dead = weakref.ref(garbage); del garbage  # a cycle: only gc frees it
kept = [Node() for _ in range(1000)]
assert dead() is not None
freeze_heap()
assert dead() is None, "garbage made before the call was frozen instead of freed"
assert gc.get_freeze_count() >= len(kept)
assert all(not any(o is k for o in gc.get_objects()) for k in kept[:3])  # out of the collector's reach
"""
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
