"""Adaptive discrete-time CBFs (paper Section IV, eq. (22)-(25), Definition 8, problem (31)).

For a barrier ``h`` of relative degree ``m`` the class-K terms carry time-varying gains:

    psi_0 = h,   psi_j(x_k, Gamma_k) = Delta psi_{j-1} + gamma_j(k) * alpha_j(psi_{j-1}),

Gains ``gamma_1 .. gamma_{m-1}`` are outputs of auxiliary chains (22)

    gamma_{i,1}(k+1) = gamma_{i,1}(k) + gamma_{i,2}(k), ..., gamma_{i,m-i}(k+1) = gamma_{i,m-i}(k) + v_i(k)

so ``gamma_i = gamma_{i,1}`` has relative degree ``m - i`` in the virtual input ``v_i``;
``gamma_m`` is a decision variable in ``(0, 1)``. Inside ``psi_m(x_k, Gamma_k)`` the gain
``gamma_j`` is read at ``k + i`` (``i = 0..m-j``) along the auxiliary rollout, where ``v_j``
appears exactly once (at ``i = m - j``); for linear ``alpha_j`` the row is therefore affine in
``(u, v, gamma_m)``.

The per-step decision variables added by one :class:`AdaptiveCBF` are, in order,
``v_1 .. v_{m-1}``, ``gamma_m`` and (with a gain CLF) one slack ``delta_i`` per CLF. Its rows:

* (25)/(31b): ``psi_m(x_k, Gamma_k) >= 0``;
* (31c): for each ``i < m`` the high-order DT-CBFs ``H_lo = gamma_i - gamma_min`` and
  ``H_hi = gamma_max - gamma_i`` of relative degree ``m - i`` on the auxiliary chain, with
  linear gains ``beta_lo`` and ``beta_hi``;
* (31d): optionally ``V_i(gamma_i(k+1)) - V_i(gamma_i(k)) + c3 rho <= delta_i`` with
  ``V_i = (gamma_i - gamma_i*)^2`` and ``rho = gamma_i(k)^2`` (the paper's literal
  ``c3 ||gamma_1k||^2``, ``rate="literal"``) or ``rho = V_i`` (``rate="value"``).

Cost (31a): ``P2 sum v_i^2 + P3 sum delta_i^2 + P4 (gamma_m - gamma_m*)^2`` (``P1`` is the
filter's ``input_weight``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import (
    ClassKError,
    NotReal,
    ShapeError,
    ValidationError,
    as_items,
    as_name,
    as_priority,
    as_real,
    float_array,
    known_kwargs,
    real_array,
    short_repr,
)
from .barriers import Barrier
from .blocks import ConstraintBlock, RowEmitter
from .cbf import require_relative_degree
from .classk import Linear, as_class_k

__all__ = ["AdaptiveCBF", "GainCLF"]


def _in_unit(value: Any, name: str, *, closed: bool = False) -> float:
    v = as_real(value, name)
    ok = (0.0 <= v <= 1.0) if closed else (0.0 < v < 1.0)
    if not np.isfinite(v) or not ok:
        raise ValidationError(
            f"{name} = {value!r}; it must lie in {'[0, 1]' if closed else '(0, 1)'}"
        )
    return v


def _nonneg(value: Any, name: str, *, positive: bool = False) -> float:
    v = as_real(value, name)
    if not np.isfinite(v) or v < 0 or (positive and v == 0):
        raise ValidationError(
            f"{name} = {value!r}; it must be a finite number {'> 0' if positive else '>= 0'}"
        )
    return v


def _pair(value: Any, name: str, example: str) -> tuple[Any, Any]:
    """The two entries of a ``(low, high)``-like argument ``name``."""
    items: list[Any] | None = None
    if not isinstance(value, (str, bytes)):
        try:
            items = list(value)
        except TypeError:
            items = None
    if items is None or len(items) != 2:
        got = (
            "not a sequence"
            if items is None
            else f"{len(items)} entr{'y' if len(items) == 1 else 'ies'}"
        )
        raise ValidationError(
            f"{name} = {short_repr(value)} ({got}); give a pair of two numbers, e.g. {name}={example}"
        )
    return items[0], items[1]


def _per_gain(value: Any, n: int, name: str) -> np.ndarray:
    """One finite number per gain ``gamma_1 .. gamma_n`` (a number applies to all)."""
    arr = real_array(value, name, what=f"a number or one per gain, m - 1 = {n} numbers")
    try:
        out = np.broadcast_to(arr, (n,)).copy()
    except ValueError as exc:
        raise ValidationError(
            f"{name} = {value!r}; give a number or one per gain, m - 1 = {n} numbers"
        ) from exc
    if not np.isfinite(out).all():
        i = int(np.flatnonzero(~np.isfinite(out))[0])
        raise ValidationError(f"{name}[{i}] is {out[i]}; {name} must be finite")
    return out


@dataclass(frozen=True)
class GainCLF:
    """DT-CLF on the adaptive gains, eq. (31d): ``V_i = (gamma_i - target_i)^2``.

    Args:
        targets: ``gamma_i*`` for ``i = 1..m-1`` (a number applies to all).
        c3: decrease rate.
        weight: ``P3`` on each slack ``delta_i``.
        rate: ``"value"`` (``c3 V_i``, the default) or ``"literal"`` (``c3 gamma_i(k)^2``, the
            paper's text read literally; it makes ``gamma_i = 0`` a fixed point of the CLF).

    The defaults are neutral; the paper's values (``targets=0.8``, ``rate="literal"``) are set by
    the ``adaptive`` experiment's configuration.
    """

    targets: Any = 0.5
    c3: float = 1.0
    weight: float = 1.0
    rate: str = "value"

    def __post_init__(self) -> None:
        if not isinstance(self.rate, str) or self.rate not in ("literal", "value"):
            raise ValidationError(
                f"rate = {self.rate!r}; use 'literal' (c3 gamma^2) or 'value' (c3 V)"
            )
        c3 = _nonneg(self.c3, "GainCLF c3", positive=True)
        weight = _nonneg(self.weight, "GainCLF weight", positive=True)
        targets = real_array(self.targets, "GainCLF targets", what="a number or one per gain")
        if targets.ndim > 1 or not np.isfinite(targets).all():
            raise ValidationError(
                f"GainCLF targets = {short_repr(self.targets)}; give a finite number or one per gain "
                "gamma_1 .. gamma_(m-1)"
            )
        targets = np.array(targets, dtype=float)  # a copy the caller cannot change
        targets.setflags(write=False)
        # store the converted values: a GainCLF(c3="1.0") holds the float 1.0
        object.__setattr__(self, "c3", c3)
        object.__setattr__(self, "weight", weight)
        object.__setattr__(self, "targets", targets)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GainCLF):
            return NotImplemented
        return (
            (self.c3, self.weight, self.rate) == (other.c3, other.weight, other.rate)
            and self.targets.shape == other.targets.shape
            and bool(np.array_equal(self.targets, other.targets))
        )

    def __hash__(self) -> int:
        t = np.asarray(self.targets)
        return hash((t.shape, tuple(t.ravel().tolist()), self.c3, self.weight, self.rate))


GainCLF.__init__ = known_kwargs(GainCLF.__init__)  # type: ignore[method-assign]


class AdaptiveCBF(ConstraintBlock):
    """An adaptive DT-CBF of relative degree ``m`` (Definition 8); see the module docstring.

    Args:
        barrier: the barrier ``h``.
        relative_degree: ``m >= 1``.
        gamma0: initial gains ``gamma_1(0) .. gamma_{m-1}(0)`` (a number applies to all).
        gamma_m_target: ``gamma_m*`` in the cost term ``P4 (gamma_m - gamma_m*)^2``.
        gamma_min, gamma_max: the gains are kept in ``[gamma_min, gamma_max]`` (inside (0, 1)).
        gamma_m_bounds: bounds of the decision variable ``gamma_m`` (strict (0, 1) read as
            ``[1e-6, 1 - 1e-6]`` by default).
        betas: ``(beta_lo, beta_hi)`` of the DT-CBFs (31c) on the auxiliary chains.
        alphas: base class-K functions ``alpha_1..alpha_m`` multiplied by the gains (default
            the identity, i.e. linear class-K with gain ``gamma_j``), one per order: each a
            :class:`ClassK`, a callable checked for ``alpha(r) < r``, or a number (a linear
            gain in ``(0, 1]``), as for :class:`~dtcbf.constraints.cbf.HighOrderCBF`.
        clf: optional :class:`GainCLF` (31d).
        v_weight: ``P2``.
        gamma_m_weight: ``P4``.
        priority: an integer (default 0): when hard rows conflict, the least-violation policy
            lets lower priorities give way first (as for :class:`~dtcbf.constraints.cbf.HighOrderCBF`);
            the gain limits stay hard.
        name: label.

    The defaults are neutral (mid-range gains); the paper's values (``gamma0=0.8``,
    ``gamma_m_target=0.05``, ``betas=(0.2, 0.5)``) are set by the ``adaptive`` experiment.
    """

    @known_kwargs
    def __init__(
        self,
        barrier: Barrier,
        relative_degree: int,
        *,
        gamma0: Any = 0.5,
        gamma_m_target: float = 0.5,
        gamma_min: float = 1e-3,
        gamma_max: float = 1.0 - 1e-3,
        gamma_m_bounds: tuple[float, float] = (1e-6, 1.0 - 1e-6),
        betas: tuple[float, float] = (0.5, 0.5),
        alphas: Sequence[Any] | None = None,
        clf: GainCLF | None = None,
        v_weight: float = 1.0,
        gamma_m_weight: float = 1.0,
        priority: int = 0,
        name: str | None = None,
    ) -> None:
        if not isinstance(barrier, Barrier):
            raise ValidationError(f"barrier must be a Barrier, got {barrier!r}")
        self.priority = as_priority(priority)
        m = relative_degree
        if not isinstance(m, (int, np.integer)) or isinstance(m, bool) or m < 1:
            raise ValidationError(f"relative_degree = {m!r}; it must be an integer >= 1")
        self.barrier = barrier
        self.name = as_name(name, default=barrier.name)
        self.m = int(m)
        self.gamma_min = _in_unit(gamma_min, "gamma_min")
        self.gamma_max = _in_unit(gamma_max, "gamma_max")
        if self.gamma_min >= self.gamma_max:
            raise ValidationError(f"gamma_min = {gamma_min} must be below gamma_max = {gamma_max}")
        g0 = _per_gain(gamma0, self.m - 1, "gamma0")
        for i, g in enumerate(g0):
            if not self.gamma_min <= g <= self.gamma_max:
                raise ValidationError(
                    f"gamma0[{i}] = {g} is outside [gamma_min, gamma_max] = "
                    f"[{self.gamma_min}, {self.gamma_max}]"
                )
        self.gamma0 = g0
        lo_, hi_ = _pair(gamma_m_bounds, "gamma_m_bounds", "(1e-6, 0.999999) for (low, high)")
        lo, hi = as_real(lo_, "gamma_m_bounds[0]"), as_real(hi_, "gamma_m_bounds[1]")
        if not (0.0 < lo < hi < 1.0):
            raise ValidationError(
                f"gamma_m_bounds = {gamma_m_bounds}; need 0 < low < high < 1 (gamma_m in (0, 1))"
            )
        self.gamma_m_bounds = (lo, hi)
        self.gamma_m_target = _in_unit(gamma_m_target, "gamma_m_target")
        b_lo, b_hi = _pair(betas, "betas", "(0.5, 0.5) for (beta_lo, beta_hi)")
        self.betas = (
            _in_unit(b_lo, "betas[0]", closed=True),
            _in_unit(b_hi, "betas[1]", closed=True),
        )
        if min(self.betas) <= 0:
            raise ClassKError(f"betas = {betas}; each beta must lie in (0, 1]")
        # the linear class-K functions of the gain limits (31c), made once
        self.beta_alphas = tuple(Linear(b, name="beta") for b in self.betas)
        if alphas is None:
            self.alphas = tuple(Linear(1.0, name="identity") for _ in range(self.m))
        else:
            example = ", ".join(["0.5"] * self.m) + ("," if self.m == 1 else "")
            items = as_items(alphas)
            if items is None:
                raise ValidationError(
                    f"alphas = {short_repr(alphas)}; give one class-K function per order, "
                    f"m = {self.m} of them, e.g. alphas=({example})"
                )
            if len(items) != self.m:
                raise ValidationError(f"alphas has {len(items)} entries, expected m = {self.m}")
            # the same conversion (and checks and messages) as HighOrderCBF(alphas=...)
            self.alphas = tuple(
                as_class_k(a, f"alpha_{i + 1} of {self.name}") for i, a in enumerate(items)
            )
        if clf is not None and not isinstance(clf, GainCLF):
            raise ValidationError(
                f"clf = {short_repr(clf)}; give a dtcbf.GainCLF (the DT-CLF on the adaptive gains, "
                "e.g. clf=GainCLF(targets=0.8)) or None"
            )
        self.clf = clf
        if clf is not None:
            self.clf_targets = _per_gain(clf.targets, self.m - 1, "GainCLF targets")
        self.v_weight = _nonneg(v_weight, "v_weight", positive=True)
        self.gamma_m_weight = _nonneg(gamma_m_weight, "gamma_m_weight", positive=True)

    # -- layout -----------------------------------------------------------------------------
    @property
    def relative_degree(self) -> int:
        return self.m

    @property
    def horizon(self) -> int:
        return self.m

    @property
    def horizon_reads(self) -> tuple[int, ...] | None:
        """The barrier's ``reads``: the rows read ``x_{k+m}`` only through ``h``."""
        return self.barrier.reads

    @property
    def _n_clf(self) -> int:
        return (self.m - 1) if self.clf is not None else 0

    @property
    def n_extra(self) -> int:
        return (self.m - 1) + 1 + self._n_clf

    @property
    def extra_names(self) -> list[str]:
        n = self.name
        out = [f"v{i + 1}[{n}]" for i in range(self.m - 1)] + [f"gamma{self.m}[{n}]"]
        return out + [f"delta{i + 1}[{n}]" for i in range(self._n_clf)]

    def extra_spec(self) -> dict[str, np.ndarray]:
        m1, nc = self.m - 1, self._n_clf
        lo, hi = self.gamma_m_bounds
        inf = np.inf
        w_delta = self.clf.weight if self.clf is not None else 1.0
        return {
            "lower": np.concatenate([np.full(m1, -inf), [lo], np.full(nc, -inf)]),
            "upper": np.concatenate([np.full(m1, inf), [hi], np.full(nc, inf)]),
            "weight": np.concatenate(
                [np.full(m1, self.v_weight), [self.gamma_m_weight], np.full(nc, w_delta)]
            ),
            "target": np.concatenate([np.zeros(m1), [self.gamma_m_target], np.zeros(nc)]),
            "scale": np.concatenate([np.full(m1, 0.1), [1.0], np.ones(nc)]),
        }

    @property
    def row_names(self) -> list[str]:
        n, m = self.name, self.m
        out = [f"psi{m}[{n}]"]
        for i in range(1, m):
            out += [f"gamma{i}_min[{n}]", f"gamma{i}_max[{n}]"]
        out += [f"clf_gamma{i + 1}[{n}]" for i in range(self._n_clf)]
        return out

    @property
    def soft_rows(self) -> list[bool]:
        """Only the psi_m row may be violated: v_i keeps the gains in range and the slacks
        satisfy the gain CLFs whatever the input (for gamma_i inside [gamma_min, gamma_max])."""
        return [True] + [False] * (len(self.row_names) - 1)

    @property
    def slack_rows(self) -> list[tuple[int, int]]:
        """The gain CLF rows (31d), each ``+1`` times its slack ``delta_i``."""
        first = 1 + 2 * (self.m - 1)
        return [(first + i, self.m + i) for i in range(self._n_clf)]

    # -- auxiliary state --------------------------------------------------------------------
    def initial_aux(self) -> tuple[np.ndarray, ...]:
        """Chain states ``(gamma_{i,1}, ..., gamma_{i,m-i})`` for ``i = 1..m-1``."""
        return tuple(
            np.concatenate([[self.gamma0[i - 1]], np.zeros(self.m - i - 1)])
            for i in range(1, self.m)
        )

    def check_aux(self, aux: Any, label: str = "aux") -> tuple[np.ndarray, ...]:
        """``aux`` (a user-supplied auxiliary state of this block) checked and normalised.

        The state is a tuple (or list) of ``m - 1`` arrays, the ``i``-th (from 1) of shape
        ``(m - i,)``: the chain ``(gamma_{i,1}, ..., gamma_{i,m-i})`` of gain ``gamma_i``, as
        :meth:`initial_aux` returns it. With ``m = 1`` there is no gain chain: ``()`` (or
        ``None``). ``label`` is how messages name the argument (e.g. ``"aux[2]"``).

        Returns:
            The state as a tuple of new float arrays.

        Raises:
            ValidationError: naming ``label``, the block and the expected shapes.
        """
        n = self.m - 1
        shapes = [(self.m - i,) for i in range(1, self.m)]
        want = (
            f"AdaptiveCBF {self.name!r} (m = {self.m}) expects its auxiliary state as a tuple "
            f"of m - 1 = {n} real finite arrays"
            + (f" of shapes {', '.join(str(s) for s in shapes)}" if n else " (i.e. ())")
            + ", the chain state of each adaptive gain (see initial_aux())"
        )
        if aux is None and n == 0:
            return ()
        if not isinstance(aux, (tuple, list)):
            raise ValidationError(f"{label} = {short_repr(aux)} ({type(aux).__name__}); {want}")
        if len(aux) != n:
            raise ValidationError(f"{label} has {len(aux)} entries; {want}")
        out = []
        for i, (entry, shape) in enumerate(zip(aux, shapes)):
            where = f"{label}[{i}]"
            try:
                arr = float_array(entry, strings=False)
            except NotReal as exc:
                raise ValidationError(
                    f"{where} = {short_repr(entry)} is not real numbers ({exc.reason}); {want}"
                ) from None
            if arr.ndim == 0 and shape == (1,):
                arr = arr.reshape(1)
            if arr.shape != shape:
                raise ShapeError(f"{where} has shape {arr.shape}, expected {shape}; {want}")
            if not np.isfinite(arr).all():
                raise ValidationError(f"{where} = {short_repr(entry)} is not finite; {want}")
            out.append(np.array(arr, dtype=float))
        return tuple(out)

    def next_aux(self, aux: tuple[np.ndarray, ...], extras: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(
            self._chain_step(s[None, :], np.array([extras[i]]))[0] for i, s in enumerate(aux)
        )

    def project_aux(self, aux: tuple[np.ndarray, ...]) -> tuple[tuple[np.ndarray, ...], str | None]:
        """Keep every gain in ``[gamma_min, gamma_max]`` (31c) after a step.

        After a feasible step the gain DT-CBFs keep the gains in range by themselves. When a
        step was infeasible (the gain limits conflicting with each other, unequal betas with
        ``m >= 3``) a gain can leave the range: it is then put back on the bound it crossed
        and its chain's higher states (its rates of change) are set to zero. Returns the
        projected state and a note saying what was projected (``None`` if nothing was).
        """
        out, notes = [], []
        lo, hi = self.gamma_min, self.gamma_max
        for i, s in enumerate(aux):
            g = float(s[0])
            slack = 64 * np.finfo(float).eps * max(abs(lo), abs(hi))
            if lo - slack <= g <= hi + slack:
                out.append(s)
                continue
            p = np.zeros_like(s)
            p[0] = min(max(g, lo), hi)
            out.append(p)
            notes.append(
                f"gamma{i + 1}[{self.name}] would be {g:.6g}, outside [gamma_min, gamma_max] = "
                f"[{lo:g}, {hi:g}]: projected to {p[0]:g} with its rates set to 0"
            )
        return tuple(out), ("; ".join(notes) if notes else None)

    @staticmethod
    def _chain_step(S: np.ndarray, v: np.ndarray) -> np.ndarray:
        """One step of chain (22) for a batch: ``S (B, n)``, ``v (B,)``."""
        out = S.copy()
        out[:, :-1] += S[:, 1:]
        out[:, -1] += v
        return out

    # -- rows -------------------------------------------------------------------------------
    def emit_rows(self, em: RowEmitter) -> None:
        """The rows (25)/(31b), (31c) and (31d) of the module docstring: ``gamma_i(k + t)``
        along chain (22) from the auxiliary state and ``v_i``, the chain (23) of ``h`` with
        those gains and ``gamma_m``, the gain limits as chains of relative degree ``m - i``
        with linear ``beta``'s, and the gain CLFs."""
        m = self.m
        paths, off = [], 0
        for i in range(1, m):  # gamma_i(k + t), t = 0..m-i: relative degree m-i in v_i
            paths.append(em.integrator(off, m - i, em.extra(i - 1)))
            off += m - i
        hs = em.barrier(self.barrier, m + 1)
        em.row(em.chain(hs, self.alphas, [*paths, em.extra(m - 1)])[0])
        gamma_min, gamma_max = em.const(self.gamma_min), em.const(self.gamma_max)
        lo, hi = self.beta_alphas
        for i, p in enumerate(paths, start=1):
            em.row(em.chain(p - gamma_min, [lo] * (m - i))[0])
            em.row(em.chain(gamma_max - p, [hi] * (m - i))[0])
        if self.clf is not None:
            c3 = em.const(self.clf.c3)
            for i, p in enumerate(paths, start=1):
                # gamma_i one step ahead: reached through the chain, v_i only if m - i == 1
                g_now, g_next = p[0], p[1]
                tgt = em.const(self.clf_targets[i - 1])
                v_now = em.let((g_now - tgt) ** 2)
                rho = g_now**2 if self.clf.rate == "literal" else v_now
                em.row(em.extra(m + i - 1) - ((g_next - tgt) ** 2 - v_now + c3 * rho))

    def report(self, xs: np.ndarray, aux: Any, k: int = 0) -> dict[str, float]:
        hs = self.barrier.batch(xs[:1], k=k)
        out = {self.name: float(hs[0, 0])}
        for i in range(1, self.m):
            out[f"gamma{i}[{self.name}]"] = float(aux[i - 1][0])
        return out

    def check_system(self, system: Any) -> None:
        """Raise :class:`ValidationError` if the barrier reads more states than ``system`` has
        (a helper barrier built on an index beyond ``nx``, a half-space of the wrong size)."""
        self.barrier.check_state_size(
            system.nx, f"AdaptiveCBF {self.name!r} on {getattr(system, 'name', 'the system')}"
        )

    def check_relative_degree(
        self, system: Any, x: Any, k: int = 0, *, input_scale: Any = 1.0
    ) -> None:
        require_relative_degree(
            system, self.barrier, self.m, x, k, input_scale=input_scale,
            fix=lambda d: f"use AdaptiveCBF(barrier, relative_degree={d})",
            built=f"the AdaptiveCBF was built with relative_degree={self.m}",
        )  # fmt: skip

    def __repr__(self) -> str:
        return f"AdaptiveCBF({self.name!r}, m={self.m})"
