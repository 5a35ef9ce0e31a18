"""PNG-folder, GIF and MP4 frame writers (no GL: synthetic frames)."""

from __future__ import annotations

import shutil
import wave
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dam_live.errors import ConfigError, RenderError
from dam_live.io.media import probe_media
from dam_live.preview.writers import (
    GifWriter,
    Mp4Writer,
    PngFolderWriter,
    open_frame_writer,
    write_frames,
)

needs_ffmpeg = pytest.mark.skipif(
    shutil.which("ffmpeg") is None or shutil.which("ffprobe") is None, reason="ffmpeg/ffprobe not installed"
)


def frames(count: int, size=(64, 48)):
    """Frames that differ (a moving bar), so encoders cannot merge them."""
    width, height = size
    for i in range(count):
        image = np.full((height, width, 3), 40, dtype=np.uint8)
        x = (i * 5) % width
        image[:, x : x + 6] = (250, 200, 60)
        image[: height // 4, :, 2] = 200
        yield image


def ffprobe(path: Path) -> dict:
    """ffprobe's streams and format of *path*, with counted frames (``nb_read_frames``)."""
    return probe_media(path, count_frames=True)


def write_wav(path: Path, seconds: float, rate: int = 16000) -> None:
    t = np.arange(int(seconds * rate)) / rate
    samples = (0.3 * np.sin(2 * np.pi * 440 * t) * 32767).astype("<i2")
    with wave.open(str(path), "wb") as handle:
        handle.setnchannels(1)
        handle.setsampwidth(2)
        handle.setframerate(rate)
        handle.writeframes(samples.tobytes())


def test_png_folder_gets_one_numbered_png_per_frame(tmp_path):
    folder = tmp_path / "out" / "frames"
    count = write_frames(PngFolderWriter(folder, size=(64, 48), fps=25), frames(7))
    assert count == 7
    names = sorted(p.name for p in folder.iterdir())
    assert names == [f"frame_{i:05d}.png" for i in range(7)]
    first = Image.open(folder / names[0])
    assert first.size == (64, 48) and first.mode == "RGB"
    np.testing.assert_array_equal(np.asarray(first), next(frames(1)))


def test_gif_has_the_frame_count_size_and_timing(tmp_path):
    path = tmp_path / "a.gif"
    assert write_frames(GifWriter(path, size=(64, 48), fps=30), frames(9)) == 9
    gif = Image.open(path)
    assert gif.size == (64, 48) and gif.n_frames == 9
    total = 0
    for i in range(gif.n_frames):
        gif.seek(i)
        total += gif.info["duration"]
    assert total == 300  # 9 frames at 30 fps = 0.3 s, kept exact despite 10 ms steps
    gif.seek(0)
    assert np.abs(np.asarray(gif.convert("RGB")).astype(int) - next(frames(1))).max() < 30


def test_gif_keeps_repeated_frames(tmp_path):
    path = tmp_path / "still.gif"
    still = next(frames(1))
    write_frames(GifWriter(path, size=(64, 48), fps=10), [still] * 5 + list(frames(2)))
    gif = Image.open(path)
    assert gif.n_frames == 7
    for i in range(5):
        gif.seek(i)
        assert np.abs(np.asarray(gif.convert("RGB")).astype(int) - still).max() < 30


@needs_ffmpeg
def test_mp4_has_the_frame_count_size_and_rate(tmp_path):
    path = tmp_path / "a.mp4"
    assert write_frames(Mp4Writer(path, size=(64, 48), fps=25), frames(12)) == 12
    info = ffprobe(path)
    (video,) = info["streams"]
    assert video["codec_type"] == "video"
    assert (video["width"], video["height"]) == (64, 48)
    assert int(video["nb_read_frames"]) == 12
    assert video["r_frame_rate"] == "25/1"


@needs_ffmpeg
@pytest.mark.parametrize("audio_seconds", [0.3, 2.0])  # shorter and longer than the video
def test_mp4_muxes_audio_cut_or_padded_to_the_video(tmp_path, audio_seconds):
    wav = tmp_path / "a.wav"
    write_wav(wav, audio_seconds)
    path = tmp_path / "a.mp4"
    write_frames(Mp4Writer(path, size=(64, 48), fps=20, audio=wav), frames(20))  # 1.0 s
    info = ffprobe(path)
    kinds = sorted(s["codec_type"] for s in info["streams"])
    assert kinds == ["audio", "video"]
    video = next(s for s in info["streams"] if s["codec_type"] == "video")
    audio = next(s for s in info["streams"] if s["codec_type"] == "audio")
    assert int(video["nb_read_frames"]) == 20
    assert abs(float(audio["duration"]) - 1.0) < 0.1


def test_mp4_needs_even_sizes_and_an_existing_audio_file(tmp_path):
    with pytest.raises(ConfigError, match="even"):
        Mp4Writer(tmp_path / "a.mp4", size=(65, 48), fps=25)
    with pytest.raises(ConfigError, match="audio file not found"):
        Mp4Writer(tmp_path / "a.mp4", size=(64, 48), fps=25, audio=tmp_path / "missing.wav")


def test_missing_ffmpeg_is_a_clear_render_error(tmp_path):
    with pytest.raises(RenderError, match="not found on PATH"):
        Mp4Writer(tmp_path / "a.mp4", size=(64, 48), fps=25, ffmpeg="no-such-ffmpeg-binary")


@needs_ffmpeg
def test_ffmpeg_failure_is_reported_with_its_message(tmp_path):
    path = tmp_path / "no-such-dir" / "a.mp4"
    writer = Mp4Writer(path, size=(64, 48), fps=25)
    with pytest.raises(RenderError, match="ffmpeg"):
        with writer:
            for frame in frames(200):
                writer.write(frame)


def test_frames_of_the_wrong_shape_are_refused(tmp_path):
    writer = GifWriter(tmp_path / "a.gif", size=(64, 48), fps=10)
    with pytest.raises(RenderError, match="shape"):
        writer.write(np.zeros((64, 48, 3), dtype=np.uint8))
    with pytest.raises(RenderError, match="uint8"):
        writer.write(np.zeros((48, 64, 3), dtype=np.float32))
    writer.write(next(frames(1)))
    writer.close()
    writer.close()  # twice is fine
    with pytest.raises(RenderError, match="after close"):
        writer.write(next(frames(1)))


def test_an_empty_gif_is_an_error(tmp_path):
    with pytest.raises(RenderError, match="no frames"):
        GifWriter(tmp_path / "a.gif", size=(8, 8), fps=10).close()


@pytest.mark.parametrize(
    ("name", "kind"),
    [("clip.mp4", Mp4Writer), ("clip.GIF", GifWriter), ("frames/", PngFolderWriter)],
)
def test_open_frame_writer_picks_by_path(tmp_path, name, kind):
    if kind is Mp4Writer and shutil.which("ffmpeg") is None:
        pytest.skip("ffmpeg not installed")
    target = f"{tmp_path}/{name}"
    writer = open_frame_writer(target, size=(64, 48), fps=10)
    assert isinstance(writer, kind)
    write_frames(writer, frames(2))


def test_open_frame_writer_takes_an_existing_folder_and_refuses_other_names(tmp_path):
    assert isinstance(open_frame_writer(tmp_path, size=(8, 8), fps=10), PngFolderWriter)
    with pytest.raises(ConfigError, match=r"\.mp4 or \.gif"):
        open_frame_writer(tmp_path / "clip.avi", size=(8, 8), fps=10)
    with pytest.raises(ConfigError, match="fps"):
        open_frame_writer(tmp_path / "clip.gif", size=(8, 8), fps=0)
