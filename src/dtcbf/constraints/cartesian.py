"""Cartesian barriers: the position of a frame of a Pinocchio model kept in a region.

For a manipulator with state ``x = (q, qd)`` (``2n``,) and a frame ``F`` of its Pinocchio model
(a link, the end effector, a tool point), ``p(q)`` (3,) [m] is the position of ``F``'s origin
in the model's world frame, by forward kinematics (``pinocchio.forwardKinematics`` and
``pinocchio.updateFramePlacement`` on the model's own ``Data``). The barriers, each safe where
``h >= 0``:

* :func:`frame_half_space`: ``h = offset - normal . p(q)`` (safe where ``normal . p <= offset``,
  the sign of :func:`dtcbf.half_space`);
* :func:`frame_above`: ``h = p_z(q) - height``, the table plane ("keep the frame above the
  table top at ``z = height``");
* :func:`frame_box`: ``h = p_i(q) - lower_i`` and ``h = upper_i - p_i(q)``, one barrier per
  finite face;
* :func:`frame_sphere_keepout`: ``h = ||p(q) - centre|| - radius`` [m], the distance to the
  sphere's surface (not its square).

Gradients: each barrier gives ``dh/dx`` exactly from the frame's Jacobian
(``pinocchio.computeFrameJacobian``), which the host engine's exact tangents read
(:mod:`dtcbf.engines.derivatives`).

Relative degree: ``h`` depends on ``q`` only. Under the manipulator step of eqs. (27)/(28),
``q_{k+1} = q_k + a_k T qd_k`` does not involve ``u_k`` and ``q_{k+2}`` does (through
``qd_{k+1}``), so these barriers have relative degree 2: use
``HighOrderCBF(barrier, gammas=(gamma_1, gamma_2))``. ``h(x_{k+2})`` is the Cartesian position of
``q_{k+2}``, nonlinear in ``u_k``; the filter's SQP decides those rows.

``model`` is a :class:`~dtcbf.models.PinocchioModel` (from
:func:`~dtcbf.models.pinocchio_model`, whose ``pin_model`` is used) or a ``pinocchio.Model``.
Like the model's dynamics, these barriers run on the host engine. Pinocchio is needed at call
time only (``pip install 'dtcbf[robots]'``).
"""

from __future__ import annotations

import difflib
from typing import Any

import numpy as np

from ..errors import (
    ShapeError,
    ValidationError,
    as_name,
    as_real,
    as_vector,
    known_kwargs,
    short_repr,
)
from ..models.pinocchio_model import PinFunction, as_pin_model
from .barriers import Barrier, check_name_pair

__all__ = [
    "FrameBarrier",
    "frame_half_space",
    "frame_above",
    "frame_box",
    "frame_sphere_keepout",
]

_HOST_ONLY = (
    "Pinocchio frame barriers run on the host engine (forward kinematics calls Pinocchio's C++ "
    "library, which Numba cannot compile)"
)
_AXES = ("x", "y", "z")


class _FramePosition(PinFunction):
    """``q (n,) -> p (3,)``: the world position of one frame's origin."""

    dtcbf_host_only = _HOST_ONLY

    def __init__(self, model: Any, frame_id: int) -> None:
        super().__init__(model)
        self.frame_id = frame_id

    def translation(self, q: np.ndarray) -> Any:
        """``p(q)`` as Pinocchio returns it (a view into this thread's ``Data``: read it before
        the next call)."""
        p, d = self._pin, self.data()
        p.forwardKinematics(self.model, d, q)
        return p.updateFramePlacement(self.model, d, self.frame_id).translation

    def __call__(self, q: np.ndarray) -> np.ndarray:
        return np.array(self.translation(q), dtype=float)

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(p(q), dp/dq (3, n))``: the translational rows of the frame's Jacobian in the
        world's axes (``pinocchio.computeFrameJacobian``, ``LOCAL_WORLD_ALIGNED``), and the
        position from the forward kinematics that call computed."""
        p, d = self._pin, self.data()
        J = p.computeFrameJacobian(
            self.model, d, q, self.frame_id, p.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        at = np.array(p.updateFramePlacement(self.model, d, self.frame_id).translation)
        return at, np.asarray(J[:3], dtype=float)


def _runs(changes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The runs of equal rows of a batch, from ``changes`` (``(B - 1,)``: row ``b + 1``
    differs from row ``b``): each run's first row, and each row's run."""
    new = np.concatenate(([True], changes))
    return np.flatnonzero(new), np.cumsum(new) - 1


