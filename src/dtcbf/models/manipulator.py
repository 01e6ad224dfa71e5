"""Robot manipulators in the momentum form of the discrete Lagrange equations (Sec. V-B).

A manipulator with generalised coordinates ``q`` (n,) and Lagrangian
``L(q, qd) = 1/2 qd^T B(q) qd - P(q)`` is discretised by the paper's eq. (26)

    B(q_{k+1}) qd_{k+1} - B(q_k) qd_k - T f(q_k, qd_k) = T u_k,

solved explicitly as eqs. (27)/(28):

    q_{k+1}  = q_k + a_k * (T qd_k)                                   (element-wise product)
    qd_{k+1} = B(q_{k+1})^{-1} [B(q_k) qd_k + T f(q_k, qd_k) + T u_k]

The state is ``x = (q, qd)`` (2n,), the input ``u`` (n,) is the joint torque [N m]. Since
``q_{k+1}`` does not depend on ``u_k``, the step is control-affine in ``u_k``:
``x_{k+1} = f0(x_k, k) + G(x_k, k) u_k`` with ``G = [0; T B(q_{k+1})^{-1}]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass
from typing import Any, cast

import numpy as np
from scipy.linalg import lapack

from ..errors import ShapeError, ValidationError, as_vector, known_kwargs
from ..systems.discrete import DiscreteSystem

__all__ = ["ManipulatorModel", "DiscreteManipulator", "discrete_manipulator", "momentum_residual"]

_POLICIES = ("unit", "reference-ratio")


@dataclass(frozen=True)
class ManipulatorModel:
    """The continuous-time ingredients of eq. (26): inertia ``B(q)`` and force ``f(q, qd)``.

    Args:
        n: number of joints.
        inertia: ``q (n,) -> B(q) (n, n)``, the symmetric positive-definite inertia matrix
            [kg m^2].
        generalized_force: ``(q (n,), qd (n,)) -> f (n,)`` with **f = dL/dq**, the partial
            derivative of the Lagrangian ``L = 1/2 qd^T B(q) qd - P(q)`` in ``q``:
            ``f_i = 1/2 qd^T (dB/dq_i) qd - dP/dq_i`` [N m]. This is **not** the textbook
            ``-(C(q, qd) qd + g(q))``; for the Christoffel Coriolis matrix ``C`` it equals
            ``C(q, qd)^T qd - g(q)``.
        inertia_batch: optional vectorised inertia, ``Q (B, n) -> (B, n, n)``.
        force_batch: optional vectorised force, ``(Q (B, n), QD (B, n)) -> (B, n)``.
        name: a label used in messages.
        kernels: optional ``(inertia(q, p), force(q, qd, p), p)``: Numba kernels of the same
            two functions with their data ``p``, for the compiled engine (without them it
            compiles ``inertia`` and ``generalized_force`` themselves when they are plain
            functions).
        inertia_derivative: optional ``(q (n,), a (n,)) -> d(B(q) a)/dq (n, n)``, exact. With
            it the discrete step gives its exact sensitivities (``df/dqd = (d(B(q) qd)/dq)^T``
            for ``f = dL/dq``: the mixed partials of the kinetic energy) for rows reading up to ``x_{k+2}`` -- relative degree 2, every
            joint-space and Cartesian barrier -- and the host engine's tangents are exact
            (:mod:`dtcbf.engines.derivatives`).
        force_derivative: optional ``(q, qd) -> df/dq (n, n)``, exact: the sensitivities of
            longer rollouts (relative degree 3 and more) need it too.

    The functions are called once at construction (at ``q = qd = 0`` and at one other
    configuration) to check their shapes, symmetry of ``B`` and the agreement of the batch
    versions with the single ones.
    """

    n: int
    inertia: Callable[[np.ndarray], np.ndarray]
    generalized_force: Callable[[np.ndarray, np.ndarray], np.ndarray]
    _: KW_ONLY
    inertia_batch: Callable[[np.ndarray], np.ndarray] | None = None
    force_batch: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    name: str = "manipulator"
    kernels: tuple[Any, Any, Any] | None = None
    inertia_derivative: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    force_derivative: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None

    def __post_init__(self) -> None:
        n = self.n
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
            raise ValidationError(f"n must be a positive integer (number of joints), got {n!r}")
        for label in ("inertia", "generalized_force"):
            if not callable(getattr(self, label)):
                raise ValidationError(
                    f"{label} must be callable, got {getattr(self, label)!r}; "
                    "see the ManipulatorModel docstring for its signature"
                )
        for label in ("inertia_batch", "force_batch", "inertia_derivative", "force_derivative"):
            fn = getattr(self, label)
            if fn is not None and not callable(fn):
                raise ValidationError(f"{label} must be callable or None, got {fn!r}")
        self._probe()

    def _probe(self) -> None:
        """Call every function once and check shapes and consistency."""
        n = self.n
        probes = np.stack([np.zeros(n), 0.1 * np.arange(1, n + 1)])
        Bs, fs = [], []
        for q in probes:
            B = np.asarray(self.inertia(q.copy()), dtype=float)
            if B.shape != (n, n):
                raise ShapeError(
                    f"{self.name}: inertia(q) returned shape {B.shape}, expected ({n}, {n})"
                )
            if not np.isfinite(B).all():
                raise ValidationError(f"{self.name}: inertia(q) is not finite at q={q}: {B}")
            if not np.allclose(B, B.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(B).max())):
                raise ValidationError(
                    f"{self.name}: inertia(q) is not symmetric at q={q}: {B}; "
                    "B(q) must be the symmetric inertia matrix"
                )
            f = np.asarray(self.generalized_force(q.copy(), q.copy()), dtype=float)
            if f.shape != (n,):
                raise ShapeError(
                    f"{self.name}: generalized_force(q, qd) returned shape {f.shape}, "
                    f"expected ({n},)"
                )
            Bs.append(B)
            fs.append(f)
        if self.inertia_batch is not None:
            Bb = np.asarray(self.inertia_batch(probes.copy()), dtype=float)
            if Bb.shape != (2, n, n):
                raise ShapeError(
                    f"{self.name}: inertia_batch(Q) returned shape {Bb.shape} for Q of shape "
                    f"(2, {n}), expected (2, {n}, {n})"
                )
            _check_agree(self.name, "inertia_batch", "inertia", Bb, np.stack(Bs))
        if self.force_batch is not None:
            fb = np.asarray(self.force_batch(probes.copy(), probes.copy()), dtype=float)
            if fb.shape != (2, n):
                raise ShapeError(
                    f"{self.name}: force_batch(Q, QD) returned shape {fb.shape} for Q of shape "
                    f"(2, {n}), expected (2, {n})"
                )
            _check_agree(self.name, "force_batch", "generalized_force", fb, np.stack(fs))


def _check_agree(model: str, batch: str, single: str, a: np.ndarray, b: np.ndarray) -> None:
    if not np.allclose(a, b, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(b).max()))):
        raise ValidationError(
            f"{model}: {batch} disagrees with {single} (max difference "
            f"{float(np.abs(a - b).max()):.3g}); the batch function must return the single "
            "function's value for every row"
        )


def _check_time_step(T: Any) -> float:
    if isinstance(T, bool) or not isinstance(T, (int, float, np.integer, np.floating)):
        raise ValidationError(f"T must be a positive finite number [s], got {T!r}")
    T_ = float(T)
    if not (math.isfinite(T_) and T_ > 0.0):
        raise ValidationError(f"T must be a positive finite time step [s], got {T_!r}")
    return T_


class DiscreteManipulator(DiscreteSystem):
    """The explicit manipulator step of eqs. (27)/(28) as a :class:`DiscreteSystem`.

    Build it with :func:`discrete_manipulator`. State ``x = (q, qd)`` of shape ``(2n,)``
    ([rad], [rad/s]), input ``u`` of shape ``(n,)`` [N m].

    Attributes:
        model: the :class:`ManipulatorModel`.
        T: the sampling time [s].
        n: number of joints.
        policy: ``"unit"``, ``"reference-ratio"`` or ``"callable"``.
        reference_velocity: ``t -> rd(t) (n,)`` for the reference-ratio policy, else ``None``.
        ratio_threshold: below this ``|rd_i(t_k)|`` the reference-ratio policy uses ``a = 1``.
    """

    @known_kwargs
    def __init__(
        self,
        model: ManipulatorModel,
        *,
        T: float,
        a: str | Callable[[int], Any] = "unit",
        reference_velocity: Callable[[float], Any] | None = None,
        ratio_threshold: float = 1e-3,
        name: str | None = None,
    ) -> None:
        if not isinstance(model, ManipulatorModel):
            raise ValidationError(
                f"model must be a ManipulatorModel, got {type(model).__name__}; "
                "wrap inertia and generalized_force in ManipulatorModel(n, inertia, force)"
            )
        self.model = model
        self.T = _check_time_step(T)
        self.n = n = model.n
        if isinstance(ratio_threshold, bool) or not isinstance(
            ratio_threshold, (int, float, np.integer, np.floating)
        ):
            raise ValidationError(
                f"ratio_threshold must be a non-negative number [rad/s], got {ratio_threshold!r}"
            )
        thr = float(ratio_threshold)
        if not (math.isfinite(thr) and thr >= 0.0):
            raise ValidationError(
                f"ratio_threshold must be a non-negative finite number [rad/s], got {thr!r}"
            )
        self.ratio_threshold = thr
        if reference_velocity is not None and not callable(reference_velocity):
            raise ValidationError(
                f"reference_velocity must be callable t -> rd(t) of shape ({n},), "
                f"got {reference_velocity!r}"
            )
        self.reference_velocity = reference_velocity
        self._a_fn: Callable[[int], Any] | None
        if isinstance(a, str):
            if a not in _POLICIES:
                raise ValidationError(
                    f"a={a!r} is not a known slope policy; use one of {_POLICIES} "
                    f"or a callable a(k) -> array of shape ({n},)"
                )
            if a == "reference-ratio" and reference_velocity is None:
                raise ValidationError(
                    "a='reference-ratio' needs reference_velocity=t -> rd(t) of shape "
                    f"({n},); pass it, or use a='unit'"
                )
            self.policy = a
            self._a_fn = None
        elif callable(a):
            self.policy = "callable"
            self._a_fn = a
        else:
            raise ValidationError(
                f"a must be 'unit', 'reference-ratio' or a callable a(k) -> array of shape "
                f"({n},), got {a!r}"
            )
        self._unit = self.policy == "unit"
        self._inertia = model.inertia
        self._force = model.generalized_force
        self._xshape = (2 * n,)
        self._ushape = (n,)
        # right-hand side template [p0 | T I] of the control-affine solve
        self._rhs_template = np.hstack([np.zeros((n, 1)), self.T * np.eye(n)])
        self._G_template = np.zeros((2 * n, n))
        if not self._unit:
            self.a(0)  # check the policy's output once, at construction
        super().__init__(
            self._step_impl,
            nx=2 * n,
            nu=n,
            step_batch=self._step_batch_impl,
            control_affine=self._control_affine_impl,
            dt=self.T,
            name=name if name is not None else f"discrete {model.name}",
        )

    # -- the slope policy a_k -------------------------------------------------------------

    def a(self, k: int) -> np.ndarray:
        """Return ``a_k`` of eq. (27), shape ``(n,)``.

        ``unit``: ones. ``reference-ratio``: ``rd_i(t_{k+1}) / rd_i(t_k)`` with ``t_k = k T``,
        and 1 where ``|rd_i(t_k)| < ratio_threshold``. ``callable``: ``a(k)``.
        """
        n = self.n
        if self._unit:
            return np.ones(n)
        if self._a_fn is not None:
            out = np.asarray(self._a_fn(k), dtype=float)
            if out.shape != (n,):
                raise ShapeError(
                    f"a(k) returned shape {out.shape} at k={k}, expected ({n},); "
                    "the slope policy must return one factor per joint"
                )
            return out
        rv = cast(Callable[[float], Any], self.reference_velocity)  # set, by __init__
        r0 = np.asarray(rv(k * self.T), dtype=float)
        r1 = np.asarray(rv((k + 1) * self.T), dtype=float)
        if r0.shape != (n,) or r1.shape != (n,):
            bad = r0.shape if r0.shape != (n,) else r1.shape
            raise ShapeError(
                f"reference_velocity(t) returned shape {bad}, expected ({n},); "
                "it must return the reference joint velocity rd(t) [rad/s]"
            )
        return np.divide(r1, r0, out=np.ones(n), where=np.abs(r0) >= self.ratio_threshold)

    # -- single step ----------------------------------------------------------------------

    def _check_xu(self, x: Any, u: Any) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape != self._xshape:
            raise ShapeError(
                f"x has shape {x.shape}, expected {self._xshape}: the state is (q, qd) "
                f"with {self.n} joints"
            )
        if u.shape != self._ushape:
            raise ShapeError(f"u has shape {u.shape}, expected {self._ushape} (joint torques)")
        return x, u

    def _solve(self, B: np.ndarray, rhs: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Solve ``B X = rhs`` for symmetric positive-definite ``B`` (Cholesky, else LU)."""
        _, sol, info = lapack.dposv(B, rhs)
        if info == 0:
            return sol
        _, _, sol, info = lapack.dgesv(B, rhs)
        if info != 0:
            raise ValidationError(
                f"{self.model.name}: the inertia matrix B(q) is singular at q={q}; "
                "B(q) must be positive definite"
            )
        return sol

    def _q_next(self, q: np.ndarray, qd: np.ndarray, k: int) -> np.ndarray:
        if self._unit:
            return q + self.T * qd
        return q + self.a(k) * (self.T * qd)

    def _step_impl(self, x: Any, u: Any, k: int) -> np.ndarray:
        x, u = self._check_xu(x, u)
        n = self.n
        q = x[:n]
        qd = x[n:]
        q1 = self._q_next(q, qd, k)
        p = self._inertia(q).dot(qd) + self.T * (self._force(q, qd) + u)
        return np.concatenate((q1, self._solve(self._inertia(q1), p, q1)))

    def _control_affine_impl(self, x: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        if x.shape != self._xshape:
            raise ShapeError(f"x has shape {x.shape}, expected {self._xshape}")
        n = self.n
        q = x[:n]
        qd = x[n:]
        q1 = self._q_next(q, qd, k)
        rhs = self._rhs_template.copy()
        rhs[:, 0] = self._inertia(q).dot(qd) + self.T * self._force(q, qd)
        sol = self._solve(self._inertia(q1), rhs, q1)
        G = self._G_template.copy()
        G[n:] = sol[:, 1:]
        return np.concatenate((q1, sol[:, 0])), G

    # -- exact sensitivities (dtcbf.engines.derivatives) ------------------------------------

    @property
    def derivative_horizon(self) -> int:
        """2 with the model's ``inertia_derivative`` (``q_{k+1}`` does not depend on ``u_k``,
        so ``df/dq`` is first read at ``x_{k+2}``), unbounded with ``force_derivative`` too,
        else 0."""
        if self.model.inertia_derivative is None:
            return 0
        return 2 if self.model.force_derivative is None else 1 << 30

    def sensitivity(
        self, x: np.ndarray, u: np.ndarray, k: int, S: np.ndarray | None,
        reads: tuple[int, ...] | None = None,
    ) -> np.ndarray:  # fmt: skip
        """``d x_{k+1} / d u`` from ``S = d x_k / d u`` (``None``: 0) through eqs. (27)/(28):
        ``dq_{k+1} = dq + a T dqd`` and ``B(q_{k+1}) dqd_{k+1} = dp - d(B(q_{k+1}) qd_{k+1})/dq
        dq_{k+1}`` with ``dp = (d(B qd)/dq + T df/dq) dq + (B + T df/dqd) dqd + T du`` and
        ``df/dqd = (d(B qd)/dq)^T``; ``reads`` within ``q``: ``dq_{k+1}`` alone."""
        model, n, T = self.model, self.n, self.T
        dB = cast(Callable[[np.ndarray, np.ndarray], np.ndarray], model.inertia_derivative)
        q, qd = x[:n], x[n:]
        if S is None:
            dq1 = np.zeros((n, n))
        else:
            dq1 = S[:n] + (1.0 if self._unit else self.a(k)[:, None]) * (T * S[n:])
        if reads is not None and S is not None and (not reads or max(reads) < n):
            # positions only: dq_{k+1} = dq + a T dqd, no dynamics (the velocities nan)
            return np.vstack((dq1, np.full((n, S.shape[1]), np.nan)))
        q1 = self._q_next(q, qd, k)
        M, M1 = self._inertia(q), self._inertia(q1)
        dp = T * np.eye(n)
        if S is not None:
            Sq, Sv = S[:n], S[n:]
            dBq = dB(q, qd)
            dp += (M + T * dBq.T) @ Sv  # df/dqd = (d(B qd)/dq)^T (f = dL/dq)
            if np.any(Sq):
                if model.force_derivative is None:
                    raise ValidationError(
                        f"{self.model.name}: the sensitivity of x_(k+3) needs df/dq; give the "
                        "model force_derivative=(q, qd) -> df/dq"
                    )
                dp += (dBq + T * model.force_derivative(q, qd)) @ Sq
        p = M.dot(qd) + T * (self._force(q, qd) + u)
        qd1 = self._solve(M1, p, q1)
        if np.any(dq1):
            dp -= dB(q1, qd1) @ dq1
        return np.vstack((dq1, self._solve(M1, dp, q1)))

    # -- batch step -----------------------------------------------------------------------

    def _inertia_many(self, Q: np.ndarray) -> np.ndarray:
        if self.model.inertia_batch is not None:
            return np.asarray(self.model.inertia_batch(Q), dtype=float)
        if _same_rows(Q):  # a rollout's candidates share q_k (and q_{k+1}): one call
            return np.broadcast_to(self._inertia(Q[0]), (Q.shape[0], self.n, self.n))
        return np.array([self._inertia(q) for q in Q], dtype=float).reshape(-1, self.n, self.n)

    def _force_many(self, Q: np.ndarray, QD: np.ndarray) -> np.ndarray:
        if self.model.force_batch is not None:
            return np.asarray(self.model.force_batch(Q, QD), dtype=float)
        if _same_rows(Q) and _same_rows(QD):
            return np.broadcast_to(self._force(Q[0], QD[0]), (Q.shape[0], self.n))
        return np.array([self._force(q, qd) for q, qd in zip(Q, QD)], dtype=float).reshape(
            -1, self.n
        )

    def partial_step(
        self, X: np.ndarray, U: np.ndarray, k: int, entries: tuple[int, ...]
    ) -> np.ndarray:
        """Where only joint positions are read, ``q_{k+1} = q_k + a_k T qd_k`` alone (no
        dynamics: the velocities are ``nan``); else the whole step."""
        n = self.n
        if not entries or max(entries) >= n:
            return self._batch(X, U, k)
        out = np.full(X.shape, np.nan)
        np.multiply(X[:, n:], self._position_step(k), out=out[:, :n])
        out[:, :n] += X[:, :n]
        return out

    def _position_step(self, k: int) -> Any:
        """``T a_k``: the batched steps' ``q_{k+1} = q_k + (T a_k) qd_k``."""
        return self.T if self._unit else self.T * self.a(k)

    def _step_batch_impl(self, X: Any, U: Any, k: int) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        n = self.n
        if X.ndim != 2 or X.shape[1] != 2 * n:
            raise ShapeError(f"X has shape {X.shape}, expected (B, {2 * n})")
        if U.shape != (X.shape[0], n):
            raise ShapeError(f"U has shape {U.shape}, expected ({X.shape[0]}, {n})")
        Q = X[:, :n]
        QD = X[:, n:]
        out = np.empty_like(X)
        Q1 = out[:, :n]
        np.multiply(QD, self._position_step(k), out=Q1)
        Q1 += Q
        P = self._inertia_many(Q) @ QD[:, :, None]  # (B, n, 1)
        F = self._force_many(Q, QD) + U
        F *= self.T
        P[:, :, 0] += F
        try:
            out[:, n:] = np.linalg.solve(self._inertia_many(Q1), P)[:, :, 0]
        except np.linalg.LinAlgError as exc:
            raise ValidationError(
                f"{self.model.name}: the inertia matrix B(q) is singular for some row of the "
                "batch; B(q) must be positive definite"
            ) from exc
        return out

    def __repr__(self) -> str:
        return f"DiscreteManipulator(name={self.name!r}, n={self.n}, T={self.T}, a={self.policy!r})"


def _same_rows(A: np.ndarray) -> bool:
    """Whether every row of ``A`` equals its first (a batch of candidates at one state: the
    model's per-row functions are then called once; the same numbers, fewer calls)."""
    return A.shape[0] > 1 and bool((A == A[0]).all())


@known_kwargs
def discrete_manipulator(
    model: ManipulatorModel,
    *,
    T: float,
    a: str | Callable[[int], Any] = "unit",
    reference_velocity: Callable[[float], Any] | None = None,
    ratio_threshold: float = 1e-3,
    name: str | None = None,
) -> DiscreteManipulator:
    """Discretise a manipulator by the explicit momentum step, eqs. (27)/(28).

    ``q_{k+1} = q_k + a_k * (T qd_k)``,
    ``qd_{k+1} = B(q_{k+1})^{-1} [B(q_k) qd_k + T f(q_k, qd_k) + T u_k]``.

    Args:
        model: the manipulator's inertia and generalised force (``f = dL/dq``).
        T: sampling time [s], positive and finite.
        a: the slope policy ``a_k`` (n,): ``"unit"`` (a_k = 1, the default), ``"reference-ratio"``
            (``a_{k,i} = rd_i(t_{k+1}) / rd_i(t_k)``, ``t_k = k T``, and 1 where
            ``|rd_i(t_k)| < ratio_threshold``), or a callable ``a(k) -> (n,)``.
        reference_velocity: ``t -> rd(t)`` of shape ``(n,)`` [rad/s]; required by
            ``"reference-ratio"``.
        ratio_threshold: the ``|rd_i(t_k)|`` below which ``"reference-ratio"`` uses 1 [rad/s].
        name: a label used in messages; defaults to ``"discrete <model.name>"``.

    Returns:
        A :class:`DiscreteManipulator` (a :class:`DiscreteSystem`) with ``nx = 2n``, ``nu = n``,
        a vectorised ``step_batch`` and ``control_affine(x, k) -> (f0, G)`` with
        ``G = [0; T B(q_{k+1})^{-1}]``.

    Raises:
        ValidationError: for a bad ``T``, an unknown policy, ``"reference-ratio"`` without
            ``reference_velocity``, or a bad ``ratio_threshold``.
        ShapeError: if the policy or the reference velocity returns the wrong shape.
    """
    return DiscreteManipulator(
        model,
        T=T,
        a=a,
        reference_velocity=reference_velocity,
        ratio_threshold=ratio_threshold,
        name=name,
    )


def momentum_residual(
    model: ManipulatorModel, x_k: Any, u_k: Any, x_next: Any, T: float
) -> np.ndarray:
    """Residual of the discrete Lagrange equation (26), shape ``(n,)`` [N m s].

    Returns ``B(q_{k+1}) qd_{k+1} - B(q_k) qd_k - T f(q_k, qd_k) - T u_k``; it vanishes (to
    rounding) for the step of :func:`discrete_manipulator`, whatever the slope policy.
    """
    n = model.n
    T_ = _check_time_step(T)
    x0 = as_vector(x_k, "x_k", 2 * n)
    x1 = as_vector(x_next, "x_next", 2 * n)
    u = as_vector(u_k, "u_k", n)
    q0, qd0 = x0[:n], x0[n:]
    q1, qd1 = x1[:n], x1[n:]
    B0 = np.asarray(model.inertia(q0), dtype=float)
    B1 = np.asarray(model.inertia(q1), dtype=float)
    f0 = np.asarray(model.generalized_force(q0, qd0), dtype=float)
    return B1 @ qd1 - B0 @ qd0 - T_ * f0 - T_ * u
