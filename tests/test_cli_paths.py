"""The output-path check commands make before they work."""

from __future__ import annotations

import os

import pytest

from dam_live.cli._paths import check_output_path
from dam_live.errors import ConfigError


def test_a_writable_file_path_passes(tmp_path):
    assert check_output_path(tmp_path / "m.json", "--out") == tmp_path / "m.json"
    assert check_output_path("m.json", "--out").name == "m.json"  # the working folder


def test_missing_folders_folders_and_read_only_folders_name_the_flag(tmp_path):
    with pytest.raises(ConfigError, match=r"--out .*does not exist"):
        check_output_path(tmp_path / "missing" / "m.json", "--out")
    with pytest.raises(ConfigError, match=r"--wav .*is a folder"):
        check_output_path(tmp_path, "--wav")


def test_a_read_only_folder_names_the_flag(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):  # root writes anywhere
            pytest.skip("running as root: every folder is writable")
        with pytest.raises(ConfigError, match="not writable"):
            check_output_path(locked / "m.json", "--out")
    finally:
        locked.chmod(0o700)
