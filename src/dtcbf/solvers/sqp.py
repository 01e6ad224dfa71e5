"""Sequential quadratic programming on the true rows, and the min-max-violation QP.

Both work in scaled variables ``zeta = z / D`` on rows normalised by their local gradient, so
that every number they compare is a distance in scaled inputs (free of the rows' units).
The SQP itself is one compiled function, :func:`dtcbf.solvers.sqp_compiled.sqp_kernel` (its
module docstring describes the iteration); :func:`sqp` gives it the entries it reads the rows
and solves the QPs through, for either engine (:mod:`dtcbf.solvers.entries`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..filter.problem import StepContext
from ..numerics import normalise_rows
from ..options import FilterOptions
from . import daqp_native
from .entries import PythonEntries
from .qp import daqp_message, solve_qp
from .sqp_compiled import (
    MIN_MAX_REGULARISATION,
    MIN_MAX_T_HESSIAN,
    RAISED,
    REASONS,
    SOLVER_FAILED,
    sqp_kernel,
)

__all__ = ["SQPResult", "sqp", "normalised_rows", "min_max_violation"]


def normalised_rows(
    g: np.ndarray, J: np.ndarray, z: np.ndarray, D: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``g + J (z' - z) >= 0`` in ``zeta`` as ``A zeta' >= b``, each of unit norm.

    Returns the gradient norms (scaled variables), the mask of rows whose gradient is above
    the rounding level of their value (``live``), and ``A``, ``b`` of the live rows.
    """
    R = g.shape[0]
    norms, live = np.empty(R), np.empty(R, dtype=np.bool_)
    A, b = normalise_rows(
        np.ascontiguousarray(g, dtype=float), np.ascontiguousarray(J, dtype=float),
        np.ascontiguousarray(z, dtype=float), D, norms, live,
    )  # fmt: skip
    return norms, live, A, b


def min_max_violation(
    A: np.ndarray,
    b: np.ndarray,
    soft: np.ndarray,
    lbs: np.ndarray,
    ubs: np.ndarray,
    zeta_ref: np.ndarray,
    cap: np.ndarray | None = None,
) -> tuple[np.ndarray, float] | None:
    """Minimise the largest violation ``t`` of the ``soft`` rows ``A zeta >= b`` (hard rows
    kept, bounds kept; ``cap``: soft row ``j`` may be violated by at most ``cap_j``).

    Returns ``(zeta, t)``, or ``None`` if even that problem is infeasible (hard rows conflict).
    DAQP solves it first (a QP in ``t^2``, regularised towards ``zeta_ref``); a claim of
    infeasibility from it is checked by the exact LP (SciPy's HiGHS), which DAQP's
    regularised problem can miss on degenerate rows (rows held at a level's optimum).
    """
    nz, nl = A.shape[1], A.shape[0]
    H = np.diag(np.concatenate([np.full(nz, MIN_MAX_REGULARISATION), [MIN_MAX_T_HESSIAN]]))
    f = np.concatenate([-MIN_MAX_REGULARISATION * zeta_ref, [0.0]])
    A1 = np.hstack([A, soft.astype(float)[:, None]])
    rows, rhs = [A1], [b]
    if cap is not None:
        keep = soft & np.isfinite(cap)
        rows.append(np.hstack([A[keep], np.zeros((int(keep.sum()), 1))]))
        rhs.append(b[keep] - cap[keep])
    M, c = np.vstack(rows), np.concatenate(rhs)
    lo, hi = np.concatenate([lbs, [0.0]]), np.concatenate([ubs, [np.inf]])
    sol = solve_qp(H, f, M, c, lo, hi)
    # DAQP's "infeasible" (or a failure) is a claim to check: the exact LP decides
    z = sol.z if sol.status == "optimal" else _exact_lp(M, c, lo, hi)
    if z is None:
        return None
    if nl == 0:
        return np.clip(z[:nz], lbs, ubs), 0.0
    return np.clip(z[:nz], lbs, ubs), max(float(z[nz]), 0.0)


