"""Robustness: the filter on a model while a different plant moves (beyond the paper).

A DT-CBF's guarantee (forward invariance when every step is feasible) is for the system it
was built on. Here the filter runs on its model while the states come from another plant
(:func:`dtcbf.simulate` with ``filter.system`` not the plant), and the experiment measures what
is lost:

* **arm** -- Sec. V-D's filter (the joint limits of the 3-link stand-in arm by high-order
  DT-CBFs) on the nominal arm, while the plant's link masses are off by each of
  ``mass_errors`` (all three scaled by ``1 + e``);
* **unicycle** -- a circular obstacle (relative degree 2) and speed limits on an Euler model of
  the unicycle, while the plant integrates the continuous unicycle by RK4 (one step of the
  sampling time ``dt``), beside the same filter on the Euler plant itself, for each ``dt``.

``dtcbf reproduce robustness --out DIR`` writes ``DIR/robustness/``: every run's trajectory
(``.npz``), the table (``robustness.parquet`` or ``.csv``: one row per run with its error, the
largest violation, the infeasible steps, the smallest barrier and the model's largest one-step
prediction error), one figure per part and ``summary.json`` in the experiments' schema. Not
part of ``reproduce all``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..constraints.barriers import Barrier, lower_limit, upper_limit
from ..constraints.cbf import HighOrderCBF
from ..errors import ConfigError
from ..filter.safety_filter import SafetyFilter
from ..sim.simulation import Trajectory
from ..systems.discrete import DiscreteSystem
from .arm import ArmSetup, build_system, initial_state, pd_nominal
from .common import Claim, ExperimentOutput, RunSpec, execute, save_figure

NAME = "robustness"
DESCRIPTION = "the filter on its model while the plant differs: arm masses, RK4 unicycle"

# the unicycle: obstacle centre and radius [m], goal [m], bounds of (turn rate, acceleration)
OBSTACLE = (2.0, 0.1, 0.6)
GOAL = (4.0, 0.0)
U_MIN, U_MAX = (-2.0, -3.0), (2.0, 3.0)
V_MAX = 1.5  # [m/s]


def _list(*values: float) -> Any:
    return field(default=tuple(values), metadata={"any_length": True})


@dataclass(frozen=True)
class Config:
    arm_steps: int = 2000
    mass_errors: tuple[float, ...] = _list(-0.2, -0.1, -0.05, 0.0, 0.05, 0.1, 0.2)
    unicycle_time: float = 10.0  # [s] of each unicycle run
    unicycle_dts: tuple[float, ...] = _list(0.05, 0.1, 0.2)  # [s]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and len(v) == 0:
                raise ConfigError(f"{f.name} = []; give at least one value")
        if self.arm_steps < 1:
            raise ConfigError(f"arm_steps = {self.arm_steps}; give at least 1")
        bad = [e for e in self.mass_errors if not -0.9 <= e <= 5.0]
        if bad:
            raise ConfigError(
                f"mass_errors {bad}: a relative error in [-0.9, 5] (e.g. -0.2 for masses 20 % "
                "lighter than the model's)"
            )
        bad = [d for d in self.unicycle_dts if not 0.0 < d <= 1.0]
        if bad or not 0.0 < self.unicycle_time < 1e4:
            raise ConfigError(
                f"unicycle_dts {list(self.unicycle_dts)} and unicycle_time "
                f"{self.unicycle_time}: sampling times in (0, 1] s and a duration in (0, 1e4) s"
            )


def _mass_label(e: float) -> str:
    return f"arm-mass{100 * e:+.0f}%"


def _dt_label(kind: str, dt: float) -> str:
    return f"unicycle-{kind}-dt{dt:g}"


def euler_unicycle(dt: float) -> DiscreteSystem:
    """The unicycle's Euler model: state ``(px, py, theta, v)``, inputs (turn rate,
    acceleration)."""

    def step(x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        px, py, th, v = x[0], x[1], x[2], x[3]
        return np.array(
            [px + dt * v * math.cos(th), py + dt * v * math.sin(th), th + dt * u[0],
             v + dt * u[1]]
        )  # fmt: skip

    return DiscreteSystem(step, nx=4, nu=2, dt=dt, name=f"Euler unicycle (dt = {dt:g} s)")


def rk4_unicycle(dt: float) -> DiscreteSystem:
    """The continuous unicycle, one classical Runge-Kutta step of ``dt`` per sample (the input
    held over the step)."""

    def rate(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([x[3] * math.cos(x[2]), x[3] * math.sin(x[2]), u[0], u[1]])

    def step(x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        k1 = rate(x, u)
        k2 = rate(x + 0.5 * dt * k1, u)
        k3 = rate(x + 0.5 * dt * k2, u)
        k4 = rate(x + dt * k3, u)
        return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    return DiscreteSystem(step, nx=4, nu=2, dt=dt, name=f"RK4 unicycle (dt = {dt:g} s)")


def _obstacle(x: np.ndarray) -> float:
    cx, cy, r = OBSTACLE
    return (x[0] - cx) ** 2 + (x[1] - cy) ** 2 - r**2


def unicycle_filter(model: DiscreteSystem) -> SafetyFilter:
    """The obstacle (m = 2) and the speed limits (m = 1) on ``model``."""
    return SafetyFilter(
        model,
        [
            HighOrderCBF(Barrier(_obstacle, name="obstacle"), gammas=(0.3, 0.3)),
            HighOrderCBF(upper_limit(3, V_MAX, name="v_max"), gammas=(0.5,)),
            HighOrderCBF(lower_limit(3, 0.0, name="v_min"), gammas=(0.5,)),
        ],
        u_min=list(U_MIN),
        u_max=list(U_MAX),
    )


def unicycle_nominal(k: int, x: np.ndarray) -> np.ndarray:
    """Go to the goal: turn towards it, speed towards ``min(1.2, distance)``."""
    heading = math.atan2(GOAL[1] - x[1], GOAL[0] - x[0])
    err = math.atan2(math.sin(heading - x[2]), math.cos(heading - x[2]))
    dist = math.hypot(GOAL[0] - x[0], GOAL[1] - x[1])
    return np.array([3.0 * err, 2.0 * (min(1.2, dist) - x[3])])


def run_specs(cfg: Config) -> list[RunSpec]:
    """Every run: the arm under each mass error, the unicycle's Euler and RK4 plants per dt."""
    from .hocbf import Config as HocbfConfig
    from .hocbf import make_filter

    base = HocbfConfig()
    arm = ArmSetup(**{**base.arm.__dict__, "steps": cfg.arm_steps})
    model = build_system(arm)
    specs = []
    for e in cfg.mass_errors:
        plant_setup = ArmSetup(**{**arm.__dict__, "masses": tuple((1 + e) * m for m in arm.masses)})
        plant = build_system(plant_setup)
        flt = make_filter(HocbfConfig(arm=arm, gammas=base.gammas), model)
        specs.append(
            RunSpec(
                _mass_label(e),
                plant,
                flt,
                initial_state(),
                arm.steps,
                pd_nominal(arm),
                arm.u_min,
                arm.u_max,
            )  # fmt: skip
        )
    x0 = np.array([0.0, 0.0, 0.0, 0.5])
    for dt in cfg.unicycle_dts:
        steps = max(1, int(round(cfg.unicycle_time / dt)))
        for kind, plant_of in (("euler", euler_unicycle), ("rk4", rk4_unicycle)):
            model_u = euler_unicycle(dt)
            plant_u = model_u if kind == "euler" else plant_of(dt)
            specs.append(
                RunSpec(
                    _dt_label(kind, dt),
                    plant_u,
                    unicycle_filter(model_u),
                    x0,
                    steps,
                    unicycle_nominal,
                    list(U_MIN),
                    list(U_MAX),
                )  # fmt: skip
            )
    return specs


