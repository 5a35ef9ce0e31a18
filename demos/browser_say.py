#!/usr/bin/env python3
"""Text to a talking head in the browser.

Serves the browser client (clients/web) over HTTP, prints its URL, and
speaks each sentence with ``dam-live say TEXT --ws HOST:PORT``: espeak-ng
makes the speech and its phoneme timing, dam_live turns the phonemes into
ARKit weights at 60 fps, and the page draws them. Open the URL first (or
pass --open); each sentence waits up to --wait seconds for the page.

By default the speech plays on this machine's sound device
(``dam-live say --audio local``). With --browser-audio it goes to the page
instead (``--audio ws``): ``dam-live say`` sends it as an ``audio`` message
(clients/PROTOCOL.md) timed to the frames, and the browser plays it in step
with the face.

examples:
  python demos/browser_say.py "Hello, I am a talking head."
  python demos/browser_say.py --open --browser-audio
  python demos/browser_say.py --http 127.0.0.1:0 --ws 127.0.0.1:0 --once "Quick test"
"""

from __future__ import annotations

import argparse
import functools
import http.server
import os
import socket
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
    with socket.socket() as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


def say_with_cli(text: str, ws: tuple[str, int], args: argparse.Namespace) -> int:
    """``dam-live say TEXT --ws HOST:PORT --wait-client S --audio WHERE`` as a subprocess."""
    command = [sys.executable, "-m", "dam_live", "say", text, "--ws", f"{ws[0]}:{ws[1]}",
               "--wait-client", str(args.wait), "--quiet"]  # fmt: skip
    if args.no_audio:
        command.append("--no-audio")
    else:
        command += ["--audio", "ws" if args.browser_audio else "local"]
    if args.token:
        command += ["--token", args.token]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    return subprocess.run(command, env=env).returncode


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
                        help="send the speech to the page (dam-live say --audio ws) instead of playing it here")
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
