"""The scripts in examples/ run and say what their docstrings promise."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
BOTH_ENGINES = False  # the scripts choose their engine as a user's would


def _run(name: str) -> str:
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    assert "Warning" not in proc.stderr, proc.stderr
    return proc.stdout


def test_moving_obstacle_example():
    out = _run("moving_obstacle.py")
    frozen = re.search(r"frozen k: +(\d+) infeasible .* min h = (-?[\d.]+)", out)
    moving = re.search(r"time-varying: +(\d+) infeasible .* min h = (-?[\d.]+)", out)
    assert frozen and moving, out
    assert frozen.group(1) == "0" and float(frozen.group(2)) < 0  # unsafe, and not reported
    assert moving.group(1) == "0" and float(moving.group(2)) >= 0


def test_example1_example():
    out = _run("example1.py")
    assert "first order:" in out and "all steps feasible: True" in out
