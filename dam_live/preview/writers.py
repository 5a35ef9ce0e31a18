"""Frame writers for headless previews: PNG frames, animated GIF, MP4.

All take frames as ``np.ndarray [shape=(H, W, 3), uint8]``, top row first,
all of the size given when the writer was opened. Call order::

    with open_frame_writer("out.mp4", size=(640, 480), fps=30, audio="a.wav") as writer:
        for frame in frames:
            writer.write(frame)
    # leaving the block finishes the file (close()); on an exception the
    # partial output is still closed, not deleted

:func:`open_frame_writer` picks the writer from the path: ``.mp4``, ``.gif``
or a folder (a path ending in ``/`` or an existing directory) of PNGs.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import ConfigError, RenderError

__all__ = [
    "FrameWriter",
    "PngFolderWriter",
    "GifWriter",
    "Mp4Writer",
    "open_frame_writer",
    "write_frames",
]

logger = logging.getLogger(__name__)


class FrameWriter:
    """Base class: checks frame shapes, counts frames, is a context manager.

    Parameters
    ----------
    size : (int, int)
        Frame width and height in pixels.
    fps : float
        Frames per second (> 0).
    """

    def __init__(self, *, size: tuple[int, int], fps: float) -> None:
        width, height = int(size[0]), int(size[1])
        if width < 1 or height < 1:
            raise ConfigError(f"frame size must be positive, got {width}x{height}")
        if not (0 < float(fps) <= 1000):
            raise ConfigError(f"fps must be in (0, 1000], got {fps!r}")
        self.size = (width, height)
        self.fps = float(fps)
        self.frame_count = 0
        self.closed = False

    def write(self, frame: np.ndarray) -> None:
        """Append one frame [shape=(H, W, 3), uint8]."""
        if self.closed:
            raise RenderError("write() after close()")
        frame = np.asarray(frame)
        width, height = self.size
        if frame.shape != (height, width, 3) or frame.dtype != np.uint8:
            raise RenderError(
                f"frame must be uint8 of shape ({height}, {width}, 3), got {frame.dtype} {frame.shape}"
            )
        self._write(np.ascontiguousarray(frame))
        self.frame_count += 1

    def close(self) -> None:
        """Finish the output; safe to call twice."""
        if not self.closed:
            self.closed = True
            self._close()

    def _write(self, frame: np.ndarray) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PngFolderWriter(FrameWriter):
    """One PNG a frame, ``frame_00000.png``, ``frame_00001.png``, ... in *folder*
    (created if missing)."""

    def __init__(self, folder: "str | Path", *, size: tuple[int, int], fps: float) -> None:
        super().__init__(size=size, fps=fps)
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise ConfigError(f"cannot create the frame folder {self.folder}: {error}") from None

    def _write(self, frame: np.ndarray) -> None:
        from PIL import Image

        Image.fromarray(frame).save(self.folder / f"frame_{self.frame_count:05d}.png")


class GifWriter(FrameWriter):
    """An animated GIF, looping.

    GIF frame delays are whole centiseconds, so the delay of each frame is
    chosen to keep the running total on the true clock (frame i ends at
    ``(i + 1) / fps`` rounded to 10 ms). Frames are palette-quantised as they
    come, to keep memory at one byte a pixel. Every written frame stays one
    GIF frame, repeated ones included.
    """

    def __init__(self, path: "str | Path", *, size: tuple[int, int], fps: float) -> None:
        super().__init__(size=size, fps=fps)
        self.path = Path(path)
        self._frames: list = []
        self._last: np.ndarray | None = None
        self._twin: tuple[int, int] = (0, 0)  # palette index of pixel (0, 0) and its twin

    def _write(self, frame: np.ndarray) -> None:
        from PIL import Image

        if self._last is not None and np.array_equal(frame, self._last):
            # Pillow merges a frame identical to the one before into it; to keep
            # one GIF frame per video frame, repeat the previous frame with pixel
            # (0, 0) switched to a palette twin of the same colour.
            image = self._frames[-1].copy()
            index, twin = self._twin
            image.putpixel((0, 0), twin if image.getpixel((0, 0)) == index else index)
            self._frames.append(image)
            return
        image = Image.fromarray(frame).quantize(colors=255, method=Image.Quantize.MEDIANCUT)
        palette = image.getpalette() or []
        index = image.getpixel((0, 0))
        entries = len(palette) // 3
        palette = palette + palette[3 * index : 3 * index + 3]
        image.putpalette(palette)
        self._twin = (index, entries)
        self._frames.append(image)
        self._last = frame.copy()

    def _close(self) -> None:
        if not self._frames:
            raise RenderError(f"no frames to write to {self.path}")
        ends = np.round(np.arange(1, len(self._frames) + 1) / self.fps * 100.0) * 10
        durations = np.diff(np.concatenate([[0.0], ends])).astype(int)
        durations = np.maximum(durations, 10).tolist()  # 0 ms would play as "as fast as possible"
        first, rest = self._frames[0], self._frames[1:]
        try:
            first.save(
                self.path,
                save_all=True,
                append_images=rest,
                duration=durations if rest else durations[0],
                loop=0,
                optimize=False,
                disposal=1,
            )
        except OSError as error:
            raise RenderError(f"cannot write {self.path}: {error}") from None
        finally:
            self._frames = []


class Mp4Writer(FrameWriter):
    """H.264 MP4 through an ``ffmpeg`` subprocess fed raw RGB on stdin.

    Parameters
    ----------
    path : str or Path
        Output file (overwritten).
    size, fps
        As :class:`FrameWriter`; width and height must be even (yuv420p).
    audio : str or Path, optional
        An audio file (WAV, ...) muxed in as AAC. It is padded with silence
        or cut so that the file is exactly as long as the video.
    ffmpeg : str
        The ffmpeg executable (default: ``ffmpeg`` on PATH).
    crf : int
        x264 quality (default 18: visually lossless; lower is better).
    """

    def __init__(
        self,
        path: "str | Path",
        *,
        size: tuple[int, int],
        fps: float,
        audio: "str | Path | None" = None,
        ffmpeg: str = "ffmpeg",
        crf: int = 18,
    ) -> None:
        super().__init__(size=size, fps=fps)
        width, height = self.size
        if width % 2 or height % 2:
            raise ConfigError(f"MP4 (H.264, yuv420p) needs an even width and height, got {width}x{height}")
        self.path = Path(path)
        exe = shutil.which(ffmpeg)
        if exe is None:
            raise RenderError(f"{ffmpeg!r} not found on PATH: install ffmpeg, or write a .gif or a folder of PNGs")
        if audio is not None and not Path(audio).is_file():
            raise ConfigError(f"audio file not found: {audio}")
        self.command = _ffmpeg_command(exe, self.path, size=self.size, fps=self.fps, audio=audio, crf=crf)
        logger.debug("running %s", " ".join(self.command))
        self._process = subprocess.Popen(
            self.command, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )

    def _write(self, frame: np.ndarray) -> None:
        try:
            self._process.stdin.write(frame.tobytes())
        except (BrokenPipeError, OSError):
            self.closed = True
            raise RenderError(f"ffmpeg stopped while writing {self.path}: {self._finish()}") from None

    def _finish(self) -> str:
        """Close ffmpeg's stdin, wait for it, return the tail of its log."""
        try:
            _, err = self._process.communicate(timeout=300)  # closes stdin (EOF ends the video)
        except subprocess.TimeoutExpired:
            self._process.kill()
            _, err = self._process.communicate()
            return "ffmpeg did not finish within 300 s"
        text = (err or b"").decode("utf-8", "replace").strip().splitlines()
        return " | ".join(text[-5:]) or f"exit code {self._process.returncode}"

    def _close(self) -> None:
        message = self._finish()
        if self._process.returncode != 0:
            raise RenderError(f"ffmpeg failed to write {self.path}: {message}")
        if self.frame_count == 0:
            raise RenderError(f"no frames written to {self.path}")


