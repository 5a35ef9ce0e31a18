"""WebSocket frame server against real websockets clients on loopback."""

from __future__ import annotations

import asyncio
import json
import socket

import numpy as np
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from dam_live.errors import ConfigError
from dam_live.live.clock import ManualClock
from dam_live.live.websocket import FrameServer
from dam_live.wire.frames import (
    decode_binary_frame,
    decode_channels_message,
    decode_json_frame,
    encode_binary_frame,
    encode_channels_message,
    encode_json_frame,
)

pytestmark = [pytest.mark.network, pytest.mark.timeout(60)]

WAIT = 5.0  # seconds any single wait may take
NAMES = ["JawOpen", "MouthClose", "MouthFunnel"]


def run(coro):
    async def bounded():
        return await asyncio.wait_for(coro, 30)

    return asyncio.run(bounded())


def echo(client_id, text):
    return [json.dumps({"type": "echo", "client": client_id, "text": text})]


async def recv(ws):
    return await asyncio.wait_for(ws.recv(), WAIT)


async def recv_json(ws):
    return json.loads(await recv(ws))


async def welcome(ws):
    message = await recv_json(ws)
    assert message["type"] == "welcome"
    return message


def server(**kwargs):
    kwargs.setdefault("port", 0)
    kwargs.setdefault("ping_interval", None)
    kwargs.setdefault("close_timeout", 1.0)
    return FrameServer(**kwargs)


async def until(predicate, deadline=WAIT):
    end = asyncio.get_running_loop().time() + deadline
    while not predicate():
        if asyncio.get_running_loop().time() > end:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.01)


def test_json_and_binary_frames_reach_clients():
    async def scenario():
        async with server(on_message=echo) as srv:
            assert srv.host == "127.0.0.1"
            srv.set_channels_message(encode_channels_message(NAMES, stream="main"))
            async with connect(srv.url) as js, connect(srv.url + "?format=binary") as bn:
                assert (await welcome(js))["format"] == "json"
                assert (await welcome(bn))["format"] == "binary"
                assert decode_channels_message(await recv(js)) == ("main", tuple(NAMES))
                assert decode_channels_message(await recv(bn))[1] == tuple(NAMES)
                assert srv.formats_in_use() == {"json", "binary"}
                values = np.array([0.5, 0.25, 1.0])
                queued = srv.publish(
                    json_text=encode_json_frame(NAMES, values, stream="main", t=0.5, seq=1),
                    binary=encode_binary_frame(values, t=0.5, seq=1),
                )
                assert queued == 2
                frame = decode_json_frame(await recv(js))
                assert (frame.seq, frame.t, frame.weights) == (
                    1, 0.5, {"JawOpen": 0.5, "MouthClose": 0.25, "MouthFunnel": 1.0},
                )  # fmt: skip
                binary = decode_binary_frame(await recv(bn))
                assert binary.seq == 1 and binary.t == 0.5
                np.testing.assert_array_equal(binary.values, values)
                # a channel change reaches connected clients
                srv.set_channels_message(encode_channels_message(NAMES[:1], stream="main"))
                assert decode_channels_message(await recv(js))[1] == ("JawOpen",)
            await until(lambda: srv.stats()["clients"] == 0)
            stats = srv.stats()
            assert stats["sent"] == 8 and stats["errors"] == 0  # 4 messages to each client

    run(scenario())


def test_hello_switches_format_and_hook_replies():
    async def scenario():
        async with server(on_message=echo) as srv:
            async with connect(srv.url) as ws:
                first = await welcome(ws)
                await ws.send(json.dumps({"type": "hello", "format": "binary"}))
                assert (await recv_json(ws)) == {
                    "type": "welcome", "client": first["client"], "format": "binary",
                }  # fmt: skip
                srv.publish(json_text="{}", binary=encode_binary_frame([0.5], t=0.0, seq=9))
                assert decode_binary_frame(await recv(ws)).seq == 9
                await ws.send('{"type":"say","text":"hi"}')
                reply = await recv_json(ws)
                assert reply == {"type": "echo", "client": first["client"],
                                 "text": '{"type":"say","text":"hi"}'}  # fmt: skip
                assert srv.send_to(first["client"], '{"type":"note"}')
                assert (await recv_json(ws))["type"] == "note"
                assert not srv.send_to(12345, "{}")

    run(scenario())


