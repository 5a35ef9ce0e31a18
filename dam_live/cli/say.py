"""``dam-live say``: speak text with espeak-ng and drive an avatar in real time."""

from __future__ import annotations

import argparse
import sys

__all__ = ["register", "run"]

_DESCRIPTION = """\
Speak TEXT with the offline espeak-ng voice and drive every output named,
in real time, from its phoneme timing. With no output named, frames are
shown on stdout. --wav saves the speech.

Where the audio goes (--audio): "local" plays it on this machine's sound
device (when there is one); "ws" sends it to the WebSocket clients as
"audio" messages timed to the frames (the browser client plays them in
step with the face); "both"; "none". The default, "auto", is "ws" with --ws
and "local" without. Ctrl-C (or an interrupt message from a client) is a
barge-in: the mouth fades to rest, clients get "audio_stop", and say exits
(a second Ctrl-C exits at once).

examples:
  dam-live say "Hello there"
  dam-live say "Hello there" --vmc 127.0.0.1:39540
  dam-live say "Hello there" --ws 127.0.0.1:8765 --wait-client 10
  dam-live say "Hello there" --ws 127.0.0.1:8765 --audio local
  dam-live say "Hello there" --no-audio --wav hello.wav
"""

#: --audio choices.
AUDIO_CHOICES = ("auto", "local", "ws", "both", "none")

_SHOWN = ("JawOpen", "MouthClose", "MouthFunnel", "MouthPucker")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "say",
        help="speak text with espeak-ng and lip-sync it live (VMC, VRChat, Live Link, WebSocket)",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("text", metavar="TEXT", help="what to say")
    parser.add_argument("--wav", metavar="FILE", help="also write the speech to this WAV file")
    parser.add_argument("--vmc", metavar="HOST:PORT", help="send VMC blend shapes here")
    parser.add_argument("--vmc-unbundled", action="store_true", help="one datagram per VMC message (VNyan)")
    parser.add_argument("--vrchat", metavar="HOST:PORT", help="send VRChat avatar parameters here")
    parser.add_argument("--livelink", metavar="HOST:PORT", help="send Live Link Face packets here")
    parser.add_argument("--ws", metavar="HOST:PORT", help="serve frames on a WebSocket (port 0: any free port)")
    parser.add_argument("--token", help="shared secret for WebSocket clients")
    parser.add_argument(
        "--wait-client", type=float, default=0.0, metavar="S",
        help="with --ws, wait up to S seconds for a client before speaking",
    )
    parser.add_argument("--fps", type=float, default=60.0, help="frames per second (default: 60)")
    parser.add_argument(
        "--audio", choices=AUDIO_CHOICES, default="auto",
        help='where the speech is heard: "local" sound device, "ws" clients, "both" or "none" '
             '(default "auto": ws with --ws, else local)',
    )
    parser.add_argument("--no-audio", action="store_true", help="no audio anywhere (same as --audio none)")
    parser.add_argument("--voice", default="en-us", help='espeak-ng voice (default: "en-us")')
    parser.add_argument("--rate", type=int, metavar="WPM", help="speaking rate, words per minute (80-450)")
    parser.add_argument("--model", metavar="FILE", help="model file (default: the embedded model)")
    parser.add_argument("--retarget", default="arkit", metavar="PRESET|FILE", help="rig mapping (default: arkit)")
    parser.add_argument(
        "--gain", type=float, default=1.0, metavar="G",
        help="multiply the weights before the clamp (mouth sensitivity; default 1)",
    )
    parser.add_argument(
        "--lookahead", type=float, default=0.1, metavar="S",
        help="seconds the phonemes are known before the mouth shows them (default: 0.1)",
    )
    parser.add_argument("--quiet", action="store_true", help="no frame display on stdout")
    parser.set_defaults(handler=run)


