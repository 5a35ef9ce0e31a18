"""``dam-live preview``: headless renders end to end, and its user errors."""

from __future__ import annotations

import json
import shutil
import wave

import numpy as np
import pytest
from PIL import Image

from dam_live.cli import main
from dam_live.cli.preview import parse_size
from dam_live.errors import ConfigError
from dam_live.synth import frame_times
from factories import probe_streams

PHONEMES = [("sil", 0.0, 0.1), ("AA", 0.1, 0.3), ("M", 0.3, 0.4), ("sil", 0.4, 0.5)]


@pytest.fixture
def phonemes(tmp_path):
    path = tmp_path / "p.jsonl"
    path.write_text("".join(json.dumps({"phoneme": p, "start": s, "end": e}) + "\n" for p, s, e in PHONEMES))
    return path


def expected_frames(fps: float, duration: float = 0.5 + 0.3) -> int:
    return len(frame_times(duration, fps))  # last phoneme end + the 0.3 s rest tail


def test_parse_size():
    assert parse_size("640x480") == (640, 480)
    assert parse_size(" 32 X 48 ") == (32, 48)
    for bad in ("640", "axb", "8x8", "99999x10"):
        with pytest.raises(ConfigError):
            parse_size(bad)


@pytest.mark.gl
def test_phonemes_to_gif(tmp_path, phonemes, capsys):
    out = tmp_path / "a.gif"
    code = main(["preview", "--phonemes", str(phonemes), "--headless", "--out", str(out), "--size", "96x80", "--fps", "10"])
    assert code == 0, capsys.readouterr().err
    gif = Image.open(out)
    assert gif.size == (96, 80) and gif.n_frames == expected_frames(10)
    assert f"wrote {expected_frames(10)} frames" in capsys.readouterr().err


@pytest.mark.gl
def test_text_to_png_frames_without_overlay(tmp_path, capsys):
    out = tmp_path / "frames"
    code = main(["preview", "--text", "ah", "--out", f"{out}/", "--size", "64x64", "--fps", "8", "--no-overlay"])
    assert code == 0, capsys.readouterr().err
    pngs = sorted(out.glob("frame_*.png"))
    assert len(pngs) >= 4
    jaws = [np.asarray(Image.open(p)) for p in pngs]
    assert max(np.abs(j.astype(int) - jaws[0]).max() for j in jaws) > 40  # the mouth moved


@pytest.mark.gl
@pytest.mark.skipif(shutil.which("ffprobe") is None, reason="ffmpeg not installed")
def test_phonemes_and_wav_to_mp4(tmp_path, phonemes, capsys):
    wav = tmp_path / "a.wav"
    with wave.open(str(wav), "wb") as handle:
        handle.setnchannels(1), handle.setsampwidth(2), handle.setframerate(8000)
        handle.writeframes(np.zeros(8000, dtype="<i2").tobytes())  # 1.0 s: longer than the phonemes
    out = tmp_path / "a.mp4"
    args = ["preview", "--phonemes", str(phonemes), "--wav", str(wav), "--headless", "--out", str(out)]
    assert main([*args, "--size", "64x48", "--fps", "12"]) == 0, capsys.readouterr().err
    streams = probe_streams(out)
    assert set(streams) == {"video", "audio"}
    assert (streams["video"]["width"], streams["video"]["height"]) == (64, 48)
    assert int(streams["video"]["nb_read_frames"]) == len(frame_times(1.0, 12))  # as long as the audio


def test_user_errors_are_reported_not_raised(tmp_path, phonemes, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    cases = [
        (["--phonemes", str(phonemes)], "set DISPLAY"),
        (["--phonemes", str(phonemes), "--headless"], "--headless needs --out"),
        (["--phonemes", str(phonemes), "--out", "x.avi"], ".mp4 or .gif"),
        (["--phonemes", str(phonemes), "--out", "x.gif", "--size", "big"], "--size"),
        (["--phonemes", str(phonemes), "--out", "x.gif", "--fps", "0"], "--fps"),
        (["--phonemes", str(phonemes), "--out", "x.mp4", "--wav", str(tmp_path / "none.wav")], "not found"),
        (["--connect", "http://nowhere", "--out", "x.gif"], "ws://"),
    ]
    for extra, message in cases:
        assert main(["preview", *extra]) == 1, extra
        err = capsys.readouterr().err
        assert "dam-live preview: error:" in err and message in err, (extra, err)
