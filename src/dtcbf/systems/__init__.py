"""Discrete-time systems ``x_{k+1} = f(x_k, u_k, k)``; the shipped robot models are in
:mod:`dtcbf.models`."""

from __future__ import annotations

from .._lazy import lazy_exports

TYPE_CHECKING = False

if TYPE_CHECKING:  # pragma: no cover
    from .discrete import DiscreteSystem, LinearSystem

__getattr__, __dir__ = lazy_exports(__name__, __file__)