class _PrintOutput:
    """Shows a few channels as bars on stdout (for a first run with no avatar)."""

    kind = "print"
    target = None

    def __init__(self, events, *, every: int = 3, out=None) -> None:
        self.events = events
        self.every = every
        self.out = out or sys.stdout
        self.index: list[int] = []
        self.count = 0
        self.start = 0.0  # utterance start on the stream clock

    def bind(self, stream, names) -> None:
        self.index = [names.index(n) for n in _SHOWN if n in names]
        self.names = [names[i] for i in self.index]

    def _phoneme(self, t: float) -> str:
        for event in self.events:
            if event.start <= t < (event.end if event.end is not None else event.start + 0.1):
                return event.phoneme
        return "-"

    def send(self, stream, t, seq, values) -> None:
        self.count += 1
        if self.count % self.every:
            return
        bars = "  ".join(f"{n} {'#' * int(round(values[i] * 20)):<20s} {values[i]:.2f}" for n, i in zip(self.names, self.index))
        t -= self.start
        self.out.write(f"t={t:6.2f}s {self._phoneme(t):>3s}  {bars}\n")

    def flush(self) -> None:
        try:
            self.out.flush()
        except (OSError, ValueError):
            pass

    def stats(self) -> dict:
        return {"frames": self.count}

    def close(self) -> None:
        pass


class _BargeIn:
    """Told of every barge-in on the stream (the runner calls ``interrupt``
    on outputs that have it): Ctrl-C, or an interrupt message from a client."""

    kind = "say"
    target = None

    def __init__(self, on_interrupt) -> None:
        self.on_interrupt = on_interrupt
        self.count = 0

    def bind(self, stream, names) -> None:
        pass

    def send(self, stream, t, seq, values) -> None:
        pass

    def flush(self) -> None:
        pass

    def interrupt(self, stream, t) -> None:
        self.count += 1
        self.on_interrupt()

    def stats(self) -> dict:
        return {"interrupts": self.count}

    def close(self) -> None:
        pass


def audio_destinations(choice: str, *, ws: bool) -> tuple[bool, bool]:
    """(play locally, send to WebSocket clients) for an --audio choice."""
    if choice == "auto":
        choice = "ws" if ws else "local"
    if choice == "ws" and not ws:
        from ..errors import ConfigError

        raise ConfigError("--audio ws needs --ws HOST:PORT")
    return choice in ("local", "both"), choice in ("ws", "both") and ws


def run(args: argparse.Namespace) -> int:
    import asyncio

    from ..errors import ConfigError
    from ..sources.espeak import audio_output_available, speak, write_wav

    if not args.fps > 0:
        raise ConfigError(f"--fps must be positive, got {args.fps!r}")
    if not args.lookahead >= 0:
        raise ConfigError(f"--lookahead must be >= 0, got {args.lookahead!r}")
    local_audio, ws_audio = audio_destinations("none" if args.no_audio else args.audio, ws=bool(args.ws))
    speech = speak(args.text, voice=args.voice, rate=args.rate)  # before the heavy imports: errors come fast

    from .. import kernels
    from ..live.config import DEFAULT_PORTS, build_output, outputs_from_flags, parse_host_port
    from ..live.runner import StreamSpec, WebSocketOutput
    from ..model import load_default_model, load_model
    if args.wav:
        write_wav(args.wav, speech.pcm, speech.sample_rate)
        print(f"dam-live say: wrote {args.wav} ({speech.duration:.2f} s)", file=sys.stderr, flush=True)
    model = load_model(args.model) if args.model else load_default_model()
    outputs = [
        build_output(o, fps=args.fps)
        for o in outputs_from_flags(vmc=args.vmc, vrchat=args.vrchat, livelink=args.livelink,
                                    vmc_bundled=not args.vmc_unbundled)
    ]
    ws_address = parse_host_port(args.ws, default_port=DEFAULT_PORTS["ws"], what="--ws") if args.ws else None
    if ws_address is not None:
        outputs.append(WebSocketOutput())
    if not outputs and not args.quiet:
        outputs.append(_PrintOutput(speech.events))
    if local_audio and not audio_output_available():
        local_audio = False
        print("dam-live say: no audio output available; continuing silently (--audio none hides this)",
              file=sys.stderr, flush=True)
    barge_in = _BargeIn(lambda: None)  # its handler is set once the server runs
    outputs.append(barge_in)
    spec = StreamSpec("say", model, retarget=args.retarget, outputs=outputs, gain=args.gain)
    kernels.warm_up()
    return asyncio.run(_say(args, speech, spec, ws_address, local_audio=local_audio, ws_audio=ws_audio,
                            barge_in=barge_in))


