"""Adversarial fuzzer of the filter's verdicts on both engines (issue 22, "Limits to meet").

``python benchmarks/fuzz_verdicts.py --steps N --seed S --out F.json`` (``--problems 3,12``:
only those problems, in that order; Ctrl-C or SIGTERM writes the counts so far). Each worst
case in the JSON carries a ``repro`` snippet; ``replay(seed, problem, k)`` re-runs the closed
loop to step ``k`` and returns both engines' results there.

It draws random closed-loop problems from its own seeded generator and runs each for some
steps, solving every step on BOTH engines (``engine="host"`` and ``engine="compiled"``, same
``x``, ``u_nom``, ``k`` and ``aux``), and checks each verdict against an independent
evaluation: the rows are recomputed here from the problem's own step and barrier functions in
``np.longdouble`` (80-bit on x86-64), with the ψ chains (16), the adaptive chains (22)-(23),
the gain limits (31c), the gain CLFs (31d) and the CLF rows (3) written out below, never
through dtcbf.

The problems: maps ``x+ = f(x, u)`` nonlinear in ``u`` (cubic, bilinear, tanh, a rotating
unicycle), with kinks ``np.maximum`` / ``np.abs`` in the step and ``np.minimum`` / ``np.abs``
/ ``sqrt`` in the barrier; relative degree 1-3; time-varying barriers; soft and prioritised
second barriers; adaptive CBFs ``m`` 1-3 (with and without gain CLFs); CLFs and high-order
CLFs; scales 1, 1e+-2, 1e+-4, 1e+-8 of state, input and barrier; boxed, one-sided and
unbounded inputs, with and without ``input_scale``. A problem's numbers are kept in constant
states appended to ``x`` (``x = (d, params)``), so that its functions compile once per
structure: the compiled engine freezes the values a function reads from outside into its
kernel, which would compile every problem anew.

Definitions (the JSON's ``definitions`` repeats them):

* scaled units: the filter's (``D``: ``input_scale``, else the half range of a box, else 1)
  for ``tol * ||grad g||``; for distances of inputs, the problem's natural scale (the half
  range of a box, else the input's scale ``su`` the generator drew), which is what a user's
  "unit" is even when ``input_scale`` was not passed;
* rounding level ``r_j`` of row ``j``: ``64 eps`` (float64) times the magnitude of its terms
  ``T_j = max(|g_j|, 2^m max_i |h(x_(k+i))|, spread_j / eps, |g64_j - g_j| / eps)``, where
  ``spread_j`` is the largest change of the longdouble row under 8 relative perturbations of
  ``eps`` of every entry of ``x`` and ``z`` (the float64 condition of the row) and ``g64``
  the same arithmetic in float64; no second differences, so a kink cannot pass for noise;
* clearly feasible: every hard row ``g_j >= max(100 r_j, 1e-6 ||grad g_j||)`` (gradient in
  natural scaled units): an input 1e-6 units (1000 tol) inside every hard row.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import platform
import signal
import subprocess
import sys
import threading
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import dtcbf

EPS = float(np.finfo(float).eps)
LD = np.longdouble
NDYN, NBAR = 14, 16  # parameters of the step, and of each barrier, stored in the state
SCALES = (1.0, 1.0, 1.0, 1e-2, 1e2, 1e-4, 1e4, 1e-8, 1e8)
# the problems' tanh: NumPy's (its SIMD loop rounds differently from the C library's that
# Numba's compiled tanh calls), or with --libm-tanh the C library's math.tanh on both engines
# (the host engine then calls the functions state by state): the engines' arithmetic is then
# the same bit for bit, and any difference between them is the library's
TANH: Any = np.tanh
FAMILIES = (("chain", 1, 1), ("chain", 1, 2), ("chain", 2, 1), ("chain", 2, 2),
            ("chain", 3, 1), ("chain", 3, 2), ("planar", 1), ("planar", 2), ("unicycle",))  # fmt: skip


# -------------------------------------------------------------------------------------------
# the problems' functions: one object per structure (numbers in the state's tail)
# -------------------------------------------------------------------------------------------
@functools.cache
def chain_step(n: int, nu: int) -> Any:
    """``d_i+ = d_i + dt (d_(i+1) + c sin d_i)``, the last ``+ dt G(u)``: relative degree n."""
    o = n

    def step(x, u, k):
        sx, su, dt = x[o], x[o + 1], x[o + 2]
        u0 = u[0] / su
        u1 = u0
        if nu == 2:
            u1 = u[1] / su
        g = (x[o + 3] * u0 + x[o + 4] * u0 * u0 * u0 + x[o + 5] * u0 * u1
             + x[o + 6] * TANH(x[o + 7] * u1) + x[o + 8] * np.maximum(u0, x[o + 9])
             + x[o + 10] * np.abs(u1 - x[o + 11]))  # fmt: skip
        out = x.copy()
        for i in range(n - 1):
            out[i] = x[i] + sx * dt * (x[i + 1] / sx + x[o + 12] * np.sin(x[i] / sx))
        out[n - 1] = x[n - 1] + sx * dt * (g + x[o + 12] * np.sin(x[n - 1] / sx))
        return out

    return step


@functools.cache
def planar_step(m: int) -> Any:
    """A planar point (``m = 1``) or double integrator (``m = 2``), input map nonlinear."""
    o = 2 * m

    def step(x, u, k):
        sx, su, dt = x[o], x[o + 1], x[o + 2]
        u0, u1 = u[0] / su, u[1] / su
        g0 = (x[o + 3] * u0 + x[o + 4] * u0 * u0 * u0 + x[o + 5] * u0 * u1
              + x[o + 8] * np.maximum(u0, x[o + 9]))  # fmt: skip
        g1 = (x[o + 3] * u1 + x[o + 4] * u1 * u1 * u1 + x[o + 6] * TANH(x[o + 7] * u0)
              + x[o + 10] * np.abs(u1 - x[o + 11]))  # fmt: skip
        out = x.copy()
        if m == 1:
            out[0] = x[0] + sx * dt * g0
            out[1] = x[1] + sx * dt * g1
        else:
            out[0] = x[0] + dt * x[2]
            out[1] = x[1] + dt * x[3]
            out[2] = x[2] + sx * dt * (g0 - x[o + 12] * x[2] / sx)
            out[3] = x[3] + sx * dt * (g1 - x[o + 12] * x[3] / sx)
        return out

    return step


@functools.cache
def unicycle_step() -> Any:
    """``p+ = p + dt v (cos, sin)(th + c dt w)``, ``v`` and ``w`` kinked in ``u``."""
    o = 3

    def step(x, u, k):
        sx, su, dt = x[o], x[o + 1], x[o + 2]
        u0, u1 = u[0] / su, u[1] / su
        v = x[o + 3] * u0 + x[o + 4] * u0 * u0 * u0 + x[o + 8] * np.maximum(u0, x[o + 9])
        w = u1 + x[o + 6] * TANH(x[o + 7] * u1) + x[o + 10] * np.abs(u1 - x[o + 11])
        th = x[2] + x[o + 13] * dt * w
        out = x.copy()
        out[0] = x[0] + sx * dt * v * np.cos(th)
        out[1] = x[1] + sx * dt * v * np.sin(th)
        out[2] = x[2] + dt * w
        return out

    return step


@functools.cache
def barrier_1d(o: int, j: int, tv: bool) -> Any:
    """``sh (w1 (e - c y^3) + w2 tanh(a e) + w3 min(e, b e) + w4 (e - c |y - y0|))``,
    ``e = L - sg y``; time-varying: ``L + A sin(w k)``."""
    b = o + NDYN + NBAR * j

    def core(x, L):
        y = x[b + 15] * x[0] / x[o]
        e = L - y
        return x[b] * (x[b + 1] * (e - x[b + 2] * y * y * y) + x[b + 3] * TANH(x[b + 4] * e)
                       + x[b + 5] * np.minimum(e, x[b + 6] * e)
                       + x[b + 7] * (e - x[b + 8] * np.abs(y - x[b + 9])))  # fmt: skip

    if tv:

        def h_tv(x, k):
            return core(x, x[b + 10] + x[b + 11] * np.sin(x[b + 12] * k))

        return h_tv

    def h(x):
        return core(x, x[b + 10])

    return h


@functools.cache
def barrier_2d(o: int, j: int, tv: bool) -> Any:
    """Disc ``|p - c|^2 - r^2``, distance ``|p - c| - r`` (kink at c), half-plane, quadrant
    ``min(L - p0, L2 - p1)`` (kink on the diagonal), ``tanh`` of the disc; centre moving."""
    b = o + NDYN + NBAR * j

    def core(x, t):
        p0, p1 = x[0] / x[o], x[1] / x[o]
        dx, dy = p0 - x[b + 1] - x[b + 3] * t, p1 - x[b + 2] - x[b + 4] * t
        d2, r = dx * dx + dy * dy, x[b + 5]
        return x[b] * (x[b + 6] * (d2 - r * r) + x[b + 7] * (np.sqrt(d2) - r)
                       + x[b + 8] * (x[b + 11] - x[b + 9] * p0 - x[b + 10] * p1)
                       + x[b + 12] * np.minimum(x[b + 11] - p0, x[b + 13] - p1)
                       + x[b + 14] * TANH(x[b + 15] * (d2 - r * r)))  # fmt: skip

    if tv:

        def h_tv(x, k):
            return core(x, 1.0 * k)

        return h_tv

    def h(x):
        return core(x, 0.0)

    return h


@functools.cache
def lyapunov(nd: int) -> Any:
    """``V(e) = sum_(i < nd) e_i^2`` of the error's dynamic states (physical units)."""

    def V(e):
        v = e[0] * e[0]
        for i in range(1, nd):
            v = v + e[i] * e[i]
        return v

    return V


