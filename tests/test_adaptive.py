"""Tests of the adaptive DT-CBF (paper Sec. IV, eq. (22)-(25), Definition 8, Theorem 2) and of
problem (31) of Sec. V-E on the stand-in arm.

1. Exactness: on random arm instances the library's solution of (31) (``make_adaptive``) is
   compared with an independent general NLP solve of (31) written here from the paper's
   formulas (SciPy SLSQP), and the library's point is checked against that formulation.
2. Theorem 2 (Hypothesis): on random LTI plants with an output of relative degree 2 or 3, every
   feasible step keeps ``h >= 0``, every ``psi_i(x_k, Gamma_k) >= 0`` and the gains in range.
3. Unit tests: layout, the auxiliary chain (22), composition with other blocks, validation.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from math import pi

import numpy as np
import pytest
from hypothesis import assume, event, given, target
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.linalg import null_space
from scipy.optimize import minimize

import dtcbf
from dtcbf.experiments.adaptive import Config, make_adaptive, make_fixed
from dtcbf.experiments.arm import ArmSetup, build_system

# ==============================================================================================
# 1. Problem (31) against an independent NLP
# ==============================================================================================
# Constants of Sec. V-E as the paper (and SPEC.md Sec. 2) state them, written out here rather
# than read from Config, so that a wrong default in the library shows up as a mismatch.
Q1_MAX = 3 * pi / 5  # h1 = 3pi/5 - q1
GAMMA1_STAR, GAMMA2_STAR = 0.8, 0.05
GAMMA_MIN, GAMMA_MAX = 1e-3, 1 - 1e-3
GAMMA2_LO, GAMMA2_HI = 1e-6, 1 - 1e-6  # strict 0 < gamma2 < 1
BETA1, BETA2 = 0.2, 0.5
C3 = 1.0
P1, P2, P3, P4 = 1e-8, 1.0, 1.0, 1.0
U_LO = np.array([np.nan, -1600.0, -800.0])  # u1_min set per instance
U_HI = np.array([400.0, 1400.0, 1000.0])
# The filter returns the optimum of the rows tightened by its back-off, margin * tol (normalised
# rows, scaled variables; FilterOptions.margin). The cost comparison uses a reference tightened
# by the same amount (see test_problem31_cost).
FILTER_BACKOFF = dtcbf.FilterOptions().margin * dtcbf.FilterOptions().tol

SYSTEM = build_system(ArmSetup())
N_INSTANCES = 45


def h1(x: np.ndarray) -> float:
    return Q1_MAX - x[0]


@dataclass
class Problem31:
    """Problem (31) at one state, from the paper's formulas (independent of dtcbf.constraints.adaptive).

    Decision vector ``z = (u1, u2, u3, v, gamma2, delta)``.
    """

    x: np.ndarray
    u_nom: np.ndarray
    g1: float  # gamma_1(k), the auxiliary state
    u1_min: float

    def __post_init__(self) -> None:
        self.lo = U_LO.copy()
        self.lo[0] = self.u1_min
        self.hi = U_HI.copy()
        # Comparison scale: half the input range for u (a relative error of the input range),
        # 0.1 for v (its typical size), 1 for gamma2 and delta. The same D the filter uses.
        self.D = np.concatenate([(self.hi - self.lo) / 2, [0.1, 1.0, 1.0]])
        self.W = np.array([P1, P1, P1, P2, P4, P3])
        self.target = np.concatenate([self.u_nom, [0.0, GAMMA2_STAR, 0.0]])
        self.h0 = h1(self.x)
        x1 = SYSTEM.step(self.x, np.zeros(3))
        self.h1_next = h1(x1)  # h(x_{k+1}) does not depend on u_k (relative degree 2)
        self.norm_c = self.grad_norms()  # constant for the affine rows

    # -- the formulation ----------------------------------------------------------------------
    def psi1(self, h_now: float, h_next: float, gamma: float) -> float:
        """``psi_1(x, gamma) = h(x_next) - h(x) + gamma h(x)`` (eq. (23), linear alpha)."""
        return h_next - h_now + gamma * h_now

    def rows(self, z: np.ndarray) -> np.ndarray:
        """``[psi2 (31b), DT-CBF on H1, DT-CBF on H2 (31c), delta - CLF decrease (31d)]``."""
        u, v, g2, delta = z[:3], z[3], z[4], z[5]
        x1 = SYSTEM.step(self.x, u)
        x2 = SYSTEM.step(x1, np.zeros(3))  # any input: h(x_{k+2}) does not read u_{k+1}
        g1 = self.g1
        psi1_k = self.psi1(self.h0, h1(x1), g1)
        psi1_k1 = self.psi1(h1(x1), h1(x2), g1 + v)  # gamma_1(k+1) = gamma_1(k) + v
        psi2 = psi1_k1 - psi1_k + g2 * psi1_k
        H1_now, H1_next = g1 - GAMMA_MIN, (g1 + v) - GAMMA_MIN
        H2_now, H2_next = GAMMA_MAX - g1, GAMMA_MAX - (g1 + v)
        cbf_H1 = H1_next - H1_now + BETA1 * H1_now
        cbf_H2 = H2_next - H2_now + BETA2 * H2_now
        V_now, V_next = (g1 - GAMMA1_STAR) ** 2, (g1 + v - GAMMA1_STAR) ** 2
        clf = delta - (V_next - V_now + C3 * g1**2)  # literal reading: c3 ||gamma_1k||^2
        return np.array([psi2, cbf_H1, cbf_H2, clf])

    def cost(self, z: np.ndarray) -> float:
        return float(np.sum(self.W * (z - self.target) ** 2))

    def grad_norms(self, z: np.ndarray | None = None) -> np.ndarray:
        """Row gradient norms in D-scaled variables at z. The first three rows are affine
        (their norms, by central differences of one scaled unit, are exact and constant);
        the CLF row's is analytic."""
        if z is None:
            zc = np.concatenate([(self.lo + self.hi) / 2, [0.0, GAMMA2_STAR, 0.0]])
            J = np.empty((4, 6))
            for i in range(6):
                e = np.zeros(6)
                e[i] = self.D[i]
                J[:, i] = (self.rows(zc + e) - self.rows(zc - e)) / 2
            return np.linalg.norm(J, axis=1)
        n = self.norm_c.copy()
        n[3] = np.hypot(2 * (self.g1 + z[3] - GAMMA1_STAR) * self.D[3], self.D[5])
        return n

    def normalised_rows(self, z: np.ndarray) -> np.ndarray:
        """Rows divided by their gradient norm in D-scaled variables at z."""
        return self.rows(z) / self.grad_norms(z)

    def in_bounds(self, z: np.ndarray) -> bool:
        return bool(np.all(z[:3] >= self.lo) and np.all(z[:3] <= self.hi)) and (
            GAMMA2_LO <= z[4] <= GAMMA2_HI
        )

    # -- the reference solve -----------------------------------------------------------------
    def solve(self, rng: np.random.Generator, backoff: float = 0.0) -> np.ndarray | None:
        """SLSQP on (31), rows optionally tightened by ``backoff`` (normalised units).

        Variables are whitened by the cost, ``s = sqrt(W) z``, so the cost is
        ``||s - s_target||^2`` (with P1 = 1e-8 the unwhitened cost is flat in u and SLSQP stops
        early along it); rows are divided by constant norms so affine rows stay affine.
        Several starts; the best feasible result is kept. ``None`` when none is feasible.
        """
        S = np.sqrt(self.W)
        st_ = S * self.target
        nc = self.norm_c.copy()
        nc[3] = 1.0

        def cons(s):
            z = s / S
            g = self.rows(z)
            if backoff:
                g = g - backoff * self.grad_norms(z)
            return g / nc

        def cons_jac(s, eps=1e-4):
            out = np.empty((4, 6))
            for i in range(6):
                e = np.zeros(6)
                e[i] = eps
                out[:, i] = (cons(s + e) - cons(s - e)) / (2 * eps)
            return out

        bounds = [(S[i] * self.lo[i], S[i] * self.hi[i]) for i in range(3)] + [
            (None, None),
            (S[4] * GAMMA2_LO, S[4] * GAMMA2_HI),
            (None, None),
        ]
        starts = [
            np.concatenate([np.clip(self.u_nom, self.lo, self.hi), [0.0, GAMMA2_STAR, 0.0]]),
            np.concatenate([(self.lo + self.hi) / 2, [0.0, 0.5, 1.0]]),
        ]
        starts += [
            np.concatenate(
                [rng.uniform(self.lo, self.hi), [rng.uniform(-0.1, 0.1), rng.uniform(0, 1), 1.0]]
            )
            for _ in range(4)
        ]
        best = None
        for j, z0 in enumerate(starts):
            if j >= 2 and best is not None:
                break  # the random starts are only a fallback for an SLSQP failure
            r = minimize(
                lambda s: float(np.sum((s - st_) ** 2)),
                S * z0,
                jac=lambda s: 2 * (s - st_),
                method="SLSQP",
                bounds=bounds,
                constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                options={"ftol": 1e-16, "maxiter": 2000},
            )
            ok = np.min(cons(r.x)) >= -1e-12
            if ok and (best is None or r.fun < best.fun):
                best = r
        return None if best is None else best.x / S

    def max_psi2(self, gammas: tuple[float, float] | None = None) -> float:
        """Largest normalised psi2 over the bounds (fixed gains when ``gammas`` is given).

        psi2 is affine in ``(u, v, gamma2)`` (h(x_{k+2}) is affine in u for the momentum step
        (27)/(28), checked below), so its maximum over the box (v limited by (31c)) is at a
        vertex: an exact certificate of (in)feasibility of (31b).
        """
        if gammas is None:
            g1 = self.g1
            v_rng = (-BETA1 * (g1 - GAMMA_MIN), BETA2 * (GAMMA_MAX - g1))
            g2_rng = (GAMMA2_LO, GAMMA2_HI)
            prob = self
        else:
            prob = Problem31(self.x, self.u_nom, gammas[0], self.u1_min)
            v_rng, g2_rng = (0.0, 0.0), (gammas[1], gammas[1])
        corners = itertools.product(*zip(prob.lo, prob.hi), v_rng, g2_rng)
        vals = [prob.rows(np.array([*c, 0.0]))[0] for c in corners]
        # affinity check of psi2 in u on two random segments
        rng = np.random.default_rng(0)
        for _ in range(2):
            a, b = (np.concatenate([rng.uniform(prob.lo, prob.hi), [0, 0.5, 0]]) for _ in "ab")
            mid = prob.rows((a + b) / 2)[0]
            assert abs(mid - (prob.rows(a)[0] + prob.rows(b)[0]) / 2) <= 1e-12, (
                "psi2 is not affine in u on the arm: the vertex certificate does not apply"
            )
        return float(max(vals) / prob.norm_c[0])


def random_instance(rng: np.random.Generator, g1: float | None = None) -> Problem31:
    """A state near the joint-1 upper limit, mostly moving towards it, and a large u_nom."""
    q = np.array(
        [
            Q1_MAX - rng.uniform(0.003, 0.3),
            rng.uniform(-pi / 8, 3 * pi / 4),
            rng.uniform(-5 * pi / 12, pi),
        ]
    )
    qd = np.array([rng.uniform(-0.5, 2.5), rng.uniform(-1, 1), rng.uniform(-1, 1)])
    u_nom = rng.uniform(-3000.0, 3000.0, 3)
    g = float(rng.uniform(0.05, 0.95)) if g1 is None else g1
    return Problem31(np.concatenate([q, qd]), u_nom, g, float(rng.choice([-400.0, -300.0, -200.0])))


@dataclass
class Outcome:
    prob: Problem31
    lib: dtcbf.FilterResult
    fixed_feasible: bool
    ref: np.ndarray | None  # reference optimum of (31)
    ref_tight: np.ndarray | None  # reference optimum with the filter's back-off


@pytest.fixture(scope="module")
def arm_outcomes() -> list[Outcome]:
    rng = np.random.default_rng(31)
    cfg = Config()
    # the test's constants are the readings the experiment uses
    assert (cfg.gamma1_star, cfg.gamma2_star, cfg.betas, cfg.c3, cfg.P1) == (
        GAMMA1_STAR,
        GAMMA2_STAR,
        (BETA1, BETA2),
        C3,
        P1,
    )
    adaptive = {u: make_adaptive(cfg, SYSTEM, u) for u in (-400.0, -300.0, -200.0)}
    fixed = {u: make_fixed(cfg, SYSTEM, u) for u in (-400.0, -300.0, -200.0)}
    out = []
    for i in range(N_INSTANCES):
        # a third of the instances start at the paper's gamma_1(0) = gamma_1* = 0.8, the fixed
        # filter's gamma_1: there the adaptive filter differs only by adapting
        prob = random_instance(rng, GAMMA1_STAR if i % 3 == 0 else None)
        lib = adaptive[prob.u1_min].solve(
            prob.x, prob.u_nom, aux=((np.array([prob.g1]),),), commit=False
        )
        fix = fixed[prob.u1_min].solve(prob.x, prob.u_nom, commit=False)
        ref = prob.solve(rng) if lib.feasible else None
        tight = prob.solve(rng, FILTER_BACKOFF) if lib.feasible else None
        out.append(Outcome(prob, lib, fix.feasible, ref, tight))
    return out


