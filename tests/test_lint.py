"""The house style (ruff's rules and format, configured in pyproject.toml) holds for all Python
in the repo."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_is_clean() -> None:
    ruff = Path(sys.executable).parent / 'ruff'
    out = subprocess.run(
        [str(ruff), 'check', 'ros_ws/src', 'training', 'tests', 'bench', 'scripts'],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_ruff_format_is_clean() -> None:
    ruff = Path(sys.executable).parent / 'ruff'
    out = subprocess.run(
        [str(ruff), 'format', '--check', 'ros_ws/src', 'training', 'tests', 'bench', 'scripts'],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr
