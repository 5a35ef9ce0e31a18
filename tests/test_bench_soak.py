"""``dam-live bench --soak``: a long run at many streams (figures printed, not asserted;
here a short one, checked for what it reports)."""

from __future__ import annotations

import pytest

from dam_live.bench.soak import run_soak
from dam_live.errors import BenchmarkError

pytestmark = [pytest.mark.slow, pytest.mark.network]


def test_a_short_soak_reports_fps_per_interval_lost_utterances_and_memory():
    result = run_soak(12.0, streams=20, interval=3.0)
    intervals = result["intervals"]
    assert len(intervals) >= 3
    assert all(e["fps"] > 0 and e["rss_mb"] > 0 for e in intervals)
    assert max(e["fps"] for e in intervals) > 30  # frames went out
    # the test text takes about 8 s: each stream finished its first utterance, and it was shown
    assert result["utterances"] >= 20 and 0 <= result["lost_utterances"] <= result["utterances"]
    assert result["ws_messages_received"] > 100 and result["vmc_datagrams_received"] > 100
    # every tick's time from due to sent, per interval and over the run
    assert result["due_to_wire_ms"]["n"] > 12 * 30 and 0 < result["due_to_wire_ms"]["p50"] < 1e3
    assert all(e["due_to_wire_p50_ms"] <= e["due_to_wire_p99_ms"] for e in intervals)
    assert result["rss_growth_mb"] == pytest.approx(intervals[-1]["rss_mb"] - intervals[0]["rss_mb"], abs=0.01)


def test_a_soak_needs_positive_figures():
    with pytest.raises(BenchmarkError):
        run_soak(0.0)
