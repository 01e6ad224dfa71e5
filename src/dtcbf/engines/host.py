"""How the rows of the per-step problem and their derivatives are computed.

The *host* evaluator predicts with the system's own Python/NumPy code: a batch of candidates
``Z (B, nz)`` is rolled out ``horizon`` steps (one ``step_batch`` per step for all candidates)
and every block turns the predictions into its rows. Derivatives are central differences.
Verification uses :meth:`HostEvaluator.rows_exact`, which predicts with the plant's ``step``.

Batching the user's calls
-------------------------
A step evaluates the rows at many candidates (probes, stencils, SQP iterates), so the user's
functions are called once per batch wherever that gives the same numbers:

* the user's batched forms when given (``step_batch``, ``fn_batch``, ``V_batch``; the first
  two are compared with the one-state functions once, as before);
* otherwise, for a system's ``step`` and a barrier's ``h``, **automatic vectorisation by transposition** (:mod:`dtcbf.engines.vectorise`): the
  one-state function is called on the batch transposed -- ``step(x, u, k)`` with ``x`` of
  shape ``(nx, B)`` and ``u`` of shape ``(nu, B)`` must return ``(nx, B)``; ``h(x)`` with ``x``
  ``(nx, B)`` must return ``(B,)`` -- so that ``x[0]`` is a row of ``B`` values,
  ``np.cos(x[2])`` works and ``np.array([...])`` stacks rows. The call is accepted only if it
  returns a float64 array of exactly that shape and, checked once per function at its first
  batch of two or more distinct candidates, equals the one-at-a-time calls to rounding
  (relative 1e-12). Otherwise (an exception such as "truth value ambiguous" from
  ``if x[0] > 0:``, ``float(x[0])`` or ``math.cos``, a wrong shape or dtype, different values)
  that function is called one candidate at a time from then on, silently;
* a step called one candidate at a time sees each distinct input of a batch once.

What every candidate of one step shares is computed once per step (kept while the step's
:class:`~dtcbf.filter.problem.StepContext` is the one evaluated): ``control_affine``'s
``(f0, G)`` at ``x_k``, the blocks' values at ``x_k`` (a CLF's ``V(x_k)``) and their flattened
auxiliary states. The ψ chains of linear class-K functions run in one compiled call
(:func:`dtcbf.numerics.linear_chain`, the arithmetic of :func:`~dtcbf.constraints.blocks.psi_table` in its
order: the same numbers).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..constraints.blocks import ConstraintBlock, evaluate_rows
from ..errors import ValidationError
from ..filter.problem import StepContext
from ..systems.discrete import DiscreteSystem
from .derivatives import ExactTangent, NoDerivative

__all__ = ["HostEvaluator"]


class HostEvaluator:
    """Rows ``g(z)`` of every block, for one candidate or a batch (see the module docstring)."""

    name = "host"
    #: the compiled engine's C entry is wanted (never on the host: see CompiledEvaluator)
    entry: Any = None  # the rows kernel's C entry (the compiled engine's)

    @property
    def engine(self) -> str:
        """The engine that evaluates the rows: ``"host"`` here."""
        return "host"

    @property
    def kernel_ready(self) -> bool:
        """A compiled rows kernel is in use (the compiled engine's first pass applies)."""
        return False

    def make_entry(self) -> Any:
        """The rows kernel's C entry: none on the host."""
        return None

    def sqp_entry(self, ctx: StepContext) -> tuple[int, np.ndarray, np.ndarray] | None:
        """The compiled rows entry the SQP kernel reads the rows through: none on the host
        (the SQP reads :meth:`rows` through a callback, :mod:`dtcbf.solvers.entries`)."""
        return None

    def __init__(self, system: DiscreteSystem, blocks: Sequence[ConstraintBlock]) -> None:
        self.system = system
        self.blocks = list(blocks)
        nu = system.nu
        self.slices: list[slice] = []
        self.row_slices: list[slice] = []
        off, r = nu, 0
        for b in self.blocks:
            self.slices.append(slice(off, off + b.n_extra))
            self.row_slices.append(slice(r, r + len(b.row_names)))
            off += b.n_extra
            r += len(b.row_names)
        self.nz = off
        self.n_rows = r
        self.row_names = [n for b in self.blocks for n in b.row_names]
        self.described = [b.describes_rows for b in self.blocks]  # rows from emit_rows
        self.horizon = max([b.horizon for b in self.blocks], default=0)
        self._batch_checked = False
        # the system's own rollout is overridden: call it (else predict, arguments known good)
        self._own_rollout = type(system).rollout is not DiscreteSystem.rollout
        # the system predicts with DiscreteSystem's own evaluation (then `batched` applies)
        self._batched = system.evaluates_as_given() and not self._own_rollout
        # what the candidates of the step being solved share, kept while its context is the
        # one evaluated (_hold): (f0, G) of control_affine at x_k, and the blocks' values at
        # x_k and flattened auxiliary states (HostRows' `shared`)
        # per block: the block, its extras' columns, its rows' columns, the states it reads
        # (horizon + 1) and whether its rows come from emit_rows
        self._table = [
            (b, sl, rs, b.horizon + 1, d)
            for b, sl, rs, d in zip(self.blocks, self.slices, self.row_slices, self.described)
        ]
        # the entries of x_{k+horizon} the rows read, when every block reading it names
        # them (the rollouts' last step computes only those: DiscreteSystem.partial_step)
        self.last_reads = _last_reads(self.blocks, self.horizon)
        self._partial = self.last_reads is not None and (
            type(system).partial_step is not DiscreteSystem.partial_step
        )
        self._held: StepContext | None = None
        self._held_affine: tuple[np.ndarray, np.ndarray] | None = None
        self._shared: dict[Any, tuple[Any, Any]] = {}
        self._stencils: dict[float, tuple[np.ndarray, list[tuple[int, int]]]] = {}
        # the exact tangents (dtcbf.engines.derivatives), where every part gives its
        # derivatives; use_exact: the filter's options.derivatives is "auto"
        self.exact: ExactTangent | None = ExactTangent(
            system, self.blocks, self.slices, self.row_slices, self.nz, self.n_rows, self.horizon
        )
        self.use_exact = True
        # the last exact tangent (its step's context, the point's bytes, (g, J)): the check of
        # a step's result reads the SQP's last one again
        self._last_tangent: tuple[Any, bytes, tuple[np.ndarray, np.ndarray]] | None = None

    @property
    def exact_derivatives(self) -> bool:
        """Whether :meth:`tangent` is exact (forward-mode differentiation, not a stencil)."""
        ex = self.exact
        return self.use_exact and ex is not None and ex.reason is None

    def exact_tangent(
        self, ctx: StepContext, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The rows at ``z`` and their exact Jacobian (:mod:`dtcbf.engines.derivatives`), or
        ``None`` where a part has no exact derivative (then :meth:`tangent` takes stencils).
        The supplied derivatives are checked against differences at the first points
        (:meth:`~dtcbf.engines.derivatives.ExactTangent.check`)."""
        ex = self.exact
        if not self.exact_derivatives or ex is None:
            return None
        self._hold(ctx)
        affine = self._affine(ctx, 2)  # x_{k+1} as the batches compute it
        z = np.ascontiguousarray(z, dtype=float)
        key = z.tobytes()
        last = self._last_tangent
        if last is not None and last[0] is ctx and last[1] == key:  # the SQP's last, verified
            return last[2]
        try:
            out = ex.tangent(ctx, z, affine, self.last_reads)
        except NoDerivative:
            return None
        if ex.checking:
            ex.check(ctx, z)
        self._last_tangent = (ctx, key, out)
        return out

    def _hold(self, ctx: StepContext) -> None:
        """Keep what the candidates of ``ctx``'s step share (forgetting the previous step's)."""
        if self._held is not ctx:
            self._held, self._held_affine, self._shared = ctx, None, {}

    def _block_rows(self, xs: np.ndarray, Z: np.ndarray, ctx: StepContext) -> np.ndarray:
        """Every block's rows (:func:`~dtcbf.constraints.blocks.evaluate_rows`: its
        description, evaluated with NumPy, or its own ``rows``), ``(B, n_rows)``."""
        out = np.empty((Z.shape[0], self.n_rows))
        U, k, shared = Z[:, : self.system.nu], ctx.k, self._shared
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            for (b, sl, rs, n, d), a in zip(self._table, ctx.aux):
                evaluate_rows(b, out, xs[:n], U, Z[:, sl], a, k, rs, d, shared)
        return out

    def rows(self, ctx: StepContext, Z: np.ndarray) -> np.ndarray:
        """Rows of the candidates ``Z (B, nz)``, shape ``(B, n_rows)`` (batched prediction)."""
        self._hold(ctx)
        U, inverse = Z[:, : self.system.nu].copy(), None
        if not (self._batched and self.system.batched):  # one call per input: each once
            U, inverse = unique_rows(U)
        xs = self._predict(ctx, U)
        g = self._block_rows(xs if inverse is None else xs[:, inverse], Z, ctx)
        if not self._batch_checked and (self._partial or np.isfinite(g[0]).all()):
            # (with a partial last step, rows left non-finite by it are a wrong reads claim)
            self._check_batch_agrees(ctx, Z[0], g[0])
        return g

    def _predict(self, ctx: StepContext, U: np.ndarray) -> np.ndarray:
        """The rollout ``(horizon + 1, B, nx)`` of the distinct inputs ``U (B, nu)``."""
        system, horizon = self.system, self.horizon
        if self._own_rollout:
            return system.rollout(ctx.x, U, ctx.k, horizon)
        affine = self._affine(ctx, U.shape[0])
        return system.predict(ctx.x, U, ctx.k, horizon, affine=affine, last_reads=self.last_reads)

    def _affine(self, ctx: StepContext, B: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``(f0, G)`` at ``x_k`` (held for the step) where a prediction of ``B`` candidates
        takes its first step from it, else ``None``."""
        if not self.system.uses_affine(B, self.horizon):
            return None
        if self._held_affine is None:
            self._held_affine = self.system.affine_at(ctx.x, ctx.k)
        return self._held_affine

    def rows_exact(self, ctx: StepContext, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows at one point predicted with the system's own ``step`` (the plant's reference
        map, not ``step_batch``), and the prediction ``(horizon + 1, 1, nx)``."""
        self._hold(ctx)
        xs = self.system.exact_rollout(ctx.x, z[: self.system.nu], ctx.k, self.horizon)
        return self._block_rows(xs, z[None, :], ctx)[0], xs

    def tangent(
        self, ctx: StepContext, z: np.ndarray, step: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Value and local Jacobian at ``z``: exact where every part gives its derivatives
        (:meth:`exact_tangent`), else by a stencil ``step`` scaled units wide; where a
        central difference leaves the rows' domain, a one-sided one is used."""
        exact = self.exact_tangent(ctx, z)
        if exact is not None:
            return exact
        nz = self.nz
        h = step * ctx.D
        E = np.diag(h)
        G = self.rows(ctx, np.vstack([z[None, :], z + E, z - E]))
        g0 = G[0]
        return g0, difference_jacobian(g0, G[1 : 1 + nz], G[1 + nz :], h)

    def hessians(self, ctx: StepContext, z: np.ndarray, step: float) -> np.ndarray:
        """Row Hessians in scaled variables at ``z``, shape ``(n_rows, nz, nz)``."""
        nz = self.nz
        offsets, pairs = self._hessian_stencil(step)
        G = self.rows(ctx, z + offsets * ctx.D)
        g0 = G[0]
        H = np.zeros((self.n_rows, nz, nz))
        for i in range(nz):
            H[:, i, i] = (G[1 + 2 * i] + G[2 + 2 * i] - 2.0 * g0) / step**2
        base = 1 + 2 * nz
        for p, (i, j) in enumerate(pairs):
            a, b, c, d = G[base + 4 * p : base + 4 * p + 4]
            H[:, i, j] = H[:, j, i] = (a - b - c + d) / (4.0 * step**2)
        return np.where(np.isfinite(H), H, 0.0)

    def _hessian_stencil(self, step: float) -> tuple[np.ndarray, list[tuple[int, int]]]:
        """The offsets (scaled) of the Hessian stencil and its variable pairs (built once)."""
        cached = self._stencils.get(step)
        if cached is not None:
            return cached
        nz = self.nz
        e = np.eye(nz) * step
        pts = [np.zeros(nz)]
        for i in range(nz):
            pts += [e[i], -e[i]]
        pairs = [(i, j) for i in range(nz) for j in range(i + 1, nz)]
        for i, j in pairs:
            pts += [e[i] + e[j], e[i] - e[j], -e[i] + e[j], -e[i] - e[j]]
        out = (np.array(pts), pairs)
        self._stencils[step] = out
        return out

    def _check_batch_agrees(self, ctx: StepContext, z: np.ndarray, g_batch: np.ndarray) -> None:
        """Once per filter: the batched prediction must equal the plant's ``step``."""
        g_exact, _ = HostEvaluator.rows_exact(self, ctx, z)
        scale = np.maximum(np.abs(g_exact), np.abs(g_batch))
        with np.errstate(invalid="ignore"):
            bad = np.abs(g_exact - g_batch) > 1e-8 * np.maximum(scale, 1e-300)
        bad &= np.isfinite(g_exact) | np.isfinite(g_batch)
        bad |= np.isfinite(g_exact) != np.isfinite(g_batch)  # one of them finite
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            reads = (
                f"; or a barrier's reads= claim leaves out a state entry it reads (the rollouts "
                f"predict only the entries {list(self.last_reads)} of x_(k+{self.horizon}))"
                if self.last_reads is not None
                else ""
            )
            raise ValidationError(
                f"{self.system.name}: the batched prediction (step_batch / control_affine) gives "
                f"{self.row_names[j]} = {g_batch[j]:.12g} but step gives {g_exact[j]:.12g} at "
                f"x = {ctx.x}, u = {z[: self.system.nu]}; step_batch and control_affine must "
                f"compute the same map as step{reads}"
            )
        if np.isfinite(g_exact).all():
            self._batch_checked = True

    def hessian_stencil_arrays(self, step: float) -> tuple[np.ndarray, np.ndarray]:
        """The Hessian stencil of :meth:`hessians` as the SQP kernel takes it
        (:func:`dtcbf.solvers.sqp_compiled.sqp_kernel`): its offsets (scaled) and its
        variable pairs as an ``(n, 2)`` int64 array."""
        offsets, pairs = self._hessian_stencil(step)
        return offsets, np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _last_reads(blocks: Sequence[ConstraintBlock], horizon: int) -> tuple[int, ...] | None:
    """The union of the ``horizon_reads`` of the blocks reading ``x_{k+horizon}``; ``None``
    when one of them reads it all (or nothing predicts)."""
    if horizon < 1:
        return None
    entries: set[int] = set()
    for b in blocks:
        if b.horizon == horizon:
            reads = b.horizon_reads
            if reads is None:
                return None
            entries.update(reads)
    return tuple(sorted(entries))


