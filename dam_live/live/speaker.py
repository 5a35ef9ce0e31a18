"""Speaking one utterance live: what ``dam-live say`` does, without the command line.

A :class:`Speaker` drives a :class:`~dam_live.live.server.LiveServer` for
one utterance whose phonemes and audio are known in advance (a TTS
result):

- it starts the utterance a little after now (*lead*) and streams the
  phonemes to the runner as the clock advances, *horizon* seconds ahead
  (not all at once, like a live TTS would);
- it syncs the audio: to the WebSocket clients as ``audio`` messages timed
  to the frames (heard with the frame of utterance time 0), and/or played
  locally when that frame leaves the server (after the lookahead);
- it handles barge-in: an interrupt (a client's, or :meth:`Speaker.signal`
  for Ctrl-C) stops the phonemes and the local sound, the mouth fades to
  rest, clients get ``audio_stop``, and the server stops *settle* seconds
  after the fade has reached the mouth; a second :meth:`Speaker.signal`
  stops at once.

Everything waits on the server's clock, so a test drives it tick by tick
with a :class:`~dam_live.live.clock.ManualClock` and no socket.

Call order::

    speaker = Speaker(speech, clock=clock, ws_audio=True)
    server = build_server(config, clock=clock, outputs={"say": speaker.outputs})
    loop.add_signal_handler(signal.SIGINT, speaker.signal)   # optional
    spoke = await speaker.run(server, wait_client=10.0)       # starts and closes the server
"""

from __future__ import annotations

import asyncio
from collections import deque
from typing import Any, Callable, Sequence

import numpy as np

from ..wire.messages import InterruptMessage, PhonemesMessage, UtteranceMessage
from .clock import Clock
from .outputs import ConsoleOutput

__all__ = ["Speaker"]


class _BargeIn:
    """An output that only listens: the runner calls ``interrupt`` on every
    barge-in of the stream (a client's interrupt, or a new utterance)."""

    kind = "say"
    target = None

    def __init__(self, on_interrupt: Callable[[], None]) -> None:
        self.on_interrupt = on_interrupt
        self.count = 0

    def bind(self, stream: str, names: Sequence[str]) -> None:
        pass

    def send(self, stream: str, t: float, seq: int, values: np.ndarray) -> None:
        return None

    def flush(self) -> Sequence[Any]:
        return ()

    def interrupt(self, stream: str, t: float) -> None:
        self.count += 1
        self.on_interrupt()

    def stats(self) -> dict:
        return {"interrupts": self.count}


