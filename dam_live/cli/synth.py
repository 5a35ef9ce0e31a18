"""``dam-live synth``: timed phonemes (or text) in, frames out."""

from __future__ import annotations

import argparse
import sys

__all__ = ["register"]

#: The longest input ``synth`` takes by default (an hour of speech: 216,000 frames at 60 fps).
MAX_SECONDS = 3600.0

_DESCRIPTION = """\
Synthesise blend-shape frames offline from timed phonemes or text.

Input (one of):
  --phonemes FILE   JSON Lines, one {"phoneme": "AA", "start": 0.12, "end": 0.20}
                    per line (seconds; ARPAbet, stress digits allowed, sil/sp for
                    silence); "-" reads stdin
  --text "..."      English text, pronounced with the CMU dictionary and timed
                    with the model's mean phoneme durations

Output: CSV (a time column, then one column per channel) on stdout, or
--out FILE (.csv or .jsonl by extension).

examples:
  dam-live synth --text "hello world" --out hello.csv
  echo '{"phoneme":"AA","start":0.1,"end":0.3}' | dam-live synth --phonemes -
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "synth",
        help="timed phonemes or text in, blend-shape frames out (offline)",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--phonemes", metavar="FILE", help='phoneme JSON Lines file, or "-" for stdin')
    source.add_argument("--text", metavar="TEXT", help="English text to pronounce")
    parser.add_argument("--out", metavar="FILE", help="output file, .csv or .jsonl (default: CSV on stdout)")
    parser.add_argument("--fps", type=float, default=60.0, help="frames per second (default: 60)")
    parser.add_argument("--model", metavar="FILE", help="model JSON file (default: the embedded model)")
    parser.add_argument("--rate", type=float, default=1.0, help="speaking rate for --text (default: 1.0)")
    parser.add_argument(
        "--lenient",
        action="store_true",
        help="map unknown phonemes to silence and clip overlapping events, with a warning, "
        "instead of stopping with an error",
    )
    parser.add_argument(
        "--max-seconds", type=float, default=MAX_SECONDS, metavar="S",
        help=f"refuse input whose events end later than this (default: {MAX_SECONDS:g} s; a typo like "
        '"end": 1e5 would otherwise write millions of rows)',
    )
    parser.add_argument("--max-frames", type=int, metavar="N", help=argparse.SUPPRESS)  # for benchmarks
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import ConfigError, DataError
    from ..io.frames import frame_format_for, write_frames
    from ..io.jsonl import read_phoneme_jsonl
    from ..model import load_default_model, load_model
    from ..phonemes import PhonemeMapper
    from ..sources.text import text_to_events
    from ..synth import frame_times, synthesize
    from ._paths import check_output_path

    if not 0 < args.fps <= 1000:
        raise ConfigError(f"--fps must be in (0, 1000] frames per second, got {args.fps}")
    if not 0 < args.max_seconds < float("inf"):
        raise ConfigError(f"--max-seconds must be a positive number of seconds, got {args.max_seconds}")
    if args.out:
        check_output_path(args.out, "--out")
    model = load_model(args.model) if args.model else load_default_model()
    if args.text is not None:
        events = text_to_events(args.text, model, rate=args.rate)
    else:
        mapper = PhonemeMapper(on_unknown="fallback" if args.lenient else "raise")
        events = read_phoneme_jsonl(args.phonemes, mapper=mapper)
        if mapper.unknown_total:
            print(
                f"dam-live synth: warning: {mapper.unknown_total} unknown phoneme(s) "
                f"({', '.join(sorted(mapper.unknown))}) were read as silence",
                file=sys.stderr,
            )
    if not events:
        raise DataError("no phoneme events in the input")
    end = max(e.end if e.end is not None else e.start + model.mean_duration(e.phoneme) for e in events)
    where = args.phonemes if args.phonemes is not None else "--text"
    first = min(e.start for e in events)
    if first < 0:
        raise DataError(f"{where}: an event starts at {first!r} s; times are seconds from 0 (shift them)")
    if end > args.max_seconds:
        raise DataError(
            f"{where}: the events end at {end!r} s, past --max-seconds {args.max_seconds:g}: "
            f"check the times (seconds, not milliseconds?) or raise --max-seconds"
        )
    times = frame_times(end, args.fps, start=0.0)
    if args.max_frames is not None:
        times = times[: args.max_frames]
    weights = synthesize(model, events, times, strict=not args.lenient)
    fmt = frame_format_for(args.out) if args.out else "csv"
    write_frames(args.out or sys.stdout, times, weights, model.channels, fmt=fmt)
    if args.out:
        print(f"wrote {len(times)} frames x {model.n_channels} channels to {args.out}", file=sys.stderr)
    return 0
