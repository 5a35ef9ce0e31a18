"""``dam-live bench --workers N``: streams sustained by ``serve --workers N``
beside one process, measured in the same run (figures printed, never asserted).

Each trial starts a real ``dam-live serve`` (``--workers N``, or the plain
single process as the baseline) with *streams* 60 fps streams, each with
VMC output to a UDP sink in this process and WebSocket output. A feeder in
a child process holds one WebSocket connection per worker (the URL names
one of its streams, so the parent routes it there), keeps every stream
speaking (the live benchmark's sentence, one utterance looped), and reads
the frames. Over *seconds* after a second of warm-up:

delivered
    VMC datagrams received over the ``streams * fps * seconds`` due (on
    loopback each stream-frame is one datagram): the server keeps up
    when it delivers at least 95 %.
cpu
    CPU seconds per wall second of each server process (the parent and
    each worker, from /proc): a worker sustains its streams when it is
    busy under 90 % of a core.

The stream count doubles from 32, then bisects, until a trial is not
sustained. ``scaling`` is N workers' largest sustained count over one
process's. The feeder and the sink share the machine with the server
(the sink is a thread here, the feeder its own process), so on a machine
with N cores the workers compete with them: the figure is what this
machine does, not N.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

from ..errors import BenchmarkError
from .live import _TEXT, _child_env, _interrupt, _UdpCounter, _wait_for_url

__all__ = ["run_workers_benchmark"]

#: A trial keeps up when the sink received at least this share of the frames due ...
_DELIVERED = 0.95
#: ... and no server process was busy more than this share of a core.
_MAX_UTILISATION = 0.9
_WARM_UP_S = 1.0


def _cpu_seconds(pid: int) -> float:
    """User plus system CPU seconds of one process (Linux /proc; nan elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as stat:
            fields = stat.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return math.nan


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children", encoding="ascii") as children:
            return [int(p) for p in children.read().split()]
    except (OSError, ValueError):
        return []


def _trial(workers: int, n_streams: int, *, seconds: float, fps: float, lookahead: float, sink: _UdpCounter) -> dict:
    names = [f"s{i}" for i in range(n_streams)]
    config = {
        "fps": fps, "lookahead": lookahead,
        "streams": [{"name": n, "outputs": ["ws", {"type": "vmc", "port": sink.port}]} for n in names],
        # the feeder speaks for every stream of a worker over one connection
        "limits": {"max_clients": 8, "events_per_second": 1e6, "messages_per_second": 1e5, "max_events": 4096},
    }  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="dam-live-bench-") as folder:
        path = Path(folder) / "streams.json"
        path.write_text(json.dumps(config))
        command = [sys.executable, "-m", "dam_live", "serve", "--config", str(path), "--ws", "127.0.0.1:0"]
        if workers > 1:
            command += ["--workers", str(workers)]
        server = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True, env=_child_env())
        try:
            port = int(_wait_for_url(server, 180).rstrip("/").rsplit(":", 1)[1])
            groups = [names[w::workers] for w in range(workers)]
            job = {"port": port, "groups": groups, "seconds": seconds, "warm_up": _WARM_UP_S}
            feeder = subprocess.Popen(
                [sys.executable, "-c", "from dam_live.bench.workers import _feeder_main; _feeder_main()",
                 json.dumps(job)], stdout=subprocess.PIPE, text=True, env=_child_env(),
            )  # fmt: skip
            try:
                started = json.loads(feeder.stdout.readline() or "{}")
                if started.get("event") != "measuring":
                    raise BenchmarkError(f"the benchmark's feeder failed: {started}")
                pids = [server.pid, *_children(server.pid)]
                before = ([_cpu_seconds(p) for p in pids], time.perf_counter(), sink.datagrams)
                done = json.loads(feeder.stdout.readline() or "{}")
                after = ([_cpu_seconds(p) for p in pids], time.perf_counter(), sink.datagrams)
                if done.get("event") != "done":
                    raise BenchmarkError(f"the benchmark's feeder failed: {done}")
            finally:
                feeder.kill()
                feeder.wait()
        finally:
            _interrupt(server, 30)
    wall = after[1] - before[1]
    cpu = [(b - a) / wall for a, b in zip(before[0], after[0])]
    delivered = (after[2] - before[2]) / (n_streams * fps * wall)
    busiest = max(cpu[1:] if workers > 1 else cpu)
    return {
        "streams": n_streams,
        "delivered": delivered,
        "cpu_per_process": cpu,
        "cpu_total": sum(c for c in cpu if math.isfinite(c)),
        "ws_messages_received": done["received"],
        "sustained": delivered >= _DELIVERED and not busiest > _MAX_UTILISATION,
    }


