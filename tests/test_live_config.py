"""The serve config format, the command line's flags merged into it, and HOST:PORT parsing
(building a server from a config: test_live_server.py)."""

from __future__ import annotations

import json

import pytest

from dam_live.errors import ConfigError
from dam_live.live.config import (
    config_from_dict,
    config_from_flags,
    is_loopback,
    load_config,
    outputs_from_flags,
    parse_host_port,
)
from live_doubles import write_two_stream_config


@pytest.mark.parametrize(
    "text, expected",
    [
        ("127.0.0.1:9000", ("127.0.0.1", 9000)),
        (":9000", ("127.0.0.1", 9000)),
        ("9000", ("127.0.0.1", 9000)),
        ("localhost", ("localhost", 39539)),
        ("[::1]:8765", ("::1", 8765)),
        ("[::1]", ("::1", 39539)),
        ("0.0.0.0:0", ("0.0.0.0", 0)),
    ],
)
def test_host_port(text, expected):
    assert parse_host_port(text, default_port=39539) == expected


@pytest.mark.parametrize("text", ["", "host:", "host:port", "host:70000", "::1:80", "[::1", "[::1]x", None])
def test_bad_host_port(text):
    with pytest.raises(ConfigError):
        parse_host_port(text, default_port=1)
    with pytest.raises(ConfigError, match="missing port"):
        parse_host_port("somehost")


def test_loopback():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")


def test_config_file_with_relative_paths(tmp_path):
    path = write_two_stream_config(
        tmp_path, fps=30, lookahead=0.2, token="t", osc_in=":9100", limits={"max_clients": 3, "events_per_second": 50}
    )
    mapping = tmp_path / "rig" / "map.json"
    config = load_config(path)
    assert (config.fps, config.lookahead, config.ws, config.token, config.osc_in) == (
        30.0, 0.2, ("127.0.0.1", 0), "t", ("127.0.0.1", 9100))
    assert config.limits == {"max_clients": 3, "events_per_second": 50.0}
    assert config.streams[0].retarget == str(mapping.resolve())
    first, second = config.streams
    assert [o.type for o in first.outputs] == ["vmc", "ws"] and first.outputs[0].options == {"bundled": False}
    assert (first.outputs[0].host, first.outputs[0].port) == ("127.0.0.1", 39540)
    assert [o.type for o in second.outputs] == ["vrchat", "livelink"]
    assert second.outputs[0].options == {"prefix": ""} and second.outputs[1].options == {"subject": "bee"}
    assert second.offset == -0.02


