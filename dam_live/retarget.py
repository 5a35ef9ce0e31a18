"""Retargeting model channels to a rig's blend shapes or parameters.

A model produces weights over its own channels (ARKit names, any subset, any
order). A rig wants other names: the 52 ARKit shapes, VRM lip shapes, Oculus
visemes, VRChat parameters, or a user's own set. Retargeting is a fixed
linear map followed by clamping::

    target = clip(M @ source, lo, hi)        M: (n_targets, n_sources)

built once per (source channels, target preset) by :class:`Retargeter`, so a
frame costs one small matrix-vector product. Source channels the preset
does not use, and preset inputs the model does not have, contribute zero.

Built-in presets (:data:`PRESETS`)
----------------------------------
``arkit``
    The 52 ARKit shapes, PascalCase, in Live Link Face order
    (:data:`ARKIT_NAMES`); identity.
``arkit_camel``
    The same in camelCase (Apple ARKit, three.js, many Perfect Sync rigs).
``vrm0`` / ``vrm1``
    VRM 0.x ``A I U E O`` / VRM 1.0 ``aa ih ou ee oh``. **Heuristic**.
``oculus``
    The 15 Oculus / Meta visemes ``sil PP FF TH DD kk CH SS nn RR aa E ih oh
    ou``. **Heuristic**; a ``target_prefix`` of ``"viseme_"`` gives Ready
    Player Me style names.
``vrchat``
    Mouth parameters named after VRCFaceTracking v2 Unified Expressions
    (``JawOpen``, ``MouthClosed``, ``LipFunnel``, ``LipPucker``, ...), to be
    sent with the ``FT/v2/`` prefix. Each is one ARKit shape or the mean of a
    left/right pair: a renaming, not a heuristic.

The vowel and viseme heuristic
------------------------------
ARKit shapes describe muscles, VRM shapes and visemes describe sounds, so
there is no exact conversion; the ``vrm0``, ``vrm1`` and ``oculus`` rows are
a hand-made, documented guess:

- ``aa`` (A): jaw open, minus lips closed, funnelled or puckered (an open
  jaw with sealed or rounded lips is not an "ah").
- ``ih`` (I): lips stretched and smiling, i.e. spread.
- ``ou`` (U): lips puckered, a little funnel.
- ``ee`` (E): half-open jaw with spread lips and lowered lower lip, minus
  rounding.
- ``oh`` (O): lips funnelled with the jaw partly open.
- ``PP``: lips closed and pressed (MouthClose, MouthPress, a little roll).
- ``FF``: lower lip rolled in under the upper teeth.
- ``TH``: tongue out. ``DD``, ``kk``, ``nn``: small jaw openings with
  slight lip changes. ``CH``: funnel with shrugged lips. ``SS``: spread
  lips, jaw nearly closed. ``RR``: pucker plus funnel.
- ``sil``: an all-zero row: the rest pose is the rig's neutral face.

Rows overlap (an open jaw feeds ``aa``, ``ee`` and ``oh``): the map is a
blend, not a classifier. A rig that needs better should use a mapping file.

Mapping files
-------------
JSON, loaded by :func:`load_mapping`::

    {"targets": {"MouthOpen": {"JawOpen": 1.0},
                 "MouthSmile": {"MouthSmileLeft": 0.5, "MouthSmileRight": 0.5}},
     "clamp": [0.0, 1.0]}

Targets keep the file's order. Source names may be any ARKit spelling or a
name in the model's channels; ``clamp`` is optional (default ``[0, 1]``);
``name`` and ``description`` keys are allowed and ignored. Errors raise
:class:`~dam_live.errors.ConfigError` naming the file and the field.

Channel name spellings
----------------------
The one normaliser of channel names in dam_live (file readers, the
preview and the retargeting all use it): :func:`arkit_name` maps
PascalCase (``JawOpen``), camelCase (``jawOpen``), snake case
(``jaw_open``), side suffixes (``mouthSmile_L``, ``MouthSmile.R``) and
namespaced names (``blendShape1.jawOpen``) to the PascalCase ARKit name
(None for a name that is not an ARKit shape);
:func:`normalise_channel_name` does the same for ARKit shapes and the
head and eye rotations of Live Link Face (:data:`HEAD_AND_EYE_NAMES`), and
returns any other name stripped but otherwise unchanged.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .errors import ConfigError

__all__ = [
    "ARKIT_NAMES",
    "ARKIT_CAMEL_NAMES",
    "VRM0_NAMES",
    "VRM1_NAMES",
    "OCULUS_NAMES",
    "VRCHAT_NAMES",
    "DEFAULT_CLAMP",
    "RetargetPreset",
    "PRESETS",
    "HEAD_AND_EYE_NAMES",
    "arkit_name",
    "normalise_channel_name",
    "get_preset",
    "load_mapping",
    "resolve_target",
    "Retargeter",
]

#: Rows per matrix product in :meth:`Retargeter.apply_block` (see there).
_BLAS_ROWS = 256

logger = logging.getLogger(__name__)

#: The 52 ARKit blend shapes in Live Link Face's order (index 0-51).
ARKIT_NAMES: tuple[str, ...] = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft",
    "EyeSquintLeft", "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight",
    "EyeLookOutRight", "EyeLookUpRight", "EyeSquintRight", "EyeWideRight", "JawForward",
    "JawLeft", "JawRight", "JawOpen", "MouthClose", "MouthFunnel", "MouthPucker", "MouthLeft",
    "MouthRight", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft", "MouthFrownRight",
    "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft",
    "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft",
    "MouthUpperUpRight", "BrowDownLeft", "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft",
    "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft", "CheekSquintRight", "NoseSneerLeft",
    "NoseSneerRight", "TongueOut",
)  # fmt: skip
#: The same, camelCase (``jawOpen``).
ARKIT_CAMEL_NAMES: tuple[str, ...] = tuple(n[0].lower() + n[1:] for n in ARKIT_NAMES)
VRM0_NAMES: tuple[str, ...] = ("A", "I", "U", "E", "O")
VRM1_NAMES: tuple[str, ...] = ("aa", "ih", "ou", "ee", "oh")
#: The 15 Oculus / Meta visemes in index order (VRChat's built-in Viseme 0-14).
OCULUS_NAMES: tuple[str, ...] = (
    "sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "ih", "oh", "ou",
)  # fmt: skip
#: The nine head and eye rotations that follow the blend shapes in a Live
#: Link Face packet (and CSV export). Not blend shapes: read only on request.
HEAD_AND_EYE_NAMES: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)  # fmt: skip
DEFAULT_CLAMP: tuple[float, float] = (0.0, 1.0)

_ARKIT_BY_KEY = {name.lower(): name for name in ARKIT_NAMES}
# Lower case, separators removed -> canonical spelling (head and eye names).
_ROTATION_KEYS = {name.lower(): name for name in HEAD_AND_EYE_NAMES}
_SEPARATORS = re.compile(r"[^0-9a-z]")
_MAPPING_KEYS = {"targets", "clamp", "name", "description"}


def arkit_name(name: str) -> str | None:
    """The PascalCase ARKit name for a spelling of it, or None if it is not one.

    ``"jawOpen"``, ``"JawOpen"``, ``"mouthSmile_L"``, ``"MouthSmile.R"``,
    ``"mouth_smile_left"`` and ``"blendShape1.jawOpen"`` are all recognised.
    """
    if not isinstance(name, str):
        return None
    text = name.strip()
    head, dot, tail = text.rpartition(".")
    if dot and len(tail) > 1:
        text = tail  # namespaced ("blendShape1.jawOpen"), not a ".L" side suffix
    key = text.lower().replace("-", "_").replace(" ", "_").replace(".", "_")
    if key.endswith("_l"):
        key = key[:-2] + "left"
    elif key.endswith("_r"):
        key = key[:-2] + "right"
    return _ARKIT_BY_KEY.get(key.replace("_", ""))


@lru_cache(maxsize=1024)
def normalise_channel_name(name: str) -> str:
    """The ARKit PascalCase spelling of a blend-shape (or head/eye) name.

    Handles PascalCase (``"JawOpen"``), camelCase (``"jawOpen"``), snake
    and other separators (``"jaw_open"``) and side suffixes
    (``"mouthSmile_L"`` -> ``"MouthSmileLeft"``, ``"eyeBlink_R"`` ->
    ``"EyeBlinkRight"``). A name that is not an ARKit shape or a head/eye
    rotation is returned stripped but otherwise unchanged.
    """
    arkit = arkit_name(name)
    if arkit is not None:
        return arkit
    stripped = str(name).strip()
    return _ROTATION_KEYS.get(_SEPARATORS.sub("", stripped.lower()), stripped)


@dataclass(frozen=True, eq=False)
class RetargetPreset:
    """A target name set and how each target is made of source channels.

    Attributes
    ----------
    name : str
        Preset name, or the mapping file's path.
    targets : tuple of str
        Target names, in output order.
    weights : mapping
        ``{target: {source: weight}}``; sources are PascalCase ARKit names or
        raw model channel names. Targets without an entry stay at zero.
    clamp : (float, float)
        Output range.
    heuristic : bool
        True for hand-made vowel/viseme guesses (``vrm0``, ``vrm1``,
        ``oculus``).
    description : str
    """

    name: str
    targets: tuple[str, ...]
    weights: Mapping[str, Mapping[str, float]]
    clamp: tuple[float, float] = DEFAULT_CLAMP
    heuristic: bool = False
    description: str = ""


def _identity(names: Sequence[str]) -> dict[str, dict[str, float]]:
    return {target: {source: 1.0} for target, source in zip(names, ARKIT_NAMES)}


def _pair(left: str, right: str, weight: float) -> dict[str, float]:
    return {left: weight, right: weight}


# Vowel rows shared by vrm0, vrm1 and oculus (see the module docstring).
_AA = {"JawOpen": 1.0, "MouthClose": -1.0, "MouthFunnel": -0.5, "MouthPucker": -0.5}
_IH = {
    **_pair("MouthStretchLeft", "MouthStretchRight", 0.5),
    **_pair("MouthSmileLeft", "MouthSmileRight", 0.3),
}
_OU = {"MouthPucker": 1.0, "MouthFunnel": 0.2}
_EE = {
    "JawOpen": 0.4,
    **_pair("MouthStretchLeft", "MouthStretchRight", 0.3),
    **_pair("MouthLowerDownLeft", "MouthLowerDownRight", 0.2),
    "MouthClose": -0.4,
    "MouthFunnel": -0.3,
    "MouthPucker": -0.3,
}
_OH = {"MouthFunnel": 0.8, "JawOpen": 0.3, "MouthPucker": 0.2, "MouthClose": -0.3}
_VOWELS = (_AA, _IH, _OU, _EE, _OH)  # VRM order: A I U E O

_OCULUS_WEIGHTS: dict[str, dict[str, float]] = {
    "sil": {},
    "PP": {
        "MouthClose": 1.0,
        **_pair("MouthPressLeft", "MouthPressRight", 0.5),
        "MouthRollLower": 0.3,
        "MouthRollUpper": 0.3,
    },
    "FF": {
        "MouthRollLower": 0.8,
        **_pair("MouthUpperUpLeft", "MouthUpperUpRight", 0.2),
        "MouthShrugUpper": 0.2,
    },
    "TH": {"TongueOut": 1.0, "JawOpen": 0.2},
    "DD": {
        "JawOpen": 0.3,
        "MouthShrugUpper": 0.3,
        **_pair("MouthLowerDownLeft", "MouthLowerDownRight", 0.2),
    },
    "kk": {"JawOpen": 0.4, **_pair("MouthStretchLeft", "MouthStretchRight", 0.2)},
    "CH": {"MouthFunnel": 0.6, "MouthShrugUpper": 0.3, "MouthShrugLower": 0.3},
    "SS": {
        **_pair("MouthStretchLeft", "MouthStretchRight", 0.4),
        **_pair("MouthSmileLeft", "MouthSmileRight", 0.2),
        "JawOpen": -0.3,
    },
    "nn": {"JawOpen": 0.25, "MouthShrugLower": 0.3},
    "RR": {"MouthPucker": 0.4, "MouthFunnel": 0.4, "JawOpen": 0.1},
    "aa": _AA,
    "E": _EE,
    "ih": _IH,
    "oh": _OH,
    "ou": _OU,
}

# VRCFaceTracking v2 (Unified Expressions) parameter -> ARKit source(s).
_VRCHAT_WEIGHTS: dict[str, dict[str, float]] = {
    "JawOpen": {"JawOpen": 1.0},
    "JawForward": {"JawForward": 1.0},
    "JawLeft": {"JawLeft": 1.0},
    "JawRight": {"JawRight": 1.0},
    "MouthClosed": {"MouthClose": 1.0},
    "LipFunnel": {"MouthFunnel": 1.0},
    "LipPucker": {"MouthPucker": 1.0},
    "LipSuckUpper": {"MouthRollUpper": 1.0},
    "LipSuckLower": {"MouthRollLower": 1.0},
    "MouthRaiserUpper": {"MouthShrugUpper": 1.0},
    "MouthRaiserLower": {"MouthShrugLower": 1.0},
    "MouthUpperUpLeft": {"MouthUpperUpLeft": 1.0},
    "MouthUpperUpRight": {"MouthUpperUpRight": 1.0},
    "MouthLowerDownLeft": {"MouthLowerDownLeft": 1.0},
    "MouthLowerDownRight": {"MouthLowerDownRight": 1.0},
    "MouthSmileLeft": {"MouthSmileLeft": 1.0},
    "MouthSmileRight": {"MouthSmileRight": 1.0},
    "MouthFrownLeft": {"MouthFrownLeft": 1.0},
    "MouthFrownRight": {"MouthFrownRight": 1.0},
    "MouthStretchLeft": {"MouthStretchLeft": 1.0},
    "MouthStretchRight": {"MouthStretchRight": 1.0},
    "MouthDimpleLeft": {"MouthDimpleLeft": 1.0},
    "MouthDimpleRight": {"MouthDimpleRight": 1.0},
    "MouthPressLeft": {"MouthPressLeft": 1.0},
    "MouthPressRight": {"MouthPressRight": 1.0},
    "CheekPuffLeft": {"CheekPuff": 1.0},
    "CheekPuffRight": {"CheekPuff": 1.0},
    "TongueOut": {"TongueOut": 1.0},
    # Simplified combined shapes: mean of the two sides.
    "MouthUpperUp": _pair("MouthUpperUpLeft", "MouthUpperUpRight", 0.5),
    "MouthLowerDown": _pair("MouthLowerDownLeft", "MouthLowerDownRight", 0.5),
    "MouthStretch": _pair("MouthStretchLeft", "MouthStretchRight", 0.5),
}
VRCHAT_NAMES: tuple[str, ...] = tuple(_VRCHAT_WEIGHTS)

#: Built-in presets by name.
PRESETS: dict[str, RetargetPreset] = {
    "arkit": RetargetPreset(
        "arkit", ARKIT_NAMES, _identity(ARKIT_NAMES),
        description="52 ARKit shapes, PascalCase, Live Link order (identity)",
    ),
    "arkit_camel": RetargetPreset(
        "arkit_camel", ARKIT_CAMEL_NAMES, _identity(ARKIT_CAMEL_NAMES),
        description="52 ARKit shapes, camelCase (identity)",
    ),
    "vrm0": RetargetPreset(
        "vrm0", VRM0_NAMES, dict(zip(VRM0_NAMES, _VOWELS)), heuristic=True,
        description="VRM 0.x lip shapes A I U E O (heuristic from ARKit mouth shapes)",
    ),
    "vrm1": RetargetPreset(
        "vrm1", VRM1_NAMES, dict(zip(VRM1_NAMES, _VOWELS)), heuristic=True,
        description="VRM 1.0 lip expressions aa ih ou ee oh (heuristic from ARKit mouth shapes)",
    ),
    "oculus": RetargetPreset(
        "oculus", OCULUS_NAMES, _OCULUS_WEIGHTS, heuristic=True,
        description="15 Oculus/Meta visemes (heuristic from ARKit mouth shapes)",
    ),
    "vrchat": RetargetPreset(
        "vrchat", VRCHAT_NAMES, _VRCHAT_WEIGHTS,
        description="VRCFaceTracking v2 Unified Expressions mouth parameters (send with FT/v2/)",
    ),
}  # fmt: skip


def get_preset(name: str) -> RetargetPreset:
    """The built-in preset *name* (case-insensitive); ConfigError if unknown."""
    preset = PRESETS.get(str(name).lower())
    if preset is None:
        raise ConfigError(
            f"unknown retarget preset {name!r}: use one of {', '.join(PRESETS)} "
            f"or the path of a JSON mapping file"
        )
    return preset


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: weight must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: weight must be finite, got {value!r}")
    return float(value)


def load_mapping(
    path: str | os.PathLike, *, source_channels: Sequence[str] | None = None
) -> RetargetPreset:
    """Load a user's rig mapping file (format in the module docstring).

    Parameters
    ----------
    path : path-like
        The JSON file.
    source_channels : sequence of str, optional
        The model's channels; source names in the file must be ARKit names
        (any spelling) or one of these.

    Raises
    ------
    ConfigError
        Unreadable file, bad JSON, a missing or malformed field, an unknown
        source channel, a non-numeric weight or a bad clamp range; the
        message starts with the file name and names the field.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read mapping file: {error}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise ConfigError(
            f"{path}: bad JSON at line {error.lineno} column {error.colno}: {error.msg}"
        ) from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a JSON object with a 'targets' field")
    unknown_keys = set(data) - _MAPPING_KEYS
    if unknown_keys:
        raise ConfigError(
            f"{path}: unknown field(s) {', '.join(sorted(map(repr, unknown_keys)))}; "
            f"allowed: {', '.join(sorted(_MAPPING_KEYS))}"
        )
    targets = data.get("targets")
    if not isinstance(targets, dict) or not targets:
        raise ConfigError(
            f"{path}: targets: expected a non-empty object {{target: {{source: weight}}}}"
        )
    extra = set(source_channels or ())
    weights: dict[str, dict[str, float]] = {}
    for target, sources in targets.items():
        where = f"{path}: targets.{target}"
        if not target:
            raise ConfigError(f"{path}: targets: target names must be non-empty")
        if not isinstance(sources, dict):
            raise ConfigError(f"{where}: expected an object {{source: weight}}, got {sources!r}")
        row: dict[str, float] = {}
        for source, weight in sources.items():
            key = arkit_name(source) or (source if source in extra else None)
            if key is None:
                raise ConfigError(
                    f"{where}.{source}: unknown source channel {source!r} "
                    f"(expected an ARKit name such as 'JawOpen'"
                    + (" or one of the model's channels)" if extra else ")")
                )
            if key in row:
                raise ConfigError(f"{where}.{source}: source {key!r} given twice")
            row[key] = _number(weight, f"{where}.{source}")
        weights[target] = row
    clamp = data.get("clamp", list(DEFAULT_CLAMP))
    if not isinstance(clamp, (list, tuple)) or len(clamp) != 2:
        raise ConfigError(f"{path}: clamp: expected [lo, hi], got {clamp!r}")
    lo = _number(clamp[0], f"{path}: clamp[0]")
    hi = _number(clamp[1], f"{path}: clamp[1]")
    if not lo < hi:
        raise ConfigError(f"{path}: clamp: lo must be below hi, got [{lo}, {hi}]")
    description = data.get("description", "")
    return RetargetPreset(
        str(path), tuple(targets), weights, (lo, hi), description=str(description)
    )


