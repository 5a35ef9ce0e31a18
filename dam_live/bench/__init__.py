"""Benchmarks: speed and latency figures, printed by ``dam-live bench``.

- :mod:`~dam_live.bench.core`: the evaluator (offline, streaming, many
  streams, first frame), against the NumPy reference in the same run;
- :mod:`~dam_live.bench.live`: the live server on loopback (latency, jitter,
  streams per core);
- :mod:`~dam_live.bench.train`: training speed on the shared data.

Never timing asserts in tests: the figures are printed for people to read.
"""
