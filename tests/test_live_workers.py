"""serve --workers: the split and the routing (pure), then real worker
processes behind the parent's port on loopback."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import time

import pytest
from peers import VmcReceiver
from procs import read_stderr_until, start_dam_live
from websockets.asyncio.client import connect

from dam_live.errors import ConfigError
from dam_live.live.config import ServeConfig, StreamConfig
from dam_live.live.workers import WorkerPool, route, split_streams
from dam_live.model import load_default_model

WORD = [{"phoneme": "M", "start": 0.1, "end": 0.18}, {"phoneme": "AA", "start": 0.18, "end": 0.9},
        {"phoneme": "P", "start": 0.9, "end": 1.0}]


def _config(names, **changes) -> ServeConfig:
    config = ServeConfig(streams=[StreamConfig(n) for n in names], ws=("127.0.0.1", 0), token="secret-token",
                         limits={"max_clients": 3})
    for key, value in changes.items():
        setattr(config, key, value)
    return config


def test_streams_go_round_robin_and_each_worker_keeps_the_settings():
    plans = split_streams(_config(["a", "b", "c", "d", "e"], fps=30.0, lookahead=0.2), 2)
    assert [[s.name for s in p.streams] for p in plans] == [["a", "c", "e"], ["b", "d"]]
    for plan in plans:
        assert plan.fps == 30.0 and plan.lookahead == 0.2 and plan.token == "secret-token"
        assert plan.limits == {"max_clients": 3}
        assert plan.ws == ("127.0.0.1", 0) and plan.osc_in is None  # the parent's port is never bound twice


@pytest.mark.parametrize(
    "workers, changes, message",
    [
        (3, {}, "at most 2"),
        (0, {}, "positive whole number"),
        (True, {}, "positive whole number"),
        (2, {"ws": None}, "--ws"),
        (2, {"osc_in": ("127.0.0.1", 9001)}, "OSC input"),
    ],
)
def test_a_split_that_cannot_work_says_why(workers, changes, message):
    with pytest.raises(ConfigError, match=message):
        split_streams(_config(["a", "b"], **changes), workers)


@pytest.mark.parametrize(
    "line, expected",
    [
        (b"GET /?stream=b HTTP/1.1\r", 1),
        (b"GET /?token=x&stream=c HTTP/1.1", 2),
        (b"GET /?stream=nobody HTTP/1.1", 0),  # the first worker answers 404, as one server would
        (b"GET / HTTP/1.1", 0),
        (b"GET /readyz HTTP/1.1", 0),
        (b"\xff\xfe garbage", 0),
        (b"", 0),
    ],
)
def test_a_connection_goes_to_the_worker_of_the_stream_its_url_names(line, expected):
    assert route(line, {"a": 0, "b": 1, "c": 2}) == expected


# -- real workers ------------------------------------------------------------------------
async def _welcome(client) -> dict:
    while True:
        message = json.loads(await asyncio.wait_for(client.recv(), 10))
        if message["type"] == "welcome":
            return message


def _jaw(message: dict, stream: str) -> float | None:
    frames = message.get("frames", [message]) if message["type"] in ("frames", "frame") else []
    for frame in frames:
        if frame.get("stream") == stream:
            return frame["weights"]["JawOpen"]
    return None


@pytest.mark.slow  # three processes
@pytest.mark.network
@pytest.mark.timeout(120)
def test_each_stream_speaks_from_its_worker_and_sigterm_drains_them_all(tmp_path):
    receivers = {name: VmcReceiver() for name in ("a", "b", "c")}
    config = {"fps": 60, "streams": [{"name": n, "outputs": ["ws", {"type": "vmc", "port": r.port}]}
                                     for n, r in receivers.items()]}
    path = tmp_path / "streams.json"
    path.write_text(json.dumps(config))
    proc = start_dam_live("serve", "--config", str(path), "--ws", "127.0.0.1:0", "--workers", "2",
                          "--instance", "box", "--drain-timeout", "5")
    rest = load_default_model().rest_pose[load_default_model().channels.index("JawOpen")]
    try:
        match, _ = read_stderr_until(proc, r"ws ws://127\.0\.0\.1:(\d+)/ \| 2 workers", timeout=90)
        url = f"ws://127.0.0.1:{match.group(1)}/"

        async def scenario():
            servers, jaws = {}, {}
            for name in ("a", "b", "c"):
                async with connect(f"{url}?stream={name}") as client:
                    servers[name] = (await _welcome(client))["server"]
                    # said over the connection, to its stream (the URL's)
                    await client.send(json.dumps({"type": "utterance", "start": "now"}))
                    await client.send(json.dumps({"type": "phonemes", "phonemes": WORD}))
                    seen, end = [], time.monotonic() + 1.5
                    while time.monotonic() < end:
                        jaw = _jaw(json.loads(await asyncio.wait_for(client.recv(), 5)), name)
                        if jaw is not None:
                            seen.append(jaw)
                    jaws[name] = seen
            async with connect(url) as client:  # no stream named: the first stream's worker
                servers[None] = (await _welcome(client))["server"]
                # b is another worker's: the answer says where to connect
                await client.send(json.dumps({"type": "phonemes", "stream": "b", "phonemes": WORD}))
                while (reply := json.loads(await asyncio.wait_for(client.recv(), 5)))["type"] != "error":
                    pass
            return servers, jaws, reply

        servers, jaws, elsewhere = asyncio.run(scenario())
        proc.send_signal(signal.SIGTERM)
        status = proc.wait(timeout=30)
        err = proc.stderr.read().decode("utf-8", "replace")
    finally:
        if proc.poll() is None:
            proc.kill()
        for receiver in receivers.values():
            receiver.close()
    assert servers == {"a": "box/w0", "b": "box/w1", "c": "box/w0", None: "box/w0"}
    assert elsewhere["code"] == "unknown_stream" and "?stream=b" in elsewhere["message"]
    for name, receiver in receivers.items():
        assert max(jaws[name]) > rest + 0.15, name  # the word was shown on the WebSocket ...
        assert max(receiver.values["JawOpen"]) > rest + 0.15, name  # ... and over the stream's VMC
    assert status == 0
    assert "[w0]: drained" in err and "[w1]: drained" in err and '"exit_codes": [0, 0]' in err


def _raw_request(port: int, stream: str) -> bytes:
    return f"GET /?stream={stream} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n".encode()


def _from(host: str, port: int) -> socket.socket:
    """A connection to the parent from another loopback address (127.0.0.0/8 is all loopback)."""
    return socket.create_connection(("127.0.0.1", port), source_address=(host, 0))


async def _answer(sock: socket.socket) -> bytes:
    sock.settimeout(5)
    return await asyncio.to_thread(sock.recv, 200)


@pytest.mark.slow  # two worker processes
@pytest.mark.network
@pytest.mark.timeout(120)
def test_silent_connections_cannot_hold_the_door_and_a_slow_request_line_still_arrives():
    async def scenario():
        pool = WorkerPool(_config(["a", "b"], token=None), workers=2, instance="t", drain_timeout=1.0,
                          head_timeout=0.8, max_pending=3, max_pending_per_address=2)
        await pool.start()
        try:
            port = pool.port
            squatters = [_from("127.0.0.1", port) for _ in range(2)]
            await asyncio.sleep(0.1)
            same_host = _from("127.0.0.1", port)  # a third from one address: no room for it ...
            per_address = await _answer(same_host)
            # ... while another address still gets in: a request line in two parts,
            # routed once it is whole (to b's worker)
            slow = _from("127.0.0.2", port)
            request = _raw_request(port, "b")
            slow.sendall(request[:9])
            await asyncio.sleep(0.1)
            full = await _answer(_from("127.0.0.3", port))  # three waiting: no room at all
            slow.sendall(request[9:] + b"Upgrade: websocket\r\nConnection: Upgrade\r\n"
                         b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
            upgraded = await _answer(slow)
            await asyncio.sleep(1.0)  # the squatters only wait head_timeout
            closed = [await _answer(squatter) for squatter in squatters]
            async with connect(f"{pool.url}?stream=a") as client:
                welcome = await _welcome(client)
            for s in [same_host, slow, *squatters]:
                s.close()
            return per_address, full, upgraded, closed, welcome, pool.stats()
        finally:
            pool.stop()
            await pool.run()
            await pool.close()

    per_address, full, upgraded, closed, welcome, stats = asyncio.run(scenario())
    assert per_address.startswith(b"HTTP/1.1 503") and full.startswith(b"HTTP/1.1 503")
    assert upgraded.startswith(b"HTTP/1.1 101")
    assert closed == [b"", b""]  # closed by the parent
    assert welcome["server"] == "t/w0"
    assert stats["routed"] == [1, 1] and stats["dropped"] == 4  # two turned away, two timed out


@pytest.mark.slow  # two worker processes
@pytest.mark.network
@pytest.mark.timeout(120)
def test_a_worker_that_dies_stops_the_replica_with_status_1():
    async def scenario():
        pool = WorkerPool(_config(["a", "b"], token=None), workers=2, instance="t", drain_timeout=1.0)
        await pool.start()
        try:
            pool.processes[1].kill()
            return await asyncio.wait_for(pool.run(), 30)
        finally:
            await pool.close()

    assert asyncio.run(scenario()) == 1


@pytest.mark.slow  # three processes
@pytest.mark.timeout(120)
def test_a_worker_that_cannot_start_ends_the_command_with_its_error(tmp_path):
    bad = tmp_path / "broken.json"
    bad.write_text("{not json")
    path = tmp_path / "streams.json"
    path.write_text(json.dumps({"streams": [{"name": "a"}, {"name": "b", "model": str(bad)}]}))
    proc = start_dam_live("serve", "--config", str(path), "--ws", "127.0.0.1:0", "--workers", "2")
    try:
        status = proc.wait(timeout=90)
        err = proc.stderr.read().decode("utf-8", "replace")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert status != 0
    assert "[w1]: error:" in err and "broken.json" in err  # the worker's own message, naming the file
    assert "worker 1 did not start" in err and "Traceback" not in err
