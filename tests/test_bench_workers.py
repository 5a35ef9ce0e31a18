"""``dam-live bench --workers N``: serve --workers beside one process (figures printed,
not asserted; here one small trial of each, checked for what it reports)."""

from __future__ import annotations

import math

import pytest

from dam_live.bench.live import _UdpCounter
from dam_live.bench.workers import _trial, run_workers_benchmark
from dam_live.errors import BenchmarkError

pytestmark = [pytest.mark.slow, pytest.mark.network]


@pytest.mark.timeout(240)
@pytest.mark.parametrize("workers", [1, 2])
def test_a_trial_feeds_every_stream_and_reports_delivery_and_cpu_per_process(workers):
    sink = _UdpCounter()
    try:
        trial = _trial(workers, 8, seconds=1.5, fps=30.0, lookahead=0.1, sink=sink)
    finally:
        sink.close()
    assert trial["streams"] == 8
    # the parent plus one process per worker (the single process alone)
    assert len(trial["cpu_per_process"]) == (1 if workers == 1 else 1 + workers)
    assert all(math.isfinite(c) and c >= 0 for c in trial["cpu_per_process"])
    assert 0.3 < trial["delivered"] < 1.2  # the VMC frames of every stream reached the sink
    assert trial["ws_messages_received"] > 10 * workers  # and the frames reached each worker's connection
    assert isinstance(trial["sustained"], bool)


def test_the_benchmark_needs_two_workers_or_more():
    with pytest.raises(BenchmarkError, match="2 or more"):
        run_workers_benchmark(workers=1)
