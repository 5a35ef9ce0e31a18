"""Live transport benchmarks over loopback (figures are printed, never asserted).

:func:`run_live_benchmarks` measures, with a real
:class:`~dam_live.live.server.LiveServer` (made by
:func:`~dam_live.live.server.build_server`, as ``dam-live serve`` makes
it) running in a background thread (its own event loop, the real clock)
and real clients on 127.0.0.1:

latency
    A WebSocket client times, on its side, (a) a phoneme that starts at the
    time the mouth shows now (stream time minus lookahead): from sending it
    to the first frame that differs from the rest pose, i.e. the pipeline
    latency (waiting for the next tick, evaluation, encoding, both socket
    hops; messages are sent at a random phase of the frame period); and
    (b) a phoneme that starts "now" on the stream clock: from
    sending it to the first frame whose time has reached its onset; (b)
    minus the lookahead is what the server adds beyond the configured
    lookahead. ``tick_due_to_client`` is a frame's arrival at the client
    minus its tick's due time: the part that is not waiting for a tick.
    Client and server share one process, so onsets come from the server's
    own clock, exactly.
jitter
    Frame intervals at 60 fps over *jitter_s* seconds: the server's due to
    wire (a tick's payloads handed to the transports minus its due time),
    and arrival intervals at a WebSocket client and at a VMC (UDP) receiver.
streams
    How many 60 fps streams one process sustains with VMC and WebSocket
    output, every stream speaking continuously: the stream count doubles
    (then bisects) until a trial is not sustained. Sustained means one
    core's worth of work: the 95th percentile of a tick's CPU time
    (evaluate, retarget, encode, send, and feeding each stream its
    phonemes) fits in the frame period, and the server's thread (ticks,
    WebSocket writes, the event loop) is busy under 90 % of the wall time.
    CPU time, because on a shared machine wall times mostly measure the
    other processes. A failed trial is repeated once. Each trial also says
    whether this run stayed ``on_schedule`` (wall-clock tick work p95 under
    a period, at most 5 % of ticks handled over half a frame late and 2 %
    skipped), reported as ``max_on_schedule_streams``.
    ``per_stream_ms`` is the slope of median tick CPU work over the stream count
    (least squares over the trials), and ``estimated_streams_at_half_cpu``
    the count whose median work is half a period: an estimate that the
    machine's noise does not move much. ``per_stream_stage_us`` splits that
    slope by stage (the same fit over each stage's median CPU time,
    :attr:`LiveServer.stage_cpu_seconds
    <dam_live.live.server.LiveServer.stage_cpu_seconds>`): ``evaluate``
    (the DAM kernel, speed limit, retarget), ``encode`` (VMC and JSON
    codecs), ``send`` (UDP sends, WebSocket writes); the feeding of
    phonemes is the rest. Each stream is fed as its own
    client (its own phoneme rate limit). The peers of this part (a UDP sink
    for the VMC datagrams and a WebSocket client) run in a child process: in
    the server's process every loopback datagram would wake a receiving
    thread and hand it the GIL. That process imports this module too, so
    the server's (numba) modules are imported inside the functions that
    need them.

``summary`` repeats the headline figures: latency added beyond the
lookahead (p50, p99), frame-interval jitter p99 at the WebSocket and VMC
clients and the server's due to wire p99 (milliseconds), and the streams
sustained.

The latency and jitter clients share the process with the server (Python
threads; the onsets come from the server's own clock), so those figures
are pessimistic for a server running alone.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from websockets.asyncio.client import connect

from ..errors import BenchmarkError
from ..live.clock import MonotonicClock
from ..live.config import OutputConfig, ServeConfig, StreamConfig
from ..wire.messages import PhonemesMessage, UtteranceMessage

__all__ = ["run_live_benchmarks", "main"]

#: A trial sustains its stream count if 95 % of ticks finish their work within a
#: frame period and at most this fraction of ticks is late (over half a period)
#: or skipped. The fraction is loose because a shared machine stalls processes.
_LATE_FRACTION = 0.05
#: ... at most this fraction skipped ...
_SKIP_FRACTION = 0.02
#: A trial sustains its count when the server's thread is busy at most this
#: fraction of the time (and a tick's CPU work p95 fits in a frame).
_MAX_UTILISATION = 0.9

#: Seconds over which the streams of a capacity trial start speaking.
_START_SPREAD = 0.5

#: The stages of a tick, in LiveServer.stage_cpu_seconds order: the model
#: (evaluate, speed limit, retarget), the codecs, the transports.
_STAGES = ("evaluate", "encode", "send")

_TEXT = (
    "The quick brown fox jumps over the lazy dog while five boxing wizards jump quickly, "
    "and a mouth that closes on every p and b and m stays in sync."
)


#: The WebSocket server's limits: a few clients, many messages.
_WS_LIMITS = {"max_clients": 4, "messages_per_second": 1000}


def _config(streams: list, *, fps: float, lookahead: float) -> ServeConfig:
    """A serve config: *streams* of (name, output types in order), the
    WebSocket server on an ephemeral loopback port; ``vmc`` outputs send to
    the port given as ``("vmc", port)``."""

    def output(spec: Any) -> OutputConfig:
        if isinstance(spec, tuple):
            return OutputConfig(spec[0], "127.0.0.1", spec[1])
        return OutputConfig(spec)

    return ServeConfig(
        streams=[StreamConfig(name, outputs=[output(o) for o in outputs]) for name, outputs in streams],
        fps=fps, lookahead=lookahead, ws=("127.0.0.1", 0), limits=dict(_WS_LIMITS),
    )  # fmt: skip


class _ServerThread:
    """The server of a config (:func:`~dam_live.live.server.build_server`), in a thread."""

    def __init__(self, config: Any, *, on_tick: Callable | None = None) -> None:
        self._config = config
        self._on_tick = on_tick
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.server: Any = None
        self.runner: Any = None
        self.clock: Any = None
        self.port = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self.thread = threading.Thread(target=self._main, name="dam-live-bench-server", daemon=True)

    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as error:  # reported to the caller
            self.error = error
            self.ready.set()

    async def _serve(self) -> None:
        from ..live.server import build_server, freeze_heap  # heavy (numba): not in the peer process

        self.clock = MonotonicClock()
        self.loop = asyncio.get_running_loop()
        self.server = build_server(self._config, clock=self.clock, on_tick=self._on_tick)
        self.runner = self.server.runner
        await self.server.start()
        freeze_heap()  # as dam-live serve does
        self.port = self.server.ws.port
        self.ready.set()
        try:
            await self.server.run()
        finally:
            await self.server.close()

    def __enter__(self) -> "_ServerThread":
        self.thread.start()
        self.ready.wait(30)
        if self.error is not None:
            raise self.error
        return self

    def __exit__(self, *exc: object) -> None:
        if self.loop is not None and self.server is not None:
            self.loop.call_soon_threadsafe(self.server.stop)
        self.thread.join(10)


def _percentiles(values: list[float] | np.ndarray, scale: float = 1e3) -> dict[str, float]:
    array = np.asarray(values, dtype=np.float64) * scale
    if array.size == 0:
        return {"n": 0}
    return {
        "n": int(array.size),
        "p50": float(np.percentile(array, 50)),
        "p99": float(np.percentile(array, 99)),
        "max": float(array.max()),
        "mean": float(array.mean()),
    }


class _UdpCounter:
    """Receives datagrams on a loopback port in a thread, timestamping VMC frames."""

    def __init__(self, *, timestamps: bool = False) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.port = self.sock.getsockname()[1]
        self.timestamps = timestamps
        self.arrivals: list[float] = []
        self.datagrams = 0
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        apply_tail = b"/VMC/Ext/Blend/Apply"
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except (socket.timeout, OSError):
                continue
            self.datagrams += 1
            if self.timestamps and apply_tail in data:
                self.arrivals.append(time.perf_counter())

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.sock.close()


def _latency_and_jitter(*, samples: int, jitter_s: float, fps: float, lookahead: float, progress) -> dict:
    from ..model import load_default_model
    from ..sources.text import text_to_events

    model = load_default_model()
    events = text_to_events(_TEXT, model, start=0.0)  # loads the CMU dictionary before the clock runs
    vmc = _UdpCounter(timestamps=True)
    lateness: list[float] = []
    config = _config([("main", ["ws", ("vmc", vmc.port)])], fps=fps, lookahead=lookahead)
    started: dict[str, Any] = {}

    def on_tick(result) -> None:  # after the tick's payloads went to the transports
        if "server" in started:
            lateness.append(started["server"].server.wire_seconds[-1])

    results: dict[str, Any] = {}
    with _ServerThread(config, on_tick=on_tick) as server:
        started["server"] = server
        runner = server.runner
        clock = server.clock  # the server's clock: client and server share this process

        async def client() -> None:
            async with connect(f"ws://127.0.0.1:{server.port}/", max_size=None) as ws:
                # Skip the welcome and channels messages.
                for _ in range(2):
                    await ws.recv()
                jaw = model.channels.index("JawOpen")
                rest_jaw = float(model.rest_pose[jaw])

                rng = np.random.default_rng(1359)
                due_to_client: list[float] = []

                async def sample(onset_shift: float) -> tuple[float, float]:
                    # Wait for the mouth to be at rest, then send at a random
                    # phase of the frame period (right after a frame arrives
                    # would always be the worst case for the tick wait).
                    settle = time.perf_counter() + 0.45
                    while time.perf_counter() < settle:
                        await ws.recv()
                    await asyncio.sleep(float(rng.uniform(0.0, 1.0 / fps)))
                    sent = clock.now()
                    onset = sent - runner.t0 + onset_shift
                    await ws.send(json.dumps({"phoneme": "AA", "start": round(onset, 6), "end": round(onset + 0.15, 6)}))
                    got_first = got_onset = None
                    while got_onset is None:
                        frame = json.loads(await ws.recv())
                        if frame.get("type") != "frame":
                            continue
                        arrived = clock.now()
                        due_to_client.append(arrived - (runner.t0 + frame["seq"] / fps))
                        if got_first is None and frame["weights"]["JawOpen"] > rest_jaw + 1e-4:
                            got_first = arrived
                        if frame["t"] >= onset - 1e-6:
                            got_onset = arrived
                    return (got_first or got_onset) - sent, got_onset - sent

                if progress:
                    progress(f"latency: {2 * samples} phoneme messages")
                # (a) An event that starts at the time the mouth shows now: the
                # next frame must reflect it. This is the pipeline latency.
                pipeline = [(await sample(-lookahead))[0] for _ in range(samples)]
                # (b) An event that starts now on the stream clock: its onset
                # frame leaves lookahead later, plus what the server adds.
                onset_frame = [(await sample(0.0))[1] for _ in range(samples)]
                results["latency_ms"] = {
                    "lookahead_ms": lookahead * 1e3,
                    "message_to_first_reflecting_frame": _percentiles(pipeline),
                    "message_to_onset_frame": _percentiles(onset_frame),
                    "added_beyond_lookahead": _percentiles(np.array(onset_frame) - lookahead),
                    # Without the wait for the next tick (half a period on average):
                    "tick_due_to_client": _percentiles(due_to_client),
                }
                # Jitter: arrival intervals while speaking continuously.
                if progress:
                    progress(f"jitter: {jitter_s:g} s at {fps:g} fps")
                lateness.clear()
                vmc.arrivals.clear()
                skipped_before = runner.clock.skipped
                arrivals: list[float] = []
                start = clock.now() - runner.t0 + 0.2
                span = events[-1].end
                pushed_until = -1.0
                end = time.perf_counter() + jitter_s
                await ws.send(json.dumps({"type": "utterance", "start": round(start, 6)}))
                loop_index = 0
                while time.perf_counter() < end:
                    now_rel = clock.now() - runner.t0 - start
                    if now_rel + 1.0 > pushed_until:  # keep ~1 s of speech queued
                        offset = loop_index * (span + 0.1)
                        batch = [{"phoneme": e.phoneme, "start": round(e.start + offset, 5), "end": round(e.end + offset, 5)}
                                 for e in events]
                        await ws.send(json.dumps({"type": "phonemes", "phonemes": batch}))
                        pushed_until = offset + span
                        loop_index += 1
                    text = await ws.recv()
                    if text.startswith('{"type":"frame"'):
                        arrivals.append(time.perf_counter())
                period = 1.0 / fps
                ws_intervals = np.diff(arrivals)
                vmc_intervals = np.diff(vmc.arrivals) if len(vmc.arrivals) > 1 else np.zeros(0)
                results["jitter"] = {
                    "duration_s": jitter_s,
                    "fps": fps,
                    "server_due_to_wire_ms": _percentiles(lateness),
                    "ws_interval_error_ms": _interval_stats(ws_intervals, period),
                    "vmc_interval_error_ms": _interval_stats(vmc_intervals, period),
                    "skipped_ticks": runner.clock.skipped - skipped_before,
                }

        asyncio.run(client())
    vmc.close()
    return results


def _interval_stats(intervals: np.ndarray, period: float) -> dict[str, float]:
    if intervals.size == 0:
        return {"n": 0}
    error = (intervals - period) * 1e3
    return {
        "n": int(intervals.size),
        "mean_interval_ms": float(intervals.mean() * 1e3),
        "std_ms": float(error.std()),
        "p1": float(np.percentile(error, 1)),
        "p99": float(np.percentile(error, 99)),
        "max_abs": float(np.abs(error).max()),
    }


def _peer_main() -> None:
    """Child process of the streams trials: a UDP sink and, per trial, a WebSocket client.

    JSON lines: it writes ``{"udp_port"}`` once; then for each job line
    ``{"ws_port", "seconds"}`` on stdin it connects, reads for 0.3 s, writes
    ``{"event": "measuring"}``, counts messages and datagrams for *seconds*
    and writes ``{"event": "done", "received", "datagrams"}``. End of input
    ends it.
    """

    def send(message: dict) -> None:
        sys.stdout.write(json.dumps(message) + "\n")
        sys.stdout.flush()

    sink = _UdpCounter()
    send({"udp_port": sink.port})
    try:
        for line in sys.stdin:
            job = json.loads(line)
            try:
                received, datagrams = asyncio.run(_peer_client(job, send, sink))
                send({"event": "done", "received": received, "datagrams": datagrams})
            except Exception as error:  # reported to the parent
                send({"event": "error", "error": f"{type(error).__name__}: {error}"})
    finally:
        sink.close()


async def _peer_client(job: dict, send: Callable[[dict], None], sink: "_UdpCounter") -> tuple[int, int]:
    received = 0
    async with connect(f"ws://127.0.0.1:{job['ws_port']}/", max_size=None) as ws:
        await ws.recv()  # welcome
        settle = time.perf_counter() + 0.3
        while time.perf_counter() < settle:
            await ws.recv(decode=False)
        datagrams_before = sink.datagrams
        send({"event": "measuring"})
        end = time.perf_counter() + job["seconds"]
        while time.perf_counter() < end:
            await ws.recv(decode=False)  # bytes: no UTF-8 decoding cost in the client
            received += 1
    return received, sink.datagrams - datagrams_before


class _Peers:
    """The child process running :func:`_peer_main` (a plain subprocess:
    multiprocessing's spawn would re-run ``python -m dam_live``)."""

    def __init__(self) -> None:
        env = _child_env()
        self.process = subprocess.Popen(
            [sys.executable, "-c", "from dam_live.bench.live import _peer_main; _peer_main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        self._lines: list[str] = []
        self._arrived = threading.Condition()
        threading.Thread(target=self._read, daemon=True, name="dam-live-bench-peers").start()
        self.udp_port = int(self._receive(60)["udp_port"])

    def _read(self) -> None:
        for line in self.process.stdout:
            with self._arrived:
                self._lines.append(line)
                self._arrived.notify_all()
        with self._arrived:
            self._lines.append("")  # end of output
            self._arrived.notify_all()

    def _receive(self, timeout: float) -> dict:
        with self._arrived:
            if not self._arrived.wait_for(lambda: self._lines, timeout):
                raise BenchmarkError("the benchmark's peer process did not answer")
            line = self._lines.pop(0)
        if not line:
            raise BenchmarkError(f"the benchmark's peer process ended (exit code {self.process.poll()})")
        message = json.loads(line)
        if message.get("event") == "error":
            raise BenchmarkError(f"benchmark peer failed: {message['error']}")
        return message

    def measure(self, ws_port: int, seconds: float, on_start: Callable[[], None]) -> tuple[int, int]:
        """Connect to *ws_port*, call *on_start* when counting starts; (messages, datagrams)."""
        self.process.stdin.write(json.dumps({"ws_port": ws_port, "seconds": seconds}) + "\n")
        self.process.stdin.flush()
        self._receive(30)  # measuring
        on_start()
        done = self._receive(seconds + 30)
        return int(done["received"]), int(done["datagrams"])

    def close(self) -> None:
        try:
            self.process.stdin.close()
            self.process.wait(5)
        except Exception:
            self.process.kill()
            self.process.wait(2)


def _streams_trial(n_streams: int, *, seconds: float, fps: float, lookahead: float, peers: _Peers) -> dict:
    from ..model import load_default_model
    from ..sources.text import text_to_events

    model = load_default_model()
    events = text_to_events(_TEXT, model, start=0.0)
    span = events[-1].end + 0.1
    state: dict[str, Any] = {"loops": [0] * n_streams}
    tick_times: list[float] = []
    names = [f"s{i}" for i in range(n_streams)]
    config = _config([(name, [("vmc", peers.udp_port), "ws"]) for name in names], fps=fps, lookahead=lookahead)

    def on_tick(result) -> None:
        # Each stream is its own client (a TTS bridge per avatar): its own
        # phoneme rate limit.
        runner = server.runner
        t = result.stream_time
        if "start" not in state:
            state["start"] = t + 0.05
            for i, name in enumerate(names):
                # Starts spread over half a second (not all on one frame), so every
                # stream speaks all through the trial, however many there are.
                runner.handle_message(UtteranceMessage(name, state["start"] + _START_SPREAD * (i % 50) / 50),
                                      now=runner.t0 + t, client=name)
        for i, name in enumerate(names):
            queued_until = state["loops"][i] * span
            if t - state["start"] + 1.0 > queued_until:
                offset = queued_until
                batch = tuple(type(e)(e.phoneme, e.start + offset, e.end + offset) for e in events)
                runner.handle_message(PhonemesMessage(name, batch), now=runner.t0 + t, client=name)
                state["loops"][i] += 1

    server = _ServerThread(config, on_tick=on_tick)
    cpu_ticks: list[float] = []
    with server:
        cpu_clock = _thread_cpu_clock(server.thread)

        def begin() -> None:
            state["before"] = server.runner.clock.stats()
            state["cpu"] = (_read_cpu(cpu_clock), time.perf_counter())
            server.server.tick_seconds.clear()
            server.server.tick_cpu_seconds.clear()
            server.server.stage_cpu_seconds.clear()

        received, datagrams = peers.measure(server.port, seconds, begin)
        after = server.runner.clock.stats()
        cpu_end, wall_end = _read_cpu(cpu_clock), time.perf_counter()
        tick_times.extend(list(server.server.tick_seconds))
        cpu_ticks.extend(list(server.server.tick_cpu_seconds))
        stages = np.asarray(list(server.server.stage_cpu_seconds), dtype=np.float64).reshape(-1, len(_STAGES))
        state["clock"] = {k: after[k] - state["before"][k] for k in ("ticks", "skipped", "late")}
        runner = server.runner
    clock = state["clock"]
    total = max(clock["ticks"] + clock["skipped"], 1)
    late_fraction = (clock["late"] + clock["skipped"]) / total
    period_ms = 1e3 / fps
    work_p95 = float(np.percentile(np.asarray(tick_times) * 1e3, 95)) if tick_times else math.nan
    cpu_p95 = float(np.percentile(np.asarray(cpu_ticks) * 1e3, 95)) if cpu_ticks else math.nan
    cpu_start, wall_start = state["cpu"]
    # CPU time of the server's thread (ticks, WebSocket writes, asyncio) per wall second.
    utilisation = (cpu_end - cpu_start) / (wall_end - wall_start) if cpu_clock is not None else math.nan
    return {
        "streams": n_streams,
        "ticks": clock["ticks"],
        "skipped": clock["skipped"],
        "late": clock["late"],
        "late_fraction": late_fraction,
        "ws_messages_received": received,
        "vmc_datagrams_received": datagrams,
        "work_ms": _percentiles(tick_times),
        "work_p95_ms": work_p95,
        "cpu_ms": _percentiles(cpu_ticks),
        "cpu_p95_ms": cpu_p95,
        # Median CPU milliseconds of a tick's stages (LiveServer.stage_cpu_seconds).
        "stage_cpu_ms": {name: float(np.median(stages[:, k]) * 1e3) if len(stages) else math.nan
                         for k, name in enumerate(_STAGES)},
        "server_thread_cpu_utilisation": utilisation,
        "events": runner.counters.get("events", 0),
        # One core's worth: a tick's CPU work fits in its frame and the
        # server's thread (everything it does) is busy under 90 % of the time.
        "sustained": bool(cpu_ticks) and cpu_p95 < period_ms and not utilisation > _MAX_UTILISATION,
        # This run on this machine: the work's wall time fitted and frames left on time.
        "on_schedule": bool(tick_times) and work_p95 < period_ms and late_fraction <= _LATE_FRACTION
        and clock["skipped"] <= _SKIP_FRACTION * total,
    }


def _child_env(**extra: str) -> dict:
    """The environment of a benchmark's child process: this checkout's
    dam_live first on the path (it may not be installed), plus *extra*."""
    root = str(Path(__file__).resolve().parents[2])  # the folder holding dam_live
    return dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])), **extra)


