"""Manipulators from Pinocchio: any fixed-base arm of revolute and prismatic joints.

:func:`pinocchio_model` turns a :class:`pinocchio.Model` (or a URDF file) into a
:class:`~dtcbf.models.ManipulatorModel` for :func:`~dtcbf.models.discrete_manipulator`:

    B(q)     = M(q)                           pinocchio.crba (upper triangle, symmetrised)
    f(q, qd) = C(q, qd)^T qd - g(q)           pinocchio.computeCoriolisMatrix,
                                              pinocchio.computeGeneralizedGravity
    d(B(q) a)/dq                              pinocchio.computeRNEADerivatives at v = 0 on the
                                              model without gravity (exact)

The last gives the discrete step's exact sensitivities for rows reading up to ``x_{k+2}``
(relative degree 2: joint limits, Cartesian barriers), so the host engine's tangents are exact
(:mod:`dtcbf.engines.derivatives`). ``df/dq`` (longer rollouts) would need the second
derivatives of ``M``, which Pinocchio's Python bindings do not expose: relative degree 3 and
more on a Pinocchio model takes stencils.

``f`` is ``dL/dq`` for ``L = 1/2 qd^T M(q) qd - P(q)`` (SPEC Sec. 1): with Pinocchio's
Christoffel-consistent Coriolis matrix (``dM/dt - 2C`` skew), ``C^T qd = 1/2 qd^T (dM/dq) qd``
and ``g = dP/dq``. It is **not** the textbook ``-(C qd + g)``.

:func:`joint_limits_of` reads the position, velocity and effort limits the model carries (from
the URDF's ``<limit>`` tags); absent limits are ``-inf`` / ``inf``.

Pinocchio is an optional dependency (``pip install 'dtcbf[robots]'``), imported on the first
call: ``import dtcbf`` and ``import dtcbf.models`` work without it. Pinocchio's functions are
C++ behind Python bindings, so a filter on such a model runs on the host engine (with
``engine="auto"``, one :class:`~dtcbf.errors.EngineWarning` says so; ``engine="host"`` chooses
it silently).
"""

from __future__ import annotations

import difflib
import os
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import (
    DTCBFError,
    ShapeError,
    ValidationError,
    as_name,
    as_vector,
    known_kwargs,
    short_repr,
)
from .manipulator import ManipulatorModel

__all__ = ["PinocchioModel", "JointLimits", "pinocchio_model", "joint_limits_of"]

#: the reason the compiled engine gives for not compiling Pinocchio functions (read by
#: :func:`dtcbf.engines.compiled._user` through the ``dtcbf_host_only`` attribute)
HOST_ONLY = (
    "Pinocchio models run on the host engine (their functions call Pinocchio's C++ library, "
    "which Numba cannot compile)"
)

# the joint types whose configuration is one number with nq == nv == 1
_SUPPORTED = frozenset(
    {
        "JointModelRX",
        "JointModelRY",
        "JointModelRZ",
        "JointModelRevoluteUnaligned",
        "JointModelPX",
        "JointModelPY",
        "JointModelPZ",
        "JointModelPrismaticUnaligned",
    }
)
_FLOAT_MAX = float(np.finfo(float).max)


def import_pinocchio() -> Any:
    """The ``pinocchio`` module, imported on first use.

    Raises:
        DTCBFError: if Pinocchio is not installed, with the command that installs it.
    """
    try:
        import pinocchio
    except ImportError as exc:
        raise DTCBFError(
            "this needs Pinocchio (the 'pin' package), which is not installed "
            f"({type(exc).__name__}: {exc}); install it with: pip install 'dtcbf[robots]'"
        ) from exc
    return pinocchio


# -- the functions of the model ---------------------------------------------------------------


