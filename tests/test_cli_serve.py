"""``dam-live serve`` as a real subprocess, driven by real clients, stopped by signals."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import time

import numpy as np
import pytest
from peers import VmcReceiver
from procs import read_stderr_until, start_dam_live as start
from websockets.asyncio.client import connect

from dam_live.cli import build_parser
from dam_live.cli.serve import config_from_args
from dam_live.errors import ConfigError
from dam_live.live.clock import ManualClock
from dam_live.live.outputs import VmcOutput, VRChatOutput, WebSocketOutput
from dam_live.live.server import build_server
from dam_live.model import load_default_model

pytestmark = pytest.mark.network


def stop(proc: subprocess.Popen, sig: int) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("the server did not exit after the signal")
    return proc.returncode, err.decode("utf-8", "replace")


WORD = {"type": "phonemes", "id": 1, "phonemes": [
    {"phoneme": "M", "start": 0.1, "end": 0.18}, {"phoneme": "AA", "start": 0.18, "end": 0.4},
    {"phoneme": "P", "start": 0.4, "end": 0.48}]}


async def speak_and_collect(url: str, *, stream: str | None = None, seconds: float = 1.2) -> tuple[list[dict], list[dict]]:
    frames, replies = [], []
    async with connect(url) as client:
        utterance = {"type": "utterance", "start": "now"}
        word = dict(WORD)
        if stream:
            utterance["stream"] = word["stream"] = stream
        await client.send(json.dumps(utterance))
        await client.send(json.dumps(word))
        await client.send("{garbage")  # the server answers and carries on
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            message = json.loads(await asyncio.wait_for(client.recv(), 5))
            (frames if message["type"] in ("frame", "frames") else replies).append(message)
    return frames, replies


@pytest.mark.slow  # a subprocess
def test_serve_on_an_ephemeral_port_then_sigint():
    vmc = VmcReceiver()
    proc = start("serve", "--ws", "127.0.0.1:0", "--vmc", f"127.0.0.1:{vmc.port}", "--lookahead", "0.05")
    try:
        match, _ = read_stderr_until(proc, r"ws ws://127\.0\.0\.1:(\d+)/")
        url = f"ws://127.0.0.1:{match.group(1)}/"
        frames, replies = asyncio.run(speak_and_collect(url))
        code, err = stop(proc, signal.SIGINT)
    finally:
        vmc.close()
        if proc.poll() is None:
            proc.kill()
    assert code == 0, err
    assert "stopped" in err
    kinds = [(r["type"], r.get("of") or r.get("code")) for r in replies]
    assert ("ack", "utterance") in kinds and ("ack", "phonemes") in kinds and ("error", "bad_json") in kinds
    jaws = [f["weights"]["JawOpen"] for f in frames]
    model = load_default_model()
    rest = model.rest_pose[model.channels.index("JawOpen")]
    assert len(frames) > 10 and max(jaws) > 0.3 and abs(jaws[-1] - rest) < 1e-3  # spoke, then back at rest
    assert max(vmc.values["JawOpen"]) > 0.3


@pytest.mark.slow  # a subprocess
def test_serve_with_a_config_of_two_streams_then_sigterm(tmp_path):
    config = {
        "fps": 30,
        "ws": "127.0.0.1:0",
        "streams": [
            {"name": "alice", "outputs": ["ws"]},
            {"name": "bob", "retarget": "vrm1", "offset": 0.02, "outputs": [{"type": "ws"}]},
        ],
    }
    path = tmp_path / "avatars.json"
    path.write_text(json.dumps(config))
    proc = start("serve", "--config", str(path))
    try:
        match, _ = read_stderr_until(proc, r"ws ws://127\.0\.0\.1:(\d+)/.*streams: alice, bob.*30 fps")
        frames, _ = asyncio.run(speak_and_collect(f"ws://127.0.0.1:{match.group(1)}/", stream="bob"))
        code, err = stop(proc, signal.SIGTERM)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 0, err
    assert frames and all(f["type"] == "frames" for f in frames)
    by_stream = {name: [next(x for x in f["frames"] if x["stream"] == name)["weights"] for f in frames] for name in ("alice", "bob")}
    assert set(by_stream["bob"][0]) == {"aa", "ih", "ou", "ee", "oh"}
    assert max(w["aa"] for w in by_stream["bob"]) > 0.2
    model = load_default_model()
    rest = model.rest_pose[model.channels.index("JawOpen")]
    assert all(w["JawOpen"] == pytest.approx(rest, abs=1e-4) for w in by_stream["alice"])  # alice said nothing


@pytest.mark.slow  # a subprocess
def test_serve_stdin_replies_on_stdout():
    lines = "\n".join([
        '{"type":"ping","id":"hello"}',
        '{"phoneme":"AA","start":0.2,"end":0.4,"id":2}',
        "not json at all",
        '{"phoneme":"AA","start":0.1,"end":0.3}',
        '{"type":"stats","id":"s"}',
    ]) + "\n"
    proc = start("serve", "--stdin", "--duration", "1.5", stdin=subprocess.PIPE)
    out, err = proc.communicate(lines.encode(), timeout=60)
    assert proc.returncode == 0, err.decode()
    replies = [json.loads(line) for line in out.decode().splitlines()]
    assert [(r["type"], r.get("of") or r.get("code")) for r in replies] == [
        ("ack", "ping"), ("ack", "phonemes"), ("error", "bad_json"), ("error", "time_backwards"), ("ack", "stats"),
    ]
    assert replies[0]["id"] == "hello" and replies[0]["streams"] == ["main"]
    assert replies[-1]["stats"]["counters"]["events"] == 1
    assert b"ws://" not in err  # stdin given: no WebSocket server by default


@pytest.mark.slow  # a subprocess
def test_serve_bad_config_is_a_clean_error(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"streams": [{"name": "a", "outputs": [{"type": "smoke-signals"}]}]}')
    proc = start("serve", "--config", str(path))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    assert "dam-live serve: error:" in err.decode() and "smoke-signals" in err.decode()


def test_flags_build_streams_and_outputs():
    def build(args):
        """(config, stream specs, the WebSocket output) as serve makes them (nothing is opened)."""
        config = config_from_args(args)
        server = build_server(config, clock=ManualClock())
        (ws_output,) = server.ws_outputs or [None]
        return config, server.runner.specs, ws_output

    args = build_parser().parse_args([
        "serve", "--ws", ":9999", "--vmc", "127.0.0.1:39540", "--vmc-unbundled", "--vrchat", "localhost",
        "--retarget", "vrm0", "--stream", "avatar", "--events-per-second", "50",
    ])
    config, specs, ws_output = build(args)
    assert config.ws == ("127.0.0.1", 9999) and config.limits["events_per_second"] == 50
    (spec,) = specs
    assert spec.name == "avatar" and spec.retarget == "vrm0"
    kinds = [type(o) for o in spec.outputs]
    assert kinds == [VmcOutput, VRChatOutput, WebSocketOutput]
    assert spec.outputs[0].bundled is False and spec.outputs[1].port == 9000 and spec.outputs[2] is ws_output
    # No input named: a WebSocket server on the default port.
    config, _, _ = build(build_parser().parse_args(["serve"]))
    assert config.ws == ("127.0.0.1", 8765)
    with pytest.raises(ConfigError):
        build(build_parser().parse_args(["serve", "--vmc", "127.0.0.1:0"]))
    with pytest.raises(ConfigError):
        build(build_parser().parse_args(["serve", "--events-per-second", "-1"]))


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--workers", "2"], "at most 1"),  # the default config has one stream
        (["--workers", "0"], "positive whole number"),
        (["--workers", "2", "--stdin"], "cannot split stdin"),
        (["--workers", "2", "--osc-in", "127.0.0.1:0"], "cannot split OSC"),
    ],
)
def test_workers_that_cannot_work_are_refused_before_anything_starts(flags, message):
    from dam_live.cli.serve import run

    with pytest.raises(ConfigError, match=message):
        run(build_parser().parse_args(["serve", "--ws", "127.0.0.1:0", *flags]))


def test_an_empty_token_is_an_error_not_no_authentication(monkeypatch):
    args = build_parser().parse_args(["serve", "--token", ""])
    with pytest.raises(ConfigError, match="--token is empty"):
        config_from_args(args)
    monkeypatch.setenv("DAM_LIVE_TOKEN", "")
    with pytest.raises(ConfigError, match="DAM_LIVE_TOKEN is set but empty"):
        config_from_args(build_parser().parse_args(["serve"]))
    monkeypatch.setenv("DAM_LIVE_TOKEN", "s3cret")
    assert config_from_args(build_parser().parse_args(["serve"])).token == "s3cret"
    assert config_from_args(build_parser().parse_args(["serve", "--token", "other"])).token == "other"


@pytest.mark.slow  # a subprocess
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_stdin_stops_cleanly_on_a_signal_while_stdin_is_open(sig):
    # It aborted before ("Fatal Python error: _enter_buffered_busy"): the reader thread sat
    # inside stdin's buffered reader when the interpreter shut down.
    proc = start("serve", "--stdin", "--ws", "127.0.0.1:0", stdin=subprocess.PIPE)
    try:
        read_stderr_until(proc, r"dam-live serve: listening on")
        proc.stdin.write(b'{"type": "phonemes", "phonemes": [{"phoneme": "AA", "start": 0.1, "end": 0.3}]}\n')
        proc.stdin.flush()  # and the pipe stays open: no communicate(), which would close it
        time.sleep(0.3)
        proc.send_signal(sig)
        try:
            code = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise AssertionError("the server did not exit after the signal") from None
        err = proc.stderr.read().decode("utf-8", "replace")
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdin.close()
    assert code == 0, err
    assert "Fatal Python error" not in err and "Traceback" not in err


@pytest.mark.slow  # a subprocess
@pytest.mark.data
def test_serve_recognises_audio_sent_as_pcm_over_the_websocket(grid_dir):
    import base64

    from dam_live.io.wav import read_wav

    samples, rate = read_wav(grid_dir / "bbaf3s.wav")
    pcm = np.clip(np.rint(samples * 32768), -32768, 32767).astype("<i2")
    proc = start("serve", "--ws", "127.0.0.1:0", "--model", "audio")

    async def talk(url):
        frames, acks = [], []
        async with connect(url) as client:
            async def receive():
                while True:
                    message = json.loads(await client.recv())
                    (frames if message["type"] == "frame" else acks).append(message)

            reader = asyncio.ensure_future(receive())
            start_time = time.monotonic()
            for k in range(0, pcm.size, 320):  # 20 ms chunks, in real time like a microphone
                await asyncio.sleep(max(0.0, start_time + (k + 320) / rate - time.monotonic()))
                chunk = base64.b64encode(pcm[k : k + 320].tobytes()).decode()
                await client.send(json.dumps({"type": "pcm", "rate": rate, "data": chunk, "id": k,
                                              "end": k + 320 >= pcm.size}))  # fmt: skip
            await asyncio.sleep(0.6)
            reader.cancel()
        return frames, acks

    try:
        match, _ = read_stderr_until(proc, r"ws ws://127\.0\.0\.1:(\d+)/")
        frames, acks = asyncio.run(talk(f"ws://127.0.0.1:{match.group(1)}/"))
        code, err = stop(proc, signal.SIGINT)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 0, err
    acks = [a for a in acks if a["type"] not in ("welcome", "channels")]
    assert {(a["type"], a["of"]) for a in acks} == {("ack", "pcm")} and len(acks) == -(-pcm.size // 320)
    assert sum(a["events"] for a in acks) >= 10
    jaw = np.array([f["weights"]["JawOpen"] for f in frames])
    assert len(jaw) > 100 and jaw.max() > 0.15 and jaw[-1] < 0.1
