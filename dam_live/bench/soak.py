"""A long run at many streams: ``dam-live bench --soak SECONDS`` (figures printed, never asserted).

A real :class:`~dam_live.live.server.LiveServer` (built by
:func:`~dam_live.live.server.build_server`, as ``dam-live serve`` builds
it) runs *streams* 60 fps streams with VMC and WebSocket output on loopback
for *seconds* of wall time; the VMC datagrams go to a UDP sink and the
frames to a WebSocket client, in a child process (the peers of
:mod:`dam_live.bench.live`). Every stream speaks without a pause: one
utterance after another, each stream its own client. Each stream's next
utterance is queued between 0.2 and 1 s before it starts, at a time of its
own (spread over the streams), so that the feeding, which runs in the
server's tick callback, does not queue every stream's utterance in one tick
(at 200 streams that held a tick back long enough to skip about one a
second).

Per interval (default a minute) it reports the frames per second the
server delivered, the ticks it skipped or sent late, its thread's CPU
share, the phoneme events it dropped or took late, and its resident
memory. Over the whole run:

lost utterances
    Utterances whose events the server dropped, or whose frames never
    opened the jaw (JawOpen was sampled ten times a second for every
    stream; an utterance of the test text opens it to about 0.4).
RSS growth
    Resident memory at the end minus after the first interval (the
    warm-up: numba, buffers, the first utterances), and that per hour.
due to wire
    Milliseconds from each tick being due to its payloads handed to the
    transports: the VMC datagrams sent, the WebSocket messages queued to
    their writers (p50, p99, per interval and over the run).
"""

from __future__ import annotations

import math
import os
import threading
import time
from typing import Any, Callable

import numpy as np

from ..errors import BenchmarkError
from ..wire.messages import PhonemesMessage, UtteranceMessage
from .live import _TEXT, _config, _Peers, _read_cpu, _ServerThread, _thread_cpu_clock

__all__ = ["run_soak"]

#: An utterance counts as shown when the stream's JawOpen rose this far above its rest pose.
_OPEN_JAW = 0.1


#: The whole run's due-to-wire histogram: bins of this many milliseconds, and how many.
_WIRE_BIN_MS = 0.01
_WIRE_BINS = 100_000


def _histogram_percentiles(bins: np.ndarray) -> dict[str, float]:
    """n, p50, p99 and max (ms, to the bin's upper edge; the last bin holds
    everything from 1 s up) of a due-to-wire histogram."""
    n = int(bins.sum())
    if n == 0:
        return {"n": 0}
    cumulative = np.cumsum(bins)
    edge = lambda q: float((np.searchsorted(cumulative, q * n) + 1) * _WIRE_BIN_MS)  # noqa: E731
    return {"n": n, "p50": edge(0.5), "p99": edge(0.99), "max": float((np.flatnonzero(bins)[-1] + 1) * _WIRE_BIN_MS)}