def _feasible(outcomes: list[Outcome]) -> list[Outcome]:
    return [o for o in outcomes if o.lib.feasible]


def test_problem31_instances_cover_the_cases(arm_outcomes):
    """>= 30 compared instances, >= 5 of them infeasible for the fixed gains (0.8, 0.05)."""
    feas = _feasible(arm_outcomes)
    rescued = [o for o in feas if not o.fixed_feasible]
    assert len(feas) >= 30, f"only {len(feas)} feasible instances to compare"
    assert len(rescued) >= 5, f"only {len(rescued)} fixed-infeasible / adaptive-feasible instances"
    assert any(o.prob.g1 == GAMMA1_STAR for o in rescued), (
        "no rescued instance starting at gamma_1 = 0.8 (the fixed filter's gain)"
    )
    active = sum(
        abs(o.lib.extras["v1[h1]"]) > 1e-6 or o.lib.constraints["psi2[h1]"] < 1e-8 for o in feas
    )
    assert active >= 0.5 * len(feas), f"the barrier shaped only {active}/{len(feas)} solutions"


def test_problem31_matches_independent_nlp(arm_outcomes):
    """u, v, gamma2, delta agree with SLSQP on (31) to 1e-6 in scaled variables.

    Scaled: u by half its range (so 1e-6 of the input range, ~4e-4 N m), v by 0.1, gamma2 and
    delta by 1. Measured agreement is ~1e-8; the tolerance is set by the reference, not the
    library: SLSQP stops on a cost change of ftol = 1e-16 and the cost is flat along u
    (P1 = 1e-8), so its u is reliable to ~1e-8; the two library/reference costs agree to 1e-12.
    """
    for o in _feasible(arm_outcomes):
        assert o.ref is not None, f"the reference NLP found no feasible point; library: {o.lib.z}"
        assert_allclose(
            o.lib.z / o.prob.D,
            o.ref / o.prob.D,
            rtol=0,
            atol=1e-6,
            err_msg=f"library vs independent NLP of (31), z = (u, v, gamma2, delta), x = {o.prob.x}",
        )
        names = ["v1[h1]", "gamma2[h1]", "delta1[h1]"]
        assert_allclose(
            [o.lib.extras[n] for n in names],
            o.lib.z[3:],
            rtol=0,
            atol=0,
            err_msg="result.extras must name z = (u, v, gamma2, delta) in that order",
        )


def test_problem31_library_point_satisfies_independent_formulation(arm_outcomes):
    for o in _feasible(arm_outcomes):
        z = o.lib.z
        g = o.prob.normalised_rows(z)
        assert g.min() >= -1e-8, f"library point violates (31b-d) rows {g} (normalised)"
        assert o.prob.in_bounds(z), f"library point outside (31e-f): {z}"
        # the library's row values are the same functions
        assert_allclose(
            [
                o.lib.constraints[n]
                for n in ("psi2[h1]", "gamma1_min[h1]", "gamma1_max[h1]", "clf_gamma1[h1]")
            ],
            o.prob.rows(z),
            rtol=1e-9,
            atol=1e-13,
            err_msg="result.constraints differ from (31b-d) evaluated independently",
        )
        assert_allclose(
            o.lib.aux_next[0][0],
            [o.prob.g1 + z[3]],
            rtol=0,
            atol=1e-15,
            err_msg="aux_next must be gamma_1(k+1) = gamma_1(k) + v",
        )


def test_problem31_cost(arm_outcomes):
    """The library's cost is <= the reference's (+1e-9 relative) and not below the optimum.

    The filter keeps the active rows 1e-10 (normalised) inside the feasible set, which costs
    up to ~1e-9 relative: the upper bound is against the reference with that same back-off,
    the lower bound (no cheating by violating a row) against the plain reference.
    """
    for o in _feasible(arm_outcomes):
        c_lib, c_ref, c_tight = (o.prob.cost(z) for z in (o.lib.z, o.ref, o.ref_tight))
        assert c_lib <= c_tight * (1 + 1e-9) + 1e-15, (
            f"library cost {c_lib!r} > reference {c_tight!r} (same back-off) at x = {o.prob.x}"
        )
        assert c_lib >= c_ref * (1 - 1e-9) - 1e-15, (
            f"library cost {c_lib!r} below the optimum {c_ref!r} of (31)"
        )
        # within a hundred back-offs of the optimum (the back-off moves the active rows)
        assert c_lib <= c_ref * (1 + 100 * FILTER_BACKOFF), f"library cost {c_lib!r} vs {c_ref!r}"


def test_problem31_feasibility_is_decided_exactly(arm_outcomes):
    """Library infeasible <=> no point of (31) exists; fixed-gain infeasibility is certified."""
    for o in arm_outcomes:
        best = o.prob.max_psi2()
        if o.lib.feasible:
            assert best >= -1e-9, f"library feasible but max psi2 = {best} < 0"
        else:
            assert best < 0, f"library infeasible but psi2 reaches {best} >= 0 at x = {o.prob.x}"
            assert o.lib.diagnosis, "an infeasible step must carry a diagnosis"
        if not o.fixed_feasible:
            fixed_best = o.prob.max_psi2(gammas=(0.8, 0.05))
            assert fixed_best < 0, (
                f"fixed-gain filter reported infeasible, but psi2 reaches {fixed_best} >= 0"
            )


# ==============================================================================================
# 2. Theorem 2 on random LTI plants
# ==============================================================================================
STEPS = 30


@dataclass(frozen=True)
class LTICase:
    system: dtcbf.LinearSystem
    c: np.ndarray
    M: float
    m: int
    x0: np.ndarray
    u_nom: np.ndarray  # (STEPS, nu)
    u_min: np.ndarray | None
    u_max: np.ndarray | None
    gamma0: tuple[float, ...]
    betas: tuple[float, float]
    with_clf: bool
    params: dict  # the arguments of make_lti_case, to reproduce a failure

    def make_block(self) -> dtcbf.AdaptiveCBF:
        return dtcbf.AdaptiveCBF(
            dtcbf.half_space(self.c, self.M, name="h"),
            self.m,
            gamma0=self.gamma0,
            betas=self.betas,
            clf=dtcbf.GainCLF(targets=0.5) if self.with_clf else None,
        )

    def make_filter(self) -> dtcbf.SafetyFilter:
        return dtcbf.SafetyFilter(
            self.system, [self.make_block()], u_min=self.u_min, u_max=self.u_max
        )


