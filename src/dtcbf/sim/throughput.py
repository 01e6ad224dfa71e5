"""Throughput of batched closed loops (``dtcbf bench``'s ``"batch"`` entry).

:func:`measure_batch` runs Sec. V-D's filter (the arm's joint limits by high-order DT-CBFs)
for many scenarios -- h1's gains drawn uniformly in ``[0.2, 1] x [0.05, 1]`` (seeded), the
paper's other gains, bounds and arm: a sweep's points -- with :func:`dtcbf.simulate_batch` in
one process per core, and reports

* ``steps_per_s``: filter steps (scenarios x steps) per second of wall time, all processes
  together, from the first process's start to the last one's end of its
  :func:`~dtcbf.simulate_batch` call (building the filters and their one-time checks
  included; Python start-up and kernel loading before it are not: they are ``startup_s``);
* ``scenarios`` (all processes), ``processes``, ``steps`` per run;
* ``first_pass_us``: the median of a batched step's compiled time per scenario;
* ``batched_scenarios``: the scenarios that ran batched (all of them on the compiled engine;
  none on the host engine, ``DTCBF_ENGINE=host``: those run one at a time);
* ``python_path_share``: the steps finished on a filter's Python path (not decided by the
  first pass, or not batched);
* ``max_du_vs_single``: the largest ``|u_batch - u_single|`` over ``max |u_single|`` of
  ``check`` scenarios run again one at a time by :func:`~dtcbf.simulate`.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

__all__ = ["measure_batch", "scenario_specs"]


def scenario_specs(n: int, seed: int, steps: int | None = None) -> list[Any]:
    """``n`` scenarios of Sec. V-D (the filtered run of each), h1's gains drawn (seeded)."""
    from ..experiments import hocbf
    from ..experiments.arm import ArmSetup

    rng = np.random.default_rng(seed)
    base = hocbf.Config()
    arm = base.arm if steps is None else ArmSetup(**{**base.arm.__dict__, "steps": steps})
    specs = []
    for _ in range(n):
        h1 = (float(rng.uniform(0.2, 1.0)), float(rng.uniform(0.05, 1.0)))
        specs.append(hocbf.run_specs(hocbf.Config(arm=arm, gammas={**base.gammas, "h1": h1}))[0])
    return specs


def _worker(n: int, seed: int, steps: int | None, barrier: Any) -> dict[str, Any]:
    """One process's share: warm up, wait for the others, run the batch."""
    from .batch import simulate_batch

    warm = scenario_specs(2, seed + 1, steps=5)
    simulate_batch(
        [s.filter for s in warm], [s.x0 for s in warm], steps=5, nominal=[s.nominal for s in warm]
    )
    barrier.wait()  # every process has imported and loaded its kernels
    t0 = time.time()
    specs = scenario_specs(n, seed, steps)
    runs = simulate_batch(
        [s.filter for s in specs], [s.x0 for s in specs], steps=specs[0].steps,
        nominal=[s.nominal for s in specs],
    )  # fmt: skip
    t1 = time.time()
    batched = [r for r in runs if r.meta.get("batched")]
    solved = np.concatenate([r.solve_time[r.policy == "optimal"] for r in batched] + [[]])
    python = sum(int(np.sum(r.policy != "optimal")) for r in runs)
    return {
        "start": t0, "end": t1, "steps": sum(r.steps for r in runs),
        "first_pass_us": float(np.median(solved) * 1e6) if solved.size else None,
        "python_steps": python, "u": [r.u for r in runs[:2]], "seed": seed,
        "batched": len(batched),
    }  # fmt: skip


def measure_batch(
    scenarios_per_process: int = 64,
    processes: int | None = None,
    steps: int | None = None,
    seed: int = 0,
    check: int = 2,
) -> dict[str, Any]:
    """The batch throughput of Sec. V-D (module docstring)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from .simulation import simulate

    procs = processes if processes is not None else (os.cpu_count() or 1)
    ctx = multiprocessing.get_context("spawn")
    t_launch = time.time()
    with ctx.Manager() as manager, ProcessPoolExecutor(procs, mp_context=ctx) as pool:
        barrier = manager.Barrier(procs)
        futs = [
            pool.submit(_worker, scenarios_per_process, seed + 100 * p, steps, barrier)
            for p in range(procs)
        ]
        parts = [f.result() for f in futs]
    begin = min(p["start"] for p in parts)
    end = max(p["end"] for p in parts)
    total = sum(p["steps"] for p in parts)
    worst = 0.0
    specs = scenario_specs(scenarios_per_process, parts[0]["seed"], steps)[:check]
    for spec, u_batch in zip(specs, parts[0]["u"]):
        one = simulate(spec.system, spec.filter, spec.x0, steps=spec.steps, nominal=spec.nominal)
        scale = max(float(np.abs(one.u).max(initial=0.0)), 1e-300)
        worst = max(worst, float(np.abs(u_batch - one.u).max(initial=0.0)) / scale)
    fp = [p["first_pass_us"] for p in parts if p["first_pass_us"] is not None]
    return {
        "steps_per_s": total / (end - begin),
        "scenarios": scenarios_per_process * procs,
        "processes": procs,
        "steps": total // (scenarios_per_process * procs),
        "wall_s": end - begin,
        "startup_s": begin - t_launch,
        "first_pass_us": float(np.median(fp)) if fp else None,
        "batched_scenarios": sum(p["batched"] for p in parts),
        "python_path_share": sum(p["python_steps"] for p in parts) / total,
        "max_du_vs_single": worst,
        "checked": len(specs),
    }
