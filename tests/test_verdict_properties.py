"""Two-sided properties of the filter's verdict over random *nonlinear* problems (issue 8).

Each case is one step of a DT-CBF filter, ``psi_m >= 0`` with linear gains, for a random system
and barrier from one of the families below, with ``nu`` in {1, 2} and a finite input box:

* ``cubic``     -- ``x+ = x + b.u``, ``h`` a random cubic polynomial of ``x``;
* ``exp``       -- ``x+ = x + sum_i a_i exp(b_i u_i)``, ``h = s (L - x)``;
* ``bilinear``  -- ``x+ = x + k u1 u2`` (nu = 2), ``x+ = x + k x u`` with ``h = L^2 - x^2`` (nu = 1);
* ``trig``      -- ``x+ = x + r (cos u, sin u)`` (nu = 1), the unicycle
  ``x+ = x + u1 (cos u2, sin u2)`` (nu = 2); half-space or circular barriers;
* ``circle``    -- ``x+ = x + u`` (nu = 2), ``x+ = x + u d`` (nu = 1), ``h = +-(|x - c|^2 - r^2)``,
  including *symmetric* starts: ``x`` exactly on an axis through the obstacle's centre, the
  nominal input aimed at the centre, a symmetric box;
* ``dblint``    -- relative degree 2: ``p+ = p + dt v``, ``v+ = v + dt (u + c u^3)`` with a cubic
  barrier of ``p`` (nu = 1), or planar ``v+ = v + dt u`` around a circular obstacle (nu = 2);
* ``ctrlaff``   -- ``x+ = x + dt (x2, -sin x1) + G(x) u`` (nonlinear in ``x``, affine in ``u``)
  with a half-space barrier: the row is exactly affine in ``u``, so here the filter may prove
  infeasibility, and the "proven infeasible" direction is exercised.

Every case is then expressed in random units: ``x``, ``u`` and ``h`` are multiplied by scales
from 1e-14 to 1e14 (the same problem, rescaled).

The filter receives the same step and barrier written out per sample in plain math, which Numba
compiles: the ``[compiled]`` copy of each test runs on the compiled engine and fails if the
filter falls back to the host (``test_step_and_barrier_agree_with_the_vectorised_forms``
checks the two forms against each other).

The exact decision is independent of the library: the true row ``psi_m(x, u)`` (dynamics,
barrier and psi chain written out here) on a fine grid of the input box (301 points for
``nu = 1``, 121 x 121 for ``nu = 2``), with ``R = max |row|`` over the grid. Properties:

* reported feasible  =>  the true row at ``u`` is ``>= -1e-7 R`` and ``u`` is in the box;
* ``Status.INFEASIBLE`` (a proof of infeasibility)  =>  no grid point has row ``>= 1e-7 R``;
* a grid point with row ``>= 1e-2 R`` (a comfortably safe input)  =>  reported feasible;
* multiplying ``h`` by ``2**-47`` or ``2**47`` (about 7e-15 and 1.4e14; powers of two, so that
  the rows are multiplied *exactly* and a unit-free algorithm must give the identical answer
  even where the optimum is not unique) changes neither the verdict nor ``u``.

"Search failed, not proven" is ``Status.NO_FEASIBLE_FOUND`` (new with issue 8; referenced
through ``getattr`` so that this module imports on older versions).
"""

from __future__ import annotations

import functools
import math
import os
import warnings
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

import dtcbf

NO_FEASIBLE_FOUND = getattr(dtcbf.Status, "NO_FEASIBLE_FOUND", None)

#: the families and input dimensions under test
FAMILIES = [
    (f, nu)
    for f in ("cubic", "exp", "bilinear", "trig", "circle", "dblint", "ctrlaff")
    for nu in (1, 2)
]
#: symmetric starting points are drawn for these
SYMMETRIC = {("circle", 1), ("circle", 2), ("dblint", 2)}
SCALES = [1.0, 1.0, 1e-14, 1e-7, 1e7, 1e14]
H_FACTORS = (2.0**-47, 2.0**47)

FEASIBLE_TOL = 1e-7  # reported feasible: true row >= -FEASIBLE_TOL * R
PROOF_TOL = 1e-7  # proven infeasible: no grid row >= PROOF_TOL * R
# each example of a [compiled] copy compiles its own functions (0.7 s per filter, up to three
# filters an example): examples per parametrisation there (conftest.py; the host copies run
# the profile's count)
COMPILED_EXAMPLES = 4 if os.environ.get("CI") else 2
COMFORT = 1e-2  # a grid row >= COMFORT * R must be found


def _examples(cap: int) -> settings:
    """The profile's example count, capped (CI's profile runs 1000 per property). The tests
    read the ``engine`` fixture (conftest.py), whose value and environment hold for all of a
    test's examples: Hypothesis's check of function-scoped fixtures does not apply."""
    current = settings()
    return settings(
        max_examples=min(current.max_examples, cap),
        suppress_health_check=[*current.suppress_health_check, HealthCheck.function_scoped_fixture],
    )


# ---------------------------------------------------------------------------------------------
# the cases: everything written out by hand, vectorised over leading axes
# ---------------------------------------------------------------------------------------------


