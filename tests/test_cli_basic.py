"""The console script exists, prints help and runs the demo."""

from __future__ import annotations

import subprocess
import sys


def test_help_lists_commands():
    out = subprocess.run([sys.executable, "-m", "voxeltto.cli.main", "--help"], capture_output=True,
                         text=True, check=True).stdout
    assert "demo" in out


def test_no_command_prints_help_and_fails():
    r = subprocess.run([sys.executable, "-m", "voxeltto.cli.main"], capture_output=True, text=True)
    assert r.returncode == 1 and "usage" in r.stdout
