"""The text front end: English text to timed phonemes.

:func:`text_to_events` reads each word with the CMU pronouncing dictionary
(:func:`dam_live.sources.lexicon.pronounce_word`: digits one by one, an
unknown word spelled letter by letter), makes punctuation a pause, and times
each phoneme with the model's mean durations (``dam-live synth --text``,
``preview --text``, the live benchmark). No numba, no model evaluation: this
only makes events.
"""

from __future__ import annotations

import logging
import re

from ..errors import DamLiveError
from ..events import PhonemeEvent
from ..model import DamModel
from ..phonemes import SILENCE, canonical
from .lexicon import read_word

__all__ = ["text_to_events"]

logger = logging.getLogger(__name__)

_PAUSE = re.compile(r"[,.;:!?]")
# A word (as lexicon.read_word reads it), a digit, or a pause mark.
_TEXT_TOKEN = re.compile(r"[A-Za-z][A-Za-z']*|\d|[,.;:!?]")


def text_to_events(
    text: str,
    model: DamModel,
    *,
    start: float = 0.0,
    rate: float = 1.0,
    lead_silence: float = 0.2,
    pause: float = 0.25,
    trail_silence: float = 0.5,
) -> list[PhonemeEvent]:
    """Phoneme events for *text*, from the CMU dictionary and the model's mean durations.

    Parameters
    ----------
    text : str
        English text; punctuation , . ; : ! ? makes a pause.
    model : DamModel
        Supplies mean phoneme durations.
    start : float
        Seconds of the first event.
    rate : float
        Speaking rate multiplier (2.0 speaks twice as fast).
    lead_silence, pause, trail_silence : float
        Seconds of silence at the start, at punctuation, and at least at the
        end (the mouth eases to rest through it).

    Words missing from the dictionary are spelled letter by letter (logged).
    """
    if not rate > 0:
        raise DamLiveError(f"rate must be > 0, got {rate!r}")
    phones: list[str] = []
    for token in _TEXT_TOKEN.findall(text):
        if _PAUSE.fullmatch(token):
            phones.append(SILENCE)
            continue
        word_phones, spelled = read_word(token)
        if spelled:
            logger.warning("%r is not in the CMU dictionary: spelling it letter by letter", token)
        phones.extend(word_phones)
    if not any(p != SILENCE for p in phones):
        raise DamLiveError(f"no pronounceable words in {text!r}")
    events = [PhonemeEvent(SILENCE, start, start + lead_silence)]
    t = start + lead_silence
    for phone in phones:
        phoneme = canonical(phone)
        duration = (pause if phoneme == SILENCE else model.mean_duration(phoneme)) / rate
        if phoneme == SILENCE and events[-1].phoneme == SILENCE:
            continue
        events.append(PhonemeEvent(phoneme, t, t + duration))
        t += duration
    if events[-1].phoneme == SILENCE:
        last = events.pop()
        t = last.start
    events.append(PhonemeEvent(SILENCE, t, t + trail_silence))
    return events
