"""``dam-live web``: serve the browser client that ships inside the package."""

from __future__ import annotations

import argparse
import sys

__all__ = ["register", "client_folder"]

_DESCRIPTION = """\
Serve the browser client (a static page that connects to `dam-live serve`
over WebSocket and animates a face) over HTTP, from the copy that ships
inside the installed package: no checkout needed.

examples:
  dam-live serve --ws 127.0.0.1:8765 &
  dam-live web                      # then open the URL it prints
  dam-live web --path               # print the client's folder and exit
"""


def client_folder():
    """The installed browser client's folder (``index.html`` and its modules)."""
    from importlib import resources

    return resources.files("dam_live.web")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "web",
        help="serve the browser client over HTTP (it connects to dam-live serve --ws)",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1, this machine only)")
    parser.add_argument("--port", type=int, default=8000, help="HTTP port (default: 8000; 0 picks a free one)")
    parser.add_argument(
        "--ws", default="ws://127.0.0.1:8765",
        help="the dam-live serve WebSocket the printed URL points the page at (default: ws://127.0.0.1:8765)",
    )
    parser.add_argument("--path", action="store_true", help="print the client's folder and exit")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import functools
    import http.server
    from urllib.parse import quote

    from ..errors import ConfigError

    folder = client_folder()
    if not (folder / "index.html").is_file():
        raise ConfigError(f"the browser client is missing from this install ({folder}): reinstall dam_live")
    if args.path:
        print(folder)
        return 0
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be 0-65535, got {args.port}")

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, format: str, *values) -> None:  # one line per request is noise here
            pass

    handler = functools.partial(Quiet, directory=str(folder))
    try:
        server = http.server.ThreadingHTTPServer((args.host, args.port), handler)
    except OSError as error:
        raise ConfigError(f"cannot listen on {args.host}:{args.port}: {error.strerror or error}") from None
    host, port = server.server_address[:2]
    print(f"dam-live web: serving the browser client from {folder}", file=sys.stderr)
    print(f"dam-live web: open http://{host}:{port}/?ws={quote(args.ws, safe=':/')} (Ctrl-C stops)",
          file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
