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

import enum
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .blocks import ConstraintBlock
from .errors import InfeasibleError, ValidationError, as_vector, known_kwargs
from .solvers import solve_qp
from .systems import DiscreteSystem

__all__ = ["SafetyFilter", "FilterResult", "Status", "StepProblem", "POLICIES"]

POLICIES = ("least-violation", "raise", "nominal-clipped")


class Status(enum.Enum):
    """Outcome of one filter step; ``.message`` reads as a sentence."""

    SOLVED = "solved"
    INFEASIBLE = "infeasible"
    SOLVER_FAILURE = "solver-failure"

    @property
    def message(self) -> str:
        return {
            Status.SOLVED: "solved exactly; every hard constraint holds at u",
            Status.INFEASIBLE: "infeasible: no input satisfies every hard constraint",
            Status.SOLVER_FAILURE: "the solver failed for a reason other than infeasibility",
        }[self]


@dataclass(frozen=True)
class StepProblem:
    """The linearised per-step problem, in the original (unscaled) variables.

    Each row reads ``c + J z >= 0`` around ``z0``; for affine rows this is exact.

    Attributes:
        z0: point of linearisation ``(nz,)``; ``u`` is ``z[:nu]``.
        J: row Jacobians ``(nrows, nz)``.
        c: row offsets ``(nrows,)``, so that ``g(z) ~= c + J z``.
        g0: row values at ``z0``.
        curvature: max normalised second difference per row (0 for affine rows).
        lower, upper: bounds on ``z``.
        weight, target: the cost ``sum weight * (z - target)**2``.
        scale: the variable scaling ``D``.
        row_names, var_names: labels.
    """

    z0: np.ndarray
    J: np.ndarray
    c: np.ndarray
    g0: np.ndarray
    curvature: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    weight: np.ndarray
    target: np.ndarray
    scale: np.ndarray
    row_names: list[str]
    var_names: list[str]


@dataclass(frozen=True)
class FilterResult:
    """The outcome of :meth:`SafetyFilter.solve` for one step.

    Attributes:
        u: the input to apply ``(nu,)`` [input units].
        feasible: ``True`` only if every hard constraint and every bound holds at ``u`` within
            ``tol`` (checked by evaluating the constraints, not read off a solver).
        status: a :class:`Status`.
        policy: what produced ``u``: ``"optimal"``, ``"least-violation"``,
            ``"nominal-clipped"``, or ``"solver-output-clipped"`` after a solver failure.
        z: the full decision vector (``u`` then the extras).
        extras: the extra decision variables by name (CLF slacks ``delta[...]``, adaptive
            ``v``, ``gamma``...).
        delta: the CLF slacks, in order (empty without a CLF).
        constraints: value of every row ``g_j`` at ``z`` by name (``>= 0`` means satisfied).
        violation: ``max_j max(0, -g_j)`` over the rows, in each row's own units.
        input_violation: largest violation of an input bound at ``u``.
        tol: the per-row tolerance the feasibility check used.
        solve_time: wall time of the whole step (prediction, constraints, solve, check) [s].
        iterations: QP solves used.
        diagnosis: readable account of an infeasible or failed step (``None`` when solved).
        aux: each block's auxiliary state at ``k`` (``None`` for stateless blocks).
        aux_next: the auxiliary states at ``k + 1`` under this solution.
        report: named barrier / ψ / V / gain values at ``x_k`` under ``u``.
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
    report: dict[str, float] = field(default_factory=dict)

    @property
    def message(self) -> str:
        text = self.status.message + f" (u from policy {self.policy!r})"
        if not self.diagnosis:
            return text
        return f"{text}. {self.diagnosis[0].upper()}{self.diagnosis[1:]}"


def _scaled_cost(
    weight: np.ndarray, target: np.ndarray, D: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal Hessian and gradient of ``sum w (z - t)^2`` in ``zeta = z / D``.

    Divided by its largest curvature (the minimiser is unchanged): ``2 w D^2`` reaches 1e11 for
    ``|u| ~ 3e5``, where DAQP declares feasible QPs infeasible.
    """
    Hs = 2.0 * weight * D**2
    cost_scale = max(Hs.max(initial=0.0), 1e-300)
    return np.maximum(Hs / cost_scale, 1e-12), -2.0 * weight * D * target / cost_scale


