"""The abstract interface every per-step constraint implements, and the one description of
its rows that both engines evaluate.

A *block* contributes rows ``g(z) >= 0`` to the per-step problem of the safety filter, where
``z = (u, extras)`` stacks the input and the block's own extra decision variables (a CLF slack,
the virtual inputs and last gain of an adaptive CBF, ...). A block may also carry an auxiliary
state between steps (the adaptive gains).

One description of the rows
---------------------------
A block writes its rows once, in :meth:`ConstraintBlock.emit_rows`, against a
:class:`RowEmitter` ``em``: plain Python arithmetic (``+ - * / **``, unary ``-``, ``abs``) on
the values the emitter hands out, and a few primitives that carry the loops along the rollout
(no branching on a value: the compiled emitter's values are source text):

* ``em.u(j)``, ``em.extra(j)``: input ``u_j`` and the block's extra ``j``, per candidate;
* ``em.aux(j)``: entry ``j`` of the block's auxiliary state flattened (:func:`flatten_aux`);
* ``em.const(value)``: a number of the block (runtime data of a compiled kernel, so that
  filters differing only in numbers share one kernel);
* ``em.barrier(barrier, n)``: the sequence ``h(x_{k+t}, k + t)``, ``t = 0..n-1``; of a
  :class:`~dtcbf.constraints.barrier_vector.BarrierVector`, one such sequence per component,
  combined and chained component by component, and ``em.row`` of it writes one row each;
* ``em.state(fn, t)``: a function of the state (a :class:`~dtcbf.constraints.barriers.Barrier`,
  a CLF's ``V``) at ``x_{k+t}``; at ``t = 0`` the value is shared by every candidate;
* ``em.chain(seq, alphas, gains)``: the ψ chain (16) of a sequence (with the gains of (23));
* ``em.integrator(offset, n, v)``: the outputs of the integrator chain (22) started from
  ``aux[offset:offset + n]`` and driven by ``v``, ``t = 0..n``;
* ``em.let(value)``: a value computed once (read more than once);
* ``em.row(value)``: the block's next row, in the order of :attr:`~ConstraintBlock.row_names`.

A sequence is indexed by its step ``t`` (``seq[0]``), combined with numbers, values and
sequences of its length, and consumed by :meth:`RowEmitter.chain` (read it through the chain's
result afterwards). A block's own numbers go through ``em.const``. The row of
:class:`~dtcbf.constraints.cbf.HighOrderCBF`, for instance, is::

    def emit_rows(self, em):
        psi = em.chain(em.barrier(self.barrier, self.relative_degree + 1), self.alphas)[0]
        em.row(psi + em.extra(0) if self.soft is not None else psi)

Two emitters evaluate that one description. :class:`HostRows` (here) runs ``emit_rows`` with
NumPy, vectorised over the candidates with the candidate axis last: a value per candidate is
``(B,)``, a sequence ``(n, B)``, a shared value a float; a barrier's sequence is one
:meth:`Barrier.batch` call over the rollout, the chain :func:`psi_table`, and the user's
functions go through their checked batched forms (``Barrier.batch``, ``ClassK.__call__``, a
CLF's ``values``), so a bad function is reported by their messages. The compiled engine's
emitter (:mod:`dtcbf.engines.compiled.codegen`) runs ``emit_rows`` once per filter with
symbolic values and writes the Numba source of the rows of one candidate ``b``; the loops of
the primitives stay loops. Only the primitives have an implementation per engine, not the
blocks; the arithmetic of a description runs in the order written on both. Adding a block type means writing its ``emit_rows`` (and its names,
horizon and :meth:`~ConstraintBlock.report`) in one place.

A block that implements :meth:`~ConstraintBlock.rows` itself (NumPy, batched) instead runs on
the host engine only: the compiled engine reports that it cannot compile it, and ``engine="auto"``
falls back with an :class:`~dtcbf.errors.EngineWarning`. ``report`` stays NumPy code of each
block (it runs once per step, on the applied input).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "ConstraintBlock",
    "RowEmitter",
    "HostRows",
    "evaluate_rows",
    "flatten_aux",
    "psi_table",
    "linear_gains",
    "linear_psi",
]


def flatten_aux(aux: Any) -> np.ndarray:
    """A block's auxiliary state as one float vector: ``None`` empty, a tuple (or list) of
    arrays their entries in order, anything else its entries (``em.aux(j)`` reads entry ``j``)."""
    if aux is None:
        return np.zeros(0)
    items = aux if isinstance(aux, (tuple, list)) else (aux,)
    parts = [np.asarray(s, dtype=float).reshape(-1) for s in items]
    return np.concatenate(parts) if parts else np.zeros(0)


def psi_table(
    hs: np.ndarray, alphas: Sequence[Any], gains: Sequence[np.ndarray] | None = None
) -> list[np.ndarray]:
    """The ψ chain of eq. (16) (or (23) with ``gains``) from barrier values along a rollout.

    Args:
        hs: ``h(x_{k+i})`` for ``i = 0..m``, shape ``(m + 1, B)``.
        alphas: the ``m`` class-K functions.
        gains: optional time-varying multipliers of eq. (23): ``gains[j - 1]`` has shape
            ``(m - j + 1, B)``, the value of ``gamma_j`` at ``k + i`` for ``i = 0..m-j``.

    Returns:
        ``[psi_0, ..., psi_m]`` where ``psi_j`` has shape ``(m - j + 1, B)``: row ``i`` is
        ``psi_j(x_{k+i})``. ``psi_m[0]`` is the constraint value of eq. (18).
    """
    m = len(alphas)
    out = [hs]
    cur = hs
    for j in range(1, m + 1):
        now = cur[:-1]
        alpha = alphas[j - 1]
        gain = getattr(alpha, "linear_gain", None)  # a linear ClassK: its product, uncalled
        a = gain * now if gain is not None and type(now) is np.ndarray else alpha(now)
        if gains is not None:
            a = gains[j - 1] * a
        cur = cur[1:] - now + a
        out.append(cur)
    return out


class RowEmitter(abc.ABC):
    """What :meth:`ConstraintBlock.emit_rows` writes its rows with (the module docstring).

    The values returned are NumPy arrays and floats (:class:`HostRows`) or symbolic values
    (the compiled engine's emitter); a description uses only the operations listed there.
    """

    @abc.abstractmethod
    def u(self, j: int) -> Any:
        """Input ``u_j`` of each candidate."""

    @abc.abstractmethod
    def extra(self, j: int) -> Any:
        """The block's extra variable ``j`` of each candidate."""

    @abc.abstractmethod
    def aux(self, j: int) -> Any:
        """Entry ``j`` of the block's flattened auxiliary state (:func:`flatten_aux`)."""

    @abc.abstractmethod
    def const(self, value: float) -> Any:
        """The number ``value`` (runtime data of a compiled kernel)."""

    @abc.abstractmethod
    def barrier(self, barrier: Any, n: int) -> Any:
        """The sequence ``h(x_{k+t}, k + t)`` for ``t = 0..n-1`` (``n <= horizon + 1``)."""

    @abc.abstractmethod
    def state(self, fn: Any, t: int) -> Any:
        """``fn(x_{k+t}, k + t)`` of a function of the state with a checked ``batch(X, k)``
        (a barrier; a CLF's :attr:`~dtcbf.constraints.clf.CLF.value`); shared at ``t = 0``."""

    @abc.abstractmethod
    def chain(self, seq: Any, alphas: Sequence[Any], gains: Sequence[Any] | None = None) -> Any:
        """The ψ chain (16) of ``seq`` (length ``n``) with the class-K functions ``alphas``
        (``m`` of them), each term ``alpha_j`` times ``gains[j - 1]`` when given (eq. (23): a
        sequence along ``t`` or one value); the result has length ``n - m``. Consumes ``seq``."""

    @abc.abstractmethod
    def integrator(self, offset: int, n: int, v: Any) -> Any:
        """The first output ``s_1(k + t)``, ``t = 0..n``, of the chain (22)
        ``s_q(k+1) = s_q(k) + s_{q+1}(k)``, ``s_n(k+1) = s_n(k) + v``, started from
        ``aux[offset:offset + n]`` (a sequence of length ``n + 1``)."""

    @abc.abstractmethod
    def let(self, value: Any) -> Any:
        """``value``, computed once where it is read more than once."""

    @abc.abstractmethod
    def row(self, value: Any) -> None:
        """The block's next row ``value >= 0``."""


def linear_gains(alphas: Sequence[Any]) -> np.ndarray | None:
    """The gains of ``alphas`` when every one is linear (a :class:`ClassK` with a
    ``linear_gain``), else ``None``."""
    gains = [getattr(a, "linear_gain", None) for a in alphas]
    if None in gains:
        return None
    return np.array(gains, dtype=float)


_CHAIN: list[Any] = []  # dtcbf.numerics.linear_chain, imported on first use (Numba)


_UNTIMED = np.zeros((0, 0, 0))


def linear_psi(
    seq: np.ndarray, gains: np.ndarray, timed: Sequence[np.ndarray] | None
) -> np.ndarray:
    """:func:`psi_table`'s last level for linear class-K functions, compiled
    (:func:`dtcbf.numerics.linear_chain`: the same arithmetic in one call); ``timed``:
    the multipliers of (23), ``timed[j - 1]`` broadcast to the ``n - j`` rows it multiplies."""
    if not _CHAIN:
        from ..numerics import linear_chain

        _CHAIN.append(linear_chain)
    n, B = seq.shape
    T = _UNTIMED
    if timed is not None:
        T = np.empty((len(timed), max(n - 1, 0), B))
        for j, g in enumerate(timed):
            T[j, : n - 1 - j] = g
    out: np.ndarray = _CHAIN[0](seq if seq.flags.c_contiguous else seq.copy(), gains, T)
    return out


def _times(k: int, n: int) -> np.ndarray:
    """The time steps ``k + t`` of a rollout's rows ``t = 0..n-1``, shape ``(n, 1)``."""
    return (int(k) + np.arange(n))[:, None]


class HostRows(RowEmitter):
    """The host engine's emitter: :meth:`ConstraintBlock.emit_rows` evaluated with NumPy for
    a batch of ``B`` candidates, candidate axis last (the module docstring), into ``out``.

    Args:
        out: the rows ``(B, >= row + n_rows)``; the block's are written from column ``row`` on.
        xs: predictions ``(>= horizon + 1, B, nx)``.
        u: the candidates' inputs ``(B, nu)``, or ``None`` (then ``u(j)`` raises).
        extras: the block's extras ``(B, n_extra)``.
        aux: the block's auxiliary state; ``k``: the time step of ``xs[0]``.
        row: the block's first column in ``out``; ``n_rows``: its number of rows.
        shared: what every batch of one step shares, kept by the caller between the batches
            of that step (``xs[0]``, ``k`` and ``aux`` the same): the values at ``x_k``
            (:meth:`state` at ``t = 0``) and the flattened auxiliary states. ``None``: none.
    """

    __slots__ = (
        "out", "xs", "inputs", "extras", "state_aux", "k", "row0", "n", "end", "flat", "shared",
    )  # fmt: skip

    def __init__(
        self, out: np.ndarray, xs: np.ndarray, u: np.ndarray | None, extras: np.ndarray,
        aux: Any, k: int, row: int = 0, n_rows: int | None = None,
        shared: dict[Any, tuple[Any, Any]] | None = None,
    ) -> None:  # fmt: skip
        self.out, self.xs, self.inputs, self.extras = out, xs, u, extras
        self.state_aux, self.k, self.row0, self.n = aux, k, row, 0
        self.end = out.shape[1] if n_rows is None else row + n_rows
        self.flat: np.ndarray | None = None
        self.shared = shared

    def _once(self, key: Any, make: Any) -> Any:
        """``make()``, or its value for ``key`` (an object of the step) in :attr:`shared`."""
        if self.shared is None:
            return make()
        hit = self.shared.get(id(key))
        if hit is None or hit[0] is not key:
            hit = self.shared[id(key)] = (key, make())
        return hit[1]

    def _flat_aux(self) -> np.ndarray:
        if self.flat is None:
            self.flat = self._once(self.state_aux, lambda: flatten_aux(self.state_aux))
        return self.flat

    def u(self, j: int) -> np.ndarray:
        if self.inputs is None:
            from ..errors import ValidationError

            raise ValidationError(
                "this block's rows read the input u: give it to rows(..., u=U) with U (B, nu)"
            )
        return self.inputs[:, j]

    def extra(self, j: int) -> np.ndarray:
        return self.extras[:, j]

    def aux(self, j: int) -> float:
        return float(self._flat_aux()[j])

    def const(self, value: float) -> float:
        return value

    def barrier(self, barrier: Any, n: int) -> np.ndarray:
        timed = getattr(barrier, "time_varying", True)  # k + t along the rollout's rows
        hs = barrier.batch(self.xs[:n], k=_times(self.k, n) if timed else self.k)
        if hs.ndim == 3:  # a BarrierVector's (n, B, m): its components along axis 1
            return np.ascontiguousarray(hs.transpose(0, 2, 1))
        return hs

    def state(self, fn: Any, t: int) -> Any:
        if t == 0:  # x_k: the same state for every candidate (and every batch of the step)
            return self._once(fn, lambda: float(fn.batch(self.xs[0, :1], self.k)[0]))
        return fn.batch(self.xs[t], self.k + t)

    def chain(
        self, seq: np.ndarray, alphas: Sequence[Any], gains: Sequence[Any] | None = None
    ) -> np.ndarray:
        if gains is not None:  # one value per candidate: the same at every t
            gains = [g if np.ndim(g) == 2 else np.reshape(g, (1, -1)) for g in gains]
        if type(seq) is np.ndarray and seq.ndim >= 2 and seq.dtype == np.float64 and alphas:
            linear = self._gains(alphas)
            if linear is not None and (seq.ndim == 2 or gains is None):
                # (n, B), or a vector's components (n, m, B): one chain over the columns
                flat = linear_psi(seq.reshape(seq.shape[0], -1), linear, gains)
                return flat.reshape((flat.shape[0],) + seq.shape[1:])
        return psi_table(seq, alphas, gains)[-1]

    def _gains(self, alphas: Sequence[Any]) -> np.ndarray | None:
        """:func:`linear_gains` of ``alphas``, once per step in :attr:`shared`."""
        if self.shared is None:
            return linear_gains(alphas)
        key = tuple(alphas)
        hit = self.shared.get(key)
        if hit is None:
            hit = self.shared[key] = (key, linear_gains(alphas))
        return hit[1]

    def integrator(self, offset: int, n: int, v: Any) -> np.ndarray:
        # s_q a number while it is the same for every candidate (the auxiliary state), a
        # (B,) array once v reached it: the sums of the chain (22) in its order
        S: list[Any] = self._flat_aux()[offset : offset + n].tolist()
        path = np.empty((n + 1, self.extras.shape[0]))
        path[0] = S[0]
        for t in range(1, n + 1):
            S = [S[q] + S[q + 1] for q in range(n - 1)] + [S[n - 1] + v]
            path[t] = S[0]
        return path

    def let(self, value: Any) -> Any:
        return value

    def row(self, value: Any) -> None:
        many = type(value) is np.ndarray and value.ndim == 2  # components (m, B): m rows
        r, m = self.row0 + self.n, value.shape[0] if many else 1
        if r + m > self.end:
            from ..errors import ValidationError

            raise ValidationError(
                f"emit_rows wrote more rows than the block's {self.end - self.row0} row names; "
                "write one row per name"
            )
        if many:
            self.out[:, r : r + m] = value.T
        else:
            self.out[:, r] = value
        self.n += m


class ConstraintBlock(abc.ABC):
    """Abstract base of :class:`HighOrderCBF`, :class:`CLF` and :class:`AdaptiveCBF`: a block
    states its layout (names, horizon, extras, auxiliary state) and describes its rows once
    (:meth:`emit_rows`, see the module docstring)."""

    name: str
    priority: int = 0

    @property
    @abc.abstractmethod
    def horizon(self) -> int:
        """How many steps of prediction the rows read (``xs`` has ``horizon + 1`` states)."""

    @property
    def horizon_reads(self) -> tuple[int, ...] | None:
        """The entries of the last predicted state ``x_{k+horizon}`` the rows read (``None``:
        all, the default): where every block with the filter's horizon names them, the
        host engine's rollouts compute only those at the last step
        (:meth:`~dtcbf.systems.DiscreteSystem.predict`)."""
        return None

    @property
    @abc.abstractmethod
    def row_names(self) -> list[str]:
        """One name per row (in the order :meth:`emit_rows` writes them)."""

    def emit_rows(self, em: RowEmitter) -> None:
        """Write the block's rows with ``em`` (see the module docstring): one ``em.row(...)``
        per name of :attr:`row_names`. Both engines evaluate this one description.

        The default has none: a block that implements :meth:`rows` itself instead runs on the
        host engine only.
        """
        raise NotImplementedError(
            f"{type(self).__name__} implements neither emit_rows (the description of its rows "
            "that both engines evaluate) nor rows (NumPy, host engine only)"
        )

    @property
    def describes_rows(self) -> bool:
        """Whether the rows come from :meth:`emit_rows` (not from a :meth:`rows` of its own):
        then both engines evaluate them."""
        cls = type(self)
        return cls.emit_rows is not ConstraintBlock.emit_rows and cls.rows is ConstraintBlock.rows

    def rows(
        self, xs: np.ndarray, extras: np.ndarray, aux: Any, k: int = 0, *,
        u: np.ndarray | None = None,
    ) -> np.ndarray:  # fmt: skip
        """Constraint values for a batch of candidates (default: :meth:`emit_rows` evaluated
        with NumPy by :class:`HostRows`).

        Args:
            xs: predictions, shape ``(>= horizon + 1, B, nx)``; ``xs[i, b]`` is ``x_{k+i}`` under
                candidate ``b``'s input.
            extras: the block's extra decision variables per candidate, ``(B, n_extra)``.
            aux: the block's auxiliary state at step ``k`` (``None`` for stateless blocks).
            k: the time step of ``xs[0]`` (time-varying barriers read ``k + i`` at ``xs[i]``).
            u: the candidates' inputs ``(B, nu)``, for a description that reads them.

        Returns:
            ``(B, len(row_names))`` values; the constraint is ``rows >= 0``.
        """
        out = np.empty((extras.shape[0], len(self.row_names)))
        evaluate_rows(self, out, xs, u, extras, aux, k, described=True)
        return out

    @abc.abstractmethod
    def report(self, xs: np.ndarray, aux: Any, k: int = 0) -> dict[str, float]:
        """Named values (barrier, ψ's, V, gains) to record along a trajectory."""

    @property
    def soft_rows(self) -> list[bool]:
        """Which rows the least-violation policy may violate (default: all).

        Rows that the block's own extra variables can always satisfy (a relaxed CLF, the gain
        limits of an adaptive CBF) stay hard, so an infeasible step never corrupts them.
        """
        return [True] * len(self.row_names)

    @property
    def slack_rows(self) -> list[tuple[int, int]]:
        """``(row, extra)`` pairs (indices within the block) of the rows that hold ``+1`` times
        one of the block's extras with no upper bound (a relaxed CLF's ``delta``, a soft CBF's
        slack): raising that extra by a row's shortfall satisfies the row exactly. Default:
        none."""
        return []

    @property
    def row_priorities(self) -> list[int]:
        """Each row's priority under the least-violation policy (higher: given way last;
        read for the rows of :attr:`soft_rows` only). Default: the block's ``priority``."""
        return [self.priority] * len(self.row_names)

    # -- extras and auxiliary state: none by default ----------------------------------------
    @property
    def n_extra(self) -> int:
        return 0

    @property
    def extra_names(self) -> list[str]:
        return []

    def extra_spec(self) -> dict[str, np.ndarray]:
        """Bounds, cost weight and target, and scale of each extra variable.

        The cost of extra ``e`` is ``weight_e * (z_e - target_e)**2``.
        """
        empty = np.zeros(0)
        return {"lower": empty, "upper": empty, "weight": empty, "target": empty, "scale": empty}

    def initial_aux(self) -> Any:
        """The auxiliary state at ``k = 0``."""
        return None

    def check_aux(self, aux: Any, label: str = "aux") -> Any:
        """A user-supplied auxiliary state ``aux`` for this block, checked and normalised.

        Default (a stateless block): only ``None`` is accepted, and returned. ``label`` is how
        messages name the argument (e.g. ``"aux[1]"``).

        Raises:
            ValidationError: for anything else.
        """
        if aux is None:
            return None
        from ..errors import ValidationError, short_repr

        raise ValidationError(
            f"{label} = {short_repr(aux)}: block {getattr(self, 'name', '?')!r} "
            f"({type(self).__name__}) has no auxiliary state; pass None"
        )

    def next_aux(self, aux: Any, extras: np.ndarray) -> Any:
        """The auxiliary state at ``k + 1`` once ``extras`` were applied at ``k``."""
        return aux

    def check_system(self, system: Any) -> None:
        """Raise :class:`dtcbf.ValidationError` if the block cannot read ``system``'s states
        (e.g. a barrier on ``x[5]`` of a 1-state system). Default: nothing to check."""
        return None

    def check_relative_degree(
        self, system: Any, x: Any, k: int = 0, *, input_scale: Any = 1.0
    ) -> None:
        """Raise :class:`dtcbf.RelativeDegreeError` if the block does not fit ``system``."""
        return None


def evaluate_rows(
    block: ConstraintBlock, out: np.ndarray, xs: np.ndarray, u: np.ndarray | None,
    extras: np.ndarray, aux: Any, k: int, rows: slice | None = None,
    described: bool | None = None, shared: dict[Any, tuple[Any, Any]] | None = None,
) -> None:  # fmt: skip
    """Write ``block``'s rows of a batch into the columns ``rows`` of ``out`` (default: all):
    its description (:meth:`ConstraintBlock.emit_rows`, evaluated by :class:`HostRows`), or its
    own ``rows``. ``described`` is :attr:`ConstraintBlock.describes_rows` when the caller knows
    it (the host engine, once per filter); ``shared``: see :class:`HostRows`."""
    rows = slice(0, out.shape[1]) if rows is None else rows
    if not (block.describes_rows if described is None else described):
        out[:, rows] = block.rows(xs, extras, aux, k)
        return
    em = HostRows(out, xs, u, extras, aux, k, rows.start, rows.stop - rows.start, shared)
    block.emit_rows(em)
    if em.n != rows.stop - rows.start:
        from ..errors import ValidationError

        raise ValidationError(
            f"block {getattr(block, 'name', '?')!r} ({type(block).__name__}): emit_rows wrote "
            f"{em.n} rows but row_names names {rows.stop - rows.start}; write one row per name"
        )
