"""What every reproduced experiment shares: run summaries, claims, outputs and progress."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._interrupts import interrupts, saving
from .._version import __version__
from ..errors import DTCBFError
from ..io import atomic_write, write_json
from ..sim.simulation import SimulationInterrupted, Trajectory, simulate

__all__ = [
    "Claim",
    "ExperimentOutput",
    "run_summary",
    "summary_document",
    "finite_or_none",
    "progress_bar",
    "save_figure",
    "run_with_progress",
    "format_table",
    "RunSpec",
    "execute",
    "ExperimentInterrupted",
    "ExperimentFailed",
    "apply_overrides",
    "parse_assignments",
]


def finite_or_none(values: Any) -> Any:
    """JSON-safe copy: floats that are not finite become ``None`` (JSON has no inf/NaN)."""
    if isinstance(values, dict):
        return {k: finite_or_none(v) for k, v in values.items()}
    if isinstance(values, (list, tuple)):
        return [finite_or_none(v) for v in values]
    if isinstance(values, np.ndarray):
        return finite_or_none(values.tolist())
    if isinstance(values, (np.floating, float)):
        v = float(values)
        return v if math.isfinite(v) else None
    if isinstance(values, np.integer):
        return int(values)
    if isinstance(values, np.bool_):
        return bool(values)
    return values


@dataclass(frozen=True)
class Claim:
    """A claim of the paper and whether it held in the reproduction, with the evidence."""

    id: int
    text: str
    held: bool
    evidence: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def run_summary(
    name: str,
    traj: Trajectory,
    *,
    u_min: Sequence[float],
    u_max: Sequence[float],
    adaptive: bool,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``runs[]`` entry of ``summary.json`` for one trajectory (schema in the README)."""
    lo = np.asarray(u_min, dtype=float)
    hi = np.asarray(u_max, dtype=float)
    infeasible = traj.infeasible_steps
    mins = {k: float(np.min(v)) for k, v in traj.barriers.items()}
    max_violation = max([max(0.0, -m) for m in mins.values()], default=0.0)
    if traj.steps:
        in_viol = float(max(np.max(lo - traj.u), np.max(traj.u - hi), 0.0))
    else:
        in_viol = 0.0
    times = traj.solve_time * 1e6
    has_times = bool(traj.steps) and bool(np.any(times > 0))
    out: dict[str, Any] = {
        "name": name,
        "adaptive": bool(adaptive),
        # a run without a filter (the nominal applied): it has no verdicts to count
        "filtered": not (traj.steps > 0 and bool(np.all(traj.status == "unfiltered"))),
        "steps": traj.steps,
        "partial": bool(traj.partial),
        "u_min": finite_or_none(lo),
        "u_max": finite_or_none(hi),
        "infeasible_steps": int(infeasible.size),
        "first_infeasible_step": int(infeasible[0]) if infeasible.size else None,
        "max_violation": max_violation,
        "max_input_violation": in_viol,
        "min_barrier": mins,
        "solve_time_us": {
            "median": float(np.median(times)) if has_times else None,
            "p99": float(np.percentile(times, 99)) if has_times else None,
        },
    }
    if extra:
        out.update(extra)
    return finite_or_none(out)


def summary_document(
    experiment: str,
    config: Any,
    runs: list[dict[str, Any]],
    claims: list[Claim],
    *,
    partial: bool,
    stopped: str | None = None,
) -> dict[str, Any]:
    """The whole ``summary.json`` document; ``stopped`` says why a partial one stopped."""
    cfg = (
        dataclasses.asdict(config)
        if dataclasses.is_dataclass(config) and not isinstance(config, type)
        else dict(config)
    )
    return finite_or_none(
        {
            "experiment": experiment,
            "dtcbf_version": __version__,
            "partial": bool(partial),
            "config": cfg,
            "runs": runs,
            "claims": [c.to_dict() for c in claims],
            **({"stopped": stopped} if stopped is not None else {}),
        }
    )


@dataclass
class ExperimentOutput:
    """What an experiment wrote: the summary document and the files."""

    summary: dict[str, Any]
    files: list[Path]


