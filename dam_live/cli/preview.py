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
  --compare DATA       one held-out utterance of eval data (e.g. ../shared/data/grid-s1),
                       three heads side by side: the recorded capture, DAM, a baseline

Output: a window (needs a display), or with --headless --out PATH a file:
  PATH ending in .mp4  H.264 video (with --wav AUDIO muxed in)
  PATH ending in .gif  animated GIF
  PATH ending in /     a folder of PNG frames (frame_00000.png, ...)
Rendering is off-screen through EGL, so --headless works with no display.

Comparison mode (--compare DATA; headless only, --out is required):
  The utterance is --utterance ID, or by default the first utterance of the
  test part of 'dam-live eval's split (sha256 of the id < 0.2) that neither
  the model nor the baseline was trained on; an utterance the model's file
  lists as training data is refused. Tiles: "recorded", "DAM" and the
  --baseline (default mmm), each --size big (default 320x320), over the
  channels the model and the data share; an .mp4 gets the utterance's audio
  (the .wav beside its CSV). Frames are the capture's (25 fps on GRID) unless
  --fps resamples them (linear interpolation). stderr gets one line with the
  RMSE of DAM and the baseline against the recording.
  The baseline comes from --baselines FILE (written by
  'dam-live eval --baselines FILE', fitted on the full training part: best),
  else it is fitted here on --max-train evenly spread training utterances
  (default 100: MMM takes about a minute, Cohen-Massaro several minutes,
  static and mean_pose no time).

examples:
  dam-live preview --text "hello world" --headless --out hello.mp4
  dam-live preview --phonemes speech.jsonl --wav speech.wav --headless --out speech.mp4
  dam-live preview --text "oh my" --headless --out frames/ --size 320x320 --fps 25
  dam-live preview --compare ../shared/data/grid-s1 --baseline static --headless --out cmp.mp4
  dam-live preview --compare ../shared/data/grid-s1 --baselines grid.npz --baseline cohen_massaro \\
      --utterance bbal6n --headless --out cmp.mp4
