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

from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, event, given, settings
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
COMFORT = 1e-2  # a grid row >= COMFORT * R must be found


def _examples(cap: int) -> settings:
    """The profile's example count, capped (CI's profile runs 1000 per property)."""
    return settings(max_examples=min(settings().max_examples, cap))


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

    def make_filter(self) -> dtcbf.SafetyFilter:
        system = dtcbf.DiscreteSystem(lambda x, u, k: self.f(x, u), nx=self.nx, nu=self.nu)
        barrier = dtcbf.Barrier(lambda x: float(self.h(x)), name="h")
        cbf = dtcbf.HighOrderCBF(barrier, gammas=self.gammas)
        return dtcbf.SafetyFilter(system, [cbf], u_min=self.lo, u_max=self.hi)


def _stack(*cols):
    return np.stack(np.broadcast_arrays(*cols), axis=-1)


def _box(rng, nu, lo=(0.2, 2.0), hi=(0.2, 2.0)):
    return -rng.uniform(*lo, nu), rng.uniform(*hi, nu)


def _sign(rng):
    return float(rng.choice([-1.0, 1.0]))


def _circle_h(c, r, sigma):
    c0, c1 = float(c[0]), float(c[1])
    return lambda X: sigma * ((X[..., 0] - c0) ** 2 + (X[..., 1] - c1) ** 2 - r**2)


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

        x0 = np.array([rng.uniform(0.1, 2.0) * L * _sign(rng)])

    elif family == "trig":
        nx = 2
        ang = rng.uniform(-np.pi, np.pi)
        n0, n1 = np.cos(ang), np.sin(ang)
        d = rng.uniform(-0.5, 1.0)
        if rng.random() < 0.5:

            def h(X):
                return d - (n0 * X[..., 0] + n1 * X[..., 1])

        else:
            h = _circle_h(rng.uniform(-1, 1, 2), rng.uniform(0.2, 1.0), 1.0)
        x0 = rng.uniform(-1.0, 1.0, 2)
        if nu == 1:
            r = rng.uniform(0.1, 1.0)
            lo, hi = _box(rng, 1, (0.3, np.pi), (0.3, np.pi))
            u_nom = rng.uniform(-np.pi, np.pi, 1)

            def f(X, U):
                return _stack(X[..., 0] + r * np.cos(U[..., 0]), X[..., 1] + r * np.sin(U[..., 0]))

        else:
            lo = np.array([-rng.uniform(0.0, 1.0), -rng.uniform(0.3, np.pi)])
            hi = np.array([rng.uniform(0.2, 1.5), rng.uniform(0.3, np.pi)])
            u_nom = np.array([rng.uniform(-1.0, 2.0), rng.uniform(-np.pi, np.pi)])

            def f(X, U):
                v, th = U[..., 0], U[..., 1]
                return _stack(X[..., 0] + v * np.cos(th), X[..., 1] + v * np.sin(th))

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
        h = _circle_h(c, r, sigma)
        if dvec is None:

            def f(X, U):
                return _stack(X[..., 0] + U[..., 0], X[..., 1] + U[..., 1])

        else:
            d0, d1 = float(dvec[0]), float(dvec[1])

            def f(X, U):
                return _stack(X[..., 0] + d0 * U[..., 0], X[..., 1] + d1 * U[..., 0])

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

        x0 = rng.uniform(-1.0, 1.0, 2)

    else:  # pragma: no cover
        raise ValueError(family)

    return Case(
        family=family, nu=nu, nx=nx, gammas=g, f_unit=f, h_unit=h, x0_unit=np.asarray(x0, float),
        u_nom_unit=np.asarray(u_nom, float), lo_unit=np.asarray(lo, float),
        hi_unit=np.asarray(hi, float), sx=sx, su=su, sh=sh, params=params,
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


def test_step_and_barrier_agree_with_the_vectorised_forms():
    """The filter's (per-sample) step and barrier are the same functions as the grid's."""
    for family, nu in FAMILIES:
        case = make_case(family, nu, 11, sx=1e-7, su=1e7, sh=1e-14)
        U = case.grid()[:: max(1, case.grid().shape[0] // 7)]
        X1 = case.f(np.broadcast_to(case.x0, (U.shape[0], case.nx)), U)
        for i in range(U.shape[0]):
            np.testing.assert_allclose(case.f(case.x0, U[i]), X1[i], rtol=1e-15, atol=0)
            assert float(case.h(X1[i])) == pytest.approx(case.h(X1)[i], rel=1e-15, abs=0)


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
def test_verdict_is_true_both_ways(family, nu, data):
    args = data.draw(case_args((family, nu) in SYMMETRIC), label="case")
    case = make_case(family, nu, **args)
    res = case.make_filter().solve(case.x0, case.u_nom)
    _check_two_sided(case, res)


@pytest.mark.parametrize(("family", "nu"), FAMILIES, ids=[f"{f}-nu{n}" for f, n in FAMILIES])
@_examples(100)
@given(data=st.data())
def test_verdict_and_u_do_not_depend_on_the_units_of_h(family, nu, data):
    args = data.draw(case_args((family, nu) in SYMMETRIC), label="case")
    case = make_case(family, nu, **args)
    base = case.make_filter().solve(case.x0, case.u_nom)
    width = case.hi - case.lo
    event(f"{family}-nu{nu}: {_outcome(base)}")
    for factor in H_FACTORS:
        other = case.rescaled_h(factor)
        res = other.make_filter().solve(other.x0, other.u_nom)
        assert (res.feasible, res.status) == (base.feasible, base.status), (
            f"h x {factor:.3g}: {res.status} (feasible={res.feasible}) vs {base.status} "
            f"(feasible={base.feasible}); {res.diagnosis} / {base.diagnosis}"
        )
        assert np.all(np.abs(res.u - base.u) <= 1e-6 * width), (
            f"h x {factor:.3g}: u = {res.u} vs {base.u}"
        )
