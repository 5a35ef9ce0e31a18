"""dam_live: real-time lip sync with the Dominated Animeme Model.

The core, with no I/O: :class:`~dam_live.model.DamModel` (the versioned model
file), :func:`~dam_live.synth.synthesize` (offline evaluation) and
:class:`~dam_live.stream.StreamingEvaluator` (the incremental evaluator).
Transports, training and the preview live in subpackages.
"""

__version__ = "0.1.0"