# -------------------------------------------------------------------------------------------
# the generator
# -------------------------------------------------------------------------------------------
@dataclass
class Problem:
    """One random closed-loop problem: its functions, blocks (as specs), bounds and loop."""

    seed: int
    index: int
    family: tuple
    nd: int
    nu: int
    rd: int
    step: Any
    x0: np.ndarray
    u_nom: np.ndarray  # (steps, nu)
    lo: np.ndarray
    hi: np.ndarray
    su_nat: np.ndarray  # natural scale of each input
    input_scale: np.ndarray | None
    blocks: list[dict] = field(default_factory=list)
    features: list[str] = field(default_factory=list)

    @property
    def nx(self) -> int:
        return self.x0.shape[0]

    def make_filter(self, engine: str) -> dtcbf.SafetyFilter:
        system = dtcbf.DiscreteSystem(self.step, nx=self.nx, nu=self.nu, name=str(self.family))
        cbfs, clfs = [], []
        for s in self.blocks:
            if s["type"] in ("cbf", "acbf"):
                bar = dtcbf.Barrier(s["h"], name=s["name"])
                if s["type"] == "cbf":
                    cbfs.append(dtcbf.HighOrderCBF(bar, gammas=s["gammas"], soft=s["soft"],
                                                   priority=s["priority"]))  # fmt: skip
                else:
                    clf = dtcbf.GainCLF(**s["clf"]) if s["clf"] else None
                    cbfs.append(dtcbf.AdaptiveCBF(bar, s["m"], clf=clf, priority=s["priority"],
                                                  **s["kw"]))  # fmt: skip
            elif s["type"] == "clf":
                clfs.append(dtcbf.CLF(s["V"], c3=s["c3"], weight=s["weight"], rate=s["rate"],
                                      goal=s["goal"], name=s["name"]))  # fmt: skip
            else:
                clfs.append(dtcbf.HighOrderCLF(s["V"], s["gammas"], weight=s["weight"],
                                               goal=s["goal"], name=s["name"]))  # fmt: skip
        return dtcbf.SafetyFilter(
            system, cbfs, clf=clfs or None, u_min=self.lo, u_max=self.hi,
            input_scale=self.input_scale, engine=engine,
        )  # fmt: skip


def _decade(rng: np.random.Generator) -> float:
    return float(rng.choice(SCALES))


def _maybe(rng: np.random.Generator, p: float, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi)) if rng.random() < p else 0.0


def _dyn_params(rng: np.random.Generator, sx: float, su: float) -> np.ndarray:
    P = np.zeros(NDYN)
    P[:3] = sx, su, rng.uniform(0.05, 0.3)
    P[3] = rng.uniform(0.5, 2.0)
    P[4], P[5] = _maybe(rng, 0.5, -0.2, 0.5), _maybe(rng, 0.4, -0.5, 0.5)
    P[6], P[7] = _maybe(rng, 0.4, 0.2, 1.0), rng.uniform(0.5, 3.0)
    P[8], P[9] = _maybe(rng, 0.5, 0.3, 1.5), rng.uniform(-0.8, 0.8)
    P[10], P[11] = _maybe(rng, 0.4, -0.8, 0.8), rng.uniform(-0.8, 0.8)
    P[12], P[13] = _maybe(rng, 0.5, -0.3, 0.3), rng.uniform(0.0, 1.0)
    return P


def _bar_params(
    rng: np.random.Generator, dim: int, sign: float, tv: bool
) -> tuple[np.ndarray, str]:
    B = np.zeros(NBAR)
    B[0] = _decade(rng)
    if dim == 1:
        kinds = ("poly", "tanh", "mink", "absk")
        kind = str(rng.choice(kinds))
        w = {"poly": 1, "tanh": 3, "mink": 5, "absk": 7}[kind]
        B[w] = 1.0
        if rng.random() < 0.25:  # a second term
            B[{"poly": 3, "tanh": 1, "mink": 7, "absk": 5}[kind]] = rng.uniform(0.2, 1.0)
        B[2], B[4], B[6] = _maybe(rng, 0.5, 0.0, 0.3), rng.uniform(0.5, 3.0), rng.uniform(0.2, 5.0)
        B[10] = rng.uniform(0.3, 2.0)
        B[8], B[9] = rng.uniform(0.1, 1.0), B[10] - rng.uniform(0.0, 0.3)
        B[11], B[12] = (rng.uniform(0.1, 0.5), rng.uniform(0.05, 0.5)) if tv else (0.0, 0.0)
        B[15] = sign
        return B, kind
    kind = str(rng.choice(("disc", "norm", "half", "quad", "tanh")))
    B[{"disc": 6, "norm": 7, "half": 8, "quad": 12, "tanh": 14}[kind]] = 1.0
    B[1:3] = rng.uniform(-1, 1, 2)
    B[3:5] = rng.uniform(-0.03, 0.03, 2) if tv else 0.0
    B[5] = rng.uniform(0.2, 0.8)
    a = rng.uniform(0, 2 * np.pi)
    B[9:11] = np.cos(a), np.sin(a)
    B[11], B[13], B[15] = rng.uniform(0.3, 1.5), rng.uniform(0.3, 1.5), rng.uniform(0.5, 3.0)
    return B, kind


