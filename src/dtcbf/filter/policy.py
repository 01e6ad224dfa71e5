"""What a step without a verified feasible input returns: the infeasibility policies.

``"least-violation"`` (default): minimise the largest normalised, linearised violation of the
rows that may give way, lexicographically by priority (the highest first), with the rows
that must stay hard and the bounds kept and, within each level, no row made worse than at the
clipped nominal unless a higher level forces it; re-linearised at its own point up to
:data:`RELINEARISE` times while rows are nonlinear; then the cost at those violations. The
candidate returned is the best of every input the step evaluated
(:func:`~dtcbf.filter.infeasibility.least_violation`). ``"nominal-clipped"``: ``u_nom``
clipped to the bounds. ``"raise"`` is the least-violation result, raised by the filter.
Either way the step is flagged infeasible, with a diagnosis
(:func:`~dtcbf.filter.infeasibility.diagnose`) of why.
"""

from __future__ import annotations

import numpy as np

from ..engines.protocol import Evaluator
from ..options import FilterOptions
from ..solvers.qp import solve_qp
from ..solvers.sqp import min_max_violation, normalised_rows
from .infeasibility import describe, diagnose, least_violation
from .layout import ProblemLayout
from .probe import LinearModel
from .problem import StepContext
from .result import Outcome, Status, counted
from .verify import Verdict, verify

__all__ = ["InfeasibilityPolicy", "RELINEARISE"]

RELINEARISE = 8  # re-linearisations of the least violation while rows are nonlinear


