"""Sec. V-D (Figs. 1-2): high-order DT-CBFs keep the 3-link arm within its joint limits.

Barriers (29) ``h1, h2, b2, b3`` of relative degree 2 with linear class-K gains, torque bounds,
problem (19) without the CLF. Also runs the PD loop unfiltered for comparison.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..constraints.cbf import HighOrderCBF
from ..errors import ConfigError
from ..filter.safety_filter import SafetyFilter
from ..plotting import plot_inputs, plot_states
from ..sim.simulation import Trajectory
from .arm import ArmSetup, build_system, initial_state, limit_barrier, pd_nominal, reference
from .common import Claim, ExperimentOutput, RunSpec, execute, save_figure

NAME = "hocbf"
DESCRIPTION = "Sec. V-D (Figs. 1-2): joint limits of the 3-link arm by high-order DT-CBFs"

# Active-constraint threshold on a row value psi_2 (rad) for the claim about u vs u_nom.
ACTIVE_TOL = 1e-8
# The paper says "most of the time"; we read that as at least this share of the active steps.
MOST = 0.9
# The joint-limit barriers of eq. (29): h_i = q_i,max - q_i and b_i = q_i - q_i,min.
BARRIER_NAMES = ("h1", "h2", "h3", "b1", "b2", "b3")


@dataclass(frozen=True)
class Config:
    arm: ArmSetup = field(default_factory=ArmSetup)
    gammas: dict[str, tuple[float, float]] = field(
        default_factory=lambda: {
            "h1": (0.9, 0.1),
            "h2": (0.9, 0.1),
            "b2": (0.2, 0.8),
            "b3": (0.2, 0.8),
        }
    )

    def __post_init__(self) -> None:
        # The gain values themselves (0 < gamma <= 1) are checked by HighOrderCBF.
        if not isinstance(self.gammas, dict):
            raise ConfigError(
                f"gammas = {self.gammas!r}; give an object of barrier name -> [gamma1, gamma2], "
                'e.g. {"h1": [0.9, 0.1]}'
            )
        for name, pair in self.gammas.items():
            if name not in BARRIER_NAMES:
                raise ConfigError(
                    f"gammas.{name} is not a joint-limit barrier; use {', '.join(BARRIER_NAMES)}"
                )
            ok = isinstance(pair, (tuple, list)) and len(pair) == 2
            if not ok or not all(
                isinstance(g, (int, float)) and not isinstance(g, bool) for g in pair
            ):
                raise ConfigError(
                    f"gammas.{name} = {pair!r}; give a pair of class-K gains (gamma1, gamma2), "
                    "e.g. [0.9, 0.1] (the barriers have relative degree 2)"
                )


def make_filter(cfg: Config, system) -> SafetyFilter:
    cbfs = [HighOrderCBF(limit_barrier(n, cfg.arm), gammas=g) for n, g in cfg.gammas.items()]
    return SafetyFilter(system, cbfs, u_min=cfg.arm.u_min, u_max=cfg.arm.u_max)


def _direction_evidence(tr: Trajectory) -> tuple[bool, str]:
    """When an upper (lower) joint constraint is active, is u_i below (above) u_nom_i?

    Held only if some constraint was active at all: a claim about active constraints that
    were never active has not been tested.
    """
    parts, ok, tested = [], True, False
    for name, row in tr.constraints.items():
        bar = name[name.index("[") + 1 : -1]
        i = int(bar[1:]) - 1
        active = np.abs(row) <= ACTIVE_TOL
        n = int(active.sum())
        if n == 0:
            parts.append(f"{bar}: never active")
            continue
        tested = True
        du = tr.u[active, i] - tr.u_nom[active, i]
        good = int(np.sum(du <= 0)) if bar[0] == "h" else int(np.sum(du >= 0))
        ok = ok and good >= MOST * n
        parts.append(
            f"{bar}: u{i + 1} {'<=' if bar[0] == 'h' else '>='} u_nom{i + 1} at {good}/{n} active steps"
        )
    if not tested:
        parts.append(
            "no joint constraint was active at any step, so the claim was not tested (not held)"
        )
    return ok and tested, "; ".join(parts)


def run_specs(cfg: Config) -> list[RunSpec]:
    """The experiment's closed-loop runs for ``cfg`` (what ``reproduce`` and ``sweep`` run)."""
    a = cfg.arm
    system = build_system(a)
    flt = make_filter(cfg, system)
    x0, nominal = initial_state(), pd_nominal(a)
    barriers = [limit_barrier(n, a) for n in cfg.gammas]
    return [
        RunSpec("hocbf", system, flt, x0, a.steps, nominal, a.u_min, a.u_max),
        RunSpec(
            "unfiltered", system, None, x0, a.steps, nominal, a.u_min, a.u_max, barriers=barriers
        ),
    ]


