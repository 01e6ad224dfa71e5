"""How a step finds a verified feasible input, or proves there is none.

:class:`StepSolver` decides one step from its probe (:mod:`dtcbf.filter.probe`):

1. a row proven constant (affine with no gradient) and negative: nothing can fix it;
2. every row affine: the QP is the exact problem, one solve decides it (its solution checked
   by :func:`~dtcbf.filter.verify.verify`; DAQP's "infeasible" of the rows relaxed by ``tol``
   is a proof once :meth:`StepSolver.certified` confirms the rows' affinity further);
3. curved rows: the affine rows alone relaxed by ``tol`` admitting no point is a proof; else
   SQP from several starts (:meth:`StepSolver.starts`, within a budget of QPs, not of time:
   the step's result does not depend on the machine's load), the first verified feasible end
   point returned; else each slack row restored (a soft CBF's slack, a relaxed CLF's delta);
4. otherwise the infeasibility policy (:mod:`dtcbf.filter.policy`) decides what is returned.

Whatever produced an input, only :func:`~dtcbf.filter.verify.verify` declares it feasible.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace

import numpy as np

from ..engines.host import affinity, box_vertices, probe_points
from ..engines.protocol import Evaluator
from ..numerics import backoff_data, backoff_trust, slacks_raised
from ..options import FilterOptions
from ..solvers.qp import solve_qp
from ..solvers.sqp import min_max_violation, sqp
from ..solvers.sqp_compiled import TINY_STEP
from .infeasibility import best_over_box
from .layout import ProblemLayout
from .policy import InfeasibilityPolicy
from .probe import LinearModel, Probe, linear_model
from .problem import StepContext
from .result import Outcome, SearchLog, Status
from .verify import Verdict, verify

__all__ = ["StepSolver"]


class StepSolver:
    """Decides the steps of one filter (module docstring).

    Args:
        evaluator: the engine's evaluator of the rows.
        options: the filter's :class:`~dtcbf.options.FilterOptions`.
        layout: the filter's :class:`~dtcbf.filter.layout.ProblemLayout`.
        H: the scaled cost's Hessian ``diag(Hs)``.
        policy: what a step without a verified feasible input returns.
    """

    def __init__(
        self, evaluator: Evaluator, options: FilterOptions, layout: ProblemLayout, H: np.ndarray,
        policy: InfeasibilityPolicy,
    ) -> None:  # fmt: skip
        self.ev, self.options, self.layout, self.H, self.policy = (
            evaluator, options, layout, H, policy
        )  # fmt: skip
        self.trust = backoff_trust(layout.slack_pairs, layout.nz, TINY_STEP)
        evaluator.use_exact = options.derivatives == "auto"  # exact tangents where available

    def solve(self, ctx: StepContext, t0: float, probe: Probe) -> Outcome:
        """The step's :class:`~dtcbf.filter.result.Outcome`. ``t0`` (when the step started)
        is not read: the search's budget counts QPs (``FilterOptions.search_qps``), and its
        wall-clock safety net starts after the first start."""
        log = SearchLog()
        out = self._decide(ctx, log, probe)
        return replace(out, starts=log.starts, budget_hit=log.budget_hit)

    def _decide(self, ctx: StepContext, log: SearchLog, probe: Probe) -> Outcome:
        lin = linear_model(probe, ctx)
        g0, J, affine = lin.g0, lin.J, lin.affine
        iterations = 0
        evaluated: list[Verdict] = []
        tried: list[str] = []
        proven = False
        failure: str | None = None
        constant_bad = affine & ~lin.live & (g0 < 0)
        if constant_bad.any() and self.certified(ctx, g0, J, constant_bad):
            proven = True
        elif affine.all() and not constant_bad.any():
            found, proven, failure, its = self._exact(ctx, lin, evaluated)
            iterations += its
            if found is not None:
                return Outcome(found, Status.SOLVED, "optimal", iterations, None)
            if not proven:
                tried.append("the exact QP's solution failed the final check")
        if not proven and not affine.all():
            its, proven = self._affine_rows_infeasible(ctx, lin)
            iterations += its
        if not proven and failure is None:
            found, its = self._search(ctx, lin, probe.scales, evaluated, tried, log)
            iterations += its
            if found is not None:
                return Outcome(found, Status.SOLVED, "optimal", iterations, None)
            found, its = self._restored(ctx, evaluated, probe.scales)
            iterations += its
            if found is not None:
                return Outcome(found, Status.SOLVED, "slack-restored", iterations, None)
        status = (
            Status.INFEASIBLE if proven
            else Status.SOLVER_FAILURE if failure is not None
            else Status.NO_FEASIBLE_FOUND
        )  # fmt: skip
        return self.policy.apply(
            ctx, self.ev, self.options, status, failure, iterations, lin, probe.scales,
            evaluated, tried,
        )  # fmt: skip

    def _exact(
        self, ctx: StepContext, lin: LinearModel, evaluated: list[Verdict]
    ) -> tuple[Verdict | None, bool, str | None, int]:
        """Every row affine: the exact QP (rows kept ``margin`` inside; where they admit no
        point verified feasible, relaxed by half the check's ``tol`` -- a point on the rows
        relaxed by all of it sits on the check's boundary, where an evaluation rounded
        otherwise falls outside -- then by ``tol``, whose infeasibility is the proof). Returns
        the verified feasible point (or ``None``), whether infeasibility is proven, a solver
        failure's text, and the QPs solved."""
        opts, ev, D = self.options, self.ev, ctx.D
        margin, tol = opts.margin * opts.tol, opts.tol
        iterations = 0
        for shift in (margin, -0.5 * tol, -tol):
            sol = solve_qp(self.H, ctx.fs, lin.A, lin.b + shift, ctx.lbs, ctx.ubs)
            iterations += 1
            if sol.status == "optimal":
                v = verify(ctx, ev, sol.z * D, opts, affine_grad=lin.J, grad_norms=lin.norms)
                evaluated.append(v)
                v, its = self._move_inwards(ctx, lin, lin.b + shift, v, evaluated)
                iterations += its
                if v.feasible:
                    return v, False, None, iterations
            elif sol.status == "infeasible":
                if shift == -tol:  # even the rows relaxed by tol admit no point: proven
                    proven = self._qp_proof_holds(ctx, lin, lin.b) and self.certified(
                        ctx, lin.g0, lin.J, np.ones(self.layout.n_rows, dtype=bool)
                    )
                    return None, proven, None, iterations
            else:
                return None, False, f"{sol.message} while solving the step's QP", iterations
        return None, False, None, iterations

    def _move_inwards(
        self, ctx: StepContext, lin: LinearModel, rhs: np.ndarray, v: Verdict,
        evaluated: list[Verdict],
    ) -> tuple[Verdict, int]:  # fmt: skip
        """A row affine to the probes' resolution can differ from its model by more than the
        margin (far from ``z0``: an unbounded input moved by 1e3 scaled units; a row curved
        below ``affine_tol``): where the solution fails the check, or passes it with a row
        below zero (within the tolerance only), move each such row inwards by twice the
        difference seen at the solution and solve the same model again (up to three times).
        A point that failed is replaced by the next; a feasible one only by a feasible point
        whose worst row (normalised) is higher (the back-off's rule: ``>= 0`` whenever the
        model's error is the rows' own)."""
        opts, D, iterations = self.options, ctx.D, 0
        live, norms = lin.live, lin.norms
        scale = np.where(norms > 0, norms, 1.0)
        for _ in range(3):
            if v.feasible and np.all(v.g >= 0):
                break
            pred = lin.g0 + lin.J @ (v.z - ctx.z0)
            with np.errstate(invalid="ignore", over="ignore"):
                seen = (pred - v.g)[live] / norms[live]
            seen = np.where(np.isfinite(seen), np.maximum(seen, 0.0), 0.0)
            if not np.any(seen > 0):
                break
            rhs = rhs + 2.0 * seen
            sol = solve_qp(self.H, ctx.fs, lin.A, rhs, ctx.lbs, ctx.ubs)
            iterations += 1
            if sol.status != "optimal":
                break
            w = verify(ctx, self.ev, sol.z * D, opts, affine_grad=lin.J, grad_norms=norms)
            evaluated.append(w)
            if v.feasible and not (w.feasible and np.min(w.g / scale) > np.min(v.g / scale)):
                break
            v = w
        return v, iterations

    def _affine_rows_infeasible(self, ctx: StepContext, lin: LinearModel) -> tuple[int, bool]:
        """Curved rows present: the affine rows alone are exact; if they (relaxed by ``tol``)
        admit no point, infeasibility is proven. Returns the QPs solved and the proof."""
        flat = lin.affine[lin.live]
        if not (flat.any() and not flat.all()):
            return 0, False
        sol = solve_qp(
            self.H, ctx.fs, lin.A[flat], lin.b[flat] - self.options.tol, ctx.lbs, ctx.ubs
        )
        proven = (
            sol.status == "infeasible"
            and self._qp_proof_holds(ctx, lin, lin.b[flat])
            and self.certified(ctx, lin.g0, lin.J, lin.affine & lin.live)
        )
        return 1, proven

    def certified(self, ctx: StepContext, g0: np.ndarray, J: np.ndarray, rows: np.ndarray) -> bool:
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
        G = self.ev.rows(ctx, Z)
        ok, _ = affinity(g0[rows], J[rows], z0, D, Z, G[:, rows], self.options.affine_tol)
        n_far = sum(p.shape[0] for p in pts[2:])
        return bool(ok.all()) and _flat_where_modelled_flat(
            g0[rows], J[rows], z0, Z[Z.shape[0] - n_far :], G[G.shape[0] - n_far :, rows],
            self.options.affine_tol,
        )  # fmt: skip

    def _qp_proof_holds(self, ctx: StepContext, lin: LinearModel, b: np.ndarray) -> bool:
        """Whether DAQP's "infeasible" on the (exact) affine rows is a proof.

        It is, while the rows ask for moves DAQP can represent (``|b| <= 1e12`` scaled units;
        beyond, its arithmetic overflows and it reports infeasibility it has not shown), or
        when one affine row is unsatisfiable over the box by interval arithmetic alone.
        """
        if np.max(np.abs(b), initial=0.0) <= 1e12:
            return True
        best = best_over_box(lin.g0, lin.J, ctx.z0, ctx.lower, ctx.upper)
        return bool(np.any(np.isfinite(best) & (best < 0)))

    def starts(self, ctx: StepContext, lin: LinearModel) -> Iterator[tuple[str, np.ndarray]]:
        """Starting points of the search, the clipped nominal first (see FilterOptions),
        produced lazily: a step whose first start succeeds builds no other."""
        D, z0, lower, upper = ctx.D, ctx.z0, ctx.lower, ctx.upper
        seen: set[bytes] = set()
        count = 0
        max_starts = self.options.max_starts

        def fresh(s: np.ndarray) -> bool:
            nonlocal count
            key = np.ascontiguousarray(s, dtype=float).tobytes()
            if key in seen or count >= max_starts:
                return False
            seen.add(key)
            count += 1
            return True

        if fresh(z0):
            yield "the clipped nominal", z0
        all_rows = np.ones(lin.A.shape[0], dtype=bool)
        mm = min_max_violation(lin.A, lin.b, all_rows, ctx.lbs, ctx.ubs, z0 / D)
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
        for p in self._far_starts(ctx, lin, None if mm is None else mm[0]):
            if fresh(p):
                yield "a point far along the rows' sensitivities", p
        for p in self._sampled_starts(ctx, lin):
            if fresh(p):
                yield "a sampled point", p

    def _far_starts(
        self, ctx: StepContext, lin: LinearModel, least: np.ndarray | None
    ) -> np.ndarray:
        """Up to ``FAR_STARTS`` of :func:`far_candidates`, ranked by one evaluation of the
        rows at all of them (a slack row counted as held: its slack is raised to the row's
        shortfall, as :meth:`_restored` does): those where every row holds first, nearest
        first, then the least violated."""
        Z = far_candidates(ctx, lin, least)
        if Z.shape[0] == 0:
            return Z
        Z = self._slacks_raised(ctx, Z, self.ev.rows(ctx, Z))
        return Z[self._ranked(ctx, lin, Z)[:FAR_STARTS]]

    def _sampled_starts(self, ctx: StepContext, lin: LinearModel) -> np.ndarray:
        """The search's last starts: ``SAMPLES`` seeded random points (:func:`sampled_points`)
        ranked by one evaluation of the rows at all of them, highest worst row (normalised,
        slack rows held as in :meth:`_far_starts`) first: where a kink or a fold hides the
        feasible inputs from every tangent, the sample still lands among them."""
        Z = sampled_points(ctx, SAMPLES, self.options.seed + 2)
        Z = self._slacks_raised(ctx, Z, self.ev.rows(ctx, Z))
        return Z[self._ranked(ctx, lin, Z)]

    def _ranked(self, ctx: StepContext, lin: LinearModel, Z: np.ndarray) -> np.ndarray:
        """The order of the points ``Z``: those where every row holds first, nearest to
        ``z0`` (scaled) first; then the others by their worst row (normalised by the probe's
        gradient norms), highest first; non-finite last."""
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            worst = np.min(self.ev.rows(ctx, Z) / np.where(lin.norms > 0, lin.norms, 1.0), axis=1)
            dist = np.linalg.norm((Z - ctx.z0[None, :]) / ctx.D[None, :], axis=1)
        worst = np.where(np.isfinite(worst), worst, -np.inf)
        held = np.flatnonzero(worst >= 0)
        rest = np.flatnonzero(~(worst >= 0))
        return np.concatenate([
            held[np.argsort(dist[held], kind="stable")],
            rest[np.argsort(-worst[rest], kind="stable")],
        ])  # fmt: skip

    def _slacks_raised(self, ctx: StepContext, Z: np.ndarray, G: np.ndarray) -> np.ndarray:
        """``Z (P, nz)`` with each slack row's extra raised by the row's shortfall in ``G``
        (a soft CBF's slack, a relaxed CLF's delta: the row then holds), within its bound."""
        pairs = self.layout.slack_pairs
        if not pairs.size:
            return Z
        Z = Z.copy()
        with np.errstate(invalid="ignore"):
            short = np.maximum(0.0, -G[:, pairs[:, 0]])
        short = np.where(np.isfinite(short), short, 0.0)
        Z[:, pairs[:, 1]] = np.minimum(Z[:, pairs[:, 1]] + short, ctx.upper[pairs[:, 1]])
        return Z

    def _search(
        self, ctx: StepContext, lin: LinearModel, row_scale: np.ndarray,
        evaluated: list[Verdict], tried: list[str], log: SearchLog,
    ) -> tuple[Verdict | None, int]:  # fmt: skip
        """SQP from several starts; the first verified feasible end point is returned, with
        the SQP iterations (QPs). No new start begins once the starts so far used
        ``search_qps`` QPs (the budget that decides), or -- the safety net against a runaway
        user function -- once ``search_time`` seconds passed since the first start ended."""
        ev, opts = self.ev, self.options
        iterations = 0
        curved = not bool(lin.affine.all())
        clock = np.inf  # the safety net's origin: the end of the first start
        for label, start in self.starts(ctx, lin):
            if log.starts and iterations >= opts.search_qps:
                tried.append(
                    f"QP budget of {opts.search_qps} used up ({iterations} QPs in "
                    f"{log.starts} starts; FilterOptions.search_qps)"
                )
                log.budget_hit = True
                break
            if time.perf_counter() - clock > opts.search_time:
                tried.append(
                    f"search time {opts.search_time:g} s used up after {log.starts} starts (the "
                    "wall-clock safety net FilterOptions.search_time: this result depends on "
                    "the machine's speed)"
                )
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
            if not v.feasible:
                held, its = self._held_start(ctx, start, row_scale, curved, evaluated)
                iterations += its
                if held is not None:
                    v = held
            if v.feasible:
                v, its = self._backed_off(ctx, v, evaluated)
                return v, iterations + its
            tried.append(f"SQP from {label}: {r.reason}")
            clock = min(clock, time.perf_counter())
        return None, iterations

    def _held_start(
        self, ctx: StepContext, start: np.ndarray, row_scale: np.ndarray, curved: bool,
        evaluated: list[Verdict],
    ) -> tuple[Verdict | None, int]:  # fmt: skip
        """SQP from ``start`` ended at an infeasible point: SQP's merit can walk off a feasible
        start across a kink or a saturating row. A ``start`` that passes the check is a
        feasible input: it is pulled in towards the clipped nominal ``z0`` (the nearest of
        ``z0 + j/32 (start - z0)``, ``j = 1..32``, passing the check), SQP runs once more
        from there, and its end point is kept when it passes the check and costs less.
        Returns the point kept (``None`` when ``start`` fails the check) and the QPs."""
        ev, opts, z0 = self.ev, self.options, ctx.z0
        s = verify(ctx, ev, start, opts)
        evaluated.append(s)
        if not s.feasible:
            return None, 0
        T = np.arange(1, HOLD_POINTS + 1) / HOLD_POINTS
        Z = np.clip(z0[None, :] + T[:, None] * (s.z - z0)[None, :], ctx.lower, ctx.upper)
        G = ev.rows(ctx, Z)
        for j in np.flatnonzero(np.all(G >= 0, axis=1))[:-1]:
            w = verify(ctx, ev, Z[j], opts)
            evaluated.append(w)
            if w.feasible:
                s = w
                break
        r = sqp(ctx, ev, s.z, opts, row_scale, curved=curved)
        w = verify(ctx, ev, r.z, opts)
        evaluated.append(w)
        if w.feasible and ctx.cost(w.z[None, :])[0] < ctx.cost(s.z[None, :])[0]:
            s = w
        return s, r.iterations

    def _backed_off(
        self, ctx: StepContext, v: Verdict, evaluated: list[Verdict]
    ) -> tuple[Verdict, int]:
        """A feasible SQP end point with a row below zero (within the check's tolerance: SQP
        stopped at its resolution, or converged on the boundary), backed off: first each
        slack row's slack raised until its row is ``margin * tol`` inside
        (:func:`~dtcbf.numerics.slacks_raised`: exact, a row being linear in its slack), then
        one QP on the rows' tangent model there, every row kept ``margin * tol`` inside: the
        point nearest it in the cost's metric (in the scaled inputs' own where DAQP finds
        that QP infeasible: weights far apart, such as a CLF's ``1e-12`` delta weight, defeat
        it), within ``TINY_STEP`` scaled units in each input (a local correction no longer
        than needed, so that the tangent holds -- the cheapest such point can sit at the
        trust region's edge, across a kink; never a jump to another part of the feasible
        set) and at any distance in a slack; where its point is not better (a kink within
        the step: the rows did not rise as their tangent said), the same direction twice as
        long each time, to the trust region's edge; else the slacks raised alone. The first
        such point, checked, replaces ``v`` when it is feasible and its worst row
        (normalised) is higher -- ``>= 0`` up to rounding whenever the tightened rows admit a
        point that near. Returns the point kept and the QPs solved (0 to 2)."""
        if np.all(v.g >= 0):
            return v, 0
        opts, D = self.options, ctx.D
        g, J = self.ev.tangent(ctx, v.z, opts.grad_step)
        if not (np.isfinite(g).all() and np.isfinite(J).all()):
            return v, 0
        norms, live = np.empty(g.shape[0]), np.empty(g.shape[0], dtype=np.bool_)
        # the nearest such point to v (not the cheapest: a step no longer than needed keeps
        # the tangent exact; the cost pulled it to the region's edge, across a kink); the
        # QP's data by the compiled first pass's own code (the same point bit for bit)
        c = [np.ascontiguousarray(a, dtype=float) for a in (g, J, v.z, D, ctx.lbs, ctx.ubs, self.H)]
        tight = opts.margin * opts.tol
        A, b, f, lbs, ubs = backoff_data(c[0], c[1], c[2], c[3], c[4], c[5], c[6], tight,
                                         self.trust, norms, live)  # fmt: skip
        scale = np.where(norms > 0, norms, 1.0)
        worst = min(0.0, float(np.min(v.g / scale)))
        # the slack rows first, each slack raised until its row is tight inside (exact: the
        # row is linear in it), the QP centred there
        raised, g_raised = np.empty_like(c[2]), np.empty_like(c[0])
        pairs = self.layout.slack_pairs
        lifted = slacks_raised(c[2], c[0], scale, pairs, tight, ctx.upper, raised, g_raised)
        if lifted:
            A, b, f, lbs, ubs = backoff_data(g_raised, c[1], raised, c[3], c[4], c[5], c[6],
                                             tight, self.trust, norms, live)  # fmt: skip
        near, qps = (raised if lifted else c[2]) / c[3], 1
        sol = solve_qp(self.H, f, A, b, lbs, ubs)
        if sol.status != "optimal":  # DAQP declines a cost of weights 1e-12 apart (a CLF's
            # tiny delta weight): the nearest point in scaled units instead
            sol, qps = solve_qp(np.eye(near.shape[0]), -near, A, b, lbs, ubs), 2
        d, factor = sol.z - near, 1.0
        reach = float(np.max(np.abs(d) / self.trust))  # 1: the trust region's edge
        while sol.status == "optimal":  # the QP's point, then -- where the rows did not rise
            # as their tangent said (a kink within the step) -- the same direction twice as
            # long each time, to the trust region's edge (the compiled _backed_off alike)
            w = verify(ctx, self.ev, sol.z * D if factor == 1.0 else (near + factor * d) * D, opts)
            evaluated.append(w)
            if w.feasible and float(np.min(w.g / scale)) > worst:
                return w, qps
            factor *= 2.0
            if not 0.0 < reach * factor <= 1.0:
                break
        if lifted:  # else the slacks raised alone
            w = verify(ctx, self.ev, raised, opts)
            evaluated.append(w)
            if w.feasible and float(np.min(w.g / scale)) > worst:
                return w, qps
        return v, qps

    def _restored(
        self, ctx: StepContext, evaluated: list[Verdict], row_scale: np.ndarray
    ) -> tuple[Verdict | None, int]:
        """After a search without a feasible input: the inputs it evaluated (and the clipped
        nominal) with each slack row's extra raised by the row's shortfall (a soft CBF's
        slack, a relaxed CLF's delta: the row then holds exactly), the cheapest that passes
        the check, then SQP from it, kept if feasible and cheaper. ``(None, QPs)`` when no
        row has such a slack or none passes (a hard row is violated there)."""
        pairs = self.layout.slack_pairs
        if not pairs.size:
            return None, 0
        ev, opts = self.ev, self.options
        best, best_cost = None, np.inf
        for v in [verify(ctx, ev, ctx.z0, opts), *evaluated]:
            short = np.maximum(0.0, -v.g[pairs[:, 0]])
            if not (np.isfinite(short).all() and short.any()):
                continue
            w = verify(ctx, ev, self._slacks_raised(ctx, v.z[None, :], v.g[None, :])[0], opts)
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


