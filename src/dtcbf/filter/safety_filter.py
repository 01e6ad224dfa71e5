"""The per-step safety filter: problem (19) of the paper, and (31) with adaptive CBFs.

At step ``k`` the filter solves

    min_z   w_u ||u - u_nom||^2 + sum_e w_e (z_e - t_e)^2
    s.t.    g_j(z) >= 0          for every row of every block (ψ_m >= 0, CLF with delta, ...)
            u_min <= u <= u_max, and the extra variables' bounds

over ``z = (u, extras)``. The rows are evaluated *exactly* by predicting with the system.

How it is solved:

1. The decision variables are scaled (``z = D zeta``, ``D`` from the input bounds) and every
   row is linearised by a central-difference stencil of width one scaled unit around the
   nominal point; each row is then normalised by its gradient norm (SPEC.md §3: unscaled rows
   of size 1e-6 against inputs of size 1e3 mislead active-set solvers).
2. The QP is solved exactly by DAQP.
3. The true rows are evaluated at the QP solution. A row whose second differences vanish and
   whose prediction matches the true value is affine, and if every row is, the QP solution is
   the exact optimum: one QP per step.
4. Otherwise the filter runs SQP (re-linearising with a narrow stencil and the Hessian of the
   Lagrangian, DAQP for each subproblem), falling back to SciPy's SLSQP if SQP does not
   converge.
5. Whatever path produced ``u``, ``feasible`` is decided by evaluating every hard constraint
   at the returned point: never by trusting a solver's status.

When no ``u`` satisfies every constraint the infeasibility policy decides what is returned,
and the result is flagged infeasible.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import time
from collections.abc import Iterator, Sequence
from dataclasses import MISSING, dataclass, field, replace
from typing import Any

import numpy as np

from .._interrupts import interrupts, reraise_interrupt, saving
from ..constraints.blocks import ConstraintBlock
from ..engines.compiled.first_pass import REDO, SOLVED, Layout, first_pass
from ..engines.host import HostEvaluator, affinity, box_vertices, probe_points, probe_uniforms
from ..engines.select import check_engine, default_engine, make_evaluator
from ..errors import (
    InfeasibleError,
    SolverError,
    ValidationError,
    as_flag,
    as_vector,
    known_kwargs,
)
from ..numerics import probe_design, row_scale, stencil_jacobian, warm_up
from ..options import FilterOptions
from ..solvers.daqp_native import native
from ..solvers.qp import solve_qp
from ..solvers.sqp import min_max_violation, normalised_rows, sqp
from ..systems.discrete import DiscreteSystem
from .infeasibility import best_over_box, describe, diagnose, least_violation
from .problem import StepContext, StepProblem, scaled_cost
from .verify import Verdict, verify

__all__ = ["SafetyFilter", "FilterResult", "Status", "StepProblem", "POLICIES"]

POLICIES = ("least-violation", "raise", "nominal-clipped")
_RELINEARISE = 8  # re-linearisations of the least violation while rows are nonlinear
#: Python-path time [s] after which a filter compiles the paths its steps want (about the cost
#: of compiling them): short-lived filters never do, long runs gain at once.
_PAYBACK_S = 0.5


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
        search_budget_hit: the search stopped at ``FilterOptions.search_time`` with starts
            left (the step's time bound was used).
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
    def _of(cls, **fields: Any) -> FilterResult:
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


def _counted(tried: list[str]) -> list[str]:
    """The search's account with repeats folded: ``SQP from a random point: restoration
    stalled`` nine times is ``SQP from 9 random points: restoration stalled``."""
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


def _raised(result: FilterResult) -> str:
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
class _Outcome:
    """What the solve decided: the verdict of the returned point and how it was reached."""

    verdict: Verdict
    status: Status
    policy: str
    iterations: int
    diagnosis: str | None
    starts: int = 0
    budget_hit: bool = False


@dataclass
class _SearchLog:
    """What the search for nonlinear rows used in one step (reported on the result)."""

    starts: int = 0
    budget_hit: bool = False


def _plain(a: Any, n: int) -> bool:
    """``a`` is a contiguous float64 vector of ``n`` entries (finiteness not checked)."""
    return type(a) is np.ndarray and a.dtype == _F64 and a.shape == (n,) and a.flags.c_contiguous


_F64 = np.dtype(np.float64)


def _step_index(k: Any) -> int:
    """``k`` as an int: an integer (or an integral float), finite."""
    if isinstance(k, (bool, np.bool_)):
        raise ValidationError(f"k = {k!r}; the time step must be an integer, e.g. k=0")
    if isinstance(k, (int, np.integer)):
        return int(k)
    try:
        kf = float(k)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"k = {k!r}; the time step must be an integer, e.g. k=0") from exc
    if not np.isfinite(kf) or kf != int(kf):
        raise ValidationError(f"k = {k!r}; the time step must be an integer, e.g. k=0")
    return int(kf)


def _number(value: Any, name: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be a number, got {value!r}") from exc


def _as_list(value: Any) -> list[Any]:
    """One block or an iterable of blocks as a list (anything else as a one-item list, so that
    :func:`_check_blocks` names it instead of ``list()`` raising a bare ``TypeError``)."""
    if isinstance(value, ConstraintBlock):
        return [value]
    try:
        return list(value)
    except TypeError:
        return [value]


def _check_blocks(blocks: Sequence[Any], label: str) -> list[ConstraintBlock]:
    out = []
    for i, b in enumerate(blocks):
        if not isinstance(b, ConstraintBlock):
            raise ValidationError(
                f"{label}[{i}] is {b!r}; expected a HighOrderCBF, AdaptiveCBF or CLF "
                "(wrap a barrier h as HighOrderCBF(Barrier(h), gammas=(...)))"
            )
        out.append(b)
    return out


class SafetyFilter:
    """A minimally invasive safety filter for a :class:`DiscreteSystem` (problem (19)).

    Args:
        system: the plant.
        cbfs: the barrier constraints (:class:`HighOrderCBF` or :class:`AdaptiveCBF`).
        clf: optional DT-CLF (or a list of them), relaxed by a slack unless built otherwise.
        u_min, u_max: input bounds ``(nu,)`` (``-inf`` / ``inf`` entries allowed).
        input_weight: ``w_u`` in the cost ``w_u ||u - u_nom||^2`` (the paper's ``1/2`` in (19),
            ``P1`` in (31)).
        infeasible: policy when no input satisfies every hard constraint:
            ``"least-violation"`` (default; minimise the violation of the barrier rows with the
            input bounds kept hard, then the cost; flagged infeasible), ``"raise"``
            (:class:`InfeasibleError`) or ``"nominal-clipped"`` (``u_nom`` clipped to the bounds).
        tol: feasibility tolerance, a fraction of the scaled input: row ``g_j`` counts as
            satisfied at ``z`` when ``g_j(z) >= -(tol * ||grad g_j(z)|| + r_j)``, with the local
            gradient (a tangent at ``z``) in scaled variables and ``r_j`` the rounding level of
            ``g_j``; a row that does not depend on the decision variables must be ``>= -r_j``.
            No threshold is absolute: scaling a barrier, a state or an input by a positive
            constant changes neither ``u`` nor the verdict.
        input_scale: scaling ``D`` of the inputs; default half the bound range where both
            bounds are finite, else 1. Pass it for unbounded inputs far from unit size.
        max_iter: SQP iterations from each starting point for nonlinear rows (0: only the
            starting points themselves are checked).
        check_relative_degree: verify each CBF's relative degree on the first solve.
        options: further numbers of the solve (:class:`FilterOptions`: stencils, the affinity
            test, the search's starts and time budget); ``tol`` and ``max_iter`` override it.
        engine: how the rows are evaluated (:mod:`dtcbf.engines`): ``"auto"`` (the compiled
            engine when every part compiles with Numba, else the host engine with one
            :class:`EngineWarning` naming the part), ``"compiled"`` (an error if a part does
            not compile) or ``"host"``. Default: ``DTCBF_ENGINE``, else ``"auto"``. The kernel
            compiles on the first solve (once per structure: filters differing only in
            numbers share it); :attr:`engine` says which engine is in use.
    """

    @known_kwargs
    def __init__(
        self,
        system: DiscreteSystem,
        cbfs: Sequence[ConstraintBlock] = (),
        *,
        clf: ConstraintBlock | Sequence[ConstraintBlock] | None = None,
        u_min: Any = None,
        u_max: Any = None,
        input_weight: float = 0.5,
        infeasible: str = "least-violation",
        tol: float = 1e-9,
        input_scale: Any = None,
        max_iter: int = 50,
        check_relative_degree: bool = True,
        options: FilterOptions | None = None,
        engine: str | None = None,
    ) -> None:
        if not isinstance(system, DiscreteSystem):
            raise ValidationError(
                f"system must be a DiscreteSystem (or LinearSystem), got {type(system).__name__}"
            )
        self.system = system
        nu = system.nu
        self.blocks = _check_blocks(_as_list(cbfs), "cbfs") + _check_blocks(
            [] if clf is None else _as_list(clf), "clf"
        )
        for b in self.blocks:
            b.check_system(system)
        if not self.blocks and u_min is None and u_max is None:
            raise ValidationError(
                "the filter has no constraint: pass cbfs=[...], clf=..., or input bounds"
            )
        self.u_min = as_vector(-np.inf if u_min is None else u_min, "u_min", nu, allow_inf=True)
        self.u_max = as_vector(np.inf if u_max is None else u_max, "u_max", nu, allow_inf=True)
        for label, arr, inf in (("u_min", self.u_min, np.inf), ("u_max", self.u_max, -np.inf)):
            if np.any(arr == inf):
                i = int(np.flatnonzero(arr == inf)[0])
                raise ValidationError(
                    f"{label}[{i}] = {arr[i]}; no input satisfies that bound. Use "
                    f"{'-inf' if label == 'u_min' else 'inf'} (or omit {label}) for no bound"
                )
        bad = self.u_min > self.u_max
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValidationError(
                f"u_min[{i}] = {self.u_min[i]} exceeds u_max[{i}] = {self.u_max[i]}; "
                "each lower input bound must be <= the upper one"
            )
        w = _number(input_weight, "input_weight")
        if not np.isfinite(w) or w <= 0:
            raise ValidationError(
                f"input_weight = {input_weight!r}; it must be a finite number > 0"
            )
        self.input_weight = w
        if not isinstance(infeasible, str) or infeasible not in POLICIES:
            raise ValidationError(
                f"infeasible = {infeasible!r}; choose one of {', '.join(POLICIES)}"
            )
        self.policy = infeasible
        t = _number(tol, "tol")
        if not np.isfinite(t) or t <= 0:
            raise ValidationError(f"tol = {tol!r}; it must be a finite number > 0")
        self.tol = t
        if (
            not isinstance(max_iter, (int, np.integer))
            or isinstance(max_iter, bool)
            or max_iter < 0
        ):
            raise ValidationError(
                f"max_iter = {max_iter!r}; it must be an integer >= 0 (0 goes straight to SLSQP)"
            )
        self.max_iter = int(max_iter)
        if input_scale is not None:
            s = as_vector(input_scale, "input_scale", nu)
            if (s <= 0).any():
                raise ValidationError(f"input_scale = {s}; every entry must be > 0")
            self._input_scale: np.ndarray | None = s
        else:
            self._input_scale = None
        self._check_rd = as_flag(check_relative_degree, "check_relative_degree")
        self._rd_checked = False

        # Layout of z = (u, extras of block 0, extras of block 1, ...).
        specs = [b.extra_spec() for b in self.blocks]
        self._slices: list[slice] = []
        off = nu
        for b in self.blocks:
            self._slices.append(slice(off, off + b.n_extra))
            off += b.n_extra
        self.nz = off
        cat = lambda key: np.concatenate([s[key] for s in specs]) if specs else np.zeros(0)  # noqa: E731
        self._x_lower = cat("lower")
        self._x_upper = cat("upper")
        self._x_weight = cat("weight")
        self._x_target = cat("target")
        self._x_scale = cat("scale")
        self.var_names = [f"u{i + 1}" for i in range(nu)] + [
            n for b in self.blocks for n in b.extra_names
        ]
        self.row_names = [n for b in self.blocks for n in b.row_names]
        self._extra_names = self.var_names[nu:]
        self._row_slices: list[slice] = []
        r = 0
        for b in self.blocks:
            self._row_slices.append(slice(r, r + len(b.row_names)))
            r += len(b.row_names)
        self.n_rows = r
        self._soft = np.array([f for b in self.blocks for f in b.soft_rows], dtype=bool)
        pairs, r, e = [], 0, nu
        for b in self.blocks:
            pairs += [(r + j, e + i) for j, i in b.slack_rows]
            r, e = r + len(b.row_names), e + b.n_extra
        self._slack_pairs = np.array(pairs, dtype=np.intp).reshape(-1, 2)
        prio = [p for b in self.blocks for p in b.row_priorities]
        self._priority = np.array(prio, dtype=np.int64).reshape(-1)
        # the priorities of the rows that may give way, highest first (one level: no order)
        self._levels = sorted({int(p) for p in self._priority[self._soft]}, reverse=True)
        self.horizon = max([b.horizon for b in self.blocks], default=0)
        self._delta_idx = np.array(
            [i for i, n in enumerate(self.var_names) if n.startswith("delta")], dtype=np.intp
        )
        self._stateful = [
            i for i, b in enumerate(self.blocks)
            if type(b).next_aux is not ConstraintBlock.next_aux or hasattr(b, "project_aux")
        ]  # fmt: skip
        if options is not None and not isinstance(options, FilterOptions):
            raise ValidationError(
                f"options must be a dtcbf.FilterOptions, got {type(options).__name__}"
            )
        base = options if options is not None else FilterOptions()
        self.options = replace(base, tol=self.tol, max_iter=self.max_iter)
        # what every step's context shares: bounds, weights, scaling, the scaled cost's
        # curvature, the random probes' uniforms (seeded), the box widened by 1e6 units
        self._lower = np.concatenate([self.u_min, self._x_lower])
        self._upper = np.concatenate([self.u_max, self._x_upper])
        self._weight = np.concatenate([np.full(nu, self.input_weight), self._x_weight])
        self._D = self._scales()
        self._Hs, self._cost_r = scaled_cost(self._weight, self._D)
        self._H = np.diag(self._Hs)
        with np.errstate(invalid="ignore", over="ignore"):
            self._far_lower = self._lower - 1e6 * self._D
            self._far_upper = self._upper + 1e6 * self._D
        self._probe_R = probe_uniforms(self.options.probes, self.nz, self.options.seed)
        self._engine = default_engine() if engine is None else check_engine(engine)
        self._ev: HostEvaluator | None = None
        self._fp: Any = (
            None  # the compiled first pass (dtcbf.engines.compiled.first_pass), once it is wanted
        )
        self._fp_wanted = False  # a step the first pass decides was seen on the compiled engine
        self._fp_off = False  # never use it (the tests compare both paths)
        self._fp_data: tuple[Any, ...] = (None, ())
        self._wanting_s = 0.0  # time of Python-path steps a compiled path would have taken
        self._nx, self._nu = system.nx, nu
        self.reset()

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without its engine (compiled code is not data): a filter sent to another
        process (a process pool, a Dask worker) compiles or loads its kernels there."""
        state = self.__dict__.copy()
        state.update(_ev=None, _fp=None, _fp_data=(None, ()))
        state.pop("_layout", None)
        return state

    @property
    def engine(self) -> str:
        """The engine evaluating the rows, ``"compiled"`` or ``"host"`` (compiles the kernel
        if the filter has not solved yet)."""
        return self._evaluator.engine

    @property
    def _evaluator(self) -> HostEvaluator:
        if self._ev is None:
            warm_up()  # the shared decision kernels, loaded once per process
            self._ev = make_evaluator(self.system, self.blocks, self._engine)
        return self._ev

    def _one_time(self, now: bool = False) -> None:
        """The one-time work a step must not count: the engine; and the compiled paths (the
        first pass, the compiled SQP: the kernel's C entry, about 0.5 s) once steps wanting
        them have taken :data:`_PAYBACK_S` on the Python path — a filter used for a few steps
        never pays for them — or at once (``now``: :meth:`prepare`)."""
        self._evaluator  # noqa: B018 - compiles the rows kernel
        fp = self._fp_wanted and self._fp is None and not self._fp_off
        entry = getattr(self._ev, "entry_wanted", False)
        if not (fp or entry) or not (now or self._wanting_s >= _PAYBACK_S):
            return
        if fp:
            self._compile_first_pass()
        if entry:
            with saving():
                self._ev.make_entry()  # type: ignore[union-attr]
            self._ev.entry_wanted = False  # type: ignore[union-attr]

    def _compile_first_pass(self) -> None:
        """Use the compiled first pass (:mod:`dtcbf.engines.compiled.first_pass`) once a step was decided by the
        exact QP or by the search's first start, on the compiled engine with the native QP on
        (the kernel's C entry compiles now, about 0.5 s per structure)."""
        ev = self._ev
        if ev is not None and ev.kernel_ready and native() is not None:
            with saving():  # a Ctrl-C during Numba's compilation waits for its end
                ev.make_entry()  # type: ignore[attr-defined]
            self._fp_data = self._first_pass_data()
            self._fp = first_pass
            self._layout = Layout(self.nz, self.n_rows, self.horizon, self._nx, self._nu)
        else:
            self._fp_wanted = False

    def _first_pass(self, x: np.ndarray, k: int, aux: tuple[Any, ...], u_nom: np.ndarray):
        """The compiled engine's first pass of the step (:mod:`dtcbf.engines.compiled.first_pass`): ``None`` where
        it does not apply (host engine, rows not yet checked against the host's, the native
        QP off) or when the rows kernel raised (the Python path raises the library's error)."""
        fp, ev = self._fp, self._ev
        if fp is None or self._fp_off or ev is None or not ev.kernel_ready:
            return None
        if self._fp_data[0] is not self.options:
            self._fp_data = self._first_pass_data()
        cev: Any = ev  # a CompiledEvaluator (kernel_ready)
        before = interrupts()
        try:
            return fp(
                cev.entry.address, x if x.flags.c_contiguous else np.ascontiguousarray(x), k,
                cev._flat(aux), cev.kernel.P,
                u_nom if u_nom.flags.c_contiguous else np.ascontiguousarray(u_nom),
                *self._fp_data[1],
            )  # fmt: skip
        except Exception as exc:  # noqa: BLE001 - decided again on the Python path, which
            reraise_interrupt(exc, before)  # reports it; an interrupt is not such a failure
            return None

    def _first_pass_data(self) -> tuple[FilterOptions, tuple[Any, ...]]:
        """The first pass's arguments that do not change from step to step (for the options
        they were read from)."""
        opts, nat, ev = self.options, native(), self._ev
        offsets, pairs = ev.hessian_stencil_arrays(opts.hess_step)  # type: ignore[union-attr]
        return opts, (
            self._x_target, self._lower, self._upper, self._far_lower, self._far_upper, self._D,
            self._cost_r, self._H, self._probe_R, opts.margin * opts.tol, opts.tol,
            opts.affine_tol, self.n_rows, self.horizon, nat.address, nat.settings,  # type: ignore[union-attr]
            self._Hs, opts.grad_step, opts.hess_step, offsets, pairs, opts.max_iter, opts.margin,
        )  # fmt: skip

    def _batch_spec(self) -> tuple[tuple[Any, ...], dict[str, Any]] | str:
        """What :mod:`dtcbf.sim.batch` needs to advance this filter with others in one compiled
        call: ``(key, data)`` -- scenarios with equal ``key`` share a rows kernel, its C entry
        and every number but the stacked ``data`` -- or why it cannot be batched. Call after
        :meth:`prepare`."""
        ev = self._ev
        if ev is None or not getattr(ev, "kernel_ready", False):
            return f"its engine is {self.engine!r}, not the compiled engine"
        if self._stateful:
            return "its blocks have auxiliary states that move (adaptive gains)"
        if native() is None:
            return "DAQP's C entry is not available to compiled code"
        if self._fp is None and not self._fp_off:
            self._compile_first_pass()
        if self._fp is None or self._fp_off:
            return "its compiled first pass is off"
        if self._fp_data[0] is not self.options:
            self._fp_data = self._first_pass_data()
        cev: Any = ev
        d = self._fp_data[1]
        shared = d[9:12] + d[12:16] + d[17:23]  # the options' numbers, sizes, the QP, stencils
        key = (
            cev.entry.address, cev.kernel.fn, self._nx, self._nu, self.nz, cev.kernel.P.shape,
            self._probe_R.shape, self._x_target.shape,
            tuple(a.tobytes() if isinstance(a, np.ndarray) else a for a in shared),
        )  # fmt: skip
        data = dict(
            rows=cev.entry.address, AUX=cev._flat(self.aux), P=cev.kernel.P, XT=d[0], LO=d[1],
            UP=d[2], FLO=d[3], FUP=d[4], D=d[5], CR=d[6], H=d[7], R=d[8], Hs=d[16],
            shared=shared,
        )  # fmt: skip
        return key, data

    # -- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Restore every block's auxiliary state (adaptive gains) to its initial value."""
        self.aux: tuple[Any, ...] = tuple(b.initial_aux() for b in self.blocks)

    # -- validation -------------------------------------------------------------------------
    def _inputs(self, x: Any, u_nom: Any) -> tuple[np.ndarray, np.ndarray]:
        x = as_vector(x, "x", self.system.nx)
        u_nom = as_vector(u_nom, "u_nom", self.system.nu)
        return x, u_nom

    def _aux(self, aux: Any) -> tuple[Any, ...]:
        """The blocks' auxiliary states: the filter's own, or a user's, checked per block."""
        if aux is None:
            return self.aux
        if not isinstance(aux, (tuple, list)):
            raise ValidationError(
                f"aux = {aux!r}; give a tuple with one entry per block, in the order "
                f"{[b.name for b in self.blocks]} (use filter.aux as a template)"
            )
        if len(aux) != len(self.blocks):
            raise ValidationError(
                f"aux has {len(aux)} entries, expected {len(self.blocks)} (one per block, "
                f"in the order {[b.name for b in self.blocks]}; use filter.aux as a template)"
            )
        return tuple(
            b.check_aux(a, label=f"aux[{j}]") for j, (b, a) in enumerate(zip(self.blocks, aux))
        )

    def check_relative_degree(self, x: Any, k: int = 0) -> None:
        """Check every CBF's declared relative degree against the system at ``x``."""
        x = as_vector(x, "x", self.system.nx)
        scale = self._D[: self.system.nu]
        for b in self.blocks:
            b.check_relative_degree(self.system, x, k, input_scale=scale)
        self._rd_checked = True

    # -- evaluation -------------------------------------------------------------------------
    def _scales(self) -> np.ndarray:
        if self._input_scale is not None:
            su = self._input_scale
        else:
            half = 0.5 * (self.u_max - self.u_min)
            # Unbounded inputs are scaled by 1 (pass input_scale for inputs far from unit size):
            # a scale taken from u_nom would make the tolerance grow with the nominal input.
            su = np.where(np.isfinite(half) & (half > 0), half, 1.0)
        return np.concatenate([su, self._x_scale])

    def _context(
        self, x: np.ndarray, k: int, aux: tuple[Any, ...], u_nom: np.ndarray
    ) -> StepContext:
        lower, upper, D = self._lower, self._upper, self._D
        target = np.concatenate([u_nom, self._x_target])
        z0 = np.minimum(np.maximum(target, lower), upper)
        # a target beyond 1e6 scaled units of the box is moved there (the minimiser over the
        # box is the same to ~1e-6 relative, and the scaled cost stays finite for u_nom = 1e308)
        target = np.minimum(np.maximum(target, self._far_lower), self._far_upper)
        return StepContext(
            x=x, k=k, aux=aux, lower=lower, upper=upper, weight=self._weight, target=target,
            D=D, z0=z0, Hs=self._Hs, fs=-self._cost_r * (target / D),
        )  # fmt: skip

    def _probe(self, ctx: StepContext):
        """Rows at ``z0``, the wide stencil (one scaled unit) and random probes: the linear
        model, which rows are affine, and each row's scale for comparing violations."""
        ev, opts = self._evaluator, self.options
        D, z0, nz = ctx.D, ctx.z0, self.nz
        Z = np.empty((1 + 2 * nz + 2 * self._probe_R.shape[0], nz))
        probe_design(z0, D, ctx.lower, ctx.upper, self._probe_R, Z)
        G = ev.rows(ctx, Z)
        g0 = G[0]
        if not np.isfinite(g0).all():
            bad = [self.row_names[i] for i in np.flatnonzero(~np.isfinite(g0))]
            raise ValidationError(
                f"constraint rows {bad} are not finite at x = {ctx.x}, u = {z0[: self.system.nu]} "
                f"(k = {ctx.k}); check the barrier / Lyapunov functions and the system step"
            )
        J = np.empty((self.n_rows, nz))
        finite = stencil_jacobian(G, D, J)
        affine, curvature = affinity(g0, J, z0, D, Z[1:], G[1:], opts.affine_tol)
        if not finite:
            _, Jt = ev.tangent(ctx, z0, opts.grad_step)  # the wide stencil left the domain
            J = np.where(np.isfinite(J), J, np.where(np.isfinite(Jt), Jt, 0.0))
        scales = np.empty(self.n_rows)
        row_scale(G, np.ascontiguousarray(J), D, scales)
        return g0, J, affine, curvature, scales

    def build(
        self, x: Any, u_nom: Any, k: int = 0, *, aux: tuple[Any, ...] | None = None
    ) -> StepProblem:
        """The linearised per-step problem at ``(x, u_nom)``, for inspection (see :class:`StepProblem`)."""
        x, u_nom = self._inputs(x, u_nom)
        k = _step_index(k)
        ctx = self._context(x, k, self._aux(aux), u_nom)
        g0, J, affine, curvature, _ = self._probe(ctx)
        return StepProblem(
            z0=ctx.z0, J=J, c=g0 - J @ ctx.z0, g0=g0, curvature=curvature, affine=affine,
            lower=ctx.lower, upper=ctx.upper, weight=ctx.weight, target=ctx.target,
            scale=ctx.D, row_names=list(self.row_names), var_names=list(self.var_names),
        )  # fmt: skip

    def rows_at(
        self, x: Any, z: Any, k: int = 0, *, aux: tuple[Any, ...] | None = None
    ) -> np.ndarray:
        """The true rows ``g(z)`` at state ``x`` for the decision vector ``z = (u, extras)``
        ``(nz,)``, predicted with the system's ``step`` (the values the check reads)."""
        x = as_vector(x, "x", self.system.nx)
        z = as_vector(z, "z", self.nz)
        k = _step_index(k)
        ctx = self._context(x, k, self._aux(aux), z[: self.system.nu])
        return self._evaluator.rows_exact(ctx, z)[0]

    def jacobian_at(
        self, x: Any, z: Any, k: int = 0, *, aux: tuple[Any, ...] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The rows ``g(z)`` and their Jacobian ``dg/dz`` ``(n_rows, nz)`` at ``z``, by the
        tangent stencil the solver uses (central differences, ``grad_step`` scaled units)."""
        x = as_vector(x, "x", self.system.nx)
        z = as_vector(z, "z", self.nz)
        k = _step_index(k)
        ctx = self._context(x, k, self._aux(aux), z[: self.system.nu])
        return self._evaluator.tangent(ctx, z, self.options.grad_step)

    def prepare(self, x: Any, k: int = 0, *, compiled_paths: bool = True) -> None:
        """Do now what the first solve would do once: compile the engine's kernel, check the
        relative degrees at ``x`` (when enabled), and solve one step at ``x`` without
        committing it (which checks the compiled rows against the host's and loads every
        kernel). A control loop that calls this first has no slow first step.

        ``compiled_paths``: also compile the compiled paths the dry step wants (the first pass,
        the compiled SQP: about 0.5 s per structure). ``False`` leaves them to be compiled once
        the filter's steps have spent as long on the Python path (what :func:`~dtcbf.simulate`
        does: a short run never pays for them)."""
        x = as_vector(x, "x", self.system.nx)
        u0 = np.clip(np.zeros(self.system.nu), self.u_min, self.u_max)
        for _ in range(2):  # again once the dry step made the compiled paths it wants, so that
            # their first call (Numba's dispatch) is made here too
            with contextlib.suppress(InfeasibleError, SolverError):  # the dry step's outcome
                self.solve(x, u0, k, commit=False)  # is not used (policy "raise" raises it)
            before = (self._fp, getattr(self._ev, "entry", None))
            self._one_time(now=compiled_paths)  # the compiled paths the dry step wants
            if (self._fp, getattr(self._ev, "entry", None)) == before:
                break

    # -- the step ---------------------------------------------------------------------------
    @known_kwargs
    def solve(
        self,
        x: Any,
        u_nom: Any,
        k: int = 0,
        *,
        aux: tuple[Any, ...] | None = None,
        commit: bool = True,
    ) -> FilterResult:
        """Solve the step's problem at state ``x`` for the nominal input ``u_nom``.

        Args:
            x: the state ``x_k`` ``(nx,)``.
            u_nom: the nominal input ``(nu,)``.
            k: the time step (an integer, passed to a time-varying system).
            aux: the blocks' auxiliary states (default: the filter's current ones).
            commit: advance the filter's auxiliary states to ``aux_next`` (default ``True``;
                never when the step raises).

        Returns:
            A :class:`FilterResult`. Under the ``"raise"`` policy a step without a feasible
            input raises :class:`InfeasibleError` carrying that result instead, and a solver
            failure raises :class:`SolverError`.
        """
        self._one_time()  # the one-time compilation is not the step's time
        t0 = time.perf_counter()
        # a float64 vector of the right size is checked for finiteness by the compiled first
        # pass (it returns REDO for a non-finite entry, and the Python path raises)
        plain = (
            self._fp is not None and not self._fp_off
            and _plain(x, self._nx) and _plain(u_nom, self._nu)
        )  # fmt: skip
        if not plain:
            x, u_nom = self._inputs(x, u_nom)
        k = _step_index(k)
        commit = as_flag(commit, "commit")
        if self._check_rd and not self._rd_checked:
            x, u_nom = self._inputs(x, u_nom)
            self.check_relative_degree(x, k)
        aux = self._aux(aux)
        first = self._first_pass(x, k, aux, u_nom)
        if first is None or first[0] == REDO:
            if plain:
                x, u_nom = self._inputs(x, u_nom)
            result = self._finish(self._solve(self._context(x, k, aux, u_nom), t0), aux, t0, k)
        elif first[0] == SOLVED and not self._stateful:
            result = self._solved_first(first[1], aux, t0, k)
        else:
            out, L = first[1], self._layout
            ctx = StepContext(
                x=x, k=k, aux=aux, lower=self._lower, upper=self._upper, weight=self._weight,
                target=out[L.target], D=self._D, z0=out[L.z0], Hs=self._Hs, fs=out[L.fs],
            )  # fmt: skip
            if first[0] == SOLVED:
                v = Verdict(
                    z=out[L.zc], feasible=True, g=out[L.g], tol=out[L.tols],
                    grad_norm=out[L.norms], bound_excess=out[L.excess],
                    xs=out[L.xs].reshape(self.horizon + 1, 1, self._nx),
                    rows_ok=out[L.rows_ok] > 0.5,
                )  # fmt: skip
                _, _, qps, starts = out[L.summary].tolist()
                outcome = _Outcome(v, Status.SOLVED, "optimal", int(qps), None, starts=int(starts))
            else:
                outcome = self._solve(ctx, t0, L.probe(out))
            result = self._finish(outcome, aux, t0, k)
        if not result.feasible and self.policy == "raise":
            text = _raised(result)
            if result.status is Status.SOLVER_FAILURE:
                raise SolverError(text)
            raise InfeasibleError(text, result)
        if commit:
            self.aux = result.aux_next
        if (self._fp_wanted and self._fp is None) or getattr(self._ev, "entry_wanted", False):
            self._wanting_s += result.solve_time
        return result

    def _solve(self, ctx: StepContext, t0: float, probe: tuple | None = None) -> _Outcome:
        """Search for a verified feasible input; decide the status; apply the policy
        (``probe``: the step's probe when already evaluated, as :meth:`_probe` returns it)."""
        log = _SearchLog()
        out = self._solve_inner(ctx, t0, log, self._probe(ctx) if probe is None else probe)
        return replace(out, starts=log.starts, budget_hit=log.budget_hit)

    def _solve_inner(self, ctx: StepContext, t0: float, log: _SearchLog, probe) -> _Outcome:
        ev, opts = self._evaluator, self.options
        g0, J, affine, _, row_scale = probe
        D, lbs, ubs = ctx.D, ctx.lbs, ctx.ubs
        norms, live, A, b = normalised_rows(g0, J, ctx.z0, D)
        margin, tol = opts.margin * opts.tol, opts.tol
        iterations = 0
        evaluated: list[Verdict] = []
        tried: list[str] = []
        proven = False
        failure: str | None = None
        # a row proven constant (affine with no gradient) and negative: nothing can fix it
        constant_bad = affine & ~live & (g0 < 0)
        if constant_bad.any() and self._certified(ctx, g0, J, constant_bad):
            proven = True
        elif affine.all() and not constant_bad.any():
            # every row affine: the QP is the exact problem, one solve decides it
            for shift in (margin, -tol):
                sol = solve_qp(self._H, ctx.fs, A, b + shift, lbs, ubs)
                iterations += 1
                if sol.status == "optimal":
                    v = verify(ctx, ev, sol.z * D, opts, affine_grad=J, grad_norms=norms)
                    evaluated.append(v)
                    rhs = b + shift
                    for _ in range(3):
                        # far from z0 (an unbounded input moved by 1e3 scaled units) a row
                        # affine to the probes' resolution can differ from its model by more
                        # than the margin: move each such row inwards by twice the difference
                        # seen at the solution, and solve the same model again
                        if v.feasible:
                            break
                        pred = g0 + J @ (v.z - ctx.z0)
                        with np.errstate(invalid="ignore", over="ignore"):
                            seen = (pred - v.g)[live] / norms[live]
                        seen = np.where(np.isfinite(seen), np.maximum(seen, 0.0), 0.0)
                        if not np.any(seen > 0):
                            break
                        rhs = rhs + 2.0 * seen
                        sol1 = solve_qp(self._H, ctx.fs, A, rhs, lbs, ubs)
                        iterations += 1
                        if sol1.status != "optimal":
                            break
                        v = verify(ctx, ev, sol1.z * D, opts, affine_grad=J, grad_norms=norms)
                        evaluated.append(v)
                    if v.feasible:
                        self._fp_wanted |= ev.kernel_ready  # the first pass decides it
                        return _Outcome(v, Status.SOLVED, "optimal", iterations, None)
                elif sol.status == "infeasible":
                    if shift < 0:  # even the rows relaxed by tol admit no point: proven
                        proven = self._qp_proof_holds(ctx, g0, J, b) and self._certified(
                            ctx, g0, J, np.ones(self.n_rows, dtype=bool)
                        )
                else:
                    failure = f"{sol.message} while solving the step's QP"
                    break
            if not proven:
                tried.append("the exact QP's solution failed the final check")
        if not proven and not affine.all():
            # the affine rows alone are exact: if they (relaxed by tol) admit no point, proven
            flat = affine[live]
            if flat.any() and not flat.all():
                sol = solve_qp(self._H, ctx.fs, A[flat], b[flat] - tol, lbs, ubs)
                iterations += 1
                proven = (
                    sol.status == "infeasible"
                    and self._qp_proof_holds(ctx, g0, J, b[flat])
                    and self._certified(ctx, g0, J, affine & live)
                )
        if not proven and failure is None:
            found, its = self._search(
                ctx, g0, J, A, b, live, affine, row_scale, t0, evaluated, tried, log
            )
            iterations += its
            if found is not None:
                return _Outcome(found, Status.SOLVED, "optimal", iterations, None)
            found, its = self._restored(ctx, evaluated, row_scale)
            iterations += its
            if found is not None:
                return _Outcome(found, Status.SOLVED, "slack-restored", iterations, None)
        status = (
            Status.INFEASIBLE if proven
            else Status.SOLVER_FAILURE if failure is not None
            else Status.NO_FEASIBLE_FOUND
        )  # fmt: skip
        return self._infeasible(ctx, status, failure, iterations, g0, J, A, b, live, affine,
                                row_scale, evaluated, tried)  # fmt: skip

    def _certified(self, ctx: StepContext, g0, J, rows) -> bool:
        """Before a claim of infeasibility: the ``rows`` equal their linear model at further
        points — the vertices of the box (all of them up to 10 bounded variables, else 256
        drawn at random), 16 more random points, and along every unbounded variable
        ``z0 +- 10^j D`` for ``j = 1..300`` — so that a kink or a curve the first probes
        missed (near an edge of the box, far along an unbounded input) voids the proof."""
        D, z0, lower, upper = ctx.D, ctx.z0, ctx.lower, ctx.upper
        finite = np.isfinite(lower) & np.isfinite(upper)
        pts = [
            probe_points(ctx, 16, self.options.seed + 3),
            box_vertices(ctx, 10, 256, self.options.seed + 4),
        ]
        for i in np.flatnonzero(~finite):
            far = []
            for e in range(1, 301):
                for sign in (1.0, -1.0):
                    with np.errstate(over="ignore"):
                        v = z0[i] + sign * 10.0**e * D[i]
                    if np.isfinite(v) and lower[i] <= v <= upper[i]:
                        p = z0.copy()
                        p[i] = v
                        far.append(p)
            if far:
                pts.append(np.array(far))
        Z = np.vstack(pts)
        G = self._evaluator.rows(ctx, Z)
        ok, _ = affinity(g0[rows], J[rows], z0, D, Z, G[:, rows], self.options.affine_tol)
        return bool(ok.all())

    def _qp_proof_holds(self, ctx: StepContext, g0, J, b) -> bool:
        """Whether DAQP's "infeasible" on the (exact) affine rows is a proof.

        It is, while the rows ask for moves DAQP can represent (``|b| <= 1e12`` scaled units;
        beyond, its arithmetic overflows and it reports infeasibility it has not shown), or
        when one affine row is unsatisfiable over the box by interval arithmetic alone.
        """
        if np.max(np.abs(b), initial=0.0) <= 1e12:
            return True
        best = best_over_box(g0, J, ctx.z0, ctx.lower, ctx.upper)
        return bool(np.any(np.isfinite(best) & (best < 0)))

    def _starts(self, ctx: StepContext, A, b, live) -> Iterator[tuple[str, np.ndarray]]:
        """Starting points of the search, the clipped nominal first (see FilterOptions),
        produced lazily: a step whose first start succeeds builds no other."""
        D, z0, lower, upper = ctx.D, ctx.z0, ctx.lower, ctx.upper
        seen: set[bytes] = set()
        count = 0

        def fresh(s: np.ndarray) -> bool:
            nonlocal count
            key = np.ascontiguousarray(s, dtype=float).tobytes()
            if key in seen or count >= self.options.max_starts:
                return False
            seen.add(key)
            count += 1
            return True

        if fresh(z0):
            yield "the clipped nominal", z0
        mm = min_max_violation(A, b, np.ones(A.shape[0], dtype=bool), ctx.lbs, ctx.ubs, z0 / D)
        if mm is not None and fresh(mm[0] * D):
            yield "the least linearised violation", mm[0] * D
        finite = np.isfinite(lower) & np.isfinite(upper)
        with np.errstate(invalid="ignore"):
            centre = np.where(finite, 0.5 * (lower + upper), z0)
        if fresh(centre):
            yield "the box centre", centre
        corners = box_vertices(ctx, 6, 32, self.options.seed + 1)
        if corners.shape[0]:
            order = np.argsort(np.linalg.norm((corners - z0[None, :]) / D[None, :], axis=1))
            for c in corners[order]:
                if fresh(c):
                    yield "a corner of the box", c
        for p in probe_points(ctx, self.options.max_starts, self.options.seed + 2):
            if fresh(p):
                yield "a random point", p

    def _search(self, ctx, g0, J, A, b, live, affine, row_scale, t0, evaluated, tried, log):
        """SQP from several starts; the first verified feasible end point is returned."""
        ev, opts = self._evaluator, self.options
        iterations = 0
        curved = not bool(affine.all())
        for i, (label, start) in enumerate(self._starts(ctx, A, b, live)):
            if i > 0 and time.perf_counter() - t0 > opts.search_time:
                tried.append(f"search time {opts.search_time:g} s used up")
                log.budget_hit = True
                break
            log.starts += 1
            r = sqp(ctx, ev, start, opts, row_scale, curved=curved)
            iterations += r.iterations
            v = verify(ctx, ev, r.z, opts)
            evaluated.append(v)
            for _ in range(2):
                # a feasible end point that is not a KKT point (a restoration step that
                # stalled, a failed line search): SQP again from there, where the
                # linearisation admits a point, towards the optimum; kept if no worse
                if r.converged or not v.feasible:
                    break
                r = sqp(ctx, ev, v.z, opts, row_scale, curved=curved)
                iterations += r.iterations
                w = verify(ctx, ev, r.z, opts)
                if not (w.feasible and ctx.cost(w.z[None, :])[0] <= ctx.cost(v.z[None, :])[0]):
                    break
                v = w
            if v.feasible:
                if i == 0 and r.converged:  # what the compiled first pass decides too
                    self._fp_wanted = self._fp_wanted or ev.kernel_ready
                return v, iterations
            tried.append(f"SQP from {label}: {r.reason}")
        return None, iterations

    def _restored(self, ctx: StepContext, evaluated: list[Verdict], row_scale):  # type: ignore[no-untyped-def]
        """After a search without a feasible input: the inputs it evaluated (and the clipped
        nominal) with each slack row's extra raised by the row's shortfall (a soft CBF's
        slack, a relaxed CLF's delta: the row then holds exactly), the cheapest that passes
        the check, then SQP from it, kept if feasible and cheaper. ``(None, QPs)`` when no
        row has such a slack or none passes (a hard row is violated there)."""
        pairs = self._slack_pairs
        if not pairs.size:
            return None, 0
        ev, opts = self._evaluator, self.options
        best, best_cost = None, np.inf
        for v in [verify(ctx, ev, ctx.z0, opts), *evaluated]:
            z = v.z.copy()
            short = np.maximum(0.0, -v.g[pairs[:, 0]])
            if not (np.isfinite(short).all() and short.any()):
                continue
            z[pairs[:, 1]] = np.minimum(z[pairs[:, 1]] + short, ctx.upper[pairs[:, 1]])
            w = verify(ctx, ev, z, opts)
            cost = ctx.cost(w.z[None, :])[0]
            if w.feasible and cost < best_cost:
                best, best_cost = w, cost
        if best is None:
            return None, 0
        r = sqp(ctx, ev, best.z, opts, row_scale)
        w = verify(ctx, ev, r.z, opts)
        if w.feasible and ctx.cost(w.z[None, :])[0] <= best_cost:
            best = w
        return best, r.iterations

    def _infeasible(self, ctx, status, failure, iterations, g0, J, A, b, live, affine,
                    row_scale, evaluated, tried) -> _Outcome:  # fmt: skip
        """Apply the infeasibility policy to a step without a verified feasible input."""
        ev, opts = self._evaluator, self.options
        nominal = verify(ctx, ev, ctx.z0, opts)
        notes: list[str] = []
        stated: dict[str, float] = {}  # the numbers the diagnosis gives, not to be repeated
        if status is Status.SOLVER_FAILURE:
            text = failure or "the solver failed"
        else:
            text = diagnose(
                g0, J, ctx.z0, affine, ctx.lower, ctx.upper, ctx.D, opts.tol, self.system.nu,
                self.row_names, [nominal, *evaluated], self._soft,
                status is Status.INFEASIBLE, stated,
            )  # fmt: skip
            if status is Status.NO_FEASIBLE_FOUND:
                curved = [n for n, a in zip(self.row_names, affine) if not a]
                why = (
                    "rows " + ", ".join(curved) + " are nonlinear"
                    if curved
                    else "the affine rows' linear model could not be solved to a proof"
                )
                text += f"; no feasible input found (infeasibility not proven: {why}). Tried: "
                text += "; ".join(_counted(tried))
        if self.policy == "nominal-clipped":
            chosen, policy = nominal, "nominal-clipped"
            text += ". At u_nom clipped: " + self._describe(nominal, ctx, stated)
        else:
            soft = self._soft
            candidates = list(evaluated)
            # the least linearised violation, re-linearised at its own point (a tangent) while
            # rows are nonlinear: the QP's answer on the true rows, not on one linear model
            gl, Jl, zl = g0, J, ctx.z0
            conflict = False
            capped = None  # the rows the least-violation point kept no worse than the nominal
            for _ in range(1 if affine.all() else _RELINEARISE):
                norms_l, live_l, A_l, b_l = normalised_rows(gl, Jl, zl, ctx.D)
                v_lv, hard_conflict, its, kept = self._least_violation_point(
                    ctx, nominal, norms_l, live_l, A_l, b_l
                )
                iterations += its
                conflict = conflict or hard_conflict
                capped = kept if kept is not None else capped
                if v_lv is None:
                    break
                candidates.append(v_lv)
                if np.all(v_lv.rows_ok[~soft]) and np.all(np.abs(v_lv.z - zl) <= 1e-10 * ctx.D):
                    break  # a fixed point of the re-linearisation (to the scaled resolution)
                zl = v_lv.z
                gl, Jl = ev.tangent(ctx, zl, opts.grad_step)
                if not (np.isfinite(gl).all() and np.isfinite(Jl).all()):
                    break
            if conflict:
                notes.append(
                    "the rows that must stay hard ("
                    + ", ".join(n for n, s_ in zip(self.row_names, soft) if not s_)
                    + ") conflict with each other here"
                )
            chosen = least_violation(
                candidates, nominal, soft, row_scale, self._priority, self._levels,
                capped=capped, tol=opts.tol,
            )  # fmt: skip
            policy = "least-violation"
            text += ". Least violation achievable: " + self._describe(chosen, ctx, stated)
            if len(self._levels) > 1:
                text += ". " + self._by_priority(chosen)
        if notes:
            text += ". " + "; ".join(notes)
        if status is Status.SOLVER_FAILURE and self.policy != "nominal-clipped":
            policy = "solver-output-clipped" if chosen is not nominal else policy
        return _Outcome(chosen, status, policy, iterations, text)

    def _least_violation_point(self, ctx, nominal, norms, live, A, b):
        """Minimise the largest (normalised, linearised) violation of the soft rows with the
        hard rows and bounds kept and no soft row worse than at the clipped nominal; then the
        cost at that violation. With priorities, lexicographically: the highest priority's
        largest violation first, then the next with that one held at its least, ... (a lower
        priority may get worse than at the nominal for a higher one). Returns its verdict,
        whether the hard rows conflicted, the QPs solved, and the mask of the rows kept no
        worse than at the nominal (``None`` when no point was found)."""
        opts = self.options
        live_soft = self._soft[live]
        prio = self._priority[live]
        nom_norm = (np.maximum(0.0, -nominal.g) / np.where(live, norms, 1.0))[live]
        cap = nom_norm + opts.tol
        lz, lbs, ubs = ctx.z0 / ctx.D, ctx.lbs, ctx.ubs
        allow = np.zeros(b.shape)  # each soft row's violation, fixed once its level is done
        done = np.zeros_like(live_soft)
        kept = np.zeros_like(live_soft)
        conflict, solves, zeta = False, 0, None

        def held(rows: np.ndarray) -> np.ndarray:  # the rows at their least violation
            pad = np.where(allow[rows] > 0, 1e-12 * (1 + np.abs(b[rows])), 0.0)
            return b[rows] - allow[rows] - pad

        for level in self._levels:
            cur = live_soft & (prio == level)
            if not cur.any():
                continue
            first = zeta is None  # the first level with live rows: nothing above it held
            keep = ~live_soft | done | cur  # the lower levels are left out of this one
            rhs = b.copy()
            rhs[done] = held(done)
            capped = True
            for limit in (nom_norm, cap):  # exactly no worse; else within the tolerance
                solves += 1
                mm = min_max_violation(A[keep], rhs[keep], cur[keep], lbs, ubs, lz, cap=limit[keep])
                if mm is not None:
                    break
            if mm is None and not first:  # a higher level held: this one may pass the nominal's
                capped = False
                solves += 1
                mm = min_max_violation(A[keep], rhs[keep], cur[keep], lbs, ubs, lz)
            if mm is None and first:  # the rows that must stay hard conflict: soften all
                conflict = True
                solves += 1
                mm = min_max_violation(A, b, np.ones_like(live_soft), lbs, ubs, lz)
                if mm is None:
                    return None, conflict, solves, None
                zeta, t = mm
                allow[:] = t
                done[:] = True
                kept[:] = False
                break
            if mm is None:  # (numerically) lost: the rest where the last level left them
                rest = live_soft & ~done
                allow[rest] = np.maximum(0.0, b[rest] - A[rest] @ zeta)
                done |= rest
                break
            zeta, t = mm
            # the level's rows at the least largest violation, none past its cap when capped
            # (the cap the min-max problem had: its t may have used the cap's tolerance)
            allow[cur] = np.minimum(t, limit[cur]) if capped else t
            kept |= cur & capped
            done |= cur
        if zeta is None:
            return None, conflict, solves, None
        # the cost at those violations: the rows held (allow 0) and the hard ones strictly
        relaxed = done & (allow > 0)
        rhs = b + opts.margin * opts.tol
        rhs[relaxed] = held(relaxed)
        sol = solve_qp(self._H, ctx.fs, A, rhs, lbs, ubs)
        if sol.status != "optimal":  # the held rows exactly (not strictly)
            exact = done & ~relaxed
            rhs[exact] = b[exact]
            sol = solve_qp(self._H, ctx.fs, A, rhs, lbs, ubs)
            solves += 1
        z = np.clip((sol.z if sol.status == "optimal" else zeta) * ctx.D, ctx.lower, ctx.upper)
        kept_rows = np.zeros(self.n_rows, dtype=bool)
        kept_rows[np.flatnonzero(live)[kept]] = True
        return verify(ctx, self._evaluator, z, opts), conflict, solves + 1, kept_rows

    def _by_priority(self, v: Verdict) -> str:
        """Which rows gave way at ``v`` and which held, by priority (highest first)."""
        names, prio, soft = self.row_names, self._priority, self._soft
        part = []
        for label, keep in (("gave way", ~v.rows_ok), ("held", v.rows_ok)):
            rows = [j for j in np.flatnonzero(soft & keep)]
            rows.sort(key=lambda j: -prio[j])
            if rows:
                part.append(
                    label + ": " + ", ".join(f"{names[j]} (priority {prio[j]})" for j in rows)
                )
        return "By priority, " + "; ".join(part)

    def _describe(self, v: Verdict, ctx: StepContext, stated: dict[str, float]) -> str:
        return describe(v, self.row_names, self.var_names, ctx.lower, ctx.upper, stated)

    # -- result -----------------------------------------------------------------------------
    def _solved_first(
        self, out: np.ndarray, aux: tuple[Any, ...], t0: float, k: int
    ) -> FilterResult:
        """The result of a step the first pass decided (stateless blocks): what
        :meth:`_finish` makes of its verdict, read from the pass's buffer."""
        L, nu, blocks = self._layout, self._nu, self.blocks
        z = out[L.zc]
        zl, gl = z.tolist(), out[L.g].tolist()  # (z: a view of this step's own buffer)
        xs = out[L.xs]
        shape = (self.horizon + 1, 1, self._nx)

        def report() -> dict[str, float]:
            rep: dict[str, float] = {}
            xs_u = xs.reshape(shape)
            for b, a in zip(blocks, aux):
                rep.update(b.report(xs_u, a, k))
            return rep

        violation, input_violation, qps, starts = out[L.summary].tolist()
        return FilterResult._of(
            u=z[:nu].copy(), feasible=True, status=Status.SOLVED, policy="optimal", z=z,
            extras=dict(zip(self._extra_names, zl[nu:])) if self._extra_names else {},
            delta=z[self._delta_idx], constraints=dict(zip(self.row_names, gl)),
            violation=violation, input_violation=input_violation, tol=out[L.tols],
            solve_time=time.perf_counter() - t0, iterations=int(qps), diagnosis=None, aux=aux,
            aux_next=aux, _report=report, starts=int(starts),
        )  # fmt: skip

    def _finish(self, out: _Outcome, aux: tuple[Any, ...], t0: float, k: int) -> FilterResult:
        nu = self.system.nu
        v = out.verdict
        z = v.z
        status, diagnosis = out.status, out.diagnosis
        if v.feasible:
            # one verdict: whatever path produced it, an input that passes the check is feasible
            status, diagnosis = Status.SOLVED, None
        elif status is Status.SOLVED:  # cannot happen: a SOLVED outcome carries a feasible verdict
            status = Status.SOLVER_FAILURE
            diagnosis = "the returned input failed the final check: " + describe(
                v, self.row_names, self.var_names, self._lower, self._upper
            )
        xs_u, blocks = v.xs[:, :1], self.blocks

        def report() -> dict[str, float]:
            out: dict[str, float] = {}
            for b, a in zip(blocks, aux):
                out.update(b.report(xs_u, a, k))
            return out

        aux_next = list(aux)
        projected = []
        for i in self._stateful:  # the blocks whose auxiliary state moves (adaptive gains)
            b = self.blocks[i]
            nxt = b.next_aux(aux[i], z[self._slices[i]])
            project = getattr(b, "project_aux", None)
            if project is not None:
                nxt, note = project(nxt)
                if note:
                    projected.append(note)
            aux_next[i] = nxt
        if projected:
            note = "; ".join(projected)
            diagnosis = (diagnosis + ". " + note) if diagnosis else note
        zl, gl = z.tolist(), v.g.tolist()
        if v.feasible:  # every row and bound finite and held: the largest shortfalls in Python
            violation = max(0.0, -min(gl)) if gl else 0.0
            input_violation = max(v.bound_excess.tolist()[:nu], default=0.0)
        else:
            violation = v.violation()
            input_violation = float(np.max(v.bound_excess[:nu], initial=0.0))
        return FilterResult(
            u=z[:nu].copy(),
            feasible=bool(v.feasible),
            status=status,
            policy=out.policy,
            z=z.copy(),
            extras=dict(zip(self.var_names[nu:], zl[nu:])),
            delta=z[self._delta_idx],
            constraints=dict(zip(self.row_names, gl)),
            violation=violation,
            input_violation=input_violation,
            tol=v.tol,
            solve_time=time.perf_counter() - t0,
            iterations=out.iterations,
            diagnosis=diagnosis,
            aux=aux,
            aux_next=tuple(aux_next),
            _report=report,
            starts=out.starts,
            search_budget_hit=out.budget_hit,
            gave_way=()
            if v.feasible
            else tuple(self.row_names[j] for j in np.flatnonzero(~v.rows_ok)),
        )

    def __repr__(self) -> str:
        return (
            f"SafetyFilter({self.system!r}, blocks={[b.name for b in self.blocks]}, "
            f"policy={self.policy!r})"
        )
