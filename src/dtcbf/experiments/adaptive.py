"""Sec. V-E (Figs. 3-4): adaptive DT-CBF vs fixed gains under tightened torque bounds.

Only ``h1 = 3pi/5 - q1``; ``u1 in [u1_min, 400]`` with ``u1_min in {-400, -300, -200}``;
``u2, u3`` bounds as in Sec. V-C. Fixed gains ``(gamma1, gamma2) = (0.8, 0.05)`` solve
problem (19); the adaptive runs solve problem (31) (see :mod:`dtcbf.constraints.adaptive`). The readings of
the paper's ambiguous points (SPEC.md §2) are the defaults, each a field of :class:`Config`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from math import exp, isfinite
from pathlib import Path

from ..constraints.adaptive import AdaptiveCBF, GainCLF
from ..constraints.cbf import HighOrderCBF
from ..errors import ConfigError
from ..filter.safety_filter import SafetyFilter
from ..plotting import new_figure
from ..sim.simulation import Trajectory
from .arm import ArmSetup, build_system, initial_state, limit_barrier, pd_nominal, reference
from .common import Claim, ExperimentOutput, RunSpec, execute, save_figure

NAME = "adaptive"
DESCRIPTION = "Sec. V-E (Figs. 3-4): adaptive DT-CBF vs fixed gains as u1_min tightens"

P1_READINGS = {"1e-8": 1e-8, "exp(-8)": exp(-8)}


@dataclass(frozen=True)
class Config:
    arm: ArmSetup = field(default_factory=ArmSetup)
    u1_max: float = 400.0  # [N m]
    u1_mins: tuple[float, ...] = field(
        default=(-400.0, -300.0, -200.0), metadata={"any_length": True}
    )  # [N m]
    fixed_gammas: tuple[float, float] = (0.8, 0.05)
    gamma1_star: float = 0.8  # also gamma1(0)
    gamma2_star: float = 0.05
    gamma_min: float = 1e-3
    gamma_max: float = 1.0 - 1e-3
    gamma2_bounds: tuple[float, float] = (1e-6, 1.0 - 1e-6)
    betas: tuple[float, float] = (0.2, 0.5)
    c3: float = 1.0
    clf_rate: str = "literal"  # (31d) c3 gamma1^2 ("literal") or c3 V ("value")
    p1_reading: str = "1e-8"  # the paper's "P1 = e^-8": "1e-8" or "exp(-8)"
    P2: float = 1.0
    P3: float = 1.0
    P4: float = 1.0

    def __post_init__(self) -> None:
        if self.p1_reading not in P1_READINGS:
            raise ConfigError(
                f"p1_reading = {self.p1_reading!r}; choose one of {', '.join(P1_READINGS)}"
            )
        if not _finite_number(self.u1_max):
            raise ConfigError(f"u1_max = {self.u1_max!r}; it must be a finite number (e.g. 400)")
        if len(self.u1_mins) == 0:
            raise ConfigError(
                "u1_mins = []; give at least one lower torque bound, e.g. --set u1_mins=[-400]"
            )
        for i, u in enumerate(self.u1_mins):
            if not _finite_number(u) or not u < self.u1_max:
                raise ConfigError(
                    f"u1_mins[{i}] = {u!r}; each u1_min must be a finite number below "
                    f"u1_max = {self.u1_max!r}"
                )
        labels = Counter(run_label(u) for u in self.u1_mins)
        dup = {lab for lab, n in labels.items() if n > 1}
        if dup:
            same = [f"{u!r}" for u in self.u1_mins if run_label(u) in dup]
            raise ConfigError(
                f"u1_mins = {list(self.u1_mins)!r}: {', '.join(same)} give the same run name "
                f"({', '.join(f'fixed-{lab}' for lab in sorted(dup))}); runs are named by "
                "|u1_min| rounded to N m, so give values that differ after rounding"
            )

    @property
    def P1(self) -> float:
        return P1_READINGS[self.p1_reading]


def _bounds(cfg: Config, u1_min: float) -> tuple[list[float], list[float]]:
    a = cfg.arm
    return [u1_min, a.u_min[1], a.u_min[2]], [cfg.u1_max, a.u_max[1], a.u_max[2]]


def make_fixed(cfg: Config, system, u1_min: float) -> SafetyFilter:
    lo, hi = _bounds(cfg, u1_min)
    cbf = HighOrderCBF(limit_barrier("h1", cfg.arm), gammas=cfg.fixed_gammas)
    return SafetyFilter(system, [cbf], u_min=lo, u_max=hi)


def make_adaptive(cfg: Config, system, u1_min: float) -> SafetyFilter:
    lo, hi = _bounds(cfg, u1_min)
    cbf = AdaptiveCBF(
        limit_barrier("h1", cfg.arm),
        2,
        gamma0=cfg.gamma1_star,
        gamma_m_target=cfg.gamma2_star,
        gamma_min=cfg.gamma_min,
        gamma_max=cfg.gamma_max,
        gamma_m_bounds=cfg.gamma2_bounds,
        betas=cfg.betas,
        clf=GainCLF(targets=cfg.gamma1_star, c3=cfg.c3, weight=cfg.P3, rate=cfg.clf_rate),
        v_weight=cfg.P2,
        gamma_m_weight=cfg.P4,
    )
    return SafetyFilter(system, [cbf], u_min=lo, u_max=hi, input_weight=cfg.P1)


def _finite_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and isfinite(v)


def run_label(u1_min: float) -> str:
    """The run-name suffix of a lower bound: ``-400.0`` -> ``"400"`` (the runs are
    ``fixed-<label>`` and ``adaptive-<label>``; the feasibility maps select them by it)."""
    return f"{abs(int(round(u1_min)))}"


def _first_diagnosis(tr: Trajectory) -> str:
    bad = tr.infeasible_steps
    return f"k = {int(bad[0])}: {tr.diagnosis[bad[0]]}" if bad.size else "none"


def run_specs(cfg: Config) -> list[RunSpec]:
    """The experiment's closed-loop runs for ``cfg`` (what ``reproduce`` and ``sweep`` run):
    fixed and adaptive gains for each ``u1_min``."""
    a = cfg.arm
    system = build_system(a)
    x0, nominal = initial_state(), pd_nominal(a)
    specs = []
    for kind, make in (("fixed", make_fixed), ("adaptive", make_adaptive)):
        for u1 in cfg.u1_mins:
            lo, hi = _bounds(cfg, u1)
            specs.append(
                RunSpec(
                    f"{kind}-{run_label(u1)}",
                    system,
                    make(cfg, system, u1),
                    x0,
                    a.steps,
                    nominal,
                    u_min=lo,
                    u_max=hi,
                    adaptive=kind == "adaptive",
                )  # fmt: skip
            )
    return specs


def run(out: Path, *, config: Config | None = None, fmt: str = "png") -> ExperimentOutput:
    cfg = config or Config()
    specs = run_specs(cfg)

    def conclude(trajs: dict[str, Trajectory], out_dir: Path):
        fixed = {u: trajs[f"fixed-{run_label(u)}"] for u in cfg.u1_mins}
        adapt = {u: trajs[f"adaptive-{run_label(u)}"] for u in cfg.u1_mins}
        u400 = min(cfg.u1_mins)
        f400 = fixed[u400]
        claims = [
            Claim(
                2,
                f"V-E: the fixed-gain DT-CBF becomes infeasible at some step for u1_min = {u400:g} N m.",
                bool(f400.infeasible_steps.size > 0),
                "; ".join(
                    f"fixed u1_min={u:g}: {tr.infeasible_steps.size} infeasible steps"
                    + (
                        f" (first k = {int(tr.infeasible_steps[0])})"
                        if tr.infeasible_steps.size
                        else ""
                    )
                    for u, tr in fixed.items()
                )
                + f". First diagnosis at u1_min={u400:g}: {_first_diagnosis(f400)}",
            ),
            Claim(
                3,
                "V-E: the adaptive DT-CBF stays feasible at every step for u1_min = "
                + ", ".join(f"{u:g}" for u in cfg.u1_mins)
                + " N m.",
                bool(all(tr.feasible.all() for tr in adapt.values())),
                "; ".join(
                    f"adaptive u1_min={u:g}: {tr.infeasible_steps.size} infeasible steps, "
                    f"min h1 = {tr.barriers['h1'].min():.3g}, first infeasible: {_first_diagnosis(tr)}"
                    for u, tr in adapt.items()
                ),
            ),
        ]
        files = [_fig3(cfg, fixed, adapt, out_dir / f"fig3_q1_u1.{fmt}")]
        files.append(_fig4(cfg, adapt, out_dir / f"fig4_gains.{fmt}"))
        return claims, files

    return execute(NAME, cfg, specs, Path(out), conclude)


_COLOURS = ("tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _colour(i: int) -> str:
    return _COLOURS[i % len(_COLOURS)]


def _fig3(cfg: Config, fixed: dict, adapt: dict, path: Path) -> Path:
    """q1 and u1 of every run: one colour per u1_min, adaptive solid, fixed gains dashed up to
    (and marked X at) their first infeasible step."""
    fig, axes = new_figure(2, height=3.0)
    any_tr = next(iter(adapt.values()))
    colour = {u: _colour(i) for i, u in enumerate(cfg.u1_mins)}  # shared by fixed and adaptive
    axes[0].plot(any_tr.t, reference(any_tr.t)[:, 0], color="tab:red", ls="--", lw=1.0, label="r1")
    axes[0].axhline(cfg.arm.q_max[0], color="k", ls="--", lw=1.0, label="q1_max")
    for u, tr in adapt.items():
        c, label = colour[u], f"adaptive, u1_min={u:g}"
        axes[0].plot(tr.t, tr.x[:, 0], color=c, lw=1.3, label=label)
        axes[1].plot(tr.t[: tr.steps], tr.u[:, 0], color=c, lw=1.2, label=label)
        axes[1].axhline(u, color=c, ls="-.", lw=0.9)
    for u, tr in fixed.items():
        c, label = colour[u], f"fixed, u1_min={u:g}"
        bad = tr.infeasible_steps
        end = int(bad[0]) + 1 if bad.size else tr.steps
        axes[0].plot(tr.t[: end + 1], tr.x[: end + 1, 0], color=c, ls="--", lw=1.0, label=label)
        axes[1].plot(tr.t[:end], tr.u[:end, 0], color=c, ls="--", lw=1.0, label=label)
        if bad.size:
            k = int(bad[0])
            axes[0].plot(tr.t[k], tr.x[k, 0], "X", color=c, ms=8, mec="k")
            axes[1].plot(tr.t[k], tr.u[k, 0], "X", color=c, ms=8, mec="k")
            axes[1].annotate(f"fixed, {u:g}: infeasible k={k}", (tr.t[k], tr.u[k, 0]), fontsize=7)
    axes[1].plot(
        any_tr.t[: any_tr.steps],
        any_tr.u_nom[:, 0],
        color="tab:red",
        ls="--",
        lw=0.9,
        label="u_nom",
    )
    axes[1].axhline(cfg.u1_max, color="k", ls="--", lw=1.0, label="u1_max")
    lo = min(cfg.u1_mins)
    axes[1].set_ylim(lo - 0.5 * (cfg.u1_max - lo), cfg.u1_max + 0.5 * (cfg.u1_max - lo))
    axes[0].set_ylabel("q1 [rad]")
    axes[1].set_ylabel("u1 [N m] (u_nom clipped to view)")
    axes[1].set_xlabel("t [s]")
    axes[0].set_title("fixed gains (dashed) end at their first infeasible step (X)", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="lower left", ncol=2)
    fig.suptitle("Fig. 3: joint 1 with adaptive vs fixed-gain DT-CBF (stand-in arm)")
    return save_figure(fig, path)


def _fig4(cfg: Config, adapt: dict, path: Path) -> Path:
    fig, axes = new_figure(3)
    for i, (u, tr) in enumerate(adapt.items()):
        c = _colour(i)
        t = tr.t[: tr.steps]
        axes[0].plot(t, tr.values["gamma1[h1]"], color=c, label=f"u1_min={u:g}")
        axes[1].plot(t, tr.extras["gamma2[h1]"], color=c)
        axes[2].plot(t, tr.extras["v1[h1]"], color=c)
    axes[0].axhline(cfg.gamma1_star, color="k", ls="--", lw=1.0, label="gamma1*")
    axes[1].axhline(cfg.gamma2_star, color="k", ls="--", lw=1.0, label="gamma2*")
    axes[0].set_ylabel("gamma1")
    axes[1].set_ylabel("gamma2")
    axes[2].set_ylabel("v")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    fig.suptitle("Fig. 4: adaptive gains and virtual input (stand-in arm)")
    return save_figure(fig, path)