def _bounds(
    rng: np.random.Generator, nu: int, su: float
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    lo, hi, kinds = np.full(nu, -np.inf), np.full(nu, np.inf), []
    for i in range(nu):
        kind = str(rng.choice(["box", "box", "box", "lower", "upper", "none"]))
        a = rng.uniform(-2.0, 0.3)
        b = a + rng.uniform(0.3, 3.0)
        if kind in ("box", "lower"):
            lo[i] = su * a
        if kind in ("box", "upper"):
            hi[i] = su * b
        kinds.append(kind)
    return lo, hi, kinds


def build_problem(seed: int, index: int) -> Problem:
    """Problem ``index`` of the run seeded ``seed`` (reproducible from these two alone)."""
    rng = np.random.default_rng([seed, index])
    family = FAMILIES[int(rng.integers(len(FAMILIES)))]
    kind = family[0]
    if kind == "chain":
        nd, nu, rd = family[1], family[2], family[1]
        step = chain_step(nd, nu)
    elif kind == "planar":
        nd, nu, rd = 2 * family[1], 2, family[1]
        step = planar_step(rd)
    else:
        nd, nu, rd = 3, 2, 1
        step = unicycle_step()
    dim = 1 if kind == "chain" else 2
    sx, su = _decade(rng), _decade(rng)
    feats = [f"sx={sx:g}", f"su={su:g}"]
    P = _dyn_params(rng, sx, su)
    feats += [name for name, i in (("kink-max", 8), ("kink-abs", 10), ("tanh", 6)) if P[i]]
    second = str(rng.choice(["none", "none", "soft", "prio"]))
    nb = 1 if second == "none" else 2
    bars, tvs, tv = [], [], bool(rng.random() < 0.3)  # both barriers alike: fewer kernels
    for j in range(nb):
        B, bkind = _bar_params(rng, dim, 1.0 if j == 0 or rng.random() < 0.3 else -1.0, tv)
        bars.append(B)
        tvs.append(tv)
        feats.append(f"h{j + 1}:{bkind}{'+tv' if tv else ''}")
    x0 = None
    for _ in range(200):  # a start where every barrier is positive
        d = rng.uniform(-1.0, 1.0, nd)
        d[1 if kind == "chain" else 2 :] *= 0.3 if kind != "unicycle" else 1.0  # velocities
        x = np.concatenate([d * sx, P, *bars])
        if kind == "unicycle":
            x[2] = rng.uniform(-np.pi, np.pi)
        fns = [(barrier_1d if dim == 1 else barrier_2d)(nd, j, tvs[j]) for j in range(nb)]
        hs = [f(x, 0) if tvs[j] else f(x) for j, f in enumerate(fns)]
        if all(np.isfinite(h) and h > 0 for h in hs):
            x0 = x
            break
    if x0 is None:
        raise ValueError("no start with every barrier positive")
    lo, hi, bkinds = _bounds(rng, nu, su)
    feats += [f"u{i}:{b}" for i, b in enumerate(bkinds)]
    su_nat = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (hi - lo), su)
    scale = None
    if any(b != "box" for b in bkinds) and rng.random() < 0.6:
        scale = su * rng.uniform(0.5, 2.0, nu)
        feats.append("input_scale")
    steps = int(rng.integers(30, 91))
    bias, amp = rng.uniform(-1.5, 1.5, nu), rng.uniform(0.0, 1.5, nu)
    om, ph = rng.uniform(0.05, 0.5, nu), rng.uniform(0, 2 * np.pi, nu)
    t = np.arange(steps)[:, None]
    u_nom = su * (bias + amp * np.sin(om * t + ph) + 0.2 * rng.standard_normal((steps, nu)))
    p = Problem(seed, index, family, nd, nu, rd, step, x0, u_nom, lo, hi, su_nat, scale,
                features=feats)  # fmt: skip
    _add_blocks(p, rng, fns, second, su, sx)
    return p


def _add_blocks(p: Problem, rng: np.random.Generator, fns: list, second: str, su: float,
                sx: float) -> None:  # fmt: skip
    m = p.rd
    if rng.random() < 0.3:
        kw = {"gamma0": rng.uniform(0.2, 0.8), "gamma_m_target": rng.uniform(0.1, 0.9),
              "betas": tuple(rng.uniform(0.2, 1.0, 2)), "v_weight": su * su * 10 ** rng.uniform(-2, 2),
              "gamma_m_weight": su * su * 10 ** rng.uniform(-2, 2)}  # fmt: skip
        clf = None
        if m > 1 and rng.random() < 0.5:
            clf = {"targets": rng.uniform(0.2, 0.8), "c3": rng.uniform(0.1, 1.0),
                   "weight": su * su * 10 ** rng.uniform(-2, 2),
                   "rate": str(rng.choice(["value", "literal"]))}  # fmt: skip
        p.blocks.append({"type": "acbf", "name": "h1", "h": fns[0], "m": m, "kw": kw, "clf": clf,
                         "priority": int(rng.integers(2))})  # fmt: skip
        p.features.append(f"adaptive-m{m}" + ("+clf" if clf else ""))
    else:
        p.blocks.append({"type": "cbf", "name": "h1", "h": fns[0], "soft": None,
                         "gammas": tuple(rng.uniform(0.05, 1.0, m)), "priority": int(rng.integers(2))})  # fmt: skip
    if second != "none":
        rho = su * su * 10 ** rng.uniform(-2, 4) if second == "soft" else None
        p.blocks.append({"type": "cbf", "name": "h2", "h": fns[1], "soft": rho,
                         "gammas": tuple(rng.uniform(0.05, 1.0, m)),
                         "priority": 0 if rho else int(rng.integers(3))})  # fmt: skip
        p.features.append(second)
    r = rng.random()
    if r < 0.4:
        goal = p.x0.copy()
        goal[: p.nd] = sx * rng.uniform(-0.5, 0.5, p.nd)
        weight = su * su / (sx**4) * 10 ** rng.uniform(-2, 2)
        if r < 0.25:
            p.blocks.append({"type": "clf", "name": "V", "V": lyapunov(p.nd), "goal": goal,
                             "c3": rng.uniform(0.01, 0.5), "weight": weight,
                             "rate": str(rng.choice(["value", "norm"]))})  # fmt: skip
            p.features.append("clf")
        else:
            p.blocks.append({"type": "hoclf", "name": "V", "V": lyapunov(p.nd), "goal": goal,
                             "gammas": (rng.uniform(0.05, 0.5),), "weight": weight})  # fmt: skip
            p.features.append("hoclf")


# -------------------------------------------------------------------------------------------
# the independent evaluation (longdouble; nothing from dtcbf)
# -------------------------------------------------------------------------------------------
def _chain(seq: list, gammas: Any, gains: list | None = None) -> Any:
    """ψ_m of eq. (16) (eq. (23) with ``gains[j]``, one value per ``i``) from ``seq[i]``."""
    cur = list(seq)
    for j, g in enumerate(gammas):
        now = cur[:-1]
        a = [g * c for c in now]
        if gains is not None:
            a = [gains[j][i] * a[i] for i in range(len(now))]
        cur = [cur[i + 1] - now[i] + a[i] for i in range(len(now))]
    return cur[0]


def _integrator(state: Any, v: Any) -> list:
    """``gamma_(i,1)(k + t)``, ``t = 0..n``, of chain (22) from ``state`` driven by ``v``."""
    S = [s for s in state]
    path = [S[0]]
    for _ in range(len(S)):
        S = [S[q] + S[q + 1] for q in range(len(S) - 1)] + [S[-1] + v]
        path.append(S[0])
    return path


