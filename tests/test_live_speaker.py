"""The Speaker (``dam-live say`` without the command line) on a ManualClock, no sockets."""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass

import numpy as np
import pytest

from dam_live.events import PhonemeEvent
from dam_live.live.clock import ManualClock
from dam_live.live.outputs import CollectingOutput, ConsoleOutput, WebSocketOutput
from dam_live.live.runner import LiveRunner, StreamSpec
from dam_live.live.server import LiveServer
from dam_live.live.speaker import Speaker
from dam_live.train.handset import handset_model
from live_doubles import FPS, RecordingServer, forbid_sockets

T0 = 100.0


@pytest.fixture(autouse=True)
def no_sockets(monkeypatch):
    """Opening a socket fails the test; wrapping an existing one (the event loop's self-pipe) is allowed."""
    forbid_sockets(monkeypatch, "the speaker", allow_wrapping=True)


@pytest.fixture(scope="module")
def model():
    return handset_model()


@dataclass
class Speech:
    events: list
    pcm: np.ndarray
    sample_rate: int
    duration: float


def speech(seconds: float = 1.0) -> Speech:
    """Open vowels, 0.1 s each, and one second of 8 kHz audio per second."""
    n = int(round(seconds * 10))
    events = [PhonemeEvent("AA" if k % 2 else "M", k / 10, (k + 1) / 10) for k in range(n)]
    return Speech(events, np.arange(int(8000 * seconds), dtype=np.int16), 8000, seconds)


class Rig:
    """A runner, a LiveServer with a RecordingServer and a Speaker, all on one ManualClock."""

    def __init__(self, model, utterance: Speech, *, ws: RecordingServer | None = None, **options):
        self.clock = ManualClock(T0)
        self.log: list[str] = []
        self.played: list[float] = []
        self.stopped_playback = 0
        self.speaker = Speaker(
            utterance, clock=self.clock, log=self.log.append,
            play=lambda pcm, rate: self.played.append(self.clock.now()), stop_playback=self.stop_playback, **options,
        )  # fmt: skip
        self.collect = CollectingOutput()
        outputs = [WebSocketOutput(), self.collect, *self.speaker.outputs]
        self.runner = LiveRunner([StreamSpec("say", model, outputs=outputs)], t0=self.clock.now())
        self.ws = ws
        self.server = LiveServer(self.runner, clock=self.clock, ws=ws)
        self.events_at: list[tuple[float, int]] = []  # (stream time, events accepted so far)

    def stop_playback(self):
        self.stopped_playback += 1

    async def drive(self, task, *, seconds: float = 10.0, at=None) -> None:
        """Move the clock a frame at a time until *task* is done; *at(stream_time)* is called every frame."""
        for k in range(1, int(seconds * FPS)):
            for _ in range(20):  # let every waiter on the clock run
                await asyncio.sleep(0)
            if task.done():
                return
            t = self.runner.stream_time(self.clock.now())
            self.events_at.append((t, self.runner.counters["events"]))
            if at is not None:
                at(t)
            self.clock.set(T0 + k / FPS)  # computed, not accumulated: each tick's due time exactly
        raise AssertionError("the speaker did not finish")

    def run(self, *, wait_client: float = 0.0, at=None) -> bool:
        async def scenario():
            task = asyncio.ensure_future(self.speaker.run(self.server, wait_client=wait_client))
            await self.drive(task, at=at)
            return task.result()

        return asyncio.run(scenario())

    def jaw(self) -> np.ndarray:
        return np.array([w["JawOpen"] for w in self.collect.weights()])


