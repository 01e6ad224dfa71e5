"""The paper's Example 1 (eq. (13)-(15), (20)-(21)): an output of relative degree 2.

``x_{k+1} = A x_k + [0, b]^T u_k``, ``y = x_1``, safe set ``M - y >= 0``. A first-order DT-CBF
cannot act on it (the input does not appear in (15)); the second-order DT-CBF of (20) can.
The nominal PD input drives ``y`` towards ``y_ref > M``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..constraints.barriers import upper_limit
from ..constraints.cbf import HighOrderCBF
from ..errors import ConfigError, RelativeDegreeError
from ..filter.safety_filter import SafetyFilter
from ..plotting import new_figure, plot_inputs
from ..sim.simulation import Trajectory
from ..systems.discrete import LinearSystem
from .common import Claim, ExperimentOutput, RunSpec, execute, save_figure

NAME = "example1"
DESCRIPTION = "Example 1 (eq. (13)-(21)): relative degree 2 output, first- vs second-order DT-CBF"


@dataclass(frozen=True)
class Config:
    """Example 1 settings. The paper gives no numbers; these make a damped double integrator
    (``C B = 0``, ``C A B = a12 b != 0``) with ``b a12 > 0``, so (21) is an upper bound on u."""

    a11: float = 1.0
    a12: float = 0.1
    a21: float = 0.0
    a22: float = 0.98
    b: float = 0.1
    M: float = 1.0
    gamma1: float = 0.3
    gamma2: float = 0.2
    u_min: float = -2.0
    u_max: float = 2.0
    y_ref: float = 1.5
    kp: float = 4.0
    kd: float = 3.0
    steps: int = 300
    dt: float = 0.1

    def __post_init__(self) -> None:
        # The gammas are checked by HighOrderCBF (0 < gamma <= 1) when the filter is built.
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "steps":
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise ConfigError(
                        f"steps = {v!r}; it must be an integer >= 1 (e.g. --set steps=300)"
                    )
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(
                    f"{f.name} = {v!r}; it must be a finite number (default {f.default!r})"
                )
        if not self.dt > 0:
            raise ConfigError(f"dt = {self.dt!r}; the sampling time must be > 0 (e.g. 0.1)")
        if not self.u_min <= self.u_max:
            raise ConfigError(
                f"u_min = {self.u_min!r} > u_max = {self.u_max!r}; the input bounds need "
                "u_min <= u_max (swap them?)"
            )


def build(cfg: Config):
    """The system, the barrier ``M - y``, the initial state and the PD nominal of Example 1."""
    A = np.array([[cfg.a11, cfg.a12], [cfg.a21, cfg.a22]])
    system = LinearSystem(A, np.array([[0.0], [cfg.b]]), dt=cfg.dt, name="example 1")
    barrier = upper_limit(0, cfg.M, name="M-y")
    x0 = np.zeros(2)

    def nominal(k: int, x: np.ndarray) -> np.ndarray:
        return np.array([cfg.kp * (cfg.y_ref - x[0]) - cfg.kd * x[1]])

    return system, barrier, x0, nominal


def make_filter(cfg: Config, system, barrier) -> SafetyFilter:
    """The second-order DT-CBF (20) with the input bounds."""
    cbf = HighOrderCBF(barrier, gammas=(cfg.gamma1, cfg.gamma2))
    return SafetyFilter(system, [cbf], u_min=[cfg.u_min], u_max=[cfg.u_max])


def run_specs(cfg: Config) -> list[RunSpec]:
    """The experiment's closed-loop runs for ``cfg`` (what ``reproduce`` and ``sweep`` run)."""
    system, barrier, x0, nominal = build(cfg)
    flt = make_filter(cfg, system, barrier)
    lo, hi = [cfg.u_min], [cfg.u_max]
    return [
        RunSpec("hocbf", system, flt, x0, cfg.steps, nominal, u_min=lo, u_max=hi),
        RunSpec("unfiltered", system, None, x0, cfg.steps, nominal, lo, hi, barriers=[barrier]),
    ]


def run(out: Path, *, config: Config | None = None, fmt: str = "png") -> ExperimentOutput:
    cfg = config or Config()
    system, barrier, x0, nominal = build(cfg)

    # The first-order DT-CBF of Definition 5 must be rejected: eq. (15) has no u in it.
    try:
        SafetyFilter(system, [HighOrderCBF(barrier, gammas=(cfg.gamma1,))]).check_relative_degree(
            x0
        )
        raised, detected = False, None
    except RelativeDegreeError as exc:
        raised, detected = True, exc.detected

    specs = run_specs(cfg)

    def conclude(trajs: dict[str, Trajectory], out_dir: Path):
        h, free = trajs["hocbf"], trajs["unfiltered"]
        claims = [
            Claim(
                1,
                "A first-order DT-CBF cannot constrain an output of relative degree 2 (eq. (15)).",
                bool(raised and detected == 2),
                f"RelativeDegreeError raised: {raised}; detected relative degree: {detected}",
            ),
            Claim(
                2,
                "The second-order DT-CBF (20) keeps M - y >= 0 at every step within the input bounds.",
                bool(h.feasible.all() and h.barriers["M-y"].min() >= -1e-9),
                f"{int((~h.feasible).sum())} infeasible steps of {h.steps}; "
                f"min(M - y) = {h.barriers['M-y'].min():.3g} filtered, "
                f"{free.barriers['M-y'].min():.3g} unfiltered",
            ),
        ]
        fig, axes = new_figure(2)
        for name, tr in trajs.items():
            axes[0].plot(tr.t, tr.x[:, 0], label=name)
        axes[0].axhline(cfg.M, color="k", ls="--", lw=1, label="M")
        axes[0].set_ylabel("y = x1")
        axes[0].legend(fontsize=7)
        for key in ("psi1[M-y]", "psi2[M-y]"):
            axes[1].plot(h.t[: h.steps], h.values[key], label=key)
        axes[1].axhline(0.0, color="k", lw=0.8)
        axes[1].set_ylabel("psi(x_k)")
        axes[1].set_xlabel("t [s]")
        axes[1].legend(fontsize=7)
        fig.suptitle("Example 1: second-order DT-CBF on M - y")
        files = [save_figure(fig, out_dir / f"example1_output.{fmt}")]
        fig = plot_inputs(h, lower=[cfg.u_min], upper=[cfg.u_max], title="Example 1: input")
        files.append(save_figure(fig, out_dir / f"example1_input.{fmt}"))
        return claims, files

    return execute(NAME, cfg, specs, Path(out), conclude)
