"""Closed-loop simulation and the Trajectory it returns: shapes, persistence, pandas, Ctrl-C."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

import dtcbf

DT = 0.05
STEPS = 25


def plant():
    A = np.array([[0.9, 0.2], [-0.1, 0.95]])
    return dtcbf.LinearSystem(A, np.array([[0.0], [1.0]]), dt=DT)


def make_filter(sys_, **kw):
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(0.3, 0.4))
    clf = dtcbf.CLF(lambda x: float(x @ x), c3=0.05, weight=10.0, name="V")
    return dtcbf.SafetyFilter(sys_, [cbf], clf=clf, u_min=-5.0, u_max=5.0, **kw)


def push(k, x):
    return np.array([3.0])


@pytest.fixture
def traj():
    sys_ = plant()
    return dtcbf.simulate(
        sys_, make_filter(sys_), np.zeros(2), steps=STEPS, nominal=push, meta={"run": "unit"}
    )


def test_trajectory_shapes(traj):
    N = STEPS
    assert traj.steps == N and not traj.partial
    assert traj.t.shape == (N + 1,) and traj.x.shape == (N + 1, 2)
    assert traj.u.shape == (N, 1) and traj.u_nom.shape == (N, 1)
    for name in ("feasible", "status", "policy", "solve_time", "diagnosis"):
        assert getattr(traj, name).shape == (N,), name
    assert traj.feasible.dtype == bool
    assert set(traj.barriers) == {"h"} and traj.barriers["h"].shape == (N + 1,)
    assert set(traj.constraints) == {"psi2[h]", "clf[V]"}
    assert all(v.shape == (N,) for v in traj.constraints.values())
    assert {"h", "psi1[h]", "psi2[h]", "V"} <= set(traj.values)
    assert set(traj.extras) == {"delta[V]"} and traj.extras["delta[V]"].shape == (N,)
    assert_allclose(traj.t, DT * np.arange(N + 1), rtol=0, atol=1e-15, err_msg="t = k dt")
    assert traj.meta == {"run": "unit", "steps_requested": N}
    assert traj.feasible.all() and np.all(traj.solve_time > 0)
    assert set(traj.status) == {"solved"} and set(traj.policy) == {"optimal"}
    assert traj.infeasible_steps.size == 0


def test_trajectory_is_consistent_with_the_plant(traj):
    sys_ = plant()
    for k in range(traj.steps):
        assert_allclose(traj.x[k + 1], sys_.step(traj.x[k], traj.u[k]), rtol=0, atol=1e-15,
                        err_msg=f"x_{k + 1} != f(x_k, u_k)")  # fmt: skip
    assert_allclose(traj.barriers["h"], 1.0 - traj.x[:, 0], rtol=0, atol=1e-15,
                    err_msg="h recorded along x")  # fmt: skip
    assert_allclose(traj.values["h"], traj.barriers["h"][:-1], rtol=0, atol=1e-15,
                    err_msg="report h(x_k) == recorded barrier")  # fmt: skip
    assert np.any(np.abs(traj.u - traj.u_nom) > 1e-6), "the filter never acted (vacuous run)"


def test_time_is_step_count_without_dt():
    sys_ = dtcbf.LinearSystem(np.eye(1), np.eye(1))
    tr = dtcbf.simulate(sys_, None, np.zeros(1), steps=4, nominal=lambda k, x: np.ones(1))
    assert_array_equal(tr.t, np.arange(5.0))


def test_zero_steps():
    sys_ = plant()
    tr = dtcbf.simulate(sys_, make_filter(sys_), [0.1, 0.0], steps=0, nominal=push)
    assert tr.x.shape == (1, 2) and tr.u.shape == (0, 1) and tr.feasible.shape == (0,)
    assert_allclose(tr.x[0], [0.1, 0.0], rtol=0, atol=0, err_msg="x0 recorded")


def test_progress_callback():
    sys_ = plant()
    calls = []
    dtcbf.simulate(sys_, None, np.zeros(2), steps=5, nominal=push,
                   progress=lambda done, total: calls.append((done, total)))  # fmt: skip
    assert calls == [(k, 5) for k in range(1, 6)]


# -- persistence ---------------------------------------------------------------------------------
def test_save_load_round_trip(traj, tmp_path):
    path = traj.save(tmp_path / "sub" / "run.npz")
    assert path.exists() and path.name == "run.npz"
    assert not list(path.parent.glob(".*.tmp")), "the atomic write left a temporary file"
    with np.load(path, allow_pickle=False) as data:
        files = set(data.files)
        meta = json.loads(str(data["meta"]))
    assert {"t", "x", "u", "u_nom", "feasible", "status", "policy", "solve_time"} <= files
    assert {"barriers/h", "constraints/psi2[h]", "constraints/clf[V]", "extras/delta[V]",
            "values/psi1[h]"} <= files  # fmt: skip
    assert meta == {"run": "unit", "steps_requested": STEPS, "partial": False}

    back = dtcbf.Trajectory.load(path)
    for name in ("t", "x", "u", "u_nom", "solve_time"):
        assert_allclose(getattr(back, name), getattr(traj, name), rtol=0, atol=0,
                        err_msg=f"{name} changed in the round trip")  # fmt: skip
    assert_array_equal(back.feasible, traj.feasible)
    assert back.feasible.dtype == bool
    assert_array_equal(back.status, traj.status)
    assert_array_equal(back.policy, traj.policy)
    for group in ("barriers", "values", "constraints", "extras"):
        a, b = getattr(traj, group), getattr(back, group)
        assert set(a) == set(b), group
        for key in a:
            assert_allclose(b[key], a[key], rtol=0, atol=0, err_msg=f"{group}/{key} changed")
    assert back.meta == traj.meta and back.partial is False


def test_save_overwrites_atomically(traj, tmp_path):
    path = tmp_path / "run.npz"
    path.write_bytes(b"old content")
    traj.save(path)
    assert dtcbf.Trajectory.load(path).steps == STEPS


def test_to_pandas(traj):
    df = traj.to_pandas()
    assert len(df) == STEPS
    for col in ("t", "x1", "x2", "u1", "u_nom1", "feasible", "status", "solve_time",
                "row:psi2[h]", "row:clf[V]", "h", "psi1[h]", "delta[V]"):  # fmt: skip
        assert col in df.columns, col
    assert_allclose(df["x1"].to_numpy(), traj.x[:-1, 0], rtol=0, atol=0, err_msg="x1 column")
    assert_allclose(df["u1"].to_numpy(), traj.u[:, 0], rtol=0, atol=0, err_msg="u1 column")
    assert_allclose(df["row:psi2[h]"].to_numpy(), traj.constraints["psi2[h]"], rtol=0, atol=0,
                    err_msg="constraint column")  # fmt: skip
    assert_allclose(df["t"].to_numpy(), traj.t[:-1], rtol=0, atol=0, err_msg="t column")


# -- interruption and errors ---------------------------------------------------------------------
def test_keyboard_interrupt_gives_partial_trajectory(traj, tmp_path):
    sys_ = plant()
    stop_at = 7

    def nominal(k, x):
        if k == stop_at:
            raise KeyboardInterrupt
        return np.array([3.0])

    with pytest.raises(dtcbf.SimulationInterrupted) as info:
        dtcbf.simulate(sys_, make_filter(sys_), np.zeros(2), steps=STEPS, nominal=nominal)
    assert isinstance(info.value, KeyboardInterrupt), "Ctrl-C must stay a KeyboardInterrupt"
    part = info.value.trajectory
    assert part.partial and part.steps == stop_at
    assert part.x.shape == (stop_at + 1, 2) and part.barriers["h"].shape == (stop_at + 1,)
    assert part.constraints["psi2[h]"].shape == (stop_at,)
    assert_allclose(part.x, traj.x[: stop_at + 1], rtol=0, atol=1e-14,
                    err_msg="the partial run must equal the first steps of a full run")  # fmt: skip
    assert part.meta["steps_requested"] == STEPS
    back = dtcbf.Trajectory.load(part.save(tmp_path / "partial.npz"))
    assert back.partial is True and back.steps == stop_at


def test_interrupt_inside_the_system_step():
    calls = {"n": 0}

    def step(x, u, k):
        calls["n"] += 1
        if k == 3:
            raise KeyboardInterrupt
        return x + u

    sys_ = dtcbf.DiscreteSystem(step, nx=1, nu=1)
    with pytest.raises(dtcbf.SimulationInterrupted) as info:
        dtcbf.simulate(sys_, None, np.zeros(1), steps=10, nominal=lambda k, x: np.ones(1))
    assert info.value.trajectory.steps == 3
    assert_allclose(info.value.trajectory.x[:, 0], [0, 1, 2, 3], rtol=0, atol=0, err_msg="x")


def test_infeasible_error_carries_partial_trajectory():
    sys_ = plant()
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(0.9, 0.9))
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=-0.1, u_max=5.0, infeasible="raise")
    with pytest.raises(dtcbf.InfeasibleError) as info:
        dtcbf.simulate(sys_, flt, np.array([0.0, 3.0]), steps=50, nominal=push)
    part = info.value.trajectory
    assert part.partial and part.steps < 50
    assert info.value.result.feasible is False
    assert part.feasible.all(), "steps before the failing one were feasible"


def test_least_violation_steps_are_recorded():
    sys_ = plant()
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(0.9, 0.9))
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=-0.1, u_max=5.0)
    tr = dtcbf.simulate(sys_, flt, np.array([0.0, 3.0]), steps=30, nominal=push)
    bad = tr.infeasible_steps
    assert bad.size > 0, "test setup: the weak braking bound must make some steps infeasible"
    assert set(tr.status[bad]) == {"infeasible"} and set(tr.policy[bad]) == {"least-violation"}
    assert all(tr.diagnosis[bad]), "infeasible steps carry their diagnosis"
    assert not any(tr.diagnosis[tr.feasible]), "feasible steps carry none"
    assert np.all(tr.u >= -0.1 - 1e-12), "least violation keeps the input bounds"


# -- unfiltered ----------------------------------------------------------------------------------
def test_unfiltered_simulation():
    sys_ = plant()
    h = dtcbf.upper_limit(0, 1.0, name="h")
    nominal = lambda k, x: np.array([np.sin(0.3 * k)])
    tr = dtcbf.simulate(sys_, None, np.array([0.2, -0.1]), steps=STEPS, nominal=nominal,
                        barriers=[h])  # fmt: skip
    assert_array_equal(tr.u, tr.u_nom)
    assert set(tr.status) == {"unfiltered"} and set(tr.policy) == {"nominal"}
    assert tr.feasible.all() and np.all(tr.solve_time == 0)
    assert tr.constraints == {} and tr.values == {} and tr.extras == {}
    x = np.array([0.2, -0.1])
    for k in range(STEPS):
        assert_allclose(tr.x[k], x, rtol=0, atol=1e-14, err_msg=f"x_{k}")
        x = sys_.A @ x + sys_.B @ nominal(k, x)
    assert_allclose(tr.barriers["h"], 1.0 - tr.x[:, 0], rtol=0, atol=1e-15, err_msg="h")


def test_unfiltered_without_barriers_records_none():
    tr = dtcbf.simulate(plant(), None, np.zeros(2), steps=3, nominal=push)
    assert tr.barriers == {}


def test_simulate_resets_the_filter():
    """Two runs with the same filter object give the same trajectory."""
    sys_ = plant()
    flt = make_filter(sys_)
    a = dtcbf.simulate(sys_, flt, np.zeros(2), steps=10, nominal=push)
    b = dtcbf.simulate(sys_, flt, np.zeros(2), steps=10, nominal=push)
    assert_allclose(a.x, b.x, rtol=0, atol=0, err_msg="runs must not share state")


def test_rollout_uses_control_affine_structure_consistently(rng):
    """The batched first step from (f0, G) equals stepping each candidate."""
    from dtcbf.experiments.arm import ArmSetup, build_system, initial_state

    system = build_system(ArmSetup())
    x = initial_state() + 0.1 * rng.standard_normal(6)
    U = 500.0 * rng.standard_normal((7, 3))
    xs = system.rollout(x, U, 3, 2)
    for b in range(7):
        x1 = system.step(x, U[b], 3)
        x2 = system.step(x1, U[b], 4)
        np.testing.assert_allclose(xs[1, b], x1, rtol=1e-12, atol=1e-12, err_msg="first step")
        np.testing.assert_allclose(xs[2, b], x2, rtol=1e-12, atol=1e-12, err_msg="second step")


def test_to_pandas_has_policy_and_diagnosis():
    sys_ = plant()
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(0.9, 0.9))
    flt = dtcbf.SafetyFilter(sys_, [cbf], u_min=-0.1, u_max=5.0)
    tr = dtcbf.simulate(sys_, flt, np.array([0.0, 3.0]), steps=30, nominal=push)
    assert tr.infeasible_steps.size > 0, "test setup: some steps must be infeasible"
    df = tr.to_pandas()
    assert_array_equal(df["policy"].to_numpy(), tr.policy)
    assert_array_equal(df["diagnosis"].to_numpy(), tr.diagnosis)
    bad = tr.infeasible_steps
    assert set(df["policy"].iloc[bad]) == {"least-violation"}
    assert all(df["diagnosis"].iloc[bad]) and not any(df["diagnosis"][df["feasible"]])


# -- file permissions ----------------------------------------------------------------------------
@pytest.mark.skipif(os.name != "posix", reason="POSIX permission bits")
@pytest.mark.parametrize("umask", [None, 0o022, 0o002, 0o077])
def test_written_files_get_the_umask_mode(traj, tmp_path, umask):
    """Like any new file: 0o666 & ~umask (not mkstemp's 0o600)."""
    from dtcbf.io import write_json

    old = os.umask(0o022 if umask is None else umask)
    if umask is None:  # the process's own umask
        os.umask(old)
    current = old if umask is None else umask
    expected = 0o666 & ~current
    try:
        npz = traj.save(tmp_path / "run.npz")
        js = write_json(tmp_path / "summary.json", {"a": 1})
    finally:
        os.umask(old)
    for path in (npz, js):
        assert stat.S_IMODE(path.stat().st_mode) == expected, (path.name, oct(expected))


# -- a plant that is not the filter's model ---------------------------------------------------
def _lti_model_and_filter(b=0.1):
    model = dtcbf.LinearSystem(np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [b]]), dt=0.1)
    cbf = dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0, name="h"), gammas=(0.4, 0.4))
    return model, dtcbf.SafetyFilter(model, [cbf], u_min=[-1.0], u_max=[1.0])


