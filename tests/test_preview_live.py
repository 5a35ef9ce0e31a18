"""Recording the live JSON frame stream for the preview."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from dam_live.errors import ConfigError, RenderError
from dam_live.preview.live import frames_to_sequence, record_stream
from dam_live.wire.frames import JsonFrame, encode_json_frame


def frame(t, **weights):
    return JsonFrame("main", t, int(t * 100), weights)


def test_frames_are_resampled_sample_and_hold():
    frames = [frame(0.0, JawOpen=0.1), frame(0.25, JawOpen=0.5, MouthClose=0.2), frame(0.1, JawOpen=0.3)]
    weights, channels = frames_to_sequence(frames, fps=10)
    assert channels == ("JawOpen", "MouthClose")
    np.testing.assert_allclose(weights[:, 0], [0.1, 0.3, 0.3, 0.5])  # t = 0, .1, .2, .3 -> held
    np.testing.assert_allclose(weights[:, 1], [0.0, 0.0, 0.0, 0.2])  # 0 until first seen


def test_channel_selection_and_empty_input():
    weights, channels = frames_to_sequence([frame(1.0, JawOpen=0.4, X=1.0)], fps=30, channels=["X", "Y"])
    assert channels == ("X", "Y") and weights.tolist() == [[1.0, 0.0]]
    with pytest.raises(RenderError, match="no frames"):
        frames_to_sequence([], fps=30)
    with pytest.raises(ConfigError):
        frames_to_sequence([frame(0.0)], fps=0)


def test_record_stream_checks_the_url():
    with pytest.raises(ConfigError, match="ws://"):
        record_stream("http://127.0.0.1:1", duration=1)
    with pytest.raises(ConfigError, match="duration"):
        record_stream("ws://127.0.0.1:1", duration=0)


@pytest.mark.network
def test_unreachable_server_is_a_render_error():
    with pytest.raises(RenderError, match="cannot connect"):
        record_stream("ws://127.0.0.1:9", duration=1, open_timeout=2)


@pytest.mark.network
def test_record_stream_reads_frames_from_a_loopback_server():
    from websockets.sync.server import serve

    received_hello = []

    def handler(ws):
        received_hello.append(json.loads(ws.recv(timeout=5)))
        ws.send(json.dumps({"type": "welcome", "client": 1, "format": "json"}))
        ws.send("not json")  # skipped and counted, not fatal
        for i in range(5):
            ws.send(encode_json_frame(["JawOpen"], [i / 4], t=i / 20, seq=i, stream="main"))

    with serve(handler, "127.0.0.1", 0) as server:
        port = server.socket.getsockname()[1]
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            frames = record_stream(f"ws://127.0.0.1:{port}", duration=5, token="s3cret")
        finally:
            server.shutdown()
            thread.join(timeout=5)
    assert received_hello == [{"type": "hello", "format": "json", "token": "s3cret"}]
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    assert frames[-1].weights == {"JawOpen": 1.0}
