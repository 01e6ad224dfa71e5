"""``dtcbf bench``: the cost of one filter step, side by side with other ways to solve it.

For each case and each engine (``compiled`` and ``host``, :mod:`dtcbf.engines`) the closed loop
is run once with the filter (every step timed: median, p99 and max, iterations, infeasible
steps; the one-time compilation is timed apart, as ``compile_s``); then, on states sampled
along the compiled run, the same step is solved by

* DAQP alone on the step's already-built QP (``SafetyFilter.build``: the floor of this
  formulation; for nonlinear rows it is only the first linearisation),
* SciPy SLSQP given the same true rows *and* their Jacobians (``rows_at``/``jacobian_at``),
* CVXPY with a parametrised QP of the built problem, when CVXPY is installed (otherwise the
  case records it as missing, with the reason).

``ratio`` is a method's median over the compiled engine's median on the same states; ``max_du_rel`` the largest difference
of its ``u`` from the filter's, relative to each input's scale (half its bound range, or 1),
over the states where SLSQP reported success (``failed``: the states where it did not, e.g.
"Inequality constraints incompatible" on a feasible set thinner than its resolution).
Cases: ``hocbf`` (Sec. V-D), ``adaptive`` (problem (31), adaptive-400), ``example1`` and
``unicycle`` (a user-style system written with plain ``math``: circular obstacle with an
m = 2 HOCBF, speed limits, bounded inputs). Timings depend on the machine: this is not a test.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._version import __version__
from .constraints.barriers import Barrier, lower_limit, upper_limit
from .constraints.cbf import HighOrderCBF
from .filter.problem import scaled_cost
from .filter.safety_filter import SafetyFilter
from .io import write_json
from .solvers.qp import solve_qp
from .solvers.sqp import normalised_rows
from .systems.discrete import DiscreteSystem

__all__ = ["BenchCase", "CASES", "TARGETS_US", "closed_loop", "run_bench", "format_bench"]

# the targets of the engine issue, medians in microseconds on the 2-core machine
TARGETS_US = {"hocbf": 20.0, "adaptive": 60.0, "unicycle": 60.0, "example1": 15.0}


@dataclass
class BenchCase:
    """One benchmark: a system, its filter, an initial state, a nominal law and a length."""

    name: str
    system: DiscreteSystem
    filter: SafetyFilter
    x0: np.ndarray
    steps: int
    nominal: Callable[[int, np.ndarray], np.ndarray]


def _hocbf() -> BenchCase:
    from .experiments import hocbf
    from .experiments.arm import build_system, initial_state, pd_nominal

    cfg = hocbf.Config()
    system = build_system(cfg.arm)
    flt = hocbf.make_filter(cfg, system)
    return BenchCase("hocbf", system, flt, initial_state(), cfg.arm.steps, pd_nominal(cfg.arm))


def _adaptive() -> BenchCase:
    from .experiments import adaptive
    from .experiments.arm import build_system, initial_state, pd_nominal

    cfg = adaptive.Config()
    system = build_system(cfg.arm)
    flt = adaptive.make_adaptive(cfg, system, u1_min=-400.0)
    return BenchCase("adaptive", system, flt, initial_state(), cfg.arm.steps, pd_nominal(cfg.arm))


def _example1() -> BenchCase:
    from .experiments import example1

    cfg = example1.Config()
    system, barrier, x0, nominal = example1.build(cfg)
    flt = example1.make_filter(cfg, system, barrier)
    return BenchCase("example1", system, flt, x0, cfg.steps, nominal)


def _unicycle() -> BenchCase:
    """What a user writes: an Euler unicycle in plain ``math``, state (px, py, theta, v),
    inputs (turn rate, acceleration); a circular obstacle (relative degree 2) and speed
    limits (relative degree 1); a go-to-goal nominal law."""
    T = 0.05
    cx, cy, r = 2.0, 0.1, 0.6

    def step(x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        px, py, th, v = float(x[0]), float(x[1]), float(x[2]), float(x[3])
        return np.array(
            [px + T * v * math.cos(th), py + T * v * math.sin(th), th + T * float(u[0]),
             v + T * float(u[1])]
        )  # fmt: skip

    system = DiscreteSystem(step, nx=4, nu=2, dt=T, name="unicycle")
    obstacle = Barrier(lambda x: (x[0] - cx) ** 2 + (x[1] - cy) ** 2 - r**2, name="obstacle")
    flt = SafetyFilter(
        system,
        [
            HighOrderCBF(obstacle, gammas=(0.3, 0.3)),
            HighOrderCBF(upper_limit(3, 1.5, name="v_max"), gammas=(0.5,)),
            HighOrderCBF(lower_limit(3, 0.0, name="v_min"), gammas=(0.5,)),
        ],
        u_min=[-2.0, -3.0],
        u_max=[2.0, 3.0],
    )
    goal = (4.0, 0.0)

    def nominal(k: int, x: np.ndarray) -> np.ndarray:
        heading = math.atan2(goal[1] - x[1], goal[0] - x[0])
        err = math.atan2(math.sin(heading - x[2]), math.cos(heading - x[2]))
        dist = math.hypot(goal[0] - x[0], goal[1] - x[1])
        return np.array([3.0 * err, 2.0 * (min(1.2, dist) - x[3])])

    return BenchCase("unicycle", system, flt, np.array([0.0, 0.0, 0.0, 0.5]), 200, nominal)


CASES: dict[str, Callable[[], BenchCase]] = {
    "hocbf": _hocbf,
    "adaptive": _adaptive,
    "example1": _example1,
    "unicycle": _unicycle,
}


@contextlib.contextmanager
def _engine(engine: str):
    """Filters built inside default to ``engine`` (the ``DTCBF_ENGINE`` variable)."""
    old = os.environ.get("DTCBF_ENGINE")
    os.environ["DTCBF_ENGINE"] = engine
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("DTCBF_ENGINE", None)
        else:
            os.environ["DTCBF_ENGINE"] = old


def build_case(name: str, engine: str) -> tuple[BenchCase, float]:
    """Case ``name`` with its filter on ``engine``, and the seconds its engine took to set up
    (the compilation, for the compiled engine)."""
    with _engine(engine):
        case = CASES[name]()
    t0 = time.perf_counter()
    case.filter.engine  # noqa: B018 - resolves the engine: compiles the kernel
    return case, time.perf_counter() - t0


def _stats(us: np.ndarray) -> dict[str, float]:
    return {
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(np.max(us)),
    }


def _best_us(fn: Callable[[], Any], reps: int) -> tuple[float, Any]:
    out, best = None, math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e6, out


def closed_loop(
    case: BenchCase,
) -> tuple[dict[str, Any], list[tuple[int, np.ndarray, np.ndarray, tuple, np.ndarray]]]:
    """Run the case once, timing every step; returns the statistics and the visited steps."""
    flt, system = case.filter, case.system
    flt.reset()
    x = np.asarray(case.x0, dtype=float)
    flt.prepare(x)  # the one-time work (compilation, checks) before the loop
    # as a control loop with a latency bound should: the objects made so far (Numba's, the
    # compiled kernels') out of the collector's reach, so that a full collection (which
    # traverses every tracked object: about 1 ms here) does not land inside a step
    gc.collect()
    gc.freeze()
    times, iters, visited = [], [], []
    infeasible = 0
    for k in range(case.steps):
        un = np.asarray(case.nominal(k, x.copy()), dtype=float)
        aux = flt.aux
        t0 = time.perf_counter()
        res = flt.solve(x, un, k)
        times.append(time.perf_counter() - t0)
        iters.append(res.iterations)
        infeasible += int(not res.feasible)
        visited.append((k, x.copy(), un, aux, res.z.copy()))
        x = system.step(x, res.u, k)
    gc.unfreeze()
    us = np.array(times) * 1e6
    stats = _stats(us) | {
        "engine": flt.engine,
        "steps": case.steps,
        "infeasible_steps": infeasible,
        "iterations_median": float(np.median(iters)),
        "iterations_max": int(np.max(iters)),
        "max_over_median": float(np.max(us) / np.median(us)),
        "gc": "collected and frozen after prepare (gc.freeze)",
    }
    return stats, visited


def _scaled_qp(P: Any) -> tuple[np.ndarray, ...]:
    """The QP the filter solves for the built problem ``P``, in scaled variables: the cost's
    curvature and gradient, the normalised rows ``A zeta >= b`` and the bounds."""
    D = P.scale
    _, _, A, b = normalised_rows(P.g0, P.J, P.z0, D)
    Hs, r = scaled_cost(P.weight, D)
    return Hs, -r * (P.target / D), A, b, P.lower / D, P.upper / D


def _baselines(case: BenchCase, visited, n_states: int, reps: int) -> dict[str, Any]:
    flt = case.filter
    nu = flt.system.nu
    idx = np.unique(np.linspace(0, len(visited) - 1, min(n_states, len(visited))).astype(int))
    full, daqp_us, slsqp_us, du, failed = [], [], [], [], 0
    cvxpy_note: dict[str, Any] | None = None
    try:
        import cvxpy  # noqa: F401
    except ImportError:
        cvxpy_note = {"missing": "cvxpy is not installed (pip install cvxpy)"}
    from scipy.optimize import minimize

    for i in idx:
        k, x, un, aux, z_ref = visited[i]
        t, _ = _best_us(functools.partial(flt.solve, x, un, k, aux=aux, commit=False), reps)
        full.append(t)
        P = flt.build(x, un, k, aux=aux)
        D = P.scale
        Hs, fs, A, b, lbs, ubs = _scaled_qp(P)
        qp = functools.partial(solve_qp, np.diag(Hs), fs, A, b, lbs, ubs)
        t, _ = _best_us(qp, reps)
        daqp_us.append(t)

        def cost(z, P=P):
            return float(np.sum(P.weight * (z - P.target) ** 2))

        def grad(z, P=P):
            return 2.0 * P.weight * (z - P.target)

        def cons(z, x=x, k=k, aux=aux):
            return flt.rows_at(x, z, k, aux=aux)

        def cons_jac(z, x=x, k=k, aux=aux):
            return flt.jacobian_at(x, z, k, aux=aux)[1]

        bounds = [
            (lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None)
            for lo, hi in zip(P.lower, P.upper)
        ]

        def slsqp(P=P, cost=cost, grad=grad, cons=cons, cons_jac=cons_jac, bounds=bounds):
            return minimize(
                cost, P.z0, jac=grad, method="SLSQP", bounds=bounds,
                constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                options={"maxiter": 200, "ftol": 1e-12},
            )  # fmt: skip

        t, sol = _best_us(slsqp, max(1, reps // 2))
        slsqp_us.append(t)
        if sol.success:
            du.append(float(np.max(np.abs(sol.x[:nu] - z_ref[:nu]) / D[:nu], initial=0.0)))
        else:
            failed += 1
    f_med = float(np.median(full))
    out: dict[str, Any] = {
        "states": int(idx.size),
        "filter_on_states": _stats(np.array(full)),
        "daqp_only": _stats(np.array(daqp_us)) | {"ratio": float(np.median(daqp_us)) / f_med},
        "slsqp": _stats(np.array(slsqp_us))
        | {
            "ratio": float(np.median(slsqp_us)) / f_med,
            "max_du_rel": float(np.max(du)) if du else float("nan"),
            "failed": failed,
        },
    }
    out["cvxpy"] = cvxpy_note if cvxpy_note is not None else _cvxpy(case, visited, idx, f_med, reps)
    return out


def _cvxpy(case: BenchCase, visited, idx, f_med: float, reps: int) -> dict[str, Any]:
    """CVXPY with one parametrised QP of the built problem (the rows, bounds and cost as
    parameters, so the problem is canonicalised once), solved by its default solver."""
    import cvxpy as cp

    flt = case.filter
    nu = flt.system.nu
    times, du = [], []
    problem = None
    # Clarabel (interior point, CVXPY's default for QPs) when installed, quietly
    solver: dict[str, Any] = {"verbose": False}
    if "CLARABEL" in cp.installed_solvers():
        solver["solver"] = cp.CLARABEL
    for i in idx:
        k, x, un, aux, z_ref = visited[i]
        P = flt.build(x, un, k, aux=aux)
        D = P.scale
        Hs, fs, A, b, lbs, ubs = _scaled_qp(P)
        if problem is None:
            n, m = D.shape[0], A.shape[0]
            zeta = cp.Variable(n)
            pA, pb, pf = cp.Parameter((m, n)), cp.Parameter(m), cp.Parameter(n)
            plo, phi = cp.Parameter(n), cp.Parameter(n)
            lo_idx = np.flatnonzero(np.isfinite(lbs))
            hi_idx = np.flatnonzero(np.isfinite(ubs))
            cons = [pA @ zeta >= pb]
            if lo_idx.size:
                cons.append(zeta[lo_idx] >= plo[lo_idx])
            if hi_idx.size:
                cons.append(zeta[hi_idx] <= phi[hi_idx])
            pH = cp.Parameter(n, nonneg=True)
            problem = cp.Problem(
                cp.Minimize(0.5 * cp.sum(cp.multiply(pH, cp.square(zeta))) + pf @ zeta), cons
            )
        pA.value, pb.value, pf.value, pH.value = A, b, fs, Hs
        plo.value = np.where(np.isfinite(lbs), lbs, 0.0)
        phi.value = np.where(np.isfinite(ubs), ubs, 0.0)
        t, _ = _best_us(functools.partial(problem.solve, **solver), reps)
        times.append(t)
        if zeta.value is not None:
            du.append(float(np.max(np.abs(zeta.value[:nu] * D[:nu] - z_ref[:nu]) / D[:nu])))
    return _stats(np.array(times)) | {
        "ratio": float(np.median(times)) / f_med,
        "max_du_rel": float(np.max(du)) if du else float("nan"),
        "solver": str(problem.solver_stats.solver_name) if problem is not None else None,
        "note": "the first linearisation's QP (exact for affine rows)",
    }


def _machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def run_bench(
    out: Path,
    *,
    cases: list[str] | None = None,
    states: int = 200,
    reps: int = 3,
    reproduce: bool = True,
    batch: bool = True,
    robots: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the benchmark cases and write ``out/bench.json`` (schema in the README); with
    ``batch``, also the throughput of batched closed loops (:mod:`dtcbf.sim.throughput`)."""
    names = list(CASES) if cases is None else list(cases)
    doc: dict[str, Any] = {
        "machine": _machine(),
        "dtcbf_version": __version__,
        "engines": {
            "compiled": "the rows of each filter in one Numba kernel (dtcbf.engines.compiled)",
            "host": "the system's own Python / NumPy code (dtcbf.engines.host)",
        },
        "compile_s": {},
        "targets_median_us": {n: TARGETS_US[n] for n in names if n in TARGETS_US},
        "cases": {},
    }
    for name in names:
        if progress is not None:
            progress(name)
        entry: dict[str, Any] = {}
        compiled = None
        for engine in ("compiled", "host"):
            case, setup_s = build_case(name, engine)
            loop, visited = closed_loop(case)
            entry[engine] = loop
            if engine == "compiled":
                doc["compile_s"][name] = setup_s
                compiled = (case, visited)
        assert compiled is not None
        entry["host"]["ratio"] = entry["host"]["median_us"] / entry["compiled"]["median_us"]
        doc["cases"][name] = entry | _baselines(compiled[0], compiled[1], states, reps)
    if robots:
        if progress is not None:
            progress("robots (Panda, UR5)")
        from .bench_robots import measure_robots

        doc["robots"] = measure_robots()
    if batch:
        if progress is not None:
            progress("batch")
        from .sim.throughput import measure_batch

        doc["batch"] = {"hocbf": measure_batch()}
    if reproduce:
        if progress is not None:
            progress("start-up (fresh processes, empty and warm caches)")
        from .bench_startup import measure_startup

        doc["startup"] = measure_startup()
    write_json(Path(out) / "bench.json", doc)
    return doc


