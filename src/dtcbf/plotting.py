"""Plots of trajectories (needs Matplotlib: ``pip install 'dtcbf[experiments]'``).

The functions build :class:`matplotlib.figure.Figure` objects directly, without pyplot, so
they touch no global state and work on any backend.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .errors import DTCBFError
from .sim.simulation import Trajectory

__all__ = ["new_figure", "plot_states", "plot_inputs"]


def new_figure(
    nrows: int, *, ncols: int = 1, height: float = 2.2, width: float = 7.5
) -> tuple[Any, np.ndarray]:
    """A figure with a column of shared-x axes; returns ``(fig, axes)`` (axes as a flat array)."""
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise DTCBFError("plotting needs matplotlib: pip install 'dtcbf[experiments]'") from exc
    fig = Figure(figsize=(width, height * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=True, squeeze=False)
    return fig, axes.reshape(-1)


def _limits(ax: Any, lo: float | None, hi: float | None) -> None:
    if hi is not None and np.isfinite(hi):
        ax.axhline(hi, color="k", ls="--", lw=1.0, label="upper limit")
    if lo is not None and np.isfinite(lo):
        ax.axhline(lo, color="k", ls="-.", lw=1.0, label="lower limit")


def plot_states(
    traj: Trajectory,
    indices: Sequence[int],
    *,
    labels: Sequence[str] | None = None,
    reference: Callable[[np.ndarray], np.ndarray] | None = None,
    lower: Sequence[float] | None = None,
    upper: Sequence[float] | None = None,
    others: dict[str, Trajectory] | None = None,
    title: str | None = None,
) -> Any:
    """One axis per state index: the trajectory, an optional reference ``r(t) -> (N, len)``
    (red dashed), and the limits (black dashed upper, dash-dotted lower), like Fig. 1."""
    fig, axes = new_figure(len(indices))
    ref = reference(traj.t) if reference is not None else None
    for j, (ax, i) in enumerate(zip(axes, indices)):
        ax.plot(traj.t, traj.x[:, i], color="tab:blue", lw=1.4, label="filtered")
        for name, other in (others or {}).items():
            ax.plot(other.t, other.x[:, i], lw=1.0, alpha=0.7, label=name)
        if ref is not None:
            ax.plot(traj.t, ref[:, j], color="tab:red", ls="--", lw=1.0, label="reference")
        _limits(ax, None if lower is None else lower[j], None if upper is None else upper[j])
        ax.set_ylabel(labels[j] if labels else f"x{i + 1}")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    return fig


def plot_inputs(
    traj: Trajectory,
    *,
    labels: Sequence[str] | None = None,
    lower: Sequence[float] | None = None,
    upper: Sequence[float] | None = None,
    title: str | None = None,
) -> Any:
    """One axis per input: ``u`` (blue), ``u_nom`` (red dashed) and the bounds, like Fig. 2.

    Steps the filter reported infeasible are marked with red crosses.
    """
    nu = traj.u.shape[1]
    fig, axes = new_figure(nu)
    t = traj.t[: traj.steps]
    bad = traj.infeasible_steps
    for i, ax in enumerate(axes):
        ax.plot(t, traj.u[:, i], color="tab:blue", lw=1.2, label="u")
        ax.plot(t, traj.u_nom[:, i], color="tab:red", ls="--", lw=0.9, label="u_nom")
        if bad.size:
            ax.plot(t[bad], traj.u[bad, i], "x", color="crimson", ms=4, label="infeasible step")
        _limits(ax, None if lower is None else lower[i], None if upper is None else upper[i])
        ax.set_ylabel(labels[i] if labels else f"u{i + 1}")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncol=4)
    axes[-1].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    return fig
