#!/usr/bin/env python3
"""Drive a VMC receiver (VSeeFace, VNyan, Warudo, VMagicMirror...) with dam_live.

Three modes:

  loopback (default)  runs here: a tiny built-in VMC receiver (python-osc) on
                      127.0.0.1 prints the blend shapes that
                      ``dam-live say TEXT --vmc 127.0.0.1:PORT`` sends it.
  listen              only the built-in receiver: point any VMC sender at it.
  send                ``dam-live say TEXT --vmc HOST:PORT`` to a real receiver.

Driving VSeeFace (or a similar app) on your local network:

  1. In the app, enable its VMC / OSC receiver ("VMC protocol receiver" in
     VSeeFace's general settings) and note the port it listens on (39539
     is the usual VMC port; the VMC spec gives 39540 to helper apps that
     talk to a tracking app). Load a model with the blend shapes you send:
     VRM 0.x lip shapes A I U E O (--retarget vrm0) or the 52 ARKit
     "Perfect Sync" shapes (--retarget arkit).
  2. python demos/vmc_receiver.py send "Hello there" --to 192.168.1.20:39539 --retarget vrm0
     (the app's machine address; 127.0.0.1 when it runs on this machine).
  3. For a live stream instead of one sentence:
     dam-live serve --ws 127.0.0.1:8765 --vmc 192.168.1.20:39539 --retarget vrm0
     and send phonemes to the WebSocket (clients/PROTOCOL.md).

Names are case-sensitive; a receiver shows nothing for names its model
lacks. Some receivers cannot take OSC bundles: add --unbundled.

examples:
  python demos/vmc_receiver.py
  python demos/vmc_receiver.py loopback --text "Peter Piper picked a peck" --retarget vrm0
  python demos/vmc_receiver.py listen --port 39539
  python demos/vmc_receiver.py send "Hello" --to 127.0.0.1:39539
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import ThreadingOSCUDPServer

ROOT = Path(__file__).resolve().parents[1]
BLEND_VAL = "/VMC/Ext/Blend/Val"
BLEND_APPLY = "/VMC/Ext/Blend/Apply"
DEFAULT_TEXT = "Hello from dam live. Can you see my mouth move?"


class PrintingReceiver:
    """A VMC blend-shape receiver (python-osc) that prints each applied frame.

    Parameters
    ----------
    host, port : where to listen (port 0: any free port; read :attr:`port`).
    shown : int
        How many of the largest weights each printed line lists.
    every : int
        Print every *every*-th frame (60 fps is a lot of lines).
    out : file, default sys.stdout
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 39539, shown: int = 4, every: int = 3, out=None) -> None:
        self.shown, self.every, self.out = shown, every, out or sys.stdout
        self.pending: dict[str, float] = {}
        self.frames = 0
        self.peak: dict[str, float] = {}
        self.started = time.monotonic()
        self.lock = threading.Lock()
        dispatcher = Dispatcher()
        dispatcher.map(BLEND_VAL, self._value)
        dispatcher.map(BLEND_APPLY, self._apply)
        self.server = ThreadingOSCUDPServer((host, port), dispatcher)
        self.host, self.port = self.server.server_address[:2]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True, name="vmc receiver")

    def start(self) -> "PrintingReceiver":
        self.thread.start()
        return self

    def _value(self, address: str, *args) -> None:
        if len(args) == 2 and isinstance(args[0], str) and isinstance(args[1], (int, float)):
            with self.lock:
                if len(self.pending) < 1024 or args[0] in self.pending:
                    self.pending[args[0]] = float(args[1])

    def _apply(self, address: str, *args) -> None:
        with self.lock:
            frame, self.pending = self.pending, {}
            self.frames += 1
            for name, value in frame.items():
                if value > self.peak.get(name, float("-inf")):
                    self.peak[name] = value
            count = self.frames
        if count % self.every == 0:
            top = sorted(frame.items(), key=lambda item: -item[1])[: self.shown]
            shown = "  ".join(f"{name:<18s} {'#' * int(round(min(max(value, 0), 1) * 10)):<10s} {value:.2f}" for name, value in top)
            self.out.write(f"{time.monotonic() - self.started:6.2f}s frame {count:5d}  {shown}\n")
            self.out.flush()

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()

    def summary(self) -> str:
        top = sorted(self.peak.items(), key=lambda item: -item[1])[:5]
        peaks = ", ".join(f"{name} {value:.2f}" for name, value in top) or "none"
        return f"{self.frames} frames received on udp {self.host}:{self.port}; largest weights: {peaks}"


