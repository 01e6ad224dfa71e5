"""Closed-loop simulation with a safety filter, and the trajectory it returns."""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..constraints.barriers import Barrier
from ..errors import (
    DTCBFError,
    ShapeError,
    ValidationError,
    as_vector,
    call_user,
    known_kwargs,
    returned_array,
    short_repr,
)
from ..filter.safety_filter import SafetyFilter
from ..io import atomic_write
from ..systems.discrete import DiscreteSystem
from .npz_guard import BadFile as _BadFile
from .npz_guard import check_members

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
        gave_way: per-step names of the rows violated at the applied input, comma-separated
            (``""`` at a feasible step; :attr:`FilterResult.gave_way`).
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
    gave_way: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=str))

    def __post_init__(self) -> None:
        if len(self.gave_way) == 0 and self.u.shape[0] > 0:  # made without: none recorded
            self.gave_way = np.full(self.u.shape[0], "")

    @property
    def steps(self) -> int:
        return int(self.u.shape[0])

    @property
    def infeasible_steps(self) -> np.ndarray:
        """Indices ``k`` of the steps the filter reported infeasible."""
        return np.flatnonzero(~self.feasible)

    # -- persistence ------------------------------------------------------------------------
    _GROUPS = ("barriers", "values", "constraints", "extras")
    _REQUIRED = ("t", "x", "u", "u_nom", "feasible", "status", "policy", "solve_time")

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save to ``.npz`` atomically: arrays ``t, x, u, u_nom, feasible, ...`` plus groups
        stored as ``<group>/<name>`` and a JSON ``meta`` (with ``partial``).

        Missing parent folders are created.

        Raises:
            ValidationError: if ``path`` is not a str or ``os.PathLike`` file path, is nested
                too deeply to create, or ``meta`` is not JSON-serialisable.
            OSError: for the file system's own errors about ``path`` (a folder in its place, a
                name too long, no permission, a full or failing disk, ...), unchanged.
        """
        path = _path(path, "Trajectory.save")
        arrays: dict[str, np.ndarray] = {
            "t": self.t, "x": self.x, "u": self.u, "u_nom": self.u_nom,
            "feasible": self.feasible, "status": self.status.astype(str),
            "policy": self.policy.astype(str), "solve_time": self.solve_time,
            "diagnosis": self.diagnosis.astype(str), "gave_way": self.gave_way.astype(str),
        }  # fmt: skip
        for g in self._GROUPS:
            for name, arr in getattr(self, g).items():
                arrays[f"{g}/{name}"] = arr
        meta = dict(self.meta, partial=bool(self.partial))
        try:
            arrays["meta"] = np.array(json.dumps(meta))
        except (TypeError, ValueError) as exc:
            raise ValidationError(
                f"Trajectory.meta cannot be saved: {exc}; meta must hold JSON values only "
                "(str, numbers, bool, None, lists and dicts with string keys)"
            ) from exc
        try:
            return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))  # type: ignore[arg-type]
        except RecursionError as exc:  # creating the parents of a path nested too deeply
            raise ValidationError(
                f"path = {short_repr(path)} is nested too deeply ({len(Path(path).parts)} parts) to "
                "create its folders; save to a shallower path"
            ) from exc

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Trajectory:
        """Load a trajectory written by :meth:`save`.

        Raises:
            FileNotFoundError: if there is no file at ``path`` (other ``OSError`` s, such as a
                permission error or a folder, pass through as well).
            ValidationError: if ``path`` is not a str or ``os.PathLike`` file path, or the file
                is not a trajectory written by :meth:`save` (not an ``.npz`` archive, an archive
                without the trajectory's arrays, arrays of inconsistent shapes or of the wrong
                dtype -- complex, text or objects for numbers, not bool for ``feasible`` --, a
                member declaring more data than it holds or than the memory available, or an
                unreadable ``meta``); checked from the headers before any array is read.
            OSError: for the file system's own errors about ``path`` (``FileNotFoundError``, a
                folder, no permission, a name too long, an I/O error, ...), unchanged.
        """
        path = _path(path, "Trajectory.load")
        where = f"{os.fspath(path)!r} is not a trajectory written by Trajectory.save"
        try:
            data = np.load(path, allow_pickle=False)
        except OSError:
            raise  # a missing or unreadable file: the operating system's error says it best
        except Exception as exc:  # noqa: BLE001 - whatever np.load makes of a foreign file
            # np.load reads what is neither .npz nor .npy as a pickle, and refuses it
            why = (
                "its content is neither an .npz archive nor an .npy array"
                if "pickle" in str(exc)
                else f"{type(exc).__name__}: {exc}"
            )
            raise ValidationError(f"{where}: it is not a NumPy .npz archive ({why})") from exc
        if not hasattr(data, "files"):  # a .npy file: one array, not an archive
            raise ValidationError(
                f"{where}: it holds a single array of shape {np.shape(data)}, not an .npz archive"
            )
        with data:
            try:
                return cls._from_npz(data)
            except _BadFile as exc:
                raise ValidationError(f"{where}: {exc}") from None
            except DTCBFError:
                raise
            except Exception as exc:  # noqa: BLE001 - a corrupt member, a meta that is not JSON
                raise ValidationError(f"{where}: {type(exc).__name__}: {exc}") from exc

    @classmethod
    def _from_npz(cls, data: Any) -> Trajectory:
        """The trajectory in an open ``.npz`` archive; :class:`_BadFile` says what is wrong.
        Every member's header is checked first (:mod:`~dtcbf.sim.npz_guard`: dtypes, shapes,
        sizes against the file and the memory), before any array is decompressed."""
        files = list(data.files)
        missing = [k for k in cls._REQUIRED if k not in files]
        if missing:
            raise _BadFile(f"it has no {', '.join(missing)} array{'s' if len(missing) > 1 else ''}")
        n = check_members(data.zip, cls._GROUPS, available_memory)
        groups: dict[str, dict[str, np.ndarray]] = {g: {} for g in cls._GROUPS}
        for key in files:
            if "/" in key:
                g, name = key.split("/", 1)
                if g in groups:
                    groups[g][name] = data[key]
        meta = json.loads(str(data["meta"])) if "meta" in files else {}
        if not isinstance(meta, dict):
            raise _BadFile(f"its meta is {type(meta).__name__}, not a JSON object")
        return cls(
            t=data["t"], x=data["x"], u=data["u"], u_nom=data["u_nom"],
            feasible=data["feasible"].astype(bool), status=data["status"],
            policy=data["policy"], solve_time=data["solve_time"],
            diagnosis=data["diagnosis"] if "diagnosis" in files else np.full(n, ""),
            gave_way=data["gave_way"] if "gave_way" in files else np.full(n, ""),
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
        for name in ("feasible", "status", "policy", "solve_time", "diagnosis", "gave_way"):
            cols[name] = getattr(self, name)
        for g in self._GROUPS:
            for name, arr in getattr(self, g).items():
                cols[name if g != "constraints" else f"row:{name}"] = arr[:n]
        return pd.DataFrame(cols)


class SimulationInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`simulate`; ``trajectory`` holds the steps computed so far."""

    def __init__(self, trajectory: Trajectory):
        super().__init__("simulation interrupted")
        self.trajectory = trajectory


