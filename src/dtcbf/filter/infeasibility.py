"""What a step returns when no input satisfying every hard row was found, and why.

* :func:`least_violation`: among the candidates the step evaluated (the clipped nominal, the
  end points of the search, and the minimiser of the largest linearised violation), the one
  with the smallest largest violation of the barrier rows, with the rows that must stay hard
  (gain limits, relaxed CLFs) held and no barrier row worse than at the clipped nominal.
* :func:`diagnose`: which rows conflict with the bounds, each on its own; for an affine row
  the statement is exact, for a nonlinear one it reports the best value *found*.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .problem import row_norms
from .verify import Verdict

__all__ = ["least_violation", "diagnose", "describe", "best_over_box"]


def least_violation(
    candidates: Sequence[Verdict],
    nominal: Verdict,
    soft: np.ndarray,
    row_scale: np.ndarray,
    priority: np.ndarray | None = None,
    levels: Sequence[int] = (0,),
    *,
    capped: np.ndarray | None = None,
    tol: float = 0.0,
) -> Verdict:
    """The candidate to return under the ``"least-violation"`` policy (module docstring).

    The score is the largest violation of a soft row divided by its ``row_scale`` (the
    quantity the result reports as ``violation`` is the same maximum, in each row's units);
    with ``priority`` (per row) and ``levels`` (the priorities present, highest first), one
    score per level, compared lexicographically. A row within its tolerance counts as held,
    and scores within ``tol`` (relative) of each other as equal (the next level decides).
    ``capped``: the rows to keep no worse than at the nominal (by more than the tolerances)
    -- the rows the least-violation point kept so; default: the highest level. At each
    level, a candidate that keeps its capped rows so comes first, then the smaller score: a
    lower level's limit never outweighs a better higher level.
    """
    prio = np.zeros(soft.shape, dtype=np.int64) if priority is None else priority
    groups = [soft & (prio == p) for p in levels] if len(levels) > 1 else [soft]
    keep = groups[0] if capped is None else (capped & soft)
    nom_viol = np.where(nominal.rows_ok, 0.0, np.maximum(0.0, -nominal.g))
    best, best_key = nominal, None
    for c in [nominal, *candidates]:
        if not np.isfinite(c.g).all():
            continue
        viol = np.where(c.rows_ok, 0.0, np.maximum(0.0, -c.g))  # within tolerance: held
        worse = keep & (viol > nom_viol + c.tol + tol * row_scale)
        rel = viol / row_scale
        key = (
            bool(not np.all(c.rows_ok[~soft])),
            [(bool(worse[g].any()), float(np.max(rel[g], initial=0.0))) for g in groups],
            float(np.sum(rel[soft])),
        )
        if best_key is None or _before(key, best_key, tol):
            best, best_key = c, key
    return best


def _before(a, b, tol: float) -> bool:  # type: ignore[no-untyped-def]
    """Whether key ``a`` comes strictly before ``b``: hard rows held first, then per level its
    capped rows no worse than at the nominal and its score, then the total, the scores
    compared to the relative ``tol`` (closer is a tie)."""
    if a[0] != b[0]:
        return not a[0]
    for (broke_a, x), (broke_b, y) in [*zip(a[1], b[1]), ((False, a[2]), (False, b[2]))]:
        if broke_a != broke_b:
            return not broke_a
        gap = tol * (1.0 + max(x, y))
        if x < y - gap:
            return True
        if x > y + gap:
            return False
    return False


def best_over_box(
    g0: np.ndarray, J: np.ndarray, z0: np.ndarray, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    """Per row, the largest value of the linear model ``g0 + J (z - z0)`` over the box
    (interval arithmetic; a variable a row does not read contributes 0, even when unbounded)."""
    with np.errstate(invalid="ignore", over="ignore"):
        c = g0 - J @ z0
        return c + np.sum(np.where(J > 0, J * upper, np.where(J < 0, J * lower, 0.0)), axis=1)


def describe(
    v: Verdict,
    row_names: Sequence[str],
    var_names: Sequence[str],
    lower,  # type: ignore[no-untyped-def]
    upper,
    stated: dict[str, float] | None = None,
) -> str:
    """Violated rows and variables at their bounds at the verdict's point.

    ``stated``: numbers the text before this one already gave (a row's best value, ``u1_max``):
    a quantity equal to one of them is referred to, not printed again (one number per
    quantity).
    """
    z = v.z
    said = stated or {}

    def same(name: str, value: float) -> bool:
        prior = said.get(name)
        return prior is not None and abs(prior - value) <= 1e-9 * max(abs(prior), abs(value))

    bad = [
        f"{row_names[int(j)]} at that value" if same(row_names[int(j)], float(v.g[j]))
        else f"{row_names[int(j)]} = {v.g[j]:.6g}"
        for j in np.flatnonzero(~v.rows_ok)
    ]  # fmt: skip
    at, valued = [], False  # valued: a bound given by its value ("u1 = max (6)")
    for i, n in enumerate(var_names):
        if z[i] <= lower[i] or z[i] >= upper[i]:
            side = "min" if z[i] <= lower[i] else "max"
            if same(f"{n}_{side}", float(lower[i] if side == "min" else upper[i])):
                at.append(f"{n} at {side}")
            else:
                at.append(f"{n} = {side} ({z[i]:.6g})")
                valued = True
    out = ", ".join(bad) if bad else "no row violated"
    if at:
        out += f", with {', '.join(at)}" + (" at their bounds" if valued else "")
    return out


def diagnose(
    g0: np.ndarray,
    J: np.ndarray,
    z0: np.ndarray,
    affine: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    D: np.ndarray,
    tol: float,
    nu: int,
    row_names: Sequence[str],
    evaluated: Sequence[Verdict],
    soft: np.ndarray,
    constant_proven: bool = True,
    stated: dict[str, float] | None = None,
) -> str:
    """Which rows conflict with the bounds, each on its own and how far.

    ``g0``, ``J``: the rows and their Jacobian at ``z0`` (exact for the ``affine`` rows);
    ``evaluated``: the candidates checked, for the best value found of nonlinear rows;
    ``soft``: the rows that may be violated (a nonlinear hard row, such as a relaxed CLF, is
    satisfiable by its own variables and not reported); ``constant_proven``: whether a row
    without gradient was shown constant along every unbounded variable too; ``stated``
    (filled when given): the numbers the text gives, by quantity (``psi1[h]``, ``u1_max``).
    """
    said = {} if stated is None else stated
    c = g0 - J @ z0
    best_rows = best_over_box(g0, J, z0, lower, upper)
    parts = []
    for j, name in enumerate(row_names):
        if not affine[j]:
            if not soft[j]:
                continue
            vals = [v.g[j] for v in evaluated if np.isfinite(v.g[j])]
            if vals and max(vals) < 0 and all(not v.rows_ok[j] for v in evaluated):
                k = int(np.argmax(vals))
                said[name] = float(vals[k])
                parts.append(
                    f"{name} is nonlinear and stayed violated at every input tried: its best "
                    f"value found is {vals[k]:.6g} at u = {np.array2string(evaluated[k].z[:nu], precision=6)}"
                )
            continue
        a = J[j]
        scaled = np.abs(a * D)
        if not np.any(scaled > 0):
            if g0[j] < 0 and constant_proven:
                parts.append(
                    f"{name} = {g0[j]:.6g} < 0 does not depend on the decision variables "
                    "(checked along the axes and in random directions)"
                )
            elif g0[j] < 0:
                parts.append(
                    f"{name} = {g0[j]:.6g} < 0 does not change within one scaled unit of the "
                    "nominal, but was not shown constant along the unbounded inputs (pass "
                    "input_scale of the size the inputs need)"
                )
            continue
        best = best_rows[j]
        if not np.isfinite(best) or best >= -tol * row_norms((a * D)[None, :])[0]:
            continue
        nzc = np.flatnonzero(scaled > 1e-9 * np.max(scaled))
        if nzc.size == 1 and nzc[0] < nu:
            i = int(nzc[0])
            need = -c[j] / a[i]
            rel, bound, bname = (">=", upper[i], "max") if a[i] > 0 else ("<=", lower[i], "min")
            said[f"u{i + 1}_{bname}"] = float(bound)
            parts.append(
                f"{name} needs u{i + 1} {rel} {need:.6g} but u{i + 1}_{bname} = {bound:.6g}"
            )
        else:
            parts.append(
                f"{name} cannot be satisfied within the bounds: its best value there is "
                f"{best:.6g} < 0"
            )
    if not parts:
        limits = _row_limits(c, J, affine, soft, lower, upper, D, nu, row_names)
        parts.append(
            "no row alone is unsatisfiable within the bounds: they conflict jointly"
            + (f" ({'; '.join(limits)})" if limits else "")
        )
    return "; ".join(parts)


def _row_limits(c, J, affine, soft, lower, upper, D, nu, row_names) -> list[str]:  # type: ignore[no-untyped-def]
    """Each affine row's own limit on the inputs, for the rows that cut into the box (their
    smallest value over it is negative): ``hi1 needs u1 <= -1.76`` for a row of one input,
    its half-space ``0.5 u1 + 2 u2 >= 1`` for a row of several."""
    out = []
    with np.errstate(invalid="ignore", over="ignore"):
        worst = c + np.sum(np.where(J > 0, J * lower, np.where(J < 0, J * upper, 0.0)), axis=1)
    for j, name in enumerate(row_names):
        if not (affine[j] and soft[j]) or not worst[j] < 0:
            continue
        a = J[j]
        scaled = np.abs(a * D)
        if not np.any(scaled[:nu] > 0) or np.any(scaled[nu:] > 1e-9 * np.max(scaled)):
            continue  # no input in it, or an extra variable of its block
        nzc = [i for i in range(nu) if scaled[i] > 1e-9 * np.max(scaled)]
        if len(nzc) == 1:
            i = nzc[0]
            rel = ">=" if a[i] > 0 else "<="
            out.append(f"{name} needs u{i + 1} {rel} {-c[j] / a[i]:.6g}")
        else:
            terms = " + ".join(f"{a[i]:.6g} u{i + 1}" for i in nzc).replace("+ -", "- ")
            out.append(f"{name} needs {terms} >= {-c[j]:.6g}")
    return out
