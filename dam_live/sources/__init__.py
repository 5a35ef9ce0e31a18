"""Phoneme sources: everything that turns something into timed phonemes.

- :mod:`~dam_live.sources.text`: English text, read with the CMU dictionary
  and timed with the model's mean durations;
- :mod:`~dam_live.sources.align`: a recording and its transcript, forced
  aligned with pocketsphinx;
- :mod:`~dam_live.sources.espeak`: offline speech from libespeak-ng, with
  its own phoneme timings;
- :mod:`~dam_live.sources.tts`: the timing messages of hosted TTS services
  (Azure, Polly, Cartesia, ElevenLabs).

Each gives :class:`~dam_live.events.PhonemeEvent` lists (the aligner gives
TextGrid tiers of ``(start, end, phone)`` intervals, which
:func:`dam_live.io.textgrid.phones_from_intervals` turns into events); the
evaluator (:mod:`dam_live.stream`, :mod:`dam_live.synth`) takes it from
there. The sources that start from written words (text, align, the
ElevenLabs words of tts) read them one way, :mod:`~dam_live.sources.lexicon`:
the CMU dictionary and a letter-by-letter speller for the words it lacks.
"""
