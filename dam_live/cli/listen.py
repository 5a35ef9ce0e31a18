"""``dam-live listen``: lip sync from a microphone (or any audio) in real time.

Only the command line: the flags become a config
(:func:`dam_live.live.config.config_from_flags`), the server comes from
:func:`dam_live.live.server.build_server`, and a
:class:`dam_live.live.listener.Listener` feeds it from the audio source.
"""

from __future__ import annotations

import argparse
import signal
import sys

from ..errors import ConfigError
from ._outputs import add_output_flags, output_options

__all__ = ["register", "run"]

_DESCRIPTION = """\
Drive an avatar from audio as it is heard: the default input device (a
microphone), a file played in real time (--file), or raw PCM on stdin
(--stdin). Every output of 'dam-live serve' is available; with none named,
frames are shown on stdout.

Modes (--mode):
  phones  (default) pocketsphinx recognises the phones (no words needed;
          US English acoustic model) and the DAM model animates them. The
          recogniser reports a phone about 0.1 s after it starts, so the
          mouth runs --lookahead (default 0.1 s) behind the voice.
  flap    the mouth opens with the loudness, as VTuber apps do without a
          viseme model; almost no delay (--lookahead 0.02 by default).

'dam-live listen --list-devices' shows the input devices; pick one with
--device N (index or name). Ctrl-C stops.

examples:
  dam-live listen --vmc 127.0.0.1:39540
  dam-live listen --device 2 --vts
  dam-live listen --file take.wav --ws 127.0.0.1:8765
  arecord -f S16_LE -r 16000 -c 1 | dam-live listen --stdin --rate 16000 --livelink 127.0.0.1:11111
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "listen",
        help="lip sync from a microphone, a file or PCM on stdin, live (VMC, VRChat, Live Link, VTS, WebSocket)",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = parser.add_argument_group("audio in (default: the default input device)")
    source.add_argument("--device", metavar="N|NAME", help="input device index or name (see --list-devices)")
    source.add_argument("--list-devices", action="store_true", help="list the input devices and exit")
    source.add_argument("--file", metavar="AUDIO", help="play this file into the pipeline in real time (WAV; else ffmpeg)")
    source.add_argument("--stdin", action="store_true", help="read raw PCM from stdin (--rate, --format, --channels)")
    source.add_argument("--rate", type=int, metavar="HZ", help="sample rate: of --stdin (required), or asked of --device")
    source.add_argument("--format", default="s16le", choices=("s16le", "f32le"), help="--stdin sample format (default s16le)")
    source.add_argument("--channels", type=int, default=1, help="--stdin channels, interleaved (default 1; mixed to mono)")
    source.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds of audio")
    parser.add_argument("--mode", choices=("phones", "flap"), default="phones", help="phones (default) or flap (volume)")
    parser.add_argument("--floor-db", type=float, default=None, metavar="DB", help="flap: dBFS of a closed mouth")
    parser.add_argument("--ceiling-db", type=float, default=None, metavar="DB", help="flap: dBFS of a fully open mouth")
    outputs = parser.add_argument_group("outputs")
    add_output_flags(outputs)
    outputs.add_argument("--ws", metavar="HOST:PORT", help="serve frames on a WebSocket (port 0: any free port)")
    outputs.add_argument("--token", help="shared secret for WebSocket clients (visible to other users: prefer DAM_LIVE_TOKEN)")
    parser.add_argument("--fps", type=float, default=60.0, help="frames per second (default: 60)")
    parser.add_argument("--lookahead", type=float, metavar="S",
                        help="seconds the mouth runs behind the audio (default: 0.1 phones, 0.02 flap)")
    parser.add_argument("--model", metavar="FILE", help="model file (default: the embedded audio model for phones, the default model for flap)")
    parser.add_argument("--retarget", default="arkit", metavar="PRESET|FILE", help="rig mapping (default: arkit)")
    parser.add_argument("--gain", type=float, default=1.0, metavar="G", help="multiply the weights before the clamp")
    parser.add_argument("--quiet", action="store_true", help="no frame display on stdout")
    parser.add_argument("--stats", action="store_true", help="print the latency and recogniser counters at the end")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import asyncio  # here: every dam-live command imports this module

    from ..live.config import config_from_flags
    from ..live.listener import list_input_devices

    if args.list_devices:
        devices = list_input_devices()
        if not devices:
            print("no input devices (is a microphone connected? on Linux: is PulseAudio/PipeWire running?)")
            return 1
        for d in devices:
            print(f"{d['index']:3d}{' *' if d['default'] else '  '} {d['name']}  ({d['channels']} ch, {d['rate']:g} Hz)")
        return 0
    if args.stdin and args.file:
        raise ConfigError("give one audio source: --file or --stdin (or neither, for the input device)")
    if args.stdin and not args.rate:
        raise ConfigError("--stdin needs --rate HZ (the sample rate of the PCM)")
    if args.seconds is not None and not args.seconds > 0:
        raise ConfigError(f"--seconds must be positive, got {args.seconds}")
    lookahead = args.lookahead if args.lookahead is not None else (0.1 if args.mode == "phones" else 0.02)
    if not 0 <= lookahead <= 10:
        raise ConfigError(f"--lookahead must be 0-10 seconds, got {lookahead}")
    model = args.model
    if model is None and args.mode == "phones":
        from ..model import audio_model_path

        model = str(audio_model_path())  # trained on what the recogniser gives (MODEL_CARD.md)
    config = config_from_flags(
        stream="listen", model=model, retarget=args.retarget, gain=args.gain, fps=args.fps,
        lookahead=lookahead, ws=args.ws, token=args.token, default_ws=False, **output_options(args),
    )  # fmt: skip
    return asyncio.run(_listen(args, config))


def _note(text: str) -> None:
    print(f"dam-live listen: {text}", file=sys.stderr, flush=True)


async def _listen(args: argparse.Namespace, config) -> int:
    import asyncio

    from ..live.clock import MonotonicClock
    from ..live.listener import DeviceAudio, FileAudio, Listener, StdinAudio
    from ..live.outputs import ConsoleOutput
    from ..live.server import build_server, freeze_heap
    from ..sources.pcm import read_audio

    clock = MonotonicClock()
    if args.file:
        samples, rate = read_audio(args.file)
        audio = FileAudio(samples, rate, clock=clock)
        _note(f"playing {args.file} ({samples.size / rate:.2f} s) into the pipeline in real time")
    elif args.stdin:
        audio = StdinAudio(sample_rate=args.rate, fmt=args.format, channels=args.channels)
    else:
        device = int(args.device) if args.device is not None and args.device.isdigit() else args.device
        audio = DeviceAudio(device, sample_rate=args.rate)
        _note(f"listening to {audio.name} at {audio.sample_rate} Hz")
    flap_options = {k: v for k, v in (("floor_db", args.floor_db), ("ceiling_db", args.ceiling_db)) if v is not None}
    listener = Listener(audio, clock=clock, mode=args.mode, flap_options=flap_options, log=_note)
    show = not args.quiet and not config.streams[0].outputs
    outputs = {"listen": listener.outputs + ([ConsoleOutput(())] if show else [])}
    server = build_server(config, clock=clock, outputs=outputs)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, listener.stop)
        except (NotImplementedError, RuntimeError):
            pass
    freeze_heap()  # full garbage collections then skip what start-up made (no frame-long pauses)
    await listener.run(server, seconds=args.seconds)
    stats = listener.stats()
    line = f"{stats['audio_seconds']:.2f} s of audio"
    if "recognizer" in stats:
        line += f", {stats['recognizer']['events']} phones"
    if "latency_p50" in stats:
        line += f", sound to mouth {1000 * stats['latency_p50']:.0f} ms (p50) / {1000 * stats['latency_p99']:.0f} ms (p99)"
    if stats["bad_chunks"] or stats["dropped_chunks"]:
        line += f", {stats['bad_chunks']} bad and {stats['dropped_chunks']} dropped chunk(s)"
    _note(line)
    if args.stats:
        import json

        print(json.dumps(stats), flush=True)
    return 0
