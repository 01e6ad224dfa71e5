"""A filter's arguments, checked once: :func:`filter_config` turns what a user passes to
:class:`~dtcbf.filter.SafetyFilter` into a :class:`FilterConfig` or raises an error naming the
argument, the bad value and the fix."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..constraints.blocks import ConstraintBlock
from ..engines.select import check_engine, default_engine
from ..errors import ValidationError, as_flag, as_vector
from ..options import FilterOptions
from ..systems.discrete import DiscreteSystem

__all__ = [
    "POLICIES",
    "FilterConfig",
    "filter_config",
    "input_scales",
    "step_index",
    "as_blocks",
]

POLICIES = ("least-violation", "raise", "nominal-clipped")


@dataclass(frozen=True)
class FilterConfig:
    """The checked arguments of a filter (see :class:`~dtcbf.filter.SafetyFilter`)."""

    blocks: tuple[ConstraintBlock, ...]
    u_min: np.ndarray
    u_max: np.ndarray
    input_weight: float
    policy: str
    tol: float
    max_iter: int
    input_scale: np.ndarray | None
    check_relative_degree: bool
    options: FilterOptions
    engine: str


def step_index(k: Any) -> int:
    """``k`` as an int: an integer (or an integral float), finite."""
    if isinstance(k, (bool, np.bool_)):
        raise ValidationError(f"k = {k!r}; the time step must be an integer, e.g. k=0")
    if isinstance(k, (int, np.integer)):
        return int(k)
    try:
        kf = float(k)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"k = {k!r}; the time step must be an integer, e.g. k=0") from exc
    if not np.isfinite(kf) or kf != int(kf):
        raise ValidationError(f"k = {k!r}; the time step must be an integer, e.g. k=0")
    return int(kf)


def _number(value: Any, name: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name} must be a number, got {value!r}") from exc


def _positive(value: Any, name: str) -> float:
    v = _number(value, name)
    if not np.isfinite(v) or v <= 0:
        raise ValidationError(f"{name} = {value!r}; it must be a finite number > 0")
    return v


def as_blocks(value: Any, label: str) -> list[ConstraintBlock]:
    """One block or an iterable of blocks, checked, as a list (``label`` names the argument)."""
    if isinstance(value, ConstraintBlock):
        items = [value]
    else:
        try:
            items = list(value)
        except TypeError:  # named below instead of list() raising a bare TypeError
            items = [value]
    for i, b in enumerate(items):
        if not isinstance(b, ConstraintBlock):
            raise ValidationError(
                f"{label}[{i}] is {b!r}; expected a HighOrderCBF, AdaptiveCBF or CLF "
                "(wrap a barrier h as HighOrderCBF(Barrier(h), gammas=(...)))"
            )
    return items


def _bounds(u_min: Any, u_max: Any, nu: int) -> tuple[np.ndarray, np.ndarray]:
    lo = as_vector(-np.inf if u_min is None else u_min, "u_min", nu, allow_inf=True)
    hi = as_vector(np.inf if u_max is None else u_max, "u_max", nu, allow_inf=True)
    for label, arr, inf in (("u_min", lo, np.inf), ("u_max", hi, -np.inf)):
        if np.any(arr == inf):
            i = int(np.flatnonzero(arr == inf)[0])
            raise ValidationError(
                f"{label}[{i}] = {arr[i]}; no input satisfies that bound. Use "
                f"{'-inf' if label == 'u_min' else 'inf'} (or omit {label}) for no bound"
            )
    bad = lo > hi
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValidationError(
            f"u_min[{i}] = {lo[i]} exceeds u_max[{i}] = {hi[i]}; "
            "each lower input bound must be <= the upper one"
        )
    return lo, hi


def _solver_numbers(tol: Any, max_iter: Any) -> tuple[float, int]:
    t = _number(tol, "tol")
    if not np.isfinite(t) or t <= 0:
        raise ValidationError(f"tol = {tol!r}; it must be a finite number > 0")
    if not isinstance(max_iter, (int, np.integer)) or isinstance(max_iter, bool) or max_iter < 0:
        raise ValidationError(
            f"max_iter = {max_iter!r}; it must be an integer >= 0 (0 goes straight to SLSQP)"
        )
    return t, int(max_iter)


def _options(options: Any, tol: float, max_iter: int) -> FilterOptions:
    if options is not None and not isinstance(options, FilterOptions):
        raise ValidationError(
            f"options must be a dtcbf.FilterOptions, got {type(options).__name__}"
        )
    base = options if options is not None else FilterOptions()
    return replace(base, tol=tol, max_iter=max_iter)


def filter_config(
    system: Any, cbfs: Any, clf: Any, *, u_min: Any, u_max: Any, input_weight: Any,
    infeasible: Any, tol: Any, input_scale: Any, max_iter: Any, check_relative_degree: Any,
    options: Any, engine: Any,
) -> FilterConfig:  # fmt: skip
    """The checked arguments of :class:`~dtcbf.filter.SafetyFilter` (whose docstring says what
    each means).

    Raises:
        ValidationError: an argument is not what the filter needs (named, with the fix).
    """
    if not isinstance(system, DiscreteSystem):
        raise ValidationError(
            f"system must be a DiscreteSystem (or LinearSystem), got {type(system).__name__}"
        )
    nu = system.nu
    blocks = as_blocks(cbfs, "cbfs") + as_blocks([] if clf is None else clf, "clf")
    for b in blocks:
        b.check_system(system)
    if not blocks and u_min is None and u_max is None:
        raise ValidationError(
            "the filter has no constraint: pass cbfs=[...], clf=..., or input bounds"
        )
    lo, hi = _bounds(u_min, u_max, nu)
    weight = _positive(input_weight, "input_weight")
    if not isinstance(infeasible, str) or infeasible not in POLICIES:
        raise ValidationError(f"infeasible = {infeasible!r}; choose one of {', '.join(POLICIES)}")
    t, iters = _solver_numbers(tol, max_iter)
    scale = None
    if input_scale is not None:
        scale = as_vector(input_scale, "input_scale", nu)
        if (scale <= 0).any():
            raise ValidationError(f"input_scale = {scale}; every entry must be > 0")
    check_rd = as_flag(check_relative_degree, "check_relative_degree")
    return FilterConfig(
        blocks=tuple(blocks), u_min=lo, u_max=hi, input_weight=weight, policy=infeasible, tol=t,
        max_iter=iters, input_scale=scale, check_relative_degree=check_rd,
        options=_options(options, t, iters),
        engine=default_engine() if engine is None else check_engine(engine),
    )  # fmt: skip


def input_scales(config: FilterConfig) -> np.ndarray:
    """The inputs' part of the scaling ``D`` at construction: ``input_scale``, else half the
    bound range where both bounds are finite, else 1 until the first step reads the input's
    scale off the rows (:mod:`dtcbf.filter.scaling`; a scale taken from each ``u_nom`` would
    make the tolerance grow with the nominal input)."""
    if config.input_scale is not None:
        return config.input_scale
    half = 0.5 * (config.u_max - config.u_min)
    return np.where(np.isfinite(half) & (half > 0), half, 1.0)