def test_async_hook():
    async def hook(client_id, text):
        await asyncio.sleep(0.01)
        return [text.upper()]

    async def scenario():
        async with server(on_message=hook) as srv:
            async with connect(srv.url) as ws:
                await welcome(ws)
                await ws.send('{"a":"b"}')
                assert await recv(ws) == '{"A":"B"}'

    run(scenario())


def test_token_in_query_string():
    async def scenario():
        async with server(token="s3cret") as srv:
            with pytest.raises(InvalidStatus) as info:
                async with connect(srv.url + "?token=wrong", open_timeout=WAIT):
                    pass
            assert info.value.response.status_code == 401
            async with connect(srv.url + "?token=s3cret") as ws:
                await welcome(ws)
            assert srv.stats()["rejected"] == 1

    run(scenario())


def test_token_in_hello_message():
    async def scenario():
        async with server(token="s3cret", hello_timeout=0.5) as srv:
            async with connect(srv.url) as ws:
                srv.publish(json_text="{}")  # not authenticated yet: not sent
                await ws.send(json.dumps({"type": "hello", "token": "s3cret", "format": "json"}))
                await welcome(ws)
                srv.publish(json_text='{"type":"frame"}')
                assert (await recv_json(ws))["type"] == "frame"
            async with connect(srv.url) as ws:
                await ws.send(json.dumps({"type": "hello", "token": "nope"}))
                error = await recv_json(ws)
                assert (error["type"], error["code"]) == ("error", "unauthorized")
                await asyncio.wait_for(ws.wait_closed(), WAIT)
                assert ws.close_code == 1008
            async with connect(srv.url) as ws:  # says nothing: timed out
                assert (await recv_json(ws))["code"] == "unauthorized"
                await asyncio.wait_for(ws.wait_closed(), WAIT)
                assert ws.close_code == 1008
            assert srv.stats()["rejected"] == 2

    run(scenario())


def test_malformed_messages_are_answered_and_the_server_survives():
    def fragile(client_id, text):
        if "boom" in text:
            raise RuntimeError("handler bug")
        return echo(client_id, text)

    async def scenario():
        async with server(on_message=fragile, max_message_size=1024) as srv:
            async with connect(srv.url) as ws:
                await welcome(ws)
                cases = [
                    ("{not json", "bad_json"),
                    ("[1, 2]", "bad_message"),
                    (b"\x00\x01", "binary_not_accepted"),
                    ('{"boom": 1}', "internal"),
                    ('{"pad":"' + "x" * 2000 + '"}', "too_large"),
                    ('{"pad":"' + "é" * 600 + '"}', "too_large"),  # 600 chars, 1200 bytes
                ]
                for message, code in cases:
                    await ws.send(message)
                    reply = await recv_json(ws)
                    assert (reply["type"], reply["code"]) == ("error", code), message[:20]
                await ws.send('{"ok": true}')
                assert (await recv_json(ws))["type"] == "echo"
                stats = srv.stats()
                assert stats["errors"] == 6 and stats["inbound_dropped"] == 3
                # far beyond the hard limit: websockets closes with 1009
                await ws.send("x" * 5000)
                with pytest.raises(ConnectionClosed):
                    await recv(ws)
                assert ws.close_code == 1009
            async with connect(srv.url) as ws:  # still serving
                await welcome(ws)
                await ws.send('{"ok": 2}')
                assert (await recv_json(ws))["type"] == "echo"

    run(scenario())


def test_no_hook_means_unsupported():
    async def scenario():
        async with server() as srv:
            async with connect(srv.url) as ws:
                await welcome(ws)
                await ws.send('{"type":"say"}')
                assert (await recv_json(ws))["code"] == "unsupported"

    run(scenario())