def _wait_for_url(proc: subprocess.Popen, timeout: float = 60.0) -> str:
    """The ``ws://127.0.0.1:PORT/`` a ``dam-live serve`` child prints on
    stderr when it listens; then stderr is drained in a thread, so the
    server never blocks on a full pipe."""
    import re

    deadline = time.monotonic() + timeout
    seen = ""
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            if proc.poll() is not None:
                raise BenchmarkError(f"dam-live serve exited: {seen[-500:]}")
            continue
        seen += line
        match = re.search(r"ws (ws://127\.0\.0\.1:\d+/)", line)
        if match:
            threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
            return match.group(1)
    raise BenchmarkError(f"dam-live serve did not start in {timeout:g} s: {seen[-500:]}")


def _interrupt(proc: subprocess.Popen, timeout: float) -> None:
    """Stop a ``dam-live serve`` child with SIGINT (at once: SIGTERM would
    drain), killing it if it has not ended within *timeout* seconds."""
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _thread_cpu_clock(thread: threading.Thread) -> int | None:
    try:
        return time.pthread_getcpuclockid(thread.ident)
    except (AttributeError, OSError, TypeError):  # not on this platform
        return None


def _read_cpu(clock_id: int | None) -> float:
    return time.clock_gettime(clock_id) if clock_id is not None else math.nan