def make_lti_case(
    *,
    seed: int,
    m: int,
    nx: int,
    nu: int,
    rho: float,
    h0: float,
    push: float,
    wiggle: float,
    bound: float | None,
    gamma0: tuple[float, ...],
    betas: tuple[float, float],
    with_clf: bool,
) -> LTICase | None:
    """``x+ = A x + B u``, ``y = c x`` of relative degree m: ``c A^i B = 0`` for ``i < m - 1``,
    ``max |c A^{m-1} B| = 1``.

    Built in a normal form hidden by a random change of coordinates ``x = T xi``: a chain
    ``xi_1 = y, .., xi_m`` (``xi_i+`` reads ``xi_j``, ``j <= i + 1``, with non-zero couplings on
    ``xi_{i+1}``; u enters ``xi_m`` only) and ``eta+ = Q eta + p y`` with ``rho(Q) < 1``. Stable
    zero dynamics keep the loop bounded while the barrier holds y at its limit (with unstable
    ones the state and u grow without bound along h = 0, and every solver drowns in rounding).

    ``x0`` has "zero velocities" (``c A^i x0 = c x0``, i < m), so with the chains started at rest
    ``psi_i(x0, Gamma_0) = gamma_1 ... gamma_i h0 > 0``: x0 is in every C_i of (24).
    """
    rng = np.random.default_rng(seed)
    nz = nx - m
    Axi = np.tril(rng.standard_normal((m, m)))
    Axi[np.arange(m - 1), np.arange(1, m)] = rng.choice([-1.0, 1.0], m - 1) * rng.uniform(
        0.3, 1.5, m - 1
    )
    Axi *= rho / max(np.max(np.abs(np.linalg.eigvals(Axi))), 1e-12)
    An = np.zeros((nx, nx))
    An[:m, :m] = Axi
    if nz:
        Q = rng.standard_normal((nz, nz))
        An[m:, m:] = Q * rng.uniform(0.0, 0.9) / max(np.max(np.abs(np.linalg.eigvals(Q))), 1e-12)
        An[:m, m:] = 0.3 * rng.standard_normal((m, nz))
        An[m:, 0] = rng.standard_normal(nz)
    if np.max(np.abs(np.linalg.eigvals(An))) > 0.995:
        return None
    Bn = np.zeros((nx, nu))
    Bn[m - 1] = rng.standard_normal(nu)
    T = np.linalg.qr(rng.standard_normal((nx, nx)))[0] * rng.uniform(0.5, 2.0, nx)
    Ti = np.linalg.inv(T)
    A, B = T @ An @ Ti, T @ Bn
    c = Ti[0] / np.linalg.norm(Ti[0])
    P = [np.linalg.matrix_power(A, i) for i in range(m)]
    gain = c @ P[m - 1] @ B
    if np.max(np.abs(gain)) < 1e-3:
        return None
    B /= np.max(np.abs(gain))
    gain = c @ P[m - 1] @ B
    for i in range(m - 1):
        assert np.max(np.abs(c @ P[i] @ B)) <= 1e-12, f"c A^{i} B must vanish (relative degree)"
    Z = null_space(np.array([c @ (P[i] - np.eye(nx)) for i in range(1, m)]))
    if Z.shape[1] == 0:
        return None
    x0 = Z @ (Z.T @ rng.standard_normal(nx))
    M = float(c @ x0 + h0)
    direction = gain / np.linalg.norm(gain)  # u along it raises y = c x after m steps
    u_nom = push * direction + wiggle * push * rng.standard_normal((STEPS, nu))
    lo = hi = None
    if bound is not None:
        lo, hi = -bound * push * np.ones(nu), bound * push * np.ones(nu)
    params = dict(
        seed=seed, m=m, nx=nx, nu=nu, rho=rho, h0=h0, push=push, wiggle=wiggle, bound=bound,
        gamma0=gamma0, betas=betas, with_clf=with_clf,
    )  # fmt: skip
    return LTICase(
        dtcbf.LinearSystem(A, B), c, M, m, x0, u_nom, lo, hi, gamma0, betas, with_clf, params
    )


def _betas(m: int, b_lo: float, b_hi: float) -> tuple[float, float]:
    """For m = 3 the gain gamma_1 has relative degree 2 and the two DT-CBFs (31c) with unequal
    betas can contradict each other (see test_gain_cbfs_can_conflict_for_m3); the family uses
    one beta there, so that unbounded-input runs must stay feasible."""
    return (b_lo, b_lo) if m == 3 else (b_lo, b_hi)


@st.composite
def lti_cases(draw):
    m = draw(st.sampled_from([2, 3]))
    gain = st.floats(0.05, 0.95)
    case = make_lti_case(
        seed=draw(st.integers(0, 2**32 - 1)),
        m=m,
        nx=draw(st.integers(m, 4)),
        nu=draw(st.integers(1, 2)),
        rho=draw(st.floats(0.5, 0.98)),
        h0=draw(st.floats(0.05, 2.0)),
        push=draw(st.floats(1.0, 20.0)),
        wiggle=draw(st.floats(0.0, 0.5)),
        bound=draw(st.none() | st.floats(0.05, 1.5)),
        gamma0=tuple(draw(st.lists(gain, min_size=m - 1, max_size=m - 1))),
        betas=_betas(m, draw(st.floats(0.05, 1.0)), draw(st.floats(0.05, 1.0))),
        with_clf=draw(st.booleans()),
    )
    assume(case is not None)
    return case


def random_lti_case(rng: np.random.Generator) -> LTICase | None:
    """The same family as :func:`lti_cases`, drawn from a NumPy generator."""
    m = int(rng.integers(2, 4))
    return make_lti_case(
        seed=int(rng.integers(2**32)),
        m=m,
        nx=int(rng.integers(m, 5)),
        nu=int(rng.integers(1, 3)),
        rho=float(rng.uniform(0.5, 0.98)),
        h0=float(rng.uniform(0.05, 2.0)),
        push=float(rng.uniform(1.0, 20.0)),
        wiggle=float(rng.uniform(0.0, 0.5)),
        bound=None if rng.random() < 0.5 else float(rng.uniform(0.05, 1.5)),
        gamma0=tuple(rng.uniform(0.05, 0.95, m - 1)),
        betas=_betas(m, float(rng.uniform(0.05, 1.0)), float(rng.uniform(0.05, 1.0))),
        with_clf=bool(rng.random() < 0.5),
    )


def run_lti(case: LTICase) -> dtcbf.Trajectory:
    return dtcbf.simulate(
        case.system, case.make_filter(), case.x0, steps=STEPS, nominal=lambda k, x: case.u_nom[k]
    )


