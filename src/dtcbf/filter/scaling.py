"""The scale of an input the user gave none for, read off the rows at the filter's first step.

A filter's scaling ``D`` (its scaled unit per variable: the probes' stencil width, the
tangent's step, the search's reach and the tolerance ``tol * ||grad g||`` are all in it) is
``input_scale`` when given, else half the range of a two-sided box. An unbounded or
one-sided input without ``input_scale`` has no such unit; ``1`` is right only when the
input's real scale is about one. The rows themselves say more: moved along the input by
``10^e`` for ``e`` in ``DECADES``, a row is *linear at* ``10^e`` when its two one-sided
changes agree to ``LINEAR_TO`` and its central slope agrees to ``LINEAR_TO`` with the slope
one decade below; its *linear range* is the run of such decades from the smallest at which
some row responds beyond rounding. The input's scale is the top of that run: the largest
move over which every row that responds is still its tangent (``tanh(u / 1e-8)``: 1e-9,
``tanh(u / 1e8)``: 1e7). Where the rows are affine along the input at every decade tried,
or the run is empty (a kink at the point itself), or nothing responds, the scale stays 1.

The scale is read once, at the filter's first step (or :meth:`SafetyFilter.prepare`), and
kept from then on: it does not follow the state or the nominal input (a tolerance that grew
with the nominal input would be no tolerance). ``input_scale`` fixes it instead.
"""

from __future__ import annotations

import numpy as np

from ..engines.protocol import Evaluator
from .problem import StepContext

__all__ = ["DECADES", "LINEAR_TO", "needs_scale", "inferred_scales"]

DECADES = np.arange(-12, 13)  # the moves 10^e tried along an input
LINEAR_TO = 0.1  # relative agreement of one-sided changes and of slopes one decade apart
RESPONDS = 1e-9  # a change beyond this fraction of the row's magnitude is not rounding


def needs_scale(lower: np.ndarray, upper: np.ndarray, given: bool) -> np.ndarray:
    """Per input, whether its scale is to be read off the rows: no ``input_scale`` was
    ``given`` and a box does not confine it on both sides."""
    boxed = np.isfinite(lower) & np.isfinite(upper) & (upper > lower)
    return ~boxed & (not given)


def inferred_scales(
    ctx: StepContext, ev: Evaluator, which: np.ndarray, D: np.ndarray
) -> np.ndarray:
    """``D`` with the inputs in ``which`` (a mask over ``z``) given the scale their rows show
    at the step ``ctx`` (module docstring); one evaluation of the rows at ``2 len(DECADES)``
    points per such input."""
    D = D.copy()
    idx = np.flatnonzero(which)
    if idx.size == 0:
        return D
    z0 = ctx.z0
    steps = 10.0 ** DECADES.astype(float)
    n = steps.size
    Z = np.repeat(z0[None, :], 1 + 2 * n * idx.size, axis=0)
    for j, i in enumerate(idx):
        base = 1 + 2 * n * j
        Z[base : base + n, i] += steps
        Z[base + n : base + 2 * n, i] -= steps
    with np.errstate(all="ignore"):
        G = ev.rows(ctx, Z)
        g0 = G[0]
        for j, i in enumerate(idx):
            base = 1 + 2 * n * j
            D[i] = _top_of_linear_range(g0, G[base : base + n], G[base + n : base + 2 * n], steps)
    return D


def _top_of_linear_range(
    g0: np.ndarray, up: np.ndarray, down: np.ndarray, steps: np.ndarray
) -> float:
    """The scale of one input from its rows ``up`` / ``down`` ``(decades, rows)`` at
    ``z0 +- steps``, ``g0`` at ``z0`` (module docstring); 1 where it shows none."""
    a, b = up - g0[None, :], g0[None, :] - down  # the one-sided changes
    mag = np.abs(g0)[None, :] + np.abs(up) + np.abs(down)
    finite = np.isfinite(a) & np.isfinite(b)
    responds = finite & (np.abs(a) + np.abs(b) > RESPONDS * mag)
    slope = (a + b) / (2.0 * steps[:, None])
    agree = np.abs(a - b) <= LINEAR_TO * (np.abs(a) + np.abs(b))
    below = np.vstack([np.full((1, slope.shape[1]), np.nan), slope[:-1]])
    responded_below = np.vstack([np.zeros((1, slope.shape[1]), bool), responds[:-1]])
    steady = ~responded_below | (
        np.abs(slope - below) <= LINEAR_TO * np.maximum(np.abs(slope), np.abs(below))
    )
    linear = finite & (~responds | (agree & steady))  # (decades, rows)
    any_response = responds.any(axis=1)
    first = np.flatnonzero(any_response)
    if first.size == 0:
        return 1.0
    top = None
    for e in range(int(first[0]), steps.size):
        if not linear[e].all():
            break
        top = e
    if top is None or top == steps.size - 1:
        return 1.0  # a kink at z0 itself, or affine at every decade tried
    return float(steps[top])
