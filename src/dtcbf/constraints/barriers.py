"""Barrier functions ``h``: the safe set is ``C = {x : h(x) >= 0}`` (paper eq. (5)).

A :class:`Barrier` wraps any function of the state. Helpers build the common affine ones:
half-spaces, upper/lower limits on one coordinate, boxes and joint limits.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..engines.vectorise import Transposition, map_states
from ..errors import (
    ShapeError,
    ValidationError,
    as_flag,
    as_items,
    as_name,
    as_real,
    as_vector,
    call_user,
    is_float_array,
    known_kwargs,
    real_array,
    returned_array,
    short_repr,
)

__all__ = ["Barrier", "half_space", "upper_limit", "lower_limit", "box", "joint_limits"]


def _term_size(X: np.ndarray, h: np.ndarray) -> float:
    """The size of the terms a value of ``h`` may be the small difference of: its largest
    slope between the states ``X`` times their size (``offset - c.x`` with ``|c.x| >> |h|``
    carries the rounding of ``|c| |x|``); 0 when it cannot be told (one state, overflow)."""
    if X.shape[0] < 2:
        return 0.0
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        size = 0.0
        for i in range(1, X.shape[0]):
            step = float(np.max(np.abs(X[i] - X[0])))
            if step > 0:
                slope = abs(float(h[i]) - float(h[0])) / step
                size = max(size, slope * float(np.max(np.abs(X[i])) + np.max(np.abs(X[0]))))
    return size if np.isfinite(size) else 0.0


_NO_TIMES = np.zeros(0, dtype=np.int64)


def _reads(reads: Any, name: str) -> tuple[int, ...] | None:
    """The ``reads`` of a barrier, checked: ``None`` or distinct state indices >= 0."""
    if reads is None:
        return None
    items = as_items(reads)
    if items is None or not all(
        isinstance(i, (int, np.integer)) and not isinstance(i, bool) and i >= 0 for i in items
    ):
        raise ValidationError(
            f"barrier {name!r}: reads = {short_repr(reads)}; give the state indices h depends "
            "on (integers >= 0), or None for all"
        )
    return tuple(sorted({int(i) for i in items}))


def takes_time(fn: Any) -> bool:
    """Whether ``fn`` has two required positional parameters, ``(x, k)``."""
    try:
        sig = inspect.signature(getattr(fn, "py_func", fn))
    except (TypeError, ValueError):  # a builtin without a signature: a function of x
        return False
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    required = [p for p in sig.parameters.values() if p.kind in kinds and p.default is p.empty]
    return len(required) == 2


class Barrier:
    """A scalar barrier function ``h(x)`` or ``h(x, k)``, safe where ``h >= 0``.

    Args:
        fn: ``x (nx,) -> float``, or ``(x (nx,), k) -> float`` for a **time-varying** barrier
            (a moving obstacle, a schedule): a function with two required positional
            parameters is one (or say so with ``time_varying``). The ψ chain (16) then
            evaluates ``h(x_{k+i}, k + i)`` along the prediction, never a frozen ``k``.
        name: label used in results and messages (e.g. ``"h1"``).
        fn_batch: optional vectorised form ``X (B, nx) -> (B,)``; it must compute the same
            function as ``fn`` (row ``b`` equal to ``fn(X[b])``). The first :meth:`batch` call
            that uses it compares it with ``fn`` on up to 3 of the rows.
        time_varying: whether ``fn`` takes the time step ``k`` (default: read from its
            signature). ``fn_batch`` of a time-varying barrier takes ``(X (B, nx), K (B,))``.
        affine: a claim that ``h`` is affine in ``x``. It is checked, not trusted: the first
            :meth:`batch` evaluation with at least 2 distinct states verifies the midpoint
            identity ``h((xa + xb) / 2) == (h(xa) + h(xb)) / 2`` to rounding level on one or two
            pairs of its states. (A passing check does not prove affinity; the filter still
            verifies every constraint at the returned input.)
        gradient: optional ``x (nx,) -> dh/dx (nx,)`` (``(x, k)`` for a time-varying barrier):
            the exact gradient. With the step's Jacobians (``DiscreteSystem(jacobian=...)``)
            the host engine builds the rows' tangents from it instead of finite-difference
            stencils (:mod:`dtcbf.engines.derivatives`); it is checked against central
            differences of ``fn`` when the filter is prepared, and a mismatch is an error.
        reads: optional state indices ``h`` depends on (``None``: all). Where every row reads
            only such entries of the last predicted state, a system that can (a manipulator:
            positions need no dynamics) computes only those at the rollout's last step. The
            claim is checked once per filter (the rows of a batch against the plant's
            ``step``): a wrong one is an error.

    Raises:
        ValidationError: from :meth:`batch`, if ``fn_batch`` disagrees with ``fn`` or a barrier
            declared ``affine=True`` fails the midpoint identity; from :meth:`__call__` and
            :meth:`batch`, if ``fn`` (or ``fn_batch``) fails on the state or returns anything
            but real numbers (a string, complex values, ...).
    """

    @known_kwargs
    def __init__(
        self,
        fn: Callable[..., Any],
        *,
        name: str = "h",
        fn_batch: Callable[..., Any] | None = None,
        affine: bool = False,
        time_varying: bool | None = None,
        gradient: Callable[..., Any] | None = None,
        reads: Sequence[int] | None = None,
    ) -> None:
        name = as_name(name)
        if not callable(fn):
            raise ValidationError(f"barrier {name!r}: fn must be callable x -> h(x), got {fn!r}")
        if fn_batch is not None and not callable(fn_batch):
            raise ValidationError(f"barrier {name!r}: fn_batch must be callable or None")
        if gradient is not None and not callable(gradient):
            raise ValidationError(
                f"barrier {name!r}: gradient = {short_repr(gradient)} must be callable "
                "x -> dh/dx of shape (nx,), or None"
            )
        self.fn = fn
        self.fn_batch = fn_batch
        self.gradient_fn = gradient
        self.reads = _reads(reads, name)
        self.name = name
        self.affine = as_flag(affine, "affine")
        self.time_varying = (
            takes_time(fn) if time_varying is None else as_flag(time_varying, "time_varying")
        )
        # one-time checks of fn_batch against fn and of the affine claim (see batch)
        self._batch_checked = fn_batch is None
        # whether fn runs on transposed batches (without fn_batch; dtcbf.engines.vectorise)
        self.transposition = Transposition()
        self._affine_checked = not self.affine
        # the state size the barrier reads, when known (set by the helpers): at least
        # _needs_nx entries (x[_needs_nx - 1] is read), or exactly _exact_nx entries
        self._needs_nx: int | None = None
        self._exact_nx: int | None = None
        # (name of a function of dtcbf.engines.compiled.kernels, its data) for the compiled engine (helpers)
        self._kernel: tuple[str, np.ndarray] | None = None

    @property
    def kernel(self) -> tuple[str, np.ndarray] | None:
        """How the compiled engine evaluates a helper's barrier: the name of a function of
        :mod:`dtcbf.engines.compiled.kernels` and its data; ``None`` for a barrier of a plain
        function (that function is compiled)."""
        return self._kernel

    def check_state_size(self, nx: int, where: str = "") -> None:
        """Raise :class:`ValidationError` unless the barrier can read a state of ``nx`` entries.

        Only the helpers (:func:`half_space`, :func:`upper_limit`, :func:`lower_limit`,
        :func:`box`, :func:`joint_limits`) know the size they read; a barrier built from a
        plain function passes. ``where`` says what is being checked, for the message.
        """
        ctx = f" ({where})" if where else ""
        s = "" if nx == 1 else "s"
        if self._exact_nx is not None and self._exact_nx != nx:
            raise ValidationError(
                f"barrier {self.name!r} is a half-space with a normal of length {self._exact_nx}, "
                f"but the system has nx = {nx} state{s}{ctx}; give half_space a normal with one "
                f"entry per state ({nx})"
            )
        if self._needs_nx is not None and self._needs_nx > nx:
            raise ValidationError(
                f"barrier {self.name!r} reads x[{self._needs_nx - 1}] but the system has "
                f"nx = {nx} state{s}{ctx}; build it on "
                + ("the state index 0" if nx == 1 else f"a state index from 0 to {nx - 1}")
            )

    def _failed(self, exc: Exception, x: Any, what: str) -> ValidationError:
        shape = np.shape(x)
        hint = ""
        if isinstance(exc, IndexError) and self._needs_nx is not None:
            hint = f" (it reads x[{self._needs_nx - 1}])"
        takes = " and the time step k" if self.time_varying else ""
        return ValidationError(
            f"barrier {self.name!r} failed at {what} of shape {shape}{hint}: "
            f"{type(exc).__name__}: {exc}; h must accept a state vector with the system's nx "
            f"entries{takes} and return one real number"
        )

    def __call__(self, x: np.ndarray, k: int = 0) -> float:
        """``h(x)``, or ``h(x, k)`` for a time-varying barrier (``k`` is ignored otherwise)."""
        args = (x, int(k)) if self.time_varying else (x,)
        raw = call_user(self.fn, args, self._failed, x, "a state")
        if isinstance(raw, float):  # the common case (np.float64 is a float): nothing to check
            return float(raw)
        value = returned_array(raw, f"barrier {self.name!r}", "one real number h(x)")
        if value.size != 1:
            raise ShapeError(
                f"barrier {self.name!r} returned shape {value.shape}; a barrier must return one "
                "number h(x) per state (use one Barrier per constraint)"
            )
        return float(value.reshape(()))

    @property
    def has_gradient(self) -> bool:
        """Whether the barrier gives its exact gradient (:meth:`gradient`)."""
        return self.gradient_fn is not None

    def gradient(self, x: np.ndarray, k: int = 0) -> np.ndarray:
        """``dh/dx`` at ``x`` (``(nx,)``, float) from the ``gradient`` function given.

        Raises:
            ValidationError: if the barrier has no gradient, or it fails or returns anything
                but ``nx`` real numbers.
        """
        if self.gradient_fn is None:
            raise ValidationError(
                f"barrier {self.name!r} has no gradient; build it with gradient=x -> dh/dx"
            )
        args = (x, int(k)) if self.time_varying else (x,)
        raw = call_user(self.gradient_fn, args, self._failed, x, "a state (gradient)")
        nx = np.shape(x)[-1]
        out = (
            raw
            if is_float_array(raw)
            else returned_array(
                raw, f"barrier {self.name!r} (gradient)", f"dh/dx: nx = {nx} real numbers"
            )
        )
        if out.shape != (nx,):
            raise ShapeError(
                f"barrier {self.name!r}: gradient returned shape {out.shape}, expected ({nx},): "
                "dh/dx, one entry per state"
            )
        return out

    def batch(self, X: np.ndarray, k: Any = 0) -> np.ndarray:
        """Evaluate on the rows of ``X`` (any leading shape, last axis ``nx``); ``k``: the time
        step of every row, or an integer array broadcast to ``X.shape[:-1]`` (read by a
        time-varying barrier only)."""
        if type(X) is not np.ndarray or X.dtype != np.float64:
            X = real_array(X, "X", what="an array of states")
        if X.ndim < 1:
            raise ShapeError(
                f"X has shape {X.shape}; batch evaluates the rows of an array of states, "
                "shape (..., nx)"
            )
        lead = X.shape[:-1]
        flat = X.reshape(-1, X.shape[-1])
        checked = self._batch_checked and self._affine_checked
        if self.time_varying or not checked:
            K = np.broadcast_to(np.asarray(k, dtype=np.int64), lead).reshape(-1)
        else:  # read by nothing: a barrier of x alone, its checks done
            K = _NO_TIMES
        if self.fn_batch is not None:
            args = (flat, K) if self.time_varying else (flat,)
            raw = call_user(
                self.fn_batch, args, self._failed, flat, "the batch (fn_batch) of states"
            )
            out = (
                raw
                if is_float_array(raw)
                else returned_array(
                    raw,
                    f"barrier {self.name!r} (fn_batch)",
                    f"one real number per state, shape ({flat.shape[0]},)",
                )
            )
        else:
            out = self._unbatched(flat, K)
        if out.shape != (flat.shape[0],):
            raise ShapeError(
                f"barrier {self.name!r} returned shape {out.shape} for {flat.shape[0]} states; "
                "a barrier must return one number per state"
            )
        if not checked:
            if not self._batch_checked and flat.shape[0] > 0:
                self._check_batch(flat, out, K)
                self._batch_checked = True
            if not self._affine_checked:
                self._affine_checked = self._check_affine(flat, out, K)
        return out.reshape(lead)

    def _unbatched(self, flat: np.ndarray, K: np.ndarray) -> np.ndarray:
        """``fn`` without ``fn_batch`` on the rows of ``flat (N, nx)`` at the times ``K (N,)``:
        one call on the states transposed ``(nx, N)`` (per time step, for a time-varying
        barrier) where :mod:`dtcbf.engines.vectorise` accepted it, else one call per state."""
        times = K if self.time_varying else None
        return map_states(self.transposition, self.fn, flat, times, self._one)

    def _one(self, x: np.ndarray, k: int | None) -> float:
        return self(x) if k is None else self(x, k)

    def _check_batch(self, flat: np.ndarray, out: np.ndarray, K: np.ndarray) -> None:
        """Compare ``fn_batch``'s values ``out`` with ``fn`` on (up to) 3 rows of ``flat``."""
        n = flat.shape[0]
        rows = sorted({0, n // 2, n - 1})
        ref = np.array([self(flat[b], int(K[b])) for b in rows])
        got = out[rows]
        finite = np.isfinite(ref) & np.isfinite(got)
        scale = max(np.abs(ref[finite]).max(initial=0.0), np.abs(got[finite]).max(initial=0.0))
        eps = np.finfo(float).eps
        size = _term_size(flat[rows][finite], ref[finite])
        for j, b in enumerate(rows):
            r, g = ref[j], got[j]
            if finite[j]:
                ok = abs(g - r) <= 1e-9 * scale + 1e3 * eps * max(abs(r), abs(g)) + 16 * eps * size
            else:  # both nan, or the same infinity
                ok = bool((np.isnan(r) and np.isnan(g)) or r == g)
            if not ok:
                raise ValidationError(
                    f"barrier {self.name!r}: fn_batch disagrees with fn at the state "
                    f"x = {flat[b]}: fn_batch gives {g!r}, fn gives {r!r}; fn_batch must compute "
                    "the same function as fn (row b of fn_batch(X) equal to fn(X[b]))"
                )

    def _check_affine(self, flat: np.ndarray, out: np.ndarray, K: np.ndarray) -> bool:
        """Midpoint test of the ``affine=True`` claim on one or two pairs of rows of ``flat``.

        Returns ``False`` (check again later) when the batch has fewer than 2 distinct states
        with finite values. The tolerance is scale-free: rounding of the three values and of
        terms of the size ``slope * |x|`` (a value small by cancellation), plus ``1e-9`` of
        the difference between the pair's values.
        """
        keep = np.isfinite(out) & np.isfinite(flat).all(axis=1)
        if self.time_varying and K.size:  # affine in x at one time: the first time's rows
            keep &= K == K[0]
        idx = np.flatnonzero(keep)
        if idx.size < 2:
            return False
        t = int(K[idx[0]])
        vals = out[idx]
        lo, hi = int(idx[np.argmin(vals)]), int(idx[np.argmax(vals)])
        if out[lo] == out[hi]:  # h constant over the batch: any two distinct states
            other = idx[np.any(flat[idx] != flat[idx[0]], axis=1)]
            if other.size == 0:
                return False
            pairs = [(int(idx[0]), int(other[0]))]
        else:
            pairs = [(lo, hi)]
            # a second segment: the row whose value is nearest the middle, paired with the
            # farther end, so the pair's values still differ by at least half the range
            mid_val = 0.5 * (out[lo] + out[hi])
            k = int(idx[np.argmin(np.abs(vals - mid_val))])
            end = lo if abs(out[k] - out[lo]) >= abs(out[k] - out[hi]) else hi
            if k not in (lo, hi) and np.any(flat[k] != flat[end]):
                pairs.append((end, k))
        eps = np.finfo(float).eps
        for a, b in pairs:
            xa, xb = flat[a], flat[b]
            xm = 0.5 * (xa + xb)
            ha, hb, hm = self(xa, t), self(xb, t), self(xm, t)
            # rounding of h's terms too, at 16 eps: a value small by cancellation (offset - c.x
            # with |c.x| >> |h|) carries the error of terms of about |slope| |x|; a curve small
            # by cancellation (x^2 - 1e12 at x = 1e6) bends by more and is still refused
            size = _term_size(np.array([xa, xb]), np.array([ha, hb]))
            tol = 1e3 * eps * (abs(ha) + abs(hb) + abs(hm)) + 16 * eps * size + 1e-9 * abs(ha - hb)
            err = hm - 0.5 * (ha + hb)
            if not abs(err) <= tol:  # also catches a non-finite h at the midpoint
                raise ValidationError(
                    f"barrier {self.name!r} was declared affine=True but h is not affine: "
                    f"h(xa) = {ha!r} at xa = {xa}, h(xb) = {hb!r} at xb = {xb}, but at the "
                    f"midpoint h((xa + xb) / 2) = {hm!r}, not (h(xa) + h(xb)) / 2 = "
                    f"{0.5 * (ha + hb)!r}. Build the Barrier without affine=True, or fix h"
                )
        return True

    def __repr__(self) -> str:
        return f"Barrier({self.name!r})"


class _HalfSpace:
    """``x -> offset - normal . x`` (a module-level callable: picklable, unlike a lambda)."""

    def __init__(self, normal: np.ndarray, offset: float) -> None:
        self.normal, self.offset = normal, offset

    def __call__(self, x: np.ndarray) -> Any:
        return self.offset - self.normal @ x

    def batch(self, X: np.ndarray) -> np.ndarray:
        return self.offset - X @ self.normal

    def gradient(self, x: np.ndarray) -> np.ndarray:
        return -self.normal


class _Limit:
    """``x -> sign (x[index] - value)``: ``sign = 1`` a lower limit, ``-1`` an upper one."""

    def __init__(self, index: int, value: float, sign: float) -> None:
        self.index, self.value, self.sign = index, value, sign

    def __call__(self, x: np.ndarray) -> Any:
        if self.sign > 0:
            return x[self.index] - self.value
        return self.value - x[self.index]

    def batch(self, X: np.ndarray) -> np.ndarray:
        if self.sign > 0:
            return X[:, self.index] - self.value
        return self.value - X[:, self.index]

    def gradient(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros(np.shape(x)[-1])
        out[self.index] = self.sign
        return out


class HelperBarrier(Barrier):
    """A barrier made by one of the library's helpers (:func:`half_space`, :func:`upper_limit`,
    :func:`lower_limit`): evaluated as any :class:`Barrier`, with the compiled engine's kernel
    ``(name in kernels, runtime data)`` and the states it reads declared (``needs_nx``: it
    reads ``x[needs_nx - 1]``; ``exact_nx``: it needs exactly that many states)."""

    def __init__(
        self, fn: Any, *, name: str, fn_batch: Any, kernel: tuple[str, np.ndarray],
        needs_nx: int | None = None, exact_nx: int | None = None, reads: Any = None,
    ) -> None:  # fmt: skip
        super().__init__(
            fn, name=name, fn_batch=fn_batch, affine=True, gradient=fn.gradient, reads=reads
        )
        self._kernel = kernel
        self._needs_nx = needs_nx
        self._exact_nx = exact_nx

    @property
    def coordinate(self) -> tuple[int, float, float] | None:
        """``(index, sign, value)`` of a limit on one coordinate (``sign`` 1: ``x[index] -
        value``, -1: ``value - x[index]``), else ``None``."""
        fn = self.fn
        if isinstance(fn, _Limit):
            return fn.index, fn.sign, fn.value
        return None


def half_space(normal: Any, offset: float, *, name: str = "h") -> Barrier:
    """``h(x) = offset - normal . x`` (safe where ``normal . x <= offset``)."""
    a = as_vector(normal, "normal")
    if a.shape[0] == 0:
        raise ShapeError("normal is empty; give one entry per state (normal . x <= offset)")
    b = as_real(offset, "offset")
    if not np.isfinite(b):
        raise ValidationError(f"offset is {offset!r}; it must be finite")
    name = as_name(name)
    fn = _HalfSpace(a, b)
    kernel = ("half_space", np.concatenate([[b], a]))
    return HelperBarrier(
        fn, name=name, fn_batch=fn.batch, kernel=kernel, exact_nx=a.shape[0],
        reads=np.flatnonzero(a).tolist(),
    )  # fmt: skip


def _index(index: int, name: str) -> int:
    if not isinstance(index, (int, np.integer)) or isinstance(index, bool) or index < 0:
        raise ValidationError(f"{name} must be a non-negative integer state index, got {index!r}")
    return int(index)


def _limit(value: Any, kind: str) -> float:
    try:
        v = as_real(value, "value")
    except ValidationError as exc:
        raise ValidationError(
            f"value is {short_repr(value)}; {kind} must be a finite number"
        ) from exc
    if not np.isfinite(v):
        raise ValidationError(f"value is {value!r}; {kind} must be finite")
    return v


def upper_limit(index: int, value: float, *, name: str | None = None) -> Barrier:
    """``h(x) = value - x[index]`` (safe where ``x[index] <= value``)."""
    i = _index(index, "index")
    v = _limit(value, "an upper limit")
    name = as_name(name, default=f"x{i}_max")
    fn = _Limit(i, v, -1.0)
    kernel = ("upper_limit", np.array([i, v], dtype=float))
    return HelperBarrier(fn, name=name, fn_batch=fn.batch, kernel=kernel, needs_nx=i + 1, reads=[i])


def lower_limit(index: int, value: float, *, name: str | None = None) -> Barrier:
    """``h(x) = x[index] - value`` (safe where ``x[index] >= value``)."""
    i = _index(index, "index")
    v = _limit(value, "a lower limit")
    name = as_name(name, default=f"x{i}_min")
    fn = _Limit(i, v, 1.0)
    kernel = ("lower_limit", np.array([i, v], dtype=float))
    return HelperBarrier(fn, name=name, fn_batch=fn.batch, kernel=kernel, needs_nx=i + 1, reads=[i])


def box(
    lower: Any,
    upper: Any,
    *,
    indices: Sequence[int] | None = None,
    names: tuple[str, str] = ("x{i}_min", "x{i}_max"),
) -> list[Barrier]:
    """Barriers for ``lower <= x[indices] <= upper``; infinite entries give no barrier.

    Args:
        lower, upper: limits, one per index (``-inf`` / ``inf`` for none).
        indices: state indices the limits apply to (default ``0 .. len(lower) - 1``).
        names: format strings for the lower and upper barrier names; ``{i}`` is the position
            in ``indices`` counted from 1.
    """
    lo = as_vector(lower, "lower", allow_inf=True)
    hi = as_vector(upper, "upper", lo.shape[0], allow_inf=True)
    if indices is None:
        idx = list(range(lo.shape[0]))
    else:
        items = as_items(indices)
        if items is None:
            raise ValidationError(
                f"indices = {short_repr(indices)}; give a sequence of state indices, one per limit"
            )
        idx = [_index(i, f"indices[{j}]") for j, i in enumerate(items)]
    check_name_pair(names, "('x{i}_min', 'x{i}_max')")
    if len(idx) != lo.shape[0]:
        raise ShapeError(f"indices has {len(idx)} entries, expected {lo.shape[0]} (one per limit)")
    bad = lo > hi
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise ValidationError(
            f"lower[{j}] = {lo[j]} exceeds upper[{j}] = {hi[j]}; each lower limit must be <= its upper limit"
        )
    out: list[Barrier] = []
    for j, i in enumerate(idx):
        try:
            lo_name, hi_name = (n.format(i=j + 1) for n in names)
        except (LookupError, ValueError) as exc:
            raise ValidationError(
                f"names = {names!r}: {exc}; the only field a name may use is {{i}} (the "
                "position counted from 1), e.g. ('x{i}_min', 'x{i}_max')"
            ) from exc
        if np.isfinite(lo[j]):
            out.append(lower_limit(i, lo[j], name=lo_name))
        if np.isfinite(hi[j]):
            out.append(upper_limit(i, hi[j], name=hi_name))
    return out


def check_name_pair(names: Any, example: str) -> None:
    """``names`` of a box's faces: two format strings (lower, upper); else a ValidationError
    with ``example``."""
    if (
        not isinstance(names, (tuple, list))
        or len(names) != 2
        or not all(isinstance(n, str) for n in names)
    ):
        raise ValidationError(
            f"names = {short_repr(names)}; give two format strings (lower, upper), e.g. {example}"
        )


def joint_limits(q_min: Any, q_max: Any, *, indices: Sequence[int] | None = None) -> list[Barrier]:
    """Joint-limit barriers ``b_i = q_i - q_i,min`` and ``h_i = q_i,max - q_i`` (paper eq. (29)).

    Named ``b1, h1, b2, h2, ...`` as in the paper; ``indices`` defaults to the first
    ``len(q_min)`` state entries (the joint angles of a ``(q, qd)`` state).
    """
    return box(q_min, q_max, indices=indices, names=("b{i}", "h{i}"))
