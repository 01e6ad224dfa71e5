"""The paper's manipulator set-up (Sec. V-C), shared by the ``hocbf`` and ``adaptive`` experiments.

The arm is the documented stand-in of SPEC.md §1 (:class:`dtcbf.models.ElbowArm3`): the
paper's own parameters (the "Appendix of [29]") are unavailable.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import pi
from typing import Any

import numpy as np

from ..constraints.barriers import Barrier, lower_limit, upper_limit
from ..errors import ConfigError
from ..models import ElbowArm3, discrete_manipulator

__all__ = [
    "ArmSetup",
    "reference",
    "reference_velocity",
    "build_system",
    "initial_state",
    "pd_nominal",
    "limit_barrier",
]


@dataclass(frozen=True)
class ArmSetup:
    """Sec. V-C: sampling time, reference, PD gains, joint limits and torque bounds."""

    T: float = 0.01  # [s]
    steps: int = 2000  # 20 s; the paper does not give the duration
    masses: tuple[float, float, float] = (30.0, 30.0, 30.0)  # [kg]
    lengths: tuple[float, float, float] = (1.0, 1.0, 1.0)  # [m]
    gravity: float = 9.81  # [m/s^2]
    a_policy: str = "unit"  # a_k of eq. (27): "unit" or "reference-ratio"
    ratio_threshold: float = 1e-3  # [rad/s], for "reference-ratio"
    kp: tuple[float, float, float] = (5000.0, 6000.0, 4000.0)
    kd: tuple[float, float, float] = (300.0, 500.0, 100.0)
    q_min: tuple[float, float, float] = (-pi, -pi / 8, -5 * pi / 12)  # [rad]
    q_max: tuple[float, float, float] = (3 * pi / 5, 3 * pi / 4, pi)  # [rad]
    u_min: tuple[float, float, float] = (-1000.0, -1600.0, -800.0)  # [N m]
    u_max: tuple[float, float, float] = (800.0, 1400.0, 1000.0)  # [N m]

    def __post_init__(self) -> None:
        if not (np.isfinite(self.T) and self.T > 0):
            raise ConfigError(f"arm.T = {self.T!r}; the sampling time must be > 0")
        if not isinstance(self.steps, int) or self.steps < 1:
            raise ConfigError(f"arm.steps = {self.steps!r}; it must be an integer >= 1")
        if self.a_policy not in ("unit", "reference-ratio"):
            raise ConfigError(f"arm.a_policy = {self.a_policy!r}; use 'unit' or 'reference-ratio'")
        for lo_name, hi_name in (("q_min", "q_max"), ("u_min", "u_max")):
            lo, hi = np.asarray(getattr(self, lo_name)), np.asarray(getattr(self, hi_name))
            if lo.shape != (3,) or hi.shape != (3,) or np.any(lo > hi):
                raise ConfigError(
                    f"arm.{lo_name} = {getattr(self, lo_name)} and arm.{hi_name} = "
                    f"{getattr(self, hi_name)} must be 3 numbers each with {lo_name} <= {hi_name}"
                )


def reference(t: np.ndarray | float) -> np.ndarray:
    """``r(t) = [2pi/3 sin t, pi/2 sin(0.65 t) + pi/3, pi/2 cos(1.5 t)]`` [rad]; ``(..., 3)``."""
    t = np.asarray(t, dtype=float)
    return np.stack(
        [2 * pi / 3 * np.sin(t), pi / 2 * np.sin(0.65 * t) + pi / 3, pi / 2 * np.cos(1.5 * t)],
        axis=-1,
    )


def reference_velocity(t: np.ndarray | float) -> np.ndarray:
    """``dr/dt`` [rad/s]; ``(..., 3)``."""
    t = np.asarray(t, dtype=float)
    return np.stack(
        [2 * pi / 3 * np.cos(t), 0.65 * pi / 2 * np.cos(0.65 * t), -1.5 * pi / 2 * np.sin(1.5 * t)],
        axis=-1,
    )


def build_system(setup: ArmSetup):
    """The discrete manipulator (27)/(28) of the stand-in arm."""
    arm = ElbowArm3(masses=setup.masses, lengths=setup.lengths, gravity=setup.gravity)
    return discrete_manipulator(
        arm.model(),
        T=setup.T,
        a=setup.a_policy,
        reference_velocity=reference_velocity if setup.a_policy == "reference-ratio" else None,
        ratio_threshold=setup.ratio_threshold,
        name="3-link arm (stand-in)",
    )


def initial_state() -> np.ndarray:
    """``q(0) = r(0)``, ``qd(0) = dr/dt(0)``."""
    return np.concatenate([reference(0.0), reference_velocity(0.0)])


class PDNominal:
    """``u_nom = Kp (r(t_k) - q_k) + Kd (dr(t_k) - qd_k)``, ``t_k = k T`` (a picklable
    callable ``(k, x) -> u_nom``); :meth:`stack` makes one call of many for
    :func:`dtcbf.simulate_batch`."""

    def __init__(self, kp: Any, kd: Any, T: float) -> None:
        self.kp = np.asarray(kp, dtype=float)
        self.kd = np.asarray(kd, dtype=float)
        self.T = float(T)

    def __call__(self, k: int, x: np.ndarray) -> np.ndarray:
        t = k * self.T
        return self.kp * (reference(t) - x[:3]) + self.kd * (reference_velocity(t) - x[3:])

    @classmethod
    def stack(cls, nominals: list[PDNominal]) -> Any:
        """``fn(k, X) -> U`` for the scenarios' nominals, ``X`` ``(S, 6)``: the same numbers
        as each one's call (one time step ``T`` for all, else ``None``: called one by one)."""
        if len({n.T for n in nominals}) != 1:
            return None
        T = nominals[0].T
        kp = np.stack([n.kp for n in nominals])
        kd = np.stack([n.kd for n in nominals])

        def batched(k: int, X: np.ndarray) -> np.ndarray:
            t = k * T
            return kp * (reference(t) - X[:, :3]) + kd * (reference_velocity(t) - X[:, 3:])

        return batched


def pd_nominal(setup: ArmSetup) -> PDNominal:
    """``u_nom = Kp (r(t_k) - q_k) + Kd (dr(t_k) - qd_k)``."""
    return PDNominal(setup.kp, setup.kd, setup.T)


def limit_barrier(name: str, setup: ArmSetup) -> Barrier:
    """``h_i = q_i,max - q_i`` or ``b_i = q_i - q_i,min`` (eq. (29)) by the paper's name."""
    kind, i = name[0], int(name[1:]) - 1
    if kind == "h":
        return upper_limit(i, setup.q_max[i], name=name)
    if kind == "b":
        return lower_limit(i, setup.q_min[i], name=name)
    raise ValueError(f"unknown joint-limit barrier {name!r}; use h1..h3 or b1..b3")