def format_bench(doc: dict[str, Any]) -> str:
    """The table ``dtcbf bench`` prints."""
    head = (
        f"{'case':<10} {'engine':<9} {'median us':>10} {'p99 us':>9} {'max us':>10} "
        f"{'max/med':>8} {'target':>7} {'DAQP only':>10} {'SLSQP':>9} {'SLSQP/x':>8} "
        f"{'CVXPY/x':>8} {'infeas':>7}"
    )
    lines = [head, "-" * len(head)]
    for name, c in doc["cases"].items():
        target = doc["targets_median_us"].get(name)
        cv = f"{c['cvxpy']['ratio']:.2f}" if "ratio" in c["cvxpy"] else "missing"
        for engine in ("compiled", "host"):
            h = c[engine]
            first = engine == "compiled"
            lines.append(
                f"{name if first else '':<10} {h['engine']:<9} {h['median_us']:>10.0f} "
                f"{h['p99_us']:>9.0f} {h['max_us']:>10.0f} {h['max_over_median']:>8.1f} "
                f"{('-' if target is None else f'{target:.0f}') if first else '':>7} "
                + (
                    f"{c['daqp_only']['median_us']:>10.1f} {c['slsqp']['median_us']:>9.0f} "
                    f"{c['slsqp']['ratio']:>8.2f} "
                    f"{cv:>8} "
                    if first
                    else f"{'':>10} {'':>9} {'':>8} {'':>8} "
                )
                + f"{h['infeasible_steps']:>7}"
            )
    if doc.get("compile_s"):
        lines.append(
            "compilation (once per structure): "
            + ", ".join(f"{n} {t:.2f} s" for n, t in doc["compile_s"].items())
        )
    robots = doc.get("robots", {})
    if "missing" in robots:
        lines.append(f"robots: missing ({robots['missing']})")
    for name, r in robots.items():
        if name == "missing":
            continue
        for mode in ("exact", "stencil"):
            m = r[mode]
            lines.append(
                f"{name} ({mode} tangents, {m['engine']} engine): median {m['median_us']:.0f} "
                f"us, p99 {m['p99_us']:.0f} us, max {m['max_us']:.0f} us per step (targets "
                f"{r['target_median_us']:.0f} / {r['target_p99_us']:.0f} us); "
                f"{m['infeasible_steps']} infeasible steps"
            )
        lines.append(f"{name}: {100 * r['pinocchio_share']:.0f} % of the step in Pinocchio")
    for name, b in doc.get("batch", {}).items():
        lines.append(
            f"batched {name}: {b['steps_per_s']:,.0f} filter steps/s with {b['scenarios']} "
            f"scenarios on {b['processes']} processes (target 300,000; "
            f"{b['batched_scenarios']} batched); first pass "
            + ("-" if b["first_pass_us"] is None else f"{b['first_pass_us']:.1f}")
            + f" us per scenario-step; max |du| vs single runs {b['max_du_vs_single']:.1e} "
            "of max |u|"
        )
    lines.extend(_startup_lines(doc.get("startup")))
    return "\n".join(lines)


