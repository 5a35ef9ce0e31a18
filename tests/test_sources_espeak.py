"""libespeak-ng through ctypes: audio, phoneme events, WAV output."""

from __future__ import annotations

import wave

import numpy as np
import pytest

from dam_live.errors import TTSError
from dam_live.phonemes import PHONEMES
from dam_live.sources.espeak import espeak_available, play_pcm, speak

pytestmark = pytest.mark.skipif(not espeak_available(), reason="libespeak-ng is not installed")


def test_map_gives_m_ae_p():
    speech = speak("map")
    spoken = [e.phoneme for e in speech.events if e.phoneme != "sil"]
    assert spoken == ["M", "AE", "P"]
    assert [r[2] for r in speech.raw if r[0] == "phoneme" and r[2]] == ["m", "æ", "p"]
    assert [w.word for w in speech.words] == ["map"]


def test_events_are_monotonic_and_cover_the_audio():
    speech = speak("Hello world, this is a test of the live lip sync engine.")
    assert speech.sample_rate == 22050
    assert speech.pcm.dtype == np.int16 and speech.pcm.ndim == 1
    assert 1.5 < speech.duration < 6.0
    assert np.abs(speech.pcm).max() > 1000  # not silence
    events = speech.events
    assert events[0].start == 0.0
    # The events end with silence lasting past the audio: the mouth rests after speaking.
    spoken_end = max(e.end for e in events if e.phoneme != "sil")
    assert events[-1].phoneme == "sil" and events[-1].start == pytest.approx(spoken_end)
    assert events[-1].end >= max(speech.duration, spoken_end + 0.5) - 1e-9
    for before, after in zip(events, events[1:]):
        assert after.start == pytest.approx(before.end)  # contiguous
        assert after.end > after.start
    assert all(e.phoneme in PHONEMES for e in events)
    onsets = [r[1] for r in speech.raw if r[0] == "phoneme"]
    assert onsets == sorted(onsets)
    assert speech.unknown == 0
    # The pause at the comma is silence, and the words come in order.
    assert "sil" in [e.phoneme for e in events[1:-1]]
    assert [w.word for w in speech.words][:2] == ["Hello", "world"]
    assert [e.phoneme for e in events if e.phoneme != "sil"][:8] == ["HH", "AH", "L", "OW", "W", "ER", "L", "D"]


def test_rate_changes_the_duration():
    slow = speak("one two three four", rate=120)
    fast = speak("one two three four", rate=300)
    assert fast.duration < 0.7 * slow.duration


def test_wav_round_trip(tmp_path):
    speech = speak("map")
    path = speech.write_wav(tmp_path / "map.wav")
    with wave.open(str(path), "rb") as wav:
        assert (wav.getnchannels(), wav.getsampwidth(), wav.getframerate()) == (1, 2, 22050)
        data = np.frombuffer(wav.readframes(wav.getnframes()), dtype="<i2")
    assert np.array_equal(data, speech.pcm)
    with pytest.raises(TTSError):
        speech.write_wav(tmp_path / "missing-dir" / "x.wav")


@pytest.mark.parametrize("text", ["", "   ", "x" * 30000])
def test_bad_texts(text):
    with pytest.raises(TTSError):
        speak(text)


def test_bad_voice_and_rate():
    with pytest.raises(TTSError, match="voice"):
        speak("hello", voice="no-such-voice-xx")
    with pytest.raises(TTSError, match="rate"):
        speak("hello", rate=5)
    assert [e.phoneme for e in speak("map").events if e.phoneme != "sil"] == ["M", "AE", "P"]  # still works


def test_play_pcm_never_raises():
    assert play_pcm(np.zeros(100, np.int16), 22050) in (True, False)
