"""The numbers that decide a filter step, in one place, each relative to what it compares.

Every threshold is a fraction of the quantity it is compared with: tolerances are fractions of
the scaled input range times a row's own local gradient, so multiplying a barrier, a state or an
input by a positive constant changes neither the returned input nor the verdict.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ValidationError

__all__ = ["FilterOptions"]


@dataclass(frozen=True)
class FilterOptions:
    """Tolerances, stencils and search limits of :class:`dtcbf.SafetyFilter`.

    Attributes:
        tol: feasibility tolerance as a fraction of the scaled input (1 = the input's half
            range). Row ``g_j`` holds at ``z`` when ``g_j(z) >= -(tol * ||grad g_j(z)|| + r_j)``,
            with the *local* gradient (a tangent, see ``grad_step``) in scaled variables and
            ``r_j`` the rounding level of ``g_j`` (``64 eps`` times the largest ``|g_j|`` of the
            tangent stencil, plus its rounding noise measured over a few ulps: a kink does not
            widen it). A row that does not depend on ``z`` must be ``>= -r_j``.
        margin: the back-off: the QPs (the exact QP of affine rows, every SQP step, the least
            violation's final QP) keep every row ``margin * tol`` (scaled) inside its
            boundary, and fall back to the boundary, then to the rows relaxed by ``tol``, only
            where that admits no point. It exceeds the check's ``tol`` and SQP's stopping
            step (``tol`` scaled), so a feasible verdict's rows are ``>= 0`` up to their
            rounding level ``r_j`` whenever the rows tightened by ``margin * tol`` admit a
            point; otherwise (a feasible set thinner than that) they are only within the
            check's tolerance. At most 100.
        grad_step: half-width of the tangent stencil (central differences) in scaled units.
        hess_step: half-width of the stencil of the rows' Hessians used by SQP.
        affine_tol: a row is *affine* when, at every probe point (the wide stencil, random
            points in the input box and their midpoints), its value equals the linear model
            within ``affine_tol * ||grad|| * distance`` plus rounding.
        max_iter: SQP iterations from one starting point.
        max_starts: starting points of the search for nonlinear rows (clipped nominal first,
            then the least-violation point, the box centre, corners nearest the nominal,
            points far along the inputs no box confines, and the best of 256 sampled points).
        search_qps: the search's budget, in QPs (the SQP subproblems it solves, its share of
            ``result.iterations``) over all its starts in one step: no new start begins once
            the starts so far used this many (the first start always runs; a start that has
            begun runs to its end). This budget, not the machine's speed, decides where a
            search stops, so a step's result does not depend on the load. The default is above
            what the default 12 starts of ``max_iter = 50`` iterations use before the last one
            (an unsuccessful start solves at most 3 QPs per iteration), so at the defaults
            ``max_starts`` decides; it bounds the work when ``max_starts`` is raised.
            ``result.search_budget_hit`` and the diagnosis ("QP budget of N used up") say
            when it cut the search.
        search_time: a wall-clock safety net [s], not a budget: it only guards against a
            runaway user function (a step or barrier that takes seconds per call). It is
            counted from the end of the first start (which always runs, a one-time
            compilation of the SQP included) and checked before each later start; when it
            cuts the search, ``result.search_budget_hit`` is set and the diagnosis says
            "the wall-clock safety net ... this result depends on the machine's speed". With
            functions of ordinary cost it never acts: ``search_qps`` decides. ``math.inf``
            switches it off.
        probes: random points of the affinity test (each also probed at its midpoint).
        seed: seed of the random probes and starts (a filter step is deterministic).
        first_pass: on the compiled engine, decide the steps it can in the compiled first pass
            (:mod:`dtcbf.filter.fast_path`; the same arithmetic as the Python path, so the same
            ``u`` bit for bit). ``False`` runs every step on the Python path (to compare the
            two; slower). :attr:`dtcbf.SafetyFilter.paths` counts the steps each path decided.
        derivatives: how the host engine takes the rows' tangents: ``"auto"`` (exact, by
            forward-mode differentiation along the rollout, where the system gives its
            Jacobians and every barrier its gradient: :mod:`dtcbf.engines.derivatives`; else
            the stencil) or ``"stencil"`` (central differences, ``grad_step`` wide, always).
            The compiled engine takes stencils.
    """

    tol: float = 1e-9
    margin: float = 2.0
    grad_step: float = 1e-6
    hess_step: float = 1e-4
    affine_tol: float = 1e-9
    max_iter: int = 50
    max_starts: int = 12
    search_qps: int = 2000
    search_time: float = 10.0
    probes: int = 2
    seed: int = 0
    first_pass: bool = True
    derivatives: str = "auto"

    def __post_init__(self) -> None:
        for name in ("tol", "margin", "grad_step", "hess_step", "affine_tol", "search_time"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ValidationError(f"{name} must be a number, got {v!r}")
            try:
                f = float(v)
            except OverflowError:
                f = float("inf")
            off = name == "search_time" and f == np.inf  # the safety net switched off
            if not (off or (np.isfinite(f) and f > 0)):
                fix = " (or math.inf: no wall-clock cap)" if name == "search_time" else ""
                raise ValidationError(f"{name} = {v!r}; it must be a finite number > 0{fix}")
            object.__setattr__(self, name, f)
        if self.margin > 100:
            raise ValidationError(
                f"margin = {self.margin!r}; it must lie in (0, 100] (a back-off of margin * tol "
                "scaled units: beyond 100 tol it moves the optimum visibly)"
            )
        limits = (
            ("max_iter", 0, 10**6), ("max_starts", 1, 10**4), ("search_qps", 1, 10**9),
            ("probes", 1, 10**3), ("seed", 0, 2**63 - 1),
        )  # fmt: skip
        for name, low, high in limits:
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not low <= v <= high:
                raise ValidationError(f"{name} = {v!r}; it must be an integer in [{low}, {high}]")
            object.__setattr__(self, name, int(v))
        if not isinstance(self.first_pass, (bool, np.bool_)):
            raise ValidationError(f"first_pass = {self.first_pass!r}; it must be True or False")
        object.__setattr__(self, "first_pass", bool(self.first_pass))
        if not isinstance(self.derivatives, str) or self.derivatives not in ("auto", "stencil"):
            raise ValidationError(
                f"derivatives = {self.derivatives!r}; choose 'auto' (exact where the system and "
                "barriers give them) or 'stencil' (central differences)"
            )
