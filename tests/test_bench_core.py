"""The benchmark runs and reports every figure (values are printed, never asserted on speed)."""

import json

import pytest

from dam_live.bench.core import ARKIT_52, bench_many_streams, bench_stream, speech_events, synthetic_model
from dam_live.cli import main

REQUIRED = (
    "offline_frames_per_s", "reference_offline_frames_per_s", "stream_p50_us", "stream_p99_us",
    "multi_stream_frames_per_s", "streams_at_60fps_per_core", "first_frame_warm_s", "first_frame_cold_s",
)  # fmt: skip


def test_synthetic_model_has_52_arkit_channels():
    model = synthetic_model()
    assert model.channels == tuple(ARKIT_52) and len(ARKIT_52) == 52


def test_speech_events_are_contiguous():
    events = speech_events(3.0)
    assert events[0].start == 0.0 and events[-1].end >= 3.0
    assert all(a.end == b.start for a, b in zip(events, events[1:]))


def test_stream_and_many_stream_figures_are_measured():
    model = synthetic_model(n_channels=8)
    stream = bench_stream(model, seconds=2.0)
    assert stream["stream_frames"] == 120 and 0 < stream["stream_p50_us"] <= stream["stream_p99_us"]
    many = bench_many_streams(model, n_streams=20, ticks=30)
    assert many["multi_stream_frames_per_s"] > 0 and many["mean_window_instances"] > 0.5


@pytest.mark.slow
def test_bench_json_has_every_key(capsys):
    assert main(["bench", "--quick", "--json"]) == 0
    results = json.loads(capsys.readouterr().out)
    for key in REQUIRED:
        assert isinstance(results[key], (int, float)) and results[key] > 0, key
    assert results["model_channels"] == 52
    assert "offline_frames_per_s" in results["default_model"]
