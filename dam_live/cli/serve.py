"""``dam-live serve``: the live server (phoneme messages in, blend weights out).

Only the command line: the flags are merged into the config
(:func:`dam_live.live.config.config_from_flags`) and the server comes from
:func:`dam_live.live.server.build_server`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import sys
from typing import Any, Callable

from ..errors import ConfigError
from ..live.config import DEFAULT_DRAIN_TIMEOUT, ServeConfig, config_from_flags
from ._outputs import add_output_flags, output_options

__all__ = ["register", "run", "config_from_args"]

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
  --vts [HOST:PORT]     VTube Studio's lip inputs through its plugin API (8001)

Everything binds 127.0.0.1 unless an address says otherwise. A WebSocket
beyond loopback needs --token (or DAM_LIVE_TOKEN), and OSC input beyond
loopback is refused (it has no authentication), unless you pass
--insecure-public-bind. Ctrl-C stops at once. SIGTERM drains, as a replica
behind a load balancer should: new connections are refused (GET /readyz on
the WebSocket port answers 503; GET /healthz stays 200), the streams finish
what they were given (at most --drain-timeout seconds), then WebSocket
clients are closed with code 1012 so that they reconnect, to another
replica; a second SIGTERM stops at once. deploy/ has an HAProxy
configuration and Kubernetes manifests for several replicas. --workers N
uses N cores: the streams of --config are split over N processes behind
the one port, and each connection goes to the process of the stream its
URL names (ws://HOST:PORT/?stream=NAME).

examples:
  dam-live serve
  dam-live serve --ws 127.0.0.1:8765 --vmc 127.0.0.1:39540 --retarget arkit
  dam-live serve --stdin --vrchat 127.0.0.1:9000 < phonemes.jsonl
  dam-live serve --config avatars.json
  dam-live serve --config avatars.json --workers 4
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
    add_output_flags(outputs, vrchat_prefix=True)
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
    safety.add_argument(
        "--token",
        help="shared secret WebSocket clients must send; other users of this machine can read a command line, "
        "so prefer the environment variable DAM_LIVE_TOKEN (an empty one is an error, not 'no token')",
    )
    safety.add_argument(
        "--insecure-public-bind", action="store_true",
        help="allow a WebSocket beyond 127.0.0.1 without --token, and OSC input beyond 127.0.0.1 (OSC has no "
        "authentication): anyone who can reach them can drive the avatars. Refused without this flag",
    )
    safety.add_argument("--max-clients", type=int, help="WebSocket clients at once (default: 8)")
    safety.add_argument("--max-message-bytes", type=int, help="largest inbound message (default: 65536)")
    safety.add_argument("--events-per-second", type=float, help="phoneme events per second per client (default: 200)")
    replica = parser.add_argument_group("running as one of several replicas (deploy/)")
    replica.add_argument(
        "--drain-timeout", type=float, default=DEFAULT_DRAIN_TIMEOUT, metavar="S",
        help="on SIGTERM, wait at most S seconds for the streams to finish speaking before closing the "
        f"WebSocket clients (code 1012: reconnect) (default: {DEFAULT_DRAIN_TIMEOUT:g})",
    )
    replica.add_argument(
        "--workers", type=int, default=1, metavar="N",
        help="spread the streams over N processes (cores): stream i of --config goes to worker i %% N, and each "
        "WebSocket connection is handed to the worker of the stream its URL names (ws://HOST:PORT/?stream=NAME; "
        "no name: the first stream's). Limits apply per worker; not with --stdin or --osc-in (default: 1)",
    )
    replica.add_argument(
        "--instance", metavar="NAME",
        help="this replica's name, sent in every WebSocket welcome as \"server\" (default: the host name)",
    )
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.set_defaults(handler=run)


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    """The flags as a :class:`~dam_live.live.config.ServeConfig` (over ``--config`` if given)."""
    return config_from_flags(
        config=args.config, stream=args.stream, model=args.model, retarget=args.retarget, gain=args.gain,
        fps=args.fps, lookahead=args.lookahead, ws=args.ws, osc_in=args.osc_in, stdin=args.stdin,
        token=args.token if args.token is not None else os.environ.get("DAM_LIVE_TOKEN"),
        limits={"max_clients": args.max_clients, "max_message_bytes": args.max_message_bytes,
                "events_per_second": args.events_per_second},
        insecure_public_bind=args.insecure_public_bind, **output_options(args),
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    import asyncio  # here: every dam-live command imports this module

    if not (math.isfinite(args.drain_timeout) and args.drain_timeout >= 0):
        raise ConfigError(f"--drain-timeout must be >= 0 seconds, got {args.drain_timeout!r}")
    config = config_from_args(args)
    if args.workers != 1:
        return asyncio.run(_serve_workers(args, config))
    return asyncio.run(_serve(args, config))


async def _start(server: Any, *, stop: Callable[[], None], drain: Callable[[], None]) -> None:
    """SIGINT stops, SIGTERM drains; then start *server* (a LiveServer or a
    WorkerPool), closing it again if that fails (a socket that cannot be
    opened is a ConfigError)."""
    import asyncio

    loop = asyncio.get_running_loop()
    for sig, handler in {signal.SIGINT: stop, signal.SIGTERM: drain}.items():
        try:
            loop.add_signal_handler(sig, handler)
        except (NotImplementedError, RuntimeError):  # not on this platform / thread
            pass
    try:
        await server.start()
    except OSError as error:
        await server.close()
        raise ConfigError(f"cannot open a socket: {error.strerror or error}") from None
    except BaseException:
        await server.close()
        raise


async def _serve(args: argparse.Namespace, config: ServeConfig) -> int:
    from ..live.clock import MonotonicClock
    from ..live.inputs import OscInSource
    from ..live.server import build_server, freeze_heap

    server = build_server(config, clock=MonotonicClock(), stdin=args.stdin)
    if server.ws is not None:
        server.ws.instance = args.instance if args.instance else socket.gethostname()
    await _start(server, stop=server.stop, drain=lambda: server.drain(args.drain_timeout))
    freeze_heap()  # full garbage collections then skip what start-up made (no frame-long pauses)
    runner = server.runner
    parts = []
    if server.ws is not None:
        parts.append(f"ws {server.ws.url}")
    for source in server.sources:
        if isinstance(source, OscInSource):
            parts.append(f"osc-in udp://{source.host}:{source.port}")
    if args.stdin:
        parts.append("stdin")
    names = ", ".join(s.name for s in runner.specs)
    print(
        f"dam-live serve: listening on {'; '.join(parts)} | streams: {names} | "
        f"{runner.fps:g} fps, lookahead {runner.lookahead:g} s",
        file=sys.stderr, flush=True,
    )
    try:
        await server.run(duration=args.duration)
    finally:
        await server.close()
        how = "drained" if server.draining else "stopped"
        print(f"dam-live serve: {how} {json.dumps(server.summary())}", file=sys.stderr, flush=True)
    return 0


async def _serve_workers(args: argparse.Namespace, config: ServeConfig) -> int:
    from ..live.clock import DEFAULT_FPS
    from ..live.runner import DEFAULT_LOOKAHEAD
    from ..live.workers import WorkerPool

    if args.stdin:
        raise ConfigError("--workers cannot split stdin over processes: drop --stdin, or --workers")
    pool = WorkerPool(
        config, workers=args.workers, instance=args.instance or socket.gethostname(),
        drain_timeout=args.drain_timeout, duration=args.duration,
    )  # fmt: skip
    await _start(pool, stop=pool.stop, drain=pool.drain)
    def share(names: list[str]) -> str:
        return ", ".join(names) if len(names) <= 4 else f"{', '.join(names[:3])} and {len(names) - 3} more"

    shares = "; ".join(f"w{i}: {share([s.name for s in plan.streams])}" for i, plan in enumerate(pool.plans))
    lookahead = DEFAULT_LOOKAHEAD if config.lookahead is None else config.lookahead
    print(
        f"dam-live serve: listening on ws {pool.url} | {len(pool.plans)} workers ({shares}) | "
        f"{config.fps or DEFAULT_FPS:g} fps, lookahead {lookahead:g} s",
        file=sys.stderr, flush=True,
    )
    try:
        code = await pool.run()
    finally:
        await pool.close()
        how = "drained" if pool.draining and not pool.stopping else "stopped"
        print(f"dam-live serve: {how} {json.dumps(pool.stats())}", file=sys.stderr, flush=True)
    return code
