"""Bad inputs raise a :class:`dtcbf.DTCBFError` naming the argument, the value and the fix.

Never a bare NumPy or Python exception (``IndexError``, ``AttributeError``, a ``TypeError`` or
``ValueError`` from a matmul or a float conversion, ``MemoryError``), and never a silent
conversion (complex values cut to their real part, a string read as a number).
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

import dtcbf
from dtcbf.errors import as_matrix, as_vector
from dtcbf.sim import simulation

# A number that is silently cut to 0.5 by np.asarray(..., dtype=float) (with only a warning).
CPLX = np.complex128(0.5 + 0.25j)


def one_state(name: str = "one") -> dtcbf.LinearSystem:
    return dtcbf.LinearSystem(np.eye(1), np.eye(1), name=name)


def plant(step, *, nx=2, nu=1, **kw) -> dtcbf.DiscreteSystem:
    return dtcbf.DiscreteSystem(step, nx=nx, nu=nu, name="plant", **kw)


def zero_nominal(k, x):
    return [0.0]


# -- 1. dt -------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", ["a", 1j, [0.1, 0.2], object()])
def test_dt_that_is_not_a_number_names_dt(bad):
    with pytest.raises(dtcbf.ValidationError, match=r"^dt = .*the sampling time must be a finite"):
        dtcbf.DiscreteSystem(lambda x, u, k: x, nx=1, nu=1, dt=bad)
    with pytest.raises(dtcbf.ValidationError, match=r"^dt = "):
        dtcbf.LinearSystem(np.eye(1), np.eye(1), dt=bad)


# -- 2. a step returning a string or complex values --------------------------------------------
@pytest.mark.parametrize(
    "ret, what",
    [
        ("abc", r"a string: 'abc'"),
        ("1.5", r"a string: '1.5'"),  # not read as the number 1.5
        (np.array([1.0 + 2.0j, 0.0]), r"complex values"),
        (np.array([CPLX, CPLX]), r"complex values"),
        (None, r"None"),
    ],
)
def test_step_returning_non_real_values_names_the_step_function(ret, what):
    sys_ = plant(lambda x, u, k: ret)
    pattern = rf"^plant\.step returned {what}.*it must return the next state as a vector of nx = 2"
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        sys_.step(np.zeros(2), np.zeros(1))
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        sys_.step_batch(np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        sys_.rollout(np.zeros(2), np.zeros((3, 1)), 0, 2)
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        dtcbf.simulate(sys_, None, [0.0, 0.0], steps=2, nominal=zero_nominal)


def test_complex_step_is_never_cut_to_its_real_part():
    sys_ = plant(lambda x, u, k: x + 1e-3j)
    with pytest.raises(dtcbf.ValidationError, match=r"complex values.*np\.real") as info:
        sys_.step(np.zeros(2), np.zeros(1))
    assert not isinstance(info.value, np.exceptions.ComplexWarning)


@pytest.mark.parametrize("ret", ["abc", np.zeros((3, 2)) + 1j])
def test_step_batch_returning_non_real_values_names_step_batch(ret):
    sys_ = plant(lambda x, u, k: x, step_batch=lambda X, U, k: ret)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^plant\.step_batch returned (a string|complex)"
    ):
        sys_.step_batch(np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(dtcbf.ValidationError, match=r"^plant\.step_batch returned"):
        sys_.rollout(np.zeros(2), np.zeros((3, 1)), 0, 1)


def test_control_affine_returning_complex_values_names_control_affine():
    sys_ = plant(lambda x, u, k: x, control_affine=lambda x, k: (x, np.ones((2, 1)) * 1j))
    with pytest.raises(
        dtcbf.ValidationError, match=r"^plant\.control_affine \(G\) returned complex"
    ):
        sys_.rollout(np.zeros(2), np.zeros((3, 1)), 0, 1)
    with pytest.raises(dtcbf.ValidationError, match=r"^plant\.control_affine G holds complex"):
        sys_.affine_terms(np.zeros(2))


# -- 3. a barrier returning a string or a complex number --------------------------------------
@pytest.mark.parametrize(
    "ret, what",
    [("abc", r"a string: 'abc'"), (1.0 + 2.0j, r"complex values"), (CPLX, r"complex values")],
)
def test_barrier_returning_non_real_values_names_the_barrier(ret, what):
    bar = dtcbf.Barrier(lambda x: ret, name="hb")
    pattern = rf"^barrier 'hb' returned {what}.*it must return one real number h\(x\)"
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        bar(np.zeros(2))
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        bar.batch(np.zeros((3, 2)))


@pytest.mark.parametrize("ret", ["abc", np.zeros(3) + 1j])
def test_barrier_fn_batch_returning_non_real_values_names_the_barrier(ret):
    bar = dtcbf.Barrier(lambda x: 0.0, fn_batch=lambda X: ret, name="hb")
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'hb' \(fn_batch\) returned"):
        bar.batch(np.zeros((3, 2)))


# -- 4. control_affine of the wrong shape, in rollout -----------------------------------------
def test_rollout_checks_the_shapes_of_control_affine():
    wrong_g = plant(lambda x, u, k: x, control_affine=lambda x, k: (x, np.ones((2, 2))))
    with pytest.raises(
        dtcbf.ShapeError, match=r"^plant\.control_affine G has shape \(2, 2\), expected \(2, 1\)"
    ):
        wrong_g.rollout(np.zeros(2), np.zeros((3, 1)), 0, 1)
    wrong_f0 = plant(lambda x, u, k: x, control_affine=lambda x, k: (np.zeros(3), np.ones((2, 1))))
    with pytest.raises(
        dtcbf.ShapeError, match=r"^plant\.control_affine f0 has shape \(3,\), expected \(2,\)"
    ):
        wrong_f0.rollout(np.zeros(2), np.zeros((2, 1)), 0, 2)
    not_a_pair = plant(lambda x, u, k: x, control_affine=lambda x, k: x)
    with pytest.raises(dtcbf.ValidationError, match=r"^plant\.control_affine returned .*pair"):
        not_a_pair.rollout(np.zeros(2), np.zeros((2, 1)), 0, 1)
    # and through the filter, which predicts with rollout
    flt = dtcbf.SafetyFilter(
        wrong_g, [dtcbf.HighOrderCBF(dtcbf.upper_limit(0, 1.0), gammas=(0.5,))], u_min=-1, u_max=1
    )
    with pytest.raises(dtcbf.ShapeError, match=r"control_affine G has shape \(2, 2\)"):
        flt.solve(np.zeros(2), np.zeros(1))


def test_rollout_with_a_correct_control_affine_still_agrees_with_step():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    Bm = np.array([0.0, 0.1])  # one input column given as a vector
    sys_ = plant(
        lambda x, u, k: A @ x + Bm * u[0], control_affine=lambda x, k: (A @ x, Bm)
    )  # fmt: skip
    U = np.array([[0.0], [1.0], [-2.0]])
    xs = sys_.rollout(np.array([0.3, -0.2]), U, 0, 3)
    for b in range(3):
        x = np.array([0.3, -0.2])
        for i in range(3):
            x = sys_.step(x, U[b])
            np.testing.assert_allclose(xs[i + 1, b], x, rtol=1e-14, atol=1e-15)
    # the checked path runs in rollout: a G of the wrong shape is caught (fails on HEAD)
    bad = plant(lambda x, u, k: x, control_affine=lambda x, k: (A @ x, np.ones(3)))
    with pytest.raises(dtcbf.ShapeError, match=r"^plant\.control_affine G has shape \(3, 1\)"):
        bad.rollout(np.zeros(2), U, 0, 1)


# -- 5/6. helper barriers that read beyond the state ------------------------------------------
@pytest.mark.parametrize(
    "make, reads",
    [
        (lambda: dtcbf.upper_limit(5, 1.0), 5),
        (lambda: dtcbf.lower_limit(2, -1.0), 2),
        (lambda: dtcbf.box([-1.0, -1.0], [1.0, 1.0], indices=[0, 3])[-1], 3),
        (lambda: dtcbf.joint_limits([-1.0, -1.0], [1.0, 1.0])[-1], 1),
    ],
)
def test_limit_helpers_record_the_state_index_they_read(make, reads):
    bar = make()
    with pytest.raises(
        dtcbf.ValidationError,
        match=rf"^barrier '{bar.name}' reads x\[{reads}\] but the system has nx = 1 state",
    ):
        bar.check_state_size(1)
    bar.check_state_size(reads + 1)  # enough states: nothing raised
    # the blocks know the system only when given it
    with pytest.raises(dtcbf.ValidationError, match=rf"reads x\[{reads}\].*HighOrderCBF"):
        dtcbf.HighOrderCBF(bar, gammas=(0.5,)).check_system(one_state())
    with pytest.raises(dtcbf.ValidationError, match=rf"reads x\[{reads}\].*AdaptiveCBF"):
        dtcbf.AdaptiveCBF(bar, 1).check_system(one_state())
    # evaluating it on a short state: a ValidationError chained to the IndexError
    with pytest.raises(
        dtcbf.ValidationError, match=rf"^barrier '{bar.name}' failed at a state"
    ) as e:
        bar(np.zeros(1))
    assert isinstance(e.value.__cause__, IndexError)
    with pytest.raises(dtcbf.ValidationError, match=rf"^barrier '{bar.name}' failed at the batch"):
        bar.batch(np.zeros((3, 1)))


def test_half_space_records_the_length_of_its_normal():
    bar = dtcbf.half_space([1.0, 2.0, 3.0], 1.0, name="hs")
    with pytest.raises(
        dtcbf.ValidationError,
        match=r"^barrier 'hs' is a half-space with a normal of length 3, but the system has nx = 2",
    ):
        bar.check_state_size(2)
    with pytest.raises(dtcbf.ValidationError, match=r"normal of length 3.*nx = 4"):
        bar.check_state_size(4)
    bar.check_state_size(3)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^barrier 'hs' failed at a state of shape \(2,\)"
    ):
        bar(np.zeros(2))
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'hs' failed at the batch"):
        bar.batch(np.zeros((4, 2)))


@pytest.mark.parametrize(
    "bar", [dtcbf.upper_limit(5, 1.0), dtcbf.half_space([1.0, 1.0], 1.0)], ids=["limit", "half"]
)
def test_barrier_too_big_for_the_system_in_simulate_and_the_filter(bar):
    sys1 = one_state()
    with pytest.raises(dtcbf.ValidationError, match=r"simulate\(barriers=\.\.\.\), system 'one'"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=zero_nominal, barriers=[bar])
    cbf = dtcbf.HighOrderCBF(bar, gammas=(0.5,))
    # the filter checks the barrier against the system when it is built
    for kw in ({}, {"check_relative_degree": False}):
        with pytest.raises(
            dtcbf.ValidationError, match=rf"^barrier '{bar.name}' (reads|is a half)"
        ):
            dtcbf.SafetyFilter(sys1, [cbf], u_min=-1.0, u_max=1.0, **kw)
    # a barrier that declares nothing still fails with the wrapped evaluation error
    opaque = dtcbf.HighOrderCBF(dtcbf.Barrier(bar.fn, name=bar.name), gammas=(0.5,))
    unchecked = dtcbf.SafetyFilter(
        sys1, [opaque], u_min=-1.0, u_max=1.0, check_relative_degree=False
    )  # fmt: skip
    with pytest.raises(dtcbf.ValidationError, match=rf"^barrier '{bar.name}' failed at"):
        unchecked.solve([0.0], [0.0])


@pytest.mark.parametrize(
    "fn, cause",
    [
        (lambda x: x[3], IndexError),
        (lambda x: len(x[0]), TypeError),
        (lambda x: np.ones(3) @ x, ValueError),
        (lambda x: {"a": 1}["b"], KeyError),
    ],
)
def test_barrier_evaluation_errors_are_wrapped_and_chained(fn, cause):
    bar = dtcbf.Barrier(fn, name="hf")
    with pytest.raises(
        dtcbf.ValidationError,
        match=rf"^barrier 'hf' failed at a state of shape \(1,\): {cause.__name__}",
    ) as info:
        bar(np.zeros(1))
    assert isinstance(info.value.__cause__, cause)
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'hf' failed at a state"):
        bar.batch(np.zeros((2, 1)))


# -- 7. a CLF whose V is not scalar -----------------------------------------------------------
def test_clf_returning_a_vector_names_the_clf():
    sys1 = one_state()
    clf = dtcbf.CLF(lambda x: np.array([1.0, 2.0]), c3=0.1, name="Vv")
    with pytest.raises(
        dtcbf.ShapeError, match=r"^CLF 'Vv': V returned shape \(2,\); V must return"
    ):
        clf.rows(np.zeros((2, 3, 1)), np.zeros((3, 1)), None)
    with pytest.raises(dtcbf.ShapeError, match=r"^CLF 'Vv': V returned shape \(2,\)"):
        dtcbf.SafetyFilter(sys1, clf=clf).solve([0.0], [0.0])
    batch = dtcbf.CLF(lambda x: 0.0, V_batch=lambda X: np.zeros((X.shape[0], 2)), c3=0.1, name="Vb")
    with pytest.raises(dtcbf.ShapeError, match=r"^CLF 'Vb': V_batch returned shape \(1, 2\) for 1"):
        dtcbf.SafetyFilter(sys1, clf=batch).solve([0.0], [0.0])
    text = dtcbf.CLF(lambda x: "abc", c3=0.1, name="Vs")
    with pytest.raises(dtcbf.ValidationError, match=r"^CLF 'Vs' \(V\) returned a string"):
        text.report(np.zeros((2, 1, 1)), None)


# -- 8. AdaptiveCBF arguments -----------------------------------------------------------------
BAR = dtcbf.upper_limit(0, 1.0, name="h")


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"betas": (0.5,)}, r"^betas = \(0\.5,\) \(1 entry\); give a pair of two numbers"),
        ({"betas": 0.5}, r"^betas = 0\.5 \(not a sequence\); give a pair"),
        ({"betas": (0.5, 0.5, 0.5)}, r"^betas = .*\(3 entries\)"),
        (
            {"gamma_m_bounds": (0.1, 0.5, 0.9)},
            r"^gamma_m_bounds = \(0\.1, 0\.5, 0\.9\) \(3 entries\)",
        ),
        ({"gamma_m_bounds": None}, r"^gamma_m_bounds = None \(not a sequence\)"),
        ({"gamma_m_bounds": ("a", 0.5)}, r"^gamma_m_bounds\[0\] must be a number, got 'a'"),
        ({"clf": 3}, r"^clf = 3; give a dtcbf\.GainCLF"),
        ({"clf": {"targets": 0.5}}, r"^clf = \{'targets': 0\.5\}; give a dtcbf\.GainCLF"),
        ({"gamma0": CPLX}, r"^gamma0 holds complex values"),
        ({"gamma0": None}, r"^gamma0 must be a number or one per gain"),
        ({"gamma_min": CPLX}, r"^gamma_min = .* is complex"),
    ],
)
def test_adaptive_cbf_bad_arguments_name_the_argument(kwargs, pattern):
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        dtcbf.AdaptiveCBF(BAR, 2, **kwargs)


def test_gain_clf_targets_are_checked_at_construction():
    with pytest.raises(dtcbf.ValidationError, match=r"^GainCLF targets must be a number"):
        dtcbf.GainCLF(targets="a")
    with pytest.raises(dtcbf.ValidationError, match=r"^GainCLF targets = nan; give a finite"):
        dtcbf.GainCLF(targets=float("nan"))


# -- 9. simulate(barriers=...) ----------------------------------------------------------------
@pytest.mark.parametrize(
    "barriers, pattern",
    [
        ([3], r"^barriers\[0\] is 3 \(int\); every recorded barrier must be a dtcbf\.Barrier"),
        ([BAR, "h"], r"^barriers\[1\] is 'h' \(str\)"),
        (3, r"^barriers = 3; give a sequence of dtcbf\.Barrier"),
        ("h", r"^barriers = 'h'; give a sequence"),
    ],
)
def test_simulate_barriers_that_are_not_barriers(barriers, pattern):
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        dtcbf.simulate(one_state(), None, [0.0], steps=5, nominal=zero_nominal, barriers=barriers)


def test_simulate_records_a_single_barrier_given_alone():
    traj = dtcbf.simulate(one_state(), None, [0.0], steps=2, nominal=zero_nominal, barriers=BAR)
    np.testing.assert_allclose(traj.barriers["h"], [1.0, 1.0, 1.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^barriers\[0\]"):  # fails on HEAD
        dtcbf.simulate(one_state(), None, [0.0], steps=1, nominal=zero_nominal, barriers=[None])


# -- 10. steps beyond the memory ----------------------------------------------------------------
def test_simulate_too_many_steps_fails_fast_without_allocating():
    t0 = time.perf_counter()
    with pytest.raises(
        dtcbf.ValidationError,
        match=(
            r"^steps = 1000000000000 needs at least [0-9.]+ TB for the trajectory, more than the "
            r"[0-9.]+ [kMGTP]?B of memory available; simulate fewer steps \(e\.g\. in chunks: "
            r"pass the last state as x0\)"
        ),
    ):
        dtcbf.simulate(one_state(), None, [0.0], steps=10**12, nominal=zero_nominal)
    assert time.perf_counter() - t0 < 5.0


def test_simulate_memory_check_uses_the_available_memory(monkeypatch):
    monkeypatch.setattr(simulation, "_available_memory", lambda: 50 * 10**6)
    with pytest.raises(dtcbf.ValidationError, match=r"more than the 50\.0 MB of memory available"):
        dtcbf.simulate(one_state(), None, [0.0], steps=10**7, nominal=zero_nominal)
    # a small run is not checked at all (whatever the memory reported)
    monkeypatch.setattr(simulation, "_available_memory", lambda: 0)
    assert dtcbf.simulate(one_state(), None, [0.0], steps=3, nominal=zero_nominal).steps == 3
    assert simulation._trajectory_bytes(10**12, 1, 1, None, 0) >= (10**12 + 1) * 8 + 2 * 10**12 * 8


def test_available_memory_reads_the_system():
    have = simulation._available_memory()
    if os.path.exists("/proc/meminfo") or hasattr(os, "sysconf"):
        assert have is not None and have > 0


# -- 11. Trajectory.load on files that are not trajectories ---------------------------------------
def _saved(tmp_path) -> tuple[dtcbf.Trajectory, os.PathLike]:
    traj = dtcbf.simulate(one_state(), None, [0.0], steps=3, nominal=zero_nominal, barriers=[BAR])
    return traj, traj.save(tmp_path / "ok.npz")


@pytest.mark.parametrize(
    "content, why",
    [
        (os.urandom(256), r"it is not a NumPy \.npz archive"),
        (b"x, u\n1, 2\n", r"it is not a NumPy \.npz archive"),
        (b"", r"it is not a NumPy \.npz archive"),
        (b"PK\x03\x04" + bytes(64), r"it is not a NumPy \.npz archive"),
    ],
    ids=["random", "text", "empty", "broken-zip"],
)
def test_trajectory_load_garbage_names_the_path(tmp_path, content, why):
    path = tmp_path / "bad.npz"
    path.write_bytes(content)
    with pytest.raises(
        dtcbf.ValidationError,
        match=rf"^'{path}' is not a trajectory written by Trajectory\.save: {why}",
    ):
        dtcbf.Trajectory.load(path)


def test_trajectory_load_npz_without_the_arrays(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(
        dtcbf.ValidationError,
        match=r"is not a trajectory written by Trajectory\.save: it has no t, x, u, u_nom, "
        r"feasible, status, policy, solve_time arrays",
    ):
        dtcbf.Trajectory.load(path)
    npy = tmp_path / "one.npy"
    np.save(npy, np.zeros(3))
    with pytest.raises(dtcbf.ValidationError, match=r"holds a single array of shape \(3,\)"):
        dtcbf.Trajectory.load(npy)


def test_trajectory_load_inconsistent_arrays_and_meta(tmp_path):
    traj, path = _saved(tmp_path)
    back = dtcbf.Trajectory.load(path)  # the round trip still works
    np.testing.assert_array_equal(back.x, traj.x)
    np.testing.assert_array_equal(back.barriers["h"], traj.barriers["h"])
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    cases = {
        "short-x": (dict(arrays, x=arrays["x"][:2]), r"t has shape \(4,\), x \(2, 1\) and u"),
        "status": (
            dict(arrays, status=arrays["status"][:1]),
            r"status has shape \(1,\), expected 3",
        ),
        "group": (dict(arrays, **{"barriers/h": np.zeros(2)}), r"barriers/h has shape \(2,\)"),
        "meta": (dict(arrays, meta=np.array("{not json")), r"JSONDecodeError"),
        "meta-list": (dict(arrays, meta=np.array("[1, 2]")), r"its meta is list, not a JSON"),
    }
    for label, (content, why) in cases.items():
        bad = tmp_path / f"{label}.npz"
        np.savez(bad, **content)
        with pytest.raises(dtcbf.ValidationError, match=rf"is not a trajectory .*{why}"):
            dtcbf.Trajectory.load(bad)


def test_trajectory_load_missing_file_stays_file_not_found(tmp_path):
    """A missing file is the operating system's error (an OSError), not a ValidationError."""
    with pytest.raises(FileNotFoundError):
        dtcbf.Trajectory.load(tmp_path / "nope.npz")
    garbage = tmp_path / "g.npz"
    garbage.write_bytes(b"garbage")
    with pytest.raises(dtcbf.ValidationError):  # fails on HEAD: a bare ValueError
        dtcbf.Trajectory.load(garbage)


