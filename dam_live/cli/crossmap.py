"""``dam-live crossmap``: tracked lips as K key-shape signals, plus the rig mapping."""

from __future__ import annotations

import argparse
import sys

from .keyshapes import add_frame_source, load_frame_source

__all__ = ["register"]

_DESCRIPTION = """\
Cross-map every frame's lip shape onto the key shapes of 'dam-live
keyshapes': a non-negative blend whose weights sum to one (scipy's nnls
with a sum-to-one row), which gives K control signals Key1..KeyK per frame.

Writes, in --out-dir, one capture CSV per utterance (<uid>.csv: time,
Key1, ..., KeyK; frames that were not tracked are left out) with a copy of
its <uid>.TextGrid beside it: a folder 'dam-live train --channels all'
reads directly. Prints the reconstruction error.

--mapping writes the retarget file saying which rig pose each key face is
(for 'dam-live serve --retarget FILE'): by default each key face is one
blend shape of the rig, named by --rig-shapes (default Key1..KeyK: rename
them to your rig's shapes); with --arkit DIR each key face is the ARKit
pose of its source frame, read from the Live Link Face CSVs <uid>.csv in
DIR (the shared GRID set has them).
"""

_EPILOG = """\
examples:
  dam-live crossmap keyshapes.json --landmarks ../shared/data/grid-s1/lip_landmarks.npz \\
      --out-dir signals/ --mapping mapping.json --arkit ../shared/data/grid-s1
  dam-live crossmap keys.json --tracked tracked/ --textgrids aligned/ --out-dir signals/ \\
      --mapping rig.json --rig-shapes Rest,Open,Wide,Round,FV,MBP
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "crossmap",
        help="tracked lips as K key-shape control signals (training CSVs) and a rig mapping",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("keyshapes", metavar="KEYSHAPES.json", help="key shapes from 'dam-live keyshapes'")
    add_frame_source(parser)
    parser.add_argument("--out-dir", required=True, metavar="DIR", help="folder for <uid>.csv + <uid>.TextGrid")
    parser.add_argument("--mapping", metavar="FILE", help="also write the retarget mapping file")
    kind = parser.add_mutually_exclusive_group()
    kind.add_argument("--rig-shapes", metavar="A,B,...", help="the rig's blend shape for each key face, in order")
    kind.add_argument("--arkit", metavar="DIR", help="folder of Live Link Face CSVs giving each key face's ARKit pose")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from ..video.crossmap import arkit_poses, mapping_dict, write_mapping
    from ..video.keyshapes import load_keyshapes
    from ..video.recipe import write_signal_folder

    keys = load_keyshapes(args.keyshapes)
    frames, folders = load_frame_source(args)
    summary = write_signal_folder(frames, keys, args.out_dir, textgrid_folders=folders)
    error = summary["reconstruction"]
    print(
        f"wrote {summary['written']} utterances to {args.out_dir} ({summary['rows']} frames, "
        f"{summary['dropped_frames']} untracked left out; {summary['without_textgrid']} without a TextGrid)",
        file=sys.stderr,
    )
    print(
        f"reconstruction with K = {keys.k}: RMS {error['rms']:.5f} inter-ocular distances, "
        f"{100 * error['unexplained']:.1f}% of the variance unexplained, over {error['frames']} frames; "
        f"weights sum to {summary['weight_sum_min']:.3f}-{summary['weight_sum_max']:.3f}"
    )
    if args.mapping:
        if args.arkit:
            mapping = mapping_dict(keys.names, arkit_poses=arkit_poses(keys.names, keys.sources, [args.arkit]))
        else:
            shapes = [s.strip() for s in args.rig_shapes.split(",")] if args.rig_shapes else None
            mapping = mapping_dict(keys.names, rig_shapes=shapes)
        write_mapping(args.mapping, mapping)
        print(f"wrote {args.mapping} ({len(mapping['targets'])} rig targets)", file=sys.stderr)
    return 0
