"""The probe of a step: the rows at the clipped target ``z0``, at a stencil one scaled unit
wide and at random points, from which the step's linear model, which rows are affine, and each
row's scale are read (the first thing every step does, on either path)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from ..engines.host import affinity
from ..errors import ValidationError
from ..numerics import probe_design, row_scale, stencil_jacobian
from ..options import FilterOptions
from .problem import StepContext

__all__ = ["Probe", "probe", "LinearModel", "linear_model"]


class Probe(NamedTuple):
    """The step's linear model at ``z0``.

    Attributes:
        g0: the rows at ``z0``.
        J: their Jacobian ``(n_rows, nz)`` (central differences one scaled unit wide).
        affine: per row, whether it equals its linear model at every probe point.
        curvature: per row, its largest departure from the model, relative to the gradient
            norm times the distance (0 for affine rows).
        scales: per row, its scale for comparing violations across rows.
    """

    g0: np.ndarray
    J: np.ndarray
    affine: np.ndarray
    curvature: np.ndarray
    scales: np.ndarray


def probe(
    ctx: StepContext, evaluator: Any, probe_R: np.ndarray, options: FilterOptions,
    row_names: Any, nu: int,
) -> Probe:  # fmt: skip
    """The probe of the step ``ctx`` by ``evaluator``, with the seeded uniforms ``probe_R``.

    Raises:
        ValidationError: a row is not finite at ``z0`` (named, with the state and input).
    """
    D, z0 = ctx.D, ctx.z0
    nz = z0.shape[0]
    Z = np.empty((1 + 2 * nz + 2 * probe_R.shape[0], nz))
    probe_design(z0, D, ctx.lower, ctx.upper, probe_R, Z)
    G = evaluator.rows(ctx, Z)
    g0 = G[0]
    if not np.isfinite(g0).all():
        bad = [row_names[i] for i in np.flatnonzero(~np.isfinite(g0))]
        raise ValidationError(
            f"constraint rows {bad} are not finite at x = {ctx.x}, u = {z0[:nu]} "
            f"(k = {ctx.k}); check the barrier / Lyapunov functions and the system step"
        )
    J = np.empty((G.shape[1], nz))
    finite = stencil_jacobian(G, D, J)
    affine, curvature = affinity(g0, J, z0, D, Z[1:], G[1:], options.affine_tol)
    if not finite:
        _, Jt = evaluator.tangent(ctx, z0, options.grad_step)  # the wide stencil left the domain
        J = np.where(np.isfinite(J), J, np.where(np.isfinite(Jt), Jt, 0.0))
    scales = np.empty(G.shape[1])
    row_scale(G, np.ascontiguousarray(J), D, scales)
    return Probe(g0, J, affine, curvature, scales)


class LinearModel(NamedTuple):
    """The probe's rows as the QPs take them: ``g0 + J (z - z0) >= 0`` normalised in scaled
    variables to ``A zeta >= b`` (:func:`~dtcbf.solvers.sqp.normalised_rows`: ``norms`` the
    gradient norms, ``live`` the rows whose gradient is above the rounding level of their
    value; ``A``, ``b`` the live rows), and which rows are affine."""

    g0: np.ndarray
    J: np.ndarray
    norms: np.ndarray
    live: np.ndarray
    A: np.ndarray
    b: np.ndarray
    affine: np.ndarray


def linear_model(p: Probe, ctx: StepContext) -> LinearModel:
    """The probe's :class:`LinearModel` at the step's ``z0``."""
    from ..solvers.sqp import normalised_rows

    norms, live, A, b = normalised_rows(p.g0, p.J, ctx.z0, ctx.D)
    return LinearModel(p.g0, p.J, norms, live, A, b, p.affine)