def _startup_lines(st: dict[str, Any] | None) -> list[str]:
    """The start-up figures (:mod:`dtcbf.bench_startup`) as lines of the table."""
    if not st:
        return []
    out = []
    if "reproduce_all_cold_s" in st:
        out.append(
            f"dtcbf reproduce all, fresh process: {st['reproduce_all_cold_s']:.1f} s with empty "
            f"caches, {st['reproduce_all_cached_s']:.1f} s with them filled, "
            f"{st.get('reproduce_all_cold_unshipped_s', float('nan')):.1f} s with empty caches "
            f"and the shipped kernels ignored (shipped kernels apply here: {st.get('shipped')})"
        )
    for key, label in [("user_cold", "empty caches"), ("user_new_structure",
                        "library cached, new structure"), ("user_warm", "warm caches"),
                       ("user_cold_unshipped", "empty caches, shipped kernels ignored")]:  # fmt: skip
        u = st.get(key, {})
        if "error" in u:
            out.append(f"new user's script ({label}): failed: {u['error']}")
            continue
        out.append(
            f"new user's script ({label}): first simulate(300) {u['simulate_s']:.2f} s "
            f"(+{u['import_and_build_s']:.2f} s import), {u['engine']} engine; recorded median "
            f"{u['simulate_median_us']:.0f} us = {u['simulate_median_over_prepared']:.2f}x the "
            f"prepared {u['prepared_median_us']:.0f} us; no prepare(): max step from the 2nd "
            f"{u['no_prepare_max_over_median']:.1f}x its median"
        )
    return out
