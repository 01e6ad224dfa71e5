"""The data of one filter step: the layout of ``z`` and an immutable per-step context."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["StepContext", "StepConstants", "StepProblem", "scaled_cost", "row_norms"]


def row_norms(M: np.ndarray, axis: int = 1) -> np.ndarray:
    """Euclidean norms along ``axis`` without overflow or underflow of the squares (a row of
    size 1e160 or 1e-200 has the norm it has, not inf or 0; a row holding inf or nan: inf)."""
    from ..numerics import row_norms_kernel

    M = np.asarray(M, dtype=float)
    M = np.ascontiguousarray(M if axis == 1 else M.T)
    out = np.empty(M.shape[0])
    row_norms_kernel(M, out)
    return out


def scaled_cost(weight: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal Hessian ``Hs`` of ``sum w (z - t)^2`` in ``zeta = z / D``, and the ratios ``r``
    giving its gradient ``-r t / D`` for a target ``t``.

    Divided by its largest curvature (the minimiser is unchanged): ``2 w D^2`` reaches 1e11 for
    ``|u| ~ 3e5``, where DAQP declares feasible QPs infeasible. The ratios
    ``r_i = w_i D_i^2 / max_j w_j D_j^2`` are formed from logarithms, so no square overflows
    (bounds of 1e200 are bounds like any other).
    """
    with np.errstate(divide="ignore"):
        log_c = np.log(weight) + 2.0 * np.log(D)
    top = np.max(log_c, initial=-np.inf)
    r = np.exp(log_c - top) if np.isfinite(top) else np.ones_like(weight)
    return np.maximum(r, 1e-12), r


@dataclass(frozen=True)
class StepContext:
    """Everything one step's solve reads: state, time, auxiliary state, bounds and cost.

    ``z = (u, extras)``; ``D`` scales it (``zeta = z / D``); ``z0`` is the clipped target
    (the nominal input and the extras' targets, clipped to the bounds); ``target`` is the
    cost's target with ``u_nom`` clipped to the box widened by 1e6 scaled units (the minimiser
    over the box is unchanged for any reasonable problem, and ``u_nom = 1e308`` stays finite
    in the scaled cost).
    """

    x: np.ndarray
    k: int
    aux: tuple[Any, ...]
    lower: np.ndarray
    upper: np.ndarray
    weight: np.ndarray
    target: np.ndarray
    D: np.ndarray
    z0: np.ndarray
    Hs: np.ndarray
    fs: np.ndarray

    @property
    def lbs(self) -> np.ndarray:
        return self.lower / self.D

    @property
    def ubs(self) -> np.ndarray:
        return self.upper / self.D

    def cost(self, Z: np.ndarray) -> np.ndarray:
        """The scaled cost ``0.5 zeta' Hs zeta + fs' zeta`` of candidates ``Z (B, nz)``."""
        zeta = np.atleast_2d(Z) / self.D
        return 0.5 * np.sum(self.Hs * zeta**2, axis=1) + zeta @ self.fs


@dataclass(frozen=True)
class StepProblem:
    """The linearised per-step problem, in the original (unscaled) variables.

    Each row reads ``c + J z >= 0`` around ``z0``; for affine rows this is exact.

    Attributes:
        z0: point of linearisation ``(nz,)``; ``u`` is ``z[:nu]``.
        J: row Jacobians ``(nrows, nz)`` (central differences one scaled unit wide).
        c: row offsets ``(nrows,)``, so that ``g(z) ~= c + J z``.
        g0: row values at ``z0``.
        curvature: per row, the largest departure from the linear model seen at the probe
            points, relative to the gradient norm times the distance (0 for affine rows).
        affine: per row, whether the affinity test found it affine (cross terms included).
        lower, upper: bounds on ``z``.
        weight, target: the cost ``sum weight * (z - target)**2``.
        scale: the variable scaling ``D``.
        row_names, var_names: labels.
    """

    z0: np.ndarray
    J: np.ndarray
    c: np.ndarray
    g0: np.ndarray
    curvature: np.ndarray
    affine: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    weight: np.ndarray
    target: np.ndarray
    scale: np.ndarray
    row_names: list[str]
    var_names: list[str]


@dataclass(frozen=True)
class StepConstants:
    """What every step's :class:`StepContext` of one filter shares, computed once: the bounds
    on ``z``, the cost's weights and the extras' targets, the scaling ``D``, the scaled cost's
    curvature ``Hs`` (``H = diag(Hs)``) and gradient ratios ``cost_r`` (:func:`scaled_cost`),
    the box widened by 1e6 scaled units (``far_lower``, ``far_upper``), and the uniforms of
    the random probes (seeded, ``(probes, nz)``)."""

    lower: np.ndarray
    upper: np.ndarray
    weight: np.ndarray
    x_target: np.ndarray
    D: np.ndarray
    Hs: np.ndarray
    cost_r: np.ndarray
    H: np.ndarray
    far_lower: np.ndarray
    far_upper: np.ndarray
    probe_R: np.ndarray

    @classmethod
    def of(
        cls, lower: np.ndarray, upper: np.ndarray, weight: np.ndarray, x_target: np.ndarray,
        D: np.ndarray, probe_R: np.ndarray,
    ) -> StepConstants:  # fmt: skip
        Hs, cost_r = scaled_cost(weight, D)
        with np.errstate(invalid="ignore", over="ignore"):
            far_lower, far_upper = lower - 1e6 * D, upper + 1e6 * D
        return cls(
            lower=lower, upper=upper, weight=weight, x_target=x_target, D=D, Hs=Hs,
            cost_r=cost_r, H=np.diag(Hs), far_lower=far_lower, far_upper=far_upper,
            probe_R=probe_R,
        )  # fmt: skip

    def context(
        self, x: np.ndarray, k: int, aux: tuple[Any, ...], u_nom: np.ndarray
    ) -> StepContext:
        """The context of the step at ``x`` (time ``k``) for the nominal input ``u_nom``."""
        lower, upper, D = self.lower, self.upper, self.D
        target = np.concatenate([u_nom, self.x_target])
        z0 = np.minimum(np.maximum(target, lower), upper)
        # a target beyond 1e6 scaled units of the box is moved there (the minimiser over the
        # box is the same to ~1e-6 relative, and the scaled cost stays finite for u_nom = 1e308)
        target = np.minimum(np.maximum(target, self.far_lower), self.far_upper)
        return StepContext(
            x=x, k=k, aux=aux, lower=lower, upper=upper, weight=self.weight, target=target,
            D=D, z0=z0, Hs=self.Hs, fs=-self.cost_r * (target / D),
        )  # fmt: skip
