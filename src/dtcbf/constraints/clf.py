"""Discrete-time control Lyapunov functions (paper Definition 1, eq. (3), problems (11)/(19)).

The relaxed DT-CLF condition is

    V(x_{k+1}) - V(x_k) + c3 * rho(x_k) <= delta

with ``rho(x) = ||x||^2`` (eq. (3), the default ``rate="norm"``) or ``rho(x) = V(x)``
(``rate="value"``), and the slack ``delta`` penalised by ``weight * delta**2`` in the cost.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..engines.vectorise import Transposition, map_states
from ..errors import (
    ShapeError,
    ValidationError,
    as_flag,
    as_items,
    as_name,
    as_real,
    as_vector,
    call_user,
    known_kwargs,
    returned_array,
    short_repr,
)
from .blocks import ConstraintBlock, RowEmitter
from .cbf import HighOrderCBF

__all__ = ["CLF", "HighOrderCLF", "LyapunovValue", "clf_decrease"]


def clf_decrease(v_next: np.ndarray, v_now: float, rate_term: float, c3: float) -> np.ndarray:
    """``V(x_{k+1}) - V(x_k) + c3 * rho(x_k)``, the left side of eq. (3)."""
    return v_next - v_now + c3 * rate_term


def _positive(value: Any, name: str, *, allow_zero: bool = False) -> float:
    v = as_real(value, name)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValidationError(f"{name} = {value!r}; it must be a finite number {bound}")
    return v


class CLF(ConstraintBlock):
    """A relaxed DT-CLF constraint on the state.

    Args:
        V: ``x (nx,) -> float``, the Lyapunov function, or ``(x, k) -> float`` (a function of
            two required parameters, or ``time_varying=True``): a time-varying CLF, whose row
            reads ``V(x_{k+1}, k + 1) - V(x_k, k)``.
        c3: decrease rate ``c3 > 0`` of eq. (3).
        weight: ``p`` in the cost term ``p * delta**2``.
        rate: ``"norm"`` for ``c3 ||x_k - goal||^2`` (eq. (3) literally, of the error) or
            ``"value"`` for ``c3 V(x_k - goal)``. ``"norm"`` asks for a decrease even where
            ``V`` is already flat (a ``V`` of some states only): its slack then grows and
            the CLF stalls; ``"value"`` asks for none where ``V = 0``.
        relaxed: when ``False`` there is no slack and the condition is a hard constraint.
        V_batch: optional vectorised ``X (B, nx) -> (B,)`` (of the error states, with
            ``goal``; ``(X, K)`` for a time-varying ``V``).
        goal: the state ``(nx,)`` the CLF drives to, or a reference ``k -> x_ref(k)`` (a
            callable returning ``(nx,)``): ``V`` and the rate are taken of the error
            ``x_k - x_ref(k)``, and the row compares ``V(x_{k+1} - x_ref(k+1))`` with
            ``V(x_k - x_ref(k))`` (default: the origin). Without it, ``rate="norm"`` measures
            the distance from the origin, and a CLF meant for another goal stalls.
        time_varying: whether ``V`` takes the time step (default: read from its signature).
        gradient: optional ``dV/dx`` of ``V``'s argument, ``e (nx,) -> (nx,)`` (``(e, k)`` for a
            time-varying ``V``): with it (and the system's Jacobians) the host engine's tangents
            of the CLF's row are exact (:mod:`dtcbf.engines.derivatives`), checked against
            central differences of ``V`` at the first points.
        priority: for a hard CLF (``relaxed=False``), its rank under the least-violation
            policy, as for :class:`~dtcbf.constraints.cbf.HighOrderCBF` (default 0; a relaxed CLF's
            slack always satisfies its row).
        name: label.
    """

    @property
    def horizon(self) -> int:
        return 1

    @known_kwargs
    def __init__(
        self,
        V: Callable[..., Any],
        *,
        c3: float,
        weight: float = 1.0,
        rate: str = "norm",
        relaxed: bool = True,
        V_batch: Callable[..., Any] | None = None,
        goal: Any = None,
        time_varying: bool | None = None,
        gradient: Callable[..., Any] | None = None,
        priority: int = 0,
        name: str = "V",
    ) -> None:
        from ..errors import as_priority
        from .barriers import takes_time

        name = as_name(name)
        self.priority = as_priority(priority)
        if not callable(V):
            raise ValidationError(f"V must be callable x -> V(x) or (x, k) -> V(x, k), got {V!r}")
        self.time_varying = (
            takes_time(V) if time_varying is None else as_flag(time_varying, "time_varying")
        )
        if V_batch is not None and not callable(V_batch):
            raise ValidationError(
                f"V_batch must be callable X (B, nx) -> (B,) or None, got {short_repr(V_batch)}"
            )
        if not isinstance(rate, str) or rate not in ("norm", "value"):
            raise ValidationError(f"rate = {rate!r}; use 'norm' (c3 ||x||^2) or 'value' (c3 V(x))")
        if gradient is not None and not callable(gradient):
            raise ValidationError(
                f"gradient = {short_repr(gradient)}; give dV/dx, e -> (nx,), or None"
            )
        self.V = V
        self.V_batch = V_batch
        self.gradient = gradient
        # whether V (without V_batch) runs on transposed batches (dtcbf.engines.vectorise)
        self.transposition = Transposition()
        self.c3 = _positive(c3, "c3")
        self.weight = _positive(weight, "weight")
        self.rate = rate
        self.relaxed = as_flag(relaxed, "relaxed")
        self.name = name
        # V and the rate are taken of the error x - goal, or x_k - x_ref(k) for a reference
        self.reference = goal if callable(goal) else None
        self.goal = None if goal is None or callable(goal) else as_vector(goal, "goal")
        # what the rows read: V of the error and (rate "norm") its squared size, both engines
        self.value = LyapunovValue(self)
        self.rate_value = LyapunovValue(self, norm=True)

    # -- block protocol ---------------------------------------------------------------------
    @property
    def n_extra(self) -> int:
        return 1 if self.relaxed else 0

    @property
    def extra_names(self) -> list[str]:
        return [f"delta[{self.name}]"] if self.relaxed else []

    def extra_spec(self) -> dict[str, np.ndarray]:
        n = self.n_extra
        return {
            "lower": np.full(n, -np.inf),
            "upper": np.full(n, np.inf),
            "weight": np.full(n, self.weight),
            "target": np.zeros(n),
            "scale": np.ones(n),
        }

    @property
    def row_names(self) -> list[str]:
        return [f"clf[{self.name}]"]

    @property
    def soft_rows(self) -> list[bool]:
        return [not self.relaxed]  # the slack always satisfies a relaxed CLF

    @property
    def slack_rows(self) -> list[tuple[int, int]]:
        return [(0, 0)] if self.relaxed else []

    def _eval(self, fn: Any, arg: np.ndarray, label: str, k: Any = None) -> Any:
        args = (arg,) if k is None else (arg, k)
        return call_user(fn, args, self.call_failed, arg, label)

    def call_failed(self, exc: Exception, arg: np.ndarray, label: str) -> ValidationError:
        batch = label == "V_batch"
        time = " and the time step k" if self.time_varying else ""
        what = "an array of states (B, nx)" if batch else "a state vector (nx,)"
        if batch and self.time_varying:
            time = " and the times K (B,)"
        return ValidationError(
            f"CLF {self.name!r}: {label} failed at {'a batch of states' if batch else 'a state'} "
            f"of shape {arg.shape}: {type(exc).__name__}: {exc}; {label} must accept " + what + time
        )

    def values(self, X: np.ndarray, K: np.ndarray | None = None) -> np.ndarray:
        """``V`` on the rows of ``X (B, nx)`` (at the times ``K (B,)`` of a time-varying
        ``V``; default 0), checked: one real number per state."""
        if not self.time_varying:
            K = None
        elif K is None:
            K = np.zeros(X.shape[0], dtype=np.int64)
        if self.V_batch is not None:
            out = returned_array(
                self._eval(self.V_batch, X, "V_batch", K),
                f"CLF {self.name!r} (V_batch)",
                f"one real number per state, shape ({X.shape[0]},)",
            )
            if out.size != X.shape[0]:
                raise ShapeError(
                    f"CLF {self.name!r}: V_batch returned shape {out.shape} for {X.shape[0]} "
                    f"states, expected ({X.shape[0]},); V_batch must return one number per state"
                )
            return out.reshape(X.shape[0])
        # V on transposed batches where that gives the same values (dtcbf.engines.vectorise)
        times = None if K is None else np.asarray(K, dtype=np.int64).reshape(-1)
        return map_states(self.transposition, self.V, X, times, self._value)

    def _value(self, x: np.ndarray, k: int | None) -> float:
        """``V(x)`` (``V(x, k)``) of one state, checked: one real number."""
        v = returned_array(self._eval(self.V, x, "V", k), f"CLF {self.name!r} (V)",
                           "one real number V(x)")  # fmt: skip
        if v.size != 1:
            raise ShapeError(
                f"CLF {self.name!r}: V returned shape {v.shape}; V must return one number "
                "V(x) per state (a scalar Lyapunov function)"
            )
        return float(v.reshape(()))

    def _of_error(self, X: np.ndarray, K: np.ndarray) -> np.ndarray:
        """``V(x_i - x_ref(k_i), k_i)`` on the rows of ``X (B, nx)`` at the times ``K (B,)``."""
        return self.values(self.error(X, K), K)

    def error(self, X: np.ndarray, K: np.ndarray) -> np.ndarray:
        """The states' error from the goal, ``X[i] - x_ref(K[i])`` (``X - goal``; ``X`` itself
        without a goal). ``X`` is ``(..., nx)`` with the time along its first axis."""
        if self.reference is not None:
            refs = np.stack([self._ref(int(k)) for k in np.asarray(K).reshape(-1)])
            return X - refs.reshape(refs.shape[:1] + (1,) * (X.ndim - 2) + refs.shape[1:])
        return X if self.goal is None else X - self.goal

    def _ref(self, k: int) -> np.ndarray:
        """``x_ref(k)``, checked: a finite vector of the state's size."""
        from ..errors import NotReal, float_array

        def failed(exc: Exception, k: int) -> ValidationError:
            return ValidationError(
                f"CLF {self.name!r}: goal(k) failed at k = {k}: {type(exc).__name__}: {exc}; a "
                "reference goal must accept the time step k and return the state x_ref(k) (nx,)"
            )

        ref: Any = self.reference
        out = call_user(ref, (k,), failed, k)
        try:
            r = float_array(out)
        except NotReal:
            r = np.full(1, np.nan)
        if (
            r.ndim != 1
            or (self._nx is not None and r.shape != (self._nx,))
            or not np.isfinite(r).all()
        ):
            raise ValidationError(
                f"CLF {self.name!r}: goal({k}) returned {short_repr(out)}; a reference must return "
                f"the state x_ref(k): {self._nx or 'nx'} finite numbers"
            )
        return r

    _nx: int | None = None

    def check_system(self, system: Any) -> None:
        """Raise :class:`ValidationError` if ``goal`` is not a state of ``system``."""
        if self.goal is not None and self.goal.shape != (system.nx,):
            raise ValidationError(
                f"CLF {self.name!r}: goal has {self.goal.shape[0]} entries but the system has "
                f"nx = {system.nx}; give the goal state, one entry per state"
            )
        if self.reference is not None:
            self._nx = int(system.nx)
            self._ref(0)

    def emit_rows(self, em: RowEmitter) -> None:
        """``delta - (V(x_{k+1}) - V(x_k) + c3 rho(x_k)) >= 0`` for each candidate (of the
        errors ``x_{k+i} - x_ref(k+i)``, at times ``k + i`` for a time-varying ``V``)."""
        v_now, v_next = em.state(self.value, 0), em.state(self.value, 1)
        rate = em.state(self.rate_value, 0) if self.rate == "norm" else v_now
        delta = em.extra(0) if self.relaxed else 0.0
        em.row(delta - clf_decrease(v_next, v_now, rate, em.const(self.c3)))

    def check_relative_degree(
        self, system: Any, x: Any, k: int = 0, *, input_scale: Any = 1.0
    ) -> None:
        """Raise :class:`~dtcbf.errors.RelativeDegreeError` unless ``V(x_{k+1})`` depends on
        ``u_k`` at ``x``: the CLF's row (3) is then a row in its slack alone, which the filter
        satisfies by the slack while ``u`` does nothing for the CLF (every step "solved")."""
        from ..errors import RelativeDegreeError
        from .barriers import Barrier
        from .cbf import detect_relative_degree

        self._of_error(np.asarray(x, dtype=float).reshape(1, -1), np.array([k]))  # V's checks
        neg = Barrier(LyapunovValue(self, negate=True), name=self.name, time_varying=True)
        d = detect_relative_degree(system, neg, x, k, input_scale=input_scale)  # V's degree
        if d == 1:
            return
        seen = (
            f"u_k first appears in V(x_(k+{d}))"
            if d is not None
            else f"u_k does not appear in V(x_(k+i)) for i <= {system.nx + 1}"
        )
        raise RelativeDegreeError(
            f"CLF {self.name!r}: V(x_(k+1)) does not depend on u_k for {system.name} at x = "
            f"{np.asarray(x).tolist()} ({seen}), so the CLF's row holds by its slack alone and "
            "the filter would do nothing for it. Fix: make V depend on the states u_k moves in "
            "one step, e.g. add the velocity error to V (V = |p - p_goal|^2 + |v - v_ref|^2), or "
            "build a filter without this CLF (check_relative_degree=False skips this check)",
            declared=1, detected=d, barrier=self.name,
        )  # fmt: skip

    def report(self, xs: np.ndarray, aux: Any, k: int = 0) -> dict[str, float]:
        return {self.name: float(self._of_error(xs[0, :1], np.array([k]))[0])}

    def __repr__(self) -> str:
        return f"CLF({self.name!r}, c3={self.c3}, weight={self.weight}, rate={self.rate!r})"


