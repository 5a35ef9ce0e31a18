"""Test doubles and messages for the live server's tests (no sockets).

- :data:`WORD` and :func:`batch`: a phoneme message of one word;
- :class:`RecordingServer`: stands in for the WebSocket FrameServer and
  records what the driver hands it;
- :func:`forbid_sockets`: makes opening a socket fail the test (the runner
  core and the speaker are sans-I/O);
- :func:`write_two_stream_config`: a serve config file of two streams;
- :func:`wait_until`: poll a condition in a running event loop.
"""

from __future__ import annotations

import asyncio
import json
import socket

FPS = 60.0
WORD = [("M", 0.10, 0.18), ("AA", 0.18, 0.38), ("P", 0.38, 0.46)]


def batch(events=WORD, *, stream=None, id=None, offset=0.0) -> str:
    """A ``phonemes`` message of *events* (``(phoneme, start, end)``), shifted by *offset* seconds."""
    body = {"type": "phonemes", "phonemes": [{"phoneme": p, "start": s + offset, "end": e + offset} for p, s, e in events]}
    if stream is not None:
        body["stream"] = stream
    if id is not None:
        body["id"] = id
    return json.dumps(body)


class RecordingServer:
    """Stands in for the FrameServer: records what it is handed; *formats*
    are the frame formats its clients use (empty: no client connected)."""

    url = "ws://fake/"

    def __init__(self, formats=("json",)):
        self.formats = set(formats)
        self.published: list[tuple] = []  # (json_text, binary) per publish
        self.messages: list[str] = []
        self.on_message = None
        self.started = self.stopped = False
        self.streams = None  # the stream names a ?stream= may give (the driver sets them)
        self.draining = False
        self.closed_with: int | None = None

    async def start(self):
        self.started = True

    async def stop(self):
        self.stopped = True

    def client_stream(self, client_id):
        return None

    def drain(self):
        self.draining = True

    async def close_clients(self, code=1012, reason="draining: reconnect"):
        self.closed_with = code

    def formats_in_use(self):
        return self.formats

    def publish(self, *, json_text=None, binary=None):
        self.published.append((json_text, binary))

    def set_channels_message(self, text):
        self.messages.append(text)

    def broadcast_message(self, text):
        self.messages.append(text)
        return 1

    def stats(self):
        return {}


def forbid_sockets(monkeypatch, what: str, *, allow_wrapping: bool = False) -> None:
    """Opening a socket raises AssertionError("<what> opened a socket").

    *allow_wrapping* still lets an existing file descriptor be wrapped (an
    asyncio event loop's self-pipe does that)."""
    if allow_wrapping:

        class Guarded(socket.socket):
            def __init__(self, family=-1, type=-1, proto=-1, fileno=None):
                if fileno is None:
                    raise AssertionError(f"{what} opened a socket")
                super().__init__(family, type, proto, fileno)

        monkeypatch.setattr(socket, "socket", Guarded)
        return

    def refuse(*args, **kwargs):
        raise AssertionError(f"{what} opened a socket")

    monkeypatch.setattr(socket, "socket", refuse)


def write_two_stream_config(folder, **top):
    """serve.json in *folder* (with rig/map.json beside it): stream "a" (a mapping
    file; VMC and WebSocket outputs) and "b" (vrm1, an offset; VRChat and Live Link);
    *top* adds top-level keys (fps, token, limits, ...)."""
    from pathlib import Path

    folder = Path(folder)
    (folder / "rig").mkdir(exist_ok=True)
    (folder / "rig" / "map.json").write_text(json.dumps({"targets": {"MouthOpen": {"JawOpen": 1.0}}}))
    data = {
        **top,
        "ws": {"host": "127.0.0.1", "port": 0},
        "streams": [
            {"name": "a", "retarget": "rig/map.json",
             "outputs": [{"type": "vmc", "host": "127.0.0.1", "port": 39540, "bundled": False}, "ws"]},
            {"name": "b", "retarget": "vrm1", "offset": -0.02,
             "outputs": [{"type": "vrchat", "address": ":9001", "prefix": ""},
                         {"type": "livelink", "address": "127.0.0.1:11112", "subject": "bee"}]},
        ],
    }  # fmt: skip
    path = folder / "serve.json"
    path.write_text(json.dumps(data))
    return path


async def wait_until(predicate, timeout: float = 3.0) -> None:
    """Return once *predicate()* is true; AssertionError after *timeout* seconds."""
    deadline = asyncio.get_running_loop().time() + timeout
    while not predicate():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError("timed out waiting")
        await asyncio.sleep(0.01)
