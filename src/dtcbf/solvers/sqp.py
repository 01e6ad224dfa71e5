"""Sequential quadratic programming on the true rows, and the min-max-violation QP.

Both work in scaled variables ``zeta = z / D`` on rows normalised by their local gradient, so
that every number they compare is a distance in scaled inputs (free of the rows' units).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..filter.problem import StepContext
from ..numerics import normalise_rows
from ..options import FilterOptions
from .qp import solve_qp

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
    H = np.diag(np.concatenate([np.full(nz, 1e-10), [2.0]]))
    f = np.concatenate([-1e-10 * zeta_ref, [0.0]])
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

    ``converged``: the last QP step was below the ``1e-9`` scaled resolution (a KKT point of
    the true problem to that accuracy); otherwise ``reason`` says why it stopped.
    """

    z: np.ndarray
    converged: bool
    iterations: int
    reason: str
    visited: tuple[np.ndarray, ...] = ()


def _psd(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.maximum(w, 0.0)) @ V.T


def sqp(
    ctx: StepContext,
    evaluator: Any,
    z_start: np.ndarray,
    options: FilterOptions,
    row_scale: np.ndarray,
    *,
    curved: bool = True,
) -> SQPResult:
    """SQP with an exact-penalty line search from ``z_start`` (see the module docstring).

    Each iteration linearises the true rows by a tangent stencil at the iterate, adds the
    rows' curvature weighted by the last multipliers (finite-difference Hessians, made
    positive semidefinite) to the cost's Hessian, and solves the QP with DAQP. When the
    linearisation admits no point, a restoration step minimises the largest linearised
    violation instead. Steps are accepted by an Armijo test on the l1 merit
    ``cost + mu sum_j max(0, -g_j) / row_scale_j``.
    """
    compiled = getattr(evaluator, "compiled_sqp", None)
    if compiled is not None:  # the same iteration compiled (dtcbf.solvers.sqp_compiled)
        out = compiled(ctx, z_start, options, row_scale, curved)
        if out is not None:
            return out
    D, lbs, ubs, Hs, fs = ctx.D, ctx.lbs, ctx.ubs, ctx.Hs, ctx.fs
    tol = options.tol
    zeta = np.clip(z_start / D, lbs, ubs)
    zeta = np.where(np.isfinite(zeta), zeta, 0.0)
    mu = 1.0
    lam: np.ndarray | None = None
    iterations = 0
    visited: list[np.ndarray] = []
    alphas = 0.5 ** np.arange(10)
    shifts = (options.margin * tol, 0.0, -0.5 * tol)
    first_shift = 0

    def merit(G: np.ndarray, Z: np.ndarray, mu: float) -> np.ndarray:
        viol = np.sum(np.maximum(0.0, -G) / row_scale[None, :], axis=1)
        out = ctx.cost(Z) + mu * viol
        return np.where(np.isfinite(out), out, np.inf)

    def max_viol(G: np.ndarray) -> np.ndarray:
        out = np.max(np.maximum(0.0, -G) / row_scale[None, :], axis=1, initial=0.0)
        return np.where(np.isfinite(G).all(axis=1), out, np.inf)

    g, J = evaluator.tangent(ctx, zeta * D, options.grad_step)
    if not np.isfinite(g).all():
        return SQPResult(zeta * D, False, 0, "the rows are not finite at the start")
    for _ in range(options.max_iter):
        J = np.where(np.isfinite(J), J, 0.0)
        norms, live, A, b = normalised_rows(g, J, zeta * D, D)
        dead_bad = ~live & (g < 0)
        if dead_bad.any():
            return SQPResult(
                zeta * D, False, iterations,
                "a violated row is stationary there (zero local gradient)", tuple(visited),
            )  # fmt: skip
        Hq = np.diag(Hs)
        if curved and lam is not None and np.any(lam > 0):
            Hr = evaluator.hessians(ctx, zeta * D, options.hess_step)
            Hq = Hq + _psd(-np.einsum("j,jab->ab", lam, Hr))
        grad_f = Hs * zeta + fs
        # rows kept margin * tol inside; where that admits nothing (rows tight against each
        # other, a feasible set that is a single point along some direction), on the boundary,
        # then relaxed by half the tolerance the check allows
        # (from the shift the last iteration needed: rows tight at one iteration stay tight,
        # and retrying the margin would double the QPs of every later iteration)
        for shift in shifts[first_shift:]:
            sol = solve_qp(Hq, grad_f - Hq @ zeta, A, b + shift, lbs, ubs)
            iterations += 1
            if sol.status != "infeasible":
                break
        if sol.status == "optimal":
            first_shift = shifts.index(shift)
        b = b + shift
        restoring = False
        if sol.status == "infeasible":
            mm = min_max_violation(A, b, np.ones(A.shape[0], dtype=bool), lbs, ubs, zeta)
            if mm is None:
                return SQPResult(zeta * D, False, iterations, "QP failure", tuple(visited))
            target, restoring = mm[0], True
        elif sol.status != "optimal":
            return SQPResult(zeta * D, False, iterations, sol.message, tuple(visited))
        else:
            target = sol.z
            lam = np.zeros(g.shape[0])
            lam[live] = np.abs(sol.lam[A.shape[1] :]) / norms[live]
            mu = max(mu, 2.0 * float(np.max(lam * row_scale, initial=0.0)))
        d = target - zeta
        if np.max(np.abs(d), initial=0.0) <= 1e-9 and not restoring:
            return SQPResult(zeta * D, True, iterations, "converged", tuple(visited))
        Zt = (zeta[None, :] + alphas[:, None] * d[None, :]) * D
        Gt = evaluator.rows(ctx, Zt)
        if restoring:
            v0 = max_viol(g[None, :])[0]
            vt = max_viol(Gt)
            ok = np.flatnonzero(vt < v0 * (1 - 1e-4 * alphas))
        else:
            phi0 = merit(g[None, :], (zeta * D)[None, :], mu)[0]
            phit = merit(Gt, Zt, mu)
            viol0 = np.sum(np.maximum(0.0, -g) / row_scale)
            pred = float(grad_f @ d) - mu * viol0
            ok = np.flatnonzero(phit <= phi0 + 1e-4 * alphas * min(pred, 0.0))
            if ok.size == 0:
                # second chance: a step that reduces the violation and does not raise the merit
                vt, v0 = max_viol(Gt), max_viol(g[None, :])[0]
                ok = np.flatnonzero((vt <= v0) & (phit <= phi0))
        tiny = not restoring and np.max(np.abs(d), initial=0.0) <= 1e-6
        if ok.size == 0 or (tiny and ok[0] > 0):
            if tiny:
                # a step below the resolution of the finite-difference model that the line
                # search rejects or damps: the merit's change is rounding, and the iterate is
                # a KKT point to that resolution (taking such steps creeps along a boundary
                # by 1e-8 per QP: one step of the adaptive arm took 80 QPs doing so)
                return SQPResult(
                    zeta * D, True, iterations, "converged (finite-difference resolution)",
                    tuple(visited),
                )  # fmt: skip
            reason = "restoration stalled" if restoring else "line search failed"
            return SQPResult(zeta * D, False, iterations, reason, tuple(visited))
        a = alphas[ok[0]]
        zeta = np.clip(zeta + a * d, lbs, ubs)
        visited.append(zeta * D)
        if np.max(np.abs(a * d), initial=0.0) <= 1e-12:
            return SQPResult(zeta * D, False, iterations, "steps vanished", tuple(visited))
        g, J = evaluator.tangent(ctx, zeta * D, options.grad_step)
        if not np.isfinite(g).all():
            return SQPResult(
                zeta * D, False, iterations, "the rows left their domain", tuple(visited)
            )
    return SQPResult(zeta * D, False, iterations, "iteration limit", tuple(visited))