class InfeasibilityPolicy:
    """The policy ``name`` (module docstring) for a filter of ``layout`` with the scaled
    cost's Hessian ``H``."""

    def __init__(self, name: str, layout: ProblemLayout, H: np.ndarray) -> None:
        self.name, self.layout, self.H = name, layout, H
        self.row_names, self.var_names = list(layout.row_names), list(layout.var_names)

    def apply(
        self, ctx: StepContext, ev: Evaluator, opts: FilterOptions, status: Status,
        failure: str | None, iterations: int, lin: LinearModel, row_scale: np.ndarray,
        evaluated: list[Verdict], tried: list[str],
    ) -> Outcome:  # fmt: skip
        """The outcome of a step without a verified feasible input (``status`` says why:
        proven infeasible, none found, or a solver failure with its text ``failure``)."""
        nominal = verify(ctx, ev, ctx.z0, opts)
        stated: dict[str, float] = {}  # the numbers the diagnosis gives, not to be repeated
        text = self._why(ctx, opts, status, failure, lin, nominal, evaluated, tried, stated)
        notes: list[str] = []
        if self.name == "nominal-clipped":
            chosen, policy = nominal, "nominal-clipped"
            text += ". At u_nom clipped: " + self._describe(nominal, ctx, stated)
        else:
            chosen, its, conflict = self._least(ctx, ev, opts, lin, nominal, row_scale, evaluated)
            iterations += its
            if conflict:
                notes.append(
                    "the rows that must stay hard ("
                    + ", ".join(n for n, s_ in zip(self.row_names, self.layout.soft) if not s_)
                    + ") conflict with each other here"
                )
            policy = "least-violation"
            text += ". Least violation achievable: " + self._describe(chosen, ctx, stated)
            if len(self.layout.levels) > 1:
                text += ". " + self.by_priority(chosen)
        if notes:
            text += ". " + "; ".join(notes)
        if status is Status.SOLVER_FAILURE and self.name != "nominal-clipped":
            policy = "solver-output-clipped" if chosen is not nominal else policy
        return Outcome(chosen, status, policy, iterations, text)

    def _why(
        self, ctx: StepContext, opts: FilterOptions, status: Status, failure: str | None,
        lin: LinearModel, nominal: Verdict, evaluated: list[Verdict], tried: list[str],
        stated: dict[str, float],
    ) -> str:  # fmt: skip
        """The diagnosis: which rows conflict and what the search tried."""
        if status is Status.SOLVER_FAILURE:
            return failure or "the solver failed"
        text = diagnose(
            lin.g0, lin.J, ctx.z0, lin.affine, ctx.lower, ctx.upper, ctx.D, opts.tol,
            self.layout.nu, self.row_names, [nominal, *evaluated], self.layout.soft,
            status is Status.INFEASIBLE, stated,
        )  # fmt: skip
        if status is Status.NO_FEASIBLE_FOUND:
            curved = [n for n, a in zip(self.row_names, lin.affine) if not a]
            why = (
                "rows " + ", ".join(curved) + " are nonlinear"
                if curved
                else "the affine rows' linear model could not be solved to a proof"
            )
            text += f"; no feasible input found (infeasibility not proven: {why}). Tried: "
            text += "; ".join(counted(tried))
        return text

    def _least(
        self, ctx: StepContext, ev: Evaluator, opts: FilterOptions, lin: LinearModel,
        nominal: Verdict, row_scale: np.ndarray, evaluated: list[Verdict],
    ) -> tuple[Verdict, int, bool]:  # fmt: skip
        """The least violation: the least linearised violation, re-linearised at its own point
        (a tangent) while rows are nonlinear — the QP's answer on the true rows, not on one
        linear model — and the best of every evaluated input. Returns it, the QPs solved and
        whether the rows that must stay hard conflicted."""
        soft = self.layout.soft
        candidates = list(evaluated)
        gl, Jl, zl = lin.g0, lin.J, ctx.z0
        conflict, iterations = False, 0
        capped = None  # the rows the least-violation point kept no worse than the nominal
        for _ in range(1 if lin.affine.all() else RELINEARISE):
            norms_l, live_l, A_l, b_l = normalised_rows(gl, Jl, zl, ctx.D)
            v_lv, hard_conflict, its, kept = self.least_violation_point(
                ctx, ev, opts, nominal, norms_l, live_l, A_l, b_l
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
        chosen = least_violation(
            candidates, nominal, soft, row_scale, self.layout.priority, list(self.layout.levels),
            capped=capped, tol=opts.tol,
        )  # fmt: skip
        return chosen, iterations, conflict

    def least_violation_point(
        self, ctx: StepContext, ev: Evaluator, opts: FilterOptions, nominal: Verdict,
        norms: np.ndarray, live: np.ndarray, A: np.ndarray, b: np.ndarray,
    ) -> tuple[Verdict | None, bool, int, np.ndarray | None]:  # fmt: skip
        """Minimise the largest (normalised, linearised) violation of the soft rows with the
        hard rows and bounds kept and no soft row worse than at the clipped nominal; then the
        cost at that violation. With priorities, lexicographically: the highest priority's
        largest violation first, then the next with that one held at its least, ... (a lower
        priority may get worse than at the nominal for a higher one). Returns its verdict,
        whether the hard rows conflicted, the QPs solved, and the mask of the rows kept no
        worse than at the nominal (``None`` when no point was found)."""
        levels = _Levels(self.layout, nominal, norms, live, b, opts.tol)
        for level in self.layout.levels:
            if not levels.solve(level, A, ctx):
                break
        if levels.zeta is None:
            return None, levels.conflict, levels.solves, None
        # the cost at those violations: the rows held (allow 0) and the hard ones strictly
        done, allow = levels.done, levels.allow
        relaxed = done & (allow > 0)
        rhs = b + opts.margin * opts.tol
        rhs[relaxed] = levels.held(relaxed)
        sol = solve_qp(self.H, ctx.fs, A, rhs, ctx.lbs, ctx.ubs)
        solves = levels.solves
        if sol.status != "optimal":  # the held rows exactly (not strictly)
            exact = done & ~relaxed
            rhs[exact] = b[exact]
            sol = solve_qp(self.H, ctx.fs, A, rhs, ctx.lbs, ctx.ubs)
            solves += 1
        zeta = sol.z if sol.status == "optimal" else levels.zeta
        z = np.clip(zeta * ctx.D, ctx.lower, ctx.upper)
        kept_rows = np.zeros(self.layout.n_rows, dtype=bool)
        kept_rows[np.flatnonzero(live)[levels.kept]] = True
        return verify(ctx, ev, z, opts), levels.conflict, solves + 1, kept_rows

    def by_priority(self, v: Verdict) -> str:
        """Which rows gave way at ``v`` and which held, by priority (highest first)."""
        names, prio, soft = self.row_names, self.layout.priority, self.layout.soft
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


class _Levels:
    """The state of the lexicographic min-max over the priority levels (see
    :meth:`InfeasibilityPolicy.least_violation_point`), over the live rows: each soft row's
    allowed violation once its level is done, which levels are done, which rows were kept no
    worse than at the nominal, the last point ``zeta``, whether the hard rows conflicted, and
    the QPs solved."""

    def __init__(
        self, layout: ProblemLayout, nominal: Verdict, norms: np.ndarray, live: np.ndarray,
        b: np.ndarray, tol: float,
    ) -> None:  # fmt: skip
        self.live_soft = layout.soft[live]
        self.prio = layout.priority[live]
        self.nom_norm = (np.maximum(0.0, -nominal.g) / np.where(live, norms, 1.0))[live]
        self.cap = self.nom_norm + tol
        self.b = b
        self.allow = np.zeros(b.shape)  # each soft row's violation, fixed once its level is done
        self.done = np.zeros_like(self.live_soft)
        self.kept = np.zeros_like(self.live_soft)
        self.conflict, self.solves = False, 0
        self.zeta: np.ndarray | None = None

    def held(self, rows: np.ndarray) -> np.ndarray:
        """The right-hand sides of ``rows`` held at their least violation."""
        b, allow = self.b, self.allow
        pad = np.where(allow[rows] > 0, 1e-12 * (1 + np.abs(b[rows])), 0.0)
        return b[rows] - allow[rows] - pad

    def solve(self, level: int, A: np.ndarray, ctx: StepContext) -> bool:
        """The min-max of one level's rows, the levels above held; ``False`` when the
        remaining levels are decided (a conflict, or the problem numerically lost)."""
        cur = self.live_soft & (self.prio == level)
        if not cur.any():
            return True
        b, lbs, ubs, lz = self.b, ctx.lbs, ctx.ubs, ctx.z0 / ctx.D
        first = self.zeta is None  # the first level with live rows: nothing above it held
        keep = ~self.live_soft | self.done | cur  # the lower levels are left out of this one
        rhs = b.copy()
        rhs[self.done] = self.held(self.done)
        capped = True
        for limit in (self.nom_norm, self.cap):  # exactly no worse; else within the tolerance
            self.solves += 1
            mm = min_max_violation(A[keep], rhs[keep], cur[keep], lbs, ubs, lz, cap=limit[keep])
            if mm is not None:
                break
        if mm is None and not first:  # a higher level held: this one may pass the nominal's
            capped = False
            self.solves += 1
            mm = min_max_violation(A[keep], rhs[keep], cur[keep], lbs, ubs, lz)
        if mm is None and first:  # the rows that must stay hard conflict: soften all
            self.conflict = True
            self.solves += 1
            mm = min_max_violation(A, b, np.ones_like(self.live_soft), lbs, ubs, lz)
            if mm is not None:
                self.zeta, t = mm
                self.allow[:] = t
                self.done[:] = True
                self.kept[:] = False
            return False
        if mm is None:  # (numerically) lost: the rest where the last level left them
            rest = self.live_soft & ~self.done
            assert self.zeta is not None  # not the first level
            self.allow[rest] = np.maximum(0.0, b[rest] - A[rest] @ self.zeta)
            self.done |= rest
            return False
        self.zeta, t = mm
        # the level's rows at the least largest violation, none past its cap when capped
        # (the cap the min-max problem had: its t may have used the cap's tolerance)
        self.allow[cur] = np.minimum(t, limit[cur]) if capped else t
        self.kept |= cur & capped
        self.done |= cur
        return True
