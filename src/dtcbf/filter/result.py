"""What a filter step returns: its :class:`Status`, the :class:`FilterResult`, and the one
builder of results (:func:`build_result`) that every path of a step ends in."""

from __future__ import annotations

import dataclasses
import enum
import time
from collections.abc import Callable, Sequence
from dataclasses import MISSING, dataclass, field
from typing import Any

import numpy as np

from .infeasibility import describe
from .verify import Verdict

__all__ = [
    "Status",
    "FilterResult",
    "Outcome",
    "SearchLog",
    "ResultBuilder",
    "counted",
    "raised_message",
]


class Status(enum.Enum):
    """Outcome of one filter step; ``.message`` reads as a sentence."""

    SOLVED = "solved"
    INFEASIBLE = "infeasible"
    NO_FEASIBLE_FOUND = "no-feasible-found"
    SOLVER_FAILURE = "solver-failure"

    @property
    def message(self) -> str:
        return {
            Status.SOLVED: "solved; every hard constraint holds at u",
            Status.INFEASIBLE: "infeasible: proven that no input satisfies every hard constraint",
            Status.NO_FEASIBLE_FOUND: (
                "no feasible input found: the search over the nonlinear rows found no input "
                "satisfying every hard constraint (infeasibility not proven)"
            ),
            Status.SOLVER_FAILURE: "the solver failed for a reason other than infeasibility",
        }[self]


@dataclass(frozen=True)
class FilterResult:
    """The outcome of :meth:`SafetyFilter.solve` for one step.

    Attributes:
        u: the input to apply ``(nu,)`` [input units].
        feasible: ``True`` only if every hard constraint and every bound holds at ``u`` within
            ``tol`` (checked by evaluating the constraints, not read off a solver).
        status: a :class:`Status`.
        policy: what produced ``u``: ``"optimal"``, ``"least-violation"``,
            ``"nominal-clipped"``, ``"solver-output-clipped"`` after a solver failure, or
            ``"slack-restored"``: a feasible input whose slacks (soft CBFs, relaxed CLFs) were
            raised to satisfy their rows after the search found no feasible point (feasible,
            verified, but not shown optimal).
        z: the full decision vector (``u`` then the extras).
        extras: the extra decision variables by name (CLF slacks ``delta[...]``, adaptive
            ``v``, ``gamma``...).
        delta: the CLF slacks, in order (empty without a CLF).
        constraints: value of every row ``g_j`` at ``z`` by name (``>= 0`` means satisfied).
        violation: ``max_j max(0, -g_j)`` over the rows, in each row's own units.
        input_violation: largest violation of an input bound at ``u``.
        tol: the per-row tolerance the feasibility check used.
        solve_time: wall time of the whole step (prediction, constraints, solve, check) [s];
            the engine's one-time compilation (first solve) is not part of it.
        iterations: QP solves used.
        diagnosis: readable account of an infeasible or failed step (``None`` when solved).
        aux: each block's auxiliary state at ``k`` (``None`` for stateless blocks).
        aux_next: the auxiliary states at ``k + 1`` under this solution.
        report: named barrier / ψ / V / gain values at ``x_k`` under ``u`` (a property,
            computed when first read).
        starts: SQP starts the search for nonlinear rows ran (0: decided by the exact QP).
        search_budget_hit: the search stopped with starts left, at its QP budget
            (``FilterOptions.search_qps``) or at the wall-clock safety net (``search_time``).
        gave_way: the rows violated at ``u`` (empty for a feasible step); with priorities
            (``HighOrderCBF(priority=...)``) the least-violation policy lets the lowest give
            way first.
    """

    u: np.ndarray
    feasible: bool
    status: Status
    policy: str
    z: np.ndarray
    extras: dict[str, float]
    delta: np.ndarray
    constraints: dict[str, float]
    violation: float
    input_violation: float
    tol: np.ndarray
    solve_time: float
    iterations: int
    diagnosis: str | None
    aux: tuple[Any, ...] = field(default=())
    aux_next: tuple[Any, ...] = field(default=())
    _report: Any = field(default=None, repr=False, compare=False)
    starts: int = 0
    search_budget_hit: bool = False
    gave_way: tuple[str, ...] = ()

    @classmethod
    def from_fields(cls, **fields: Any) -> FilterResult:
        """A result from the filter's own fields, without the frozen dataclass's per-field
        ``__init__`` (2 us of a step's 20); unnamed fields take their defaults."""
        r = object.__new__(cls)
        r.__dict__.update(_RESULT_DEFAULTS, **fields)
        return r

    @property
    def report(self) -> dict[str, float]:
        """Named barrier / ψ / V / gain values at ``x_k`` under ``u`` (computed when first
        read: a control loop that does not read them does not pay for them)."""
        value = self._report
        if callable(value):
            value = value()
            object.__setattr__(self, "_report", value)
        return value if value is not None else {}

    @property
    def message(self) -> str:
        text = self.status.message + f" (u from policy {self.policy!r})"
        return _with_diagnosis(text, self.diagnosis)