def barriers_of(flt: SafetyFilter | None) -> list[Barrier]:
    """The barriers a run records by default: those of the filter's CBF blocks (none without
    a filter); shared by :func:`simulate` and :func:`~dtcbf.simulate_batch`."""
    if flt is None:
        return []
    out: list[Barrier] = []
    for block in flt.blocks:
        bar = getattr(block, "barrier", None)
        out.extend(b for b in getattr(bar, "components", (bar,)) if isinstance(b, Barrier))
    return out


def recorded_barriers(barriers: Any) -> list[Barrier]:
    """``simulate(barriers=...)`` (and :func:`~dtcbf.simulate_batch`'s) checked: one Barrier
    or a sequence of them, as a list."""
    if isinstance(barriers, Barrier):
        return [barriers]
    if isinstance(barriers, (str, bytes)):
        items = None
    else:
        try:
            items = list(barriers)
        except TypeError:
            items = None
    if items is None:
        raise ValidationError(
            f"barriers = {short_repr(barriers)}; give a sequence of dtcbf.Barrier to record, e.g. "
            "barriers=[dtcbf.upper_limit(0, 1.0)], or None for the filter's barriers"
        )
    for i, b in enumerate(items):
        if not isinstance(b, Barrier):
            raise ValidationError(
                f"barriers[{i}] is {short_repr(b)} ({type(b).__name__}); every recorded barrier must "
                "be a dtcbf.Barrier (e.g. dtcbf.Barrier(lambda x: 1.0 - x[0], name='h'))"
            )
    return items