def _row(name: str, tr: Trajectory, **point: Any) -> dict[str, Any]:
    mins = {k: float(np.min(v)) for k, v in tr.barriers.items()}
    err = tr.values.get("model_error")
    return {
        "run": name, **point, "steps": tr.steps,
        "infeasible_steps": int((~tr.feasible).sum()),
        "max_violation": max([max(0.0, -m) for m in mins.values()], default=0.0),
        "max_model_error": float(np.max(err)) if err is not None and err.size else 0.0,
        **{f"min_barrier.{k}": v for k, v in mins.items()},
    }  # fmt: skip


def run(out: Path, *, config: Config | None = None, fmt: str = "png") -> ExperimentOutput:
    cfg = config or Config()

    def conclude(trajs: dict[str, Trajectory], out_dir: Path):
        from matplotlib.figure import Figure

        from ..sim.sweeps import write_table

        arm = [_row(_mass_label(e), trajs[_mass_label(e)], mass_error=e) for e in cfg.mass_errors]
        uni = [
            _row(_dt_label(kind, dt), trajs[_dt_label(kind, dt)], plant=kind, dt=dt)
            for dt in cfg.unicycle_dts
            for kind in ("euler", "rk4")
        ]
        files = [write_table(out_dir, [{"part": "arm", **r} for r in arm]
                             + [{"part": "unicycle", **r} for r in uni], stem="robustness")]  # fmt: skip
        fig = Figure(figsize=(9.0, 3.6))
        a1, a2 = fig.subplots(1, 2)
        es = [100 * e for e in cfg.mass_errors]
        a1.plot(es, [r["max_violation"] for r in arm], "o-")
        a1.set(xlabel="plant mass error [%]", ylabel="max joint-limit violation [rad]",
               title="V-D filter on the nominal arm")  # fmt: skip
        a2.plot(es, [r["infeasible_steps"] for r in arm], "s-", color="C3")
        a2.set(xlabel="plant mass error [%]", ylabel=f"infeasible steps of {cfg.arm_steps}",
               title="feasibility")  # fmt: skip
        fig.tight_layout()
        files.append(save_figure(fig, out_dir / f"robustness_arm_masses.{fmt}"))
        fig = Figure(figsize=(9.0, 3.6))
        b1, b2 = fig.subplots(1, 2)
        dts = list(cfg.unicycle_dts)
        width = 0.35
        pos = np.arange(len(dts))
        for j, kind in enumerate(("euler", "rk4")):
            rs = [r for r in uni if r["plant"] == kind]
            label = "Euler plant (the model)" if kind == "euler" else "RK4 plant"
            b1.bar(pos + (j - 0.5) * width, [r["min_barrier.obstacle"] for r in rs], width,
                   label=label)  # fmt: skip
            b2.bar(pos + (j - 0.5) * width, [r["max_model_error"] for r in rs], width,
                   label=label)  # fmt: skip
        b1.axhline(0.0, color="k", lw=0.8)
        for ax, what in ((b1, "min obstacle barrier [m^2] (< 0: inside)"),
                         (b2, "max one-step model error")):  # fmt: skip
            ax.set_xticks(pos, [f"{d:g}" for d in dts])
            ax.set(xlabel="sampling time dt [s]", ylabel=what)
            ax.legend()
        b1.set_title("unicycle: Euler model, RK4 plant")
        b2.set_title(f"infeasible steps: {sum(r['infeasible_steps'] for r in uni)} in all")
        fig.tight_layout()
        files.append(save_figure(fig, out_dir / f"robustness_unicycle_rk4.{fmt}"))

        exact = next((r for e, r in zip(cfg.mass_errors, arm) if e == 0.0), None)
        worst = max(arm, key=lambda r: r["max_violation"])
        rk4 = [r for r in uni if r["plant"] == "rk4"]
        euler = [r for r in uni if r["plant"] == "euler"]
        claims = [
            Claim(
                1,
                "With the exact plant (mass error 0), the V-D filter keeps every joint limit.",
                bool(exact is not None and exact["max_violation"] <= 1e-9),
                "no run with mass error 0 in this configuration"
                if exact is None
                else f"max violation {exact['max_violation']:.3g} rad, "
                f"{exact['infeasible_steps']} infeasible steps",
            ),
            Claim(
                2,
                "Under plant mass errors in the configured range, the joint limits still hold "
                "(a DT-CBF does not promise it).",
                bool(all(r["max_violation"] <= 1e-9 for r in arm)),
                "; ".join(
                    f"{100 * e:+.0f} %: violation {r['max_violation']:.3g} rad, "
                    f"{r['infeasible_steps']} infeasible"
                    for e, r in zip(cfg.mass_errors, arm)
                )
                + f" (worst: {worst['run']})",
            ),
            Claim(
                3,
                "The unicycle's obstacle and speed limits hold with the RK4 plant at every dt, "
                "as they do with the Euler plant the filter models.",
                bool(all(r["max_violation"] <= 1e-9 for r in rk4 + euler)),
                "; ".join(
                    f"dt {r['dt']:g} s: Euler {e['max_violation']:.3g}, RK4 "
                    f"{r['max_violation']:.3g} (model error up to {r['max_model_error']:.2g})"
                    for r, e in zip(rk4, euler)
                ),
            ),
        ]
        return claims, files

    return execute(NAME, cfg, run_specs(cfg), Path(out), conclude)
