"""The shipped default model (dam_live/models/default.json) as a user sees it.

An idle stream shows the rest pose, which is the recorded face settled
after speech; away from speech the mouth stays near the recorded face in
silence (before speech, as the data's leading silences show it; after it,
as its trailing silences settle), however long the silence;
every dominance reaches zero continuously, so the output has no jumps (it
gets finer as frames get closer, which a jump would not); its speed limit
keeps every channel within 0.05 between frames 10 ms apart, offline,
streaming and through interrupts; and streaming at the live lookahead
gives exactly the offline output, with no phoneme late.
"""

from __future__ import annotations

import numpy as np
import pytest

from dam_live.events import PhonemeEvent
from dam_live.live.runner import DEFAULT_LOOKAHEAD
from dam_live.model import LEAD_SILENCE, load_default_model
from dam_live.phonemes import PHONEMES
from dam_live.stream import StreamingEvaluator
from dam_live.synth import frame_times, synthesize

MODEL = load_default_model()
#: The dominance mix alone, without the output's speed limit.
RAW = MODEL.replace(max_speed=None)
#: The most any channel may move between frames 10 ms apart (issue 11).
MAX_STEP_10MS = 0.05
#: Away from speech the mouth stays this close to the recorded face in silence
#: (per channel; the data's own silence frames spread several times wider).
NEAR_SILENCE = 0.05


def _silence_pose() -> np.ndarray:
    """The mean recorded face over every silence frame of the training data."""
    return np.asarray(MODEL.metadata["training"]["silence_pose"], np.float64)


@pytest.fixture(scope="module")
def grid_test_utterances(grid_dir):
    """The held-out test utterances of the shared data (the split the model never saw)."""
    from dam_live.io.dataset import load_dataset
    from dam_live.train.split import split_utterances

    utterances, _ = load_dataset(grid_dir, channels=list(MODEL.channels))
    return split_utterances(utterances, test_fraction=0.2)[1]


@pytest.fixture(scope="module")
def recorded_silence(grid_dir) -> dict[str, np.ndarray]:
    """The recorded face in silence, from the shared data: before speech (the
    leading silences, before their last silence_hold seconds) and settled
    after it (the trailing silences, after their first silence_hold seconds)."""
    from dam_live.io.dataset import load_dataset

    utterances, _ = load_dataset(grid_dir, channels=list(MODEL.channels))
    before, after = [], []
    hold = MODEL.silence_hold
    for u in utterances:
        first, last = u.events[0], u.events[-1]
        if first.phoneme == "sil":
            before.append(u.values[u.times < first.end - hold])
        if last.phoneme == "sil":
            after.append(u.values[u.times >= last.start + hold])
    return {"before": np.concatenate(before).mean(axis=0), "after": np.concatenate(after).mean(axis=0)}


def _channel(name: str) -> int:
    return MODEL.channels.index(name)


def _utterance(lead: float, trail: float) -> tuple[list[PhonemeEvent], float, float]:
    """*lead* s of silence, "map it" (M AA P IH T), *trail* s of silence; and when speech starts and ends."""
    events, t = [PhonemeEvent("sil", 0.0, lead)], lead
    for phoneme, d in [("M", 0.07), ("AA", 0.14), ("P", 0.08), ("IH", 0.1), ("T", 0.06)]:
        events.append(PhonemeEvent(phoneme, t, t + d))
        t += d
    events.append(PhonemeEvent("sil", t, t + trail))
    return events, lead, t


def _adversarial(rng: np.random.Generator, n: int = 30) -> list[PhonemeEvent]:
    """Random phonemes with long silences, 3-20 ms blips and phonemes up to 3 s long."""
    events = [PhonemeEvent("sil", 0.0, float(rng.uniform(0.05, 3.0)))]
    t = events[0].end
    for _ in range(n):
        phoneme = "sil" if rng.random() < 0.15 else str(rng.choice(PHONEMES[1:]))
        d = float(rng.choice([rng.uniform(0.003, 0.02), rng.uniform(0.02, 0.3), rng.uniform(0.5, 3.0)],
                             p=[0.25, 0.6, 0.15]))
        events.append(PhonemeEvent(phoneme, t, t + d))
        t += d
    events.append(PhonemeEvent("sil", t, t + float(rng.uniform(0.05, 3.0))))
    return events