class PinFunction:
    """A function of a Pinocchio model, with one ``pinocchio.Data`` per thread.

    ``Data`` is Pinocchio's scratch space: two threads sharing one would overwrite each other's
    intermediate results, so each thread gets its own (made on its first call). Pickles without
    its ``Data`` (made again where it is unpickled).
    """

    dtcbf_host_only = HOST_ONLY

    def __init__(self, model: Any) -> None:
        self.model = model
        self.nq = int(model.nq)
        self._setup()

    def _setup(self) -> None:
        self._local = threading.local()
        self._pin = import_pinocchio()

    def data(self) -> Any:
        """This thread's ``pinocchio.Data`` for :attr:`model`."""
        d = getattr(self._local, "data", None)
        if d is None:
            d = self._local.data = self.model.createData()
        return d

    def _vector(self, value: Any, name: str) -> np.ndarray:
        arr = np.ascontiguousarray(value, dtype=float)
        if arr.shape != (self.nq,):
            raise ShapeError(
                f"{name} has shape {arr.shape}, expected ({self.nq},): one entry per joint of "
                f"the Pinocchio model {self.model.name!r}"
            )
        return arr

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in ("_local", "_pin")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._setup()


class _Inertia(PinFunction):
    """``q (n,) -> M(q) (n, n)``: ``pinocchio.crba``'s upper triangle, mirrored below."""

    def __init__(self, model: Any) -> None:
        super().__init__(model)
        n = self.nq
        rows, cols = np.tril_indices(n, -1)
        # flat indices of the strict lower triangle and of their mirrors in the upper one
        self._lower = rows * n + cols
        self._upper = cols * n + rows

    def __call__(self, q: Any) -> np.ndarray:
        q = self._vector(q, "q")
        B = np.array(self._pin.crba(self.model, self.data(), q), dtype=float)
        flat = B.reshape(-1)
        flat[self._lower] = flat[self._upper]
        return B


class _Force(PinFunction):
    """``(q, qd) -> C(q, qd)^T qd - g(q) (n,)``, which is ``dL/dq``."""

    def __call__(self, q: Any, qd: Any) -> np.ndarray:
        q = self._vector(q, "q")
        qd = self._vector(qd, "qd")
        p, d = self._pin, self.data()
        C = p.computeCoriolisMatrix(self.model, d, q, qd)
        Cqd = C.T.dot(qd)  # before the next call reuses the Data
        return Cqd - p.computeGeneralizedGravity(self.model, d, q)


class _InertiaDerivative(PinFunction):
    """``(q, a) -> d(M(q) a)/dq (n, n)``: ``pinocchio.computeRNEADerivatives``' ``dtau/dq`` at
    ``v = 0`` on the model without gravity (``tau = M(q) a`` there), exact."""

    def __init__(self, model: Any) -> None:
        free = import_pinocchio().Model(model)
        free.gravity.linear = np.zeros(3)
        super().__init__(free)
        self._zero = np.zeros(self.nq)

    def __call__(self, q: Any, a: Any) -> np.ndarray:
        q = self._vector(q, "q")
        a = self._vector(a, "a")
        out = self._pin.computeRNEADerivatives(self.model, self.data(), q, self._zero, a)
        return np.array(out[0], dtype=float)


# -- limits -----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointLimits:
    """The limits a Pinocchio model carries, one entry per joint (read-only arrays ``(n,)``).

    Units are the joint's: [rad], [rad/s], [N m] for revolute joints, [m], [m/s], [N] for
    prismatic ones. A limit the model does not have (Pinocchio stores the largest float) is
    ``-inf`` / ``inf``.

    Attributes:
        names: the joint names.
        q_min, q_max: position limits.
        qd_min, qd_max: velocity limits: a URDF gives one bound per joint,
            ``|qd_i| <= velocityLimit_i``, so ``qd_min = -qd_max``.
        u_min, u_max: effort (torque or force) limits, ``lowerEffortLimit`` and
            ``upperEffortLimit``.
    """

    names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    qd_min: np.ndarray
    qd_max: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray

    def __repr__(self) -> str:
        return f"JointLimits(names={self.names!r}, ...)"