def _pd(k, x):
    return np.array([4.0 * (1.5 - x[0]) - 2.0 * x[1]])


def test_a_copy_of_the_model_as_plant_is_the_models_run():
    import copy

    model, flt = _lti_model_and_filter()
    same = dtcbf.simulate(model, flt, np.zeros(2), steps=80, nominal=_pd)
    plant = copy.deepcopy(model)
    other = dtcbf.simulate(plant, flt, np.zeros(2), steps=80, nominal=_pd)
    assert_array_equal(other.x, same.x)
    assert_array_equal(other.u, same.u)
    assert other.meta["model_mismatch"] is True and "model_mismatch" not in same.meta
    assert other.meta["plant"] == other.meta["model"] == model.name
    assert_array_equal(other.values["model_error"], np.zeros(80))


def test_a_mismatched_plant_records_the_models_error():
    """The filter believes the input is 20 % weaker than it is: the plant leaves the model's
    predictions (recorded per step); the verdicts are the model's."""
    model, flt = _lti_model_and_filter(b=0.1)
    plant = dtcbf.LinearSystem(model.A, 1.2 * model.B, dt=0.1, name="stronger plant")
    tr = dtcbf.simulate(plant, flt, np.zeros(2), steps=80, nominal=_pd)
    assert tr.meta == {**tr.meta, "plant": "stronger plant", "model": model.name,
                       "model_mismatch": True}  # fmt: skip
    err = tr.values["model_error"]
    predicted = np.array([model.step(tr.x[k], tr.u[k], k) for k in range(80)])
    assert_allclose(err, np.linalg.norm(tr.x[1:] - predicted, axis=1), rtol=0, atol=1e-15)
    assert err.max() > 0
    # the verdicts are the model's problem at the plant's states (some steps are infeasible
    # here, as they are on the exact model: the input bound is tight)
    assert not tr.feasible.all()
    for k in range(80):
        assert flt.solve(tr.x[k], tr.u_nom[k], k).feasible == tr.feasible[k]


def test_a_plant_of_other_sizes_is_refused():
    model, flt = _lti_model_and_filter()
    plant = dtcbf.LinearSystem(np.eye(3), np.zeros((3, 1)), dt=0.1, name="three states")
    with pytest.raises(dtcbf.ShapeError, match=r"'three states' has nx = 3.*same state and input"):
        dtcbf.simulate(plant, flt, np.zeros(3), steps=5, nominal=_pd)