def check_theorem2(case: LTICase, traj: dtcbf.Trajectory) -> int:
    """Theorem 2 on the leading run of feasible steps; returns its length n.

    If steps 0..n-1 satisfy (25) and (31c), x_0..x_n stay in every C_i of (24) and the gains
    in range. The psi's are evaluated here by (23) along the actual run, with the recorded
    gains: gamma_i(k) from ``values['gamma{i}[h]']`` (i < m), gamma_m(k) from
    ``extras['gamma{m}[h]']``.
    """
    m, blk = case.m, case.make_block()
    bad = np.flatnonzero(~traj.feasible)
    n = int(bad[0]) if bad.size else STEPS
    if case.u_min is None:
        # without input bounds (25) is met by u, (31c) by v, (31d) by delta: always feasible
        assert n == STEPS, f"unbounded input, yet step {n} infeasible: {traj.diagnosis[n]}"
    h = case.M - traj.x[: n + 1] @ case.c
    assert h[0] > 0
    assert h.min() >= -1e-9, f"h(x_k) = {h.min()} < 0 at k = {int(np.argmin(h))} (steps feasible)"
    gains = [traj.values[f"gamma{i}[h]"][:n] for i in range(1, m)]
    gm = traj.extras[f"gamma{m}[h]"][:n]
    for i, g in enumerate(gains, start=1):
        assert np.all(g >= blk.gamma_min - 1e-9) and np.all(g <= blk.gamma_max + 1e-9), (
            f"gamma_{i} left [{blk.gamma_min}, {blk.gamma_max}]: range {g.min()}..{g.max()}"
        )
    assert np.all(gm >= blk.gamma_m_bounds[0]) and np.all(gm <= blk.gamma_m_bounds[1]), (
        f"gamma_{m} outside {blk.gamma_m_bounds}: {gm.min()}..{gm.max()}"
    )
    assert_allclose(
        gains[0][:1], [case.gamma0[0]][:n], rtol=0, atol=0, err_msg="gamma_1(0) = gamma0"
    )
    # chain (22) along the run: gamma_{m-1}(k+1) = gamma_{m-1}(k) + v_{m-1}(k); for m = 3 the
    # second state of chain 1 is gamma_1(k+1) - gamma_1(k) and moves by v_1(k)
    v = [traj.extras[f"v{i}[h]"][:n] for i in range(1, m)]
    if n >= 2:
        assert_allclose(
            np.diff(gains[-1]), v[-1][:-1], rtol=0, atol=1e-12,
            err_msg=f"gamma_{m - 1}(k+1) != gamma_{m - 1}(k) + v_{m - 1}(k)",
        )  # fmt: skip
    if m == 3 and n >= 3:
        assert_allclose(
            np.diff(gains[0], 2), v[0][:-2], rtol=0, atol=1e-12,
            err_msg="chain (22) of gamma_1: second differences must equal v_1",
        )  # fmt: skip
    # psi_j(x_k, Gamma_k), j = 1..m, by (23) where the run has the values it needs
    all_g = gains + [gm]
    psi = h
    scale = max(1.0, float(np.abs(h).max()))
    for j in range(1, m + 1):
        K = min(len(psi) - 1, n)
        psi = psi[1 : K + 1] - psi[:K] + all_g[j - 1][:K] * psi[:K]
        if j < m:
            assert psi.min(initial=0.0) >= -1e-9 * scale, (
                f"psi_{j}(x_k, Gamma_k) = {psi.min()} < 0 at k = {int(np.argmin(psi))}: "
                f"C_{j} not forward invariant"
            )
        else:
            rows = traj.constraints[f"psi{m}[h]"][: len(psi)]
            assert_allclose(
                psi, rows, rtol=1e-8, atol=1e-10 * scale,
                err_msg="psi_m along the run differs from the filter's row (25)",
            )  # fmt: skip
    return n


def _active(traj: dtcbf.Trajectory) -> bool:
    return bool(np.any(np.abs(traj.u - traj.u_nom) > 1e-9))


@given(case=lti_cases())
def test_theorem2_forward_invariance(case):
    traj = run_lti(case)
    n = check_theorem2(case, traj)
    event(f"m = {case.m}")
    event("every step feasible" if n == STEPS else "some step infeasible")
    event("barrier active" if _active(traj) else "barrier never active")
    target(float(np.sum(np.abs(traj.u - traj.u_nom) > 1e-9)), label="active input entries")


def test_theorem2_runs_are_not_vacuous():
    """Most runs of the family need the filter and stay feasible throughout; all pass the check."""
    rng = np.random.default_rng(2023)
    runs = active_feasible = adapted = reached = 0
    by_m = {2: 0, 3: 0}
    while runs < 24:
        case = random_lti_case(rng)
        if case is None:
            continue
        runs += 1
        traj = run_lti(case)
        n = check_theorem2(case, traj)
        if n == STEPS and _active(traj):
            active_feasible += 1
            by_m[case.m] += 1
        g1 = traj.values["gamma1[h]"]
        adapted += bool(np.ptp(g1) > 1e-3)
        reached += bool(traj.barriers["h"].min() < 0.01 * case.params["h0"])
    assert active_feasible >= 0.6 * runs, f"only {active_feasible}/{runs} active, feasible runs"
    assert reached >= 0.3 * runs, f"h came within 1% of 0 in only {reached}/{runs} runs"
    assert min(by_m.values()) >= 3, f"active feasible runs per m: {by_m}"
    assert adapted >= 0.5 * runs, f"gamma_1 moved in only {adapted}/{runs} runs"


# ==============================================================================================
# 3. Unit tests
# ==============================================================================================
T = 0.1


def double_integrators(n: int = 1) -> dtcbf.LinearSystem:
    """``n`` decoupled double integrators, state ``(p_1..p_n, w_1..w_n)``."""
    I = np.eye(n)
    A = np.block([[I, T * I], [0 * I, I]])
    B = np.vstack([0 * I, T * I])
    return dtcbf.LinearSystem(A, B)


