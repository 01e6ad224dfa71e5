"""The 3-link elbow arm used as the stand-in for the paper's robot (SPEC.md Sec. 1).

The paper takes its arm's parameters from "the Appendix of [29]" ("Discrete dynamics of robot
arms"), which could not be found. :class:`ElbowArm3` is the documented stand-in: an
anthropomorphic (elbow) arm whose

* joint 1 yaws about the vertical axis ``z``; joints 2 and 3 pitch about parallel horizontal
  axes; ``q2`` is the elevation of link 2 above the horizontal plane and ``q3`` the angle of
  link 3 relative to link 2 (link 3's elevation is ``q2 + q3``);
* link 1 is a vertical column of height ``l1`` that adds only a yaw inertia
  ``I1z = m1 (l1/4)^2 / 2``;
* links 2 and 3 are uniform thin rods (centre of mass at ``l/2``, inertia ``m l^2 / 12`` about
  any axis perpendicular to the rod, none about its own axis);
* gravity acts along ``-z``.

With ``c2 = cos q2``, ``c3 = cos q3``, ``c23 = cos(q2 + q3)``, ``s3 = sin q3``:

    B11 = I1z + m2 l2^2 c2^2/3 + m3 l3^2 c23^2/12 + m3 (2 l2 c2 + l3 c23)^2/4
    B12 = B13 = 0
    B22 = m2 l2^2/3 + m3 l2^2 + m3 l2 l3 c3 + m3 l3^2/3
    B23 = m3 l3 (l2 c3/2 + l3/3)
    B33 = m3 l3^2/3
    f1  = 0
    f2  = -g [m2 l2 c2/2 + m3 (l2 c2 + l3 c23/2)]
          - (qd1^2/2) [(m2/3 + m3) l2^2 sin 2q2 + m3 l2 l3 sin(2q2+q3) + m3 l3^2 sin(2q2+2q3)/3]
    f3  = -m3 l3 [g c23/2 + l2 qd1^2 (s3 + sin(2q2+q3))/4 + l2 (qd2^2 + qd2 qd3) s3/2
                  + l3 qd1^2 sin(2q2+2q3)/6]

where ``f = dL/dq`` (see :class:`dtcbf.models.ManipulatorModel`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ShapeError, ValidationError, known_kwargs
from .manipulator import ManipulatorModel

__all__ = ["ElbowArm3"]


def _triple(value: Any, name: str) -> tuple[float, float, float]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be three positive numbers, got {value!r}") from exc
    if arr.shape != (3,):
        raise ShapeError(f"{name} has shape {arr.shape}, expected (3,): one value per link")
    if not (np.isfinite(arr).all() and (arr > 0).all()):
        raise ValidationError(f"{name} must be positive and finite, got {tuple(arr.tolist())}")
    a, b, c = arr.tolist()
    return (a, b, c)


@dataclass(frozen=True)
class ElbowArm3:
    """The 3-link elbow arm standing in for the unavailable "Appendix of [29]".

    See the module docstring for its geometry and closed forms.

    Args:
        masses: ``(m1, m2, m3)`` [kg], positive.
        lengths: ``(l1, l2, l3)`` [m], positive.
        gravity: ``g`` [m/s^2] along ``-z``, finite and non-negative.
    """

    masses: tuple[float, float, float] = (30.0, 30.0, 30.0)
    lengths: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gravity: float = 9.81
    _k: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _k_arr: np.ndarray = field(init=False, repr=False, compare=False)
    _B_ang: np.ndarray = field(init=False, repr=False, compare=False)
    _B_lin: np.ndarray = field(init=False, repr=False, compare=False)
    _B_off: np.ndarray = field(init=False, repr=False, compare=False)
    _f_ang: np.ndarray = field(init=False, repr=False, compare=False)
    _f_phase: np.ndarray = field(init=False, repr=False, compare=False)
    _f_grav: np.ndarray = field(init=False, repr=False, compare=False)
    _f_w1: np.ndarray = field(init=False, repr=False, compare=False)
    _f_w23: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        m1, m2, m3 = _triple(self.masses, "masses")
        l1, l2, l3 = _triple(self.lengths, "lengths")
        g = self.gravity
        if isinstance(g, bool) or not isinstance(g, (int, float, np.integer, np.floating)):
            raise ValidationError(f"gravity must be a non-negative number [m/s^2], got {g!r}")
        g = float(g)
        if not (math.isfinite(g) and g >= 0.0):
            raise ValidationError(f"gravity must be finite and non-negative [m/s^2], got {g!r}")
        object.__setattr__(self, "masses", (m1, m2, m3))
        object.__setattr__(self, "lengths", (l1, l2, l3))
        object.__setattr__(self, "gravity", g)
        i1z = m1 * (l1 / 4.0) ** 2 / 2.0
        a = (m2 / 3.0 + m3) * l2**2  # coefficient of c2^2 in B11, constant part of B22
        b = m3 * l2 * l3  # coefficient of c2 c23 in B11, of c3 in B22
        c = m3 * l3**2 / 3.0  # coefficient of c23^2 in B11, B33
        g2 = g * (m2 * l2 / 2.0 + m3 * l2)  # gravity torque coefficient of c2
        g23 = g * m3 * l3 / 2.0  # gravity torque coefficient of c23
        # constant potential: link 1's centre at l1/2, the shoulder of links 2 and 3 at l1
        p0 = g * (m1 * l1 / 2.0 + (m2 + m3) * l1)
        object.__setattr__(self, "_k", (i1z, a, b, c, g2, g23, p0))
        object.__setattr__(self, "_k_arr", np.array(self._k))
        # Constant matrices of the batch forms (read-only, fixed by the parameters).
        # inertia: B.flat = cos(q @ ang) @ lin + off, with c2^2 = (1 + cos 2q2)/2,
        # c2 c23 = (cos q3 + cos(2q2+q3))/2 and c23^2 = (1 + cos(2q2+2q3))/2
        B_ang = np.array([[0, 0, 1], [0, 2, 0], [0, 2, 1], [0, 2, 2]]).T
        B_lin = np.zeros((4, 9))
        B_lin[:, 0] = (b / 2, a / 2, b / 2, c / 2)  # B11
        B_lin[0, 4] = b  # B22
        B_lin[0, 5] = B_lin[0, 7] = b / 2  # B23 = B32
        B_off = np.zeros(9)
        B_off[[0, 4, 5, 7, 8]] = (i1z + (a + c) / 2, a + c, c, c, c)
        # force: sin(q @ ang + phase) has columns cos q2, cos(q2+q3), sin q3, sin 2q2,
        # sin(2q2+q3), sin(2q2+2q3)
        f_ang = np.array([[0, 1, 0], [0, 1, 1], [0, 0, 1], [0, 2, 0], [0, 2, 1], [0, 2, 2]]).T
        f_phase = [math.pi / 2, math.pi / 2, 0, 0, 0, 0]
        f_grav = np.array([[0, -g2, 0], [0, -g23, -g23]])
        f_w1 = np.array([[0, 0, -b / 4], [0, -a / 2, 0], [0, -b / 2, -b / 4], [0, -c / 2, -c / 2]])
        f_w23 = [0, 0, -b / 2]
        for label, value in (
            ("_B_ang", B_ang),
            ("_B_lin", B_lin),
            ("_B_off", B_off),
            ("_f_ang", f_ang),
            ("_f_phase", f_phase),
            ("_f_grav", f_grav),
            ("_f_w1", f_w1),
            ("_f_w23", f_w23),
        ):
            arr = np.array(value, dtype=float)
            arr.flags.writeable = False
            object.__setattr__(self, label, arr)

    # -- single configuration -------------------------------------------------------------

    @staticmethod
    def _unpack(q: Any, name: str) -> list[float]:
        arr = np.asarray(q, dtype=float)
        if arr.shape != (3,):
            raise ShapeError(f"{name} has shape {arr.shape}, expected (3,)")
        return arr.tolist()  # type: ignore[no-any-return]

    def inertia(self, q: Any) -> np.ndarray:
        """Inertia matrix ``B(q)``, shape ``(3, 3)`` [kg m^2], for ``q`` of shape ``(3,)``.

        The closed form is :func:`dtcbf.engines.compiled.kernels.arm3_inertia` (one implementation for both
        engines)."""
        from ..engines.compiled.kernels import arm3_inertia

        return arm3_inertia(np.array(self._unpack(q, "q")), self._k_arr)  # type: ignore[no-any-return]

    def generalized_force(self, q: Any, qd: Any) -> np.ndarray:
        """Generalised force ``f = dL/dq``, shape ``(3,)`` [N m] (closed form:
        :func:`dtcbf.engines.compiled.kernels.arm3_force`)."""
        from ..engines.compiled.kernels import arm3_force

        q_, qd_ = np.array(self._unpack(q, "q")), np.array(self._unpack(qd, "qd"))
        return arm3_force(q_, qd_, self._k_arr)  # type: ignore[no-any-return]

    def kinetic_energy(self, q: Any, qd: Any) -> float:
        """Kinetic energy ``1/2 qd^T B(q) qd`` [J]."""
        w = np.asarray(qd, dtype=float)
        if w.shape != (3,):
            raise ShapeError(f"qd has shape {w.shape}, expected (3,)")
        return 0.5 * float(w @ self.inertia(q) @ w)

    def potential_energy(self, q: Any) -> float:
        """Gravitational potential ``P(q)`` [J], heights measured from the base of link 1."""
        _, q2, q3 = self._unpack(q, "q")
        g2, g23, p0 = self._k[4:]
        return p0 + g2 * math.sin(q2) + g23 * math.sin(q2 + q3)

    def lagrangian(self, q: Any, qd: Any) -> float:
        """Lagrangian ``L = kinetic_energy - potential_energy`` [J]."""
        return self.kinetic_energy(q, qd) - self.potential_energy(q)

    # -- batches --------------------------------------------------------------------------

    @staticmethod
    def _batch(Q: Any, name: str) -> np.ndarray:
        arr = np.asarray(Q, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ShapeError(f"{name} has shape {arr.shape}, expected (B, 3)")
        return arr

    def inertia_batch(self, Q: Any) -> np.ndarray:
        """Inertia matrices for ``Q`` of shape ``(B, 3)``: shape ``(B, 3, 3)``.

        Every entry of ``B`` is affine in ``cos`` of ``q3, 2 q2, 2 q2 + q3, 2 q2 + 2 q3``
        (product to sum), so one ``cos`` and one matrix product give the whole batch.
        """
        Q = self._batch(Q, "Q")
        flat = np.cos(Q @ self._B_ang) @ self._B_lin + self._B_off
        return flat.reshape(-1, 3, 3)

    def force_batch(self, Q: Any, QD: Any) -> np.ndarray:
        """Generalised forces for ``Q``, ``QD`` of shape ``(B, 3)``: shape ``(B, 3)``.

        ``f`` is linear in ``cos q2, cos(q2+q3)`` (gravity), in ``qd1^2`` times the sines of
        ``q3, 2 q2, 2 q2 + q3, 2 q2 + 2 q3``, and in ``qd2 (qd2 + qd3) sin q3``.
        """
        Q = self._batch(Q, "Q")
        QD = self._batch(QD, "QD")
        if QD.shape != Q.shape:
            raise ShapeError(f"QD has shape {QD.shape}, expected {Q.shape} like Q")
        # columns: cos q2, cos(q2+q3), sin q3, sin 2q2, sin(2q2+q3), sin(2q2+2q3)
        S = np.sin(Q @ self._f_ang + self._f_phase)
        w1sq = QD[:, :1] ** 2
        w2 = QD[:, 1:2]
        w23 = w2 * (w2 + QD[:, 2:])
        return (
            S[:, :2] @ self._f_grav
            + (S[:, 2:] @ self._f_w1) * w1sq
            + (S[:, 2:3] * w23) * self._f_w23
        )

    def model(self) -> ManipulatorModel:
        """This arm as a :class:`ManipulatorModel` (n = 3, with the batch functions)."""
        from ..engines.compiled import kernels

        m = ", ".join(f"{v:g}" for v in self.masses)
        ln = ", ".join(f"{v:g}" for v in self.lengths)
        return ManipulatorModel(
            3,
            self.inertia,
            self.generalized_force,
            inertia_batch=self.inertia_batch,
            force_batch=self.force_batch,
            kernels=(kernels.arm3_inertia, kernels.arm3_force, self._k_arr),
            name=f"ElbowArm3(m=({m}) kg, l=({ln}) m)",
        )


ElbowArm3.__init__ = known_kwargs(ElbowArm3.__init__)  # type: ignore[method-assign]
