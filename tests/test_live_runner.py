"""The live runner: sans-I/O core on a ManualClock, then real peers on loopback."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time

import numpy as np
import pytest

from dam_live.errors import ConfigError
from dam_live.events import PhonemeEvent
from dam_live.live.clock import ManualClock
from dam_live.live.config import make_frame_server
from dam_live.live.runner import (
    CollectingOutput,
    LiveLinkOutput,
    LiveRunner,
    LiveServer,
    StreamSpec,
    VmcOutput,
    VRChatOutput,
    WebSocketOutput,
)
from dam_live.model import load_default_model
from dam_live.retarget import ARKIT_NAMES
from dam_live.synth import synthesize

FPS = 60.0
WORD = [("M", 0.10, 0.18), ("AA", 0.18, 0.38), ("P", 0.38, 0.46)]


@pytest.fixture(scope="module")
def model():
    """The hand-set model: its rest pose is zero and its poses span the full
    ARKit range, so the runner's checks can be exact. The shipped (trained)
    default model is driven through the runner in its own test below."""
    from dam_live.train.handset import handset_model

    return handset_model()


def test_the_embedded_default_model_speaks_and_returns_to_its_rest_pose():
    default = load_default_model()
    out = CollectingOutput()
    runner = LiveRunner([StreamSpec("main", default, outputs=[out])], t0=0.0, lookahead=0.1)
    runner.handle_text(batch(), now=0.0)
    run_ticks(runner, 0, 120)
    jaws = jaw(out)
    rest = default.rest_pose[default.channels.index("JawOpen")]
    assert jaws.max() > rest + 0.15  # the jaw opens on the vowel
    assert jaws[-1] == pytest.approx(rest, abs=1e-3)  # and rests after the word


def batch(events=WORD, *, stream=None, id=None, offset=0.0) -> str:
    body = {"type": "phonemes", "phonemes": [{"phoneme": p, "start": s + offset, "end": e + offset} for p, s, e in events]}
    if stream is not None:
        body["stream"] = stream
    if id is not None:
        body["id"] = id
    return json.dumps(body)


def run_ticks(runner: LiveRunner, first: int, last: int, t0: float = 0.0) -> None:
    for k in range(first, last):
        result = runner.step(t0 + k / FPS)
        assert result is not None and result.tick.index == k
        runner.emit(result)


def jaw(output: CollectingOutput, stream: str | None = None) -> np.ndarray:
    return np.array([w["JawOpen"] for w in output.weights(stream)])


# -- the sans-I/O core -------------------------------------------------------------------------
def test_rest_pose_when_nothing_is_said(model):
    out = CollectingOutput(target="model")
    runner = LiveRunner([StreamSpec("main", model, outputs=[out])], t0=10.0)
    assert runner.step(9.0) is None
    run_ticks(runner, 0, 30, t0=10.0)
    frames = np.array([f[3] for f in out.frames])
    assert frames.shape == (30, model.n_channels)
    assert np.allclose(frames, model.rest_pose)
    assert [f[2] for f in out.frames] == list(range(30))
    assert out.frames[0][1] == pytest.approx(-0.1)  # t = tick time - lookahead


def test_frames_equal_the_offline_evaluation(model):
    """Events known in advance: every live frame is the offline frame at its time."""
    out = CollectingOutput(target="model")
    runner = LiveRunner([StreamSpec("main", model, outputs=[out])], t0=0.0, lookahead=0.1)
    events = [PhonemeEvent("sil", 0.0, 0.1)] + [PhonemeEvent(p, s, e) for p, s, e in WORD] + [PhonemeEvent("sil", 0.46, 0.7)]
    text = json.dumps({"type": "phonemes", "phonemes": [{"phoneme": e.phoneme, "start": e.start, "end": e.end} for e in events]})
    assert runner.handle_text(text, now=0.0) == []
    run_ticks(runner, 0, 60)
    times = np.array([f[1] for f in out.frames])
    live = np.array([f[3] for f in out.frames])
    offline = synthesize(model, events, times)
    assert np.allclose(live, offline, atol=1e-12)
    assert live[:, model.channels.index("JawOpen")].max() > 0.3


def test_utterance_times_are_relative_and_acked(model):
    out = CollectingOutput()
    runner = LiveRunner([StreamSpec("main", model, outputs=[out])], t0=0.0, lookahead=0.1)
    run_ticks(runner, 0, 30)  # half a second of rest
    ack = json.loads(runner.handle_text('{"type":"utterance","start":"now","id":"u"}', now=0.5)[0])
    assert ack == {"type": "ack", "of": "utterance", "id": "u", "stream": "main", "start": 0.5, "t": 0.5,
                   "lookahead": 0.1, "offset": 0.0}
    ack = json.loads(runner.handle_text(batch(id=1), now=0.5)[0])
    assert ack["accepted"] == 3 and ack["of"] == "phonemes"
    run_ticks(runner, 30, 90)
    jaws = jaw(out)
    times = np.array([f[1] for f in out.frames])
    # The open vowel sits at utterance time 0.18-0.38, i.e. stream time 0.68-0.88.
    peak = times[np.argmax(jaws)]
    assert 0.68 <= peak <= 0.88
    assert jaws[times < 0.45].max() < 1e-6


def test_gain_multiplies_the_retargeted_weights(model):
    outs = [CollectingOutput(), CollectingOutput()]
    runner = LiveRunner(
        [StreamSpec("a", model, outputs=[outs[0]]), StreamSpec("b", model, outputs=[outs[1]], gain=1.5)], t0=0.0
    )
    for name in ("a", "b"):
        runner.handle_text(batch(stream=name), now=0.0)
    run_ticks(runner, 0, 40)
    a, b = jaw(outs[0]), jaw(outs[1])
    assert a.max() > 0.3
    np.testing.assert_allclose(b, np.minimum(1.5 * a, 1.0), atol=1e-12)


def test_offset_delays_the_mouth(model):
    outs = [CollectingOutput(), CollectingOutput()]
    runner = LiveRunner([StreamSpec("a", model, outputs=[outs[0]]), StreamSpec("b", model, outputs=[outs[1]])], t0=0.0)
    assert len(runner.banks) == 1  # one model: one bank
    runner.handle_text('{"type":"offset","stream":"b","seconds":0.1}', now=0.0)
    for name in ("a", "b"):
        runner.handle_text(batch(stream=name), now=0.0)
    run_ticks(runner, 0, 60)
    peak_a, peak_b = (int(np.argmax(jaw(o))) for o in outs)
    assert peak_b - peak_a == 6  # 0.1 s at 60 fps
    assert runner.stats()["streams"]["b"]["offset"] == 0.1


def test_two_models_two_banks_and_own_retargeting(model):
    other = model.replace(rest_pose=np.full(model.n_channels, 0.05))
    vrm = CollectingOutput(target="vrm1")
    arkit = CollectingOutput()
    runner = LiveRunner(
        [StreamSpec("a", model, outputs=[arkit]), StreamSpec("b", other, retarget="vrm0", outputs=[vrm])], t0=0.0
    )
    assert len(runner.banks) == 2
    run_ticks(runner, 0, 3)
    assert vrm.names["b"] == ("aa", "ih", "ou", "ee", "oh")
    assert arkit.names["a"] == ARKIT_NAMES
    assert arkit.weights("a")[0]["JawOpen"] == 0.0
    assert arkit.weights("a")[0]["MouthClose"] == 0.0


def test_interrupt_fades_smoothly_to_rest(model):
    out = CollectingOutput()
    runner = LiveRunner([StreamSpec("main", model, outputs=[out])], t0=0.0, lookahead=0.0, fade_length=0.15)
    vowel = [("AA", 0.0, 0.5)]
    runner.handle_text(batch(vowel), now=0.0)
    run_ticks(runner, 0, 15)  # up to the vowel's centre
    before = jaw(out)[-1]
    assert before > 0.3
    reply = json.loads(runner.handle_text('{"type":"interrupt"}', now=14 / FPS)[0])
    assert reply["of"] == "interrupt" and reply["at"] == pytest.approx(14 / FPS, abs=1e-6)
    run_ticks(runner, 15, 60)
    after = jaw(out)[14:]
    assert np.all(np.diff(after) <= 1e-9)  # monotone, no jump up
    assert np.max(np.abs(np.diff(after))) < 0.5 * before  # no jump down either
    assert after[-1] == pytest.approx(0.0, abs=1e-9)
    # A new utterance speaks again.
    runner.handle_text('{"type":"utterance"}', now=1.0)
    runner.handle_text(batch(), now=1.0)
    run_ticks(runner, 60, 100)
    assert jaw(out)[60:].max() > 0.3


def test_new_utterance_over_a_pending_one_interrupts_it(model):
    runner = LiveRunner([StreamSpec("main", model, outputs=[CollectingOutput()])], t0=0.0)
    runner.handle_text(batch([("AA", 0.0, 5.0)]), now=0.0)
    reply = json.loads(runner.handle_text('{"type":"utterance","start":1.0}', now=0.5)[0])
    assert reply["start"] == 1.0
    assert runner.counters["implicit_interrupts"] == 1
    assert runner.handle_text(batch(), now=0.5) == []  # relative to 1.0: accepted


def test_stream_errors_are_answered_not_raised(model):
    runner = LiveRunner([StreamSpec("main", model, outputs=[CollectingOutput()])], t0=0.0, max_ahead=60.0)
    codes = lambda text: json.loads(runner.handle_text(text, now=0.0)[0])["code"]
    assert runner.handle_text(batch(), now=0.0) == []
    assert codes(batch()) == "time_backwards"
    assert codes('{"phoneme":"AA","start":0.2,"end":0.3}') == "time_backwards"
    assert codes(batch(stream="nobody")) == "unknown_stream"
    assert codes('{"phoneme":"AA","start":100.0}') == "bad_time"  # beyond max_ahead
    assert codes('{"type":"utterance","start":1000}') == "bad_time"
    assert codes('{"type":"end","t":1000}') == "bad_time"
    assert codes('{"type":"interrupt","t":1000}') == "bad_time"
    late_in_batch = batch([("AA", 1.0, 1.1), ("B", 500.0, 500.1)])
    assert codes(late_in_batch) == "bad_time"  # the last event is beyond max_ahead: nothing pushed
    assert codes("{nope") == "bad_json"
    assert codes(b"\x00\xff") == "bad_encoding"
    assert codes('{"type":"interrupt","t":1e300}') == "bad_time"
    reply = json.loads(runner.handle_text('{"phoneme":"QQ","start":5,"id":9}', now=0.0)[0])
    assert reply["code"] == "unknown_phoneme" and reply["id"] == 9  # echoed even when the message is rejected
    assert "id" not in json.loads(runner.handle_text('{"id": 3, "phoneme": ', now=0.0)[0])  # not JSON: no id
    stats = runner.stats()
    assert stats["errors"]["time_backwards"] == 2 and stats["counters"]["events"] == 3
    # Still serves.
    run_ticks(runner, 0, 3)


def test_event_rate_limit_per_client(model):
    runner = LiveRunner([StreamSpec("main", model, outputs=[])], t0=0.0, events_per_second=10, event_burst=5)
    three = [("M", 0.0, 0.1), ("AA", 0.1, 0.2), ("P", 0.2, 0.3)]
    assert runner.handle_text(batch(three), now=0.0, client="a") == []
    first = runner.handle_text(batch(three, offset=0.3), now=0.0, client="a")
    assert json.loads(first[0])["code"] == "rate_limited"
    assert runner.handle_text(batch(three, offset=0.3), now=0.0, client="a") == []  # repeated: counted, silent
    assert runner.counters["dropped_silently"] == 1
    assert runner.handle_text(batch(three, offset=0.3), now=0.0, client="b") == []  # another client has its own bucket
    assert runner.handle_text(batch(three, offset=0.6), now=1.0, client="a") == []  # refilled after a second


def test_an_output_that_fails_does_not_stop_the_others(model):
    class Broken(CollectingOutput):
        def send(self, *args):
            raise RuntimeError("boom")

    good = CollectingOutput()
    runner = LiveRunner([StreamSpec("main", model, outputs=[Broken(), good])], t0=0.0)
    run_ticks(runner, 0, 5)
    assert len(good.frames) == 5
    assert runner.stats()["counters"]["output_errors"] == 5


def test_bad_configuration(model):
    with pytest.raises(ConfigError):
        LiveRunner([], t0=0.0)
    with pytest.raises(ConfigError):
        LiveRunner([StreamSpec("a", model), StreamSpec("a", model)], t0=0.0)
    with pytest.raises(ConfigError):
        LiveRunner([StreamSpec("a", model)], t0=0.0, lookahead=-1)
    with pytest.raises(ConfigError):
        LiveRunner([StreamSpec("a", model, retarget="no-such-preset", outputs=[CollectingOutput()])], t0=0.0)


def test_ping_and_stats_replies(model):
    runner = LiveRunner([StreamSpec("main", model, outputs=[])], t0=5.0, fps=30.0, lookahead=0.2)
    ping = json.loads(runner.handle_text('{"type":"ping","id":1}', now=7.5)[0])
    assert ping == {"type": "ack", "of": "ping", "id": 1, "t": 2.5, "fps": 30.0, "lookahead": 0.2, "streams": ["main"]}
    stats = json.loads(runner.handle_text('{"type":"stats"}', now=7.5)[0])["stats"]
    assert stats["counters"]["messages"] == 2 and stats["clock"]["ticks"] == 0


class RecordingServer:
    """Stands in for the FrameServer (unit tests of WebSocketOutput): records what it is given."""

    def __init__(self, formats=("json",)):
        self.formats = set(formats)
        self.published: list[tuple] = []
        self.messages: list[str] = []

    def formats_in_use(self):
        return self.formats

    def publish(self, *, json_text=None, binary=None):
        self.published.append((json_text, binary))

    def set_channels_message(self, text):
        self.messages.append(text)

    def broadcast_message(self, text):
        self.messages.append(text)
        return 1

    def stats(self):
        return {}


def test_ws_frames_of_many_streams_equal_per_stream_encoding(model):
    """One frames message per tick, streams in order, each frame as encode_json_frame makes it,
    across banks and rig mappings (the runner hands blocks over)."""
    from dam_live.wire.frames import encode_json_frame

    other = model.replace(rest_pose=np.full(model.n_channels, 0.05))
    server = RecordingServer()
    ws = WebSocketOutput(server=server)
    collect = CollectingOutput()
    specs = [
        StreamSpec("a", model, outputs=[ws, collect]),
        StreamSpec("b", other, outputs=[ws, collect], retarget="vrm1"),
        StreamSpec("c", model, outputs=[ws, collect]),
        StreamSpec("d", model, outputs=[WebSocketOutput(target="model", server=RecordingServer())]),
    ]
    runner = LiveRunner(specs, t0=0.0)
    for name in "abc":
        runner.handle_text(batch(stream=name), now=0.0)
    run_ticks(runner, 0, 40)
    assert len(server.published) == 40
    last = json.loads(server.published[-1][0])
    assert last["type"] == "frames" and last["seq"] == 39
    assert [f["stream"] for f in last["frames"]] == ["a", "b", "c"]
    sent = {f[0]: f for f in list(collect.frames)[-3:]}
    for frame in last["frames"]:
        stream, t, seq, values = sent[frame["stream"]]
        expected = encode_json_frame(collect.names[stream], values, stream=stream, t=t, seq=seq)
        assert frame == json.loads(expected)
    assert collect.names["b"] != collect.names["a"]  # vrm1 names for b, ARKit for a and c
    assert max(f["weights"]["JawOpen"] for f in json.loads(server.published[20][0])["frames"][::2]) > 0.2
    single = specs[3].outputs[0].server
    assert json.loads(single.published[-1][0])["type"] == "frame"


def test_ws_output_sends_only_the_streams_it_got(model):
    server = RecordingServer()
    ws = WebSocketOutput(server=server)
    for name in ("a", "b", "c"):
        ws.bind(name, ["JawOpen", "MouthClose"])
    ws.send("c", 0.5, 7, np.array([0.25, 0.0]))
    ws.send("a", 0.5, 7, np.array([0.5, 1.0]))
    ws.flush()
    message = json.loads(server.published[-1][0])
    assert [f["stream"] for f in message["frames"]] == ["a", "c"]
    assert message["frames"][1]["weights"] == {"JawOpen": 0.25, "MouthClose": 0.0}
    ws.flush()  # nothing new: nothing published
    assert len(server.published) == 1


def test_ws_binary_frame_for_one_stream(model):
    from dam_live.wire.frames import decode_binary_frame

    server = RecordingServer(formats=("json", "binary"))
    runner = LiveRunner([StreamSpec("main", model, outputs=[WebSocketOutput(server=server)])], t0=0.0)
    run_ticks(runner, 0, 3)
    text, binary = server.published[-1]
    frame = decode_binary_frame(binary)
    assert frame.seq == 2 and frame.t == pytest.approx(2 / FPS - 0.1)
    assert json.loads(text)["weights"]["JawOpen"] == pytest.approx(frame.values[ARKIT_NAMES.index("JawOpen")], abs=1e-4)


def test_audio_stop_follows_an_interrupt_when_the_frames_reach_it(model):
    from dam_live.wire.frames import decode_audio_message

    server = RecordingServer()
    ws = WebSocketOutput(server=server)
    runner = LiveRunner([StreamSpec("main", model, outputs=[ws])], t0=0.0, lookahead=0.1)
    runner.handle_text('{"type":"utterance","start":0.2}', now=0.0)
    runner.handle_text(batch(), now=0.0)
    assert ws.send_audio("main", np.zeros(30_000, dtype=np.int16), t=0.2, rate=22050) == 1
    chunk = decode_audio_message(server.messages[-1])
    assert chunk.t == 0.2 and chunk.samples.shape == (30_000, 1)
    run_ticks(runner, 0, 30)
    # An interrupt at utterance time 0.3 (frame time 0.5): audio_stop once the frames get there.
    runner.handle_text('{"type":"interrupt","t":0.3}', now=0.5)
    stops = []
    for k in range(30, 50):
        runner.emit(runner.step(k / FPS))
        if server.messages[-1] == '{"type":"audio_stop","stream":"main"}' and not stops:
            stops.append(json.loads(server.published[-1][0])["t"])
    assert stops and stops[0] == pytest.approx(0.5, abs=1 / FPS + 1e-9) and stops[0] >= 0.5 - 1e-9
    assert server.messages.count('{"type":"audio_stop","stream":"main"}') == 1
    assert ws.stats()["audio_stops"] == 1 and ws.stats()["audio_messages"] == 1


def test_a_new_utterance_stops_earlier_audio_before_its_own(model):
    server = RecordingServer()
    ws = WebSocketOutput(server=server)
    runner = LiveRunner([StreamSpec("main", model, outputs=[ws])], t0=0.0)
    runner.handle_text('{"type":"utterance","start":1.0}', now=0.0)
    runner.handle_text(batch(), now=0.0)
    ws.send_audio("main", np.zeros(100, dtype=np.int16), t=1.0, rate=8000)
    # Barge-in: a new utterance over the pending one, with its own audio right away.
    runner.handle_text('{"type":"utterance","start":0.5}', now=0.2)
    ws.send_audio("main", np.zeros(100, dtype=np.int16), t=0.5, rate=8000)
    kinds = [json.loads(m)["type"] for m in server.messages]
    assert kinds == ["channels", "audio", "audio_stop", "audio"]
    run_ticks(runner, 0, 60)
    assert [json.loads(m)["type"] for m in server.messages].count("audio_stop") == 1


def test_outputs_with_an_interrupt_hook_hear_of_every_barge_in(model):
    class Hook(CollectingOutput):
        def __init__(self):
            super().__init__()
            self.calls = []

        def interrupt(self, stream, t):
            self.calls.append((stream, t))

    hook = Hook()
    runner = LiveRunner([StreamSpec("main", model, outputs=[hook])], t0=0.0, lookahead=0.1)
    runner.handle_text('{"type":"interrupt"}', now=1.0)
    runner.handle_text('{"type":"utterance","start":2.0}', now=1.0)
    runner.handle_text(batch(), now=1.0)
    runner.handle_text('{"type":"utterance","start":2.1}', now=1.1)  # over the pending word
    assert hook.calls == [("main", pytest.approx(0.9)), ("main", 2.1)]


# -- real peers on loopback --------------------------------------------------------------------------
class UdpReceiver:
    """A raw UDP socket on loopback collecting datagrams in a thread."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.datagrams: list[bytes] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.datagrams.append(self.sock.recv(65536))
            except OSError:
                continue

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.sock.close()