def triple_integrator() -> dtcbf.LinearSystem:
    A = np.array([[1.0, T, 0.0], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    return dtcbf.LinearSystem(A, np.array([[0.0], [0.0], [T]]))


def test_layout_m2_with_clf():
    blk = dtcbf.AdaptiveCBF(
        dtcbf.upper_limit(0, 1.0, name="h"), 2, gamma0=0.8, gamma_m_target=0.05, clf=dtcbf.GainCLF()
    )
    assert blk.n_extra == 3
    assert blk.extra_names == ["v1[h]", "gamma2[h]", "delta1[h]"]
    assert blk.row_names == ["psi2[h]", "gamma1_min[h]", "gamma1_max[h]", "clf_gamma1[h]"]
    spec = blk.extra_spec()
    assert_allclose(spec["lower"], [-np.inf, 1e-6, -np.inf], err_msg="extra lower bounds")
    assert_allclose(spec["upper"], [np.inf, 1 - 1e-6, np.inf], err_msg="extra upper bounds")
    assert_allclose(
        spec["target"], [0.0, 0.05, 0.0], err_msg="extra targets (gamma2* = gamma_m_target)"
    )
    aux = blk.initial_aux()
    assert len(aux) == 1
    assert_allclose(aux[0], [0.8], rtol=0, atol=0, err_msg="gamma1(0) = gamma0")


def test_layout_m3_without_clf():
    blk = dtcbf.AdaptiveCBF(dtcbf.upper_limit(0, 1.0, name="h"), 3, gamma0=(0.6, 0.3))
    assert blk.n_extra == 3
    assert blk.extra_names == ["v1[h]", "v2[h]", "gamma3[h]"]
    assert blk.row_names == [
        "psi3[h]",
        "gamma1_min[h]",
        "gamma1_max[h]",
        "gamma2_min[h]",
        "gamma2_max[h]",
    ]
    aux = blk.initial_aux()
    assert [a.shape for a in aux] == [(2,), (1,)], "chain i has m - i states"
    assert_allclose(aux[0], [0.6, 0.0], rtol=0, atol=0, err_msg="chain 1 starts at rest")
    assert_allclose(aux[1], [0.3], rtol=0, atol=0, err_msg="chain 2 starts at gamma0[1]")
    flt = dtcbf.SafetyFilter(triple_integrator(), [blk])
    assert flt.var_names == ["u1", "v1[h]", "v2[h]", "gamma3[h]"]
    assert flt.row_names == blk.row_names


def test_next_aux_follows_chain_22_for_m3():
    blk = dtcbf.AdaptiveCBF(dtcbf.upper_limit(0, 1.0, name="h"), 3)
    aux = (np.array([0.6, 0.05]), np.array([0.4]))
    v1, v2, g3 = 0.01, -0.02, 0.3
    nxt = blk.next_aux(aux, np.array([v1, v2, g3]))
    assert_allclose(nxt[0], [0.6 + 0.05, 0.05 + v1], rtol=0, atol=1e-15, err_msg="chain 1 (22)")
    assert_allclose(nxt[1], [0.4 + v2], rtol=0, atol=1e-15, err_msg="chain 2 (22)")
    assert_allclose(aux[0], [0.6, 0.05], rtol=0, atol=0, err_msg="next_aux must not mutate aux")


def test_filter_step_m3_rows_and_aux_by_hand():
    """One filtered step on a triple integrator: rows (23)/(31c) and aux_next by hand."""
    sysm = triple_integrator()
    gmin, gmax, (blo, bhi) = 1e-3, 1 - 1e-3, (0.3, 0.6)
    blk = dtcbf.AdaptiveCBF(
        dtcbf.upper_limit(0, 1.0, name="h"), 3, gamma0=(0.6, 0.4), betas=(blo, bhi)
    )
    flt = dtcbf.SafetyFilter(sysm, [blk], u_min=[-20.0], u_max=[20.0])
    x = np.array([0.8, 0.5, 0.0])
    aux = (np.array([0.6, 0.05]), np.array([0.4]))
    res = flt.solve(x, [10.0], aux=(aux,), commit=False)
    assert res.feasible, res.message
    v1, v2, g3 = (res.extras[n] for n in ("v1[h]", "v2[h]", "gamma3[h]"))
    xs = [x]
    for _ in range(3):
        xs.append(sysm.step(xs[-1], res.u))
    hs = [1.0 - xx[0] for xx in xs]
    a, b, c = 0.6, 0.05, 0.4
    g1 = [a, a + b, a + 2 * b + v1]  # gamma_1(k), (k+1), (k+2) along chain (22)
    g2 = [c, c + v2]
    psi1 = [hs[t + 1] - hs[t] + g1[t] * hs[t] for t in range(3)]
    psi2 = [psi1[t + 1] - psi1[t] + g2[t] * psi1[t] for t in range(2)]
    psi3 = psi2[1] - psi2[0] + g3 * psi2[0]

    def hocbf(H, beta):
        p = list(H)
        while len(p) > 1:
            p = [p[t + 1] - p[t] + beta * p[t] for t in range(len(p) - 1)]
        return p[0]

    expected = [
        psi3,
        hocbf([g - gmin for g in g1], blo),
        hocbf([gmax - g for g in g1], bhi),
        hocbf([g - gmin for g in g2], blo),
        hocbf([gmax - g for g in g2], bhi),
    ]
    assert_allclose(
        [res.constraints[n] for n in blk.row_names], expected, rtol=1e-10, atol=1e-13,
        err_msg="rows of the m = 3 adaptive CBF differ from (23) / (31c) by hand",
    )  # fmt: skip
    assert_allclose(res.aux_next[0][0], [a + b, b + v1], rtol=0, atol=1e-15, err_msg="aux_next[0]")
    assert_allclose(res.aux_next[0][1], [c + v2], rtol=0, atol=1e-15, err_msg="aux_next[1]")
    assert_allclose(flt.aux[0][0], [0.6, 0.0], rtol=0, atol=0, err_msg="commit=False kept aux")
    # committing advances the filter's own state
    res2 = flt.solve(x, [10.0], aux=(aux,))
    for got, want in zip(flt.aux[0], res2.aux_next[0]):
        assert_allclose(got, want, rtol=0, atol=0, err_msg="commit=True stores aux_next")


def test_composition_with_hocbf_and_state_clf():
    """AdaptiveCBF + HighOrderCBF + state CLF in one filter: layout, rows, aux, safety."""
    sysm = double_integrators(2)
    ada = dtcbf.AdaptiveCBF(
        dtcbf.upper_limit(0, 1.0, name="ha"), 2, gamma0=0.5, betas=(0.2, 0.5),
        clf=dtcbf.GainCLF(targets=0.8, rate="literal"),
    )  # fmt: skip
    hoc = dtcbf.HighOrderCBF(dtcbf.lower_limit(1, -1.0, name="hb"), gammas=(0.3, 0.4))
    clf = dtcbf.CLF(lambda x: float(x @ x), c3=0.1, rate="value", name="V")
    flt = dtcbf.SafetyFilter(sysm, [ada, hoc], clf=clf, u_min=[-10.0, -10.0], u_max=[10.0, 10.0])
    assert flt.var_names == ["u1", "u2", "v1[ha]", "gamma2[ha]", "delta1[ha]", "delta[V]"]
    assert flt.row_names == [
        "psi2[ha]",
        "gamma1_min[ha]",
        "gamma1_max[ha]",
        "clf_gamma1[ha]",
        "psi2[hb]",
        "clf[V]",
    ]
    assert_allclose(
        flt.aux[0][0], [0.5], rtol=0, atol=0, err_msg="initial aux of the adaptive block"
    )
    assert flt.aux[1:] == (None, None)
    x = np.array([0.8, -0.8, 0.5, -0.5])  # both positions near their limits, moving towards
    u_nom = np.array([3.0, -3.0])
    res = flt.solve(x, u_nom)
    assert res.feasible, res.message
    u = res.u
    assert np.all(np.abs(u - u_nom) > 1e-6), f"both barriers should bend u: {u} vs {u_nom}"
    x1 = sysm.step(x, u)
    x2 = sysm.step(x1, u)
    v, g2, d1, dV = (res.extras[n] for n in ("v1[ha]", "gamma2[ha]", "delta1[ha]", "delta[V]"))
    ha = [1.0 - xx[0] for xx in (x, x1, x2)]
    hb = [xx[1] + 1.0 for xx in (x, x1, x2)]
    pa = [ha[1] - ha[0] + 0.5 * ha[0], ha[2] - ha[1] + (0.5 + v) * ha[1]]
    pb = [hb[1] - hb[0] + 0.3 * hb[0], hb[2] - hb[1] + 0.3 * hb[1]]
    want = {
        "psi2[ha]": pa[1] - pa[0] + g2 * pa[0],
        "gamma1_min[ha]": v + 0.2 * (0.5 - 1e-3),
        "gamma1_max[ha]": -v + 0.5 * (1 - 1e-3 - 0.5),
        "clf_gamma1[ha]": d1 - ((0.5 + v - 0.8) ** 2 - (0.5 - 0.8) ** 2 + 0.5**2),
        "psi2[hb]": pb[1] - pb[0] + 0.4 * pb[0],
        "clf[V]": dV - (x1 @ x1 - x @ x + 0.1 * (x @ x)),
    }
    assert_allclose(
        [res.constraints[n] for n in want], list(want.values()), rtol=1e-10, atol=1e-13,
        err_msg="composed filter rows differ from the blocks' formulas evaluated by hand",
    )  # fmt: skip
    assert all(res.constraints[n] >= -1e-9 for n in want)
    assert_allclose(res.aux_next[0][0], [0.5 + v], rtol=0, atol=1e-15, err_msg="adaptive aux_next")
    assert res.aux_next[1:] == (None, None)
    # a closed loop with both barriers pushed: safe, and the gain adapts
    traj = dtcbf.simulate(sysm, flt, x, steps=40, nominal=lambda k, xx: u_nom)
    assert traj.feasible.all(), traj.diagnosis[~traj.feasible][:1]
    assert traj.barriers["ha"].min() >= -1e-9 and traj.barriers["hb"].min() >= -1e-9
    assert np.ptp(traj.values["gamma1[ha]"]) > 1e-3, "gamma_1 never adapted"


def test_gain_cbfs_can_conflict_for_m3():
    """For m = 3, gamma_1 has relative degree 2 in v_1 and (31c) is a pair of second-order
    DT-CBFs. By hand, with p = gamma_1(k), s = gamma_{1,2}(k):
    ``gamma1_min`` needs ``v_1 >= L = -2 b_lo s - b_lo^2 (p - g_min)`` and ``gamma1_max`` needs
    ``v_1 <= U = -2 b_hi s + b_hi^2 (g_max - p)``. With b_lo = b_hi, L <= U always; with
    b_lo < b_hi and the gain rising fast, L > U even though both psi_1's are >= 0: the step is
    infeasible whatever the input, and the filter must say so (state met in a random run)."""
    b_lo, b_hi, gmin, gmax = 0.12, 0.61, 1e-3, 1 - 1e-3
    p, s = 0.7614, 0.1109
    blk = dtcbf.AdaptiveCBF(BAR, 3, betas=(b_lo, b_hi))
    aux = (np.array([p, s]), np.array([0.5]))
    assert s + b_lo * (p - gmin) >= 0 and -s + b_hi * (gmax - p) >= 0, "x in both C_1's"
    L = -2 * b_lo * s - b_lo**2 * (p - gmin)
    U = -2 * b_hi * s + b_hi**2 * (gmax - p)
    assert L > U
    sysm = triple_integrator()
    x = np.array([0.0, 0.0, 0.0])
    xs = sysm.rollout(x, np.zeros((2, 1)), 0, 3)
    rows = blk.rows(xs, np.array([[L, 0.0, 0.5], [U, 0.0, 0.5]]), aux)
    names = blk.row_names
    lo_row, hi_row = names.index("gamma1_min[h]"), names.index("gamma1_max[h]")
    assert_allclose(
        [rows[0, lo_row], rows[1, hi_row]], [0.0, 0.0], rtol=0, atol=1e-15,
        err_msg="the hand-derived bounds L, U on v_1 are where the (31c) rows vanish",
    )  # fmt: skip
    flt = dtcbf.SafetyFilter(sysm, [blk])  # no input bounds at all
    res = flt.solve(x, [1.0], aux=(aux,), commit=False)
    assert not res.feasible, "v_1 >= L > U >= v_1 is impossible; the step must be infeasible"
    assert res.constraints["gamma1_min[h]"] < 0 or res.constraints["gamma1_max[h]"] < 0
    assert res.diagnosis
    # the same state with equal betas is feasible
    ok = dtcbf.SafetyFilter(sysm, [dtcbf.AdaptiveCBF(BAR, 3, betas=(b_hi, b_hi))])
    assert ok.solve(x, [1.0], aux=(aux,), commit=False).feasible


def test_diagnosis_names_the_row_next_to_unbounded_extras():
    """Regression: a row that does not read an unbounded extra variable (CLF slack, adaptive v)
    was skipped by the diagnosis (0 * inf = nan), which then blamed a conflict between rows."""
    sysm = double_integrators(2)
    hoc = dtcbf.HighOrderCBF(dtcbf.lower_limit(1, -1.0, name="hb"), gammas=(0.3, 0.4))
    ada = dtcbf.AdaptiveCBF(dtcbf.upper_limit(0, 1.0, name="ha"), 2)
    clf = dtcbf.CLF(lambda x: float(x @ x), c3=0.1, rate="value", name="V")
    x = np.array([0.0, -0.9, 0.0, -2.0])  # p2 falls onto its limit faster than u2 <= 1 can stop
    for blocks, c in (([hoc], None), ([hoc], clf), ([ada, hoc], None)):
        flt = dtcbf.SafetyFilter(sysm, blocks, clf=c, u_min=[-1.0, -1.0], u_max=[1.0, 1.0])
        res = flt.solve(x, [0.0, 0.0])
        assert not res.feasible
        assert "psi2[hb] needs u2 >=" in res.diagnosis, (
            f"blocks {flt.var_names}: diagnosis {res.diagnosis!r}"
        )


def test_sqp_stalled_at_noise_floor_is_accepted():
    """Regression (random m = 3 run, step 17): the SQP steps oscillated at ~1e-9 (scaled), the
    noise floor of its finite-difference Jacobians, never met its 1e-9 step test, and the SLSQP
    fallback started at that optimum failed its line search: a feasible convex step, with no
    input bounds at all, was reported a solver failure."""
    A = np.array(
        [
            [0.04084837516058038, -0.04291942676416592, 0.2080663221550244],
            [0.03408090197084177, -0.1740331268539205, 0.11747828271280626],
            [0.42365536773631396, 0.3076962575339012, -0.2286358894144509],
        ]
    )
    B = np.array([[42.96658152107904], [-90.74267578815349], [-52.91484246420993]])
    c = np.array([-0.8967022761251738, -0.4416644114201207, 0.029284393059288184])
    x = np.array([47.20251347141801, -102.33743437161564, -63.5945112301317])
    aux = (np.array([0.99899999999, 1.4700790551259797e-17]), np.array([0.5002514681120848]))
    blk = dtcbf.AdaptiveCBF(
        dtcbf.half_space(c, 1.0098750719626823, name="h"),
        3,
        gamma0=0.5,
        betas=(1.0, 1.0),
        clf=dtcbf.GainCLF(targets=0.5),
    )
    flt = dtcbf.SafetyFilter(dtcbf.LinearSystem(A, B), [blk])
    res = flt.solve(x, [9.0], 17, aux=(aux,), commit=False)
    assert res.feasible, res.message
    assert res.status is dtcbf.Status.SOLVED and res.policy == "optimal"
    assert all(g >= -t for g, t in zip(res.constraints.values(), res.tol))


# -- validation -------------------------------------------------------------------------------
BAR = dtcbf.upper_limit(0, 1.0, name="h")


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"gamma_min": 0.5, "gamma_max": 0.5}, dtcbf.ValidationError, r"gamma_min.*gamma_max"),
        ({"gamma_min": 0.7, "gamma_max": 0.3}, dtcbf.ValidationError, r"gamma_min.*gamma_max"),
        ({"gamma_min": 0.0}, dtcbf.ValidationError, r"gamma_min"),
        ({"gamma_max": 1.0}, dtcbf.ValidationError, r"gamma_max"),
        ({"gamma0": 0.9995}, dtcbf.ValidationError, r"gamma0\[0\]"),
        ({"gamma0": 0.3, "gamma_min": 0.4}, dtcbf.ValidationError, r"gamma0\[0\]"),
        ({"betas": (0.0, 0.5)}, dtcbf.ClassKError, r"betas"),
        ({"betas": (0.2, 1.5)}, dtcbf.ValidationError, r"betas\[1\]"),
        ({"betas": (-0.1, 0.5)}, dtcbf.ValidationError, r"betas\[0\]"),
        ({"gamma_m_bounds": (0.0, 0.5)}, dtcbf.ValidationError, r"gamma_m_bounds"),
        ({"gamma_m_bounds": (0.1, 1.0)}, dtcbf.ValidationError, r"gamma_m_bounds"),
        ({"gamma_m_bounds": (0.6, 0.5)}, dtcbf.ValidationError, r"gamma_m_bounds"),
        ({"gamma_m_target": 1.0}, dtcbf.ValidationError, r"gamma_m_target"),
        ({"v_weight": 0.0}, dtcbf.ValidationError, r"v_weight"),
        ({"gamma_m_weight": -1.0}, dtcbf.ValidationError, r"gamma_m_weight"),
    ],
)
def test_adaptive_cbf_validation(kwargs, error, match):
    with pytest.raises(error, match=match):
        dtcbf.AdaptiveCBF(BAR, 2, **kwargs)