def _trial(n: int, trials: list, **kwargs: Any) -> bool:
    # A shared machine can stall any process for a frame or two: a failed
    # trial is run once more and the better result counts.
    trial = _streams_trial(n, **kwargs)
    trials.append(trial)
    if not trial["sustained"]:
        trial = _streams_trial(n, **kwargs)
        trial["retry"] = True
        trials.append(trial)
    return trial["sustained"]


def _capacity(*, seconds: float, fps: float, lookahead: float, max_streams: int, progress) -> dict:
    peers = _Peers()
    try:
        return _search(seconds=seconds, fps=fps, lookahead=lookahead, max_streams=max_streams,
                       progress=progress, peers=peers)
    finally:
        peers.close()


def _search(*, seconds: float, fps: float, lookahead: float, max_streams: int, progress, peers: _Peers) -> dict:
    trials: list = []
    good, bad = 0, None
    n = 1
    while n <= max_streams:
        if progress:
            progress(f"streams: {n} x {fps:g} fps for {seconds:g} s")
        if not _trial(n, trials, seconds=seconds, fps=fps, lookahead=lookahead, peers=peers):
            bad = n
            break
        good = n
        n = min(2 * n, max_streams) if n < max_streams else max_streams + 1
    # Bisect between the last sustained and the first late count (3 steps at most).
    steps = 0
    while bad is not None and bad - good > max(1, good // 8) and steps < 3:
        mid = (good + bad) // 2
        if progress:
            progress(f"streams: {mid} x {fps:g} fps for {seconds:g} s")
        if _trial(mid, trials, seconds=seconds, fps=fps, lookahead=lookahead, peers=peers):
            good = mid
        else:
            bad = mid
        steps += 1
    counts = np.array([t["streams"] for t in trials], dtype=np.float64)
    medians = np.array([t["cpu_ms"].get("p50", math.nan) for t in trials])
    fit: dict[str, float] = {}
    if len(set(counts.tolist())) >= 2 and np.all(np.isfinite(medians)):
        slope, intercept = np.polyfit(counts, medians, 1)
        fit = {"per_stream_ms": float(slope), "fixed_ms": float(intercept)}
        if slope > 0:
            fit["estimated_streams_at_half_cpu"] = float((0.5e3 / fps - intercept) / slope)
        stage_medians = np.array([[t["stage_cpu_ms"][name] for name in _STAGES] for t in trials])
        if np.all(np.isfinite(stage_medians)):
            # The same slope per stage: where a stream's microseconds go.
            fit["per_stream_stage_us"] = {
                name: float(np.polyfit(counts, stage_medians[:, k], 1)[0] * 1e3) for k, name in enumerate(_STAGES)
            }
    return {
        **fit,
        "max_sustained_streams": good,
        "max_on_schedule_streams": max(
            (t["streams"] for t in trials if t["sustained"] and t["on_schedule"] and t["streams"] <= good), default=0
        ),
        "first_late_streams": bad,
        "limit_reached": bad is None,
        "trial_seconds": seconds,
        "trials": trials,
    }


def run_live_benchmarks(
    *,
    quick: bool = False,
    duration_s: float | None = None,
    latency_samples: int | None = None,
    stream_trial_s: float | None = None,
    max_streams: int = 1024,
    fps: float = 60.0,
    lookahead: float = 0.1,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run the loopback benchmarks and return the figures.

    Parameters
    ----------
    quick : bool, default False
        Short runs: 3 s of jitter, 10 latency samples, 1.5 s stream trials.
    duration_s : float, optional
        Seconds of the jitter measurement (default 60, quick 3).
    latency_samples : int, optional
        Phoneme messages timed (default 40, quick 10).
    stream_trial_s : float, optional
        Seconds per stream-count trial (default 5, quick 1.5).
    max_streams : int, default 1024
    fps : float, default 60
    lookahead : float, default 0.1
        Seconds.
    progress : callable, optional
        Called with a short text before each part.

    Returns
    -------
    dict
        ``summary`` (the headline figures), ``latency_ms`` (p50/p99/max/mean,
        milliseconds), ``jitter`` (interval errors in ms), ``streams``
        (``max_sustained_streams`` and each trial), ``machine`` (CPU count).
    """
    from .. import kernels

    kernels.warm_up()
    jitter_s = duration_s if duration_s is not None else (3.0 if quick else 60.0)
    samples = latency_samples if latency_samples is not None else (10 if quick else 40)
    trial_s = stream_trial_s if stream_trial_s is not None else (1.5 if quick else 5.0)
    results: dict[str, Any] = {"summary": {}, "machine": {"cpus": os.cpu_count()}, "fps": fps, "lookahead_s": lookahead}
    results.update(_latency_and_jitter(samples=samples, jitter_s=jitter_s, fps=fps, lookahead=lookahead, progress=progress))
    results["streams"] = _capacity(seconds=trial_s, fps=fps, lookahead=lookahead, max_streams=max_streams, progress=progress)
    results["summary"] = _summary(results)
    return results


def _summary(results: dict) -> dict:
    """The headline figures (milliseconds; streams)."""
    added = results["latency_ms"]["added_beyond_lookahead"]
    jitter = results["jitter"]
    streams = results["streams"]
    return {
        "added_beyond_lookahead_p50_ms": added.get("p50"),
        "added_beyond_lookahead_p99_ms": added.get("p99"),
        "ws_jitter_p99_ms": jitter["ws_interval_error_ms"].get("p99"),
        "vmc_jitter_p99_ms": jitter["vmc_interval_error_ms"].get("p99"),
        "server_due_to_wire_p99_ms": jitter["server_due_to_wire_ms"].get("p99"),
        "streams_sustained": streams["max_sustained_streams"],
        "streams_on_schedule": streams["max_on_schedule_streams"],
        "streams_limit_reached": streams["limit_reached"],
        "estimated_streams_at_half_cpu": streams.get("estimated_streams_at_half_cpu"),
        "per_stream_us": None if "per_stream_ms" not in streams else streams["per_stream_ms"] * 1e3,
        "per_stream_stage_us": streams.get("per_stream_stage_us"),
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m dam_live.bench.live [--quick] [--duration S] [--json]``."""
    parser = argparse.ArgumentParser(prog="python -m dam_live.bench.live", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--duration", type=float, help="jitter seconds (default 60, quick 3)")
    parser.add_argument("--samples", type=int, help="latency samples")
    parser.add_argument("--trial", type=float, help="seconds per stream-count trial")
    parser.add_argument("--max-streams", type=int, default=1024)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    results = run_live_benchmarks(
        quick=args.quick, duration_s=args.duration, latency_samples=args.samples, stream_trial_s=args.trial,
        max_streams=args.max_streams, progress=lambda m: print(f"bench: {m} ...", file=sys.stderr, flush=True),
    )
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        trials = results["streams"].pop("trials")
        print(json.dumps(results, indent=1))
        print("stream trials:")
        for t in trials:
            print(f"  {t['streams']:5d} streams: ticks {t['ticks']:5d}, skipped {t['skipped']:4d}, late {t['late']:4d}, "
                  f"work p50 {t['work_ms'].get('p50', math.nan):.2f} ms p95 {t['work_p95_ms']:.2f} ms, "
                  f"cpu p50 {t['cpu_ms'].get('p50', math.nan):.2f} ms p95 {t['cpu_p95_ms']:.2f} ms, "
                  f"thread busy {t['server_thread_cpu_utilisation']:.0%}, "
                  f"{'ok' if t['sustained'] else 'LATE'}{'' if t['on_schedule'] else ' (off schedule)'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