def _ffmpeg_command(exe: str, path: Path, *, size, fps: float, audio, crf: int) -> list[str]:
    width, height = size
    command = [
        exe, "-hide_banner", "-loglevel", "error", "-y",
        "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}", "-framerate", f"{fps:g}",
        "-i", "pipe:0",
    ]  # fmt: skip
    if audio is not None:
        command += ["-i", str(audio)]
    command += ["-map", "0:v:0", "-c:v", "libx264", "-preset", "veryfast", "-crf", str(int(crf)),
                "-pix_fmt", "yuv420p", "-movflags", "+faststart"]  # fmt: skip
    if audio is not None:
        # apad + -shortest: the audio is padded or cut to the video's length
        command += ["-map", "1:a:0", "-c:a", "aac", "-b:a", "160k", "-af", "apad", "-shortest"]
    command.append(str(path))
    return command


def open_frame_writer(
    path: "str | Path",
    *,
    size: tuple[int, int],
    fps: float,
    audio: "str | Path | None" = None,
) -> FrameWriter:
    """The writer the *path* asks for.

    ``*.mp4`` -> :class:`Mp4Writer` (with *audio* muxed in), ``*.gif`` ->
    :class:`GifWriter`, a path ending in ``/`` or an existing directory ->
    :class:`PngFolderWriter`.

    Raises
    ------
    ConfigError
        For any other path, or *audio* with an output that cannot carry it.
    """
    text = str(path)
    target = Path(path)
    if text.endswith(("/", "\\")) or target.is_dir():
        kind = "png"
    else:
        kind = {".mp4": "mp4", ".gif": "gif"}.get(target.suffix.lower())
    if kind is None:
        raise ConfigError(
            f"cannot tell the output type of {text!r}: use a name ending in .mp4 or .gif, "
            "or a folder ending in / for PNG frames"
        )
    if kind == "mp4":
        return Mp4Writer(target, size=size, fps=fps, audio=audio)
    if audio is not None:
        logger.warning("audio %s is only muxed into .mp4 output; ignored for %s", audio, text)
    if kind == "gif":
        return GifWriter(target, size=size, fps=fps)
    return PngFolderWriter(target, size=size, fps=fps)


def write_frames(writer: FrameWriter, frames: Iterable[np.ndarray]) -> int:
    """Write all *frames* and close *writer*; returns the frame count."""
    with writer:
        for frame in frames:
            writer.write(frame)
    return writer.frame_count