def test_trajectory_save_meta_that_is_not_json(tmp_path):
    traj, _ = _saved(tmp_path)
    traj.meta = {"system": one_state()}
    with pytest.raises(dtcbf.ValidationError, match=r"^Trajectory\.meta cannot be saved: "):
        traj.save(tmp_path / "m.npz")


# -- 12. complex values in as_vector / as_matrix ------------------------------------------------
@pytest.mark.parametrize("bad", [[1.0, 2.0j], np.array([CPLX, CPLX]), [CPLX, 1.0], CPLX])
def test_as_vector_refuses_complex_values(bad):
    with pytest.raises(dtcbf.ValidationError, match=r"^x holds complex values .*x must be real"):
        as_vector(bad, "x", 2)


def test_as_matrix_and_the_public_api_refuse_complex_values():
    with pytest.raises(dtcbf.ValidationError, match=r"^A holds complex values"):
        as_matrix([[1.0, 0.5j], [0.0, 1.0]], "A", (2, 2))
    with pytest.raises(dtcbf.ValidationError, match=r"^A holds complex values"):
        dtcbf.LinearSystem(np.eye(2) * CPLX, np.ones((2, 1)))
    with pytest.raises(dtcbf.ValidationError, match=r"^B holds complex values"):
        dtcbf.LinearSystem(np.eye(2), np.ones((2, 1)) * CPLX)
    flt = dtcbf.SafetyFilter(
        one_state(), [dtcbf.HighOrderCBF(BAR, gammas=(0.5,))], u_min=-1.0, u_max=1.0
    )  # fmt: skip
    with pytest.raises(dtcbf.ValidationError, match=r"^x holds complex values"):
        flt.solve(np.array([CPLX]), [0.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^u_nom holds complex values"):
        flt.solve([0.0], np.array([CPLX]))
    with pytest.raises(dtcbf.ValidationError, match=r"^u_max holds complex values"):
        dtcbf.SafetyFilter(one_state(), [dtcbf.HighOrderCBF(BAR, gammas=(0.5,))], u_max=[CPLX])
    with pytest.raises(dtcbf.ValidationError, match=r"^x0 holds complex values"):
        dtcbf.simulate(one_state(), None, [CPLX], steps=1, nominal=zero_nominal)
    with pytest.raises(dtcbf.ValidationError, match=r"^normal holds complex values"):
        dtcbf.half_space([CPLX], 1.0)


def test_as_vector_none_is_not_read_as_nan():
    with pytest.raises(dtcbf.ValidationError, match=r"^x must be an array of numbers, got None"):
        as_vector(None, "x", 2)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^x must be an array of numbers, got \[1\.0, None\]"
    ):
        as_vector([1.0, None], "x", 2)


# -- further bad inputs found by reading the code ------------------------------------------------
def test_helper_barriers_bad_numbers_and_indices():
    with pytest.raises(
        dtcbf.ValidationError, match=r"^value is 'a'; an upper limit must be a finite"
    ):
        dtcbf.upper_limit(0, "a")
    with pytest.raises(
        dtcbf.ValidationError, match=r"^value is .*; a lower limit must be a finite"
    ):
        dtcbf.lower_limit(0, None)
    with pytest.raises(dtcbf.ValidationError, match=r"^offset must be a number, got 'a'"):
        dtcbf.half_space([1.0], "a")
    with pytest.raises(
        dtcbf.ValidationError, match=r"^indices\[0\] must be a non-negative integer"
    ):
        dtcbf.box([0.0], [1.0], indices=[0.5])  # HEAD: silently int(0.5) = 0
    with pytest.raises(
        dtcbf.ValidationError, match=r"^indices\[0\] must be a non-negative integer"
    ):
        dtcbf.box([0.0], [1.0], indices=["a"])
    with pytest.raises(dtcbf.ValidationError, match=r"^indices = 3; give a sequence"):
        dtcbf.box([0.0], [1.0], indices=3)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^names = \('\{j\}', 'b'\): 'j'; the only field"
    ):
        dtcbf.box([0.0], [1.0], names=("{j}", "b"))
    with pytest.raises(dtcbf.ValidationError, match=r"^names = 'ab'; give two format strings"):
        dtcbf.box([0.0], [1.0], names="ab")


