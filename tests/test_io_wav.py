"""WAV files with the stdlib wave module (dam_live.io.wav)."""

from __future__ import annotations

import wave

import numpy as np
import pytest
from factories import write_pcm_wav

from dam_live.errors import DataError
from dam_live.io.wav import read_wav, write_wav


@pytest.mark.parametrize("width", [1, 2, 3, 4])
def test_read_wav_widths_and_stereo(tmp_path, width):
    t = np.arange(800) / 8000
    left = 0.5 * np.sin(2 * np.pi * 440 * t)
    stereo = np.stack([left, -0.5 * left + 0.25], axis=1)
    path = tmp_path / "tone.wav"
    write_pcm_wav(path, stereo, 8000, width)
    samples, rate = read_wav(path)
    assert rate == 8000 and samples.shape == (800,)
    np.testing.assert_allclose(samples, stereo.mean(axis=1), atol=2.0 / (1 << (8 * width - 1)))


def test_read_wav_errors(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        read_wav(tmp_path / "none.wav")
    bad = tmp_path / "bad.wav"
    bad.write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunk")
    with pytest.raises(DataError, match=r"bad\.wav: not a PCM WAV file.*ffmpeg"):
        read_wav(bad)
    empty = tmp_path / "empty.wav"
    write_pcm_wav(empty, np.zeros(0), 16000)
    with pytest.raises(DataError, match="no samples"):
        read_wav(empty)


def test_write_wav_round_trip(rng, tmp_path):
    pcm = rng.integers(-32768, 32768, 2205).astype(np.int16)
    path = write_wav(tmp_path / "x.wav", pcm, 22050)
    assert path == tmp_path / "x.wav"
    with wave.open(str(path), "rb") as handle:
        assert (handle.getnchannels(), handle.getsampwidth(), handle.getframerate()) == (1, 2, 22050)
        data = np.frombuffer(handle.readframes(handle.getnframes()), dtype="<i2")
    assert np.array_equal(data, pcm)
    samples, rate = read_wav(path)
    assert rate == 22050 and np.array_equal(samples, pcm / 32768.0)


def test_write_wav_errors(tmp_path):
    pcm = np.zeros(100, dtype=np.int16)
    with pytest.raises(DataError, match=r"x\.wav: cannot write WAV"):
        write_wav(tmp_path / "missing-dir" / "x.wav", pcm, 16000)
    with pytest.raises(DataError, match=r"expected mono PCM of shape \(N,\), got \(100, 2\)"):
        write_wav(tmp_path / "x.wav", np.zeros((100, 2)), 16000)
    with pytest.raises(DataError, match="sample_rate must be a positive"):
        write_wav(tmp_path / "x.wav", pcm, 0)
    assert not (tmp_path / "x.wav").exists()