def run(out: Path, *, config: Config | None = None, fmt: str = "png") -> ExperimentOutput:
    cfg = config or Config()
    a = cfg.arm
    specs = run_specs(cfg)

    def conclude(trajs: dict[str, Trajectory], out_dir: Path):
        h, free = trajs["hocbf"], trajs["unfiltered"]
        mins = {k: float(v.min()) for k, v in h.barriers.items()}
        lo, hi = np.asarray(a.u_min), np.asarray(a.u_max)
        u_viol = float(max(np.max(lo - h.u), np.max(h.u - hi), 0.0))
        # the applied torques are clipped into the bounds after the check; what the QP itself
        # returned is recorded per step, and may exceed a bound only by the tolerance
        raw = h.values.get("input_violation", np.zeros(0))
        u_raw = float(np.max(raw, initial=0.0))
        u_allowed = float(np.min(1e-9 * 0.5 * (hi - lo)))
        joints_ok = all(v >= -1e-9 for v in mins.values())
        direction_ok, direction = _direction_evidence(h)
        claims = [
            Claim(
                1,
                "V-D: all four joint constraints and all torque bounds hold at every step.",
                bool(joints_ok and u_viol <= 0.0 and u_raw <= u_allowed),
                f"min barrier over {h.steps} steps: "
                + ", ".join(f"{k} = {v:.3g}" for k, v in mins.items())
                + f"; max torque-bound violation {u_viol:.3g} N m (the solver's own output: "
                + f"{u_raw:.3g} N m, tolerance {u_allowed:.3g}); "
                + "unfiltered PD: "
                + ", ".join(f"{k} = {v.min():.3g}" for k, v in free.barriers.items()),
            ),
            Claim(
                2,
                "V-D: the filter stays feasible at every step.",
                bool(h.feasible.all()),
                f"{int((~h.feasible).sum())} infeasible steps of {h.steps}"
                + (
                    f", first at k = {int(h.infeasible_steps[0])}"
                    if h.infeasible_steps.size
                    else ""
                ),
            ),
            Claim(
                3,
                "V-D: when an upper (lower) joint constraint is active, u is pulled below (above) u_nom "
                f"'most of the time' (read as at least {MOST:.0%} of the active steps, |psi2| <= {ACTIVE_TOL:g}).",
                direction_ok,
                direction,
            ),
        ]
        labels = ["q1 [rad]", "q2 [rad]", "q3 [rad]"]
        fig = plot_states(
            h, [0, 1, 2], labels=labels, reference=reference, lower=a.q_min, upper=a.q_max,
            title="Fig. 1: joint angles with high-order DT-CBFs (stand-in arm)",
        )  # fmt: skip
        files = [save_figure(fig, out_dir / f"fig1_joint_angles.{fmt}")]
        fig = plot_inputs(
            h, labels=["u1 [N m]", "u2 [N m]", "u3 [N m]"], lower=a.u_min, upper=a.u_max,
            title="Fig. 2: torques with high-order DT-CBFs (stand-in arm)",
        )  # fmt: skip
        files.append(save_figure(fig, out_dir / f"fig2_torques.{fmt}"))
        return claims, files

    return execute(NAME, cfg, specs, Path(out), conclude)
