"""What a live server is made of: the ``dam-live serve --config FILE``
format, the command line's flags merged into it, and HOST:PORT parsing.

Pure and light (no model, socket or numba import): a :class:`ServeConfig`
comes from :func:`load_config` / :func:`config_from_dict` (a file) and
:func:`config_from_flags` (the ``serve`` and ``say`` flags, over a file
or not); :func:`dam_live.live.server.build_server` turns it into a server.

A config file is JSON::

    {
      "fps": 60,
      "lookahead": 0.1,
      "ws": "127.0.0.1:8765",
      "token": null,
      "osc_in": "127.0.0.1:9100",
      "limits": {"max_message_bytes": 65536, "max_events": 512,
                 "events_per_second": 200, "messages_per_second": 100,
                 "max_clients": 8, "max_audio_streams": 4, "audio_rate": 2.0},
      "streams": [
        {"name": "alice", "model": "default", "retarget": "arkit", "offset": 0.0,
         "outputs": [{"type": "vmc", "address": "127.0.0.1:39539", "bundled": true},
                     {"type": "ws"}]},
        {"name": "bob", "model": "models/bob.json", "retarget": "rig/bob-mapping.json",
         "outputs": [{"type": "vrchat", "address": "127.0.0.1:9000"},
                     {"type": "livelink", "address": "127.0.0.1:11111", "subject": "bob"}]}
      ]
    }

Every key but ``streams`` is optional (the command line overrides them).
``model`` is ``"default"`` (the embedded model), ``"audio"`` (the embedded
model for streams driven by ``pcm`` messages (audio), trained on recognised
phones) or a model file;
``retarget`` a preset (``arkit``, ``arkit_camel``, ``vrm0``, ``vrm1``,
``oculus``, ``vrchat``) or a mapping file; relative paths are relative to
the config file. Streams naming the same model file share one evaluation
bank. ``gain`` (default 1) multiplies a stream's retargeted weights before
the clamp (mouth sensitivity). Output types and their keys:

- ``vmc``: ``address`` (default 127.0.0.1:39539), ``bundled`` (true),
  ``retarget`` (default: the stream's), ``max_datagram`` (bytes; default
  65507 to a loopback address, where a frame is one bundle, 1472 to any
  other, so bundles never fragment on a LAN).
- ``vrchat``: ``address`` (127.0.0.1:9000), ``prefix`` ("FT/v2/"),
  ``retarget`` ("vrchat").
- ``livelink``: ``address`` (127.0.0.1:11111), ``subject`` (the stream
  name); always the 52 ARKit shapes.
- ``ws``: the server's WebSocket (``"ws"`` at the top level), with the
  stream's retarget.

Errors raise :class:`~dam_live.errors.ConfigError` naming the file and field.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..wire.messages import MAX_OFFSET

__all__ = [
    "DEFAULT_DRAIN_TIMEOUT",
    "OUTPUT_TYPES",
    "DEFAULT_PORTS",
    "OutputConfig",
    "StreamConfig",
    "ServeConfig",
    "parse_host_port",
    "is_loopback",
    "check_exposure",
    "load_config",
    "config_from_dict",
    "outputs_from_flags",
    "config_from_flags",
]

OUTPUT_TYPES = ("vmc", "vrchat", "livelink", "vts", "ws")
#: Seconds a draining server (``serve`` on SIGTERM) waits for its streams to finish speaking.
DEFAULT_DRAIN_TIMEOUT = 30.0
DEFAULT_PORTS = {"vmc": 39539, "vrchat": 9000, "livelink": 11111, "vts": 8001, "ws": 8765, "osc_in": 9100}
_TOP_KEYS = {"fps", "lookahead", "ws", "token", "osc_in", "limits", "streams", "insecure_public_bind"}
_LIMIT_KEYS = {"max_message_bytes", "max_events", "events_per_second", "messages_per_second", "max_clients",
               "max_audio_streams", "audio_rate"}
_STREAM_KEYS = {"name", "model", "retarget", "target_prefix", "offset", "gain", "outputs", "token"}
_OUTPUT_KEYS = {
    "vmc": {"type", "address", "host", "port", "bundled", "retarget", "max_datagram"},
    "vrchat": {"type", "address", "host", "port", "prefix", "retarget"},
    "livelink": {"type", "address", "host", "port", "subject"},
    "vts": {"type", "address", "host", "port", "discover", "custom"},
    "ws": {"type"},
}


def parse_host_port(text: str, *, default_port: int | None = None, what: str = "address") -> tuple[str, int]:
    """``"HOST:PORT"`` (also ``":PORT"``, ``"PORT"``, ``"[::1]:PORT"``, or
    ``"HOST"`` with *default_port*) as ``(host, port)``; host defaults to
    127.0.0.1. Port 0 means "any free port".

    Raises
    ------
    ConfigError
        Naming *what* and the bad value.
    """
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"{what}: expected HOST:PORT, got {text!r}")
    text = text.strip()
    host, port_text = "127.0.0.1", None
    if text.startswith("["):
        close = text.find("]")
        if close < 0:
            raise ConfigError(f"{what}: unclosed '[' in {text!r}")
        host = text[1:close]
        rest = text[close + 1 :]
        if rest:
            if not rest.startswith(":"):
                raise ConfigError(f"{what}: expected [HOST]:PORT, got {text!r}")
            port_text = rest[1:]
    elif text.isdigit():
        port_text = text
    elif text.count(":") == 1:
        head, port_text = text.split(":")
        host = head or host
    elif ":" in text:
        raise ConfigError(f"{what}: write IPv6 addresses as [HOST]:PORT, got {text!r}")
    else:
        host = text
    if port_text is None:
        if default_port is None:
            raise ConfigError(f"{what}: missing port in {text!r} (expected HOST:PORT)")
        return host, default_port
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError(f"{what}: port must be 0-65535, got {port_text!r}")
    return host, int(port_text)


def is_loopback(host: str) -> bool:
    """True for 127.x.x.x, ::1 and localhost."""
    return host in ("localhost", "::1") or host.startswith("127.")


@dataclass
class OutputConfig:
    """One output of a stream (see the module docstring for the keys)."""

    type: str
    host: str = "127.0.0.1"
    port: int = 0
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class StreamConfig:
    name: str
    model: str = "default"
    retarget: str = "arkit"
    target_prefix: str = ""
    offset: float = 0.0
    gain: float = 1.0
    outputs: list[OutputConfig] = field(default_factory=list)
    token: str | None = None  # the stream's own: its messages must carry it


@dataclass
class ServeConfig:
    """A parsed config file (or the command line's equivalent)."""

    streams: list[StreamConfig] = field(default_factory=list)
    fps: float | None = None
    lookahead: float | None = None
    ws: tuple[str, int] | None = None
    token: str | None = None
    osc_in: tuple[str, int] | None = None
    limits: dict[str, float] = field(default_factory=dict)
    #: Bind inputs beyond loopback without authentication (``--insecure-public-bind``).
    insecure_public_bind: bool = False


def check_exposure(config: ServeConfig) -> None:
    """ConfigError when an input would let anyone on the network drive the
    avatars: a WebSocket beyond loopback without a token, or OSC input (which
    has no token) beyond loopback, unless ``insecure_public_bind`` says so."""
    if config.insecure_public_bind:
        return
    if config.ws is not None and not is_loopback(config.ws[0]) and config.token is None:
        raise ConfigError(
            f"the WebSocket on {config.ws[0]}:{config.ws[1]} has no token: anyone who can reach it could drive the "
            "avatar. Give --token (or DAM_LIVE_TOKEN), bind 127.0.0.1, or pass --insecure-public-bind if you mean it"
        )
    if config.osc_in is not None and not is_loopback(config.osc_in[0]):
        raise ConfigError(
            f"OSC input on {config.osc_in[0]}:{config.osc_in[1]}: OSC has no authentication, so anyone who can "
            "reach it could drive any stream. Bind it to 127.0.0.1, or pass --insecure-public-bind if you mean it"
        )


def _number(value: Any, where: str, *, minimum: float | None = None, maximum: float | None = None,
            integer: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if integer and not float(value).is_integer():
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{where}: must be >= {minimum:g}, got {value!r}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"{where}: must be <= {maximum:g}, got {value!r}")
    return int(value) if integer else float(value)


#: Bounds of the timing settings: a frame rate a renderer can take, a
#: lookahead and a stream offset within the WebSocket protocol's +-10 s.
MAX_FPS = 1000.0
MAX_SECONDS = MAX_OFFSET


def _string(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{where}: expected a non-empty string, got {value!r}")
    return value


def _address(value: Any, where: str, default_port: int) -> tuple[str, int]:
    if isinstance(value, dict):
        unknown = set(value) - {"host", "port"}
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        host = _string(value.get("host", "127.0.0.1"), f"{where}.host")
        port = _number(value.get("port", default_port), f"{where}.port", minimum=0, integer=True)
        if port > 65535:
            raise ConfigError(f"{where}.port: must be 0-65535")
        return host, port
    return parse_host_port(_string(value, where), default_port=default_port, what=where)


def _resolve(path: str, base: Path | None) -> str:
    if base is None or os.path.isabs(path):
        return path
    return str((base / path).resolve())


def _looks_like_file(text: str) -> bool:
    return text.lower().endswith(".json") or "/" in text or os.sep in text


def config_from_dict(data: Any, *, where: str = "config", base: Path | None = None) -> ServeConfig:
    """Validate a decoded config (relative paths resolved against *base*)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: top level must be a JSON object")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; allowed: {', '.join(sorted(_TOP_KEYS))}")
    config = ServeConfig()
    if "fps" in data:
        config.fps = _number(data["fps"], f"{where}: fps", minimum=1, maximum=MAX_FPS)
    if "lookahead" in data:
        config.lookahead = _number(data["lookahead"], f"{where}: lookahead", minimum=0, maximum=MAX_SECONDS)
    if data.get("ws") is not None:
        config.ws = _address(data["ws"], f"{where}: ws", DEFAULT_PORTS["ws"])
    if data.get("token") is not None:
        config.token = _string(data["token"], f"{where}: token")
    if data.get("osc_in") is not None:
        config.osc_in = _address(data["osc_in"], f"{where}: osc_in", DEFAULT_PORTS["osc_in"])
    if "insecure_public_bind" in data:
        if not isinstance(data["insecure_public_bind"], bool):
            raise ConfigError(f"{where}: insecure_public_bind: expected true or false")
        config.insecure_public_bind = data["insecure_public_bind"]
    limits = data.get("limits", {})
    if not isinstance(limits, dict):
        raise ConfigError(f"{where}: limits must be an object")
    unknown = set(limits) - _LIMIT_KEYS
    if unknown:
        raise ConfigError(f"{where}: limits: unknown key(s) {', '.join(sorted(unknown))}; allowed: {', '.join(sorted(_LIMIT_KEYS))}")
    for key, value in limits.items():
        integer = key in ("max_message_bytes", "max_events", "max_clients", "max_audio_streams")
        config.limits[key] = _number(value, f"{where}: limits.{key}", minimum=1, integer=integer)
    streams = data.get("streams")
    if not isinstance(streams, list) or not streams:
        raise ConfigError(f"{where}: streams must be a non-empty list")
    names: set[str] = set()
    for i, item in enumerate(streams):
        at = f"{where}: streams[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(f"{at}: expected an object")
        unknown = set(item) - _STREAM_KEYS
        if unknown:
            raise ConfigError(f"{at}: unknown key(s) {', '.join(sorted(unknown))}; allowed: {', '.join(sorted(_STREAM_KEYS))}")
        name = _string(item.get("name", f"stream{i}" if i else "main"), f"{at}.name")
        if name in names:
            raise ConfigError(f"{at}.name: {name!r} is used twice")
        names.add(name)
        model = _string(item.get("model", "default"), f"{at}.model")
        retarget = _string(item.get("retarget", "arkit"), f"{at}.retarget")
        stream = StreamConfig(
            name=name,
            model=model if model in ("default", "audio") else _resolve(model, base),
            retarget=_resolve(retarget, base) if _looks_like_file(retarget) else retarget,
            target_prefix=str(item.get("target_prefix", "")),
            offset=_number(item.get("offset", 0.0), f"{at}.offset", minimum=-MAX_SECONDS, maximum=MAX_SECONDS),
            gain=_number(item.get("gain", 1.0), f"{at}.gain"),
        )
        if "token" in item:
            token = item["token"]
            if not isinstance(token, str) or not 8 <= len(token) <= 256:
                raise ConfigError(f"{at}.token: expected a string of 8-256 characters (a stream's own secret)")
            stream.token = token
        if not 0 < stream.gain <= 100:
            raise ConfigError(f"{at}.gain: expected a number in (0, 100], got {stream.gain!r}")
        outputs = item.get("outputs", [])
        if not isinstance(outputs, list):
            raise ConfigError(f"{at}.outputs: expected a list")
        for j, out in enumerate(outputs):
            stream.outputs.append(_output(out, f"{at}.outputs[{j}]", base))
        config.streams.append(stream)
    return config


def _output(item: Any, at: str, base: Path | None) -> OutputConfig:
    if isinstance(item, str):
        item = {"type": item}
    if not isinstance(item, dict):
        raise ConfigError(f"{at}: expected an object with a type")
    kind = item.get("type")
    if kind not in OUTPUT_TYPES:
        raise ConfigError(f"{at}.type: must be one of {', '.join(OUTPUT_TYPES)}, got {kind!r}")
    unknown = set(item) - _OUTPUT_KEYS[kind]
    if unknown:
        raise ConfigError(f"{at}: unknown key(s) {', '.join(sorted(unknown))} for a {kind} output")
    out = OutputConfig(kind)
    if kind != "ws":
        if "address" in item:
            out.host, out.port = _address(item["address"], f"{at}.address", DEFAULT_PORTS[kind])
        else:
            out.host, out.port = _address(
                {"host": item.get("host", "127.0.0.1"), "port": item.get("port", DEFAULT_PORTS[kind])},
                at,
                DEFAULT_PORTS[kind],
            )
        if out.port == 0:
            raise ConfigError(f"{at}: an output needs a destination port (not 0)")
    for key in ("bundled", "discover", "custom"):
        if key in item:
            if not isinstance(item[key], bool):
                raise ConfigError(f"{at}.{key}: expected true or false")
            out.options[key] = item[key]
    if "max_datagram" in item:
        size = item["max_datagram"]
        if isinstance(size, bool) or not isinstance(size, int) or not 256 <= size <= 65507:
            raise ConfigError(f"{at}.max_datagram: expected bytes in 256-65507 (1472 fits an Ethernet LAN)")
        out.options["max_datagram"] = size
    for key in ("prefix", "subject"):
        if key in item:
            if not isinstance(item[key], str):
                raise ConfigError(f"{at}.{key}: expected a string")
            out.options[key] = item[key]
    if "retarget" in item:
        retarget = _string(item["retarget"], f"{at}.retarget")
        out.options["retarget"] = _resolve(retarget, base) if _looks_like_file(retarget) else retarget
    return out


def load_config(path: str | os.PathLike) -> ServeConfig:
    """Read and validate a config file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read config file: {error}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise ConfigError(f"{path}: bad JSON at line {error.lineno} column {error.colno}: {error.msg}") from None
    return config_from_dict(data, where=str(path), base=path.resolve().parent)


def outputs_from_flags(
    *,
    vmc: str | None = None,
    vrchat: str | None = None,
    livelink: str | None = None,
    vts: str | None = None,
    vmc_bundled: bool = True,
    vrchat_prefix: str = "FT/v2/",
    vts_custom: bool = False,
) -> list[OutputConfig]:
    """Output configs for the ``--vmc/--vrchat/--livelink/--vts HOST:PORT`` flags."""
    outputs = []
    for kind, text in (("vmc", vmc), ("vrchat", vrchat), ("livelink", livelink), ("vts", vts)):
        if text is None:
            continue
        if kind == "vts" and text.strip().lower() == "auto":  # the port from VTube Studio's UDP announcement
            outputs.append(OutputConfig("vts", "127.0.0.1", 0, {"discover": True, **({"custom": True} if vts_custom else {})}))
            continue
        host, port = parse_host_port(text, default_port=DEFAULT_PORTS[kind], what=f"--{kind}")
        if port == 0:
            raise ConfigError(f"--{kind}: a destination port is needed (not 0)")
        out = OutputConfig(kind, host, port)
        if kind == "vmc":
            out.options["bundled"] = vmc_bundled
        if kind == "vrchat":
            out.options["prefix"] = vrchat_prefix
        if kind == "vts" and vts_custom:
            out.options["custom"] = True
        outputs.append(out)
    return outputs


def config_from_flags(
    *,
    config: str | os.PathLike | None = None,
    stream: str = "main",
    model: str | None = None,
    retarget: str | None = None,
    gain: float | None = None,
    fps: float | None = None,
    lookahead: float | None = None,
    ws: str | None = None,
    osc_in: str | None = None,
    stdin: bool = False,
    token: str | None = None,
    limits: dict[str, float] | None = None,
    vmc: str | None = None,
    vrchat: str | None = None,
    livelink: str | None = None,
    vts: str | None = None,
    vmc_bundled: bool = True,
    vrchat_prefix: str = "FT/v2/",
    default_ws: bool = True,
    insecure_public_bind: bool = False,
    vts_custom: bool = False,
) -> ServeConfig:
    """The config of a command line: a config file (or one stream) with the flags merged in.

    Parameters
    ----------
    config : path, optional
        A config file (``--config``); without it, one stream named *stream*.
    stream : str, default "main"
        Name of that stream.
    model, retarget : str, optional
        Model file and rig mapping of the first stream (``--model``,
        ``--retarget``); default the file's, else the embedded model and "arkit".
    gain, fps, lookahead : float, optional
        Override the first stream's gain and the file's fps and lookahead.
    ws, osc_in : str, optional
        ``HOST:PORT`` of the WebSocket server and of the OSC input.
    stdin : bool, default False
        Messages also come from stdin (then no WebSocket server is implied).
    token : str, optional
        WebSocket token (else the file's).
    limits : dict, optional
        ``max_clients``, ``max_message_bytes``, ``events_per_second``
        (``None`` values are ignored); each must be positive.
    vmc, vrchat, livelink, vts : str, optional
        ``HOST:PORT`` outputs added to the first stream (see
        :func:`outputs_from_flags`).
    vmc_bundled : bool, default True
    vrchat_prefix : str, default "FT/v2/"
    vts_custom : bool, default False
        The VTube Studio output also sends every channel as a custom
        parameter ``Dam<channel>`` (``--vts-custom``).
    default_ws : bool, default True
        With no input named (no *ws*, *osc_in* or *stdin*, none in the
        file), serve a WebSocket on 127.0.0.1:8765 (``dam-live serve``;
        ``dam-live say`` has no inputs and passes False).
    insecure_public_bind : bool, default False
        Allow inputs beyond loopback without authentication (else
        :func:`check_exposure` refuses them).

    Without a config file, a WebSocket server means the first stream sends
    its frames there (a ``ws`` output).

    Raises
    ------
    ConfigError
        A bad file, address or limit (naming the flag).
    """
    if config is not None:
        result = load_config(config)
        first = result.streams[0]
        first.model = model or first.model
        first.retarget = retarget or first.retarget
    else:
        result = ServeConfig(streams=[StreamConfig(stream, model or "default", retarget or "arkit")])
        first = result.streams[0]
    if gain is not None:
        first.gain = gain  # checked by the retargeter
    if fps is not None:
        result.fps = _number(fps, "--fps", minimum=1, maximum=MAX_FPS)
    if lookahead is not None:
        result.lookahead = _number(lookahead, "--lookahead", minimum=0, maximum=MAX_SECONDS)
    if ws:
        result.ws = parse_host_port(ws, default_port=DEFAULT_PORTS["ws"], what="--ws")
    if osc_in:
        result.osc_in = parse_host_port(osc_in, default_port=DEFAULT_PORTS["osc_in"], what="--osc-in")
    if token is not None:
        if not token.strip():
            raise ConfigError(
                "--token is empty (or DAM_LIVE_TOKEN is set but empty): give a secret, or leave both out "
                "for no authentication"
            )
        result.token = token
    for key, value in (limits or {}).items():
        if value is None:
            continue
        if not value > 0:
            raise ConfigError(f"--{key.replace('_', '-')} must be positive, got {value!r}")
        result.limits[key] = value
    if default_ws and result.ws is None and not stdin and result.osc_in is None:
        result.ws = ("127.0.0.1", DEFAULT_PORTS["ws"])  # a server needs some input
    first.outputs.extend(
        outputs_from_flags(vmc=vmc, vrchat=vrchat, livelink=livelink, vts=vts, vmc_bundled=vmc_bundled,
                           vts_custom=vts_custom,
                           vrchat_prefix=vrchat_prefix)
    )
    if result.ws is not None and config is None and not any(o.type == "ws" for o in first.outputs):
        first.outputs.append(OutputConfig("ws"))
    result.insecure_public_bind = result.insecure_public_bind or insecure_public_bind
    check_exposure(result)
    return result
