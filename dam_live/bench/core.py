"""Benchmarks of the core: printed figures, never asserted.

Every figure is measured in the same run as its baseline (the NumPy
reference for offline synthesis), so ratios stay meaningful on a shared,
noisy machine. ``dam-live bench --json`` prints them as one object.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..events import PhonemeEvent
from ..kernels import evaluate_streams
from ..model import DamModel, default_fallbacks, load_default_model
from ..phonemes import PHONEMES
from ..reference import evaluate_reference
from ..retarget import ARKIT_NAMES as ARKIT_52
from ..stream import StreamBank, StreamingEvaluator
from ..synth import evaluate_instances, frame_times, synthesize
from ..timeline import instances_from_events

__all__ = [
    "synthetic_model",
    "speech_events",
    "frame_latencies",
    "bench_offline",
    "bench_stream",
    "bench_many_streams",
    "bench_first_frame",
    "run_core_benchmarks",
    "ARKIT_52",
]


def synthetic_model(*, n_channels: int = 52, order: int = 3, seed: int = 0) -> DamModel:
    """A random full-size model (40 classes, ARKit channel names) for timing."""
    rng = np.random.default_rng(seed)
    names = ARKIT_52[:n_channels] if n_channels <= 52 else [f"ch{i}" for i in range(n_channels)]
    return DamModel(
        channels=tuple(names),
        classes=PHONEMES,
        order=order,
        coefficients=rng.normal(0, 0.1, (len(PHONEMES), order + 1, n_channels)),
        sigma=rng.uniform(0.3, 0.7, len(PHONEMES)),
        output_form="sum",
        truncation=3.0,
        duration_cap=0.25,
        rest_pose=np.zeros(n_channels),
        fallbacks=default_fallbacks(PHONEMES),
        metadata={"name": "synthetic benchmark model"},
    )


def speech_events(seconds: float, *, seed: int = 1, start: float = 0.0) -> list[PhonemeEvent]:
    """Speech-like events: 40-200 ms phonemes with a pause every ~2 s."""
    rng = np.random.default_rng(seed)
    events = []
    t = start
    while t < start + seconds:
        if rng.random() < 0.04:
            duration, phoneme = float(rng.uniform(0.2, 0.6)), "sil"
        else:
            duration, phoneme = float(rng.uniform(0.04, 0.2)), str(rng.choice(PHONEMES[1:]))
        events.append(PhonemeEvent(phoneme, t, t + duration))
        t += duration
    return events


def _best_rate(fn, count: int, repeats: int = 3) -> float:
    """Items per second of the fastest of *repeats* runs (the least disturbed)."""
    best = np.inf
    for _ in range(repeats):
        begin = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - begin)
    return count / best


def bench_offline(model: DamModel, *, seconds: float = 120.0, fps: float = 60.0) -> dict:
    """Offline synthesis frames/s, and the NumPy reference's on a 5 s clip."""
    events = speech_events(seconds)
    times = frame_times(seconds, fps)
    synthesize(model, events[:5], times[:5])  # compile / load outside the timing
    offline = _best_rate(lambda: synthesize(model, events, times), times.size)
    # The reference evaluates every frame against every instance: compare on
    # the same short clip, where both are exact.
    short_events = speech_events(5.0)
    short_times = frame_times(5.0, fps)
    inst = instances_from_events(model, short_events)
    kernel_short = _best_rate(lambda: evaluate_instances(model, inst, short_times), short_times.size)
    reference_short = _best_rate(lambda: evaluate_reference(model, inst, short_times), short_times.size, 2)
    return {
        "offline_frames_per_s": offline,
        "offline_clip_s": seconds,
        "kernel_5s_clip_frames_per_s": kernel_short,
        "reference_offline_frames_per_s": reference_short,
        "offline_speedup_vs_reference": kernel_short / reference_short,
    }


def frame_latencies(
    model: DamModel, *, seconds: float = 60.0, fps: float = 60.0, lookahead: float = 0.1
) -> np.ndarray:
    """Microseconds that StreamingEvaluator.frame takes for each frame.

    Frames at ``i / fps`` for *seconds* of :func:`speech_events`, each
    phoneme pushed when it comes within *lookahead* of the frame time, as
    a live server does (the pushes are not timed).

    Returns
    -------
    np.ndarray [shape=(int(seconds * fps),), microseconds]
    """
    events = speech_events(seconds)
    StreamingEvaluator(model).frame(0.0)  # compile / load outside the timing
    stream = StreamingEvaluator(model)
    latencies = np.empty(int(seconds * fps))
    pushed = 0
    clock = time.perf_counter_ns
    for i in range(latencies.size):
        t = i / fps
        while pushed < len(events) and events[pushed].start <= t + lookahead:
            stream.push(events[pushed])
            pushed += 1
        begin = clock()
        stream.frame(t)
        latencies[i] = clock() - begin
    return latencies / 1000.0


