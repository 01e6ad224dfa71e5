"""The Franka Panda (7 DOF, from its URDF): joint limits, torque limits and a table plane.

Beyond the paper: the discrete manipulator (27)/(28) of the Panda built by Pinocchio from the
URDF of ``example-robot-data`` (the two fingers locked), tracking a sinusoidal joint reference
with a computed-torque nominal law that drives seven joint limits and the tool point through a
table plane. The filter: 14 high-order DT-CBFs of relative degree 2 on the joint limits (the
URDF's), one on the tool point's height above the table (``dtcbf.cartesian.frame_above``,
nonlinear in ``u_k``: decided by SQP), the URDF's torque limits. Host engine (Pinocchio).

Needs the ``[robots]`` extra (``pin``, ``example-robot-data``). ``dtcbf reproduce panda --out
DIR`` writes ``DIR/panda/``: the trajectories (``panda``, ``unfiltered``), the figures (joint
angles against their limits, the tool point's height against the table, the torques) and
``summary.json``. Not part of ``reproduce all``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from ..sim.simulation import Trajectory
from .common import Claim, ExperimentOutput, RunSpec, execute, save_figure
from .robots import (
    ComputedTorque,
    Evidence,
    Reference,
    RobotConfig,
    joint_vector,
    robot_urdf,
    step_time_claim,
)  # fmt: skip

NAME = "panda"
DESCRIPTION = "Franka Panda from its URDF: 14 joint-limit HOCBFs, torque limits, a table plane"

FINGERS = ("panda_finger_joint1", "panda_finger_joint2")
TOOL = "panda_hand_tcp"
_URDF = "panda_description/urdf/panda.urdf"


@dataclass(frozen=True)
class Config(RobotConfig):
    JOINTS: ClassVar[int] = 7
    table_height: float = 0.3  # [m], the plane under the tool point
    joint_gammas: tuple[float, float] = (0.2, 0.2)
    table_gammas: tuple[float, float] = (0.3, 0.3)
    centre: tuple[float, ...] = joint_vector(0.0, 0.2, 0.0, -1.6, 0.0, 1.9, 0.8)  # [rad]
    amplitude: tuple[float, ...] = joint_vector(1.2, 0.6, 0.8, 1.5, 1.0, 2.0, 1.0)  # [rad]
    frequency: tuple[float, ...] = joint_vector(0.7, 1.1, 0.9, 1.3, 1.7, 1.5, 1.9)  # [rad/s]


def panda_urdf() -> Path:
    """The Panda's URDF in the installed ``example-robot-data`` wheel."""
    return robot_urdf(_URDF, "Panda")


def build(cfg: Config) -> tuple[Any, Any, list[Any], Any, Reference]:
    """The Panda's model, its discrete system, the joint-limit barriers, the table barrier and
    the reference."""
    from ..constraints.barriers import joint_limits
    from ..constraints.cartesian import frame_above
    from ..models import discrete_manipulator, pinocchio_model

    panda = pinocchio_model(panda_urdf(), lock=list(FINGERS), name="Franka Panda")
    system = discrete_manipulator(panda, T=cfg.T)
    joints = joint_limits(panda.limits.q_min, panda.limits.q_max)
    table = frame_above(panda, TOOL, cfg.table_height, name="table")
    return panda, system, joints, table, Reference(cfg)


def make_filter(cfg: Config, panda: Any, system: Any, joints: list[Any], table: Any) -> Any:
    from ..constraints.cbf import HighOrderCBF
    from ..filter.safety_filter import SafetyFilter

    # the 14 joint-limit barriers as one block (one row each, one evaluation per rollout)
    cbfs = [HighOrderCBF(joints, gammas=cfg.joint_gammas, name="joint limits")]
    cbfs.append(HighOrderCBF(table, gammas=cfg.table_gammas))
    return SafetyFilter(
        system, cbfs, u_min=panda.limits.u_min, u_max=panda.limits.u_max, engine="host"
    )


def run_specs(cfg: Config) -> list[RunSpec]:
    panda, system, joints, table, ref = build(cfg)
    flt = make_filter(cfg, panda, system, joints, table)
    x0 = ref.start()
    nominal = ComputedTorque(panda, ref, cfg)
    lo, hi = list(panda.limits.u_min), list(panda.limits.u_max)
    return [
        RunSpec("panda", system, flt, x0, cfg.steps, nominal, lo, hi),
        RunSpec(
            "unfiltered", system, None, x0, cfg.steps, nominal, lo, hi, barriers=[*joints, table]
        ),  # fmt: skip
    ]


def run(out: Path, *, config: Config | None = None, fmt: str = "png") -> ExperimentOutput:
    cfg = config or Config()
    specs = run_specs(cfg)
    panda = specs[0].system.model
    ref = Reference(cfg)  # the nominal's reference (the same numbers), for the figure
    L = panda.limits

    def conclude(trajs: dict[str, Trajectory], out_dir: Path):
        from matplotlib.figure import Figure

        from ..plotting import plot_inputs, plot_states

        h, free = trajs["panda"], trajs["unfiltered"]
        ev = Evidence.of(h, free, L)
        mins, worst, u_viol, crossed = ev.mins, ev.worst, ev.u_violation, ev.crossed
        claims = [
            Claim(
                1,
                "Panda: the filter stays feasible at every step.",
                bool(h.feasible.all()),
                f"{int((~h.feasible).sum())} infeasible steps of {h.steps}",
            ),  # fmt: skip
            Claim(
                2,
                "Panda: every joint limit and the table plane hold at every step, and the "
                "torques stay within the URDF's limits.",
                bool(min(mins.values()) >= -1e-9 and u_viol <= 0.0),
                f"smallest barrier {worst} = {mins[worst]:.3g}; table min {mins['table']:.3g} m; "
                f"max torque-limit violation {u_viol:.3g} N m; the unfiltered law crosses "
                f"{len(crossed)} of them ({', '.join(crossed)})",
            ),
            step_time_claim(3, "Panda", h.solve_time),
        ]
        names = [f"q{i + 1} [rad]" for i in range(7)]
        fig = plot_states(h, list(range(7)), labels=names, reference=ref, lower=L.q_min,
                          upper=L.q_max, others={"unfiltered": free},
                          title="Panda: joint angles against their URDF limits")  # fmt: skip
        files = [save_figure(fig, out_dir / f"panda_joint_angles.{fmt}")]
        fig = Figure(figsize=(7.0, 3.4))
        ax = fig.add_subplot()
        ax.plot(free.t, free.barriers["table"] + cfg.table_height, "r--", label="unfiltered")
        ax.plot(h.t, h.barriers["table"] + cfg.table_height, label="filtered")
        ax.axhline(cfg.table_height, color="k", lw=1.0, label="table")
        ax.set(xlabel="t [s]", ylabel="tool point height [m]",
               title="Panda: the tool point above the table")  # fmt: skip
        ax.legend()
        fig.tight_layout()
        files.append(save_figure(fig, out_dir / f"panda_tool_height.{fmt}"))
        fig = plot_inputs(h, labels=[f"u{i + 1} [N m]" for i in range(7)], lower=L.u_min,
                          upper=L.u_max, title="Panda: torques")  # fmt: skip
        files.append(save_figure(fig, out_dir / f"panda_torques.{fmt}"))
        return claims, files

    return execute(NAME, cfg, specs, Path(out), conclude)
