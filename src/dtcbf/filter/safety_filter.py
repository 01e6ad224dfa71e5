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

:class:`SafetyFilter` only orchestrates a step; each part has its own module in
:mod:`dtcbf.filter`: the checked arguments (:mod:`~dtcbf.filter.config`), the layout of ``z``
and the rows (:mod:`~dtcbf.filter.layout`), the step's data (:mod:`~dtcbf.filter.problem`),
its probe (:mod:`~dtcbf.filter.probe`), the search (:mod:`~dtcbf.filter.search`), the verdict
(:mod:`~dtcbf.filter.verify`), the infeasibility policies (:mod:`~dtcbf.filter.policy`), the
compiled fast path (:mod:`~dtcbf.filter.fast_path`) and the results
(:mod:`~dtcbf.filter.result`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..constraints.blocks import ConstraintBlock
from ..constraints.cbf import shared_rollouts
from ..engines.compiled.first_pass import REDO, SOLVED
from ..engines.compiled.notice import compiling
from ..engines.compiled.warmup import start_background
from ..engines.host import probe_uniforms
from ..engines.protocol import Evaluator
from ..engines.select import make_evaluator
from ..errors import InfeasibleError, SolverError, ValidationError, as_flag, as_vector, known_kwargs
from ..numerics import warm_up
from ..options import FilterOptions
from ..systems.discrete import DiscreteSystem
from .config import POLICIES, filter_config, input_scales, step_index
from .fast_path import BatchSpec, FastPath, FastPathState, buffer_outcome
from .layout import ProblemLayout
from .policy import InfeasibilityPolicy
from .probe import Probe, probe
from .problem import StepConstants, StepContext, StepProblem
from .result import FilterResult, Outcome, ResultBuilder, Status, raised_message
from .scaling import inferred_scales, needs_scale
from .search import StepSolver

__all__ = ["SafetyFilter", "FilterResult", "Status", "StepProblem", "POLICIES"]

_F64 = np.dtype(np.float64)


def _plain(a: Any, n: int) -> bool:
    """``a`` is a contiguous float64 vector of ``n`` entries (finiteness not checked)."""
    return type(a) is np.ndarray and a.dtype == _F64 and a.shape == (n,) and a.flags.c_contiguous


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
            bounds are finite, else the scale the rows show at the first step, read once and
            kept (:mod:`dtcbf.filter.scaling`; 1 where they show none): ``scaling`` tells it.
        max_iter: SQP iterations from each starting point for nonlinear rows (0: only the
            starting points themselves are checked).
        check_relative_degree: verify each CBF's relative degree on the first solve.
        options: further numbers of the solve (:class:`FilterOptions`: stencils, the affinity
            test, the search's starts and QP budget, the back-off); ``tol`` and ``max_iter`` override it.
        engine: how the rows are evaluated (:mod:`dtcbf.engines`): ``"auto"`` (the compiled
            engine when every part compiles with Numba, else the host engine with one
            :class:`EngineWarning` naming the part), ``"compiled"`` (an error if a part does
            not compile) or ``"host"``. Default: ``DTCBF_ENGINE``, else ``"auto"``. The kernel
            compiles on the first solve (once per structure: filters differing only in
            numbers share it); :attr:`engine` says which engine is in use.

    Attributes:
        paths: how many steps each path decided: ``"first-pass"`` (the compiled first pass
            alone, :mod:`dtcbf.filter.fast_path`) and ``"python"`` (the Python path, from its
            own probe or from the first pass's); :meth:`prepare`'s dry steps are not counted.
            :attr:`fast_path` says whether the first pass
            is compiled; ``FilterOptions(first_pass=False)`` turns it off.
        layout: the :class:`~dtcbf.filter.layout.ProblemLayout` of ``z`` and of the rows.
        var_names, row_names, extra_names: the names of ``z``'s entries, of the rows, and of
            the extras (``z`` after ``u``).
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
        cfg = filter_config(
            system, cbfs, clf, u_min=u_min, u_max=u_max, input_weight=input_weight,
            infeasible=infeasible, tol=tol, input_scale=input_scale, max_iter=max_iter,
            check_relative_degree=check_relative_degree, options=options, engine=engine,
        )  # fmt: skip
        self.system, self.blocks, self._config = system, list(cfg.blocks), cfg
        self.u_min, self.u_max, self.input_weight = cfg.u_min, cfg.u_max, cfg.input_weight
        self.policy, self.tol, self.max_iter, self.options = (
            cfg.policy, cfg.tol, cfg.max_iter, cfg.options
        )  # fmt: skip
        self.layout = L = ProblemLayout.of(system, self.blocks)
        self.nz, self.n_rows, self.horizon = L.nz, L.n_rows, L.horizon
        self.var_names, self.row_names = list(L.var_names), list(L.row_names)
        self.extra_names = list(L.extra_names)  # z after u: the extras' names
        # what every step's context shares: bounds, weights, scaling, the scaled cost, the
        # random probes' uniforms (seeded), the box widened by 1e6 units
        self._ev: Evaluator | None = None
        self._use_scaling(np.concatenate([input_scales(cfg), L.extra_scale]))
        c = self._constants
        self._results = ResultBuilder(
            self.blocks, L.nu, L.nx, L.horizon, L.var_names, L.row_names, L.delta_idx,
            c.lower, c.upper,
        )  # fmt: skip
        # inputs without input_scale nor a two-sided box: their scale is read off the rows
        # at the first step (dtcbf.filter.scaling), then kept; None once read (or when there
        # is none to read: the step tests only this)
        unscaled = np.concatenate([
            needs_scale(self.u_min, self.u_max, cfg.input_scale is not None),
            np.zeros(L.nz - L.nu, dtype=bool),
        ])  # fmt: skip
        self._unscaled: np.ndarray | None = unscaled if unscaled.any() else None
        self._rd_checked = False
        self.paths = {"first-pass": 0, "python": 0}
        self.reset()

    def _use_scaling(self, D: np.ndarray) -> None:
        """What every step shares, for the scaling ``D``: bounds, weights, the scaled cost,
        the random probes' uniforms (seeded), the box widened by 1e6 units; and what is built
        on the scaled cost (the policy, the compiled first pass's state, the step solver)."""
        L = self.layout
        self._constants = c = StepConstants.of(
            lower=np.concatenate([self.u_min, L.extra_lower]),
            upper=np.concatenate([self.u_max, L.extra_upper]),
            weight=np.concatenate([np.full(L.nu, self.input_weight), L.extra_weight]),
            x_target=L.extra_target, D=D,
            probe_R=probe_uniforms(self.options.probes, self.nz, self.options.seed),
        )  # fmt: skip
        self._policy = InfeasibilityPolicy(self._config.policy, L, c.H)
        self._fast = FastPath(L, c)
        self._solver: StepSolver | None = None

    @property
    def scaling(self) -> np.ndarray:
        """The scaled unit of every variable of ``z`` (``D``): ``input_scale``, else half a
        two-sided box, else read off the rows at the first step (:mod:`dtcbf.filter.scaling`);
        the extras' own after the inputs."""
        return self._constants.D.copy()

    def _read_scales(self, x: np.ndarray, k: int, aux: tuple[Any, ...], u_nom: np.ndarray) -> None:
        """Once, before the first step: the scales of the inputs that have none
        (:func:`~dtcbf.filter.scaling.inferred_scales`, at this step's state)."""
        which, self._unscaled = self._unscaled, None
        assert which is not None  # called only while a scale is to be read
        ctx = self._constants.context(x, k, aux, u_nom)
        # the probe first, as every step's first evaluation: the compiled engine compares its
        # first finite batch with the host's, which at moves of 1e12 would differ in rounding
        self._probe(ctx)
        D = inferred_scales(ctx, self._evaluator, which, self._constants.D)
        if not np.array_equal(D, self._constants.D):
            self._use_scaling(D)

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without its engine (compiled code is not data): a filter sent to another
        process (a process pool, a Dask worker) compiles or loads its kernels there."""
        state = self.__dict__.copy()
        state.update(_ev=None, _solver=None, _fast=FastPath(self.layout, self._constants))
        return state

    @property
    def engine(self) -> str:
        """The engine evaluating the rows, ``"compiled"`` or ``"host"`` (compiles the kernel
        if the filter has not solved yet)."""
        return self._evaluator.engine

    @property
    def _evaluator(self) -> Evaluator:
        if self._ev is None:
            with compiling("the library's kernels and this filter's rows"):
                start_background()  # the SQP, in a second process, when not cached yet
                warm_up()  # the shared decision kernels, loaded once per process
                self._ev = make_evaluator(self.system, self.blocks, self._config.engine)
        return self._ev

    def _step_solver(self) -> StepSolver:
        s = self._solver
        if s is None or s.options is not self.options or s.ev is not self._ev:
            s = self._solver = StepSolver(
                self._evaluator, self.options, self.layout, self._constants.H, self._policy
            )
        return s

    def _one_time(self) -> None:
        """The one-time work after a filter's first step (its time is not the step's): the
        compiled paths (:meth:`~dtcbf.filter.fast_path.FastPath.compile`: the rows kernel's C
        entry, the first pass, the SQP kernel)."""
        with compiling("the compiled engine's step and SQP"):
            self._fast.compile(self._evaluator, self.options)

    def batch_spec(self) -> BatchSpec | str:
        """What :func:`dtcbf.simulate_batch` needs to advance this filter with others in one
        compiled call (:class:`~dtcbf.filter.fast_path.BatchSpec`), or why it cannot be
        batched. Call after :meth:`prepare`."""
        return self._fast.batch_spec(self._evaluator, self.options, self.aux)

    @property
    def fast_path(self) -> str:
        """Where the compiled fast path stands (:class:`~dtcbf.filter.fast_path.FastPathState`):
        ``"idle"`` (before the first step), ``"ready"`` or ``"unavailable"``."""
        return self._fast.state.value

    @property
    def first_pass_layout(self) -> Any:
        """Where the compiled first pass writes its outputs
        (:class:`~dtcbf.engines.compiled.first_pass.Layout`), once it is compiled."""
        return self._fast.buffer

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
        scale = self._constants.D[: self.system.nu]
        with shared_rollouts():  # one rollout of the system for all the blocks' barriers
            for b in self.blocks:
                b.check_relative_degree(self.system, x, k, input_scale=scale)
        self._rd_checked = True

    # -- inspection -------------------------------------------------------------------------
    def _context(self, x: Any, z_or_u: Any, k: Any, aux: Any, name: str) -> StepContext:
        x = as_vector(x, "x", self.system.nx)
        v = as_vector(z_or_u, name, self.nz if name == "z" else self.system.nu)
        return self._constants.context(x, step_index(k), self._aux(aux), v[: self.system.nu])

    def build(
        self, x: Any, u_nom: Any, k: int = 0, *, aux: tuple[Any, ...] | None = None
    ) -> StepProblem:
        """The linearised per-step problem at ``(x, u_nom)``, for inspection (see :class:`StepProblem`)."""
        x, u_nom = self._inputs(x, u_nom)
        ctx = self._constants.context(x, step_index(k), self._aux(aux), u_nom)
        p = self._probe(ctx)
        return StepProblem(
            z0=ctx.z0, J=p.J, c=p.g0 - p.J @ ctx.z0, g0=p.g0, curvature=p.curvature,
            affine=p.affine, lower=ctx.lower, upper=ctx.upper, weight=ctx.weight,
            target=ctx.target, scale=ctx.D, row_names=list(self.row_names),
            var_names=list(self.var_names),
        )  # fmt: skip

    def rows_at(
        self, x: Any, z: Any, k: int = 0, *, aux: tuple[Any, ...] | None = None
    ) -> np.ndarray:
        """The true rows ``g(z)`` at state ``x`` for the decision vector ``z = (u, extras)``
        ``(nz,)``, predicted with the system's ``step`` (the values the check reads)."""
        ctx = self._context(x, z, k, aux, "z")
        return self._evaluator.rows_exact(ctx, as_vector(z, "z", self.nz))[0]

    def jacobian_at(
        self, x: Any, z: Any, k: int = 0, *, aux: tuple[Any, ...] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The rows ``g(z)`` and their Jacobian ``dg/dz`` ``(n_rows, nz)`` at ``z`` as the solver
        takes it (exact or by the stencil: ``FilterOptions.derivatives``)."""
        ev, ctx = self._step_solver().ev, self._context(x, z, k, aux, "z")  # derivatives set
        return ev.tangent(ctx, as_vector(z, "z", self.nz), self.options.grad_step)

    def prepare(self, x: Any, k: int = 0) -> None:
        """Do now what the first solve would do once: compile (or load from the cache) the
        engine's kernels, read the scales of inputs no box or ``input_scale`` scales
        (:mod:`dtcbf.filter.scaling`, at ``x`` with the clipped zero input), check the
        relative degrees at ``x`` (when enabled), and solve one step
        at ``x`` twice without committing it (the first checks the compiled rows against the
        host's and makes the compiled paths, the second makes their first call). A control loop
        that calls this first has no slow first step."""
        x = as_vector(x, "x", self.system.nx)
        u0 = np.clip(np.zeros(self.system.nu), self.u_min, self.u_max)
        counted = dict(self.paths)  # the dry steps are not the filter's steps
        for _ in range(2):
            with contextlib.suppress(InfeasibleError, SolverError):  # the dry step's outcome
                self.solve(x, u0, k, commit=False)  # is not used (policy "raise" raises it)
        self.paths.update(counted)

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
        ev = self._evaluator  # made (the rows kernel compiled) before the step's time starts
        t0 = time.perf_counter()
        fast, L = self._fast, self.layout
        # a float64 vector of the right size is checked for finiteness by the compiled first
        # pass (it returns REDO for a non-finite entry, and the Python path raises)
        plain = (
            fast.state is FastPathState.READY and self.options.first_pass
            and _plain(x, L.nx) and _plain(u_nom, L.nu)
        )  # fmt: skip
        if not plain:
            x, u_nom = self._inputs(x, u_nom)
        k = step_index(k)
        commit = as_flag(commit, "commit")
        if self._config.check_relative_degree and not self._rd_checked:
            x, u_nom = self._inputs(x, u_nom)
            self.check_relative_degree(x, k)
        aux = self._aux(aux)
        if self._unscaled is not None:
            x, u_nom = self._inputs(x, u_nom)
            self._read_scales(x, k, aux, u_nom)
            fast = self._fast
        first = fast.run(ev, self.options, x, k, aux, u_nom)
        if first is None or first[0] == REDO:
            if plain:
                x, u_nom = self._inputs(x, u_nom)
            ctx = self._constants.context(x, k, aux, u_nom)
            result = self._finish(self._python_step(ctx, t0), aux, t0, k)
        elif first[0] == SOLVED and not L.stateful:
            result = self._results.from_buffer(first[1], fast.buffer, aux, t0, k)
            self.paths["first-pass"] += 1
        else:
            result = self._finish(self._after_first_pass(x, k, aux, first[0], first[1], t0),
                                  aux, t0, k)  # fmt: skip
        if fast.state is FastPathState.IDLE:
            self._one_time()  # after the first step, outside its time
        if not result.feasible and self.policy == "raise":
            text = raised_message(result)
            if result.status is Status.SOLVER_FAILURE:
                raise SolverError(text)
            raise InfeasibleError(text, result)
        if commit:
            self.aux = result.aux_next
        return result

    def _probe(self, ctx: StepContext) -> Probe:
        return probe(ctx, self._evaluator, self._constants.probe_R, self.options, self.row_names,
                     self.system.nu)  # fmt: skip

    def _python_step(self, ctx: StepContext, t0: float, p: Probe | None = None) -> Outcome:
        """The step on the Python path (``p``: its probe, when the first pass made it)."""
        out = self._step_solver().solve(ctx, t0, self._probe(ctx) if p is None else p)
        self.paths["python"] += 1
        return out

    def _after_first_pass(
        self, x: np.ndarray, k: int, aux: tuple[Any, ...], outcome: int, out: np.ndarray,
        t0: float,
    ) -> Outcome:  # fmt: skip
        """A step the first pass decided (blocks with moving states) or probed: its outcome,
        from the pass's buffer ``out``, and the Python path from its probe."""
        B, c = self._fast.buffer, self._constants
        assert B is not None  # the first pass ran
        if outcome == SOLVED:
            self.paths["first-pass"] += 1
            return buffer_outcome(out, B)
        ctx = StepContext(
            x=x, k=k, aux=aux, lower=c.lower, upper=c.upper, weight=c.weight,
            target=out[B.target], D=c.D, z0=out[B.z0], Hs=c.Hs, fs=out[B.fs],
        )  # fmt: skip
        return self._python_step(ctx, t0, Probe(*B.probe(out)))

    def _finish(self, out: Outcome, aux: tuple[Any, ...], t0: float, k: int) -> FilterResult:
        """The result of the step's outcome, with the blocks' next auxiliary states."""
        aux_next = list(aux)
        projected = []
        z = out.verdict.z
        for i in self.layout.stateful:  # the blocks whose auxiliary state moves (adaptive gains)
            b = self.blocks[i]
            nxt = b.next_aux(aux[i], z[self.layout.extra_slices[i]])
            project = getattr(b, "project_aux", None)
            if project is not None:
                nxt, note = project(nxt)
                if note:
                    projected.append(note)
            aux_next[i] = nxt
        note = "; ".join(projected) if projected else None
        return self._results.from_outcome(out, aux, tuple(aux_next), note, t0, k)

    def __repr__(self) -> str:
        return (
            f"SafetyFilter({self.system!r}, blocks={[b.name for b in self.blocks]}, "
            f"policy={self.policy!r})"
        )