class _FrameFunction:
    """``x = (q, qd) -> h(p(q))``; subclasses define :meth:`value` of the position."""

    dtcbf_host_only = _HOST_ONLY

    def __init__(self, position: _FramePosition) -> None:
        self.position = position
        self.nq = position.nq

    def value(self, p: np.ndarray, k: int = 0) -> float:
        raise NotImplementedError

    def slope(self, p: np.ndarray, k: int = 0) -> np.ndarray:
        """``d value / d p`` (3,)."""
        raise NotImplementedError

    def gradient(self, x: Any, k: int = 0) -> np.ndarray:
        """``dh/dx`` (2n,): ``slope(p(q)) . dp/dq`` in the ``q`` entries, 0 in the ``qd`` ones
        (the frame Jacobian: exact)."""
        at, J = self.position.jacobian(self._q(x))
        out = np.zeros(2 * self.nq)
        out[: self.nq] = self.slope(at, k) @ J
        return out

    def _q(self, x: Any) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (2 * self.nq,):
            raise ShapeError(
                f"x has shape {x.shape}, expected ({2 * self.nq},): the state (q, qd) of the "
                f"{self.nq} joints of {self.position.model.name!r}"
            )
        q = x[: self.nq]
        return q if q.flags.c_contiguous else np.ascontiguousarray(q)

    #: whether :meth:`value` reads the time step (a moving obstacle)
    time_varying = False

    def __call__(self, x: Any, k: int = 0) -> float:
        return self.value(self.position.translation(self._q(x)), k)

    def batch(self, X: np.ndarray, K: Any = None) -> np.ndarray:
        """``h`` of each row of ``X (B, 2n)`` (at the time steps ``K (B,)`` when
        :attr:`time_varying`); rows whose ``q`` (and time) repeat the previous row's take its
        value (a rollout's candidates share ``q_k`` and ``q_{k+1}``): one forward kinematics
        per distinct configuration in a run."""
        X = np.asarray(X, dtype=float)
        n, B = self.nq, X.shape[0]
        times = np.zeros(B, dtype=np.int64) if K is None else np.broadcast_to(K, (B,))
        if X.ndim != 2 or X.shape[1] != 2 * n:
            return np.array([self(x, int(k)) for x, k in zip(X, times)], dtype=float)
        Q = X[:, :n]
        if B == 0:
            return np.empty(0)
        firsts, of = _runs((Q[1:] != Q[:-1]).any(axis=1))
        t = self.position.translation
        P = np.empty((firsts.shape[0], 3))
        for i, b in enumerate(firsts.tolist()):
            P[i] = t(np.ascontiguousarray(Q[b]))
        return self.values(P[of], times)

    def values(self, P: np.ndarray, times: np.ndarray) -> np.ndarray:
        """:meth:`value` of the positions ``P (B, 3)`` at the time steps ``times (B,)``."""
        return np.array([self.value(p, int(k)) for p, k in zip(P, times)], dtype=float)


class _Plane(_FrameFunction):
    """``offset - normal . p``."""

    def __init__(self, position: _FramePosition, normal: np.ndarray, offset: float) -> None:
        super().__init__(position)
        self.normal, self.offset = normal, offset

    def value(self, p: np.ndarray, k: int = 0) -> float:
        return float(self.offset - self.normal.dot(p))

    def values(self, P: np.ndarray, times: np.ndarray) -> np.ndarray:
        out: np.ndarray = self.offset - P @ self.normal
        return out

    def slope(self, p: np.ndarray, k: int = 0) -> np.ndarray:
        return -self.normal


