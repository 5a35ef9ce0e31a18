"""The runner core, sans-I/O: messages and "now" in, replies and payloads out.

No test here opens a socket (the ``no_sockets`` fixture fails any that
tries): frames are read from CollectingOutputs or from the payloads
:meth:`LiveRunner.emit` returns. The driver and real peers on loopback are
in test_live_server.py.
"""

from __future__ import annotations

import math

import json

import numpy as np
import pytest

from dam_live.errors import ConfigError
from dam_live.events import PhonemeEvent
from dam_live.live.outputs import (
    CollectingOutput,
    Datagrams,
    LiveLinkOutput,
    VmcOutput,
    VRChatOutput,
    WebSocketOutput,
    WsChannels,
    WsFrame,
    WsMessage,
)
from dam_live.live.runner import SETTLE_SECONDS, LiveRunner, StreamSpec
from dam_live.model import load_default_model
from dam_live.retarget import ARKIT_NAMES
from dam_live.synth import synthesize
from dam_live.train.handset import handset_model
from dam_live.wire.frames import encode_json_frame
from dam_live.wire.livelink import LiveLinkEncoder
from dam_live.wire.vmc import encode_blend_frame
from dam_live.wire.vrchat import VRChatParameterEncoder
from live_doubles import FPS, WORD, batch, forbid_sockets


@pytest.fixture(autouse=True)
def no_sockets(monkeypatch):
    """The core is sans-I/O: opening a socket fails the test."""

    forbid_sockets(monkeypatch, "the runner core")




@pytest.fixture(scope="module")
def model():
    """The hand-set model: its rest pose is zero and its poses span the full
    ARKit range, so the runner's checks can be exact. The shipped (trained)
    default model is driven through the runner in its own test below."""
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


def run_ticks(runner: LiveRunner, first: int, last: int, t0: float = 0.0, *, sinks=()) -> list:
    """Step and emit ticks first..last-1; each tick's payloads go to every sink. Returns all (output, payload)."""
    pairs = []
    for k in range(first, last):
        result = runner.step(t0 + k / FPS)
        assert result is not None and result.tick.index == k
        emitted = runner.emit(result)
        for sink in sinks:
            sink(emitted)
        pairs.extend(emitted)
    return pairs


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


def test_a_stream_of_another_worker_process_is_named_with_where_to_connect(model):
    runner = LiveRunner([StreamSpec("main", model, outputs=[CollectingOutput()])], t0=0.0)
    runner.elsewhere = {"bob": "w1"}
    reply = json.loads(runner.handle_text(batch(stream="bob"), now=0.0)[0])
    assert reply["code"] == "unknown_stream" and "?stream=bob" in reply["message"] and "w1" in reply["message"]
    plain = json.loads(runner.handle_text(batch(stream="nobody"), now=0.0)[0])
    assert plain["code"] == "unknown_stream" and "this server has main" in plain["message"]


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


class Published:
    """What one WebSocket output asks the FrameServer to send: frames (json, binary) and control messages."""

    def __init__(self, output):
        self.output = output
        self.published: list[tuple] = []
        self.messages: list[str] = []

    def __call__(self, pairs):
        for output, payload in pairs:
            if output is not self.output:
                continue
            if isinstance(payload, WsFrame):
                self.published.append((payload.json_text, payload.binary))
            elif isinstance(payload, (WsMessage, WsChannels)):
                self.messages.append(payload.text)


def test_ws_frames_of_many_streams_equal_per_stream_encoding(model):
    """One frames message per tick, streams in order, each frame as encode_json_frame makes it,
    across banks and rig mappings (the runner hands blocks over)."""
    other = model.replace(rest_pose=np.full(model.n_channels, 0.05))
    ws = WebSocketOutput()
    server = Published(ws)
    collect = CollectingOutput()
    specs = [
        StreamSpec("a", model, outputs=[ws, collect]),
        StreamSpec("b", other, outputs=[ws, collect], retarget="vrm1"),
        StreamSpec("c", model, outputs=[ws, collect]),
        StreamSpec("d", model, outputs=[WebSocketOutput(target="model")]),
    ]
    single = Published(specs[3].outputs[0])
    runner = LiveRunner(specs, t0=0.0)
    for name in "abc":
        runner.handle_text(batch(stream=name), now=0.0)
    run_ticks(runner, 0, 40, sinks=[server, single])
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
    assert json.loads(single.published[-1][0])["type"] == "frame"
    assert [json.loads(m)["type"] for m in single.messages] == ["channels"]  # once, with the first tick
    assert server.messages == []  # several streams: no channels message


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


