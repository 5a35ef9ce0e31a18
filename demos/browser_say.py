#!/usr/bin/env python3
"""Text to a talking head in the browser.

Serves the browser client (clients/web) over HTTP, prints its URL, and
speaks each sentence with ``dam-live say TEXT --ws HOST:PORT``: espeak-ng
makes the speech and its phoneme timing, dam_live turns the phonemes into
ARKit weights at 60 fps, and the page draws them. Open the URL first (or
pass --open); each sentence waits up to --wait seconds for the page.

By default the speech plays on this machine's sound device (that is what
``dam-live say`` does). With --browser-audio the demo runs the same
pipeline in-process instead and also sends the speech to the page as an
``audio`` message (clients/web/README.md), so the browser plays it in step
with the face.

examples:
  python demos/browser_say.py "Hello, I am a talking head."
  python demos/browser_say.py --open --browser-audio
  python demos/browser_say.py --http 127.0.0.1:0 --ws 127.0.0.1:0 --once "Quick test"
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import functools
import http.server
import json
import os
import subprocess
import sys
import threading
import webbrowser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WEB = ROOT / "clients" / "web"
DEFAULT_TEXT = "Hello! I am a talking head, and my mouth moves with the words I say."


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


def serve_static(directory: Path, host: str, port: int) -> http.server.ThreadingHTTPServer:
    """Serve *directory* over HTTP on a daemon thread; returns the server (read server_address)."""
    handler = functools.partial(_QuietHandler, directory=str(directory))
    httpd = http.server.ThreadingHTTPServer((host, port), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True, name="static files").start()
    return httpd


def host_port(text: str, what: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not port.isdigit():
        raise SystemExit(f"browser_say: {what} must be HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)


def free_port(host: str) -> int:
    import socket

    with socket.socket() as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


def say_with_cli(text: str, ws: tuple[str, int], args: argparse.Namespace) -> int:
    """``dam-live say TEXT --ws HOST:PORT --wait-client S`` as a subprocess."""
    command = [sys.executable, "-m", "dam_live", "say", text, "--ws", f"{ws[0]}:{ws[1]}",
               "--wait-client", str(args.wait), "--quiet"]  # fmt: skip
    if args.no_audio:
        command.append("--no-audio")
    if args.token:
        command += ["--token", args.token]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    return subprocess.run(command, env=env).returncode


async def say_in_process(text: str, ws: tuple[str, int], args: argparse.Namespace) -> int:
    """The ``dam-live say`` pipeline in this process, plus an ``audio`` message to the page."""
    sys.path.insert(0, str(ROOT))
    from dam_live import kernels
    from dam_live.live.clock import MonotonicClock
    from dam_live.live.espeak import speak
    from dam_live.live.runner import LiveRunner, LiveServer, StreamSpec, WebSocketOutput
    from dam_live.live.websocket import FrameServer
    from dam_live.model import load_default_model
    from dam_live.wire.messages import PhonemesMessage, UtteranceMessage

    speech = speak(text)
    kernels.warm_up()
    clock = MonotonicClock()
    spec = StreamSpec("say", load_default_model(), outputs=[WebSocketOutput()])
    runner = LiveRunner([spec], t0=clock.now())
    server = LiveServer(runner, clock=clock, ws=FrameServer(host=ws[0], port=ws[1], token=args.token))
    await server.start()
    try:
        waited = 0.0
        while not server.ws.formats_in_use() and waited < args.wait:
            await asyncio.sleep(0.05)
            waited += 0.05
        if not server.ws.formats_in_use():
            print("browser_say: no page connected; speaking anyway", file=sys.stderr, flush=True)
        # Phoneme time 0 is 0.3 s from now on the stream clock: time for the
        # page to receive and schedule the audio before the first sound.
        start = runner.stream_time(clock.now()) + 0.3
        runner.handle_message(UtteranceMessage(None, start), now=clock.now(), client="demo")
        pending = list(speech.events)

        def feed(_result=None) -> None:
            # Phonemes go in one second ahead, as a live TTS bridge would send them.
            ahead = runner.stream_time(clock.now()) - start + 1.0
            batch = []
            while pending and pending[0].start <= ahead:
                batch.append(pending.pop(0))
            if batch:
                runner.handle_message(PhonemesMessage(None, tuple(batch)), now=clock.now(), client="demo")

        feed()
        audio = {
            "type": "audio", "stream": "say", "t": round(start, 6), "rate": int(speech.sample_rate),
            "channels": 1, "encoding": "pcm_s16le",
            "data": base64.b64encode(speech.pcm.astype("<i2").tobytes()).decode("ascii"),
        }  # fmt: skip
        server.ws.broadcast_message(json.dumps(audio))
        end = start + speech.duration + runner.lookahead + 0.3
        server.on_tick = feed
        await server.run(until=lambda: runner.stream_time(clock.now()) >= end)
    finally:
        await server.close()
    print(f"browser_say: said {speech.duration:.2f} s, {len(speech.events)} phonemes", file=sys.stderr, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="browser_say.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("text", nargs="*", help=f"sentences to say (default: {DEFAULT_TEXT!r})")
    parser.add_argument("--http", default="127.0.0.1:8000", metavar="HOST:PORT",
                        help="where to serve clients/web (default 127.0.0.1:8000; port 0: any free port)")
    parser.add_argument("--ws", default="127.0.0.1:8765", metavar="HOST:PORT",
                        help="WebSocket address of the server (default 127.0.0.1:8765; port 0: any free port)")
    parser.add_argument("--wait", type=float, default=60.0, metavar="S",
                        help="seconds each sentence waits for the page to connect (default 60)")
    parser.add_argument("--open", action="store_true", help="open the page in the default browser")
    parser.add_argument("--once", action="store_true", help="exit after the sentences given (no prompt)")
    parser.add_argument("--browser-audio", action="store_true",
                        help="send the speech to the page (audio message) instead of playing it here")
    parser.add_argument("--no-audio", action="store_true", help="no sound at all (dam-live say --no-audio)")
    parser.add_argument("--token", help="shared secret the page must send (added to the URL)")
    args = parser.parse_args(argv)

    http_host, http_port = host_port(args.http, "--http")
    ws_host, ws_port = host_port(args.ws, "--ws")
    if ws_port == 0:
        ws_port = free_port(ws_host)  # fixed for the whole session: the page reconnects to it
    httpd = serve_static(WEB, http_host, http_port)
    page = f"http://{http_host}:{httpd.server_address[1]}/index.html?ws=ws://{ws_host}:{ws_port}/"
    if args.token:
        page += f"&token={args.token}"
    print(f"browser_say: open {page}", flush=True)
    if args.open:
        webbrowser.open(page)

    sentences = args.text or [DEFAULT_TEXT]
    status = 0
    try:
        while sentences:
            text = sentences.pop(0)
            print(f"browser_say: saying {text!r}", flush=True)
            if args.browser_audio and not args.no_audio:
                try:
                    status = asyncio.run(say_in_process(text, (ws_host, ws_port), args)) or status
                except Exception as error:  # a DamLiveError (no espeak-ng, port in use, ...)
                    print(f"browser_say: error: {error}", file=sys.stderr)
                    status = 1
            else:
                status = say_with_cli(text, (ws_host, ws_port), args) or status
            if not sentences and not args.once and sys.stdin.isatty():
                line = input("browser_say: another sentence (empty to quit)> ").strip()
                if line:
                    sentences.append(line)
    except (KeyboardInterrupt, EOFError):
        print()
    finally:
        httpd.shutdown()
        httpd.server_close()
    return status


if __name__ == "__main__":
    sys.exit(main())