class _Keepout(_FrameFunction):
    """``||p - centre|| - radius``; ``centre`` a point, or a function of the time step
    ``k -> (3,)`` (a moving obstacle: then time-varying)."""

    def __init__(self, position: _FramePosition, centre: Any, radius: float) -> None:
        super().__init__(position)
        self.centre, self.radius = centre, radius
        self.time_varying = callable(centre)
        self._recent: dict[int, np.ndarray] = {}  # a moving centre at the last time steps read

    def _centre(self, k: int) -> np.ndarray:
        if not self.time_varying:
            return self.centre  # type: ignore[no-any-return]
        k = int(k)
        c = self._recent.get(k)
        if c is not None:
            return c
        c = np.asarray(self.centre(k), dtype=float)
        if c.shape != (3,) or not np.isfinite(c).all():
            raise ValidationError(
                f"centre({k}) returned {short_repr(c)}; the moving centre must return a "
                "finite (3,) position [m] for each time step k"
            )
        if len(self._recent) >= 8:  # a step reads k .. k + m: keep a few
            self._recent.clear()
        self._recent[k] = c
        return c

    def value(self, p: np.ndarray, k: int = 0) -> float:
        return float(np.linalg.norm(p - self._centre(k)) - self.radius)

    def values(self, P: np.ndarray, times: np.ndarray) -> np.ndarray:
        if self.time_varying:  # the centre once per run of equal time steps of the batch
            firsts, of = _runs(times[1:] != times[:-1])
            C = np.array([self._centre(times[b]) for b in firsts.tolist()])[of]
        else:
            C = self.centre
        out: np.ndarray = np.sqrt(((P - C) ** 2).sum(axis=1)) - self.radius
        return out

    def slope(self, p: np.ndarray, k: int = 0) -> np.ndarray:
        r = p - self._centre(k)
        n = float(np.linalg.norm(r))
        return r / n if n > 0 else np.zeros(3)


class FrameBarrier(Barrier):
    """A :class:`~dtcbf.Barrier` on the position of a frame of a Pinocchio model.

    Built by :func:`frame_half_space`, :func:`frame_above`, :func:`frame_box` and
    :func:`frame_sphere_keepout`; evaluated on the state ``x = (q, qd)`` of shape ``(2n,)``.

    Attributes:
        frame: the frame's name; ``frame_id`` its index in ``pin_model.frames``.
        pin_model: the ``pinocchio.Model``.
    """

    def __init__(self, fn: _FrameFunction, *, name: str) -> None:
        super().__init__(
            fn, name=name, fn_batch=fn.batch, gradient=fn.gradient, reads=range(fn.nq),
            time_varying=fn.time_varying,
        )  # fmt: skip
        pos = fn.position
        self.pin_model = pos.model
        self.frame_id = pos.frame_id
        self.frame = str(pos.model.frames[pos.frame_id].name)
        self._position = pos

    def position(self, q: Any) -> np.ndarray:
        """The world position ``p(q)`` (3,) [m] of the frame's origin at joint positions ``q``."""
        return self._position(as_vector(q, "q", self._position.nq))

    def check_state_size(self, nx: int, where: str = "") -> None:
        """Raise :class:`ValidationError` unless ``nx == 2n``: the state ``(q, qd)`` of the
        model's ``n`` joints."""
        n = self._position.nq
        if nx != 2 * n:
            ctx = f" ({where})" if where else ""
            raise ValidationError(
                f"barrier {self.name!r} is on the frame {self.frame!r} of the Pinocchio model "
                f"{self.pin_model.name!r} with n = {n} joints and reads the state (q, qd) of "
                f"2n = {2 * n} entries, but the system has nx = {nx}{ctx}; use it on the "
                "manipulator of the same model (discrete_manipulator(pinocchio_model(...)))"
            )

    def __repr__(self) -> str:
        return f"FrameBarrier({self.name!r}, frame={self.frame!r})"