def test_emit_returns_the_payloads_and_sends_nothing(model):
    """UDP outputs give datagrams to deliver, byte for byte what the wire codecs make;
    streams sharing a rig are VMC-encoded together, the same bytes."""
    vmc = [VmcOutput(port=9), VmcOutput(port=9, bundled=False)]
    vrchat = VRChatOutput(port=9)
    livelink = LiveLinkOutput(port=9)
    collect, collect_vrchat = CollectingOutput(), CollectingOutput(target="vrchat")
    runner = LiveRunner(
        [StreamSpec("a", model, outputs=[vmc[0], vrchat, livelink, collect, collect_vrchat]),
         StreamSpec("b", model, outputs=[vmc[1], collect])],
        t0=0.0,
    )  # fmt: skip
    runner.handle_text(batch(stream="a"), now=0.0)
    pairs = run_ticks(runner, 0, 30)
    frames = {(stream, seq): (t, values) for stream, t, seq, values in collect.frames}
    by_output: dict = {}
    for output, payload in pairs:
        assert isinstance(payload, Datagrams)
        by_output.setdefault(id(output), []).append(payload)
    assert [len(by_output[id(o)]) for o in (*vmc, vrchat, livelink)] == [30] * 4
    first = frames["a", 0][0]
    shift = float(math.ceil(-first)) if first < 0 else 0.0  # whole seconds keep Live Link times >= 0
    for seq in range(30):
        a, b = by_output[id(vmc[0])][seq], by_output[id(vmc[1])][seq]
        assert a == Datagrams("a", encode_blend_frame(ARKIT_NAMES, frames["a", seq][1], max_datagram=vmc[0].max_datagram))
        assert b == Datagrams("b", encode_blend_frame(ARKIT_NAMES, frames["b", seq][1], bundled=False))
        t, values = frames["a", seq]
        expected = LiveLinkEncoder(subject="a", fps=60).encode(values, t=t + shift)
        assert by_output[id(livelink)][seq] == Datagrams("a", [expected])
        _, _, _, rig_values = collect_vrchat.frames[seq]
        encoder = VRChatParameterEncoder(collect_vrchat.names["a"])
        assert by_output[id(vrchat)][seq] == Datagrams("a", encoder.encode(rig_values))
    assert runner.counters["output_errors"] == 0


def test_failures_reported_by_the_driver_are_counted_and_logged_once(model, caplog):
    out = CollectingOutput()
    runner = LiveRunner([StreamSpec("main", model, outputs=[out])], t0=0.0)
    with caplog.at_level("ERROR"):
        for _ in range(3):
            runner.output_failed(out, OSError("gone"))
    assert runner.stats()["counters"]["output_errors"] == 3
    assert sum("collect output failed" in r.getMessage() for r in caplog.records) == 1


def test_stats_merge_the_transport_counters_of_each_output(model):
    out = CollectingOutput()
    runner = LiveRunner([StreamSpec("main", model, outputs=[out])], t0=0.0)
    assert runner.stats()["outputs"] == [{"kind": "collect"}]
    runner.transport_stats = lambda output: {"sent": 7} if output is out else {}
    assert runner.stats()["outputs"] == [{"kind": "collect", "sent": 7}]



# --- audio to recognise (pcm messages) ---------------------------------------------


def _pcm_text(samples, *, rate=16000, stream=None, id=None, end=False, fmt="s16le", t=None):
    import base64

    if fmt == "s16le":
        raw = np.clip(np.rint(np.asarray(samples) * 32768), -32768, 32767).astype("<i2").tobytes()
    else:
        raw = np.asarray(samples, "<f4").tobytes()
    body = {"type": "pcm", "rate": rate, "format": fmt, "data": base64.b64encode(raw).decode(), "end": end}
    for key, value in (("stream", stream), ("id", id), ("t", t)):
        if value is not None:
            body[key] = value
    return json.dumps(body)