class OscVmcReceiver:
    """A python-osc server (an independent decoder) receiving VMC blend shapes."""

    def __init__(self) -> None:
        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import ThreadingOSCUDPServer

        self.values: dict[str, list[float]] = {}
        self.applies = 0
        dispatcher = Dispatcher()
        dispatcher.map("/VMC/Ext/Blend/Val", self._val)
        dispatcher.map("/VMC/Ext/Blend/Apply", self._apply)
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    def _val(self, address: str, name: str, value: float) -> None:
        self.values.setdefault(name, []).append(value)

    def _apply(self, address: str, *args) -> None:
        self.applies += 1

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


async def wait_for(predicate, timeout: float = 3.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout
    while not predicate():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError("timed out waiting")
        await asyncio.sleep(0.01)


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
    from websockets.asyncio.client import connect

    from dam_live.wire.livelink import decode_livelink
    from dam_live.wire.osc import decode_packet

    vmc = OscVmcReceiver()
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
                await wait_for(lambda: vmc.applies >= 45 and len(vrchat.datagrams) >= 45 * 5 and len(livelink.datagrams) >= 45)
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
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed, InvalidStatus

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
        "bad_json": "bad_json", "not_object": "bad_message", "unknown_type": "unknown_type",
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
    import io

    from pythonosc.udp_client import SimpleUDPClient

    from dam_live.live.inputs import OscInSource, StdinSource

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
        await wait_for(lambda: osc.datagrams >= 6)
        task = asyncio.create_task(server.run())
        for k in range(40):
            clock.set(k / FPS)
            await wait_for(lambda k=k: runner.clock.last_index >= k)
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
    from dam_live.wire.osc import decode_packet
    from dam_live.wire.vmc import encode_blend_frame

    class BrokenVmc(VmcOutput):
        def send(self, stream, t, seq, values):
            raise RuntimeError("boom")

    receiver = UdpReceiver()
    try:
        good = [VmcOutput(port=receiver.port) for _ in range(3)]
        broken = BrokenVmc(port=receiver.port)
        collect = CollectingOutput()
        specs = [StreamSpec(f"s{i}", model, outputs=[out, collect]) for i, out in enumerate(good)]
        specs.append(StreamSpec("bad", model, outputs=[broken]))
        runner = LiveRunner(specs, t0=0.0)
        broken._senders.clear()  # its send_group fails before sending; then send() per stream fails too
        for i in range(3):
            runner.handle_text(batch(stream=f"s{i}"), now=0.0)
        run_ticks(runner, 0, 20)
        # 52 ARKit names: two bundles per frame, each stream from its own socket.
        assert [o.stats()["sent"] for o in good] == [40, 40, 40] and broken.stats() == {}
        for _ in range(100):  # loopback delivery is quick; bounded wait
            if len(receiver.datagrams) >= 3 * 20 * 2:
                break
            time.sleep(0.02)
        # Byte for byte what the per-frame encoder makes (loopback UDP may drop
        # a datagram when the receiving thread falls behind: not asserted).
        expected = {d for stream, _, _, values in collect.frames for d in encode_blend_frame(ARKIT_NAMES, values)}
        assert len(receiver.datagrams) > 60 and set(receiver.datagrams) <= expected
        assert runner.stats()["counters"]["output_errors"] == 20
        assert any(m.address == "/VMC/Ext/Blend/Apply" for d in receiver.datagrams for m in decode_packet(d))
    finally:
        receiver.close()