def test_phonemes_stream_ahead_and_the_audio_is_synced(model):
    utterance = speech(1.0)
    rig = Rig(model, utterance, ws=RecordingServer(), ws_audio=True, local_audio=True, horizon=0.5)
    assert rig.run() is True
    speaker, runner = rig.speaker, rig.runner
    assert speaker.start == pytest.approx(0.05) and not speaker.interrupted
    assert rig.log[:2] == ["frames on ws://fake/", "utterance starts at stream time 0.050000 s"]
    # Streamed, not dumped: at the start, the events up to start + horizon only.
    first_t, first_count = rig.events_at[0]
    assert first_count == sum(e.start <= first_t - 0.05 + 0.5 for e in utterance.events) < len(utterance.events)
    for t, count in rig.events_at:
        assert count == min(len(utterance.events), sum(e.start <= t - 0.05 + 0.5 for e in utterance.events))
    assert runner.counters["events"] == len(utterance.events)
    # The WebSocket audio is heard with the frame of utterance time 0; the local sound
    # starts when that frame leaves the server (a lookahead later).
    kinds = [json.loads(m)["type"] for m in rig.ws.messages]
    assert kinds == ["channels", "audio"]
    audio = json.loads(rig.ws.messages[1])
    assert audio["t"] == pytest.approx(0.05) and audio["rate"] == 8000
    (played,) = rig.played
    assert played - T0 == pytest.approx(0.05 + runner.lookahead, abs=1 / FPS + 1e-9)
    assert played - T0 >= 0.05 + runner.lookahead - 1e-9
    # It runs until the mouth has closed after the last phoneme, then closes the server.
    end = 0.05 + 1.0 + runner.lookahead + speaker.tail
    assert runner.stream_time(rig.clock.now()) == pytest.approx(end, abs=2 / FPS)
    assert rig.ws.started and rig.ws.stopped
    assert rig.jaw().max() > 0.3 and rig.stopped_playback == 0


def test_ctrl_c_is_a_barge_in_then_the_server_stops(model):
    rig = Rig(model, speech(3.0), ws=RecordingServer(), ws_audio=True, local_audio=True)
    signalled = []

    def at(t):
        if t >= 0.6 and not signalled:
            signalled.append(rig.clock.now())
            rig.speaker.signal()

    assert rig.run(at=at) is True
    speaker, runner = rig.speaker, rig.runner
    assert speaker.interrupted and speaker.by_signal and "interrupted" in rig.log
    assert rig.stopped_playback == 1
    # No phonemes after the barge-in, and the mouth faded to rest before the server stopped.
    accepted = runner.counters["events"]
    assert all(count <= accepted for _, count in rig.events_at) and accepted < len(speaker.speech.events)
    assert rig.jaw()[-1] < 1e-3
    stopped_after = rig.clock.now() - signalled[0]
    assert stopped_after == pytest.approx(runner.lookahead + speaker.settle, abs=2 / FPS)
    stops = [m for m in rig.ws.messages if json.loads(m)["type"] == "audio_stop"]
    assert stops == ['{"type":"audio_stop","stream":"say"}']


def test_a_second_ctrl_c_stops_at_once(model):
    rig = Rig(model, speech(3.0))
    signalled = []

    def at(t):
        if t >= 0.6 and not signalled:
            signalled.append(rig.clock.now())
            rig.speaker.signal()
            rig.speaker.signal()

    assert rig.run(at=at) is True
    assert rig.clock.now() - signalled[0] <= 2 / FPS


def test_a_clients_interrupt_is_a_barge_in_too(model):
    rig = Rig(model, speech(3.0))

    def at(t):
        if t >= 0.5 and not rig.speaker.interrupted:
            rig.server.handle('{"type":"interrupt"}', "ws:1")

    assert rig.run(at=at) is True
    assert rig.speaker.interrupted and not rig.speaker.by_signal
    assert rig.speaker.barge_in.stats() == {"interrupts": 1}


def test_waits_for_a_client_then_speaks_anyway(model):
    rig = Rig(model, speech(0.5), ws=RecordingServer(formats=()))
    assert rig.run(wait_client=0.5) is True
    assert rig.log[:3] == ["frames on ws://fake/", "no client connected; speaking anyway",
                           f"utterance starts at stream time {rig.speaker.start:.6f} s"]  # fmt: skip
    assert rig.speaker.start == pytest.approx(0.5 + 0.05, abs=2 / FPS)


def test_a_barge_in_while_waiting_for_a_client_says_nothing(model):
    rig = Rig(model, speech(0.5), ws=RecordingServer(formats=()))

    def at(t):
        if t >= 0.2 and not rig.speaker.interrupted:
            rig.speaker.signal()

    assert rig.run(wait_client=5.0, at=at) is False
    assert rig.speaker.start is None and rig.runner.counters["events"] == 0
    assert rig.ws.stopped


def test_show_adds_a_console_output(model):
    speaker = Speaker(speech(0.5), clock=ManualClock(), show=True)
    assert type(speaker.outputs[0]) is ConsoleOutput and speaker.outputs[1] is speaker.barge_in
    assert Speaker(speech(0.5), clock=ManualClock()).outputs[0].kind == "say"  # only the barge-in hook