def _exact_lp(M: np.ndarray, c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """``min t`` (the last variable) subject to ``M y >= c`` and the bounds, by HiGHS; ``None``
    only when HiGHS proves it infeasible (or fails)."""
    from scipy.optimize import linprog

    cost = np.zeros(M.shape[1])
    cost[-1] = 1.0
    bounds = [(None if not np.isfinite(a) else a, None if not np.isfinite(b) else b)
              for a, b in zip(lo, hi)]  # fmt: skip
    res = linprog(cost, A_ub=-M, b_ub=-c, bounds=bounds, method="highs")
    return np.asarray(res.x, dtype=float) if res.status == 0 else None


@dataclass(frozen=True)
class SQPResult:
    """Where SQP from one start ended.

    ``converged``: the last QP step was below the scaled resolution
    (:data:`~dtcbf.solvers.sqp_compiled.CONVERGED_STEP`: a KKT point of the true problem to
    that accuracy), or below the finite-difference model's and the line search damped it;
    otherwise ``reason`` says why it stopped.
    """

    z: np.ndarray
    converged: bool
    iterations: int
    reason: str


_EMPTY = np.zeros(0)
_NO_SETTINGS = np.zeros(1)  # the Python QP entry reads no settings


def sqp(
    ctx: StepContext,
    evaluator: Any,
    z_start: np.ndarray,
    options: FilterOptions,
    row_scale: np.ndarray,
    *,
    curved: bool = True,
) -> SQPResult:
    """SQP with an exact-penalty line search from ``z_start``
    (:func:`~dtcbf.solvers.sqp_compiled.sqp_kernel`), on ``evaluator``'s rows.

    The rows are read through the rows kernel's C entry when the evaluator has one in use
    (``evaluator.sqp_entry(ctx)``: the compiled engine, its rows checked and its entry
    made); otherwise -- the host engine, the compiled engine before that, or when its kernel
    raised -- through ``evaluator.rows``, whose exceptions (the library's errors for a user's
    function that failed or rows that are not finite, an interrupt) are raised here as the
    host raises them. The QPs go to DAQP's C entry, or to ``daqp.solve`` when that entry is
    off (:func:`~dtcbf.solvers.daqp_native.native`).
    """
    entries = PythonEntries()
    nat = daqp_native.native()
    qp, settings = (
        (nat.address, nat.settings) if nat is not None else (entries.daqp(), _NO_SETTINGS)
    )
    offsets, pairs = evaluator.hessian_stencil_arrays(options.hess_step)
    x = np.ascontiguousarray(ctx.x, dtype=float)
    common = (
        np.ascontiguousarray(z_start, dtype=float), ctx.D, ctx.lbs, ctx.ubs, ctx.Hs, ctx.fs,
        np.ascontiguousarray(row_scale, dtype=float), options.tol, options.margin,
        options.grad_step, options.hess_step, offsets, pairs, options.max_iter, bool(curved),
        evaluator.horizon, qp, settings,
    )  # fmt: skip
    entry = evaluator.sqp_entry(ctx)
    if entry is not None:
        out = sqp_kernel(entry[0], 0, x, ctx.k, entry[1], entry[2], *common)
        entries.reraise()  # the Python QP entry's
        if out[3] != RAISED:
            return _result(*out)
        # the kernel raised: the start again on evaluator.rows, which raises the error
    jac = entries.jacobian(evaluator, ctx, options.grad_step) if evaluator.exact_derivatives else 0
    rows = entries.rows(evaluator, ctx)
    out = sqp_kernel(rows, jac, x, ctx.k, _EMPTY, _EMPTY, *common)
    entries.reraise()
    return _result(*out)


def _result(z: np.ndarray, converged: bool, iterations: int, reason: int, flag: int) -> SQPResult:
    text = daqp_message(int(flag)) if reason == SOLVER_FAILED else REASONS[reason]
    return SQPResult(z, bool(converged), int(iterations), text)