def resolve_target(
    target: str | os.PathLike | RetargetPreset, *, source_channels: Sequence[str] | None = None
) -> RetargetPreset:
    """A preset object from a preset name, a mapping file path or a preset."""
    if isinstance(target, RetargetPreset):
        return target
    if isinstance(target, str) and target.lower() in PRESETS:
        return PRESETS[target.lower()]
    if isinstance(target, os.PathLike) or (
        isinstance(target, str) and (target.lower().endswith(".json") or os.sep in target)
    ):
        return load_mapping(target, source_channels=source_channels)
    return get_preset(str(target))


@lru_cache(maxsize=64)
def _build_matrix(sources: tuple[str, ...], preset: RetargetPreset) -> np.ndarray:
    keys: list[str] = []
    seen: dict[str, str] = {}
    for channel in sources:
        key = arkit_name(channel) or channel
        if key in seen:
            raise ConfigError(
                f"source channels {seen[key]!r} and {channel!r} are the same channel {key!r}"
            )
        seen[key] = channel
        keys.append(key)
    column = {key: j for j, key in enumerate(keys)}
    matrix = np.zeros((len(preset.targets), len(sources)), dtype=np.float64)
    for i, target in enumerate(preset.targets):
        for source, weight in preset.weights.get(target, {}).items():
            j = column.get(source)
            if j is not None:  # a missing source contributes zero
                matrix[i, j] = weight
    matrix.setflags(write=False)
    return matrix


