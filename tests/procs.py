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
    selector = selectors.DefaultSelector()
    selector.register(proc.stderr, selectors.EVENT_READ)
    seen = ""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not selector.select(timeout=0.2):
            if proc.poll() is not None:
                break
            continue
        line = proc.stderr.readline().decode("utf-8", "replace")
        if not line:
            break
        seen += line
        match = re.search(pattern, line)
        if match:
            return match, seen
    proc.kill()
    raise AssertionError(f"no line matching {pattern!r}; stderr so far:\n{seen}")
