"""``dam-live web``: the packaged browser client over real HTTP on loopback."""

from __future__ import annotations

import subprocess
import urllib.request
from pathlib import Path

import pytest

from dam_live.cli.web import client_folder
from procs import ROOT, read_stderr_until, start_dam_live


def test_the_client_ships_inside_the_package():
    folder = Path(str(client_folder()))
    for name in ("index.html", "main.js", "dam_live.js", "face.js", "audio.js", "style.css"):
        assert (folder / name).is_file(), name
    # the package's copy is the repository's clients/web (not a stale duplicate)
    assert (folder / "main.js").read_bytes() == (ROOT / "clients" / "web" / "main.js").read_bytes()


@pytest.mark.slow  # a subprocess
def test_web_serves_the_page_and_its_modules_and_prints_the_url():
    proc = start_dam_live("web", "--port", "0", "--ws", "ws://127.0.0.1:9999")
    try:
        match, _ = read_stderr_until(proc, r"open (http://127\.0\.0\.1:(\d+)/)\?ws=ws://127\.0\.0\.1:9999")
        base = match.group(1)
        with urllib.request.urlopen(base, timeout=10) as response:
            page = response.read().decode()
        assert response.status == 200 and "main.js" in page
        with urllib.request.urlopen(base + "main.js", timeout=10) as response:
            # ES modules load only with a JavaScript MIME type
            assert "javascript" in response.headers["Content-Type"]
            assert b"DamLiveClient" in response.read()
        with pytest.raises(urllib.error.HTTPError) as missing:
            urllib.request.urlopen(base + "nope.js", timeout=10)
        assert missing.value.code == 404
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.slow  # a subprocess
def test_web_path_prints_the_folder_and_a_busy_port_is_a_clear_error():
    out = subprocess.run([*_cli(), "web", "--path"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 0 and (Path(out.stdout.strip()) / "index.html").is_file()
    proc = start_dam_live("web", "--port", "0")
    try:
        match, _ = read_stderr_until(proc, r"open http://127\.0\.0\.1:(\d+)/")
        busy = subprocess.run([*_cli(), "web", "--port", match.group(1)], capture_output=True, text=True,
                              timeout=60, cwd=ROOT)
        assert busy.returncode != 0 and "cannot listen on 127.0.0.1:" in busy.stderr
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _cli() -> list[str]:
    import sys

    return [sys.executable, "-m", "dam_live"]
