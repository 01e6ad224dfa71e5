"""Discrete-time systems ``x_{k+1} = f(x_k, u_k, k)`` (paper eq. (1)).

A :class:`DiscreteSystem` wraps any step map; nothing requires it to be linear or
control-affine. It may additionally expose

* ``step_batch(X, U, k)``: the same map over a batch, ``X`` of shape ``(B, nx)`` and ``U`` of
  shape ``(B, nu)``, used to evaluate many candidate inputs at once (finite differences,
  relative-degree probes, parameter sweeps);
* ``control_affine(x, k) -> (f0, G)``: the structure ``x_{k+1} = f0 + G u`` when it holds.

When ``step_batch`` is missing the library loops over ``step``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .errors import ShapeError, ValidationError, as_matrix, as_vector, known_kwargs

__all__ = ["DiscreteSystem", "LinearSystem"]

StepFn = Callable[[np.ndarray, np.ndarray, int], Any]
BatchStepFn = Callable[[np.ndarray, np.ndarray, int], Any]
AffineFn = Callable[[np.ndarray, int], tuple[Any, Any]]


class DiscreteSystem:
    """A discrete-time system ``x_{k+1} = step(x_k, u_k, k)``.

    Args:
        step: the map ``(x (nx,), u (nu,), k: int) -> x_next (nx,)``; it may depend on ``k``.
        nx: state dimension.
        nu: input dimension.
        step_batch: optional vectorised map ``(X (B, nx), U (B, nu), k) -> (B, nx)``.
        control_affine: optional ``(x, k) -> (f0 (nx,), G (nx, nu))`` with
            ``step(x, u, k) == f0 + G @ u``.
        dt: sampling time [s] (``None``: steps are unitless, simulations count ``t = k``).
        name: a label used in messages.
    """

    @known_kwargs
    def __init__(
        self,
        step: StepFn,
        *,
        nx: int,
        nu: int,
        step_batch: BatchStepFn | None = None,
        control_affine: AffineFn | None = None,
        dt: float | None = None,
        name: str = "system",
    ) -> None:
        if not callable(step):
            raise ValidationError(f"step must be callable (x, u, k) -> x_next, got {step!r}")
        for label, n in (("nx", nx), ("nu", nu)):
            if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
                raise ValidationError(f"{label} must be a positive integer, got {n!r}")
        if step_batch is not None and not callable(step_batch):
            raise ValidationError(f"step_batch must be callable or None, got {step_batch!r}")
        if control_affine is not None and not callable(control_affine):
            raise ValidationError(
                f"control_affine must be callable or None, got {control_affine!r}"
            )
        if dt is not None:
            dt_f = float(dt)
            if not np.isfinite(dt_f) or dt_f <= 0:
                raise ValidationError(f"dt = {dt!r}; the sampling time must be a finite number > 0")
            dt = dt_f
        self.dt = dt
        self._step = step
        self._step_batch = step_batch
        self._control_affine = control_affine
        self.nx = int(nx)
        self.nu = int(nu)
        self.name = name

    @property
    def is_control_affine(self) -> bool:
        """Whether the system exposes ``x_{k+1} = f0(x, k) + G(x, k) u``."""
        return self._control_affine is not None

    def step(self, x: np.ndarray, u: np.ndarray, k: int = 0) -> np.ndarray:
        """Return ``x_{k+1}`` of shape ``(nx,)``, checked for shape and finiteness."""
        out = np.asarray(self._step(x, u, k), dtype=float)
        if out.shape != (self.nx,):
            raise ShapeError(
                f"{self.name}.step returned shape {out.shape}, expected ({self.nx},); "
                "the step function must return the next state as a vector of length nx"
            )
        if not np.isfinite(out).all():
            raise ValidationError(
                f"{self.name}.step returned a non-finite state {out} at k={k} "
                f"from x={np.asarray(x)} and u={np.asarray(u)}"
            )
        return out

    def step_batch(self, X: np.ndarray, U: np.ndarray, k: int = 0) -> np.ndarray:
        """Apply the step to a batch: ``X (B, nx)``, ``U (B, nu)`` -> ``(B, nx)``.

        Non-finite entries are returned as they are: callers decide what they mean.
        """
        if self._step_batch is not None:
            out = np.asarray(self._step_batch(X, U, k), dtype=float)
            if out.shape != X.shape:
                raise ShapeError(
                    f"{self.name}.step_batch returned shape {out.shape}, expected {X.shape}"
                )
            return out
        rows = [np.asarray(self._step(x, u, k), dtype=float) for x, u in zip(X, U)]
        for r in rows:
            if r.shape != (self.nx,):
                raise ShapeError(
                    f"{self.name}.step returned shape {r.shape}, expected ({self.nx},); "
                    "the step function must return the next state as a vector of length nx"
                )
        return np.array(rows).reshape(X.shape)

    def affine_terms(self, x: np.ndarray, k: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(f0, G)`` with ``x_{k+1} = f0 + G u``.

        Raises:
            ValidationError: if the system does not expose a control-affine structure.
        """
        if self._control_affine is None:
            raise ValidationError(
                f"{self.name} does not expose a control-affine structure; "
                "pass control_affine=(x, k) -> (f0, G) to DiscreteSystem"
            )
        f0, G = self._control_affine(x, k)
        return (
            as_vector(f0, f"{self.name}.control_affine f0", self.nx),
            as_matrix(G, f"{self.name}.control_affine G", (self.nx, self.nu)),
        )

    def rollout(self, x: np.ndarray, U: np.ndarray, k: int, horizon: int) -> np.ndarray:
        """Predict ``horizon`` steps ahead from ``x`` for each input in ``U``, holding it.

        Args:
            x: the current state, shape ``(nx,)``.
            U: candidate inputs, shape ``(B, nu)``; input ``U[b]`` is applied at every step.
            k: the current time step.
            horizon: number of steps.

        Returns:
            Array of shape ``(horizon + 1, B, nx)``: ``out[i, b]`` is ``x_{k+i}`` under ``U[b]``.
            For a barrier of relative degree ``m``, ``h(x_{k+i})`` for ``i <= m`` depends on
            ``u_k`` only, so holding the input changes nothing that a DT-CBF reads. When the
            system exposes its control-affine structure, the first step of a batch is computed
            from one evaluation of ``(f0, G)``.
        """
        B = U.shape[0]
        out = np.empty((horizon + 1, B, self.nx))
        out[0] = x
        start = 0
        if self._control_affine is not None and horizon > 0 and B > 1:
            # one evaluation of (f0, G) gives x_{k+1} for every candidate input
            f0, G = self._control_affine(x, k)
            out[1] = np.asarray(f0, dtype=float) + U @ np.asarray(G, dtype=float).T
            start = 1
        with np.errstate(over="ignore", invalid="ignore"):  # callers check finiteness
            for i in range(start, horizon):
                out[i + 1] = self.step_batch(out[i], U, k + i)
        return out

    def __repr__(self) -> str:
        return f"DiscreteSystem(name={self.name!r}, nx={self.nx}, nu={self.nu})"