def _search(workers: int, *, seconds: float, fps: float, lookahead: float, max_streams: int, sink, progress) -> dict:
    trials: list = []

    def sustained(n: int) -> bool:
        if progress:
            progress(f"workers {workers}: {n} streams x {fps:g} fps for {seconds:g} s")
        trial = _trial(workers, n, seconds=seconds, fps=fps, lookahead=lookahead, sink=sink)
        trial["workers"] = workers
        trials.append(trial)
        return trial["sustained"]

    good, bad, n = 0, None, 32
    while n <= max_streams:
        if not sustained(n):
            bad = n
            break
        good, n = n, 2 * n
    steps = 0
    while bad is not None and bad - good > max(8, good // 8) and steps < 3:
        mid = (good + bad) // 2
        if sustained(mid):
            good = mid
        else:
            bad = mid
        steps += 1
    return {"max_sustained_streams": good, "first_failed_streams": bad, "trials": trials}


def run_workers_benchmark(
    *,
    workers: int = 2,
    quick: bool = False,
    seconds: float | None = None,
    fps: float = 60.0,
    lookahead: float = 0.1,
    max_streams: int = 8192,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Largest sustained stream count of ``serve --workers N`` and of one process.

    Parameters
    ----------
    workers : int, default 2
    quick : bool, default False
        2 s trials instead of 5 s, at most 256 streams.
    seconds : float, optional
        Seconds per trial (after a second of warm-up).
    fps, lookahead : float
    max_streams : int, default 8192
    progress : callable, optional

    Returns
    -------
    dict
        ``one_process`` and ``workers`` (each ``max_sustained_streams`` and
        its trials), ``scaling`` (their ratio) and ``machine``.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 2:
        raise BenchmarkError(f"--workers for the benchmark must be 2 or more, got {workers!r}")
    seconds = seconds if seconds is not None else (2.0 if quick else 5.0)
    if quick:
        max_streams = min(max_streams, 256)
    sink = _UdpCounter()
    try:
        kwargs = dict(seconds=seconds, fps=fps, lookahead=lookahead, max_streams=max_streams, sink=sink,
                      progress=progress)
        one = _search(1, **kwargs)
        many = _search(workers, **kwargs)
    finally:
        sink.close()
    base = one["max_sustained_streams"]
    return {
        "summary": {
            "one_process_streams": base,
            f"{workers}_workers_streams": many["max_sustained_streams"],
            "scaling": many["max_sustained_streams"] / base if base else math.nan,
        },
        "one_process": one,
        "workers": many,
        "n_workers": workers,
        "trial_seconds": seconds,
        "machine": {"cpus": os.cpu_count()},
    }


# -- the feeder (a child process) ----------------------------------------------------------
def _feeder_main() -> None:
    """Keep every stream speaking over one connection per worker and read the
    frames; JSON lines on stdout: ``measuring`` after the warm-up, then
    ``done`` with the messages received."""
    import asyncio

    job = json.loads(sys.argv[1])
    try:
        received = asyncio.run(_feed(job))
        print(json.dumps({"event": "done", "received": received}), flush=True)
    except Exception as error:  # reported to the parent
        print(json.dumps({"event": "error", "error": f"{type(error).__name__}: {error}"}), flush=True)


async def _feed(job: dict) -> int:
    import asyncio

    from websockets.asyncio.client import connect

    from ..model import load_default_model
    from ..sources.text import text_to_events

    events = text_to_events(_TEXT, load_default_model(), start=0.0)
    span = events[-1].end + 0.1
    words = [{"phoneme": e.phoneme, "start": e.start, "end": e.end} for e in events]
    state = {"received": 0, "counting": False}

    async def worker(port: int, names: list[str], stop: asyncio.Event) -> None:
        async with connect(f"ws://127.0.0.1:{port}/?stream={names[0]}", max_size=None) as ws:
            began = time.monotonic()
            queued = 0
            for name in names:
                await ws.send(json.dumps({"type": "utterance", "stream": name, "start": "now"}))

            async def read() -> None:
                async for _ in ws:
                    if state["counting"]:
                        state["received"] += 1

            reader = asyncio.ensure_future(read())
            try:
                while not stop.is_set():
                    if time.monotonic() - began + 1.5 > queued * span:  # keep 1.5 s queued
                        shift = queued * span
                        batch = [dict(w, start=w["start"] + shift, end=w["end"] + shift) for w in words]
                        for name in names:
                            await ws.send(json.dumps({"type": "phonemes", "stream": name, "phonemes": batch}))
                        queued += 1
                    await asyncio.sleep(0.1)
            finally:
                reader.cancel()

    stop = asyncio.Event()
    tasks = [asyncio.ensure_future(worker(job["port"], names, stop)) for names in job["groups"]]
    await asyncio.sleep(job["warm_up"])
    for task in tasks:
        if task.done():
            task.result()  # raises what failed
    state["counting"] = True
    print(json.dumps({"event": "measuring"}), flush=True)
    await asyncio.sleep(job["seconds"])
    state["counting"] = False
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    return state["received"]
