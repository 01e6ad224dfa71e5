"""Parameter sweeps: many closed-loop runs of an experiment, one table row per run.

:func:`sweep` runs an experiment (``example1``, ``hocbf``, ``adaptive``) at every point of a
grid, or at random points of a box, over any of its settings (dotted keys, as ``--set`` takes
them: ``gammas.h1``, ``arm.steps``, ``u1_mins``, ``gamma2_star`` ...), and records for each of
its closed-loop runs

* the point (one column per parameter; a list value as JSON text),
* feasibility: ``infeasible_steps``, ``first_infeasible_step``,
* safety: ``max_violation`` (max over k and barriers of ``max(0, -h(x_k))``),
  ``min_barrier.<h>``, ``max_input_violation``,
* intervention: ``mean_intervention`` and ``max_intervention`` (``||u_k - u_nom,k||``),
* step time: ``solve_time_us.median``, ``solve_time_us.p99``.

Every point is checked before any run starts (an unknown key, an empty grid, a value the
experiment's configuration or its filter rejects: one :class:`~dtcbf.errors.ConfigError`
naming the point). Runs go to a process pool over the cores (``workers``); each finished row
is written at once, atomically, to ``DIR/rows/``, so an interrupted sweep (Ctrl-C, a killed
worker) loses nothing, and ``resume=True`` skips the rows already there -- only when they are
this sweep's (the same spec; every file checked: :mod:`dtcbf.sim.sweep_store`). The table is
``DIR/sweep.parquet`` (pyarrow) or, without pyarrow, ``DIR/sweep.csv``; both load with pandas.
Rows are deterministic except the step times: whichever way a sweep ran, the same points give
the same rows.

The filtered runs of up to :data:`CHUNK` consecutive points are advanced together
(:func:`dtcbf.simulate_batch`: one compiled call per step for all of them, each point's
numbers its own); a scenario's results do not depend on which others share its batch, so the
chunking (local pool or Dask) does not change a row. ``batch=False`` runs every point alone
(the same rows to rounding: the plant of a batched step is the compiled prediction).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import warnings
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DTCBFError
from ..io import atomic_write
from .sweep_store import SweepStore, spec_identity, unwritable

__all__ = ["sweep", "SweepResult", "points", "CHUNK"]

CHUNK = 32  # points advanced together in one task (batch=True)
POINT_BYTES = 8192  # memory of one point's rows (a few runs of about 20 cells), generously
MAX_POINTS = 10**7  # a sweep's points at most (checking them alone takes hours)


@dataclass(frozen=True)
class SweepResult:
    """What :func:`sweep` produced: the rows (dicts, in point order, then run order), the
    table's path (``None`` without ``out``), how many points this call ran and how many it
    resumed from disk."""

    rows: list[dict[str, Any]]
    table: Path | None
    computed: int
    resumed: int = 0

    def to_pandas(self) -> Any:
        import pandas as pd

        return pd.DataFrame(self.rows)


def points(
    grid: dict[str, Sequence[Any]] | None = None,
    sample: dict[str, Sequence[float]] | None = None,
    n: int | None = None,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """The sweep's points: the product of ``grid``'s value lists (in the order given), or
    ``n`` uniform random points of ``sample``'s ``[lo, hi]`` ranges (seeded)."""
    if (grid is None) == (sample is None):
        raise ConfigError("give a grid ({key: [values]}) or a sample ({key: [lo, hi]}), not both")
    if grid is not None:
        if not isinstance(grid, dict) or not grid:
            raise ConfigError('grid is empty; give {key: [values]}, e.g. {"gammas.h1": [...]}')
        for key, values in grid.items():
            if not isinstance(values, (list, tuple)) or len(values) == 0:
                raise ConfigError(f"grid.{key} = {values!r}; give a non-empty list of values")
        _refuse_too_many(math.prod(len(v) for v in grid.values()), "grid")
        keys = list(grid)
        return [dict(zip(keys, combo)) for combo in itertools.product(*grid.values())]
    assert sample is not None
    if not isinstance(sample, dict) or not sample:
        raise ConfigError('sample is empty; give {key: [lo, hi]}, e.g. {"gamma2_star": [0, 1]}')
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ConfigError(f"n = {n!r}; a sample needs the number of points, an integer >= 1")
    _refuse_too_many(n, "sample")
    ranges = {}
    for key, rng in sample.items():
        ok = isinstance(rng, (list, tuple)) and len(rng) == 2
        if ok:
            lo, hi = rng
            ok = all(isinstance(v, (int, float)) and math.isfinite(v) for v in (lo, hi)) and lo < hi
        if not ok:
            raise ConfigError(f"sample.{key} = {rng!r}; give [lo, hi] with finite lo < hi")
        ranges[key] = (float(rng[0]), float(rng[1]))
    gen = np.random.default_rng(seed)
    U = gen.uniform(size=(n, len(ranges)))
    return [{k: lo + u * (hi - lo) for (k, (lo, hi)), u in zip(ranges.items(), row)} for row in U]