def save_figure(fig: Any, path: Path) -> Path:
    """Save a Matplotlib figure atomically (format from the suffix)."""
    fmt = path.suffix.lstrip(".")
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, dpi=130))


def progress_bar(label: str, total: int, unit: str = "step") -> Callable[[int, int], None] | None:
    """A tqdm bar on stderr that shows itself only for runs longer than a second."""
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is in the experiments extra
        return None
    bar = tqdm(
        total=total,
        desc=label,
        file=sys.stderr,
        delay=1.0,
        mininterval=0.5,
        leave=False,
        unit=unit,
    )

    def update(done: int, n: int) -> None:
        bar.update(done - bar.n)
        if done >= n:
            bar.close()

    return update


def run_with_progress(label: str, steps: int, fn: Callable[[Any], Trajectory]) -> Trajectory:
    """Run ``fn(progress_callback)``; an interrupt still returns through SimulationInterrupted."""
    cb = progress_bar(label, steps)
    try:
        return fn(cb)
    except SimulationInterrupted:
        raise
    finally:
        if cb is not None:
            cb(steps, steps)


def format_table(runs: list[dict[str, Any]]) -> str:
    """A short human-readable table of the runs."""
    head = f"{'run':<14} {'steps':>6} {'infeasible':>10} {'first':>6} {'max viol':>10} {'max u viol':>10} {'median us':>10}"
    lines = [head, "-" * len(head)]
    for r in runs:
        med = r["solve_time_us"]["median"]
        first = r["first_infeasible_step"]
        infeasible = r["infeasible_steps"] if r.get("filtered", True) else "-"
        lines.append(
            f"{r['name']:<14} {r['steps']:>6} {infeasible:>10} "
            f"{'-' if first is None else first:>6} {r['max_violation']:>10.3g} "
            f"{r['max_input_violation']:>10.3g} {'-' if med is None else f'{med:.0f}':>10}"
        )
    return "\n".join(lines)


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of an experiment."""

    name: str
    system: Any
    filter: Any
    x0: np.ndarray
    steps: int
    nominal: Callable[[int, np.ndarray], Any]
    u_min: Sequence[float]
    u_max: Sequence[float]
    adaptive: bool = False
    barriers: Sequence[Any] | None = None


class ExperimentInterrupted(KeyboardInterrupt):
    """Ctrl-C during an experiment; what was computed is on disk, marked partial."""

    def __init__(self, files: list[Path]):
        super().__init__("experiment interrupted; partial results saved")
        self.files = files


class ExperimentFailed(DTCBFError):
    """A run of an experiment raised an error; what was computed is on disk, marked partial.

    Attributes:
        experiment: the experiment's name.
        run: the name of the run that failed (``None`` when drawing the conclusions failed).
        error: the original exception (also the ``__cause__``).
        files: the files written before the failure (trajectories, partial ``summary.json``).
    """

    def __init__(
        self, experiment: str, run: str | None, error: BaseException, files: list[Path]
    ) -> None:
        where = f"run {run!r}" if run is not None else "drawing the conclusions"
        super().__init__(f"{experiment}: {where}: {type(error).__name__}: {error}")
        self.experiment = experiment
        self.run = run
        self.error = error
        self.files = files


def _runner(spec: RunSpec, meta: dict[str, Any]) -> Callable[[Any], Trajectory]:
    def run(progress: Any) -> Trajectory:
        return simulate(
            spec.system, spec.filter, spec.x0, steps=spec.steps, nominal=spec.nominal,
            barriers=spec.barriers, progress=progress, meta=meta,
        )  # fmt: skip

    return run


def execute(
    experiment: str,
    config: Any,
    specs: list[RunSpec],
    out: Path,
    conclude: Callable[[dict[str, Trajectory], Path], tuple[list[Claim], list[Path]]],
) -> ExperimentOutput:
    """Run every spec (saving each trajectory as soon as it is done), then ``conclude``.

    ``conclude(trajectories, out_dir)`` returns the claims and the figure files. On Ctrl-C the
    interrupted run is saved as a partial trajectory, ``summary.json`` is written with
    ``"partial": true`` for what exists, and :class:`ExperimentInterrupted` is raised. A run
    that fails (a :class:`DTCBFError`, ``ArithmeticError`` or ``ValueError``, e.g. a state that
    diverged) is handled the same way and :class:`ExperimentFailed` is raised.

    Before any run, every filter's relative degree is checked at its initial state, so a
    configuration the filter cannot act on raises its ``ValidationError`` (unwrapped) before any
    step is simulated: a configuration error, not a failed run.
    """
    out = Path(out) / experiment
    trajs: dict[str, Trajectory] = {}
    files: list[Path] = []

    def summaries() -> list[dict[str, Any]]:
        by = {s.name: s for s in specs}
        return [
            run_summary(n, tr, u_min=by[n].u_min, u_max=by[n].u_max, adaptive=by[n].adaptive)
            for n, tr in trajs.items()
        ]

    def mark(why: str) -> Path:
        doc = summary_document(experiment, config, summaries(), [], partial=True, stopped=why)
        return write_json(out / "summary.json", doc)

    def keep_partial(partial: Trajectory | None, name: str | None, why: str) -> None:
        with saving():
            if isinstance(partial, Trajectory) and name is not None:
                trajs[name] = partial
                files.append(partial.save(out / f"{name}.npz"))
            files.append(mark(why))

    for spec in specs:  # building-time checks: before any step of any run
        if spec.filter is not None and getattr(spec.filter, "_check_rd", True):
            spec.filter.check_relative_degree(spec.x0)
    stage = "before its first run"
    try:
        # From here on the folder's summary belongs to this invocation: the previous one (if
        # any) is replaced at once by a partial one, so no reader pairs an old summary with
        # new runs.
        with saving():
            mark("in progress: this invocation has not finished (or was killed)")
        for spec in specs:
            stage = f"in run {spec.name!r}"
            meta = {"experiment": experiment, "run": spec.name, "adaptive": spec.adaptive}
            try:
                if spec.filter is not None:  # compiles before the run (and its bar); the
                    with contextlib.suppress(DTCBFError):  # run reports any error itself
                        spec.filter.prepare(spec.x0)
                tr = run_with_progress(f"{experiment} {spec.name}", spec.steps, _runner(spec, meta))
            except SimulationInterrupted as exc:
                keep_partial(exc.trajectory, spec.name, f"run {spec.name!r} interrupted")
                raise ExperimentInterrupted(files) from exc
            except (DTCBFError, ArithmeticError, ValueError) as exc:
                why = f"run {spec.name!r} failed: {type(exc).__name__}: {exc}"
                keep_partial(getattr(exc, "trajectory", None), spec.name, _line(why))
                raise ExperimentFailed(experiment, spec.name, exc, files) from exc
            with saving():
                trajs[spec.name] = tr
                files.append(tr.save(out / f"{spec.name}.npz"))
                mark(f"in progress: {len(trajs)} of {len(specs)} runs done")
            stage = f"after run {spec.name!r} was saved"
        stage = "while concluding (claims and figures)"
        seen = interrupts()
        try:
            claims, figures = conclude(trajs, out)
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # a figure path that is a folder, a full disk, a plot error
            if interrupts() > seen:  # an interrupt re-raised as another error (an import)
                raise KeyboardInterrupt from exc
            keep_partial(None, None, _line(f"concluding failed: {type(exc).__name__}: {exc}"))
            raise ExperimentFailed(experiment, None, exc, files) from exc
    except ExperimentInterrupted:
        raise
    except KeyboardInterrupt as exc:
        keep_partial(None, None, f"interrupted {stage}")
        raise ExperimentInterrupted(files) from exc
    files.extend(figures)
    doc = summary_document(experiment, config, summaries(), claims, partial=False)
    with saving():
        files.append(write_json(out / "summary.json", doc))
    return ExperimentOutput(summary=doc, files=files)


def _line(text: str) -> str:
    return " ".join(text.split())[:300]


def _coerce(current: Any, value: Any, key: str, any_length: bool = False) -> Any:
    from ..errors import ConfigError

    if dataclasses.is_dataclass(current):
        if not isinstance(value, dict):
            raise ConfigError(f"{key} is a group of settings; give an object, got {value!r}")
        return apply_overrides(current, value, prefix=f"{key}.")
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}; expected true or false")
        return value
    if isinstance(current, (int, float)) and not isinstance(current, bool):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} = {value!r}; expected a number like {current!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{key} = {value!r}; expected a finite number")
        if isinstance(current, int):
            if isinstance(value, float) and not value.is_integer():
                raise ConfigError(f"{key} = {value!r}; expected an integer")
            return int(value)
        try:
            return float(value)
        except OverflowError as exc:
            raise ConfigError(f"{key} = {value!r}; expected a finite number") from exc
    if isinstance(current, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r}; expected a string like {current!r}")
        return value
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} = {value!r}; expected a list like {list(current)!r}")
        if current and len(value) != len(current) and not any_length:
            raise ConfigError(f"{key} has {len(value)} entries, expected {len(current)}")
        template = current[0] if current else 0.0
        return tuple(_coerce(template, v, f"{key}[{i}]") for i, v in enumerate(value))
    if isinstance(current, dict):
        if not isinstance(value, dict):
            raise ConfigError(f"{key} = {value!r}; expected an object like {current!r}")
        out = dict(current)
        for k, v in value.items():
            if k not in current:
                raise ConfigError(f"{key}.{k} is not a known entry; known: {', '.join(current)}")
            out[k] = _coerce(current[k], v, f"{key}.{k}")
        return out
    return value


def apply_overrides(config: Any, overrides: dict[str, Any], *, prefix: str = "") -> Any:
    """A copy of the frozen ``config`` with ``overrides`` applied (nested groups as dicts).

    Raises:
        ConfigError: for an unknown key or a value of the wrong type, naming the key.
    """
    from ..errors import ConfigError

    if not isinstance(overrides, dict):
        raise ConfigError(f"configuration must be an object of settings, got {overrides!r}")
    fields = {f.name: f for f in dataclasses.fields(config)}
    changes = {}
    for key, value in overrides.items():
        if key not in fields:
            raise ConfigError(
                f"{prefix}{key} is not a setting of this experiment; known: {', '.join(sorted(fields))}"
            )
        # a list setting of any length declares it: field(..., metadata={"any_length": True})
        free = bool(fields[key].metadata.get("any_length", False))
        changes[key] = _coerce(getattr(config, key), value, f"{prefix}{key}", free)
    try:
        return dataclasses.replace(config, **changes)
    except ConfigError:  # from the configuration's own checks: it names the key already
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid configuration: {exc}") from exc


def parse_assignments(items: Sequence[str]) -> dict[str, Any]:
    """``["arm.steps=200", "u1_mins=[-400]"]`` -> nested dict; values are JSON (or bare strings)."""
    import json

    from ..errors import ConfigError

    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. --set arm.steps=200")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except ValueError:  # not JSON (JSONDecodeError), or an integer too long to read
            value = raw
        except RecursionError as exc:
            raise ConfigError(
                f"--set {key.strip()}=...: the JSON value is nested too deeply to read"
            ) from exc
        set_dotted(out, key.strip(), value, f"--set {item!r}")
    return out


def merge_settings(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """``a`` updated by ``b``, nested groups merged key by key."""
    out = dict(a)
    for k, v in b.items():
        both = isinstance(v, dict) and isinstance(out.get(k), dict)
        out[k] = merge_settings(out[k], v) if both else v
    return out


def set_dotted(out: dict[str, Any], key: str, value: Any, where: str) -> None:
    """``out["a"]["b"] = value`` for ``key = "a.b"`` (groups created as needed); ``where``
    names the setting in the errors."""
    from ..errors import ConfigError

    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"{where}: empty part in the key {key!r}")
    node = out
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{where}: {p} is set both as a value and as a group")
    node[parts[-1]] = value
