"""The code keeps the format and passes the lint checks that pyproject's [tool.ruff] sets."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize("command", [["format", "--check", "--diff"], ["check"]])
def test_ruff(command):
    r = subprocess.run([sys.executable, "-m", "ruff", *command, "."], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, (
        f"ruff {' '.join(command)} found (fix with `ruff format .` / `ruff check --fix .`):\n"
        + (r.stdout + r.stderr)[-4000:]
    )
