"""The serve config format and HOST:PORT parsing."""

from __future__ import annotations

import json

import pytest

from dam_live.errors import ConfigError
from dam_live.live.config import (
    build_stream_specs,
    config_from_dict,
    is_loopback,
    load_config,
    outputs_from_flags,
    parse_host_port,
)
from dam_live.live.runner import LiveLinkOutput, VmcOutput, VRChatOutput, WebSocketOutput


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
    (tmp_path / "rig").mkdir()
    mapping = tmp_path / "rig" / "map.json"
    mapping.write_text(json.dumps({"targets": {"MouthOpen": {"JawOpen": 1.0}}}))
    data = {
        "fps": 30, "lookahead": 0.2, "ws": {"host": "127.0.0.1", "port": 0}, "token": "t", "osc_in": ":9100",
        "limits": {"max_clients": 3, "events_per_second": 50},
        "streams": [
            {"name": "a", "retarget": "rig/map.json",
             "outputs": [{"type": "vmc", "host": "127.0.0.1", "port": 39540, "bundled": False}, "ws"]},
            {"name": "b", "retarget": "vrm1", "offset": -0.02,
             "outputs": [{"type": "vrchat", "address": ":9001", "prefix": ""},
                         {"type": "livelink", "address": "127.0.0.1:11112", "subject": "bee"}]},
        ],
    }
    path = tmp_path / "serve.json"
    path.write_text(json.dumps(data))
    config = load_config(path)
    assert (config.fps, config.lookahead, config.ws, config.token, config.osc_in) == (
        30.0, 0.2, ("127.0.0.1", 0), "t", ("127.0.0.1", 9100))
    assert config.limits == {"max_clients": 3, "events_per_second": 50.0}
    assert config.streams[0].retarget == str(mapping.resolve())
    ws = WebSocketOutput()
    specs = build_stream_specs(config, ws_output=ws)
    assert specs[0].model is specs[1].model  # both "default": one bank
    assert [type(o) for o in specs[0].outputs] == [VmcOutput, WebSocketOutput]
    assert specs[0].outputs[0].bundled is False and specs[0].outputs[1] is ws
    assert [type(o) for o in specs[1].outputs] == [VRChatOutput, LiveLinkOutput]
    assert specs[1].outputs[0].prefix == "" and specs[1].outputs[1].subject == "bee"
    assert specs[1].offset == -0.02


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
        ({"streams": [{"outputs": [{"type": "vmc", "address": "x:0"}]}]}, "port"),
        ({"streams": [{"outputs": [{"type": "ws", "port": 1}]}]}, "unknown key"),
        ({"streams": [{"offset": "late"}]}, "number"),
        ({"streams": [{"gain": 0}]}, "gain"),
        ({"streams": [{"gain": "loud"}]}, "gain"),
        ({"fps": 0, "streams": [{}]}, "fps"),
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


def test_missing_model_file_is_a_model_error(tmp_path):
    from dam_live.errors import ModelError

    config = config_from_dict({"streams": [{"model": "nope.json"}]}, base=tmp_path)
    with pytest.raises(ModelError):
        build_stream_specs(config)


def test_outputs_from_flags():
    outputs = outputs_from_flags(vmc=":39540", vrchat="127.0.0.1", livelink="localhost:11111", vmc_bundled=False)
    assert [(o.type, o.host, o.port) for o in outputs] == [
        ("vmc", "127.0.0.1", 39540), ("vrchat", "127.0.0.1", 9000), ("livelink", "localhost", 11111)]
    assert outputs[0].options == {"bundled": False}
    assert outputs_from_flags() == []
    with pytest.raises(ConfigError):
        outputs_from_flags(vmc="127.0.0.1:0")