HOLD_POINTS = 32  # the points between z0 and a feasible start that StepSolver._held_start tries
FAR_REACHES = (10.0, 100.0)  # scaled units from z0 of the far candidates
FAR_MULTIPLES = (10.0, 100.0, 1000.0)  # ... and multiples of the linearised violation
FAR_STARTS = 3  # the far candidates the search starts from, at most


SAMPLES = 256  # the random points StepSolver._sampled_starts ranks


def sampled_points(ctx: StepContext, n: int, seed: int) -> np.ndarray:
    """``n`` seeded random points ``(n, nz)``: the first half :func:`probe_points` (uniform in
    the box, within one scaled unit of ``z0`` along a variable no box confines, and midpoints
    with ``z0``), the second with each such variable moved from ``z0`` by ``10^U(-1, 4)``
    scaled units either way (clipped to a one-sided bound), the boxed ones uniform."""
    D, z0, lower, upper = ctx.D, ctx.z0, ctx.lower, ctx.upper
    half = n // 2
    near = probe_points(ctx, (half + 1) // 2, seed)[:half]
    rng = np.random.default_rng(seed)
    free = ~(np.isfinite(lower) & np.isfinite(upper))
    U = rng.uniform(0.0, 1.0, (n - half, z0.shape[0]))
    reach = 10.0 ** rng.uniform(-1.0, 4.0, U.shape) * np.where(U < 0.5, -1.0, 1.0)
    with np.errstate(invalid="ignore", over="ignore"):
        boxed = lower * (1.0 - U) + upper * U
        far = np.where(free[None, :], z0[None, :] + reach * D[None, :], boxed)
    return np.vstack([near, np.clip(far, lower, upper)])


def far_candidates(ctx: StepContext, lin: LinearModel, least: np.ndarray | None) -> np.ndarray:
    """Candidate starts far along the variables a box does not confine (unbounded or
    one-sided), where the random starts (within one scaled unit) do not reach: towards the
    least linearised violation ``least`` (scaled), along and against the most violated row's
    gradient, each restricted to those variables, at ``FAR_REACHES`` scaled units and at
    ``FAR_MULTIPLES`` of the row's linearised violation from ``z0``, clipped to the bounds,
    nearest first. A curved row (a saturating ``tanh``) can need a move far beyond what its
    linearisation at ``z0`` predicts, a kinked one a move against it (the row falls towards
    the kink and rises past it), and an input without ``input_scale`` can have a real scale
    far from its scaled unit. ``(0, nz)`` when every variable is boxed or no row is violated."""
    D, z0, lower, upper = ctx.D, ctx.z0, ctx.lower, ctx.upper
    free = ~(np.isfinite(lower) & np.isfinite(upper))
    zeta0 = z0 / D
    with np.errstate(invalid="ignore", over="ignore"):
        short = lin.b - lin.A @ zeta0  # each live row's violation, in scaled distance
    if not (free.any() and short.size and np.nanmax(short, initial=-np.inf) > 0):
        return np.zeros((0, z0.shape[0]))
    worst = int(np.nanargmax(short))
    grad = np.where(free, lin.A[worst], 0.0)
    dirs = [] if least is None else [np.where(free, least - zeta0, 0.0)]
    dirs += [grad, -grad]  # against it too: past a kink the row can rise the other way
    units: list[np.ndarray] = []
    for d in dirs:
        n = float(np.linalg.norm(d))
        if np.isfinite(n) and n > 0 and all(float(d @ u) < 0.99 * n for u in units):
            units.append(d / n)
    reaches = sorted({*FAR_REACHES, *(m * float(short[worst]) for m in FAR_MULTIPLES)})
    pts = [np.clip(z0 + r * u * D, lower, upper) for r in reaches for u in units if r > 0]
    return np.array(pts) if pts else np.zeros((0, z0.shape[0]))


def _flat_where_modelled_flat(
    g0: np.ndarray, J: np.ndarray, z0: np.ndarray, Z: np.ndarray, G: np.ndarray, tol: float
) -> bool:
    """The rows at the far points ``Z`` along unbounded variables (one variable moved each)
    equal their linear model within ``tol`` times the change the model predicts there, plus
    rounding: along a variable the model calls flat (a row that does not change within the
    probes' unit, such as an input whose real scale is 1e8 without ``input_scale``), any
    change beyond rounding voids a proof. (The affinity test's own tolerance grows with the
    distance times the whole gradient, so a bounded curve far away could pass it.)"""
    if Z.shape[0] == 0:
        return True
    with np.errstate(over="ignore", invalid="ignore"):
        moved = (Z - z0[None, :]) @ J.T  # (P, rows)
        exercised = np.abs(Z - z0[None, :]) @ np.abs(J).T
        pred = g0[None, :] + moved
        err = np.abs(G - pred)
        mag = np.abs(G) + np.abs(g0)[None, :] + np.abs(pred)
        ok = err <= tol * exercised + 1e3 * np.finfo(float).eps * mag
    return bool(np.all(ok | ~np.isfinite(err)))
