"""Random models and phoneme sequences for tests (seeded by the caller's rng)."""

from __future__ import annotations

import numpy as np

from dam_live.events import PhonemeEvent
from dam_live.io.capture import Utterance
from dam_live.model import LEAD_SILENCE, DamModel, default_fallbacks
from dam_live.phonemes import PHONEMES

#: The classes of the small models of the training tests: silence, an open
#: vowel, a bilabial, a fricative and a rounded vowel.
SMALL_CLASSES = ("sil", "AA", "B", "S", "UW")


def random_model(
    rng: np.random.Generator,
    *,
    n_classes: int = 12,
    order: int = 3,
    n_channels: int = 5,
    output_form: str = "sum",
    per_channel: bool = False,
    asymmetric: bool = False,
    lead: float = 0.0,
    truncation: float = 3.0,
    weighted: bool = False,
    hold_ends: bool | float = False,
    dominance: str = "gaussian",
    offsets: bool = False,
    power: str | float | None = None,
    taper: bool = False,
    duration_exponent: float = 1.0,
    anticipation_limit: float | None = None,
    carryover_limit: float | None = None,
    min_duration: float = 0.0,
    plateau: float = 0.0,
    silence_hold: float = 0.0,
    lead_silence: bool = False,
    context: int = 0,
) -> DamModel:
    """A random valid model; *weighted* adds dominance weights of the spans' shape.

    The options of the general dominance: *offsets* draws centre offsets
    (+-60 ms) of the spans' shape, *power* is a shape exponent (a number)
    or ``"class"`` (one drawn per class in [0.8, 3]), *taper* and
    *duration_exponent*, *anticipation_limit* and *carryover_limit* are the model fields,
    *hold_ends* True or a clamp. *context* G > 0 splits the classes into G
    random groups and draws context animemes for them.
    """
    classes = ["sil", *rng.choice(PHONEMES[1:], size=n_classes - 1, replace=False).tolist()]
    if lead_silence:  # the leading silence's class, after the phonemes'
        classes.append(LEAD_SILENCE)
        n_classes += 1
    shape = (n_classes, n_channels) if per_channel else (n_classes,)
    model = DamModel(
        channels=tuple(f"ch{c}" for c in range(n_channels)),
        classes=tuple(classes),
        order=order,
        coefficients=rng.normal(0.0, 0.3, (n_classes, order + 1, n_channels)),
        sigma=rng.uniform(0.2, 1.2, shape),
        sigma_after=rng.uniform(0.2, 1.2, shape) if asymmetric else None,
        output_form=output_form,
        truncation=truncation,
        duration_cap=float(rng.uniform(0.1, 0.4)),
        epsilon=1e-3,
        lead=lead,
        rest_pose=rng.uniform(0.0, 0.2, n_channels),
        fallbacks=default_fallbacks(classes),
        mean_durations={"sil": 0.2, "AA": 0.1},
    )
    # Drawn last, so unweighted models stay what they were for a given seed.
    if weighted:
        model = model.replace(weight=np.exp(rng.normal(0.0, 1.0, shape)))
    if dominance != "gaussian":
        model = model.replace(dominance=dominance)
    if hold_ends is not False:
        model = model.replace(hold_ends=hold_ends)
    # The general dominance's options are drawn after everything else, so the
    # models above stay what they were for a given seed.
    if offsets:
        model = model.replace(offset=rng.uniform(-0.06, 0.06, shape))
    if power == "class":
        model = model.replace(power=rng.uniform(0.8, 3.0, n_classes))
    elif power is not None:
        model = model.replace(power=float(power))
    if taper:
        model = model.replace(taper=True)
    if duration_exponent != 1.0:
        model = model.replace(duration_exponent=duration_exponent)
    if anticipation_limit is not None:
        model = model.replace(anticipation_limit=anticipation_limit)
    if carryover_limit is not None:
        model = model.replace(carryover_limit=carryover_limit)
    if min_duration:
        model = model.replace(min_duration=min_duration)
    if plateau:
        model = model.replace(plateau=plateau)
    if silence_hold:
        model = model.replace(silence_hold=silence_hold)
    if context:
        group = np.concatenate([np.arange(context), rng.integers(0, context, n_classes - context)])
        rng.shuffle(group)  # every group has a class
        groups = [[k for k, g in zip(model.classes, group) if g == i] for i in range(context)]
        model = model.replace(context_groups=groups, context_coefficients=rng.normal(
            0.0, 0.3, (context, n_classes, order + 1, n_channels)))
    return model


def small_model(
    rng: np.random.Generator | None,
    channels,
    *,
    classes=SMALL_CLASSES,
    order: int = 2,
    scale: float = 0.2,
    sigma_range: tuple[float, float] = (0.4, 1.2),
    sigma_shape: str = "class",
    **fields,
) -> DamModel:
    """A small model over *classes* and *channels* for the training tests.

    Unless given in *fields*, the animeme coefficients are drawn from
    N(0, *scale*) and then the spans from U(*sigma_range*), one per class
    (``sigma_shape="class"``) or per class and channel (``"channel"``), in
    that order from *rng*; the rest pose is 0.05, the truncation 3 spans,
    the duration cap 0.3 s and the fallbacks the default ones. Any other
    DamModel field can be given in *fields*.
    """
    classes, channels = tuple(classes), tuple(channels)
    K, C = len(classes), len(channels)
    if "coefficients" not in fields:
        fields["coefficients"] = rng.normal(0.0, scale, (K, order + 1, C))
    if "sigma" not in fields:
        fields["sigma"] = rng.uniform(*sigma_range, (K, C) if sigma_shape == "channel" else K)
    model_fields = dict(
        rest_pose=np.full(C, 0.05), truncation=3.0, duration_cap=0.3, fallbacks=default_fallbacks(classes)
    )
    model_fields.update(fields)
    return DamModel(channels=channels, classes=classes, order=order, **model_fields)


