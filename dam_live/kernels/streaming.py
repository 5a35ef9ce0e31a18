"""Public wrappers of the evaluation kernels, and :func:`warm_up`.

Each wrapper takes the model's :class:`~dam_live.model.KernelArgs` (from
:meth:`DamModel.kernel_args() <dam_live.model.DamModel.kernel_args>`), the
frame times, the instance arrays and a preallocated output, checks what the
kernel cannot (lengths that must agree), and runs the private kernel of
:mod:`._streaming`. They are on the per-frame path: a few shape checks, no
copies. Dtype, dimension, contiguity and writability are the signature's
business; when it rejects the arguments the wrapper says which one is
wrong. Instance and time arrays at fault raise
:class:`~dam_live.errors.EventError`, a bad ``KernelArgs``
:class:`~dam_live.errors.ModelError`.

Not checked per call (the callers keep them): instances sorted by centre,
class indices below the model's class count, ``counts[s]`` at most the
capacity, sorted *times* for :func:`evaluate_block`.
"""

from __future__ import annotations

import numpy as np

from ..errors import EventError, ModelError
from ._streaming import _evaluate_block, _evaluate_streams, _limit_block, _limit_streams

__all__ = ["evaluate_block", "evaluate_streams", "limit_block", "limit_streams", "warm_up"]

_REAL = (int, float, np.integer, np.floating)
_BOOL = (bool, np.bool_)
#: The fields of dam_live.model.KernelArgs, in order, with what the kernels
#: take: (name, dtype, ndim) for arrays, (name, Python types, 0) for
#: scalars (this package does not import the model: same layer).
_ARGS_TYPES = (
    ("coef", np.float64, 3), ("span_before", np.float64, 2), ("span_after", np.float64, 2),
    ("weight", np.float64, 2), ("offset", np.float64, 2), ("power", np.float64, 1), ("cut", np.float64, 1),
    ("scale", np.float64, 1), ("truncation", _REAL, 0), ("epsilon", _REAL, 0), ("reach", _REAL, 0),
    ("normalised", _BOOL, 0), ("shared_span", _BOOL, 0), ("clamp", _REAL, 0), ("lead", _REAL, 0),
    ("window", np.float64, 1), ("min_duration", _REAL, 0), ("duration_cap", _REAL, 0), ("plateau", _REAL, 0),
    ("hold", np.float64, 1), ("rest", np.float64, 1),
)  # fmt: skip


def evaluate_block(args, times, cls, mu, dur, dspan, fade, fade_length, out) -> None:
    """Frames of one stream at sorted *times*, written into *out*.

    Parameters
    ----------
    args : dam_live.model.KernelArgs
        The model, as :meth:`DamModel.kernel_args` gives it.
    times : np.ndarray [shape=(T,), float64, seconds, sorted]
    cls : np.ndarray [shape=(N,), int32], animeme class of each instance (DamModel.animeme_class)
    mu, dur, dspan, fade : np.ndarray [shape=(N,), float64, seconds]
        Centre, duration, capped duration and fade start of each instance
        (sorted by centre; fade +inf: never).
    fade_length : float, seconds of the interrupt fade
    out : np.ndarray [shape=(T, C), float64, C-contiguous, writable]
    """
    try:  # the lengths the kernel trusts (numba does not check bounds)
        n = len(mu)
        ok = (len(cls) == n and len(dur) == n and len(dspan) == n and len(fade) == n
              and len(out) == len(times) and out.shape[1] == args.coef.shape[2])
    except (AttributeError, IndexError, TypeError):
        ok = False
    if ok:
        try:
            _evaluate_block(times, cls, mu, dur, dspan, fade, fade_length, *args, out)
            return
        except TypeError:  # no signature matches: say which argument is wrong
            pass
    _raise_for(args, (("times", times, np.float64, 1), ("cls", cls, np.int32, 1), ("mu", mu, np.float64, 1),
                      ("dur", dur, np.float64, 1), ("dspan", dspan, np.float64, 1),
                      ("fade", fade, np.float64, 1), ("out", out, np.float64, 2)),
               rows=("cls", "mu", "dur", "dspan", "fade"), frames=("times", "out"), fade_length=fade_length)