class _CountingRecognizer:
    """Stands in for the phone recogniser (unit tests of the runner's audio path)."""

    made: list = []

    def __init__(self, rate, t0):
        self.rate, self.t0, self.fed, self.finished = rate, t0, 0, False
        _CountingRecognizer.made.append(self)

    def feed(self, samples):
        self.fed += len(samples)
        start = self.t0 + (self.fed - len(samples)) / self.rate
        return [PhonemeEvent("AA" if int(start * 10) % 2 else "M", start, None)]

    def finish(self):
        self.finished = True
        return [PhonemeEvent("sil", self.t0 + self.fed / self.rate, None)]


@pytest.fixture
def counting():
    _CountingRecognizer.made = []
    return _CountingRecognizer


@pytest.mark.data
def test_grid_audio_as_pcm_moves_the_mouth_like_the_listener(grid_dir):
    from dam_live.io.wav import read_wav
    from dam_live.model import load_audio_model

    samples, rate = read_wav(grid_dir / "bbaf3s.wav")
    collect = CollectingOutput()
    runner = LiveRunner([StreamSpec("main", load_audio_model(), outputs=[collect])], t0=0.0)
    replies, step, now, k = [], 320, 0.0, 0
    ticks = []
    while k < samples.size or now < samples.size / rate + 0.6:
        if k < samples.size:
            now = (k + step) / rate  # the chunk has just been recorded
            replies += runner.handle_text(_pcm_text(samples[k : k + step], id=k), now=now, client="mic")
            k += step
        else:
            now += 0.02
        while (result := runner.step(now)) is not None:
            runner.emit(result)
            ticks.append(result)
    acks = [json.loads(r) for r in replies]
    assert all(a["type"] == "ack" and a["of"] == "pcm" for a in acks)
    assert sum(a["events"] for a in acks) == runner.counters["events"] >= 10
    assert runner.counters["audio_seconds"] == pytest.approx(samples.size / rate)
    jaw = np.array([w["JawOpen"] for w in collect.weights()])
    times = np.array([t for _, t, _, _ in collect.frames])
    assert jaw[(times > 0.6) & (times < 2.0)].mean() > jaw[times < 0.4].mean() + 0.05


def test_pcm_rate_limit_is_charged_before_decoding(model, counting):
    runner = LiveRunner([StreamSpec("main", model, outputs=[])], t0=0.0, recognizer_factory=counting,
                        audio_rate=1.0, audio_burst=2.0)  # fmt: skip
    second = np.zeros(16000)
    assert runner.handle_text(_pcm_text(second), now=1.0, client="a") == []
    assert runner.handle_text(_pcm_text(second), now=1.0, client="a") == []
    flood = runner.handle_text(_pcm_text(second), now=1.0, client="a")
    assert json.loads(flood[0])["code"] == "rate_limited"
    assert counting.made[0].fed == 32000  # the refused second was never decoded
    assert runner.handle_text(_pcm_text(second, stream=None), now=1.0, client="b") == []  # own bucket


def test_bad_samples_busy_and_unavailable_are_answered(counting):
    from dam_live.errors import AudioError

    model = handset_model()
    streams = [StreamSpec("a", model, outputs=[]), StreamSpec("b", model, outputs=[])]
    runner = LiveRunner(streams, t0=0.0, recognizer_factory=counting, max_audio_streams=1)
    nan = runner.handle_text(_pcm_text([0.0, float("nan")], fmt="f32le", stream="a"), now=1.0)
    assert json.loads(nan[0])["code"] == "bad_audio" and "NaN" in json.loads(nan[0])["message"]
    assert runner.handle_text(_pcm_text(np.zeros(320), stream="a", fmt="f32le"), now=1.0) == []  # the stream goes on
    busy = runner.handle_text(_pcm_text(np.zeros(320), stream="b"), now=1.0)
    assert json.loads(busy[0])["code"] == "busy"
    assert runner.handle_text(_pcm_text(np.zeros(320), stream="a", end=True, fmt="f32le"), now=1.02) == []
    assert counting.made[0].finished
    assert runner.handle_text(_pcm_text(np.zeros(320), stream="b"), now=1.04) == []  # a slot again

    def unavailable(rate, t0):
        raise AudioError("phone recognition needs pocketsphinx 5")

    bare = LiveRunner([StreamSpec("main", model, outputs=[])], t0=0.0, recognizer_factory=unavailable)
    reply = json.loads(bare.handle_text(_pcm_text(np.zeros(320)), now=1.0)[0])
    assert reply["code"] == "audio_unavailable" and "pocketsphinx" in reply["message"]