async def _say(args: argparse.Namespace, speech, spec, ws_address, *, local_audio: bool, ws_audio: bool,
               barge_in: _BargeIn) -> int:
    import asyncio
    import signal

    from ..live.clock import MonotonicClock
    from ..live.config import make_frame_server
    from ..sources.espeak import play_pcm, stop_playback
    from ..live.runner import LiveRunner, LiveServer, WebSocketOutput
    from ..wire.messages import InterruptMessage, PhonemesMessage, UtteranceMessage

    clock = MonotonicClock()
    ws = make_frame_server(*ws_address, token=args.token, clock=clock) if ws_address else None
    runner = LiveRunner([spec], t0=clock.now(), fps=args.fps, lookahead=args.lookahead)
    server = LiveServer(runner, clock=clock, ws=ws)
    loop = asyncio.get_running_loop()
    pending: list = []
    state = {"interrupted": False, "signal": False, "playing": None}

    def on_interrupt() -> None:
        # A barge-in: no more phonemes, no more sound; exit once the mouth
        # has faded to rest and clients have had their audio_stop.
        if state["interrupted"]:
            return
        state["interrupted"] = True
        pending.clear()
        if state["playing"] is not None:
            state["playing"].cancel()
        if local_audio:
            stop_playback()
        loop.call_later(runner.lookahead + 0.25, server.stop)

    barge_in.on_interrupt = on_interrupt

    def on_signal() -> None:
        if state["interrupted"]:
            server.stop()  # a second Ctrl-C: at once
            return
        print("dam-live say: interrupted", file=sys.stderr, flush=True)
        state["signal"] = True
        runner.handle_message(InterruptMessage(None, None), now=clock.now(), client="say")
        on_interrupt()  # also when the interrupt could not reach the runner

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_signal)
        except (NotImplementedError, RuntimeError):
            pass
    await server.start()
    try:
        if ws is not None:
            print(f"dam-live say: frames on {ws.url}", file=sys.stderr, flush=True)
            waited = 0.0
            while args.wait_client > 0 and not ws.formats_in_use() and waited < args.wait_client:
                if state["interrupted"]:
                    break
                await asyncio.sleep(0.05)
                waited += 0.05
            if args.wait_client > 0 and not ws.formats_in_use() and not state["interrupted"]:
                print("dam-live say: no client connected; speaking anyway", file=sys.stderr, flush=True)
        if state["interrupted"]:
            return 130 if state["signal"] else 0
        # Utterance time 0 is 50 ms from now on the stream clock; its frame
        # leaves lookahead later, which is when the audio must start.
        start = runner.stream_time(clock.now()) + 0.05
        runner.handle_message(UtteranceMessage(None, start), now=clock.now(), client="say")
        print(f"dam-live say: utterance starts at stream time {start:.6f} s", file=sys.stderr, flush=True)
        for output in spec.outputs:
            if isinstance(output, _PrintOutput):
                output.start = start
        pending.extend(speech.events)
        horizon = 1.0  # seconds of phonemes sent ahead: streamed, not dumped at once

        def feed() -> None:
            ahead = runner.stream_time(clock.now()) - start + horizon
            batch = []
            while pending and pending[0].start <= ahead:
                batch.append(pending.pop(0))
            if batch:
                replies = runner.handle_message(PhonemesMessage(None, tuple(batch)), now=clock.now(), client="say")
                for reply in replies:
                    print(f"dam-live say: {reply}", file=sys.stderr)

        feed()
        if ws_audio:
            # Heard when the frame of utterance time 0 (frame time = start) shows.
            for output in spec.outputs:
                if isinstance(output, WebSocketOutput):
                    output.send_audio(spec.name, speech.pcm, t=start, rate=speech.sample_rate)
        if local_audio:
            delay = max(0.0, start + runner.lookahead - runner.stream_time(clock.now()))
            state["playing"] = loop.call_later(delay, lambda: play_pcm(speech.pcm, speech.sample_rate) and None)
        # The events end with a silence past the audio (the mouth closing).
        end = start + max(speech.duration, speech.events[-1].end) + runner.lookahead + 0.3
        server.on_tick = lambda result: feed()
        await server.run(until=lambda: runner.stream_time(clock.now()) >= end)
    finally:
        await server.close()
    stats = runner.stats()
    print(
        f"dam-live say: {speech.duration:.2f} s of speech, {len(speech.events)} phonemes, "
        f"{stats['clock']['ticks']} frames ({stats['clock']['skipped']} skipped)"
        + (", interrupted" if state["interrupted"] else ""),
        file=sys.stderr, flush=True,
    )
    return 130 if state["signal"] else 0
