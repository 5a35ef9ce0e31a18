"""Hash splits of utterance ids (dam_live.train.split)."""

import pytest

from dam_live.errors import TrainingError
from dam_live.train.split import hash_fraction, hash_split, split_uids, validation_split


def test_split_is_deterministic_disjoint_and_per_id():
    uids = [f"bb{i:04d}" for i in range(1000)]
    train, test = split_uids(uids)
    assert not set(train) & set(test) and set(train) | set(test) == set(uids)
    assert 0.17 < len(test) / len(uids) < 0.23
    # the same ids split the same way, whatever the order and whatever else is present
    train2, test2 = split_uids(list(reversed(uids)) + ["extra1", "extra2"])
    assert set(test) == set(test2) - {"extra1", "extra2"}
    assert hash_fraction("bbaf3s") == hash_fraction("bbaf3s")
    assert 0.0 <= hash_fraction("bbaf3s") < 1.0
    assert split_uids(uids, test_fraction=0.1)[1] != test
    with pytest.raises(TrainingError, match="between 0 and 1"):
        split_uids(uids, test_fraction=1.5)
    with pytest.raises(TrainingError, match="give more utterances"):
        split_uids(["one"])


def test_validation_split_is_deterministic_and_disjoint():
    uids = [f"utt{i:04d}" for i in range(500)]
    fit_a, val_a = validation_split(uids)
    fit_b, val_b = validation_split(list(reversed(uids)))
    assert set(fit_a) == set(fit_b) and set(val_a) == set(val_b)
    assert not set(fit_a) & set(val_a) and set(fit_a) | set(val_a) == set(uids)
    assert 0.15 < len(val_a) / len(uids) < 0.25
    fit_c, val_c = validation_split(uids[:2])
    assert len(fit_c) == 1 and len(val_c) == 1


def test_hash_split_is_the_partition_both_splits_use():
    uids = [f"u{i:03d}" for i in range(200)]
    kept, held = hash_split(uids, fraction=0.3, salt="s")
    assert kept + held != uids and sorted(kept + held) == sorted(uids)
    assert all(hash_fraction(u, "s") < 0.3 for u in held) and all(hash_fraction(u, "s") >= 0.3 for u in kept)
    assert split_uids(uids, test_fraction=0.3, salt="s") == (kept, held)
    assert hash_split(uids, fraction=0.0) == (uids, [])