class LyapunovValue:
    """``(x, k) -> V(x - x_ref(k), k)`` of ``clf``, evaluated through its checks: ``-V`` with
    ``negate`` (the barrier of a :class:`HighOrderCLF`), ``||x - x_ref(k)||^2`` with ``norm``
    (the rate ``rho`` of eq. (3)). Picklable; the compiled engine compiles it from ``clf``,
    ``negate`` and ``norm``."""

    def __init__(self, clf: CLF, *, negate: bool = False, norm: bool = False) -> None:
        self.clf, self.negate, self.norm = clf, negate, norm

    @property
    def timed(self) -> bool:
        """Whether the value reads the time step (a time-varying ``V`` or a reference)."""
        return (self.clf.time_varying and not self.norm) or self.clf.reference is not None

    def __call__(self, x: np.ndarray, k: int = 0) -> float:
        return float(self.batch(np.asarray(x, dtype=float)[None, :], np.array([k]))[0])

    @property
    def name(self) -> str:
        return self.clf.name

    @property
    def label(self) -> str:
        """How messages name it."""
        return f"CLF {self.clf.name!r}"

    @property
    def has_gradient(self) -> bool:
        """``||e||^2`` always; ``V`` with the CLF's ``gradient``."""
        return self.norm or self.clf.gradient is not None

    def gradient(self, x: np.ndarray, k: int = 0) -> np.ndarray:
        """The value's gradient in ``x`` (the error's Jacobian is the identity)."""
        e = self.clf.error(np.asarray(x, dtype=float)[None, :], np.array([k]))[0]
        if self.norm:
            return 2.0 * e
        clf, grad = self.clf, self.clf.gradient
        if grad is None:
            raise ValidationError(f"CLF {clf.name!r} has no gradient; give CLF(..., gradient=)")
        args = (e, int(k)) if clf.time_varying else (e,)
        raw = call_user(grad, args, clf.call_failed, e, "gradient")
        g = np.asarray(raw, dtype=float).reshape(-1)
        if g.shape != e.shape:
            raise ValidationError(
                f"CLF {clf.name!r}: gradient returned shape {np.shape(raw)}, expected "
                f"{e.shape}: dV/dx, one entry per state"
            )
        return -g if self.negate else g

    def batch(self, X: np.ndarray, K: Any = None) -> np.ndarray:
        """The values on the rows of ``X (N, nx)`` at the times ``K`` (``(N,)``, one time for
        every row, or ``None``: 0)."""
        k = np.zeros(1, dtype=np.int64) if K is None else np.asarray(K).reshape(-1)
        e = self.clf.error(X, k)  # one time: x_ref(k) read once
        if self.norm:  # summed entry by entry, in order, as the compiled engine does (a
            acc = np.zeros(e.shape[0])  # BLAS dot sums in another order: other last bits)
            for q in range(e.shape[1]):
                acc = acc + e[:, q] * e[:, q]
            return acc
        v = self.clf.values(e, np.full(X.shape[0], k[0]) if k.size == 1 else k)
        return -v if self.negate else v