@dataclass(eq=False)
class Retargeter:
    """A precomputed linear map from model channels to a rig's targets.

    Parameters
    ----------
    source_channels : sequence of str
        The model's channel names, in the order of its weight vectors.
    target : str, path-like or RetargetPreset, default "arkit"
        A preset name (:data:`PRESETS`), a JSON mapping file, or a preset.
    target_prefix : str, default ""
        Prepended to every target name in :attr:`targets` (e.g.
        ``"viseme_"`` for Ready Player Me visemes).
    gain : float, default 1.0
        Multiplies every output before the clamp: the "mouth sensitivity" of
        VTuber tools, for a rig (or a model's training data) whose range
        differs from the other's.

    Attributes
    ----------
    targets : tuple of str
        Output names, in output order.
    matrix : np.ndarray [shape=(n_targets, n_sources), float64, read-only]
    lo, hi : float
        Clamp range.
    nonfinite : int
        Count of frames in which a non-finite input or output was replaced
        by 0 (logged once).

    Raises
    ------
    ConfigError
        Unknown preset, bad mapping file, or two source channels that are the
        same ARKit shape spelled twice.
    """

    source_channels: Sequence[str]
    target: str | os.PathLike | RetargetPreset = "arkit"
    target_prefix: str = ""
    gain: float = 1.0
    preset: RetargetPreset = field(init=False)
    targets: tuple[str, ...] = field(init=False)
    matrix: np.ndarray = field(init=False, repr=False)
    lo: float = field(init=False)
    hi: float = field(init=False)
    nonfinite: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.source_channels = tuple(self.source_channels)
        gain = self.gain
        if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not (math.isfinite(gain) and 0 < gain <= 100):
            raise ConfigError(f"gain must be a number in (0, 100], got {gain!r}")
        self.gain = float(gain)
        self.preset = resolve_target(self.target, source_channels=self.source_channels)
        self.targets = tuple(f"{self.target_prefix}{t}" for t in self.preset.targets)
        self.matrix = _build_matrix(self.source_channels, self.preset)
        if self.gain != 1.0:
            self.matrix = self.matrix * self.gain
            self.matrix.setflags(write=False)
        self.lo, self.hi = self.preset.clamp
        if self.preset.heuristic:
            logger.debug("retarget preset %r is a heuristic map", self.preset.name)

    @property
    def unused_sources(self) -> tuple[str, ...]:
        """Source channels no target reads (all-zero columns)."""
        used = np.any(self.matrix != 0.0, axis=0)
        return tuple(c for c, u in zip(self.source_channels, used) if not u)

    def _shape_error(self, shape: tuple[int, ...]) -> ConfigError:
        return ConfigError(
            f"weights have shape {shape}, but this retargeter was built for "
            f"{len(self.source_channels)} source channels"
        )

    def _count_nonfinite(self, frames: int = 1) -> None:
        # NaN survives np.clip, and a renderer fed NaN shows garbage.
        if self.nonfinite == 0:
            logger.warning("non-finite weights replaced by 0 (counted in Retargeter.nonfinite)")
        self.nonfinite += frames

    def apply(self, weights: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Retarget one frame.

        Parameters
        ----------
        weights : np.ndarray [shape=(n_sources,), float]
            The model's weights for one frame.
        out : np.ndarray [shape=(n_targets,), float64], optional
            Preallocated output.

        Returns
        -------
        np.ndarray [shape=(n_targets,), float64]
            Target values clamped to ``[lo, hi]``; non-finite results are 0.
        """
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (self.matrix.shape[1],):
            raise self._shape_error(weights.shape)
        if not np.isfinite(weights).all():
            weights = np.nan_to_num(weights, nan=0.0, posinf=0.0, neginf=0.0)
            self._count_nonfinite()
        out = np.dot(self.matrix, weights, out=out)
        np.clip(out, self.lo, self.hi, out=out)
        if not np.isfinite(out).all():  # only inf - inf from huge finite inputs
            np.nan_to_num(out, copy=False, nan=0.0)
        return out

    def apply_block(self, weights: np.ndarray) -> np.ndarray:
        """Retarget many frames.

        Parameters
        ----------
        weights : np.ndarray [shape=(n_frames, n_sources), float]

        Returns
        -------
        np.ndarray [shape=(n_frames, n_targets), float64]
        """
        weights = np.asarray(weights, dtype=np.float64)
        if weights.ndim != 2 or weights.shape[1] != self.matrix.shape[1]:
            raise self._shape_error(weights.shape)
        bad_rows = ~np.isfinite(weights).all(axis=1)
        if bad_rows.any():
            weights = np.nan_to_num(weights, nan=0.0, posinf=0.0, neginf=0.0)
            self._count_nonfinite(int(bad_rows.sum()))
        # In blocks of rows small enough that OpenBLAS keeps to one thread: from
        # about 600 rows on it starts a second, whose busy-waiting doubled a
        # many-stream server's CPU (and took the core of another worker).
        out = np.empty((weights.shape[0], self.matrix.shape[0]))
        matrix_t = self.matrix.T
        for row in range(0, weights.shape[0], _BLAS_ROWS):
            np.dot(weights[row : row + _BLAS_ROWS], matrix_t, out=out[row : row + _BLAS_ROWS])
        np.clip(out, self.lo, self.hi, out=out)
        return np.nan_to_num(out, copy=False, nan=0.0)

    def as_dict(self, values: np.ndarray) -> dict[str, float]:
        """``{target: value}`` for an :meth:`apply` result [shape=(n_targets,)]."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (len(self.targets),):
            raise ConfigError(
                f"as_dict takes an apply() result of shape ({len(self.targets)},), "
                f"got {values.shape}"
            )
        return dict(zip(self.targets, values.tolist()))