def test_audio_is_placed_on_the_stream_clock_and_restarts_after_an_interrupt(counting):
    runner = LiveRunner([StreamSpec("main", handset_model(), outputs=[])], t0=10.0, recognizer_factory=counting)
    runner.handle_text(_pcm_text(np.zeros(1600)), now=12.0)  # 0.1 s that ends now: starts at stream time 1.9
    assert counting.made[0].t0 == pytest.approx(1.9)
    runner.handle_text(_pcm_text(np.zeros(1600)), now=12.1)
    assert len(counting.made) == 1 and counting.made[0].fed == 3200  # the same audio stream goes on
    runner.handle_text('{"type": "interrupt"}', now=12.2)
    runner.handle_text(_pcm_text(np.zeros(1600)), now=12.5)
    assert len(counting.made) == 2 and counting.made[1].t0 == pytest.approx(2.4)
    runner.handle_text(_pcm_text(np.zeros(480), rate=48000), now=12.51)  # another rate: another audio stream
    assert len(counting.made) == 3 and counting.made[1].finished and counting.made[2].rate == 48000
    explicit = LiveRunner([StreamSpec("main", handset_model(), outputs=[])], t0=0.0, recognizer_factory=counting)
    explicit.handle_text('{"type": "utterance", "start": 3.0}', now=1.0)
    explicit.handle_text(_pcm_text(np.zeros(160), t=0.5), now=1.0)
    assert counting.made[3].t0 == pytest.approx(3.5)  # utterance-relative, like event times


class _RecordingAligner:
    """Stands in for the ChunkAligner: records what it is asked to align."""

    def __init__(self):
        self.calls = []

    def align_chunk(self, samples, rate, text, *, start=0.0):
        self.calls.append((len(samples), rate, text, start))
        duration = len(samples) / rate
        return [PhonemeEvent("M", start, start + duration / 2), PhonemeEvent("AA", start + duration / 2, start + duration)], "aligned"


def test_pcm_with_text_is_buffered_and_aligned_at_its_end(counting):
    aligner = _RecordingAligner()
    runner = LiveRunner([StreamSpec("main", handset_model(), outputs=[])], t0=0.0, recognizer_factory=counting,
                        aligner_factory=lambda: aligner)  # fmt: skip
    half = np.zeros(8000)
    first = json.loads(_pcm_text(half, t=2.0))
    first["text"] = "hello"
    assert runner.handle_text(json.dumps(first), now=1.0) == []
    second = json.loads(_pcm_text(half, id="s", end=True))
    second["text"] = "world"
    (ack,) = runner.handle_text(json.dumps(second), now=1.5)
    assert json.loads(ack)["events"] == 2
    assert aligner.calls == [(16000, 16000, "hello world", 2.0)] and counting.made == []  # aligned, not recognised
    assert runner.counters["audio_aligned"] == 1 and runner.counters["events"] == 2
    # A text segment may not grow past the alignment limit: refused, buffer dropped.
    long = json.loads(_pcm_text(np.zeros(8000 * 3), rate=8000, t=5.0))  # 3 s at 8 kHz: 48 KB
    long["text"] = "a long sentence"
    assert runner.handle_text(json.dumps(long), now=2.0) == []
    assert runner.handle_text(_pcm_text(np.zeros(8000 * 3), rate=8000), now=2.0) == []  # 6 s: the limit
    (refused,) = runner.handle_text(_pcm_text(np.zeros(800), rate=8000), now=2.0)
    assert json.loads(refused)["code"] == "bad_audio" and "send end sooner" in json.loads(refused)["message"]


