"""Helpers for tests that run ``python -m dam_live`` as a subprocess."""

from __future__ import annotations

import os
import re
import selectors
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

__all__ = ["ROOT", "start_dam_live", "read_stderr_until"]


def start_dam_live(*args: str, stdin=subprocess.DEVNULL) -> subprocess.Popen:
    """``python -m dam_live ARGS`` from the checkout, stdout and stderr piped."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen(
        [sys.executable, "-m", "dam_live", *args],
        cwd=ROOT, env=env, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )


def read_stderr_until(proc: subprocess.Popen, pattern: str, timeout: float = 30.0) -> tuple[re.Match, str]:
    """Read the child's stderr line by line until *pattern* matches.

    Returns the match and the stderr read so far; kills the child and fails
    the test when the pattern does not come within *timeout* seconds.
    """
    # Raw reads of the pipe's descriptor: a buffered readline() can pull several
    # lines at once, and select() would then wait for bytes already read.
    fd = proc.stderr.fileno()
    selector = selectors.DefaultSelector()
    selector.register(fd, selectors.EVENT_READ)
    seen = ""
    pending = getattr(proc, "_stderr_pending", b"")  # what an earlier call read past its match
    deadline = time.monotonic() + timeout
    chunk = b""
    while True:
        pending += chunk
        *lines, pending = pending.split(b"\n")
        for i, raw in enumerate(lines):
            line = raw.decode("utf-8", "replace") + "\n"
            seen += line
            match = re.search(pattern, line)
            if match:
                proc._stderr_pending = b"".join(r + b"\n" for r in lines[i + 1 :]) + pending
                return match, seen
        if time.monotonic() >= deadline:
            break
        if not selector.select(timeout=0.2):
            if proc.poll() is not None:
                break
            chunk = b""
            continue
        chunk = os.read(fd, 65536)
        if not chunk:
            break
    proc.kill()
    raise AssertionError(f"no line matching {pattern!r}; stderr so far:\n{seen}")
