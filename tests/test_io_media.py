"""ffprobe and ffmpeg on media files (dam_live.io.media)."""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pytest
from factories import write_pcm_wav

from dam_live.errors import DataError, TrackError
from dam_live.io.media import audio_duration, audio_to_wav, parse_number, parse_rate, probe_media, require_tool
from dam_live.io.wav import read_wav

needs_ffmpeg = pytest.mark.skipif(
    shutil.which("ffmpeg") is None or shutil.which("ffprobe") is None, reason="ffmpeg/ffprobe not installed"
)


def tone(seconds: float, rate: int = 16000) -> np.ndarray:
    t = np.arange(round(seconds * rate)) / rate
    return 0.3 * np.sin(2 * np.pi * 440 * t)


def write_float_wav(path, samples: np.ndarray, rate: int) -> None:
    """A 32-bit IEEE float WAV (format 3): the wave module cannot read it, ffmpeg can."""
    data = np.asarray(samples, dtype="<f4").tobytes()
    fmt = struct.pack("<HHIIHH", 3, 1, rate, rate * 4, 4, 32)
    body = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt + b"data" + struct.pack("<I", len(data)) + data
    path.write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)


def test_parse_rate_and_number():
    assert parse_rate("25/1") == 25.0 and parse_rate("30000/1001") == pytest.approx(29.97, abs=1e-3)
    assert parse_rate("24") == 24.0
    assert [parse_rate(v) for v in ("0/0", "N/A", "", None, "1/0", "x/2", "-25/1")] == [None] * 7
    assert parse_number("2.980000") == 2.98 and parse_number(90) == 90.0
    assert [parse_number(v) for v in ("N/A", None, "nan", "inf", {})] == [None] * 5


def test_missing_tools_raise_the_callers_error(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # nothing on PATH
    with pytest.raises(DataError, match=r"^ffprobe is not installed \(apt-get install ffmpeg\)$"):
        require_tool("ffprobe")
    with pytest.raises(TrackError, match="ffmpeg is not installed"):
        require_tool("ffmpeg", tool_error=TrackError)
    with pytest.raises(DataError, match="not installed .*; it is needed to read it"):
        require_tool("ffprobe", needed="to read it")
    media = tmp_path / "a.mp3"
    media.write_bytes(b"\xff\xfb" * 100)
    with pytest.raises(TrackError, match="ffprobe is not installed"):
        probe_media(media, tool_error=TrackError)
    with pytest.raises(DataError, match=r"ffprobe is not installed .*needed to read .*a\.mp3, which is not a PCM WAV"):
        audio_duration(media)
    with pytest.raises(TrackError, match="ffmpeg is not installed"):
        audio_to_wav(media, tmp_path / "out.wav", tool_error=TrackError)
    # A PCM WAV needs no tool.
    wav = tmp_path / "a.wav"
    write_pcm_wav(wav, tone(0.5, 8000), 8000)
    assert audio_duration(wav) == 0.5


def test_missing_and_unreadable_files_are_data_errors(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        probe_media(tmp_path / "none.mp4")
    with pytest.raises(DataError, match="no such file"):
        audio_duration(tmp_path / "none.wav")
    with pytest.raises(DataError, match="no such file"):
        audio_to_wav(tmp_path / "none.mp4", tmp_path / "out.wav")
    with pytest.raises(DataError, match="cannot read"):
        audio_duration(tmp_path)  # a folder


@needs_ffmpeg
def test_probe_media_describes_streams_and_format(tmp_path):
    wav = tmp_path / "a.wav"
    write_pcm_wav(wav, tone(1.0), 16000)
    info = probe_media(wav)
    (stream,) = info["streams"]
    assert stream["codec_type"] == "audio" and stream["sample_rate"] == "16000"
    assert float(info["format"]["duration"]) == pytest.approx(1.0)
    assert "nb_read_frames" not in stream and "nb_read_frames" in probe_media(wav, count_frames=True)["streams"][0]
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not media at all" * 10)
    with pytest.raises(DataError, match=r"junk\.mp4: ffprobe cannot read it"):
        probe_media(junk)


@needs_ffmpeg
def test_audio_duration_of_wav_and_other_files(tmp_path):
    wav = tmp_path / "a.wav"
    write_pcm_wav(wav, tone(0.75), 16000)
    assert audio_duration(wav) == 0.75
    floats = tmp_path / "float.wav"  # not PCM: ffprobe measures it
    write_float_wav(floats, tone(1.25), 16000)
    assert audio_duration(floats) == pytest.approx(1.25, abs=1e-3)
    junk = tmp_path / "junk.mp3"
    junk.write_bytes(b"not media at all" * 10)
    with pytest.raises(DataError, match="junk.mp3"):
        audio_duration(junk)


@needs_ffmpeg
@pytest.mark.parametrize("delay", [0.0, 0.25, -0.25])
def test_audio_to_wav_converts_and_shifts(tmp_path, delay):
    source = tmp_path / "stereo.wav"
    stereo = np.stack([tone(1.0, 22050), tone(1.0, 22050)], axis=1)
    write_pcm_wav(source, stereo, 22050)
    out = audio_to_wav(source, tmp_path / "out.wav", sample_rate=16000, delay=delay)
    assert out == tmp_path / "out.wav"
    samples, rate = read_wav(out)
    assert rate == 16000
    assert len(samples) / rate == pytest.approx(1.0 + delay, abs=0.01)
    if delay > 0:
        assert np.abs(samples[: int(0.2 * rate)]).max() < 1e-3  # silence first
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not media at all" * 10)
    with pytest.raises(TrackError, match=r"ffmpeg could not extract the audio of .*junk\.mp4"):
        audio_to_wav(junk, tmp_path / "x.wav", tool_error=TrackError)
