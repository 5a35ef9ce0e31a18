"""Checks of the files a command will write, made before any work is done."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import ConfigError

__all__ = ["check_output_path"]


def check_output_path(path: str | os.PathLike, flag: str) -> Path:
    """*path* as a Path, or ConfigError naming *flag* when it cannot be written:
    its folder is missing or not writable, or it is a folder itself."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: is a folder; give a file name")
    if not folder.is_dir():
        raise ConfigError(f"{flag} {path}: the folder {folder} does not exist (create it first)")
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"{flag} {path}: the folder {folder} is not writable")
    return path