def _limit(values: Any) -> np.ndarray:
    arr = np.array(values, dtype=float)
    arr[arr >= _FLOAT_MAX] = np.inf
    arr[arr <= -_FLOAT_MAX] = -np.inf
    arr.flags.writeable = False
    return arr


def _read_limits(model: Any) -> JointLimits:
    names = tuple(str(n) for n in list(model.names)[1:])
    qd_max = _limit(np.abs(np.asarray(model.velocityLimit, dtype=float)))
    upper = getattr(model, "upperEffortLimit", None)
    lower = getattr(model, "lowerEffortLimit", None)
    if upper is None or lower is None:  # Pinocchio before 4: one symmetric bound
        upper = np.abs(np.asarray(model.effortLimit, dtype=float))
        lower = -upper
    return JointLimits(
        names=names,
        q_min=_limit(model.lowerPositionLimit),
        q_max=_limit(model.upperPositionLimit),
        qd_min=_limit(-qd_max),
        qd_max=qd_max,
        u_min=_limit(lower),
        u_max=_limit(upper),
    )


# -- the model --------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, eq=False, repr=False)
class PinocchioModel(ManipulatorModel):
    """A :class:`ManipulatorModel` computed by Pinocchio; build it with :func:`pinocchio_model`.

    ``inertia(q)`` is ``pinocchio.crba`` symmetrised, ``generalized_force(q, qd)`` is
    ``C(q, qd)^T qd - g(q)`` (``= dL/dq``), both ``(n,)``-shaped in ``q``, ``qd``.

    Attributes:
        pin_model: the ``pinocchio.Model`` (after locking), for forward kinematics
            (:mod:`dtcbf.cartesian`) and anything else Pinocchio computes. Do not modify it:
            the model's functions read it.
        limits: the model's :class:`JointLimits`.
        joint_names: the names of the ``n`` joints, in the order of ``q``.
        locked: the locked joints of the source model and the positions they are locked at.
    """

    pin_model: Any = field(repr=False)
    limits: JointLimits = field(repr=False)
    joint_names: tuple[str, ...] = ()
    locked: tuple[tuple[str, tuple[float, ...]], ...] = ()

    def __repr__(self) -> str:
        return f"PinocchioModel(name={self.name!r}, n={self.n}, joints={self.joint_names!r})"


def _close(name: str, names: Sequence[str]) -> str:
    near = difflib.get_close_matches(name, list(names), n=3)
    if near:
        return f"did you mean {', '.join(repr(n) for n in near)}?"
    shown = ", ".join(repr(n) for n in names[:12]) + (", ..." if len(names) > 12 else "")
    return f"the model's names are {shown}"


def check_joints(model: Any, what: str = "model") -> None:
    """Raise :class:`ValidationError` unless every joint of ``model`` is a 1-DoF revolute or
    prismatic joint (``nq == nv``), naming the first other one and the fix."""
    for j in range(1, int(model.njoints)):
        joint = model.joints[j]
        kind = str(joint.shortname())
        if kind not in _SUPPORTED or joint.nq != 1 or joint.nv != 1:
            name = str(model.names[j])
            if kind.startswith(("JointModelRUB", "JointModelRevoluteUnbounded")):
                fix = (
                    "a URDF 'continuous' joint is stored as (cos q, sin q); make it a 'revolute' "
                    "joint with limits in the URDF, or lock it"
                )
            elif kind in ("JointModelFreeFlyer", "JointModelPlanar"):
                fix = "a floating or planar base is not a manipulator: build the model fixed-base"
            else:
                fix = f"lock it (lock=[{name!r}]) or replace it by revolute/prismatic joints"
            raise ValidationError(
                f"{what}: joint {name!r} is a {kind} (nq = {joint.nq}, nv = {joint.nv}); only "
                f"1-DoF revolute and prismatic joints (nq == nv == 1) are supported. Fix: {fix}"
            )
    if int(model.nv) < 1:
        raise ValidationError(f"{what} has no joint to move (nv = 0); give a model with joints")


