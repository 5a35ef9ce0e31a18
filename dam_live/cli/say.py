"""``dam-live say``: speak text with espeak-ng and drive an avatar in real time."""

from __future__ import annotations

import argparse
import sys

__all__ = ["register", "run"]

_DESCRIPTION = """\
Speak TEXT with the offline espeak-ng voice and drive every output named,
in real time, from its phoneme timing. With no output named, frames are
shown on stdout. Works without a sound device (--no-audio, or when none is
found); --wav saves the speech.

examples:
  dam-live say "Hello there"
  dam-live say "Hello there" --vmc 127.0.0.1:39540
  dam-live say "Hello there" --ws 127.0.0.1:8765 --wait-client 10
  dam-live say "Hello there" --no-audio --wav hello.wav
"""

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
    parser.add_argument("--no-audio", action="store_true", help="do not play the audio")
    parser.add_argument("--voice", default="en-us", help='espeak-ng voice (default: "en-us")')
    parser.add_argument("--rate", type=int, metavar="WPM", help="speaking rate, words per minute (80-450)")
    parser.add_argument("--model", metavar="FILE", help="model file (default: the embedded model)")
    parser.add_argument("--retarget", default="arkit", metavar="PRESET|FILE", help="rig mapping (default: arkit)")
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


def run(args: argparse.Namespace) -> int:
    import asyncio

    from ..errors import ConfigError
    from ..live.espeak import audio_output_available, speak, write_wav

    if not args.fps > 0:
        raise ConfigError(f"--fps must be positive, got {args.fps!r}")
    if not args.lookahead >= 0:
        raise ConfigError(f"--lookahead must be >= 0, got {args.lookahead!r}")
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
    spec = StreamSpec("say", model, retarget=args.retarget, outputs=outputs)
    audio = False
    if not args.no_audio:
        audio = audio_output_available()
        if not audio:
            print("dam-live say: no audio output available; continuing silently (--no-audio hides this)",
                  file=sys.stderr, flush=True)
    kernels.warm_up()
    return asyncio.run(_say(args, speech, spec, ws_address, audio))


async def _say(args: argparse.Namespace, speech, spec, ws_address, audio: bool) -> int:
    import asyncio
    import signal

    from ..live.clock import MonotonicClock
    from ..live.config import make_frame_server
    from ..live.espeak import play_pcm
    from ..live.runner import LiveRunner, LiveServer
    from ..wire.messages import PhonemesMessage, UtteranceMessage

    clock = MonotonicClock()
    ws = make_frame_server(*ws_address, token=args.token, clock=clock) if ws_address else None
    runner = LiveRunner([spec], t0=clock.now(), fps=args.fps, lookahead=args.lookahead)
    server = LiveServer(runner, clock=clock, ws=ws)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, server.stop)
        except (NotImplementedError, RuntimeError):
            pass
    await server.start()
    try:
        if ws is not None:
            print(f"dam-live say: frames on {ws.url}", file=sys.stderr, flush=True)
            waited = 0.0
            while args.wait_client > 0 and not ws.formats_in_use() and waited < args.wait_client:
                await asyncio.sleep(0.05)
                waited += 0.05
            if args.wait_client > 0 and not ws.formats_in_use():
                print("dam-live say: no client connected; speaking anyway", file=sys.stderr, flush=True)
        # Utterance time 0 is 50 ms from now on the stream clock; its frame
        # leaves lookahead later, which is when the audio must start.
        start = runner.stream_time(clock.now()) + 0.05
        runner.handle_message(UtteranceMessage(None, start), now=clock.now(), client="say")
        for output in spec.outputs:
            if isinstance(output, _PrintOutput):
                output.start = start
        pending = list(speech.events)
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
        if audio:
            delay = max(0.0, start + runner.lookahead - runner.stream_time(clock.now()))
            loop.call_later(delay, lambda: play_pcm(speech.pcm, speech.sample_rate) and None)
        end = start + speech.duration + runner.lookahead + 0.3
        server.on_tick = lambda result: feed()
        await server.run(until=lambda: runner.stream_time(clock.now()) >= end)
    finally:
        await server.close()
    stats = runner.stats()
    print(
        f"dam-live say: {speech.duration:.2f} s of speech, {len(speech.events)} phonemes, "
        f"{stats['clock']['ticks']} frames ({stats['clock']['skipped']} skipped)",
        file=sys.stderr, flush=True,
    )
    return 0
