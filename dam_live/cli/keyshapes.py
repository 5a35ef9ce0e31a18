"""``dam-live keyshapes``: K representative key lip shapes (real frames) from tracked lips."""

from __future__ import annotations

import argparse
import sys

__all__ = ["register", "add_frame_source", "load_frame_source"]

_DESCRIPTION = """\
Find K key lip shapes in tracked lips: each one a real frame (an exemplar,
never an average), chosen so that every frame is well reconstructed as a
non-negative blend of them (greedy search plus swaps on a subsample of
frames). The reconstruction error is measured on frames held out from the
search for K = 1, 2, ...; with --k auto (the default) K is the smallest
value whose error is at most twice the tracking noise (estimated from the
frames), beyond which more keys mostly model jitter.

Writes the keys as JSON (--out) and a PNG sheet of their lip contours,
front and side, labelled with the phonemes each key is most active in
(from the TextGrids of the utterances) for an artist to model key faces
from (--sheet). Cross-map the frames onto them with 'dam-live crossmap'.
"""

_EPILOG = """\
examples:
  dam-live keyshapes --landmarks ../shared/data/grid-s1/lip_landmarks.npz --train-split \\
      --out keyshapes.json --sheet keyshapes.png
  dam-live keyshapes --tracked tracked/ --textgrids aligned/ --k 6 --out keys.json --sheet keys.png
"""


def add_frame_source(parser: argparse.ArgumentParser) -> None:
    """The --landmarks / --tracked / --textgrids options (shared with crossmap)."""
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--landmarks", metavar="NPZ", help="lip landmark archive (uid, frame_offsets, lip_landmark_ids, lips)"
    )
    source.add_argument(
        "--tracked", nargs="+", metavar="CSV|DIR", help="track CSVs from 'dam-live track' (folders: *.track.csv)"
    )
    parser.add_argument(
        "--textgrids",
        action="append",
        metavar="DIR",
        help="folder of <uid>.TextGrid phone alignments (repeatable; default: the folder of "
        "the landmark archive, or of each track CSV)",
    )
    parser.add_argument("--fps", type=float, help="frame rate of --landmarks (default: its dataset.json)")


def load_frame_source(args: argparse.Namespace):
    """(LipFrames, TextGrid folders) from the options of :func:`add_frame_source`."""
    from pathlib import Path

    from ..video.keyshapes import load_lip_landmarks, load_tracked

    if args.landmarks:
        frames = load_lip_landmarks(args.landmarks, fps=args.fps)
        folders = args.textgrids or [str(Path(args.landmarks).parent)]
    else:
        frames = load_tracked(args.tracked)
        parents = [str(Path(p) if Path(p).is_dir() else Path(p).parent) for p in args.tracked]
        folders = args.textgrids or list(dict.fromkeys(parents))
    return frames, folders


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "keyshapes",
        help="find K key lip shapes (real frames) in tracked lips; JSON and a PNG sheet",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_frame_source(parser)
    parser.add_argument("--k", default="auto", metavar="K|auto", help="number of key shapes (default: auto)")
    parser.add_argument("--k-max", type=int, default=16, metavar="N", help="largest K tried (default: 16)")
    parser.add_argument(
        "--train-split",
        action="store_true",
        help="use only the training side of dam-live eval's held-out split (keeps its test utterances unseen)",
    )
    parser.add_argument(
        "--out", "-o", default="keyshapes.json", metavar="FILE", help="JSON to write (default: keyshapes.json)"
    )
    parser.add_argument("--sheet", metavar="PNG", help="also draw the key shapes as a PNG sheet")
    parser.add_argument("--subsample", type=int, default=2000, metavar="N", help="frames searched (default: 2000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the subsample (default: 0)")
    parser.add_argument(
        "--noise-factor",
        type=float,
        default=2.0,
        metavar="X",
        help="--k auto: target error in multiples of the tracking noise (default: 2)",
    )
    parser.set_defaults(handler=run)


def parse_k(text: str):
    from ..errors import ConfigError

    if text == "auto":
        return "auto"
    try:
        value = int(text)
    except ValueError:
        raise ConfigError(f"--k must be a whole number or 'auto', got {text!r}") from None
    if value < 1:
        raise ConfigError(f"--k must be at least 1, got {value}")
    return value


def run(args: argparse.Namespace) -> int:
    from ..errors import ConfigError
    from ..video.keyshapes import draw_sheet, find_keyshapes, frame_phonemes

    k = parse_k(args.k)
    if args.k_max < 1 or args.subsample < 2 or not args.noise_factor > 0:
        raise ConfigError("--k-max must be >= 1, --subsample >= 2 and --noise-factor > 0")
    frames, folders = load_frame_source(args)
    if args.train_split:
        from ..train.split import split_uids

        train, test = split_uids(list(frames.uids))
        frames = frames.subset(train)
        print(f"training split: {len(train)} utterances ({len(test)} held out)", file=sys.stderr)
    phonemes = frame_phonemes(frames, folders)
    labelled = sum(p is not None for p in phonemes)
    keys, _ = find_keyshapes(
        frames,
        k=k,
        k_values=range(1, max(args.k_max, k if isinstance(k, int) else 1) + 1),
        phonemes=phonemes if labelled else None,
        subsample=args.subsample,
        seed=args.seed,
        noise_factor=args.noise_factor,
    )
    keys.save(args.out)
    print(f"{'K':>3} {'held-out RMS':>13} {'unexplained':>12}")
    for entry in keys.curve:
        mark = "  <-" if entry["k"] == keys.k else ""
        print(f"{entry['k']:>3} {entry['rms']:>13.5f} {entry['unexplained']:>12.3f}{mark}")
    settings, error = keys.settings, keys.reconstruction
    if settings.get("tracking_noise") is not None:
        print(f"tracking noise {settings['tracking_noise']:.5f}; target (K auto) {settings['target_rms']:.5f}")
    print(
        f"K = {keys.k}: reconstruction RMS {error['rms']:.5f} inter-ocular distances, "
        f"{100 * error['unexplained']:.1f}% of the variance unexplained, over {error['frames']} frames"
    )
    for name, source, top in zip(keys.names, keys.sources, keys.top_phonemes or [[]] * keys.k):
        phones = " ".join(p for p, _ in top) or "-"
        print(f"  {name}: {source['uid']} frame {source['frame']} ({source['time']:.2f} s)  most active in {phones}")
    if not labelled:
        print("no TextGrids found: keys are not labelled with phonemes (--textgrids DIR)", file=sys.stderr)
    print(f"wrote {args.out}", file=sys.stderr)
    if args.sheet:
        draw_sheet(keys, args.sheet, title=f"{keys.k} key lip shapes")
        print(f"wrote {args.sheet}", file=sys.stderr)
    return 0