def _load(model_or_urdf: Any) -> Any:
    p = import_pinocchio()
    if isinstance(model_or_urdf, p.Model):
        return p.Model(model_or_urdf)  # a copy: later changes to the caller's model are theirs
    if isinstance(model_or_urdf, (str, os.PathLike)):
        path = os.fspath(model_or_urdf)
        if not os.path.isfile(path):
            raise ValidationError(
                f"model_or_urdf = {path!r} is not a file; give the path of a URDF file or a "
                "pinocchio.Model"
            )
        try:
            return p.buildModelFromUrdf(path)
        except Exception as exc:  # noqa: BLE001 - Pinocchio's parser raises several types
            raise ValidationError(
                f"model_or_urdf = {path!r}: Pinocchio could not read it as a URDF "
                f"({type(exc).__name__}: {exc}); give a valid URDF file"
            ) from exc
    raise ValidationError(
        f"model_or_urdf = {short_repr(model_or_urdf)} ({type(model_or_urdf).__name__}); give a "
        "pinocchio.Model or the path of a URDF file (str or os.PathLike)"
    )


def _lock(model: Any, lock: Any) -> tuple[Any, tuple[tuple[str, tuple[float, ...]], ...]]:
    """The model with the joints ``lock`` names fixed (``pinocchio.buildReducedModel``)."""
    p = import_pinocchio()
    if isinstance(lock, Mapping):
        items = list(lock.items())
    elif isinstance(lock, (str, bytes)):
        raise ValidationError(
            f"lock = {lock!r}; give a sequence of joint names, e.g. lock=[{lock!r}], or a "
            "mapping {name: position}"
        )
    else:
        try:
            items = [(n, None) for n in lock]
        except TypeError:
            raise ValidationError(
                f"lock = {short_repr(lock)}; give a sequence of joint names or a mapping "
                "{name: position}"
            ) from None
    if not items:
        return model, ()
    names = [str(n) for n in list(model.names)[1:]]
    q_ref = np.array(p.neutral(model), dtype=float)
    ids: list[int] = []
    done: list[tuple[str, tuple[float, ...]]] = []
    for name, value in items:
        if not isinstance(name, str):
            raise ValidationError(f"lock holds {short_repr(name)}; joint names must be str")
        if name not in names:
            raise ValidationError(
                f"lock: the model {model.name!r} has no joint {name!r}; {_close(name, names)}"
            )
        jid = int(model.getJointId(name))
        if jid in ids:
            raise ValidationError(f"lock names the joint {name!r} twice")
        joint = model.joints[jid]
        lo, nq = int(joint.idx_q), int(joint.nq)
        if value is not None:
            q_ref[lo : lo + nq] = as_vector(value, f"lock[{name!r}]", nq)
        ids.append(jid)
        done.append((name, tuple(float(v) for v in q_ref[lo : lo + nq])))
    if len(ids) == len(names):
        raise ValidationError(
            f"lock names every joint of {model.name!r}; leave at least one joint free"
        )
    # buildReducedModel re-parents the frames and needs each joint's JOINT frame: without
    # them it fails, or crashes the interpreter, so they are checked first
    fix = (
        "a model from a URDF has them; for a model built in code, call "
        "model.addJointFrame(joint_id, parent_frame) after each addJoint and give the frames "
        "added with addFrame their parent frame"
    )
    with_frame = {int(f.parentJoint) for f in model.frames if f.type == p.FrameType.JOINT}
    missing = [names[j - 1] for j in range(1, int(model.njoints)) if j not in with_frame]
    if missing:
        raise ValidationError(
            f"lock: the model {model.name!r} has no joint frame for the joint(s) "
            f"{', '.join(repr(n) for n in missing)}, which pinocchio.buildReducedModel needs "
            f"({fix})"
        )
    try:
        reduced = p.buildReducedModel(model, ids, q_ref)
    except Exception as exc:  # noqa: BLE001 - Pinocchio's checks raise ValueError, RuntimeError
        raise ValidationError(
            f"lock: pinocchio.buildReducedModel refused the model {model.name!r} "
            f"({type(exc).__name__}: {exc}); its frames must form a consistent tree ({fix})"
        ) from exc
    return reduced, tuple(done)


