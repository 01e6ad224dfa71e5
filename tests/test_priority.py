"""Prioritised hard CBFs: when hard rows conflict, the least-violation policy keeps the higher
priorities and lets the lower ones give way (lexicographically), names the rows that gave way
(``result.gave_way``, ``Trajectory.gave_way``, the diagnosis), and stays invariant under a
scaling of a barrier; checked against the closed-form lexicographic optimum, on affine and on
nonlinear rows."""

from __future__ import annotations

import numpy as np
import pytest

import dtcbf
from dtcbf import AdaptiveCBF, Barrier, DiscreteSystem, HighOrderCBF, SafetyFilter, simulate

GAMMA = 0.5
X0 = np.array([0.5])
# x+ = x + u: psi1[lo] = u - 0.25 (needs u >= 0.25), psi1[hi] = -0.15 - u (needs u <= -0.15)
LINEAR = dtcbf.LinearSystem(np.eye(1), np.eye(1), name="integrator")
# x+ = x + u^3: the same limits on u^3, so u >= 0.25^(1/3), u <= -0.15^(1/3)
CUBIC = DiscreteSystem(lambda x, u, k: x + u**3, nx=1, nu=1, name="cubic integrator")


def _filter(system, lo=0, hi=0, scale_lo=1.0, scale_hi=1.0, **kw):
    a = HighOrderCBF(Barrier(lambda x: scale_lo * (x[0] - 1.0), name="lo"), gammas=(GAMMA,),
                     priority=lo)  # fmt: skip
    b = HighOrderCBF(Barrier(lambda x: scale_hi * (0.2 - x[0]), name="hi"), gammas=(GAMMA,),
                     priority=hi)  # fmt: skip
    return SafetyFilter(system, [a, b], u_min=[-1.0], u_max=[1.0], **kw)


def _exact(system, lo, hi):
    """The lexicographic least violation, in closed form: the higher row held exactly (the
    lower one gives way, here further than at the nominal u = 0)."""
    v = 0.25 if lo > hi else -0.15  # on v = u (linear) or v = u^3 (cubic)
    return v if system is LINEAR else np.cbrt(v)


@pytest.mark.parametrize("system", [LINEAR, CUBIC], ids=["affine", "nonlinear"])
@pytest.mark.parametrize(("lo", "hi"), [(1, 0), (0, 1), (0, -3), (-2, 5)])
def test_the_higher_priority_holds_and_the_lower_gives_way(system, lo, hi):
    flt = _filter(system, lo, hi)
    r = flt.solve(X0, np.zeros(1))
    assert not r.feasible and r.policy == "least-violation"
    kept, gave = ("psi1[lo]", "psi1[hi]") if lo > hi else ("psi1[hi]", "psi1[lo]")
    assert r.gave_way == (gave,)
    assert r.constraints[kept] >= -r.tol[flt.row_names.index(kept)]
    assert r.constraints[gave] < 0
    assert r.u[0] == pytest.approx(_exact(system, lo, hi), abs=1e-6)
    assert f"gave way: {gave} (priority {min(lo, hi)})" in r.diagnosis
    assert f"held: {kept} (priority {max(lo, hi)})" in r.diagnosis


def test_one_priority_makes_no_row_worse_than_the_nominal():
    # u = 0 violates both rows; moving u either way worsens one of them, so with one
    # priority the nominal is the least violation, and both rows gave way
    r = _filter(LINEAR).solve(X0, np.zeros(1))
    assert r.u[0] == pytest.approx(0.0, abs=1e-6)
    assert set(r.gave_way) == {"psi1[lo]", "psi1[hi]"}
    assert "By priority" not in r.diagnosis  # one level: nothing to say about priorities
    # from u_nom = 0.05 (the point of equal shortfall) nothing can be improved either
    r = _filter(LINEAR).solve(X0, np.full(1, 0.05))
    assert r.u[0] == pytest.approx(0.05, abs=1e-6)