class Rows:
    """The problem's rows ``g(z) >= 0``, in the filter's order, recomputed from its functions."""

    def __init__(self, p: Problem) -> None:
        self.p, self.nu = p, p.nu
        extras, self.hard, self.kinds, self.search_vars = [], [], [], list(range(p.nu))
        self.box = [(p.lo[i], p.hi[i]) for i in range(p.nu)]
        for s in p.blocks:
            t, off = s["type"], p.nu + len(extras)
            s["off"], s["row"] = off, len(self.hard)
            if t == "cbf":
                extras += [1.0] if s["soft"] else []
                self.hard.append(s["soft"] is None)
            elif t == "acbf":
                m, nc = s["m"], (s["m"] - 1) if s["clf"] else 0
                extras += [0.1] * (m - 1) + [1.0] + [1.0] * nc
                self.hard += [True] * (1 + 2 * (m - 1)) + [False] * nc
                self.search_vars += list(range(off, off + m))
                self.box += [(-1.0, 1.0)] * (m - 1) + [
                    s["kw"].get("gamma_m_bounds", (1e-6, 1 - 1e-6))
                ]
            else:
                extras.append(1.0)
                self.hard.append(False)
            self.kinds += [t] * (len(self.hard) - s["row"])
        self.hard = np.array(self.hard)
        self.nz = p.nu + len(extras)
        finite = np.isfinite(p.lo) & np.isfinite(p.hi)
        d_u = (
            p.input_scale
            if p.input_scale is not None
            else np.where(finite, 0.5 * (p.hi - p.lo), 1.0)
        )
        self.D = np.concatenate([d_u, extras])  # the filter's scaling
        self.D_nat = np.concatenate([p.su_nat, extras])  # the problem's natural one
        self.H = max(s.get("m", len(s.get("gammas", (0,)))) for s in p.blocks)

    def __call__(self, X0: Any, k: int, aux: tuple, Z: Any, dtype: Any = LD) -> tuple[Any, Any]:
        """Rows ``(N, R)`` and their terms' magnitude at ``Z (N, nz)`` from ``X0 (nx,)`` or
        ``(nx, N)``, always with NumPy's ``tanh`` (vectorised, in ``dtype``)."""
        global TANH
        saved, TANH = TANH, np.tanh
        try:
            return self._rows(X0, k, aux, Z, dtype)
        finally:
            TANH = saved

    def _rows(self, X0: Any, k: int, aux: tuple, Z: Any, dtype: Any) -> tuple[Any, Any]:
        p, N = self.p, Z.shape[0]
        X0 = np.asarray(X0, dtype)
        xs = [np.repeat(X0[:, None], N, 1) if X0.ndim == 1 else X0]
        U = np.asarray(Z[:, : p.nu], dtype).T
        Zd = np.asarray(Z, dtype)
        for t in range(self.H):
            xs.append(p.step(xs[-1], U, k + t))
        G, T = [], []
        for s, a in zip(p.blocks, aux):
            self._block(s, a, xs, k, Zd, G, T)
        return np.stack(G, 1), np.stack(T, 1)

    def _block(self, s: dict, aux: Any, xs: list, k: int, Z: Any, G: list, T: list) -> None:
        t, off = s["type"], s["off"]
        if t in ("cbf", "acbf"):
            m = s["m"] if t == "acbf" else len(s["gammas"])
            hs = [s["h"](xs[i], k + i) if s["h"].__code__.co_argcount == 2 else s["h"](xs[i])
                  for i in range(m + 1)]  # fmt: skip
            mag = (2.0**m) * np.max(np.abs(np.stack(hs)), axis=0)
        if t == "cbf":
            g = _chain(hs, s["gammas"])
            G.append(g + Z[:, off] if s["soft"] else g)
            T.append(np.maximum(mag, np.abs(Z[:, off])) if s["soft"] else mag)
        elif t == "acbf":
            kw = s["kw"]
            paths = [_integrator(aux[i - 1], Z[:, off + i - 1]) for i in range(1, m)]
            G.append(_chain(hs, [1.0] * m, [*paths, [Z[:, off + m - 1]]]))
            T.append(mag)
            gmin, gmax = kw.get("gamma_min", 1e-3), kw.get("gamma_max", 1 - 1e-3)
            b_lo, b_hi = kw["betas"]
            for i, path in enumerate(paths, start=1):
                G.append(_chain([q - gmin for q in path], [b_lo] * (m - i)) + 0 * Z[:, 0])
                G.append(_chain([gmax - q for q in path], [b_hi] * (m - i)) + 0 * Z[:, 0])
                T += [np.full(Z.shape[0], 2.0**m)] * 2
            if s["clf"]:
                c = s["clf"]
                for i, path in enumerate(paths, start=1):
                    g_now, g_next, tgt = path[0], path[1], c["targets"]
                    v_now = (g_now - tgt) ** 2
                    rho = g_now**2 if c["rate"] == "literal" else v_now
                    d = Z[:, off + m + i - 1]
                    G.append(d - ((g_next - tgt) ** 2 - v_now + c["c3"] * rho))
                    T.append(np.maximum(np.abs(d), np.abs((g_next - tgt) ** 2) + 2 * np.abs(v_now)))
        else:
            goal = np.asarray(s["goal"], Z.dtype)[:, None]
            V = s["V"]
            if t == "clf":
                e0 = xs[0] - goal
                v0, v1 = V(e0), V(xs[1] - goal)
                rho = np.sum(e0 * e0, axis=0) if s["rate"] == "norm" else v0
                d = Z[:, off]
                G.append(d - (v1 - v0 + s["c3"] * rho))
                T.append(np.max(np.abs(np.stack([d, v1, v0, s["c3"] * rho])), axis=0))
            else:
                m = len(s["gammas"])
                hs = [-V(xs[i] - goal) for i in range(m + 1)]
                G.append(_chain(hs, s["gammas"]) + Z[:, off])
                T.append(
                    np.maximum((2.0**m) * np.max(np.abs(np.stack(hs)), axis=0), np.abs(Z[:, off]))
                )

    def check(self, x: np.ndarray, k: int, aux: tuple, z: np.ndarray, rng: np.random.Generator,
              step: float = 1e-7) -> dict[str, np.ndarray]:  # fmt: skip
        """At ``z``: rows ``g``, rounding levels ``r``, gradient norms (filter / natural scaled
        units), whether one-sided derivatives disagree (a kink)."""
        nz, zl = self.nz, np.asarray(z, LD)
        E = np.diag(np.asarray(step * self.D, LD))
        npert = 8
        xi = rng.uniform(-1, 1, (npert, nz)).astype(LD)
        Z = np.vstack([zl[None], zl + E, zl - E, zl * (1 + EPS * xi)])
        X0 = np.repeat(np.asarray(x, LD)[:, None], Z.shape[0], 1)
        X0[:, -npert:] *= 1 + EPS * rng.uniform(-1, 1, (x.shape[0], npert)).astype(LD)
        with np.errstate(all="ignore"):
            G, T = self(X0, k, aux, Z)
            g64 = self(np.asarray(x, float), k, aux, np.asarray(z, float)[None], float)[0][0]
        g = G[0]
        fwd, bwd = (G[1 : 1 + nz] - g) / step, (g - G[1 + nz : 1 + 2 * nz]) / step
        der = np.maximum(np.abs(fwd), np.abs(bwd))  # (nz, R), per filter-scaled unit
        spread = np.max(np.abs(G[-npert:] - g), axis=0)
        mag = np.max(np.stack([np.abs(g), T[0], spread / EPS, np.abs(g64 - g) / EPS]), axis=0)
        r = 64 * EPS * mag
        ratio = (self.D_nat / self.D)[:, None]
        jump = np.abs(fwd - bwd)
        kink = np.any((jump > 1e-4 * der) & (jump * step > 16 * r), axis=0)
        return {"g": g.astype(float), "r": r.astype(float),
                "grad": np.sqrt(np.sum(der**2, axis=0)).astype(float),
                "grad_nat": np.sqrt(np.sum((der * ratio) ** 2, axis=0)).astype(float),
                "kink": kink, "g64": g64}  # fmt: skip


