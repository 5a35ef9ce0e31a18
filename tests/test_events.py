import math

import pytest

from dam_live.errors import EventError
from dam_live.events import PhonemeEvent


def test_event_fields_and_duration():
    event = PhonemeEvent("AA", 0.1, 0.25)
    assert event.duration == pytest.approx(0.15)
    assert PhonemeEvent("AA", 1).duration is None


@pytest.mark.parametrize(
    "start, end",
    [(math.nan, 1.0), (0.0, math.inf), (0.3, 0.2), (0.2, 0.2), ("x", 1.0), (True, 1.0), (None, 1.0)],
)
def test_bad_times_are_rejected(start, end):
    with pytest.raises(EventError):
        PhonemeEvent("AA", start, end)


def test_empty_phoneme_is_rejected():
    with pytest.raises(EventError):
        PhonemeEvent("", 0.0, 1.0)


def test_events_are_frozen():
    with pytest.raises(AttributeError):
        PhonemeEvent("AA", 0.0, 1.0).start = 2.0  # type: ignore[misc]
