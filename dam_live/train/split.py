"""Deterministic splits of utterances by a hash of their ids.

Utterance *u* falls on the held-out side of a split when
``sha256(salt + ":" + u)``, read as a fraction of 2**64 from its first 8
bytes, is below the split's fraction. An utterance's side never depends on
which other utterances are present, and the same ids always split the same
way. Two salts are in use:

- the evaluation's **test split** (:func:`split_uids`, salt
  ``"dam_live-split-v1"``, 20 % test): what ``dam-live eval``, ``train
  --holdout``, ``preview --compare`` and the video recipe hold out;
- the **validation split** inside a training set (:func:`validation_split`,
  salt ``"dam_live-validation-v1"``), on which hyper-parameters are chosen,
  never on the test part.
"""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING, Sequence

from ..errors import TrainingError

if TYPE_CHECKING:  # only for annotations: splitting needs no captures
    from ..io.capture import Utterance

__all__ = [
    "DEFAULT_TEST_FRACTION",
    "SPLIT_SALT",
    "VALIDATION_SALT",
    "hash_fraction",
    "hash_split",
    "split_uids",
    "split_utterances",
    "validation_split",
]

#: Share of utterances held out for testing.
DEFAULT_TEST_FRACTION = 0.2
#: Salt of the test split's hash.
SPLIT_SALT = "dam_live-split-v1"
#: Salt of the validation split inside a training set.
VALIDATION_SALT = "dam_live-validation-v1"


def hash_fraction(uid: str, salt: str = SPLIT_SALT) -> float:
    """A number in [0, 1) fixed by *uid* and *salt* (first 8 bytes of SHA-256)."""
    digest = hashlib.sha256(f"{salt}:{uid}".encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def hash_split(uids: Sequence[str], *, fraction: float, salt: str = SPLIT_SALT) -> tuple[list[str], list[str]]:
    """(kept, held out) ids, each in the given order: held out are those whose
    :func:`hash_fraction` is below *fraction*. Either side may be empty."""
    held = [u for u in uids if hash_fraction(u, salt) < fraction]
    chosen = set(held)
    return [u for u in uids if u not in chosen], held


def split_uids(
    uids: Sequence[str], *, test_fraction: float = DEFAULT_TEST_FRACTION, salt: str = SPLIT_SALT
) -> tuple[list[str], list[str]]:
    """(train, test) ids, in their given order; see the module docstring.

    Raises
    ------
    TrainingError
        A fraction outside (0, 1), or a split that leaves one side empty.
    """
    if not 0.0 < test_fraction < 1.0:
        raise TrainingError(f"test fraction must be between 0 and 1, got {test_fraction!r}")
    train, test = hash_split(uids, fraction=test_fraction, salt=salt)
    if not train or not test:
        raise TrainingError(
            f"splitting {len(uids)} utterances at {test_fraction:g} leaves "
            f"{len(train)} for training and {len(test)} for testing: give more utterances"
        )
    return train, test


def split_utterances(
    utterances: Sequence[Utterance], *, test_fraction: float = DEFAULT_TEST_FRACTION, salt: str = SPLIT_SALT
) -> tuple[list[Utterance], list[Utterance]]:
    """:func:`split_uids` applied to utterances."""
    train, _ = split_uids([u.uid for u in utterances], test_fraction=test_fraction, salt=salt)
    keep = set(train)
    return [u for u in utterances if u.uid in keep], [u for u in utterances if u.uid not in keep]


def validation_split(
    uids: Sequence[str], *, fraction: float = 0.2, salt: str = VALIDATION_SALT
) -> tuple[list[str], list[str]]:
    """Split a training set's *uids* into (fit, validation) by the hash of
    each id, with another salt than the test split. A set too small to
    give both sides holds out its last id instead (never raises)."""
    fit, validation = hash_split(uids, fraction=fraction, salt=salt)
    if not fit or not validation:
        return list(uids[:-1]), list(uids[-1:])
    return fit, validation
