"""Feasibility maps: where the paper's filters stay feasible, over their gains and bounds.

Two maps, each a :func:`dtcbf.sweep` of full closed loops:

* **V-D** (``hocbf``): infeasible steps and the largest violation over ``(gamma1, gamma2)`` of
  the joint-limit barrier ``h1`` (the other barriers as in Sec. V-D);
* **V-E** (``adaptive``): infeasible steps over ``(u1_min, gamma2)``, the fixed-gain DT-CBF with
  ``gammas = (gamma1*, gamma2)`` beside the adaptive one with ``gamma2* = gamma2`` (the paper's
  question: where does the adaptive DT-CBF buy feasibility on this arm?).

``dtcbf reproduce maps --out DIR`` writes ``DIR/maps/``: the table (``maps.parquet`` or
``maps.csv``: one row per run, a ``map`` column), one figure per map, and ``summary.json`` in
the experiments' schema with each map as a run. Not part of ``reproduce all`` (it runs
``2 x 25 + 25`` closed loops of 2000 steps).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..io import atomic_write
from .common import Claim, ExperimentOutput, finite_or_none, save_figure, summary_document

DESCRIPTION = "feasibility maps over the gains of V-D's h1 and over (u1_min, gamma2) of V-E"


def _axis(*values: float) -> Any:
    """A map axis: a list setting of any length."""
    return field(default=tuple(values), metadata={"any_length": True})


@dataclass(frozen=True)
class Config:
    steps: int = 2000
    vd_gamma1: tuple[float, ...] = _axis(0.1, 0.3, 0.5, 0.7, 0.9)
    vd_gamma2: tuple[float, ...] = _axis(0.1, 0.3, 0.5, 0.7, 0.9)
    ve_u1_min: tuple[float, ...] = _axis(-400.0, -350.0, -300.0, -250.0, -200.0)  # [N m]
    ve_gamma2: tuple[float, ...] = _axis(0.02, 0.05, 0.1, 0.2, 0.4)
    workers: int = 0  # processes; 0: one per CPU

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and len(v) == 0:
                raise ConfigError(f"{f.name} = []; give at least one value")
        if self.steps < 1 or self.workers < 0:
            raise ConfigError("steps must be >= 1 and workers >= 0")


def _grid(rows: list[dict], x: str, y: str, xs: tuple, ys: tuple, key: str) -> np.ndarray:
    """``rows``' ``key`` on the ``(len(ys), len(xs))`` grid of their ``x``/``y`` values."""
    M = np.full((len(ys), len(xs)), np.nan)
    for r in rows:
        M[ys.index(r[y]), xs.index(r[x])] = r[key]
    return M


def _heat(ax: Any, M: np.ndarray, xs: tuple, ys: tuple, title: str, xlabel: str, ylabel: str,
          top: float):  # fmt: skip
    im = ax.imshow(M, origin="lower", cmap="magma_r", aspect="auto", vmin=0.0, vmax=top)
    ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
    ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            ax.text(j, i, f"{M[i, j]:.0f}", ha="center", va="center", fontsize=8,
                    color="white" if M[i, j] > 0.5 * top else "black")  # fmt: skip
    ax.set(title=title, xlabel=xlabel, ylabel=ylabel)
    return im