def test_max_clients():
    async def scenario():
        async with server(max_clients=2) as srv:
            a = await connect(srv.url)
            b = await connect(srv.url)
            await welcome(a)
            await welcome(b)
            with pytest.raises(InvalidStatus) as info:
                async with connect(srv.url, open_timeout=WAIT):
                    pass
            assert info.value.response.status_code == 503
            assert srv.stats()["rejected"] == 1 and srv.stats()["clients"] == 2
            await a.close()
            await until(lambda: srv.stats()["clients"] == 1)
            async with connect(srv.url) as c:
                await welcome(c)
            await b.close()

    run(scenario())


def test_inbound_rate_limit_with_a_manual_clock():
    clock = ManualClock(0.0)

    async def scenario():
        async with server(on_message=echo, inbound_rate=5.0, inbound_burst=5, clock=clock) as srv:
            async with connect(srv.url) as ws:
                await welcome(ws)
                for k in range(20):
                    await ws.send(json.dumps({"k": k}))
                await until(lambda: srv.stats()["inbound"] == 20)
                clock.advance(1.0)  # refills the bucket
                await ws.send('{"marker": true}')
                replies = []
                while True:
                    reply = await recv_json(ws)
                    replies.append(reply)
                    if reply.get("type") == "echo" and "marker" in reply["text"]:
                        break
            echoes = [r for r in replies if r["type"] == "echo"]
            errors = [r for r in replies if r["type"] == "error"]
            assert [json.loads(r["text"]) for r in echoes[:5]] == [{"k": k} for k in range(5)]
            assert len(echoes) == 6  # five from the burst, then the marker
            assert [e["code"] for e in errors] == ["rate_limited"]  # once, not 15 times
            assert srv.stats()["inbound_dropped"] == 15

    run(scenario())


async def raw_non_reading_client(port):
    """A TCP client that completes the WebSocket handshake and then never reads."""
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.setblocking(False)
    await asyncio.wait_for(loop.sock_connect(sock, ("127.0.0.1", port)), WAIT)
    request = (
        f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
        "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
        "Sec-WebSocket-Version: 13\r\n\r\n"
    )
    await loop.sock_sendall(sock, request.encode())
    response = b""
    while b"\r\n\r\n" not in response:
        chunk = await asyncio.wait_for(loop.sock_recv(sock, 1), WAIT)  # byte by byte: no over-read
        assert chunk, "server closed during handshake"
        response += chunk
    assert response.startswith(b"HTTP/1.1 101")
    return sock


def test_slow_client_gets_latest_frame_and_bounded_memory():
    write_limit = 16384

    async def scenario():
        srv = server(write_limit=write_limit, stall_timeout=None)
        async with srv:
            slow = await raw_non_reading_client(srv.port)
            await until(lambda: len(srv.client_ids()) == 1)
            (slow_id,) = srv.client_ids()
            async with connect(srv.url, max_size=2**20) as fast:
                await welcome(fast)
                names = [f"Channel{i:03d}" for i in range(300)]
                values = np.full(300, 0.5)
                frame_size = len(encode_json_frame(names, values, stream="s", t=0.0, seq=0))
                total_frames = 1500  # ~10 MB offered to the slow client
                last_seen = -1
                peak = 0

                async def read_fast():
                    nonlocal last_seen
                    while last_seen < total_frames - 1:
                        message = json.loads(await recv(fast))
                        if message.get("type") == "frame":
                            assert message["seq"] > last_seen  # newest only, in order
                            last_seen = message["seq"]

                reader = asyncio.create_task(read_fast())
                for seq in range(total_frames):
                    srv.publish(json_text=encode_json_frame(names, values, stream="s", t=seq / 60, seq=seq))
                    peak = max(peak, srv.pending_bytes(slow_id))
                    await asyncio.sleep(0)
                await asyncio.wait_for(reader, 20)
                assert last_seen == total_frames - 1  # the fast client is not held back
                stats = srv.stats()
                assert stats["dropped"] > total_frames // 2  # the slow client's frames
                # bounded: write buffer (high-water mark plus one frame) and one slot
                assert peak <= write_limit + 2 * frame_size + 4096
                assert srv.pending_bytes(slow_id) <= write_limit + 2 * frame_size + 4096
            # leaving the block stops the server with the stuck client still
            # connected: stop() must abort it rather than wait forever
        assert srv.stats()["clients"] == 0
        slow.close()

    run(scenario())