@pytest.mark.parametrize("scale", [1e-6, 1e6])
@pytest.mark.parametrize(("lo", "hi"), [(0, 0), (1, 0), (0, 1)])
def test_scaling_a_barrier_does_not_change_which_gives_way(scale, lo, hi):
    base = _filter(LINEAR, lo, hi).solve(X0, np.zeros(1))
    scaled = _filter(LINEAR, lo, hi, scale_lo=scale).solve(X0, np.zeros(1))
    assert scaled.gave_way == base.gave_way
    assert scaled.u[0] == pytest.approx(base.u[0], abs=1e-7)


def test_a_feasible_step_gives_way_nowhere():
    ok = SafetyFilter(LINEAR, [HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,), priority=2)])
    r = ok.solve(np.array([0.0]), np.zeros(1))
    assert r.feasible and r.gave_way == ()


def test_the_trajectory_records_what_gave_way_and_keeps_it(tmp_path):
    flt = _filter(LINEAR, 1, 0)
    tr = simulate(LINEAR, flt, X0, steps=3, nominal=lambda k, x: np.zeros(1))
    assert (~tr.feasible).all()
    assert list(tr.gave_way) == ["psi1[hi]"] * 3
    back = dtcbf.Trajectory.load(tr.save(tmp_path / "run.npz"))
    assert list(back.gave_way) == list(tr.gave_way)
    free = simulate(LINEAR, None, X0, steps=2, nominal=lambda k, x: np.zeros(1))
    assert list(free.gave_way) == ["", ""]


def test_an_adaptive_cbf_takes_a_priority():
    keep = AdaptiveCBF(Barrier(lambda x: x[0] - 1.0, name="lo"), 1, priority=1)
    give = HighOrderCBF(Barrier(lambda x: 0.2 - x[0], name="hi"), gammas=(GAMMA,))
    flt = SafetyFilter(LINEAR, [keep, give], u_min=[-1.0], u_max=[1.0])
    r = flt.solve(X0, np.zeros(1))
    assert not r.feasible and "psi1[hi]" in r.gave_way
    assert all(not n.startswith("psi1[lo]") for n in r.gave_way)


@pytest.mark.parametrize("bad", [1.5, True, "high", None, np.array([1])])
def test_a_priority_is_an_integer(bad):
    with pytest.raises(dtcbf.ValidationError, match="priority = .* must be an integer"):
        HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,), priority=bad)
    with pytest.raises(dtcbf.ValidationError, match="priority = .* must be an integer"):
        AdaptiveCBF(dtcbf.upper_limit(0, 1.0), 1, priority=bad)


def test_a_soft_cbf_has_no_priority():
    with pytest.raises(dtcbf.ValidationError, match="not both"):
        HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,), soft=10.0, priority=1)
    HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,), soft=10.0, priority=np.int64(0))


# -- against an exact reference: a sequence of HiGHS LPs ----------------------------------------


def _lexicographic(a, b, lo, hi, prio, u_nom):
    """Per priority (highest first), the least largest normalised violation of its rows with
    the higher ones held at theirs; within a priority no row worse than at the clipped nominal
    unless the higher ones force it. Rows ``a u >= b``; normalised by ``||a_j * D||``."""
    from scipy.optimize import linprog

    D = 0.5 * (hi - lo)
    n = np.linalg.norm(a * D, axis=1)
    nom = np.maximum(0.0, b - a @ np.clip(u_nom, lo, hi)) / n
    allow, out = {}, {}
    for p in sorted(set(prio), reverse=True):
        cur = [j for j in range(len(b)) if prio[j] == p]
        for capped in (True, False):
            A_ub, b_ub = [], []
            for j in cur:
                A_ub.append(np.r_[-a[j], -n[j]])
                b_ub.append(-b[j])
                if capped:
                    A_ub.append(np.r_[-a[j], 0.0])
                    b_ub.append(-(b[j] - n[j] * nom[j]))
            for j, t in allow.items():
                A_ub.append(np.r_[-a[j], 0.0])
                b_ub.append(-(b[j] - n[j] * t) + 1e-12)
            res = linprog(np.r_[np.zeros(len(lo)), 1.0], A_ub=np.array(A_ub), b_ub=b_ub,
                          bounds=[*zip(lo, hi), (0, None)], method="highs")  # fmt: skip
            if res.status == 0:
                break
        t = max(res.fun, 0.0)
        out[p] = t
        for j in cur:
            allow[j] = min(t, nom[j]) if capped else t
    return out, n