def test_barrier_batch_accepts_lists_and_refuses_complex_states():
    bar = dtcbf.Barrier(lambda x: 1.0 - x[0], name="h")
    np.testing.assert_allclose(bar.batch([[0.5], [2.0]]), [0.5, -1.0])  # HEAD: AttributeError
    with pytest.raises(dtcbf.ValidationError, match=r"^X holds complex values"):
        bar.batch(np.zeros((2, 1)) + 1j)
    with pytest.raises(dtcbf.ShapeError, match=r"^X has shape \(\); batch evaluates the rows"):
        bar.batch(1.0)


def test_system_step_arguments_and_signature():
    sys1 = one_state()
    with pytest.raises(dtcbf.ShapeError, match=r"^x has shape \(2,\), expected \(1,\)"):
        sys1.step([0.0, 1.0], [0.0])  # HEAD: a bare matmul ValueError
    with pytest.raises(dtcbf.ValidationError, match=r"^u must be an array of numbers, got 'a'"):
        sys1.step([0.0], "a")
    with pytest.raises(dtcbf.ShapeError, match=r"^U has shape \(3, 1\), expected \(2, 1\)"):
        sys1.step_batch(np.zeros((2, 1)), np.zeros((3, 1)))
    np.testing.assert_allclose(sys1.step(0.5, 0.25), [0.75])  # numbers for one-entry vectors
    two_args = dtcbf.DiscreteSystem(lambda x, u: x, nx=1, nu=1, name="p")
    with pytest.raises(
        dtcbf.ValidationError,
        match=r"^p\.step failed on arguments of shapes \(1,\), \(1,\) at k=0: TypeError",
    ) as info:
        two_args.step([0.0], [0.0])
    assert isinstance(info.value.__cause__, TypeError)
    with pytest.raises(dtcbf.ValidationError, match=r"^horizon = -1; it must be an integer >= 0"):
        sys1.rollout([0.0], np.zeros((2, 1)), 0, -1)