# -------------------------------------------------------------------------------------------
# the independent search for a feasible input (verdicts "infeasible" and "no feasible found")
# -------------------------------------------------------------------------------------------
def search(rows: Rows, x: np.ndarray, k: int, aux: tuple, z_centre: np.ndarray,
           rng: np.random.Generator, *, samples: int = 1536, near: float = 100.0,
           wide: float = 1e4, thr: np.ndarray | None = None) -> dict[str, Any]:  # fmt: skip
    """Look for a clearly feasible ``z`` of the hard rows (above ``thr`` when given): dense
    sampling within ``near`` natural units of the clipped nominal (a box input: its box) and
    out to ``wide``, then a pattern search (shrinking Gaussian steps, robust to kinks) from the
    best points; the rows in float64 here, the end points checked in longdouble."""
    p, V = rows.p, rows.search_vars
    hard = rows.hard
    c = np.clip(np.asarray(z_centre, float), *_z_bounds(rows))
    lo_n, hi_n, lo_w, hi_w = [], [], [], []
    for j, v in enumerate(V):
        lo, hi = rows.box[j]
        if v < p.nu:
            a = max(lo, c[v] - near * rows.D_nat[v]), min(hi, c[v] + near * rows.D_nat[v])
            w = max(lo, c[v] - wide * rows.D_nat[v]), min(hi, c[v] + wide * rows.D_nat[v])
        else:
            a = w = (lo, hi)
        lo_n.append(a[0]), hi_n.append(a[1]), lo_w.append(w[0]), hi_w.append(w[1])
    lo_n, hi_n, lo_w, hi_w = map(np.array, (lo_n, hi_n, lo_w, hi_w))
    nv = len(V)
    pts_n = lo_n + (hi_n - lo_n) * rng.random((samples, nv))
    corners = np.array(np.meshgrid(*[(a, b) for a, b in zip(lo_n, hi_n)])).reshape(nv, -1).T
    span = (hi_w - lo_w) / 2
    frac = 10.0 ** rng.uniform(-3, 0, (samples // 3, nv)) * rng.choice([-1, 1], (samples // 3, nv))
    pts_w = np.clip(c[V] + frac * span, lo_w, hi_w)
    P = np.vstack([pts_n, corners[:64], c[V][None], pts_w])
    thr = np.zeros(int(hard.sum())) if thr is None else thr

    def full(Pv: np.ndarray) -> np.ndarray:
        Z = np.repeat(c[None], Pv.shape[0], 0)
        Z[:, rows.nu :] = 0.0
        Z[:, V] = Pv
        return Z

    with np.errstate(all="ignore"):
        G = rows(x, k, aux, full(P), float)[0][:, hard] - thr
        finite = np.where(np.isfinite(G), G, np.nan)
        scale = np.nanmax(finite, axis=0) - np.nanmin(finite, axis=0)
        scale = np.where(scale > 0, scale, 1.0)

        def score(Pv: np.ndarray) -> np.ndarray:
            Gv = rows(x, k, aux, full(Pv), float)[0][:, hard] - thr
            return np.min(np.where(np.isfinite(Gv), Gv / scale, -np.inf), axis=1)

        sc = np.min(np.where(np.isfinite(G), G / scale, -np.inf), axis=1)
        n_near = len(pts_n) + min(len(corners), 64) + 1
        starts = [(i, lo_n, hi_n, "near") for i in np.argsort(-sc[:n_near])[:3]]
        starts += [(n_near + i, lo_w, hi_w, "wide") for i in np.argsort(-sc[n_near:])[:1]]
        best: dict[str, Any] = {}
        for idx, lo, hi, region in starts:  # a pattern search, 32 candidates per round
            v, val, rad = P[idx].copy(), sc[idx], 0.1 * (hi - lo)
            for _ in range(24):
                cand = np.clip(v + rad * rng.standard_normal((32, nv)), lo, hi)
                cs = score(cand)
                i = int(np.argmax(cs))
                if cs[i] > val:
                    v, val = cand[i], cs[i]
                else:
                    rad = rad * 0.4
                if np.all(rad < 1e-12 * (hi - lo + 1e-300)):
                    break
            if region not in best or val > best[region][0]:
                best[region] = (val, v)
    out: dict[str, Any] = {"near_score": best["near"][0], "wide_score": best["wide"][0]}
    for region in ("near", "wide"):
        z = full(best[region][1][None])[0]
        chk = rows.check(x, k, aux, z, rng)
        g, r, gn = chk["g"][hard] - thr, chk["r"][hard], chk["grad_nat"][hard]
        ok = bool(np.all(g >= np.maximum(100 * r, 1e-6 * gn)))
        dist = float(np.max(np.abs((z - c)[: p.nu]) / rows.D_nat[: p.nu], initial=0.0))
        out[region] = {"clearly_feasible": ok, "z": z.tolist(), "distance": dist,
                       "min_margin": float(np.min((g - 1e-6 * gn) / np.maximum(gn, 1e-300)))}  # fmt: skip
    return out


def _z_bounds(rows: Rows) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.full(rows.nz, -np.inf), np.full(rows.nz, np.inf)
    lo[: rows.nu], hi[: rows.nu] = rows.p.lo, rows.p.hi
    return lo, hi


# -------------------------------------------------------------------------------------------
# the closed loops, the comparisons, the counts
# -------------------------------------------------------------------------------------------
ENGINES = ("compiled", "host")
KEEP = 12  # worst cases kept per category


class Stats:
    """Counters, worst cases and timings of a run (:meth:`report` is the JSON)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.c: dict[str, dict[str, Any]] = {}
        self.worst: dict[str, list] = {}
        self.t: dict[str, float] = {}
        self.engine_warning = ""
        self.steps, self.index = 0, 0

    def add(self, group: str, key: str, n: float = 1) -> None:
        g = self.c.setdefault(group, {})
        g[key] = g.get(key, 0) + n

    def low(self, group: str, key: str, value: float) -> None:
        g = self.c.setdefault(group, {})
        if np.isfinite(value) and value < g.get(key, math.inf):
            g[key] = float(value)

    def keep(self, cat: str, severity: float, case: dict) -> None:
        lst = self.worst.setdefault(cat, [])
        lst.append((severity, case))
        lst.sort(key=lambda t: -t[0])
        del lst[KEEP:]

    def time(self, key: str, dt: float) -> None:
        self.t[key] = self.t.get(key, 0.0) + dt


def _aux_json(aux: tuple) -> list:
    return [None if a is None else [np.asarray(s).tolist() for s in a] for a in aux]


def as_aux(aux: list) -> tuple:
    """The JSON form of an auxiliary state back as the filter's ``aux``."""
    return tuple(None if a is None else tuple(np.array(s, float) for s in a) for a in aux)


def _case(p: Problem, k: int, x: np.ndarray, un: np.ndarray, aux: tuple, engine: str,
          **detail: Any) -> dict:  # fmt: skip
    repro = (
        "import sys, numpy as np; sys.path.insert(0, 'benchmarks'); import fuzz_verdicts as fv\n"
        f"p = fv.build_problem({p.seed}, {p.index}); f = p.make_filter({engine!r})\n"
        f"x = np.array({x.tolist()!r}); f.prepare(x, {k})\n"
        f"r = f.solve(x, np.array({un.tolist()!r}), {k}, aux=fv.as_aux({_aux_json(aux)!r}), "
        "commit=False)\nprint(r.status, r.feasible, r.u, r.iterations, r.starts, r.constraints)"
    )
    return {"seed": p.seed, "problem": p.index, "k": k, "engine": engine,
            "family": list(p.family), "features": p.features, "x": x.tolist(),
            "u_nom": un.tolist(), "aux": _aux_json(aux), **detail, "repro": repro}  # fmt: skip


def _check_feasible(st: Stats, p: Problem, rows: Rows, r: Any, eng: str, x: np.ndarray,
                    k: int, aux: tuple, un: np.ndarray, rng: np.random.Generator,
                    args: Any, memo: dict) -> None:  # fmt: skip
    """Verdict 1: the rows at the returned input of a feasible verdict (``memo``: the checks
    of this step by ``z``: both engines usually return the same point)."""
    key = r.z.tobytes()
    if key not in memo:
        memo[key] = rows.check(x, k, aux, r.z, rng)
    chk, tol = memo[key], args.tol
    g, rr, tg = chk["g"], chk["r"], tol * chk["grad"]
    st.add("feasible", "verdicts_checked")
    st.add("feasible", "rows", len(g))
    g_lib = np.array(list(r.constraints.values()))
    bad_eval = np.abs(g_lib - g) > np.maximum(1e3 * rr, 1e-9 * np.abs(g))
    st.add("feasible", "evaluator_mismatch", int(bad_eval.sum()))
    if np.any(r.u < p.lo) or np.any(r.u > p.hi):
        st.add("feasible", "input_outside_bounds")
    with np.errstate(divide="ignore", invalid="ignore"):
        st.low(
            "feasible", "worst_psi_in_tol_units", float(np.min(np.where(tg > 0, g / tg, np.inf)))
        )
        st.low("feasible", "worst_psi_in_rounding_units", float(np.min(g / rr)))
    neg, below, beyond = g < 0, g < -rr, g < -(tg + rr)
    st.add("feasible", "rows_negative", int(neg.sum()))
    st.add("feasible", "rows_below_rounding", int(below.sum()))
    st.add("feasible", "rows_beyond_tolerance", int(beyond.sum()))
    lib = g < -(np.asarray(r.tol) * (1 + 1e-6) + rr)
    st.add("feasible", "rows_below_library_tolerance", int(lib.sum()))
    if not below.any():
        return
    j = int(np.argmin(g / (tg + rr)))
    st.add("feasible_below_rounding_by_row", rows.kinds[j])
    lib_tol = float(np.asarray(r.tol)[j])
    wide = lib_tol > 100 * (tg[j] + rr[j])
    st.add("feasible", "below_rounding_kink", int(bool(chk["kink"][j])))
    st.add("feasible", "below_rounding_tolerance_widened_100x", int(wide))
    serious = bool(beyond[j])  # below the tolerance too: searched first, the rest sampled
    st.add("feasible", "below_rounding_beyond_tolerance_steps", int(serious))
    if serious:
        st.add("feasible_beyond_tolerance_by_row", rows.kinds[j])
    tight, mine = None, st.c.setdefault("tightened_per_problem", {})
    if st.c.get("searches", {}).get("tightened", 0) < args.max_searches and (
        serious or mine.get(p.index, 0) < 2
    ):
        mine[p.index] = mine.get(p.index, 0) + 1
        st.add("searches", "tightened")
        thr = 2 * (tg + rr)[rows.hard]
        z_c = np.concatenate([np.clip(un, p.lo, p.hi), r.z[p.nu :]])
        t0 = time.perf_counter()
        tight = search(rows, x, k, aux, z_c, rng, samples=512, thr=thr)["near"]["clearly_feasible"]
        st.time("search_s", time.perf_counter() - t0)
        st.add("feasible", "below_rounding_tightened_searched")
        st.add("feasible", "below_rounding_tightened_feasible", int(tight))
        if serious:
            st.add("feasible", "beyond_tolerance_tightened_searched")
            st.add("feasible", "beyond_tolerance_tightened_feasible", int(tight))
    st.keep("feasible_below_rounding", float(-g[j] / (tg[j] + rr[j])), _case(
        p, k, x, un, aux, eng, row=list(r.constraints)[j], psi=float(g[j]), psi_lib=float(g_lib[j]),
        tol_grad=float(tg[j]), rounding=float(rr[j]), lib_tol=lib_tol, kink=bool(chk["kink"][j]),
        tightened_feasible=tight, grad=float(chk["grad"][j]), u=r.u.tolist(),
        status=r.status.value, iterations=r.iterations))  # fmt: skip


def _rows_identical(filters: dict, res: dict, x: np.ndarray, k: int, aux: tuple,
                    un: np.ndarray) -> bool:  # fmt: skip
    """Whether the two engines evaluate this step's rows bit for bit alike: the probe's rows
    and Jacobian (``SafetyFilter.build``) and the rows at both engines' answers
    (``rows_at``). The host engine evaluates the user's functions with NumPy, the compiled
    one with Numba: NumPy's SIMD ``tanh``, ``exp``, ``log``, ``arctan``... round differently
    from the C library's that Numba calls (thousands of 1e5 arguments differ in the last
    bit on an AVX-512 CPU), and the search amplifies a last-bit difference at a kink."""
    fc, fh = filters["compiled"], filters["host"]
    with np.errstate(all="ignore"):
        try:
            pc, ph = fc.build(x, un, k, aux=aux), fh.build(x, un, k, aux=aux)
            same = np.array_equal(pc.g0, ph.g0) and np.array_equal(pc.J, ph.J)
            for r in res.values():
                same = same and np.array_equal(
                    fc.rows_at(x, r.z, k, aux=aux), fh.rows_at(x, r.z, k, aux=aux)
                )
        except dtcbf.DTCBFError:
            return False
    return bool(same)


def _compare(st: Stats, p: Problem, rows: Rows, res: dict, x: np.ndarray, k: int, aux: tuple,
             un: np.ndarray, identical: bool = False) -> None:  # fmt: skip
    """Verdict 4: the same step on both engines; each difference counted also apart for the
    steps whose rows the engines evaluate bit for bit alike (``identical``: a difference
    there is the library's, not the user functions' rounding)."""
    a, b = res["compiled"], res["host"]
    st.add("disagreements", "steps_compared")
    if identical:
        st.add("disagreements_identical_rows", "steps_compared")
    du = float(np.max(np.abs(a.u - b.u) / rows.D[: p.nu]))
    st.c["disagreements"]["max_du_scaled"] = max(
        st.c["disagreements"].get("max_du_scaled", 0.0), du
    )
    detail = {"status": (a.status.value, b.status.value), "iterations": (a.iterations, b.iterations),
              "starts": (a.starts, b.starts), "du_scaled": du, "u": (a.u.tolist(), b.u.tolist()),
              "policy": (a.policy, b.policy), "rows_identical": identical}  # fmt: skip
    for key, differ in (("status", a.status != b.status), ("feasible", a.feasible != b.feasible),
                        ("iterations", a.iterations != b.iterations), ("starts", a.starts != b.starts),
                        ("policy", a.policy != b.policy), ("du>1e-9", du > 1e-9),
                        ("du>1e-6", du > 1e-6), ("du>1e-3", du > 1e-3)):  # fmt: skip
        if differ:
            st.add("disagreements", key)
            if identical:
                st.add("disagreements_identical_rows", key)
    if a.status != b.status:
        st.add("disagreement_status_pairs", f"compiled {a.status.value}, host {b.status.value}")
    sev = {"engine_status": 10.0 * (a.status != b.status) + (a.feasible != b.feasible),
           "engine_iterations": abs(a.iterations - b.iterations), "engine_du": du}  # fmt: skip
    for cat, s in sev.items():
        if s > (1e-6 if cat == "engine_du" else 0):
            st.keep(cat, float(s), _case(p, k, x, un, aux, "compiled", **detail))


def _check_unsolved(st: Stats, p: Problem, rows: Rows, res: dict, x: np.ndarray, k: int,
                    aux: tuple, un: np.ndarray, rng: np.random.Generator, args: Any) -> None:  # fmt: skip
    """Verdicts 2 and 3: search independently where an engine found no feasible input."""
    kinds = {
        e: r.status.value
        for e, r in res.items()
        if r.status.value in ("infeasible", "no-feasible-found")
    }
    if not kinds:
        return
    proof = "infeasible" in kinds.values()
    n = st.c.get("searches", {}).get("infeasible" if proof else "no-feasible-found", 0)
    if n >= args.max_searches or (not proof and rng.random() > args.nff_rate):
        return
    st.add("searches", "infeasible" if proof else "no-feasible-found")
    z_c = np.concatenate([np.clip(un, p.lo, p.hi), next(iter(res.values())).z[p.nu :]])
    t0 = time.perf_counter()
    found = search(rows, x, k, aux, z_c, rng)
    st.time("search_s", time.perf_counter() - t0)
    for eng, kind in kinds.items():
        grp = "infeasible" if kind == "infeasible" else "no_feasible_found"
        st.add(grp, "searched")
        near, wide = found["near"]["clearly_feasible"], found["wide"]["clearly_feasible"]
        st.add(grp, "clearly_feasible_within_100", int(near))
        st.add(grp, "clearly_feasible_anywhere_searched", int(near or wide))
        if near or wide:
            r = res[eng]
            where = found["near"] if near else found["wide"]
            st.keep("false_infeasible" if grp == "infeasible" else "nff_clearly_feasible",
                    float(where["min_margin"]) + (1e6 if near else 0), _case(
                        p, k, x, un, aux, eng, status=kind, feasible_z=where["z"],
                        distance=where["distance"], margin=where["min_margin"],
                        iterations=r.iterations, starts=r.starts, u=r.u.tolist(),
                        diagnosis=(r.diagnosis or "")[:400]))  # fmt: skip


def _solve(st: Stats, flt: Any, eng: str, x: np.ndarray, un: np.ndarray, k: int,
           aux: tuple) -> Any:  # fmt: skip
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            return flt.solve(x, un, k, aux=aux, commit=False)
        except dtcbf.DTCBFError as exc:
            st.add("library_errors", f"{type(exc).__name__}: {str(exc)[:90]}")
            return None
        except Exception as exc:  # noqa: BLE001 -- a foreign exception is a finding
            st.add("foreign_exceptions", f"{type(exc).__name__}: {str(exc)[:90]}")
            st.worst.setdefault("foreign_tracebacks", []).append(
                (0, traceback.format_exc()[-2000:])
            )
            return None
        finally:
            st.time(f"solve_{eng}_s", time.perf_counter() - t0)
            _warned(st, caught)


def _warned(st: Stats, caught: list) -> None:
    for w in caught:
        st.add("warnings", f"{w.category.__name__}: {str(w.message)[:90]}")
        if isinstance(w.message, dtcbf.EngineWarning):
            st.engine_warning = str(w.message)


def run_problem(st: Stats, p: Problem, steps_left: int, args: Any) -> int:
    """The closed loop of problem ``p`` (at most ``steps_left`` steps); returns steps run."""
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            filters = {e: p.make_filter(e) for e in ENGINES}
            for f in filters.values():
                f.prepare(p.x0)
        except dtcbf.DTCBFError as exc:
            st.add("problems", "rejected")
            st.add("rejected", f"{type(exc).__name__}: {str(exc)[:70]}")
            return 0
        finally:
            st.time("build_and_prepare_s", time.perf_counter() - t0)
    _warned(st, caught)
    st.add("problems", "run")
    for feat in p.features:
        st.add("features", feat.split("=")[0] if "=" in feat else feat)
    rows, rng = Rows(p), np.random.default_rng([p.seed, p.index, 1])
    assert rows.nz == filters["host"].nz, (rows.nz, filters["host"].var_names)
    x, aux, primary, done = p.x0.copy(), filters["host"].aux, ENGINES[p.index % 2], 0
    compared = True  # until the compiled filter moves to the host (then both are the host)
    for k in range(min(len(p.u_nom), steps_left)):
        un = p.u_nom[k]
        res = {e: _solve(st, f, e, x, un, k, aux) for e, f in filters.items()}
        if any(r is None for r in res.values()):
            break
        if compared and filters["compiled"].engine != "compiled":  # it moved itself to the host
            compared = False
            st.add("problems", "compiled_engine_fell_back")
            st.keep("compiled_fell_back", float(p.index), _case(p, k, x, un, aux, "compiled",
                    warning=st.engine_warning[:1500]))  # fmt: skip
        done += 1
        t1, memo = time.perf_counter(), {}
        for eng, r in res.items():
            st.add(f"verdicts_{eng}", r.status.value)
            if r.feasible:
                _check_feasible(st, p, rows, r, eng, x, k, aux, un, rng, args, memo)
        if compared:
            _compare(st, p, rows, res, x, k, aux, un, _rows_identical(filters, res, x, k, aux, un))
        st.time("checks_s", time.perf_counter() - t1)
        _check_unsolved(st, p, rows, res, x, k, aux, un, rng, args)
        r = res[primary]
        aux = r.aux_next
        for s, a in zip(p.blocks, aux):
            if s["type"] == "acbf" and a:
                st.add("adaptive", "gain_steps")
                lo, hi = s["kw"].get("gamma_min", 1e-3), s["kw"].get("gamma_max", 1 - 1e-3)
                g = np.array([q[0] for q in a])
                st.add("adaptive", "out_of_range", int(np.any((g < lo - 1e-12) | (g > hi + 1e-12))))
        x = p.step(x, r.u, k)
        if not np.all(np.isfinite(x)) or np.max(np.abs(x[: p.nd])) > 1e6 * abs(p.x0[p.nd]):
            st.add("problems", "diverged")
            break
    return done


def replay(seed: int, index: int, k: int) -> dict[str, Any]:
    """Step ``k`` of problem ``index`` of the run seeded ``seed`` on both engines, after the
    closed loop up to it as the run drove it: ``{engine: FilterResult}``."""
    p = build_problem(seed, index)
    filters = {e: p.make_filter(e) for e in ENGINES}
    for f in filters.values():
        f.prepare(p.x0)
    x, aux = p.x0.copy(), filters["host"].aux
    for t in range(k + 1):
        res = {e: f.solve(x, p.u_nom[t], t, aux=aux, commit=False) for e, f in filters.items()}
        r = res[ENGINES[p.index % 2]]
        x, aux = p.step(x, r.u, t), r.aux_next
    return res


def _loop(st: Stats, args: Any, only: list[int] | None, t0: float) -> None:
    """The problems one after the other until ``args.steps`` steps ran (``st.steps``)."""
    while st.steps < args.steps and (only is None or st.index - args.first_problem < len(only)):
        i = st.index if only is None else only[st.index - args.first_problem]
        st.index += 1
        try:
            p = build_problem(args.seed, i)
        except ValueError:
            st.add("problems", "no_safe_start")
            continue
        st.steps += run_problem(st, p, args.steps - st.steps, args)
        if st.index % 20 == 0:
            print(f"{st.steps} steps, {st.index} problems, {time.perf_counter() - t0:.0f} s",
                  file=sys.stderr)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=2000, help="closed-loop steps in all")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("fuzz_verdicts.json"))
    ap.add_argument(
        "--nff-rate",
        type=float,
        default=0.35,
        help="share of 'no feasible input found' steps searched independently",
    )
    ap.add_argument("--max-searches", type=int, default=600, help="per verdict kind")
    ap.add_argument("--first-problem", type=int, default=0)
    ap.add_argument("--problems", type=str, default=None,
                    help="only these problem indices, e.g. 3,12 (a replay)")  # fmt: skip
    ap.add_argument("--libm-tanh", action="store_true",
                    help="the problems' tanh is math.tanh (the same arithmetic on both engines)")
    args = ap.parse_args(argv)
    global TANH
    TANH = math.tanh if args.libm_tanh else np.tanh
    only = [int(i) for i in args.problems.split(",")] if args.problems else None
    args.tol = dtcbf.FilterOptions().tol
    st, t0 = Stats(args.seed), time.perf_counter()
    warnings.filterwarnings("ignore", category=RuntimeWarning, module="fuzz_verdicts")
    st.steps, st.index = 0, args.first_problem

    def stop(signum: int, frame: Any) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):  # a second signal (`timeout` passes its
            signal.signal(sig, signal.SIG_IGN)  # own on) must not cut the report's writing
        raise KeyboardInterrupt

    before = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):  # also in a background job (SIGINT ignored)
            before[sig] = signal.signal(sig, stop)
    try:
        _loop(st, args, only, t0)
    except KeyboardInterrupt:  # Ctrl-C: the counts so far are written all the same
        st.c.setdefault("problems", {})["interrupted"] = 1
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
    steps, index = st.steps, st.index
    wall = time.perf_counter() - t0
    out = report(st, args, steps, index, wall)
    args.out.write_text(json.dumps(out, indent=1, default=str))
    print(json.dumps({k: out[k] for k in ("steps", "feasible", "infeasible", "no_feasible_found",
                                           "disagreements")}, default=str))  # fmt: skip
    return 0


