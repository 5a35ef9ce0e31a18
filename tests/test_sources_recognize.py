"""Tests of dam_live.sources.recognize: pocketsphinx's phone decoder on real GRID audio."""

from __future__ import annotations

import numpy as np
import pytest

from dam_live.errors import AudioError
from dam_live.events import PhonemeEvent
from dam_live.io.textgrid import read_phones
from dam_live.io.wav import read_wav
from dam_live.phonemes import PHONEMES, SILENCE
from dam_live.sources.align import compare_alignments
from dam_live.sources.recognize import PhoneRecognizer, make_phone_decoder, recognize_samples

pytestmark = pytest.mark.data


@pytest.fixture(scope="module")
def decoder():
    pytest.importorskip("pocketsphinx")
    return make_phone_decoder()


@pytest.fixture(scope="module")
def utterance(grid_dir):
    samples, rate = read_wav(grid_dir / "bbaf3s.wav")
    return samples, rate, read_phones(grid_dir / "bbaf3s.TextGrid")


def _check_cover(events, duration):
    assert events[0].start == 0.0
    assert events[-1].end == pytest.approx(duration, abs=1e-6)
    for a, b in zip(events, events[1:]):
        assert a.end == pytest.approx(b.start, abs=1e-9)
        assert not (a.phoneme == b.phoneme == SILENCE)
    assert all(e.phoneme in PHONEMES or e.phoneme == SILENCE for e in events)


def _speech_mask(intervals, times):
    """True where a (start, end, label) interval covering t is speech."""
    mask = np.zeros(times.size, bool)
    for start, end, label in intervals:
        if label != SILENCE:
            mask |= (times >= start) & (times < end)
    return mask


def _intervals(events, end=None):
    ends = [e.end for e in events] if end is None else [b.start for b in events[1:]] + [end]
    return [(e.start, stop, e.phoneme) for e, stop in zip(events, ends)]


def test_offline_recognition_covers_the_audio_and_finds_the_speech(decoder, utterance):
    samples, rate, reference = utterance
    events = recognize_samples(samples, rate, decoder=decoder)
    _check_cover(events, samples.size / rate)
    speech = [e for e in events if e.phoneme != SILENCE]
    assert len(speech) >= 8  # "bin blue at f three soon": 16 phones
    # Speech where the aligned speech is, silence where it is silent.
    times = np.arange(0.005, samples.size / rate, 0.01)
    agree = _speech_mask(_intervals(reference), times) == _speech_mask(_intervals(events), times)
    assert agree.mean() > 0.8
def test_resampled_input_gives_nearly_the_same_phones(decoder, utterance):
    from scipy.signal import resample_poly

    samples, rate, _ = utterance
    a = recognize_samples(samples, rate, decoder=decoder)
    b = recognize_samples(resample_poly(samples, 3, 1), 48000, decoder=decoder)
    agreement = compare_alignments([(e.start, e.end, e.phoneme) for e in a], [(e.start, e.end, e.phoneme) for e in b])
    assert agreement["frame_agreement"] > 0.8


def test_streaming_commits_onsets_in_order_and_offline_closes_the_same_phones(utterance):
    samples, rate, _ = utterance
    recognizer = PhoneRecognizer(sample_rate=rate, t0=10.0, decoder=make_phone_decoder())
    events, delays = [], []
    for k in range(0, samples.size, 320):  # 20 ms chunks
        for event in recognizer.feed(samples[k : k + 320]):
            delays.append(recognizer.position - (event.start - 10.0))
            events.append(event)
    events += recognizer.finish()
    assert all(e.end is None for e in events)  # onset-only: the next onset closes each
    starts = [e.start for e in events]
    assert starts == sorted(starts) and len(set(starts)) == len(starts)
    assert starts[0] >= 10.0 and events[-1].phoneme == SILENCE
    assert all(a.phoneme != b.phoneme for a, b in zip(events, events[1:]))
    assert 0 < np.median(delays) < 0.3  # known a little after it starts, not at the end of the file
    stats = recognizer.stats()
    assert stats["samples"] == samples.size and stats["events"] <= len(events)
    assert recognizer.finish() == []
    # A whole file gives the phones a live stream of it gets (a fresh decoder each:
    # the cepstral mean adapts from one utterance to the next).
    offline = recognize_samples(samples, rate, decoder=make_phone_decoder())
    closed = _intervals(events, end=10.0 + samples.size / rate)
    merged = []
    for start, end, label in closed:
        if end - start < 1e-9:
            continue
        if merged and merged[-1][2] == label == SILENCE:
            merged[-1] = (merged[-1][0], end, label)
        else:
            merged.append((start, end, label))
    assert [(round(s - 10.0, 6), round(e - 10.0, 6), p) for s, e, p in merged] == [
        (round(e.start, 6), round(e.end, 6), e.phoneme) for e in offline
    ]