def test_simulate_nominal_meta_and_progress():
    sys1 = one_state()
    with pytest.raises(dtcbf.ValidationError, match=r"^nominal returned a string: 'abc'") as info:
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=lambda k, x: "abc")
    assert info.value.trajectory.partial  # the partial run travels with the error
    with pytest.raises(dtcbf.ValidationError, match=r"^nominal returned complex values"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=lambda k, x: [CPLX])
    with pytest.raises(dtcbf.ValidationError, match=r"^nominal failed at k=0, .*TypeError"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=lambda x: [0.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^meta must be a dict"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=zero_nominal, meta=3)
    with pytest.raises(dtcbf.ValidationError, match=r"^progress must be callable"):
        dtcbf.simulate(sys1, None, [0.0], steps=3, nominal=zero_nominal, progress=3)
    # a recorded barrier that fails is reported before the run, not after it
    calls = []

    def nominal(k, x):
        calls.append(k)
        return [0.0]

    with pytest.raises(
        dtcbf.ValidationError, match=r"^barrier 'hx' failed at a state of shape \(1,\): IndexError"
    ):
        dtcbf.simulate(
            sys1,
            None,
            [0.0],
            steps=3,
            nominal=nominal,
            barriers=[dtcbf.Barrier(lambda x: x[4], name="hx")],
        )
    assert calls == []


def test_detect_relative_degree_bad_arguments():
    sys1 = one_state()
    with pytest.raises(dtcbf.ValidationError, match=r"^x must be an array of numbers, got 'a'"):
        dtcbf.detect_relative_degree(sys1, BAR, "a")
    with pytest.raises(dtcbf.ShapeError, match=r"^input_scale has shape \(2,\), expected \(1,\)"):
        dtcbf.detect_relative_degree(sys1, BAR, [0.0], input_scale=[1.0, 2.0])
    with pytest.raises(
        dtcbf.ValidationError, match=r"^max_degree = 'a'; it must be an integer >= 1"
    ):
        dtcbf.detect_relative_degree(sys1, BAR, [0.0], max_degree="a")
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier must be a dtcbf\.Barrier"):
        dtcbf.detect_relative_degree(sys1, lambda x: 1.0, [0.0])
    with pytest.raises(dtcbf.ValidationError, match=r"reads x\[3\] .*probing its relative degree"):
        dtcbf.detect_relative_degree(sys1, dtcbf.upper_limit(3, 1.0), [0.0])
    assert dtcbf.detect_relative_degree(sys1, BAR, [0.0]) == 1


def test_class_k_complex_and_non_numbers():
    with pytest.raises(dtcbf.ClassKError, match=r"^gamma = .* is complex"):
        dtcbf.Linear(CPLX)  # HEAD: silently 0.5
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha returned complex values"):
        dtcbf.ClassK(lambda r: r * (0.5 + 0j))  # HEAD: cut to 0.5 r and accepted
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha: linear_gain must be a number, got 'a'"):
        dtcbf.ClassK(lambda r: 0.5 * r, linear_gain="a")
    with pytest.raises(dtcbf.ClassKError, match=r"^alpha returned a string"):
        dtcbf.ClassK(lambda r: "abc")


def test_clf_bad_arguments():
    with pytest.raises(dtcbf.ValidationError, match=r"^V_batch must be callable"):
        dtcbf.CLF(lambda x: 0.0, c3=0.1, V_batch=3)
    with pytest.raises(dtcbf.ValidationError, match=r"^c3 = .* is complex"):
        dtcbf.CLF(lambda x: 0.0, c3=CPLX)
    with pytest.raises(dtcbf.ValidationError, match=r"^rate = \['norm'\]"):
        dtcbf.CLF(lambda x: 0.0, c3=0.1, rate=["norm"])


def test_simulate_precheck_leaves_the_fn_batch_check_to_a_full_batch():
    """Non-regression guard (passes on HEAD too): the barriers are tried on x0 before the run
    with their scalar form, so the one-time comparison of fn_batch with fn still sees the first,
    middle and last rows of a real batch and catches a form wrong on the last row only."""

    def off_by_one(X):
        out = 1.0 - X[:, 0]
        out[-1] += 1.0
        return out

    bar = dtcbf.Barrier(lambda x: 1.0 - x[0], fn_batch=off_by_one, name="hob")
    with pytest.raises(dtcbf.ValidationError, match=r"^barrier 'hob': fn_batch disagrees with fn"):
        dtcbf.simulate(
            one_state(), None, [0.0], steps=4, nominal=lambda k, x: [0.1], barriers=[bar]
        )


# -- any exception raised inside a user function is wrapped and chained ------------------------
class Boom(Exception):
    """A user's own exception class."""


def _boom(*args, **kwargs):
    raise Boom("bang")


def _raises_wrapped(call, pattern, cause=Boom):
    with pytest.raises(dtcbf.ValidationError, match=pattern) as info:
        call()
    assert isinstance(info.value.__cause__, cause), info.value.__cause__
    assert "Boom" in str(info.value) or cause is not Boom


@pytest.mark.parametrize("cause", [Boom, RuntimeError, AssertionError, Exception])
def test_any_exception_in_system_functions_is_wrapped(cause):
    def raiser(*args):
        raise cause("bang")

    _raises_wrapped(
        lambda: plant(raiser).step(np.zeros(2), np.zeros(1)), r"^plant\.step failed", cause
    )
    sys_b = plant(lambda x, u, k: x, step_batch=raiser)
    _raises_wrapped(
        lambda: sys_b.step_batch(np.zeros((2, 2)), np.zeros((2, 1))),
        r"^plant\.step_batch failed",
        cause,
    )
    sys_a = plant(lambda x, u, k: x, control_affine=raiser)
    _raises_wrapped(
        lambda: sys_a.affine_terms(np.zeros(2)), r"^plant\.control_affine failed", cause
    )
    _raises_wrapped(
        lambda: dtcbf.simulate(plant(raiser), None, [0.0, 0.0], steps=2, nominal=zero_nominal),
        r"^plant\.step failed",
        cause,
    )


def test_any_exception_in_barrier_clf_and_class_k_functions_is_wrapped():
    _raises_wrapped(lambda: dtcbf.Barrier(_boom, name="hb")(np.zeros(1)), r"^barrier 'hb' failed")
    fb = dtcbf.Barrier(lambda x: 0.0, fn_batch=_boom, name="hb")
    _raises_wrapped(lambda: fb.batch(np.zeros((2, 1))), r"^barrier 'hb' failed at the batch")
    clf = dtcbf.CLF(_boom, c3=0.1, name="Vb")
    _raises_wrapped(lambda: clf.report(np.zeros((2, 1, 1)), None), r"^CLF 'Vb': V failed")
    clf_b = dtcbf.CLF(lambda x: 0.0, c3=0.1, V_batch=_boom, name="Vb")
    _raises_wrapped(lambda: clf_b.report(np.zeros((2, 1, 1)), None), r"^CLF 'Vb': V_batch failed")
    with pytest.raises(dtcbf.ClassKError, match=r"^ak failed .*Boom") as info:
        dtcbf.ClassK(_boom, name="ak")
    assert isinstance(info.value.__cause__, Boom)

    def only_positive(r):  # passes the construction probes (r >= 0), fails below 0
        if np.any(r < 0):
            raise Boom("negative")
        return 0.5 * r

    ak = dtcbf.ClassK(only_positive, name="ak")
    with pytest.raises(dtcbf.ClassKError, match=r"^ak failed on an array .*Boom: negative") as info:
        ak(np.array([-1.0]))
    assert isinstance(info.value.__cause__, Boom)


def test_any_exception_in_nominal_and_progress_is_wrapped():
    sys1 = one_state()
    _raises_wrapped(
        lambda: dtcbf.simulate(sys1, None, [0.0], steps=2, nominal=_boom), r"^nominal failed at k=0"
    )
    with pytest.raises(dtcbf.ValidationError, match=r"^progress failed at k_done=1") as info:
        dtcbf.simulate(sys1, None, [0.0], steps=2, nominal=lambda k, x: [0.0], progress=_boom)
    assert isinstance(info.value.__cause__, Boom)
    assert info.value.trajectory.partial and info.value.trajectory.steps == 1


def test_a_dtcbf_error_raised_inside_a_user_function_passes_unchanged():
    err = dtcbf.InfeasibleError("mine")

    def raiser(*args):
        raise err

    with pytest.raises(dtcbf.InfeasibleError) as info:
        plant(raiser).step(np.zeros(2), np.zeros(1))
    assert info.value is err
    with pytest.raises(dtcbf.InfeasibleError) as info:
        dtcbf.Barrier(raiser)(np.zeros(1))
    assert info.value is err
    with pytest.raises(dtcbf.InfeasibleError) as info:
        dtcbf.simulate(one_state(), None, [0.0], steps=1, nominal=raiser)
    assert info.value is err


def test_keyboard_interrupt_in_a_user_function_is_not_wrapped():
    def interrupt(*args):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt) as info:
        dtcbf.Barrier(interrupt)(np.zeros(1))
    assert not isinstance(info.value, dtcbf.DTCBFError)
    with pytest.raises(dtcbf.SimulationInterrupted):
        dtcbf.simulate(one_state(), None, [0.0], steps=2, nominal=interrupt)


# -- the time axis must be finite -----------------------------------------------------------
def test_simulate_time_axis_beyond_the_float_range_names_dt_and_steps():
    s = dtcbf.LinearSystem(np.eye(2), np.ones((2, 1)), dt=1e308)
    with pytest.raises(dtcbf.ValidationError, match=r"^dt = 1e\+308 and steps = 3 .*float range"):
        dtcbf.simulate(s, None, [0.0, 0.0], steps=3, nominal=zero_nominal)
    tr = dtcbf.simulate(s, None, [0.0, 0.0], steps=1, nominal=zero_nominal)  # 1e308: finite
    assert np.isfinite(tr.t).all()


# -- huge Python integers -------------------------------------------------------------------
HUGE = 10**400


@pytest.mark.parametrize(
    "call, pattern",
    [
        (lambda: as_vector(HUGE, "x", 2), r"^x = .* too large for a float"),
        (lambda: as_vector([HUGE, 1], "x"), r"^x = .* too large for a float"),
        (lambda: as_matrix([[HUGE]], "A", (1, 1)), r"^A = .* too large for a float"),
        (lambda: dtcbf.errors.as_real(HUGE, "a"), r"^a = .* too large for a float"),
        (lambda: dtcbf.half_space([1.0], HUGE), r"^offset = .* too large"),
        (lambda: dtcbf.half_space([HUGE], 1.0), r"^normal = .* too large"),
        (lambda: dtcbf.upper_limit(0, HUGE), r"^value is .*an upper limit"),
        (lambda: dtcbf.box([HUGE], [HUGE]), r"^lower = .* too large"),
        (lambda: dtcbf.joint_limits([0.0], [HUGE]), r"^upper = .* too large"),
        (lambda: dtcbf.GainCLF(targets=HUGE), r"^GainCLF targets = .* too large"),
        (lambda: dtcbf.GainCLF(c3=HUGE), r"^GainCLF c3 = .* too large"),
        (lambda: dtcbf.AdaptiveCBF(BAR, 2, gamma0=HUGE), r"^gamma0 = .* too large"),
        (lambda: dtcbf.AdaptiveCBF(BAR, 3, gamma0=[HUGE, 0.5]), r"^gamma0 = .* too large"),
        (lambda: dtcbf.AdaptiveCBF(BAR, 2, gamma_min=HUGE), r"^gamma_min = .* too large"),
        (lambda: dtcbf.AdaptiveCBF(BAR, 2, betas=(HUGE, 1)), r"^betas\[0\] = .* too large"),
        (lambda: dtcbf.CLF(lambda x: 0.0, c3=HUGE), r"^c3 = .* too large"),
        (lambda: dtcbf.HighOrderCBF(BAR, (HUGE,)), r"^gamma_1 of h must be a number"),
        (lambda: dtcbf.LinearSystem(np.eye(1), np.eye(1), dt=HUGE), r"^dt = "),
        (
            lambda: plant(lambda x, u, k: HUGE, nx=1).step([0.0], [0.0]),
            r"^plant\.step returned a number too large",
        ),
        (
            lambda: dtcbf.simulate(one_state(), None, [0.0], steps=2, nominal=lambda k, x: HUGE),
            r"^nominal returned a number too large",
        ),
        (
            lambda: dtcbf.simulate(one_state(), None, [0.0], steps=HUGE, nominal=zero_nominal),
            r"^steps = .* more than any trajectory can hold",
        ),
    ],
)
def test_huge_python_integers_are_validation_errors(call, pattern):
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        call()


# -- names must be strings, flags booleans ----------------------------------------------------
ARR2 = np.array([1.0, 2.0])


@pytest.mark.parametrize(
    "call",
    [
        lambda name: dtcbf.upper_limit(0, 1.0, name=name),
        lambda name: dtcbf.lower_limit(0, 1.0, name=name),
        lambda name: dtcbf.half_space([1.0], 1.0, name=name),
        lambda name: dtcbf.Barrier(lambda x: 0.0, name=name),
        lambda name: dtcbf.HighOrderCBF(BAR, (0.5,), name=name),
        lambda name: dtcbf.AdaptiveCBF(BAR, 2, name=name),
        lambda name: dtcbf.CLF(lambda x: 0.0, c3=0.1, name=name),
        lambda name: dtcbf.DiscreteSystem(lambda x, u, k: x, nx=1, nu=1, name=name),
        lambda name: dtcbf.LinearSystem(np.eye(1), np.eye(1), name=name),
        lambda name: dtcbf.ClassK(lambda r: 0.5 * r, name=name),
        lambda name: dtcbf.Linear(0.5, name=name),
    ],
)
@pytest.mark.parametrize("bad", [ARR2, [1, 2], 3, b"h"])
def test_names_must_be_strings(call, bad):
    with pytest.raises(dtcbf.ValidationError, match=r"^name = .*name must be a str"):
        call(bad)


@pytest.mark.parametrize("bad", [np.array([1, 0]), "False", None, 2, 0.5])
def test_flags_must_be_booleans(bad):
    with pytest.raises(dtcbf.ValidationError, match=r"^affine = .*must be True or False"):
        dtcbf.Barrier(lambda x: 0.0, affine=bad)
    with pytest.raises(dtcbf.ValidationError, match=r"^relaxed = .*must be True or False"):
        dtcbf.CLF(lambda x: 0.0, c3=0.1, relaxed=bad)


@pytest.mark.parametrize(
    "good, want", [(True, True), (np.bool_(False), False), (1, True), (0, False)]
)
def test_flags_accept_bools_and_zero_one(good, want):
    assert dtcbf.errors.as_flag(good, "f") is want
    assert dtcbf.CLF(lambda x: 0.0, c3=0.1, relaxed=good).relaxed is want
    assert dtcbf.Barrier(lambda x: 0.0, affine=good).affine is want


# -- 0-d arrays where a sequence is expected ---------------------------------------------------
def test_zero_dimensional_arrays_for_sequences():
    with pytest.raises(dtcbf.ValidationError, match=r"^indices = array\(0\); give a sequence"):
        dtcbf.box([0.0], [1.0], indices=np.array(0))
    with pytest.raises(dtcbf.ValidationError, match=r"^indices = array\(0\); give a sequence"):
        dtcbf.joint_limits([0.0], [1.0], indices=np.array(0))
    with pytest.raises(dtcbf.ShapeError, match=r"^lower has shape \(\)"):
        dtcbf.joint_limits(np.array(0.0), np.array(1.0))
    with pytest.raises(dtcbf.ValidationError, match=r"^gammas = array\(0\.5\); give one class-K"):
        dtcbf.HighOrderCBF(BAR, np.array(0.5))
    with pytest.raises(dtcbf.ValidationError, match=r"^alphas = array\(0\.5\); give one class-K"):
        dtcbf.AdaptiveCBF(BAR, 2, alphas=np.array(0.5))
    # 1-d arrays still work
    assert len(dtcbf.box([0.0], [1.0], indices=np.array([1]))) == 2
    assert dtcbf.HighOrderCBF(BAR, np.array([0.5, 0.5])).relative_degree == 2


# -- check_aux --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "aux, pattern",
    [
        ({1}, r"^aux = \{1\} \(set\); AdaptiveCBF 'h' \(m = 3\) expects .*shapes \(2,\), \(1,\)"),
        (b"x", r"^aux = b'x' \(bytes\)"),
        ("ab", r"^aux = 'ab' \(str\)"),
        ({0: 1}, r"^aux = \{0: 1\} \(dict\)"),
        (None, r"^aux = None"),
        ((np.zeros(2),), r"^aux has 1 entries"),
        ((np.array([np.nan, 1.0]), np.zeros(1)), r"^aux\[0\] = .* is not finite"),
        ((np.zeros(2), np.zeros(2)), r"^aux\[1\] has shape \(2,\), expected \(1,\)"),
        ((np.zeros(2), "a"), r"^aux\[1\] = 'a' is not real numbers"),
        ((np.zeros(2), np.ones(1) * 1j), r"^aux\[1\] = .* is not real numbers"),
    ],
)
def test_adaptive_check_aux_names_the_entry_and_the_shapes(aux, pattern):
    blk = dtcbf.AdaptiveCBF(BAR, 3)
    with pytest.raises(dtcbf.ValidationError, match=pattern):
        blk.check_aux(aux)
    with pytest.raises(dtcbf.ValidationError, match=r"^aux\[2\]"):
        blk.check_aux(aux, "aux[2]")


