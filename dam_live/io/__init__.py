"""Readers and writers for the files users have: Live Link Face CSV captures,
Praat TextGrids, phoneme JSON Lines, frame CSV / JSON Lines.

Every reader raises :class:`~dam_live.errors.DataError` naming the file and
the problem.
"""
