"""Discrete-time systems ``x_{k+1} = f(x_k, u_k, k)`` (paper eq. (1)).

A :class:`DiscreteSystem` wraps any step map; nothing requires it to be linear or
control-affine. It may additionally expose

* ``step_batch(X, U, k)``: the same map over a batch, ``X`` of shape ``(B, nx)`` and ``U`` of
  shape ``(B, nu)``, used to evaluate many candidate inputs at once (finite differences,
  relative-degree probes, parameter sweeps);
* ``control_affine(x, k) -> (f0, G)``: the structure ``x_{k+1} = f0 + G u`` when it holds;
* ``jacobian(x, u, k) -> (A, B)``: the step's exact Jacobians ``A = df/dx`` and ``B = df/du``.
  With them (and the barriers' gradients) the host engine builds the rows' tangents by
  forward-mode differentiation along the rollout instead of finite-difference stencils
  (:mod:`dtcbf.engines.derivatives`); they are checked against central differences of
  ``step`` when a filter is prepared, and a mismatch is an error naming the entry.

When ``step_batch`` is missing the library calls ``step`` on the batch transposed (``x`` of
shape ``(nx, B)``, ``u`` of shape ``(nu, B)``) where that is checked to give the same values,
and otherwise loops over ``step`` (:mod:`dtcbf.engines.vectorise`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .._interrupts import reraise_interrupt
from ..engines.vectorise import Transposition
from ..errors import (
    DTCBFError,
    ShapeError,
    ValidationError,
    as_matrix,
    as_name,
    as_real,
    as_vector,
    call_user,
    is_float_array,
    known_kwargs,
    real_array,
    returned_array,
    short_repr,
)

__all__ = ["DiscreteSystem", "LinearSystem"]

# what each user function must accept, for the message when it fails on its arguments
_ARGS = {
    "step": "x of shape ({nx},), u of shape ({nu},) and the time step k",
    "step_batch": "X of shape (B, {nx}), U of shape (B, {nu}) and the time step k",
    "control_affine": "x of shape ({nx},) and the time step k, and return (f0, G)",
    "jacobian": "x of shape ({nx},), u of shape ({nu},) and the time step k, and return (A, B)",
}

StepFn = Callable[[np.ndarray, np.ndarray, int], Any]
BatchStepFn = Callable[[np.ndarray, np.ndarray, int], Any]
AffineFn = Callable[[np.ndarray, int], tuple[Any, Any]]
JacobianFn = Callable[[np.ndarray, np.ndarray, int], tuple[Any, Any]]


class DiscreteSystem:
    """A discrete-time system ``x_{k+1} = step(x_k, u_k, k)``.

    Args:
        step: the map ``(x (nx,), u (nu,), k: int) -> x_next (nx,)``; it may depend on ``k``.
        nx: state dimension.
        nu: input dimension.
        step_batch: optional vectorised map ``(X (B, nx), U (B, nu), k) -> (B, nx)``.
        control_affine: optional ``(x, k) -> (f0 (nx,), G (nx, nu))`` with
            ``step(x, u, k) == f0 + G @ u``.
        jacobian: optional ``(x, u, k) -> (A (nx, nx), B (nx, nu))``, the exact partial
            derivatives ``df/dx`` and ``df/du`` of the step (module docstring).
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
        jacobian: JacobianFn | None = None,
        dt: float | None = None,
        name: str = "system",
    ) -> None:
        name = as_name(name)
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
        if jacobian is not None and not callable(jacobian):
            raise ValidationError(
                f"jacobian must be callable (x, u, k) -> (A, B) or None, got {short_repr(jacobian)}"
            )
        if dt is not None:
            try:
                dt_f = as_real(dt, "dt")
            except ValidationError as exc:
                raise ValidationError(
                    f"dt = {short_repr(dt)}; the sampling time must be a finite number > 0 in "
                    "seconds (or None for unitless steps)"
                ) from exc
            if not np.isfinite(dt_f) or dt_f <= 0:
                raise ValidationError(f"dt = {dt!r}; the sampling time must be a finite number > 0")
            dt = dt_f
        self.dt = dt
        self._step = step
        self._step_batch = step_batch
        # whether step runs on transposed batches (without step_batch; dtcbf.engines.vectorise)
        self.transposition = Transposition()
        self._control_affine = control_affine
        self._jacobian = jacobian
        self.nx = int(nx)
        self.nu = int(nu)
        self.name = str(name)

    @property
    def is_control_affine(self) -> bool:
        """Whether the system exposes ``x_{k+1} = f0(x, k) + G(x, k) u``."""
        return self._control_affine is not None

    # -- exact derivatives (dtcbf.engines.derivatives) -------------------------------------

    @property
    def derivative_horizon(self) -> int:
        """How many steps of a rollout :meth:`sensitivity` differentiates exactly: unbounded
        (a large number) with ``jacobian``, 0 without (the filter then uses stencils)."""
        return 1 << 30 if self._jacobian is not None else 0

    def jacobians(self, x: np.ndarray, u: np.ndarray, k: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B) = (df/dx (nx, nx), df/du (nx, nu))`` at ``(x, u, k)`` from ``jacobian``,
        checked: real numbers of those shapes (finiteness is the caller's).

        Raises:
            ValidationError: if the system has no ``jacobian``, or it fails or returns
                anything else.
        """
        if self._jacobian is None:
            raise ValidationError(
                f"{self.name} has no jacobian; pass jacobian=(x, u, k) -> (A, B) to DiscreteSystem"
            )
        out = self._call(self._jacobian, "jacobian", x, u, k)
        label = f"{self.name}.jacobian"
        if not isinstance(out, (tuple, list)) or len(out) != 2:
            raise ValidationError(
                f"{label} returned {short_repr(out)}; it must return a pair (A, B) with A = df/dx "
                f"of shape ({self.nx}, {self.nx}) and B = df/du of shape ({self.nx}, {self.nu})"
            )
        want = f"real numbers, A of shape ({self.nx}, {self.nx}), B of shape ({self.nx}, {self.nu})"
        A, B = (v if is_float_array(v) else returned_array(v, label, want) for v in out)
        if B.ndim == 1 and self.nu == 1:
            B = B.reshape(-1, 1)
        if A.shape != (self.nx, self.nx):
            raise ShapeError(f"{label}: A has shape {A.shape}, expected ({self.nx}, {self.nx})")
        if B.shape != (self.nx, self.nu):
            raise ShapeError(f"{label}: B has shape {B.shape}, expected ({self.nx}, {self.nu})")
        return A, B

    def sensitivity(
        self, x: np.ndarray, u: np.ndarray, k: int, S: np.ndarray | None,
        reads: tuple[int, ...] | None = None,
    ) -> np.ndarray:  # fmt: skip
        """``d x_{k+1} / d u`` ``(nx, nu)`` along a rollout holding ``u``, from ``S = d x_k / d u``
        (``None``: ``x_k`` does not depend on ``u``): ``A S + B``; ``reads``: the entries of
        ``x_{k+1}`` read (``None``: all; a subclass may leave the others ``nan``). A subclass
        with a cheaper product overrides it (and :attr:`derivative_horizon`)."""
        A, B = self.jacobians(x, u, k)
        return B.copy() if S is None else A @ S + B

    def _call(self, fn: Any, label: str, *args: Any) -> Any:
        """Call the user's ``fn`` (see :func:`dtcbf.errors.call_user`)."""
        return call_user(fn, args, self._failed, label, args)

    def _failed(self, exc: Exception, label: str, args: tuple[Any, ...]) -> ValidationError:
        shapes = ", ".join(str(np.shape(a)) for a in args[:-1])
        return ValidationError(
            f"{self.name}.{label} failed on arguments of shapes {shapes} at k={args[-1]}: "
            f"{type(exc).__name__}: {exc}; the {label} function must accept "
            f"{_ARGS[label].format(nx=self.nx, nu=self.nu)}"
        )

    def _checked_state(self, value: Any, label: str) -> np.ndarray:
        """What ``step`` returned: real numbers of shape ``(nx,)`` (finiteness not checked)."""
        if is_float_array(value):
            out = value
        else:
            out = returned_array(
                value,
                f"{self.name}.{label}",
                f"the next state as a vector of nx = {self.nx} real numbers",
            )
        if out.shape != (self.nx,):
            raise ShapeError(
                f"{self.name}.{label} returned shape {out.shape}, expected ({self.nx},); "
                "the step function must return the next state as a vector of length nx"
            )
        return out

    def _arg(self, value: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
        arr = real_array(value, name)
        if arr.ndim == 0 and shape == (1,):  # a number for a one-entry vector
            arr = arr.reshape(1)
        if arr.shape != shape:
            raise ShapeError(f"{name} has shape {arr.shape}, expected {shape}")
        return arr

    @property
    def step_function(self) -> StepFn:
        """The user's ``step(x, u, k)`` as given (what the compiled engine compiles)."""
        return self._step

    @classmethod
    def evaluates_as_given(cls) -> bool:
        """Whether this class predicts with the user's ``step`` / ``step_batch`` as given
        (a subclass overriding the evaluation is run on the host)."""
        return cls.step is DiscreteSystem.step and cls._batch is DiscreteSystem._batch

    def step(self, x: np.ndarray, u: np.ndarray, k: int = 0) -> np.ndarray:
        """Return ``x_{k+1}`` of shape ``(nx,)``, checked for shape and finiteness.

        Raises:
            ShapeError: if ``x`` or ``u`` has the wrong shape, or the step function returns one.
            ValidationError: if the step function returns anything but real numbers (a string,
                complex values, ...), a non-finite state, or fails on its arguments.
        """
        x = self._arg(x, "x", (self.nx,))
        u = self._arg(u, "u", (self.nu,))
        out = self._checked_state(self._call(self._step, "step", x, u, k), "step")
        if not np.isfinite(out).all():
            raise self._non_finite(out, x, u, k)
        return out

    def _non_finite(self, out: np.ndarray, x: Any, u: Any, k: int) -> ValidationError:
        return ValidationError(
            f"{self.name}.step returned a non-finite state {out} at k={k} "
            f"from x={np.asarray(x)} and u={np.asarray(u)}"
        )

    def step_batch(self, X: np.ndarray, U: np.ndarray, k: int = 0) -> np.ndarray:
        """Apply the step to a batch: ``X (B, nx)``, ``U (B, nu)`` -> ``(B, nx)``.

        Non-finite entries are returned as they are: callers decide what they mean.

        Raises:
            ShapeError: if ``X`` or ``U`` has the wrong shape, or the step function returns one.
            ValidationError: if the step function returns anything but real numbers.
        """
        X = real_array(X, "X")
        if X.ndim != 2 or X.shape[1] != self.nx:
            raise ShapeError(f"X has shape {X.shape}, expected (B, {self.nx})")
        U = self._arg(U, "U", (X.shape[0], self.nu))
        return self._batch(X, U, k)

    def _batch(self, X: np.ndarray, U: np.ndarray, k: int) -> np.ndarray:
        """:meth:`step_batch` on arguments already checked."""
        if self._step_batch is not None:
            out = self._call(self._step_batch, "step_batch", X, U, k)
            if not is_float_array(out):
                out = returned_array(
                    out,
                    f"{self.name}.step_batch",
                    f"the next states as an array of shape {X.shape} of real numbers",
                )
            if out.shape != X.shape:
                raise ShapeError(
                    f"{self.name}.step_batch returned shape {out.shape}, expected {X.shape}"
                )
            return out
        auto = self.transposition
        if auto.refused:
            return self._each(X, U, k)
        out = auto.evaluate(
            self._step, (np.ascontiguousarray(X.T), np.ascontiguousarray(U.T)), (k,),
            (self.nx, X.shape[0]), lambda: self._each(X, U, k).T,
        )  # fmt: skip
        return np.ascontiguousarray(out.T)  # (B, nx), not a view of what step returned

    def _each(self, X: np.ndarray, U: np.ndarray, k: int) -> np.ndarray:
        """``step`` on each row of ``X`` and ``U`` (checked), ``(B, nx)``."""
        out = np.empty(X.shape)
        step, shape = self._step, (self.nx,)
        b = 0
        try:
            for b in range(X.shape[0]):
                r = step(X[b], U[b], k)
                if type(r) is np.ndarray and r.dtype == np.float64 and r.shape == shape:
                    out[b] = r
                else:
                    out[b] = self._checked_state(r, "step")
        except DTCBFError:
            raise
        except Exception as exc:  # noqa: BLE001 - as call_user: the user's step failed
            reraise_interrupt(exc)
            raise self._failed(exc, "step", (X[b], U[b], k)) from exc
        return out

    def exact_rollout(self, x: np.ndarray, u: np.ndarray, k: int, horizon: int) -> np.ndarray:
        """``horizon`` steps of :meth:`step` from ``x`` holding ``u`` (float arrays of the
        right shapes), ``(horizon + 1, 1, nx)``: the plant's own map, one state at a time, with
        :meth:`step`'s checks and messages (a non-finite state raises)."""
        xs = np.empty((horizon + 1, 1, self.nx))
        xs[0, 0] = x
        if type(self).step is not DiscreteSystem.step:  # a subclass's own step
            for i in range(horizon):
                xs[i + 1, 0] = self.step(xs[i, 0], u, k + i)
            return xs
        for i in range(horizon):
            out = self._each(xs[i], u[None, :], k + i)[0]
            if not np.isfinite(out).all():
                raise self._non_finite(out, xs[i, 0], u, k + i)
            xs[i + 1, 0] = out
        return xs

    def _affine(self, x: np.ndarray, k: int, *, finite: bool) -> tuple[np.ndarray, np.ndarray]:
        """``(f0, G)`` from ``control_affine``, checked: real numbers of shapes ``(nx,)`` and
        ``(nx, nu)``, and finite when ``finite``."""
        assert self._control_affine is not None
        out = self._call(self._control_affine, "control_affine", x, k)
        if not isinstance(out, (tuple, list)) or len(out) != 2:
            raise ValidationError(
                f"{self.name}.control_affine returned {short_repr(out)}; it must return a pair "
                f"(f0, G) with f0 of shape ({self.nx},) and G of shape ({self.nx}, {self.nu})"
            )
        f0, G = out
        label = f"{self.name}.control_affine"
        if finite:
            return (
                as_vector(f0, f"{label} f0", self.nx),
                as_matrix(G, f"{label} G", (self.nx, self.nu)),
            )
        want = (
            f"real numbers, f0 of shape ({self.nx},) and G of shape ({self.nx}, {self.nu}), "
            "with x_(k+1) = f0 + G u"
        )
        f0_ = f0 if is_float_array(f0) else returned_array(f0, f"{label} (f0)", want)
        G_ = G if is_float_array(G) else returned_array(G, f"{label} (G)", want)
        if G_.ndim == 1 and self.nu == 1:
            G_ = G_.reshape(-1, 1)
        if f0_.shape != (self.nx,):
            raise ShapeError(f"{label} f0 has shape {f0_.shape}, expected ({self.nx},)")
        if G_.shape != (self.nx, self.nu):
            raise ShapeError(f"{label} G has shape {G_.shape}, expected ({self.nx}, {self.nu})")
        return f0_, G_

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
        x = self._arg(x, "x", (self.nx,))
        return self._affine(x, k, finite=True)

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
        x = self._arg(x, "x", (self.nx,))
        U = real_array(U, "U")
        if U.ndim != 2 or U.shape[1] != self.nu:
            raise ShapeError(f"U has shape {U.shape}, expected (B, {self.nu})")
        if not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) or horizon < 0:
            raise ValidationError(f"horizon = {horizon!r}; it must be an integer >= 0")
        return self.predict(x, U, k, int(horizon))

    @property
    def batched(self) -> bool:
        """Whether a batch is predicted in one call (``step_batch``, or ``step`` accepted on
        transposed batches): then evaluating a few candidates more costs next to nothing."""
        return self._step_batch is not None or self.transposition.accepted

    def uses_affine(self, B: int, horizon: int) -> bool:
        """Whether :meth:`predict` of ``B`` candidates takes the first step from ``(f0, G)``."""
        return self._control_affine is not None and horizon > 0 and B > 1

    def affine_at(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(f0, G)`` at ``x`` and ``k`` as :meth:`predict` reads them: shapes checked, values
        not (non-finite predictions are the callers')."""
        return self._affine(x, k, finite=False)

    def predict(
        self, x: np.ndarray, U: np.ndarray, k: int, horizon: int, *,
        affine: tuple[np.ndarray, np.ndarray] | None = None,
        last_reads: tuple[int, ...] | None = None,
    ) -> np.ndarray:  # fmt: skip
        """:meth:`rollout` of arguments already checked (``x (nx,)``, ``U (B, nu)`` float
        arrays, ``horizon >= 0``); ``affine``: :meth:`affine_at` at ``(x, k)`` when the caller
        has it (it does not change between the candidates of one step; given, it is used for
        one candidate too); ``last_reads``: the entries of the last state the caller reads
        (``None``: all), which :meth:`partial_step` may compute alone."""
        B = U.shape[0]
        out = np.empty((horizon + 1, B, self.nx))
        out[0] = x
        start = 0
        with np.errstate(over="ignore", invalid="ignore"):  # callers check finiteness
            if self.uses_affine(B, horizon) or (affine is not None and horizon > 0):
                # one evaluation of (f0, G) gives x_{k+1} for every candidate input
                f0, G = self._affine(x, k, finite=False) if affine is None else affine
                out[1] = f0 + U @ G.T
                start = 1
            for i in range(start, horizon):
                if last_reads is not None and i == horizon - 1:
                    out[i + 1] = self.partial_step(out[i], U, k + i, last_reads)
                else:
                    out[i + 1] = self._batch(out[i], U, k + i)
        return out

    def partial_step(
        self, X: np.ndarray, U: np.ndarray, k: int, entries: tuple[int, ...]
    ) -> np.ndarray:
        """The batched step where only ``entries`` of the next states are read: the whole
        step here (a subclass computing those alone sets the others to ``nan``)."""
        return self._batch(X, U, k)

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
        name = as_name(name)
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