"""

_SIZE = re.compile(r"^\s*(\d+)\s*[xX*]\s*(\d+)\s*$")
_TAIL = 0.3  # seconds of rest after the last phoneme
_DEFAULT_SIZE = "640x640"
_DEFAULT_TILE = "320x320"  # --compare: three of them side by side
_DEFAULT_FPS = 30.0
_BASELINES = ("cohen_massaro", "mmm", "static", "mean_pose")  # = compare.BASELINE_NAMES (no import at start-up)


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
    source.add_argument(
        "--compare", nargs="+", metavar="DATA",
        help="eval data folder(s): recorded vs DAM vs a baseline on one held-out utterance (headless only)",
    )  # fmt: skip
    parser.add_argument("--headless", action="store_true", help="render off-screen to --out (no window)")
    parser.add_argument("--out", metavar="PATH", help="output .mp4, .gif, or folder/ of PNG frames")
    parser.add_argument(
        "--size", metavar="WxH",
        help=f"frame size (default: {_DEFAULT_SIZE}; with --compare the size of each tile, default {_DEFAULT_TILE})",
    )
    parser.add_argument(
        "--fps", type=float,
        help=f"frames per second (default: {_DEFAULT_FPS:g}; with --compare the capture's, else resampled)",
    )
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
    compare = parser.add_argument_group("comparison mode (--compare)")
    compare.add_argument("--utterance", metavar="ID", help="utterance to show (default: the first held-out test one)")
    compare.add_argument(
        "--baseline", choices=_BASELINES, default="mmm", help="baseline of the third tile (default: mmm)"
    )
    compare.add_argument(
        "--baselines", metavar="FILE.npz",
        help="baselines fitted by 'dam-live eval --baselines FILE' (full training part; best). "
        "Default: fit --baseline here on --max-train utterances",
    )
    compare.add_argument(
        "--max-train", type=int, default=100, metavar="N",
        help="without --baselines, fit on at most N training utterances, evenly spread (default: 100; "
        "MMM about a minute, Cohen-Massaro several minutes)",
    )
    compare.add_argument("--max-frames", type=int, metavar="N", help="render only the first N frames (a quick look)")
    compare.add_argument("--no-progress", action="store_true", help="no progress bar while fitting")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import ConfigError, DataError

    if args.compare:
        return _run_compare(args)
    size = parse_size(args.size or _DEFAULT_SIZE)
    if args.fps is None:
        args.fps = _DEFAULT_FPS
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
        from ..sources.text import text_to_events
        from ..synth import frame_times, synthesize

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


def _run_compare(args: argparse.Namespace) -> int:
    """``--compare``: the recorded capture, DAM and a baseline side by side, to a file."""
    from pathlib import Path

    from ..errors import ConfigError

    size = parse_size(args.size or _DEFAULT_TILE)
    if args.fps is not None and not (0 < args.fps <= 240):
        raise ConfigError(f"--fps must be in (0, 240], got {args.fps}")
    if not args.out:
        raise ConfigError(
            "--compare renders to a file only (no window yet): add --headless --out PATH (.mp4, .gif or folder/)"
        )
    if args.max_train is not None and args.max_train < 1:
        raise ConfigError(f"--max-train must be at least 1, got {args.max_train}")
    if args.max_frames is not None and args.max_frames < 1:
        raise ConfigError(f"--max-frames must be at least 1, got {args.max_frames}")
    if args.wav is not None and not Path(args.wav).is_file():
        raise ConfigError(f"--wav: file not found: {args.wav}")
    if args.baselines is not None and not Path(args.baselines).is_file():
        raise ConfigError(
            f"--baselines: file not found: {args.baselines} (write one with 'dam-live eval --baselines FILE')"
        )

    from ..model import load_default_model, load_model
    from ..preview.compare import BASELINE_LABELS, build_comparison
    from ..preview.renderer import FaceRenderer, render_side_by_side
    from ..preview.writers import open_frame_writer

    def log(line: str) -> None:
        print(f"dam-live preview: {line}", file=sys.stderr, flush=True)

    model = load_model(args.model) if args.model else load_default_model()
    baselines = train_uids = None
    if args.baselines is not None:
        from ..train.baselines import load_baselines

        baselines, train_uids = load_baselines(args.baselines)
        log(f"baselines {', '.join(sorted(baselines))} from {args.baselines} ({len(train_uids)} training utterances)")
    else:
        slow = " (several minutes)" if args.baseline == "cohen_massaro" else ""
        log(
            f"no --baselines file: fitting {BASELINE_LABELS[args.baseline]} here on at most {args.max_train} "
            f"training utterances{slow}; 'dam-live eval --baselines FILE' fits all on the full training part once"
        )
    comparison = build_comparison(
        args.compare, model, baseline=args.baseline, uid=args.utterance, baselines=baselines,
        baseline_train_uids=train_uids, fit=baselines is None, max_train=args.max_train,
        progress=not args.no_progress, log=log,
    )  # fmt: skip
    log(comparison.summary())
    fps = args.fps if args.fps is not None else round(comparison.fps, 6)
    if not 0 < fps <= 240:
        raise ConfigError(f"the capture's frame rate {fps:g} fps is not usable: give --fps")
    # An irregular capture (dropped frames) is resampled so the video keeps time.
    shown = comparison if args.fps is None and comparison.regular else comparison.resampled(fps)
    if args.max_frames is not None:
        shown = shown.head(args.max_frames)
    audio = args.wav
    if audio is None and str(args.out).lower().endswith(".mp4"):  # only an .mp4 carries sound
        audio = comparison.audio
        if audio is None:
            log(f"warning: no audio file beside {comparison.uid}'s capture: the video is silent")
    frame_size = (size[0] * 3, size[1])
    with (
        FaceRenderer(size, framing=args.framing) as renderer,
        open_frame_writer(args.out, size=frame_size, fps=fps, audio=audio) as writer,
    ):
        for frame in render_side_by_side(shown.tiles(), tile_size=size, overlay=not args.no_overlay, renderer=renderer):
            writer.write(frame)
    if renderer.dropped_values:
        log(f"warning: {renderer.dropped_values} non-finite weight(s) drawn as 0")
    print(
        f"wrote {writer.frame_count} frames ({frame_size[0]}x{frame_size[1]}: {', '.join(comparison.labels)}; "
        f"{fps:g} fps) to {args.out}",
        file=sys.stderr,
    )
    return 0


def _audio_duration(path: str) -> float:
    """Length of the --wav audio file in seconds (:func:`dam_live.io.media.audio_duration`)."""
    from ..errors import ConfigError, DataError
    from ..io.media import audio_duration

    try:
        return audio_duration(path)
    except DataError as error:
        raise ConfigError(f"--wav: {error}") from None