def _levels_of(a, b, n, u, prio):
    v = np.maximum(0.0, b - a @ u) / n
    return {p: float(max(v[j] for j in range(len(b)) if prio[j] == p)) for p in set(prio)}


def _solve_rows(a, b, lo, hi, prio, u_nom):
    blocks = [HighOrderCBF(dtcbf.half_space(-a[j], -b[j], name=f"h{j}"), gammas=(1.0,),
                           priority=int(prio[j])) for j in range(len(b))]  # fmt: skip
    nu = a.shape[1]
    flt = SafetyFilter(dtcbf.LinearSystem(np.eye(nu), np.eye(nu)), blocks, u_min=lo, u_max=hi)
    return flt.solve(np.zeros(nu), u_nom)  # psi_j = a_j u - b_j


def _check_against_reference(a, b, lo, hi, prio, u_nom):
    want, n = _lexicographic(a, b, lo, hi, prio, u_nom)
    r = _solve_rows(a, b, lo, hi, prio, u_nom)
    got = _levels_of(a, b, n, r.u, prio)
    for p in sorted(want, reverse=True):  # lexicographic: the first level that differs decides
        if abs(got[p] - want[p]) > 1e-6 * (1 + want[p]):
            assert got[p] < want[p], (p, got, want)  # never worse than the exact optimum
            break
    return r


def test_the_final_qp_keeps_the_no_worse_limit():
    """Found by fuzzing: the cost QP at the least violation dropped the limit that keeps every
    row no worse than at the nominal, so the point failed it and the clipped nominal (0.92)
    was returned where 0.28 is achievable."""
    a = np.array([[-0.1318532, 1.00773467], [0.55324407, -0.63807437]])
    b = np.array([0.75109999, -0.47804469])
    lo, hi = np.array([-0.4806741, -1.41417373]), np.array([0.19673535, 0.4377275])
    r = _check_against_reference(a, b, lo, hi, [0, 0], np.array([-0.57181259, -0.17470217]))
    assert r.u == pytest.approx([-0.35923022, 0.4377275], abs=1e-6)


def test_a_degenerate_level_does_not_drop_the_priorities():
    """Found by fuzzing: DAQP called the next level's min-max QP infeasible (the top level's
    rows held exactly at their optimum), the "hard rows conflict" branch softened every row,
    and the top row ended at 0.75 where 0.16 is achievable."""
    a = np.array([
        [-1.8516850300587613, -0.1770535081731753, 0.42582566727720134],
        [-0.12983135641150817, -1.8695972328417114, -0.42334910981158214],
        [-0.23805880511791805, -1.8449398759528108, 0.16957772908778576],
        [0.2763338112116042, 0.60509748714115, -0.25656890687358347],
        [0.5045526940525952, -0.48954647183368644, 1.152695318344823],
        [-1.3288018246050828, 0.5154848458324957, -0.3448165176946628],
    ])  # fmt: skip
    b = np.array([3.1382959228243372, 2.758953130748176, 1.01245825347352,
                  -1.5874549786155052, 2.4603168904094925, -4.737469909162016])  # fmt: skip
    lo = np.array([-2.0671094393433935, -2.525243172936837, -1.2765269922149298])
    hi = np.array([1.7610253144355377, 0.7778351235385079, 0.08295210454665836])
    u_nom = np.array([-0.5922263945913563, 0.777319748163555, -0.9209891267456614])
    prio = [3, 1, 1, 1, 7, 1]
    r = _check_against_reference(a, b, lo, hi, prio, u_nom)
    assert r.gave_way == ("psi1[h0]", "psi1[h4]")