@dataclass
class Case:
    family: str
    nu: int
    nx: int
    gammas: tuple[float, ...]
    f_unit: Any  # (X (..., nx), U (..., nu)) -> (..., nx), unit scale
    h_unit: Any  # X (..., nx) -> (...)
    x0_unit: np.ndarray
    u_nom_unit: np.ndarray
    lo_unit: np.ndarray
    hi_unit: np.ndarray
    sx: float = 1.0
    su: float = 1.0
    sh: float = 1.0
    params: dict = field(default_factory=dict)
    # the same maps per sample, for the filter: (sx, su) -> step(x (nx,), u (nu,), k) and
    # (sx, sh) -> h(x (nx,)), plain math that Numba compiles (physical units, scales frozen in);
    # fns_for: the (f_unit, h_unit) they write out (a case whose f_unit or h_unit is replaced
    # afterwards has no filter functions until they are replaced too). step_of is cached: the
    # cases rescaled in h share one step function, which the compiled engine compiles once
    step_of: Any = None
    h_of: Any = None
    fns_for: tuple = ()

    def __repr__(self) -> str:
        return f"Case({self.params!r})"

    @property
    def m(self) -> int:
        return len(self.gammas)

    # physical units: X = sx x, U = su u, H = sh h
    def f(self, X, U):
        return self.sx * self.f_unit(np.asarray(X) / self.sx, np.asarray(U) / self.su)

    def h(self, X):
        return self.sh * self.h_unit(np.asarray(X) / self.sx)

    @property
    def x0(self) -> np.ndarray:
        return self.sx * self.x0_unit

    @property
    def u_nom(self) -> np.ndarray:
        return self.su * self.u_nom_unit

    @property
    def lo(self) -> np.ndarray:
        return self.su * self.lo_unit

    @property
    def hi(self) -> np.ndarray:
        return self.su * self.hi_unit

    def rescaled_h(self, factor: float) -> Case:
        return replace(self, sh=self.sh * factor, params=dict(self.params, h_factor=factor))

    def true_row(self, U: np.ndarray) -> np.ndarray:
        """``psi_m(x0, u)`` for each row of ``U`` ``(N, nu)``, the input held over the rollout:
        ``psi_1(x_i) = h(x_{i+1}) - h(x_i) + g1 h(x_i)``, ``psi_2 = psi_1(x_1) - psi_1(x_0) +
        g2 psi_1(x_0)``."""
        U = np.asarray(U, dtype=float)
        X0 = np.broadcast_to(self.x0, (U.shape[0], self.nx))
        X1 = self.f(X0, U)
        h0, h1 = self.h(X0), self.h(X1)
        p10 = h1 - h0 + self.gammas[0] * h0
        if self.m == 1:
            return p10
        X2 = self.f(X1, U)
        h2 = self.h(X2)
        p11 = h2 - h1 + self.gammas[0] * h1
        return p11 - p10 + self.gammas[1] * p10

    def grid(self) -> np.ndarray:
        if self.nu == 1:
            return np.linspace(self.lo[0], self.hi[0], 301)[:, None]
        a = np.linspace(self.lo[0], self.hi[0], 121)
        b = np.linspace(self.lo[1], self.hi[1], 121)
        A, B = np.meshgrid(a, b, indexing="ij")
        return np.column_stack([A.ravel(), B.ravel()])

    def sample_fns(self) -> tuple[Any, Any]:
        """The filter's ``step(x, u, k)`` and ``h(x)``: per sample, in physical units, the
        same maps as :meth:`f` and :meth:`h` (which the grid's oracle uses)."""
        if self.step_of is None or self.fns_for != (self.f_unit, self.h_unit):
            raise ValueError(
                f"{self!r}: f_unit / h_unit were replaced without their per-sample forms "
                "(step_of, h_of, fns_for)"
            )
        sx, su, sh = float(self.sx), float(self.su), float(self.sh)
        return self.step_of(sx, su), self.h_of(sx, sh)

    def make_filter(self, engine: str | None = None) -> dtcbf.SafetyFilter:
        step, h = self.sample_fns()
        system = dtcbf.DiscreteSystem(step, nx=self.nx, nu=self.nu)
        barrier = dtcbf.Barrier(h, name="h")
        cbf = dtcbf.HighOrderCBF(barrier, gammas=self.gammas)
        return dtcbf.SafetyFilter(system, [cbf], u_min=self.lo, u_max=self.hi, engine=engine)


def _stack(*cols):
    return np.stack(np.broadcast_arrays(*cols), axis=-1)


def _box(rng, nu, lo=(0.2, 2.0), hi=(0.2, 2.0)):
    return -rng.uniform(*lo, nu), rng.uniform(*hi, nu)


def _sign(rng):
    return float(rng.choice([-1.0, 1.0]))


def _circle_h(c, r, sigma):
    c0, c1 = float(c[0]), float(c[1])
    return lambda X: sigma * ((X[..., 0] - c0) ** 2 + (X[..., 1] - c1) ** 2 - r**2)


# -- the per-sample forms: each function one self-contained body of plain math (no calls but
# math's, closure variables plain floats), so that Numba compiles it; x = X / sx, u = U / su
# and H = sh h written out as the vectorised Case.f and Case.h compute them