def say_command(text: str, to: str, args: argparse.Namespace) -> list[str]:
    command = [sys.executable, "-m", "dam_live", "say", text, "--vmc", to, "--retarget", args.retarget, "--quiet"]
    if args.unbundled:
        command.append("--vmc-unbundled")
    if args.no_audio:
        command.append("--no-audio")
    return command


def run_say(command: list[str]) -> int:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    return subprocess.run(command, env=env).returncode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="vmc_receiver.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="mode")

    def common_say(p: argparse.ArgumentParser) -> None:
        p.add_argument("--retarget", default="arkit", help="rig names: arkit (default), vrm0, vrm1, ...")
        p.add_argument("--unbundled", action="store_true", help="one datagram per message (VNyan)")
        p.add_argument("--no-audio", action="store_true", help="do not play the speech here")

    loop = sub.add_parser("loopback", help="built-in receiver + dam-live say on 127.0.0.1 (the default)")
    loop.add_argument("--text", default=DEFAULT_TEXT)
    loop.add_argument("--port", type=int, default=0, help="receiver port (default: any free port)")
    loop.add_argument("--every", type=int, default=3, help="print every N-th frame (default 3)")
    common_say(loop)
    listen = sub.add_parser("listen", help="only the built-in receiver")
    listen.add_argument("--host", default="127.0.0.1", help="interface (0.0.0.0 for the LAN)")
    listen.add_argument("--port", type=int, default=39539)
    listen.add_argument("--seconds", type=float, help="stop after S seconds (default: Ctrl-C)")
    listen.add_argument("--every", type=int, default=3, help="print every N-th frame (default 3)")
    send = sub.add_parser("send", help="dam-live say TEXT to a VMC receiver")
    send.add_argument("text", nargs="?", default=DEFAULT_TEXT)
    send.add_argument("--to", default="127.0.0.1:39539", metavar="HOST:PORT", help="the receiver (default 127.0.0.1:39539)")
    common_say(send)
    args = parser.parse_args(argv)
    if args.mode is None:
        args = parser.parse_args(["loopback", *(argv if argv is not None else sys.argv[1:])])

    if args.mode == "send":
        return run_say(say_command(args.text, args.to, args))
    if args.mode == "listen":
        receiver = PrintingReceiver(host=args.host, port=args.port, every=max(1, args.every)).start()
        print(f"vmc_receiver: listening on udp {receiver.host}:{receiver.port} (Ctrl-C to stop)", flush=True)
        try:
            deadline = None if args.seconds is None else time.monotonic() + args.seconds
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.1)
        except KeyboardInterrupt:
            pass
        finally:
            receiver.stop()
        print(f"vmc_receiver: {receiver.summary()}", flush=True)
        return 0
    receiver = PrintingReceiver(port=args.port, every=max(1, args.every)).start()
    print(f"vmc_receiver: built-in receiver on udp 127.0.0.1:{receiver.port}", flush=True)
    try:
        status = run_say(say_command(args.text, f"127.0.0.1:{receiver.port}", args))
        time.sleep(0.2)  # the last datagrams
    finally:
        receiver.stop()
    print(f"vmc_receiver: {receiver.summary()}", flush=True)
    return status if receiver.frames else 1


if __name__ == "__main__":
    sys.exit(main())
