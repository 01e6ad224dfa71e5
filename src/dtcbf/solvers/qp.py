"""Dense convex QP through DAQP (exact dual active-set solver).

Solves ``min 0.5 z'Hz + f'z  s.t.  lb <= z <= ub,  A z >= b``. Infinite bounds are allowed.
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np

__all__ = ["QPSolution", "solve_qp"]

_BIG = 1e30
# DAQP exit flags (https://darnstrom.github.io/daqp/parameters).
_FLAGS = {
    1: "optimal",
    2: "optimal (soft constraints relaxed)",
    -1: "infeasible",
    -2: "cycling detected",
    -3: "unbounded",
    -4: "iteration limit reached",
    -5: "non-convex problem",
    -6: "initial point infeasible",
}


@dataclass(frozen=True)
class QPSolution:
    """Result of :func:`solve_qp`.

    ``status`` is ``"optimal"``, ``"infeasible"`` or ``"failed"``; ``lam`` holds one multiplier
    per bound (first ``n``) and per row of ``A``; ``flag`` is DAQP's exit flag.
    """

    z: np.ndarray
    status: str
    lam: np.ndarray
    iterations: int
    flag: int
    message: str


def solve_qp(
    H: np.ndarray,
    f: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    *,
    primal_tol: float = 1e-11,
) -> QPSolution:
    """Solve the QP with DAQP; see the module docstring for the form."""
    n = f.shape[0]
    m = A.shape[0]
    bupper = np.empty(n + m)
    np.minimum(ub, _BIG, out=bupper[:n])
    bupper[n:] = _BIG
    blower = np.empty(n + m)
    np.maximum(lb, -_BIG, out=blower[:n])
    np.maximum(b, -_BIG, out=blower[n:])
    z, _fval, flag, info = daqp.solve(
        np.ascontiguousarray(H, dtype=float),
        np.ascontiguousarray(f, dtype=float),
        np.ascontiguousarray(A.reshape(m, n), dtype=float),
        bupper,
        blower,
        np.zeros(n + m, dtype=np.int32),
        primal_tol=primal_tol,
    )
    flag = int(flag)
    if flag in (1, 2):
        status = "optimal"
    elif flag == -1:
        status = "infeasible"
    else:
        status = "failed"
    return QPSolution(
        z=np.asarray(z, dtype=float),
        status=status,
        lam=np.asarray(info.get("lam", np.zeros(n + m)), dtype=float),
        iterations=int(info.get("iterations", 0)),
        flag=flag,
        message=f"DAQP: {_FLAGS.get(flag, f'exit flag {flag}')}",
    )
