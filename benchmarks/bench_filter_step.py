"""Side-by-side timing of one manipulator filter step (Sec. V-D problem), in one run.

Compares, on the same 200 states of a filtered trajectory:
  * dtcbf's full step  (prediction + constraints + DAQP solve + check),
  * DAQP alone on the step's already-built QP (the floor for this formulation),
  * SciPy SLSQP on the same true constraints (a generic NLP baseline).
Prints medians and ratios. Not a test: timings depend on the machine.

Run: python benchmarks/bench_filter_step.py
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize

from dtcbf import simulate
from dtcbf.experiments import hocbf
from dtcbf.experiments.arm import build_system, initial_state, pd_nominal
from dtcbf.solvers import solve_qp


def median_us(fn, reps: int = 5) -> float:
    best = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best.append(time.perf_counter() - t0)
    return float(np.median(best)) * 1e6


def main() -> None:
    cfg = hocbf.Config()
    system = build_system(cfg.arm)
    flt = hocbf.make_filter(cfg, system)
    nominal = pd_nominal(cfg.arm)
    tr = simulate(system, flt, initial_state(), steps=2000, nominal=nominal)
    ks = np.linspace(0, 1999, 200).astype(int)
    states = [(int(k), tr.x[k], tr.u_nom[k]) for k in ks]

    full = [median_us(lambda k=k, x=x, un=un: flt.solve(x, un, k)) for k, x, un in states]

    qp = []
    slsqp = []
    for k, x, un in states:
        P = flt.build(x, un, k)
        D = P.scale
        Js = P.J * D
        n = np.linalg.norm(Js, axis=1)
        A = Js / n[:, None]
        b = -P.c / n
        H = np.diag(2 * P.weight * D**2)
        f = -2 * P.weight * D * P.target
        qp.append(median_us(lambda: solve_qp(H, f, A, b, P.lower / D, P.upper / D)))

        def cons(z, x=x, k=k):
            return flt.rows_at(x, z, k)

        def run(un=un, P=P, cons=cons):
            minimize(
                lambda z: float(np.sum(P.weight * (z - P.target) ** 2)), np.clip(un, P.lower, P.upper),
                method="SLSQP", bounds=list(zip(P.lower, P.upper)),
                constraints=[{"type": "ineq", "fun": cons}],
            )  # fmt: skip

        slsqp.append(median_us(run, reps=3))
    f, q, s = np.median(full), np.median(qp), np.median(slsqp)
    print(f"{'method':<34} {'median us':>10} {'ratio to dtcbf':>15}")
    print(f"{'dtcbf full step':<34} {f:>10.1f} {1.0:>15.2f}")
    print(f"{'DAQP alone on the built QP':<34} {q:>10.1f} {q / f:>15.3f}")
    print(f"{'SciPy SLSQP, same constraints':<34} {s:>10.1f} {s / f:>15.2f}")


if __name__ == "__main__":
    main()