def test_the_shipped_model_has_the_edge_options():
    # no animeme extrapolates, every dominance tapers to zero, silences rest away from speech
    assert MODEL.clamp <= 0.5 and MODEL.taper and MODEL.silence_hold > 0
    assert LEAD_SILENCE in MODEL.classes and MODEL.anticipation_limit == DEFAULT_LOOKAHEAD
    assert MODEL.max_speed is not None and MODEL.max_speed * 0.01 <= MAX_STEP_10MS


def test_an_idle_stream_shows_the_rest_pose_which_is_the_face_settled_after_speech(recorded_silence):
    stream = StreamingEvaluator(MODEL)
    np.testing.assert_array_equal(stream.frame(0.0), MODEL.rest_pose)
    # fitted on the fitting utterances' settled frames; these are all 789 utterances'
    assert np.abs(MODEL.rest_pose - recorded_silence["after"]).max() <= 0.01
    assert np.abs(MODEL.rest_pose - _silence_pose()).max() <= NEAR_SILENCE


# Trailing silences as long as the data's (about 1 s) or longer. After a shorter final silence
# (0.3-0.5 s) the last phonemes' tails keep a channel up to 0.09 away until their carry-over
# window closes, 1.5 s after they end (MODEL_CARD.md, Limitations); the mouth reaches the rest
# pose all the same (the next test).
@pytest.mark.parametrize("lead, trail", [(0.3, 1.0), (1.0, 1.0), (3.0, 1.5), (0.5, 3.0)])
def test_away_from_speech_the_mouth_stays_near_the_recorded_silence(recorded_silence, lead, trail):
    events, start, end = _utterance(lead, trail)
    times = frame_times(events[-1].end + 2.0, 100.0)
    frames = synthesize(MODEL, events, times)
    hold = MODEL.silence_hold
    # before the breath that leads into speech, and after the lips have settled
    before, after = times < start - hold, times > end + hold
    if before.any():
        assert np.abs(frames[before] - recorded_silence["before"]).max() <= NEAR_SILENCE
    if after.any():
        assert np.abs(frames[after] - recorded_silence["after"]).max() <= NEAR_SILENCE
    jaw = _channel("JawOpen")
    speaking = (times > start) & (times < end)
    assert frames[speaking, jaw].max() > _silence_pose()[jaw] + 0.1  # and it does speak
    np.testing.assert_allclose(frames[-1], MODEL.rest_pose, atol=0.01)  # at rest once it has faded


def test_a_vowel_before_silence_eases_out_without_a_snap():
    # The old model dropped JawOpen from 0.20 to 0.03 in 10 ms here (the vowel cut at its truncation).
    events = [PhonemeEvent("sil", 0.0, 0.5), PhonemeEvent("B", 0.5, 0.58), PhonemeEvent("AA", 0.58, 0.78),
              PhonemeEvent("sil", 0.78, 2.5)]
    times = frame_times(2.5, 100.0)
    jaw = synthesize(MODEL, events, times)[:, _channel("JawOpen")]
    assert jaw.max() > _silence_pose()[_channel("JawOpen")] + 0.1
    after = times > 0.78
    assert np.abs(np.diff(jaw[after])).max() < 0.05


@pytest.mark.parametrize("trail", [0.3, 0.5])
def test_after_a_short_final_silence_the_mouth_still_comes_to_rest(trail):
    events, _, end = _utterance(0.5, trail)
    times = frame_times(end + 5.0, 100.0)
    frames = synthesize(MODEL, events, times)
    assert np.abs(frames[times > end + 3.0] - MODEL.rest_pose).max() <= 1e-3  # every tail has ended
    # exactly, once every phoneme's carry-over window has closed (the silence's too: there is nothing after it)
    assert MODEL.carryover_limit is not None
    closed = times > events[-1].end + MODEL.carryover_limit
    np.testing.assert_allclose(frames[closed], np.broadcast_to(MODEL.rest_pose, frames[closed].shape), atol=1e-12)


