"""The DAM model and its file format.

A model file is JSON, human-readable and versioned. Format version 1::

    {
      "format": "dam_live.model",
      "version": 1,
      "channels": ["JawOpen", "MouthClose", ...],        # C control signals
      "classes": ["sil", "AA", "AE", ...],               # K phoneme classes
      "order": 3,                                         # polynomial order M
      "coefficients": [[[...C], ...M+1], ...K],           # a[k][m][c]
      "sigma": [...K] or [[...C], ...K],                  # span of each class
      "sigma_after": null | same shape as sigma,          # carry-over span (optional)
      "weight": absent | [...K] or [[...C], ...K],         # dominance weight (optional)
      "offset": absent | [...K] or [[...C], ...K],         # dominance centre offset, s (optional)
      "hold_ends": absent | true | h,                     # clamp u to [-1/2, 1/2] or [-h, h] (optional)
      "dominance": absent | "gaussian" | "exponential",   # dominance shape (optional)
      "power": absent | p | [...K],                       # dominance shape exponent (optional)
      "taper": absent | true,                             # dominances reach 0 at the truncation (optional)
      "duration_exponent": absent | beta,                 # how spans scale with duration (optional)
      "anticipation_limit": absent | L,                   # no influence before start - L, s (optional)
      "carryover_limit": absent | R,                      # no influence after end + R, s (optional)
      "min_duration": absent | d_min,                     # floor of the duration in u and spans, s (optional)
      "plateau": absent | P,                              # long phonemes hold their dominance's peak, s (optional)
      "silence_hold": absent | S,                         # silences play half their animeme next to speech, s (optional)
      "max_speed": absent | v,                            # no channel moves faster than v per second (optional)
      "context_groups": absent | [["sil", ...], ...],     # G groups of classes, for context animemes (optional)
      "context_coefficients": absent | {"g": {"AA": [[...C], ...M+1], ...}, ...},  # the animemes of
                                                          # (group g, class) pairs that are not the class's own (optional)
      "output_form": "sum" | "normalised",
      "truncation": 3.0,                                  # K_trunc, in spans
      "duration_cap": 0.3,                                # seconds
      "epsilon": 1e-4,                                    # normalised form only
      "lead": 0.0,                                        # seconds the face leads the audio
      "rest_pose": [...C],
      "fallbacks": {"ZH": "SH", ...},                     # phonemes without a class
      "mean_durations": {"AA": 0.11, ...},                # seconds, for text timing
      "metadata": {...}                                   # free: data, date, scores
    }

The math (``../shared/reference/models.md``), for a phoneme instance j of
class k with start s, end e, duration d = e - s and centre mu = (s + e) / 2
- lead::

    u      = (t - mu) / d                                  normalised time
    A(u)   = sum_m a[k, m, :] * u**m                       the animeme
    D(t)   = weight[k] * exp(-(t - mu)**2 / (2 * (sigma[k] * dspan)**2)),  dspan = min(d, duration_cap)
    sum:        w(t) = rest + sum_j D_j(t) A_j(u_j)
    normalised: w(t) = rest + sum_j D_j(t) A_j(u_j) / (epsilon + sum_j D_j(t))

In the normalised form epsilon also anchors the output to the rest pose
where the dominances thin out (before the first phoneme of an utterance,
after the last); a tiny epsilon holds the nearest animeme until its
truncation instead.

The general dominance (every field below optional; absent, it is the
paper's Gaussian above)::

    tau    = t - mu - offset[k]                            centre offset, seconds
    s      = sigma[k] * dspan  (sigma_after[k] for tau > 0)
    dspan  = cap * (min(d, cap) / cap) ** duration_exponent
    g(x)   = exp(-x**p / p),  x = |tau| / s,  p = power[k]
    D(t)   = weight[k] * g(x)                              x <= truncation, else 0
    taper: D(t) = weight[k] * (g(x) - g(T)) / (1 - g(T))   x < T = truncation, else 0

p = 2 is the Gaussian, p = 1 Cohen-Massaro's exponential (``dominance =
"exponential"`` is the same as ``power = 1``; heavier tails, it needs a
larger truncation: 8 spans leave exp(-8) = 3e-4 at the edge). With
``taper`` every dominance falls continuously to zero at its truncation,
so no frame jumps where an instance stops counting. ``duration_exponent``
1 (the default) is DAM's span proportional to the capped duration; 0 makes
every span ``sigma * duration_cap`` seconds whatever the duration, as
Cohen-Massaro's rates are: with M = 0, p = 1, exponent 0, the normalised
form, a large truncation and a small epsilon this model *is*
Cohen-Massaro (``../shared/reference/models.md``). ``offset`` moves a
dominance's centre (positive: later), not the animeme's time.

With ``anticipation_limit`` L every dominance is multiplied by a window
that is 0 until L seconds before its phoneme starts and rises with a
smoothstep to 1 at the start: a phoneme influences nothing before
``start - L``. A streaming source that sends each phoneme L seconds ahead
(the live lookahead) then gives exactly the offline output, continuously
(a phoneme that becomes known does not pop in); a model fitted with the
limit was fitted on what the streaming evaluator will see.

With ``carryover_limit`` R every dominance is also multiplied by a window
that is 1 until its phoneme ends and falls with a smoothstep to 0 at
``end + R``: a phoneme influences nothing R seconds after it ends, so a
silence longer than R (past its hold) shows only the silence, whatever the
weights and tails of the phonemes before it.

With ``min_duration`` d_min the normalised time is ``u = (t - mu) /
max(d, d_min)`` and spans follow ``max(d, d_min)``: a phoneme shorter than
d_min (a 5 ms blip from an aligner) moves the mouth no faster than one of
d_min would.

With ``plateau`` P a phoneme longer than the duration cap holds its
dominance's peak over its extra length, up to P seconds of it (tau is
measured from the edges of a middle stretch of ``min(d - cap, P)``
seconds): a long vowel or a long silence holds the mouth through its middle
instead of leaving a stretch where only the tails of far dominances
compete.

A class named ``sil_lead`` (:data:`LEAD_SILENCE`, optional) is the
*leading* silence: a silence before any speech of an utterance (from the
start of the events, or of a stream, or after an interrupt or reset). A
silence after speech (a pause, the end) is ``sil``. Without the class, a
leading silence is ``sil`` as before.

With ``silence_hold`` S a silence after speech plays the first half of its
animeme (u from -1/2 to 0) over the S seconds after its start and holds
A(0) after (the lips settle after speech, then rest), and a leading
silence holds A(0) until S seconds before its end and plays its second
half over them (the breath before speech). Whatever a silence's length,
its gestures stay next to speech and a long silence rests, instead of the
data's silence gestures being stretched over it.

With ``max_speed`` v the frames, in the order they are asked for, are
limited in speed: no channel moves by more than ``v * |t - t_prev|``
from the previous frame (the first frame, and the first after a stream's
reset, is not limited). The dominance mix can hand a channel from one
heavy-weighted phoneme to the next within a few milliseconds; a real face
cannot move that fast, and the limit keeps such a hand-over from showing
as a pop. Offline synthesis and a stream asked for the same frame times
give the same frames.

With ``context_groups`` and ``context_coefficients`` (given together) the
animemes depend on the phoneme before: the classes are split into G
groups (each class in exactly one), and an instance of class k whose
previous instance (in time, in the same utterance) is of a class in group
g plays ``context_coefficients[g, k]`` instead of ``coefficients[k]``.
The first instance of an utterance (of a stream, after an interrupt or a
reset) counts as following the group of the leading silence class. Its
dominance is still class k's: only the animeme changes. The left context
is known to a stream when a phoneme arrives, so streaming still equals
offline. ``coefficients`` stays the class's own animeme (what the context
animemes were pulled toward in training, and what a tool that shows one
pose per class uses).

With ``hold_ends`` the animeme is evaluated at u clamped to [-1/2, 1/2]
(``true``) or to [-h, h] (a number h): it holds its end values outside its
phoneme, or just past it, instead of extrapolating the polynomial into the
neighbours' time.

``weight`` is the seed's "weighted Gaussian dominance": how strongly a class
holds the mouth against its neighbours (1 when absent). It only matters in
the normalised form; in the sum form it is the same as scaling the animeme.

``sigma_after`` (when given) is used for t > mu, ``sigma`` for t <= mu: the
anticipation and carry-over spans. An instance only counts where
``|t - mu| <= truncation * sigma * dspan``. The duration cap keeps a long
pause from spreading its influence over seconds; the normalised time u
still uses the real duration.

Animemes are offsets from the rest pose in both forms, so a model with all
coefficients zero holds the rest pose.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Mapping, NamedTuple, Sequence

import numpy as np

from .errors import ModelError, PhonemeError
from .phonemes import PHONEMES, SILENCE, VOWELS, canonical, phoneme_to_oculus

#: Largest |coefficient| and |rest pose| a model file may hold: blend weights
#: are about 0-1 and a trained animeme's coefficients a few units (a fit with
#: almost no ridge on little data can reach thousands); 1e308 would load and
#: then put out inf.
MAX_COEFFICIENT = 1e6

#: The class of a silence before any speech of an utterance (optional in a
#: model; not a phoneme: events say ``sil``, the evaluator picks the class).
LEAD_SILENCE = "sil_lead"

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "OUTPUT_FORMS",
    "DOMINANCE_SHAPES",
    "POWER_BOUNDS",
    "MAX_OFFSET",
    "LEAD_SILENCE",
    "DEFAULT_MEAN_DURATION",
    "DamModel",
    "KernelArgs",
    "load_model",
    "load_default_model",
    "audio_model_path",
    "load_audio_model",
    "default_model_path",
    "default_fallbacks",
]

FORMAT_NAME = "dam_live.model"
FORMAT_VERSION = 1
OUTPUT_FORMS = ("sum", "normalised")
DOMINANCE_SHAPES = ("gaussian", "exponential")
#: Allowed dominance shape exponents p (exp(-x**p / p)).
POWER_BOUNDS = (0.5, 4.0)
#: Largest dominance centre offset, seconds.
MAX_OFFSET = 0.5
#: Duration used for a phoneme with no mean duration in the model (seconds).
DEFAULT_MEAN_DURATION = 0.08
_DEFAULT_MODEL_FILE = "default.json"
#: The embedded model for audio input (trained on recognised phones).
_AUDIO_MODEL_FILE = "audio.json"

OutputForm = Literal["sum", "normalised"]


class KernelArgs(NamedTuple):
    """A model in the form the evaluation kernels take (:mod:`dam_live.kernels`).

    Made by :meth:`DamModel.kernel_args` (consistent by construction) and
    passed whole to :func:`dam_live.kernels.evaluate_block` and
    :func:`~dam_live.kernels.evaluate_streams`; the fields are in the order
    of the kernels' signatures. Arrays are float64, C-contiguous and
    writable (numba's signatures take mutable arrays): do not modify them.
    Plain NumPy and Python values, so loading a model imports no numba.
    """

    # The kernels take an instance's animeme class a = k + K * g
    # (DamModel.animeme_class): coef has a row per animeme class (G = 1
    # without context animemes), the dominance arrays one per class, k = a % K.
    coef: np.ndarray  # [shape=(G*K, M+1, C)]
    span_before: np.ndarray  # [shape=(K, C)], sigma for tau <= 0
    span_after: np.ndarray  # [shape=(K, C)], sigma for tau > 0
    weight: np.ndarray  # [shape=(K, C)], dominance weights
    offset: np.ndarray  # [shape=(K, C)], seconds, dominance centre offsets
    power: np.ndarray  # [shape=(K,)], dominance shape exponents p
    cut: np.ndarray  # [shape=(K,)], g(truncation) subtracted by the taper (0: no taper)
    scale: np.ndarray  # [shape=(K,)], 1 / (1 - cut)
    truncation: float  # spans
    epsilon: float
    reach: float  # seconds: truncation * max span * duration cap + max |offset|
    normalised: bool  # output form
    shared_span: bool  # every channel of a class has the same span (each side) and offset
    clamp: float  # the animeme's u is clamped to [-clamp, clamp] (inf: not clamped)
    lead: float  # seconds: an instance starts at mu + lead - dur / 2
    window: np.ndarray  # [shape=(2,)], seconds: the anticipation and carry-over limits (inf: none)
    min_duration: float  # seconds: u = (t - mu) / max(dur, min_duration)
    duration_cap: float  # seconds
    plateau: float  # seconds of a long phoneme's extra length held at the peak (0: none)
    hold: np.ndarray  # [shape=(K,)], seconds: a class plays its animeme's first half over this, then A(0) (0: none)
    rest: np.ndarray  # [shape=(C,)]


@dataclass(frozen=True, eq=False)
class DamModel:
    """A trained (or hand-set) Dominated Animeme Model.

    Construct through the keyword constructor or :meth:`from_dict` /
    :func:`load_model`; both validate every field and raise ModelError naming
    the field. Arrays are stored read-only.

    Attributes
    ----------
    channels : tuple of str, C names
    classes : tuple of str, K canonical phonemes that own an animeme
    order : int, the polynomial order M
    coefficients : np.ndarray [shape=(K, M+1, C)]
    sigma : np.ndarray [shape=(K,) or (K, C), positive]
        Span of each class as a multiple of the (capped) duration.
    sigma_after : np.ndarray or None, same shape as sigma
        Carry-over span; ``None`` means symmetric (= sigma).
    weight : np.ndarray or None [shape=(K,) or (K, C), positive]
        Dominance weight of each class; ``None`` means 1 everywhere.
    offset : np.ndarray or None [shape=(K,) or (K, C), seconds]
        Dominance centre offsets; ``None`` means 0.
    hold_ends : bool or float, clamp the normalised time u to [-1/2, 1/2]
        (True) or [-h, h] (a number h > 0); default False
    dominance : {"gaussian", "exponential"}, the dominance shape (default gaussian)
    power : float or np.ndarray [shape=(K,)] or None
        Dominance shape exponent p per class (2 Gaussian, 1 exponential);
        overrides ``dominance``. ``None``: from ``dominance``.
    taper : bool, dominances reach zero continuously at the truncation (default False)
    duration_exponent : float in [0, 1], how spans follow the capped duration (default 1)
    anticipation_limit : float or None, seconds before its start an instance may first
        influence a frame (a window; None: no limit)
    carryover_limit : float or None, seconds after its end an instance may last
        influence a frame (a window; None: no limit)
    min_duration : float, seconds, floor of the duration in u and the spans (default 0: none)
    plateau : float, seconds, the most of a long phoneme's extra length held at
        its dominance's peak (default 0: none)
    silence_hold : float, seconds next to speech over which a silence plays
        half its animeme (after speech: the first half, then A(0); a leading
        silence: A(0), then the second half); default 0: normalised time, as
        every class; needs the silence class
    max_speed : float or None, units per second: the fastest any channel may
        move between successive frames (None: no limit)
    context_groups : tuple of tuple of str, or None
        G groups of classes (each class in exactly one): the context of an
        instance is the group of the class before it (None: no context)
    context_coefficients : np.ndarray [shape=(G, K, M+1, C)] or None
        The animeme of class k after a class of group g (given with
        ``context_groups``)
    output_form : {"sum", "normalised"}
    truncation : float, spans beyond which an instance is ignored
    duration_cap : float, seconds, cap on the duration used for spans
    epsilon : float, stabiliser of the normalised form
    lead : float, seconds the mouth leads the audio (shifts every centre earlier)
    rest_pose : np.ndarray [shape=(C,)]
    fallbacks : dict, canonical phoneme -> class used for it
    mean_durations : dict, canonical phoneme -> seconds
    metadata : dict, free-form (training data, date, scores)
    """

    channels: tuple[str, ...]
    classes: tuple[str, ...]
    order: int
    coefficients: np.ndarray
    sigma: np.ndarray
    output_form: OutputForm = "sum"
    truncation: float = 3.0
    duration_cap: float = 0.3
    epsilon: float = 1e-4
    lead: float = 0.0
    rest_pose: np.ndarray | None = None
    sigma_after: np.ndarray | None = None
    weight: np.ndarray | None = None
    offset: np.ndarray | None = None
    hold_ends: bool | float = False
    dominance: str = "gaussian"
    power: float | np.ndarray | None = None
    taper: bool = False
    duration_exponent: float = 1.0
    anticipation_limit: float | None = None
    carryover_limit: float | None = None
    min_duration: float = 0.0
    plateau: float = 0.0
    silence_hold: float = 0.0
    max_speed: float | None = None
    context_groups: Sequence[Sequence[str]] | None = None
    context_coefficients: np.ndarray | None = None
    fallbacks: Mapping[str, str] = field(default_factory=dict)
    mean_durations: Mapping[str, float] = field(default_factory=dict)
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _validate(self)

    # -- derived views used by the evaluators -----------------------------
    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def n_classes(self) -> int:
        return len(self.classes)

    @property
    def n_context_groups(self) -> int:
        """G: groups of the previous class the animemes depend on (1 without context)."""
        return 1 if self.context_groups is None else len(self.context_groups)

    def context_group_of(self) -> np.ndarray:
        """int32 [shape=(K,)]: the context group of every class (zeros without context)."""
        return self._context_table.copy()

    def animeme_class(self, k: int, previous: int = -1) -> int:
        """The animeme class of an instance of class *k* after one of class
        *previous* (-1: the first of an utterance): ``k + K * group(previous)``,
        what the kernels and Instances.cls take; *k* itself without context."""
        if self.context_groups is None:
            return int(k)
        before = self.lead_class if previous < 0 else previous
        return int(k) + self.n_classes * int(self._context_table[before])

    def animeme_coefficients(self) -> np.ndarray:
        """Every animeme [shape=(G*K, M+1, C)], indexed by animeme class (read-only)."""
        if self.context_coefficients is None:
            return self.coefficients
        return self.context_coefficients.reshape(-1, self.order + 1, self.n_channels)

    @property
    def per_channel_sigma(self) -> bool:
        return self.sigma.ndim == 2

    def span_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(sigma_before, sigma_after), each [shape=(K, C)], float64 C-contiguous."""
        before = self.sigma if self.sigma.ndim == 2 else np.repeat(self.sigma[:, None], self.n_channels, 1)
        after_src = self.sigma if self.sigma_after is None else self.sigma_after
        after = after_src if after_src.ndim == 2 else np.repeat(after_src[:, None], self.n_channels, 1)
        return np.array(before, np.float64, order="C"), np.array(after, np.float64, order="C")  # writable copies

    def weight_array(self) -> np.ndarray:
        """Dominance weights [shape=(K, C)], float64 C-contiguous (ones when the model has none)."""
        if self.weight is None:
            return np.ones((self.n_classes, self.n_channels))
        w = self.weight if self.weight.ndim == 2 else np.repeat(self.weight[:, None], self.n_channels, 1)
        return np.array(w, np.float64, order="C")

    def offset_array(self) -> np.ndarray:
        """Dominance centre offsets [shape=(K, C)], seconds, float64 C-contiguous (zeros when none)."""
        if self.offset is None:
            return np.zeros((self.n_classes, self.n_channels))
        o = self.offset if self.offset.ndim == 2 else np.repeat(self.offset[:, None], self.n_channels, 1)
        return np.array(o, np.float64, order="C")

    def power_array(self) -> np.ndarray:
        """Dominance shape exponent p of each class [shape=(K,)], float64."""
        if self.power is None:
            p = 1.0 if self.dominance == "exponential" else 2.0
            return np.full(self.n_classes, p)
        return np.array(np.broadcast_to(self.power, (self.n_classes,)), np.float64)

    def hold_array(self) -> np.ndarray:
        """Per class, the kernels' hold [shape=(K,)], float64: ``silence_hold``
        S for the silence class (its first half over S s after its start),
        -S for the leading silence (its second half over S s before its
        end), 0 elsewhere (normalised time)."""
        holds = np.zeros(self.n_classes)
        if self.silence_hold > 0.0:
            holds[self.classes.index(SILENCE)] = self.silence_hold
            if LEAD_SILENCE in self.classes:
                holds[self.classes.index(LEAD_SILENCE)] = -self.silence_hold
        return holds

    @property
    def lead_class(self) -> int:
        """Class index of a leading silence: ``sil_lead`` when the model has it, else ``sil``'s."""
        if LEAD_SILENCE in self.classes:
            return self.classes.index(LEAD_SILENCE)
        return self.class_of(SILENCE)

    @property
    def clamp(self) -> float:
        """The animeme's normalised time is clamped to [-clamp, clamp] (inf: never)."""
        if self.hold_ends is False:
            return math.inf
        return 0.5 if self.hold_ends is True else float(self.hold_ends)

    def span_duration(self, duration: np.ndarray | float) -> np.ndarray | float:
        """The duration an instance's spans are multiples of (seconds):
        ``cap * (min(max(d, d_min), cap) / cap) ** duration_exponent``."""
        if isinstance(duration, float):  # one instance (a push): plain floats, 20 times faster than NumPy's
            capped = min(max(duration, self.min_duration), self.duration_cap)
        else:
            capped = np.minimum(np.maximum(duration, self.min_duration), self.duration_cap)
        if self.duration_exponent == 1.0:
            return capped
        return self.duration_cap * (capped / self.duration_cap) ** self.duration_exponent

    def max_span(self) -> float:
        """Largest sigma (before or after) over classes and channels."""
        before, after = self.span_arrays()
        return float(max(before.max(), after.max()))

    def reach(self) -> float:
        """Seconds from its centre that an instance can influence frames, at most:
        ``truncation * max_sigma * duration_cap + max |offset| + plateau / 2``."""
        shift = 0.0 if self.offset is None else float(np.abs(self.offset).max())
        return self.truncation * self.max_span() * self.duration_cap + shift + 0.5 * self.plateau

    def anticipation(self) -> float:
        """Seconds before an instance's *start* that it can first influence a
        frame, at most over every class, channel and duration (lead included).

        The streaming evaluator's watermark, and the lookahead a model needs
        for its streaming output to equal its offline one. For each class and
        channel, the earliest influence is ``start + d/2 - lead + offset -
        truncation * sigma_before * dspan(d)``; this is the largest
        ``lead - offset + max_d (truncation * sigma_before * dspan(d) - d/2)``.
        """
        before, _ = self.span_arrays()
        reach = self.truncation * before  # (K, C), in span durations
        cap, beta = self.duration_cap, self.duration_exponent
        # f(d) = r * dspan(d) - d / 2 is concave on (0, cap] (beta <= 1) and falls beyond:
        # its largest value is at the stationary point if inside, else at cap or 0.
        at_cap = reach * cap - cap / 2
        if beta >= 1.0:
            best = np.maximum(at_cap, 0.0)
        elif beta <= 0.0:
            best = reach * cap  # d -> 0
        else:
            d_star = (2.0 * beta * reach * cap ** (1.0 - beta)) ** (1.0 / (1.0 - beta))
            d_star = np.minimum(d_star, cap)
            inside = reach * cap ** (1.0 - beta) * d_star**beta - d_star / 2
            best = np.maximum(np.maximum(inside, at_cap), 0.0)
        if self.min_duration > 0.0:  # shorter phonemes keep the spans of d_min: worst as d -> 0
            best = np.maximum(best, reach * float(self.span_duration(self.min_duration)))
        reach = float(self.lead + np.max(best - self.offset_array()))
        return reach if self.anticipation_limit is None else min(reach, float(self.anticipation_limit))

    def kernel_args(self) -> KernelArgs:
        """The model's arrays and scalars as the evaluation kernels take them
        (made once per model, then cached)."""
        cached = self.__dict__.get("_kernel_args")
        if cached is not None:
            return cached
        before, after = self.span_arrays()
        offset = self.offset_array()
        # Spans and offsets per class (not per channel), symmetric or not: one exp per instance.
        shared = bool(
            np.all(before == before[:, :1]) and np.all(after == after[:, :1]) and np.all(offset == offset[:, :1])
        )
        power = self.power_array()
        if self.taper:
            cut = np.exp(-(self.truncation**power) / power)
            scale = 1.0 / (1.0 - cut)
        else:
            cut, scale = np.zeros(self.n_classes), np.ones(self.n_classes)
        args = KernelArgs(
            coef=np.array(self.animeme_coefficients(), dtype=np.float64, order="C"),  # a writable copy
            span_before=before,
            span_after=after,
            weight=self.weight_array(),
            offset=offset,
            power=power,
            cut=np.ascontiguousarray(cut, np.float64),
            scale=np.ascontiguousarray(scale, np.float64),
            truncation=float(self.truncation),
            epsilon=float(self.epsilon),
            reach=float(self.reach()),
            normalised=self.output_form == "normalised",
            shared_span=shared,
            clamp=float(self.clamp),
            lead=float(self.lead),
            window=np.array([
                math.inf if self.anticipation_limit is None else float(self.anticipation_limit),
                math.inf if self.carryover_limit is None else float(self.carryover_limit),
            ]),
            min_duration=float(self.min_duration),
            duration_cap=float(self.duration_cap),
            plateau=float(self.plateau),
            hold=self.hold_array(),
            rest=np.array(self.rest_pose, dtype=np.float64),
        )
        object.__setattr__(self, "_kernel_args", args)  # frozen dataclass
        return args

    def phoneme_class_table(self) -> np.ndarray:
        """int32 [shape=(len(PHONEMES),)]: class index for every canonical phoneme."""
        return self._class_table.copy()

    def class_of(self, phoneme: str) -> int:
        """Class index for a (canonical or alias) phoneme, through the fallbacks."""
        try:
            return int(self._class_table[_PHONEME_INDEX[canonical(phoneme)]])
        except PhonemeError as error:
            raise ModelError(str(error)) from None

    def mean_duration(self, phoneme: str) -> float:
        """Mean duration of *phoneme* in seconds (the model's, else its class's, else a default)."""
        phoneme = canonical(phoneme)
        if phoneme in self.mean_durations:
            return float(self.mean_durations[phoneme])
        cls = self.classes[self.class_of(phoneme)]
        return float(self.mean_durations.get(cls, DEFAULT_MEAN_DURATION))

    # -- (de)serialisation -----------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "channels": list(self.channels),
            "classes": list(self.classes),
            "order": self.order,
            "coefficients": self.coefficients.tolist(),
            "sigma": self.sigma.tolist(),
            "sigma_after": None if self.sigma_after is None else self.sigma_after.tolist(),
            # Absent rather than null when unused: files without weights stay
            # readable by dam_live versions that predate the field.
            **({} if self.weight is None else {"weight": self.weight.tolist()}),
            **({} if self.offset is None else {"offset": self.offset.tolist()}),
            **({"hold_ends": self.hold_ends} if self.hold_ends is not False else {}),
            **({} if self.dominance == "gaussian" else {"dominance": self.dominance}),
            **({} if self.power is None else {"power": _plain(self.power)}),
            **({"taper": True} if self.taper else {}),
            **({} if self.duration_exponent == 1.0 else {"duration_exponent": self.duration_exponent}),
            **({} if self.anticipation_limit is None else {"anticipation_limit": self.anticipation_limit}),
            **({} if self.carryover_limit is None else {"carryover_limit": self.carryover_limit}),
            **({} if self.min_duration == 0.0 else {"min_duration": self.min_duration}),
            **({} if self.plateau == 0.0 else {"plateau": self.plateau}),
            **({} if self.silence_hold == 0.0 else {"silence_hold": self.silence_hold}),
            **({} if self.max_speed is None else {"max_speed": self.max_speed}),
            **(
                {}
                if self.context_groups is None
                else {
                    "context_groups": [list(g) for g in self.context_groups],
                    "context_coefficients": self._sparse_context(),
                }
            ),
            "output_form": self.output_form,
            "truncation": self.truncation,
            "duration_cap": self.duration_cap,
            "epsilon": self.epsilon,
            "lead": self.lead,
            "rest_pose": self.rest_pose.tolist(),
            "fallbacks": dict(self.fallbacks),
            "mean_durations": dict(self.mean_durations),
            "metadata": dict(self.metadata),
        }

    def _sparse_context(self) -> dict[str, dict[str, list]]:
        """The file form of ``context_coefficients``: group -> class -> animeme, only
        where the animeme is not the class's own (most pairs are, in a small corpus)."""
        sparse: dict[str, dict[str, list]] = {}
        for g in range(self.n_context_groups):
            for k, name in enumerate(self.classes):
                animeme = self.context_coefficients[g, k]
                if not np.array_equal(animeme, self.coefficients[k]):
                    sparse.setdefault(str(g), {})[name] = animeme.tolist()
        return sparse

    def to_json(self) -> str:
        # json writes floats with repr(), so loading gives back the same bits.
        return json.dumps(self.to_dict(), indent=1) + "\n"

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json(), encoding="utf-8")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DamModel":
        if not isinstance(data, Mapping):
            raise ModelError(f"model: expected a JSON object, got {type(data).__name__}")
        if data.get("format") != FORMAT_NAME:
            raise ModelError(f"format: expected {FORMAT_NAME!r}, got {data.get('format')!r}")
        version = data.get("version")
        if version != FORMAT_VERSION:
            raise ModelError(
                f"version: this dam_live reads model format {FORMAT_VERSION}, the file is {version!r}"
            )
        known = {f for f in cls.__dataclass_fields__} | {"format", "version"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ModelError(f"{unknown[0]}: unknown field (known: {', '.join(sorted(known))})")
        required = ("channels", "classes", "order", "coefficients", "sigma", "rest_pose")
        for name in required:
            if name not in data:
                raise ModelError(f"{name}: missing (required fields: {', '.join(required)})")
        kwargs = {k: v for k, v in data.items() if k not in ("format", "version")}
        return cls(**kwargs)

    def replace(self, **changes: Any) -> "DamModel":
        """A copy with some fields changed (validated again)."""
        fields = {name: getattr(self, name) for name in self.__dataclass_fields__}
        fields.update(changes)
        return DamModel(**fields)


_PHONEME_INDEX = {p: i for i, p in enumerate(PHONEMES)}


def _array(name: str, value: Any, shape: tuple[int, ...] | None = None, *, positive: bool = False) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ModelError(f"{name}: expected numbers, got {str(value)[:60]}") from None
    if shape is not None and array.shape != shape:
        raise ModelError(f"{name}: expected shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ModelError(f"{name}: contains NaN or infinite values")
    if positive and not np.all(array > 0):
        raise ModelError(f"{name}: all values must be > 0 (smallest is {array.min()!r})")
    array.setflags(write=False)
    return array


def _number(name: str, value: Any, *, minimum: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ModelError(f"{name}: expected a number, got {value!r}")
    if not math.isfinite(value) or value <= minimum:
        raise ModelError(f"{name}: must be finite and > {minimum}, got {value!r}")
    return float(value)


def _plain(value: Any) -> Any:
    """A float or array as JSON-ready numbers."""
    return value.tolist() if isinstance(value, np.ndarray) else float(value)


def _validate(model: DamModel) -> None:
    put = lambda name, value: object.__setattr__(model, name, value)  # noqa: E731 (frozen dataclass)

    channels = model.channels
    if isinstance(channels, str) or not isinstance(channels, Sequence) or not channels:
        raise ModelError("channels: expected a non-empty list of names")
    if not all(isinstance(c, str) and c for c in channels):
        raise ModelError("channels: every name must be a non-empty string")
    if len(set(channels)) != len(channels):
        raise ModelError("channels: names must be unique")
    put("channels", tuple(channels))
    C = len(channels)

    classes = model.classes
    if isinstance(classes, str) or not isinstance(classes, Sequence) or not classes:
        raise ModelError("classes: expected a non-empty list of phonemes")
    try:
        canon = tuple(k if k == LEAD_SILENCE else canonical(k) for k in classes)
    except PhonemeError as error:
        raise ModelError(f"classes: {error}") from None
    if len(set(canon)) != len(canon):
        raise ModelError("classes: phoneme classes must be unique")
    if LEAD_SILENCE in canon and SILENCE not in canon:
        raise ModelError(f"classes: {LEAD_SILENCE!r} (the leading silence) needs the {SILENCE!r} class too")
    put("classes", canon)
    K = len(canon)

    order = model.order
    if isinstance(order, bool) or not isinstance(order, int) or not 0 <= order <= 12:
        raise ModelError(f"order: expected an integer 0-12, got {order!r}")

    coefficients = _array("coefficients", model.coefficients, (K, order + 1, C))
    if np.abs(coefficients).max() > MAX_COEFFICIENT:
        raise ModelError(
            f"coefficients: |a| must be <= {MAX_COEFFICIENT:g} (blend weights are about 0-1), "
            f"got {np.abs(coefficients).max()!r}"
        )
    put("coefficients", coefficients)
    sigma = _array("sigma", model.sigma, positive=True)
    if sigma.shape not in ((K,), (K, C)):
        raise ModelError(f"sigma: expected shape ({K},) or ({K}, {C}), got {sigma.shape}")
    put("sigma", sigma)
    if model.sigma_after is not None:
        put("sigma_after", _array("sigma_after", model.sigma_after, sigma.shape, positive=True))
    if model.dominance not in DOMINANCE_SHAPES:
        raise ModelError(f"dominance: expected one of {DOMINANCE_SHAPES}, got {model.dominance!r}")
    hold = model.hold_ends
    if not isinstance(hold, bool):
        if not isinstance(hold, (int, float)) or not (math.isfinite(hold) and hold > 0):
            raise ModelError(f"hold_ends: expected true, false or a number h > 0 (clamp u to [-h, h]), got {hold!r}")
        put("hold_ends", float(hold))
    if model.power is not None:
        power = _array("power", model.power)
        if power.shape not in ((), (K,)):
            raise ModelError(f"power: expected a number or shape ({K},), got {power.shape}")
        low, high = POWER_BOUNDS
        if not np.all((power >= low) & (power <= high)):
            raise ModelError(f"power: dominance exponents must be in [{low:g}, {high:g}], got {power.tolist()}")
        if model.dominance != "gaussian":
            raise ModelError("power: give either power or dominance, not both (dominance 'exponential' is power 1)")
        put("power", float(power) if power.ndim == 0 else power)
    if not isinstance(model.taper, bool):
        raise ModelError(f"taper: expected true or false, got {model.taper!r}")
    beta = model.duration_exponent
    if isinstance(beta, bool) or not isinstance(beta, (int, float)) or not 0.0 <= beta <= 1.0:
        raise ModelError(f"duration_exponent: expected a number in [0, 1], got {beta!r}")
    put("duration_exponent", float(beta))
    for name in ("anticipation_limit", "carryover_limit"):
        limit = getattr(model, name)
        if limit is not None:
            if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not (math.isfinite(limit) and 0 < limit <= 60):
                raise ModelError(f"{name}: expected seconds in (0, 60] (or absent), got {limit!r}")
            put(name, float(limit))
    floor = model.min_duration
    if isinstance(floor, bool) or not isinstance(floor, (int, float)) or not (math.isfinite(floor) and floor >= 0):
        raise ModelError(f"min_duration: expected seconds >= 0, got {floor!r}")
    put("min_duration", float(floor))
    plateau = model.plateau
    if isinstance(plateau, bool) or not isinstance(plateau, (int, float)) or not (math.isfinite(plateau) and 0 <= plateau <= 10):
        raise ModelError(f"plateau: expected seconds in [0, 10], got {plateau!r}")
    put("plateau", float(plateau))
    hold = model.silence_hold
    if isinstance(hold, bool) or not isinstance(hold, (int, float)) or not (math.isfinite(hold) and 0 <= hold <= 10):
        raise ModelError(f"silence_hold: expected seconds in [0, 10], got {hold!r}")
    if hold > 0 and SILENCE not in model.classes:
        raise ModelError(f"silence_hold: the model has no {SILENCE!r} class to apply it to")
    put("silence_hold", float(hold))
    speed = model.max_speed
    if speed is not None:
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not (math.isfinite(speed) and 0 < speed <= 1e6):
            raise ModelError(f"max_speed: expected units per second in (0, 1e6] (or absent), got {speed!r}")
        put("max_speed", float(speed))
    if model.weight is not None:
        weight = _array("weight", model.weight, positive=True)
        if weight.shape not in ((K,), (K, C)):
            raise ModelError(f"weight: expected shape ({K},) or ({K}, {C}), got {weight.shape}")
        put("weight", weight)
    if model.offset is not None:
        offset = _array("offset", model.offset)
        if offset.shape not in ((K,), (K, C)):
            raise ModelError(f"offset: expected shape ({K},) or ({K}, {C}), got {offset.shape}")
        if np.abs(offset).max() > MAX_OFFSET:
            raise ModelError(f"offset: |offset| must be <= {MAX_OFFSET} s, got {np.abs(offset).max()!r}")
        put("offset", offset)

    if model.output_form not in OUTPUT_FORMS:
        raise ModelError(f"output_form: expected one of {OUTPUT_FORMS}, got {model.output_form!r}")
    put("truncation", _number("truncation", model.truncation))
    put("duration_cap", _number("duration_cap", model.duration_cap))
    if model.min_duration > model.duration_cap:
        raise ModelError(f"min_duration: {model.min_duration!r} s is longer than the duration cap ({model.duration_cap!r} s)")
    put("epsilon", _number("epsilon", model.epsilon))
    if isinstance(model.lead, bool) or not isinstance(model.lead, (int, float)) or not math.isfinite(model.lead):
        raise ModelError(f"lead: expected a finite number of seconds, got {model.lead!r}")
    if abs(model.lead) > 0.5:
        raise ModelError(f"lead: {model.lead!r} s is implausible; expected |lead| <= 0.5 s")
    put("lead", float(model.lead))
    rest = np.zeros(C) if model.rest_pose is None else model.rest_pose
    rest_pose = _array("rest_pose", rest, (C,))
    if np.abs(rest_pose).max() > MAX_COEFFICIENT:
        raise ModelError(f"rest_pose: |value| must be <= {MAX_COEFFICIENT:g}, got {np.abs(rest_pose).max()!r}")
    put("rest_pose", rest_pose)

    if not isinstance(model.fallbacks, Mapping):
        raise ModelError("fallbacks: expected an object mapping phonemes to classes")
    fallbacks: dict[str, str] = {}
    for phoneme, target in model.fallbacks.items():
        try:
            key, value = canonical(phoneme), canonical(target)
        except PhonemeError as error:
            raise ModelError(f"fallbacks: {error}") from None
        if value not in canon:
            raise ModelError(f"fallbacks: {phoneme!r} falls back to {target!r}, which is not a class")
        fallbacks[key] = value
    table = np.empty(len(PHONEMES), dtype=np.int32)
    for i, phoneme in enumerate(PHONEMES):
        if phoneme in canon:
            table[i] = canon.index(phoneme)
        elif phoneme in fallbacks:
            table[i] = canon.index(fallbacks[phoneme])
        else:
            raise ModelError(
                f"fallbacks: phoneme {phoneme!r} has no class and no fallback "
                f"(default_fallbacks(classes) builds a complete set)"
            )
    table.setflags(write=False)
    put("fallbacks", fallbacks)
    object.__setattr__(model, "_class_table", table)

    _validate_context(model, put, canon, order, C)

    if not isinstance(model.mean_durations, Mapping):
        raise ModelError("mean_durations: expected an object mapping phonemes to seconds")
    durations = {}
    for phoneme, seconds in model.mean_durations.items():
        try:
            key = canonical(phoneme)
        except PhonemeError as error:
            raise ModelError(f"mean_durations: {error}") from None
        durations[key] = _number(f"mean_durations.{phoneme}", seconds)
    put("mean_durations", durations)
    if not isinstance(model.metadata, Mapping):
        raise ModelError("metadata: expected an object")
    put("metadata", dict(model.metadata))


def _validate_context(model: DamModel, put: Any, classes: tuple[str, ...], order: int, C: int) -> None:
    """context_groups and context_coefficients: both or neither; a partition of the classes."""
    K = len(classes)
    groups, coefficients = model.context_groups, model.context_coefficients
    if (groups is None) != (coefficients is None):
        given = "context_groups" if coefficients is None else "context_coefficients"
        raise ModelError(f"{given}: context_groups and context_coefficients go together (one is missing)")
    if groups is None:
        object.__setattr__(model, "_context_table", np.zeros(K, np.int32))
        return
    if isinstance(groups, str) or not isinstance(groups, Sequence) or not groups:
        raise ModelError("context_groups: expected a non-empty list of lists of classes")
    table = np.full(K, -1, np.int32)
    clean: list[tuple[str, ...]] = []
    for g, group in enumerate(groups):
        if isinstance(group, str) or not isinstance(group, Sequence) or not group:
            raise ModelError(f"context_groups[{g}]: expected a non-empty list of classes")
        names = []
        for name in group:
            try:
                k = name if name == LEAD_SILENCE else canonical(name)
            except (PhonemeError, TypeError, AttributeError):
                raise ModelError(f"context_groups[{g}]: {name!r} is not a phoneme") from None
            if k not in classes:
                raise ModelError(f"context_groups[{g}]: {name!r} is not a class of the model")
            i = classes.index(k)
            if table[i] >= 0:
                raise ModelError(f"context_groups: class {k!r} is in two groups ({table[i]} and {g})")
            table[i] = g
            names.append(k)
        clean.append(tuple(names))
    missing = [classes[i] for i in np.flatnonzero(table < 0)]
    if missing:
        raise ModelError(f"context_groups: every class needs a group; {', '.join(missing)} has none")
    G = len(clean)
    if isinstance(coefficients, Mapping):  # the file form: only the pairs that are not the class's own
        dense = np.tile(np.asarray(model.coefficients, np.float64)[None], (G, 1, 1, 1))
        for group, animemes in coefficients.items():
            if not (isinstance(group, str) and group.isdigit() and int(group) < G) or not isinstance(animemes, Mapping):
                raise ModelError(f"context_coefficients: {group!r} is not a group index below {G} with classes")
            for name, animeme in animemes.items():
                if name not in classes:
                    raise ModelError(f"context_coefficients[{group}]: {name!r} is not a class of the model")
                dense[int(group), classes.index(name)] = _array(
                    f"context_coefficients[{group}][{name}]", animeme, (order + 1, C)
                )
        coefficients = dense
    context = _array("context_coefficients", coefficients, (G, K, order + 1, C))
    if np.abs(context).max() > MAX_COEFFICIENT:
        raise ModelError(
            f"context_coefficients: |a| must be <= {MAX_COEFFICIENT:g}, got {np.abs(context).max()!r}"
        )
    table.setflags(write=False)
    put("context_groups", tuple(clean))
    put("context_coefficients", context)
    object.__setattr__(model, "_context_table", table)


def default_fallbacks(classes: Sequence[str]) -> dict[str, str]:
    """Fallback classes for every canonical phoneme not in *classes*.

    A missing phoneme takes a class with the same Oculus viseme (ZH -> SH or
    JH, NG -> N, ...), a missing vowel the nearest listed vowel by viseme or
    else AH, and anything else silence.
    """
    present = [canonical(k) for k in classes if k != LEAD_SILENCE]
    result: dict[str, str] = {}
    for phoneme in PHONEMES:
        if phoneme in present:
            continue
        viseme = phoneme_to_oculus(phoneme)
        same = [k for k in present if phoneme_to_oculus(k) == viseme]
        if same:
            result[phoneme] = same[0]
        elif phoneme in VOWELS and "AH" in present:
            result[phoneme] = "AH"
        elif SILENCE in present:
            result[phoneme] = SILENCE
        else:
            result[phoneme] = present[0]
    return result


def load_model(path: str | Path) -> DamModel:
    """Load and validate a model file.

    Raises
    ------
    ModelError
        Naming the file, the field and the problem.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ModelError(f"{path}: cannot read model file ({error.strerror})") from None
    except UnicodeDecodeError:
        raise ModelError(f"{path}: not a model file (not UTF-8 text; a model is JSON)") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise ModelError(f"{path}: not valid JSON (line {error.lineno}: {error.msg})") from None
    except RecursionError:
        raise ModelError(f"{path}: not a model file (JSON nested too deeply)") from None
    try:
        return DamModel.from_dict(data)
    except ModelError as error:
        raise ModelError(f"{path}: {error}") from None
    except TypeError as error:
        raise ModelError(f"{path}: {error}") from None


def default_model_path() -> Path:
    """Path of the model embedded in the package."""
    return Path(str(resources.files("dam_live.models").joinpath(_DEFAULT_MODEL_FILE)))


def audio_model_path() -> Path:
    """Path of the embedded model for audio input (``listen``, ``synth --audio``):
    trained on the phones the recogniser finds, not on aligned ones (MODEL_CARD.md)."""
    return Path(str(resources.files("dam_live.models").joinpath(_AUDIO_MODEL_FILE)))


_AUDIO_CACHE: list[DamModel] = []


def load_audio_model() -> DamModel:
    """The embedded audio-input model (loaded once per process)."""
    if not _AUDIO_CACHE:
        _AUDIO_CACHE.append(load_model(audio_model_path()))
    return _AUDIO_CACHE[0]


_DEFAULT_CACHE: list[DamModel] = []


def load_default_model() -> DamModel:
    """The embedded default model (loaded once per process)."""
    if not _DEFAULT_CACHE:
        _DEFAULT_CACHE.append(load_model(default_model_path()))
    return _DEFAULT_CACHE[0]
