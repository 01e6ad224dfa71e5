"""The one place a step is declared feasible: a pure check of a candidate ``z``.

A candidate is *feasible* when every row and every bound holds at it:

* bounds: the candidate's excess over ``lower <= z <= upper`` is measured as it came from the
  solver (``bound_excess``, reported as ``FilterResult.input_violation``) and must be at most
  ``tol`` of the scaled variable (a solver's rounding). The candidate is then clipped into the
  box, and everything below is evaluated at the clipped point, which is what is returned: the
  returned input always satisfies its bounds exactly, and the rows are checked at it;
* rows: ``g_j(z) >= -(tol * ||grad_zeta g_j(z)|| + r_j)``, with ``g_j`` predicted by the plant's
  own ``step``, the gradient at ``z`` in scaled variables (exact where the system and the
  barriers give their derivatives, :mod:`dtcbf.engines.derivatives`, else a local tangent), and ``r_j`` the
  rounding level of ``g_j``: ``64 eps`` times its largest value nearby, plus its rounding
  noise measured over a few ulps (:func:`dtcbf.numerics.rounding_noise`: four times the
  change of ``g_j`` between ``z`` and ``z +- s``, ``s`` 8 ulps of each variable, beyond its
  tangent), for a row computed from terms much larger than itself. A kink or a curve of the
  row does not widen it (over a few ulps they move the row by their slope change times the
  step). The tolerance is the distance
  ``tol`` (a fraction of the input range) converted into the row's own units at ``z``:
  multiplying a barrier by any positive constant multiplies ``g_j`` and its tolerance alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..engines.host import difference_jacobian
from ..engines.protocol import Evaluator
from ..numerics import clip_to_box, rounding_noise, rounding_step, rows_hold
from ..options import FilterOptions
from .problem import StepContext, row_norms

__all__ = ["Verdict", "verify"]


@dataclass(frozen=True)
class Verdict:
    """The check of one candidate.

    Attributes:
        z: the point checked and returned: the candidate clipped into the bounds.
        feasible: every row and every bound holds (see the module docstring).
        g: the rows at ``z``, predicted with the plant's ``step``.
        tol: each row's tolerance in its own units.
        grad_norm: each row's local gradient norm in scaled variables.
        xs: the prediction ``(horizon + 1, 1, nx)`` under ``z``.
        bound_excess: how far the candidate, as the solver returned it, left the bounds, per
            variable, in its own units (0 inside).
        rows_ok: per row, ``g_j >= -tol_j``.
    """

    z: np.ndarray
    feasible: bool
    g: np.ndarray
    tol: np.ndarray
    grad_norm: np.ndarray
    xs: np.ndarray
    bound_excess: np.ndarray
    rows_ok: np.ndarray

    def violation(self, mask: np.ndarray | None = None) -> float:
        """``max_j max(0, -g_j)`` over the rows in ``mask`` (all rows by default)."""
        g = self.g if mask is None else self.g[mask]
        return float(np.max(np.maximum(0.0, -g), initial=0.0))


def verify(
    ctx: StepContext,
    evaluator: Evaluator,
    z: np.ndarray,
    options: FilterOptions,
    *,
    affine_grad: np.ndarray | None = None,
    grad_norms: np.ndarray | None = None,
) -> Verdict:
    """Check candidate ``z`` against every row and every bound (module docstring).

    ``affine_grad``: the rows' Jacobian ``(n_rows, nz)`` when every row was proven affine
    (then it is the local gradient everywhere and no tangent stencil is needed);
    ``grad_norms``: its rows' norms in scaled variables, when already computed.
    """
    D = ctx.D
    n = z.shape[0]
    excess, zc = np.empty(n), np.empty(n)
    bounds_ok = clip_to_box(
        np.ascontiguousarray(z, dtype=float), ctx.lower, ctx.upper, options.tol, D, excess, zc
    )
    g, xs = evaluator.rows_exact(ctx, zc)
    R = g.shape[0]
    tol, rows_ok = np.empty(R), np.empty(R, dtype=np.bool_)
    if affine_grad is not None:
        grad_norm = row_norms(affine_grad * D[None, :]) if grad_norms is None else grad_norms
        if rows_hold(g, grad_norm, np.abs(g), np.zeros(R), options.tol, tol, rows_ok) and bounds_ok:
            return Verdict(
                z=zc, feasible=True, g=g, tol=tol, grad_norm=grad_norm, xs=xs,
                bound_excess=excess, rows_ok=rows_ok,
            )  # fmt: skip
        # not passed: decide with the tangent stencil below, which also measures the rows'
        # rounding noise at this point
    nz = zc.shape[0]
    s = np.empty(nz)
    rounding_step(zc, D, s)
    exact = evaluator.exact_tangent(ctx, zc)
    if exact is not None:  # the exact gradient (dtcbf.engines.derivatives): no stencil
        J = exact[1]
        G = evaluator.rows(ctx, np.vstack([zc + s, zc - s]))
        Gt = G
    else:
        h = options.grad_step * D
        E = np.diag(h)
        G = evaluator.rows(ctx, np.vstack([zc + E, zc - E, zc + s, zc - s]))
        J = difference_jacobian(g, G[:nz], G[nz : 2 * nz], h)  # (rows, nz)
        Gt = G[: 2 * nz]
    Jz = J * D[None, :]  # scaled
    grad_norm = row_norms(np.where(np.isfinite(Jz), Jz, 0.0))
    # the rounding level: 64 eps times the largest |g_j| nearby (the stencil's finite values)
    mag = np.max(np.abs(np.vstack([g[None, :], np.where(np.isfinite(Gt), Gt, 0.0)])), axis=0)
    # the rows' rounding noise here, measured over a few ulps (a row computed from terms far
    # larger than its value -- states of 1e5 in h, differences of h along the rollout --
    # cannot be decided below it, whatever its gradient), so that a kink or a curve of the
    # row, which the tangent stencil's second differences would show, cannot widen it
    noise = np.empty(g.shape[0])
    rounding_noise(g, G[-2], G[-1], J, s, noise)
    every = rows_hold(g, grad_norm, mag, noise, options.tol, tol, rows_ok)
    feasible = bool(bounds_ok and every)
    return Verdict(
        z=zc, feasible=feasible, g=g, tol=tol, grad_norm=grad_norm, xs=xs,
        bound_excess=excess, rows_ok=rows_ok,
    )  # fmt: skip
