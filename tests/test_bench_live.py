"""The loopback benchmark runs end to end and reports its figures (values are not asserted)."""

from __future__ import annotations

import pytest

from dam_live.bench.live import run_live_benchmarks


@pytest.mark.slow
@pytest.mark.network
def test_tiny_benchmark_reports_every_figure():
    results = run_live_benchmarks(
        quick=True, duration_s=0.5, latency_samples=2, stream_trial_s=0.4, max_streams=2, progress=None
    )
    latency = results["latency_ms"]
    assert latency["message_to_first_reflecting_frame"]["n"] == 2 and latency["message_to_onset_frame"]["n"] == 2
    # Not a timing assertion: a frame whose time has reached the onset is by
    # construction sent a lookahead after the onset (= the send time).
    assert latency["message_to_onset_frame"]["p50"] >= 0.99 * latency["lookahead_ms"]
    jitter = results["jitter"]
    assert jitter["ws_interval_error_ms"]["n"] > 5 and jitter["vmc_interval_error_ms"]["n"] > 5
    streams = results["streams"]
    assert streams["trials"] and {t["streams"] for t in streams["trials"]} <= {1, 2}
    assert all(t["ws_messages_received"] > 0 and t["vmc_datagrams_received"] > 0 for t in streams["trials"])
    # where a tick's CPU goes, per trial and per stream
    assert all(set(t["stage_cpu_ms"]) == {"evaluate", "encode", "send"} for t in streams["trials"])
    assert all(v >= 0 for t in streams["trials"] for v in t["stage_cpu_ms"].values())
    assert set(streams["per_stream_stage_us"]) == {"evaluate", "encode", "send"}
    assert results["summary"]["per_stream_stage_us"] == streams["per_stream_stage_us"]
