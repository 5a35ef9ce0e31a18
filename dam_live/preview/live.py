"""Record a live frame stream from ``dam-live serve`` for the preview.

The transport (:func:`record_stream`) only receives WebSocket text
messages; :func:`frames_to_sequence` is the pure part that turns received
JSON frames into a weight sequence on a regular frame clock.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Callable, Sequence

import numpy as np

from ..errors import ConfigError, ProtocolError, RenderError
from ..wire.frames import FRAME_TYPE, HELLO_TYPE, JsonFrame, decode_json_frame

__all__ = ["frames_to_sequence", "record_stream"]

logger = logging.getLogger(__name__)


def frames_to_sequence(
    frames: Sequence[JsonFrame], *, fps: float, channels: Sequence[str] | None = None
) -> tuple[np.ndarray, tuple[str, ...]]:
    """Resample received frames onto ``t0, t0 + 1/fps, ...`` (sample and hold).

    The grid runs from the first frame's time until it reaches the last one's,
    so the last received values are shown.

    Parameters
    ----------
    frames : sequence of JsonFrame
        As received; sorted by their stream time ``t`` here (late frames
        land in order), frames with equal ``t`` keep the last one.
    fps : float
        Output frame rate.
    channels : sequence of str, optional
        Columns of the result; default: every channel seen, in first-seen
        order. A channel missing from a frame keeps its previous value (0
        before it is first seen).

    Returns
    -------
    weights : np.ndarray [shape=(T, C)]
    channels : tuple of str
    """
    if not fps > 0:
        raise ConfigError(f"fps must be > 0, got {fps!r}")
    if not frames:
        raise RenderError("no frames were received from the stream")
    ordered = sorted(frames, key=lambda f: f.t)
    if channels is None:
        seen: dict[str, None] = {}
        for frame in ordered:
            for name in frame.weights:
                seen.setdefault(name, None)
        channels = tuple(seen)
    channels = tuple(channels)
    column = {name: i for i, name in enumerate(channels)}
    held = np.zeros((len(ordered), len(channels)))
    current = np.zeros(len(channels))
    for i, frame in enumerate(ordered):
        for name, value in frame.weights.items():
            j = column.get(name)
            if j is not None:
                current[j] = value
        held[i] = current
    times = np.array([f.t for f in ordered])
    t0, t1 = times[0], times[-1]
    count = int(np.ceil((t1 - t0) * fps - 1e-9)) + 1  # the last grid time reaches t1
    grid = t0 + np.arange(count) / fps
    index = np.searchsorted(times, grid + 1e-9, side="right") - 1
    return held[np.clip(index, 0, len(ordered) - 1)], channels


def record_stream(
    url: str,
    *,
    duration: float,
    token: str | None = None,
    open_timeout: float = 5.0,
    max_frames: int = 100_000,
    clock: Callable[[], float] = time.monotonic,
) -> list[JsonFrame]:
    """Receive JSON frames from a ``dam-live serve`` WebSocket for *duration* seconds.

    Stops early when the server closes the connection or after *max_frames*
    frames. Non-frame messages (welcome, channels) are skipped; malformed
    ones are logged and counted, not fatal.

    Raises
    ------
    ConfigError
        If *url* is not a ws:// or wss:// URL.
    RenderError
        If the server cannot be reached.
    """
    if not str(url).startswith(("ws://", "wss://")):
        raise ConfigError(f"--connect needs a ws://HOST:PORT URL of dam-live serve, got {url!r}")
    if not duration > 0:
        raise ConfigError(f"duration must be > 0 seconds, got {duration!r}")
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    frames: list[JsonFrame] = []
    bad = 0
    try:
        ws = connect(url, open_timeout=open_timeout, max_size=2**20)
    except Exception as error:
        raise RenderError(f"cannot connect to {url} ({error}); is dam-live serve running?") from None
    with ws:
        hello = {"type": HELLO_TYPE, "format": "json"}
        if token:
            hello["token"] = token
        ws.send(json.dumps(hello))
        deadline = clock() + duration
        while len(frames) < max_frames:
            left = deadline - clock()
            if left <= 0:
                break
            try:
                message = ws.recv(timeout=left)
            except TimeoutError:
                break
            except ConnectionClosed:
                break
            if isinstance(message, bytes):
                continue
            try:
                kind = json.loads(message).get("type")
                if kind == FRAME_TYPE:
                    frames.append(decode_json_frame(message))
                elif kind == "error":
                    logger.warning("server error message: %s", message[:200])
            except (ProtocolError, ValueError, AttributeError):
                bad += 1
                if bad == 1:
                    logger.warning("malformed message from %s skipped (counted)", url)
    if bad:
        logger.warning("%d malformed message(s) skipped", bad)
    return frames
