"""A hand-set DAM model: viseme targets written down by hand, no training.

It is the fallback the package shipped before a model trained on real
captures existed, and a readable example of the model file. Each viseme
group gets a constant animeme (order 0 coefficients, higher orders zero)
in a few ARKit mouth channels, summed under Gaussian dominances.
"""

from __future__ import annotations

import numpy as np

from ..model import DamModel
from ..phonemes import PHONEMES, VOWELS, phoneme_to_oculus

__all__ = ["HANDSET_CHANNELS", "handset_model"]

HANDSET_CHANNELS = (
    "JawOpen", "MouthClose", "MouthFunnel", "MouthPucker", "MouthSmileLeft", "MouthSmileRight",
    "MouthStretchLeft", "MouthStretchRight", "MouthRollLower", "MouthRollUpper",
    "MouthPressLeft", "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight",
    "MouthUpperUpLeft", "MouthUpperUpRight", "TongueOut",
)  # fmt: skip

# Oculus viseme -> {channel: weight}; symmetric channels are listed once by
# their stem and applied to Left and Right.
_TARGETS = {
    "sil": {},
    "PP": {"MouthClose": 0.6, "MouthPress": 0.5, "MouthRollLower": 0.2, "JawOpen": 0.05},
    "FF": {"MouthRollLower": 0.55, "MouthUpperUp": 0.25, "JawOpen": 0.1},
    "TH": {"JawOpen": 0.15, "TongueOut": 0.35, "MouthStretch": 0.1},
    "DD": {"JawOpen": 0.2, "MouthStretch": 0.15, "MouthLowerDown": 0.15},
    "kk": {"JawOpen": 0.25, "MouthStretch": 0.1},
    "CH": {"JawOpen": 0.15, "MouthFunnel": 0.45, "MouthPucker": 0.25, "MouthUpperUp": 0.2},
    "SS": {"JawOpen": 0.1, "MouthStretch": 0.35, "MouthSmile": 0.2},
    "nn": {"JawOpen": 0.18, "MouthStretch": 0.1},
    "RR": {"JawOpen": 0.15, "MouthPucker": 0.35, "MouthFunnel": 0.2},
    "aa": {"JawOpen": 0.6, "MouthLowerDown": 0.35, "MouthUpperUp": 0.15},
    "E": {"JawOpen": 0.35, "MouthStretch": 0.35, "MouthSmile": 0.15, "MouthLowerDown": 0.2},
    "ih": {"JawOpen": 0.22, "MouthSmile": 0.4, "MouthStretch": 0.3},
    "oh": {"JawOpen": 0.42, "MouthFunnel": 0.55, "MouthPucker": 0.25},
    "ou": {"JawOpen": 0.15, "MouthPucker": 0.75, "MouthFunnel": 0.35},
}

_DURATIONS = {"vowel": 0.11, "consonant": 0.07}


def _expand(target: dict[str, float]) -> dict[str, float]:
    out: dict[str, float] = {}
    for name, value in target.items():
        if name in HANDSET_CHANNELS:
            out[name] = value
        else:
            out[name + "Left"] = value
            out[name + "Right"] = value
    return out


def handset_model(*, order: int = 2, sigma: float = 0.45) -> DamModel:
    """The hand-set model: 40 classes, constant animemes, sum form."""
    channels = HANDSET_CHANNELS
    coefficients = np.zeros((len(PHONEMES), order + 1, len(channels)))
    for k, phoneme in enumerate(PHONEMES):
        for name, value in _expand(_TARGETS[phoneme_to_oculus(phoneme)]).items():
            coefficients[k, 0, channels.index(name)] = value
    durations = {
        p: (_DURATIONS["vowel"] if p in VOWELS else _DURATIONS["consonant"]) for p in PHONEMES if p != "sil"
    }
    durations["sil"] = 0.25
    return DamModel(
        channels=channels,
        classes=PHONEMES,
        order=order,
        coefficients=coefficients,
        sigma=np.full(len(PHONEMES), sigma),
        # The sum form returns to the rest pose between words by itself;
        # sigma 0.45 keeps neighbours' overlap small (about 0.08 at a centre).
        output_form="sum",
        truncation=3.5,
        duration_cap=0.25,
        rest_pose=np.zeros(len(channels)),
        mean_durations=durations,
        metadata={
            "name": "dam_live hand-set default",
            "trained": False,
            "description": "Hand-set viseme targets (not trained on any capture); "
            "replaced by a model trained on real captures when one ships.",
        },
    )