def test_adaptive_check_aux_normalises_a_good_state():
    blk = dtcbf.AdaptiveCBF(BAR, 3)
    init = blk.initial_aux()
    out = blk.check_aux(init)
    assert isinstance(out, tuple) and all(a.dtype == np.float64 for a in out)
    assert all(np.array_equal(a, b) and a is not b for a, b in zip(out, init))
    out = blk.check_aux([[0.5, 0], 0.1])
    np.testing.assert_array_equal(out[0], [0.5, 0.0])
    np.testing.assert_array_equal(out[1], [0.1])
    assert dtcbf.AdaptiveCBF(BAR, 1).check_aux(None) == ()
    assert dtcbf.AdaptiveCBF(BAR, 1).check_aux(()) == ()


@pytest.mark.parametrize(
    "blk",
    [dtcbf.HighOrderCBF(BAR, (0.5,)), dtcbf.CLF(lambda x: 0.0, c3=0.1, name="V")],
    ids=["hocbf", "clf"],
)
def test_stateless_blocks_accept_only_none_as_aux(blk):
    assert blk.check_aux(None) is None
    for bad in [(), 0.5, [np.zeros(1)]]:
        with pytest.raises(
            dtcbf.ValidationError,
            match=rf"^aux = .*block '{blk.name}' .*no auxiliary state; pass None",
        ):
            blk.check_aux(bad)


