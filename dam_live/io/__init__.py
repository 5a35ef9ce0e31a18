"""Readers and writers for the files users have: Live Link Face CSV captures,
Praat TextGrids, phoneme JSON Lines, frame CSV / JSON Lines, WAV audio
(:mod:`~dam_live.io.wav`), and any media file FFmpeg reads
(:mod:`~dam_live.io.media`: ffprobe's description, the audio's length, the
audio as WAV).

Every reader raises :class:`~dam_live.errors.DataError` naming the file and
the problem.
"""