def evaluate_streams(args, times, counts, cls, mu, dur, dspan, fade, fade_length, out) -> None:
    """One tick of many streams sharing one model, written into *out*.

    Stream s is evaluated at ``times[s]`` from its ``counts[s]`` instances,
    the first ones of row s of the instance arrays (sorted by centre).

    Parameters
    ----------
    args : dam_live.model.KernelArgs
    times : np.ndarray [shape=(S,), float64, seconds]
    counts : np.ndarray [shape=(S,), int32], instances per stream (<= capacity)
    cls : np.ndarray [shape=(S, capacity), int32]
    mu, dur, dspan, fade : np.ndarray [shape=(S, capacity), float64, seconds]
    fade_length : float, seconds of the interrupt fade
    out : np.ndarray [shape=(S, C), float64, C-contiguous, writable]
    """
    try:  # the shapes the kernel trusts (numba does not check bounds)
        shape = mu.shape
        ok = (cls.shape == shape and dur.shape == shape and dspan.shape == shape and fade.shape == shape
              and len(times) == len(counts) == shape[0] == len(out) and out.shape[1] == args.coef.shape[2])
    except (AttributeError, IndexError, TypeError):
        ok = False
    if ok:
        try:
            _evaluate_streams(times, counts, cls, mu, dur, dspan, fade, fade_length, *args, out)
            return
        except TypeError:
            pass
    _raise_for(args, (("times", times, np.float64, 1), ("counts", counts, np.int32, 1),
                      ("cls", cls, np.int32, 2), ("mu", mu, np.float64, 2), ("dur", dur, np.float64, 2),
                      ("dspan", dspan, np.float64, 2), ("fade", fade, np.float64, 2),
                      ("out", out, np.float64, 2)),
               rows=("cls", "mu", "dur", "dspan", "fade"), frames=("times", "counts", "cls", "out"),
               fade_length=fade_length)


def limit_block(times, out, max_speed, last_time, last_frame) -> None:
    """The speed limit (:attr:`DamModel.max_speed <dam_live.model.DamModel.max_speed>`)
    over one stream's frames, in place.

    Row i of *out* moves at most ``max_speed * |times[i] - times[i-1]|`` per
    channel from row i - 1 (the first row from the stream's previous frame);
    the stream's state is updated to the last row.

    Parameters
    ----------
    times : np.ndarray [shape=(T,), float64, seconds]
    out : np.ndarray [shape=(T, C), float64, C-contiguous, writable], the raw frames
    max_speed : float, units per second (> 0)
    last_time : np.ndarray [shape=(1,), float64], the previous frame's time (NaN: none)
    last_frame : np.ndarray [shape=(C,), float64], the previous frame
    """
    try:  # the lengths the kernel trusts; the rest is the signature's business (per frame: no more)
        ok = len(times) == len(out) and len(last_time) == 1 and len(last_frame) == out.shape[1]
    except (AttributeError, IndexError, TypeError):
        ok = False
    _run_limit(_limit_block, ok, times, out, max_speed, last_time, last_frame, state_ndim=1)


def limit_streams(times, out, max_speed, last_time, last_frame) -> None:
    """The speed limit of one tick of many streams, in place: row s of *out*
    (stream s at ``times[s]``) from that stream's previous frame.

    Parameters
    ----------
    times : np.ndarray [shape=(S,), float64, seconds]
    out : np.ndarray [shape=(S, C), float64, C-contiguous, writable]
    max_speed : float, units per second (> 0)
    last_time : np.ndarray [shape=(S,), float64] (NaN: the stream has no frame yet)
    last_frame : np.ndarray [shape=(S, C), float64]
    """
    try:
        ok = len(times) == len(out) == len(last_time) == len(last_frame) and last_frame.shape[1:] == out.shape[1:]
    except (AttributeError, IndexError, TypeError):
        ok = False
    _run_limit(_limit_streams, ok, times, out, max_speed, last_time, last_frame, state_ndim=2)