def test_stalled_client_is_disconnected():
    async def scenario():
        async with server(write_limit=4096, stall_timeout=0.5) as srv:
            slow = await raw_non_reading_client(srv.port)
            await until(lambda: srv.stats()["clients"] == 1)
            frame = "x" * 20000
            end = asyncio.get_running_loop().time() + 20
            while srv.stats()["clients"] and asyncio.get_running_loop().time() < end:
                srv.publish(json_text=frame)
                await asyncio.sleep(0.005)
            assert srv.stats()["clients"] == 0
            assert srv.stats()["stalled"] == 1
            slow.close()
            async with connect(srv.url) as ws:  # the place is free again
                await welcome(ws)

    run(scenario())


def test_configuration_errors():
    with pytest.raises(ConfigError):
        FrameServer(default_format="xml")
    with pytest.raises(ConfigError):
        FrameServer(max_clients=0)
    with pytest.raises(ConfigError):
        FrameServer(token="")
    with pytest.raises(ConfigError):
        FrameServer(inbound_rate=0)


def test_a_server_stop_closes_clients_with_1001_going_away():
    # The close code PROTOCOL.md documents for a server that stops.
    async def scenario():
        server = FrameServer(host="127.0.0.1", port=0)
        await server.start()
        async with connect(f"ws://127.0.0.1:{server.port}/") as ws:
            await ws.recv()  # welcome
            await server.stop()
            with pytest.raises(ConnectionClosed):
                while True:
                    await ws.recv()
            return ws.close_code

    assert asyncio.run(scenario()) == 1001


def test_a_bad_format_is_answered_and_the_client_is_still_welcomed_as_documented():
    async def scenario():
        server = FrameServer(host="127.0.0.1", port=0)
        await server.start()
        try:
            async with connect(f"ws://127.0.0.1:{server.port}/?format=xml") as ws:
                first = json.loads(await ws.recv())
                second = json.loads(await ws.recv())
                await ws.send(json.dumps({"type": "hello", "format": "yaml"}))
                third = json.loads(await ws.recv())
                fourth = json.loads(await ws.recv())
        finally:
            await server.stop()
        return first, second, third, fourth

    first, second, third, fourth = asyncio.run(scenario())
    assert (first["type"], first["code"]) == ("error", "bad_format")
    assert second == {"type": "welcome", "client": second["client"], "format": "json"}
    assert (third["type"], third["code"]) == ("error", "bad_format")
    assert fourth["type"] == "welcome" and fourth["format"] == "json"


def test_sockets_that_never_authenticate_cannot_keep_a_token_holder_out():
    async def scenario():
        async with server(token="s3cret", max_clients=2, hello_timeout=1.0) as srv:
            squatters = []
            for _ in range(2):  # the per-address budget: 2 waiting connections from 127.0.0.1
                squatters.append(await connect(srv.url))
            with pytest.raises(InvalidStatus) as info:  # a third waiting one is refused at once
                async with connect(srv.url, open_timeout=WAIT):
                    pass
            assert info.value.response.status_code == 503
            assert b"waiting to authenticate" in info.value.response.body
            # The token holders still get in, beside the squatters (both places are free).
            async with connect(srv.url + "?token=s3cret") as first, connect(srv.url + "?token=s3cret") as second:
                await welcome(first)
                await welcome(second)
                # The places are now taken by authenticated clients: a third is refused ...
                with pytest.raises(InvalidStatus) as full:
                    async with connect(srv.url + "?token=s3cret", open_timeout=WAIT):
                        pass
                assert full.value.response.status_code == 503
                # ... and a hello that comes while they are taken is refused with 1013.
                late = squatters[0]
                await late.send(json.dumps({"type": "hello", "token": "s3cret"}))
                assert (await recv_json(late))["code"] == "unavailable"
                await asyncio.wait_for(late.wait_closed(), WAIT)
                assert late.close_code == 1013
            # A squatter that never says hello is closed at the hello timeout.
            other = squatters[1]
            assert (await recv_json(other))["code"] == "unauthorized"
            await asyncio.wait_for(other.wait_closed(), WAIT)
            assert other.close_code == 1008

    run(scenario())


