"""``dam-live preview``: see the mouth move, in a window or rendered to a file."""

from __future__ import annotations

import argparse
import re
import sys

__all__ = ["register", "parse_size"]

_DESCRIPTION = """\
Show a cartoon head whose mouth follows the model's blend-shape weights.

Input (one of):
  --text "..."         English text, pronounced with the CMU dictionary
  --phonemes FILE      phoneme JSON Lines ({"phoneme":"AA","start":0.1,"end":0.2} per line)
  --connect ws://H:P   the live JSON frame stream of 'dam-live serve' (records --duration s)

Output: a window (needs a display), or with --headless --out PATH a file:
  PATH ending in .mp4  H.264 video (with --wav AUDIO muxed in)
  PATH ending in .gif  animated GIF
  PATH ending in /     a folder of PNG frames (frame_00000.png, ...)
Rendering is off-screen through EGL, so --headless works with no display.

examples:
  dam-live preview --text "hello world" --headless --out hello.mp4
  dam-live preview --phonemes speech.jsonl --wav speech.wav --headless --out speech.mp4
  dam-live preview --text "oh my" --headless --out frames/ --size 320x320 --fps 25
"""

_SIZE = re.compile(r"^\s*(\d+)\s*[xX*]\s*(\d+)\s*$")
_TAIL = 0.3  # seconds of rest after the last phoneme


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``; raises ConfigError otherwise."""
    from ..errors import ConfigError

    match = _SIZE.match(str(text))
    if not match:
        raise ConfigError(f"--size must look like WIDTHxHEIGHT (e.g. 640x480), got {text!r}")
    width, height = int(match.group(1)), int(match.group(2))
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise ConfigError(f"--size must be between 16x16 and 4096x4096, got {width}x{height}")
    return width, height


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "preview",
        help="see the mouth move: a window, or a rendered .mp4/.gif/PNG frames (--headless)",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--text", metavar="TEXT", help="English text to pronounce")
    source.add_argument("--phonemes", metavar="FILE", help='phoneme JSON Lines file, or "-" for stdin')
    source.add_argument("--connect", metavar="URL", help="ws://HOST:PORT of a running dam-live serve")
    parser.add_argument("--headless", action="store_true", help="render off-screen to --out (no window)")
    parser.add_argument("--out", metavar="PATH", help="output .mp4, .gif, or folder/ of PNG frames")
    parser.add_argument("--size", default="640x640", metavar="WxH", help="frame size (default: 640x640)")
    parser.add_argument("--fps", type=float, default=30.0, help="frames per second (default: 30)")
    parser.add_argument("--model", metavar="FILE", help="model JSON file (default: the embedded model)")
    parser.add_argument("--wav", metavar="AUDIO", help="audio to mux into an .mp4 (sets the length too)")
    parser.add_argument("--rate", type=float, default=1.0, help="speaking rate for --text (default: 1.0)")
    parser.add_argument(
        "--framing",
        choices=("head", "face", "mouth"),
        default="head",
        help="camera distance (default: head)",
    )
    parser.add_argument("--no-overlay", action="store_true", help="hide the channel bars")
    parser.add_argument(
        "--duration", type=float, default=10.0, help="seconds to record with --connect (default: 10)"
    )
    parser.add_argument("--token", help="token for a dam-live serve that requires one (--connect)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import ConfigError, DataError

    size = parse_size(args.size)
    if not (0 < args.fps <= 240):
        raise ConfigError(f"--fps must be in (0, 240], got {args.fps}")
    headless = args.headless or args.out is not None
    if headless and not args.out:
        raise ConfigError("--headless needs --out PATH (.mp4, .gif, or a folder/ for PNG frames)")
    if not headless:
        from ..preview.window import check_display

        check_display()  # fail before any work when a window cannot open
    if args.wav is not None:
        from pathlib import Path

        if not Path(args.wav).is_file():
            raise ConfigError(f"--wav: file not found: {args.wav}")

    if args.connect:
        from ..preview.live import frames_to_sequence, record_stream

        print(f"dam-live preview: recording {args.duration:g} s from {args.connect} ...", file=sys.stderr)
        frames = record_stream(args.connect, duration=args.duration, token=args.token)
        weights, channels = frames_to_sequence(frames, fps=args.fps)
    else:
        from ..io.jsonl import read_phoneme_jsonl
        from ..model import load_default_model, load_model
        from ..synth import frame_times, synthesize, text_to_events

        model = load_model(args.model) if args.model else load_default_model()
        if args.text is not None:
            events = text_to_events(args.text, model, rate=args.rate)
        else:
            events = read_phoneme_jsonl(args.phonemes)
        if not events:
            raise DataError("no phoneme events in the input")
        end = max(e.end if e.end is not None else e.start + model.mean_duration(e.phoneme) for e in events)
        duration = end + _TAIL
        if args.wav is not None:
            duration = max(duration, _audio_duration(args.wav))
        times = frame_times(duration, args.fps)
        weights = synthesize(model, events, times)
        channels = tuple(model.channels)

    if not headless:
        from ..preview.window import run_window

        run_window(weights, channels, fps=args.fps, size=size, overlay=not args.no_overlay)
        return 0

    from ..preview.renderer import FaceRenderer
    from ..preview.writers import open_frame_writer

    with FaceRenderer(size, framing=args.framing) as renderer:
        with open_frame_writer(args.out, size=size, fps=args.fps, audio=args.wav) as writer:
            for frame in renderer.render_sequence(weights, channels, overlay=not args.no_overlay):
                writer.write(frame)
    if renderer.dropped_values:
        print(f"dam-live preview: warning: {renderer.dropped_values} non-finite weight(s) drawn as 0", file=sys.stderr)
    print(
        f"wrote {writer.frame_count} frames ({size[0]}x{size[1]}, {args.fps:g} fps) to {args.out}",
        file=sys.stderr,
    )
    return 0


def _audio_duration(path: str) -> float:
    """Length of an audio file in seconds (WAV by the stdlib, else ffprobe)."""
    import wave

    from ..errors import ConfigError

    try:
        with wave.open(str(path), "rb") as handle:
            return handle.getnframes() / float(handle.getframerate())
    except (wave.Error, EOFError):
        pass
    except OSError as error:
        raise ConfigError(f"--wav: cannot read {path}: {error}") from None
    import shutil
    import subprocess

    probe = shutil.which("ffprobe")
    if probe is None:
        raise ConfigError(f"--wav: {path} is not a WAV file and ffprobe is not installed to read it")
    result = subprocess.run(
        [probe, "-v", "error", "-show_entries", "format=duration", "-of", "csv=p=0", str(path)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    try:
        return float(result.stdout.strip())
    except ValueError:
        raise ConfigError(f"--wav: cannot read the length of {path}: {result.stderr.strip()[:200]}") from None
