"""Media files through FFmpeg's command-line tools, ffprobe and ffmpeg.

:func:`probe_media` is ffprobe's description of a file (its streams and
container, parsed JSON), :func:`audio_duration` how long a file's audio
lasts, :func:`audio_to_wav` a file's audio as mono 16-bit PCM WAV;
:func:`parse_rate` and :func:`parse_number` read ffprobe's values. Users:
``dam-live preview --wav`` (the length of the audio to render against) and
face tracking (:mod:`dam_live.video.track`: a video's size, rate, start
times and audio).

Errors, one policy for every function here:

- a file that is missing, or that ffprobe cannot read, raises
  :class:`~dam_live.errors.DataError` naming the file;
- a tool that is not installed (:func:`require_tool`), or ffmpeg failing to
  convert, raises *tool_error*: DataError unless the caller owns the tool's
  failure, as face tracking does (it passes
  :class:`~dam_live.errors.TrackError`).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import wave
from pathlib import Path
from typing import Any

from ..errors import DamLiveError, DataError

__all__ = [
    "require_tool",
    "probe_media",
    "parse_rate",
    "parse_number",
    "audio_duration",
    "audio_to_wav",
]

_INSTALL = "apt-get install ffmpeg"


def require_tool(name: str, *, tool_error: type[DamLiveError] = DataError, needed: str | None = None) -> str:
    """The path of an FFmpeg tool (``"ffmpeg"``, ``"ffprobe"``) on PATH.

    Parameters
    ----------
    name : str
    tool_error : DamLiveError subclass, default DataError
        Raised when the tool is missing.
    needed : str, optional
        Why it is needed, added to the message ("to read x.mp3, which is not
        a PCM WAV file").

    Raises
    ------
    tool_error
        ``"ffprobe is not installed (apt-get install ffmpeg)"``.
    """
    found = shutil.which(name)
    if found is None:
        message = f"{name} is not installed ({_INSTALL})"
        raise tool_error(f"{message}; it is needed {needed}" if needed else message)
    return found


def probe_media(
    path: str | os.PathLike,
    *,
    count_frames: bool = False,
    timeout: float = 60.0,
    tool_error: type[DamLiveError] = DataError,
) -> dict[str, Any]:
    """ffprobe's description of a media file (``-show_streams -show_format``).

    Parameters
    ----------
    path : path-like
    count_frames : bool, default False
        Decode the streams to count their frames (``nb_read_frames``); slower.
    timeout : float, default 60
        Seconds ffprobe may take.
    tool_error : DamLiveError subclass, default DataError
        Raised when ffprobe is not installed.

    Returns
    -------
    dict
        The parsed JSON: ``"streams"``, a list in file order (each with
        ``"codec_type"``, ``"width"``, ``"avg_frame_rate"``, ``"start_time"``,
        ``"duration"``, ...: ffprobe's names, numbers mostly as strings), and
        ``"format"`` (the container: ``"duration"``, ...).

    Raises
    ------
    DataError
        Missing file; ffprobe cannot read it, gives no readable description
        or takes longer than *timeout*.
    tool_error
        ffprobe is not installed.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    command = [
        require_tool("ffprobe", tool_error=tool_error), "-v", "error",
        *(["-count_frames"] if count_frames else []),
        "-show_streams", "-show_format", "-of", "json", str(path),
    ]  # fmt: skip
    result = _run(command, timeout, DataError(f"{path}: ffprobe took longer than {timeout:g} s to read it"))
    if result.returncode != 0:
        message = result.stderr.strip().splitlines()[-1:] or ["unknown error"]
        raise DataError(f"{path}: ffprobe cannot read it: {message[0]}")
    try:
        data = json.loads(result.stdout)
    except json.JSONDecodeError:
        data = None
    if not isinstance(data, dict):
        raise DataError(f"{path}: ffprobe gave no readable description")
    return data


def _run(command: list[str], timeout: float, on_timeout: DamLiveError) -> subprocess.CompletedProcess:
    """Run a media tool, its output as text; *on_timeout* is raised if it takes longer than *timeout* s."""
    try:
        return subprocess.run(
            command, capture_output=True, text=True, encoding="utf-8", errors="replace", timeout=timeout, check=False
        )
    except subprocess.TimeoutExpired:
        raise on_timeout from None


def parse_rate(text: object) -> float | None:
    """An ffprobe rate (``"30000/1001"``, ``"25/1"``, ``"25"``) as a positive
    float; None for ``"0/0"``, ``"N/A"``, a missing or malformed value."""
    if not isinstance(text, str) or not text or text in ("0/0", "N/A"):
        return None
    num, _, den = text.partition("/")
    try:
        value = float(num) / float(den or 1)
    except (ValueError, ZeroDivisionError):
        return None
    return value if value > 0 and math.isfinite(value) else None


def parse_number(value: object) -> float | None:
    """An ffprobe number (``"2.980000"``, ``90``) as a finite float; None for
    ``"N/A"``, a missing or malformed value."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def audio_duration(path: str | os.PathLike) -> float:
    """Seconds of audio in a file.

    A PCM WAV is measured from its header (the standard :mod:`wave`
    module); anything else, by ffprobe's duration of the container.

    Raises
    ------
    DataError
        Missing or unreadable file; a file that is not a PCM WAV when
        ffprobe is not installed, or whose length ffprobe cannot tell.
    """
    path = Path(path)
    try:
        with wave.open(str(path), "rb") as handle:
            rate = handle.getframerate()
            if rate > 0:
                return handle.getnframes() / float(rate)
    except (wave.Error, EOFError):
        pass  # not a PCM WAV: ffprobe reads it
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except OSError as error:
        raise DataError(f"{path}: cannot read: {error.strerror or error}") from None
    require_tool("ffprobe", needed=f"to read {path}, which is not a PCM WAV file")
    duration = parse_number(probe_media(path, timeout=30.0).get("format", {}).get("duration"))
    if duration is None:
        raise DataError(f"{path}: cannot read the length: ffprobe gives no duration")
    return duration


def audio_to_wav(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    sample_rate: int = 16000,
    delay: float = 0.0,
    timeout: float = 600.0,
    tool_error: type[DamLiveError] = DataError,
) -> Path:
    """Write the first audio stream of a media file as mono 16-bit PCM WAV (ffmpeg).

    Parameters
    ----------
    path : path-like
        Any file with audio that ffmpeg decodes (a video, an MP3, ...).
    out : path-like
        The WAV file to write (overwritten).
    sample_rate : int, default 16000
        Hz of the output.
    delay : float, default 0
        Seconds: a positive delay puts that much silence first, a negative
        one cuts that much from the start (below 0.1 ms: nothing changes).
    timeout : float, default 600
        Seconds ffmpeg may take.
    tool_error : DamLiveError subclass, default DataError
        Raised when ffmpeg is not installed, fails (no audio stream, an
        unreadable file) or takes longer than *timeout*.

    Returns
    -------
    Path
        *out*.

    Raises
    ------
    DataError
        Missing file.
    tool_error
        As above.
    """
    path, out = Path(path), Path(out)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    filters: list[str] = []
    if delay > 1e-4:
        filters = ["-af", f"adelay={round(delay * 1000)}:all=1"]
    elif delay < -1e-4:
        filters = ["-af", f"atrim=start={-delay:.6f},asetpts=PTS-STARTPTS"]
    command = [
        require_tool("ffmpeg", tool_error=tool_error), "-v", "error", "-nostdin", "-y", "-i", str(path),
        "-map", "0:a:0", *filters, "-ac", "1", "-ar", str(int(sample_rate)), "-c:a", "pcm_s16le", str(out),
    ]  # fmt: skip
    result = _run(command, timeout, tool_error(f"ffmpeg took longer than {timeout:g} s to extract the audio of {path}"))
    if result.returncode != 0:
        raise tool_error(f"ffmpeg could not extract the audio of {path}: {result.stderr.strip()[-300:]}")
    return out