class LinearSystem(DiscreteSystem):
    """The LTI system ``x_{k+1} = A x_k + B u_k``.

    Args:
        A: state matrix, shape ``(nx, nx)``.
        B: input matrix, shape ``(nx, nu)`` (a vector is read as one input column).
    """

    @known_kwargs
    def __init__(
        self, A: Any, B: Any, *, dt: float | None = None, name: str = "linear system"
    ) -> None:
        A_ = as_matrix(A, "A", (None, None))
        if A_.shape[0] != A_.shape[1]:
            raise ShapeError(f"A has shape {A_.shape}, expected a square (nx, nx) matrix")
        B_ = as_matrix(B, "B", (A_.shape[0], None))
        self.A = A_
        self.B = B_
        super().__init__(
            self._lin_step,
            nx=A_.shape[0],
            nu=B_.shape[1],
            step_batch=self._lin_step_batch,
            control_affine=self._lin_affine,
            dt=dt,
            name=name,
        )

    def _lin_step(self, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        return self.A @ x + self.B @ u

    def _lin_step_batch(self, X: np.ndarray, U: np.ndarray, k: int) -> np.ndarray:
        return X @ self.A.T + U @ self.B.T

    def _lin_affine(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.A @ x, self.B

    def __repr__(self) -> str:
        return f"LinearSystem(nx={self.nx}, nu={self.nu})"
