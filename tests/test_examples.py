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


def test_cart_pole_example():
    """Hard limits conflict and the myopic least violation runs away; a priority decides which
    limit gives way; a soft cart limit keeps every step feasible and the pole within its limit."""
    out = _run("cart_pole.py")
    rows = {}
    for line in out.splitlines():
        m = re.match(
            r"(.+?) +infeasible +(\d+) +max p +(-?[\d.]+) +max \|theta\| +(-?[\d.]+) +final p "
            r"+(-?[\d.]+) +gave way (.*)",
            line,
        )
        assert m, line
        rows[m.group(1)] = (int(m.group(2)), float(m.group(3)), float(m.group(4)), m.group(6))
    assert rows["unfiltered"][1] > 1.0 and rows["unfiltered"][2] > 0.2  # both limits broken
    n, p, th, gave = rows["both hard, one priority"]
    assert n > 0 and "psi2[cart]" in gave
    n, p, th, gave = rows["cart first (priority)"]
    assert n > 0 and th > 0.2 and "psi2[angle_max]" in gave  # the angle gave way
    n, p, th, gave = rows["soft cart (rho=1e3), hard angle"]
    assert n == 0 and th <= 0.2 + 1e-9 and p > 1.0 and gave == "-"