def test_adaptive_cbf_validation_m3_and_degree():
    with pytest.raises(dtcbf.ValidationError, match=r"gamma0\[1\]"):
        dtcbf.AdaptiveCBF(BAR, 3, gamma0=(0.5, 1.2))
    with pytest.raises(dtcbf.ValidationError, match=r"gamma0 = \(0.5, 0.6, 0.7\).*m - 1 = 2"):
        dtcbf.AdaptiveCBF(BAR, 3, gamma0=(0.5, 0.6, 0.7))
    with pytest.raises(dtcbf.ValidationError, match="GainCLF targets"):
        dtcbf.AdaptiveCBF(BAR, 2, clf=dtcbf.GainCLF(targets=(0.5, 0.6)))
    for bad in (0, -1, 2.0, True):
        with pytest.raises(dtcbf.ValidationError, match="relative_degree"):
            dtcbf.AdaptiveCBF(BAR, bad)
    with pytest.raises(dtcbf.ValidationError, match="barrier"):
        dtcbf.AdaptiveCBF(lambda x: 1.0 - x[0], 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rate": "norm"}, "rate"),
        ({"c3": 0.0}, "c3"),
        ({"c3": -1.0}, "c3"),
        ({"weight": 0.0}, "weight"),
    ],
)
def test_gain_clf_validation(kwargs, match):
    with pytest.raises(dtcbf.ValidationError, match=match):
        dtcbf.GainCLF(**kwargs)


