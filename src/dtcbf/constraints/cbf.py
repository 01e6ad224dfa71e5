"""High-order discrete-time CBFs (paper Section III, eq. (16)-(18), Definitions 6-7).

For a barrier ``h`` of relative degree ``m`` the ψ chain is

    psi_0(x_k) = h(x_k)
    psi_i(x_k) = psi_{i-1}(x_{k+1}) - psi_{i-1}(x_k) + alpha_i(psi_{i-1}(x_k)),  i = 1..m

and the constraint enforced on ``u_k`` is ``psi_m(x_k) >= 0`` (eq. (18)). Evaluating
``psi_m(x_k)`` needs ``h(x_k), ..., h(x_{k+m})``, obtained by rolling the system forward
``m`` steps with the candidate input held (Definition 6 makes ``h(x_{k+i})``, ``i <= m``,
independent of later inputs). ``psi_m = h(x_{k+m}) + c(x_k)`` with ``c`` independent of
``u_k`` for every choice of the alphas, so the row is affine in ``u_k`` whenever
``h(x_{k+m})`` is.

``m = 1`` is the plain DT-CBF of Definition 5, eq. (10).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from contextvars import ContextVar
from typing import Any

import numpy as np

from ..errors import (
    RelativeDegreeError,
    ValidationError,
    as_items,
    as_name,
    as_priority,
    as_real,
    as_vector,
    known_kwargs,
    short_repr,
)
from ..systems.discrete import DiscreteSystem
from .barrier_vector import BarrierVector
from .barriers import Barrier
from .blocks import ConstraintBlock, RowEmitter, psi_table
from .classk import ClassK, as_class_k

__all__ = [
    "HighOrderCBF",
    "psi_table",
    "detect_relative_degree",
    "require_relative_degree",
    "shared_rollouts",
]

#: The rollouts made inside :func:`shared_rollouts`, by their arguments (``None`` outside).
_ROLLOUTS: ContextVar[dict[Any, tuple[DiscreteSystem, np.ndarray]] | None] = ContextVar(
    "dtcbf_rollouts", default=None
)


@contextlib.contextmanager
def shared_rollouts() -> Iterator[None]:
    """Within the block, :func:`detect_relative_degree` rolls a system forward once per
    state, time, input set and horizon, whichever barrier asks (a filter's blocks probed at
    one state share the system's rollout: the same inputs give the same states)."""
    token = _ROLLOUTS.set({})
    try:
        yield
    finally:
        _ROLLOUTS.reset(token)


def _rollout(system: DiscreteSystem, x: np.ndarray, U: np.ndarray, k: int, n: int) -> np.ndarray:
    """``system.rollout(x, U, k, n)``, shared within :func:`shared_rollouts` (read only)."""
    memo = _ROLLOUTS.get()
    if memo is None:
        return system.rollout(x, U, k, n)
    key = (id(system), x.tobytes(), U.tobytes(), int(k), n)
    if key not in memo:  # the system is kept with its states: its id is not reused meanwhile
        xs = system.rollout(x, U, k, n)
        xs.flags.writeable = False
        memo[key] = (system, xs)
    return memo[key][1]


def _times(k: int, m: int) -> np.ndarray:
    """The time steps ``k + i`` of a rollout's rows ``i = 0..m``, shape ``(m + 1, 1)``."""
    return (int(k) + np.arange(m + 1))[:, None]


def detect_relative_degree(
    system: DiscreteSystem,
    barrier: Barrier,
    x: Any,
    k: int = 0,
    *,
    max_degree: int | None = None,
    input_scale: Any = 1.0,
    seed: int = 0,
    tol: float = 1e-9,
) -> int | None:
    """The relative degree of ``barrier`` for ``system`` at state ``x`` (Definition 6).

    Rolls the system forward from ``x`` under a few inputs (zero and random ones of size
    ``input_scale``) and returns the first ``i >= 1`` at which ``h(x_{k+i})`` depends on
    ``u_k``, or ``None`` if it does not within ``max_degree`` steps (default ``nx + 1``).
    """
    if not isinstance(system, DiscreteSystem):
        raise ValidationError(
            f"system must be a DiscreteSystem (or LinearSystem), got {type(system).__name__}"
        )
    if not isinstance(barrier, Barrier):
        raise ValidationError(f"barrier must be a dtcbf.Barrier, got {short_repr(barrier)}")
    nu = system.nu
    if max_degree is None:
        horizon = system.nx + 1
    elif (
        not isinstance(max_degree, (int, np.integer))
        or isinstance(max_degree, bool)
        or max_degree < 1
    ):
        raise ValidationError(f"max_degree = {max_degree!r}; it must be an integer >= 1 or None")
    else:
        horizon = int(max_degree)
    x = as_vector(x, "x", system.nx)
    scale = as_vector(input_scale, "input_scale", nu)
    barrier.check_state_size(system.nx, f"probing its relative degree for {system.name!r}")
    rng = np.random.default_rng(seed)
    U = np.vstack([np.zeros(nu), np.eye(nu) * scale, rng.standard_normal((3, nu)) * scale])
    xs = _rollout(system, x, U, k, horizon)
    with np.errstate(invalid="ignore"):
        hs = barrier.batch(xs, k=_times(k, horizon))  # (horizon + 1, B)
    for i in range(1, horizon + 1):
        row = hs[i]
        if not np.isfinite(row).all():
            b = int(np.flatnonzero(~np.isfinite(row))[0])
            raise ValidationError(
                f"barrier {barrier.name!r}: h(x_(k+{i})) is not finite when the relative degree "
                f"is probed from x = {np.asarray(x)} with the input u = {U[b]} held; the barrier "
                "or the system is undefined there. Probe from another state "
                "(SafetyFilter.check_relative_degree(x)), pass a smaller input_scale, or build "
                "the filter with check_relative_degree=False"
            )
    # Scale-free decision: a step depends on u_k when its spread over the probes is above the
    # rounding level of h there and not negligible (``tol``) next to the largest spread seen.
    spread = hs.max(axis=1) - hs.min(axis=1)
    noise = 1e3 * np.finfo(float).eps * np.abs(hs).max(axis=1)
    top = spread[1:].max(initial=0.0)
    for i in range(1, horizon + 1):
        if spread[i] > noise[i] and spread[i] > tol * top:
            return i
    return None


def require_relative_degree(
    system: DiscreteSystem,
    barrier: Barrier,
    m: int,
    x: Any,
    k: int,
    *,
    input_scale: Any,
    fix: Any,
    built: str,
) -> None:
    """Raise :class:`RelativeDegreeError` unless ``barrier`` has relative degree ``m`` at ``x``.

    ``fix(detected)`` phrases the remedy; ``built`` says how the declared degree was set.
    """
    horizon = max(m, system.nx) + 1
    detected = detect_relative_degree(
        system, barrier, x, k, max_degree=horizon, input_scale=input_scale
    )
    if detected == m:
        return
    if detected is None:
        msg = (
            f"barrier {barrier.name!r}: {built}, but u_k does not appear in h(x_(k+i)) for any "
            f"i <= {horizon} at x = {np.asarray(x)}: this input cannot influence the barrier"
        )
    else:
        msg = (
            f"barrier {barrier.name!r} has relative degree {detected} for {system.name}, but "
            f"{built}; u_k first appears in h(x_(k+{detected})). Fix: {fix(detected)}"
        )
    raise RelativeDegreeError(msg, declared=m, detected=detected, barrier=barrier.name)


class HighOrderCBF(ConstraintBlock):
    """A high-order DT-CBF of relative degree ``m`` (Definition 7).

    Args:
        barrier: the barrier ``h`` (a :class:`Barrier` or a callable ``x -> float``), or a
            sequence of barriers of the same relative degree (e.g. ``joint_limits(...)``): one
            block with one row per barrier, named and valued as one block per barrier would
            be, evaluated in one call per rollout (:mod:`dtcbf.constraints.barrier_vector`;
            hard only: ``soft`` needs one barrier).
        gammas: linear class-K gains ``(gamma_1, ..., gamma_m)``, each in ``(0, 1]``; the
            relative degree is ``m = len(gammas)``.
        alphas: general class-K functions instead of ``gammas`` (each a :class:`ClassK`, a
            callable checked for ``alpha(r) < r``, or a number).
        soft: ``None`` (the default: a hard constraint) or a penalty ``rho > 0``: the row
            becomes ``psi_m(x_k) + s >= 0`` with a slack ``s >= 0`` of cost
            ``rho (s + 1/2)^2 = rho s^2 + rho s + rho / 4`` -- an exact l1 penalty (slope
            ``rho`` at ``s = 0``), so the CBF holds whenever it can at a multiplier below
            ``rho`` and gives way, by the least it must, when it cannot. The slack is recorded
            as the extra ``slack[<name>]`` (``result.extras``, ``Trajectory.extras``). ``rho``
            is per unit of ``psi`` (of ``h``'s units).
        priority: an integer (default 0) for a hard CBF: when the hard rows cannot all hold,
            the least-violation policy keeps the higher priorities first and lets the lower
            ones give way (lexicographically: the largest violation of the highest priority
            is minimised, then the next with that one held, ...); ``result.gave_way`` names
            the rows violated at the returned input. A soft CBF has no priority (its slack
            always satisfies its row: its ``rho`` says how readily it gives way).
        name: label (default: the barrier's name).

    The constraint is ``psi_m(x_k) >= 0``; see the module docstring.
    """

    @known_kwargs
    def __init__(
        self,
        barrier: Barrier | Any,
        gammas: Sequence[float] | None = None,
        *,
        alphas: Sequence[Any] | None = None,
        soft: float | None = None,
        priority: int = 0,
        name: str | None = None,
    ) -> None:
        if name is not None:
            name = as_name(name)
        priority = as_priority(priority)
        if soft is not None:
            rho = as_real(soft, "soft")
            if not (np.isfinite(rho) and rho > 0):
                raise ValidationError(
                    f"soft = {soft!r}; give a penalty > 0 (e.g. soft=1e3) for a soft CBF, or "
                    "None for a hard one"
                )
            soft = rho
            if priority != 0:
                raise ValidationError(
                    f"soft = {soft!r} with priority = {priority}: a soft CBF's slack always "
                    "satisfies its row, so it never gives way by priority; give soft=rho (a "
                    "larger rho gives way less readily) or priority=p for a hard CBF, not both"
                )
        if isinstance(barrier, (list, tuple)):
            vector = BarrierVector(barrier)
            if soft is not None:
                raise ValidationError(
                    f"soft = {soft!r} with {vector.m} barriers: a soft CBF has one slack, so it "
                    "takes one barrier; build one soft HighOrderCBF per barrier"
                )
            barrier = vector if vector.m > 1 else vector.components[0]
        elif not isinstance(barrier, Barrier):
            if not callable(barrier):
                raise ValidationError(f"barrier must be a Barrier or a callable, got {barrier!r}")
            barrier = Barrier(barrier, name=name or "h")
        if (gammas is None) == (alphas is None):
            raise ValidationError(
                "give exactly one of gammas=(gamma_1, ..., gamma_m) or alphas=(alpha_1, ..., alpha_m)"
            )
        given = gammas if gammas is not None else alphas
        label = "gammas" if gammas is not None else "alphas"
        spec = as_items(given)
        if spec is None:
            raise ValidationError(
                f"{label} = {short_repr(given)}; give one class-K gain per order, e.g. "
                f"{label}=(0.5,) for relative degree 1 or {label}=(0.5, 0.5) for relative degree 2"
            )
        if len(spec) < 1:
            raise ValidationError(
                "gammas/alphas is empty; the relative degree m = len(gammas) must be >= 1"
            )
        self.barrier = barrier
        self.soft = soft
        self.priority = priority
        self.name = name or barrier.name
        self.alphas: tuple[ClassK, ...] = tuple(
            as_class_k(a, f"{'gamma' if gammas is not None else 'alpha'}_{i + 1} of {self.name}")
            for i, a in enumerate(spec)
        )

    @property
    def relative_degree(self) -> int:
        return len(self.alphas)

    @property
    def horizon(self) -> int:
        """How many steps ahead the constraint looks."""
        return self.relative_degree

    @property
    def horizon_reads(self) -> tuple[int, ...] | None:
        """The barrier's ``reads``: the row reads ``x_{k+m}`` only through ``h``."""
        return self.barrier.reads

    @property
    def is_linear(self) -> bool:
        """Whether every class-K function is linear (then the row is affine in h values)."""
        return all(a.is_linear for a in self.alphas)

    @property
    def components(self) -> tuple[Barrier, ...]:
        """The barriers of the block's rows, one per row."""
        b = self.barrier
        return b.components if isinstance(b, BarrierVector) else (b,)

    @property
    def row_names(self) -> list[str]:
        m = self.relative_degree
        if isinstance(self.barrier, BarrierVector):
            return [f"psi{m}[{n}]" for n in self.barrier.names]
        return [f"psi{m}[{self.name}]"]

    # -- evaluation -------------------------------------------------------------------------
    def chain(self, xs: np.ndarray, k: int = 0) -> list[np.ndarray]:
        """The ψ table (see :func:`psi_table`) from a rollout ``xs`` of shape ``(>= m+1, B, nx)``
        starting at time step ``k`` (a time-varying barrier is read at ``(x_{k+i}, k + i)``)."""
        m = self.relative_degree
        hs = self.barrier.batch(xs[: m + 1], k=_times(k, m))  # a BarrierVector's (n, B, m)
        return psi_table(hs, self.alphas)

    def emit_rows(self, em: RowEmitter) -> None:
        """``psi_m(x_k) >= 0`` (plus the slack of a soft CBF): the chain (16) of ``h`` along
        the rollout."""
        psi = em.chain(em.barrier(self.barrier, self.relative_degree + 1), self.alphas)[0]
        em.row(psi + em.extra(0) if self.soft is not None else psi)

    # -- the slack of a soft CBF ------------------------------------------------------------
    @property
    def n_extra(self) -> int:
        return 0 if self.soft is None else 1

    @property
    def extra_names(self) -> list[str]:
        return [] if self.soft is None else [f"slack[{self.name}]"]

    def extra_spec(self) -> dict[str, np.ndarray]:
        if self.soft is None:
            return super().extra_spec()
        return {
            "lower": np.zeros(1), "upper": np.full(1, np.inf), "weight": np.full(1, self.soft),
            "target": np.full(1, -0.5), "scale": np.ones(1),
        }  # fmt: skip

    @property
    def soft_rows(self) -> list[bool]:
        return [self.soft is None] * len(self.components)  # a soft CBF's slack satisfies it

    @property
    def slack_rows(self) -> list[tuple[int, int]]:
        return [] if self.soft is None else [(0, 0)]

    def report(self, xs: np.ndarray, aux: Any, k: int = 0) -> dict[str, float]:
        """Barrier and ψ values at ``x_k`` (``xs`` is a rollout under the applied input)."""
        table = self.chain(xs, k)
        if isinstance(self.barrier, BarrierVector):  # (n, B, m): each as its own block's
            out: dict[str, float] = {}
            for c, name in enumerate(self.barrier.names):
                out[name] = float(table[0][0, 0, c])
                for j in range(1, self.relative_degree + 1):
                    out[f"psi{j}[{name}]"] = float(table[j][0, 0, c])
            return out
        out = {self.name: float(table[0][0, 0])}
        for j in range(1, self.relative_degree + 1):
            out[f"psi{j}[{self.name}]"] = float(table[j][0, 0])
        return out

    def check_system(self, system: DiscreteSystem) -> None:
        """Raise :class:`ValidationError` if the barrier reads more states than ``system`` has
        (a helper barrier built on an index beyond ``nx``, a half-space of the wrong size)."""
        self.barrier.check_state_size(
            system.nx, f"HighOrderCBF {self.name!r} on {getattr(system, 'name', 'the system')}"
        )

    def check_relative_degree(
        self, system: DiscreteSystem, x: Any, k: int = 0, *, input_scale: Any = 1.0
    ) -> None:
        """Raise :class:`RelativeDegreeError` unless ``h`` has relative degree ``m`` at ``x``."""
        m = self.relative_degree
        for barrier in self.components:
            require_relative_degree(
                system, barrier, m, x, k, input_scale=input_scale,
                fix=lambda d: f"use {d} class-K gains, e.g. HighOrderCBF(barrier, gammas={tuple([0.5] * d)})",
                built=f"the CBF was built with relative degree {m} (len(gammas) = {m})",
            )  # fmt: skip

    def __repr__(self) -> str:
        return f"HighOrderCBF({self.name!r}, m={self.relative_degree}, alphas={list(self.alphas)})"