def _refuse_too_many(count: int, what: str) -> None:
    """Refuse a sweep of ``count`` points whose rows cannot be held in memory (each point's
    rows take about :data:`POINT_BYTES`), or beyond :data:`MAX_POINTS`, with the number."""
    from .simulation import available_memory, format_bytes

    have = available_memory()
    limit = MAX_POINTS if have is None else min(MAX_POINTS, have // POINT_BYTES)
    if count > limit:
        need = f"about {format_bytes(count * POINT_BYTES)} for its rows"
        room = f"{format_bytes(have)} of memory available" if have is not None else "memory"
        raise ConfigError(
            f"the {what} has {count:.3g} points, more than {limit:,} ({need}, {room}; every "
            "point is also checked and run, at about a millisecond each or more); sweep fewer "
            "points, e.g. a coarser grid or a sample of n points"
        )


def _nested(flat: dict[str, Any]) -> dict[str, Any]:
    from ..experiments.common import set_dotted

    out: dict[str, Any] = {}
    for key, value in flat.items():
        set_dotted(out, key, value, key)
    return out


def _config(experiment: str, overrides: dict[str, Any]) -> Any:
    from ..experiments import get
    from ..experiments.common import apply_overrides

    module = get(experiment)
    return apply_overrides(module.Config(), overrides)


def _label(value: Any) -> Any:
    """A parameter's value as a table cell: numbers and strings as they are, anything else
    (lists, tuples) as JSON text."""
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    return json.dumps(value)


def _run_points(
    experiment: str, overrides: list[dict[str, Any]], runs: list[str] | None, batch: bool = True
) -> list[list[dict]]:
    """The rows of each point: its runs simulated and summarised (in a worker process). With
    ``batch``, the points' filtered runs are advanced together (:func:`dtcbf.simulate_batch`:
    the same results to rounding, one compiled call per step for all of them)."""
    # a run that diverges is reported by the library (a non-finite state, named): NumPy's
    # own overflow warnings on the way there are not printed
    with warnings.catch_warnings(), np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        return _run_points_quietly(experiment, overrides, runs, batch)


def _run_points_quietly(
    experiment: str, overrides: list[dict[str, Any]], runs: list[str] | None, batch: bool
) -> list[list[dict]]:
    from .batch import simulate_batch
    from .simulation import simulate

    module = __import__(f"dtcbf.experiments.{experiment}", fromlist=["run_specs"])
    specs = []
    for p, ov in enumerate(overrides):
        for spec in module.run_specs(_config(experiment, ov)):
            if runs is None or spec.name in runs:
                specs.append((p, spec))
    trajs: dict[int, Any] = {}
    together: dict[int, list[int]] = {}  # steps -> the specs batched together
    for j, (_, spec) in enumerate(specs):
        if batch and spec.filter is not None and spec.barriers is None:
            together.setdefault(spec.steps, []).append(j)
        else:
            trajs[j] = simulate(
                spec.system, spec.filter, spec.x0, steps=spec.steps, nominal=spec.nominal,
                barriers=spec.barriers,
            )  # fmt: skip
    for steps, js in together.items():
        batched = simulate_batch(
            [specs[j][1].filter for j in js], [specs[j][1].x0 for j in js], steps=steps,
            nominal=[specs[j][1].nominal for j in js],
        )  # fmt: skip
        trajs.update(zip(js, batched))
    out: list[list[dict]] = [[] for _ in overrides]
    for j, (p, spec) in enumerate(specs):
        out[p].append(_row(spec, trajs[j]))
    return out


def _row(spec: Any, tr: Any) -> dict[str, Any]:
    from ..experiments.common import run_summary

    s = run_summary(spec.name, tr, u_min=spec.u_min, u_max=spec.u_max, adaptive=spec.adaptive)
    du = np.linalg.norm(tr.u - tr.u_nom, axis=1) if tr.steps else np.zeros(0)
    row = {
        "run": spec.name,
        "adaptive": s["adaptive"],
        "steps": s["steps"],
        "infeasible_steps": s["infeasible_steps"],
        "first_infeasible_step": s["first_infeasible_step"],
        "max_violation": s["max_violation"],
        "max_input_violation": s["max_input_violation"],
        "mean_intervention": float(np.mean(du)) if du.size else 0.0,
        "max_intervention": float(np.max(du)) if du.size else 0.0,
        "solve_time_us.median": s["solve_time_us"]["median"],
        "solve_time_us.p99": s["solve_time_us"]["p99"],
    }
    row.update({f"min_barrier.{k}": v for k, v in s["min_barrier"].items()})
    return row


def _chunks(todo: list[int], n_workers: int, batch: bool) -> list[list[int]]:
    """The points in tasks: one each without batching, else up to :data:`CHUNK` consecutive
    points, at least two tasks per worker when there are enough points."""
    if not batch:
        return [[i] for i in todo]
    size = max(1, min(CHUNK, -(-len(todo) // (2 * max(n_workers, 1)))))
    return [todo[a : a + size] for a in range(0, len(todo), size)]


def sweep(
    experiment: str,
    *,
    grid: dict[str, Sequence[Any]] | None = None,
    sample: dict[str, Sequence[float]] | None = None,
    n: int | None = None,
    seed: int = 0,
    runs: Sequence[str] | None = None,
    settings: dict[str, Any] | None = None,
    out: str | os.PathLike[str] | None = None,
    workers: int | None = None,
    resume: bool = False,
    progress: bool = True,
    client: Any = None,
    batch: bool = True,
) -> SweepResult:
    """Run ``experiment`` at every point of ``grid`` or ``sample`` (module docstring).

    Args:
        experiment: ``"example1"``, ``"hocbf"`` or ``"adaptive"``.
        grid: ``{key: [values]}``, every combination (dotted keys of the experiment's settings).
        sample: ``{key: [lo, hi]}`` with ``n`` points drawn uniformly (``seed``).
        runs: the experiment's runs to keep (default all, e.g. ``["hocbf"]`` drops the
            unfiltered run; ``adaptive``'s are ``fixed-400``, ``adaptive-400`` ... by ``u1_min``).
        settings: fixed overrides for every point (``{"arm.steps": 500}``).
        out: folder for ``rows/`` and the table (``None``: nothing written).
        workers: processes (default one per CPU; ``1`` runs here, without a pool).
        resume: keep the rows already in ``out/rows`` (from the same sweep) and run the rest.
        progress: a progress bar of the points on stderr (tqdm, when installed; shown for
            sweeps longer than a second).
        client: a ``dask.distributed.Client``: the points run on its cluster instead of a
            local pool (the same rows; ``workers`` is then not used).
        batch: advance the filtered runs of up to :data:`CHUNK` points together
            (:func:`dtcbf.simulate_batch`; the same rows to rounding, one compiled call per step
            for all of them); ``False`` runs each point alone.

    Raises:
        ConfigError: a bad spec or point, before any run starts (names it).
    """
    _check_arguments(experiment, seed, workers, runs)
    pts = points(grid, sample, n, seed)
    base = _nested(dict(settings or {}))
    if runs is not None:
        runs = list(runs)
    overrides, runs_at = _checked_points(experiment, pts, base, runs, progress)
    folder = Path(out) if out is not None else None
    cells = [{k: _label(v) for k, v in p.items()} for p in pts]
    store = None
    if folder is not None:
        identity = spec_identity(experiment, grid, sample, n, seed, runs, base, cells)
        store = SweepStore(folder, identity, cells, runs_at)
    done = store.open(resume) if store is not None else {}
    todo = [i for i in range(len(pts)) if i not in done]
    from ..experiments.common import progress_bar

    bar = progress_bar(f"sweep {experiment}", len(pts), unit="point") if progress else None
    record = _Recorder(cells, store, done, bar)
    try:
        if client is not None:
            _execute_dask(client, experiment, overrides, runs, todo, folder, record, batch)
        else:
            _execute(experiment, overrides, runs, todo, workers, folder, record, batch)
    finally:
        if bar is not None:
            bar(len(pts), len(pts))
    rows = [r for i in range(len(pts)) for r in record.rows_of[i]]
    table = None
    if folder is not None:
        try:
            table = write_table(folder, rows)
        except OSError as exc:
            raise unwritable(folder / "sweep.parquet", exc) from exc
    return SweepResult(rows, table, len(todo), len(done))


def _check_arguments(experiment: Any, seed: Any, workers: Any, runs: Any) -> None:
    """:func:`sweep`'s ``experiment``, ``seed``, ``workers`` and ``runs`` checked."""
    from ..experiments import REGISTRY

    if experiment not in REGISTRY:
        raise ConfigError(f"experiment {experiment!r}; choose one of {', '.join(REGISTRY)}")
    for label, value, low in (("seed", seed, 0), ("workers", workers, 1)):
        if value is None and label == "workers":
            continue
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise ConfigError(f"{label} = {value!r}; give an integer >= {low}")
    if runs is not None and (isinstance(runs, str) or not all(isinstance(r, str) for r in runs)):
        raise ConfigError(f'runs = {runs!r}; give a list of run names, e.g. ["hocbf"]')
    if runs is not None and len(runs) == 0:
        raise ConfigError(
            'runs = []: the sweep would record nothing; name the runs to keep (e.g. ["hocbf"]) '
            "or leave runs out for all of them"
        )


def _check_run_memory(spec: Any) -> None:
    """Refuse a run whose trajectory cannot fit in memory (``steps`` named), before any run."""
    from .simulation import barriers_of, check_memory

    bars = spec.barriers if spec.barriers is not None else barriers_of(spec.filter)
    check_memory(spec.steps, spec.system.nx, spec.system.nu, spec.filter, len(bars))


def _checked_points(
    experiment: str, pts: list[dict[str, Any]], base: dict[str, Any], runs: list[str] | None,
    progress: bool = True,
) -> tuple[list[dict[str, Any]], list[list[str]]]:  # fmt: skip
    """Each point's overrides (``base`` and the point merged), every point's configuration and
    filters built once to check them, and ``runs`` checked against the runs they have; with
    the runs each point will record (in order)."""
    from ..experiments.common import merge_settings, progress_bar

    overrides = []
    runs_at: list[list[str]] = []
    seen: list[str] = []
    module = __import__(f"dtcbf.experiments.{experiment}", fromlist=["run_specs"])
    label = f"checking the {experiment} sweep's points"
    bar = progress_bar(label, len(pts), unit="point") if progress else None
    for i, p in enumerate(pts):
        ov = merge_settings(base, _nested(p))
        where = ", ".join(f"{k}={_label(v)}" for k, v in p.items())
        try:
            specs = module.run_specs(_config(experiment, ov))  # builds every filter: checks it
            for spec in specs:
                if runs is None or spec.name in runs:
                    _check_run_memory(spec)
        except DTCBFError as exc:
            raise ConfigError(f"sweep point {i} ({where}): {exc}") from exc
        names = [s.name for s in specs]
        seen += [n for n in names if n not in seen]
        overrides.append(ov)
        runs_at.append([n for n in names if runs is None or n in runs])
        if bar is not None:
            bar(i + 1, len(pts))
    if runs is not None:  # (a run may exist at some points only: adaptive's are named by u1_min)
        unknown = [r for r in runs if r not in seen]
        if unknown:
            raise ConfigError(
                f"runs {unknown} are not runs of {experiment} at any point of the sweep; its "
                f"runs: {', '.join(seen)}"
            )
    return overrides, runs_at


class _Recorder:
    """``record(i, rows)`` as point ``i`` finishes: its rows (with the point's cells) kept in
    ``rows_of`` and written to the sweep's folder (``store``), and the progress bar advanced."""

    def __init__(
        self, cells: list[dict[str, Any]], store: SweepStore | None,
        done: dict[int, list[dict]], bar: Any,
    ) -> None:  # fmt: skip
        self.cells, self.store, self.bar = cells, store, bar
        self.rows_of = dict(done)
        self.finished = len(done)

    def __call__(self, i: int, rows: list[dict]) -> None:
        full = [{"point": i, **self.cells[i], **r} for r in rows]
        self.rows_of[i] = full
        if self.store is not None:
            self.store.write(i, full)
        self.finished += 1
        if self.bar is not None:
            self.bar(self.finished, len(self.cells))


def _execute_dask(
    client: Any,
    experiment: str,
    overrides: list[dict[str, Any]],
    runs: list[str] | None,
    todo: list[int],
    folder: Path | None,
    record: Any,
    batch: bool,
) -> None:
    """Run the points ``todo`` on a Dask cluster; ``record(i, rows)`` as each ends."""
    try:
        from distributed import as_completed as dask_completed
    except ImportError as exc:
        raise ConfigError("client= needs dask.distributed: pip install 'dtcbf[dask]'") from exc
    n_workers = max(len(client.scheduler_info().get("workers", {})), 1)
    futures = {
        client.submit(
            _run_points, experiment, [overrides[i] for i in c], runs, batch, pure=False
        ): c
        for c in _chunks(todo, n_workers, batch)
    }
    try:
        for fut in dask_completed(list(futures)):
            for i, rows in zip(futures[fut], fut.result()):
                record(i, rows)
    except DTCBFError:
        raise
    except Exception as exc:  # a killed worker, a lost scheduler
        kept = f"; the finished rows are in {folder / 'rows'}" if folder else ""
        raise DTCBFError(  # the fix before the folder: a long path may be cut, not the fix
            f"the Dask cluster failed the sweep ({_brief(exc, 80)}); run the sweep again "
            f"with resume=True (--resume) to finish it{kept}"
        ) from exc
    finally:
        client.cancel(list(futures))


def _brief(exc: BaseException, limit: int = 120) -> str:
    """``exc`` as a short one-line text (a cluster's error can be pages long: the fix after
    it must stay on the line)."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _worker_started() -> None:
    """A pool worker leaves at once on Ctrl-C (the terminal sends it to the whole process
    group): the sweep's own process handles the interrupt and keeps the finished rows; a
    worker writes nothing, so nothing of it is lost, and an interrupt inside a callback of
    compiled code is not printed as "Exception ignored"."""
    signal.signal(signal.SIGINT, lambda signum, frame: os._exit(130))


def _execute(
    experiment: str,
    overrides: list[dict[str, Any]],
    runs: list[str] | None,
    todo: list[int],
    workers: int | None,
    folder: Path | None,
    record: Any,
    batch: bool,
) -> None:
    """Run the points ``todo``, here or in a process pool; ``record(i, rows)`` as each ends."""
    n_workers = workers if workers is not None else (os.cpu_count() or 1)
    chunks = _chunks(todo, n_workers if n_workers > 1 else 1, batch)
    if n_workers <= 1 or len(chunks) <= 1:
        for chunk in chunks:
            for i, rows in zip(
                chunk, _run_points(experiment, [overrides[i] for i in chunk], runs, batch)
            ):
                record(i, rows)
    else:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # no fork of a process holding threads
        size = min(n_workers, len(chunks))
        with ProcessPoolExecutor(size, mp_context=ctx, initializer=_worker_started) as pool:
            futures = {
                pool.submit(_run_points, experiment, [overrides[i] for i in c], runs, batch): c
                for c in chunks
            }
            try:
                for fut in as_completed(futures):
                    for i, rows in zip(futures[fut], fut.result()):
                        record(i, rows)
            except BrokenProcessPool as exc:
                kept = f"; the finished rows are in {folder / 'rows'}" if folder else ""
                raise DTCBFError(
                    f"a sweep worker process died ({exc}){kept}; run the sweep again with "
                    "resume=True (--resume) to finish it"
                ) from exc


def write_table(folder: Path, rows: list[dict[str, Any]], stem: str = "sweep") -> Path:
    """The ``rows`` as a table ``folder/<stem>.parquet`` (pyarrow) or, without pyarrow,
    ``folder/<stem>.csv``, written atomically (the columns in order of first appearance); its
    path. Shared with the experiments that write tables (maps, robustness)."""
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        import csv
        import io

        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow(r)
        path = folder / f"{stem}.csv"
        data = buf.getvalue().encode()
        atomic_write(path, lambda fh: fh.write(data))
        return path
    table = pa.table({c: [r.get(c) for r in rows] for c in columns})
    path = folder / f"{stem}.parquet"
    atomic_write(path, lambda fh: pq.write_table(table, fh))
    return path