def _normalised_rows(
    g0: np.ndarray, J: np.ndarray, z: np.ndarray, D: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``g0 + J (z' - z) >= 0`` in ``zeta`` as ``A zeta' >= b``, each of unit norm.

    Returns the gradient norms, the mask of rows that depend on the decision variables
    (``live``), and ``A``, ``b`` for the live rows.
    """
    Js = J * D[None, :]
    norms = np.linalg.norm(Js, axis=1)
    live = norms > 1e-13 * np.maximum(1.0, np.abs(g0))
    A = Js[live] / norms[live, None]
    b = (Js[live] @ (z / D) - g0[live]) / norms[live]
    return norms, live, A, b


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
        tol: feasibility tolerance, in scaled-input units: row ``g_j`` counts as satisfied when
            ``g_j >= -tol * ||grad g_j||`` with the gradient taken in scaled variables (so
            ``tol`` is a fraction of the input range), and ``>= -tol`` for rows that do not
            depend on the decision variables.
        input_scale: scaling ``D`` of the inputs; default half the bound range where both
            bounds are finite, else 1. Pass it for unbounded inputs far from unit size.
        max_iter: SQP iteration limit for nonlinear rows (0: skip SQP, solve by SLSQP).
        check_relative_degree: verify each CBF's relative degree on the first solve.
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
        if infeasible not in POLICIES:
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
        self._check_rd = bool(check_relative_degree)
        self._rd_checked = False
        self._batch_checked = False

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
        self._row_slices: list[slice] = []
        r = 0
        for b in self.blocks:
            self._row_slices.append(slice(r, r + len(b.row_names)))
            r += len(b.row_names)
        self.n_rows = r
        self._soft = np.array([f for b in self.blocks for f in b.soft_rows], dtype=bool)
        self.horizon = max([b.horizon for b in self.blocks], default=0)
        self._delta_idx = [i for i, n in enumerate(self.var_names) if n.startswith("delta")]
        self.reset()

    # -- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Restore every block's auxiliary state (adaptive gains) to its initial value."""
        self.aux: tuple[Any, ...] = tuple(b.initial_aux() for b in self.blocks)

    # -- validation -------------------------------------------------------------------------
    def _inputs(self, x: Any, u_nom: Any) -> tuple[np.ndarray, np.ndarray]:
        x = as_vector(x, "x", self.system.nx)
        u_nom = as_vector(u_nom, "u_nom", self.system.nu)
        return x, u_nom

    def check_relative_degree(self, x: Any, k: int = 0) -> None:
        """Check every CBF's declared relative degree against the system at ``x``."""
        x = as_vector(x, "x", self.system.nx)
        scale = self._scales(np.zeros(self.system.nu))[: self.system.nu]
        for b in self.blocks:
            b.check_relative_degree(self.system, x, k, input_scale=scale)
        self._rd_checked = True

    # -- evaluation -------------------------------------------------------------------------
    def _scales(self, u_nom: np.ndarray) -> np.ndarray:
        if self._input_scale is not None:
            su = self._input_scale
        else:
            half = 0.5 * (self.u_max - self.u_min)
            # Unbounded inputs are scaled by 1 (pass input_scale for inputs far from unit size):
            # a scale taken from u_nom would make the tolerance grow with the nominal input.
            su = np.where(np.isfinite(half) & (half > 0), half, 1.0)
        return np.concatenate([su, self._x_scale])

    def _evaluate(
        self,
        x: np.ndarray,
        k: int,
        aux: tuple[Any, ...],
        U: np.ndarray,
        Z: np.ndarray,
        idx: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rows for candidates ``Z`` (``(B, nz)``); ``U[idx[b]]`` is candidate ``b``'s input."""
        xs = self.system.rollout(x, U, k, self.horizon)
        xs_b = xs[:, idx]
        out = np.empty((Z.shape[0], self.n_rows))
        for b, sl, rs, a in zip(self.blocks, self._slices, self._row_slices, aux):
            with np.errstate(invalid="ignore", over="ignore"):
                out[:, rs] = b.rows(xs_b[: b.horizon + 1], Z[:, sl], a)
        return out, xs

    def _rows_at(self, x: np.ndarray, k: int, aux: tuple[Any, ...], z: np.ndarray):
        """Rows at one point, predicted with the system's own ``step`` (not ``step_batch``):
        the check of a returned input uses the plant's reference map."""
        u = z[: self.system.nu]
        xs = np.empty((self.horizon + 1, 1, self.system.nx))
        xs[0, 0] = x
        for i in range(self.horizon):
            xs[i + 1, 0] = self.system.step(xs[i, 0], u, k + i)
        g = np.empty(self.n_rows)
        for b, sl, rs, a in zip(self.blocks, self._slices, self._row_slices, aux):
            with np.errstate(invalid="ignore", over="ignore"):
                g[rs] = b.rows(xs[: b.horizon + 1], z[None, sl], a)[0]
        return g, xs

    def _check_batch_agrees(
        self, x: np.ndarray, k: int, aux: tuple[Any, ...], z: np.ndarray, g_batch: np.ndarray
    ) -> None:
        """Once per filter: the batched prediction must equal the plant's ``step``."""
        g_exact, _ = self._rows_at(x, k, aux, z)
        scale = np.maximum(np.abs(g_exact), np.abs(g_batch))
        bad = np.abs(g_exact - g_batch) > 1e-8 * np.maximum(scale, 1e-300)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise ValidationError(
                f"{self.system.name}: the batched prediction (step_batch / control_affine) gives "
                f"{self.row_names[j]} = {g_batch[j]:.12g} but step gives {g_exact[j]:.12g} at "
                f"x = {x}, u = {z[: self.system.nu]}; step_batch and control_affine must compute "
                "the same map as step"
            )
        self._batch_checked = True

    def _linearise(
        self, x: np.ndarray, k: int, aux: tuple[Any, ...], z0: np.ndarray, h: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Value, Jacobian, second differences at ``z0`` by a central stencil of widths ``h``."""
        nu, nz = self.system.nu, self.nz
        E = np.diag(h)
        Z = np.vstack([z0, z0 + E, z0 - E])
        U = np.vstack([z0[:nu], z0[:nu] + E[:nu, :nu], z0[:nu] - E[:nu, :nu]])
        idx = np.zeros(Z.shape[0], dtype=int)
        idx[1 : 1 + nu] = np.arange(1, 1 + nu)
        idx[1 + nz : 1 + nz + nu] = np.arange(1 + nu, 1 + 2 * nu)
        G, xs = self._evaluate(x, k, aux, U, Z, idx)
        g0, gp, gm = G[0], G[1 : 1 + nz], G[1 + nz :]
        J = ((gp - gm) / (2.0 * h)[:, None]).T
        second = (gp + gm - 2.0 * g0[None, :]).T  # (nrows, nz), in row units
        return g0, J, second, xs

    # -- the problem ------------------------------------------------------------------------
    def _setup(self, x: np.ndarray, u_nom: np.ndarray):
        nu = self.system.nu
        lower = np.concatenate([self.u_min, self._x_lower])
        upper = np.concatenate([self.u_max, self._x_upper])
        weight = np.concatenate([np.full(nu, self.input_weight), self._x_weight])
        target = np.concatenate([u_nom, self._x_target])
        z0 = np.clip(target, lower, upper)
        D = self._scales(u_nom)
        return lower, upper, weight, target, z0, D

    def build(
        self, x: Any, u_nom: Any, k: int = 0, *, aux: tuple[Any, ...] | None = None
    ) -> StepProblem:
        """The linearised per-step problem at ``(x, u_nom)``, for inspection (see :class:`StepProblem`)."""
        x, u_nom = self._inputs(x, u_nom)
        aux = self.aux if aux is None else aux
        lower, upper, weight, target, z0, D = self._setup(x, u_nom)
        g0, J, second, _ = self._linearise(x, k, aux, z0, D)
        norms = np.linalg.norm(J * D[None, :], axis=1)
        curv = np.max(np.abs(second), axis=1, initial=0.0) / np.maximum(norms, 1e-300)
        return StepProblem(
            z0=z0, J=J, c=g0 - J @ z0, g0=g0, curvature=curv, lower=lower, upper=upper,
            weight=weight, target=target, scale=D, row_names=list(self.row_names),
            var_names=list(self.var_names),
        )  # fmt: skip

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
            k: the time step (passed to a time-varying system).
            aux: the blocks' auxiliary states (default: the filter's current ones).
            commit: advance the filter's auxiliary states to ``aux_next`` (default ``True``).

        Returns:
            A :class:`FilterResult`. Under the ``"raise"`` policy an infeasible step raises
            :class:`InfeasibleError` carrying that result instead.
        """
        t0 = time.perf_counter()
        x, u_nom = self._inputs(x, u_nom)
        if self._check_rd and not self._rd_checked:
            self.check_relative_degree(x, k)
        if aux is None:
            aux = self.aux
        else:
            aux = tuple(aux)
            if len(aux) != len(self.blocks):
                raise ValidationError(
                    f"aux has {len(aux)} entries, expected {len(self.blocks)} (one per block, "
                    f"in the order {[b.name for b in self.blocks]}; use filter.aux as a template)"
                )
        nu = self.system.nu
        lower, upper, weight, target, z0, D = self._setup(x, u_nom)
        Hs, fs = _scaled_cost(weight, target, D)
        lbs, ubs = lower / D, upper / D

        iterations = 0
        z = z0.copy()
        h = D.copy()
        status = Status.SOLVED
        policy = "optimal"
        diagnosis: str | None = None
        lam_rows: np.ndarray | None = None
        norms: np.ndarray | None = None
        converged = False
        curvature_known = False
        row_curved = np.zeros(self.n_rows, dtype=bool)
        var_curved = np.zeros(self.nz, dtype=bool)
        qp_infeasible = False
        stalled = False
        evaluated: tuple[np.ndarray, np.ndarray] | None = None
        for it in range(self.max_iter):
            g0, J, second, _ = self._linearise(x, k, aux, z, h)
            if not np.isfinite(g0).all():
                bad = [self.row_names[i] for i in np.flatnonzero(~np.isfinite(g0))]
                raise ValidationError(
                    f"constraint rows {bad} are not finite at x = {x}, u = {z[:nu]} (k = {k}); "
                    "check the barrier / Lyapunov functions and the system step"
                )
            if not self._batch_checked:
                self._check_batch_agrees(x, k, aux, z, g0)
            if not (np.isfinite(J).all() and np.isfinite(second).all()):
                h = h * 1e-3  # the wide stencil left the domain; narrow it
                continue
            norms, live, A, b = _normalised_rows(g0, J, z, D)
            dead_bad = ~live & (g0 < -self.tol)
            b = b + 0.1 * self.tol
            if not curvature_known:  # first pass with finite differences (normally it == 0)
                curvature_known = True
                # Curvature seen by the wide stencil (one scaled unit): second differences above
                # rounding level. Affine rows show none.
                noise = (
                    64
                    * np.finfo(float).eps
                    * (np.abs(g0) + np.abs(second).max(axis=1, initial=0.0))
                )
                curved = np.abs(second) > (1e-9 * norms + noise)[:, None]
                row_curved = curved.any(axis=1)
                var_curved = curved.any(axis=0)
            Hq = np.diag(Hs)
            if it > 0 and lam_rows is not None:
                Hq = Hq + self._lagrangian_curvature(x, k, aux, z, D, lam_rows, var_curved)
            # Quadratic model of the Lagrangian around zeta = z / D: its gradient at zeta is the
            # true cost gradient and its Hessian is Hq (= diag(Hs) on the first, affine pass).
            sol = solve_qp(Hq, fs + (np.diag(Hs) - Hq) @ (z / D), A, b, lbs, ubs)
            iterations += 1
            if dead_bad.any() or (sol.status == "infeasible" and not row_curved[live].any()):
                status = Status.INFEASIBLE
                break
            if sol.status == "infeasible":
                # The linearisation of curved rows is not a proof of infeasibility, but the
                # affine rows alone are: check them first, then let the NLP search the true rows.
                flat = ~row_curved[live]
                only_affine = solve_qp(np.diag(Hs), fs, A[flat], b[flat], lbs, ubs)
                iterations += 1
                if only_affine.status == "infeasible":
                    status = Status.INFEASIBLE
                else:
                    qp_infeasible = True
                break
            if sol.status != "optimal":
                status = Status.SOLVER_FAILURE
                diagnosis = f"{sol.message} while solving the step's QP"
                break
            z_new = sol.z * D
            lam_rows = np.zeros(self.n_rows)
            lam_rows[live] = np.abs(sol.lam[self.nz :]) / norms[live]
            g_true, xs_new = self._rows_at(x, k, aux, z_new)
            g_pred = g0 + J @ (z_new - z)
            scale_rows = np.where(live, norms, 1.0)
            lin_err = np.abs(g_true - g_pred) / scale_rows
            step = np.max(np.abs((z_new - z) / D), initial=0.0)
            z = z_new
            # Converged: affine rows predicted exactly, or (curved rows) an SQP step below the
            # 1e-8 scaled resolution the finite-difference Jacobians support.
            if np.all(lin_err <= 1e-9) and (not row_curved.any() or step <= 1e-8):
                converged = True
                evaluated = (g_true, xs_new)
                break
            stalled = bool(np.all(lin_err <= 1e-9) and step <= 1e-7)
            h = D * 1e-5  # refine: narrow stencil for the nonlinear iterations
        if status is Status.SOLVED and not converged and stalled and not qp_infeasible:
            # max_iter reached with steps at the noise floor of the finite-difference Jacobians
            # (~1e-9 scaled): accept, rather than restart SLSQP at the optimum (it then fails
            # its line search and the step was flagged a solver failure).
            converged = True
        if status is Status.SOLVED and not converged:
            z, ok, msg = self._fallback_nlp(x, k, aux, z, lower, upper, weight, target, D)
            iterations += 1
            if not ok and qp_infeasible:
                status = Status.INFEASIBLE
            elif not ok:
                status = Status.SOLVER_FAILURE
                diagnosis = msg
        if status is Status.INFEASIBLE:
            z, policy, diagnosis = self._infeasible(
                x, k, aux, z0, u_nom, lower, upper, weight, target, D
            )
        elif status is Status.SOLVER_FAILURE:
            policy = "solver-output-clipped"  # never feasible; clipped to the bounds

        if not converged or policy != "optimal" or np.any((z < lower) | (z > upper)):
            # the returned point is not the one whose rows were evaluated last
            norms, evaluated = None, None
        result = self._finish(
            x, k, aux, z, status, policy, diagnosis, iterations, lower, upper, D, t0, norms,
            evaluated,
        )  # fmt: skip
        if commit:
            self.aux = result.aux_next
        if not result.feasible and self.policy == "raise":
            raise InfeasibleError(result.message, result)
        return result

    # -- SQP helpers ------------------------------------------------------------------------
    def _lagrangian_curvature(self, x, k, aux, z, D, lam, curved) -> np.ndarray:
        """``-sum_j lam_j Hess g_j`` in scaled variables, made positive semidefinite.

        Only the Hessian columns of the ``curved`` variables (those whose second differences
        did not vanish) are computed, by differencing the rows' Jacobians.
        """
        nz = self.nz
        active = np.flatnonzero(lam > 0)
        Hc = np.zeros((nz, nz))
        C = np.flatnonzero(curved)
        if active.size == 0 or C.size == 0:
            return Hc
        eps = 1e-4
        cols = {}
        for i in C:
            e = np.zeros(nz)
            e[i] = eps * D[i]
            _, Jp, _, _ = self._linearise(x, k, aux, z + e, D * 1e-5)
            _, Jm, _, _ = self._linearise(x, k, aux, z - e, D * 1e-5)
            cols[i] = (Jp - Jm) / (2 * eps) * D[None, :]  # d/dzeta_i of grad_zeta g, (rows, nz)
        for j in active:
            M = np.zeros((nz, nz))
            for i in C:
                M[i] = cols[i][j]
            Hj = M + M.T
            Hj[np.ix_(C, C)] *= 0.5
            Hc -= lam[j] * Hj
        w, V = np.linalg.eigh(Hc)
        return (V * np.maximum(w, 0.0)) @ V.T

    def _fallback_nlp(self, x, k, aux, z, lower, upper, weight, target, D):
        from scipy.optimize import minimize

        def cost(zeta):
            zz = zeta * D
            return float(np.sum(weight * (zz - target) ** 2))

        def cons(zeta):
            return self._rows_at(x, k, aux, zeta * D)[0]

        bounds = [
            (None if not np.isfinite(lo) else lo / d, None if not np.isfinite(hi) else hi / d)
            for lo, hi, d in zip(lower, upper, D)
        ]
        res = minimize(
            cost, z / D, method="SLSQP", bounds=bounds,
            constraints=[{"type": "ineq", "fun": cons}], options={"ftol": 1e-14, "maxiter": 500},
        )  # fmt: skip
        return res.x * D, bool(res.success), f"SQP did not converge; SLSQP fallback: {res.message}"

    # -- infeasibility ----------------------------------------------------------------------
    def _infeasible(self, x, k, aux, z0, u_nom, lower, upper, weight, target, D):
        # one linearisation at z0 serves the least-violation problem and the diagnosis
        g0, J, _, _ = self._linearise(x, k, aux, z0, D)
        if self.policy == "nominal-clipped":
            z = z0.copy()
            text = self._diagnose(g0, J, z0, lower, upper, D)
            return (
                z,
                "nominal-clipped",
                f"{text}. At u_nom clipped: {self._describe(x, k, aux, z, lower, upper)}",
            )
        # Least violation: phase 1 minimises the (normalised) violation with bounds hard,
        # phase 2 the cost with the violation fixed at its minimum.
        _, live, A, b = _normalised_rows(g0, J, z0, D)
        nl = A.shape[0]
        nz = self.nz
        lbs, ubs = lower / D, upper / D
        soft = self._soft[live]

        def phase1(soft_mask: np.ndarray):
            # variables (zeta, s); rows A zeta + s >= b with s >= 0 on soft rows, s = 0 on hard
            H1 = np.zeros((nz + nl, nz + nl))
            H1[:nz, :nz] = 1e-8 * np.eye(nz)
            H1[nz:, nz:] = 2.0 * np.eye(nl)
            f1 = np.concatenate([-1e-8 * z0 / D, np.zeros(nl)])
            A1 = np.hstack([A, np.eye(nl)])
            s_hi = np.where(soft_mask, np.inf, 0.0)
            return solve_qp(
                H1, f1, A1, b, np.concatenate([lbs, np.zeros(nl)]), np.concatenate([ubs, s_hi])
            )

        sol1 = phase1(soft)
        if sol1.status != "optimal" and not soft.all():
            soft = np.ones(nl, dtype=bool)  # the hard rows conflict too: soften all
            sol1 = phase1(soft)
        if sol1.status != "optimal":
            z = np.clip(z0, lower, upper)
            return (
                z,
                "nominal-clipped",
                (
                    f"least-violation problem failed ({sol1.message}); returned u_nom clipped. "
                    + self._diagnose(g0, J, z0, lower, upper, D)
                ),
            )
        s = sol1.z[nz:]
        Hs, fs = _scaled_cost(weight, target, D)
        # soft rows relaxed by their least violation; hard rows kept with the usual margin
        rhs = np.where(soft, b - s - 1e-12 * (1 + np.abs(b)), b + 0.1 * self.tol)
        sol2 = solve_qp(np.diag(Hs), fs, A, rhs, lbs, ubs)
        zeta = sol2.z if sol2.status == "optimal" else sol1.z[:nz]
        z = np.clip(zeta * D, lower, upper)
        text = self._diagnose(g0, J, z0, lower, upper, D)
        return (
            z,
            "least-violation",
            f"{text}. Least violation achievable: {self._describe(x, k, aux, z, lower, upper)}",
        )

    def _describe(self, x, k, aux, z, lower, upper) -> str:
        """Violated rows and variables at their bounds at the point ``z``."""
        g, _ = self._rows_at(x, k, aux, z)
        bad = [f"{self.row_names[j]} = {g[j]:.3g}" for j in np.flatnonzero(g < 0)]
        at = [
            f"{n} = {'min' if z[i] <= lower[i] else 'max'} ({z[i]:.6g})"
            for i, n in enumerate(self.var_names)
            if z[i] <= lower[i] or z[i] >= upper[i]
        ]
        out = ", ".join(bad) if bad else "no row violated"
        return out + (f", with {', '.join(at)} at their bounds" if at else "")

    def _diagnose(self, g0, J, z0, lower, upper, D) -> str:
        """Which rows conflict with the bounds, each on its own and how far.

        ``g0``, ``J``: the rows and their Jacobian linearised at ``z0``.
        """
        c = g0 - J @ z0
        parts = []
        nu = self.system.nu
        for j, name in enumerate(self.row_names):
            a = J[j]
            if np.all(np.abs(a * D) <= 1e-13 * max(1.0, abs(g0[j]))):
                if g0[j] < -self.tol:
                    parts.append(
                        f"{name} = {g0[j]:.6g} < 0 does not depend on the decision variables "
                        "(decided without the solver)"
                    )
                continue
            # best value of c + a z over the box
            # (a variable the row does not read contributes 0, even with an infinite bound)
            with np.errstate(invalid="ignore"):
                best = c[j] + np.sum(np.where(a > 0, a * upper, np.where(a < 0, a * lower, 0.0)))
            if not np.isfinite(best):
                continue
            if best < -self.tol * np.linalg.norm(a * D):
                nzc = np.flatnonzero(np.abs(a * D) > 1e-9 * np.max(np.abs(a * D)))
                if nzc.size == 1 and nzc[0] < nu:
                    i = int(nzc[0])
                    need = -c[j] / a[i]
                    rel, bound, bname = (
                        (">=", upper[i], "max") if a[i] > 0 else ("<=", lower[i], "min")
                    )
                    parts.append(
                        f"{name} needs u{i + 1} {rel} {need:.6g} but u{i + 1}_{bname} = {bound:.6g}"
                    )
                else:
                    parts.append(
                        f"{name} cannot be satisfied within the bounds: its best value there is "
                        f"{best:.6g} < 0"
                    )
        if not parts:
            parts.append("no row alone is unsatisfiable within the bounds: they conflict jointly")
        return "; ".join(parts)

    # -- result -----------------------------------------------------------------------------
    def _finish(
        self, x, k, aux, z, status, policy, diagnosis, iterations, lower, upper, D, t0, norms,
        evaluated=None,
    ):  # fmt: skip
        nu = self.system.nu
        z = np.clip(z, lower, upper)
        # rows at the returned point: reuse the evaluation of the convergence check when it
        # was made at this very point
        g, xs = evaluated if evaluated is not None else self._rows_at(x, k, aux, z)
        # per-row tolerance: tol * ||grad|| in scaled variables (tol for constant rows)
        if norms is None:
            # a local gradient: a narrow stencil (a wide one misjudges curved rows)
            _, J, _, _ = self._linearise(x, k, aux, z, D * 1e-5)
            norms = np.linalg.norm(J * D[None, :], axis=1)
        tol = self.tol * np.where(norms > 1e-13, norms, 1.0)
        tol = np.where(np.isfinite(tol), tol, self.tol)
        viol = np.maximum(0.0, -g)
        u = z[:nu]
        in_viol = float(
            max(np.max(self.u_min - u, initial=0.0), np.max(u - self.u_max, initial=0.0))
        )
        x_viol = np.concatenate([lower[nu:] - z[nu:], z[nu:] - upper[nu:]])
        feasible = bool(
            np.isfinite(g).all()
            and np.all(g >= -tol)
            and in_viol <= 0.0
            and np.max(x_viol, initial=0.0) <= 0.0
        )
        if status is Status.SOLVED and not feasible:
            status = Status.INFEASIBLE
            diagnosis = "the solution failed the final check: " + ", ".join(
                f"{self.row_names[j]} = {g[j]:.3g}" for j in np.flatnonzero(g < -tol)
            )
        if not feasible and status is Status.SOLVED:
            status = Status.INFEASIBLE
        if status is not Status.SOLVED:
            feasible = False
        xs_u = xs[:, :1]
        report: dict[str, float] = {}
        for b, a in zip(self.blocks, aux):
            report.update(b.report(xs_u, a))
        aux_next = tuple(b.next_aux(a, z[sl]) for b, sl, a in zip(self.blocks, self._slices, aux))
        return FilterResult(
            u=u.copy(),
            feasible=feasible,
            status=status,
            policy=policy,
            z=z.copy(),
            extras={n: float(v) for n, v in zip(self.var_names[nu:], z[nu:])},
            delta=z[self._delta_idx].copy(),
            constraints={n: float(v) for n, v in zip(self.row_names, g)},
            violation=float(np.max(viol, initial=0.0)),
            input_violation=in_viol,
            tol=tol,
            solve_time=time.perf_counter() - t0,
            iterations=iterations,
            diagnosis=diagnosis,
            aux=aux,
            aux_next=aux_next,
            report=report,
        )

    def __repr__(self) -> str:
        return (
            f"SafetyFilter({self.system!r}, blocks={[b.name for b in self.blocks]}, "
            f"policy={self.policy!r})"
        )