def run(out: Path, *, config: Config | None = None, fmt: str = "png") -> ExperimentOutput:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from ..sim.sweeps import sweep, write_table
    from .adaptive import Config as AdaptiveConfig
    from .adaptive import run_label

    cfg = config or Config()
    folder = Path(out) / "maps"
    workers = cfg.workers or None
    g1s, g2s = tuple(cfg.vd_gamma1), tuple(cfg.vd_gamma2)
    vd = sweep(
        "hocbf", grid={"gammas.h1": [[a, b] for b in g2s for a in g1s]}, runs=["hocbf"],
        settings={"arm.steps": cfg.steps}, workers=workers,
    )  # fmt: skip
    for r in vd.rows:
        r["gamma1"], r["gamma2"] = json.loads(r["gammas.h1"])
    g1_star = AdaptiveConfig().gamma1_star
    us, gs = tuple(cfg.ve_u1_min), tuple(cfg.ve_gamma2)
    grid_u = [[u] for u in us]
    fixed = sweep(
        "adaptive", grid={"u1_mins": grid_u, "fixed_gammas": [[g1_star, g] for g in gs]},
        runs=[f"fixed-{run_label(u)}" for u in us], settings={"arm.steps": cfg.steps},
        workers=workers,
    )  # fmt: skip
    adapt = sweep(
        "adaptive", grid={"u1_mins": grid_u, "gamma2_star": list(gs)},
        runs=[f"adaptive-{run_label(u)}" for u in us], settings={"arm.steps": cfg.steps},
        workers=workers,
    )  # fmt: skip
    for r in fixed.rows:
        r["u1_min"], r["gamma2"] = json.loads(r["u1_mins"])[0], json.loads(r["fixed_gammas"])[1]
    for r in adapt.rows:
        r["u1_min"] = json.loads(r["u1_mins"])[0]
        r["gamma2"] = r["gamma2_star"]
    tables = {"vd_h1_gammas": vd.rows, "ve_fixed": fixed.rows, "ve_adaptive": adapt.rows}
    rows = [{"map": m, **r} for m, rs in tables.items() for r in rs]
    files = [write_table(folder, rows, stem="maps")]

    V = _grid(vd.rows, "gamma1", "gamma2", g1s, g2s, "infeasible_steps")
    fig = Figure(figsize=(5.2, 4.2))
    ax = fig.add_subplot()
    fig.colorbar(_heat(ax, V, g1s, g2s, f"V-D: infeasible steps of {cfg.steps} (h1's gains)",
                       "gamma1 of h1", "gamma2 of h1", max(np.nanmax(V), 1.0)), ax=ax)  # fmt: skip
    fig.tight_layout()
    files.append(save_figure(fig, folder / f"map_vd_h1_gammas.{fmt}"))
    F = _grid(fixed.rows, "u1_min", "gamma2", us, gs, "infeasible_steps")
    A = _grid(adapt.rows, "u1_min", "gamma2", us, gs, "infeasible_steps")
    fig = Figure(figsize=(9.5, 4.0))
    axes = fig.subplots(1, 2, sharey=True)
    top = max(np.nanmax(F), np.nanmax(A), 1.0)
    for ax, M, what in ((axes[0], F, "fixed gains (gamma1*, gamma2)"),
                        (axes[1], A, "adaptive, gamma2* = gamma2")):  # fmt: skip
        im = _heat(ax, M, us, gs, f"V-E {what}", "u1_min [N m]", "gamma2", top)
    fig.colorbar(im, ax=axes)
    files.append(save_figure(fig, folder / f"map_ve_fixed_vs_adaptive.{fmt}"))

    def entry(name: str, rs: list[dict], adaptive: bool) -> dict[str, Any]:
        """A map as a run of the experiments' schema: its runs' steps and infeasible steps
        summed, the worst violations, the median of the runs' median step times."""
        firsts = [r["first_infeasible_step"] for r in rs if r["first_infeasible_step"] is not None]
        medians = [r["solve_time_us.median"] for r in rs if r["solve_time_us.median"] is not None]
        p99s = [r["solve_time_us.p99"] for r in rs if r["solve_time_us.p99"] is not None]
        return {
            "name": name, "adaptive": adaptive, "steps": int(sum(r["steps"] for r in rs)),
            "partial": False, "points": len(rs),
            "infeasible_points": sum(1 for r in rs if r["infeasible_steps"]),
            "infeasible_steps": int(sum(r["infeasible_steps"] for r in rs)),
            "first_infeasible_step": min(firsts) if firsts else None,
            "max_violation": max([r["max_violation"] for r in rs], default=0.0),
            "max_input_violation": max([r["max_input_violation"] for r in rs], default=0.0),
            "solve_time_us": {
                "median": float(np.median(medians)) if medians else None,
                "p99": max(p99s) if p99s else None,
            },
        }  # fmt: skip

    runs = [entry("vd_h1_gammas", vd.rows, False), entry("ve_fixed", fixed.rows, False),
            entry("ve_adaptive", adapt.rows, True)]  # fmt: skip
    cells = len(us) * len(gs)
    better = int(np.sum(A < F))
    worse = int(np.sum(A > F))
    claims = [
        Claim(
            4,
            "V-E maps: the adaptive DT-CBF has no more infeasible steps than the fixed-gain one "
            "at every (u1_min, gamma2) of the map.",
            bool(worse == 0),
            f"adaptive fewer infeasible steps at {better} of {cells} cells, more at {worse}; "
            f"infeasible cells: fixed {int(np.sum(F > 0))}, adaptive {int(np.sum(A > 0))}",
        )
    ]
    doc = summary_document("maps", cfg, finite_or_none(runs), claims, partial=False)
    text = json.dumps(doc, indent=2)
    files.append(atomic_write(folder / "summary.json", lambda fh: fh.write(text.encode())))
    return ExperimentOutput(doc, files)