def test_stability_delays_commits(decoder, utterance):
    samples, rate, _ = utterance

    def median_delay(stability):
        recognizer = PhoneRecognizer(sample_rate=rate, stability=stability, decoder=decoder)
        delays = []
        for k in range(0, samples.size, 320):
            delays += [recognizer.position - e.start for e in recognizer.feed(samples[k : k + 320])]
        recognizer.finish()
        return np.median(delays)

    assert median_delay(0.1) >= median_delay(0.0) + 0.05


def test_bad_audio_is_refused_not_decoded(decoder):
    recognizer = PhoneRecognizer(decoder=decoder)
    assert all(e.phoneme == SILENCE for e in recognizer.feed(np.zeros(1600)))  # silence, or nothing yet
    with pytest.raises(AudioError, match="NaN"):
        recognizer.feed(np.array([0.0, np.nan]))
    recognizer.feed(np.ones(800))  # clipping is counted, not refused
    assert recognizer.stats()["clipped"] == 800
    recognizer.finish()
    with pytest.raises(AudioError, match="finished"):
        recognizer.feed(np.zeros(10))
    with pytest.raises(AudioError, match="no samples"):
        recognize_samples(np.zeros(0), 16000, decoder=decoder)
    with pytest.raises(AudioError, match="stability"):
        PhoneRecognizer(stability=-1, decoder=decoder)


def test_the_insertion_penalty_reaches_the_decoder_and_is_checked(utterance):
    pytest.importorskip("pocketsphinx")
    samples, rate, _ = utterance

    def speech_phones(penalty):
        events = recognize_samples(samples, rate, decoder=make_phone_decoder(insertion_penalty=penalty))
        return sum(e.phoneme != SILENCE for e in events)

    # a heavier penalty (a smaller probability per phone): fewer phones
    assert speech_phones(1e-12) < speech_phones(1e-4) < speech_phones(1.0)
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(AudioError, match="insertion_penalty"):
            make_phone_decoder(insertion_penalty=bad)


def test_silence_and_noise_give_no_speech_phones(decoder, rng):
    events = recognize_samples(np.zeros(16000), 16000, decoder=decoder)
    assert [e.phoneme for e in events] == [SILENCE]
    assert isinstance(events[0], PhonemeEvent)


class _ScriptedDecoder:
    """A stand-in for pocketsphinx's Decoder that replays hypotheses (unit test of the commit rule)."""

    class _Seg:
        def __init__(self, word, start, end):
            self.word, self.start_frame, self.end_frame = word, start, end

    def __init__(self, hypotheses):
        self.hypotheses = list(hypotheses)
        self.current = []

    def start_utt(self):
        pass

    def end_utt(self):
        pass

    def process_raw(self, data, full_utt=False):
        if self.hypotheses:
            self.current = self.hypotheses.pop(0)

    def seg(self):
        return [self._Seg(*s) for s in self.current]


def test_an_open_phone_relabelled_by_the_decoder_hands_over_one_frame_later():
    hypotheses = [
        [("SIL", 0, 9)],
        [("SIL", 0, 9), ("B", 10, 14)],
        [("SIL", 0, 9), ("B", 10, 14), ("AA", 15, 19)],
        [("SIL", 0, 9), ("B", 10, 14), ("AA", 15, 24), ("TH", 25, 29)],
        [("SIL", 0, 9), ("B", 10, 14), ("AA", 15, 21), ("SIL", 22, 34)],  # TH was a pause
        [("SIL", 0, 9), ("B", 10, 14), ("AA", 15, 21), ("SIL", 22, 39)],
    ]
    recognizer = PhoneRecognizer(decoder=_ScriptedDecoder(hypotheses), t0=1.0)
    events = []
    for _ in hypotheses:
        events += recognizer.feed(np.zeros(800))  # 50 ms per hypothesis
    assert [(e.phoneme, round(e.start - 1.0, 3)) for e in events] == [
        ("sil", 0.0), ("B", 0.1), ("AA", 0.15), ("TH", 0.25), ("sil", 0.26),
    ]  # fmt: skip
    assert recognizer.stats()["revised"] == 1


def test_stability_waits_for_a_phone_to_persist():
    hypotheses = [
        [("SIL", 0, 4)],
        [("SIL", 0, 4), ("M", 5, 9)],
        [("SIL", 0, 4), ("N", 5, 14)],  # M was not stable: never committed
        [("SIL", 0, 4), ("N", 5, 19)],
        [("SIL", 0, 4), ("N", 5, 24)],
    ]
    recognizer = PhoneRecognizer(decoder=_ScriptedDecoder(hypotheses), stability=0.1)
    got = []
    for _ in hypotheses:
        got.append([(e.phoneme, round(e.start, 3)) for e in recognizer.feed(np.zeros(800))])
    # sil first seen at 0.05 s, committed at 0.15 s; N first seen at 0.15 s, committed at 0.25 s.
    assert got == [[], [], [("sil", 0.0)], [], [("N", 0.05)]]