def test_a_batch_over_the_event_budget_is_refused_before_it_is_parsed(model, monkeypatch):
    import dam_live.live.runner as runner_module

    parsed = []
    real = runner_module.wire_messages.parse_message
    monkeypatch.setattr(runner_module.wire_messages, "parse_message", lambda *a, **k: parsed.append(1) or real(*a, **k))
    runner = LiveRunner([StreamSpec("main", model, outputs=[])], t0=0.0, events_per_second=10, event_burst=20)
    events = [("AA", 0.1 * i, 0.1 * i + 0.05) for i in range(15)]
    assert runner.handle_text(batch(events), now=0.0, client="a") == []
    assert len(parsed) == 1 and runner.counters["events"] == 15  # charged once: before parsing, not again after
    (reply,) = runner.handle_text(batch(events, offset=2.0), now=0.0, client="a")
    assert json.loads(reply)["code"] == "rate_limited"
    assert len(parsed) == 1  # the refused batch was never parsed
    assert runner.handle_text(batch(events[:5], offset=2.0), now=0.0, client="a") == []  # 5 fit the rest


def test_a_stream_with_its_own_token_takes_only_messages_that_carry_it(model):
    streams = [StreamSpec("alice", model, outputs=[], token="alice-secret"), StreamSpec("bob", model, outputs=[])]
    runner = LiveRunner(streams, t0=0.0)
    word = json.loads(batch(stream="alice"))
    for text in (json.dumps(word), json.dumps({**word, "token": "bob-guess!"}),
                 '{"type": "interrupt", "stream": "alice"}', '{"type": "offset", "stream": "alice", "seconds": 5}',
                 '{"type": "utterance", "stream": "alice"}'):  # fmt: skip
        (reply,) = runner.handle_text(text, now=0.0, client="mallory")
        assert json.loads(reply)["code"] == "forbidden", text
    assert runner.counters["events"] == 0 and runner.counters["interrupts"] == 0
    assert runner.by_name["alice"].offset == 0.0
    assert runner.handle_text(json.dumps({**word, "token": "alice-secret"}), now=0.0, client="alice") == []
    assert runner.counters["events"] == len(WORD)
    assert runner.handle_text(batch(stream="bob"), now=0.0, client="anyone") == []  # no token of its own
    # The first stream is the default: a message naming none is checked all the same.
    (reply,) = runner.handle_text('{"type": "interrupt"}', now=0.1, client="mallory")
    assert json.loads(reply)["code"] == "forbidden"


def test_a_connection_s_stream_takes_the_messages_that_name_none(model):
    alice, bob = CollectingOutput(target="model"), CollectingOutput(target="model")
    runner = LiveRunner([StreamSpec("alice", model, outputs=[alice]), StreamSpec("bob", model, outputs=[bob])],
                        t0=0.0, lookahead=0.1)
    replies = runner.handle_text(batch(id=1), now=0.0, stream="bob")  # from a client of ?stream=bob
    assert json.loads(replies[0])["stream"] == "bob"
    replies = runner.handle_text(batch(stream="alice", id=2, offset=1.0), now=0.0, stream="bob")
    assert json.loads(replies[0])["stream"] == "alice"  # a message's own "stream" wins
    assert json.loads(runner.handle_text(batch(id=3), now=0.0, stream="carol")[0])["code"] == "unknown_stream"


def test_speaking_lists_the_streams_with_speech_still_to_show(model):
    runner = LiveRunner([StreamSpec("alice", model), StreamSpec("bob", model)], t0=0.0, lookahead=0.1)
    assert runner.speaking(0.0) == []
    runner.handle_text(batch(stream="bob"), now=0.0)  # ends at 0.46 s
    assert runner.speaking(0.3) == ["bob"]
    # the frame shown at clock time T is of T - 0.1 (the lookahead); the lips settle for SETTLE_SECONDS
    assert runner.speaking(0.46 + 0.1 + SETTLE_SECONDS - 0.01) == ["bob"]
    assert runner.speaking(0.46 + 0.1 + SETTLE_SECONDS + 0.01) == []
    runner.handle_text(json.dumps({"phoneme": "AA", "start": 2.0, "stream": "alice"}), now=1.9)  # onset only: open
    assert runner.speaking(5.0) == ["alice"]
    runner.handle_text(json.dumps({"type": "end", "stream": "alice", "t": 2.3}), now=2.0)
    assert runner.speaking(2.3 + 0.1 + SETTLE_SECONDS + 0.01) == []