@pytest.mark.parametrize("seed", range(30))
def test_random_conflicts_match_the_exact_lexicographic_optimum(seed):
    rng = np.random.default_rng(seed)
    nu, R = int(rng.integers(1, 4)), int(rng.integers(2, 6))
    lo = -rng.uniform(0.1, 3.0, nu)
    hi = lo + rng.uniform(0.1, 4.0, nu)
    a = rng.standard_normal((R, nu))
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    b = a @ mid + rng.uniform(-1.5, 1.5, R) * (np.abs(a) @ half)
    if R > 2 and rng.random() < 0.5:  # an opposite pair: a conflict by construction
        a[1], b[1] = -a[0], -b[0] + 0.3 * np.abs(a[0]) @ half
    prio = rng.choice([-1, 0, 2], R).tolist()
    u_nom = mid + half * rng.uniform(-1.5, 1.5, nu)
    _check_against_reference(a, b, lo, hi, prio, u_nom)


# found by fuzzing the fixed version: the final QP held capped rows tighter than the min-max
# problem had (the clipped nominal came back: seeds 31, 19), a sub-tolerance violation lost
# an exact float comparison to the nominal's 0 (216), the choice among candidates kept only
# the top level no worse than the nominal (924: a lower row pushed from 0.09 to 1.07)
FUZZED = [
    # seed 31
    (
        [
            [-0.5999578484570015, 0.6601663130603562],
            [-0.5853991209052885, -0.25001353358513434],
            [0.09671912405619901, -1.5591518413922796],
            [-0.346953600730839, 0.85530027587691],
            [-0.8274098970826956, 0.14274021925565974],
            [0.3154090546513482, 1.5041856647552274],
        ],
        [
            0.5625903222947093,
            -0.7628096728611328,
            -7.033426630860203,
            3.9004923843623436,
            -0.6577687170124032,
            7.101122981804483,
        ],
        [-0.11897416531384386, -0.1536327415504689],
        [0.5953810902253526, 3.7612591959059793],
        [2, 2, 2, 2, 2, 2],
        [0.23820346245575436, 1.8038132271777552],
    ),
    # seed 19
    (
        [
            [1.4128433915412895, -2.744429362974854],
            [-1.268460759596213, -0.0647231203066785],
            [0.9533610347650155, -0.26311897452920363],
            [0.9533610347650155, -0.26311897452920363],
        ],
        [-3.05274868275405, 0.06285732050952059, 0.5800527526834984, 0.8250641180653773],
        [-0.2689310357043915, -2.2846293248314677],
        [1.57526140460083, 0.8262120951464564],
        [-5, 7, 7, 7],
        [0.6531651844482192, -0.7292086148425057],
    ),
    # seed 216
    (
        [
            [-1.395809263826504, -1.1314639117060625, 1.0018736619435413],
            [0.9470667721419843, 3.922324415708138, -2.445971241291537],
            [0.3298667473370962, -1.3718557014257233, -0.43270961668501584],
            [-0.33751738843871804, 0.03570201473234017, 0.9334174276096046],
        ],
        [3446.6283485805125, -583.2325884825951, -164.7810787606938, -0.3037488447563419],
        [-2808.2249024818375, -0.0024971453828077144, -8.148070373451686],
        [-65.48731326813548, -0.0021042470755022833, 6.334588101501159],
        [0, -1, -1, -1],
        [-3486.028779900418, -0.0021199858361663883, -3.50403321859497],
    ),
    # seed 924
    (
        [
            [-2.131097056106029e-07, 8.804752879678093e-07, -7.29288149801792e-07],
            [2.1568351037082323e-08, -1.6754050474297043e-06, 4.3666012159082386e-07],
            [-2.1568351037082323e-08, 1.6754050474297043e-06, -4.3666012159082386e-07],
            [-1.4701382684622024e-06, 6.747261905801302e-07, -1.0995232468861083e-06],
            [2.5609342785945898e-08, -2.4487840761948333e-06, 2.049223177532909e-07],
            [-1.07818766922048e-07, 1.7195981196014382e-06, -4.2411816658023195e-07],
        ],
        [
            1.015333649832782e-06,
            3.88518493184561e-06,
            -3.8432201431453346e-06,
            4.069273102739814e-06,
            2.0406112342094936e-06,
            -4.174424567818722e-06,
        ],
        [-2.064365669288942, -2.6136324732966276, -2.2951027302813807],
        [-1.1853919720037183, -1.0429274476387558, -2.0815211300461858],
        [2, 2, 7, 2, 7, 7],
        [-1.5028802592674353, -1.1849204257810382, -2.3233559447268037],
    ),
]


