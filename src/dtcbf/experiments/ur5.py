"""The Universal Robots UR5 (6 DOF, from its URDF): a moving obstacle, joint and torque limits.

Beyond the paper: the discrete manipulator (27)/(28) of the UR5 (``example-robot-data``'s
joint-limited URDF) built by Pinocchio, tracking a sinusoidal joint reference with a
computed-torque nominal law. A ball moves through the workspace on a straight line, timed to
meet the tool point where the nominal law takes it: the keep-out barrier ``||p(q) - c(k)|| -
r`` (``dtcbf.cartesian.frame_sphere_keepout`` with a moving centre) is **time-varying**, so the
ψ chain reads the obstacle where it will be at ``k + 1`` and ``k + 2``. The filter: that
barrier and the 12 joint-limit barriers (one block) as high-order DT-CBFs of relative degree 2,
the URDF's torque limits. Host engine (Pinocchio), exact derivatives
(:mod:`dtcbf.engines.derivatives`).

Needs the ``[robots]`` extra. ``dtcbf reproduce ur5 --out DIR`` writes ``DIR/ur5/``: the
trajectories (``ur5``, ``unfiltered``), the figures (the distance to the ball, joint angles
against their limits, torques) and ``summary.json``. Not part of ``reproduce all``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..errors import ConfigError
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

NAME = "ur5"
DESCRIPTION = "UR5 from its URDF: a moving ball kept out of the tool point, joint and torque limits"

TOOL = "tool0"
_URDF = "ur_description/urdf/ur5_joint_limited_robot.urdf"


@dataclass(frozen=True)
class Config(RobotConfig):
    JOINTS: ClassVar[int] = 6
    radius: float = 0.1  # [m], the ball's
    speed: float = 0.25  # [m/s], the ball's
    direction: tuple[float, float, float] = (0.0, 0.6, 0.8)  # of the ball's line (normalised)
    meet: float = 3.0  # [s]: when the ball's centre is where the nominal tool point is
    joint_gammas: tuple[float, float] = (0.2, 0.2)
    ball_gammas: tuple[float, float] = (0.25, 0.25)
    centre: tuple[float, ...] = joint_vector(0.0, -1.2, 1.4, -1.8, -1.57, 0.0)  # [rad]
    amplitude: tuple[float, ...] = joint_vector(1.0, 0.4, 0.5, 0.6, 0.5, 1.0)  # [rad]
    frequency: tuple[float, ...] = joint_vector(0.5, 0.7, 0.9, 1.1, 1.3, 1.5)  # [rad/s]

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.radius > 0 and self.speed >= 0 and self.meet >= 0):
            raise ConfigError(
                f"radius = {self.radius}, speed = {self.speed}, meet = {self.meet}; give "
                "radius > 0 [m], speed >= 0 [m/s], meet >= 0 [s]"
            )
        if len(self.direction) != 3 or not np.any(self.direction):
            raise ConfigError(f"direction = {self.direction}; give a nonzero 3-vector")


def ur5_urdf() -> Path:
    """The UR5's URDF (joint-limited) in the installed ``example-robot-data`` wheel."""
    return robot_urdf(_URDF, "UR5")


class MovingBall:
    """The ball's centre at time step ``k``: ``meet_point + v (k T - meet)`` (picklable)."""

    def __init__(self, meet_point: np.ndarray, velocity: np.ndarray, meet: float, T: float):
        self.p0, self.v, self.meet, self.T = meet_point, velocity, meet, T

    def __call__(self, k: int) -> np.ndarray:
        return self.p0 + self.v * (k * self.T - self.meet)


def build(cfg: Config) -> tuple[Any, Any, list[Any], Any, Reference, MovingBall]:
    """The UR5's model, its discrete system, the joint-limit barriers, the ball's barrier,
    the reference and the ball."""
    from ..constraints.barriers import joint_limits
    from ..constraints.cartesian import frame_sphere_keepout
    from ..models import discrete_manipulator, pinocchio_model

    ur5 = pinocchio_model(ur5_urdf(), name="UR5")
    system = discrete_manipulator(ur5, T=cfg.T)
    joints = joint_limits(ur5.limits.q_min, ur5.limits.q_max)
    ref = Reference(cfg)
    tool = frame_sphere_keepout(ur5, TOOL, np.zeros(3), cfg.radius)  # for the meeting point
    direction = np.asarray(cfg.direction, dtype=float)
    ball = MovingBall(
        tool.position(ref(cfg.meet)), cfg.speed * direction / np.linalg.norm(direction),
        cfg.meet, cfg.T,
    )  # fmt: skip
    keepout = frame_sphere_keepout(ur5, TOOL, ball, cfg.radius, name="ball")
    return ur5, system, joints, keepout, ref, ball