def _nominal_failed(exc: Exception, k: int, x: np.ndarray) -> ValidationError:
    return ValidationError(
        f"nominal failed at k={k}, x={x}: {type(exc).__name__}: {exc}; nominal must accept "
        "the time step k and the state x (nx,), in that order, and return u_nom (nu,)"
    )


def nominal_input(nominal: NominalFn, k: int, x: np.ndarray, nu: int) -> np.ndarray:
    """``nominal(k, x)`` checked: a vector of ``nu`` real numbers (else the library's error
    naming the nominal, with the user's exception as its cause)."""
    un = returned_array(
        call_user(nominal, (k, x.copy()), _nominal_failed, k, x),
        "nominal",
        f"the nominal input as a vector of nu = {nu} numbers",
    )
    if un.shape != (nu,):
        raise ShapeError(
            f"nominal returned shape {un.shape} at k={k}, expected ({nu},): return a vector of "
            f"nu = {nu} input{'s' if nu > 1 else ''}"
            + (" (a scalar too: np.atleast_1d(u))" if un.ndim == 0 and nu == 1 else "")
        )
    return un


def _progress_failed(exc: Exception, done: int, N: int) -> ValidationError:
    return ValidationError(
        f"progress failed at k_done={done} of N={N}: {type(exc).__name__}: {exc}; progress "
        "must accept (k_done, N), two integers"
    )


# More steps than any trajectory can hold: refused before any size is computed in floats.
_MAX_STEPS = 2**48


def _path(path: Any, what: str) -> str | os.PathLike[str]:
    """``path`` of :meth:`Trajectory.save` / :meth:`Trajectory.load`: a str or an
    ``os.PathLike`` naming a file."""
    ok = isinstance(path, str) or (isinstance(path, os.PathLike) and isinstance(_fspath(path), str))
    if not ok or path == "":
        raise ValidationError(
            f"path = {short_repr(path)} ({type(path).__name__}); {what} needs a file path as a str "
            "or a pathlib.Path, e.g. 'run.npz'"
        )
    return path  # type: ignore[no-any-return]


def _fspath(path: Any) -> Any:
    try:
        return os.fspath(path)
    except Exception:  # noqa: BLE001 - a broken __fspath__: not a path
        return None


