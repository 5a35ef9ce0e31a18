"""Phoneme sources: everything that turns something into timed phonemes.

- :mod:`~dam_live.sources.text`: English text, read with the CMU dictionary
  and timed with the model's mean durations;
- :mod:`~dam_live.sources.align`: a recording and its transcript, forced
  aligned with pocketsphinx;
- :mod:`~dam_live.sources.espeak`: offline speech from libespeak-ng, with
  its own phoneme timings;
- :mod:`~dam_live.sources.tts`: the timing messages of hosted TTS services
  (Azure, Polly, Cartesia, ElevenLabs).

Each gives :class:`~dam_live.events.PhonemeEvent` lists; the evaluator
(:mod:`dam_live.stream`, :mod:`dam_live.synth`) takes it from there.
"""