DEFINITIONS = {
    "rounding_level": "r_j = 64 eps64 max(|g_j|, 2^m max_i |h(x_(k+i))|, spread_j/eps64, "
    "|g64_j - g_j|/eps64): g_j the row in longdouble from the problem's own functions, spread_j "
    "its largest change under 8 relative perturbations of eps64 of x and z, g64_j the same "
    "arithmetic in float64; no second differences (a kink is not noise)",
    "tol_grad": "tol * ||grad g_j||, gradient by one-sided longdouble differences (the larger "
    "of the two per variable) in the filter's scaled variables",
    "scaled_units_for_distances": "natural: the half range of a box input, else the input "
    "scale su the generator drew (also when input_scale is not passed)",
    "clearly_feasible": "every hard row g_j >= max(100 r_j, 1e-6 ||grad g_j||_natural)",
    "hard_rows": "rows no slack of the block satisfies: hard CBFs, adaptive psi_m and gain "
    "limits (31c); soft CBF, CLF and gain-CLF rows are checked at feasible verdicts only",
    "search": "1536 uniform samples within 100 natural units of the clipped nominal (a box "
    "input: its box) + box corners + 512 log-spread samples out to 1e4 units, then "
    "a pattern search (24 rounds of 32 Gaussian steps, shrinking) from the 3 best near and the best wide point",
    "tightened_feasible": "for a row below -r at a feasible verdict: the search found an input "
    "with every hard row >= 2 (tol ||grad g|| + r)",
}


