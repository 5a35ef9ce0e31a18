"""``dam-live from-video``: videos + transcripts -> a trained model and its rig mapping."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["register"]

_DESCRIPTION = """\
Train a character from ordinary videos of one person speaking, end to end:
track the face (dam-live track), extract and force-align the audio
(dam-live align), find the key lip shapes (dam-live keyshapes), cross-map
every frame onto them (dam-live crossmap) and fit DAM on the key-shape
signals (dam-live train). Everything lands in --out-dir:

  model.json         the trained model (channels Key1..KeyK)
  mapping.json       which rig pose each key face is (for --retarget)
  keyshapes.png      the key lip shapes, for the artist to model key faces
  keyshapes.json, tracked/, audio/, aligned/, signals/, summary.json

The transcript of VIDEO is --transcript TEXT (one video), or <stem>.txt in
--transcripts DIR, beside the video, or one folder up. Key shapes and the
model use only the training side of dam-live eval's held-out split when
there are enough videos (--no-held-out: all of them).

--eval-landmarks NPZ then scores the model on a lip landmark archive
cross-mapped onto the same key shapes, against Cohen-Massaro, MMM and the
floors fitted on that archive's training split (dam-live eval's split).

Then drive a rig: rename the targets of mapping.json to the rig's blend
shapes (or use --rig-shapes / --arkit), and run
  dam-live serve --model DIR/model.json --retarget DIR/mapping.json ...
"""

_EPILOG = """\
examples:
  dam-live from-video take1.mp4 --transcript "the quick brown fox" --out-dir alice/
  dam-live from-video ../shared/data/grid-s1/video/*.mpg --out-dir grid-video/ \\
      --arkit ../shared/data/grid-s1 --eval-landmarks ../shared/data/grid-s1/lip_landmarks.npz
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "from-video",
        help="videos + transcripts to a trained model and rig mapping (track, align, key shapes, train)",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("videos", nargs="+", metavar="VIDEO", help="video file(s) of one speaker")
    parser.add_argument("--out-dir", required=True, metavar="DIR", help="folder for every output")
    parser.add_argument("--transcript", metavar="TEXT|FILE", help="what is said (one video only)")
    parser.add_argument("--transcripts", action="append", default=[], metavar="DIR", help="folder of <stem>.txt")
    parser.add_argument("--k", default="auto", metavar="K|auto", help="number of key shapes (default: auto)")
    parser.add_argument("--no-held-out", action="store_true", help="use every video for key shapes and training")
    kind = parser.add_mutually_exclusive_group()
    kind.add_argument("--rig-shapes", metavar="A,B,...", help="the rig's blend shape for each key face")
    kind.add_argument(
        "--arkit", action="append", metavar="DIR", help="Live Link Face CSVs giving the key faces' ARKit poses"
    )
    parser.add_argument("--eval-landmarks", metavar="NPZ", help="also score the model on this landmark archive")
    parser.add_argument(
        "--eval-textgrids", metavar="DIR", help="TextGrids of --eval-landmarks (default: the archive's folder)"
    )
    parser.add_argument(
        "--eval-baselines",
        choices=("all", "floors"),
        default="all",
        help="all: Cohen-Massaro, MMM and the floors (minutes); floors: static and mean pose only (default: all)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(handler=run)


def _read_transcript(text: str) -> str:
    """The text itself, or the contents of the file it names."""
    from ..errors import DataError

    path = Path(text)
    try:
        is_file = path.is_file()
    except OSError:  # a long sentence is not a valid path on some systems
        is_file = False
    if not is_file:
        return text
    try:
        return path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"{path}: cannot read the transcript: {error}") from None


def run(args: argparse.Namespace) -> int:
    from ..errors import ConfigError
    from ..video.recipe import from_videos
    from .keyshapes import parse_k

    k = parse_k(args.k)
    videos = [Path(v) for v in args.videos]
    transcripts = None
    if args.transcript is not None:
        if len(videos) != 1:
            raise ConfigError("--transcript is for one video; give --transcripts DIR for several")
        transcripts = {videos[0].stem: _read_transcript(args.transcript)}
    say = lambda line: print(f"from-video: {line}", file=sys.stderr)
    summary = from_videos(
        videos,
        args.out_dir,
        transcripts=transcripts,
        transcript_folders=args.transcripts,
        k=k,
        held_out=not args.no_held_out,
        rig_shapes=[s.strip() for s in args.rig_shapes.split(",")] if args.rig_shapes else None,
        arkit_folders=args.arkit or (),
        progress=not args.no_progress,
        log=say,
    )
    error = summary["reconstruction"]
    print(
        f"K = {summary['k']} key shapes; reconstruction RMS {error['rms']:.5f} inter-ocular distances "
        f"({100 * error['unexplained']:.1f}% unexplained); DAM trained on {summary['training']['utterances']} "
        f"utterance(s), train RMSE {summary['training']['train_rmse']:.4f}"
    )
    if args.eval_landmarks:
        from ..model import load_model
        from ..train.evaluate import format_report, public_report
        from ..video.keyshapes import load_keyshapes, load_lip_landmarks
        from ..video.recipe import evaluate_on_landmarks

        out = Path(args.out_dir)
        frames = load_lip_landmarks(args.eval_landmarks)
        folders = [args.eval_textgrids or str(Path(args.eval_landmarks).parent)]
        report = evaluate_on_landmarks(
            load_model(out / "model.json"),
            load_keyshapes(out / "keyshapes.json"),
            frames,
            textgrid_folders=folders,
            baselines=args.eval_baselines,
            progress=not args.no_progress,
            log=say,
        )
        print(
            f"{args.eval_landmarks} cross-mapped onto the key shapes: RMS {report['reconstruction']['rms']:.5f} "
            f"({100 * report['reconstruction']['unexplained']:.1f}% unexplained)"
        )
        if args.eval_baselines == "all":
            print(format_report(report))
        else:
            for name in ("dam", "static", "mean_pose"):
                print(f"{name:<12} RMSE {report[name]['rmse']:.4f}")
        text = json.dumps(public_report(report), indent=1, default=str) + "\n"
        (out / "eval.json").write_text(text, encoding="utf-8")
        say(f"wrote {out / 'eval.json'}")
    return 0