def _frame(model: Any, frame: Any) -> tuple[Any, int, str]:
    """The Pinocchio model, the frame's index and name (checked)."""
    pm = as_pin_model(model)
    names = [str(f.name) for f in pm.frames]
    if isinstance(frame, str):
        if not pm.existFrame(frame):
            near = difflib.get_close_matches(frame, names, n=3)
            hint = (
                f"did you mean {', '.join(repr(n) for n in near)}?"
                if near
                else "its frames are "
                + ", ".join(repr(n) for n in names[:12])
                + (", ..." if len(names) > 12 else "")
            )
            raise ValidationError(
                f"frame = {frame!r}: the model {pm.name!r} has no such frame; {hint}"
            )
        fid = int(pm.getFrameId(frame))
    elif isinstance(frame, (int, np.integer)) and not isinstance(frame, bool):
        fid = int(frame)
        if not 0 <= fid < len(names):
            raise ValidationError(
                f"frame = {fid}: the model {pm.name!r} has frames 0 to {len(names) - 1}; give a "
                "frame index in that range or a frame name"
            )
    else:
        raise ValidationError(
            f"frame = {short_repr(frame)} ({type(frame).__name__}); give a frame name (str), e.g. "
            f"{names[-1]!r}, or a frame index"
        )
    return pm, fid, names[fid]


def _point(value: Any, name: str) -> np.ndarray:
    return as_vector(value, name, 3)


def _finite(value: Any, name: str) -> float:
    v = as_real(value, name)
    if not np.isfinite(v):
        raise ValidationError(f"{name} = {value!r}; it must be a finite number [m]")
    return v


@known_kwargs
def frame_half_space(
    model: Any, frame: str | int, normal: Any, offset: float, *, name: str | None = None
) -> FrameBarrier:
    """``h(x) = offset - normal . p(q)``: the frame stays where ``normal . p <= offset``.

    Args:
        model: a :class:`~dtcbf.models.PinocchioModel` or a ``pinocchio.Model``.
        frame: the frame's name or index in the Pinocchio model.
        normal: ``(3,)``, nonzero, in the world frame (``h`` is in metres when it is a unit
            vector, and scales with its length otherwise).
        offset: [m] times ``|normal|``.
        name: label (default ``"<frame>_plane"``).

    Raises:
        ValidationError: unknown frame, zero or non-finite normal, non-finite offset.
        ShapeError: ``normal`` not of shape ``(3,)``.
    """
    pm, fid, fname = _frame(model, frame)
    a = _point(normal, "normal")
    if not np.any(a):
        raise ValidationError(
            "normal is (0, 0, 0); give the plane's nonzero normal, e.g. (0, 0, -1)"
        )
    b = _finite(offset, "offset")
    label = as_name(name, default=f"{fname}_plane")
    return FrameBarrier(_Plane(_FramePosition(pm, fid), a, b), name=label)


@known_kwargs
def frame_above(
    model: Any, frame: str | int, height: float, *, name: str | None = None
) -> FrameBarrier:
    """``h(x) = p_z(q) - height`` [m]: the frame stays above the horizontal plane
    ``z = height`` (a table top), ``z`` the world's vertical axis (Pinocchio's gravity is
    along ``-z`` by default).

    The same barrier as ``frame_half_space(model, frame, (0, 0, -1), -height)``.

    Args:
        model: a :class:`~dtcbf.models.PinocchioModel` or a ``pinocchio.Model``.
        frame: the frame's name or index in the Pinocchio model (e.g. the end effector's).
        height: the plane's height [m] in the world frame.
        name: label (default ``"<frame>_above"``).

    Raises:
        ValidationError: unknown frame, non-finite height.
    """
    pm, fid, fname = _frame(model, frame)
    z0 = _finite(height, "height")
    label = as_name(name, default=f"{fname}_above")
    return FrameBarrier(
        _Plane(_FramePosition(pm, fid), np.array([0.0, 0.0, -1.0]), -z0), name=label
    )