def _code_identity() -> dict[str, Any]:
    path = Path(dtcbf.__file__).resolve()
    info: dict[str, Any] = {"dtcbf_version": dtcbf.__version__, "dtcbf_path": str(path)}
    try:
        root = subprocess.run(["git", "-C", str(path.parent), "rev-parse", "--show-toplevel"],
                              capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
        head = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "src"],
                               capture_output=True, text=True, check=True).stdout.split("\n")  # fmt: skip
        info.update(git_head=head, src_modified=[d for d in dirty if d])
    except (OSError, subprocess.CalledProcessError):
        info["git_head"] = None
    return info


def report(st: Stats, args: Any, steps: int, problems: int, wall: float) -> dict[str, Any]:
    c = st.c
    nff = c.get("no_feasible_found", {})
    if nff.get("searched"):
        nff["share_clearly_feasible_within_100"] = (
            nff["clearly_feasible_within_100"] / nff["searched"]
        )
    for eng in ENGINES:
        v = c.get(f"verdicts_{eng}", {})
        c.setdefault("infeasible", {})[f"verdicts_{eng}"] = v.get("infeasible", 0)
        nff[f"verdicts_{eng}"] = v.get("no-feasible-found", 0)
    timing = {k: round(v, 3) for k, v in st.t.items()}
    timing.update(wall_s=round(wall, 2), per_step_ms=round(1e3 * wall / max(steps, 1), 3),
                  projected_1e5_steps_min=round(wall / max(steps, 1) * 1e5 / 60, 1))  # fmt: skip
    return {
        "tool": "benchmarks/fuzz_verdicts.py", "seed": args.seed, "steps_requested": args.steps,
        "libm_tanh": bool(getattr(args, "libm_tanh", False)),
        "steps": steps, "problems_drawn": problems - args.first_problem,
        "code": _code_identity(), "machine": platform.platform(), "definitions": DEFINITIONS,
        "problems": c.get("problems", {}), "rejected": c.get("rejected", {}),
        "features": c.get("features", {}),
        "verdicts": {e: c.get(f"verdicts_{e}", {}) for e in ENGINES},
        "feasible": c.get("feasible", {}), "infeasible": c.get("infeasible", {}),
        "no_feasible_found": nff, "searches": c.get("searches", {}),
        "disagreements": c.get("disagreements", {}),
        "disagreements_identical_rows": c.get("disagreements_identical_rows", {}),
        "disagreement_status_pairs": c.get("disagreement_status_pairs", {}),
        "feasible_below_rounding_by_row": c.get("feasible_below_rounding_by_row", {}),
        "feasible_beyond_tolerance_by_row": c.get("feasible_beyond_tolerance_by_row", {}), "adaptive": c.get("adaptive", {}),
        "library_errors": c.get("library_errors", {}),
        "foreign_exceptions": c.get("foreign_exceptions", {}), "warnings": c.get("warnings", {}),
        "worst": {k: [case for _, case in v] for k, v in st.worst.items()}, "timing": timing,
    }  # fmt: skip


if __name__ == "__main__":
    # the problems' functions live in the module ``fuzz_verdicts`` (not ``__main__``), as in
    # the cases' reproductions, which import it: a run and its replays share their kernels
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import fuzz_verdicts

    sys.exit(fuzz_verdicts.main())
