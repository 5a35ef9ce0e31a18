"""``dam-live say`` as a real subprocess: WAV out, frames to real WebSocket and VMC peers."""

from __future__ import annotations

import asyncio
import json
import os
import re
import selectors
import subprocess
import sys
import threading
import time
import wave
from pathlib import Path

import pytest

from dam_live.live.espeak import espeak_available

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [
    pytest.mark.network,
    pytest.mark.skipif(not espeak_available(), reason="libespeak-ng is not installed"),
]


def start(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen(
        [sys.executable, "-m", "dam_live", *args],
        cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )


def read_stderr_until(proc: subprocess.Popen, pattern: str, timeout: float = 30.0) -> tuple[re.Match, str]:
    selector = selectors.DefaultSelector()
    selector.register(proc.stderr, selectors.EVENT_READ)
    seen = ""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not selector.select(timeout=0.2):
            if proc.poll() is not None:
                break
            continue
        line = proc.stderr.readline().decode("utf-8", "replace")
        if not line:
            break
        seen += line
        match = re.search(pattern, line)
        if match:
            return match, seen
    proc.kill()
    raise AssertionError(f"no line matching {pattern!r}; stderr so far:\n{seen}")


class VmcReceiver:
    def __init__(self) -> None:
        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import ThreadingOSCUDPServer

        self.values: dict[str, list[float]] = {}
        dispatcher = Dispatcher()
        dispatcher.map("/VMC/Ext/Blend/Val", lambda address, name, value: self.values.setdefault(name, []).append(value))
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
        self.port = self.server.server_address[1]
        threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


async def collect_until_closed(url: str) -> list[dict]:
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    frames = []
    async with connect(url) as client:
        try:
            while True:
                message = json.loads(await asyncio.wait_for(client.recv(), 10))
                if message["type"] == "frame":
                    frames.append(message)
        except ConnectionClosed:
            pass
    return frames


def test_say_writes_a_wav_and_drives_ws_and_vmc_clients(tmp_path):
    wav_path = tmp_path / "out.wav"
    vmc = VmcReceiver()
    proc = start(
        "say", "Hello, my name is map.", "--no-audio", "--wav", str(wav_path),
        "--ws", "127.0.0.1:0", "--wait-client", "20", "--vmc", f"127.0.0.1:{vmc.port}",
    )
    try:
        match, _ = read_stderr_until(proc, r"frames on (ws://127\.0\.0\.1:\d+/)")
        frames = asyncio.run(collect_until_closed(match.group(1)))
        _, err = proc.communicate(timeout=30)
    finally:
        vmc.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err.decode()
    with wave.open(str(wav_path), "rb") as wav:
        assert (wav.getnchannels(), wav.getsampwidth(), wav.getframerate()) == (1, 2, 22050)
        seconds = wav.getnframes() / wav.getframerate()
    assert 0.8 < seconds < 4.0
    jaws = [f["weights"]["JawOpen"] for f in frames]
    assert len(frames) > 10
    assert max(jaws) > 0.3 and jaws[-1] < 0.01  # the jaw moves, then rests
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(seqs)
    assert max(vmc.values["JawOpen"]) > 0.3
    assert "phonemes" in err.decode()


def test_say_without_outputs_shows_frames_on_stdout():
    proc = start("say", "map", "--no-audio")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err.decode()
    lines = out.decode().splitlines()
    assert len(lines) > 5
    assert all("JawOpen" in line for line in lines)
    assert any(" AE " in line for line in lines)
    opened = [float(re.search(r"JawOpen #* *([0-9.]+)", line).group(1)) for line in lines]
    assert max(opened) > 0.3


def test_say_nothing_is_a_clean_error():
    proc = start("say", "   ", "--no-audio")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "dam-live say: error:" in err.decode()
