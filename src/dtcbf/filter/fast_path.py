"""The compiled fast path of a filter: when to use the compiled first pass, and with what data.

On the compiled engine the first part of every step -- the context, the probe, the exact QP
and its check, or SQP from the clipped nominal and the check of its end point -- can run as one
compiled call (:func:`dtcbf.engines.compiled.first_pass.first_pass`), with the same arithmetic
in the same order as the filter's Python path. :class:`FastPath` decides when that call is
made:

* :attr:`FastPathState.IDLE`: the filter has not finished its first step;
* :attr:`FastPathState.READY`: compiled (or loaded from the cache); every step is offered to it
  first;
* :attr:`FastPathState.UNAVAILABLE`: not for this filter (the host engine, or DAQP's C entry
  off).

All of a filter's one-time work is done by its first step (:meth:`FastPath.compile`, after that
step's result and time are taken) or by :meth:`~dtcbf.filter.SafetyFilter.prepare`: the rows
kernel, its C entry, the first pass and the SQP kernel are compiled or loaded then, so that no
later step pays for compilation -- a loop does not stall mid-run, and every step's
``solve_time`` from the second on is what a step costs. The first step itself runs on the
Python path (the same arithmetic, so the same ``u``).

``FilterOptions(first_pass=False)`` keeps every step on the Python path.
"""

from __future__ import annotations

import enum
from typing import Any, NamedTuple

import numpy as np

from .._interrupts import interrupts, reraise_interrupt, saving
from ..engines.compiled.first_pass import Layout, first_pass
from ..engines.compiled.warmup import generic_kernels
from ..engines.protocol import Evaluator
from ..options import FilterOptions
from ..solvers.daqp_native import native
from ..solvers.sqp_compiled import entry as sqp_entry
from .layout import ProblemLayout
from .problem import StepConstants
from .result import Outcome, Status
from .verify import Verdict

__all__ = ["FastPathState", "FirstPassData", "BatchSpec", "FastPath", "buffer_outcome"]


class FastPathState(enum.Enum):
    """Where a filter's fast path stands (module docstring)."""

    IDLE = "idle"
    READY = "ready"
    UNAVAILABLE = "unavailable"


class FirstPassData(NamedTuple):
    """The compiled first pass's arguments that do not change from step to step, in the order
    :func:`~dtcbf.engines.compiled.first_pass.first_pass` takes them after the step's own."""

    x_target: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    far_lower: np.ndarray
    far_upper: np.ndarray
    D: np.ndarray
    cost_r: np.ndarray
    H: np.ndarray
    probe_R: np.ndarray
    margin: float  # the QPs' margin, margin * tol
    tol: float
    affine_tol: float
    n_rows: int
    horizon: int
    qp: int  # DAQP's C entry
    settings: np.ndarray
    Hs: np.ndarray
    grad_step: float
    hess_step: float
    offsets: np.ndarray  # the Hessian stencil
    pairs: np.ndarray
    max_iter: int
    sqp_margin: float
    sqp: int  # the SQP's C entry
    slack_pairs: np.ndarray  # ProblemLayout.slack_pairs

    def shared(self) -> tuple[Any, ...]:
        """The numbers scenarios of a batch share (the options', the sizes, the QP, the
        stencils), in :func:`~dtcbf.engines.compiled.first_pass.batch_step`'s order."""
        return (
            self.margin, self.tol, self.affine_tol, self.n_rows, self.horizon, self.qp,
            self.settings, self.grad_step, self.hess_step, self.offsets, self.pairs,
            self.max_iter, self.sqp_margin, self.sqp, self.slack_pairs,
        )  # fmt: skip


class BatchSpec(NamedTuple):
    """What :func:`dtcbf.simulate_batch` needs to advance a filter with others in one compiled
    call: scenarios with equal ``key`` share a rows kernel, its C entry and every number but
    the stacked ``data``."""

    key: tuple[Any, ...]
    data: dict[str, Any]