def test_the_default_hello_timeout_is_short():
    assert FrameServer().hello_timeout == 2.0
    with pytest.raises(ConfigError):
        FrameServer(max_unauthenticated=0)


def test_the_message_budget_is_per_address_and_survives_a_reconnect():
    clock = ManualClock(0.0)

    async def scenario():
        async with server(on_message=echo, inbound_rate=5.0, inbound_burst=5, clock=clock) as srv:
            async with connect(srv.url) as first:
                await welcome(first)
                for k in range(5):
                    await first.send(json.dumps({"k": k}))
                for _ in range(5):
                    assert (await recv_json(first))["type"] == "echo"
            # A new connection from the same address: no fresh burst.
            async with connect(srv.url) as second:
                await welcome(second)
                await second.send('{"again": true}')
                assert (await recv_json(second))["code"] == "rate_limited"
                clock.advance(1.0)  # the address's budget refills with time, as before
                await second.send('{"later": true}')
                assert (await recv_json(second))["type"] == "echo"
            assert srv.stats()["inbound_dropped"] == 1

    run(scenario())


@pytest.mark.network
def test_abrupt_disconnects_leave_no_pending_task_behind():
    """Clients that reset their TCP connection while frames stream: before the fix about
    5 % of their writers were garbage-collected as "Task was destroyed but it is pending"."""
    import base64
    import gc
    import os
    import struct
    import threading
    import time

    problems: list[str] = []

    def reset_client(port: int, delay: float) -> None:
        sock = socket.create_connection(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        sock.sendall(
            f"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
        )
        sock.recv(4096)
        time.sleep(delay)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.close()  # RST, no closing handshake

    async def scenario():
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(lambda loop, context: problems.append(str(context.get("message"))))
        async with server(max_clients=64) as srv:
            async def publish():
                while True:
                    srv.publish(json_text='{"type":"frame","t":0,"seq":0,"weights":{}}')
                    await asyncio.sleep(1 / 60)

            publisher = asyncio.ensure_future(publish())
            for round_ in range(5):
                threads = [threading.Thread(target=reset_client, args=(srv.port, 0.02 + 0.01 * (k % 10)))
                           for k in range(30)]  # fmt: skip
                for thread in threads:
                    thread.start()
                while any(thread.is_alive() for thread in threads):
                    await asyncio.sleep(0.01)
            await until(lambda: not srv.client_ids())
            await asyncio.sleep(0.6)
            gc.collect()
            await asyncio.sleep(0.1)
            lingering = len(srv._tasks)
            publisher.cancel()
        return lingering

    lingering = run(scenario())
    assert problems == [] and lingering == 0


# -- running as one of several replicas -------------------------------------------


async def http_get(port: int, path: str) -> tuple[int, str]:
    """A plain HTTP/1.1 GET, as a load balancer's health check sends it: (status, body)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n".encode())
    await writer.drain()
    raw = await asyncio.wait_for(reader.read(), WAIT)
    writer.close()
    head, _, body = raw.decode().partition("\r\n\r\n")
    return int(head.split()[1]), body


def test_health_and_readiness_answer_plain_http_without_a_token_and_readiness_fails_while_draining():
    async def scenario():
        async with server(token="s3cret") as s:
            before = [await http_get(s.port, "/healthz"), await http_get(s.port, "/readyz")]
            s.drain()
            after = [await http_get(s.port, "/healthz"), await http_get(s.port, "/readyz")]
            with pytest.raises(InvalidStatus) as refused:
                async with connect(f"ws://127.0.0.1:{s.port}/?token=s3cret"):
                    pass
            return before, after, refused.value.response.status_code

    before, after, status = run(scenario())
    assert before == [(200, "ok\n"), (200, "ready\n")]
    assert after == [(200, "ok\n"), (503, "draining\n")]
    assert status == 503  # a draining replica takes no new client


def test_the_stream_in_the_url_must_exist_and_is_kept_for_the_client():
    async def scenario():
        async with server(streams=["alice", "bob"]) as s:
            with pytest.raises(InvalidStatus) as unknown:
                async with connect(f"ws://127.0.0.1:{s.port}/?stream=carol"):
                    pass
            async with connect(f"ws://127.0.0.1:{s.port}/?stream=bob") as ws:
                hello = await welcome(ws)
                return unknown.value.response, s.client_stream(hello["client"])

    response, stream = run(scenario())
    assert response.status_code == 404 and b"unknown stream 'carol'" in response.body
    assert stream == "bob"


def test_close_clients_tells_them_to_reconnect_with_1012_and_the_welcome_names_the_replica():
    async def scenario():
        async with server(instance="replica-a") as s:
            async with connect(f"ws://127.0.0.1:{s.port}/") as ws:
                hello = await welcome(ws)
                s.drain()
                await s.close_clients()
                with pytest.raises(ConnectionClosed):
                    while True:
                        await recv(ws)
                return hello, ws.close_code, ws.close_reason

    hello, code, reason = run(scenario())
    assert hello["server"] == "replica-a"
    assert code == 1012 and reason.startswith("draining")


def test_a_hook_that_parses_gets_every_message_but_a_hello_unparsed():
    # The runner parses (once, after its budget): the transport parses only what may be a hello,
    # including one spelt with escapes.
    got = []

    def hook(client_id, text):
        got.append(text)
        return []

    async def scenario():
        async with server(on_message=hook, hook_parses=True, token="s3cret") as s:
            async with connect(f"ws://127.0.0.1:{s.port}/") as ws:
                await ws.send('{"type": "\\u0068ello", "token": "s3cret"}')
                await welcome(ws)
                for text in ("{not json", "[1, 2]", '{"type": "ping"}'):
                    await ws.send(text)
                await until(lambda: len(got) == 3)
                await ws.send('{"type": "hello", "token": "s3cret", "format": "binary"}')
                return (await welcome(ws))["format"]

    assert run(scenario()) == "binary"
    assert got == ["{not json", "[1, 2]", '{"type": "ping"}']


def test_the_nesting_check_finds_runs_of_opened_brackets_and_passes_a_big_batch():
    # It replaced a regular expression that took 1.5 ms on this 30 kB batch (floods of batches then
    # starved the frame clock); its speed is in the closing note of issue 14, not asserted here.
    from dam_live.bench.attack import _batch_text
    from dam_live.wire.messages import _nested_too_deeply

    assert not _nested_too_deeply(_batch_text(512, 100.0))
    assert _nested_too_deeply("[ {\n" * 16 + "[" * 16) and _nested_too_deeply("{" * 40)
    assert not _nested_too_deeply("[ " * 31 + "1")
    assert _nested_too_deeply('["' + "[" * 40 + '"]')  # inside a string too, as the old check: no message has that


def test_a_connection_accepted_elsewhere_is_served_as_if_it_came_to_the_port():
    # serve --workers: the parent accepts, the worker adopts the socket.
    async def scenario():
        frames = server(token="sesame", streams=["main", "b"])
        await frames.start()
        door = socket.create_server(("127.0.0.1", 0))
        door.setblocking(False)
        loop = asyncio.get_running_loop()
        try:
            url = f"ws://127.0.0.1:{door.getsockname()[1]}/?stream=b&token=sesame"
            client_task = asyncio.ensure_future(connect(url))
            accepted, _ = await loop.sock_accept(door)
            await frames.adopt(accepted)
            async with await client_task as ws:
                hello = await welcome(ws)
                frames.publish(json_text='{"type":"frame","stream":"b"}')
                frame = await recv_json(ws)
                stream = frames.client_stream(hello["client"])
            # a wrong token is refused there too
            refused = asyncio.ensure_future(connect(url.replace("sesame", "wrong")))
            accepted, _ = await loop.sock_accept(door)
            await frames.adopt(accepted)
            with pytest.raises(InvalidStatus) as error:
                await refused
            return frame, stream, error.value.response.status_code
        finally:
            door.close()
            await frames.stop()

    frame, stream, refused = asyncio.run(scenario())
    assert frame["stream"] == "b" and stream == "b"
    assert refused == 401