def small_speech(
    rng: np.random.Generator,
    *,
    phones: int,
    classes=SMALL_CLASSES,
    durations: tuple[float, float] = (0.06, 0.25),
    edge: float = 0.25,
) -> tuple[PhonemeEvent, ...]:
    """*edge* s of silence, *phones* phonemes drawn from *classes* (after the
    first, silence) with durations from U(*durations*), *edge* s of silence.
    Each phoneme draws its duration, then its class."""
    events = [PhonemeEvent("sil", 0.0, edge)]
    t = edge
    for _ in range(phones):
        duration = float(rng.uniform(*durations))
        events.append(PhonemeEvent(str(rng.choice(classes[1:])), t, t + duration))
        t += duration
    events.append(PhonemeEvent("sil", t, t + edge))
    return tuple(events)


def small_utterance(uid: str, events, channels, *, fps: float, values=None) -> Utterance:
    """An utterance of *events* sampled at *fps* from 0 to the last event's end;
    *values* is a model (its synthesis), a function of the times, or None (zeros)."""
    from dam_live.synth import synthesize

    times = np.arange(0.0, events[-1].end, 1.0 / fps)
    if values is None:
        frames = np.zeros((times.size, len(channels)))
    elif isinstance(values, DamModel):
        frames = synthesize(values, events, times)
    else:
        frames = values(times)
    return Utterance(uid, tuple(events), times, frames, tuple(channels))


def random_events(
    rng: np.random.Generator,
    n: int,
    *,
    start: float = 0.0,
    gaps: bool = True,
    onset_only: bool = False,
) -> list[PhonemeEvent]:
    """n non-overlapping events in time order, durations 20-300 ms (pauses up to 1.5 s)."""
    events = []
    t = start
    for _ in range(n):
        phoneme = str(rng.choice(PHONEMES))
        duration = float(rng.uniform(0.3, 1.5) if phoneme == "sil" else rng.uniform(0.02, 0.3))
        if gaps and rng.random() < 0.15:
            t += float(rng.uniform(0.01, 0.4))
        events.append(PhonemeEvent(phoneme, t, None if onset_only else t + duration))
        t += duration
    return events


def probe_streams(path) -> dict:
    """ffprobe's streams of a media file by codec type, with counted frames (``nb_read_frames``)."""
    import json
    import subprocess

    probe = subprocess.run(
        ["ffprobe", "-v", "error", "-count_frames", "-show_entries", "stream=codec_type,width,height,nb_read_frames",
         "-of", "json", str(path)],
        capture_output=True, text=True, check=True, timeout=60,
    )  # fmt: skip
    return {s["codec_type"]: s for s in json.loads(probe.stdout)["streams"]}


def write_pcm_wav(path, samples, rate: int, width: int = 2) -> None:
    """Write float samples in [-1, 1] [shape=(N,) or (N, channels)] as integer
    PCM WAV of *width* bytes with the stdlib (an oracle independent of
    dam_live.io.wav)."""
    import wave

    samples = np.atleast_2d(np.asarray(samples, dtype=np.float64).T).T
    scale = float(1 << (8 * width - 1))
    ints = np.clip(np.rint(samples * scale), -scale, scale - 1).astype(np.int64)
    if width == 1:
        raw = (ints + 128).astype(np.uint8).tobytes()
    elif width == 3:
        little = ints.reshape(-1).astype("<i4").view(np.uint8).reshape(-1, 4)[:, :3]
        raw = little.tobytes()
    else:
        raw = ints.astype(f"<i{width}").tobytes()
    with wave.open(str(path), "wb") as handle:
        handle.setnchannels(samples.shape[1])
        handle.setsampwidth(width)
        handle.setframerate(rate)
        handle.writeframes(raw)


def random_packed(rng, sizes=(6, 9, 1), step=0.02, *, n_classes=4):
    """Random utterances packed as the training kernels take them (*sizes*: instances per utterance)."""
    mus, durs, times, fo, io = [], [], [], [0], [0]
    for n in sizes:
        d = rng.uniform(0.03, 0.45, n)
        ends = np.cumsum(d)
        mus.append(ends - d / 2)
        durs.append(d)
        t = np.arange(0.0, ends[-1] + 0.1, step)
        times.append(t)
        fo.append(fo[-1] + t.size)
        io.append(io[-1] + n)
    mu, dur = np.concatenate(mus), np.concatenate(durs)
    return dict(
        times=np.concatenate(times), frame_offsets=np.array(fo), instance_offsets=np.array(io),
        mu=mu, dur=dur, dspan=np.minimum(dur, 0.3), cls=rng.integers(0, n_classes, mu.size).astype(np.int32),
    )


def packed_slices(p):
    """(frames, instances) slices of each utterance of a packed dict (see :func:`random_packed`)."""
    for q in range(len(p["frame_offsets"]) - 1):
        f = slice(p["frame_offsets"][q], p["frame_offsets"][q + 1])
        j = slice(p["instance_offsets"][q], p["instance_offsets"][q + 1])
        yield f, j
