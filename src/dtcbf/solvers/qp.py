"""Dense convex QP through DAQP (exact dual active-set solver).

Solves ``min 0.5 z'Hz + f'z  s.t.  lb <= z <= ub,  A z >= b``. Infinite bounds are allowed.
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np

from .daqp_native import BIG, PRIMAL_TOL, native, solve_ge

__all__ = ["QPSolution", "solve_qp", "daqp_message"]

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


def daqp_message(flag: int) -> str:
    """What DAQP's exit ``flag`` means, as :attr:`QPSolution.message` says it."""
    return f"DAQP: {_FLAGS.get(flag, f'exit flag {flag}')}"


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
    primal_tol: float = PRIMAL_TOL,
) -> QPSolution:
    """Solve the QP with DAQP; see the module docstring for the form.

    Through DAQP's C entry directly when :func:`~dtcbf.solvers.daqp_native.native` is on
    (the same solver and settings, without ``daqp.solve``'s Python layer), else ``daqp.solve``.
    """
    n = f.shape[0]
    m = A.shape[0]
    H = np.ascontiguousarray(H, dtype=float)
    f = np.ascontiguousarray(f, dtype=float)
    A = np.ascontiguousarray(A.reshape(m, n), dtype=float)
    nat = native() if primal_tol == PRIMAL_TOL else None
    if nat is not None:
        z, lam = np.empty(n), np.empty(n + m)
        flag, its = solve_ge(
            nat.address, nat.settings, H, f, A,
            np.ascontiguousarray(b, dtype=float), np.ascontiguousarray(lb, dtype=float),
            np.ascontiguousarray(ub, dtype=float), z, lam,
        )  # fmt: skip
        info = {"lam": lam, "iterations": its}
    else:
        bupper = np.empty(n + m)
        np.minimum(ub, BIG, out=bupper[:n])
        bupper[n:] = BIG
        blower = np.empty(n + m)
        np.maximum(lb, -BIG, out=blower[:n])
        np.maximum(b, -BIG, out=blower[n:])
        z, _fval, flag, info = daqp.solve(
            H, f, A, bupper, blower, np.zeros(n + m, dtype=np.int32), primal_tol=primal_tol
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
        message=daqp_message(flag),
    )
