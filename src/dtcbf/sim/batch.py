"""Many closed loops advanced together: the compiled engine over a batch of scenarios.

:func:`simulate_batch` runs the closed loop of :func:`~dtcbf.simulate` for many scenarios at
once -- each its own filter (gains, bounds, masses: any numbers), initial state and nominal
controller -- and returns the trajectories :func:`~dtcbf.simulate` would. Scenarios whose filters
share a structure (one rows kernel: the same system, blocks and options up to their numbers)
are advanced by one compiled call per step (:func:`dtcbf.engines.compiled.first_pass.batch_step`): the first pass of
each scenario's step -- probe, exact QP (DAQP, called from compiled code), check -- and its
next state, without Python in between. A step the first pass does not decide (a curved row
SQP did not settle, a point that failed the check, an infeasible step) is finished by that
scenario's filter on its Python path, exactly as in a single run, and the plant is then
stepped by the system's own ``step``.

What is the same as a single run: the verdicts (feasible only where every hard constraint
was verified at the returned input, infeasible only where proven), the inputs and the states
up to rounding -- the plant of a decided step is the kernel's prediction of the system's step
at the returned input (compiled arithmetic), not the host's ``system.step``: the two agree to
rounding (the tests compare whole runs: the same ``u`` to 1e-9 relative). What is not
recorded: the blocks' ``report`` values (``Trajectory.values`` holds ``input_violation``
only); a step's ``solve_time`` is the batch call's time shared equally among its scenarios.

Scenarios that cannot be batched -- a filter on the host engine, adaptive (stateful) blocks,
DAQP's C entry unavailable -- run one at a time through :func:`~dtcbf.simulate`, with the
same results; ``Trajectory.meta["batched"]`` says which way each ran.

A nominal controller is called once per step for all scenarios when the scenarios' nominals
share a type with a ``stack(nominals)`` class method returning ``fn(k, X) -> U`` (``X``
``(S, nx)``, ``U`` ``(S, nu)``; e.g. :class:`dtcbf.experiments.arm.PDNominal`); any other
callable ``(k, x) -> u`` is called scenario by scenario.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..constraints.barriers import Barrier
from ..errors import DTCBFError, ShapeError, ValidationError
from ..filter.safety_filter import SafetyFilter
from .simulation import (
    SimulationInterrupted,
    Trajectory,
    barriers_of,
    build_trajectory,
    check_memory,
    nominal_input,
    recorded_barriers,
    simulate,
)

__all__ = ["simulate_batch", "BatchInterrupted"]


class BatchInterrupted(SimulationInterrupted):
    """Ctrl-C during :func:`simulate_batch`; ``trajectories`` holds every scenario's steps
    computed so far (``trajectory`` the first one's)."""

    def __init__(self, trajectories: list[Trajectory]):
        super().__init__(trajectories[0] if trajectories else None)  # type: ignore[arg-type]
        self.trajectories = trajectories


def _nominals(nominal: Any, S: int) -> list[Callable[..., Any]]:
    if callable(nominal):
        return [nominal] * S
    try:
        items = list(nominal)
    except TypeError:
        items = None
    if items is None or len(items) != S or not all(callable(n) for n in items):
        raise ValidationError(
            f"nominal = {nominal!r}; give one callable (k, x) -> u_nom for every scenario, or "
            f"a sequence of {S} such callables (one per filter)"
        )
    return items


def _stacked(nominals: list[Callable[..., Any]]) -> Callable[[int, np.ndarray], Any] | None:
    """The scenarios' nominals as one call ``fn(k, X) -> U``, when their common type offers
    ``stack``; else ``None``."""
    kinds = {type(n) for n in nominals}
    if len(kinds) != 1:
        return None
    kind = next(iter(kinds))
    stack = getattr(kind, "stack", None)
    if not callable(stack):
        return None
    # a subclass that redefines __call__ without its own stack is called one by one
    owner = next(c for c in kind.__mro__ if "stack" in c.__dict__)
    caller = next((c for c in kind.__mro__ if "__call__" in c.__dict__), None)
    return stack(nominals) if caller is owner else None


def simulate_batch(
    filters: Sequence[SafetyFilter],
    x0: Any,
    *,
    steps: int,
    nominal: Any,
    barriers: Sequence[Barrier] | None = None,
    meta: dict[str, Any] | None = None,
) -> list[Trajectory]:
    """Simulate the closed loop of each filter (module docstring): one trajectory each.

    Args:
        filters: the scenarios' safety filters (each simulated on its own ``system``); one
            filter object may not appear twice (a filter holds its scenario's state).
        x0: the initial states, ``(S, nx)``.
        steps: number of steps ``N`` of every run.
        nominal: ``(k, x_k) -> u_nom_k`` for every scenario, or a sequence of ``S`` of them.
        barriers: barriers to record in every run (default: each filter's CBF barriers).
        meta: description stored with every trajectory (with ``batched`` and ``scenario``).

    Raises:
        ValidationError: a bad argument (named), before any step.
        DTCBFError: raised by a step (e.g. the ``"raise"`` policy); its ``trajectories``
            attribute holds every scenario's partial run.
        BatchInterrupted: Ctrl-C, with the partial runs.
    """
    X0 = _checked_filters_and_states(filters, steps, x0)
    S, N = len(filters), int(steps)
    nominals = _nominals(nominal, S)
    bars = recorded_barriers(barriers) if barriers is not None else None
    if meta is not None and not isinstance(meta, dict):
        raise ValidationError(f"meta must be a dict or None, got {type(meta).__name__}")
    groups, single = _prepared(filters, X0)
    out: list[Trajectory | None] = [None] * S
    base = dict(meta or {})
    try:
        for members in groups.values():
            _run_group(members, filters, X0, nominals, N, bars, base, out)
        for s in single:
            _run_single(s, filters[s], X0[s], nominals[s], N, bars, base, out)
    except DTCBFError as exc:
        exc.trajectories = _partial_runs(out)  # type: ignore[attr-defined]
        raise
    return [t for t in out if t is not None]


def _checked_filters_and_states(filters: Any, steps: Any, x0: Any) -> np.ndarray:
    """:func:`simulate_batch`'s ``filters``, ``steps`` and ``x0`` checked (in that order); the
    initial states ``(S, nx)``."""
    if isinstance(filters, SafetyFilter) or not isinstance(filters, Sequence):
        raise ValidationError(
            f"filters = {filters!r}; give a sequence of dtcbf.SafetyFilter, one per scenario"
        )
    S = len(filters)
    if S == 0:
        raise ValidationError("filters is empty; give at least one dtcbf.SafetyFilter")
    for i, f in enumerate(filters):
        if not isinstance(f, SafetyFilter):
            raise ValidationError(f"filters[{i}] is a {type(f).__name__}, not a dtcbf.SafetyFilter")
    if len({id(f) for f in filters}) != S:
        raise ValidationError(
            "filters holds one SafetyFilter object more than once; a filter is one scenario's "
            "(build one per scenario, e.g. with copy.deepcopy)"
        )
    if not isinstance(steps, (int, np.integer)) or isinstance(steps, bool) or steps < 0:
        raise ValidationError(f"steps = {steps!r}; it must be a non-negative integer")
    nx = filters[0].system.nx
    try:
        X0 = np.array(x0, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"x0 cannot be read as an (S, nx) array of numbers: {exc}") from None
    if X0.shape != (S, nx):
        raise ShapeError(f"x0 has shape {X0.shape}, expected ({S}, {nx}): one state per filter")
    if not np.all(np.isfinite(X0)):
        s = int(np.flatnonzero(~np.isfinite(X0).all(axis=1))[0])
        raise ValidationError(f"x0[{s}] = {X0[s]} is not finite; give finite initial states")
    return X0


def _prepared(
    filters: Sequence[SafetyFilter], X0: np.ndarray
) -> tuple[dict[Any, list[tuple[int, dict[str, Any]]]], list[int]]:
    """Each filter reset and prepared at its initial state, then sorted: the groups of
    scenarios that share a structure (``{structure: [(scenario, its data)]}``) and the
    scenarios run one at a time."""
    nx = filters[0].system.nx
    groups: dict[Any, list[tuple[int, dict[str, Any]]]] = {}
    single: list[int] = []
    for s, f in enumerate(filters):
        if f.system.nx != nx:
            raise ShapeError(
                f"filters[{s}]'s system has nx = {f.system.nx}, filters[0]'s {nx}: x0 is one "
                "(S, nx) array, so every scenario's state has the same size"
            )
        f.reset()
        with contextlib.suppress(DTCBFError):  # the run's first step reports any error itself
            f.prepare(X0[s])
        spec = f.batch_spec()
        if isinstance(spec, str):
            single.append(s)
        else:
            groups.setdefault(spec[0], []).append((s, spec[1]))
    return groups, single


def _partial_runs(out: list[Trajectory | None]) -> list[Trajectory]:
    return [t for t in out if t is not None]


def _run_group(
    members: list[tuple[int, dict[str, Any]]], filters: Sequence[SafetyFilter], X0: np.ndarray,
    nominals: list[Callable[..., Any]], N: int, bars: list[Barrier] | None,
    base: dict[str, Any], out: list[Trajectory | None],
) -> None:  # fmt: skip
    """Advance one group's scenarios together; their runs (partial if stopped) into ``out``."""
    idx = [s for s, _ in members]
    group = _Group(
        [filters[s] for s in idx], X0[idx], [d for _, d in members],
        [nominals[s] for s in idx], N, bars,
    )  # fmt: skip
    cause: BaseException | None = None
    try:
        runs = group.run()
    except _GroupStopped as stop:
        runs, cause = stop.runs, stop.cause
    for s, tr in zip(idx, runs):
        tr.meta.update(base, batched=True, scenario=s)
        out[s] = tr
    if isinstance(cause, KeyboardInterrupt):
        raise BatchInterrupted(_partial_runs(out)) from cause
    if cause is not None:  # raised as it was, with its own cause (outside the handler)
        raise cause


def _run_single(
    s: int, f: SafetyFilter, x0: np.ndarray, nominal: Callable[..., Any], N: int,
    bars: list[Barrier] | None, base: dict[str, Any], out: list[Trajectory | None],
) -> None:  # fmt: skip
    """Scenario ``s`` run alone by :func:`~dtcbf.simulate`; its run (partial if stopped) into
    ``out``."""
    try:
        out[s] = simulate(
            f.system, f, x0, steps=N, nominal=nominal, barriers=bars,
            meta=dict(base, batched=False, scenario=s),
        )  # fmt: skip
    except SimulationInterrupted as exc:
        out[s] = exc.trajectory
        raise BatchInterrupted(_partial_runs(out)) from exc
    except DTCBFError as exc:
        out[s] = getattr(exc, "trajectory", None)
        raise


class _GroupStopped(Exception):
    """A group's run stopped (``cause``: the interrupt or the step's error) with its partial
    runs."""

    def __init__(self, runs: list[Trajectory], cause: BaseException):
        super().__init__(str(cause))
        self.runs, self.cause = runs, cause


class _Group:
    """The scenarios of one structure, advanced together."""

    def __init__(
        self,
        filters: list[SafetyFilter],
        X0: np.ndarray,
        data: list[dict[str, Any]],
        nominals: list[Callable[..., Any]],
        N: int,
        bars: list[Barrier] | None,
    ) -> None:
        self.filters, self.N, self.nominals = filters, N, nominals
        self.batched_nominal = _stacked(nominals)
        f0 = filters[0]
        self.S, self.nx, self.nu = len(filters), f0.system.nx, f0.system.nu
        self.shared = data[0]["shared"]
        self.rows = data[0]["rows"]
        self.stack = {
            name: np.ascontiguousarray(np.stack([d[name] for d in data]))
            for name in ("AUX", "P", "XT", "LO", "UP", "FLO", "FUP", "D", "CR", "H", "R", "Hs")
        }
        self.bars = [bars if bars is not None else barriers_of(f) for f in filters]
        for f, b in zip(filters, self.bars):
            check_memory(N, self.nx, self.nu, f, len(b))
            for bar in b:
                bar.check_state_size(
                    self.nx, f"a barrier recorded by simulate_batch, system {f.system.name!r}"
                )
        self.X = np.full((N + 1, self.S, self.nx), np.nan)
        self.X[0] = X0

    def _nominal(self, k: int, X: np.ndarray) -> np.ndarray:
        S, nu = self.S, self.nu
        if self.batched_nominal is not None:
            U = np.asarray(self.batched_nominal(k, X), dtype=float)
            if U.shape != (S, nu):
                raise ShapeError(
                    f"the stacked nominal returned shape {U.shape} at k={k}, expected ({S}, {nu})"
                )
            return np.ascontiguousarray(U)
        U = np.empty((S, nu))
        for s, n in enumerate(self.nominals):
            U[s] = nominal_input(n, k, X[s], nu)
        return U

    def run(self) -> list[Trajectory]:
        from ..engines.compiled.first_pass import SOLVED, batch_step

        f0, S, N, nu = self.filters[0], self.S, self.N, self.nu
        L = f0.first_pass_layout
        n_rows, n_extra = f0.n_rows, f0.nz - nu
        st = self.stack
        (margin, tol, affine_tol, nrows, horizon, qp, settings, grad_step, hess_step, offsets,
         pairs, max_iter, sqp_margin, sqp, slack_pairs) = self.shared  # fmt: skip
        X = self.X
        U = np.full((N, S, nu), np.nan)
        UN = np.full((N, S, nu), np.nan)
        G = np.full((N, S, n_rows), np.nan)
        EX = np.full((N, S, n_extra), np.nan)
        VIN = np.zeros((N, S))
        T = np.zeros((N, S))
        feas = np.ones((N, S), dtype=bool)
        notes: dict[tuple[int, int], tuple[str, ...]] = {}  # (k, s): status, policy, why, gave way
        OUT = np.empty((S, L.size))
        outcome = np.empty(S, dtype=np.int64)
        zc, g, summ = L.zc, L.g, L.summary
        done = 0
        try:
            for k in range(N):
                Xk = X[k]
                un = self._nominal(k, Xk)
                UN[k] = un
                t0 = time.perf_counter()
                batch_step(
                    self.rows, Xk, k, st["AUX"], st["P"], un, st["XT"], st["LO"], st["UP"],
                    st["FLO"], st["FUP"], st["D"], st["CR"], st["H"], st["R"], margin, tol,
                    affine_tol, nrows, horizon, qp, settings, st["Hs"], grad_step, hess_step,
                    offsets, pairs, max_iter, sqp_margin, sqp, slack_pairs, OUT, outcome, X[k + 1],
                )  # fmt: skip
                T[k] = (time.perf_counter() - t0) / S
                z = OUT[:, zc]
                U[k] = z[:, :nu]
                EX[k] = z[:, nu:]
                G[k] = OUT[:, g]
                VIN[k] = OUT[:, summ.start + 1]
                for s in np.flatnonzero(outcome != SOLVED).tolist():
                    self._python_step(k, s, un[s], U, G, EX, VIN, T, feas, notes)
                done = k + 1
        except (KeyboardInterrupt, DTCBFError) as exc:
            runs = self._trajectories(done, U, UN, G, EX, VIN, T, feas, notes, partial=True)
            raise _GroupStopped(runs, exc) from exc
        return self._trajectories(N, U, UN, G, EX, VIN, T, feas, notes, partial=False)

    def _python_step(self, k, s, un, U, G, EX, VIN, T, feas, notes) -> None:  # type: ignore[no-untyped-def]
        """Scenario ``s``'s step ``k`` as a single run takes it (the first pass did not decide
        it), and its plant by the system's own ``step``."""
        f, x = self.filters[s], self.X[k, s].copy()
        res = f.solve(x, un, k)
        U[k, s] = res.u
        feas[k, s] = res.feasible
        T[k, s] = res.solve_time
        VIN[k, s] = res.input_violation
        G[k, s] = [res.constraints.get(n, np.nan) for n in f.row_names]
        EX[k, s] = [res.extras.get(n, np.nan) for n in f.extra_names] if f.extra_names else []
        notes[(k, s)] = (res.status.value, res.policy, res.diagnosis or "", ", ".join(res.gave_way))
        self.X[k + 1, s] = f.system.step(x, res.u, k)

    def _trajectories(self, n, U, UN, G, EX, VIN, T, feas, notes, partial) -> list[Trajectory]:  # type: ignore[no-untyped-def]
        from ..filter.safety_filter import Status

        out = []
        for s, f in enumerate(self.filters):
            sysm = f.system
            dt = sysm.dt if sysm.dt is not None else 1.0
            status = np.full(n, Status.SOLVED.value, dtype=object)
            policy = np.full(n, "optimal", dtype=object)
            diag = np.full(n, "", dtype=object)
            gave = np.full(n, "", dtype=object)
            for (k, s2), (st, po, di, gw) in notes.items():
                if s2 == s and k < n:
                    status[k], policy[k], diag[k], gave[k] = st, po, di, gw
            names = f.extra_names or []
            tr = build_trajectory(
                n, dt, x=self.X[: n + 1, s].copy(), u=U[:n, s].copy(), u_nom=UN[:n, s].copy(),
                feasible=feas[:n, s].copy(), status=status, policy=policy,
                solve_time=T[:n, s].copy(), diagnosis=diag, gave_way=gave, barriers=self.bars[s],
                values={"input_violation": VIN[:n, s].copy()},
                constraints={r: G[:n, s, i].copy() for i, r in enumerate(f.row_names)},
                extras={e: EX[:n, s, i].copy() for i, e in enumerate(names)},
                partial=partial, meta={"steps_requested": self.N},
            )  # fmt: skip
            out.append(tr)
        return out