def _run_limit(kernel, lengths_ok, times, out, max_speed, last_time, last_frame, *, state_ndim) -> None:
    """Run a speed-limit kernel when the lengths agree and the signature takes the
    arguments; else raise the error that explains why it was refused."""
    if lengths_ok:
        try:
            if max_speed > 0:
                kernel(times, out, max_speed, last_time, last_frame)
                return
        except TypeError:
            pass
    if isinstance(max_speed, _BOOL) or not isinstance(max_speed, _REAL) or not max_speed > 0:
        raise ModelError(f"max_speed: expected units per second > 0, got {max_speed!r}")
    arrays = (("times", times, np.float64, 1), ("out", out, np.float64, 2),
              ("last_time", last_time, np.float64, 1), ("last_frame", last_frame, np.float64, state_ndim))
    for name, value, dtype, ndim in arrays:
        problem = _array_problem(name, value, dtype, ndim)
        if problem:
            raise EventError(problem)
    raise EventError("speed limit: times, frames and the stream state differ in length: "
                     + ", ".join(f"{name} {value.shape}" for name, value, _, _ in arrays))


def _array_problem(name, value, dtype, ndim) -> str | None:
    if not isinstance(value, np.ndarray):
        return f"{name}: expected a numpy array, got {type(value).__name__}"
    if value.dtype != dtype or value.ndim != ndim:
        return f"{name}: expected a {ndim}-D {np.dtype(dtype).name} array, got {value.ndim}-D {value.dtype.name}"
    if not value.flags.c_contiguous:
        return f"{name}: expected a C-contiguous array (np.ascontiguousarray)"
    if not value.flags.writeable:
        return f"{name}: the kernels take writable arrays (pass a copy)"
    return None


def _raise_for(args, arrays, *, rows, frames, fade_length) -> None:
    """Raise the error that explains why a kernel call was refused."""
    fields = getattr(args, "_fields", None)
    if fields != tuple(name for name, _, _ in _ARGS_TYPES):
        raise ModelError(f"expected the model's KernelArgs (DamModel.kernel_args()), got {type(args).__name__}")
    for name, kind, ndim in _ARGS_TYPES:
        value = getattr(args, name)
        if ndim:
            problem = _array_problem(f"KernelArgs.{name}", value, kind, ndim)
        elif not isinstance(value, kind):
            problem = f"KernelArgs.{name}: expected {'true or false' if kind is _BOOL else 'a number'}, got {value!r}"
        else:
            problem = None
        if problem:
            raise ModelError(problem)
    for name, value, dtype, ndim in arrays:
        problem = _array_problem(name, value, dtype, ndim)
        if problem:
            raise EventError(problem)
    found = {name: value for name, value, _, _ in arrays}
    shapes = {name: found[name].shape for name in rows}
    if len(set(shapes.values())) > 1:
        raise EventError(f"instance arrays differ in shape: {shapes}")
    firsts = {name: found[name].shape[0] for name in frames}
    if len(set(firsts.values())) > 1:
        raise EventError(f"frame/stream counts differ: {firsts}")
    if found["out"].shape[1] != args.coef.shape[2]:
        raise EventError(f"out: expected {args.coef.shape[2]} channels (columns), got {found['out'].shape[1]}")
    if not isinstance(fade_length, _REAL):
        raise EventError(f"fade_length: expected seconds, got {fade_length!r}")
    raise EventError("the kernel refused its arguments")  # not reached with the checks above


def warm_up() -> None:
    """Run every evaluation kernel once on tiny inputs.

    The explicit signatures already compile the kernels (or load them from
    the on-disk cache) when :mod:`dam_live.kernels` is imported; servers
    call this before opening sockets so that nothing is left for the first
    tick.
    """
    one = np.ones(1)
    cls = np.zeros(1, np.int32)
    coef = np.zeros((1, 1, 1))
    span = np.ones((1, 1))
    model = (coef, span, span, span, np.zeros((1, 1)), np.full(1, 2.0), np.zeros(1), np.ones(1), 3.0, 1e-4,
             1.0, False, True, np.inf, 0.0, np.full(2, np.inf), 0.0, 0.3, 0.0, np.zeros(1), np.zeros(1))
    out = np.empty((1, 1))
    _evaluate_block(one, cls, one, one, one, one, 0.1, *model, out)
    _evaluate_streams(one, np.ones(1, np.int32), cls.reshape(1, 1), one.reshape(1, 1), one.reshape(1, 1),
                      one.reshape(1, 1), one.reshape(1, 1), 0.1, *model, out)
    _limit_block(one, out, 1.0, np.full(1, np.nan), np.zeros(1))
    _limit_streams(one, out, 1.0, np.zeros(1), np.zeros((1, 1)))