def _rss_bytes() -> int:
    """This process's resident memory (Linux /proc; 0 where there is none)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def run_soak(
    seconds: float,
    *,
    streams: int = 1000,
    interval: float = 60.0,
    fps: float = 60.0,
    lookahead: float = 0.1,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run *streams* speaking streams for *seconds*; the figures per *interval* and overall.

    Returns
    -------
    dict
        ``streams``, ``seconds``, ``intervals`` (per interval: ``fps``,
        ``skipped``, ``late``, ``server_thread_cpu``, ``events``,
        ``events_dropped``, ``events_late``, ``rss_mb``), ``utterances``
        (completed, all streams), ``lost_utterances``, ``rss_growth_mb``
        and ``rss_growth_mb_per_hour`` (after the first interval),
        ``ws_messages_received`` and ``vmc_datagrams_received`` (at the peers).
    """
    if not (seconds > 0 and interval > 0 and streams >= 1):
        raise BenchmarkError("soak: seconds, interval and streams must be positive")
    from ..model import load_default_model
    from ..sources.text import text_to_events

    model = load_default_model()
    jaw_column = model.channels.index("JawOpen")
    rest_jaw = float(model.rest_pose[jaw_column])
    events = text_to_events(_TEXT, model, start=0.0)
    span = events[-1].end + 0.1
    names = [f"s{i}" for i in range(streams)]
    sample_every = max(1, int(round(fps / 10)))  # JawOpen ten times a second
    # When each stream queues its next utterance, seconds before it starts:
    # spread from 1 s to 0.2 s (well above the lookahead) over the streams.
    ahead = 1.0 - 0.8 * np.arange(streams) / streams
    state: dict[str, Any] = {
        "loops": np.zeros(streams, np.int64),
        "opened": np.zeros(streams, bool),  # the current utterance opened the jaw
        "shown": 0, "lost": 0, "ticks": 0, "current": -1,
    }

    def on_tick(result) -> None:
        runner = server.runner
        t = result.stream_time
        state["ticks"] += 1
        if "start" not in state:
            state["start"] = t + 0.05
            for i, name in enumerate(names):
                runner.handle_message(UtteranceMessage(name, state["start"]), now=runner.t0 + t, client=name)
        elapsed = t - state["start"]
        # The frames of a tick show elapsed - lookahead: utterance j is on screen from j * span
        # to (j + 1) * span; it is counted once its last frame has been shown.
        showing = elapsed - lookahead
        current = int(showing // span) if showing >= 0 else -1
        if current > state["current"]:
            if state["current"] >= 0:
                state["shown"] += int(state["opened"].sum())
                state["lost"] += int((~state["opened"]).sum())
            state["opened"][:] = False
            state["current"] = current
        if current >= 0 and state["ticks"] % sample_every == 0:
            jaw = np.fromiter((f.weights[jaw_column] for f in result.frames), float, count=streams)
            state["opened"] |= jaw > rest_jaw + _OPEN_JAW
        due = np.flatnonzero(state["loops"] * span < elapsed + ahead)  # queue each utterance ahead of its start
        for i in due.tolist():
            offset = int(state["loops"][i]) * span
            batch = tuple(type(e)(e.phoneme, e.start + offset, e.end + offset) for e in events)
            runner.handle_message(PhonemesMessage(names[i], batch), now=runner.t0 + t, client=names[i])
            state["loops"][i] += 1

    peers = _Peers()
    config = _config([(name, [("vmc", peers.udp_port), "ws"]) for name in names], fps=fps, lookahead=lookahead)
    server = _ServerThread(config, on_tick=on_tick)
    intervals: list[dict[str, Any]] = []
    try:
        with server:
            cpu_clock = _thread_cpu_clock(server.thread)
            counts: dict[str, Any] = {}

            # The whole run's due-to-wire times as a histogram (10 us bins up to
            # 1 s): fixed memory, so the soak's own bookkeeping does not grow its RSS.
            wire_bins = np.zeros(_WIRE_BINS + 1, dtype=np.int64)

            def wire_since() -> np.ndarray:
                # popleft is atomic: the server's thread appends meanwhile
                taken, queue = [], server.server.wire_seconds
                while queue:
                    taken.append(queue.popleft())
                ms = np.asarray(taken) * 1e3
                np.add.at(wire_bins, np.minimum((ms / _WIRE_BIN_MS).astype(np.int64), _WIRE_BINS), 1)
                return ms

            def sample() -> dict[str, Any]:
                clock = server.runner.clock.stats()
                counters = server.runner.counters
                return {"ticks": clock["ticks"], "skipped": clock["skipped"], "late": clock["late"],
                        "events": counters.get("events", 0), "events_dropped": counters.get("events_dropped", 0),
                        "events_late": counters.get("events_late", 0), "cpu": _read_cpu(cpu_clock),
                        "wall": time.perf_counter()}

            def begin() -> None:
                counts["last"] = sample()
                wire_since()
                wire_bins[:] = 0

            def measure() -> tuple[int, int]:
                return peers.measure(server.port, seconds, begin)

            outcome: dict[str, Any] = {}
            worker = threading.Thread(target=lambda: outcome.update(zip(("received", "datagrams"), measure())),
                                      daemon=True)
            worker.start()
            while "last" not in counts and worker.is_alive():
                time.sleep(0.05)
            end = time.perf_counter() + seconds
            while worker.is_alive() and time.perf_counter() < end + 30:
                time.sleep(min(interval, max(0.05, end - time.perf_counter())))
                now = sample()
                last = counts["last"]
                wall = now["wall"] - last["wall"]
                if wall < 0.5 * interval and worker.is_alive():
                    continue
                entry = {
                    "fps": round((now["ticks"] - last["ticks"]) / wall, 2),
                    "skipped": now["skipped"] - last["skipped"],
                    "late": now["late"] - last["late"],
                    "server_thread_cpu": round((now["cpu"] - last["cpu"]) / wall, 3) if cpu_clock else math.nan,
                    "events": now["events"] - last["events"],
                    "events_dropped": now["events_dropped"] - last["events_dropped"],
                    "events_late": now["events_late"] - last["events_late"],
                    "rss_mb": round(_rss_bytes() / 2**20, 2),
                }
                wire = wire_since()
                if wire.size:
                    entry["due_to_wire_p50_ms"] = round(float(np.percentile(wire, 50)), 3)
                    entry["due_to_wire_p99_ms"] = round(float(np.percentile(wire, 99)), 3)
                intervals.append(entry)
                counts["last"] = now
                if progress is not None:
                    progress(f"soak {len(intervals) * interval:.0f} s: {entry['fps']:.1f} fps, "
                             f"cpu {entry['server_thread_cpu']:.2f}, rss {entry['rss_mb']:.1f} MB")
                if time.perf_counter() >= end:
                    break
            worker.join(30)
            if "received" not in outcome:
                raise BenchmarkError("soak: the peer process did not report")
            dropped = int(server.runner.counters.get("events_dropped", 0))
    finally:
        peers.close()
    growth = intervals[-1]["rss_mb"] - intervals[0]["rss_mb"] if len(intervals) > 1 else math.nan
    hours = (len(intervals) - 1) * interval / 3600.0
    return {
        "streams": streams,
        "seconds": seconds,
        "fps_target": fps,
        "intervals": intervals,
        "fps_min": min(e["fps"] for e in intervals) if intervals else math.nan,
        "utterances": state["shown"] + state["lost"],
        "lost_utterances": state["lost"],
        "events_dropped": dropped,
        "rss_growth_mb": round(growth, 2),
        "rss_growth_mb_per_hour": round(growth / hours, 2) if hours > 0 else math.nan,
        "ws_messages_received": outcome["received"],
        "vmc_datagrams_received": outcome["datagrams"],
        # from a tick being due to its datagrams sent (and WebSocket messages queued)
        "due_to_wire_ms": _histogram_percentiles(wire_bins),
    }
