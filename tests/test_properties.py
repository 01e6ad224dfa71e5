"""Property tests of the guarantees the paper proves (Hypothesis).

* Theorem 1: if every step's constraint ``psi_m(x_k) >= 0`` (eq. (18)) holds, the set
  ``C_0 ∩ ... ∩ C_{m-1}`` is forward invariant: ``h(x_k) >= 0`` and ``psi_i(x_k) >= 0``.
* Remark 2: with ``m = 1`` and ``alpha(r) = gamma r``, ``h(x_k) >= (1 - gamma)^k h(x_0)``.
* The filter's ``feasible`` flag is honest: it is ``True`` only when every constraint,
  re-evaluated here independently, holds at the returned ``u`` and ``u`` is within its bounds.

The plants are random LTI systems ``x_{k+1} = A x_k + B u_k`` built so that ``y = c x`` has
relative degree ``m`` (see :func:`make_case`: a chain with random couplings in random
coordinates, scaled so that ``max |c A^{m-1} B| = 1``). The safe set is ``h(x) = M - c x >= 0``. The initial state
has "zero velocities" (``c A^i x_0 = c x_0`` for ``i < m``) so that ``h`` is constant over the
first ``m`` free steps and every ``psi_i(x_0)`` is a nested class-K value of ``h_0 > 0``. The
nominal input drives the DC equilibrium of the output past ``M`` (plus random wiggles), so the
filter has to act in most runs; a seeded test below checks that share.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import assume, event, given, settings, target
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.linalg import null_space

import dtcbf

STEPS = 40


@dataclass(frozen=True)
class Case:
    system: dtcbf.LinearSystem
    c: np.ndarray
    M: float
    m: int
    alphas: tuple[dtcbf.ClassK, ...]
    x0: np.ndarray
    u_nom: np.ndarray  # (STEPS, nu)
    u_min: np.ndarray | None
    u_max: np.ndarray | None
    params: dict = field(default_factory=dict)

    def __repr__(self) -> str:  # what Hypothesis prints for a falsifying example
        return f"make_case(**{self.params!r})"

    @property
    def barrier(self) -> dtcbf.Barrier:
        return dtcbf.half_space(self.c, self.M, name="h")

    def make_filter(self, **kw) -> dtcbf.SafetyFilter:
        cbf = dtcbf.HighOrderCBF(self.barrier, alphas=self.alphas)
        return dtcbf.SafetyFilter(self.system, [cbf], u_min=self.u_min, u_max=self.u_max, **kw)


def rational(gamma: float) -> dtcbf.ClassK:
    """``alpha(r) = gamma (r + r / (1 + |r|)) / 2``: class-K, below r for r > 0, nonlinear.

    Slope ``gamma`` at 0 and ``gamma / 2`` at infinity. (A saturating alpha such as
    ``gamma r / (1 + |r|)`` is admissible too, but lets a large psi_{i} decay by at most gamma
    per step, which drives h, and the state, to infinity within a few dozen steps.)
    """
    return dtcbf.ClassK(
        lambda r: 0.5 * gamma * (r + r / (1.0 + np.abs(r))), name=f"rational({gamma:.3g})"
    )


def make_case(
    *,
    seed: int,
    nx: int,
    nu: int,
    m: int,
    gammas: list[float],
    nonlinear: bool,
    rho: float,
    h0: float,
    push: float,
    wiggle: float,
    bounds: tuple[float, float] | None,
) -> Case | None:
    """A random minimum-phase plant on which ``y = c x`` has relative degree ``m``.

    Built in normal form and then hidden by a random change of coordinates ``x = T xi``:

    * ``xi_1..xi_m`` (``xi_1 = y``): a lower-Hessenberg chain, ``xi_i+`` reads ``xi_j`` for
      ``j <= i + 1`` with random non-zero couplings ``s_i`` on ``xi_{i+1}``; ``u`` enters
      ``xi_m`` only. So ``u_k`` reaches ``y`` after exactly ``m`` steps, with gain
      ``s_1 ... s_{m-1} b``.
    * ``eta`` (``nx - m`` states): ``eta+ = Q eta + p y`` with ``rho(Q) < 1`` (stable zero
      dynamics, so the filtered loop stays bounded while the constraint is active), and
      ``eta`` feeds back into the chain.

    Returns ``None`` for a degenerate draw (unstable ``A``, vanishing input gain).
    """
    params = dict(locals())
    rng = np.random.default_rng(seed)
    nz = nx - m
    Axi = np.tril(rng.standard_normal((m, m)))
    s = rng.choice([-1.0, 1.0], m - 1) * rng.uniform(0.3, 1.5, m - 1)
    Axi[np.arange(m - 1), np.arange(1, m)] = s
    Axi *= rho / max(np.max(np.abs(np.linalg.eigvals(Axi))), 1e-12)
    Q = rng.standard_normal((nz, nz))
    if nz:
        Q *= rng.uniform(0.0, 0.9) / max(np.max(np.abs(np.linalg.eigvals(Q))), 1e-12)
    An = np.zeros((nx, nx))
    An[:m, :m] = Axi
    An[:m, m:] = 0.3 * rng.standard_normal((m, nz))
    An[m:, m:] = Q
    An[m:, 0] = rng.standard_normal(nz)
    if np.max(np.abs(np.linalg.eigvals(An))) > 0.995:
        return None
    Bn = np.zeros((nx, nu))
    Bn[m - 1] = rng.standard_normal(nu)
    gain = np.prod(Axi[np.arange(m - 1), np.arange(1, m)]) * Bn[m - 1]
    if np.max(np.abs(gain)) < 1e-3:
        return None
    Bn /= np.max(np.abs(gain))
    T = np.linalg.qr(rng.standard_normal((nx, nx)))[0] * rng.uniform(0.5, 2.0, nx)
    Ti = np.linalg.inv(T)
    A, B = T @ An @ Ti, T @ Bn
    c = Ti[0] / np.linalg.norm(Ti[0])
    powers = [np.linalg.matrix_power(A, i) for i in range(m)]
    x0 = T @ rng.standard_normal(nx)
    if m > 1:  # zero "velocities": c A^i x0 = c x0 for 0 < i < m
        P = null_space(np.array([c @ (powers[i] - np.eye(nx)) for i in range(1, m)]))
        x0 = P @ (P.T @ x0)
    M = float(c @ x0 + h0)
    dc = c @ np.linalg.solve(np.eye(nx) - A, B)
    direction = dc if np.linalg.norm(dc) > 0.05 else c @ powers[-1] @ B
    direction = direction / np.linalg.norm(direction)
    # u_nom = push_eff * direction puts the equilibrium output at y_eq = push_eff |dc|, at
    # least push (h0 + 1) above y: past M (unless |dc| is tiny, where the cap 100 push binds).
    push_eff = push * min((h0 + 1.0) / max(np.linalg.norm(dc), 1e-3), 100.0)
    u_nom = push_eff * direction + wiggle * push_eff * rng.standard_normal((STEPS, nu))
    if bounds is None:
        u_min = u_max = None
    else:
        # a box of half-width bounds[1] push_eff centred at bounds[0] u_nom: it excludes u = 0
        # (no braking possible) when bounds[0] > bounds[1], which makes infeasible steps likely
        centre = bounds[0] * push_eff * direction
        u_min = centre - bounds[1] * push_eff
        u_max = centre + bounds[1] * push_eff
    alphas = tuple(rational(g) if nonlinear else dtcbf.Linear(g) for g in gammas)
    return Case(dtcbf.LinearSystem(A, B), c, M, m, alphas, x0, u_nom, u_min, u_max, params)


@st.composite
def cases(draw, m=None, nonlinear=None, bounded=None):
    m = draw(st.integers(1, 4)) if m is None else m
    nx = draw(st.integers(m, 5))
    nu = draw(st.integers(1, 2))
    gamma = st.floats(0.0, 1.0, exclude_min=True, allow_subnormal=False)
    bounded = draw(st.booleans()) if bounded is None else bounded
    case = make_case(
        seed=draw(st.integers(0, 2**32 - 1)),
        nx=nx,
        nu=nu,
        m=m,
        gammas=draw(st.lists(gamma, min_size=m, max_size=m)),
        nonlinear=draw(st.booleans()) if nonlinear is None else nonlinear,
        rho=draw(st.floats(0.3, 0.98)),
        h0=draw(st.floats(0.05, 2.0)),
        push=draw(st.floats(1.0, 20.0)),
        wiggle=draw(st.floats(0.0, 0.5)),
        bounds=(draw(st.floats(-0.5, 1.0)), draw(st.floats(0.01, 1.5))) if bounded else None,
    )
    assume(case is not None)
    return case


def random_case(rng: np.random.Generator) -> Case | None:
    """The same family as :func:`cases`, drawn from a NumPy generator."""
    m = int(rng.integers(1, 5))
    return make_case(
        seed=int(rng.integers(2**32)),
        nx=int(rng.integers(m, 6)),
        nu=int(rng.integers(1, 3)),
        m=m,
        gammas=list(rng.uniform(0.01, 1.0, m)),
        nonlinear=bool(rng.random() < 0.3),
        rho=float(rng.uniform(0.3, 0.98)),
        h0=float(rng.uniform(0.05, 2.0)),
        push=float(rng.uniform(1.0, 20.0)),
        wiggle=float(rng.uniform(0.0, 0.5)),
        bounds=None if rng.random() < 0.5 else (rng.uniform(-0.5, 1.0), rng.uniform(0.01, 1.5)),
    )


# -- independent evaluation of the ψ chain ----------------------------------------------------
def my_chain(hs: np.ndarray, alphas) -> list[np.ndarray]:
    """eq. (16) by hand: ``psi_j[i] = psi_{j-1}[i+1] - psi_{j-1}[i] + alpha_j(psi_{j-1}[i])``."""
    out = [np.asarray(hs, dtype=float)]
    for a in alphas:
        p = out[-1]
        out.append(np.array([p[i + 1] - p[i] + float(a(p[i])) for i in range(len(p) - 1)]))
    return out


def predicted_h(case: Case, x: np.ndarray, u: np.ndarray, horizon: int) -> np.ndarray:
    """``h(x_{k+i})``, ``i = 0..horizon``, holding ``u`` (later inputs do not reach these)."""
    A, B = case.system.A, case.system.B
    hs = [case.M - case.c @ x]
    for _ in range(horizon):
        x = A @ x + B @ u
        hs.append(case.M - case.c @ x)
    return np.array(hs)


def psi_along(case: Case, X: np.ndarray) -> np.ndarray:
    """``psi_i(x_k)`` for ``i = 0..m-1`` at every state ``X[k]``: shape ``(m, K)``.

    ``psi_i`` with ``i < m`` reads ``h(x_k..x_{k+i})``, which ``u_k`` does not reach.
    """
    zero = np.zeros(case.system.nu)
    out = np.empty((case.m, X.shape[0]))
    for k, x in enumerate(X):
        hs = predicted_h(case, x, zero, case.m - 1)
        chain = my_chain(hs, case.alphas[: case.m - 1])
        out[:, k] = [chain[i][0] for i in range(case.m)]
        # cross-check the library's table on the same values
        lib = dtcbf.psi_table(hs[:, None], case.alphas[: case.m - 1])
        assert_allclose(
            [lib[i][0, 0] for i in range(case.m)],
            out[:, k],
            rtol=1e-12,
            atol=1e-12 * max(1.0, np.abs(hs).max()),
            err_msg="dtcbf.psi_table disagrees with eq. (16) evaluated by hand",
        )
    return out


def first_infeasible(feasible: np.ndarray) -> int:
    """Number of leading feasible steps."""
    bad = np.flatnonzero(~np.asarray(feasible, dtype=bool))
    return int(bad[0]) if bad.size else len(feasible)


def nominal_of(case: Case):
    return lambda k, x: case.u_nom[k]


def run(case: Case, flt: dtcbf.SafetyFilter | None = None) -> dtcbf.Trajectory:
    flt = case.make_filter() if flt is None else flt
    return dtcbf.simulate(case.system, flt, case.x0, steps=STEPS, nominal=nominal_of(case))


def check_invariance(case: Case, traj: dtcbf.Trajectory) -> None:
    """Theorem 1 on the leading run of feasible steps: x_0..x_n stay in every C_i."""
    n = first_infeasible(traj.feasible)
    psi = psi_along(case, traj.x[: n + 1])
    scale = max(1.0, float(np.abs(psi).max()))
    # psi_i(x0) is a nested alpha of h0 > 0, up to rounding when a gamma is tiny
    assert np.all(psi[:, 0] >= -1e-12 * scale), f"test setup: x0 must be in every C_i: {psi[:, 0]}"
    h = psi[0]
    assert h.min() >= -1e-9, f"h(x_k) = {h.min()} < 0 at k = {int(np.argmin(h))} (feasible run)"
    for i in range(1, case.m):
        assert psi[i].min() >= -1e-9 * scale, (
            f"psi_{i}(x_k) = {psi[i].min()} < 0 at k = {int(np.argmin(psi[i]))}; "
            f"Theorem 1 says C_{i} is forward invariant"
        )


def active_steps(traj: dtcbf.Trajectory) -> int:
    return int(np.sum(np.any(np.abs(traj.u - traj.u_nom) > 1e-9, axis=1)))


# Hypothesis favours small integers (m = 1 in half the draws): the main properties are
# parametrised over m instead, each m with half the profile's examples.
per_m = settings(max_examples=max(5, settings.default.max_examples // 2))
DEGREES = pytest.mark.parametrize("m", [1, 2, 3, 4])


# -- Theorem 1 ---------------------------------------------------------------------------------
@DEGREES
@per_m
@given(data=st.data())
def test_theorem1_forward_invariance(m, data):
    case = data.draw(cases(m=m), label="case")
    traj = run(case)
    n = first_infeasible(traj.feasible)
    event("every step feasible" if n == STEPS else "some step infeasible")
    event("constraint active" if active_steps(traj) else "constraint never active")
    target(float(active_steps(traj)), label="active steps")
    check_invariance(case, traj)


@given(case=cases(bounded=False))
def test_theorem1_unbounded_input_is_always_feasible(case):
    """Without input bounds the single affine row ``psi_m >= 0`` can always be met."""
    traj = run(case)
    assert traj.feasible.all(), f"infeasible steps {traj.infeasible_steps} without input bounds"
    event("constraint active" if active_steps(traj) else "constraint never active")
    check_invariance(case, traj)


# -- Remark 2 ----------------------------------------------------------------------------------
@given(case=cases(m=1, nonlinear=False))
def test_remark2_exponential_lower_bound(case):
    traj = run(case)
    n = first_infeasible(traj.feasible)
    gamma = case.alphas[0].linear_gain
    h = case.M - traj.x[: n + 1] @ case.c
    k = np.arange(n + 1)
    bound = (1.0 - gamma) ** k * h[0]
    tol = 1e-9 * (k + 1) * max(1.0, abs(h[0]))
    gap = h - bound
    assert np.all(gap >= -tol), (
        f"h(x_k) < (1 - gamma)^k h(x_0) at k = {int(np.argmin(gap + tol))} "
        f"(gamma = {gamma}, gap {gap.min()})"
    )
    # Where the constraint is active the step is exactly h_{k+1} = (1 - gamma) h_k.
    act = np.flatnonzero(np.any(np.abs(traj.u[:n] - traj.u_nom[:n]) > 1e-9, axis=1))
    act = act[(traj.u[act] > case.u_min + 1e-9).all(axis=1)] if case.u_min is not None else act
    act = act[(traj.u[act] < case.u_max - 1e-9).all(axis=1)] if case.u_max is not None else act
    if act.size:
        event("bound tight on some step")
        # The filter keeps the row 0.1 tol = 1e-10 above zero in its scaled units, i.e. up to
        # 1e-10 |c B| D in h, with D the input scale (half the box, or |u_nom| without one).
        D = np.abs(case.u_nom).max() if case.u_min is None else np.max(case.u_max - case.u_min)
        margin = 1e-9 * np.linalg.norm(case.c @ case.system.B) * max(1.0, D)
        assert_allclose(
            h[act + 1],
            (1.0 - gamma) * h[act],
            rtol=1e-6,
            atol=margin + 1e-8 * max(1.0, abs(h[0])),
            err_msg="an active first-order DT-CBF row must hold with equality",
        )


# -- the feasible flag -------------------------------------------------------------------------
@DEGREES
@per_m
@given(data=st.data())
def test_feasible_flag_is_honest(m, data):
    case = data.draw(cases(m=m), label="case")
    flt = case.make_filter()
    x = case.x0.copy()
    name = f"psi{case.m}[h]"
    n_active = 0
    for k in range(STEPS):
        res = flt.solve(x, case.u_nom[k], k)
        u = res.u
        # independent re-evaluation of the row psi_m(x_k) >= 0 at the returned u
        hs = predicted_h(case, x, u, case.m)
        psi_m = my_chain(hs, case.alphas)[case.m][0]
        size = max(1.0, float(np.abs(hs).max()))
        assert_allclose(
            res.constraints[name],
            psi_m,
            rtol=1e-9,
            atol=1e-11 * size,
            err_msg="result.constraints must be psi_m at the returned u",
        )
        in_bounds = (case.u_min is None or np.all(u >= case.u_min)) and (
            case.u_max is None or np.all(u <= case.u_max)
        )
        rows_ok = all(v >= -t for v, t in zip(res.constraints.values(), res.tol))
        if res.feasible:
            assert rows_ok, f"feasible=True but rows {res.constraints} < -tol {res.tol}"
            assert psi_m >= -res.tol[0], f"feasible=True but psi_m = {psi_m} (k={k})"
            assert in_bounds, f"feasible=True but u = {u} outside [{case.u_min}, {case.u_max}]"
            assert res.violation <= res.tol.max()
        else:
            assert res.diagnosis, "an infeasible step must carry a diagnosis"
        assert_allclose(
            res.violation,
            max(0.0, -min(res.constraints.values())),
            rtol=1e-12,
            atol=0,
            err_msg="violation must be max(0, -g_j)",
        )
        n_active += bool(np.any(np.abs(u - case.u_nom[k]) > 1e-9))
        x = case.system.A @ x + case.system.B @ u
    event("constraint active" if n_active else "constraint never active")


def test_a_thin_feasible_set_keeps_half_the_tolerance_from_the_check():
    """A case Hypothesis found for the property above: bounds so tight that the rows kept
    ``margin * tol`` inside admit no point at step 32. The exact QP of the rows relaxed by all
    of ``tol`` put psi_2 on the check's boundary (-1.33861e-10 against 1.33862e-10) and the
    independent evaluation, rounded otherwise, 9e-18 outside it; relaxed by ``tol / 2`` first,
    every feasible step keeps about half the tolerance from the boundary."""
    case = make_case(seed=3850664, nx=2, nu=2, m=2, gammas=[1.0, 4.5549027297198264e-45],
                     nonlinear=True, rho=0.3125, h0=1.0, push=1.0, wiggle=0.5,
                     bounds=(0.875, 0.125))  # fmt: skip
    assert case is not None
    flt = case.make_filter()
    x = case.x0.copy()
    for k in range(STEPS):
        res = flt.solve(x, case.u_nom[k], k)
        psi_m = my_chain(predicted_h(case, x, res.u, case.m), case.alphas)[case.m][0]
        if res.feasible:
            assert psi_m >= -0.75 * res.tol[0], (k, psi_m, res.tol)  # tol/2 and rounding
        x = case.system.A @ x + case.system.B @ res.u


# -- non-vacuity of the generator --------------------------------------------------------------
def test_generated_runs_are_not_vacuous(rng):
    """Most generated runs need the filter, and Theorem 1 holds on all of them."""
    runs = active = feasible_active = nominal_unsafe = 0
    while runs < 60:
        case = random_case(rng)
        if case is None:
            continue
        runs += 1
        traj = run(case)
        free = dtcbf.simulate(case.system, None, case.x0, steps=STEPS, nominal=nominal_of(case))
        a = active_steps(traj) > 0
        active += a
        feasible_active += a and bool(traj.feasible.all())
        nominal_unsafe += bool(np.min(case.M - free.x @ case.c) < 0)
        check_invariance(case, traj)
    assert active >= 0.6 * runs, f"only {active}/{runs} runs had an active constraint"
    assert feasible_active >= 0.3 * runs, f"only {feasible_active}/{runs} active+feasible runs"
    assert nominal_unsafe >= 0.6 * runs, f"only {nominal_unsafe}/{runs} nominal runs were unsafe"


# -- Theorem 1 with exact derivatives (dtcbf.engines.derivatives) -------------------------------
@DEGREES
@per_m
@given(data=st.data())
def test_theorem1_forward_invariance_with_exact_derivatives(m, data):
    """The same random plants given as a DiscreteSystem with its Jacobians (A, B) on the host
    engine: the tangents and the verdict's gradients are exact (not stencils), and Theorem 1
    holds on every run of feasible steps."""
    case = data.draw(cases(m=m, nonlinear=False), label="case")
    A, B = case.system.A, case.system.B
    system = dtcbf.DiscreteSystem(
        lambda x, u, k: A @ x + B @ u, nx=A.shape[0], nu=B.shape[1],
        jacobian=lambda x, u, k: (A, B), name="exact plant",
    )  # fmt: skip
    cbf = dtcbf.HighOrderCBF(case.barrier, alphas=case.alphas)
    flt = dtcbf.SafetyFilter(system, [cbf], u_min=case.u_min, u_max=case.u_max, engine="host")
    traj = dtcbf.simulate(system, flt, case.x0, steps=STEPS, nominal=nominal_of(case))
    assert flt._evaluator.exact_derivatives, flt._evaluator.exact.reason
    event("every step feasible" if traj.feasible.all() else "some step infeasible")
    check_invariance(case, traj)
