"""``dam-live align``: forced alignment of a recording and its transcript."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import ConfigError, DataError

_DESCRIPTION = """\
Force-align a WAV recording with its transcript using pocketsphinx 5 (its
bundled US English model, offline) and write a Praat TextGrid with tiers
"words" (empty text = silence) and "phones" (ARPAbet without stress digits,
"sil" = silence): the phone timing dam-live train needs.

Pronunciations come from --pronounce, then the British letter readings
("a" = EY, "z" = Z EH D; --american turns them off), then cmudict; a word
cmudict lacks is spelled letter by letter, with a warning.
"""

_EPILOG = """\
examples:
  dam-live align take1.wav "bin blue at f three soon"
  dam-live align take1.wav take1.txt --out take1.TextGrid
  dam-live align take1.wav "hello dam live" --pronounce dam="D AE M"
  dam-live align bbaf3s.wav bbaf3s.txt --out /tmp/x.TextGrid --compare bbaf3s.TextGrid
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "align",
        help="force-align audio and transcript into a TextGrid (pocketsphinx)",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("audio", metavar="AUDIO", help="PCM WAV file (any rate, mono or stereo)")
    parser.add_argument(
        "transcript",
        metavar="TRANSCRIPT",
        help="what is said: the text itself, or the path of a text file holding it",
    )
    parser.add_argument(
        "--out",
        "-o",
        metavar="X.TextGrid",
        help="where to write the TextGrid (default: AUDIO with the suffix .TextGrid)",
    )
    parser.add_argument(
        "--pronounce",
        action="append",
        default=[],
        metavar='WORD="PH ON ES"',
        help="ARPAbet pronunciation of a word, overriding the dictionary (repeatable)",
    )
    parser.add_argument(
        "--dictionary",
        metavar="FILE",
        help='extra pronunciations, one "word PH ON ES" a line (cmudict format)',
    )
    parser.add_argument(
        "--american",
        action="store_true",
        help='read the letters "a" and "z" as AH/EY and Z IY (cmudict) instead of EY and Z EH D',
    )
    parser.add_argument(
        "--max-edge-phone",
        type=float,
        default=0.3,
        metavar="SECONDS",
        help="longest first/last speech phone; longer ones give way to silence "
        "(default: 0.3; 0 keeps pocketsphinx's boundaries)",
    )
    parser.add_argument(
        "--compare",
        metavar="REF.TextGrid",
        help="also print how the phones agree with a reference TextGrid",
    )
    parser.set_defaults(handler=run)


def _transcript(text: str) -> str:
    path = Path(text)
    try:
        is_file = path.is_file()
    except OSError:  # a long sentence is not a valid path on some systems
        is_file = False
    if is_file:
        try:
            return path.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as error:
            raise DataError(f"{path}: cannot read the transcript: {error}") from None
    return text


def _pronunciations(args: argparse.Namespace) -> dict[str, str]:
    found: dict[str, str] = {}
    if args.dictionary:
        path = Path(args.dictionary)
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as error:
            raise DataError(f"{path}: cannot read the dictionary: {error}") from None
        for number, line in enumerate(lines, start=1):
            fields = line.split("#", 1)[0].split()
            if not fields:
                continue
            if len(fields) < 2:
                raise DataError(f"{path}: line {number}: expected 'word PH ON ES', got {line!r}")
            found[fields[0].lower()] = " ".join(fields[1:])
    for item in args.pronounce:
        word, sep, phones = item.partition("=")
        if not sep or not word.strip() or not phones.strip():
            raise ConfigError(f'--pronounce expects WORD="PH ON ES", got {item!r}')
        found[word.strip().lower()] = phones.strip()
    return found


def run(args: argparse.Namespace) -> int:
    from ..io.textgrid import write_textgrid
    from ..sources.align import Aligner, align, compare_alignments

    if args.max_edge_phone < 0:
        raise ConfigError(f"--max-edge-phone must be 0 or more seconds, got {args.max_edge_phone}")
    audio = Path(args.audio)
    out = Path(args.out) if args.out else audio.with_suffix(".TextGrid")
    if out.resolve() == audio.resolve():
        raise ConfigError(f"--out {out} would overwrite the audio file")
    aligner = Aligner(
        pronunciations=_pronunciations(args),
        british_letters=not args.american,
        max_edge_phone=args.max_edge_phone or None,
    )
    tiers = align(audio, _transcript(args.transcript), aligner=aligner)
    duration = tiers["phones"][-1][1]
    write_textgrid(out, tiers, xmin=0.0, xmax=duration)
    words = sum(1 for _, _, text in tiers["words"] if text)
    phones = sum(1 for _, _, text in tiers["phones"] if text != "sil")
    print(f"wrote {out} ({words} words, {phones} phones, {duration:.2f} s)")
    if args.compare:
        result = compare_alignments(args.compare, tiers)
        median_ms = 1000 * result["boundary_median"]
        p90_ms = 1000 * result["boundary_p90"]
        print(
            f"against {args.compare}: boundary difference median {median_ms:.0f} ms, "
            f"p90 {p90_ms:.0f} ms over {result['boundaries']} boundaries; "
            f"labels agree {100 * result['label_agreement']:.1f}%, "
            f"frames agree {100 * result['frame_agreement']:.1f}%"
        )
    return 0
