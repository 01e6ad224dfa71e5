"""What the robot experiments (``panda``, ``ur5``) share: the robots' URDFs from
``example-robot-data``, a sinusoidal joint reference, the computed-torque nominal law and the
step-time claim.

Needs the ``[robots]`` extra (``pin``, ``example-robot-data``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ..errors import ConfigError, DTCBFError
from .common import Claim

__all__ = [
    "robot_urdf", "RobotConfig", "joint_vector", "Reference", "ComputedTorque", "check_gains",
    "step_time_claim", "Evidence",
]  # fmt: skip

_ROBOTS = "cmeel.prefix/share/example-robot-data/robots"


def robot_urdf(relative: str, robot: str) -> Path:
    """The URDF ``relative`` (to example-robot-data's ``robots`` folder) in the installed wheel
    (under its cmeel prefix); a :class:`DTCBFError` saying how to install it when absent."""
    for entry in sys.path:
        path = Path(entry) / _ROBOTS / relative
        if path.is_file():
            return path
    raise DTCBFError(
        f"the {robot}'s URDF was not found (example-robot-data is not installed); install the "
        "robots extra: pip install 'dtcbf[robots]'"
    )


def joint_vector(*values: float) -> Any:
    """A configuration field of one number per joint (a tuple default)."""
    return field(default=tuple(values))


@dataclass(frozen=True)
class RobotConfig:
    """What every robot experiment's configuration has: the run's length and sampling time,
    the computed-torque gains; a subclass adds its reference (``centre``, ``amplitude``,
    ``frequency``, :attr:`JOINTS` entries each) and its barriers."""

    JOINTS: ClassVar[int] = 0
    steps: int = 600
    T: float = 0.01  # [s]
    kp: float = 25.0  # [1/s^2] of the computed-torque law
    kd: float = 10.0  # [1/s]

    def __post_init__(self) -> None:
        check_gains(self, self.JOINTS)


def check_gains(cfg: Any, n: int) -> None:
    """A robot experiment's configuration: ``steps``, ``T``, ``kp``, ``kd`` and ``n`` entries of
    the reference's ``centre``, ``amplitude`` and ``frequency``."""
    if cfg.steps < 1:
        raise ConfigError(f"steps = {cfg.steps}; give at least 1")
    if not 0.0 < cfg.T <= 0.1:
        raise ConfigError(f"T = {cfg.T}; a sampling time in (0, 0.1] s (e.g. 0.01)")
    for name in ("centre", "amplitude", "frequency"):
        if len(getattr(cfg, name)) != n:
            raise ConfigError(f"{name} needs {n} entries (one per joint)")
    if cfg.kp <= 0 or cfg.kd <= 0:
        raise ConfigError(f"kp = {cfg.kp}, kd = {cfg.kd}; both must be > 0")


class Reference:
    """``r(t) = centre + amplitude * sin(frequency t)`` and its derivatives (picklable)."""

    def __init__(self, cfg: Any) -> None:
        self.c = np.asarray(cfg.centre, dtype=float)
        self.a = np.asarray(cfg.amplitude, dtype=float)
        self.w = np.asarray(cfg.frequency, dtype=float)

    def __call__(self, t: Any) -> np.ndarray:
        t = np.asarray(t, dtype=float)[..., None]
        return self.c + self.a * np.sin(self.w * t)

    def velocity(self, t: float) -> np.ndarray:
        return self.a * self.w * np.cos(self.w * t)

    def acceleration(self, t: float) -> np.ndarray:
        return -self.a * self.w * self.w * np.sin(self.w * t)

    def start(self) -> np.ndarray:
        """The state ``(r(0), rd(0))`` the runs start from."""
        return np.concatenate([self(0.0), self.velocity(0.0)])


class ComputedTorque:
    """``u_nom = B(q) (rdd + kp (r - q) + kd (rd - qd)) - f(q, qd)``: exact tracking on the
    continuous model (``f`` is dL/dq, so ``-f`` cancels Coriolis and gravity)."""

    def __init__(self, model: Any, ref: Reference, cfg: Any) -> None:
        self.model, self.ref = model, ref
        self.kp, self.kd, self.T, self.n = cfg.kp, cfg.kd, cfg.T, model.n

    def __call__(self, k: int, x: np.ndarray) -> np.ndarray:
        q, qd = x[: self.n], x[self.n :]
        t = k * self.T
        r = self.ref
        acc = r.acceleration(t) + self.kp * (r(t) - q) + self.kd * (r.velocity(t) - qd)
        return np.asarray(self.model.inertia(q) @ acc - self.model.generalized_force(q, qd))


def step_time_claim(number: int, robot: str, solve_time: np.ndarray) -> Claim:
    """The claim that a filter step takes at most 1 ms at the median (a 1 kHz loop)."""
    ms = solve_time * 1e3
    return Claim(
        number,
        f"{robot}: a filter step takes at most 1 ms at the median (a 1 kHz loop).",
        bool(np.median(ms) <= 1.0),
        f"median {np.median(ms):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms, max "
        f"{ms.max():.2f} ms on the host engine (Pinocchio)",
    )


@dataclass(frozen=True)
class Evidence:
    """What a robot run's claims read off its trajectories: the smallest value of each
    barrier (``mins``) and the worst of them, the largest torque-limit violation [N m], and the
    barriers the unfiltered law crosses."""

    mins: dict[str, float]
    worst: str
    u_violation: float
    crossed: list[str]

    @classmethod
    def of(cls, filtered: Any, unfiltered: Any, limits: Any) -> Evidence:
        mins = {k: float(v.min()) for k, v in filtered.barriers.items()}
        u = filtered.u
        return cls(
            mins=mins,
            worst=min(mins, key=lambda k: mins[k]),
            u_violation=float(max(np.max(limits.u_min - u), np.max(u - limits.u_max), 0.0)),
            crossed=sorted(k for k, v in unfiltered.barriers.items() if v.min() < 0),
        )