@known_kwargs
def frame_box(
    model: Any,
    frame: str | int,
    lower: Any,
    upper: Any,
    *,
    names: tuple[str, str] = ("{frame}_{axis}_min", "{frame}_{axis}_max"),
) -> list[FrameBarrier]:
    """Barriers keeping the frame in the box ``lower <= p(q) <= upper`` [m].

    One barrier per finite face: ``h = p_i - lower_i`` and ``h = upper_i - p_i``, ``i`` over
    ``x, y, z``; ``-inf`` / ``inf`` entries give none.

    Args:
        model: a :class:`~dtcbf.models.PinocchioModel` or a ``pinocchio.Model``.
        frame: the frame's name or index in the Pinocchio model.
        lower, upper: ``(3,)`` each [m] in the world frame, ``lower <= upper``.
        names: format strings for the lower and upper faces, with the fields ``{frame}``
            (the frame's name) and ``{axis}`` (``x``, ``y`` or ``z``).

    Returns:
        The barriers in the order ``x`` lower, ``x`` upper, ``y`` lower, ... (finite faces).

    Raises:
        ValidationError: unknown frame, ``lower > upper``, NaN entries, bad ``names``.
        ShapeError: ``lower`` or ``upper`` not of shape ``(3,)``.
    """
    pm, fid, fname = _frame(model, frame)
    lo = as_vector(lower, "lower", 3, allow_inf=True)
    hi = as_vector(upper, "upper", 3, allow_inf=True)
    bad = lo > hi
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValidationError(
            f"lower[{i}] = {lo[i]} exceeds upper[{i}] = {hi[i]}; each lower face must be <= the "
            "upper one"
        )
    check_name_pair(names, "('{frame}_{axis}_min', '{frame}_{axis}_max')")
    out: list[FrameBarrier] = []
    for i, axis in enumerate(_AXES):
        try:
            lo_name, hi_name = (n.format(frame=fname, axis=axis) for n in names)
        except (LookupError, ValueError) as exc:
            raise ValidationError(
                f"names = {names!r}: {exc}; a name may use the fields {{frame}} and {{axis}}"
            ) from exc
        e = np.zeros(3)
        e[i] = 1.0
        if np.isfinite(lo[i]):
            out.append(FrameBarrier(_Plane(_FramePosition(pm, fid), -e, -lo[i]), name=lo_name))
        if np.isfinite(hi[i]):
            out.append(FrameBarrier(_Plane(_FramePosition(pm, fid), e, hi[i]), name=hi_name))
    return out


@known_kwargs
def frame_sphere_keepout(
    model: Any, frame: str | int, centre: Any, radius: float, *, name: str | None = None
) -> FrameBarrier:
    """``h(x) = ||p(q) - centre|| - radius`` [m]: the frame stays outside the ball.

    ``h`` is the distance from the sphere's surface (not the squared form
    ``||p - c||^2 - r^2``), so it is in metres like the planes; it is smooth wherever
    ``p != centre``, which the safe set excludes.

    Args:
        model: a :class:`~dtcbf.models.PinocchioModel` or a ``pinocchio.Model``.
        frame: the frame's name or index in the Pinocchio model.
        centre: ``(3,)`` [m] in the world frame, or a function of the time step
            ``k -> (3,)`` for a moving obstacle (the barrier is then time-varying: the ψ chain
            reads ``h(x_{k+i}, k + i)``, the obstacle where it will be); a function of ``k``
            alone (its values at the last few time steps read are kept).
        radius: [m], positive.
        name: label (default ``"<frame>_keepout"``).

    Raises:
        ValidationError: unknown frame, non-finite centre, radius not > 0.
        ShapeError: ``centre`` not of shape ``(3,)``.
    """
    pm, fid, fname = _frame(model, frame)
    c = centre if callable(centre) else _point(centre, "centre")
    r = _finite(radius, "radius")
    if r <= 0:
        raise ValidationError(f"radius = {radius!r}; it must be > 0 [m]")
    label = as_name(name, default=f"{fname}_keepout")
    return FrameBarrier(_Keepout(_FramePosition(pm, fid), c, r), name=label)
