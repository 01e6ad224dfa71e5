"""Exact derivatives of the rows: forward-mode differentiation along the rollout.

Where a system gives its step's Jacobians (``DiscreteSystem(jacobian=...)``, or a subclass's
:meth:`~dtcbf.systems.DiscreteSystem.sensitivity`, as the Pinocchio manipulators do) and every
barrier a block reads gives its gradient (``Barrier(gradient=...)``; the helpers and the
Cartesian barriers do), the host engine computes the rows' Jacobian ``dg/dz`` exactly instead
of by a stencil of ``2 nz`` rollouts:

* the rollout at ``z`` holding ``u`` and its sensitivities ``S_t = dx_{k+t}/du``:
  ``S_1 = B_0``, ``S_{t+1} = A_t S_t + B_t`` (:meth:`~dtcbf.systems.DiscreteSystem.sensitivity`);
* each block's one description of its rows (:meth:`~dtcbf.constraints.blocks.ConstraintBlock.emit_rows`)
  evaluated by :class:`DualRows` on dual numbers (:class:`Dual`: a value and its gradient in
  ``z``): a barrier's value at ``x_{k+t}`` carries ``grad h(x_{k+t}) . S_t``, an input or an
  extra its unit vector, and the arithmetic of the description carries the rest.

The rows' values are the host's own (the same barrier calls and the same compiled ψ chain),
so only the Jacobian differs from the stencil's, by the stencil's truncation and rounding.

Checked, not trusted: at the first exact tangents of a filter every supplied derivative is
compared with central differences of its function at the rollout's states
(:meth:`ExactTangent.check`) -- the system's sensitivity along each input and the barriers'
gradients along the rollout's directions and a random one -- and a mismatch beyond ``1e-5``
of the derivative's size plus the differences' rounding (where two step sizes agree with each
other to ``1e-6`` and not with the derivative) raises :class:`~dtcbf.errors.ValidationError`
naming the part and the entry. A point where the two step sizes disagree (a kink) is not
judged; the next tangent's is (two points judged, at most eight tried:
:data:`CHECKED_POINTS`, :data:`TRIED_POINTS`).

What is not differentiated exactly (a barrier without ``gradient``, a nonlinear class-K
function without ``derivative``, a CLF without ``gradient``, a block with its own ``rows``, a system whose sensitivity does not reach the
horizon) makes the filter use the stencil, as before: :attr:`ExactTangent.reason` says why.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..constraints.blocks import (
    ConstraintBlock,
    RowEmitter,
    flatten_aux,
    linear_gains,
    linear_psi,
)
from ..errors import ValidationError
from ..filter.problem import StepContext
from ..systems.discrete import DiscreteSystem

__all__ = ["Dual", "DualRows", "ExactTangent", "NoDerivative"]


class NoDerivative(Exception):
    """A part of the rows has no exact derivative (the message names it): use the stencil."""


class Dual:
    """A value ``v`` (a number ``()`` or a sequence ``(n,)``) and its gradient ``d`` in ``z``
    (``v.shape + (nz,)``): the arithmetic a row description uses, differentiated."""

    __slots__ = ("v", "d")

    def __init__(self, v: Any, d: np.ndarray) -> None:
        self.v = np.asarray(v, dtype=float)
        self.d = d

    # the rules of differentiation, operand by operand (a number is a constant)
    def __add__(self, o: Any) -> Dual:
        if isinstance(o, Dual):
            return Dual(self.v + o.v, self.d + o.d)
        return Dual(self.v + o, self.d)

    __radd__ = __add__

    def __sub__(self, o: Any) -> Dual:
        if isinstance(o, Dual):
            return Dual(self.v - o.v, self.d - o.d)
        return Dual(self.v - o, self.d)

    def __rsub__(self, o: Any) -> Dual:
        return Dual(o - self.v, -self.d)

    def __neg__(self) -> Dual:
        return Dual(-self.v, -self.d)

    def __mul__(self, o: Any) -> Dual:
        if isinstance(o, Dual):
            return Dual(self.v * o.v, self.d * o.v[..., None] + o.d * self.v[..., None])
        return Dual(self.v * o, self.d * o)

    __rmul__ = __mul__

    def __truediv__(self, o: Any) -> Dual:
        if isinstance(o, Dual):
            q = self.v / o.v
            return Dual(q, (self.d - o.d * q[..., None]) / o.v[..., None])
        return Dual(self.v / o, self.d / o)

    def __rtruediv__(self, o: Any) -> Dual:
        q = o / self.v
        return Dual(q, -self.d * (q / self.v)[..., None])

    def __pow__(self, o: Any) -> Dual:
        if isinstance(o, Dual):
            raise NoDerivative("a power with a varying exponent")
        p = float(o)
        if p == 2.0:  # the common square, in the arithmetic of v * v
            return Dual(self.v * self.v, self.d * (2.0 * self.v)[..., None])
        return Dual(self.v**p, self.d * (p * self.v ** (p - 1.0))[..., None])

    def __rpow__(self, o: Any) -> Dual:
        val = float(o) ** self.v
        return Dual(val, self.d * (val * np.log(float(o)))[..., None])

    def __abs__(self) -> Dual:
        return Dual(np.abs(self.v), self.d * np.sign(self.v)[..., None])

    def __getitem__(self, t: Any) -> Dual:
        return Dual(self.v[t], self.d[t])


def _stack(items: Sequence[Any], nz: int) -> Dual:
    """A sequence of numbers and :class:`Dual` numbers as one :class:`Dual` sequence."""
    v = np.empty(len(items))
    d = np.zeros((len(items), nz))
    for t, item in enumerate(items):
        if isinstance(item, Dual):
            v[t], d[t] = item.v, item.d
        else:
            v[t] = item
    return Dual(v, d)


class DualRows(RowEmitter):
    """The emitter of :class:`ExactTangent`: a block's description evaluated at one point on
    :class:`Dual` numbers, its rows' values into ``g`` and gradients into ``J`` from row
    ``row`` on.

    Args:
        tangent: the rollout (``xs (horizon + 1, nx)``, ``S``, ``k``) of the point.
        z: the point ``(nz,)``; ``extras``: the block's columns of ``z`` (a slice).
        aux: the block's auxiliary state.
        g, J: the outputs ``(n_rows,)`` and ``(n_rows, nz)``.
    """

    __slots__ = ("tan", "z", "cols", "state_aux", "flat", "g", "J", "r")

    def __init__(
        self, tangent: _Rollout, z: np.ndarray, extras: slice, aux: Any, g: np.ndarray,
        J: np.ndarray, row: int,
    ) -> None:  # fmt: skip
        self.tan, self.z, self.cols, self.state_aux = tangent, z, extras, aux
        self.flat: np.ndarray | None = None
        self.g, self.J, self.r = g, J, row

    def _unit(self, col: int) -> Dual:
        d = np.zeros(self.z.shape[0])
        d[col] = 1.0
        return Dual(self.z[col], d)

    def u(self, j: int) -> Dual:
        return self._unit(j)

    def extra(self, j: int) -> Dual:
        return self._unit(self.cols.start + j)

    def _flat_aux(self) -> np.ndarray:
        if self.flat is None:
            self.flat = flatten_aux(self.state_aux)
        return self.flat

    def aux(self, j: int) -> float:
        return float(self._flat_aux()[j])

    def const(self, value: float) -> float:
        return value

    def barrier(self, barrier: Any, n: int) -> Dual:
        tan = self.tan
        timed = getattr(barrier, "time_varying", True)
        times = (tan.k + np.arange(n))[:, None] if timed else tan.k
        values = barrier.batch(tan.xs[:n, None, :], k=times)[:, 0]  # (n,) or (n, m)
        return Dual(values, self._gradients(barrier, n, values.shape[1:]))

    def _gradients(self, fn: Any, n: int, shape: tuple[int, ...] = ()) -> np.ndarray:
        """``grad fn(x_{k+t}) . S_t`` for ``t < n`` (zero at ``t = 0``), ``(n, *shape, nz)``
        (``shape``: ``(m,)`` for a vector of ``m`` barriers)."""
        tan = self.tan
        if not getattr(fn, "has_gradient", False):
            raise NoDerivative(f"{getattr(fn, 'name', type(fn).__name__)!r} has no gradient")
        d = np.zeros((n, *shape, self.z.shape[0]))
        nu = tan.nu
        last, reads = len(tan.S) - 1, tan.reads
        for t in range(1, n):
            grad = fn.gradient(tan.xs[t], tan.k + t)
            if t == last and reads is not None:  # the other entries are not predicted
                d[t, ..., :nu] = grad[..., reads] @ tan.S[t][reads, :]
            else:
                d[t, ..., :nu] = grad @ tan.S[t]
        return d

    def state(self, fn: Any, t: int) -> Any:
        tan = self.tan
        value = float(fn.batch(tan.xs[t : t + 1], tan.k + t)[0])
        if t == 0:
            return value
        return Dual(value, self._gradients(fn, t + 1)[t])

    def chain(self, seq: Any, alphas: Sequence[Any], gains: Sequence[Any] | None = None) -> Any:
        nz = self.z.shape[0]
        if not isinstance(seq, Dual):
            seq = _stack(list(seq), nz)
        linear = linear_gains(alphas)
        if linear is None:
            return self._curved_chain(seq, alphas, gains)
        # the value by the host's own chain (the same numbers); the gradient by the same
        # chain on the gradients where it is linear (no gains of (23)), else by the rules
        n = seq.v.shape[0]
        v2 = seq.v.reshape(n, -1)  # (n, 1), or (n, m) for a vector's components
        if gains is None:
            grad = linear_psi(np.ascontiguousarray(seq.d.reshape(n, -1)), linear, None)
            value = linear_psi(np.ascontiguousarray(v2), linear, None)
            return Dual(value.reshape((-1, *seq.v.shape[1:])), grad.reshape((-1, *seq.d.shape[1:])))
        cur = self._curved_chain(seq, alphas, gains)
        timed = [np.reshape(np.asarray(g.v if isinstance(g, Dual) else g, float), (-1, 1))
                 for g in gains]  # fmt: skip
        value = linear_psi(np.ascontiguousarray(v2), linear, timed)
        return Dual(value.reshape(cur.v.shape), cur.d)

    def _curved_chain(self, seq: Dual, alphas: Sequence[Any], gains: Sequence[Any] | None) -> Dual:
        """The chain (16)/(23) by the rules (``d alpha(r) = alpha'(r) dr``, a linear
        class-K's slope its gain), its value as :func:`~dtcbf.constraints.blocks.psi_table`
        computes it."""
        for a in alphas:
            if getattr(a, "linear_gain", None) is None and getattr(a, "derivative", None) is None:
                raise NoDerivative(
                    f"the class-K function {getattr(a, 'name', a)!r} is not linear and has no "
                    "derivative"
                )
        cur = seq
        for j, alpha in enumerate(alphas):
            now = cur[:-1]
            a = Dual(alpha(now.v), now.d * np.asarray(alpha.slope(now.v), float)[..., None])
            if gains is not None:
                a = gains[j] * a
            cur = cur[1:] - now + a
        return cur

    def integrator(self, offset: int, n: int, v: Any) -> Dual:
        S: list[Any] = self._flat_aux()[offset : offset + n].tolist()
        path = [S[0]]
        for _ in range(1, n + 1):
            S = [S[q] + S[q + 1] for q in range(n - 1)] + [S[n - 1] + v]
            path.append(S[0])
        return _stack(path, self.z.shape[0])

    def let(self, value: Any) -> Any:
        return value

    def row(self, value: Any) -> None:
        if isinstance(value, Dual) and value.v.ndim == 1:  # a vector's components: a row each
            m = value.v.shape[0]
            self.g[self.r : self.r + m], self.J[self.r : self.r + m] = value.v, value.d
            self.r += m
            return
        if isinstance(value, Dual):
            self.g[self.r], self.J[self.r] = value.v, value.d
        else:
            self.g[self.r], self.J[self.r] = value, 0.0
        self.r += 1


class _Rollout:
    """The rollout at one point and its sensitivities ``S[t] = dx_{k+t}/du`` ``(nx, nu)``;
    ``reads``: the entries of the last state predicted (``None``: all)."""

    __slots__ = ("xs", "S", "k", "nu", "reads")

    def __init__(
        self, xs: np.ndarray, S: list[np.ndarray], k: int, nu: int, reads: Any = None
    ) -> None:
        self.xs, self.S, self.k, self.nu = xs, S, k, nu
        self.reads = None if reads is None else list(reads)


class ExactTangent:
    """The rows and their exact Jacobian at a point (module docstring), for a host evaluator's
    system and blocks; :attr:`reason` is why it does not apply (``None`` while it does)."""

    def __init__(
        self, system: Any, blocks: Sequence[ConstraintBlock], slices: Sequence[slice],
        row_slices: Sequence[slice], nz: int, n_rows: int, horizon: int,
    ) -> None:  # fmt: skip
        self.system, self.blocks = system, list(blocks)
        self.slices, self.row_slices = list(slices), list(row_slices)
        self.nz, self.n_rows, self.horizon = nz, n_rows, horizon
        self.reason: str | None = None
        self.checked = 0  # the points whose derivatives were judged (and passed)
        self.tried = 0  # the points checked (a point with a kink is not judged)
        if system.derivative_horizon < horizon:
            self.reason = (
                f"{system.name} gives no exact derivatives"
                if system.derivative_horizon == 0
                else f"{system.name}'s exact derivatives reach {system.derivative_horizon} "
                f"steps, the rows read {horizon}"
            )
        if self.reason is None and type(system).rollout is not DiscreteSystem.rollout:
            self.reason = f"{system.name} predicts by a rollout of its own"
        for b in self.blocks:
            if self.reason is None and not b.describes_rows:
                self.reason = f"block {b.name!r} computes its own rows"

    def rollout(
        self, ctx: StepContext, z: np.ndarray, affine: Any, last_reads: Any = None
    ) -> _Rollout:
        """The prediction holding ``u = z[:nu]`` and its sensitivities; ``last_reads``: the
        entries of the last state the rows read (the host evaluator's ``last_reads``)."""
        system, nu, H = self.system, self.system.nu, self.horizon
        u = np.ascontiguousarray(z[:nu], dtype=float)
        xs = system.predict(ctx.x, u[None, :], ctx.k, H, affine=affine, last_reads=last_reads)
        xs = xs[:, 0]
        S: list[np.ndarray] = [np.zeros((system.nx, nu))]
        prev: np.ndarray | None = None
        for t in range(H):
            reads = last_reads if t == H - 1 else None
            prev = system.sensitivity(xs[t], u, ctx.k + t, prev, reads)
            S.append(prev)
        return _Rollout(xs, S, ctx.k, nu, last_reads)

    def tangent(
        self, ctx: StepContext, z: np.ndarray, affine: Any = None, last_reads: Any = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(g (n_rows,), J (n_rows, nz))`` at ``z`` (``affine``, ``last_reads``: as the host
        evaluator predicts).

        Raises:
            NoDerivative: a part has no exact derivative (then :attr:`reason` is set).
        """
        tan = self.rollout(ctx, z, affine, last_reads)
        g, J = np.empty(self.n_rows), np.zeros((self.n_rows, self.nz))
        try:
            with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
                for b, sl, rs, a in zip(self.blocks, self.slices, self.row_slices, ctx.aux):
                    em = DualRows(tan, z, sl, a, g, J, rs.start)
                    b.emit_rows(em)
        except NoDerivative as exc:
            self.reason = str(exc)
            raise
        return g, J

    # -- the check of the supplied derivatives -------------------------------------------
    def check(self, ctx: StepContext, z: np.ndarray) -> None:
        """Compare every supplied derivative with central differences at the rollout of ``z``
        (module docstring).

        Raises:
            ValidationError: naming the part (the system's Jacobians, a barrier's gradient),
                the entry, both values and the fix.
        """
        tan = self.rollout(ctx, z, None)
        D = ctx.D[: self.system.nu]
        u = np.ascontiguousarray(z[: self.system.nu], dtype=float)
        judged = self._check_system(tan, u, D)
        seen: set[int] = set()
        for b in self.blocks:
            for barrier in _barriers_of(b):
                if id(barrier) not in seen:
                    seen.add(id(barrier))
                    judged |= self._check_barrier(barrier, tan, D)
        self.tried += 1
        if judged:
            self.checked += 1

    @property
    def checking(self) -> bool:
        """Whether the next point is checked: until two were judged, at most 8 tried."""
        return self.checked < CHECKED_POINTS and self.tried < TRIED_POINTS

    def _check_system(self, tan: _Rollout, u: np.ndarray, D: np.ndarray) -> bool:
        system, nu, judged = self.system, self.system.nu, False
        for t in range(self.horizon):  # the rollout's sensitivities: tan.S[t + 1] of tan.S[t]
            x, S = tan.xs[t], tan.S[t]
            exact = tan.S[t + 1] * D[None, :]

            def moved(
                eps: float, j: int, x: np.ndarray = x, S: np.ndarray = S, kt: int = tan.k + t
            ) -> np.ndarray:
                du = np.zeros(nu)
                du[j] = eps * D[j]
                return system.step(x + eps * D[j] * S[:, j], u + du, kt)

            for j in range(nu):
                verdict = _compare(lambda e, j=j: moved(e, j), exact[:, j])
                if verdict is None:
                    continue
                judged = True
                if verdict >= 0:
                    i = verdict
                    fd = _difference(lambda e, j=j: moved(e, j), _EPS)[i]
                    raise ValidationError(
                        f"{system.name}: the exact derivatives (jacobian) disagree with central "
                        f"differences of step: d x_(k+{t + 1})[{i}] / d u[{j}] = "
                        f"{exact[i, j] / D[j]!r} from the jacobian (A S + B), "
                        f"{fd / D[j]!r} by differences, at x = {x.tolist()}, u = {u.tolist()}, "
                        f"k = {tan.k + t}; fix jacobian(x, u, k) -> (A = df/dx, B = df/du)"
                    )
        return judged

    def _check_barrier(self, barrier: Any, tan: _Rollout, D: np.ndarray) -> bool:
        rng = np.random.default_rng(0)
        judged = False
        for t in range(self.horizon + 1):
            x, k = tan.xs[t], tan.k + t
            grad = barrier.gradient(x, k)
            dirs = [tan.S[t][:, j] * D[j] for j in range(tan.nu) if t > 0]
            dirs.append(
                rng.standard_normal(x.shape[0]) * (np.abs(x) + 1e-3 * np.abs(x).max() + 1e-300)
            )
            for d in dirs:
                if not np.any(d):
                    continue

                def along(
                    eps: float, d: np.ndarray = d, x: np.ndarray = x, k: int = k
                ) -> np.ndarray:
                    return np.array([barrier(x + eps * d, k)])

                verdict = _compare(along, np.array([grad @ d]))
                if verdict is None:
                    continue
                judged = True
                if verdict >= 0:
                    fd = _difference(along, _EPS)[0]
                    what = getattr(barrier, "label", f"barrier {barrier.name!r}")
                    raise ValidationError(
                        f"{what}: its gradient disagrees with central "
                        f"differences of its function: along the direction {d.tolist()} the gradient gives "
                        f"{float(grad @ d)!r}, differences {float(fd)!r}, at x = {x.tolist()} "
                        f"(k = {k}); fix gradient(x) -> dh/dx"
                    )
        return judged


_EPS = 1e-5  # the larger step of the differences, in scaled units along the direction
#: the points at which the supplied derivatives are judged, and the most points tried for them
CHECKED_POINTS, TRIED_POINTS = 2, 8


def _difference(f: Any, eps: float) -> np.ndarray:
    return (np.asarray(f(eps), dtype=float) - np.asarray(f(-eps), dtype=float)) / (2.0 * eps)


def _compare(f: Any, exact: np.ndarray) -> int | None:
    """Judge ``exact`` (a directional derivative, a vector) against central differences of
    ``f(eps)`` at two steps: ``None`` when the differences disagree with each other (a kink,
    noise: not judged), ``-1`` when ``exact`` agrees, else the first entry that does not."""
    f0 = np.asarray(f(0.0), dtype=float)
    wide, narrow = _difference(f, _EPS), _difference(f, _EPS / 8.0)
    if not (np.isfinite(wide).all() and np.isfinite(narrow).all() and np.isfinite(exact).all()):
        return None
    size = max(float(np.max(np.abs(exact), initial=0.0)), float(np.max(np.abs(wide), initial=0.0)))
    # the differences' own accuracy: the rounding of f over the narrow step (their truncation,
    # O(eps^2) of a smooth f, is far below); where the two steps do not agree to it plus 1e-6
    # of the derivative's size, f is not smooth enough here to judge (a kink, noise)
    noise = 64.0 * np.finfo(float).eps * float(np.max(np.abs(f0), initial=0.0)) / (_EPS / 8.0)
    if float(np.max(np.abs(wide - narrow), initial=0.0)) > 1e-6 * size + noise:
        return None
    bad = np.abs(exact - narrow) > 1e-5 * size + 16.0 * noise
    return int(np.flatnonzero(bad)[0]) if bad.any() else -1


def _barriers_of(block: Any) -> list[Any]:
    """The functions of the state a block reads with their gradients: its ``barrier`` (a
    vector's components), a CLF's values."""
    out = [getattr(block, name, None) for name in ("value", "rate_value")]
    b = getattr(block, "barrier", None)
    if b is not None:
        out.extend(getattr(b, "components", (b,)))
    return [f for f in out if f is not None and getattr(f, "has_gradient", False)]