class Speaker:
    """Speaks one utterance through a LiveServer in real time.

    Parameters
    ----------
    speech : object
        With ``events`` (PhonemeEvents, seconds from the audio start, in
        order), ``pcm`` (int16 samples), ``sample_rate`` (Hz) and
        ``duration`` (seconds), e.g. :class:`dam_live.sources.espeak.Speech`.
    clock : Clock
        The server's clock.
    stream : str, default "say"
        The stream that speaks.
    show : bool, default False
        Add a :class:`~dam_live.live.outputs.ConsoleOutput` (bars on stdout).
    local_audio : bool, default False
        Play the audio locally with *play* when the first frame is due.
    ws_audio : bool, default False
        Send the audio to the WebSocket clients.
    play : callable, optional
        ``play(pcm, sample_rate)``, non-blocking (e.g.
        :func:`dam_live.sources.espeak.play_pcm`).
    stop_playback : callable, optional
        Stops what *play* started (barge-in).
    lead : float, default 0.05
        Seconds from now to the utterance start (stream clock).
    horizon : float, default 1.0
        Seconds of phonemes sent ahead.
    tail : float, default 0.3
        Seconds the server runs after the last phoneme's frame (the mouth closing).
    settle : float, default 0.25
        Seconds the server runs after a barge-in has reached the mouth.
    log : callable, optional
        ``log(text)`` for progress lines ("frames on ...", "utterance
        starts at ...", error replies).

    Attributes
    ----------
    outputs : list
        Add them to the stream (:func:`~dam_live.live.server.build_server`'s
        *outputs*) before the runner is built.
    start : float or None
        The utterance start, stream clock seconds.
    interrupted, by_signal : bool
        A barge-in happened; it came from :meth:`signal`.
    """

    def __init__(
        self,
        speech: Any,
        *,
        clock: Clock,
        stream: str = "say",
        show: bool = False,
        local_audio: bool = False,
        ws_audio: bool = False,
        play: Callable[[np.ndarray, int], Any] | None = None,
        stop_playback: Callable[[], Any] | None = None,
        lead: float = 0.05,
        horizon: float = 1.0,
        tail: float = 0.3,
        settle: float = 0.25,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.speech = speech
        self.clock = clock
        self.stream = stream
        self.local_audio = local_audio and play is not None
        self.ws_audio = ws_audio
        self._play = play
        self._stop_playback = stop_playback
        self.lead, self.horizon, self.tail, self.settle = lead, horizon, tail, settle
        self._log = log or (lambda text: None)
        self.console = ConsoleOutput(speech.events) if show else None
        self.barge_in = _BargeIn(self._barged_in)
        self.outputs = ([self.console] if self.console is not None else []) + [self.barge_in]
        self.server: Any = None
        self.start: float | None = None
        self.interrupted = False
        self.by_signal = False
        self._pending: deque = deque()
        self._playing: asyncio.Future | None = None
        self._tasks: list[asyncio.Future] = []

    async def run(self, server: Any, *, wait_client: float = 0.0) -> bool:
        """Start *server*, speak, run it until the utterance is over (or a
        barge-in has faded), close it.

        With a WebSocket server and *wait_client* > 0, waits up to that many
        seconds for a client first.

        Returns
        -------
        bool
            False if a barge-in came before the utterance started.
        """
        self.server = server
        runner, clock = server.runner, self.clock
        await server.start()
        try:
            ws = server.ws
            if ws is not None:
                self._log(f"frames on {ws.url}")
                if wait_client > 0:
                    deadline = clock.now() + wait_client
                    while not ws.formats_in_use() and not self.interrupted and clock.now() < deadline:
                        await clock.sleep_until(min(deadline, clock.now() + 0.05))
                    if not ws.formats_in_use() and not self.interrupted:
                        self._log("no client connected; speaking anyway")
            if self.interrupted:
                return False
            # Utterance time 0 is *lead* from now on the stream clock; its
            # frame leaves lookahead later, which is when the audio must start.
            start = self.start = runner.stream_time(clock.now()) + self.lead
            runner.handle_message(UtteranceMessage(self.stream, start), now=clock.now(), client="say")
            self._log(f"utterance starts at stream time {start:.6f} s")
            if self.console is not None:
                self.console.start = start
            events = self.speech.events
            self._pending.extend(events)
            self._feed()
            if self.ws_audio:
                # Heard when the frame of utterance time 0 (frame time = start) shows.
                server.send_audio(self.stream, self.speech.pcm, t=start, rate=self.speech.sample_rate)
            if self.local_audio:
                self._playing = asyncio.ensure_future(self._play_at(runner.t0 + start + runner.lookahead))
                self._tasks.append(self._playing)
            # The events end with a silence past the audio (the mouth closing).
            end = start + max(self.speech.duration, events[-1].end) + runner.lookahead + self.tail
            server.on_tick = lambda result: self._feed()
            await server.run(until=lambda: runner.stream_time(clock.now()) >= end)
            return True
        finally:
            for task in self._tasks:
                task.cancel()
            await server.close()

    def signal(self) -> None:
        """Ctrl-C: the first is a barge-in, a second stops at once."""
        if self.interrupted:
            if self.server is not None:
                self.server.stop()
            return
        self._log("interrupted")
        self.by_signal = True
        if self.server is not None:
            self.server.runner.handle_message(InterruptMessage(self.stream, None), now=self.clock.now(),
                                              client="say")
        self._barged_in()  # also when the interrupt could not reach the runner

    def _barged_in(self) -> None:
        # No more phonemes, no more sound; stop once the mouth has faded to
        # rest and clients have had their audio_stop.
        if self.interrupted:
            return
        self.interrupted = True
        self._pending.clear()
        if self._playing is not None:
            self._playing.cancel()
        if self.local_audio and self._stop_playback is not None:
            self._stop_playback()
        if self.server is not None:
            deadline = self.clock.now() + self.server.runner.lookahead + self.settle
            self._tasks.append(asyncio.ensure_future(self._stop_at(deadline)))

    def _feed(self) -> None:
        runner, clock = self.server.runner, self.clock
        ahead = runner.stream_time(clock.now()) - self.start + self.horizon
        pending = self._pending
        batch = []
        while pending and pending[0].start <= ahead:
            batch.append(pending.popleft())
        if batch:
            replies = runner.handle_message(PhonemesMessage(self.stream, tuple(batch)), now=clock.now(), client="say")
            for reply in replies:
                self._log(reply)

    async def _play_at(self, deadline: float) -> None:
        await self.clock.sleep_until(deadline)
        self._play(self.speech.pcm, self.speech.sample_rate)

    async def _stop_at(self, deadline: float) -> None:
        await self.clock.sleep_until(deadline)
        self.server.stop()
