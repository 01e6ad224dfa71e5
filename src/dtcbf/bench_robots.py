"""The robots' filter steps, for ``dtcbf bench``: the Panda and the UR5 experiments' filters
(host engine, Pinocchio) along their closed loops, after ``prepare``.

For each robot (``robots.panda``, ``robots.ur5``) and each way of taking the rows' tangents
(``exact``: the step's Jacobians and the barriers' gradients, :mod:`dtcbf.engines.derivatives`,
the default; ``stencil``: central differences), run one after the other in one process: the
median, p99 and max step [us], the SQP's QPs, the infeasible steps; and ``pinocchio_share``,
the fraction of the step spent inside Pinocchio's functions, from a third, instrumented run of
the default (each Pinocchio call timed: a little slower than the timed runs).
"""

from __future__ import annotations

import dataclasses
import importlib
import time
from typing import Any

import numpy as np

__all__ = ["ROBOTS", "measure_robots", "PINOCCHIO_CALLS"]

ROBOTS = ("panda", "ur5")
#: the Pinocchio functions the library's models and barriers call (timed for the share)
PINOCCHIO_CALLS = (
    "crba", "computeCoriolisMatrix", "computeGeneralizedGravity", "computeRNEADerivatives",
    "forwardKinematics", "updateFramePlacement", "computeFrameJacobian",
)  # fmt: skip
TARGET_MEDIAN_US = 1000.0
TARGET_P99_US = 3000.0


def _case(name: str, derivatives: str) -> Any:
    from .bench import BenchCase

    exp = importlib.import_module(f"dtcbf.experiments.{name}")
    spec = exp.run_specs(exp.Config())[0]
    flt = spec.filter
    flt.options = dataclasses.replace(flt.options, derivatives=derivatives)
    return BenchCase(name, spec.system, flt, spec.x0, spec.steps, spec.nominal)


def _pinocchio_share(name: str) -> float:
    """The share of the filter's steps spent in Pinocchio's functions (an instrumented run:
    each call timed while a step is solved; the nominal law's and the plant's calls between
    the steps are not counted)."""
    import pinocchio

    spent, inside = [0.0], [False]
    originals = {n: getattr(pinocchio, n) for n in PINOCCHIO_CALLS}

    def timed(fn: Any) -> Any:
        def call(*args: Any) -> Any:
            if not inside[0]:
                return fn(*args)
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                spent[0] += time.perf_counter() - t0

        return call

    case = _case(name, "auto")
    flt, x, steps = case.filter, np.asarray(case.x0, dtype=float), 0.0
    try:
        for n, fn in originals.items():
            setattr(pinocchio, n, timed(fn))
        flt.reset()
        flt.prepare(x)
        for k in range(case.steps):
            un = np.asarray(case.nominal(k, x.copy()), dtype=float)
            inside[0] = True
            t0 = time.perf_counter()
            res = flt.solve(x, un, k)
            steps += time.perf_counter() - t0
            inside[0] = False
            x = case.system.step(x, res.u, k)
    finally:
        inside[0] = False
        for n, fn in originals.items():
            setattr(pinocchio, n, fn)
    return float(spent[0] / steps)


def measure_robots() -> dict[str, Any]:
    """``{robot: {"exact": ..., "stencil": ..., "pinocchio_share": ..., targets}}``, or
    ``{"missing": why}`` without the [robots] extra."""
    try:
        import pinocchio  # noqa: F401
    except ImportError:
        return {"missing": "pinocchio is not installed (pip install 'dtcbf[robots]')"}
    from .bench import closed_loop

    out: dict[str, Any] = {}
    for name in ROBOTS:
        entry: dict[str, Any] = {}
        for label, mode in (("exact", "auto"), ("stencil", "stencil")):
            stats, _ = closed_loop(_case(name, mode))
            entry[label] = stats
        entry["exact"]["over_stencil"] = entry["exact"]["median_us"] / entry["stencil"]["median_us"]
        entry["pinocchio_share"] = _pinocchio_share(name)
        entry["target_median_us"], entry["target_p99_us"] = TARGET_MEDIAN_US, TARGET_P99_US
        out[name] = entry
    return out
