"""``dam-live serve``: the live server (phoneme messages in, blend weights out)."""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["register", "run"]

_DESCRIPTION = """\
Run the live lip-sync server: timed phonemes in (WebSocket, stdin or OSC),
blend-shape weights out at a fixed frame rate (WebSocket, VMC, VRChat OSC,
Unreal Live Link), for one or more named streams (avatars).

Inputs (messages are documented in clients/PROTOCOL.md):
  --ws HOST:PORT      WebSocket: phoneme messages in, frames out
                      (the default, 127.0.0.1:8765, when no input is named)
  --stdin             JSON Lines on stdin; replies go to stdout
  --osc-in HOST:PORT  OSC over UDP (/dam/phoneme, /dam/json, ...)

Outputs for the default stream (more per stream with --config):
  --vmc HOST:PORT       VMC blend shapes (VSeeFace 39540, VNyan, Warudo, 39539)
  --vrchat HOST:PORT    VRChat avatar parameters FT/v2/... (9000)
  --livelink HOST:PORT  Live Link Face packets for Unreal (11111)

Everything binds 127.0.0.1 unless an address says otherwise; use --token
when binding beyond loopback. Stop with Ctrl-C (or SIGTERM).

examples:
  dam-live serve
  dam-live serve --ws 127.0.0.1:8765 --vmc 127.0.0.1:39540 --retarget arkit
  dam-live serve --stdin --vrchat 127.0.0.1:9000 < phonemes.jsonl
  dam-live serve --config avatars.json
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="live server: phoneme messages in, blend weights out (WebSocket, VMC, VRChat, Live Link)",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    inputs = parser.add_argument_group("inputs")
    inputs.add_argument("--ws", metavar="HOST:PORT", help="WebSocket server address (port 0: any free port)")
    inputs.add_argument("--stdin", action="store_true", help="read JSON Lines messages from stdin")
    inputs.add_argument("--osc-in", metavar="HOST:PORT", help="receive OSC messages on this UDP address")
    outputs = parser.add_argument_group("outputs (default stream)")
    outputs.add_argument("--vmc", metavar="HOST:PORT", help="send VMC blend shapes here")
    outputs.add_argument("--vmc-unbundled", action="store_true", help="one datagram per VMC message (VNyan)")
    outputs.add_argument("--vrchat", metavar="HOST:PORT", help="send VRChat avatar parameters here")
    outputs.add_argument("--vrchat-prefix", default="FT/v2/", help='VRChat parameter prefix (default: "FT/v2/")')
    outputs.add_argument("--livelink", metavar="HOST:PORT", help="send Live Link Face packets here")
    timing = parser.add_argument_group("timing")
    timing.add_argument("--fps", type=float, help="frames per second (default: 60)")
    timing.add_argument(
        "--lookahead", type=float, metavar="S",
        help="seconds a phoneme must arrive before the mouth shows it (default: 0.1)",
    )
    parser.add_argument("--config", metavar="FILE", help="JSON config with several streams (see clients/PROTOCOL.md)")
    parser.add_argument("--model", metavar="FILE", help="model file of the default stream (default: embedded)")
    parser.add_argument(
        "--retarget", metavar="PRESET|FILE",
        help="rig mapping of the default stream: arkit, arkit_camel, vrm0, vrm1, oculus, vrchat or a mapping file",
    )
    parser.add_argument(
        "--gain", type=float, metavar="G",
        help="multiply the default stream's weights before the clamp (mouth sensitivity; default 1; "
        "the embedded GRID-trained model opens the jaw to about 0.4, try 1.5-2 for a livelier rig)",
    )
    parser.add_argument("--stream", default="main", metavar="NAME", help='name of the default stream (default: "main")')
    safety = parser.add_argument_group("limits")
    safety.add_argument("--token", help="shared secret WebSocket clients must send (or env DAM_LIVE_TOKEN)")
    safety.add_argument("--max-clients", type=int, help="WebSocket clients at once (default: 8)")
    safety.add_argument("--max-message-bytes", type=int, help="largest inbound message (default: 65536)")
    safety.add_argument("--events-per-second", type=float, help="phoneme events per second per client (default: 200)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.set_defaults(handler=run)


def build(args: argparse.Namespace):
    """(ServeConfig, list of StreamSpec, WebSocketOutput or None) from the flags."""
    from ..errors import ConfigError
    from ..live.config import (
        DEFAULT_PORTS,
        OutputConfig,
        ServeConfig,
        StreamConfig,
        build_stream_specs,
        load_config,
        outputs_from_flags,
        parse_host_port,
    )
    from ..live.runner import WebSocketOutput

    if args.config:
        config = load_config(args.config)
        if args.model or args.retarget:
            first = config.streams[0]
            first.model = args.model or first.model
            first.retarget = args.retarget or first.retarget
    else:
        config = ServeConfig(streams=[StreamConfig(args.stream, args.model or "default", args.retarget or "arkit")])
    if args.gain is not None:
        config.streams[0].gain = args.gain  # checked by the retargeter
    if args.fps is not None:
        config.fps = args.fps
    if args.lookahead is not None:
        config.lookahead = args.lookahead
    if args.ws:
        config.ws = parse_host_port(args.ws, default_port=DEFAULT_PORTS["ws"], what="--ws")
    if args.osc_in:
        config.osc_in = parse_host_port(args.osc_in, default_port=DEFAULT_PORTS["osc_in"], what="--osc-in")
    config.token = args.token or os.environ.get("DAM_LIVE_TOKEN") or config.token
    for key in ("max_clients", "max_message_bytes", "events_per_second"):
        value = getattr(args, key)
        if value is not None:
            if not value > 0:
                raise ConfigError(f"--{key.replace('_', '-')} must be positive, got {value!r}")
            config.limits[key] = value
    if config.ws is None and not args.stdin and config.osc_in is None:
        config.ws = ("127.0.0.1", DEFAULT_PORTS["ws"])  # a server needs some input
    first = config.streams[0]
    first.outputs.extend(
        outputs_from_flags(
            vmc=args.vmc, vrchat=args.vrchat, livelink=args.livelink,
            vmc_bundled=not args.vmc_unbundled, vrchat_prefix=args.vrchat_prefix,
        )
    )
    if config.ws is not None and not args.config and not any(o.type == "ws" for o in first.outputs):
        first.outputs.append(OutputConfig("ws"))
    ws_output = WebSocketOutput() if config.ws is not None else None
    if ws_output is None and any(o.type == "ws" for s in config.streams for o in s.outputs):
        raise ConfigError("a stream has a ws output but no WebSocket server is configured (--ws or \"ws\")")
    specs = build_stream_specs(config, fps=config.fps or 60.0, ws_output=ws_output)
    return config, specs, ws_output


def run(args: argparse.Namespace) -> int:
    import asyncio

    config, specs, ws_output = build(args)
    return asyncio.run(_serve(args, config, specs))


async def _serve(args: argparse.Namespace, config, specs) -> int:
    import asyncio
    import json
    import signal

    from .. import kernels
    from ..live.clock import MonotonicClock
    from ..live.config import make_frame_server
    from ..live.runner import DEFAULT_LOOKAHEAD, LiveRunner, LiveServer
    from ..live.inputs import OscInSource, StdinSource

    kernels.warm_up()  # before t0, so the first ticks are not late
    clock = MonotonicClock()
    runner_limits = {k: config.limits[k] for k in ("max_message_bytes", "events_per_second") if k in config.limits}
    if "max_events" in config.limits:
        runner_limits["max_events"] = config.limits["max_events"]
    runner = LiveRunner(
        specs,
        t0=clock.now(),
        fps=config.fps or 60.0,
        lookahead=DEFAULT_LOOKAHEAD if config.lookahead is None else config.lookahead,
        **runner_limits,
    )
    ws = None
    if config.ws is not None:
        ws = make_frame_server(*config.ws, token=config.token, limits=config.limits, clock=clock)
    sources = []
    if args.stdin:
        sources.append(StdinSource())
    osc = None
    if config.osc_in is not None:
        from ..live.config import is_loopback

        if not is_loopback(config.osc_in[0]):
            import logging

            logging.getLogger(__name__).warning(
                "OSC input on %s: UDP has no token, anyone who can reach it can drive the avatar", config.osc_in[0]
            )
        osc = OscInSource(host=config.osc_in[0], port=config.osc_in[1])
        sources.append(osc)
    server = LiveServer(runner, clock=clock, ws=ws, sources=sources)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, server.stop)
        except (NotImplementedError, RuntimeError):  # not on this platform / thread
            pass
    try:
        await server.start()
    except OSError as error:
        await server.close()
        from ..errors import ConfigError

        raise ConfigError(f"cannot open a socket: {error.strerror or error}") from None
    parts = []
    if ws is not None:
        parts.append(f"ws {ws.url}")
    if osc is not None:
        parts.append(f"osc-in udp://{osc.host}:{osc.port}")
    if args.stdin:
        parts.append("stdin")
    names = ", ".join(s.name for s in specs)
    print(
        f"dam-live serve: listening on {'; '.join(parts)} | streams: {names} | "
        f"{runner.fps:g} fps, lookahead {runner.lookahead:g} s",
        file=sys.stderr, flush=True,
    )
    try:
        await server.run(duration=args.duration)
    finally:
        await server.close()
        stats = runner.stats()
        summary = {
            "ticks": stats["clock"]["ticks"],
            "skipped": stats["clock"]["skipped"],
            "messages": stats["counters"].get("messages", 0),
            "events": stats["counters"].get("events", 0),
            "rejected": stats["counters"].get("rejected", 0),
            "errors": stats["errors"],
        }
        print(f"dam-live serve: stopped {json.dumps(summary)}", file=sys.stderr, flush=True)
    return 0
