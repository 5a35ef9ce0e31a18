"""deploy/: the HAProxy configuration in front of two real replicas on loopback, and the
Kubernetes manifests' shape (no cluster here)."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from procs import ROOT, read_stderr_until, start_dam_live
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from dam_live.live.config import DEFAULT_DRAIN_TIMEOUT
from dam_live.model import load_default_model

DEPLOY = ROOT / "deploy"
STREAMS = [f"avatar{i}" for i in range(8)]
WORD = [{"phoneme": "M", "start": 0.1, "end": 0.18}, {"phoneme": "AA", "start": 0.18, "end": 0.9},
        {"phoneme": "P", "start": 0.9, "end": 1.0}]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_replica(tmp_path: Path, name: str) -> tuple[subprocess.Popen, int]:
    config = {"fps": 60, "ws": "127.0.0.1:0", "streams": [{"name": s, "outputs": ["ws"]} for s in STREAMS],
              "limits": {"max_clients": 32}}
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(config))
    proc = start_dam_live("serve", "--config", str(path), "--instance", name, "--drain-timeout", "10")
    match, _ = read_stderr_until(proc, r"ws ws://127\.0\.0\.1:(\d+)/")
    return proc, int(match.group(1))


async def _welcome(client) -> dict:
    while True:
        message = json.loads(await asyncio.wait_for(client.recv(), 5))
        if message["type"] == "welcome":
            return message


async def _connect_until_welcomed(url: str, deadline: float):
    """Connect as the browser client does: again after a short wait until a server takes it."""
    while True:
        try:
            client = await connect(url)
            return client, await _welcome(client)
        except (OSError, InvalidStatus, ConnectionClosed, asyncio.TimeoutError):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.25)


def _jaw_of(message: dict, stream: str) -> float | None:
    if message["type"] == "frames":
        for frame in message["frames"]:
            if frame["stream"] == stream:
                return frame["weights"]["JawOpen"]
    return None


async def _say(client, stream: str) -> None:
    """Say the word and wait for the server's ack: the server has it."""
    await client.send(json.dumps({"type": "utterance", "start": "now"}))
    await client.send(json.dumps({"type": "phonemes", "id": "w", "phonemes": WORD}))
    while True:
        message = json.loads(await asyncio.wait_for(client.recv(), 5))
        if message["type"] == "ack" and message.get("id") == "w":
            assert message["accepted"] == len(WORD), message
            return


@pytest.mark.slow  # three subprocesses
@pytest.mark.network
@pytest.mark.timeout(120)
def test_haproxy_keeps_each_stream_on_one_replica_and_a_drained_replica_s_clients_move_to_the_other(tmp_path):
    haproxy = shutil.which("haproxy")
    if haproxy is None:
        pytest.skip("haproxy is not installed (apt install haproxy; .ci/setup installs it)")
    replicas = {}
    balancer = None
    try:
        for name in ("a", "b"):
            replicas[name] = _start_replica(tmp_path, name)
        listen = _free_port()
        env = dict(os.environ, DAM_LIVE_LISTEN=f"127.0.0.1:{listen}",
                   DAM_LIVE_REPLICA_1=f"127.0.0.1:{replicas['a'][1]}",
                   DAM_LIVE_REPLICA_2=f"127.0.0.1:{replicas['b'][1]}")
        # deploy/haproxy.cfg as shipped; -db: stay in the foreground
        balancer = subprocess.Popen([haproxy, "-db", "-f", str(DEPLOY / "haproxy.cfg")], env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        url = f"ws://127.0.0.1:{listen}/"
        rest = load_default_model().rest_pose[load_default_model().channels.index("JawOpen")]

        async def scenario():
            deadline = time.monotonic() + 10
            # sticky: every connection for one stream reaches the same replica
            served = {}
            for stream in STREAMS:
                seen = set()
                for _ in range(3):
                    client, hello = await _connect_until_welcomed(f"{url}?stream={stream}", deadline)
                    seen.add(hello["server"])
                    await client.close()
                served[stream] = seen
            # a client of replica a is saying a word when a is sent SIGTERM
            stream = next(s for s, seen in served.items() if seen == {"a"})
            client, hello = await _connect_until_welcomed(f"{url}?stream={stream}", time.monotonic() + 5)
            await _say(client, stream)  # acked: the replica has the word when SIGTERM comes
            said_at = time.monotonic()
            replicas["a"][0].send_signal(signal.SIGTERM)
            before = []
            try:
                while True:
                    jaw = _jaw_of(json.loads(await asyncio.wait_for(client.recv(), 5)), stream)
                    if jaw is not None:
                        before.append(jaw)
            except ConnectionClosed:
                pass
            closed = (client.close_code, time.monotonic() - said_at)
            # it reconnects at once, through the balancer, and lands on b, where it speaks again
            client, hello = await _connect_until_welcomed(f"{url}?stream={stream}", time.monotonic() + 10)
            await _say(client, stream)
            after, end = [], time.monotonic() + 1.5
            while time.monotonic() < end:
                jaw = _jaw_of(json.loads(await asyncio.wait_for(client.recv(), 5)), stream)
                if jaw is not None:
                    after.append(jaw)
            await client.close()
            return served, closed, before, hello["server"], after

        served, (code, closed_after), before, moved_to, after = asyncio.run(scenario())
        status = replicas["a"][0].wait(timeout=15)
        err = replicas["a"][0].stderr.read().decode("utf-8", "replace")
    finally:
        for proc, _ in replicas.values():
            if proc.poll() is None:
                proc.kill()
        if balancer is not None:
            balancer.kill()
            balancer.wait()
    assert all(len(seen) == 1 for seen in served.values()), served
    assert {next(iter(seen)) for seen in served.values()} == {"a", "b"}  # and both replicas take streams
    # the drain let the word finish (1 s of speech shown 0.1 s late) before telling the client to go
    assert code == 1012
    assert 1.0 <= closed_after < DEFAULT_DRAIN_TIMEOUT
    assert max(before) > rest + 0.15 and before[-1] == pytest.approx(rest, abs=0.05)
    assert status == 0 and "drained" in err
    assert moved_to == "b" and max(after) > rest + 0.15  # animating again on the other replica


def test_the_kubernetes_manifests_probe_the_replica_and_outlast_its_drain():
    yaml = pytest.importorskip("yaml")
    documents = [d for f in sorted((DEPLOY / "kubernetes").glob("*.yaml")) for d in yaml.safe_load_all(f.read_text())]
    kinds = {d["kind"]: d for d in documents}
    assert {"ConfigMap", "Deployment", "Service", "HorizontalPodAutoscaler"} <= set(kinds)
    pod = kinds["Deployment"]["spec"]["template"]["spec"]
    container = pod["containers"][0]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    args = container["args"]
    drain = float(args[args.index("--drain-timeout") + 1])
    assert pod["terminationGracePeriodSeconds"] > drain
    streams = json.loads(kinds["ConfigMap"]["data"]["streams.json"])
    assert streams["ws"].endswith(":8765") and streams["streams"]
    assert kinds["HorizontalPodAutoscaler"]["spec"]["metrics"][0]["resource"]["name"] == "cpu"
    # the config the pods run is one serve accepts
    from dam_live.live.config import config_from_dict

    config_from_dict(dict(streams, token="from-the-secret"))