# -- GainCLF stores the converted numbers -----------------------------------------------------
def test_gain_clf_stores_floats():
    g = dtcbf.GainCLF(c3="1.0", weight="2", targets=[0.1, 0.2])
    assert type(g.c3) is float and g.c3 == 1.0
    assert type(g.weight) is float and g.weight == 2.0
    assert isinstance(g.targets, np.ndarray) and g.targets.dtype == np.float64
    np.testing.assert_array_equal(g.targets, [0.1, 0.2])
    assert g == dtcbf.GainCLF(c3=1.0, weight=2.0, targets=(0.1, 0.2))
    assert g != dtcbf.GainCLF(c3=1.0, weight=2.0, targets=(0.1, 0.3))
    assert hash(g) == hash(dtcbf.GainCLF(c3=1.0, weight=2.0, targets=(0.1, 0.2)))
    # usable by an AdaptiveCBF (failed on HEAD with a UFuncTypeError when the rows were built)
    blk = dtcbf.AdaptiveCBF(BAR, 2, clf=dtcbf.GainCLF(c3="0.5", weight="1.0"))
    xs = np.zeros((3, 1, 1))
    rows = blk.rows(xs, np.array([[0.0, 0.5, 0.0]]), blk.initial_aux())
    assert np.isfinite(rows).all()