class FastPath:
    """The fast path of one filter (module docstring), for its ``layout`` and ``constants``."""

    def __init__(self, layout: ProblemLayout, constants: StepConstants) -> None:
        self.layout, self.constants = layout, constants
        self.state = FastPathState.IDLE
        self.buffer: Layout | None = None  # where the first pass writes its outputs
        self._data: tuple[Any, FirstPassData | None] = (None, None)

    def compile(self, ev: Evaluator, options: FilterOptions) -> None:
        """The filter's one-time work after its first step (module docstring): on the
        compiled engine, its rows checked against the host's and DAQP's C entry on, the rows
        kernel's C entry, the first pass and the SQP kernel; on the host engine the SQP
        kernel. Nothing once done."""
        if self.state is not FastPathState.IDLE:
            return
        if ev.engine != "compiled" or native() is None:
            with saving():  # a Ctrl-C during Numba's compilation waits for its end
                generic_kernels(first_pass=False)  # the SQP's, for the Python path
            self.state = FastPathState.UNAVAILABLE
            return
        if not ev.kernel_ready:
            return  # the rows not checked yet (not finite at the first step): the next step
        with saving():
            ev.make_entry()
        L = self.layout
        self.buffer = Layout(L.nz, L.n_rows, L.horizon, L.nx, L.nu)
        self.state = FastPathState.READY

    def ready(self, options: FilterOptions) -> bool:
        """The first pass is compiled and not turned off (``FilterOptions(first_pass=False)``
        keeps the steps on the Python path, which still reads the rows through the compiled
        entry)."""
        return self.state is FastPathState.READY and options.first_pass

    def data(self, ev: Evaluator, options: FilterOptions) -> FirstPassData:
        """The first pass's unchanging arguments, for ``options`` (built once per options)."""
        if self._data[0] is options and self._data[1] is not None:
            return self._data[1]
        c, nat = self.constants, native()
        assert nat is not None  # READY implies the native QP
        cev: Any = ev  # a CompiledEvaluator (kernel_ready)
        offsets, pairs = cev.hessian_stencil_arrays(options.hess_step)
        d = FirstPassData(
            x_target=c.x_target, lower=c.lower, upper=c.upper, far_lower=c.far_lower,
            far_upper=c.far_upper, D=c.D, cost_r=c.cost_r, H=c.H, probe_R=c.probe_R,
            margin=options.margin * options.tol, tol=options.tol, affine_tol=options.affine_tol,
            n_rows=self.layout.n_rows, horizon=self.layout.horizon, qp=nat.address,
            settings=nat.settings, Hs=c.Hs, grad_step=options.grad_step,
            hess_step=options.hess_step, offsets=offsets, pairs=pairs,
            max_iter=options.max_iter, sqp_margin=options.margin, sqp=sqp_entry(),
            slack_pairs=self.layout.slack_pairs,
        )  # fmt: skip
        self._data = (options, d)
        return d

    def run(
        self, ev: Evaluator, options: FilterOptions, x: np.ndarray, k: int, aux: tuple[Any, ...],
        u_nom: np.ndarray,
    ) -> tuple[int, np.ndarray] | None:  # fmt: skip
        """The first pass of the step: ``(outcome, buffer)``, or ``None`` where it does not
        apply (not ready, the rows not yet checked against the host's) or when the rows
        kernel raised (the Python path raises the library's error)."""
        if self.state is not FastPathState.READY or not options.first_pass:
            return None
        if not ev.kernel_ready:
            return None
        cached = self._data  # the data for these options, else built
        d = cached[1] if cached[0] is options and cached[1] is not None else self.data(ev, options)
        cev: Any = ev  # a CompiledEvaluator (kernel_ready)
        before = interrupts()
        try:
            return first_pass(  # type: ignore[no-any-return]
                cev.entry.address, x if x.flags.c_contiguous else np.ascontiguousarray(x), k,
                cev.flat_aux(aux), cev.kernel.P,
                u_nom if u_nom.flags.c_contiguous else np.ascontiguousarray(u_nom), *d,
            )  # fmt: skip
        except Exception as exc:  # noqa: BLE001 - decided again on the Python path, which
            reraise_interrupt(exc, before)  # reports it; an interrupt is not such a failure
            return None

    def batch_spec(
        self, ev: Evaluator, options: FilterOptions, aux: tuple[Any, ...]
    ) -> BatchSpec | str:
        """This filter's :class:`BatchSpec`, or why it cannot be batched."""
        if not ev.kernel_ready:
            return f"its engine is {ev.engine!r}, not the compiled engine"
        if self.layout.stateful:
            return "its blocks have auxiliary states that move (adaptive gains)"
        if native() is None:
            return "DAQP's C entry is not available to compiled code"
        self.compile(ev, options)
        if not self.ready(options):
            return "its compiled first pass is off"
        d = self.data(ev, options)
        shared = d.shared()
        L = self.layout
        cev: Any = ev  # a CompiledEvaluator (kernel_ready)
        key = (
            cev.entry.address, cev.kernel.fn, L.nx, L.nu, L.nz, cev.kernel.P.shape,
            d.probe_R.shape, d.x_target.shape,
            tuple(a.tobytes() if isinstance(a, np.ndarray) else a for a in shared),
        )  # fmt: skip
        data = dict(
            rows=cev.entry.address, AUX=cev.flat_aux(aux), P=cev.kernel.P, XT=d.x_target,
            LO=d.lower, UP=d.upper, FLO=d.far_lower, FUP=d.far_upper, D=d.D, CR=d.cost_r,
            H=d.H, R=d.probe_R, Hs=d.Hs, shared=shared,
        )  # fmt: skip
        return BatchSpec(key, data)


def buffer_outcome(out: np.ndarray, L: Layout) -> Outcome:
    """The :class:`~dtcbf.filter.result.Outcome` of a step the first pass decided, read from
    its buffer ``out`` (laid out by ``L``)."""
    v = Verdict(
        z=out[L.zc], feasible=True, g=out[L.g], tol=out[L.tols], grad_norm=out[L.norms],
        bound_excess=out[L.excess], xs=out[L.xs].reshape(L.horizon + 1, 1, L.nx),
        rows_ok=out[L.rows_ok] > 0.5,
    )  # fmt: skip
    _, _, qps, starts = out[L.summary].tolist()
    return Outcome(v, Status.SOLVED, "optimal", int(qps), None, starts=int(starts))