def _circle_h_of(c, r, sigma):
    """:func:`_circle_h` per sample (reads ``x[0]``, ``x[1]``)."""
    c0, c1, r2, sg = float(c[0]), float(c[1]), float(r**2), float(sigma)

    def h_of(sx, sh):
        def h(x):
            d0 = x[0] / sx - c0
            d1 = x[1] / sx - c1
            return sh * (sg * (d0 * d0 + d1 * d1 - r2))

        return h

    return h_of


def _half_plane_h_of(n0, n1, d):
    """``h = d - (n0 x0 + n1 x1)`` per sample."""
    n0, n1, d = float(n0), float(n1), float(d)

    def h_of(sx, sh):
        def h(x):
            return sh * (d - (n0 * (x[0] / sx) + n1 * (x[1] / sx)))

        return h

    return h_of


def _level_h_of(s_, L):
    """``h = s (L - x0)`` per sample."""
    s_, L = float(s_), float(L)

    def h_of(sx, sh):
        def h(x):
            return sh * (s_ * (L - x[0] / sx))

        return h

    return h_of


def make_case(
    family: str,
    nu: int,
    seed: int,
    *,
    symmetric: bool = False,
    sx: float = 1.0,
    su: float = 1.0,
    sh: float = 1.0,
) -> Case:
    """A random case of ``family`` with ``nu`` inputs (unit scale, then rescaled)."""
    rng = np.random.default_rng(seed)
    symmetric = symmetric and (family, nu) in SYMMETRIC
    g = (float(rng.uniform(0.05, 1.0)),)
    params: dict[str, Any] = dict(family=family, nu=nu, seed=seed, symmetric=symmetric)
    params.update(sx=sx, su=su, sh=sh)
    lo, hi = _box(rng, nu)
    u_nom = rng.uniform(-3.0, 3.0, nu)

    if family == "cubic":
        nx = 1
        b = rng.uniform(0.3, 1.5, nu) * rng.choice([-1.0, 1.0], nu)
        c0, c1, c2 = rng.uniform(-1.0, 1.0, 3)
        c3 = _sign(rng) * rng.uniform(0.3, 1.5)

        def f(X, U):
            return _stack(X[..., 0] + sum(b[i] * U[..., i] for i in range(nu)))

        def h(X):
            s = X[..., 0]
            return c0 + c1 * s + c2 * s**2 + c3 * s**3

        b0, b1 = float(b[0]), float(b[-1])
        k0, k1, k2, k3 = float(c0), float(c1), float(c2), float(c3)

        def step_of(sx, su):
            if nu == 1:

                def step(x, u, k):
                    return np.array([sx * (x[0] / sx + b0 * (u[0] / su))])

            else:

                def step(x, u, k):
                    return np.array([sx * (x[0] / sx + (b0 * (u[0] / su) + b1 * (u[1] / su)))])

            return step

        def h_of(sx, sh):
            def hs(x):
                s = x[0] / sx
                return sh * (k0 + k1 * s + k2 * (s * s) + k3 * (s * s * s))

            return hs

        x0 = np.array([rng.uniform(-1.2, 1.2)])

    elif family == "exp":
        nx = 1
        a = rng.uniform(0.1, 1.0, nu) * rng.choice([-1.0, 1.0], nu)
        bb = rng.uniform(0.3, 3.0, nu) * rng.choice([-1.0, 1.0], nu)
        s_, L = _sign(rng), rng.uniform(-1.0, 1.0)
        lo, hi = _box(rng, nu, (0.2, 3.0), (0.2, 3.0))

        def f(X, U):
            return _stack(X[..., 0] + sum(a[i] * np.exp(bb[i] * U[..., i]) for i in range(nu)))

        def h(X):
            return s_ * (L - X[..., 0])

        a0, a1, e0, e1 = float(a[0]), float(a[-1]), float(bb[0]), float(bb[-1])

        def step_of(sx, su):
            if nu == 1:

                def step(x, u, k):
                    return np.array([sx * (x[0] / sx + a0 * math.exp(e0 * (u[0] / su)))])

            else:

                def step(x, u, k):
                    return np.array(
                        [sx * (x[0] / sx + (a0 * math.exp(e0 * (u[0] / su))
                                            + a1 * math.exp(e1 * (u[1] / su))))]
                    )  # fmt: skip

            return step

        h_of = _level_h_of(s_, L)
        x0 = np.array([L - s_ * rng.uniform(-0.3, 1.0)])

    elif family == "bilinear" and nu == 2:
        nx = 1
        k = _sign(rng) * rng.uniform(0.3, 2.0)
        s_, L = _sign(rng), rng.uniform(-1.0, 1.0)
        lo, hi = _box(rng, nu, (0.05, 1.5), (0.05, 1.5))

        def f(X, U):
            return _stack(X[..., 0] + k * U[..., 0] * U[..., 1])

        def h(X):
            return s_ * (L - X[..., 0])

        kb = float(k)

        def step_of(sx, su):
            def step(x, u, k):
                return np.array([sx * (x[0] / sx + kb * (u[0] / su) * (u[1] / su))])

            return step

        h_of = _level_h_of(s_, L)
        x0 = np.array([L - s_ * rng.uniform(-1.0, 1.0)])

    elif family == "bilinear":  # nu == 1: bilinear in state and input
        nx = 1
        k = _sign(rng) * rng.uniform(0.3, 2.0)
        L = rng.uniform(0.3, 1.5)
        lo, hi = _box(rng, nu, (0.05, 1.5), (0.05, 1.5))

        def f(X, U):
            return _stack(X[..., 0] + k * X[..., 0] * U[..., 0])

        def h(X):
            return L**2 - X[..., 0] ** 2

        kb, L2 = float(k), float(L**2)

        def step_of(sx, su):
            def step(x, u, k):
                s = x[0] / sx
                return np.array([sx * (s + kb * s * (u[0] / su))])

            return step

        def h_of(sx, sh):
            def hs(x):
                s = x[0] / sx
                return sh * (L2 - s * s)

            return hs

        x0 = np.array([rng.uniform(0.1, 2.0) * L * _sign(rng)])

    elif family == "trig":
        nx = 2
        ang = rng.uniform(-np.pi, np.pi)
        n0, n1 = np.cos(ang), np.sin(ang)
        d = rng.uniform(-0.5, 1.0)
        if rng.random() < 0.5:

            def h(X):
                return d - (n0 * X[..., 0] + n1 * X[..., 1])

            h_of = _half_plane_h_of(n0, n1, d)
        else:
            cc_, rr_ = rng.uniform(-1, 1, 2), rng.uniform(0.2, 1.0)
            h, h_of = _circle_h(cc_, rr_, 1.0), _circle_h_of(cc_, rr_, 1.0)
        x0 = rng.uniform(-1.0, 1.0, 2)
        if nu == 1:
            r = rng.uniform(0.1, 1.0)
            lo, hi = _box(rng, 1, (0.3, np.pi), (0.3, np.pi))
            u_nom = rng.uniform(-np.pi, np.pi, 1)

            def f(X, U):
                return _stack(X[..., 0] + r * np.cos(U[..., 0]), X[..., 1] + r * np.sin(U[..., 0]))

            rf = float(r)

            def step_of(sx, su):
                def step(x, u, k):
                    w = u[0] / su
                    return np.array(
                        [sx * (x[0] / sx + rf * math.cos(w)), sx * (x[1] / sx + rf * math.sin(w))]
                    )

                return step

        else:
            lo = np.array([-rng.uniform(0.0, 1.0), -rng.uniform(0.3, np.pi)])
            hi = np.array([rng.uniform(0.2, 1.5), rng.uniform(0.3, np.pi)])
            u_nom = np.array([rng.uniform(-1.0, 2.0), rng.uniform(-np.pi, np.pi)])

            def f(X, U):
                v, th = U[..., 0], U[..., 1]
                return _stack(X[..., 0] + v * np.cos(th), X[..., 1] + v * np.sin(th))

            def step_of(sx, su):
                def step(x, u, k):
                    v, th = u[0] / su, u[1] / su
                    return np.array(
                        [sx * (x[0] / sx + v * math.cos(th)), sx * (x[1] / sx + v * math.sin(th))]
                    )

                return step

    elif family == "circle":
        nx = 2
        c = rng.uniform(-1.0, 1.0, 2)
        r = rng.uniform(0.2, 1.0)
        if symmetric:
            sigma = 1.0
            e = np.zeros(2)
            e[rng.integers(2)] = _sign(rng)
            rho = r * rng.uniform(1.02, 3.0)
            x0 = c + rho * e  # exactly on an axis through the centre: x0 - c = (+-rho, 0)
            kappa = 1.0 if rng.random() < 0.5 else rng.uniform(0.5, 2.0)
            U_ = rng.uniform(0.3, 2.0)
            lo, hi = np.full(nu, -U_), np.full(nu, U_)
            if nu == 2:
                dvec = None
                u_nom = -kappa * rho * e  # aimed at the centre
            else:
                dvec = -e
                u_nom = np.array([kappa * rho])
        else:
            sigma = 1.0 if rng.random() < 0.8 else -1.0
            th = rng.uniform(-np.pi, np.pi)
            rho = r * (rng.uniform(0.3, 2.0) if sigma > 0 else rng.uniform(0.1, 1.5))
            x0 = c + rho * np.array([np.cos(th), np.sin(th)])
            lo, hi = -np.exp(rng.uniform(-4.0, 0.7, nu)), np.exp(rng.uniform(-4.0, 0.7, nu))
            if nu == 2:
                dvec = None
                u_nom = (c - x0) * rng.uniform(0.5, 2.0) + 0.3 * rng.standard_normal(2)
            else:
                a = th + np.pi + 0.5 * rng.standard_normal()
                dvec = np.array([np.cos(a), np.sin(a)])
                u_nom = np.array([rng.uniform(-1.0, 3.0) * rho])
        h, h_of = _circle_h(c, r, sigma), _circle_h_of(c, r, sigma)
        if dvec is None:

            def f(X, U):
                return _stack(X[..., 0] + U[..., 0], X[..., 1] + U[..., 1])

            def step_of(sx, su):
                def step(x, u, k):
                    return np.array([sx * (x[0] / sx + u[0] / su), sx * (x[1] / sx + u[1] / su)])

                return step

        else:
            d0, d1 = float(dvec[0]), float(dvec[1])

            def f(X, U):
                return _stack(X[..., 0] + d0 * U[..., 0], X[..., 1] + d1 * U[..., 0])

            def step_of(sx, su):
                def step(x, u, k):
                    w = u[0] / su
                    return np.array([sx * (x[0] / sx + d0 * w), sx * (x[1] / sx + d1 * w)])

                return step

    elif family == "dblint":
        g = (float(rng.uniform(0.05, 1.0)), float(rng.uniform(0.05, 1.0)))
        dt = rng.uniform(0.1, 0.5)
        lo, hi = _box(rng, nu, (0.3, 3.0), (0.3, 3.0))
        if nu == 1:
            nx = 2
            cc = rng.uniform(0.0, 1.0)
            L, kap = rng.uniform(0.2, 1.5), rng.uniform(0.0, 1.0)

            def f(X, U):
                p, v, u = X[..., 0], X[..., 1], U[..., 0]
                return _stack(p + dt * v, v + dt * (u + cc * u**3))

            def h(X):
                p = X[..., 0]
                return L - p - kap * p**3

            dtf, ccf, Lf, kf = float(dt), float(cc), float(L), float(kap)

            def step_of(sx, su):
                def step(x, u, k):
                    p, v, w = x[0] / sx, x[1] / sx, u[0] / su
                    return np.array([sx * (p + dtf * v), sx * (v + dtf * (w + ccf * (w * w * w)))])

                return step

            def h_of(sx, sh):
                def hs(x):
                    p = x[0] / sx
                    return sh * (Lf - p - kf * (p * p * p))

                return hs

            x0 = np.array([rng.uniform(-1.0, L), rng.uniform(-1.0, 1.5)])
        else:
            nx = 4
            c = rng.uniform(-1.0, 1.0, 2)
            r = rng.uniform(0.2, 1.0)
            if symmetric:
                e = np.zeros(2)
                e[rng.integers(2)] = _sign(rng)
                rho, w = r * rng.uniform(1.1, 3.0), rng.uniform(0.0, 1.0)
                p0, v0 = c + rho * e, -w * e  # moving straight at the centre
                U_ = rng.uniform(0.3, 3.0)
                lo, hi = np.full(2, -U_), np.full(2, U_)
                u_nom = -rng.uniform(0.0, 3.0) * e
            else:
                th = rng.uniform(-np.pi, np.pi)
                p0 = c + r * rng.uniform(0.8, 2.5) * np.array([np.cos(th), np.sin(th)])
                v0 = (c - p0) * rng.uniform(0.0, 2.0) + 0.3 * rng.standard_normal(2)
            x0 = np.concatenate([p0, v0])
            cb = _circle_h(c, r, 1.0)

            def f(X, U):
                p0_, p1_, v0_, v1_ = (X[..., i] for i in range(4))
                return _stack(
                    p0_ + dt * v0_, p1_ + dt * v1_, v0_ + dt * U[..., 0], v1_ + dt * U[..., 1]
                )

            def h(X):
                return cb(X[..., :2])

            h_of = _circle_h_of(c, r, 1.0)
            dtf = float(dt)

            def step_of(sx, su):
                def step(x, u, k):
                    p0_, p1_, v0_, v1_ = x[0] / sx, x[1] / sx, x[2] / sx, x[3] / sx
                    return np.array(
                        [sx * (p0_ + dtf * v0_), sx * (p1_ + dtf * v1_),
                         sx * (v0_ + dtf * (u[0] / su)), sx * (v1_ + dtf * (u[1] / su))]
                    )  # fmt: skip

                return step

    elif family == "ctrlaff":
        nx = 2
        dt = rng.uniform(0.05, 0.5)
        a = rng.uniform(0.3, 1.5, 4) * rng.choice([-1.0, 1.0], 4)
        ang = rng.uniform(-np.pi, np.pi)
        n0, n1 = np.cos(ang), np.sin(ang)
        d = rng.uniform(-0.5, 1.0)
        lo, hi = _box(rng, nu, (0.05, 2.0), (0.05, 2.0))

        def f(X, U):
            x1, x2 = X[..., 0], X[..., 1]
            g = [
                (a[0] * np.cos(x1), a[1] * x1 * x2 + 0.1),
                (a[2] * np.sin(x2), a[3] * np.cos(x1 * x2)),
            ]
            out0 = x1 + dt * x2 + sum(g[i][0] * U[..., i] for i in range(nu))
            out1 = x2 - dt * np.sin(x1) + sum(g[i][1] * U[..., i] for i in range(nu))
            return _stack(out0, out1)

        def h(X):
            return d - (n0 * X[..., 0] + n1 * X[..., 1])

        h_of = _half_plane_h_of(n0, n1, d)
        dtf = float(dt)
        a0, a1, a2, a3 = (float(v) for v in a)

        def step_of(sx, su):
            if nu == 1:

                def step(x, u, k):
                    x1, x2, w0 = x[0] / sx, x[1] / sx, u[0] / su
                    return np.array(
                        [sx * (x1 + dtf * x2 + a0 * math.cos(x1) * w0),
                         sx * (x2 - dtf * math.sin(x1) + (a1 * x1 * x2 + 0.1) * w0)]
                    )  # fmt: skip

            else:

                def step(x, u, k):
                    x1, x2, w0, w1 = x[0] / sx, x[1] / sx, u[0] / su, u[1] / su
                    return np.array(
                        [sx * (x1 + dtf * x2 + (a0 * math.cos(x1) * w0 + a2 * math.sin(x2) * w1)),
                         sx * (x2 - dtf * math.sin(x1)
                               + ((a1 * x1 * x2 + 0.1) * w0 + a3 * math.cos(x1 * x2) * w1))]
                    )  # fmt: skip

            return step

        x0 = rng.uniform(-1.0, 1.0, 2)

    else:  # pragma: no cover
        raise ValueError(family)

    return Case(
        family=family, nu=nu, nx=nx, gammas=g, f_unit=f, h_unit=h, x0_unit=np.asarray(x0, float),
        u_nom_unit=np.asarray(u_nom, float), lo_unit=np.asarray(lo, float),
        hi_unit=np.asarray(hi, float), sx=sx, su=su, sh=sh, params=params,
        step_of=functools.cache(step_of), h_of=h_of, fns_for=(f, h),
    )  # fmt: skip


