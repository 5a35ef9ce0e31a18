"""``dam-live track``: per-frame lip geometry of a video (MediaPipe face mesh)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import ConfigError

__all__ = ["register"]

_DESCRIPTION = """\
Track the face in a video and write the lips of every frame as CSV: lips in
a head-fixed frame (head pose removed by a similarity fit of stable
upper-face landmarks to a reference), in units of the inter-ocular
distance (x right, y up, z towards the camera).

Columns: time (seconds), tracked (1/0), lip_open (inner-lip opening /
inter-ocular distance), lip_open_outer, lip_width, inner_width,
lip_protrusion, upper_lip_y, lower_lip_y, corner_lift, head_yaw,
head_pitch, head_roll (degrees), face_size (pixels), fit_rms, then
lip<id>_x/_y/_z for the 40 MediaPipe lip landmarks. Frames where tracking
fails keep their time, tracked = 0 and empty cells: nothing is invented.

--audio also writes the audio track as 16 kHz mono WAV, in sync with the
frame times, for 'dam-live align'.

Needs the optional tracker: pip install 'dam_live[track]' (MediaPipe
0.10.14, whose wheel carries the face mesh models: no download).
"""

_EPILOG = """\
examples:
  dam-live track take1.mp4 --out take1.track.csv --audio take1.wav
  dam-live track video/*.mpg --out tracked/ --audio tracked/
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "track",
        help="face landmarks of a video: head-fixed lip shapes per frame, as CSV",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("videos", nargs="+", metavar="VIDEO", help="video file(s) ffmpeg can decode")
    parser.add_argument(
        "--out",
        "-o",
        metavar="X.csv|DIR",
        help="CSV to write (one video), or a folder for <stem>.track.csv files "
        "(default: <stem>.track.csv in the current folder)",
    )
    parser.add_argument(
        "--audio",
        metavar="X.wav|DIR",
        help="also extract the audio as 16 kHz mono WAV: a file (one video) or a folder for <stem>.wav",
    )
    parser.add_argument(
        "--max-fit-rms",
        type=float,
        default=None,
        metavar="IOD",
        help="frames whose stable points fit the reference worse than this "
        "(inter-ocular distances) count as failed (default: 0.06)",
    )
    parser.add_argument("--max-frames", type=int, metavar="N", help="stop each video after N frames")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=run)


def _target(option: str | None, video: Path, suffix: str, many: bool, flag: str) -> Path | None:
    if option is None:
        return None
    path = Path(option)
    if path.is_dir() or option.endswith(("/", "\\")):
        path.mkdir(parents=True, exist_ok=True)
        return path / (video.stem + suffix)
    if many:
        raise ConfigError(f"{flag} must be a folder when tracking several videos, got {option!r}")
    return path


def run(args: argparse.Namespace) -> int:
    from ..video.track import DEFAULT_MAX_FIT_RMS, extract_audio, probe_video, track_video, write_track_csv

    max_fit = DEFAULT_MAX_FIT_RMS if args.max_fit_rms is None else args.max_fit_rms
    if not max_fit > 0:
        raise ConfigError(f"--max-fit-rms must be > 0, got {args.max_fit_rms}")
    if args.max_frames is not None and args.max_frames < 1:
        raise ConfigError(f"--max-frames must be at least 1, got {args.max_frames}")
    videos = [Path(v) for v in args.videos]
    many = len(videos) > 1
    for video in videos:
        out = _target(args.out, video, ".track.csv", many, "--out") or Path(video.stem + ".track.csv")
        if out.resolve() == video.resolve():
            raise ConfigError(f"--out {out} would overwrite the video")
        info = probe_video(video)
        result = track_video(
            video, max_frames=args.max_frames, progress=not args.no_progress, max_fit_rms=max_fit
        )
        write_track_csv(out, result)
        tracked = int(result.tracked.sum())
        reasons = ", ".join(f"{k}: {n}" for k, n in (result.failures or {}).items() if n)
        line = f"wrote {out}: {tracked} of {result.n_frames} frames tracked at {result.fps:g} fps"
        print(line + (f" (failed: {reasons})" if reasons else ""), file=sys.stderr)
        audio = _target(args.audio, video, ".wav", many, "--audio")
        if audio is not None:
            extract_audio(video, audio, info=info)
            print(f"wrote {audio} (16 kHz mono)", file=sys.stderr)
    return 0