class HighOrderCLF(HighOrderCBF):
    """A high-order DT-CLF: the ψ construction (16) applied to ``h = -V``.

    With ``psi_0 = -V(x_k - x_ref(k))`` and ``psi_i`` as in (16) (linear gains ``gamma_i``),
    the row is ``psi_m(x_k) + delta >= 0`` with a slack ``delta >= 0`` of cost
    ``weight (delta + 1/2)^2`` (an exact l1 penalty, as for a soft CBF). For ``m = 1`` it is
    the DT-CLF condition ``V(x_{k+1}) <= (1 - gamma_1) V(x_k)``; for ``m = 2``,
    ``psi_1 = (1 - gamma_1) V_k - V_{k+1}`` is kept from falling below
    ``(1 - gamma_2)^k psi_1(x_0)``, so that ``V_{k+1} <= (1 - gamma_1) V_k - (1 - gamma_2)^k
    psi_1(x_0)`` and ``V`` decays geometrically whenever the slack is 0. This is what a ``V``
    of the positions of a second-order system needs: its one-step CLF (:class:`CLF`) is
    refused, because ``V(x_{k+1})`` does not depend on ``u_k``.

    Args:
        V: ``x -> float`` (or ``(x, k) -> float``), as for :class:`CLF`.
        gammas: ``(gamma_1, ..., gamma_m)`` in ``(0, 1]``; ``m`` is ``V``'s relative degree
            (checked at the first solve).
        weight: the slack's l1 price ``> 0`` (per unit of ``psi``, of ``V``'s units).
        goal: a state ``(nx,)`` or a reference ``k -> x_ref(k)``, as for :class:`CLF`.
        time_varying, V_batch, gradient, name: as for :class:`CLF` (with ``gradient``, the
            host engine's tangents of the row are exact).

    The slack is the extra ``delta[<name>]`` (``result.delta``); the row ``clf<m>[<name>]``
    stays hard under the least-violation policy (its slack satisfies it), and
    ``result.report[name]`` is ``V``.
    """

    @known_kwargs
    def __init__(
        self,
        V: Callable[..., Any],
        gammas: Any,
        *,
        weight: float = 1e3,
        goal: Any = None,
        time_varying: bool | None = None,
        V_batch: Callable[..., Any] | None = None,
        gradient: Callable[..., Any] | None = None,
        name: str = "V",
    ) -> None:
        from .barriers import Barrier

        items = as_items(gammas)
        if not items:
            raise ValidationError(
                f"gammas = {short_repr(gammas)}; give one gain in (0, 1] per order of V's relative "
                "degree, e.g. HighOrderCLF(V, gammas=(0.2, 0.3)) for a V of positions of a "
                "second-order system"
            )
        self.clf = CLF(
            V, c3=1.0, goal=goal, time_varying=time_varying, V_batch=V_batch, gradient=gradient,
            name=name,
        )  # fmt: skip
        neg = LyapunovValue(self.clf, negate=True)
        barrier = Barrier(
            neg, fn_batch=neg.batch, name=self.clf.name, time_varying=neg.timed,
            gradient=neg.gradient if gradient is not None else None,
        )  # fmt: skip
        super().__init__(barrier, gammas, soft=_positive(weight, "weight"), name=self.clf.name)
        self.weight = self.soft

    @property
    def row_names(self) -> list[str]:
        return [f"clf{self.relative_degree}[{self.name}]"]

    @property
    def extra_names(self) -> list[str]:
        return [f"delta[{self.name}]"]

    def check_system(self, system: Any) -> None:
        self.clf.check_system(system)

    def report(self, xs: np.ndarray, aux: Any, k: int = 0) -> dict[str, float]:
        out = super().report(xs, aux, k)
        out[self.name] = -out[self.name]  # V, not the barrier -V
        return out

    def __repr__(self) -> str:
        gammas = [a.linear_gain for a in self.alphas]
        return f"HighOrderCLF({self.name!r}, m={self.relative_degree}, gammas={gammas})"