def test_nothing_reaches_further_back_than_the_live_lookahead(recorded_silence):
    # The old model opened the jaw 0.13 a second before speech started, from the speech's
    # dominance. Now only the leading silence's own breath, in its last silence_hold seconds,
    # moves the mouth before the lookahead: the speech that follows cannot reach back.
    events = [PhonemeEvent("sil", 0.0, 1.0), PhonemeEvent("AA", 1.0, 1.2), PhonemeEvent("sil", 1.2, 2.0)]
    times = frame_times(2.0, 100.0)
    alone = synthesize(MODEL, events[:1], times)
    frames = synthesize(MODEL, events, times)
    before = times < 1.0 - DEFAULT_LOOKAHEAD
    np.testing.assert_allclose(frames[before], alone[before], atol=1e-12)
    resting = times < 1.0 - MODEL.silence_hold
    assert np.abs(frames[resting] - recorded_silence["before"]).max() <= NEAR_SILENCE


def test_the_output_has_no_jumps_on_adversarial_sequences():
    # A jump (a dominance cut, a renormalisation onto silence) keeps its size however close the
    # frames are; a continuous output's steps shrink with the frame interval. Where the 10 ms
    # steps are largest, frames 0.1 ms apart must step at least 10x less.
    # Checked on the dominance mix alone: the speed limit would hide a jump.
    rng = np.random.default_rng(11)
    for _ in range(8):
        events = _adversarial(rng)
        coarse_t = frame_times(events[-1].end + 1.0, 100.0)
        coarse = np.abs(np.diff(synthesize(RAW, events, coarse_t), axis=0)).max(axis=1)
        for i in np.argsort(coarse)[-5:]:
            fine_t = np.linspace(coarse_t[i], coarse_t[i + 1], 101)
            fine = np.abs(np.diff(synthesize(RAW, events, fine_t), axis=0)).max()
            assert fine <= coarse[i] / 10 + 1e-6, (coarse_t[i], coarse[i], fine)


def test_no_channel_moves_more_than_005_between_frames_10_ms_apart_offline_streaming_or_interrupted():
    rng = np.random.default_rng(23)
    raw_steps = []
    for _ in range(6):
        events = _adversarial(rng)
        times = frame_times(events[-1].end + 1.0, 100.0)
        offline = synthesize(MODEL, events, times)
        assert np.abs(np.diff(offline, axis=0)).max() <= MAX_STEP_10MS + 1e-9
        raw_steps.append(np.abs(np.diff(synthesize(RAW, events, times), axis=0)).max())
        # live: pushed at the lookahead, interrupted (barge-in) at random moments, speech resuming after each
        stream = StreamingEvaluator(MODEL, strict=False)
        interrupts = set(rng.choice(len(times), size=3, replace=False).tolist())
        frames, pushed = [], 0
        for i, now in enumerate(times):
            if i in interrupts:
                stream.interrupt(float(now))
                while pushed < len(events) and events[pushed].start < now + 0.2:  # what was cut is not said
                    pushed += 1
            while pushed < len(events) and events[pushed].start - DEFAULT_LOOKAHEAD <= now:
                stream.push(events[pushed])
                pushed += 1
            frames.append(stream.frame(float(now)))
        assert np.abs(np.diff(np.array(frames), axis=0)).max() <= MAX_STEP_10MS + 1e-9
    assert max(raw_steps) > 2 * MAX_STEP_10MS  # the dominance mix alone hands channels over faster