@known_kwargs
def pinocchio_model(
    model_or_urdf: Any, *, lock: Any = (), name: str | None = None
) -> PinocchioModel:
    """A :class:`ManipulatorModel` from a Pinocchio model or a URDF file.

    ``B(q) = M(q)`` by ``pinocchio.crba`` and ``f(q, qd) = C(q, qd)^T qd - g(q)`` (``= dL/dq``,
    SPEC Sec. 1) by ``pinocchio.computeCoriolisMatrix`` and
    ``pinocchio.computeGeneralizedGravity``, with the model's gravity (Pinocchio's default is
    9.81 m/s^2 along ``-z``).

    Args:
        model_or_urdf: a ``pinocchio.Model`` (copied), or the path of a URDF file (``str`` or
            ``os.PathLike``, read by ``pinocchio.buildModelFromUrdf``; a fixed base).
        lock: joints to lock (``pinocchio.buildReducedModel``): a sequence of joint names, each
            locked at its neutral position (0 for revolute and prismatic joints), or a mapping
            ``{name: position}`` (one number for a 1-DoF joint, the joint's ``nq`` numbers
            otherwise). E.g. ``lock=["panda_finger_joint1", "panda_finger_joint2"]``.
        name: a label used in messages (default: the Pinocchio model's name).

    Returns:
        A :class:`PinocchioModel` with ``n = nv`` joints, ``pin_model`` (the reduced model),
        ``limits`` (:class:`JointLimits`) and ``joint_names``.

    Raises:
        DTCBFError: if Pinocchio is not installed (``pip install 'dtcbf[robots]'``).
        ValidationError: for a path that is not a readable URDF, an unknown joint in ``lock``,
            or a joint that is not a 1-DoF revolute or prismatic joint (``nq == nv``) after
            locking (the message names it and the fix: lock it, or change it in the URDF).
    """
    model = _load(model_or_urdf)
    model, locked = _lock(model, lock)
    label = as_name(name, default=str(model.name) or "pinocchio model")
    check_joints(model, f"pinocchio_model {label!r}")
    if int(model.nq) != int(model.nv):  # implied by check_joints; kept for the shapes below
        raise ValidationError(f"{label}: nq = {model.nq} != nv = {model.nv}")
    limits = _read_limits(model)
    return PinocchioModel(
        int(model.nv),
        _Inertia(model),
        _Force(model),
        name=label,
        inertia_derivative=_InertiaDerivative(model),
        pin_model=model,
        limits=limits,
        joint_names=limits.names,
        locked=locked,
    )


def as_pin_model(model: Any, what: str = "model") -> Any:
    """The ``pinocchio.Model`` of a :class:`PinocchioModel` or a ``pinocchio.Model`` itself
    (checked: 1-DoF revolute and prismatic joints only)."""
    if isinstance(model, PinocchioModel):
        return model.pin_model
    p = import_pinocchio()
    if isinstance(model, p.Model):
        check_joints(model, what)
        return model
    raise ValidationError(
        f"{what} = {short_repr(model)} ({type(model).__name__}); give a PinocchioModel (from "
        "dtcbf.models.pinocchio_model) or a pinocchio.Model"
    )


def joint_limits_of(model: Any) -> JointLimits:
    """The position, velocity and effort limits of a :class:`PinocchioModel` or a
    ``pinocchio.Model`` (see :class:`JointLimits`; absent limits are ``-inf`` / ``inf``).

    Raises:
        DTCBFError: if Pinocchio is not installed (``pip install 'dtcbf[robots]'``).
        ValidationError: for anything else, or a model with joints other than 1-DoF revolute
            and prismatic ones.
    """
    if isinstance(model, PinocchioModel):
        return model.limits
    return _read_limits(as_pin_model(model, "joint_limits_of: model"))
