"""Phones from audio alone: pocketsphinx 5's phone decoder, offline and streaming.

No words needed: pocketsphinx's ``allphone`` search with its bundled US
English acoustic model and phone language model (``en-us-phone.lm.bin``)
labels the audio with ARPAbet phones and their times. Silence and
pocketsphinx's fillers (``+NSN+`` noise, ``+SPN+``, ...) become ``"sil"``.

- :class:`PhoneRecognizer` decodes a stream chunk by chunk (``listen``):
  after each chunk it reads pocketsphinx's partial hypothesis and commits
  the **onset** of each phone once that phone's label and start have stayed
  the same for *stability* seconds of audio. Events are onset-only (the
  evaluator closes each with the next onset), so a phone is known about
  ``stability`` plus the decoder's own delay after it starts: that sum is
  the lookahead ``listen`` needs (``dam-live bench --listen`` measures it).
  A committed onset is never taken back; when a later hypothesis gives the
  phone still open another label, that label starts one frame (10 ms)
  later, so the mouth does not hold a phone the recogniser has dropped
  (counted as ``stats()["revised"]``).
- :func:`recognize_samples` runs a whole recording through the same
  streaming recogniser and closes each onset at the next: closed
  :class:`~dam_live.events.PhonemeEvent` s (``synth --audio``, ``eval``,
  ``train --phones recognized``), the same phones a live stream gets.

The recogniser is trained on US English; on other accents it confuses
many phones, yet the jaw and lip gestures it implies are mostly right
(open vowels, closures). ``dam-live eval --input recognized`` scores it.

pocketsphinx is imported when a decoder is made (the ``audio`` extra).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from ..errors import AudioError
from ..events import PhonemeEvent
from ..phonemes import SILENCE, canonical
from .pcm import Resampler, check_samples, clipped_count

__all__ = ["RECOGNIZER_RATE", "PhoneRecognizer", "recognize_samples", "make_phone_decoder"]

logger = logging.getLogger(__name__)

#: The sample rate of pocketsphinx's en-us model, Hz.
RECOGNIZER_RATE = 16000
#: pocketsphinx frames a second (10 ms frames).
_FRAME_RATE = 100
#: Phone language-model weight: pocketsphinx's default for allphone (a
#: weaker weight gives more, shorter phones; chosen on the GRID validation
#: utterances, see the model card).
DEFAULT_LANGUAGE_WEIGHT = 2.0
#: Phone insertion penalty, as a probability (pocketsphinx's ``-wip``, which
#: its allphone search charges per phone; its default 0.65 barely charges):
#: a smaller one gives fewer, longer phones.
DEFAULT_INSERTION_PENALTY = 0.65


def make_phone_decoder(
    *,
    language_weight: float = DEFAULT_LANGUAGE_WEIGHT,
    insertion_penalty: float = DEFAULT_INSERTION_PENALTY,
    model_dir: str | os.PathLike | None = None,
):
    """A pocketsphinx Decoder in allphone mode (raises AudioError if it cannot start)."""
    try:
        from pocketsphinx import Decoder, get_model_path
    except ImportError as error:
        raise AudioError(
            "phone recognition needs pocketsphinx 5: pip install 'dam_live[audio]' (or 'pocketsphinx>=5')"
        ) from error
    root = Path(get_model_path()) / "en-us"
    hmm = Path(model_dir) if model_dir is not None else root / "en-us"
    phone_lm = root / "en-us-phone.lm.bin"
    if not (language_weight > 0):
        raise AudioError(f"language_weight must be positive, got {language_weight!r}")
    if not (0 < insertion_penalty <= 1):
        raise AudioError(f"insertion_penalty must be a probability in (0, 1], got {insertion_penalty!r}")
    try:
        return Decoder(
            hmm=str(hmm), allphone=str(phone_lm), lw=float(language_weight),
            wip=float(insertion_penalty), beam=1e-20, pbeam=1e-20,
            dither=False, loglevel="FATAL",
        )  # fmt: skip
    except (RuntimeError, ValueError) as error:
        raise AudioError(f"cannot start pocketsphinx's phone decoder with {hmm}: {error}") from error


def _label(word: str) -> str:
    if word.startswith(("+", "<", "[")) or word.upper() == "SIL":
        return SILENCE
    try:
        return canonical(word)
    except Exception:  # a phone outside our set: treat as noise
        return SILENCE


def _segments(decoder) -> list[tuple[str, int, int]]:
    """(label, first frame, last frame) of the current hypothesis, silences merged."""
    out: list[tuple[str, int, int]] = []
    for segment in decoder.seg() or ():  # None before the first hypothesis
        label = _label(segment.word)
        start, end = int(segment.start_frame), int(segment.end_frame)
        if end < start:
            continue
        if out and out[-1][0] == label == SILENCE:
            out[-1] = (label, out[-1][1], end)
        else:
            out.append((label, start, end))
    return out


def _to_int16(samples: np.ndarray) -> bytes:
    return np.clip(np.rint(samples * 32768.0), -32768, 32767).astype("<i2").tobytes()


def recognize_samples(
    samples: np.ndarray,
    sample_rate: int,
    *,
    language_weight: float = DEFAULT_LANGUAGE_WEIGHT,
    chunk: float = 0.02,
    decoder=None,
) -> list[PhonemeEvent]:
    """Recognise the phones of a whole recording, as ``listen`` would live.

    The recording goes through a :class:`PhoneRecognizer` in *chunk*-second
    pieces (as fast as it decodes), and each committed onset is closed at
    the next one: exactly the phones a live stream of the same audio gets,
    so a model trained on them (``dam-live train --phones recognized``)
    sees offline what it sees live.

    Parameters
    ----------
    samples : np.ndarray [shape=(N,) or (N, channels), float in [-1, 1]]
    sample_rate : int
        Hz (resampled to 16 kHz).
    language_weight : float
        See :data:`DEFAULT_LANGUAGE_WEIGHT`.
    chunk : float, default 0.02
        Seconds of audio per step, as ``listen`` reads them.
    decoder : optional
        A decoder from :func:`make_phone_decoder` to reuse (many files; its
        cepstral mean adapts from one file to the next, as it does live).

    Returns
    -------
    list of PhonemeEvent
        Closed events covering 0 to the audio's duration, silence as ``"sil"``.
    """
    samples = check_samples(samples)
    if samples.size == 0:
        raise AudioError("the audio has no samples")
    duration = samples.size / float(sample_rate)
    recognizer = PhoneRecognizer(sample_rate=sample_rate, language_weight=language_weight, decoder=decoder)
    step = max(1, int(round(chunk * sample_rate)))
    onsets: list[PhonemeEvent] = []
    for k in range(0, samples.size, step):
        onsets += recognizer.feed(samples[k : k + step])
    onsets += recognizer.finish()
    events: list[PhonemeEvent] = []
    if not onsets or onsets[0].start > 1e-9:
        _append(events, SILENCE, 0.0, onsets[0].start if onsets else duration)
    for event, following in zip(onsets, onsets[1:] + [None]):
        end = duration if following is None else min(following.start, duration)
        if end > event.start + 1e-9:
            _append(events, event.phoneme, event.start, end)
    return events


def _append(events: list[PhonemeEvent], label: str, start: float, end: float) -> None:
    if events and events[-1].phoneme == label == SILENCE:
        events[-1] = PhonemeEvent(SILENCE, events[-1].start, end)
    else:
        events.append(PhonemeEvent(label, start, end))


class PhoneRecognizer:
    """Streaming phone recognition: audio chunks in, onset-only PhonemeEvents out.

    Parameters
    ----------
    sample_rate : int, default 16000
        Hz of the samples given to :meth:`feed` (resampled to 16 kHz).
    stability : float, default 0
        Seconds of audio a phone's label and start must stay the same in
        the partial hypotheses before its onset is committed. 0 commits a
        phone as soon as it appears in a partial hypothesis (pocketsphinx
        itself reports a phone about 0.1 s after its start);
        longer is revised less often but later. On the GRID validation
        utterances 0 scored best at every lookahead (0.03, 0.05 and 0.1
        were tried).
    language_weight : float
        See :data:`DEFAULT_LANGUAGE_WEIGHT`.
    t0 : float, default 0
        Stream time of the first sample: event times are ``t0`` plus the
        audio position.

    Call order::

        rec = PhoneRecognizer(sample_rate=48000, t0=stream_now)
        for chunk in chunks:
            for event in rec.feed(chunk):
                evaluator.push(event)
        evaluator.push_many(rec.finish())
    """

    def __init__(
        self,
        *,
        sample_rate: int = RECOGNIZER_RATE,
        stability: float = 0.0,
        language_weight: float = DEFAULT_LANGUAGE_WEIGHT,
        t0: float = 0.0,
        decoder=None,
    ) -> None:
        if not (0 <= stability <= 2):
            raise AudioError(f"stability must be 0-2 seconds, got {stability!r}")
        self.sample_rate = int(sample_rate)
        self.stability = float(stability)
        self.t0 = float(t0)
        self._resampler = Resampler(self.sample_rate, RECOGNIZER_RATE)
        self._decoder = decoder or make_phone_decoder(language_weight=language_weight)
        self._decoder.start_utt()
        self._samples = 0  # at 16 kHz, fed to the decoder
        self._committed: list[tuple[str, int]] = []  # (label, first frame)
        self._seen: dict[tuple[str, int], float] = {}  # candidate -> audio time first seen
        self._finished = False
        self._stats = {"chunks": 0, "samples": 0, "clipped": 0, "events": 0, "revised": 0}

    @property
    def position(self) -> float:
        """Seconds of audio decoded so far."""
        return self._samples / RECOGNIZER_RATE

    def stats(self) -> dict:
        """Counters: chunks, samples (input), clipped samples, events, revised
        (open phones a later hypothesis relabelled: the new label took over)."""
        return dict(self._stats)

    def feed(self, samples: np.ndarray) -> list[PhonemeEvent]:
        """Decode the next chunk; return the onsets that became stable.

        Raises
        ------
        AudioError
            NaN or infinite samples (the chunk is not decoded), or feeding
            after :meth:`finish`.
        """
        if self._finished:
            raise AudioError("the recogniser has finished; make a new one for a new stream")
        samples = check_samples(samples)
        self._stats["chunks"] += 1
        self._stats["samples"] += int(samples.size)
        self._stats["clipped"] += clipped_count(samples)
        pcm = self._resampler.process(samples)
        if pcm.size == 0:
            return []
        self._decoder.process_raw(_to_int16(pcm))
        self._samples += int(pcm.size)
        return self._commit(final=False)

    def finish(self) -> list[PhonemeEvent]:
        """End of the stream: the remaining onsets, then a closing silence."""
        if self._finished:
            return []
        pcm = self._resampler.flush()
        if pcm.size:
            self._decoder.process_raw(_to_int16(pcm))
            self._samples += int(pcm.size)
        self._decoder.end_utt()
        self._finished = True
        events = self._commit(final=True)
        end = self.t0 + self.position
        last = self._committed[-1] if self._committed else None
        if last is None or last[0] != SILENCE:
            start = max(end - 0.01, self.t0 + (last[1] + 1) / _FRAME_RATE if last else self.t0)
            if end > start:
                events.append(PhonemeEvent(SILENCE, start, None))
        return events

    def _commit(self, *, final: bool) -> list[PhonemeEvent]:
        segments = _segments(self._decoder)
        now = self.position
        last_start = self._committed[-1][1] if self._committed else -1
        # A committed phone the hypothesis no longer has (same start, other label): counted.
        events = []
        if self._committed:
            # The phone still open may have been relabelled (or swallowed by
            # its neighbour) in this hypothesis: the past cannot change, so
            # the hypothesis's phone takes over one frame later.
            label, first = self._committed[-1]
            for seg_label, seg_first, seg_last in segments:
                if seg_first <= first <= seg_last:
                    if seg_label != label and seg_last > first:
                        key = (seg_label, first + 1)
                        self._committed.append(key)
                        last_start = first + 1
                        self._stats["revised"] += 1
                        events.append(PhonemeEvent(seg_label, self.t0 + key[1] / _FRAME_RATE, None))
                    break
        seen = {}
        blocked = False  # onsets commit in order: one not yet stable holds back the rest
        for label, first, _last in segments:
            if first <= last_start:
                continue
            key = (label, first)
            since = self._seen.get(key, now)
            seen[key] = since
            if blocked or not (final or now - since >= self.stability - 1e-9):
                blocked = True
                continue
            if self._committed and self._committed[-1][0] == label:
                # The same phone again right after itself: one phone.
                last_start = first
                self._committed.append(key)
                continue
            self._committed.append(key)
            last_start = first
            events.append(PhonemeEvent(label, self.t0 + first / _FRAME_RATE, None))
        # Remember when each still-pending candidate was first seen (the rest are forgotten).
        self._seen = {key: value for key, value in seen.items() if key[1] > last_start}
        self._stats["events"] += len(events)
        return events
