"""The speed a user gets by default, for ``dtcbf bench``: cold start, warm start, no stalls.

Each figure is measured in fresh processes, as a user meets it:

* ``reproduce_all_cold_s``: ``dtcbf reproduce all`` with empty caches (the shipped kernels
  loaded where they apply, ``shipped``; every other kernel compiled), then
  ``reproduce_all_cached_s`` again with them, and ``reproduce_all_cold_unshipped_s`` with
  empty caches and the shipped kernels ignored (every kernel compiled);
* a new user's script (:data:`USER_SCRIPT`: a 4-state Euler unicycle written with NumPy, an
  obstacle HOCBF of order 2 whose barrier reads a settings object's attributes, two speed
  limits) run three times: with empty caches (``cold``), with the library's kernels cached but
  the structure new (``new_structure``: after ``dtcbf warmup`` on a machine), and with both
  cached (``warm``); and once more with empty caches and the shipped kernels ignored
  (``user_cold_unshipped``, ``DTCBF_NO_SHIPPED=1``: what a machine the shipped kernels do not
  apply to meets, :mod:`dtcbf.engines.compiled.shipped`). Each run reports the seconds to import and build, its first
  ``simulate`` of 300 steps, the engine it ran on, ``simulate``'s recorded median step, and a
  plain ``solve`` loop of 300 steps on a second filter without ``prepare()``: its median, its
  largest step from the second on, and the median of the same loop prepared (the steady cost).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["USER_SCRIPT", "measure_startup"]

USER_SCRIPT = """
import json, sys, time
t0 = time.perf_counter()
import numpy as np
import dtcbf
from types import SimpleNamespace

cfg = SimpleNamespace(ox=SHIFT + 2.0, oy=0.1, r=0.5, dt=0.1, vmax=1.0)


def step(x, u, k):
    return np.array([x[0] + cfg.dt * x[3] * np.cos(x[2]), x[1] + cfg.dt * x[3] * np.sin(x[2]),
                     x[2] + cfg.dt * u[0], x[3] + cfg.dt * u[1]])


def make():
    system = dtcbf.DiscreteSystem(step, nx=4, nu=2, name="unicycle")
    obstacle = dtcbf.Barrier(lambda x: (x[0] - cfg.ox) ** 2 + (x[1] - cfg.oy) ** 2 - cfg.r ** 2,
                             name="obstacle")
    blocks = [dtcbf.HighOrderCBF(obstacle, gammas=[0.3, 0.3]),
              dtcbf.HighOrderCBF(dtcbf.Barrier(lambda x: cfg.vmax - x[3], name="vmax"),
                                 gammas=[0.5]),
              dtcbf.HighOrderCBF(dtcbf.Barrier(lambda x: x[3] + 0.2, name="vmin"), gammas=[0.5])]
    return system, dtcbf.SafetyFilter(system, blocks, u_min=[-2, -2], u_max=[2, 2])


def nominal(k, x):
    return np.array([-(x[2] - 0.05), 0.8 - x[3]])


system, flt = make()
x0 = np.array([SHIFT + 0.0, 0.0, 0.0, 0.5])
t1 = time.perf_counter()
traj = dtcbf.simulate(system, flt, x0, steps=300, nominal=nominal)
t2 = time.perf_counter()


def loop(f, prepared):
    if prepared:
        f.prepare(x0)
    x, times = x0.copy(), []
    for k in range(300):
        t = time.perf_counter()
        r = f.solve(x, nominal(k, x), k)
        times.append(time.perf_counter() - t)
        x = system.step(x, r.u, k)
    return np.array(times)


plain = loop(make()[1], False)
steady = loop(make()[1], True)
print(json.dumps({
    "import_and_build_s": t1 - t0, "simulate_s": t2 - t1, "engine": flt.engine,
    "simulate_median_us": float(np.median(traj.solve_time)) * 1e6,
    "no_prepare_median_us": float(np.median(plain)) * 1e6,
    "no_prepare_max_after_first_us": float(plain[1:].max()) * 1e6,
    "no_prepare_first_s": float(plain[0]),
    "prepared_median_us": float(np.median(steady)) * 1e6,
}))
"""


def _run(args: list[str], env: dict[str, str]) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    proc = subprocess.run(args, capture_output=True, text=True, check=False, env=env)
    return time.perf_counter() - t0, proc


def _user_run(script: Path, env: dict[str, str]) -> dict[str, Any]:
    wall, proc = _run([sys.executable, str(script)], env)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1:] or ["?"], "wall_s": wall}
    out: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    out["wall_s"] = wall
    out["no_prepare_max_over_median"] = (
        out["no_prepare_max_after_first_us"] / out["no_prepare_median_us"]
    )
    out["simulate_median_over_prepared"] = out["simulate_median_us"] / out["prepared_median_us"]
    return out


def measure_startup(reproduce: bool = True) -> dict[str, Any]:
    """The figures of the module docstring, each in fresh processes with caches of their own
    (a temporary ``NUMBA_CACHE_DIR`` and ``DTCBF_CACHE_DIR``)."""
    from .engines.compiled.shipped import manifest

    doc: dict[str, Any] = {"shipped": manifest() is not None}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"),
                   DTCBF_CACHE_DIR=str(Path(tmp) / "dtcbf"), DTCBF_QUIET="1")  # fmt: skip
        env.pop("DTCBF_ENGINE", None)
        script = Path(tmp) / "user_script.py"
        script.write_text(USER_SCRIPT.replace("SHIFT", "0.0"))
        doc["user_cold"] = _user_run(script, env)
        script.write_text(USER_SCRIPT.replace("SHIFT", "0.0"))  # same file, same code
        doc["user_warm"] = _user_run(script, env)
        # another structure (a constant changed: another kernel), the library's kernels cached
        other = Path(tmp) / "user_script_2.py"
        other.write_text(USER_SCRIPT.replace("SHIFT", "10.0"))
        doc["user_new_structure"] = _user_run(other, env)
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"),
                   DTCBF_CACHE_DIR=str(Path(tmp) / "dtcbf"), DTCBF_QUIET="1",
                   DTCBF_NO_SHIPPED="1")  # fmt: skip
        env.pop("DTCBF_ENGINE", None)
        script = Path(tmp) / "user_script.py"
        script.write_text(USER_SCRIPT.replace("SHIFT", "0.0"))
        doc["user_cold_unshipped"] = _user_run(script, env)
    if reproduce:
        with tempfile.TemporaryDirectory() as tmp:
            env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"),
                       DTCBF_CACHE_DIR=str(Path(tmp) / "dtcbf"), DTCBF_QUIET="1")  # fmt: skip
            cmd = [sys.executable, "-m", "dtcbf.cli", "reproduce", "all", "--out", tmp + "/out"]
            doc["reproduce_all_cold_s"], p1 = _run(cmd, env)
            doc["reproduce_all_cached_s"], p2 = _run(cmd, env)
            env = dict(env, NUMBA_CACHE_DIR=str(Path(tmp) / "numba2"),
                       DTCBF_CACHE_DIR=str(Path(tmp) / "dtcbf2"), DTCBF_NO_SHIPPED="1")  # fmt: skip
            doc["reproduce_all_cold_unshipped_s"], p3 = _run(cmd, env)
            doc["reproduce_all_exit"] = [p1.returncode, p2.returncode, p3.returncode]
    return doc