@pytest.mark.parametrize("declared", [1, 3])
def test_relative_degree_mismatch(declared):
    """The barrier p <= 1 of a double integrator has relative degree 2."""
    blk = dtcbf.AdaptiveCBF(BAR, declared)
    flt = dtcbf.SafetyFilter(double_integrators(1), [blk], u_min=[-1.0], u_max=[1.0])
    with pytest.raises(dtcbf.RelativeDegreeError, match=r"relative_degree=2") as info:
        flt.solve(np.array([0.5, 0.1]), [0.0])
    assert info.value.declared == declared
    assert info.value.detected == 2
    assert info.value.barrier == "h"
    assert f"relative_degree={declared}" in str(info.value)


def test_least_violation_keeps_the_gains_in_range():
    """An infeasible step may violate psi_m, never the gain limits (31c): the auxiliary state
    committed after the step stays in [gamma_min, gamma_max]."""
    from dtcbf.experiments import adaptive as ad
    from dtcbf.experiments.arm import ArmSetup, build_system, initial_state, pd_nominal

    cfg = ad.Config()
    system = build_system(ArmSetup())
    flt = ad.make_adaptive(cfg, system, -200.0)
    tr = dtcbf.simulate(system, flt, initial_state(), steps=800, nominal=pd_nominal(ArmSetup()))
    assert tr.infeasible_steps.size > 0, "test setup: this run has infeasible steps"
    g1 = tr.values["gamma1[h1]"]
    assert g1.min() >= cfg.gamma_min - 1e-12 and g1.max() <= cfg.gamma_max + 1e-12, (
        g1.min(),
        g1.max(),
    )
    for k in tr.infeasible_steps:
        for name in ("gamma1_min[h1]", "gamma1_max[h1]"):
            assert tr.constraints[name][k] >= -1e-12, f"{name} violated at infeasible step {k}"
