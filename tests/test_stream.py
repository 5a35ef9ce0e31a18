"""The streaming evaluator: equal to offline behind the watermark, bounded, robust."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dam_live.errors import EventError, PhonemeError
from dam_live.events import PhonemeEvent as E
from dam_live.stream import StreamBank, StreamingEvaluator
from dam_live.synth import frame_times, synthesize
from factories import random_events, random_model


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    form=st.sampled_from(["sum", "normalised"]),
    onset_only=st.booleans(),
    chunks=st.lists(st.integers(1, 6), min_size=1, max_size=30),
    fps=st.sampled_from([25.0, 60.0, 100.0]),
    general=st.booleans(),
)
def test_streamed_frames_equal_offline_behind_watermark(seed, form, onset_only, chunks, fps, general):
    rng = np.random.default_rng(seed)
    model = random_model(rng, output_form=form, per_channel=bool(rng.integers(2)),
                         asymmetric=bool(rng.integers(2)), lead=float(rng.uniform(0, 0.05)))
    if general:  # centre offsets, shape exponents, a taper, a duration exponent
        model = random_model(rng, output_form=form, per_channel=bool(rng.integers(2)), asymmetric=True,
                             lead=float(rng.uniform(-0.05, 0.05)), offsets=True, power="class",
                             taper=bool(rng.integers(2)), duration_exponent=float(rng.choice([0.0, 0.5, 1.0])),
                             anticipation_limit=float(rng.choice([0.05, 0.1, 0.3])) if rng.integers(2) else None,
                             carryover_limit=float(rng.choice([0.05, 0.3])) if rng.integers(2) else None,
                             min_duration=float(rng.choice([0.0, 0.05])), plateau=float(rng.choice([0.0, 1.0])),
                             silence_hold=float(rng.choice([0.0, 0.5])), lead_silence=bool(rng.integers(2)),
                             context=int(rng.choice([0, 3])))
    events = random_events(rng, int(rng.integers(1, 40)), onset_only=onset_only)
    times = frame_times(events[-1].start + 1.0, fps)
    stream = StreamingEvaluator(model)
    emitted_t, emitted_w = [], []
    next_frame = 0
    pushed = 0
    chunk_iter = iter(chunks * 50)
    while pushed < len(events):
        size = next(chunk_iter)
        stream.push_many(events[pushed : pushed + size])
        pushed += size
        if pushed >= len(events):
            stream.end_utterance(events[-1].end if events[-1].end is not None
                                 else events[-1].start + model.mean_duration(events[-1].phoneme))
        # ask for every frame now behind the watermark, in a random block size
        ready = np.searchsorted(times, stream.watermark, side="left")
        while next_frame < ready:
            block = int(rng.integers(1, 8))
            chunk = times[next_frame : min(ready, next_frame + block)]
            got = stream.frames(chunk) if chunk.size > 1 else stream.frame(chunk[0])[None]
            emitted_t.append(chunk)
            emitted_w.append(got)
            next_frame += chunk.size
    # after the last push every remaining frame is final
    rest = times[next_frame:]
    if rest.size:
        emitted_t.append(rest)
        emitted_w.append(stream.frames(rest))
    t = np.concatenate(emitted_t)
    expected = synthesize(model, events, t)
    np.testing.assert_allclose(np.concatenate(emitted_w), expected, atol=1e-9)
    assert stream.active <= stream.capacity


def test_memory_stays_bounded_over_a_long_stream(rng):
    model = random_model(rng)
    stream = StreamingEvaluator(model, capacity=64)
    t = 0.0
    most = 0
    for _ in range(5000):  # about 10 minutes of speech
        duration = float(rng.uniform(0.03, 0.2))
        stream.push(E("AA", t, t + duration))
        t += duration
        stream.frame(t - 0.5)
        most = max(most, stream.active)
    assert most <= 33  # pruned in batches at half the capacity
    assert stream.stats["dropped_overflow"] == 0


def test_pruning_keeps_a_long_phoneme_while_its_plateau_still_reaches_the_frames():
    """A plateau holds a long phoneme's peak over its middle, so its tail ends
    that much later: a window that prunes often must not drop it before then
    (it did, by up to half the plateau: frames 1e-3 off the offline output)."""
    model = random_model(np.random.default_rng(3), output_form="normalised", per_channel=True, offsets=True,
                         taper=True, plateau=3.0, duration_exponent=0.0)
    events = [E("AA", 0.0, 2.5), E("sil", 2.5, 2.6)]
    events += [E("M" if i % 2 else "IY", 2.6 + 0.25 * i, 2.85 + 0.25 * i) for i in range(40)]
    stream = StreamingEvaluator(model, capacity=24)  # prunes at 12 instances
    times = np.arange(0.0, events[-1].end + 3.0, 0.01)
    got, pushed = [], 0
    for t in times:
        while pushed < len(events) and events[pushed].start <= t + model.anticipation() + 0.01:
            stream.push(events[pushed])
            pushed += 1
        got.append(stream.frame(t))
    np.testing.assert_allclose(np.array(got), synthesize(model, events, times), atol=1e-9)


def test_watermark_rises_with_events(rng):
    model = random_model(rng)
    stream = StreamingEvaluator(model)
    assert stream.watermark == -math.inf
    stream.push(E("AA", 0.0, 0.2))
    w1 = stream.watermark
    stream.push(E("B", 0.2, 0.3))
    assert stream.watermark > w1
    assert stream.watermark <= 0.3


def test_rest_pose_before_anything_and_after_interrupt(rng):
    model = random_model(rng, output_form="normalised")
    stream = StreamingEvaluator(model, fade_length=0.1)
    np.testing.assert_array_equal(stream.frame(0.0), model.rest_pose)
    stream.push_many(random_events(rng, 30, start=0.0))
    times = np.arange(0.0, 3.0, 1 / 120)
    before = stream.frames(times[times < 1.0])
    stream.interrupt(1.0)
    after = stream.frames(times[times >= 1.0])
    frames = np.vstack([before, after])
    # smooth: no step larger than the largest step before the interrupt (plus slack)
    steps = np.abs(np.diff(frames, axis=0)).max(axis=1)
    at = np.searchsorted(times, 1.0)
    assert steps[at - 1 : at + 15].max() <= max(steps[:at].max() * 1.5, 1e-6)
    # back at rest once the fade is over, and the window is empty
    np.testing.assert_allclose(stream.frame(1.2), model.rest_pose, atol=1e-12)
    assert stream.active == 0
    # a new utterance after the interrupt plays normally
    stream.push(E("AA", 2.0, 2.3))
    assert np.any(stream.frame(2.15) != model.rest_pose)


def test_new_speech_after_an_interrupt_does_not_jump_when_the_fade_ends(rng):
    # The normalised form fades an instance out of its denominator too (with
    # the fade, its numerator with the fade squared): dropping the faded
    # instances when the fade ends must not jump the shares of the speech
    # that started after the interrupt.
    model = random_model(rng, output_form="normalised", dominance="exponential", truncation=8.0, taper=True)
    stream = StreamingEvaluator(model, fade_length=0.1)
    stream.push_many([E("sil", 0.0, 0.3), E("AA", 0.3, 1.3)])
    times = np.arange(0.0, 3.0, 0.005)
    frames = [stream.frame(t) for t in times[times < 1.0]]
    stream.interrupt(1.0)
    stream.push_many([E("B", 1.02, 1.1), E("IY", 1.1, 1.6), E("sil", 1.6, 2.0)])
    frames += [stream.frame(t) for t in times[times >= 1.0]]
    offline = synthesize(model, [E("sil", 0.0, 0.3), E("AA", 0.3, 1.3)], times[times < 1.0])
    np.testing.assert_allclose(np.array(frames[: len(offline)]), offline, atol=1e-12)
    steps = np.abs(np.diff(np.array(frames), axis=0)).max(axis=1)
    around_fade_end = (times[1:] > 1.09) & (times[1:] < 1.12)
    assert steps[around_fade_end].max() <= 3 * np.median(steps[(times[1:] > 1.02) & (times[1:] < 1.3)]) + 1e-9


def test_interrupt_fade_is_monotone_towards_rest_for_held_vowel(rng):
    model = random_model(rng, order=0, output_form="sum")
    stream = StreamingEvaluator(model, fade_length=0.2)
    stream.push(E("sil", 0.0, 0.5))
    stream.push(E("AA", 0.5, 1.5))  # centre at 1.0: fully dominant at the interrupt
    stream.frame(1.0)
    stream.interrupt(1.0)
    distance = [np.abs(stream.frame(t) - model.rest_pose).max() for t in np.linspace(1.0, 1.25, 26)]
    assert all(b <= a + 1e-12 for a, b in zip(distance, distance[1:]))
    assert distance[-1] == 0.0 and distance[0] > 0.0


def test_going_back_in_time_strict_and_lenient(rng):
    model = random_model(rng)
    strict = StreamingEvaluator(model)
    strict.push(E("AA", 0.0, 0.5))
    with pytest.raises(EventError, match="time order"):
        strict.push(E("B", 0.2, 0.7))
    with pytest.raises(EventError):
        strict.push(E("B", 0.1, 0.3))  # entirely in the past
    lenient = StreamingEvaluator(model, strict=False)
    lenient.push(E("AA", 0.0, 0.5))
    assert lenient.push(E("B", 0.2, 0.7)) is True  # clipped to [0.5, 0.7]
    assert lenient.push(E("P", 0.1, 0.3)) is False
    assert lenient.stats["clipped"] == 1 and lenient.stats["dropped_backwards"] == 1


def test_frames_before_retained_window(rng):
    model = random_model(rng)
    stream = StreamingEvaluator(model, capacity=64)
    for i in range(50):
        stream.push(E("AA", i * 0.1, i * 0.1 + 0.1))
    stream.frame(4.0)
    with pytest.raises(EventError, match="retained window"):
        stream.frame(0.1)
    lenient = StreamingEvaluator(model, strict=False, capacity=64)
    for i in range(50):
        lenient.push(E("AA", i * 0.1, i * 0.1 + 0.1))
    lenient.frame(4.0)
    lenient.frame(0.1)
    assert lenient.stats["frames_before_window"] == 1


def test_bad_frame_times(rng):
    stream = StreamingEvaluator(random_model(rng))
    with pytest.raises(EventError):
        stream.frame(float("nan"))
    with pytest.raises(EventError):
        stream.frames([0.2, 0.1])
    with pytest.raises(EventError):
        stream.frames([])


def test_unknown_phonemes(rng):
    model = random_model(rng)
    with pytest.raises(PhonemeError):
        StreamingEvaluator(model).push(E("QQ", 0.0, 0.1))
    lenient = StreamingEvaluator(model, on_unknown="fallback")
    assert lenient.push(E("QQ", 0.0, 0.1))
    assert lenient.stats["unknown_phonemes"] == 1


def test_flood_is_bounded(rng):
    model = random_model(rng)
    stream = StreamingEvaluator(model, strict=False, capacity=32)
    accepted = stream.push_many(E("AA", i * 0.05, i * 0.05 + 0.05) for i in range(1000))
    assert accepted == 32 and stream.active == 32
    assert stream.stats["dropped_overflow"] == 1000 - 32
    with pytest.raises(EventError, match="window full"):
        full = StreamingEvaluator(model, capacity=8)
        full.push_many(E("AA", i * 0.05, i * 0.05 + 0.05) for i in range(20))


def test_late_event_is_counted(rng):
    model = random_model(rng)
    stream = StreamingEvaluator(model)
    stream.frame(1.0)
    stream.push(E("AA", 0.9, 1.1))
    assert stream.stats["late"] == 1


def test_reset_forgets_events(rng):
    model = random_model(rng)
    stream = StreamingEvaluator(model)
    stream.push_many(random_events(rng, 10))
    stream.frame(0.5)
    stream.reset()
    assert stream.active == 0 and stream.watermark == -math.inf
    stream.push(E("AA", 0.0, 0.2))  # earlier times are fine again
    np.testing.assert_allclose(stream.frame(0.1), synthesize(model, [E("AA", 0.0, 0.2)], np.array([0.1]))[0])


def test_open_event_holds_until_next_onset(rng):
    model = random_model(rng)
    stream = StreamingEvaluator(model)
    stream.push(E("AA", 0.0))
    stream.frames(np.linspace(0, 1.0, 10))  # open event stretched to the latest frame
    stream.push(E("sil", 0.4))
    expected = synthesize(model, [E("AA", 0.0, 0.4), E("sil", 0.4)], np.array([0.2]))
    assert stream.watermark < 0.4
    # frame 0.2 is behind the watermark only once the sil is closed too
    stream.end_utterance(0.9)
    np.testing.assert_allclose(stream.frames(np.array([1.0])), synthesize(model, [E("AA", 0.0, 0.4), E("sil", 0.4, 0.9)], np.array([1.0])), atol=1e-12)
    assert expected.shape == (1, model.n_channels)


def test_bank_tick_equals_single_streams(rng):
    model = random_model(rng, n_channels=6, output_form="normalised")
    bank = StreamBank(model, 5, capacity=64)
    singles = [StreamingEvaluator(model, capacity=64) for _ in range(5)]
    sequences = [random_events(rng, int(rng.integers(1, 25)), onset_only=bool(i % 2)) for i in range(5)]
    for i, events in enumerate(sequences):
        bank[i].push_many(events)
        singles[i].push_many(events)
    bank[3].interrupt(1.0)
    singles[3].interrupt(1.0)
    for t in np.arange(0.0, 4.0, 1 / 60):
        offsets = np.arange(5) * 0.01
        out = bank.tick(t + offsets)
        for i in range(5):
            np.testing.assert_allclose(out[i], singles[i].frame(t + offsets[i]), atol=1e-12)
    assert [bank[i].active for i in range(5)] == [s.active for s in singles]


def test_a_lookahead_of_the_anticipation_limit_streams_the_offline_output_with_nothing_late(rng):
    """Phonemes sent L seconds before they start, frames asked for in real time: with the
    model's anticipation limited to L, every frame equals the offline one, and none is late.
    (A gap the evaluator fills with silence is only known when the next phoneme comes, so
    the sequences here have their silences as events, as aligners and TTS engines send them.)"""
    for limit in (0.05, 0.1, 0.2):
        model = random_model(rng, output_form="normalised", asymmetric=True, offsets=True, taper=True,
                             truncation=4.0, anticipation_limit=limit)
        events = random_events(rng, 40, gaps=False)
        times = frame_times(events[-1].end, 100.0)
        stream = StreamingEvaluator(model)
        frames, pushed = [], 0
        for t in times:
            while pushed < len(events) and events[pushed].start - limit <= t:
                stream.push(events[pushed])
                pushed += 1
            frames.append(stream.frame(t))
        np.testing.assert_allclose(np.array(frames), synthesize(model, events, times), atol=1e-9)
        assert stream.stats["late"] == 0 and model.anticipation() <= limit


def test_a_silence_is_leading_until_speech_and_again_after_an_interrupt(rng):
    model = random_model(rng, output_form="normalised", lead_silence=True, silence_hold=0.2)
    lead, silence = model.classes.index("sil_lead"), model.classes.index("sil")
    stream = StreamingEvaluator(model)
    stream.push_many([E("sil", 0.0, 0.4), E("AA", 0.4, 0.6), E("sil", 0.6, 1.0)])
    assert stream._slots.cls[:3].tolist() == [lead, model.class_of("AA"), silence]
    stream.interrupt(1.0)
    stream.frame(1.5)  # the fade is over: the faded instances are gone
    stream.push(E("sil", 1.5, 2.0))
    assert stream._slots.cls[stream._slots.count[0] - 1] == lead
    stream.reset()
    stream.push(E("sil", 0.0, 0.3))
    assert stream._slots.cls[0] == lead


def test_context_animemes_follow_the_class_before_and_start_afresh_after_an_interrupt_or_reset(rng):
    model = random_model(rng, output_form="normalised", lead_silence=True, context=4)
    K, group = model.n_classes, model.context_group_of()
    aa, m, lead = model.class_of("AA"), model.class_of("M"), model.lead_class
    stream = StreamingEvaluator(model)
    stream.push_many([E("sil", 0.0, 0.4), E("AA", 0.4, 0.6), E("M", 0.6, 0.8)])
    assert stream._slots.cls[:3].tolist() == [lead + K * group[lead], aa + K * group[lead], m + K * group[aa]]
    stream.interrupt(0.8)
    stream.frame(1.5)  # the fade is over: the faded instances are gone
    stream.push(E("M", 1.5, 1.7))  # a new utterance: it follows nothing, as offline
    assert stream._slots.cls[stream._slots.count[0] - 1] == m + K * group[lead]
    stream.reset()
    stream.push(E("AA", 0.0, 0.2))
    assert stream._slots.cls[0] == aa + K * group[lead]
    # Streamed and many-streams frames equal the offline ones
    events = random_events(rng, 30)
    times = frame_times(events[-1].end + 0.5, 60.0)
    offline = synthesize(model, events, times)
    stream.reset()
    stream.push_many(events)
    np.testing.assert_allclose(stream.frames(times), offline, atol=1e-9)
    bank = StreamBank(model, 2)
    bank[1].push_many(events)
    np.testing.assert_allclose(np.array([bank.tick(float(t))[1].copy() for t in times]), offline, atol=1e-9)


def test_a_speed_limited_model_streams_its_offline_frames_and_a_reset_starts_the_limit_afresh(rng):
    model = random_model(rng, n_channels=4, output_form="normalised").replace(max_speed=3.0)
    events = random_events(rng, 30)
    times = frame_times(events[-1].end + 0.5, 100.0)
    offline = synthesize(model, events, times)
    raw = synthesize(model.replace(max_speed=None), events, times)
    assert np.abs(np.diff(offline, axis=0)).max() <= 3.0 / 100 + 1e-12
    assert np.abs(np.diff(raw, axis=0)).max() > 3.0 / 100  # the limit had something to do
    stream = StreamingEvaluator(model)
    stream.push_many(events)
    np.testing.assert_allclose(np.array([stream.frame(float(t)) for t in times]), offline, atol=1e-12)
    bank = StreamBank(model, 3)
    bank[2].push_many(events)
    np.testing.assert_allclose(np.array([bank.tick(float(t))[2].copy() for t in times]), offline, atol=1e-12)
    stream.reset()
    stream.push_many(events)
    later = times[times > 1.0]
    np.testing.assert_allclose(stream.frames(later), synthesize(model, events, later), atol=1e-12)


def test_a_carry_over_limit_drops_instances_once_their_window_has_closed(rng):
    # Each instance's influence ends carryover_limit after its phoneme: the stream keeps
    # fewer instances and still gives exactly the offline output; once every phoneme
    # has ended by more than the limit, the face is at rest.
    base = random_model(rng, output_form="normalised", asymmetric=True, truncation=6.0)
    events = random_events(rng, 60)
    times = frame_times(events[-1].end + 0.5, 100.0)
    kept = {}
    for limit in (None, 0.05):
        model = base.replace(carryover_limit=limit)
        stream = StreamingEvaluator(model, capacity=64)
        ahead, pushed = model.anticipation() + 0.05, 0  # each event known well before it can matter
        frames, sizes = [], []
        for t in times:
            while pushed < len(events) and events[pushed].start <= t + ahead:
                stream.push(events[pushed])
                pushed += 1
            frames.append(stream.frame(t))
            sizes.append(stream.active)
        np.testing.assert_allclose(np.array(frames), synthesize(model, events, times), atol=1e-12)
        kept[limit] = np.mean(sizes)
    assert kept[0.05] < kept[None]
    limited = base.replace(carryover_limit=0.05)
    np.testing.assert_allclose(synthesize(limited, events, np.array([events[-1].end + 0.06]))[0],
                               limited.rest_pose, atol=1e-12)