def make_filter(cfg: Config, ur5: Any, system: Any, joints: list[Any], keepout: Any) -> Any:
    from ..constraints.cbf import HighOrderCBF
    from ..filter.safety_filter import SafetyFilter

    cbfs = [
        HighOrderCBF(joints, gammas=cfg.joint_gammas, name="joint limits"),
        HighOrderCBF(keepout, gammas=cfg.ball_gammas),
    ]
    return SafetyFilter(system, cbfs, u_min=ur5.limits.u_min, u_max=ur5.limits.u_max, engine="host")


def run_specs(cfg: Config) -> list[RunSpec]:
    ur5, system, joints, keepout, ref, _ = build(cfg)
    flt = make_filter(cfg, ur5, system, joints, keepout)
    nominal = ComputedTorque(ur5, ref, cfg)
    lo, hi = list(ur5.limits.u_min), list(ur5.limits.u_max)
    return [
        RunSpec("ur5", system, flt, ref.start(), cfg.steps, nominal, lo, hi),
        RunSpec(
            "unfiltered",
            system,
            None,
            ref.start(),
            cfg.steps,
            nominal,
            lo,
            hi,
            barriers=[*joints, keepout],
        ),  # fmt: skip
    ]


def run(out: Path, *, config: Config | None = None, fmt: str = "png") -> ExperimentOutput:
    cfg = config or Config()
    specs = run_specs(cfg)
    L = specs[0].system.model.limits
    ref = Reference(cfg)

    def conclude(trajs: dict[str, Trajectory], out_dir: Path):
        from matplotlib.figure import Figure

        from ..plotting import plot_inputs, plot_states

        h, free = trajs["ur5"], trajs["unfiltered"]
        ev = Evidence.of(h, free, L)
        mins, worst, u_viol, crossed = ev.mins, ev.worst, ev.u_violation, ev.crossed
        claims = [
            Claim(1, "UR5: the filter stays feasible at every step.", bool(h.feasible.all()),
                  f"{int((~h.feasible).sum())} infeasible steps of {h.steps}"),
            Claim(
                2,
                "UR5: the tool point stays out of the moving ball, every joint limit holds and "
                "the torques stay within the URDF's limits, where the unfiltered law enters "
                "the ball.",
                bool(min(mins.values()) >= -1e-9 and u_viol <= 0.0 and "ball" in crossed),
                f"smallest barrier {worst} = {mins[worst]:.3g}; closest approach to the ball's "
                f"surface {mins['ball']:.3g} m (unfiltered {float(free.barriers['ball'].min()):.3g}"
                f" m); max torque-limit violation {u_viol:.3g} N m; the unfiltered law crosses "
                f"{len(crossed)} barriers ({', '.join(crossed) or 'none'})",
            ),
            step_time_claim(3, "UR5", h.solve_time),
        ]  # fmt: skip
        fig = Figure(figsize=(7.0, 3.4))
        ax = fig.add_subplot()
        ax.plot(free.t, free.barriers["ball"], "r--", label="unfiltered")
        ax.plot(h.t, h.barriers["ball"], label="filtered")
        ax.axhline(0.0, color="k", lw=1.0, label="the ball's surface")
        ax.set(xlabel="t [s]", ylabel="distance to the ball [m]",
               title="UR5: the tool point and the moving ball")  # fmt: skip
        ax.legend()
        fig.tight_layout()
        files = [save_figure(fig, out_dir / f"ur5_ball_distance.{fmt}")]
        names = [f"q{i + 1} [rad]" for i in range(6)]
        fig = plot_states(h, list(range(6)), labels=names, reference=ref, lower=L.q_min,
                          upper=L.q_max, others={"unfiltered": free},
                          title="UR5: joint angles against their URDF limits")  # fmt: skip
        files.append(save_figure(fig, out_dir / f"ur5_joint_angles.{fmt}"))
        fig = plot_inputs(h, labels=[f"u{i + 1} [N m]" for i in range(6)], lower=L.u_min,
                          upper=L.u_max, title="UR5: torques")  # fmt: skip
        files.append(save_figure(fig, out_dir / f"ur5_torques.{fmt}"))
        return claims, files

    return execute(NAME, cfg, specs, Path(out), conclude)