@st.composite
def case_args(draw, symmetric_ok: bool):
    return dict(
        seed=draw(st.integers(0, 2**32 - 1)),
        symmetric=draw(st.booleans()) if symmetric_ok else False,
        sx=draw(st.sampled_from(SCALES)),
        su=draw(st.sampled_from(SCALES)),
        sh=draw(st.sampled_from(SCALES)),
    )


def _exact(case: Case) -> tuple[np.ndarray, float, float]:
    """The grid's rows, ``R = max |row|`` and the best row."""
    with np.errstate(over="ignore", invalid="ignore"):
        rows = case.true_row(case.grid())
    R = float(np.max(np.abs(rows)))
    return rows, R, float(np.max(rows))


def _row_at(case: Case, u: np.ndarray) -> float:
    return float(case.true_row(np.asarray(u, dtype=float)[None, :])[0])


def _outcome(res: dtcbf.FilterResult) -> str:
    if res.feasible:
        return "feasible"
    if res.status is dtcbf.Status.INFEASIBLE:
        return "infeasible"
    if NO_FEASIBLE_FOUND is not None and res.status is NO_FEASIBLE_FOUND:
        return "not-found"
    return str(res.status.value)


# ---------------------------------------------------------------------------------------------
# sanity of the hand-written rows
# ---------------------------------------------------------------------------------------------


