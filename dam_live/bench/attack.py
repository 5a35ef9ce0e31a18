"""A good client's frames while others attack the server: ``dam-live bench --attack``.

``dam-live serve`` runs as its own process (WebSocket on loopback, a token).
A good client, authenticated, speaks a short word every 1.5 s and notes when
each frame arrives; attackers, in another process, attack within the
documented limits, one kind per phase, each attacker from its own loopback
address (127.0.0.10 and up: budgets are per address, and attackers on other
hosts have addresses of their own):

``none``
    the baseline, measured in the same run;
``big_batches``
    4 connections sending 512-event batches at 100 messages/s each, to
    their own stream;
``pings``
    4 connections sending 200 small messages/s each (over the message limit);
``nested_json``
    4 connections sending ``"[" * 30000 + "]" * 30000`` at 50 messages/s;
``squatters``
    16 sockets connecting without a token and holding on until they are
    closed, reconnecting at once.

Per phase: the good client's largest and p99 gap between frames (ms), the
frames received, and the words it said that never moved the mouth (a word
is shown when a frame within 0.6 s after it has JawOpen above the rest
pose by 0.1). The goal of the hardening issue: the largest gap under 50 ms
and no lost word under every attack.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np

from .live import _interrupt, _wait_for_url

__all__ = ["ATTACKS", "measure_attacks"]

#: Attack phases, in order ("none" is the baseline).
ATTACKS = ("none", "big_batches", "pings", "nested_json", "squatters")
_TOKEN = "bench-attack-token"
_WORD = [("M", 0.0, 0.08), ("AA", 0.08, 0.3), ("P", 0.3, 0.38), ("sil", 0.38, 0.9)]


def _batch_text(n: int, t0: float) -> str:
    events = [{"phoneme": "AA" if i % 2 else "M", "start": t0 + 0.01 * i, "end": t0 + 0.01 * i + 0.01} for i in range(n)]
    return json.dumps({"type": "phonemes", "stream": "noise", "phonemes": events})


async def _attacker(url: str, kind: str, seconds: float) -> None:
    from websockets.asyncio.client import connect

    end = time.monotonic() + seconds

    async def one(index: int) -> None:
        while time.monotonic() < end:
            try:
                # Each attacker from its own loopback address, as attackers on other hosts would be.
                local = {"local_addr": (f"127.0.0.{10 + index}", 0)}
                if kind == "squatters":
                    async with connect(url, open_timeout=2, **local) as ws:  # no token: owes a hello it never sends
                        await asyncio.wait_for(ws.wait_closed(), max(0.01, end - time.monotonic()))
                    continue
                async with connect(url + f"?token={_TOKEN}", open_timeout=2, max_queue=4, **local) as ws:
                    rate = {"big_batches": 100.0, "pings": 200.0, "nested_json": 50.0}[kind]
                    big = _batch_text(512, 100.0 + index)
                    nested = "[" * 30000 + "]" * 30000
                    k = 0
                    while time.monotonic() < end:
                        text = big if kind == "big_batches" else nested if kind == "nested_json" else '{"type":"ping"}'
                        await ws.send(text)
                        k += 1
                        await asyncio.sleep(1.0 / rate)
            except Exception:  # refused, closed, rate limited: an attacker just tries again
                await asyncio.sleep(0.05)

    count = 16 if kind == "squatters" else 4
    await asyncio.gather(*(one(i) for i in range(count)))


def _attacker_main(url: str, kind: str, seconds: float) -> None:
    asyncio.run(_attacker(url, kind, seconds))


async def _good_client(url: str, seconds: float, rest: float) -> dict[str, Any]:
    from websockets.asyncio.client import connect

    arrivals: list[float] = []
    frames: list[tuple[float, float]] = []  # (frame time, JawOpen)
    words: list[float] = []  # stream-clock starts of the words said
    clock_reply: asyncio.Queue = asyncio.Queue()
    async with connect(url + f"?token={_TOKEN}", open_timeout=5) as ws:
        async def receive() -> None:
            while True:
                message = json.loads(await ws.recv())
                if message.get("type") == "frame":
                    arrivals.append(time.monotonic())
                    frames.append((message["t"], message["weights"].get("JawOpen", 0.0)))
                elif message.get("type") == "ack" and message.get("of") == "ping":
                    clock_reply.put_nowait(message["t"])

        reader = asyncio.ensure_future(receive())
        end = time.monotonic() + seconds
        next_word = time.monotonic() + 0.3
        while time.monotonic() < end:
            if time.monotonic() >= next_word:
                next_word += 1.5
                await ws.send(json.dumps({"type": "ping", "id": "clock"}))  # the stream time now
                try:
                    now = await asyncio.wait_for(clock_reply.get(), 1.0)
                except TimeoutError:
                    words.append(float("nan"))  # no answer in time: a word the client could not say
                    continue
                start = now + 0.25
                await ws.send(json.dumps({"type": "phonemes", "phonemes": [
                    {"phoneme": p, "start": start + a, "end": start + b} for p, a, b in _WORD]}))  # fmt: skip
                words.append(start)
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.7)  # the last word's frames
        reader.cancel()
    gaps = np.diff(np.asarray(arrivals)) * 1e3 if len(arrivals) > 1 else np.zeros(1)
    times = np.array([t for t, _ in frames]) if frames else np.zeros(0)
    jaws = np.array([j for _, j in frames]) if frames else np.zeros(0)
    lost = 0
    for start in words:
        shown = (times >= start) & (times <= start + 0.6) if start == start else np.zeros(times.size, bool)
        if not shown.any() or jaws[shown].max() < rest + 0.1:
            lost += 1
    return {
        "frames": len(arrivals),
        "largest_gap_ms": round(float(gaps.max()), 1),
        "gap_p99_ms": round(float(np.percentile(gaps, 99)), 1),
        "words": len(words),
        "lost_words": lost,
    }


def measure_attacks(*, quick: bool = False, progress=None) -> dict[str, Any]:
    """Run every attack phase against a fresh ``dam-live serve``; the good client's figures per phase."""
    from ..model import load_default_model

    say = progress or (lambda message: None)
    model = load_default_model()
    rest = float(model.rest_pose[model.channels.index("JawOpen")])
    seconds = 3.0 if quick else 8.0
    env = dict(os.environ, DAM_LIVE_TOKEN=_TOKEN)
    # Two streams: the good client's ("main", the default) and the attackers' own
    # ("noise"): the attack is on the server's time, not on another client's stream.
    import tempfile

    folder = tempfile.mkdtemp(prefix="dam_live_attack_")
    config = os.path.join(folder, "serve.json")
    with open(config, "w", encoding="utf-8") as handle:
        json.dump({"ws": "127.0.0.1:0", "lookahead": 0.1,
                   "streams": [{"name": "main", "outputs": [{"type": "ws"}]}, {"name": "noise"}]}, handle)
    proc = subprocess.Popen(
        [sys.executable, "-m", "dam_live", "serve", "--config", config],
        env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        url = _wait_for_url(proc)
        results: dict[str, Any] = {"seconds_per_phase": seconds}
        context = multiprocessing.get_context("spawn")
        for kind in ATTACKS:
            say(f"attack: {kind} for {seconds:g} s")
            attacker = None
            if kind != "none":
                attacker = context.Process(target=_attacker_main, args=(url, kind, seconds + 0.5), daemon=True)
                attacker.start()
                time.sleep(0.3)  # the attack is under way before the good client speaks
            results[kind] = asyncio.run(_good_client(url, seconds, rest))
            if attacker is not None:
                attacker.join(seconds + 5)
                if attacker.is_alive():
                    attacker.terminate()
            time.sleep(0.5)  # the server's budgets refill between phases
        worst = max(results[k]["largest_gap_ms"] for k in ATTACKS if k != "none")
        results["summary"] = {
            "baseline_largest_gap_ms": results["none"]["largest_gap_ms"],
            "worst_largest_gap_ms_under_attack": worst,
            "worst_to_baseline": round(worst / max(results["none"]["largest_gap_ms"], 1e-3), 2),
            "lost_words_under_attack": sum(results[k]["lost_words"] for k in ATTACKS if k != "none"),
        }
        return results
    finally:
        # SIGINT stops at once; SIGTERM would drain, waiting for the attackers' far-ahead events.
        _interrupt(proc, 10)