def bench_stream(model: DamModel, *, seconds: float = 60.0, fps: float = 60.0, lookahead: float = 0.1) -> dict:
    """Per-frame latency of StreamingEvaluator.frame with live-like pushes
    (percentiles of :func:`frame_latencies`)."""
    us = frame_latencies(model, seconds=seconds, fps=fps, lookahead=lookahead)
    return {
        "stream_p50_us": float(np.percentile(us, 50)),
        "stream_p99_us": float(np.percentile(us, 99)),
        "stream_max_us": float(us.max()),
        "stream_frames": int(us.size),
    }


def bench_many_streams(
    model: DamModel, *, n_streams: int = 1000, ticks: int = 300, fps: float = 60.0, lookahead: float = 0.1
) -> dict:
    """StreamBank.tick over many talking streams, as a server runs it: each
    tick pushes the phonemes that came due (start <= t + lookahead), then
    evaluates every stream; also the bare kernel on the same windows."""
    seconds = ticks / fps + 1.0
    offsets = np.random.default_rng(0).uniform(0, 0.5, n_streams)
    due = []
    for s in range(n_streams):
        # Stream s runs offsets[s] ahead of the wall clock t.
        for event in speech_events(seconds + 1.0, seed=s):
            due.append((event.start - offsets[s], s, event))
    due.sort(key=lambda item: item[0])
    bank = StreamBank(model, n_streams, capacity=64, strict=False)
    next_due = 0
    begin = time.perf_counter()
    for k in range(ticks):
        t = k / fps
        while next_due < len(due) and due[next_due][0] <= t + lookahead:
            _, s, event = due[next_due]
            bank[s].push(event)
            next_due += 1
        bank.tick(t + offsets)
    elapsed = time.perf_counter() - begin
    tick_rate = ticks * n_streams / elapsed

    args = model.kernel_args()
    arr = bank._arrays
    out = np.empty((n_streams, model.n_channels))
    times = (ticks - 1) / fps + offsets

    def run_kernel() -> None:
        for _ in range(ticks):
            evaluate_streams(
                args, times, arr["count"], arr["cls"], arr["mu"], arr["dur"], arr["dspan"], arr["fade"], 0.15, out
            )

    kernel_rate = _best_rate(run_kernel, ticks * n_streams)
    return {
        "multi_stream_frames_per_s": kernel_rate,
        "multi_stream_tick_frames_per_s": tick_rate,
        "streams_at_60fps_per_core": int(kernel_rate / 60.0),
        "streams_at_60fps_per_core_with_bookkeeping": int(tick_rate / 60.0),
        "mean_window_instances": float(arr["count"].mean()),
        "n_streams": n_streams,
    }


def bench_first_frame() -> dict:
    """Process start to first frame of ``dam-live synth``, cold and warm numba cache."""
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / "p.jsonl"
        source.write_text('{"phoneme": "AA", "start": 0.0, "end": 0.2}\n')
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba-cache"))
        command = [sys.executable, "-m", "dam_live", "synth", "--phonemes", str(source), "--max-frames", "1"]

        def first_frame() -> float:
            begin = time.perf_counter()
            process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, text=True)
            assert process.stdout is not None
            process.stdout.readline()  # header
            process.stdout.readline()  # the first frame
            elapsed = time.perf_counter() - begin
            process.wait(timeout=120)
            return elapsed

        cold = first_frame()
        warm = min(first_frame() for _ in range(3))
    return {"first_frame_cold_s": cold, "first_frame_warm_s": warm}


def run_core_benchmarks(*, quick: bool = False, progress=None) -> dict:
    """All core figures: 52-channel model at the top level, the default model nested."""
    say = progress or (lambda message: None)
    big = synthetic_model(n_channels=52)
    default = load_default_model()
    results: dict = {}
    scale = 0.25 if quick else 1.0
    say("offline synthesis (52 channels)")
    results.update(bench_offline(big, seconds=120 * scale))
    say("streaming latency (52 channels)")
    results.update(bench_stream(big, seconds=60 * scale))
    say("many streams (52 channels)")
    results.update(bench_many_streams(big, ticks=int(300 * scale) or 30))
    say("first frame (cold and warm numba cache)")
    results.update(bench_first_frame())
    say("default model")
    default_figures = {}
    default_figures.update(bench_offline(default, seconds=120 * scale))
    default_figures.update(bench_stream(default, seconds=60 * scale))
    default_figures.update(bench_many_streams(default, ticks=int(300 * scale) or 30))
    results["default_model"] = {"channels": default.n_channels, **default_figures}
    results["model_channels"] = big.n_channels
    results["cpu_count"] = os.cpu_count()
    return results