def test_hand_rows_match_closed_forms():
    # exp: psi1 = s (L - x - sum a e^{bu}) - (1 - g) s (L - x)
    case = make_case("exp", 2, 7)
    (x,), U = case.x0_unit, np.array([[0.3, -0.2]])
    a_terms = case.f_unit(np.array([0.0]), U)[0, 0]  # sum a_i exp(b_i u_i)
    hx = float(case.h_unit(np.array([x])))
    expected = float(case.h_unit(np.array([x + a_terms]))) - (1 - case.gammas[0]) * hx
    assert case.true_row(U)[0] == pytest.approx(expected, rel=1e-13)
    # the circle: x = (-1, 0), h = |x|^2 - 0.25, gamma 0.5 -> psi1(u = 0) = 0.375
    c = make_case("circle", 2, 1)
    c.f_unit = lambda X, U: X + U
    c.h_unit = _circle_h([0.0, 0.0], 0.5, 1.0)
    c.x0_unit, c.gammas = np.array([-1.0, 0.0]), (0.5,)
    assert c.true_row(np.zeros((1, 2)))[0] == pytest.approx(0.375, rel=1e-14)
    assert c.true_row(np.array([[1.0, 0.0]]))[0] == pytest.approx(-0.625, rel=1e-14)
    # rescaling: rows in physical units are sh times the unit rows
    s = make_case("trig", 2, 3, sx=1e7, su=1e-14, sh=1e14)
    u0 = make_case("trig", 2, 3)
    Uu = u0.grid()[::97]
    np.testing.assert_allclose(s.true_row(Uu * 1e-14), 1e14 * u0.true_row(Uu), rtol=1e-9)
    # relative degree 2: a double integrator with h = 1 - p, the psi chain written term by term
    d = make_case("dblint", 1, 5)
    dt = 0.2
    d.f_unit = lambda X, U: _stack(X[..., 0] + dt * X[..., 1], X[..., 1] + dt * U[..., 0])
    d.h_unit = lambda X: 1.0 - X[..., 0]
    d.x0_unit, d.gammas = np.array([0.3, 0.5]), (0.4, 0.3)
    g1, g2 = d.gammas
    p, v, u = 0.3, 0.5, 0.7
    h0 = 1 - p
    h1 = 1 - p - dt * v
    h2 = 1 - p - 2 * dt * v - dt**2 * u
    closed = (h2 - h1 + g1 * h1) - (h1 - h0 + g1 * h0) + g2 * (h1 - h0 + g1 * h0)
    assert d.true_row(np.array([[u]]))[0] == pytest.approx(closed, rel=1e-13)


