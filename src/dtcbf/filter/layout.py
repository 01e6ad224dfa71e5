"""The layout of a filter's problem, computed once: where each block's extras sit in
``z = (u, extras of block 0, extras of block 1, ...)``, where its rows sit in ``g``, and what
the rows and extras declare (names, which rows may give way, slacks, priorities, bounds)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..constraints.blocks import ConstraintBlock

__all__ = ["ProblemLayout"]


@dataclass(frozen=True)
class ProblemLayout:
    """The layout of ``z`` and of the rows for a system's sizes and a list of blocks.

    Attributes:
        nu, nx: the input's and the state's sizes.
        nz, n_rows: the sizes of ``z`` and of the rows.
        horizon: the longest prediction any block reads.
        extra_slices, row_slices: per block, its extras in ``z`` and its rows in ``g``.
        var_names, row_names: ``u1..unu`` then every block's extras; every block's rows.
        soft: per row, whether the least-violation policy may violate it.
        slack_pairs: ``(row, entry of z)`` of the rows that a unit slack satisfies, ``(n, 2)``
            int64 (as the compiled first pass reads them).
        priority: per row, its priority; levels: the priorities of the soft rows, highest
            first.
        delta_idx: the entries of ``z`` that are CLF slacks (``delta...``).
        stateful: the blocks whose auxiliary state moves between steps (adaptive gains).
        extra_lower, extra_upper, extra_weight, extra_target, extra_scale: the extras'
            bounds, cost weights and targets, and scales, concatenated over the blocks.
    """

    nu: int
    nx: int
    nz: int
    n_rows: int
    horizon: int
    extra_slices: tuple[slice, ...]
    row_slices: tuple[slice, ...]
    var_names: tuple[str, ...]
    row_names: tuple[str, ...]
    soft: np.ndarray
    slack_pairs: np.ndarray
    priority: np.ndarray
    levels: tuple[int, ...]
    delta_idx: np.ndarray
    stateful: tuple[int, ...]
    extra_lower: np.ndarray
    extra_upper: np.ndarray
    extra_weight: np.ndarray
    extra_target: np.ndarray
    extra_scale: np.ndarray

    @classmethod
    def of(cls, system: Any, blocks: Sequence[ConstraintBlock]) -> ProblemLayout:
        """The layout of ``blocks`` on ``system`` (its ``nx``, ``nu``)."""
        nu = int(system.nu)
        extra_slices, row_slices, pairs = [], [], []
        e, r = nu, 0
        for b in blocks:
            n_rows = len(b.row_names)
            extra_slices.append(slice(e, e + b.n_extra))
            row_slices.append(slice(r, r + n_rows))
            pairs += [(r + j, e + i) for j, i in b.slack_rows]
            e, r = e + b.n_extra, r + n_rows
        specs = [b.extra_spec() for b in blocks]

        def cat(key: str) -> np.ndarray:
            return np.concatenate([s[key] for s in specs]) if specs else np.zeros(0)

        var_names = tuple(
            [f"u{i + 1}" for i in range(nu)] + [n for b in blocks for n in b.extra_names]
        )
        soft = np.array([f for b in blocks for f in b.soft_rows], dtype=bool)
        priority = np.array([p for b in blocks for p in b.row_priorities], dtype=np.int64).reshape(
            -1
        )
        stateful = tuple(
            i for i, b in enumerate(blocks)
            if type(b).next_aux is not ConstraintBlock.next_aux or hasattr(b, "project_aux")
        )  # fmt: skip
        return cls(
            nu=nu, nx=int(system.nx), nz=e, n_rows=r,
            horizon=max([b.horizon for b in blocks], default=0),
            extra_slices=tuple(extra_slices), row_slices=tuple(row_slices), var_names=var_names,
            row_names=tuple(n for b in blocks for n in b.row_names), soft=soft,
            slack_pairs=np.array(pairs, dtype=np.int64).reshape(-1, 2), priority=priority,
            # the priorities of the rows that may give way, highest first (one level: no order)
            levels=tuple(sorted({int(p) for p in priority[soft]}, reverse=True)),
            delta_idx=np.array(
                [i for i, n in enumerate(var_names) if n.startswith("delta")], dtype=np.intp
            ),
            stateful=stateful, extra_lower=cat("lower"), extra_upper=cat("upper"),
            extra_weight=cat("weight"), extra_target=cat("target"), extra_scale=cat("scale"),
        )  # fmt: skip

    @property
    def extra_names(self) -> tuple[str, ...]:
        """The names of the extras (``z`` after ``u``)."""
        return self.var_names[self.nu :]