def counted(tried: list[str]) -> list[str]:
    """The search's account with repeats folded: ``SQP from a sampled point: restoration
    stalled`` nine times is ``SQP from 9 sampled points: restoration stalled``."""
    counts: dict[str, int] = {}
    for t in tried:
        counts[t] = counts.get(t, 0) + 1
    out = []
    for t, n in counts.items():
        if n > 1 and t.startswith("SQP from a "):
            head, _, why = t.partition(": ")
            what = head[len("SQP from a ") :]
            t = f"SQP from {n} {what.replace('point', 'points').replace('corner', 'corners')}: {why}"
        elif n > 1:
            t = f"{t} ({n} times)"
        out.append(t)
    return out


def _with_diagnosis(text: str, diagnosis: str | None) -> str:
    """``text`` and the diagnosis after it, the diagnosis as written (a row name such as
    ``psi2[obstacle]`` keeps its case)."""
    return f"{text}: {diagnosis}" if diagnosis else text


def raised_message(result: FilterResult) -> str:
    """The message of a step raised under ``infeasible="raise"``: no input is applied; the
    result's ``u`` (the policy's, for inspection) is named as such."""
    text = (
        result.status.message
        + f" (raised under infeasible='raise'; result.u is the {result.policy!r} input, "
        "for inspection, not applied)"
    )
    return _with_diagnosis(text, result.diagnosis)


_RESULT_DEFAULTS = {
    f.name: f.default for f in dataclasses.fields(FilterResult) if f.default is not MISSING
}


@dataclass(frozen=True)
class Outcome:
    """What the solve decided: the verdict of the returned point and how it was reached."""

    verdict: Verdict
    status: Status
    policy: str
    iterations: int
    diagnosis: str | None
    starts: int = 0
    budget_hit: bool = False


@dataclass
class SearchLog:
    """What the search for nonlinear rows used in one step (reported on the result)."""

    starts: int = 0
    budget_hit: bool = False