#: units (sx, su, sh) under which the per-sample forms are compared with the vectorised ones
CHECK_SCALES = [(1.0, 1.0, 1.0), (1e-7, 1e7, 1e-14), (1e14, 1e-14, 1e7), (1e-14, 1e14, 1e14)]


def _close(a, b, what: str) -> None:
    """Equal to rounding: ``rtol = 1e-13``, and ``1e-13`` of the batch's magnitude where a
    value is a cancellation (a barrier near its zero)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert np.isfinite(a).all() and np.isfinite(b).all(), what
    np.testing.assert_allclose(
        a, b, rtol=1e-13, atol=1e-13 * float(np.max(np.abs(b))), err_msg=what
    )


def test_step_and_barrier_agree_with_the_vectorised_forms():
    """The filter's (per-sample) step and barrier are the same maps as the grid's vectorised
    ones, for every family and units, along two steps of the rollout from ``x0`` and at random
    states; the step returns a float vector of shape ``(nx,)``, the barrier a float."""
    rng = np.random.default_rng(2024)
    kinds: Counter[str] = Counter()
    for family, nu in FAMILIES:
        for seed in range(6):
            for sx, su, sh in CHECK_SCALES:
                case = make_case(family, nu, seed, symmetric=seed % 2 == 0, sx=sx, su=su, sh=sh)
                step, h = case.sample_fns()
                kinds[f"{family}-{case.h_of.__qualname__.split('.')[0]}"] += 1
                grid = case.grid()
                U = np.vstack(
                    [grid[:: max(1, grid.shape[0] // 7)], rng.uniform(case.lo, case.hi, (4, nu))]
                )
                # x0 itself, then states within one unit of it
                offsets = case.sx * rng.uniform(-1.0, 1.0, (U.shape[0], case.nx))
                offsets[:4] = 0.0
                X0 = case.x0 + offsets
                X1 = case.f(X0, U)
                X2 = case.f(X1, U)
                where = f"{case!r}"
                for X, Xn in ((X0, X1), (X1, X2)):
                    outs = [step(X[i], U[i], i) for i in range(U.shape[0])]
                    for o in outs:
                        assert isinstance(o, np.ndarray) and o.dtype == np.float64, where
                        assert o.shape == (case.nx,), where
                    _close(np.array(outs), Xn, f"step: {where}")
                for X in (X0, X1, X2):
                    hs = [h(X[i]) for i in range(X.shape[0])]
                    assert all(isinstance(v, float) for v in hs), where
                    _close(hs, case.h(X), f"h: {where}")
    # both barriers of the trig family were compared
    assert kinds["trig-_circle_h_of"] and kinds["trig-_half_plane_h_of"], dict(kinds)


def test_filters_of_every_family_run_on_the_compiled_engine(monkeypatch, engine):
    """With ``DTCBF_ENGINE`` unset (a user's default) or ``"auto"``, a filter built by
    :meth:`Case.make_filter` compiles: every family's step and barrier is plain math Numba
    accepts, and the compiled rows agree with the host's at the first solve (the evaluator
    keeps the compiled engine)."""
    if engine == "host":
        pytest.skip("checks the default engine (DTCBF_ENGINE unset): the [compiled] copy")
    monkeypatch.delenv("DTCBF_ENGINE", raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", dtcbf.EngineWarning)
        for i, (family, nu) in enumerate(FAMILIES):  # one compilation (~1 s) per family
            if i % 2:
                monkeypatch.setenv("DTCBF_ENGINE", "auto")
            else:
                monkeypatch.delenv("DTCBF_ENGINE", raising=False)
            sx, su, sh = CHECK_SCALES[i % len(CHECK_SCALES)]
            case = make_case(family, nu, 11 + i, symmetric=True, sx=sx, su=su, sh=sh)
            flt = case.make_filter()
            assert flt.engine == "compiled", case
            flt.solve(case.x0, case.u_nom)
            assert flt.engine == "compiled", case


def test_generator_is_not_vacuous():
    """Over a fixed seeded sample of every family (unit scale): safe-at-nominal, active (the
    clipped nominal violates the row, yet a safe input exists) and infeasible cases all occur,
    symmetric starts included."""
    for family, nu in FAMILIES:
        kinds: Counter[str] = Counter()
        for seed in range(150):
            case = make_case(family, nu, seed, symmetric=(seed % 2 == 0))
            rows, R, best = _exact(case)
            nom = _row_at(case, np.clip(case.u_nom, case.lo, case.hi))
            if best < 0:
                kinds["infeasible"] += 1
            elif nom >= 0:
                kinds["nominal-safe"] += 1
            else:
                kinds["active"] += 1
            if best >= COMFORT * R and nom < 0:
                kinds["comfortably-active"] += 1
        for k in ("nominal-safe", "active", "infeasible", "comfortably-active"):
            assert kinds[k] >= 2, (family, nu, dict(kinds))
    for nu in (1, 2):
        kinds = Counter()
        for seed in range(40):
            case = make_case("circle", nu, seed, symmetric=True)
            assert case.params["symmetric"]
            rows, R, best = _exact(case)
            nom = _row_at(case, np.clip(case.u_nom, case.lo, case.hi))
            kinds["active" if best >= 0 and nom < 0 else "other"] += 1
        assert kinds["active"] >= 5, dict(kinds)


# ---------------------------------------------------------------------------------------------
# the properties
# ---------------------------------------------------------------------------------------------


def _solve(case: Case, engine: str | None) -> dtcbf.FilterResult:
    """One step of ``case``'s filter, on the engine of the test's copy: the ``[compiled]``
    copy fails where the filter runs on the host (its functions did not compile, or its
    compiled rows disagreed with the host's at the first solve)."""
    flt = case.make_filter()
    if engine is not None:
        assert flt.engine == engine, f"{case!r}: built on the {flt.engine} engine"
    res = flt.solve(case.x0, case.u_nom)
    if engine is not None:
        assert flt.engine == engine, f"{case!r}: on the {flt.engine} engine after a solve"
    return res


def _check_two_sided(case: Case, res: dtcbf.FilterResult) -> None:
    rows, R, best = _exact(case)
    assume(np.isfinite(R) and R > 0)
    outcome = _outcome(res)
    event(f"{case.family}-nu{case.nu}: {outcome}")
    u = np.asarray(res.u, dtype=float)
    if res.feasible:
        width = case.hi - case.lo
        assert np.all(u >= case.lo - 1e-12 * width) and np.all(u <= case.hi + 1e-12 * width), (
            f"u = {u} outside [{case.lo}, {case.hi}]"
        )
        row = _row_at(case, u)
        assert row >= -FEASIBLE_TOL * R, (
            f"reported feasible but the true row at u = {u} is {row:.6g} (R = {R:.3g})"
        )
        nom = _row_at(case, np.clip(case.u_nom, case.lo, case.hi))
        if nom < 0:
            event(f"{case.family}-nu{case.nu}: constraint active")
    if res.status is dtcbf.Status.INFEASIBLE:
        j = int(np.argmax(rows))
        assert best < PROOF_TOL * R, (
            f"claimed infeasible ({res.diagnosis}) but u = {case.grid()[j]} gives row "
            f"{best:.6g} (R = {R:.3g})"
        )
    if NO_FEASIBLE_FOUND is not None and res.status is NO_FEASIBLE_FOUND:
        assert not res.feasible
    if best >= COMFORT * R:
        j = int(np.argmax(rows))
        assert res.feasible, (
            f"not found ({res.status}, {res.diagnosis}): u = {case.grid()[j]} gives row "
            f"{best:.6g} = {best / R:.3g} R"
        )


@pytest.mark.parametrize(("family", "nu"), FAMILIES, ids=[f"{f}-nu{n}" for f, n in FAMILIES])
@_examples(300)
@given(data=st.data())
def test_verdict_is_true_both_ways(family, nu, data, engine):
    args = data.draw(case_args((family, nu) in SYMMETRIC), label="case")
    case = make_case(family, nu, **args)
    res = _solve(case, engine)
    _check_two_sided(case, res)


@pytest.mark.parametrize(("family", "nu"), FAMILIES, ids=[f"{f}-nu{n}" for f, n in FAMILIES])
@_examples(100)
@given(data=st.data())
def test_verdict_and_u_do_not_depend_on_the_units_of_h(family, nu, data, engine):
    args = data.draw(case_args((family, nu) in SYMMETRIC), label="case")
    case = make_case(family, nu, **args)
    base = _solve(case, engine)
    width = case.hi - case.lo
    event(f"{family}-nu{nu}: {_outcome(base)}")
    for factor in H_FACTORS:
        other = case.rescaled_h(factor)
        res = _solve(other, engine)
        assert (res.feasible, res.status) == (base.feasible, base.status), (
            f"h x {factor:.3g}: {res.status} (feasible={res.feasible}) vs {base.status} "
            f"(feasible={base.feasible}); {res.diagnosis} / {base.diagnosis}"
        )
        assert np.all(np.abs(res.u - base.u) <= 1e-6 * width), (
            f"h x {factor:.3g}: u = {res.u} vs {base.u}"
        )


@pytest.mark.parametrize(("family", "nu"), FAMILIES, ids=[f"{f}-nu{n}" for f, n in FAMILIES])
@_examples(3)  # each example compiles a filter (~1.5 s): 42 in all
@given(data=st.data())
def test_both_engines_give_one_verdict(family, nu, data, engine):
    """The same step on the compiled and the host engine (issue 22, item 4): the same status,
    the same QP count and starts, and ``u`` equal to the rows' rounding (1e-9 of the box: the
    two engines' rows differ in the last bits, NumPy's functions against the compiled ones)."""
    if engine != "compiled":
        pytest.skip("compares both engines: runs once, in the [compiled] copy")
    args = data.draw(case_args((family, nu) in SYMMETRIC), label="case")
    case = make_case(family, nu, **args)
    a = case.make_filter("compiled").solve(case.x0, case.u_nom)
    b = case.make_filter("host").solve(case.x0, case.u_nom)
    event(f"{family}-nu{nu}: {_outcome(a)}")
    assert (a.status, a.feasible, a.policy) == (b.status, b.feasible, b.policy), (
        f"compiled {a.status} ({a.diagnosis}) vs host {b.status} ({b.diagnosis})"
    )
    assert (a.iterations, a.starts) == (b.iterations, b.starts), (
        f"QPs/starts: compiled {a.iterations}/{a.starts}, host {b.iterations}/{b.starts}"
    )
    width = case.hi - case.lo
    assert np.all(np.abs(a.u - b.u) <= 1e-9 * width), f"u: compiled {a.u}, host {b.u}"