# -- masked arrays ------------------------------------------------------------------------------
def test_masked_arrays_are_refused():
    mx = np.ma.masked_array([0.0, 1.0], mask=[0, 1])
    with pytest.raises(dtcbf.ValidationError, match=r"^x is a masked array .*x\.filled\(value\)"):
        as_vector(mx, "x", 2)
    with pytest.raises(dtcbf.ValidationError, match=r"^A is a masked array"):
        as_matrix(np.ma.masked_array(np.eye(2)), "A", (2, 2))
    sys_ = dtcbf.LinearSystem(np.eye(2), np.ones((2, 1)))
    with pytest.raises(dtcbf.ValidationError, match=r"^x is a masked array"):
        sys_.step(mx, [0.0])
    with pytest.raises(dtcbf.ValidationError, match=r"^x0 is a masked array"):
        dtcbf.simulate(sys_, None, mx, steps=1, nominal=zero_nominal)
    with pytest.raises(dtcbf.ValidationError, match=r"^a is a masked array"):
        dtcbf.errors.as_real(np.ma.masked_array(1.0), "a")


# -- Trajectory paths -------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [None, True, b"x", 1.5, ""])
def test_trajectory_save_and_load_need_a_path(tmp_path, bad):
    tr = dtcbf.simulate(one_state(), None, [0.0], steps=1, nominal=zero_nominal)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^path = .*Trajectory\.load needs a file path"
    ):
        dtcbf.Trajectory.load(bad)
    with pytest.raises(
        dtcbf.ValidationError, match=r"^path = .*Trajectory\.save needs a file path"
    ):
        tr.save(bad)


def test_trajectory_save_nested_too_deeply(tmp_path):
    tr = dtcbf.simulate(one_state(), None, [0.0], steps=1, nominal=zero_nominal)
    deep = os.path.join(tmp_path, *["a"] * 2000, "t.npz")
    try:
        tr.save(deep)
    except dtcbf.ValidationError as exc:
        assert str(exc).startswith("path = ") and "nested too deeply" in str(exc)
        assert isinstance(exc.__cause__, RecursionError)
    except OSError:
        pass  # the file system's own answer (e.g. a path too long) may stay an OSError