@pytest.mark.parametrize("case", FUZZED, ids=["seed31", "seed19", "seed216", "seed924"])
def test_fuzzed_conflicts_match_the_exact_optimum(case):
    a, b, lo, hi, prio, u_nom = (np.array(v, dtype=float) if i != 4 else v
                                 for i, v in enumerate(case))  # fmt: skip
    r = _check_against_reference(a, b, lo, hi, prio, u_nom)
    assert not np.allclose(r.u, np.clip(u_nom, lo, hi), rtol=0, atol=1e-12)  # not the nominal
    want, n = _lexicographic(a, b, lo, hi, prio, u_nom)
    got = _levels_of(a, b, n, r.u, prio)
    for p in want:  # every level at its exact optimum (to the tolerances)
        assert got[p] == pytest.approx(want[p], rel=1e-6, abs=1e-8), (p, got, want)


def test_a_better_higher_level_outweighs_a_lower_levels_limit():
    """Found by fuzzing (nonlinear rows, seed 50): the search had evaluated an input with the
    top row at 9.44e-6 (its best value found), but the choice kept the least-violation point
    (1.30e-5) because that input made lower rows worse than at the nominal; a lower level's
    no-worse limit now never outweighs a better higher level (a dense grid's best: 9.438e-6)."""
    system = dtcbf.LinearSystem(np.eye(2), np.eye(2))

    def disc(c, rad, sign, s, name):
        return Barrier(lambda x: s * sign * (rad**2 - (x[0] - c[0]) ** 2 - (x[1] - c[1]) ** 2),
                       name=name)  # fmt: skip

    rows = [
        (disc((2.96945225e-03, -4.04971369), 1.4799454226594455, 1, 1e-6, "h0"), 0.9880140701354249, 1),
        (disc((-0.30163323, -1.65224858), 0.7462911046936627, -1, 1.0, "h1"), 0.6210455805296943, 0),
        (disc((-4.58656297, -1.18005208), 0.7831937152399562, 1, 1e6, "h2"), 0.43635779586472323, -2),
    ]  # fmt: skip
    flt = SafetyFilter(
        system, [HighOrderCBF(h, gammas=(g,), priority=p) for h, g, p in rows],
        u_min=[-1.68397174, -1.14101847], u_max=[1.24168573, -0.27788451],
    )  # fmt: skip
    r = flt.solve(np.array([-0.19093152, 0.53434886]), np.array([-1.69854749, -0.00579157]))
    assert not r.feasible
    assert -r.constraints["psi1[h0]"] == pytest.approx(9.438e-6, rel=1e-3)  # was 1.296e-5


def test_a_top_priority_without_live_rows_leaves_the_conflict_to_the_next():
    """Found in review: the top priority's row is flat at the nominal (not live), the next
    level's min-max problem is infeasible because rows that never give way conflict (an
    adaptive CBF's gain limits, m = 3, unequal betas), and the least violation crashed with
    a bare ValueError (zeta was None) instead of reporting the conflict as one level does."""
    T = 0.1
    A = np.array([[1.0, T, 0.0], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    system = dtcbf.LinearSystem(A, np.array([[0.0], [0.0], [T]]))
    ada = AdaptiveCBF(dtcbf.upper_limit(0, 1.0, name="h"), 3, betas=(0.12, 0.61))
    aux = ((np.array([0.7614, 0.1109]), np.array([0.5])), None)
    results = []
    for priority in (1, 0):
        top = HighOrderCBF(Barrier(lambda x: 1.0 - x[2] ** 2, name="q"), gammas=(0.5,),
                           priority=priority)  # fmt: skip
        flt = SafetyFilter(system, [ada, top])
        results.append(flt.solve(np.zeros(3), [0.0], aux=aux, commit=False))
    for r in results:
        assert not r.feasible and r.status is dtcbf.Status.NO_FEASIBLE_FOUND
        assert "gamma1_max[h]" in r.gave_way
    np.testing.assert_allclose(results[0].u, results[1].u, atol=1e-9)
