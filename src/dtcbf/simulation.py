"""Closed-loop simulation with a safety filter, and the trajectory it returns."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .barriers import Barrier
from .errors import DTCBFError, ShapeError, ValidationError, as_vector, known_kwargs
from .filter import SafetyFilter
from .io import atomic_write
from .systems import DiscreteSystem

__all__ = ["simulate", "Trajectory", "SimulationInterrupted"]

NominalFn = Callable[[int, np.ndarray], Any]


@dataclass
class Trajectory:
    """A simulated run of ``N`` steps.

    Attributes:
        t: times ``(N + 1,)`` [s] (``k * dt``).
        x: states ``(N + 1, nx)``.
        u: applied inputs ``(N, nu)``.
        u_nom: nominal inputs ``(N, nu)``.
        feasible: per-step feasibility reported by the filter ``(N,)`` (all ``True`` without a
            filter).
        status: per-step status names ``(N,)``.
        policy: per-step policy that produced ``u`` ``(N,)``.
        solve_time: per-step filter time [s] ``(N,)`` (zeros without a filter).
        diagnosis: per-step diagnosis text of infeasible or failed steps (``""`` otherwise).
        barriers: ``h(x_k)`` for each recorded barrier, ``(N + 1,)`` each.
        values: per-step named values from the filter's report (ψ's, V, adaptive gains) and
            ``input_violation``, the bound excess of the solver's own output ``(N,)``.
        constraints: per-step value of every constraint row at the applied input ``(N,)``.
        extras: per-step extra decision variables (CLF slacks, virtual inputs...) ``(N,)``.
        partial: ``True`` when the run stopped before ``N`` steps (interrupted or failed);
            arrays then hold the steps that were computed.
        meta: free-form description (JSON-serialisable).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    u_nom: np.ndarray
    feasible: np.ndarray
    status: np.ndarray
    policy: np.ndarray
    solve_time: np.ndarray
    diagnosis: np.ndarray
    barriers: dict[str, np.ndarray] = field(default_factory=dict)
    values: dict[str, np.ndarray] = field(default_factory=dict)
    constraints: dict[str, np.ndarray] = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    partial: bool = False
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.u.shape[0])

    @property
    def infeasible_steps(self) -> np.ndarray:
        """Indices ``k`` of the steps the filter reported infeasible."""
        return np.flatnonzero(~self.feasible)

    # -- persistence ------------------------------------------------------------------------
    _GROUPS = ("barriers", "values", "constraints", "extras")

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save to ``.npz`` atomically: arrays ``t, x, u, u_nom, feasible, ...`` plus groups
        stored as ``<group>/<name>`` and a JSON ``meta`` (with ``partial``)."""
        arrays: dict[str, np.ndarray] = {
            "t": self.t, "x": self.x, "u": self.u, "u_nom": self.u_nom,
            "feasible": self.feasible, "status": self.status.astype(str),
            "policy": self.policy.astype(str), "solve_time": self.solve_time,
            "diagnosis": self.diagnosis.astype(str),
        }  # fmt: skip
        for g in self._GROUPS:
            for name, arr in getattr(self, g).items():
                arrays[f"{g}/{name}"] = arr
        meta = dict(self.meta, partial=bool(self.partial))
        arrays["meta"] = np.array(json.dumps(meta))
        return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))  # type: ignore[arg-type]

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Trajectory:
        """Load a trajectory written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            groups: dict[str, dict[str, np.ndarray]] = {g: {} for g in cls._GROUPS}
            for key in data.files:
                if "/" in key:
                    g, name = key.split("/", 1)
                    if g in groups:
                        groups[g][name] = data[key]
            meta = json.loads(str(data["meta"])) if "meta" in data.files else {}
            return cls(
                t=data["t"], x=data["x"], u=data["u"], u_nom=data["u_nom"],
                feasible=data["feasible"].astype(bool), status=data["status"],
                policy=data["policy"], solve_time=data["solve_time"],
                diagnosis=data["diagnosis"] if "diagnosis" in data.files else np.full(data["u"].shape[0], ""),
                partial=bool(meta.pop("partial", False)), meta=meta, **groups,
            )  # fmt: skip

    def to_pandas(self) -> Any:
        """A ``pandas.DataFrame`` with one row per step ``k = 0..N-1`` (needs pandas)."""
        try:
            import pandas as pd
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise DTCBFError("to_pandas needs pandas: pip install 'dtcbf[pandas]'") from exc
        n = self.steps
        cols: dict[str, Any] = {"t": self.t[:n]}
        for i in range(self.x.shape[1]):
            cols[f"x{i + 1}"] = self.x[:n, i]
        for i in range(self.u.shape[1]):
            cols[f"u{i + 1}"] = self.u[:, i]
            cols[f"u_nom{i + 1}"] = self.u_nom[:, i]
        cols["feasible"] = self.feasible
        cols["status"] = self.status
        cols["policy"] = self.policy
        cols["solve_time"] = self.solve_time
        cols["diagnosis"] = self.diagnosis
        for g in self._GROUPS:
            for name, arr in getattr(self, g).items():
                cols[name if g != "constraints" else f"row:{name}"] = arr[:n]
        return pd.DataFrame(cols)


class SimulationInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`simulate`; ``trajectory`` holds the steps computed so far."""

    def __init__(self, trajectory: Trajectory):
        super().__init__("simulation interrupted")
        self.trajectory = trajectory


def _barriers_of(flt: SafetyFilter | None) -> list[Barrier]:
    if flt is None:
        return []
    bars = [getattr(b, "barrier", None) for b in flt.blocks]
    return [b for b in bars if isinstance(b, Barrier)]


@known_kwargs
def simulate(
    system: DiscreteSystem,
    filter: SafetyFilter | None,
    x0: Any,
    *,
    steps: int,
    nominal: NominalFn,
    barriers: Sequence[Barrier] | None = None,
    progress: Callable[[int, int], None] | None = None,
    meta: dict[str, Any] | None = None,
) -> Trajectory:
    """Run the closed loop ``x_{k+1} = f(x_k, u_k)`` with ``u_k`` from ``filter``.

    Args:
        system: the plant.
        filter: the safety filter, or ``None`` to apply the nominal input unfiltered.
        x0: the initial state ``(nx,)``.
        steps: number of steps ``N``.
        nominal: ``(k, x_k) -> u_nom_k``.
        barriers: barriers to record along the run (default: the filter's CBF barriers).
        progress: optional callback ``(k_done, N)`` after each step.
        meta: description stored with the trajectory.

    The filter's auxiliary states are reset first. A ``KeyboardInterrupt`` is re-raised as
    :class:`SimulationInterrupted` carrying the partial trajectory; a :class:`DTCBFError`
    raised by a step (e.g. :class:`InfeasibleError` under the ``"raise"`` policy) carries it as
    its ``trajectory`` attribute.
    """
    if not isinstance(system, DiscreteSystem):
        raise ValidationError(f"system must be a DiscreteSystem, got {type(system).__name__}")
    if filter is not None and not isinstance(filter, SafetyFilter):
        raise ValidationError(f"filter must be a SafetyFilter or None, got {type(filter).__name__}")
    if filter is not None and filter.system is not system:
        raise ValidationError("filter was built for a different system than the one simulated")
    if not isinstance(steps, (int, np.integer)) or isinstance(steps, bool) or steps < 0:
        raise ValidationError(f"steps = {steps!r}; it must be a non-negative integer")
    if not callable(nominal):
        raise ValidationError(f"nominal must be callable (k, x) -> u_nom, got {nominal!r}")
    x0 = as_vector(x0, "x0", system.nx)
    bars = list(barriers) if barriers is not None else _barriers_of(filter)
    nx, nu, N = system.nx, system.nu, int(steps)
    dt = system.dt if system.dt is not None else 1.0
    X = np.full((N + 1, nx), np.nan)
    X[0] = x0
    U = np.full((N, nu), np.nan)
    Un = np.full((N, nu), np.nan)
    feas = np.ones(N, dtype=bool)
    status = np.full(N, "", dtype=object)
    policy = np.full(N, "", dtype=object)
    notes = np.full(N, "", dtype=object)
    times = np.zeros(N)
    values: dict[str, np.ndarray] = {}
    rows: dict[str, np.ndarray] = {}
    extras: dict[str, np.ndarray] = {}

    def record(store: dict[str, np.ndarray], k: int, items: dict[str, float]) -> None:
        for name, v in items.items():
            if name not in store:
                store[name] = np.full(N, np.nan)
            store[name][k] = v

    done = 0

    def build(partial: bool) -> Trajectory:
        n = done
        xs = X[: n + 1]
        return Trajectory(
            t=np.arange(n + 1) * dt, x=xs, u=U[:n], u_nom=Un[:n], feasible=feas[:n],
            status=status[:n].astype(str), policy=policy[:n].astype(str), solve_time=times[:n],
            diagnosis=notes[:n].astype(str),
            barriers={b.name: b.batch(xs) for b in bars},
            values={k_: v[:n] for k_, v in values.items()},
            constraints={k_: v[:n] for k_, v in rows.items()},
            extras={k_: v[:n] for k_, v in extras.items()},
            partial=partial, meta=dict(meta or {}, steps_requested=N),
        )  # fmt: skip

    if filter is not None:
        filter.reset()
    try:
        for k in range(N):
            x = X[k]
            un = np.asarray(nominal(k, x.copy()), dtype=float)
            if un.shape != (nu,):
                raise ShapeError(f"nominal returned shape {un.shape} at k={k}, expected ({nu},)")
            Un[k] = un
            if filter is None:
                u = un
                status[k], policy[k] = "unfiltered", "nominal"
            else:
                res = filter.solve(x, un, k)
                u = res.u
                feas[k] = res.feasible
                status[k], policy[k] = res.status.value, res.policy
                times[k] = res.solve_time
                notes[k] = res.diagnosis or ""
                record(values, k, res.report)
                record(values, k, {"input_violation": res.input_violation})
                record(rows, k, res.constraints)
                record(extras, k, res.extras)
            U[k] = u
            X[k + 1] = system.step(x, u, k)
            done = k + 1
            if progress is not None:
                progress(done, N)
    except KeyboardInterrupt as exc:
        raise SimulationInterrupted(build(partial=True)) from exc
    except DTCBFError as exc:
        exc.trajectory = build(partial=True)  # type: ignore[attr-defined]
        raise
    return build(partial=False)