def unique_rows(U: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The distinct rows of ``U (B, n)`` in the order they first appear, and where each row
    of ``U`` is among them (``None`` when every row is distinct: ``U`` itself, contiguous).
    Rows are compared bit for bit."""
    U = np.ascontiguousarray(U, dtype=float)
    B = U.shape[0]
    if B < 2:
        return U, None
    width = U.shape[1] * U.itemsize
    raw = U.tobytes()
    seen: dict[bytes, int] = {}
    firsts: list[int] = []
    inverse = [0] * B
    for b in range(B):
        j = seen.setdefault(raw[b * width : (b + 1) * width], len(firsts))
        if j == len(firsts):
            firsts.append(b)
        inverse[b] = j
    if len(firsts) == B:
        return U, None
    return U[firsts], np.array(inverse, dtype=np.intp)


def difference_jacobian(
    g0: np.ndarray, gp: np.ndarray, gm: np.ndarray, h: np.ndarray
) -> np.ndarray:
    """``(n_rows, nz)`` Jacobian from rows ``g0`` at ``z`` and ``gp``/``gm`` (``(nz, n_rows)``)
    at ``z +- h_i e_i``: central differences, one-sided where a side left the rows' domain
    (non-finite), in the original variables."""
    with np.errstate(invalid="ignore", over="ignore"):
        central = (gp - gm) / (2.0 * h)[:, None]
        fwd = (gp - g0[None, :]) / h[:, None]
        bwd = (g0[None, :] - gm) / h[:, None]
    return np.where(np.isfinite(central), central, np.where(np.isfinite(fwd), fwd, bwd)).T


def probe_uniforms(n: int, nz: int, seed: int) -> np.ndarray:
    """The uniforms ``(n, nz)`` :func:`probe_points` places its points by (seeded)."""
    return np.random.default_rng(seed).uniform(0.0, 1.0, (n, nz))


def probe_points(ctx: StepContext, n: int, seed: int) -> np.ndarray:
    """``n`` random points of the variable box and their midpoints with ``z0``, ``(2 n, nz)``
    (:func:`dtcbf.numerics.random_probes` for the seeded uniforms of :func:`probe_uniforms`).

    Along an unbounded variable the points lie within one scaled unit of ``z0``.
    """
    from ..numerics import random_probes

    R = probe_uniforms(n, ctx.z0.shape[0], seed)
    out = np.empty((2 * n, ctx.z0.shape[0]))
    random_probes(ctx.z0, ctx.D, ctx.lower, ctx.upper, R, out, 0)
    return out


def box_vertices(ctx: StepContext, all_up_to: int, n_random: int, seed: int) -> np.ndarray:
    """Vertices of the box of the bounded variables ``(V, nz)``; the other variables at ``z0``.

    All ``2^n`` of them for ``n <= all_up_to`` bounded variables, else ``n_random`` drawn at
    random (seeded). Empty when no variable is bounded on both sides.
    """
    lower, upper, z0 = ctx.lower, ctx.upper, ctx.z0
    finite = np.isfinite(lower) & np.isfinite(upper)
    idx = np.flatnonzero(finite & (upper > lower))
    if idx.size == 0:
        return np.zeros((0, z0.shape[0]))
    n = idx.size
    if n <= all_up_to:
        bits = (np.arange(2**n)[:, None] >> np.arange(n)[None, :]) & 1
    else:
        bits = np.random.default_rng(seed).integers(0, 2, (n_random, n))
    with np.errstate(invalid="ignore"):
        base = np.where(finite, 0.5 * (lower + upper), z0)
    V = np.repeat(base[None, :], bits.shape[0], axis=0)
    V[:, idx] = np.where(bits == 1, upper[idx], lower[idx])
    return V


def affinity(
    g0: np.ndarray,
    J: np.ndarray,
    z0: np.ndarray,
    D: np.ndarray,
    Z: np.ndarray,
    G: np.ndarray,
    affine_tol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Which rows equal their linear model ``g0 + J (z - z0)`` at every probe ``Z (P, nz)``.

    A row is affine when every departure is below ``affine_tol * ||J D|| * ||(z - z0) / D||``
    plus the rounding level of the values compared (scale-free: a row multiplied by any
    constant is classified alike). Cross terms (``u1 u2``) show at the random probes. Returns
    the mask and, per row, the largest departure relative to ``||J D|| * distance`` (inf for a
    row whose gradient vanishes but whose value changes).
    """
    from ..numerics import affinity_kernel

    ok = np.empty(g0.shape[0], dtype=np.bool_)
    curvature = np.empty(g0.shape[0])
    affinity_kernel(
        g0, np.ascontiguousarray(J), z0, D, np.ascontiguousarray(Z), np.ascontiguousarray(G),
        float(affine_tol), ok, curvature,
    )  # fmt: skip
    return ok, curvature
