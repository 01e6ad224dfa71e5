"""Tests of the manipulator step (eqs. (26)-(28)) and the 3-link stand-in arm (SPEC.md Sec. 1).

The arm's closed forms are checked against a kinetic and potential energy written here from
first principles (rotation matrices, centres of mass, rod inertia tensors), not against the
closed forms themselves.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from dtcbf.errors import DTCBFError, ShapeError, ValidationError
from dtcbf.models import (
    DiscreteManipulator,
    ElbowArm3,
    ManipulatorModel,
    discrete_manipulator,
    momentum_residual,
)
from dtcbf.systems import DiscreteSystem

T = 0.01
ARMS = {
    "default": ElbowArm3(),
    "asymmetric": ElbowArm3(masses=(3.0, 5.0, 7.0), lengths=(1.1, 0.7, 1.3), gravity=9.0),
}


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20230531)


@pytest.fixture(params=list(ARMS), ids=list(ARMS))
def arm(request: pytest.FixtureRequest) -> ElbowArm3:
    return ARMS[request.param]


def random_states(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    q = rng.uniform(-math.pi, math.pi, size=(count, 3))
    qd = rng.normal(scale=2.0, size=(count, 3))
    return q, qd


# -- an independent model of the arm ------------------------------------------------------


def _rz(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0 * c], [s, c, 0 * c], [0 * c, 0 * c, 1 + 0 * c]])


def _ry(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, 0 * c, s], [0 * c, 1 + 0 * c, 0 * c], [-s, 0 * c, c]])


def _bodies(arm: ElbowArm3, q):
    """Per link: (mass, body-frame inertia tensor about the centre, R world<-body, centre).

    Works for complex ``q`` (complex-step differentiation). Link frames have their x axis
    along the link. Ry(-phi) turns the x axis up by the elevation phi.
    """
    m1, m2, m3 = arm.masses
    l1, l2, l3 = arm.lengths
    q1, q2, q3 = q
    radius = l1 / 4  # link 1: solid column of radius l1/4 and height l1
    col = np.diag([m1 * (3 * radius**2 + l1**2) / 12] * 2 + [m1 * radius**2 / 2])
    rod2 = np.diag([0.0, m2 * l2**2 / 12, m2 * l2**2 / 12])  # none about the rod's own axis
    rod3 = np.diag([0.0, m3 * l3**2 / 12, m3 * l3**2 / 12])
    R1 = _rz(q1)
    R2 = _rz(q1) @ _ry(-q2)
    R3 = _rz(q1) @ _ry(-(q2 + q3))
    ex = np.array([1.0, 0.0, 0.0])
    shoulder = np.array([0.0, 0.0, l1])
    elbow = shoulder + R2 @ (l2 * ex)
    return [
        (m1, col, R1, np.array([0.0, 0.0, l1 / 2]) + 0 * R1[0]),
        (m2, rod2, R2, shoulder + R2 @ (l2 / 2 * ex)),
        (m3, rod3, R3, elbow + R3 @ (l3 / 2 * ex)),
    ]


def independent_kinetic_energy(arm: ElbowArm3, q, qd) -> float:
    """Sum over links of 1/2 m |v_c|^2 + 1/2 w_b^T I_b w_b.

    Velocities are time derivatives along q(t) = q + t qd, taken by the complex step
    (exact to rounding): v = Im p(q + i h qd) / h, and the body angular velocity is the vee of
    R^T dR/dt.
    """
    h = 1e-30
    q = np.asarray(q, dtype=float)
    qd = np.asarray(qd, dtype=float)
    ke = 0.0
    for (m, inertia_b, R, _), (_, _, Rc, pc) in zip(_bodies(arm, q), _bodies(arm, q + 1j * h * qd)):
        v = pc.imag / h
        W = R.T @ (Rc.imag / h)  # skew: [w]_x in the body frame
        w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        ke += 0.5 * m * v @ v + 0.5 * w @ inertia_b @ w
    return float(ke)


def independent_potential_energy(arm: ElbowArm3, q) -> float:
    """Sum of m g z_c over the links (heights from the base of link 1)."""
    return float(sum(m * arm.gravity * pc[2] for m, _, _, pc in _bodies(arm, q)))


def independent_lagrangian(arm: ElbowArm3, q, qd) -> float:
    return independent_kinetic_energy(arm, q, qd) - independent_potential_energy(arm, q)


# -- the arm --------------------------------------------------------------------------------


def test_inertia_symmetric_positive_definite(arm: ElbowArm3, rng: np.random.Generator) -> None:
    q, _ = random_states(rng, 200)
    for qi in q:
        B = arm.inertia(qi)
        assert_allclose(B, B.T, rtol=0, atol=0, err_msg="B(q) must be exactly symmetric")
        assert np.linalg.eigvalsh(B).min() > 0, f"B(q) not positive definite at q={qi}"
    eig_min = np.linalg.eigvalsh(arm.inertia_batch(q)).min()
    assert eig_min > 0, "inertia_batch must be positive definite too"


def test_inertia_is_hessian_of_kinetic_energy(arm: ElbowArm3, rng: np.random.Generator) -> None:
    q, _ = random_states(rng, 40)
    eye = np.eye(3)
    for qi in q:
        H = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                # central second difference with unit steps: exact for a quadratic form
                H[i, j] = (
                    independent_kinetic_energy(arm, qi, eye[i] + eye[j])
                    - independent_kinetic_energy(arm, qi, eye[i] - eye[j])
                    - independent_kinetic_energy(arm, qi, -eye[i] + eye[j])
                    + independent_kinetic_energy(arm, qi, -eye[i] - eye[j])
                ) / 4
        assert_allclose(
            arm.inertia(qi),
            H,
            rtol=1e-12,
            atol=1e-12 * np.abs(H).max(),
            err_msg=f"B(q) must be the qd-Hessian of the first-principles kinetic energy, q={qi}",
        )


def test_energies_match_first_principles(arm: ElbowArm3, rng: np.random.Generator) -> None:
    q, qd = random_states(rng, 50)
    for qi, wi in zip(q, qd):
        ke = independent_kinetic_energy(arm, qi, wi)
        pe = independent_potential_energy(arm, qi)
        assert_allclose(arm.kinetic_energy(qi, wi), ke, rtol=1e-12, err_msg="kinetic energy")
        assert_allclose(arm.potential_energy(qi), pe, rtol=1e-12, err_msg="potential energy")
        assert_allclose(arm.lagrangian(qi, wi), ke - pe, rtol=1e-12, atol=1e-9, err_msg="L")


def test_force_is_dL_dq(arm: ElbowArm3, rng: np.random.Generator) -> None:
    q, qd = random_states(rng, 40)
    h = 1e-6
    eye = np.eye(3)
    for qi, wi in zip(q, qd):
        fd = np.array(
            [
                (
                    independent_lagrangian(arm, qi + h * eye[i], wi)
                    - independent_lagrangian(arm, qi - h * eye[i], wi)
                )
                / (2 * h)
                for i in range(3)
            ]
        )
        assert_allclose(
            arm.generalized_force(qi, wi),
            fd,
            rtol=1e-6,
            atol=1e-6 * np.abs(fd).max(),
            err_msg=f"f must be dL/dq of the first-principles Lagrangian at q={qi}, qd={wi}",
        )


def test_batches_match_single(arm: ElbowArm3, rng: np.random.Generator) -> None:
    q, qd = random_states(rng, 100)
    assert_allclose(
        arm.inertia_batch(q),
        np.array([arm.inertia(qi) for qi in q]),
        rtol=1e-12,
        atol=1e-12,
        err_msg="inertia_batch must equal inertia row by row",
    )
    assert_allclose(
        arm.force_batch(q, qd),
        np.array([arm.generalized_force(qi, wi) for qi, wi in zip(q, qd)]),
        rtol=1e-12,
        atol=1e-11,
        err_msg="force_batch must equal generalized_force row by row",
    )


def test_arm_model_is_manipulator_model() -> None:
    model = ElbowArm3().model()
    assert isinstance(model, ManipulatorModel)
    assert model.n == 3
    assert model.inertia_batch is not None and model.force_batch is not None


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"masses": (30.0, 30.0)}, ShapeError, r"masses has shape \(2,\), expected \(3,\)"),
        ({"masses": (30.0, -1.0, 30.0)}, ValidationError, r"masses must be positive.*-1\.0"),
        ({"masses": "abc"}, ValidationError, r"masses"),
        ({"lengths": (1.0, float("nan"), 1.0)}, ValidationError, r"lengths.*nan"),
        ({"lengths": (1.0, 0.0, 1.0)}, ValidationError, r"lengths must be positive"),
        ({"gravity": -9.81}, ValidationError, r"gravity.*-9\.81"),
        ({"gravity": float("inf")}, ValidationError, r"gravity.*inf"),
        ({"gravity": "9.81"}, ValidationError, r"gravity must be a non-negative number"),
    ],
)
def test_arm_parameter_validation(kwargs: dict, error: type, match: str) -> None:
    with pytest.raises(error, match=match):
        ElbowArm3(**kwargs)


def test_arm_shape_errors() -> None:
    arm = ElbowArm3()
    with pytest.raises(ShapeError, match=r"q has shape \(2,\), expected \(3,\)"):
        arm.inertia(np.zeros(2))
    with pytest.raises(ShapeError, match=r"qd has shape \(4,\)"):
        arm.generalized_force(np.zeros(3), np.zeros(4))
    with pytest.raises(ShapeError, match=r"Q has shape \(3,\), expected \(B, 3\)"):
        arm.inertia_batch(np.zeros(3))
    with pytest.raises(ShapeError, match=r"QD has shape \(2, 3\), expected \(4, 3\)"):
        arm.force_batch(np.zeros((4, 3)), np.zeros((2, 3)))


def test_arm_parameters_normalised() -> None:
    arm = ElbowArm3(masses=[1, 2, 3], lengths=np.array([1.0, 2.0, 3.0]), gravity=0)
    assert arm.masses == (1.0, 2.0, 3.0) and arm.lengths == (1.0, 2.0, 3.0)
    assert arm.gravity == 0.0
    assert_allclose(
        arm.generalized_force(np.array([0.1, 0.2, 0.3]), np.zeros(3)),
        np.zeros(3),
        atol=1e-15,
        err_msg="without gravity and at rest there is no generalised force",
    )


# -- the discrete step ----------------------------------------------------------------------


@pytest.fixture
def system(arm: ElbowArm3) -> DiscreteManipulator:
    return discrete_manipulator(arm.model(), T=T)


def random_xu(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    q, qd = random_states(rng, count)
    u = rng.uniform(-1500.0, 1500.0, size=(count, 3))
    return np.hstack([q, qd]), u


def test_system_interface(system: DiscreteManipulator) -> None:
    assert isinstance(system, DiscreteSystem)
    assert (system.nx, system.nu, system.n, system.T) == (6, 3, 3, T)
    assert system.is_control_affine
    assert system.policy == "unit"
    assert "DiscreteManipulator" in repr(system)


def test_step_solves_eq27(system: DiscreteManipulator, rng: np.random.Generator) -> None:
    X, U = random_xu(rng, 50)
    B = system.model.inertia
    for x, u in zip(X, U):
        q, qd = x[:3], x[3:]
        nxt = system.step(x, u, 0)
        assert_allclose(nxt[:3], q + T * qd, rtol=1e-15, atol=1e-15, err_msg="q_{k+1}, unit a")
        rhs = B(q) @ qd + T * system.model.generalized_force(q, qd) + T * u
        assert_allclose(
            B(nxt[:3]) @ nxt[3:], rhs, rtol=1e-12, atol=1e-12, err_msg="momentum eq. (27)"
        )


def test_momentum_residual_unit(system: DiscreteManipulator, rng: np.random.Generator) -> None:
    X, U = random_xu(rng, 200)
    worst = max(
        np.abs(momentum_residual(system.model, x, u, system.step(x, u, 0), T)).max()
        for x, u in zip(X, U)
    )
    assert worst < 1e-10, f"eq. (26) residual of the explicit step is {worst:.3g}"


def test_momentum_residual_any_policy(arm: ElbowArm3, rng: np.random.Generator) -> None:
    sys_ = discrete_manipulator(arm.model(), T=T, a=lambda k: np.array([0.5, -1.0, 2.0]))
    X, U = random_xu(rng, 50)
    for x, u in zip(X, U):
        r = momentum_residual(arm.model(), x, u, sys_.step(x, u, 3), T)
        assert np.abs(r).max() < 1e-10, "eq. (26) holds whatever a_k is"


def test_momentum_residual_detects_wrong_step(system: DiscreteManipulator) -> None:
    x = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    u = np.array([10.0, 20.0, 30.0])
    nxt = system.step(x, u)
    nxt[4] += 1e-3
    assert np.abs(momentum_residual(system.model, x, u, nxt, T)).max() > 1e-3


def test_step_batch_matches_step(system: DiscreteManipulator, rng: np.random.Generator) -> None:
    X, U = random_xu(rng, 64)
    rows = np.array([system.step(x, u, 5) for x, u in zip(X, U)])
    assert_allclose(
        system.step_batch(X, U, 5), rows, rtol=1e-12, atol=1e-12, err_msg="step_batch vs step"
    )


def test_step_batch_fallback_without_batch_functions(
    arm: ElbowArm3, rng: np.random.Generator
) -> None:
    plain = ManipulatorModel(3, arm.inertia, arm.generalized_force, name="plain arm")
    policy = lambda k: np.array([1.0, 0.5 + 0.1 * k, -1.0])  # noqa: E731
    sys_plain = discrete_manipulator(plain, T=T, a=policy)
    sys_fast = discrete_manipulator(arm.model(), T=T, a=policy)
    X, U = random_xu(rng, 16)
    rows = np.array([sys_plain.step(x, u, 2) for x, u in zip(X, U)])
    assert_allclose(sys_plain.step_batch(X, U, 2), rows, rtol=1e-12, atol=1e-12, err_msg="loop")
    assert_allclose(sys_fast.step_batch(X, U, 2), rows, rtol=1e-12, atol=1e-12, err_msg="batch")


def test_rollout_uses_batch(system: DiscreteManipulator, rng: np.random.Generator) -> None:
    X, U = random_xu(rng, 4)
    out = system.rollout(X[0], U, 0, 2)
    for b in range(4):
        x2 = system.step(system.step(X[0], U[b], 0), U[b], 1)
        assert_allclose(out[2, b], x2, rtol=1e-12, atol=1e-12, err_msg="rollout, two steps")


def test_control_affine_reproduces_step(
    system: DiscreteManipulator, rng: np.random.Generator
) -> None:
    X, U = random_xu(rng, 50)
    for x, u in zip(X, U):
        f0, G = system.affine_terms(x, 7)
        assert G.shape == (6, 3)
        assert_allclose(G[:3], 0.0, atol=0, err_msg="q_{k+1} does not depend on u_k")
        q1 = f0[:3]
        assert_allclose(
            G[3:],
            T * np.linalg.inv(system.model.inertia(q1)),
            rtol=1e-10,
            atol=1e-14,
            err_msg="G = [0; T B(q_{k+1})^-1]",
        )
        assert_allclose(
            f0 + G @ u, system.step(x, u, 7), rtol=1e-12, atol=1e-12, err_msg="f0 + G u = step"
        )


def test_control_affine_with_policy(arm: ElbowArm3, rng: np.random.Generator) -> None:
    sys_ = discrete_manipulator(arm.model(), T=T, a=lambda k: np.array([0.3, 1.0, -0.7]))
    X, U = random_xu(rng, 10)
    for x, u in zip(X, U):
        f0, G = sys_.affine_terms(x, 1)
        assert_allclose(f0 + G @ u, sys_.step(x, u, 1), rtol=1e-12, atol=1e-12, err_msg="f0+Gu")


# -- the slope policy a_k -------------------------------------------------------------------


def reference_velocity(t: float) -> np.ndarray:
    """Joint 1 crosses zero at pi/2, joint 2 is constant, joint 3 crosses zero at t = 0.5."""
    return np.array([math.cos(t), 2.0, t - 0.5])


def test_reference_ratio_values(arm: ElbowArm3) -> None:
    Ts = 0.1
    sys_ = discrete_manipulator(
        arm.model(), T=Ts, a="reference-ratio", reference_velocity=reference_velocity
    )
    assert sys_.policy == "reference-ratio"
    # k = 3: t_k = 0.3, t_{k+1} = 0.4
    assert_allclose(
        sys_.a(3),
        [math.cos(0.4) / math.cos(0.3), 1.0, (0.4 - 0.5) / (0.3 - 0.5)],
        rtol=1e-12,
        err_msg="a_{k,i} = rd_i(t_{k+1}) / rd_i(t_k)",
    )
    # k = 5: rd_3(t_5) = 0 is below the threshold, so a_{5,3} = 1
    assert_allclose(sys_.a(5)[2], 1.0, rtol=0, err_msg="threshold rule at rd_i(t_k) = 0")
    # k = 15: rd_1 changes sign between t = 1.5 and 1.6, so a_{15,1} < 0 (SPEC.md Sec. 1)
    assert sys_.a(15)[0] < 0, "the ratio flips sign where rd_i crosses zero"
    x = np.array([0.1, 0.2, 0.3, 1.0, -2.0, 3.0])
    nxt = sys_.step(x, np.zeros(3), 3)
    assert_allclose(nxt[:3], x[:3] + sys_.a(3) * Ts * x[3:], rtol=1e-14, err_msg="q uses a_k")


def test_reference_ratio_threshold(arm: ElbowArm3) -> None:
    def rv(t: float) -> np.ndarray:
        return np.array([5e-4 + t, 1.0, 1.0])  # rd_1(0) = 5e-4

    low = discrete_manipulator(
        arm.model(), T=0.1, a="reference-ratio", reference_velocity=rv, ratio_threshold=1e-3
    )
    high = discrete_manipulator(
        arm.model(), T=0.1, a="reference-ratio", reference_velocity=rv, ratio_threshold=1e-4
    )
    assert_allclose(low.a(0), [1.0, 1.0, 1.0], rtol=0, err_msg="|rd_1(t_0)| < threshold -> 1")
    assert_allclose(high.a(0), [0.1005 / 5e-4, 1.0, 1.0], rtol=1e-12, err_msg="above: ratio")
    exact = discrete_manipulator(
        arm.model(), T=0.1, a="reference-ratio", reference_velocity=rv, ratio_threshold=5e-4
    )
    assert_allclose(exact.a(0)[0], 0.1005 / 5e-4, rtol=1e-12, err_msg="at the threshold: ratio")


def test_callable_and_unit_policies(arm: ElbowArm3) -> None:
    sys_ = discrete_manipulator(arm.model(), T=T, a=lambda k: [0.5, 1.0, 2.0 + k])
    assert sys_.policy == "callable"
    assert_allclose(sys_.a(1), [0.5, 1.0, 3.0], rtol=0, err_msg="callable a(k)")
    x = np.array([0.1, 0.2, 0.3, 1.0, -2.0, 3.0])
    assert_allclose(
        sys_.step(x, np.zeros(3), 1)[:3],
        x[:3] + np.array([0.5, 1.0, 3.0]) * T * x[3:],
        rtol=1e-14,
        err_msg="q_{k+1} = q_k + a_k o (T qd_k)",
    )
    assert_allclose(discrete_manipulator(arm.model(), T=T).a(4), np.ones(3), rtol=0)


# -- validation -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad, match",
    [
        (0.0, r"T must be a positive finite time step \[s\], got 0\.0"),
        (-0.01, r"T must be .* got -0\.01"),
        (float("nan"), r"T must be .* got nan"),
        (float("inf"), r"T must be .* got inf"),
        ("0.01", r"T must be a positive finite number \[s\], got '0\.01'"),
        (True, r"T must be a positive finite number"),
        (None, r"T must be a positive finite number"),
    ],
)
def test_bad_time_step(bad: object, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        discrete_manipulator(ElbowArm3().model(), T=bad)  # type: ignore[arg-type]


def test_bad_policies() -> None:
    model = ElbowArm3().model()
    with pytest.raises(ValidationError, match=r"a='ones' is not a known slope policy.*'unit'"):
        discrete_manipulator(model, T=T, a="ones")
    with pytest.raises(ValidationError, match=r"'reference-ratio' needs reference_velocity"):
        discrete_manipulator(model, T=T, a="reference-ratio")
    with pytest.raises(ValidationError, match=r"a must be 'unit'.*got 3\.0"):
        discrete_manipulator(model, T=T, a=3.0)  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match=r"a\(k\) returned shape \(2,\) at k=0, expected \(3,\)"):
        discrete_manipulator(model, T=T, a=lambda k: np.ones(2))
    late = discrete_manipulator(model, T=T, a=lambda k: np.ones(3 if k < 5 else 4))
    with pytest.raises(ShapeError, match=r"a\(k\) returned shape \(4,\) at k=5"):
        late.step(np.zeros(6), np.zeros(3), 5)
    with pytest.raises(ShapeError, match=r"reference_velocity\(t\) returned shape \(2,\)"):
        discrete_manipulator(
            model, T=T, a="reference-ratio", reference_velocity=lambda t: np.ones(2)
        )
    with pytest.raises(ValidationError, match=r"reference_velocity must be callable"):
        discrete_manipulator(model, T=T, a="reference-ratio", reference_velocity=[1, 2, 3])
    for bad in (-1e-3, float("nan"), "small"):
        with pytest.raises(ValidationError, match=r"ratio_threshold must be a non-negative"):
            discrete_manipulator(model, T=T, ratio_threshold=bad)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=r"model must be a ManipulatorModel, got ElbowArm3"):
        discrete_manipulator(ElbowArm3(), T=T)  # type: ignore[arg-type]


def test_errors_are_builtin_and_library_errors() -> None:
    with pytest.raises(ValueError):
        discrete_manipulator(ElbowArm3().model(), T=-1.0)
    with pytest.raises(DTCBFError):
        discrete_manipulator(ElbowArm3().model(), T=-1.0)


def test_step_shape_errors(system: DiscreteManipulator) -> None:
    with pytest.raises(ShapeError, match=r"x has shape \(5,\), expected \(6,\)"):
        system.step(np.zeros(5), np.zeros(3))
    with pytest.raises(ShapeError, match=r"u has shape \(2,\), expected \(3,\)"):
        system.step(np.zeros(6), np.zeros(2))
    with pytest.raises(ShapeError, match=r"X has shape \(4, 5\), expected \(B, 6\)"):
        system.step_batch(np.zeros((4, 5)), np.zeros((4, 3)))
    with pytest.raises(ShapeError, match=r"U has shape \(3, 3\), expected \(4, 3\)"):
        system.step_batch(np.zeros((4, 6)), np.zeros((3, 3)))
    with pytest.raises(ShapeError, match=r"x has shape \(7,\), expected \(6,\)"):
        system.affine_terms(np.zeros(7))
    with pytest.raises(ShapeError, match=r"x_next has shape \(5,\), expected \(6,\)"):
        momentum_residual(system.model, np.zeros(6), np.zeros(3), np.zeros(5), T)
    with pytest.raises(ValidationError, match=r"T must be"):
        momentum_residual(system.model, np.zeros(6), np.zeros(3), np.zeros(6), 0.0)


def _diag_model(diag: list[float], **kwargs: object) -> ManipulatorModel:
    n = len(diag)
    return ManipulatorModel(
        n,
        lambda q: np.diag(diag),
        lambda q, qd: np.zeros(n),
        **kwargs,  # type: ignore[arg-type]
    )


def test_manipulator_model_validation() -> None:
    f2 = lambda q, qd: np.zeros(2)  # noqa: E731
    eye2 = lambda q: np.eye(2)  # noqa: E731
    for bad_n in (0, True, 2.5, "2"):
        with pytest.raises(ValidationError, match=r"n must be a positive integer"):
            ManipulatorModel(bad_n, eye2, f2)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=r"inertia must be callable"):
        ManipulatorModel(2, np.eye(2), f2)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=r"generalized_force must be callable"):
        ManipulatorModel(2, eye2, None)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=r"inertia_batch must be callable or None"):
        ManipulatorModel(2, eye2, f2, inertia_batch=1)  # type: ignore[arg-type]
    with pytest.raises(
        ShapeError, match=r"inertia\(q\) returned shape \(3, 3\), expected \(2, 2\)"
    ):
        ManipulatorModel(2, lambda q: np.eye(3), f2)
    with pytest.raises(ValidationError, match=r"inertia\(q\) is not symmetric"):
        ManipulatorModel(2, lambda q: np.array([[1.0, 0.5], [0.0, 1.0]]), f2)
    with pytest.raises(ValidationError, match=r"inertia\(q\) is not finite"):
        ManipulatorModel(2, lambda q: np.full((2, 2), np.nan), f2)
    with pytest.raises(ShapeError, match=r"generalized_force\(q, qd\) returned shape \(3,\)"):
        ManipulatorModel(2, eye2, lambda q, qd: np.zeros(3))
    with pytest.raises(ShapeError, match=r"inertia_batch\(Q\) returned shape \(2, 2\)"):
        ManipulatorModel(2, eye2, f2, inertia_batch=lambda Q: np.eye(2))
    with pytest.raises(ValidationError, match=r"inertia_batch disagrees with inertia"):
        ManipulatorModel(2, eye2, f2, inertia_batch=lambda Q: 2 * np.stack([np.eye(2)] * len(Q)))
    with pytest.raises(ShapeError, match=r"force_batch\(Q, QD\) returned shape \(2, 3\)"):
        ManipulatorModel(2, eye2, f2, force_batch=lambda Q, QD: np.zeros((2, 3)))
    with pytest.raises(ValidationError, match=r"force_batch disagrees with generalized_force"):
        ManipulatorModel(2, eye2, f2, force_batch=lambda Q, QD: np.ones((len(Q), 2)))


def test_singular_and_indefinite_inertia() -> None:
    singular = discrete_manipulator(_diag_model([1.0, 0.0]), T=T)
    with pytest.raises(ValidationError, match=r"B\(q\) is singular"):
        singular.step(np.zeros(4), np.ones(2))
    with pytest.raises(ValidationError, match=r"B\(q\) is singular"):
        singular.step_batch(np.zeros((3, 4)), np.ones((3, 2)))
    # not positive definite but invertible: the Cholesky solve fails, the LU fallback solves
    indefinite = discrete_manipulator(_diag_model([2.0, -4.0]), T=T)
    nxt = indefinite.step(np.array([0.0, 0.0, 1.0, 1.0]), np.array([100.0, 100.0]))
    expected = np.array([(2.0 + T * 100) / 2.0, (-4.0 + T * 100) / -4.0])
    assert_allclose(nxt[2:], expected, rtol=1e-14, err_msg="LU fallback of the momentum solve")
