"""All numba code of dam_live: the evaluation kernels and the training kernels.

Modules (private ones start with an underscore; numba code only there)::

    kernels/__init__.py   this map; re-exports the streaming wrappers
    kernels/streaming.py  public wrappers of the evaluation kernels
                          (evaluate_block, evaluate_streams), of the output
                          speed limit (limit_block, limit_streams) and warm_up()
    kernels/training.py   public wrappers of the DAM training kernels
                          (train_dam_gram, train_dam_loss, cholesky_solve)
    kernels/baselines.py  public wrappers of the baselines' training kernels
                          (train_cm_loss, train_cm_projected, train_mmm_loss)
    kernels/_streaming.py the evaluation kernels: explicit signatures, cache=True
    kernels/_training.py  the DAM training kernels: compiled lazily, cache=True
    kernels/_baselines.py the Cohen-Massaro and MMM training kernels (likewise)
    kernels/text.py       TextTemplate: a message's text filled in by a kernel
                          (the WebSocket frames of many streams)
    kernels/_text.py      its kernel: explicit signature, cache=True
    kernels/_shared.py    the @njit(inline="always") helpers both inline

Two conventions, kept apart:

- The evaluation kernels run per frame (:mod:`dam_live.synth`,
  :mod:`dam_live.stream`): explicit signatures compile them when this
  package is imported (or load them from the on-disk cache after the first
  run), never during a frame. :func:`warm_up` runs them once, for servers
  to call before opening sockets. Importing this package imports neither
  the training wrappers nor the training kernels.
- The training kernels (:mod:`dam_live.train`; import
  :mod:`dam_live.kernels.training`) compile on first use, with no
  signatures, so the streaming path never compiles or loads them.

The kernels take only arrays and scalars (structure of arrays, outputs
preallocated) and validate nothing; their wrappers check shapes and raise
the errors of :mod:`dam_live.errors` (EventError / ModelError for
evaluation, TrainingError for training). The evaluation kernels are checked
against :func:`dam_live.reference.evaluate_reference` in
``tests/test_kernels.py``, the training kernels against NumPy references
and finite differences in ``tests/test_kernels_train.py``.

Argument convention of the evaluation kernels (N instances, K classes,
M+1 coefficients, C channels): frame ``times`` float64, then the instances
``cls`` int32 and ``mu``/``dur``/``dspan``/``fade`` float64 (N,), sorted by
``mu`` (one row per stream for :func:`evaluate_streams`), ``fade_length``
(seconds), then the model as :class:`dam_live.model.KernelArgs` gives it
(:meth:`DamModel.kernel_args() <dam_live.model.DamModel.kernel_args>`,
passed whole to the wrappers, unpacked in this order to the kernels):

- ``coef`` float64 (K, M+1, C); ``span_before``/``span_after``, the
  dominance ``weight`` and the centre ``offset`` (seconds) float64 (K, C);
  the shape exponent ``power``, the taper's ``cut`` (g(truncation), 0
  without a taper) and ``scale`` (1 / (1 - cut)) float64 (K,);
- ``truncation``, ``epsilon``, ``reach`` (= truncation * max span *
  duration cap + max |offset|, seconds) scalars;
- ``normalised``: output form; ``shared_span``: every channel of a class
  has the same span (on each side) and offset, so one exp per instance
  serves all channels; ``clamp``: the animeme's normalised time is
  clamped to [-clamp, clamp] (inf: never; 1/2 holds its end values
  outside the phoneme); ``lead`` (seconds: an instance starts at
  ``mu + lead - dur / 2``) and ``window``, the anticipation and carry-over
  limits (a pair of seconds; inf: none): an instance counts from
  ``window[0]`` seconds before its start, faded in with a smoothstep, until
  ``window[1]`` seconds after its end, faded out with one; ``min_duration`` (seconds): the animeme's
  normalised time is ``(t - mu) / max(dur, min_duration)``; ``duration_cap``
  and ``plateau`` (seconds): an instance longer than the cap holds its
  dominance's peak over ``min(dur - cap, plateau)`` seconds around its centre;
- ``rest`` float64 (C,);

and last the output ``out`` float64 (T, C) or (S, C).

numba's cache follows each cached kernel's own file, not the files of the
helpers it inlines: :func:`_drop_stale_caches` (run on import) deletes the
cached kernels that are older than ``_shared.py``, so an edited helper is
never run stale.
"""

from __future__ import annotations

from pathlib import Path


def _drop_stale_caches() -> None:
    """Delete cached kernels older than the inline helpers they were compiled with."""
    here = Path(__file__).parent
    try:
        helpers = (here / "_shared.py").stat().st_mtime
        for cached in (here / "__pycache__").glob("_*.nb[ic]"):
            if cached.name.split(".")[0] in ("_streaming", "_training", "_baselines") and cached.stat().st_mtime < helpers:
                cached.unlink()
    except OSError:  # no cache folder, or a read-only install: nothing to do
        pass


_drop_stale_caches()

from .streaming import evaluate_block, evaluate_streams, limit_block, limit_streams, warm_up  # noqa: E402

__all__ = ["evaluate_block", "evaluate_streams", "limit_block", "limit_streams", "warm_up"]