def test_the_speed_limit_changes_the_test_speech_little(grid_test_utterances):
    # Its cost on held-out speech: it moves few frames, and those by little against the model's
    # own error (RMSE 0.0175 on the test split). Where the mix hands a channel over at 9/s it
    # lags by up to 0.1 for a few frames (MODEL_CARD.md, Edges).
    deltas, moved = [], []
    for u in grid_test_utterances[:40]:
        times = frame_times(float(u.times[-1]), 100.0)
        delta = synthesize(MODEL, u.events, times, strict=False) - synthesize(RAW, u.events, times, strict=False)
        deltas.append(delta)
        moved.append(np.mean(np.abs(delta).max(axis=1) > 1e-6))
    assert float(np.sqrt(np.mean(np.concatenate(deltas) ** 2))) < 0.002
    assert float(np.mean(moved)) < 0.05


def test_streaming_at_the_live_lookahead_is_the_offline_output_with_nothing_late():
    assert MODEL.anticipation() <= DEFAULT_LOOKAHEAD + 1e-12
    rng = np.random.default_rng(7)
    events = _adversarial(rng, n=40)
    times = frame_times(events[-1].end + 1.0, 100.0)
    stream = StreamingEvaluator(MODEL)
    frames, pushed = [], 0
    for now in times:
        while pushed < len(events) and events[pushed].start - DEFAULT_LOOKAHEAD <= now:
            stream.push(events[pushed])
            pushed += 1
        frames.append(stream.frame(float(now)))
    np.testing.assert_allclose(np.array(frames), synthesize(MODEL, events, times), atol=1e-9)
    assert stream.stats["late"] == 0


def test_an_interrupt_fades_to_rest_without_a_jump_and_speech_resumes():
    events, _, _ = _utterance(0.5, 0.5)
    times = frame_times(6.0, 200.0)
    stream = StreamingEvaluator(MODEL, fade_length=0.15)
    stream.push_many(events)
    frames = [stream.frame(float(t)) for t in times[times < 0.7]]
    stream.interrupt(0.7)  # mid-vowel
    frames += [stream.frame(float(t)) for t in times[(times >= 0.7) & (times < 1.2)]]
    stream.push_many([PhonemeEvent("sil", 1.3, 1.6), PhonemeEvent("AA", 1.6, 1.8), PhonemeEvent("sil", 1.8, 2.3)])
    frames += [stream.frame(float(t)) for t in times[times >= 1.2]]
    frames = np.array(frames)
    steps = np.abs(np.diff(frames, axis=0)).max(axis=1)
    fading = (times[1:] > 0.7) & (times[1:] < 1.2)
    assert steps[fading].max() < 0.02  # 5 ms frames: a smoothstep over 0.15 s
    assert np.abs(frames[(times > 0.85) & (times < 1.2)] - MODEL.rest_pose).max() <= 1e-9
    jaw = _channel("JawOpen")
    assert frames[(times > 1.6) & (times < 1.8), jaw].max() > _silence_pose()[jaw] + 0.1
    assert np.abs(frames[-1] - MODEL.rest_pose).max() <= 1e-3  # at rest again once its tails have ended


def test_late_means_frames_already_shown_would_have_changed():
    # With the previous model (reaching 2.55 s back) every event was acked late, even 2 s
    # ahead; this one reaches back only its lookahead, so "late" says something again.
    stream = StreamingEvaluator(MODEL)
    stream.frame(10.0)
    stream.push(PhonemeEvent("AA", 12.0, 12.2))  # 2 s ahead
    stream.push(PhonemeEvent("B", 12.2, 12.3))
    assert stream.stats["late"] == 0
    stream.frame(12.15)  # now the mouth shows AA
    stream.push(PhonemeEvent("IY", 12.3, 12.5))  # arrives 0.15 s ahead, more than the lookahead: not late
    assert stream.stats["late"] == 0
    stream.frame(12.45)
    stream.push(PhonemeEvent("M", 12.5, 12.6))  # 0.05 s ahead: frames it shapes were already shown
    assert stream.stats["late"] == 1