def available_memory() -> int | None:
    """Bytes of memory available now: ``MemAvailable`` of ``/proc/meminfo`` when it exists,
    else the physical memory; ``None`` when neither can be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    parts = line.split()
                    scale = 1024 if len(parts) > 2 and parts[2].lower() == "kb" else 1
                    return int(parts[1]) * scale
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def format_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    raise AssertionError("unreachable")  # pragma: no cover


def _trajectory_bytes(N: int, nx: int, nu: int, filter: Any, n_barriers: int) -> int:
    """A lower bound of the bytes :func:`simulate` allocates for ``N`` steps: states, applied and
    nominal inputs, flags, three per-step text columns (object pointers), times, the recorded
    barriers and one float per step for each value the filter reports."""
    per_step_values = 0
    if filter is not None:
        n_extra = max(int(getattr(filter, "nz", nu)) - nu, 0)
        per_step_values = len(getattr(filter, "row_names", ())) + n_extra + 1
    floats = (N + 1) * nx + 2 * N * nu + N + (N + 1) * n_barriers + N * per_step_values
    return 8 * floats + N * (1 + 3 * 8)


def check_memory(N: int, nx: int, nu: int, filter: Any, n_barriers: int) -> None:
    """Refuse (a :class:`ValidationError` naming ``steps``) a run of ``N`` steps whose
    trajectory cannot fit in the memory available now; shared by :func:`simulate` and
    :func:`~dtcbf.simulate_batch`."""
    need = _trajectory_bytes(N, nx, nu, filter, n_barriers)
    if need < 64 * 2**20:  # small runs: not worth reading /proc
        return
    have = available_memory()
    if have is not None and need > have:
        raise ValidationError(
            f"steps = {N} needs at least {format_bytes(need)} for the trajectory, more than "
            f"the {format_bytes(have)} of memory available; simulate fewer steps (e.g. in "
            "chunks: pass the last state as x0)"
        )


def build_trajectory(
    n: int, dt: float, *, x: np.ndarray, u: np.ndarray, u_nom: np.ndarray,
    feasible: np.ndarray, status: np.ndarray, policy: np.ndarray, solve_time: np.ndarray,
    diagnosis: np.ndarray, gave_way: np.ndarray, barriers: Sequence[Barrier],
    values: dict[str, np.ndarray], constraints: dict[str, np.ndarray],
    extras: dict[str, np.ndarray], partial: bool, meta: dict[str, Any],
) -> Trajectory:  # fmt: skip
    """The first ``n`` steps of a run as a :class:`Trajectory` (the one builder of
    :func:`simulate` and :func:`~dtcbf.simulate_batch`): longer arrays are cut to ``n`` steps
    (``n + 1`` states; views, not copies), with the times ``k * dt`` [s], the text columns as
    ``str`` and ``h(x_k)`` of each of ``barriers``."""
    xs = x[: n + 1]
    ks = np.arange(n + 1)
    return Trajectory(
        t=ks * dt, x=xs, u=u[:n], u_nom=u_nom[:n], feasible=feasible[:n],
        status=status[:n].astype(str), policy=policy[:n].astype(str), solve_time=solve_time[:n],
        diagnosis=diagnosis[:n].astype(str), gave_way=gave_way[:n].astype(str),
        barriers={b.name: b.batch(xs, k=ks) for b in barriers},
        values={name: v[:n] for name, v in values.items()},
        constraints={name: v[:n] for name, v in constraints.items()},
        extras={name: v[:n] for name, v in extras.items()},
        partial=partial, meta=meta,
    )  # fmt: skip


def _checked_arguments(
    system: Any, filter: Any, steps: Any, nominal: Any, progress: Any, meta: Any
) -> DiscreteSystem:
    """:func:`simulate`'s arguments checked, in the order they are given; the filter's model
    (``system`` itself without a filter)."""
    if not isinstance(system, DiscreteSystem):
        raise ValidationError(f"system must be a DiscreteSystem, got {type(system).__name__}")
    if filter is not None and not isinstance(filter, SafetyFilter):
        raise ValidationError(f"filter must be a SafetyFilter or None, got {type(filter).__name__}")
    model: DiscreteSystem = filter.system if filter is not None else system
    if model is not system and (model.nx, model.nu) != (system.nx, system.nu):
        raise ShapeError(
            f"the plant {system.name!r} has nx = {system.nx}, nu = {system.nu} but the filter's "
            f"model {model.name!r} has nx = {model.nx}, nu = {model.nu}; a plant that differs "
            "from the filter's model must have the same state and input sizes"
        )
    if not isinstance(steps, (int, np.integer)) or isinstance(steps, bool) or steps < 0:
        raise ValidationError(f"steps = {short_repr(steps)}; it must be a non-negative integer")
    if int(steps) > _MAX_STEPS:  # compared as Python ints: no float conversion can overflow
        raise ValidationError(
            f"steps = {short_repr(steps)} is more than any trajectory can hold (at most "
            f"{_MAX_STEPS}); simulate fewer steps (e.g. in chunks: pass the last state as x0)"
        )
    if not callable(nominal):
        raise ValidationError(f"nominal must be callable (k, x) -> u_nom, got {nominal!r}")
    if progress is not None and not callable(progress):
        raise ValidationError(
            f"progress must be callable (k_done, N) -> None or None, got {short_repr(progress)}"
        )
    if meta is not None and not isinstance(meta, dict):
        raise ValidationError(
            f"meta must be a dict (JSON-serialisable) or None, got {type(meta).__name__}"
        )
    return model


class _Run:
    """One closed loop of ``N`` steps, its arrays filled step by step (``done`` so far);
    ``model``: the filter's model where it is not the plant (its error is recorded), or None."""

    def __init__(
        self, system: DiscreteSystem, model: DiscreteSystem | None, filter: SafetyFilter | None,
        nominal: NominalFn, N: int, x0: np.ndarray,
    ) -> None:  # fmt: skip
        self.system, self.model, self.filter, self.nominal = system, model, filter, nominal
        self.N, self.done, nu = N, 0, system.nu
        self.X = np.full((N + 1, x0.shape[0]), np.nan)
        self.X[0] = x0
        self.U, self.Un = np.full((N, nu), np.nan), np.full((N, nu), np.nan)
        self.feas, self.times = np.ones(N, dtype=bool), np.zeros(N)
        self.status, self.policy, self.notes, self.gave = (
            np.full(N, "", dtype=object) for _ in range(4)
        )
        self.values: dict[str, np.ndarray] = {}
        self.rows: dict[str, np.ndarray] = {}
        self.extras: dict[str, np.ndarray] = {}

    def record(self, store: dict[str, np.ndarray], k: int, items: dict[str, float]) -> None:
        for name, v in items.items():
            if name not in store:
                store[name] = np.full(self.N, np.nan)
            store[name][k] = v

    def step(self, k: int) -> None:
        """Step ``k``: the nominal, the filter's input (or the nominal), the plant's step."""
        x = self.X[k]
        un = nominal_input(self.nominal, k, x, self.system.nu)
        self.Un[k] = un
        if self.filter is None:
            u = un
            self.status[k], self.policy[k] = "unfiltered", "nominal"
        else:
            res = self.filter.solve(x, un, k)
            u = res.u
            self.feas[k], self.times[k] = res.feasible, res.solve_time
            self.status[k], self.policy[k] = res.status.value, res.policy
            self.notes[k], self.gave[k] = res.diagnosis or "", ", ".join(res.gave_way)
            self.record(self.values, k, {**res.report, "input_violation": res.input_violation})
            self.record(self.rows, k, res.constraints)
            self.record(self.extras, k, res.extras)
        self.U[k] = u
        self.X[k + 1] = self.system.step(x, u, k)
        if self.model is not None:
            error = float(np.linalg.norm(self.X[k + 1] - self.model.step(x, u, k)))
            self.record(self.values, k, {"model_error": error})
        self.done = k + 1

    def trajectory(self, bars: list[Barrier], partial: bool, meta: dict[str, Any]) -> Trajectory:
        """The ``done`` steps so far."""
        dt = self.system.dt if self.system.dt is not None else 1.0
        return build_trajectory(
            self.done, dt, x=self.X, u=self.U, u_nom=self.Un, feasible=self.feas,
            status=self.status, policy=self.policy, solve_time=self.times, diagnosis=self.notes,
            gave_way=self.gave, barriers=bars, values=self.values, constraints=self.rows,
            extras=self.extras, partial=partial, meta=meta,
        )  # fmt: skip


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
        system: the plant. It may differ from the filter's model ``filter.system`` (model
            mismatch: same ``nx`` and ``nu``); the trajectory's ``meta`` then names both
            (``plant``, ``model``, ``model_mismatch``) and ``values["model_error"]`` holds
            ``||x_{k+1} - f_model(x_k, u_k)||``, the model's one-step prediction error. The
            verdicts are the model's: a DT-CBF guarantees nothing for the plant.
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
    model = _checked_arguments(system, filter, steps, nominal, progress, meta)
    mismatch = model is not system
    x0 = as_vector(x0, "x0", system.nx)
    if barriers is not None:
        bars = recorded_barriers(barriers)
        where = "simulate(barriers=...)"
    else:
        bars = barriers_of(filter)
        where = "a barrier of the filter, recorded by simulate"
    N = int(steps)
    dt = system.dt if system.dt is not None else 1.0
    if not math.isfinite(N * dt):  # the last time N * dt must be a float
        raise ValidationError(
            f"dt = {dt!r} and steps = {N} give a final time N * dt beyond the float range "
            "(+-1.8e308); use a smaller dt (e.g. seconds instead of a huge unit) or fewer steps"
        )
    check_memory(N, system.nx, system.nu, filter, len(bars))
    for b in bars:
        b.check_state_size(system.nx, f"{where}, system {system.name!r}")
        # fail before the run, not when the trajectory is assembled (the scalar form: the
        # one-time check of fn_batch against fn is left to a batch with more than one state)
        b(x0)
    run = _Run(system, model if mismatch else None, filter, nominal, N, x0)
    names = {"plant": system.name, "model": model.name, "model_mismatch": True} if mismatch else {}

    def finish(partial: bool) -> Trajectory:
        return run.trajectory(bars, partial, dict(meta or {}, steps_requested=N, **names))

    if filter is not None:
        filter.reset()
        with contextlib.suppress(DTCBFError):  # the run's first step reports any error itself
            filter.prepare(run.X[0])  # the one-time work now, not in a step
    try:
        for k in range(N):
            run.step(k)
            if progress is not None:
                call_user(progress, (run.done, N), _progress_failed, run.done, N)
    except KeyboardInterrupt as exc:
        raise SimulationInterrupted(finish(partial=True)) from exc
    except DTCBFError as exc:
        exc.trajectory = finish(partial=True)  # type: ignore[attr-defined]
        raise
    return finish(partial=False)