class ResultBuilder:
    """Builds every :class:`FilterResult` of one filter: from a step's :class:`Outcome`
    (:meth:`from_outcome`) or from the compiled first pass's buffer (:meth:`from_buffer`, a
    step it decided: no :class:`Verdict` is assembled, 2 us of a 15 us step), both through
    :meth:`_make`.

    Args:
        blocks: the filter's blocks (their ``report`` gives :attr:`FilterResult.report`).
        nu, nx, horizon: input and state sizes, and the prediction's length.
        var_names, row_names: the names of ``z``'s entries and of the rows.
        delta_idx: the entries of ``z`` that are CLF slacks.
        lower, upper: the bounds on ``z``.
    """

    def __init__(
        self, blocks: Sequence[Any], nu: int, nx: int, horizon: int, var_names: Sequence[str],
        row_names: Sequence[str], delta_idx: np.ndarray, lower: np.ndarray, upper: np.ndarray,
    ) -> None:  # fmt: skip
        self.lower, self.upper = lower, upper
        self.blocks = list(blocks)
        self.nu, self.nx, self.horizon = nu, nx, horizon
        self.var_names, self.row_names = list(var_names), list(row_names)
        self.extra_names = self.var_names[nu:]
        self.xs_shape = (horizon + 1, 1, nx)
        self.delta_idx = delta_idx

    def _report(
        self, xs: np.ndarray, aux: tuple[Any, ...], k: int
    ) -> Callable[[], dict[str, float]]:
        """The result's report, computed when first read (``xs`` ``(horizon + 1, 1, nx)``)."""
        blocks = self.blocks

        def report() -> dict[str, float]:
            out: dict[str, float] = {}
            for b, a in zip(blocks, aux):
                out.update(b.report(xs, a, k))
            return out

        return report

    def _make(self, z: np.ndarray, g: list[float], xs: np.ndarray, aux: tuple[Any, ...], k: int,
              t0: float, **fields: Any) -> FilterResult:  # fmt: skip
        zl = z.tolist()
        return FilterResult.from_fields(
            u=z[: self.nu].copy(), z=z,
            extras=dict(zip(self.extra_names, zl[self.nu :])) if self.extra_names else {},
            delta=z[self.delta_idx], constraints=dict(zip(self.row_names, g)), aux=aux,
            _report=self._report(xs, aux, k), solve_time=time.perf_counter() - t0, **fields,
        )  # fmt: skip

    def from_buffer(
        self, out: np.ndarray, L: Any, aux: tuple[Any, ...], t0: float, k: int
    ) -> FilterResult:
        """A step the compiled first pass decided (stateless blocks), read from its buffer
        ``out`` laid out by ``L`` (:class:`~dtcbf.engines.compiled.first_pass.Layout`). The
        hot path of a step (the fields set in one call: 2 us of a 15 us step otherwise)."""
        z = out[L.zc]  # a view of this step's own buffer
        nu, names = self.nu, self.extra_names
        violation, input_violation, qps, starts = out[L.summary].tolist()
        return FilterResult.from_fields(
            u=z[:nu].copy(), feasible=True, status=Status.SOLVED, policy="optimal", z=z,
            extras=dict(zip(names, z.tolist()[nu:])) if names else {}, delta=z[self.delta_idx],
            constraints=dict(zip(self.row_names, out[L.g].tolist())), violation=violation,
            input_violation=input_violation, tol=out[L.tols], iterations=int(qps),
            diagnosis=None, aux=aux, aux_next=aux, starts=int(starts),
            _report=self._report(out[L.xs].reshape(self.xs_shape), aux, k),
            solve_time=time.perf_counter() - t0,
        )  # fmt: skip

    def from_outcome(
        self, out: Outcome, aux: tuple[Any, ...], aux_next: tuple[Any, ...], note: str | None,
        t0: float, k: int,
    ) -> FilterResult:  # fmt: skip
        """The result of a step's :class:`Outcome`; ``note``: the blocks' account of their next
        auxiliary states (a projected gain), appended to the diagnosis."""
        v, nu = out.verdict, self.nu
        status, diagnosis = out.status, out.diagnosis
        if v.feasible:
            # one verdict: whatever path produced it, an input that passes the check is feasible
            status, diagnosis = Status.SOLVED, None
        elif status is Status.SOLVED:  # cannot happen: a SOLVED outcome carries a feasible verdict
            status = Status.SOLVER_FAILURE
            diagnosis = "the returned input failed the final check: " + describe(
                v, self.row_names, self.var_names, self.lower, self.upper
            )
        if note:
            diagnosis = (diagnosis + ". " + note) if diagnosis else note
        gl = v.g.tolist()
        if v.feasible:  # every row and bound finite and held: the largest shortfalls in Python
            violation = max(0.0, -min(gl)) if gl else 0.0
            input_violation = max(v.bound_excess.tolist()[:nu], default=0.0)
        else:
            violation = v.violation()
            input_violation = float(np.max(v.bound_excess[:nu], initial=0.0))
        gave_way = (
            () if v.feasible else tuple(self.row_names[j] for j in np.flatnonzero(~v.rows_ok))
        )
        return self._make(
            v.z.copy(), gl, v.xs[:, :1], aux, k, t0, feasible=bool(v.feasible), status=status,
            policy=out.policy, violation=violation, input_violation=input_violation, tol=v.tol,
            iterations=out.iterations, diagnosis=diagnosis, aux_next=aux_next,
            starts=out.starts, search_budget_hit=out.budget_hit, gave_way=gave_way,
        )  # fmt: skip