@pytest.mark.parametrize(
    "data, message",
    [
        ([], "JSON object"),
        ({}, "streams"),
        ({"streams": []}, "streams"),
        ({"streams": [{}], "colour": "red"}, "unknown key"),
        ({"streams": [{"name": "a"}, {"name": "a"}]}, "used twice"),
        ({"streams": [{"nmae": "a"}]}, "unknown key"),
        ({"streams": [{"outputs": [{"type": "fax"}]}]}, "type"),
        ({"streams": [{"outputs": [{"type": "vmc", "bundled": "yes"}]}]}, "bundled"),
        ({"streams": [{"outputs": [{"type": "vmc", "max_datagram": 100000}]}]}, "max_datagram"),
        ({"streams": [{"outputs": [{"type": "vmc", "max_datagram": 1472.5}]}]}, "max_datagram"),
        ({"streams": [{"outputs": [{"type": "vmc", "address": "x:0"}]}]}, "port"),
        ({"streams": [{"outputs": [{"type": "ws", "port": 1}]}]}, "unknown key"),
        ({"streams": [{"offset": "late"}]}, "number"),
        ({"streams": [{"gain": 0}]}, "gain"),
        ({"streams": [{"gain": "loud"}]}, "gain"),
        ({"fps": 0, "streams": [{}]}, "fps"),
        ({"fps": 1e9, "streams": [{}]}, "fps: must be <= 1000"),
        ({"lookahead": 1e9, "streams": [{}]}, "lookahead: must be <= 10"),
        ({"streams": [{"offset": 1e308}]}, r"streams\[0\].offset: must be <= 10"),
        ({"streams": [{"offset": -11}]}, r"streams\[0\].offset: must be >= -10"),
        ({"token": "", "streams": [{}]}, "token"),
        ({"limits": {"max_clients": 1.5}, "streams": [{}]}, "integer"),
        ({"limits": {"speed": 1}, "streams": [{}]}, "unknown key"),
        ({"ws": "nowhere:port", "streams": [{}]}, "port"),
    ],
)
def test_bad_configs_name_the_field(data, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(data)


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{\n  oops")
    with pytest.raises(ConfigError, match="line 2"):
        load_config(bad)


def test_outputs_from_flags():
    outputs = outputs_from_flags(vmc=":39540", vrchat="127.0.0.1", livelink="localhost:11111", vmc_bundled=False)
    assert [(o.type, o.host, o.port) for o in outputs] == [
        ("vmc", "127.0.0.1", 39540), ("vrchat", "127.0.0.1", 9000), ("livelink", "localhost", 11111)]
    assert outputs[0].options == {"bundled": False}
    assert outputs_from_flags() == []
    with pytest.raises(ConfigError):
        outputs_from_flags(vmc="127.0.0.1:0")


def test_flags_without_a_file_make_one_stream_with_a_websocket():
    config = config_from_flags(stream="avatar", retarget="vrm0", gain=1.5, vmc="127.0.0.1:39540", vmc_bundled=False,
                               limits={"events_per_second": 50, "max_clients": None})
    (stream,) = config.streams
    assert (stream.name, stream.model, stream.retarget, stream.gain) == ("avatar", "default", "vrm0", 1.5)
    assert [(o.type, o.port, o.options) for o in stream.outputs] == [("vmc", 39540, {"bundled": False}), ("ws", 0, {})]
    assert config.ws == ("127.0.0.1", 8765)  # no input named: the default WebSocket
    assert config.limits == {"events_per_second": 50}
    plain = config_from_flags()
    assert plain.streams[0].name == "main" and plain.streams[0].retarget == "arkit" and plain.fps is None


def test_flags_name_the_inputs():
    assert config_from_flags(stdin=True).ws is None  # stdin is an input: no WebSocket implied
    osc = config_from_flags(osc_in=":9200")
    assert osc.ws is None and osc.osc_in == ("127.0.0.1", 9200) and osc.streams[0].outputs == []
    ws = config_from_flags(ws="0.0.0.0:0", token="s3cret", fps=30, lookahead=0.05)
    assert (ws.ws, ws.token, ws.fps, ws.lookahead) == (("0.0.0.0", 0), "s3cret", 30, 0.05)
    say = config_from_flags(stream="say", livelink="127.0.0.1:11112", default_ws=False)
    assert say.ws is None and [o.type for o in say.streams[0].outputs] == ["livelink"]


def test_flags_over_a_config_file(tmp_path):
    path = tmp_path / "serve.json"
    path.write_text(json.dumps({"token": "file", "limits": {"max_clients": 3}, "streams": [
        {"name": "a", "outputs": ["ws"]}, {"name": "b", "retarget": "vrm1"}], "ws": ":0"}))
    config = config_from_flags(config=path, model="other.json", vrchat=":9001", vrchat_prefix="",
                               limits={"max_message_bytes": 1024})
    a, b = config.streams
    assert (a.model, a.retarget, b.retarget) == ("other.json", "arkit", "vrm1")
    assert [o.type for o in a.outputs] == ["ws", "vrchat"] and a.outputs[1].options == {"prefix": ""}
    assert config.token == "file" and config.limits == {"max_clients": 3, "max_message_bytes": 1024}
    assert config_from_flags(config=path, token="flag").token == "flag"
    # With a file, its streams say where the WebSocket frames go: none is added.
    path.write_text(json.dumps({"ws": ":0", "streams": [{"name": "a"}]}))
    assert config_from_flags(config=path).streams[0].outputs == []


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"limits": {"events_per_second": -1}}, "--events-per-second must be positive"),
        ({"limits": {"max_clients": 0}}, "--max-clients must be positive"),
        ({"ws": "nowhere:port"}, "--ws"),
        ({"osc_in": "[::1"}, "--osc-in"),
        ({"vmc": "127.0.0.1:0"}, "--vmc"),
        ({"fps": 0}, "--fps: must be >= 1"),  # it silently became 60 before
        ({"fps": float("nan")}, "--fps: expected a number"),
        ({"lookahead": 1e9}, "--lookahead: must be <= 10"),
        ({"lookahead": -0.1}, "--lookahead: must be >= 0"),
        ({"token": ""}, "--token is empty"),  # it meant "no authentication" before
        ({"token": "   "}, "--token is empty"),
    ],
)
def test_bad_flags_name_the_flag(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        config_from_flags(**kwargs)


def test_inputs_beyond_loopback_without_authentication_are_refused_unless_asked_for():
    # It only warned before: a tokenless public WebSocket, or public OSC input (no token at all).
    with pytest.raises(ConfigError, match="has no token.*--insecure-public-bind"):
        config_from_flags(ws="0.0.0.0:8765")
    with pytest.raises(ConfigError, match="OSC has no authentication"):
        config_from_flags(osc_in="0.0.0.0:9100")
    with pytest.raises(ConfigError, match="OSC has no authentication"):
        config_from_flags(osc_in="0.0.0.0:9100", token="s3cret")  # the token does not cover OSC
    assert config_from_flags(ws="0.0.0.0:8765", token="s3cret").ws == ("0.0.0.0", 8765)
    assert config_from_flags(ws="0.0.0.0:8765", insecure_public_bind=True).token is None
    assert config_from_flags(osc_in="0.0.0.0:9100", insecure_public_bind=True).osc_in == ("0.0.0.0", 9100)
    assert config_from_flags(ws="127.0.0.1:8765", osc_in="127.0.0.1:9100").token is None  # loopback is fine


def test_a_config_file_can_ask_for_a_public_bind(tmp_path):
    path = tmp_path / "serve.json"
    path.write_text(json.dumps({"ws": "0.0.0.0:8765", "streams": [{}]}))
    with pytest.raises(ConfigError, match="has no token"):
        config_from_flags(config=path)
    path.write_text(json.dumps({"ws": "0.0.0.0:8765", "insecure_public_bind": True, "streams": [{}]}))
    assert config_from_flags(config=path).insecure_public_bind
    with pytest.raises(ConfigError, match="insecure_public_bind"):
        config_from_dict({"insecure_public_bind": "yes", "streams": [{}]})


def test_vts_flags_and_config_entries():
    (vts,) = config_from_flags(vts="127.0.0.1:8001").streams[0].outputs[:1]
    assert (vts.type, vts.host, vts.port) == ("vts", "127.0.0.1", 8001)
    (auto,) = config_from_flags(vts="auto").streams[0].outputs[:1]
    assert auto.type == "vts" and auto.options == {"discover": True}
    config = config_from_dict({"streams": [{"outputs": [{"type": "vts", "address": "127.0.0.1:8002"}]}]})
    assert config.streams[0].outputs[0].port == 8002
    with pytest.raises(ConfigError, match="discover"):
        config_from_dict({"streams": [{"outputs": [{"type": "vts", "discover": "yes"}]}]})


def test_a_stream_token_is_read_and_checked():
    from dam_live.live.config import config_from_dict

    config = config_from_dict({"streams": [{"name": "a", "token": "a-secret-123"}, {"name": "b"}]})
    assert [s.token for s in config.streams] == ["a-secret-123", None]
    for bad in ("short", 12345678, "x" * 300):
        with pytest.raises(ConfigError, match="token"):
            config_from_dict({"streams": [{"name": "a", "token": bad}]})
